"""Workspace analysis: singular-free ("real") workspace (Figs. 5-7) and the new
tension-and-pressure-feasible workspace, static and along trajectories."""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from cpppms_ocp.allocation import Allocator
from cpppms_ocp.allocation.realtime import REALTIME
from cpppms_ocp.errors import ParameterError
from cpppms_ocp.io import atomic_savez, atomic_write_json
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.references import make_reference
from cpppms_ocp.results import Result, Status

from .stiffness import torsional_stiffness_batch, workspace_grid

__all__ = [
    "WorkspaceResult",
    "dynamic_feasibility",
    "static_feasibility_batch",
    "workspace_analysis",
]


# one interpreted realtime allocator per live model (its Function is mapped in batch);
# an entry goes with its model
_ALLOCATORS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _batch_allocator(model: CpppmsModel) -> Allocator:
    if model not in _ALLOCATORS:
        _ALLOCATORS[model] = Allocator(model, "realtime", compile=False)
    return _ALLOCATORS[model]


@checked_keywords
def static_feasibility_batch(
    model: CpppmsModel, qs, dqs=None, ws=None, chunk: int = 5000, progress: bool = False
) -> np.ndarray:
    """True where admissible tensions and pressure produce the demand.

    The demand is ``g(q)`` (static: hold the pose at rest) or, with ``dqs`` and
    ``ws``, the given generalized forces. The exact closed-form allocation is
    evaluated in batch through ``casadi.Function.map``.

    Parameters
    ----------
    model : CpppmsModel
        The model.
    qs : array (N, 4)
        Poses.
    dqs : array (N, 4), optional
        Velocities (default zero).
    ws : array (N, 4), optional
        Demands (default ``g(q)``).
    chunk : int
        Poses per mapped evaluation.
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    ndarray (N,) of bool
    """
    qs = np.asarray(qs, dtype=float)
    n = len(qs)
    fn = _batch_allocator(model).function
    qsym = ca.SX.sym("q", 4)
    grav = ca.Function("g", [qsym], [model.gravity(qsym)])
    dqs = np.zeros((n, 4)) if dqs is None else np.asarray(dqs, dtype=float)
    out = np.zeros(n, dtype=bool)
    starts = range(0, n, chunk)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="feasibility", unit="chunk", leave=False)
    cache = {}
    for s0 in starts:
        sl = slice(s0, min(s0 + chunk, n))
        m = sl.stop - sl.start
        if m not in cache:
            cache[m] = (fn.map(m, "serial"), grav.map(m, "serial"))
        f_m, g_m = cache[m]
        w = np.array(g_m(qs[sl].T).full()) if ws is None else np.asarray(ws)[sl].T
        packed = np.array(f_m(qs[sl].T, dqs[sl].T, w).full())
        out[sl] = packed[REALTIME.found] > 0.5
    return out


@checked_keywords
def dynamic_feasibility(
    model: CpppmsModel, periods=(10.0, 2.5, 1.0, 0.5, 0.3, 0.2, 0.15, 0.1), n: int = 400
):
    """Fraction of the eq. 54 circle, run with each period, whose inverse dynamics
    (accelerations included) admissible tensions and pressure can produce.

    Parameters
    ----------
    model : CpppmsModel
        The model.
    periods : sequence of float
        Periods of the circle (s).
    n : int
        Samples per period.

    Returns
    -------
    dict
        Period (s) to the feasible fraction.
    """
    out = {}
    for T in periods:
        ref = make_reference("circle", period=float(T))
        t = np.linspace(0.0, float(T), n, endpoint=False)
        q, dq, ddq = ref.sample(t)
        inv = model.inverse_dynamics.map(n)
        w = np.array(inv(q.T, dq.T, ddq.T).full()).T
        ok = static_feasibility_batch(model, q, dq, w)
        out[float(T)] = float(ok.mean())
    return out


