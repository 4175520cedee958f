"""Allocation NLPs users write themselves, the built-in objectives, and the
stiffness with every term (issue 17)."""

import casadi as ca
import numpy as np
import pytest
import scipy.optimize
from conftest import random_poses

from analysis import STIFFNESS_TERMS, angle_stiffness, full_stiffness
from cpppms_ocp import ModelInputError, OptionError, Status, make_reference
from cpppms_ocp.allocation import AllocationNLP, AllocationResult, Allocator


@pytest.fixture(scope="module")
def demands(model):
    """100 random poses with demands made from admissible tensions and pressures."""
    rng = np.random.default_rng(17)
    p = model.params
    out = []
    for q in random_poses(rng, 100, h1=(0.36, 0.44)):
        T = rng.uniform(p.f_min + 5, p.f_max - 5, 5)
        P = rng.uniform(p.P_min + 1e4, p.P_max - 1e4)
        H = np.array(model.structure_matrix(q).full())
        w = H @ np.r_[T, float(model.support_force(q, P))]
        out.append((q, w))
    return out


def lp(model, q, w, kind):
    """The same LP by scipy's linprog (HiGHS through scipy), independently built."""
    alloc = Allocator(model, "realtime", compile=False)
    A, b = alloc.problem.constraints_numeric(q, w)
    lo, hi = alloc.problem.y_lo, alloc.problem.y_hi
    p = model.params
    A_eq = np.hstack([A, np.zeros((4, 1))])
    bounds = [(lo[i], hi[i]) for i in range(6)] + [(None, None)]
    if kind == "max-tension":
        c = np.r_[np.zeros(6), p.f_mean]  # t scaled by f_mean
        A_ub = np.hstack([np.eye(6)[:5], -np.ones((5, 1))])
        b_ub = np.zeros(5)
    else:  # margin: max m, (y - lo)/span >= m, (hi - y)/span >= m
        span = hi - lo
        c = np.r_[np.zeros(6), -1.0]
        A_ub = np.vstack(
            [np.hstack([-np.diag(1 / span), np.ones((6, 1))]),
             np.hstack([np.diag(1 / span), np.ones((6, 1))])]
        )  # fmt: skip
        b_ub = np.r_[-lo / span, hi / span]
    res = scipy.optimize.linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b, bounds=bounds)
    assert res.status == 0, res.message
    return res.fun


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["max-tension", "margin"])
def test_lp_objectives_equal_an_independent_lp(model, demands, kind):
    alloc = Allocator(model, "nlp", objective=kind)
    for q, w in demands:
        res = alloc.solve(q, np.zeros(4), w)
        assert res.status is Status.OPTIMAL, res.message
        p = model.params
        if kind == "max-tension":
            value = float(np.max(res.tensions))
        else:
            y = np.r_[res.tensions / p.f_mean, res.pressure / p.P_mean]
            lo, hi = alloc.problem.y_lo, alloc.problem.y_hi
            value = -float(np.min(np.minimum(y - lo, hi - y) / (hi - lo)))
        assert value == pytest.approx(lp(model, q, w, kind), abs=1e-6)


def test_smooth_stays_near_the_previous_allocation(model, demands):
    alloc = Allocator(model, "nlp", objective="smooth")
    q, w = demands[0]
    first = alloc.solve(q, np.zeros(4), w)
    second = alloc.solve(q, np.zeros(4), w)  # previous: the last solution
    assert np.allclose(first.tensions, second.tensions, atol=1e-6)
    given = alloc.solve(q, np.zeros(4), w, previous=np.r_[np.full(5, 150.0), 4e5])
    assert given.status is Status.OPTIMAL
    assert np.mean(given.tensions) > np.mean(first.tensions)  # pulled toward 150 N
    with pytest.raises(OptionError, match=r"unknown parameter\(s\) \['bogus'\]"):
        alloc.solve(q, np.zeros(4), w, bogus=1)
    with pytest.raises(OptionError, match="takes no parameters"):
        Allocator(model, "realtime").solve(q, np.zeros(4), w, previous=np.ones(6))


