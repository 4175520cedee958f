"""NMPC per-sample solve time: RTI (the step in C, and CasADi's plugin) and IPOPT, N = 10, 20, 40.

Usage::

    python benchmarks/nmpc.py [--samples 200] [--ipopt-samples 3] [--out FILE]

Closed loop on the nominal plant along the eq. 54 circle: each variant solves its
samples in sequence (warm-started by shifting). The table gives the median and p99
of the solve times measured in the same run, and the ratios to the generated RTI:

- ``RTI (C step)``: the whole RTI step in C, the stage QP data written straight into
  HPIPM's OCP QP (:mod:`mpc.nmpc.native`, the default), timed from Python
  (``NMPCController.step`` of the sample, everything included);
- ``in C``: the same samples on the step's own clock, split into the QP data and the
  QP; ``Python - C`` is the median over samples of the difference;
- ``RTI (plugin)``: the QP data compiled, the QP through CasADi's HPIPM plugin;
- ``IPOPT``: the same NLP solved to convergence each sample (exact Hessian).
"""

from __future__ import annotations

import argparse

import numpy as np
from common import emit, machine_line, markdown_table

from cpppms_ocp import CpppmsModel
from cpppms_ocp.qplibs import qp_libraries
from cpppms_ocp.references import make_reference
from mpc import simulate
from mpc.nmpc import NMPCController


def solve_times(model, samples, **options):
    """Closed loop; per-sample times (ms) from Python and, for the C step, in C."""
    ctrl = NMPCController(model, **options)
    clock = []
    nat = ctrl.native
    if nat is not None and options.get("mode", "rti") == "rti":
        run = nat.run

        def timed_run():
            code = run()
            clock.append(nat.timings())
            return code

        nat.run = timed_run
    simulate(model, ctrl, make_reference("circle"), samples * ctrl.dt, 1e-3, uncertainty="none")
    t = np.array([s.solve_time for s in ctrl.stats]) * 1e3
    iters = np.median([s.iterations for s in ctrl.stats])
    c = np.array(clock[-len(t) :]) * 1e3 if clock else np.full((len(t), 2), np.nan)
    return t, c, iters


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--ipopt-samples", type=int, default=3)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    model = CpppmsModel()
    rows = []
    for N in (10, 20, 40):
        t, c, g_it = solve_times(model, args.samples, horizon=N)
        p, _, _ = solve_times(model, args.samples, horizon=N, generated_step=False)
        ipopt, _, i_it = solve_times(model, args.ipopt_samples, horizon=N, mode="ipopt")
        g_med, c_step = np.median(t), c.sum(axis=1)
        rows.append(
            [
                N,
                f"{g_med:.2f}",
                f"{np.percentile(t, 99):.2f}",
                f"{np.median(c_step):.2f}",
                f"{np.median(c[:, 0]):.2f}",
                f"{np.median(c[:, 1]):.2f}",
                f"{np.median(t - c_step):.3f}",
                f"{g_it:.0f}",
                f"{np.median(p):.2f}",
                f"{np.median(p) / g_med:.2f}",
                f"{np.median(ipopt):.0f}",
                f"{i_it:.0f}",
                f"{np.median(ipopt) / g_med:.0f}",
            ]
        )
    table = markdown_table(
        [
            "N",
            "RTI (C step) from Python, median ms",
            "p99 ms",
            "in C ms",
            "of which QP data",
            "of which QP",
            "Python - C ms",
            "QP iterations",
            "RTI plugin median ms",
            "plugin / C step",
            "IPOPT median ms",
            "IPOPT iterations",
            "IPOPT / C step",
        ],
        rows,
    )
    emit(
        f"NMPC solve time per sample (dt = 10 ms): RTI {args.samples} samples, IPOPT "
        f"{args.ipopt_samples}\n{machine_line()}\nQP libraries: {qp_libraries().describe()}"
        f"\n\n{table}",
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
