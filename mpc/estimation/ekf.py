"""The extended Kalman filter on the augmented model (issues 15 and 26).

:class:`ExtendedKalmanFilter`: a discrete EKF on the smooth plant model augmented
with disturbance states (:mod:`mpc.estimation.model`), its step one
``casadi.Function`` built once (predict over a control step, then update with the
readings that are there).

The step. The covariance is propagated with ``exp(dt J)`` to second order (``J`` the
model's Jacobian at the step's start, by the model's structure) and updated one
reading at a time (the measurement covariance is diagonal, so in exact arithmetic
this is the batch update): each a rank-one downdate of the lower triangle,
mirrored, so the covariance stays symmetric. A mask leaves out the readings that
did not arrive; a reading whose normalised innovation ``nu^2 / s`` exceeds
``gate^2`` is left out too (gated). The step also returns every reading's
normalised innovation (the NIS monitor's data). The whole step is one SX Function
whose generated code skips the model's structural zeros.

Around the step (Python, :meth:`ExtendedKalmanFilter.update`):

- **the winch input**: the encoders' readings, the ramp between two of them (a
  missing reading extrapolated by the command's rate): the servos' lag is in the
  readings, not in the model;
- **delays and multi-rate sensors**: a history of the last instants (their
  commands, readings and posteriors). A reading taken ``k`` instants ago goes into
  its instant's slot, and the filter runs again from that instant to now with
  every reading in its place: the estimate is the one a filter with no delay would
  give on the same data (tested to 1e-9);
- **initialisation** from the first complete readings (IMU orientation and rates,
  support length, pressure), not from the plant;
- **the NIS monitor**: each channel's normalised innovations summed over
  ``nis_window``; above the chi-square bound of that many samples (false-alarm
  probability ``false_alarm``), with no reading for ``stale`` seconds, or reading
  the same value ``stuck_samples`` times in a row, the channel is faulty: left out
  and named in the report (``Status.FAULT``) while the filter goes on with the
  other channels. A stale channel is back with its next reading, a marginal NIS
  failure once its innovations are within the bound; one above ``latch_ratio``
  times the bound stays out until :meth:`ExtendedKalmanFilter.clear_faults` (or a
  reset): once left out, a biased channel's innovations shrink as the estimate's
  covariance grows, and taking it back would let the filter absorb the bias. No
  channel is judged for ``fault_warmup`` seconds after the start.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.stats import chi2

from cpppms_ocp.allocation.kernels import check_vector
from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.results import Status

from .base import EstimatorReport
from .model import AugmentedEstimate, augmented_model
from .options import EKFOptions
from .sensors import CHANNEL_GROUP, Measurement, RigSensorOptions

__all__ = ["ExtendedKalmanFilter"]


def _sum(terms) -> ca.SX:
    """The sum of SX ``terms`` (0 for none)."""
    total = ca.SX(0)
    for t in terms:
        total = total + t
    return total


@dataclass
class _Slot:
    """One control instant of the filter's history."""

    k: int  # the instant's index since the reset
    t: float
    theta_cmd: np.ndarray  # the commanded ramp over the interval ending here
    dtheta_cmd: np.ndarray
    U: float
    enc: np.ndarray  # the encoders' reading taken here (NaN: none yet)
    y: np.ndarray  # the readings taken here (NaN: none yet)
    fresh: np.ndarray  # readings the monitor has not counted yet
    any_fresh: bool = False
    theta: np.ndarray | None = None  # the winch angles the model used here
    theta0: np.ndarray | None = None  # the ramp into this instant: start and rate
    dtheta: np.ndarray | None = None
    xi: np.ndarray | None = None  # the posterior here
    cov: np.ndarray | None = None
    z2: np.ndarray = field(default_factory=lambda: np.zeros(0))
    F: np.ndarray | None = None  # the transition into this instant (nonzeros)


