"""One status enum, one result protocol, and named layouts of packed outputs.

Every solver family and every run of the toolkit reports a :class:`Status`, and
every result type derives from :class:`Result`: it has a ``status``, a one-paragraph
``summary()`` and ``save(folder) -> list[str]`` (atomic writes, the files written).
Packed outputs of fast CasADi Functions are read through a :class:`Layout` (named
slices), never through bare indices.
"""

from __future__ import annotations

import enum
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "Layout",
    "Result",
    "RunRecord",
    "Status",
    "acceptable_reason",
    "acceptable_stop",
    "converged",
]


class Status(str, enum.Enum):
    """Outcome of a solve, a control step or a run (one vocabulary for all)."""

    OPTIMAL = "optimal"
    """Converged: values finite, the demand met within tolerance, all bounds hold."""
    INFEASIBLE = "infeasible"
    """No admissible solution: the least-violation one is returned."""
    ITERATION_LIMIT = "iteration_limit"
    """The solver stopped at its iteration limit; its last iterate is returned."""
    SOLVER_FAILED = "solver_failed"
    """The solver stopped without a usable answer (see the message)."""
    COMPLETED = "completed"
    """A run or an analysis went to its end."""
    DIVERGED = "diverged"
    """A closed-loop run left the physical range and was stopped."""
    ERROR = "error"
    """A run raised an error (the message says which)."""
    REJECTED = "rejected"
    """Data were refused (a reading or an input not finite, or outside its valid
    range): an estimator kept its prediction, nothing was corrected with them."""
    FAULT = "fault"
    """A sensor was judged faulty (its readings inconsistent with the others or
    missing for too long): an estimator goes on without it and names it."""
    UNIDENTIFIABLE = "unidentifiable"
    """The data cannot separate the parameters asked for (the Fisher information is
    rank-deficient): no fit is reported; the combinations are named."""

    @property
    def ok(self) -> bool:
        """True for OPTIMAL and COMPLETED."""
        return self in (Status.OPTIMAL, Status.COMPLETED)


def acceptable_stop(stats: dict) -> bool:
    """Whether a CasADi solver's ``stats()`` report IPOPT's (or fatrop's) stop at its
    looser "acceptable" tolerance (``Solved_To_Acceptable_Level``), which CasADi
    counts as ``success``.

    Parameters
    ----------
    stats : dict
        The solver's ``stats()``.

    Returns
    -------
    bool
    """
    return "acceptable" in str(stats.get("return_status", "")).lower()


def acceptable_reason(stats: dict, solver: str, tol: float, tol_name: str = "tol") -> str:
    """The message of an acceptable stop (:func:`acceptable_stop`), one wording for
    every solver family.

    Parameters
    ----------
    stats : dict
        The solver's ``stats()``.
    solver : str
        The solver's name as the message shows it.
    tol : float
        The tolerance it was not converged to.
    tol_name : str
        That tolerance's option name.

    Returns
    -------
    str
        ``"<return status>: <solver>'s looser acceptable tolerance, not converged to
        <tol_name> = <tol>"``.
    """
    status = stats.get("return_status", "")
    why = f"{solver}'s looser acceptable tolerance"
    return f"{status}: {why}, not converged to {tol_name} = {tol:g}"


def converged(stats: dict) -> bool:
    """Whether a CasADi solver's ``stats()`` report convergence to its own tolerance:
    ``success``, an acceptable stop (:func:`acceptable_stop`) excluded.

    Parameters
    ----------
    stats : dict
        The solver's ``stats()``.

    Returns
    -------
    bool
    """
    return bool(stats.get("success", False)) and not acceptable_stop(stats)


class Result:
    """Protocol of every result type: ``status``, ``summary()``, ``save(folder)``.

    Subclasses are dataclasses built with keywords; they implement
    :meth:`summary` and :meth:`save`.
    """

    status: Status

    def summary(self) -> str:
        """Human-readable outcome in physical units."""
        raise NotImplementedError

    def save(self, folder: str | os.PathLike) -> list[str]:
        """Write the result into ``folder`` (created), atomically.

        Parameters
        ----------
        folder : path-like
            Output folder.

        Returns
        -------
        list of str
            The files written.
        """
        raise NotImplementedError


@runtime_checkable
class RunRecord(Protocol):
    """What a figure or an animation reads of a closed-loop run (``analysis`` draws
    any object with these attributes; the simulator's result is one).

    Attributes
    ----------
    t : ndarray (n,)
        Log times (s).
    q, dq : ndarray (n, 4)
        Pose (rad, rad, rad, m) and rates (rad/s, m/s).
    q_r, dq_r : ndarray (n, 4)
        Their references.
    theta : ndarray (n, 5)
        Pulley angles commanded (rad).
    U : ndarray (n,)
        Valve voltage (V).
    tensions : ndarray (n, 5)
        Cable tensions (N).
    pressure : ndarray (n,)
        Muscle pressure (Pa).
    diverged : bool
        The run was stopped.
    diverged_at : float or None
        When (s).
    reason : str
        Why.
    metadata : dict
        Its settings; ``metadata["params"]`` the plant's parameters
        (:meth:`~cpppms_ocp.params.Params.to_dict`).
    """

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    q_r: np.ndarray
    dq_r: np.ndarray
    theta: np.ndarray
    U: np.ndarray
    tensions: np.ndarray
    pressure: np.ndarray
    diverged: bool
    diverged_at: float | None
    reason: str
    metadata: dict

    def errors(self) -> tuple[np.ndarray, np.ndarray]:
        """``(q - q_r, dq - dq_r)``."""


_RESERVED = frozenset({"parts", "size", "names", "unpack", "extend", "_slices"})


class Layout:
    """Named slices of a packed vector (the single output of a fast Function).

    Parameters
    ----------
    parts : iterable of (str, int)
        Names and sizes, in packing order.

    Examples
    --------
    >>> L = Layout([("T", 5), ("P", 1)])
    >>> L.size, L.T, L.P
    (6, slice(0, 5, None), 5)
    """

    def __init__(self, parts: Iterable[tuple[str, int]]):
        self.parts = tuple((str(n), int(k)) for n, k in parts)
        self._slices: dict[str, Any] = {}
        i = 0
        for name, k in self.parts:
            if name in _RESERVED or name in self._slices:
                raise ValueError(f"layout part name {name!r} is reserved or repeated")
            self._slices[name] = i if k == 1 else slice(i, i + k)
            i += k
        self.size = i
        self.__dict__.update(self._slices)  # plain attributes: fast in hot loops

    def __contains__(self, name: str) -> bool:
        return name in self._slices

    def names(self) -> tuple[str, ...]:
        """Names of the parts in packing order."""
        return tuple(n for n, _ in self.parts)

    def unpack(self, vector: np.ndarray) -> dict[str, Any]:
        """``{name: value}`` of a packed numeric vector (floats for size-1 parts)."""
        out = {}
        for name, k in self.parts:
            v = vector[self._slices[name]]
            out[name] = float(v) if k == 1 else v
        return out

    def extend(self, parts: Iterable[tuple[str, int]]) -> Layout:
        """This layout followed by ``parts``."""
        return Layout(self.parts + tuple(parts))


def save_folder(folder: str | os.PathLike) -> Path:
    """``folder`` as a Path, created."""
    path = Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    return path
