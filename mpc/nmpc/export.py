"""C export of the NMPC's real-time iteration (``cpppms codegen --controller nmpc``).

:func:`export_nmpc` writes one folder:

``<prefix>_casadi.c/.h``
    CasADi-generated functions: ``<prefix>_stage`` and ``<prefix>_terminal`` (one
    stage's QP data in HPIPM's layout), ``<prefix>_plan_filter`` (the safety
    filter of ``inner="plan"``), ``<prefix>_plant_step`` (the flexible plant over one
    control step, for the demo), ``<prefix>_tensions`` (exact cable law) and the
    EKF's ``<prefix>_ekf_step`` and ``<prefix>_ekf_disturbance``
    (:class:`~mpc.estimators.ExtendedKalmanFilter`, the rig's sensors).
``<prefix>_rti.c/.h``
    The RTI step on HPIPM's OCP QP (:mod:`mpc.nmpc.native`), the same source the
    Python controller compiles.
``<prefix>.h``, ``<prefix>.c``
    The API: ``<prefix>_reset``, ``<prefix>_sample`` (one 10 ms sample: shift the
    plan, one RTI step), ``<prefix>_filter`` (every control step), the EKF
    (``<prefix>_ekf_reset``, ``<prefix>_ekf_update``), the loop as the Python
    controller runs it (``<prefix>_loop_reset``, ``<prefix>_loop_step`` on a state,
    ``<prefix>_step_measured`` from raw measurements: the EKF, its disturbance
    low-passed into the prediction when ``offset_free``), the plant.
``main.c``, ``loop_main.c``, ``ekf_main.c``, ``demo.c``, ``bench.c``, ``Makefile``, ``README.md``
    CSV harnesses (samples, the loop from raw measurements, the EKF), closed loop in
    C, timing; ``make`` builds them with
    ``gcc -std=c99 -O2 -Wall -Wextra -Werror`` against HPIPM and BLASFEO.
``lib/``, ``include/``
    The HPIPM and BLASFEO that CasADi ships, copied into the package
    (:func:`cpppms_ocp.codegen.bundle_hpipm`): the package builds and runs wherever
    it is copied (rpath ``$ORIGIN/lib``); ``make HPIPM_DIR=/path`` links another
    build.

The API's memory is static; HPIPM's memory and workspace are allocated once, at the
first ``<prefix>_reset`` (``<prefix>_rti_create``), and no call allocates after it.
"""

from __future__ import annotations

from pathlib import Path

from cpppms_ocp.codegen import (
    CFLAGS,
    TIMING_C,
    CPackage,
    bundle_hpipm,
    c_array,
    dense_function,
    harness_c,
    makefile,
)
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.references import make_reference

from ..ekf_c import (
    ekf_bench,
    ekf_declarations,
    ekf_definitions,
    ekf_functions,
    ekf_harness,
    ekf_state,
)
from ..estimators import ExtendedKalmanFilter
from ..plant import Plant
from .controller import NMPCController
from .native import rti_header, rti_source

__all__ = ["export_nmpc"]


