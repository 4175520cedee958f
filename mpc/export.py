"""C export of the controllers for the real-time loop (``cpppms codegen``).

:func:`export_controller` writes a self-contained C99 package into one folder
(:class:`cpppms_ocp.codegen.CPackage`):

``<prefix>_casadi.c/.h``
    CasADi-generated functions with deterministic names ``<prefix>_<role>``:
    ``controller_step``, ``allocator`` (realtime allocator), ``forward_dynamics``,
    ``structure_matrix``, ``cable_lengths``, ``plant_step`` (the flexible plant, RK4
    with the rate feed-forward, for the closed-loop demo), ``reference_fn`` (the
    eq. 54 circle, generated from the Python reference).
``<prefix>.h``, ``<prefix>.c``
    The API: plain functions with documented arguments and units, static work
    memory sized at generation time (no malloc anywhere), default gains.
``main.c``, ``demo.c``, ``bench.c``, ``Makefile``, ``README.md``
    CSV harness, closed loop in C, timing; ``make`` builds them with
    ``gcc -std=c99 -O2 -Wall -Wextra -Werror``.

The controller step is the same ``casadi.Function`` graph the Python controller
runs (:attr:`mpc.controllers.Controller.step_function`), wrapped with the fallbacks:
when the closed-form allocation finds no admissible solution, a code-generable
least-violation solve (:func:`~cpppms_ocp.allocation.least_violation_pdas`); when that
does not converge, the previous command is held. Status: 0 optimal, 1 infeasible
(least violation), 2 failed (previous command held). The NMPC's package is
:func:`mpc.nmpc.export.export_nmpc`.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca

from cpppms_ocp.allocation import RECOVERY, closed_form_qp_function, least_violation_pdas
from cpppms_ocp.codegen import (
    CFLAGS,
    TIMING_C,
    CPackage,
    check_prefix,
    dense_function,
    harness_c,
    makefile,
)
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.references import make_reference

from .controllers import STEP, PDController, SlidingModeController
from .ekf_c import (
    ekf_bench,
    ekf_declarations,
    ekf_definitions,
    ekf_functions,
    ekf_harness,
    ekf_state,
)
from .estimators import ExtendedKalmanFilter
from .plant import Plant

__all__ = ["CONTROLLERS", "export_controller"]

CONTROLLERS = ("smc", "pd", "nmpc")


def _step_with_fallback(model: CpppmsModel, controller, name: str) -> ca.Function:
    """``controller_step(x, q_r, dq_r, ddq_r, gains, prev, d) -> (cmd, status, w, P_r)``
    (``d`` the disturbance fed forward, :attr:`mpc.controllers.Controller.step_function`)."""
    p = model.params
    prob = controller.allocator.problem
    ng = len(controller.gain_names)
    xs, ws, gs = ca.SX.sym("x", 9), ca.SX.sym("w", 4), ca.SX.sym("g", ng)
    A, b = prob.linear_constraints(xs[:4], ws)
    y_lv, ok_lv = least_violation_pdas(A, b, prob, rho=1e-3, iterations=20)
    gains = {n: gs[i] for i, n in enumerate(controller.gain_names)}
    th, dth, U = controller.actuation_expr(
        xs[:4], xs[4:8], xs[8], y_lv[:5] * p.f_mean, y_lv[5] * p.P_mean, gains
    )
    lv = ca.Function(
        f"{name}_least_violation", [xs, ws, gs], [ca.vertcat(th, dth, U), y_lv[5] * p.P_mean, ok_lv]
    )
    # the fallback as its own Function, selected by a Switch: evaluated only when the
    # closed form finds no admissible allocation
    n_cmd = 11  # theta, dtheta, U
    outs, prevs = ca.SX.sym("out", STEP.size), ca.SX.sym("prev", n_cmd)
    xs2, gs2 = ca.SX.sym("x", 9), ca.SX.sym("g", ng)
    ok_branch = ca.Function(
        f"{name}_ok", [outs, prevs, xs2, gs2], [ca.vertcat(outs[0:n_cmd], outs[STEP.P_r], 0)]
    )
    cmd_lv, P_lv, conv = lv(xs2, outs[STEP.w], gs2)
    fb_branch = ca.Function(
        f"{name}_fallback",
        [outs, prevs, xs2, gs2],
        [ca.if_else(conv > 0.5, ca.vertcat(cmd_lv, P_lv, 1), ca.vertcat(prevs, outs[STEP.P_r], 2))],
    )
    select = ca.Function.if_else(f"{name}_select", ok_branch, fb_branch)
    x, q_r, dq_r, ddq_r = (
        ca.MX.sym(n, k) for n, k in (("x", 9), ("q_r", 4), ("dq_r", 4), ("ddq_r", 4))
    )
    g, prev, d = ca.MX.sym("gains", ng), ca.MX.sym("prev", n_cmd), ca.MX.sym("d", 5)
    out = controller.step_function(x, q_r, dq_r, ddq_r, g, d)
    res = select(out[STEP.found] > 0.5, out[: STEP.size], prev, x, g)
    return ca.Function(
        f"{name}_controller_step",
        [x, q_r, dq_r, ddq_r, g, prev, d],
        [res[0:n_cmd], res[n_cmd + 1], out[STEP.w], res[n_cmd]],
        ["x", "q_r", "dq_r", "ddq_r", "gains", "prev", "d"],
        ["cmd", "status", "w", "P_r"],
    )


def _allocate_fn(controller, name: str) -> ca.Function:
    prob = controller.allocator.problem
    q, dq, w = ca.SX.sym("q", 4), ca.SX.sym("dq", 4), ca.SX.sym("w", 4)
    A, b = prob.linear_constraints(q, w)
    y, found = ca.SX.sym("y", 6), ca.SX.sym("found")
    rec = ca.cse(ca.vertcat(prob.recovery(q, dq, w, y), found))
    pre = ca.Function(f"{name}_allocator_constraints", [q, w], [A, b])
    post = ca.Function(f"{name}_allocator_recovery", [q, dq, w, y, found], [rec])
    qp = closed_form_qp_function(
        prob.weights, prob.y_lo, prob.y_hi, controller.allocator.options.tol, f"{name}_qp"
    )
    qm, dqm, wm = ca.MX.sym("q", 4), ca.MX.sym("dq", 4), ca.MX.sym("w", 4)
    ym, fm = qp(*pre(qm, wm))
    out = post(qm, dqm, wm, ym, fm)
    return ca.Function(
        f"{name}_allocator",
        [qm, dqm, wm],
        [out[RECOVERY.T], out[RECOVERY.theta], out[RECOVERY.P], out[RECOVERY.size]],
        ["q", "dq", "w"],
        ["T", "theta", "P", "found"],
    )


@checked_keywords
def export_controller(
    controller: str = "smc",
    out: str | Path = "build/smc",
    *,
    model: CpppmsModel | None = None,
    options: dict | None = None,
    prefix: str | None = None,
    dt: float = 1e-3,
) -> list[str]:
    """Write the C package for ``controller`` into ``out``.

    Parameters
    ----------
    controller : {"smc", "pd", "nmpc"}
        Which controller.
    out : path
        Output folder (created; previous generated files are replaced).
    model : CpppmsModel, optional
        Default: the default parameters.
    options : dict, optional
        Controller options (as for :class:`mpc.SlidingModeController`,
        :class:`mpc.PDController`, :class:`mpc.NMPCController`).
    prefix : str, optional
        Name prefix of every C symbol; default ``cpppms_<controller>``.
    dt : float
        Control step of the demo and of the generated plant step (s).

    Returns
    -------
    list of str
        The files written.
    """
    if controller not in CONTROLLERS:
        raise OptionError(
            f"controller = {controller!r} is not valid; valid: {', '.join(CONTROLLERS)}"
        )
    if controller == "nmpc":
        from .nmpc.export import export_nmpc

        return export_nmpc(out, model=model, options=options, prefix=prefix, dt=dt)
    model = model or CpppmsModel()
    cls = SlidingModeController if controller == "smc" else PDController
    ctrl = cls(model, **{**(options or {}), "compile": False})
    name = check_prefix(prefix or f"cpppms_{controller}")
    plant = Plant(model, substep=2.5e-4, compile=False)
    reference = make_reference("circle", h1=model.params.h1_nominal)
    ekf = ExtendedKalmanFilter(model, dt=dt, compile=False)
    pkg = CPackage(
        name,
        {
            "controller_step": _step_with_fallback(model, ctrl, name),
            **ekf_functions(ekf),
            "allocator": _allocate_fn(ctrl, name),
            "forward_dynamics": model.forward_dynamics,
            "structure_matrix": dense_function(model.structure_matrix),
            "cable_lengths": model.cable_lengths,
            "plant_step": plant.step_function(plant.substeps(dt), "feedforward"),
            "reference_fn": dense_function(reference.function),
        },
        casadi_int="long long int",
    )
    texts = {
        f"{name}.h": _api_header(pkg, controller, ctrl, dt, reference.description),
        f"{name}.c": _api_source(pkg, ctrl, ekf, dt),
        "main.c": _harness(name),
        "ekf_main.c": ekf_harness(name),
        "demo.c": _demo(name, dt),
        "bench.c": _bench(name, model),
        "Makefile": makefile(name, programs=(("ekf_harness", "ekf_main"),)),
        "README.md": _readme(name, controller, ctrl, dt),
    }
    return pkg.write(out, texts)


# ----------------------------------------------------------------------------- C text
def _api_header(pkg: CPackage, controller: str, ctrl, dt: float, ref_doc: str) -> str:
    name = pkg.name
    o = ctrl.options
    of_note = (
        f", the disturbance low-passed (tau {o.disturbance_filter!r} s) and fed forward"
        if o.offset_free
        else " (the disturbance is not fed forward: offset_free is off)"
    )
    gain_doc = "\n".join(f" *   gains[{i}] = {n}" for i, n in enumerate(ctrl.gain_names))
    N = name.upper()
    return f"""/* {name}.h: real-time {controller.upper()} controller of the CPPPMS (generated by
 * cpppms-ocp; do not edit). C99, static memory, no malloc. All arrays are double.
 *
 * State x[9] = [alpha, beta, gamma (rad), h1 (m), dalpha, dbeta, dgamma (rad/s),
 *               dh1 (m/s), P (Pa, absolute muscle pressure)].
 * Command cmd[11] = [theta_1..5 (rad, pulley angles), dtheta_1..5 (rad/s, their
 *               feed-forward rates: apply theta + dtheta * (t - t_k) between steps),
 *               U_p (V, valve voltage, saturated at +-U_max)].
 */
