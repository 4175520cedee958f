"""Verdicts users can trust (issue 24): a solver's word honoured, Ctrl-C inside solver
calls, estimators refusing the impossible, every input checked against its range and
every CLI fault one line before the work."""

import csv
import os
import random
import signal
import subprocess
import sys
import textwrap
import time

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cpppms_ocp import Allocator, CpppmsModel, ModelInputError, OptionError, Status
from cpppms_ocp.allocation import METHODS, AllocationNLP, static_demand
from cpppms_ocp.cli import main
from cpppms_ocp.references import make_reference
from mpc import NMPCController
from mpc.estimation import ExtendedKalmanFilter, Measurement, Sensors
from mpc.nmpc.solvers import SampleSolve

MODEL = CpppmsModel()
HOME = MODEL.home
G = static_demand(MODEL, HOME)


def one_line_error(capsys, code, pattern, exit_code=2):
    err = capsys.readouterr().err.strip()
    assert code == exit_code and err.count("\n") == 0 and err.startswith("cpppms: error: "), err
    assert pattern in err, err


# ------------------------------------------------------------------ 1. the solver's word
class Refusing:
    """A CasADi solver whose answer is kept but whose ``stats()`` say it failed."""

    def __init__(self, solver, status="Infeasible_Problem_Detected"):
        self.solver, self.status = solver, status

    def __call__(self, *args, **kwargs):
        return self.solver(*args, **kwargs)

    def stats(self):
        return {**self.solver.stats(), "success": False, "return_status": self.status}


def test_a_user_nlp_the_solver_calls_infeasible_is_not_optimal():
    """T1 T2 <= -1 cannot hold (T >= 10 N): IPOPT says so, the point it returns
    balances the demand within the bounds, and the result is not optimal and names
    the constraint (it came back OPTIMAL, success = True)."""
    nlp = AllocationNLP(MODEL)
    nlp.minimize(ca.sumsqr(nlp.T - 80.0))
    nlp.subject_to(nlp.T[0] * nlp.T[1], ub=-1.0)
    res = Allocator.from_nlp(nlp).solve(HOME, np.zeros(4), G)
    assert res.status is not Status.OPTIMAL and not res.success
    assert "Infeasible_Problem_Detected" in res.message
    assert "constraint 1 (subject_to, in order) = 100 does not hold <= -1" in res.message


@pytest.mark.parametrize("kind", ["custom", "nlp", "qp"])
def test_a_solver_that_reports_failure_is_never_overruled(kind):
    """Each solver's own failure is kept: the same, good point reported with a
    failed status is not OPTIMAL (the allocator used to call it optimal whenever
    the point balanced the demand within the bounds)."""
    if kind == "custom":
        nlp = AllocationNLP(MODEL)
        nlp.minimize(ca.sumsqr(nlp.T - 80.0))
        alloc = Allocator.from_nlp(nlp)
        good = alloc.solve(HOME, np.zeros(4), G)
        alloc.backend._solver = Refusing(alloc.backend._solver)
    elif kind == "nlp":
        alloc = Allocator(MODEL, "nlp")
        good = alloc.solve(HOME, np.zeros(4), G)
        alloc.backend._nlp = Refusing(alloc.backend._nlp)
        alloc.backend._nlp_lv = Refusing(alloc.backend._nlp_lv)
    else:
        alloc = Allocator(MODEL, "qp", backend="qpoases")
        good = alloc.solve(HOME, np.zeros(4), G)
        fast = alloc.backend._qp_fast
        fast.stats = lambda: {"success": False, "return_status": "fake failure"}
        alloc.backend._lv = Refusing(alloc.backend._lv, "fake failure")
    assert good.status is Status.OPTIMAL
    res = alloc.solve(HOME, np.zeros(4), G)
    assert res.status is Status.SOLVER_FAILED and not res.success, res.message
    # the same point (the QP backend: its least-violation solve, regularised)
    np.testing.assert_allclose(res.tensions, good.tensions, atol=1e-2)


