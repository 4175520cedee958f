"""Experiment records: what a rig logged during an excitation (docs/identification.md).

A record holds, on one time grid ``t`` (s, finite, strictly increasing):

- the applied commands at every row (:data:`COMMAND_COLUMNS`): the five winch angles
  (rad), their rates (rad/s; the rate feed-forward of the step in force, 0 for a
  plain hold) and the valve voltage (V);
- every sensor channel (:data:`CHANNEL_COLUMNS`, those of
  :data:`mpc.estimation.sensors.CHANNELS` in their SI units) at the rows where it was
  *taken*, NaN elsewhere (its group does not sample there, or the sample was lost);
- metadata: the sensor set, each group's period (s), the units, the source.

Files: CSV (one ``# cpppms-record {json}`` line of metadata, a header of columns
``name [unit]``, then one row per instant) or NPZ (the same columns as arrays, the
metadata as JSON). :func:`load_record` checks the metadata line, every column's name
and unit, and every row, and names the first bad one. A simulated record (from
:func:`record_experiment`, ``cpppms record``) has its truth beside it: the plant's
state at every row and the parameters it ran with (``truth.npz``).
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cpppms_ocp.errors import ModelInputError
from cpppms_ocp.io import atomic_savez, atomic_write_text
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.results import Status

from ..estimation.sensors import CHANNEL_GROUP, CHANNELS, SENSOR_GROUPS, Sensors

__all__ = [
    "CHANNEL_COLUMNS",
    "COMMAND_COLUMNS",
    "FORMAT",
    "CommandPlayback",
    "ExperimentRecord",
    "ValveExcitation",
    "load_excitation",
    "load_commands",
    "load_record",
    "record_experiment",
    "save_record",
]

#: the format's name and version (the CSV's first line, the NPZ's ``format``)
FORMAT = "cpppms-record 1"

_CHANNEL_UNITS = ("rad",) * 5 + ("N",) * 5 + ("m", "Pa") + ("rad",) * 3 + ("rad/s",) * 3
#: the commands' columns ``(name, unit)``, present at every row
COMMAND_COLUMNS: tuple[tuple[str, str], ...] = (
    *((f"theta {i}", "rad") for i in range(1, 6)),
    *((f"dtheta {i}", "rad/s") for i in range(1, 6)),
    ("U", "V"),
)
#: the sensor channels' columns ``(name, unit)``, NaN where not taken
CHANNEL_COLUMNS: tuple[tuple[str, str], ...] = tuple(zip(CHANNELS, _CHANNEL_UNITS))


def _header(name: str, unit: str) -> str:
    return f"{name} [{unit}]"


@dataclass(frozen=True)
class ExperimentRecord:
    """One experiment: time, applied commands, sensor channels, metadata.

    Attributes
    ----------
    t : ndarray (n,)
        Time of each row (s), finite and strictly increasing.
    commands : ndarray (n, 11)
        :data:`COMMAND_COLUMNS`: winch angles (rad), winch rates (rad/s), valve
        voltage (V), finite at every row.
    channels : ndarray (n, 18)
        :data:`CHANNEL_COLUMNS` in SI units; a value sits at the row where it was
        taken, NaN elsewhere.
    metadata : dict
        ``sensors`` (the sensor set), ``periods`` (s, per group of
        :data:`~mpc.estimation.sensors.SENSOR_GROUPS`; None: every row), ``units``
        (column to unit) and free entries (``source``, ``seed``, ...).
    """

    t: np.ndarray
    commands: np.ndarray
    channels: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float)
        n = t.size
        if t.ndim != 1 or n < 2:
            raise ModelInputError(f"a record needs at least 2 rows of time, got shape {t.shape}")
        for name, arr, width in (("commands", self.commands, 11), ("channels", self.channels, 18)):
            a = np.asarray(arr, dtype=float)
            if a.shape != (n, width):
                raise ModelInputError(f"{name} has shape {a.shape}, expected ({n}, {width})")
        _check_rows(t, np.asarray(self.commands, float), np.asarray(self.channels, float))
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "commands", np.asarray(self.commands, dtype=float))
        object.__setattr__(self, "channels", np.asarray(self.channels, dtype=float))

    @property
    def columns(self) -> list[str]:
        """Every column's header, ``name [unit]``, in the files' order."""
        return [_header("t", "s")] + [_header(*c) for c in COMMAND_COLUMNS + CHANNEL_COLUMNS]

    def channel(self, name: str) -> np.ndarray:
        """The column of the sensor channel ``name`` (n,), NaN where not taken."""
        names = [c[0] for c in CHANNEL_COLUMNS]
        if name not in names:
            raise ModelInputError(f"no channel {name!r}; channels: {', '.join(names)}")
        return self.channels[:, names.index(name)]

    def taken(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(t, values)`` of the rows where channel ``name`` was taken."""
        v = self.channel(name)
        ok = np.isfinite(v)
        return self.t[ok], v[ok]


