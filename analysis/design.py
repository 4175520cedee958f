"""Dimension optimisation (paper Sec. 3.2, Fig. 4): k_r_bar over (nu1, nu2)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.optimize

from cpppms_ocp.errors import ParameterError
from cpppms_ocp.io import atomic_savez, atomic_write_json
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.params import Params
from cpppms_ocp.results import Result, Status

from .stiffness import torsional_stiffness_batch, workspace_grid

__all__ = ["DesignResult", "design_sweep", "refine_design"]


@dataclass(kw_only=True)
class DesignResult(Result):
    """The Fig. 4 map and its optima.

    Attributes
    ----------
    nu : ndarray
        Grid of design angles (rad).
    index : ndarray
        ``index[i, j]`` is k_r_bar (N m/rad) at ``nu1 = nu[i]``, ``nu2 = nu[j]``.
    best_any, best_ordered, refined, paper_choice : tuple (nu1, nu2, k_r_bar)
        Grid optimum, optimum with ``nu1 <= nu2``, its local refinement (or None),
        the paper's design.
    ws_grid : tuple of int
        Workspace grid of the index.
    seconds : float
        Wall time (s).
    meta : dict
        Parameters.
    """

    nu: np.ndarray
    index: np.ndarray
    best_any: tuple[float, float, float]
    best_ordered: tuple[float, float, float]
    refined: tuple[float, float, float] | None
    paper_choice: tuple[float, float, float]
    ws_grid: tuple[int, int, int]
    seconds: float
    meta: dict = field(default_factory=dict)

    @property
    def status(self) -> Status:
        """COMPLETED when the map is finite somewhere, else SOLVER_FAILED."""
        return Status.COMPLETED if np.isfinite(self.index).any() else Status.SOLVER_FAILED

    def summary(self) -> str:
        """The optima and the paper's design in physical units."""
        a, o, pc = self.best_any, self.best_ordered, self.paper_choice
        lines = [
            f"k_r_bar over nu1, nu2 in [{self.nu[0]:.3f}, {self.nu[-1]:.3f}] rad "
            f"({len(self.nu)}x{len(self.nu)} designs, workspace grid {self.ws_grid}, "
            f"{self.seconds:.1f} s)",
            f"  best over the square:    nu1 = {a[0]:.3f}, nu2 = {a[1]:.3f} rad, "
            f"k_r_bar = {a[2]:.2f} N m/rad",
            f"  best with nu1 <= nu2:    nu1 = {o[0]:.3f}, nu2 = {o[1]:.3f} rad, "
            f"k_r_bar = {o[2]:.2f} N m/rad",
        ]
        if self.refined:
            r = self.refined
            lines.append(
                f"  refined (SLSQP, nu1 <= nu2): nu1 = {r[0]:.4f}, nu2 = {r[1]:.4f} rad, "
                f"k_r_bar = {r[2]:.2f} N m/rad"
            )
        lines.append(
            f"  paper's choice nu1 = nu2 = {pc[0]:.2f}: k_r_bar = {pc[2]:.2f} N m/rad "
            f"({100 * (pc[2] / o[2] - 1):+.1f}% vs the best ordered grid point)"
        )
        return "\n".join(lines)

    def save(self, out: Path) -> list[str]:
        out = Path(out)
        atomic_savez(out / "design.npz", nu=self.nu, index=self.index)
        meta = {
            "best_any": self.best_any,
            "best_ordered": self.best_ordered,
            "refined": self.refined,
            "paper_choice": self.paper_choice,
            "ws_grid": self.ws_grid,
            "seconds": self.seconds,
            **self.meta,
        }
        atomic_write_json(out / "design.json", meta)
        return [str(out / "design.npz"), str(out / "design.json")]


def _index_chunk(task: dict) -> list[float]:
    """Worker: k_r_bar of a chunk of designs (plain data in, plain data out)."""
    p = Params.from_mapping(task["params"])
    return _index_many(p, np.array(task["designs"]), tuple(task["ws"])).tolist()


def _index_parallel(params: Params, designs: np.ndarray, ws, executor, chunk: int = 32):
    tasks = [
        {
            "i": i,
            "params": params.to_dict(),
            "designs": designs[i : i + chunk].tolist(),
            "ws": list(ws),
        }
        for i in range(0, len(designs), chunk)
    ]
    return np.concatenate(executor.gather(_index_chunk, tasks, "design chunk"))


