"""Closed-loop simulation of a controller on the flexible plant."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from cpppms_ocp.compiled import BufferedFunction
from cpppms_ocp.errors import OptionError
from cpppms_ocp.io import atomic_savez, atomic_write_json
from cpppms_ocp.model import DISTURBANCE, CpppmsModel
from cpppms_ocp.options import option, options_class, unknown_names_error
from cpppms_ocp.references import Reference
from cpppms_ocp.results import Result, Status, save_folder

from .estimation.base import Estimator, EstimatorReport, StateFeedback
from .estimation.sensors import Sensors
from .plant import DEFAULT_SUBSTEP, HOLDS, Plant
from .protocols import Controller

__all__ = ["SimulationOptions", "SimulationResult", "simulate"]

Uncertainty = Literal["per_step", "per_run", "none"]
UNCERTAINTIES = ("per_step", "per_run", "none")


@dataclass(kw_only=True)
class SimulationResult(Result):
    """Logged closed-loop run (every ``dt_log`` seconds).

    Attributes
    ----------
    t : ndarray (n,)
        Log times (s).
    x : ndarray (n, 9)
        Plant states ``[q, dq, P]``.
    q_r, dq_r : ndarray (n, 4)
        References.
    theta, dtheta : ndarray (n, 5)
        Winch commands of the step in force at each log time (rad, rad/s).
    U : ndarray (n,)
        Valve voltage (V).
    w : ndarray (n, 4)
        Demanded generalized force.
    tensions : ndarray (n, 5)
        Cable tensions on the plant at the log times (N).
    pressure_ref : ndarray (n,)
        Allocated pressure (Pa).
    alloc_status : ndarray (n,) of str
        :class:`~cpppms_ocp.results.Status` value of the step in force (optimal,
        infeasible, solver_failed).
    step_time : ndarray (m,)
        Wall time of every controller step (s).
    diverged : bool
    diverged_at : float or None
        Time of divergence (s).
    reason : str
    alloc_failures : int
        Control steps whose allocation failed (INFEASIBLE or SOLVER_FAILED); steps
        whose solver stopped at its iteration limit are counted in
        ``metadata["iteration_limits"]``.
    metadata : dict
        Controller, gains, steps, hold, uncertainty, seed.
    """

    t: np.ndarray
    x: np.ndarray
    q_r: np.ndarray
    dq_r: np.ndarray
    theta: np.ndarray
    dtheta: np.ndarray
    U: np.ndarray
    w: np.ndarray
    tensions: np.ndarray
    pressure_ref: np.ndarray
    alloc_status: np.ndarray
    step_time: np.ndarray
    diverged: bool = False
    diverged_at: float | None = None
    reason: str = ""
    alloc_failures: int = 0
    metadata: dict = field(default_factory=dict)

    _arrays = "t x q_r dq_r theta dtheta U w tensions pressure_ref alloc_status step_time".split()

    @property
    def q(self) -> np.ndarray:
        return self.x[:, :4]

    @property
    def dq(self) -> np.ndarray:
        return self.x[:, 4:8]

    @property
    def pressure(self) -> np.ndarray:
        return self.x[:, 8]

    def errors(self) -> tuple[np.ndarray, np.ndarray]:
        """Tracking errors ``(q - q_r, dq - dq_r)``."""
        return self.q - self.q_r, self.dq - self.dq_r

    @property
    def status(self) -> Status:
        """DIVERGED if the run was stopped, else COMPLETED."""
        return Status.DIVERGED if self.diverged else Status.COMPLETED

    def summary(self) -> str:
        """Outcome and tracking errors in physical units."""
        e, _ = self.errors()
        name = self.metadata.get("controller", {}).get("controller", "run")
        head = f"{name} on {self.metadata.get('reference', '?')}: {self.status.value}"
        if self.diverged:
            head += f" at t = {self.diverged_at:.3f} s ({self.reason})"
        if not len(e):
            return head
        return (
            f"{head}; {self.t[-1]:.2f} s logged, max angle error "
            f"{np.max(np.abs(e[:, :3])):.3g} rad, "
            f"max length error {np.max(np.abs(e[:, 3])):.3g} m, "
            f"{self.alloc_failures} non-optimal allocations"
        )

    def save(self, folder: str | Path, name: str = "run") -> list[str]:
        """Write ``folder/name.npz`` (arrays) and ``folder/name.json`` (metadata),
        atomically; returns the two files (:meth:`load` reads them back)."""
        path = save_folder(folder) / name
        atomic_savez(path.with_suffix(".npz"), **{k: getattr(self, k) for k in self._arrays})
        meta = {
            "diverged": self.diverged,
            "diverged_at": self.diverged_at,
            "reason": self.reason,
            "alloc_failures": self.alloc_failures,
            "metadata": self.metadata,
        }
        atomic_write_json(path.with_suffix(".json"), meta)
        return [str(path.with_suffix(".npz")), str(path.with_suffix(".json"))]

    @classmethod
    def load(cls, path: str | Path) -> SimulationResult:
        """Read a run written by :meth:`save` (``path``: the .npz, the .json or the
        stem); a file that is not such a run raises ``ValueError`` saying which."""
        path = Path(path)
        npz, meta_path = path.with_suffix(".npz"), path.with_suffix(".json")
        if npz.is_file() and not zipfile.is_zipfile(npz):
            raise ValueError(f"{npz} is not a saved run (not an NPZ archive)")
        try:
            with np.load(npz, allow_pickle=False) as data:
                missing = [k for k in cls._arrays if k not in data.files]
                if missing:
                    raise ValueError(f"{npz} is not a saved run: it has no {missing}")
                arrays = {k: data[k] for k in cls._arrays}
        except (OSError, EOFError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{npz} is not a saved run (not an NPZ archive: {exc})") from None
        try:
            meta = json.loads(meta_path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{meta_path} is not a saved run's JSON ({exc})") from None
        keys = {"diverged", "diverged_at", "reason", "alloc_failures", "metadata"}
        if not isinstance(meta, dict) or set(meta) != keys:
            raise ValueError(f"{meta_path} is not a saved run's JSON (keys {sorted(keys)})")
        return cls(**arrays, **meta)


@options_class
class SimulationOptions:
    """Settings of one closed-loop run (:func:`simulate`).

    Attributes
    ----------
    t_final : float or None
        Duration (s), in (0, 3600]; ``None``: ``Params.t_final`` (10 s).
    dt_control : float
        Control step (s), > 0; default 1 ms (docs/spec.md section 6).
    dt_log : float or None
        Logging step (s), a whole multiple of ``dt_control``; ``None``:
        ``Params.dt_log`` (0.01 s).
    hold : {"feedforward", "zoh"}
        Winch command between control instants (docs/spec.md section 6).
    uncertainty : {"per_step", "per_run", "none"}
        Eq. 55: the plant's M and bias are the controller's times ``(1 + 0.05 r)``,
        with independent draws ``r_M, r_b`` uniform in (0, 1) from
        ``numpy.random.default_rng(seed)``, drawn every control step or once.
    seed : int
        Seed of those draws, >= 0.
    substep : float
        RK4 substep of the plant (s), > 0 (when :func:`simulate` builds it).
    max_alloc_failures : int
        Consecutive failed allocations (INFEASIBLE or SOLVER_FAILED) after which the
        run counts as diverged, >= 1.
    progress : bool
        Show a tqdm progress bar.
    label : str
        The progress bar's label (default the controller's name).
    compile : bool or None
        Compile the plant's step Function (default: if a compiler is found).
    t_settle : float
        The loop first runs this long (s) on the reference before t = 0, as a rig
        already moving when the record starts: the estimator converges and the
        start-up transient of a plant unlike the model dies out. Only t >= 0 is
        logged (the errors); the tension and pressure envelope, the allocation
        failures and a divergence count from the start. Default 0 (the paper's
        study); a whole multiple of ``dt_control``, at most 60 s.
    """

    t_final: float | None = option(None, gt=0.0, le=3600.0, unit="s", none_ok=True)
    dt_control: float = option(1e-3, gt=0.0, unit="s")
    dt_log: float | None = option(None, gt=0.0, unit="s", none_ok=True)
    hold: str = option("feedforward", kind="choice", choices=HOLDS)
    uncertainty: str = option("per_step", kind="choice", choices=UNCERTAINTIES)
    seed: int = option(0, kind="int", ge=0)
    substep: float = option(DEFAULT_SUBSTEP, gt=0.0, unit="s")
    max_alloc_failures: int = option(50, kind="int", ge=1)
    progress: bool = option(False, kind="bool")
    label: str = option("", kind="any")
    compile: bool | None = option(None, kind="bool", none_ok=True)
    t_settle: float = option(0.0, ge=0.0, le=60.0, unit="s")

    def _check(self) -> None:
        for name in ("t_settle", "dt_log"):
            value = getattr(self, name)
            if value is None:
                continue
            n = round(value / self.dt_control)
            if abs(n * self.dt_control - value) > 1e-9 * max(value, 1.0) or (
                name == "dt_log" and n < 1
            ):
                raise OptionError(
                    f"{name} = {value} s must be a whole multiple of dt_control = "
                    f"{self.dt_control} s"
                )


def simulate(
    plant_model: CpppmsModel,
    controller: Controller,
    reference: Reference,
    t_final: float | None = None,
    dt_control: float | None = None,
    *,
    options: SimulationOptions | None = None,
    x0=None,
    plant: Plant | None = None,
    sensors: Sensors | None = None,
    estimator: Estimator | None = None,
    **settings,
) -> SimulationResult:
    """Run ``controller`` on the flexible plant along ``reference``.

    One loop for every controller: the plant over a control step, the sensors, the
    estimator (:class:`~mpc.estimation.StateFeedback` on the ideal sensors by
    default: full-state feedback), the controller.

    Parameters
    ----------
    plant_model : CpppmsModel
        The plant (its parameters may differ from the controller's model).
    controller : Controller
        A :class:`mpc.protocols.Controller`. One with a ``sample_time`` (not None) is
        sampled every ``sample_time`` seconds (a multiple of ``dt_control``) and held
        in between.
    reference : Reference
        The reference trajectory.
    t_final, dt_control : float, optional
        Duration and control step (s): shortcuts of the options of the same names.
    options : SimulationOptions, optional
        The run's settings; ``**settings`` override them.
    x0 : array (9,), optional
        Initial state; default the reference at the start (t = -t_settle) with the
        pressure the controller allocates there.
    plant : Plant, optional
        A prebuilt plant of ``plant_model`` (reused across runs; its substep and
        realism are its own).
    sensors : Sensors, optional
        What the estimator reads each control step; default the ideal sensors of
        the plant.
    estimator : Estimator, optional
        A :class:`mpc.estimation.Estimator` the controller reads instead of the
        plant's state (its ``dt`` must be ``dt_control``); the estimation errors go
        into ``metadata["estimation"]``. An offset-free controller also gets its
        disturbance (``step(..., disturbance=)``) and needs one that estimates.
        Default :class:`~mpc.estimation.StateFeedback`.
    **settings
        :class:`SimulationOptions`; unknown names raise
        :class:`~cpppms_ocp.errors.OptionError`.

    Returns
    -------
    SimulationResult
        A diverging run stops cleanly with ``diverged = True``, the time and reason.
    """
    shortcuts = {
        k: v for k, v in (("t_final", t_final), ("dt_control", dt_control)) if v is not None
    }
    unknown = set(settings) - set(SimulationOptions.names())
    if unknown:
        raise unknown_names_error(unknown, "simulate", (*SimulationOptions.names(), "options",
                                  "x0", "plant", "sensors", "estimator"))  # fmt: skip
    o = (options or SimulationOptions()).replace(**shortcuts, **settings)
    if not isinstance(controller, Controller):
        raise TypeError(
            f"controller must implement mpc.protocols.Controller (name, sample_time, "
            f"offset_free, reset, step, solve_times, describe), got {type(controller).__name__}"
        )
    p = plant_model.params
    t_final = p.t_final if o.t_final is None else o.t_final
    dt_log = p.dt_log if o.dt_log is None else o.dt_log
    dt_control = o.dt_control
    o.replace(dt_log=dt_log)  # checks that the default dt_log is a multiple of dt_control
    n_settle = round(o.t_settle / dt_control)
    n_log_every = round(dt_log / dt_control)
    n_ctrl_every = _sample_every(controller, dt_control)
    sensors = sensors if sensors is not None else Sensors(plant_model, "ideal")
    estimator = estimator if estimator is not None else StateFeedback(controller.model)
    _check_estimation(controller, sensors, estimator, dt_control)
    plant = plant or Plant(plant_model, substep=o.substep, compile=o.compile)
    run = _Run(plant_model, controller, reference, plant, plant.stepper(dt_control, o.hold), o.hold)
    rng = np.random.default_rng(o.seed)
    n_steps = round(t_final / dt_control)
    log = _Log.checked(n_steps // n_log_every + 1)
    x = run.initial_state(x0, -n_settle * dt_control)
    # the plant's own state: x and its internal states (the muscle's hysteresis, the
    # winches' actual angles: at rest at the first command)
    xp = None
    h1_lo, h1_hi = p.h1_range
    step_times = []
    r = rng.uniform(0.0, 1.0, 2) if o.uncertainty != "none" else np.zeros(2)
    fails_in_row = 0
    bar = None
    if o.progress:
        from tqdm import tqdm

        label = str(o.label) or controller.name
        bar = tqdm(total=n_steps + n_settle, desc=label, unit="step", leave=False)
    cmd = None
    est = _Estimation(sensors, estimator, x, -n_settle * dt_control)
    offset_free = controller.offset_free
    # an offset-free controller reads the estimator's disturbance from the start (zero)
    x_ctrl, d_hat = x, (np.zeros(DISTURBANCE.size) if offset_free else None)
    ready = None  # the estimator has given no report yet
    for k in range(-n_settle, n_steps + 1):
        t = k * dt_control
        if (k % n_ctrl_every == 0 and ready) or cmd is None:
            try:
                t0 = time.perf_counter()
                cmd = controller.step(t, x_ctrl, reference, disturbance=d_hat)
                step_times.append(time.perf_counter() - t0)
            except (ValueError, FloatingPointError, ArithmeticError) as exc:
                run.stop(t, f"controller failed: {exc}")
                break
            if cmd.status is Status.ITERATION_LIMIT:
                # the solver's last iterate is applied: usable, not a failure, counted
                run.iteration_limits += 1
                fails_in_row = 0
            elif cmd.status is not Status.OPTIMAL:
                fails_in_row += 1
                run.alloc_failures += 1
                if fails_in_row >= o.max_alloc_failures:
                    run.stop(
                        t,
                        f"allocation failed for {fails_in_row} consecutive steps "
                        f"({cmd.status.value})",
                    )
                    break
            else:
                fails_in_row = 0
        if xp is None:
            xp = plant.initial_state(x, cmd.theta)
        # advance the held command by the time since the controller's own sample
        since = (k % n_ctrl_every) * dt_control
        if k >= 0 and k % n_log_every == 0:
            log.record(t, x, cmd, reference, plant_model.tensions, run.winch_angles(xp, cmd, since))
        if k == n_steps:
            break
        if o.uncertainty == "per_step":
            r = rng.uniform(0.0, 1.0, 2)
        x_next = run.advance(xp, cmd, since, dt_control, r)
        why = _diverging(x_next, h1_lo, h1_hi, p)
        if why:
            run.stop(t + dt_control, why)
            break
        xp = x_next
        x = xp[:9]
        try:
            theta_end = run.winch_angles(xp, cmd, since + dt_control)
            report = est.update(t + dt_control, x, cmd, since, run.feedforward, theta_end)
        except (ValueError, FloatingPointError, ArithmeticError) as exc:
            run.stop(t + dt_control, f"estimator failed: {exc}")
            break
        if report.status is Status.DIVERGED:
            run.stop(t + dt_control, f"estimator diverged: {report.message}")
            break
        x_ctrl = report.state
        if not report.ready and ready is not False and cmd is not None:
            # the estimator has not started: the winches hold where they are (the
            # command's angle now, no rate) and the valve closes, until it has
            rate = cmd.dtheta if run.feedforward else 0.0
            cmd = dataclasses.replace(
                cmd, theta=cmd.theta + rate * (since + dt_control), dtheta=np.zeros(5), U=0.0
            )
        ready = report.ready
        d_hat = report.disturbance if offset_free else None
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    meta = {
        "controller": controller.describe(),
        "solve_times": controller.solve_times(),
        "reference": reference.name,
        "t_final": t_final,
        "dt_control": dt_control,
        "dt_log": dt_log,
        "hold": o.hold,
        "uncertainty": o.uncertainty,
        "seed": o.seed,
        "t_settle": o.t_settle,
        "substep": plant.substep,
        "plant": plant.describe(),
        "cable_law": p.cable_law,
        "params": p.to_dict(),  # the plant's: a saved run can be redrawn (cpppms animate)
        # control steps whose solver stopped at its iteration limit (step applied)
        "iteration_limits": run.iteration_limits,
        # extremes on the plant over every control interval (both ends), N and Pa
        **run.envelope(),
        "estimation": est.summary(),
    }
    return SimulationResult(
        **log.arrays(),
        step_time=np.array(step_times),
        diverged=run.diverged,
        diverged_at=run.diverged_at,
        reason=run.reason,
        alloc_failures=run.alloc_failures,
        metadata=meta,
    )


def _check_estimation(controller, sensors, estimator, dt_control) -> None:
    """Refuse a loop that cannot run: an estimator that needs the state on sensors
    that do not give it, a step other than the loop's, an offset-free controller
    without an estimated disturbance."""
    if not isinstance(estimator, Estimator):
        raise TypeError(
            f"estimator must implement mpc.estimation.Estimator (name, dt, needs_state, "
            f"estimates, reset, update, describe), got {type(estimator).__name__}"
        )
    if not isinstance(sensors, Sensors):
        raise TypeError(f"sensors must be mpc.estimation.Sensors, got {type(sensors).__name__}")
    if estimator.needs_state and not sensors.gives_state:
        what = "the controller reads" if not estimator.estimates else "the estimator reads"
        raise OptionError(
            f"the {sensors.kind!r} sensors give no full state, which {what}: use an "
            f"estimator that reads the sensors (ExtendedKalmanFilter(model), "
            f"measurement='sensors')"
        )
    dt_est = estimator.dt
    if dt_est is not None and abs(dt_est - dt_control) > 1e-12:
        raise OptionError(f"the estimator's dt = {dt_est} s must equal dt_control = {dt_control} s")
    if controller.offset_free and not estimator.estimates:
        raise OptionError(
            "an offset_free controller needs an estimator (estimator=...): it feeds "
            "the estimated disturbance forward"
        )


def _sample_every(controller, dt_control: float) -> int:
    """Control steps between the controller's samples."""
    ctrl_dt = controller.sample_time
    if ctrl_dt is None:
        return 1
    n = round(ctrl_dt / dt_control)
    if n < 1 or abs(n * dt_control - ctrl_dt) > 1e-9:
        raise OptionError(
            f"the controller's dt = {ctrl_dt} s must be a whole multiple of "
            f"dt_control = {dt_control} s"
        )
    return n


class _Log:
    """The logged arrays of a run (every ``dt_log``), NaN until written."""

    #: bytes per logged sample (the arrays below)
    ROW_BYTES = 8 * (1 + 9 + 4 + 4 + 5 + 5 + 1 + 4 + 5 + 1) + 4 * 16

    @classmethod
    def checked(cls, n: int) -> _Log:
        """A log of ``n`` samples, refused before the run when it would not fit in
        memory (at most a quarter of the machine's, 4 GB)."""
        need = n * cls.ROW_BYTES
        limit = 4 * 2**30
        with contextlib.suppress(ValueError, OSError, AttributeError):
            limit = min(limit, os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 4)
        if need > limit:
            raise OptionError(
                f"the record of {n} samples would need {need / 2**30:.1f} GB (at most "
                f"{limit / 2**30:.1f} GB): a shorter t_final or a longer dt_log"
            )
        return cls(n)

    def __init__(self, n: int):
        self.data: dict[str, Any] = {
            "t": np.full(n, np.nan),
            "x": np.full((n, 9), np.nan),
            "q_r": np.full((n, 4), np.nan),
            "dq_r": np.full((n, 4), np.nan),
            "theta": np.full((n, 5), np.nan),
            "dtheta": np.full((n, 5), np.nan),
            "U": np.full(n, np.nan),
            "w": np.full((n, 4), np.nan),
            "tensions": np.full((n, 5), np.nan),
            "pressure_ref": np.full(n, np.nan),
            "alloc_status": np.full(n, "", dtype="<U16"),
        }
        self.k = 0

    def record(self, t, x, cmd, reference, tension_fn, theta) -> None:
        """Log the sample at ``t``: the plant's tensions at its winches' actual
        angles ``theta``."""
        d, k = self.data, self.k
        q_r, dq_r, _ = reference(t)
        d["t"][k] = t
        d["x"][k] = x
        d["q_r"][k], d["dq_r"][k] = q_r, dq_r
        d["theta"][k], d["dtheta"][k] = cmd.theta, cmd.dtheta
        d["U"][k], d["w"][k] = cmd.U, cmd.w
        d["pressure_ref"][k] = cmd.pressure_ref
        d["alloc_status"][k] = Status(cmd.status).value
        d["tensions"][k] = np.array(tension_fn(x[:4], x[4:8], theta).full()).ravel()
        self.k += 1

    def arrays(self) -> dict[str, np.ndarray]:
        return {key: val[: self.k] for key, val in self.data.items()}


class _Run:
    """The plant side of a run: initial state, one control interval, the tension and
    pressure envelope over both ends of every interval, the stop reason."""

    def __init__(self, plant_model, controller, reference, plant, stepper, hold):
        self.model, self.controller, self.reference = plant_model, controller, reference
        self.plant = plant
        self.stepper, self.feedforward = stepper, hold == "feedforward"
        self.tension_fast = BufferedFunction(plant_model.tensions)
        self.T_lo, self.T_hi, self.P_lo, self.P_hi = np.inf, -np.inf, np.inf, -np.inf
        self.diverged, self.diverged_at, self.reason = False, None, ""
        self.alloc_failures = 0
        self.iteration_limits = 0

    def initial_state(self, x0, t0: float = 0.0) -> np.ndarray:
        """``x0``, or the reference at ``t0`` at the pressure the controller allocates."""
        controller = self.controller
        controller.reset()  # a stateful controller starts every run afresh
        if x0 is not None:
            return self.model.check_x(x0).copy()
        q_r0, dq_r0, _ = self.reference(t0)
        x = np.concatenate([q_r0, dq_r0, [self.model.params.P_mean]])
        cmd = controller.step(t0, x, self.reference)
        x[8] = cmd.pressure_ref  # the static pressure the allocation asks for
        controller.reset()  # a stateful controller must not keep that trial step
        return x

    def winch_angles(self, xp, cmd, since) -> np.ndarray:
        """The winches' actual angles in the plant's state ``xp``, ``since`` seconds
        into the command ``cmd`` (the command itself when they have no lag)."""
        theta = cmd.theta + (cmd.dtheta * since if self.feedforward else 0.0)
        return self.plant.winch_angles(xp, theta)

    def advance(self, x, cmd, since, dt, r) -> np.ndarray:
        """One control interval of the plant from ``x`` (its whole state) under the
        held ``cmd``."""
        theta = cmd.theta + (cmd.dtheta * since if self.feedforward else 0.0)
        x_next = self.stepper(x, theta, cmd.dtheta, cmd.U, r)[0]
        T_start = self.tension_fast(x[:4], x[4:8], self.winch_angles(x, cmd, since))[0]
        T_end = self.tension_fast(
            x_next[:4], x_next[4:8], self.winch_angles(x_next, cmd, since + dt)
        )[0]
        self.T_lo = min(self.T_lo, T_start.min(), T_end.min())
        self.T_hi = max(self.T_hi, T_start.max(), T_end.max())
        self.P_lo, self.P_hi = min(self.P_lo, x[8], x_next[8]), max(self.P_hi, x[8], x_next[8])
        return x_next

    def stop(self, t: float, reason: str) -> None:
        self.diverged, self.diverged_at, self.reason = True, t, reason

    def envelope(self) -> dict[str, Any]:
        finite_T, finite_P = np.isfinite(self.T_lo), np.isfinite(self.P_lo)
        return {
            "tension_range": [float(self.T_lo), float(self.T_hi)] if finite_T else None,
            "pressure_range": [float(self.P_lo), float(self.P_hi)] if finite_P else None,
        }


class _Estimation:
    """The loop's measurement and estimation: the sensors, then the estimator."""

    def __init__(self, sensors: Sensors, estimator: Estimator, x0, t0=0.0):
        self.sensors, self.estimator = sensors, estimator
        sensors.reset()
        # an estimator starts from the first readings, as on a rig; the identity
        # "estimator" passes the state through
        estimator.reset(None if estimator.estimates else x0)
        self.errors: list[np.ndarray] = []
        self.nees: list[float] = []
        self.times: list[float] = []
        self.update_times: list[float] = []
        self.refused = 0
        self.faults = 0
        self.fault_channels: set[str] = set()
        self.first_fault: float | None = None
        self.iteration_limits = 0
        self.t0 = t0

    def update(self, t, x, cmd, since, feedforward, theta_end) -> EstimatorReport:
        """The estimator's report at ``t``, after the interval just ended (the
        winches' actual angles at ``t``: ``theta_end``)."""
        rate = cmd.dtheta if feedforward else np.zeros(5)
        theta = cmd.theta + rate * since
        y = self.sensors.measure(t, x, theta_end)
        report = self.estimator.update(theta, rate, cmd.U, y)
        if report.status is Status.REJECTED:
            self.refused += 1
        elif report.status is Status.ITERATION_LIMIT:
            self.iteration_limits += 1
        elif report.status is Status.FAULT:
            self.faults += 1
            self.fault_channels.update(report.faults)
            if self.first_fault is None:
                self.first_fault = t
        if self.estimator.estimates:
            e = x - report.state
            self.errors.append(e)
            self.times.append(t)
            self.update_times.append(report.update_time)
            cov = report.covariance
            if cov is not None:
                try:
                    self.nees.append(float(e @ np.linalg.solve(cov, e)))
                except np.linalg.LinAlgError:
                    self.nees.append(math.inf)
        return report

    def summary(self) -> dict[str, Any] | None:
        """What the estimator did: for one that reads the sensors, its largest and
        RMS estimation errors and its time-averaged NEES (9 states) from one second
        after its start; for one that reads the full state (a disturbance observer
        on the ideal sensors), no estimation errors (it estimates nothing of the
        state); the median update time, the refused and faulty updates (None for
        state feedback)."""
        if not self.estimator.estimates:
            return None
        times = self.update_times
        out = {
            "sensors": self.sensors.kind,
            "estimator": self.estimator.name,
            "reads": "state" if self.estimator.needs_state else "sensors",
            "update_time_median": float(np.median(times)) if times else None,
            "refused_updates": self.refused,
            "fault_updates": self.faults,
            "fault_channels": sorted(self.fault_channels),
            "first_fault": self.first_fault,
            "iteration_limits": self.iteration_limits,
        }
        if self.estimator.needs_state:
            return out
        e = np.abs(np.array(self.errors)) if self.errors else np.zeros((0, 9))
        keep = np.array(self.times) >= self.t0 + 1.0 if len(e) else np.zeros(0, dtype=bool)
        late = e[keep] if keep.any() else e
        worst = late.max(axis=0) if len(late) else np.full(9, np.nan)
        rms = np.sqrt(np.mean(late**2, axis=0)) if len(late) else np.full(9, np.nan)
        nees = np.array(self.nees)
        nees_late = nees[keep[: len(nees)]] if len(nees) == len(keep) and keep.any() else nees
        out.update(
            angle_error_max=float(worst[:3].max()),
            length_error_max=float(worst[3]),
            rate_error_max=float(worst[4:8].max()),
            pressure_error_max=float(worst[8]),
            angle_error_rms=float(np.sqrt(np.mean(rms[:3] ** 2))),
            length_error_rms=float(rms[3]),
            pressure_error_rms=float(rms[8]),
            nees_mean=float(np.mean(nees_late)) if len(nees_late) else None,
        )
        return out


def _diverging(x: np.ndarray, h1_lo: float, h1_hi: float, p) -> str:
    """A reason if the state left the physical range, else ''."""
    if not np.all(np.isfinite(x)):
        return "state is not finite"
    beta, h1, P = x[1], x[3], x[8]
    if abs(beta) > 0.45 * math.pi:
        return f"beta = {beta:.3f} rad beyond +-0.45 pi"
    if abs(x[0]) > math.pi or abs(x[2]) > 0.45 * math.pi:
        return f"angles {x[:3].round(3).tolist()} rad out of range"
    if not h1_lo < h1 < h1_hi:
        return f"h1 = {h1:.4f} m left the support's valid range ({h1_lo:.4f}, {h1_hi:.4f}) m"
    if not 0.2 * p.P0 < P < 2.0 * p.P_s:
        return f"pressure P = {P:.4g} Pa out of range"
    if np.max(np.abs(x[4:8])) > 100.0:
        return f"rates {x[4:8].round(2).tolist()} beyond 100 rad/s (m/s)"
    return ""
