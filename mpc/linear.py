"""Linear analysis of the sampled closed loop about a static pose (python-control).

The plant ``dx = f(x, u)`` is linearised at rest at the pose (``A = df/dx``,
``B = df/du``, u = [theta (5), U]) and discretised exactly over one control step
``h`` with the winch command held (ZOH) or ramped by its feed-forward rate (FOH):

    x_{k+1} = Phi x_k + G0 u_k + G1 du_k,
    Phi = e^{A h},  G0 = int_0^h e^{A (h - s)} B ds,  G1 = int_0^h e^{A (h - s)} B s ds,

(one matrix exponential of ``[[A, B, 0], [0, 0, I], [0, 0, 0]] h``). The controller
is linearised as ``u_k = K_u x_k``, ``du_k = K_du x_k`` (Jacobians of its step
Function at the static reference), so the closed loop is
``x_{k+1} = (Phi + G0 K_u + G1 K_du) x_k`` -- a discrete ``control.StateSpace``.

The sliding-mode law has fractional powers whose derivatives are unbounded at zero
error rate; it is linearised at a small rate error ``rate_offset`` (default
1e-4 rad/s), the equivalent gain at that error level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import control
import numpy as np
import scipy.linalg

from cpppms_ocp.errors import OptionError
from cpppms_ocp.io import atomic_write_json
from cpppms_ocp.model import DISTURBANCE, CpppmsModel
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.results import Result, Status, save_folder

from .plant import HOLDS

__all__ = ["LinearAnalysis", "linearize_closed_loop"]


@dataclass(kw_only=True)
class LinearAnalysis(Result):
    """Discrete closed loop about a pose.

    Attributes
    ----------
    system : control.StateSpace
        Discrete closed loop (dt = control step), state ``x = [q, dq, P]``, input: a
        perturbation of the generalized force demand (4), output: q (4).
    poles : ndarray of complex
        Discrete poles (z-plane).
    spectral_radius : float
        ``max |z|``; below 1 the sampled loop is stable.
    s_poles : ndarray of complex
        Equivalent continuous poles ``ln(z) / dt`` (rad/s).
    damping : ndarray
        Damping ratios of ``s_poles``.
    dt : float
        Control step (s).
    hold : str
        Winch hold between control instants.
    """

    system: control.StateSpace
    poles: np.ndarray
    spectral_radius: float
    s_poles: np.ndarray
    damping: np.ndarray
    dt: float
    hold: str

    @property
    def stable(self) -> bool:
        """True if the sampled loop is stable (spectral radius < 1)."""
        return bool(self.spectral_radius < 1.0)

    @property
    def status(self) -> Status:
        """COMPLETED if the poles are finite, else SOLVER_FAILED."""
        return Status.COMPLETED if np.isfinite(self.spectral_radius) else Status.SOLVER_FAILED

    def save(self, folder) -> list[str]:
        """Write ``linear_<hold>_<dt>.json`` (poles, spectral radius) into ``folder``."""
        path = save_folder(folder) / f"linear_{self.hold}_{self.dt:g}.json"
        atomic_write_json(
            path,
            {
                "dt": self.dt,
                "hold": self.hold,
                "spectral_radius": self.spectral_radius,
                "stable": self.stable,
                "poles": [[z.real, z.imag] for z in self.poles],
                "s_poles": [[s.real, s.imag] for s in self.s_poles],
                "damping": self.damping,
            },
        )
        return [str(path)]

    def summary(self, label: str = "") -> str:
        """Spectral radius and the four slowest poles; ``label`` prefixes the line."""
        order = np.argsort(-np.abs(self.poles))
        worst = order[:4]
        parts = [
            f"{label}dt = {self.dt:g} s, hold = {self.hold}: spectral radius "
            f"{self.spectral_radius:.6f} ({'stable' if self.stable else 'UNSTABLE'})"
        ]
        for i in worst:
            s = self.s_poles[i]
            parts.append(
                f"    |z| = {abs(self.poles[i]):.6f}, s = {s.real:9.3f} {s.imag:+9.2f}j rad/s, "
                f"zeta = {self.damping[i]:.3f}"
            )
        return "\n".join(parts)


@checked_keywords
def linearize_closed_loop(
    model: CpppmsModel,
    controller,
    dt: float = 1e-3,
    hold: str = "feedforward",
    q0=None,
    rate_offset: float = 1e-4,
) -> LinearAnalysis:
    """Linearise the sampled closed loop about ``q0`` (default home) at rest.

    Parameters
    ----------
    model : CpppmsModel
        The plant and the controller's model.
    controller : Controller
        SMC or PD (its step Function is differentiated).
    dt : float
        Control step (s).
    hold : {"feedforward", "zoh"}
        Winch command between control instants.
    q0 : array (4,), optional
        Pose of the linearisation (default home).
    rate_offset : float
        Rate error at which the loop is linearised (rad/s, m/s): ``sig`` is not
        differentiable at a zero rate error (module docstring).

    Returns
    -------
    LinearAnalysis
    """
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not 0 < dt < math.inf:
        raise OptionError(f"dt = {dt!r} s must be a finite number > 0")
    if hold not in HOLDS:
        raise OptionError(f"hold = {hold!r} is not valid; valid: {', '.join(HOLDS)}")
    if not (isinstance(rate_offset, (int, float)) and 0 < rate_offset < math.inf):
        raise OptionError(f"rate_offset = {rate_offset!r} rad/s must be a finite number > 0")
    q0 = model.home if q0 is None else model.check_q(q0)
    zero = np.zeros(4)
    ref = (q0, zero, zero)
    x_lin = np.concatenate([q0, zero, [model.params.P_mean]])
    x_lin[8] = controller.step(0.0, x_lin, ref).pressure_ref
    cmd = controller.step(0.0, x_lin, ref)
    u0 = cmd.u
    xs, us = ca.SX.sym("x", 9), ca.SX.sym("u", 6)
    f = ca.Function(model.ode)(xs, us)
    AB = ca.Function("AB", [xs, us], [ca.jacobian(f, xs), ca.jacobian(f, us)])
    A, B = (np.array(M.full()) for M in AB(x_lin, u0))
    n, m = 9, 6
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n] = A
    big[:n, n : n + m] = B
    big[n : n + m, n + m :] = np.eye(m)
    E = scipy.linalg.expm(big * dt)
    Phi, G0, G1 = E[:n, :n], E[:n, n : n + m], E[:n, n + m :]
    # controller Jacobians at the static reference (a small rate offset for the SMC)
    xc = ca.SX.sym("x", 9)
    gains = controller.gain_vector()
    out = controller.step_function(xc, q0, zero, zero, gains, ca.DM.zeros(DISTURBANCE.size))
    K = ca.Function("K", [xc], [ca.jacobian(out, xc)])
    x_eval = x_lin.copy()
    x_eval[4:8] += rate_offset
    J = np.array(K(x_eval).full())
    K_theta, K_dtheta, K_U = J[0:5], J[5:10], J[10:11]
    K_u = np.vstack([K_theta, K_U])
    K_du = np.vstack([K_dtheta, np.zeros((1, 9))]) if hold == "feedforward" else np.zeros((6, 9))
    A_cl = Phi + G0 @ K_u + G1 @ K_du
    # input: a generalized-force perturbation through the allocation (d theta / d w)
    C = np.hstack([np.eye(4), np.zeros((4, 5))])
    sys = control.StateSpace(A_cl, np.zeros((9, 4)), C, np.zeros((4, 4)), dt)
    z = np.linalg.eigvals(A_cl)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.log(z.astype(complex)) / dt
        zeta = np.where(np.abs(s) > 0, -s.real / np.abs(s), 1.0)
    return LinearAnalysis(
        system=sys,
        poles=z,
        spectral_radius=float(np.max(np.abs(z))),
        s_poles=s,
        damping=zeta,
        dt=dt,
        hold=hold,
    )