@pytest.mark.parametrize("method", METHODS)
def test_an_optimal_allocation_meets_what_was_posed(method):
    """Over random demands, every OPTIMAL result of every method balances the demand
    and keeps every bound; infeasible demands are never OPTIMAL."""
    rng = np.random.default_rng(24)
    alloc, p = Allocator(MODEL, method), MODEL.params
    for k in range(12):
        q = np.r_[rng.uniform(-0.3, 0.3, 3), rng.uniform(0.38, 0.42)]
        w = static_demand(MODEL, q) + rng.normal(0.0, 2.0 if k % 3 else 400.0, 4)
        r = alloc.solve(q, np.zeros(4), w)
        if r.status is Status.OPTIMAL:
            assert np.all(r.tensions >= p.f_min - 1e-6) and np.all(r.tensions <= p.f_max + 1e-6)
            assert p.P_min - 1e-3 <= r.pressure <= p.P_max + 1e-3
            assert r.residual_norm <= 1e-4 * max(1.0, np.abs(w).max())
        assert np.all(np.isfinite(r.tensions))


def test_the_nmpc_refuses_a_bad_time_or_state_and_keeps_its_plan():
    """A NaN time or a state out of range (dq = 1e6 rad/s) is refused by name before
    the plan is touched: the next samples plan as if it had not happened (a bad
    sample used to leave four samples planning the bounds, all 'optimal')."""
    nod = make_reference("nod")
    runs = []
    for bad in (False, True):
        nmpc = NMPCController(MODEL, horizon=8, compile=False, inner="none")
        x = np.concatenate([*nod(0.0)[:2], [3e5]])
        cmds = [nmpc.step(0.0, x, nod)]
        if bad:
            with pytest.raises(ModelInputError, match=r"t = nan s must be a finite real number"):
                nmpc.step(float("nan"), x, nod)
            with pytest.raises(ModelInputError, match=r"x\[4:8\] \(dq\)\[0\] = 1e\+06"):
                nmpc.step(0.01, np.r_[x[:4], 1e6, x[5:]], nod)
        cmds += [nmpc.step(0.01 * k, x, nod) for k in (1, 2, 3)]
        runs.append(cmds)
    for a, b in zip(*runs):
        assert a.status is b.status is Status.OPTIMAL
        np.testing.assert_allclose(a.tensions, b.tensions, rtol=1e-9)


def test_the_nmpc_reports_its_solvers_failure():
    """A sample whose solver failed is reported so on the command, never optimal."""
    nmpc = NMPCController(MODEL, horizon=8, compile=False, inner="none")
    nod = make_reference("nod")
    x = np.concatenate([*nod(0.0)[:2], [3e5]])
    nmpc.step(0.0, x, nod)
    solve = nmpc.solver.solve

    def failing(*args):
        good = solve(*args)
        return SampleSolve(good.w, good.iterations, Status.SOLVER_FAILED, "fake", True)

    nmpc.solver.solve = failing
    cmd = nmpc.step(0.01, x, nod)
    assert cmd.status is Status.SOLVER_FAILED and nmpc.stats[-1].message == "fake"


@settings(max_examples=30, deadline=None)
@given(
    t=st.one_of(st.just(float("nan")), st.just(float("inf")), st.just(-float("inf")),
                st.complex_numbers(allow_nan=False, min_magnitude=1.0), st.text(max_size=3)),
)  # fmt: skip
def test_property_the_nmpc_step_refuses_a_time_that_is_not_one(t):
    with pytest.raises(ModelInputError, match=r"^t = "):
        NMPC.step(t, NMPC_X, make_reference("nod"))


@settings(max_examples=30, deadline=None)
@given(
    ref=st.lists(
        st.one_of(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0,
                           max_size=6), st.just(None)),
        min_size=0, max_size=4,
    )
)  # fmt: skip
def test_property_the_nmpc_step_refuses_a_bad_reference(ref):
    ok = len(ref) == 3 and all(
        r is not None and len(r) == 4 and np.all(np.isfinite(r)) for r in ref
    )
    if ok:
        return
    with pytest.raises(ModelInputError):
        NMPC.step(0.0, NMPC_X, tuple(ref))


NMPC = NMPCController(MODEL, horizon=4, compile=False, inner="none")
NMPC_X = np.r_[HOME, np.zeros(4), 3e5]


# ------------------------------------------------------------------ 3. estimators
EKF = ExtendedKalmanFilter(MODEL, compile=False)
X0 = np.r_[HOME, np.zeros(4), 3e5]
THETA = np.array(MODEL.winch_angles(HOME, np.zeros(4), np.full(5, 105.0)).full()).ravel()
Y0 = Sensors(MODEL).measure(0.0, X0, THETA)


