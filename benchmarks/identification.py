"""Identification: recovery with coverage, and the fit against scipy (docs/identification.md).

1. Recovery: ``--records`` (20) seeded records of ``--duration`` (10) s of the
   simulated rig (the NMPC on the eq. 54 circle, the rig's sensors at 1 kHz with the
   study's periods and delays, no unmodelled effect). Each plant has a random +-10 %
   error in E, h2, a, b, k_s and A_e, and its load cells a random gain error in
   +-10 % each (11 parameters off), zero offsets of (2, -1.5, 1, -0.5, 0) N and the
   IMU a random rate bias. The fit estimates those and the offsets and biases (19
   parameters); the head's mass is known (weighed): without one absolute force,
   every force and the load cells' common gain scale together unseen (the fit
   reports that set unidentifiable). Pooled coverage of the 95 % intervals, the
   median relative error of E, k_s, a, b and A_e, the fits' times.
2. Against scipy, on one more record (zero load-cell gains; offsets on cells 1 and 2
   only): 12 parameters (E, k_s, a, b, A_e, m_u, h2, load_cell_offset_1 and _2, the
   IMU's three biases) by :func:`mpc.identification.identify`, and the same fit as a
   user would write it with ``scipy.optimize.least_squares``: single shooting over
   the record through the project's simulator (:class:`mpc.plant.Plant` of a
   :class:`~cpppms_ocp.CpppmsModel` built at each parameter vector, the record's
   commands replayed), the same weighted residuals, finite-difference Jacobians
   ("2-point"), the same start (nominal parameters, the initial state from the
   measurements). Wall times and final costs (0.5 sum r^2) in the same run.

Usage::

    python benchmarks/identification.py [--records 20] [--duration 10] [--out FILE]

The last three lines are ``coverage of 95% intervals: X.X% over N parameter
estimates``, ``median relative error E,k_s,a,b,A_e: X.Xe-XX`` and ``speed-up vs
scipy least_squares: X.X at cost ratio X.XX`` (scipy's final cost over the fit's).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import emit, machine_line, markdown_table  # noqa: E402

from cpppms_ocp import CpppmsModel, Params, make_reference  # noqa: E402

PERTURBED = ("E", "h2", "a", "b", "k_s", "A_e")
FIT19 = "E,h2,a,b,k_s,A_e,load_cell_gain,load_cell_offset,imu_rate_bias"
FIT12 = "E,k_s,a,b,A_e,m_u,h2,load_cell_offset_1,load_cell_offset_2,imu_rate_bias"
OFFSETS = (2.0, -1.5, 1.0, -0.5, 0.0)
RELATIVE = ("E", "k_s", "a", "b", "A_e")


def rig_sensors(model, seed, gains, offsets):
    from mpc.estimation import Sensors
    from mpc.study.specs import RIG_SENSORS

    opts = {**RIG_SENSORS, "load_cell_offset": offsets, "load_cell_gain": gains, "seed": seed}
    return Sensors(model, "rig", **opts)


def record(nominal_model, controller, seed, duration, gains, offsets, perturb=0.1):
    from mpc.identification import record_experiment
    from mpc.montecarlo import perturbed_params

    truth, _ = perturbed_params(nominal_model.params, dict.fromkeys(PERTURBED, perturb), seed)
    plant_model = CpppmsModel(truth)
    sensors = rig_sensors(plant_model, seed, gains, offsets)
    ref = make_reference("circle")
    rec, info = record_experiment(plant_model, controller, ref, duration, sensors=sensors)
    if info["result"].diverged:
        raise RuntimeError(f"record {seed}: {info['result'].summary()}")
    values = {n: getattr(truth, n) for n in PERTURBED}
    values.update({f"load_cell_gain_{i + 1}": g for i, g in enumerate(gains)})
    values.update({f"load_cell_offset_{i + 1}": o for i, o in enumerate(offsets)})
    values.update({f"imu_rate_bias_{a}": b for a, b in zip("xyz", sensors.bias)})
    return rec, values


def recovery(model, controller, n_records, duration):
    from mpc.identification import identify

    rows, inside, total, rel, times = [], 0, 0, {n: [] for n in RELATIVE}, []
    for seed in range(n_records):
        rng = np.random.default_rng([seed, 17])
        gains = tuple(float(g) for g in rng.uniform(-0.1, 0.1, 5))
        rec, truth = record(model, controller, seed, duration, gains, OFFSETS)
        res = identify(rec, FIT19)
        times.append(res.solve_time)
        if res.status.value != "optimal":
            rows.append([seed, res.status.value, "-", "-", f"{res.solve_time:.1f}"])
            continue
        hit = 0
        for name, (lo, hi) in zip(res.names, res.intervals):
            hit += lo <= truth[name] <= hi
        inside += hit
        total += len(res.names)
        for n in RELATIVE:
            rel[n].append(abs(res.estimate(n) / truth[n] - 1))
        worst = max(RELATIVE, key=lambda n: rel[n][-1])
        rows.append([seed, res.status.value, f"{hit}/{len(res.names)}",
                     f"{worst} {rel[worst][-1]:.1e}", f"{res.solve_time:.1f}"])  # fmt: skip
        print(f"record {seed}: {hit}/{len(res.names)} inside, {res.solve_time:.1f} s",
              flush=True)  # fmt: skip
    return rows, inside, total, rel, times


def scipy_fit(rec, names, base, x0, sigmas):
    """The fit as a user would write it: least_squares over [x0, p], single shooting
    through the project's simulator (a Plant of a model built at each p)."""
    from scipy.optimize import least_squares

    from mpc.identification import FIT_CHANNELS, parameter_set
    from mpc.plant import Plant

    pars = parameter_set(names, base)
    n, dt = rec.t.size, float(rec.t[1] - rec.t[0])
    Y = rec.channels[:, 5:]
    W = np.where(np.isfinite(Y), 1.0 / sigmas, 0.0)
    Y0 = np.nan_to_num(Y)
    cmd = rec.commands
    theta_m = np.vstack([cmd[:1, :5], cmd[:-1, :5] + cmd[:-1, 5:10] * dt])
    cache: dict = {}

    def model_of(p):
        key = tuple(p[:7])
        if key not in cache:
            changes = dict(zip([q.name for q in pars[:7]], p[:7]))
            changes["inertia"] = tuple(i * changes["m_u"] / base.m_u for i in base.inertia)
            m = CpppmsModel(base.replace(**changes))
            cache.clear()
            cache[key] = (m, Plant(m, compile=False).stepper(dt, "feedforward"))
        return cache[key]

    import casadi as ca

    def residuals(z):
        x, p = z[:9], z[9:]
        model, step = model_of(p)
        X = np.zeros((n, 9))
        for k in range(n):
            X[k] = x
            x = np.array(step(x, cmd[k, :5], cmd[k, 5:10], cmd[k, 10], [0.0, 0.0])[0]).ravel()
        T = np.array(ca.Function(model.tensions).map(n)(X[:, :4].T, X[:, 4:8].T, theta_m.T)).T
        q, dq = ca.SX.sym("q", 4), ca.SX.sym("dq", 4)
        rates = ca.Function("r", [q, dq], [model.rotation(q).T @ model.jacobian_r(q) @ dq])
        w = np.array(rates.map(n)(X[:, :4].T, X[:, 4:8].T)).T
        off = np.r_[p[7:9], 0.0, 0.0, 0.0]
        y = np.column_stack([T + off, X[:, 3], X[:, 8], X[:, :3], w + p[9:12]])
        return (W * (Y0 - y)).ravel()[W.ravel() > 0]

    scale = np.r_[[0.1, 0.1, 0.1, 0.01, 1.0, 1.0, 1.0, 0.1, 1e5], [q.scale for q in pars]]
    z0 = np.r_[x0, [q.nominal for q in pars]]
    lo = np.r_[np.full(9, -np.inf), [q.lower for q in pars]]
    hi = np.r_[np.full(9, np.inf), [q.upper for q in pars]]
    assert len(FIT_CHANNELS) == Y.shape[1]
    t0 = time.perf_counter()
    sol = least_squares(residuals, z0, jac="2-point", bounds=(lo, hi), x_scale=scale,
                        max_nfev=60)  # fmt: skip
    return time.perf_counter() - t0, float(sol.cost), int(sol.nfev), sol.status


