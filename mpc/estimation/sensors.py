"""What a controller measures: the measurement models (issues 15 and 26).

A :class:`Sensors` object turns the plant's state into what the sensors deliver at a
control instant, a :class:`Measurement`:

- ``"ideal"``: the exact values of every sensor at every instant, no noise, no delay
  (the paper-faithful study's full-state feedback reads the state itself);
- ``"rig"``: what such a platform carries (:class:`RigSensorOptions`): winch encoders
  (quantised to whole counts), cable load cells (with a zero offset and a gain
  error each), the support-length sensor, the pressure sensor, and a head IMU giving
  the orientation and the body rates (with a constant bias drawn once per run);
  white Gaussian noise; each sensor group sampled at its own period and delivered
  after its own delay; a sample lost with a given probability (a dropout: NaN, not
  a zero); optionally one faulty channel (stuck, dropped or offset from a given
  time). Everything random is seeded.

Sensor groups (:data:`SENSOR_GROUPS`) share a period and a delay: ``encoders`` (5),
``load_cells`` (5), ``length`` (1), ``pressure`` (1), ``imu`` (6: orientation and
body rates). A group samples at the control instants ``t`` that are whole multiples
of its period (its first sample at the first instant) and delivers each sample
``delay`` seconds later, at the first instant at or after ``t + delay``; a
measurement carries, per group, the newest sample delivered at that instant and the
time it was taken (:attr:`Measurement.taken`), or NaN where none arrived.

Body rates are the head's angular velocity in its own frame,
``omega_b = R(q)^T J_r(q) dq`` (``CpppmsModel.rotation``, ``jacobian_r``). The
support-length rate is not measured: an estimator (:mod:`mpc.estimation`) recovers
it and the other velocities.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal, get_args

import casadi as ca
import numpy as np

from cpppms_ocp.allocation.kernels import check_vector
from cpppms_ocp.compiled import BufferedFunction
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import option, options_class

__all__ = [
    "CHANNELS",
    "CHANNEL_GROUP",
    "FAULT_KINDS",
    "SENSOR_GROUPS",
    "SENSOR_KINDS",
    "Measurement",
    "RigSensorOptions",
    "Sensors",
]

SensorKind = Literal["ideal", "rig"]
SENSOR_KINDS = get_args(SensorKind)
FaultKind = Literal["stuck", "dropped", "offset"]
FAULT_KINDS = get_args(FaultKind)

#: the sensor groups, each with its own period and delay
SENSOR_GROUPS = ("encoders", "load_cells", "length", "pressure", "imu")
#: the channels of :meth:`Measurement.vector` (18), in its order
CHANNELS: tuple[str, ...] = (
    *(f"encoder {i}" for i in range(1, 6)),
    *(f"load cell {i}" for i in range(1, 6)),
    "support length",
    "pressure",
    "IMU alpha", "IMU beta", "IMU gamma",
    "IMU rate x", "IMU rate y", "IMU rate z",
)  # fmt: skip
#: the group (index into :data:`SENSOR_GROUPS`) of each channel
CHANNEL_GROUP: tuple[int, ...] = (0,) * 5 + (1,) * 5 + (2, 3) + (4,) * 6
_GROUP_SLICES = (slice(0, 5), slice(5, 10), slice(10, 11), slice(11, 12), slice(12, 18))


@options_class
class RigSensorOptions:
    """The sensors of the ``"rig"`` measurement model.

    Noise, quantisation and bias:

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
    load_cell_offset : 5 floats
        Zero offset of each load cell (N): it reads ``(1 + gain) T + offset``.
    load_cell_gain : 5 floats
        Relative gain error of each load cell, each in (-0.5, 0.5).

    Timing (per group, :data:`SENSOR_GROUPS`; a period of ``None`` samples at
    every control instant):

    encoder_period, load_cell_period, length_period, pressure_period, imu_period : float or None
        Sample period of the group (s), > 0.
    encoder_delay, load_cell_delay, length_delay, pressure_delay, imu_delay : float
        Delay from taking a sample to delivering it (s), in [0, 1].
    dropout : float
        Probability that a group's sample is lost, in [0, 0.5] (each group and
        sample drawn independently): the measurement then has NaN there.

    Fault injection (one channel of :data:`CHANNELS`, from ``fault_time`` on):

    fault : str
        The faulty channel (e.g. ``"load cell 3"``); ``""`` (default): none.
    fault_kind : {"stuck", "dropped", "offset"}
        It holds the value of its first sample at or after ``fault_time``, delivers
        nothing (NaN), or reads ``fault_size`` more.
    fault_time : float
        When the fault starts (s).
    fault_size : float
        The ``"offset"`` fault's size (the channel's unit).
    seed : int
        Seed of the noise, the bias, the dropouts.
    """

    encoder_counts: int = option(4096, kind="int", ge=1, doc="counts per turn")
    load_cell_sigma: float = option(0.5, ge=0.0, unit="N")
    length_sigma: float = option(1e-4, ge=0.0, unit="m")
    pressure_sigma: float = option(500.0, ge=0.0, unit="Pa")
    imu_angle_sigma: float = option(2e-3, ge=0.0, unit="rad")
    imu_rate_sigma: float = option(0.01, ge=0.0, unit="rad/s")
    imu_rate_bias: float = option(0.01, ge=0.0, unit="rad/s")
    load_cell_offset: tuple[float, ...] = option(
        (0.0,) * 5, kind="vector", size=5, ge=-100.0, le=100.0, unit="N"
    )
    load_cell_gain: tuple[float, ...] = option((0.0,) * 5, kind="vector", size=5, gt=-0.5, lt=0.5)
    encoder_period: float | None = option(None, gt=0.0, le=1.0, unit="s", none_ok=True)
    load_cell_period: float | None = option(None, gt=0.0, le=1.0, unit="s", none_ok=True)
    length_period: float | None = option(None, gt=0.0, le=1.0, unit="s", none_ok=True)
    pressure_period: float | None = option(None, gt=0.0, le=1.0, unit="s", none_ok=True)
    imu_period: float | None = option(None, gt=0.0, le=1.0, unit="s", none_ok=True)
    encoder_delay: float = option(0.0, ge=0.0, le=1.0, unit="s")
    load_cell_delay: float = option(0.0, ge=0.0, le=1.0, unit="s")
    length_delay: float = option(0.0, ge=0.0, le=1.0, unit="s")
    pressure_delay: float = option(0.0, ge=0.0, le=1.0, unit="s")
    imu_delay: float = option(0.0, ge=0.0, le=1.0, unit="s")
    dropout: float = option(0.0, ge=0.0, le=0.5)
    fault: str = option("", kind="any")
    fault_kind: str = option("stuck", kind="choice", choices=FAULT_KINDS)
    fault_time: float = option(0.0, unit="s")
    fault_size: float = option(0.0)
    seed: int = option(0, kind="int", ge=0)

    def _check(self) -> None:
        if not isinstance(self.fault, str) or (self.fault and self.fault not in CHANNELS):
            raise OptionError(
                f"fault = {self.fault!r} is not a channel; valid: '' (none), {', '.join(CHANNELS)}"
            )

    @property
    def periods(self) -> tuple[float | None, ...]:
        """The groups' periods (s; None: every instant), in :data:`SENSOR_GROUPS` order."""
        return (self.encoder_period, self.load_cell_period, self.length_period,
                self.pressure_period, self.imu_period)  # fmt: skip

    @property
    def delays(self) -> tuple[float, ...]:
        """The groups' delays (s), in :data:`SENSOR_GROUPS` order."""
        return (self.encoder_delay, self.load_cell_delay, self.length_delay,
                self.pressure_delay, self.imu_delay)  # fmt: skip

    def sigmas(self) -> np.ndarray:
        """The noise standard deviation of each channel (18, :data:`CHANNELS`): the
        encoders' is their quantisation's, ``step / sqrt(12)`` (rad)."""
        step = 2.0 * math.pi / self.encoder_counts
        return np.r_[
            np.full(5, step / math.sqrt(12.0)), np.full(5, self.load_cell_sigma),
            self.length_sigma, self.pressure_sigma, np.full(3, self.imu_angle_sigma),
            np.full(3, self.imu_rate_sigma),
        ]  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class Measurement:
    """What the sensors deliver at one control instant.

    Each value is the newest sample of its group delivered at ``t`` (taken at
    ``taken`` of its group, earlier by the group's delay), or NaN where none
    arrived: the group does not sample at this instant, its sample was lost, or
    its channel failed.

    Attributes
    ----------
    t : float
        The instant the sample is delivered (s).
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
    taken : ndarray (5,) or None
        When each group's sample was taken (s, :data:`SENSOR_GROUPS` order; NaN:
        none delivered); ``None``: every group at ``t``.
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
    taken: np.ndarray | None = None
    state: np.ndarray | None = None

    def vector(self) -> np.ndarray:
        """``[theta (5), tensions (5), h1, pressure, orientation (3), body_rates (3)]``
        (18, :data:`CHANNELS`), in the units above."""
        return np.concatenate(
            [self.theta, self.tensions, [self.h1, self.pressure], self.orientation,
             self.body_rates]
        )  # fmt: skip

    def taken_times(self) -> np.ndarray:
        """When each group's sample was taken (5, s; NaN: none delivered)."""
        if self.taken is None:
            return np.full(5, float(self.t))
        return np.asarray(self.taken, dtype=float)

    @classmethod
    def from_vector(cls, t: float, v, taken=None, state=None) -> Measurement:
        """The measurement of the 18 values ``v`` (:meth:`vector`) delivered at ``t``."""
        v = np.asarray(v, dtype=float)
        return cls(
            t=float(t), theta=v[0:5].copy(), tensions=v[5:10].copy(), h1=float(v[10]),
            pressure=float(v[11]), orientation=v[12:15].copy(), body_rates=v[15:18].copy(),
            taken=None if taken is None else np.asarray(taken, dtype=float), state=state,
        )  # fmt: skip


