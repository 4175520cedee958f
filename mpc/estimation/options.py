"""Typed options of the estimators (:class:`EKFOptions`, :class:`MHEOptions`)."""

from __future__ import annotations

from typing import Literal, get_args

from cpppms_ocp.options import option, options_class

__all__ = [
    "ARRIVALS",
    "MEASUREMENTS",
    "MHE_MODES",
    "WINCH_INPUTS",
    "EKFOptions",
    "MHEOptions",
]

Measurement = Literal["sensors", "state"]
MHEMode = Literal["rti", "converged"]
Arrival = Literal["ekf", "fixed"]
WinchInput = Literal["encoders", "command"]
MEASUREMENTS, MHE_MODES, ARRIVALS = get_args(Measurement), get_args(MHEMode), get_args(Arrival)
WINCH_INPUTS = get_args(WinchInput)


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
    pressure_offset_rate_sigma : float
        Random-walk rate of the pressure-rate offset ``d_P`` (Pa/s/s^0.5). It has
        to follow the valve's dead zone (0.3 V in the rig study: the flow's offset
        steps by up to ``0.3 V x dP/dU`` whenever the voltage crosses zero) and a
        flow law 10 % off: at 2e5 the NIS monitor judged the pressure sensor faulty
        on the dead zone (closed loop, PD and NMPC), at 2e6 on a +-10 % parameter
        error (the NMPC, Monte-Carlo seed 0); 5e6 by default.
    bias_rate_sigma : float
        Random-walk rate of the IMU rate bias (rad/s/s^0.5).
    initial_sigma : float
        Initial standard deviation of the generalised-force offsets (N m, N); the
        pressure-rate offset's is ``1e4`` times it (Pa/s).
    stiffness_sigma : float
        Initial standard deviation of ``kappa`` (the cables' relative stiffness
        error, dimensionless).
    stiffness_rate_sigma : float
        Random-walk rate of ``kappa`` (1/s^0.5).
    load_cell_offsets : bool
        Estimate a zero offset per load cell (5 more states, random walks).
    offset_sigma : float
        Initial standard deviation of each load-cell offset (N).
    offset_rate_sigma : float
        Random-walk rate of each load-cell offset (N/s^0.5).
    winch_input : {"encoders", "command"}
        The winch angles the model is driven with: the encoders' readings (the
        ramp between two readings, their quantisation folded into the noise), or
        the commanded ramp (a rig without encoders: the servos are taken to follow).
    gate : float
        Innovation gate (standard deviations): a reading whose innovation exceeds
        it is not used at that update (counted); 0: no gate.
    nis_window : float
        Window of the NIS monitor (s): a channel whose normalised innovations
        summed over it exceed their chi-square bound is reported faulty
        (``Status.FAULT``) and left out until they return within it.
    false_alarm : float
        Probability that a healthy channel exceeds the monitor's bound in one
        window, in (0, 0.1).
    stale : float
        A channel with no reading for this long (s) is reported faulty.
    stuck_samples : int
        A noisy channel that delivers the same value this many times in a row is
        reported stuck (0: no such test).
    latch_ratio : float
        A channel whose innovations exceed their bound this many times over stays
        left out until ``clear_faults`` (a biased channel's innovations shrink once
        it is left out); one that exceeds it by less is judged again at every check.
    fault_warmup : float
        The monitor judges no channel for this long (s) after the filter starts:
        the innovations of its first instants carry the start's error and the
        disturbances not yet estimated (a +-10 % parameter error flagged channels
        within 15 ms otherwise, for good).
    measurement : {"sensors", "state"}
        What the update reads: the sensors' values (13: load cells, support length,
        pressure, IMU orientation and body rates; the encoders drive the model),
        or the full state the ``"ideal"`` measurement model gives (9; the filter
        then estimates the disturbances: a disturbance observer for the
        offset-free controllers).
    compile : bool or None
        Compile the step with the system C compiler (default: if one is found).
    """

    dt: float = option(1e-3, gt=0.0, unit="s")
    accel_sigma: tuple[float, ...] = option((2.0, 2.0, 2.0, 0.5), kind="vector", size=4, gt=0.0)
    pressure_rate_sigma: float = option(2e4, gt=0.0, unit="Pa/s")
    force_rate_sigma: tuple[float, ...] = option(
        (2.0, 2.0, 2.0, 200.0), kind="vector", size=4, gt=0.0
    )
    pressure_offset_rate_sigma: float = option(5e6, gt=0.0)
    bias_rate_sigma: float = option(1e-3, gt=0.0)
    initial_sigma: float = option(10.0, gt=0.0)
    stiffness_sigma: float = option(0.1, gt=0.0)
    stiffness_rate_sigma: float = option(1e-3, ge=0.0)
    load_cell_offsets: bool = option(False, kind="bool")
    offset_sigma: float = option(3.0, gt=0.0, unit="N")
    offset_rate_sigma: float = option(0.01, ge=0.0)
    winch_input: str = option("encoders", kind="choice", choices=WINCH_INPUTS)
    gate: float = option(6.0, ge=0.0)
    nis_window: float = option(0.2, gt=0.0, le=10.0, unit="s")
    false_alarm: float = option(1e-6, gt=0.0, lt=0.1)
    stale: float = option(0.1, gt=0.0, unit="s")
    stuck_samples: int = option(10, kind="int", ge=0)
    latch_ratio: float = option(2.0, ge=1.0)
    fault_warmup: float = option(0.5, ge=0.0, unit="s")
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
        Samples in the window (>= 2); 25 at 1 ms spans a period of the cables'
        46 Hz mode.
    mode : {"rti", "converged"}
        One Gauss-Newton step per update from the shifted window (a real-time
        iteration), or Gauss-Newton iterations with the exact derivatives to
        convergence (the optimum of the window's NLP,
        :attr:`~mpc.estimation.MovingHorizonEstimator.nlp`).
    arrival : {"ekf", "fixed"}
        The arrival cost: the filtered estimate and covariance of the EKF that runs
        beside the window at the window's first sample (the filtering arrival
        cost), or that mean with the initial covariance held.
    max_iter : int
        Iteration limit of ``"converged"`` (>= 1); an update that reaches it reports
        ``Status.ITERATION_LIMIT``.
    tol : float
        ``"converged"`` stops when the largest step entry is below
        ``tol (1 + max |X|)``.
    """

    horizon: int = option(25, kind="int", ge=2, le=200)
    mode: str = option("rti", kind="choice", choices=MHE_MODES)
    arrival: str = option("ekf", kind="choice", choices=ARRIVALS)
    max_iter: int = option(20, kind="int", ge=1)
    tol: float = option(1e-10, gt=0.0)
