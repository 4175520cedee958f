"""Identification (mpc.identification.fit): the parametric model against the model,
the Gauss-Newton derivatives against finite differences, recovery of a simulated
rig's parameters within their intervals, the identifiability report, the CLI."""

import dataclasses
import re
import subprocess

import numpy as np
import pytest

from cpppms_ocp import CpppmsModel, OptionError, Params
from cpppms_ocp.errors import ModelInputError
from cpppms_ocp.parametric import SYMBOLIC_FIELDS, ParametricModel
from cpppms_ocp.references import make_reference
from cpppms_ocp.results import Status
from mpc.estimation import Sensors
from mpc.identification import (
    ExperimentRecord,
    identify,
    parameter_set,
    record_experiment,
    save_record,
)
from mpc.identification.fit import _functions
from mpc.study import DEFAULT_CONTROLLERS, make_controller

NOMINAL = Params()
#: the record's plant: E, k_s, a, b, A_e and m_u off the nominal values
FACTORS = {"E": 1.04, "k_s": 0.97, "a": 1.05, "b": 0.96, "A_e": 1.06, "m_u": 1.03}
FIT = "E,k_s,a,b,A_e,m_u,load_cell_offset,imu_rate_bias"


def _truth_params():
    changes = {k: getattr(NOMINAL, k) * f for k, f in FACTORS.items()}
    changes["inertia"] = tuple(i * FACTORS["m_u"] for i in NOMINAL.inertia)
    return NOMINAL.replace(**changes)


@pytest.fixture(scope="module")
def rig_record():
    """1.5 s of the NMPC (built on the nominal model) nodding a plant whose
    parameters are off, read by the rig's sensors with load-cell offsets."""
    truth = CpppmsModel(_truth_params())
    ctrl = make_controller(CpppmsModel(NOMINAL), DEFAULT_CONTROLLERS["nmpc (rti)"])
    ref = make_reference("nod", amplitude=0.15, period=1.5)
    sensors = Sensors(truth, "rig", load_cell_offset=(2.0, -1.5, 1.0, -0.5, 0.0),
                      pressure_period=0.005, length_period=0.002, seed=4)  # fmt: skip
    rec, info = record_experiment(truth, ctrl, ref, 1.5, sensors=sensors)
    assert info["result"].status is Status.COMPLETED, info["result"].summary()
    return rec, sensors


def test_the_parametric_model_is_the_model_at_other_values():
    """Every symbolic field at a value off its nominal one gives the ODE and the
    tensions of a CpppmsModel built with those values (the inertia scaled with m_u)."""
    names = [n for n in SYMBOLIC_FIELDS if n != "P0"]
    pm = ParametricModel(NOMINAL, names)
    rng = np.random.default_rng(5)
    values = pm.nominal * (1 + rng.uniform(-0.1, 0.1, len(names)))
    changes = dict(zip(names, values))
    changes["inertia"] = tuple(np.array(NOMINAL.inertia) * changes["m_u"] / NOMINAL.m_u)
    model = CpppmsModel(dataclasses.replace(NOMINAL, **changes))
    x = np.r_[0.05, -0.03, 0.02, 0.39, 0.1, -0.2, 0.3, 0.01, 3.1e5]
    theta = np.array(model.winch_angles(x[:4], x[4:8], np.full(5, 100.0))).ravel()
    for U in (2.5, -3.0):
        u = np.r_[theta, U]
        np.testing.assert_allclose(
            np.array(pm.ode(x, u, values, np.zeros(5))).ravel(),
            np.array(model.ode(x, u)).ravel(), rtol=1e-12, atol=1e-9,
        )  # fmt: skip
    np.testing.assert_allclose(np.array(pm.tensions(x[:4], x[4:8], theta, values, 0)).ravel(),
                               100.0, rtol=1e-12)  # fmt: skip
    with pytest.raises(OptionError, match="cannot be symbols; valid: E"):
        ParametricModel(NOMINAL, ["Ra"])