def test_a_user_written_nlp(model, demands):
    nlp = AllocationNLP(model)
    target = nlp.parameter("target", 5, default=np.full(5, 80.0))
    # a non-quadratic objective: IPOPT; closest to a target, pressure kept low
    nlp.minimize(ca.sumsqr((nlp.T - target) / 10.0) + (nlp.P / 1e5) ** 4)
    nlp.subject_to(nlp.T[0] - nlp.T[1], lb=-5.0, ub=5.0)
    alloc = Allocator.from_nlp(nlp)
    q = model.home
    w = np.array(model.gravity(q).full()).ravel()  # symmetric: T1 = T2 is reachable
    res = alloc.solve(q, np.zeros(4), w, target=np.full(5, 60.0))
    assert isinstance(res, AllocationResult) and res.status is Status.OPTIMAL, res.message
    assert abs(res.tensions[0] - res.tensions[1]) <= 5.0 + 1e-6
    assert res.residual_norm < 1e-6 and res.method == "custom/ipopt"
    quad = AllocationNLP(model)
    quad.minimize(ca.sumsqr(quad.T - 100.0))
    assert Allocator.from_nlp(quad).method == "custom"  # a QP: HiGHS
    assert Allocator.from_nlp(quad).name == "custom/highs"
    with pytest.raises(OptionError, match="no objective"):
        Allocator.from_nlp(AllocationNLP(model))
    with pytest.raises(ModelInputError, match="needs the parameter 'x'"):
        n2 = AllocationNLP(model)
        n2.parameter("x", 1)
        n2.minimize(ca.sumsqr(n2.T))
        Allocator.from_nlp(n2).solve(q, np.zeros(4), w)


def restoring(model, q, theta, P):
    H = np.array(model.structure_matrix(q).full())
    T = np.array(model.tensions(q, np.zeros(4), theta).full()).ravel()
    return (
        H @ np.r_[T, float(model.support_force(q, P))] - np.array(model.gravity(q).full()).ravel()
    )


def test_full_stiffness_matches_finite_differences(model, rng):
    p = model.params
    for q in random_poses(rng, 10, h1=(0.35, 0.45)):
        T = rng.uniform(p.f_min + 20, p.f_max - 20, 5)
        P = rng.uniform(p.P_min, p.P_max)
        theta = np.array(model.winch_angles(q, np.zeros(4), T).full()).ravel()
        h = 1e-6
        r = [restoring(model, q + h * e, theta, P) - restoring(model, q - h * e, theta, P)
             for e in np.eye(4)]  # fmt: skip
        J = np.column_stack(r) / (2 * h)
        K = full_stiffness(model, q, T, P)
        assert np.max(np.abs(K + J)) <= 1e-6 * np.max(np.abs(K))


def test_the_terms_add_up_and_the_muscle_term_follows_the_pressure(model):
    q = model.home
    T = np.full(5, 100.0)
    parts = {t: full_stiffness(model, q, T, 3e5, terms=(t,)) for t in STIFFNESS_TERMS}
    np.testing.assert_allclose(sum(parts.values()), full_stiffness(model, q, T, 3e5), atol=1e-9)
    p = model.params
    h1 = q[3]
    expected = -6 * p.a * h1 * (3e5 - p.P0)  # dF_m/dS = -6 a S (P - P0)
    assert parts["muscle"][3, 3] == pytest.approx(expected, rel=1e-12)
    assert full_stiffness(model, q, T, 4e5, terms=("muscle",))[3, 3] > parts["muscle"][3, 3]
    # the geometric term grows with the tensions
    g2 = full_stiffness(model, q, 2 * T, 3e5, terms=("geometric",))
    np.testing.assert_allclose(g2, 2 * parts["geometric"], rtol=1e-12)
    with pytest.raises(ValueError, match="terms"):
        full_stiffness(model, q, T, 3e5, terms=("bogus",))


def test_stiffness_aware_allocation_is_stiffer(model, demands):
    stiff = Allocator(model, "nlp", objective="stiffness")
    l2 = Allocator(model, "realtime")
    for q, w in demands[:5]:
        a, b = stiff.solve(q, np.zeros(4), w), l2.solve(q, np.zeros(4), w)
        assert a.status is Status.OPTIMAL, a.message
        ka = angle_stiffness(full_stiffness(model, q, a.tensions, a.pressure))
        kb = angle_stiffness(full_stiffness(model, q, b.tensions, b.pressure))
        assert np.prod(ka) >= np.prod(kb) * (1 - 1e-9)  # it maximises the determinant


