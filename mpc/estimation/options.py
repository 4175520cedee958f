"""Typed options of the estimators (:class:`EKFOptions`, :class:`MHEOptions`)."""

from __future__ import annotations

from typing import Literal, get_args

from cpppms_ocp.options import option, options_class

__all__ = ["ARRIVALS", "MEASUREMENTS", "MHE_MODES", "EKFOptions", "MHEOptions"]

Measurement = Literal["sensors", "state"]
MHEMode = Literal["rti", "converged"]
Arrival = Literal["ekf", "fixed"]
MEASUREMENTS, MHE_MODES, ARRIVALS = get_args(Measurement), get_args(MHEMode), get_args(Arrival)


@options_class
class EKFOptions:
    """Tuning of :class:`~mpc.estimation.ExtendedKalmanFilter` (docs/estimation.md).

    Attributes
    ----------
    dt : float
        Control step between updates (s).
    accel_sigma : 4 floats
        Process noise: white generalised acceleration per DOF, standard deviation
        over one step (rad/s^2, rad/s^2, rad/s^2, m/s^2).
    pressure_rate_sigma : float
        Process noise: white pressure rate (Pa/s).
    force_rate_sigma : 4 floats
        Random-walk rate of the generalised-force offsets (N m/s^0.5, N/s^0.5).
    muscle_rate_sigma : float
        Random-walk rate of the muscle-force offset (N/s^0.5).
    bias_rate_sigma : float
        Random-walk rate of the IMU rate bias (rad/s/s^0.5).
    initial_sigma : float
        Initial standard deviation of the disturbances in their units (N m, N) and of
        the state (its own units, times 1e-3).
    stiffness_sigma : float
        Initial standard deviation of ``kappa`` (the cables' relative stiffness
        error, dimensionless).
    stiffness_rate_sigma : float
        Random-walk rate of ``kappa`` (1/s^0.5).
    measurement : {"sensors", "state"}
        What the update reads: the sensors' values (13: load cells, support length,
        pressure, IMU orientation and body rates), or the full state the ``"ideal"``
        measurement model gives (9; the filter then estimates the disturbances: a
        disturbance observer for the offset-free controllers).
    compile : bool or None
        Compile the step with the system C compiler (default: if one is found).
    """

    dt: float = option(1e-3, gt=0.0, unit="s")
    accel_sigma: tuple[float, ...] = option((2.0, 2.0, 2.0, 0.5), kind="vector", size=4, gt=0.0)
    pressure_rate_sigma: float = option(2e4, gt=0.0, unit="Pa/s")
    force_rate_sigma: tuple[float, ...] = option(
        (20.0, 20.0, 20.0, 200.0), kind="vector", size=4, gt=0.0
    )
    muscle_rate_sigma: float = option(50.0, gt=0.0)
    bias_rate_sigma: float = option(1e-3, gt=0.0)
    initial_sigma: float = option(10.0, gt=0.0)
    stiffness_sigma: float = option(0.1, gt=0.0)
    stiffness_rate_sigma: float = option(1e-3, ge=0.0)
    measurement: str = option("sensors", kind="choice", choices=MEASUREMENTS)
    compile: bool | None = option(None, kind="bool", none_ok=True)


@options_class
class MHEOptions(EKFOptions):
    """Options of :class:`~mpc.estimation.MovingHorizonEstimator`: the model's and
    noise tuning of :class:`EKFOptions` (the stage weights are the inverse standard
    deviations), and

    Attributes
    ----------
    horizon : int
        Samples in the window (>= 2).
    mode : {"rti", "converged"}
        One Gauss-Newton step per update from the shifted window (a real-time
        iteration), or Gauss-Newton iterations with the exact derivatives to
        convergence (the optimum of the window's NLP,
        :attr:`~mpc.estimation.MovingHorizonEstimator.nlp`).
    arrival : {"ekf", "fixed"}
        The arrival cost's covariance: propagated by an EKF step as the oldest
        sample leaves the window (the filtering arrival cost), or held at the
        initial one.
    max_iter : int
        Iteration limit of ``"converged"`` (>= 1); an update that reaches it reports
        ``Status.ITERATION_LIMIT``.
    tol : float
        ``"converged"`` stops when the largest step entry is below
        ``tol (1 + max |X|)``.
    """

    horizon: int = option(10, kind="int", ge=2)
    mode: str = option("rti", kind="choice", choices=MHE_MODES)
    arrival: str = option("ekf", kind="choice", choices=ARRIVALS)
    max_iter: int = option(20, kind="int", ge=1)
    tol: float = option(1e-10, gt=0.0)
