"""The trajectory OCP (mpc.trajectory) and the converged NMPC (mode "sqp").

Small problems (few intervals, interpreted derivatives) so the suite stays fast; the
full-size claims are measured by benchmarks/trajectory.py (docs/trajectory.md).
"""

import dataclasses
import json

import casadi as ca
import numpy as np
import pytest

from cpppms_ocp import CpppmsModel, make_reference
from cpppms_ocp.cli import PLAN_INTEGRATORS, PLAN_OBJECTIVES, PLAN_SOLVERS, main
from cpppms_ocp.errors import ModelInputError, OptionError, SolverError
from cpppms_ocp.references import plan_reference
from cpppms_ocp.results import Status
from mpc.trajectory import (
    INTEGRATORS,
    OBJECTIVES,
    SOLVERS,
    TrajectoryOcp,
    TrajectoryOptions,
    TrajectorySolver,
    load_plan,
)
from mpc.trajectory.solve import solver_iterations

MODEL = CpppmsModel()
HOME = MODEL.home
TARGET = np.array([0.0, 0.2, 0.0, 0.39])


@pytest.fixture(scope="module")
def small_plan():
    opts = TrajectoryOptions(intervals=10, solver="ipopt", compile=False)
    solver = TrajectorySolver(TrajectoryOcp(MODEL, opts))
    return solver, solver.solve(HOME, TARGET)


def test_plan_reference_reproduces_a_quintic_exactly():
    # known answer: quintic Hermite pieces through a quintic's q, dq, ddq are the quintic
    t = np.linspace(0.0, 1.0, 6)

    def f(t):
        return np.stack([t**5 - 2 * t**3, 0.3 * t**4, 0.1 * t**2, 0.4 + 0 * t], -1)

    def df(t):
        return np.stack([5 * t**4 - 6 * t**2, 1.2 * t**3, 0.2 * t, 0 * t], -1)

    def ddf(t):
        return np.stack([20 * t**3 - 12 * t, 3.6 * t**2, 0.2 + 0 * t, 0 * t], -1)

    ref = plan_reference(t, f(t), df(t), ddf(t), t_start=0.5)
    tt = np.random.default_rng(0).uniform(0.0, 1.0, 25)
    q, dq, ddq = ref.sample(tt + 0.5)
    np.testing.assert_allclose(q, f(tt), atol=1e-12)
    np.testing.assert_allclose(dq, df(tt), atol=1e-11)
    np.testing.assert_allclose(ddq, ddf(tt), atol=1e-9)
    q0, dq0, _ = ref(0.0)  # before the start: the first node at rest
    np.testing.assert_allclose(q0, f(np.zeros(1))[0])
    np.testing.assert_allclose(dq0, 0.0)


def test_plan_reference_rejects_bad_nodes():
    t = np.linspace(0, 1, 3)
    q = np.zeros((3, 4))
    with pytest.raises(ModelInputError, match="increasing"):
        plan_reference(t[::-1], q, q, q)
    with pytest.raises(ModelInputError, match="shape"):
        plan_reference(t, q[:2], q, q)
    with pytest.raises(OptionError, match="file="):
        make_reference("plan")


def test_assembled_derivatives_equal_casadis_own():
    # the stage-wise Jacobian, gradient and Hessian against CasADi's AD of the whole NLP
    ocp = TrajectoryOcp(MODEL, TrajectoryOptions(intervals=4))
    nlp = ocp.nlp()
    ref = ca.nlpsol("r", "ipopt", nlp, {"print_time": False, "ipopt": {"print_level": 0}})
    mine = ocp.derivatives()
    rng = np.random.default_rng(1)
    w = ocp.guess(HOME, TARGET, 0.3) + 1e-2 * rng.standard_normal(ocp.nw)
    p = ocp.parameters(HOME, TARGET)
    lam = rng.standard_normal(len(ocp.lbg))
    pairs = [
        ("nlp_grad_f", "grad_f", (w, p)),
        ("nlp_jac_g", "jac_g", (w, p)),
        ("nlp_hess_l", "hess_lag", (w, p, 0.7, lam)),
    ]
    for theirs, ours, args in pairs:
        a = ref.get_function(theirs)(*args)
        b = mine[ours](*args)
        a = a[-1] if isinstance(a, (list, tuple)) else a
        b = b[-1] if isinstance(b, (list, tuple)) else b
        A, B = np.array(ca.DM(a).full()), np.array(ca.DM(b).full())
        assert np.max(np.abs(A - B)) <= 1e-9 * (1 + np.max(np.abs(A))), ours


