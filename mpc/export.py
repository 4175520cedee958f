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
``<prefix>_ekf.h/.c``, ``<prefix>_plant.h/.c``
    The EKF (:mod:`mpc.estimation.export`), the plant and the reference.
``main.c``, ``ekf_main.c``, ``demo.c``, ``bench.c``, ``Makefile``, ``README.md``
    CSV harnesses, closed loop in C, timing; ``make`` builds them with
    ``gcc -std=c99 -O2 -Wall -Wextra -Werror``.
``template_context.json``
    The template and the context of every rendered file.

The C is in template files (``mpc/templates/``, ``mpc/estimation/templates/``,
``cpppms_ocp/templates/``), rendered by :mod:`cpppms_ocp.templates`.

The controller step is the same ``casadi.Function`` graph the Python controller
runs (:attr:`mpc.controllers.AllocatingController.step_function`), wrapped with the fallbacks:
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
    CPackage,
    TemplateFile,
    check_prefix,
    csv_columns,
    dense_function,
    layout_context,
    makefile_context,
    shared_template,
)
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import DISTURBANCE, CpppmsModel
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.references import make_reference
from cpppms_ocp.results import Layout

from .controllers import STEP, PDController, SlidingModeController
from .estimation.ekf import ExtendedKalmanFilter
from .estimation.export import ekf_bench_context, ekf_files, ekf_functions, ekf_group
from .plant import PLANT_TEMPLATES, plant_files, plant_functions, plant_group
from .protocols import COMMAND
from .registry import CONTROLLER_KINDS

__all__ = ["CONTROLLERS", "TEMPLATES", "export_controller"]

#: the controllers with a C export (every registered kind)
CONTROLLERS = tuple(CONTROLLER_KINDS)
#: the folder of the controllers' templates
TEMPLATES = PLANT_TEMPLATES
#: an input row of the controller's harness
HARNESS_ROW = Layout([("t", 1), ("x", 9), ("q_r", 4), ("dq_r", 4), ("ddq_r", 4)])
#: an output row of the controller's harness
HARNESS_OUT = Layout(
    [("t", 1), ("theta", 5), ("dtheta", 5), ("U", 1), ("status", 1), ("w", 4), ("P_r", 1)]
)


