"""Experiment design: a designed excitation against the eq. 54 circle
(docs/identification.md, "Experiment design").

One simulated rig (a +-10 % error in E, h2, a, b, k_s and A_e, seed ``--seed``; the
rig's sensors at 1 kHz with the study's periods and delays, zero load-cell offsets
and gains, a random IMU rate bias), the sequential workflow of a lab:

1. a 10 s record of the NMPC along the eq. 54 circle, identified from the paper's
   values (E, h2, a, b, k_s, A_e and the IMU's biases);
2. the excitation designed at those estimates (``--criterion``, ``--periods`` x
   ``10 / periods`` s, ``--intervals`` per period, its bounds robust to every designed
   parameter off by ``--robust``, by default three times the circle's largest relative
   95 % half-width; or ``--design``, a folder written by ``cpppms excite``), run on
   the same rig from rest at home for 10 s and identified from the circle's
   estimates. ``--realization tracked`` (default): the NMPC (on the circle's
   estimates) tracks the design's pose with the winches while the valve plays the
   design's voltage (:class:`mpc.identification.ValveExcitation`, ``cpppms record
   --excitation``); ``commands``: every command open loop. The other realization is
   run and identified too, and reported in one line.

The table gives each parameter's relative 95 % half-width and error for both
records, and the plant's tensions and pressure against their bounds.

Usage::

    python benchmarks/excitation.py [--criterion D] [--design DIR] [--seed 0] [--out FILE]

The last line is ``largest relative 95% interval, design vs circle: X.Xe-XX vs
X.Xe-XX (shrink X.X, or which fit is not optimal), bounds kept: yes|no``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import emit, machine_line, markdown_table  # noqa: E402

from cpppms_ocp import CpppmsModel, Params, make_reference  # noqa: E402

FIT = "E,h2,a,b,k_s,A_e,imu_rate_bias"
PERTURBED = ("E", "h2", "a", "b", "k_s", "A_e")


def rig_record(truth: Params, controller, reference, duration, seed, x0=None):
    from mpc.estimation import Sensors
    from mpc.identification import record_experiment
    from mpc.study.specs import RIG_SENSORS

    model = CpppmsModel(truth)
    opts = {**RIG_SENSORS, "load_cell_offset": (0.0,) * 5, "seed": seed}
    sensors = Sensors(model, "rig", **opts)
    rec, info = record_experiment(model, controller, reference, duration, sensors=sensors, x0=x0)
    res = info["result"]
    T, P = np.asarray(res.tensions), np.asarray(res.pressure)
    kept = (T.min() >= truth.f_min and T.max() <= truth.f_max and P.min() >= truth.P_min
            and P.max() <= truth.P_max and not res.diverged)  # fmt: skip
    bounds = f"T {T.min():.0f}..{T.max():.0f} N, P {P.min() / 1e3:.0f}..{P.max() / 1e3:.0f} kPa"
    return rec, bool(kept), bounds


def widths(rec, truth, start=None):
    from mpc.identification import identify

    res = identify(rec, FIT, model_params=start)
    out = {}
    for n, (lo, hi) in zip(res.names, res.intervals):
        if n in PERTURBED:
            e = res.estimate(n)
            out[n] = ((hi - lo) / 2 / abs(e), e / getattr(truth, n) - 1)
    return res.status.value, out, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--design", help="a cpppms excite folder (default: design here)")
    ap.add_argument("--periods", type=int, default=5)
    ap.add_argument("--intervals", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--starts", type=int, default=3, help="design starts (initial guesses)")
    ap.add_argument("--criterion", choices=("D", "A", "E"), default="D")
    ap.add_argument(
        "--robust",
        type=float,
        default=None,
        help="the design's robust error (default: 3x the circle's largest "
        "relative 95%% half-width)",
    )
    ap.add_argument("--row-tol", type=float, default=1e-3, help="the design's row_tol")
    ap.add_argument("--max-iter", type=int, default=600, help="the design's IPOPT iterations")
    ap.add_argument("--acceptable-iter", type=int, default=3, help="the design's acceptable_iter")
    ap.add_argument("--realization", choices=("tracked", "commands"), default="tracked")
    ap.add_argument("--out")
    args = ap.parse_args()

    from mpc.estimation.sensors import RigSensorOptions
    from mpc.identification import CommandPlayback, load_excitation
    from mpc.identification.design import design_excitation
    from mpc.montecarlo import perturbed_params
    from mpc.nmpc import NMPCController
    from mpc.study.specs import RIG_SENSORS

    nominal = Params()
    truth, _ = perturbed_params(nominal, dict.fromkeys(PERTURBED, 0.1), args.seed)
    model = CpppmsModel(nominal)
    circle, kept_c, b_c = rig_record(truth, NMPCController(model), make_reference("circle"),
                                     10.0, args.seed)  # fmt: skip
    st_c, w_c, fit_c = widths(circle, truth)
    estimated = fit_c.params  # the lab's model after the circle
    # the bounds must survive the error the lab still has after the circle: three times
    # its largest relative 95% half-width, for every designed parameter (first order)
    robust = args.robust if args.robust is not None else 3.0 * max(v[0] for v in w_c.values())
    lab = CpppmsModel(estimated)
    if args.design:  # as cpppms record --excitation runs it
        played, path, x0, run = load_excitation(args.design, NMPCController(lab))
        verdict, starts = "from " + args.design, []
    else:
        sensors = RigSensorOptions(**{**RIG_SENSORS, "load_cell_offset": (0.0,) * 5})
        # the design is a non-convex NLP: --starts initial guesses (seeds 0, 1, ...),
        # the optimal one with the best criterion kept (before any record is seen)
        designs = [design_excitation("E,h2,a,b,k_s,A_e", estimated, duration=10.0,
                                     periods=args.periods, intervals=args.intervals,
                                     criterion=args.criterion, robust=robust, sensors=sensors,
                                     row_tol=args.row_tol, max_iter=args.max_iter,
                                     acceptable_iter=args.acceptable_iter, seed=k)
                   for k in range(args.starts)]  # fmt: skip
        optimal = [d for d in designs if d.status.value == "optimal"] or designs
        d = min(optimal, key=lambda d: d.value)
        verdict = (
            f"{d.status.value} after {d.iterations} iterations, {d.solve_time:.0f} s, robust "
            f"{robust:.3f}, row_tol {args.row_tol:g}, acceptable_iter {args.acceptable_iter} "
            f"(start {designs.index(d)} of {args.starts}; criterion "
            + ", ".join(f"{q.value:.4g} {q.status.value}" for q in designs)
            + f"): {d.message}"
        )
        starts = [
            f"start {k}: {q.status.value}, {q.iterations} iterations, {q.solve_time:.0f} s, "
            f"criterion {q.value:.4g}: {q.message}"
            for k, q in enumerate(designs)
        ]
        played, path, run = d.record(), d.reference(), d.excitation(NMPCController(lab))
        q0, dq0, _ = path(0.0)  # at rest at the design's start, at its pressure
        x0 = np.r_[q0, dq0, float(played.channel("pressure")[0])]
    p0 = float(x0[8])
    span = float(played.t[-1] - played.t[0])
    runs = {}
    for realization in ("tracked", "commands"):  # the chosen one last: its fit is the table's
        if realization == "tracked":  # the NMPC tracks the pose, the valve plays its voltage
            rec = rig_record(truth, run, path, span, args.seed, x0)
        else:
            playback = CommandPlayback(lab, played.t, played.commands, p0)
            rec = rig_record(truth, playback, make_reference("step"), span, args.seed)
        runs[realization] = (*rec, *widths(rec[0], truth, start=estimated)[:2])
    designed, kept_d, b_d, st_d, w_d = runs[args.realization]
    other = "commands" if args.realization == "tracked" else "tracked"
    _, kept_o, b_o, st_o, w_o = runs[other]
    big_o = max(v[0] for v in w_o.values()) if st_o == "optimal" else float("nan")
    other_line = (
        f"the same design, {other}: {b_o}; bounds kept: {'yes' if kept_o else 'no'}; fit {st_o}"
        + (f", largest relative 95% interval {big_o:.1e}" if st_o == "optimal" else "")
    )

    def cells(w, st, n):  # a fit that is not optimal has no interval to quote
        return [f"{w[n][0]:.2e}", f"{w[n][1]:+.1e}"] if st == "optimal" else [st, "-"]

    rows = [[n, *cells(w_c, st_c, n), *cells(w_d, st_d, n)] for n in PERTURBED]
    table = markdown_table(["parameter", "circle: 95% half-width", "circle: error",
                            "design: 95% half-width", "design: error"], rows)  # fmt: skip
    big_c = max(v[0] for v in w_c.values()) if st_c == "optimal" else float("nan")
    big_d = max(v[0] for v in w_d.values()) if st_d == "optimal" else float("nan")
    if st_c == st_d == "optimal":
        shrink = f"shrink {big_c / big_d:.1f}"
    else:
        shrink = f"the design's fit is {st_d}" if st_d != "optimal" else f"the circle's is {st_c}"
    text = "\n".join([
        "# Designed excitation against the circle", "", machine_line(), "",
        f"design: {verdict}", *starts, f"circle record: {b_c}; fit {st_c}",
        f"design record ({args.realization}): {b_d}; fit {st_d}", other_line, "", table, "",
        f"largest relative 95% interval, design vs circle: {big_d:.1e} vs {big_c:.1e} "
        f"({shrink}), bounds kept: {'yes' if kept_c and kept_d else 'no'}",
    ])  # fmt: skip
    emit(text, args.out)


if __name__ == "__main__":
    main()
