"""The comparison study (paper Sections 5-6, Table III, Figs. 11-18).

``run_compare`` runs each configured controller on the eq. 54 circle on the flexible
plant with model uncertainty, and writes the Table III rows (CSV and Markdown), the
figures and every run (NPZ + JSON). ``run_rates`` repeats the comparison over control
steps, holds and PD gain levels (docs/spec.md section 6).

Configuration: a TOML file with optional tables

    [params]       overrides of cpppms_ocp.Params (the plant and the controllers)
    [study]        t_final, dt_control, dt_log, hold, uncertainty, seed, reference,
                   sensors, t_settle (:class:`StudySettings`)
    [sensors]      the rig's sensors (:class:`mpc.sensors.RigSensorOptions`, without
                   ``seed``: the noise is seeded with the run's seed)
    [controllers.NAME]  kind = "smc" | "pd" | "nmpc", that controller's options, and
                   estimator = "ekf" | "mhe" | "none" (what the controller reads)

Without ``[controllers]`` the defaults are the paper's SMC and PD plus, because the
paper's gains diverge or track poorly on this plant (docs/study.md), a tuned SMC and
a tuned PD.
"""

from __future__ import annotations

import copy
import csv
import io
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cpppms_ocp.config import load_toml, table
from cpppms_ocp.errors import OptionError
from cpppms_ocp.io import atomic_write_json, atomic_write_text
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import checked_keywords, option, options_class
from cpppms_ocp.params import Params
from cpppms_ocp.references import REFERENCES, make_reference
from cpppms_ocp.results import Result, Status, save_folder

from .controllers import PDController, SlidingModeController
from .estimators import ExtendedKalmanFilter, MovingHorizonEstimator
from .plant import HOLDS, Plant
from .sensors import SENSOR_KINDS, RigSensorOptions, Sensors
from .simulate import UNCERTAINTIES, SimulationResult, simulate