def _check_rows(t: np.ndarray, commands: np.ndarray, channels: np.ndarray) -> None:
    """The first bad row, named: a time that is not finite or not increasing, a
    command that is not finite, a channel that is infinite."""
    bad_t = ~np.isfinite(t)
    if bad_t.any():
        k = int(np.argmax(bad_t))
        raise ModelInputError(f"row {k + 1}: t = {float(t[k])} s is not finite")
    step = np.diff(t)
    if np.any(step <= 0):
        k = int(np.argmax(step <= 0)) + 1
        raise ModelInputError(
            f"row {k + 1}: t = {float(t[k])!r} s does not follow the row before "
            f"({float(t[k - 1])!r} s): "
            "time must increase strictly"
        )
    bad = ~np.isfinite(commands)
    if bad.any():
        k, j = (int(v) for v in np.argwhere(bad)[0])
        name, unit = COMMAND_COLUMNS[j]
        raise ModelInputError(
            f"row {k + 1}, column {_header(name, unit)!r}: {float(commands[k, j])} is not a finite "
            "command (a command is applied at every row)"
        )
    bad = np.isinf(channels)
    if bad.any():
        k, j = (int(v) for v in np.argwhere(bad)[0])
        name, unit = CHANNEL_COLUMNS[j]
        raise ModelInputError(
            f"row {k + 1}, column {_header(name, unit)!r}: {float(channels[k, j])} is infinite "
            "(a missing sample is NaN or empty)"
        )


def _suffix_error(path: Path) -> ModelInputError:
    return ModelInputError(f"{path}: a record is .csv or .npz, not {path.suffix or 'no suffix'!r}")


def save_record(path: str | Path, record: ExperimentRecord) -> str:
    """Write ``record`` to ``path``: CSV (``.csv``) or NPZ (``.npz``), atomically.

    Parameters
    ----------
    path : str or Path
        The file; its suffix picks the format.
    record : ExperimentRecord
        The record.

    Returns
    -------
    str
        The path written.
    """
    path = Path(path)
    meta = {"format": FORMAT, **record.metadata}
    meta["units"] = {_header(*c).split(" [")[0]: c[1] for c in COMMAND_COLUMNS + CHANNEL_COLUMNS}
    meta["units"]["t"] = "s"
    data = np.column_stack([record.t, record.commands, record.channels])
    if path.suffix == ".csv":
        buf = io.StringIO()
        buf.write(f"# {FORMAT} {json.dumps(meta, sort_keys=True)}\n")
        buf.write(",".join(record.columns) + "\n")
        for row in data:
            buf.write(",".join("" if math.isnan(v) else repr(float(v)) for v in row) + "\n")
        atomic_write_text(path, buf.getvalue())
    elif path.suffix == ".npz":
        atomic_savez(path, data=data, columns=np.array(record.columns),
                     metadata=np.array(json.dumps(meta, sort_keys=True)))  # fmt: skip
    else:
        raise _suffix_error(path)
    return str(path)


