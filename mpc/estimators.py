"""State and disturbance estimation from raw measurements (issue 15, deliver 2).

:class:`ExtendedKalmanFilter`: a discrete EKF on the smooth plant model, augmented
with disturbance states, one ``casadi.Function`` built once (predict over a control
step, then update with a :class:`~mpc.sensors.Measurement`).

Augmented state ``xi`` (17):

- ``x`` (9): ``q, dq, P`` as the plant's state;
- ``d`` (4): a generalised-force offset on each DOF (N m, N m, N m, N), entering
  ``M ddq = H f - bias + d``;
- ``d_m`` (1): a muscle-force offset (N), entering like the support force
  (``+ H[:, 5] d_m``);
- ``b`` (3): the IMU's body-rate bias (rad/s).

Process model over one control step ``dt``: RK4 on the smooth model
(``CpppmsModel.tensions_smooth``) with the commanded winch ramp ``theta + dtheta t``
and valve voltage held, the disturbances and the bias as random walks.
Measurement model: load-cell tensions (smooth law), support length, pressure, IMU
orientation, and IMU body rates ``R^T J_r dq + b``; the winch angles are the
commanded ramp (the winches follow it), so they are an input, not a measurement.

Tuning (:class:`EKFOptions`): the measurement covariance is the sensors' own
(:class:`~mpc.sensors.RigSensorOptions`); the process noise is a white generalised
acceleration on each DOF and a white pressure rate (the model's error between two
samples), and random-walk rates of the disturbances and of the bias. The covariance
is propagated with ``exp(dt J)`` to second order (``J`` the model's Jacobian at the
step's start) and updated in the Joseph form, so it stays symmetric positive
definite.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import option, options_class

from .sensors import Measurement, RigSensorOptions

__all__ = ["EKFOptions", "ExtendedKalmanFilter", "NX_AUG"]

#: size of the augmented state [x (9), d (4), d_m, b (3)]
NX_AUG = 17


@options_class
class EKFOptions:
    """Tuning of :class:`ExtendedKalmanFilter` (module docstring).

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
    measurement: str = option("sensors", kind="choice", choices=("sensors", "state"))
    compile: bool | None = option(None, kind="bool", none_ok=True)


