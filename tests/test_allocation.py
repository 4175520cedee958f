"""Allocation: three interchangeable methods, cross-checked (issue 4)."""

import numpy as np
import pytest
from conftest import random_poses
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from cpppms_ocp import ModelInputError, OptionError, SolverError
from cpppms_ocp.allocation import (
    QP_BACKENDS,
    AllocationResult,
    AllocationStatus,
    Allocator,
    static_demand,
)


@pytest.fixture(scope="module")
def allocators(model):
    return {
        "realtime": Allocator(model, "realtime"),
        "qp": Allocator(model, "qp"),
        "qpoases": Allocator(model, "qp", backend="qpoases"),
        "nlp": Allocator(model, "nlp"),
    }


def feasible_demands(model, rng, n):
    """Random poses with demands made from admissible tensions and pressures, some of
    them on the bounds, so each is feasible by construction."""
    p = model.params
    out = []
    for q in random_poses(rng, n, h1=(0.33, 0.46)):
        dq = rng.normal(size=4) * 0.2
        T = rng.uniform(p.f_min + 5, p.f_max - 5, 5)
        P = rng.uniform(p.P_min * 1.2, p.P_max * 0.95)
        H = np.array(model.structure_matrix(q).full())
        w = H @ np.append(T, float(model.support_force(q, P)))
        out.append((q, dq, w))
    return out


def kkt_residual(alloc: Allocator, q, w, res: AllocationResult) -> float:
    """Stationarity of 1/2 |y - 1|_W^2 + lam^T (A y - b) - mu_l (y - lo) + mu_u (y - hi),
    with the multipliers fitted by least squares and their signs checked."""
    prob = alloc.problem
    A, _ = prob.constraints_numeric(q, w)
    y = np.append(res.tensions / prob.scale[0], res.pressure / prob.scale[5])
    grad = prob.weights * (y - 1.0)
    cols = [A.T]
    signs = []
    for i in range(6):
        if y[i] <= prob.y_lo[i] + 1e-7:
            e = np.zeros((6, 1))
            e[i] = -1.0
            cols.append(e)
            signs.append(True)
        elif y[i] >= prob.y_hi[i] - 1e-7:
            e = np.zeros((6, 1))
            e[i] = 1.0
            cols.append(e)
            signs.append(True)
    M = np.hstack(cols)
    mult, *_ = np.linalg.lstsq(M, -grad, rcond=None)
    stationarity = np.linalg.norm(M @ mult + grad)
    mu = mult[4:]
    assert np.all(mu >= -1e-7), f"wrong-sign bound multipliers {mu}"
    return float(stationarity)


@pytest.mark.slow
def test_three_methods_agree_on_500_feasible_demands(model, allocators, rng):
    worst = {"T": 0.0, "P": 0.0, "w": 0.0, "kkt": 0.0}
    n_active = 0
    for q, dq, w in feasible_demands(model, rng, 500):
        results = {k: a.solve(q, dq, w) for k, a in allocators.items() if k != "qpoases"}
        ref = results["qp"]
        assert ref.status is AllocationStatus.OPTIMAL, ref.message
        n_active += bool(ref.active)
        for res in results.values():
            assert res.status is AllocationStatus.OPTIMAL, res.message
            worst["T"] = max(worst["T"], np.max(np.abs(res.tensions - ref.tensions) / ref.tensions))
            worst["P"] = max(worst["P"], abs(res.pressure - ref.pressure) / ref.pressure)
            worst["w"] = max(worst["w"], res.residual_norm / max(1.0, np.linalg.norm(w)))
            assert np.all(res.tensions >= model.params.f_min - 1e-6)
            assert np.all(res.tensions <= model.params.f_max + 1e-6)
        worst["kkt"] = max(
            worst["kkt"], kkt_residual(allocators["realtime"], q, w, results["realtime"])
        )
    assert worst["T"] < 1e-6 and worst["P"] < 1e-6, worst
    assert worst["w"] < 1e-8, worst
    assert worst["kkt"] < 1e-8, worst