__all__ = [
    "DEFAULT_CONTROLLERS",
    "ESTIMATORS",
    "OFFSET_FREE_NMPC",
    "resolve_spec",
    "StudyConfig",
    "StudyResult",
    "StudySettings",
    "check_specs",
    "simulate_settings",
    "split_spec",
    "slug",
    "make_controller",
    "metrics",
    "run_compare",
    "run_rates",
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

_KINDS = ("smc", "pd", "nmpc")

#: the plant's realism in the "rig" study (StudySettings.plant_realism): the muscle's
#: hysteresis (3 % of its force) and the valve's dead zone (0.3 V, 3 % of U_max)
RIG_HYSTERESIS, RIG_DEAD_ZONE = 0.03, 0.3

#: what a controller reads besides the plant (the ``estimator`` key of its spec):
#: the EKF's or the MHE's (RTI, 10 samples) estimate of the state and the
#: disturbance, or, ``"none"``, the measurement as it is (the ideal sensors' state);
#: default "none" on the ideal sensors, "ekf" on the rig
ESTIMATORS = ("ekf", "mhe", "none")

#: the offset-free NMPC's valve and winch-rate efforts (resolve_spec): with the
#: default's (0.05, 0.02) a 10 % error in the muscle's b or the cables' E drives the
#: offset-free plan into a 20 ms (2-sample) oscillation of the valve or of the
#: cables' internal force (docs/estimation.md)
OFFSET_FREE_NMPC = {"w_U": 2.0, "w_v": 1.0}

#: how long the loop runs before the record starts when a controller reads an
#: estimator and the settings leave t_settle unset (the estimator converges)
ESTIMATOR_SETTLE = 1.0


def resolve_spec(spec: dict[str, Any], settings) -> dict[str, Any]:
    """A controller spec as it runs under ``settings``: its ``estimator`` (default
    "none" on the ideal sensors, "ekf" on the rig), ``offset_free`` (default: True
    when it reads an estimator; the paper's controllers set False) and, for an
    offset-free NMPC, its efforts (:data:`OFFSET_FREE_NMPC`) unless given.

    Parameters
    ----------
    spec : dict
        ``{"kind": ..., **options}``.
    settings : StudySettings
        The study's settings.

    Returns
    -------
    dict
        A new spec with ``estimator`` and ``offset_free`` set.
    """
    spec = dict(spec)
    est = spec.get("estimator")
    if est is None:
        est = "none" if settings.sensors == "ideal" else "ekf"
    spec["estimator"] = est
    spec.setdefault("offset_free", est != "none")
    if spec.get("kind") == "nmpc" and spec["offset_free"]:
        spec = {**OFFSET_FREE_NMPC, **spec}
    return spec


def check_specs(controllers: dict[str, dict[str, Any]], settings) -> None:
    """Refuse, before any run, a controller that cannot run under ``settings``: an
    unknown kind or estimator, ``estimator = "none"`` on the rig's sensors, an
    offset-free controller without an estimator.

    Parameters
    ----------
    controllers : dict
        Name to spec.
    settings : StudySettings
        The study's settings.
    """
    for name, spec in controllers.items():
        if spec.get("kind") not in _KINDS:
            raise OptionError(f"controller {name!r} needs kind = one of {', '.join(_KINDS)}")
        split_spec(spec)  # a valid estimator
        spec = resolve_spec(spec, settings)
        est = spec["estimator"]
        if est == "none" and settings.sensors != "ideal":
            raise OptionError(
                f"controller {name!r}: estimator = 'none' needs the ideal sensors (it reads "
                f"a whole state), got sensors = {settings.sensors!r}"
            )
        if est == "none" and spec.get("offset_free", False):
            raise OptionError(
                f"controller {name!r}: offset_free needs an estimator (estimator = 'ekf')"
            )


def split_spec(spec: dict[str, Any]) -> tuple[dict[str, Any], str | None]:
    """A controller spec without its ``estimator`` key, and that key (None: unset).

    Parameters
    ----------
    spec : dict
        ``{"kind": ..., "estimator": ..., **options}``.

    Returns
    -------
    (dict, str or None)
    """
    spec = dict(spec)
    est = spec.pop("estimator", None)
    if est is not None and est not in ESTIMATORS:
        raise OptionError(f"estimator = {est!r} is not valid; valid: {', '.join(ESTIMATORS)}")
    return spec, est


@options_class
class StudySettings:
    """Settings of a comparison run (the ``[study]`` table), shared by
    :func:`run_compare`, :func:`run_rates` and :func:`mpc.montecarlo.run_montecarlo`.

    Attributes
    ----------
    t_final : float or None
        Duration (s), > 0; ``None``: ``Params.t_final``.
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
    substep : float
        RK4 substep of the plant (s), > 0.
    sensors : {"ideal", "rig"}
        ``"ideal"`` (default, the paper's study): the controllers read the plant's
        state. ``"rig"``: they read an EKF's estimate (on the controller's model,
        :class:`mpc.estimators.ExtendedKalmanFilter`) from the rig's sensors
        (:class:`mpc.sensors.RigSensorOptions`, seeded with the run's seed); the table
        gains the estimation rows.
    t_settle : float or None
        The loop runs this long (s) before the record starts
        (:func:`~mpc.simulate.simulate`); ``None`` (default): 1 s for a controller
        that reads an estimator (it converges first, as on a rig), else 0 (the
        paper's start).
    sensor_options : dict or None
        The rig's sensors (the ``[sensors]`` table): noise levels, encoder counts,
        delay (:class:`mpc.sensors.RigSensorOptions` without ``seed``).
    hysteresis : float or None
        The plant muscle's Bouc-Wen hysteresis, half-height as a fraction of its
        force (:class:`mpc.plant.Plant`); ``None``: 3 % with the rig's sensors, none
        with the ideal.
    valve_dead_zone : float or None
        The plant valve's dead zone (V); ``None``: 0.3 V with the rig's sensors, none
        with the ideal.
    """

    t_final: float | None = option(None, gt=0.0, unit="s", none_ok=True)
    dt_control: float = option(1e-3, gt=0.0, unit="s")
    dt_log: float | None = option(None, gt=0.0, unit="s", none_ok=True)
    hold: str = option("feedforward", kind="choice", choices=HOLDS)
    uncertainty: str = option("per_step", kind="choice", choices=UNCERTAINTIES)
    seed: int = option(0, kind="int", ge=0)
    reference: str = option("circle", kind="choice", choices=REFERENCES)
    substep: float = option(2.5e-4, gt=0.0, unit="s")
    sensors: str = option("ideal", kind="choice", choices=SENSOR_KINDS)
    t_settle: float | None = option(None, ge=0.0, unit="s", none_ok=True)
    sensor_options: dict | None = option(None, kind="mapping", none_ok=True)
    hysteresis: float | None = option(None, ge=0.0, lt=0.5, none_ok=True)
    valve_dead_zone: float | None = option(None, ge=0.0, unit="V", none_ok=True)

    def plant_realism(self) -> dict[str, float]:
        """The plant's realism options (:class:`mpc.plant.Plant`) of these settings:
        ``None`` is on (3 %, 0.3 V) with the rig's sensors, off with the ideal."""
        rig = self.sensors == "rig"
        eta = self.hysteresis if self.hysteresis is not None else (RIG_HYSTERESIS if rig else 0.0)
        dead = self.valve_dead_zone
        dead = dead if dead is not None else (RIG_DEAD_ZONE if rig else 0.0)
        return {"hysteresis": eta, "valve_dead_zone": dead}


@dataclass
class StudyConfig:
    """Parameters, study settings and controllers of a comparison.

    Attributes
    ----------
    params : Params
        The plant's and the controllers' parameters.
    study : StudySettings
        Duration, control step, hold, uncertainty, seed, reference.
    controllers : dict
        Name to ``{"kind": "smc" | "pd" | "nmpc", **options}``.
    """

    params: Params = field(default_factory=Params)
    study: StudySettings = field(default_factory=StudySettings)
    controllers: dict[str, dict[str, Any]] = field(
        default_factory=lambda: copy.deepcopy(DEFAULT_CONTROLLERS)
    )

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> StudyConfig:
        """Load ``[params]``, ``[study]`` and ``[controllers.NAME]`` from a TOML file."""
        return cls.from_dict(load_toml(path), source=str(path))

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> StudyConfig:
        """Build from a mapping of the tables; unknown tables and keys raise
        :class:`~cpppms_ocp.errors.OptionError` naming ``source``."""
        unknown = sorted(set(data) - {"params", "study", "sensors", "controllers"})
        if unknown:
            raise OptionError(
                f"{source}: unknown table(s) {unknown}; valid: params, study, sensors, controllers"
            )
        params = Params.from_dict(table(data, "params", source))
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
        for name, c in controllers.items():
            if not isinstance(c, dict):
                raise OptionError(f"{source}: [controllers.{name}] must be a table, got {c!r}")
            if c.get("kind") not in _KINDS:
                raise OptionError(
                    f"{source}: controller {name!r} needs kind = one of {', '.join(_KINDS)}"
                )
            if c.get("estimator", "none") not in ESTIMATORS:
                raise OptionError(
                    f"{source}: controller {name!r}: estimator = {c['estimator']!r} is not "
                    f"valid; valid: {', '.join(ESTIMATORS)}"
                )
        return cls(params=params, study=study, controllers=controllers)


def make_controller(model: CpppmsModel, spec: dict[str, Any]):
    """Build a controller from ``{"kind": ..., **options}``.

    Parameters
    ----------
    model : CpppmsModel
        The controller's model.
    spec : dict
        ``kind`` (``"smc"``, ``"pd"``, ``"nmpc"``) and that controller's options.

    Returns
    -------
    Controller or NMPCController
    """
    spec, _ = split_spec(spec)
    kind = spec.pop("kind", None)
    if kind == "smc":
        return SlidingModeController(model, **spec)
    if kind == "pd":
        return PDController(model, **spec)
    if kind == "nmpc":
        from .nmpc import NMPCController

        return NMPCController(model, **spec)
    raise OptionError(f"kind = {kind!r} is not valid; valid kinds: {', '.join(_KINDS)}")


# ----------------------------------------------------------------------------- metrics
METRIC_ROWS = (
    ("max angle error", "max_angle_error", "rad"),
    ("max angle-rate error", "max_angle_rate_error", "rad/s"),
    ("max length error", "max_length_error", "m"),
    ("max length-rate error", "max_length_rate_error", "m/s"),
    ("RMS angle error", "rms_angle_error", "rad"),
    ("RMS length error", "rms_length_error", "m"),
    ("min tension", "min_tension", "N"),
    ("max tension", "max_tension", "N"),
    ("min pressure", "min_pressure", "Pa"),
    ("max pressure", "max_pressure", "Pa"),
    ("tension bound violation", "tension_violation", "N"),
    ("pressure bound violation", "pressure_violation", "Pa"),
    ("allocation failures", "alloc_failures", "steps"),
    ("step (or solve) time median", "step_time_median", "µs"),
    ("step (or solve) time p99", "step_time_p99", "µs"),
    ("step (or solve) time max", "step_time_max", "µs"),
)

#: rows of the runs that read an estimate (``StudySettings.sensors = "rig"``): the
#: largest estimation errors after the first second and the median update time
ESTIMATION_ROWS = (
    ("max angle estimation error", "estimation_angle_error", "rad"),
    ("max length estimation error", "estimation_length_error", "m"),
    ("max pressure estimation error", "estimation_pressure_error", "Pa"),
    ("estimator update time median", "estimator_time_median", "µs"),
)


def metrics(res: SimulationResult, params: Params) -> dict[str, Any]:
    """Table III metrics and more of one run.

    Parameters
    ----------
    res : SimulationResult
        The run.
    params : Params
        Bounds of the violation rows.

    Returns
    -------
    dict
        Errors, extremes, violations, failures, timing, divergence. A run that
        diverged before its record started (``t_settle``) has NaN errors.
    """
    e, de = res.errors()
    if not len(e):
        e = de = np.full((1, 4), np.nan)
    T, P = res.tensions, res.pressure
    nan2 = (np.nan, np.nan)
    # the plant's extremes over every control interval when the run recorded them
    T_lo, T_hi = res.metadata.get("tension_range") or ((np.min(T), np.max(T)) if T.size else nan2)
    P_lo, P_hi = res.metadata.get("pressure_range") or ((np.min(P), np.max(P)) if P.size else nan2)
    # an optimising controller reports its solves; others the wall time of each step
    solves = np.asarray(res.metadata.get("solve_times") or [], dtype=float)
    st = solves * 1e6 if solves.size else res.step_time * 1e6
    st = st if st.size else np.array([np.nan])
    out = {
        "max_angle_error": float(np.max(np.abs(e[:, :3]))),
        "max_angle_rate_error": float(np.max(np.abs(de[:, :3]))),
        "max_length_error": float(np.max(np.abs(e[:, 3]))),
        "max_length_rate_error": float(np.max(np.abs(de[:, 3]))),
        "rms_angle_error": float(np.sqrt(np.mean(e[:, :3] ** 2))),
        "rms_length_error": float(np.sqrt(np.mean(e[:, 3] ** 2))),
        "min_tension": float(T_lo),
        "max_tension": float(T_hi),
        "min_pressure": float(P_lo),
        "max_pressure": float(P_hi),
        "tension_violation": float(max(0.0, params.f_min - T_lo, T_hi - params.f_max)),
        "pressure_violation": float(max(0.0, params.P_min - P_lo, P_hi - params.P_max)),
        "alloc_failures": int(res.alloc_failures),
        "step_time_median": float(np.median(st)),
        "step_time_p99": float(np.percentile(st, 99)),
        "step_time_max": float(np.max(st)),
        "diverged": bool(res.diverged),
        "diverged_at": res.diverged_at,
        "reason": res.reason,
    }
    est = res.metadata.get("estimation")
    if est:
        t_us = est["update_time_median"]
        out.update(
            estimation_angle_error=est["angle_error_max"],
            estimation_length_error=est["length_error_max"],
            estimation_pressure_error=est["pressure_error_max"],
            estimator_time_median=None if t_us is None else 1e6 * t_us,
        )
    return out


@dataclass(kw_only=True)
class StudyResult(Result):
    """Runs and metrics of a comparison.

    Attributes
    ----------
    runs : dict
        Controller name to :class:`~mpc.simulate.SimulationResult`.
    metrics : dict
        Controller name to its :func:`metrics`.
    config : StudyConfig
        What was run.
    files : list of str
        Files written by :meth:`save`.
    """

    runs: dict[str, SimulationResult]
    metrics: dict[str, dict[str, Any]]
    config: StudyConfig
    files: list[str] = field(default_factory=list)

    @property
    def status(self) -> Status:
        """COMPLETED: every run went to its end or was stopped as diverged."""
        return Status.COMPLETED

    def summary(self) -> str:
        """Table III (Markdown)."""
        return self.markdown()

    def save(self, folder, figures: bool = True) -> list[str]:
        """Write the table, metrics, runs and (optionally) figures into ``folder``."""
        return write_study(self, save_folder(folder), figures=figures)

    def table(self, numeric: bool = False) -> tuple[list[str], list[list]]:
        """Header and rows of the Table III comparison (plus RMS, bounds, timing).

        The first row is each run's outcome (``ran to the end`` or where and why it
        diverged); the metrics of a diverged run are those up to its divergence, its
        extremes included.

        Parameters
        ----------
        numeric : bool
            Metric cells as numbers (full precision; ``None`` where undefined) instead
            of display text.

        Returns
        -------
        (list of str, list of list)
        """
        names = list(self.metrics)
        header = ["metric", "unit", *names]
        rows: list[list] = [["outcome", "-", *(_outcome(self.metrics[n]) for n in names)]]
        estimated = any("estimation_angle_error" in self.metrics[n] for n in names)
        for label, key, unit in METRIC_ROWS + (ESTIMATION_ROWS if estimated else ()):
            row = [label, unit]
            for n in names:
                v = self.metrics[n].get(key)
                row.append(_number(v) if numeric else _cell(key, v))
            rows.append(row)
        # (e_s - e_p) / e_p between each SMC and PD of the same tag
        for s_name, p_name in _pairs(names):
            for label, key, _ in METRIC_ROWS[:4]:
                ms, mp = self.metrics[s_name], self.metrics[p_name]
                if ms["diverged"] or mp["diverged"]:
                    val = None if numeric else "n/a (diverged)"
                else:
                    ratio = (ms[key] - mp[key]) / mp[key]
                    val = ratio if numeric else f"{ratio:+.2f}"
                row = [f"({label}) (e_s - e_p)/e_p: {s_name} vs {p_name}", "-"]
                row += [val if n == s_name else (None if numeric else "") for n in names]
                rows.append(row)
        return header, rows

    def markdown(self) -> str:
        """Table III as Markdown (display precision)."""
        header, rows = self.table()
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)

    def csv(self) -> str:
        """Table III as CSV: the outcome row is text, every metric cell a number
        (full precision) or empty."""
        header, rows = self.table(numeric=True)
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(header)
        for r in rows:
            w.writerow(["" if v is None else (repr(v) if isinstance(v, float) else v) for v in r])
        return buf.getvalue()


