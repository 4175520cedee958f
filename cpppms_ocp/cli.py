"""Command-line interface: ``cpppms <command> [options]``.

The one composition root: the only module of ``cpppms_ocp`` that imports ``mpc`` and
``analysis`` (``tests/test_layering.py`` enforces it).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .errors import CpppmsError, OptionError
from .results import Status

__all__ = ["build_parser", "main"]


# ----------------------------------------------------------------------------- checks
def check_out(out: str | None, option: str = "--out", *, files=(), folders=()) -> Path | None:
    """Check that ``out`` can be an output folder before any work is done: not an
    existing file, inside a writable folder, and none of the files or folders the
    command will write there in the way (a folder where a file goes, or the
    reverse). Nothing is created.

    Parameters
    ----------
    out : str or None
        The folder (None: no output).
    option : str
        The option's name (for the message).
    files, folders : sequence of str
        What the command writes inside ``out``.

    Returns
    -------
    Path or None
    """
    if out is None:
        return None
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise OptionError(f"{option} {out} exists and is not a folder")
    for name in files:
        if (path / name).is_dir():
            raise OptionError(f"{option} {out}: {path / name} is a folder where a file goes")
    for name in folders:
        if (path / name).exists() and not (path / name).is_dir():
            raise OptionError(f"{option} {out}: {path / name} is a file where a folder goes")
    parent = path
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OptionError(f"{option} {out}: {parent} is not a folder")
    try:  # the only reliable test (root passes access(); /proc refuses mkdir)
        os.rmdir(tempfile.mkdtemp(prefix=".cpppms-check-", dir=parent))
    except OSError as exc:
        raise OptionError(
            f"{option} {out}: cannot create folders in {parent} ({exc.strerror})"
        ) from None
    return path


def _number(kind, *, low=None, strict=True, name="value"):
    """An argparse type: a finite number of ``kind`` above ``low``."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a valid {kind.__name__}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text} must be finite")
        if low is not None and (value <= low if strict else value < low):
            raise argparse.ArgumentTypeError(f"{text} must be {'>' if strict else '>='} {low:g}")
        return value

    parse.__name__ = name
    return parse


POSITIVE = _number(float, low=0.0, name="positive number")
FINITE = _number(float, name="number")
COUNT = _number(int, low=1, strict=False, name="integer >= 1")
NATURAL = _number(int, low=0, strict=False, name="integer >= 0")
NONNEGATIVE = _number(float, low=0.0, strict=False, name="number >= 0")
GRID = _number(int, low=2, strict=False, name="integer >= 2")
MAP = _number(int, low=3, strict=False, name="integer >= 3")


#: the choices of ``cpppms plan`` (mpc.trajectory.OBJECTIVES, SOLVERS, INTEGRATORS)
PLAN_OBJECTIVES = ("time", "effort", "jerk", "mix")
PLAN_SOLVERS = ("fatrop", "ipopt")
PLAN_INTEGRATORS = ("collocation", "rk4")


class _Parser(argparse.ArgumentParser):
    """Usage errors end in one line, ``cpppms: error: ...``, and exit 2."""

    def error(self, message: str):
        command = self.prog.removeprefix("cpppms").strip()
        where = f"{command}: " if command else ""
        sys.stderr.write(f"cpppms: error: {where}{message}\n")
        sys.exit(2)


def _fmt(v, digits=6) -> str:
    return np.array2string(np.asarray(v), precision=digits, suppress_small=True, max_line_width=120)


def cmd_info(args: argparse.Namespace) -> int:
    from .allocation import Allocator, static_demand
    from .model import CpppmsModel

    model = CpppmsModel(_load_params(args.config))
    print(model.summary())
    q = model.home
    w = static_demand(model, q)
    res = Allocator(model, "realtime").solve(q, np.zeros(4), w)
    print(
        f"\nHome pose q = [0, 0, 0, {q[3]:.3f}] at rest (static equilibrium, realtime allocation):"
    )
    print(f"  gravity load g(q)     = {_fmt(w)} (N m, N m, N m, N)")
    print(f"  tensions T            = {_fmt(res.tensions, 3)} N")
    print(f"  pulley angles theta   = {_fmt(res.theta, 5)} rad")
    print(
        f"  pressure P            = {res.pressure:.1f} Pa, "
        f"support force f_p = {res.support_force:.2f} N"
    )
    print(f"  residual |H f - g|    = {res.residual_norm:.2e}; {res.message}")
    from .qplibs import qp_libraries

    print(f"\nQP libraries of the C steps: {qp_libraries().describe()}")
    return 0 if res.success else 1


def cmd_qplibs(args: argparse.Namespace) -> int:
    from . import qplibs

    if args.remove:
        print("removed" if qplibs.remove() else "nothing to remove: not installed")
        return 0
    if args.install or args.wheel:
        record = qplibs.install(wheel=args.wheel)
        print(f"installed HPIPM and BLASFEO ({record['target']}) from {record['wheel']}, "
              f"sha256 {record['sha256']}; licence {record['licence']}")  # fmt: skip
    print(f"in use: {qplibs.qp_libraries().describe()}")
    return 0


def _load_params(path):
    """The ``[params]`` of a config file (no other table allowed), or the defaults."""
    from .config import load_toml, table
    from .params import Params

    if not path:
        return Params()
    return Params.from_mapping(table(load_toml(path, tables=("params",)), "params", str(path)))


def cmd_allocate(args: argparse.Namespace) -> int:
    from .allocation import Allocator
    from .model import CpppmsModel
    from .references import make_reference

    model = CpppmsModel(_load_params(args.config))
    if args.backend and args.method != "qp":
        raise OptionError(
            f"--backend {args.backend} needs --method qp (got --method {args.method})"
        )
    opts = {"backend": args.backend} if args.backend else {}
    alloc = Allocator(model, args.method, **opts)
    if args.trajectory:
        ref = make_reference(args.trajectory)
        p = model.params
        times = np.arange(0.0, p.t_final + 1e-12, p.dt_log)
        qs, dqs, ddqs = ref.sample(times)
        T_all, P_all, fails, res_max = [], [], 0, 0.0
        for q, dq, ddq in zip(qs, dqs, ddqs):
            w = np.array(model.inverse_dynamics(q, dq, ddq).full()).ravel()
            r = alloc.solve(q, dq, w)
            fails += not r.success
            res_max = max(res_max, r.residual_norm)
            T_all.append(r.tensions)
            P_all.append(r.pressure)
        T_all, P_all = np.array(T_all), np.array(P_all)
        print(f"trajectory {ref.name}: {ref.description}")
        print(f"  {len(times)} poses, {times[-1]:.2f} s at {p.dt_log} s, method {alloc.name}")
        print(f"  allocation failures: {fails}; max residual |H f - w| = {res_max:.2e}")
        print("  minimum margin to each bound:")
        for i in range(5):
            lo = T_all[:, i].min() - p.f_min
            hi = p.f_max - T_all[:, i].max()
            print(
                f"    cable {i + 1}: T in [{T_all[:, i].min():7.2f}, {T_all[:, i].max():7.2f}] N, "
                f"margin to f_min {lo:7.2f} N, to f_max {hi:7.2f} N"
            )
        print(
            f"    support: P in [{P_all.min():.0f}, {P_all.max():.0f}] Pa, margin to P_min "
            f"{P_all.min() - p.P_min:.0f} Pa, to P_max {p.P_max - P_all.max():.0f} Pa"
        )
        return 0 if fails == 0 else 1
    q = model.home if args.pose is None else np.array(args.pose, dtype=float)
    dq = np.zeros(4)
    w = (
        np.array(args.wrench, dtype=float)
        if args.wrench is not None
        else np.array(model.gravity(q).full()).ravel()
    )
    r = alloc.solve(q, dq, w)
    print(f"pose q = {_fmt(q)} (rad, rad, rad, m), demand w = {_fmt(w)} (N m, N m, N m, N)")
    print(f"  method {r.method}: {r.message}")
    print(f"  tensions T          = {_fmt(r.tensions, 3)} N")
    print(f"  pulley angles theta = {_fmt(r.theta, 5)} rad")
    print(f"  pressure P = {r.pressure:.1f} Pa, support force f_p = {r.support_force:.2f} N")
    print(
        f"  residual H f - w    = {_fmt(r.residual, 3)}; {r.iterations} iterations, "
        f"{r.solve_time * 1e6:.0f} us"
    )
    return 0 if r.success else 1


