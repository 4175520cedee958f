import math

import pytest

from cpppms_ocp import ParameterError, Params


def test_defaults_are_model_md_values():
    p = Params()
    assert (p.m_u, p.h2, p.Ra, p.Rb) == (2.0, 0.1, 0.2, 0.2)
    assert (p.E, p.A_a, p.mu, p.a, p.b, p.k_s) == (1e9, 1e-5, 0.1, -0.003, 0.00075, 1e4)
    assert p.nu1 == p.nu2 == 1.9
    assert p.phi == pytest.approx(tuple(math.radians(d) for d in (72, -72, 144, -144, 0)))
    assert (p.P_min, p.P_max, p.P_mean, p.P0, p.P_s) == (1e5, 5e5, 3e5, 1e5, 6e5)
    assert (p.f_min, p.f_max, p.f_mean) == (10.0, 200.0, 105.0)
    assert p.inertia == (0.02, 0.02, 0.04)
    assert (p.R_p, p.h10, p.lam, p.Rg, p.Tg, p.A_e, p.U_max) == (
        0.02,
        0.466,
        1.4,
        287.0,
        293.15,
        5e-6,
        10.0,
    )
    assert p.smc_p == pytest.approx(25 / 23)
    assert p.smc_C1 == (1.2,) * 4 and p.smc_nb == (150.0, 1.0, 1.0)
    assert (p.k1, p.k2, p.pd_Kp, p.pd_Kd) == (2e-4, 1.5e-4, 20.0, 20.0)
    lo, hi = p.h1_range
    assert lo == pytest.approx(0.2887, abs=1e-4) and hi == pytest.approx(0.5)


def test_inertia_is_uniform_disc():
    p = Params()
    assert p.inertia[0] == pytest.approx(p.m_u * p.Rb**2 / 4)
    assert p.inertia[2] == pytest.approx(p.m_u * p.Rb**2 / 2)


def test_frozen_and_replace():
    p = Params()
    with pytest.raises(AttributeError):
        p.E = 2.0  # type: ignore[misc]
    p2 = p.replace(E=2e9, nu1=1.5)
    assert p2.E == 2e9 and p2.nu1 == 1.5 and p.E == 1e9
    with pytest.raises(
        ParameterError, match=r"unknown parameter\(s\) \['Young'\] for Params; valid parameters:"
    ):
        p.replace(Young=1.0)


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"m_u": -1.0}, r"m_u = -1 kg must be in \(0, 1000\] kg"),
        ({"m_u": 1e300}, r"m_u = 1e\+300 kg must be in \(0, 1000\] kg"),
        ({"nu1": 2.0, "nu2": 1.5}, r"nu1 <= nu2"),
        ({"f_min": 300.0}, r"f_min < f_mean < f_max"),
        ({"P_min": 6e5}, r"0 < P_min < P_mean < P_max"),
        ({"h1_nominal": 0.55}, r"h1_nominal = 0.55 m must lie in the muscle's valid range"),
        ({"a": 0.003}, r"a < 0 < b"),
        ({"E": float("nan")}, r"E = nan Pa must be finite"),
        ({"phi": (0.0, 1.0)}, r"phi must be 5 finite numbers, got \(0.0, 1.0\)"),
        ({"phi": 0.0}, r"phi must be 5 finite numbers, got 0.0"),
        ({"inertia": (0.01, 0.01, 0.05)}, r"triangle inequality"),
        ({"smc_p": 2.5}, r"smc_p = 2.5 must be in \(1, 2\)"),
        ({"E": "big"}, r"E = 'big' must be a number \(Pa\)"),
        (
            {"cable_law": "elastic"},
            r"cable_law = 'elastic' is not valid; valid: physical, paper",
        ),
    ],
)
def test_invalid_parameters_raise(changes, match):
    with pytest.raises(ValueError, match=match):
        Params(**changes)


def test_toml_round_trip(tmp_path):
    p = Params().replace(E=1.5e9, inertia=(0.03, 0.03, 0.05), cable_law="paper")
    path = tmp_path / "p.toml"
    p.to_toml(path)
    assert Params.from_toml(path) == p
    (tmp_path / "s.toml").write_text("[params]\nk_s = 2e4\n[other]\nx = 1\n")
    assert Params.from_toml(tmp_path / "s.toml", table="params").k_s == 2e4
    (tmp_path / "bad.toml").write_text("k_spring = 2e4\n")
    with pytest.raises(ParameterError, match=r"unknown parameter\(s\) \['k_spring'\]"):
        Params.from_toml(tmp_path / "bad.toml")
