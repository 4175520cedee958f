"""The optimised HPIPM/BLASFEO beside CasADi's (cpppms_ocp.qplibs, docs/qp-libraries.md):
soname renaming, selection, both load orders in one process, the exported package."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from cpppms_ocp import qplibs
from cpppms_ocp.errors import CpppmsError, OptionError

CASADI = Path(ca.__file__).resolve().parent


def test_sonames_are_renamed_in_place_and_the_copy_loads(tmp_path):
    """The rewrite agrees with binutils' readelf, keeps the file's size, and the
    renamed copy loads beside the original (two sonames, two libraries)."""
    lib = tmp_path / "libx.so"
    shutil.copy(CASADI / "libhpipm.so", lib)
    before = qplibs.sonames(lib)
    assert before["soname"] == ["libhpipm.so"] and "libblasfeo.so.0" in before["needed"]
    size = lib.stat().st_size
    n = qplibs.rename_sonames(
        lib, {"libhpipm.so": "libzzhpm.so", "libblasfeo.so.0": "libzzblasf.so.0"}
    )
    assert n == 2 and lib.stat().st_size == size
    after = qplibs.sonames(lib)
    assert after["soname"] == ["libzzhpm.so"] and "libzzblasf.so.0" in after["needed"]
    if shutil.which("readelf"):
        out = subprocess.run(["readelf", "-d", str(lib)], capture_output=True, text=True).stdout
        assert "Library soname: [libzzhpm.so]" in out and "[libzzblasf.so.0]" in out
    shutil.copy(CASADI / "libblasfeo.so.0", tmp_path / "libzzblas.so.0")
    qplibs.rename_sonames(tmp_path / "libzzblas.so.0", {"libblasfeo.so.0": "libzzblasf.so.0"})
    # loaded in a child: RTLD_GLOBAL would leave BLASFEO's symbols in this worker
    load = (f"import ctypes; ctypes.CDLL({str(tmp_path / 'libzzblas.so.0')!r}, "
            f"mode=ctypes.RTLD_GLOBAL); print(hasattr(ctypes.CDLL({str(lib)!r}), "
            f"'d_ocp_qp_ipm_solve'))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", load], capture_output=True, text=True)
    assert out.stdout.strip() == "True", out.stderr
    with pytest.raises(ValueError, match="must have the length"):
        qplibs.rename_sonames(lib, {"libzzhpm.so": "libfoo.so"})
    with pytest.raises(CpppmsError, match="not a 64-bit"):
        qplibs.sonames(CASADI / "include" / "hpipm_d_ocp_qp.h")


def test_the_selection_says_why(tmp_path, monkeypatch):
    monkeypatch.setenv("CPPPMS_CACHE", str(tmp_path))
    qplibs.qp_libraries.cache_clear()
    try:
        monkeypatch.setenv(qplibs.ENV, "fast")
        with pytest.raises(OptionError, match="'fast' is not one of: auto, generic, optimised"):
            qplibs.qp_libraries()
        monkeypatch.delenv(qplibs.ENV)
        libs = qplibs.qp_libraries()  # nothing installed in this cache
        assert libs.kind == "generic" and libs.target == "GENERIC"
        assert "not installed" in libs.reason and libs.package_dir is None
        with pytest.raises(CpppmsError, match="optimised, but the optimised libraries are not"):
            qplibs.qp_libraries("optimised")
        # a record whose build needs a feature this CPU lacks: CasADi's, with the reason
        root = qplibs._root(tmp_path)
        root.mkdir(parents=True)
        (root / "record.json").write_text(json.dumps(
            {"wheel": "w.whl", "version": "0", "sha256": "0" * 64, "target": "X64_TEST",
             "needs": ["AVX2", "NOSUCHFEATURE"]}))  # fmt: skip
        qplibs.qp_libraries.cache_clear()  # the selection is made once per process
        libs = qplibs.qp_libraries()
        assert libs.kind == "generic"
        assert "lacks NOSUCHFEATURE, which the X64_TEST build needs" in libs.reason
        with pytest.raises(CpppmsError, match="lacks NOSUCHFEATURE"):
            qplibs.qp_libraries("optimised")
        assert qplibs.qp_libraries("generic").reason == f"forced by {qplibs.ENV}=generic"
    finally:
        qplibs.qp_libraries.cache_clear()


@pytest.fixture(scope="module")
def optimised():
    """The optimised build, set up in the project's cache (downloaded once)."""
    if sys.platform != "linux":
        pytest.skip("the optimised build is set up on Linux only")
    if qplibs.installed() is None:
        try:
            qplibs.install()
        except CpppmsError as exc:  # no registry on this machine
            if "pip download" in str(exc):
                pytest.skip(str(exc))
            raise
    qplibs.qp_libraries.cache_clear()
    libs = qplibs.qp_libraries()
    if libs.kind != "optimised":
        pytest.skip(libs.reason)
    return libs


