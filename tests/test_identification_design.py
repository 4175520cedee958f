"""Optimal experiment design (mpc.identification.design): the sensitivities against
finite differences of the discretised trajectory, the criteria against numpy, the
bounds of a solved design, its files as the other commands read them, bad options."""

import numpy as np
import pytest

from cpppms_ocp import CpppmsModel, OptionError, Params
from cpppms_ocp.errors import ModelInputError
from cpppms_ocp.results import Status
from mpc.estimation.sensors import RigSensorOptions
from mpc.identification import load_commands, parameter_set
from mpc.identification.design import (
    DesignOptions,
    _criterion_function,
    _guess_commands,
    _Transcription,
    design_excitation,
)

NOMINAL = Params()
SMALL = {"duration": 1.0, "intervals": 6, "degree": 2, "compile": False}


def _transcription(params, names, **options):
    pars = parameter_set(names, params)
    opts = DesignOptions(**{**SMALL, **options})
    return _Transcription(params, pars, opts, RigSensorOptions()), pars


def test_the_sensitivities_are_the_derivatives_of_the_discretised_trajectory():
    """S = dx/d delta of the collocation trajectory: central differences of the same
    commands' trajectories at the parameters moved by +-1e-4 (relative) agree to
    1e-4 of each state's largest entry, for a model field of the ODE (A_e) and one
    of the force laws (a)."""
    names = "a,A_e"
    tr, pars = _transcription(NOMINAL, names)
    theta0 = tr.rest_theta()
    v, U = _guess_commands(tr, 3)
    v, U = 0.2 * v, 0.2 * U
    w = tr.simulate_guess(v, U, theta0)
    N, ns, nstage = tr.N, tr.ns, tr.nstage
    nodes = np.vstack([w[k * nstage : k * nstage + ns] for k in range(N)] + [w[-ns:]])
    S = (nodes * tr.sc)[:, 14:].reshape(N + 1, len(pars), 9).transpose(0, 2, 1)
    eps = 1e-4
    for j, p in enumerate(pars):
        xs = []
        for sign in (1, -1):
            moved = NOMINAL.replace(**{p.name: p.nominal + sign * eps * p.display})
            tm, _ = _transcription(moved, names)
            wm = tm.simulate_guess(v, U, theta0)
            xs.append(np.vstack([wm[k * nstage : k * nstage + 9] for k in range(N)]
                                + [wm[-ns:][:9]]) * tm.sc[:9])  # fmt: skip
        fd = (xs[0] - xs[1]) / (2 * eps)
        scale = np.abs(fd).max(axis=0) + 1e-12
        assert np.abs(fd).max() > 0, p.name
        assert np.all(np.abs(S[:, :, j] - fd).max(axis=0) <= 1e-4 * scale + 1e-9), p.name


@pytest.mark.parametrize("criterion", ["D", "A", "E"])
def test_the_criteria_are_kiefers(criterion):
    rng = np.random.default_rng(5)
    M = rng.normal(size=(4, 4))
    F = M @ M.T + 4 * np.eye(4)
    got = float(_criterion_function(4, criterion, 8)(F))
    lam = np.linalg.eigvalsh(F)
    expected = {
        "D": -np.log(lam).sum() / 4,
        "A": np.log((1 / lam).sum()),
        "E": np.log((lam**-8.0).sum()) / 8,
    }[criterion]
    assert got == pytest.approx(expected, rel=1e-10)


@pytest.fixture(scope="module")
def small_design():
    # judged open loop (check "commands"): the tests below show that check's verdict
    return design_excitation("a,b,A_e", duration=1.0, intervals=6, max_iter=150,
                             compile=False, criterion_change=1e-3, w_smooth=0.0,
                             check="commands")  # fmt: skip


@pytest.fixture(scope="module")
def tracked_design():
    # the same design judged as a rig runs it (the default check, "tracked")
    return design_excitation("a,b,A_e", duration=1.0, intervals=6, max_iter=150,
                             compile=False, criterion_change=1e-3, w_smooth=0.0)  # fmt: skip


