"""Optimal experiment design (mpc.identification.design): the sensitivities against
finite differences of the discretised trajectory, the criteria against numpy, the
bounds of a solved design, its files as the other commands read them, bad options."""

import numpy as np
import pytest

from cpppms_ocp import OptionError, Params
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
    with pytest.raises(OptionError, match="intervals"):
        design_excitation("a", intervals=2, compile=False)
    with pytest.raises(OptionError, match="nonsense"):
        design_excitation("a", nonsense=1, compile=False)
    with pytest.raises(OptionError, match="not a parameter|no parameter|unknown"):
        design_excitation("a,zeta", compile=False)
    with pytest.raises(OptionError, match="tension_margin"):
        design_excitation("a", tension_margin=200.0, compile=False)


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
                          criterion_change=1e-3, w_smooth=0.0, strict=True)  # fmt: skip
