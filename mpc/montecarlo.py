"""Monte-Carlo robustness study: many closed-loop runs under independent uncertainty
seeds and perturbed plant parameters, on a local pool or a Dask cluster.

Each run is one task: the controller is built from the *nominal* parameters, the
plant from parameters perturbed uniformly by +-fraction (seeded), and the eq. 54 study
runs with the run's own uncertainty seed. Every finished run is written at once as
``runs/<controller>_seed<seed>_<hash>.json`` (atomically); a sweep started again
with the same configuration skips what exists: the file name holds a hash of the
run's whole resolved configuration (:func:`run_key`), so changed settings, gains, a
reference or a code version give new runs. A run that raises, or whose worker dies,
is written with ``status = "error"`` and its error, and is retried by the next
sweep; an unreadable run file is named in a warning and recomputed.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import os
import time
import warnings
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cpppms_ocp._version import __version__
from cpppms_ocp.config import load_toml
from cpppms_ocp.errors import OptionError
from cpppms_ocp.executor import Executor, SerialExecutor
from cpppms_ocp.io import atomic_write_json, atomic_write_text, json_default
from cpppms_ocp.options import checked_keywords, reject_unknown_keywords
from cpppms_ocp.params import Params
from cpppms_ocp.results import Result, Status, save_folder

__all__ = [
    "SWEEP_FILES",
    "ALIASES",
    "DEFAULT_PERTURB",
    "MonteCarloResult",
    "MonteCarloTask",
    "perturbed_params",
    "run_montecarlo",
    "run_key",
    "run_task",
]

#: +-10 % on the cable stiffness E A_a (through E), k_s, m_u (with the inertia), the
#: muscle's a and b, and the valve area.
DEFAULT_PERTURB: dict[str, float] = {
    "E": 0.10,
    "k_s": 0.10,
    "m_u": 0.10,
    "a": 0.10,
    "b": 0.10,
    "A_e": 0.10,
}

#: the files a sweep writes into its folder (and its run records into ``runs/``)
SWEEP_FILES = ("summary.md", "runs.csv", "montecarlo_box.png")

#: command-line names of the study's controllers
ALIASES = {
    "smc": "smc (paper)",
    "pd": "pd (paper)",
    "smc-tuned": "smc (tuned)",
    "pd-tuned": "pd (tuned)",
    "nmpc": "nmpc",
}
TABLE_METRICS = (
    ("max_angle_error", "rad"),
    ("max_angle_rate_error", "rad/s"),
    ("max_length_error", "m"),
    ("max_length_rate_error", "m/s"),
    ("tension_violation", "N"),
    ("pressure_violation", "Pa"),
)
#: the summary's further columns when the runs read an estimator (runs.csv keeps its
#: columns)
ESTIMATION_METRICS = (
    ("estimation_angle_error", "rad"),
    ("estimation_length_error", "m"),
    ("estimation_pressure_error", "Pa"),
    ("estimator_time_median", "µs"),
    ("estimation_nees", "-"),
    ("estimation_fault_updates", "steps"),
)


#: fields that are not perturbed (vectors and the cable law)
_FIXED = ("phi", "inertia", "smc_C1", "smc_nb", "cable_law")


def perturbed_params(nominal: Params, perturb: dict[str, float], seed: int) -> tuple[Params, dict]:
    """Plant parameters with each named field scaled by ``1 + U(-f, f)`` (seeded).

    A perturbed ``m_u`` scales the inertia by the same factor.

    Parameters
    ----------
    nominal : Params
        The nominal parameters.
    perturb : dict
        Field name to fraction f (e.g. ``{"E": 0.1}``).
    seed : int
        Seed of ``numpy.random.default_rng``.

    Returns
    -------
    (Params, dict)
        The perturbed parameters and the factor of each field.
    """
    perturb = check_perturb(perturb)
    rng = np.random.default_rng([seed, 7919])
    factors = {}
    changes: dict[str, Any] = {}
    for name in sorted(perturb):
        f = perturb[name]
        factors[name] = float(1.0 + rng.uniform(-f, f))
        changes[name] = getattr(nominal, name) * factors[name]
    if "m_u" in factors:
        changes["inertia"] = tuple(v * factors["m_u"] for v in nominal.inertia)
    return nominal.replace(**changes), factors


def run_key(controller: str, seed: int, config: dict[str, Any]) -> str:
    """The run file's name: controller, seed and a hash of everything that determines
    the run (``config``: controller options, nominal and plant parameters, study
    settings, perturbation, code version), so a resumed sweep never reuses a run made
    under other settings.

    Parameters
    ----------
    controller : str
        Controller name.
    seed : int
        Uncertainty seed.
    config : dict
        The run's whole resolved configuration (JSON-serialisable).

    Returns
    -------
    str
    """
    text = json.dumps(config, sort_keys=True, default=json_default)
    h = hashlib.sha256(text.encode()).hexdigest()[:16]
    from .study import slug

    return f"{slug(controller)}_seed{seed:05d}_{h}"


def _load_record(path: Path, key: str) -> dict[str, Any] | None:
    """A finished run's record, or None when it must be (re)computed: missing, a
    failed run (retried), or a corrupt file (named in a warning, recomputed)."""
    try:
        rec = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        warnings.warn(f"run file {path} is unreadable ({exc}); recomputing it", stacklevel=3)
        return None
    if not isinstance(rec, dict) or rec.get("key") != key or "status" not in rec:
        warnings.warn(f"run file {path} is not a run record of {key}; recomputing it", stacklevel=3)
        return None
    if rec["status"] == Status.ERROR.value:
        return None  # a failed run is retried
    return rec


# ----------------------------------------------------------------------------- worker
# models and controllers a worker reuses across its tasks (bounded: a long sweep over
# many perturbed plants must not grow without limit)
_CACHE: OrderedDict[str, Any] = OrderedDict()
_CACHE_SIZE = 16


def _cached(key: str, make):
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    value = _CACHE[key] = make()
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return value


@reject_unknown_keywords
@dataclass(frozen=True, kw_only=True)
class MonteCarloTask:
    """One run of a sweep, as a worker receives it (plain data: it is pickled).

    Attributes
    ----------
    key : str
        The run file's name (:func:`run_key`).
    controller : str
        The controller's name.
    spec : dict
        Its resolved spec (:meth:`mpc.study.ControllerSpec.to_dict`).
    seed : int
        The uncertainty seed (and the sensors' noise seed).
    params, nominal : dict
        The plant's and the controller's parameters (:meth:`Params.to_dict`).
    study : dict
        The study's settings (:meth:`mpc.study.StudySettings.to_dict`).
    perturbation : dict
        The factor of each perturbed parameter.
    identify : dict
        Empty, or the controller's model is identified on the run's plant first
        (:data:`IDENTIFY_DEFAULTS`; :func:`identify_on_plant`).
    fail : str or None
        Test hook: the task raises this message.
    die : bool
        Test hook: the worker process dies.
    """

    key: str
    controller: str
    spec: dict = field(default_factory=dict)
    seed: int = 0
    params: dict = field(default_factory=dict)
    nominal: dict = field(default_factory=dict)
    study: dict = field(default_factory=dict)
    perturbation: dict = field(default_factory=dict)
    identify: dict = field(default_factory=dict)
    fail: str | None = None
    die: bool = False

    def config(self) -> dict[str, Any]:
        """What determines the run (everything but the key and the test hooks)."""
        out = asdict(self)
        for k in ("key", "fail", "die"):
            out.pop(k)
        return out


def run_task(task: MonteCarloTask) -> dict[str, Any]:
    """Run one closed-loop simulation (in a worker) and return its metrics.

    Parameters
    ----------
    task : MonteCarloTask
        Key, controller spec, seed, plant and nominal parameters, study settings.

    Returns
    -------
    dict
        The run's :func:`~mpc.study.metrics`, wall time and worker PID.
    """
    from cpppms_ocp.model import CpppmsModel

    from .study import ControllerSpec, StudySettings, metrics, simulate_settings

    if task.fail:  # test hook: a task that raises
        raise RuntimeError(task.fail)
    if task.die:  # test hook: the worker process dies
        os._exit(3)
    t0 = time.perf_counter()
    nominal = Params.from_mapping(task.nominal)
    plant = Params.from_mapping(task.params)
    spec = ControllerSpec.of(task.spec)
    pk = json.dumps(task.params, sort_keys=True)
    plant_model = _cached(pk, lambda: CpppmsModel(plant))
    settings = StudySettings(**task.study)
    found = None
    if task.identify:  # the controller's model: identified on this plant first
        found = identify_on_plant(plant_model, nominal, settings, int(task.seed), task.identify)
        if found["status"] != "optimal":
            raise RuntimeError(f"identification: {found['status']}: {found['message']}")
        model_params = Params.from_mapping(found["params"])
        controller = spec.build(CpppmsModel(model_params))
    else:
        ck = json.dumps([task.nominal, task.spec], sort_keys=True)
        controller = _cached(ck, lambda: spec.build(CpppmsModel(nominal)))
    controller.reset()
    res = simulate_settings(
        plant_model, controller, settings, seed=int(task.seed), estimator=spec.estimator
    )
    out = metrics(res, plant)
    if found is not None:
        out["identified"] = {k: found[k] for k in ("estimates", "relative_error", "seconds")}
    out["wall_time"] = time.perf_counter() - t0
    out["worker_pid"] = os.getpid()
    return out


#: the identification of a run's plant (``MonteCarloTask.identify``): the parameters,
#: the record's length (s), its excitation (``"circle"``: the NMPC on the nominal
#: model along the eq. 54 circle; or a commands file, e.g. ``cpppms excite``'s,
#: replayed open loop), the loss, on the rig's sensors and the plant's realism
IDENTIFY_DEFAULTS: dict[str, Any] = {
    "params": "E,h2,a,b,k_s,A_e",
    "duration": 10.0,
    "excitation": "circle",
    "loss": "huber",
    # the excitation's files' content (set by identify_settings): a resumed sweep
    # re-runs when a design or a commands file changed under the same path
    "excitation_sha256": None,
}


def _excitation_digest(path: str) -> str:
    """SHA-256 of an excitation's files (a commands file, or a cpppms excite folder's
    commands and plan)."""
    p = Path(path)
    files = sorted(f for f in p.iterdir() if f.name.startswith(("commands.", "plan."))) \
        if p.is_dir() else [p]  # fmt: skip
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def identify_settings(identify: dict | None) -> dict[str, Any]:
    """:data:`IDENTIFY_DEFAULTS` updated by ``identify`` (unknown keys raise), with the
    SHA-256 of an excitation file or folder (``excitation_sha256``: a run is keyed on
    its content, not only its path).

    Parameters
    ----------
    identify : dict or None
        Overrides.

    Returns
    -------
    dict
    """
    out = dict(IDENTIFY_DEFAULTS)
    unknown = sorted(set(identify or {}) - set(out))
    if unknown:
        raise OptionError(
            f"identify: unknown key(s) {unknown}; valid: {', '.join(IDENTIFY_DEFAULTS)}"
        )
    out.update(identify or {})
    if not (isinstance(out["duration"], (int, float)) and 0 < out["duration"] <= 3600):
        raise OptionError(f"identify duration = {out['duration']!r} s must be in (0, 3600]")
    if out["excitation"] != "circle":
        if not Path(out["excitation"]).exists():
            raise OptionError(f"identify excitation {out['excitation']!r}: no such file or folder")
        out["excitation_sha256"] = _excitation_digest(out["excitation"])
    return out


def identify_on_plant(plant_model, nominal: Params, settings, seed: int,
                      identify: dict) -> dict[str, Any]:  # fmt: skip
    """Record an excitation on the plant and identify the controller's model from it.

    The record runs on the rig's sensors (seeded with ``seed``) and on the plant
    with the study's realism (:meth:`~mpc.study.StudySettings.plant_realism`:
    hysteresis, dead zone, winch servos), none of which the identified model has.

    Parameters
    ----------
    plant_model : CpppmsModel
        The plant.
    nominal : Params
        The model the identification starts from (and the excitation's controller's).
    settings : StudySettings
        The study's settings (the plant's realism, the rig's sensors).
    seed : int
        The sensors' seed.
    identify : dict
        :func:`identify_settings`.

    Returns
    -------
    dict
        ``status``, ``message``, ``params`` (the identified model,
        :meth:`Params.to_dict`), ``estimates``, ``relative_error`` (against the
        plant) and ``seconds``.
    """
    from cpppms_ocp.model import CpppmsModel
    from cpppms_ocp.references import make_reference

    from .estimation import Sensors
    from .identification import CommandPlayback, load_commands, load_excitation, record_experiment
    from .identification import identify as fit
    from .plant import Plant

    t0 = time.perf_counter()
    ident = identify_settings(identify)
    model = CpppmsModel(nominal)
    sensors = Sensors(
        plant_model, "rig", **settings.rig_sensor_options().replace(seed=seed).to_dict()
    )
    plant = Plant(plant_model, **settings.plant_options().to_dict())
    x0 = None
    if ident["excitation"] == "circle":
        from .nmpc import NMPCController

        controller, reference = NMPCController(model), make_reference("circle")
    elif Path(ident["excitation"]).is_dir():  # cpppms excite's: tracked, valve played
        from .nmpc import NMPCController

        _, reference, x0, controller = load_excitation(ident["excitation"], NMPCController(model))
    else:
        played = load_commands(ident["excitation"])
        p0 = played.channel("pressure")[:1]
        p0 = float(p0[0]) if p0.size and np.isfinite(p0[0]) else None
        controller = CommandPlayback(model, played.t, played.commands, p0)
        reference = make_reference("step")  # at rest at home: where the commands start
    rec, truth = record_experiment(plant_model, controller, reference, float(ident["duration"]),
                                   sensors=sensors, plant=plant, x0=x0)  # fmt: skip
    if truth["result"].diverged:
        return {
            "status": "diverged", "message": truth["result"].summary(), "params": {},
            "estimates": {}, "relative_error": {}, "seconds": time.perf_counter() - t0,
        }  # fmt: skip
    res = fit(rec, ident["params"], model_params=nominal, loss=ident["loss"])
    p = plant_model.params
    est = {n: res.estimate(n) for n in res.names}
    rel = {n: float(v / getattr(p, n) - 1) for n, v in est.items() if getattr(p, n, 0)}
    return {
        "status": res.status.value,
        "message": res.message,
        "params": res.params.to_dict() if res.status.value == "optimal" else {},
        "estimates": est,
        "relative_error": rel,
        "seconds": time.perf_counter() - t0,
    }


# ----------------------------------------------------------------------------- driver
def _run_status(metrics: dict | None, err: str | None) -> Status:
    if err is not None:
        return Status.ERROR
    return Status.DIVERGED if metrics["diverged"] else Status.COMPLETED


@dataclass(kw_only=True)
class MonteCarloResult(Result):
    """All runs of a sweep and their distribution per controller.

    Attributes
    ----------
    records : list of dict
        One record a run: key, controller, seed, perturbation, status (a
        :class:`~cpppms_ocp.results.Status` value: completed, diverged or error),
        metrics, error.
    controllers : list of str
        Controller names in table order.
    out : Path
        The sweep's folder.
    executor : str
        Where the runs ran.
    seconds : float
        Wall time of this call (s).
    skipped : int
        Runs already done in ``out`` (resumed).
    files : list of str
        Files written.
    """

    records: list[dict[str, Any]]
    controllers: list[str]
    out: Path
    executor: str
    seconds: float
    skipped: int
    files: list[str] = field(default_factory=list)

    @property
    def status(self) -> Status:
        """ERROR if every run raised, else COMPLETED."""
        if self.records and all(r["status"] == Status.ERROR.value for r in self.records):
            return Status.ERROR
        return Status.COMPLETED

    def summary(self) -> str:
        """The distribution table (Markdown)."""
        return self.markdown()

    def save(self, folder) -> list[str]:
        """Write ``summary.md``, ``runs.csv`` and the box plots into ``folder``."""
        out = save_folder(folder)
        atomic_write_text(out / "summary.md", self.markdown() + "\n")
        atomic_write_text(out / "runs.csv", self.csv())
        return [str(out / "summary.md"), str(out / "runs.csv"), *_box_plots(self, out)]

    def summary_rows(self) -> list[list[str]]:
        rows = []
        for c in self.controllers:
            recs = [r for r in self.records if r["controller"] == c]
            ok = [r for r in recs if r["status"] != Status.ERROR.value]
            div = [r for r in ok if r["metrics"]["diverged"]]
            alloc = [r for r in ok if r["metrics"]["alloc_failures"] > 0]
            ran = [r for r in ok if not r["metrics"]["diverged"]]
            row = [
                c,
                str(len(recs)),
                str(len(recs) - len(ok)),
                f"{100 * len(div) / max(len(ok), 1):.0f} %",
                f"{100 * len(alloc) / max(len(ok), 1):.0f} %",
            ]
            for key, _unit in self._metrics():
                vals = np.array([r["metrics"].get(key, np.nan) for r in ran], dtype=float)
                if vals.size:
                    row.append(
                        f"{np.median(vals):.3g} / {np.percentile(vals, 95):.3g} / "
                        f"{np.max(vals):.3g}"
                    )
                else:
                    row.append("no run ran to the end")
            rows.append(row)
        return rows

    def _metrics(self) -> tuple[tuple[str, str], ...]:
        """The summary's metric columns: the estimation ones when a run has them."""
        est = any(
            (r.get("metrics") or {}).get("estimation_angle_error") is not None for r in self.records
        )
        return TABLE_METRICS + (ESTIMATION_METRICS if est else ())

    def markdown(self) -> str:
        header = ["controller", "runs", "failed", "diverged", "alloc. failures"] + [
            f"{k.replace('_', ' ')} ({u}) median / p95 / max" for k, u in self._metrics()
        ]
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in self.summary_rows()]
        return "\n".join(lines)

    def csv(self) -> str:
        buf = io.StringIO()
        keys = [
            "max_angle_error",
            "max_angle_rate_error",
            "max_length_error",
            "max_length_rate_error",
            "rms_angle_error",
            "rms_length_error",
            "min_tension",
            "max_tension",
            "min_pressure",
            "max_pressure",
            "tension_violation",
            "pressure_violation",
            "alloc_failures",
            "diverged",
            "diverged_at",
        ]
        w = csv.writer(buf)
        pnames = sorted({k for r in self.records for k in r.get("perturbation", {})})
        w.writerow(["key", "controller", "seed", "status", *pnames, *keys, "error"])
        for r in sorted(self.records, key=lambda r: r["key"]):
            m = r.get("metrics") or {}
            w.writerow(
                [
                    r["key"],
                    r["controller"],
                    r["seed"],
                    r["status"],
                    *[r["perturbation"].get(n, "") for n in pnames],
                    *[m.get(k, "") for k in keys],
                    _last_line(r.get("error")),
                ]
            )
        return buf.getvalue()