@settings(max_examples=60, deadline=None)
@given(
    index=st.integers(0, 12),
    value=st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.sampled_from([1e6, -1e5, 5.0, 100.0, -3.0, 1e300, -1e300]),
    ),
)
def test_property_an_impossible_reading_is_refused_and_the_estimate_stays_sane(index, value):
    """One reading set to any value: the update never raises; a reading outside
    its sensor's range (infinite included) is REJECTED (left out), a NaN is a missing
    reading (not used, not refused); whatever the status, the estimate is finite and
    inside the model's range (load cells at 1e6 N gave beta = 33.6 rad, then
    1e14..1e19 on the next good sample)."""
    EKF.reset(X0)
    y = EKF.measurement_vector(Y0)[1].copy()
    y[index] = value
    m = Measurement(
        t=0.0, theta=THETA, tensions=y[:5], h1=y[5], pressure=y[6], orientation=y[7:10],
        body_rates=y[10:13],
    )  # fmt: skip
    name, unit, lo, hi = EKF.reading_ranges()[index]
    report = EKF.update(THETA, np.zeros(5), 0.0, m)
    refused = not np.isnan(value) and not lo <= value <= hi
    if refused:
        assert report.status is Status.REJECTED and name in report.message
    else:
        assert report.status is Status.OPTIMAL
    assert report.used == 13 - (refused or np.isnan(value))
    assert np.all(np.isfinite(report.state))
    MODEL.check_x(report.state)  # in the model's range, whatever was read
    after = EKF.update(THETA, np.zeros(5), 0.0, Y0)  # the next good sample
    assert np.all(np.isfinite(after.state))
    if refused:  # nothing of the reading was taken: the estimate is as before
        assert after.status is Status.OPTIMAL and np.abs(after.state[:4] - X0[:4]).max() < 1e-3


def test_the_rig_filter_takes_no_sensor_name():
    with pytest.raises(OptionError, match=r"sensors = 'rig' must be a RigSensorOptions"):
        ExtendedKalmanFilter(MODEL, sensors="rig")
    with pytest.raises(ModelInputError, match=r"theta must have shape \(5,\)"):
        Sensors(MODEL, "rig").measure(0.0, X0, np.zeros(3))


# ------------------------------------------------------------------ 5. the NLP builder
@settings(max_examples=40, deadline=None)
@given(
    lb=st.one_of(st.floats(allow_nan=True), st.none()),
    ub=st.one_of(st.floats(allow_nan=True), st.none()),
)
def test_property_constraint_bounds_are_checked_when_posed(lb, ub):
    nlp = AllocationNLP(MODEL)
    kw = {k: v for k, v in (("lb", lb), ("ub", ub)) if v is not None}
    lo, hi = kw.get("lb", -np.inf), kw.get("ub", np.inf)
    good = not (np.isnan(lo) or np.isnan(hi)) and lo <= hi and lo < np.inf and hi > -np.inf
    if good:
        nlp.subject_to(nlp.T[0], **kw)
    else:
        with pytest.raises(OptionError, match=r"constraint 1: "):
            nlp.subject_to(nlp.T[0], **kw)


def test_a_foreign_symbol_or_an_mx_expression_is_named():
    nlp = AllocationNLP(MODEL)
    with pytest.raises(OptionError, match=r"uses symbol\(s\) \['z'\] of no variable"):
        nlp.subject_to(ca.SX.sym("z") * nlp.T[0], ub=1.0)
    with pytest.raises(OptionError, match="must be a CasADi SX expression"):
        nlp.minimize(ca.MX.sym("m"))
    with pytest.raises(OptionError, match=r"variable 'v': lb = 2 > ub = 1"):
        nlp.variable("v", lb=2.0, ub=1.0)


def test_a_complex_or_out_of_range_input_is_refused():
    alloc = Allocator(MODEL)
    with pytest.raises(ModelInputError, match=r"w = .* must be real, not complex"):
        alloc.solve(HOME, np.zeros(4), np.array([1j, 0, 0, 19.62]))
    with pytest.raises(ModelInputError, match=r"alpha = 4 rad is outside the valid range"):
        alloc.solve(np.r_[4.0, 0.0, 0.0, 0.4], np.zeros(4), G)


# ------------------------------------------------------------------ 4, 6, 7. the CLI
def cli(*args):
    return main([*map(str, args)])


