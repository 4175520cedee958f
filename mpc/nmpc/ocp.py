"""The NMPC's optimal control problem, separate from any solver (docs/nmpc.md).

- Augmented state ``z = [q, dq, P / P_mean, theta]`` (14): the winch angles are
  integrated states with rate inputs, ``u = [v (5, rad/s), U_p (V)]``.
- Prediction: the smoothed plant model (``CpppmsModel.ode_smooth``) with the
  linearly implicit trapezoidal rule ``z+ = z + h (I - h/2 J)^-1 F(z, u)``, A-stable,
  so the stiff cable modes (``|lambda| h`` = 2.9 at h = 10 ms, beyond explicit RK4's
  limit of 2.8) stay bounded at any step; ``substeps`` such steps per stage.
- Cost (least squares, Gauss-Newton): tracking of q and dq, tensions near the mean
  force and the pressure near the mean pressure (the redundancy resolution), effort,
  the change of the first input, and the bound slacks (quadratic plus an exact L1
  term).
- Constraints on the state reached by every stage (stages 1..N):
  ``f_min + m <= T_i <= f_max - m`` on the taut-cable law (``m`` =
  ``tension_margin``), ``P_min <= P <= P_max``; ``|U_p| <= U_max``,
  ``|v_i| <= v_max`` on every input. ``soft=True`` relaxes every path row on each
  side by its own slack (quadratic weight ``w_slack``, L1 weight ``w_slack_l1``, as
  acados' and HPIPM's soft constraints), so the QP is always feasible. The rows sit
  on the states ``z_1 .. z_N`` of the plan; the initial state is eliminated.

Transcription: stage-wise variables ``w = [z_0, u_0, s_0, z_1, ..., z_N]`` (``s_k``,
12, relaxes the path rows of ``z_{k+1}``), parameters ``p = [z_0, vec(ref), u_prev]``.
Every attribute of :class:`NMPCOcp` is public: the controller, the C export and the
benchmarks read the same description.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from cpppms_ocp.codegen import dense_function
from cpppms_ocp.model import DISTURBANCE, CpppmsModel
from cpppms_ocp.results import Layout

from .options import NMPCOptions

__all__ = ["REPORT", "NMPCOcp", "shift_plan"]

#: the packed report of a sample (:attr:`NMPCOcp.report_fn`'s outputs, in order)
REPORT = Layout([("tension_violation", 1), ("pressure_violation", 1), ("T1", 5), ("P1", 1)])


def _w_solve(Jz, Ju, c: float):
    """``M^-1 [Jz, Ju]`` with ``M = I - c Jz``, on the structure of the augmented
    state z = [q, dq, P, theta] (4, 4, 1, 5): q' = dq (rows of Jz for q: [0, I, 0, 0]),
    theta' = v (rows zero). Then ``X_theta = R_theta``, ``X_q = R_q + c X_dq``, and
    the rows of dq and P give a 5 x 5 system in (X_dq, X_P) (a Schur complement;
    the 14 x 14 solve otherwise). Falls back to the full solve for another structure."""
    nx = Jz.shape[0]
    R = ca.horzcat(Jz, Ju)
    rows_q = Jz[0:4, :]
    structured = (
        nx == 14
        and rows_q.is_constant()
        and np.array_equal(np.array(ca.DM(rows_q)), np.hstack([np.zeros((4, 4)), np.eye(4),
                                                                np.zeros((4, 6))]))
        and Jz[9:, :].nnz() == 0
    )  # fmt: skip
    if not structured:
        sol = ca.solve(ca.DM.eye(nx) - c * Jz, R)
        return sol[:, :nx], sol[:, nx:]
    JW = Jz[4:9, :]  # the rows of dq and P
    JWq, JWv, JWp, JWt = JW[:, 0:4], JW[:, 4:8], JW[:, 8:9], JW[:, 9:14]
    S = ca.DM.eye(5) - c * ca.horzcat(c * JWq + JWv, JWp)
    rhs = R[4:9, :] + c * (JWq @ R[0:4, :] + JWt @ R[9:14, :])
    XW = ca.solve(S, rhs)
    Xv = XW[0:4, :]
    X = ca.vertcat(R[0:4, :] + c * Xv, XW, R[9:14, :])
    return X[:, :nx], X[:, nx:]


def _power_and_sum(Ad, Bd, n: int):
    """``(Ad^n, (Ad^(n-1) + ... + Ad + I) Bd)`` by repeated squaring: for even n,
    ``Ad^n = (Ad^(n/2))^2`` and ``S_n Bd = S_(n/2) Bd + Ad^(n/2) S_(n/2) Bd``; for odd
    n, ``S_n Bd = Bd + Ad S_(n-1) Bd`` (about log2(n) matrix products instead of n)."""
    if n == 1:
        return Ad, Bd
    if n % 2:
        P, SB = _power_and_sum(Ad, Bd, n - 1)
        return Ad @ P, Bd + Ad @ SB
    P, SB = _power_and_sum(Ad, Bd, n // 2)
    return P @ P, SB + P @ SB


class NMPCOcp:
    """Stage functions, transcription, bounds and layout of the NMPC's OCP.

    Parameters
    ----------
    model : CpppmsModel
        The prediction model.
    options : NMPCOptions
        Horizon, weights, margins and prediction substeps.

    Attributes
    ----------
    N, nx, nu, ns, nstage, nw, n_par : int
        Horizon, state, input and slack sizes, variables per stage, all variables,
        parameters.
    dt : float
        Stage length (s).
    scale : ndarray (14,)
        ``x_augmented = scale * z`` (``P`` scaled by ``P_mean``).
    lbw, ubw : ndarray (nw,)
        Variable bounds (the initial state is fixed per sample by the controller).
    lbg, ubg : ndarray
        Bounds of the per-stage rows: dynamics (nx zeros), then the 12 path rows.
    path_lb, path_ub : ndarray (12,)
        Bounds of one stage's path rows ``[h + s_l (6), h - s_u (6)]``, ``h`` the
        scaled taut-law tensions and pressure.
    stage_qp, stage_nlp, terminal : casadi.Function
        One stage's QP data (Gauss-Newton), NLP pieces, the terminal cost.
    step_map : casadi.Function
        ``(z, u) -> z_next``: the prediction over one stage.
    tension : casadi.Function
        ``(z, kappa) -> T`` (N): the taut-cable law at a scaled state, times
        ``1 + kappa``.
    violation_fn : casadi.Function
        ``(w, p) -> [T (5 x N), P (N)]``: the plan's tensions (smoothed law, times
        ``1 + kappa`` of the parameters when offset-free) and pressures.
    stage_residual, terminal_residual : casadi.Function
        The least-squares residuals of a stage ``(z, u, ref, u_prev, c0) -> r`` (the
        cost is ``1/2 |r|^2`` plus the slack terms) and of the terminal state
        ``(z, ref) -> r``.
    path_state : casadi.Function
        ``z -> [T_hat / f_mean (5), P / P_mean]``: what the path rows bound, at a
        state, with the nominal stiffness (bounds: :meth:`path_state_bounds`).
    report_fn : casadi.Function
        ``(w, p) -> (tension_violation (N), pressure_violation (Pa), T1 (5, N), P1
        (Pa))``:
        the plan's largest bound violations, its taut-law tensions and pressure (in
        its bounds) at stage 1.
    rti_data : casadi.Function
        ``(w, p) -> (H, g, A, G)``: the Gauss-Newton QP of one RTI at ``w``.
    """

    def __init__(self, model: CpppmsModel, options: NMPCOptions):
        self.model = model
        self.options = options
        self.N = int(options.horizon)
        self.dt = float(options.dt)
        self.nx, self.nu = 14, 6
        #: a stage's reference: [q_r (4), dq_r (4)], and with ``offset_free`` the
        #: disturbance d (6) of CpppmsModel.ode_disturbed (DISTURBANCE)
        self.nref = 8 + DISTURBANCE.size if options.offset_free else 8
        self.ns = 12 if options.soft else 0  # one slack per path row and side
        self.nstage = self.nx + self.nu + self.ns
        self.nw = self.N * self.nstage + self.nx
        p = model.params
        self.scale = np.ones(self.nx)
        self.scale[8] = p.P_mean  # scaled augmented state z = [q, dq, P / P_mean, theta]
        self._stage_functions()
        self._transcription()
        self._rti_data()

    @property
    def layout(self) -> tuple[int, int, int, int, int]:
        """``(N, nx, nu, ns, nstage)``."""
        return self.N, self.nx, self.nu, self.ns, self.nstage

    # ------------------------------------------------------------------ stages
    def _prediction(self, z, u, Dz, d):
        """The W-method over one stage: ``(z_next, A, B)``.

        Linearly implicit trapezoidal rule (J frozen at the stage's start), n steps
        of ``hs = dt / n``: ``z_{i+1} = z_i + hs M^-1 F(z_i)``, ``M = I - hs/2 J``. For
        linear dynamics each step is the Cayley map, A-stable. One solve gives
        ``K = M^-1 J`` and ``K_u = M^-1 dF/du``; since ``M^-1 = I + hs/2 K``, the later
        steps need no further solve. Sensitivities with J held over the stage (an
        inexact-Jacobian RTI; the residual z_next is exact):
        ``A = Ad^n, B = (Ad^(n-1) + ... + I) hs K_u`` (by repeated squaring,
        :func:`_power_and_sum`).
        """
        m, nx = self.model, self.nx
        xa = Dz * z
        Fz = ca.vertcat(m.ode_disturbed(xa[:9], ca.vertcat(xa[9:], u[5]), d), u[:5]) / Dz
        Jz, Ju = ca.jacobian(Fz, z), ca.jacobian(Fz, u)
        n_sub = self.options.substeps
        hs = self.dt / n_sub
        K, Ku = _w_solve(Jz, Ju, 0.5 * hs)
        dd = ca.SX.sym("d", DISTURBANCE.size)
        F_of = ca.Function("F", [z, u, dd], [ca.substitute(Fz, d, dd) if d.is_symbolic() else Fz])
        z_next = z
        for _ in range(n_sub):
            Fi = F_of(z_next, u, d)
            z_next = z_next + hs * (Fi + 0.5 * hs * (K @ Fi))
        A, B = _power_and_sum(ca.DM.eye(nx) + hs * K, hs * Ku, n_sub)
        return z_next, A, B

    def _path(self, s, Dz, kappa):
        """Path rows on a state reached by a stage, on the taut-cable law: affine in
        theta, equal to the tension wherever it is >= f_min > 0, and never with a
        vanishing gradient (the smoothed law is flat for a slack cable, from where a
        Gauss-Newton step cannot return). The tensions are the cables' ``(1 + kappa)``
        times the model's (offset-free: the estimated stiffness).

        Rows ``[h + s_l, h - s_u]`` with ``h = [T_hat (5), P]``: one slack per row and
        side (``s = [s_l (6), s_u (6)]``, HPIPM's and acados' soft constraints), zero
        when ``soft=False``."""
        m, p, o = self.model, self.model.params, self.options
        zp = ca.SX.sym("zp", self.nx)
        xp = Dz * zp
        T_hat = (1 + kappa) * m.tensions_taut(xp[:4], xp[4:8], xp[9:]) / p.f_mean
        h = ca.vertcat(T_hat, zp[8])
        sl, su = (s[:6], s[6:]) if self.ns else (ca.DM.zeros(6), ca.DM.zeros(6))
        path_expr = ca.vertcat(h + sl, h - su)
        fmin = (p.f_min + o.tension_margin) / p.f_mean
        fmax = (p.f_max - o.tension_margin) / p.f_mean
        Pmin = (p.P_min + o.pressure_margin) / p.P_mean
        Pmax = (p.P_max - o.pressure_margin) / p.P_mean
        self.path_lb = np.array([fmin] * 5 + [Pmin] + [-np.inf] * 6)
        self.path_ub = np.array([np.inf] * 6 + [fmax] * 5 + [Pmax])
        return zp, path_expr, h

    def _stage_functions(self) -> None:
        """SX Functions of one stage (built once): prediction, path rows, residuals."""
        m, p, o = self.model, self.model.params, self.options
        nx, nu, ns = self.nx, self.nu, self.ns
        Dz = ca.DM(self.scale)
        z, u = ca.SX.sym("z", nx), ca.SX.sym("u", nu)
        s = ca.SX.sym("s", ns)
        xa = Dz * z
        # a stage's reference: q_r, dq_r, and (offset-free) the disturbance held
        ref = ca.SX.sym("ref", self.nref)
        d = ref[8:] if self.options.offset_free else ca.DM.zeros(DISTURBANCE.size)
        kappa = d[DISTURBANCE.kappa]
        z_next, A, B = self._prediction(z, u, Dz, d)
        zp, path_expr, h = self._path(s, Dz, kappa)
        path_rows = ca.Function("path_rows", [zp, s, ref], [path_expr])
        Gz = ca.jacobian(path_expr, zp)
        Gs = ca.jacobian(path_expr, s)

        # least-squares residuals (Gauss-Newton) and the exact L1 part of the slack cost
        up, c0 = ca.SX.sym("u_prev", nu), ca.SX.sym("c0")
        Tz = (1 + kappa) * m.tensions_taut(xa[:4], xa[4:8], xa[9:]) / p.f_mean
        track = [ca.DM(o.w_q) * (z[:4] - ref[:4]), ca.DM(o.w_dq) * (z[4:8] - ref[4:8])]
        redundancy = [o.w_tension * (Tz - 1.0), o.w_pressure * (z[8] - 1.0)]
        effort = [
            o.w_v * u[:5],
            o.w_U * u[5] / p.U_max,
            c0 * o.w_dv * (u[:5] - up[:5]),  # c0 = 1 at stage 0: change from the last u
        ]
        res = ca.vertcat(*track, *redundancy, *effort, np.sqrt(o.w_slack) * s)
        # the pieces a peer's formulation takes (benchmarks/nmpc_acados.py)
        self.stage_residual = ca.Function(
            "nmpc_stage_residual",
            [z, u, ref, up, c0],
            [ca.vertcat(*track, *redundancy, *effort)],
            ["z", "u", "ref", "u_prev", "c0"],
            ["r"],
        )
        self.path_state = ca.Function(
            "nmpc_path_state", [z],
            [ca.substitute(ca.vertcat(Tz, z[8]), ref, ca.DM.zeros(self.nref))],
            ["z"], ["T_hat_P"],
        )  # fmt: skip
        y = ca.vertcat(z, u, s)
        Jr = ca.jacobian(res, y)
        lin = ca.vertcat(ca.DM.zeros(nx + nu), o.w_slack_l1 * ca.DM.ones(ns))
        stage_cost = 0.5 * ca.dot(res, res) + ca.dot(lin, y)
        term = ca.vertcat(*[o.w_terminal * r for r in track], *redundancy)
        Jt = ca.jacobian(term, z)
        self.terminal_residual = ca.Function(
            "nmpc_terminal_residual", [z, ref], [term], ["z", "ref"], ["r"]
        )
        # the slacks s_k of stage k relax the rows of the plan's next state z1 = z_{k+1}
        z1 = ca.SX.sym("z1", nx)
        ins = [z, u, s, ref, up, c0, z1]
        names = ["z", "u", "s", "ref", "u_prev", "c0", "z1"]
        # the rows of z1 linearised at z1, on this stage's variables through the QP's
        # own dynamics dz1 = A dz + B du + (z_next - z1): the same QP as the rows on dz1
        # (mpc.nmpc.native puts them there, as HPIPM's soft constraints)
        G1 = ca.substitute(Gz, zp, z1)
        zs = path_rows(z1, s, ref) + ca.mtimes(G1, z_next - z1)
        C_zu = ca.mtimes(G1, ca.horzcat(A, B))
        H_y, g_y = Jr.T @ Jr, Jr.T @ res + lin
        self.stage_qp = ca.Function(
            "nmpc_stage_qp",
            ins,
            [z_next, A, B, zs, C_zu, Gs, H_y, g_y],
            names,
            ["z_next", "A", "B", "path", "C_zu", "C_s", "H", "g"],
        )
        # the same QP data with the gradient corrected by the exact adjoint of the
        # stage's rows [z_next; path] at multipliers lam (mpc.nmpc.solvers.SQPSolver):
        # g + (J_exact - J_qp)' lam, J_qp the frozen-Jacobian sensitivities above (the
        # rows' derivative in z1 vanishes where the stage's gap is closed)
        lam = ca.SX.sym("lam", nx + 12)
        y_rows = ca.vertcat(z_next, zs)
        J_qp = ca.vertcat(ca.horzcat(A, B, ca.DM.zeros(nx, ns)), ca.horzcat(C_zu, Gs))
        corr = ca.jtimes(y_rows, y, lam, True) - ca.mtimes(J_qp.T, lam)
        self.stage_sqp = ca.Function(
            "nmpc_stage_sqp",
            [*ins, lam],
            [z_next, A, B, zs, C_zu, Gs, H_y, g_y + corr],
            [*names, "lam"],
            ["z_next", "A", "B", "path", "C_zu", "C_s", "H", "g"],
        )
        # the same stage in HPIPM's OCP-QP layout, dense and column-major
        # (mpc.nmpc.native): x = dz, u = du; the slacks are HPIPM's own (soft rows
        # C dz + h in [lb - s_l, ub + s_u]), so they drop out of the stage's cost here;
        # the rows C, h are those of the stage's own state z (stage 0's are not used:
        # its state is eliminated)
        no_s = ca.DM.zeros(ns)
        Ch = ca.jacobian(h, zp)
        H_zu, g_zu = ca.substitute([H_y[: nx + nu, : nx + nu], g_y[: nx + nu]], [s], [no_s])
        self.stage_hpipm = ca.Function(
            "nmpc_stage_hpipm",
            [z, u, ref, up, c0],
            [
                z_next,
                A,
                B,
                H_zu[:nx, :nx],
                H_zu[nx:, :nx],
                H_zu[nx:, nx:],
                g_zu[:nx],
                g_zu[nx:],
                ca.substitute(Ch, zp, z),
                ca.substitute(h, zp, z),
            ],
            ["z", "u", "ref", "u_prev", "c0"],
            ["z_next", "A", "B", "Q", "S", "R", "q", "r", "C", "path"],
        )
        self.stage_hpipm = dense_function(self.stage_hpipm)
        # IPOPT differentiates the same map exactly
        self.stage_nlp = ca.Function(
            "nmpc_stage_nlp",
            ins,
            [z_next, path_rows(z1, s, ref), stage_cost],
            names,
            ["z_next", "path", "cost"],
        )
        self.terminal = ca.Function(
            "nmpc_terminal",
            [z, ref],
            [Jt.T @ Jt, Jt.T @ term, 0.5 * ca.dot(term, term)],
            ["z", "ref"],
            ["H", "g", "cost"],
        )
        self.terminal_hpipm = dense_function(
            ca.Function(
                "nmpc_terminal_hpipm",
                [z, ref],
                [Jt.T @ Jt, Jt.T @ term, ca.substitute(Ch, zp, z), ca.substitute(h, zp, z)],
                ["z", "ref"],
                ["Q", "q", "C", "path"],
            )
        )
        # the prediction map, for users and for peers' formulations (benchmarks)
        # (offset-free: with no disturbance)
        self.step_map = ca.Function(
            "nmpc_step", [z, u], [ca.substitute(z_next, ref, ca.DM.zeros(self.nref))],
            ["z", "u"], ["z_next"],
        )  # fmt: skip
        kap = ca.SX.sym("kappa")
        self.tension_smooth = ca.Function(
            "T_plant", [z, kap], [(1 + kap) * m.tensions_smooth(xa[:4], xa[4:8], xa[9:])]
        )
        self.tension = ca.Function(
            "T_taut", [z, kap], [(1 + kap) * m.tensions_taut(xa[:4], xa[4:8], xa[9:])]
        )

    # ------------------------------------------------------------- transcription
    def _transcription(self) -> None:
        p, o, N = self.model.params, self.options, self.N
        nx, nu, ns, nstage, nw = self.nx, self.nu, self.ns, self.nstage, self.nw
        w = ca.MX.sym("w", nw)
        stages = ca.reshape(w[: N * nstage], nstage, N)
        X = ca.horzcat(stages[:nx, :], w[N * nstage :])
        U = stages[nx : nx + nu, :]
        S = stages[nx + nu :, :] if ns else ca.MX(0, N)
        x0 = ca.MX.sym("x0", nx)
        REF = ca.MX.sym("ref", self.nref, N + 1)
        u_prev = ca.MX.sym("u_prev", nu)
        self.w, self.X, self.U, self.S, self.REF = w, X, U, S, REF
        self.par = ca.vertcat(x0, ca.vec(REF), u_prev)
        self.n_par = int(self.par.numel())
        C0 = ca.DM([[1.0] + [0.0] * (N - 1)])
        self.stage_args = [X[:, :N], U, S, REF[:, :N], ca.repmat(u_prev, 1, N), C0, X[:, 1:]]

        lbw, ubw = -np.inf * np.ones(nw), np.inf * np.ones(nw)
        for k in range(N):
            i = k * nstage + nx
            lbw[i : i + 5], ubw[i : i + 5] = -o.v_max, o.v_max
            lbw[i + 5], ubw[i + 5] = -p.U_max, p.U_max
            lbw[i + nu : i + nu + ns] = 0.0
        self.lbw, self.ubw = lbw, ubw
        self.lbg = np.tile(np.concatenate([np.zeros(nx), self.path_lb]), N)
        self.ubg = np.tile(np.concatenate([np.zeros(nx), self.path_ub]), N)
        # the stiffness factor held over the horizon (offset-free; else 0): in the
        # parameters, the first stage's reference
        par = ca.MX.sym("p", self.n_par)
        kappa = par[nx + 8 + DISTURBANCE.kappa] if o.offset_free else ca.MX(0)
        self.violation_fn = ca.Function(
            "nmpc_violation",
            [w, par],
            [ca.vertcat(self.tension_smooth.map(N)(X[:, 1:], kappa), X[8, 1:] * p.P_mean)],
            ["w", "p"],
            ["T_P"],
        )

        # what a sample reports besides the plan, in one evaluation: the largest
        # tension (N) and pressure (Pa) bound violation of the plan (plant law), the
        # taut-law tensions (N) and the pressure (Pa, within its bounds) at stage 1
        TP = self.violation_fn(w, par)
        T_plan, P_plan = TP[:5, :], TP[5, :]
        zero = ca.MX(0)
        viol_T = ca.fmax(zero, ca.fmax(ca.mmax(p.f_min - T_plan), ca.mmax(T_plan - p.f_max)))
        viol_P = ca.fmax(zero, ca.fmax(ca.mmax(p.P_min - P_plan), ca.mmax(P_plan - p.P_max)))
        z1 = w[nstage : nstage + nx]
        P1 = ca.fmin(ca.fmax(z1[8] * self.scale[8], p.P_min), p.P_max)
        self.report_fn = ca.Function(
            "nmpc_report",
            [w, par],
            [viol_T, viol_P, self.tension(z1, kappa), P1],
            ["w", "p"],
            ["tension_violation", "pressure_violation", "T1", "P1"],
        )

    def path_state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (6,) of :attr:`path_state`: the margins applied."""
        return self.path_lb[:6].copy(), self.path_ub[6:].copy()

    def nlp(self) -> dict:
        """The NLP ``{"x", "p", "f", "g"}`` over ``w`` (rows: per stage, the dynamics,
        then the path rows)."""
        N, X, REF = self.N, self.X, self.REF
        zn, path, cost = self.stage_nlp.map(N)(*self.stage_args)
        rows = ca.vertcat(zn - X[:, 1:], path)
        f = ca.sum2(cost) + self.terminal(X[:, N], REF[:, N])[2]
        return {"x": self.w, "p": self.par, "f": f, "g": ca.vec(rows)}

    def _rti_data(self) -> None:
        """The QP of one real-time iteration, assembled in one Function."""
        self.rti_data = self._qp_data(adjoint=False)
        self.H_sparsity, self.A_sparsity = self._sparsity

    def sqp_data(self) -> ca.Function:
        """``(w, p, lam) -> (H, g, A, G)``: :attr:`rti_data` with the gradient
        corrected by the exact adjoint of the rows at their multipliers ``lam``
        (:class:`~mpc.nmpc.solvers.SQPSolver`)."""
        return self._qp_data(adjoint=True)

    def _qp_data(self, adjoint: bool) -> ca.Function:
        N, nx, nu, ns, nstage = self.layout
        X, REF = self.X, self.REF
        if adjoint:
            lam = ca.MX.sym("lam", N * (nx + 12))
            stage_out = self.stage_sqp.map(N)(*self.stage_args, ca.reshape(lam, nx + 12, N))
        else:
            stage_out = self.stage_qp.map(N)(*self.stage_args)
        zn, A, B, path, C_zu, C_s, Hs, gs = stage_out
        H_N, g_N, _ = self.terminal(X[:, N], REF[:, N])
        H = ca.diagcat(*ca.horzsplit(Hs, nstage), H_N)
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
        self._sparsity = H.sparsity(), Aqp.sparsity()
        if adjoint:
            return ca.Function(
                "nmpc_sqp_data", [self.w, self.par, lam], [H, grad, Aqp, G],
                ["w", "p", "lam"], ["H", "g", "A", "G"],
            )  # fmt: skip
        return ca.Function(
            "nmpc_rti_data", [self.w, self.par], [H, grad, Aqp, G], ["w", "p"], ["H", "g", "A", "G"]
        )

    def hpipm_structure(self) -> dict:
        """HPIPM's OCP dimensions of the QP: stage k holds ``[z_k, u_k, s_k]``; its
        rows are the dynamics to k + 1, then the path rows of ``z_{k+1}``."""
        N = self.N
        return {
            "N": N,
            "nx": [self.nx] * (N + 1),
            "nu": [self.nu + self.ns] * N + [0],
            "ng": [12] * N + [0],
        }

    def parameters(self, z0, ref, u_prev, disturbance=None) -> np.ndarray:
        """``p = [z_0, vec(ref), u_prev]`` for scaled ``z0`` (14), ``ref`` (8, N + 1)
        and the last input (6); with ``offset_free`` each stage's reference also
        holds ``disturbance`` (6, DISTURBANCE; default zero)."""
        ref = np.asarray(ref, dtype=float).reshape(8, self.N + 1)
        if self.nref > 8:
            nd = DISTURBANCE.size
            d = np.zeros(nd) if disturbance is None else np.asarray(disturbance, dtype=float)
            ref = np.vstack([ref, np.repeat(d.reshape(nd, 1), self.N + 1, axis=1)])
        return np.concatenate([z0, ref.ravel(order="F"), u_prev])


def shift_plan(w: np.ndarray, N: int, nstage: int) -> np.ndarray:
    """Shift a stage-wise plan by one stage (the last stage repeated).

    Parameters
    ----------
    w : ndarray (N nstage + nx,)
        The plan ``[z_0, u_0, s_0, ..., z_N]``.
    N : int
        Horizon.
    nstage : int
        Variables per stage.

    Returns
    -------
    ndarray
        The shifted copy.
    """
    w = w.copy()
    stages = w[: N * nstage].reshape(N, nstage)
    nx = len(w) - N * nstage
    last_z = w[N * nstage :].copy()
    stages[:-1] = stages[1:].copy()
    stages[-1, :nx] = last_z
    w[: N * nstage] = stages.ravel()
    return w
