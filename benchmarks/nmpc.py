"""NMPC per-sample solve time: RTI (generated C and CasADi plugin) and IPOPT, N = 10, 20, 40.

Usage::

    python benchmarks/nmpc.py [--samples 200] [--ipopt-samples 3] [--out FILE]

Closed loop on the nominal plant along the eq. 54 circle: each variant solves its
samples in sequence (warm-started by shifting). The table gives the median and p99
of the solve times measured in the same run, and the ratios to the generated RTI:

- ``RTI (generated)``: the whole RTI step (QP data and HPIPM) as one generated and
  compiled C function (the default);
- ``RTI (plugin)``: the QP data compiled, the QP through CasADi's HPIPM plugin;
- ``IPOPT``: the same NLP solved to convergence each sample (exact Hessian).

``of which QP data`` times the compiled QP-data Function alone (the rest of a
generated step is HPIPM and Python's share).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import emit, machine_line, markdown_table

from cpppms_ocp import CpppmsModel
from cpppms_ocp.compiled import BufferedFunction, compile_function
from cpppms_ocp.references import make_reference
from mpc import simulate
from mpc.nmpc import NMPCController


def solve_times(model, samples, **options):
    ctrl = NMPCController(model, **options)
    simulate(model, ctrl, make_reference("circle"), samples * ctrl.dt, 1e-3, uncertainty="none")
    t = np.array([s.solve_time for s in ctrl.stats]) * 1e3
    iters = np.median([s.iterations for s in ctrl.stats])
    return np.median(t), np.percentile(t, 99), iters, ctrl


def data_time(ctrl, repeats=200):
    """Median time (ms) of the compiled QP-data Function alone, at the last plan."""
    data = BufferedFunction(compile_function(ctrl.rti_data))
    par = np.zeros(data.inputs[1].size)
    plan = ctrl.plan
    par[:14] = plan[:14]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        data(plan, par)
        times.append(time.perf_counter() - t0)
    return np.median(times) * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--ipopt-samples", type=int, default=3)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    model = CpppmsModel()
    rows = []
    for N in (10, 20, 40):
        g_med, g_p99, g_it, gen = solve_times(model, args.samples, horizon=N)
        p_med, p_p99, _, _ = solve_times(model, args.samples, horizon=N, generated_step=False)
        i_med, i_p99, i_it, _ = solve_times(model, args.ipopt_samples, horizon=N, mode="ipopt")
        rows.append(
            [
                N,
                f"{g_med:.2f}",
                f"{g_p99:.2f}",
                f"{g_it:.0f}",
                f"{data_time(gen):.2f}",
                f"{p_med:.2f}",
                f"{p_med / g_med:.2f}",
                f"{i_med:.0f}",
                f"{i_it:.0f}",
                f"{i_med / g_med:.0f}",
            ]
        )
    table = markdown_table(
        [
            "N",
            "RTI generated median ms",
            "p99 ms",
            "QP iterations",
            "of which QP data ms",
            "RTI plugin median ms",
            "plugin / generated",
            "IPOPT median ms",
            "IPOPT iterations",
            "IPOPT / generated",
        ],
        rows,
    )
    emit(
        f"NMPC solve time per sample (dt = 10 ms): RTI {args.samples} samples, IPOPT "
        f"{args.ipopt_samples}\n{machine_line()}\n\n{table}",
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