@checked_keywords
def export_nmpc(
    out: str | Path = "build/nmpc",
    *,
    model: CpppmsModel | None = None,
    options: dict | None = None,
    prefix: str | None = None,
    dt: float = 1e-3,
) -> list[str]:
    """Write the C package of the NMPC's RTI into ``out``.

    Parameters
    ----------
    out : path
        Output folder (created; previous generated files are replaced).
    model : CpppmsModel, optional
        Default: the default parameters.
    options : dict, optional
        :class:`~mpc.nmpc.NMPCController` options (horizon, dt, weights, ...). The
        export fixes ``mode="rti"``, ``qp_solver="hpipm"`` and the state-held first
        plan (``initial_guess="state"``). With ``offset_free`` the samples predict
        with the disturbance of ``<prefix>_set_disturbance`` (or of the EKF, in
        ``<prefix>_step_measured``).
    prefix : str, optional
        Name prefix of every C symbol; default ``cpppms_nmpc``.
    dt : float
        Control step of the safety filter and of the demo's plant step (s).

    Returns
    -------
    list of str
        The files written.
    """
    options = dict(options or {})
    for key, fixed in (("mode", "rti"), ("qp_solver", "hpipm")):
        if options.get(key, fixed) != fixed:
            raise OptionError(f"the NMPC C export needs {key} = {fixed!r}, got {options[key]!r}")
    model = model or CpppmsModel()
    name = prefix or "cpppms_nmpc"
    ctrl = NMPCController(
        model, **{**options, "compile": False, "initial_guess": "state", "inner": "none"}
    )
    if abs(round(ctrl.dt / dt) * dt - ctrl.dt) > 1e-12:
        raise OptionError(f"the NMPC's dt = {ctrl.dt} s must be a whole multiple of dt = {dt} s")
    plant = Plant(model, substep=2.5e-4, compile=False)
    reference = make_reference("circle", h1=model.params.h1_nominal)
    ocp = ctrl.ocp
    ekf = ExtendedKalmanFilter(model, dt=dt, compile=False)
    pkg = CPackage(
        name,
        {
            "stage": ocp.stage_hpipm,
            "terminal": ocp.terminal_hpipm,
            "report": ocp.report_fn,
            "plan_filter": ctrl.plan_filter,
            "plant_step": plant.step_function(plant.substeps(dt), "feedforward"),
            "tensions_fn": model.tensions,
            "winch_angles_fn": model.winch_angles,
            "reference_fn": dense_function(reference.function),
            **ekf_functions(ekf),
        },
    )
    dims = {
        "N": ocp.N,
        "NX": ocp.nx,
        "NST": ocp.nstage,
        "NW": ocp.nw,
        "NG": len(ocp.lbg),
        "NPAR": ocp.n_par,
        "NREF": 8 * (ocp.N + 1),
        "SAMPLE_EVERY": round(ctrl.dt / dt),
    }
    texts = {
        f"{name}_rti.h": rti_header(name, ocp),
        f"{name}_rti.c": rti_source(name, ocp, ctrl.options, pkg.sizes, (f"{name}_casadi.h",)),
        f"{name}.h": _header(pkg, dims, ctrl, dt, reference.description),
        f"{name}.c": _source(pkg, dims, ctrl, ekf, dt),
        "main.c": _harness(name),
        "loop_main.c": _loop_harness(name),
        "ekf_main.c": ekf_harness(name),
        "demo.c": _demo(name, ctrl, dt),
        "bench.c": _bench(name, model),
        "Makefile": makefile(
            name,
            hpipm=True,
            objects=(f"{name}_rti",),
            programs=(("loop_harness", "loop_main"), ("ekf_harness", "ekf_main")),
        ),
        "README.md": _readme(name, ctrl, dt),
    }
    return pkg.write(out, texts) + bundle_hpipm(out)