def test_min_time_plan_is_at_rest_within_bounds(small_plan):
    _, res = small_plan
    p = MODEL.params
    assert res.status is Status.OPTIMAL, res.message
    np.testing.assert_allclose(res.q[0], HOME, atol=1e-7)
    np.testing.assert_allclose(res.q[-1], TARGET, atol=1e-7)
    np.testing.assert_allclose(res.dq[[0, -1]], 0.0, atol=1e-7)
    np.testing.assert_allclose(res.ddq[[0, -1]], 0.0, atol=1e-5)
    lo, hi = res.check["tension_range"]
    assert p.f_min <= lo and hi <= p.f_max
    assert p.P_min <= res.check["pressure_range"][0] <= res.check["pressure_range"][1] <= p.P_max
    assert 0.02 < res.duration < 1.0
    assert res.objective >= res.duration  # time plus a non-negative regularisation
    # the plan re-integrated at 10x: its nodes within the collocation's accuracy
    assert res.check["max_node_error"] < 1e-2
    # its own reference: the nodes' rates are the derivative of the pose
    ref = res.reference(t_start=0.2)
    q, dq, _ = ref.sample(res.t + 0.2)
    np.testing.assert_allclose(q, res.q, atol=1e-12)
    np.testing.assert_allclose(dq, res.dq, atol=1e-10)


def test_a_longer_fixed_duration_costs_less_effort():
    # limit case: minimum effort at a fixed duration falls as the duration grows
    # (intervals of 15-20 ms: the cable modes, about 46 Hz, need them short)
    opts = TrajectoryOptions(intervals=16, objective="effort", duration=0.25, compile=False,
                             solver="ipopt")  # fmt: skip
    solver = TrajectorySolver(TrajectoryOcp(MODEL, opts))
    short = solver.solve(HOME, TARGET, duration=0.25)
    long = solver.solve(HOME, TARGET, duration=0.32, initial=short)
    assert short.status.ok and long.status.ok, (short.message, long.message)
    assert long.duration == pytest.approx(0.32)
    assert long.objective < short.objective


def test_fatrop_and_ipopt_agree_on_the_same_ocp(small_plan):
    _, res = small_plan
    opts = TrajectoryOptions(intervals=10, solver="fatrop", compile=False)
    fat = TrajectorySolver(TrajectoryOcp(MODEL, opts)).solve(HOME, TARGET)
    assert fat.status is Status.OPTIMAL, fat.message
    assert fat.objective == pytest.approx(res.objective, rel=1e-6)


def test_the_nlp_library_functions_are_the_nlps_derivatives():
    """What fatrop reads from the compiled library (TrajectoryOcp.nlp_functions):
    the NLP, its gradient, Jacobian, the full symmetric Hessian of the Lagrangian and
    its gradients in x and p, each equal to CasADi's AD of the same NLP at a random
    point (seeded), with the names and sparsity the plugin asks for."""
    ocp = TrajectoryOcp(MODEL, TrajectoryOptions(intervals=4, compile=False))
    fns = {f.name(): f for f in ocp.nlp_functions()}
    assert set(fns) == {"nlp", "nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l",
                        "nlp_grad"}  # fmt: skip
    nlp = ocp.nlp()
    oracle = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]],
                         ["x", "p"], ["f", "g"])  # fmt: skip
    aux = {"gamma": ["f", "g"]}
    ref = {
        "nlp_grad_f": oracle.factory("r1", ["x", "p"], ["grad:f:x"]),
        "nlp_jac_g": oracle.factory("r2", ["x", "p"], ["g", "jac:g:x"]),
        "nlp_hess_l": oracle.factory(
            "r3", ["x", "p", "lam:f", "lam:g"], ["grad:gamma:x", "hess:gamma:x:x"], aux
        ),  # fmt: skip
        "nlp_grad": oracle.factory(
            "r4", ["x", "p", "lam:f", "lam:g"], ["f", "g", "grad:gamma:x", "grad:gamma:p"], aux
        ),  # fmt: skip
    }
    rng = np.random.default_rng(7)
    w = ocp.guess(HOME, TARGET, 0.3) * (1 + 0.01 * rng.standard_normal(ocp.nw))
    par = ocp.parameters(HOME, TARGET, 0.3)
    lam = [0.7, rng.standard_normal(len(ocp.lbg))]
    for name, r in ref.items():
        args = [w, par] + (lam if r.n_in() == 4 else [])
        got, want = fns[name](*args), r(*args)
        for i in range(r.n_out()):
            g_i, w_i = ca.DM(got[i]).full(), ca.DM(want[i]).full()
            np.testing.assert_allclose(g_i, w_i, rtol=1e-9, atol=1e-9 * np.abs(w_i).max())
    H = fns["nlp_hess_l"].sparsity_out(1)
    assert H.is_symmetric()
    assert fns["nlp_jac_g"].sparsity_out(1) == ref["nlp_jac_g"].sparsity_out(1)
    f, g = fns["nlp"](w, par)
    assert float(f) == pytest.approx(float(oracle(w, par)[0]), rel=1e-12)
    np.testing.assert_allclose(ca.DM(g).full(), ca.DM(oracle(w, par)[1]).full(), atol=1e-12)