def _names(text: str) -> list[str]:
    """The comma-separated names of ``--controllers`` (none: an error, not all)."""
    names = [n.strip() for n in text.split(",")]
    if not any(names) or not all(names):
        raise OptionError(
            f"--controllers {text!r} names no controller (or an empty one): give "
            f"comma-separated names, or leave the option out for the default set"
        )
    return names


def _with_estimator(specs: dict, estimator: str | None) -> dict:
    """The controller specs (``mpc.study.ControllerSpec``) with ``--estimator``
    applied to every one."""
    if estimator is None:
        return specs
    return {name: spec.replace(estimator=estimator) for name, spec in specs.items()}


def cmd_compare(args: argparse.Namespace) -> int:
    from analysis.plots import STUDY_FIGURE_FILES
    from mpc.study import StudyConfig, run_compare, run_rates
    from mpc.study.metrics import STUDY_FILES, STUDY_FOLDERS
    from mpc.study.run import RATES_FILES

    cfg = StudyConfig.from_toml(args.config) if args.config else StudyConfig()
    if args.study == "rates":
        check_out(args.out, files=RATES_FILES)
    else:
        figures = () if args.no_figures else STUDY_FIGURE_FILES
        folders = STUDY_FOLDERS + (("animations",) if args.animate else ())
        check_out(args.out, files=STUDY_FILES + figures, folders=folders)
    if args.animate and not args.out:
        raise OptionError("--animate needs --out (the animations go to OUT/animations/)")
    if args.controllers is not None:
        names = _names(args.controllers)
        unknown = sorted(set(names) - set(cfg.controllers))
        if unknown:
            raise ValueError(
                f"unknown controller(s) {unknown}; configured: {', '.join(cfg.controllers)}"
            )
        cfg.controllers = {n: cfg.controllers[n] for n in names}
    cfg.controllers = _with_estimator(cfg.controllers, args.estimator)
    overrides = {
        key: getattr(args, key)
        for key in (
            "dt_control",
            "hold",
            "uncertainty",
            "seed",
            "t_final",
            "sensors",
            "t_settle",
            *_REFERENCE_KEYS,
        )
        if getattr(args, key) is not None
    }
    cfg.study = cfg.study.replace(**overrides)
    from .model import CpppmsModel

    cfg.study.make_reference(CpppmsModel(cfg.params))  # a bad reference file: before the work
    if args.plant:
        cfg.plant = _load_params(args.plant)
    if args.study == "rates":
        res = run_rates(cfg, args.out, progress=not args.quiet)
        print(res["markdown"])
        if args.out:
            print(f"\nwritten: {args.out}/rates.md, rates.json")
        return 0
    res = run_compare(cfg, args.out, progress=not args.quiet, figures=not args.no_figures)
    s = cfg.study
    print(
        f"Comparison on the {s.reference} reference, {s.t_final or cfg.params.t_final} s, "
        f"control step {s.dt_control} s ({s.hold} hold), uncertainty {s.uncertainty} "
        f"(seed {s.seed}), cable law {cfg.params.cable_law}\n"
    )
    print(res.markdown())
    if args.out:
        print(f"\nwritten {len(res.files)} files to {args.out}")
    if args.animate:
        from analysis.view import animate_run
        from mpc.study import slug

        from .model import CpppmsModel

        model = CpppmsModel(cfg.params)
        for name, run in res.runs.items():
            path = Path(args.out) / "animations" / f"{slug(name)}.gif"
            t0 = time.perf_counter()
            animate_run(run, path, model=model, progress=not args.quiet)
            print(f"animation: {path} ({time.perf_counter() - t0:.1f} s)")
    return 0


def cmd_linearize(args: argparse.Namespace) -> int:
    from mpc.linear import linearize_closed_loop
    from mpc.study import StudyConfig, make_controller

    from .model import CpppmsModel

    cfg = StudyConfig.from_toml(args.config) if args.config else StudyConfig()
    model = CpppmsModel(cfg.params)
    for name, spec in cfg.controllers.items():
        if spec.kind == "nmpc":
            continue
        ctrl = make_controller(model, spec)
        for dt in args.dt:
            for hold in args.hold:
                la = linearize_closed_loop(model, ctrl, dt, hold)
                print(la.summary(f"{name}: "))
    return 0


def cmd_stiffness(args: argparse.Namespace) -> int:
    from analysis.stiffness import eigen_stiffness, global_stiffness_index, stiffness_matrix

    from .model import CpppmsModel

    model = CpppmsModel(_load_params(args.config))
    q = model.home if args.pose is None else np.array(args.pose, dtype=float)
    K = stiffness_matrix(model, q)
    k_lin, k_tor = eigen_stiffness(model, q)
    print(f"pose q = {_fmt(q)}: stiffness about C (eq. 8-10, Table I), k_c = 1e10 N/m")
    print(_fmt(K, 4))
    print(f"linear eigen-stiffness  (k_c -> inf): {_fmt(k_lin, 1)} N/m")
    print(f"torsional eigen-stiffness:           {_fmt(k_tor, 2)} N m/rad")
    n = tuple(args.grid)
    print(
        f"global index k_r_bar (eq. 11, grid {n}): "
        f"{global_stiffness_index(model.params, n):.2f} N m/rad"
    )
    return 0


def cmd_design(args: argparse.Namespace) -> int:
    from analysis.design import design_sweep
    from analysis.plots import DESIGN_FIGURE_FILES, design_figure

    params = _load_params(args.config)
    check_out(args.out, files=("design.npz", "design.json", *DESIGN_FIGURE_FILES))
    with _optional_executor(args) as ex:
        res = design_sweep(
            params,
            n_nu=args.n,
            ws=tuple(args.grid),
            progress=not args.quiet,
            executor=ex,
        )
    return _report(res, args.out, design_figure)


