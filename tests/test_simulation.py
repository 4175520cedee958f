"""Plant integration, controllers, simulator and study (issue 5)."""

import casadi as ca
import numpy as np
import pytest

from cpppms_ocp import CpppmsModel, OptionError
from cpppms_ocp.references import make_reference
from mpc import (
    PDController,
    Plant,
    SimulationResult,
    SlidingModeController,
    linearize_closed_loop,
    simulate,
)
from mpc.controllers import pressure_loop
from mpc.plant import rk4_stability_margin
from mpc.study import DEFAULT_CONTROLLERS, StudyConfig, make_controller, metrics, run_compare

NOD = make_reference("nod", amplitude=0.2, period=4.0)


@pytest.fixture(scope="module")
def controllers(model):
    return {name: make_controller(model, spec) for name, spec in DEFAULT_CONTROLLERS.items()}


def _hold_home(model):
    pd = PDController(model)
    q = model.home
    x = np.concatenate([q, np.zeros(4), [3e5]])
    cmd = pd.step(0.0, x, (q, np.zeros(4), np.zeros(4)))
    x[8] = cmd.pressure_ref
    return x, cmd


# ------------------------------------------------------------------ plant integration
def test_rk4_substep_is_inside_the_stability_region(model, rng):
    x, cmd = _hold_home(model)
    assert rk4_stability_margin(model, x, cmd.u, 2.5e-4) < 0.05
    # stiffer (shorter) cables near the top of the range, tilted: still well inside
    for _ in range(5):
        q = np.array([rng.uniform(-1, 1), rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), 0.47])
        S = np.array(model.cable_lengths(q).full()).ravel()
        u = np.append((S - 0.01) / model.params.R_p, 0.0)  # 1 cm stretch: ~240 N
        xx = np.concatenate([q, rng.normal(size=4), [3e5]])
        assert rk4_stability_margin(model, xx, u, 2.5e-4) < 0.1


@pytest.mark.parametrize("hold", ["feedforward", "zoh"])
def test_rk4_step_matches_cvodes(model, hold):
    x0, cmd = _hold_home(model)
    x0 = x0 + np.array([0.0, 0.02, -0.01, 0.001, 0.1, -0.2, 0.1, 0.01, 2e3])
    plant = Plant(model, substep=2.5e-4)
    dt = 0.01
    x_rk4 = plant.stepper(dt, hold)(x0, cmd.theta, cmd.dtheta, 2.0, [0.3, 0.7])[0]
    xs, ts = ca.SX.sym("x", 9), ca.SX.sym("t")
    rate = cmd.dtheta if hold == "feedforward" else np.zeros(5)
    ode = plant.ode(xs, ca.DM(cmd.theta) + ca.DM(rate) * ts, 2.0, ca.DM([0.3, 0.7]))
    F = ca.integrator(
        "F",
        "cvodes",
        {"x": xs, "t": ts, "ode": ode},
        0.0,
        dt,
        {"abstol": 1e-11, "reltol": 1e-11, "max_num_steps": 100000},
    )
    x_ref = np.array(F(x0=x0)["xf"].full()).ravel()
    scale = np.array([1, 1, 1, 1, 10, 10, 10, 10, 1e5])
    # RK4 at 0.25 ms over 10 ms: within 1e-6 of the state scale (about 1e-6 rad/s on rates)
    assert np.max(np.abs(x_rk4 - x_ref) / scale) < 1e-6


def test_uncertainty_scales_mass_and_bias(model):
    plant = Plant(model, compile=False)
    x, cmd = _hold_home(model)
    x[4:8] = [0.1, 0.2, -0.1, 0.0]
    d0 = np.array(plant.ode(x, cmd.theta, cmd.U, [0.0, 0.0]).full()).ravel()
    d1 = np.array(plant.ode(x, cmd.theta, cmd.U, [1.0, 0.0]).full()).ravel()
    # pure mass scaling divides the acceleration by 1.05
    np.testing.assert_allclose(d1[4:8], d0[4:8] / 1.05, rtol=1e-10)


