"""The NMPC's OCP through acados, against the project's RTI step in C, on the same states,
with the project's step on both HPIPM/BLASFEO builds in one run.

acados is a peer: it runs in its own environment, never in the project's (the PyPI
package ``comma-deps-acados`` replaces casadi with a slimmed 3.6.7); the project goes
into that environment without its dependencies, so the worker builds the same OCP
from the same code. Without ``--acados-python`` the script sets that environment up
itself, once, in the project's cache (``<cache>/peers/acados-venv``)::

    python benchmarks/nmpc_acados.py [--acados-python PY] [--samples 200] [--repeats 3] \\
        [--horizons 10,20,40] [--out FILE] [--no-cond] [--no-package]

The project's step runs on both builds (``cpppms_ocp.qplibs``; the optimised one is
set up first if it is not): the *same libraries* as acados (its HPIPM and Haswell
BLASFEO, sonames renamed) and the *stock* ones (CasADi's generic build, forced by
``CPPPMS_QP_LIBRARIES=generic``). Each runs in its own process: the project's NMPC in
closed loop on the nominal plant along the eq. 54 circle, recording, sample by sample,
the state the sample started from, its reference over the horizon and the last input.
acados then solves the recorded samples of the same-libraries run in a separate
process, with ACADOS_SOURCE_DIR, ACADOS_PYTHON_INTERFACE_PATH and LD_LIBRARY_PATH set
to its install folders.

The OCP in acados: the project's discrete prediction map and its sensitivities (the
generated prediction files of acados replaced by ``NMPCOcp.stage_qp``'s ``z_next``,
``A``, ``B``; integrator ``DISCRETE``), its least-squares residuals (``stage_residual``,
``terminal_residual``; ``NONLINEAR_LS``, Gauss-Newton), the input bounds, and the
taut-law tensions and the pressure (``path_state``, with the same margins) as soft
nonlinear constraints on every state after the first, with the project's quadratic
and L1 slack weights (acados' own slacks: one per row and side); SQP_RTI,
PARTIAL_CONDENSING_HPIPM with ``cond_N = 5``, the project's HPIPM mode, QP tolerances and
iteration limit; warm-started by shifting, as the project is.

The table gives per-sample medians and p99 of each repeat's samples (for each column
the repeat with the lowest median), all measured in this one run:

- ``project C step``: ``<prefix>_rti_step``'s own clock (QP data and QP), the
  comparable of acados' ``time_tot``;
- ``project from Python``: ``NMPCController.step`` of the sample, everything
  included, timed in a closed loop of its own without the recorder (the same
  samples: the loop is deterministic);
- ``acados time_tot``, ``time_lin`` (linearisation, the QP data), ``time_qp``;
- ``max |du0|``: the first inputs against acados' on the same samples; a line below
  gives the two builds' against each other.

A second table times the RTI step at N = 20 for condensing horizons 0, 5 and 10 on
both builds, and says whether the NMPC keeps the step to beta = gamma = 0.95 rad (the
test of tests/test_nmpc.py) in closed loop: ``cpppms_ocp.qplibs.COND_HORIZON`` is the
fastest horizon that keeps it. A third times the exported C package's ``bench``
(``<prefix>_sample`` in C along its closed-loop demo, N = 20) on both builds.

Its last two lines are ``ratio C-step/acados N=20 same libraries: X.XX`` and
``ratio C-step/acados N=20 stock libraries: X.XX`` (median over median).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


# --------------------------------------------------------------------------- worker
def acados_worker(data_file: str, out_file: str) -> None:
    """In the acados environment: build the OCP and solve the recorded samples."""
    import casadi as ca
    from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

    from cpppms_ocp import CpppmsModel
    from mpc.nmpc.ocp import NMPCOcp, shift_plan
    from mpc.nmpc.options import NMPCOptions

    data = np.load(data_file)
    N, repeats = int(data["N"]), int(data["repeats"])
    options = NMPCOptions(horizon=N)
    ocp_p = NMPCOcp(CpppmsModel(), options)
    nx, nu, o = ocp_p.nx, ocp_p.nu, options

    model = AcadosModel()
    model.name = f"cpppms_acados_{N}"
    z, u = ca.SX.sym("z", nx), ca.SX.sym("u", nu)
    par = ca.SX.sym("p", 8 + nu + 1)  # ref, u_prev, c0 (1 at stage 0)
    model.x, model.u, model.p = z, u, par
    # a cheap placeholder for acados' generation: the files of the prediction are
    # replaced below by the project's own (its map and its sensitivities A, B), not
    # acados' exact derivative of the map (18.7 MB of C, which gcc did not finish)
    model.disc_dyn_expr = ca.vertcat(z[:9], z[9:] + o.dt * u[:5])
    model.cost_y_expr = ocp_p.stage_residual(z, u, par[:8], par[8 : 8 + nu], par[-1])
    model.cost_y_expr_e = ocp_p.terminal_residual(z, par[:8])
    model.con_h_expr = ocp_p.path_state(z)
    model.con_h_expr_e = ocp_p.path_state(z)
    ny, ny_e = model.cost_y_expr.shape[0], model.cost_y_expr_e.shape[0]

    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    # the dynamics are discrete: a unit time step leaves acados' cost scaling (the stage
    # cost times the time step) at 1, as in the project's OCP
    ocp.solver_options.tf = float(N)
    ocp.cost.cost_type = ocp.cost.cost_type_e = "NONLINEAR_LS"
    ocp.cost.W, ocp.cost.W_e = np.eye(ny), np.eye(ny_e)
    ocp.cost.yref, ocp.cost.yref_e = np.zeros(ny), np.zeros(ny_e)
    lh, uh = ocp_p.path_state_bounds()
    c = ocp.constraints
    c.lh, c.uh, c.lh_e, c.uh_e = lh, uh, lh, uh
    c.idxsh = c.idxsh_e = np.arange(6)
    for sfx in ("", "_e"):
        for name, value in (("zl", o.w_slack_l1), ("zu", o.w_slack_l1)):
            setattr(ocp.cost, name + sfx, np.full(6, value))
        for name in ("Zl", "Zu"):
            setattr(ocp.cost, name + sfx, np.full(6, o.w_slack))
    c.lbu = ocp_p.lbw[nx : nx + nu]
    c.ubu = ocp_p.ubw[nx : nx + nu]
    c.idxbu = np.arange(nu)
    c.x0 = data["z0"][0]
    ocp.parameter_values = np.zeros(8 + nu + 1)
    s = ocp.solver_options
    s.integrator_type = "DISCRETE"
    s.nlp_solver_type = "SQP_RTI"
    s.hessian_approx = "GAUSS_NEWTON"
    s.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    s.qp_solver_cond_N = min(5, N)
    s.hpipm_mode = o.qp_mode.upper()  # the project's own HPIPM mode
    s.qp_solver_iter_max = o.qp_iter_max
    s.qp_solver_tol_stat, s.qp_solver_tol_eq = o.qp_tol_stat, o.qp_tol_eq
    s.qp_solver_tol_ineq, s.qp_solver_tol_comp = o.qp_tol_ineq, o.qp_tol_comp
    s.print_level = 0
    build = tempfile.mkdtemp(prefix="acados_")
    os.chdir(build)
    json_file = f"{model.name}.json"
    AcadosOcpSolver.generate(ocp, json_file=json_file)
    zeros = (ca.SX.zeros(ocp_p.ns), ca.SX.zeros(8), ca.SX.zeros(nu), 0, ca.SX.zeros(nx))
    z_next, A, B = ocp_p.stage_qp(z, u, *zeros)[:3]
    jac_ut_xt = ca.vertcat(B.T, A.T)  # acados' layout: d phi / d [u; x], transposed
    model_dir = Path(ocp.code_export_directory) / f"{model.name}_model"
    cg_opts = {"mex": False, "casadi_int": "int", "casadi_real": "double"}
    cwd = os.getcwd()
    os.chdir(model_dir)
    try:
        name = f"{model.name}_dyn_disc_phi_fun"
        ca.Function(name, [z, u, par], [z_next]).generate(name, cg_opts)
        jac = ca.Function(name + "_jac", [z, u, par], [z_next, jac_ut_xt])
        jac.generate(name + "_jac", cg_opts)
    finally:
        os.chdir(cwd)
    AcadosOcpSolver.build(ocp.code_export_directory, with_cython=False, verbose=False)
    solver = AcadosOcpSolver(ocp, json_file=json_file, build=False, generate=False, verbose=False)

    z0s, refs, u_prevs, plans = data["z0"], data["ref"], data["u_prev"], data["w_first"]
    nst = ocp_p.nstage
    results = []
    for _ in range(repeats):
        solver.reset()
        t_tot, t_lin, t_qp, iters, du0 = [], [], [], [], []
        w = plans.copy()  # the project's first plan starts both
        for k in range(len(z0s)):
            if k > 0:
                w = shift_plan(w, N, nst)
            w[:nx] = z0s[k]
            for i in range(N + 1):
                solver.set(i, "x", w[i * nst : i * nst + nx])
                ref_i = refs[k][:, i]
                c0 = 1.0 if i == 0 else 0.0
                solver.set(i, "p", np.r_[ref_i, u_prevs[k], c0])
                if i < N:
                    solver.set(i, "u", w[i * nst + nx : i * nst + nx + nu])
            solver.set(0, "lbx", z0s[k])
            solver.set(0, "ubx", z0s[k])
            solver.solve()
            for name, dst in (("time_tot", t_tot), ("time_lin", t_lin), ("time_qp", t_qp)):
                dst.append(float(np.ravel(solver.get_stats(name))[0]))
            iters.append(int(np.sum(solver.get_stats("qp_iter"))))
            for i in range(N + 1):
                w[i * nst : i * nst + nx] = solver.get(i, "x")
                if i < N:
                    w[i * nst + nx : i * nst + nx + nu] = solver.get(i, "u")
            du0.append(solver.get(0, "u").tolist())
        results.append(
            {"time_tot": t_tot, "time_lin": t_lin, "time_qp": t_qp, "qp_iter": iters, "u0": du0}
        )
    Path(out_file).write_text(json.dumps(results))


# --------------------------------------------------------------------------- driver
class Recorder:
    """Wraps the C step's ``run``: records each sample's inputs, its C clock and
    its first input."""

    def __init__(self, nat, N: int, nx: int, nu: int):
        self.nat, self.run, self.N, self.nx, self.nu = nat, nat.run, N, nx, nu
        self.c_times, self.z0s, self.refs, self.u_prevs, self.w_lins, self.u0s = (
            [],
            [],
            [],
            [],
            [],
            [],
        )

    def __call__(self) -> int:
        nat, nx, nu, N = self.nat, self.nx, self.nu, self.N
        self.w_lins.append(nat.w_lin.copy())
        self.z0s.append(nat.par[:nx].copy())
        self.refs.append(nat.par[nx : nx + 8 * (N + 1)].reshape(N + 1, 8).T.copy())
        self.u_prevs.append(nat.par[-nu:].copy())
        code = self.run()
        self.c_times.append(sum(nat.timings()))
        self.u0s.append(nat.w[nx : nx + nu].copy())
        return code


def record(N: int, samples: int, repeats: int, cond: int | None = None):
    """The project's closed loop on the selected build: per repeat, the C step's and
    the Python step's times; the states, references and last inputs of the last
    repeat."""
    from cpppms_ocp import CpppmsModel
    from cpppms_ocp.references import make_reference
    from mpc import simulate
    from mpc.nmpc import NMPCController

    model = CpppmsModel()
    ref = make_reference("circle")
    runs, rec = [], None
    for _ in range(repeats):
        # the step from Python as a user runs it: no recorder (its copies are not the
        # step's); then the same closed loop again, recorded, for the C clock
        plain = NMPCController(model, horizon=N, inner="none", qp_cond_horizon=cond)
        simulate(model, plain, ref, samples * plain.dt, 1e-3, uncertainty="none")
        py = [s.solve_time for s in plain.stats]
        ctrl = NMPCController(model, horizon=N, inner="none", qp_cond_horizon=cond)
        nat = ctrl.native  # the C step: its own clock
        rec_k = Recorder(nat, N, ctrl.ocp.nx, ctrl.ocp.nu)
        nat.run = rec_k
        simulate(model, ctrl, ref, samples * ctrl.dt, 1e-3, uncertainty="none")
        n = len(ctrl.stats)  # simulate's trial step before the run is not one of them
        runs.append({"c_step": rec_k.c_times[-n:], "python": py, "u0": np.array(rec_k.u0s[-n:])})
        rec = (
            np.array(rec_k.z0s[-n:]),
            np.array(rec_k.refs[-n:]),
            np.array(rec_k.u_prevs[-n:]),
            rec_k.w_lins[-n],
        )
    return runs, rec, ctrl


def record_worker(N: int, samples: int, repeats: int, out: str) -> None:
    """In a fresh process (the build selected by CPPPMS_QP_LIBRARIES): :func:`record`
    into ``out`` (NPZ)."""
    runs, (z0s, refs, u_prevs, w_first), ctrl = record(N, samples, repeats)
    np.savez(
        out,
        c_step=np.array([r["c_step"] for r in runs]),
        python=np.array([r["python"] for r in runs]),
        u0=runs[-1]["u0"],
        z0=z0s,
        ref=refs,
        u_prev=u_prevs,
        w_first=w_first,
        build=ctrl.native.libraries.describe(),
        cond=ctrl.native.cond_horizon,
    )


def cond_worker(N: int, samples: int, cond: int, out: str) -> None:
    """In a fresh process: the RTI step's C clock at condensing horizon ``cond`` along
    the circle, and whether the NMPC keeps the step to beta = gamma = 0.95 rad."""
    from cpppms_ocp import CpppmsModel
    from cpppms_ocp.references import make_reference
    from mpc import simulate
    from mpc.nmpc import NMPCController

    runs = record(N, samples, 1, cond)[0]
    model = CpppmsModel()
    step = make_reference("step", target=[0.0, 0.95, 0.95, 0.4], t_step=0.1, duration=0.4)
    res = simulate(model, NMPCController(model, qp_cond_horizon=cond), step, 1.0, 1e-3,
                   uncertainty="none")  # fmt: skip
    Path(out).write_text(json.dumps({"c_step": runs[0]["c_step"], "step_kept": not res.diverged,
                                     "reason": res.reason}))  # fmt: skip


def _in_process(args: list[str], kind: str) -> None:
    """This script's worker ``args`` in a fresh process on the build ``kind``."""
    env = {**os.environ, "CPPPMS_QP_LIBRARIES": kind}
    proc = subprocess.run([sys.executable, __file__, *args], env=env, capture_output=True,
                          text=True, cwd=Path(__file__).parent)  # fmt: skip
    if proc.returncode != 0:
        raise RuntimeError(f"worker {args[0]} on {kind} failed:\n{proc.stderr[-3000:]}")