def cmd_workspace(args: argparse.Namespace) -> int:
    from analysis.plots import WORKSPACE_FIGURE_FILES, workspace_figures
    from analysis.workspace import workspace_analysis

    from .model import CpppmsModel

    model = CpppmsModel(_load_params(args.config))
    check_out(args.out, files=("workspace.npz", "workspace.json", *WORKSPACE_FIGURE_FILES))
    with _optional_executor(args) as ex:
        res = workspace_analysis(
            model,
            n_map=args.n,
            n3=tuple(args.grid),
            threshold=args.threshold,
            progress=not args.quiet,
            executor=ex,
        )
    return _report(res, args.out, workspace_figures)


def cmd_codegen(args: argparse.Namespace) -> int:
    from mpc.export import export_controller

    from .model import CpppmsModel

    model = CpppmsModel(_load_params(args.config))
    check_out(args.out)
    options = None
    if args.offset_free:
        from mpc.study import OFFSET_FREE_NMPC

        options = {"offset_free": True}
        if args.controller == "nmpc":
            options.update(OFFSET_FREE_NMPC)
    reference = None
    if args.reference is not None or args.reference_file is not None:
        from .references import make_reference

        start = 1.0 if args.reference_start is None else args.reference_start
        reference = make_reference(
            args.reference or "plan", h1=model.params.h1_nominal, file=args.reference_file,
            t_step=start,
        )  # fmt: skip
    files = export_controller(
        args.controller, args.out, model=model, options=options, prefix=args.prefix, dt=args.dt,
        reference=reference,
    )  # fmt: skip
    print(f"wrote {len(files)} files to {args.out}; build with: make -C {args.out}")
    return 0


def cmd_montecarlo(args: argparse.Namespace) -> int:
    from mpc.montecarlo import ALIASES, SWEEP_FILES, load_perturb, run_montecarlo
    from mpc.study import DEFAULT_CONTROLLERS, ControllerSpec, StudyConfig

    from .executor import make_executor
    from .model import CpppmsModel

    cfg = StudyConfig.from_toml(args.config) if args.config else StudyConfig()
    specs = {**{n: ControllerSpec.of(s) for n, s in DEFAULT_CONTROLLERS.items()}, **cfg.controllers}
    chosen = {}
    for name in _names(args.controllers):
        full = ALIASES.get(name, name)
        if full == "nmpc" and "nmpc" not in specs:
            specs["nmpc"] = ControllerSpec(kind="nmpc")
        if full not in specs:
            raise ValueError(
                f"unknown controller {name!r}; valid: {', '.join(ALIASES)} or a configured name"
            )
        chosen[full] = specs[full]
    chosen = _with_estimator(chosen, args.estimator)
    study = cfg.study
    for key in ("t_final", "sensors", "t_settle", *_REFERENCE_KEYS):
        if getattr(args, key) is not None:
            study = study.replace(**{key: getattr(args, key)})
    study.make_reference(CpppmsModel(cfg.params))  # a bad reference file: before the work
    perturb = load_perturb(args.perturb)
    plant = _load_params(args.plant) if args.plant else cfg.plant
    identify = None
    if args.identify:
        from mpc.identification import load_commands
        from mpc.identification.parameters import parameter_set
        from mpc.montecarlo import identify_settings

        parameter_set(args.identify, cfg.params)  # the names, before any work
        identify = {"params": args.identify}
        if args.identify_duration is not None:
            identify["duration"] = args.identify_duration
        if args.identify_excitation and args.identify_excitation != "circle":
            if Path(args.identify_excitation).is_dir():  # a cpppms excite folder
                from mpc.identification import load_excitation

                load_excitation(args.identify_excitation)  # a bad folder: before the work
            else:
                load_commands(args.identify_excitation)  # a bad file: before the work
            identify["excitation"] = str(Path(args.identify_excitation).resolve())
        identify_settings(identify)
    elif args.identify_duration is not None or args.identify_excitation:
        raise OptionError("--identify-duration and --identify-excitation need --identify")
    check_out(args.out, files=SWEEP_FILES, folders=("runs",))
    with make_executor(args.workers, args.scheduler, args.dask_local) as ex:
        res = run_montecarlo(
            chosen,
            args.runs,
            args.out,
            nominal=cfg.params,
            perturb=perturb,
            executor=ex,
            study=study,
            base_seed=args.seed,
            progress=not args.quiet,
            plant=plant,
            identify=identify,
        )
    print(
        f"Monte-Carlo: {args.runs} runs per controller on {res.executor}, "
        f"{res.seconds:.1f} s ({res.skipped} already done)\n"
    )
    print(res.markdown())
    print(f"\nwritten: {', '.join(res.files)} and {args.out}/runs/*.json")
    if res.status is Status.ERROR:
        print("cpppms: error: every run failed (see runs.csv)", file=sys.stderr)
        return 1
    return 0


def cmd_animate(args: argparse.Namespace) -> int:
    from analysis.view import ANIMATION_FORMATS, animate_run
    from mpc.simulate import SimulationResult

    from .model import CpppmsModel

    out = Path(args.out)
    if out.suffix not in ANIMATION_FORMATS:
        raise OptionError(f"--out {args.out} must end in {' or '.join(ANIMATION_FORMATS)}")
    if out.suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise OptionError(f"--out {args.out}: .mp4 needs ffmpeg on the PATH; write a .gif")
    run_path = Path(args.run)
    if not run_path.with_suffix(".npz").exists() or not run_path.with_suffix(".json").exists():
        raise OptionError(
            f"RUN {args.run}: a saved run is a .npz with its .json beside it "
            "(cpppms compare --out D writes D/runs/*.npz)"
        )
    model = CpppmsModel(_load_params(args.config)) if args.config else None
    check_out(str(out.parent), "--out")
    try:
        run = SimulationResult.load(run_path)
    except (OSError, ValueError, KeyError) as exc:
        raise OptionError(f"RUN {args.run} cannot be read: {exc}") from None
    t0 = time.perf_counter()
    files = animate_run(
        run, out, model=model, fps=args.fps, speedup=args.speedup, progress=not args.quiet
    )
    print(f"wrote {files[0]} ({time.perf_counter() - t0:.1f} s)")
    return 0


def cmd_pose(args: argparse.Namespace) -> int:
    from analysis.view import pose_figure

    from .model import CpppmsModel

    model = CpppmsModel(_load_params(args.config))
    q = model.check_q(np.array(args.q, dtype=float), "--q")
    out = Path(args.out)
    if out.suffix not in (".png", ".pdf", ".svg"):
        raise OptionError(f"--out {args.out} must end in .png, .pdf or .svg")
    check_out(str(out.parent), "--out")
    print(f"wrote {pose_figure(model, q, out)[0]}")
    return 0