# ------------------------------------------------------------------ controller laws
def test_pd_law_known_answer(model):
    pd = PDController(model, Kp=[20, 30, 40, 50], Kd=[1, 2, 3, 4])
    q = np.array([0.1, 0.2, -0.1, 0.41])
    dq = np.array([0.05, -0.1, 0.2, 0.01])
    q_r, dq_r, ddq_r = q + 0.01, dq - 0.02, np.array([0.3, -0.2, 0.1, 0.05])
    x = np.concatenate([q, dq, [3e5]])
    w = np.array(pd.law(x, q_r, dq_r, ddq_r, pd.gain_vector())[0].full()).ravel()
    M = np.array(model.mass_matrix(q).full())
    b = np.array(model.bias(q, dq).full()).ravel()
    expected = (
        b
        + M @ ddq_r
        - np.array([20, 30, 40, 50]) * (q - q_r)
        - np.array([1, 2, 3, 4]) * (dq - dq_r)
    )
    np.testing.assert_allclose(w, expected, rtol=1e-12)
    acc = PDController(model, level="acceleration", Kp=900, Kd=60)
    w = np.array(acc.law(x, q_r, dq_r, ddq_r, acc.gain_vector())[0].full()).ravel()
    np.testing.assert_allclose(w, M @ (ddq_r - 900 * (q - q_r) - 60 * (dq - dq_r)) + b, rtol=1e-12)


def test_smc_law_known_answer(model):
    """Eq. 43-47 with sig(x)^p = sign(x)|x|^p and tau0 from ddq_r, in numpy."""
    smc = SlidingModeController(model)
    p_, C1, nb = 25 / 23, np.full(4, 1.2), (150.0, 1.0, 1.0)
    q = np.array([0.1, 0.2, -0.1, 0.41])
    dq = np.array([0.05, -0.1, 0.2, 0.01])
    q_r, dq_r, ddq_r = q - 0.003, dq + 0.004, np.array([0.3, -0.2, 0.1, 0.05])
    x = np.concatenate([q, dq, [3e5]])
    w, s_out = (np.array(v.full()).ravel() for v in smc.law(x, q_r, dq_r, ddq_r, smc.gain_vector()))
    sig = lambda v, a: np.sign(v) * np.abs(v) ** a  # noqa: E731
    e, de = q - q_r, dq - dq_r
    s = e + C1 * sig(de, p_)
    M = np.array(model.mass_matrix(q).full())
    b = np.array(model.bias(q, dq).full()).ravel()
    tau0 = b + M @ ddq_r
    u0 = -(1 / p_) * M @ (sig(de, 2 - p_) / C1)
    v = s @ np.diag(C1 * np.abs(de) ** (p_ - 1)) @ np.linalg.inv(M)
    rho = nb[0] + nb[1] * np.linalg.norm(q) + nb[2] * dq @ dq
    u1 = -(1 / p_) * v / np.linalg.norm(v) * (np.linalg.norm(s) * np.linalg.norm(v) * rho)
    np.testing.assert_allclose(s_out, s, rtol=1e-12)
    np.testing.assert_allclose(w, tau0 + u0 + u1, rtol=1e-10)


def test_pressure_loop_eq52():
    f = ca.Function("pl", [ca.SX.sym("Pr"), ca.SX.sym("P")], [])
    Pr, P = ca.SX.sym("Pr"), ca.SX.sym("P")
    f = ca.Function("pl", [Pr, P], [pressure_loop(Pr, P, 2e-4, 1.5e-4, 10.0)])
    assert float(f(3e5, 3.1e5)) == pytest.approx(2e-4 * -1e4)  # P_r - P <= 0: k1
    assert float(f(3e5, 2.9e5)) == pytest.approx(1.5e-4 * 1e4)  # P_r - P > 0: k2
    assert float(f(5e5, 1e5)) == 10.0 and float(f(1e5, 5e5)) == -10.0  # saturation


def test_step_is_one_function_with_allocation(model, controllers):
    ctrl = controllers["pd (paper)"]
    x, _ = _hold_home(model)
    ref = (model.home, np.zeros(4), np.zeros(4))
    cmd = ctrl.step(0.0, x, ref)
    assert isinstance(ctrl.step_function, ca.Function)
    res = ctrl.allocator.solve(x[:4], x[4:8], cmd.w)
    np.testing.assert_allclose(cmd.tensions, res.tensions, rtol=1e-9)
    np.testing.assert_allclose(cmd.theta, res.theta, rtol=1e-12)
    # the feed-forward rate is the derivative of the inverse law along the motion with
    # the tensions held; the damping term's own rate (mu / (E A_a) ~ 1e-5) is left out
    x[4:8] = [0.1, -0.2, 0.3, 0.01]
    cmd = ctrl.step(0.0, x, ref)
    h = 1e-6
    th = lambda qq: np.array(model.winch_angles(qq, x[4:8], cmd.tensions).full()).ravel()  # noqa: E731
    fd = (th(x[:4] + h * x[4:8]) - th(x[:4] - h * x[4:8])) / (2 * h)
    np.testing.assert_allclose(cmd.dtheta, fd, rtol=1e-4, atol=1e-6)


