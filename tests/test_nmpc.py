"""NMPC with tension and pressure bounds (issue 6)."""

import numpy as np
import pytest

from cpppms_ocp import OptionError
from cpppms_ocp.references import make_reference
from mpc import PDController, simulate
from mpc.nmpc import NMPCController, prediction_error

pytestmark = pytest.mark.slow
NOD = make_reference("nod", amplitude=0.2, period=4.0)


@pytest.fixture(scope="module")
def nmpc(model):
    return NMPCController(model)


def test_tracks_the_nod_on_the_nominal_plant(model, nmpc):
    res = simulate(model, nmpc, NOD, 2.0, 1e-3, uncertainty="none")
    e, _ = res.errors()
    assert not res.diverged, res.reason
    assert np.max(np.abs(e[:, :3])) < 1e-4  # rad
    assert np.max(np.abs(e[:, 3])) < 1e-5  # m
    assert all(s.status == "optimal" for s in nmpc.stats)


def test_keeps_bounds_on_the_circle_with_uncertainty(model, nmpc):
    """eq. 54 with the eq. 55 uncertainty: no tension or pressure bound violated on
    the plant, and every plan within the bounds."""
    p = model.params
    res = simulate(model, nmpc, make_reference("circle"), 3.0, 1e-3, seed=2)
    assert not res.diverged, res.reason
    T_lo, T_hi = res.metadata["tension_range"]  # both ends of every 1 ms interval
    P_lo, P_hi = res.metadata["pressure_range"]
    assert p.f_min <= T_lo <= np.min(res.tensions) and np.max(res.tensions) <= T_hi <= p.f_max
    assert p.P_min <= P_lo and P_hi <= p.P_max + 1e-6
    assert max(s.tension_violation for s in nmpc.stats) == 0.0
    assert max(s.pressure_violation for s in nmpc.stats) == 0.0


def test_keeps_tensions_in_bounds_where_pd_cannot(model, nmpc):
    """A step to beta = gamma = 0.95 rad, outside the statically feasible workspace:
    PD's allocation fails; the NMPC keeps the plant's tensions and pressure in their
    bounds (up to the 1 ms inner loop's hold) and its plans within the soft bounds."""
    p = model.params
    ref = make_reference("step", target=[0.0, 0.95, 0.95, 0.4], t_step=0.1, duration=0.4)
    pd = simulate(
        model,
        PDController(model, level="acceleration", Kp=900, Kd=60),
        ref,
        1.0,
        1e-3,
        uncertainty="none",
        max_alloc_failures=10**6,
    )
    assert pd.alloc_failures > 0
    res = simulate(model, nmpc, ref, 1.0, 1e-3, uncertainty="none")
    assert not res.diverged, res.reason
    T_lo, T_hi = res.metadata["tension_range"]  # both ends of every 1 ms interval
    P_lo, P_hi = res.metadata["pressure_range"]
    assert p.f_min <= T_lo and T_hi <= p.f_max
    assert p.P_min <= P_lo and P_hi <= p.P_max
    # the predicted plans leave the bounds by tens of N at most (one Gauss-Newton
    # step's linearisation error on this fast, infeasible step, about 15 N measured);
    # the safety filter keeps the plant inside
    assert max(s.tension_violation for s in nmpc.stats) < 30.0
    assert max(s.pressure_violation for s in nmpc.stats) < 5e3


@pytest.mark.slow
def test_a_stalled_qp_is_solved_again_in_robust_mode(model):
    """On the step to beta = gamma = 0.95 rad, HPIPM's SPEED mode stalls (min_step)
    on some samples' QPs; the C step solves those again in ROBUST mode, and no
    sample then reports min_step. Without the fallback they do, and report it."""
    ref = make_reference("step", target=[0.0, 0.95, 0.95, 0.4], t_step=0.1, duration=0.4)
    messages = {}
    for fallback in (False, True):
        ctrl = NMPCController(model, qp_cond_horizon=0, qp_mode="speed", qp_fallback=fallback)
        assert ctrl.generated
        res = simulate(model, ctrl, ref, 0.5, 1e-3, uncertainty="none",
                       max_alloc_failures=10**6)  # fmt: skip
        assert not res.diverged, res.reason
        messages[fallback] = [s.message for s in ctrl.stats]
    stalled = [k for k, m in enumerate(messages[False]) if m == "min_step"]
    assert len(stalled) >= 3, messages[False]
    assert "min_step" not in messages[True]
    # the stalled samples of the first run's opening, solved again: optimal or at
    # the limit (the second solve's own word), never the stall
    first = stalled[0]
    assert messages[True][:first] == messages[False][:first]
    assert messages[True][first] in ("optimal", "max_iter")


