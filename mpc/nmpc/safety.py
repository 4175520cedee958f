"""The NMPC's inner loops: the safety filter of ``inner="plan"`` and the tension
cascade of ``inner="tension"``, each one ``casadi.Function`` built once."""

from __future__ import annotations

import casadi as ca

from cpppms_ocp.model import CpppmsModel

from .options import NMPCOptions

__all__ = ["inner_loop", "plan_filter", "pressure_guard"]

#: Rate of the pressure guard's approach to a bound (1/s).
GUARD_RATE = 500.0


def pressure_guard(model: CpppmsModel, x, U, margin: float):
    """Limit the valve voltage so the exact pressure rate keeps ``P`` in bounds.

    ``rate <= alpha (P_max - m - P)`` and ``rate >= alpha (P_min + m - P)`` with
    ``alpha`` = :data:`GUARD_RATE`; the rate (eq. 23-24) is piecewise linear in U
    (filling for U > 0, exhausting for U < 0).

    Parameters
    ----------
    model : CpppmsModel
        The model (pressure rate, bounds, U_max).
    x : SX (9,)
        Measured state.
    U : SX
        Voltage to limit (V).
    margin : float
        Pressure margin inside the bounds (Pa).

    Returns
    -------
    SX
        The limited voltage, within ``+-U_max`` (V).
    """
    p = model.params
    q, dq, P = x[:4], x[4:8], x[8]
    r0 = model.pressure_rate(q, dq, P, 0.0)
    fill = ca.fmax((model.pressure_rate(q, dq, P, p.U_max) - r0) / p.U_max, 1e-9)
    exhaust = ca.fmax((r0 - model.pressure_rate(q, dq, P, -p.U_max)) / p.U_max, 1e-9)

    def voltage_for(rate):  # the U at which the pressure rate equals `rate`
        return ca.if_else(rate >= r0, (rate - r0) / fill, (rate - r0) / exhaust)

    P_lo, P_hi = p.P_min + margin, p.P_max - margin
    U = ca.fmin(
        ca.fmax(U, voltage_for(GUARD_RATE * (P_lo - P))), voltage_for(GUARD_RATE * (P_hi - P))
    )
    return ca.fmin(ca.fmax(U, -p.U_max), p.U_max)


def plan_filter(model: CpppmsModel, options: NMPCOptions) -> ca.Function:
    """The safety filter of ``inner="plan"``, every control step.

    - Each pulley follows the plan, ``theta_plan`` at rate ``v``, unless the
      taut-law tension it gives at the measured state leaves
      [f_min + m, f_max - m]; then it gets the angle and rate of the inverse law
      for the nearest bound.
    - Look-ahead over the control interval ``delta`` (q moving at dq, the pulleys
      at their rate): each rate is corrected so the tension ends inside the bounds.
    - The valve gets the plan's voltage, limited by :func:`pressure_guard`.

    Parameters
    ----------
    model : CpppmsModel
        The model.
    options : NMPCOptions
        Tension and pressure margins.

    Returns
    -------
    casadi.Function
        ``nmpc_plan_filter(x, theta_plan, v, U_ff, delta, kappa) -> (theta, dtheta,
        U, T)``: the tensions are the cables' ``(1 + kappa)`` times the model's (the
        estimated stiffness error; 0: the model's).
    """
    m, p = model, model.params
    lo, hi = p.f_min + options.tension_margin, p.f_max - options.tension_margin
    x, theta_plan = ca.SX.sym("x", 9), ca.SX.sym("theta_plan", 5)
    v, U_ff, delta = ca.SX.sym("v", 5), ca.SX.sym("U_ff"), ca.SX.sym("delta")
    kappa = ca.SX.sym("kappa")
    stiff = 1 + ca.fmax(kappa, -0.5)
    q, dq = x[:4], x[4:8]
    T_plan = stiff * m.tensions_taut(q, dq, theta_plan)
    T = ca.fmin(ca.fmax(T_plan, lo), hi)
    clipped = T != T_plan
    theta = ca.if_else(clipped, m.winch_angles(q, dq, T / stiff), theta_plan)
    rate = ca.if_else(clipped, m.winch_rates(q, dq, T / stiff), v)
    q_end = q + delta * dq
    T_end = stiff * m.tensions_taut(q_end, dq, theta + delta * rate)
    dT_dtheta = stiff * ca.diag(ca.jacobian(m.tensions_taut(q_end, dq, theta_plan), theta_plan))
    T_end_ok = ca.fmin(ca.fmax(T_end, lo), hi)
    fix = ca.if_else(delta > 0, (T_end_ok - T_end) / (dT_dtheta * ca.fmax(delta, 1e-9)), 0)
    return ca.Function(
        "nmpc_plan_filter",
        [x, theta_plan, v, U_ff, delta, kappa],
        [theta, rate + fix, pressure_guard(m, x, U_ff, options.pressure_margin), T],
        ["x", "theta_plan", "v", "U_ff", "delta", "kappa"],
        ["theta", "dtheta", "U", "T"],
    )


def inner_loop(model: CpppmsModel, options: NMPCOptions) -> ca.Function:
    """The 1 ms cascade of ``inner="tension"``.

    - Pulley angles and rates of the inverse cable law for the tensions ``T``
      (already projected on [f_min, f_max]) at the measured state.
    - Valve voltage: the plan's ``U_ff`` plus the eq. 52 loop on the planned
      pressure ``P_plan``, then limited by :func:`pressure_guard`.

    Parameters
    ----------
    model : CpppmsModel
        The model.
    options : NMPCOptions
        The pressure margin.

    Returns
    -------
    casadi.Function
        ``nmpc_inner(x, T, U_ff, P_plan, kappa) -> (theta, dtheta, U)`` (the cables
        ``1 + kappa`` times as stiff as the model's).
    """
    m, p = model, model.params
    x, T = ca.SX.sym("x", 9), ca.SX.sym("T", 5)
    U_ff, P_plan, kappa = ca.SX.sym("U_ff"), ca.SX.sym("P_plan"), ca.SX.sym("kappa")
    q, dq, P = x[:4], x[4:8], x[8]
    stiff = 1 + ca.fmax(kappa, -0.5)
    theta = m.winch_angles(q, dq, T / stiff)
    dtheta = m.winch_rates(q, dq, T / stiff)
    e = P_plan - P
    U = U_ff + ca.if_else(e <= 0, p.k1 * e, p.k2 * e)
    U = pressure_guard(m, x, U, options.pressure_margin)
    return ca.Function(
        "nmpc_inner",
        [x, T, U_ff, P_plan, kappa],
        [theta, dtheta, U],
        ["x", "T", "U_ff", "P_plan", "kappa"],
        ["theta", "dtheta", "U"],
    )
