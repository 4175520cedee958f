"""Moving-horizon estimation on the EKF's augmented model (issue 15, deliver 2)."""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.results import Status

from .base import EstimatorReport
from .ekf import ExtendedKalmanFilter
from .model import NX_AUG, AugmentedEstimate, augmented_model
from .options import EKFOptions, MHEOptions
from .sensors import Measurement, RigSensorOptions

__all__ = ["MovingHorizonEstimator"]


class MovingHorizonEstimator(AugmentedEstimate):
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
    (``arrival = "ekf"``). Until the window has filled, the estimate is the EKF's,
    which runs on every sample beside the window: a sample whose reading is refused
    (not finite) restarts the window from the EKF, which predicts over it.

    Parameters
    ----------
    model : CpppmsModel
        The estimator's model.
    sensors : RigSensorOptions, optional
        The sensors' noise; default the rig's.
    **options
        :class:`~mpc.estimation.MHEOptions`; unknown names raise
        :class:`~cpppms_ocp.errors.OptionError`.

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

    name = "mhe"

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
        the initial covariance of :class:`~mpc.estimation.EKFOptions` (or ``sigma``, 18 standard
        deviations)."""
        self.ekf.reset(x0, sigma=sigma)
        self.xi = self.ekf.xi.copy()
        self._theta = None
        self._restart(self.ekf.xi, self.ekf.cov)
        self.update_times = []

    def update(self, theta, dtheta, U: float, measurement: Measurement) -> EstimatorReport:
        """One sample (the arguments of :meth:`ExtendedKalmanFilter.update`).

        Returns
        -------
        EstimatorReport
            The estimate at the newest sample. OPTIMAL; REJECTED when a reading is
            not finite (the window restarts from the EKF, which predicts over the
            sample; the estimate is held when an input is not finite);
            ITERATION_LIMIT when ``"converged"`` stopped at ``max_iter``; DIVERGED
            when the window is not finite (the last finite estimate is kept).
        """
        o, M = self.options, self.options.horizon
        t0 = time.perf_counter()
        theta, dtheta, U = self._inputs(theta, dtheta, U)
        y = self.measurement_vector(measurement)
        why = self._refusal(theta, dtheta, U, y)
        if why and not why.startswith("measurement"):
            return self._report(Status.REJECTED, t0, why + "; the estimate is held")
        ekf = self.ekf.update(theta, dtheta, U, measurement)
        if ekf.status is Status.DIVERGED:
            return self._report(Status.DIVERGED, t0, "the MHE's EKF " + ekf.message[8:])
        if why:  # the window starts again from the EKF's prediction
            self._restart(self.ekf.xi, self.ekf.cov)
            self.xi = self.ekf.xi.copy()
            self._theta = theta + o.dt * dtheta
            return self._report(
                Status.REJECTED, t0, why + "; the window restarts from the EKF's prediction"
            )
        leaving = (self._TH[0].copy(), self._DTH[0].copy(), float(self._U[0]), self._Y[0].copy())
        for buf, val in ((self._TH, theta), (self._DTH, dtheta), (self._U, U), (self._Y, y)):
            buf[:-1] = buf[1:]
            buf[-1] = val
        self._n += 1
        self._theta = theta + o.dt * dtheta
        if self._n <= M:  # filling the window: the EKF's estimate
            self._history.append((self.ekf.xi.copy(), self.ekf.cov.copy()))
            self.xi = self.ekf.xi.copy()
            if self._n == M:  # the window is full: its first guess, its arrival
                self._X = np.array([h[0] for h in self._history[-(M + 1) :]]).T
                self._xbar, self._P0 = self._history[-(M + 1)]
                self._history = []
            return self._report(Status.OPTIMAL, t0)
        # the oldest sample leaves: the arrival moves to the next state
        X_old = self._X
        if o.arrival == "ekf":
            th0, dth0, U0, y1 = leaving
            _, self._P0 = self.ekf.covariance_step(X_old[:, 0], self._P0, th0, dth0, U0, y1)
        self._xbar = X_old[:, 1].copy()
        X_lin = np.empty_like(X_old)
        X_lin[:, :-1] = X_old[:, 1:]
        X_lin[:, -1] = self._predict(X_old[:, -1], theta, dtheta, U)[0]
        L0 = self._arrival_weight()
        # column-major, as CasADi stores them: the buffers' rows are the columns
        args = (self._TH.ravel(), self._DTH.ravel(), self._U, self._Y.ravel(), self._xbar,
                L0.ravel(order="F"))  # fmt: skip
        status, message, iters = Status.OPTIMAL, "", 1
        if self._gn is None:
            X_new = self._rti(X_lin.ravel(order="F"), *args)[0].reshape(NX_AUG, M + 1, order="F")
        else:
            X_new, iters, converged = X_lin.ravel(order="F"), 0, False
            while iters < o.max_iter:
                X_new, _, step = self._gn(X_new, *args)
                iters += 1
                if not np.isfinite(step[0]):
                    break
                if step[0] <= o.tol * (1.0 + np.abs(X_new).max()):
                    converged = True
                    break
            self.iterations.append(iters)
            X_new = X_new.reshape(NX_AUG, M + 1, order="F")
            if not converged and np.all(np.isfinite(X_new)):
                status = Status.ITERATION_LIMIT
                message = (
                    f"Gauss-Newton stopped at max_iter = {o.max_iter} with a step of "
                    f"{step[0]:.3g} (tolerance {o.tol:g} of the window's scale)"
                )
        outside = self._out_of_range(X_new[:, -1]) if np.all(np.isfinite(X_new)) else ""
        if outside:  # gated: the window's estimate left the model's range
            self._restart(self.ekf.xi, self.ekf.cov)
            self.xi = self.ekf.xi.copy()
            return self._report(
                Status.REJECTED, t0,
                f"the window's estimate would give {outside}; it restarts from the EKF",
                iters,
            )  # fmt: skip
        if not np.all(np.isfinite(X_new)):
            return self._report(
                Status.DIVERGED, t0,
                "the MHE's window is not finite; the last finite estimate is kept (reset it)",
                iters,
            )  # fmt: skip
        self._X = X_new
        self.xi = X_new[:, -1].copy()
        return self._report(status, t0, message, iters)

    def _restart(self, xi, cov) -> None:
        """An empty window whose first state is ``xi`` with covariance ``cov``."""
        M, ny = self.options.horizon, self.n_y
        self._history = [(np.array(xi, dtype=float), np.array(cov, dtype=float))]
        self._TH, self._DTH = np.zeros((M, 5)), np.zeros((M, 5))
        self._U, self._Y = np.zeros(M), np.zeros((M, ny))
        self._n = 0
        self._X: np.ndarray | None = None
        self._xbar = self._P0 = None

    def _arrival_weight(self) -> np.ndarray:
        """``L_0`` with ``L_0^T L_0 = P_0^-1`` (the inverse of P_0's Cholesky factor)."""
        C = np.linalg.cholesky(0.5 * (self._P0 + self._P0.T))
        return np.linalg.solve(C, np.eye(NX_AUG))

    @property
    def window(self) -> np.ndarray | None:
        """The window's augmented states (18, horizon + 1), a copy; None until full."""
        return None if self._X is None else self._X.copy()
