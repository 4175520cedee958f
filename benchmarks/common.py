"""Shared helpers of the benchmark scripts: timing and table output."""

from __future__ import annotations

import platform
import time
from collections.abc import Callable, Sequence

import casadi as ca
import numpy as np

from cpppms_ocp.io import atomic_write_text


def time_calls(fn: Callable[[], object], repeats: int) -> np.ndarray:
    """Wall time of each of ``repeats`` calls (s)."""
    out = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out


def trivial_call_floor(repeats: int = 20000) -> np.ndarray:
    """Cost of calling a trivial CasADi Function (x -> x, a float) from Python (s)."""
    x = ca.SX.sym("x")
    f = ca.Function("trivial", [x], [x])
    f(1.0)
    return time_calls(lambda: f(1.0), repeats)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(str(c) for c in r) + " |")
    return "\n".join(lines)


def machine_line() -> str:
    return (
        f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, "
        f"Python {platform.python_version()}, CasADi {ca.__version__}"
    )


def emit(text: str, out: str | None) -> None:
    print(text)
    if out:
        atomic_write_text(out, text + "\n")
