"""Sweep throughput: runs per minute on 1 and 2 local workers and a Dask LocalCluster,
and how the cost grows with the number of runs and with the design-grid size.

Usage::

    python benchmarks/scale.py [--runs 8] [--t-final 2.0] [--out FILE]

Each Monte-Carlo run is the tuned PD on the eq. 54 circle for ``--t-final`` s (1 ms
control step). Every configuration writes into a fresh temporary folder (nothing is
skipped), and includes the executor's start-up, as a user's command would.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from common import emit, machine_line, markdown_table

from analysis.design import design_sweep
from cpppms_ocp.executor import LocalExecutor, SerialExecutor, make_executor
from mpc.montecarlo import run_montecarlo
from mpc.study import DEFAULT_CONTROLLERS

CTRL = {"pd (tuned)": DEFAULT_CONTROLLERS["pd (tuned)"]}


def mc(executor_factory, runs, t_final):
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        with executor_factory() as ex:
            run_montecarlo(CTRL, runs, tmp, executor=ex, study={"t_final": t_final})
        return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    configs = [
        ("serial (in-process)", SerialExecutor),
        ("local pool, 1 worker", lambda: LocalExecutor(1)),
        ("local pool, 2 workers", lambda: LocalExecutor(2)),
        ("dask LocalCluster, 2 workers", lambda: make_executor(dask_local=2)),
    ]
    rows = []
    base = None
    for name, factory in configs:
        sec = mc(factory, args.runs, args.t_final)
        rpm = 60.0 * args.runs / sec
        base = base or rpm
        rows.append([name, args.runs, f"{sec:.1f}", f"{rpm:.1f}", f"{rpm / base:.2f}"])
    t1 = markdown_table(["executor", "runs", "seconds", "runs / min", "ratio to serial"], rows)
    rows = []
    for n in (args.runs // 2, args.runs, 2 * args.runs):
        sec = mc(lambda: LocalExecutor(2), n, args.t_final)
        rows.append([n, f"{sec:.1f}", f"{sec / n:.2f}"])
    t2 = markdown_table(["runs (local pool, 2 workers)", "seconds", "seconds / run"], rows)
    rows = []
    for n_nu in (11, 21, 31):
        t0 = time.perf_counter()
        design_sweep(n_nu=n_nu, refine=False)
        s_serial = time.perf_counter() - t0
        with LocalExecutor(2) as ex:
            t0 = time.perf_counter()
            design_sweep(n_nu=n_nu, refine=False, executor=ex)
            s_pool = time.perf_counter() - t0
        rows.append(
            [
                f"{n_nu} x {n_nu}",
                n_nu * n_nu * 13 * 9 * 9,
                f"{s_serial:.2f}",
                f"{s_pool:.2f}",
                f"{s_serial / s_pool:.2f}",
            ]
        )
    t3 = markdown_table(["design grid", "poses", "serial s", "2 workers s", "speed-up"], rows)
    emit(
        f"Sweeps at scale, Monte-Carlo run = tuned PD, {args.t_final} s simulated\n"
        f"{machine_line()}\n\n{t1}\n\n{t2}\n\n{t3}",
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
