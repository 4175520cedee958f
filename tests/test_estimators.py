"""The EKF (mpc.estimation): convergence on ideal sensors, the rig scenario of
examples/ekf_rig.py (state, IMU bias and a spring-stiffness error), bad input."""

import importlib.util
import pathlib

import numpy as np
import pytest

from cpppms_ocp import CpppmsModel, ModelInputError, OptionError, Status
from cpppms_ocp.allocation import Allocator, static_demand
from mpc.estimation import NX_AUG, ExtendedKalmanFilter, Sensors, augmented_model
from mpc.plant import Plant

MODEL = CpppmsModel()
EXAMPLE = pathlib.Path(__file__).parents[1] / "examples" / "ekf_rig.py"


@pytest.fixture(scope="module")
def ekf():
    return ExtendedKalmanFilter(MODEL)


def load_example():
    spec = importlib.util.spec_from_file_location("ekf_rig", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_converges_on_ideal_sensors(ekf):
    """Nominal plant, exact sensors, a wrong start (5 mrad, 2 mm, 2 kPa): the
    estimate reaches the state and no disturbance is invented."""
    q0 = MODEL.home
    hold = Allocator(MODEL).solve(q0, np.zeros(4), static_demand(MODEL, q0))
    x = np.r_[q0, np.zeros(4), hold.pressure]
    step = Plant(MODEL).stepper(1e-3, "feedforward")
    sensors = Sensors(MODEL)
    ekf.reset(x + np.r_[5e-3, -5e-3, 3e-3, 2e-3, np.zeros(4), 2e3])
    first = np.abs(ekf.state - x)
    for k in range(1000):
        theta = hold.theta + 0.05 * np.sin(np.pi * k * 1e-3)
        dtheta = np.full(5, 0.05 * np.pi * np.cos(np.pi * k * 1e-3))
        x = step(x, theta, dtheta, 0.0, np.zeros(2))[0]
        ekf.update(theta, dtheta, 0.0, sensors.measure(0.0, x, theta + 1e-3 * dtheta))
    err = np.abs(ekf.state - x)
    assert np.all(err[:4] < 1e-2 * first[:4])  # 100x better than the start
    assert err[:3].max() < 2e-5 and err[3] < 1e-5 and err[8] < 50.0
    assert np.all(np.abs(ekf.disturbance) < 2.0) and np.all(np.abs(ekf.rate_bias) < 1e-3)
    sd = np.sqrt(np.diag(ekf.cov))
    assert np.all(np.linalg.eigvalsh(ekf.cov / np.outer(sd, sd)) > 0)  # positive definite


def test_rig_scenario_estimates_state_bias_and_offset():
    """A 10 % stiffer spring (65 N on the support axis) and the rig's sensors: the
    state to the sensors' accuracy, the support-axis offset to 10 %, the IMU bias
    to 1.5e-3 rad/s (seeded; measured: 1.2e-4 rad, 2.9e-5 m, 62.6 of 65.2 N)."""
    out = load_example().run()
    assert out["angle_error"] < 5e-4 and out["length_error"] < 1e-4
    assert out["rate_error"] < 0.1 and out["pressure_error"] < 1500.0
    true, est = out["support_offset_true"], out["support_offset_estimated"]
    assert 50.0 < true < 80.0 and abs(est - true) < 0.1 * true
    np.testing.assert_allclose(out["bias_estimated"], out["bias_true"], atol=1.5e-3)


def _random_point(rng):
    """A point of the augmented state near home, winch angles, voltage."""
    q0 = MODEL.home
    hold = Allocator(MODEL).solve(q0, np.zeros(4), static_demand(MODEL, q0))
    xi = np.r_[
        q0 + rng.normal(0, [0.02, 0.02, 0.02, 0.005]), rng.normal(0, 0.1, 4),
        hold.pressure + 1e4 * rng.normal(), rng.normal(0, 5.0, 5),
        rng.normal(0, 1e-3, 3), 0.05 * rng.normal(),
    ]  # fmt: skip
    return xi, hold.theta + rng.normal(0, 0.01, 5), rng.normal(0, 0.5, 5), rng.normal()


def test_prediction_jacobian_matches_finite_differences(ekf):
    """The structured Jacobian of the augmented ODE (predict's second output)
    against central differences of the ODE itself, at seeded random points."""
    am = augmented_model(MODEL, ekf.options, ekf.sensors)
    rng = np.random.default_rng(7)
    for _ in range(3):
        xi, theta, dtheta, U = _random_point(rng)
        J, G = (np.asarray(v) for v in am.predict(xi, theta, dtheta, U)[1:])
        scale = np.r_[np.full(4, 1e-3), np.full(4, 1e-2), 1e3, np.full(4, 1.0), 1e3,
                      np.full(4, 1e-3)]  # fmt: skip
        fd = np.empty((NX_AUG, NX_AUG))
        for j in range(NX_AUG):
            e = np.zeros(NX_AUG)
            e[j] = 1e-4 * scale[j]
            plus = np.asarray(am.ode(xi + e, theta, U)).ravel()
            minus = np.asarray(am.ode(xi - e, theta, U)).ravel()
            fd[:, j] = (plus - minus) / (2 * e[j])
        # column by column, against the column's size
        err = np.abs(J - fd).max(axis=0) / (np.abs(fd).max(axis=0) + 1e-12)
        assert err.max() < 1e-6, err
        # and in the winch angles (the encoders' quantisation enters through it)
        fd_t = np.empty((NX_AUG, 5))
        for j in range(5):
            e = np.zeros(5)
            e[j] = 1e-6
            plus = np.asarray(am.ode(xi, theta + e, U)).ravel()
            minus = np.asarray(am.ode(xi, theta - e, U)).ravel()
            fd_t[:, j] = (plus - minus) / 2e-6
        assert np.abs(G - fd_t).max() < 1e-5 * np.abs(fd_t).max()


def test_sequential_update_equals_the_joseph_batch_update(ekf):
    """The step's one-measurement-at-a-time update against the textbook batch EKF
    (NumPy, Joseph form) on the same prediction and linearisation."""
    am = augmented_model(MODEL, ekf.options, ekf.sensors)
    rng = np.random.default_rng(3)
    h = ekf.options.dt
    for _ in range(3):
        xi, theta, dtheta, U = _random_point(rng)
        L = np.diag(ekf.initial_sigma()) @ (np.eye(NX_AUG) + 0.3 * rng.normal(size=(NX_AUG,) * 2))
        Pc = L @ L.T
        x_pred, J, _ = (np.asarray(v) for v in am.predict(xi, theta, dtheta, U))
        x_pred = x_pred.ravel()
        F = np.eye(NX_AUG) + h * J + 0.5 * h * h * J @ J
        P = F @ Pc @ F.T + np.diag(am.q_sd**2)
        y_pred, C, D = (np.asarray(v) for v in am.measure(x_pred, theta, dtheta))
        y = y_pred.ravel() + am.r_sd * rng.normal(size=am.n_y)
        # the encoders' quantisation adds to the load cells' variance
        R = np.diag(am.r_sd**2 + am.theta_var * (D**2).sum(axis=1))
        K = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
        IKC = np.eye(NX_AUG) - K @ C
        x_ref = x_pred + K @ (y - y_pred.ravel())
        P_ref = IKC @ P @ IKC.T + K @ R @ K.T
        out = ekf.step_function(xi, Pc, theta, dtheta, U, y, np.ones(am.n_y), np.inf)
        x_new, P_new = np.asarray(out[0]), np.asarray(out[1])
        sd = np.sqrt(np.diag(P_ref))
        np.testing.assert_allclose(x_new.ravel(), x_ref, rtol=0, atol=1e-9 * np.abs(x_ref).max())
        assert np.abs((x_new.ravel() - x_ref) / sd).max() < 1e-6
        assert np.abs((P_new - P_ref) / np.outer(sd, sd)).max() < 1e-9
        np.testing.assert_array_equal(P_new, P_new.T)


def test_bad_input(ekf):
    with pytest.raises(OptionError, match="bogus.*valid options: dt"):
        ExtendedKalmanFilter(MODEL, bogus=1)
    with pytest.raises(OptionError, match="dt"):
        ExtendedKalmanFilter(MODEL, dt=0.0)
    with pytest.raises(TypeError, match="CpppmsModel"):
        ExtendedKalmanFilter("model")
    with pytest.raises(ModelInputError):
        ekf.reset(np.r_[MODEL.home, np.zeros(4), np.nan])
    with pytest.raises(OptionError, match="18 finite values"):
        ekf.reset(np.r_[MODEL.home, np.zeros(4), 3e5], sigma=np.zeros(NX_AUG))
    ekf.reset(np.r_[MODEL.home, np.zeros(4), 3e5])
    y = Sensors(MODEL).measure(0.0, np.r_[MODEL.home, np.zeros(4), 3e5], np.full(5, 20.8))
    bad = type(y)(**{**y.__dict__, "pressure": -1e5})
    # a reading no sensor can give is data, not an option: a non-ok status, the
    # estimate predicted without it (finite), never an exception
    before = ekf.state
    report = ekf.update(np.full(5, 20.8), np.zeros(5), 0.0, bad)
    assert report.status is Status.REJECTED and not report.ok
    assert "pressure reads -100000 Pa, outside its range" in report.message
    assert np.all(np.isfinite(report.state)) and not np.array_equal(report.state, before)
    held = ekf.update(np.full(5, np.nan), np.zeros(5), 0.0, y)  # no prediction without inputs
    assert held.status is Status.REJECTED and np.array_equal(held.state, report.state)
    assert ekf.update(np.full(5, 20.8), np.zeros(5), 0.0, y).status is Status.OPTIMAL
    with pytest.raises(ModelInputError, match="theta must have shape"):
        ekf.update(np.zeros(4), np.zeros(5), 0.0, y)

    from mpc.estimation import open_loop_rig

    with pytest.raises(OptionError, match="steps = 0"):
        open_loop_rig(MODEL, 0)
    with pytest.raises(OptionError, match="spring_scale"):
        open_loop_rig(MODEL, 10, spring_scale=-1.0)


def test_nmpc_closes_the_loop_on_rig_sensors_through_the_ekf():
    """The NMPC reads the EKF's estimate from the rig's sensors (noise, quantised
    encoders, IMU bias) for 3 s of the circle: no divergence, the plant's tensions and
    pressure in their bounds, tracking within 1e-3 rad and 5e-4 m after the first
    second (measured: 4.9e-4 rad, 2.4e-4 m; 2.0e-5 rad on the exact state)."""
    from cpppms_ocp import make_reference
    from mpc import simulate
    from mpc.nmpc import NMPCController

    p = MODEL.params
    res = simulate(
        MODEL, NMPCController(MODEL), make_reference("circle"), 3.0, 1e-3,
        uncertainty="none", sensors=Sensors(MODEL, "rig", seed=1),
        estimator=ExtendedKalmanFilter(MODEL),
    )  # fmt: skip
    assert not res.diverged, res.reason
    T_lo, T_hi = res.metadata["tension_range"]
    P_lo, P_hi = res.metadata["pressure_range"]
    assert p.f_min <= T_lo and T_hi <= p.f_max and p.P_min <= P_lo and P_hi <= p.P_max
    late = res.t >= 1.0
    assert np.abs(res.x[late, :3] - res.q_r[late, :3]).max() < 1e-3
    assert np.abs(res.x[late, 3] - res.q_r[late, 3]).max() < 5e-4
    est = res.metadata["estimation"]
    assert est["sensors"] == "rig" and est["angle_error_max"] < 5e-4
    assert est["length_error_max"] < 1e-4 and est["update_time_median"] > 0


def test_simulate_refuses_sensors_without_an_estimator():
    from cpppms_ocp import make_reference
    from mpc import PDController, simulate

    ctrl = PDController(MODEL)
    with pytest.raises(OptionError, match="the 'rig' sensors give no full state"):
        simulate(MODEL, ctrl, make_reference("nod"), 0.1, sensors=Sensors(MODEL, "rig"))
    with pytest.raises(OptionError, match="must equal dt_control"):
        simulate(
            MODEL,
            ctrl,
            make_reference("nod"),
            0.1,
            estimator=ExtendedKalmanFilter(MODEL, dt=2e-3, compile=False),
        )


@pytest.mark.slow
def test_compare_and_montecarlo_on_rig_sensors(tmp_path, capsys):
    """``--sensors rig``: the controllers read the EKF's estimate; the table gains the
    estimation rows (absent from the ideal study), the Monte-Carlo's runs.csv keeps
    its columns, a bad value ends in one line."""
    import json

    from cpppms_ocp.cli import main

    out = tmp_path / "rig"
    args = ["compare", "--sensors", "rig", "--controllers", "nmpc (rti)", "--t-final", "1.5",
            "--t-settle", "0.2"]  # fmt: skip
    assert main([*args, "--no-figures", "--quiet", "--out", str(out)]) == 0
    table = (out / "table.md").read_text()
    assert "max angle estimation error" in table and "estimator update time median" in table
    m = json.loads((out / "metrics.json").read_text())["metrics"]["nmpc (rti)"]
    assert not m["diverged"] and m["estimation_angle_error"] < 5e-4
    ideal = tmp_path / "ideal"
    args = ["compare", "--controllers", "pd (tuned)", "--t-final", "0.2", "--no-figures"]
    assert main([*args, "--quiet", "--out", str(ideal)]) == 0
    assert "estimation" not in (ideal / "table.md").read_text()
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        main(["compare", "--sensors", "lab"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cpppms: error: ") and "\n" not in err and "'lab'" in err
    headers = []
    for sensors in ("ideal", "rig"):
        mc = tmp_path / f"mc_{sensors}"
        args = ["montecarlo", "--controllers", "nmpc", "--runs", "1", "--t-final", "0.3",
                "--t-settle", "0.1"]  # fmt: skip
        assert main([*args, "--sensors", sensors, "--quiet", "--out", str(mc)]) == 0
        headers.append((mc / "runs.csv").read_text().splitlines()[0])
        summary = (mc / "summary.md").read_text()
        assert ("estimation angle error" in summary) == (sensors == "rig")
    assert headers[0] == headers[1]


def _rig_window(estimator, steps=200, seed=1):
    """Feed ``estimator`` the open-loop scenario of examples/ekf_rig.py (a 10 %
    stiffer spring, the rig's sensors) for ``steps`` samples; returns the last
    plant state and the errors of the last 100 samples."""
    from mpc.estimation import open_loop_rig

    rig = open_loop_rig(MODEL, steps, seed=seed)
    estimator.reset(rig.x0)
    errors = [
        r.x - estimator.update(r.theta, r.dtheta, 0.0, r.measurement).state for r in rig.samples
    ]
    x = rig.samples[-1].x
    return x, np.abs(np.array(errors[-100:]))


@pytest.mark.slow
def test_mhe_gauss_newton_reaches_the_nlp_optimum():
    """On one full window of rig data, the exact Gauss-Newton iteration
    (``"converged"``) reaches IPOPT's optimum of the window's bound-constrained NLP
    (built independently from :attr:`nlp`, :attr:`lbx`, :attr:`ubx`); the RTI's
    inexact-Jacobian fixed point lies within 1e-5 of its cost and well inside the
    noise in the state."""
    import casadi as ca

    from mpc.estimation import MovingHorizonEstimator

    M = 5
    mhe = MovingHorizonEstimator(MODEL, horizon=M, compile=False)  # interpreted: no build
    _rig_window(mhe, steps=50)
    shaped = mhe.window_data()
    flat = np.concatenate([np.array(ca.densify(a)).ravel(order="F") for a in shaped])
    ipopt = ca.nlpsol("s", "ipopt", mhe.nlp, {"ipopt.print_level": 0, "print_time": False,
                                              "ipopt.sb": "yes", "ipopt.tol": 1e-12})  # fmt: skip
    sol = ipopt(x0=mhe.window.ravel(order="F"), p=flat, lbx=mhe.lbx, ubx=mhe.ubx)
    best = float(sol["f"])
    X_ipopt = np.array(sol["x"].full()).reshape(NX_AUG, M + 1, order="F")

    def iterate(fn, n):
        X = mhe.window
        for _ in range(n):
            X, cost, _ = fn(X, *shaped)
            X = np.array(X.full())
        return X, float(cost)

    X_gn, cost_gn = iterate(mhe.gn_function, 10)
    assert cost_gn == pytest.approx(best, rel=1e-9)
    np.testing.assert_allclose(X_gn[:4], X_ipopt[:4], atol=1e-9)
    np.testing.assert_allclose(X_gn[9:13], X_ipopt[9:13], atol=1e-4)
    X_rti, cost_rti = iterate(mhe.rti_function, 30)
    assert best <= cost_rti <= best * (1 + 1e-5)
    # the RTI's sensitivity is the EKF's transition at the EKF's estimates: its fixed
    # point is within 1e-6 (rad, m) of the optimum, against 2e-3 rad and 1e-4 m of noise
    assert np.abs(X_rti[:4] - X_ipopt[:4]).max() < 1e-6
    assert np.abs(X_rti[9:13] - X_ipopt[9:13]).max() < 0.2  # N m, N (of 60 N)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["rti", "converged"])
def test_mhe_on_the_rig_scenario(mode):
    """The MHE on the open-loop rig scenario: the state to the sensors' accuracy, as
    the EKF does, and the support-axis offset (RTI, 10 samples)."""
    from mpc.estimation import MovingHorizonEstimator

    # the converged mode interpreted on a 4-sample window (its exact derivatives take
    # over a minute to compile; the RTI runs compiled, as in the study)
    kw = {} if mode == "rti" else {"horizon": 4, "compile": False}
    mhe = MovingHorizonEstimator(MODEL, mode=mode, **kw)
    x, err = _rig_window(mhe, steps=300 if mode == "rti" else 120)
    assert err[:, :3].max() < 5e-4 and err[:, 3].max() < 2e-4 and err[:, 8].max() < 1500.0
    if mode == "rti":
        assert 40.0 < mhe.offsets[3] < 90.0  # true 65 N, converging
    else:
        assert 1 <= min(mhe.iterations) and max(mhe.iterations) <= mhe.options.max_iter
    with pytest.raises(OptionError, match="bogus.*valid options"):
        MovingHorizonEstimator(MODEL, bogus=1)


@pytest.mark.slow
def test_figures_name_a_run_without_a_record(tmp_path):
    """A run that diverged during the settle (before t = 0, as the paper's SMC on the
    rig's sensors) has no record: the study figures name it in the legend and draw
    the others (they raised on the empty record)."""
    import dataclasses

    from analysis.plots import study_figures
    from cpppms_ocp import make_reference
    from mpc import PDController, simulate

    res = simulate(MODEL, PDController(MODEL), make_reference("circle"), 0.05, 1e-3)
    n = len(res.t)
    empty = dataclasses.replace(
        res,
        **{
            f.name: getattr(res, f.name)[:0]
            for f in dataclasses.fields(res)
            if isinstance(getattr(res, f.name), np.ndarray) and len(getattr(res, f.name)) == n
        },
        diverged=True,
        diverged_at=-0.948,
    )
    assert len(empty.t) == 0
    files = study_figures({"smc (paper)": empty, "pd (paper)": res}, tmp_path)
    assert len(files) == 9 and all(pathlib.Path(f).stat().st_size > 0 for f in files)


def test_every_update_reports_a_status():
    """Each estimator's update returns an EstimatorReport: a reading outside its
    range is REJECTED (left out; the MHE's window keeps the others), missing
    readings (NaN) are not used and not refused, an estimate that is no longer
    finite is DIVERGED (the last finite one kept), the converged MHE stopped at its
    limit is ITERATION_LIMIT; the identity estimator passes the state through."""
    from mpc.estimation import EstimatorReport, MovingHorizonEstimator, StateFeedback, open_loop_rig

    rig = open_loop_rig(MODEL, 12, seed=4)
    m5 = rig.samples[5].measurement
    bad = type(m5)(**{**m5.__dict__, "tensions": np.full(5, 1e6)})
    m6 = rig.samples[6].measurement
    missing = type(m6)(**{**m6.__dict__, "tensions": np.full(5, np.nan)})
    mhe = MovingHorizonEstimator(MODEL, horizon=3, mode="converged", max_iter=1, compile=False)
    mhe.reset(rig.x0)
    reports = []
    for k, r in enumerate(rig.samples):
        y = {5: bad, 6: missing}.get(k, r.measurement)
        report = mhe.update(r.theta, r.dtheta, 0.0, y)
        assert isinstance(report, EstimatorReport) and np.all(np.isfinite(report.state))
        reports.append(report)
    statuses = [r.status for r in reports]
    assert statuses[:3] == [Status.OPTIMAL] * 3  # filling: the EKF's
    assert statuses[3] is Status.ITERATION_LIMIT and "max_iter = 1" in reports[3].message
    assert statuses[5] is Status.REJECTED and "load cell 1 reads 1e+06 N" in reports[5].message
    assert reports[5].used == 8 and reports[6].used == 8  # the others, not the cells
    assert statuses[6] is Status.ITERATION_LIMIT  # missing readings are not refused
    # an input the model cannot take (the commanded winch angles, which a filter
    # without encoders is driven with): the prediction is not finite, nothing is kept
    ekf = ExtendedKalmanFilter(MODEL, compile=False, winch_input="command")
    ekf.reset(rig.x0)
    last = ekf.update(rig.samples[0].theta, rig.samples[0].dtheta, 0.0, rig.samples[0].measurement)
    report = ekf.update(np.full(5, 1e200), np.zeros(5), 0.0, rig.samples[1].measurement)
    assert report.status is Status.DIVERGED and "not finite" in report.message
    np.testing.assert_array_equal(report.state, last.state)
    feedback = StateFeedback(MODEL)
    y = Sensors(MODEL).measure(0.0, rig.x0, rig.samples[0].theta)
    feedback.reset(rig.x0)
    assert feedback.update(rig.samples[0].theta, np.zeros(5), 0.0, y).status is Status.OPTIMAL
    with pytest.raises(TypeError, match="only the 'ideal' sensors"):
        feedback.update(rig.samples[0].theta, np.zeros(5), 0.0, rig.samples[0].measurement)


def test_the_loop_carries_on_past_refused_readings_and_stops_on_divergence():
    """simulate: a reading the estimator refuses is counted and the loop carries on
    on the others; a missing one is not refused; an estimator that diverges stops
    the run with its reason."""
    from cpppms_ocp import make_reference
    from mpc import PDController, simulate
    from mpc.estimation import EstimatorReport, Measurement

    class Glitching(Sensors):
        """The ideal sensors with every 7th pressure reading impossible (-1 bar
        absolute) and every 5th lost."""

        def measure(self, t, x, theta):
            m = super().measure(t, x, theta)
            self.calls = getattr(self, "calls", 0) + 1
            if self.calls % 7 == 0:
                return Measurement(**{**m.__dict__, "pressure": -1e5, "state": None})
            if self.calls % 5 == 0:
                return Measurement(**{**m.__dict__, "pressure": float("nan"), "state": None})
            return Measurement(**{**m.__dict__, "state": None})

    ctrl = PDController(MODEL, Kp=900.0, Kd=60.0, level="acceleration")
    nod = make_reference("nod")
    res = simulate(MODEL, ctrl, nod, 0.2, sensors=Glitching(MODEL, "ideal"),
                   estimator=ExtendedKalmanFilter(MODEL), uncertainty="none")  # fmt: skip
    est = res.metadata["estimation"]
    assert not res.diverged and est["refused_updates"] == 200 // 7
    assert est["angle_error_max"] < 1e-3 and est["fault_updates"] == 0

    class Diverging:
        """A user's estimator (the protocol, no base class) that diverges at 50 ms."""

        name, dt, needs_state, estimates = "diverging", None, True, True

        def reset(self, x0=None):
            self.x = x0

        def update(self, theta, dtheta, U, measurement):
            bad = measurement.t > 0.05
            return EstimatorReport(
                status=Status.DIVERGED if bad else Status.OPTIMAL, state=measurement.state,
                disturbance=np.zeros(6), update_time=0.0, message="covariance lost" * bad,
            )  # fmt: skip

        def describe(self):
            return {"estimator": self.name}

    res = simulate(MODEL, ctrl, nod, 0.2, estimator=Diverging(), uncertainty="none")
    assert res.diverged and res.reason == "estimator diverged: covariance lost"
    assert abs(res.diverged_at - 0.051) < 1e-9
