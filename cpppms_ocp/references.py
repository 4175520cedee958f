"""Reference trajectories ``q_r(t)`` with analytic ``dq_r`` and ``ddq_r``.

Each reference is a CasADi expression in time, differentiated symbolically, so the
rates are exact and the same :class:`casadi.Function` serves the controllers, the
NMPC (which evaluates it inside its OCP) and the C export.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .compiled import BufferedFunction
from .errors import ModelInputError, OptionError
from .options import check_number, checked_keywords

__all__ = [
    "REFERENCES",
    "Reference",
    "load_plan_arrays",
    "make_reference",
    "plan_files",
    "plan_reference",
]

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
    file=None,
) -> Reference:
    """Build a reference trajectory.

    Parameters
    ----------
    name : {"circle", "nod", "shake", "tilt", "step", "plan"}
        ``"circle"``: eq. 54, the neck-exercise circle
        ``alpha = 0, beta = A sin(2 pi t / period), gamma = A cos(2 pi t / period)``
        with A = pi/6 and period 10 s by default (pi t / 5 in the paper).
        ``"nod"``: pitch ``beta = A sin(2 pi t / period)``; ``"shake"``: yaw alpha;
        ``"tilt"``: roll gamma. ``"step"``: from the home pose to ``target`` (4,)
        with a minimum-jerk transition of ``duration`` s starting at ``t_step`` s.
        ``"plan"``: a plan written by ``cpppms plan`` (:func:`plan_reference` of
        its nodes) starting at ``t_step`` s.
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
    file : path-like, optional
        ``"plan"``: the plan's folder (or its ``plan.npz``).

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
    if name == "plan":
        if file is None:
            raise OptionError("reference 'plan' needs file= (a folder written by cpppms plan)")
        arrays = load_plan_arrays(file)
        return plan_reference(*arrays, t_start=t_step, source=str(file))
    if file is not None:
        raise OptionError(f"file= is only valid with reference 'plan', not {name!r}")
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


REFERENCES: tuple[str, ...] = ("circle", "nod", "shake", "tilt", "step", "plan")

#: the quintic Hermite basis in power form: row j gives the coefficients of s^j of
#: [p0, h v0, h^2 a0, h^2 a1, h v1, p1]
_HERMITE5 = np.array(
    [
        [1, 0, 0, 0, 0, 0],
        [0, 1, 0, 0, 0, 0],
        [0, 0, 0.5, 0, 0, 0],
        [-10, -6, -1.5, 0.5, -4, 10],
        [15, 8, 1.5, -1, 7, -15],
        [-6, -3, -0.5, 0.5, -3, 6],
    ]
)


@checked_keywords
def plan_reference(times, q, dq, ddq, *, t_start: float = 0.0, source: str = "") -> Reference:
    """A reference through planned nodes: quintic Hermite pieces matching ``q``,
    ``dq`` and ``ddq`` at every node (so ``dq_r`` and ``ddq_r`` are the exact
    derivatives of ``q_r``, continuous), the first node held before ``t_start`` and
    the last after the plan's end.

    Parameters
    ----------
    times : array (n,)
        Node times from the plan's start (s), increasing, ``n >= 2``.
    q, dq, ddq : array (n, 4)
        Pose, rates and accelerations at the nodes.
    t_start : float
        When the plan starts (s).
    source : str
        Where the plan came from (for the description).

    Returns
    -------
    Reference
    """
    times = np.asarray(times, dtype=float).ravel()
    n = times.size
    arrays = []
    for label, a in (("q", q), ("dq", dq), ("ddq", ddq)):
        a = np.asarray(a, dtype=float)
        if a.shape != (n, 4):
            raise ModelInputError(f"plan {label} has shape {a.shape}, expected ({n}, 4)")
        if not np.all(np.isfinite(a)):
            raise ModelInputError(f"plan {label} is not finite")
        arrays.append(a)
    if n < 2 or not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
        raise ModelInputError(f"plan times must be >= 2 increasing finite values, got {n}")
    q, dq, ddq = arrays
    t_start = check_number("t_start", t_start, unit="s")
    h = np.diff(times)
    # power-form coefficients per interval and coordinate: (n - 1, 6, 4)
    data = np.stack(
        [q[:-1], h[:, None] * dq[:-1], h[:, None] ** 2 * ddq[:-1],
         h[:, None] ** 2 * ddq[1:], h[:, None] * dq[1:], q[1:]], axis=1,
    )  # fmt: skip
    coef = np.einsum("ji,kil->kjl", _HERMITE5, data)
    t = ca.SX.sym("t")
    tau = ca.fmin(ca.fmax(t - t_start - times[0], 0), times[-1] - times[0]) + times[0]
    # the interval's start, length and coefficients, selected by a chain of if_else
    sel = ca.DM(np.r_[times[-2], h[-1], coef[-1].ravel()])
    chosen = ca.SX(sel)
    for k in range(n - 3, -1, -1):
        row = ca.DM(np.r_[times[k], h[k], coef[k].ravel()])
        chosen = ca.if_else(tau < times[k + 1], row, chosen)
    s = (tau - chosen[0]) / chosen[1]
    c = ca.reshape(chosen[2:], 4, 6)  # column j: the coefficients of s^j
    powers = ca.vertcat(*[s**j for j in range(6)])
    q_r = c @ powers
    dq_r = ca.jacobian(q_r, t)
    ddq_r = ca.jacobian(dq_r, t)
    fn = ca.Function("reference_plan", [t], [q_r, dq_r, ddq_r], ["t"], ["q_r", "dq_r", "ddq_r"])
    duration = times[-1] - times[0]
    where = f" from {source}" if source else ""
    desc = f"plan{where}: {n} nodes over {duration:.4g} s starting at t = {t_start} s"
    return Reference("plan", fn, desc)


def plan_files(path) -> tuple[Path, Path, Path]:
    """``(folder, plan.npz, plan.json)`` of a plan's folder (or of its ``plan.npz``).

    Parameters
    ----------
    path : path-like
        The plan's folder or its ``plan.npz``.

    Raises
    ------
    ModelInputError
        When either file is missing.
    """
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    npz, meta = folder / "plan.npz", folder / "plan.json"
    for f in (npz, meta):
        if not f.is_file():
            raise ModelInputError(f"plan file {f} not found (a folder written by cpppms plan)")
    return folder, npz, meta


def load_plan_arrays(path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(t, q, dq, ddq)`` of a plan folder written by ``cpppms plan`` (or its
    ``plan.npz``); a plan whose status is not ``optimal`` is refused.

    Parameters
    ----------
    path : path-like
        The plan's folder or its ``plan.npz``.

    Raises
    ------
    ModelInputError
        A missing file or array, or a plan that is not optimal.
    """
    folder, npz, meta = plan_files(path)
    try:
        status = json.loads(meta.read_text()).get("status")
    except (OSError, ValueError) as exc:
        raise ModelInputError(f"{meta}: not a plan's JSON ({exc})") from None
    if status != "optimal":
        raise ModelInputError(f"{folder}: the plan's status is {status!r}, not 'optimal'")
    with np.load(npz) as data:
        for k in ("t", "q", "dq", "ddq"):
            if k not in data:
                raise ModelInputError(f"{npz}: missing array {k!r}")
        return tuple(np.asarray(data[k], dtype=float) for k in ("t", "q", "dq", "ddq"))
