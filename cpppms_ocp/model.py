"""Symbolic CasADi model of the CPPPMS (docs/spec.md sections 1-3).

Everything is built once, in SX, when :class:`CpppmsModel` is constructed. Each
model quantity is a :class:`ModelFunction`: a genuine ``casadi.Function`` (it can
be evaluated, differentiated, mapped and code-generated) whose numeric calls are
validated first, so bad input raises a :class:`~cpppms_ocp.errors.ModelInputError`
naming the quantity and its valid range instead of returning NaN. Symbolic calls
(SX/MX arguments) pass through unchecked.

Conventions: ``q = [alpha, beta, gamma, h1]`` (rad, rad, rad, m), state
``x = [q, dq, P]`` (P absolute pressure, Pa), input ``u = [theta_1..5, U_p]``
(pulley angles in rad, valve voltage in V), actuator forces
``f = [T_1..T_5, f_p]`` (N).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from types import SimpleNamespace

import casadi as ca
import numpy as np

from .errors import ModelInputError
from .options import checked_keywords
from .params import Params
from .results import Layout

__all__ = [
    "DISTURBANCE",
    "RATE_LIMIT",
    "CpppmsModel",
    "ModelFunction",
    "cable_geometry",
    "rotation_zyx",
    "check_time",
]

#: the disturbance ``d`` of :meth:`CpppmsModel.ode_disturbed` (what an estimator
#: gives an offset-free controller): generalised-force offsets ``d`` on each DOF
#: (N m, N m, N m, N), a pressure-rate offset ``d_P`` (Pa/s) and the cables' relative
#: stiffness error ``kappa`` (the tensions are ``(1 + kappa) T``)
DISTURBANCE = Layout([("d", 4), ("d_P", 1), ("kappa", 1)])

# ----------------------------------------------------------------------------
# numeric input validation
# ----------------------------------------------------------------------------
_SYMBOLIC = (ca.SX, ca.MX)


def _as_columns(name: str, value, n: int) -> np.ndarray:
    """Numeric value as an (n, k) array, or raise naming the quantity."""
    if isinstance(value, ca.DM):
        arr = np.array(value.full(), dtype=float)
    else:
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ModelInputError(f"{name} must be numeric, got {value!r}") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2 or arr.shape[0] != n:
        raise ModelInputError(
            f"{name} must have shape ({n},) or ({n}, k), got shape {np.shape(value)}"
        )
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ModelInputError(f"{name}[{bad[0]}] = {arr[tuple(bad)]} is not finite")
    return arr


#: the largest rate of a state the model takes (rad/s for the angles, m/s for h1):
#: the simulator stops a run beyond it (a physical platform does not get near it)
RATE_LIMIT = 100.0


def check_time(t, name: str = "t") -> float:
    """A time as a float, or a :class:`ModelInputError` naming it when it is not a
    finite real number (s).

    Parameters
    ----------
    t : float
        The time (s).
    name : str
        Its name in the message.

    Returns
    -------
    float
    """
    if isinstance(t, (float, int)) and not isinstance(t, bool) and math.isfinite(t):
        return float(t)
    if isinstance(t, (str, bytes, np.str_, np.bytes_)):  # float("0") parses: not a time
        raise ModelInputError(f"{name} = {t!r} must be a time (s), a finite real number")
    try:
        value = float(t)
    except (TypeError, ValueError):
        raise ModelInputError(f"{name} = {t!r} must be a time (s), a finite real number") from None
    if isinstance(t, bool) or not math.isfinite(value) or np.iscomplexobj(t):
        raise ModelInputError(f"{name} = {t!r} s must be a finite real number")
    return value


class _Checks:
    """Validators for the named inputs of the model functions."""

    def __init__(self, params: Params):
        self.h1_lo, self.h1_hi = params.h1_range
        self.p = params
        #: the pressure range a state may have: positive, at most twice the supply
        self.P_hi = 2.0 * params.P_s

    def q(self, name: str, value) -> None:
        arr = _as_columns(name, value, 4)
        for i, label in ((0, "alpha"), (2, "gamma")):
            out = np.abs(arr[i]) > math.pi
            if np.any(out):
                raise ModelInputError(
                    f"{name}[{i}] = {label} = {arr[i][np.argmax(out)]:.6g} rad is outside the "
                    f"valid range [-pi, pi] rad"
                )
        beta = arr[1]
        if np.any(np.abs(beta) >= 0.5 * math.pi - 1e-9):
            raise ModelInputError(
                f"{name}[1] = beta = {beta[np.argmax(np.abs(beta))]:.6g} rad is outside the "
                f"valid range (-pi/2, pi/2) rad (ZYX angles are singular at |beta| = pi/2)"
            )
        h1 = arr[3]
        bad = (h1 <= self.h1_lo) | (h1 >= self.h1_hi)
        if np.any(bad):
            v = h1[np.argmax(bad)]
            raise ModelInputError(
                f"{name}[3] = h1 = {v:.6g} m is outside the muscle's valid range "
                f"({self.h1_lo:.4f}, {self.h1_hi:.4f}) m (V > 0 and dV/dS < 0, eq. 15-16)"
            )

    def dq(self, name: str, value) -> None:
        arr = _as_columns(name, value, 4)
        out = np.abs(arr) > RATE_LIMIT
        if np.any(out):
            i = np.argwhere(out)[0]
            raise ModelInputError(
                f"{name}[{i[0]}] = {arr[tuple(i)]:.6g} (rad/s or m/s) is outside the valid "
                f"range [-{RATE_LIMIT:g}, {RATE_LIMIT:g}]"
            )

    def pressure(self, name: str, value) -> None:
        arr = _as_columns(name, value, 1)
        bad = (arr <= 0.0) | (arr > self.P_hi)
        if np.any(bad):
            raise ModelInputError(
                f"{name} = {arr[bad][0]:.6g} Pa is outside the valid absolute pressure range "
                f"(0, {self.P_hi:g}] Pa (twice the supply)"
            )

    def x(self, name: str, value) -> None:
        arr = _as_columns(name, value, 9)
        self.q(f"{name}[0:4] (q)", arr[:4])
        self.dq(f"{name}[4:8] (dq)", arr[4:8])
        self.pressure(f"{name}[8] (P)", arr[8:9])

    @staticmethod
    def vector(n: int) -> Callable[[str, object], None]:
        def check(name: str, value) -> None:
            _as_columns(name, value, n)

        return check


class ModelFunction(ca.Function):
    """A ``casadi.Function`` whose numeric calls are validated.

    Parameters
    ----------
    function : casadi.Function
        The function to wrap (shared, not copied).
    checks : sequence of callables
        One validator ``check(name, value)`` per input, raising
        :class:`ModelInputError`.
    """

    def __init__(self, function: ca.Function, checks: Sequence[Callable[[str, object], None]]):
        super().__init__(function)
        if len(checks) != function.n_in():
            raise ValueError("one check per input is required")
        self._checks = tuple(checks)
        self._names = tuple(function.name_in())

    def _validate(self, args, kwargs) -> None:
        if args:
            if not any(isinstance(a, _SYMBOLIC) for a in args):
                if len(args) != len(self._checks):
                    raise ModelInputError(
                        f"{self.name()} takes {len(self._checks)} inputs "
                        f"({', '.join(self._names)}), got {len(args)}"
                    )
                for check, name, value in zip(self._checks, self._names, args):
                    check(f"{self.name()}: {name}", value)
        elif kwargs and not any(isinstance(a, _SYMBOLIC) for a in kwargs.values()):
            unknown = sorted(set(kwargs) - set(self._names))
            if unknown:
                raise ModelInputError(
                    f"{self.name()}: unknown input(s) {unknown}; inputs are {list(self._names)}"
                )
            for check, name in zip(self._checks, self._names):
                if name in kwargs:
                    check(f"{self.name()}: {name}", kwargs[name])

    def __call__(self, *args, **kwargs):
        self._validate(args, kwargs)
        return super().__call__(*args, **kwargs)

    def call(self, *args, **kwargs):
        """``casadi.Function.call`` with the same validation of numeric inputs
        (a list or a dict of them) as a direct call."""
        if args and isinstance(args[0], dict):
            self._validate((), args[0])
        elif args and isinstance(args[0], (list, tuple)):
            self._validate(tuple(args[0]), {})
        return super().call(*args, **kwargs)


# ----------------------------------------------------------------------------
# symbolic helpers
# ----------------------------------------------------------------------------
def rotation_zyx(alpha, beta, gamma):
    """Rotation matrix ``R = Rz(alpha) Ry(beta) Rx(gamma)`` of K_C in K_O (eq. 5).

    Parameters
    ----------
    alpha, beta, gamma : SX/MX/float
        Yaw, pitch and roll (rad).

    Returns
    -------
    SX/MX (3, 3)
    """
    ca_, sa = ca.cos(alpha), ca.sin(alpha)
    cb, sb = ca.cos(beta), ca.sin(beta)
    cg, sg = ca.cos(gamma), ca.sin(gamma)
    Rz = ca.vertcat(ca.horzcat(ca_, -sa, 0), ca.horzcat(sa, ca_, 0), ca.horzcat(0, 0, 1))
    Ry = ca.vertcat(ca.horzcat(cb, 0, sb), ca.horzcat(0, 1, 0), ca.horzcat(-sb, 0, cb))
    Rx = ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, cg, -sg), ca.horzcat(0, sg, cg))
    return Rz @ Ry @ Rx


def cable_geometry(q, params: Params, psi=None) -> dict:
    """Symbolic cable geometry at pose ``q`` (eq. 1-7).

    Parameters
    ----------
    q : SX/MX (4,)
    params : Params
        Radii and exit angles.
    psi : sequence of 5 (SX/MX or float), optional
        Attachment angles on the Up-platform (rad); default ``params.psi``. The design
        sweeps pass symbols here.

    Returns
    -------
    dict with ``R`` (3x3), ``r_OC`` (3), ``r_CB`` (3x5, in K_O), ``r_OB`` (3x5),
    ``r_AB`` (3x5), ``S`` (5), ``s`` (3x5 unit vectors from A_i to B_i).
    """
    p = params
    psi = p.psi if psi is None else psi
    R = rotation_zyx(q[0], q[1], q[2])
    r_OC = ca.vertcat(0, 0, q[3])
    A = np.array([[p.Ra * math.cos(f), p.Ra * math.sin(f), 0.0] for f in p.phi]).T
    B = ca.horzcat(*[ca.vertcat(p.Rb * ca.cos(f), p.Rb * ca.sin(f), 0) for f in psi])
    r_CB = R @ B
    r_OB = ca.repmat(r_OC, 1, 5) + r_CB
    r_AB = r_OB - A
    S = ca.sqrt(ca.sum1(r_AB * r_AB)).T
    s = r_AB / ca.repmat(S.T, 3, 1)
    return {"R": R, "r_OC": r_OC, "r_CB": r_CB, "r_OB": r_OB, "r_AB": r_AB, "S": S, "s": s}


def smooth_pos(x, eps):
    """Smoothed ``max(x, 0)``: ``(x + sqrt(x^2 + eps^2)) / 2``; exact as eps -> 0."""
    return 0.5 * (x + ca.sqrt(x * x + eps * eps))


def smooth_step(x, eps):
    """Smoothed indicator ``[x > 0]``: the derivative of :func:`smooth_pos`."""
    return 0.5 * (1.0 + x / ca.sqrt(x * x + eps * eps))


class CpppmsModel:
    """Symbolic model of the CPPPMS, built once from :class:`Params`.

    Every attribute listed below is a :class:`ModelFunction` (a ``casadi.Function``)
    with named inputs and outputs.

    Kinematics (eq. 1-7, 32-36, Appendix A):
        ``rotation(q) -> R``, ``end_effector(q) -> r_OE``,
        ``cable_lengths(q) -> S`` (5x1), ``cable_directions(q) -> s`` (3x5),
        ``cable_jacobian(q) -> J_S = dS/dq`` (5x4),
        ``cable_length_rates(q, dq) -> dS``,
        ``jacobian_t(q) -> J_t`` (3x4), ``jacobian_r(q) -> J_r`` (3x4).
    Rigid-body dynamics (docs/spec.md section 2):
        ``mass_matrix(q) -> M``, ``bias(q, dq) -> c + g``, ``gravity(q) -> g``,
        ``structure_matrix(q) -> H`` (4x6), ``kinetic_energy(q, dq)``,
        ``potential_energy(q)``, ``forward_dynamics(q, dq, tau) -> ddq``,
        ``inverse_dynamics(q, dq, ddq) -> tau``.
    Actuators (eq. 12-31):
        ``tensions(q, dq, theta)`` (exact slack), ``tensions_smooth(q, dq, theta)``,
        ``tensions_taut(q, dq, theta)`` (the elastic law without the slack clamp),
        ``winch_angles(q, dq, T) -> theta`` (inverse cable law),
        ``muscle_force(q, P)``, ``support_force(q, P)``, ``support_pressure(q, f_p)``,
        ``valve_mass_flow(P, U)``, ``pressure_rate(q, dq, P, U)`` and ``*_smooth``
        variants of the last four.
    Plant:
        ``ode(x, u) -> dx`` and ``ode_smooth(x, u) -> dx`` with x (9), u (6);
        ``ode_disturbed(x, u, d) -> dx``: the smoothed ODE with the disturbances
        ``d`` (6, :data:`DISTURBANCE`) of the offset-free controllers and the
        estimators, ``M ddq = H [(1 + kappa) T; F_m] - bias + d_q``,
        ``dP/dt = pressure_rate + d_P`` with ``d = [d_q (N m, N m, N m, N), d_P
        (Pa/s), kappa]``.

    Parameters
    ----------
    params : Params, optional
        Model parameters; the defaults of docs/spec.md section 4 if omitted.
    """

    n_q = 4
    n_x = 9
    n_u = 6
    n_cables = 5
    actuator_names = ("cable 1", "cable 2", "cable 3", "cable 4", "cable 5", "support")
    coordinate_names = ("alpha", "beta", "gamma", "h1")
    coordinate_units = ("rad", "rad", "rad", "m")
    # units of the generalized forces (rows of H f)
    wrench_names = ("yaw", "pitch", "roll", "support axis")
    wrench_units = ("N m", "N m", "N m", "N")

    @checked_keywords
    def __init__(self, params: Params | None = None):
        if params is None:
            params = Params()
        if not isinstance(params, Params):
            raise TypeError(f"params must be a cpppms_ocp.Params, got {type(params).__name__}")
        self.params = params
        self._check = _Checks(params)
        self._build()

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        """Build every expression once (SX), in stages, then wrap them as Functions."""
        SX = ca.SX
        v = SimpleNamespace(
            q=SX.sym("q", 4),
            dq=SX.sym("dq", 4),
            ddq=SX.sym("ddq", 4),
            tau=SX.sym("tau", 4),
            theta=SX.sym("theta", 5),
            T_in=SX.sym("T", 5),
            P=SX.sym("P"),
            U=SX.sym("U"),
            f_p_in=SX.sym("f_p"),
            x=SX.sym("x", 9),
            u=SX.sym("u", 6),
            d=SX.sym("d", DISTURBANCE.size),
        )
        self._kinematics(v)
        self._rigid_body(v)
        self._cables(v)
        self._support(v)
        self._valve(v)
        self._plant_ode(v)
        self._stiffness(v)
        self._wrap_geometry(v)
        self._wrap_dynamics(v)
        self._wrap_actuators(v)

    def _kinematics(self, v) -> None:
        """Eq. 1-7, 32-36: R, attachment points, cable lengths, Jacobians."""
        p, q = self.params, v.q
        geo = cable_geometry(q, p)
        v.R, v.r_OC, v.r_OB, v.S, v.s = geo["R"], geo["r_OC"], geo["r_OB"], geo["S"], geo["s"]
        v.r_OE = v.r_OC + v.R @ ca.vertcat(0.0, 0.0, p.h2)
        v.J_t = ca.jacobian(v.r_OE, q)
        # angular velocity: skew(omega) = dR/dt R^T  ->  column k = vee(dR/dq_k R^T)
        cols = []
        for k in range(4):
            Wk = ca.reshape(ca.jacobian(ca.vec(v.R), q[k]), 3, 3) @ v.R.T
            cols.append(ca.vertcat(Wk[2, 1], Wk[0, 2], Wk[1, 0]))
        v.J_r = ca.horzcat(*cols)
        v.J_S = ca.jacobian(v.S, q)
        v.dS = v.J_S @ v.dq

    def _rigid_body(self, v) -> None:
        """Spec section 2 (docs/spec.md), Lagrange: M, c + g, H by virtual work."""
        p, q, dq, R = self.params, v.q, v.dq, v.R
        I_E = ca.diag(ca.vertcat(*p.inertia))
        I_world = R @ I_E @ R.T
        M = p.m_u * v.J_t.T @ v.J_t + v.J_r.T @ I_world @ v.J_r
        v.M = 0.5 * (M + M.T)
        v_E = v.J_t @ dq
        omega = v.J_r @ dq
        v.T_kin = 0.5 * p.m_u * ca.dot(v_E, v_E) + 0.5 * ca.dot(omega, I_world @ omega)
        v.V_pot = p.m_u * p.g0 * v.r_OE[2]
        # Lagrange: c = d/dt(M) dq - dT/dq, the time derivative as a directional one
        c = ca.jtimes(v.M @ dq, q, dq) - ca.gradient(v.T_kin, q)
        v.g = ca.gradient(v.V_pot, q)
        v.bias = c + v.g
        # generalized forces by virtual work: cable i pulls B_i toward A_i
        H_cols = []
        for i in range(5):
            J_Bi = ca.jacobian(v.r_OB[:, i], q)
            H_cols.append(-J_Bi.T @ v.s[:, i])
        J_C = ca.jacobian(v.r_OC, q)
        H_cols.append(J_C.T @ ca.DM([0.0, 0.0, 1.0]))
        v.H = ca.horzcat(*H_cols)

    def _cables(self, v) -> None:
        """Eq. 27-31; see Params.cable_law for the two sign conventions."""
        p, S, dS, theta, T_in = self.params, v.S, v.dS, v.theta, v.T_in
        EA = p.E * p.A_a
        k_a = EA / S
        if p.cable_law == "physical":
            # R_p theta is the free length; the cable stretches as S grows
            delta = S - p.R_p * theta
            v.T_exact = (delta > 0) * ca.fmax(k_a * delta + p.mu * dS, 0)
            T_raw_s = k_a * smooth_pos(delta, p.slack_eps) + p.mu * dS * smooth_step(
                delta, p.slack_eps
            )
            # a cable cannot push, even while its damper shortens: smooth clamp at 0
            v.T_smooth = smooth_pos(T_raw_s, k_a * p.slack_eps)
            v.T_taut = k_a * delta + p.mu * dS
            v.theta_inv = (S - (T_in - p.mu * dS) / k_a) / p.R_p
            v.theta_rate = (1 - (T_in - p.mu * dS) / EA) * dS / p.R_p
        else:  # "paper": eq. 27-31 as printed (docs/spec.md section 3)
            delta = p.R_p * theta - S
            v.T_exact = k_a * ca.fmax(delta, 0) - p.mu * dS * (delta > 0)
            v.T_smooth = k_a * smooth_pos(delta, p.slack_eps) - p.mu * dS * smooth_step(
                delta, p.slack_eps
            )
            v.T_taut = k_a * delta - p.mu * dS
            v.theta_inv = (S + (T_in + p.mu * dS) / k_a) / p.R_p
            v.theta_rate = (1 + (T_in + p.mu * dS) / EA) * dS / p.R_p

    def _support(self, v) -> None:
        """Eq. 12-26: Chou-Hannaford muscle, spring, the support force and its inverse."""
        p, h1, P = self.params, v.q[3], v.P
        v.dVdS = 3 * p.a * h1**2 + p.b
        v.V = p.a * h1**3 + p.b * h1
        v.F_m = ca.fmax(-v.dVdS, 0) * (P - p.P0)
        v.F_m_s = smooth_pos(-v.dVdS, p.muscle_eps) * (P - p.P0)
        v.spring = p.k_s * (p.h10 - h1)
        v.f_p = v.spring - v.F_m
        v.f_p_s = v.spring - v.F_m_s
        # inverse of the support law (valid range: dV/dS < 0)
        v.P_of_fp = p.P0 + (v.f_p_in - v.spring) / v.dVdS

    def _valve(self, v) -> None:
        """Eq. 20-25: an orifice between two absolute pressures, the pressure rate."""
        p, P = self.params, v.P
        lam = p.lam
        r_c = (2.0 / (lam + 1.0)) ** (lam / (lam - 1.0))
        psi_choked = lam * (2.0 / (lam + 1.0)) ** ((lam + 1.0) / (lam - 1.0))
        gas = 1.0 / math.sqrt(p.Rg * p.Tg)

        def orifice(Pa, Pb, smooth):
            """Mass flow (kg/s) from a to b through the fully open valve."""
            P_up = ca.fmax(Pa, Pb)
            P_dn = ca.fmin(Pa, Pb)
            r = P_dn / P_up
            z_sub = 2 * lam / (lam - 1) * (r ** (2 / lam) - r ** ((lam + 1) / lam))
            z = ca.if_else(r < r_c, psi_choked, ca.fmax(z_sub, 0))
            if smooth:
                e = p.flow_eps * math.sqrt(psi_choked)
                root = ca.sqrt(z + e * e) - e
                # the sign blends continuously: the flow vanishes at Pa = Pb
                return ca.sign(Pa - Pb) * p.A_e * P_up * gas * root
            return ca.sign(Pa - Pb) * p.A_e * P_up * gas * ca.sqrt(z)

        U_sat = ca.fmin(ca.fmax(v.U, -p.U_max), p.U_max)

        def mass_flow(smooth):
            fill = orifice(p.P_s, P, smooth)
            exhaust = orifice(P, p.P0, smooth)
            return U_sat / p.U_max * ca.if_else(U_sat >= 0, fill, exhaust)

        v.mdot = mass_flow(False)
        v.mdot_s = mass_flow(True)
        dh1 = v.dq[3]

        def p_rate(mdot_):
            return lam * p.Rg * p.Tg / v.V * mdot_ - lam * P * v.dVdS * dh1 / v.V

        v.dP = p_rate(v.mdot)
        v.dP_s = p_rate(v.mdot_s)

    def _plant_ode(self, v) -> None:
        """The plant ODE ``dx = f(x, u)``, exact and smoothed, in ``x = [q, dq, P]``,
        ``u = [theta, U]``."""

        D = DISTURBANCE

        def ode_expr(T_expr, fp_expr, dP_expr, d=None):
            if d is not None:
                T_expr = (1 + d[D.kappa]) * T_expr
            tau = v.H @ ca.vertcat(T_expr, fp_expr) - v.bias
            acc = ca.solve(v.M, tau if d is None else tau + d[D.d])
            rhs = ca.vertcat(v.dq, acc, dP_expr if d is None else dP_expr + d[D.d_P])
            args = ca.vertcat(v.q, v.dq, v.P, v.theta, v.U)
            return ca.substitute(rhs, args, ca.vertcat(v.x, v.u))

        v.dx = ode_expr(v.T_exact, v.f_p, v.dP)
        v.dx_s = ode_expr(v.T_smooth, v.f_p_s, v.dP_s)
        # with the disturbances of an offset-free controller and of the estimators
        # (mpc.estimation, DISTURBANCE): generalised-force offsets, a pressure-rate
        # offset and the cables' relative stiffness error
        v.dx_d = ode_expr(v.T_smooth, v.f_p_s, v.dP_s, v.d)

    def _stiffness(self, v) -> None:
        """The static stiffness in the generalized coordinates, every term.

        At rest (dq = 0) with the pulleys and the pressure held, the restoring
        generalized force is ``r(q) = H(q) f(q) - g(q)``; ``K = -dr/dq``:

        - cables, elastic: ``J_S^T diag(dT_i/dS_i) J_S`` (eq. 8-10; dT/dS = k_a - T/S
          for the physical law, -(k_a + T/S) for the paper's),
        - cables, geometric: ``sum_i T_i d^2 S_i / dq^2`` (tension-dependent),
        - support: the spring ``k_s`` and the muscle's ``dF_m/dh1 = -6 a h1 (P - P0)``
          (pressure-dependent) on the h1 axis,
        - gravity: ``d^2 V/dq^2``.

        Each part is affine in the tensions and the pressure.
        """
        p, q, T = self.params, v.q, v.T_in
        k_a = p.E * p.A_a / v.S
        dT_dS = k_a - T / v.S if p.cable_law == "physical" else -(k_a + T / v.S)
        v.K_elastic = v.J_S.T @ ca.diag(dT_dS) @ v.J_S
        v.K_geometric = sum(T[i] * ca.hessian(v.S[i], q)[0] for i in range(5))
        e4 = ca.DM([[0.0], [0.0], [0.0], [1.0]])
        v.K_spring = p.k_s * (e4 @ e4.T)
        dFm_dh1 = ca.jacobian(v.F_m, q)[3]
        v.K_muscle = dFm_dh1 * (e4 @ e4.T)
        v.K_gravity = ca.hessian(v.V_pot, q)[0]

    def _fn(self, name, ins, outs, names_in, names_out, checks) -> ModelFunction:
        return ModelFunction(ca.Function(name, ins, outs, names_in, names_out), checks)

    def _wrap_geometry(self, v) -> None:
        fn, vq, vdq = self._fn, self._check.q, self._check.vector(4)
        q, dq = v.q, v.dq
        self.rotation = fn("rotation", [q], [v.R], ["q"], ["R"], [vq])
        self.end_effector = fn("end_effector", [q], [v.r_OE], ["q"], ["r_OE"], [vq])
        self.cable_attachments = fn("cable_attachments", [q], [v.r_OB], ["q"], ["r_OB"], [vq])
        self.cable_lengths = fn("cable_lengths", [q], [v.S], ["q"], ["S"], [vq])
        self.cable_directions = fn("cable_directions", [q], [v.s], ["q"], ["s"], [vq])
        self.cable_jacobian = fn("cable_jacobian", [q], [v.J_S], ["q"], ["J_S"], [vq])
        self.cable_length_rates = fn(
            "cable_length_rates", [q, dq], [v.dS], ["q", "dq"], ["dS"], [vq, vdq]
        )
        self.jacobian_t = fn("jacobian_t", [q], [v.J_t], ["q"], ["J_t"], [vq])
        self.jacobian_r = fn("jacobian_r", [q], [v.J_r], ["q"], ["J_r"], [vq])

    def _wrap_dynamics(self, v) -> None:
        fn, chk = self._fn, self._check
        vq, vdq = chk.q, chk.vector(4)
        q, dq, M, bias = v.q, v.dq, v.M, v.bias
        self.mass_matrix = fn("mass_matrix", [q], [M], ["q"], ["M"], [vq])
        self.bias = fn("bias", [q, dq], [bias], ["q", "dq"], ["bias"], [vq, vdq])
        self.gravity = fn("gravity", [q], [v.g], ["q"], ["g"], [vq])
        self.structure_matrix = fn("structure_matrix", [q], [v.H], ["q"], ["H"], [vq])
        self.kinetic_energy = fn(
            "kinetic_energy", [q, dq], [v.T_kin], ["q", "dq"], ["E_kin"], [vq, vdq]
        )
        self.potential_energy = fn("potential_energy", [q], [v.V_pot], ["q"], ["E_pot"], [vq])
        self.forward_dynamics = fn(
            "forward_dynamics",
            [q, dq, v.tau],
            [ca.solve(M, v.tau - bias)],
            ["q", "dq", "tau"],
            ["ddq"],
            [vq, vdq, chk.vector(4)],
        )
        self.inverse_dynamics = fn(
            "inverse_dynamics",
            [q, dq, v.ddq],
            [M @ v.ddq + bias],
            ["q", "dq", "ddq"],
            ["tau"],
            [vq, vdq, chk.vector(4)],
        )
        vx, vu = chk.x, chk.vector(6)
        self.ode = fn("ode", [v.x, v.u], [v.dx], ["x", "u"], ["dx"], [vx, vu])
        self.ode_smooth = fn("ode_smooth", [v.x, v.u], [v.dx_s], ["x", "u"], ["dx"], [vx, vu])
        self.ode_disturbed = fn(
            "ode_disturbed",
            [v.x, v.u, v.d],
            [v.dx_d],
            ["x", "u", "d"],
            ["dx"],
            [vx, vu, chk.vector(DISTURBANCE.size)],
        )
        # symbols kept for other parts of the toolkit (allocation, controllers, NMPC)
        # so they build on the same graph
        self.sym = {"q": q, "dq": dq, "theta": v.theta, "P": v.P, "U": v.U, "x": v.x, "u": v.u}

    def _wrap_actuators(self, v) -> None:
        fn, chk, p = self._fn, self._check, self.params
        vq, vdq, v5, v1, vP = chk.q, chk.vector(4), chk.vector(5), chk.vector(1), chk.pressure
        q, dq, theta, T_in, P, U = v.q, v.dq, v.theta, v.T_in, v.P, v.U
        cable_in = ([q, dq, theta], ["q", "dq", "theta"], [vq, vdq, v5])
        self.tensions = fn("tensions", cable_in[0], [v.T_exact], cable_in[1], ["T"], cable_in[2])
        self.tensions_smooth = fn(
            "tensions_smooth", cable_in[0], [v.T_smooth], cable_in[1], ["T"], cable_in[2]
        )
        # the taut-cable law without the slack clamp: affine in theta, equal to the
        # tension wherever it is positive; its gradient never vanishes (NMPC bounds)
        self.tensions_taut = fn(
            "tensions_taut", cable_in[0], [v.T_taut], cable_in[1], ["T"], cable_in[2]
        )
        inverse_in = ([q, dq, T_in], ["q", "dq", "T"], [vq, vdq, v5])
        self.winch_angles = fn(
            "winch_angles", inverse_in[0], [v.theta_inv], inverse_in[1], ["theta"], inverse_in[2]
        )
        # feed-forward rate of the inverse law (docs/spec.md section 6), from dS/dt with
        # the tensions and the damping term held: d theta/dt = (d theta/d S) dS
        self.winch_rates = fn(
            "winch_rates", inverse_in[0], [v.theta_rate], inverse_in[1], ["dtheta"], inverse_in[2]
        )
        qP = ([q, P], ["q", "P"], [vq, vP])
        self.muscle_force = fn("muscle_force", qP[0], [v.F_m], qP[1], ["F_m"], qP[2])
        self.muscle_force_smooth = fn(
            "muscle_force_smooth", qP[0], [v.F_m_s], qP[1], ["F_m"], qP[2]
        )
        self.support_force = fn("support_force", qP[0], [v.f_p], qP[1], ["f_p"], qP[2])
        self.support_force_smooth = fn(
            "support_force_smooth", qP[0], [v.f_p_s], qP[1], ["f_p"], qP[2]
        )
        self.support_pressure = fn(
            "support_pressure", [q, v.f_p_in], [v.P_of_fp], ["q", "f_p"], ["P"], [vq, v1]
        )
        self.support_affine = fn(
            "support_affine",
            [q],
            [v.spring - v.dVdS * p.P0, v.dVdS],
            ["q"],
            ["f0", "df_dP"],
            [vq],
        )
        self.muscle_volume = fn("muscle_volume", [q], [v.V], ["q"], ["V"], [vq])
        self.valve_mass_flow = fn(
            "valve_mass_flow", [P, U], [v.mdot], ["P", "U"], ["mdot"], [vP, v1]
        )
        self.valve_mass_flow_smooth = fn(
            "valve_mass_flow_smooth", [P, U], [v.mdot_s], ["P", "U"], ["mdot"], [vP, v1]
        )
        # the static stiffness in q (see _stiffness), every term and the total
        parts = [v.K_elastic, v.K_geometric, v.K_spring, v.K_muscle, v.K_gravity]
        self.stiffness = fn(
            "stiffness",
            [q, T_in, P],
            [ca.densify(sum(parts)), *(ca.densify(k) for k in parts)],
            ["q", "T", "P"],
            ["K", "K_elastic", "K_geometric", "K_spring", "K_muscle", "K_gravity"],
            [vq, chk.vector(5), vP],
        )
        rate_in = ([q, dq, P, U], ["q", "dq", "P", "U"], [vq, vdq, vP, v1])
        self.pressure_rate = fn("pressure_rate", rate_in[0], [v.dP], rate_in[1], ["dP"], rate_in[2])
        self.pressure_rate_smooth = fn(
            "pressure_rate_smooth", rate_in[0], [v.dP_s], rate_in[1], ["dP"], rate_in[2]
        )

    # ------------------------------------------------------------------ helpers
    @property
    def home(self) -> np.ndarray:
        """Home pose ``q = [0, 0, 0, h1_nominal]``."""
        return np.array([0.0, 0.0, 0.0, self.params.h1_nominal])

    def check_q(self, q, name: str = "q") -> np.ndarray:
        """Validate a pose (finite; alpha, gamma in [-pi, pi]; beta in (-pi/2, pi/2);
        h1 in the muscle's range) and return it as a float array of shape (4,)."""
        try:
            v = np.asarray(q, dtype=float)
        except (TypeError, ValueError):
            v = None
        if v is not None and v.shape in ((4,), (4, 1)):
            v = v.reshape(4)
            alpha, beta, gamma, h1 = v.tolist()
            if (
                abs(beta) < 0.5 * math.pi - 1e-9
                and self._check.h1_lo < h1 < self._check.h1_hi
                and abs(alpha) <= math.pi
                and abs(gamma) <= math.pi
                and math.isfinite(v.sum())
            ):
                return v
        self._check.q(name, q)  # raises with the precise reason
        raise ModelInputError(f"{name} must have shape (4,), got {np.shape(q)}")

    def check_dq(self, dq, name: str = "dq") -> np.ndarray:
        """Validate a velocity (finite, within :data:`RATE_LIMIT`) and return it as a
        float array of shape (4,)."""
        try:
            v = np.asarray(dq, dtype=float)
        except (TypeError, ValueError):
            v = None
        if v is not None and v.shape in ((4,), (4, 1)) and math.isfinite(v.sum()):
            v = v.reshape(4)
            if max(abs(r) for r in v.tolist()) <= RATE_LIMIT:
                return v
        self._check.dq(name, dq)
        return _as_columns(name, dq, 4).reshape(4)

    def check_x(self, x, name: str = "x") -> np.ndarray:
        """Validate a plant state ``[q, dq, P]`` (finite; alpha and gamma in
        [-pi, pi], beta in (-pi/2, pi/2), h1 in the muscle's range; rates within
        :data:`RATE_LIMIT`; absolute pressure in (0, 2 P_s]) and return it as a float
        array of shape (9,)."""
        try:
            v = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            v = None
        if v is not None and v.shape in ((9,), (9, 1)):
            v = v.reshape(9)
            vals = v.tolist()
            alpha, beta, gamma, h1, P = vals[0], vals[1], vals[2], vals[3], vals[8]
            if (
                abs(beta) < 0.5 * math.pi - 1e-9
                and self._check.h1_lo < h1 < self._check.h1_hi
                and 0.0 < P <= self._check.P_hi
                and abs(alpha) <= math.pi
                and abs(gamma) <= math.pi
                and max(abs(r) for r in vals[4:8]) <= RATE_LIMIT
                and math.isfinite(v.sum())
            ):
                return v
        self._check.x(name, x)  # raises with the precise reason
        raise ModelInputError(f"{name} must have shape (9,), got {np.shape(x)}")

    def summary(self) -> str:
        """Human-readable summary of the model and its parameters."""
        p = self.params
        lo, hi = p.h1_range
        lines = [
            "CPPPMS model (cpppms-ocp)",
            f"  coordinates q = [alpha, beta, gamma, h1]; state x = [q, dq, P] ({self.n_x})",
            f"  inputs u = [theta_1..5 (rad), U_p (V)] ({self.n_u})",
            f"  m_u = {p.m_u} kg, I_E = diag{p.inertia} kg m^2, h2 = {p.h2} m",
            f"  Ra = {p.Ra} m, Rb = {p.Rb} m, nu1 = {p.nu1} rad, nu2 = {p.nu2} rad",
            f"  cables: E A_a = {p.E * p.A_a:g} N, mu = {p.mu} N s/m, R_p = {p.R_p} m, "
            f"T in [{p.f_min}, {p.f_max}] N",
            f"  support: k_s = {p.k_s:g} N/m, h10 = {p.h10} m, valid h1 in "
            f"({lo:.4f}, {hi:.4f}) m, P in [{p.P_min:g}, {p.P_max:g}] Pa",
        ]
        return "\n".join(lines)
