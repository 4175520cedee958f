"""The classic closed-form family: ``method="closed-form"``, ``"puncture"`` and
``"barycenter"``.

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

``"puncture"``: the puncture method (Mueller, Reichert and Bruckmann, "Analysis of a
real-time capable cable force computation method", 2015). The weighted minimum-norm
allocation ``y0 = W^-1 A^T (A W^-1 A^T)^-1 b`` (the smallest tensions and pressure)
is returned when it is admissible; otherwise the segment from ``y0`` to the improved
closed form's admissible allocation is followed to the point where it enters the
admissible set (where it "punctures" the polytope of admissible allocations). That
point is admissible, balances the demand, and approximates the minimum-norm QP
``min 1/2 sum w_i y_i^2`` under the same bounds.
"""

from __future__ import annotations

import numpy as np

from .base import AllocationBackend, Attempt

__all__ = ["BarycenterBackend", "ClosedFormBackend", "PunctureBackend"]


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
        y, ok, detail = improved_closed_form(
            A, b, prob.y_lo, prob.y_hi, prob.weights, self.options.tol
        )
        out = prob.recover_numeric(q, dq, w, y)
        return Attempt(out, y, 1, ok, "" if ok else detail)


def improved_closed_form(A, b, lo, hi, weights, tol):
    """The improved closed form (module docstring) on scaled variables.

    Parameters
    ----------
    A : ndarray (4, 6)
        Scaled structure matrix.
    b : ndarray (4,)
        Scaled demand.
    lo, hi : ndarray (6,)
        Scaled bounds.
    weights : ndarray (6,)
        Positive weights ``w_i`` of ``1/2 sum w_i (y_i - 1)^2``.
    tol : float
        Bound tolerance (scaled).

    Returns
    -------
    y : ndarray (6,)
        The allocation (clipped to the bounds when it failed).
    ok : bool
        Every actuator within its bounds.
    detail : str
        Why it failed ("" on success).
    """
    y = np.ones(6)
    free = np.ones(6, dtype=bool)
    detail = "improved closed form: no admissible allocation once 2 bounds are fixed"
    for _ in range(3):
        Af = A[:, free]
        Winv = 1.0 / weights[free]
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
            return y, True, ""
        if free.sum() <= 4:
            break
        y[worst] = lo[worst] if below[worst] > above[worst] else hi[worst]
        free[worst] = False
    return np.clip(y, lo, hi), False, detail


def puncture(y0, y_in, lo, hi):
    """The first admissible point of the segment from ``y0`` to ``y_in``.

    Parameters
    ----------
    y0 : ndarray (6,)
        The start (the minimum-norm allocation), possibly outside the bounds.
    y_in : ndarray (6,)
        An admissible end point (``lo <= y_in <= hi``).
    lo, hi : ndarray (6,)
        The bounds.

    Returns
    -------
    y : ndarray (6,)
        ``y0 + s (y_in - y0)`` with the smallest ``s`` in [0, 1] inside the bounds
        (the box is convex and ``y_in`` inside it, so every later point is too).
    s : float
        That ``s``.
    """
    d = y_in - y0
    with np.errstate(divide="ignore", invalid="ignore"):
        s_lo = np.where(y0 < lo, (lo - y0) / d, 0.0)
        s_hi = np.where(y0 > hi, (hi - y0) / d, 0.0)
    s = float(np.clip(max(s_lo.max(), s_hi.max()), 0.0, 1.0))
    return np.clip(y0 + s * d, lo, hi), s


class PunctureBackend(AllocationBackend):
    """``method="puncture"``: the puncture method (module docstring).

    Parameters
    ----------
    problem : AllocationProblem
        The problem.
    options : object
        Tolerance (``tol``).
    """

    method = "puncture"

    def solve(self, q, dq, w) -> Attempt:
        """The minimum-norm allocation, or where its segment to the improved closed
        form enters the bounds."""
        prob = self.problem
        A, b = prob.constraints_numeric(q, w)
        lo, hi, wts, tol = prob.y_lo, prob.y_hi, prob.weights, self.options.tol
        AW = A / wts
        try:
            y0 = AW.T @ np.linalg.solve(AW @ A.T, b)
        except np.linalg.LinAlgError:
            y0 = np.full(6, np.nan)
        if np.all(np.isfinite(y0)) and np.all(y0 >= lo - tol) and np.all(y0 <= hi + tol):
            y, ok, detail = y0, True, ""
        else:
            y_in, ok, detail = improved_closed_form(A, b, lo, hi, wts, tol)
            if ok and np.all(np.isfinite(y0)):
                y, _ = puncture(y0, y_in, lo, hi)
            else:
                y = y_in
                detail = (
                    "puncture method: no admissible end point ("
                    + (detail or "the minimum-norm allocation is singular")
                    + ")"
                )
        out = prob.recover_numeric(q, dq, w, y)
        return Attempt(out, y, 1, ok, detail, cost=0.5 * float(wts @ y**2))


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
