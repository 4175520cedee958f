"""The NMPC controller: the solvers of :class:`~mpc.nmpc.ocp.NMPCOcp` and the
runtime state (plan, multipliers, winch state) of one closed loop."""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from cpppms_ocp.allocation import Allocator
from cpppms_ocp.allocation.kernels import check_vector
from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.errors import ModelInputError, OptionError
from cpppms_ocp.model import DISTURBANCE, CpppmsModel, check_time
from cpppms_ocp.options import unknown_names_error
from cpppms_ocp.references import Reference
from cpppms_ocp.results import Status

from ..protocols import ControlCommand, DisturbanceFilter
from .inner import INNER_LOOP_CLASSES
from .ocp import REPORT, NMPCOcp, shift_plan
from .options import NMPCOptions
from .safety import plan_filter
from .solvers import NativeRTISolver, SampleSolve, hpipm_status, make_solver

__all__ = ["NMPCController", "NMPCStats", "sample_reference"]


@dataclass(frozen=True, kw_only=True)
class NMPCStats:
    """Per-sample solver report.

    Attributes
    ----------
    solve_time : float
        Wall time of the sample (s).
    iterations : int
        QP (RTI) or IPOPT iterations.
    status : Status
        OPTIMAL, ITERATION_LIMIT or SOLVER_FAILED (the solver's own word in
        ``message``).
    message : str
        The solver's status (e.g. HPIPM's ``"max_iter"``, IPOPT's return status).
    tension_violation : float
        Largest tension bound violation of the predicted plan (N).
    pressure_violation : float
        Largest pressure bound violation of the predicted plan (Pa).
    """

    solve_time: float
    iterations: int
    status: Status
    message: str
    tension_violation: float
    pressure_violation: float


def sample_reference(reference, times):
    """``(q_r, dq_r, ddq_r)`` at ``times`` (n,), each (n, 4), from a
    :class:`~cpppms_ocp.references.Reference` or a constant ``(q, dq, ddq)``.

    Parameters
    ----------
    reference : Reference or tuple
        The reference, or constant ``(q, dq, ddq)``.
    times : array (n,)
        Times (s).

    Returns
    -------
    tuple of 3 ndarray (n, 4)
    """
    if isinstance(reference, Reference):
        return reference.sample(times)
    q, dq, ddq = (np.asarray(v, dtype=float) for v in reference)
    n = len(times)
    return np.tile(q, (n, 1)), np.tile(dq, (n, 1)), np.tile(ddq, (n, 1))