def _outcome(m: dict[str, Any]) -> str:
    if m["diverged"]:
        return f"diverged at t = {m['diverged_at']:.3f} s: {m['reason']}"
    return "ran to the end"


def _number(v):
    if v is None or isinstance(v, bool):
        return None if v is None else int(v)
    return v if isinstance(v, int) else float(v)


def _cell(key: str, v) -> str:
    if v is None:
        return "-"
    if isinstance(v, int):
        return str(v)
    if not np.isfinite(v):
        return "n/a (no record)"  # the run diverged before its record started
    if key.endswith("pressure") or key in ("pressure_violation", "estimation_pressure_error"):
        return f"{v:.0f}"
    if key.startswith(("step_time", "estimator_time")):
        return f"{v:.1f}"
    if key.endswith("tension") or key == "tension_violation":
        return f"{v:.2f}"
    return f"{v:.3g}"


def _pairs(names: list[str]) -> list[tuple[str, str]]:
    out = []
    for n in names:
        if n.startswith("smc"):
            tag = n[3:]
            if f"pd{tag}" in names:
                out.append((n, f"pd{tag}"))
    return out


# ----------------------------------------------------------------------------- runs
@checked_keywords
def simulate_settings(
    model, controller, settings: StudySettings, *, seed=None, progress=False, estimator=None
):
    """:func:`~mpc.simulate.simulate` of ``controller`` on ``model`` with ``settings``.

    Parameters
    ----------
    model : CpppmsModel
        The plant.
    controller : Controller or NMPCController
        The controller.
    settings : StudySettings
        Reference, duration, control step, hold, uncertainty, seed, substep.
    seed : int, optional
        Overrides ``settings.seed``.
    progress : bool
        Show a progress bar.
    estimator : {"ekf", "mhe", "none"}, optional
        What the controller reads (:data:`ESTIMATORS`); default "none" on the ideal
        sensors, "ekf" on the rig's. The estimator reads the state on the ideal
        sensors (a disturbance observer) and the sensors' values on the rig.

    Returns
    -------
    SimulationResult
    """
    s = settings
    run_seed = s.seed if seed is None else seed
    kind = estimator if estimator is not None else ("none" if s.sensors == "ideal" else "ekf")
    if kind not in ESTIMATORS:
        raise OptionError(f"estimator = {kind!r} is not valid; valid: {', '.join(ESTIMATORS)}")
    if kind == "none" and s.sensors != "ideal":
        raise OptionError(
            f"estimator = 'none' needs the ideal sensors (the controllers read a whole "
            f"state), got sensors = {s.sensors!r}"
        )
    settle = s.t_settle if s.t_settle is not None else (ESTIMATOR_SETTLE if kind != "none" else 0.0)
    extra: dict[str, Any] = {
        "t_settle": settle,
        "plant": Plant(model, substep=s.substep, **s.plant_realism()),
    }
    if kind in ("ekf", "mhe"):
        rig = RigSensorOptions(**(s.sensor_options or {}))
        ideal = s.sensors == "ideal"
        sensors = (
            Sensors(model)
            if ideal
            else Sensors(model, s.sensors, **rig.replace(seed=run_seed).to_dict())
        )
        extra["sensors"] = sensors
        estimator_class = ExtendedKalmanFilter if kind == "ekf" else MovingHorizonEstimator
        extra["estimator"] = estimator_class(
            controller.model, sensors=rig, dt=s.dt_control,
            measurement="state" if ideal else "sensors",
        )  # fmt: skip
    return simulate(
        model,
        controller,
        make_reference(s.reference, h1=model.params.h1_nominal),
        s.t_final,
        s.dt_control,
        dt_log=s.dt_log,
        hold=s.hold,
        uncertainty=s.uncertainty,
        seed=run_seed,
        substep=s.substep,
        progress=progress,
        **extra,
    )