def test_install_records_the_build(optimised):
    record = qplibs.installed()
    assert record["target"] == optimised.target == "X64_INTEL_HASWELL"
    assert record["needs"] == ["AVX2", "FMA"] and "BSD-2-Clause" in record["licence"]
    for old, new in qplibs.RENAMED.items():
        names = qplibs.sonames(optimised.link_dir / new)
        assert names["soname"] == [new] and not set(names["needed"]) & set(qplibs.RENAMED)
        assert qplibs.sonames(optimised.package_dir / "lib" / old)["soname"] == [old]
    assert "optimised HPIPM/BLASFEO (X64_INTEL_HASWELL)" in optimised.describe()


RUN = textwrap.dedent(
    """
    import json, sys
    import casadi as ca
    import numpy as np

    def conic():  # the NMPC's QP through CasADi's HPIPM plugin (CasADi's libhpipm.so)
        from cpppms_ocp import CpppmsModel
        from cpppms_ocp.references import make_reference
        from mpc import simulate
        from mpc.nmpc import NMPCController

        model = CpppmsModel()
        ctrl = NMPCController(model, horizon=10, inner="none", qp_solver="hpipm",
                              generated_step=False, compile=False)
        assert ctrl.native is None
        res = simulate(model, ctrl, make_reference("circle"), 0.05, 1e-3, uncertainty="none")
        return np.asarray(res.U).tolist()

    def nmpc():  # the RTI step in C on the selected build, 30 samples of eq. 54
        from cpppms_ocp import CpppmsModel
        from cpppms_ocp.references import make_reference
        from mpc import simulate
        from mpc.nmpc import NMPCController

        model = CpppmsModel()
        tol = {f"qp_tol_{k}": float(sys.argv[3]) for k in ("stat", "eq", "ineq", "comp")}
        tight = {"qp_iter_max": 200, **tol} if float(sys.argv[3]) > 0 else {}
        ctrl = NMPCController(model, horizon=10, inner="none", qp_cond_horizon=int(sys.argv[2]),
                              **tight)
        plans = []
        run = ctrl.native.run
        def record():
            code = run()
            plans.append(ctrl.native.w.tolist())
            return code
        ctrl.native.run = record
        simulate(model, ctrl, make_reference("circle"), 0.3, 1e-3, uncertainty="none")
        return ctrl.native.libraries.kind, plans

    def preload(what):  # CasADi's generic libraries, renamed, loaded with RTLD_GLOBAL
        import ctypes, pathlib, shutil, tempfile
        from cpppms_ocp import qplibs

        here, tmp = pathlib.Path(ca.__file__).resolve().parent, pathlib.Path(tempfile.mkdtemp())
        blas = tmp / "libzzblasf.so.0"  # BLASFEO's symbols in the global scope
        shutil.copyfile(here / "libblasfeo.so.0", blas)
        qplibs.rename_sonames(blas, {"libblasfeo.so.0": "libzzblasf.so.0"})
        ctypes.CDLL(str(blas), mode=ctypes.RTLD_GLOBAL)
        if what == "soname":  # a generic HPIPM under the optimised copy's soname
            hp = tmp / "libcphpm.so"
            shutil.copyfile(here / "libhpipm.so", hp)
            qplibs.rename_sonames(hp, {"libhpipm.so": "libcphpm.so",
                                       "libblasfeo.so.0": "libzzblasf.so.0"})
            ctypes.CDLL(str(hp), mode=ctypes.RTLD_GLOBAL)

    first = sys.argv[1]
    if first in ("global", "soname"):
        preload(first)
        if first == "soname":
            from cpppms_ocp.errors import CpppmsError
            try:
                nmpc()
            except CpppmsError as exc:
                print(json.dumps({"error": str(exc)}))
                sys.exit(0)
    x = conic() if first == "casadi" else None
    kind, plans = nmpc()
    x = x if x is not None else conic()
    print(json.dumps({"kind": kind, "plans": plans, "x": x}))
    """
)


