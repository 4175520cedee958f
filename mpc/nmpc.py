"""Nonlinear MPC with tension and pressure bounds (issue 6; docs/nmpc.md).

- Augmented state ``z = [q, dq, P / P_mean, theta]`` (14): the winch angles are
  integrated states with rate inputs, ``u = [v (5, rad/s), U_p (V)]``.
- Prediction: the smoothed plant model (``CpppmsModel.ode_smooth``) with the
  linearly implicit trapezoidal rule ``z+ = z + h (I - h/2 J)^-1 F(z, u)``, A-stable,
  so the stiff cable modes (``|lambda| h`` = 2.9 at h = 10 ms, beyond explicit RK4's
  limit of 2.8) stay bounded at any step.
- Cost (least squares, Gauss-Newton): tracking of q and dq, tensions near the mean
  force and the pressure near the mean pressure (the redundancy resolution), effort,
  the change of the first input, and the bound slacks (quadratic plus an exact L1
  term).
- Constraints on the state reached by every stage (stages 1..N):
  ``f_min + m <= T_i <= f_max - m`` on the taut-cable law (``m`` =
  ``tension_margin``), ``P_min <= P <= P_max``; ``|U_p| <= U_max``,
  ``|v_i| <= v_max`` on every input. ``soft=True`` (default) relaxes the path rows by
  one slack per stage, so the QP is always feasible.
- Modes: ``"rti"``, one Gauss-Newton QP per sample (data from one compiled
  Function of mapped per-stage SX Functions; HPIPM by default), warm-started by
  shifting; ``"ipopt"``, the same NLP solved to convergence each sample.
- ``inner="tension"`` (default): a 1 ms cascade applies the plan; the inverse cable
  law sets the pulleys for the planned tensions, projected on the bounds, and the
  valve follows the planned pressure under a rate guard that keeps ``P`` in bounds.
"""

from __future__ import annotations

import ctypes
import os
import time
from dataclasses import dataclass
from typing import Any, Literal, get_args

import casadi as ca
import numpy as np

from cpppms_ocp.allocation import AllocationStatus, Allocator
from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler, quiet_stdout
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.references import Reference, make_reference

from .controllers import ControlCommand

__all__ = ["NMPCController", "NMPCStats", "prediction_error"]

Mode = Literal["rti", "ipopt"]
QPSolver = Literal["osqp", "qpoases", "hpipm", "qrqp"]
Hessian = Literal["exact", "limited-memory"]
Inner = Literal["plan", "tension", "none"]

_DEFAULTS: dict[str, Any] = {
    "horizon": 20,
    "dt": 0.01,
    "mode": "rti",
    "qp_solver": "hpipm",
    "soft": True,
    "w_q": (1000.0, 1000.0, 1000.0, 1000.0),  # 1 / (1 mrad), 1 / (1 mm)
    "w_dq": (10.0, 10.0, 10.0, 10.0),  # 1 / (0.1 rad/s), 1 / (0.1 m/s)
    "w_terminal": 3.0,  # multiplies the tracking weights at the last stage
    "w_tension": 0.3,  # on (T - f_mean) / f_mean
    "w_pressure": 0.3,  # on (P - P_mean) / P_mean
    "w_v": 0.02,  # on v (rad/s)
    "w_U": 0.05,  # on U_p / U_max
    "w_dv": 0.05,  # on changes of v between stages (rad/s)
    "w_slack": 1e10,  # quadratic, on the bound slacks (N / f_mean, Pa / P_mean)
    "w_slack_l1": 1e6,  # linear (exact penalty) on the same slacks: bounds win over tracking
    "v_max": 30.0,  # rad/s
    "substeps": 4,  # linearly implicit trapezoidal steps per stage (h = dt / substeps)
    "tension_margin": 10.0,  # N: plan and filter keep [f_min + m, f_max - m]
    "pressure_margin": 1e3,  # Pa: plan and filter keep [P_min + m, P_max - m]
    "max_iter": 50,  # ipopt
    "hessian": "exact",  # ipopt: "exact" or "limited-memory"
    "compile": None,
    "generated_step": True,  # with compile and HPIPM: the whole RTI step as generated C
    "initial_guess": "reference",  # first plan: "reference" (allocated) or "state" (held)
    "inner": "plan",  # the plan every control step, through a bounds safety filter
}


@dataclass
class NMPCStats:
    """Per-step solver report."""

    solve_time: float
    iterations: int
    status: str
    tension_violation: float  # largest tension bound violation of the predicted plan (N)
    pressure_violation: float  # largest pressure bound violation of the predicted plan (Pa)


