"""Symbolic closed-form kernels and solver building blocks of the allocation, shared
by the allocator backends, the controllers and the C export."""

from __future__ import annotations

import itertools
import math
from typing import Any

import casadi as ca
import numpy as np

from .. import interrupts
from ..compiled import quiet_stdout
from ..errors import ModelInputError

__all__ = [
    "backend_defaults",
    "check_vector",
    "closed_form_qp",
    "closed_form_qp_function",
    "iterations_of",
    "least_violation_conic",
    "least_violation_pdas",
    "meets",
    "solve_least_violation",
]

_BIG = 1e30


def _projection(A, b, wts: np.ndarray):
    """Unconstrained minimiser ``y0`` on ``A y = b`` and the projected inverse Hessian
    ``G = D^-1 - D^-1 A^T (A D^-1 A^T)^-1 A D^-1``."""
    Dinv = ca.DM(np.diag(1.0 / wts))
    ones = ca.DM.ones(len(wts))
    K = A @ Dinv @ A.T
    K = 0.5 * (K + K.T)
    AtKinv = ca.solve(K, A).T  # (K^-1 A)^T = A^T K^-1 (K symmetric)
    y0 = ones + Dinv @ AtKinv @ (b - A @ ones)
    G = Dinv - Dinv @ AtKinv @ A @ Dinv
    return y0, G


def _in_box(y, lo, hi, tol, skip=()):
    ok = 1
    for i in range(y.shape[0]):
        if i not in skip:
            ok = ok * (y[i] >= lo[i] - tol) * (y[i] <= hi[i] + tol)
    return ok


def _one_active(y0, G, bounds, gscale):
    """Candidates with one active bound ``y_j = beta``: ``(y, cost - cost0, valid, S)``."""
    for j, beta in bounds:
        gjj = G[j, j]
        valid = gjj > 1e-12 * gscale
        r = beta - y0[j]
        step = r / ca.if_else(valid, gjj, 1.0)
        yield y0 + G[:, j] * step, 0.5 * r * step, valid, (j,)


def _two_active(y0, G, lo, hi, gscale):
    """Candidates with two active bounds (a vertex of the 2-D null space)."""
    n = y0.shape[0]
    for j, k in itertools.combinations(range(n), 2):
        gjj, gkk, gjk = G[j, j], G[k, k], G[j, k]
        det = gjj * gkk - gjk * gjk
        valid = det > 1e-12 * gscale * gscale
        inv = 1.0 / ca.if_else(valid, det, 1.0)
        a11, a12, a22 = gkk * inv, -gjk * inv, gjj * inv  # inverse of [[gjj, gjk], [gjk, gkk]]
        for bj in (lo[j], hi[j]):
            rj = bj - y0[j]
            for bk in (lo[k], hi[k]):
                rk = bk - y0[k]
                cj = a11 * rj + a12 * rk
                ck = a12 * rj + a22 * rk
                y = y0 + G[:, j] * cj + G[:, k] * ck
                yield y, 0.5 * (rj * cj + rk * ck), valid, (j, k)