def test_a_design_keeps_its_bounds_and_raises_the_information(small_design):
    """Solved by IPOPT (every row within 1e-8 of its bounds): the tensions, pressure
    and inputs inside their margins at every node, the start and end at rest, and
    more information than the starting multisine (the criterion below its value
    there); the simulator's check decides the verdict (this grid of 0.17 s is too
    coarse for the cables' modes: the simulator leaves the design, and says so)."""
    d = small_design
    assert d.check, d.message
    assert (d.status is Status.OPTIMAL) == d.check["ok"]
    if not d.check["ok"]:
        assert d.message.startswith("the simulator leaves the design")
    tr, _ = _transcription(NOMINAL, "a,b,A_e", intervals=6)
    o = d.options
    U_max = (1 - o.input_margin) * NOMINAL.U_max
    assert np.abs(d.U).max() <= U_max + 1e-9
    assert np.abs(d.v).max() <= (1 - o.input_margin) * o.v_max + 1e-9
    P = d.x[:, 8]
    assert P.min() >= NOMINAL.P_min + o.pressure_margin - 1e-6
    assert P.max() <= NOMINAL.P_max - o.pressure_margin + 1e-6
    assert np.allclose(d.x[0, 4:8], 0) and np.allclose(d.x[-1, 4:8], 0, atol=1e-9)
    assert np.allclose(d.x[-1, :4], d.x[0, :4], atol=1e-9)
    assert np.all(np.isfinite(d.predicted_intervals)) and np.all(d.predicted_intervals > 0)
    # the predicted intervals are the Fisher information's
    Finv = np.linalg.inv(d.fisher)
    assert np.allclose(d.predicted_intervals, 1.96 * np.sqrt(np.diag(Finv)))
    theta0 = tr.rest_theta()
    v0, U0 = _guess_commands(tr, 0)
    w0 = tr.simulate_guess(v0, U0, theta0)
    F0 = np.asarray(tr.F_fn(w0))
    scale = np.trace(F0) / 3
    crit = _criterion_function(3, "D", 8)
    assert float(crit(d.fisher / scale)) < float(crit(F0 / scale))


def test_a_designs_files_are_what_record_and_the_references_read(small_design, tmp_path):
    from cpppms_ocp.references import make_reference

    files = small_design.save(tmp_path)
    assert {p.split("/")[-1] for p in files} >= {"commands.csv", "plan.npz", "design.json"}
    played = load_commands(tmp_path / "commands.csv")
    t, cmd = small_design.commands()
    assert np.allclose(played.t, t) and np.allclose(played.commands, cmd)
    assert played.channel("pressure")[0] == pytest.approx(small_design.x[0, 8])
    if small_design.status is not Status.OPTIMAL:  # a plan is read only when it holds
        with pytest.raises(ModelInputError, match="status is 'solver_failed', not 'optimal'"):
            make_reference("plan", file=str(tmp_path), t_step=0.0)
        return
    ref = make_reference("plan", file=str(tmp_path), t_step=0.0)
    q, dq, _ = ref(0.5)
    k = int(np.argmin(np.abs(small_design.t - 0.5)))
    assert np.allclose(q, small_design.x[k, :4], atol=1e-9)


def test_bad_design_options_name_the_valid_values():
    with pytest.raises(OptionError, match="D, A, E"):
        DesignOptions(criterion="G")
    with pytest.raises(OptionError, match="tracked, commands"):
        DesignOptions(check="open")
    with pytest.raises(OptionError, match="intervals"):
        design_excitation("a", intervals=2, compile=False)
    with pytest.raises(OptionError, match="nonsense"):
        design_excitation("a", nonsense=1, compile=False)
    with pytest.raises(OptionError, match="not a parameter|no parameter|unknown"):
        design_excitation("a,zeta", compile=False)
    with pytest.raises(OptionError, match="tension_margin"):
        design_excitation("a", tension_margin=200.0, compile=False)
    with pytest.raises(OptionError, match=r"row_tol = 0.5 must be in \(0, 0.01\]"):
        DesignOptions(row_tol=0.5)