# ------------------------------------------------------------------ closed loop
@pytest.mark.parametrize("name", list(DEFAULT_CONTROLLERS))
def test_each_controller_tracks_a_slow_nod_on_the_nominal_plant(model, controllers, name):
    res = simulate(model, controllers[name], NOD, 4.0, 1e-3, uncertainty="none")
    e, de = res.errors()
    assert not res.diverged, res.reason
    assert np.max(np.abs(e[:, :3])) < 2e-3  # rad
    assert np.max(np.abs(e[:, 3])) < 1e-3  # m
    m = metrics(res, model.params)
    assert m["tension_violation"] == 0.0 and m["pressure_violation"] == 0.0


@pytest.mark.parametrize("robust", ["printed", "boundary"])
def test_sliding_variable_decays_on_the_nominal_plant(model, robust):
    opts = {} if robust == "printed" else DEFAULT_CONTROLLERS["smc (tuned)"]
    opts = {k: v for k, v in opts.items() if k != "kind"}
    smc = SlidingModeController(model, **opts)
    ref = make_reference("step", target=[0.0, 0.0, 0.0, 0.4])  # hold home
    x0, _ = _hold_home(model)
    x0[:4] += [0.0, 0.01, -0.01, 0.0]  # start 10 mrad off
    res = simulate(model, smc, ref, 1.5, 1e-3, uncertainty="none", x0=x0)
    assert not res.diverged, res.reason
    q_r = np.tile(model.home, (len(res.t), 1))
    C1 = smc.C1
    e, de = res.q - q_r, res.dq
    s = e + C1 * np.sign(de) * np.abs(de) ** smc.p
    norms = np.linalg.norm(s, axis=1)
    assert norms[-1] < 0.5 * norms[0]
    assert np.all(np.isfinite(norms))


def test_diverging_run_is_reported_not_raised(model, controllers):
    res = simulate(model, controllers["pd (paper)"], make_reference("circle"), 3.0, 1e-2)
    assert res.diverged and 0.0 < res.diverged_at < 3.0
    assert res.reason
    assert np.all(np.isfinite(res.x)) and len(res.t) > 0
    # the linear analysis predicts it: unstable at 10 ms, stable at 1 ms
    assert not linearize_closed_loop(model, controllers["pd (paper)"], 1e-2).stable
    assert linearize_closed_loop(model, controllers["pd (paper)"], 1e-3).stable
    assert linearize_closed_loop(model, controllers["pd (tuned)"], 1e-2).stable


def test_simulation_round_trips_through_npz(model, controllers, tmp_path):
    res = simulate(model, controllers["pd (tuned)"], NOD, 0.5, 1e-3, seed=3)
    files = res.save(tmp_path, "run")
    assert files == [str(tmp_path / "run.npz"), str(tmp_path / "run.json")]
    back = SimulationResult.load(tmp_path / "run")
    for k in SimulationResult._arrays:
        np.testing.assert_array_equal(getattr(back, k), getattr(res, k))
    assert back.metadata == res.metadata and back.diverged == res.diverged


def test_seeded_uncertainty_is_reproducible(model, controllers):
    a = simulate(model, controllers["pd (tuned)"], NOD, 0.3, 1e-3, seed=5)
    b = simulate(model, controllers["pd (tuned)"], NOD, 0.3, 1e-3, seed=5)
    c = simulate(model, controllers["pd (tuned)"], NOD, 0.3, 1e-3, seed=6)
    np.testing.assert_array_equal(a.x, b.x)
    assert np.max(np.abs(a.x - c.x)) > 0