# ----------------------------------------------------------------------------- C text
def _header(pkg: CPackage, dims: dict, ctrl: NMPCController, dt: float, ref_doc: str) -> str:
    name = pkg.name
    N = name.upper()
    o = ctrl.options
    of_note = (
        f", low-passed (tau {o.disturbance_filter!r} s) at every call"
        if o.offset_free
        else " (offset_free is off: the OCP has no disturbance and d is ignored)"
    )
    ignored = "" if o.offset_free else " (offset_free is off: ignored)"
    defines = "\n".join(f"#define {N}_{k} {v}" for k, v in dims.items())
    return f"""/* {name}.h: real-time iteration NMPC of the CPPPMS (generated by cpppms-ocp; do
 * not edit). C99. The API's memory is static; HPIPM's is allocated once, at the first
 * reset, and no call allocates after it.
 *
 * State x[9] = [alpha, beta, gamma (rad), h1 (m), dalpha, dbeta, dgamma (rad/s),
 *               dh1 (m/s), P (Pa, absolute muscle pressure)].
 * Plan plan[11] = [theta_k[5] (rad, pulley angles at the sample), v_k[5] (rad/s, their
 *               planned rates), U_k (V, valve voltage)].
 * Command cmd[11] = [theta[5] (rad), dtheta[5] (rad/s), U_p (V)].
 * Reference ref[{N}_NREF]: for stages k = 0..N (times t_k + k * {N}_DT_SAMPLE),
 *               [q_r[4] (rad, rad, rad, m), dq_r[4] (rad/s, m/s)], stage after stage.
 */
#ifndef {N}_H
#define {N}_H

#ifdef __cplusplus
extern "C" {{
#endif

{defines}
#define {N}_DT_SAMPLE {ctrl.dt!r}
#define {N}_DT_CONTROL {dt!r}

/* QP status of a sample: HPIPM's return code */
enum {N.lower()}_status {{
  {N}_OPTIMAL = 0,   /* the QP converged */
  {N}_MAX_ITER = 1,  /* the QP stopped at its iteration limit: the step is still used */
  {N}_MIN_STEP = 2,  /* the QP's step length fell below its minimum: still used */
  {N}_NAN = 3,       /* the QP produced NaN: the plan is kept, the command held */
  {N}_ESTIMATE = 4   /* the EKF's estimate is not finite: no command */
}};

/* Forget the plan; theta[5] are the winch angles now (rad). The first call creates
 * the QP solver's memory. Returns 0, or -1 when that memory cannot be allocated. */
int {name}_reset(const double theta[5]);

/* Set the winch angles the next sample starts from (rad): the angles commanded at
 * that instant (by {name}_filter), if they differ from the plan's. */
void {name}_set_winch(const double theta[5]);

/* One NMPC sample: shift the plan (or hold the state over the horizon for the first
 * sample), one Gauss-Newton QP, the new plan. x[9] measured, ref as above.
 * Writes plan[11]; *iterations (may be NULL) gets the QP's iteration count.
 * Returns the status (enum above), or -1 if the generated code reported an error or
 * no reset created the solver. */
int {name}_sample(const double x[9], const double ref[{N}_NREF], double plan[11],
                  int *iterations);

/* Every control step: the plan's winch trajectory theta_k + v_k * t_since and valve
 * voltage through the safety filter (tensions kept in [f_min + m, f_max - m] at the
 * measured state and at the end of the control interval delta (s); the pressure rate
 * limited to keep P in [P_min, P_max]). Writes cmd[11] and T[5] (N, the taut-law
 * tensions commanded; may be NULL). Returns 0, or non-zero on an evaluation error. */
int {name}_filter(const double x[9], const double plan[11], double t_since, double delta,
                  double cmd[11], double T[5]);

/* The disturbance d[5] (N m, N m, N m, N; N: the d of CpppmsModel.ode_disturbed)
 * the next samples predict with, held over the horizon{ignored}. Zero after a
 * reset. */
void {name}_set_disturbance(const double d[5]);

{ekf_declarations(name, dt)}

/* The loop as the Python controller runs it (inner = "plan"), one call per control
 * step of {N}_DT_CONTROL s:
 *   loop_reset: {name}_reset(theta0) (winch angles now, rad) and
 *     {name}_ekf_reset(x0); the next call is the loop's first step.
 *   loop_step: one control step on the state x[9]. Every {N}_SAMPLE_EVERY calls,
 *     the first included: the winch angles the running plan commands now to
 *     {name}_set_winch, then one {name}_sample with ref (read only then). At every
 *     call: {name}_filter on x with the control interval since the last call
 *     (none at the first). d[5] (may be NULL: zero) is the disturbance estimate,
 *     given to the samples{of_note}.
 *     Writes cmd[11] and T[5] (as {name}_filter; T may be NULL).
 *   step_measured: {name}_ekf_update with the command cmd_prev[11] applied over the
 *     last step and the measurement y[13] at its end, then loop_step on the
 *     estimate and its disturbance; x_hat[9] (may be NULL) gets the estimate.
 * Return the status of the plan in use (enum above), -1 on an evaluation error or
 * when no reset created the solver, {N}_ESTIMATE from step_measured when the
 * estimate is not finite. On -1, {N}_ESTIMATE, or {N}_NAN before any sample gave a
 * plan, cmd is not written: hold the winches and the valve. */
int {name}_loop_reset(const double x0[9], const double theta0[5]);
int {name}_loop_step(const double x[9], const double d[5], const double ref[{N}_NREF],
                     double cmd[11], double T[5]);
int {name}_step_measured(const double cmd_prev[11], const double y[13],
                         const double ref[{N}_NREF], double cmd[11], double T[5],
                         double x_hat[9]);

{pkg.plant_declaration(dt)}
{pkg.reference_declaration(ref_doc)}

/* Exact cable tensions T[5] (N) of the plant at x[9] with pulley angles theta[5]. */
int {name}_tensions(const double x[9], const double theta[5], double T[5]);

/* Inverse cable law: pulley angles theta[5] (rad) that give the tensions T[5] (N) at
 * x[9] (a starting winch state). */
int {name}_winch_angles(const double x[9], const double T[5], double theta[5]);

#ifdef __cplusplus
}}
#endif
#endif
"""


