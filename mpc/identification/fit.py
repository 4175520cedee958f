"""Parameter identification from an experiment record (docs/identification.md).

A weighted least-squares fit of the model to a record by multiple shooting: the
record is cut into segments of ``segment`` seconds, each with its own initial state
(9); within a segment the plant is integrated row by row with the simulator's own
RK4 (``substeps`` per row, the winch command applied as the simulator applies it:
``theta_k + dtheta_k (t - t_k)`` over row k) and every sensor sample taken there
is compared with the model's reading, weighted by the sensor's noise
(``1 / sigma``). Continuity of the segments is a constraint. The unknowns are the
segments' initial states and the parameters (:mod:`.parameters`). With the
``hysteresis`` parameter the muscle's Bouc-Wen loop is modelled as the plant models
it (:mod:`mpc.plant`): its state ``z`` is a tenth state of the fit.

Gauss-Newton, exactly: a CasADi Function evaluates one row (the RK4 steps with
their sensitivities, from the exact Jacobian of the ODE, and the row's residuals
with their Jacobian) and accumulates the row's Gauss-Newton Hessian and gradient;
``mapaccum`` runs it over a segment and ``map`` over the segments (in threads),
compiled to C once. Each iteration solves the equality-constrained Gauss-Newton
QP with a sparse KKT factorisation (Levenberg-Marquardt damping, projected on the
bounds). A robust loss (``loss="huber"``) reweights residuals beyond ``huber``
standard deviations (for unmodelled effects such as the muscle's hysteresis).

The covariance of the estimates is the inverse of the Fisher information (the
Gauss-Newton Hessian, the segments' states eliminated along the continuity
constraints) times the residual scale; its eigenvalues give the identifiability
report. The encoders are not fitted: the model's winch angles are the commands.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import stats

from cpppms_ocp import Params
from cpppms_ocp.errors import ModelInputError, OptionError
from cpppms_ocp.io import atomic_write_json, atomic_write_text
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.parametric import SYMBOLIC_FIELDS, ParametricModel
from cpppms_ocp.results import Result, Status

from ..estimation.sensors import CHANNELS, RigSensorOptions
from .parameters import GROUPS, IdentParameter, parameter_set
from .record import ExperimentRecord

__all__ = ["FIT_CHANNELS", "LOSSES", "IdentificationResult", "identify"]

Loss = Literal["least_squares", "huber"]
LOSSES = get_args(Loss)
#: the channels the fit compares (the encoders read the commands: not fitted)
FIT_CHANNELS: tuple[str, ...] = CHANNELS[5:]
_NY = len(FIT_CHANNELS)
#: the default noise of each channel when a record's metadata has none (the rig's)
_DEFAULT_SIGMAS = dict(zip(CHANNELS, RigSensorOptions().sigmas().tolist()))
#: state scales (rad, m, rad/s, m/s, Pa; the hysteresis state, -) of the fit's variables
_X_SCALE = np.array([0.1, 0.1, 0.1, 0.01, 1.0, 1.0, 1.0, 0.1, 1e5, 1.0])


def state_size(pars: list[IdentParameter]) -> int:
    """The fit's states: the model's 9, and the hysteresis state ``z`` when
    ``hysteresis`` is among ``pars``."""
    return 10 if any(p.group == "hysteresis" for p in pars) else 9


def model_functions(params: Params, pars: list[IdentParameter]) -> dict[str, ca.Function]:
    """The model of a fit, with its parameters ``pars`` as one symbol ``p``.

    Parameters
    ----------
    params : Params
        The other values.
    pars : list of IdentParameter
        The parameters (:func:`~mpc.identification.parameters.parameter_set`).

    Returns
    -------
    dict
        ``f``: ``(x (9, or 10 with the hysteresis state), theta (5), U, p) -> (dx/dt,
        d/dx, d/dp)``, the ODE with the winch offsets and the valve's dead zone applied
        to the commands (and the muscle's Bouc-Wen loop, :data:`mpc.plant.HYSTERESIS_SIGMA`,
        with ``hysteresis``); ``h``:
        ``(x, theta, p) -> (y, dy/dx, dy/dp)``, the fitted channels
        (:data:`FIT_CHANNELS`) with the load cells' gains and offsets and the IMU's
        rate bias; ``rates_matrix``: ``q -> d omega_b / d dq`` (3 x 4).
    """
    model_names = [p.name for p in pars if p.group in SYMBOLIC_FIELDS]
    pm = ParametricModel(params, model_names)
    n_p = len(pars)
    P = ca.SX.sym("p", n_p)

    def member(group, size):
        v = [ca.SX(0.0)] * size
        for i, p in enumerate(pars):
            if p.group == group:
                v[p.index] = P[i]
        return ca.vertcat(*v)

    p_model = ca.vertcat(*[P[i] for i, p in enumerate(pars) if p.group in SYMBOLIC_FIELDS])
    kappa = member("stiffness", 5)
    offset = member("winch_offset", 5)
    lc_off, lc_gain = member("load_cell_offset", 5), member("load_cell_gain", 5)
    bias = member("imu_rate_bias", 3)
    dz = member("dead_zone", 1)
    nx = state_size(pars)
    x = ca.SX.sym("x", nx)
    th, U = ca.SX.sym("theta", 5), ca.SX.sym("U")
    u_eff = ca.vertcat(th + offset, U - ca.fmin(ca.fmax(U, -dz), dz))
    if nx == 9:
        f = pm.ode(x, u_eff, p_model, kappa)
    else:  # the plant's Bouc-Wen loop (mpc.plant): f_p - eta F_m z, z driven by dh1
        from mpc.plant import HYSTERESIS_SIGMA as sigma

        eta = member("hysteresis", 1)
        widths = [P[i] for i, p in enumerate(pars) if p.group == "hysteresis_width"]
        width = widths[0] if widths else GROUPS["hysteresis_width"][2]
        z, dh1 = x[9], x[7]
        F_m = pm.muscle_force(x[:4], x[8], p_model)
        f = ca.vertcat(
            pm.ode_forced(x[:9], u_eff, p_model, kappa, -eta * F_m * z),
            (dh1 - sigma * ca.fabs(dh1) * z - (1 - sigma) * dh1 * ca.fabs(z)) / width,
        )
    fj = ca.Function("ident_f", [x, th, U, P], [f, ca.jacobian(f, x), ca.jacobian(f, P)],
                     ["x", "theta", "U", "p"], ["f", "f_x", "f_p"])  # fmt: skip
    T = pm.tensions(x[:4], x[4:8], th + offset, p_model, kappa)
    y = ca.vertcat((1 + lc_gain) * T + lc_off, x[3], x[8], x[:3],
                   pm.body_rates(x[:4], x[4:8]) + bias)  # fmt: skip
    hj = ca.Function("ident_h", [x, th, P], [y, ca.jacobian(y, x), ca.jacobian(y, P)],
                     ["x", "theta", "p"], ["y", "y_x", "y_p"])  # fmt: skip
    rates = ca.Function(
        "rates_matrix", [x[:4]], [ca.jacobian(pm.body_rates(x[:4], x[4:8]), x[4:8])]
    )
    return {"f": fj, "h": hj, "rates_matrix": rates}


class _Functions:
    """The compiled row, segment and map Functions of one problem's sizes."""

    def __init__(self, params: Params, pars: list[IdentParameter], dt: float, n_sub: int,
                 rows: int, compile_c: bool):  # fmt: skip
        fns = model_functions(params, pars)
        fj, hj = fns["f"], fns["h"]
        n_p = len(pars)
        self.nx = nx = state_size(pars)
        nz = nx + n_p
        #: ``q -> d omega_b / d dq`` (3 x 4): the IMU's rates in dq (initial states)
        self.rates_matrix = fns["rates_matrix"]
        if compile_c:
            from cpppms_ocp.compiled import compile_function

            fj, hj = compile_function(fj), compile_function(hj)
        h = dt / n_sub
        # one row: RK4 substeps with sensitivities S = dx/d[x0, p] (nx x nz)
        X, S = ca.MX.sym("x", nx), ca.MX.sym("S", nx, nz)
        TH, DTH, UU = ca.MX.sym("theta", 5), ca.MX.sym("dtheta", 5), ca.MX.sym("U")
        THM, Y, W = ca.MX.sym("theta_m", 5), ca.MX.sym("y", _NY), ca.MX.sym("w", _NY)
        PP, DELTA = ca.MX.sym("p", n_p), ca.MX.sym("delta")
        Hacc, gacc, cacc = ca.MX.sym("H", nz, nz), ca.MX.sym("g", nz), ca.MX.sym("c")
        Ep = ca.horzcat(ca.MX.zeros(n_p, nx), ca.MX.eye(n_p))
        # the row's residuals at its start x_k, read with the angles then in force
        yk, Hx, Hp = hj(X, THM, PP)
        r = W * (Y - yk)
        J = -W * (ca.mtimes(Hx, S) + ca.mtimes(Hp, Ep))  # rows scaled by w
        a = ca.fabs(r)
        omega = ca.fmin(1.0, DELTA / a)
        rho = ca.if_else(a <= DELTA, 0.5 * r * r, DELTA * a - 0.5 * DELTA * DELTA)
        Jw = J * ca.sqrt(omega)
        H_next = Hacc + ca.mtimes(Jw.T, Jw)
        g_next = gacc + ca.mtimes(J.T, omega * r)
        c_next = cacc + ca.sum1(rho)
        xs, Ss = X, S
        for i in range(n_sub):
            tau = i * h
            ks, kS = [], []
            for c, hc in ((0.0, 0.0), (0.5, 0.5 * h), (0.5, 0.5 * h), (1.0, h)):
                xi, Si = (xs + hc * ks[-1], Ss + hc * kS[-1]) if ks else (xs, Ss)
                fi, Fx, Fp = fj(xi, TH + DTH * (tau + c * h), UU, PP)
                ks.append(fi)
                kS.append(ca.mtimes(Fx, Si) + ca.mtimes(Fp, Ep))
            xs = xs + h / 6 * (ks[0] + 2 * ks[1] + 2 * ks[2] + ks[3])
            Ss = Ss + h / 6 * (kS[0] + 2 * kS[1] + 2 * kS[2] + kS[3])
        row = ca.Function(
            "ident_row", [X, S, Hacc, gacc, cacc, TH, DTH, UU, THM, Y, W, PP, DELTA],
            [xs, Ss, H_next, g_next, c_next, r],
        )  # fmt: skip
        # the cheap row for trial points: the state and the cost only
        Xe, ce = ca.MX.sym("x", nx), ca.MX.sym("c")
        ye = hj(Xe, THM, PP)[0]
        re = W * (Y - ye)
        ae = ca.fabs(re)
        rhoe = ca.if_else(ae <= DELTA, 0.5 * re * re, DELTA * ae - 0.5 * DELTA * DELTA)
        xe = Xe
        for i in range(n_sub):
            tau = i * h
            k1 = fj(xe, TH + DTH * tau, UU, PP)[0]
            k2 = fj(xe + 0.5 * h * k1, TH + DTH * (tau + 0.5 * h), UU, PP)[0]
            k3 = fj(xe + 0.5 * h * k2, TH + DTH * (tau + 0.5 * h), UU, PP)[0]
            k4 = fj(xe + h * k3, TH + DTH * (tau + h), UU, PP)[0]
            xe = xe + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        row_eval = ca.Function(
            "ident_row_eval", [Xe, ce, TH, DTH, UU, THM, Y, W, PP, DELTA],
            [xe, ce + ca.sum1(rhoe), re],
        )  # fmt: skip
        acc = row.mapaccum("ident_rows", rows, [0, 1, 2, 3, 4], [0, 1, 2, 3, 4])
        acc_eval = row_eval.mapaccum("ident_rows_eval", rows, [0, 1], [0, 1])
        seg = _last(acc, "ident_segment", [1, nz, nz, 1, 1], rows)
        seg_eval = _last(acc_eval, "ident_segment_eval", [1, 1], rows)
        self.seg, self.seg_eval = seg, seg_eval
        self.nz, self.n_p, self.rows = nz, n_p, rows
        self._maps: dict[tuple[int, bool], ca.Function] = {}

    def mapped(self, n_seg: int, sens: bool) -> ca.Function:
        key = (n_seg, sens)
        if key not in self._maps:
            fn = self.seg if sens else self.seg_eval
            self._maps[key] = fn.map(n_seg, "thread", 2)
        return self._maps[key]


