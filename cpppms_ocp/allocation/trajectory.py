"""One allocation NLP over a whole sampled trajectory.

Per-step allocation treats every instant alone: nothing limits how fast the tensions
change between samples, and nothing asks whether the valve can move the pressure
from one allocation to the next. :func:`allocate_trajectory` solves one NLP over
the samples ``t_0 .. t_{n-1}`` of a reference:

- variables per sample: the scaled tensions and pressure ``y_k``;
- the wrench balance ``H(q_k) f(y_k) = w_k`` (the inverse dynamics of the
  reference), relaxed by a slack ``e_k`` with an exact L1 penalty, so an infeasible
  trajectory gets its least violation instead of no answer;
- tension rates ``|T_{k+1} - T_k| <= rate_max dt``;
- the pressure moves only as the valve can move it: ``dP(U = -U_max) <= (P_{k+1} -
  P_k) / dt <= dP(U = +U_max)`` at ``(q_k, dq_k, P_k)`` (eq. 23-24). The rate is
  continuous and increasing in U, so every rate in between has its voltage; bounding
  the rate instead of carrying U keeps the NLP smooth (the valve law has a kink at
  U = 0, where the fill and exhaust flows meet);
- the bounds of every tension and pressure;
- objective: the per-step ``l2`` objective plus a smoothness term on ``y_{k+1} -
  y_k``.

IPOPT starts from the per-step (realtime) solutions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .. import interrupts
from ..errors import OptionError
from ..model import CpppmsModel
from ..options import check_number, checked_keywords
from ..references import Reference
from ..results import Result, Status, converged
from .allocator import Allocator

__all__ = ["TrajectoryAllocation", "allocate_trajectory"]


@dataclass(frozen=True, kw_only=True)
class TrajectoryAllocation(Result):
    """The allocation of a whole trajectory.

    Attributes
    ----------
    t : ndarray (n,)
        Sample times (s).
    tensions : ndarray (n, 5)
        Tensions (N).
    pressure : ndarray (n,)
        Pressures (Pa).
    pressure_rate : ndarray (n - 1,)
        Pressure rates between samples (Pa/s), within what the valve delivers.
    residual : ndarray (n,)
        Largest wrench-balance violation per sample (N m or N).
    status : Status
        OPTIMAL when IPOPT converged with every residual within tolerance,
        INFEASIBLE when it converged to a least violation, else SOLVER_FAILED.
    iterations : int
        IPOPT iterations.
    solve_time : float
        Wall time (s).
    message : str
        The outcome in physical units.
    """

    t: np.ndarray
    tensions: np.ndarray
    pressure: np.ndarray
    pressure_rate: np.ndarray
    residual: np.ndarray
    status: Status
    iterations: int
    solve_time: float
    message: str

    def max_tension_rate(self) -> float:
        """Largest ``|dT/dt|`` between samples (N/s)."""
        return float(np.max(np.abs(np.diff(self.tensions, axis=0)) / np.diff(self.t)[:, None]))

    def summary(self) -> str:
        """Outcome, residual and rates in physical units."""
        return (
            f"trajectory allocation over {len(self.t)} samples: {self.message}; "
            f"max residual {np.max(self.residual):.3g}, max tension rate "
            f"{self.max_tension_rate():.3g} N/s, {self.iterations} iterations, "
            f"{self.solve_time:.2f} s"
        )

    def save(self, folder) -> list[str]:
        """Write ``trajectory_allocation.npz`` into ``folder``."""
        from ..io import atomic_savez
        from ..results import save_folder

        path = save_folder(folder) / "trajectory_allocation.npz"
        atomic_savez(
            path,
            t=self.t,
            tensions=self.tensions,
            pressure=self.pressure,
            pressure_rate=self.pressure_rate,
            residual=self.residual,
        )
        return [str(path)]


@checked_keywords
def allocate_trajectory(
    model: CpppmsModel,
    reference: Reference,
    times,
    *,
    rate_max: float = 2000.0,
    w_smooth: float = 10.0,
    w_violation: float = 1e4,
    tol: float = 1e-6,
    max_iter: int = 500,
) -> TrajectoryAllocation:
    """Allocate tensions and pressures along ``reference`` at ``times`` in one NLP
    (module docstring).

    Parameters
    ----------
    model : CpppmsModel
        The model.
    reference : Reference
        The trajectory; its inverse dynamics are the demands.
    times : array (n,)
        Equally spaced sample times (s), n >= 2.
    rate_max : float
        Tension rate limit (N/s), > 0.
    w_smooth : float
        Weight of the smoothness term on scaled changes, >= 0.
    w_violation : float
        Weight of the exact L1 penalty on the balance slack, > 0.
    tol : float
        Largest balance residual (N m, N) for OPTIMAL.
    max_iter : int
        IPOPT iteration limit.

    Returns
    -------
    TrajectoryAllocation
    """
    times = np.asarray(times, dtype=float).reshape(-1)
    if times.size < 2 or not np.all(np.isfinite(times)):
        raise OptionError("times must be at least 2 finite sample times (s)")
    dts = np.diff(times)
    dt = float(dts[0])
    if not dt > 0 or np.max(np.abs(dts - dt)) > 1e-9:
        raise OptionError("times must be equally spaced and increasing")
    rate_max = check_number("rate_max", rate_max, unit="N/s", gt=0)
    w_smooth = check_number("w_smooth", w_smooth, ge=0)
    w_violation = check_number("w_violation", w_violation, gt=0)
    tol = check_number("tol", tol, gt=0)
    max_iter = check_number("max_iter", max_iter, integer=True, ge=1)
    t0 = time.perf_counter()
    p = model.params
    n = times.size
    qs, dqs, ddqs = reference.sample(times)
    ws = [
        np.array(model.inverse_dynamics(q, dq, a).full()).ravel() for q, dq, a in zip(qs, dqs, ddqs)
    ]

    # the per-step start (realtime allocator) and the problem's data
    per_step = Allocator(model, "realtime")
    starts = [per_step.solve(q, dq, w) for q, dq, w in zip(qs, dqs, ws)]
    scale = np.r_[np.full(5, p.f_mean), p.P_mean]
    Y0 = np.array([np.r_[r.tensions, r.pressure] / scale for r in starts])
    prob = per_step.problem

    Y = ca.SX.sym("Y", 6, n)
    E = ca.SX.sym("E", 4, n)  # balance slack, >= |violation| by the two-sided rows
    Ep = ca.SX.sym("Ep", 4, n)
    f, g, lbg, ubg = 0, [], [], []
    for k in range(n):
        T, P = Y[:5, k] * p.f_mean, Y[5, k] * p.P_mean
        H = model.structure_matrix(qs[k])
        fp = model.support_force(qs[k], P)
        bal = ca.mtimes(ca.DM(np.array(H.full())), ca.vertcat(T, fp)) - ws[k]
        g += [bal - E[:, k] + Ep[:, k]]
        lbg += [0.0] * 4
        ubg += [0.0] * 4
        d = Y[:, k] - 1.0
        f += 0.5 * ca.sum1(d * d) + w_violation * ca.sum1(E[:, k] + Ep[:, k])
        if k + 1 < n:
            dT = (Y[:5, k + 1] - Y[:5, k]) * p.f_mean
            g += [dT / p.f_mean]  # scaled by f_mean
            lbg += [-rate_max * dt / p.f_mean] * 5
            ubg += [rate_max * dt / p.f_mean] * 5
            fill = model.pressure_rate(qs[k], dqs[k], P, p.U_max)
            exhaust = model.pressure_rate(qs[k], dqs[k], P, -p.U_max)
            step = Y[5, k + 1] - Y[5, k]  # scaled by P_mean
            g += [step - dt * fill / p.P_mean, step - dt * exhaust / p.P_mean]
            lbg += [-np.inf, 0.0]
            ubg += [0.0, np.inf]
            f += 0.5 * w_smooth * ca.sumsqr(Y[:, k + 1] - Y[:, k])
    x = ca.vertcat(ca.vec(Y), ca.vec(E), ca.vec(Ep))
    lbx = np.r_[np.tile(prob.y_lo, n), np.zeros(8 * n)]
    ubx = np.r_[np.tile(prob.y_hi, n), np.full(8 * n, np.inf)]
    x0 = np.r_[np.clip(Y0, prob.y_lo, prob.y_hi).ravel(), np.zeros(8 * n)]
    solver = ca.nlpsol(
        "alloc_trajectory",
        "ipopt",
        {"x": x, "f": f, "g": ca.vertcat(*g)},
        {
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "max_iter": int(max_iter),
                "tol": 1e-8,
                "acceptable_iter": 0,
            },
            "print_time": False,
            "error_on_fail": False,
        },
    )
    # Ctrl-C kept through IPOPT
    sol = interrupts.call(solver, x0=x0, lbx=lbx, ubx=ubx, lbg=np.array(lbg), ubg=np.array(ubg))
    stats = solver.stats()
    xs = np.array(sol["x"].full()).ravel()
    Ys = xs[: 6 * n].reshape(n, 6)
    tensions, pressure = Ys[:, :5] * p.f_mean, Ys[:, 5] * p.P_mean
    residual = np.array(
        [
            np.max(
                np.abs(
                    np.array(model.structure_matrix(q).full())
                    @ np.r_[T, float(model.support_force(q, P))]
                    - w
                )
            )
            for q, T, P, w in zip(qs, tensions, pressure, ws)
        ]
    )
    solved = converged(stats) and bool(np.all(np.isfinite(xs)))
    worst = int(np.argmax(residual))
    if solved and residual[worst] <= tol:
        status, message = Status.OPTIMAL, "optimal: every sample balanced"
    elif solved:
        status = Status.INFEASIBLE
        message = (
            f"infeasible: {int(np.sum(residual > tol))} of {n} samples cannot be balanced "
            f"within the bounds and rates; worst {residual[worst]:.3g} at t = {times[worst]:.3f} s"
        )
    else:
        status, message = Status.SOLVER_FAILED, f"ipopt: {stats.get('return_status', '')}"
    return TrajectoryAllocation(
        t=times,
        tensions=tensions,
        pressure=pressure,
        pressure_rate=np.diff(pressure) / dt,
        residual=residual,
        status=status,
        iterations=int(stats.get("iter_count", 0)),
        solve_time=time.perf_counter() - t0,
        message=message,
    )
