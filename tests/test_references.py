import numpy as np
import pytest

from cpppms_ocp import OptionError
from cpppms_ocp.references import REFERENCES, make_reference


@pytest.mark.parametrize("name", REFERENCES)
def test_rates_are_derivatives(name):
    ref = make_reference(name, target=[0.1, 0.2, -0.1, 0.42])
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
def test_buffered_evaluation_equals_the_function(name):
    """In-place evaluation (dense outputs) equals the Function, whose constant
    coordinates are structural zeros."""
    ref = make_reference(name, target=[0.1, 0.2, -0.1, 0.42])
    times = [0.0, 0.7, 1.3, 2.9]
    qs, dqs, ddqs = ref.sample(times)
    for i, t in enumerate(times):
        expected = [np.array(v.full()).ravel() for v in ref.function(t)]
        for got, exp, batch in zip(ref(t), expected, (qs[i], dqs[i], ddqs[i])):
            np.testing.assert_allclose(got, exp, atol=1e-15)
            np.testing.assert_allclose(batch, exp, atol=1e-15)
