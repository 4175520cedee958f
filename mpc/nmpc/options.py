"""Typed options of the NMPC (:class:`NMPCOptions`)."""

from __future__ import annotations

from typing import Literal, get_args

from cpppms_ocp.options import option, options_class

__all__ = ["HESSIANS", "INNER_LOOPS", "MODES", "QP_MODES", "QP_SOLVERS", "NMPCOptions"]

Mode = Literal["rti", "sqp", "ipopt"]
QPSolver = Literal["osqp", "qpoases", "hpipm", "qrqp"]
Hessian = Literal["exact", "limited-memory"]
Inner = Literal["plan", "tension", "none"]
QPMode = Literal["speed_abs", "speed", "balance", "robust"]
MODES, QP_SOLVERS = get_args(Mode), get_args(QPSolver)
HESSIANS, INNER_LOOPS = get_args(Hessian), get_args(Inner)
QP_MODES = get_args(QPMode)


@options_class
class NMPCOptions:
    """Options of :class:`~mpc.nmpc.NMPCController` (docs/nmpc.md).

    Attributes
    ----------
    horizon : int
        Number of stages N (>= 2).
    dt : float
        Sampling step and stage length (s), > 0.
    mode : {"rti", "sqp", "ipopt"}
        One Gauss-Newton QP per sample (the real-time iteration); the same QPs
        iterated to convergence with the exact adjoint correction (the converged NMPC
        in milliseconds, :class:`~mpc.nmpc.solvers.SQPSolver`); or IPOPT to
        convergence.
    qp_solver : {"hpipm", "osqp", "qpoases", "qrqp"}
        QP backend of the RTI mode (HPIPM: Riccati interior point on the stage
        structure).
    soft : bool
        Slack-penalised tension and pressure bounds (one slack per stage).
    w_q, w_dq : 4 floats
        Tracking weights (1/rad or 1/m; 1/(rad/s) or 1/(m/s)), > 0.
    w_terminal, w_tension, w_pressure, w_v, w_U, w_dv : float
        Terminal factor, redundancy (on T / f_mean - 1 and P / P_mean - 1), effort
        (on v in rad/s and U_p / U_max) and first-input change weights, > 0.
    w_slack, w_slack_l1 : float
        Quadratic and linear weights of the slacks (in units of f_mean and P_mean).
    v_max : float
        Winch rate limit (rad/s), > 0.
    substeps : int
        Linearly implicit trapezoidal steps per stage in the prediction (>= 1).
    tension_margin : float
        Margin inside [f_min, f_max] kept by the plan and the safety filter (N); in
        [0, (f_max - f_min) / 2), checked against the model by the controller. The
        default 10 N covers the drift within a 1 ms control interval (under 1 N) and
        a 10 % error in the cable stiffness (``cpppms montecarlo``, docs/nmpc.md).
    pressure_margin : float
        Margin inside [P_min, P_max] kept by the plan and the pressure guard (Pa); in
        [0, (P_max - P_min) / 2). The default 1 kPa covers the drift within a control
        interval.
    max_iter : int
        IPOPT's and the SQP's iteration limit (>= 1).
    nlp_tol : float
        IPOPT's tolerance, > 0.
    sqp_tol : float
        The SQP stops when its step's largest entry (scaled variables) is below this,
        > 0.
    sqp_qp_tol : float
        HPIPM's tolerance on every residual within the SQP, > 0.
    hessian : {"exact", "limited-memory"}
        IPOPT's Hessian of the Lagrangian.
    expand_nlp : bool
        IPOPT mode: expand the whole NLP to SX. About 2x faster per iteration, but
        building its exact Hessian takes about 0.4 GB and 3 s per stage (15.5 GB at
        N = 40); the default differentiates through the mapped stage Functions.
    compile : bool or None
        Compile the RTI data Function with the system C compiler (default: if one
        is found).
    generated_step : bool
        With ``compile`` and HPIPM, the whole RTI step in C: the stage QP data
        written straight into HPIPM's OCP QP (:mod:`mpc.nmpc.native`); else the QP
        goes through CasADi's HPIPM plugin.
    qp_iter_max : int
        HPIPM's iteration limit (>= 1).
    qp_tol_stat, qp_tol_eq, qp_tol_ineq, qp_tol_comp : float
        HPIPM's tolerances on the stationarity, equality, inequality and
        complementarity residuals, > 0 (an RTI needs a good step, not 1e-8
        optimality of one linearisation).
    qp_mode : {"speed_abs", "speed", "balance", "robust"}
        HPIPM's IPM mode (default ``"speed_abs"``: on the step to beta = gamma =
        0.95 rad, 81-87 % of its QPs end optimal and none stalls, against 12-16 %
        and 22-31 stalls of 101 in ``"speed"``, with the same iterations on the
        circle and cheaper ones; benchmarks/nmpc_acados.py gives acados the same).
    qp_warm_start : bool
        Start HPIPM's IPM from the last QP's solution (the C step; default cold).
    qp_fallback : bool
        The C step solves a QP again in HPIPM's ROBUST mode (iterative refinement,
        the same limit and tolerances) when its IPM stalls (HPIPM's ``min_step``:
        its iterate is no step); the sample reports the second solve's status and
        both solves' iterations (default True).
    qp_cond_horizon : int or None
        Partial condensing of the C step's QP to this many stages (HPIPM's
        ``part_cond``); 0 or >= N: none; ``None`` (default): the measured best of
        the HPIPM/BLASFEO build the step links
        (:attr:`cpppms_ocp.qplibs.QPLibraries.cond_horizon`).
    initial_guess : {"reference", "state"}
        The first plan: along the reference with the allocation's winch angles, or
        the measured state held over the horizon (what the C export does).
    inner : {"plan", "tension", "none"}
        ``"plan"`` (default): every control step, the plan's winch trajectory and
        valve voltage through a safety filter that keeps the plant's tensions and
        pressure in their bounds. ``"tension"``: a 1 ms cascade on the planned
        tensions (inverse cable law) and pressure (eq. 52 loop). ``"none"``: the plan
        held open loop for ``dt`` (the simulator then samples every ``dt``).
    offset_free : bool
        Predict with an estimated disturbance (``step(..., disturbance=)``, the
        ``d`` of :meth:`~cpppms_ocp.model.CpppmsModel.ode_disturbed`), held over the
        horizon: a constant disturbance then leaves no steady error
        (docs/estimation.md). Each stage's reference gains the 5 values.
    disturbance_filter : float
        Time constant (s) of the first-order low-pass the disturbance passes
        before the prediction uses it, >= 0 (0: none). An estimate follows the
        cable modes (about 46 Hz, near the 50 Hz Nyquist rate of a 10 ms sample)
        that a mismatched plant shows; fed back unfiltered they excite those modes
        (docs/estimation.md).
    winch_lag : float
        The winch servos' time constant (s, in [0, 0.1]): every command's angle
        leads by ``winch_lag dtheta`` (as :class:`mpc.controllers.ControllerOptions`);
        the plan's winch state is the angle without the lead.
    """

    horizon: int = option(20, kind="int", ge=2)
    dt: float = option(0.01, gt=0.0, unit="s")
    mode: str = option("rti", kind="choice", choices=MODES)
    qp_solver: str = option("hpipm", kind="choice", choices=QP_SOLVERS)
    soft: bool = option(True, kind="bool")
    w_q: tuple[float, ...] = option((1000.0,) * 4, kind="vector", size=4, gt=0.0)
    w_dq: tuple[float, ...] = option((10.0,) * 4, kind="vector", size=4, gt=0.0)
    w_terminal: float = option(3.0, gt=0.0)
    w_tension: float = option(0.3, gt=0.0)
    w_pressure: float = option(0.3, gt=0.0)
    w_v: float = option(0.02, gt=0.0)
    w_U: float = option(0.05, gt=0.0)
    w_dv: float = option(0.05, gt=0.0)
    w_slack: float = option(1e10, gt=0.0)
    w_slack_l1: float = option(1e6, gt=0.0)
    v_max: float = option(30.0, gt=0.0, unit="rad/s")
    substeps: int = option(4, kind="int", ge=1)
    tension_margin: float = option(10.0, ge=0.0, unit="N")
    pressure_margin: float = option(1e3, ge=0.0, unit="Pa")
    max_iter: int = option(50, kind="int", ge=1)
    nlp_tol: float = option(1e-6, gt=0.0)
    sqp_tol: float = option(1e-8, gt=0.0)
    sqp_qp_tol: float = option(1e-8, gt=0.0)
    hessian: str = option("exact", kind="choice", choices=HESSIANS)
    expand_nlp: bool = option(False, kind="bool")
    compile: bool | None = option(None, kind="bool", none_ok=True)
    generated_step: bool = option(True, kind="bool")
    qp_iter_max: int = option(30, kind="int", ge=1)
    qp_tol_stat: float = option(1e-5, gt=0.0)
    qp_tol_eq: float = option(1e-7, gt=0.0)
    qp_tol_ineq: float = option(1e-7, gt=0.0)
    qp_tol_comp: float = option(1e-6, gt=0.0)
    qp_mode: str = option("speed_abs", kind="choice", choices=QP_MODES)
    qp_warm_start: bool = option(False, kind="bool")
    qp_fallback: bool = option(True, kind="bool")
    qp_cond_horizon: int | None = option(None, kind="int", ge=0, none_ok=True)
    initial_guess: str = option("reference", kind="choice", choices=("reference", "state"))
    inner: str = option("plan", kind="choice", choices=INNER_LOOPS)
    offset_free: bool = option(False, kind="bool")
    disturbance_filter: float = option(0.05, ge=0.0, unit="s")
    winch_lag: float = option(0.0, ge=0.0, le=0.1, unit="s")