def _last_line(error: str | None) -> str:
    """The message of a recorded error, one line (``Type: message``, its first)."""
    lines = [ln.strip() for ln in (error or "").splitlines() if ln.strip()]
    return lines[0] if lines else ""


def load_perturb(path: str | os.PathLike | None) -> dict[str, float]:
    """Perturbation fractions from a TOML file (``name = fraction``, or a
    ``[perturb]`` table) or the default.

    Parameters
    ----------
    path : path-like or None
        The file; None gives :data:`DEFAULT_PERTURB`.

    Returns
    -------
    dict
        Parameter name to a fraction in [0, 1).
    """
    if path is None:
        return dict(DEFAULT_PERTURB)
    data = load_toml(path)
    data = data.get("perturb", data)
    if not isinstance(data, dict):
        raise OptionError(f"{path}: [perturb] must be a table of fractions")
    if not data:
        raise OptionError(
            f"{path}: [perturb] is empty: it perturbs no parameter (write e.g. E = 0.1; "
            f"leave --perturb out for the default +-10 % on E, k_s, m_u, a, b, A_e)"
        )
    return check_perturb(data, str(path))


def check_perturb(perturb: dict[str, Any], source: str = "perturb") -> dict[str, float]:
    """Validate perturbation fractions: known scalar parameters, numbers in [0, 1).

    Parameters
    ----------
    perturb : dict
        Parameter name to fraction.
    source : str
        Where they come from (for the message).

    Returns
    -------
    dict
    """
    scalars = [n for n in Params.names() if n not in _FIXED]
    out = {}
    for name, frac in perturb.items():
        if name not in scalars:
            raise OptionError(
                f"{source}: {name!r} cannot be perturbed; valid: {', '.join(scalars)}"
            )
        if isinstance(frac, bool) or not isinstance(frac, (int, float)):
            raise OptionError(f"{source}: {name} = {frac!r} must be a fraction in [0, 1)")
        if not 0.0 <= float(frac) < 1.0:
            raise OptionError(f"{source}: {name} = {frac!r} must be a fraction in [0, 1)")
        out[name] = float(frac)
    return out


