"""The plant's realism options (issue 15, deliver 4): the muscle's Bouc-Wen hysteresis
and the valve's dead zone, against their definitions; off, the plant is the paper's."""

import numpy as np
import pytest

from cpppms_ocp import CpppmsModel, OptionError
from mpc.plant import Plant

MODEL = CpppmsModel()
X = np.r_[MODEL.home, np.zeros(4), 3.0e5]
THETA = np.full(5, 20.8)


def ode(plant, x, U=0.0):
    return np.array(plant.ode(x, THETA, U, np.zeros(2)).full()).ravel()


def test_off_is_the_plain_plant():
    plain = Plant(MODEL, compile=False)
    off = Plant(MODEL, compile=False, hysteresis=0.0, valve_dead_zone=0.0)
    assert off.n_extra == 0
    step_a = plain.step_function(4, "feedforward")
    step_b = off.step_function(4, "feedforward")
    args = (X, THETA, np.zeros(5), 2.0, np.full(2, 0.5))
    np.testing.assert_array_equal(step_a(*args).full(), step_b(*args).full())


@pytest.mark.slow
def test_hysteresis_loop_dissipates_its_defined_energy():
    """Drive the support length through +-A = +-5 mm (5x the saturation travel): z
    stays in [-1, 1] and saturates, and the work of the hysteretic support force
    ``-eta F_m z`` over a cycle is negative (it resists the motion either way) and
    equals the closed form of the Bouc-Wen law with sigma = 1/2 to 1 %: on a stroke
    from z = 1, z falls linearly to 0 over 1/rho, then ``1 + z = exp(-rho s)`` over
    the rest s, so ``W = 2 eta F_m (-2A + (3/2 + 1 - exp(1 - 2 rho A)) / rho)``."""
    eta, width = 0.03, 1e-3
    plant = Plant(MODEL, compile=False, hysteresis=eta, hysteresis_width=width)
    assert plant.n_extra == 1
    A, omega, n = 5e-3, 2 * np.pi, 20000
    dt = 2 * (2 * np.pi / omega) / n  # two cycles; the second is measured
    z, work, zs = 0.0, 0.0, []
    F_m = float(MODEL.muscle_force(X[:4], X[8]))
    for k in range(n):
        t = k * dt
        dh1 = A * omega * np.cos(omega * t)
        x = np.r_[X[:3], X[3] + A * np.sin(omega * t), 0, 0, 0, dh1, X[8], z]
        dz = ode(plant, x)[9]
        if k >= n // 2:
            work += -eta * F_m * z * dh1 * dt
        z += dz * dt
        zs.append(z)
    assert max(abs(v) for v in zs) <= 1.0 + 1e-6 and max(zs) > 0.98
    rho = 1.0 / width
    closed = 2 * eta * F_m * (-2 * A + (1.5 + 1.0 - np.exp(1.0 - 2 * rho * A)) / rho)
    assert work < 0 and abs(work - closed) < 0.01 * abs(closed)


def test_hysteresis_force_enters_the_support():
    """With z = 1 the acceleration changes as the support force does by -eta F_m."""
    eta = 0.05
    plant = Plant(MODEL, compile=False, hysteresis=eta)
    a0 = ode(plant, np.r_[X, 0.0])[4:8]
    a1 = ode(plant, np.r_[X, 1.0])[4:8]
    M = np.array(MODEL.mass_matrix(X[:4]).full())
    H5 = np.array(MODEL.structure_matrix(X[:4]).full())[:, 5]
    F_m = float(MODEL.muscle_force(X[:4], X[8]))
    np.testing.assert_allclose(a1 - a0, np.linalg.solve(M, -eta * F_m * H5), atol=1e-9)


def test_valve_dead_zone():
    """Inside the dead zone the valve passes nothing; outside it acts as the command
    less the dead zone."""
    dead = 0.3
    plant = Plant(MODEL, compile=False, valve_dead_zone=dead)
    plain = Plant(MODEL, compile=False)
    for U in (0.1, -0.29):
        assert ode(plant, X, U)[8] == ode(plain, X, 0.0)[8]
    for U in (2.0, -4.0):
        expected = ode(plain, X, U - np.sign(U) * dead)[8]
        assert ode(plant, X, U)[8] == pytest.approx(expected, rel=1e-12)
        assert abs(ode(plant, X, U)[8] - ode(plain, X, U)[8]) > 0


def test_bad_values():
    for kw, name in (
        ({"hysteresis": 0.6}, "hysteresis"),
        ({"hysteresis": -0.1}, "hysteresis"),
        ({"hysteresis_width": 0.0}, "hysteresis_width"),
        ({"valve_dead_zone": 20.0}, "valve_dead_zone"),
    ):
        with pytest.raises(OptionError, match=name):
            Plant(MODEL, compile=False, **kw)