@dataclass(kw_only=True)
class WorkspaceResult(Result):
    """Stiffness and feasibility maps (Figs. 5-7).

    Attributes
    ----------
    beta, gamma : ndarray
        Map axes (rad).
    kr_alpha0, kr_alpha90 : ndarray
        k_r,min maps at alpha = 0 and pi/2 (N m/rad).
    feas_alpha0, feas_alpha90 : ndarray of bool
        Static feasibility on the same maps.
    grid3 : ndarray (N, 4)
        Poses of the 3-D grid.
    kr3, feas3 : ndarray (N,)
        k_r,min and static feasibility on it.
    threshold : float
        k_r,min threshold of the real workspace (N m/rad).
    dynamic : dict
        Dynamic feasibility along the circle by period.
    seconds : float
        Wall time (s).
    meta : dict
        Parameters and grid sizes.
    """

    beta: np.ndarray
    gamma: np.ndarray
    kr_alpha0: np.ndarray
    kr_alpha90: np.ndarray
    feas_alpha0: np.ndarray
    feas_alpha90: np.ndarray
    grid3: np.ndarray  # (N, 4) poses of the 3-D grid
    kr3: np.ndarray
    feas3: np.ndarray
    threshold: float
    dynamic: dict
    seconds: float
    meta: dict = field(default_factory=dict)

    @property
    def status(self) -> Status:
        """COMPLETED when the 3-D map is finite, else SOLVER_FAILED."""
        return Status.COMPLETED if np.isfinite(self.kr3).all() else Status.SOLVER_FAILED

    def fractions(self) -> dict:
        """Fractions of the 3-D grid that are real, feasible, both, stiff."""
        real = self.kr3 > self.threshold
        return {
            "real (k_r,min > threshold)": float(real.mean()),
            "statically feasible": float(self.feas3.mean()),
            "real and statically feasible": float((real & self.feas3).mean()),
            "k_r,min > 100 N m/rad": float((self.kr3 > 100.0).mean()),
        }

    def summary(self) -> str:
        fr = self.fractions()
        lines = [
            "workspace: alpha in [-pi/2, pi/2], beta, gamma in [-pi/3, pi/3], "
            f"h1 = {self.meta['params']['h1_nominal']:g} m "
            f"({len(self.kr3)} poses, {self.seconds:.1f} s)",
            f"  k_r,min: min {self.kr3.min():.1f}, median {np.median(self.kr3):.1f}, "
            f"max {self.kr3.max():.1f} N m/rad",
            f"  alpha = 0 map: min {self.kr_alpha0.min():.1f} N m/rad, gamma-asymmetry "
            f"{np.max(np.abs(self.kr_alpha0 - self.kr_alpha0[:, ::-1])):.2e} N m/rad",
        ]
        for k, v in fr.items():
            lines.append(f"  fraction {k}: {100 * v:.1f} %")
        for T, v in self.dynamic.items():
            lines.append(f"  eq. 54 circle with period {T:g} s: {100 * v:.1f} % of it feasible")
        return "\n".join(lines)

    def save(self, out: Path) -> list[str]:
        out = Path(out)
        arrays = {
            k: getattr(self, k)
            for k in (
                "beta",
                "gamma",
                "kr_alpha0",
                "kr_alpha90",
                "feas_alpha0",
                "feas_alpha90",
                "grid3",
                "kr3",
                "feas3",
            )
        }
        atomic_savez(out / "workspace.npz", **arrays)
        atomic_write_json(
            out / "workspace.json",
            {
                "threshold": self.threshold,
                "dynamic": self.dynamic,
                "fractions": self.fractions(),
                "seconds": self.seconds,
                **self.meta,
            },
        )
        return [str(out / "workspace.npz"), str(out / "workspace.json")]


def _kr_chunk(task: dict) -> list[float]:
    """Worker: k_r,min of a chunk of poses (plain data in, plain data out)."""
    from cpppms_ocp.params import Params

    p = Params.from_mapping(task["params"])
    return torsional_stiffness_batch(p, np.array(task["qs"]))[:, 0].tolist()


def kr_min_parallel(params, qs: np.ndarray, executor, chunk: int = 5000) -> np.ndarray:
    """k_r,min over ``qs`` through an executor (chunks of poses)."""
    tasks = [
        {"i": i, "params": params.to_dict(), "qs": qs[i : i + chunk].tolist()}
        for i in range(0, len(qs), chunk)
    ]
    return np.concatenate(executor.gather(_kr_chunk, tasks, "pose chunk"))


@checked_keywords
def workspace_analysis(
    model: CpppmsModel,
    n_map: int = 61,
    n3=(25, 19, 19),
    threshold: float = 100.0,
    progress: bool = False,
    executor=None,
) -> WorkspaceResult:
    """Maps of k_r,min and static feasibility over (beta, gamma) at alpha = 0 and 90 deg,
    the same over a 3-D grid, and dynamic feasibility along eq. 54.

    Parameters
    ----------
    model : CpppmsModel
        The model.
    n_map : int
        Map resolution in beta and gamma.
    n3 : 3 ints
        3-D grid (alpha, beta, gamma).
    threshold : float
        k_r,min threshold of the real workspace (N m/rad).
    progress : bool
        Show progress bars.
    executor : cpppms_ocp.executor.Executor, optional
        Spread the 3-D grid over workers.

    Returns
    -------
    WorkspaceResult
    """
    if not (isinstance(n_map, int) and n_map >= 3):
        raise ParameterError(f"n_map = {n_map!r} must be an integer >= 3")
    if not threshold >= 0:
        raise ParameterError(f"threshold = {threshold} N m/rad must be >= 0")
    t0 = time.perf_counter()
    p = model.params
    b = np.linspace(-np.pi / 3, np.pi / 3, n_map)
    B, G = np.meshgrid(b, b, indexing="ij")
    maps = {}
    for name, alpha in (("0", 0.0), ("90", np.pi / 2)):
        qs = np.column_stack(
            [np.full(B.size, alpha), B.ravel(), G.ravel(), np.full(B.size, p.h1_nominal)]
        )
        maps["kr" + name] = torsional_stiffness_batch(p, qs)[:, 0].reshape(B.shape)
        maps["f" + name] = static_feasibility_batch(model, qs).reshape(B.shape)
    grid3, _ = workspace_grid(n3, h1=p.h1_nominal)
    if executor is None:
        kr3 = torsional_stiffness_batch(p, grid3, progress=progress)[:, 0]
    else:
        kr3 = kr_min_parallel(p, grid3, executor)
    feas3 = static_feasibility_batch(model, grid3, progress=progress)
    dyn = dynamic_feasibility(model)
    return WorkspaceResult(
        beta=b,
        gamma=b,
        kr_alpha0=maps["kr0"],
        kr_alpha90=maps["kr90"],
        feas_alpha0=maps["f0"],
        feas_alpha90=maps["f90"],
        grid3=grid3,
        kr3=kr3,
        feas3=feas3,
        threshold=float(threshold),
        dynamic=dyn,
        seconds=time.perf_counter() - t0,
        meta={"params": p.to_dict(), "n_map": n_map, "n3": list(n3)},
    )
