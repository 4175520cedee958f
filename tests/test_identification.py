"""Experiment records (mpc.identification.record): the format, its checked reader,
and records of the simulated rig against their truth."""

import subprocess
import sys

import numpy as np
import pytest

from cpppms_ocp import CpppmsModel, ModelInputError
from cpppms_ocp.references import make_reference
from mpc.estimation import Sensors
from mpc.identification import (
    CHANNEL_COLUMNS,
    ExperimentRecord,
    load_record,
    record_experiment,
    save_record,
)
from mpc.registry import make_controller_of_kind

MODEL = CpppmsModel()
#: a multi-rate rig: each group at its own period and delay, the IMU's angles exact
RIG = dict(
    load_cell_period=0.002, length_period=0.01, pressure_period=0.005, imu_period=0.004,
    encoder_delay=0.001, load_cell_delay=0.003, length_delay=0.002, imu_delay=0.005,
    imu_angle_sigma=0.0, length_sigma=0.0, dropout=0.05, seed=11,
)  # fmt: skip


@pytest.fixture(scope="module")
def recorded():
    ctrl = make_controller_of_kind(MODEL, "pd", {})
    ref = make_reference("nod", amplitude=0.2, period=1.0)
    return record_experiment(MODEL, ctrl, ref, 0.4, sensors=Sensors(MODEL, "rig", **RIG))


def test_channels_sit_at_the_rows_they_were_taken(recorded):
    """Each group's values are at the rows of its own period (its delivery delay
    undone), a lost sample is NaN, and an exact channel equals the plant's state at
    its row: the IMU's alpha with a 5 ms delay on a nod at 1.3 rad/s would be 6 mrad
    off at the delivery rows."""
    rec, truth = recorded
    x = truth["x"]
    assert rec.t.size == 401 and np.allclose(np.diff(rec.t), 1e-3)
    rows = np.arange(rec.t.size)
    for name, period in (("load cell 1", 2), ("support length", 10), ("pressure", 5),
                         ("IMU alpha", 4), ("encoder 3", 1)):  # fmt: skip
        have = np.isfinite(rec.channel(name))
        assert not np.any(have[rows % period != 0]), name
        # dropouts (5 %) and the samples not yet delivered at the end are NaN
        on = have[rows % period == 0]
        assert 0.8 < on.mean() < 1.0, (name, on.mean())
    j = int(np.argmax(np.ptp(x[:, :3], axis=0)))  # the angle the nod moves
    t_a, angle = rec.taken(("IMU alpha", "IMU beta", "IMU gamma")[j])
    k = np.rint(t_a / 1e-3).astype(int)
    np.testing.assert_allclose(angle, x[k, j], atol=1e-12)
    assert np.abs(np.diff(x[:, j])).max() / 1e-3 * 0.005 > 3e-3  # the delay would show
    t_h, h1 = rec.taken("support length")
    np.testing.assert_allclose(h1, x[np.rint(t_h / 1e-3).astype(int), 3], atol=1e-12)
    assert rec.metadata["periods"]["load_cells"] == 0.002 and rec.metadata["sensors"] == "rig"


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_a_record_reads_back_as_it_was_written(recorded, tmp_path, suffix):
    rec, _ = recorded
    path = save_record(tmp_path / f"r{suffix}", rec)
    back = load_record(path)
    np.testing.assert_array_equal(back.t, rec.t)
    np.testing.assert_array_equal(back.commands, rec.commands)
    np.testing.assert_array_equal(back.channels, rec.channels)  # NaN where NaN
    assert back.metadata["seed"] == 11 and back.metadata["periods"] == rec.metadata["periods"]


def _csv(tmp_path, edit):
    """A small valid CSV record, then ``edit`` applied to its lines."""
    t = np.arange(4) * 1e-3
    rec = ExperimentRecord(t, np.zeros((4, 11)), np.full((4, 18), np.nan), {"sensors": "rig"})
    path = tmp_path / "r.csv"
    save_record(path, rec)
    lines = path.read_text().splitlines()
    edit(lines)
    path.write_text("\n".join(lines) + "\n")
    return path


def _set_cell(lines, row, col, value):
    """Set data row ``row`` (1-based, as the reader counts) at column ``col``."""
    cells = lines[row + 1].split(",")
    cells[col] = value
    lines[row + 1] = ",".join(cells)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda ls: _set_cell(ls, 3, 2, "abc"),
         "row 3 (line 5), column 'theta 2 [rad]': 'abc' is not a number"),
        (lambda ls: _set_cell(ls, 2, 0, "0.002"),
         "row 3: t = 0.002 s does not follow the row before (0.002 s)"),
        (lambda ls: _set_cell(ls, 4, 11, ""),
         "row 4, column 'U [V]': nan is not a finite command"),
        (lambda ls: _set_cell(ls, 2, 19, "inf"),
         "row 2, column 'load cell 3 [N]': inf is infinite"),
        (lambda ls: ls.__setitem__(1, ls[1].replace("pressure [Pa]", "pressure [kPa]")),
         "column 'pressure' is in 'kPa'; the format's unit is 'Pa'"),
        (lambda ls: ls.__setitem__(1, ls[1].replace("IMU beta [rad]", "IMU roll [rad]")),
         "unknown column 'IMU roll'"),
        (lambda ls: ls.__setitem__(1, ls[1].replace("U [V]", "U")),
         "has no unit (write 'name [unit]')"),
        (lambda ls: ls.__setitem__(0, "t [s],x"), "line 1 is not a '# cpppms-record 1"),
        (lambda ls: [ls.__setitem__(i, ",".join(ls[i].split(",")[:-1])) for i in range(1, 6)],
         "missing column 'IMU rate z [rad/s]' (a channel: write it, empty"),
        (lambda ls: ls.__setitem__(3, ls[3] + ",1.0"),
         "row 2 (line 4) has 31 values, the header 30"),
    ],
)  # fmt: skip
def test_a_bad_record_names_what_is_wrong(tmp_path, edit, message):
    path = _csv(tmp_path, edit)
    with pytest.raises(ModelInputError) as err:
        load_record(path)
    assert message in str(err.value) and str(path) in str(err.value)
    assert "\n" not in str(err.value)


