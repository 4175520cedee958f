"""C export of the NMPC's real-time iteration (``cpppms codegen --controller nmpc``).

:func:`export_nmpc` writes one folder:

``<prefix>_casadi.c/.h``
    CasADi-generated functions: ``<prefix>_stage`` and ``<prefix>_terminal`` (one
    stage's QP data in HPIPM's layout), ``<prefix>_report``, ``<prefix>_plan_filter``
    (the safety filter of ``inner="plan"``), ``<prefix>_tensions_fn`` (exact cable
    law), ``<prefix>_winch_angles_fn``, the plant and the reference
    (:func:`mpc.export.plant_functions`) and the EKF's ``<prefix>_ekf_step`` and
    ``<prefix>_ekf_disturbance`` (:class:`~mpc.estimation.ExtendedKalmanFilter`, the
    rig's sensors).
``<prefix>_rti.c/.h``
    The RTI step on HPIPM's OCP QP (:mod:`mpc.nmpc.native`), the same source the
    Python controller compiles.
``<prefix>.h``, ``<prefix>.c``
    The API: ``<prefix>_reset``, ``<prefix>_sample`` (one 10 ms sample: shift the
    plan, one RTI step), ``<prefix>_filter`` (every control step), the loop as the
    Python controller runs it (``<prefix>_loop_reset``, ``<prefix>_loop_step`` on a
    state, ``<prefix>_step_measured`` from raw measurements: the EKF, its disturbance
    low-passed into the prediction when ``offset_free``).
``<prefix>_ekf.c/.h``, ``<prefix>_plant.c/.h``
    The EKF (:mod:`mpc.estimation.export`), the plant and the reference.
``main.c``, ``loop_main.c``, ``ekf_main.c``, ``demo.c``, ``bench.c``, ``Makefile``, ``README.md``
    CSV harnesses (samples, the loop from raw measurements, the EKF), closed loop in
    C, timing; ``make`` builds them with
    ``gcc -std=c99 -O2 -Wall -Wextra -Werror`` against HPIPM and BLASFEO.
``lib/``, ``include/``
    The HPIPM and BLASFEO the package links, copied into it
    (:func:`cpppms_ocp.codegen.bundle_hpipm`; the optimised build when it is set up
    and the CPU has what it needs, else CasADi's; ``lib/BUILD`` names it): the
    package builds and runs wherever it is copied (rpath ``$ORIGIN/lib``);
    ``make HPIPM_DIR=/path`` links another build.
``template_context.json``
    The template and the context of every rendered file (templates in
    ``mpc/nmpc/templates/``).

The API's memory is static; HPIPM's memory and workspace are allocated once, at the
first ``<prefix>_reset`` (``<prefix>_rti_create``), and no call allocates after it.
"""

from __future__ import annotations

from pathlib import Path

from cpppms_ocp.codegen import (
    CPackage,
    TemplateFile,
    bundle_hpipm,
    csv_columns,
    layout_context,
    makefile_context,
    shared_template,
)
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.qplibs import qp_libraries as select_qp_libraries
from cpppms_ocp.references import make_reference
from cpppms_ocp.results import Layout

from ..estimation.ekf import ExtendedKalmanFilter
from ..estimation.export import ekf_bench_context, ekf_files, ekf_functions, ekf_group
from ..plant import plant_files, plant_functions, plant_group
from ..protocols import COMMAND
from .controller import NMPCController
from .native import TEMPLATES, rti_files, rti_functions

__all__ = ["PLAN", "export_nmpc"]

#: a sample's plan in C (``plan[11]``): the winch angles at the sample (rad), their
#: planned rates (rad/s), the valve voltage (V)
PLAN = Layout([("theta", 5), ("v", 5), ("U", 1)])