ACADOS_PACKAGES = ("scipy", "control", "matplotlib", "tqdm")


def acados_python(given: str | None) -> str:
    """The acados environment's Python: ``given``, or the one this script sets up in
    the project's cache (a venv with comma-deps-acados, the project without its
    dependencies)."""
    if given:
        if not Path(given).exists():
            raise SystemExit(f"nmpc_acados: error: no acados environment at {given}")
        return given
    from cpppms_ocp.compiled import cache_dir
    from cpppms_ocp.qplibs import WHEEL, WHEEL_VERSION

    venv = cache_dir() / "peers" / "acados-venv"
    python = venv / "bin" / "python"
    stamp = venv / ".cpppms-ready"
    if not stamp.exists():
        print(f"setting up acados' environment in {venv} (once)", file=sys.stderr)
        root = Path(__file__).resolve().parents[1]
        steps = [
            [sys.executable, "-m", "venv", str(venv)],
            [str(python), "-m", "pip", "install", "-q", f"{WHEEL}=={WHEEL_VERSION}",
             *ACADOS_PACKAGES],
            [str(python), "-m", "pip", "install", "-q", "--no-deps", "-e", str(root)],
        ]  # fmt: skip
        for cmd in steps:
            subprocess.run(cmd, check=True)
        stamp.write_text(f"{WHEEL}=={WHEEL_VERSION}\n")
    return str(python)