def _last(acc: ca.Function, name: str, widths: list[int], rows: int) -> ca.Function:
    """``acc`` (a mapaccum over ``rows``) returning only the last value of each
    accumulated output (of ``widths`` columns each) and the mapped ones whole."""
    ins = [ca.MX.sym(acc.name_in(i), acc.sparsity_in(i)) for i in range(acc.n_in())]
    outs = acc(*ins)
    last = [o[:, (rows - 1) * w :] for o, w in zip(outs[: len(widths)], widths)]
    return ca.Function(name, ins, [*last, *outs[len(widths) :]])


_CACHE: dict[tuple, _Functions] = {}
#: (iteration, cost, merit, damping, step, penalty) of the accepted steps (diagnostics)
_TRACE: list = []


def _functions(params, pars, dt, n_sub, rows, compile_c) -> _Functions:
    key = (params, tuple(pars), dt, n_sub, rows, compile_c)
    if key not in _CACHE:
        _CACHE.clear()
        _CACHE[key] = _Functions(params, pars, dt, n_sub, rows, compile_c)
    return _CACHE[key]


@dataclass(kw_only=True)
class IdentificationResult(Result):
    """What an identification found.

    Attributes
    ----------
    status : Status
        OPTIMAL (converged, the estimates finite and within their bounds),
        ITERATION_LIMIT, SOLVER_FAILED, or UNIDENTIFIABLE (the data cannot separate
        the parameters: no fit is reported, see ``identifiability``).
    message : str
        The outcome in words.
    parameters : list of IdentParameter
        The parameters, in order.
    estimates, std : ndarray (n,)
        Estimates and standard errors (their units).
    intervals : ndarray (n, 2)
        95 % confidence intervals (Student t at the residual degrees of freedom).
    covariance, correlation : ndarray (n, n)
        Of the estimates.
    identifiability : dict
        ``rank`` and ``size`` of the Fisher information of the parameters (the
        states eliminated; numerical rank at 1e-10 of its largest eigenvalue), its
        ``condition`` number (the parameters scaled by their typical size),
        ``eigenvalues``, ``combinations``: the parameter combinations, named, whose
        standard deviation (at the sensors' stated noise) exceeds 0.1 of their
        typical size (poorly determined), and ``undetermined``: how many of them
        are singular or exceed 1 (the data cannot fix them: the set is
        unidentifiable, checked at the starting point before any fit).
    whiteness : dict
        Per fitted channel: samples, the Ljung-Box statistic over 10 lags and its
        p-value (a small p-value: correlated residuals, an unmodelled effect).
    cost : float
        Final cost ``sum rho(r)`` (0.5 r^2 for least squares) of the weighted
        residuals.
    residual_scale : float
        ``sqrt(2 cost / (m - n_free))``: 1 when the sensors' noise is as stated.
    samples : int
        Residuals fitted (sensor samples and priors).
    iterations : int
        Gauss-Newton iterations.
    solve_time : float
        Wall time (s), building the Functions included.
    active_bounds : list of str
        Parameters at a bound.
    t : ndarray (n_rows,)
        The record's time (s).
    measured, simulated : ndarray (n_rows, 13)
        The fitted channels (:data:`FIT_CHANNELS`) as measured and as the fitted
        model reads them (NaN where no sample was taken).
    base_params : Params
        The model's values the fit started from (the fields not identified).
    """

    status: Status
    message: str
    parameters: list
    estimates: np.ndarray
    std: np.ndarray
    intervals: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    identifiability: dict
    whiteness: dict
    cost: float
    residual_scale: float
    samples: int
    iterations: int
    solve_time: float
    active_bounds: list = field(default_factory=list)
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    measured: np.ndarray = field(default_factory=lambda: np.zeros((0, _NY)))
    simulated: np.ndarray = field(default_factory=lambda: np.zeros((0, _NY)))
    base_params: Params = field(default_factory=Params)

    @property
    def names(self) -> list[str]:
        """The parameters' names."""
        return [p.name for p in self.parameters]

    def estimate(self, name: str) -> float:
        """The estimate of parameter ``name``."""
        if name not in self.names:
            raise OptionError(f"no parameter {name!r}; the fit's: {', '.join(self.names)}")
        return float(self.estimates[self.names.index(name)])

    @property
    def params(self) -> Params:
        """The model's parameters with the identified fields replaced (the rig's
        own parameters, such as load-cell offsets, are not model fields)."""
        if self.status is Status.UNIDENTIFIABLE:
            raise OptionError(f"no identified parameters: {self.message}")
        changes: dict[str, Any] = {}
        for p, v in zip(self.parameters, self.estimates):
            if p.group in SYMBOLIC_FIELDS:
                changes[p.name] = float(v)
        if "m_u" in changes:  # the inertia scales with the mass (ParametricModel)
            f = changes["m_u"] / self.base_params.m_u
            changes["inertia"] = tuple(f * i for i in self.base_params.inertia)
        return self.base_params.replace(**changes)

    def write_params(self, path) -> str:
        """Write :attr:`params` as a ``[params]`` TOML table (atomically), for
        ``--config`` of the other commands."""
        text = self.params.to_toml()
        lines = ["[params]", *(ln for ln in text.splitlines() if not ln.startswith("#"))]
        head = f"# identified: {', '.join(self.names)} ({self.status.value})"
        atomic_write_text(path, "\n".join([head, *lines]) + "\n")
        return str(path)

    def table(self) -> str:
        """The estimates with their standard errors and 95 % intervals (markdown)."""
        rows = ["| parameter | unit | nominal | estimate | std | 95 % interval |",
                "|---|---|---|---|---|---|"]  # fmt: skip
        for p, v, s, (lo, hi) in zip(self.parameters, self.estimates, self.std, self.intervals):
            rows.append(f"| {p.name} | {p.unit} | {p.nominal:.6g} | {v:.6g} | {s:.3g} | "
                        f"[{lo:.6g}, {hi:.6g}] |")  # fmt: skip
        return "\n".join(rows)

    def summary(self) -> str:
        ident = self.identifiability
        lines = [
            f"identification: {self.status.value}: {self.message}",
            f"  {len(self.parameters)} parameters from {self.samples} samples, "
            f"{self.iterations} iterations, {self.solve_time:.1f} s; residual scale "
            f"{self.residual_scale:.3f}",
            f"  Fisher information rank {ident.get('rank')}/{ident.get('size')}, condition "
            f"{ident.get('condition', math.nan):.3g}",
        ]
        for c in ident.get("combinations", []):
            lines.append(f"  poorly determined: {c}")
        if self.status is not Status.UNIDENTIFIABLE:
            for p, v, s in zip(self.parameters, self.estimates, self.std):
                lines.append(f"  {p.name} = {v:.6g} +- {1.96 * s:.3g} {p.unit}")
        if self.active_bounds:
            lines.append(f"  at a bound: {', '.join(self.active_bounds)}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """The result as JSON-ready data."""
        return {
            "status": self.status.value, "message": self.message,
            "parameters": [
                {"name": p.name, "unit": p.unit, "nominal": p.nominal, "estimate": float(v),
                 "std": float(s), "interval_95": [float(lo), float(hi)],
                 "bounds": [p.lower, p.upper]}
                for p, v, s, (lo, hi) in zip(self.parameters, self.estimates, self.std,
                                             self.intervals)
            ],
            "correlation": self.correlation.tolist(),
            "identifiability": self.identifiability, "whiteness": self.whiteness,
            "cost": self.cost, "residual_scale": self.residual_scale,
            "samples": self.samples, "iterations": self.iterations,
            "solve_time": self.solve_time, "active_bounds": self.active_bounds,
        }  # fmt: skip

    def save(self, folder) -> list[str]:
        from cpppms_ocp.results import save_folder

        out = save_folder(folder)
        files = []
        atomic_write_json(out / "identification.json", _jsonable(self.to_dict()))
        files.append(str(out / "identification.json"))
        atomic_write_text(out / "estimates.md", self.table() + "\n")
        files.append(str(out / "estimates.md"))
        if self.status is not Status.UNIDENTIFIABLE and self.t.size:
            from .plots import plot_fit, plot_intervals

            files += [plot_fit(self, out / "fit_channels.png"),
                      plot_intervals(self, out / "intervals.png")]  # fmt: skip
        return files


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    return obj


def _sigmas(record: ExperimentRecord, sigmas: dict | None) -> np.ndarray:
    """Each fitted channel's noise (its unit): ``sigmas``, else the record's
    metadata, else the rig's defaults; an exact channel (0) is floored at 1e-3 of
    the rig's default (the weights stay finite)."""
    meta = record.metadata.get("sigmas") or {}
    given = dict(sigmas or {})
    unknown = sorted(set(given) - set(CHANNELS))
    if unknown:
        raise OptionError(f"sigmas for unknown channels {unknown}; channels: {', '.join(CHANNELS)}")
    out = []
    for name in FIT_CHANNELS:
        s = given.get(name, meta.get(name, _DEFAULT_SIGMAS[name]))
        s = float(s)
        if not (math.isfinite(s) and s >= 0):
            raise OptionError(f"sigma of {name!r} = {s} must be a number >= 0")
        out.append(max(s, 1e-3 * _DEFAULT_SIGMAS[name]))
    return np.array(out)


def _initial_states(fn_rates, t, Y, rows, params: Params) -> np.ndarray:
    """Segment initial states from the measurements: the IMU's angles and the
    support length (interpolated), the angle rates from the IMU's body rates, the
    support's rate from a local line through the length samples, the pressure."""
    n = t.size

    def interp(col, default):
        ok = np.isfinite(Y[:, col])
        if ok.sum() < 2:
            return np.full(n, default)
        return np.interp(t, t[ok], Y[ok, col])

    q = np.column_stack([interp(7, 0.0), interp(8, 0.0), interp(9, 0.0),
                         interp(5, params.h1_nominal)])  # fmt: skip
    P = interp(6, params.P_mean)
    w = np.column_stack([interp(10 + i, 0.0) for i in range(3)])
    starts = np.arange(0, n, rows)
    X = np.zeros((starts.size, 9))
    ok_h = np.isfinite(Y[:, 5])
    for s, k in enumerate(starts):
        B = np.array(fn_rates(q[k]).full())[:, :3]
        dq3 = np.linalg.lstsq(B, w[k], rcond=None)[0]
        win = ok_h & (np.abs(t - t[k]) <= 0.01)
        dh = np.polyfit(t[win] - t[k], Y[win, 5], 1)[0] if win.sum() >= 3 else 0.0
        X[s] = np.r_[q[k], dq3, dh, P[k]]
    return X


def _ljung_box(r: np.ndarray, lags: int = 10) -> tuple[int, float, float]:
    n = r.size
    if n <= lags + 1:
        return n, math.nan, math.nan
    r = r - r.mean()
    den = float(r @ r)
    if den == 0:
        return n, 0.0, 1.0
    rho = np.array([float(r[k:] @ r[:-k]) / den for k in range(1, lags + 1)])
    Q = n * (n + 2) * float(np.sum(rho**2 / (n - np.arange(1, lags + 1))))
    return n, Q, float(stats.chi2.sf(Q, lags))


@checked_keywords
def identify(
    record: ExperimentRecord,
    params,
    *,
    model_params: Params | None = None,
    bounds: dict | None = None,
    priors: dict | None = None,
    segment: float = 0.05,
    substeps: int | None = None,
    loss: Loss = "least_squares",
    huber: float = 3.0,
    sigmas: dict | None = None,
    max_iter: int = 60,
    tol: float = 1e-6,
    compile: bool | None = None,
    strict: bool = False,
) -> IdentificationResult:
    """Identify ``params`` from ``record`` (module docstring).

    Parameters
    ----------
    record : ExperimentRecord
        The experiment (:func:`~mpc.identification.load_record`), rows on a uniform
        grid.
    params : sequence of str or str
        The parameters (:func:`~mpc.identification.parameters.parameter_set`), e.g.
        ``"E,k_s,a,b,A_e,load_cell_offset"``.
    model_params : Params, optional
        The model's other values and the fit's starting point (default the
        paper's).
    bounds : dict, optional
        Name to ``(lower, upper)`` (their units).
    priors : dict, optional
        Name to ``(mean, std)``: a Gaussian prior, one more residual.
    segment : float
        Multiple-shooting segment length (s), >= one row.
    substeps : int, optional
        RK4 steps per row (default: the simulator's substep, 0.25 ms).
    loss : {"least_squares", "huber"}
        ``huber``: residuals beyond ``huber`` standard deviations count linearly.
    huber : float
        The Huber threshold (standard deviations), > 0.
    sigmas : dict, optional
        Channel name to noise standard deviation (its unit), over the record's
        metadata ``sigmas``.
    max_iter : int
        Gauss-Newton iterations at most on the whole record (10 on each shorter
        horizon before it).
    tol : float
        Converged when the step in every scaled unknown and every scaled
        continuity gap is below ``tol``.
    compile : bool, optional
        Compile the model's Functions to C (default: when a compiler is there).
    strict : bool
        Raise :class:`~cpppms_ocp.errors.SolverError` unless the status is OPTIMAL.

    Returns
    -------
    IdentificationResult
    """
    from cpppms_ocp.compiled import have_compiler
    from mpc.plant import DEFAULT_SUBSTEP

    t_start = time.perf_counter()
    if not isinstance(record, ExperimentRecord):
        raise OptionError(f"record must be an ExperimentRecord, got {type(record).__name__}")
    if loss not in LOSSES:
        raise OptionError(f"loss = {loss!r} is not valid; valid: {', '.join(LOSSES)}")
    for name, value, lo in (("huber", huber, 0.0), ("segment", segment, 0.0), ("tol", tol, 0.0)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > lo):
            raise OptionError(f"{name} = {value!r} must be a number > {lo:g}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise OptionError(f"max_iter = {max_iter!r} must be an int >= 1")
    base = model_params if model_params is not None else Params()
    pars = parameter_set(params, base, bounds)
    names = [p.name for p in pars]
    prior_list = []
    for name, spec in (priors or {}).items():
        if name not in names:
            raise OptionError(f"prior for {name!r}, not a parameter of the fit: {', '.join(names)}")
        mean, std = (float(v) for v in spec)
        if not (math.isfinite(mean) and std > 0):
            raise OptionError(f"prior of {name} = ({mean}, {std}): the std must be > 0")
        prior_list.append((names.index(name), mean, std))
    t = record.t
    n = t.size
    steps = np.diff(t)
    dt = float(np.median(steps))
    if np.max(np.abs(steps - dt)) > 1e-6 * dt:
        k = int(np.argmax(np.abs(steps - dt))) + 1
        raise ModelInputError(
            f"row {k + 1}: the fit needs rows on a uniform grid (dt = {dt:g} s), got a step "
            f"of {steps[k - 1]:g} s"
        )
    if substeps is None:
        substeps = max(1, round(dt / DEFAULT_SUBSTEP))
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise OptionError(f"substeps = {substeps!r} must be an int >= 1")
    rows = max(1, round(segment / dt))
    n_seg = -(-n // rows)
    sig = _sigmas(record, sigmas)
    Y = record.channels[:, 5:]
    W = np.where(np.isfinite(Y), 1.0 / sig, 0.0)
    m = int(np.count_nonzero(W)) + len(prior_list)
    if m <= state_size(pars) + len(pars):
        raise ModelInputError(
            f"the record has {m} samples to fit for {state_size(pars) + len(pars)} unknowns: "
            "too few"
        )
    cmd = record.commands
    theta, dtheta, U = cmd[:, :5], cmd[:, 5:10], cmd[:, 10]
    theta_m = np.vstack([theta[:1], theta[:-1] + dtheta[:-1] * dt])
    pad = n_seg * rows - n

    def padded(a, fill=None):
        a = np.asarray(a, dtype=float).reshape(n, -1)
        tail = np.repeat(a[-1:], pad, axis=0) if fill is None else np.full((pad, a.shape[1]), fill)
        return np.vstack([a, tail]).T

    data = {
        "TH": padded(theta), "DTH": padded(dtheta), "U": padded(U), "THM": padded(theta_m),
        "Y": padded(np.nan_to_num(Y), 0.0), "W": padded(W, 0.0),
    }  # fmt: skip
    compile_c = have_compiler() if compile is None else bool(compile)
    fns = _functions(base, pars, dt, substeps, rows, compile_c)
    nz, n_p, nx = fns.nz, fns.n_p, fns.nx
    XS = _X_SCALE[:nx]
    delta = huber if loss == "huber" else math.inf
    DELTA = np.full((1, n_seg * rows), delta)
    p_scale = np.array([p.scale for p in pars])
    lower, upper = np.array([p.lower for p in pars]), np.array([p.upper for p in pars])
    D = np.r_[XS, p_scale]
    S0 = np.tile(np.hstack([np.eye(nx), np.zeros((nx, n_p))]), (1, n_seg))

    #: the early horizons' anchor: a prior of one scale per parameter at the start
    anchor: list = [None]

    def prior_terms(p):
        c, g, H = 0.0, np.zeros(n_p), np.zeros(n_p)
        terms = list(prior_list)
        if anchor[0] is not None:
            terms += [(j, anchor[0][j], p_scale[j]) for j in range(n_p)]
        for j, mean, std in terms:
            r = (p[j] - mean) / std
            c += 0.5 * r * r
            g[j] += r / std
            H[j] += 1.0 / std**2
        return c, g, H

    def inputs(ns, p):
        cols = slice(0, ns * rows)
        PP = np.tile(p[:, None], (1, ns * rows))
        return [data[k][:, cols] for k in ("TH", "DTH", "U", "THM", "Y", "W")] + [
            PP,
            DELTA[:, cols],
        ]

    def evaluate(X, p):
        ns = X.shape[0]
        out = fns.mapped(ns, False)(X.T, np.zeros((1, ns)), *inputs(ns, p))
        x_end, cost = np.array(out[0]), float(np.sum(np.array(out[1])))
        return x_end, cost + prior_terms(p)[0]

    def linearise(X, p):
        ns = X.shape[0]
        zeros = (np.zeros((nz, nz * ns)), np.zeros((nz, ns)), np.zeros((1, ns)))
        out = fns.mapped(ns, True)(X.T, S0[:, : ns * nz], *zeros, *inputs(ns, p))
        x_end = np.array(out[0])
        S_end = np.array(out[1]).T.reshape(ns, nz, nx).transpose(0, 2, 1)
        H = np.array(out[2]).T.reshape(ns, nz, nz).transpose(0, 2, 1)
        g = np.array(out[3]).T
        cost = float(np.sum(np.array(out[4])))
        r = np.array(out[5]).T[: min(n, ns * rows)]
        return x_end, S_end, H, g, cost, r

    def gaps(X, x_end):
        return (x_end[:, :-1].T - X[1:]) / XS  # scaled, (n_seg - 1, nx)

    def kkt_step(X, p, lin, lam, fixed):
        """The Gauss-Newton step (dX, dp, multipliers), the parameters ``fixed``
        (a mask) held where they are."""
        x_end, S_end, H, g, cost, _ = lin
        ns = X.shape[0]
        N = nx * ns + n_p
        Hs = H * D[None, :, None] * D[None, None, :]
        gs = g * D[None, :]
        rows_i, cols_i, vals = [], [], []

        def put(r0, c0, block):
            rr, cc = np.nonzero(np.ones(block.shape, bool))
            rows_i.append(rr + r0)
            cols_i.append(cc + c0)
            vals.append(block.ravel())

        pp = np.zeros((n_p, n_p))
        grad = np.zeros(N)
        ip = nx * ns
        for k in range(ns):
            put(nx * k, nx * k, Hs[k, :nx, :nx] + lam * np.eye(nx))
            put(nx * k, ip, Hs[k, :nx, nx:])
            put(ip, nx * k, Hs[k, nx:, :nx])
            pp += Hs[k, nx:, nx:]
            grad[nx * k : nx * k + nx] += gs[k, :nx]
            grad[ip:] += gs[k, nx:]
        _, pg, pH = prior_terms(p)
        pp += np.diag(pH * p_scale**2) + lam * np.eye(n_p)
        grad[ip:] += pg * p_scale
        put(ip, ip, pp)
        # continuity: dX'_{k+1} - A'_k dX'_k - B'_k dp' = gap'_k
        nc = nx * (ns - 1)
        for k in range(ns - 1):
            A = S_end[k][:, :nx] * D[None, :nx] / XS[:, None]
            B = S_end[k][:, nx:] * p_scale[None, :] / XS[:, None]
            r0 = N + nx * k
            put(r0, nx * k, -A)
            put(r0, nx * (k + 1), np.eye(nx))
            put(r0, ip, -B)
            put(nx * k, r0, -A.T)
            put(nx * (k + 1), r0, np.eye(nx))
            put(ip, r0, -B.T)
        K = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows_i),
                           np.concatenate(cols_i))), shape=(N + nc, N + nc)).tocsc()  # fmt: skip
        rhs = np.r_[-grad, gaps(X, x_end).ravel()]
        if fixed.any():  # dp_j = 0: its row and column replaced by the identity's
            keep = np.ones(N + nc)
            keep[ip + np.flatnonzero(fixed)] = 0.0
            Pk = sp.diags(keep)
            K = (Pk @ K @ Pk + sp.diags(1.0 - keep)).tocsc()
            rhs = rhs * keep
        sol = spla.splu(K).solve(rhs)
        dz = sol[:N] * np.r_[np.tile(XS, ns), p_scale]
        return dz[: nx * ns].reshape(ns, nx), dz[nx * ns :], sol[N:]

    def gauss_newton(X, p, iters):
        """Gauss-Newton on the first X.shape[0] segments: (X, p, lin, status,
        message, iterations)."""
        lin = linearise(X, p)
        mu, lam = 1.0, 1e-8
        status, message = Status.ITERATION_LIMIT, f"{iters} iterations without convergence"
        for it in range(1, iters + 2):  # the last one only tests convergence
            # a parameter at a bound whose step leaves it stays there (its row of the
            # step fixed): a clipped step would not close the linearised gaps, and the
            # merit would not descend along it
            at_lo = p <= lower + 1e-12 * p_scale
            at_hi = p >= upper - 1e-12 * p_scale
            fixed = np.zeros(n_p, bool)
            try:
                for _ in range(n_p + 1):
                    dX, dp, nu = kkt_step(X, p, lin, lam, fixed)
                    leaving = ((at_lo & (dp < 0)) | (at_hi & (dp > 0))) & ~fixed
                    if not leaving.any():
                        break
                    fixed |= leaving
            except RuntimeError as exc:  # a singular KKT system
                return X, p, lin, Status.SOLVER_FAILED, (
                    f"the Gauss-Newton system is singular ({exc})"), it  # fmt: skip
            gap0 = float(np.sum(np.abs(gaps(X, lin[0]))))
            full_step = max(float(np.max(np.abs(dX / XS))),
                            float(np.max(np.abs(dp / p_scale))))  # fmt: skip
            gap_max = float(np.max(np.abs(gaps(X, lin[0])))) if X.shape[0] > 1 else 0.0
            # the cost's predicted decrease along the step (its directional derivative)
            slope_cost = float(np.sum(lin[3][:, :nx] * dX) + np.sum(lin[3][:, nx:] @ dp))
            slope_cost += float(prior_terms(p)[1] @ dp)
            cost0 = lin[4] + prior_terms(p)[0]
            # converged: the step is nil, or it would lower the cost by no more than
            # 1e-10 of itself (directions the data barely fix move without gain)
            flat = abs(slope_cost) <= 1e-10 * max(cost0, 1.0)
            if gap_max < tol and (full_step < tol or flat):
                what = f"step {full_step:.1e}" if full_step < tol else (
                    f"predicted decrease {-slope_cost:.1e}")  # fmt: skip
                return X, p, lin, Status.OPTIMAL, (
                    f"converged ({what}, gaps {gap_max:.1e})"), it - 1  # fmt: skip
            if it > iters:
                break
            # l1 merit: cost + mu * sum |gaps| (scaled), mu above the multipliers;
            # Armijo backtracking along the Gauss-Newton direction
            mu = max(mu, 1.5 * float(np.max(np.abs(nu))) if nu.size else 1.0)
            merit = cost0 + mu * gap0
            slope = slope_cost - mu * gap0
            accepted, alpha = False, 1.0
            for _ in range(30):
                p_new = np.clip(p + alpha * dp, lower, upper)
                X_new = X + alpha * dX
                x_end, c_new = evaluate(X_new, p_new)
                m_new = c_new + mu * float(np.sum(np.abs(gaps(X_new, x_end))))
                if math.isfinite(m_new) and m_new <= merit + 1e-4 * alpha * min(slope, 0.0) + (
                    1e-12 * abs(merit)
                ):
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted and gap_max < tol and -slope_cost <= 1e-7 * max(cost0, 1.0):
                return X, p, lin, Status.OPTIMAL, (  # no decrease left above rounding
                    f"converged to rounding (predicted decrease {-slope_cost:.1e}, gaps "
                    f"{gap_max:.1e})"), it - 1  # fmt: skip
            if not accepted:
                return X, p, lin, Status.SOLVER_FAILED, (
                    "no step decreased the cost (a local minimum at a bound, or the model "
                    "cannot follow the record)"), it  # fmt: skip
            X, p = X_new, p_new
            _TRACE.append((X.shape[0], it, c_new, m_new, alpha, full_step, mu))
            # Levenberg-Marquardt: a step cut short damps the next one (directions the
            # data barely fix, far from the answer); a full step undamps it
            lam = min(lam * 10.0, 1e2) if alpha < 0.25 else max(lam / 10.0, 1e-8)
            lin = linearise(X, p)
        return X, p, lin, status, message, iters

    _TRACE.clear()  # diagnostics of this fit only
    X_all = _initial_states(fns.rates_matrix, t, Y, rows, base)
    if nx > 9:  # the hysteresis state: 0 (the record starts from rest on the loop's middle)
        X_all = np.hstack([X_all, np.zeros((X_all.shape[0], nx - 9))])
    p = np.array([p_.nominal for p_ in pars])
    # identifiability first, on the whole record at the starting point
    lin = linearise(X_all, p)
    ident = _identifiability(lin, D, n_seg, n_p, nx, prior_terms(p)[2] * p_scale**2, pars)
    if ident["undetermined"]:
        message = "the record cannot separate the parameters: " + "; ".join(
            ident["combinations"][: ident["undetermined"]]
        )
        return _result(Status.UNIDENTIFIABLE, message, pars, p, ident, lin, m, 0, t_start, [],
                       record, sig, base, strict, nx)  # fmt: skip
    # a growing horizon: the first second, then three times as long, ..., the whole record,
    # each fit starting from the last one's parameters and states (the new segments'
    # states from the measurements): far from the answer, a long record's first
    # Gauss-Newton step leaves the region where its linearisation holds
    stages = []
    ns = max(1, round(1.0 / (dt * rows)))
    while ns * 3 < n_seg:
        stages.append(ns)
        ns *= 3
    stages.append(n_seg)
    # (a first horizon's fit need not converge: it only brings the next one near). A
    # short horizon may not fix some parameters at all (the valve's area and the
    # muscle's volume law along the circle's first second): its fit is anchored at the
    # start by a prior of one scale per parameter, which a parameter the data fix
    # does not feel, so that those do not wander to their bounds before the record
    # that fixes them is in
    X, total = X_all[: stages[0]].copy(), 0
    p_start = p.copy()
    for k, ns in enumerate(stages):
        X = np.vstack([X, X_all[X.shape[0] : ns]])
        last = k == len(stages) - 1
        anchor[0] = None if last else p_start
        X, p, lin, status, message, its = gauss_newton(X, p, max_iter if last else 10)
        total += its
    if status is Status.OPTIMAL:
        message = f"converged in {total} iterations over {len(stages)} horizons ({message})"
    active = [p_.name for p_, v in zip(pars, p)
              if v <= p_.lower + 1e-9 * p_.scale or v >= p_.upper - 1e-9 * p_.scale]  # fmt: skip
    ident = _identifiability(lin, D, n_seg, n_p, nx, prior_terms(p)[2] * p_scale**2, pars)
    if status is Status.OPTIMAL and active:
        message += f"; at a bound: {', '.join(active)} (its interval is not meaningful)"
    return _result(status, message, pars, p, ident, lin, m, total, t_start, active, record,
                   sig, base, strict, nx)  # fmt: skip