def test_methods_agree_with_active_bounds(model, allocators, rng):
    """Demands whose optimum lies on bounds: the same active set and values everywhere."""
    found = 0
    for _ in range(400):
        q = random_poses(rng, 1)[0]
        w = np.concatenate([rng.uniform(-8, 8, 3), rng.uniform(-100, 400, 1)])
        ref = allocators["qpoases"].solve(q, np.zeros(4), w)
        if not (ref.success and ref.active):
            continue
        found += 1
        for res in (a.solve(q, np.zeros(4), w) for a in allocators.values()):
            assert res.success, res.message
            assert res.active == ref.active
            np.testing.assert_allclose(res.tensions, ref.tensions, rtol=1e-6)
            assert res.pressure == pytest.approx(ref.pressure, rel=1e-6)
        if found == 15:
            break
    assert found == 15


def test_home_pose_at_rest_balances_gravity(model, allocators):
    q = model.home
    w = static_demand(model, q)
    np.testing.assert_allclose(w, [0, 0, 0, model.params.m_u * model.params.g0], atol=1e-12)
    for alloc in allocators.values():
        res = alloc.solve(q, np.zeros(4), w)
        assert res.success
        # the plant at rest with these commands does not accelerate
        x = np.concatenate([q, np.zeros(4), [res.pressure]])
        dx = np.array(model.ode(x, np.append(res.theta, 0.0)).full()).ravel()
        np.testing.assert_allclose(dx[4:8], 0.0, atol=1e-6)
        # symmetric pose: cables 1-2 and 3-4 share the load equally
        assert res.tensions[0] == pytest.approx(res.tensions[1], rel=1e-8)
        assert res.tensions[2] == pytest.approx(res.tensions[3], rel=1e-8)


def test_theta_reproduces_tensions_on_the_plant(model, allocators, rng):
    for q, dq, w in feasible_demands(model, rng, 5):
        for alloc in allocators.values():
            res = alloc.solve(q, dq, w)
            T_plant = np.array(model.tensions(q, dq, res.theta).full()).ravel()
            np.testing.assert_allclose(T_plant, res.tensions, rtol=1e-6)


def test_infeasible_demand_least_violation(model, allocators):
    q = model.home
    w = np.array([0.0, 60.0, 0.0, 0.0])  # 60 N m in pitch: beyond any admissible tension
    norms = []
    for alloc in allocators.values():
        res = alloc.solve(q, np.zeros(4), w)
        assert res.status is AllocationStatus.INFEASIBLE, res.message
        assert np.all(res.tensions >= model.params.f_min - 1e-6)
        assert np.all(res.tensions <= model.params.f_max + 1e-6)
        assert model.params.P_min - 1e-3 <= res.pressure <= model.params.P_max + 1e-3
        assert np.all(np.isfinite(res.theta))
        assert "cable 5 at f_max 200 N" in res.message
        assert "N m in pitch" in res.message
        norms.append(res.residual_norm)
    # least violation: every method finds the same smallest residual
    np.testing.assert_allclose(norms, norms[0], rtol=1e-5)
    assert norms[0] > 1.0
    with pytest.raises(SolverError, match="infeasible: .*cable 5 at f_max"):
        allocators["realtime"].solve(q, np.zeros(4), w, strict=True)
    strict = Allocator(model, "realtime", strict=True)
    with pytest.raises(SolverError) as info:
        strict.solve(q, np.zeros(4), w)
    assert info.value.result.status is AllocationStatus.INFEASIBLE


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_each_qp_backend(model, backend, allocators):
    """A sequence of demands: each answer must be the new demand's (a solver that
    kept returning its first solution would fail here)."""
    alloc = Allocator(model, "qp", backend=backend)
    q = np.array([0.1, -0.2, 0.3, 0.42])
    for w in ([0.5, -1.0, 2.0, 25.0], [-1.0, 0.5, -2.0, 30.0], [2.0, 1.0, 0.0, 20.0]):
        res = alloc.solve(q, np.zeros(4), np.array(w))
        ref = allocators["realtime"].solve(q, np.zeros(4), np.array(w))
        assert res.success, res.message
        np.testing.assert_allclose(res.tensions, ref.tensions, rtol=1e-5)
    assert res.method == f"qp/{backend}"