def _run(first, cond, kind, tol=0.0):
    env = {**os.environ, qplibs.ENV: kind}
    proc = subprocess.run([sys.executable, "-c", RUN, first, str(cond), str(tol)], env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.parametrize("cond", [5])  # partial condensing: where the HPIPM versions differ
def test_one_process_any_load_order(optimised, cond):
    """CasADi's HPIPM plugin (the NMPC's QP through ca.conic) and the step on the
    optimised build in one process, in both load orders: no crash; the plugin's
    closed loop is the same in every run; the step's plans are bitwise the same in
    both orders; against the generic build's (forced off by the variable), every
    applied input and the state it leads to agree to 1e-9, every state of every plan
    to 1e-8 (measured 3e-9), and the inputs of the plan's tail, which the cost
    determines weakly, to 1e-6 (measured 4e-7 for the last valve voltage; HPIPM's
    tolerances are 1e-5 to 1e-7); with the QP solved to 1e-12 on both builds every
    entry of every plan agrees to 1e-8."""
    generic = _run("casadi", cond, "generic")
    assert generic["kind"] == "generic"
    runs = []
    for first in ("casadi", "step"):
        got = _run(first, cond, "optimised")
        assert got["kind"] == "optimised"
        assert np.abs(np.subtract(got["x"], generic["x"])).max() < 1e-12
        a, b = np.array(got["plans"]), np.array(generic["plans"])
        assert a.shape == b.shape and a.shape[0] >= 30
        nx, nst = 14, 32  # a stage: the state, the 6 inputs, the 12 slacks
        d = np.abs(a - b)
        assert d[:, nx : nx + 6].max() < 1e-9 and d[:, nst : nst + nx].max() < 1e-9, first
        states = np.concatenate([d[:, k * nst : k * nst + nx] for k in range(11)], axis=1)
        assert states.max() < 1e-8, (first, states.max())
        assert d.max() < 1e-6, (first, d.max())  # the inputs of the horizon's tail
        runs.append(a)
    assert np.array_equal(runs[0], runs[1])
    # the tail's difference is HPIPM's tolerance: solved to 1e-12 on both builds, every
    # entry of every plan agrees to 1e-8 (measured 5e-11)
    a = np.array(_run("step", cond, "optimised", 1e-12)["plans"])
    b = np.array(_run("step", cond, "generic", 1e-12)["plans"])
    assert a.shape == b.shape and np.abs(a - b).max() < 1e-8, np.abs(a - b).max()


def test_a_second_install_keeps_an_intact_build_and_repairs_a_damaged_one(optimised, tmp_path):
    """Installing the same build again (another worker, another shell) leaves an intact
    folder where it is, so steps being built against it never see it missing; a
    damaged file is replaced."""
    qplibs.install(tmp_path)
    root = qplibs._root(tmp_path)
    lib = root / "renamed" / "libcphpm.so"
    inode = lib.stat().st_ino
    try:
        qplibs.install(tmp_path)
        assert lib.stat().st_ino == inode
        lib.write_bytes(lib.read_bytes()[:-1])
        qplibs.install(tmp_path)
        assert lib.stat().st_ino != inode
        assert lib.read_bytes() == (optimised.link_dir / "libcphpm.so").read_bytes()
    finally:
        qplibs.qp_libraries.cache_clear()


def test_a_foreign_build_in_the_process_is_refused_or_kept_out(optimised):
    """Another build's libraries loaded with RTLD_GLOBAL before the step: CasADi's
    generic BLASFEO (other soname, same symbols) does not take the optimised HPIPM's
    calls (the step's scope comes first, RTLD_DEEPBIND: the plans are bitwise those
    of a clean process; loaded without it they differ by 2e-11, the generic kernels);
    a generic HPIPM under the optimised copy's soname, which the loader would bind
    the step to (a crash in CI), is refused with the files named."""
    clean = _run("step", 5, "optimised")
    kept = _run("global", 5, "optimised")
    assert kept["kind"] == "optimised" and np.array_equal(kept["plans"], clean["plans"])
    refused = _run("soname", 5, "optimised")
    assert "libcphpm.so is already loaded in this process from" in refused["error"]
    assert str(optimised.link_dir / "libcphpm.so") in refused["error"]


@pytest.mark.slow
def test_the_package_on_the_optimised_build_builds_anywhere(optimised, tmp_path):
    """Exported with the optimised build for each condensing code path, copied
    elsewhere: builds with -Werror and runs its demo; lib/BUILD names the build."""
    from mpc.nmpc.export import export_nmpc

    built = None
    for cond in (5, 0):
        out = tmp_path / f"pkg{cond}"
        export_nmpc(out, options={"horizon": 10, "qp_cond_horizon": cond},
                    qp_libraries="optimised")  # fmt: skip
        moved = tmp_path / "elsewhere" / f"pkg{cond}"
        shutil.copytree(out, moved)
        shutil.rmtree(out)
        assert "X64_INTEL_HASWELL" in (moved / "lib" / "BUILD").read_text()
        assert qplibs.sonames(moved / "lib" / "libhpipm.so")["soname"] == ["libhpipm.so"]
        if built is not None:  # objects of byte-identical sources are reused (make: newer)
            for obj in built.glob("*.o"):
                src = obj.with_suffix(".c")
                if (moved / src.name).read_bytes() == src.read_bytes():
                    shutil.copy2(obj, moved / obj.name)
                    os.utime(moved / obj.name)
        make = subprocess.run(["make", "-j2", "-C", str(moved)], capture_output=True, text=True)
        assert make.returncode == 0, make.stderr[-3000:]
        assert "-Werror" in (moved / "Makefile").read_text()
        if built is not None:  # the condensing switch is in the RTI step, rebuilt
            assert "_rti.c" in make.stdout
        demo = subprocess.run([str(moved / "demo")], capture_output=True, text=True, timeout=300)
        assert demo.returncode == 0 and "QPs not optimal 0" in demo.stdout, demo.stdout[-500:]
        built = moved


CASADI_RUN = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    import casadi as ca
    import numpy as np
    from cpppms_ocp import CpppmsModel, qplibs
    from cpppms_ocp.references import make_reference
    from mpc import simulate
    from mpc.nmpc import NMPCController

    def conic():  # the NMPC's QP through CasADi's HPIPM plugin (its BLASFEO user)
        model = CpppmsModel()
        ctrl = NMPCController(model, horizon=10, inner="none", qp_solver="hpipm",
                              generated_step=False, compile=False)
        res = simulate(model, ctrl, make_reference("circle"), 0.05, 1e-3, uncertainty="none")
        return np.asarray(res.U).tolist()

    line = qplibs.casadi_blasfeo() if sys.argv[1] == "blasfeo-first" else None
    u = conic()
    line = line or qplibs.casadi_blasfeo()
    maps = [m.split()[-1] for m in Path("/proc/self/maps").read_text().splitlines()
            if m.rstrip().endswith("/libblasfeo.so.0")]
    own = str(Path(ca.__file__).resolve().parent / "libblasfeo.so.0")
    print(json.dumps({"line": line, "u": u, "maps": sorted(set(maps)), "own": own}))
    """
)


def test_casadis_plugins_get_the_optimised_blasfeo_only_when_first(optimised):
    """casadi_blasfeo() before CasADi's HPIPM plugin: the plugin runs on the optimised
    BLASFEO (CasADi's own is never mapped) and the closed loop's inputs are CasADi's
    generic build's; after the plugin: CasADi's stays, and the line says why."""
    if (
        shutil.which("patchelf") is None
        and not (optimised.package_dir / "casadi" / qplibs.CASADI_BLASFEO).exists()
    ):
        pytest.skip("patchelf is not on PATH (the copy with CasADi's soname needs it once)")

    def run(first, kind, fails=False):
        env = dict(os.environ, **{qplibs.ENV: kind})
        proc = subprocess.run([sys.executable, "-c", CASADI_RUN, first], env=env,
                              capture_output=True, text=True, timeout=600)  # fmt: skip
        if fails:
            assert proc.returncode != 0
            return proc.stderr
        assert proc.returncode == 0, proc.stderr[-2000:]
        return json.loads(proc.stdout.strip().splitlines()[-1])

    generic = run("blasfeo-first", "generic")
    assert generic["line"].startswith("CasADi's plugins: CasADi's generic BLASFEO (forced")
    assert generic["maps"] == [generic["own"]]
    fast = run("blasfeo-first", "auto")
    assert fast["line"].startswith("CasADi's plugins: optimised BLASFEO (X64_INTEL_HASWELL")
    assert fast["maps"] == [str(optimised.package_dir / "casadi" / qplibs.CASADI_BLASFEO)]
    assert qplibs.sonames(fast["maps"][0])["soname"] == [qplibs.CASADI_BLASFEO]
    np.testing.assert_allclose(fast["u"], generic["u"], rtol=0, atol=1e-7)
    late = run("conic-first", "auto")
    assert "CasADi's own was loaded before the optimised one could be" in late["line"]
    assert late["maps"] == [late["own"]]
    err = run("conic-first", "optimised", fails=True)
    assert f"CpppmsError: {qplibs.ENV}=optimised, but CasADi's own was loaded before" in err