@pytest.mark.slow
def test_trajectory_allocation_limits_rates_and_follows_the_valve(model):
    from cpppms_ocp.allocation.trajectory import allocate_trajectory

    circle = make_reference("circle")
    times = np.linspace(0.0, 2.0, 21)
    per_step = [
        Allocator(model, "realtime").solve(
            q, dq, np.array(model.inverse_dynamics(q, dq, a).full()).ravel()
        )
        for q, dq, a in zip(*circle.sample(times))
    ]
    rate_step = np.max(np.abs(np.diff([r.tensions for r in per_step], axis=0))) / 0.1
    res = allocate_trajectory(model, circle, times, rate_max=0.6 * rate_step)
    assert res.status is Status.OPTIMAL, res.message
    assert np.max(res.residual) < 1e-8
    assert res.max_tension_rate() <= 0.6 * rate_step * (1 + 1e-6)  # per-step: rate_step
    p = model.params
    qs, dqs, _ = circle.sample(times)
    for k in range(len(times) - 1):  # the pressure moves only as the valve can move it
        hi = float(model.pressure_rate(qs[k], dqs[k], res.pressure[k], p.U_max))
        lo = float(model.pressure_rate(qs[k], dqs[k], res.pressure[k], -p.U_max))
        assert lo - 1e-3 <= res.pressure_rate[k] <= hi + 1e-3
    assert np.all((p.f_min - 1e-6 <= res.tensions) & (res.tensions <= p.f_max + 1e-6))
    fast = allocate_trajectory(
        model, make_reference("circle", period=0.15), np.linspace(0, 0.15, 16)
    )
    assert fast.status is Status.INFEASIBLE and "cannot be balanced" in fast.message
    with pytest.raises(OptionError, match="equally spaced"):
        allocate_trajectory(model, circle, [0.0, 0.1, 0.3])


def test_improved_closed_form_against_the_qp_it_approximates(model):
    """The improved closed form is the QP's optimum without an active bound, and a
    feasible allocation no cheaper than the QP's otherwise; it may fail where the QP
    succeeds, which it reports as a solver failure, never as infeasible."""
    rng = np.random.default_rng(2)
    p = model.params
    cf, qp = Allocator(model, "closed-form"), Allocator(model, "realtime")
    succeeded = with_bounds = 0
    for _ in range(200):
        q = np.r_[rng.uniform(-1, 1), rng.uniform(-0.6, 0.6, 2), rng.uniform(0.36, 0.44)]
        near = rng.choice([p.f_min + 0.5, p.f_max - 0.5], 5)
        T = np.where(rng.random(5) < 0.4, near, rng.uniform(p.f_min, p.f_max, 5))
        P = rng.uniform(p.P_min, p.P_max)
        H = np.array(model.structure_matrix(q).full())
        w = H @ np.r_[T, float(model.support_force(q, P))]
        a, b = cf.solve(q, np.zeros(4), w), qp.solve(q, np.zeros(4), w)
        assert b.success
        with_bounds += bool(b.active)
        if not a.success:
            assert a.status is Status.SOLVER_FAILED and "closed form" in a.message
            continue
        succeeded += 1
        assert a.residual_norm < 1e-8
        assert a.cost >= b.cost - 1e-9
        if not b.active:
            np.testing.assert_allclose(a.tensions, b.tensions, atol=1e-7)
    assert with_bounds > 50 and succeeded >= 190  # measured: 199 of 200


_MIN_NORM_QP = {}


def min_norm_qp(A, b, lo, hi, weights):
    """``min 1/2 sum w_i y_i^2`` s.t. ``A y = b``, ``lo <= y <= hi``, built here on
    CasADi's qpOASES (an exact active-set QP solver none of the project's allocators
    uses), independently of the project's problem code; returns its optimal value."""
    if "solver" not in _MIN_NORM_QP:
        y, Am, bm = ca.SX.sym("y", 6), ca.SX.sym("A", 4, 6), ca.SX.sym("b", 4)
        wm = ca.SX.sym("w", 6)
        qp = {"x": y, "p": ca.vertcat(ca.vec(Am), bm, wm),
              "f": 0.5 * ca.dot(wm, y**2), "g": Am @ y - bm}  # fmt: skip
        _MIN_NORM_QP["solver"] = ca.qpsol(
            "min_norm", "qpoases", qp, {"printLevel": "none", "error_on_fail": True}
        )
    sol = _MIN_NORM_QP["solver"](
        p=np.r_[A.ravel(order="F"), b, weights], lbx=lo, ubx=hi, lbg=0, ubg=0
    )
    return float(sol["f"])