def test_warm_start_does_not_change_the_answer(model, rng):
    cold = Allocator(model, "nlp", warm_start=False)
    warm = Allocator(model, "nlp")
    for q, dq, w in feasible_demands(model, rng, 5):
        a, b = cold.solve(q, dq, w), warm.solve(q, dq, w)
        np.testing.assert_allclose(a.tensions, b.tensions, rtol=1e-7)


def test_interpreted_realtime_matches_compiled(model, allocators, rng):
    vm = Allocator(model, "realtime", compile=False)
    assert not vm.compiled
    for q, dq, w in feasible_demands(model, rng, 5):
        np.testing.assert_allclose(
            vm.solve(q, dq, w).tensions, allocators["realtime"].solve(q, dq, w).tensions, rtol=1e-12
        )


# ------------------------------------------------------------------ properties
pose = st.tuples(
    st.floats(-1.5, 1.5), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(0.31, 0.48)
)
demand = st.tuples(st.floats(-15, 15), st.floats(-15, 15), st.floats(-15, 15), st.floats(-400, 800))


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(q=pose, w=demand)
@example(q=(0.7734375, 0.0, 0.875, 0.44921875), w=(0.78125, 0.0, 0.875, 0.0))
def test_property_realtime_vs_qp(model, allocators, q, w):
    """Any pose and demand (feasible or not): finite, admissible, consistent status,
    and the two exact QP methods agree on the residual."""
    q, w = np.array(q), np.array(w)
    a = allocators["realtime"].solve(q, np.zeros(4), w)
    b = allocators["qpoases"].solve(q, np.zeros(4), w)
    p = model.params
    for r in (a, b):
        assert r.status in (AllocationStatus.OPTIMAL, AllocationStatus.INFEASIBLE), r.message
        assert np.all(np.isfinite(r.tensions)) and np.all(np.isfinite(r.theta))
        assert np.all(r.tensions >= p.f_min - 1e-6) and np.all(r.tensions <= p.f_max + 1e-6)
        assert p.P_min - 1e-2 <= r.pressure <= p.P_max + 1e-2
    assert a.status == b.status
    if a.success:
        assert a.residual_norm < 1e-8 * max(1, np.linalg.norm(w))
        np.testing.assert_allclose(a.tensions, b.tensions, rtol=1e-6, atol=1e-6)
    else:  # least violation: qpOASES may stop its homotopy early (seen: 1.6e-4 apart)
        assert a.residual_norm == pytest.approx(b.residual_norm, rel=1e-3, abs=1e-6)


# ------------------------------------------------------------------ bad input
def test_unknown_and_bad_options_raise(model):
    with pytest.raises(
        OptionError, match=r"method = 'lp' is not valid; valid methods: nlp, qp, realtime"
    ):
        Allocator(model, "lp")
    with pytest.raises(
        OptionError, match=r"unknown option\(s\) \['backend'\] for method 'nlp'; valid"
    ):
        Allocator(model, "nlp", backend="osqp")
    with pytest.raises(OptionError, match=r"backend = 'gurobi' is not valid; valid: qpoases"):
        Allocator(model, "qp", backend="gurobi")
    with pytest.raises(OptionError, match=r"weights must be a number or 6 finite numbers"):
        Allocator(model, "realtime", weights=[1, 1, 1])
    with pytest.raises(OptionError, match=r"tol = -1 must be > 0"):
        Allocator(model, "qp", tol=-1)


def test_bad_inputs_raise(model, allocators):
    alloc = allocators["realtime"]
    with pytest.raises(ModelInputError, match=r"h1 = 0.6 m is outside the muscle's valid range"):
        alloc.solve([0, 0, 0, 0.6], np.zeros(4), np.zeros(4))
    with pytest.raises(ModelInputError, match=r"w = \[nan, 0.0, 0.0, 0.0\] must be finite"):
        alloc.solve(model.home, np.zeros(4), [np.nan, 0, 0, 0])
    with pytest.raises(ModelInputError, match=r"w must have shape \(4,\)"):
        alloc.solve(model.home, np.zeros(4), [0, 0, 0])
    with pytest.raises(ValueError, match=r"dq"):
        alloc.solve(model.home, [0, np.inf, 0, 0], np.zeros(4))
    with pytest.raises(TypeError):
        Allocator("model")  # type: ignore[arg-type]
