"""The NMPC controller: the solvers of :class:`~mpc.nmpc.ocp.NMPCOcp` and the
runtime state (plan, multipliers, winch state) of one closed loop."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from cpppms_ocp.allocation import Allocator
from cpppms_ocp.allocation.kernels import check_vector
from cpppms_ocp.codegen import HPIPM_STATUS
from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler, quiet_stdout
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import unknown_names_error
from cpppms_ocp.references import Reference
from cpppms_ocp.results import Status

from ..controllers import ControlCommand, DisturbanceFilter
from .native import NativeRTI
from .ocp import NMPCOcp, shift_plan
from .options import NMPCOptions
from .safety import inner_loop, plan_filter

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


def _hpipm_status(code: int) -> tuple[Status, str]:
    message = HPIPM_STATUS.get(code, f"hpipm status {code}")
    if code == 0:
        return Status.OPTIMAL, message
    if code == 1:
        return Status.ITERATION_LIMIT, message
    return Status.SOLVER_FAILED, message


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
    (:class:`~mpc.nmpc.ocp.NMPCOcp`); this class holds its solvers (RTI: one
    Gauss-Newton QP per sample, HPIPM by default, as generated C when compiled;
    IPOPT: the same NLP to convergence), the inner loop of ``options.inner`` and
    the runtime state. See docs/nmpc.md.

    Parameters
    ----------
    model : CpppmsModel
        The prediction model.
    **options
        :class:`~mpc.nmpc.options.NMPCOptions`; unknown names raise
        :class:`~cpppms_ocp.errors.OptionError`.
    """

    name = "nmpc"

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
        # the simulator samples a controller with a sample_time and holds it in between;
        # the inner loops instead run every control step and re-solve every dt
        self.sample_time = self.dt if o.inner == "none" else None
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
        self._native = None
        #: the safety filter of ``inner="plan"`` (:func:`~mpc.nmpc.safety.plan_filter`)
        self.plan_filter = plan_filter(model, o)
        self._filter = BufferedFunction(self.plan_filter)
        self._inner = BufferedFunction(inner_loop(model, o))
        self.generated = False
        if self.mode == "rti":
            self._build_rti()
        else:
            self._build_ipopt()
        self.reset()

    # ------------------------------------------------------------------ solvers
    def _build_ipopt(self) -> None:
        ipopt = {
            "print_level": 0,
            "sb": "yes",
            "max_iter": self.options.max_iter,
            "tol": 1e-6,
            # exact Hessian: 5-8 iterations per sample; limited-memory needed 200 and
            # more on the same samples. Through the mapped stage Functions (MX) by
            # default: expanding the whole NLP to SX is about 2x faster per iteration
            # but its Hessian takes about 0.4 GB and 3 s to build per stage
            # (15.5 GB at N = 40), see options.expand_nlp
            "hessian_approximation": self.options.hessian,
            "warm_start_init_point": "yes",
            "mu_init": 1e-4,
            "warm_start_bound_push": 1e-6,
            "warm_start_mult_bound_push": 1e-6,
        }
        self._nlp = ca.nlpsol(
            "nmpc_nlp",
            "ipopt",
            self.ocp.nlp(),
            {
                "ipopt": ipopt,
                "expand": self.options.expand_nlp,
                "print_time": False,
                "error_on_fail": False,
            },
        )

    def _qp_options(self) -> dict[str, Any]:
        backend = self.options.qp_solver
        qp_opts: dict[str, Any] = {"error_on_fail": False}
        if backend == "osqp":
            qp_opts["osqp"] = {
                "verbose": False,
                "eps_abs": 1e-5,
                "eps_rel": 1e-5,
                "max_iter": 4000,
                "polish": False,
            }
            qp_opts.update({"warm_start_primal": True, "warm_start_dual": True})
        elif backend == "qpoases":
            qp_opts.update({"printLevel": "none", "sparse": True})
        elif backend == "qrqp":
            qp_opts.update({"print_iter": False, "print_header": False, "print_info": False})
        elif backend == "hpipm":
            qp_opts.update(self.ocp.hpipm_structure())
            # RTI needs a good step, not 1e-8 optimality of one linearisation
            o = self.options
            qp_opts["hpipm"] = {
                "iter_max": o.qp_iter_max,
                "mode": o.qp_mode,
                "res_g_max": o.qp_tol_stat,
                "res_b_max": o.qp_tol_eq,
                "res_d_max": o.qp_tol_ineq,
                "res_m_max": o.qp_tol_comp,
            }
        return qp_opts

    def _build_rti(self) -> None:
        """The QP solver of the RTI; with HPIPM and a compiler, the whole step as
        generated C (:meth:`rti_step_function`)."""
        o, ocp = self.options, self.ocp
        self.rti_data = ocp.rti_data
        generate = self.compiled and o.qp_solver == "hpipm" and o.generated_step
        compile_data = self.compiled and not generate
        self._data = compile_function(ocp.rti_data) if compile_data else ocp.rti_data
        with quiet_stdout():
            self._qp = ca.conic(
                "nmpc_qp",
                o.qp_solver,
                {"h": ocp.H_sparsity, "a": ocp.A_sparsity},
                self._qp_options(),
            )
        if generate:
            self._build_generated_step()

    def rti_step_function(self, name: str = "nmpc_rti_step") -> ca.Function:
        """The RTI step as one Function: QP data, then the QP solver.

        ``name(w_lin, p, lbw, ubw, lam_a0, lam_x0) -> (w, lam_a, lam_x)``: from the
        linearisation point ``w_lin`` (stage-wise plan), the parameters
        ``p = [z_0, vec(ref), u_prev]``, the variable bounds and the multipliers of
        the last QP, the new plan and multipliers. Code-generable with HPIPM.
        """
        if self.mode != "rti":
            raise OptionError("rti_step_function needs mode = 'rti'")
        nw, ng = self.ocp.nw, len(self.ocp.lbg)
        n_par = self.rti_data.nnz_in(1)
        w_lin, par = ca.MX.sym("w_lin", nw), ca.MX.sym("p", n_par)
        lbw, ubw = ca.MX.sym("lbw", nw), ca.MX.sym("ubw", nw)
        lam_a0, lam_x0 = ca.MX.sym("lam_a0", ng), ca.MX.sym("lam_x0", nw)
        H, grad, A, G = self.rti_data(w_lin, par)
        sol = self._qp(
            h=H,
            g=grad,
            a=A,
            lba=ca.DM(self.ocp.lbg) - G,
            uba=ca.DM(self.ocp.ubg) - G,
            lbx=lbw - w_lin,
            ubx=ubw - w_lin,
            x0=ca.MX.zeros(nw),
            lam_a0=lam_a0,
            lam_x0=lam_x0,
        )
        return ca.Function(
            name,
            [w_lin, par, lbw, ubw, lam_a0, lam_x0],
            [w_lin + sol["x"], sol["lam_a"], sol["lam_x"]],
            ["w_lin", "p", "lbw", "ubw", "lam_a0", "lam_x0"],
            ["w", "lam_a", "lam_x"],
        )

    def _build_generated_step(self) -> None:
        """The RTI step in C (:class:`~mpc.nmpc.native.NativeRTI`): the stage QP data
        written straight into HPIPM's OCP QP, memory created once, compiled against
        the HPIPM and BLASFEO that CasADi ships."""
        self._native = NativeRTI(self.ocp, self.options)
        nx = self.ocp.nx
        #: the reference block of the C step's parameter array, (N + 1, nref), a view
        nref = self.ocp.nref
        self._par_ref = self._native.par[nx : nx + nref * (self.N + 1)].reshape(self.N + 1, nref)
        self.generated = True

    # ------------------------------------------------------------------ run
    def reset(self) -> None:
        """Forget the previous solution and winch state."""
        self._w = None
        self._lam = None
        self._theta = None
        self._u_prev = np.zeros(6)
        self._disturbance = np.zeros(5)
        self.disturbance_filter.reset()
        self._plan = None  # the running plan (its layout depends on `inner`)
        self._t_last = None
        self.stats: list[NMPCStats] = []

    @property
    def plan(self) -> np.ndarray | None:
        """The current stage-wise plan ``w = [z_0, u_0, s_0, ..., z_N]`` (scaled, see
        :class:`~mpc.nmpc.ocp.NMPCOcp`), a copy; None before the first sample."""
        return None if self._w is None else self._w.copy()

    def set_winch_state(self, theta) -> None:
        """Set the winch angles (5,) the next sample starts from (rad)."""
        self._theta = np.asarray(theta, dtype=float).reshape(5).copy()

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
        """Command at ``t`` from the measured plant state ``x`` (9,).

        ``disturbance`` (5, optional): the estimated ``d`` of
        :meth:`~cpppms_ocp.model.CpppmsModel.ode_disturbed` (N m, N m, N m, N; N),
        which an ``offset_free`` controller predicts with (low-passed by
        ``disturbance_filter`` at every call, held over the horizon, read at each
        sample); ``None``: zero. A controller without ``offset_free``
        ignores it (the paper-faithful study).

        ``inner="plan"``: re-solve every ``dt``; at every call, the plan's winch
        trajectory ``theta_k + v_k (t - t_k)`` and valve voltage, through the safety
        filter of :meth:`_plan_filter`.
        ``inner="none"``: one NMPC sample (the simulator holds it with its rate).
        ``inner="tension"``: re-solve every ``dt``; at every call, the pulley angles
        that give the planned tension (interpolated between the plan's stages 0 and 1)
        at the measured state, by the inverse cable law, and their rate.
        """
        if disturbance is not None and self.options.offset_free:
            d = check_vector("disturbance", disturbance, 5)
            self._disturbance = self.disturbance_filter(t, d)
        if self.options.inner == "none":
            return self._solve_step(t, x, reference)
        if self.options.inner == "plan":
            return self._step_plan(t, x, reference)
        x = self.model.check_x(x)
        t0 = time.perf_counter()
        if self._plan is None or t >= self._plan[0] + self.dt - 1e-9:
            cmd = self._solve_step(t, x, reference)
            N, nx, nu, ns, nst = self.ocp.layout
            T0 = self._tension_buf(self._w[:nx])[0]
            self._plan = (
                t,
                T0,
                cmd.tensions,
                cmd.U,
                float(x[8]),
                cmd.pressure_ref,
                cmd.status,
                cmd.solve_time,
            )
        t_k, T0, T1, U0, P0, P1, status, solve_time = self._plan
        frac = min(max((t - t_k) / self.dt, 0.0), 1.0)
        # the plan's tensions, projected on the bounds: the plant's tensions stay within
        # them up to the inner loop's own error even where a plan overshoots them
        p = self.model.params
        margin = self.options.tension_margin
        T_cmd = np.clip(T0 + frac * (T1 - T0), p.f_min + margin, p.f_max - margin)
        P_plan = float(np.clip(P0 + frac * (P1 - P0), p.P_min, p.P_max))
        theta, dtheta, U = self._inner(x, T_cmd, U0, P_plan)
        U = float(U[0])
        self._theta = theta  # the winch state the next solve starts from
        return ControlCommand(
            theta=theta,
            dtheta=dtheta,
            U=U,
            w=np.full(4, np.nan),
            pressure_ref=P1,
            tensions=T_cmd,
            status=status,
            solve_time=solve_time if frac == 0.0 else time.perf_counter() - t0,
            diagnostics={"solved": np.array([1.0 if frac == 0.0 else 0.0])},
        )

    def _step_plan(self, t: float, x, reference) -> ControlCommand:
        x = self.model.check_x(x)
        t0 = time.perf_counter()
        if self._plan is None or t >= self._plan[0] + self.dt - 1e-9:
            if self._plan is not None:  # the winch state now, from the running plan
                t_k, theta_k, v_k, U_k = self._plan[:4]
                self._theta = self._filter(x, theta_k + v_k * (t - t_k), v_k, U_k, 0.0)[0]
            cmd = self._solve_step(t, x, reference)
            self._plan = (t, cmd.theta, cmd.dtheta, cmd.U, cmd.pressure_ref, cmd.status)
            self._plan_cmd = cmd
        t_k, theta_k, v_k, U_k, P_ref, status = self._plan
        # the control interval, from the calls (the first interval: none assumed)
        delta = t - self._t_last if self._t_last is not None and t > self._t_last else 0.0
        self._t_last = t
        theta, dtheta, U, T = self._filter(x, theta_k + v_k * (t - t_k), v_k, U_k, delta)
        solved = t == t_k
        return ControlCommand(
            theta=theta,
            dtheta=dtheta,
            U=float(U[0]),
            w=np.full(4, np.nan),
            pressure_ref=P_ref,
            tensions=T,
            status=status,
            solve_time=self._plan_cmd.solve_time if solved else time.perf_counter() - t0,
            diagnostics={"solved": np.array([1.0 if solved else 0.0])},
        )

    def _solve_native(self, t0: float, t: float, x: np.ndarray, reference) -> ControlCommand:
        """:meth:`_solve_step` of the C step after the first sample: the shift and the
        parameters written into its input arrays in place, one call, one evaluation of
        the report (:attr:`~mpc.nmpc.ocp.NMPCOcp.report_fn`)."""
        nat, ocp = self._native, self.ocp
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
            self._par_ref[:, 8:13] = self._disturbance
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
        status, message = _hpipm_status(code)
        iters = max(iters, 1)
        # the plan is the C step's output array itself: the next shift reads it before
        # the next step overwrites it (the plan property returns copies)
        w_new = self._w = nat.w
        theta, dtheta, U = self._theta, w_new[nx : nx + 5].copy(), float(w_new[nx + 5])
        self._theta = theta + self.dt * dtheta  # the winch state at the next sample
        if self.options.inner == "tension":
            self._theta = theta
        self._u_prev = w_new[nx : nx + nu].copy()
        rep = nat.report
        viol_T, viol_P, P1 = float(rep[0]), float(rep[1]), float(rep[7])
        return self._report(
            t0, theta, dtheta, U, P1, rep[2:7].copy(), iters=iters, status=status,
            message=message, viol_T=viol_T, viol_P=viol_P, command_status=status,
        )  # fmt: skip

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
        tensions = self._tension_buf(self._w[nst : nst + nx])[0]
        return self._report(
            t0, theta, dtheta, float(u0[5]), P_ref, tensions, iters=iters,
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

    def _solve_step(self, t: float, x, reference) -> ControlCommand:
        """One NMPC sample at ``t`` from the measured plant state ``x`` (9,)."""
        t0 = time.perf_counter()
        x = self.model.check_x(x)
        if self._native is not None and self._w is not None and self._theta is not None:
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
        solve = self._rti if self.mode == "rti" else self._ipopt
        w_new, iters, status, message, usable = solve(w_lin, par, lbw, ubw)
        self._w = w_new
        u0 = w_new[nx : nx + nu]
        theta, dtheta, U = self._theta.copy(), u0[:5].copy(), float(u0[5])
        self._theta = self._theta + dtheta * self.dt  # the winch state at the next sample
        if self.options.inner == "tension":
            self._theta = theta  # the cascade's inner loop sets the winch state
        self._u_prev = u0.copy()
        pred = self._viol(w_new)[0].reshape(N, 6)  # T (N), P (Pa) per stage
        p = self.model.params
        T_pred, P_pred = pred[:, :5], pred[:, 5]
        viol_T = max(0.0, float(np.max(p.f_min - T_pred)), float(np.max(T_pred - p.f_max)))
        viol_P = max(0.0, float(np.max(p.P_min - P_pred)), float(np.max(P_pred - p.P_max)))
        # an RTI step is usable even when its QP stopped at the iteration limit: it is
        # applied, and the command reports the QP's status (ITERATION_LIMIT, or
        # SOLVER_FAILED for HPIPM's min_step/nan with a finite step); a non-finite
        # step is not used
        ok = bool(np.all(np.isfinite(w_new))) and usable
        P_ref = float(np.clip(w_new[nst + 8] * self.ocp.scale[8], p.P_min, p.P_max))
        return self._report(
            t0, theta, dtheta, U, P_ref, self._tension_buf(w_new[nst : nst + nx])[0],
            iters=iters, status=status, message=message, viol_T=viol_T, viol_P=viol_P,
            command_status=status if ok else Status.SOLVER_FAILED,
        )  # fmt: skip

    def _rti(self, w_lin, par, lbw, ubw):
        if self._native is not None:  # the step in C: data and HPIPM in one call
            w_new = self._native.step(w_lin, par)
            code, iters = self._native.status, self._native.iterations
            if code < 0:
                return w_lin, 0, Status.SOLVER_FAILED, "evaluation error in the C step", False
            if not np.all(np.isfinite(w_new)):
                return w_lin, max(iters, 0), Status.SOLVER_FAILED, "qp_failed", False
            return (w_new, max(iters, 1), *_hpipm_status(code), True)
        # H and A stay CasADi matrices from the data Function to the QP solver: building
        # them from numpy would cost about 50 ns per nonzero
        H, grad, A, G = self._data(w_lin, par)
        Gv = np.array(G.full()).ravel()
        lam_a, lam_x = self._lam if self._lam else (0.0, 0.0)
        sol = self._qp(
            h=H,
            g=grad,
            a=A,
            lba=self.ocp.lbg - Gv,
            uba=self.ocp.ubg - Gv,
            lbx=lbw - w_lin,
            ubx=ubw - w_lin,
            x0=0.0,
            lam_a0=lam_a,
            lam_x0=lam_x,
        )
        st = self._qp.stats()
        dw = np.array(sol["x"].full()).ravel()
        if not np.all(np.isfinite(dw)):
            return w_lin, 0, Status.SOLVER_FAILED, "qp_failed", False
        self._lam = (sol["lam_a"], sol["lam_x"])
        iters = int(st.get("iter_count", 0) or 0)
        code = st.get("return_status", "qp_failed")
        if st.get("success", False):
            status, message = Status.OPTIMAL, "optimal"
        elif self.options.qp_solver == "hpipm":
            status, message = _hpipm_status(code)
        else:
            status, message = Status.SOLVER_FAILED, str(code)
        return w_lin + dw, max(iters, 1), status, message, True

    def _ipopt(self, w_lin, par, lbw, ubw):
        args = dict(x0=w_lin, p=par, lbx=lbw, ubx=ubw, lbg=self.ocp.lbg, ubg=self.ocp.ubg)
        if self._lam is not None:
            args.update(lam_g0=self._lam[0], lam_x0=self._lam[1])
        sol = self._nlp(**args)
        st = self._nlp.stats()
        self._lam = (sol["lam_g"], sol["lam_x"])
        message = str(st.get("return_status", ""))
        if st.get("success", False):
            status = Status.OPTIMAL
        elif message == "Maximum_Iterations_Exceeded":
            status = Status.ITERATION_LIMIT
        else:
            status = Status.SOLVER_FAILED
        iters = int(st.get("iter_count", 0))
        return np.array(sol["x"].full()).ravel(), iters, status, message, True

    def describe(self) -> dict[str, Any]:
        """Options (for logs and reports)."""
        o = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.options.to_dict().items()}
        return {"controller": "nmpc", **o}
