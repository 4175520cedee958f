"""The trajectory OCP on the full smooth model, separate from its solver
(docs/trajectory.md).

- State ``x = [z, T]`` (15): ``z = [q, dq, P / P_mean, theta]`` (14) as the NMPC's
  (winch angles integrated from rate inputs), and the duration ``T`` (s) as a
  constant state, so a free end time keeps the stage structure (``T_{k+1} = T_k``).
- Input ``u = [v (5, rad/s), U_p (V)]``, held over each interval; with collocation
  the stage's input also holds the states at its ``d`` collocation points.
- Dynamics: ``dz/dt = [CpppmsModel.ode_smooth(x, [theta, U_p]) (scaled), v]``, over
  an interval of ``h = T / N``: Gauss-Legendre collocation of degree ``d`` (default)
  or ``substeps`` explicit RK4 steps.
- Boundary conditions: at rest at both ends: ``q = q_start`` (``q_target``),
  ``dq = 0`` and ``ddq = 0`` (the forces balanced; the tensions and the pressure
  of that equilibrium are free).
- Path constraints at every node and collocation point: the taut-cable tensions in
  ``[f_min + m, f_max - m]``, the pressure in ``[P_min + m, P_max - m]``, the pose in
  the workspace box and the muscle's valid range, the rates; ``|v_i| <= v_max``,
  ``|U_p| <= U_max`` on the inputs.
- Objectives: minimum time, effort, jerk, a weighted mix, plus a user's stage cost.

Transcription: stage-wise ``w = [x_0, u_0, x_1, u_1, ..., x_N]``; the rows of stage k
are its gap ``x_{k+1} - F(x_k, u_k)`` first (the form fatrop's structure detection
needs), then its own rows; parameters ``p = [q_start (4), q_target (4), T_fixed]``.
The same NLP goes to IPOPT and to fatrop (:class:`~mpc.trajectory.TrajectorySolver`).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import casadi as ca
import numpy as np

from cpppms_ocp.compiled import compile_function
from cpppms_ocp.errors import ModelInputError, OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import checked_keywords

from .options import TrajectoryOptions

__all__ = ["PATHS", "TrajectoryOcp", "min_jerk_profile"]

#: how the pose may move between the ends: freely, or pinned to the quintic
#: minimum-jerk step (the classical reference, for comparisons)
PATHS = ("free", "min-jerk")
#: weight of the pose's distance from the minimum-jerk step (path "min-jerk"; 1/(rad^2 s))
PIN_WEIGHT = 1e8
#: The tension rows hold ``T / TENSION_ROW_SCALE`` (N) and the rest rows
#: ``ddq / ACCELERATION_ROW_SCALE`` (rad/s^2, m/s^2): their Jacobians' largest entries
#: (about 2.4e4 and 1.1e5 unscaled) come to a few hundred, as the collocation rows'.
#: fatrop, which scales nothing itself, converges in about half the iterations with
#: them; IPOPT scales rows its own way (docs/trajectory.md).
TENSION_ROW_SCALE = 100.0
ACCELERATION_ROW_SCALE = 1000.0


def min_jerk_profile(s):
    """The quintic minimum-jerk transition ``10 s^3 - 15 s^4 + 6 s^5`` (0 -> 1 at
    rest, zero acceleration at both ends).

    Parameters
    ----------
    s : float, array or casadi expression
        Normalised time ``t / T`` in [0, 1].
    """
    return s**3 * (10 - 15 * s + 6 * s**2)


class TrajectoryOcp:
    """Stage functions, transcription, bounds and layout of a trajectory OCP.

    Parameters
    ----------
    model : CpppmsModel
        The model (its smooth ODE and parameters).
    options : TrajectoryOptions, optional
        Intervals, objective, integrator, margins and limits.
    stage_cost : callable, optional
        ``stage_cost(s) -> casadi.SX`` (scalar), integrated over time: ``s`` is a
        dict of SX symbols ``q, dq, ddq`` (4), ``P`` (Pa), ``theta``, ``v`` (5),
        ``U`` (V), ``T`` (5, the taut-law tensions, N) and ``duration`` (s).
    path : {"free", "min-jerk"}
        ``"min-jerk"`` pulls the pose at every node onto the quintic minimum-jerk
        step from start to target over the duration (weight :data:`PIN_WEIGHT`, far
        above the effort's): whether the step can be followed within every bound
        for a given duration (:func:`~mpc.trajectory.shortest_min_jerk`).

    Attributes
    ----------
    N, nx, nu, nz, nstage, nw, n_par : int
        Intervals, state (15), stage input, model state (14), variables per stage,
        all variables, parameters (9).
    scale : ndarray (14,)
        ``[q, dq, P, theta] = scale * z``.
    stage0, stage, terminal : casadi.Function
        ``(x, u, p, tau) -> (x_next, rows, cost)`` of the first and the other
        stages (``tau = [k / N, 1 / N]``: they do not depend on N), ``(x, p) -> rows``
        of the last node.
    dynamics : casadi.Function
        ``(z, u) -> dz/dt`` (scaled, u the 6 physical inputs).
    acceleration, tension : casadi.Function
        ``z -> ddq`` (rad/s^2, m/s^2) and ``z -> T`` (N, taut law) at a state.
    lbw, ubw, lbg, ubg : ndarray
        Variable and row bounds; ``equality`` flags the equality rows.
    row_scale : ndarray
        A row's value in its units is ``row_scale`` times the NLP's (the tension
        rows hold ``T / TENSION_ROW_SCALE``, the rest accelerations
        ``ddq / ACCELERATION_ROW_SCALE``; every other row 1).
    """

    @checked_keywords
    def __init__(
        self,
        model: CpppmsModel,
        options: TrajectoryOptions | None = None,
        *,
        stage_cost: Callable[[dict], ca.SX] | None = None,
        path: str = "free",
    ):
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        options = TrajectoryOptions() if options is None else options
        if not isinstance(options, TrajectoryOptions):
            raise TypeError(f"options must be TrajectoryOptions, got {type(options).__name__}")
        if path not in PATHS:
            raise OptionError(f"path = {path!r} is not valid; valid paths: {', '.join(PATHS)}")
        if options.objective in ("effort", "jerk") and options.duration is None:
            raise OptionError(
                f"objective = {options.objective!r} needs a fixed duration (s); "
                "set duration, or use objective 'time' or 'mix'"
            )
        if options.objective == "mix" and options.duration is None and options.w_time == 0:
            raise OptionError("objective 'mix' with a free duration needs w_time > 0 (1/s)")
        if stage_cost is not None and not callable(stage_cost):
            raise TypeError("stage_cost must be a callable taking a dict of SX symbols")
        lo, hi = options.duration_bounds
        if not lo < hi:
            raise OptionError(f"duration_bounds = {options.duration_bounds} s must be increasing")
        if np.any(np.asarray(options.q_min) >= np.asarray(options.q_max)):
            raise OptionError(f"q_min = {options.q_min} must be below q_max = {options.q_max}")
        self.model, self.options, self.path = model, options, path
        self.N = int(options.intervals)
        self.nz, self.nx = 14, 15
        self.d = options.degree if options.integrator == "collocation" else 0
        self.nu = 6 + self.nz * self.d
        self.nstage = self.nx + self.nu
        self.nw = self.N * self.nstage + self.nx
        self.n_par = 9
        p = model.params
        keep = 1.0 - options.input_margin
        self.U_max = keep * float(options.U_max if options.U_max is not None else p.U_max)
        self.v_max = keep * options.v_max
        self.scale = np.ones(self.nz)
        self.scale[8] = p.P_mean
        self._stage_cost = stage_cost
        self._sx_stages: dict[str, ca.Function] | None = None  # stage_functions(), built once
        self._compiled: tuple[dict[str, ca.Function], tuple[str, ...]] | None = None
        self._functions()
        self._bounds()

    # ------------------------------------------------------------------ model
    def _functions(self) -> None:
        m, o = self.model, self.options
        nz = self.nz
        z, u6 = ca.SX.sym("z", nz), ca.SX.sym("u", 6)
        Dz = ca.DM(self.scale)
        xa = Dz * z
        dx = m.ode_smooth(xa[:9], ca.vertcat(xa[9:], u6[5]))
        f = ca.vertcat(dx, u6[:5]) / Dz
        self.dynamics = ca.Function("traj_dynamics", [z, u6], [f], ["z", "u"], ["dz"])
        acc = ca.substitute(f[4:8], u6, ca.DM.zeros(6))  # ddq depends on z only
        self.acceleration = ca.Function("traj_acceleration", [z], [acc], ["z"], ["ddq"])
        T_taut = m.tensions_taut(xa[:4], xa[4:8], xa[9:])
        self.tension = ca.Function("traj_tension", [z], [T_taut], ["z"], ["T"])
        # the rows of the tensions and of the rest accelerations, scaled
        tension_rows = ca.Function("traj_tension_rows", [z], [T_taut / TENSION_ROW_SCALE])
        rest_acc = ca.Function("traj_rest_acc", [z], [acc / ACCELERATION_ROW_SCALE])
        jerk = ca.jtimes(acc, z, f)
        self.jerk = ca.Function("traj_jerk", [z, u6], [jerk], ["z", "u"], ["dddq"])

        # the integrand: effort, jerk, the user's cost
        effort = ca.sumsqr(u6[:5] / self.v_max) + (u6[5] / self.U_max) ** 2
        dur = ca.SX.sym("duration")
        user = ca.SX(0)
        if self._stage_cost is not None:
            symbols = {
                "q": xa[:4], "dq": xa[4:8], "ddq": acc, "P": xa[8], "theta": xa[9:],
                "v": u6[:5], "U": u6[5], "T": T_taut, "duration": dur,
            }  # fmt: skip
            user = self._stage_cost(symbols)
            if not isinstance(user, (ca.SX, float, int)) or ca.SX(user).numel() != 1:
                raise OptionError("stage_cost must return a scalar casadi.SX expression")
            user = ca.SX(user)
        w_effort = {"time": o.w_regularization, "effort": 1.0, "jerk": 0.0, "mix": o.w_effort}
        if self.path == "min-jerk":  # following the step is what counts, not the effort
            w_effort = dict.fromkeys(w_effort, 1e-6)
        w_jerk = {"time": 0.0, "effort": 0.0, "jerk": o.w_jerk, "mix": o.w_jerk}
        L = w_effort[o.objective] * effort + w_jerk[o.objective] * ca.sumsqr(jerk) + user
        self.integrand = ca.Function("traj_integrand", [z, u6, dur], [L])
        self.w_time = {"time": 1.0, "effort": 0.0, "jerk": 0.0, "mix": o.w_time}[o.objective]

        # one interval of length h = T / N
        x, T = ca.SX.sym("x", self.nx), None
        u = ca.SX.sym("u", self.nu)
        z0, T = x[:nz], x[nz]
        uu = u[:6]
        tk = ca.SX.sym("tau", 2)  # [k / N, 1 / N]: the stages do not depend on N
        h = T * tk[1]
        cost = ca.SX(0)
        rows: list[ca.SX] = []
        if self.d:
            tau = ca.collocation_points(self.d, "legendre")
            C, D, B = ca.collocation_coeff(tau)
            Zc = ca.reshape(u[6:], nz, self.d)
            Z = ca.horzcat(z0, Zc)
            zdot = Z @ C
            for j in range(self.d):
                rows.append(h * self.dynamics(Zc[:, j], uu) - zdot[:, j])
                cost += h * B[j] * self.integrand(Zc[:, j], uu, T)
            z_end = Z @ D
            T_rows = [tension_rows(z0)] + [tension_rows(Zc[:, j]) for j in range(self.d)]
        else:
            hs = h / o.substeps
            zz = z0
            for _ in range(o.substeps):
                k1 = self.dynamics(zz, uu)
                k2 = self.dynamics(zz + hs / 2 * k1, uu)
                k3 = self.dynamics(zz + hs / 2 * k2, uu)
                k4 = self.dynamics(zz + hs * k3, uu)
                zz = zz + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            z_end = zz
            cost += h * self.integrand(z0, uu, T)
            T_rows = [tension_rows(z0)]
        self.n_colloc_rows = nz * self.d
        x_next = ca.vertcat(z_end, T)
        par = ca.SX.sym("p", self.n_par)
        q_s, q_t, T_fix = par[:4], par[4:8], par[8]
        rest = ca.vertcat(z0[:4] - q_s, z0[4:8], rest_acc(z0))
        pin = z0[:4] - (q_s + (q_t - q_s) * min_jerk_profile(tk[0]))
        fixed = o.duration is not None or self.path == "min-jerk"
        first = rows + T_rows + [rest] + ([T - T_fix] if fixed else [])
        middle = rows + T_rows
        if self.path == "min-jerk":  # the pose pulled onto the step at every node
            cost += h * PIN_WEIGHT * ca.sumsqr(pin)
        names = ["x", "u", "p", "tau"], ["x_next", "rows", "cost"]
        self.stage0 = ca.Function(
            "traj_stage0", [x, u, par, tk], [x_next, ca.vertcat(*first), cost + self.w_time * T],
            *names,
        )  # fmt: skip
        self.stage = ca.Function(
            "traj_stage", [x, u, par, tk], [x_next, ca.vertcat(*middle), cost], *names
        )
        zN = x[:nz]
        end = ca.vertcat(tension_rows(zN), zN[:4] - q_t, zN[4:8], rest_acc(zN))
        self.terminal = ca.Function("traj_terminal", [x, par], [end], ["x", "p"], ["rows"])
        self.n_tension_rows = 5 * len(T_rows)
        self.fixed_duration = fixed

    # ---------------------------------------------------------------- bounds
    def _bounds(self) -> None:
        p, o, N = self.model.params, self.options, self.N
        h_lo, h_hi = p.h1_range
        q_lo = np.array(o.q_min, dtype=float)
        q_hi = np.array(o.q_max, dtype=float)
        q_lo[3] = max(q_lo[3], h_lo + 1e-3)
        q_hi[3] = min(q_hi[3], h_hi - 1e-3)
        self.q_lo, self.q_hi = q_lo, q_hi
        dq = np.array(o.dq_max, dtype=float)
        P_lo = (p.P_min + o.pressure_margin) / p.P_mean
        P_hi = (p.P_max - o.pressure_margin) / p.P_mean
        if not P_lo < P_hi:
            raise OptionError(
                f"pressure_margin = {o.pressure_margin} Pa leaves no pressure range "
                f"(P in [{p.P_min}, {p.P_max}] Pa)"
            )
        f_lo, f_hi = p.f_min + o.tension_margin, p.f_max - o.tension_margin
        if not f_lo < f_hi:
            raise OptionError(
                f"tension_margin = {o.tension_margin} N leaves no tension range "
                f"(T in [{p.f_min}, {p.f_max}] N)"
            )
        self.f_lo, self.f_hi, self.P_lo, self.P_hi = f_lo, f_hi, P_lo * p.P_mean, P_hi * p.P_mean
        z_lo = np.r_[q_lo, -dq, P_lo, -np.inf * np.ones(5)]
        z_hi = np.r_[q_hi, dq, P_hi, np.inf * np.ones(5)]
        T_lo, T_hi = o.duration_bounds
        x_lo, x_hi = np.r_[z_lo, T_lo], np.r_[z_hi, T_hi]
        u_lo = np.r_[-self.v_max * np.ones(5), -self.U_max, np.tile(z_lo, self.d)]
        u_hi = np.r_[self.v_max * np.ones(5), self.U_max, np.tile(z_hi, self.d)]
        self.lbw = np.r_[np.tile(np.r_[x_lo, u_lo], N), x_lo]
        self.ubw = np.r_[np.tile(np.r_[x_hi, u_hi], N), x_hi]
        self.z_lo, self.z_hi = z_lo, z_hi

        sT = TENSION_ROW_SCALE

        def rows(n_eq_colloc, n_T, n_eq_after, n_acc):
            lo = np.r_[np.zeros(n_eq_colloc), f_lo / sT * np.ones(n_T), np.zeros(n_eq_after)]
            hi = np.r_[np.zeros(n_eq_colloc), f_hi / sT * np.ones(n_T), np.zeros(n_eq_after)]
            eq = [True] * n_eq_colloc + [False] * n_T + [True] * n_eq_after
            unit = np.ones(n_eq_colloc + n_T + n_eq_after)
            unit[n_eq_colloc : n_eq_colloc + n_T] = sT
            unit[n_eq_colloc + n_T + 8 : n_eq_colloc + n_T + 8 + n_acc] = ACCELERATION_ROW_SCALE
            return lo, hi, eq, unit

        gap = (np.zeros(self.nx), np.zeros(self.nx), [True] * self.nx, np.ones(self.nx))
        nc, nT = self.n_colloc_rows, self.n_tension_rows
        first = rows(nc, nT, 12 + (1 if self.fixed_duration else 0), 4)
        middle = rows(nc, nT, 0, 0)
        last = rows(0, 5, 12, 4)
        lbg, ubg, eq, unit = [], [], [], []
        for k in range(N):
            for part in (gap, first if k == 0 else middle):
                lbg.append(part[0])
                ubg.append(part[1])
                eq += part[2]
                unit.append(part[3])
        lbg.append(last[0])
        ubg.append(last[1])
        eq += last[2]
        unit.append(last[3])
        self.lbg, self.ubg, self.equality = np.concatenate(lbg), np.concatenate(ubg), eq
        self.row_scale = np.concatenate(unit)

    # ------------------------------------------------------------- transcription
    def stage_functions(self, compiled: bool = False) -> dict[str, ca.Function]:
        """The stages' functions the NLP and its derivatives are assembled from,
        built once in SX: ``traj_stage0``, ``traj_stage``, ``traj_terminal`` and, for
        each, the Jacobian of its rows ``[x_next; rows]`` in ``(x, u)``
        (``..._jac``), its cost and gradient (``..._grad``), the upper triangle of the
        Hessian of its Lagrangian with that Lagrangian's gradient (``..._hess``) and
        the Lagrangian's gradient in the parameters (``..._lag_p``).

        Parameters
        ----------
        compiled : bool
            Compile them (two shared libraries, cached by their source; a few minutes
            of gcc the first time): they do not depend on the number of intervals, so
            every N reuses them.

        Returns
        -------
        dict of str to casadi.Function
        """
        if compiled:
            return self._compiled_stages()[0]
        if self._sx_stages is None:
            self._sx_stages = self._build_stage_functions()
        return self._sx_stages

    def _build_stage_functions(self) -> dict[str, ca.Function]:
        """:meth:`stage_functions` in SX."""
        fns = {f.name(): f for f in (self.stage0, self.stage, self.terminal)}
        for stage in (self.stage0, self.stage):
            fns.update({f.name(): f for f in _stage_derivatives(stage, stage.name())})
        zt = ca.SX.sym("x", self.nx)
        pt = ca.SX.sym("p", self.n_par)
        lt = ca.SX.sym("lam", self.terminal.numel_out(0))
        end = self.terminal(zt, pt)
        lag = ca.dot(lt, end)
        fns["traj_terminal_jac"] = ca.Function(
            "traj_terminal_jac", [zt, pt], [ca.jacobian(end, zt)], ["x", "p"], ["J"]
        )
        H_end, grad_end = ca.hessian(lag, zt)
        fns["traj_terminal_hess"] = ca.Function(
            "traj_terminal_hess", [zt, pt, lt], [ca.triu(H_end), grad_end],
            ["x", "p", "lam"], ["H", "grad"],
        )  # fmt: skip
        fns["traj_terminal_lag_p"] = ca.Function(
            "traj_terminal_lag_p", [zt, pt, lt], [ca.gradient(lag, pt)], ["x", "p", "lam"],
            ["grad_p"],
        )  # fmt: skip
        return fns

    def _compiled_stages(self) -> tuple[dict[str, ca.Function], tuple[str, ...]]:
        """The stage functions compiled (loaded from their libraries) and the
        libraries' paths; made once."""
        if self._compiled is not None:
            return self._compiled
        fns = self.stage_functions()
        # two libraries (the first stage with the last node's, the middle stage), made
        # side by side: gcc takes minutes on each
        groups = [[f for n, f in fns.items() if not n.startswith("traj_stage_")],
                  [f for n, f in fns.items() if n.startswith("traj_stage_")]]  # fmt: skip
        with ThreadPoolExecutor(len(groups)) as pool:
            libs = list(pool.map(
                lambda g: str(compile_function(g[0], extra=g[1:], flags=("-O1",), load=False)),
                groups,
            ))  # fmt: skip
        loaded = {f.name(): ca.external(f.name(), lib) for g, lib in zip(groups, libs) for f in g}
        self._compiled = (loaded, tuple(libs))
        return self._compiled

    def _layout(self, w: ca.MX, lam_g: ca.MX | None = None):
        """The stage slices of ``w`` (and of the multipliers ``lam_g``)."""
        N, nx, nstage = self.N, self.nx, self.nstage
        xs = [w[k * nstage : k * nstage + nx] for k in range(N + 1)]
        us = [w[k * nstage + nx : (k + 1) * nstage] for k in range(N)]
        if lam_g is None:
            return xs, us, None
        n0 = nx + self.stage0.numel_out(1)
        n1 = nx + self.stage.numel_out(1)
        offs = [0, n0] + [n0 + k * n1 for k in range(1, N)]
        lam_rows = [lam_g[offs[k] : offs[k] + (n0 if k == 0 else n1)] for k in range(N)]
        lam_rows.append(lam_g[offs[N] :])
        return xs, us, lam_rows

    def nlp(self, functions: dict[str, ca.Function] | None = None) -> dict:
        """The NLP ``{"x", "p", "f", "g"}`` over ``w`` (stage-wise; see the module),
        calling ``functions`` (default: the SX stages of :meth:`stage_functions`)."""
        fs = functions or {f.name(): f for f in (self.stage0, self.stage, self.terminal)}
        N, nstage = self.N, self.nstage
        w = ca.MX.sym("w", self.nw)
        par = ca.MX.sym("p", self.n_par)
        xs, us, _ = self._layout(w)
        g, f = [], 0
        for k in range(N):
            stage = fs["traj_stage0"] if k == 0 else fs["traj_stage"]
            x_next, rows, cost = stage(xs[k], us[k], par, ca.DM([k / N, 1 / N]))
            g += [xs[k + 1] - x_next, rows]
            f += cost
        g.append(fs["traj_terminal"](w[N * nstage :], par))
        return {"x": w, "p": par, "f": f, "g": ca.vertcat(*g)}

    def derivatives(self, compiled: bool = False) -> dict[str, ca.Function]:
        """The NLP's derivatives assembled from the stages' (exact; each stage's
        Jacobian and Hessian built once in SX, compiled with ``compiled``: the same
        library serves every number of intervals): ``{"grad_f", "jac_g",
        "hess_lag"}`` with the signatures of ``casadi.nlpsol``'s options of those
        names."""
        fs = self.stage_functions(compiled)
        w, par = ca.MX.sym("w", self.nw), ca.MX.sym("p", self.n_par)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", len(self.lbg))
        f, grad, g, J, H, _, _ = self._assembled(fs, w, par, lam_f, lam_g)
        grad_f = ca.Function("traj_grad_f", [w, par], [f, grad], ["x", "p"], ["f", "grad_f_x"])
        jac_g = ca.Function("traj_jac_g", [w, par], [g, J], ["x", "p"], ["g", "jac_g_x"])
        hess_lag = ca.Function(
            "traj_hess_lag", [w, par, lam_f, lam_g], [H],
            ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"],
        )  # fmt: skip
        return {"grad_f": grad_f, "jac_g": jac_g, "hess_lag": hess_lag}

    def _assembled(self, fs, w, par, lam_f, lam_g):
        """Objective, gradient, rows, Jacobian, upper Hessian triangle of the
        Lagrangian and its gradient in ``p``, from the stage functions ``fs`` (the
        middle stages through one map each)."""
        N, nx, nstage, nw = self.N, self.nx, self.nstage, self.nw
        xs, us, lam = self._layout(w, lam_g)
        n0 = nx + self.stage0.numel_out(1)
        n1 = nx + self.stage.numel_out(1)
        taus = ca.DM([[k / N for k in range(1, N)], [1 / N] * (N - 1)])
        tau0 = ca.DM([0.0, 1 / N])
        X1, U1, P1 = ca.horzcat(*xs[1:N]), ca.horzcat(*us[1:]), ca.repmat(par, 1, N - 1)
        L = ca.horzcat(*lam[1:N])
        J0 = fs["traj_stage0_jac"](xs[0], us[0], par, tau0)
        Jm = fs["traj_stage_jac"].map(N - 1)(X1, U1, P1, taus)
        c0, g0 = fs["traj_stage0_grad"](xs[0], us[0], par, tau0)
        cm, gm = fs["traj_stage_grad"].map(N - 1)(X1, U1, P1, taus)
        H0, gl0 = fs["traj_stage0_hess"](xs[0], us[0], par, tau0, lam_f, lam[0][:nx],
                                         lam[0][nx:])  # fmt: skip
        Hm, glm = fs["traj_stage_hess"].map(N - 1)(X1, U1, P1, taus, lam_f, L[:nx, :],
                                                  L[nx:, :])  # fmt: skip
        Ht, glt = fs["traj_terminal_hess"](xs[N], par, lam[N])
        lp0 = fs["traj_stage0_lag_p"](xs[0], us[0], par, tau0, lam_f, lam[0][:nx], lam[0][nx:])
        lpm = fs["traj_stage_lag_p"].map(N - 1)(X1, U1, P1, taus, lam_f, L[:nx, :], L[nx:, :])
        lpt = fs["traj_terminal_lag_p"](xs[N], par, lam[N])
        eye = ca.MX(ca.DM.eye(nx))
        blocks, hblocks = [], [H0]
        for k in range(N):
            Jk = J0 if k == 0 else Jm[:, (k - 1) * nstage : k * nstage]
            n_rows = n0 if k == 0 else n1
            # rows of stage k: gap x_{k+1} - x_next (columns of stage k: -J of x_next,
            # of x_{k+1}: I), then its own rows
            left, right = k * nstage, nw - (k + 1) * nstage - nx
            gap = ca.horzcat(*[b for b in (ca.MX(nx, left), -Jk[:nx, :], eye, ca.MX(nx, right))
                               if b.size2() > 0])  # fmt: skip
            own_blocks = (ca.MX(n_rows - nx, left), Jk[nx:, :],
                          ca.MX(n_rows - nx, nw - (k + 1) * nstage))  # fmt: skip
            own = ca.horzcat(*[b for b in own_blocks if b.size2() > 0])
            blocks += [gap, own]
            if k > 0:
                hblocks.append(Hm[:, (k - 1) * nstage : k * nstage])
        n_end = self.terminal.numel_out(0)
        blocks.append(ca.horzcat(ca.MX(n_end, N * nstage), fs["traj_terminal_jac"](xs[N], par)))
        hblocks.append(Ht)
        g = self.nlp(fs)
        g = ca.Function("g", [g["x"], g["p"]], [g["g"]])(w, par)
        f = c0 + ca.sum2(cm)
        gradient = ca.vertcat(g0, ca.vec(gm), ca.MX.zeros(nx))
        grad_p = lp0 + ca.sum2(lpm) + lpt
        # the Lagrangian's gradient in w: the stages' (their rows, the gaps' -x_next),
        # the gaps' +x_{k+1} and the last node's rows; no Jacobian needed
        gap_lam = ca.vertcat(*[ca.vertcat(ca.MX.zeros(nstage - nx), lam[k][:nx])
                               for k in range(N)])  # fmt: skip
        grad_lag = ca.vertcat(ca.MX.zeros(nx), gap_lam) + ca.vertcat(gl0, ca.vec(glm), glt)
        return f, gradient, g, ca.vertcat(*blocks), ca.diagcat(*hblocks), grad_p, grad_lag

    def nlp_functions(self, compiled: bool = False) -> list[ca.Function]:
        """The NLP and its exact derivatives in the form ``casadi.nlpsol(name, solver,
        library)`` reads from a library (:meth:`nlp_library`): the oracle
        ``nlp`` ``(x, p) -> (f, g)`` and ``nlp_f``, ``nlp_g``, ``nlp_grad_f``,
        ``nlp_jac_g``, ``nlp_hess_l`` (the full symmetric Hessian of the Lagrangian
        and its gradient) and ``nlp_grad`` (the Lagrangian's gradient in x and p),
        which the solver's plugin takes from the library instead of differentiating
        the oracle. Every one is assembled from the stages' functions
        (:meth:`stage_functions`, compiled with ``compiled``): what depends on N is
        only their calls and the placement of their blocks.

        Returns
        -------
        list of casadi.Function
            ``nlp`` first.
        """
        fs = self.stage_functions(compiled)
        w, par = ca.MX.sym("x", self.nw), ca.MX.sym("p", self.n_par)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", len(self.lbg))
        f, grad, g, J, H, grad_p, grad_x = self._assembled(fs, w, par, lam_f, lam_g)
        H = ca.triu2symm(H)
        fns = [
            ca.Function("nlp", [w, par], [f, g], ["x", "p"], ["f", "g"]),
            ca.Function("nlp_f", [w, par], [f], ["x", "p"], ["f"]),
            ca.Function("nlp_g", [w, par], [g], ["x", "p"], ["g"]),
            ca.Function("nlp_grad_f", [w, par], [grad], ["x", "p"], ["grad_f_x"]),
            ca.Function("nlp_jac_g", [w, par], [g, J], ["x", "p"], ["g", "jac_g_x"]),
            ca.Function(
                "nlp_hess_l", [w, par, lam_f, lam_g], [grad_x, H],
                ["x", "p", "lam_f", "lam_g"], ["grad_gamma_x", "hess_gamma_x_x"],
            ),
            ca.Function(
                "nlp_grad", [w, par, lam_f, lam_g], [f, g, grad_x, grad_p],
                ["x", "p", "lam_f", "lam_g"], ["f", "g", "grad_gamma_x", "grad_gamma_p"],
            ),
        ]  # fmt: skip
        return fns

    def nlp_library(self) -> str:
        """:meth:`nlp_functions` compiled into a shared library linked to the
        compiled stages (:meth:`stage_functions`; their library, the large one, is
        compiled once for every N; this one holds only the calls and the placement
        of the blocks, a short compile for each N). Returns its path."""
        fns = self.nlp_functions(compiled=True)
        return str(compile_function(fns[0], extra=fns[1:], flags=("-O1",),
                                    link=self._compiled_stages()[1], load=False))  # fmt: skip

    def pinned_pose(self, start, target) -> np.ndarray:
        """The minimum-jerk step's pose at the nodes (N + 1, 4)."""
        s = min_jerk_profile(np.linspace(0.0, 1.0, self.N + 1))
        start, target = np.asarray(start, float), np.asarray(target, float)
        return start + np.outer(s, target - start)

    def parameters(self, start, target, duration=None) -> np.ndarray:
        """``p = [q_start, q_target, T_fixed]`` (the duration 0 when free)."""
        T = self.options.duration if duration is None else duration
        return np.r_[np.asarray(start, float), np.asarray(target, float), T or 0.0]

    def unpack(self, w) -> dict[str, np.ndarray]:
        """The plan's nodes from ``w``: ``z`` (N + 1, 14, scaled), ``u`` (N, 6),
        ``duration`` (s)."""
        w = np.asarray(w, dtype=float).ravel()
        N, nx, nstage = self.N, self.nx, self.nstage
        stages = w[: N * nstage].reshape(N, nstage)
        X = np.vstack([stages[:, :nx], w[N * nstage :]])
        return {"z": X[:, : self.nz], "u": stages[:, nx : nx + 6], "duration": float(X[0, -1]),
                "colloc": stages[:, nx + 6 :]}  # fmt: skip

    def pack(self, z, u, duration, colloc=None) -> np.ndarray:
        """``w`` from nodes (inverse of :meth:`unpack`; the collocation states default
        to their interval's first node)."""
        N, nz = self.N, self.nz
        z, u = np.asarray(z, float).reshape(N + 1, nz), np.asarray(u, float).reshape(N, 6)
        if colloc is None:
            colloc = np.tile(z[:N], (1, self.d)) if self.d else np.zeros((N, 0))
        T = np.full((N + 1, 1), float(duration))
        X = np.hstack([z, T])
        stages = np.hstack([X[:N], u, np.asarray(colloc, float).reshape(N, nz * self.d)])
        return np.r_[stages.ravel(), X[N]]

    def interpolate(self, plan) -> np.ndarray:
        """``w`` for this OCP from a plan on another grid (a warm start).

        The plan's state trajectory is its own interpolant: in each of its intervals
        the collocation polynomial through the node and the collocation states (the
        straight line between the nodes for ``integrator="rk4"``). This OCP's nodes
        and collocation states are that trajectory at their times ``(k + tau_j) T /
        N``; its inputs are the plan's, held over the plan's interval that contains
        the new interval's midpoint, and its duration the plan's. A plan on a coarse
        grid so warm-starts a finer one (mesh refinement), and one integrator's plan
        the other's.

        Parameters
        ----------
        plan : PlanResult
            A plan of a trajectory OCP of the same model (solved here or loaded with
            :func:`~mpc.trajectory.load_plan`); its ``options`` give its grid.

        Returns
        -------
        ndarray (nw,)

        Raises
        ------
        ModelInputError
            When the plan's ``w`` does not fit the grid its options name, or is not
            finite.
        """
        opts = getattr(plan, "options", None) or {}
        try:
            N0 = int(opts["intervals"])
            d0 = int(opts["degree"]) if opts["integrator"] == "collocation" else 0
        except (KeyError, TypeError, ValueError):
            raise ModelInputError(
                f"plan's options name no grid (intervals, integrator, degree): got {sorted(opts)}"
            ) from None
        w0 = np.asarray(getattr(plan, "w", ()), dtype=float).ravel()
        nz, nx = self.nz, self.nx
        nstage0 = nx + 6 + nz * d0
        if N0 < 1 or w0.size != N0 * nstage0 + nx:
            raise ModelInputError(
                f"plan's w has {w0.size} values; its grid (N = {N0}, degree {d0}) "
                f"needs {max(N0, 0) * nstage0 + nx}"
            )
        if not np.all(np.isfinite(w0)):
            raise ModelInputError("plan's w is not finite: no warm start from it")
        stages = w0[: N0 * nstage0].reshape(N0, nstage0)
        z0 = np.vstack([stages[:, :nz], w0[N0 * nstage0 : N0 * nstage0 + nz]])
        u0 = stages[:, nx : nx + 6]
        colloc0 = stages[:, nx + 6 :].reshape(N0, d0, nz) if d0 else None
        tau0 = np.r_[0.0, np.asarray(ca.collocation_points(d0, "legendre"))] if d0 else None
        duration = float(w0[nz])

        N = self.N

        def state(k: int, t: float = 0.0) -> np.ndarray:
            """The plan's scaled state at this grid's time (k + t) T / N. The plan's
            interval and the place in it come from integer arithmetic, so a node of
            both grids is the plan's node exactly."""
            k0, r = divmod(k * N0, N)
            a = (r + t * N0) / N
            k0, a = k0 + int(a), a - int(a)
            if k0 >= N0:  # the last node
                return z0[N0]
            if not d0:
                return (1 - a) * z0[k0] + a * z0[k0 + 1]
            pts = np.vstack([z0[k0], colloc0[k0]])
            basis = np.ones(d0 + 1)
            for j in range(d0 + 1):
                for i in range(d0 + 1):
                    if i != j:
                        basis[j] *= (a - tau0[i]) / (tau0[j] - tau0[i])
            return basis @ pts

        z = np.array([state(k) for k in range(N + 1)])
        mid = np.minimum(((np.arange(N) + 0.5) / N * N0).astype(int), N0 - 1)
        u = u0[mid]
        colloc = None
        if self.d:
            tau = np.asarray(ca.collocation_points(self.d, "legendre"))
            colloc = np.array([np.concatenate([state(k, t) for t in tau]) for k in range(N)])
        return self.pack(z, u, duration, colloc)

    def guess(self, start, target, duration: float) -> np.ndarray:
        """A first guess: the minimum-jerk step from start to target over ``duration``,
        each node at the tensions and pressure the real-time allocation gives for its
        inverse dynamics (the winch angles by the inverse cable law), the winch rates
        by differences."""
        from cpppms_ocp.allocation import Allocator

        if getattr(self, "_guess_allocator", None) is None:  # built once, on first use
            self._guess_allocator = Allocator(self.model, "realtime")
        alloc = self._guess_allocator
        m, p, N = self.model, self.model.params, self.N
        s = np.linspace(0.0, 1.0, N + 1)
        start, target = np.asarray(start, float), np.asarray(target, float)
        delta = target - start
        q = start + np.outer(min_jerk_profile(s), delta)
        ds = 30 * s**2 * (1 - s) ** 2 / duration
        dds = 60 * s * (1 - s) * (1 - 2 * s) / duration**2
        dq, ddq = np.outer(ds, delta), np.outer(dds, delta)
        theta, P = np.zeros((N + 1, 5)), np.full(N + 1, p.P_mean)
        for k in range(N + 1):
            tau = np.asarray(m.inverse_dynamics(q[k], dq[k], ddq[k])).ravel()
            res = alloc.solve(q[k], dq[k], tau, strict=False)
            T = np.clip(np.asarray(res.tensions, float), self.f_lo, self.f_hi)
            theta[k] = np.asarray(m.winch_angles(q[k], dq[k], T)).ravel()
            if np.isfinite(res.pressure):
                P[k] = np.clip(res.pressure, self.P_lo, self.P_hi)
        z = np.hstack([q, dq, P[:, None] / p.P_mean, theta])
        v = np.clip(
            np.diff(theta, axis=0) / (duration / N), -self.options.v_max, self.options.v_max
        )
        u = np.hstack([v, np.zeros((N, 1))])
        return self.pack(z, u, duration)


def _stage_derivatives(stage: ca.Function, name: str) -> tuple[ca.Function, ...]:
    """The Jacobian of a stage's rows ``[x_next; rows]`` in ``(x, u)``, its cost and
    gradient, the upper triangle of the Hessian of its Lagrangian
    ``sigma cost - lam_gap' x_next + lam_rows' rows`` with its gradient in ``(x, u)``,
    and that Lagrangian's gradient in the parameters (SX, built once)."""
    x, u, p, tau = (
        ca.SX.sym(n, stage.sparsity_in(i)) for i, n in enumerate(["x", "u", "p", "tau"])
    )
    x_next, rows, cost = stage(x, u, p, tau)
    v = ca.vertcat(x, u)
    sigma = ca.SX.sym("sigma")
    lam_gap, lam_rows = ca.SX.sym("lam_gap", x_next.numel()), ca.SX.sym("lam_rows", rows.numel())
    lag = sigma * cost - ca.dot(lam_gap, x_next) + ca.dot(lam_rows, rows)
    jac = ca.Function(
        f"{name}_jac", [x, u, p, tau], [ca.jacobian(ca.vertcat(x_next, rows), v)],
        ["x", "u", "p", "tau"], ["J"],
    )  # fmt: skip
    grad = ca.Function(
        f"{name}_grad", [x, u, p, tau], [cost, ca.gradient(cost, v)],
        ["x", "u", "p", "tau"], ["cost", "grad"],
    )  # fmt: skip
    lam_in = ["x", "u", "p", "tau", "sigma", "lam_gap", "lam_rows"]
    H, grad_lag = ca.hessian(lag, v)  # the gradient comes with the Hessian's sweep
    hess = ca.Function(
        f"{name}_hess", [x, u, p, tau, sigma, lam_gap, lam_rows], [ca.triu(H), grad_lag],
        lam_in, ["H", "grad"],
    )  # fmt: skip
    lag_p = ca.Function(
        f"{name}_lag_p", [x, u, p, tau, sigma, lam_gap, lam_rows], [ca.gradient(lag, p)], lam_in,
        ["grad_p"],
    )  # fmt: skip
    return jac, grad, hess, lag_p
