"""What every estimator is: the :class:`Estimator` protocol, its per-update
:class:`EstimatorReport`, and :class:`StateFeedback`, the identity estimator.

The simulator runs one loop for every controller: the plant, the sensors
(:class:`~mpc.estimation.Sensors`), an estimator, the controller. Full-state feedback
(the paper's study) is the :class:`StateFeedback` estimator on the ideal sensors, so
the loop has no special case for "no estimator".

An update never raises for bad data. A missing reading (NaN: the sensor did not
sample at that instant, or its sample was lost) is simply not used. A reading
outside its sensor's range, or an input that is not finite, gives
``Status.REJECTED`` (the reading is left out, or the estimate held); a sensor whose
readings disagree with the rest beyond chance, or that stopped delivering, gives
``Status.FAULT`` (it is left out, the report names it, the estimate goes on from
the others); a covariance or estimate that is no longer finite gives
``Status.DIVERGED`` (the last finite estimate is kept); an iterative estimator
stopped at its limit gives ``Status.ITERATION_LIMIT``. Wrong shapes and types are
caller errors (:class:`~cpppms_ocp.errors.ModelInputError`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from cpppms_ocp.model import DISTURBANCE, CpppmsModel
from cpppms_ocp.results import Status

from .sensors import Measurement

__all__ = ["Estimator", "EstimatorReport", "StateFeedback"]


@dataclass(frozen=True, kw_only=True)
class EstimatorReport:
    """The outcome of one estimator update.

    Attributes
    ----------
    status : Status
        OPTIMAL (the readings that arrived were used), REJECTED (some were refused:
        outside their range; or the inputs were not finite and the estimate is
        held), FAULT (a sensor is judged faulty and left out: ``faults``),
        DIVERGED (the estimate or its covariance is no longer finite: the last
        finite estimate is kept), ITERATION_LIMIT (an iterative estimator stopped
        at its limit; its last iterate is the estimate).
    state : ndarray (9,)
        The estimated plant state ``[q, dq, P]`` (rad, m, rad/s, m/s, Pa).
    disturbance : ndarray (6,)
        The estimated disturbance ``[d (4: N m, N m, N m, N), d_P (Pa/s), kappa]``
        of :meth:`~cpppms_ocp.model.CpppmsModel.ode_disturbed`
        (:data:`~cpppms_ocp.model.DISTURBANCE`; zero for an estimator without
        disturbance states).
    update_time : float
        Wall time of the update (s).
    iterations : int
        Iterations of an iterative estimator (1 otherwise).
    message : str
        What was refused or failed, in physical units ('' when OPTIMAL).
    faults : tuple of str
        The channels judged faulty (``Status.FAULT``), by name.
    used : int
        Readings used by this update.
    covariance : ndarray (9, 9) or None
        The estimate's covariance of the plant state, where the estimator has one
        (the EKF's; None for the MHE and state feedback).
    ready : bool
        False while the estimator waits for its first readings: ``state`` is then
        provisional (the newest readings) and a loop holds its command
        (:func:`mpc.simulate.simulate` does).
    """

    status: Status
    state: np.ndarray
    disturbance: np.ndarray
    update_time: float
    iterations: int = 1
    message: str = ""
    faults: tuple[str, ...] = ()
    used: int = 0
    covariance: np.ndarray | None = None
    ready: bool = True

    @property
    def ok(self) -> bool:
        """True when the measurement was used (``status.ok``)."""
        return self.status.ok


@runtime_checkable
class Estimator(Protocol):
    """An estimator of the plant's state (and disturbance) from the sensors.

    Attributes
    ----------
    name : str
        Its name in reports.
    dt : float or None
        The step between updates it was built for (s); None: any.
    needs_state : bool
        It reads the full state of a measurement (``Measurement.state``, which
        only the ideal sensors give).
    estimates : bool
        It estimates (False: the measurement's state passed through, as
        :class:`StateFeedback`; a run reports no estimation errors).
    """

    name: str

    @property
    def dt(self) -> float | None: ...

    @property
    def needs_state(self) -> bool: ...

    @property
    def estimates(self) -> bool: ...

    def reset(self, x0=None) -> None:
        """Start afresh from the state ``x0`` (9), or (None) from the first
        measurements."""

    def update(self, theta, dtheta, U: float, measurement: Measurement) -> EstimatorReport:
        """One update: the commanded winch ramp ``theta + dtheta t`` (rad, rad/s)
        and the valve voltage ``U`` (V) applied since the last update, then
        ``measurement``."""

    def describe(self) -> dict[str, Any]:
        """Its kind and options (for logs and reports)."""


_ZERO_D = np.zeros(DISTURBANCE.size)


class StateFeedback:
    """The identity estimator: the state a measurement carries
    (``Measurement.state``, the ideal sensors'), passed through; no disturbance.

    Parameters
    ----------
    model : CpppmsModel, optional
        The model whose state ranges a state is checked against (its ``check_x``);
        default the default parameters.
    """

    name = "state feedback"
    dt = None
    needs_state = True
    estimates = False

    def __init__(self, model: CpppmsModel | None = None):
        self.model = model or CpppmsModel()
        self._x = np.full(9, np.nan)

    def reset(self, x0=None) -> None:
        """Start from the state ``x0`` (9; None: from the first measurement)."""
        self._x = np.full(9, np.nan) if x0 is None else self.model.check_x(x0).copy()

    def update(self, theta, dtheta, U: float, measurement: Measurement) -> EstimatorReport:
        """The measurement's state; a state that is not finite is REJECTED (the last
        one is held)."""
        t0 = time.perf_counter()
        x = measurement.state
        if x is None:
            raise TypeError(
                "StateFeedback reads the full state, which only the 'ideal' sensors give"
            )
        x = np.asarray(x, dtype=float)
        if x.shape != (9,) or not np.all(np.isfinite(x)):
            return EstimatorReport(
                status=Status.REJECTED, state=self._x.copy(), disturbance=_ZERO_D.copy(),
                update_time=time.perf_counter() - t0,
                message=f"state = {x.tolist()} is not 9 finite values",
            )  # fmt: skip
        self._x = x.copy()
        return EstimatorReport(
            status=Status.OPTIMAL, state=x.copy(), disturbance=_ZERO_D.copy(),
            update_time=time.perf_counter() - t0,
        )  # fmt: skip

    def describe(self) -> dict[str, Any]:
        """``{"estimator": "state feedback"}``."""
        return {"estimator": self.name}
