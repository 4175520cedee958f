"""``method="realtime"``: exact active-set enumeration in closed form.

Every face of the box with at most two active bounds on the 2-D null space of A
gives a closed-form candidate; the cheapest feasible one is optimal
(:func:`~cpppms_ocp.allocation.kernels.closed_form_qp`). A fixed-size graph of
CasADi operations, no iterations, code-generable and compiled when a C compiler is
found. Infeasible demands fall back to DAQP's least-violation QP.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..compiled import BufferedFunction, compile_function, have_compiler
from .base import AllocationBackend, Attempt
from .kernels import (
    closed_form_qp_function,
    iterations_of,
    least_violation_conic,
    solve_least_violation,
)
from .problem import RECOVERY

__all__ = ["REALTIME", "RealtimeBackend"]

#: Packed output of the realtime Function: the recovery, the scaled solution, the
#: found flag, the cost and the residual norm.
REALTIME = RECOVERY.extend([("y", 6), ("found", 1), ("cost", 1), ("norm", 1)])


class RealtimeBackend(AllocationBackend):
    """The closed-form allocation (see the module docstring).

    Parameters
    ----------
    problem : AllocationProblem
        The problem.
    options : RealtimeOptions
        Tolerance, fallback iteration limit, compilation.
    """

    method = "realtime"

    def __init__(self, problem, options):
        super().__init__(problem, options)
        prob = problem
        A, b = prob.sym["A"], prob.sym["b"]
        q, dq, w = prob.sym["q"], prob.sym["dq"], prob.sym["w"]
        # the constraints, the closed form (stopping early where the unconstrained
        # minimiser is admissible) and the recovery, composed as one Function
        y, found = ca.SX.sym("y", 6), ca.SX.sym("found")
        rec = prob.recovery(q, dq, w, y)
        packed = ca.cse(
            ca.vertcat(rec, y, found, prob.cost_expr(y), ca.norm_2(rec[RECOVERY.residual]))
        )
        pre = ca.Function("allocate_constraints", [q, w], [A, b])
        post = ca.Function("allocate_recovery", [q, dq, w, y, found], [packed])
        qp = closed_form_qp_function(
            prob.weights, prob.y_lo, prob.y_hi, options.tol, "allocate_closed_form"
        )
        qm, dqm, wm = ca.MX.sym("q", 4), ca.MX.sym("dq", 4), ca.MX.sym("w", 4)
        ym, fm = qp(*pre(qm, wm))
        self.function = ca.Function(
            "allocate_realtime",
            [qm, dqm, wm],
            [post(qm, dqm, wm, ym, fm)],
            ["q", "dq", "w"],
            ["out"],
        )
        compile_ = have_compiler() if options.compile is None else options.compile
        self.compiled = bool(compile_)
        self._rt = BufferedFunction(compile_function(self.function) if compile_ else self.function)
        # least-violation fallback (rare): DAQP, an exact dual active-set method with a
        # bounded iteration count (qrqp reports success on wrong answers here)
        self._lv = least_violation_conic("daqp", {"daqp": {"iter_limit": options.max_iter}})

    def solve(self, q, dq, w) -> Attempt:
        """Closed form; the least-violation QP when no candidate is feasible."""
        packed = self._rt(q, dq, w)[0]
        if packed[REALTIME.found] > 0.5:
            return Attempt(packed, packed[REALTIME.y], 1, True, "optimal")
        A, b = self.problem.constraints_numeric(q, w)
        y = np.array(
            solve_least_violation(self._lv, ca.DM(A), ca.DM(b), self.problem).full()
        ).ravel()
        stats = self._lv.stats()
        ok = bool(stats.get("success", False))
        out = self.problem.recover_numeric(q, dq, w, y)
        detail = "infeasible" if ok else "daqp: " + str(stats.get("return_status", ""))
        return Attempt(out, y, 1 + iterations_of(stats), ok, detail)
