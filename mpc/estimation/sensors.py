"""What a controller measures: the measurement models (issue 15, deliver 1).

A :class:`Sensors` object turns the plant's state into one sample of raw sensor
readings per control step, a :class:`Measurement`:

- ``"ideal"``: the exact values, no noise, no delay (today's full-state feedback:
  the paper-faithful study reads the state itself);
- ``"rig"``: what such a platform carries (:class:`RigSensorOptions`): winch encoders
  (quantised to whole counts), cable load cells, the support-length sensor, the
  pressure sensor, and a head IMU giving the orientation and the body rates (with a
  constant bias drawn once per run); white Gaussian noise, seeded; optionally the
  sample of the previous step (a one-step delay).

Body rates are the head's angular velocity in its own frame,
``omega_b = R(q)^T J_r(q) dq`` (``CpppmsModel.rotation``, ``jacobian_r``). The
support-length rate is not measured: an estimator (:mod:`mpc.estimation`) recovers
it and the other velocities.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import casadi as ca
import numpy as np

from cpppms_ocp.allocation.kernels import check_vector
from cpppms_ocp.compiled import BufferedFunction
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import option, options_class

__all__ = ["SENSOR_KINDS", "Measurement", "RigSensorOptions", "Sensors"]

SensorKind = Literal["ideal", "rig"]
SENSOR_KINDS = get_args(SensorKind)


@options_class
class RigSensorOptions:
    """The sensors of the ``"rig"`` measurement model.

    Attributes
    ----------
    encoder_counts : int
        Winch encoder counts per turn (the angle is quantised to whole counts).
    load_cell_sigma : float
        Standard deviation of each cable load cell (N).
    length_sigma : float
        Standard deviation of the support-length sensor (m).
    pressure_sigma : float
        Standard deviation of the pressure sensor (Pa).
    imu_angle_sigma : float
        Standard deviation of each IMU orientation angle (rad).
    imu_rate_sigma : float
        Standard deviation of each IMU body rate (rad/s).
    imu_rate_bias : float
        Largest constant bias of each IMU body rate (rad/s): drawn once per run,
        uniform in ``[-imu_rate_bias, imu_rate_bias]``.
    delay : bool
        Deliver the previous step's sample (a one-step delay).
    seed : int
        Seed of the noise and of the bias.
    """

    encoder_counts: int = option(4096, kind="int", ge=1, doc="counts per turn")
    load_cell_sigma: float = option(0.5, ge=0.0, unit="N")
    length_sigma: float = option(1e-4, ge=0.0, unit="m")
    pressure_sigma: float = option(500.0, ge=0.0, unit="Pa")
    imu_angle_sigma: float = option(2e-3, ge=0.0, unit="rad")
    imu_rate_sigma: float = option(0.01, ge=0.0, unit="rad/s")
    imu_rate_bias: float = option(0.01, ge=0.0, unit="rad/s")
    delay: bool = option(False, kind="bool")
    seed: int = option(0, kind="int", ge=0)


@dataclass(frozen=True, kw_only=True)
class Measurement:
    """One sample of the sensors.

    Attributes
    ----------
    t : float
        Time the sample was taken (s); with a delay, the previous step's time.
    theta : ndarray (5,)
        Winch angles from the encoders (rad).
    tensions : ndarray (5,)
        Cable tensions from the load cells (N).
    h1 : float
        Support length (m).
    pressure : float
        Absolute muscle pressure (Pa).
    orientation : ndarray (3,)
        Head orientation alpha, beta, gamma from the IMU (rad).
    body_rates : ndarray (3,)
        Head angular velocity in its own frame from the IMU (rad/s).
    state : ndarray (9,) or None
        The whole state ``[q, dq, P]``: what the ``"ideal"`` model delivers besides
        the sensors' values (full-state feedback); ``None`` from the ``"rig"``.
    """

    t: float
    theta: np.ndarray
    tensions: np.ndarray
    h1: float
    pressure: float
    orientation: np.ndarray
    body_rates: np.ndarray
    state: np.ndarray | None = None

    def vector(self) -> np.ndarray:
        """``[theta (5), tensions (5), h1, pressure, orientation (3), body_rates (3)]``
        (18), in the units above."""
        return np.concatenate(
            [self.theta, self.tensions, [self.h1, self.pressure], self.orientation,
             self.body_rates]
        )  # fmt: skip


class Sensors:
    """A measurement model: raw sensor samples from the plant's state.

    Parameters
    ----------
    model : CpppmsModel
        The plant's model (its cable law and kinematics give the exact values).
    kind : {"ideal", "rig"}
        The measurement model (module docstring).
    **options
        :class:`RigSensorOptions` of ``"rig"``; ``"ideal"`` takes none.

    Examples
    --------
    >>> sensors = Sensors(model, "rig", seed=3)          # doctest: +SKIP
    >>> y = sensors.measure(0.0, x, theta)                # doctest: +SKIP
    """

    def __init__(self, model: CpppmsModel, kind: SensorKind = "ideal", **options):
        if kind not in SENSOR_KINDS:
            raise OptionError(
                f"sensors = {kind!r} is not valid; valid values: {', '.join(SENSOR_KINDS)}"
            )
        if kind == "ideal" and options:
            raise OptionError(
                f"unknown option(s) {sorted(options)} for sensors 'ideal'; it takes none "
                f"(the 'rig' options: {', '.join(RigSensorOptions.names())})"
            )
        self.model = model
        self.kind = kind
        self.options = RigSensorOptions(**options) if kind == "rig" else None
        x, theta = ca.SX.sym("x", 9), ca.SX.sym("theta", 5)
        q, dq = x[:4], x[4:8]
        rates = model.rotation(q).T @ model.jacobian_r(q) @ dq
        T = model.tensions(q, dq, theta)
        #: ``(x, theta) -> (T, body_rates)``: the exact values
        self._exact = BufferedFunction(ca.Function("sensors_exact", [x, theta], [T, rates]))
        self.reset()

    @property
    def gives_state(self) -> bool:
        """Whether a measurement carries the whole state (``Measurement.state``): the
        ideal sensors' do, the rig's do not."""
        return self.kind == "ideal"

    def reset(self) -> None:
        """Start a run afresh: the noise sequence, the bias and the delay line."""
        o = self.options
        self._rng = np.random.default_rng(o.seed if o else 0)
        self.bias = self._rng.uniform(-o.imu_rate_bias, o.imu_rate_bias, 3) if o else np.zeros(3)
        self._held: Measurement | None = None

    def exact(self, t: float, x, theta) -> Measurement:
        """The exact values at plant state ``x`` (9) with winch angles ``theta`` (5).

        Parameters
        ----------
        t : float
            Time (s).
        x : array (9,)
            Plant state (rad, m, rad/s, m/s, Pa).
        theta : array (5,)
            Winch angles (rad).

        Returns
        -------
        Measurement
        """
        x = self.model.check_x(x)
        theta = check_vector("theta", theta, 5)
        T, rates = self._exact(x, theta)
        return Measurement(
            t=float(t), theta=theta.copy(), tensions=T, h1=float(x[3]), pressure=float(x[8]),
            orientation=x[:3].copy(), body_rates=rates, state=x.copy(),
        )  # fmt: skip

    def measure(self, t: float, x, theta) -> Measurement:
        """One sample of the sensors at ``t`` (see :meth:`exact` for the arguments).

        Returns
        -------
        Measurement
            Exact for ``"ideal"``; for ``"rig"`` quantised and noisy (and the previous
            step's sample with ``delay``; the first step repeats its own).
        """
        m = self.exact(t, x, theta)
        o = self.options
        if o is None:
            return m
        rng = self._rng
        step = 2.0 * np.pi / o.encoder_counts
        noisy = Measurement(
            t=m.t,
            theta=np.round(m.theta / step) * step,
            tensions=m.tensions + o.load_cell_sigma * rng.standard_normal(5),
            h1=m.h1 + o.length_sigma * float(rng.standard_normal()),
            pressure=m.pressure + o.pressure_sigma * float(rng.standard_normal()),
            orientation=m.orientation + o.imu_angle_sigma * rng.standard_normal(3),
            body_rates=m.body_rates + self.bias + o.imu_rate_sigma * rng.standard_normal(3),
        )
        if not o.delay:
            return noisy
        held, self._held = self._held, noisy
        return noisy if held is None else held