def _parse_header(path: Path, columns: list[str], channels: bool = True) -> list[int | None]:
    """The file's column of each expected column, checking names and units; with
    ``channels=False`` a missing channel column is None (never measured)."""
    expected = [("t", "s"), *COMMAND_COLUMNS, *CHANNEL_COLUMNS]
    found: dict[str, tuple[int, str]] = {}
    for i, head in enumerate(columns):
        head = head.strip()
        if not head.endswith("]") or " [" not in head:
            raise ModelInputError(
                f"{path}: column {i + 1} {head!r} has no unit (write 'name [unit]')"
            )
        name, unit = head[:-1].split(" [", 1)
        if name in found:
            raise ModelInputError(f"{path}: column {head!r} appears twice")
        found[name] = (i, unit)
    known = {n for n, _ in expected}
    for name in found:
        if name not in known:
            raise ModelInputError(
                f"{path}: unknown column {name!r}; columns: t, "
                + ", ".join(n for n, _ in expected[1:])
            )
    index = []
    for name, unit in expected:
        if name not in found:
            what = "needed"
            if (name, unit) in CHANNEL_COLUMNS:
                if not channels:
                    index.append(None)
                    continue
                what = "a channel: write it, empty, if it was never measured"
            raise ModelInputError(f"{path}: missing column {_header(name, unit)!r} ({what})")
        i, got = found[name]
        if got != unit:
            raise ModelInputError(
                f"{path}: column {name!r} is in {got!r}; the format's unit is {unit!r} "
                "(convert it: SI units throughout)"
            )
        index.append(i)
    return index


def load_record(path: str | Path) -> ExperimentRecord:
    """Read a record written by :func:`save_record` (or by hand in its format).

    Parameters
    ----------
    path : str or Path
        A ``.csv`` or ``.npz`` file.

    Returns
    -------
    ExperimentRecord

    Raises
    ------
    ModelInputError
        Naming the first bad thing: the file, its format line, a missing, unknown or
        duplicated column, a unit that is not the format's, a row that is not
        numeric, a time that does not increase, a command that is not finite.
    """
    return _read_table(Path(path), strict=True)


def load_commands(path: str | Path) -> ExperimentRecord:
    """Read raw commands to replay (``cpppms record --commands``).

    The file is a record (:func:`load_record`; its commands are replayed) or a
    commands table in the record's format with the channel columns left out and the
    metadata line optional: ``t [s]``, ``theta 1 [rad]`` ... ``theta 5 [rad]``,
    ``dtheta 1 [rad/s]`` ... ``dtheta 5 [rad/s]``, ``U [V]``.

    Parameters
    ----------
    path : str or Path
        A ``.csv`` or ``.npz`` file.

    Returns
    -------
    ExperimentRecord
        Its commands; channels NaN where the file has none.

    Raises
    ------
    ModelInputError
        As :func:`load_record`, naming the first bad column or row.
    """
    return _read_table(Path(path), strict=False)


def _read_csv(path: Path, strict: bool):
    lines = path.read_text().splitlines()
    meta: dict = {}
    if lines and lines[0].startswith("#"):
        head, _, meta_text = lines[0][1:].strip().partition("{")
        if head.strip() != FORMAT:
            if strict and not head.startswith(FORMAT.split()[0]):
                raise ModelInputError(f"{path}: line 1 is not a '# {FORMAT} {{...}}' metadata line")
            raise ModelInputError(f"{path}: format {head.strip()!r}; this reader reads {FORMAT!r}")
        try:
            meta = json.loads("{" + meta_text)
        except json.JSONDecodeError as exc:
            raise ModelInputError(f"{path}: line 1: its metadata is not JSON ({exc.msg})") from None
        first = 1
    elif strict:
        raise ModelInputError(f"{path}: line 1 is not a '# {FORMAT} {{...}}' metadata line")
    else:
        first = 0
    if len(lines) <= first:
        raise ModelInputError(f"{path}: no header line")
    columns = lines[first].split(",")
    index = _parse_header(path, columns, channels=strict)
    rows = []
    for k, line in enumerate(lines[first + 1 :], start=1):
        cells = line.split(",")
        if len(cells) != len(columns):
            raise ModelInputError(
                f"{path}: row {k} (line {k + first + 1}) has {len(cells)} values, the header "
                f"{len(columns)}"
            )
        vals = []
        for j, cell in enumerate(cells):
            cell = cell.strip()
            try:
                vals.append(float(cell) if cell else math.nan)
            except ValueError:
                raise ModelInputError(
                    f"{path}: row {k} (line {k + first + 1}), column {columns[j].strip()!r}: "
                    f"{cell!r} is not a number"
                ) from None
        rows.append(vals)
    return np.array(rows, dtype=float).reshape(len(rows), len(columns)), index, meta