def _source(
    pkg: CPackage, dims: dict, ctrl: NMPCController, ekf: ExtendedKalmanFilter, dt: float
) -> str:
    filter_call = pkg.call(
        "plan_filter",
        ["x", "theta_plan", "plan + 5", "plan + 10", "&delta"],
        ["cmd", "cmd + 5", "cmd + 10", "T ? T : T_buf"],
    )
    name, ocp = pkg.name, ctrl.ocp
    N = name.upper()
    nx, nst, nw = dims["NX"], dims["NST"], dims["NW"]
    nref = ocp.nref
    if nref == 8:
        fill_ref = f"  memcpy(par_ + {nx}, ref, {N}_NREF * sizeof(double));\n"
    else:  # offset-free: each stage's reference block is [q_r, dq_r, d]
        fill_ref = (
            f"  for (int k = 0; k <= {N}_N; ++k) {{\n"
            f"    memcpy(par_ + {nx} + {nref} * k, ref + 8 * k, 8 * sizeof(double));\n"
            f"    memcpy(par_ + {nx} + {nref} * k + 8, d_, sizeof d_);\n  }}\n"
        )
    parts = [
        f"/* {name}.c: API over the generated functions (generated; do not edit). */\n"
        f'#include "{name}.h"\n#include "{name}_casadi.h"\n#include "{name}_rti.h"\n'
        f"#include <math.h>\n#include <stddef.h>\n#include <string.h>\n\n"
        f"static const double scale_[{nx}] = {c_array(ocp.scale)};\n"
        f"static double w_[{nw}], w_new_[{nw}];\n"
        f"static double par_[{N}_NPAR], theta_[5], u_prev_[6];\n"
        f"static double d_[5]; /* the disturbance the samples predict with */\n"
        f"static int have_plan_ = 0;\n"
        f"/* the loop: calls since its reset, that of the plan in use, the plan, its status */\n"
        f"static long k_loop_ = 0, k_plan_ = 0;\n"
        f"static double plan_[11];\n"
        f"static int plan_status_ = 0, plan_valid_ = 0;\n"
        + ekf_state(ekf, dt, ctrl.options.disturbance_filter)
        + "\n"
        f"static {name}_rti *rti_ = NULL; /* HPIPM's memory, created once */\n\n"
    ]
    parts.append(pkg.buffers(exclude=("stage", "terminal", "report")))
    parts.append(ekf_definitions(name))
    parts.append(f"""int {name}_reset(const double theta[5]) {{
  have_plan_ = 0;
  memcpy(theta_, theta, sizeof theta_);
  memset(u_prev_, 0, sizeof u_prev_);
  memset(d_, 0, sizeof d_);
  if (!rti_) rti_ = {name}_rti_create();
  return rti_ ? 0 : -1;
}}

void {name}_set_winch(const double theta[5]) {{ memcpy(theta_, theta, sizeof theta_); }}

void {name}_set_disturbance(const double d[5]) {{ memcpy(d_, d, sizeof d_); }}

int {name}_sample(const double x[9], const double ref[{N}_NREF], double plan[11],
                  int *iterations) {{
  double z0[{nx}];
  for (int i = 0; i < 9; ++i) z0[i] = x[i] / scale_[i];
  for (int i = 0; i < 5; ++i) z0[9 + i] = theta_[i] / scale_[9 + i];
  memcpy(par_, z0, sizeof z0);
{fill_ref}  memcpy(par_ + {nx} + {nref * (ocp.N + 1)}, u_prev_, sizeof u_prev_);
  if (have_plan_) {{ /* shift by one stage; the last stage starts from the old z_N */
    memmove(w_, w_ + {nst}, ({N}_N - 1) * {nst} * sizeof(double));
    memcpy(w_ + ({N}_N - 1) * {nst}, w_ + {N}_N * {nst}, {nx} * sizeof(double));
  }} else {{ /* the measured state held over the horizon, zero inputs and slacks */
    memset(w_, 0, sizeof w_);
    for (int k = 0; k <= {N}_N; ++k) memcpy(w_ + k * {nst}, z0, sizeof z0);
  }}
  memcpy(w_, z0, sizeof z0);
  if (!rti_) return -1;
  int iter = 0;
  int status = {name}_rti_step(rti_, w_, par_, w_new_, NULL, &iter);
  if (status < 0) return -1;
  if (iterations) *iterations = iter;
  for (int i = 0; i < {N}_NW; ++i) if (!isfinite(w_new_[i])) return {N}_NAN;
  memcpy(w_, w_new_, sizeof w_);
  for (int i = 0; i < 5; ++i) {{
    plan[i] = theta_[i];
    plan[5 + i] = w_[{nx} + i];
    theta_[i] += {N}_DT_SAMPLE * w_[{nx} + i]; /* the winch state at the next sample */
  }}
  plan[10] = w_[{nx} + 5];
  memcpy(u_prev_, w_ + {nx}, sizeof u_prev_);
  have_plan_ = 1;
  return status;
}}

int {name}_filter(const double x[9], const double plan[11], double t_since, double delta,
                  double cmd[11], double T[5]) {{
  double theta_plan[5], T_buf[5];
  for (int i = 0; i < 5; ++i) theta_plan[i] = plan[i] + plan[5 + i] * t_since;
{filter_call}
}}

int {name}_loop_reset(const double x0[9], const double theta0[5]) {{
  k_loop_ = 0;
  k_plan_ = 0;
  plan_status_ = 0;
  plan_valid_ = 0;
  {name}_ekf_reset(x0); /* and the disturbance low-pass */
  return {name}_reset(theta0);
}}

int {name}_loop_step(const double x[9], const double d[5], const double ref[{N}_NREF],
                     double cmd[11], double T[5]) {{
  lowpass_(d);
  if (k_loop_ % {N}_SAMPLE_EVERY == 0) {{
    if (plan_valid_) {{ /* the winch state now, from the running plan */
      double now_cmd[11];
      if ({name}_filter(x, plan_, (k_loop_ - k_plan_) * {N}_DT_CONTROL, 0.0, now_cmd, NULL))
        return -1;
      {name}_set_winch(now_cmd);
    }}
    {name}_set_disturbance(d_filt_);
    int status = {name}_sample(x, ref, plan_, NULL);
    if (status < 0) return -1;
    plan_status_ = status;
    if (status != {N}_NAN) {{ /* NaN: the running plan is kept */
      k_plan_ = k_loop_;
      plan_valid_ = 1;
    }}
  }}
  if (!plan_valid_) {{ /* no plan yet: no command */
    ++k_loop_;
    return {N}_NAN;
  }}
  double delta = k_loop_ > 0 ? {N}_DT_CONTROL : 0.0;
  if ({name}_filter(x, plan_, (k_loop_ - k_plan_) * {N}_DT_CONTROL, delta, cmd, T)) return -1;
  ++k_loop_;
  return plan_status_;
}}

int {name}_step_measured(const double cmd_prev[11], const double y[13],
                         const double ref[{N}_NREF], double cmd[11], double T[5],
                         double x_hat[9]) {{
  double x[9], d[5];
  int code = {name}_ekf_update(cmd_prev, cmd_prev + 5, cmd_prev[10], y, x, d);
  if (code) return code < 0 ? -1 : {N}_ESTIMATE;
  if (x_hat) memcpy(x_hat, x, sizeof x);
  return {name}_loop_step(x, d, ref, cmd, T);
}}

int {name}_tensions(const double x[9], const double theta[5], double T[5]) {{
{pkg.call("tensions_fn", ["x", "x + 4", "theta"], ["T"])}
}}

int {name}_winch_angles(const double x[9], const double T[5], double theta[5]) {{
{pkg.call("winch_angles_fn", ["x", "x + 4", "T"], ["theta"])}
}}

{pkg.plant_api()}
{pkg.reference_api()}""")
    return "".join(parts)


