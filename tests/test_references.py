import json

import numpy as np
import pytest

from cpppms_ocp import OptionError
from cpppms_ocp.references import REFERENCES, make_reference


def _reference(name, tmp_path):
    """``make_reference(name)``; "plan" reads a plan folder (a minimum-jerk step's
    nodes, as ``cpppms plan`` writes them)."""
    if name != "plan":
        return make_reference(name, target=[0.1, 0.2, -0.1, 0.42])
    t = np.linspace(0.0, 2.0, 21)
    s = t / 2.0
    delta = np.array([0.1, 0.2, -0.1, 0.02])
    q = np.array([0, 0, 0, 0.4]) + np.outer(s**3 * (10 - 15 * s + 6 * s**2), delta)
    dq = np.outer(30 * s**2 * (1 - s) ** 2 / 2.0, delta)
    ddq = np.outer(60 * s * (1 - s) * (1 - 2 * s) / 4.0, delta)
    np.savez(tmp_path / "plan.npz", t=t, q=q, dq=dq, ddq=ddq)
    (tmp_path / "plan.json").write_text(json.dumps({"status": "optimal"}))
    return make_reference("plan", file=tmp_path, t_step=1.0)


@pytest.mark.parametrize("name", REFERENCES)
def test_rates_are_derivatives(name, tmp_path):
    ref = _reference(name, tmp_path)
    h = 1e-5
    for t in (0.3, 1.2, 3.7):
        q0, dq0, ddq0 = ref(t)
        qp, dqp, _ = ref(t + h)
        qm, dqm, _ = ref(t - h)
        np.testing.assert_allclose(dq0, (qp - qm) / (2 * h), atol=1e-8)
        np.testing.assert_allclose(ddq0, (dqp - dqm) / (2 * h), atol=1e-6)


def test_circle_is_eq54():
    ref = make_reference("circle")
    for t in (0.0, 1.0, 7.3):
        q, _, _ = ref(t)
        expected = [0, np.pi / 6 * np.sin(np.pi * t / 5), np.pi / 6 * np.cos(np.pi * t / 5), 0.4]
        np.testing.assert_allclose(q, expected, atol=1e-15)
    qs, dqs, _ = ref.sample([0.0, 1.0, 2.0])
    assert qs.shape == (3, 4) and dqs.shape == (3, 4)


def test_step_reaches_target():
    ref = make_reference("step", target=[0.1, 0.2, 0.0, 0.41], t_step=1.0, duration=0.5)
    np.testing.assert_allclose(ref(0.5)[0], [0, 0, 0, 0.4])
    np.testing.assert_allclose(ref(2.0)[0], [0.1, 0.2, 0.0, 0.41])
    np.testing.assert_allclose(ref(2.0)[1], 0.0)


def test_bad_reference_raises():
    with pytest.raises(OptionError, match="valid references: circle, nod"):
        make_reference("spiral")
    with pytest.raises(OptionError, match="must be > 0"):
        make_reference("nod", period=0.0)


@pytest.mark.parametrize("name", REFERENCES)
def test_buffered_evaluation_equals_the_function(name, tmp_path):
    """In-place evaluation (dense outputs) equals the Function, whose constant
    coordinates are structural zeros."""
    ref = _reference(name, tmp_path)
    times = [0.0, 0.7, 1.3, 2.9]
    qs, dqs, ddqs = ref.sample(times)
    for i, t in enumerate(times):
        expected = [np.array(v.full()).ravel() for v in ref.function(t)]
        for got, exp, batch in zip(ref(t), expected, (qs[i], dqs[i], ddqs[i])):
            np.testing.assert_allclose(got, exp, atol=1e-15)
            np.testing.assert_allclose(batch, exp, atol=1e-15)
