"""The solvers of one NMPC sample, behind one interface (:class:`SampleSolver`):

- :class:`QPSolver`: the real-time iteration, one Gauss-Newton QP per sample through
  CasADi's ``conic`` (HPIPM on the OCP structure, OSQP, qpOASES or qrqp), the QP data
  from :attr:`~mpc.nmpc.ocp.NMPCOcp.rti_data` (compiled when a compiler is found);
- :class:`NativeRTISolver`: the same iteration as generated C on HPIPM's OCP QP
  (:class:`~mpc.nmpc.native.NativeRTI`): the QP data and the QP in one call;
- :class:`IpoptSolver`: the sample's NLP (:meth:`~mpc.nmpc.ocp.NMPCOcp.nlp`) to
  convergence with IPOPT, warm-started from the shifted plan and its multipliers;
- :class:`SQPSolver`: the same NLP to convergence by a sequential QP (the RTI's
  Gauss-Newton QP through HPIPM, its gradient corrected by the exact adjoint of the
  constraints, so that its fixed point is the NLP's KKT point), warm-started from
  the shifted plan and multipliers: the converged NMPC in milliseconds.

Each returns a :class:`SampleSolve`: the new plan, the iterations, a
:class:`~cpppms_ocp.results.Status` with the solver's own word, and whether the step
may be applied.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from cpppms_ocp import interrupts
from cpppms_ocp.codegen import HPIPM_STATUS
from cpppms_ocp.compiled import compile_function, quiet_stdout
from cpppms_ocp.qplibs import casadi_blasfeo
from cpppms_ocp.results import Status, acceptable_reason, acceptable_stop, converged

from .native import NativeRTI
from .ocp import NMPCOcp
from .options import NMPCOptions

__all__ = [
    "IpoptSolver",
    "NativeRTISolver",
    "QPSolver",
    "SQPSolver",
    "SampleSolve",
    "SampleSolver",
    "hpipm_status",
    "make_solver",
]


@dataclass(frozen=True)
class SampleSolve:
    """One sample's solve.

    Attributes
    ----------
    w : ndarray
        The new stage-wise plan (the linearisation point when not ``usable``).
    iterations : int
        QP or NLP iterations.
    status : Status
        OPTIMAL, ITERATION_LIMIT or SOLVER_FAILED.
    message : str
        The solver's own status (e.g. HPIPM's ``"max_iter"``, IPOPT's return status).
    usable : bool
        The step may be applied (a finite step, also at an iteration limit).
    """

    w: np.ndarray
    iterations: int
    status: Status
    message: str
    usable: bool


def hpipm_status(code: int) -> tuple[Status, str]:
    """HPIPM's return code as a Status and its name.

    Parameters
    ----------
    code : int
        HPIPM's status (0 optimal, 1 max_iter, 2 min_step, 3 nan).

    Returns
    -------
    (Status, str)
    """
    message = HPIPM_STATUS.get(code, f"hpipm status {code}")
    if code == 0:
        return Status.OPTIMAL, message
    if code == 1:
        return Status.ITERATION_LIMIT, message
    return Status.SOLVER_FAILED, message


class SampleSolver:
    """Interface of a sample's solver: :meth:`solve` from a linearisation point and
    the sample's parameters and bounds; :meth:`reset` forgets warm-start data."""

    def reset(self) -> None:
        """Forget the multipliers of the last solve."""

    def solve(self, w_lin, par, lbw, ubw) -> SampleSolve:
        """The sample's new plan (see :class:`SampleSolve`)."""
        raise NotImplementedError