def test_unreachable_targets_name_the_bound():
    solver = TrajectorySolver(
        TrajectoryOcp(MODEL, TrajectoryOptions(intervals=6, solver="ipopt", compile=False))
    )
    far = solver.solve(HOME, [0.0, 0.9, 0.0, 0.38])
    assert far.status is Status.INFEASIBLE
    assert "cable" in far.message and "N" in far.message
    assert far.t.size == 0  # not a plan
    with pytest.raises(SolverError):
        far.reference()
    out = solver.solve(HOME, [1.2, 0.0, 0.0, 0.4])
    assert out.status is Status.INFEASIBLE and "workspace" in out.message


def test_plan_round_trip_and_reference_file(small_plan, tmp_path):
    _, res = small_plan
    res.save(tmp_path / "p")
    back = load_plan(tmp_path / "p")
    np.testing.assert_array_equal(back.q, res.q)
    assert back.status is res.status and back.check == res.check
    ref = make_reference("plan", file=tmp_path / "p", t_step=0.1)
    np.testing.assert_allclose(ref(0.1 + res.duration)[0], res.q[-1], atol=1e-12)
    meta = json.loads((tmp_path / "p" / "plan.json").read_text())
    meta["status"] = "infeasible"
    (tmp_path / "p" / "plan.json").write_text(json.dumps(meta))
    with pytest.raises(ModelInputError, match="not 'optimal'"):
        make_reference("plan", file=tmp_path / "p")


def test_bad_options_and_inputs_are_named():
    with pytest.raises(OptionError, match="duration"):
        TrajectoryOcp(MODEL, TrajectoryOptions(objective="jerk"))
    with pytest.raises(OptionError, match="objective"):
        TrajectoryOptions(objective="fast")
    with pytest.raises(OptionError, match="path"):
        TrajectoryOcp(MODEL, path="spline")
    solver = TrajectorySolver(
        TrajectoryOcp(MODEL, TrajectoryOptions(intervals=4, solver="ipopt", compile=False))
    )
    with pytest.raises(ModelInputError, match="target"):
        solver.solve(HOME, [0.0, np.nan, 0.0, 0.4])


def test_user_stage_cost_enters_the_objective():
    seen = {}

    def cost(s):
        seen.update(s)
        return 1e-3 * ca.sumsqr(s["T"] / 100.0)

    ocp = TrajectoryOcp(MODEL, TrajectoryOptions(intervals=4), stage_cost=cost)
    assert {"q", "dq", "ddq", "P", "theta", "v", "U", "T", "duration"} <= set(seen)
    plain = TrajectoryOcp(MODEL, TrajectoryOptions(intervals=4))
    z = np.r_[HOME, np.zeros(4), 1.0, np.zeros(5)]
    u = np.zeros(6)
    a = float(ocp.integrand(z, u, 0.2))
    b = float(plain.integrand(z, u, 0.2))
    T = np.asarray(ocp.tension(z)).ravel()
    assert a - b == pytest.approx(1e-3 * np.sum((T / 100.0) ** 2))


def test_cli_choices_are_the_packages():
    assert PLAN_OBJECTIVES == OBJECTIVES
    assert PLAN_SOLVERS == SOLVERS
    assert PLAN_INTEGRATORS == INTEGRATORS


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--to", "0,0.4,0"], "four"),
        (["--to", "0,0.4,0,0.38", "--objective", "fast"], "invalid choice"),
        (["--to", "0,0.4,0,0.38", "--objective", "jerk"], "duration"),
    ],
)
def test_cli_plan_bad_input_is_one_line(args, needle, tmp_path, capsys):
    try:
        code = main(["plan", *args, "--out", str(tmp_path / "o")])
    except SystemExit as exc:  # argparse's own checks
        code = exc.code
    assert code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cpppms: error:") and needle in lines[0]
    assert not (tmp_path / "o").exists()  # nothing written