def test_outputs_in_the_way_are_refused_before_any_run(capsys, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "runs").write_text("a file where the runs go")
    t0 = time.perf_counter()
    one_line_error(capsys, cli("compare", "--out", tmp_path / "a"), "is a file where a folder goes")
    (tmp_path / "b" / "table.md").mkdir(parents=True)
    one_line_error(capsys, cli("compare", "--out", tmp_path / "b"), "is a folder where a file goes")
    (tmp_path / "c" / "summary.md").mkdir(parents=True)
    one_line_error(
        capsys, cli("montecarlo", "--out", tmp_path / "c", "--runs", "1"), "where a file goes"
    )
    assert time.perf_counter() - t0 < 5.0  # refused before any run


@pytest.mark.parametrize(
    "args, pattern",
    [
        (("compare", "--t-final", "1e7"), "t_final = 10000000 s must be in (0, 3600] s"),
        (("compare", "--t-settle", "1e9"), "t_settle = 1000000000 s must be in [0, 60] s"),
        (("compare", "--controllers", ""), "names no controller"),
        (("allocate", "--backend", "osqp"), "--backend osqp needs --method qp"),
        (("allocate", "--pose", "4", "0", "0", "0.4"), "alpha = 4 rad is outside"),
        (("allocate", "--wrench", "1e300", "0", "0", "0"), "is out of range"),
        (("stiffness", "--grid", "1", "1", "1"), "--grid: 1 must be >= 2"),
        (("design", "--n", "2"), "--n: 2 must be >= 3"),
    ],
)
def test_a_bad_input_is_one_line(capsys, args, pattern):
    with pytest.raises(SystemExit) if "--grid" in args or "--n" in args else _nothing():
        code = cli(*args)
    if "--grid" in args or "--n" in args:
        code = 2
    one_line_error(capsys, code, pattern)


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_empty_files_and_impossible_parameters_are_refused(capsys, tmp_path):
    empty = tmp_path / "empty.toml"
    empty.write_text("# nothing\n")
    one_line_error(capsys, cli("compare", "--config", empty), "is empty: it sets nothing")
    perturb = tmp_path / "perturb.toml"
    perturb.write_text("[perturb]\n")
    one_line_error(
        capsys,
        cli("montecarlo", "--out", tmp_path / "mc", "--runs", "1", "--perturb", perturb),
        "[perturb] is empty: it perturbs no parameter",
    )
    big = tmp_path / "big.toml"
    big.write_text("[params]\nm_u = 1e300\n")
    one_line_error(capsys, cli("info", "--config", big), "m_u = 1e+300 kg must be in (0, 1000] kg")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(os.urandom(4000))
    junk.with_suffix(".json").write_text("{}")
    one_line_error(capsys, cli("animate", junk, "--out", tmp_path / "a.gif"), "not an NPZ archive")


def test_a_full_disk_is_one_line(capsys, tmp_path, monkeypatch):
    """A write that fails (here: the disk full at the first figure) ends in one line,
    exit 1, no traceback; the files written before it are whole (atomic)."""
    import errno

    import analysis.plots as plots

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "fig11.png"))

    monkeypatch.setattr(plots, "save_figure", full)
    code = cli("compare", "--t-final", "0.2", "--controllers", "pd (tuned)", "--quiet",
               "--out", tmp_path / "out")  # fmt: skip
    one_line_error(capsys, code, "No space left on device", exit_code=1)
    assert (tmp_path / "out" / "table.md").read_text().startswith("| metric")


def test_the_newcomers_cli(capsys, tmp_path):
    from cpppms_ocp import __version__
    from cpppms_ocp.cli import build_parser

    with pytest.raises(SystemExit) as exit_:
        cli("--version")
    assert exit_.value.code == 0 and capsys.readouterr().out.strip() == f"cpppms {__version__}"
    sub = next(a for a in build_parser()._actions if a.dest == "command").choices
    undocumented = [
        (cmd, a.option_strings or a.dest)
        for cmd, p in sub.items()
        for a in p._actions
        if a.dest != "help" and not a.help
    ]
    assert not undocumented
    assert "ALPHA BETA GAMMA H1" in sub["stiffness"].format_help()
    # an honest count: every file in the folder
    assert cli("compare", "--t-final", "0.1", "--controllers", "pd (tuned)", "--quiet",
               "--no-figures", "--out", tmp_path) == 0  # fmt: skip
    written = int(capsys.readouterr().out.rsplit("written ", 1)[1].split()[0])
    assert written == sum(1 for f in tmp_path.rglob("*") if f.is_file())


