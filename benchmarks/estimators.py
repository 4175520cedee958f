"""Estimator update cost: the EKF and the MHE from Python, the EKF in the generated C.

Usage::

    python benchmarks/estimators.py [--steps 2000] [--repeats 3] [--out FILE]

Feeds each estimator the open-loop rig scenario of examples/ekf_rig.py (the rig's
sensors, a 10 % stiffer spring) for ``--steps`` samples and prints the median update
time over the steps after the first 100, best of ``--repeats`` runs: the EKF
(compiled), the MHE in its real-time mode (10 samples) and to convergence (the
latter over a tenth of the steps), the EKF of the exported PD package timed in C by
its own ``bench``, the same step with the textbook covariance algebra (dense
18 x 18 products, the batch update in the Joseph form) timed in C on the same
inputs, and the EKF's model parts alone; ratios to the EKF from Python, measured in
the same run.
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
from mpc.estimation import ExtendedKalmanFilter, MovingHorizonEstimator, open_loop_rig
from mpc.export import export_controller


def scenario(model: CpppmsModel, steps: int, seed: int = 1):
    """Commands and measurements of the open-loop rig scenario."""
    run = open_loop_rig(model, steps, seed=seed)
    return run.x0, [(r.theta, r.dtheta, r.measurement) for r in run.samples]


def median_update(estimator, x0, data, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        estimator.reset(x0)
        for theta, dtheta, y in data:
            estimator.update(theta, dtheta, 0.0, y)
        best = min(best, float(np.median(estimator.update_times[100:])))
    return best * 1e6


def _parts(model: CpppmsModel, x0, data) -> list[tuple[str, float]]:
    """The EKF's model parts alone (compiled, called as the step calls them): the
    prediction with its Jacobian, the measurement with its Jacobian (µs)."""
    from cpppms_ocp.compiled import BufferedFunction, compile_function
    from mpc.estimation import NX_AUG, augmented_model

    ekf = ExtendedKalmanFilter(model)
    am = augmented_model(model, ekf.options, ekf.sensors)
    xi = np.r_[x0, np.zeros(NX_AUG - 9)]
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
    same prediction and measurement Functions, dense 18 x 18 products (MX), the batch
    gain by a solve and the Joseph-form update."""
    from mpc.estimation import NX_AUG, augmented_model

    am = augmented_model(ekf.model, ekf.options, ekf.sensors)
    h, n = ekf.options.dt, NX_AUG
    xi, Pc = ca.MX.sym("xi", n), ca.MX.sym("Pc", n, n)
    th, dth, U, y = ca.MX.sym("th", 5), ca.MX.sym("dth", 5), ca.MX.sym("U"), ca.MX.sym("y", am.n_y)
    x_pred, J = am.predict(xi, th, dth, U)
    F = ca.DM.eye(n) + h * J + (0.5 * h * h) * ca.mtimes(J, J)
    P = ca.mtimes([F, Pc, F.T]) + ca.DM(np.diag(am.q_sd**2))
    y_pred, C = am.measure(x_pred, th, dth)
    R = ca.DM(np.diag(am.r_sd**2))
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
  double *res[%(sz_res)d];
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


def algebra_rows(model: CpppmsModel, x0, data) -> tuple[float, float, float]:
    """The package's step and the dense Joseph step timed in C on the same inputs
    (one rig sample, the default initial covariance) (µs, µs), and how far their
    states differ, relative to the state's scale."""
    from mpc.estimation import NX_AUG

    ekf = ExtendedKalmanFilter(model, compile=False)
    theta, dtheta, y = data[0]
    args = (
        np.r_[x0, np.zeros(NX_AUG - 9)], np.diag(ekf.initial_sigma() ** 2), theta, dtheta,
        0.0, ekf.measurement_vector(y),
    )  # fmt: skip
    t_seq, x_seq = c_time(ekf.step_function, args)
    t_dense, x_dense = c_time(dense_joseph_step(ekf), args)
    diff = float(np.max(np.abs(x_seq - x_dense) / np.maximum(np.abs(x_dense), 1e-12)))
    return t_seq, t_dense, diff


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", help="also write the table to this file")
    args = ap.parse_args(argv)
    model = CpppmsModel()
    x0, data = scenario(model, args.steps)
    ekf = median_update(ExtendedKalmanFilter(model), x0, data, args.repeats)
    rti = median_update(MovingHorizonEstimator(model), x0, data, args.repeats)
    short = data[: max(200, args.steps // 10)]
    conv = median_update(MovingHorizonEstimator(model, mode="converged"), x0, short, 1)
    c = c_ekf(model)
    t_seq, t_dense, diff = algebra_rows(model, x0, data)
    parts = _parts(model, x0, data)
    rows = [
        ["EKF, generated C (package bench)", f"{c:.1f}", f"{c / ekf:.2f}"],
        ["EKF step alone, generated C", f"{t_seq:.1f}", f"{t_seq / ekf:.2f}"],
        ["  the same, dense Joseph algebra, generated C", f"{t_dense:.1f}", f"{t_dense / ekf:.2f}"],
        ["EKF from Python", f"{ekf:.1f}", "1.00"],
        ["MHE RTI (10 samples) from Python", f"{rti:.1f}", f"{rti / ekf:.2f}"],
        ["MHE converged (10 samples) from Python", f"{conv:.1f}", f"{conv / ekf:.2f}"],
        *[[f"  of the EKF: {k}, from Python", f"{v:.1f}", f"{v / ekf:.2f}"] for k, v in parts],
    ]
    table = markdown_table(["estimator", "median update µs", "x EKF from Python"], rows)
    emit(
        f"Estimator updates, open-loop rig scenario, {args.steps} samples, best of "
        f"{args.repeats}\n{machine_line()}\n\n{table}\n\nThe two algebras' updated states "
        f"differ by {diff:.1e} at most (relative).",
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
