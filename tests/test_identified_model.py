"""Closing the loop (issue "Identify the rig from its own data", deliverable 4): a
study on a plant whose parameters differ from the controllers' model ([plant]), and
the Monte-Carlo whose every run first identifies its plant and runs the controller
on the identified model."""

import json
import subprocess

import numpy as np
import pytest

from cpppms_ocp import OptionError, Params
from mpc.montecarlo import identify_settings, run_montecarlo
from mpc.study import DEFAULT_CONTROLLERS, StudyConfig, run_compare

PD = {"pd (tuned)": DEFAULT_CONTROLLERS["pd (tuned)"]}


def test_a_plant_table_is_the_plant_and_params_the_model():
    """The same parameters in [plant] change nothing (bitwise); a heavier plant under
    the nominal model is tracked worse, and its metrics are the plant's."""
    base = {"study": {"t_final": 0.4}}
    cfg = StudyConfig.from_mapping(base)
    same = StudyConfig.from_mapping({**base, "plant": Params().to_dict()})
    p = Params()
    heavy = p.replace(m_u=p.m_u * 1.2, inertia=tuple(1.2 * i for i in p.inertia))
    heavier = StudyConfig.from_mapping({**base, "plant": heavy.to_dict()})
    assert heavier.plant_params == heavy and heavier.params == Params()
    cfg.controllers = same.controllers = heavier.controllers = dict(PD)
    a, b, c = (run_compare(x).runs["pd (tuned)"] for x in (cfg, same, heavier))
    assert np.array_equal(a.q, b.q)
    err = [np.abs(r.q - r.q_r).max() for r in (a, c)]
    assert err[1] > 1.5 * err[0]
    with pytest.raises(OptionError, match="valid: params, plant, study"):
        StudyConfig.from_mapping({"plants": {}})


@pytest.mark.slow
def test_each_run_identifies_its_plant_and_runs_on_the_identified_model(tmp_path):
    """A plant with a and A_e off by up to 10 %: the run records 1.5 s of the NMPC
    along the circle on the rig's sensors, identifies a, A_e and the sensors' offsets
    and biases to within 1 %, and its controller runs on those values; the runs are
    keyed on the identification too."""
    kw = dict(perturb={"a": 0.1, "A_e": 0.1}, study={"t_final": 0.5})
    ident = {"params": "a,A_e,load_cell_offset,imu_rate_bias", "duration": 1.5}
    res = run_montecarlo({"nmpc": {"kind": "nmpc"}}, 1, tmp_path / "id", identify=ident, **kw)
    for r in res.records:
        assert r["status"] == "completed", r["error"]
        found = r["metrics"]["identified"]
        assert set(found["estimates"]) >= {"a", "A_e"}
        rel = found["relative_error"]
        assert abs(rel["a"]) < 0.01 and abs(rel["A_e"]) < 0.01
        assert abs(r["perturbation"]["a"] - 1) > 0.01  # the nominal model was off
    plain = run_montecarlo({"nmpc": {"kind": "nmpc"}}, 1, tmp_path / "id", **kw)
    assert plain.skipped == 0 and "identified" not in plain.records[0]["metrics"]
    with pytest.raises(OptionError, match="valid: params, duration, excitation, loss"):
        identify_settings({"param": "a"})


def test_cli_record_writes_the_plants_params_and_compare_runs_on_them(tmp_path):
    """``cpppms record`` writes truth.toml ([params] of the plant), which
    ``cpppms compare --plant`` runs the study on; a bad --identify list is refused
    before any work."""
    rec = tmp_path / "rec"
    subprocess.run(["cpppms", "record", "--duration", "0.2", "--param-error", "0.1",
                    "--out", str(rec)], check=True, capture_output=True)  # fmt: skip
    truth = json.loads((rec / "truth.json").read_text())["params"]
    text = (rec / "truth.toml").read_text()
    assert "[params]" in text and f"{truth['E']!r}"[:8] in text
    out = tmp_path / "cmp"
    proc = subprocess.run(["cpppms", "compare", "--plant", str(rec / "truth.toml"),
                           "--t-final", "0.2", "--controllers", "pd (tuned)", "--no-figures",
                           "--out", str(out)], capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    meta = json.loads((out / "metrics.json").read_text())
    assert meta["plant"]["E"] == pytest.approx(truth["E"]) and meta["params"]["E"] == Params().E
    bad = subprocess.run(["cpppms", "montecarlo", "--identify", "a,zeta", "--out",
                          str(tmp_path / "mc")], capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 2 and bad.stderr.startswith("cpppms: error:") and "zeta" in bad.stderr
    assert not (tmp_path / "mc").exists()