class Sensors:
    """A measurement model: what the sensors deliver from the plant's state.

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
    >>> sensors = Sensors(model, "rig", seed=3, pressure_period=0.005)  # doctest: +SKIP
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
        o = self.options
        if o is not None:
            self._fault = CHANNELS.index(o.fault) if o.fault else -1
            self._offset = np.r_[np.zeros(5), o.load_cell_offset, np.zeros(8)]
            self._gain = np.r_[np.zeros(5), o.load_cell_gain, np.zeros(8)]
        self.reset()

    @property
    def gives_state(self) -> bool:
        """Whether a measurement carries the whole state (``Measurement.state``): the
        ideal sensors' do, the rig's do not."""
        return self.kind == "ideal"

    def reset(self) -> None:
        """Start a run afresh: the noise and dropout sequences, the bias, the delay
        lines and the fault."""
        o = self.options
        seeds = np.random.SeedSequence(o.seed if o else 0).spawn(1)
        self._rng = np.random.default_rng(o.seed if o else 0)
        self._drops = np.random.default_rng(seeds[0])
        self.bias = self._rng.uniform(-o.imu_rate_bias, o.imu_rate_bias, 3) if o else np.zeros(3)
        #: samples on their way: (deliver at, group, taken at, values)
        self._line: deque = deque()
        self._stuck: float | None = None

    def tare(self, samples: int = 200) -> tuple[np.ndarray, np.ndarray]:
        """A load-cell calibration before the run: ``samples`` readings of each load
        cell with its cable slack (no tension), their mean and its standard error.

        What a rig does before it tensions its cables: the mean is the zero offset
        each cell adds (``load_cell_offset``) to within ``load_cell_sigma /
        sqrt(samples)``; an estimator subtracts it
        (:attr:`~mpc.estimation.ExtendedKalmanFilter.load_cell_zero`). Its noise is
        drawn from a stream of its own (seeded by ``seed``): the run's readings are
        the same with and without a tare.

        Parameters
        ----------
        samples : int
            Readings per cell, >= 1.

        Returns
        -------
        (ndarray (5,), ndarray (5,))
            The zero offsets (N) and their standard errors (N); zeros for the
            ``"ideal"`` sensors.
        """
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise OptionError(f"samples = {samples!r} must be an int >= 1 (readings per cell)")
        o = self.options
        if o is None:
            return np.zeros(5), np.zeros(5)
        rng = np.random.default_rng(np.random.SeedSequence(o.seed).spawn(2)[1])
        sigma = o.load_cell_sigma
        readings = np.asarray(o.load_cell_offset) + sigma * rng.standard_normal((samples, 5))
        return readings.mean(axis=0), np.full(5, sigma / math.sqrt(samples))

    def exact(self, t: float, x, theta) -> Measurement:
        """The exact values at plant state ``x`` (9) with the winches at ``theta``
        (5): every group sampled and delivered at ``t``.

        Parameters
        ----------
        t : float
            Time (s).
        x : array (9,)
            Plant state (rad, m, rad/s, m/s, Pa).
        theta : array (5,)
            The winches' actual angles (rad).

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
        """What the sensors deliver at ``t`` (see :meth:`exact` for the arguments).

        Returns
        -------
        Measurement
            Exact for ``"ideal"``; for ``"rig"`` quantised, offset and noisy, each
            group's newest sample delivered at ``t`` (module docstring).
        """
        m = self.exact(t, x, theta)
        o = self.options
        if o is None:
            return m
        rng = self._rng
        step = 2.0 * np.pi / o.encoder_counts
        v = m.vector()
        v[0:5] = np.round(v[0:5] / step) * step
        v = v * (1.0 + self._gain) + self._offset
        # the noise of every channel is drawn at every instant (one sequence whatever
        # the periods); a group not sampled does not use its draw
        v[5:10] += o.load_cell_sigma * rng.standard_normal(5)
        v[10] += o.length_sigma * float(rng.standard_normal())
        v[11] += o.pressure_sigma * float(rng.standard_normal())
        v[12:15] += o.imu_angle_sigma * rng.standard_normal(3)
        v[15:18] += self.bias + o.imu_rate_sigma * rng.standard_normal(3)
        t = float(t)
        if self._fault >= 0 and t >= o.fault_time - 1e-12:
            k = self._fault
            if o.fault_kind == "stuck":
                if self._stuck is None:
                    self._stuck = float(v[k])
                v[k] = self._stuck
            elif o.fault_kind == "dropped":
                v[k] = np.nan
            else:
                v[k] += o.fault_size
        lost = self._drops.random(5) < o.dropout
        for g, (period, delay) in enumerate(zip(o.periods, o.delays)):
            if period is not None and abs(t / period - round(t / period)) > 1e-6:
                continue  # not this group's instant
            if lost[g]:
                continue
            self._line.append((t + delay, g, t, v[_GROUP_SLICES[g]].copy()))
        out = np.full(18, np.nan)
        taken = np.full(5, np.nan)
        keep: deque = deque()
        while self._line:
            item = self._line.popleft()
            due, g, when, values = item
            if due <= t + 1e-9:
                if not when < taken[g]:  # the newest delivered sample of the group
                    out[_GROUP_SLICES[g]] = values
                    taken[g] = when
            else:
                keep.append(item)
        self._line = keep
        return Measurement.from_vector(t, out, taken)
