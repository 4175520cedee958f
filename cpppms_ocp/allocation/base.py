"""The interface every allocation backend implements (one backend per method)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .problem import AllocationProblem

__all__ = ["AllocationBackend", "Attempt"]


@dataclass
class Attempt:
    """What a backend returns before the allocator checks and reports it.

    Attributes
    ----------
    out : ndarray
        Packed :data:`~cpppms_ocp.allocation.problem.RECOVERY` values (16, or more
        for backends that pack extra values behind them).
    y : ndarray (6,)
        Scaled tensions and pressure.
    iterations : int
        Solver iterations.
    solver_ok : bool
        The solver reported success (of the main or the least-violation solve).
    detail : str
        ``"optimal"`` when the closed form certifies optimality, ``"infeasible"``
        after a successful least-violation solve, else the solver's own status.
    cost : float or None
        The backend's own objective value (None: the default ``l2`` cost is
        reported).
    violation : float
        The largest violation of the constraints the user posed beyond the balance
        and the bounds (a user-written NLP's ``subject_to`` and variable bounds),
        relative to ``max(1, |bound|)``; 0 for the built-in methods.
    violated : str
        Which of them, in words ('' when none).
    """

    out: np.ndarray
    y: np.ndarray
    iterations: int
    solver_ok: bool
    detail: str = ""
    cost: float | None = None
    violation: float = 0.0
    violated: str = ""


class AllocationBackend:
    """One allocation method: built once for a problem, then ``solve`` per demand.

    Parameters
    ----------
    problem : AllocationProblem
        The problem (model, weights, bounds).
    options : RealtimeOptions, QPOptions or NLPOptions
        The method's validated options.
    """

    method = "base"

    def __init__(self, problem: AllocationProblem, options):
        self.problem = problem
        self.options = options
        self._warm = None

    @property
    def name(self) -> str:
        """The method's name in results (e.g. ``"qp/qpoases"``)."""
        return self.method

    def reset(self) -> None:
        """Forget the warm start."""
        self._warm = None

    def solve(self, q: np.ndarray, dq: np.ndarray, w: np.ndarray) -> Attempt:
        """Allocate for validated ``q``, ``dq``, ``w`` (each (4,))."""
        raise NotImplementedError
