"""Generated C step vs the same CasADi Function from Python vs the Python controller.

Usage::

    python benchmarks/codegen.py [--controller smc] [--calls 300000] [--repeats 5] [--out FILE]

Builds the C package in a temporary folder, times the step and the allocator in C
(``bench``, median over repeats), and in the same run times the step Function called
from Python (plain call, and in place through ``Function.buffer``), and the Python
controller object's ``step``.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

import numpy as np
from common import emit, machine_line, markdown_table, time_calls

from cpppms_ocp import CpppmsModel
from cpppms_ocp.compiled import BufferedFunction
from mpc import PDController, SlidingModeController, export_controller


def c_times(folder: Path, calls: int, repeats: int):
    step, alloc = [], []
    for _ in range(repeats):
        out = subprocess.run(
            [str(folder / "bench"), str(calls)], capture_output=True, text=True, check=True
        ).stdout
        vals = dict(line.split() for line in out.strip().splitlines())
        step.append(float(vals["step_us"]))
        alloc.append(float(vals["allocate_us"]))
    return np.median(step), np.median(alloc)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", choices=["smc", "pd"], default="smc")
    ap.add_argument("--calls", type=int, default=300_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    model = CpppmsModel()
    cls = SlidingModeController if args.controller == "smc" else PDController
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        export_controller(args.controller, folder)
        subprocess.run(["make", "-s", "-C", str(folder)], check=True)
        c_step, c_alloc = c_times(folder, args.calls, args.repeats)
    ctrl = cls(model)  # compiled step Function, evaluated in place
    vm = cls(model, compile=False)
    x = np.array([0.001, 0.211, -0.109, 0.4005, 0.001, 0.051, 0.011, 0.0, 3.0e5])
    q_r, dq_r = np.array([0.0, 0.21, -0.11, 0.4]), np.array([0.0, 0.05, 0.01, 0.0])
    ddq_r = np.array([0.0, -0.1, 0.2, 0.0])
    g = ctrl.gain_vector()
    d0 = np.zeros(5)  # no disturbance estimate (the paper's law)
    n = 20000
    t_call = np.median(time_calls(lambda: vm.step_function(x, q_r, dq_r, ddq_r, g, d0), n)) * 1e6
    buf_vm = BufferedFunction(vm.step_function)
    t_buf_vm = np.median(time_calls(lambda: buf_vm(x, q_r, dq_r, ddq_r, g, d0), n)) * 1e6
    t_buf_c = np.median(time_calls(lambda: ctrl._step(x, q_r, dq_r, ddq_r, g, d0), n)) * 1e6
    t_obj = np.median(time_calls(lambda: ctrl.step(0.0, x, (q_r, dq_r, ddq_r)), n)) * 1e6
    alloc = ctrl.allocator
    w = ctrl.step(0.0, x, (q_r, dq_r, ddq_r)).w
    t_alloc_py = np.median(time_calls(lambda: alloc.solve(x[:4], x[4:8], w), n)) * 1e6
    rows = [
        ["generated C step, timed in C", f"{c_step:.2f}", "1.0"],
        [
            "step Function from Python, plain call (interpreted)",
            f"{t_call:.2f}",
            f"{t_call / c_step:.1f}",
        ],
        [
            "step Function from Python, in place (interpreted)",
            f"{t_buf_vm:.2f}",
            f"{t_buf_vm / c_step:.1f}",
        ],
        [
            "step Function from Python, in place (compiled)",
            f"{t_buf_c:.2f}",
            f"{t_buf_c / c_step:.1f}",
        ],
        ["Python controller object .step()", f"{t_obj:.2f}", f"{t_obj / c_step:.1f}"],
        ["generated C allocator, timed in C", f"{c_alloc:.2f}", f"{c_alloc / c_step:.2f}"],
        ["Python Allocator.solve (realtime)", f"{t_alloc_py:.2f}", f"{t_alloc_py / c_step:.1f}"],
    ]
    table = markdown_table(["what", "median µs per call", "ratio to C step"], rows)
    emit(
        f"{args.controller.upper()} step (law + allocation + winch law + pressure loop), "
        f"C timed over {args.calls} calls x {args.repeats} repeats\n{machine_line()}\n\n{table}",
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
