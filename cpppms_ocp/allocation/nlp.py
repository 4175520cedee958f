"""``method="nlp"``: IPOPT (``casadi.nlpsol``) in the pulley angles and the pressure
on the smoothed cable law, built once with (q, dq, w) as parameters, warm-started."""

from __future__ import annotations

import casadi as ca
import numpy as np

from .. import interrupts
from ..compiled import BufferedFunction
from ..results import acceptable_reason, acceptable_stop, converged
from .base import AllocationBackend, Attempt
from .problem import RECOVERY

__all__ = ["NLP_OUT", "NLPBackend"]

#: Packed output of the NLP's evaluation Function: the recovery and scaled y.
NLP_OUT = RECOVERY.extend([("y", 6)])


class NLPBackend(AllocationBackend):
    """The allocation NLP with IPOPT.

    Parameters
    ----------
    problem : AllocationProblem
        The problem.
    options : NLPOptions
        IPOPT tolerance, iteration limit and further options, warm start.
    """

    method = "nlp"

    def __init__(self, problem, options):
        super().__init__(problem, options)
        prob = problem
        model = prob.model
        p = model.params
        q, dq, w = prob.sym["q"], prob.sym["dq"], prob.sym["w"]
        z = ca.SX.sym("z", 6)  # z[:5]: tension-scaled pulley coordinates, z[5]: P / P_mean
        theta = model.winch_angles(q, dq, z[:5] * p.f_mean)  # affine in z
        T = model.tensions_smooth(q, dq, theta)
        P = z[5] * p.P_mean
        H = model.structure_matrix(q)
        # q is a parameter, so the muscle switch is a constant: the exact law is smooth
        f_p = model.support_force(q, P)
        y = ca.vertcat(T / p.f_mean, z[5])
        f = prob.cost_expr(y)
        par = ca.vertcat(q, dq, w)
        g = ca.vertcat(H @ ca.vertcat(T, f_p) - w, T)
        ipopt = {
            "tol": options.ipopt_tol,
            "max_iter": options.max_iter,
            "print_level": 0,
            "sb": "yes",
            "mu_strategy": "adaptive",
            "bound_relax_factor": 0.0,
            "constr_viol_tol": 1e-10,
            # no stop at IPOPT's looser "acceptable" tolerance: converged to tol or not
            "acceptable_iter": 0,
            **(options.ipopt_options or {}),
        }
        nlp_opts = {"ipopt": ipopt, "print_time": False, "error_on_fail": False}
        self._nlp = ca.nlpsol("alloc_nlp", "ipopt", {"x": z, "p": par, "f": f, "g": g}, nlp_opts)
        # report the exact inverse law for the optimal tensions (the smoothing is an
        # optimiser device: these angles give the tensions on the exact plant)
        theta_exact = model.winch_angles(q, dq, T)
        packed = ca.vertcat(T, theta_exact, P, f_p, H @ ca.vertcat(T, f_p) - w, y)
        self._nlp_out = BufferedFunction(ca.Function("alloc_nlp_out", [z, par], [packed]))
        # least violation in the same variables
        rho = 1e-6
        r = H @ ca.vertcat(T, f_p) - w
        f_lv = 0.5 * ca.dot(r, r) + rho * f
        self._nlp_lv = ca.nlpsol(
            "alloc_nlp_lv", "ipopt", {"x": z, "p": par, "f": f_lv, "g": T}, nlp_opts
        )
        self._z_lo = np.concatenate([0.5 * prob.y_lo[:5], prob.y_lo[5:]])
        self._z_hi = np.concatenate([1.5 * prob.y_hi[:5], prob.y_hi[5:]])
        self._T_lo, self._T_hi = np.full(5, p.f_min), np.full(5, p.f_max)

    def _unpack(self, sol, par) -> tuple[np.ndarray, np.ndarray]:
        out = self._nlp_out(np.array(sol["x"].full()).ravel(), par)[0]
        return out[: RECOVERY.size], out[NLP_OUT.y]

    def solve(self, q, dq, w) -> Attempt:
        """IPOPT, warm-started; the least-violation NLP if it fails."""
        par = np.concatenate([q, dq, w])
        zero = np.zeros(4)
        args = dict(
            p=par,
            lbx=self._z_lo,
            ubx=self._z_hi,
            lbg=np.concatenate([zero, self._T_lo]),
            ubg=np.concatenate([zero, self._T_hi]),
            x0=self.problem.y_ref,
        )
        if self.options.warm_start and self._warm is not None:
            args.update(self._warm)
        sol = interrupts.call(self._nlp, **args)  # Ctrl-C kept through IPOPT
        stats = self._nlp.stats()
        out, y = self._unpack(sol, par)
        iters = int(stats.get("iter_count", 0))
        if converged(stats):
            self._warm = {"x0": sol["x"], "lam_x0": sol["lam_x"], "lam_g0": sol["lam_g"]}
            return Attempt(out, y, iters, True, "")
        self._warm = None
        if acceptable_stop(stats):  # feasible but not converged: no least-violation solve
            detail = "ipopt: " + acceptable_reason(stats, "IPOPT", self.options.ipopt_tol)
            return Attempt(out, y, iters, False, detail)
        sol = interrupts.call(
            self._nlp_lv,
            p=par,
            lbx=self._z_lo,
            ubx=self._z_hi,
            lbg=self._T_lo,
            ubg=self._T_hi,
            x0=self.problem.y_ref,
        )
        stats_lv = self._nlp_lv.stats()
        out, y = self._unpack(sol, par)
        lv_ok = converged(stats_lv)
        detail = "infeasible" if lv_ok else f"ipopt: {stats.get('return_status', '')}"
        return Attempt(out, y, iters + int(stats_lv.get("iter_count", 0)), lv_ok, detail)
