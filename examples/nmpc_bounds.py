"""NMPC against PD where the bounds matter: the nod, an unreachable step, a too-fast circle.

Prints, for each case and controller, the largest angle and length errors and the
plant's tension and pressure extremes over both ends of every 1 ms control interval.
"""

import numpy as np

from cpppms_ocp import CpppmsModel
from cpppms_ocp.references import make_reference
from mpc import PDController, simulate
from mpc.nmpc import NMPCController

CASES = {
    "nod (nominal)": (make_reference("nod", amplitude=0.2, period=4.0), 2.0),
    "step to beta = gamma = 0.95 rad": (
        make_reference("step", target=[0.0, 0.95, 0.95, 0.4], t_step=0.1, duration=0.4),
        1.0,
    ),
    "circle, period 0.15 s": (make_reference("circle", period=0.15), 0.6),
}


def main() -> dict:
    model = CpppmsModel()
    controllers = {
        "nmpc": NMPCController(model),
        "pd (tuned)": PDController(model, level="acceleration", Kp=900, Kd=60),
    }
    rows = {}
    print(
        "| case | controller | max angle error (rad) | max length error (m) | "
        "tensions (N) | pressure (kPa) | plan violation (N) |"
    )
    print("|---|---|---|---|---|---|---|")
    for case, (ref, t_final) in CASES.items():
        for name, ctrl in controllers.items():
            res = simulate(
                model, ctrl, ref, t_final, 1e-3, uncertainty="none", max_alloc_failures=10**6
            )
            e, _ = res.errors()
            T_lo, T_hi = res.metadata["tension_range"]
            P_lo, P_hi = res.metadata["pressure_range"]
            stats = getattr(ctrl, "stats", [])
            plan = f"{max(s.tension_violation for s in stats):.1f}" if stats else "-"
            rows[case, name] = (res, T_lo, T_hi, P_lo, P_hi)
            print(
                f"| {case} | {name} | {np.max(np.abs(e[:, :3])):.2g} | "
                f"{np.max(np.abs(e[:, 3])):.2g} | {T_lo:.1f} - {T_hi:.1f} | "
                f"{P_lo / 1e3:.1f} - {P_hi / 1e3:.1f} | {plan} |"
            )
    return rows


if __name__ == "__main__":
    main()
