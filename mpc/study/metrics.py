"""The study's metrics of a run and its tables: Table III (Markdown and CSV),
:class:`StudyResult`, and the study's folder (:func:`write_study`)."""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cpppms_ocp.io import atomic_write_json, atomic_write_text
from cpppms_ocp.params import Params
from cpppms_ocp.results import Result, Status, save_folder

from ..simulate import SimulationResult
from .specs import StudyConfig

__all__ = [
    "ESTIMATION_ROWS",
    "METRIC_ROWS",
    "STUDY_FILES",
    "STUDY_FOLDERS",
    "StudyResult",
    "metrics",
    "slug",
    "write_study",
]

#: the files :func:`write_study` writes into its folder (the figures:
#: ``analysis.plots.STUDY_FIGURE_FILES``), and its folders
STUDY_FILES = ("table.md", "table.csv", "metrics.json")
STUDY_FOLDERS = ("runs",)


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
    ("estimation NEES, time-averaged (95 % band of 9 dof: 2.70-19.02)", "estimation_nees", "-"),
    ("estimator updates with a sensor fault", "estimation_fault_updates", "steps"),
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
    # estimation rows only from an estimator that reads the sensors: one that reads
    # the ideal sensors' state (a disturbance observer) estimates no state
    if est and est.get("reads", "sensors") == "sensors":
        t_us = est["update_time_median"]
        out.update(
            estimation_angle_error=est["angle_error_max"],
            estimation_length_error=est["length_error_max"],
            estimation_pressure_error=est["pressure_error_max"],
            estimator_time_median=None if t_us is None else 1e6 * t_us,
            estimation_nees=est.get("nees_mean"),
            estimation_fault_updates=est.get("fault_updates", 0),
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


def write_study(result: StudyResult, out: Path, figures: bool = True) -> list[str]:
    """Write a study into ``out``: ``table.md``, ``table.csv``, ``metrics.json``, the
    runs (``runs/<name>.npz`` and ``.json``) and the figures.

    Parameters
    ----------
    result : StudyResult
        The study.
    out : Path
        The folder (created).
    figures : bool
        Write Figs. 11-18.

    Returns
    -------
    list of str
        The files written.
    """
    out.mkdir(parents=True, exist_ok=True)
    files = []
    atomic_write_text(out / "table.md", result.markdown() + "\n")
    atomic_write_text(out / "table.csv", result.csv())
    files += [str(out / "table.md"), str(out / "table.csv")]
    runs_dir = out / "runs"
    for name, res in result.runs.items():
        files += res.save(runs_dir, slug(name))
    atomic_write_json(
        out / "metrics.json",
        {
            "metrics": result.metrics,
            "study": result.config.study.to_dict(),
            "controllers": result.config.controller_dicts(),
            "params": result.config.params.to_dict(),
            "plant": result.config.plant_params.to_dict(),
        },
    )
    files.append(str(out / "metrics.json"))
    if figures:
        from analysis.plots import study_figures

        files += study_figures(result.runs, out, instants=result.config.study.pose_instants)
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