def test_the_gauss_newton_gradient_and_hessian_are_the_costs_derivatives(rig_record):
    """One segment's accumulated gradient J^T r equals the central finite difference
    of its cost along random directions of [x0, p], and its end-state sensitivity
    the finite difference of its end state."""
    rec, _ = rig_record
    pars = parameter_set("E,a,A_e,load_cell_offset_2,imu_rate_bias_y", NOMINAL)
    rows, n_p = 20, len(pars)
    fns = _functions(NOMINAL, pars, 1e-3, 2, rows, False)
    nz = 9 + n_p
    k0 = 200
    cmd = rec.commands[k0 : k0 + rows]
    theta_m = rec.commands[k0 - 1 : k0 + rows - 1, :5] + rec.commands[k0 - 1 : k0 + rows - 1,
                                                                     5:10] * 1e-3  # fmt: skip
    Y = rec.channels[k0 : k0 + rows, 5:]
    W = np.where(np.isfinite(Y), 1.0 / np.r_[[0.5] * 5, 1e-4, 500, [2e-3] * 3, [0.01] * 3], 0)
    p0 = np.array([q.nominal for q in pars]) + np.array([0, 0, 0, 0.3, 0.002])
    x0 = np.r_[rec.channels[k0, 12:15], rec.channels[k0, 10], 0.1, 0.2, 0.0, 0.0, 2.9e5]
    x0 = np.where(np.isfinite(x0), x0, [0, 0, 0, 0.4, 0, 0, 0, 0, 2.9e5])
    data = [cmd[:, :5].T, cmd[:, 5:10].T, cmd[:, 10:].T, theta_m.T, np.nan_to_num(Y).T, W.T]

    def run(x, p):
        P = np.tile(p[:, None], (1, rows))
        out = fns.seg(x, np.hstack([np.eye(9), np.zeros((9, n_p))]), np.zeros((nz, nz)),
                      np.zeros(nz), 0.0, *data, P, np.full((1, rows), np.inf))  # fmt: skip
        return [np.array(o) for o in out]

    def cost(x, p):
        out = fns.seg_eval(
            x, 0.0, *data, np.tile(p[:, None], (1, rows)), np.full((1, rows), np.inf)
        )
        return float(out[1]), np.array(out[0]).ravel()

    x_end, S, H, g, c, _ = run(x0, p0)
    assert c.item() == pytest.approx(cost(x0, p0)[0], rel=1e-12)
    scale = np.r_[[1e-3] * 3, 1e-4, [1e-2] * 4, 100.0, [q.scale * 1e-3 for q in pars]]
    rng = np.random.default_rng(0)
    for _ in range(3):
        d = rng.standard_normal(nz) * scale * 0.05
        cp, ep = cost(x0 + d[:9], p0 + d[9:])
        cm, em = cost(x0 - d[:9], p0 - d[9:])
        np.testing.assert_allclose((cp - cm) / 2, g.ravel() @ d, rtol=2e-5)
        np.testing.assert_allclose((ep - em) / 2, S @ d, rtol=1e-5, atol=1e-12)
    assert np.allclose(H, H.T) and np.all(np.linalg.eigvalsh(H) > -1e-9 * np.abs(H).max())


def test_a_rig_record_gives_its_parameters_within_their_intervals(rig_record):
    """1.5 s of the rig: the fit converges, its residual scale is 1 within its
    sampling error, and every parameter's truth (the plant's, the load cells'
    offsets, the IMU's bias) lies within 4 standard errors of its estimate."""
    rec, sensors = rig_record
    res = identify(rec, FIT)
    assert res.status is Status.OPTIMAL, res.message
    assert 0.95 < res.residual_scale < 1.05
    truth = {k: getattr(_truth_params(), k) for k in FACTORS}
    truth.update({f"load_cell_offset_{i + 1}": v for i, v in enumerate(
        (2.0, -1.5, 1.0, -0.5, 0.0))})  # fmt: skip
    truth.update({f"imu_rate_bias_{a}": b for a, b in zip("xyz", sensors.bias)})
    z = [(res.estimate(n) - v) / res.std[res.names.index(n)] for n, v in truth.items()]
    assert np.max(np.abs(z)) < 4.0, dict(zip(truth, np.round(z, 2)))
    # E, k_s and m_u to a fraction of a percent from 1.5 s
    for n in ("E", "k_s", "m_u"):
        assert abs(res.estimate(n) / truth[n] - 1) < 5e-3, n
    assert res.identifiability["rank"] == len(res.names)
    ci = res.intervals
    assert np.all(ci[:, 0] < res.estimates) and np.all(res.estimates < ci[:, 1])
    assert np.allclose(np.diag(res.correlation), 1.0)
    p = res.params
    assert p.E == pytest.approx(res.estimate("E")) and p.inertia[0] == pytest.approx(
        NOMINAL.inertia[0] * res.estimate("m_u") / NOMINAL.m_u)  # fmt: skip
    assert set(res.whiteness) == set(res.whiteness) and all(
        w["samples"] > 0 for w in res.whiteness.values())  # fmt: skip


