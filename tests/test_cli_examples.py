"""The command line and the examples run as a user would run them."""

import importlib.util
import pathlib

import pytest

from cpppms_ocp.cli import main

EXAMPLES = sorted((pathlib.Path(__file__).parent.parent / "examples").glob("*.py"))


def run_example(path: pathlib.Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main()


def test_info(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert "Home pose" in out and "optimal" in out


def test_allocate(capsys):
    assert main(["allocate", "--pose", "0.1", "0.2", "0.0", "0.4"]) == 0
    assert "optimal" in capsys.readouterr().out
    assert main(["allocate", "--wrench", "0", "60", "0", "0"]) == 1
    assert "infeasible: cable 5 at f_max 200 N" in capsys.readouterr().out
    assert main(["allocate", "--trajectory", "nod", "--method", "qp"]) == 0
    assert "minimum margin" in capsys.readouterr().out


def test_cli_bad_input_is_a_clear_error(capsys):
    assert main(["allocate", "--pose", "0", "0", "0", "0.6"]) == 2
    assert "h1 = 0.6 m is outside the muscle's valid range" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["allocate", "--method", "simplex"])


@pytest.mark.slow
def test_analysis_commands(capsys, tmp_path):
    assert main(["stiffness", "--grid", "5", "4", "4"]) == 0
    assert "torsional eigen-stiffness" in capsys.readouterr().out
    assert (
        main(["design", "--n", "5", "--grid", "5", "4", "4", "--out", str(tmp_path), "--quiet"])
        == 0
    )
    assert (tmp_path / "fig4_design.png").exists() and (tmp_path / "design.npz").exists()
    serial = capsys.readouterr().out
    # the same sweep through a local pool of 2 workers prints the same optimum
    assert main(["design", "--n", "5", "--grid", "5", "4", "4", "--workers", "2", "--quiet"]) == 0
    pooled = capsys.readouterr().out
    assert serial.splitlines()[1] == pooled.splitlines()[1]
    assert (
        main(["workspace", "--n", "9", "--grid", "5", "5", "5", "--out", str(tmp_path), "--quiet"])
        == 0
    )
    assert (tmp_path / "fig7_workspace3d.pdf").exists()
    assert "statically feasible" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_examples_run(path):
    assert run_example(path) is not None


def test_the_cli_offers_what_the_registries_hold():
    """The parser's choices (literal, so that ``cpppms --help`` imports no controller)
    are the registries' keys: the controller kinds, the estimators, the sensors."""
    from cpppms_ocp.cli import build_parser
    from mpc.estimation import SENSOR_KINDS
    from mpc.registry import CONTROLLER_KINDS
    from mpc.study import ESTIMATORS

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices
    choices = {
        (cmd, a.dest): tuple(a.choices)
        for cmd, p in sub.items()
        for a in p._actions
        if a.choices is not None
    }
    assert choices[("codegen", "controller")] == tuple(CONTROLLER_KINDS)
    for cmd in ("compare", "montecarlo"):
        assert choices[(cmd, "estimator")] == ESTIMATORS
        assert choices[(cmd, "sensors")] == SENSOR_KINDS