class NMPCController:
    """NMPC on the flexible CPPPMS model with tension and pressure bounds.

    The OCP (prediction, cost, bounds, transcription) is :attr:`ocp`
    (:class:`~mpc.nmpc.ocp.NMPCOcp`); :attr:`solver` solves one sample
    (:mod:`mpc.nmpc.solvers`: RTI, one Gauss-Newton QP per sample, HPIPM by default,
    as generated C when compiled; IPOPT: the same NLP to convergence);
    :attr:`inner` is the inner loop of ``options.inner`` (:mod:`mpc.nmpc.inner`);
    this class holds the runtime state (plan, winch state, disturbance). It
    implements the :class:`mpc.protocols.Controller` protocol. See docs/nmpc.md.

    Parameters
    ----------
    model : CpppmsModel
        The prediction model.
    **options
        :class:`~mpc.nmpc.options.NMPCOptions`; unknown names raise
        :class:`~cpppms_ocp.errors.OptionError`.
    """

    name = "nmpc"
    Options = NMPCOptions

    def __init__(self, model: CpppmsModel, **options: Any):
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        unknown = set(options) - set(NMPCOptions.names())
        if unknown:
            raise unknown_names_error(unknown, "NMPCController", NMPCOptions.names())
        o = NMPCOptions(**options)
        p = model.params
        half = 0.5 * (p.f_max - p.f_min)
        if not o.tension_margin < half:
            raise OptionError(f"tension_margin = {o.tension_margin:g} N must be in [0, {half:g}) N")
        half_P = 0.5 * (p.P_max - p.P_min)
        if not o.pressure_margin < half_P:
            raise OptionError(
                f"pressure_margin = {o.pressure_margin:g} Pa must be in [0, {half_P:g}) Pa"
            )
        self.model = model
        self.options = o
        self.N = o.horizon
        self.dt = o.dt
        self.mode = o.mode
        self.allocator = Allocator(model, "realtime")
        self.disturbance_filter = DisturbanceFilter(o.disturbance_filter)
        self.ocp = NMPCOcp(model, o)
        self.step_map = self.ocp.step_map
        self.violation_fn = self.ocp.violation_fn
        self.compiled = have_compiler() if o.compile is None else o.compile
        # evaluated every sample: compiled, on preallocated arrays
        fast = compile_function if self.compiled else (lambda f: f)
        self._viol = BufferedFunction(fast(self.ocp.violation_fn))
        self._tension_buf = BufferedFunction(fast(self.ocp.tension))
        self._sample_offsets = self.dt * np.arange(self.N + 1)
        self._horizon_cache = None
        #: the safety filter of ``inner="plan"`` (:func:`~mpc.nmpc.safety.plan_filter`)
        self.plan_filter = plan_filter(model, o)
        #: the sample's solver (:mod:`mpc.nmpc.solvers`)
        self.solver = make_solver(self.ocp, o, self.compiled)
        #: the RTI step in C (:class:`~mpc.nmpc.native.NativeRTI`), or None
        self.native = self.solver.native if isinstance(self.solver, NativeRTISolver) else None
        self.generated = self.native is not None
        if self.generated:
            nx, nref = self.ocp.nx, self.ocp.nref
            #: the reference block of the C step's parameter array, (N + 1, nref), a view
            self._par_ref = self.native.par[nx : nx + nref * (self.N + 1)].reshape(self.N + 1, nref)
        #: the inner loop of ``options.inner`` (:mod:`mpc.nmpc.inner`)
        self.inner = INNER_LOOP_CLASSES[o.inner](self)
        self.reset()

    # ------------------------------------------------------------------ protocol
    @property
    def sample_time(self) -> float | None:
        """``dt`` with ``inner="none"`` (the simulator holds each sample); None with
        an inner loop (it runs every control step and re-solves every ``dt``)."""
        return self.inner.sample_time

    @property
    def offset_free(self) -> bool:
        """It predicts with an estimator's disturbance (option ``offset_free``)."""
        return self.options.offset_free

    def solve_times(self) -> list[float]:
        """Wall time of each sample's solve since the last reset (s)."""
        return [st.solve_time for st in self.stats]

    def reset(self) -> None:
        """Forget the previous solution, the winch state and the inner loop's sample."""
        self._w = None
        self._theta = None
        self._u_prev = np.zeros(6)
        self._disturbance = np.zeros(DISTURBANCE.size)
        self.disturbance_filter.reset()
        self.solver.reset()
        self.inner.reset()
        self.stats: list[NMPCStats] = []

    @property
    def plan(self) -> np.ndarray | None:
        """The current stage-wise plan ``w = [z_0, u_0, s_0, ..., z_N]`` (scaled, see
        :class:`~mpc.nmpc.ocp.NMPCOcp`), a copy; None before the first sample."""
        return None if self._w is None else self._w.copy()

    @property
    def kappa(self) -> float:
        """The cables' stiffness error the plan's tensions use: the estimated
        ``kappa`` (offset-free), else 0."""
        if not self.options.offset_free:
            return 0.0
        return float(self._disturbance[DISTURBANCE.kappa])

    def plan_tensions(self, k: int) -> np.ndarray:
        """The taut-law tensions (5, N) at stage ``k`` of the current plan (times
        ``1 + kappa``)."""
        nx, nst = self.ocp.nx, self.ocp.nstage
        return self._tension_buf(self._w[k * nst : k * nst + nx], self.kappa)[0]

    def set_winch_state(self, theta) -> None:
        """Set the winch angles (5,) the next sample starts from (rad)."""
        self._theta = np.asarray(theta, dtype=float).reshape(5).copy()

    @property
    def winch_state(self) -> np.ndarray | None:
        """A copy of the winch angles (5, rad) the next sample starts from; None
        before the first sample (it then starts from the allocation's)."""
        return None if self._theta is None else self._theta.copy()

    def _initial_guess(self, t, x, reference) -> np.ndarray:
        """Plan along the reference with the allocation's winch angles."""
        N, nx, nu, ns, nst = self.ocp.layout
        times = t + self.dt * np.arange(N + 1)
        qr, dqr, ddqr = sample_reference(reference, times)
        w = np.zeros(self.ocp.nw)
        thetas = []
        for k in range(N + 1):
            tau = np.array(self.model.inverse_dynamics(qr[k], dqr[k], ddqr[k]).full()).ravel()
            res = self.allocator.solve(qr[k], dqr[k], tau)
            thetas.append(res.theta)
            zk = np.concatenate([qr[k], dqr[k], [res.pressure], res.theta]) / self.ocp.scale
            w[k * nst : k * nst + nx] = zk
        for k in range(N):
            w[k * nst + nx : k * nst + nx + 5] = (thetas[k + 1] - thetas[k]) / self.dt
        return w

    def step(self, t: float, x, reference, disturbance=None) -> ControlCommand:
        """Command at ``t`` from the measured plant state ``x`` (9,), through the
        inner loop of ``options.inner`` (:mod:`mpc.nmpc.inner`).

        ``disturbance`` (6, optional): the estimated ``d`` of
        :meth:`~cpppms_ocp.model.CpppmsModel.ode_disturbed` (N m, N m, N m, N; Pa/s;
        the stiffness factor ``kappa``, :data:`~cpppms_ocp.model.DISTURBANCE`),
        which an ``offset_free`` controller predicts with (its tension bounds on
        ``(1 + kappa) T``; low-passed by
        ``disturbance_filter`` at every call, held over the horizon, read at each
        sample); ``None``: zero. A controller without ``offset_free``
        ignores it (the paper-faithful study).
        """
        t = check_time(t)
        x = self.model.check_x(x)
        if not isinstance(reference, Reference):
            if len(reference) != 3:
                raise ModelInputError(
                    f"reference must be a Reference or (q_r, dq_r, ddq_r), got {len(reference)} "
                    f"item(s)"
                )
            reference = tuple(
                check_vector(n, v, 4) for n, v in zip(("q_r", "dq_r", "ddq_r"), reference)
            )
        if disturbance is not None and self.options.offset_free:
            d = check_vector("disturbance", disturbance, DISTURBANCE.size)
            self._disturbance = self.disturbance_filter(t, d)
        cmd = self.inner.step(t, x, reference)
        lag = self.options.winch_lag
        if lag > 0:  # the servos' lag: the command leads (the plan's winch state does not)
            return dataclasses.replace(cmd, theta=cmd.theta + lag * cmd.dtheta)
        return cmd

    # ------------------------------------------------------------------ sample
    def _solve_native(self, t0: float, t: float, x: np.ndarray, reference) -> ControlCommand:
        """:meth:`solve_sample` of the C step after the first sample: the shift and the
        parameters written into its input arrays in place, one call, one evaluation of
        the report (:attr:`~mpc.nmpc.ocp.NMPCOcp.report_fn`)."""
        nat, ocp = self.native, self.ocp
        N, nx, nu, ns, nst = ocp.layout
        par, w_lin, w_old = nat.par, nat.w_lin, self._w
        horizon = self._horizon_function(reference)
        if horizon is not None and ocp.nref == 8:  # (8, N + 1), column-major: as par
            par[nx : nx + 8 * (N + 1)] = horizon(t + self._sample_offsets)[0]
        elif horizon is not None:
            self._par_ref[:, :8] = horizon(t + self._sample_offsets)[0].reshape(N + 1, 8)
        else:
            qr, dqr, _ = sample_reference(reference, t + self._sample_offsets)
            self._par_ref[:, :4] = qr
            self._par_ref[:, 4:8] = dqr
        if ocp.nref > 8:
            self._par_ref[:, 8:] = self._disturbance
        par[:9] = x
        par[9:nx] = self._theta
        par[:nx] /= ocp.scale
        par[-nu:] = self._u_prev
        # the plan shifted by one stage (shift_plan), the first state measured
        w_lin[: (N - 1) * nst] = w_old[nst : N * nst]
        w_lin[(N - 1) * nst : (N - 1) * nst + nx] = w_old[N * nst :]
        w_lin[(N - 1) * nst + nx : N * nst] = w_old[(N - 1) * nst + nx : N * nst]
        w_lin[N * nst :] = w_old[N * nst :]
        w_lin[:nx] = par[:nx]
        code = nat.run()
        iters = nat.iterations
        if code < 0 or code == 3:  # an evaluation error, or NaN: the plan is kept
            self._w = w_lin.copy()
            message = "evaluation error in the C step" if code < 0 else "qp_failed"
            return self._failed(t0, max(iters, 0), message)
        status, message = hpipm_status(code)
        iters = max(iters, 1)
        # the plan is the C step's output array itself: the next shift reads it before
        # the next step overwrites it (the plan property returns copies)
        w_new = self._w = nat.w
        theta, dtheta, U = self._theta, w_new[nx : nx + 5].copy(), float(w_new[nx + 5])
        self._theta = theta + self.dt * dtheta  # the winch state at the next sample
        self._u_prev = w_new[nx : nx + nu].copy()
        rep, R = nat.report, REPORT
        viol_T, viol_P = float(rep[R.tension_violation]), float(rep[R.pressure_violation])
        applied = status if self._inputs_hold(self._u_prev) else Status.SOLVER_FAILED
        return self._report(
            t0, theta, dtheta, U, float(rep[R.P1]), rep[R.T1].copy(), iters=iters, status=status,
            message=message, viol_T=viol_T, viol_P=viol_P, command_status=applied,
        )  # fmt: skip

    def _inputs_hold(self, u0: np.ndarray) -> bool:
        """The posed input bounds (winch rates, valve voltage) hold on ``u0`` (to
        1e-6 of each bound's size)."""
        lo, hi = self._input_box
        return bool((u0 - lo).min() >= 0.0) and bool((hi - u0).min() >= 0.0)  # NaN: False

    @functools.cached_property
    def _input_box(self) -> tuple[np.ndarray, np.ndarray]:
        nx, nu = self.ocp.nx, self.ocp.nu
        lo, hi = self.ocp.lbw[nx : nx + nu], self.ocp.ubw[nx : nx + nu]
        slack = 1e-6 * (1.0 + np.abs(hi))
        return lo - slack, hi + slack

    def _horizon_function(self, reference):
        """A compiled ``times (N + 1) -> [q_r; dq_r] (8 x (N + 1))`` of ``reference``
        (built once per reference object), or None for a constant reference or
        without a compiler."""
        if not (self.compiled and isinstance(reference, Reference)):
            return None
        cached = self._horizon_cache
        if cached is None or cached[0] is not reference:
            f = reference.function
            t = ca.SX.sym("t")
            q, dq, _ = f(t)
            one = ca.Function(f"{f.name()}_q_dq", [t], [ca.densify(ca.vertcat(q, dq))])
            horizon = one.map(self.N + 1)
            cached = self._horizon_cache = (reference, BufferedFunction(compile_function(horizon)))
        return cached[1]

    def _failed(self, t0: float, iters: int, message: str) -> ControlCommand:
        """A sample whose step is not used: the plan kept, the last command held."""
        nx, nu, nst = self.ocp.nx, self.ocp.nu, self.ocp.nstage
        nan = float("nan")
        u0 = self._w[nx : nx + nu]
        theta, dtheta = self._theta.copy(), u0[:5].copy()
        self._theta = theta + self.dt * dtheta
        P_ref = float(self._w[nst + 8] * self.ocp.scale[8])
        return self._report(
            t0, theta, dtheta, float(u0[5]), P_ref, self.plan_tensions(1), iters=iters,
            status=Status.SOLVER_FAILED, message=message, viol_T=nan, viol_P=nan,
            command_status=Status.SOLVER_FAILED,
        )  # fmt: skip

    def _report(self, t0, theta, dtheta, U, P_ref, tensions, *, iters, status, message,
                viol_T, viol_P, command_status) -> ControlCommand:  # fmt: skip
        """Record the sample's :class:`NMPCStats` and return its command."""
        elapsed = time.perf_counter() - t0
        self.stats.append(
            NMPCStats(
                solve_time=elapsed,
                iterations=iters,
                status=status,
                message=message,
                tension_violation=viol_T,
                pressure_violation=viol_P,
            )
        )
        return ControlCommand(
            theta=theta,
            dtheta=dtheta,
            U=U,
            w=np.full(4, np.nan),
            pressure_ref=P_ref,
            tensions=tensions,
            status=command_status,
            solve_time=elapsed,
            diagnostics={
                "iterations": np.array([iters]),
                "tension_violation": np.array([viol_T]),
                "pressure_violation": np.array([viol_P]),
            },
        )

    def solve_sample(self, t: float, x, reference) -> ControlCommand:
        """One NMPC sample at ``t`` from the measured plant state ``x`` (9,): the plan
        shifted (or the initial guess), one :attr:`solver` call, the command at the
        sample and the winch state at the next."""
        t0 = time.perf_counter()
        x = self.model.check_x(x)
        if self.native is not None and self._w is not None and self._theta is not None:
            return self._solve_native(t0, t, x, reference)
        N, nx, nu, ns, nst = self.ocp.layout
        if self._theta is None:
            _, _, ddq_r = sample_reference(reference, np.array([t]))
            tau = np.array(self.model.inverse_dynamics(x[:4], x[4:8], ddq_r[0]).full()).ravel()
            self._theta = self.allocator.solve(x[:4], x[4:8], tau).theta
        z0 = np.concatenate([x, self._theta]) / self.ocp.scale
        times = t + self.dt * np.arange(N + 1)
        qr, dqr, _ = sample_reference(reference, times)
        par = self.ocp.parameters(z0, np.vstack([qr.T, dqr.T]), self._u_prev, self._disturbance)
        if self._w is not None:
            w_lin = shift_plan(self._w, N, nst)
        elif self.options.initial_guess == "reference":
            w_lin = self._initial_guess(t, x, reference)
        else:  # "state": the measured state held over the horizon, zero inputs
            w_lin = np.zeros(self.ocp.nw)
            for k in range(N + 1):
                w_lin[k * nst : k * nst + nx] = z0
        w_lin[:nx] = z0
        lbw, ubw = self.ocp.lbw.copy(), self.ocp.ubw.copy()
        lbw[:nx] = ubw[:nx] = z0  # the initial state is fixed by its bounds
        sol: SampleSolve = self.solver.solve(w_lin, par, lbw, ubw)
        w_new = self._w = sol.w
        u0 = w_new[nx : nx + nu]
        theta, dtheta, U = self._theta.copy(), u0[:5].copy(), float(u0[5])
        self._theta = self._theta + dtheta * self.dt  # the winch state at the next sample
        self._u_prev = u0.copy()
        pred = self._viol(w_new, par)[0].reshape(N, 6)  # T (N), P (Pa) per stage
        p = self.model.params
        T_pred, P_pred = pred[:, :5], pred[:, 5]
        viol_T = max(0.0, float(np.max(p.f_min - T_pred)), float(np.max(T_pred - p.f_max)))
        viol_P = max(0.0, float(np.max(p.P_min - P_pred)), float(np.max(P_pred - p.P_max)))
        # an RTI step is usable even when its QP stopped at the iteration limit: it is
        # applied, and the command reports the QP's status (ITERATION_LIMIT, or
        # SOLVER_FAILED for HPIPM's min_step/nan with a finite step); a non-finite
        # step is not used
        # the posed input bounds (winch rates, valve voltage) hold on what is applied
        ok = bool(np.all(np.isfinite(w_new))) and sol.usable and self._inputs_hold(u0)
        P_ref = float(np.clip(w_new[nst + 8] * self.ocp.scale[8], p.P_min, p.P_max))
        return self._report(
            t0, theta, dtheta, U, P_ref, self.plan_tensions(1),
            iters=sol.iterations, status=sol.status, message=sol.message, viol_T=viol_T,
            viol_P=viol_P, command_status=sol.status if ok else Status.SOLVER_FAILED,
        )  # fmt: skip

    def describe(self) -> dict[str, Any]:
        """Options (for logs and reports)."""
        o = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.options.to_dict().items()}
        out = {"controller": "nmpc", **o}
        native = getattr(self, "native", None)
        if native is not None:  # which HPIPM/BLASFEO the C step links
            out["qp_libraries"] = native.libraries.describe()
        return out
