"""Controllers (SMC, PD, NMPC) and the closed-loop simulator of the CPPPMS."""

from .controllers import ControlCommand, Controller, PDController, SlidingModeController
from .linear import LinearAnalysis, linearize_closed_loop
from .plant import Plant
from .simulate import SimulationResult, simulate

__all__ = [
    "ControlCommand",
    "Controller",
    "LinearAnalysis",
    "PDController",
    "Plant",
    "SimulationResult",
    "SlidingModeController",
    "linearize_closed_loop",
    "simulate",
]