def fns_rates(params: Params) -> ca.Function:
    """``q -> d omega_b / d dq`` (3 x 4) of the model (the IMU's rates in dq)."""
    q, dq = ca.SX.sym("q", 4), ca.SX.sym("dq", 4)
    pm = ParametricModel(params, [])
    return ca.Function("rates_matrix", [q], [ca.jacobian(pm.body_rates(q, dq), dq)])


def _fisher(lin, D, n_seg, n_p, nx, prior_H):
    """The Fisher information of [x_0 (nx), p] in scaled units, the segments' states
    eliminated along the linearised continuity (condensing)."""
    _, S_end, H, _, _, _ = lin
    nz, n_seg = nx + n_p, H.shape[0]
    Hs = H * D[None, :, None] * D[None, None, :]
    T = np.hstack([np.eye(nx), np.zeros((nx, n_p))])
    F = np.zeros((nz, nz))
    bottom = np.hstack([np.zeros((n_p, nx)), np.eye(n_p)])
    for s in range(n_seg):
        E = np.vstack([T, bottom])
        F += E.T @ Hs[s] @ E
        if s < n_seg - 1:
            A = S_end[s][:, :nx] * D[None, :nx] / D[:nx, None]
            B = S_end[s][:, nx:] * D[None, nx:] / D[:nx, None]
            T = A @ T + np.hstack([np.zeros((nx, nx)), B])
    F[nx:, nx:] += np.diag(prior_H)
    return F