def _run_all(cfg: StudyConfig, overrides: dict[str, Any], progress: bool):
    model = CpppmsModel(cfg.params)
    s = cfg.study.replace(**overrides)
    check_specs(cfg.controllers, s)
    runs, mets = {}, {}
    for name, spec in cfg.controllers.items():
        spec = resolve_spec(spec, s)
        ctrl = make_controller(model, spec)
        res = simulate_settings(model, ctrl, s, progress=progress, estimator=split_spec(spec)[1])
        res.metadata["label"] = name
        runs[name] = res
        mets[name] = metrics(res, cfg.params)
    return runs, mets


@checked_keywords
def run_compare(
    config: StudyConfig | None = None,
    out: str | os.PathLike | None = None,
    *,
    progress: bool = False,
    figures: bool = True,
) -> StudyResult:
    """Run the comparison; with ``out`` write table, figures and runs there.

    Parameters
    ----------
    config : StudyConfig, optional
        Parameters, settings and controllers (default: the paper's study).
    out : path, optional
        Folder for the table, figures and runs.
    progress : bool
        Show progress bars.
    figures : bool
        Write the figures.

    Returns
    -------
    StudyResult
    """
    cfg = config or StudyConfig()
    runs, mets = _run_all(cfg, {}, progress)
    result = StudyResult(runs=runs, metrics=mets, config=cfg)
    if out is not None:
        result.files = result.save(out, figures=figures)
    return result