def test_e_and_every_cable_stiffness_cannot_be_told_apart(rig_record):
    """E scales all five cables as a common stiffness error does: the set is
    reported unidentifiable, with the combination named, and no fit."""
    rec, _ = rig_record
    res = identify(rec, "E,stiffness,k_s")
    assert res.status is Status.UNIDENTIFIABLE
    assert res.identifiability["rank"] == len(res.names) - 1
    combo = res.identifiability["combinations"][0]
    assert "E" in combo and all(f"stiffness_{i}" in combo for i in range(1, 6))
    assert "not separable" in combo and "k_s" not in combo.split("(")[0]
    assert "cannot separate" in res.message and res.iterations == 0
    with pytest.raises(OptionError, match="no identified parameters"):
        _ = res.params


def test_bad_fits_are_refused_with_the_valid_values(rig_record):
    rec, _ = rig_record
    with pytest.raises(OptionError, match="unknown parameter 'Ra'; valid: E, mu"):
        identify(rec, "E,Ra")
    with pytest.raises(OptionError, match="unknown parameter 'load_cell_offset_9'"):
        identify(rec, "load_cell_offset_9")
    with pytest.raises(OptionError, match="loss = 'l1' is not valid; valid: least_squares, huber"):
        identify(rec, "E", loss="l1")
    with pytest.raises(OptionError, match="prior for 'k_s', not a parameter"):
        identify(rec, "E", priors={"k_s": (1e4, 100.0)})
    with pytest.raises(OptionError, match=r"bounds of E = \(1e\+10, 2e\+10\) Pa must"):
        identify(rec, "E", bounds={"E": (1e10, 2e10)})
    with pytest.raises(OptionError, match="'E' is named twice"):
        identify(rec, "E,E")
    t = rec.t.copy()
    t[5:] += 0.5e-3
    bent = ExperimentRecord(t, rec.commands, rec.channels, rec.metadata)
    with pytest.raises(ModelInputError, match="row 6: the fit needs rows on a uniform grid"):
        identify(bent, "E")