def test_a_failed_runs_error_cell_is_one_line(tmp_path):
    from mpc.montecarlo import run_montecarlo

    bad = [{"key": "boom", "controller": "broken", "seed": 0, "fail": "injected\nsecond line"}]
    res = run_montecarlo({}, 1, tmp_path, extra_tasks=bad)
    rows = list(csv.DictReader((tmp_path / "runs.csv").open()))
    assert rows[0]["error"] == "RuntimeError: injected" and res.status is Status.ERROR


# ------------------------------------------------------------------ 2. Ctrl-C
LOOP = textwrap.dedent(
    """
    import faulthandler
    import signal
    import sys
    import numpy as np
    from cpppms_ocp import Allocator, CpppmsModel
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # the test's post-mortem
    model = CpppmsModel()
    alloc = Allocator(model, sys.argv[1])
    w = np.array([60.0, -60.0, 40.0, 600.0])  # infeasible: the least-violation solve
    print("ready", flush=True)
    try:
        while True:
            alloc.solve(model.home, np.zeros(4), w)
    except KeyboardInterrupt:
        sys.exit(130)
    """
)


def _interrupt(cmd, delay, cwd):
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=cwd)  # fmt: skip
    if cmd[1] == "-c":
        line = proc.stdout.readline().strip()
        if line != "ready":  # it ended before its loop began: say how
            proc.kill()
            _, err = proc.communicate()
            raise AssertionError(
                f"child ended before its loop ({line!r}, code {proc.returncode}): {err[-3000:]}"
            )
    time.sleep(delay)
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        if cmd[1] == "-c":  # where it hangs: every thread's stack on stderr
            proc.send_signal(signal.SIGUSR1)
            time.sleep(0.5)
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, time.perf_counter() - t0, err


@pytest.mark.slow
def test_ctrl_c_ends_every_command_within_a_second(tmp_path):
    """20 interrupts at random moments of an allocation loop on infeasible demands
    (DAQP's least violation, IPOPT) and 20 of `cpppms compare`: each ends within 1 s
    with exit code 130 (CasADi turned a Ctrl-C inside a solver into a failed solve,
    and loops ran on: 4 of 4 and 3 of 3 tries)."""
    rng = random.Random(24)
    for i in range(20):
        method = "realtime" if i % 2 else "nlp"
        code, dt, err = _interrupt([sys.executable, "-c", LOOP, method], rng.uniform(0.0, 1.0),
                                   tmp_path)  # fmt: skip
        # a message string, not a tuple: pytest prints it whole (the child's stack)
        assert code == 130 and dt < 1.0, f"{method}: exit {code} after {dt:.2f} s\n{err[-6000:]}"
    for i in range(20):
        cmd = ["cpppms", "compare", "--t-final", "2", "--quiet", "--out", str(tmp_path / f"c{i}")]
        code, dt, err = _interrupt(cmd, rng.uniform(0.0, 4.0), tmp_path)
        assert code == 130 and dt < 1.0, (i, code, dt, err[-400:])
        assert err.strip().splitlines()[-1] == "cpppms: interrupted" and "Traceback" not in err


def test_the_mhe_refuses_an_orientation_of_100_rad():
    from mpc.estimation import MovingHorizonEstimator, open_loop_rig

    rig = open_loop_rig(MODEL, 16, seed=3)
    mhe = MovingHorizonEstimator(MODEL, horizon=3, compile=False)
    mhe.reset(rig.x0)
    for k, r in enumerate(rig.samples):
        y = r.measurement
        if k == 8:
            y = Measurement(**{**y.__dict__, "orientation": np.array([100.0, 0.0, 0.0])})
        report = mhe.update(r.theta, r.dtheta, 0.0, y)
        assert (report.status is Status.REJECTED) == (k == 8), (k, report.message)
        assert abs(report.state[0]) < 0.01  # the estimate never takes the reading
        if k == 8:
            assert "IMU alpha reads 100 rad, outside its range" in report.message


def test_a_long_compile_is_announced(caplog):
    import logging

    from cpppms_ocp import compiled

    logger = logging.getLogger("cpppms_ocp.compile")
    logger.addHandler(caplog.handler)  # the CLI's own handler may stop propagation
    try:
        with caplog.at_level(logging.INFO, logger="cpppms_ocp.compile"):
            compiled._announce("small", 1000)
            compiled._announce("cpppms_nmpc", 90000)
    finally:
        logger.removeHandler(caplog.handler)
    assert [r.getMessage() for r in caplog.records] == [
        "compiling cpppms_nmpc (90000 lines of C), about 30 s, once: the cache keeps it"
    ]


