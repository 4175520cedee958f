"""Trajectory optimal control on the full smooth model (docs/trajectory.md).

:class:`TrajectoryOcp` describes the problem (one object, separate from its
solver), :class:`TrajectorySolver` solves it with IPOPT or fatrop on the same
transcription and returns a :class:`PlanResult`; a plan is saved (NPZ + JSON),
loaded (:func:`load_plan`) and tracked as a
:class:`~cpppms_ocp.references.Reference` (``PlanResult.reference`` or
``make_reference("plan", file=...)``). :func:`shortest_min_jerk` finds the
shortest bound-feasible minimum-jerk step, the classical comparison.
"""

from .ocp import PATHS, TrajectoryOcp, min_jerk_profile
from .options import INTEGRATORS, OBJECTIVES, SOLVERS, TrajectoryOptions
from .solve import PlanResult, TrajectorySolver, load_plan, shortest_min_jerk

__all__ = [
    "INTEGRATORS",
    "OBJECTIVES",
    "PATHS",
    "SOLVERS",
    "PlanResult",
    "TrajectoryOcp",
    "TrajectoryOptions",
    "TrajectorySolver",
    "load_plan",
    "min_jerk_profile",
    "shortest_min_jerk",
]
