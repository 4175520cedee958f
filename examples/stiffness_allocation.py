"""Stiffness-aware allocation along the eq. 54 circle: the torsional stiffness the
allocation buys, and what it costs in tensions and pressure.

    python examples/stiffness_allocation.py [--samples 40]
"""

import argparse
import sys

import numpy as np

from analysis import angle_stiffness, full_stiffness
from cpppms_ocp import Allocator, CpppmsModel, make_reference


def main(argv=()):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=40)
    args = ap.parse_args(argv)
    model = CpppmsModel()
    circle = make_reference("circle")
    methods = {
        "l2 (default)": Allocator(model, "realtime"),
        "stiffness": Allocator(model, "nlp", objective="stiffness"),
    }
    rows = {}
    times = np.linspace(0.0, 10.0, args.samples, endpoint=False)
    for name, alloc in methods.items():
        k_min, T_mean, T_max, P, ok = [], [], [], [], 0
        for t in times:
            q, dq, ddq = circle(t)
            w = np.array(model.inverse_dynamics(q, dq, ddq).full()).ravel()
            res = alloc.solve(q, dq, w)
            ok += res.success
            k_min.append(angle_stiffness(full_stiffness(model, q, res.tensions, res.pressure))[0])
            T_mean.append(np.mean(res.tensions))
            T_max.append(np.max(res.tensions))
            P.append(res.pressure)
        rows[name] = {
            "optimal": f"{ok}/{len(times)}",
            "k_r,min min (N m/rad)": min(k_min),
            "k_r,min median (N m/rad)": float(np.median(k_min)),
            "mean tension (N)": float(np.mean(T_mean)),
            "max tension (N)": max(T_max),
            "mean pressure (kPa)": float(np.mean(P)) / 1e3,
        }
    keys = list(next(iter(rows.values())))
    print("| method | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for name, r in rows.items():
        cells = [r[k] if isinstance(r[k], str) else f"{r[k]:.1f}" for k in keys]
        print(f"| {name} | " + " | ".join(cells) + " |")
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