def test_cpppms_identify_writes_estimates_and_a_params_table(rig_record, tmp_path):
    rec, _ = rig_record
    data = save_record(tmp_path / "r.npz", rec)
    out, toml = tmp_path / "id", tmp_path / "p" / "identified.toml"
    cmd = ["cpppms", "identify", data, "--params", FIT, "--write-params", str(toml),
           "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "identification: optimal" in proc.stdout
    for name in ("identification.json", "estimates.md", "fit_channels.png", "intervals.png"):
        assert (out / name).is_file(), name
    import json

    info = json.loads((out / "identification.json").read_text())
    E = next(p for p in info["parameters"] if p["name"] == "E")
    assert Params.from_toml(toml, table="params").E == pytest.approx(E["estimate"], rel=1e-12)
    cmd = ["cpppms", "identify", data, "--params", "E,bogus", "--out", str(tmp_path / "x")]
    bad = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1
    assert bad.stderr.startswith("cpppms: error: unknown parameter 'bogus'")
    assert not (tmp_path / "x").exists()


def test_every_force_and_the_load_cells_common_gain_scale_together(rig_record):
    """Without one absolute force the record cannot tell a common scale of every
    force (mass and inertia, spring, muscle, valve area, cable stiffness) from the
    load cells' common gain: the combination is named, with every member equal in
    relative terms."""
    rec, _ = rig_record
    res = identify(rec, "m_u,E,k_s,a,b,A_e,load_cell_gain")
    assert res.status is Status.UNIDENTIFIABLE
    combo = res.identifiability["combinations"][0]
    coef = {m.group(2): float(m.group(1)) for m in re.finditer(r"([+-]\d\.\d\d) (\w+)", combo)}
    for name in ("m_u", "E", "k_s", "b", "A_e"):
        assert abs(abs(coef[name]) - 1) < 0.1, (name, combo)
    for i in range(1, 6):
        assert abs(coef[f"load_cell_gain_{i}"] + np.sign(coef["E"])) < 0.1, combo


def test_the_fits_hysteresis_is_the_plants():
    """With ``hysteresis`` the fit's ODE has the plant's Bouc-Wen state: at the
    plant's eta, width and dead zone it is the plant's ODE (no model uncertainty),
    and its Jacobians are the ODE's central differences."""
    from mpc.identification.fit import model_functions, state_size
    from mpc.plant import Plant

    eta, width, dead = 0.03, 2e-3, 0.3
    pars = parameter_set("a,dead_zone,hysteresis,hysteresis_width", NOMINAL)
    assert state_size(pars) == 10 and state_size(pars[:2]) == 9
    f = model_functions(NOMINAL, pars)["f"]
    model = CpppmsModel(NOMINAL)
    plant = Plant(model, hysteresis=eta, hysteresis_width=width, valve_dead_zone=dead)
    p = np.array([NOMINAL.a, dead, eta, width])
    rng = np.random.default_rng(11)
    for _ in range(4):
        x = np.r_[rng.uniform(-0.05, 0.05, 3), 0.39, rng.uniform(-0.2, 0.2, 4), 3.1e5,
                  rng.uniform(-0.9, 0.9)]  # fmt: skip
        theta = np.array(model.winch_angles(x[:4], x[4:8], np.full(5, 100.0))).ravel()
        U = rng.uniform(-4.0, 4.0)
        dx, f_x, f_p = (np.array(v) for v in f(x, theta, U, p))
        np.testing.assert_allclose(dx.ravel(), np.array(plant.ode(x, theta, U, 0)).ravel(),
                                   rtol=1e-10, atol=1e-9)  # fmt: skip
        for j, h in ((9, 1e-6), (7, 1e-7), (3, 1e-7)):
            e = np.zeros(10)
            e[j] = h
            fd = (np.array(f(x + e, theta, U, p)[0]) - np.array(f(x - e, theta, U, p)[0])) / 2 / h
            np.testing.assert_allclose(f_x[:, j], fd.ravel(), rtol=1e-5, atol=1e-6)
        for j, h in ((2, 1e-6), (3, 1e-9)):
            e = np.zeros(4)
            e[j] = h
            fd = (np.array(f(x, theta, U, p + e)[0]) - np.array(f(x, theta, U, p - e)[0])) / 2 / h
            np.testing.assert_allclose(f_p[:, j], fd.ravel(), rtol=1e-5, atol=1e-6)
    with pytest.raises(OptionError, match="hysteresis_width needs hysteresis"):
        parameter_set("a,hysteresis_width", NOMINAL)


def test_a_record_with_hysteresis_and_a_dead_zone_gives_them_back():
    """2 s of the NMPC along the circle on a plant with the muscle's 3 % Bouc-Wen loop
    and a 0.3 V dead zone: with both in the fit it converges at a residual scale of
    1 and every truth lies within 4 standard errors; without the loop the same fit
    cannot follow the record (its residual scale is above 1.5, or it fails)."""
    from mpc.plant import Plant

    truth = CpppmsModel(_truth_params())
    ctrl = make_controller(CpppmsModel(NOMINAL), DEFAULT_CONTROLLERS["nmpc (rti)"])
    sensors = Sensors(truth, "rig", pressure_period=0.005, length_period=0.002, seed=2)
    plant = Plant(truth, hysteresis=0.03, valve_dead_zone=0.3)
    rec, info = record_experiment(truth, ctrl, make_reference("circle"), 2.0, sensors=sensors,
                                  plant=plant)  # fmt: skip
    assert info["result"].status is Status.COMPLETED, info["result"].summary()
    fit = "E,k_s,a,b,A_e,m_u,imu_rate_bias,dead_zone,hysteresis"
    res = identify(rec, fit)
    assert res.status is Status.OPTIMAL, res.message
    assert 0.95 < res.residual_scale < 1.05
    values = {n: getattr(truth.params, n) for n in FACTORS}
    values.update({"dead_zone": 0.3, "hysteresis": 0.03})
    values.update({f"imu_rate_bias_{a}": b for a, b in zip("xyz", sensors.bias)})
    z = {n: (res.estimate(n) - v) / res.std[res.names.index(n)] for n, v in values.items()}
    assert max(abs(v) for v in z.values()) < 4.0, z
    plain = identify(rec, fit.removesuffix(",hysteresis"))
    assert plain.status is not Status.OPTIMAL or plain.residual_scale > 1.5, (
        plain.message, plain.residual_scale)  # fmt: skip


def test_a_parameter_held_at_its_bound_does_not_stop_the_fit(rig_record):
    """A plant without hysteresis or dead zone: both start at their lower bound 0.
    The fit converges with each at its bound or within 4 standard errors of 0 (a
    step that leaves a bound holds that parameter there; clipping it instead broke
    the line search), the others as without them."""
    rec, _ = rig_record
    res = identify(rec, FIT + ",dead_zone,hysteresis")
    assert res.status is Status.OPTIMAL, res.message
    for name in ("dead_zone", "hysteresis"):
        v, s = res.estimate(name), res.std[res.names.index(name)]
        assert name in res.active_bounds or abs(v) < 4 * s, (name, v, s, res.active_bounds)
    ref = identify(rec, FIT)
    for name in ("E", "k_s", "m_u"):
        assert res.estimate(name) == pytest.approx(ref.estimate(name), rel=2e-3), name