def _harness(name: str) -> str:
    N = name.upper()
    body = f"""    if (rows == 0 && {name}_reset(v)) {{
      fprintf(stderr, "out of memory\\n");
      return 1;
    }}
    double plan[11];
    int iterations = 0;
    int status = {name}_sample(v + 5, v + 14, plan, &iterations);
    if (status < 0) {{ fprintf(stderr, "row %ld: evaluation error\\n", rows + 1); return 1; }}
    fprintf(out, "%d,%d", status, iterations);
    for (int i = 0; i < 11; ++i) fprintf(out, ",%.17g", plan[i]);
    fprintf(out, "\\n");"""
    title = (
        " * in.csv:  header line, then one row per sample: theta0[5] (first row only used\n"
        f" *          for the reset), x[9], ref[{N}_NREF]\n"
        " * out.csv: status, iterations, plan[11]"
    )
    return harness_c(
        name,
        title,
        f"5 + 9 + {N}_NREF",
        "status,iterations,theta1,theta2,theta3,theta4,theta5,v1,v2,v3,v4,v5,U",
        body,
    )


def _loop_harness(name: str) -> str:
    N = name.upper()
    body = f"""    double cmd[11], x_hat[9];
    int status;
    for (int i = 0; i < 11; ++i) cmd[i] = NAN; /* a command not written stays NaN */
    if (v[0] > 0.5) {{ /* reset, then the first step on x0 (no estimator update) */
      if ({name}_loop_reset(v + 1, v + 10)) {{ fprintf(stderr, "out of memory\\n"); return 1; }}
      status = {name}_loop_step(v + 1, NULL, v + 28, cmd, NULL);
      memcpy(x_hat, v + 1, sizeof x_hat);
    }} else {{
      status = {name}_step_measured(prev, v + 15, v + 28, cmd, NULL, x_hat);
    }}
    if (status < 0) {{ fprintf(stderr, "row %ld: evaluation error\\n", rows + 1); return 1; }}
    memcpy(prev, cmd, sizeof prev);
    fprintf(out, "%d", status);
    for (int i = 0; i < 11; ++i) fprintf(out, ",%.17g", cmd[i]);
    for (int i = 0; i < 9; ++i) fprintf(out, ",%.17g", x_hat[i]);
    fprintf(out, "\\n");"""
    title = (
        " * loop_harness: the loop from raw measurements, one row per control step.\n"
        " * in.csv:  header line, then rows reset (1: loop_reset to x0, theta0 and a\n"
        f" *          loop_step on x0), x0[9], theta0[5], y[13], ref[{N}_NREF] (read at samples)\n"
        " * out.csv: status, cmd[11], x_hat[9]"
    )
    header = ",".join(
        ["status"] + [f"theta{i}" for i in range(1, 6)] + [f"dtheta{i}" for i in range(1, 6)]
        + ["U"] + [f"x_hat{i}" for i in range(9)]
    )  # fmt: skip
    return (
        harness_c(name, title, f"28 + {N}_NREF", header, body, defines="static double prev[11];")
        .replace("main.c: CSV", "loop_main.c: CSV")
        .replace("#include <stdio.h>", "#include <math.h>\n#include <stdio.h>", 1)
    )