def _index_many(params: Params, designs: np.ndarray, ws, progress=False) -> np.ndarray:
    qs, _ = workspace_grid(ws, h1=params.h1_nominal)
    w = np.cos(qs[:, 1])
    n_q = len(qs)
    nu_all = np.repeat(designs, n_q, axis=0)
    q_all = np.tile(qs, (len(designs), 1))
    kr = torsional_stiffness_batch(params, q_all, nu_all, progress=progress)[:, 0]
    kr = kr.reshape(len(designs), n_q)
    return (kr * w).sum(axis=1) / w.sum()


@checked_keywords
def design_sweep(
    params: Params | None = None,
    n_nu: int = 31,
    nu_range=(0.3, 3.0),
    ws=(13, 9, 9),
    refine: bool = True,
    progress: bool = False,
    executor=None,
) -> DesignResult:
    """Sweep k_r_bar over a grid of (nu1, nu2), find the optima, refine.

    Parameters
    ----------
    params : Params, optional
        The platform (default parameters); its nu1, nu2 are the paper's design.
    n_nu : int
        Grid points per design angle (>= 3).
    nu_range : (float, float)
        Range of both angles (rad), inside [0, pi].
    ws : 3 ints
        Workspace grid of eq. 11 for each design.
    refine : bool
        Refine the best ordered grid point with SLSQP under ``nu1 <= nu2``.
    progress : bool
        Show a tqdm progress bar.
    executor : cpppms_ocp.executor.Executor, optional
        Spread the designs over a local pool or a Dask cluster (chunks of 32).
    """
    p = params or Params()
    if not (isinstance(n_nu, int) and n_nu >= 3):
        raise ParameterError(f"n_nu = {n_nu!r} must be an integer >= 3")
    lo, hi = (float(v) for v in nu_range)
    if not 0.0 <= lo < hi <= np.pi:
        raise ParameterError(f"nu_range = {nu_range} must satisfy 0 <= lo < hi <= pi rad")
    t0 = time.perf_counter()
    nu = np.linspace(lo, hi, n_nu)
    N1, N2 = np.meshgrid(nu, nu, indexing="ij")
    designs = np.column_stack([N1.ravel(), N2.ravel()])
    if executor is None:
        index = _index_many(p, designs, ws, progress).reshape(n_nu, n_nu)
    else:
        index = _index_parallel(p, designs, ws, executor).reshape(n_nu, n_nu)
    i, j = np.unravel_index(np.argmax(index), index.shape)
    best_any = (float(nu[i]), float(nu[j]), float(index[i, j]))
    masked = np.where(N1 <= N2 + 1e-12, index, -np.inf)
    i, j = np.unravel_index(np.argmax(masked), index.shape)
    best_ordered = (float(nu[i]), float(nu[j]), float(index[i, j]))
    refined = refine_design(p, best_ordered[:2], ws, (lo, hi)) if refine else None
    paper = (p.nu1, p.nu2, float(_index_many(p, np.array([[p.nu1, p.nu2]]), ws)[0]))
    return DesignResult(
        nu=nu,
        index=index,
        best_any=best_any,
        best_ordered=best_ordered,
        refined=refined,
        paper_choice=paper,
        ws_grid=tuple(ws),
        seconds=time.perf_counter() - t0,
        meta={"params": p.to_dict()},
    )


def refine_design(params: Params, start, ws=(13, 9, 9), bounds=(0.3, 3.0)):
    """SLSQP on -k_r_bar(nu1, nu2) with nu1 <= nu2, from ``start``.

    k_r,min is a minimum of eigenvalues, so the index is only piecewise smooth; SLSQP
    with finite differences refines within the smooth piece of the start point.

    Parameters
    ----------
    params : Params
        The platform.
    start : (float, float)
        Starting design (nu1, nu2) (rad).
    ws : 3 ints
        Workspace grid of eq. 11.
    bounds : (float, float)
        Bounds of both angles (rad).

    Returns
    -------
    tuple (nu1, nu2, k_r_bar)
        The refined design (rad, rad, N m/rad).
    """

    def f(x):
        return -float(_index_many(params, np.array([x]), ws)[0])

    res = scipy.optimize.minimize(
        f,
        np.asarray(start, dtype=float),
        method="SLSQP",
        bounds=[bounds, bounds],
        constraints=[{"type": "ineq", "fun": lambda x: x[1] - x[0]}],
        options={"ftol": 1e-8, "maxiter": 50, "eps": 1e-4},
    )
    return (float(res.x[0]), float(res.x[1]), float(-res.fun))