def test_an_interrupt_in_the_import_machinery_is_deferred():
    """A SIGINT landing in importlib's frames or a WeakSet's (weakref callbacks, where
    Python prints a raised KeyboardInterrupt as "Exception ignored" and drops it) is
    delivered again 5 ms later instead; one in the project's own code is raised."""
    import types

    from cpppms_ocp import interrupts

    saved = dict(interrupts._state)
    try:
        interrupts._state.update(tripped=False, grace=None, timer=None, first=None,
                                 announced=False, again=None)  # fmt: skip
        code = types.SimpleNamespace(co_filename="<frozen importlib._bootstrap>", co_name="cb")
        interrupts._handler(signal.SIGINT, types.SimpleNamespace(f_code=code))  # no raise
        assert interrupts._state["again"] is not None and interrupts._state["tripped"]
        interrupts._cancel_redelivery()
        assert interrupts._state["again"] is None
        # a WeakSet's callback, where one landed in 1 of 20 interrupted compares:
        # deferred even past the window (a teardown runs many in a row)
        import _weakrefset

        interrupts._state["first"] = time.monotonic() - 1.0
        weak = types.SimpleNamespace(co_filename=_weakrefset.__file__, co_name="_remove")
        interrupts._handler(signal.SIGINT, types.SimpleNamespace(f_code=weak))  # no raise
        assert interrupts._state["again"] is not None
        interrupts._cancel_redelivery()
        ours = types.SimpleNamespace(co_filename=interrupts.__file__, co_name="check")
        with pytest.raises(KeyboardInterrupt):
            interrupts._handler(signal.SIGINT, types.SimpleNamespace(f_code=ours))
    finally:
        interrupts._cancel_redelivery()
        interrupts._state.clear()
        interrupts._state.update(saved)


def test_an_acceptable_stop_is_not_convergence():
    # known answers: CasADi reports IPOPT's acceptable stop as success
    from cpppms_ocp.results import acceptable_stop, converged

    assert converged({"success": True, "return_status": "Solve_Succeeded"})
    stop = {"success": True, "return_status": "Solved_To_Acceptable_Level"}
    assert acceptable_stop(stop) and not converged(stop)
    assert not converged({"success": False, "return_status": "Maximum_Iterations_Exceeded"})
    assert not converged({})


def test_an_allocation_nlp_stopped_at_ipopts_acceptable_level_is_not_optimal():
    # IPOPT made to stop at its acceptable level (tol out of reach, one acceptable
    # iterate enough): a solver failure saying so, not an optimum; strict raises
    opts = {"acceptable_iter": 1, "acceptable_tol": 1e3, "tol": 1e-30}
    alloc = Allocator(MODEL, "nlp", ipopt_options=opts)
    res = alloc.solve(HOME, np.zeros(4), G, strict=False)
    assert res.status is Status.SOLVER_FAILED
    assert "Solved_To_Acceptable_Level" in res.message and "not converged" in res.message
    with pytest.raises(Exception, match="Solved_To_Acceptable_Level"):
        alloc.solve(HOME, np.zeros(4), G, strict=True)
    # without it the same demand is solved to tol
    assert Allocator(MODEL, "nlp").solve(HOME, np.zeros(4), G).status is Status.OPTIMAL


def test_the_nmpc_ipopt_mode_does_not_call_an_acceptable_stop_optimal():
    # the sample's IPOPT replaced by one that reports its acceptable stop
    ctrl = NMPCController(MODEL, mode="ipopt", horizon=4, inner="none", compile=False)
    solver, ocp = ctrl.solver, ctrl.ocp

    class Acceptable:
        def __call__(self, **kw):
            return {"x": ca.DM(kw["x0"]), "lam_g": ca.DM.zeros(len(ocp.lbg)),
                    "lam_x": ca.DM.zeros(ocp.nw)}  # fmt: skip

        def stats(self):
            return {"success": True, "return_status": "Solved_To_Acceptable_Level",
                    "iter_count": 7}  # fmt: skip

    solver._nlp = Acceptable()
    out = solver.solve(np.zeros(ocp.nw), np.zeros(1), ocp.lbw, ocp.ubw)
    assert out.status is Status.SOLVER_FAILED and out.iterations == 7
    assert out.message.startswith("Solved_To_Acceptable_Level: IPOPT's looser acceptable")
    assert "not converged to nlp_tol = 1e-06" in out.message
