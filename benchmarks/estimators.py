"""Estimator update cost: the EKF and the MHE from Python, the EKF in the generated C.

Usage::

    python benchmarks/estimators.py [--steps 2000] [--repeats 3] [--out FILE]

Feeds each estimator the open-loop rig scenario of examples/ekf_rig.py (the rig's
sensors, a 10 % stiffer spring) for ``--steps`` samples and prints the median update
time over the steps after the first 100, best of ``--repeats`` runs: the EKF
(compiled), the MHE in its real-time mode (10 samples) and to convergence (the
latter over a tenth of the steps), the EKF of the exported PD package timed in C by
its own ``bench``, and the EKF's model parts alone; ratios to the EKF from Python,
measured in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import subprocess
import tempfile
from pathlib import Path

import numpy as np
from common import emit, machine_line, markdown_table, time_calls

from cpppms_ocp import CpppmsModel
from cpppms_ocp.allocation import Allocator, static_demand
from mpc.estimators import ExtendedKalmanFilter, MovingHorizonEstimator
from mpc.export import export_controller
from mpc.plant import Plant
from mpc.sensors import Sensors

SHAPE = np.array([1.0, -1.0, 0.5, -0.5, 0.2])


def scenario(model: CpppmsModel, steps: int, seed: int = 1):
    """Commands and measurements of the open-loop rig scenario."""
    p = model.params
    plant_model = CpppmsModel(dataclasses.replace(p, k_s=1.1 * p.k_s))
    q0 = model.home
    hold = Allocator(model).solve(q0, np.zeros(4), static_demand(model, q0))
    x = np.r_[q0, np.zeros(4), hold.pressure]
    step = Plant(plant_model).stepper(1e-3, "feedforward")
    sensors = Sensors(plant_model, "rig", seed=seed)
    x0, data = x.copy(), []
    for k in range(steps):
        t = k * 1e-3
        theta = hold.theta + 0.16 * np.sin(np.pi * t) * SHAPE
        dtheta = 0.5 * np.cos(np.pi * t) * SHAPE
        x = step(x, theta, dtheta, 0.0, np.zeros(2))[0]
        data.append((theta, dtheta, sensors.measure(t + 1e-3, x, theta + dtheta * 1e-3)))
    return x0, data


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
    from mpc.estimators import NX_AUG, augmented_model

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
    parts = _parts(model, x0, data)
    rows = [
        ["EKF, generated C (package bench)", f"{c:.1f}", f"{c / ekf:.2f}"],
        ["EKF from Python", f"{ekf:.1f}", "1.00"],
        ["MHE RTI (10 samples) from Python", f"{rti:.1f}", f"{rti / ekf:.2f}"],
        ["MHE converged (10 samples) from Python", f"{conv:.1f}", f"{conv / ekf:.2f}"],
        *[[f"  of the EKF: {k}, from Python", f"{v:.1f}", f"{v / ekf:.2f}"] for k, v in parts],
    ]
    table = markdown_table(["estimator", "median update µs", "x EKF from Python"], rows)
    emit(
        f"Estimator updates, open-loop rig scenario, {args.steps} samples, best of "
        f"{args.repeats}\n{machine_line()}\n\n{table}",
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
