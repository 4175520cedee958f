"""Offset-free control (issue 15, deliver 3): the disturbance model, the filter, the
EKF as a disturbance observer on the full state, the offset-free PD and NMPC against
a plant whose spring is 10 % stiffer than their model (a constant 65 N force on the
support axis), and the pre-roll of a run (``t_settle``)."""

import dataclasses
import math

import numpy as np
import pytest

from cpppms_ocp import CpppmsModel, ModelInputError, OptionError, make_reference
from cpppms_ocp.allocation import Allocator, static_demand
from mpc import PDController, simulate
from mpc.estimation import ExtendedKalmanFilter, Sensors
from mpc.plant import Plant
from mpc.protocols import DisturbanceFilter

MODEL = CpppmsModel()
STIFF = CpppmsModel(dataclasses.replace(MODEL.params, k_s=1.1 * MODEL.params.k_s))
STEP = make_reference("step")  # home, then a 2 mm rise at t = 1 s over 0.5 s


def support_offset(x) -> float:
    """The true support-axis force the stiffer spring adds at ``x`` (N)."""
    return float(STIFF.support_force(x[:4], x[8]) - MODEL.support_force(x[:4], x[8]))


def test_disturbance_filter_is_a_first_order_lag():
    """Known answer: the step response is 1 - exp(-t / tau) at any call spacing;
    tau = 0 passes through; an earlier time starts afresh."""
    f = DisturbanceFilter(0.05)
    f(0.0, np.zeros(5))
    t = 0.0
    for dt in (1e-3, 4e-3, 1e-2, 2.5e-2):  # uneven spacing
        t += dt
        v = f(t, np.ones(5))
    np.testing.assert_allclose(v, 1.0 - math.exp(-t / 0.05), rtol=1e-12)
    np.testing.assert_array_equal(f(0.0, np.full(5, 3.0)), 3.0)  # a new run
    np.testing.assert_array_equal(DisturbanceFilter(0.0)(1.0, np.full(5, 2.0)), 2.0)


def test_ekf_on_the_full_state_estimates_a_constant_force():
    """The ideal sensors deliver the state; the EKF (measurement = "state") is then a
    disturbance observer: the support-axis offset of the stiffer spring within 1 %
    after 0.5 s of open-loop winch motion, the state to 1e-6."""
    q0 = MODEL.home
    hold = Allocator(MODEL).solve(q0, np.zeros(4), static_demand(MODEL, q0))
    x = np.r_[q0, np.zeros(4), hold.pressure]
    step = Plant(STIFF).stepper(1e-3, "feedforward")
    sensors = Sensors(STIFF)
    ekf = ExtendedKalmanFilter(MODEL, measurement="state")
    assert ekf.n_y == 9
    ekf.reset(x)
    for k in range(500):
        theta = hold.theta + 0.05 * np.sin(np.pi * k * 1e-3)
        dtheta = np.full(5, 0.05 * np.pi * np.cos(np.pi * k * 1e-3))
        x = step(x, theta, dtheta, 0.0, np.zeros(2))[0]
        ekf.update(theta, dtheta, 0.0, sensors.measure(0.0, x, theta + 1e-3 * dtheta))
    estimated = ekf.disturbance[:4]
    H = np.array(MODEL.structure_matrix(x[:4]).full())
    true = H[:, 5] * support_offset(x)
    assert 60.0 < true[3] < 70.0
    assert abs(estimated[3] - true[3]) < 0.01 * true[3]
    assert np.all(np.abs(estimated[:3]) < 0.05)
    assert np.abs(ekf.state - x).max() < 1e-6 * max(1.0, np.abs(x).max())
    # the one-measurement-at-a-time update on near-exact readings (variances down to
    # 1e-14) keeps the covariance symmetric positive definite
    sd = np.sqrt(np.diag(ekf.cov))
    np.testing.assert_array_equal(ekf.cov, ekf.cov.T)
    assert np.linalg.eigvalsh(ekf.cov / np.outer(sd, sd)).min() > 1e-6


