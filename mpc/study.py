"""The comparison study (paper Sections 5-6, Table III, Figs. 11-18).

``run_compare`` runs each configured controller on the eq. 54 circle on the flexible
plant with model uncertainty, and writes the Table III rows (CSV and Markdown), the
figures and every run (NPZ + JSON). ``run_rates`` repeats the comparison over control
steps, holds and PD gain levels (docs/spec.md section 6).

Configuration: a TOML file with optional tables

    [params]       overrides of cpppms_ocp.Params (the plant and the controllers)
    [study]        t_final, dt_control, dt_log, hold, uncertainty, seed, reference
    [controllers.NAME]  kind = "smc" | "pd" | "nmpc" and that controller's options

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
from .estimators import ExtendedKalmanFilter
from .plant import HOLDS
from .sensors import SENSOR_KINDS, Sensors
from .simulate import UNCERTAINTIES, SimulationResult, simulate

__all__ = [
    "DEFAULT_CONTROLLERS",
    "StudyConfig",
    "StudyResult",
    "StudySettings",
    "simulate_settings",
    "slug",
    "make_controller",
    "metrics",
    "run_compare",
    "run_rates",
]

#: The paper's controllers and the tuned configurations (see docs/study.md).
DEFAULT_CONTROLLERS: dict[str, dict[str, Any]] = {
    "smc (paper)": {"kind": "smc"},
    "pd (paper)": {"kind": "pd"},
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
        """Build from a mapping of the three tables; unknown tables and keys raise
        :class:`~cpppms_ocp.errors.OptionError` naming ``source``."""
        unknown = sorted(set(data) - {"params", "study", "controllers"})
        if unknown:
            raise OptionError(
                f"{source}: unknown table(s) {unknown}; valid: params, study, controllers"
            )
        params = Params.from_dict(table(data, "params", source))
        study = StudySettings.from_mapping(table(data, "study", source), owner=f"{source}: [study]")
        controllers = table(data, "controllers", source) or copy.deepcopy(DEFAULT_CONTROLLERS)
        for name, c in controllers.items():
            if not isinstance(c, dict):
                raise OptionError(f"{source}: [controllers.{name}] must be a table, got {c!r}")
            if c.get("kind") not in _KINDS:
                raise OptionError(
                    f"{source}: controller {name!r} needs kind = one of {', '.join(_KINDS)}"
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
    spec = dict(spec)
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
        Errors, extremes, violations, failures, timing, divergence.
    """
    e, de = res.errors()
    T, P = res.tensions, res.pressure
    # the plant's extremes over every control interval when the run recorded them
    T_lo, T_hi = res.metadata.get("tension_range") or (np.min(T), np.max(T))
    P_lo, P_hi = res.metadata.get("pressure_range") or (np.min(P), np.max(P))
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
def simulate_settings(model, controller, settings: StudySettings, *, seed=None, progress=False):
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

    Returns
    -------
    SimulationResult
    """
    s = settings
    run_seed = s.seed if seed is None else seed
    extra = {}
    if s.sensors != "ideal":
        extra = {
            "sensors": Sensors(model, s.sensors, seed=run_seed),
            "estimator": ExtendedKalmanFilter(controller.model, dt=s.dt_control),
        }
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
    runs, mets = {}, {}
    for name, spec in cfg.controllers.items():
        ctrl = make_controller(model, spec)
        res = simulate_settings(model, ctrl, s, progress=progress)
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
