"""Posture controllers of the paper: nonsingular terminal sliding mode and PD.

Each controller turns the measured state ``x = [q, dq, P]`` and the reference
``(q_r, dq_r, ddq_r)`` into a demanded generalized force ``w`` (its *law*), then
allocates tensions and the pressure reference (eq. 44 with the realtime allocator),
converts the tensions to pulley angles by the inverse cable law with their rate for
the feed-forward hold, and closes the pressure P-loop of eq. 52.

The whole step is one ``casadi.Function`` (:attr:`Controller.step_function`):
``step(x, q_r, dq_r, ddq_r, gains) -> out`` packed as

    [theta (5), dtheta (5), U (1), w (4), P_r (1), T (5), found (1), diagnostics ...]

The gains are an input (:meth:`Controller.gain_vector`, names in
:attr:`Controller.gain_names`), so retuning needs no rebuild and no recompilation.

so the Python controller and the C export (``cpppms codegen``) run the same graph.
When the closed-form allocation finds no admissible solution (``found = 0``) the
Python controller falls back to the allocator's least-violation solution.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import casadi as ca
import numpy as np

from cpppms_ocp.allocation import AllocationStatus, Allocator, closed_form_qp
from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.references import Reference

__all__ = [
    "ControlCommand",
    "Controller",
    "PDController",
    "SlidingModeController",
    "pressure_loop",
    "sig",
]

Level = Literal["force", "acceleration"]
Robust = Literal["printed", "unit", "boundary"]


def sig(x, p):
    """Sign-preserving power ``sign(x) |x|^p`` (MODEL.md section 5)."""
    return ca.sign(x) * ca.fabs(x) ** p


def pressure_loop(P_r, P, k1: float, k2: float, U_max: float):
    """Valve voltage of eq. 52, saturated at ``+-U_max`` (V).

    ``U = k1 (P_r - P)`` if ``P_r - P <= 0`` else ``k2 (P_r - P)``.
    """
    e = P_r - P
    U = ca.if_else(e <= 0, k1 * e, k2 * e)
    return ca.fmin(ca.fmax(U, -U_max), U_max)


@dataclass
class ControlCommand:
    """One control step's output.

    Attributes
    ----------
    theta, dtheta : ndarray (5,)
        Pulley angles (rad) and their feed-forward rates (rad/s).
    U : float
        Valve voltage (V).
    w : ndarray (4,)
        Demanded generalized force (N m, N m, N m, N).
    pressure_ref : float
        Allocated pressure P_r (Pa).
    tensions : ndarray (5,)
        Allocated tensions (N).
    status : AllocationStatus
    solve_time : float
        Wall time of the step (s).
    diagnostics : dict
        Controller-specific values (e.g. the sliding variable ``s``).
    """

    theta: np.ndarray
    dtheta: np.ndarray
    U: float
    w: np.ndarray
    pressure_ref: float
    tensions: np.ndarray
    status: AllocationStatus
    solve_time: float
    diagnostics: dict = field(default_factory=dict)

    @property
    def u(self) -> np.ndarray:
        """Plant input ``[theta (5), U]``."""
        return np.append(self.theta, self.U)


def _gains(name: str, value, n: int, *, positive: bool = True) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, float(arr[0]))
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise OptionError(f"{name} must be a number or {n} finite numbers, got {value!r}")
    if positive and np.any(arr <= 0):
        raise OptionError(f"{name} = {arr.tolist()} must be > 0")
    if not positive and np.any(arr < 0):
        raise OptionError(f"{name} = {arr.tolist()} must be >= 0")
    return arr


class Controller:
    """Base class: a law ``w(x, ref)`` + allocation + winch inverse + pressure loop.

    Subclasses implement :meth:`law_expr`. Common options: ``k1``, ``k2`` (pressure
    P-gains, V/Pa; default the paper's), ``compile`` (compile the step Function with
    the system C compiler; default if available), ``allocation`` (dict of options of
    the fallback :class:`~cpppms_ocp.allocation.Allocator`).
    """

    name = "controller"
    _own_options: dict[str, Any] = {}

    def __init__(self, model: CpppmsModel, **options: Any):
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        p = model.params
        common = {
            "k1": p.k1,
            "k2": p.k2,
            "compile": None,
            "allocation": None,
            "support_pressure": "reference",
        }
        valid = {**common, **self._defaults(model)}
        unknown = sorted(set(options) - set(valid))
        if unknown:
            raise OptionError(
                f"unknown option(s) {unknown} for {type(self).__name__}; valid options: "
                f"{', '.join(sorted(valid))}"
            )
        self.options = {**valid, **options}
        self.model = model
        self.k1 = float(_gains("k1", self.options["k1"], 1)[0])
        self.k2 = float(_gains("k2", self.options["k2"], 1)[0])
        if self.options["support_pressure"] not in ("reference", "measured"):
            raise OptionError(
                f"support_pressure = {self.options['support_pressure']!r} is not valid; "
                "valid: reference, measured"
            )
        self._validate()
        self.allocator = Allocator(model, "realtime", **(self.options["allocation"] or {}))
        self._build()

    # -- to override
    def _defaults(self, model: CpppmsModel) -> dict[str, Any]:
        return {}

    def _validate(self) -> None:
        pass

    def law_expr(self, q, dq, q_r, dq_r, ddq_r, gains) -> tuple[Any, dict[str, Any]]:
        """Symbolic ``(w, diagnostics)`` of the control law; ``gains`` maps
        :attr:`gain_names` to SX symbols."""
        raise NotImplementedError

    # -- construction
    @classmethod
    def from_config(cls, model: CpppmsModel, config: dict[str, Any]) -> Controller:
        """Build from a mapping of options (e.g. a TOML table)."""
        return cls(model, **dict(config))

    def _build(self) -> None:
        model = self.model
        p = model.params
        x = ca.SX.sym("x", 9)
        q_r, dq_r, ddq_r = ca.SX.sym("q_r", 4), ca.SX.sym("dq_r", 4), ca.SX.sym("ddq_r", 4)
        names = self.gain_names
        g = ca.SX.sym("gains", len(names))
        gains = {n: g[i] for i, n in enumerate(names)}
        q, dq, P = x[:4], x[4:8], x[8]
        w, diag = self.law_expr(q, dq, q_r, dq_r, ddq_r, gains)
        self.diagnostic_names = tuple(diag)
        diag_vec = ca.vertcat(*diag.values()) if diag else ca.SX(0, 1)
        self.diagnostic_sizes = tuple(int(v.numel()) for v in diag.values())
        self.law = ca.Function(
            f"{self.name}_law",
            [x, q_r, dq_r, ddq_r, g],
            [w, diag_vec],
            ["x", "q_r", "dq_r", "ddq_r", "gains"],
            ["w", "diagnostics"],
        )
        prob = self.allocator.problem
        A, b = prob.linear_constraints(q, w)
        y, found = closed_form_qp(
            A, b, prob.weights, prob.y_lo, prob.y_hi, prob_tol(self.allocator)
        )
        T = y[:5] * p.f_mean
        P_r = y[5] * p.P_mean
        theta, dtheta, U = self._actuation(q, dq, P, T, P_r, gains)
        packed = ca.cse(ca.vertcat(theta, dtheta, U, w, P_r, T, found, diag_vec))
        self.step_function = ca.Function(
            f"{self.name}_step",
            [x, q_r, dq_r, ddq_r, g],
            [packed],
            ["x", "q_r", "dq_r", "ddq_r", "gains"],
            ["out"],
        )
        # actuation from given tensions and pressure (least-violation fallback path)
        Ts, Ps = ca.SX.sym("T", 5), ca.SX.sym("P_r")
        self.actuation = ca.Function(
            f"{self.name}_actuation",
            [x, Ts, Ps, g],
            [ca.vertcat(*self._actuation(q, dq, P, Ts, Ps, gains))],
        )
        compile_ = self.options["compile"]
        compile_ = have_compiler() if compile_ is None else bool(compile_)
        self.compiled = compile_
        fn = compile_function(self.step_function) if compile_ else self.step_function
        self._step = BufferedFunction(fn)
        self._actuation_fast = BufferedFunction(self.actuation)
        self._gains = self.gain_vector()

    def _actuation(self, q, dq, P, T, P_r, gains):
        model = self.model
        theta = model.winch_angles(q, dq, T)
        # feed-forward rate with the tensions held, from dS/dt (MODEL.md section 6)
        dtheta = model.winch_rates(q, dq, T)
        U = pressure_loop(P_r, P, gains["k1"], gains["k2"], model.params.U_max)
        return theta, dtheta, U

    @property
    def gain_names(self) -> tuple[str, ...]:
        """Names of the entries of the gain vector (input ``gains`` of the step)."""
        return self._law_gain_names() + ("k1", "k2")

    def _law_gain_names(self) -> tuple[str, ...]:
        return ()

    def gain_vector(self) -> np.ndarray:
        """Current gains as the ``gains`` input of :attr:`step_function`."""
        return np.concatenate([self._law_gains(), [self.k1, self.k2]])

    def _law_gains(self) -> np.ndarray:
        return np.zeros(0)

    # -- run
    def step(self, t: float, x, reference) -> ControlCommand:
        """One control step at time ``t`` (s) from the measured state ``x`` (9,).

        ``reference`` is a :class:`~cpppms_ocp.references.Reference` or a tuple
        ``(q_r, dq_r, ddq_r)``.
        """
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=float).reshape(9)
        q_r, dq_r, ddq_r = reference(t) if isinstance(reference, Reference) else reference
        out = self._step(x, q_r, dq_r, ddq_r, self._gains)[0]
        return self._command(x, out, t0)

    def _command(self, x, out, t0) -> ControlCommand:
        w = out[11:15]
        diag, k = {}, 22
        for name, n in zip(self.diagnostic_names, self.diagnostic_sizes):
            diag[name] = out[k : k + n]
            k += n
        if out[21] > 0.5 and math.isfinite(out[:22].sum()):
            return ControlCommand(
                out[0:5],
                out[5:10],
                float(out[10]),
                w,
                float(out[15]),
                out[16:21],
                AllocationStatus.OPTIMAL,
                time.perf_counter() - t0,
                diag,
            )
        q, dq = x[:4], x[4:8]
        if not np.all(np.isfinite(w)):
            raise FloatingPointError(f"{self.name}: the control law returned w = {w.tolist()}")
        res = self.allocator.solve(q, dq, w)
        act = self._actuation_fast(x, res.tensions, res.pressure, self._gains)[0]
        return ControlCommand(
            act[0:5],
            act[5:10],
            float(act[10]),
            w,
            res.pressure,
            res.tensions,
            res.status,
            time.perf_counter() - t0,
            diag,
        )

    def describe(self) -> dict[str, Any]:
        """Gains and options (for logs and reports)."""
        return {"controller": self.name, **{k: _plain(v) for k, v in self.options.items()}}


def prob_tol(allocator: Allocator) -> float:
    return float(allocator.options["tol"])


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, tuple):
        return list(v)
    return v


class SlidingModeController(Controller):
    """Nonsingular terminal sliding-mode controller (eq. 43-47).

    ``s = eps + C1 sig(deps)^p`` with ``eps = q - q_r`` (eq. 43),
    ``w = tau0 + u0 + u1`` (eq. 44) with

    - ``tau0 = bias0(q, dq) + M0(q) ddq_r`` (eq. 45; **erratum**: the reference
      acceleration, not the measured one),
    - ``u0 = -(1/p) M0 C1^-1 sig(deps)^(2-p)`` (eq. 46),
    - ``u1`` (eq. 47): with ``v = s^T C1 diag(|deps|^(p-1)) M0^-1`` and
      ``rho = n_b0 + n_b1 |q| + n_b2 |dq|^2`` (eq. 42):
      ``robust="printed"`` (default) as printed, ``u1 = -(1/p) v^T / |v| * |s| |v| rho``;
      ``robust="unit"`` the textbook unit-vector term ``u1 = -rho v^T / (|v| + delta)``
      with a boundary layer ``delta``;
      ``robust="boundary"`` a mass-normalised term with a boundary layer,
      ``u1 = -M0 rho sat(s / delta)``: rho is then an acceleration bound (rad/s^2,
      m/s^2) and inside the layer the error obeys
      ``ddeps + (rho C1 / delta + 1/(p C1)) deps + (rho / delta) eps = 0`` (p ~ 1).

    Options: ``p`` (in (1, 2)), ``C1`` (4 or scalar, > 0), ``n_b`` (3, >= 0),
    ``robust``, ``delta`` (> 0), plus the common ``k1``, ``k2``, ``compile``,
    ``allocation``. Defaults: the paper's (``Params.smc_*``).
    """

    name = "smc"

    def _defaults(self, model):
        p = model.params
        return {"p": p.smc_p, "C1": p.smc_C1, "n_b": p.smc_nb, "robust": "printed", "delta": 1e-3}

    def _validate(self):
        o = self.options
        self.p = float(o["p"])
        if not 1.0 < self.p < 2.0:
            raise OptionError(f"p = {self.p} must lie in (1, 2) (eq. 43)")
        self.C1 = _gains("C1", o["C1"], 4)
        self.n_b = _gains("n_b", o["n_b"], 3, positive=False)
        if o["robust"] not in get_args(Robust):
            raise OptionError(
                f"robust = {o['robust']!r} is not valid; valid: {', '.join(get_args(Robust))}"
            )
        self.delta = float(_gains("delta", o["delta"], 1)[0])

    def _law_gain_names(self):
        return ("p", "C1_1", "C1_2", "C1_3", "C1_4", "n_b0", "n_b1", "n_b2", "delta")

    def _law_gains(self):
        return np.concatenate([[self.p], self.C1, self.n_b, [self.delta]])

    def law_expr(self, q, dq, q_r, dq_r, ddq_r, g):
        m = self.model
        p = g["p"]
        C1 = ca.vertcat(g["C1_1"], g["C1_2"], g["C1_3"], g["C1_4"])
        n_b = (g["n_b0"], g["n_b1"], g["n_b2"])
        eps, deps = q - q_r, dq - dq_r
        s = eps + C1 * sig(deps, p)
        M0 = m.mass_matrix(q)
        tau0 = m.bias(q, dq) + M0 @ ddq_r
        u0 = -(1.0 / p) * M0 @ (sig(deps, 2.0 - p) / C1)
        rho = n_b[0] + n_b[1] * ca.norm_2(q) + n_b[2] * ca.dot(dq, dq)
        v = ca.solve(M0.T, C1 * ca.fabs(deps) ** (p - 1.0) * s)  # v^T = M0^-T diag(.) C1 s
        if self.options["robust"] == "printed":
            u1 = -(1.0 / p) * v * ca.norm_2(s) * rho  # the |v| cancels in eq. 47
        elif self.options["robust"] == "unit":
            u1 = -rho * v / (ca.norm_2(v) + g["delta"])
        else:  # boundary: acceleration-level bound rho, boundary layer delta
            sat = ca.fmin(ca.fmax(s / g["delta"], -1), 1)
            u1 = -M0 @ (rho * sat)
        return tau0 + u0 + u1, {"s": s}


class PDController(Controller):
    """PD controller of the comparison study (eq. 53).

    ``eps = q - q_r``. ``level="force"`` (default, eq. 53 as printed with the
    feedback-sign **erratum**): ``w = tau0 - K_p eps - K_d deps``.
    ``level="acceleration"`` (computed torque):
    ``w = M0 (ddq_r - K_p eps - K_d deps) + bias0``. ``tau0`` as in
    :class:`SlidingModeController`.

    Options: ``Kp``, ``Kd`` (4 or scalar, > 0; default the paper's 20), ``level``,
    plus the common ``k1``, ``k2``, ``compile``, ``allocation``.
    """

    name = "pd"

    def _defaults(self, model):
        p = model.params
        return {"Kp": p.pd_Kp, "Kd": p.pd_Kd, "level": "force"}

    def _validate(self):
        o = self.options
        self.Kp = _gains("Kp", o["Kp"], 4)
        self.Kd = _gains("Kd", o["Kd"], 4)
        if o["level"] not in get_args(Level):
            raise OptionError(f"level = {o['level']!r} is not valid; valid: force, acceleration")

    def _law_gain_names(self):
        return tuple(f"Kp_{i}" for i in range(1, 5)) + tuple(f"Kd_{i}" for i in range(1, 5))

    def _law_gains(self):
        return np.concatenate([self.Kp, self.Kd])

    def law_expr(self, q, dq, q_r, dq_r, ddq_r, g):
        m = self.model
        eps, deps = q - q_r, dq - dq_r
        M0 = m.mass_matrix(q)
        bias0 = m.bias(q, dq)
        Kp = ca.vertcat(*(g[f"Kp_{i}"] for i in range(1, 5)))
        Kd = ca.vertcat(*(g[f"Kd_{i}"] for i in range(1, 5)))
        fb = Kp * eps + Kd * deps
        if self.options["level"] == "force":
            w = bias0 + M0 @ ddq_r - fb
        else:
            w = M0 @ (ddq_r - fb) + bias0
        return w, {}
