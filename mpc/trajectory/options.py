"""Typed options of the trajectory OCP (:class:`TrajectoryOptions`)."""

from __future__ import annotations

from typing import Literal, get_args

from cpppms_ocp.options import option, options_class

__all__ = ["INTEGRATORS", "OBJECTIVES", "SOLVERS", "TrajectoryOptions"]

Objective = Literal["time", "effort", "jerk", "mix"]
Integrator = Literal["collocation", "rk4"]
Solver = Literal["fatrop", "ipopt"]
OBJECTIVES, INTEGRATORS, SOLVERS = get_args(Objective), get_args(Integrator), get_args(Solver)


@options_class
class TrajectoryOptions:
    """Options of :class:`~mpc.trajectory.TrajectoryOcp` and its solver
    (docs/trajectory.md).

    Attributes
    ----------
    intervals : int
        Number of shooting intervals N (>= 4); the plan has N + 1 nodes.
    objective : {"time", "effort", "jerk", "mix"}
        ``"time"``: the duration (s) plus ``w_regularization`` times the effort;
        ``"effort"``: ``int (|v / v_max|^2 + (U_p / U_max)^2) dt``; ``"jerk"``:
        ``int |d^3 q / dt^3|^2 dt`` (rad^2/s^5, m^2/s^5) times ``w_jerk``;
        ``"mix"``: ``w_time T + w_effort effort + w_jerk jerk``. A user's stage cost
        (``TrajectoryOcp(stage_cost=...)``) is added to any of them.
    duration : float or None
        Fixed end time (s, > 0); None: free, within ``duration_bounds`` (the
        objectives without a time term need a fixed duration).
    duration_bounds : 2 floats
        Range of a free duration (s).
    integrator : {"collocation", "rk4"}
        Within each interval: Gauss-Legendre collocation of ``degree`` (the states at
        the collocation points are stage variables; A-stable, cheap exact
        derivatives) or explicit RK4 with ``substeps`` steps (the classical
        multiple shooting; its derivatives nest the model ``4 substeps`` times).
    degree : int
        Collocation degree (1 to 5).
    substeps : int
        RK4 steps per interval (>= 1).
    tension_margin : float
        The plan keeps ``f_min + m <= T_i <= f_max - m`` (N), at every node and
        collocation point; >= 0. The default leaves the NMPC (margin 10 N) room to
        track the plan.
    pressure_margin : float
        The plan keeps ``P_min + m <= P <= P_max - m`` (Pa), >= 0.
    v_max : float
        Winch rate limit (rad/s), > 0; the NMPC's (30 rad/s) by default.
    U_max : float or None
        Valve voltage limit (V); None: the model's ``U_max``.
    input_margin : float
        The plan keeps its winch rates and valve voltage this fraction inside
        ``v_max`` and ``U_max`` (in [0, 0.5)): a controller tracking the plan under the
        same limits keeps room to correct (a minimum-time plan rides its limits).
    q_min, q_max : 4 floats
        The workspace box of the plan (rad, rad, rad, m); ``h1`` is also kept inside
        the muscle's valid range.
    dq_max : 4 floats
        Rate limits (rad/s, rad/s, rad/s, m/s), > 0.
    w_time, w_effort, w_jerk : float
        Weights of ``"mix"`` (1/s, 1, s^5/rad^2), >= 0; ``w_jerk`` also scales
        ``"jerk"``.
    w_regularization : float
        Effort weight added to ``"time"`` (it makes the bang-bang optimum unique),
        >= 0. The default 1e-2 lengthens the home-to-edge motion of
        docs/trajectory.md by 0.04 % against 1e-4 (N = 50), at which the optimum
        lies in a flat valley where neither IPOPT nor fatrop converges at N = 100.
    solver : {"ipopt", "fatrop"}
        The NLP solver on the same transcription (fatrop with its OCP structure
        detected). IPOPT by default, the more robust of the two here: at N = 200,
        and at N = 100 in some runs, it converges where fatrop stops at its
        iteration limit; where both converge fatrop is about 1.5-1.9x faster
        (docs/trajectory.md).
    tol : float
        The solver's tolerance, > 0.
    max_iter : int
        Iteration limit (>= 1).
    compile : bool or None
        Compile the NLP's derivatives with the system C compiler (default: if one is
        found; the library is cached).
    """

    intervals: int = option(50, kind="int", ge=4)
    objective: str = option("time", kind="choice", choices=OBJECTIVES)
    duration: float | None = option(None, gt=0.0, none_ok=True, unit="s")
    duration_bounds: tuple[float, ...] = option(
        (0.02, 5.0), kind="vector", size=2, gt=0.0, broadcast=False, unit="s"
    )
    integrator: str = option("collocation", kind="choice", choices=INTEGRATORS)
    degree: int = option(3, kind="int", ge=1, le=5)
    substeps: int = option(2, kind="int", ge=1)
    tension_margin: float = option(15.0, ge=0.0, unit="N")
    pressure_margin: float = option(2e3, ge=0.0, unit="Pa")
    v_max: float = option(30.0, gt=0.0, unit="rad/s")
    U_max: float | None = option(None, gt=0.0, none_ok=True, unit="V")
    input_margin: float = option(0.1, ge=0.0, lt=0.5)
    q_min: tuple[float, ...] = option((-1.0, -1.0, -1.0, 0.0), kind="vector", size=4)
    q_max: tuple[float, ...] = option((1.0, 1.0, 1.0, 1.0), kind="vector", size=4)
    dq_max: tuple[float, ...] = option((10.0, 10.0, 10.0, 2.0), kind="vector", size=4, gt=0.0)
    w_time: float = option(1.0, ge=0.0)
    w_effort: float = option(1e-3, ge=0.0)
    w_jerk: float = option(1e-8, ge=0.0)
    w_regularization: float = option(1e-2, ge=0.0)
    solver: str = option("ipopt", kind="choice", choices=SOLVERS)
    tol: float = option(1e-10, gt=0.0)
    max_iter: int = option(1000, kind="int", ge=1)
    compile: bool | None = option(None, kind="bool", none_ok=True)