class NMPCController:
    """NMPC on the flexible CPPPMS model; see the module docstring.

    Parameters
    ----------
    model : CpppmsModel
    horizon : int
        Number of stages N (>= 2).
    dt : float
        Sampling step and stage length (s).
    mode : {"rti", "ipopt"}
        One Gauss-Newton QP per sample, or IPOPT to convergence.
    qp_solver : {"hpipm", "osqp", "qpoases", "qrqp"}
        QP backend of the RTI mode (HPIPM: Riccati interior point on the stage
        structure).
    soft : bool
        Slack-penalised tension and pressure bounds (one slack per stage).
    w_q, w_dq : float or 4 floats
        Tracking weights (1/rad or 1/m; 1/(rad/s) or 1/(m/s)).
    w_terminal, w_tension, w_pressure, w_v, w_U, w_dv : float
        Terminal factor, redundancy (on T / f_mean - 1 and P / P_mean - 1), effort
        (on v in rad/s and U_p / U_max) and first-input change weights.
    w_slack, w_slack_l1 : float
        Quadratic and linear weights of the slacks (in units of f_mean and P_mean).
    v_max : float
        Winch rate limit (rad/s).
    tension_margin : float
        Margin inside [f_min, f_max] kept by the plan and the safety filter (N); in
        [0, (f_max - f_min) / 2). The default 10 N covers the drift within a 1 ms
        control interval (under 1 N) and a 10 % error in the cable stiffness
        (``cpppms montecarlo``, docs/nmpc.md).
    pressure_margin : float
        Margin inside [P_min, P_max] kept by the plan and the pressure guard (Pa); in
        [0, (P_max - P_min) / 2). The default 1 kPa covers the drift within a control
        interval.
    max_iter : int
        IPOPT iteration limit.
    hessian : {"exact", "limited-memory"}
        IPOPT's Hessian of the Lagrangian.
    compile : bool or None
        Compile the RTI data Function with the system C compiler (default: if one
        is found).
    generated_step : bool
        With ``compile`` and HPIPM, generate and compile the whole RTI step (QP data
        and HPIPM, :func:`hpipm_codegen_patch`); else the QP goes through CasADi's
        HPIPM plugin.
    inner : {"plan", "tension", "none"}
        ``"plan"`` (default): every control step, the plan's winch trajectory and
        valve voltage through a safety filter that keeps the plant's tensions and
        pressure in their bounds. ``"tension"``: a 1 ms cascade on the planned
        tensions (inverse cable law) and pressure (eq. 52 loop). ``"none"``: the plan
        held open loop for ``dt`` (the simulator then samples every ``dt``).
    substeps : int
        Linearly implicit trapezoidal steps per stage in the prediction (>= 1).
    initial_guess : {"reference", "state"}
        The first plan: along the reference with the allocation's winch angles, or
        the measured state held over the horizon (what the C export does).
    """

    name = "nmpc"

    def __init__(self, model: CpppmsModel, **options: Any):
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        unknown = sorted(set(options) - set(_DEFAULTS))
        if unknown:
            raise OptionError(
                f"unknown option(s) {unknown} for NMPCController; valid options: "
                f"{', '.join(sorted(_DEFAULTS))}"
            )
        o = {**_DEFAULTS, **options}
        if not (isinstance(o["horizon"], int) and o["horizon"] >= 2):
            raise OptionError(f"horizon = {o['horizon']!r} must be an integer >= 2")
        if not (isinstance(o["dt"], (int, float)) and o["dt"] > 0):
            raise OptionError(f"dt = {o['dt']!r} s must be > 0")
        if o["inner"] not in get_args(Inner):
            raise OptionError(
                f"inner = {o['inner']!r} is not valid; valid: {', '.join(get_args(Inner))}"
            )
        if o["mode"] not in get_args(Mode):
            raise OptionError(f"mode = {o['mode']!r} is not valid; valid modes: rti, ipopt")
        if not (isinstance(o["substeps"], int) and o["substeps"] >= 1):
            raise OptionError(f"substeps = {o['substeps']!r} must be an integer >= 1")
        if not (isinstance(o["max_iter"], int) and o["max_iter"] >= 1):
            raise OptionError(f"max_iter = {o['max_iter']!r} must be an integer >= 1")
        if o["initial_guess"] not in ("reference", "state"):
            raise OptionError(
                f"initial_guess = {o['initial_guess']!r} is not valid; valid: reference, state"
            )
        if o["hessian"] not in get_args(Hessian):
            raise OptionError(
                f"hessian = {o['hessian']!r} is not valid; valid: {', '.join(get_args(Hessian))}"
            )
        if o["qp_solver"] not in get_args(QPSolver):
            raise OptionError(
                f"qp_solver = {o['qp_solver']!r} is not valid; "
                f"valid: {', '.join(get_args(QPSolver))}"
            )
        for key in (
            "w_terminal",
            "w_tension",
            "w_pressure",
            "w_v",
            "w_U",
            "w_dv",
            "w_slack",
            "w_slack_l1",
            "v_max",
        ):
            if not (isinstance(o[key], (int, float)) and o[key] > 0):
                raise OptionError(f"{key} = {o[key]!r} must be > 0")
        p = model.params
        half = 0.5 * (p.f_max - p.f_min)
        m_t = o["tension_margin"]
        if not (isinstance(m_t, (int, float)) and 0.0 <= m_t < half):
            raise OptionError(f"tension_margin = {m_t!r} N must be in [0, {half:g}) N")
        half_P = 0.5 * (p.P_max - p.P_min)
        m_P = o["pressure_margin"]
        if not (isinstance(m_P, (int, float)) and 0.0 <= m_P < half_P):
            raise OptionError(f"pressure_margin = {m_P!r} Pa must be in [0, {half_P:g}) Pa")
        for key in ("w_q", "w_dq"):
            arr = np.asarray(o[key], dtype=float).reshape(-1)
            if arr.size == 1:
                arr = np.full(4, arr[0])
            if arr.shape != (4,) or np.any(arr <= 0):
                raise OptionError(f"{key} must be 4 positive weights, got {o[key]!r}")
            o[key] = arr
        self.model = model
        self.options = o
        self.N = int(o["horizon"])
        self.dt = float(o["dt"])
        self.mode = o["mode"]
        self.allocator = Allocator(model, "realtime")
        # the simulator samples a controller with a sample_time and holds it in between;
        # the tension cascade instead runs every control step and re-solves every dt
        self.sample_time = self.dt if o["inner"] == "none" else None
        self._build()
        self.reset()

    # ------------------------------------------------------------------ build
    def _stage_functions(self):
        """SX Functions of one stage (built once): prediction, path rows, residuals."""
        m, p, o, h = self.model, self.model.params, self.options, self.dt
        nx, nu, ns = 14, 6, self._ns
        scale = np.ones(nx)
        scale[8] = p.P_mean  # scaled augmented state z = [q, dq, P / P_mean, theta]
        self._scale = scale
        Dz = ca.DM(scale)
        z, u = ca.SX.sym("z", nx), ca.SX.sym("u", nu)
        s = ca.SX.sym("s", ns)
        xa = Dz * z
        Fz = ca.vertcat(m.ode_smooth(xa[:9], ca.vertcat(xa[9:], u[5])), u[:5]) / Dz
        Jz, Ju = ca.jacobian(Fz, z), ca.jacobian(Fz, u)
        n_sub = o["substeps"]
        hs = h / n_sub
        Mz = ca.DM.eye(nx) - 0.5 * hs * Jz
        # linearly implicit trapezoidal rule (a W-method: J frozen at the stage's
        # start), n_sub steps of hs = h / n_sub:
        #   z_{i+1} = z_i + hs M^-1 F(z_i),  M = I - hs/2 J.
        # For linear dynamics each step is the Cayley map (I - hs/2 J)^-1 (I + hs/2 J),
        # A-stable. One solve gives K = M^-1 J and K_u = M^-1 dF/du; since
        # M^-1 = I + hs/2 K, the later steps need no further solve.
        sol = ca.solve(Mz, ca.horzcat(Jz, Ju))
        K, Ku = sol[:, :nx], sol[:, nx:]
        F_of = ca.Function("F", [z, u], [Fz])
        z_next = z
        for _ in range(n_sub):
            Fi = F_of(z_next, u)
            z_next = z_next + hs * (Fi + 0.5 * hs * (K @ Fi))
        # sensitivities with J held over the stage (an inexact-Jacobian RTI; the
        # residual z_next is exact): A = Ad^n, B = (Ad^(n-1) + ... + I) hs K_u
        Ad = ca.DM.eye(nx) + hs * K
        Bd = hs * Ku
        A, B = Ad, Bd
        for _ in range(n_sub - 1):
            A, B = Ad @ A, Ad @ B + Bd
        z_next_exact = z_next  # IPOPT differentiates the same map exactly

        # path rows on the state reached at the end of the stage, on the taut-cable law:
        # affine in theta, equal to the tension wherever it is >= f_min > 0, and never
        # with a vanishing gradient (the smoothed law is flat for a slack cable, from
        # where a Gauss-Newton step cannot return)
        zp = ca.SX.sym("zp", nx)
        xp = Dz * zp
        T_hat = m.tensions_taut(xp[:4], xp[4:8], xp[9:]) / p.f_mean
        sl = s if ns else ca.DM.zeros(1)
        path_expr = ca.vertcat(T_hat + sl, T_hat - sl, zp[8] + sl, zp[8] - sl)
        path_rows = ca.Function("path_rows", [zp, s], [path_expr])
        Gz = ca.jacobian(path_expr, zp)
        Gs = ca.jacobian(path_expr, s)
        # a margin inside the tension bounds for the inner loop's 1 ms hold
        margin = o["tension_margin"]
        fmin, fmax = (p.f_min + margin) / p.f_mean, (p.f_max - margin) / p.f_mean
        m_P = o["pressure_margin"]
        Pmin, Pmax = (p.P_min + m_P) / p.P_mean, (p.P_max - m_P) / p.P_mean
        self._path_lb = np.array([fmin] * 5 + [-np.inf] * 5 + [Pmin, -np.inf])
        self._path_ub = np.array([np.inf] * 5 + [fmax] * 5 + [np.inf, Pmax])

        # least-squares residuals (Gauss-Newton) and the exact L1 part of the slack cost
        ref, up, c0 = ca.SX.sym("ref", 8), ca.SX.sym("u_prev", nu), ca.SX.sym("c0")
        Tz = m.tensions_taut(xa[:4], xa[4:8], xa[9:]) / p.f_mean
        track = [
            ca.DM(o["w_q"]) * (z[:4] - ref[:4]),
            ca.DM(o["w_dq"]) * (z[4:8] - ref[4:8]),
        ]
        redundancy = [o["w_tension"] * (Tz - 1.0), o["w_pressure"] * (z[8] - 1.0)]
        effort = [
            o["w_v"] * u[:5],
            o["w_U"] * u[5] / p.U_max,
            c0 * o["w_dv"] * (u[:5] - up[:5]),  # c0 = 1 at stage 0: change from the last u
        ]
        res = ca.vertcat(*track, *redundancy, *effort, np.sqrt(o["w_slack"]) * s)
        y = ca.vertcat(z, u, s)
        Jr = ca.jacobian(res, y)
        lin = ca.vertcat(ca.DM.zeros(nx + nu), o["w_slack_l1"] * ca.DM.ones(ns))
        stage_cost = 0.5 * ca.dot(res, res) + ca.dot(lin, y)
        term = ca.vertcat(*[o["w_terminal"] * r for r in track], *redundancy)
        Jt = ca.jacobian(term, z)
        ins, names = [z, u, s, ref, up, c0], ["z", "u", "s", "ref", "u_prev", "c0"]
        zs = ca.substitute(path_expr, zp, z_next)
        stage_qp = ca.Function(
            "nmpc_stage_qp",
            ins,
            [
                z_next,
                A,
                B,
                zs,
                ca.mtimes(ca.substitute(Gz, zp, z_next), ca.horzcat(A, B)),
                Gs,
                Jr.T @ Jr,
                Jr.T @ res + lin,
            ],
            names,
            ["z_next", "A", "B", "path", "C_zu", "C_s", "H", "g"],
        )
        stage_nlp = ca.Function(
            "nmpc_stage_nlp",
            ins,
            [z_next_exact, path_rows(z_next_exact, s), stage_cost],
            names,
            ["z_next", "path", "cost"],
        )
        terminal = ca.Function(
            "nmpc_terminal",
            [z, ref],
            [Jt.T @ Jt, Jt.T @ term, 0.5 * ca.dot(term, term)],
            ["z", "ref"],
            ["H", "g", "cost"],
        )
        # the prediction map, for users and for peers' formulations (benchmarks)
        self.step_map = ca.Function("nmpc_step", [z, u], [z_next_exact], ["z", "u"], ["z_next"])
        T_plant = ca.Function("T_plant", [z], [m.tensions_smooth(xa[:4], xa[4:8], xa[9:])])
        self._tension = ca.Function("T_taut", [z], [Tz * p.f_mean])
        return stage_qp, stage_nlp, terminal, T_plant

    def _build(self) -> None:
        p, o, N = self.model.params, self.options, self.N
        nx, nu = 14, 6
        ns = self._ns = 1 if o["soft"] else 0  # one slack per stage: its largest violation
        stage_qp, stage_nlp, terminal, T_plant = self._stage_functions()

        # stage-wise variables [z_0, u_0, s_0, z_1, ..., z_N]; s_k relaxes the path rows
        # of z_{k+1} (the state stage k reaches), so every stage 1..N is bounded
        nstage = nx + nu + ns
        nw = N * nstage + nx
        w = ca.MX.sym("w", nw)
        stages = ca.reshape(w[: N * nstage], nstage, N)
        X = ca.horzcat(stages[:nx, :], w[N * nstage :])
        U = stages[nx : nx + nu, :]
        S = stages[nx + nu :, :] if ns else ca.MX(0, N)
        x0 = ca.MX.sym("x0", nx)
        REF = ca.MX.sym("ref", 8, N + 1)
        u_prev = ca.MX.sym("u_prev", nu)
        par = ca.vertcat(x0, ca.vec(REF), u_prev)
        C0 = ca.DM([[1.0] + [0.0] * (N - 1)])
        stage_args = [X[:, :N], U, S, REF[:, :N], ca.repmat(u_prev, 1, N), C0]

        lbw, ubw = -np.inf * np.ones(nw), np.inf * np.ones(nw)
        for k in range(N):
            i = k * nstage + nx
            lbw[i : i + 5], ubw[i : i + 5] = -o["v_max"], o["v_max"]
            lbw[i + 5], ubw[i + 5] = -p.U_max, p.U_max
            lbw[i + nu : i + nu + ns] = 0.0
        self._lbw, self._ubw = lbw, ubw
        self._lbg = np.tile(np.concatenate([np.zeros(nx), self._path_lb]), N)
        self._ubg = np.tile(np.concatenate([np.zeros(nx), self._path_ub]), N)
        self._nw = nw
        self._unpack = (N, nx, nu, ns, nstage)
        self.violation_fn = ca.Function(
            "nmpc_violation", [w], [ca.vertcat(T_plant.map(N)(X[:, 1:]), X[8, 1:] * p.P_mean)]
        )
        self._viol = BufferedFunction(self.violation_fn)
        self._inner = BufferedFunction(self._inner_loop())
        self._filter = BufferedFunction(self._plan_filter())
        compile_ = have_compiler() if o["compile"] is None else bool(o["compile"])
        self.compiled = compile_
        if self.mode == "rti":
            self._build_rti(w, par, X, stage_qp, terminal, stage_args, REF, compile_)
        else:
            zn, path, cost = stage_nlp.map(N)(*stage_args)
            rows = ca.vertcat(zn - X[:, 1:], path)  # per stage: dynamics, then path rows
            f = ca.sum2(cost) + terminal(X[:, N], REF[:, N])[2]
            nlp = {"x": w, "p": par, "f": f, "g": ca.vec(rows)}
            ipopt = {
                "print_level": 0,
                "sb": "yes",
                "max_iter": int(o["max_iter"]),
                "tol": 1e-6,
                # exact Hessian of the expanded (SX) NLP: 5-8 iterations per sample;
                # limited-memory needed 200 and more on the same samples
                "hessian_approximation": o["hessian"],
                "warm_start_init_point": "yes",
                "mu_init": 1e-4,
                "warm_start_bound_push": 1e-6,
                "warm_start_mult_bound_push": 1e-6,
            }
            self._nlp = ca.nlpsol(
                "nmpc_nlp",
                "ipopt",
                nlp,
                {"ipopt": ipopt, "expand": True, "print_time": False, "error_on_fail": False},
            )

    def _pressure_guard(self, x, U):
        """Limit the valve voltage so the exact pressure rate keeps ``P`` in bounds:
        ``rate <= alpha (P_max - P)``, ``rate >= alpha (P_min - P)``, alpha = 500 1/s.
        The rate is piecewise linear in U (filling for U > 0, exhausting for U < 0)."""
        m, p = self.model, self.model.params
        q, dq, P = x[:4], x[4:8], x[8]
        r0 = m.pressure_rate(q, dq, P, 0.0)
        fill = ca.fmax((m.pressure_rate(q, dq, P, p.U_max) - r0) / p.U_max, 1e-9)
        exhaust = ca.fmax((r0 - m.pressure_rate(q, dq, P, -p.U_max)) / p.U_max, 1e-9)
        alpha = 500.0

        def voltage_for(rate):  # the U at which the pressure rate equals `rate`
            return ca.if_else(rate >= r0, (rate - r0) / fill, (rate - r0) / exhaust)

        m_P = self.options["pressure_margin"]
        P_lo, P_hi = p.P_min + m_P, p.P_max - m_P
        U = ca.fmin(ca.fmax(U, voltage_for(alpha * (P_lo - P))), voltage_for(alpha * (P_hi - P)))
        return ca.fmin(ca.fmax(U, -p.U_max), p.U_max)

    def _plan_filter(self) -> ca.Function:
        """The safety filter of ``inner="plan"``, every control step.

        - Each pulley follows the plan, ``theta_plan`` at rate ``v``, unless the
          taut-law tension it gives at the measured state leaves
          [f_min + m, f_max - m]; then it gets the angle and rate of the inverse law
          for the nearest bound.
        - The valve gets the plan's voltage, limited by the pressure-rate guard.
        """
        m, p = self.model, self.model.params
        margin = self.options["tension_margin"]
        lo, hi = p.f_min + margin, p.f_max - margin
        x, theta_plan = ca.SX.sym("x", 9), ca.SX.sym("theta_plan", 5)
        v, U_ff, delta = ca.SX.sym("v", 5), ca.SX.sym("U_ff"), ca.SX.sym("delta")
        q, dq = x[:4], x[4:8]
        T_plan = m.tensions_taut(q, dq, theta_plan)
        T = ca.fmin(ca.fmax(T_plan, lo), hi)
        clipped = T != T_plan
        theta = ca.if_else(clipped, m.winch_angles(q, dq, T), theta_plan)
        rate = ca.if_else(clipped, m.winch_rates(q, dq, T), v)
        # look ahead over the control interval delta (q moving at dq, the pulleys at
        # their rate): correct each rate so the tension ends inside the bounds too
        q_end = q + delta * dq
        T_end = m.tensions_taut(q_end, dq, theta + delta * rate)
        dT_dtheta = ca.diag(ca.jacobian(m.tensions_taut(q_end, dq, theta_plan), theta_plan))
        T_end_ok = ca.fmin(ca.fmax(T_end, lo), hi)
        fix = ca.if_else(delta > 0, (T_end_ok - T_end) / (dT_dtheta * ca.fmax(delta, 1e-9)), 0)
        return ca.Function(
            "nmpc_plan_filter",
            [x, theta_plan, v, U_ff, delta],
            [theta, rate + fix, self._pressure_guard(x, U_ff), T],
            ["x", "theta_plan", "v", "U_ff", "delta"],
            ["theta", "dtheta", "U", "T"],
        )

    def _inner_loop(self) -> ca.Function:
        """The 1 ms cascade: winch angles for the planned tensions, valve for the plan.

        - Pulley angles and rates of the inverse cable law for the tensions ``T``
          (already projected on [f_min, f_max]) at the measured state.
        - Valve voltage: the plan's ``U_ff`` plus the eq. 52 loop on the planned
          pressure ``P_plan``, then limited so that the exact pressure rate keeps
          ``P`` inside [P_min, P_max]: ``rate <= alpha (P_max - P)`` and
          ``rate >= alpha (P_min - P)`` with ``alpha = 500 1/s``. The rate is
          piecewise linear in U (filling for U > 0, exhausting for U < 0).
        """
        m, p = self.model, self.model.params
        x, T = ca.SX.sym("x", 9), ca.SX.sym("T", 5)
        U_ff, P_plan = ca.SX.sym("U_ff"), ca.SX.sym("P_plan")
        q, dq, P = x[:4], x[4:8], x[8]
        theta = m.winch_angles(q, dq, T)
        dtheta = m.winch_rates(q, dq, T)
        e = P_plan - P
        U = U_ff + ca.if_else(e <= 0, p.k1 * e, p.k2 * e)
        U = self._pressure_guard(x, U)
        return ca.Function(
            "nmpc_inner",
            [x, T, U_ff, P_plan],
            [theta, dtheta, U],
            ["x", "T", "U_ff", "P_plan"],
            ["theta", "dtheta", "U"],
        )

    def _build_rti(self, w, par, X, stage_qp, terminal, stage_args, REF, compile_) -> None:
        """The QP of one real-time iteration, assembled in one Function, and its solver."""
        o, N = self.options, self.N
        N, nx, nu, ns, nstage = self._unpack
        nv = nu + ns
        out = stage_qp.map(N)(*stage_args)
        zn, A, B, path, C_zu, C_s, Hs, gs = out
        H_N, g_N, _ = terminal(X[:, N], REF[:, N])
        hb = ca.horzsplit(Hs, nstage)
        H = ca.diagcat(*hb, H_N)
        grad = ca.vertcat(ca.vec(gs), g_N)
        # rows of stage k: dynamics A dz_k + B du_k - dz_{k+1}, then its path rows
        eye = ca.MX(ca.DM.eye(nx))
        row_blocks = []
        for k in range(N):
            left = k * nstage
            right = (N - k - 1) * nstage
            Ak, Bk = A[:, k * nx : (k + 1) * nx], B[:, k * nu : (k + 1) * nu]
            dyn = ca.horzcat(Ak, Bk, ca.MX(nx, ns)) if ns else ca.horzcat(Ak, Bk)
            Czu = C_zu[:, k * (nx + nu) : (k + 1) * (nx + nu)]
            pth = ca.horzcat(Czu, C_s[:, k * ns : (k + 1) * ns]) if ns else Czu
            blocks_dyn = [ca.MX(nx, left), dyn, -eye, ca.MX(nx, right)]
            blocks_pth = [ca.MX(12, left), pth, ca.MX(12, nx + right)]
            row_blocks.append(ca.horzcat(*[b for b in blocks_dyn if b.size2() > 0]))
            row_blocks.append(ca.horzcat(*[b for b in blocks_pth if b.size2() > 0]))
        Aqp = ca.vertcat(*row_blocks)
        G = ca.vec(ca.vertcat(zn - X[:, 1:], path))
        data = ca.Function(
            "nmpc_rti_data", [w, par], [H, grad, Aqp, G], ["w", "p"], ["H", "g", "A", "G"]
        )
        self.rti_data = data
        self._H_sp, self._A_sp = H.sparsity(), Aqp.sparsity()
        backend = o["qp_solver"]
        # with HPIPM, the whole step (data and QP) is generated C (below)
        generate = compile_ and backend == "hpipm" and bool(o["generated_step"])
        self._data = compile_function(data) if compile_ and not generate else data
        qp_opts: dict[str, Any] = {"error_on_fail": False}
        if backend == "osqp":
            qp_opts["osqp"] = {
                "verbose": False,
                "eps_abs": 1e-5,
                "eps_rel": 1e-5,
                "max_iter": 4000,
                "polish": False,
            }
            qp_opts.update({"warm_start_primal": True, "warm_start_dual": True})
        elif backend == "qpoases":
            qp_opts.update({"printLevel": "none", "sparse": True})
        elif backend == "qrqp":
            qp_opts.update({"print_iter": False, "print_header": False, "print_info": False})
        elif backend == "hpipm":
            # the OCP structure, stated: stage k holds [z_k, u_k, s_k]; its rows are the
            # dynamics to k + 1, then the path rows of z_{k+1}
            qp_opts.update(
                {
                    "N": N,
                    "nx": [nx] * (N + 1),
                    "nu": [nv] * N + [0],
                    "ng": [12] * N + [0],
                    # RTI needs a good step, not 1e-8 optimality of one linearisation
                    "hpipm": {
                        "iter_max": 30,
                        "mode": "speed",
                        "res_g_max": 1e-5,
                        "res_b_max": 1e-7,
                        "res_d_max": 1e-7,
                        "res_m_max": 1e-6,
                    },
                }
            )
        with quiet_stdout():
            self._qp = ca.conic("nmpc_qp", backend, {"h": self._H_sp, "a": self._A_sp}, qp_opts)
        self._step_fast = None
        self.generated = False
        if generate:
            self._build_generated_step()

    def rti_step_function(self, name: str = "nmpc_rti_step") -> ca.Function:
        """The RTI step as one Function: QP data, then the QP solver.

        ``name(w_lin, p, lbw, ubw, lam_a0, lam_x0) -> (w, lam_a, lam_x)``: from the
        linearisation point ``w_lin`` (stage-wise plan), the parameters
        ``p = [z_0, vec(ref), u_prev]``, the variable bounds and the multipliers of
        the last QP, the new plan and multipliers. Code-generable with HPIPM.
        """
        if self.mode != "rti":
            raise OptionError("rti_step_function needs mode = 'rti'")
        nw, ng = self._nw, len(self._lbg)
        n_par = self.rti_data.nnz_in(1)
        w_lin, par = ca.MX.sym("w_lin", nw), ca.MX.sym("p", n_par)
        lbw, ubw = ca.MX.sym("lbw", nw), ca.MX.sym("ubw", nw)
        lam_a0, lam_x0 = ca.MX.sym("lam_a0", ng), ca.MX.sym("lam_x0", nw)
        H, grad, A, G = self.rti_data(w_lin, par)
        sol = self._qp(
            h=H,
            g=grad,
            a=A,
            lba=ca.DM(self._lbg) - G,
            uba=ca.DM(self._ubg) - G,
            lbx=lbw - w_lin,
            ubx=ubw - w_lin,
            x0=ca.MX.zeros(nw),
            lam_a0=lam_a0,
            lam_x0=lam_x0,
        )
        return ca.Function(
            name,
            [w_lin, par, lbw, ubw, lam_a0, lam_x0],
            [w_lin + sol["x"], sol["lam_a"], sol["lam_x"]],
            ["w_lin", "p", "lbw", "ubw", "lam_a0", "lam_x0"],
            ["w", "lam_a", "lam_x"],
        )

    def _build_generated_step(self) -> None:
        """One generated C function for the RTI step (:meth:`rti_step_function`),
        compiled against the HPIPM and BLASFEO that CasADi ships, with the fix of
        :func:`hpipm_codegen_patch`. The QP's status and iteration count are read
        from the library after each call."""
        step = self.rti_step = self.rti_step_function()
        lib = compile_function(step, patch=hpipm_codegen_patch, link=hpipm_link_args(), load=False)
        self._step_fast = BufferedFunction(ca.external("nmpc_rti_step", str(lib)))
        so = ctypes.CDLL(str(lib))  # the same handle CasADi opened: its status globals
        self._qp_status = ctypes.c_int.in_dll(so, "cpppms_hpipm_status")
        self._qp_iter = ctypes.c_int.in_dll(so, "cpppms_hpipm_iter")
        self.generated = True

    # ------------------------------------------------------------------ run
    def reset(self) -> None:
        """Forget the previous solution and winch state."""
        self._w = None
        self._lam = None
        self._theta = None
        self._u_prev = np.zeros(6)
        self._plan = None  # the running plan (its layout depends on `inner`)
        self._t_last = None
        self.stats: list[NMPCStats] = []

    def _initial_guess(self, t, x, reference) -> np.ndarray:
        """Plan along the reference with the allocation's winch angles."""
        N, nx, nu, ns, nst = self._unpack
        times = t + self.dt * np.arange(N + 1)
        qr, dqr, ddqr = _sample(reference, times)
        w = np.zeros(self._nw)
        thetas = []
        for k in range(N + 1):
            tau = np.array(self.model.inverse_dynamics(qr[k], dqr[k], ddqr[k]).full()).ravel()
            res = self.allocator.solve(qr[k], dqr[k], tau)
            thetas.append(res.theta)
            zk = np.concatenate([qr[k], dqr[k], [res.pressure], res.theta]) / self._scale
            w[k * nst : k * nst + nx] = zk
        for k in range(N):
            w[k * nst + nx : k * nst + nx + 5] = (thetas[k + 1] - thetas[k]) / self.dt
        return w

    def step(self, t: float, x, reference) -> ControlCommand:
        """Command at ``t`` from the measured plant state ``x`` (9,).

        ``inner="plan"``: re-solve every ``dt``; at every call, the plan's winch
        trajectory ``theta_k + v_k (t - t_k)`` and valve voltage, through the safety
        filter of :meth:`_plan_filter`.
        ``inner="none"``: one NMPC sample (the simulator holds it with its rate).
        ``inner="tension"``: re-solve every ``dt``; at every call, the pulley angles
        that give the planned tension (interpolated between the plan's stages 0 and 1)
        at the measured state, by the inverse cable law, and their rate.
        """
        if self.options["inner"] == "none":
            return self._solve_step(t, x, reference)
        if self.options["inner"] == "plan":
            return self._step_plan(t, x, reference)
        x = self.model.check_x(x)
        t0 = time.perf_counter()
        if self._plan is None or t >= self._plan[0] + self.dt - 1e-9:
            cmd = self._solve_step(t, x, reference)
            N, nx, nu, ns, nst = self._unpack
            T0 = np.array(self._tension(self._w[:nx]).full()).ravel()
            self._plan = (
                t,
                T0,
                cmd.tensions,
                cmd.U,
                float(x[8]),
                cmd.pressure_ref,
                cmd.status,
                cmd.solve_time,
            )
        t_k, T0, T1, U0, P0, P1, status, solve_time = self._plan
        frac = min(max((t - t_k) / self.dt, 0.0), 1.0)
        # the plan's tensions, projected on the bounds: the plant's tensions stay within
        # them up to the inner loop's own error even where a plan overshoots them
        p = self.model.params
        margin = self.options["tension_margin"]
        T_cmd = np.clip(T0 + frac * (T1 - T0), p.f_min + margin, p.f_max - margin)
        P_plan = float(np.clip(P0 + frac * (P1 - P0), p.P_min, p.P_max))
        theta, dtheta, U = self._inner(x, T_cmd, U0, P_plan)
        U = float(U[0])
        self._theta = theta  # the winch state the next solve starts from
        return ControlCommand(
            theta,
            dtheta,
            U,
            np.full(4, np.nan),
            P1,
            T_cmd,
            status,
            solve_time if frac == 0.0 else time.perf_counter() - t0,
            {"solved": np.array([1.0 if frac == 0.0 else 0.0])},
        )

    def _step_plan(self, t: float, x, reference) -> ControlCommand:
        x = self.model.check_x(x)
        t0 = time.perf_counter()
        if self._plan is None or t >= self._plan[0] + self.dt - 1e-9:
            if self._plan is not None:  # the winch state now, from the running plan
                t_k, theta_k, v_k, U_k = self._plan[:4]
                self._theta = self._filter(x, theta_k + v_k * (t - t_k), v_k, U_k, 0.0)[0]
            cmd = self._solve_step(t, x, reference)
            self._plan = (t, cmd.theta, cmd.dtheta, cmd.U, cmd.pressure_ref, cmd.status)
            self._plan_cmd = cmd
        t_k, theta_k, v_k, U_k, P_ref, status = self._plan
        # the control interval, from the calls (the first interval: none assumed)
        delta = t - self._t_last if self._t_last is not None and t > self._t_last else 0.0
        self._t_last = t
        theta, dtheta, U, T = self._filter(x, theta_k + v_k * (t - t_k), v_k, U_k, delta)
        solved = t == t_k
        return ControlCommand(
            theta,
            dtheta,
            float(U[0]),
            np.full(4, np.nan),
            P_ref,
            T,
            status,
            self._plan_cmd.solve_time if solved else time.perf_counter() - t0,
            {"solved": np.array([1.0 if solved else 0.0])},
        )

    def _solve_step(self, t: float, x, reference) -> ControlCommand:
        """One NMPC sample at ``t`` from the measured plant state ``x`` (9,)."""
        t0 = time.perf_counter()
        x = self.model.check_x(x)
        N, nx, nu, ns, nst = self._unpack
        if self._theta is None:
            _, _, ddq_r = _sample(reference, np.array([t]))
            tau = np.array(self.model.inverse_dynamics(x[:4], x[4:8], ddq_r[0]).full()).ravel()
            self._theta = self.allocator.solve(x[:4], x[4:8], tau).theta
        z0 = np.concatenate([x, self._theta]) / self._scale
        times = t + self.dt * np.arange(N + 1)
        qr, dqr, _ = _sample(reference, times)
        ref = np.vstack([qr.T, dqr.T])
        par = np.concatenate([z0, ref.ravel(order="F"), self._u_prev])
        if self._w is not None:
            w_lin = _shift(self._w, N, nst)
        elif self.options["initial_guess"] == "reference":
            w_lin = self._initial_guess(t, x, reference)
        else:  # "state": the measured state held over the horizon, zero inputs
            w_lin = np.zeros(self._nw)
            for k in range(N + 1):
                w_lin[k * nst : k * nst + nx] = z0
        w_lin[:nx] = z0
        lbw, ubw = self._lbw.copy(), self._ubw.copy()
        lbw[:nx] = ubw[:nx] = z0  # the initial state is fixed by its bounds
        if self.mode == "rti":
            w_new, iters, status = self._rti(w_lin, par, lbw, ubw)
        else:
            w_new, iters, status = self._ipopt(w_lin, par, lbw, ubw)
        self._w = w_new
        u0 = w_new[nx : nx + nu]
        theta, dtheta, U = self._theta.copy(), u0[:5].copy(), float(u0[5])
        self._theta = self._theta + dtheta * self.dt  # the winch state at the next sample
        if self.options["inner"] == "tension":
            self._theta = theta  # the cascade's inner loop sets the winch state
        self._u_prev = u0.copy()
        pred = self._viol(w_new)[0].reshape(N, 6)  # T (N), P (Pa) per stage
        p = self.model.params
        T_pred, P_pred = pred[:, :5], pred[:, 5]
        viol_T = max(0.0, float(np.max(p.f_min - T_pred)), float(np.max(T_pred - p.f_max)))
        viol_P = max(0.0, float(np.max(p.P_min - P_pred)), float(np.max(P_pred - p.P_max)))
        elapsed = time.perf_counter() - t0
        self.stats.append(NMPCStats(elapsed, iters, status, viol_T, viol_P))
        # an RTI step is usable even when its QP stopped at the iteration limit (the
        # status is kept in self.stats); only a non-finite step counts as failed
        ok = bool(np.all(np.isfinite(w_new))) and status not in ("qp_failed",)
        return ControlCommand(
            theta,
            dtheta,
            U,
            np.full(4, np.nan),
            float(np.clip(w_new[nst + 8] * self._scale[8], p.P_min, p.P_max)),
            np.array(self._tension(w_new[nst : nst + nx]).full()).ravel(),
            AllocationStatus.OPTIMAL if ok else AllocationStatus.SOLVER_FAILED,
            elapsed,
            {
                "iterations": np.array([iters]),
                "tension_violation": np.array([viol_T]),
                "pressure_violation": np.array([viol_P]),
            },
        )

    def _rti(self, w_lin, par, lbw, ubw):
        if self._step_fast is not None:  # generated C: data and HPIPM in one call
            lam_a, lam_x = self._lam if self._lam else (0.0, 0.0)
            w_new, lam_a, lam_x = self._step_fast(w_lin, par, lbw, ubw, lam_a, lam_x)
            code, iters = self._qp_status.value, self._qp_iter.value
            if not np.all(np.isfinite(w_new)):
                return w_lin, max(iters, 0), "qp_failed"
            self._lam = (lam_a, lam_x)
            return w_new, max(iters, 1), _HPIPM_STATUS.get(code, f"hpipm status {code}")
        # H and A stay CasADi matrices from the data Function to the QP solver: building
        # them from numpy would cost about 50 ns per nonzero
        H, grad, A, G = self._data(w_lin, par)
        Gv = np.array(G.full()).ravel()
        lam_a, lam_x = self._lam if self._lam else (0.0, 0.0)
        sol = self._qp(
            h=H,
            g=grad,
            a=A,
            lba=self._lbg - Gv,
            uba=self._ubg - Gv,
            lbx=lbw - w_lin,
            ubx=ubw - w_lin,
            x0=0.0,
            lam_a0=lam_a,
            lam_x0=lam_x,
        )
        st = self._qp.stats()
        dw = np.array(sol["x"].full()).ravel()
        if not np.all(np.isfinite(dw)):
            return w_lin, 0, "qp_failed"
        self._lam = (sol["lam_a"], sol["lam_x"])
        iters = int(st.get("iter_count", 0) or 0)
        code = st.get("return_status", "qp_failed")
        if st.get("success", False):
            status = "optimal"
        elif self.options["qp_solver"] == "hpipm":
            status = _HPIPM_STATUS.get(code, f"hpipm status {code}")
        else:
            status = str(code)
        return w_lin + dw, max(iters, 1), status

    def _ipopt(self, w_lin, par, lbw, ubw):
        args = dict(x0=w_lin, p=par, lbx=lbw, ubx=ubw, lbg=self._lbg, ubg=self._ubg)
        if self._lam is not None:
            args.update(lam_g0=self._lam[0], lam_x0=self._lam[1])
        sol = self._nlp(**args)
        st = self._nlp.stats()
        self._lam = (sol["lam_g"], sol["lam_x"])
        return (
            np.array(sol["x"].full()).ravel(),
            int(st.get("iter_count", 0)),
            str(st.get("return_status", "")),
        )

    def describe(self) -> dict[str, Any]:
        o = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.options.items()}
        return {"controller": "nmpc", **o}


