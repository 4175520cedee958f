"""The measurement models (mpc.estimation): exact values against independent formulas,
the rig's noise, quantisation, bias and delay, and bad input."""

import numpy as np
import pytest

from cpppms_ocp import CpppmsModel, ModelInputError, OptionError
from mpc.estimation import RigSensorOptions, Sensors

MODEL = CpppmsModel()
X = np.r_[0.2, -0.3, 0.4, 0.41, 0.5, -0.2, 0.3, 0.01, 3.1e5]
THETA = np.array([20.7, 20.9, 20.6, 21.0, 19.9])


def vee(S):
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def test_ideal_is_exact():
    """Tensions from the cable law, pose and pressure as they are, and body rates
    equal to R^T dR/dt from central differences of the rotation matrix."""
    y = Sensors(MODEL).measure(0.5, X, THETA)
    T = np.array(MODEL.tensions(X[:4], X[4:8], THETA).full()).ravel()
    np.testing.assert_array_equal(y.tensions, T)
    np.testing.assert_array_equal(y.theta, THETA)
    assert (y.h1, y.pressure, y.t) == (X[3], X[8], 0.5)
    np.testing.assert_array_equal(y.orientation, X[:3])
    h = 1e-6
    R = lambda q: np.array(MODEL.rotation(q).full())  # noqa: E731
    dR = (R(X[:4] + h * X[4:8]) - R(X[:4] - h * X[4:8])) / (2 * h)
    np.testing.assert_allclose(y.body_rates, vee(R(X[:4]).T @ dR), rtol=1e-7, atol=1e-9)
    assert y.vector().shape == (18,)


def test_rig_noise_bias_and_quantisation():
    o = RigSensorOptions()
    rig = Sensors(MODEL, "rig", seed=7)
    exact = Sensors(MODEL).measure(0.0, X, THETA)
    ys = [rig.measure(0.001 * k, X, THETA) for k in range(4000)]
    T = np.array([y.tensions for y in ys])
    n = len(ys)
    np.testing.assert_allclose(T.std(axis=0), o.load_cell_sigma, rtol=0.06)
    assert np.all(np.abs(T.mean(axis=0) - exact.tensions) < 5 * o.load_cell_sigma / np.sqrt(n))
    P = np.array([y.pressure for y in ys])
    assert P.std() == pytest.approx(o.pressure_sigma, rel=0.06)
    rates = np.array([y.body_rates for y in ys])
    assert np.all(np.abs(rig.bias) <= o.imu_rate_bias) and np.any(rig.bias != 0)
    offset = rates.mean(axis=0) - exact.body_rates
    np.testing.assert_allclose(offset, rig.bias, atol=5 * o.imu_rate_sigma / np.sqrt(n))
    step = 2 * np.pi / o.encoder_counts
    th = ys[0].theta
    np.testing.assert_allclose(th / step, np.round(th / step), atol=1e-9)
    assert np.all(np.abs(th - THETA) <= step / 2 + 1e-12)


def test_rig_is_seeded_and_resets():
    a, b = Sensors(MODEL, "rig", seed=3), Sensors(MODEL, "rig", seed=3)
    c = Sensors(MODEL, "rig", seed=4)
    ya, yb, yc = (s.measure(0.0, X, THETA) for s in (a, b, c))
    np.testing.assert_array_equal(ya.vector(), yb.vector())
    assert not np.array_equal(ya.vector(), yc.vector())
    a.reset()
    np.testing.assert_array_equal(a.measure(0.0, X, THETA).vector(), ya.vector())