def write_study(result: StudyResult, out: Path, figures: bool = True) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    files = []
    atomic_write_text(out / "table.md", result.markdown() + "\n")
    atomic_write_text(out / "table.csv", result.csv())
    files += [str(out / "table.md"), str(out / "table.csv")]
    runs_dir = out / "runs"
    for name, res in result.runs.items():
        files.append(res.save(runs_dir, slug(name))[0])
    atomic_write_json(
        out / "metrics.json",
        {
            "metrics": result.metrics,
            "study": result.config.study.to_dict(),
            "controllers": result.config.controllers,
            "params": result.config.params.to_dict(),
        },
    )
    files.append(str(out / "metrics.json"))
    if figures:
        from analysis.plots import study_figures

        files += study_figures(result.runs, out)
    return files


def slug(name: str) -> str:
    """A file-name stem for a controller name (``"smc (paper)"`` -> ``"smc__paper"``).

    Parameters
    ----------
    name : str
        The name.

    Returns
    -------
    str
    """
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")


RATE_CASES = (
    (1e-3, "feedforward"),
    (1e-3, "zoh"),
    (1e-2, "feedforward"),
    (1e-2, "zoh"),
)


@checked_keywords
def run_rates(
    config: StudyConfig | None = None,
    out: str | os.PathLike | None = None,
    *,
    progress: bool = False,
) -> dict[str, Any]:
    """Comparison at control steps 1 ms and 10 ms, each with ZOH and feed-forward,
    with PD read at the force and at the acceleration level (docs/spec.md section 6).

    Parameters
    ----------
    config : StudyConfig, optional
        Parameters, settings and controllers.
    out : path, optional
        Folder for ``rates.md`` and ``rates.json``.
    progress : bool
        Show progress bars.

    Returns
    -------
    dict
        ``rows`` and the ``markdown`` table.
    """
    base = config or StudyConfig()
    cfg = copy.deepcopy(base)
    ctrls = {}
    for name, spec in base.controllers.items():
        ctrls[name] = spec
        if spec.get("kind") == "pd" and name == "pd (paper)":
            ctrls["pd (paper, acceleration level)"] = {**spec, "level": "acceleration"}
    cfg.controllers = ctrls
    rows = []
    for dt, hold in RATE_CASES:
        runs, mets = _run_all(cfg, {"dt_control": dt, "hold": hold}, progress)
        for name, m in mets.items():
            rows.append({"controller": name, "dt_control": dt, "hold": hold, **m})
    header = [
        "controller",
        "dt_control (s)",
        "hold",
        "max angle error (rad)",
        "max length error (m)",
        "min/max tension (N)",
        "outcome",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        outcome = (
            f"diverged at t = {r['diverged_at']:.3f} s: {r['reason']}"
            if r["diverged"]
            else "ran to the end"
        )
        lines.append(
            f"| {r['controller']} | {r['dt_control']:g} | {r['hold']} | "
            f"{r['max_angle_error']:.3g} | {r['max_length_error']:.3g} | "
            f"{r['min_tension']:.1f} / {r['max_tension']:.1f} | {outcome} |"
        )
    table = "\n".join(lines)
    if out is not None:
        out = Path(out)
        atomic_write_text(out / "rates.md", table + "\n")
        atomic_write_json(out / "rates.json", {"rows": rows})
    return {"rows": rows, "markdown": table}