def test_the_state_measurement_needs_the_ideal_sensors():
    ekf = ExtendedKalmanFilter(MODEL, measurement="state")
    ekf.reset(np.r_[MODEL.home, np.zeros(4), 3e5])
    y = Sensors(MODEL, "rig").measure(0.0, np.r_[MODEL.home, np.zeros(4), 3e5], np.full(5, 20.8))
    with pytest.raises(ModelInputError, match="needs the full state"):
        ekf.update(np.full(5, 20.8), np.zeros(5), 0.0, y)
    with pytest.raises(OptionError, match="measurement.*valid"):
        ExtendedKalmanFilter(MODEL, measurement="imu")


def steady_error(controller, t_final=1.0) -> float:
    """Largest |q - q_r| over the last 0.2 s on the stiffer plant (the step
    reference: at rest there)."""
    extra = {}
    if controller.options.offset_free:
        extra = {"estimator": ExtendedKalmanFilter(MODEL, measurement="state")}
    res = simulate(STIFF, controller, STEP, t_final, 1e-3, uncertainty="none", **extra)
    assert not res.diverged, res.reason
    late = res.t >= t_final - 0.2
    return float(np.abs(res.x[late, :4] - res.q_r[late]).max())


def test_offset_free_pd_leaves_no_steady_error():
    """The tuned PD misses by the spring's offset over its stiffness (measured:
    24 mm); fed the EKF's estimate it settles (time constant about 0.15 s: the PD's
    30 rad/s and the 50 ms disturbance filter) to a micrometre."""
    gains = {"level": "acceleration", "Kp": 900.0, "Kd": 60.0}
    plain = steady_error(PDController(MODEL, **gains))
    free = steady_error(PDController(MODEL, offset_free=True, **gains), t_final=2.0)
    assert plain > 5e-4
    assert free < 1e-2 * plain and free < 5e-6


def test_offset_free_nmpc_leaves_no_steady_error():
    """The same for the NMPC: its prediction holds the estimated disturbance, so the
    plan's steady state is the plant's (measured: 1.4e-3 m without, 1e-6 m with)."""
    from mpc.nmpc import NMPCController

    plain = steady_error(NMPCController(MODEL))
    free = steady_error(NMPCController(MODEL, offset_free=True))
    assert plain > 5e-4
    assert free < 1e-2 * plain and free < 1e-5


def test_offset_free_needs_an_estimator():
    with pytest.raises(OptionError, match="offset_free controller needs an estimator"):
        simulate(STIFF, PDController(MODEL, offset_free=True), STEP, 0.1)


def test_the_disturbance_is_fed_forward_exactly():
    """The step function's demand is the law's less d_q; the winches are commanded
    for T / (1 + kappa) on the nominal cable law; the valve voltage is corrected by
    -d_P / (dP/dU); d = 0 is the paper's law bit for bit."""
    ctrl = PDController(MODEL, level="acceleration", Kp=900.0, Kd=60.0, disturbance_filter=0.0)
    x = np.r_[MODEL.home + [0.01, -0.02, 0.0, 1e-3], np.zeros(4), 3e5]
    ref = STEP(0.0)
    base = ctrl.step(0.0, x, ref)
    zero = ctrl.step(0.0, x, ref, disturbance=np.zeros(6))
    np.testing.assert_array_equal(zero.w, base.w)
    np.testing.assert_array_equal(zero.theta, base.theta)
    assert zero.U == base.U
    d_q = np.array([0.3, -0.2, 0.1, 20.0])
    np.testing.assert_allclose(
        ctrl.step(0.0, x, ref, disturbance=np.r_[d_q, 0, 0]).w, base.w - d_q, rtol=1e-12
    )
    kappa = 0.08
    stiff = ctrl.step(0.0, x, ref, disturbance=np.r_[0, 0, 0, 0, 0, kappa])
    np.testing.assert_allclose(stiff.tensions, base.tensions, rtol=1e-12)
    expect = np.array(MODEL.winch_angles(x[:4], x[4:8], base.tensions / (1 + kappa)).full())
    np.testing.assert_allclose(stiff.theta, expect.ravel(), rtol=1e-12)
    # the voltage that cancels a pressure-rate offset: the plant's rate at the new
    # voltage is the old one's less d_P
    d_P = -4.0e4
    fed = ctrl.step(0.0, x, ref, disturbance=np.r_[0, 0, 0, 0, d_P, 0])
    rate = lambda U: float(MODEL.pressure_rate(x[:4], x[4:8], x[8], U))  # noqa: E731
    assert rate(fed.U) == pytest.approx(rate(base.U) - d_P, rel=1e-9)


