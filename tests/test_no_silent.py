"""No silent wrong answer (issue 13): every bad input gets a clear error naming the
quantity before any work; a result is optimal only when its values are finite and
within tolerance; resumable sweeps never reuse runs made under other settings."""

import json
import os
import signal
import stat
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from cpppms_ocp import (
    Allocator,
    CpppmsModel,
    ModelInputError,
    OptionError,
    ParameterError,
    Params,
    Status,
    make_reference,
)
from cpppms_ocp.allocation import METHODS
from cpppms_ocp.cli import main
from cpppms_ocp.io import atomic_write_text
from mpc import NMPCController, PDController, SlidingModeController, simulate
from mpc.montecarlo import run_montecarlo
from mpc.study import DEFAULT_CONTROLLERS

MODEL = CpppmsModel()
PD_TUNED = {"pd (tuned)": DEFAULT_CONTROLLERS["pd (tuned)"]}


def cli(*argv, capsys=None):
    code = main(list(argv))
    return code


# ------------------------------------------------------------------ measured states
@pytest.mark.parametrize("cls", [PDController, SlidingModeController])
@pytest.mark.parametrize(
    ("index", "value", "message"),
    [
        (8, np.nan, r"x\[8\] = nan is not finite"),
        (8, -1e5, r"x\[8\] \(P\) = -100000 Pa is outside the valid absolute pressure range"),
        (1, np.nan, r"x\[1\] = nan is not finite"),
        (3, 0.6, r"h1 = 0.6 m is outside the muscle's valid range"),
    ],
)
def test_controllers_validate_the_measured_state(cls, index, value, message):
    ctrl = cls(MODEL)
    x = np.r_[MODEL.home, np.zeros(4), 3e5]
    x[index] = value
    with pytest.raises(ModelInputError, match=message):
        ctrl.step(0.0, x, make_reference("nod"))
    with pytest.raises(ModelInputError, match=r"q_r = \[nan"):
        ctrl.step(0.0, np.r_[MODEL.home, np.zeros(4), 3e5], ([np.nan] * 4, [0] * 4, [0] * 4))


def test_nmpc_validates_the_measured_state():
    nmpc = NMPCController(MODEL, horizon=np.int64(5), compile=False)  # numpy ints accepted
    assert nmpc.N == 5
    with pytest.raises(ModelInputError, match=r"x\[8\] = nan is not finite"):
        nmpc.step(0.0, np.r_[MODEL.home, np.zeros(4), np.nan], make_reference("nod"))


def test_model_function_call_is_validated_too():
    with pytest.raises(ModelInputError, match=r"muscle_force: q\[3\] = h1 = 0.6 m"):
        MODEL.muscle_force.call([[0, 0, 0, 0.6], 3e5])
    with pytest.raises(ModelInputError, match=r"h1 = 0.6 m"):
        MODEL.muscle_force.call({"q": [0, 0, 0, 0.6], "P": 3e5})
    out = MODEL.muscle_force.call([MODEL.home, 3e5])  # numeric, valid: evaluated
    assert float(out[0]) > 0


