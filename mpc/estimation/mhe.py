"""Moving-horizon estimation on the EKF's augmented model (issues 15 and 26)."""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np

from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.results import Status

from .base import EstimatorReport
from .ekf import ExtendedKalmanFilter
from .model import AugmentedEstimate
from .options import EKFOptions, MHEOptions
from .sensors import Measurement, RigSensorOptions

__all__ = ["MovingHorizonEstimator"]


def _forward(R, B):
    """``R^-T B`` for an upper-triangular ``R`` (forward substitution, SX)."""
    n = R.size1()
    rows = []
    for i in range(n):
        acc = B[i, :]
        for j in range(i):
            acc = acc - R[j, i] * rows[j]
        rows.append(acc / R[i, i])
    return ca.vertcat(*rows)


def _back(R, B):
    """``R^-1 B`` for an upper-triangular ``R`` (back substitution, SX)."""
    n = R.size1()
    rows = [None] * n
    for i in range(n - 1, -1, -1):
        acc = B[i, :]
        for j in range(i + 1, n):
            acc = acc - R[i, j] * rows[j]
        rows[i] = acc / R[i, i]
    return ca.vertcat(*rows)


class MovingHorizonEstimator(AugmentedEstimate):
    """Moving-horizon estimation on the EKF's augmented model, a bound-constrained
    least-squares problem over the last ``horizon`` instants.

    Window (``M = horizon``): the augmented states ``X = [xi_0, ..., xi_M]`` at the
    last M + 1 instants, the winch ramps and voltages ``u_k`` between them and the
    readings ``y_1..y_M`` taken at them (NaN: missing; delayed readings arrive in
    their instant's place, as the EKF's). Cost ``1/2 |r|^2`` of the residuals

    - arrival: ``L_0 (xi_0 - xi_bar)``, ``P_0^-1 = L_0^T L_0``;
    - process: ``W_q (xi_{k+1} - f(xi_k, u_k))`` (``f`` the EKF's RK4 step);
    - measurement: ``W_r (y_{k+1} - h(xi_{k+1}, u_k))``, the rows of missing or
      faulty readings left out;

    ``W_q``, ``W_r`` the inverse one-step standard deviations of :class:`EKFOptions`
    and the sensors (a floor of 1e-7 where the EKF has none: the positions, which
    its model integrates exactly), subject to bounds on every state of the window:
    the pressure in ``[P0, P_s]``, the support length in its valid range, ``beta``
    inside ``(-pi/2, pi/2)``, ``|kappa| <= 0.5`` (the tensions are non-negative by
    the model's smoothed cable law).

    The arrival cost is the filtering one: ``xi_bar`` and ``P_0`` are the estimate
    and covariance of the EKF that runs beside the window at the window's first
    instant (``arrival = "ekf"``; ``"fixed"`` keeps the initial covariance). Data
    are then counted once: the EKF's estimate at the window's start summarises
    what came before it. ``"rti"``: one Gauss-Newton step per update from the
    shifted window (the newest state predicted), the step's sensitivity taken as
    the EKF's transition ``I + dt J + dt^2 J^2 / 2`` (an inexact-Jacobian RTI), the
    normal equations assembled stage-wise (block tridiagonal) and solved by a
    sparse LDL^T, one compiled Function; when the step leaves a bound, the step is
    the bound-constrained QP's (CasADi's ``qrqp``). ``"converged"``: Gauss-Newton on
    the exact derivatives until the step vanishes (:attr:`nlp` is the window's
    problem; ``tests/test_estimators.py`` checks both against IPOPT). Until the
    window has filled, the estimate is the EKF's.

    Parameters
    ----------
    model : CpppmsModel
        The estimator's model.
    sensors : RigSensorOptions, optional
        The sensors; default the rig's.
    **options
        :class:`~mpc.estimation.MHEOptions`; unknown names raise
        :class:`~cpppms_ocp.errors.OptionError`.

    Attributes
    ----------
    rti_function, gn_function : casadi.Function
        ``(X, theta, dtheta, U, Y, mask, xi_bar, L0, F) -> (X+, cost, step)``: one
        Gauss-Newton step, with the inexact sensitivity (the EKF's transitions
        ``F``) and the exact one (``F`` unused).
    nlp : dict
        ``{"x", "p", "f"}``: the window's NLP (``p`` the data in the order above);
        its bounds :attr:`lbx`, :attr:`ubx`.
    ekf : ExtendedKalmanFilter
        The filter beside the window (its history holds the window's data).
    update_times : list of float
        Wall time of each :meth:`update` (s).
    """

    name = "mhe"

    def __init__(self, model: CpppmsModel, sensors: RigSensorOptions | None = None, **options):
        self.options = o = self._configure(model, sensors, MHEOptions, options)
        ekf_options = {k: getattr(o, k) for k in EKFOptions.names()}
        M = o.horizon
        #: the EKF of the arrival cost and of the first samples
        self.ekf = ExtendedKalmanFilter(model, self.sensors, history=M + 1, **ekf_options)
        self.n_y, self.layout, self.nx = self.ekf.n_y, self.ekf.layout, self.ekf.nx
        self._parts = self.ekf.parts
        self._build()
        compiled = have_compiler() if o.compile is None else o.compile
        fast = compile_function if compiled else (lambda f: f)
        self._rti = BufferedFunction(fast(self.rti_function))
        self._predict = BufferedFunction(fast(self._parts.step))
        self._gn = BufferedFunction(fast(self.gn_function)) if o.mode == "converged" else None
        self._qp_data = BufferedFunction(fast(self.qp_data_function))
        # L_0 with L_0^T L_0 = P_0^-1: P_0 = R^T R (Cholesky), L_0 = R^-T
        P0 = ca.SX.sym("P0", self.nx, self.nx)
        R0 = ca.chol(0.5 * (P0 + P0.T))
        L0 = ca.densify(_forward(R0, ca.SX.eye(self.nx)))
        self._L0 = BufferedFunction(fast(ca.Function("mhe_arrival_weight", [P0], [L0])))
        quiet = {"print_iter": False, "print_header": False, "print_info": False}
        sparsity = {"h": self._H_sparsity, "a": ca.Sparsity(0, self._H_sparsity.size1())}
        self._qp = ca.conic("mhe_qp", "qrqp", sparsity, {**quiet, "error_on_fail": False})
        #: Gauss-Newton iterations of each update ("converged")
        self.iterations: list[int] = []
        self._init_ranges()
        self.update_times: list[float] = []
        self.bounded = 0
        self.reset()

    # ------------------------------------------------------------------ build
    @property
    def load_cell_zero(self) -> np.ndarray:
        """The load cells' zero offsets (5, N) its EKF subtracts (a tare; see
        :attr:`ExtendedKalmanFilter.load_cell_zero`)."""
        return self.ekf.load_cell_zero

    @load_cell_zero.setter
    def load_cell_zero(self, zero) -> None:
        self.ekf.load_cell_zero = zero

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of one augmented state (class docstring)."""
        n, A, p = self.nx, self.layout, self.model.params
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        lo[1], hi[1] = -0.5 * math.pi + 1e-3, 0.5 * math.pi - 1e-3
        lo[3], hi[3] = p.h1_range
        lo[8], hi[8] = p.P0, p.P_s
        lo[A.kappa], hi[A.kappa] = -0.5, 0.5
        return lo, hi

    def _build(self) -> None:
        o, M, ny, n = self.options, self.options.horizon, self.n_y, self.nx
        parts = self._parts
        floor = np.full(n, 1e-7)
        W_q = ca.DM(1.0 / np.maximum(parts.q_sd, floor))
        xa, xb = ca.SX.sym("xa", n), ca.SX.sym("xb", n)
        th, dth, U, y, mk = (
            ca.SX.sym("theta", 5),
            ca.SX.sym("dtheta", 5),
            ca.SX.sym("U"),
            ca.SX.sym("y", ny),
            ca.SX.sym("mask", ny),
        )
        h_b, C_b, D_b = parts.measure(xb, th, dth)
        # the encoders' quantisation in the load cells' variance, as the EKF's (the
        # weights are held at the linearisation point: Gauss-Newton)
        var = ca.DM(parts.r_sd**2) + parts.theta_var * ca.sum2(D_b * D_b)
        Wm = mk / ca.sqrt(var)  # the rows of missing readings are zero
        # the step's sensitivity as the EKF's transition, exp(dt J) to second order,
        # at the EKF's estimate (an inexact-Jacobian RTI, as the NMPC's: the exact
        # derivative of the RK4 map runs through its four stages; "converged" solves
        # the exact problem)
        Fs = ca.SX.sym("F", self.ekf.F_sparsity)
        r = ca.vertcat(W_q * (xb - parts.step(xa, th, dth, U)), Wm * (y - h_b))
        Ja = ca.vertcat(-ca.diag(W_q) @ Fs, ca.DM(ny, n))
        Jb = ca.vertcat(ca.diag(W_q), -ca.diag(Wm) @ C_b)

        def blocks(Ja, Jb, name):
            """A stage's part of the normal equations, in SX (the products skip the
            structural zeros): ``A^T A``, ``B^T B``, ``A^T B``, ``A^T r``, ``B^T r``
            and ``|r|^2``."""
            return ca.Function(
                name, [xa, xb, th, dth, U, y, mk, Fs],
                [Ja.T @ Ja, Jb.T @ Jb, Ja.T @ Jb, Ja.T @ r, Jb.T @ r, ca.sumsqr(r)],
            )  # fmt: skip

        stage = blocks(Ja, Jb, "mhe_stage")
        # the exact derivatives of the same residuals ("converged")
        stage_exact = blocks(ca.jacobian(r, xa), ca.jacobian(r, xb), "mhe_stage_exact")
        X = ca.MX.sym("X", n, M + 1)
        TH, DTH = ca.MX.sym("theta", 5, M), ca.MX.sym("dtheta", 5, M)
        UU, Y, MK = ca.MX.sym("U", 1, M), ca.MX.sym("Y", ny, M), ca.MX.sym("mask", ny, M)
        xbar, L0 = ca.MX.sym("xi_bar", n), ca.MX.sym("L0", n, n)
        FF = ca.MX.sym("F", ca.repmat(self.ekf.F_sparsity, 1, M))
        ins = [X, TH, DTH, UU, Y, MK, xbar, L0, FF]
        names = ["X", "theta", "dtheta", "U", "Y", "mask", "xi_bar", "L0", "F"]

        def normal_equations(stage_fn):
            AA, BB, AB, Ar, Br, rr = stage_fn.map(M)(X[:, :M], X[:, 1:], TH, DTH, UU, Y, MK, FF)
            r0 = ca.mtimes(L0, X[:, 0] - xbar)
            cost = 0.5 * (ca.sumsqr(r0) + ca.sum2(rr))
            # the Gauss-Newton normal equations, block tridiagonal
            zero = ca.MX(n, n)
            diag = [ca.mtimes(L0.T, L0)] + [zero] * M
            off = []
            g = [ca.mtimes(L0.T, r0)] + [ca.MX(n, 1)] * M
            for k in range(M):
                cols = slice(k * n, (k + 1) * n)
                diag[k] = diag[k] + AA[:, cols]
                diag[k + 1] = diag[k + 1] + BB[:, cols]
                off.append(AB[:, cols])
                g[k] = g[k] + Ar[:, k]
                g[k + 1] = g[k + 1] + Br[:, k]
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
            return ca.blockcat(rows), ca.vertcat(*g), cost

        sc = ca.DM(self.ekf.initial_sigma())

        def gauss_newton(stage_fn, name):
            """One Gauss-Newton step: the block-tridiagonal normal equations
            eliminated stage by stage (a Riccati recursion: a Cholesky factor of
            each n x n Schur complement, ``mapaccum`` over the stages), then
            substituted back."""
            Sa, va = ca.SX.sym("S", n, n), ca.SX.sym("v", n)
            AA, BB, AB, Ar, Br, rr = stage_fn(xa, xb, th, dth, U, y, mk, Fs)
            # in the scaled variables z = X / sc (the weights span 1e7 to 1e-3
            # otherwise, beyond what a Cholesky factor resolves)
            Ds = ca.diag(sc)
            AA, BB, AB = Ds @ AA @ Ds, Ds @ BB @ Ds, Ds @ AB @ Ds
            Ar, Br = sc * Ar, sc * Br
            R = ca.chol(Sa + AA)  # S_k = R^T R
            # Y = R^-T O_k, w = R^-T v_k: the Schur complement B - O^T S^-1 O is
            # B - Y^T Y (its lower triangle, mirrored), and the back substitution
            # z_k = S^-1 (v_k - O_k z_k+1) = R^-1 (w - Y z_k+1)
            Yw = _forward(R, ca.horzcat(AB, va + Ar))
            Yo, wo = Yw[:, :n], Yw[:, n]
            YtY = ca.SX(n, n)
            for i in range(n):
                for j in range(i + 1):
                    YtY[i, j] = YtY[j, i] = ca.dot(Yo[:, i], Yo[:, j])
            eliminate = ca.Function(
                f"{name}_eliminate", [Sa, va, xa, xb, th, dth, U, y, mk, Fs],
                [BB - YtY, Br - Yo.T @ wo, R, Yo, wo, rr],
            )  # fmt: skip
            fwd = eliminate.mapaccum(f"{name}_forward", M, [0, 1], [0, 1])
            r0 = ca.mtimes(L0, X[:, 0] - xbar)
            L0s = ca.mtimes(L0, ca.diag(sc))
            S_M, v_M, Rs, Ys, ws, rrs = fwd(
                ca.mtimes(L0s.T, L0s), ca.mtimes(L0s.T, r0), X[:, :M], X[:, 1:], TH, DTH, UU,
                Y, MK, FF,
            )  # fmt: skip
            cost = 0.5 * (ca.sumsqr(r0) + ca.sum2(rrs))
            Sl, vl = ca.SX.sym("S", n, n), ca.SX.sym("v", n)
            Rl = ca.chol(Sl)
            last = ca.Function("mhe_last", [Sl, vl], [_back(Rl, _forward(Rl, vl))])
            z_next = last(S_M[:, -n:], v_M[:, -1])
            zs = [z_next]
            zk, Rk, Yk, wk = (ca.SX.sym("z", n), ca.SX.sym("R", n, n), ca.SX.sym("Y", n, n),
                              ca.SX.sym("w", n))  # fmt: skip
            back = ca.Function("mhe_back", [zk, Rk, Yk, wk], [_back(ca.triu(Rk), wk - Yk @ zk)])
            for k in range(M - 1, -1, -1):
                cols = slice(k * n, (k + 1) * n)
                z_next = back(z_next, Rs[:, cols], Ys[:, cols], ws[:, k])
                zs.append(z_next)
            step = -ca.repmat(sc, M + 1, 1) * ca.vertcat(*reversed(zs))
            X_new = X + ca.reshape(step, n, M + 1)
            return ca.Function(name, ins, [X_new, cost, ca.norm_inf(step)], names,
                               ["X_next", "cost", "step"])  # fmt: skip

        self.rti_function = gauss_newton(stage, "mhe_rti")
        #: one exact Gauss-Newton step (``"converged"`` iterates it)
        self.gn_function = gauss_newton(stage_exact, "mhe_gn")
        exact = o.mode == "converged"
        H, g, _ = normal_equations(stage_exact if exact else stage)
        self._H_sparsity = H.sparsity()
        #: ``(X, ...) -> (H, g)``: the normal equations, for the bound-constrained step
        self.qp_data_function = ca.Function("mhe_qp_data", ins, [H, g], names, ["H", "g"])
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
        lo, hi = self._bounds()
        #: bounds of the window's variables (``nlp``'s ``x``)
        self.lbx, self.ubx = np.tile(lo, M + 1), np.tile(hi, M + 1)

    # ------------------------------------------------------------------ run
    def reset(self, x0=None, *, sigma=None, theta0=None) -> None:
        """Start afresh: an empty window, the EKF reset from ``x0`` (9) or (None) from
        the first complete readings, with the initial covariance of
        :class:`~mpc.estimation.EKFOptions` (or ``sigma``, n standard deviations),
        the winches at ``theta0`` (as :meth:`ExtendedKalmanFilter.reset`)."""
        self.ekf.reset(x0, sigma=sigma, theta0=theta0)
        self.xi = self.ekf.xi.copy()
        self._X: np.ndarray | None = None
        self._args = None
        self._k_window = None
        self._P_fixed = None
        self.update_times = []
        self.iterations = []
        self.bounded = 0

    def update(self, theta, dtheta, U: float, measurement: Measurement) -> EstimatorReport:
        """One instant (the arguments of :meth:`ExtendedKalmanFilter.update`).

        Returns
        -------
        EstimatorReport
            The estimate at the newest instant: the EKF's report's status
            (REJECTED, FAULT: as the EKF's, which the window shares), or
            ITERATION_LIMIT when ``"converged"`` stopped at ``max_iter``; DIVERGED
            when the window is not finite (the last finite estimate is kept).
        """
        o, M, n = self.options, self.options.horizon, self.nx
        t0 = time.perf_counter()
        ekf = self.ekf.update(theta, dtheta, U, measurement)
        if ekf.status is Status.DIVERGED:
            return self._report(Status.DIVERGED, t0, "the MHE's EKF " + ekf.message[8:])
        slots = self.ekf._slots
        ready = self.ekf.initialized and len(slots) >= M + 1 and slots[-M - 1].xi is not None
        if not ready or self.ekf.held:
            self.xi = self.ekf.xi.copy()
            return self._pass(ekf, t0)
        window = list(slots)[-M - 1 :]
        first = window[0]
        k_new = window[-1].k
        TH = np.array([s.theta0 for s in window[1:]])
        DTH = np.array([s.dtheta for s in window[1:]])
        UU = np.array([s.U for s in window[1:]])
        Ys = np.array([s.y for s in window[1:]])
        present = np.isfinite(Ys)
        MK = (present & ~self.ekf._faulty).astype(float)
        Y = np.where(present, Ys, 0.0)
        xbar = first.xi
        if o.arrival == "ekf":
            P0 = first.cov
        else:
            if self._P_fixed is None:
                self._P_fixed = first.cov.copy()
            P0 = self._P_fixed
        # the first guess: the last window shifted (its newest state predicted), or,
        # at the first full window, the EKF's estimates
        X_lin = np.empty((n, M + 1))
        if self._X is not None and self._k_window == k_new - 1:
            X_lin[:, :-1] = self._X[:, 1:]
            X_lin[:, -1] = self._predict(self._X[:, -1], TH[-1], DTH[-1], UU[-1])[0]
        else:
            X_lin[:] = np.array([s.xi for s in window]).T
        X_lin[:, 0] = xbar  # the arrival's mean
        L0 = self._arrival_weight(P0)
        # column-major, as CasADi stores them: the arrays' rows are the columns
        FF = np.concatenate([s.F for s in window[1:]])
        args = (TH.ravel(), DTH.ravel(), UU, Y.ravel(), MK.ravel(), xbar, L0.ravel(order="F"), FF)
        self._args = args
        status, message, iters = ekf.status, ekf.message, 1
        X_new = self._solve(X_lin, args)
        if self._gn is not None:
            X_new, iters, converged, step = X_lin, 0, False, np.inf
            while iters < o.max_iter:
                X_next = self._solve(X_new, args, exact=True)
                step = float(np.max(np.abs(X_next - X_new))) if np.all(np.isfinite(X_next)) \
                    else math.nan  # fmt: skip
                X_new = X_next
                iters += 1
                if not math.isfinite(step):
                    break
                if step <= o.tol * (1.0 + np.abs(X_new).max()):
                    converged = True
                    break
            self.iterations.append(iters)
            if not converged and np.all(np.isfinite(X_new)) and status is Status.OPTIMAL:
                status = Status.ITERATION_LIMIT
                message = (
                    f"Gauss-Newton stopped at max_iter = {o.max_iter} with a step of "
                    f"{step:.3g} (tolerance {o.tol:g} of the window's scale)"
                )
        if not np.all(np.isfinite(X_new)):
            self._X = None
            self.xi = self.ekf.xi.copy()
            return self._report(
                Status.DIVERGED, t0,
                "the MHE's window is not finite; the last finite estimate is kept (reset it)",
                iters,
            )  # fmt: skip
        self._X, self._k_window = X_new, k_new
        self.xi = X_new[:, -1].copy()
        return self._report(status, t0, message, iters, faults=ekf.faults, used=ekf.used)

    def _pass(self, ekf: EstimatorReport, t0: float) -> EstimatorReport:
        """The EKF's report as the MHE's (the window not full yet)."""
        return self._report(ekf.status, t0, ekf.message, faults=ekf.faults, used=ekf.used,
                            ready=ekf.ready)  # fmt: skip

    def _solve(self, X_lin: np.ndarray, args, exact: bool = False) -> np.ndarray:
        """One Gauss-Newton step from ``X_lin``; the bound-constrained QP's step
        when the plain one leaves a bound."""
        M, n = self.options.horizon, self.nx
        fn = self._gn if exact else self._rti
        x = X_lin.ravel(order="F")
        X_new = fn(x, *args)[0]
        if not np.all(np.isfinite(X_new)):
            return X_new.reshape(n, M + 1, order="F")
        if np.all(X_new >= self.lbx) and np.all(X_new <= self.ubx):
            return X_new.reshape(n, M + 1, order="F")
        self.bounded += 1
        H, g = self._qp_data(x, *args)
        lo = np.maximum(self.lbx - x, -1e6)
        hi = np.minimum(self.ubx - x, 1e6)
        # a start outside its bounds: the step brings it back
        sol = self._qp(h=ca.DM(self._H_sparsity, H), g=g, lbx=lo, ubx=hi)
        step = np.array(sol["x"].full()).ravel()
        return (x + step).reshape(n, M + 1, order="F")

    def _arrival_weight(self, P0) -> np.ndarray:
        """``L_0`` with ``L_0^T L_0 = P_0^-1`` (the inverse of P_0's Cholesky factor,
        one compiled Function)."""
        L0 = np.asarray(self._L0(np.asarray(P0, dtype=float).ravel(order="F"))[0], dtype=float)
        return L0.reshape(self.nx, self.nx, order="F")

    def window_data(self) -> list[ca.DM]:
        """The last window's data, the inputs after ``X`` of :attr:`rti_function` in
        their shapes: ``theta, dtheta (5, M), U (1, M), Y, mask (n_y, M), xi_bar (n),
        L0 (n, n), F (n, n M)``. None before the window first filled."""
        if self._args is None:
            return None
        fn = self.rti_function
        return [ca.DM(fn.sparsity_in(i + 1), np.asarray(a, dtype=float).ravel())
                for i, a in enumerate(self._args)]  # fmt: skip

    @property
    def window(self) -> np.ndarray | None:
        """The window's augmented states (n, horizon + 1), a copy; None until full."""
        return None if self._X is None else self._X.copy()

    @property
    def initialized(self) -> bool:
        """Whether the estimator has started (its EKF's first complete readings)."""
        return self.ekf.initialized
