"""Estimators on the rig: update cost, accuracy and consistency.

Usage::

    python benchmarks/estimators.py [--steps 2000] [--repeats 3] [--runs 10] [--out FILE]

Feeds each estimator the open-loop rig scenario (``mpc.estimation.open_loop_rig``: a
10 % stiffer spring) with the rig study's effects on (``mpc.study``: winch servos
with a 3 ms lag and a 20 rad/s limit, the IMU 1 ms late, the support length every
2 ms, the pressure every 5 ms and 2 ms late, load-cell zero offsets, a tare of 200
readings before the run, the offsets estimated), every estimator started from its
first readings, for ``--steps`` samples. Prints the median update time over the
steps after the first 100, best of ``--repeats`` runs: the EKF (compiled), the MHE
in its real-time mode and to convergence (the latter over a tenth of the steps),
the EKF step with the rig's 23 states generated and timed in C, the same with the
textbook covariance algebra (dense products, the batch update in the Joseph form),
the EKF of the exported PD package timed by its own ``bench``, the EKF's model
parts alone; ratios to the EKF from Python, measured in the same run. Then the
estimators' RMS errors after the first 0.5 s and the EKF's consistency over
``--runs`` seeded runs
(``mpc.estimation.filter_consistency``), and the two lines::

    NEES rig (winch lag, delay, multi-rate): X.XX in [LO, HI]
    MHE/EKF angle RMS: X.XX
"""

from __future__ import annotations

import argparse
import re
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np
from common import emit, machine_line, markdown_table, time_calls

from cpppms_ocp import CpppmsModel
from mpc.estimation import (
    ExtendedKalmanFilter,
    MovingHorizonEstimator,
    RigSensorOptions,
    filter_consistency,
    open_loop_rig,
)
from mpc.export import export_controller
from mpc.study import RIG_ESTIMATOR, RIG_SENSORS, RIG_WINCH

#: the rig's sensors of the scenario (the study's), and the load cells' tare before a
#: run (the study's default ``tare_samples``)
SENSORS = RigSensorOptions(**RIG_SENSORS)
TARE = 200


def scenario(model: CpppmsModel, steps: int, seed: int = 1):
    """The open-loop rig scenario with the rig study's effects: its start, its
    samples (commands, measurements) and the true states."""
    run = open_loop_rig(model, steps, seed=seed, sensor_options=RIG_SENSORS, **RIG_WINCH)
    data = [(r.theta, r.dtheta, r.measurement) for r in run.samples]
    return run.x0, data, np.array([r.x for r in run.samples]), run.sensors.tare(TARE)[0]


def rig_estimator(cls, model: CpppmsModel, zero, **options):
    """An estimator with the rig's sensors, the study's estimator options and the
    load cells' tare ``zero`` (N)."""
    est = cls(model, SENSORS, **{**RIG_ESTIMATOR, **options})
    est.load_cell_zero = zero
    return est


def run_estimator(estimator, data, repeats: int) -> tuple[float, np.ndarray]:
    """The median update time (µs, best of ``repeats``) and the estimates (steps x 9;
    NaN while the estimator initialises) of runs from the first readings."""
    best, states = np.inf, None
    for _ in range(repeats):
        estimator.reset(None)
        states = np.full((len(data), 9), np.nan)
        for k, (theta, dtheta, y) in enumerate(data):
            if estimator.update(theta, dtheta, 0.0, y).ready:
                states[k] = estimator.state
        best = min(best, float(np.median(estimator.update_times[100:])))
    return best * 1e6, states


def rms(errors: np.ndarray) -> np.ndarray:
    """Root mean square over the rows (the columns' RMS)."""
    return np.sqrt(np.mean(errors**2, axis=0))


def _parts(model: CpppmsModel, x0, data, zero) -> list[tuple[str, float]]:
    """The EKF's model parts alone (compiled, called as the step calls them): the
    prediction with its Jacobian, the measurement with its Jacobian (µs)."""
    from cpppms_ocp.compiled import BufferedFunction, compile_function
    from mpc.estimation import augmented_model

    ekf = rig_estimator(ExtendedKalmanFilter, model, zero)
    am = augmented_model(model, ekf.options, ekf.sensors)
    xi = np.r_[x0, np.zeros(ekf.nx - 9)]
    theta, dtheta, _ = data[0]
    out = []
    for name, fn, args in (
        ("prediction (RK4, Jacobian)", am.predict, (xi, theta, dtheta, 0.0)),
        ("measurement (and Jacobian)", am.measure, (xi, theta, dtheta)),
    ):
        f = BufferedFunction(compile_function(fn))
        times = time_calls(lambda f=f, a=args: f(*a), 5000)
        out.append((name, float(np.median(times)) * 1e6))
    return out