def test_periods_delays_and_the_time_each_sample_was_taken():
    """Each group samples at the multiples of its period and delivers its sample
    ``delay`` later, with the time it was taken; between, NaN. The noise sequence is
    the same whatever the timing (one draw per channel and instant)."""
    now = Sensors(MODEL, "rig", seed=2)
    late = Sensors(MODEL, "rig", seed=2, pressure_period=0.003, pressure_delay=0.002,
                   imu_delay=0.001)  # fmt: skip
    xs = [X + np.r_[0.01 * k, np.zeros(8)] for k in range(10)]
    fresh = [now.measure(0.001 * k, x, THETA) for k, x in enumerate(xs)]
    held = [late.measure(0.001 * k, x, THETA) for k, x in enumerate(xs)]
    for k in range(10):
        np.testing.assert_array_equal(held[k].tensions, fresh[k].tensions)  # no delay
        taken = held[k].taken_times()
        if k >= 1:  # the IMU one step late
            np.testing.assert_array_equal(held[k].orientation, fresh[k - 1].orientation)
            assert taken[4] == pytest.approx(0.001 * (k - 1))
        else:
            assert np.all(np.isnan(held[k].orientation)) and np.isnan(taken[4])
        # the pressure taken at 0, 3, 6 ms, delivered 2 ms later
        if k in (2, 5, 8):
            assert held[k].pressure == fresh[k - 2].pressure
            assert taken[3] == pytest.approx(0.001 * (k - 2))
        else:
            assert np.isnan(held[k].pressure) and np.isnan(taken[3])


def test_offsets_gains_dropouts_and_faults():
    """A load cell reads (1 + gain) T + offset; a dropout is a NaN at the rate
    asked; a stuck channel holds its first value from the fault's time, a dropped
    one gives NaN, an offset one reads the fault's size more."""
    exact = Sensors(MODEL).measure(0.0, X, THETA)
    quiet = {"load_cell_sigma": 0.0, "length_sigma": 0.0, "pressure_sigma": 0.0}
    off = Sensors(MODEL, "rig", load_cell_offset=(2.0, 0, 0, 0, -1.0),
                  load_cell_gain=(0, 0.01, 0, 0, 0), **quiet).measure(0.0, X, THETA)  # fmt: skip
    np.testing.assert_allclose(
        off.tensions,
        exact.tensions * np.r_[1, 1.01, 1, 1, 1] + np.r_[2.0, 0, 0, 0, -1.0],
        rtol=1e-12,
    )
    drops = Sensors(MODEL, "rig", dropout=0.2, seed=5)
    ys = [drops.measure(0.001 * k, X, THETA) for k in range(2000)]
    lost = np.mean([np.isnan(y.pressure) for y in ys])
    assert abs(lost - 0.2) < 0.03
    assert all(np.isnan(y.taken_times()[3]) == np.isnan(y.pressure) for y in ys)
    for kind, check in (
        ("stuck", lambda v, first: v == first),
        ("dropped", lambda v, first: np.isnan(v)),
        ("offset", lambda v, first: True),
    ):
        s = Sensors(MODEL, "rig", fault="load cell 3", fault_kind=kind, fault_time=0.005,
                    fault_size=4.0, **quiet)  # fmt: skip
        vals = [s.measure(0.001 * k, X + np.r_[0, 0, 0, 1e-4 * k, np.zeros(5)], THETA)
                for k in range(10)]  # fmt: skip
        good = Sensors(MODEL, "rig", **quiet)
        ref = [good.measure(0.001 * k, X + np.r_[0, 0, 0, 1e-4 * k, np.zeros(5)], THETA)
               for k in range(10)]  # fmt: skip
        first = vals[5].tensions[2]
        for k in range(10):
            v = vals[k].tensions[2]
            if k < 5:
                assert v == ref[k].tensions[2]
            else:
                assert check(v, first), (kind, k)
                if kind == "offset":
                    assert v == pytest.approx(ref[k].tensions[2] + 4.0, abs=1e-9)
            np.testing.assert_array_equal(vals[k].tensions[[0, 1, 3, 4]],
                                          ref[k].tensions[[0, 1, 3, 4]])  # fmt: skip
    with pytest.raises(OptionError, match="fault = 'load cell 9' is not a channel"):
        Sensors(MODEL, "rig", fault="load cell 9")


def test_bad_input():
    with pytest.raises(OptionError, match="sensors = 'lab' is not valid; valid values: ideal, rig"):
        Sensors(MODEL, "lab")
    with pytest.raises(OptionError, match="imu_rate_bias"):
        Sensors(MODEL, "ideal", seed=1)
    with pytest.raises(OptionError, match="load_cell_sigma"):
        Sensors(MODEL, "rig", load_cell_sigma=-1)
    with pytest.raises(OptionError, match="bogus"):
        Sensors(MODEL, "rig", bogus=1)
    with pytest.raises(ModelInputError):
        Sensors(MODEL).measure(0.0, np.r_[X[:8], np.nan], THETA)