def test_cli_plan_writes_a_plan_and_its_figures(tmp_path, capsys):
    out = tmp_path / "plan"
    code = main(["plan", "--to", "0,0.2,0,0.39", "--intervals", "8", "--solver", "ipopt",
                 "--no-compile", "--no-figures", "--out", str(out)])  # fmt: skip
    text = capsys.readouterr().out
    assert code == 0, text
    assert "optimal" in text
    for name in ("plan.npz", "plan.json"):
        assert (out / name).is_file(), name
    assert make_reference("plan", file=out).name == "plan"
    # the C export generates the plan as its reference (the package's demo follows it)
    pkg = tmp_path / "pkg"
    code = main(["codegen", "--controller", "pd", "--reference", "plan", "--reference-file",
                 str(out), "--out", str(pkg)])  # fmt: skip
    assert code == 0
    assert f"plan from {out}" in (pkg / "README.md").read_text()


@pytest.mark.slow
def test_converged_nmpc_matches_ipopt():
    # the SQP's fixed point is the NLP's KKT point: its first input equals IPOPT's
    ref = make_reference("circle")
    q, dq, _ = ref(0.0)
    x = np.r_[q, dq, MODEL.params.P_mean]
    first = {}
    for mode, extra in (("sqp", {"sqp_tol": 1e-9}), ("ipopt", {"nlp_tol": 1e-10})):
        ctrl = MODEL_NMPC(mode, extra)
        ctrl.solve_sample(0.0, x, ref)
        first[mode] = ctrl.plan[ctrl.ocp.nx : ctrl.ocp.nx + ctrl.ocp.nu]
        assert ctrl.stats[-1].status is Status.OPTIMAL
    np.testing.assert_allclose(first["sqp"], first["ipopt"], atol=1e-6)


def MODEL_NMPC(mode, extra):
    from mpc.nmpc import NMPCController

    # interpreted (compile=False): the suite does not wait for the compile of the
    # SQP's data (the benchmark times the compiled one)
    return NMPCController(MODEL, mode=mode, horizon=20, inner="none", compile=False, **extra)


@pytest.mark.slow
def test_study_runs_the_converged_nmpc_on_a_plan(small_plan, tmp_path):
    # the study: a saved plan as its reference, the NMPC in its converged mode
    from mpc.study import StudyConfig, run_compare

    _, res = small_plan
    res.save(tmp_path / "plan")
    cfg = StudyConfig.from_mapping(
        {
            "study": {
                "t_final": 0.25, "reference": "plan", "reference_file": str(tmp_path / "plan"),
                "reference_start": 0.05, "uncertainty": "none", "pose_instants": [0.1, 0.2],
            },
            "controllers": {
                "nmpc (sqp)": {"kind": "nmpc", "mode": "sqp", "horizon": 10, "compile": False}
            },
        }
    )  # fmt: skip
    out = run_compare(cfg)
    m = out.metrics["nmpc (sqp)"]
    assert not m["diverged"]
    p = MODEL.params
    assert p.f_min <= m["min_tension"] and m["max_tension"] <= p.f_max
    # a 0.09 s motion on 10 intervals, tracked at the study's 10 ms: the NMPC lags it
    # by a few mrad (1.9e-3 at w_regularization 1e-4, 3.2e-3 at the default 1e-2);
    # the 1e-3 rad of issue 27 is the benchmark's NMPC at 5 ms on a 50-interval plan
    assert m["max_angle_error"] < 5e-3
    with pytest.raises(OptionError, match="reference_file"):
        cfg.study.replace(reference="circle")


def test_plan_figure_is_written(small_plan, tmp_path):
    from analysis.plots import plan_figure

    _, res = small_plan
    files = plan_figure(res, tmp_path, bounds={"f_min": 10, "f_max": 200, "P_min": 1e5,
                                              "P_max": 5e5})  # fmt: skip
    assert files == [str(tmp_path / "plan.png")] and (tmp_path / "plan.png").stat().st_size > 1000


