"""Sweeps at scale: executors, resumption, failures (issue 8)."""

import json
import signal
import subprocess
import sys
import time

import pytest

from cpppms_ocp import OptionError, Params
from cpppms_ocp.executor import LocalExecutor, SerialExecutor, make_executor
from mpc.montecarlo import perturbed_params, run_montecarlo
from mpc.study import DEFAULT_CONTROLLERS

pytestmark = pytest.mark.slow
CTRL = {
    "pd (tuned)": DEFAULT_CONTROLLERS["pd (tuned)"],
    "smc (tuned)": DEFAULT_CONTROLLERS["smc (tuned)"],
}
STUDY = {"t_final": 0.3}
DETERMINISTIC = (
    "max_angle_error",
    "max_length_error",
    "rms_angle_error",
    "min_tension",
    "max_pressure",
    "diverged",
    "alloc_failures",
)


def metrics_of(res):
    return {r["key"]: {k: r["metrics"][k] for k in DETERMINISTIC} for r in res.records}


def test_local_pool_and_dask_local_cluster_agree(tmp_path):
    dask = pytest.importorskip("dask.distributed")
    assert dask is not None
    with LocalExecutor(2) as ex:
        a = run_montecarlo(CTRL, 3, tmp_path / "local", executor=ex, study=STUDY)
    with make_executor(dask_local=2) as ex:
        b = run_montecarlo(CTRL, 3, tmp_path / "dask", executor=ex, study=STUDY)
    assert len(a.records) == 6 and all(r["status"] in ("completed", "diverged") for r in a.records)
    assert metrics_of(a) == metrics_of(b)
    serial = run_montecarlo(CTRL, 3, tmp_path / "serial", study=STUDY)
    assert metrics_of(serial) == metrics_of(a)
    assert (tmp_path / "local" / "summary.md").exists() and (
        tmp_path / "local" / "runs.csv"
    ).exists()


def test_killed_sweep_resumes_to_the_same_files(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "cpppms_ocp.cli",
        "montecarlo",
        "--controllers",
        "pd-tuned",
        "--runs",
        "6",
        "--t-final",
        "0.3",
        "--workers",
        "1",
        "--quiet",
    ]
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        cmd + ["--out", str(killed)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.time() + 240
    while time.time() < deadline and len(list((killed / "runs").glob("*.json"))) < 2:
        time.sleep(0.2)
    import os

    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list((killed / "runs").glob("*.json")))
    assert 2 <= done < 6, f"{done} runs done when killed"
    # atomic writes: every run file is whole (a SIGKILL between the temp file's
    # creation and its rename may leave a hidden .tmp, never a partial run file)
    for f in (killed / "runs").glob("*.json"):
        assert "metrics" in json.loads(f.read_text()), f.name
    out = subprocess.run(cmd + ["--out", str(killed)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert f"({done} already done)" in out.stdout
    full = tmp_path / "full"
    subprocess.run(cmd + ["--out", str(full)], check=True, capture_output=True, timeout=300)
    a = sorted(p.name for p in (killed / "runs").glob("*.json"))
    b = sorted(p.name for p in (full / "runs").glob("*.json"))
    assert a == b and len(a) == 6
    for name in a:
        ma = json.loads((killed / "runs" / name).read_text())["metrics"]
        mb = json.loads((full / "runs" / name).read_text())["metrics"]
        assert {k: ma[k] for k in DETERMINISTIC} == {k: mb[k] for k in DETERMINISTIC}


def test_a_run_that_raises_or_a_dying_worker_is_recorded(tmp_path):
    bad = [
        {"key": "boom", "controller": "broken", "seed": 0, "fail": "injected failure"},
        {"key": "dead", "controller": "broken", "seed": 1, "die": True},
    ]
    with LocalExecutor(2) as ex:
        res = run_montecarlo(
            {"pd (tuned)": CTRL["pd (tuned)"]},
            2,
            tmp_path,
            executor=ex,
            study=STUDY,
            extra_tasks=bad,
        )
    by_key = {r["key"]: r for r in res.records}
    assert by_key["boom"]["status"] == "error" and "injected failure" in by_key["boom"]["error"]
    assert by_key["dead"]["status"] == "error" and by_key["dead"]["error"]
    ok = [r for r in res.records if r["controller"] == "pd (tuned)"]
    assert len(ok) == 2 and all(r["status"] in ("completed", "diverged") for r in ok)
    assert "broken" in res.markdown()


def test_perturbations_are_seeded_and_bounded():
    p = Params()
    a, fa = perturbed_params(p, {"E": 0.1, "m_u": 0.1}, 4)
    b, fb = perturbed_params(p, {"E": 0.1, "m_u": 0.1}, 4)
    assert a == b and fa == fb
    assert 0.9 <= fa["E"] <= 1.1 and a.inertia[0] == pytest.approx(p.inertia[0] * fa["m_u"])
    with pytest.raises(OptionError, match="'phi' cannot be perturbed"):
        perturbed_params(p, {"phi": 0.1}, 0)
    with pytest.raises(OptionError, match=r"E = 1.5 must be a fraction in \[0, 1\)"):
        perturbed_params(p, {"E": 1.5}, 0)


def test_bad_executor_options():
    with pytest.raises(OptionError, match="either --scheduler or --dask-local"):
        make_executor(scheduler="tcp://127.0.0.1:1", dask_local=2)
    with pytest.raises(OptionError, match="workers = -1 must be an integer >= 1"):
        LocalExecutor(-1)
    assert isinstance(make_executor(0), SerialExecutor)
    with pytest.raises(OptionError, match="runs = 0 must be an integer >= 1"):
        run_montecarlo(CTRL, 0, "/tmp/never")


def test_design_and_workspace_sweeps_through_executors():
    params = Params()
    from analysis.design import design_sweep
    from analysis.stiffness import torsional_stiffness_batch, workspace_grid
    from analysis.workspace import kr_min_parallel

    serial = design_sweep(params, n_nu=5, ws=(5, 4, 4), refine=False)
    with LocalExecutor(2) as ex:
        pooled = design_sweep(params, n_nu=5, ws=(5, 4, 4), refine=False, executor=ex)
        qs, _ = workspace_grid((6, 5, 5))
        kr = kr_min_parallel(params, qs, ex, chunk=40)
    assert (serial.index == pooled.index).all()
    assert (kr == torsional_stiffness_batch(params, qs)[:, 0]).all()