def versus_scipy(model, controller, duration):
    from mpc.identification import identify
    from mpc.identification.fit import _initial_states, _sigmas, fns_rates

    rec, truth = record(model, controller, 1000, duration, (0.0,) * 5, (2.0, -1.5, 0, 0, 0))
    identify(rec, FIT12, max_iter=1)  # the compile, once (cached on disk)
    res = identify(rec, FIT12)
    sig = _sigmas(rec, None)
    x0 = _initial_states(fns_rates(model.params), rec.t, rec.channels[:, 5:], 50,
                         model.params)[0]  # fmt: skip
    t_sp, cost_sp, nfev, status = scipy_fit(rec, FIT12, model.params, x0, sig)
    return res, t_sp, cost_sp, nfev, status


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--records", type=int, default=20)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--out", help="write the tables here (markdown)")
    args = ap.parse_args(argv)
    from mpc.study import DEFAULT_CONTROLLERS, make_controller

    model = CpppmsModel(Params())
    controller = make_controller(model, DEFAULT_CONTROLLERS["nmpc (rti)"])
    rows, inside, total, rel, times = recovery(model, controller, args.records, args.duration)
    res, t_sp, cost_sp, nfev, status = versus_scipy(model, controller, args.duration)
    med = float(np.median(np.concatenate([rel[n] for n in RELATIVE]))) if total else np.nan
    lines = [
        "# Identification", "", machine_line(), "",
        f"`python benchmarks/identification.py --records {args.records} --duration "
        f"{args.duration:g}`", "",
        f"## Recovery: {args.records} records of {args.duration:g} s, 19 parameters", "",
        markdown_table(["seed", "status", "inside 95 %", "worst of E,k_s,a,b,A_e",
                        "fit s"], rows),  # fmt: skip
        "", markdown_table(["parameter", "median rel. error", "max rel. error"], [
            [n, f"{np.median(rel[n]):.1e}", f"{np.max(rel[n]):.1e}"] for n in RELATIVE
            if rel[n]]),  # fmt: skip
        "", f"fit time: median {np.median(times):.1f} s, max {np.max(times):.1f} s", "",
        "## The same 12-parameter fit: identify against scipy least_squares", "",
        markdown_table(["fit", "status", "wall s", "final cost", "evaluations"], [
            ["mpc.identification.identify", res.status.value, f"{res.solve_time:.1f}",
             f"{res.cost:.1f}", f"{res.iterations} Gauss-Newton iterations"],
            ["scipy least_squares (2-point, single shooting)", f"status {status}",
             f"{t_sp:.1f}", f"{cost_sp:.1f}", f"{nfev} residual evaluations + FD"],
        ]),  # fmt: skip
        "",
        f"coverage of 95% intervals: {100 * inside / max(total, 1):.1f}% over {total} "
        "parameter estimates",
        f"median relative error E,k_s,a,b,A_e: {med:.1e}",
        f"speed-up vs scipy least_squares: {t_sp / res.solve_time:.1f} at cost ratio "
        f"{cost_sp / res.cost:.2f}",
    ]  # fmt: skip
    emit("\n".join(lines), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