def _read_npz(path: Path, strict: bool):
    try:
        with np.load(path, allow_pickle=False) as z:
            data, columns = np.asarray(z["data"], float), [str(c) for c in z["columns"]]
            meta = json.loads(str(z["metadata"])) if "metadata" in z or strict else {}
    except (KeyError, ValueError, OSError) as exc:
        raise ModelInputError(
            f"{path}: not a record NPZ (data, columns, metadata): {exc}"
        ) from None
    if (strict or meta) and meta.get("format") != FORMAT:
        raise ModelInputError(
            f"{path}: format {meta.get('format')!r}; this reader reads {FORMAT!r}"
        )
    if data.ndim != 2 or data.shape[1] != len(columns):
        raise ModelInputError(f"{path}: data of shape {data.shape} for {len(columns)} columns")
    return data, _parse_header(path, columns, channels=strict), meta


def _read_table(path: Path, strict: bool) -> ExperimentRecord:
    if not path.is_file():
        raise ModelInputError(f"{path}: no such {'record' if strict else 'commands'} file")
    if path.suffix == ".csv":
        data, index, meta = _read_csv(path, strict)
    elif path.suffix == ".npz":
        data, index, meta = _read_npz(path, strict)
    else:
        raise _suffix_error(path)
    table = np.full((data.shape[0], len(index)), np.nan)
    for j, i in enumerate(index):
        if i is not None:
            table[:, j] = data[:, i]
    meta.pop("format", None)
    meta.pop("units", None)
    try:
        return ExperimentRecord(table[:, 0], table[:, 1:12], table[:, 12:], meta)
    except ModelInputError as exc:
        raise ModelInputError(f"{path}: {exc}") from None


class CommandPlayback:
    """Raw commands replayed open loop: a :class:`~mpc.protocols.Controller` that
    applies, at time ``t``, the last row at or before ``t`` (zero-order hold; the
    first row before it, the last after the end).

    Parameters
    ----------
    model : CpppmsModel
        The model (for reports; the commands do not use it).
    t : array (n,)
        Row times (s), strictly increasing; the run starts at ``t[0]``.
    commands : array (n, 11)
        :data:`COMMAND_COLUMNS` at each row.
    pressure0 : float, optional
        The muscle's pressure at the start (Pa), the simulator's initial pressure
        (default the model's ``P_mean``).
    """

    name = "commands"
    sample_time = None
    offset_free = False

    def __init__(self, model, t, commands, pressure0: float | None = None):
        self.model = model
        self.pressure0 = float(model.params.P_mean if pressure0 is None else pressure0)
        if not (math.isfinite(self.pressure0) and self.pressure0 > 0):
            raise ModelInputError(f"pressure0 = {self.pressure0} Pa must be a positive number")
        self.t = np.asarray(t, dtype=float)
        self.commands = np.asarray(commands, dtype=float)
        if self.commands.shape != (self.t.size, 11):
            raise ModelInputError(
                f"commands has shape {self.commands.shape}, expected ({self.t.size}, 11)"
            )

    def reset(self) -> None:
        pass

    def step(self, t, x, reference, disturbance=None):
        from ..protocols import ControlCommand

        k = int(np.clip(np.searchsorted(self.t, self.t[0] + t + 1e-9, side="right") - 1, 0,
                        self.t.size - 1))  # fmt: skip
        row = self.commands[k]
        nan5 = np.full(5, np.nan)
        return ControlCommand(row[:5].copy(), row[5:10].copy(), float(row[10]), np.full(4, np.nan),
                              self.pressure0, nan5, Status.OPTIMAL, 0.0, {"row": k})  # fmt: skip

    def solve_times(self) -> list[float]:
        return []

    def describe(self) -> dict[str, Any]:
        return {"kind": "commands", "rows": int(self.t.size),
                "span_s": float(self.t[-1] - self.t[0])}  # fmt: skip


