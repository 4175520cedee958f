"""The one result type of every allocation method."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from ..io import atomic_write_json
from ..results import Result, Status, save_folder

__all__ = ["AllocationResult", "AllocationStatus"]

#: The allocation's statuses are the toolkit's one :class:`~cpppms_ocp.results.Status`.
AllocationStatus = Status


@dataclass(frozen=True, kw_only=True)
class AllocationResult(Result):
    """Result of one allocation; every method returns this type.

    Attributes
    ----------
    tensions : ndarray (5,)
        Cable tensions T_1..T_5 (N).
    theta : ndarray (5,)
        Pulley angles giving those tensions by the inverse cable law (rad).
    pressure : float
        Absolute muscle pressure (Pa).
    support_force : float
        Net support push f_p (N).
    status : Status
        OPTIMAL, INFEASIBLE (least violation) or SOLVER_FAILED.
    residual : ndarray (4,)
        ``H f - w`` (N m, N m, N m, N).
    residual_norm : float
        Euclidean norm of ``residual``.
    active : dict
        Active bounds by actuator name, e.g. ``{"cable 3": "upper"}``.
    iterations : int
        Solver iterations (1 for the closed-form path).
    solve_time : float
        Wall time of the solve (s).
    message : str
        Human-readable outcome in physical units.
    method : str
        ``"nlp"``, ``"qp/<backend>"`` or ``"realtime"``.
    cost : float
        Objective value: ``1/2 sum w_i (y_i - 1)^2``, or the objective of a
        built-in or user-written NLP.
    w : ndarray (4,)
        The demanded generalized force.
    """

    tensions: np.ndarray
    theta: np.ndarray
    pressure: float
    support_force: float
    status: Status
    residual: np.ndarray
    residual_norm: float
    active: dict[str, str]
    iterations: int
    solve_time: float
    message: str
    method: str
    cost: float
    w: np.ndarray = field(repr=False)

    @property
    def success(self) -> bool:
        """True when the status is OPTIMAL."""
        return self.status is Status.OPTIMAL

    @property
    def forces(self) -> np.ndarray:
        """Actuator forces ``f = [T_1..T_5, f_p]`` (N)."""
        return np.append(self.tensions, self.support_force)

    def summary(self) -> str:
        """Method, outcome, tensions and pressure in physical units."""
        T = ", ".join(f"{v:.2f}" for v in self.tensions)
        return (
            f"{self.method}: {self.message}\n"
            f"  tensions [{T}] N, pressure {self.pressure:.1f} Pa, "
            f"support force {self.support_force:.2f} N\n"
            f"  |H f - w| = {self.residual_norm:.2e}, {self.iterations} iterations, "
            f"{self.solve_time * 1e6:.0f} us"
        )

    def save(self, folder: str | os.PathLike) -> list[str]:
        """Write ``allocation.json`` into ``folder``; returns the file written."""
        path = save_folder(folder) / "allocation.json"
        atomic_write_json(
            path,
            {
                "status": self.status.value,
                "message": self.message,
                "method": self.method,
                "tensions": self.tensions,
                "theta": self.theta,
                "pressure": self.pressure,
                "support_force": self.support_force,
                "residual": self.residual,
                "residual_norm": self.residual_norm,
                "active": self.active,
                "iterations": self.iterations,
                "solve_time": self.solve_time,
                "cost": self.cost,
                "w": self.w,
            },
        )
        return [str(path)]