def test_rti_and_ipopt_agree_on_an_easy_reference(model):
    """Same OCP (N = 5), the first sample from the reference: RTI's Gauss-Newton step
    and IPOPT's converged solution give nearly the same first command."""
    rti = NMPCController(model, horizon=5, inner="none")
    ipopt = NMPCController(model, horizon=5, inner="none", mode="ipopt", max_iter=100)
    q_r, dq_r, _ = NOD(0.0)
    x = np.concatenate([q_r, dq_r, [299561.5]])
    for _ in range(3):  # RTI: a few iterations at the same sample converge to the NLP
        a = rti.step(0.0, x, NOD)
        rti._theta = None
    b = ipopt.step(0.0, x, NOD)
    np.testing.assert_allclose(a.theta, b.theta, atol=1e-6)
    np.testing.assert_allclose(a.dtheta, b.dtheta, atol=2e-2 * max(1.0, np.abs(b.dtheta).max()))
    np.testing.assert_allclose(a.tensions, b.tensions, rtol=1e-2)


# converged tightly: HPIPM's SPEED mode checks its residuals at every iteration (the
# default SPEED_ABS exits on its own, cheaper test: both QPs agree to 4e-8 there)
TIGHT = {
    **{f"qp_tol_{k}": 1e-10 for k in ("stat", "eq", "ineq", "comp")},
    "qp_iter_max": 100,
    "qp_mode": "speed",
}


