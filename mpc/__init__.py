"""Controllers (SMC, PD, NMPC), estimation (:mod:`mpc.estimation`), the closed-loop
simulator, the comparison study and the Monte-Carlo sweeps of the CPPPMS.

The protocols every controller and estimator implement are
:class:`mpc.protocols.Controller` and :class:`mpc.estimation.Estimator`.
"""

from .controllers import (
    AllocatingController,
    ControllerOptions,
    PDController,
    PDOptions,
    SlidingModeController,
    SMCOptions,
)
from .estimation import (
    EKFOptions,
    Estimator,
    EstimatorReport,
    ExtendedKalmanFilter,
    Measurement,
    MHEOptions,
    MovingHorizonEstimator,
    RigSensorOptions,
    Sensors,
    StateFeedback,
)
from .export import export_controller
from .linear import LinearAnalysis, linearize_closed_loop
from .montecarlo import MonteCarloResult, run_montecarlo
from .nmpc import NMPCController, NMPCOptions, NMPCStats, prediction_error
from .plant import Plant, PlantOptions
from .protocols import ControlCommand, Controller, DisturbanceFilter
from .simulate import SimulationOptions, SimulationResult, simulate
from .study import StudyConfig, StudyResult, StudySettings, make_controller, run_compare, run_rates

__all__ = [
    "EKFOptions",
    "Estimator",
    "EstimatorReport",
    "ExtendedKalmanFilter",
    "MHEOptions",
    "Measurement",
    "MovingHorizonEstimator",
    "RigSensorOptions",
    "Sensors",
    "StateFeedback",
    "AllocatingController",
    "ControlCommand",
    "Controller",
    "ControllerOptions",
    "DisturbanceFilter",
    "LinearAnalysis",
    "MonteCarloResult",
    "NMPCController",
    "NMPCOptions",
    "NMPCStats",
    "PDController",
    "PDOptions",
    "Plant",
    "PlantOptions",
    "SMCOptions",
    "SimulationOptions",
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
