"""Generated C: compiles with -Wall -Wextra -Werror, reproduces Python (issue 7)."""

import os
import pathlib
import shutil
import subprocess

import numpy as np
import pytest

from cpppms_ocp import CpppmsModel, OptionError
from cpppms_ocp.references import make_reference
from mpc import PDController, SlidingModeController, simulate
from mpc.export import export_controller

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        shutil.which("gcc") is None or shutil.which("make") is None, reason="needs gcc and make"
    ),
]


def build(path):
    proc = subprocess.run(["make", "-j2", "-C", str(path)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.fail(f"generated C failed to compile:\n{proc.stdout}\n{proc.stderr}")
    assert "warning" not in proc.stderr.lower(), proc.stderr


def run_harness(out, rows, program="harness"):
    """Write ``rows`` as ``<program>_in.csv`` (with a header line), run the package's
    ``program``, return its output CSV without the header."""
    src, dst = out / f"{program}_in.csv", out / f"{program}_out.csv"
    np.savetxt(src, np.asarray(rows), delimiter=",", header="inputs", comments="", fmt="%.17g")
    proc = subprocess.run(
        [str(out / program), str(src), str(dst)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    return np.loadtxt(dst, delimiter=",", skiprows=1, ndmin=2)


def clean_but_generated(path):
    """``make clean``, but keep the object of the CasADi-generated functions: it
    includes nothing of HPIPM or BLASFEO and takes most of the build's time (the
    relocation checks rebuild everything that does)."""
    saved = {o: o.read_bytes() for o in path.glob("*_casadi.o")}
    assert len(saved) == 3  # the NMPC's, the EKF's and the plant's generated files
    subprocess.run(["make", "-C", str(path), "clean"], check=True, capture_output=True)
    for keep, data in saved.items():
        keep.write_bytes(data)
        # not older than its source: make keeps it
        src = keep.with_suffix(".c")
        os.utime(keep, (src.stat().st_atime, src.stat().st_mtime + 1))


def check_rerender(out):
    """The package renders again from its saved contexts to the same bytes, and the
    saved contexts name templates inside the project."""
    from cpppms_ocp.templates import CONTEXT_FILE, render_saved

    again = render_saved(out)
    assert len(again) >= 10 and (out / CONTEXT_FILE).exists()
    for fname, text in again.items():
        assert (out / fname).read_text() == text, fname


def recorded_inputs(model, ctrl, ref, t_final=0.6):
    """States and references from a closed-loop run, as the harness reads them."""
    res = simulate(model, ctrl, ref, t_final, 1e-3, seed=1)
    rows = []
    for t, x in zip(res.t, res.x):
        q_r, dq_r, ddq_r = ref(t)
        rows.append(np.concatenate([[t], x, q_r, dq_r, ddq_r]))
    return np.array(rows)


def check_ekf(out, model):
    """The package's EKF (``ekf_harness``) against the Python EKF, interpreted, on
    the rig's sensors along an open-loop winch motion of a 10 % stiffer spring (the
    encoders' quantised readings as the winch input, the pressure every 5 ms: NaN
    between), with a reset half-way: equal to 1e-10 (relative, the state and the
    disturbance)."""
    from mpc.estimation import ExtendedKalmanFilter, open_loop_rig

    rig = open_loop_rig(model, 300, seed=2, sensor_options={"pressure_period": 0.005})
    ekf = ExtendedKalmanFilter(model, compile=False)
    rows, expected, x = [], [], rig.x0
    for k, r in enumerate(rig.samples):
        x0 = x + np.r_[2e-3, -2e-3, 1e-3, 1e-3, np.zeros(4), 1e3]
        reset = k in (0, 150)
        if reset:
            ekf.reset(x0, theta0=r.theta)
        enc, y = ekf.measurement_vector(r.measurement)
        rows.append(np.r_[float(reset), x0, r.theta, enc, 0.0, y])
        report = ekf.update(r.theta, r.dtheta, 0.0, r.measurement)
        assert report.status.ok, report.message
        expected.append(np.r_[report.state, report.disturbance])
        x = r.x
    assert np.isnan(rows[1][-7])  # a pressure reading missing
    c_out = run_harness(out, rows, "ekf_harness")
    expected = np.array(expected)
    assert c_out.shape == expected.shape == (300, 15)
    scale = np.maximum(np.abs(expected).max(axis=0), 1e-12)  # per column
    worst = float((np.abs(c_out - expected) / scale).max())
    assert worst < 1e-10, f"C and Python EKF differ by {worst:.2e} of each column's scale"
    assert np.abs(expected[-1, 3 + 9]) > 40.0  # the offset was seen


@pytest.mark.parametrize("kind", ["smc", "pd"])
def test_generated_step_matches_python(tmp_path, kind):
    model = CpppmsModel()
    cls = SlidingModeController if kind == "smc" else PDController
    out = tmp_path / kind
    files = export_controller(kind, out)
    assert (out / "Makefile").exists() and (out / f"cpppms_{kind}.h").exists()
    assert all(str(out) in f for f in files)
    # static memory: nothing but the benchmark's timing allocates
    src = "".join(f.read_text() for f in out.glob("*.c") if f.name != "bench.c")
    assert "malloc" not in src and len(list(out.glob("*_casadi.c"))) == 3
    check_rerender(out)
    build(out)
    ref = make_reference("circle")
    py = cls(model, compile=False)  # the interpreted graph: independent of the C build
    data = recorded_inputs(model, cls(model), ref)
    c_out = run_harness(out, data)
    assert len(c_out) == len(data) > 10
    for row, c in zip(data, c_out):
        t, x, q_r, dq_r, ddq_r = row[0], row[1:10], row[10:14], row[14:18], row[18:22]
        cmd = py.step(t, x, (q_r, dq_r, ddq_r))
        expected = np.concatenate([cmd.theta, cmd.dtheta, [cmd.U]])
        np.testing.assert_allclose(c[1:12], expected, rtol=1e-10, atol=1e-10)
        assert int(c[12]) == 0
        np.testing.assert_allclose(c[13:17], cmd.w, rtol=1e-10, atol=1e-10)
    # the closed-loop demo runs on the generated plant
    demo = subprocess.run([str(out / "demo")], capture_output=True, text=True, timeout=120)
    assert demo.returncode == 0, demo.stdout + demo.stderr
    assert "closed loop in C" in demo.stdout and "non-optimal allocations 0" in demo.stdout
    check_ekf(out, model)
    bench = subprocess.run([str(out / "bench"), "2000"], capture_output=True, text=True)
    assert bench.returncode == 0 and "step_status 0" in bench.stdout
    assert "ekf_status 0" in bench.stdout


def test_generated_nmpc_matches_python(tmp_path):
    """The exported NMPC (RTI step with HPIPM, C API with its own shift) reproduces the
    Python controller sample by sample, and its closed-loop demo keeps the bounds."""
    from mpc.nmpc import NMPCController
    from mpc.nmpc import sample_reference as _sample
    from mpc.plant import Plant

    model = CpppmsModel()
    p = model.params
    out = tmp_path / "nmpc"
    export_controller("nmpc", out)  # the defaults: N = 20, dt = 10 ms
    src = (out / "cpppms_nmpc.c").read_text()
    assert "malloc" not in src  # the API's memory is static (HPIPM's is its own)
    check_rerender(out)
    build(out)
    py = NMPCController(model, inner="none", initial_guess="state")
    ref = make_reference("circle")
    q, dq, _ = ref(0.0)
    x = np.concatenate([q, dq, [p.P_mean]])
    theta0 = np.array(model.winch_angles(q, dq, np.full(5, p.f_mean)).full()).ravel()
    py.set_winch_state(theta0)
    step = Plant(model).stepper(1e-3, "feedforward")
    rows, plans = [], []
    for k in range(30):
        t = k * py.dt
        qr, dqr, _ = _sample(ref, t + py.dt * np.arange(py.N + 1))
        rows.append(np.concatenate([theta0, x, np.column_stack([qr, dqr]).ravel()]))
        cmd = py.step(t, x, ref)
        plans.append(np.concatenate([cmd.theta, cmd.dtheta, [cmd.U]]))
        for i in range(10):  # the plan held for 10 ms, pulleys ramped
            x = step(x, cmd.theta + cmd.dtheta * i * 1e-3, cmd.dtheta, cmd.U, np.zeros(2))[0]
    c_out = run_harness(out, np.array(rows))
    assert len(c_out) == len(plans)
    for k, (c, plan, st) in enumerate(zip(c_out, plans, py.stats)):
        assert int(c[0]) == 0 and st.status == "optimal", k
        assert int(c[1]) == st.iterations, k
        np.testing.assert_allclose(c[2:], plan, rtol=1e-7, atol=1e-8, err_msg=f"sample {k}")
    demo = subprocess.run([str(out / "demo")], capture_output=True, text=True, timeout=300)
    assert demo.returncode == 0, demo.stdout + demo.stderr
    line = demo.stdout
    assert "closed loop in C" in line and "QPs not optimal 0" in line
    T_lo, T_hi = (float(v) for v in line.split("tensions ")[1].split(" N")[0].split("-"))
    assert p.f_min <= T_lo and T_hi <= p.f_max
    bench = subprocess.run([str(out / "bench"), "50"], capture_output=True, text=True)
    assert bench.returncode == 0 and "sample_ms_median" in bench.stdout
    assert "ekf_status 0" in bench.stdout and "ekf_update_us" in bench.stdout
    # the package carries the libraries it links: copied elsewhere (the original
    # folder gone), it builds and runs, and no path of this machine is in it
    import casadi

    moved = tmp_path / "elsewhere" / "pkg"
    shutil.copytree(out, moved, symlinks=True)
    shutil.rmtree(out)
    clean_but_generated(moved)
    build(moved)
    demo = subprocess.run([str(moved / "demo")], capture_output=True, text=True, timeout=300)
    assert demo.returncode == 0 and "QPs not optimal 0" in demo.stdout, demo.stderr
    casadi_dir = str(pathlib.Path(casadi.__file__).parent)
    # another HPIPM and BLASFEO, laid out as an acados install (headers in
    # include/hpipm/include and include/blasfeo/include): make HPIPM_DIR copies them in
    user = tmp_path / "user-install"
    for sub in ("lib", "include/hpipm/include", "include/blasfeo/include"):
        (user / sub).mkdir(parents=True)
    for lib in ("libhpipm.so", "libblasfeo.so"):
        shutil.copy(pathlib.Path(casadi_dir) / lib, user / "lib" / lib)
    for header in pathlib.Path(casadi_dir, "include").glob("*.h"):
        if header.name.startswith(("hpipm", "blasfeo")):
            kind = "hpipm" if header.name.startswith("hpipm") else "blasfeo"
            shutil.copy(header, user / "include" / kind / "include" / header.name)
    (moved / "lib" / "libhpipm.so").unlink()  # the package's own copy is replaced
    clean_but_generated(moved)
    subprocess.run(
        ["make", "-j2", "-C", str(moved), f"HPIPM_DIR={user}"], check=True, capture_output=True
    )
    assert (moved / "lib" / "libhpipm.so").exists()
    assert (moved / "lib" / ".user-hpipm").read_text().strip() == str(user)
    bench = subprocess.run([str(moved / "bench"), "20"], capture_output=True, text=True)
    assert bench.returncode == 0 and "sample_ms_median" in bench.stdout, bench.stderr
    (moved / "lib" / ".user-hpipm").unlink()  # the stamp names this machine's path
    texts = [f for f in moved.rglob("*") if f.suffix in (".c", ".h", ".md") or f.name == "Makefile"]
    assert len(texts) > 10
    for f in texts:
        text = f.read_text(errors="ignore")
        assert casadi_dir not in text and str(tmp_path) not in text, f.name


def test_generated_nmpc_loop_from_raw_measurements(tmp_path):
    """The offset-free NMPC package runs the loop from raw measurements as Python
    does: step by step on the rig's sensors and a 10 % stiffer spring, the EKF's
    estimate, its disturbance low-passed into the samples, the safety filter's
    command, equal to the Python loop (NMPCController with inner="plan" and the
    EKF); its EKF equals the Python EKF to 1e-10."""
    import dataclasses

    from mpc.estimation import ExtendedKalmanFilter, Sensors
    from mpc.nmpc import NMPCController
    from mpc.nmpc import sample_reference as _sample
    from mpc.plant import Plant
    from mpc.study import OFFSET_FREE_NMPC

    model = CpppmsModel()
    p = model.params
    options = {"offset_free": True, **OFFSET_FREE_NMPC}
    out = tmp_path / "nmpc_of"
    export_controller("nmpc", out, options=options)
    header = (out / "cpppms_nmpc.h").read_text()
    assert "cpppms_nmpc_step_measured" in header and "offset_free is off" not in header
    build(out)
    check_ekf(out, model)
    py = NMPCController(model, inner="plan", initial_guess="state", **options)
    ekf = ExtendedKalmanFilter(model, compile=False)
    plant_model = CpppmsModel(dataclasses.replace(p, k_s=1.1 * p.k_s))
    step = Plant(plant_model).stepper(1e-3, "feedforward")
    sensors = Sensors(plant_model, "rig", seed=3)
    ref = make_reference("circle")
    q, dq, _ = ref(0.0)
    x = np.r_[q, dq, p.P_mean]
    theta0 = np.array(model.winch_angles(q, dq, np.full(5, p.f_mean)).full()).ravel()
    py.set_winch_state(theta0)
    ekf.reset(x, theta0=theta0)
    x0, x_hat, d, y, enc = x.copy(), x.copy(), np.zeros(6), np.zeros(13), theta0.copy()
    rows, expected = [], []
    for k in range(400):  # 40 samples
        t = k * 1e-3
        qr, dqr, _ = _sample(ref, t + py.dt * np.arange(py.N + 1))
        rows.append(np.r_[float(k == 0), x0, enc, y, np.column_stack([qr, dqr]).ravel()])
        cmd = py.step(t, x_hat, ref, disturbance=d)
        assert cmd.status.value == "optimal", k
        expected.append(np.r_[cmd.theta, cmd.dtheta, cmd.U, x_hat])
        x = step(x, cmd.theta, cmd.dtheta, cmd.U, np.zeros(2))[0]
        m = sensors.measure(t + 1e-3, x, cmd.theta + 1e-3 * cmd.dtheta)
        enc, y = ekf.measurement_vector(m)
        report = ekf.update(cmd.theta, cmd.dtheta, cmd.U, m)
        x_hat, d = report.state, report.disturbance
    assert d[3] > 20.0  # the spring's error is seen, and fed into the samples
    c_out = run_harness(out, rows, "loop_harness")
    expected = np.array(expected)
    assert c_out.shape == (400, 21) and np.all(c_out[:, 0] == 0)
    scale = np.maximum(np.abs(expected).max(axis=0), 1e-9)
    worst = np.abs(c_out[:, 1:] - expected) / scale
    assert worst.max() < 1e-7, (
        f"C and Python loops differ by {worst.max():.2e} (row, column "
        f"{np.unravel_index(worst.argmax(), worst.shape)})"
    )
    # a first sample on a state that is not finite gives no plan: status NaN, no
    # command written (the harness leaves it NaN); the EKF started there is not
    # finite (status 4, no command); the next reset recovers
    bad = np.array(rows[:2])
    bad[0, 1] = np.nan
    bad = np.vstack([bad, rows[0]])
    c_bad = run_harness(out, bad, "loop_harness")
    assert c_bad[0, 0] == 3 and np.all(np.isnan(c_bad[0, 1:12]))
    assert c_bad[1, 0] == 4 and np.all(np.isnan(c_bad[1, 1:12]))  # the EKF's estimate
    np.testing.assert_allclose(c_bad[2, 1:], c_out[0, 1:], rtol=1e-12, atol=1e-12)


def test_codegen_cli_and_bad_options(tmp_path, capsys):
    from cpppms_ocp.cli import main

    with pytest.raises(OptionError, match=r"controller = 'lqr' is not valid"):
        export_controller("lqr", tmp_path)
    with pytest.raises(OptionError, match=r"the NMPC C export needs qp_solver = 'hpipm'"):
        export_controller("nmpc", tmp_path, options={"qp_solver": "osqp"})
    with pytest.raises(OptionError, match=r"prefix = '9x' must be a C identifier"):
        export_controller("pd", tmp_path, prefix="9x")
    assert (
        main(["codegen", "--controller", "pd", "--out", str(tmp_path / "pd"), "--prefix", "rig"])
        == 0
    )
    assert (tmp_path / "pd" / "rig.h").exists()
    assert "make -C" in capsys.readouterr().out
    assert "not fed forward: offset_free is off" in (tmp_path / "pd" / "rig.h").read_text()
    # --offset-free: the disturbance fed forward, or predicted with (NMPC)
    args = ["codegen", "--offset-free", "--out"]
    assert main([*args, str(tmp_path / "pd_of"), "--controller", "pd"]) == 0
    assert "low-passed (tau 0.05 s) and fed forward" in (tmp_path / "pd_of/cpppms_pd.h").read_text()
    assert main([*args, str(tmp_path / "nmpc_of"), "--controller", "nmpc"]) == 0
    header = (tmp_path / "nmpc_of" / "cpppms_nmpc.h").read_text()
    assert "offset_free is off" not in header and "low-passed (tau 0.05 s)" in header
    source = (tmp_path / "nmpc_of/cpppms_nmpc.c").read_text()
    assert "memcpy(par_ + NX_ + NREFS_ * k + 8, d_" in source and "#define NREFS_ 14" in source


def test_a_user_written_allocation_nlp_as_c(tmp_path):
    """AllocationNLP.export: the problem through CasADi's SQP + qrqp as C, built with
    -Werror; the harness reproduces the Python Function and IPOPT's optimum."""
    import casadi as ca

    from cpppms_ocp.allocation import AllocationNLP, Allocator

    model = CpppmsModel()
    nlp = AllocationNLP(model)
    target = nlp.parameter("target", 5, default=np.full(5, 80.0))
    nlp.minimize(ca.sumsqr((nlp.T - target) / 10.0) + (nlp.P / 1e5) ** 4)
    out = tmp_path / "nlp"
    nlp.export(out, prefix="myalloc")
    build(out)
    rng = np.random.default_rng(5)
    rows, fn = [], nlp.function()
    ipopt = Allocator.from_nlp(nlp)
    for _ in range(5):
        q = np.r_[rng.uniform(-0.3, 0.3, 3), rng.uniform(0.38, 0.42)]
        w = np.array(model.gravity(q).full()).ravel()
        rows.append(np.r_[q, np.zeros(4), w, rng.uniform(60, 120, 5)])
    c_out = run_harness(out, np.array(rows))
    for row, c in zip(rows, c_out):
        T, P = (np.array(v).ravel() for v in fn(row[:4], row[4:8], row[8:12], row[12:]))
        np.testing.assert_allclose(c, np.r_[T, P], rtol=1e-10, atol=1e-8)
        ref = ipopt.solve(row[:4], row[4:8], row[8:12], target=row[12:])
        assert ref.success
        np.testing.assert_allclose(T, ref.tensions, atol=1e-4)  # SQP and IPOPT agree