def prediction_error(
    model: CpppmsModel, substeps: int, *, samples: int = 5, seed: int = 3, dt: float = 0.01
) -> float:
    """Largest taut-law tension error (N) of one prediction stage against CVODES.

    ``samples`` states near the nod reference (the allocation's winch angles) and
    random inputs (winch rates, valve voltage); CVODES integrates the same smoothed
    model with the winch angles ramped (rtol 1e-10), independently of the W-method
    of :class:`NMPCController`.
    """
    z, u = ca.SX.sym("z", 14), ca.SX.sym("u", 6)
    rhs = ca.vertcat(model.ode_smooth(z[:9], ca.vertcat(z[9:], u[5])), u[:5])
    exact = ca.integrator(
        "exact", "cvodes", {"x": z, "p": u, "ode": rhs}, 0.0, dt, {"abstol": 1e-12, "reltol": 1e-10}
    )
    ctrl = NMPCController(model, horizon=2, dt=dt, substeps=substeps, compile=False)
    nod = make_reference("nod", amplitude=0.2, period=4.0)
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(samples):
        noise = rng.normal(scale=0.05, size=(3, 4)) * [1, 1, 1, 0.1]
        q, dq, ddq = (v + e for v, e in zip(nod(rng.uniform(0, 4)), noise))
        tau = np.array(model.inverse_dynamics(q, dq, ddq).full()).ravel()
        res = ctrl.allocator.solve(q, dq, tau)
        x0 = np.concatenate([q, dq, [res.pressure], res.theta])
        u0 = np.r_[rng.normal(scale=0.5, size=5), rng.uniform(-2, 2)]
        xf = np.array(exact(x0=x0, p=u0)["xf"].full()).ravel()
        pred = np.array(ctrl.step_map(x0 / ctrl._scale, u0).full()).ravel() * ctrl._scale
        T_exact, T_pred = (
            np.array(model.tensions_taut(v[:4], v[4:8], v[9:]).full()).ravel() for v in (xf, pred)
        )
        worst = max(worst, float(np.max(np.abs(T_pred - T_exact))))
    return worst


