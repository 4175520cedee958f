"""Every benchmark script imports and parses its arguments: a renamed or moved API
breaks them here, not silently when someone next runs them (two had broken unseen)."""

import pathlib
import subprocess
import sys

import pytest

BENCHMARKS = sorted(
    p
    for p in (pathlib.Path(__file__).parents[1] / "benchmarks").glob("*.py")
    if p.name != "common.py"
)


def test_there_are_benchmarks():
    assert len(BENCHMARKS) >= 8


@pytest.mark.slow
@pytest.mark.parametrize("script", BENCHMARKS, ids=lambda p: p.name)
def test_benchmark_help_runs(script):
    proc = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage:" in proc.stdout
