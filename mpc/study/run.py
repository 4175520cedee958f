"""Running a study: one run of a spec under the settings, the comparison
(:func:`run_compare`, Table III and Figs. 11-18 of the paper's Sections 5-6) and the
rates study (:func:`run_rates`, docs/spec.md section 6), and writing them."""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

from cpppms_ocp.errors import OptionError
from cpppms_ocp.io import atomic_write_json, atomic_write_text
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import checked_keywords

from ..estimation import ESTIMATOR_KINDS, Sensors
from ..plant import Plant
from ..simulate import SimulationResult, simulate
from .metrics import StudyResult, metrics
from .specs import (
    ESTIMATOR_SETTLE,
    ESTIMATORS,
    ControllerSpec,
    StudyConfig,
    StudySettings,
    check_specs,
)

__all__ = ["RATE_CASES", "RATES_FILES", "run_compare", "run_rates", "simulate_settings"]

#: the files :func:`run_rates` writes
RATES_FILES = ("rates.md", "rates.json")


@checked_keywords
def simulate_settings(
    model: CpppmsModel, controller, settings: StudySettings, *, seed: int | None = None,
    progress: bool = False, estimator: str | None = None, label: str = "",
) -> SimulationResult:  # fmt: skip
    """:func:`~mpc.simulate.simulate` of ``controller`` on ``model`` with ``settings``.

    Parameters
    ----------
    model : CpppmsModel
        The plant.
    controller : Controller
        The controller.
    settings : StudySettings
        Reference, duration, control step, hold, uncertainty, seed, substep.
    seed : int, optional
        Overrides ``settings.seed``.
    progress : bool
        Show a progress bar.
    estimator : {"ekf", "mhe", "none"}, optional
        What the controller reads (:data:`~mpc.study.ESTIMATORS`); default "none" on
        the ideal sensors, "ekf" on the rig's. The estimator reads the state on the
        ideal sensors (a disturbance observer) and the sensors' values on the rig.
    label : str
        The progress bar's label (default the controller's kind).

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
    extra: dict[str, Any] = {"plant": Plant(model, **s.plant_options().to_dict())}
    if kind != "none":
        rig = s.rig_sensor_options()
        ideal = s.sensors == "ideal"
        extra["sensors"] = (
            Sensors(model)
            if ideal
            else Sensors(model, s.sensors, **rig.replace(seed=run_seed).to_dict())
        )
        extra["estimator"] = ESTIMATOR_KINDS[kind](
            controller.model, sensors=rig, **s.estimator_settings(), dt=s.dt_control,
            measurement="state" if ideal else "sensors",
        )  # fmt: skip
        if not ideal and s.tare_samples > 0:  # the load cells' calibration before the run
            extra["estimator"].load_cell_zero = extra["sensors"].tare(s.tare_samples)[0]
    return simulate(
        model,
        controller,
        s.make_reference(model),
        options=s.simulation(seed=run_seed, t_settle=settle, progress=progress, label=label),
        **extra,
    )


def _run_all(cfg: StudyConfig, overrides: dict[str, Any], progress: bool):
    model = CpppmsModel(cfg.params)  # the controllers'
    plant = model if cfg.plant is None else CpppmsModel(cfg.plant)
    s = cfg.study.replace(**overrides)
    specs = check_specs(cfg.controllers, s)
    runs, mets = {}, {}
    for name, spec in specs.items():
        res = simulate_settings(
            plant, spec.build(model), s, progress=progress, estimator=spec.estimator, label=name
        )
        res.metadata["label"] = name
        runs[name] = res
        mets[name] = metrics(res, cfg.plant_params)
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
    ctrls: dict[str, ControllerSpec] = {}
    for name, spec in base.controllers.items():
        ctrls[name] = spec
        if spec.kind == "pd" and name == "pd (paper)":
            options = {**spec.options, "level": "acceleration"}
            ctrls["pd (paper, acceleration level)"] = spec.replace(options=options)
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
