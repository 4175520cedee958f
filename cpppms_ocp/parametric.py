"""The model with some of its parameters as symbols (identification, sensitivities).

:class:`CpppmsModel` bakes every parameter into its expressions as a number. A
:class:`ParametricModel` builds the same expressions, by the same code, with the
chosen fields of :class:`Params` as the entries of one symbol vector ``p``, so that
an identification can differentiate the plant with respect to them exactly.

Only scalar fields that enter the expressions smoothly can be symbols
(:data:`SYMBOLIC_FIELDS`); ``m_u`` scales the inertia with it (as the
Monte-Carlo's perturbation of ``m_u`` does).
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np

from .errors import OptionError
from .model import CpppmsModel
from .params import Params

__all__ = ["SYMBOLIC_FIELDS", "ParametricModel"]

#: the fields of :class:`Params` that can be symbols, with their units: cable
#: stiffness and damping, pulley radius, head height and mass, the muscle's force
#: law, the spring, the valve
SYMBOLIC_FIELDS: dict[str, str] = {
    "E": "Pa",
    "mu": "N s/m",
    "R_p": "m",
    "h2": "m",
    "m_u": "kg",
    "a": "-",
    "b": "m^2",
    "k_s": "N/m",
    "h10": "m",
    "P0": "Pa",
    "P_s": "Pa",
    "A_e": "m^2",
}


class _Proxy:
    """The parameters with some fields replaced by symbols."""

    def __init__(self, params: Params, symbols: dict[str, ca.SX]):
        self._params, self._symbols = params, symbols

    def __getattr__(self, name):
        if name in self._symbols:
            return self._symbols[name]
        value = getattr(self._params, name)
        if name == "inertia" and "m_u" in self._symbols:
            scale = self._symbols["m_u"] / self._params.m_u
            return tuple(scale * i for i in value)
        return value


class ParametricModel:
    """The plant's expressions with the fields ``names`` of ``params`` as symbols.

    Parameters
    ----------
    params : Params
        The other fields' values (and the symbols' nominal values).
    names : sequence of str
        Fields of :data:`SYMBOLIC_FIELDS`, in the order of ``p``.

    Attributes
    ----------
    p : casadi.SX (n,)
        The symbols.
    nominal : ndarray (n,)
        Their values in ``params``.
    ode : casadi.Function
        ``(x[9], u[6], p, kappa[5]) -> dx``: the exact plant ODE of
        :attr:`CpppmsModel.ode` with cable i's axial stiffness ``E A_a`` scaled by
        ``1 + kappa_i`` (a per-cable stiffness error; zero gives ``ode``).
    ode_forced : casadi.Function
        ``(x, u, p, kappa, df_p) -> dx``: :attr:`ode` with the force ``df_p`` (N)
        added to the support's ``f_p`` (eqs. 12-26), e.g. the muscle's hysteresis.
    muscle_force : casadi.Function
        ``(q, P, p) -> F_m`` (N): the muscle's force (eqs. 12-26; >= 0, pulling).
    tensions : casadi.Function
        ``(q, dq, theta, p, kappa) -> T`` (N): the exact cable law
        (:attr:`CpppmsModel.tensions`).
    body_rates : casadi.Function
        ``(q, dq) -> omega_b`` (rad/s): the head's angular velocity in its own frame.
    """

    def __init__(self, params: Params, names):
        names = list(names)
        bad = [n for n in names if n not in SYMBOLIC_FIELDS]
        if bad:
            raise OptionError(
                f"parameter(s) {bad} cannot be symbols; valid: {', '.join(SYMBOLIC_FIELDS)}"
            )
        if len(set(names)) != len(names):
            raise OptionError(f"parameters {names} name one field twice")
        self.names = names
        self.p = ca.SX.sym("p", len(names))
        self.nominal = np.array([float(getattr(params, n)) for n in names])
        symbols = {n: self.p[i] for i, n in enumerate(names)}
        # cable i's axial stiffness E A_a (1 + kappa_i): the cable law reads E per cable
        kappa = ca.SX.sym("kappa", 5)
        symbols["E"] = symbols.get("E", float(params.E)) * (1 + kappa)
        builder = CpppmsModel.__new__(CpppmsModel)
        builder.params = _Proxy(params, symbols)
        SX = ca.SX
        v = SimpleNamespace(
            q=SX.sym("q", 4), dq=SX.sym("dq", 4), ddq=SX.sym("ddq", 4), tau=SX.sym("tau", 4),
            theta=SX.sym("theta", 5), T_in=SX.sym("T", 5), P=SX.sym("P"), U=SX.sym("U"),
            f_p_in=SX.sym("f_p"), x=SX.sym("x", 9), u=SX.sym("u", 6),
        )  # fmt: skip
        for stage in ("_kinematics", "_rigid_body", "_cables", "_support", "_valve"):
            getattr(builder, stage)(v)

        def rhs_of(f_p):
            """The ODE's right-hand side with the support's force ``f_p``."""
            tau = v.H @ ca.vertcat(v.T_exact, f_p) - v.bias
            rhs = ca.vertcat(v.dq, ca.solve(v.M, tau), v.dP)
            return ca.substitute(rhs, ca.vertcat(v.q, v.dq, v.P, v.theta, v.U),
                                 ca.vertcat(v.x, v.u))  # fmt: skip

        self.ode = ca.Function(
            "ode_parametric", [v.x, v.u, self.p, kappa], [rhs_of(v.f_p)],
            ["x", "u", "p", "kappa"], ["dx"],
        )  # fmt: skip
        # the same ODE with a force df_p (N) added to the support's (e.g. a hysteresis)
        df_p = SX.sym("df_p")
        self.ode_forced = ca.Function(
            "ode_parametric_forced", [v.x, v.u, self.p, kappa, df_p], [rhs_of(v.f_p + df_p)],
            ["x", "u", "p", "kappa", "df_p"], ["dx"],
        )  # fmt: skip
        self.muscle_force = ca.Function(
            "muscle_force_parametric", [v.q, v.P, self.p], [v.F_m], ["q", "P", "p"], ["F_m"]
        )
        self.tensions = ca.Function(
            "tensions_parametric", [v.q, v.dq, v.theta, self.p, kappa], [v.T_exact],
            ["q", "dq", "theta", "p", "kappa"], ["T"],
        )  # fmt: skip
        rates = v.R.T @ v.J_r @ v.dq
        self.body_rates = ca.Function("body_rates", [v.q, v.dq], [rates], ["q", "dq"], ["omega"])
