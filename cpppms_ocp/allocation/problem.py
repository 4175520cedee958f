"""The allocation problem of a model, separate from any solver (eq. 44 and the
performance index below it; docs/spec.md section 5)."""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..compiled import BufferedFunction
from ..errors import OptionError
from ..model import CpppmsModel
from ..results import Layout, Status

__all__ = ["RECOVERY", "AllocationProblem"]

#: Packed output of :meth:`AllocationProblem.recovery`: tensions (N), pulley angles
#: (rad), pressure (Pa), support force (N) and the residual ``H f - w``.
RECOVERY = Layout([("T", 5), ("theta", 5), ("P", 1), ("f_p", 1), ("residual", 4)])


class AllocationProblem:
    """The scaled allocation QP of a model.

    In ``y = [T / f_mean, P / P_mean]``::

        minimise    1/2 sum_i w_i (y_i - 1)^2
        subject to  A(q) y = b(q, w),   y_lo <= y <= y_hi

    with ``A = [H_T f_mean, H_p df_dP P_mean]`` and ``b = w - H_p f0`` (the support
    force is affine in the pressure, ``f_p = f0(q) + df_dP(q) P``).

    Parameters
    ----------
    model : CpppmsModel
        The model whose structure matrix and support force define the problem.
    weights : sequence of 6 float, optional
        Weights w_i of the scaled objective (cables 1-5, pressure); default ones.
    """

    def __init__(self, model: CpppmsModel, weights=None):
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        self.model = model
        p = model.params
        wts = np.ones(6) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
        if wts.shape != (6,) or not np.all(np.isfinite(wts)) or np.any(wts <= 0):
            raise OptionError(f"weights must be 6 positive finite numbers, got {weights!r}")
        self.weights = wts
        self.scale = np.array([p.f_mean] * 5 + [p.P_mean])
        self.y_lo = np.array([p.f_min / p.f_mean] * 5 + [p.P_min / p.P_mean])
        self.y_hi = np.array([p.f_max / p.f_mean] * 5 + [p.P_max / p.P_mean])
        self.y_ref = np.ones(6)
        self._w_list = self.weights.tolist()
        self._lo_list, self._hi_list = self.y_lo.tolist(), self.y_hi.tolist()

        q, dq = ca.SX.sym("q", 4), ca.SX.sym("dq", 4)
        w = ca.SX.sym("w", 4)
        H = model.structure_matrix(q)
        f0, df_dP = model.support_affine(q)
        A = ca.horzcat(H[:, :5] * p.f_mean, H[:, 5] * df_dP * p.P_mean)
        b = w - H[:, 5] * f0
        y = ca.SX.sym("y", 6)
        self.sym = {"q": q, "dq": dq, "w": w, "A": A, "b": b, "y": y}
        self.linear_constraints = ca.Function(
            "alloc_constraints", [q, w], [ca.densify(A), b], ["q", "w"], ["A", "b"]
        )
        self._constraints_fast = BufferedFunction(self.linear_constraints)
        self.recovery_expr = self.recovery(q, dq, w, y)
        self.recover = ca.Function(
            "alloc_recover", [q, dq, w, y], [self.recovery_expr], ["q", "dq", "w", "y"], ["out"]
        )
        self._recover_fast = BufferedFunction(self.recover)

    def recovery(self, q, dq, w, y):
        """Packed :data:`RECOVERY` (16) from scaled ``y`` (symbolic or numeric).

        Parameters
        ----------
        q, dq, w : SX/MX (4,)
            Pose, velocity and demand.
        y : SX/MX (6,)
            Scaled tensions and pressure.

        Returns
        -------
        SX/MX (16,)
        """
        p = self.model.params
        H = self.model.structure_matrix(q)
        f0, df_dP = self.model.support_affine(q)
        T = y[:5] * p.f_mean
        P = y[5] * p.P_mean
        f_p = f0 + df_dP * P
        theta = self.model.winch_angles(q, dq, T)
        return ca.vertcat(T, theta, P, f_p, H @ ca.vertcat(T, f_p) - w)

    def cost_expr(self, y):
        """Symbolic objective ``1/2 sum w_i (y_i - 1)^2``."""
        d = y - 1.0
        return 0.5 * ca.sum1(ca.DM(self.weights) * d * d)

    def constraints_numeric(self, q, w) -> tuple[np.ndarray, np.ndarray]:
        """``(A (4x6), b (4,))`` as numpy arrays, evaluated in place.

        Parameters
        ----------
        q, w : array (4,)
            Pose and demand.

        Returns
        -------
        (ndarray (4, 6), ndarray (4,))
        """
        A_vec, b = self._constraints_fast(q, w)
        return A_vec.reshape(6, 4).T, b

    def recover_numeric(self, q, dq, w, y) -> np.ndarray:
        """Evaluate the packed :data:`RECOVERY` in place.

        Parameters
        ----------
        q, dq, w : array (4,)
            Pose, velocity and demand.
        y : array (6,)
            Scaled tensions and pressure.

        Returns
        -------
        ndarray (16,)
        """
        return self._recover_fast(q, dq, w, y)[0]

    def cost(self, y) -> float:
        """Objective ``1/2 sum w_i (y_i - 1)^2`` of scaled variables ``y`` (6,)."""
        return 0.5 * sum(wi * (yi - 1.0) ** 2 for wi, yi in zip(self._w_list, y.tolist()))

    def describe(self, y, residual, status: Status, tol: float) -> tuple[dict, str]:
        """Active bounds and a message in physical units.

        Parameters
        ----------
        y : ndarray (6,)
            Scaled solution.
        residual : ndarray (4,)
            ``H f - w``.
        status : Status
            Outcome of the solve.
        tol : float
            Distance (scaled) at which a bound counts as active.

        Returns
        -------
        (dict, str)
            Active bounds by actuator name, and the message.
        """
        active: dict[str, str] = {}
        yl = y.tolist()
        if status is Status.OPTIMAL and all(
            lo + tol < v < hi - tol for lo, v, hi in zip(self._lo_list, yl, self._hi_list)
        ):
            return active, "optimal: no bound active"
        parts = self._active_bounds(yl, tol, active)
        sat = ", ".join(parts) if parts else "no bound active"
        if status is Status.OPTIMAL:
            return active, f"optimal: {sat}"
        res = []
        for k in np.argsort(-np.abs(residual)):
            if abs(residual[k]) > 1e-6:
                res.append(
                    f"{abs(residual[k]):.3g} {self.model.wrench_units[k]} in "
                    f"{self.model.wrench_names[k]}"
                )
        resid = "; residual " + ", ".join(res) if res else ""
        return active, f"{status.value}: {sat}{resid}"

    def _active_bounds(self, yl, tol, active) -> list[str]:
        p = self.model.params
        names = self.model.actuator_names
        parts = []
        for i in range(6):
            if yl[i] <= self._lo_list[i] + tol:
                active[names[i]] = "lower"
            elif yl[i] >= self._hi_list[i] - tol:
                active[names[i]] = "upper"
            else:
                continue
            lower = active[names[i]] == "lower"
            if i < 5:
                bound, value = ("f_min", p.f_min) if lower else ("f_max", p.f_max)
                parts.append(f"{names[i]} at {bound} {value:g} N")
            else:
                bound, value = ("P_min", p.P_min) if lower else ("P_max", p.P_max)
                parts.append(f"support pressure at {bound} {value:g} Pa")
        return parts
