"""Posture controllers of the paper: nonsingular terminal sliding mode and PD.

Each controller turns the measured state ``x = [q, dq, P]`` and the reference
``(q_r, dq_r, ddq_r)`` into a demanded generalized force ``w`` (its *law*), then
allocates tensions and the pressure reference (eq. 44 with the realtime allocator),
converts the tensions to pulley angles by the inverse cable law with their rate for
the feed-forward hold, and closes the pressure P-loop of eq. 52.

The whole step is one ``casadi.Function`` (:attr:`AllocatingController.step_function`):
``step(x, q_r, dq_r, ddq_r, gains, d) -> out`` packed as

    [theta (5), dtheta (5), U (1), w (4), P_r (1), T (5), found (1), diagnostics ...]

The gains are an input (:meth:`AllocatingController.gain_vector`, names in
:attr:`AllocatingController.gain_names`), so retuning needs no rebuild and no recompilation.
``d`` (6, :data:`cpppms_ocp.model.DISTURBANCE`) is an estimated disturbance fed
forward (the offset-free controllers, ``offset_free=True``; zero for the paper's):
the demand allocated is the law's ``w - d_q``, the winches are commanded for the
tensions ``T / (1 + kappa)`` of the nominal cable law (the cables are ``1 + kappa``
times as stiff), and the valve voltage of eq. 52 is corrected by
``-d_P / (dP/dU)`` (the pressure-rate offset, e.g. a valve dead zone, cancelled).
The Python controller and the C export
(``cpppms codegen``) run the same graph.
When the closed-form allocation finds no admissible solution (``found = 0``) the
Python controller falls back to the allocator's least-violation solution.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import numpy as np

from cpppms_ocp.allocation import Allocator, closed_form_qp_function
from cpppms_ocp.allocation.kernels import check_vector
from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.model import DISTURBANCE, CpppmsModel, check_time
from cpppms_ocp.options import option, options_class, unknown_names_error
from cpppms_ocp.references import Reference
from cpppms_ocp.results import Layout, Status

from .protocols import ControlCommand, DisturbanceFilter

__all__ = [
    "STEP",
    "AllocatingController",
    "ControllerOptions",
    "PDController",
    "PDOptions",
    "SMCOptions",
    "SlidingModeController",
    "pressure_loop",
    "sig",
]

#: Packed output of :attr:`AllocatingController.step_function` (the controller's diagnostics
#: follow it, see :attr:`AllocatingController.layout`).
_ZERO_D = np.zeros(DISTURBANCE.size)

STEP = Layout([("theta", 5), ("dtheta", 5), ("U", 1), ("w", 4), ("P_r", 1), ("T", 5), ("found", 1)])


def sig(x, p):
    """Sign-preserving power ``sign(x) |x|^p`` (docs/spec.md section 5).

    Parameters
    ----------
    x : SX/MX/DM
        Argument.
    p : float or SX
        Exponent.

    Returns
    -------
    SX/MX/DM
    """
    return ca.sign(x) * ca.fabs(x) ** p


def pressure_loop(P_r, P, k1: float, k2: float, U_max: float):
    """Valve voltage of eq. 52, saturated at ``+-U_max`` (V).

    ``U = k1 (P_r - P)`` if ``P_r - P <= 0`` else ``k2 (P_r - P)``.

    Parameters
    ----------
    P_r, P : SX/MX or float
        Pressure reference and measured pressure (Pa).
    k1, k2 : float or SX
        Exhaust and fill gains (V/Pa).
    U_max : float
        Valve voltage limit (V).

    Returns
    -------
    SX/MX or float
        Valve voltage (V).
    """
    e = P_r - P
    U = ca.if_else(e <= 0, k1 * e, k2 * e)
    return ca.fmin(ca.fmax(U, -U_max), U_max)


@options_class
class ControllerOptions:
    """Options common to the SMC and the PD controller.

    Attributes
    ----------
    k1, k2 : float or None
        Pressure P-gains of eq. 52 (V/Pa), > 0; ``None``: the model's
        ``Params.k1``, ``Params.k2``.
    compile : bool or None
        Compile the step Function with the system C compiler; ``None``: if one is
        found.
    allocation : dict or None
        Options of the realtime :class:`~cpppms_ocp.allocation.Allocator` (its
        least-violation fallback and tolerance).
    offset_free : bool
        Read an estimator's disturbance estimate in the loop and feed it forward
        (``step(..., disturbance=)``; :func:`mpc.simulate.simulate` passes it). The
        paper's controllers (False) ignore it.
    disturbance_filter : float
        Time constant (s) of the first-order low-pass the disturbance passes
        before it is fed forward, >= 0 (0: none; see
        :class:`~mpc.nmpc.options.NMPCOptions`).
    winch_lag : float
        The winch servos' time constant (s, identified from a step response, in
        [0, 0.1]): the angle commanded leads by ``winch_lag dtheta``, so a ramp
        arrives on time through a first-order lag (:class:`mpc.plant.Plant`); 0
        (default): the servos follow.
    support_compensation : bool
        Offset-free only: the cables take up the difference between the support's
        force at the (estimated) pressure and at its reference (least-norm tension
        change, within the tension bounds), so a pressure that lags its reference
        (the valve's dead zone, the slower pneumatics) does not move the head.
        Default True.
    """

    k1: float | None = option(None, gt=0.0, unit="V/Pa", none_ok=True)
    k2: float | None = option(None, gt=0.0, unit="V/Pa", none_ok=True)
    compile: bool | None = option(None, kind="bool", none_ok=True)
    allocation: dict | None = option(None, kind="mapping", none_ok=True)
    offset_free: bool = option(False, kind="bool")
    disturbance_filter: float = option(0.05, ge=0.0, unit="s")
    winch_lag: float = option(0.0, ge=0.0, le=0.1, unit="s")
    support_compensation: bool = option(True, kind="bool")


@options_class
class SMCOptions(ControllerOptions):
    """Options of :class:`SlidingModeController` (``None``: the paper's, from the
    model's ``Params.smc_*``).

    Attributes
    ----------
    p : float or None
        Exponent of eq. 43, in (1, 2).
    C1 : 4 floats or None
        Sliding-surface gains (s^(p-1) per axis), > 0; a number is broadcast.
    n_b : 3 floats or None
        Bounds of eq. 42, >= 0.
    robust : {"printed", "unit", "boundary"}
        Form of the robust term u1 (see :class:`SlidingModeController`).
    delta : float
        Boundary-layer width (``"unit"``, ``"boundary"``), > 0.
    """

    p: float | None = option(None, gt=1.0, lt=2.0, none_ok=True)
    C1: tuple[float, ...] | None = option(None, kind="vector", size=4, gt=0.0, none_ok=True)
    n_b: tuple[float, ...] | None = option(None, kind="vector", size=3, ge=0.0, none_ok=True)
    robust: str = option("printed", kind="choice", choices=("printed", "unit", "boundary"))
    delta: float = option(1e-3, gt=0.0)


@options_class
class PDOptions(ControllerOptions):
    """Options of :class:`PDController` (``None``: the paper's ``Params.pd_*``).

    Attributes
    ----------
    Kp, Kd : 4 floats or None
        Proportional and derivative gains, > 0 (a number is broadcast).
    level : {"force", "acceleration"}
        Eq. 53 as printed (force level) or computed torque.
    """

    Kp: tuple[float, ...] | None = option(None, kind="vector", size=4, gt=0.0, none_ok=True)
    Kd: tuple[float, ...] | None = option(None, kind="vector", size=4, gt=0.0, none_ok=True)
    level: str = option("force", kind="choice", choices=("force", "acceleration"))


class AllocatingController:
    """Base class of the SMC and the PD: a law ``w(x, ref)`` + allocation + winch
    inverse + pressure loop, sampled every control step (it implements the
    :class:`mpc.protocols.Controller` protocol).

    Subclasses set :attr:`Options` and implement :meth:`law_expr`,
    :meth:`_defaults`, :meth:`_law_gain_names` and :meth:`_law_gains`.

    Parameters
    ----------
    model : CpppmsModel
        The controller's model (the plant may differ).
    **options
        The subclass's options (:class:`SMCOptions`, :class:`PDOptions`); unknown
        names raise :class:`~cpppms_ocp.errors.OptionError`.
    """

    name = "controller"
    Options: type = ControllerOptions
    #: sampled every control step
    sample_time = None

    def __init__(self, model: CpppmsModel, **options: Any):
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        unknown = set(options) - set(self.Options.names())
        if unknown:
            raise unknown_names_error(unknown, type(self).__name__, self.Options.names())
        p = model.params
        defaults = {"k1": p.k1, "k2": p.k2, **self._defaults(model)}
        self.options = self.Options(**options).resolve(defaults)
        self.model = model
        self.k1, self.k2 = self.options.k1, self.options.k2
        self.allocator = Allocator(model, "realtime", **(self.options.allocation or {}))
        self.disturbance_filter = DisturbanceFilter(self.options.disturbance_filter)
        self._build()

    def reset(self) -> None:
        """Start a run afresh (the disturbance filter's state)."""
        self.disturbance_filter.reset()

    @property
    def offset_free(self) -> bool:
        """It feeds an estimator's disturbance forward (option ``offset_free``)."""
        return self.options.offset_free

    def solve_times(self) -> list[float]:
        """Empty: the step is one closed-form evaluation, not an iterative solve
        (its wall time is each command's ``solve_time``)."""
        return []

    # -- to override
    def _defaults(self, model: CpppmsModel) -> dict[str, Any]:
        return {}

    def law_expr(self, q, dq, q_r, dq_r, ddq_r, gains) -> tuple[Any, dict[str, Any]]:
        """Symbolic ``(w, diagnostics)`` of the control law.

        Parameters
        ----------
        q, dq : SX (4,)
            Measured pose and velocity.
        q_r, dq_r, ddq_r : SX (4,)
            Reference and its rates.
        gains : dict
            :attr:`gain_names` mapped to SX symbols.

        Returns
        -------
        (SX (4,), dict)
        """
        raise NotImplementedError

    # -- construction
    def _build(self) -> None:
        model = self.model
        p = model.params
        x = ca.SX.sym("x", 9)
        q_r, dq_r, ddq_r = ca.SX.sym("q_r", 4), ca.SX.sym("dq_r", 4), ca.SX.sym("ddq_r", 4)
        names = self.gain_names
        g = ca.SX.sym("gains", len(names))
        gains = {n: g[i] for i, n in enumerate(names)}
        q, dq, P = x[:4], x[4:8], x[8]
        d = ca.SX.sym("d", DISTURBANCE.size)
        w_law, diag = self.law_expr(q, dq, q_r, dq_r, ddq_r, gains)
        # the disturbance estimate fed forward (offset-free): the plant is
        # M ddq = H [(1 + kappa) T; F] - bias + d_q (CpppmsModel.ode_disturbed), so the
        # actuators produce the law's force less the estimated offsets (d = 0: the law)
        w = w_law - d[DISTURBANCE.d]
        self.diagnostic_names = tuple(diag)
        diag_vec = ca.vertcat(*diag.values()) if diag else ca.SX(0, 1)
        self.diagnostic_sizes = tuple(int(v.numel()) for v in diag.values())
        self.layout = STEP.extend(zip(self.diagnostic_names, self.diagnostic_sizes))
        self.law = ca.Function(
            f"{self.name}_law",
            [x, q_r, dq_r, ddq_r, g],
            [w_law, diag_vec],
            ["x", "q_r", "dq_r", "ddq_r", "gains"],
            ["w", "diagnostics"],
        )
        prob = self.allocator.problem
        A, b = prob.linear_constraints(q, w)
        # law and constraints, the closed-form allocation (stopping early where the
        # unconstrained minimiser is admissible), then the actuation: one Function
        y = ca.SX.sym("y", 6)
        T = y[:5] * p.f_mean
        P_r = y[5] * p.P_mean
        theta, dtheta, U = self.actuation_expr(q, dq, P, T, P_r, gains, d)
        ins = [x, q_r, dq_r, ddq_r, g, d]
        pre = ca.Function(
            f"{self.name}_law_constraints", ins, [ca.cse(ca.vertcat(w, diag_vec)), A, b]
        )
        post = ca.Function(
            f"{self.name}_actuation_packed", [x, g, y, d], [ca.cse(ca.vertcat(theta, dtheta, U))]
        )
        qp = closed_form_qp_function(
            prob.weights, prob.y_lo, prob.y_hi, self.allocator.options.tol, f"{self.name}_qp"
        )
        in_names = ["x", "q_r", "dq_r", "ddq_r", "gains", "d"]
        ins_m = [ca.MX.sym(n, v.sparsity()) for n, v in zip(in_names, ins)]
        w_diag, Am, bm = pre(*ins_m)
        ym, fm = qp(Am, bm)
        act = post(ins_m[0], ins_m[4], ym, ins_m[5])
        n_w = int(w.numel())
        packed = ca.vertcat(
            act, w_diag[:n_w], ym[5] * p.P_mean, ym[:5] * p.f_mean, fm, w_diag[n_w:]
        )
        self.step_function = ca.Function(f"{self.name}_step", ins_m, [packed], in_names, ["out"])
        # actuation from given tensions and pressure (least-violation fallback path)
        Ts, Ps = ca.SX.sym("T", 5), ca.SX.sym("P_r")
        self.actuation = ca.Function(
            f"{self.name}_actuation",
            [x, Ts, Ps, g, d],
            [ca.vertcat(*self.actuation_expr(q, dq, P, Ts, Ps, gains, d))],
        )
        compile_ = self.options.compile
        compile_ = have_compiler() if compile_ is None else compile_
        self.compiled = compile_
        fn = compile_function(self.step_function) if compile_ else self.step_function
        self._step = BufferedFunction(fn)
        self._actuation_fast = BufferedFunction(self.actuation)
        self._gains = self.gain_vector()

    def actuation_expr(self, q, dq, P, T, P_r, gains, d=None):
        """Symbolic winch command and valve voltage for tensions and a pressure
        reference: ``(theta, dtheta, U)``, with the disturbance ``d`` (6) fed
        forward when given (module docstring).

        Parameters
        ----------
        q, dq : SX (4,)
            Measured pose and velocity.
        P : SX
            Measured pressure (Pa).
        T : SX (5,)
            Tensions to produce (N).
        P_r : SX
            Pressure reference (Pa).
        gains : dict
            Gain symbols (``k1``, ``k2`` used here).
        d : SX (6,), optional
            The disturbance fed forward (:data:`~cpppms_ocp.model.DISTURBANCE`).

        Returns
        -------
        (SX (5,), SX (5,), SX)
            Pulley angles (rad) by the inverse cable law, their feed-forward rates
            with the tensions held (rad/s, docs/spec.md section 6), valve voltage (V).
        """
        model, p = self.model, self.model.params
        if d is not None and self.options.offset_free and self.options.support_compensation:
            # the support's force at the estimated pressure, not at its reference:
            # the cables take up the difference (least-norm, H_c dT = -H_s dF),
            # within their bounds; the pressure loop is slower than the cables
            H = model.structure_matrix(q)
            Hc, Hs = H[:, :5], H[:, 5]
            dF = model.support_force(q, P) - model.support_force(q, P_r)
            dT = -ca.mtimes(Hc.T, ca.solve(ca.mtimes(Hc, Hc.T), Hs * dF))
            T = ca.fmin(ca.fmax(T + dT, p.f_min), p.f_max)
        # (kappa above -0.5: a cable at least half as stiff as the model's)
        T_cmd = T if d is None else T / (1 + ca.fmax(d[DISTURBANCE.kappa], -0.5))
        theta = model.winch_angles(q, dq, T_cmd)
        dtheta = model.winch_rates(q, dq, T_cmd)
        if self.options.winch_lag > 0:  # the servos' lag: the command leads
            theta = theta + self.options.winch_lag * dtheta
        U = pressure_loop(P_r, P, gains["k1"], gains["k2"], p.U_max)
        if d is not None:  # cancel the pressure-rate offset: U + dU, dP/dU dU = -d_P
            u = ca.SX.sym("u")
            rate = model.pressure_rate(q, dq, P, u)
            fill = ca.substitute(ca.jacobian(rate, u), u, 0.5 * p.U_max)
            exhaust = ca.substitute(ca.jacobian(rate, u), u, -0.5 * p.U_max)
            slope = ca.if_else(U >= 0, fill, exhaust)
            dU = -d[DISTURBANCE.d_P] / ca.fmax(slope, 1e-12)
            U = ca.fmin(ca.fmax(U + dU, -p.U_max), p.U_max)
        return theta, dtheta, U

    @property
    def gain_names(self) -> tuple[str, ...]:
        """Names of the entries of the gain vector (input ``gains`` of the step)."""
        return self._law_gain_names() + ("k1", "k2")

    def _law_gain_names(self) -> tuple[str, ...]:
        return ()

    def gain_vector(self) -> np.ndarray:
        """Current gains as the ``gains`` input of :attr:`step_function`."""
        return np.concatenate([self._law_gains(), [self.k1, self.k2]])

    def _law_gains(self) -> np.ndarray:
        return np.zeros(0)

    # -- run
    def step(self, t: float, x, reference, disturbance=None) -> ControlCommand:
        """One control step at time ``t`` from the measured state ``x``.

        Parameters
        ----------
        t : float
            Time (s).
        x : array (9,)
            Measured state ``[q, dq, P]``.
        reference : Reference or tuple
            A :class:`~cpppms_ocp.references.Reference` or ``(q_r, dq_r, ddq_r)``.
        disturbance : array (6,), optional
            Estimated disturbance ``[d_q (4: N m, N m, N m, N), d_P (Pa/s), kappa]``
            of :meth:`~cpppms_ocp.model.CpppmsModel.ode_disturbed` (e.g.
            :attr:`mpc.estimation.ExtendedKalmanFilter.disturbance`), low-passed
            (``disturbance_filter``) and fed forward (module docstring). ``None``:
            zero (the paper's law).

        Returns
        -------
        ControlCommand
        """
        t0 = time.perf_counter()
        t = check_time(t)
        x = self.model.check_x(x)
        d = _ZERO_D
        if disturbance is not None:
            d = self.disturbance_filter(
                t, check_vector("disturbance", disturbance, DISTURBANCE.size)
            )
        if isinstance(reference, Reference):
            q_r, dq_r, ddq_r = reference(t)
        else:
            q_r, dq_r, ddq_r = (
                check_vector(n, v, 4) for n, v in zip(("q_r", "dq_r", "ddq_r"), reference)
            )
        out = self._step(x, q_r, dq_r, ddq_r, self._gains, d)[0]
        return self._command(x, out, t0, d)

    def _command(self, x, out, t0, d) -> ControlCommand:
        L = self.layout
        w = out[L.w]
        diag = {name: out[getattr(L, name)] for name in self.diagnostic_names}
        if out[L.found] > 0.5 and math.isfinite(out[: STEP.size].sum()):
            return ControlCommand(
                theta=out[L.theta],
                dtheta=out[L.dtheta],
                U=float(out[L.U]),
                w=w,
                pressure_ref=float(out[L.P_r]),
                tensions=out[L.T],
                status=Status.OPTIMAL,
                solve_time=time.perf_counter() - t0,
                diagnostics=diag,
            )
        q, dq = x[:4], x[4:8]
        if not np.all(np.isfinite(w)):
            raise FloatingPointError(f"{self.name}: the control law returned w = {w.tolist()}")
        res = self.allocator.solve(q, dq, w)
        act = self._actuation_fast(x, res.tensions, res.pressure, self._gains, d)[0]
        return ControlCommand(
            theta=act[0:5],
            dtheta=act[5:10],
            U=float(act[10]),
            w=w,
            pressure_ref=res.pressure,
            tensions=res.tensions,
            status=res.status,
            solve_time=time.perf_counter() - t0,
            diagnostics=diag,
        )

    def describe(self) -> dict[str, Any]:
        """Gains and options (for logs and reports)."""
        options = {k: _plain(v) for k, v in self.options.to_dict().items()}
        return {"controller": self.name, **options}


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, tuple):
        return list(v)
    return v


class SlidingModeController(AllocatingController):
    """Nonsingular terminal sliding-mode controller (eq. 43-47).

    ``s = eps + C1 sig(deps)^p`` with ``eps = q - q_r`` (eq. 43),
    ``w = tau0 + u0 + u1`` (eq. 44) with

    - ``tau0 = bias0(q, dq) + M0(q) ddq_r`` (eq. 45; **erratum**: the reference
      acceleration, not the measured one),
    - ``u0 = -(1/p) M0 C1^-1 sig(deps)^(2-p)`` (eq. 46),
    - ``u1`` (eq. 47): with ``v = s^T C1 diag(|deps|^(p-1)) M0^-1`` and
      ``rho = n_b0 + n_b1 |q| + n_b2 |dq|^2`` (eq. 42):
      ``robust="printed"`` (default) as printed, ``u1 = -(1/p) v^T / |v| * |s| |v| rho``;
      ``robust="unit"`` the textbook unit-vector term ``u1 = -rho v^T / (|v| + delta)``
      with a boundary layer ``delta``;
      ``robust="boundary"`` a mass-normalised term with a boundary layer,
      ``u1 = -M0 rho sat(s / delta)``: rho is then an acceleration bound (rad/s^2,
      m/s^2) and inside the layer the error obeys
      ``ddeps + (rho C1 / delta + 1/(p C1)) deps + (rho / delta) eps = 0`` (p ~ 1).

    Options: ``p`` (in (1, 2)), ``C1`` (4 or scalar, > 0), ``n_b`` (3, >= 0),
    ``robust``, ``delta`` (> 0), plus the common ``k1``, ``k2``, ``compile``,
    ``allocation``. Defaults: the paper's (``Params.smc_*``).
    """

    name = "smc"

    Options = SMCOptions

    def _defaults(self, model):
        p = model.params
        return {"p": p.smc_p, "C1": p.smc_C1, "n_b": p.smc_nb}

    @property
    def p(self) -> float:
        """Exponent of eq. 43."""
        return self.options.p

    @property
    def C1(self) -> np.ndarray:
        """Sliding-surface gains (4,)."""
        return np.array(self.options.C1)

    @property
    def n_b(self) -> np.ndarray:
        """Bounds of eq. 42 (3,)."""
        return np.array(self.options.n_b)

    @property
    def delta(self) -> float:
        """Boundary-layer width."""
        return self.options.delta

    def _law_gain_names(self):
        return ("p", "C1_1", "C1_2", "C1_3", "C1_4", "n_b0", "n_b1", "n_b2", "delta")

    def _law_gains(self):
        return np.concatenate([[self.p], self.C1, self.n_b, [self.delta]])

    def law_expr(self, q, dq, q_r, dq_r, ddq_r, g):
        m = self.model
        p = g["p"]
        C1 = ca.vertcat(g["C1_1"], g["C1_2"], g["C1_3"], g["C1_4"])
        n_b = (g["n_b0"], g["n_b1"], g["n_b2"])
        eps, deps = q - q_r, dq - dq_r
        s = eps + C1 * sig(deps, p)
        M0 = m.mass_matrix(q)
        tau0 = m.bias(q, dq) + M0 @ ddq_r
        u0 = -(1.0 / p) * M0 @ (sig(deps, 2.0 - p) / C1)
        rho = n_b[0] + n_b[1] * ca.norm_2(q) + n_b[2] * ca.dot(dq, dq)
        v = ca.solve(M0.T, C1 * ca.fabs(deps) ** (p - 1.0) * s)  # v^T = M0^-T diag(.) C1 s
        if self.options.robust == "printed":
            u1 = -(1.0 / p) * v * ca.norm_2(s) * rho  # the |v| cancels in eq. 47
        elif self.options.robust == "unit":
            u1 = -rho * v / (ca.norm_2(v) + g["delta"])
        else:  # boundary: acceleration-level bound rho, boundary layer delta
            sat = ca.fmin(ca.fmax(s / g["delta"], -1), 1)
            u1 = -M0 @ (rho * sat)
        return tau0 + u0 + u1, {"s": s}


class PDController(AllocatingController):
    """PD controller of the comparison study (eq. 53).

    ``eps = q - q_r``. ``level="force"`` (default, eq. 53 as printed with the
    feedback-sign **erratum**): ``w = tau0 - K_p eps - K_d deps``.
    ``level="acceleration"`` (computed torque):
    ``w = M0 (ddq_r - K_p eps - K_d deps) + bias0``. ``tau0`` as in
    :class:`SlidingModeController`.

    Options: ``Kp``, ``Kd`` (4 or scalar, > 0; default the paper's 20), ``level``,
    plus the common ``k1``, ``k2``, ``compile``, ``allocation``.
    """

    name = "pd"

    Options = PDOptions

    def _defaults(self, model):
        p = model.params
        return {"Kp": p.pd_Kp, "Kd": p.pd_Kd}

    @property
    def Kp(self) -> np.ndarray:
        """Proportional gains (4,)."""
        return np.array(self.options.Kp)

    @property
    def Kd(self) -> np.ndarray:
        """Derivative gains (4,)."""
        return np.array(self.options.Kd)

    def _law_gain_names(self):
        return tuple(f"Kp_{i}" for i in range(1, 5)) + tuple(f"Kd_{i}" for i in range(1, 5))

    def _law_gains(self):
        return np.concatenate([self.Kp, self.Kd])

    def law_expr(self, q, dq, q_r, dq_r, ddq_r, g):
        m = self.model
        eps, deps = q - q_r, dq - dq_r
        M0 = m.mass_matrix(q)
        bias0 = m.bias(q, dq)
        Kp = ca.vertcat(*(g[f"Kp_{i}"] for i in range(1, 5)))
        Kd = ca.vertcat(*(g[f"Kd_{i}"] for i in range(1, 5)))
        fb = Kp * eps + Kd * deps
        if self.options.level == "force":
            w = bias0 + M0 @ ddq_r - fb
        else:
            w = M0 @ (ddq_r - fb) + bias0
        return w, {}