class ValveExcitation:
    """A designed excitation run on a rig: ``controller`` tracks the design's pose
    with the winches while the valve plays the design's voltage.

    The cables are stiff: winch angles replayed open loop on a rig whose geometry or
    stiffness differs from the design's model let a cable go slack or overload it
    (docs/identification.md, "Experiment design"). The valve's voltage is what
    carries the information on the muscle and the valve (``a``, ``b``, ``A_e``), and
    the pressure is the slow state, so the valve is played open loop and the
    controller keeps the pose on the design's path and the cables in their bounds.
    The record holds the voltage applied (this one), as a fit reads it.

    Parameters
    ----------
    controller : Controller
        Tracks the reference (the design's pose,
        :meth:`~mpc.identification.design.ExcitationDesign.reference`).
    t : array (n,)
        Row times of the voltage (s), strictly increasing, from 0.
    U : array (n,)
        The valve voltage from each row to the next (V), finite.
    """

    name = "excitation"

    def __init__(self, controller, t, U):
        for attr in ("step", "reset", "solve_times", "describe"):
            if not callable(getattr(controller, attr, None)):
                raise TypeError(f"controller must be a Controller (it has no {attr}())")
        self.controller = controller
        self.model = controller.model
        self.t = np.asarray(t, dtype=float).ravel()
        self.U = np.asarray(U, dtype=float).ravel()
        if self.t.size == 0 or self.U.shape != self.t.shape:
            raise ModelInputError(
                f"U has {self.U.size} values, t {self.t.size}: one voltage per row, at least one"
            )
        if not (np.all(np.isfinite(self.t)) and np.all(np.diff(self.t) > 0)):
            raise ModelInputError("t (s) must be finite and strictly increasing")
        bad = np.flatnonzero(~np.isfinite(self.U))
        if bad.size:
            raise ModelInputError(f"U (V) at row {bad[0]} is {self.U[bad[0]]}: must be finite")

    @property
    def sample_time(self):
        return self.controller.sample_time

    @property
    def offset_free(self) -> bool:
        return self.controller.offset_free

    def reset(self) -> None:
        self.controller.reset()

    def step(self, t, x, reference, disturbance=None):
        import dataclasses

        cmd = self.controller.step(t, x, reference, disturbance)
        k = int(np.clip(np.searchsorted(self.t, t + 1e-9, side="right") - 1, 0, self.t.size - 1))
        return dataclasses.replace(cmd, U=float(self.U[k]))

    def solve_times(self) -> list[float]:
        return self.controller.solve_times()

    def describe(self) -> dict[str, Any]:
        return {"kind": "excitation", "controller": self.controller.describe(),
                "rows": int(self.t.size), "span_s": float(self.t[-1] - self.t[0])}  # fmt: skip


def load_excitation(folder, controller=None):
    """A folder written by ``cpppms excite``, ready to run on a rig.

    Parameters
    ----------
    folder : path-like
        Holds ``commands.csv`` (or ``.npz``) and ``plan.npz``/``plan.json`` (an
        optimal design: :func:`~cpppms_ocp.references.make_reference` refuses a plan
        that is not).
    controller : Controller, optional
        Wrapped in a :class:`ValveExcitation` (None: only the files are read).

    Returns
    -------
    (ExperimentRecord, Reference, ndarray (9,), ValveExcitation or None)
        The commands, the pose of the whole experiment, the start (at rest at the
        design's first pose and pressure) and the wrapped controller.

    Raises
    ------
    ModelInputError
        A folder without the files, or files the readers refuse.
    """
    from cpppms_ocp.references import make_reference

    folder = Path(folder)
    table = next((folder / f"commands.{e}" for e in ("csv", "npz")
                  if (folder / f"commands.{e}").is_file()), None)  # fmt: skip
    if table is None:
        raise ModelInputError(
            f"{folder}: no commands.csv or commands.npz (not a folder written by cpppms excite)"
        )
    played = load_commands(table)
    path = make_reference("plan", file=str(folder), t_step=0.0)
    q0, dq0, _ = path(0.0)
    p0 = played.channel("pressure")[:1]
    if not (p0.size and np.isfinite(p0[0]) and p0[0] > 0):
        raise ModelInputError(f"{table}: its first row has no pressure (Pa) to start from")
    x0 = np.r_[q0, dq0, float(p0[0])]
    run = None
    if controller is not None:
        run = ValveExcitation(controller, played.t - played.t[0], played.commands[:, 10])
    return played, path, x0, run


