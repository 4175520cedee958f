"""The symbolic model against independent references (docs/spec.md sections 1-3)."""

import casadi as ca
import numpy as np
import pytest
from conftest import random_poses
from scipy.optimize import linprog

from cpppms_ocp import CpppmsModel, ModelInputError


def arr(x):
    return np.array(ca.DM(x).full())


# ---------------------------------------------------------------- Appendix A
def appendix_a_jt(q, h2):
    a, b, g, _ = q
    S, C = np.sin, np.cos
    return np.array(
        [
            [
                (-S(a) * S(b) * C(g) + C(a) * S(g)) * h2,
                C(a) * C(b) * C(g) * h2,
                (-C(a) * S(b) * S(g) + S(a) * C(g)) * h2,
                0,
            ],
            [
                (C(a) * S(b) * C(g) + S(a) * S(g)) * h2,
                S(a) * C(b) * C(g) * h2,
                (-S(a) * S(b) * S(g) - C(a) * C(g)) * h2,
                0,
            ],
            [0, -S(b) * C(g) * h2, -C(b) * S(g) * h2, 1],
        ]
    )


def appendix_a_jr(q):
    a, b, _, _ = q
    S, C = np.sin, np.cos
    return np.array([[0, -S(a), C(a) * C(b), 0], [0, C(a), S(a) * C(b), 0], [1, 0, -S(b), 0]])


def test_jacobians_match_appendix_a(model, params, rng):
    for q in random_poses(rng, 50):
        np.testing.assert_allclose(
            arr(model.jacobian_t(q)), appendix_a_jt(q, params.h2), atol=1e-13
        )
        np.testing.assert_allclose(arr(model.jacobian_r(q)), appendix_a_jr(q), atol=1e-13)


def test_end_effector_matches_eq32(model, params, rng):
    for q in random_poses(rng, 20):
        a, b, g, h1 = q
        S, C = np.sin, np.cos
        expected = [
            params.h2 * (C(a) * S(b) * C(g) + S(a) * S(g)),
            params.h2 * (S(a) * S(b) * C(g) - C(a) * S(g)),
            h1 + params.h2 * C(b) * C(g),
        ]
        np.testing.assert_allclose(arr(model.end_effector(q)).ravel(), expected, atol=1e-14)