class QPSolver(SampleSolver):
    """The RTI's QP through CasADi's ``conic`` (module docstring).

    Parameters
    ----------
    ocp : NMPCOcp
        The OCP.
    options : NMPCOptions
        ``qp_solver`` and the QP options.
    compiled : bool
        Compile the QP data Function.
    """

    def __init__(self, ocp: NMPCOcp, options: NMPCOptions, compiled: bool):
        self.ocp, self.options = ocp, options
        self._data = compile_function(ocp.rti_data) if compiled else ocp.rti_data
        with quiet_stdout():
            self._qp = ca.conic(
                "nmpc_qp",
                options.qp_solver,
                {"h": ocp.H_sparsity, "a": ocp.A_sparsity},
                self._qp_options(),
            )
        self.reset()

    def _qp_options(self) -> dict[str, Any]:
        backend, o = self.options.qp_solver, self.options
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
            qp_opts["hpipm"] = {
                "iter_max": o.qp_iter_max,
                "mode": o.qp_mode,
                "res_g_max": o.qp_tol_stat,
                "res_b_max": o.qp_tol_eq,
                "res_d_max": o.qp_tol_ineq,
                "res_m_max": o.qp_tol_comp,
            }
        return qp_opts

    def reset(self) -> None:
        self._lam = None

    def solve(self, w_lin, par, lbw, ubw) -> SampleSolve:
        # H and A stay CasADi matrices from the data Function to the QP solver: building
        # them from numpy would cost about 50 ns per nonzero
        H, grad, A, G = interrupts.call(self._data, w_lin, par)
        Gv = np.array(G.full()).ravel()
        lam_a, lam_x = self._lam if self._lam else (0.0, 0.0)
        sol = interrupts.call(
            self._qp,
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
            return SampleSolve(w_lin, 0, Status.SOLVER_FAILED, "qp_failed", False)
        self._lam = (sol["lam_a"], sol["lam_x"])
        iters = int(st.get("iter_count", 0) or 0)
        code = st.get("return_status", "qp_failed")
        if st.get("success", False):
            status, message = Status.OPTIMAL, "optimal"
        elif self.options.qp_solver == "hpipm":
            status, message = hpipm_status(code)
        else:
            status, message = Status.SOLVER_FAILED, str(code)
        return SampleSolve(w_lin + dw, max(iters, 1), status, message, True)


class NativeRTISolver(SampleSolver):
    """The RTI step in C (module docstring); :attr:`native` is its
    :class:`~mpc.nmpc.native.NativeRTI` (input arrays written in place by the
    controller's fast path).

    Parameters
    ----------
    ocp : NMPCOcp
        The OCP.
    options : NMPCOptions
        The QP options (``qp_*``).
    """

    def __init__(self, ocp: NMPCOcp, options: NMPCOptions):
        self.native = NativeRTI(ocp, options)

    def solve(self, w_lin, par, lbw, ubw) -> SampleSolve:
        # the bounds are the OCP's own, compiled into the step (the initial state is
        # eliminated: it is the first block of w_lin and par)
        w_new = interrupts.call(self.native.step, w_lin, par)
        return self.outcome(w_lin, w_new)

    def outcome(self, w_lin, w_new) -> SampleSolve:
        """The :class:`SampleSolve` of the native step that produced ``w_new``."""
        code, iters = self.native.status, self.native.iterations
        if code < 0:
            message = "evaluation error in the C step"
            return SampleSolve(w_lin, 0, Status.SOLVER_FAILED, message, False)
        if code == 3 or not np.all(np.isfinite(w_new)):
            return SampleSolve(w_lin, max(iters, 0), Status.SOLVER_FAILED, "qp_failed", False)
        return SampleSolve(w_new, max(iters, 1), *hpipm_status(code), True)


class IpoptSolver(SampleSolver):
    """The sample's NLP to convergence with IPOPT (module docstring).

    Parameters
    ----------
    ocp : NMPCOcp
        The OCP.
    options : NMPCOptions
        ``max_iter``, ``hessian``, ``expand_nlp``.
    """

    def __init__(self, ocp: NMPCOcp, options: NMPCOptions):
        self.ocp = ocp
        self._tol = options.nlp_tol
        ipopt = {
            "print_level": 0,
            "sb": "yes",
            "max_iter": options.max_iter,
            "tol": options.nlp_tol,
            # exact Hessian: 5-8 iterations per sample; limited-memory needed 200 and
            # more on the same samples. Through the mapped stage Functions (MX) by
            # default: expanding the whole NLP to SX is about 2x faster per iteration
            # but its Hessian takes about 0.4 GB and 3 s to build per stage
            # (15.5 GB at N = 40), see options.expand_nlp
            "hessian_approximation": options.hessian,
            "warm_start_init_point": "yes",
            "mu_init": 1e-4,
            "warm_start_bound_push": 1e-6,
            "warm_start_mult_bound_push": 1e-6,
            "acceptable_iter": 0,  # converged to nlp_tol, or not (no looser stop)
        }
        self._nlp = ca.nlpsol(
            "nmpc_nlp",
            "ipopt",
            ocp.nlp(),
            {"ipopt": ipopt, "expand": options.expand_nlp, "print_time": False,
             "error_on_fail": False},
        )  # fmt: skip
        self.reset()

    def reset(self) -> None:
        self._lam = None

    def solve(self, w_lin, par, lbw, ubw) -> SampleSolve:
        ocp = self.ocp
        args = dict(x0=w_lin, p=par, lbx=lbw, ubx=ubw, lbg=ocp.lbg, ubg=ocp.ubg)
        if self._lam is not None:
            args.update(lam_g0=self._lam[0], lam_x0=self._lam[1])
        sol = interrupts.call(self._nlp, **args)  # Ctrl-C kept through IPOPT
        st = self._nlp.stats()
        self._lam = (sol["lam_g"], sol["lam_x"])
        message = str(st.get("return_status", ""))
        if converged(st):
            status = Status.OPTIMAL
        elif acceptable_stop(st):
            status = Status.SOLVER_FAILED
            message = acceptable_reason(st, "IPOPT", self._tol, "nlp_tol")
        elif message == "Maximum_Iterations_Exceeded":
            status = Status.ITERATION_LIMIT
        else:
            status = Status.SOLVER_FAILED
        w = np.array(sol["x"].full()).ravel()
        return SampleSolve(w, int(st.get("iter_count", 0)), status, message, True)


class SQPSolver(SampleSolver):
    """The sample's NLP to convergence by adjoint-corrected Gauss-Newton SQP.

    Each iteration solves the RTI's QP (Gauss-Newton Hessian, the stage
    sensitivities with the Jacobian frozen over the stage, HPIPM on the OCP
    structure) at the current plan, with the gradient ``g + (J' - A') lam``: ``J' lam``
    the exact adjoint of the constraints (one reverse sweep) and ``A' lam`` the QP's
    own, at the multipliers ``lam`` of the last QP. At a fixed point (step zero) the
    NLP's KKT conditions hold exactly, whatever the Hessian and ``A`` approximate
    (an inexact-Jacobian SQP with adjoint correction, Bock et al. 2007), so it
    converges to IPOPT's solution. It stops when the step's largest entry (scaled
    variables) is below ``sqp_tol``, or at ``max_iter`` iterations.

    Parameters
    ----------
    ocp : NMPCOcp
        The OCP.
    options : NMPCOptions
        ``sqp_tol``, ``max_iter`` and the QP's ``sqp_qp_tol``.
    compiled : bool
        Compile the QP data Function.
    """

    def __init__(self, ocp: NMPCOcp, options: NMPCOptions, compiled: bool):
        self.ocp, self.options = ocp, options
        data = ocp.sqp_data()
        data = compile_function(data, flags=("-O3", "-march=native")) if compiled else data
        self._step_map = compile_function(ocp.step_map) if compiled else ocp.step_map
        tol = options.sqp_qp_tol
        #: CasADi's HPIPM plugin on the optimised BLASFEO when it is set up (the first
        #: of CasADi's BLASFEO users in the process decides; docs/qp-libraries.md)
        self.blasfeo = casadi_blasfeo()
        qp_opts: dict[str, Any] = {"error_on_fail": False, **ocp.hpipm_structure()}
        qp_opts["hpipm"] = {
            "iter_max": 25, "mode": "speed", "res_g_max": tol, "res_b_max": tol,
            "res_d_max": tol, "res_m_max": tol,
        }  # fmt: skip
        with quiet_stdout():
            qp = ca.conic(
                "nmpc_sqp_qp", "hpipm", {"h": ocp.H_sparsity, "a": ocp.A_sparsity}, qp_opts
            )
        # one iteration in one call (the QP data stay CasADi matrices between the two):
        # (w, p, lam, lam_x, lbw, ubw) -> (dw, lam, lam_x); the QP's stats are the call's
        w, par = ca.MX.sym("w", ocp.nw), ca.MX.sym("p", ocp.n_par)
        lam, lam_x = ca.MX.sym("lam", len(ocp.lbg)), ca.MX.sym("lam_x", ocp.nw)
        lbw, ubw = ca.MX.sym("lbw", ocp.nw), ca.MX.sym("ubw", ocp.nw)
        H, grad, A, G = data(w, par, lam)
        sol = qp(
            h=H, g=grad, a=A, lba=ocp.lbg - G, uba=ocp.ubg - G, lbx=lbw - w, ubx=ubw - w,
            lam_a0=lam, lam_x0=lam_x,
        )  # fmt: skip
        self._iterate = ca.Function(
            "nmpc_sqp_iteration", [w, par, lam, lam_x, lbw, ubw],
            [sol["x"], sol["lam_a"], sol["lam_x"]],
            ["w", "p", "lam", "lam_x", "lbw", "ubw"], ["dw", "lam_next", "lam_x_next"],
        )  # fmt: skip
        self._rows_per_stage = ocp.nx + 12
        self.reset()

    def reset(self) -> None:
        self._lam = None
        self.last_iterations = self.last_qp_iterations = 0

    def _shifted(self, lam: np.ndarray) -> np.ndarray:
        """Multipliers of the last sample shifted by one stage (the last repeated)."""
        r = self._rows_per_stage
        out = lam.copy()
        out[:-r] = lam[r:]
        return out

    def solve(self, w_lin, par, lbw, ubw) -> SampleSolve:
        o, ocp = self.options, self.ocp
        ng = len(ocp.lbg)
        lam_g = np.zeros(ng) if self._lam is None else self._shifted(self._lam[0])
        lam_x = np.zeros(ocp.nw) if self._lam is None else self._lam[1]
        w = np.array(w_lin, dtype=float)
        # the shifted plan's new last state: the prediction from the stage before it
        N, nx, nu, ns, nst = ocp.layout
        last = (N - 1) * nst
        z_end = self._step_map(w[last : last + nx], w[last + nx : last + nx + nu])
        w[N * nst :] = np.array(z_end.full() if hasattr(z_end, "full") else z_end).ravel()
        status, message, it, qp_iters = Status.ITERATION_LIMIT, "max_iter", 0, 0
        for it in range(1, o.max_iter + 1):
            dw, lam_new, lam_x_new = interrupts.call(self._iterate, w, par, lam_g, lam_x, lbw, ubw)
            st = self._iterate.stats()
            qp_iters += int(st.get("iter_count", 0) or 0)
            dw = np.array(dw.full()).ravel()
            if not np.all(np.isfinite(dw)):
                self._lam = None
                return SampleSolve(w, it, Status.SOLVER_FAILED, "qp_failed", False)
            if not st.get("success", False):
                qp_status, qp_message = hpipm_status(st.get("return_status", -1))
                if qp_status is Status.SOLVER_FAILED:
                    self._lam = None
                    return SampleSolve(w, it, qp_status, f"qp: {qp_message}", False)
            w = w + dw
            lam_g = np.array(lam_new.full()).ravel()
            lam_x = np.array(lam_x_new.full()).ravel()
            if np.max(np.abs(dw)) <= o.sqp_tol:
                status, message = Status.OPTIMAL, "optimal"
                break
        self._lam = (lam_g, lam_x)
        self.last_iterations = it
        self.last_qp_iterations = qp_iters
        return SampleSolve(w, it, status, message, True)


def make_solver(ocp: NMPCOcp, options: NMPCOptions, compiled: bool) -> SampleSolver:
    """The solver ``options`` ask for: IPOPT (``mode="ipopt"``), the C step (RTI
    with HPIPM, a compiler and ``generated_step``), or the QP through ``conic``.

    Parameters
    ----------
    ocp : NMPCOcp
        The OCP.
    options : NMPCOptions
        The controller's options.
    compiled : bool
        A compiler is used.

    Returns
    -------
    SampleSolver
    """
    if options.mode == "ipopt":
        return IpoptSolver(ocp, options)
    if options.mode == "sqp":
        return SQPSolver(ocp, options, compiled)
    if compiled and options.qp_solver == "hpipm" and options.generated_step:
        return NativeRTISolver(ocp, options)
    return QPSolver(ocp, options, compiled)