#ifndef {N}_H
#define {N}_H

#ifdef __cplusplus
extern "C" {{
#endif

#define {N}_N_GAINS {len(ctrl.gain_names)}
#define {N}_DT {dt!r}

enum {N.lower()}_status {{
  {N}_OPTIMAL = 0,     /* allocation met the demand within all bounds */
  {N}_INFEASIBLE = 1,  /* demand beyond the actuators: least-violation command */
  {N}_HELD = 2         /* least violation did not converge: previous command held */
}};

/* One control step.
 *   x[9]      measured state (see above)
 *   q_r[4]    reference pose (rad, rad, rad, m)
 *   dq_r[4]   reference rates (rad/s, m/s)
 *   ddq_r[4]  reference accelerations (rad/s^2, m/s^2)
 *   prev[11]  previous command (held if the allocation fails)
 *   cmd[11]   output command (see above)
 *   w[4]      output: demanded generalized force (N m, N m, N m, N), may be NULL
 *   P_r       output: allocated pressure reference (Pa), may be NULL
 * Returns the status (enum above), or -1 if the generated code reported an error. */
int {name}_step(const double x[9], const double q_r[4], const double dq_r[4],
                const double ddq_r[4], const double prev[11], double cmd[11],
                double w[4], double *P_r);

{ekf_declarations(name, dt)}
/* The loop from raw measurements: {name}_ekf_update, then {name}_step on the
 * estimate{of_note}. Arguments as above; returns the step's status, or -1/3 from
 * the estimator. */
int {name}_step_measured(const double theta[5], const double dtheta[5], double U,
                         const double y[13], const double q_r[4], const double dq_r[4],
                         const double ddq_r[4], const double prev[11], double cmd[11],
                         double w[4], double *P_r);

/* Realtime allocator (exact closed form): tensions T[5] (N), pulley angles theta[5]
 * (rad) and pressure *P (Pa) for the demand w[4] at pose q[4], rate dq[4].
 * Returns 1 if an admissible allocation exists, 0 if not. */
int {name}_allocate(const double q[4], const double dq[4], const double w[4],
                    double T[5], double theta[5], double *P);

{pkg.plant_declaration(dt)}
{pkg.reference_declaration(ref_doc)}

/* Model functions (the same CasADi graph as the Python model).
 *   forward dynamics: ddq[4] (rad/s^2, m/s^2) from q[4], dq[4] and the generalized
 *     force tau[4] (N m, N m, N m, N): M(q) ddq + c(q, dq) + g(q) = tau
 *   structure matrix: H[24], the 4x6 matrix H(q) column-major (columns: cables 1-5,
 *     support), so that H f = generalized force for f = [T_1..T_5, f_p] (N)
 *   cable lengths: S[5] (m) at pose q[4]
 * Each returns 0 on success. */
int {name}_forward_dynamics_eval(const double q[4], const double dq[4], const double tau[4],
                                 double ddq[4]);
int {name}_structure_matrix_eval(const double q[4], double H[24]);
int {name}_cable_lengths_eval(const double q[4], double S[5]);

/* Gains of the step (defaults: the Python controller's):
{gain_doc}
 */
void {name}_set_gains(const double gains[{N}_N_GAINS]);
void {name}_get_gains(double gains[{N}_N_GAINS]);

#ifdef __cplusplus
}}
#endif
#endif
"""


def _api_source(pkg: CPackage, ctrl, ekf: ExtendedKalmanFilter, dt: float) -> str:
    name = pkg.name
    N = name.upper()
    gains = ctrl.gain_vector()
    o = ctrl.options
    feed = "1" if o.offset_free else "0"
    return f"""/* {name}.c: API over the generated functions (generated; do not edit). */