def closed_form_qp(A, b, weights, lo, hi, tol: float = 1e-9):
    """Exact solution of ``min 1/2 sum w_i (y_i - 1)^2, A y = b, lo <= y <= hi``.

    ``A`` is 4x6 (a 2-D null space). With the projected inverse Hessian ``G`` every
    face with active set S, ``|S| <= 2``, has the closed-form minimiser
    ``y_S = y0 + G[:, S] G[S, S]^-1 (beta_S - y0_S)``. The optimum of the convex QP
    lies on one such face (in two dimensions a vertex needs two active bounds), so
    the cheapest feasible candidate is optimal: 73 candidates, a fixed graph of
    CasADi operations. Since ``G D G = G`` and ``D (y0 - 1)`` is orthogonal to the
    range of G, ``cost(y0 + G alpha) = cost(y0) + 1/2 alpha^T G alpha``: no
    candidate needs its full cost.

    Parameters
    ----------
    A : SX/MX/DM (4, 6)
        Scaled structure matrix.
    b : SX/MX/DM (4,)
        Scaled demand.
    weights : array (6,)
        Objective weights, > 0.
    lo, hi : array (6,)
        Scaled bounds.
    tol : float
        Feasibility tolerance of a candidate (scaled units).

    Returns
    -------
    y : SX/MX (6,)
        The optimum (or the unconstrained minimiser when nothing is feasible).
    found : SX/MX scalar
        1 if a feasible candidate exists.
    """
    wts = np.asarray(weights, dtype=float)
    y0, G = _projection(A, b, wts)
    lo_dm, hi_dm = ca.DM(lo), ca.DM(hi)
    gscale = float(np.max(1.0 / wts))
    d0 = y0 - 1.0
    cost0 = 0.5 * ca.sum1(ca.DM(wts) * d0 * d0)
    best_y, best_c = y0, ca.if_else(_in_box(y0, lo_dm, hi_dm, tol), cost0, _BIG)
    bounds = [(i, lo[i]) for i in range(len(wts))] + [(i, hi[i]) for i in range(len(wts))]
    candidates = itertools.chain(
        _one_active(y0, G, bounds, gscale), _two_active(y0, G, lo, hi, gscale)
    )
    for y, dc, valid, active in candidates:
        c = ca.if_else(valid * _in_box(y, lo_dm, hi_dm, tol, active), cost0 + dc, _BIG)
        better = c < best_c
        best_y = ca.if_else(better, y, best_y)
        best_c = ca.if_else(better, c, best_c)
    return best_y, best_c < _BIG


def closed_form_qp_function(weights, lo, hi, tol: float = 1e-9, name: str = "closed_form_qp"):
    """:func:`closed_form_qp` as a ``casadi.Function`` ``(A, b) -> (y, found)`` that
    stops early: the unconstrained minimiser ``y0`` first, and the 72 faces only when
    ``y0`` leaves the box (``casadi.Function.conditional``: generated C runs one
    branch). Where ``y0`` is admissible it is the optimum, so the result is that of
    :func:`closed_form_qp`.

    Parameters
    ----------
    weights : array (6,)
        Objective weights, > 0.
    lo, hi : array (6,)
        Scaled bounds.
    tol : float
        Feasibility tolerance (scaled units).
    name : str
        Name of the Function (and prefix of its parts).

    Returns
    -------
    casadi.Function
        ``(A (4x6), b (4)) -> (y (6), found)``; call it with MX arguments (an SX
        call evaluates both branches).
    """
    wts = np.asarray(weights, dtype=float)
    A, b = ca.SX.sym("A", 4, 6), ca.SX.sym("b", 4)
    y_faces, found = closed_form_qp(A, b, wts, lo, hi, tol)
    faces = ca.Function(f"{name}_faces", [A, b], [y_faces, found])
    y0 = _projection(A, b, wts)[0]
    inside = _in_box(y0, ca.DM(lo), ca.DM(hi), tol)
    start = ca.Function(f"{name}_y0", [A, b], [y0, inside])
    keep = ca.Function(f"{name}_keep", [A, b], [y0, ca.SX(1)])
    select = ca.Function.conditional(f"{name}_select", [faces], keep)
    Am, bm = ca.MX.sym("A", 4, 6), ca.MX.sym("b", 4)
    y0m, inside_m = start(Am, bm)
    y, found_m = select(inside_m, Am, bm)  # 0: the faces; otherwise y0 as it is
    return ca.Function(name, [Am, bm], [y, found_m], ["A", "b"], ["y", "found"])


