"""Screw-theory stiffness of the CPPPMS (paper Sec. 3.1, eq. 8-11, Table I).

The wrench matrix (eq. 8), 6x8, in the base frame about the support tip C:

    W = [s_wa1 .. s_wa5, s_wap, s_wc1, s_wc2],
    s_wai = [s_i; r_CBi x s_i],  s_wap = e_z wrench,  s_wc1, s_wc2 = e_x, e_y forces,

with unit cable vectors ``s_i`` (**departure**: the paper writes the length S_ABi
where the unit vector belongs). The chain stiffnesses (eq. 9) are
``k = diag(E A_a / S_i, k_s, k_c, k_c)`` and ``K = W diag(k) W^T`` (Table I). Table I's
eigen-decomposition gives three linear stiffnesses, the eigenvalues of the force
block K11, and three torsional ones, the inverses of the eigenvalues of the
rotational compliance block F22 of ``F = K^-1``.

The constraint stiffness k_c is "approaching infinity" in the paper. ``k_c=None``
(the default of the eigen-stiffness functions) takes that limit exactly: the x and y
translations are eliminated, F22 is the rotational block of the inverse of K
restricted to (z, rotations), and the x, y linear stiffnesses are ``inf``. A finite
``k_c`` (N/m; ``DEFAULT_K_C = 1e10``) is also accepted.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from cpppms_ocp.errors import ModelInputError, ParameterError
from cpppms_ocp.model import CpppmsModel, cable_geometry
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.params import Params

__all__ = [
    "DEFAULT_K_C",
    "STIFFNESS_TERMS",
    "angle_stiffness",
    "full_stiffness",
    "eigen_stiffness",
    "global_stiffness_index",
    "stiffness_matrix",
    "torsional_stiffness_batch",
    "wrench_function",
    "workspace_grid",
]

DEFAULT_K_C = 1e10  # N/m, "approaching infinity" against 2.5e4 N/m cables


def wrench_function(params: Params) -> ca.Function:
    """``wrench(q, nu) -> (W_nc (6x6), k_nc (6))``: the cable and support wrenches
    and their stiffnesses, with the design angles ``nu = [nu1, nu2]`` an input.

    Parameters
    ----------
    params : Params
        The platform (everything but the design angles).

    Returns
    -------
    casadi.Function
    """
    q, nu = ca.SX.sym("q", 4), ca.SX.sym("nu", 2)
    psi = [nu[0], -nu[0], nu[1], -nu[1], 0]
    geo = cable_geometry(q, params, psi)
    cols = []
    for i in range(5):
        si = geo["s"][:, i]
        cols.append(ca.vertcat(si, ca.cross(geo["r_CB"][:, i], si)))
    cols.append(ca.DM([0, 0, 1, 0, 0, 0]))
    W = ca.horzcat(*cols)
    k = ca.vertcat(params.E * params.A_a / geo["S"], params.k_s)
    return ca.Function("wrench_matrix", [q, nu], [W, k], ["q", "nu"], ["W", "k"])


def _nu(params: Params, nu) -> np.ndarray:
    nu = np.array([params.nu1, params.nu2] if nu is None else nu, dtype=float).reshape(-1)
    if nu.shape != (2,) or not np.all(np.isfinite(nu)) or np.any(nu < 0) or np.any(nu > np.pi):
        raise ParameterError(f"nu = {nu.tolist()} must be two angles in [0, pi] rad")
    return nu


def stiffness_matrix(model: CpppmsModel, q, k_c: float = DEFAULT_K_C) -> np.ndarray:
    """``K = W diag(k) W^T`` (6x6, Table I line 1) at pose ``q``, about C in K_O.

    Units: N/m (force-translation block), N (coupling blocks), N m/rad (rotation).

    Parameters
    ----------
    model : CpppmsModel
        The model.
    q : array (4,)
        Pose (rad, rad, rad, m).
    k_c : float
        Support constraint stiffness (N/m).

    Returns
    -------
    ndarray (6, 6)
    """
    q = model.check_q(q)
    if not (k_c > 0 and np.isfinite(k_c)):
        raise ParameterError(f"k_c = {k_c} N/m must be a positive finite stiffness")
    W, k = (np.array(v.full()) for v in wrench_function(model.params)(q, _nu(model.params, None)))
    K = W @ np.diag(k.ravel()) @ W.T
    K[0, 0] += k_c
    K[1, 1] += k_c
    return 0.5 * (K + K.T)


def _eigen_batch(W: np.ndarray, k: np.ndarray, k_c: float | None):
    """Batched Table I: W (N,6,6), k (N,6) -> (k_linear (N,3), k_torsional (N,3)).

    Table I's ``k_ri = 1 / eig(F22)`` with ``F = K^-1``. By the block-inverse identity
    ``F22^-1`` is the Schur complement of the translational block, so the torsional
    stiffnesses are its eigenvalues. That needs no inverse of K, and a singular pose
    gives ``k_r,min = 0`` instead of an error.
    """
    K = np.einsum("nij,nj,nkj->nik", W, k, W)
    if k_c is None:
        # x, y eliminated (infinite constraint stiffness): Schur complement on z
        Kzz = K[:, 2, 2][:, None, None]
        Kzr = K[:, 2:3, 3:]
        S = K[:, 3:, 3:] - np.swapaxes(Kzr, 1, 2) @ Kzr / Kzz
        k_lin = np.stack([np.full(len(K), np.inf), np.full(len(K), np.inf), K[:, 2, 2]], axis=1)
    else:
        K = K.copy()
        K[:, 0, 0] += k_c
        K[:, 1, 1] += k_c
        K11, K12 = K[:, :3, :3], K[:, :3, 3:]
        S = K[:, 3:, 3:] - np.swapaxes(K12, 1, 2) @ np.linalg.solve(K11, K12)
        k_lin = np.linalg.eigvalsh(0.5 * (K11 + np.swapaxes(K11, 1, 2)))
    k_tor = np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, 1, 2)))
    return k_lin, np.maximum(k_tor, 0.0)


def eigen_stiffness(model: CpppmsModel, q, k_c: float | None = None):
    """Linear and torsional eigen-stiffnesses at ``q`` (Table I).

    Parameters
    ----------
    model : CpppmsModel
        The model.
    q : array (4,)
        Pose (rad, rad, rad, m).
    k_c : float or None
        Axial stiffness of the support's lateral constraint (N/m); ``None``: rigid.

    Returns
    -------
    k_linear : ndarray (3,)
        N/m, ascending; with ``k_c=None`` the x and y values are ``inf``.
    k_torsional : ndarray (3,)
        N m/rad, ascending (``k_torsional[0]`` is k_r,min of eq. 11).
    """
    q = model.check_q(q)
    W, k = wrench_function(model.params)(q, _nu(model.params, None))
    k_lin, k_tor = _eigen_batch(np.array(W.full())[None], np.array(k.full()).T, k_c)
    return np.sort(k_lin[0]), k_tor[0]


@checked_keywords
def torsional_stiffness_batch(
    params: Params, qs, nu=None, k_c: float | None = None, chunk: int = 20000, progress=False
) -> np.ndarray:
    """k_r (N, 3) N m/rad at poses ``qs`` (N, 4) for design ``nu``, batched through
    ``casadi.Function.map`` and numpy (no Python loop per pose).

    Parameters
    ----------
    params : Params
        The platform.
    qs : array (N, 4)
        Poses.
    nu : (float, float), optional
        Design angles (rad); default the parameters'.
    k_c : float or None
        Support constraint stiffness (N/m); ``None``: rigid.
    chunk : int
        Poses per mapped evaluation.
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    ndarray (N, 3)
        Ascending torsional eigen-stiffnesses (N m/rad).
    """
    qs = np.asarray(qs, dtype=float)
    if qs.ndim != 2 or qs.shape[1] != 4 or not np.all(np.isfinite(qs)):
        raise ModelInputError(f"qs must be a finite (N, 4) array, got shape {qs.shape}")
    nus = np.asarray(nu if nu is not None else [params.nu1, params.nu2], dtype=float)
    if nus.ndim == 1:
        nus = np.broadcast_to(_nu(params, nus), (len(qs), 2))
    elif nus.shape != (len(qs), 2) or not (np.all(nus >= 0) and np.all(nus <= np.pi)):
        raise ParameterError(
            f"nu must be (2,) or (N, 2) angles in [0, pi] rad, got shape {nus.shape}, "
            f"range [{nus.min():.3g}, {nus.max():.3g}]"
        )
    fn = wrench_function(params)
    out = np.empty((len(qs), 3))
    starts = range(0, len(qs), chunk)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="stiffness", unit="chunk", leave=False)
    mapped = {}
    for s0 in starts:
        sl = slice(s0, min(s0 + chunk, len(qs)))
        n = sl.stop - sl.start
        if n not in mapped:
            mapped[n] = fn.map(n, "serial")
        W, k = mapped[n](qs[sl].T, nus[sl].T)
        # the map stacks the n matrices side by side: (6, 6 n) -> (n, 6, 6)
        W = np.array(W.full()).reshape(6, n, 6).transpose(1, 0, 2)
        k = np.array(k.full()).T
        out[sl] = _eigen_batch(W, k, k_c)[1]
    return out


@checked_keywords
def workspace_grid(
    n=(13, 9, 9),
    h1: float = 0.4,
    alpha=(-np.pi / 2, np.pi / 2),
    beta=(-np.pi / 3, np.pi / 3),
    gamma=(-np.pi / 3, np.pi / 3),
):
    """Cell-centre grid of the paper's workspace (eq. 11): returns (qs (N,4), axes).

    Parameters
    ----------
    n : 3 ints
        Cells per axis (alpha, beta, gamma).
    h1 : float
        Support length (m).
    alpha, beta, gamma : (float, float)
        Ranges (rad).

    Returns
    -------
    (ndarray (N, 4), tuple of ndarray)
        Poses and the cell centres per axis.
    """
    try:
        na, nb, ng = (int(v) for v in n)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"grid n must be three integers, got {n!r}") from exc
    if min(na, nb, ng) < 2 or any(int(v) != v for v in n):
        raise ParameterError(f"grid n = {tuple(n)} needs three integers >= 2")
    ax = [
        lo + (hi - lo) * (np.arange(m) + 0.5) / m
        for (lo, hi), m in zip((alpha, beta, gamma), (na, nb, ng))
    ]
    A, B, G = np.meshgrid(*ax, indexing="ij")
    qs = np.column_stack([A.ravel(), B.ravel(), G.ravel(), np.full(A.size, h1)])
    return qs, ax


@checked_keywords
def global_stiffness_index(params: Params, n=(13, 9, 9), nu=None, k_c=None) -> float:
    """Global minimum torsional stiffness k_r_bar (eq. 11), N m/rad.

    ``int k_r,min cos(beta) dW / int cos(beta) dW`` over alpha in [-pi/2, pi/2],
    beta, gamma in [-pi/3, pi/3], h1 = ``Params.h1_nominal`` (0.4 m), by the midpoint rule on an
    ``n = (n_alpha, n_beta, n_gamma)`` grid.

    Parameters
    ----------
    params : Params
        The platform.
    n : 3 ints
        Grid ``(n_alpha, n_beta, n_gamma)``.
    nu : (float, float), optional
        Design angles (rad); default the parameters'.
    k_c : float or None
        Support constraint stiffness (N/m); ``None``: rigid.

    Returns
    -------
    float
        k_r_bar (N m/rad).
    """
    qs, _ = workspace_grid(n, h1=params.h1_nominal)
    kr = torsional_stiffness_batch(params, qs, nu, k_c)[:, 0]
    w = np.cos(qs[:, 1])
    return float(np.sum(kr * w) / np.sum(w))


#: terms of :func:`full_stiffness`: the paper's elastic-only stiffness (Table I,
#: Figs. 4-7) is ``("elastic", "spring")``
STIFFNESS_TERMS = ("elastic", "geometric", "spring", "muscle", "gravity")


@checked_keywords
def full_stiffness(model: CpppmsModel, q, tensions, pressure, *, terms=STIFFNESS_TERMS):
    """The static stiffness in the generalized coordinates with every term
    (eq. 8-10 extended): ``K = -d(H f - g)/dq`` at rest, pulleys and pressure held.

    - ``"elastic"``: the cables' axial stiffness, ``J_S^T diag(dT/dS) J_S``;
    - ``"geometric"``: the cables' tension-dependent term ``sum_i T_i d^2 S_i/dq^2``;
    - ``"spring"``: ``k_s`` on the h1 axis;
    - ``"muscle"``: the muscle's pressure-dependent ``dF_m/dh1 = -6 a h1 (P - P0)``;
    - ``"gravity"``: ``d^2 V/dq^2``.

    Parameters
    ----------
    model : CpppmsModel
        The model.
    q : array (4,)
        Pose (rad, rad, rad, m).
    tensions : array (5,)
        Cable tensions (N).
    pressure : float
        Muscle pressure (Pa).
    terms : sequence of str
        Which terms to add (a subset of :data:`STIFFNESS_TERMS`).

    Returns
    -------
    ndarray (4, 4)
        Units N m/rad (angle block), N/m (h1), N/rad (coupling).
    """
    unknown = sorted(set(terms) - set(STIFFNESS_TERMS))
    if unknown:
        raise ParameterError(f"terms {unknown} are not valid; valid: {', '.join(STIFFNESS_TERMS)}")
    parts = model.stiffness(q, tensions, pressure)[1:]
    K = sum(np.array(k.full()) for name, k in zip(STIFFNESS_TERMS, parts) if name in terms)
    return 0.5 * (K + K.T)


def angle_stiffness(K: np.ndarray) -> np.ndarray:
    """Torsional eigen-stiffnesses (N m/rad, ascending) of a generalized stiffness
    ``K`` (4, 4): the eigenvalues of its angle block with h1 eliminated (the Schur
    complement, as in Table I's compliance inversion).

    Parameters
    ----------
    K : ndarray (4, 4)
        Stiffness in ``q = [alpha, beta, gamma, h1]``.

    Returns
    -------
    ndarray (3,)
    """
    K = np.asarray(K, dtype=float)
    if K.shape != (4, 4) or not np.all(np.isfinite(K)):
        raise ModelInputError(f"K must be a finite 4x4 stiffness, got shape {K.shape}")
    S = K[:3, :3] - np.outer(K[:3, 3], K[3, :3]) / K[3, 3]
    return np.linalg.eigvalsh(0.5 * (S + S.T))
