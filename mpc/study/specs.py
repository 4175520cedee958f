"""What a study runs: typed controller specs, the study's settings and the TOML
configuration (``[params]``, ``[study]``, ``[sensors]``, ``[controllers.NAME]``).

Every spec is checked when it is made: its kind (:data:`mpc.registry.CONTROLLER_KINDS`),
its options (by the kind's options class: names and values), its estimator
(:data:`ESTIMATORS`); :func:`check_specs` checks them against the settings before any
run.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from cpppms_ocp.config import load_toml, table
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import option, options_class
from cpppms_ocp.params import Params
from cpppms_ocp.references import REFERENCES

from ..estimation import ESTIMATOR_KINDS, SENSOR_KINDS, RigSensorOptions
from ..plant import DEFAULT_SUBSTEP, HOLDS, PlantOptions
from ..registry import CONTROLLER_KINDS, controller_class
from ..simulate import UNCERTAINTIES, SimulationOptions

__all__ = [
    "DEFAULT_CONTROLLERS",
    "ESTIMATORS",
    "ESTIMATOR_SETTLE",
    "OFFSET_FREE_NMPC",
    "RIG_DEAD_ZONE",
    "RIG_ESTIMATOR",
    "RIG_HYSTERESIS",
    "RIG_SENSORS",
    "RIG_WINCH",
    "ControllerSpec",
    "StudyConfig",
    "StudySettings",
    "check_specs",
    "make_controller",
    "resolve_spec",
]

#: The paper's controllers and the tuned configurations (see docs/study.md).
DEFAULT_CONTROLLERS: dict[str, dict[str, Any]] = {
    # the paper's: never offset-free, also when they read an estimator
    "smc (paper)": {"kind": "smc", "offset_free": False},
    "pd (paper)": {"kind": "pd", "offset_free": False},
    # boundary-layer NTSM: inside the layer eps'' + 63 eps' + 900 eps = 0 (30 rad/s, zeta 1.05)
    "smc (tuned)": {
        "kind": "smc",
        "robust": "boundary",
        "C1": 0.05,
        "n_b": [9.0, 0.0, 0.0],
        "delta": 0.01,
    },
    # computed torque with the same natural frequency, critically damped
    "pd (tuned)": {"kind": "pd", "level": "acceleration", "Kp": 900.0, "Kd": 60.0},
    # real-time iteration NMPC (10 ms, N = 20) with the 1 ms tension cascade (docs/nmpc.md)
    "nmpc (rti)": {"kind": "nmpc", "mode": "rti", "horizon": 20, "dt": 0.01},
}

#: the plant's realism in the "rig" study (StudySettings.plant_realism): the muscle's
#: hysteresis (3 % of its force) and the valve's dead zone (0.3 V, 3 % of U_max)
RIG_HYSTERESIS, RIG_DEAD_ZONE = 0.03, 0.3
#: the rig study's winch servos: a 3 ms first-order lag, at most 20 rad/s
RIG_WINCH = {"winch_lag": 3e-3, "winch_rate_limit": 20.0}
#: the rig study's sensors beyond their noise (under the ``[sensors]`` table, which
#: overrides them): the IMU delivered 1 ms late, the support length every 2 ms, the
#: pressure every 5 ms 2 ms late, and zero offsets on the load cells (N)
RIG_SENSORS = {
    "imu_delay": 1e-3,
    "length_period": 2e-3,
    "pressure_period": 5e-3,
    "pressure_delay": 2e-3,
    "load_cell_offset": (2.0, -1.5, 1.0, -0.5, 0.0),
}
#: the rig study's estimator options (under ``[study] estimator_options``): the
#: load cells' offsets estimated after a tare (``tare_samples``), which leaves them
#: with a 0.035 N standard error (200 readings of 0.5 N noise): their prior, 0.05 N
RIG_ESTIMATOR = {"load_cell_offsets": True, "offset_sigma": 0.05}

#: what a controller reads besides the plant (the ``estimator`` key of its spec):
#: the EKF's or the MHE's (RTI, 10 samples) estimate of the state and the
#: disturbance, or, ``"none"``, the measurement as it is (the ideal sensors' state);
#: default "none" on the ideal sensors, "ekf" on the rig
ESTIMATORS = (*ESTIMATOR_KINDS, "none")

#: the offset-free NMPC's valve and winch-rate efforts (:meth:`ControllerSpec.resolve`):
#: with the default's (0.05, 0.02) a 10 % error in the muscle's b or the cables' E
#: drives the offset-free plan into a 20 ms (2-sample) oscillation of the valve or of
#: the cables' internal force (docs/estimation.md)
OFFSET_FREE_NMPC = {"w_U": 2.0, "w_v": 1.0}

#: how long the loop runs before the record starts when a controller reads an
#: estimator and the settings leave t_settle unset (the estimator converges)
ESTIMATOR_SETTLE = 1.0


@dataclass(frozen=True)
class ControllerSpec:
    """One configured controller of a study: its kind, its options and what it reads.

    Attributes
    ----------
    kind : str
        A key of :data:`mpc.registry.CONTROLLER_KINDS` (``"smc"``, ``"pd"``,
        ``"nmpc"``).
    options : dict
        The controller's options (its kind's options class: checked by name and
        value on construction).
    estimator : {"ekf", "mhe", "none"} or None
        What it reads (:data:`ESTIMATORS`); None: the study's default
        (:meth:`resolve`).
    """

    kind: str
    options: dict = field(default_factory=dict)
    estimator: str | None = None

    def __post_init__(self):
        cls = controller_class(self.kind)
        if self.estimator is not None and self.estimator not in ESTIMATORS:
            raise OptionError(
                f"estimator = {self.estimator!r} is not valid; valid: {', '.join(ESTIMATORS)}"
            )
        options = dict(self.options)
        cls.Options.from_mapping(options, owner=f"controller kind {self.kind!r}")
        object.__setattr__(self, "options", options)

    @classmethod
    def of(
        cls, spec: ControllerSpec | Mapping[str, Any], owner: str = "controller"
    ) -> ControllerSpec:
        """``spec`` itself, or a spec from a mapping ``{"kind": ..., "estimator": ...,
        **options}`` (a ``[controllers.NAME]`` table).

        Parameters
        ----------
        spec : ControllerSpec or mapping
            The spec.
        owner : str
            Where it comes from (for the message).

        Returns
        -------
        ControllerSpec
        """
        if isinstance(spec, ControllerSpec):
            return spec
        if not isinstance(spec, Mapping):
            raise OptionError(f"{owner} must be a table with a kind, got {spec!r}")
        data = dict(spec)
        kind = data.pop("kind", None)
        if kind not in CONTROLLER_KINDS:
            raise OptionError(f"{owner} needs kind = one of {', '.join(CONTROLLER_KINDS)}")
        estimator = data.pop("estimator", None)
        try:
            return cls(kind=kind, options=data, estimator=estimator)
        except OptionError as exc:
            raise OptionError(f"{owner}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """``{"kind": ..., **options}`` and the estimator when set (the TOML table)."""
        out = {"kind": self.kind, **copy.deepcopy(self.options)}
        if self.estimator is not None:
            out["estimator"] = self.estimator
        return out

    def replace(self, **changes) -> ControllerSpec:
        """A checked copy with ``kind``, ``estimator`` or ``options`` changed."""
        return dataclasses.replace(self, **changes)

    def resolve(self, settings: StudySettings) -> ControllerSpec:
        """The spec as it runs under ``settings``: its ``estimator`` (default "none"
        on the ideal sensors, "ekf" on the rig), ``offset_free`` (default: True when
        it reads an estimator; the paper's controllers set False), ``winch_lag``
        (default: the plant's, known from the servos' step response) and, for an
        offset-free NMPC, its efforts (:data:`OFFSET_FREE_NMPC`) unless given."""
        est = self.estimator
        if est is None:
            est = "none" if settings.sensors == "ideal" else "ekf"
        options = dict(self.options)
        options.setdefault("offset_free", est != "none")
        lag = settings.plant_realism()["winch_lag"]
        if lag > 0:  # the servos' lag, identified: the commands lead by it
            options.setdefault("winch_lag", lag)
        if self.kind == "nmpc" and options["offset_free"]:
            options = {**OFFSET_FREE_NMPC, **options}
        return ControllerSpec(kind=self.kind, options=options, estimator=est)

    def build(self, model: CpppmsModel):
        """The controller on ``model``."""
        return controller_class(self.kind)(model, **self.options)


def resolve_spec(spec: ControllerSpec | Mapping[str, Any], settings) -> ControllerSpec:
    """:meth:`ControllerSpec.resolve` of ``spec`` (a spec or its mapping).

    Parameters
    ----------
    spec : ControllerSpec or dict
        The spec.
    settings : StudySettings
        The study's settings.

    Returns
    -------
    ControllerSpec
    """
    return ControllerSpec.of(spec).resolve(settings)


def check_specs(controllers: Mapping[str, Any], settings) -> dict[str, ControllerSpec]:
    """Refuse, before any run, a controller that cannot run under ``settings``: an
    unknown kind, option or estimator, ``estimator = "none"`` on the rig's sensors,
    an offset-free controller without an estimator.

    Parameters
    ----------
    controllers : dict
        Name to spec (or its mapping).
    settings : StudySettings
        The study's settings.

    Returns
    -------
    dict
        Name to the resolved spec.
    """
    out = {}
    for name, spec in controllers.items():
        spec = ControllerSpec.of(spec, f"controller {name!r}").resolve(settings)
        if spec.estimator == "none" and settings.sensors != "ideal":
            raise OptionError(
                f"controller {name!r}: estimator = 'none' needs the ideal sensors (it reads "
                f"a whole state), got sensors = {settings.sensors!r}"
            )
        if spec.estimator == "none" and spec.options.get("offset_free", False):
            raise OptionError(
                f"controller {name!r}: offset_free needs an estimator (estimator = 'ekf')"
            )
        out[name] = spec
    return out


def make_controller(model: CpppmsModel, spec: ControllerSpec | Mapping[str, Any]):
    """Build a controller from a spec or ``{"kind": ..., **options}`` (its
    ``estimator`` key, if any, is what it reads, not one of its options).

    Parameters
    ----------
    model : CpppmsModel
        The controller's model.
    spec : ControllerSpec or dict
        ``kind`` (``"smc"``, ``"pd"``, ``"nmpc"``) and that controller's options.

    Returns
    -------
    Controller
    """
    return ControllerSpec.of(spec).build(model)


@options_class
class StudySettings:
    """Settings of a comparison run (the ``[study]`` table), shared by
    :func:`~mpc.study.run_compare`, :func:`~mpc.study.run_rates` and
    :func:`mpc.montecarlo.run_montecarlo`.

    Attributes
    ----------
    t_final : float or None
        Duration (s), in (0, 3600]; ``None``: ``Params.t_final``.
    dt_control : float
        Control step (s), > 0 (docs/spec.md section 6).
    dt_log : float or None
        Logging step (s); ``None``: ``Params.dt_log``.
    hold : {"feedforward", "zoh"}
        Winch command between control instants.
    uncertainty : {"per_step", "per_run", "none"}
        Eq. 55 draws every control step, once per run, or none.
    seed : int
        Seed of the uncertainty draws, >= 0.
    reference : str
        Reference name (:data:`cpppms_ocp.references.REFERENCES`).
    reference_file : str or None
        The plan a ``"plan"`` reference follows (a folder written by ``cpppms plan``).
    reference_start : float
        When a ``"step"`` or ``"plan"`` reference starts moving (s), >= 0.
    substep : float
        RK4 substep of the plant (s), > 0.
    sensors : {"ideal", "rig"}
        ``"ideal"`` (default, the paper's study): the controllers read the plant's
        state. ``"rig"``: they read an EKF's estimate (on the controller's model,
        :class:`mpc.estimation.ExtendedKalmanFilter`) from the rig's sensors
        (:class:`mpc.estimation.RigSensorOptions`, seeded with the run's seed); the
        table gains the estimation rows.
    t_settle : float or None
        The loop runs this long (s) before the record starts
        (:func:`~mpc.simulate.simulate`); ``None`` (default): 1 s for a controller
        that reads an estimator (it converges first, as on a rig), else 0 (the
        paper's start); at most 60 s.
    sensor_options : dict or None
        The rig's sensors (the ``[sensors]`` table): noise levels, encoder counts,
        rates, delays, offsets, dropouts, a fault
        (:class:`mpc.estimation.RigSensorOptions` without ``seed``), over the rig
        study's :data:`RIG_SENSORS`.
    estimator_options : dict or None
        Options of the estimators the controllers read
        (:class:`mpc.estimation.EKFOptions` / :class:`~mpc.estimation.MHEOptions`
        without ``dt`` and ``measurement``), over :data:`RIG_ESTIMATOR` on the rig.
    winch_lag, winch_rate_limit : float or None
        The plant's winch servos (:class:`mpc.plant.Plant`, s and rad/s); ``None``:
        :data:`RIG_WINCH` with the rig's sensors, none with the ideal.
    hysteresis : float or None
        The plant muscle's Bouc-Wen hysteresis, half-height as a fraction of its
        force (:class:`mpc.plant.Plant`); ``None``: 3 % with the rig's sensors, none
        with the ideal.
    valve_dead_zone : float or None
        The plant valve's dead zone (V); ``None``: 0.3 V with the rig's sensors, none
        with the ideal.
    tare_samples : int
        On the rig: the load cells' calibration before each run
        (:meth:`mpc.estimation.Sensors.tare`, that many readings with the cables
        slack), whose mean the estimators subtract
        (``load_cell_zero``); 0: none (then set ``estimator_options.offset_sigma`` to
        the offsets' size, N).
    pose_instants : floats
        The instants of Fig. 19, the platform's poses (s, >= 0, increasing); default
        the paper's 1.6, 3.3, 6.6 and 8.3 s.
    """

    t_final: float | None = option(None, gt=0.0, le=3600.0, unit="s", none_ok=True)
    dt_control: float = option(1e-3, gt=0.0, unit="s")
    dt_log: float | None = option(None, gt=0.0, unit="s", none_ok=True)
    hold: str = option("feedforward", kind="choice", choices=HOLDS)
    uncertainty: str = option("per_step", kind="choice", choices=UNCERTAINTIES)
    seed: int = option(0, kind="int", ge=0)
    reference: str = option("circle", kind="choice", choices=REFERENCES)
    reference_file: str | None = option(None, kind="any", none_ok=True)
    reference_start: float = option(1.0, ge=0.0, unit="s")
    substep: float = option(DEFAULT_SUBSTEP, gt=0.0, unit="s")
    sensors: str = option("ideal", kind="choice", choices=SENSOR_KINDS)
    t_settle: float | None = option(None, ge=0.0, le=60.0, unit="s", none_ok=True)
    sensor_options: dict | None = option(None, kind="mapping", none_ok=True)
    estimator_options: dict | None = option(None, kind="mapping", none_ok=True)
    winch_lag: float | None = option(None, ge=0.0, le=1.0, unit="s", none_ok=True)
    winch_rate_limit: float | None = option(None, gt=0.0, unit="rad/s", none_ok=True)
    hysteresis: float | None = option(None, ge=0.0, lt=0.5, none_ok=True)
    valve_dead_zone: float | None = option(None, ge=0.0, unit="V", none_ok=True)
    tare_samples: int = option(200, kind="int", ge=0)
    pose_instants: tuple[float, ...] = option(
        (1.6, 3.3, 6.6, 8.3), kind="vector", size=None, ge=0.0, unit="s"
    )

    def make_reference(self, model):
        """The run's :class:`~cpppms_ocp.references.Reference`."""
        from cpppms_ocp.references import make_reference

        return make_reference(
            self.reference, h1=model.params.h1_nominal, t_step=self.reference_start,
            file=self.reference_file,
        )  # fmt: skip

    def _check(self) -> None:
        if self.reference == "plan" and not self.reference_file:
            raise OptionError("reference = 'plan' needs reference_file (a cpppms plan folder)")
        if self.reference_file is not None and self.reference != "plan":
            raise OptionError(
                f"reference_file is only read with reference = 'plan', not {self.reference!r}"
            )
        if self.reference_file is not None and not isinstance(self.reference_file, str):
            raise OptionError(f"reference_file = {self.reference_file!r} must be a path")
        t = self.pose_instants
        if any(b <= a for a, b in zip(t, t[1:])):
            raise OptionError(f"pose_instants = {list(t)} s must increase")

    def plant_realism(self) -> dict[str, float]:
        """The plant's realism options (:class:`mpc.plant.Plant`) of these settings:
        ``None`` is on (3 %, 0.3 V) with the rig's sensors, off with the ideal."""
        rig = self.sensors == "rig"
        eta = self.hysteresis if self.hysteresis is not None else (RIG_HYSTERESIS if rig else 0.0)
        dead = self.valve_dead_zone
        dead = dead if dead is not None else (RIG_DEAD_ZONE if rig else 0.0)
        lag = self.winch_lag if self.winch_lag is not None else (
            RIG_WINCH["winch_lag"] if rig else 0.0)  # fmt: skip
        limit = self.winch_rate_limit
        if limit is None and rig and lag > 0:
            limit = RIG_WINCH["winch_rate_limit"]
        return {"hysteresis": eta, "valve_dead_zone": dead, "winch_lag": lag,
                "winch_rate_limit": limit if lag > 0 else None}  # fmt: skip

    def rig_sensor_options(self) -> RigSensorOptions:
        """The rig's sensors of these settings: :data:`RIG_SENSORS` under the
        ``[sensors]`` table (seeded by the run)."""
        return RigSensorOptions(**{**RIG_SENSORS, **(self.sensor_options or {})})

    def estimator_settings(self) -> dict[str, Any]:
        """The estimators' options of these settings (:data:`RIG_ESTIMATOR` on the
        rig, under ``estimator_options``)."""
        base = dict(RIG_ESTIMATOR) if self.sensors == "rig" else {}
        return {**base, **(self.estimator_options or {})}

    def plant_options(self) -> PlantOptions:
        """The plant's options: the substep and :meth:`plant_realism`."""
        return PlantOptions(substep=self.substep, **self.plant_realism())

    def simulation(self, *, seed: int | None = None, t_settle: float = 0.0,
                   progress: bool = False, label: str = "") -> SimulationOptions:  # fmt: skip
        """The options of one run of these settings (``seed`` overrides theirs;
        ``label`` names its progress bar)."""
        return SimulationOptions(
            t_final=self.t_final, dt_control=self.dt_control, dt_log=self.dt_log,
            hold=self.hold, uncertainty=self.uncertainty,
            seed=self.seed if seed is None else seed, substep=self.substep,
            t_settle=t_settle, progress=progress, label=label,
        )  # fmt: skip


@dataclass
class StudyConfig:
    """Parameters, study settings and controllers of a comparison.

    Attributes
    ----------
    params : Params
        The controllers' model's parameters, and the plant's unless ``plant`` is set.
    plant : Params or None
        The plant's parameters when they differ from the model's (a rig whose
        parameters were identified: ``params`` the identified ones, ``plant`` the
        rig's); the ``[plant]`` table.
    study : StudySettings
        Duration, control step, hold, uncertainty, seed, reference.
    controllers : dict
        Name to :class:`ControllerSpec` (a mapping ``{"kind": ..., **options}`` is
        made into one).
    """

    params: Params = field(default_factory=Params)
    study: StudySettings = field(default_factory=StudySettings)
    plant: Params | None = None
    controllers: dict[str, ControllerSpec] = field(
        default_factory=lambda: copy.deepcopy(DEFAULT_CONTROLLERS)
    )

    def __post_init__(self):
        self.controllers = {
            name: ControllerSpec.of(spec, f"controller {name!r}")
            for name, spec in self.controllers.items()
        }

    @property
    def plant_params(self) -> Params:
        """The plant's parameters (``plant``, else ``params``)."""
        return self.plant if self.plant is not None else self.params

    def controller_dicts(self) -> dict[str, dict[str, Any]]:
        """The controllers as their tables (``ControllerSpec.to_dict``)."""
        return {name: spec.to_dict() for name, spec in self.controllers.items()}

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> StudyConfig:
        """Load ``[params]``, ``[plant]``, ``[study]``, ``[sensors]`` and
        ``[controllers.NAME]`` from a TOML file."""
        return cls.from_mapping(load_toml(path), source=str(path))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "config") -> StudyConfig:
        """Build from a mapping of the tables; unknown tables and keys raise
        :class:`~cpppms_ocp.errors.OptionError` naming ``source``."""
        unknown = sorted(set(data) - {"params", "plant", "study", "sensors", "controllers"})
        if unknown:
            raise OptionError(
                f"{source}: unknown table(s) {unknown}; valid: params, plant, study, sensors, "
                f"controllers"
            )
        params = Params.from_mapping(table(data, "params", source))
        plant = Params.from_mapping(table(data, "plant", source)) if "plant" in data else None
        study = StudySettings.from_mapping(table(data, "study", source), owner=f"{source}: [study]")
        sensors = table(data, "sensors", source)
        if sensors:
            if "seed" in sensors:
                raise OptionError(
                    f"{source}: [sensors] seed is not an option here: the noise is seeded "
                    f"with the run's seed ([study] seed)"
                )
            rig = RigSensorOptions.from_mapping(sensors, owner=f"{source}: [sensors]")
            chosen = {k: v for k, v in rig.to_dict().items() if k in sensors}
            study = study.replace(sensor_options=chosen)
        controllers = table(data, "controllers", source) or copy.deepcopy(DEFAULT_CONTROLLERS)
        specs = {}
        for name, c in controllers.items():
            if not isinstance(c, dict):
                raise OptionError(f"{source}: [controllers.{name}] must be a table, got {c!r}")
            specs[name] = ControllerSpec.of(c, f"{source}: controller {name!r}")
        return cls(params=params, study=study, controllers=specs, plant=plant)