@pytest.mark.slow
def test_study_writes_table_figures_and_runs(tmp_path):
    cfg = StudyConfig.from_mapping(
        {
            "study": {"t_final": 0.5, "pose_instants": [0.1, 0.25, 0.4, 0.45]},
            "controllers": {
                "smc (tuned)": DEFAULT_CONTROLLERS["smc (tuned)"],
                "pd (tuned)": DEFAULT_CONTROLLERS["pd (tuned)"],
            },
        }
    )
    res = run_compare(cfg, tmp_path)
    assert (tmp_path / "table.md").exists() and (tmp_path / "table.csv").exists()
    assert (tmp_path / "fig12_angle_errors.png").stat().st_size > 1000
    assert len(list((tmp_path / "runs").glob("*.npz"))) == 2
    assert "(e_s - e_p)/e_p" in res.markdown()
    # Fig. 19: the poses at the configured instants, in the files the study lists
    from PIL import Image

    fig19 = tmp_path / "fig19_poses.png"
    assert str(fig19) in res.files
    with Image.open(fig19) as image:
        assert image.size[0] > 1000 and image.text["Description"] == (
            "instants (s): 0.1, 0.25, 0.4, 0.45"
        )


def test_fig19_draws_the_instants_and_names_a_diverged_run(tmp_path):
    """Fig. 19 (analysis.view.poses_figure): one panel per run and instant; a run
    that diverged before an instant, or whose record ended, is named there, not
    drawn; bad instants are refused."""
    import dataclasses

    from PIL import Image

    from analysis.view import PAPER_INSTANTS, poses_figure

    run = simulate(model := CpppmsModel(), PDController(model), NOD, 0.2, 1e-2)
    stopped = dataclasses.replace(run, diverged=True, diverged_at=0.1, reason="test")
    out = tmp_path / "f19.png"
    assert poses_figure({"pd": run, "stopped": stopped}, out, instants=(0.05, 0.15, 1.0)) == [
        str(out)
    ]
    with Image.open(out) as image:
        assert image.text["Description"] == "instants (s): 0.05, 0.15, 1"
    assert PAPER_INSTANTS == (1.6, 3.3, 6.6, 8.3)  # the paper's Fig. 19
    for bad, match in (([], "finite times"), ([0.2, 0.1], "must increase"), ([-1.0], ">= 0")):
        with pytest.raises(OptionError, match=match):
            poses_figure({"pd": run}, out, instants=bad)
    with pytest.raises(OptionError, match="must end in .png"):
        poses_figure({"pd": run}, tmp_path / "f.gif")
    with pytest.raises(TypeError, match="run records"):
        poses_figure({"pd": "not a run"}, out)
    with pytest.raises(OptionError, match="pose_instants = \\[0.2, 0.1\\] s must increase"):
        StudyConfig.from_mapping({"study": {"pose_instants": [0.2, 0.1]}})


# ------------------------------------------------------------------ bad configs
def test_bad_configs_raise(model):
    with pytest.raises(OptionError, match=r"unknown option\(s\) \['gain'\] for PDController"):
        PDController(model, gain=3)
    with pytest.raises(OptionError, match=r"Kp = \[-1.0, -1.0, -1.0, -1.0\] must be > 0"):
        PDController(model, Kp=-1)
    with pytest.raises(OptionError, match=r"p = 2.5 must be in \(1, 2\)"):
        SlidingModeController(model, p=2.5)
    with pytest.raises(OptionError, match=r"level = 'torque' is not valid"):
        PDController(model, level="torque")
    pd = PDController(model)
    with pytest.raises(OptionError, match=r"dt_control = 0 s must be > 0"):
        simulate(model, pd, NOD, 1.0, 0.0)
    with pytest.raises(OptionError, match=r"hold = 'foh' is not valid; valid: feedforward, zoh"):
        simulate(model, pd, NOD, 1.0, 1e-3, hold="foh")
    with pytest.raises(OptionError, match=r"unknown option\(s\) \['dt'\] for config: \[study\]"):
        StudyConfig.from_mapping({"study": {"dt": 0.1}})
    with pytest.raises(OptionError, match=r"unknown table\(s\) \['smc'\]"):
        StudyConfig.from_mapping({"smc": {}})
    with pytest.raises(OptionError, match=r"needs kind = one of smc, pd, nmpc"):
        StudyConfig.from_mapping({"controllers": {"x": {"kind": "lqr"}}})
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['mass'\]"):
        StudyConfig.from_mapping({"params": {"mass": 3}})