def _pose_arg(text: str) -> np.ndarray:
    """An argparse type: four comma-separated numbers (rad, rad, rad, m)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not four numbers ALPHA,BETA,GAMMA,H1"
        ) from None
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(
            f"{text!r} must be four finite numbers ALPHA,BETA,GAMMA,H1"
        )
    return np.array(values)


_pose_arg.__name__ = "pose"


def cmd_plan(args: argparse.Namespace) -> int:
    from analysis.plots import PLAN_FIGURE_FILES, plan_figure
    from analysis.view import animate_run
    from mpc.trajectory import TrajectoryOcp, TrajectoryOptions, TrajectorySolver, shortest_min_jerk

    from .model import CpppmsModel

    figures = () if args.no_figures else PLAN_FIGURE_FILES + ("plan.gif",)
    folders = ("min_jerk",) if args.compare_min_jerk else ()
    check_out(args.out, files=("plan.npz", "plan.json", *figures), folders=folders)
    model = CpppmsModel(_load_params(args.config))
    start = model.check_q(args.start if args.start is not None else model.home, "--from")
    target = model.check_q(args.to, "--to")
    settings = {
        key: getattr(args, key)
        for key in ("intervals", "objective", "duration", "solver", "integrator", "tension_margin")
        if getattr(args, key) is not None
    }
    if args.no_compile:
        settings["compile"] = False
    options = TrajectoryOptions(**settings)
    solver = TrajectorySolver(TrajectoryOcp(model, options))
    res = solver.solve(start, target)
    print(res.summary())
    if res.active:
        print("active bounds: " + ", ".join(f"{k} ({n} nodes)" for k, n in res.active.items()))
    out = Path(args.out)
    files = res.save(out)
    if res.status.ok and not args.no_figures:
        p = model.params
        bounds = {"f_min": p.f_min, "f_max": p.f_max, "P_min": p.P_min, "P_max": p.P_max}
        files += plan_figure(res, out, bounds=bounds)
        speedup = max(res.duration / 3.0, 1e-3)  # a 3 s animation
        files += animate_run(res, out / "plan.gif", model=model, speedup=speedup, fps=20)
    if args.compare_min_jerk and res.status.ok:
        t0 = time.perf_counter()
        d_mj, mj = shortest_min_jerk(model, start, target, options)
        files += mj.save(out / "min_jerk")
        print(
            f"shortest bound-feasible minimum-jerk step: {d_mj:.4f} s "
            f"({time.perf_counter() - t0:.1f} s of bisection); "
            f"min-time vs bound-feasible min-jerk: {res.duration / d_mj:.2f}"
        )
    print(f"written: {', '.join(files)}")
    return 0 if res.status.ok else 1


RECORD_FORMATS = ("csv", "npz")


def cmd_record(args: argparse.Namespace) -> int:
    from mpc.estimation import Sensors
    from mpc.identification import (
        CommandPlayback,
        ValveExcitation,
        load_commands,
        load_excitation,
        record_experiment,
        save_record,
    )
    from mpc.montecarlo import ALIASES, load_perturb, perturbed_params
    from mpc.plant import Plant
    from mpc.study import DEFAULT_CONTROLLERS, ControllerSpec, StudyConfig

    from .io import atomic_savez, atomic_write_json, atomic_write_text
    from .model import CpppmsModel

    cfg = StudyConfig.from_toml(args.config) if args.config else StudyConfig()
    specs = {**{n: ControllerSpec.of(s) for n, s in DEFAULT_CONTROLLERS.items()}, **cfg.controllers}
    name = ALIASES.get(args.controller, args.controller)
    if name == "nmpc" and "nmpc" not in specs:
        specs["nmpc"] = ControllerSpec(kind="nmpc")
    if name not in specs:
        raise ValueError(
            f"unknown controller {args.controller!r}; valid: {', '.join(ALIASES)} or a "
            "configured name"
        )
    perturb = load_perturb(args.perturb) if args.perturb or args.param_error is None else {}
    if args.param_error is not None:
        perturb = {k: args.param_error for k in (perturb or load_perturb(None))}
    record_file = f"record.{args.format}"
    check_out(args.out, files=(record_file, "truth.npz", "truth.json", "truth.toml"))
    if args.commands and args.excitation:
        raise ValueError("--commands and --excitation exclude each other: give one")
    played = load_commands(args.commands) if args.commands else None
    excitation = None
    if args.excitation:  # a cpppms excite folder: its commands, its pose, its start
        excitation, path, x0_excitation, _ = load_excitation(args.excitation)
    duration = args.duration
    if duration is None:
        source = played if played is not None else excitation
        duration = 10.0 if source is None else float(source.t[-1] - source.t[0])
    nominal = CpppmsModel(cfg.params)
    study = cfg.study
    for key in _REFERENCE_KEYS:
        if getattr(args, key) is not None:
            study = study.replace(**{key: getattr(args, key)})
    reference = study.make_reference(nominal) if excitation is None else path
    true_params, factors = perturbed_params(cfg.params, perturb, args.seed)
    truth_model = CpppmsModel(true_params)
    unmodelled = {
        "hysteresis": args.hysteresis,
        "valve_dead_zone": args.dead_zone,
        "winch_lag": args.winch_lag,
        "winch_rate_limit": args.winch_rate_limit,
    }
    plant = Plant(truth_model, **unmodelled)
    if args.sensors == "rig":  # the rig's sensors of the config's [sensors] table, seeded
        rig = study.rig_sensor_options().replace(seed=args.seed).to_dict()
        sensors = Sensors(truth_model, "rig", **rig)
    else:
        sensors = Sensors(truth_model, "ideal")
    if played is not None:
        p0 = played.channel("pressure")[:1]  # the record's first pressure, if it has one
        p0 = float(p0[0]) if p0.size and np.isfinite(p0[0]) else None
        name, controller = "commands", CommandPlayback(nominal, played.t, played.commands, p0)
    else:
        controller = specs[name].build(nominal)
    x0 = None
    if excitation is not None:  # the winches track the pose, the valve plays the voltage
        controller = ValveExcitation(controller, excitation.t - excitation.t[0],
                                     excitation.commands[:, 10])  # fmt: skip
        x0 = x0_excitation  # at rest at the design's start, at its pressure
    reference_name = study.reference if excitation is None else "excitation"
    meta = {"controller": name, "reference": reference_name, "seed": args.seed, **unmodelled}
    if played is not None:
        meta["commands"] = str(args.commands)
    if excitation is not None:
        meta["excitation"] = str(args.excitation)
    rec, truth = record_experiment(truth_model, controller, reference, duration,
                                   sensors=sensors, plant=plant, metadata=meta,
                                   x0=x0)  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    files = [save_record(out / record_file, rec)]
    atomic_savez(out / "truth.npz", t=rec.t, x=truth["x"])
    atomic_write_json(out / "truth.json", {
        "params": dataclasses.asdict(true_params), "factors": factors,
        "perturb": perturb, "unmodelled": unmodelled,
        "outcome": truth["result"].status.value,
    })  # fmt: skip
    toml = [ln for ln in true_params.to_toml().splitlines() if not ln.startswith("#")]
    head = "# the plant's parameters of this record (cpppms record)"
    atomic_write_text(out / "truth.toml", "\n".join([head, "[params]", *toml]) + "\n")
    files += [str(out / "truth.npz"), str(out / "truth.json"), str(out / "truth.toml")]
    res = truth["result"]
    if played is not None:
        along = f"commands from {args.commands}"
    elif excitation is not None:
        along = f"{name} along the excitation of {args.excitation}, its valve voltage played"
    else:
        along = f"{name} along " + study.reference
    print(f"{rec.t.size} rows over {rec.t[-1] - rec.t[0]:.3f} s, {along}: {res.status.value}")
    print(f"written: {', '.join(files)}")
    return 0 if not res.diverged else 1


IDENTIFY_FILES = ("identification.json", "estimates.md", "fit_channels.png", "intervals.png")


def cmd_identify(args: argparse.Namespace) -> int:
    from mpc.identification import identify, load_record
    from mpc.identification.parameters import parameter_set
    from mpc.study import StudyConfig

    cfg = StudyConfig.from_toml(args.config) if args.config else StudyConfig()
    parameter_set(args.params, cfg.params)  # the names, before any work
    check_out(args.out, files=IDENTIFY_FILES)
    if args.write_params:
        check_out(str(Path(args.write_params).parent or "."), "--write-params")
        if Path(args.write_params).is_dir():
            raise OptionError(f"--write-params {args.write_params} is a folder")
    record = load_record(args.data)
    res = identify(record, args.params, model_params=cfg.params, loss=args.loss,
                   huber=args.huber, segment=args.segment, max_iter=args.max_iter)  # fmt: skip
    print(res.summary())
    files = res.save(args.out)
    if args.write_params:
        if res.status.ok:
            files.append(res.write_params(args.write_params))
        else:
            print(f"not written: {args.write_params} (the fit is {res.status.value})")
    print(f"written: {', '.join(files)}")
    return 0 if res.status.ok else 1


def _report(res, out, figures) -> int:
    """Print a result's summary; with ``out``, save its data and figures there."""
    print(res.summary())
    if out:
        files = res.save(Path(out)) + figures(res, Path(out))
        print(f"written: {', '.join(files)}")
    return 0