@checked_keywords
def run_montecarlo(
    controllers: dict[str, Any],
    runs: int,
    out: str | os.PathLike,
    *,
    nominal: Params | None = None,
    perturb: dict[str, float] | None = None,
    executor: Executor | None = None,
    study=None,
    base_seed: int = 0,
    progress: bool = False,
    extra_tasks: list[dict[str, Any]] | None = None,
    plant: Params | None = None,
    identify: dict | None = None,
) -> MonteCarloResult:
    """Run ``runs`` seeds for every controller; resume from ``out`` if it has results.

    Parameters
    ----------
    controllers : dict
        Name to a :class:`~mpc.study.ControllerSpec` or its mapping
        ``{"kind": ..., **options}``.
    runs : int
        Seeds per controller (>= 1).
    out : path
        Output folder; its ``runs/*.json`` are resumed.
    nominal : Params, optional
        The controllers' parameters (default the defaults).
    perturb : dict, optional
        Fractions of the plant's parameter errors (default +-10 % on E, k_s, m_u, a,
        b, A_e).
    executor : Executor, optional
        Where the runs run (default serial, in-process).
    study : StudySettings or dict, optional
        Reference, duration, control step, hold, uncertainty.
    base_seed : int
        First seed.
    progress : bool
        Show a tqdm progress bar.
    extra_tasks : list of MonteCarloTask or dict, optional
        Further prepared tasks (tests inject failures through it).
    plant : Params, optional
        The plant's parameters the perturbations are drawn around (default
        ``nominal``): a rig whose model the controllers have from an identification.
    identify : dict, optional
        Identify each run's plant first, and run the controller on the identified
        model (:data:`IDENTIFY_DEFAULTS` updated by it; ``{}`` the defaults).

    Returns
    -------
    MonteCarloResult
    """
    if not (isinstance(runs, int) and runs >= 1):
        raise OptionError(f"runs = {runs!r} must be an integer >= 1")
    nominal = nominal or Params()
    base = plant or nominal
    perturb = DEFAULT_PERTURB if perturb is None else check_perturb(perturb)
    ident = identify_settings(identify) if identify is not None else {}
    from .study import StudySettings

    if study is None:
        study = StudySettings()
    elif not isinstance(study, StudySettings):
        study = StudySettings.from_mapping(study, owner="run_montecarlo study")
    from .study import check_specs

    controllers = {name: spec.to_dict() for name, spec in check_specs(controllers, study).items()}
    s = study.to_dict()
    out = Path(out)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    tasks = []
    for name, spec in controllers.items():
        for i in range(runs):
            seed = base_seed + i
            truth, factors = perturbed_params(base, perturb, seed)
            task = MonteCarloTask(
                key="", controller=name, spec=spec, seed=seed, params=truth.to_dict(),
                nominal=nominal.to_dict(), study=s, perturbation=factors, identify=ident,
            )  # fmt: skip
            config = {**task.config(), "perturb": dict(perturb), "version": __version__}
            tasks.append(dataclasses.replace(task, key=run_key(name, seed, config)))
    tasks += [
        t if isinstance(t, MonteCarloTask) else MonteCarloTask(**t) for t in extra_tasks or []
    ]
    done = {t.key: _load_record(runs_dir / f"{t.key}.json", t.key) for t in tasks}
    todo = [t for t in tasks if done[t.key] is None]
    executor = executor or SerialExecutor()
    t0 = time.perf_counter()
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="runs", unit="run", leave=False)
    by_key = {t.key: t for t in todo}
    for key, value, err in executor.map(run_task, todo, key=lambda t: t.key):
        t = by_key[key]
        record = {
            "key": key,
            "controller": t.controller,
            "seed": t.seed,
            "perturbation": t.perturbation,
            "status": _run_status(value, err).value,
            "metrics": value,
            "error": err,
        }
        atomic_write_json(runs_dir / f"{key}.json", record)
        done[key] = record
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    records = [done[t.key] for t in tasks]
    names = list(controllers) + sorted({t.controller for t in tasks} - set(controllers))
    res = MonteCarloResult(
        records=records,
        controllers=names,
        out=out,
        executor=executor.describe(),
        seconds=time.perf_counter() - t0,
        skipped=len(tasks) - len(todo),
    )
    res.files = res.save(out)
    return res