class ExtendedKalmanFilter:
    """EKF on the smooth model augmented with disturbances (module docstring).

    Parameters
    ----------
    model : CpppmsModel
        The estimator's model (nominal parameters).
    sensors : RigSensorOptions, optional
        The sensors' noise (the measurement covariance); default the rig's defaults.
    **options
        :class:`EKFOptions`; unknown names raise :class:`OptionError`.

    Attributes
    ----------
    step_function : casadi.Function
        ``(xi, Pc, theta, dtheta, U, y) -> (xi+, Pc+)``: predict over ``dt`` with the
        commanded winch ramp and voltage, then update with ``y``
        (:meth:`measurement_vector`: 13 or 9 values); ``Pc`` the covariance
        (17 x 17).
    n_y : int
        Size of ``y``.
    update_times : list of float
        Wall time of each :meth:`update` (s).
    """

    def __init__(self, model: CpppmsModel, sensors: RigSensorOptions | None = None, **options):
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        unknown = set(options) - set(EKFOptions.names())
        if unknown:
            raise OptionError(
                f"unknown option(s) {sorted(unknown)} for ExtendedKalmanFilter; valid "
                f"options: {', '.join(EKFOptions.names())}"
            )
        self.model = model
        self.options = o = EKFOptions(**options)
        self.sensors = sensors if sensors is not None else RigSensorOptions()
        self.step_function = self._build()
        compiled = have_compiler() if o.compile is None else o.compile
        self._step = BufferedFunction(
            compile_function(self.step_function) if compiled else self.step_function
        )
        self.xi = np.zeros(NX_AUG)
        self.cov = np.eye(NX_AUG)
        self.update_times: list[float] = []

    # ------------------------------------------------------------------ model
    def _build(self) -> ca.Function:
        """The model parts as SX Functions (prediction and its Jacobian, the
        measurement and its Jacobian), the covariance algebra as dense MX operations
        around them: compact generated code (loops, not 17^3 unrolled products)."""
        m, o, s = self.model, self.options, self.sensors
        xi = ca.SX.sym("xi", NX_AUG)
        theta0, dtheta, U = ca.SX.sym("theta", 5), ca.SX.sym("dtheta", 5), ca.SX.sym("U")

        def f(z, t):
            dx = m.ode_disturbed(z[:9], ca.vertcat(theta0 + dtheta * t, U), z[9:14])
            return ca.vertcat(dx, ca.DM.zeros(8))

        h = o.dt
        k1 = f(xi, 0.0)
        k2 = f(xi + 0.5 * h * k1, 0.5 * h)
        k3 = f(xi + 0.5 * h * k2, 0.5 * h)
        k4 = f(xi + h * k3, h)
        xi_pred = xi + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        # the covariance's transition: exp(h J) to second order, J the model's Jacobian
        # at the step's start (the step is short against the model's time constants:
        # |lambda| h is about 0.3 for the fastest cable mode at 1 ms)
        predict = ca.Function(
            "ekf_predict", [xi, theta0, dtheta, U], [xi_pred, ca.jacobian(f(xi, 0.0), xi)]
        )

        def measure(z):
            q, dq, P = z[:4], z[4:8], z[8]
            if o.measurement == "state":
                return z[:9]
            theta = theta0 + dtheta * h
            rates = m.rotation(q).T @ m.jacobian_r(q) @ dq + z[14:17]
            return ca.vertcat(m.tensions_smooth(q, dq, theta), q[3], P, q[:3], rates)

        meas = ca.Function(
            "ekf_measure", [xi, theta0, dtheta], [measure(xi), ca.jacobian(measure(xi), xi)]
        )
        q_sd = np.r_[
            np.zeros(4),
            np.asarray(o.accel_sigma) * h,
            o.pressure_rate_sigma * h,
            np.asarray(o.force_rate_sigma) * np.sqrt(h),
            o.muscle_rate_sigma * np.sqrt(h),
            np.full(3, o.bias_rate_sigma * np.sqrt(h)),
        ]
        if o.measurement == "state":
            # exact: a small variance keeps the update well posed
            r_sd = np.r_[np.full(4, 1e-7), np.full(4, 1e-5), 1.0]
        else:
            r_sd = np.r_[
                np.full(5, s.load_cell_sigma), s.length_sigma, s.pressure_sigma,
                np.full(3, s.imu_angle_sigma), np.full(3, s.imu_rate_sigma),
            ]  # fmt: skip
            # an ideal sensor still gets a small variance: the update stays well posed
            floor = np.r_[np.full(5, 1e-3), 1e-6, 1.0, np.full(3, 1e-5), np.full(3, 1e-4)]
            r_sd = np.maximum(r_sd, floor)
        self.n_y = ny = len(r_sd)
        Qd = ca.DM(np.diag(q_sd**2))
        Rm = ca.DM(np.diag(r_sd**2))
        I17 = ca.DM.eye(NX_AUG)

        xm, Pc = ca.MX.sym("xi", NX_AUG), ca.MX.sym("Pc", NX_AUG, NX_AUG)
        thm, dthm, Um, y = (
            ca.MX.sym("theta", 5),
            ca.MX.sym("dtheta", 5),
            ca.MX.sym("U"),
            ca.MX.sym("y", ny),
        )
        x_pred, J = predict(xm, thm, dthm, Um)
        F = I17 + h * J + (0.5 * h * h) * ca.mtimes(J, J)
        P_pred = ca.mtimes([F, Pc, F.T]) + Qd
        y_pred, Hm = meas(x_pred, thm, dthm)
        PHt = ca.mtimes(P_pred, Hm.T)
        S = ca.mtimes(Hm, PHt) + Rm
        K = ca.solve(S, PHt.T).T  # P H^T S^-1 (S, P symmetric)
        xi_new = x_pred + ca.mtimes(K, y - y_pred)
        IKH = I17 - ca.mtimes(K, Hm)
        P_new = ca.mtimes([IKH, P_pred, IKH.T]) + ca.mtimes([K, Rm, K.T])
        P_new = 0.5 * (P_new + P_new.T)
        return ca.Function(
            "ekf_step",
            [xm, Pc, thm, dthm, Um, y],
            [xi_new, P_new],
            ["xi", "Pc", "theta", "dtheta", "U", "y"],
            ["xi_next", "Pc_next"],
        )

    # ------------------------------------------------------------------ run
    def reset(self, x0, *, sigma=None) -> None:
        """Start from the state ``x0`` (9), zero disturbances and bias, with the
        initial covariance of :class:`EKFOptions` (or ``sigma``, 17 standard
        deviations)."""
        x0 = self.model.check_x(x0)
        self.xi = np.r_[x0, np.zeros(NX_AUG - 9)]
        o = self.options
        if sigma is None:
            scale = np.r_[
                np.full(4, 1e-3), np.full(4, 1e-2), 1e3, np.full(5, 1.0), np.full(3, 1e-3)
            ]
            sigma = scale * np.r_[np.ones(9), np.full(5, o.initial_sigma), np.ones(3)]
        sigma = np.asarray(sigma, dtype=float).reshape(NX_AUG)
        if not (np.all(np.isfinite(sigma)) and np.all(sigma > 0)):
            raise OptionError(f"sigma = {sigma.tolist()} must be 17 finite values > 0")
        self.cov = np.diag(sigma**2)
        self.update_times = []

    def update(self, theta, dtheta, U: float, measurement: Measurement) -> np.ndarray:
        """One step: predict over ``dt`` with the winch ramp ``theta`` (rad),
        ``dtheta`` (rad/s) and voltage ``U`` (V) applied since the last update, then
        correct with ``measurement``; returns the estimated state (9)."""
        y = self.measurement_vector(measurement)
        if not np.all(np.isfinite(y)):
            raise OptionError(f"measurement = {y.tolist()} has a value that is not finite")
        t0 = time.perf_counter()
        xi, cov = self._step(self.xi, self.cov.ravel(order="F"), theta, dtheta, U, y)
        self.update_times.append(time.perf_counter() - t0)
        if not (np.all(np.isfinite(xi)) and np.all(np.isfinite(cov))):
            raise FloatingPointError("the EKF diverged: its state or covariance is not finite")
        self.xi, self.cov = xi, cov.reshape(NX_AUG, NX_AUG, order="F")
        return xi[:9].copy()

    def measurement_vector(self, measurement: Measurement) -> np.ndarray:
        """What the update reads of ``measurement``: ``[tensions (5), h1, pressure,
        orientation (3), body_rates (3)]`` (``measurement = "sensors"``) or the state
        (9, ``"state"``)."""
        if self.options.measurement == "state":
            if measurement.state is None:
                raise OptionError(
                    "measurement = 'state' needs the full state: the 'ideal' sensors "
                    "give it, the 'rig' sensors do not (use measurement = 'sensors')"
                )
            return np.asarray(measurement.state, dtype=float)
        return np.r_[
            measurement.tensions, measurement.h1, measurement.pressure,
            measurement.orientation, measurement.body_rates,
        ]  # fmt: skip

    @property
    def state(self) -> np.ndarray:
        """The estimated plant state (9)."""
        return self.xi[:9].copy()

    @property
    def disturbance(self) -> np.ndarray:
        """The estimated generalised-force offsets (4) and muscle-force offset."""
        return self.xi[9:14].copy()

    @property
    def rate_bias(self) -> np.ndarray:
        """The estimated IMU body-rate bias (3, rad/s)."""
        return self.xi[14:17].copy()
