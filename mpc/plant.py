"""The simulated plant: the full flexible CPPPMS, integrated between control instants.

The plant is the exact model (exact cable slack, muscle switch, orifice flow), with
the model uncertainty of eq. 55 / docs/spec.md section 5 applied to its mass matrix and
bias terms: ``M_plant = (1 + 0.05 r_M) M``, ``bias_plant = (1 + 0.05 r_b) bias``.

Between control instants the winch command is applied either as a zero-order hold
(``theta(t) = theta_k``) or with the rate feed-forward of docs/spec.md section 6
(``theta(t) = theta_k + dtheta_k (t - t_k)``); the valve command is held. Integration
is classical RK4 with a fixed substep (default 0.1 ms). :func:`rk4_stability_margin`
and ``tests/test_simulation.py`` show the substep is inside RK4's stability region
for the stiffest cable modes and that it matches CVODES.
"""

from __future__ import annotations

from typing import Literal, get_args

import casadi as ca
import numpy as np

from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel

__all__ = ["HOLDS", "Plant", "rk4_stability_margin"]

Hold = Literal["feedforward", "zoh"]
HOLDS: tuple[str, ...] = get_args(Hold)


class Plant:
    """Flexible CPPPMS plant with uncertainty factors and a fixed-step integrator.

    Parameters
    ----------
    model : CpppmsModel
        The plant's model (may differ from the controller's).
    substep : float
        RK4 substep (s); the control step must be a whole multiple of it.
    compile : bool or None
        Compile the step Function with the system C compiler (cached); ``None``:
        if one is available.
    """

    def __init__(self, model: CpppmsModel, substep: float = 1e-4, compile: bool | None = None):
        if not substep > 0:
            raise OptionError(f"substep = {substep} s must be > 0")
        self.model = model
        self.substep = float(substep)
        self.compile = have_compiler() if compile is None else bool(compile)
        x = ca.SX.sym("x", 9)
        theta = ca.SX.sym("theta", 5)
        U = ca.SX.sym("U")
        r = ca.SX.sym("r", 2)  # uncertainty draws r_M, r_b in (0, 1)
        q, dq, P = x[:4], x[4:8], x[8]
        M = model.mass_matrix(q) * (1 + 0.05 * r[0])
        bias = model.bias(q, dq) * (1 + 0.05 * r[1])
        f = ca.vertcat(model.tensions(q, dq, theta), model.support_force(q, P))
        ddq = ca.solve(M, model.structure_matrix(q) @ f - bias)
        dx = ca.vertcat(dq, ddq, model.pressure_rate(q, dq, P, U))
        self.ode = ca.Function(
            "plant_ode", [x, theta, U, r], [dx], ["x", "theta", "U", "r"], ["dx"]
        )
        self._steps: dict[tuple[int, str], BufferedFunction] = {}

    def step_function(self, n_sub: int, hold: Hold) -> ca.Function:
        """``plant_step(x, theta, dtheta, U, r) -> x_next`` over ``n_sub`` substeps."""
        if hold not in HOLDS:
            raise OptionError(f"hold = {hold!r} is not valid; valid holds: {', '.join(HOLDS)}")
        h = self.substep
        xa = ca.SX.sym("xa", 10)  # [x, tau]
        theta0, dtheta = ca.SX.sym("theta", 5), ca.SX.sym("dtheta", 5)
        U, r = ca.SX.sym("U"), ca.SX.sym("r", 2)
        x, tau = xa[:9], xa[9]
        rate = dtheta if hold == "feedforward" else ca.DM.zeros(5)

        def f(x_, t_):
            return self.ode(x_, theta0 + rate * t_, U, r)

        k1 = f(x, tau)
        k2 = f(x + h / 2 * k1, tau + h / 2)
        k3 = f(x + h / 2 * k2, tau + h / 2)
        k4 = f(x + h * k3, tau + h)
        x_next = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        sub = ca.Function("rk4", [xa, theta0, dtheta, U, r], [ca.vertcat(x_next, tau + h)])
        acc = sub.mapaccum("rk4_acc", n_sub, [0], [0])
        xs, th, dth = ca.MX.sym("x", 9), ca.MX.sym("theta", 5), ca.MX.sym("dtheta", 5)
        Us, rs = ca.MX.sym("U"), ca.MX.sym("r", 2)
        out = acc(ca.vertcat(xs, 0), th, dth, Us, rs)
        return ca.Function(
            f"plant_step_{hold}_{n_sub}",
            [xs, th, dth, Us, rs],
            [out[:9, -1]],
            ["x", "theta", "dtheta", "U", "r"],
            ["x_next"],
        )

    def stepper(self, dt: float, hold: Hold) -> BufferedFunction:
        """A buffered (and compiled, if enabled) step of ``dt`` seconds."""
        n_sub = self.substeps(dt)
        key = (n_sub, hold)
        if key not in self._steps:
            fn = self.step_function(n_sub, hold)
            self._steps[key] = BufferedFunction(compile_function(fn) if self.compile else fn)
        return self._steps[key]

    def substeps(self, dt: float) -> int:
        """Number of substeps in a control step ``dt`` (must be a whole multiple)."""
        if not dt > 0:
            raise OptionError(f"dt_control = {dt} s must be > 0")
        n = round(dt / self.substep)
        if n < 1 or abs(n * self.substep - dt) > 1e-9 * max(dt, 1.0):
            raise OptionError(
                f"dt_control = {dt} s must be a whole multiple of the plant substep "
                f"{self.substep} s"
            )
        return n


def rk4_stability_margin(model: CpppmsModel, x, u, substep: float) -> float:
    """``max |lambda| h / 2.78`` over the eigenvalues of the plant Jacobian at (x, u).

    2.78 is the extent of RK4's stability region along the imaginary axis (2.83) and
    the real axis (2.79); a value below 1 means the substep resolves the fastest mode.

    Parameters
    ----------
    model : CpppmsModel
        The plant.
    x : array (9,)
        State.
    u : array (6,)
        Input ``[theta (5), U]``.
    substep : float
        RK4 step (s).

    Returns
    -------
    float
    """
    xs, us = ca.SX.sym("x", 9), ca.SX.sym("u", 6)
    J = ca.Function("J", [xs, us], [ca.jacobian(ca.Function(model.ode)(xs, us), xs)])
    eig = np.linalg.eigvals(np.array(J(x, u).full()))
    return float(np.max(np.abs(eig)) * substep / 2.78)