def central_difference(f, q, h=1e-6):
    cols = []
    for k in range(4):
        e = np.zeros(4)
        e[k] = h
        cols.append((f(q + e) - f(q - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def test_jacobian_t_finite_differences(model, rng):
    for q in random_poses(rng, 20):
        fd = central_difference(lambda z: arr(model.end_effector(z)).ravel(), q)
        np.testing.assert_allclose(arr(model.jacobian_t(q)), fd, atol=1e-8)


def test_jacobian_r_finite_differences_of_rotation(model, rng):
    """omega = vee(dR/dt R^T): differentiate the rotation numerically along each q_k."""
    for q in random_poses(rng, 20):
        R = arr(model.rotation(q))
        dR = central_difference(lambda z: arr(model.rotation(z)), q)  # 3x3x4
        cols = []
        for k in range(4):
            W = dR[:, :, k] @ R.T
            np.testing.assert_allclose(W, -W.T, atol=1e-8)  # skew-symmetric
            cols.append([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(arr(model.jacobian_r(q)), np.array(cols).T, atol=1e-8)


def test_rotation_is_orthonormal_zyx(model, rng):
    for q in random_poses(rng, 10):
        R = arr(model.rotation(q))
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0)
        a, b, g, _ = q
        Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
        Rx = np.array([[1, 0, 0], [0, np.cos(g), -np.sin(g)], [0, np.sin(g), np.cos(g)]])
        np.testing.assert_allclose(R, Rz @ Ry @ Rx, atol=1e-14)


def test_cable_geometry_eq1_to_7(model, params, rng):
    for q in random_poses(rng, 10):
        a, b, g, h1 = q
        R = arr(model.rotation(q))
        S = arr(model.cable_lengths(q)).ravel()
        s = arr(model.cable_directions(q))
        for i in range(5):
            A = params.Ra * np.array([np.cos(params.phi[i]), np.sin(params.phi[i]), 0])
            B = params.Rb * np.array([np.cos(params.psi[i]), np.sin(params.psi[i]), 0])
            r_AB = -A + np.array([0, 0, h1]) + R @ B
            assert S[i] == pytest.approx(np.linalg.norm(r_AB), rel=1e-14)
            np.testing.assert_allclose(s[:, i], r_AB / np.linalg.norm(r_AB), atol=1e-14)


def test_structure_matrix_is_virtual_work(model, rng):
    """Column i of H: generalized force of a unit pull at B_i toward A_i; column 6:
    a unit push at C along +z. Both by finite differences of point positions."""
    for q in random_poses(rng, 20):
        H = arr(model.structure_matrix(q))
        s = arr(model.cable_directions(q))
        dB = central_difference(lambda z: arr(model.cable_attachments(z)), q)  # 3x5x4
        for i in range(5):
            np.testing.assert_allclose(H[:, i], dB[:, i, :].T @ (-s[:, i]), atol=1e-8)
        # the same from the cable lengths: a pull does work -T dS
        dS = central_difference(lambda z: arr(model.cable_lengths(z)).ravel(), q)
        np.testing.assert_allclose(H[:, :5], -dS.T, atol=1e-8)
        np.testing.assert_allclose(H[:, 5], [0, 0, 0, 1], atol=1e-15)


def test_mass_matrix_from_kinetic_energy(model, params, rng):
    """dq^T M dq = 2 T with T computed from finite-difference velocities."""
    I_E = np.diag(params.inertia)
    for q in random_poses(rng, 10):
        dq = rng.normal(size=4)
        h = 1e-6
        rE = lambda z: arr(model.end_effector(z)).ravel()  # noqa: E731
        v = (rE(q + h * dq) - rE(q - h * dq)) / (2 * h)
        R0 = arr(model.rotation(q))
        dR = (arr(model.rotation(q + h * dq)) - arr(model.rotation(q - h * dq))) / (2 * h)
        Wb = R0.T @ dR  # body-frame angular velocity, skew
        wb = np.array([Wb[2, 1], Wb[0, 2], Wb[1, 0]])
        T = 0.5 * params.m_u * v @ v + 0.5 * wb @ I_E @ wb
        M = arr(model.mass_matrix(q))
        np.testing.assert_allclose(M, M.T, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(M) > 0)
        assert dq @ M @ dq == pytest.approx(2 * T, rel=1e-7)
        assert float(model.kinetic_energy(q, dq)) == pytest.approx(T, rel=1e-7)


def test_inverse_and_forward_dynamics_are_inverse(model, rng):
    for q in random_poses(rng, 10):
        dq, ddq = rng.normal(size=4), rng.normal(size=4)
        tau = arr(model.inverse_dynamics(q, dq, ddq)).ravel()
        np.testing.assert_allclose(arr(model.forward_dynamics(q, dq, tau)).ravel(), ddq, atol=1e-9)


def test_bias_matches_newton_euler(model, params, rng):
    """c(q, dq) = J_t^T m dJ_t dq + J_r^T (I_w dJ_r dq + omega x I_w omega), with the
    Jacobian rates by finite differences along dq: an independent Newton-Euler check,
    including the gyroscopic term the paper omits."""
    I_E = np.diag(params.inertia)
    for q in random_poses(rng, 10):
        dq = rng.normal(size=4)
        h = 1e-6
        Jt = lambda z: arr(model.jacobian_t(z))  # noqa: E731
        Jr = lambda z: arr(model.jacobian_r(z))  # noqa: E731
        dJt = (Jt(q + h * dq) - Jt(q - h * dq)) / (2 * h)
        dJr = (Jr(q + h * dq) - Jr(q - h * dq)) / (2 * h)
        R = arr(model.rotation(q))
        I_w = R @ I_E @ R.T
        w = Jr(q) @ dq
        c_ne = Jt(q).T @ (params.m_u * dJt @ dq) + Jr(q).T @ (I_w @ dJr @ dq + np.cross(w, I_w @ w))
        c = arr(model.bias(q, dq)).ravel() - arr(model.gravity(q)).ravel()
        np.testing.assert_allclose(c, c_ne, atol=1e-7)
        g_ne = Jt(q).T @ np.array([0.0, 0.0, params.m_u * params.g0])
        np.testing.assert_allclose(arr(model.gravity(q)).ravel(), g_ne, atol=1e-12)


def test_gyroscopic_term_present(params):
    """Spin about the body axis while tilted: with I_xx + m h2^2 != I_zz the paper's
    eta (no omega x I omega) and the exact bias differ. (With the default values the
    two inertias coincide, so a changed inertia is used.)"""
    m = CpppmsModel(params.replace(inertia=(0.02, 0.02, 0.035)))
    q = np.array([0.0, 0.3, 0.0, 0.4])
    dq = np.array([5.0, 0.0, 0.0, 0.0])
    c = arr(m.bias(q, dq)).ravel() - arr(m.gravity(q)).ravel()
    assert abs(c[1]) > 1e-3


# ------------------------------------------------------------ energy conservation
def _integrate(rhs, x0, t_final, tol=1e-13):
    x = ca.SX.sym("x", x0.size)
    F = ca.integrator(
        "F",
        "cvodes",
        {"x": x, "ode": rhs(x)},
        0.0,
        t_final,
        {"abstol": tol, "reltol": tol, "max_num_steps": 10**7},
    )
    return np.array(F(x0=x0)["xf"].full()).ravel()


@pytest.mark.parametrize("with_gravity", [False, True])
def test_free_motion_conserves_energy(model, rng, with_gravity):
    """No cables, no support: M ddq + c (+ g) = 0 conserves kinetic (total) energy."""
    M, bias, grav = (ca.Function(f) for f in (model.mass_matrix, model.bias, model.gravity))
    KE, PE = ca.Function(model.kinetic_energy), ca.Function(model.potential_energy)

    def rhs(x):
        q, dq = x[:4], x[4:]
        b = bias(q, dq) if with_gravity else bias(q, dq) - grav(q)
        return ca.vertcat(dq, ca.solve(M(q), -b))

    for _ in range(3):
        q0 = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), 0.4])
        dq0 = np.concatenate([rng.uniform(-0.25, 0.25, 3), [rng.uniform(-0.05, 0.05)]])
        xf = _integrate(rhs, np.concatenate([q0, dq0]), 2.0)

        def energy(q, dq):
            e = float(KE(q, dq))
            return e + float(PE(q)) if with_gravity else e

        e0, e1 = energy(q0, dq0), energy(xf[:4], xf[4:])
        assert abs(xf[1]) < 1.2  # stayed clear of the ZYX singularity
        assert abs(e1 - e0) / abs(e0) < 1e-6


def _plant_energy(m, theta, x):
    """Kinetic + gravity + cable elastic + spring + gas energy of the plant (J)."""
    p = m.params
    EA, L = p.E * p.A_a, p.R_p * np.asarray(theta)
    q, dq, P = x[:4], x[4:8], x[8]
    e = float(m.kinetic_energy(q, dq)) + float(m.potential_energy(q))
    S = arr(m.cable_lengths(q)).ravel()
    if p.cable_law == "physical":  # T = EA (S - L) / S for S > L: U' = T
        U_c = np.where(S > L, EA * (S - L * np.log(S) - (L - L * np.log(L))), 0.0)
    else:  # paper: T = EA (L - S) / S for S < L
        U_c = np.where(S < L, EA * (L * np.log(S) - S - (L * np.log(L) - L)), 0.0)
    e += U_c.sum()
    h1 = q[3]
    e += 0.5 * p.k_s * (p.h10 - h1) ** 2
    V = p.a * h1**3 + p.b * h1
    return e + P * V / (p.lam - 1.0) + p.P0 * V  # adiabatic gas + work against ambient


def _plant_run(params, t_final, tol=1e-11):
    m = CpppmsModel(params)
    q0 = m.home
    T0 = np.array([105.0, 105.0, 60.0, 60.0, 30.0])
    theta = arr(m.winch_angles(q0, np.zeros(4), T0)).ravel()
    x0 = np.concatenate([q0, [0.0, 0.05, -0.05, 0.0], [3e5]])
    ode = ca.Function(m.ode)
    xf = _integrate(lambda x: ode(x, ca.DM(np.concatenate([theta, [0.0]]))), x0, t_final, tol)
    return m, theta, x0, xf


@pytest.mark.parametrize("law", ["physical", "paper"])
def test_full_plant_conserves_energy_without_damping(params, law):
    """mu = 0, valve closed: the plant ODE conserves kinetic + gravity + cable elastic
    + spring + gas energy (cables may go slack: the exact switch is conservative)."""
    m, theta, x0, xf = _plant_run(params.replace(mu=0.0, cable_law=law), 0.03)
    assert np.linalg.norm(xf[:8] - x0[:8]) > 1e-3  # it moved
    e0, e1 = _plant_energy(m, theta, x0), _plant_energy(m, theta, xf)
    assert abs(e1 - e0) / abs(e0) < 1e-6


def test_cable_damping_dissipates_physical_law(params):
    """Physical law: mu dS opposes the motion, so energy falls. The paper's literal
    law (-mu dS) instead gains energy: the erratum documented in docs/model.md."""
    m, theta, x0, xf = _plant_run(params.replace(mu=50.0), 0.03)
    assert _plant_energy(m, theta, xf) < _plant_energy(m, theta, x0) - 1e-3
    m, theta, x0, xf = _plant_run(params.replace(mu=50.0, cable_law="paper"), 0.03)
    assert _plant_energy(m, theta, xf) > _plant_energy(m, theta, x0) + 1e-3


def test_cable_stiffness_sign(params):
    """Physical law: lengthening a cable raises its tension (dT/dS = E A_a L / S^2 > 0);
    the paper's law has the opposite sign (negative stiffness)."""
    for law, sign in (("physical", 1.0), ("paper", -1.0)):
        m = CpppmsModel(params.replace(cable_law=law, mu=0.0))
        q = m.home
        theta = arr(m.winch_angles(q, np.zeros(4), np.full(5, 105.0))).ravel()
        q2 = q + np.array([0.0, 0.0, 0.0, 1e-4])  # platform up: all cables lengthen
        dT = arr(m.tensions(q2, np.zeros(4), theta)).ravel() - 105.0
        assert np.all(sign * dT > 0)


# ----------------------------------------------------------- static equilibrium
def test_home_pose_static_equilibrium_exists(model, params):
    """Some tensions in [f_min, f_max] and a pressure in [P_min, P_max] hold the head
    at rest at home; the exact plant ODE then gives zero acceleration."""
    q = model.home
    H = arr(model.structure_matrix(q))
    g = arr(model.gravity(q)).ravel()
    f0, dfdP = (float(v) for v in model.support_affine(q))
    # unknowns [T1..T5, P]: H_T T + H_p (f0 + dfdP P) = g
    A_eq = np.column_stack([H[:, :5], H[:, 5] * dfdP])
    b_eq = g - H[:, 5] * f0
    bounds = [(params.f_min, params.f_max)] * 5 + [(params.P_min, params.P_max)]
    res = linprog(np.zeros(6), A_eq=A_eq, b_eq=b_eq, bounds=bounds, method="highs")
    assert res.status == 0
    T, P = res.x[:5], res.x[5]
    theta = arr(model.winch_angles(q, np.zeros(4), T)).ravel()
    np.testing.assert_allclose(arr(model.tensions(q, np.zeros(4), theta)).ravel(), T, rtol=1e-12)
    x = np.concatenate([q, np.zeros(4), [P]])
    dx = arr(model.ode(x, np.concatenate([theta, [0.0]]))).ravel()
    np.testing.assert_allclose(dx, 0.0, atol=1e-8)
    assert float(model.support_force(q, P)) == pytest.approx(f0 + dfdP * P, rel=1e-12)
    assert float(model.support_pressure(q, f0 + dfdP * P)) == pytest.approx(P, rel=1e-12)


# --------------------------------------------------------------------- actuators
@pytest.mark.parametrize("law", ["physical", "paper"])
def test_cable_law_eq30_31(params, rng, law):
    p = params.replace(cable_law=law)
    m = CpppmsModel(p)
    q = random_poses(rng, 1)[0]
    dq = rng.normal(size=4) * 0.3
    S = arr(m.cable_lengths(q)).ravel()
    dS = arr(m.cable_length_rates(q, dq)).ravel()
    J_S = arr(m.cable_jacobian(q))
    np.testing.assert_allclose(dS, J_S @ dq, rtol=1e-12)
    stretch = np.array([2e-3, -1e-3, 5e-3, -1e-6, 1e-4])
    EA = p.E * p.A_a
    if law == "physical":
        theta = (S - stretch) / p.R_p  # R_p theta: free length
        expected = np.where(stretch > 0, np.maximum(EA / S * stretch + p.mu * dS, 0.0), 0.0)
    else:
        theta = (S + stretch) / p.R_p  # eq. 27: delta = R theta - S
        expected = np.where(stretch > 0, EA / S * stretch - p.mu * dS, 0.0)
    T = arr(m.tensions(q, dq, theta)).ravel()
    np.testing.assert_allclose(T, expected, rtol=1e-9, atol=1e-9)
    # the inverse law recovers theta from taut tensions
    taut = expected > 0
    theta_inv = arr(m.winch_angles(q, dq, T)).ravel()
    np.testing.assert_allclose(theta_inv[taut], theta[taut], rtol=1e-12)
    assert np.all(T >= 0.0)
    # the taut law: the tension wherever that is positive, affine in theta everywhere
    T_taut = arr(m.tensions_taut(q, dq, theta)).ravel()
    pos = expected > 0
    np.testing.assert_allclose(T_taut[pos], expected[pos], rtol=1e-12)
    damping = p.mu * dS if law == "physical" else -p.mu * dS
    np.testing.assert_allclose(T_taut, EA / S * stretch + damping, rtol=1e-9, atol=1e-12)
    dT = arr(m.tensions_taut(q, dq, theta + 1e-3)).ravel() - T_taut
    sign = -1.0 if law == "physical" else 1.0  # physical: R_p theta is the free length
    np.testing.assert_allclose(dT, sign * EA / S * p.R_p * 1e-3, rtol=1e-6)


def test_smoothed_slack_tends_to_exact(params, rng):
    q = np.array([0.1, 0.2, -0.1, 0.4])
    dq = np.array([0.1, -0.2, 0.3, 0.01])
    errors = []
    for eps in (1e-4, 1e-5, 1e-6, 1e-7):
        m = CpppmsModel(params.replace(slack_eps=eps))
        S = arr(m.cable_lengths(q)).ravel()
        theta = (S - np.array([3e-3, -2e-3, 1e-3, -1e-5, 2e-5])) / params.R_p
        err = np.max(np.abs(arr(m.tensions_smooth(q, dq, theta)) - arr(m.tensions(q, dq, theta))))
        errors.append(err)
    assert all(b < a for a, b in zip(errors, errors[1:]))
    assert errors[-1] < 1e-3 * errors[0]


def test_smoothed_muscle_switch_tends_to_exact(params):
    """Across dV/dS = 0 (h1 = sqrt(-b/3a)) the smoothed muscle force tends to the exact one.
    The switch lies outside the valid range, so the raw Functions are used."""
    h_switch = np.sqrt(-params.b / (3 * params.a))
    hs = h_switch + np.array([-2e-3, -1e-4, 0.0, 1e-4, 2e-3])
    errors = []
    for eps in (1e-5, 1e-6, 1e-7, 1e-8):
        m = CpppmsModel(params.replace(muscle_eps=eps))
        exact, smooth = ca.Function(m.muscle_force), ca.Function(m.muscle_force_smooth)
        err = max(
            abs(float(smooth([0, 0, 0, h], 4e5)) - float(exact([0, 0, 0, h], 4e5))) for h in hs
        )
        errors.append(err)
    exact = ca.Function(CpppmsModel(params).muscle_force)
    assert float(exact([0, 0, 0, h_switch - 1e-3], 4e5)) == 0.0  # a muscle cannot push
    assert all(b < a for a, b in zip(errors, errors[1:]))
    assert errors[-1] < 1e-2 * errors[0]


def test_muscle_pulls_and_support_law(model, params):
    q = model.home
    h1 = q[3]
    dVdS = 3 * params.a * h1**2 + params.b
    for P in (1e5, 3e5, 5e5):
        F = float(model.muscle_force(q, P))
        assert F == pytest.approx(-dVdS * (P - params.P0))
        assert F >= 0.0
        assert float(model.support_force(q, P)) == pytest.approx(params.k_s * (params.h10 - h1) - F)
    # raising the pressure pulls the head down
    assert float(model.support_force(q, 4e5)) < float(model.support_force(q, 2e5))


def test_valve_choked_known_answer(model, params):
    """Choked fill from the supply:
    K = A_e P_s / sqrt(R T) sqrt(lam (2/(lam+1))^((lam+1)/(lam-1)))."""
    lam = params.lam
    psi = np.sqrt(lam * (2 / (lam + 1)) ** ((lam + 1) / (lam - 1)))
    assert psi == pytest.approx(0.6847, abs=1e-4)
    K = params.A_e * params.P_s / np.sqrt(params.Rg * params.Tg) * psi
    assert float(model.valve_mass_flow(1.5e5, params.U_max)) == pytest.approx(K, rel=1e-12)
    assert float(model.valve_mass_flow(1.5e5, params.U_max / 2)) == pytest.approx(K / 2, rel=1e-12)
    # saturation at U_max
    assert float(model.valve_mass_flow(1.5e5, 3 * params.U_max)) == pytest.approx(K, rel=1e-12)


def test_valve_flow_continuous_at_critical_ratio(model, params):
    lam = params.lam
    r_c = (2 / (lam + 1)) ** (lam / (lam - 1))
    assert r_c == pytest.approx(0.528, abs=1e-3)
    for fn in (model.valve_mass_flow, model.valve_mass_flow_smooth):
        P = r_c * params.P_s  # filling: r = P / P_s
        lo = float(fn(P * (1 - 1e-10), params.U_max))
        hi = float(fn(P * (1 + 1e-10), params.U_max))
        assert hi == pytest.approx(lo, rel=1e-8)
        Pe = params.P0 / r_c  # exhausting: r = P0 / P
        lo = float(fn(Pe * (1 - 1e-10), -params.U_max))
        hi = float(fn(Pe * (1 + 1e-10), -params.U_max))
        assert hi == pytest.approx(lo, rel=1e-8)
        assert lo < 0.0  # exhausting empties the muscle


def test_valve_zero_flow_at_equal_pressures(model, params):
    for fn in (model.valve_mass_flow, model.valve_mass_flow_smooth):
        assert float(fn(params.P_s, params.U_max)) == 0.0
        assert float(fn(params.P0, -params.U_max)) == 0.0
        assert float(fn(3e5, 0.0)) == 0.0
    # beyond the supply pressure the open fill valve vents back (no NaN)
    assert float(model.valve_mass_flow(params.P_s * 1.1, params.U_max)) < 0.0


def test_smoothed_valve_tends_to_exact(params):
    P = np.array([1.2e5, 3e5, 5.5e5, 5.99e5])
    errors = []
    for eps in (1e-2, 1e-3, 1e-4, 1e-5):
        m = CpppmsModel(params.replace(flow_eps=eps))
        errors.append(
            max(
                abs(float(m.valve_mass_flow_smooth(p_, 7.0)) - float(m.valve_mass_flow(p_, 7.0)))
                for p_ in P
            )
        )
    assert all(b < a for a, b in zip(errors, errors[1:]))


def test_pressure_rate_closed_valve_is_adiabatic(model, params, rng):
    """U = 0: P V^lam stays constant (eq. 20-23)."""
    q = np.array([0.1, 0.0, 0.2, 0.38])
    dq = np.array([0.0, 0.0, 0.0, 0.05])
    P = 2.7e5
    dP = float(model.pressure_rate(q, dq, P, 0.0))
    h = 1e-7
    V = lambda h1: params.a * h1**3 + params.b * h1  # noqa: E731
    # d/dt ln(P V^lam) = dP/P + lam dV/V = 0
    dV = (V(q[3] + h * dq[3]) - V(q[3] - h * dq[3])) / (2 * h)
    assert dP / P + params.lam * dV / V(q[3]) == pytest.approx(0.0, abs=1e-8)
    # filling at rest raises the pressure: dP = lam R T mdot / V
    mdot = float(model.valve_mass_flow(P, 5.0))
    dP_fill = float(model.pressure_rate(q, np.zeros(4), P, 5.0))
    assert dP_fill == pytest.approx(params.lam * params.Rg * params.Tg * mdot / V(q[3]))


def test_ode_smooth_close_to_ode_when_taut(model, rng):
    q = np.array([0.05, -0.1, 0.2, 0.41])
    S = arr(model.cable_lengths(q)).ravel()
    theta = (S - 4e-3) / model.params.R_p
    x = np.concatenate([q, [0.1, 0.0, -0.2, 0.01], [2.5e5]])
    u = np.concatenate([theta, [3.0]])
    dx, dxs = arr(model.ode(x, u)).ravel(), arr(model.ode_smooth(x, u)).ravel()
    np.testing.assert_allclose(dxs, dx, rtol=2e-3, atol=1e-6)


def test_ode_disturbed_is_a_generalised_force_a_pressure_rate_and_a_stiffness(model, rng):
    """d_q adds M^-1 d_q to the accelerations; d_P adds to the pressure rate alone;
    kappa acts as the generalised force of kappa T (the cables' tensions times
    1 + kappa); nothing else moves."""
    q = np.array([0.05, -0.1, 0.2, 0.41])
    x = np.concatenate([q, [0.1, 0.0, -0.2, 0.01], [2.5e5]])
    u = np.concatenate([arr(model.cable_lengths(q)).ravel() / model.params.R_p - 0.01, [3.0]])
    base = arr(model.ode_smooth(x, u)).ravel()
    np.testing.assert_array_equal(arr(model.ode_disturbed(x, u, np.zeros(6))).ravel(), base)
    d = rng.normal(size=4) * [2.0, 2.0, 2.0, 50.0]
    M = arr(model.mass_matrix(q))
    H = arr(model.structure_matrix(q))
    dx = arr(model.ode_disturbed(x, u, np.r_[d, 0.0, 0.0])).ravel() - base
    np.testing.assert_allclose(dx[4:8], np.linalg.solve(M, d), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.r_[dx[:4], dx[8]], 0.0, atol=1e-9)
    dP = arr(model.ode_disturbed(x, u, np.r_[0, 0, 0, 0, 1234.5, 0])).ravel() - base
    np.testing.assert_allclose(dP, np.r_[np.zeros(8), 1234.5], atol=1e-9)
    kappa = 0.07
    T = arr(model.tensions_smooth(q, x[4:8], u[:5])).ravel()
    via_kappa = arr(model.ode_disturbed(x, u, np.r_[0, 0, 0, 0, 0, kappa])).ravel()
    via_force = arr(model.ode_disturbed(x, u, np.r_[H[:, :5] @ (kappa * T), 0, 0])).ravel()
    np.testing.assert_allclose(via_kappa, via_force, rtol=1e-10, atol=1e-9)


def test_functions_are_casadi_functions(model):
    names = [
        "cable_lengths",
        "cable_directions",
        "jacobian_t",
        "jacobian_r",
        "mass_matrix",
        "bias",
        "structure_matrix",
        "tensions",
        "tensions_smooth",
        "support_force",
        "pressure_rate",
        "ode",
        "ode_smooth",
        "ode_disturbed",
    ]
    for n in names:
        f = getattr(model, n)
        assert isinstance(f, ca.Function)
        assert f.name() == n
    assert model.structure_matrix.size_out(0) == (4, 6)
    assert model.cable_directions.size_out(0) == (3, 5)
    assert model.ode.size_in(0) == (9, 1) and model.ode.size_in(1) == (6, 1)
    # batch evaluation through map
    qs = np.tile(model.home.reshape(4, 1), (1, 3))
    assert model.cable_lengths.map(3)(qs).shape == (5, 3)
    # symbolic calls pass through
    qsym = ca.SX.sym("q", 4)
    assert isinstance(model.cable_lengths(qsym), ca.SX)


# --------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "q, match",
    [
        ([0, 0, 0, 0.55], r"h1 = 0\.55 m is outside the muscle's valid range \(0\.2887, 0\.5000\)"),
        ([0, 0, 0, 0.25], r"h1 = 0\.25 m is outside"),
        ([0, np.nan, 0, 0.4], r"q\[1\] = nan is not finite"),
        ([0, 1.6, 0, 0.4], r"beta = 1\.6 rad is outside the valid range"),
        ([0, 0, 0.4], r"q must have shape \(4,\)"),
    ],
)
def test_bad_pose_raises(model, q, match):
    with pytest.raises(ModelInputError, match=match):
        model.structure_matrix(q)
    with pytest.raises(ValueError):
        model.cable_lengths(q)