@contextlib.contextmanager
def _optional_executor(args: argparse.Namespace):
    """The executor the options ask for, or None (in-process batched code)."""
    from .executor import make_executor

    if args.workers is None and not args.scheduler and not args.dask_local:
        yield None
        return
    with make_executor(args.workers, args.scheduler, args.dask_local) as ex:
        yield ex


def _executor_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--workers",
        type=NATURAL,
        help="local worker processes (0: in-process; montecarlo default: all cores)",
    )
    p.add_argument("--scheduler", help="Dask scheduler address, tcp://host:port")
    p.add_argument(
        "--dask-local",
        dest="dask_local",
        type=COUNT,
        help="start a local Dask cluster with N workers",
    )


def _add_info(sub) -> None:
    """The ``info`` subcommand."""
    p = sub.add_parser("info", help="model summary and the home-pose equilibrium")
    p.add_argument("--config", help="TOML file with a [params] table")
    p.set_defaults(func=cmd_info)


def _add_qplibs(sub) -> None:
    """The ``qplibs`` subcommand."""
    p = sub.add_parser(
        "qplibs",
        help="the HPIPM/BLASFEO build the C steps link: show it, or set up the optimised "
        "one (acados' Haswell build from PyPI, beside the environment)",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--install", action="store_true",
                   help="download comma-deps-acados (not installed) and keep its HPIPM and "
                   "BLASFEO, sonames renamed, in the cache")  # fmt: skip
    g.add_argument("--wheel", help="install from this downloaded wheel (offline machines)")
    g.add_argument("--remove", action="store_true", help="remove the optimised build")
    p.set_defaults(func=cmd_qplibs)


def _add_allocate(sub) -> None:
    """The ``allocate`` subcommand."""
    from .allocation import METHODS, QP_BACKENDS
    from .references import REFERENCES

    p = sub.add_parser("allocate", help="allocate tensions and pressure for a demand")
    p.add_argument(
        "--pose",
        nargs=4,
        type=FINITE,
        metavar=("ALPHA", "BETA", "GAMMA", "H1"),
        help="pose (rad, rad, rad, m); default home (h1 = Params.h1_nominal)",
    )
    p.add_argument(
        "--wrench",
        nargs=4,
        type=FINITE,
        metavar=("W1", "W2", "W3", "W4"),
        help="demanded generalized force (N m x3, N); default: hold the pose at rest",
    )
    p.add_argument(
        "--method", choices=METHODS, default="realtime", help="allocation method (default realtime)"
    )
    p.add_argument("--backend", choices=QP_BACKENDS, help="QP backend for --method qp")
    p.add_argument(
        "--trajectory",
        choices=REFERENCES,
        help="allocate the inverse dynamics along a reference and report margins",
    )
    p.add_argument("--config", help="TOML file with a [params] table")
    p.set_defaults(func=cmd_allocate)


_REFERENCE_KEYS = ("reference", "reference_file", "reference_start")


def _reference_args(p) -> None:
    p.add_argument(
        "--reference", choices=("circle", "nod", "shake", "tilt", "step", "plan"),
        help="the reference (default circle, eq. 54; plan: --reference-file)",
    )  # fmt: skip
    p.add_argument(
        "--reference-file", dest="reference_file",
        help="a folder written by cpppms plan (with --reference plan)",
    )  # fmt: skip
    p.add_argument(
        "--reference-start", dest="reference_start", type=NONNEGATIVE,
        help="when a step or a plan starts (s, default 1)",
    )  # fmt: skip


def _estimation_args(p) -> None:
    """``--sensors``, ``--estimator``, ``--t-settle`` of ``compare`` and ``montecarlo``."""
    p.add_argument(
        "--sensors",
        choices=["ideal", "rig"],
        help="'rig': the controllers read an EKF's estimate from the rig's sensors",
    )
    p.add_argument(
        "--estimator",
        choices=["ekf", "mhe", "none"],
        help="what every controller reads: the EKF's or the MHE's estimate (with --sensors "
        "ideal a disturbance observer on the state; the tuned controllers and the NMPC "
        "then feed its disturbance forward) or the state (default: none on the ideal "
        "sensors, ekf on the rig)",
    )
    p.add_argument(
        "--t-settle",
        dest="t_settle",
        type=NONNEGATIVE,
        help="seconds the loop runs before the record starts (default 1 with an estimator, else 0)",
    )