def _loop_c(name: str, p) -> str:
    """Start and horizon shared by demo.c and bench.c."""
    N = name.upper()
    P_MEAN, F_MEAN = repr(float(p.P_mean)), repr(float(p.f_mean))
    return f"""
/* initial state on the circle at the mean pressure, the pulleys at the mean tension */
static void start(double x[9], double theta[5]) {{
  double q[4], dq[4], T[5];
  double ddq[4];
  {name}_reference(0.0, q, dq, ddq);
  for (int i = 0; i < 4; ++i) {{ x[i] = q[i]; x[4 + i] = dq[i]; }}
  x[8] = {P_MEAN};
  for (int i = 0; i < 5; ++i) T[i] = {F_MEAN};
  {name}_winch_angles(x, T, theta);
}}

static void horizon(double t, double ref[{N}_NREF]) {{
  double ddq[4];
  for (int k = 0; k <= {N}_N; ++k)
    {name}_reference(t + k * {N}_DT_SAMPLE, ref + 8 * k, ref + 8 * k + 4, ddq);
}}
"""


def _demo(name: str, ctrl: NMPCController, dt: float) -> str:
    N = name.upper()
    p = ctrl.model.params
    return f"""/* demo.c: closed loop in C (generated by cpppms-ocp): the NMPC sample every
 * {ctrl.dt} s, its safety filter every {dt} s, on the generated flexible plant, tracking
 * the eq. 54 circle for 10 s without uncertainty. The first second settles the
 * initial guess (the state held, winch angles from the inverse law); errors and
 * tension extremes are reported after it. */
#include <math.h>
#include <stdio.h>
#include "{name}.h"

{_loop_c(name, p)}
int main(void) {{
  const long steps = (long)(10.0 / {N}_DT_CONTROL + 0.5);
  const long every = (long)({N}_DT_SAMPLE / {N}_DT_CONTROL + 0.5);
  double x[9], x_next[9], theta[5], ref[{N}_NREF], plan[11], cmd[11], T[5], q_r[4], dq_r[4];
  double ddq_r[4];
  const double r[2] = {{0.0, 0.0}};
  start(x, theta);
  if ({name}_reset(theta)) return 2;
  double e_ang = 0.0, e_len = 0.0, T_lo = 1e9, T_hi = -1e9;
  int not_optimal = 0;
  long k_plan = 0;
  for (long k = 0; k < steps; ++k) {{
    double t = k * {N}_DT_CONTROL;
    if (k % every == 0) {{
      if (k > 0) {{
        {name}_filter(x, plan, (k - k_plan) * {N}_DT_CONTROL, 0.0, cmd, NULL);
        {name}_set_winch(cmd);
      }}
      horizon(t, ref);
      int status = {name}_sample(x, ref, plan, NULL);
      if (status < 0 || status == {N}_NAN) {{ fprintf(stderr, "sample failed\\n"); return 1; }}
      if (status != {N}_OPTIMAL && t >= 1.0) ++not_optimal;
      k_plan = k;
    }}
    {name}_filter(x, plan, (k - k_plan) * {N}_DT_CONTROL, k ? {N}_DT_CONTROL : 0.0, cmd, NULL);
    if ({name}_plant(x, cmd, r, x_next)) {{ fprintf(stderr, "plant error\\n"); return 1; }}
    for (int i = 0; i < 9; ++i) x[i] = x_next[i];
    double theta_end[5];
    for (int i = 0; i < 5; ++i) theta_end[i] = cmd[i] + cmd[5 + i] * {N}_DT_CONTROL;
    {name}_tensions(x, theta_end, T);
    {name}_reference(t + {N}_DT_CONTROL, q_r, dq_r, ddq_r);
    if (t + {N}_DT_CONTROL >= 1.0) {{
      for (int i = 0; i < 3; ++i) if (fabs(x[i] - q_r[i]) > e_ang) e_ang = fabs(x[i] - q_r[i]);
      if (fabs(x[3] - q_r[3]) > e_len) e_len = fabs(x[3] - q_r[3]);
      for (int i = 0; i < 5; ++i) {{ if (T[i] < T_lo) T_lo = T[i]; if (T[i] > T_hi) T_hi = T[i]; }}
    }}
    if (!(fabs(x[1]) < 1.5)) {{ printf("diverged at t = %.3f s\\n", t); return 1; }}
  }}
  printf("closed loop in C, %ld steps of %g s: max angle error %.3e rad, max length error "
         "%.3e m, tensions %.2f-%.2f N (bounds {p.f_min:g}-{p.f_max:g}), QPs not optimal %d\\n",
         steps, {N}_DT_CONTROL, e_ang, e_len, T_lo, T_hi, not_optimal);
  return 0;
}}
"""