def test_bad_inputs_raise(model):
    q = model.home
    with pytest.raises(ValueError, match=r"P = -5 Pa is outside the valid absolute pressure range"):
        model.support_force(q, -5.0)
    with pytest.raises(ValueError, match=r"theta must have shape \(5,\)"):
        model.tensions(q, np.zeros(4), np.zeros(4))
    with pytest.raises(ValueError, match=r"dq\[2\] = inf is not finite"):
        model.bias(q, [0, 0, np.inf, 0])
    with pytest.raises(ValueError, match=r"x\[8\] \(P\)"):
        model.ode(np.concatenate([q, np.zeros(4), [0.0]]), np.zeros(6))
    with pytest.raises(ValueError, match=r"unknown input\(s\) \['z'\]"):
        model.cable_lengths(z=q)
    with pytest.raises(ValueError, match=r"takes 2 inputs"):
        model.bias(q)
    with pytest.raises(TypeError):
        CpppmsModel({"E": 1})


def test_never_nan_in_valid_range(model, rng):
    """Across the valid range and pressures, the exact plant ODE stays finite."""
    for q in random_poses(rng, 30, h1=(0.29, 0.499)):
        x = np.concatenate([q, rng.normal(size=4) * 0.3, [rng.uniform(0.9e5, 6.5e5)]])
        S = arr(model.cable_lengths(q)).ravel()
        u = np.concatenate([(S + rng.normal(size=5) * 3e-3) / 0.02, [rng.uniform(-15, 15)]])
        assert np.all(np.isfinite(arr(model.ode(x, u))))
        assert np.all(np.isfinite(arr(model.ode_smooth(x, u))))