def _box_plots(res: MonteCarloResult, out: Path) -> list[str]:
    from analysis.plots import new_figure, save_figure

    fig, axes = new_figure(1, 4, figsize=(14, 3.8))
    for ax, (key, unit) in zip(axes, TABLE_METRICS[:4]):
        data, labels = [], []
        for c in res.controllers:
            vals = [
                r["metrics"][key]
                for r in res.records
                if r["controller"] == c
                and r["status"] != Status.ERROR.value
                and not r["metrics"]["diverged"]
            ]
            if vals:
                data.append(vals)
                labels.append(f"{c}\n(n = {len(vals)})")
        if data:
            ax.boxplot(data, tick_labels=labels)
            ax.set_yscale("log")
        else:  # no run went to its end: say so rather than show empty axes
            ax.text(
                0.5,
                0.5,
                "no run ran to the end\n(every run diverged or failed)",
                ha="center",
                va="center",
                transform=ax.transAxes,
                fontsize=8,
                color="firebrick",
            )
            ax.set_xticks([])
            ax.set_yticks([])
        ax.set_title(f"{key.replace('_', ' ')} ({unit})", fontsize=9)
        ax.tick_params(axis="x", labelrotation=30, labelsize=7)
    fig.suptitle("Monte-Carlo: runs that ran to the end")
    return save_figure(fig, out / "montecarlo_box")