#include "{name}.h"
#include "{name}_casadi.h"
#include <math.h>
#include <stddef.h>
#include <string.h>

static double gains_[{N}_N_GAINS] = {{{", ".join(repr(float(v)) for v in gains)}}};
static const double zero5_[5] = {{0.0, 0.0, 0.0, 0.0, 0.0}};
{ekf_state(ekf, dt, o.disturbance_filter)}/* whether the disturbance is fed forward */
static const int feed_ = {feed};

{pkg.buffers()}{ekf_definitions(name)}void {name}_set_gains(const double gains[{N}_N_GAINS]) {{
  for (int i = 0; i < {N}_N_GAINS; ++i) gains_[i] = gains[i];
}}

void {name}_get_gains(double gains[{N}_N_GAINS]) {{
  for (int i = 0; i < {N}_N_GAINS; ++i) gains[i] = gains_[i];
}}

/* the generated step with the disturbance d[5] fed forward */
static int run_step_(const double x[9], const double q_r[4], const double dq_r[4],
                     const double ddq_r[4], const double prev[11], const double d[5],
                     double cmd[11], double w[4], double *P_r) {{
  double status = 2.0, w_buf[4], p_buf;
  arg_controller_step[0] = x; arg_controller_step[1] = q_r; arg_controller_step[2] = dq_r;
  arg_controller_step[3] = ddq_r; arg_controller_step[4] = gains_; arg_controller_step[5] = prev;
  arg_controller_step[6] = d;
  res_controller_step[0] = cmd; res_controller_step[1] = &status;
  res_controller_step[2] = w ? w : w_buf; res_controller_step[3] = P_r ? P_r : &p_buf;
  if ({name}_controller_step(arg_controller_step, res_controller_step, iw_controller_step,
                             w_controller_step, 0)) return -1;
  return (int)(status + 0.5);
}}

