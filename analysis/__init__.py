"""Stiffness (screw theory), workspace and dimension-optimisation analysis of the
CPPPMS, and the figures."""

from .design import DesignResult, design_sweep, refine_design
from .stiffness import (
    STIFFNESS_TERMS,
    angle_stiffness,
    eigen_stiffness,
    full_stiffness,
    global_stiffness_index,
    stiffness_matrix,
    torsional_stiffness_batch,
    workspace_grid,
)
from .workspace import (
    WorkspaceResult,
    dynamic_feasibility,
    static_feasibility_batch,
    workspace_analysis,
)

__all__ = [
    "STIFFNESS_TERMS",
    "DesignResult",
    "angle_stiffness",
    "full_stiffness",
    "WorkspaceResult",
    "design_sweep",
    "dynamic_feasibility",
    "eigen_stiffness",
    "global_stiffness_index",
    "refine_design",
    "static_feasibility_batch",
    "stiffness_matrix",
    "torsional_stiffness_batch",
    "workspace_analysis",
    "workspace_grid",
]
