"""Reference trajectories ``q_r(t)`` with analytic ``dq_r`` and ``ddq_r``.

Each reference is a CasADi expression in time, differentiated symbolically, so the
rates are exact and the same :class:`casadi.Function` serves the controllers, the
NMPC (which evaluates it inside its OCP) and the C export.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .compiled import BufferedFunction
from .errors import OptionError
from .options import check_number, checked_keywords

__all__ = ["REFERENCES", "Reference", "make_reference"]

#: batch sizes whose mapped Function a Reference keeps
_MAX_MAPS = 8


@dataclass(frozen=True)
class Reference:
    """A reference trajectory.

    Attributes
    ----------
    name : str
    function : casadi.Function
        ``reference(t) -> (q_r, dq_r, ddq_r)``, each (4,), t in s.
    description : str
    """

    name: str
    function: ca.Function
    description: str

    def __post_init__(self):
        # evaluated in place on numpy buffers (no per-call argument conversion), with
        # dense outputs: a constant coordinate is a structural zero of the expression
        t = ca.SX.sym("t")
        dense = ca.Function(
            self.function.name() + "_dense", [t], [ca.densify(v) for v in self.function.call([t])]
        )
        object.__setattr__(self, "_dense", dense)
        object.__setattr__(self, "_fast", BufferedFunction(dense))
        object.__setattr__(self, "_maps", {})  # mapped Functions by batch size (bounded)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q_r, dq_r, ddq_r)`` at time ``t`` (s) as numpy arrays."""
        q, dq, ddq = self._fast(float(t))
        return q, dq, ddq

    def sample(self, times) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batch evaluation over ``times`` (n,): arrays of shape (n, 4)."""
        times = np.asarray(times, dtype=float).reshape(-1)
        n = times.size
        if n not in self._maps:  # built once per size, not per call
            if len(self._maps) >= _MAX_MAPS:
                self._maps.pop(next(iter(self._maps)))  # the oldest size goes
            self._maps[n] = BufferedFunction(self._dense.map(n))
        q, dq, ddq = (v.reshape(n, 4) for v in self._maps[n](times))
        return q, dq, ddq


def _smoothstep(x):
    """Minimum-jerk transition 0 -> 1 for x in [0, 1] (quintic), clamped outside."""
    xc = ca.fmin(ca.fmax(x, 0), 1)
    return xc**3 * (10 - 15 * xc + 6 * xc**2)


@checked_keywords
def make_reference(
    name: str = "circle",
    *,
    h1: float = 0.4,
    amplitude: float = math.pi / 6,
    period: float = 10.0,
    target=None,
    t_step: float = 1.0,
    duration: float = 0.5,
) -> Reference:
    """Build a reference trajectory.

    Parameters
    ----------
    name : {"circle", "nod", "shake", "tilt", "step"}
        ``"circle"``: eq. 54, the neck-exercise circle
        ``alpha = 0, beta = A sin(2 pi t / period), gamma = A cos(2 pi t / period)``
        with A = pi/6 and period 10 s by default (pi t / 5 in the paper).
        ``"nod"``: pitch ``beta = A sin(2 pi t / period)``; ``"shake"``: yaw alpha;
        ``"tilt"``: roll gamma. ``"step"``: from the home pose to ``target`` (4,)
        with a minimum-jerk transition of ``duration`` s starting at ``t_step`` s.
    h1 : float
        Support length held by the periodic references (m).
    amplitude : float
        Angular amplitude of the periodic references (rad).
    period : float
        Period of the periodic references (s).
    target : array (4,), optional
        Goal pose of ``"step"`` (rad, rad, rad, m); default home.
    t_step : float
        Start time of the step (s).
    duration : float
        Duration of the step's transition (s), > 0.

    Returns
    -------
    Reference
    """
    if name not in REFERENCES:
        raise OptionError(
            f"reference {name!r} is not valid; valid references: {', '.join(REFERENCES)}"
        )
    period = check_number("period", period, unit="s", gt=0)
    duration = check_number("duration", duration, unit="s", gt=0)
    amplitude = check_number("amplitude", amplitude, unit="rad", ge=-math.pi, le=math.pi)
    h1 = check_number("h1", h1, unit="m", gt=0)
    t_step = check_number("t_step", t_step, unit="s")
    if target is not None:
        try:
            target = np.asarray(target, dtype=float).reshape(4)
        except (TypeError, ValueError):
            raise OptionError(f"target = {target!r} must be 4 numbers (rad, rad, rad, m)") from None
        if not np.all(np.isfinite(target)):
            raise OptionError(f"target = {target.tolist()} must be finite")
    t = ca.SX.sym("t")
    w = 2 * math.pi / period
    A = amplitude
    zero = ca.SX(0)
    if name == "circle":
        q = ca.vertcat(zero, A * ca.sin(w * t), A * ca.cos(w * t), h1)
        desc = f"eq. 54: beta = {A:.4g} sin({w:.4g} t), gamma = {A:.4g} cos({w:.4g} t), h1 = {h1}"
    elif name in ("nod", "shake", "tilt"):
        axis = {"shake": 0, "nod": 1, "tilt": 2}[name]
        comps = [zero, zero, zero, ca.SX(h1)]
        comps[axis] = A * ca.sin(w * t)
        q = ca.vertcat(*comps)
        desc = f"{name}: q[{axis}] = {A:.4g} sin({w:.4g} t), h1 = {h1}"
    else:
        home = np.array([0.0, 0.0, 0.0, h1])
        goal = home if target is None else np.asarray(target, dtype=float).reshape(4)
        s = _smoothstep((t - t_step) / duration)
        q = ca.DM(home) + (ca.DM(goal) - ca.DM(home)) * s
        desc = f"step: home -> {goal.tolist()} at t = {t_step} s over {duration} s"
    dq = ca.jacobian(q, t)
    ddq = ca.jacobian(dq, t)
    fn = ca.Function(f"reference_{name}", [t], [q, dq, ddq], ["t"], ["q_r", "dq_r", "ddq_r"])
    return Reference(name, fn, desc)


REFERENCES: tuple[str, ...] = ("circle", "nod", "shake", "tilt", "step")