# HPIPM's return codes (hpipm_common.h)
_HPIPM_STATUS = {0: "optimal", 1: "max_iter", 2: "min_step", 3: "nan"}

# the fields of struct d_ocp_qp_ipm_arg that CasADi's generated code sets
_HPIPM_ARG_FIELDS = (
    "mu0 alpha_min res_g_max res_b_max res_d_max res_m_max reg_prim lam_min t_min tau_min "
    "iter_max stat_max pred_corr cond_pred_corr itref_pred_max itref_corr_max warm_start "
    "square_root_alg lq_fact abs_form comp_dual_sol_eq comp_res_exit comp_res_pred "
    "split_step var_init_scheme t_lam_min"
).split()


def hpipm_codegen_patch(source: str, symbol: str = "cpppms_hpipm") -> str:
    """Fix CasADi 3.8.2's generated HPIPM call, and expose its status.

    The generated code copies a partly initialised options struct over HPIPM's
    (``memcpy``): ``dual_gap_max``, ``lam0_min``, ``t0_min``, ``t0_init`` and
    ``update_fact_exit`` are left undefined, and the IPM then runs to its iteration
    limit (30 iterations, status 1, where the CasADi plugin needs 7 on the same QP).
    The patch sets HPIPM's defaults for the mode first and copies only the fields
    CasADi sets. It also stores the QP's status and iteration count in the globals
    ``<symbol>_status`` and ``<symbol>_iter`` instead of failing the call, so an RTI
    step stopped at the iteration limit is still returned.
    """
    memcpy = "    memcpy(&myarg, &p->hpipm_options, sizeof(struct d_ocp_qp_ipm_arg));"
    fail = "  if (d.return_status!=0) {\n    return -1;\n  }"
    if source.count(memcpy) != 1 or source.count(fail) != 1:
        raise RuntimeError(
            "CasADi's generated HPIPM code is not the one this patch was written for "
            f"(CasADi {ca.__version__}); use compile=False or another qp_solver"
        )
    fix = "    d_ocp_qp_ipm_arg_set_default((enum hpipm_mode) p->hpipm_options.mode, &myarg);\n"
    fix += "".join(f"    myarg.{f} = p->hpipm_options.{f};\n" for f in _HPIPM_ARG_FIELDS)
    source = source.replace(memcpy, fix.rstrip("\n"))
    source = source.replace(
        fail, f"  {symbol}_status = d.return_status;\n  {symbol}_iter = d.iter_count;"
    )
    return f"int {symbol}_status = -1;\nint {symbol}_iter = 0;\n" + source


def hpipm_link_args() -> tuple[str, ...]:
    """Compiler arguments for the HPIPM and BLASFEO libraries shipped with CasADi."""
    root = os.path.dirname(ca.__file__)
    return (f"-I{root}/include", f"-L{root}", "-lhpipm", "-lblasfeo", f"-Wl,-rpath,{root}")


def _sample(reference, times):
    if isinstance(reference, Reference):
        return reference.sample(times)
    q, dq, ddq = (np.asarray(v, dtype=float) for v in reference)
    n = len(times)
    return np.tile(q, (n, 1)), np.tile(dq, (n, 1)), np.tile(ddq, (n, 1))


def _shift(w, N, nst):
    """Shift the stage-wise plan by one stage (the last stage repeated)."""
    w = w.copy()
    nx = len(w) - N * nst
    stages = w[: N * nst].reshape(N, nst)
    last_z = w[N * nst :].copy()
    stages[:-1] = stages[1:].copy()
    stages[-1, :nx] = last_z
    w[: N * nst] = stages.ravel()
    return w
