"""Estimation from the rig's sensors (docs/estimation.md), beside :mod:`mpc.nmpc`:

- :mod:`.sensors`: the measurement models (:class:`Sensors`, ``"ideal"`` and
  ``"rig"``) and one sample of them (:class:`Measurement`);
- :mod:`.base`: the :class:`Estimator` protocol, its per-update
  :class:`EstimatorReport` (with a :class:`~cpppms_ocp.results.Status`), and the
  identity :class:`StateFeedback`;
- :mod:`.options`: :class:`EKFOptions`, :class:`MHEOptions`;
- :mod:`.model`: the augmented model both filters share (:data:`AUGMENTED`);
- :mod:`.ekf`: :class:`ExtendedKalmanFilter`; :mod:`.mhe`:
  :class:`MovingHorizonEstimator`;
- :mod:`.scenarios`: the open-loop rig record the tests, example and benchmark share;
- :mod:`.export`: the EKF in the exported C packages.
"""

from .base import Estimator, EstimatorReport, StateFeedback
from .ekf import ExtendedKalmanFilter
from .mhe import MovingHorizonEstimator
from .model import AUGMENTED, NX_AUG, AugmentedModel, augmented_model
from .options import EKFOptions, MHEOptions
from .scenarios import (
    WINCH_SHAPE,
    Consistency,
    OpenLoopRig,
    RigSample,
    filter_consistency,
    open_loop_rig,
)
from .sensors import SENSOR_KINDS, Measurement, RigSensorOptions, Sensors

#: the estimators a study's controller can read, by name (``"none"``: the state,
#: :class:`StateFeedback`)
ESTIMATOR_KINDS = {"ekf": ExtendedKalmanFilter, "mhe": MovingHorizonEstimator}

__all__ = [
    "AUGMENTED",
    "ESTIMATOR_KINDS",
    "EKFOptions",
    "Estimator",
    "EstimatorReport",
    "ExtendedKalmanFilter",
    "MHEOptions",
    "Measurement",
    "MovingHorizonEstimator",
    "NX_AUG",
    "OpenLoopRig",
    "RigSample",
    "RigSensorOptions",
    "SENSOR_KINDS",
    "Sensors",
    "StateFeedback",
    "WINCH_SHAPE",
    "AugmentedModel",
    "Consistency",
    "augmented_model",
    "filter_consistency",
    "open_loop_rig",
]