def _identifiability(lin, D, n_seg, n_p, nx, prior_H, pars) -> dict:
    F = _fisher(lin, D, n_seg, n_p, nx, prior_H)
    Fxx, Fxp, Fpp = F[:nx, :nx], F[:nx, nx:], F[nx:, nx:]
    red = Fpp - Fxp.T @ np.linalg.lstsq(Fxx, Fxp, rcond=1e-14)[0]
    red = 0.5 * (red + red.T)
    lam, V = np.linalg.eigh(red)
    lam_max = float(max(lam.max(), 0.0))
    tiny = lam <= 1e-10 * lam_max
    rank = int(np.count_nonzero(~tiny))
    combos = []
    loose = 0
    for i in np.argsort(lam):
        # the standard deviation of the combination (the sensors' noise as stated), in
        # units of each parameter's scale: a direction the data cannot separate
        # (numerically singular) or cannot fix to within its own size (std above 1) is
        # unidentifiable; one above 0.1 poorly determined
        std = 1 / math.sqrt(lam[i]) if lam[i] > 0 else math.inf
        if not (tiny[i] or std > 0.1):
            continue
        # the direction in each parameter's display unit (a model field's relative
        # change; a gain's own): a common factor on all forces reads as equal terms
        v = V[:, i] * np.array([q.scale / q.display for q in pars])
        v = v / np.max(np.abs(v))
        terms = [
            f"{v[j]:+.2f} {pars[j].name}"
            for j in np.argsort(-np.abs(v), kind="stable")
            if abs(v[j]) >= 0.05
        ]
        if tiny[i]:
            what = "not separable;"
        else:
            what = f"std {std:.2g}" + (" > 1: not determined," if std > 1 else ",")
        loose += bool(tiny[i] or std > 1)
        combos.append(
            f"{' '.join(terms)} ({what} relative changes; offsets, biases and "
            "the dead zone in units of their scale)"
        )
    cond = lam_max / float(lam.min()) if lam.min() > 0 else math.inf
    return {"rank": rank, "size": n_p, "undetermined": loose, "condition": cond,
            "eigenvalues": lam.tolist(), "combinations": combos,
            "reduced_fisher": red}  # fmt: skip