def _step_with_fallback(model: CpppmsModel, controller, name: str) -> ca.Function:
    """``controller_step(x, q_r, dq_r, ddq_r, gains, prev, d) -> (cmd, status, w, P_r)``
    (``d`` the disturbance fed forward,
    :attr:`mpc.controllers.AllocatingController.step_function`)."""
    p = model.params
    prob = controller.allocator.problem
    ng = len(controller.gain_names)
    xs, ws, gs = ca.SX.sym("x", 9), ca.SX.sym("w", 4), ca.SX.sym("g", ng)
    ds = ca.SX.sym("d", DISTURBANCE.size)
    A, b = prob.linear_constraints(xs[:4], ws)
    y_lv, ok_lv = least_violation_pdas(A, b, prob, rho=1e-3, iterations=20)
    gains = {n: gs[i] for i, n in enumerate(controller.gain_names)}
    th, dth, U = controller.actuation_expr(
        xs[:4], xs[4:8], xs[8], y_lv[:5] * p.f_mean, y_lv[5] * p.P_mean, gains, ds
    )
    lv = ca.Function(
        f"{name}_least_violation", [xs, ws, gs, ds],
        [ca.vertcat(th, dth, U), y_lv[5] * p.P_mean, ok_lv],
    )  # fmt: skip
    # the fallback as its own Function, selected by a Switch: evaluated only when the
    # closed form finds no admissible allocation
    n_cmd = COMMAND.size  # theta, dtheta, U
    outs, prevs = ca.SX.sym("out", STEP.size), ca.SX.sym("prev", n_cmd)
    xs2, gs2 = ca.SX.sym("x", 9), ca.SX.sym("g", ng)
    ds2 = ca.SX.sym("d", DISTURBANCE.size)
    ok_branch = ca.Function(
        f"{name}_ok", [outs, prevs, xs2, gs2, ds2],
        [ca.vertcat(outs[0:n_cmd], outs[STEP.P_r], 0)],
    )  # fmt: skip
    cmd_lv, P_lv, conv = lv(xs2, outs[STEP.w], gs2, ds2)
    fb_branch = ca.Function(
        f"{name}_fallback",
        [outs, prevs, xs2, gs2, ds2],
        [ca.if_else(conv > 0.5, ca.vertcat(cmd_lv, P_lv, 1), ca.vertcat(prevs, outs[STEP.P_r], 2))],
    )
    select = ca.Function.if_else(f"{name}_select", ok_branch, fb_branch)
    x, q_r, dq_r, ddq_r = (
        ca.MX.sym(n, k) for n, k in (("x", 9), ("q_r", 4), ("dq_r", 4), ("ddq_r", 4))
    )
    g, prev = ca.MX.sym("gains", ng), ca.MX.sym("prev", n_cmd)
    d = ca.MX.sym("d", DISTURBANCE.size)
    out = controller.step_function(x, q_r, dq_r, ddq_r, g, d)
    res = select(out[STEP.found] > 0.5, out[: STEP.size], prev, x, g, d)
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
    reference=None,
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
    reference : Reference, optional
        The reference the package generates (``<prefix>_reference_fn``, its demo's);
        default the eq. 54 circle (e.g. a plan: ``make_reference("plan", file=...)``).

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

        return export_nmpc(
            out, model=model, options=options, prefix=prefix, dt=dt, reference=reference
        )
    model = model or CpppmsModel()
    cls = SlidingModeController if controller == "smc" else PDController
    ctrl = cls(model, **{**(options or {}), "compile": False})
    name = check_prefix(prefix or f"cpppms_{controller}")
    if reference is None:
        reference = make_reference("circle", h1=model.params.h1_nominal)
    ekf = ExtendedKalmanFilter(model, dt=dt, compile=False)
    roles = ("controller_step", "allocator", "forward_dynamics", "structure_matrix",
             "cable_lengths")  # fmt: skip
    pkg = CPackage(
        name,
        {
            "controller_step": _step_with_fallback(model, ctrl, name),
            **ekf_functions(ekf),
            "allocator": _allocate_fn(ctrl, name),
            "forward_dynamics": model.forward_dynamics,
            "structure_matrix": dense_function(model.structure_matrix),
            "cable_lengths": model.cable_lengths,
            **plant_functions(model, dt, reference),
        },
        casadi_int="long long int",
        groups={**ekf_group(name), **plant_group(name)},
    )
    o = ctrl.options
    note = (
        f", the disturbance low-passed (tau {o.disturbance_filter!r} s) and fed forward"
        if o.offset_free
        else " (the disturbance is not fed forward: offset_free is off)"
    )
    api = pkg.context(
        controller=controller,
        CONTROLLER=controller.upper(),
        dt=dt,
        cmd=layout_context(COMMAND),
        n_gains=len(ctrl.gain_names),
        gains=[{"index": i, "name": n} for i, n in enumerate(ctrl.gain_names)],
        gain_values=[float(v) for v in ctrl.gain_vector()],
        gain_names=", ".join(ctrl.gain_names),
        offset_free=o.offset_free,
        offset_free_note=note,
        reference=reference.description,
        library=", ".join(
            f"`{s}.c`" for s in (name, f"{name}_ekf", *pkg.files) if not s.endswith("_plant_casadi")
        ),  # fmt: skip
        P_mean=model.params.P_mean,
        functions=pkg.function_context(roles),
    )
    harness = pkg.context(
        row=layout_context(HARNESS_ROW),
        in_columns=csv_columns(HARNESS_ROW),
        out_columns=csv_columns(HARNESS_OUT),
    )
    bench = pkg.context(bench=ekf_bench_context(model, "n / 10 + 1"))
    programs = (("harness", "main"), ("ekf_harness", "ekf_main"), ("demo", "demo"),
                ("bench", "bench"))  # fmt: skip
    files = {
        f"{name}.h": TemplateFile(TEMPLATES / "controller.h.in", api),
        f"{name}.c": TemplateFile(TEMPLATES / "controller.c.in", api),
        **ekf_files(pkg, ekf, o.disturbance_filter),
        **plant_files(pkg, dt, reference),
        "cpppms_csv.h": TemplateFile(shared_template("cpppms_csv.h"), {}),
        "cpppms_timing.h": TemplateFile(shared_template("cpppms_timing.h"), {}),
        "main.c": TemplateFile(TEMPLATES / "controller_harness.c.in", harness),
        "demo.c": TemplateFile(TEMPLATES / "controller_demo.c.in", api),
        "bench.c": TemplateFile(TEMPLATES / "controller_bench.c.in", bench),
        "Makefile": TemplateFile(
            shared_template("Makefile.in"),
            makefile_context(pkg, programs=programs, objects=(f"{name}_ekf", f"{name}_plant")),
        ),
        "README.md": TemplateFile(TEMPLATES / "controller_README.md.in", api),
    }
    return pkg.write(out, files)