def _bench(name: str, model: CpppmsModel) -> str:
    N = name.upper()
    p = model.params
    return f"""/* bench.c: time the NMPC sample in C along the closed loop, and the EKF update
 * (by cpppms-ocp).
 * usage: bench [samples] */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "{name}.h"

{_loop_c(name, p)}
{TIMING_C}
static int cmp(const void *a, const void *b) {{
  double d = *(const double *)a - *(const double *)b;
  return (d > 0) - (d < 0);
}}

int main(int argc, char **argv) {{
  long n = argc > 1 ? atol(argv[1]) : 500;
  const long every = (long)({N}_DT_SAMPLE / {N}_DT_CONTROL + 0.5);
  double x[9], x_next[9], theta[5], ref[{N}_NREF], plan[11], cmd[11];
  const double r[2] = {{0.0, 0.0}};
  double *times = malloc(n * sizeof(double));
  if (!times) return 2;
  start(x, theta);
  if ({name}_reset(theta)) return 2;
  int iterations = 0, status = 0;
  for (long s = 0; s < n; ++s) {{
    horizon(s * {N}_DT_SAMPLE, ref);
    double t0 = now();
    status = {name}_sample(x, ref, plan, &iterations);
    times[s] = now() - t0;
    if (status < 0 || status == {N}_NAN) {{ free(times); return 1; }}
    for (long k = 0; k < every; ++k) {{
      {name}_filter(x, plan, k * {N}_DT_CONTROL, k ? {N}_DT_CONTROL : 0.0, cmd, NULL);
      if ({name}_plant(x, cmd, r, x_next)) {{ free(times); return 1; }}
      for (int i = 0; i < 9; ++i) x[i] = x_next[i];
    }}
    {name}_filter(x, plan, every * {N}_DT_CONTROL, 0.0, cmd, NULL);
    {name}_set_winch(cmd);
  }}
  qsort(times, n, sizeof(double), cmp);
  double sink = 0.0;
{ekf_bench(name, model, "2000")}
  printf("sample_ms_median %.4f\\nsample_ms_p99 %.4f\\nsamples %ld\\nlast_status %d\\n"
         "last_iterations %d\\nekf_update_us %.4f\\nekf_status %d\\nsink %g\\n",
         1e3 * times[n / 2], 1e3 * times[(long)(0.99 * (n - 1))], n, status, iterations,
         1e6 * t_ekf, ekf_status, sink);
  free(times);
  return 0;
}}
"""


