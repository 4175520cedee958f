"""The estimators' augmented model (issues 15 and 26), built once as SX Functions.

Augmented state ``xi`` (18, :data:`AUGMENTED`; 23 with load-cell offsets,
:data:`AUGMENTED_OFFSETS`):

- ``x`` (9): ``q, dq, P`` as the plant's state;
- ``d`` (4): a generalised-force offset on each DOF (N m, N m, N m, N), entering
  ``M ddq = H f - bias + d``;
- ``d_P`` (1): a pressure-rate offset (Pa/s), ``dP/dt = pressure_rate + d_P``: what
  the valve model misses (a dead zone, a flow-coefficient error);
- ``b`` (3): the IMU's body-rate bias (rad/s);
- ``kappa`` (1): the cables' relative stiffness error: the tensions are
  ``(1 + kappa) T(q, dq, theta)``, in the dynamics and in the load cells. Without it
  a 10 % error in E A biases the pose the filter reads from the load cells by up to
  2 mrad (docs/estimation.md); with the state measured (``measurement = "state"``) a
  force error is the disturbance's and ``kappa`` is held at 0;
- ``o`` (5, with ``load_cell_offsets``): each load cell's zero offset (N).

Every direction is detectable from the rig's sensors: the generalised-force offsets
and ``kappa`` through the motion the load cells, the IMU and the length sensor see,
``d_P`` through the pressure, ``o`` through the load cells against the pose the IMU
and the length sensor give (docs/estimation.md, "Observability").
The disturbance an offset-free controller reads is ``[d, d_P, kappa]``
(:data:`cpppms_ocp.model.DISTURBANCE`).

Process model over one control step ``dt``: RK4 on the smooth model
(``CpppmsModel.tensions_smooth``) with the winch angles on the ramp ``theta +
dtheta t`` (between two encoder readings, or the command) and the valve voltage
held; the disturbances, the bias and the offsets as random walks.
Measurement model: load-cell tensions (smooth law, plus the offsets), support
length, pressure, IMU orientation, and IMU body rates ``R^T J_r dq + b``.

Tuning (:class:`~mpc.estimation.EKFOptions`): the measurement covariance is the
sensors' own (:class:`~mpc.estimation.RigSensorOptions`); the process noise is a
white generalised acceleration on each DOF and a white pressure rate (the model's
error between two samples), and random-walk rates of the disturbances, the bias and
the offsets. An encoder reading is quantised: its error (uniform over a count,
variance ``step^2 / 12``) enters the load cells' variance through ``dT/dtheta`` and
the process noise through the dynamics' input Jacobian.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from cpppms_ocp.allocation.kernels import check_vector
from cpppms_ocp.errors import ModelInputError, OptionError
from cpppms_ocp.model import RATE_LIMIT, CpppmsModel
from cpppms_ocp.options import unknown_names_error
from cpppms_ocp.results import Layout, Status

from .options import EKFOptions
from .sensors import CHANNELS, Measurement, RigSensorOptions

__all__ = [
    "AUGMENTED",
    "AUGMENTED_OFFSETS",
    "NX_AUG",
    "AugmentedEstimate",
    "AugmentedModel",
    "augmented_layout",
    "augmented_model",
]


def augmented_layout(offsets: bool = False) -> Layout:
    """The augmented state's parts (module docstring).

    Parameters
    ----------
    offsets : bool
        With the load-cell offsets ``o`` (5).

    Returns
    -------
    Layout
    """
    parts = [("x", 9), ("d", 4), ("d_P", 1), ("b", 3), ("kappa", 1)]
    return Layout(parts + [("o", 5)] if offsets else parts)


#: the augmented state's parts (module docstring)
AUGMENTED = augmented_layout(False)
#: the augmented state with the load-cell offsets
AUGMENTED_OFFSETS = augmented_layout(True)
#: size of the augmented state without offsets
NX_AUG = AUGMENTED.size


@dataclass(frozen=True)
class AugmentedModel:
    """The estimators' augmented model (module docstring), built once.

    Attributes
    ----------
    layout : Layout
        The augmented state's parts.
    step : casadi.Function
        ``(xi, theta, dtheta, U) -> xi_next``: RK4 over ``dt`` with the winch ramp.
    predict : casadi.Function
        ``(xi, theta, dtheta, U) -> (xi_next, J, G)``, ``J`` the ODE's Jacobian in
        ``xi`` and ``G`` in the winch angles, at ``xi`` (the covariance's
        transition and the encoders' quantisation).
    measure : casadi.Function
        ``(xi, theta, dtheta) -> (y, C, D)``: the measurement at the step's end and
        its Jacobians in ``xi`` and in the winch angles.
    ode : casadi.Function
        ``(xi, theta, U) -> dxi``: the augmented ODE (the winch angles at
        ``theta``), whose Jacobian ``predict`` gives.
    q_sd, r_sd : ndarray
        One-step process and measurement standard deviations (n_xi, n_y).
    n_y : int
        Size of the measurement.
    theta_var : float
        Variance of a winch angle the model is driven with (rad^2): the encoders'
        quantisation; 0 for the command.
    """

    layout: Layout
    step: ca.Function
    predict: ca.Function
    measure: ca.Function
    ode: ca.Function
    q_sd: np.ndarray
    r_sd: np.ndarray
    n_y: int
    theta_var: float

    @property
    def nx(self) -> int:
        """Size of the augmented state."""
        return self.layout.size


def augmented_model(model: CpppmsModel, o: EKFOptions, s: RigSensorOptions) -> AugmentedModel:
    """The augmented model's SX Functions and noise levels (module docstring).

    Parameters
    ----------
    model : CpppmsModel
        The estimator's model.
    o : EKFOptions
        Step, process noise, measurement kind, offsets.
    s : RigSensorOptions
        The sensors' noise (the measurement covariance).

    Returns
    -------
    AugmentedModel
    """
    m = model
    state = o.measurement == "state"
    A = augmented_layout(o.load_cell_offsets and not state)
    n = A.size
    xi = ca.SX.sym("xi", n)
    theta0, dtheta, U = ca.SX.sym("theta", 5), ca.SX.sym("dtheta", 5), ca.SX.sym("U")

    def dynamics(z, t):
        """The ODE at ``z`` and time ``t`` into the step, and its parts."""
        q, dq, P = z[:4], z[4:8], z[8]
        T = m.tensions_smooth(q, dq, theta0 + dtheta * t)
        H = m.structure_matrix(q)
        forces = ca.vertcat((1 + z[A.kappa]) * T, m.support_force(q, P))
        r = H @ forces - m.bias(q, dq) + z[A.d]
        M = m.mass_matrix(q)
        ddq = ca.solve(M, r)
        dP = m.pressure_rate(q, dq, P, U) + z[A.d_P]
        rhs = ca.vertcat(dq, ddq, dP, ca.DM.zeros(n - 9))
        return rhs, (q, T, H, r, M)

    def jacobians(z, k, parts):
        """The Jacobians of the ODE ``k`` at ``z`` (in ``xi`` and in the winch
        angles) by the model's structure: with ``M ddq = r``, ``d ddq = M^-1 (dr -
        d(M a)/dq|_(a = ddq) dq)``, and ``r`` linear in ``d`` and ``kappa`` (columns
        ``M^-1`` and ``M^-1 H_c T``). The same matrix as ``ca.jacobian(k, z)``
        (tested against finite differences) with fewer operations: no derivative
        runs through the solve."""
        q, T, H, r, M = parts
        ddq = k[4:8]
        a = ca.SX.sym("a", 4)
        dMa = ca.substitute(ca.jacobian(M @ a, q), a, ddq)
        dr = ca.jacobian(r, z[:9]) - ca.horzcat(dMa, ca.SX(4, 5))
        dr_theta = ca.jacobian(r, theta0)
        dd = ca.solve(M, ca.horzcat(dr, ca.SX.eye(4), H[:, :5] @ T, dr_theta))
        J = ca.SX(n, n)
        J[0:4, 4:8] = ca.SX.eye(4)
        J[4:8, 0:9] = dd[:, 0:9]
        J[4:8, A.d] = dd[:, 9:13]
        J[4:8, A.kappa] = dd[:, 13]
        J[8, 0:9] = ca.jacobian(k[8], z[:9])
        J[8, A.d_P] = 1.0
        G = ca.SX(n, 5)
        G[4:8, :] = dd[:, 14:19]
        return J, G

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
    J, G = jacobians(xi, k1, parts)
    predict = ca.Function("ekf_predict", [xi, theta0, dtheta, U], [xi_pred, J, G])
    ode = ca.Function("est_ode", [xi, theta0, U], [k1], ["xi", "theta", "U"], ["dxi"])

    def measure(z):
        q, dq, P = z[:4], z[4:8], z[8]
        if state:
            return z[:9]
        theta = theta0 + dtheta * h
        rates = m.rotation(q).T @ m.jacobian_r(q) @ dq + z[A.b]
        T = (1 + z[A.kappa]) * m.tensions_smooth(q, dq, theta)
        if "o" in A:
            T = T + z[A.o]
        return ca.vertcat(T, q[3], P, q[:3], rates)

    y = measure(xi)
    meas = ca.Function(
        "ekf_measure", [xi, theta0, dtheta], [y, ca.jacobian(y, xi), ca.jacobian(y, theta0)]
    )
    walk = math.sqrt(h)
    q_sd = np.r_[
        np.zeros(4),
        np.asarray(o.accel_sigma) * h,
        o.pressure_rate_sigma * h,
        np.asarray(o.force_rate_sigma) * walk,
        o.pressure_offset_rate_sigma * walk,
        np.full(3, o.bias_rate_sigma * walk),
        0.0 if state else o.stiffness_rate_sigma * walk,
        np.full(5, o.offset_rate_sigma * walk) if "o" in A else np.zeros(0),
    ]
    if state:
        # exact: a small variance keeps the update well posed
        r_sd = np.r_[np.full(4, 1e-7), np.full(4, 1e-5), 1.0]
    else:
        r_sd = s.sigmas()[5:]
        # an ideal sensor still gets a small variance: the update stays well posed
        floor = np.r_[np.full(5, 1e-3), 1e-6, 1.0, np.full(3, 1e-5), np.full(3, 1e-4)]
        r_sd = np.maximum(r_sd, floor)
    encoders = o.winch_input == "encoders" and not state
    theta_var = float(s.sigmas()[0] ** 2) if encoders else 0.0
    return AugmentedModel(A, step, predict, meas, ode, q_sd, r_sd, len(r_sd), theta_var)


class AugmentedEstimate:
    """What the EKF and the MHE share: the augmented estimate ``self.xi``, the
    options and sensors they were built with, the checks of an update's data and
    what they report from the estimate."""

    model: CpppmsModel
    xi: np.ndarray
    layout: Layout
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
        self._zero = np.zeros(5)
        return options_class(**options)

    @property
    def load_cell_zero(self) -> np.ndarray:
        """The load cells' zero offsets (5, N) subtracted from their readings before
        every update: a tare (:meth:`~mpc.estimation.Sensors.tare`); zeros by default.
        Set it once, before a run (:meth:`reset` keeps it); with
        ``load_cell_offsets`` the offset states then estimate what the tare left
        and any drift."""
        return self._zero.copy()

    @load_cell_zero.setter
    def load_cell_zero(self, zero) -> None:
        zero = check_vector("load_cell_zero", zero, 5)
        if np.any(np.abs(zero) > 100.0):
            raise OptionError(f"load_cell_zero = {zero.tolist()} N must be within +-100 N")
        self._zero = zero.copy()

    def _init_ranges(self) -> None:
        self._ranges = self.reading_ranges()
        self._lo = np.array([r[2] for r in self._ranges])
        self._hi = np.array([r[3] for r in self._ranges])
        self._y_buf = np.zeros(len(self._ranges))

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

    @property
    def channel_names(self) -> tuple[str, ...]:
        """The name of each entry of :meth:`measurement_vector`."""
        if self.options.measurement == "state":
            return ("alpha", "beta", "gamma", "h1", "dalpha", "dbeta", "dgamma", "dh1", "P")
        return CHANNELS[5:]

    def measurement_vector(self, measurement: Measurement) -> tuple[np.ndarray, np.ndarray]:
        """What an update reads of ``measurement``: the encoders (5, rad; NaN where
        none arrived) and ``[tensions (5), h1, pressure, orientation (3), body_rates
        (3)]`` (``measurement = "sensors"``) or the state (9, ``"state"``), NaN where
        none arrived."""
        if not isinstance(measurement, Measurement):
            raise TypeError(f"measurement must be a Measurement, got {type(measurement).__name__}")
        theta = measurement.theta
        if not (isinstance(theta, np.ndarray) and theta.shape == (5,) and theta.dtype == float):
            theta = check_vector("measurement.theta", theta, 5, finite=False)
        if self.options.measurement == "state":
            if measurement.state is None:
                raise ModelInputError(
                    "measurement = 'state' needs the full state: the 'ideal' sensors "
                    "give it, the 'rig' sensors do not (use measurement = 'sensors')"
                )
            return theta, check_vector("measurement.state", measurement.state, 9, finite=False)
        y = self._y_buf
        try:  # the usual case: arrays of the right sizes, filled in place
            y[0:5] = measurement.tensions
            y[0:5] -= self._zero
            y[5] = measurement.h1
            y[6] = measurement.pressure
            y[7:10] = measurement.orientation
            y[10:13] = measurement.body_rates
            if not (np.iscomplexobj(measurement.tensions) or np.iscomplexobj(measurement.body_rates)
                    or np.iscomplexobj(measurement.orientation)):  # fmt: skip
                return theta, y.copy()
        except (ValueError, TypeError):
            pass  # the checks below name what is wrong
        return theta, np.r_[
            check_vector("measurement.tensions", measurement.tensions, 5, finite=False)
            - self._zero,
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

        - load cells: ``[-10 sigma - 20, 5 f_max]`` N (a cable cannot push, a zero
          may be off by a few newtons; no cable of the platform pulls five times its
          bound);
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
            names = self.channel_names
            units = ("rad", "rad", "rad", "m", "rad/s", "rad/s", "rad/s", "m/s", "Pa")
            lows = (-pi, -0.5 * pi, -pi, lo, *[-RATE_LIMIT] * 4, 0.0)
            highs = (pi, 0.5 * pi, pi, hi, *[RATE_LIMIT] * 4, 2 * p.P_s)
            return list(zip(names, units, lows, highs))
        # a load cell's zero may be off by a few newtons (calibration): 20 N allowed
        cells = [
            (f"load cell {i + 1}", "N", -10 * s.load_cell_sigma - 20.0, 5 * p.f_max)
            for i in range(5)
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

    def _refused(self, y) -> tuple[np.ndarray, str]:
        """The readings of ``y`` that cannot be used (a mask, True: refused) and why
        (''): a reading outside its sensor's range (:meth:`reading_ranges`) or
        infinite. NaN is a missing reading, not a refused one."""
        with np.errstate(invalid="ignore"):
            bad = (y < self._lo) | (y > self._hi)
        if not bad.any():
            return bad, ""
        k = int(np.flatnonzero(bad)[0])
        name, unit, lo, hi = self._ranges[k]
        more = f" (and {int(bad.sum()) - 1} more)" if bad.sum() > 1 else ""
        return bad, (
            f"measurement: {name} reads {y[k]:.6g} {unit}, outside its range "
            f"[{lo:.6g}, {hi:.6g}] {unit}{more}; not used"
        )

    def _bad_inputs(self, theta, dtheta, U) -> str:
        """Why the commanded inputs cannot be used ('' if they can)."""
        if math.isfinite(theta.sum() + dtheta.sum() + U):
            return ""
        for name, v in (("theta", theta), ("dtheta", dtheta), ("U", [U])):
            if not np.all(np.isfinite(v)):
                return f"{name} = {np.asarray(v).tolist()} has a value that is not finite"
        return ""

    def _out_of_range(self, xi) -> str:
        """Why an estimate is outside the model's valid range ('' if it is not)."""
        try:
            self.model.check_x(xi[:9], "estimate")
        except ModelInputError as exc:
            return str(exc)
        return ""

    def _report(self, status: Status, t0: float, message: str = "", iterations: int = 1,
                faults: tuple[str, ...] = (), used: int = 0, ready: bool = True):  # fmt: skip
        """The update's :class:`~mpc.estimation.EstimatorReport` from the estimate."""
        from .base import EstimatorReport

        elapsed = time.perf_counter() - t0
        self.update_times.append(elapsed)
        return EstimatorReport(
            status=status, state=self.state, disturbance=self.disturbance,
            update_time=elapsed, iterations=iterations, message=message, faults=faults,
            used=used, covariance=self._state_covariance() if ready else None, ready=ready,
        )  # fmt: skip

    def _state_covariance(self) -> np.ndarray | None:
        """The plant state's covariance (9 x 9) of the estimate, where there is one."""
        return None

    # ------------------------------------------------------------------ estimate
    @property
    def state(self) -> np.ndarray:
        """The estimated plant state (9)."""
        return self.xi[:9].copy()

    @property
    def disturbance(self) -> np.ndarray:
        """What the model misses, as the ``d`` (6) of
        :meth:`~cpppms_ocp.model.CpppmsModel.ode_disturbed`
        (:data:`~cpppms_ocp.model.DISTURBANCE`): the generalised-force offsets (N m,
        N m, N m, N), the pressure-rate offset (Pa/s) and the cables' stiffness
        error ``kappa``."""
        A = self.layout
        return self.xi[[0 + i for i in range(A.d.start, A.d.stop)] + [A.d_P, A.kappa]]

    @property
    def offsets(self) -> np.ndarray:
        """The estimated generalised-force offsets ``d`` (4)."""
        return self.xi[self.layout.d].copy()

    @property
    def pressure_offset(self) -> float:
        """The estimated pressure-rate offset ``d_P`` (Pa/s)."""
        return float(self.xi[self.layout.d_P])

    @property
    def rate_bias(self) -> np.ndarray:
        """The estimated IMU body-rate bias (3, rad/s)."""
        return self.xi[self.layout.b].copy()

    @property
    def stiffness_error(self) -> float:
        """The estimated relative stiffness error of the cables, ``kappa``."""
        return float(self.xi[self.layout.kappa])

    @property
    def load_cell_offsets(self) -> np.ndarray | None:
        """The estimated load-cell offsets (5, N), or None without offset states."""
        return self.xi[self.layout.o].copy() if "o" in self.layout else None