def _result(status, message, pars, p, ident, lin, m, iterations, t_start, active, record,
            sig, base, strict, nx=9) -> IdentificationResult:  # fmt: skip
    from cpppms_ocp.errors import SolverError

    n_p = len(pars)
    p_scale = np.array([q.scale for q in pars])
    red = ident.pop("reduced_fisher")
    cost = float(lin[4])
    dof = max(m - nx - n_p, 1)
    s2 = 2.0 * cost / dof
    if status is Status.UNIDENTIFIABLE:
        cov = np.full((n_p, n_p), np.nan)
    else:
        cov = s2 * np.linalg.inv(red) * p_scale[:, None] * p_scale[None, :]
    std = np.sqrt(np.abs(np.diag(cov)))
    tq = float(stats.t.ppf(0.975, dof))
    intervals = np.column_stack([p - tq * std, p + tq * std])
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    Y = record.channels[:, 5:]
    W = np.where(np.isfinite(Y), 1.0 / sig, 0.0)
    r = np.zeros_like(Y)
    r[: lin[5].shape[0]] = lin[5]  # a fit stopped on a first part: its rows only
    W[lin[5].shape[0] :] = 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        simulated = np.where(W > 0, Y - r / W, np.nan)
    white = {}
    for j, name in enumerate(FIT_CHANNELS):
        rj = r[W[:, j] > 0, j]
        N, Q, pval = _ljung_box(rj)
        white[name] = {"samples": N, "ljung_box_q": Q, "p_value": pval}
    finite = np.all(np.isfinite(p)) and np.all(np.isfinite(std))
    if status is Status.OPTIMAL and not finite:
        status, message = Status.SOLVER_FAILED, "the estimates or their errors are not finite"
    res = IdentificationResult(
        status=status, message=message, parameters=pars, estimates=np.asarray(p, float),
        std=std, intervals=intervals, covariance=cov, correlation=corr, identifiability=ident,
        whiteness=white, cost=cost, residual_scale=math.sqrt(s2), samples=m,
        iterations=iterations, solve_time=time.perf_counter() - t_start, active_bounds=active,
        t=record.t, measured=np.where(W > 0, Y, np.nan), simulated=simulated, base_params=base,
    )  # fmt: skip
    if strict and status is not Status.OPTIMAL:
        raise SolverError(f"identification {status.value}: {message}")
    return res
