"""Controllers (SMC, PD, NMPC), the closed-loop simulator, the comparison study and
the Monte-Carlo sweeps of the CPPPMS."""

from .controllers import (
    ControlCommand,
    Controller,
    ControllerOptions,
    PDController,
    PDOptions,
    SlidingModeController,
    SMCOptions,
)
from .estimators import EKFOptions, ExtendedKalmanFilter
from .export import export_controller
from .linear import LinearAnalysis, linearize_closed_loop
from .montecarlo import MonteCarloResult, run_montecarlo
from .nmpc import NMPCController, NMPCOptions, NMPCStats, prediction_error
from .plant import Plant
from .sensors import Measurement, RigSensorOptions, Sensors
from .simulate import SimulationResult, simulate
from .study import StudyConfig, StudyResult, StudySettings, make_controller, run_compare, run_rates

__all__ = [
    "EKFOptions",
    "ExtendedKalmanFilter",
    "Measurement",
    "RigSensorOptions",
    "Sensors",
    "ControlCommand",
    "Controller",
    "ControllerOptions",
    "LinearAnalysis",
    "MonteCarloResult",
    "NMPCController",
    "NMPCOptions",
    "NMPCStats",
    "PDController",
    "PDOptions",
    "Plant",
    "SMCOptions",
    "SimulationResult",
    "SlidingModeController",
    "StudyConfig",
    "StudyResult",
    "StudySettings",
    "export_controller",
    "linearize_closed_loop",
    "make_controller",
    "prediction_error",
    "run_compare",
    "run_montecarlo",
    "run_rates",
    "simulate",
]