int {name}_step(const double x[9], const double q_r[4], const double dq_r[4],
                const double ddq_r[4], const double prev[11], double cmd[11],
                double w[4], double *P_r) {{
  return run_step_(x, q_r, dq_r, ddq_r, prev, zero5_, cmd, w, P_r);
}}

int {name}_step_measured(const double theta[5], const double dtheta[5], double U,
                         const double y[13], const double q_r[4], const double dq_r[4],
                         const double ddq_r[4], const double prev[11], double cmd[11],
                         double w[4], double *P_r) {{
  double x_hat[9], d[5];
  int code = {name}_ekf_update(theta, dtheta, U, y, x_hat, d);
  if (code) return code < 0 ? -1 : 3;
  lowpass_(feed_ ? d : NULL);
  return run_step_(x_hat, q_r, dq_r, ddq_r, prev, d_filt_, cmd, w, P_r);
}}

int {name}_allocate(const double q[4], const double dq[4], const double w[4],
                    double T[5], double theta[5], double *P) {{
  double found = 0.0;
  arg_allocator[0] = q; arg_allocator[1] = dq; arg_allocator[2] = w;
  res_allocator[0] = T; res_allocator[1] = theta; res_allocator[2] = P; res_allocator[3] = &found;
  if ({name}_allocator(arg_allocator, res_allocator, iw_allocator, w_allocator, 0)) return -1;
  return found > 0.5;
}}