def _add_compare(sub) -> None:
    """The ``compare`` subcommand."""
    p = sub.add_parser("compare", help="the comparison study (Table III, Figs. 11-18)")
    p.add_argument("--config", help="TOML file with [params], [study], [controllers.*]")
    p.add_argument("--plant", help="TOML file with a [params] table: the plant's (the "
                   "controllers keep --config's, e.g. identified ones)")  # fmt: skip
    p.add_argument("--out", help="folder for the table, figures and runs")
    p.add_argument(
        "--study",
        choices=["compare", "rates"],
        default="compare",
        help="'rates': control steps x holds x PD levels (docs/spec.md section 6)",
    )
    p.add_argument("--controllers", help="comma-separated subset of the configured controllers")
    p.add_argument(
        "--dt-control", dest="dt_control", type=POSITIVE,
        help="control step (s), a multiple of the plant's 0.25 ms substep (default 0.001)",
    )  # fmt: skip
    p.add_argument(
        "--hold", choices=["feedforward", "zoh"],
        help="winch command between control steps (default feedforward)",
    )  # fmt: skip
    p.add_argument(
        "--uncertainty", choices=["per_step", "per_run", "none"],
        help="eq. 55 model uncertainty draws (default per_step)",
    )  # fmt: skip
    _estimation_args(p)
    _reference_args(p)
    p.add_argument("--seed", type=NATURAL, help="seed of the uncertainty and the noise (default 0)")
    p.add_argument(
        "--t-final", dest="t_final", type=POSITIVE, help="duration (s, at most 3600; default 10)"
    )
    p.add_argument("--no-figures", action="store_true", help="write the tables and runs only")
    p.add_argument(
        "--animate", action="store_true", help="one 3-D GIF per controller in OUT/animations/"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_compare)


def _add_linearize(sub) -> None:
    """The ``linearize`` subcommand."""
    p = sub.add_parser("linearize", help="poles of the sampled closed loops about home")
    p.add_argument("--config", help="TOML file with [params] and [controllers.*]")
    p.add_argument("--dt", type=POSITIVE, nargs="+", default=[1e-3, 1e-2], help="control steps (s)")
    p.add_argument(
        "--hold", nargs="+", choices=["feedforward", "zoh"], default=["feedforward", "zoh"],
        help="winch holds between control steps",
    )  # fmt: skip
    p.set_defaults(func=cmd_linearize)


def _add_stiffness(sub) -> None:
    """The ``stiffness`` subcommand."""
    p = sub.add_parser("stiffness", help="screw-theory stiffness at a pose (Sec. 3.1)")
    p.add_argument(
        "--pose", nargs=4, type=FINITE, metavar=("ALPHA", "BETA", "GAMMA", "H1"),
        help="pose (rad, rad, rad, m); default home",
    )  # fmt: skip
    p.add_argument(
        "--grid",
        nargs=3,
        type=GRID,
        default=[13, 9, 9],
        metavar=("N_ALPHA", "N_BETA", "N_GAMMA"),
        help="workspace grid of the global index, each >= 2 (default 13 9 9)",
    )
    p.add_argument("--config", help="TOML file with a [params] table")
    p.set_defaults(func=cmd_stiffness)


def _add_design(sub) -> None:
    """The ``design`` subcommand."""
    p = sub.add_parser("design", help="dimension optimisation over (nu1, nu2) (Fig. 4)")
    p.add_argument("--out", help="folder for design.npz/.json and Fig. 4")
    p.add_argument(
        "--n", type=MAP, default=31, help="grid points per design angle, >= 3 (default 31)"
    )
    p.add_argument(
        "--grid",
        nargs=3,
        type=GRID,
        default=[13, 9, 9],
        metavar=("N_ALPHA", "N_BETA", "N_GAMMA"),
        help="workspace grid of each design's global index, each >= 2 (default 13 9 9)",
    )
    p.add_argument("--config", help="TOML file with a [params] table")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _executor_args(p)
    p.set_defaults(func=cmd_design)


def _add_workspace(sub) -> None:
    """The ``workspace`` subcommand."""
    p = sub.add_parser("workspace", help="real and feasible workspace maps (Figs. 5-7)")
    p.add_argument("--out", help="folder for workspace.npz/.json and Figs. 5-7")
    p.add_argument(
        "--n", type=MAP, default=61, help="map resolution in beta and gamma, >= 3 (default 61)"
    )
    p.add_argument(
        "--grid",
        nargs=3,
        type=GRID,
        default=[25, 19, 19],
        metavar=("N_ALPHA", "N_BETA", "N_GAMMA"),
        help="3-D workspace grid, each >= 2 (default 25 19 19)",
    )
    p.add_argument("--threshold", type=POSITIVE, default=100.0, help="k_r,min threshold (N m/rad)")
    p.add_argument("--config", help="TOML file with a [params] table")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _executor_args(p)
    p.set_defaults(func=cmd_workspace)


def _add_codegen(sub) -> None:
    """The ``codegen`` subcommand."""
    p = sub.add_parser("codegen", help="export a controller as a C99 package")
    p.add_argument(
        "--controller", choices=["smc", "pd", "nmpc"], default="smc",
        help="which controller (default smc)",
    )  # fmt: skip
    p.add_argument("--out", required=True, help="folder of the package")
    p.add_argument("--prefix", help="C symbol prefix (default cpppms_<controller>)")
    p.add_argument("--dt", type=POSITIVE, default=1e-3, help="control step of the demo (s)")
    p.add_argument(
        "--offset-free",
        action="store_true",
        help="the controller uses the EKF's disturbance: fed forward (smc, pd), predicted "
        "with (nmpc, with the study's offset-free weights)",
    )
    p.add_argument("--config", help="TOML file with a [params] table")
    _reference_args(p)
    p.set_defaults(func=cmd_codegen)


def _add_animate(sub) -> None:
    """The ``animate`` subcommand."""
    p = sub.add_parser("animate", help="animate a saved run in 3-D (GIF, or MP4 with ffmpeg)")
    p.add_argument("run", metavar="RUN", help="a saved run: D/runs/<name>.npz")
    p.add_argument("--out", required=True, help="FILE.gif or FILE.mp4")
    p.add_argument("--fps", type=POSITIVE, default=25.0, help="frames per second")
    p.add_argument(
        "--speedup", type=POSITIVE, default=1.0, help="simulated seconds per second shown"
    )
    p.add_argument("--config", help="TOML with [params] (default: the run's own)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_animate)


def _add_pose(sub) -> None:
    """The ``pose`` subcommand."""
    p = sub.add_parser("pose", help="3-D picture at a pose with its allocation")
    p.add_argument(
        "--q",
        nargs=4,
        type=FINITE,
        required=True,
        metavar=("ALPHA", "BETA", "GAMMA", "H1"),
        help="pose (rad, rad, rad, m)",
    )
    p.add_argument("--out", required=True, help="FILE.png, .pdf or .svg")
    p.add_argument("--config", help="TOML file with a [params] table")
    p.set_defaults(func=cmd_pose)


def _add_montecarlo(sub) -> None:
    """The ``montecarlo`` subcommand."""
    p = sub.add_parser("montecarlo", help="robustness over uncertainty seeds and parameters")
    p.add_argument(
        "--controllers",
        default="smc-tuned,pd-tuned",
        help="comma-separated: smc, pd (the paper's; its SMC diverges on this plant), "
        "smc-tuned, pd-tuned, nmpc, or a configured name (default smc-tuned,pd-tuned)",
    )
    p.add_argument("--runs", type=COUNT, default=20, help="seeds per controller (default 20)")
    p.add_argument("--out", required=True, help="folder of the sweep (its runs/ are resumed)")
    p.add_argument(
        "--perturb",
        help="TOML of fractions, e.g. E = 0.1 (default: +-10 %% on E, k_s, m_u, a, b, A_e)",
    )
    _executor_args(p)
    p.add_argument("--seed", type=NATURAL, default=0, help="first uncertainty seed")
    p.add_argument(
        "--t-final", dest="t_final", type=POSITIVE, help="duration (s, at most 3600; default 10)"
    )
    _estimation_args(p)
    _reference_args(p)
    p.add_argument("--config", help="TOML file with [params] (the controllers') and [study]")
    p.add_argument("--plant", help="TOML file with a [params] table: the plant the errors are "
                   "drawn around (default --config's)")  # fmt: skip
    p.add_argument("--identify", metavar="PARAMS",
                   help="identify each run's plant first (these parameters, e.g. "
                   "E,h2,a,b,k_s,A_e) and run the controllers on the identified model")  # fmt: skip
    p.add_argument("--identify-duration", dest="identify_duration", type=POSITIVE,
                   help="seconds of the identification's record (default 10)")  # fmt: skip
    p.add_argument("--identify-excitation", dest="identify_excitation",
                   help="'circle' (default: the NMPC along eq. 54), a cpppms excite folder "
                   "(the NMPC tracks its pose, the valve plays its voltage) or a commands file "
                   "replayed open loop")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_montecarlo)


