"""k_r,min throughput: batched (CasADi map + numpy) vs a per-pose Python loop.

Usage::

    python benchmarks/stiffness.py [--poses 100000] [--loop-poses 2000] [--repeats 3] [--out FILE]

The loop is timed on a subset and reported per pose; both are measured in the same run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import emit, machine_line, markdown_table

from analysis.stiffness import eigen_stiffness, torsional_stiffness_batch
from cpppms_ocp import CpppmsModel, Params


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=100_000)
    ap.add_argument("--loop-poses", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(11)
    qs = np.column_stack(
        [
            rng.uniform(-np.pi / 2, np.pi / 2, args.poses),
            rng.uniform(-np.pi / 3, np.pi / 3, args.poses),
            rng.uniform(-np.pi / 3, np.pi / 3, args.poses),
            np.full(args.poses, 0.4),
        ]
    )
    params = Params()
    model = CpppmsModel(params)
    batch_t = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        kr = torsional_stiffness_batch(params, qs)
        batch_t.append(time.perf_counter() - t0)
    loop_t = []
    sub = qs[: args.loop_poses]
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        kl = np.array([eigen_stiffness(model, q)[1] for q in sub])
        loop_t.append(time.perf_counter() - t0)
    np.testing.assert_allclose(kl, kr[: args.loop_poses], rtol=1e-9)
    b = args.poses / np.median(batch_t)
    lo = args.loop_poses / np.median(loop_t)
    rows = [
        [
            "batched (map + numpy)",
            args.poses,
            f"{np.median(batch_t):.3f}",
            f"{b:,.0f}",
            f"{b / lo:.0f}",
        ],
        ["per-pose loop", args.loop_poses, f"{np.median(loop_t):.3f}", f"{lo:,.0f}", "1"],
    ]
    table = markdown_table(["method", "poses", "median s", "poses / s", "ratio"], rows)
    emit(
        f"k_r,min over random workspace poses, median of {args.repeats}\n"
        f"{machine_line()}\n\n{table}",
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
