"""Trajectory OCPs and the converged NMPC, in one run (docs/trajectory.md).

1. Minimum-time motion from home to ``--target`` (default beta = 0.4 rad, h1 = 0.38 m,
   at rest at both ends) on ``--intervals`` (50) intervals, and the shortest quintic
   minimum-jerk step of the same motion that keeps every bound (bisection,
   :func:`mpc.trajectory.shortest_min_jerk`, same intervals, margins and limits):
   their durations and ratio; then the NMPC (5 ms, N = 40) tracks the minimum-time
   plan on the plant.
2. IPOPT and fatrop on the same OCP (the minimum-time problem above) at ``--sizes``
   (default N = 50, 100, 200; both at tolerance 1e-9, at most ``--max-iter`` 150
   iterations): wall time of the solve, iterations, status, objective; the ratio
   fatrop / IPOPT and the objectives' relative difference; the time each spent
   evaluating the NLP's functions and, per iteration, that time and the rest (its
   own linear algebra and bookkeeping); the ratio of the solvers' own times per
   iteration bounds fatrop's speed-up if evaluating cost nothing and it took IPOPT's
   iterations. The largest N is then solved again by each solver from IPOPT's plan
   on the size before it, interpolated (mesh refinement). Both get the same
   stage-wise exact derivatives, compiled once for every N: IPOPT through its
   derivative options, fatrop (whose plugin takes none) from a library holding the
   NLP and its derivatives (:meth:`TrajectoryOcp.nlp_library`, what
   ``casadi.nlpsol`` reads from a library) linked to the stages'.
3. The NMPC (N = 20, 10 ms) on the eq. 54 circle in closed loop with mode ``"sqp"``
   (the converged NMPC) for ``--samples`` samples; the same measured states then go
   to the IPOPT mode (exact Hessian, its tolerance 1e-6, as the study runs it) and
   to the IPOPT mode at tolerance 1e-12 (the converged reference; at 1e-10 it is up to
   1.2e-6 off it), every mode from the same winch state: median
   milliseconds per sample, and the largest difference of the first input
   (rad/s, V) against the reference.

fatrop and CasADi's HPIPM plugin (the SQP's QPs) run on the optimised BLASFEO when
it is set up (:func:`cpppms_ocp.qplibs.casadi_blasfeo`, docs/qp-libraries.md); the
report's second line says which.

Usage::

    python benchmarks/trajectory.py [--samples 10] [--sizes 50,100,200] [--out FILE]

The last three lines are ``min-time vs bound-feasible min-jerk: X.XX`` (duration
ratio), ``ratio fatrop/ipopt N=100: X.XX`` (``nan`` unless both solvers solved the
OCP and their objectives agree to 1e-6: a speed ratio of a failed solve would not be
one of the same OCP; the table gives both times and statuses) and ``converged NMPC
N=20 median ms: X.XX, vs ipopt mode: X.XX`` (the IPOPT mode's median ms per sample on
the same states).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import emit, machine_line, markdown_table  # noqa: E402

from cpppms_ocp import CpppmsModel, make_reference  # noqa: E402


def plans(model, target, intervals):
    from mpc.trajectory import TrajectoryOcp, TrajectoryOptions, TrajectorySolver, shortest_min_jerk

    opts = TrajectoryOptions(intervals=intervals, solver="ipopt")
    fast = TrajectorySolver(TrajectoryOcp(model, opts)).solve(model.home, target)
    t0 = time.perf_counter()
    d_mj, mj = shortest_min_jerk(model, model.home, target, opts)
    t_mj = time.perf_counter() - t0
    return fast, d_mj, mj, t_mj


def track(model, plan, folder):
    """The NMPC (5 ms, N = 40: the plan's intervals are 3.6 ms) on the plant along the
    plan, started 0.5 s into the run: max angle error (rad), tension and pressure
    envelopes."""
    from mpc.nmpc import NMPCController
    from mpc.simulate import simulate

    plan.save(folder)
    ref = make_reference("plan", file=folder, t_step=0.5)
    ctrl = NMPCController(model, dt=0.005, horizon=40)
    run = simulate(model, ctrl, ref, t_final=1.5)
    err = np.abs(run.q - run.q_r)
    return {
        "status": run.status.value, "angle": float(err[:, :3].max()),
        "length": float(err[:, 3].max()), "T": (float(run.tensions.min()),
        float(run.tensions.max())), "P": (float(run.pressure.min()), float(run.pressure.max())),
    }  # fmt: skip


def solver_table(model, target, sizes, max_iter):
    from mpc.trajectory import TrajectoryOcp, TrajectoryOptions, TrajectorySolver

    rows, ratio, ratio_same, own_ratio, cold = [], {}, {}, {}, {}
    for N in sizes:
        res = {}
        for solver in ("ipopt", "fatrop"):
            t0 = time.perf_counter()
            opts = TrajectoryOptions(intervals=N, solver=solver, tol=1e-9, max_iter=max_iter)
            s = TrajectorySolver(TrajectoryOcp(model, opts))
            build = time.perf_counter() - t0
            r = s.solve(model.home, target)
            st = s.stats()
            evals = sum(v for k, v in st.items() if k.startswith("t_wall_nlp"))
            res[solver] = (r, build, evals)
            print(f"  N = {N} {solver}: {r.solve_time:.2f} s, {r.iterations} iterations, "
                  f"{r.status.value}", file=sys.stderr, flush=True)  # fmt: skip
        ri, rf = res["ipopt"][0], res["fatrop"][0]
        cold[N] = res
        rel = abs(rf.objective - ri.objective) / abs(ri.objective)
        ratio[N] = rf.solve_time / ri.solve_time
        # a speed ratio only of two solves of the same optimum: both solved, their
        # objectives equal to 1e-6 (else nan; the table says why)
        same = ri.status.ok and rf.status.ok and rel <= 1e-6
        ratio_same[N] = ratio[N] if same else math.nan
        # per iteration: the time evaluating the NLP's functions and the rest (the
        # solver's own linear algebra and bookkeeping), in ms
        per_it = {k: (1e3 * res[k][2] / max(res[k][0].iterations, 1),
                      1e3 * (res[k][0].solve_time - res[k][2]) / max(res[k][0].iterations, 1))
                  for k in res}  # fmt: skip
        own_ratio[N] = per_it["ipopt"][1] / per_it["fatrop"][1]
        rows.append([
            N, f"{ri.solve_time:.2f}", ri.iterations, f"{rf.solve_time:.2f}", rf.iterations,
            f"{ratio[N]:.2f}", f"{ri.objective:.8f}", f"{rel:.1e}",
            f"{ri.status.value}/{rf.status.value}",
            f"{res['ipopt'][2]:.2f}/{res['fatrop'][2]:.2f}",
            f"{per_it['ipopt'][0]:.1f}/{per_it['fatrop'][0]:.1f}",
            f"{per_it['ipopt'][1]:.1f}/{per_it['fatrop'][1]:.1f}",
            f"{res['ipopt'][1]:.0f}/{res['fatrop'][1]:.0f}",
        ])  # fmt: skip
    header = ["N", "IPOPT s", "it", "fatrop s", "it", "fatrop/IPOPT", "objective (s)",
              "rel. diff", "status", "evals s (I/F)", "evals ms/it (I/F)", "own ms/it (I/F)",
              "build s (I/F)"]  # fmt: skip
    refined = _refined(model, target, sizes, max_iter, cold)
    return markdown_table(header, rows), ratio_same, own_ratio, refined


def _refined(model, target, sizes, max_iter, cold):
    """The largest N again, each solver warm-started from IPOPT's plan on the size
    before it, interpolated (mesh refinement, TrajectoryOcp.interpolate)."""
    from mpc.trajectory import TrajectoryOcp, TrajectoryOptions, TrajectorySolver

    if len(sizes) < 2:
        return ""
    N0, N = sizes[-2], sizes[-1]
    coarse, ref = cold[N0]["ipopt"][0], cold[N]["ipopt"][0]
    rows = []
    for solver in ("ipopt", "fatrop"):
        opts = TrajectoryOptions(intervals=N, solver=solver, tol=1e-9, max_iter=max_iter)
        r = TrajectorySolver(TrajectoryOcp(model, opts)).solve(model.home, target, initial=coarse)
        c = cold[N][solver][0]
        rel = abs(r.objective - ref.objective) / abs(ref.objective)
        print(f"  N = {N} {solver} from N = {N0}: {r.solve_time:.2f} s, {r.iterations} "
              f"iterations, {r.status.value}", file=sys.stderr, flush=True)  # fmt: skip
        rows.append([solver, f"{c.solve_time:.2f}", c.iterations, c.status.value,
                     f"{r.solve_time:.2f}", r.iterations, r.status.value,
                     f"{rel:.1e}"])  # fmt: skip
    header = ["solver", "cold s", "it", "status", f"from N = {N0} s", "it", "status",
              "rel. diff to cold IPOPT"]  # fmt: skip
    return (f"N = {N} from the minimum-jerk guess (cold) and from IPOPT's N = {N0} plan "
            f"interpolated (warm):\n" + markdown_table(header, rows))  # fmt: skip


def converged_nmpc(model, samples):
    from mpc.nmpc import NMPCController
    from mpc.simulate import simulate

    ref = make_reference("circle", h1=model.params.h1_nominal)
    sqp = NMPCController(model, mode="sqp", inner="none")
    states, times, winch = [], [], []
    orig = sqp.solve_sample

    def record(t, x, reference):
        states.append(np.array(x, dtype=float))
        times.append(float(t))
        winch.append(sqp.winch_state)
        return orig(t, x, reference)

    orig_reset = sqp.reset

    def reset():  # the simulator's trial step before the run is forgotten: so is its state
        states.clear()
        times.clear()
        winch.clear()
        orig_reset()

    sqp.solve_sample, sqp.reset = record, reset
    simulate(model, sqp, ref, t_final=samples * sqp.dt - 1e-9)
    sqp_ms = np.array(sqp.solve_times()) * 1e3
    iters = [s.iterations for s in sqp.stats]
    sqp2 = NMPCController(model, mode="sqp", inner="none")
    ipopt = NMPCController(model, mode="ipopt", inner="none")
    tight = NMPCController(model, mode="ipopt", inner="none", nlp_tol=1e-12)
    u = {"sqp": [], "ipopt": [], "tight": []}
    ipopt_ms = []
    nx, nu = sqp2.ocp.nx, sqp2.ocp.nu
    for t, x, theta in zip(times, states, winch):
        for name, c in (("sqp", sqp2), ("ipopt", ipopt), ("tight", tight)):
            if theta is not None:  # every mode starts the sample from the same winch state
                c.set_winch_state(theta)
            t0 = time.perf_counter()
            c.solve_sample(t, x, ref)
            if name == "ipopt":
                ipopt_ms.append((time.perf_counter() - t0) * 1e3)
            u[name].append(c.plan[nx : nx + nu])
    d_sqp = np.max(np.abs(np.array(u["sqp"]) - np.array(u["tight"])))
    d_ipopt = np.max(np.abs(np.array(u["ipopt"]) - np.array(u["tight"])))
    rows = [
        ["sqp (closed loop)", f"{np.median(sqp_ms):.2f}", f"{np.percentile(sqp_ms, 90):.2f}",
         f"{np.median(iters):.0f}", f"{d_sqp:.1e}"],
        ["ipopt (tol 1e-6)", f"{np.median(ipopt_ms):.1f}", f"{np.percentile(ipopt_ms, 90):.1f}",
         "", f"{d_ipopt:.1e}"],
    ]  # fmt: skip
    header = ["mode", "median ms", "p90 ms", "iterations", "max |u0 - u0(ipopt 1e-12)|"]
    return markdown_table(header, rows), float(np.median(sqp_ms)), float(np.median(ipopt_ms))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=10, help="NMPC samples (default 10)")
    ap.add_argument("--intervals", type=int, default=50, help="plan intervals (default 50)")
    ap.add_argument("--sizes", default="50,100,200", help="N of the solver table")
    ap.add_argument("--max-iter", type=int, default=150, help="iteration limit of the table")
    ap.add_argument("--target", default="0,0.4,0,0.38", help="ALPHA,BETA,GAMMA,H1")
    ap.add_argument("--out", help="write the report (markdown) here")
    args = ap.parse_args(argv)
    model = CpppmsModel()
    target = np.array([float(v) for v in args.target.split(",")])
    sizes = [int(n) for n in args.sizes.split(",")]

    fast, d_mj, mj, t_mj = plans(model, target, args.intervals)
    ratio_time = fast.duration / d_mj
    plan_rows = [
        ["minimum time", f"{fast.duration:.4f}", fast.status.value, *fast.check["tension_range"],
         *np.asarray(fast.check["pressure_range"]) / 1e3, f"{fast.solve_time:.1f}"],
        ["min-jerk step (bisection)", f"{d_mj:.4f}", mj.status.value, *mj.check["tension_range"],
         *np.asarray(mj.check["pressure_range"]) / 1e3, f"{t_mj:.1f}"],
    ]  # fmt: skip
    plan_rows = [[f"{v:.1f}" if isinstance(v, float) else v for v in r] for r in plan_rows]
    t_plan = markdown_table(
        ["motion", "duration s", "status", "T min (N, 10x)", "T max", "P min (kPa)", "P max",
         "solve s"], plan_rows,
    )  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        tr = track(model, fast, Path(tmp) / "plan")
    p = model.params
    t_track = (
        f"NMPC (dt 5 ms, N 40) tracking the minimum-time plan on the plant: {tr['status']}, "
        f"max angle error {tr['angle']:.2e} rad, max length error {tr['length']:.2e} m, "
        f"tensions {tr['T'][0]:.1f}-{tr['T'][1]:.1f} N (bounds {p.f_min:g}-{p.f_max:g}), "
        f"pressure {tr['P'][0] / 1e3:.1f}-{tr['P'][1] / 1e3:.1f} kPa "
        f"(bounds {p.P_min / 1e3:g}-{p.P_max / 1e3:g})"
    )
    t_solvers, ratio, own_ratio, t_refined = solver_table(model, target, sizes, args.max_iter)
    t_nmpc, sqp_ms, ipopt_ms = converged_nmpc(model, args.samples)
    key = 100 if 100 in ratio else sizes[0]
    from cpppms_ocp.qplibs import casadi_blasfeo

    lines = [
        machine_line(),
        casadi_blasfeo(),  # fatrop's and the SQP's HPIPM's (decided by the first of them)
        "",
        f"Plans home -> {target.tolist()} on {args.intervals} intervals (checked at 10x):",
        t_plan,
        "",
        t_track,
        "",
        "IPOPT and fatrop on the same minimum-time OCP:",
        t_solvers,
        "",
        "IPOPT's own time per iteration over fatrop's (what fatrop's speed-up would be with "
        "free function evaluations and IPOPT's iteration count): "
        + ", ".join(f"N = {n}: {v:.2f}" for n, v in own_ratio.items()),
        "",
        t_refined,
        "",
        f"NMPC N = 20 on the circle, {args.samples} samples (same states for every mode):",
        t_nmpc,
        "",
        f"min-time vs bound-feasible min-jerk: {ratio_time:.2f}",
        f"ratio fatrop/ipopt N={key}: {ratio[key]:.2f}",
        f"converged NMPC N=20 median ms: {sqp_ms:.2f}, vs ipopt mode: {ipopt_ms:.2f}",
    ]
    emit("\n".join(lines), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
