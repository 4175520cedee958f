"""State and disturbance estimation from raw measurements (issue 15, deliver 2).

:class:`ExtendedKalmanFilter`: a discrete EKF on the smooth plant model, augmented
with disturbance states, one ``casadi.Function`` built once (predict over a control
step, then update with a :class:`~mpc.sensors.Measurement`).

Augmented state ``xi`` (18):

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

Tuning (:class:`EKFOptions`): the measurement covariance is the sensors' own
(:class:`~mpc.sensors.RigSensorOptions`); the process noise is a white generalised
acceleration on each DOF and a white pressure rate (the model's error between two
samples), and random-walk rates of the disturbances and of the bias. The covariance
is propagated with ``exp(dt J)`` to second order (``J`` the model's Jacobian at the
step's start, by the model's structure) and updated one measurement at a time (the
measurement covariance is diagonal, so in exact arithmetic this is the batch
update): each a rank-one downdate of the lower triangle, mirrored, so the covariance
stays symmetric. The whole step is one SX Function whose generated code skips the
model's structural zeros.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import option, options_class

from .sensors import Measurement, RigSensorOptions

__all__ = ["EKFOptions", "ExtendedKalmanFilter", "MHEOptions", "MovingHorizonEstimator", "NX_AUG"]

#: size of the augmented state [x (9), d (4), d_m, b (3), kappa]
NX_AUG = 18


def _sum(terms) -> ca.SX:
    """The sum of SX ``terms`` (0 for none)."""
    total = ca.SX(0)
    for t in terms:
        total = total + t
    return total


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
    measurement: str = option("sensors", kind="choice", choices=("sensors", "state"))
    compile: bool | None = option(None, kind="bool", none_ok=True)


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
    m = model
    xi = ca.SX.sym("xi", NX_AUG)
    theta0, dtheta, U = ca.SX.sym("theta", 5), ca.SX.sym("dtheta", 5), ca.SX.sym("U")

    def dynamics(z, t):
        """The ODE at ``z`` and time ``t`` into the step, and its parts."""
        q, dq, P = z[:4], z[4:8], z[8]
        T = m.tensions_smooth(q, dq, theta0 + dtheta * t)
        H = m.structure_matrix(q)
        forces = ca.vertcat((1 + z[17]) * T, m.support_force(q, P) + z[13])
        r = H @ forces - m.bias(q, dq) + z[9:13]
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
        J[4:8, 0:14] = dd[:, :14]
        J[4:8, 17] = dd[:, 14]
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
        rates = m.rotation(q).T @ m.jacobian_r(q) @ dq + z[14:17]
        T = (1 + z[17]) * m.tensions_smooth(q, dq, theta)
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


class _Estimate:
    """What both estimators report from their augmented estimate ``self.xi``."""

    model: CpppmsModel
    xi: np.ndarray
    _theta: np.ndarray | None

    def _configure(self, model, sensors, options_class, options: dict):
        """Check the model and the option names; set the model and the sensors;
        return the options."""
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        unknown = set(options) - set(options_class.names())
        if unknown:
            raise OptionError(
                f"unknown option(s) {sorted(unknown)} for {type(self).__name__}; valid "
                f"options: {', '.join(options_class.names())}"
            )
        self.model = model
        self.sensors = sensors if sensors is not None else RigSensorOptions()
        return options_class(**options)

    def _init_estimate(self, model: CpppmsModel) -> None:
        self.xi = np.zeros(NX_AUG)
        self._theta = None  # the winch angles at the last update
        xi, th = ca.SX.sym("xi", NX_AUG), ca.SX.sym("theta", 5)
        H_c = model.structure_matrix(xi[:4])[:, :5]
        force = H_c @ model.tensions_smooth(xi[:4], xi[4:8], th)
        #: ``(xi, theta) -> d`` (5): the disturbance an offset-free controller reads
        #: (:attr:`disturbance`) at an estimate and the winch angles
        self.disturbance_function = ca.Function(
            "estimate_disturbance",
            [xi, th],
            [ca.vertcat(xi[9:13] + xi[17] * force, xi[13])],
            ["xi", "theta"],
            ["d"],
        )
        self._disturbance = BufferedFunction(self.disturbance_function)

    @property
    def state(self) -> np.ndarray:
        """The estimated plant state (9)."""
        return self.xi[:9].copy()

    @property
    def disturbance(self) -> np.ndarray:
        """What the model misses, as the ``d`` (5) of
        :meth:`~cpppms_ocp.model.CpppmsModel.ode_disturbed`: the estimated
        generalised-force offsets plus the force of the cables' stiffness error at
        the estimate and the last winch angles, ``d + kappa H_c T``, and the
        muscle-force offset (N m, N m, N m, N; N)."""
        if self._theta is None or self.xi[17] == 0.0:
            return self.xi[9:14].copy()
        return self._disturbance(self.xi, self._theta)[0].copy()

    @property
    def offsets(self) -> np.ndarray:
        """The estimated offsets ``[d (4), d_m]`` alone (without ``kappa``'s force)."""
        return self.xi[9:14].copy()

    @property
    def rate_bias(self) -> np.ndarray:
        """The estimated IMU body-rate bias (3, rad/s)."""
        return self.xi[14:17].copy()

    @property
    def stiffness_error(self) -> float:
        """The estimated relative stiffness error of the cables, ``kappa``."""
        return float(self.xi[17])


class ExtendedKalmanFilter(_Estimate):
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
        (18 x 18).
    n_y : int
        Size of ``y``.
    update_times : list of float
        Wall time of each :meth:`update` (s).
    """

    def __init__(self, model: CpppmsModel, sensors: RigSensorOptions | None = None, **options):
        self.options = o = self._configure(model, sensors, EKFOptions, options)
        self.step_function = self._build()
        compiled = have_compiler() if o.compile is None else o.compile
        self._step = BufferedFunction(
            compile_function(self.step_function) if compiled else self.step_function
        )
        self._init_estimate(model)
        self.cov = np.eye(NX_AUG)
        self.update_times: list[float] = []

    # ------------------------------------------------------------------ model
    def _build(self) -> ca.Function:
        """The step as one SX Function, straight-line code that skips the model's
        structural zeros: the prediction ``F P F^T + Q`` with ``F = I + A``, ``A``
        nonzero in 9 rows only, and the update one measurement at a time (``R`` is
        diagonal; in exact arithmetic the batch update, to 1e-9 in the test), each a
        rank-one downdate of the lower triangle. About a third of the time of dense
        18 x 18 products in the Joseph form (docs/estimation.md, "Speed")."""
        parts = augmented_model(self.model, self.options, self.sensors)
        h, n = self.options.dt, NX_AUG
        self.n_y = ny = parts.n_y
        q_var, r_var = parts.q_sd**2, parts.r_sd**2
        xi, Pc, theta, dtheta, U, y = (
            ca.SX.sym("xi", n),
            ca.SX.sym("Pc", n, n),
            ca.SX.sym("theta", 5),
            ca.SX.sym("dtheta", 5),
            ca.SX.sym("U"),
            ca.SX.sym("y", ny),
        )
        x_pred, J = parts.predict(xi, theta, dtheta, U)
        A = h * J + (0.5 * h * h) * ca.mtimes(J, J)
        # only the lower triangle of Pc is read
        P = ca.SX(n, n)
        for i in range(n):
            for j in range(i + 1):
                P[i, j] = P[j, i] = Pc[i, j]
        B = ca.mtimes(A, P)
        P_full = P + B + B.T + ca.mtimes(B, A.T)
        Pp = [[P_full[max(i, j), min(i, j)] for j in range(n)] for i in range(n)]
        for i in range(n):
            Pp[i][i] = Pp[i][i] + q_var[i]
        y_pred, C = parts.measure(x_pred, theta, dtheta)
        dx = [ca.SX(0)] * n  # the correction so far, xi - x_pred
        for k in range(ny):
            cols = [j for j in range(n) if C.sparsity().has_nz(k, j)]
            ph = [_sum(Pp[i][j] * C[k, j] for j in cols) for i in range(n)]
            s = _sum(C[k, j] * ph[j] for j in cols) + r_var[k]
            innovation = y[k] - y_pred[k] - _sum(C[k, j] * dx[j] for j in cols)
            gain = [ph[i] / s for i in range(n)]
            dx = [dx[i] + gain[i] * innovation for i in range(n)]
            for i in range(n):
                for j in range(i + 1):
                    Pp[i][j] = Pp[i][j] - gain[i] * ph[j]
                    Pp[j][i] = Pp[i][j]
        return ca.Function(
            "ekf_step",
            [xi, Pc, theta, dtheta, U, y],
            [x_pred + ca.vertcat(*dx), ca.blockcat(Pp)],
            ["xi", "Pc", "theta", "dtheta", "U", "y"],
            ["xi_next", "Pc_next"],
        )

    # ------------------------------------------------------------------ run
    def initial_sigma(self) -> np.ndarray:
        """The default initial standard deviations (18) of :meth:`reset`."""
        o = self.options
        scale = np.r_[np.full(4, 1e-3), np.full(4, 1e-2), 1e3, np.full(5, 1.0), np.full(3, 1e-3)]
        sigma = scale * np.r_[np.ones(9), np.full(5, o.initial_sigma), np.ones(3)]
        # with the state measured kappa is held (a tiny variance, no random walk)
        return np.r_[sigma, 1e-9 if o.measurement == "state" else o.stiffness_sigma]

    def reset(self, x0, *, sigma=None) -> None:
        """Start from the state ``x0`` (9), zero disturbances and bias, with the
        initial covariance of :class:`EKFOptions` (or ``sigma``, 18 standard
        deviations)."""
        x0 = self.model.check_x(x0)
        self.xi = np.r_[x0, np.zeros(NX_AUG - 9)]
        if sigma is None:
            sigma = self.initial_sigma()
        sigma = np.asarray(sigma, dtype=float).reshape(NX_AUG)
        if not (np.all(np.isfinite(sigma)) and np.all(sigma > 0)):
            raise OptionError(f"sigma = {sigma.tolist()} must be 18 finite values > 0")
        self.cov = np.diag(sigma**2)
        self.update_times = []
        self._theta = None

    def update(self, theta, dtheta, U: float, measurement: Measurement) -> np.ndarray:
        """One step: predict over ``dt`` with the winch ramp ``theta`` (rad),
        ``dtheta`` (rad/s) and voltage ``U`` (V) applied since the last update, then
        correct with ``measurement``; returns the estimated state (9)."""
        y = self.measurement_vector(measurement)
        if not np.all(np.isfinite(y)):
            raise OptionError(f"measurement = {y.tolist()} has a value that is not finite")
        t0 = time.perf_counter()
        xi, cov = self._step(self.xi, self.cov.ravel(order="F"), theta, dtheta, U, y)
        self._theta = np.asarray(theta, dtype=float) + self.options.dt * np.asarray(dtheta)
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


@options_class
class MHEOptions(EKFOptions):
    """Options of :class:`MovingHorizonEstimator`: the model's and noise tuning of
    :class:`EKFOptions` (the stage weights are the inverse standard deviations), and

    Attributes
    ----------
    horizon : int
        Samples in the window (>= 2).
    mode : {"rti", "converged"}
        One Gauss-Newton step per update from the shifted window (a real-time
        iteration), or Gauss-Newton iterations with the exact derivatives to
        convergence (the optimum of the window's NLP, :attr:`MovingHorizonEstimator.nlp`).
    arrival : {"ekf", "fixed"}
        The arrival cost's covariance: propagated by an EKF step as the oldest
        sample leaves the window (the filtering arrival cost), or held at the
        initial one.
    max_iter : int
        Iteration limit of ``"converged"`` (>= 1).
    tol : float
        ``"converged"`` stops when the largest step entry is below
        ``tol (1 + max |X|)``.
    """

    horizon: int = option(10, kind="int", ge=2)
    mode: str = option("rti", kind="choice", choices=("rti", "converged"))
    arrival: str = option("ekf", kind="choice", choices=("ekf", "fixed"))
    max_iter: int = option(20, kind="int", ge=1)
    tol: float = option(1e-10, gt=0.0)


class MovingHorizonEstimator(_Estimate):
    """Moving-horizon estimation on the EKF's augmented model, a least-squares NLP
    over the last ``horizon`` samples.

    Window (``M = horizon``): the augmented states ``X = [xi_0, ..., xi_M]`` at the
    last M + 1 sample times, the commands ``u_k = (theta_k, dtheta_k, U_k)`` between
    them and the measurements ``y_1..y_M``. Cost ``1/2 |r|^2`` of the residuals

    - arrival: ``L_0 (xi_0 - xi_bar)``, ``P_0^-1 = L_0^T L_0``;
    - process: ``W_q (xi_{k+1} - f(xi_k, u_k))`` (``f`` the EKF's RK4 step);
    - measurement: ``W_r (y_{k+1} - h(xi_{k+1}, u_k))``;

    ``W_q``, ``W_r`` the inverse one-step standard deviations of :class:`EKFOptions`
    and the sensors (a floor of 1e-7 where the EKF has none: the positions, which
    its model integrates exactly). ``"rti"``: one Gauss-Newton step per update from
    the shifted window (the newest state predicted), the step's sensitivity taken as
    the EKF's transition ``I + dt J + dt^2 J^2 / 2`` (an inexact-Jacobian RTI), the
    normal equations assembled stage-wise (block tridiagonal) and solved by a sparse
    LDL^T, all one compiled Function. ``"converged"``: Gauss-Newton on the exact
    derivatives until the step vanishes, the optimum of the window's NLP
    (:attr:`nlp`; ``tests/test_estimators.py`` checks it against IPOPT). The
    arrival mean is the last window's estimate of the new first state; its
    covariance comes from an EKF step with the sample that left the window
    (``arrival = "ekf"``). Until the window has filled, the estimate is the EKF's.

    Parameters
    ----------
    model : CpppmsModel
        The estimator's model.
    sensors : RigSensorOptions, optional
        The sensors' noise; default the rig's.
    **options
        :class:`MHEOptions`; unknown names raise :class:`OptionError`.

    Attributes
    ----------
    rti_function, gn_function : casadi.Function
        ``(X, theta, dtheta, U, Y, xi_bar, L0) -> (X+, cost, step)``: one
        Gauss-Newton step, with the inexact and the exact sensitivity.
    nlp : dict
        ``{"x", "p", "f"}``: the window's NLP (``p`` the data in the order above).
    update_times : list of float
        Wall time of each :meth:`update` (s).
    """

    def __init__(self, model: CpppmsModel, sensors: RigSensorOptions | None = None, **options):
        self.options = o = self._configure(model, sensors, MHEOptions, options)
        ekf_options = {k: getattr(o, k) for k in EKFOptions.names()}
        #: the EKF of the arrival cost and of the first samples
        self.ekf = ExtendedKalmanFilter(model, self.sensors, **ekf_options)
        self.n_y = self.ekf.n_y
        self._build()
        compiled = have_compiler() if o.compile is None else o.compile
        fast = compile_function if compiled else (lambda f: f)
        self._rti = BufferedFunction(fast(self.rti_function))
        self._predict = BufferedFunction(fast(self._parts.step))
        self._gn = BufferedFunction(fast(self.gn_function)) if o.mode == "converged" else None
        #: Gauss-Newton iterations of each update ("converged")
        self.iterations: list[int] = []
        self._init_estimate(model)
        self.update_times: list[float] = []
        self.reset(np.r_[model.home, np.zeros(4), model.params.P_mean])

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        o, M, ny = self.options, self.options.horizon, self.n_y
        n = NX_AUG
        parts = self._parts = augmented_model(self.model, o, self.sensors)
        floor = np.full(n, 1e-7)
        W_q = ca.DM(1.0 / np.maximum(parts.q_sd, floor))
        W_r = ca.DM(1.0 / parts.r_sd)
        xa, xb = ca.SX.sym("xa", n), ca.SX.sym("xb", n)
        th, dth, U, y = (
            ca.SX.sym("theta", 5),
            ca.SX.sym("dtheta", 5),
            ca.SX.sym("U"),
            ca.SX.sym("y", ny),
        )
        h_b, C_b = parts.measure(xb, th, dth)
        xa_next, J = parts.predict(xa, th, dth, U)
        r = ca.vertcat(W_q * (xb - xa_next), W_r * (y - h_b))
        # the step's sensitivity as the EKF's transition, exp(dt J) to second order
        # (an inexact-Jacobian RTI, as the NMPC's: the exact derivative of the RK4 map
        # runs through its four stages; "converged" solves the exact NLP)
        F = ca.DM.eye(n) + o.dt * J + (0.5 * o.dt**2) * ca.mtimes(J, J)
        Ja = ca.vertcat(-ca.diag(W_q) @ F, ca.DM(ny, n))
        Jb = ca.vertcat(ca.diag(W_q), -ca.diag(W_r) @ C_b)
        stage = ca.Function("mhe_stage", [xa, xb, th, dth, U, y], [r, Ja, Jb])
        # the exact derivatives of the same residuals ("converged")
        r_x = ca.vertcat(W_q * (xb - parts.step(xa, th, dth, U)), W_r * (y - h_b))
        stage_exact = ca.Function(
            "mhe_stage_exact", [xa, xb, th, dth, U, y],
            [r_x, ca.jacobian(r_x, xa), ca.jacobian(r_x, xb)],
        )  # fmt: skip
        X = ca.MX.sym("X", n, M + 1)
        TH, DTH = ca.MX.sym("theta", 5, M), ca.MX.sym("dtheta", 5, M)
        UU, Y = ca.MX.sym("U", 1, M), ca.MX.sym("Y", ny, M)
        xbar, L0 = ca.MX.sym("xi_bar", n), ca.MX.sym("L0", n, n)
        ins = [X, TH, DTH, UU, Y, xbar, L0]
        names = ["X", "theta", "dtheta", "U", "Y", "xi_bar", "L0"]

        def gauss_newton(stage_fn, name):
            R, Ja, Jb = stage_fn.map(M)(X[:, :M], X[:, 1:], TH, DTH, UU, Y)
            r0 = ca.mtimes(L0, X[:, 0] - xbar)
            cost = 0.5 * (ca.sumsqr(r0) + ca.sumsqr(R))
            # the Gauss-Newton normal equations, block tridiagonal
            zero = ca.MX(n, n)
            diag = [ca.mtimes(L0.T, L0)] + [zero] * M
            off = []
            g = [ca.mtimes(L0.T, r0)] + [ca.MX(n, 1)] * M
            for k in range(M):
                A, B, rk = Ja[:, k * n : (k + 1) * n], Jb[:, k * n : (k + 1) * n], R[:, k]
                diag[k] = diag[k] + ca.mtimes(A.T, A)
                diag[k + 1] = diag[k + 1] + ca.mtimes(B.T, B)
                off.append(ca.mtimes(A.T, B))
                g[k] = g[k] + ca.mtimes(A.T, rk)
                g[k + 1] = g[k + 1] + ca.mtimes(B.T, rk)
            rows = []
            for i in range(M + 1):
                row = []
                for j in range(M + 1):
                    if i == j:
                        row.append(diag[i])
                    elif j == i + 1:
                        row.append(off[i])
                    elif i == j + 1:
                        row.append(off[j].T)
                    else:
                        row.append(zero)
                rows.append(row)
            step = -ca.solve(ca.blockcat(rows), ca.vertcat(*g), "ldl")
            X_new = X + ca.reshape(step, n, M + 1)
            return ca.Function(name, ins, [X_new, cost, ca.norm_inf(step)], names,
                               ["X_next", "cost", "step"])  # fmt: skip

        self.rti_function = gauss_newton(stage, "mhe_rti")
        #: one exact Gauss-Newton step (``"converged"`` iterates it)
        self.gn_function = gauss_newton(stage_exact, "mhe_gn")
        cost = self.rti_function(*ins)[1]
        par = ca.vertcat(*[ca.vec(v) for v in ins[1:]])
        w = ca.vec(X)
        f_par = ca.Function("mhe_cost", [w, *ins[1:]], [cost])
        p = ca.MX.sym("p", par.numel())
        offs, args = 0, []
        for v in ins[1:]:
            k = v.numel()
            args.append(ca.reshape(p[offs : offs + k], v.size1(), v.size2()))
            offs += k
        wx = ca.MX.sym("w", w.numel())
        self.nlp = {"x": wx, "p": p, "f": f_par(wx, *args)}

    # ------------------------------------------------------------------ run
    def reset(self, x0, *, sigma=None) -> None:
        """Start afresh from the state ``x0`` (9): an empty window, the EKF reset with
        the initial covariance of :class:`EKFOptions` (or ``sigma``, 18 standard
        deviations)."""
        self.ekf.reset(x0, sigma=sigma)
        self.xi = self.ekf.xi.copy()
        self._theta = None
        M, ny = self.options.horizon, self.n_y
        self._history = [(self.ekf.xi.copy(), self.ekf.cov.copy())]
        self._TH, self._DTH = np.zeros((M, 5)), np.zeros((M, 5))
        self._U, self._Y = np.zeros(M), np.zeros((M, ny))
        self._n = 0
        self._X: np.ndarray | None = None
        self._xbar = self._P0 = None
        self.update_times = []

    def update(self, theta, dtheta, U: float, measurement: Measurement) -> np.ndarray:
        """One sample (the arguments of :meth:`ExtendedKalmanFilter.update`); returns
        the estimated state (9) at the newest sample."""
        o, M = self.options, self.options.horizon
        y = self.ekf.measurement_vector(measurement)
        if not np.all(np.isfinite(y)):
            raise OptionError(f"measurement = {y.tolist()} has a value that is not finite")
        t0 = time.perf_counter()
        theta = np.asarray(theta, dtype=float).reshape(5)
        dtheta = np.asarray(dtheta, dtype=float).reshape(5)
        leaving = (self._TH[0].copy(), self._DTH[0].copy(), float(self._U[0]), self._Y[0].copy())
        for buf, val in ((self._TH, theta), (self._DTH, dtheta), (self._U, U), (self._Y, y)):
            buf[:-1] = buf[1:]
            buf[-1] = val
        self._n += 1
        self._theta = theta + o.dt * dtheta
        if self._n <= M:  # filling the window: the EKF's estimate
            self.ekf.update(theta, dtheta, U, measurement)
            self._history.append((self.ekf.xi.copy(), self.ekf.cov.copy()))
            self.xi = self.ekf.xi.copy()
            if self._n == M:  # the window is full: its first guess, its arrival
                self._X = np.array([h[0] for h in self._history[-(M + 1) :]]).T
                self._xbar, self._P0 = self._history[-(M + 1)]
                self._history = []
            self.update_times.append(time.perf_counter() - t0)
            return self.xi[:9].copy()
        # the oldest sample leaves: the arrival moves to the next state
        X_old = self._X
        if o.arrival == "ekf":
            th0, dth0, U0, y1 = leaving
            _, P1 = self.ekf._step(X_old[:, 0], self._P0.ravel(order="F"), th0, dth0, U0, y1)
            self._P0 = P1.reshape(NX_AUG, NX_AUG, order="F")
        self._xbar = X_old[:, 1].copy()
        X_lin = np.empty_like(X_old)
        X_lin[:, :-1] = X_old[:, 1:]
        X_lin[:, -1] = self._predict(X_old[:, -1], theta, dtheta, U)[0]
        L0 = self._arrival_weight()
        # column-major, as CasADi stores them: the buffers' rows are the columns
        args = (self._TH.ravel(), self._DTH.ravel(), self._U, self._Y.ravel(), self._xbar,
                L0.ravel(order="F"))  # fmt: skip
        if self._gn is None:
            X_new = self._rti(X_lin.ravel(order="F"), *args)[0].reshape(NX_AUG, M + 1, order="F")
        else:
            X_new, iters = X_lin.ravel(order="F"), 0
            while iters < o.max_iter:
                X_new, _, step = self._gn(X_new, *args)
                iters += 1
                if not np.isfinite(step[0]) or step[0] <= o.tol * (1.0 + np.abs(X_new).max()):
                    break
            self.iterations.append(iters)
            X_new = X_new.reshape(NX_AUG, M + 1, order="F")
        self.update_times.append(time.perf_counter() - t0)
        if not np.all(np.isfinite(X_new)):
            raise FloatingPointError("the MHE diverged: its window is not finite")
        self._X = X_new
        self.xi = X_new[:, -1].copy()
        return self.xi[:9].copy()

    def _arrival_weight(self) -> np.ndarray:
        """``L_0`` with ``L_0^T L_0 = P_0^-1`` (the inverse of P_0's Cholesky factor)."""
        C = np.linalg.cholesky(0.5 * (self._P0 + self._P0.T))
        return np.linalg.solve(C, np.eye(NX_AUG))

    @property
    def window(self) -> np.ndarray | None:
        """The window's augmented states (18, horizon + 1), a copy; None until full."""
        return None if self._X is None else self._X.copy()