def _readme(name: str, ctrl: NMPCController, dt: float) -> str:
    return f"""# {name}: generated C NMPC (real-time iteration)

Generated by `cpppms codegen --controller nmpc`. Build with `make` (C99,
`{CFLAGS}`), linked to HPIPM and BLASFEO, then:

- `./harness in.csv out.csv`: run the samples on recorded states and references.
- `./demo`: closed loop on the generated flexible plant (eq. 54 circle, 10 s).
- `./bench [samples]`: time `{name}_sample` in C along that closed loop.
- `./loop_harness in.csv out.csv`: the loop from raw measurements on recorded
  measurements and references.
- `./ekf_harness in.csv out.csv`: the EKF on recorded commands and measurements.

To put it in a loop from raw measurements: `{name}_loop_reset(x0, theta0)`, then
every {dt} s `{name}_loop_step` on the first step (on x0) and `{name}_step_measured`
on every later one: the EKF update with the last command and the new measurement,
then, every {round(ctrl.dt / dt)} steps, one sample on the estimate (with its
disturbance{", low-passed" if ctrl.options.offset_free else ": ignored, offset_free is off"}),
and the safety filter's command: apply the pulley angles `theta + dtheta * (t - t_k)`
and the valve voltage.

Or call the parts yourself, on a state you estimate:
- every {ctrl.dt} s, call `{name}_sample` with the state and the reference over the
  horizon (N = {ctrl.N});
- every {dt} s, call `{name}_filter` and apply its command;
- before each sample, pass the angles the filter commands at that instant to
  `{name}_set_winch`.

`{name}.h` documents every argument and its unit. The API's memory is static;
HPIPM's memory and workspace are allocated once, by the first `{name}_reset`, and no
call allocates after it. The RTI step (`{name}_rti.c`) writes each stage's QP data
straight into HPIPM's OCP QP: the initial state eliminated, no state bounds, the
one-sided path rows masked on their infinite side.

`make HPIPM_DIR=/path` builds against another HPIPM and BLASFEO (e.g. BLASFEO built for
your CPU: `X64_INTEL_HASWELL` is about twice as fast on this QP as the generic build
CasADi ships); their libraries are copied into `lib/`, so the programs still run from
the package's own folder.
"""
