"""The classic closed-form family: ``method="closed-form"`` and ``"barycenter"``.

``"closed-form"``: the improved closed-form force distribution (Pott et al.,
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

__all__ = ["BarycenterBackend", "ClosedFormBackend"]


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


_I, _J = np.triu_indices(12, k=1)  # the 66 pairs of the 12 bound lines


class BarycenterBackend(AllocationBackend):
    """``method="barycenter"``: the barycentric force distribution (Mikelsons et al.,
    "A real-time capable force calculation algorithm for redundant tendon-based
    parallel manipulators", 2008), for the two-dimensional null space of this
    platform.

    The admissible allocations ``y = y_p + N z`` (N a basis of the null space of A,
    ``lo <= y <= hi``) form a convex polygon in z. Its vertices are the feasible
    intersections of pairs of bound lines; the allocation is their mean, a point far
    from every bound without an optimisation. It approximates the LP of the largest
    margin (``objective="margin"``): the mean of the vertices lies inside the
    polygon, with a margin between 0 and the LP's. Infeasible demands get the
    least-violation allocation (DAQP), as the realtime method does.

    Parameters
    ----------
    problem : AllocationProblem
        The problem.
    options : object
        Tolerance (``tol``).
    """

    method = "barycenter"

    def __init__(self, problem, options):
        super().__init__(problem, options)
        from .kernels import least_violation_conic

        self._lv = least_violation_conic("daqp")

    def solve(self, q, dq, w) -> Attempt:
        """The mean of the feasible polygon's vertices."""
        import casadi as ca

        from .kernels import iterations_of, solve_least_violation

        prob = self.problem
        A, b = prob.constraints_numeric(q, w)
        lo, hi = prob.y_lo, prob.y_hi
        y_p = np.linalg.lstsq(A, b, rcond=None)[0]
        N = np.linalg.svd(A)[2][4:].T  # (6, 2) basis of the null space
        # half-planes N z >= lo - y_p and N z <= hi - y_p, as rows G z <= h
        G = np.vstack([-N, N])
        h = np.r_[y_p - lo, hi - y_p]
        # every pair of bound lines at once (Cramer's rule), the feasible crossings
        g1, g2, h1, h2 = G[_I], G[_J], h[_I], h[_J]
        det = g1[:, 0] * g2[:, 1] - g1[:, 1] * g2[:, 0]
        ok = np.abs(det) > 1e-12
        safe = np.where(ok, det, 1.0)
        z = np.column_stack(
            [(h1 * g2[:, 1] - g1[:, 1] * h2) / safe, (g1[:, 0] * h2 - h1 * g2[:, 0]) / safe]
        )
        inside = ok & np.all(z @ G.T <= h + 1e-9, axis=1)
        if inside.any():
            y = y_p + N @ z[inside].mean(axis=0)
            out = prob.recover_numeric(q, dq, w, y)
            return Attempt(out, y, 1, True, "")
        y = np.array(solve_least_violation(self._lv, ca.DM(A), ca.DM(b), prob).full()).ravel()
        ok = bool(self._lv.stats().get("success", False))
        out = prob.recover_numeric(q, dq, w, y)
        iterations = 1 + iterations_of(self._lv.stats())
        return Attempt(out, y, iterations, ok, "infeasible" if ok else "daqp")