@pytest.mark.parametrize("cond, offset_free", [(0, False), (4, False), (0, True)])
def test_rti_step_in_c_matches_the_casadi_plugin(model, cond, offset_free):
    """The RTI step in C (QP data straight into HPIPM's OCP QP, the initial state
    eliminated, one-sided rows masked, optionally partially condensed) solves the
    same QP as CasADi's HPIPM plugin on the full sparse QP: converged tightly, the
    same step, on a sequence of samples (a stale result would fail); offset-free,
    with a disturbance in every stage's reference."""
    kw = {"offset_free": offset_free, "disturbance_filter": 0.0, **TIGHT}
    gen = NMPCController(model, horizon=8, inner="none", qp_cond_horizon=cond, **kw)
    plug = NMPCController(model, horizon=8, inner="none", compile=False, **kw)
    assert gen.generated and not plug.generated
    d = np.array([0.4, -0.3, 0.2, 30.0, 2e3, 0.02]) if offset_free else None
    x = np.concatenate([*NOD(0.0)[:2], [299561.5]])
    if offset_free:  # the disturbance changes the plan
        free = NMPCController(model, horizon=8, inner="none", **TIGHT)
        assert np.abs(free.step(0.0, x, NOD).dtheta - gen.step(0.0, x, NOD, d).dtheta).max() > 1e-3
        gen.reset()
    for k in range(4):
        t = 0.01 * k
        a, b = gen.step(t, x, NOD, d), plug.step(t, x, NOD, d)
        np.testing.assert_allclose(a.dtheta, b.dtheta, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(a.tensions, b.tensions, rtol=1e-9)
        np.testing.assert_allclose(gen.plan, plug.plan, rtol=1e-7, atol=1e-9)
        # the plugin's QP (every state boxed at +-1e8) stalls near 1e-10; the C step
        # converges in 7-8 iterations
        assert gen.stats[-1].status == "optimal" and gen.stats[-1].iterations < 15
        x = x + np.r_[x[4:8], np.zeros(5)] * 0.01  # a new state each sample


def test_soft_rows_are_hpipms_own_slacks_and_the_plugins_variables(model):
    """Where the path rows cannot hold (the platform thrown at 2-4 rad/s and the
    muscle 80 kPa under P_min), the C step's HPIPM soft constraints (6 rows on x_k,
    one slack per row and side, weights w_slack and w_slack_l1) and CasADi's plugin
    on the sparse QP (12 slacks per stage as variables) give the same plan, slacks
    included: several tension rows and the pressure's relaxed on both sides of the
    law; each slack is the linearised row's violation, and zero where it holds."""
    gen = NMPCController(model, horizon=8, inner="none", **TIGHT)
    plug = NMPCController(model, horizon=8, inner="none", compile=False, **TIGHT)
    ocp = gen.ocp
    N, nx, nu, ns, nst = ocp.layout
    assert ns == 12
    q, dq, _ = NOD(0.0)
    p = model.params
    x = np.concatenate([q, dq + np.array([4.0, -4.0, 3.0, 0.6]), [p.P_min - 8e4]])
    gen.step(0.0, x, NOD)
    plug.step(0.0, x, NOD)
    slacks = np.array([gen.plan[k * nst + nx + nu : (k + 1) * nst] for k in range(N)])
    np.testing.assert_allclose(gen.plan, plug.plan, rtol=0, atol=1e-9)
    assert slacks.min() >= -1e-12 and slacks.max() > 0.1
    assert (slacks > 1e-6).sum() >= 3  # several rows relaxed, each by its own slack
    # a row is relaxed on one side at most, and only near or beyond that bound (the
    # rows are linearised at the last plan: one RTI step from a cold plan)
    lb, ub = ocp.path_state_bounds()
    h = np.array([np.array(ocp.path_state(gen.plan[(k + 1) * nst : (k + 1) * nst + nx])).ravel()
                  for k in range(N)])  # fmt: skip
    lo, hi = slacks[:, :6] > 1e-6, slacks[:, 6:] > 1e-6
    assert not np.any(lo & hi)
    assert np.all(h[lo] < lb[np.nonzero(lo)[1]] + 0.3)
    assert np.all(h[hi] > ub[np.nonzero(hi)[1]] - 0.3)


def test_rti_step_in_c_at_the_default_tolerances(model):
    """At the RTI's default tolerances the two agree to those tolerances."""
    gen = NMPCController(model, horizon=8, inner="none")
    plug = NMPCController(model, horizon=8, inner="none", compile=False)
    x = np.concatenate([*NOD(0.0)[:2], [299561.5]])
    for k in range(4):
        a, b = gen.step(0.01 * k, x, NOD), plug.step(0.01 * k, x, NOD)
        np.testing.assert_allclose(a.dtheta, b.dtheta, rtol=1e-3, atol=1e-4)
        assert gen.stats[-1].status == plug.stats[-1].status == "optimal"
        # the C step's QP (HPIPM's soft rows, no state boxes) is no harder
        assert gen.stats[-1].iterations <= plug.stats[-1].iterations + 2
        x = x + np.r_[x[4:8], np.zeros(5)] * 0.01


def test_prediction_matches_an_accurate_integrator(model):
    """One 10 ms stage of the prediction against CVODES: 4 W-method substeps are far
    more accurate than 1 (whose phase error on the 45 Hz cable mode made the
    open-loop plan diverge), and accurate enough to plan with."""
    one, four = (prediction_error(model, n) for n in (1, 4))
    assert four < 0.2 * one
    assert four < 0.5  # N, over one 10 ms stage


def test_a_run_does_not_depend_on_the_previous_one(model):
    """simulate resets a stateful controller before its first (trial) step."""
    ctrl = NMPCController(model, horizon=5)
    circle = make_reference("circle")
    first = simulate(model, ctrl, circle, 0.05, 1e-3, uncertainty="none")
    simulate(model, ctrl, NOD, 0.05, 1e-3, uncertainty="none")
    again = simulate(model, ctrl, circle, 0.05, 1e-3, uncertainty="none")
    np.testing.assert_array_equal(first.x, again.x)


def test_the_winch_state_is_read_and_set_by_value(model):
    """``winch_state`` is None before a sample, then the angles the next sample starts
    from (theta + dt * dtheta of the last); setting it moves the next sample's start."""
    ctrl = NMPCController(model, horizon=5)
    assert ctrl.winch_state is None
    circle = make_reference("circle")
    x = np.r_[model.home, np.zeros(4), model.params.P_mean]
    cmd = ctrl.solve_sample(0.0, x, circle)
    theta = ctrl.winch_state
    np.testing.assert_allclose(theta, cmd.theta + ctrl.dt * cmd.dtheta, rtol=0, atol=1e-12)
    theta[0] += 1.0  # a copy: the controller's state is not changed through it
    np.testing.assert_allclose(ctrl.winch_state, cmd.theta + ctrl.dt * cmd.dtheta, atol=1e-12)
    ctrl.set_winch_state(theta)
    np.testing.assert_array_equal(ctrl.winch_state, theta)
    assert ctrl.solve_sample(ctrl.dt, x, circle).theta[0] == pytest.approx(theta[0], abs=1e-12)


def test_bad_options_raise(model):
    with pytest.raises(OptionError, match=r"unknown option\(s\) \['horizn'\] for NMPCController"):
        NMPCController(model, horizn=10)
    with pytest.raises(OptionError, match=r"mode = 'newton' is not valid; valid: rti, sqp, ipopt"):
        NMPCController(model, mode="newton")
    with pytest.raises(OptionError, match=r"horizon = 1 must be an integer >= 2"):
        NMPCController(model, horizon=1)
    with pytest.raises(OptionError, match=r"qp_solver = 'gurobi' is not valid"):
        NMPCController(model, qp_solver="gurobi")
    with pytest.raises(OptionError, match=r"w_tension = -1 must be > 0"):
        NMPCController(model, w_tension=-1)
    with pytest.raises(OptionError, match=r"inner = 'pid' is not valid"):
        NMPCController(model, inner="pid")
    with pytest.raises(OptionError, match=r"hessian = 'bfgs' is not valid; valid: exact"):
        NMPCController(model, mode="ipopt", hessian="bfgs")
    with pytest.raises(OptionError, match=r"tension_margin = 100 N must be in \[0, 95\) N"):
        NMPCController(model, tension_margin=100)
    with pytest.raises(OptionError, match=r"pressure_margin = -1 Pa must be >= 0"):
        NMPCController(model, pressure_margin=-1)
    with pytest.raises(OptionError, match=r"max_iter = 0 must be an integer >= 1"):
        NMPCController(model, mode="ipopt", max_iter=0)


def test_stage_sensitivities_are_the_w_method_of_the_docs(model):
    """The stage's (z_next, A, B) (structured solve, repeated squaring) against the
    documented W-method computed densely with numpy from the model's own Jacobian,
    at seeded random states: equal to 1e-10; the winch angles' rows against central
    finite differences of z_next (there the frozen J is exact)."""
    import casadi as ca

    from mpc.nmpc.ocp import DISTURBANCE, NMPCOcp
    from mpc.nmpc.options import NMPCOptions

    ocp = NMPCOcp(model, NMPCOptions(horizon=5))
    nx, nu, n = ocp.nx, ocp.nu, ocp.options.substeps
    hs = ocp.dt / n
    z, u = ca.SX.sym("z", nx), ca.SX.sym("u", nu)
    Dz = ca.DM(ocp.scale)
    xa = Dz * z
    d0 = ca.DM.zeros(DISTURBANCE.size)
    F = ca.vertcat(model.ode_disturbed(xa[:9], ca.vertcat(xa[9:], u[5]), d0), u[:5]) / Dz
    FJ = ca.Function("FJ", [z, u], [F, ca.jacobian(F, z), ca.jacobian(F, u)])
    zeros = (np.zeros(ocp.ns), np.zeros(ocp.nref), np.zeros(nu), 0.0, np.zeros(nx))
    rng = np.random.default_rng(27)
    theta0 = np.array(model.winch_angles(model.home, np.zeros(4),
                                         np.full(5, model.params.f_mean))).ravel()  # fmt: skip
    for _ in range(3):
        q = model.home + rng.normal(0, [0.1, 0.1, 0.1, 0.01])
        z0 = np.r_[q, rng.normal(0, 0.2, 4), 1.0 + rng.normal(0, 0.05),
                   theta0 + rng.normal(0, 0.01, 5)]  # fmt: skip
        u0 = np.r_[rng.normal(0, 0.5, 5), rng.uniform(-2, 2)]
        out = ocp.stage_qp(z0, u0, *zeros)
        z_next, A, B = (np.array(o) for o in out[:3])
        _, Jz, Ju = (np.array(o) for o in FJ(z0, u0))
        K = np.linalg.solve(np.eye(nx) - 0.5 * hs * Jz, np.hstack([Jz, Ju]))
        Kz, Ku = K[:, :nx], K[:, nx:]
        zi = z0.copy()
        for _ in range(n):
            Fi = np.array(FJ(zi, u0)[0]).ravel()
            zi = zi + hs * (Fi + 0.5 * hs * Kz @ Fi)
        Ad = np.eye(nx) + hs * Kz
        A_ref = np.linalg.matrix_power(Ad, n)
        B_ref = sum(np.linalg.matrix_power(Ad, k) for k in range(n)) @ (hs * Ku)
        np.testing.assert_allclose(z_next.ravel(), zi, rtol=0, atol=1e-10)
        np.testing.assert_allclose(A, A_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(B[:, :nu], B_ref, rtol=0, atol=1e-10)
        # finite differences of the map: the winch angles' rows are exact (theta' = v:
        # theta_next = theta + dt v, whatever J), A and B there equal the map's Jacobian
        step = ca.Function("step", [z, u], [ocp.stage_qp(z, u, *zeros)[0]])
        h = 1e-6
        fd_A = np.column_stack([(np.array(step(z0 + h * e, u0)) - np.array(step(z0 - h * e, u0)))
                                .ravel() / (2 * h) for e in np.eye(nx)])  # fmt: skip
        fd_B = np.column_stack([(np.array(step(z0, u0 + h * e)) - np.array(step(z0, u0 - h * e)))
                                .ravel() / (2 * h) for e in np.eye(nu)])  # fmt: skip
        np.testing.assert_allclose(A[9:], fd_A[9:], atol=1e-8)
        np.testing.assert_allclose(B[9:, :nu], fd_B[9:], atol=1e-8)
        np.testing.assert_allclose(B[9:, :5], ocp.dt * np.eye(5), atol=1e-12)
