"""Estimation a rig can trust (issue 26): the winch servos, delayed and multi-rate
readings, a detectable disturbance model, load-cell offsets, dead sensors, the
EKF's consistency, the offset-free PD's pressure loop under the valve's dead zone
and the NMPC's tension bounds with the estimated stiffness."""

import dataclasses

import numpy as np
import pytest
from scipy.linalg import expm

from cpppms_ocp import CpppmsModel, OptionError, Status, make_reference
from cpppms_ocp.allocation import Allocator, static_demand
from cpppms_ocp.model import DISTURBANCE
from mpc import PDController, simulate
from mpc.estimation import (
    ExtendedKalmanFilter,
    Measurement,
    RigSensorOptions,
    filter_consistency,
    open_loop_rig,
)
from mpc.plant import Plant
from mpc.study.specs import RIG_ESTIMATOR, RIG_SENSORS, RIG_WINCH

MODEL = CpppmsModel()
STIFF = CpppmsModel(dataclasses.replace(MODEL.params, k_s=1.1 * MODEL.params.k_s))
HOLD = Allocator(MODEL).solve(MODEL.home, np.zeros(4), static_demand(MODEL, MODEL.home))
X_HOME = np.r_[MODEL.home, np.zeros(4), HOLD.pressure]


def test_winch_servos_lag_and_rate_limit():
    """Known answers: a 0.01 rad command step is followed as 1 - exp(-t / tau); a
    0.2 rad step (67 rad/s asked of the lag) at the 20 rad/s limit, a straight line
    until the lag asks for less; the encoders read the actual angles."""
    tau = 3e-3
    plant = Plant(MODEL, winch_lag=tau)
    step = plant.stepper(1e-3, "zoh")
    cmd = HOLD.theta + np.r_[0.01, 0, 0, 0, 0]
    xp = plant.initial_state(X_HOME, HOLD.theta)
    for k in range(1, 6):
        xp = np.array(step(xp, cmd, np.zeros(5), 0.0, np.zeros(2))[0]).ravel()
        actual = plant.winch_angles(xp, cmd)
        expect = HOLD.theta[0] + 0.01 * (1 - np.exp(-k * 1e-3 / tau))
        assert actual[0] == pytest.approx(expect, abs=1e-8)
        np.testing.assert_allclose(actual[1:], HOLD.theta[1:], atol=1e-12)
    limited = Plant(MODEL, **RIG_WINCH)
    step = limited.stepper(1e-3, "zoh")
    cmd = HOLD.theta + np.r_[0.2, 0, 0, 0, 0]
    xp = limited.initial_state(X_HOME, HOLD.theta)
    for k in range(1, 5):  # the lag's rate 0.2/tau > 20 rad/s while the error > 0.06 rad
        xp = np.array(step(xp, cmd, np.zeros(5), 0.0, np.zeros(2))[0]).ravel()
        moved = limited.winch_angles(xp, cmd)[0] - HOLD.theta[0]
        assert moved == pytest.approx(20.0 * k * 1e-3, rel=1e-9)
    assert limited.describe()["winch_rate_limit"] == 20.0
    with pytest.raises(OptionError, match="winch_rate_limit.*needs a winch_lag"):
        Plant(MODEL, winch_rate_limit=20.0)


def _delayed(samples, delays):
    """The measurements of ``samples`` delivered ``delays`` (5, instants per group)
    later, as a rig with those delays delivers them."""
    from mpc.estimation.sensors import _GROUP_SLICES

    out = []
    for k, s in enumerate(samples):
        v, taken = np.full(18, np.nan), np.full(5, np.nan)
        for g, lag in enumerate(delays):
            if k - lag < 0:
                continue
            src = samples[k - lag].measurement
            v[_GROUP_SLICES[g]] = src.vector()[_GROUP_SLICES[g]]
            taken[g] = src.taken_times()[g]
        out.append(Measurement.from_vector(s.measurement.t, v, taken))
    return out