def least_violation_pdas(A, b, prob, rho: float = 1e-6, iterations: int = 15):
    """Least-violation allocation in CasADi operations (code-generable).

    ``min 1/2 |A y - b|^2 + rho/2 |y - 1|_W^2`` over the box, by a fixed number of
    primal-dual active-set iterations (Hintermueller, Ito and Kunisch): each iteration
    guesses the active bounds from a projected gradient step and solves the reduced
    6x6 system.

    Parameters
    ----------
    A, b : SX/MX/DM
        Scaled constraints ``A y = b`` (4x6, 4).
    prob : AllocationProblem
        Weights, bounds and reference of the scaled variables.
    rho : float
        Weight of the regularisation toward the reference.
    iterations : int
        Fixed number of active-set iterations.

    Returns
    -------
    (y, converged)
        ``converged`` checks the KKT conditions (bounds and multiplier signs) at
        the last iterate.
    """
    W = ca.DM(np.diag(prob.weights))
    Q = A.T @ A + rho * W
    c = -A.T @ b - rho * W @ ca.DM(prob.y_ref)
    lo, hi = ca.DM(prob.y_lo), ca.DM(prob.y_hi)
    y = ca.DM(np.clip(prob.y_ref, prob.y_lo, prob.y_hi))
    scale = ca.mmax(ca.fabs(ca.diag(Q)))
    for _ in range(iterations):
        mu = Q @ y + c
        trial = y - mu / scale
        m_lo = trial < lo
        m_hi = trial > hi
        fixed = m_lo + m_hi
        free = 1 - fixed
        y_fix = m_lo * lo + m_hi * hi
        Df = ca.diag(free)
        M = Df @ Q @ Df + ca.diag(fixed)
        y = ca.solve(M, free * (-(c + Q @ y_fix)) + y_fix)
    mu = Q @ y + c
    tol = 1e-7 * scale
    inside = ca.mmin(y - lo) >= -1e-9
    inside = inside * (ca.mmax(y - hi) <= 1e-9)
    at_lo = y <= lo + 1e-9
    at_hi = y >= hi - 1e-9
    free_ok = ca.mmax(ca.fabs(mu * (1 - at_lo) * (1 - at_hi))) <= tol
    sign_ok = (ca.mmin(mu * at_lo) >= -tol) * (ca.mmax(mu * at_hi) <= tol)
    return ca.fmin(ca.fmax(y, lo), hi), inside * free_ok * sign_ok


def backend_defaults(backend: str, n_con: int = 4) -> dict[str, Any]:
    """Quiet, accurate default options of a ``casadi.conic`` backend for the
    6-variable allocation QP with ``n_con`` linear constraints.

    Parameters
    ----------
    backend : str
        A ``casadi.conic`` plugin name.
    n_con : int
        Number of linear constraints (HPIPM's dimensions).

    Returns
    -------
    dict
    """
    base: dict[str, Any] = {"error_on_fail": False}
    if backend == "qpoases":
        base.update({"printLevel": "none", "sparse": False})
    elif backend == "osqp":
        base["osqp"] = {
            "verbose": False,
            "eps_abs": 1e-10,
            "eps_rel": 1e-10,
            "polish": True,
            "max_iter": 20000,
        }
    elif backend == "qrqp":
        base.update({"print_iter": False, "print_header": False, "print_info": False})
    elif backend == "hpipm":
        # a single-stage problem: no OCP structure to detect
        base.update({"N": 0, "nx": [6], "nu": [0], "ng": [n_con]})
    elif backend == "highs":
        base["highs"] = {"output_flag": False}
    elif backend == "proxqp":
        base["proxqp"] = {"eps_abs": 1e-11}
    return base


def least_violation_conic(backend: str, options: dict | None = None) -> ca.Function:
    """A box-constrained QP solver (6 variables, no linear constraints) for the
    least-violation problem, with the quiet defaults of :func:`backend_defaults`.

    Parameters
    ----------
    backend : str
        A ``casadi.conic`` plugin name.
    options : dict, optional
        Options of the plugin, over the defaults.

    Returns
    -------
    casadi.Function
    """
    opts = {**backend_defaults(backend, n_con=0), **(options or {})}
    with quiet_stdout():
        return ca.conic(
            f"alloc_lv_{backend}",
            backend,
            {"h": ca.Sparsity.dense(6, 6), "a": ca.Sparsity(0, 6)},
            opts,
        )


