"""The estimators' augmented model (issue 15, deliver 2), built once as SX Functions.

Augmented state ``xi`` (18, :data:`AUGMENTED`):

- ``x`` (9): ``q, dq, P`` as the plant's state;
- ``d`` (4): a generalised-force offset on each DOF (N m, N m, N m, N), entering
  ``M ddq = H f - bias + d``;
- ``d_m`` (1): a muscle-force offset (N), entering like the support force
  (``+ H[:, 5] d_m``);
- ``b`` (3): the IMU's body-rate bias (rad/s);
- ``kappa`` (1): the cables' relative stiffness error: the tensions are
  ``(1 + kappa) T(q, dq, theta)``, in the dynamics and in the load cells. Without it
  a 10 % error in E A biases the pose the filter reads from the load cells by up to
  2 mrad (docs/estimation.md); with the state measured (``measurement = "state"``) a
  force error is the disturbance's and ``kappa`` is held at 0.

Process model over one control step ``dt``: RK4 on the smooth model
(``CpppmsModel.tensions_smooth``) with the commanded winch ramp ``theta + dtheta t``
and valve voltage held, the disturbances and the bias as random walks.
Measurement model: load-cell tensions (smooth law), support length, pressure, IMU
orientation, and IMU body rates ``R^T J_r dq + b``; the winch angles are the
commanded ramp (the winches follow it), so they are an input, not a measurement.

Tuning (:class:`~mpc.estimation.EKFOptions`): the measurement covariance is the
sensors' own (:class:`~mpc.estimation.RigSensorOptions`); the process noise is a
white generalised acceleration on each DOF and a white pressure rate (the model's
error between two samples), and random-walk rates of the disturbances and of the
bias.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from cpppms_ocp.allocation.kernels import check_vector
from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.errors import ModelInputError, OptionError
from cpppms_ocp.model import RATE_LIMIT, CpppmsModel
from cpppms_ocp.options import unknown_names_error
from cpppms_ocp.results import Layout, Status

from .options import EKFOptions
from .sensors import Measurement, RigSensorOptions

__all__ = ["AUGMENTED", "NX_AUG", "AugmentedEstimate", "AugmentedModel", "augmented_model"]

#: the augmented state's parts (module docstring)
AUGMENTED = Layout([("x", 9), ("d", 4), ("d_m", 1), ("b", 3), ("kappa", 1)])
#: size of the augmented state
NX_AUG = AUGMENTED.size


@dataclass(frozen=True)
class AugmentedModel:
    """The estimators' augmented model (module docstring), built once.

    Attributes
    ----------
    step : casadi.Function
        ``(xi, theta, dtheta, U) -> xi_next``: RK4 over ``dt`` with the winch ramp.
    predict : casadi.Function
        ``(xi, theta, dtheta, U) -> (xi_next, J)``, ``J`` the ODE's Jacobian at
        ``xi`` (the covariance's transition).
    measure : casadi.Function
        ``(xi, theta, dtheta) -> (y, C)``: the measurement at the step's end and its
        Jacobian.
    ode : casadi.Function
        ``(xi, theta, U) -> dxi``: the augmented ODE (the winch angles at
        ``theta``), whose Jacobian ``predict`` gives.
    q_sd, r_sd : ndarray
        One-step process and measurement standard deviations (18, n_y).
    n_y : int
        Size of the measurement.
    """

    step: ca.Function
    predict: ca.Function
    measure: ca.Function
    ode: ca.Function
    q_sd: np.ndarray
    r_sd: np.ndarray
    n_y: int


def augmented_model(model: CpppmsModel, o: EKFOptions, s: RigSensorOptions) -> AugmentedModel:
    """The augmented model's SX Functions and noise levels (module docstring).

    Parameters
    ----------
    model : CpppmsModel
        The estimator's model.
    o : EKFOptions
        Step, process noise, measurement kind.
    s : RigSensorOptions
        The sensors' noise (the measurement covariance).

    Returns
    -------
    AugmentedModel
    """
    m, A = model, AUGMENTED
    xi = ca.SX.sym("xi", NX_AUG)
    theta0, dtheta, U = ca.SX.sym("theta", 5), ca.SX.sym("dtheta", 5), ca.SX.sym("U")

    def dynamics(z, t):
        """The ODE at ``z`` and time ``t`` into the step, and its parts."""
        q, dq, P = z[:4], z[4:8], z[8]
        T = m.tensions_smooth(q, dq, theta0 + dtheta * t)
        H = m.structure_matrix(q)
        forces = ca.vertcat((1 + z[A.kappa]) * T, m.support_force(q, P) + z[A.d_m])
        r = H @ forces - m.bias(q, dq) + z[A.d]
        M = m.mass_matrix(q)
        ddq = ca.solve(M, r)
        rhs = ca.vertcat(dq, ddq, m.pressure_rate(q, dq, P, U), ca.DM.zeros(NX_AUG - 9))
        return rhs, (q, T, H, r, M, ddq)

    def jacobian(z, k, parts):
        """The Jacobian of the ODE ``k`` at ``z`` by the model's structure: with
        ``M ddq = r``, ``d ddq = M^-1 (dr - d(M a)/dq|_(a = ddq) dq)``, and ``r``
        linear in ``d``, ``d_m`` and ``kappa`` (columns ``M^-1``, ``M^-1 H[:, 5]``,
        ``M^-1 H_c T``). The same matrix as ``ca.jacobian(k, z)`` (tested against
        finite differences) with fewer operations: no derivative runs through the
        solve."""
        q, T, H, r, M, ddq = parts
        a = ca.SX.sym("a", 4)
        dMa = ca.substitute(ca.jacobian(M @ a, q), a, ddq)
        dr = ca.jacobian(r, z[:9]) - ca.horzcat(dMa, ca.SX(4, 5))
        dd = ca.solve(M, ca.horzcat(dr, ca.SX.eye(4), H[:, 5], H[:, :5] @ T))
        J = ca.SX(NX_AUG, NX_AUG)
        J[0:4, 4:8] = ca.SX.eye(4)
        J[4:8, 0 : A.d_m + 1] = dd[:, : A.d_m + 1]  # x, d and d_m
        J[4:8, A.kappa] = dd[:, A.d_m + 1]
        J[8, 0:9] = ca.jacobian(k[8], z[:9])
        return J

    def f(z, t):
        return dynamics(z, t)[0]

    h = o.dt
    k1, parts = dynamics(xi, 0.0)
    k2 = f(xi + 0.5 * h * k1, 0.5 * h)
    k3 = f(xi + 0.5 * h * k2, 0.5 * h)
    k4 = f(xi + h * k3, h)
    xi_pred = xi + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function("est_step", [xi, theta0, dtheta, U], [xi_pred])
    # the covariance's transition: exp(h J) to second order, J the model's Jacobian
    # at the step's start (the step is short against the model's time constants:
    # |lambda| h is about 0.3 for the fastest cable mode at 1 ms)
    predict = ca.Function(
        "ekf_predict", [xi, theta0, dtheta, U], [xi_pred, jacobian(xi, k1, parts)]
    )
    ode = ca.Function("est_ode", [xi, theta0, U], [k1], ["xi", "theta", "U"], ["dxi"])

    def measure(z):
        q, dq, P = z[:4], z[4:8], z[8]
        if o.measurement == "state":
            return z[:9]
        theta = theta0 + dtheta * h
        rates = m.rotation(q).T @ m.jacobian_r(q) @ dq + z[A.b]
        T = (1 + z[A.kappa]) * m.tensions_smooth(q, dq, theta)
        return ca.vertcat(T, q[3], P, q[:3], rates)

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
        0.0 if o.measurement == "state" else o.stiffness_rate_sigma * np.sqrt(h),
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
    return AugmentedModel(step, predict, meas, ode, q_sd, r_sd, len(r_sd))


class AugmentedEstimate:
    """What the EKF and the MHE share: the augmented estimate ``self.xi``, the
    options and sensors they were built with, the checks of an update's data and
    what they report from the estimate."""

    model: CpppmsModel
    xi: np.ndarray
    _theta: np.ndarray | None
    estimates = True

    def _configure(self, model, sensors, options_class, options: dict):
        """Check the model and the option names; set the model and the sensors;
        return the options."""
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        if sensors is not None and not isinstance(sensors, RigSensorOptions):
            raise OptionError(
                f"sensors = {sensors!r} must be a RigSensorOptions (the noise the filter "
                f"expects: RigSensorOptions(load_cell_sigma=...)) or None (the rig's defaults)"
            )
        unknown = set(options) - set(options_class.names())
        if unknown:
            raise unknown_names_error(unknown, type(self).__name__, options_class.names())
        self.model = model
        self.sensors = sensors if sensors is not None else RigSensorOptions()
        return options_class(**options)

    def _init_estimate(self, model: CpppmsModel) -> None:
        self._ranges = self.reading_ranges()
        self._lo = [r[2] for r in self._ranges]
        self._hi = [r[3] for r in self._ranges]
        self._y_buf = np.zeros(len(self._ranges))
        self.xi = np.zeros(NX_AUG)
        self._theta = None  # the winch angles at the last update
        xi, th = ca.SX.sym("xi", NX_AUG), ca.SX.sym("theta", 5)
        A = AUGMENTED
        H_c = model.structure_matrix(xi[A.x][:4])[:, :5]
        force = H_c @ model.tensions_smooth(xi[:4], xi[4:8], th)
        #: ``(xi, theta) -> d`` (5): the disturbance an offset-free controller reads
        #: (:attr:`disturbance`) at an estimate and the winch angles
        self.disturbance_function = ca.Function(
            "estimate_disturbance",
            [xi, th],
            [ca.vertcat(xi[A.d] + xi[A.kappa] * force, xi[A.d_m])],
            ["xi", "theta"],
            ["d"],
        )
        compiled = have_compiler() if self.options.compile is None else self.options.compile
        fn = compile_function(self.disturbance_function) if compiled else self.disturbance_function
        self._disturbance = BufferedFunction(fn)

    # ------------------------------------------------------------------ protocol
    @property
    def dt(self) -> float:
        """The step between updates (s)."""
        return self.options.dt

    @property
    def needs_state(self) -> bool:
        """It reads the full state (``measurement = "state"``)."""
        return self.options.measurement == "state"

    def describe(self) -> dict:
        """Kind and options (for logs and reports)."""
        o = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.options.to_dict().items()}
        return {"estimator": self.name, **o}

    def measurement_vector(self, measurement: Measurement) -> np.ndarray:
        """What the update reads of ``measurement``: ``[tensions (5), h1, pressure,
        orientation (3), body_rates (3)]`` (``measurement = "sensors"``) or the state
        (9, ``"state"``)."""
        if not isinstance(measurement, Measurement):
            raise TypeError(f"measurement must be a Measurement, got {type(measurement).__name__}")
        if self.options.measurement == "state":
            if measurement.state is None:
                raise ModelInputError(
                    "measurement = 'state' needs the full state: the 'ideal' sensors "
                    "give it, the 'rig' sensors do not (use measurement = 'sensors')"
                )
            return check_vector("measurement.state", measurement.state, 9, finite=False)
        y = self._y_buf
        try:  # the usual case: arrays of the right sizes, filled in place
            y[0:5] = measurement.tensions
            y[5] = measurement.h1
            y[6] = measurement.pressure
            y[7:10] = measurement.orientation
            y[10:13] = measurement.body_rates
            if not (np.iscomplexobj(measurement.tensions) or np.iscomplexobj(measurement.body_rates)
                    or np.iscomplexobj(measurement.orientation)):  # fmt: skip
                return y.copy()
        except (ValueError, TypeError):
            pass  # the checks below name what is wrong
        return np.r_[
            check_vector("measurement.tensions", measurement.tensions, 5, finite=False),
            check_vector("measurement.h1", measurement.h1, 1, finite=False),
            check_vector("measurement.pressure", measurement.pressure, 1, finite=False),
            check_vector("measurement.orientation", measurement.orientation, 3, finite=False),
            check_vector("measurement.body_rates", measurement.body_rates, 3, finite=False),
        ]

    def _inputs(self, theta, dtheta, U) -> tuple[np.ndarray, np.ndarray, float]:
        """The update's inputs as arrays (shapes checked)."""
        if (
            isinstance(theta, np.ndarray) and theta.shape == (5,) and theta.dtype == np.float64
            and isinstance(dtheta, np.ndarray) and dtheta.shape == (5,)
            and dtheta.dtype == np.float64 and isinstance(U, float)
        ):  # fmt: skip
            return theta, dtheta, U
        theta = check_vector("theta", theta, 5, finite=False)
        dtheta = check_vector("dtheta", dtheta, 5, finite=False)
        return theta, dtheta, float(check_vector("U", U, 1, finite=False)[0])

    def reading_ranges(self) -> list[tuple[str, str, float, float]]:
        """The range each entry of the measurement vector may read, as
        ``(name, unit, low, high)``: what a sensor of this platform can deliver.

        - load cells: ``[-10 sigma, 5 f_max]`` N (a cable cannot push; no cable of
          the platform pulls five times its bound);
        - support length: the muscle's valid range widened by ``10 sigma``;
        - pressure: ``[P0 - 10 sigma, P_s + 10 sigma]`` Pa (absolute: the valve
          exhausts to the ambient P0 and fills from the supply P_s);
        - orientation: alpha and gamma in ``[-pi, pi]``, beta in ``(-pi/2, pi/2)``;
        - body rates: ``+-(RATE_LIMIT + 10 sigma)`` rad/s;
        - a measured state (``measurement = "state"``): the model's state range.
        """
        p, s = self.model.params, self.sensors
        lo, hi = p.h1_range
        pi = math.pi
        if self.options.measurement == "state":
            names = ("alpha", "beta", "gamma", "h1", "dalpha", "dbeta", "dgamma", "dh1", "P")
            units = ("rad", "rad", "rad", "m", "rad/s", "rad/s", "rad/s", "m/s", "Pa")
            lows = (-pi, -0.5 * pi, -pi, lo, *[-RATE_LIMIT] * 4, 0.0)
            highs = (pi, 0.5 * pi, pi, hi, *[RATE_LIMIT] * 4, 2 * p.P_s)
            return list(zip(names, units, lows, highs))
        cells = [
            (f"load cell {i + 1}", "N", -10 * s.load_cell_sigma, 5 * p.f_max) for i in range(5)
        ]
        rate = RATE_LIMIT + 10 * s.imu_rate_sigma
        return cells + [
            ("support length", "m", lo - 10 * s.length_sigma, hi + 10 * s.length_sigma),
            ("pressure", "Pa", p.P0 - 10 * s.pressure_sigma, p.P_s + 10 * s.pressure_sigma),
            ("IMU alpha", "rad", -pi, pi),
            ("IMU beta", "rad", -0.5 * pi, 0.5 * pi),
            ("IMU gamma", "rad", -pi, pi),
            *[(f"IMU rate {a}", "rad/s", -rate, rate) for a in ("x", "y", "z")],
        ]

    def _refusal(self, theta, dtheta, U, y) -> str:
        """Why the data of an update cannot be used ('' if they can): an input that
        is not finite, a reading that is not finite or outside its sensor's range
        (:meth:`reading_ranges`)."""
        if math.isfinite(theta.sum() + dtheta.sum() + U) and all(
            lo <= v <= hi for v, lo, hi in zip(y.tolist(), self._lo, self._hi)
        ):  # a NaN fails the comparisons
            return ""
        for name, v in (("theta", theta), ("dtheta", dtheta), ("U", [U])):
            if not np.all(np.isfinite(v)):
                return f"{name} = {np.asarray(v).tolist()} has a value that is not finite"
        if not np.all(np.isfinite(y)):
            bad = [i for i, v in enumerate(y) if not math.isfinite(v)]
            return f"measurement entries {bad} are not finite ({y[bad].tolist()})"
        ranges = self._ranges
        for v, (name, unit, lo, hi) in zip(y.tolist(), ranges):
            if not lo <= v <= hi:
                return (
                    f"measurement: {name} reads {v:.6g} {unit}, outside its range "
                    f"[{lo:.6g}, {hi:.6g}] {unit}"
                )
        return ""

    def _out_of_range(self, xi) -> str:
        """Why an estimate is outside the model's valid range ('' if it is not)."""
        try:
            self.model.check_x(xi[:9], "estimate")
        except ModelInputError as exc:
            return str(exc)
        return ""

    def _report(self, status: Status, t0: float, message: str = "", iterations: int = 1):
        """The update's :class:`~mpc.estimation.EstimatorReport` from the estimate."""
        from .base import EstimatorReport

        elapsed = time.perf_counter() - t0
        self.update_times.append(elapsed)
        return EstimatorReport(
            status=status, state=self.state, disturbance=self.disturbance,
            update_time=elapsed, iterations=iterations, message=message,
        )  # fmt: skip

    # ------------------------------------------------------------------ estimate
    @property
    def state(self) -> np.ndarray:
        """The estimated plant state (9)."""
        return self.xi[AUGMENTED.x].copy()

    @property
    def disturbance(self) -> np.ndarray:
        """What the model misses, as the ``d`` (5) of
        :meth:`~cpppms_ocp.model.CpppmsModel.ode_disturbed`: the estimated
        generalised-force offsets plus the force of the cables' stiffness error at
        the estimate and the last winch angles, ``d + kappa H_c T``, and the
        muscle-force offset (N m, N m, N m, N; N)."""
        A = AUGMENTED
        if self._theta is None or self.xi[A.kappa] == 0.0:
            return self.offsets
        return self._disturbance(self.xi, self._theta)[0].copy()

    @property
    def offsets(self) -> np.ndarray:
        """The estimated offsets ``[d (4), d_m]`` alone (without ``kappa``'s force)."""
        return self.xi[AUGMENTED.d.start : AUGMENTED.d_m + 1].copy()

    @property
    def rate_bias(self) -> np.ndarray:
        """The estimated IMU body-rate bias (3, rad/s)."""
        return self.xi[AUGMENTED.b].copy()

    @property
    def stiffness_error(self) -> float:
        """The estimated relative stiffness error of the cables, ``kappa``."""
        return float(self.xi[AUGMENTED.kappa])
