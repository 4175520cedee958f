"""The EKF on rig sensors: state, IMU bias and a spring-stiffness error estimated,
then the NMPC closing its loop through the EKF.

The plant's spring is 10 % stiffer than the estimator's model (a constant force on
the support axis). The winches move the head open loop around the home pose while
the rig's sensors (quantised encoders, noisy load cells, length and pressure sensors,
an IMU with a rate bias) are sampled every 1 ms and fed to the EKF. Prints the
estimation errors over the last second and the estimated disturbance and bias
against the truth. Then the NMPC tracks the circle for 3 s reading the EKF's
estimate from the rig's sensors; prints its tracking and estimation errors after
the first second, against the same run on the exact state.
"""

import numpy as np

from cpppms_ocp import CpppmsModel, make_reference
from mpc import simulate
from mpc.estimation import ExtendedKalmanFilter, Sensors, open_loop_rig
from mpc.nmpc import NMPCController


def run(t_final: float = 3.0, dt: float = 1e-3, seed: int = 1) -> dict:
    nominal = CpppmsModel()
    rig = open_loop_rig(nominal, round(t_final / dt), dt=dt, seed=seed)  # 10 % stiffer spring
    plant_model, sensors = rig.plant_model, rig.sensors
    ekf = ExtendedKalmanFilter(nominal, dt=dt)
    ekf.reset(rig.x0 + np.r_[5e-3, -5e-3, 3e-3, 2e-3, np.zeros(4), 2e3])  # a wrong start
    errors = []
    for r in rig.samples:
        errors.append(r.x - ekf.update(r.theta, r.dtheta, 0.0, r.measurement).state)
    x = rig.samples[-1].x
    last = np.abs(np.array(errors[-round(1.0 / dt) :]))
    H = np.array(nominal.structure_matrix(x[:4]).full())
    offset = H[:, 5] * float(
        plant_model.support_force(x[:4], x[8]) - nominal.support_force(x[:4], x[8])
    )
    d = ekf.disturbance
    return {
        "angle_error": float(last[:, :3].max()),
        "length_error": float(last[:, 3].max()),
        "rate_error": float(last[:, 4:7].max()),
        "pressure_error": float(last[:, 8].max()),
        "support_offset_true": float(offset[3]),
        "support_offset_estimated": float(d[3]),
        "bias_true": sensors.bias,
        "bias_estimated": ekf.rate_bias,
        "update_us": float(np.median(ekf.update_times) * 1e6),
    }


def closed_loop(sensors: str | None, t_final: float = 3.0) -> dict:
    """The NMPC on the circle, on the exact state (``sensors=None``) or through the
    EKF on ``sensors``; errors after the first second."""
    model = CpppmsModel()
    extra = {}
    if sensors is not None:
        kw = {"seed": 1} if sensors == "rig" else {}
        extra = {"sensors": Sensors(model, sensors, **kw), "estimator": ExtendedKalmanFilter(model)}
    res = simulate(
        model, NMPCController(model), make_reference("circle"), t_final, 1e-3,
        uncertainty="none", **extra,
    )  # fmt: skip
    late = res.t >= 1.0
    return {
        "diverged": res.diverged,
        "angle_error": float(np.abs(res.x[late, :3] - res.q_r[late, :3]).max()),
        "length_error": float(np.abs(res.x[late, 3] - res.q_r[late, 3]).max()),
        "tension_range": res.metadata["tension_range"],
        "estimation": res.metadata["estimation"],
    }


def main() -> dict:
    out = run()
    print(f"last second: max angle error {out['angle_error']:.2e} rad, length "
          f"{out['length_error']:.2e} m, angle rates {out['rate_error']:.2e} rad/s, "
          f"pressure {out['pressure_error']:.0f} Pa")  # fmt: skip
    print(f"support-axis force offset: true {out['support_offset_true']:.1f} N, "
          f"estimated {out['support_offset_estimated']:.1f} N")  # fmt: skip
    print(f"IMU rate bias: true {np.round(out['bias_true'], 4)} rad/s, estimated "
          f"{np.round(out['bias_estimated'], 4)} rad/s")  # fmt: skip
    print(f"EKF update from Python: {out['update_us']:.0f} us (median)")
    for label, sensors in (("exact state", None), ("rig sensors + EKF", "rig")):
        loop = closed_loop(sensors)
        T_lo, T_hi = loop["tension_range"]
        line = (f"NMPC on {label}: max angle error {loop['angle_error']:.2e} rad, length "
                f"{loop['length_error']:.2e} m, tensions {T_lo:.1f}-{T_hi:.1f} N")  # fmt: skip
        if loop["estimation"]:
            line += f", estimate within {loop['estimation']['angle_error_max']:.1e} rad"
        print(line)
        out[label] = loop
    return out


if __name__ == "__main__":
    main()