def solve_least_violation(solver: ca.Function, A, b, prob, rho: float = 1e-6):
    """``min 1/2 |A y - b|^2 + rho/2 |y - 1|_W^2`` over the box, with ``solver``
    (:func:`least_violation_conic`); returns the scaled ``y`` (DM, 6).

    Parameters
    ----------
    solver : casadi.Function
        A box QP solver (:func:`least_violation_conic`).
    A, b : DM
        Scaled constraints (4x6, 4).
    prob : AllocationProblem
        Weights, bounds, reference.
    rho : float
        Weight of the regularisation.

    Returns
    -------
    DM (6,)
    """
    W = ca.DM(np.diag(prob.weights))
    Hm = A.T @ A + rho * W
    g = -A.T @ b - rho * W @ ca.DM(prob.y_ref)
    # Ctrl-C kept through the QP solver
    sol = interrupts.call(solver, h=Hm, g=g, lbx=prob.y_lo, ubx=prob.y_hi, x0=ca.DM(prob.y_ref))
    # the solver enforces the box; clipping removes its round-off only
    return ca.DM(np.clip(np.array(sol["x"].full()).ravel(), prob.y_lo, prob.y_hi))


def iterations_of(stats: dict) -> int:
    """The iteration count in a CasADi solver's ``stats()`` (0 if unknown).

    Parameters
    ----------
    stats : dict
        The solver's ``stats()``.

    Returns
    -------
    int
    """
    for key in ("iter_count", "iter", "n_iter", "iterations"):
        if key in stats:
            try:
                return max(int(stats[key]), 0)  # some backends report -1: unknown
            except (TypeError, ValueError):
                pass
    return 0


def meets(A: np.ndarray, b: np.ndarray, y: np.ndarray, prob, tol: float) -> bool:
    """True if ``y`` satisfies ``A y = b`` and the box within tolerance.

    Parameters
    ----------
    A : ndarray (4, 6)
        Scaled structure matrix.
    b : ndarray (4,)
        Scaled demand.
    y : ndarray (6,)
        Candidate.
    prob : AllocationProblem
        Bounds.
    tol : float
        Tolerance (scaled units).

    Returns
    -------
    bool
    """
    r = A @ y - b
    scale = max(1.0, float(np.max(np.abs(A))))
    return bool(
        np.linalg.norm(r) <= 1e3 * tol * scale * max(1.0, np.linalg.norm(b))
        and np.all(y >= prob.y_lo - 10 * tol)
        and np.all(y <= prob.y_hi + 10 * tol)
    )


def check_vector(name: str, value, n: int, finite: bool = True) -> np.ndarray:
    """Fast validation of a numeric vector of length n (ModelInputError otherwise).

    Parameters
    ----------
    name : str
        The quantity's name (for the message).
    value : array-like
        The value.
    n : int
        Its length.
    finite : bool
        Require finite entries (False: data whose non-finite entries the caller
        reports, e.g. an estimator's reading).

    Returns
    -------
    ndarray (n,)
    """
    if not (isinstance(value, np.ndarray) and value.dtype == np.float64):
        raw = np.asarray(value)
        if raw.dtype.kind == "c":  # a complex value would lose its imaginary part
            raise ModelInputError(f"{name} = {raw.tolist()} must be real, not complex")
        if raw.dtype.kind not in "fiub":
            try:
                raw = raw.astype(float)
            except (TypeError, ValueError) as exc:
                raise ModelInputError(f"{name} must be numeric, got {value!r}") from exc
            if raw.dtype.kind == "c":
                raise ModelInputError(f"{name} = {value!r} must be real, not complex")
        value = raw
    v = value.astype(float, copy=False).reshape(-1)
    if value.ndim > 1 and value.shape not in ((n, 1), (1, n)):
        raise ModelInputError(f"{name} must have shape ({n},), got {value.shape}")
    if v.shape == (n,) and (not finite or math.isfinite(v.sum())):
        return v
    if v.shape != (n,):
        raise ModelInputError(f"{name} must have shape ({n},), got {np.shape(value)}")
    if not np.isfinite(v).all():
        raise ModelInputError(f"{name} = {v.tolist()} must be finite")
    return v