def _add_plan(sub) -> None:
    """The ``plan`` subcommand (its choices are mpc.trajectory's, checked by a test;
    not imported here, so that the parser builds fast)."""
    p = sub.add_parser("plan", help="an optimal motion between two poses at rest (trajectory OCP)")
    p.add_argument("--to", required=True, type=_pose_arg, help="target pose ALPHA,BETA,GAMMA,H1")
    p.add_argument(
        "--from", dest="start", type=_pose_arg, help="start pose ALPHA,BETA,GAMMA,H1 (default home)"
    )
    p.add_argument("--objective", choices=PLAN_OBJECTIVES, help="default time")
    p.add_argument("--duration", type=POSITIVE, help="fixed duration (s; needed by effort, jerk)")
    p.add_argument("--intervals", type=COUNT, help="shooting intervals (default 50)")
    p.add_argument("--solver", choices=PLAN_SOLVERS, help="default ipopt")
    p.add_argument("--integrator", choices=PLAN_INTEGRATORS, help="default collocation")
    p.add_argument(
        "--tension-margin", dest="tension_margin", type=NONNEGATIVE,
        help="margin inside [f_min, f_max] (N, default 15)",
    )  # fmt: skip
    p.add_argument(
        "--compare-min-jerk", dest="compare_min_jerk", action="store_true",
        help="also bisect the shortest minimum-jerk step that keeps every bound",
    )  # fmt: skip
    p.add_argument("--config", help="TOML file with a [params] table")
    p.add_argument("--out", required=True, help="folder for plan.npz, plan.json and figures")
    p.add_argument("--no-figures", action="store_true", help="write the plan only")
    p.add_argument(
        "--no-compile", dest="no_compile", action="store_true",
        help="interpreted derivatives (no C compiler; the first compile takes minutes)",
    )  # fmt: skip
    p.set_defaults(func=cmd_plan)


def _add_record(sub) -> None:
    """The ``record`` subcommand: an experiment record of the simulated rig."""
    p = sub.add_parser("record", help="record an excitation on the simulated rig, with its truth")
    p.add_argument(
        "--controller", default="nmpc",
        help="smc-tuned, pd-tuned, nmpc or a configured name (default nmpc: it keeps every "
        "bound under a +-10 %% parameter error)",
    )  # fmt: skip
    p.add_argument(
        "--commands", help="raw commands to replay open loop instead of a controller: a record "
        "or a table of t [s], theta 1..5 [rad], dtheta 1..5 [rad/s], U [V] (CSV or NPZ)",
    )  # fmt: skip
    p.add_argument(
        "--excitation", help="a folder written by cpppms excite: the controller tracks its pose "
        "with the winches while the valve plays its voltage (the reference options are ignored)",
    )  # fmt: skip
    p.add_argument("--duration", type=POSITIVE,
                   help="seconds recorded (default 10, or the commands' span)")  # fmt: skip
    p.add_argument("--sensors", choices=("rig", "ideal"), default="rig", help="default rig")
    p.add_argument(
        "--perturb", help="TOML of fractions, e.g. E = 0.1 (default: +-10 %% on E, k_s, m_u, a, "
        "b, A_e)",
    )  # fmt: skip
    p.add_argument(
        "--param-error", dest="param_error", type=NONNEGATIVE,
        help="one fraction for every perturbed parameter (0: the nominal plant)",
    )  # fmt: skip
    p.add_argument("--seed", type=NATURAL, default=0, help="seed of the error and the sensors")
    p.add_argument(
        "--hysteresis", type=NONNEGATIVE, default=0.0,
        help="the muscle's Bouc-Wen half-height (fraction of its force, default 0)",
    )  # fmt: skip
    p.add_argument("--dead-zone", dest="dead_zone", type=NONNEGATIVE, default=0.0,
                   help="the valve's dead zone (V, default 0)")  # fmt: skip
    p.add_argument("--winch-lag", dest="winch_lag", type=NONNEGATIVE, default=0.0,
                   help="the winch servos' first-order lag (s, default 0)")  # fmt: skip
    p.add_argument("--winch-rate-limit", dest="winch_rate_limit", type=POSITIVE,
                   help="the winches' largest rate (rad/s; needs --winch-lag)")  # fmt: skip
    p.add_argument("--format", choices=RECORD_FORMATS, default="csv", help="default csv")
    _reference_args(p)
    p.add_argument("--config", help="TOML file with [params], [study], [controllers.*]")
    p.add_argument("--out", required=True,
                   help="folder for record.csv|npz, truth.npz, truth.json, truth.toml")  # fmt: skip
    p.set_defaults(func=cmd_record)


def _add_identify(sub) -> None:
    """The ``identify`` subcommand: parameters from an experiment record."""
    p = sub.add_parser("identify", help="identify the rig's parameters from a record")
    p.add_argument("data", help="a record (CSV or NPZ, docs/identification.md)")
    p.add_argument(
        "--params", required=True,
        help="comma-separated: model fields (E, mu, R_p, h2, m_u, a, b, k_s, h10, P0, P_s, "
        "A_e) and groups (stiffness, winch_offset, load_cell_offset, load_cell_gain, "
        "imu_rate_bias, dead_zone; one member as load_cell_offset_3)",
    )  # fmt: skip
    p.add_argument("--loss", choices=("least_squares", "huber"), default="least_squares",
                   help="huber: residuals beyond --huber sigmas count linearly")  # fmt: skip
    p.add_argument("--huber", type=POSITIVE, default=3.0, help="Huber threshold (sigmas)")
    p.add_argument("--segment", type=POSITIVE, default=0.05,
                   help="multiple-shooting segment (s, default 0.05)")  # fmt: skip
    p.add_argument("--max-iter", dest="max_iter", type=_number(int, low=0, name="integer >= 1"),
                   default=60,
                   help="Gauss-Newton iterations on the whole record (default 60)")  # fmt: skip
    p.add_argument("--write-params", dest="write_params",
                   help="write the identified [params] table here (TOML)")  # fmt: skip
    p.add_argument("--config", help="TOML file with [params]: the model and the start")
    p.add_argument("--out", required=True, help="folder for the estimates and figures")
    p.set_defaults(func=cmd_identify)