int {name}_forward_dynamics_eval(const double q[4], const double dq[4], const double tau[4],
                                 double ddq[4]) {{
{pkg.call("forward_dynamics", ["q", "dq", "tau"], ["ddq"])}
}}

int {name}_structure_matrix_eval(const double q[4], double H[24]) {{
{pkg.call("structure_matrix", ["q"], ["H"])}
}}

int {name}_cable_lengths_eval(const double q[4], double S[5]) {{
{pkg.call("cable_lengths", ["q"], ["S"])}
}}

{pkg.plant_api()}
{pkg.reference_api()}"""


def _harness(name: str) -> str:
    body = f"""    double cmd[11], w[4], P_r;
    int status = {name}_step(v + 1, v + 10, v + 14, v + 18, prev, cmd, w, &P_r);
    if (status < 0) {{ fprintf(stderr, "row %ld: evaluation error\\n", rows + 1); return 1; }}
    fprintf(out, "%.17g", v[0]);
    for (int i = 0; i < 11; ++i) fprintf(out, ",%.17g", cmd[i]);
    fprintf(out, ",%d", status);
    for (int i = 0; i < 4; ++i) fprintf(out, ",%.17g", w[i]);
    fprintf(out, ",%.17g\\n", P_r);
    memcpy(prev, cmd, sizeof prev);"""
    title = (
        " * in.csv:  header line, then rows t, x[9], q_r[4], dq_r[4], ddq_r[4]   (22 columns)\n"
        " * out.csv: t, theta[5], dtheta[5], U, status, w[4], P_r                (18 columns)"
    )
    return harness_c(
        name,
        title,
        "22",
        "t,theta1,theta2,theta3,theta4,theta5,dtheta1,dtheta2,dtheta3,dtheta4,dtheta5,"
        "U,status,w1,w2,w3,w4,P_r",
        body,
        defines="static double prev[11];",
    )


def _demo(name: str, dt: float) -> str:
    return f"""/* demo.c: closed loop in C (generated by cpppms-ocp): the controller step on the
 * generated flexible plant, tracking the package's reference for 10 s without uncertainty. */
#include <math.h>
#include <stdio.h>
#include "{name}.h"

