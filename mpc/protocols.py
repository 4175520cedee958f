"""What every controller is, and the types all controllers share.

- :class:`Controller`: the protocol the simulator, the study and the Monte-Carlo run
  (the SMC and PD of :mod:`mpc.controllers` and the NMPC of :mod:`mpc.nmpc`
  implement it; so can a user's controller);
- :class:`ControlCommand`: one step's output;
- :class:`DisturbanceFilter`: the first-order low-pass an offset-free controller
  puts between an estimator's disturbance and its law.

The estimators' protocol is :class:`mpc.estimation.Estimator`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from cpppms_ocp.results import Layout, Status

__all__ = ["COMMAND", "ControlCommand", "Controller", "DisturbanceFilter"]

#: the plant's command as C arrays carry it (``cmd[11]`` of the exported packages):
#: pulley angles (rad), their feed-forward rates (rad/s), valve voltage (V)
COMMAND = Layout([("theta", 5), ("dtheta", 5), ("U", 1)])


@dataclass
class ControlCommand:
    """One control step's output.

    Attributes
    ----------
    theta, dtheta : ndarray (5,)
        Pulley angles (rad) and their feed-forward rates (rad/s).
    U : float
        Valve voltage (V).
    w : ndarray (4,)
        Demanded generalized force (N m, N m, N m, N); NaN for a controller without
        one (the NMPC).
    pressure_ref : float
        Allocated pressure P_r (Pa).
    tensions : ndarray (5,)
        Allocated tensions (N).
    status : Status
        OPTIMAL, INFEASIBLE (least-violation allocation), ITERATION_LIMIT or
        SOLVER_FAILED.
    solve_time : float
        Wall time of the step (s).
    diagnostics : dict
        Controller-specific values (e.g. the sliding variable ``s``).
    """

    theta: np.ndarray
    dtheta: np.ndarray
    U: float
    w: np.ndarray
    pressure_ref: float
    tensions: np.ndarray
    status: Status
    solve_time: float
    diagnostics: dict = field(default_factory=dict)

    @property
    def u(self) -> np.ndarray:
        """Plant input ``[theta (5), U]``."""
        return np.append(self.theta, self.U)


@runtime_checkable
class Controller(Protocol):
    """A posture controller of the CPPPMS, as the simulator runs it.

    Attributes
    ----------
    name : str
        Its kind in reports (``"smc"``, ``"pd"``, ``"nmpc"``).
    model : CpppmsModel
        Its model (the plant may differ).
    sample_time : float or None
        Seconds between its samples, held in between by the simulator (a multiple
        of the control step); None: sampled every control step.
    offset_free : bool
        It reads an estimator's disturbance (``step(..., disturbance=)``); the loop
        then needs an estimator that estimates one.
    """

    name: str

    @property
    def sample_time(self) -> float | None: ...

    @property
    def offset_free(self) -> bool: ...

    def reset(self) -> None:
        """Start a run afresh (forget plans, filters, winch states)."""

    def step(self, t: float, x, reference, disturbance=None) -> ControlCommand:
        """The command at time ``t`` (s) from the state (or its estimate) ``x`` (9)
        along ``reference`` (a :class:`~cpppms_ocp.references.Reference` or
        ``(q_r, dq_r, ddq_r)``), with the estimated ``disturbance`` (5) or None."""

    def solve_times(self) -> list[float]:
        """Wall times of its solver calls since the last reset (s); empty for a
        controller without an iterative solver."""

    def describe(self) -> dict[str, Any]:
        """Its kind and options (for logs and reports)."""


class DisturbanceFilter:
    """First-order low-pass of a disturbance estimate, in continuous time:
    ``tau dv/dt = d - v``, discretised exactly over the time between calls.

    Parameters
    ----------
    tau : float
        Time constant (s), >= 0; 0 passes the estimate through.
    """

    def __init__(self, tau: float):
        self.tau = float(tau)
        self.reset()

    def reset(self) -> None:
        """Forget the state: the next estimate passes through."""
        self.value: np.ndarray | None = None
        self._t: float | None = None

    def __call__(self, t: float, d: np.ndarray) -> np.ndarray:
        """The filtered value at ``t`` (s) after the estimate ``d``; a call at an
        earlier time than the last starts afresh."""
        if self.value is None or self.tau == 0.0 or self._t is None or t < self._t:
            self.value = np.array(d, dtype=float)
        else:
            a = -math.expm1(-(t - self._t) / self.tau)
            self.value = self.value + a * (d - self.value)
        self._t = t
        return self.value
