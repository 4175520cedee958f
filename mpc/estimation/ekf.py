"""The extended Kalman filter on the augmented model (issue 15, deliver 2).

:class:`ExtendedKalmanFilter`: a discrete EKF on the smooth plant model augmented
with disturbance states (:mod:`mpc.estimation.model`), one ``casadi.Function`` built
once (predict over a control step, then update with a
:class:`~mpc.estimation.Measurement`).

The covariance is propagated with ``exp(dt J)`` to second order (``J`` the model's
Jacobian at the step's start, by the model's structure) and updated one measurement
at a time (the measurement covariance is diagonal, so in exact arithmetic this is the
batch update): each a rank-one downdate of the lower triangle, mirrored, so the
covariance stays symmetric. The whole step is one SX Function whose generated code
skips the model's structural zeros.
"""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np

from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.results import Status

from .base import EstimatorReport
from .model import NX_AUG, AugmentedEstimate, augmented_model
from .options import EKFOptions
from .sensors import Measurement, RigSensorOptions

__all__ = ["ExtendedKalmanFilter"]


def _sum(terms) -> ca.SX:
    """The sum of SX ``terms`` (0 for none)."""
    total = ca.SX(0)
    for t in terms:
        total = total + t
    return total


class ExtendedKalmanFilter(AugmentedEstimate):
    """EKF on the smooth model augmented with disturbances (module docstring).

    Parameters
    ----------
    model : CpppmsModel
        The estimator's model (nominal parameters).
    sensors : RigSensorOptions, optional
        The sensors' noise (the measurement covariance); default the rig's defaults.
    **options
        :class:`~mpc.estimation.EKFOptions`; unknown names raise
        :class:`~cpppms_ocp.errors.OptionError`.

    Attributes
    ----------
    step_function : casadi.Function
        ``(xi, Pc, theta, dtheta, U, y) -> (xi+, Pc+)``: predict over ``dt`` with the
        commanded winch ramp and voltage, then update with ``y``
        (:meth:`measurement_vector`: 13 or 9 values); ``Pc`` the covariance
        (18 x 18).
    predict_function : casadi.Function
        ``(xi, Pc, theta, dtheta, U) -> (xi+, Pc+)``: the prediction alone (an update
        whose measurement is refused).
    n_y : int
        Size of ``y``.
    update_times : list of float
        Wall time of each :meth:`update` (s).
    """

    name = "ekf"

    def __init__(self, model: CpppmsModel, sensors: RigSensorOptions | None = None, **options):
        self.options = o = self._configure(model, sensors, EKFOptions, options)
        self.step_function, self.predict_function = self._build()
        compiled = have_compiler() if o.compile is None else o.compile
        self._step = BufferedFunction(
            compile_function(self.step_function) if compiled else self.step_function
        )
        # evaluated only when a measurement is refused: interpreted, nothing to compile
        self._predict = BufferedFunction(self.predict_function)
        self._init_estimate(model)
        self.cov = np.eye(NX_AUG)
        self.update_times: list[float] = []

    # ------------------------------------------------------------------ model
    def _build(self) -> tuple[ca.Function, ca.Function]:
        """The step as one SX Function, straight-line code that skips the model's
        structural zeros: the prediction ``F P F^T + Q`` with ``F = I + A``, ``A``
        nonzero in 9 rows only, and the update one measurement at a time (``R`` is
        diagonal; in exact arithmetic the batch update, to 1e-9 in the test), each a
        rank-one downdate of the lower triangle. About a third of the time of dense
        18 x 18 products in the Joseph form (docs/estimation.md, "Speed"). Also the
        prediction alone."""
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
        predict = ca.Function(
            "ekf_predict_only",
            [xi, Pc, theta, dtheta, U],
            [x_pred, ca.blockcat(Pp)],
            ["xi", "Pc", "theta", "dtheta", "U"],
            ["xi_next", "Pc_next"],
        )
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
        step = ca.Function(
            "ekf_step",
            [xi, Pc, theta, dtheta, U, y],
            [x_pred + ca.vertcat(*dx), ca.blockcat(Pp)],
            ["xi", "Pc", "theta", "dtheta", "U", "y"],
            ["xi_next", "Pc_next"],
        )
        return step, predict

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
        initial covariance of :class:`~mpc.estimation.EKFOptions` (or ``sigma``, 18
        standard deviations)."""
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

    def covariance_step(self, xi, cov, theta, dtheta, U: float, y) -> tuple[np.ndarray, np.ndarray]:
        """One filter step from the estimate ``xi`` (18) and covariance ``cov``
        (18 x 18) with the inputs and the measurement vector ``y``
        (:meth:`measurement_vector`), without changing the filter: the next estimate
        and covariance (the MHE's arrival cost propagates its covariance with it).

        Returns
        -------
        (ndarray (18,), ndarray (18, 18))
        """
        xi_next, cov_next = self._step(
            np.asarray(xi, dtype=float), np.asarray(cov, dtype=float).ravel(order="F"),
            theta, dtheta, U, y,
        )  # fmt: skip
        return xi_next, cov_next.reshape(NX_AUG, NX_AUG, order="F")

    def update(self, theta, dtheta, U: float, measurement: Measurement) -> EstimatorReport:
        """One step: predict over ``dt`` with the winch ramp ``theta`` (rad),
        ``dtheta`` (rad/s) and voltage ``U`` (V) applied since the last update, then
        correct with ``measurement``.

        Returns
        -------
        EstimatorReport
            OPTIMAL; REJECTED when a reading is not finite or outside its sensor's
            range (:meth:`reading_ranges`), or when the correction would put the
            estimate outside the model's valid range (the estimate is only
            predicted; it is held when an input is not finite); DIVERGED when the
            prediction itself is not finite or outside that range (the last estimate
            is kept).
        """
        t0 = time.perf_counter()
        theta, dtheta, U = self._inputs(theta, dtheta, U)
        y = self.measurement_vector(measurement)
        why = self._refusal(theta, dtheta, U, y)
        cov = self.cov.ravel(order="F")
        if why and not why.startswith("measurement"):  # no prediction without inputs
            return self._report(Status.REJECTED, t0, why + "; the estimate is held")
        if why:
            xi, cov_next = self._predict(self.xi, cov, theta, dtheta, U)
        else:
            xi, cov_next = self._step(self.xi, cov, theta, dtheta, U, y)
            outside = self._out_of_range(xi) if math.isfinite(xi.sum()) else ""
            if outside:  # gated: the correction would leave the model's range
                why = f"measurement rejected: the correction would give {outside}"
                xi, cov_next = self._predict(self.xi, cov, theta, dtheta, U)
        finite = math.isfinite(xi.sum() + cov_next.sum())
        outside = self._out_of_range(xi) if finite and why else ""
        if not finite or outside:
            what = "not finite" if not finite else outside
            return self._report(
                Status.DIVERGED, t0,
                f"the EKF's prediction is {what}; the last estimate is kept (reset the filter)",
            )  # fmt: skip
        self.xi, self.cov = xi, cov_next.reshape(NX_AUG, NX_AUG, order="F")
        self._theta = theta + self.options.dt * dtheta
        if why:
            return self._report(Status.REJECTED, t0, why + "; the estimate is predicted only")
        return self._report(Status.OPTIMAL, t0)