class _Tap(Sensors):
    """Ideal sensors to the loop (full-state feedback) and, beside them, the rig's
    readings of the same instants, kept for the record."""

    def __init__(self, model, rig: Sensors):
        self.rig = rig
        self.log: list = []
        super().__init__(model, "ideal")

    def reset(self) -> None:
        super().reset()
        self.rig.reset()
        self.log = []

    def measure(self, t, x, theta):
        self.log.append(self.rig.measure(t, x, theta))
        return super().measure(t, x, theta)


@checked_keywords
def record_experiment(plant_model, controller, reference, duration: float, *,
                      sensors: Sensors, plant=None, dt: float = 1e-3,
                      metadata: dict | None = None, x0=None):  # fmt: skip
    """Run ``controller`` along ``reference`` on the simulated rig and record it.

    The controller runs on full-state feedback (the excitation is what is being
    recorded, not the estimator); the rig's ``sensors`` read the plant at every
    control instant, from the winches' actual angles, and each group's sample is
    put at the row where it was taken (its delivery delay undone, as a rig's
    time stamps do).

    Parameters
    ----------
    plant_model : CpppmsModel
        The plant, with the parameters to be identified (the truth).
    controller : Controller
        The controller (built on the nominal model).
    reference : Reference
        The excitation.
    duration : float
        Seconds recorded, > 0.
    sensors : Sensors
        The sensor set (seeded).
    plant : Plant, optional
        A plant of ``plant_model`` with its unmodelled effects (hysteresis, valve dead
        zone, winch lag).
    dt : float
        Control and record step (s).
    metadata : dict, optional
        Extra metadata entries.
    x0 : array (9,), optional
        The plant's state at the start (default: the reference's at the pressure the
        controller allocates, :func:`~mpc.simulate.simulate`).

    Returns
    -------
    (ExperimentRecord, dict)
        The record, and its truth: ``x`` (n, 9), the plant's state at each row, and
        ``result`` (the :class:`~mpc.simulate.SimulationResult`).
    """
    from ..simulate import simulate

    if not (np.isfinite(duration) and duration > 0):
        raise ModelInputError(f"duration = {duration} s must be a positive number")
    tap = _Tap(plant_model, sensors)
    res = simulate(
        plant_model, controller, reference, duration, dt, dt_log=dt, plant=plant,
        sensors=tap, uncertainty="none", progress=False, x0=x0,
    )  # fmt: skip
    t = np.asarray(res.t, dtype=float)
    n = t.size
    channels = np.full((n, len(CHANNELS)), np.nan)
    groups = np.asarray(CHANNEL_GROUP)
    for m in tap.log:
        v = m.vector()
        taken = m.taken_times()
        for g in range(len(SENSOR_GROUPS)):
            if not np.isfinite(taken[g]):
                continue
            k = int(round((taken[g] - t[0]) / dt))
            if 0 <= k < n and abs(t[k] - taken[g]) < 0.25 * dt:
                cols = groups == g
                channels[k, cols] = v[cols]
    # the angles applied at each row: a held sample has run on by its rate since the
    # controller's instant (the simulator's feed-forward hold), so row k holds
    # theta + dtheta * since and the rate; the interval to the next row then applies
    # theta_k + dtheta_k (t - t_k), as on the plant
    every = 1 if controller.sample_time is None else round(controller.sample_time / dt)
    since = (np.arange(n) % every) * dt
    theta = np.asarray(res.theta) + np.asarray(res.dtheta) * since[:, None]
    commands = np.column_stack([theta, res.dtheta, res.U])
    o = sensors.options
    meta = {
        "sensors": sensors.kind,
        "sigmas": dict(zip(CHANNELS, o.sigmas().tolist())) if o is not None else None,
        "periods": dict(zip(SENSOR_GROUPS, o.periods)) if o is not None else None,
        "seed": o.seed if o is not None else None,
        "dt": dt,
        "source": "simulated rig (cpppms_ocp)",
        **(metadata or {}),
    }
    return ExperimentRecord(t, commands, channels, meta), {"x": np.asarray(res.x), "result": res}
