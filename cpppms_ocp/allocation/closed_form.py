"""``method="closed-form"``: the improved closed-form force distribution (Pott et al.,
"A fast algorithm for force distribution of cable-driven parallel robots", 2009),
generalized to the pressure and to weights.

From the weighted minimum-norm correction of the mean allocation,
``y = 1 + W^-1 A^T (A W^-1 A^T)^-1 (b - A 1)``, the most violated bound is fixed at
that bound, its column moved to the right-hand side, and the reduced system solved
again, until every actuator is in its bounds or the free ones no longer span the
demand (more than ``6 - 4 = 2`` fixed). Without an active bound the result is the
allocation QP's optimum; with one it is a feasible, not always optimal, allocation;
it may fail where the QP has a solution (``tests/test_allocation_nlp.py`` checks it
against the QP it approximates).
"""

from __future__ import annotations

import numpy as np

from .base import AllocationBackend, Attempt

__all__ = ["ClosedFormBackend"]


class ClosedFormBackend(AllocationBackend):
    """The improved closed-form method (module docstring).

    Parameters
    ----------
    problem : AllocationProblem
        The problem.
    options : object
        Tolerance (``tol``).
    """

    method = "closed-form"

    def solve(self, q, dq, w) -> Attempt:
        """At most two fixing passes of the weighted minimum-norm correction."""
        prob = self.problem
        A, b = prob.constraints_numeric(q, w)
        lo, hi, wts = prob.y_lo, prob.y_hi, prob.weights
        tol = self.options.tol
        y = np.ones(6)
        free = np.ones(6, dtype=bool)
        detail = "improved closed form: no admissible allocation once 2 bounds are fixed"
        ok = False
        for _ in range(3):
            Af = A[:, free]
            Winv = 1.0 / wts[free]
            rhs = b - A[:, ~free] @ y[~free]
            K = (Af * Winv) @ Af.T
            try:
                lam = np.linalg.solve(K, rhs - Af @ np.ones(free.sum()))
            except np.linalg.LinAlgError:
                detail = "improved closed form: the free actuators do not span the demand"
                break
            y[free] = 1.0 + Winv * (Af.T @ lam)
            below, above = lo - y, y - hi
            violation = np.where(free, np.maximum(below, above), -np.inf)
            worst = int(np.argmax(violation))
            if violation[worst] <= tol:
                ok = True
                break
            if free.sum() <= 4:
                break
            y[worst] = lo[worst] if below[worst] > above[worst] else hi[worst]
            free[worst] = False
        out = prob.recover_numeric(q, dq, w, np.clip(y, lo, hi) if not ok else y)
        return Attempt(out, y if ok else np.clip(y, lo, hi), 1, ok, "" if ok else detail)