# ------------------------------------------------------------------ overflow
@pytest.mark.parametrize("method", METHODS)
def test_an_overflowing_demand_is_never_optimal(method):
    """A demand no actuator could give (1e300) is out of range, named, for every
    method (it was a solver failure, or NaN tensions with a numpy warning)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ModelInputError, match=r"w = \[1e\+300.*is out of range"):
            Allocator(MODEL, method).solve(MODEL.home, np.zeros(4), [1e300] * 4)
        big = Allocator(MODEL, method).solve(MODEL.home, np.zeros(4), [9e4, 0, 0, 9e4])
    assert big.status is not Status.OPTIMAL and np.all(np.isfinite(big.tensions))


def test_cli_overflow_demand_fails(capsys):
    one_line_error(capsys, cli("allocate", "--wrench", "1e300", "1e300", "1e300", "1e300"),
                   "is out of range")  # fmt: skip


# ------------------------------------------------------------------ CLI errors first
def one_line_error(capsys, code, pattern):
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0 and err.startswith("cpppms: error: "), err
    assert pattern in err, err


def test_cli_output_and_config_checked_before_any_work(capsys, tmp_path):
    t0 = time.perf_counter()
    one_line_error(capsys, cli("compare", "--out", "/proc/x"), "cannot create folders in /proc")
    (tmp_path / "file").write_text("x")
    one_line_error(
        capsys, cli("compare", "--out", str(tmp_path / "file")), "exists and is not a folder"
    )
    one_line_error(
        capsys, cli("compare", "--config", str(tmp_path / "none.toml")), "does not exist"
    )
    with pytest.raises(SystemExit) as exc:
        cli("compare", "--t-final", "inf")
    assert exc.value.code == 2
    one_line_error(capsys, 2, "argument --t-final: inf must be finite")
    (tmp_path / "p5.toml").write_text("params = 5\n")
    one_line_error(
        capsys, cli("compare", "--config", str(tmp_path / "p5.toml")), "[params] must be a table"
    )
    assert time.perf_counter() - t0 < 5.0  # no simulation ran before the errors


@pytest.mark.parametrize(
    "command",
    [["info"], ["allocate"], ["stiffness"], ["design", "--n", "3"], ["workspace", "--n", "3"]],
)
def test_a_typo_table_is_refused(command, tmp_path, capsys):
    cfg = tmp_path / "typo.toml"
    cfg.write_text("[parms]\nm_u = 3.0\n")
    one_line_error(capsys, cli(*command, "--config", str(cfg)), "unknown table(s) ['parms']")


def test_codegen_typo_table_leaves_no_folder(tmp_path, capsys):
    cfg = tmp_path / "typo.toml"
    cfg.write_text("[parms]\nm_u = 3.0\n")
    out = tmp_path / "pkg"
    one_line_error(
        capsys, cli("codegen", "--out", str(out), "--config", str(cfg)), "unknown table(s)"
    )
    assert not out.exists()


def test_linearize_refuses_a_zero_step(capsys):
    with pytest.raises(SystemExit):
        cli("linearize", "--dt", "0")
    one_line_error(capsys, 2, "argument --dt: 0 must be > 0")
    from mpc.linear import linearize_closed_loop

    with pytest.raises(OptionError, match=r"dt = 0 s must be a finite number > 0"):
        linearize_closed_loop(MODEL, PDController(MODEL), 0)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[params]\nphi = "abcde"\n', "phi must be 5 finite numbers, got 'abcde'"),
        ("[study]\nseed = -1\n", "seed = -1 must be an integer >= 0"),
        ('[study]\nt_final = "ten"\n', "t_final = 'ten' must be a number (s)"),
        ("[study]\nt_final = inf\n", "t_final = inf s must be finite"),
        ("[controllers.x]\nkind = 'pd'\ngain = 3\n", "unknown option(s) ['gain']"),
    ],
)
def test_config_values_are_named(text, message, tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    code = (
        cli("compare", "--config", str(cfg), "--controllers", "x")
        if "[controllers" in text
        else (cli("compare", "--config", str(cfg)))
    )
    one_line_error(capsys, code, message)


def test_perturb_values_are_named(tmp_path, capsys):
    (tmp_path / "p.toml").write_text('E = "lots"\n')
    one_line_error(
        capsys,
        cli("montecarlo", "--out", str(tmp_path / "mc"), "--perturb", str(tmp_path / "p.toml")),
        "E = 'lots' must be a fraction in [0, 1)",
    )
    assert not (tmp_path / "mc").exists()


def test_unknown_keywords_are_option_errors():
    for call in (
        lambda: CpppmsModel(Params(), bogus=1),
        lambda: simulate(MODEL, None, make_reference("nod"), bogus=1),
        lambda: make_reference("nod", bogus=1),
    ):
        with pytest.raises(OptionError, match=r"unknown option\(s\) \['bogus'\]"):
            call()
    with pytest.raises(ParameterError, match=r"unknown parameter\(s\) \['bogus'\]"):
        Params(bogus=1)


def test_closed_pipe_ends_quietly():
    proc = subprocess.run(
        f"{sys.executable} -m cpppms_ocp.cli info | head -1",
        shell=True,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.stdout.startswith("CPPPMS model")
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr


def test_no_solver_banner_on_stdout():
    proc = subprocess.run(
        [sys.executable, "-m", "cpppms_ocp.cli", "allocate", "--method", "qp"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0 and proc.stdout.startswith("pose q = "), proc.stdout[:200]
    assert "qpOASES" not in proc.stdout


def test_files_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o640


# ------------------------------------------------------------------ the realtime message
def test_the_realtime_failure_message_names_every_saturated_cable():
    res = Allocator(MODEL, "realtime").solve(MODEL.home, np.zeros(4), [0, 300, 0, 0])
    assert res.status is Status.INFEASIBLE
    saturated = [name for name in res.active if name.startswith("cable")]
    for name in saturated:
        assert name in res.message
    assert "qrqp" not in res.message


# ------------------------------------------------------------------ Table III
def test_table_shows_a_diverged_runs_extremes_and_csv_is_numeric():
    from mpc.study import StudyConfig, run_compare

    cfg = StudyConfig()
    cfg.study = cfg.study.replace(t_final=2.5)
    cfg.controllers = {"smc (paper)": DEFAULT_CONTROLLERS["smc (paper)"]}
    res = run_compare(cfg)
    assert res.metrics["smc (paper)"]["diverged"]
    header, rows = res.table()
    by = {r[0]: r[2] for r in rows}
    assert by["outcome"].startswith("diverged at t = ")
    assert float(by["max tension"]) == pytest.approx(
        res.metrics["smc (paper)"]["max_tension"], abs=0.01
    )
    import csv as csv_mod
    import io

    table = list(csv_mod.reader(io.StringIO(res.csv())))
    for row in table[2:]:
        if row[2]:
            float(row[2])  # every metric cell is a number


# ------------------------------------------------------------------ resumable sweeps
@pytest.mark.slow
def test_resume_keys_on_the_whole_configuration(tmp_path):
    out = tmp_path / "mc"

    def sweep(**kw):  # nominal plant: the runs go to their end, so numbers differ
        spec = kw.pop("spec", PD_TUNED)
        return run_montecarlo(spec, 1, out, perturb={}, **kw)

    a = sweep(study={"t_final": 0.2})
    assert a.skipped == 0
    assert sweep(study={"t_final": 0.2}).skipped == 1  # same settings: resumed
    b = sweep(study={"t_final": 0.4})  # another duration: a fresh run
    c = sweep(study={"t_final": 0.4, "reference": "nod"})  # another reference
    d = sweep(  # another gain
        study={"t_final": 0.4, "reference": "nod"},
        spec={"pd (tuned)": {**PD_TUNED["pd (tuned)"], "Kp": 400.0}},
    )
    assert b.skipped == c.skipped == d.skipped == 0
    errors = [
        (r["metrics"]["max_angle_error"], r["metrics"]["rms_angle_error"])
        for res in (a, b, c, d)
        for r in res.records
    ]
    assert len(set(errors)) == 4  # fresh numbers each time
    assert len(list((out / "runs").glob("*.json"))) == 4


@pytest.mark.slow
def test_failed_runs_are_retried_and_corrupt_files_recomputed(tmp_path):
    out = tmp_path / "mc"
    # valid options, refused by the controller against its model: fails in the worker
    bad = {"nmpc (bad)": {"kind": "nmpc", "tension_margin": 100.0}}
    res = run_montecarlo(bad, 1, out, study={"t_final": 0.2})
    assert res.status is Status.ERROR and res.records[0]["status"] == "error"
    again = run_montecarlo(bad, 1, out, study={"t_final": 0.2})
    assert again.skipped == 0  # a failed run is not taken as done
    good = run_montecarlo(PD_TUNED, 1, out, perturb={}, study={"t_final": 0.2})
    path = next(p for p in (out / "runs").glob("pd__tuned*.json"))
    path.write_text("")  # an empty (corrupt) run file
    with pytest.warns(UserWarning, match=f"run file {path} is unreadable"):
        fixed = run_montecarlo(PD_TUNED, 1, out, perturb={}, study={"t_final": 0.2})
    assert fixed.skipped == 0 and json.loads(path.read_text())["status"] == "completed"
    same = ("max_angle_error", "rms_angle_error", "max_tension", "min_pressure", "diverged")
    assert {k: fixed.records[0]["metrics"][k] for k in same} == {
        k: good.records[0]["metrics"][k] for k in same
    }


@pytest.mark.slow
def test_an_all_failed_sweep_exits_non_zero(tmp_path):
    cfg = tmp_path / "c.toml"
    # valid options, refused by the controller against its model (in the worker)
    cfg.write_text("[controllers.bad]\nkind = 'nmpc'\ntension_margin = 100.0\n")
    proc = subprocess.run(
        [sys.executable, "-m", "cpppms_ocp.cli", "montecarlo", "--controllers", "bad",
         "--runs", "1", "--t-final", "0.2", "--workers", "0", "--quiet",
         "--config", str(cfg), "--out", str(tmp_path / "mc")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 1 and "every run failed" in proc.stderr


def _children(pid: int) -> set[int]:
    kids = set()
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid == pid:
                kids.add(int(d))
    return kids


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigkill_leaves_no_worker_alive(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "cpppms_ocp.cli", "montecarlo", "--controllers", "pd-tuned",
         "--runs", "8", "--t-final", "2", "--workers", "2", "--quiet",
         "--out", str(tmp_path / "mc")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.time() + 120
    workers: set[int] = set()
    while time.time() < deadline and len(workers) < 3:  # 2 workers + the resource tracker
        workers = _children(proc.pid)
        time.sleep(0.2)
    assert len(workers) >= 2, "the pool did not start"
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.2)
    assert not [w for w in workers if _alive(w)], "workers survived their parent"