def test_delayed_readings_give_the_posterior_of_a_filter_without_delay():
    """Multi-rate readings delivered late (encoders 1, load cells 2, pressure 3, IMU
    1 instants; the length on time): once a reading is in, the filter's posterior at
    the instant it was taken is the one of a filter that had it on time (to 1e-9)."""
    timing = {"length_period": 2e-3, "pressure_period": 5e-3}
    rig = open_loop_rig(MODEL, 300, seed=4, winch_lag=3e-3, sensor_options=timing)
    delays = (1, 2, 0, 3, 1)
    late = {f"{g}_delay": d * 1e-3 for g, d in
            zip(("encoder", "load_cell", "length", "pressure", "imu"), delays)}  # fmt: skip
    on_time = ExtendedKalmanFilter(MODEL, RigSensorOptions(**timing))
    delayed = ExtendedKalmanFilter(MODEL, RigSensorOptions(**timing, **late))
    assert delayed.history == 4
    theta0 = rig.samples[0].theta
    on_time.reset(rig.x0, theta0=theta0)
    delayed.reset(rig.x0, theta0=theta0)
    posteriors = []
    for s in rig.samples:
        on_time.update(s.theta, s.dtheta, 0.0, s.measurement)
        posteriors.append((on_time.xi.copy(), on_time.cov.copy()))
    D = max(delays)
    for k, (s, y) in enumerate(zip(rig.samples, _delayed(rig.samples, delays))):
        report = delayed.update(s.theta, s.dtheta, 0.0, y)
        assert report.status is Status.OPTIMAL, report.message
        if k >= D:  # everything taken D instants ago has arrived
            slot = delayed._slots[-1 - D]
            xi, cov = posteriors[k - D]
            np.testing.assert_allclose(slot.xi, xi, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(slot.cov, cov, rtol=1e-9, atol=1e-15)


def _observability_rank(ekf, F_of_k, C_of_k, steps=1000, every=10):
    """Rank of the stacked ``C_k Phi_k`` (scaled by the initial and the readings'
    standard deviations) over ``steps`` instants, and its smallest singular value
    over its largest."""
    n = ekf.nx
    S, W = np.diag(ekf.initial_sigma()), np.diag(1.0 / ekf.parts.r_sd)
    Phi, rows = np.eye(n), []
    for k in range(steps):
        Phi = F_of_k(k) @ Phi
        if k % every == every - 1:
            rows.append(W @ C_of_k(k) @ Phi @ S)
    sv = np.linalg.svd(np.vstack(rows), compute_uv=False)
    return int(np.sum(sv > 1e-8 * sv[0])), sv[-1] / sv[0]


@pytest.mark.parametrize("offsets", [False, True])
def test_the_disturbance_model_is_detectable(offsets):
    """At rest at home (the winches held) with the rig's sensors the augmented model
    without load-cell offsets is observable over 1 s (rank 18 of 18: no duplicated
    direction). With the offsets the stiffness factor trades with them and the
    support-axis force at rest (kappa T + o, kappa H T + d: rank 22 of 23); the
    moving winches of the open-loop rig separate them (23 of 23)."""
    ekf = ExtendedKalmanFilter(MODEL, load_cell_offsets=offsets)
    parts, n = ekf.parts, ekf.nx
    xi = np.r_[X_HOME, np.zeros(n - 9)]
    zero = np.zeros(5)
    J = np.array(parts.predict(xi, HOLD.theta, zero, 0.0)[1])
    C = np.array(parts.measure(xi, HOLD.theta, zero)[1])
    F = expm(1e-3 * J)
    rank, _ = _observability_rank(ekf, lambda k: F, lambda k: C)
    assert rank == (n - 1 if offsets else n) == (22 if offsets else 18)
    if offsets:
        import casadi as ca

        rig = open_loop_rig(MODEL, 1000)
        z, th, dth = ca.SX.sym("z", n), ca.SX.sym("th", 5), ca.SX.sym("dth", 5)
        jac = ca.Function("F", [z, th, dth], [ca.jacobian(parts.step(z, th, dth, 0.0), z)])
        xs = [rig.x0] + [s.x for s in rig.samples]

        def F_k(k):
            s = rig.samples[k]
            return np.array(jac(np.r_[xs[k], np.zeros(n - 9)], s.theta, s.dtheta))

        def C_k(k):
            s = rig.samples[k]
            return np.array(parts.measure(np.r_[xs[k + 1], np.zeros(n - 9)], s.theta, s.dtheta)[1])

        rank, ratio = _observability_rank(ekf, F_k, C_k)
        assert rank == n and ratio > 1e-4


def _rig_run(sensor_options, steps=2000, seed=3, **estimator_options):
    """The open-loop rig (winch lag) through an EKF started from its first readings:
    the first FAULT (time, channels), the last report, the angle error over the last
    second, the filter."""
    rig = open_loop_rig(MODEL, steps, seed=seed, winch_lag=3e-3, sensor_options=sensor_options)
    ekf = ExtendedKalmanFilter(MODEL, RigSensorOptions(**sensor_options), **estimator_options)
    ekf.reset(None)
    first, errors = None, []
    for s in rig.samples:
        report = ekf.update(s.theta, s.dtheta, 0.0, s.measurement)
        if report.status is Status.FAULT and first is None:
            first = (s.measurement.t, report.faults)
        if report.ready:
            errors.append(np.abs(s.x - ekf.state))
    return first, report, np.array(errors)[-1000:, :3].max(), ekf


def test_a_load_cell_offset_is_estimated_with_the_offset_states():
    """A 2 N zero offset on load cell 1 with the offset states on: no fault, the pose
    as good as without any offset (measured 1.9e-4 vs 1.3e-4 rad), the offsets
    estimated but for a multiple of the tensions at home, the part that trades with
    the stiffness factor (measured: within 0.25 N)."""
    offset = np.r_[2.0, 0, 0, 0, 0]
    opts = {"load_cell_offset": tuple(offset)}
    first, report, angle, ekf = _rig_run(opts, load_cell_offsets=True)
    assert first is None and report.status is Status.OPTIMAL
    assert angle < 3e-4
    u = HOLD.tensions / np.linalg.norm(HOLD.tensions)
    e = ekf.load_cell_offsets - offset
    assert np.abs(e - u * (u @ e)).max() < 0.5


def test_a_load_cell_offset_is_flagged_without_the_offset_states():
    """Without offset states a 2 N offset on load cell 1 is flagged by the NIS
    monitor within 0.5 s: one that appears at 1 s within 0.1 s (measured: 0.06 to
    0.08 s over three seeds), one there from the start when the monitor's warm-up
    ends (0.5 s). The filter goes on with the other cells. The offset spreads over
    the cells' innovations through the pose, so the cell named is not cell 1
    (measured: 3): the monitor detects, it does not isolate; the pose degrades to
    4.2e-4 rad (1.3e-4 without the offset)."""
    for seed in (3, 4):
        opts = {"fault": "load cell 1", "fault_kind": "offset", "fault_size": 2.0,
                "fault_time": 1.0}  # fmt: skip
        first, report, angle, _ = _rig_run(opts, steps=1300, seed=seed)
        assert first is not None and 1.0 < first[0] <= 1.1, first
        assert all(name.startswith("load cell") for name in first[1])
        assert report.status is Status.FAULT and angle < 1e-3
    first, report, _, _ = _rig_run({"load_cell_offset": (2.0, 0, 0, 0, 0)}, steps=700)
    assert first is not None and 0.5 <= first[0] <= 0.51
    clean, report, _, _ = _rig_run({}, steps=800)  # no offset: no alarm
    assert clean is None and report.status is Status.OPTIMAL


@pytest.mark.parametrize(
    "fault, kind, size, within",
    [("load cell 3", "stuck", 0.0, 0.05), ("IMU beta", "dropped", 0.0, 0.12),
     ("pressure", "offset", 2e4, 0.05)],
)  # fmt: skip
def test_a_dead_or_biased_sensor_is_flagged_and_stays_out(fault, kind, size, within):
    """A channel stuck, dropped (no reading for ``stale`` = 0.1 s) or offset from
    0.5 s on is flagged within ``within`` of it, named, and left out: the pose stays
    within 3e-4 rad; a channel failing the NIS test stays out (latched) until
    ``clear_faults``."""
    opts = {"fault": fault, "fault_kind": kind, "fault_time": 0.5, "fault_size": size}
    first, report, angle, ekf = _rig_run(opts, steps=1500)
    assert first is not None and 0.5 <= first[0] <= 0.5 + within, first
    assert first[1] == (fault,)
    assert report.status is Status.FAULT and report.faults == (fault,)
    assert fault in report.message and angle < 3e-4
    ekf.clear_faults()
    assert ekf.faults == ()


@pytest.mark.slow
def test_the_ekf_is_consistent_on_the_rig():
    """Ten seeded open-loop rig runs of 2 s with the rig study's servos (3 ms lag,
    20 rad/s), delays, multi-rate sensors and load-cell offsets (a 200-reading tare
    before each run, then estimated), the filter started from its first readings:
    the time-averaged NEES of the state and the NIS per reading inside their 95 %
    chi-square bands (measured: NEES 6.72 in [6.56, 11.81], NIS 0.924 in [0.760,
    1.272])."""
    c = filter_consistency(
        MODEL, 10, 2000, sensor_options=RIG_SENSORS, estimator_options=RIG_ESTIMATOR,
        tare_samples=200, **RIG_WINCH,
    )  # fmt: skip
    lo, hi = c.nees_band
    assert lo == pytest.approx(6.5647, abs=1e-3) and hi == pytest.approx(11.8136, abs=1e-3)
    assert lo <= c.nees_mean <= hi
    assert c.nis_band[0] <= c.nis_mean <= c.nis_band[1]
    assert c.consistent and set(c.statuses) <= {"OPTIMAL", "REJECTED"}
    assert c.statuses.get("REJECTED", 0) <= 10 * 10  # the initialisation's instants only


def test_consistency_rejects_bad_settings():
    with pytest.raises(OptionError, match="runs"):
        filter_consistency(MODEL, 1, 100)
    with pytest.raises(OptionError, match="bogus.*valid"):
        filter_consistency(MODEL, 2, 100, bogus=1)


def test_the_offset_free_pd_pressure_loop_has_no_steady_error_in_the_dead_zone():
    """A 0.3 V valve dead zone: the paper's PD stops at the zone's edge with a 1.5 kPa
    steady pressure error (the flow law gives no flow there); the offset-free PD's
    pressure disturbance d_P drives the voltage past it (measured: 0 Pa)."""
    gains = {"level": "acceleration", "Kp": 900.0, "Kd": 60.0}
    step = make_reference("step")
    errors = []
    for offset_free in (False, True):
        ekf = ExtendedKalmanFilter(MODEL, measurement="state")
        extra = {"estimator": ekf} if offset_free else {}
        res = simulate(
            STIFF, PDController(MODEL, offset_free=offset_free, **gains), step, 2.5, 1e-3,
            uncertainty="none", plant=Plant(STIFF, valve_dead_zone=0.3), **extra,
        )  # fmt: skip
        late = res.t >= 2.2
        errors.append(np.abs(res.x[late, 8] - res.pressure_ref[late]).max())
    assert errors[0] > 1000.0 and errors[1] < 10.0


def test_the_nmpc_tension_bounds_use_the_estimated_stiffness():
    """The plan's tensions (its bounds', the command's) are ``(1 + kappa)`` times the
    nominal cable law's, with kappa the estimate the offset-free NMPC is given."""
    from mpc.nmpc import NMPCController

    ctrl = NMPCController(MODEL, offset_free=True, disturbance_filter=0.0, inner="none")
    ref = make_reference("nod", amplitude=0.2, period=4.0)
    kappa = 0.2
    d = np.zeros(DISTURBANCE.size)
    d[DISTURBANCE.kappa] = kappa
    cmd = ctrl.step(0.0, X_HOME, ref, d)
    assert ctrl.kappa == pytest.approx(kappa)
    z1 = ctrl.plan[ctrl.ocp.nstage : ctrl.ocp.nstage + ctrl.ocp.nx]
    nominal = np.array(ctrl.ocp.tension(z1, 0.0)).ravel()
    np.testing.assert_allclose(cmd.tensions, (1 + kappa) * nominal, rtol=1e-12)
    p = MODEL.params
    assert np.all(cmd.tensions >= p.f_min - 1e-6) and np.all(cmd.tensions <= p.f_max + 1e-6)


def test_the_tare_finds_the_zero_offsets_and_the_filter_subtracts_them():
    """``Sensors.tare``: the mean of readings with the cables slack, the offsets to
    within 4 standard errors, from its own noise stream (the run's readings are the
    same with and without it). A filter given the zero on readings with offsets is
    the filter without either, to rounding."""
    from mpc.estimation import Sensors

    offset = (2.0, -1.5, 1.0, -0.5, 0.0)
    sensors = Sensors(MODEL, "rig", seed=5, load_cell_offset=offset)
    zero, se = sensors.tare(400)
    np.testing.assert_allclose(se, 0.5 / 20.0)
    assert np.all(np.abs(zero - offset) < 4 * se)
    np.testing.assert_array_equal(sensors.tare(400)[0], zero)  # seeded
    with pytest.raises(OptionError, match="samples"):
        sensors.tare(0)
    with_offsets = open_loop_rig(MODEL, 200, seed=5, sensor_options={"load_cell_offset": offset})
    without = open_loop_rig(MODEL, 200, seed=5)
    tared, plain = ExtendedKalmanFilter(MODEL), ExtendedKalmanFilter(MODEL)
    tared.load_cell_zero = offset
    for ekf in (tared, plain):
        ekf.reset(None)
    for a, b in zip(with_offsets.samples, without.samples):
        tared.update(a.theta, a.dtheta, 0.0, a.measurement)
        plain.update(b.theta, b.dtheta, 0.0, b.measurement)
    np.testing.assert_allclose(tared.xi, plain.xi, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(tared.load_cell_zero, offset)
    with pytest.raises(OptionError, match="load_cell_zero"):
        tared.load_cell_zero = (200.0, 0, 0, 0, 0)


@pytest.mark.parametrize("fault, kind", [("load cell 2", "stuck"), ("support length", "dropped")])
def test_the_loop_keeps_its_bounds_with_a_dead_sensor(fault, kind):
    """The offset-free PD on the rig (servos, delays, multi-rate sensors, offsets
    with a tare, hysteresis, dead zone) with a channel that dies at 1.5 s: the
    estimator names it, the run ends without divergence, every tension and the
    pressure within their bounds, the head within 5 mm and 0.01 rad."""
    from mpc.study import StudySettings, simulate_settings

    s = StudySettings(
        sensors="rig", t_final=3.0, seed=2, uncertainty="none",
        sensor_options={"fault": fault, "fault_kind": kind, "fault_time": 1.5},
    )  # fmt: skip
    ctrl = PDController(MODEL, level="acceleration", Kp=900.0, Kd=60.0, offset_free=True,
                        winch_lag=RIG_WINCH["winch_lag"])  # fmt: skip
    res = simulate_settings(MODEL, ctrl, s, estimator="ekf")
    assert not res.diverged, res.reason
    est = res.metadata["estimation"]
    assert est["fault_channels"] == [fault] and 1.5 <= est["first_fault"] <= 1.7
    p = MODEL.params
    T_lo, T_hi = res.metadata["tension_range"]
    P_lo, P_hi = res.metadata["pressure_range"]
    assert p.f_min <= T_lo and T_hi <= p.f_max and p.P_min <= P_lo and P_hi <= p.P_max
    assert np.abs(res.x[:, :3] - res.q_r[:, :3]).max() < 0.01
    assert np.abs(res.x[:, 3] - res.q_r[:, 3]).max() < 5e-3
