"""The simulated plant: the full flexible CPPPMS, integrated between control instants.

The plant is the exact model (exact cable slack, muscle switch, orifice flow), with
the model uncertainty of eq. 55 / docs/spec.md section 5 applied to its mass matrix and
bias terms: ``M_plant = (1 + 0.05 r_M) M``, ``bias_plant = (1 + 0.05 r_b) bias``.

Realism options (off by default; on in the ``"rig"`` study, docs/estimation.md):

- **muscle hysteresis**, the Bouc-Wen model (Bouc 1967, Wen 1976) in the normalised
  form of Ikhouane and Rodellar (*Systems with Hysteresis*, Wiley 2007): a
  dimensionless internal state ``z`` in [-1, 1] driven by the support's length rate,
  ``dz/dt = rho (dh1 - sigma |dh1| z - (1 - sigma) dh1 |z|)``, and the muscle force
  ``F_m (1 + eta z)``: a loop of half-height ``eta F_m`` (``hysteresis``) that
  saturates within about ``1 / rho`` of travel (``hysteresis_width``). The muscle then
  resists the motion more than its static law says in either direction (the loop
  dissipates). The values (3 %, 1 mm, sigma 0.5) are illustrative, not identified on
  a rig: the paper names the muscle's hysteresis among its unmodelled effects.
- **valve dead zone**: commands within ``+-valve_dead_zone`` (V) give no flow, others
  act as ``U - sign(U) valve_dead_zone`` (a spool overlap).
- **winch servos**: each winch's angle ``theta_a`` follows its command through a
  first-order lag of time constant ``winch_lag`` (s) whose rate is limited to
  ``+-winch_rate_limit`` (rad/s): ``dtheta_a/dt = clip((theta_c(t) - theta_a) /
  winch_lag, -limit, limit)``. The cables then stretch by the actual angles, which
  the encoders read (:class:`~mpc.estimation.Sensors`), not by the commanded ones.
  The rig study's values (3 ms, 20 rad/s, :data:`mpc.study.RIG_WINCH`) are those of
  a small geared servo, illustrative, not identified.

Between control instants the winch command is applied either as a zero-order hold
(``theta(t) = theta_k``) or with the rate feed-forward of docs/spec.md section 6
(``theta(t) = theta_k + dtheta_k (t - t_k)``); the valve command is held. Integration
is classical RK4 with a fixed substep (:data:`DEFAULT_SUBSTEP`, 0.25 ms, everywhere a
substep is not given). :func:`rk4_stability_margin` and ``tests/test_simulation.py``
show the substep is inside RK4's stability region for the stiffest cable modes and
that it matches CVODES.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, get_args

import casadi as ca
import numpy as np

from cpppms_ocp.codegen import CPackage, TemplateFile, dense_function, layout_context
from cpppms_ocp.compiled import BufferedFunction, compile_function, have_compiler
from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import option, options_class
from cpppms_ocp.references import Reference

from .protocols import COMMAND

__all__ = [
    "DEFAULT_SUBSTEP",
    "HOLDS",
    "HYSTERESIS_SIGMA",
    "PLANT_TEMPLATES",
    "Plant",
    "PlantOptions",
    "plant_files",
    "plant_functions",
    "plant_group",
    "rk4_stability_margin",
]

#: the Bouc-Wen loop's shape parameter ``sigma`` in ``dz/dt`` (module docstring);
#: the identification's hysteresis model uses the same (mpc.identification.fit)
HYSTERESIS_SIGMA = 0.5

#: the folder of the plant's (and the controllers') C templates
PLANT_TEMPLATES = Path(__file__).resolve().parent / "templates"

Hold = Literal["feedforward", "zoh"]
HOLDS: tuple[str, ...] = get_args(Hold)

#: the RK4 substep of the plant (s) wherever none is given: the plant, the
#: simulator, the study and the C packages' plant
DEFAULT_SUBSTEP = 2.5e-4


@options_class
class PlantOptions:
    """Options of :class:`Plant`.

    Attributes
    ----------
    substep : float
        RK4 substep (s), > 0; the control step must be a whole multiple of it.
    compile : bool or None
        Compile the step Function with the system C compiler (cached); ``None``:
        if one is available.
    hysteresis : float
        Half-height ``eta`` of the muscle's Bouc-Wen loop as a fraction of its
        force, in [0, 0.5) (module docstring); 0 (default): none.
    hysteresis_width : float
        Travel of the support over which the loop saturates, ``1 / rho`` (m), > 0.
    valve_dead_zone : float
        Half-width of the valve's dead zone (V), in [0, U_max); 0 (default): none.
    winch_lag : float
        Time constant of each winch servo's first-order lag (s), in [0, 1]; 0
        (default): the winches follow their command exactly.
    winch_rate_limit : float or None
        Largest winch rate (rad/s), > 0, with a ``winch_lag`` > 0; None (default):
        unlimited.
    """

    substep: float = option(DEFAULT_SUBSTEP, gt=0.0, unit="s")
    compile: bool | None = option(None, kind="bool", none_ok=True)
    hysteresis: float = option(0.0, ge=0.0, lt=0.5)
    hysteresis_width: float = option(1e-3, gt=0.0, unit="m")
    valve_dead_zone: float = option(0.0, ge=0.0, unit="V")
    winch_lag: float = option(0.0, ge=0.0, le=1.0, unit="s")
    winch_rate_limit: float | None = option(None, gt=0.0, unit="rad/s", none_ok=True)


class Plant:
    """Flexible CPPPMS plant with uncertainty factors and a fixed-step integrator.

    Parameters
    ----------
    model : CpppmsModel
        The plant's model (may differ from the controller's).
    **options
        :class:`PlantOptions` (substep, compile, hysteresis, hysteresis_width,
        valve_dead_zone); unknown names raise
        :class:`~cpppms_ocp.errors.OptionError`.

    Attributes
    ----------
    options : PlantOptions
        The options.
    n_extra : int
        Internal states beyond ``x`` (9): the hysteresis state ``z`` (1, with
        hysteresis), then the winches' actual angles (5, with a ``winch_lag``). The
        step Functions take and return ``[x, extra]`` (:meth:`initial_state`,
        :meth:`winch_angles`).
    """

    def __init__(self, model: CpppmsModel, **options):
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        o = self.options = PlantOptions.from_mapping(options, owner="Plant")
        p = model.params
        if not o.valve_dead_zone < p.U_max:
            raise OptionError(
                f"valve_dead_zone = {o.valve_dead_zone:g} V must be in [0, {p.U_max:g}) V (U_max)"
            )
        if o.winch_rate_limit is not None and o.winch_lag == 0:
            raise OptionError(
                f"winch_rate_limit = {o.winch_rate_limit:g} rad/s needs a winch_lag > 0 s "
                f"(the limited rate is the servo's)"
            )
        if o.winch_lag > 0 and o.winch_lag < 0.5 * o.substep:
            raise OptionError(
                f"winch_lag = {o.winch_lag:g} s must be 0 or at least half the substep "
                f"({0.5 * o.substep:g} s): RK4 resolves the lag"
            )
        eta, width, dead = o.hysteresis, o.hysteresis_width, o.valve_dead_zone
        self.model = model
        self.substep = o.substep
        self.compile = have_compiler() if o.compile is None else o.compile
        self.hysteresis, self.hysteresis_width, self.valve_dead_zone = eta, width, dead
        self.winch_lag, self.winch_rate_limit = o.winch_lag, o.winch_rate_limit
        n_z = 1 if eta > 0 else 0
        #: where the winches' actual angles are in ``[x, extra]`` (None: no lag)
        self.winch_slice = slice(9 + n_z, 14 + n_z) if o.winch_lag > 0 else None
        self.n_extra = n_z + (5 if o.winch_lag > 0 else 0)
        n = 9 + self.n_extra
        x = ca.SX.sym("x", n)
        theta = ca.SX.sym("theta", 5)
        U = ca.SX.sym("U")
        r = ca.SX.sym("r", 2)  # uncertainty draws r_M, r_b in (0, 1)
        q, dq, P = x[:4], x[4:8], x[8]
        M = model.mass_matrix(q) * (1 + 0.05 * r[0])
        bias = model.bias(q, dq) * (1 + 0.05 * r[1])
        support = model.support_force(q, P)
        extra = []
        if eta > 0:  # Bouc-Wen, n = 1 (module docstring)
            z, dh1, sigma = x[9], dq[3], HYSTERESIS_SIGMA
            support = support - eta * model.muscle_force(q, P) * z
            dz = (dh1 - sigma * ca.fabs(dh1) * z - (1 - sigma) * dh1 * ca.fabs(z)) / width
            extra = [dz]
        theta_a = theta
        if self.winch_slice is not None:  # the servos' lag and rate limit
            theta_a = x[self.winch_slice]
            rate = (theta - theta_a) / o.winch_lag
            if o.winch_rate_limit is not None:
                w_max = o.winch_rate_limit
                rate = ca.fmin(ca.fmax(rate, -w_max), w_max)
            extra = [*extra, rate]
        U_eff = U
        if dead > 0:
            U_eff = ca.if_else(ca.fabs(U) <= dead, 0.0, U - ca.sign(U) * dead)
        f = ca.vertcat(model.tensions(q, dq, theta_a), support)
        ddq = ca.solve(M, model.structure_matrix(q) @ f - bias)
        dx = ca.vertcat(dq, ddq, model.pressure_rate(q, dq, P, U_eff), *extra)
        self.ode = ca.Function(
            "plant_ode", [x, theta, U, r], [dx], ["x", "theta", "U", "r"], ["dx"]
        )
        self._steps: dict[tuple[int, str], BufferedFunction] = {}

    def step_function(self, n_sub: int, hold: Hold) -> ca.Function:
        """``plant_step(x, theta, dtheta, U, r) -> x_next`` over ``n_sub`` substeps
        (``x``: the 9 states and the :attr:`n_extra` internal ones)."""
        if hold not in HOLDS:
            raise OptionError(f"hold = {hold!r} is not valid; valid holds: {', '.join(HOLDS)}")
        h = self.substep
        n = 9 + self.n_extra
        xa = ca.SX.sym("xa", n + 1)  # [x, tau]
        theta0, dtheta = ca.SX.sym("theta", 5), ca.SX.sym("dtheta", 5)
        U, r = ca.SX.sym("U"), ca.SX.sym("r", 2)
        x, tau = xa[:n], xa[n]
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
        xs, th, dth = ca.MX.sym("x", n), ca.MX.sym("theta", 5), ca.MX.sym("dtheta", 5)
        Us, rs = ca.MX.sym("U"), ca.MX.sym("r", 2)
        out = acc(ca.vertcat(xs, 0), th, dth, Us, rs)
        tag = "" if n == 9 and not self.valve_dead_zone else "_realistic"
        return ca.Function(
            f"plant_step{tag}_{hold}_{n_sub}",
            [xs, th, dth, Us, rs],
            [out[:n, -1]],
            ["x", "theta", "dtheta", "U", "r"],
            ["x_next"],
        )

    def initial_state(self, x, theta) -> np.ndarray:
        """The plant's whole state ``[x, extra]`` at the state ``x`` (9) with the
        winches at rest at ``theta`` (5, rad) and the hysteresis state at 0."""
        xp = np.concatenate([np.asarray(x, dtype=float), np.zeros(self.n_extra)])
        if self.winch_slice is not None:
            xp[self.winch_slice] = theta
        return xp

    def winch_angles(self, xp, theta) -> np.ndarray:
        """The winches' actual angles (5, rad) in the plant's whole state ``xp``:
        ``theta`` (the command) when the winches have no lag."""
        if self.winch_slice is None:
            return np.asarray(theta, dtype=float)
        return np.asarray(xp[self.winch_slice], dtype=float)

    def describe(self) -> dict:
        """The plant's realism (for a run's metadata)."""
        return {
            "hysteresis": self.hysteresis,
            "hysteresis_width": self.hysteresis_width,
            "valve_dead_zone": self.valve_dead_zone,
            "winch_lag": self.winch_lag,
            "winch_rate_limit": self.winch_rate_limit,
        }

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


# ----------------------------------------------------------------------------- C export
def plant_functions(model: CpppmsModel, dt: float, reference: Reference) -> dict:
    """The generated functions of ``<prefix>_plant.c``: the flexible plant over one
    control step ``dt`` (RK4 at the default substep, the rate feed-forward) and the
    reference.

    Parameters
    ----------
    model : CpppmsModel
        The plant's model.
    dt : float
        Control step (s).
    reference : Reference
        The package's reference.

    Returns
    -------
    dict
        ``{"plant_step": ..., "reference_fn": ...}``.
    """
    plant = Plant(model, compile=False)
    return {
        "plant_step": plant.step_function(plant.substeps(dt), "feedforward"),
        "reference_fn": dense_function(reference.function),
    }


def plant_group(prefix: str) -> dict[str, tuple[str, ...]]:
    """The generated file of the plant's and the reference's functions
    (``CPackage(groups=...)``).

    Parameters
    ----------
    prefix : str
        The package's prefix.

    Returns
    -------
    dict
        ``{"<prefix>_plant_casadi": ("plant_step", "reference_fn")}``.
    """
    return {f"{prefix}_plant_casadi": ("plant_step", "reference_fn")}


def plant_files(pkg: CPackage, dt: float, reference: Reference) -> dict[str, TemplateFile]:
    """``<prefix>_plant.h`` and ``<prefix>_plant.c`` (the package's functions include
    :func:`plant_functions`).

    Parameters
    ----------
    pkg : CPackage
        The package.
    dt : float
        Control step (s).
    reference : Reference
        The package's reference.

    Returns
    -------
    dict
    """
    context = pkg.context(
        roles=("plant_step", "reference_fn"),
        dt=dt,
        cmd=layout_context(COMMAND),
        reference=reference.description,
        functions=pkg.function_context(["plant_step", "reference_fn"]),
    )
    return {
        f"{pkg.name}_plant.h": TemplateFile(PLANT_TEMPLATES / "plant.h.in", context),
        f"{pkg.name}_plant.c": TemplateFile(PLANT_TEMPLATES / "plant.c.in", context),
    }