def c_ekf(model: CpppmsModel) -> float:
    """The EKF update of the exported PD package, timed by its bench (µs)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        export_controller("pd", out, model=model)
        subprocess.run(["make", "-s", "-C", str(out)], check=True, capture_output=True)
        text = subprocess.run(
            [str(out / "bench"), "200000"], check=True, capture_output=True, text=True
        ).stdout
    return float(re.search(r"ekf_update_us ([0-9.]+)", text).group(1))


def dense_joseph_step(ekf: ExtendedKalmanFilter) -> ca.Function:
    """The EKF step with the textbook algebra, the reference of the package's: the
    same prediction and measurement Functions, dense n x n products (MX), the encoders'
    quantisation through the winch-angle Jacobians, the batch gain by a solve and the
    Joseph-form update, every reading used."""
    from mpc.estimation import augmented_model

    am = augmented_model(ekf.model, ekf.options, ekf.sensors)
    h, n = ekf.options.dt, ekf.nx
    xi, Pc = ca.MX.sym("xi", n), ca.MX.sym("Pc", n, n)
    th, dth, U, y = ca.MX.sym("th", 5), ca.MX.sym("dth", 5), ca.MX.sym("U"), ca.MX.sym("y", am.n_y)
    x_pred, J, _ = am.predict(xi, th, dth, U)
    F = ca.DM.eye(n) + h * J + (0.5 * h * h) * ca.mtimes(J, J)
    P = ca.mtimes([F, Pc, F.T]) + ca.DM(np.diag(am.q_sd**2))
    y_pred, C, D = am.measure(x_pred, th, dth)
    # the encoders' quantisation in each reading's variance, as the package's step
    R = ca.DM(np.diag(am.r_sd**2)) + am.theta_var * ca.diag(ca.diag(ca.mtimes(D, D.T)))
    PCt = ca.mtimes(P, C.T)
    K = ca.solve(ca.mtimes(C, PCt) + R, PCt.T).T
    IKC = ca.DM.eye(n) - ca.mtimes(K, C)
    P_new = ca.mtimes([IKC, P, IKC.T]) + ca.mtimes([K, R, K.T])
    return ca.Function(
        "ekf_dense", [xi, Pc, th, dth, U, y], [x_pred + ca.mtimes(K, y - y_pred), P_new]
    )


TIMING_MAIN = r"""#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "f.h"
static double now(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec + 1e-9 * t.tv_nsec;
}
%(inputs)s
static double out0[%(n0)d], out1[%(n1)d];
int main(void) {
  const double *arg[%(sz_arg)d];
  double *res[%(sz_res)d] = {0};  /* outputs after the first two: not computed */
  static casadi_int iw[%(sz_iw)d];
  static double w[%(sz_w)d];
  %(set_args)s
  res[0] = out0; res[1] = out1;
  double best = 1e9, sink = 0.0;
  for (int r = 0; r < 5; ++r) {
    double t0 = now();
    for (long k = 0; k < %(calls)d; ++k) { %(name)s(arg, res, iw, w, 0); sink += out0[0]; }
    double t = (now() - t0) / %(calls)d;
    if (t < best) best = t;
  }
  printf("%%.4f %%g\n", 1e6 * best, sink);
  for (int i = 0; i < %(n0)d; ++i) printf("%%.17g\n", out0[i]);
  return 0;
}
"""


def c_time(fn: ca.Function, args, calls: int = 20000) -> tuple[float, np.ndarray]:
    """``fn`` generated (gcc -O2, the packages' level) and timed in C on ``args``:
    the best of 5 means over ``calls`` calls each (µs), and its first output."""
    inputs, set_args = [], []
    for i, a in enumerate(args):
        sp = fn.sparsity_in(i)
        dense = np.asarray(a, dtype=float).reshape(sp.size1(), sp.size2(), order="F")
        nz = np.asarray(ca.DM(dense)[sp].nonzeros(), dtype=float)
        inputs.append(f"static const double in{i}[{max(1, nz.size)}] = {{"
                      f"{', '.join(repr(float(v)) for v in nz)}}};")  # fmt: skip
        set_args.append(f"arg[{i}] = in{i};")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        cg = ca.CodeGenerator("f.c", {"with_header": True})
        cg.add(fn)
        cg.generate(str(d) + "/")
        (d / "main.c").write_text(TIMING_MAIN % {
            "inputs": "\n".join(inputs), "set_args": " ".join(set_args),
            "n0": fn.nnz_out(0), "n1": max(1, fn.nnz_out(1)), "sz_arg": fn.sz_arg(),
            "sz_res": fn.sz_res(), "sz_iw": max(1, fn.sz_iw()), "sz_w": max(1, fn.sz_w()),
            "calls": calls, "name": fn.name(),
        })  # fmt: skip
        subprocess.run(
            ["gcc", "-std=c99", "-O2", "-o", str(d / "t"), str(d / "main.c"), str(d / "f.c"),
             "-lm"],
            check=True, capture_output=True,
        )  # fmt: skip
        text = subprocess.run([str(d / "t")], check=True, capture_output=True, text=True).stdout
    lines = text.split()
    return float(lines[0]), np.array([float(v) for v in lines[2:]])


def algebra_rows(model: CpppmsModel, x0, data, zero) -> tuple[float, float, float]:
    """The rig EKF's step and the dense Joseph step timed in C on the same inputs (the
    first rig sample with every reading, the default initial covariance) (µs, µs),
    and how far their states differ, relative to the state's scale."""
    ekf = rig_estimator(ExtendedKalmanFilter, model, zero, compile=False)
    k = next(k for k, (_, _, m) in enumerate(data)
             if np.all(np.isfinite(ekf.measurement_vector(m)[1])))  # fmt: skip
    theta, dtheta, m = data[k]
    _, y = ekf.measurement_vector(m)
    xi, P0 = np.r_[x0, np.zeros(ekf.nx - 9)], np.diag(ekf.initial_sigma() ** 2)
    args = (xi, P0, theta, dtheta, 0.0, y, np.ones(ekf.n_y), 1e300)
    t_seq, x_seq = c_time(ekf.step_function, args)
    t_dense, x_dense = c_time(dense_joseph_step(ekf), args[:6])
    diff = float(np.max(np.abs(x_seq - x_dense) / np.maximum(np.abs(x_dense), 1e-12)))
    return t_seq, t_dense, diff


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--runs", type=int, default=10, help="seeded runs of the NEES (>= 2)")
    ap.add_argument("--out", help="also write the table to this file")
    args = ap.parse_args(argv)
    if args.steps < 600 or args.repeats < 1 or args.runs < 2:
        ap.error("--steps must be >= 600, --repeats >= 1, --runs >= 2")
    model = CpppmsModel()
    x0, data, truth, zero = scenario(model, args.steps)
    ekf_rig = rig_estimator(ExtendedKalmanFilter, model, zero)
    ekf, est_ekf = run_estimator(ekf_rig, data, args.repeats)
    mhe = rig_estimator(MovingHorizonEstimator, model, zero)
    rti, est_mhe = run_estimator(mhe, data, args.repeats)
    short = data[: max(200, args.steps // 10)]
    converged = rig_estimator(MovingHorizonEstimator, model, zero, mode="converged")
    conv, _ = run_estimator(converged, short, 1)
    c = c_ekf(model)
    t_seq, t_dense, diff = algebra_rows(model, x0, data, zero)
    parts = _parts(model, x0, data, zero)
    M = mhe.options.horizon
    rows = [
        ["EKF, generated C (PD package bench, 18 states)", f"{c:.1f}", f"{c / ekf:.2f}"],
        ["EKF step alone, generated C (rig, 23 states)", f"{t_seq:.1f}", f"{t_seq / ekf:.2f}"],
        ["  the same, dense Joseph algebra, generated C", f"{t_dense:.1f}", f"{t_dense / ekf:.2f}"],
        ["EKF from Python (rig, 23 states)", f"{ekf:.1f}", "1.00"],
        [f"MHE RTI ({M} samples) from Python", f"{rti:.1f}", f"{rti / ekf:.2f}"],
        [f"MHE converged ({M} samples) from Python", f"{conv:.1f}", f"{conv / ekf:.2f}"],
        *[[f"  of the EKF: {k}, from Python", f"{v:.1f}", f"{v / ekf:.2f}"] for k, v in parts],
    ]
    table = markdown_table(["estimator", "median update µs", "x EKF from Python"], rows)
    late = slice(round(0.5 / 1e-3), None)
    errs = {}
    for name, est in (("EKF", est_ekf), ("MHE RTI", est_mhe)):
        e = rms(est[late] - truth[late])
        errs[name] = (float(np.max(e[:3])), float(e[3]), float(e[8]))
    acc = markdown_table(
        ["estimator", "angle RMS (rad)", "length RMS (m)", "pressure RMS (Pa)"],
        [[k, f"{a:.3e}", f"{b:.3e}", f"{p:.1f}"] for k, (a, b, p) in errs.items()],
    )
    cons = filter_consistency(
        model, args.runs, args.steps, sensor_options=RIG_SENSORS,
        estimator_options=RIG_ESTIMATOR, tare_samples=TARE, **RIG_WINCH,
    )  # fmt: skip
    lo, hi = cons.nees_band
    ratio = [errs["MHE RTI"][i] / errs["EKF"][i] for i in range(3)]
    emit(
        f"Estimators on the rig (winch servos, delays, multi-rate sensors, load-cell "
        f"offsets), open-loop rig scenario, {args.steps} samples, best of {args.repeats}\n"
        f"{machine_line()}\n\n{table}\n\nThe two algebras' updated states differ by "
        f"{diff:.1e} at most (relative).\n\nRMS errors after the first 0.5 s (largest of "
        f"the three angles):\n\n{acc}\n\nMHE/EKF RMS: angle {ratio[0]:.2f}, length "
        f"{ratio[1]:.2f}, pressure {ratio[2]:.2f}. EKF NIS per reading over {args.runs} "
        f"seeded runs: {cons.nis_mean:.3f} in [{cons.nis_band[0]:.3f}, "
        f"{cons.nis_band[1]:.3f}] (95 %).\n\n"
        f"NEES rig (winch lag, delay, multi-rate): {cons.nees_mean:.2f} in [{lo:.2f}, {hi:.2f}]\n"
        f"MHE/EKF angle RMS: {ratio[0]:.2f}",
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
