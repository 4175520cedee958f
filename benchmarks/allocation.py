"""Allocation cost per solve: realtime, QP backends, IPOPT and the classic closed-form
family on the same demands.

Usage::

    python benchmarks/allocation.py [--demands 1000] [--out FILE]

Prints median and p99 microseconds per ``Allocator.solve`` for each method on the
same feasible demands (random poses over the paper's workspace, demands built from
admissible tensions and pressures, seeded), the floor of calling a trivial CasADi
Function from Python measured in the same run, and ratios.
"""

from __future__ import annotations

import argparse

import numpy as np
from common import emit, machine_line, markdown_table, time_calls, trivial_call_floor

from cpppms_ocp import CpppmsModel
from cpppms_ocp.allocation import QP_BACKENDS, Allocator


def demands(model: CpppmsModel, n: int, seed: int = 7):
    rng = np.random.default_rng(seed)
    p = model.params
    out = []
    for _ in range(n):
        q = np.array(
            [
                rng.uniform(-np.pi / 2, np.pi / 2),
                rng.uniform(-np.pi / 3, np.pi / 3),
                rng.uniform(-np.pi / 3, np.pi / 3),
                rng.uniform(0.34, 0.45),
            ]
        )
        dq = rng.normal(size=4) * 0.2
        T = rng.uniform(p.f_min + 5, p.f_max - 5, 5)
        P = rng.uniform(1.2e5, 4.8e5)
        H = np.array(model.structure_matrix(q).full())
        w = H @ np.append(T, float(model.support_force(q, P)))
        out.append((q, dq, w))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demands", type=int, default=1000)
    ap.add_argument("--out", help="also write the table to this file")
    args = ap.parse_args(argv)
    model = CpppmsModel()
    data = demands(model, args.demands)
    methods = [("realtime", Allocator(model, "realtime"))]
    methods += [(f"qp/{b}", Allocator(model, "qp", backend=b)) for b in QP_BACKENDS]
    methods += [("nlp (ipopt)", Allocator(model, "nlp"))]
    methods += [(m, Allocator(model, m)) for m in ("closed-form", "puncture", "barycenter")]
    floor = np.median(trivial_call_floor()) * 1e6
    stats = {}
    for name, alloc in methods:
        for q, dq, w in data[:20]:  # warm-up
            alloc.solve(q, dq, w)
        times, fails = [], 0
        for q, dq, w in data:
            t = time_calls(lambda a=alloc, q=q, dq=dq, w=w: a.solve(q, dq, w), 1)[0]
            fails += not alloc.solve(q, dq, w).success
            times.append(t)
        t = np.array(times) * 1e6
        stats[name] = (np.median(t), np.percentile(t, 99), fails)
    ipopt = stats["nlp (ipopt)"][0]
    rows = [["trivial CasADi call (floor)", f"{floor:.1f}", "", "1.00", f"{ipopt / floor:.0f}", ""]]
    for name, (med, p99, fails) in stats.items():
        rows.append(
            [name, f"{med:.1f}", f"{p99:.1f}", f"{med / floor:.2f}", f"{ipopt / med:.1f}", fails]
        )
    table = markdown_table(
        ["method", "median µs", "p99 µs", "x floor", "IPOPT / method", "not optimal"], rows
    )
    emit(
        f"Allocation, {args.demands} feasible demands (seed 7), one solve per timing\n"
        f"{machine_line()}\n\n{table}",
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