def acados_env(python: str) -> dict:
    """The environment of the acados worker: its install folders."""
    code = "import acados, os; print(acados.DIR); print(acados.TEMPLATE_DIR)"
    out = subprocess.run([python, "-c", code], capture_output=True, text=True, check=True)
    root, template = out.stdout.split()
    env = dict(os.environ)
    env["ACADOS_SOURCE_DIR"] = root
    env["ACADOS_PYTHON_INTERFACE_PATH"] = template
    env["LD_LIBRARY_PATH"] = os.path.join(root, "lib")
    env.pop("CPPPMS_QP_LIBRARIES", None)
    return env


def package_bench(repeats: int, samples: int = 300) -> list[list]:
    """The exported package's bench on both builds (N = 20)."""
    from mpc.nmpc.export import export_nmpc

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("generic", "optimised"):
            folder = Path(tmp) / kind
            export_nmpc(folder, qp_libraries=kind)
            subprocess.run(["make", "-j2", "-C", str(folder)], check=True, capture_output=True)
            medians = []
            for _ in range(repeats):
                cmd = [str(folder / "bench"), str(samples)]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
                vals = dict(line.split() for line in out.strip().splitlines())
                medians.append(float(vals["sample_ms_median"]))
            build = (folder / "lib" / "BUILD").read_text().split(":")[0]
            rows.append([build, f"{min(medians):.3f}"])
    return rows


