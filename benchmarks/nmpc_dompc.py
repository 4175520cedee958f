"""The NMPC's OCP through do-mpc (a widely used peer), against the RTI, in one run.

do-mpc is a dev-only dependency: install it in a separate environment so it cannot
change the project's CasADi (it pins its own requirements)::

    python -m venv .venv-dompc && .venv-dompc/bin/pip install "casadi==3.8.2" do-mpc
    .venv-dompc/bin/pip install -e .
    .venv-dompc/bin/python benchmarks/nmpc_dompc.py [--horizon 20] [--samples 5] [--out FILE]

(Do not install comma-deps-acados into the project's environment: it replaces casadi
with a stripped copy.) The OCP is the same: do-mpc gets the NMPC's discrete
prediction map (linearly implicit trapezoidal, 10 ms), the same stage and terminal
costs, input bounds, and the tension and pressure bounds as soft nonlinear
constraints on the taut-cable law with the same margin, penalised linearly with the
NMPC's L1 weight (do-mpc's soft constraints have one slack per constraint and a linear
penalty); do-mpc's default IPOPT settings. Both solvers are timed on the same
states along the eq. 54 circle (the reference with the allocation's winch angles).
"""

from __future__ import annotations

import argparse
import time
import warnings

import casadi as ca
import numpy as np
from common import emit, machine_line, markdown_table

from cpppms_ocp import CpppmsModel
from cpppms_ocp.references import make_reference
from mpc.nmpc import NMPCController, sample_reference


def build_dompc(ctrl: NMPCController, ref):
    import do_mpc

    p, o, N, dt = ctrl.model.params, ctrl.options, ctrl.N, ctrl.dt
    model = do_mpc.model.Model("discrete", "SX")
    z = model.set_variable("_x", "z", shape=(14, 1))
    u = model.set_variable("_u", "u", shape=(6, 1))
    r = model.set_variable("_tvp", "ref", shape=(8, 1))
    model.set_rhs("z", ctrl.step_map(z, u))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = N
    mpc.settings.t_step = dt
    mpc.settings.store_full_solution = False
    mpc.settings.supress_ipopt_output()
    T_hat = ctrl.ocp.tension(z) / p.f_mean

    def track(weight):
        e_q = weight * ca.DM(o.w_q) * (z[:4] - r[:4])
        e_dq = weight * ca.DM(o.w_dq) * (z[4:8] - r[4:8])
        return ca.sumsqr(e_q) + ca.sumsqr(e_dq)

    reg = ca.sumsqr(o.w_tension * (T_hat - 1)) + (o.w_pressure * (z[8] - 1)) ** 2
    effort = ca.sumsqr(o.w_v * u[:5]) + (o["w_U"] * u[5] / p.U_max) ** 2
    mpc.set_objective(lterm=track(1.0) + reg + effort, mterm=track(o.w_terminal) + reg)
    mpc.set_rterm(u=np.array([o.w_dv**2] * 5 + [0.0]))
    mpc.bounds["lower", "_u", "u"] = np.array([-o.v_max] * 5 + [-p.U_max])
    mpc.bounds["upper", "_u", "u"] = np.array([o.v_max] * 5 + [p.U_max])
    pen = o["w_slack_l1"]
    f_lo = (p.f_min + o.tension_margin) / p.f_mean
    f_hi = (p.f_max - o.tension_margin) / p.f_mean
    mpc.set_nl_cons("T_low", f_lo - T_hat, ub=0, soft_constraint=True, penalty_term_cons=pen)
    mpc.set_nl_cons("T_high", T_hat - f_hi, ub=0, soft_constraint=True, penalty_term_cons=pen)
    mpc.set_nl_cons(
        "P_low", p.P_min / p.P_mean - z[8], ub=0, soft_constraint=True, penalty_term_cons=pen
    )
    mpc.set_nl_cons(
        "P_high", z[8] - p.P_max / p.P_mean, ub=0, soft_constraint=True, penalty_term_cons=pen
    )
    template = mpc.get_tvp_template()

    def tvp(t_now):
        qr, dqr, _ = sample_reference(ref, t_now + dt * np.arange(N + 1))
        for k in range(N + 1):
            template["_tvp", k, "ref"] = np.concatenate([qr[k], dqr[k]])
        return template

    mpc.set_tvp_fun(tvp)
    mpc.setup()
    return mpc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--samples", type=int, default=5)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", FutureWarning)  # do-mpc on casadi 3.8
    model = CpppmsModel()
    ref = make_reference("circle")
    rti = NMPCController(model, horizon=args.horizon, inner="none")
    mpc = build_dompc(rti, ref)
    times = rti.dt * np.arange(args.samples)
    t_rti, t_dompc = [], []
    for t in times:
        q, dq, ddq = (v[0] for v in sample_reference(ref, np.array([t])))
        tau = np.array(model.inverse_dynamics(q, dq, ddq).full()).ravel()
        res = rti.allocator.solve(q, dq, tau)
        x = np.concatenate([q, dq, [res.pressure]])
        z0 = np.concatenate([x, res.theta]) / rti.ocp.scale
        rti.set_winch_state(res.theta)
        rti.step(float(t), x, ref)
        t_rti.append(rti.stats[-1].solve_time)
        if t == times[0]:
            mpc.x0 = z0
            mpc.set_initial_guess()
        mpc.t0 = float(t)
        t0 = time.perf_counter()
        mpc.make_step(z0.reshape(-1, 1))
        t_dompc.append(time.perf_counter() - t0)
    a, b = np.median(t_rti) * 1e3, np.median(t_dompc) * 1e3
    rows = [
        ["RTI (HPIPM)", f"{a:.2f}", "1"],
        ["do-mpc (IPOPT, defaults)", f"{b:.0f}", f"{b / a:.0f}"],
    ]
    table = markdown_table(["solver", "median ms per sample", "ratio to RTI"], rows)
    emit(
        f"Same OCP, N = {args.horizon}, {args.samples} samples along eq. 54\n{machine_line()}\n\n"
        f"{table}",
        args.out,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