def test_the_record_format_has_every_channel_in_si_units():
    names = [c[0] for c in CHANNEL_COLUMNS]
    assert len(names) == 18 and dict(CHANNEL_COLUMNS)["pressure"] == "Pa"
    with pytest.raises(ModelInputError, match="no channel 'torque'"):
        ExperimentRecord(np.arange(2.0), np.zeros((2, 11)), np.zeros((2, 18))).channel("torque")
    with pytest.raises(ModelInputError, match=r"commands has shape \(2, 10\)"):
        ExperimentRecord(np.arange(2.0), np.zeros((2, 10)), np.zeros((2, 18)))


def test_cpppms_record_writes_a_record_with_its_truth(tmp_path):
    out = tmp_path / "rec"
    cmd = ["cpppms", "record", "--duration", "0.3", "--controller", "nmpc", "--param-error",
           "0.1", "--seed", "2", "--format", "npz", "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rec = load_record(out / "record.npz")
    truth = np.load(out / "truth.npz")
    assert rec.t.size == truth["x"].shape[0] == 301
    import json

    info = json.loads((out / "truth.json").read_text())
    assert set(info["factors"]) == {"E", "k_s", "m_u", "a", "b", "A_e"}
    assert all(0.9 <= f <= 1.1 for f in info["factors"].values())
    assert info["params"]["E"] == pytest.approx(MODEL.params.E * info["factors"]["E"])
    # the pressure sensor reads the true pressure within its noise (500 Pa)
    t_p, P = rec.taken("pressure")
    k = np.rint(t_p / 1e-3).astype(int)
    assert np.abs(P - truth["x"][k, 8]).max() < 5 * 500.0


def test_cpppms_record_refuses_a_bad_output_before_the_work(tmp_path):
    (tmp_path / "file").write_text("x")
    proc = subprocess.run(
        [sys.executable, "-m", "cpppms_ocp.cli", "record", "--controller", "bogus",
         "--out", str(tmp_path / "r")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        "cpppms: error: unknown controller 'bogus'; valid: smc, pd, smc-tuned, pd-tuned, nmpc "
        "or a configured name"
    ]
    proc = subprocess.run(
        ["cpppms", "record", "--out", str(tmp_path / "file")], capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert proc.stderr.startswith("cpppms: error:")


def test_recorded_commands_replayed_open_loop_give_the_same_motion(recorded):
    """The commands of a record, replayed by CommandPlayback from the same start,
    drive the plant along the same states: the record holds everything applied."""
    from mpc.identification import CommandPlayback

    rec, truth = recorded
    play = CommandPlayback(MODEL, rec.t, rec.commands, pressure0=truth["x"][0, 8])
    ref = make_reference("nod", amplitude=0.2, period=1.0)
    again, truth2 = record_experiment(MODEL, play, ref, 0.4, sensors=Sensors(MODEL, "ideal"))
    np.testing.assert_array_equal(again.commands, rec.commands)
    np.testing.assert_allclose(truth2["x"], truth["x"], rtol=1e-12, atol=1e-12)


def test_a_commands_table_needs_no_channels_and_no_metadata(tmp_path):
    from mpc.identification import load_commands

    rec = ExperimentRecord(np.arange(3) * 0.01, np.ones((3, 11)), np.full((3, 18), np.nan))
    head = rec.columns[:12]
    path = tmp_path / "c.csv"
    path.write_text(
        ",".join(head)
        + "\n"
        + "\n".join(",".join(str(v) for v in [k * 0.01, *([0.1 * k] * 10), 1.5]) for k in range(3))
        + "\n"
    )
    got = load_commands(path)
    np.testing.assert_allclose(got.commands[:, 0], [0, 0.1, 0.2])
    assert np.isnan(got.channels).all() and got.commands[2, 10] == 1.5
    path.write_text(",".join(head[:-1]) + "\n0," + ",".join(["0"] * 10) + "\n")
    with pytest.raises(ModelInputError, match=r"missing column 'U \[V\]' \(needed\)"):
        load_commands(path)
    with pytest.raises(ModelInputError, match="line 1 is not a '# cpppms-record 1"):
        load_record(path)  # a record needs its metadata line


def test_cpppms_record_replays_a_commands_file(recorded, tmp_path):
    """A hand-written commands table (no channels, no metadata line) replayed by
    the CLI: its commands are the record's, row for row."""
    rec0, _ = recorded
    path = tmp_path / "c.csv"
    rows = [",".join(repr(float(v)) for v in [t, *c]) for t, c in zip(rec0.t, rec0.commands)]
    path.write_text(",".join(rec0.columns[:12]) + "\n" + "\n".join(rows) + "\n")
    out = tmp_path / "rec"
    cmd = ["cpppms", "record", "--commands", str(path), "--reference", "nod", "--sensors",
           "ideal", "--param-error", "0", "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "commands from" in proc.stdout
    rec = load_record(out / "record.csv")
    assert rec.t.size == rec0.t.size and rec.metadata["controller"] == "commands"
    np.testing.assert_array_equal(rec.commands, rec0.commands)
