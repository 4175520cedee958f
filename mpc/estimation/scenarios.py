"""A recorded scenario for the estimators: the open-loop rig.

:func:`open_loop_rig` moves the winches open loop around the home pose (a slow
sinusoid, the same shape for every run) on a plant whose spring is stiffer than the
model's (optionally with winch servos that lag their command), and samples the rig's
sensors (:class:`~mpc.estimation.Sensors`, ``"rig"``, any of their options) at the
end of every step. The estimators' example (examples/ekf_rig.py), their
tests, the C packages' EKF check and benchmarks/estimators.py all run on it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from cpppms_ocp.allocation import Allocator, static_demand
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import check_number, checked_keywords

from ..plant import Plant
from .ekf import ExtendedKalmanFilter
from .sensors import Measurement, RigSensorOptions, Sensors

__all__ = [
    "Consistency",
    "OpenLoopRig",
    "RigSample",
    "WINCH_SHAPE",
    "filter_consistency",
    "open_loop_rig",
]

#: the winches' relative motion: theta_i = theta_hold_i + 0.16 sin(pi t) WINCH_SHAPE_i
WINCH_SHAPE = np.array([1.0, -1.0, 0.5, -0.5, 0.2])


@dataclass(frozen=True)
class RigSample:
    """One control step of :func:`open_loop_rig`.

    Attributes
    ----------
    theta, dtheta : ndarray (5,)
        The commanded winch ramp over the step: angles at its start (rad) and rate
        (rad/s) (the winches' actual angles are the encoders', in ``measurement``).
    x : ndarray (9,)
        The plant's state at the step's end.
    measurement : Measurement
        The rig's sensors at the step's end.
    """

    theta: np.ndarray
    dtheta: np.ndarray
    x: np.ndarray
    measurement: Measurement


@dataclass(frozen=True)
class OpenLoopRig:
    """The run of :func:`open_loop_rig`.

    Attributes
    ----------
    x0 : ndarray (9,)
        The plant's state at the start: home, at rest, the muscle at the pressure that
        holds the model statically.
    samples : list of RigSample
        One per control step.
    plant_model : CpppmsModel
        The plant's model (the stiffer spring).
    sensors : Sensors
        The rig's sensors, after the run (``bias`` is the IMU's rate bias drawn).
    """

    x0: np.ndarray
    samples: list[RigSample]
    plant_model: CpppmsModel
    sensors: Sensors


@checked_keywords
def open_loop_rig(
    model: CpppmsModel, steps: int, *, dt: float = 1e-3, seed: int = 1,
    spring_scale: float = 1.1, winch_lag: float = 0.0, winch_rate_limit: float | None = None,
    sensor_options: dict | None = None,
) -> OpenLoopRig:  # fmt: skip
    """The open-loop rig scenario (module docstring).

    Parameters
    ----------
    model : CpppmsModel
        The estimator's (nominal) model: the start holds it statically.
    steps : int
        Control steps, >= 1.
    dt : float
        Control step (s), > 0.
    seed : int
        Seed of the sensors' noise and of the IMU's bias.
    spring_scale : float
        The plant's spring stiffness over the model's, > 0 (1.1: 10 % stiffer, a
        constant force on the support axis of about 65 N at home).
    winch_lag : float
        The plant's winch servos' time constant (s, :class:`~mpc.plant.Plant`); 0:
        they follow the command.
    winch_rate_limit : float, optional
        Their largest rate (rad/s, with a ``winch_lag``).
    sensor_options : dict, optional
        More :class:`~mpc.estimation.RigSensorOptions` (rates, delays, offsets,
        faults; the seed is ``seed``).

    Returns
    -------
    OpenLoopRig
    """
    if not isinstance(model, CpppmsModel):
        raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
    steps = check_number("steps", steps, ge=1, integer=True)
    dt = check_number("dt", dt, unit="s", gt=0.0)
    spring_scale = check_number("spring_scale", spring_scale, gt=0.0)
    p = model.params
    plant_model = CpppmsModel(dataclasses.replace(p, k_s=spring_scale * p.k_s))
    q0 = model.home
    hold = Allocator(model).solve(q0, np.zeros(4), static_demand(model, q0))
    x = np.r_[q0, np.zeros(4), hold.pressure]
    plant = Plant(plant_model, winch_lag=winch_lag, winch_rate_limit=winch_rate_limit)
    step = plant.stepper(dt, "feedforward")
    sensors = Sensors(plant_model, "rig", **{**(sensor_options or {}), "seed": seed})
    x0, samples = x.copy(), []
    xp = plant.initial_state(x, hold.theta)
    for k in range(steps):
        t = k * dt
        theta = hold.theta + 0.16 * np.sin(np.pi * t) * WINCH_SHAPE
        dtheta = 0.5 * np.cos(np.pi * t) * WINCH_SHAPE
        xp = np.array(step(xp, theta, dtheta, 0.0, np.zeros(2))[0])
        x = xp[:9]
        actual = plant.winch_angles(xp, theta + dtheta * dt)
        samples.append(RigSample(theta, dtheta, x, sensors.measure(t + dt, x, actual)))
    return OpenLoopRig(x0, samples, plant_model, sensors)


@dataclass(frozen=True)
class Consistency:
    """The EKF's consistency over seeded runs of :func:`open_loop_rig`
    (:func:`filter_consistency`).

    The NEES of the state is ``e^T P^-1 e`` with ``e = x - x_hat`` (9) and ``P`` the
    filter's covariance of ``x``; the NIS of an instant is the sum of its readings'
    normalised innovations (over ``m`` readings). For a consistent filter the
    average over ``R`` runs of the NEES at one instant is ``chi2(9 R) / R``
    distributed, of the NIS per reading ``chi2(m R) / (m R)``: the bands are their
    central ``level`` intervals (Bar-Shalom, Li and Kirubarajan, *Estimation with
    Applications to Tracking and Navigation*, 2001, sec. 5.4.2), here for the
    time average of those run averages (with ``m`` the readings per instant on
    average).

    Attributes
    ----------
    nees : ndarray (runs, steps)
        NEES at each instant (NaN while the filter initialises).
    nis, dof : ndarray (runs, steps)
        NIS and its readings at each instant.
    nees_mean : float
        The time-averaged NEES, averaged over the runs.
    nees_band : (float, float)
        Its band.
    nis_mean : float
        The NIS per reading, averaged over instants and runs.
    nis_band : (float, float)
        Its band.
    statuses : dict
        How often each estimator status was reported.
    """

    nees: np.ndarray
    nis: np.ndarray
    dof: np.ndarray
    nees_mean: float
    nees_band: tuple[float, float]
    nis_mean: float
    nis_band: tuple[float, float]
    statuses: dict

    @property
    def consistent(self) -> bool:
        """Both averages inside their bands."""
        lo, hi = self.nees_band
        a, b = self.nis_band
        return bool(lo <= self.nees_mean <= hi and a <= self.nis_mean <= b)


@checked_keywords
def filter_consistency(
    model: CpppmsModel, runs: int = 10, steps: int = 2000, *, dt: float = 1e-3,
    first_seed: int = 1, winch_lag: float = 0.0, winch_rate_limit: float | None = None,
    sensor_options: dict | None = None, estimator_options: dict | None = None,
    tare_samples: int = 0, level: float = 0.95,
) -> Consistency:  # fmt: skip
    """The EKF's NEES and NIS over ``runs`` seeded runs of :func:`open_loop_rig`
    (seeds ``first_seed, first_seed + 1, ...``), the filter started from the first
    readings (``reset(None)``) with the sensors' own options.

    Parameters
    ----------
    model : CpppmsModel
        The estimator's model.
    runs, steps : int
        Runs (>= 2) and control steps per run (>= 10).
    dt : float
        Control step (s).
    first_seed : int
        Seed of the first run.
    winch_lag, winch_rate_limit, sensor_options
        The plant's winch servos and the sensors (:func:`open_loop_rig`).
    estimator_options : dict, optional
        :class:`~mpc.estimation.EKFOptions` (``dt`` is ``dt``).
    tare_samples : int
        The load cells' calibration before each run (:meth:`Sensors.tare`, that
        many readings; its mean is the filter's ``load_cell_zero``); 0: none.
    level : float
        Probability of the bands, in (0, 1).

    Returns
    -------
    Consistency
    """
    runs = check_number("runs", runs, ge=2, integer=True)
    steps = check_number("steps", steps, ge=10, integer=True)
    level = check_number("level", level, gt=0.0, lt=1.0)
    tare_samples = check_number("tare_samples", tare_samples, ge=0, integer=True)
    sensors = RigSensorOptions(**(sensor_options or {}))
    ekf = ExtendedKalmanFilter(model, sensors, **{**(estimator_options or {}), "dt": dt})
    nees, nis, dof = (np.full((runs, steps), np.nan) for _ in range(3))
    statuses: dict[str, int] = {}
    for r in range(runs):
        rig = open_loop_rig(
            model, steps, dt=dt, seed=first_seed + r, winch_lag=winch_lag,
            winch_rate_limit=winch_rate_limit, sensor_options=sensor_options,
        )  # fmt: skip
        if tare_samples:
            ekf.load_cell_zero = rig.sensors.tare(tare_samples)[0]
        ekf.reset(None)
        for k, sample in enumerate(rig.samples):
            report = ekf.update(sample.theta, sample.dtheta, 0.0, sample.measurement)
            statuses[report.status.name] = statuses.get(report.status.name, 0) + 1
            if not report.ready:
                continue
            e = sample.x - ekf.state
            nees[r, k] = float(e @ np.linalg.solve(ekf.cov[:9, :9], e))
            nis[r, k], dof[r, k] = ekf.nis[-1]
    n = 9
    nees_mean = float(np.mean(np.nanmean(nees, axis=1)))
    a = (1.0 - level) / 2.0
    nees_band = (float(chi2.ppf(a, n * runs) / runs), float(chi2.ppf(1 - a, n * runs) / runs))
    counted = np.isfinite(nis) & (dof > 0)
    m = float(dof[counted].sum() / counted.sum() if counted.any() else 0.0)
    nis_mean = float(nis[counted].sum() / dof[counted].sum()) if counted.any() else math.nan
    dof_r = m * runs
    nis_band = (float(chi2.ppf(a, dof_r) / dof_r), float(chi2.ppf(1 - a, dof_r) / dof_r))
    return Consistency(nees, nis, dof, nees_mean, nees_band, nis_mean, nis_band, statuses)
