"""One allocation NLP over a whole trajectory against per-step allocation: balance,
tension rates and the pressure the valve can deliver, on the slow eq. 54 circle and
on a 0.15 s circle the actuators cannot follow.

    python examples/trajectory_allocation.py
"""

import numpy as np

from cpppms_ocp import Allocator, CpppmsModel, make_reference
from cpppms_ocp.allocation.trajectory import allocate_trajectory


def per_step(model, ref, times):
    alloc = Allocator(model, "realtime")
    qs, dqs, ddqs = ref.sample(times)
    res = [
        alloc.solve(q, dq, np.array(model.inverse_dynamics(q, dq, a).full()).ravel())
        for q, dq, a in zip(qs, dqs, ddqs)
    ]
    T = np.array([r.tensions for r in res])
    P = np.array([r.pressure for r in res])
    rates = np.max(np.abs(np.diff(T, axis=0))) / (times[1] - times[0])
    # could the valve have moved the pressure that fast? (worst ratio to its limit)
    p = model.params
    over = 0.0
    for k in range(len(times) - 1):
        rate = (P[k + 1] - P[k]) / (times[1] - times[0])
        hi = float(model.pressure_rate(qs[k], dqs[k], P[k], p.U_max))
        lo = float(model.pressure_rate(qs[k], dqs[k], P[k], -p.U_max))
        over = max(over, rate / hi if rate > 0 else rate / lo)
    return sum(r.success for r in res), max(r.residual_norm for r in res), rates, over


def main():
    model = CpppmsModel()
    rows = []
    for label, period, span in (("eq. 54 circle, 10 s", 10.0, 2.0), ("circle, 0.15 s", 0.15, 0.15)):
        ref = make_reference("circle", period=period)
        times = np.linspace(0.0, span, 31)
        ok, res_max, rate, over = per_step(model, ref, times)
        traj = allocate_trajectory(model, ref, times, rate_max=2000.0)
        rows.append(
            (label, f"{ok}/31", f"{res_max:.3g}", f"{rate:.0f}", f"{over:.2f}",
             traj.status.value, f"{np.max(traj.residual):.3g}", f"{traj.max_tension_rate():.0f}")
        )  # fmt: skip
    print(
        "| trajectory | per-step balanced | per-step max residual | per-step max dT/dt (N/s) "
        "| per-step pressure rate / valve limit | NLP status | NLP max residual "
        "| NLP max dT/dt (N/s) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    return rows


if __name__ == "__main__":
    main()