def test_cpppms_excite_writes_a_design_or_says_why_not(tmp_path):
    """The CLI: a short design's files and its verdict line (exit 0 only when it is
    optimal and the simulator keeps it); a bad parameter ends in one line, exit 2,
    nothing written."""
    import subprocess

    out = tmp_path / "d"
    proc = subprocess.run(["cpppms", "excite", "--params", "A_e", "--duration", "0.5",
                           "--intervals", "6", "--max-iter", "40", "--no-compile",
                           "--out", str(out)],
                          capture_output=True, text=True)  # fmt: skip
    assert proc.returncode in (0, 1), proc.stderr
    assert "D-optimal excitation of 0.5 s" in proc.stdout
    import json

    status = json.loads((out / "design.json").read_text())["status"]
    assert (proc.returncode == 0) == (status == "optimal")
    for f in ("commands.csv", "plan.npz", "plan.json", "design.md"):
        assert (out / f).is_file()
    bad = subprocess.run(["cpppms", "excite", "--params", "A_e,zeta", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "zeta" in bad.stderr
    assert not (tmp_path / "x").exists()


def test_strict_raises_when_the_simulator_leaves_the_design(small_design):
    """strict follows the final verdict, the simulator check included."""
    from cpppms_ocp.errors import SolverError

    if small_design.status is Status.OPTIMAL:
        pytest.skip("this design holds on the simulator")
    with pytest.raises(SolverError, match="the simulator leaves the design"):
        design_excitation("a,b,A_e", duration=1.0, intervals=6, max_iter=150, compile=False,
                          criterion_change=1e-3, w_smooth=0.0, check="commands",
                          strict=True)  # fmt: skip


def test_a_tracked_design_keeps_the_bounds_and_plays_its_valve_voltage(tracked_design, tmp_path):
    """The default verdict runs the design as a rig does: the NMPC tracks its pose with
    the winches while the valve plays its voltage. The 0.17 s grid that fails open loop
    holds tracked (tensions and pressure in their bounds, the pose within 5 mm/5 mrad
    of the design); the valve gets exactly the design's voltage; ``cpppms record
    --excitation`` records that run, its U column the design's."""
    import subprocess

    from cpppms_ocp import CpppmsModel, make_reference
    from mpc import PDController, simulate
    from mpc.identification import ValveExcitation, load_record

    d = tracked_design
    assert d.status is Status.OPTIMAL, d.message
    assert d.check["mode"] == "tracked" and d.check["ok"]
    lo, hi = d.check["tension"]
    assert NOMINAL.f_min <= lo and hi <= NOMINAL.f_max
    assert max(d.check["pose_deviation"]) <= 5e-3
    # the wrapper: the inner controller's winch command, the design's voltage
    model = CpppmsModel()
    run = d.excitation(PDController(model))
    assert isinstance(run, ValveExcitation) and run.sample_time is None
    res = simulate(model, run, d.reference(), 0.3, 1e-3, uncertainty="none", x0=d.x[0])
    t, cmd = d.commands()
    k = np.searchsorted(t, np.asarray(res.t) + 1e-9, side="right") - 1
    np.testing.assert_array_equal(np.asarray(res.U), cmd[k, 10])
    assert np.ptp(res.U) > 1.0  # the design moves the valve
    with pytest.raises(ModelInputError, match="U has 2 values, t 3"):
        ValveExcitation(PDController(model), [0.0, 0.1, 0.2], [1.0, 2.0])
    with pytest.raises(ModelInputError, match="row 1 is nan"):
        ValveExcitation(PDController(model), [0.0, 0.1], [1.0, np.nan])
    with pytest.raises(TypeError, match="Controller"):
        ValveExcitation(object(), [0.0], [0.0])
    # the files: the reference of the whole experiment, the CLI's record
    d.save(tmp_path / "design")
    ref = make_reference("plan", file=str(tmp_path / "design"), t_step=0.0)
    q, _, _ = ref(0.5)
    k = int(np.argmin(np.abs(d.t - 0.5)))
    np.testing.assert_allclose(q, d.x[k, :4], atol=1e-9)
    out = tmp_path / "rec"
    proc = subprocess.run(["cpppms", "record", "--excitation", str(tmp_path / "design"),
                           "--controller", "pd", "--sensors", "ideal", "--param-error", "0",
                           "--out", str(out)], capture_output=True, text=True,
                          timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "along the excitation of" in proc.stdout
    rec = load_record(out / "record.csv")
    assert rec.metadata["reference"] == "excitation"
    k = np.searchsorted(t, rec.t - rec.t[0] + 1e-9, side="right") - 1
    np.testing.assert_array_equal(rec.commands[:, 10], cmd[np.clip(k, 0, t.size - 1), 10])
    folder = tmp_path / "design"
    both = subprocess.run(["cpppms", "record", "--excitation", str(folder), "--commands",
                           str(folder / "commands.csv"), "--out", str(tmp_path / "x")],
                          capture_output=True, text=True)  # fmt: skip
    assert both.returncode == 2 and both.stderr.count("\n") == 1 and "exclude" in both.stderr


def test_a_periodic_designs_reference_and_plan_cover_every_period():
    """``reference()`` and ``plan.npz`` run the whole experiment: the period's nodes
    repeated ``periods`` times, one node shared at each joint."""
    from cpppms_ocp.references import make_reference
    from mpc.identification.design import ExcitationDesign

    rng = np.random.default_rng(4)
    t = np.linspace(0.0, 0.5, 6)
    x = np.tile(np.r_[0.0, 0.0, 0.0, 0.25, np.zeros(4), 3e5], (6, 1))
    x[1:-1, :4] += 0.01 * rng.standard_normal((4, 4))
    d = ExcitationDesign(status=Status.OPTIMAL, t=t, x=x, theta=np.zeros((6, 5)),
                         v=np.zeros((5, 5)), U=np.ones(5), ddq=np.zeros((6, 4)),
                         options=DesignOptions(duration=1.5, periods=3))  # fmt: skip
    ref = d.reference()
    for k in range(3):
        for j in range(6):
            q, dq, _ = ref(k * 0.5 + t[j])
            np.testing.assert_allclose(q, x[j, :4], atol=1e-12)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        d.save(tmp)
        with np.load(f"{tmp}/plan.npz") as plan:
            assert plan["t"].size == 16 and plan["t"][-1] == pytest.approx(1.5)
        q, _, _ = make_reference("plan", file=tmp, t_step=0.0)(1.2)
        np.testing.assert_allclose(q, ref(1.2)[0], atol=1e-12)


@pytest.mark.slow
def test_a_design_folder_feeds_record_and_the_identified_monte_carlo(tracked_design, tmp_path):
    """load_excitation reads a cpppms excite folder (commands, the pose over every
    period, the start at rest at the design's pressure); the Monte-Carlo's
    identification runs it tracked on each run's plant, keyed on the folder's content."""
    from cpppms_ocp.errors import OptionError
    from mpc import PDController
    from mpc.identification import ValveExcitation, load_excitation
    from mpc.montecarlo import identify_settings, run_montecarlo

    folder = tmp_path / "design"
    tracked_design.save(folder)
    played, path, x0, run = load_excitation(folder, PDController(CpppmsModel()))
    assert isinstance(run, ValveExcitation)
    np.testing.assert_allclose(x0, tracked_design.x[0], atol=1e-9)
    np.testing.assert_allclose(path(0.0)[0], tracked_design.x[0, :4], atol=1e-12)
    assert played.t.size == tracked_design.commands()[0].size
    with pytest.raises(ModelInputError, match="no commands.csv"):
        load_excitation(tmp_path)
    first = identify_settings({"excitation": str(folder)})["excitation_sha256"]
    with np.load(folder / "plan.npz") as z:
        arrays = dict(z)
    arrays["q"] = arrays["q"] + 1e-6
    np.savez(folder / "plan.npz", **arrays)
    assert identify_settings({"excitation": str(folder)})["excitation_sha256"] != first
    with pytest.raises(OptionError, match="no such file or folder"):
        identify_settings({"excitation": str(tmp_path / "nowhere")})
    tracked_design.save(folder)  # the design as it was
    ident = {"params": "a,A_e", "duration": 1.0, "excitation": str(folder)}
    res = run_montecarlo({"nmpc": {"kind": "nmpc"}}, 1, tmp_path / "mc", identify=ident,
                         perturb={"a": 0.1, "A_e": 0.1}, study={"t_final": 0.3})  # fmt: skip
    r = res.records[0]
    assert r["status"] == "completed", r["error"]
    rel = r["metrics"]["identified"]["relative_error"]
    assert abs(rel["a"]) < 0.01 and abs(rel["A_e"]) < 0.01


def test_a_design_stopped_at_its_iteration_limit_continues_from_its_point(small_design):
    """``initial=`` warm-starts IPOPT from a design's primal-dual point: a design
    stopped after 4 iterations continues to a criterion at least as good as the
    design solved in one go's (0.661), and a design of another
    problem is refused with the option that differs."""
    opts = dict(duration=1.0, intervals=6, compile=False, criterion_change=1e-3,
                w_smooth=0.0, check="commands")  # fmt: skip
    stopped = design_excitation("a,b,A_e", max_iter=4, **opts)
    assert stopped.status is Status.ITERATION_LIMIT
    assert stopped.iterations == 4
    more = design_excitation("a,b,A_e", max_iter=60, initial=stopped, **opts)
    assert more.iterations > 0 and np.isfinite(more.value)
    assert more.value < stopped.value - 1.0
    assert more.value <= small_design.value + 5e-3
    with pytest.raises(OptionError, match=r"intervals \(6 != 8\)"):
        design_excitation("a,b,A_e", max_iter=4, initial=stopped, **{**opts, "intervals": 8})
    with pytest.raises(OptionError, match="initial designs"):
        design_excitation("a,b", max_iter=4, initial=stopped, **opts)
    with pytest.raises(OptionError, match="another model"):
        design_excitation("a,b,A_e", NOMINAL.replace(m_u=1.1 * NOMINAL.m_u), max_iter=4,
                          initial=stopped, **opts)  # fmt: skip
    with pytest.raises(OptionError, match="ExcitationDesign"):
        design_excitation("a,b,A_e", max_iter=4, initial="design", **opts)


def test_an_acceptable_stop_is_a_solved_design_only_if_the_criterion_settled():
    """IPOPT's "acceptable level" counts as solved only when the criterion changed by
    less than ``criterion_change`` (relative) at each of the last ``acceptable_iter``
    iterations: a stop on tiny steps while the criterion still moves is not."""
    from mpc.identification.design import _settled

    opts = DesignOptions(acceptable_iter=3, criterion_change=1e-3)
    settled = {"iterations": {"obj": [2.0, 1.0, -0.3628, -0.36283, -0.36298, -0.36280]}}
    moving = {"iterations": {"obj": [2.0, 1.0, 0.5, 0.45, 0.40, 0.3999]}}
    short = {"iterations": {"obj": [0.5, 0.5]}}
    nan = {"iterations": {"obj": [0.5, np.nan, 0.5, 0.5, 0.5]}}
    assert _settled(settled, opts)
    assert not _settled(moving, opts)
    assert not _settled(short, opts)
    assert not _settled(nan, opts)
    assert not _settled({}, opts)
    assert _settled(moving, opts.replace(criterion_change=0.2))
