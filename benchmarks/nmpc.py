"""NMPC per-sample solve time: RTI vs IPOPT, horizons 10, 20, 40.

Usage::

    python benchmarks/nmpc.py [--samples 200] [--ipopt-samples 3] [--out FILE]

Closed loop on the nominal plant along the eq. 54 circle: each mode solves its
samples in sequence (warm-started by shifting), and the table gives the median and
p99 of the solve times measured in the same run, and the ratio IPOPT / RTI.
"""

from __future__ import annotations

import argparse

import numpy as np
from common import emit, machine_line, markdown_table

from cpppms_ocp import CpppmsModel
from cpppms_ocp.references import make_reference
from mpc import simulate
from mpc.nmpc import NMPCController


def solve_times(model, mode, N, samples):
    ctrl = NMPCController(model, mode=mode, horizon=N)
    simulate(model, ctrl, make_reference("circle"), samples * ctrl.dt, 1e-3, uncertainty="none")
    t = np.array([s.solve_time for s in ctrl.stats]) * 1e3
    return np.median(t), np.percentile(t, 99), np.median([s.iterations for s in ctrl.stats])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--ipopt-samples", type=int, default=3)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    model = CpppmsModel()
    rows = []
    for N in (10, 20, 40):
        r_med, r_p99, r_it = solve_times(model, "rti", N, args.samples)
        if N <= 20:
            i_med, i_p99, i_it = solve_times(model, "ipopt", N, args.ipopt_samples)
            ipopt = [f"{i_med:.0f}", f"{i_p99:.0f}", f"{i_it:.0f}", f"{i_med / r_med:.0f}"]
        else:
            ipopt = ["not run", "", "", ""]
        rows.append([N, f"{r_med:.2f}", f"{r_p99:.2f}", f"{r_it:.0f}", *ipopt])
    table = markdown_table(
        [
            "N",
            "RTI median ms",
            "RTI p99 ms",
            "QP iterations",
            "IPOPT median ms",
            "IPOPT p99 ms",
            "IPOPT iterations",
            "IPOPT / RTI",
        ],
        rows,
    )
    emit(
        f"NMPC solve time per sample (dt = 10 ms), RTI {args.samples} samples, IPOPT "
        f"{args.ipopt_samples}\n{machine_line()}\n\n{table}",
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