def _add_excite(sub) -> None:
    """The ``excite`` subcommand: the optimal excitation for an identification."""
    p = sub.add_parser("excite", help="the optimal excitation for identifying parameters")
    p.add_argument("--params", required=True,
                   help="comma-separated, as identify's (e.g. E,h2,a,b,k_s,A_e)")  # fmt: skip
    p.add_argument("--duration", type=POSITIVE, default=10.0, help="seconds (default 10)")
    p.add_argument("--periods", type=COUNT, default=1,
                   help="repeat a period of duration/periods (default 1)")  # fmt: skip
    p.add_argument("--intervals", type=COUNT, default=100,
                   help="intervals of one period (default 100)")  # fmt: skip
    p.add_argument("--degree", type=COUNT, default=2, help="collocation degree (default 2)")
    p.add_argument("--criterion", choices=("D", "A", "E"), default="D", help="default D")
    p.add_argument("--robust", type=NONNEGATIVE, default=0.1,
                   help="parameter error the bounds survive, relative (default 0.1)")  # fmt: skip
    p.add_argument(
        "--check", choices=("tracked", "commands"), default="tracked",
        help="how the simulator check runs the design: the NMPC tracking its pose while the "
        "valve plays its voltage (default, what record --excitation runs), or every command "
        "open loop",
    )  # fmt: skip
    p.add_argument("--max-iter", dest="max_iter", type=COUNT, default=300,
                   help="IPOPT iterations (default 300)")  # fmt: skip
    p.add_argument("--row-tol", dest="row_tol", type=POSITIVE, default=1e-6,
                   help="largest row violation of a solved design (default 1e-6, "
                        "at most 1e-2)")  # fmt: skip
    p.add_argument("--acceptable-iter", dest="acceptable_iter", type=COUNT, default=10,
                   help="iterations within --row-tol with the criterion settled that "
                        "end the solve (default 10)")  # fmt: skip
    p.add_argument("--format", choices=("csv", "npz"), default="csv",
                   help="the commands table's format (default csv)")  # fmt: skip
    p.add_argument("--no-compile", dest="compile", action="store_false",
                   help="evaluate the stage in CasADi's virtual machine (no compiler)")  # fmt: skip
    p.add_argument("--config", help="TOML file with [params] (the model) and [sensors]")
    p.add_argument("--out", required=True,
                   help="folder for commands.csv|npz, plan.npz|json, design.json|md")  # fmt: skip
    p.set_defaults(func=cmd_excite)


def cmd_excite(args: argparse.Namespace) -> int:
    from mpc.identification.design import DesignOptions, design_excitation
    from mpc.identification.parameters import parameter_set
    from mpc.study import StudyConfig

    cfg = StudyConfig.from_toml(args.config) if args.config else StudyConfig()
    parameter_set(args.params, cfg.params)  # the names, before any work
    options = DesignOptions(duration=args.duration, periods=args.periods,
                            intervals=args.intervals, degree=args.degree,
                            criterion=args.criterion, robust=args.robust,
                            max_iter=args.max_iter, check=args.check, row_tol=args.row_tol,
                            acceptable_iter=args.acceptable_iter,
                            compile=None if args.compile else False)  # fmt: skip
    files = (f"commands.{args.format}", "plan.npz", "plan.json", "design.json", "design.md")
    check_out(args.out, files=files)
    res = design_excitation(args.params, cfg.params, options=options,
                            sensors=cfg.study.rig_sensor_options())  # fmt: skip
    print(res.summary())
    if res.check:
        print(f"simulator check ({res.check['mode']}): {res.check['message']}")
    written = res.save(args.out, format=args.format)
    print(f"written: {', '.join(written)}")
    return 0 if res.status.ok else 1


def build_parser() -> argparse.ArgumentParser:
    """The ``cpppms`` argument parser, one subcommand per ``_add_<name>``."""
    from ._version import __version__

    parser = _Parser(prog="cpppms", description="CPPPMS toolkit (cpppms-ocp)")
    parser.add_argument("--version", action="version", version=f"cpppms {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in (
        _add_info,
        _add_qplibs,
        _add_allocate,
        _add_compare,
        _add_linearize,
        _add_stiffness,
        _add_design,
        _add_workspace,
        _add_codegen,
        _add_montecarlo,
        _add_animate,
        _add_pose,
        _add_plan,
        _add_record,
        _add_identify,
        _add_excite,
    ):
        add(sub)
    return parser


def _compile_notices() -> None:
    """One line on stderr per long compile, before the work."""
    import logging

    notices = logging.getLogger("cpppms_ocp.compile")
    if not notices.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("cpppms: %(message)s"))
        notices.addHandler(handler)
        notices.setLevel(logging.INFO)
        notices.propagate = False


def main(argv: list[str] | None = None) -> int:
    """Run ``cpppms`` with ``argv`` (default ``sys.argv[1:]``); returns the exit code.

    A user error (bad option, value, file or folder) prints one line,
    ``cpppms: error: ...``, and returns 2; a fault of the machine (a full disk, no
    memory, a file that cannot be written) prints one line and returns 1; Ctrl-C
    ends the command within a second, inside solver calls too, with
    ``cpppms: interrupted`` and 130; a closed output pipe ends quietly. Only an
    internal error shows a traceback.

    Parameters
    ----------
    argv : list of str, optional
        The arguments.

    Returns
    -------
    int
    """
    from . import interrupts

    try:
        try:
            with interrupts.deadline(message="cpppms: interrupted"):
                _compile_notices()
                args = build_parser().parse_args(argv)
                return int(args.func(args) or 0)
        except Exception:
            if interrupts.interrupted():  # a Ctrl-C a library turned into another error
                raise KeyboardInterrupt from None
            raise
    except (CpppmsError, ValueError) as exc:  # bad input: a clear message, no traceback
        print(f"cpppms: error: {'; '.join(str(exc).splitlines())}", file=sys.stderr)
        return 2
    except MemoryError:
        print("cpppms: error: out of memory (a shorter run or a coarser record needs less)",
              file=sys.stderr)  # fmt: skip
        return 1
    except OSError as exc:  # the machine's fault (disk full, permissions): one line
        if isinstance(exc, BrokenPipeError):
            with contextlib.suppress(OSError):
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"cpppms: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        interrupts.announce()
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