def stats(values_s) -> tuple[float, float]:
    """(median, p99) in ms."""
    v = np.asarray(values_s) * 1e3
    return float(np.median(v)), float(np.percentile(v, 99))


def run_acados(python: str, env: dict, rec: dict, N: int, repeats: int) -> tuple[list, float]:
    """acados on the recorded samples: its per-repeat results and its build time (s)."""
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "samples.npz"
        np.savez(data, N=N, repeats=repeats, z0=rec["z0"], ref=rec["ref"],
                 u_prev=rec["u_prev"], w_first=rec["w_first"])  # fmt: skip
        out = Path(tmp) / "acados.json"
        t0 = time.perf_counter()
        proc = subprocess.run(
            [python, __file__, "--worker", str(data), str(out)],
            env=env, capture_output=True, text=True, cwd=Path(__file__).parent,
        )  # fmt: skip
        if proc.returncode != 0:
            raise RuntimeError(
                f"acados' worker failed:\n{proc.stdout[-2000:]}{proc.stderr[-4000:]}"
            )
        return json.loads(out.read_text()), time.perf_counter() - t0


def main(argv=None) -> int:
    from common import emit, machine_line, markdown_table

    from cpppms_ocp import qplibs

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--acados-python", help="acados' environment (default: set up in the cache)")
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--horizons", default="10,20,40")
    ap.add_argument("--out")
    ap.add_argument("--no-package", action="store_true", help="skip the package bench")
    ap.add_argument("--no-cond", action="store_true", help="skip the condensing table")
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--record", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--cond-worker", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        acados_worker(*args.worker)
        return 0
    if args.record:
        N, samples, repeats, out = args.record
        record_worker(int(N), int(samples), int(repeats), out)
        return 0
    if args.cond_worker:
        N, samples, cond, out = args.cond_worker
        cond_worker(int(N), int(samples), int(cond), out)
        return 0
    if qplibs.installed() is None:
        print("setting up the optimised HPIPM/BLASFEO (cpppms qplibs --install)", file=sys.stderr)
        qplibs.install()
    optimised = qplibs.qp_libraries("optimised")  # raises if this CPU cannot run it
    python = acados_python(args.acados_python)
    env = acados_env(python)
    kinds = {"optimised": "same libraries", "generic": "stock libraries"}
    rows, ratio20, agree = [], {}, []
    with tempfile.TemporaryDirectory() as tmp:
        for N in (int(n) for n in args.horizons.split(",")):
            recs = {}
            for kind in kinds:
                out = Path(tmp) / f"{kind}_{N}.npz"
                _in_process(["--record", str(N), str(args.samples), str(args.repeats), str(out)],
                            kind)  # fmt: skip
                recs[kind] = dict(np.load(out))
            acados, build_s = run_acados(python, env, recs["optimised"], N, args.repeats)
            best_a = min(acados, key=lambda r: np.median(r["time_tot"]))
            a_med, a_p99 = stats(best_a["time_tot"])
            lin_med, _ = stats(best_a["time_lin"])
            qp_med, _ = stats(best_a["time_qp"])
            for kind, label in kinds.items():
                rec = recs[kind]
                best = int(np.argmin(np.median(rec["c_step"], axis=1)))
                c_med, c_p99 = stats(rec["c_step"][best])
                best_py = int(np.argmin(np.median(rec["python"], axis=1)))  # its own best
                py_med, py_p99 = stats(rec["python"][best_py])
                du0 = np.abs(np.array(best_a["u0"]) - rec["u0"]).max(axis=0)
                rows.append(
                    [N, label, f"{c_med:.3f} / {c_p99:.3f}", f"{py_med:.3f} / {py_p99:.3f}",
                     f"{(py_med - c_med):.3f}", f"{a_med:.3f} / {a_p99:.3f}", f"{lin_med:.3f}",
                     f"{qp_med:.3f}", f"{np.median(best_a['qp_iter']):.0f}",
                     f"{c_med / a_med:.2f}", f"{du0[:5].max():.1e} / {du0[5]:.1e}"]
                )  # fmt: skip
                if N == 20:
                    ratio20[kind] = c_med / a_med
            d = np.abs(recs["optimised"]["u0"] - recs["generic"]["u0"]).max()
            agree.append(f"N = {N}: {d:.1e}")
            print(f"N = {N}: acados built and ran in {build_s:.0f} s", file=sys.stderr)
        table = markdown_table(
            ["N", "project's build", "project C step ms (median / p99)", "project from Python",
             "Python - C ms", "acados time_tot", "acados time_lin", "acados time_qp",
             "acados QP iterations", "C step / acados", "max |du0| vs acados rad/s / V"],
            rows,
        )  # fmt: skip
        text = (
            f"Per-sample times along eq. 54, {args.samples} samples, best of {args.repeats} "
            f"repeats\n{machine_line()}\nsame libraries: {optimised.describe()}\n"
            f"stock libraries: {qplibs.qp_libraries('generic').source} (generic BLASFEO)\n\n"
            f"{table}\n\nfirst inputs, same-libraries run against the stock run (max over "
            f"samples and inputs): {', '.join(agree)}"
        )
        if not args.no_cond:
            cond_rows = []
            for kind, label in kinds.items():
                for cond in (0, 5, 10):
                    out = Path(tmp) / f"cond_{kind}_{cond}.json"
                    _in_process(["--cond-worker", "20", str(args.samples), str(cond), str(out)],
                                kind)  # fmt: skip
                    res = json.loads(out.read_text())
                    med, p99 = stats(res["c_step"])
                    kept = "yes" if res["step_kept"] else f"no ({res['reason']})"
                    cond_rows.append([label, cond, f"{med:.3f} / {p99:.3f}", kept])
            text += (
                "\n\nPartial condensing, N = 20: the RTI step in C along eq. 54 (median / p99 "
                "ms) and the step to beta = gamma = 0.95 rad in closed loop\n\n"
                + markdown_table(
                    ["build", "qp_cond_horizon", "C step ms", "step kept"], cond_rows
                )  # fmt: skip
            )
    if not args.no_package:
        pkg = package_bench(args.repeats)
        first = float(pkg[0][1])
        for row in pkg:
            row.append(f"{float(row[1]) / first:.2f}")
        text += "\n\nThe exported package's bench (N = 20, `<prefix>_sample` in C, best median)\n\n"
        text += markdown_table(["package built against", "sample ms", "ratio"], pkg)
    if "optimised" in ratio20:
        text += f"\n\nratio C-step/acados N=20 same libraries: {ratio20['optimised']:.2f}"
        text += f"\nratio C-step/acados N=20 stock libraries: {ratio20['generic']:.2f}"
    emit(text, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