def test_the_stage_functions_do_not_depend_on_the_number_of_intervals():
    # the compiled stage libraries are keyed by their source: one serves every N
    a = TrajectoryOcp(MODEL, TrajectoryOptions(intervals=4)).stage_functions()
    b = TrajectoryOcp(MODEL, TrajectoryOptions(intervals=7)).stage_functions()
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].serialize() == b[name].serialize(), name


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_an_iteration_limit_is_reported_as_such(solver):
    opts = TrajectoryOptions(intervals=4, solver=solver, compile=False, max_iter=3)
    res = TrajectorySolver(TrajectoryOcp(MODEL, opts)).solve(HOME, TARGET)
    assert res.status is Status.ITERATION_LIMIT, res.message
    assert not res.status.ok


def test_an_acceptable_stop_is_not_called_optimal(small_plan):
    solver, res = small_plan
    assert res.status is Status.OPTIMAL, res.message
    nlp = solver.ocp.nlp()
    g_of = ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])
    g = np.array(g_of(res.w, solver.ocp.parameters(HOME, TARGET)).full()).ravel()
    stats = {"success": True, "return_status": "Solved_To_Acceptable_Level", "iter_count": 7}
    again = solver._result(HOME, TARGET, res.w, g, res.objective, stats, 0.1)
    assert again.status is Status.SOLVER_FAILED
    assert "acceptable" in again.message and "tol = 1e-10" in again.message
    solved = dict(stats, return_status="Solve_Succeeded")
    assert solver._result(HOME, TARGET, res.w, g, res.objective, solved, 0.1).status.ok


def test_solver_stats_are_the_last_solves(small_plan):
    solver, res = small_plan
    st = solver.stats()
    assert st["iter_count"] == res.iterations
    assert st["return_status"] == "Solve_Succeeded"
    evals = [v for k, v in st.items() if k.startswith("t_wall_nlp")]
    assert evals and 0 < sum(evals) < res.solve_time


def test_scaled_rows_read_back_in_their_units():
    # the tension and rest-acceleration rows are scaled for the solvers; row_scale
    # gives them back in N and rad/s^2, as the failure messages report them
    from types import SimpleNamespace

    from mpc.trajectory.solve import TrajectorySolver as Solver
    from mpc.trajectory.solve import _stage_rows

    ocp = TrajectoryOcp(MODEL, TrajectoryOptions(intervals=4, compile=False))
    nlp = ocp.nlp()
    rows = ca.Function("rows", [nlp["x"], nlp["p"]], [nlp["g"]])
    w = ocp.guess(HOME, TARGET, 0.3)
    g = np.array(rows(w, ocp.parameters(HOME, TARGET, 0.0)).full()).ravel()
    z = ocp.unpack(w)["z"]
    blocks = {kind: (first, n) for first, n, kind in _stage_rows(ocp)}
    first = blocks["stage:2"][0] + ocp.n_colloc_rows  # the node's five tension rows
    T_node = np.array(ocp.tension(z[2]).full()).ravel()
    np.testing.assert_allclose(g[first : first + 5] * ocp.row_scale[first : first + 5], T_node,
                               rtol=1e-12)  # fmt: skip
    np.testing.assert_allclose(ocp.lbg[first : first + 5] * ocp.row_scale[first : first + 5],
                               ocp.f_lo)  # fmt: skip
    end = blocks[f"terminal:{ocp.N}"][0]  # the target's rest accelerations: ddq in rad/s^2
    acc = np.array(ocp.acceleration(z[-1]).full()).ravel()
    np.testing.assert_allclose(g[end + 13 : end + 17] * ocp.row_scale[end + 13 : end + 17], acc,
                               rtol=1e-12, atol=1e-9)  # fmt: skip
    # a tension 231 N over its bound is reported in N, not in the solver's units
    w_ok = np.clip(w, ocp.lbw, ocp.ubw)
    g_bad = np.clip(g, ocp.lbg, ocp.ubg)
    g_bad[first + 2] = 231.0 / ocp.row_scale[first + 2]
    viol, where = Solver._worst_violation(SimpleNamespace(ocp=ocp), w_ok, g_bad)
    assert viol == pytest.approx(231.0 - ocp.f_hi)
    assert where == f"cable 3 would need 231.0 N > f_max - margin {ocp.f_hi:.1f} N (node 2)"


def test_interpolating_a_plan_onto_its_own_grid_returns_it(small_plan):
    # limit case: the collocation polynomial at its own points is its own states
    solver, res = small_plan
    np.testing.assert_allclose(solver.ocp.interpolate(res), res.w, rtol=0, atol=1e-12)