class ExtendedKalmanFilter(AugmentedEstimate):
    """EKF on the smooth model augmented with disturbances (module docstring).

    Parameters
    ----------
    model : CpppmsModel
        The estimator's model (nominal parameters).
    sensors : RigSensorOptions, optional
        The sensors (their noise is the measurement covariance, their largest delay
        the history's length); default the rig's defaults.
    history : int, optional
        Instants kept for delayed readings (default: the sensors' largest delay in
        steps, plus one); the MHE asks for its window.
    **options
        :class:`~mpc.estimation.EKFOptions`; unknown names raise
        :class:`~cpppms_ocp.errors.OptionError`.

    Attributes
    ----------
    step_function : casadi.Function
        ``(xi, Pc, theta, dtheta, U, y, mask, gate2) -> (xi+, Pc+, z2, F)``: predict
        over ``dt`` with the winch ramp and voltage, then update with the readings
        ``y`` whose ``mask`` is 1 and whose normalised innovation is at most
        ``gate2``; ``z2`` every reading's normalised innovation; ``Pc`` the
        covariance (n x n); ``F`` the covariance's transition (the MHE's
        sensitivity).
    n_y : int
        Readings per instant (13, or 9 with ``measurement = "state"``).
    layout : Layout
        The augmented state's parts.
    update_times : list of float
        Wall time of each :meth:`update` (s).
    nis : list of (float, int)
        Each update's NIS over the readings it counted and their number.
    """

    name = "ekf"

    def __init__(
        self,
        model: CpppmsModel,
        sensors: RigSensorOptions | None = None,
        *,
        history: int | None = None,
        **options,
    ):
        self.options = o = self._configure(model, sensors, EKFOptions, options)
        self.parts = augmented_model(self.model, o, self.sensors)
        self.layout = self.parts.layout
        self.nx = self.layout.size
        self.step_function = self._build()
        compiled = have_compiler() if o.compile is None else o.compile
        self._step = BufferedFunction(
            compile_function(self.step_function) if compiled else self.step_function
        )
        self._init_ranges()
        qs, ths, ys, q0 = (ca.SX.sym("q", 4), ca.SX.sym("theta", 5), ca.SX.sym("y", 5),
                           ca.SX.sym("q0", 4))  # fmt: skip
        res = ca.vertcat(self.model.tensions_smooth(qs, ca.DM.zeros(4), ths) - ys, qs - q0)
        #: ``(q, theta, y_cells, q_prior) -> (r, dr/dq)``: the start's pose fit, the
        #: load cells at rest and a prior
        self.pose_fit = BufferedFunction(
            ca.Function("ekf_pose_fit", [qs, ths, ys, q0], [res, ca.densify(ca.jacobian(res, qs))])
        )
        delays = [] if o.measurement == "state" else list(self.sensors.delays)
        lag = max([round(d / o.dt) for d in delays], default=0)
        if history is not None and (not isinstance(history, int) or history < 1):
            raise OptionError(f"history = {history!r} must be an int >= 1 (instants)")
        self.history = max(lag + 1, history or 1)
        groups = CHANNEL_GROUP[5:] if o.measurement == "sensors" else (None,) * 9
        #: the readings (indices into y) of each sensor group
        self._group_idx = [np.array([k for k, g in enumerate(groups) if g == grp], dtype=int)
                           for grp in range(5)]  # fmt: skip
        #: the NIS monitor's window, in instants, and its bounds by sample count
        self._W = max(1, round(o.nis_window / o.dt))
        self._check_every = max(1, round(0.005 / o.dt))  # the fault decision, every 5 ms
        self._bound = np.array([_chi2_bound(n, o.false_alarm) if n else np.inf
                                for n in range(self._W + 1)])  # fmt: skip
        # with the state measured (nearly exact) the innovations are the model's
        # error, not noise: no gate and no monitor
        self._watch = o.measurement == "sensors"
        #: each reading's sensor noise (its standard deviation): a noisy channel
        #: never reads the same value twice in a row
        self._sigma_y = self.sensors.sigmas()[5:] if self._watch else np.zeros(self.n_y)
        self._noisy = self._sigma_y > 0
        self._gate2 = o.gate**2 if o.gate > 0 and self._watch else math.inf
        self._zeros_y = np.zeros(self.n_y)
        self._ones_y = np.ones(self.n_y)
        self.reset()

    # ------------------------------------------------------------------ model
    def _build(self) -> ca.Function:
        """The step as one SX Function, straight-line code that skips the model's
        structural zeros: the prediction ``F P F^T + Q`` with ``F = I + A``, ``A``
        nonzero in 9 rows only, and the update one reading at a time (``R`` is
        diagonal; in exact arithmetic the batch update, to 1e-9 in the test), each a
        rank-one downdate of the lower triangle, masked and gated. About a third of
        the time of dense products in the Joseph form (docs/estimation.md,
        "Speed")."""
        parts = self.parts
        h, n = self.options.dt, self.nx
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
        mask, gate2 = ca.SX.sym("mask", ny), ca.SX.sym("gate2")
        x_pred, J, _ = parts.predict(xi, theta, dtheta, U)
        A = h * J + (0.5 * h * h) * ca.mtimes(J, J)
        F = ca.SX.eye(n) + A
        #: the sparsity of the transition ``F = I + dt J + dt^2 J^2 / 2`` (output ``F``)
        self.F_sparsity = F.sparsity()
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
        y_pred, C, D = parts.measure(x_pred, theta, dtheta)
        dx = [ca.SX(0)] * n  # the correction so far, xi - x_pred
        z2 = []
        for k in range(ny):
            cols = [j for j in range(n) if C.sparsity().has_nz(k, j)]
            ph = [_sum(Pp[i][j] * C[k, j] for j in cols) for i in range(n)]
            r_k = r_var[k]
            if parts.theta_var > 0:  # and through the cable law (load cells)
                dcols = [j for j in range(5) if D.sparsity().has_nz(k, j)]
                r_k = r_k + parts.theta_var * _sum(D[k, j] ** 2 for j in dcols)
            s = _sum(C[k, j] * ph[j] for j in cols) + r_k
            innovation = y[k] - y_pred[k] - _sum(C[k, j] * dx[j] for j in cols)
            z2_k = innovation * innovation / s
            z2.append(z2_k)
            use = mask[k] * ca.if_else(z2_k <= gate2, 1.0, 0.0)
            gain = [use * ph[i] / s for i in range(n)]
            dx = [dx[i] + gain[i] * innovation for i in range(n)]
            for i in range(n):
                for j in range(i + 1):
                    Pp[i][j] = Pp[i][j] - gain[i] * ph[j]
                    Pp[j][i] = Pp[i][j]
        return ca.Function(
            "ekf_step",
            [xi, Pc, theta, dtheta, U, y, mask, gate2],
            [x_pred + ca.vertcat(*dx), ca.blockcat(Pp), ca.vertcat(*z2), F],
            ["xi", "Pc", "theta", "dtheta", "U", "y", "mask", "gate2"],
            ["xi_next", "Pc_next", "z2", "F"],
        )

    # ------------------------------------------------------------------ run
    def initial_sigma(self) -> np.ndarray:
        """The default initial standard deviations (n) of :meth:`reset` from a given
        state."""
        o, A = self.options, self.layout
        sigma = np.empty(self.nx)
        sigma[0:9] = np.r_[np.full(4, 1e-3), np.full(4, 1e-2), 1e3]
        sigma[A.d] = o.initial_sigma
        sigma[A.d_P] = 1e4 * o.initial_sigma
        # the IMU's rate bias: uniform in +-imu_rate_bias
        sigma[A.b] = max(self.sensors.imu_rate_bias / math.sqrt(3.0), 1e-4)
        # with the state measured kappa is held (a tiny variance, no random walk)
        sigma[A.kappa] = 1e-9 if o.measurement == "state" else o.stiffness_sigma
        if "o" in A:
            sigma[A.o] = o.offset_sigma
        return sigma

    def reset(self, x0=None, *, sigma=None, theta0=None) -> None:
        """Start afresh: from the state ``x0`` (9) with zero disturbances, bias and
        offsets and the initial covariance of :class:`~mpc.estimation.EKFOptions`
        (or ``sigma``, n standard deviations), the winches at ``theta0`` (5, rad;
        default: the first encoder reading), or, ``x0 = None``, from the first
        complete readings (module docstring)."""
        n = self.nx
        if sigma is None:
            sigma = self.initial_sigma()
        sigma = np.asarray(sigma, dtype=float).ravel()
        if sigma.shape != (n,) or not (np.all(np.isfinite(sigma)) and np.all(sigma > 0)):
            raise OptionError(f"sigma = {sigma.tolist()} must be {n} finite values > 0")
        self._sigma0 = sigma
        self._x0 = None if x0 is None else self.model.check_x(x0).copy()
        self._theta0 = None if theta0 is None else check_vector("theta0", theta0, 5)
        self.xi = np.zeros(n)
        if self._x0 is not None:
            self.xi[:9] = self._x0
        else:
            self.xi[:9] = np.r_[self.model.home, np.zeros(4), self.model.params.P_mean]
        self.cov = np.diag(sigma**2)
        self._slots: deque[_Slot] = deque()
        self._base: _Slot | None = None  # the posterior before the oldest slot
        self.initialized = False
        self._k_init = -1
        #: whether the last update held the estimate (its inputs were not finite)
        self.held = False
        self.update_times: list[float] = []
        self.nis: list[tuple[float, int]] = []
        ny = self.n_y
        self._k = -1
        self._ring = np.full((self._W, ny), np.nan)
        self._ring_sum = np.zeros(ny)
        self._ring_n = np.zeros(ny, dtype=int)
        self._ring_full = np.zeros(self._W, dtype=bool)
        self._flagged = False
        self._last_seen = np.full(ny, -np.inf)
        self._last_value = np.full(ny, np.nan)  # each channel's last reading
        self._run = np.zeros(ny, dtype=int)  # and how often in a row it was read
        self._faulty = np.zeros(ny, dtype=bool)
        self._latched = np.zeros(ny, dtype=bool)  # judged inconsistent: until cleared
        self._fault_why: dict[int, str] = {}
        self._t_start = math.nan
        self.gated = 0
        self.too_old = 0

    # the filter's step on given data, without changing the filter
    def filter_step(self, xi, cov, theta, dtheta, U: float, y, mask=None):
        """One step from the estimate ``xi`` (n) and covariance ``cov`` (n x n) over
        the winch ramp ``theta + dtheta t``, the voltage ``U`` and the readings
        ``y`` (n_y; NaN or ``mask`` 0: left out), with the gate.

        Returns
        -------
        (ndarray (n,), ndarray (n, n), ndarray (n_y,))
            The posterior, its covariance and the normalised innovations.
        """
        y = np.asarray(y, dtype=float)
        present = np.isfinite(y)
        m = present.astype(float) if mask is None else np.asarray(mask, dtype=float) * present
        xi_n, cov_n, z2, _ = self._step(
            np.asarray(xi, dtype=float), np.asarray(cov, dtype=float).ravel(order="F"),
            theta, dtheta, U, np.where(present, y, 0.0), m, self._gate2,
        )  # fmt: skip
        return xi_n, cov_n.reshape(self.nx, self.nx, order="F"), z2

    def update(self, theta, dtheta, U: float, measurement: Measurement) -> EstimatorReport:
        """One instant: the commanded winch ramp ``theta`` (rad), ``dtheta`` (rad/s)
        and voltage ``U`` (V) applied since the last update, then what the sensors
        delivered (``measurement``; the readings go to the instants they were
        taken at, module docstring).

        Returns
        -------
        EstimatorReport
            OPTIMAL; REJECTED when a reading is outside its sensor's range (left
            out), when the correction would put the estimate outside the model's
            valid range (the estimate is only predicted), while the filter waits
            for its first complete readings, or when an input is not finite (the
            estimate is held); FAULT when a channel is judged faulty (left out,
            named); DIVERGED when the prediction itself is not finite or outside
            that range (the last estimate is kept).
        """
        t0 = time.perf_counter()
        theta, dtheta, U = self._inputs(theta, dtheta, U)
        why = self._bad_inputs(theta, dtheta, U)
        self.held = bool(why)
        if why:  # no prediction without inputs
            return self._report(Status.REJECTED, t0, why + "; the estimate is held")
        enc, y = self.measurement_vector(measurement)
        refused, why = self._refused(y)
        if why:
            y = np.where(refused, np.nan, y)
        enc = np.where(np.abs(enc) <= 1e4, enc, np.nan)
        t = float(measurement.t)
        if math.isnan(self._t_start):
            self._t_start = t
        self._k += 1
        slot = _Slot(self._k, t, theta, dtheta, U, np.full(5, np.nan),
                     np.full(self.n_y, np.nan), np.zeros(self.n_y, dtype=bool))  # fmt: skip
        self._push(slot)
        first = self._place(measurement, enc, y)
        if not self.initialized:
            first = self._initialise()
            if first is None:
                self._provisional()
                return self._report(
                    Status.REJECTED, t0,
                    "initialising: waiting for the first IMU, support-length and pressure "
                    "readings", ready=False,
                )  # fmt: skip
        # readings taken before the filter started are not used (they started it)
        first = max(first, self._k_init + 1 - self._slots[0].k)
        failed = self._run_from(first)
        if failed:
            return self._report(Status.DIVERGED, t0, failed)
        newest = self._slots[-1]
        self.xi, self.cov, self._theta = newest.xi, newest.cov, newest.theta
        faults = self._monitor(t)
        used = int(np.isfinite(newest.y).sum())
        if faults:
            text = "; ".join(self._fault_why[k] for k in np.flatnonzero(self._faulty))
            names = tuple(self.channel_names[k] for k in np.flatnonzero(self._faulty))
            return self._report(Status.FAULT, t0, text, faults=names, used=used)
        if why:
            return self._report(Status.REJECTED, t0, why, used=used)
        if self._gated_range:
            return self._report(Status.REJECTED, t0, self._gated_range, used=used)
        return self._report(Status.OPTIMAL, t0, used=used)

    # ------------------------------------------------------------------ history
    def _push(self, slot: _Slot) -> None:
        """Append the newest instant; the oldest beyond the history becomes the base."""
        self._slots.append(slot)
        while len(self._slots) > self.history:
            old = self._slots.popleft()
            if old.xi is not None:
                self._base = old

    def _place(self, measurement: Measurement, enc, y) -> int:
        """Put the delivered readings into the slots they were taken at; the
        position of the oldest slot that changed."""
        slots, dt = self._slots, self.options.dt
        newest = len(slots) - 1
        s = slots[-1]
        taken = measurement.taken
        t = float(measurement.t)
        if self.options.measurement == "state" or taken is None or np.all(taken == t):
            s.y[:] = y  # everything taken now (the usual case of the ideal sensors)
            s.enc[:] = enc
            s.fresh[:] = np.isfinite(y)
            s.any_fresh = True
            return newest
        first = newest
        for g in range(5):
            if not math.isfinite(taken[g]):
                continue
            age = round((t - taken[g]) / dt)
            if age < 0 or age > newest:
                self.too_old += 1
                continue
            s = slots[newest - age]
            if g == 0:
                s.enc[:] = enc
            else:
                idx = self._group_idx[g]
                s.y[idx] = y[idx]
                s.fresh[idx] = np.isfinite(y[idx])
                s.any_fresh = True
            first = min(first, newest - age)
        return first

    def _initialise(self) -> int | None:
        """Start the estimate at the oldest slot with complete readings (or at the
        given state); the position to run the filter from, or None while waiting."""
        slots = self._slots
        if self._x0 is not None:  # from the given state, one step before the first slot
            s0 = slots[0]
            theta = s0.enc if np.all(np.isfinite(s0.enc)) else s0.theta_cmd
            if self._theta0 is not None:
                theta = self._theta0
            self._base = _Slot(
                k=s0.k - 1, t=s0.t - self.options.dt, theta_cmd=s0.theta_cmd,
                dtheta_cmd=s0.dtheta_cmd, U=s0.U, enc=theta.copy(),
                y=np.full(self.n_y, np.nan), fresh=np.zeros(self.n_y, dtype=bool),
                theta=theta.copy(), xi=self.xi.copy(), cov=self.cov.copy(),
            )  # fmt: skip
            self.initialized = True
            self._k_init = s0.k - 1
            return 0
        y, enc = self._newest_readings()
        need = slice(0, 9) if self.options.measurement == "state" else [5, 6, 7, 8, 9]
        if not np.all(np.isfinite(y[need])):
            return None
        s = slots[-1]  # at the newest instant, from the newest reading of each channel
        xi, sigma = self._from_readings(y, enc if np.all(np.isfinite(enc)) else s.theta_cmd)
        s.theta = s.enc.copy() if np.all(np.isfinite(s.enc)) else s.theta_cmd.copy()
        s.xi, s.cov = xi, np.diag(sigma**2)
        s.fresh[:] = False  # the readings that started the filter are not innovations
        s.any_fresh = False
        s.z2 = np.full(self.n_y, np.nan)
        self.initialized = True
        self._t_start = s.t
        self._k_init = s.k
        return len(slots)

    def _newest_readings(self) -> tuple[np.ndarray, np.ndarray]:
        """The newest reading of each channel in the history (NaN: none) and the
        newest encoder reading."""
        y, enc = np.full(self.n_y, np.nan), np.full(5, np.nan)
        for s in self._slots:
            y = np.where(np.isfinite(s.y), s.y, y)
            enc = np.where(np.isfinite(s.enc), s.enc, enc)
        return y, enc

    def _provisional(self) -> None:
        """While waiting: the newest readings there are (the model's home and mean
        pressure elsewhere) as the estimate."""
        y, _ = self._newest_readings()
        x = self.xi[:9]
        if self.options.measurement == "state":
            x[:] = np.where(np.isfinite(y[:9]), y[:9], x)
            return
        for src, dst in ((7, 0), (8, 1), (9, 2), (5, 3), (6, 8)):
            if math.isfinite(y[src]):
                x[dst] = y[src]

    def _from_readings(self, y, theta) -> tuple[np.ndarray, np.ndarray]:
        """An estimate and its standard deviations from readings ``y`` and the winch
        angles ``theta``: the
        pose that best explains the load cells (at rest, the encoders' angles), the
        support length and the IMU's orientation (a few Gauss-Newton steps of
        :attr:`pose_fit`), the rates from the IMU's body rates, the pressure read;
        where a reading is missing, the model's home and mean pressure with a wide
        standard deviation."""
        xi = np.zeros(self.nx)
        sigma = self.initial_sigma().copy()
        if self.options.measurement == "state":
            xi[:9] = y[:9]
            return xi, sigma
        sen = self.sensors
        q, q_sd = self._fit_pose(y, theta)
        dq = np.zeros(4)
        rate_sd = math.hypot(sen.imu_rate_sigma, sen.imu_rate_bias) + 1e-3
        if np.all(np.isfinite(y[10:13])):
            R = np.array(self.model.rotation(q).full())
            Jr = np.array(self.model.jacobian_r(q).full())
            dq[:3] = np.linalg.lstsq(R.T @ Jr[:, :3], y[10:13], rcond=None)[0]
        else:
            rate_sd = 0.5
        P, P_sd = (y[6], 2 * sen.pressure_sigma + 100.0) if math.isfinite(y[6]) else (
            self.model.params.P_mean, 5e4)  # fmt: skip
        xi[:9] = np.r_[q, dq, P]
        sigma[0:9] = np.r_[q_sd, np.full(3, 2 * rate_sd), 0.05, P_sd]
        return xi, sigma

    def _fit_pose(self, y, theta) -> tuple[np.ndarray, np.ndarray]:
        """The pose (4) that best explains the readings there are at rest, and its
        standard deviations (docstring of :meth:`_from_readings`)."""
        m, sen = self.model, self.sensors
        q = np.r_[m.home]
        sd = np.r_[np.full(3, 0.05), 0.02]  # no reading: the home pose, widely
        if np.all(np.isfinite(y[7:10])):
            q[:3], sd[:3] = y[7:10], 2 * sen.imu_angle_sigma + 1e-4
        if math.isfinite(y[5]):
            q[3], sd[3] = y[5], 2 * sen.length_sigma + 1e-5
        cells = np.isfinite(y[0:5])
        if not cells.any():
            return q, sd
        fit = self.pose_fit
        lc = max(sen.load_cell_sigma, 1e-3)
        if self.options.load_cell_offsets:  # the load cells' zeros are not known yet
            lc = math.hypot(lc, self.options.offset_sigma)
        w = np.r_[np.where(cells, 1.0 / lc, 0.0), 1.0 / sd]
        prior = q.copy()
        for _ in range(8):
            r, J = fit(q, theta, np.where(cells, y[0:5], 0.0), prior)
            r, J = r * w, J.reshape(9, 4, order="F") * w[:, None]
            step = np.linalg.lstsq(J, -r, rcond=None)[0]
            q = q + step
            if np.max(np.abs(step)) < 1e-10:
                break
        cov = np.linalg.inv(J.T @ J)
        return q, 2 * np.sqrt(np.diag(cov)) + np.r_[np.full(3, 1e-5), 1e-6]

    def _run_from(self, first: int) -> str:
        """Run the filter from the slot at ``first`` to the newest; '' or why it
        diverged (the slots then keep their last posteriors)."""
        slots, dt = self._slots, self.options.dt
        self._gated_range = ""
        prior = slots[first - 1] if first > 0 else self._base
        encoders = self.options.winch_input == "encoders"
        for pos in range(first, len(slots)):
            s = slots[pos]
            if encoders:
                th0 = prior.theta
                th1 = np.where(np.isfinite(s.enc), s.enc, th0 + dt * s.dtheta_cmd)
            else:
                th0 = s.theta_cmd
                th1 = th0 + dt * s.dtheta_cmd
            dth = (th1 - th0) / dt
            present = np.isfinite(s.y)
            mask = present & ~self._faulty
            y = np.where(present, s.y, 0.0)
            xi, cov, z2, F = self._step(
                prior.xi, prior.cov.ravel(order="F"), th0, dth, s.U, y,
                mask.astype(float), self._gate2,
            )  # fmt: skip
            outside = self._out_of_range(xi) if math.isfinite(xi.sum()) else "not finite"
            if outside and mask.any():  # gated: the correction would leave the model's range
                self._gated_range = (
                    f"readings not used: the correction would give {outside}; predicted only"
                )
                xi, cov, z2, F = self._step(
                    prior.xi, prior.cov.ravel(order="F"), th0, dth, s.U, y, self._zeros_y,
                    self._gate2,
                )  # fmt: skip
                outside = self._out_of_range(xi) if math.isfinite(xi.sum()) else "not finite"
            if outside or not math.isfinite(cov.sum()):
                what = outside or "a covariance that is not finite"
                return (
                    f"the EKF's prediction is {what}; the last estimate is kept (reset the filter)"
                )
            s.xi, s.cov, s.theta = xi, cov.reshape(self.nx, self.nx, order="F"), th1
            s.theta0, s.dtheta, s.F = th0, dth, F
            s.z2 = np.where(present, z2, np.nan)
            prior = s
        return ""

    # ------------------------------------------------------------------ monitor
    def _monitor(self, t: float) -> bool:
        """Count the readings processed for the first time into each channel's
        window (the last ``nis_window`` seconds of instants); flag or clear faults
        (every 5 ms). True when a channel is faulty."""
        W = self._W
        ring, total, count = self._ring, self._ring_sum, self._ring_n
        kn = self._slots[-1].k
        row = ring[kn % W]  # the instant that leaves the window
        if self._ring_full[kn % W]:
            old = np.isfinite(row)
            total[old] -= row[old]
            count[old] -= 1
            row.fill(np.nan)
            self._ring_full[kn % W] = False
        nis, dof = 0.0, 0
        for s in self._slots:
            if not s.any_fresh or s.xi is None:
                continue
            fresh = s.fresh & np.isfinite(s.z2)
            z2 = s.z2[fresh]
            healthy = z2[~self._faulty[fresh]]
            nis += float(healthy.sum())
            dof += healthy.size
            self.gated += int(np.count_nonzero(z2 > self._gate2))
            if s.k > kn - W:
                j = s.k % W
                r = ring[j]
                seen = fresh & np.isfinite(r)  # a reading counted again: replace it
                if seen.any():
                    total[seen] -= r[seen]
                    count[seen] -= 1
                r[fresh] = z2
                total[fresh] += z2
                count[fresh] += 1
                self._ring_full[j] = True
            self._last_seen[fresh] = s.t
            same = s.y[fresh] == self._last_value[fresh]
            self._run[fresh] = np.where(same, self._run[fresh] + 1, 1)
            self._last_value[fresh] = s.y[fresh]
            s.fresh.fill(False)
            s.any_fresh = False
        self.nis.append((nis, dof))
        if not self._watch:
            return False
        if kn % self._check_every:
            return self._flagged
        o = self.options
        if t - self._t_start < o.fault_warmup - 1e-9:  # the start's transient
            return False
        silent = t - np.maximum(self._last_seen, self._t_start)
        stale = silent > o.stale + 1e-9
        # a noisy channel that reads the same value again and again is stuck
        stuck = (self._run >= max(o.stuck_samples, 1)) & self._noisy & (o.stuck_samples > 0)
        bound = self._bound[count]
        over = (count >= 5) & (total > bound)
        # a gross failure stays out until clear_faults; a marginal one is judged
        # again at every check (left out while it fails)
        self._latched |= over & (total > o.latch_ratio * bound)
        faulty = stale | stuck | over | self._latched
        if faulty.any():
            for k in np.flatnonzero(faulty):
                name = self.channel_names[k]
                if stale[k]:
                    self._fault_why[k] = (
                        f"{name}: no reading for {silent[k]:.3g} s (> stale {o.stale:g} s)"
                    )
                elif stuck[k]:
                    self._fault_why[k] = (
                        f"{name}: the same reading {self._last_value[k]:.6g} {self._run[k]} times "
                        f"in a row (stuck; its noise is {self._sigma_y[k]:.3g})"
                    )
                elif over[k] or k not in self._fault_why:
                    self._fault_why[k] = (
                        f"{name}: normalised innovations {total[k]:.4g} over the last "
                        f"{count[k]} readings > {bound[k]:.4g} (chi-square, false "
                        f"alarm {o.false_alarm:g}); left out"
                    )
        self._faulty = faulty
        self._flagged = bool(faulty.any())
        return self._flagged

    def clear_faults(self) -> None:
        """Take every channel back (after the sensor was seen to): a channel whose
        innovations failed the monitor stays left out until then (or :meth:`reset`);
        one judged stale returns by itself with its readings."""
        self._latched[:] = False
        self._faulty[:] = False
        self._flagged = False
        self._ring[:] = np.nan
        self._ring_sum[:] = 0.0
        self._ring_n[:] = 0
        self._ring_full[:] = False

    def _state_covariance(self) -> np.ndarray:
        return self.cov[:9, :9].copy()

    @property
    def faults(self) -> tuple[str, ...]:
        """The channels judged faulty now, by name."""
        return tuple(self.channel_names[k] for k in np.flatnonzero(self._faulty))


_BOUNDS: dict[tuple[int, float], float] = {}


def _chi2_bound(n: int, alarm: float) -> float:
    """The chi-square bound of ``n`` samples with false-alarm probability ``alarm``."""
    key = (n, alarm)
    if key not in _BOUNDS:
        _BOUNDS[key] = float(chi2.ppf(1.0 - alarm, n))
    return _BOUNDS[key]