def test_puncture_against_the_min_norm_qp_it_approximates(model, demands):
    """The puncture method is the minimum-norm QP's optimum when the minimum-norm
    allocation is admissible, and otherwise an admissible allocation balancing the
    demand whose cost is no lower than the QP's; where the improved closed form it
    starts from fails, it says so as a solver failure."""
    rng = np.random.default_rng(5)
    p = model.params
    pm = Allocator(model, "puncture")
    lo, hi, wts = pm.problem.y_lo, pm.problem.y_hi, pm.problem.weights
    near_bounds = []
    for q in random_poses(rng, 200, h1=(0.36, 0.44)):
        near = rng.choice([p.f_min + 0.5, p.f_max - 0.5], 5)
        T = np.where(rng.random(5) < 0.4, near, rng.uniform(p.f_min, p.f_max, 5))
        H = np.array(model.structure_matrix(q).full())
        P = rng.uniform(p.P_min, p.P_max)
        near_bounds.append((q, H @ np.r_[T, float(model.support_force(q, P))]))
    ratios, failed, exact = [], 0, 0
    for q, w in demands + near_bounds:
        res = pm.solve(q, np.zeros(4), w)
        if not res.success:
            assert res.status is Status.SOLVER_FAILED and "puncture method" in res.message
            failed += 1
            continue
        A, b = pm.problem.constraints_numeric(q, w)
        y = np.r_[res.tensions / p.f_mean, res.pressure / p.P_mean]
        assert np.all(y >= lo - 1e-12) and np.all(y <= hi + 1e-12)
        assert res.residual_norm < 1e-8
        assert res.cost == pytest.approx(0.5 * wts @ y**2, rel=1e-12)
        best = min_norm_qp(A, b, lo, hi, wts)
        assert res.cost >= best * (1 - 1e-9)
        if not res.active:  # the minimum-norm allocation itself: the QP's optimum
            assert res.cost == pytest.approx(best, rel=1e-9)
            exact += 1
        ratios.append(res.cost / best)
    # measured on these 300 demands: 1 failure (the improved closed form's), the
    # minimum-norm allocation admissible in 155; where it is not, the cost is
    # 0.1 % above the QP's in the median and 20 % at most. The improved closed form
    # alone (the segment's far end) fails this test.
    punctured = [r for r in ratios if r > 1 + 1e-9]
    assert failed <= 5 and exact > 50 and len(punctured) > 50
    assert np.median(punctured) < 1.005 and max(punctured) < 1.3


def test_barycenter_against_the_margin_lp_it_approximates(model, demands):
    """The mean of the admissible polygon's vertices is admissible, balances the
    demand, and keeps a margin between 0 and the largest margin (the LP)."""
    bary, lp_margin = Allocator(model, "barycenter"), Allocator(model, "nlp", objective="margin")
    lo, hi = bary.problem.y_lo, bary.problem.y_hi
    p = model.params

    def margin(r):
        y = np.r_[r.tensions / p.f_mean, r.pressure / p.P_mean]
        return float(np.min(np.minimum(y - lo, hi - y) / (hi - lo)))

    ratios = []
    for q, w in demands:
        a, b = bary.solve(q, np.zeros(4), w), lp_margin.solve(q, np.zeros(4), w)
        assert a.status is Status.OPTIMAL and a.residual_norm < 1e-8, a.message
        assert 0.0 <= margin(a) <= margin(b) + 1e-9
        ratios.append(margin(a) / margin(b))
    assert np.median(ratios) > 0.5  # measured on these demands: about 0.77
    res = bary.solve(model.home, np.zeros(4), [0, 60, 0, 0])
    assert res.status is Status.INFEASIBLE and "cable 5 at f_max 200 N" in res.message
