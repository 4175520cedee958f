"""Nonlinear MPC with tension and pressure bounds (issue 6).

Formulation (docs/nmpc.md):

- Augmented state ``xa = [q, dq, P, theta]`` (14): the winch angles are integrated
  states with rate inputs, so the planned winch trajectory between samples is
  ``theta(t) = theta_k + v_k (t - t_k)``, exactly the rate feed-forward hold the
  simulator applies. Input ``u = [v (5, rad/s), U_p (V)]``.
- Prediction: the smoothed plant model (``CpppmsModel.ode_smooth``) with the
  implicit midpoint rule (one-stage Gauss-Legendre collocation), imposed as a
  multiple-shooting equality per stage:
  ``xa_{k+1} = xa_k + h F((xa_k + xa_{k+1}) / 2, u_k)``. The rule is A-stable: the
  stiff cable modes (~286 rad/s, ``|lambda| h`` = 2.9 at h = 10 ms, beyond explicit
  RK4's stability limit of 2.8) stay bounded at any step.
- Cost (least squares, Gauss-Newton): tracking of q and dq, tensions near the mean
  force and the pressure near the mean pressure (the allocation's redundancy
  resolution), effort (v, U_p) and smoothness (changes of u).
- Constraints at every stage: ``f_min <= T_i <= f_max`` (smoothed law), ``P_min <= P
  <= P_max``, ``|U_p| <= U_max``, ``|v_i| <= v_max``. ``soft=True`` (default) relaxes
  the tension and pressure bounds by slacks with a heavy quadratic penalty, so the
  solver never reports infeasible in closed loop.

Modes: ``"ipopt"`` solves the NLP to convergence each step, warm-started from the
shifted solution. ``"rti"`` is a real-time iteration: one Gauss-Newton QP per step
at the shifted solution, with the QP data from one compiled CasADi Function and a
sparse QP backend (``qp_solver``, default OSQP), warm-started by shifting.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal, get_args

import casadi as ca
import numpy as np

from cpppms_ocp.allocation import AllocationStatus, Allocator
from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler, quiet_stdout
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.references import Reference

from .controllers import ControlCommand

__all__ = ["NMPCController", "NMPCStats"]

Mode = Literal["rti", "ipopt"]
QPSolver = Literal["osqp", "qpoases", "hpipm", "qrqp"]

_DEFAULTS: dict[str, Any] = {
    "horizon": 20,
    "dt": 0.01,
    "mode": "rti",
    "qp_solver": "hpipm",
    "soft": True,
    "w_q": (100.0, 100.0, 100.0, 100.0),  # 1 / (10 mrad), 1 / (10 mm)
    "w_dq": (5.0, 5.0, 5.0, 5.0),
    "w_terminal": 3.0,  # multiplies the tracking weights at the last stage
    "w_tension": 0.3,  # on (T - f_mean) / f_mean
    "w_pressure": 0.3,  # on (P - P_mean) / P_mean
    "w_v": 0.02,  # on v (rad/s)
    "w_U": 0.05,  # on U_p / U_max
    "w_dv": 0.05,  # on changes of v between stages (rad/s)
    "w_slack": 1e6,  # on the bound slacks (N / f_mean, Pa / P_mean): bounds win over tracking
    "v_max": 30.0,  # rad/s
    "max_iter": 50,  # ipopt
    "compile": None,
    "inner": "tension",  # "tension": 1 ms inverse-law loop on the plan; "none": open loop
}


@dataclass
class NMPCStats:
    """Per-step solver report."""

    solve_time: float
    iterations: int
    status: str
    violation: float  # largest bound violation of the predicted plan (N or Pa)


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
    qp_solver : {"osqp", "qpoases", "hpipm", "qrqp"}
        QP backend of the RTI mode.
    soft : bool
        Slack-penalised tension and pressure bounds.
    w_* : weights of the cost terms (see ``_DEFAULTS`` in the source for units).
    v_max : float
        Winch rate limit (rad/s).
    max_iter : int
        IPOPT iteration limit.
    compile : bool or None
        Compile the RTI data Function with the system C compiler.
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
        if o["inner"] not in ("tension", "none"):
            raise OptionError(f"inner = {o['inner']!r} is not valid; valid: tension, none")
        if o["mode"] not in get_args(Mode):
            raise OptionError(f"mode = {o['mode']!r} is not valid; valid modes: rti, ipopt")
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
            "v_max",
        ):
            if not (isinstance(o[key], (int, float)) and o[key] > 0):
                raise OptionError(f"{key} = {o[key]!r} must be > 0")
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
    def _build(self) -> None:
        m, p, o, N, h = self.model, self.model.params, self.options, self.N, self.dt
        nx, nu = 14, 6
        ns = 6 if o["soft"] else 0  # slacks per stage: 5 tensions + pressure
        scale = np.ones(nx)
        scale[8] = p.P_mean  # scaled augmented state z = [q, dq, P / P_mean, theta]
        self._scale = scale
        Dz = ca.DM(scale)
        z, u = ca.SX.sym("z", nx), ca.SX.sym("u", nu)
        xa = Dz * z
        x, theta = xa[:9], xa[9:]
        Fz = ca.vertcat(m.ode_smooth(x, ca.vertcat(theta, u[5])), u[:5]) / Dz
        Jz = ca.jacobian(Fz, z)
        Minv = ca.SX.sym("Minv", nx, nx)
        # linearly implicit trapezoidal rule: z+ = z + h (I - h/2 J)^-1 F (A-stable)
        phi_held = ca.Function("phi_held", [z, u, Minv], [z + h * Minv @ Fz])
        minv = ca.Function("minv", [z, u], [ca.inv(ca.DM.eye(nx) - 0.5 * h * Jz)])
        phi = ca.Function("phi", [z, u], [phi_held(z, u, minv(z, u))])
        self.step_map = phi
        T = m.tensions_smooth(xa[:4], xa[4:8], theta)
        T_hat = T / p.f_mean
        self._tension = ca.Function("T", [z], [T])
        sk = ca.SX.sym("s", max(ns, 1))
        sl = sk if ns else ca.DM.zeros(6)
        path = ca.Function(
            "path",
            [z, sk],
            [ca.vertcat(T_hat + sl[:5], T_hat - sl[:5], z[8] + sl[5], z[8] - sl[5])],
        )
        ref, wt = ca.SX.sym("ref", 8), ca.SX.sym("wt")
        res = [
            wt * ca.DM(o["w_q"]) * (z[:4] - ref[:4]),
            wt * ca.DM(o["w_dq"]) * (z[4:8] - ref[4:8]),
            o["w_tension"] * (T_hat - 1.0),
            o["w_pressure"] * (z[8] - 1.0),
        ]
        if ns:
            res.append(np.sqrt(o["w_slack"]) * sk)
        stage_res = ca.Function("stage_res", [z, ref, wt, sk], [ca.vertcat(*res)])
        term_res = ca.Function("term_res", [z, ref, wt], [ca.vertcat(*res[:4])])
        up = ca.SX.sym("up", nu)
        input_res = ca.Function(
            "input_res", [u], [ca.vertcat(o["w_v"] * u[:5], o["w_U"] * u[5] / p.U_max)]
        )
        first_res = ca.Function("first_res", [u, up], [o["w_dv"] * (u[:5] - up[:5])])

        # stage-wise variables: [z_0, u_0, s_0, z_1, u_1, s_1, ..., z_N]
        nstage = nx + nu + ns
        w = ca.MX.sym("w", N * nstage + nx)
        stages = ca.reshape(w[: N * nstage], nstage, N)
        X = ca.horzcat(stages[:nx, :], w[N * nstage :])
        U = stages[nx : nx + nu, :]
        S = stages[nx + nu :, :] if ns else None
        x0 = ca.MX.sym("x0", nx)
        REF = ca.MX.sym("ref", 8, N + 1)
        u_prev = ca.MX.sym("u_prev", nu)
        MINV = ca.MX.sym("Minv", nx, nx * N)
        par = ca.vertcat(x0, ca.vec(REF), u_prev)

        def constraints(next_states):
            Sarg = S if ns else ca.MX.zeros(1, N)
            P = path.map(N)(X[:, :N], Sarg)
            rows, lb, ub = [], [], []
            fmin, fmax = p.f_min / p.f_mean, p.f_max / p.f_mean
            Pmin, Pmax = p.P_min / p.P_mean, p.P_max / p.P_mean
            for k in range(N):  # per stage: dynamics to k + 1, then the stage's path rows
                rows.append(next_states[:, k] - X[:, k + 1])
                lb += [0.0] * nx
                ub += [0.0] * nx
                if k > 0:  # x_0 is measured: no path constraint at stage 0
                    rows.append(P[:, k])
                    lb += [fmin] * 5 + [-np.inf] * 5 + [Pmin, -np.inf]
                    ub += [np.inf] * 5 + [fmax] * 5 + [np.inf, Pmax]
            return ca.vertcat(*rows), np.array(lb), np.array(ub)

        wts = ca.DM.ones(1, N)
        R = [
            stage_res.map(N)(X[:, :N], REF[:, :N], wts, S if ns else ca.MX.zeros(1, N))[:, 1:],
            input_res.map(N)(U),
            first_res(U[:, 0], u_prev),
            term_res(X[:, N], REF[:, N], o["w_terminal"]),
        ]
        R = ca.vertcat(*[ca.vec(r) for r in R])
        lbw, ubw = -np.inf * np.ones(int(w.numel())), np.inf * np.ones(int(w.numel()))
        for k in range(N):
            i = k * nstage + nx
            lbw[i : i + 5], ubw[i : i + 5] = -o["v_max"], o["v_max"]
            lbw[i + 5], ubw[i + 5] = -p.U_max, p.U_max
            if ns:
                lbw[i + nu : i + nu + ns] = 0.0
        self._lbw, self._ubw = lbw, ubw
        self._nw = int(w.numel())
        self._unpack = (N, nx, nu, ns, nstage)
        Tmap = self._tension.map(N)(X[:, 1:])
        self.violation_fn = ca.Function(
            "nmpc_violation", [w], [ca.vertcat(Tmap, X[8, 1:] * p.P_mean)]
        )
        self._viol = BufferedFunction(self.violation_fn)
        compile_ = have_compiler() if o["compile"] is None else bool(o["compile"])
        self.compiled = compile_
        if self.mode == "rti":
            G, self._lbg, self._ubg = constraints(phi_held.map(N)(X[:, :N], U, MINV))
            J_g = ca.jacobian(G, w)
            J_r = ca.jacobian(R, w)
            H = J_r.T @ J_r
            grad = J_r.T @ R
            inner = ca.Function("inner", [w, par, MINV], [H, grad, J_g, G])
            outs = inner(w, par, minv.map(N)(X[:, :N], U))
            data = ca.Function("nmpc_rti_data", [w, par], outs, ["w", "p"], ["H", "g", "A", "G"])
            self.rti_data = data
            self._data = compile_function(data, flags=("-O1",)) if compile_ else data
            self._H_sp, self._A_sp = H.sparsity(), J_g.sparsity()
            backend = o["qp_solver"]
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
                # dynamics to k + 1, then the path constraints of stage k (none at k = 0)
                qp_opts.update(
                    {
                        "N": N,
                        "nx": [nx] * (N + 1),
                        "nu": [nu + ns] * N + [0],
                        "ng": [0] + [12] * (N - 1) + [0],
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
        else:
            G, self._lbg, self._ubg = constraints(phi.map(N)(X[:, :N], U))
            nlp = {"x": w, "p": par, "f": 0.5 * ca.dot(R, R), "g": G}
            ipopt = {
                "print_level": 0,
                "sb": "yes",
                "max_iter": int(o["max_iter"]),
                "tol": 1e-6,
                "hessian_approximation": "limited-memory",
                "warm_start_init_point": "yes",
                "mu_init": 1e-4,
                "warm_start_bound_push": 1e-6,
                "warm_start_mult_bound_push": 1e-6,
            }
            self._nlp = ca.nlpsol(
                "nmpc_nlp",
                "ipopt",
                nlp,
                {"ipopt": ipopt, "print_time": False, "error_on_fail": False},
            )
        self._x0_index = np.arange(nx)

    # ------------------------------------------------------------------ run
    def reset(self) -> None:
        """Forget the previous solution and winch state."""
        self._w = None
        self._lam = None
        self._theta = None
        self._u_prev = np.zeros(6)
        self._plan = None  # (t_k, T_0, T_1, U_0, P_1, status)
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

        ``inner="none"``: one NMPC sample (the simulator holds it with its rate).
        ``inner="tension"``: re-solve every ``dt``; at every call, the pulley angles
        that give the planned tension (interpolated between the plan's stages 0 and 1)
        at the measured state, by the inverse cable law, and their rate.
        """
        if self.options["inner"] == "none":
            return self._solve_step(t, x, reference)
        x = self.model.check_x(x)
        t0 = time.perf_counter()
        if self._plan is None or t >= self._plan[0] + self.dt - 1e-9:
            cmd = self._solve_step(t, x, reference)
            N, nx, nu, ns, nst = self._unpack
            T0 = np.array(self._tension(self._w[:nx]).full()).ravel()
            self._plan = (t, T0, cmd.tensions, cmd.U, cmd.pressure_ref, cmd.status, cmd.solve_time)
        t_k, T0, T1, U, P1, status, solve_time = self._plan
        frac = min(max((t - t_k) / self.dt, 0.0), 1.0)
        T_cmd = T0 + frac * (T1 - T0)
        q, dq = x[:4], x[4:8]
        theta = np.array(self.model.winch_angles(q, dq, T_cmd).full()).ravel()
        dtheta = np.array(self.model.winch_rates(q, dq, T_cmd).full()).ravel()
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
        w_lin = self._initial_guess(t, x, reference) if self._w is None else _shift(self._w, N, nst)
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
        viol = max(
            0.0,
            float(np.max(p.f_min - pred[:, :5])),
            float(np.max(pred[:, :5] - p.f_max)),
            float(np.max(p.P_min - pred[:, 5])),
            float(np.max(pred[:, 5] - p.P_max)),
        )
        elapsed = time.perf_counter() - t0
        self.stats.append(NMPCStats(elapsed, iters, status, viol))
        # an RTI step is usable even when its QP stopped at the iteration limit (the
        # status is kept in self.stats); only a non-finite step counts as failed
        ok = bool(np.all(np.isfinite(w_new))) and status not in ("qp_failed",)
        return ControlCommand(
            theta,
            dtheta,
            U,
            np.full(4, np.nan),
            float(w_new[nst + 8] * self._scale[8]),
            pred[0, :5],
            AllocationStatus.OPTIMAL if ok else AllocationStatus.SOLVER_FAILED,
            elapsed,
            {"iterations": np.array([iters]), "violation": np.array([viol])},
        )

    def _rti(self, w_lin, par, lbw, ubw):
        H, grad, A, G = self._data(w_lin, par)
        Gv = np.array(G.full()).ravel()
        sol = self._qp(
            h=H,
            g=grad,
            a=A,
            lba=self._lbg - Gv,
            uba=self._ubg - Gv,
            lbx=lbw - w_lin,
            ubx=ubw - w_lin,
            x0=0.0,
            lam_a0=self._lam[0] if self._lam else 0.0,
            lam_x0=self._lam[1] if self._lam else 0.0,
        )
        st = self._qp.stats()
        dw = np.array(sol["x"].full()).ravel()
        if not np.all(np.isfinite(dw)):
            return w_lin, 0, "qp_failed"
        self._lam = (sol["lam_a"], sol["lam_x"])
        iters = int(st.get("iter_count", 0) or 0)
        status = (
            "optimal" if st.get("success", False) else str(st.get("return_status", "qp_failed"))
        )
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


def export_nmpc(out, *, model=None, options=None, prefix=None):
    """C export of the NMPC RTI step: not available (see docs/nmpc.md)."""
    raise OptionError(
        "the NMPC C export is not available: the RTI data Function is code-generable "
        "(cpppms-ocp already compiles it), but its QP solver, HPIPM through casadi.conic, "
        "was not verified for CasADi code generation, and qrqp (which is) returned wrong "
        "answers on this project's QPs; export smc or pd instead"
    )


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