int main(void) {{
  const double dt = {dt!r};
  const long steps = (long)(10.0 / dt + 0.5);
  double q_r[4], dq_r[4], ddq_r[4], x[9], x_next[9], cmd[11] = {{0}}, prev[11] = {{0}}, P_r;
  const double r[2] = {{0.0, 0.0}};
  {name}_reference(0.0, q_r, dq_r, ddq_r);
  for (int i = 0; i < 4; ++i) {{ x[i] = q_r[i]; x[4 + i] = dq_r[i]; }}
  x[8] = 3e5;
  {name}_step(x, q_r, dq_r, ddq_r, prev, cmd, NULL, &P_r);
  x[8] = P_r;
  double e_ang = 0.0, e_len = 0.0;
  int failures = 0;
  for (long k = 0; k < steps; ++k) {{
    {name}_reference(k * dt, q_r, dq_r, ddq_r);
    int status = {name}_step(x, q_r, dq_r, ddq_r, prev, cmd, NULL, NULL);
    if (status != 0) ++failures;
    for (int i = 0; i < 11; ++i) prev[i] = cmd[i];
    if ({name}_plant(x, cmd, r, x_next)) {{ fprintf(stderr, "plant error\\n"); return 1; }}
    for (int i = 0; i < 9; ++i) x[i] = x_next[i];
    for (int i = 0; i < 3; ++i) if (fabs(x[i] - q_r[i]) > e_ang) e_ang = fabs(x[i] - q_r[i]);
    if (fabs(x[3] - q_r[3]) > e_len) e_len = fabs(x[3] - q_r[3]);
    if (!(fabs(x[1]) < 1.5)) {{ printf("diverged at t = %.3f s\\n", k * dt); return 1; }}
  }}
  printf("closed loop in C, %ld steps of %g s: max angle error %.3e rad, max length error "
         "%.3e m, non-optimal allocations %d\\n", steps, dt, e_ang, e_len, failures);
  return 0;
}}
"""


def _bench(name: str, model: CpppmsModel) -> str:
    return f"""/* bench.c: time the step, the allocator and the EKF in C (generated by cpppms-ocp).
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "{name}.h"

{TIMING_C}
int main(int argc, char **argv) {{
  long n = argc > 1 ? atol(argv[1]) : 200000;
  /* a tracking state: 1 mrad and 1 mrad/s off the reference */
  double x[9] = {{0.001, 0.211, -0.109, 0.4005, 0.001, 0.051, 0.011, 0.0, 3.0e5}};
  double q_r[4] = {{0.0, 0.21, -0.11, 0.4}}, dq_r[4] = {{0.0, 0.05, 0.01, 0.0}};
  double ddq_r[4] = {{0.0, -0.1, 0.2, 0.0}}, prev[11] = {{0}}, cmd[11];
  double T[5], theta[5], P, w[4] = {{0.1, -0.3, 0.2, 19.62}}, sink = 0.0;
  int status = {name}_step(x, q_r, dq_r, ddq_r, prev, cmd, NULL, NULL);
  double t0 = now();
  for (long i = 0; i < n; ++i) {{
    x[0] = 0.001 + 1e-9 * (i & 7);
    {name}_step(x, q_r, dq_r, ddq_r, prev, cmd, NULL, NULL);
    sink += cmd[0];
  }}
  double t_step = (now() - t0) / n;
  t0 = now();
  for (long i = 0; i < n; ++i) {{
    w[0] = 1e-9 * (i & 7);
    {name}_allocate(x, x + 4, w, T, theta, &P);
    sink += T[0];
  }}
  double t_alloc = (now() - t0) / n;
{ekf_bench(name, model, "n / 10 + 1")}
  printf("step_us %.4f\\nallocate_us %.4f\\nekf_update_us %.4f\\ncalls %ld\\n"
         "step_status %d\\nekf_status %d\\nsink %g\\n",
         1e6 * t_step, 1e6 * t_alloc, 1e6 * t_ekf, n, status, ekf_status, sink);
  return 0;
}}
"""


def _readme(name: str, controller: str, ctrl, dt: float) -> str:
    return f"""# {name}: generated C controller

Generated by `cpppms codegen --controller {controller}`. Build with `make` (C99,
`{CFLAGS}`), then:

- `./harness in.csv out.csv`: run the step on recorded states and references.
- `./demo`: closed loop on the generated flexible plant (eq. 54 circle, 10 s).
- `./bench [calls]`: time the step and the allocator.

To put it in a loop, add `{name}.c` and `{name}_casadi.c` to your build and call
`{name}_step` every {dt} s. Between steps, apply `theta + dtheta * (t - t_k)` to the
winches and hold `U_p`. The header `{name}.h` documents every argument and its unit.
Gains: `{name}_set_gains` ({", ".join(ctrl.gain_names)}).
"""