def test_a_coarse_plan_warm_starts_a_finer_grid(small_plan):
    solver, res = small_plan
    fine = TrajectorySolver(
        TrajectoryOcp(MODEL, TrajectoryOptions(intervals=20, solver="ipopt", compile=False))
    )
    w = fine.ocp.interpolate(res)
    p = fine.ocp.unpack(w)
    # every second node is a coarse node, the duration is the plan's
    np.testing.assert_allclose(p["z"][::2], solver.ocp.unpack(res.w)["z"], atol=1e-12)
    assert p["duration"] == pytest.approx(res.duration, rel=1e-12)
    u = solver.ocp.unpack(res.w)["u"]  # held: both halves of an interval get its inputs
    np.testing.assert_array_equal(p["u"][::2], u)
    np.testing.assert_array_equal(p["u"][1::2], u)
    cold = fine.solve(HOME, TARGET)
    warm = fine.solve(HOME, TARGET, initial=res)
    assert cold.status is Status.OPTIMAL and warm.status is Status.OPTIMAL, warm.message
    # the same optimum from either start (fewer iterations is not promised: from this
    # coarse plan IPOPT takes more than from the minimum-jerk guess, see
    # docs/trajectory.md)
    assert warm.objective == pytest.approx(cold.objective, rel=1e-6)
    # the refined optimum: no longer than the coarse one by more than the grids differ
    assert abs(warm.duration - res.duration) < 0.05 * res.duration


def test_interpolation_crosses_integrators_and_rejects_a_bad_plan(small_plan):
    solver, res = small_plan
    rk4 = TrajectoryOcp(MODEL, TrajectoryOptions(intervals=5, integrator="rk4", compile=False))
    w = rk4.interpolate(res)
    assert w.size == rk4.nw
    np.testing.assert_allclose(rk4.unpack(w)["z"], solver.ocp.unpack(res.w)["z"][::2], atol=1e-12)
    # and back: the straight line between the rk4 nodes at the collocation points
    back = solver.ocp.unpack(solver.ocp.interpolate(
        dataclasses.replace(res, w=w, options={**res.options, "intervals": 5, "integrator": "rk4"})
    ))  # fmt: skip
    np.testing.assert_allclose(back["z"][1], 0.5 * (rk4.unpack(w)["z"][0] + rk4.unpack(w)["z"][1]),
                               atol=1e-12)  # fmt: skip
    with pytest.raises(ModelInputError, match="plan's w has 3 values"):
        solver.ocp.interpolate(dataclasses.replace(res, w=np.zeros(3)))
    with pytest.raises(ModelInputError, match="not finite"):
        solver.ocp.interpolate(dataclasses.replace(res, w=np.full(res.w.size, np.nan)))
    with pytest.raises(ModelInputError, match="name no grid"):
        solver.ocp.interpolate(dataclasses.replace(res, options={}))


def test_fatrops_restoration_iterations_count_toward_its_limit(small_plan):
    # fatrop's C interface reports failure only, and its iteration count leaves out
    # a restoration phase's iterations; one Hessian per iteration of either phase
    # counts them (the N = 100 case of docs/trajectory.md, in numbers)
    _, res = small_plan
    opts = TrajectoryOptions(intervals=10, solver="fatrop", compile=False, max_iter=150)
    fat = TrajectorySolver(TrajectoryOcp(MODEL, opts))
    nlp = fat.ocp.nlp()
    g_of = ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])
    g = np.array(g_of(res.w, fat.ocp.parameters(HOME, TARGET)).full()).ravel()
    stats = {"success": False, "return_status": 1, "iter_count": 54, "n_call_nlp_hess_l": 151}
    stopped = fat._result(HOME, TARGET, res.w, g, res.objective, stats, 1.0)
    assert stopped.status is Status.ITERATION_LIMIT, stopped.message
    assert stopped.iterations == 151
    assert (
        "max_iter = 150" in stopped.message and "97 of them in its restoration" in stopped.message
    )
    # a failed stop on a point that keeps every bound is a failure, not infeasibility
    early = dict(stats, iter_count=20, n_call_nlp_hess_l=20)
    failed = fat._result(HOME, TARGET, res.w, g, res.objective, early, 1.0)
    assert failed.status is Status.SOLVER_FAILED, failed.message
    assert "not converged after 20 iterations" in failed.message and "within 1e-5" in failed.message
    # IPOPT's count has its restoration iterations: taken as it is
    assert solver_iterations({"iter_count": 7, "n_call_nlp_hess_l": 9}, "ipopt") == (7, 0)
    assert solver_iterations({"iter_count": 7, "n_call_nlp_hess_l": 9}, "fatrop") == (9, 2)
