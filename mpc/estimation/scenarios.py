"""A recorded scenario for the estimators: the open-loop rig.

:func:`open_loop_rig` moves the winches open loop around the home pose (a slow
sinusoid, the same shape for every run) on a plant whose spring is stiffer than the
model's, and samples the rig's sensors (:class:`~mpc.estimation.Sensors`, ``"rig"``)
at the end of every step. The estimators' example (examples/ekf_rig.py), their
tests, the C packages' EKF check and benchmarks/estimators.py all run on it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from cpppms_ocp.allocation import Allocator, static_demand
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import check_number, checked_keywords

from ..plant import Plant
from .sensors import Measurement, Sensors

__all__ = ["OpenLoopRig", "RigSample", "WINCH_SHAPE", "open_loop_rig"]

#: the winches' relative motion: theta_i = theta_hold_i + 0.16 sin(pi t) WINCH_SHAPE_i
WINCH_SHAPE = np.array([1.0, -1.0, 0.5, -0.5, 0.2])


@dataclass(frozen=True)
class RigSample:
    """One control step of :func:`open_loop_rig`.

    Attributes
    ----------
    theta, dtheta : ndarray (5,)
        The commanded winch ramp over the step: angles at its start (rad) and rate
        (rad/s).
    x : ndarray (9,)
        The plant's state at the step's end.
    measurement : Measurement
        The rig's sensors at the step's end.
    """

    theta: np.ndarray
    dtheta: np.ndarray
    x: np.ndarray
    measurement: Measurement


@dataclass(frozen=True)
class OpenLoopRig:
    """The run of :func:`open_loop_rig`.

    Attributes
    ----------
    x0 : ndarray (9,)
        The plant's state at the start: home, at rest, the muscle at the pressure that
        holds the model statically.
    samples : list of RigSample
        One per control step.
    plant_model : CpppmsModel
        The plant's model (the stiffer spring).
    sensors : Sensors
        The rig's sensors, after the run (``bias`` is the IMU's rate bias drawn).
    """

    x0: np.ndarray
    samples: list[RigSample]
    plant_model: CpppmsModel
    sensors: Sensors


@checked_keywords
def open_loop_rig(
    model: CpppmsModel, steps: int, *, dt: float = 1e-3, seed: int = 1, spring_scale: float = 1.1
) -> OpenLoopRig:
    """The open-loop rig scenario (module docstring).

    Parameters
    ----------
    model : CpppmsModel
        The estimator's (nominal) model: the start holds it statically.
    steps : int
        Control steps, >= 1.
    dt : float
        Control step (s), > 0.
    seed : int
        Seed of the sensors' noise and of the IMU's bias.
    spring_scale : float
        The plant's spring stiffness over the model's, > 0 (1.1: 10 % stiffer, a
        constant force on the support axis of about 65 N at home).

    Returns
    -------
    OpenLoopRig
    """
    if not isinstance(model, CpppmsModel):
        raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
    steps = check_number("steps", steps, ge=1, integer=True)
    dt = check_number("dt", dt, unit="s", gt=0.0)
    spring_scale = check_number("spring_scale", spring_scale, gt=0.0)
    p = model.params
    plant_model = CpppmsModel(dataclasses.replace(p, k_s=spring_scale * p.k_s))
    q0 = model.home
    hold = Allocator(model).solve(q0, np.zeros(4), static_demand(model, q0))
    x = np.r_[q0, np.zeros(4), hold.pressure]
    step = Plant(plant_model).stepper(dt, "feedforward")
    sensors = Sensors(plant_model, "rig", seed=seed)
    x0, samples = x.copy(), []
    for k in range(steps):
        t = k * dt
        theta = hold.theta + 0.16 * np.sin(np.pi * t) * WINCH_SHAPE
        dtheta = 0.5 * np.cos(np.pi * t) * WINCH_SHAPE
        x = np.array(step(x, theta, dtheta, 0.0, np.zeros(2))[0])
        samples.append(RigSample(theta, dtheta, x, sensors.measure(t + dt, x, theta + dtheta * dt)))
    return OpenLoopRig(x0, samples, plant_model, sensors)
