"""Verification helpers of the NMPC: the prediction against an accurate integrator."""

from __future__ import annotations

import casadi as ca
import numpy as np

from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.references import make_reference

from .controller import NMPCController

__all__ = ["prediction_error"]


@checked_keywords
def prediction_error(
    model: CpppmsModel, substeps: int, *, samples: int = 5, seed: int = 3, dt: float = 0.01
) -> float:
    """Largest taut-law tension error (N) of one prediction stage against CVODES.

    Parameters
    ----------
    model : CpppmsModel
        The model.
    substeps : int
        W-method substeps per stage of the prediction under test.
    samples : int
        Number of random states and inputs.
    seed : int
        Seed of ``numpy.random.default_rng``.
    dt : float
        Stage length (s).

    Notes
    -----
    ``samples`` states near the nod reference (the allocation's winch angles) and
    random inputs (winch rates, valve voltage); CVODES integrates the same smoothed
    model with the winch angles ramped (rtol 1e-10), independently of the W-method
    of :class:`NMPCController`.
    """
    z, u = ca.SX.sym("z", 14), ca.SX.sym("u", 6)
    rhs = ca.vertcat(model.ode_smooth(z[:9], ca.vertcat(z[9:], u[5])), u[:5])
    exact = ca.integrator(
        "exact", "cvodes", {"x": z, "p": u, "ode": rhs}, 0.0, dt, {"abstol": 1e-12, "reltol": 1e-10}
    )
    ctrl = NMPCController(model, horizon=2, dt=dt, substeps=substeps, compile=False)
    nod = make_reference("nod", amplitude=0.2, period=4.0)
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(samples):
        noise = rng.normal(scale=0.05, size=(3, 4)) * [1, 1, 1, 0.1]
        q, dq, ddq = (v + e for v, e in zip(nod(rng.uniform(0, 4)), noise))
        tau = np.array(model.inverse_dynamics(q, dq, ddq).full()).ravel()
        res = ctrl.allocator.solve(q, dq, tau)
        x0 = np.concatenate([q, dq, [res.pressure], res.theta])
        u0 = np.r_[rng.normal(scale=0.5, size=5), rng.uniform(-2, 2)]
        xf = np.array(exact(x0=x0, p=u0)["xf"].full()).ravel()
        pred = np.array(ctrl.step_map(x0 / ctrl.ocp.scale, u0).full()).ravel() * ctrl.ocp.scale
        T_exact, T_pred = (
            np.array(model.tensions_taut(v[:4], v[4:8], v[9:]).full()).ravel() for v in (xf, pred)
        )
        worst = max(worst, float(np.max(np.abs(T_pred - T_exact))))
    return worst