@checked_keywords
def export_nmpc(
    out: str | Path = "build/nmpc",
    *,
    model: CpppmsModel | None = None,
    options: dict | None = None,
    prefix: str | None = None,
    dt: float = 1e-3,
    reference=None,
    qp_libraries: str | None = None,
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
    reference : Reference, optional
        The reference the package generates (its demo's); default the eq. 54
        circle.
    qp_libraries : {"auto", "generic", "optimised"}, optional
        The HPIPM/BLASFEO build copied into the package
        (:func:`cpppms_ocp.qplibs.qp_libraries`; default ``$CPPPMS_QP_LIBRARIES``,
        else ``auto``: the optimised build when it is set up and the CPU has what it
        needs).

    Returns
    -------
    list of str
        The files written.
    """
    options = dict(options or {})
    for key, fixed in (("mode", "rti"), ("qp_solver", "hpipm")):
        if options.get(key, fixed) != fixed:
            raise OptionError(f"the NMPC C export needs {key} = {fixed!r}, got {options[key]!r}")
    libraries = select_qp_libraries(qp_libraries)
    model = model or CpppmsModel()
    name = prefix or "cpppms_nmpc"
    ctrl = NMPCController(
        model, **{**options, "compile": False, "initial_guess": "state", "inner": "none"}
    )
    if abs(round(ctrl.dt / dt) * dt - ctrl.dt) > 1e-12:
        raise OptionError(f"the NMPC's dt = {ctrl.dt} s must be a whole multiple of dt = {dt} s")
    if reference is None:
        reference = make_reference("circle", h1=model.params.h1_nominal)
    ocp = ctrl.ocp
    ekf = ExtendedKalmanFilter(model, dt=dt, compile=False)
    pkg = CPackage(
        name,
        {
            **rti_functions(ocp),
            "plan_filter": ctrl.plan_filter,
            "tensions_fn": model.tensions,
            "winch_angles_fn": model.winch_angles,
            **plant_functions(model, dt, reference),
            **ekf_functions(ekf),
        },
        groups={**ekf_group(name), **plant_group(name)},
    )
    o, p = ctrl.options, model.params
    api = pkg.context(
        N=ocp.N,
        nx=ocp.nx,
        nu=ocp.nu,
        nstage=ocp.nstage,
        nw=ocp.nw,
        ng=len(ocp.lbg),
        npar=ocp.n_par,
        nref=ocp.nref,
        nref_user=8 * (ocp.N + 1),
        sample_every=round(ctrl.dt / dt),
        dt_sample=ctrl.dt,
        dt=dt,
        scale=ocp.scale.tolist(),
        plan=layout_context(PLAN),
        cmd=layout_context(COMMAND),
        offset_free=o.offset_free,
        winch_lag=float(o.winch_lag),
        offset_free_note=(
            f", low-passed (tau {o.disturbance_filter!r} s) at every call"
            if o.offset_free
            else " (offset_free is off: the OCP has no disturbance and d is ignored)"
        ),
        ignored_note="" if o.offset_free else " (offset_free is off: ignored)",
        readme_disturbance=", low-passed" if o.offset_free else ": ignored, offset_free is off",
        P_mean=p.P_mean,
        f_mean=p.f_mean,
        f_min=p.f_min,
        f_max=p.f_max,
        functions=pkg.function_context(["plan_filter", "tensions_fn", "winch_angles_fn"]),
        qp_build=libraries.describe(),
    )
    row = Layout([("theta0", 5), ("x", 9), ("ref", 8 * (ocp.N + 1))])
    harness = pkg.context(
        row=layout_context(row),
        out_columns="status,iterations," + csv_columns(PLAN),
    )
    loop_row = Layout(
        [("reset", 1), ("x0", 9), ("enc", 5), ("y", ekf.n_y), ("ref", 8 * (ocp.N + 1))]
    )
    loop = pkg.context(
        row=layout_context(loop_row),
        out_columns="status," + csv_columns(COMMAND) + "," + csv_columns(Layout([("x_hat", 9)])),
    )
    bench = {**api, "bench": ekf_bench_context(model, "2000")}
    programs = (("harness", "main"), ("loop_harness", "loop_main"), ("ekf_harness", "ekf_main"),
                ("demo", "demo"), ("bench", "bench"))  # fmt: skip
    objects = (f"{name}_rti", f"{name}_ekf", f"{name}_plant")
    files = {
        **rti_files(pkg, ocp, o, (f"{name}_casadi.h",), libraries),
        f"{name}.h": TemplateFile(TEMPLATES / "nmpc.h.in", api),
        f"{name}.c": TemplateFile(TEMPLATES / "nmpc.c.in", api),
        **ekf_files(pkg, ekf, o.disturbance_filter),
        **plant_files(pkg, dt, reference),
        "cpppms_csv.h": TemplateFile(shared_template("cpppms_csv.h"), {}),
        "cpppms_timing.h": TemplateFile(shared_template("cpppms_timing.h"), {}),
        "main.c": TemplateFile(TEMPLATES / "nmpc_harness.c.in", harness),
        "loop_main.c": TemplateFile(TEMPLATES / "nmpc_loop_harness.c.in", loop),
        "demo.c": TemplateFile(TEMPLATES / "nmpc_demo.c.in", api),
        "bench.c": TemplateFile(TEMPLATES / "nmpc_bench.c.in", bench),
        "Makefile": TemplateFile(
            shared_template("Makefile.in"),
            makefile_context(pkg, programs=programs, objects=objects, hpipm=True),
        ),
        "README.md": TemplateFile(TEMPLATES / "nmpc_README.md.in", api),
    }
    return pkg.write(out, files) + bundle_hpipm(out, libraries)