def test_t_settle_runs_before_the_record():
    """The loop starts at -t_settle on the reference; the log starts at t = 0; the
    value is checked."""
    ctrl = PDController(MODEL, level="acceleration", Kp=900.0, Kd=60.0)
    circle = make_reference("circle")
    res = simulate(MODEL, ctrl, circle, 0.2, 1e-3, uncertainty="none", t_settle=0.1)
    assert res.t[0] == 0.0 and res.metadata["t_settle"] == 0.1
    np.testing.assert_allclose(res.q_r[0], circle(0.0)[0])
    assert np.abs(res.x[0, :4] - res.q_r[0]).max() < 1e-3  # already tracking at t = 0
    with pytest.raises(OptionError, match="t_settle"):
        simulate(MODEL, ctrl, circle, 0.2, 1e-3, t_settle=1.5e-3)
    with pytest.raises(OptionError, match="t_settle"):
        simulate(MODEL, ctrl, circle, 0.2, 1e-3, t_settle=-1.0)


def test_presets_estimator_and_sensors_table(tmp_path, capsys):
    """``--estimator ekf``: the tuned PD reads the EKF (the table's estimation rows) and
    feeds its disturbance forward (resolve_spec); an offset-free controller with
    ``estimator = "none"``, ``none`` on the rig's sensors, an unknown estimator and a
    ``[sensors]`` seed end in one line before any run; the ``[sensors]`` table
    reaches the settings."""
    import json

    from cpppms_ocp.cli import main
    from mpc.study import DEFAULT_CONTROLLERS, StudyConfig, StudySettings, resolve_spec

    cfg_file = tmp_path / "of.toml"
    cfg_file.write_text('[controllers.of]\nkind = "pd"\noffset_free = true\nestimator = "none"\n')

    out = tmp_path / "of"
    args = ["compare", "--controllers", "pd (tuned)", "--t-final", "0.3", "--no-figures"]
    assert main([*args, "--estimator", "ekf", "--quiet", "--out", str(out)]) == 0
    # the EKF reads the ideal sensors' state: a disturbance observer, no estimation rows
    assert "estimation error" not in (out / "table.md").read_text()
    m = json.loads((out / "metrics.json").read_text())["metrics"]["pd (tuned)"]
    assert not m["diverged"] and m["max_angle_error"] < 1e-3
    spec = resolve_spec({"kind": "nmpc"}, StudySettings(sensors="rig"))
    assert spec.options["offset_free"] and spec.estimator == "ekf" and spec.options["w_U"] == 2.0
    paper = resolve_spec(DEFAULT_CONTROLLERS["pd (paper)"], StudySettings(sensors="rig"))
    assert paper.options["offset_free"] is False and paper.estimator == "ekf"
    assert resolve_spec({"kind": "pd"}, StudySettings()).options["offset_free"] is False
    bad = [
        [*args, "--config", str(cfg_file), "--controllers", "of"],
        ["compare", "--sensors", "rig", "--estimator", "none"],
        [
            "montecarlo",
            "--controllers",
            "nmpc",
            "--sensors",
            "rig",
            "--estimator",
            "none",
            "--out",
            str(out),
        ],
    ]
    for argv in bad:
        capsys.readouterr()
        try:
            code = main(argv)
        except SystemExit as stop:  # argparse's own errors
            code = stop.code
        assert code == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("cpppms: error: ") and "\n" not in err
    cfg = StudyConfig.from_mapping({"sensors": {"load_cell_sigma": 1.5, "imu_delay": 0.002}})
    assert cfg.study.sensor_options == {"load_cell_sigma": 1.5, "imu_delay": 0.002}
    rig = cfg.study.replace(sensors="rig").rig_sensor_options()
    assert rig.imu_delay == 0.002 and rig.pressure_period == 0.005  # over the rig's defaults
    with pytest.raises(OptionError, match="seed"):
        StudyConfig.from_mapping({"sensors": {"seed": 3}})
    with pytest.raises(OptionError, match="bogus.*valid"):
        StudyConfig.from_mapping({"sensors": {"bogus": 3}})
    with pytest.raises(OptionError, match="estimator = 'mhe2'"):
        StudyConfig.from_mapping({"controllers": {"a": {"kind": "pd", "estimator": "mhe2"}}})
