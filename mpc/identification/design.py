"""Optimal experiment design: the excitation that makes an identification precise
(docs/identification.md, "Experiment design").

The excitation is the rig's raw commands over a fixed duration ``T``: the winch
rates ``v`` (5, rad/s) and the valve voltage ``U`` (V), held over each of ``N``
intervals, the winch angles their integral. An optimal control problem on the full
model (:func:`~mpc.identification.fit.model_functions`: the fit's own ODE and
sensor readings) chooses them to maximise the information the record will hold on
the chosen parameters:

- state ``[x (9), theta (5), S (9 x n_p)]`` with ``S = dx / d delta`` the
  sensitivity of the plant's state to the parameters' relative changes
  (``p_j = nominal_j + display_j delta_j``, :attr:`IdentParameter.display`), from
  ``dS/dt = f_x S + f_p D``, ``S(0) = 0`` (the start is known: at rest);
- Gauss-Legendre collocation of degree ``d`` on every interval (A-stable, the
  states at the collocation points are variables), the same scheme for ``x`` and
  ``S``: ``S`` is the exact derivative of the discretised trajectory;
- the Fisher information of the record, ``F = int J^T W J dt`` with
  ``J = h_x S + h_p D`` the fitted channels' sensitivity
  (:data:`~mpc.identification.fit.FIT_CHANNELS`) and ``W`` each channel's samples
  per second over its noise variance (the rig's sensors by default), by the
  collocation quadrature;
- the criterion (Kiefer's family, on ``F`` in relative units): ``"D"``
  ``-log det F / n_p``, ``"A"`` ``log trace F^-1``, ``"E"``
  ``log trace F^-k / k`` (``k = e_power``; the largest variance as ``k`` grows),
  plus ``w_effort`` times the mean squared scaled input;
- subject to the bounds on the plant, at every node and collocation point: the
  taut-law tensions in ``[f_min + m, f_max - m]``, the pressure in
  ``[P_min + m, P_max - m]``, the pose in the workspace box and the muscle's valid
  range, the rates ``|dq| <= dq_max``, and ``|v| <= (1 - margin) v_max``,
  ``|U| <= (1 - margin) U_max``; the start at rest at ``q_start`` with the
  pressure ``P_start`` (the winch angles balance it), and by default the end at rest
  at the same pose.

IPOPT solves it (limited-memory Hessian; exact first derivatives by CasADi). The
design is written as a commands table (``cpppms record --commands``) and as a
reference of its pose trajectory (:class:`ExcitationDesign.reference`; under a
controller the valve is the controller's, so the commands are the experiment).
The predicted 95% intervals are ``1.96 sqrt(diag F^-1)``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import casadi as ca
import numpy as np

from cpppms_ocp import CpppmsModel, Params
from cpppms_ocp.errors import OptionError, SolverError
from cpppms_ocp.io import atomic_write_json
from cpppms_ocp.options import option, options_class
from cpppms_ocp.results import Result, Status

from ..estimation.sensors import CHANNELS, RigSensorOptions
from .fit import FIT_CHANNELS, model_functions
from .parameters import IdentParameter, parameter_set

__all__ = [
    "CRITERIA",
    "DesignOptions",
    "ExcitationDesign",
    "design_excitation",
]

Criterion = Literal["D", "A", "E"]
CRITERIA = get_args(Criterion)
Check = Literal["tracked", "commands"]
CHECKS = get_args(Check)


@options_class
class DesignOptions:
    """Options of :func:`design_excitation` (module docstring).

    Attributes
    ----------
    duration : float
        The experiment's length T (s), in (0, 600].
    intervals : int
        Intervals N over which the commands are held (>= 4).
    degree : int
        Collocation degree d (1 to 4).
    criterion : {"D", "A", "E"}
        D-, A- or E-optimal (module docstring).
    e_power : int
        ``k`` of the E criterion, one of 2, 4, 8, 16.
    w_effort : float
        Weight of the mean squared scaled input (``v / v_max``, ``U / U_max``), >= 0:
        it keeps the optimum smooth where the information is flat.
    w_smooth : float
        Weight of the mean squared step of the scaled inputs from one interval to
        the next, >= 0: steps excite the cables' fast modes, which the collocation
        grid does not resolve (:meth:`ExcitationDesign.simulator_check` measures
        what it misses).
    tension_margin : float
        ``f_min + m <= T_i <= f_max - m`` (N), >= 0: room for the plant's parameter
        error (the design is made on the nominal model).
    pressure_margin : float
        ``P_min + m <= P <= P_max - m`` (Pa), >= 0.
    v_max : float
        Winch rate limit (rad/s), > 0.
    U_max : float or None
        Valve voltage limit (V); None: the model's ``U_max``.
    input_margin : float
        The inputs stay this fraction inside ``v_max`` and ``U_max``, in [0, 0.5).
    q_min, q_max : 4 floats
        The workspace box (rad, rad, rad, m); ``h1`` is also kept inside the muscle's
        valid range.
    dq_max : 4 floats
        Rate limits (rad/s, rad/s, rad/s, m/s), > 0.
    q_start : 4 floats or None
        The start (and end) pose at rest (rad, rad, rad, m); None: the model's home.
    P_start : float or None
        The muscle's pressure at the start (Pa); None: ``P_mean`` (what
        ``cpppms record --commands`` starts from when the table gives none).
    return_to_start : bool
        End at rest at the start pose.
    periods : int
        The excitation repeats a period of ``duration / periods`` that many times:
        the OCP is over one period, which ends where it started (at rest at the
        start pose, with the start's pressure and winch angles), and the
        information is ``periods`` times the period's (the carry-over of a
        parameter error from one period into the next neglected). Short periods
        make the OCP small.
    robust : float
        The designed parameters' error the bounds must survive, relative (0: none):
        the tensions, the pressure and the pose keep their bounds moved by
        ``robust sum_j |d y / d delta_j|``, the first-order worst case of every
        designed parameter off by that fraction (the design is made on the nominal
        model and replayed open loop on the rig).
    dt_record : float
        The record's row step (s): the sample rate of every channel without a
        period of its own.
    tol : float
        IPOPT's tolerance, > 0 (on the criterion's gradient: it is a logarithm, so
        1e-4 is a relative change of the information).
    max_iter : int
        IPOPT's iteration limit (>= 1).
    history : int
        Pairs the limited-memory Hessian keeps (IPOPT's
        ``limited_memory_max_history``).
    criterion_change, acceptable_iter : float, int
        Also converged (IPOPT's "solved to acceptable level") when the criterion
        changes by less than ``criterion_change`` (relative) at each of
        ``acceptable_iter`` iterations in a row with the rows within ``row_tol``
        and the complementarity within 1e-2 (IPOPT's default): the limited-memory
        Hessian rarely brings the gradient of a nonconvex criterion down to
        ``tol``, the information stops growing well before. An acceptable stop on
        tiny steps, the criterion still moving, is not a solved design.
    row_tol : float
        The largest row violation a solved design may keep, in (0, 1e-2]: IPOPT's
        acceptable level and the verdict's bound. The rows are the scaled gaps and
        collocation equations (angles in rad, rates in rad/s and m/s, the pressure
        in units of ``P_mean``, the sensitivities alike) and the path rows (N, Pa,
        rad, m); the simulator check judges the design on the plant besides.
    print_level : int
        IPOPT's output, 0 (none) to 12.
    compile : bool or None
        Compile the stage Function and its Jacobian with the system C compiler
        (default: if one is found; the library is cached, about 50 s the first
        time for five parameters).
    check : {"tracked", "commands"}
        How the simulator check runs the design before it can be called optimal
        (:meth:`ExcitationDesign.simulator_check`): ``"tracked"`` (default), the
        NMPC tracks the design's pose with the winches while the valve plays its
        voltage (:class:`~mpc.identification.ValveExcitation`, what ``cpppms record
        --excitation`` runs); ``"commands"``, every command open loop.
    """

    duration: float = option(10.0, gt=0.0, le=600.0, unit="s")
    intervals: int = option(100, kind="int", ge=4)
    degree: int = option(2, kind="int", ge=1, le=4)
    criterion: str = option("D", kind="choice", choices=CRITERIA)
    e_power: int = option(8, kind="choice", choices=(2, 4, 8, 16))
    w_effort: float = option(1e-3, ge=0.0)
    w_smooth: float = option(0.1, ge=0.0)
    tension_margin: float = option(20.0, ge=0.0, unit="N")
    pressure_margin: float = option(5e3, ge=0.0, unit="Pa")
    v_max: float = option(30.0, gt=0.0, unit="rad/s")
    U_max: float | None = option(None, gt=0.0, none_ok=True, unit="V")
    input_margin: float = option(0.1, ge=0.0, lt=0.5)
    q_min: tuple[float, ...] = option((-0.6, -0.6, -0.6, 0.0), kind="vector", size=4)
    q_max: tuple[float, ...] = option((0.6, 0.6, 0.6, 1.0), kind="vector", size=4)
    dq_max: tuple[float, ...] = option((3.0, 3.0, 3.0, 0.5), kind="vector", size=4, gt=0.0)
    q_start: tuple[float, ...] | None = option(None, kind="vector", size=4, none_ok=True)
    P_start: float | None = option(None, gt=0.0, none_ok=True, unit="Pa")
    return_to_start: bool = option(True, kind="bool")
    periods: int = option(1, kind="int", ge=1, le=1000)
    robust: float = option(0.1, ge=0.0, le=0.5)
    dt_record: float = option(1e-3, gt=0.0, le=1.0, unit="s")
    tol: float = option(1e-4, gt=0.0)
    max_iter: int = option(300, kind="int", ge=1)
    history: int = option(10, kind="int", ge=1, le=100)
    criterion_change: float = option(1e-3, gt=0.0, lt=1.0)
    acceptable_iter: int = option(10, kind="int", ge=1)
    row_tol: float = option(1e-6, gt=0.0, le=1e-2)
    print_level: int = option(0, kind="int", ge=0, le=12)
    compile: bool | None = option(None, kind="bool", none_ok=True)
    check: str = option("tracked", kind="choice", choices=CHECKS)

    def _check(self) -> None:
        if self.periods > 1 and not self.return_to_start:
            raise OptionError(f"periods = {self.periods} needs return_to_start = True")
        if np.any(np.asarray(self.q_min) >= np.asarray(self.q_max)):
            raise OptionError(f"q_min = {self.q_min} must be below q_max = {self.q_max}")


def _channel_weights(sensors: RigSensorOptions, dt_record: float) -> np.ndarray:
    """Samples per second over the noise variance of each fitted channel (1/(s u^2))."""
    from ..estimation.sensors import CHANNEL_GROUP

    sig = sensors.sigmas()
    periods = sensors.periods
    w = np.zeros(len(FIT_CHANNELS))
    for i, name in enumerate(FIT_CHANNELS):
        c = CHANNELS.index(name)
        period = periods[CHANNEL_GROUP[c]] or dt_record
        w[i] = (1.0 / max(period, dt_record)) / max(sig[c], 1e-12) ** 2
    return w


def _chol_logdet_inv(F: ca.SX, n: int) -> tuple[ca.SX, ca.SX]:
    """``log det F`` and ``F^-1`` of a symmetric positive definite SX matrix, by
    Cholesky (n small)."""
    L = [[ca.SX(0) for _ in range(n)] for _ in range(n)]
    for j in range(n):
        s = F[j, j] - sum((L[j][k] ** 2 for k in range(j)), ca.SX(0))
        L[j][j] = ca.sqrt(s)
        for i in range(j + 1, n):
            t = F[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0))
            L[i][j] = t / L[j][j]
    logdet = 2 * sum((ca.log(L[j][j]) for j in range(n)), ca.SX(0))
    Lm = ca.SX(n, n)
    for i in range(n):
        for j in range(i + 1):
            Lm[i, j] = L[i][j]
    Linv = ca.solve(Lm, ca.SX.eye(n))  # triangular: exact in SX
    return logdet, ca.mtimes(Linv.T, Linv)


def _criterion_function(n: int, criterion: str, e_power: int) -> ca.Function:
    F = ca.SX.sym("F", n, n)
    Fs = 0.5 * (F + F.T)
    logdet, Finv = _chol_logdet_inv(Fs, n)
    if criterion == "D":
        phi = -logdet / n
    elif criterion == "A":
        phi = ca.log(ca.trace(Finv))
    else:
        M = Finv
        for _ in range(int(round(math.log2(e_power)))):
            M = ca.mtimes(M, M)
        phi = ca.log(ca.trace(M)) / e_power
    return ca.Function("design_criterion", [F], [phi], ["F"], ["phi"])


@dataclass(kw_only=True)
class ExcitationDesign(Result):
    """An optimal excitation.

    Attributes
    ----------
    status : Status
        ``OPTIMAL`` only when IPOPT converged, every value is finite, every row
        holds (``options.row_tol``) and the simulator keeps the design (:attr:`check`).
    message : str
        The largest predicted interval, or why it failed.
    iterations : int
        IPOPT's iterations.
    solve_time : float
        Wall time of the design (s).
    active : dict
        The input and pressure bounds the design rides (within 1 %).
    check : dict
        :meth:`simulator_check` of a solved design (status OPTIMAL only if it
        holds).
    parameters : list of IdentParameter
        The parameters it is designed for.
    criterion : str
        ``"D"``, ``"A"`` or ``"E"``.
    t : ndarray (N + 1,)
        The nodes (s).
    x : ndarray (N + 1, 9)
        The nominal model's state at the nodes.
    theta : ndarray (N + 1, 5)
        The winch angles at the nodes (rad).
    v : ndarray (N, 5)
        The winch rates over each interval (rad/s).
    U : ndarray (N,)
        The valve voltage over each interval (V).
    ddq : ndarray (N + 1, 4)
        The pose's accelerations at the nodes (rad/s^2, m/s^2).
    fisher : ndarray (n_p, n_p)
        The predicted Fisher information in relative units.
    predicted_intervals : ndarray (n_p,)
        Predicted 95% half-widths, relative (``1.96 sqrt(diag F^-1)``, in units of
        each parameter's :attr:`~IdentParameter.display`).
    value : float
        The criterion at the solution.
    options : DesignOptions
        The options it was made with.
    solution : dict
        The NLP's primal-dual point and what continuing from it needs
        (``design_excitation(..., initial=design)``).
    """

    status: Status = Status.SOLVER_FAILED
    message: str = ""
    iterations: int = 0
    solve_time: float = 0.0
    active: dict = field(default_factory=dict)
    parameters: list = field(default_factory=list)
    criterion: str = "D"
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    x: np.ndarray = field(default_factory=lambda: np.zeros((0, 9)))
    theta: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    v: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    U: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ddq: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    fisher: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    predicted_intervals: np.ndarray = field(default_factory=lambda: np.zeros(0))
    value: float = float("nan")
    options: Any = None
    check: dict = field(default_factory=dict)
    #: the NLP's primal-dual point (``w``, ``lam_x``, ``lam_g``), its objective scale
    #: and last barrier parameter, the parameters' names and the model: what
    #: ``design_excitation(..., initial=design)`` continues from
    solution: dict = field(default_factory=dict, repr=False)

    def simulator_check(
        self, params: Params | None = None, *, q_tol: float = 5e-3, controller=None
    ) -> dict:
        """The design run on the project's simulator (RK4, 0.25 ms) at ``params``
        (default the paper's): the largest pose deviation from the design's path,
        and the tensions and pressure against their bounds.

        Parameters
        ----------
        params : Params, optional
            The model.
        q_tol : float
            The largest pose deviation (rad, m) the run may have from the design:
            open loop, beyond it the collocation grid is too coarse for the model;
            tracked, the controller cannot follow the path.
        controller : Controller, optional
            None: every command (one period) open loop. A controller: it tracks the
            design's pose over the whole experiment while the valve plays the
            design's voltage (:meth:`excitation`).

        Returns
        -------
        dict
            ``ok``, ``message``, ``mode`` ("commands" or "tracked"),
            ``pose_deviation`` (4), ``tension`` and ``pressure`` ranges.
        """
        from cpppms_ocp.references import make_reference

        from ..simulate import simulate
        from .record import CommandPlayback

        params = Params() if params is None else params
        model = CpppmsModel(params)
        dt = self.options.dt_record
        if controller is None:
            t, cmd = self.commands()
            T1 = float(self.t[-1])
            keep = t <= T1 + 1e-12
            ctrl = CommandPlayback(model, t[keep], cmd[keep], float(self.x[0, 8]))
            ref = make_reference("step", h1=float(self.x[0, 3]))
            t_nodes, q_nodes = self.t, self.x[:, :4]
        else:
            ctrl, ref = self.excitation(controller), self.reference()
            T1 = float(self.options.periods * self.t[-1])
            t_nodes, q_nodes = self._tiled()[:2]
        x0 = None if controller is None else self.x[0]  # at rest, the design's pressure
        res = simulate(model, ctrl, ref, T1, dt, dt_log=dt, uncertainty="none",
                       progress=False, x0=x0)  # fmt: skip
        q, T, P = np.asarray(res.q), np.asarray(res.tensions), np.asarray(res.pressure)
        idx = np.clip(np.rint(t_nodes / dt).astype(int), 0, q.shape[0] - 1)
        dev = np.abs(q[idx] - q_nodes).max(axis=0)
        problems = []
        if res.diverged:
            problems.append(f"the run stopped: {res.reason}")
        if dev.max() > q_tol:
            why = "more intervals" if controller is None else "the controller cannot follow it"
            problems.append(f"pose {dev.max():.2e} off the design (> {q_tol:g}): {why}")
        if T.min() < params.f_min or T.max() > params.f_max:
            problems.append(
                f"tensions {T.min():.1f} to {T.max():.1f} N outside [{params.f_min:g}, "
                f"{params.f_max:g}] N"
            )
        if P.min() < params.P_min or P.max() > params.P_max:
            problems.append(
                f"pressure {P.min():.0f} to {P.max():.0f} Pa outside [{params.P_min:g}, "
                f"{params.P_max:g}] Pa"
            )
        return {
            "ok": not problems,
            "message": "; ".join(problems) or "the simulator keeps the design",
            "mode": "commands" if controller is None else "tracked",
            "pose_deviation": dev.tolist(),
            "tension": [float(T.min()), float(T.max())],
            "pressure": [float(P.min()), float(P.max())],
        }

    def names(self) -> list[str]:
        """The parameters' names."""
        return [p.name for p in self.parameters]

    def commands(self, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The commands sampled every ``dt`` (s; default the options' ``dt_record``):
        ``(t (n,), commands (n, 11))`` in the record's :data:`COMMAND_COLUMNS`."""
        dt = self.options.dt_record if dt is None else float(dt)
        T = float(self.t[-1])  # one period
        n = int(round(self.options.periods * T / dt)) + 1
        t = np.arange(n) * dt
        tau = np.where(t < n * dt - 0.5 * dt, np.mod(t + 1e-12, T) - 1e-12, T)  # in the period
        tau = np.clip(tau, 0.0, T)
        k = np.clip(np.searchsorted(self.t, tau + 1e-12, side="right") - 1, 0, self.v.shape[0] - 1)
        theta = self.theta[k] + self.v[k] * (tau - self.t[k])[:, None]
        return t, np.column_stack([theta, self.v[k], self.U[k]])

    def record(self, dt: float | None = None):
        """The commands as an :class:`~mpc.identification.ExperimentRecord` with no
        channel but the start's pressure (``cpppms record --commands`` reads it)."""
        from .record import ExperimentRecord

        t, cmd = self.commands(dt)
        ch = np.full((t.size, len(CHANNELS)), np.nan)
        ch[0, CHANNELS.index("pressure")] = self.x[0, 8]
        meta = {
            "sensors": "none",
            "periods": [None] * 5,
            "source": "cpppms excite",
            "criterion": self.criterion,
            "parameters": self.names(),
        }
        return ExperimentRecord(t=t, commands=cmd, channels=ch, metadata=meta)

    def _tiled(self) -> tuple[np.ndarray, ...]:
        """``t, q, dq, ddq, P, theta`` at the nodes of every period (a period's last
        node is the next one's first)."""
        periods = self.options.periods if self.options is not None else 1
        T1 = float(self.t[-1])
        parts = [self.t, self.x[:, :4], self.x[:, 4:8], self.ddq, self.x[:, 8], self.theta]
        tiled = [[] for _ in parts]
        for k in range(periods):
            first = 0 if k == 0 else 1
            for out, a in zip(tiled, parts):
                out.append(a[first:] + k * T1 if a is self.t else a[first:])
        return tuple(np.concatenate(a) for a in tiled)

    def reference(self, t_start: float = 0.0):
        """The pose trajectory of the whole experiment (every period) as a reference
        (quintic Hermite pieces through the nodes' ``q, dq, ddq``), for a
        controller, :meth:`excitation` or the study."""
        from cpppms_ocp.references import plan_reference

        t, q, dq, ddq = self._tiled()[:4]
        return plan_reference(t, q, dq, ddq, t_start=t_start, source="cpppms excite")

    def excitation(self, controller):
        """The design as a rig runs it: ``controller`` tracks :meth:`reference` with
        the winches, the valve plays the design's voltage
        (:class:`~mpc.identification.ValveExcitation`)."""
        from .record import ValveExcitation

        t, cmd = self.commands()
        return ValveExcitation(controller, t, cmd[:, 10])

    def summary(self) -> str:
        periods = self.options.periods if self.options is not None else 1
        rows = [
            f"{self.criterion}-optimal excitation of {periods * self.t[-1]:.1f} s "
            f"({periods} x {self.t[-1]:.3g} s) "
            f"({self.status.value}, {self.iterations} iterations, {self.solve_time:.1f} s): "
            f"{self.message}",
            "",
            "| parameter | predicted 95% interval (relative) |",
            "|---|---|",
        ]
        rows += [f"| {n} | {w:.3e} |" for n, w in zip(self.names(), self.predicted_intervals)]
        return "\n".join(rows)

    def to_dict(self) -> dict[str, Any]:
        return {
            "status": self.status.value,
            "message": self.message,
            "iterations": self.iterations,
            "solve_time": self.solve_time,
            "criterion": self.criterion,
            "value": self.value,
            "parameters": self.names(),
            "predicted_intervals": self.predicted_intervals.tolist(),
            "fisher": self.fisher.tolist(),
            "t": self.t.tolist(),
            "x": self.x.tolist(),
            "theta": self.theta.tolist(),
            "v": self.v.tolist(),
            "U": self.U.tolist(),
            "options": self.options.to_dict() if self.options is not None else None,
            "active": self.active,
            "check": self.check,
        }

    def save(self, folder, *, format: str = "csv") -> list[str]:
        """``commands.<format>`` (the table ``cpppms record --commands`` replays),
        ``plan.npz`` and ``plan.json`` (the pose trajectory, read by
        ``--reference plan --reference-file``), ``design.json`` and ``design.md``;
        atomically."""
        from cpppms_ocp.io import atomic_savez, atomic_write_text

        from .record import save_record

        out = Path(folder)
        out.mkdir(parents=True, exist_ok=True)
        files = [save_record(out / f"commands.{format}", self.record())]
        t, q, dq, ddq, P, theta = self._tiled()  # every period: the whole experiment
        atomic_savez(out / "plan.npz", t=t, q=q, dq=dq, ddq=ddq, pressure=P, theta=theta)
        atomic_write_json(out / "plan.json", {
            "format": "cpppms-plan-1", "source": "cpppms excite",
            "status": self.status.value, "message": self.message,
            "duration": float(t[-1]),
        })  # fmt: skip
        files += [str(out / "plan.npz"), str(out / "plan.json")]
        atomic_write_json(out / "design.json", self.to_dict())
        atomic_write_text(out / "design.md", self.summary() + "\n")
        return [str(f) for f in files] + [str(out / "design.json"), str(out / "design.md")]


class _Transcription:
    """The design's NLP for one problem (sizes, options, nominal values)."""

    def __init__(self, params: Params, pars: list[IdentParameter], options: DesignOptions,
                 sensors: RigSensorOptions):  # fmt: skip
        o = options
        self.params, self.pars, self.options = params, pars, o
        n_p = len(pars)
        self.n_p = n_p
        model = CpppmsModel(params)
        fns = model_functions(params, pars)
        fj, hj = fns["f"], fns["h"]
        p0 = np.array([p.nominal for p in pars])
        N, d = int(o.intervals), int(o.degree)
        self.N, self.d = N, d
        ns = 14 + 9 * n_p
        self.ns = ns
        # state scales: x (pressure in P_mean), theta, then S row by row like x
        sx = np.ones(9)
        sx[8] = params.P_mean
        self.sc = np.r_[sx, np.ones(5), np.tile(sx, n_p)]
        Sc = ca.DM(self.sc)
        U_max = float(o.U_max if o.U_max is not None else params.U_max)
        keep = 1.0 - o.input_margin
        self.v_max, self.U_max = keep * o.v_max, keep * U_max
        w_ch = _channel_weights(sensors, o.dt_record)
        # the values the stage reads as data (one compiled stage serves every value
        # of the designed parameters and every sensor set): p0, display, weights
        self.pd = np.r_[p0, np.array([p.display for p in pars]), w_ch]
        PD = ca.SX.sym("pd", self.pd.size)
        P0, Dv, Wc = PD[:n_p], PD[n_p : 2 * n_p], PD[2 * n_p :]

        Z = ca.SX.sym("z", ns)
        u = ca.SX.sym("u", 6)
        Zp = Sc * Z
        x, th = Zp[:9], Zp[9:14]
        S = ca.reshape(Zp[14:], 9, n_p)
        f, fx, fp = fj(x, th, u[5], P0)
        dS = ca.mtimes(fx, S) + ca.mtimes(fp, ca.diag(Dv))
        dz = ca.vertcat(f, u[:5], ca.vec(dS)) / Sc
        self.dyn = ca.Function("design_dyn", [Z, u, PD], [dz])
        y, yx, yp = hj(x, th, P0)
        J = ca.mtimes(yx, S) + ca.mtimes(yp, ca.diag(Dv))
        G = ca.mtimes(J.T, ca.mtimes(ca.diag(Wc), J))
        self.info = ca.Function("design_info", [Z, PD], [G])
        T_taut = y[:5]  # the fit's tensions (the load cells' reading at their nominal)
        acc = ca.substitute(f[4:8], u, ca.DM.zeros(6))
        self.acc = ca.Function("design_acc", [Z, PD], [acc])

        # bounds of one state (physical -> scaled)
        lo_h, hi_h = params.h1_range
        q_lo, q_hi = np.array(o.q_min, float), np.array(o.q_max, float)
        q_lo[3], q_hi[3] = max(q_lo[3], lo_h + 1e-3), min(q_hi[3], hi_h - 1e-3)
        dq = np.array(o.dq_max, float)
        P_lo, P_hi = params.P_min + o.pressure_margin, params.P_max - o.pressure_margin
        if not P_lo < P_hi:
            raise OptionError(f"pressure_margin = {o.pressure_margin} Pa leaves no pressure range")
        f_lo, f_hi = params.f_min + o.tension_margin, params.f_max - o.tension_margin
        if not f_lo < f_hi:
            raise OptionError(f"tension_margin = {o.tension_margin} N leaves no tension range")
        self.f_lo, self.f_hi, self.P_lo, self.P_hi = f_lo, f_hi, P_lo, P_hi
        free = np.full(5 + 9 * n_p, np.inf)
        z_lo = np.r_[q_lo, -dq, P_lo, -free] / self.sc
        z_hi = np.r_[q_hi, dq, P_hi, free] / self.sc
        self.z_lo, self.z_hi = z_lo, z_hi
        # the path rows at a point: the taut-law tensions and, with a robust error
        # kappa, the tensions, pressure and pose moved by kappa sum_j |J_ij| (the
        # first-order worst case of every designed parameter off by kappa)
        kappa = float(o.robust)
        rows, r_lo, r_hi = [T_taut], [f_lo * np.ones(5)], [f_hi * np.ones(5)]
        if kappa > 0:
            eps = ca.DM(np.r_[1e-3 * np.ones(5), 1e-6, 1.0, 1e-6 * np.ones(3)])
            Jsel = ca.vertcat(J[:5, :], J[5, :], J[6, :], J[7:10, :])  # T, h1, P, angles
            radius = kappa * ca.sum2(ca.sqrt(Jsel**2 + ca.repmat(eps**2, 1, n_p)))
            qv = ca.vertcat(x[:3], x[3])
            rq = ca.vertcat(radius[7:10], radius[5])
            rows += [T_taut + radius[:5], T_taut - radius[:5], x[8] + radius[6],
                     x[8] - radius[6], qv + rq, qv - rq]  # fmt: skip
            r_lo += [f_lo * np.ones(10), P_lo * np.ones(2), np.tile(q_lo, 2)]
            r_hi += [f_hi * np.ones(10), P_hi * np.ones(2), np.tile(q_hi, 2)]
        self.path = ca.Function("design_path", [Z, PD], [ca.vertcat(*rows)])
        self.path_lo, self.path_hi = np.concatenate(r_lo), np.concatenate(r_hi)
        self.n_path = self.path_lo.size

        tau = ca.collocation_points(d, "legendre")
        C, Dc, B = ca.collocation_coeff(tau)
        Xk, Xc = ca.SX.sym("X", ns), ca.SX.sym("Xc", ns * d)
        uk, h = ca.SX.sym("u", 6), ca.SX.sym("h")
        pk = ca.SX.sym("pd", self.pd.size)
        Zc = ca.reshape(Xc, ns, d)
        Zall = ca.horzcat(Xk, Zc)
        zdot = ca.mtimes(Zall, C)
        coll, Fk, T_rows = [], ca.SX(n_p, n_p), [self.path(Xk, pk)]
        for j in range(d):
            coll.append(h * self.dyn(Zc[:, j], uk, pk) - zdot[:, j])
            Fk += h * float(B[j]) * self.info(Zc[:, j], pk)
            T_rows.append(self.path(Zc[:, j], pk))
        z_end = ca.mtimes(Zall, Dc)
        reg = h * (ca.sumsqr(uk[:5] / self.v_max) + (uk[5] / self.U_max) ** 2)
        self.stage = ca.Function(
            "design_stage", [Xk, Xc, uk, h, pk],
            [z_end, ca.vertcat(*coll), ca.vertcat(*T_rows), ca.vec(Fk), reg],
            ["X", "Xc", "u", "h", "pd"], ["X_end", "coll", "path", "F", "reg"],
        )  # fmt: skip
        compile_c = o.compile
        if compile_c is None:
            from cpppms_ocp.compiled import have_compiler

            compile_c = have_compiler()
        if compile_c:  # the stage and its Jacobian in C: ~170x the SX virtual machine
            from cpppms_ocp.compiled import compile_function

            self.stage = compile_function(self.stage, flags=("-O1",), with_jacobian=True)
        self.criterion = _criterion_function(n_p, o.criterion, int(o.e_power))

        q0 = np.array(o.q_start if o.q_start is not None else model.home, float)
        self.q0 = q0
        self.P0 = float(o.P_start if o.P_start is not None else params.P_mean)
        if not (np.all(q0 >= q_lo) and np.all(q0 <= q_hi)):
            raise OptionError(f"q_start = {q0.tolist()} is outside the box [{q_lo}, {q_hi}]")
        if not P_lo <= self.P0 <= P_hi:
            raise OptionError(f"P_start = {self.P0:g} Pa is outside [{P_lo:g}, {P_hi:g}] Pa")
        self._nlp()

    def _nlp(self) -> None:
        N, d, ns, n_p, o = self.N, self.d, self.ns, self.n_p, self.options
        nstage = ns * (1 + d) + 6
        self.nstage = nstage
        W = ca.MX.sym("w", N * nstage + ns)
        Ws = ca.reshape(W[: N * nstage], nstage, N)
        X = Ws[:ns, :]
        Xc = Ws[ns : ns * (1 + d), :]
        U = Ws[ns * (1 + d) :, :]
        XN = W[N * nstage :]
        h = o.duration / o.periods / N
        mapped = self.stage.map(N, "thread", 2)
        pd = ca.DM(self.pd)
        z_end, coll, T_rows, Fk, reg = mapped(X, Xc, U, h, ca.repmat(pd, 1, N))
        nxt = ca.horzcat(X[:, 1:], XN)
        F = ca.reshape(ca.sum2(Fk), n_p, n_p)
        self.F_fn = ca.Function("design_F", [W], [F])
        # the objective: the criterion on F scaled by its trace at the guess (set in
        # solve), and the mean scaled effort
        Fscale = ca.MX.sym("Fscale")
        J = self.criterion(F / Fscale) + o.w_effort * ca.sum2(reg) / (o.duration / o.periods)
        if o.w_smooth > 0:  # steps between the intervals' inputs excite the cables' modes
            su = ca.DM(np.r_[np.full(5, 1 / self.v_max), 1 / self.U_max])
            dU = (U[:, 1:] - U[:, :-1]) * ca.repmat(su, 1, N - 1)
            J += o.w_smooth * ca.sumsqr(dU) / N
        g = [ca.vec(nxt - z_end), ca.vec(coll), ca.vec(T_rows)]
        n_gap, n_coll, reps = ns * N, ns * d * N, (d + 1) * N
        lbg = [np.zeros(n_gap), np.zeros(n_coll), np.tile(self.path_lo, reps)]
        ubg = [np.zeros(n_gap), np.zeros(n_coll), np.tile(self.path_hi, reps)]
        X0 = X[:, 0]
        rest0 = self.acc(X0, pd)
        g.append(rest0)
        lbg.append(np.zeros(4))
        ubg.append(np.zeros(4))
        g.append(self.path(XN, pd))
        lbg.append(self.path_lo)
        ubg.append(self.path_hi)
        if o.return_to_start:
            g.append(self.acc(XN, pd))
            lbg.append(np.zeros(4))
            ubg.append(np.zeros(4))
        if o.periods > 1:  # the period ends where it started: the winches too
            g.append(XN[9:14] - X0[9:14])
            lbg.append(np.zeros(5))
            ubg.append(np.zeros(5))
        self.nlp = {"x": W, "p": Fscale, "f": J, "g": ca.vertcat(*g)}
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        # variable bounds
        u_lo = np.r_[-self.v_max * np.ones(5), -self.U_max]
        u_hi = -u_lo
        stage_lo = np.r_[self.z_lo, np.tile(self.z_lo, d), u_lo]
        stage_hi = np.r_[self.z_hi, np.tile(self.z_hi, d), u_hi]
        lbw = np.r_[np.tile(stage_lo, N), self.z_lo]
        ubw = np.r_[np.tile(stage_hi, N), self.z_hi]
        # the start: q0 at rest, P0, S = 0 (theta free: the rest rows balance it)
        fix = np.r_[self.q0, np.zeros(4), self.P0] / self.sc[:9]
        lbw[:9] = ubw[:9] = fix
        lbw[14:ns] = ubw[14:ns] = 0.0
        if o.return_to_start:
            end = N * nstage
            lbw[end : end + 4] = ubw[end : end + 4] = self.q0
            lbw[end + 4 : end + 8] = ubw[end + 4 : end + 8] = 0.0
        if o.periods > 1:
            lbw[end + 8] = ubw[end + 8] = self.P0 / self.sc[8]
        self.lbw, self.ubw = lbw, ubw

    # ------------------------------------------------------------------ guess
    def rest_theta(self) -> np.ndarray:
        """Winch angles that hold ``q0`` at rest with ``P0`` (least change from the
        allocator's home angles)."""
        from scipy.optimize import least_squares

        from cpppms_ocp.allocation import Allocator, static_demand

        model = CpppmsModel(self.params)
        res = Allocator(model, "realtime").solve(
            self.q0, np.zeros(4), static_demand(model, self.q0)
        )
        th0 = np.asarray(res.theta, float)
        z = np.zeros(self.ns)
        z[:9] = np.r_[self.q0, np.zeros(4), self.P0] / self.sc[:9]

        def resid(th):
            z[9:14] = th
            a = np.asarray(self.acc(z, self.pd)).ravel()
            return np.r_[a * 10.0, 1e-3 * (th - th0)]

        sol = least_squares(resid, th0, xtol=1e-14, ftol=1e-14, gtol=1e-14)
        return sol.x

    def simulate_guess(self, v: np.ndarray, U: np.ndarray, theta0: np.ndarray) -> np.ndarray:
        """A consistent guess: the collocation solution of the commands ``v`` (N, 5),
        ``U`` (N,) from the start, interval by interval (Newton on the collocation
        equations, from the start's state held)."""
        N, d, ns = self.N, self.d, self.ns
        h = self.options.duration / self.options.periods / N
        z = np.zeros(ns)
        z[:9] = np.r_[self.q0, np.zeros(4), self.P0] / self.sc[:9]
        z[9:14] = theta0
        if not hasattr(self, "_solve_interval"):
            Xk, Xc, uk = ca.SX.sym("X", ns), ca.SX.sym("Xc", ns * d), ca.SX.sym("u", 6)
            hh = ca.SX.sym("h")
            z_end, coll = self.stage(Xk, Xc, uk, hh, ca.DM(self.pd))[:2]
            G = ca.Function("design_coll", [Xc, ca.vertcat(Xk, uk, hh)], [coll])
            opts = {"abstol": 1e-12, "max_iter": 50, "error_on_fail": False}
            root = ca.rootfinder("design_coll_root", "newton", G, opts)
            end = ca.Function("design_coll_end", [Xk, Xc, uk, hh], [z_end])
            self._solve_interval = (root, end)
        root, end = self._solve_interval
        w = []
        for k in range(N):
            u = np.r_[v[k], U[k]]
            w.append(z.copy())
            xc = np.asarray(root(np.tile(z, d), np.r_[z, u, h])).ravel()
            w.append(xc)
            w.append(u)
            z = np.asarray(end(z, xc, u, h)).ravel()
        w.append(z)
        return np.concatenate(w)

    def inside(self, w: np.ndarray) -> bool:
        """Whether a guess keeps the path rows and the state bounds (but the end's)."""
        N, d, ns, nstage = self.N, self.d, self.ns, self.nstage
        st = w[: N * nstage].reshape(N, nstage)
        Z = np.vstack([st[:, :ns]] + [st[:, ns * (1 + j) : ns * (2 + j)] for j in range(d)])
        ok = np.all(Z >= self.z_lo - 1e-9) and np.all(Z <= self.z_hi + 1e-9)
        R = np.asarray(self.path.map(Z.shape[0])(Z.T, ca.repmat(ca.DM(self.pd), 1, Z.shape[0]))).T
        return bool(ok and np.all(R >= self.path_lo) and np.all(R <= self.path_hi))

    def unpack(self, w: np.ndarray) -> dict[str, np.ndarray]:
        N, ns, nstage = self.N, self.ns, self.nstage
        st = w[: N * nstage].reshape(N, nstage)
        Z = np.vstack([st[:, :ns], w[N * nstage :][None, :]]) * self.sc
        return {"x": Z[:, :9], "theta": Z[:, 9:14], "v": st[:, -6:-1], "U": st[:, -1]}


def _guess_commands(tr: _Transcription, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Smooth multisine commands at a quarter of the limits (seeded), the winches'
    rates integrating to zero (the pose returns)."""
    rng = np.random.default_rng([seed, 4241])
    N, T = tr.N, tr.options.duration / tr.options.periods
    t = (np.arange(N) + 0.5) * T / N
    v = np.zeros((N, 5))
    U = np.zeros(N)
    for j in range(6):
        s = np.zeros(N)
        for m in range(1, 4):
            s += rng.normal() * np.cos(2 * np.pi * m * t / T + rng.uniform(0, 2 * np.pi))
        s -= s.mean()
        s /= max(np.abs(s).max(), 1e-12)
        if j < 5:
            v[:, j] = 0.05 * tr.v_max * s
        else:
            U = 0.25 * tr.U_max * s
    return v, U


def design_excitation(
    params,
    model_params: Params | None = None,
    *,
    options: DesignOptions | None = None,
    sensors: RigSensorOptions | None = None,
    seed: int = 0,
    initial: ExcitationDesign | None = None,
    strict: bool = False,
    **option_values,
) -> ExcitationDesign:
    """The optimal excitation for identifying ``params`` (module docstring).

    Parameters
    ----------
    params : sequence of str or str
        The parameters (:func:`~mpc.identification.parameters.parameter_set`).
    model_params : Params, optional
        The nominal model (default the paper's).
    options : DesignOptions, optional
        The options.
    **option_values
        Fields of :class:`DesignOptions` over ``options`` (an unknown name raises
        with the valid ones).
    sensors : RigSensorOptions, optional
        The sensors' noise and periods (default the rig's).
    seed : int
        Seed of the starting guess (a multisine).
    initial : ExcitationDesign, optional
        Continue from this design's primal-dual point (IPOPT warm-started at its
        last barrier parameter, with a fresh limited-memory Hessian), e.g. one that
        stopped at ``max_iter``: the same parameters, model and transcription
        options (else ``OptionError``).
    strict : bool
        Raise :class:`~cpppms_ocp.errors.SolverError` unless the status is OPTIMAL.

    Returns
    -------
    ExcitationDesign
    """
    t_start = time.perf_counter()
    model_params = Params() if model_params is None else model_params
    options = DesignOptions() if options is None else options
    if option_values:
        options = options.replace(**option_values)
    sensors = RigSensorOptions() if sensors is None else sensors
    pars = parameter_set(params, model_params)
    hyst = [p.name for p in pars if p.group in ("hysteresis", "hysteresis_width")]
    if hyst:
        raise OptionError(
            f"parameters {hyst} cannot be designed for (the design's model has no "
            "hysteresis state); design for the others and fit the hysteresis from the record"
        )
    if initial is not None:  # before any work
        _check_initial(initial, pars, model_params, options)
    tr = _Transcription(model_params, pars, options, sensors)
    multipliers: dict[str, Any] = {}
    warm_opts: dict[str, Any] = {}
    if initial is not None:  # its point, objective scale, multipliers and last barrier
        start = initial.solution
        w0, fscale = np.asarray(start["w"], float), float(start["fscale"])
        multipliers = {"lam_x0": start["lam_x"], "lam_g0": start["lam_g"]}
        warm_opts = {
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-9,
            "ipopt.warm_start_bound_frac": 1e-9,
            "ipopt.warm_start_slack_bound_push": 1e-9,
            "ipopt.warm_start_slack_bound_frac": 1e-9,
            "ipopt.warm_start_mult_bound_push": 1e-9,
            "ipopt.mu_init": float(start["mu"]),
        }
    else:
        theta0 = tr.rest_theta()
        v, U = _guess_commands(tr, seed)
        for _ in range(12):  # a guess inside the tension and state bounds: smaller until it is
            w0 = tr.simulate_guess(v, U, theta0)
            if tr.inside(w0):
                break
            v, U = 0.5 * v, 0.5 * U
        F0 = np.asarray(tr.F_fn(w0))
        fscale = float(np.trace(F0) / tr.n_p)
        if not (np.isfinite(fscale) and fscale > 0):
            names = [p.name for p in pars]
            raise SolverError(f"the starting guess holds no information on {names}")
    solver = ca.nlpsol("design", "ipopt", tr.nlp, {
        **warm_opts,
        "ipopt.hessian_approximation": "limited-memory",
        "ipopt.tol": options.tol,
        "ipopt.max_iter": options.max_iter,
        "ipopt.print_level": options.print_level,
        "ipopt.sb": "yes",
        "ipopt.mu_strategy": "adaptive",
        "ipopt.limited_memory_max_history": options.history,
        "ipopt.mumps_pivot_order": 5,  # METIS: half the auto choice's time here
        "ipopt.acceptable_tol": 1e10,
        "ipopt.acceptable_dual_inf_tol": 1e10,
        "ipopt.acceptable_compl_inf_tol": 1e-2,  # IPOPT's default (1e-6 blocked every stop)
        "ipopt.acceptable_constr_viol_tol": options.row_tol,
        "ipopt.acceptable_obj_change_tol": options.criterion_change,
        "ipopt.acceptable_iter": options.acceptable_iter,
        "ipopt.constr_viol_tol": min(1e-8, options.row_tol),
        "print_time": False,
    })  # fmt: skip
    w0 = np.clip(w0, tr.lbw, tr.ubw)
    sol = solver(x0=w0, p=fscale, lbx=tr.lbw, ubx=tr.ubw, lbg=tr.lbg, ubg=tr.ubg, **multipliers)
    stats = solver.stats()
    w = np.asarray(sol["x"]).ravel()
    g = np.asarray(sol["g"]).ravel()
    F = options.periods * np.asarray(tr.F_fn(w))
    parts = tr.unpack(w)
    rs = stats.get("return_status")
    unsettled = rs == "Solved_To_Acceptable_Level" and not _settled(stats, options)
    ok_solver = rs in ("Solve_Succeeded", "Solved_To_Acceptable_Level") and not unsettled
    viol = max(
        float(np.max(np.maximum(tr.lbg - g, 0.0), initial=0.0)),
        float(np.max(np.maximum(g - tr.ubg, 0.0), initial=0.0)),
    )
    finite = np.all(np.isfinite(w)) and np.all(np.isfinite(F))
    try:
        Finv = np.linalg.inv(0.5 * (F + F.T))
        widths = 1.96 * np.sqrt(np.clip(np.diag(Finv), 0.0, None))
    except np.linalg.LinAlgError:
        widths = np.full(tr.n_p, np.inf)
    if ok_solver and finite and viol < options.row_tol:
        status = Status.OPTIMAL
        message = (
            f"largest predicted relative 95% interval {widths.max():.3e} "
            f"({pars[int(np.argmax(widths))].name})"
        )
    else:
        status = {
            "Maximum_Iterations_Exceeded": Status.ITERATION_LIMIT,
            "Infeasible_Problem_Detected": Status.INFEASIBLE,
        }.get(rs, Status.SOLVER_FAILED)
        message = f"IPOPT: {rs}; largest row violation {viol:.2e}"
        if unsettled:
            change = _last_change(stats, options.acceptable_iter)
            message = (
                f"IPOPT stopped at its acceptable level, but the criterion still changed by "
                f"{change:.1e} (relative) within its last {options.acceptable_iter} iterations "
                f"(criterion_change {options.criterion_change:g}); largest row violation "
                f"{viol:.2e}"
            )
    active = _active(tr, parts)
    nodes = [w[k * tr.nstage : k * tr.nstage + tr.ns] for k in range(tr.N)] + [w[-tr.ns :]]
    ddq = np.vstack([np.asarray(tr.acc(z, tr.pd)).ravel() for z in nodes])
    design = ExcitationDesign(
        status=status,
        message=message,
        iterations=int(stats.get("iter_count", 0)),
        solve_time=time.perf_counter() - t_start,
        active=active,
        parameters=pars,
        criterion=options.criterion,
        t=np.linspace(0.0, options.duration / options.periods, tr.N + 1),
        x=parts["x"],
        theta=parts["theta"],
        v=parts["v"],
        U=parts["U"],
        ddq=ddq,
        fisher=F,
        predicted_intervals=widths,
        value=float(sol["f"]),
        options=options,
        solution={
            "w": w,
            "lam_x": np.asarray(sol["lam_x"]).ravel(),
            "lam_g": np.asarray(sol["lam_g"]).ravel(),
            "fscale": fscale,
            "mu": _last_mu(stats),
            "names": [p.name for p in pars],
            "params": model_params,
        },  # fmt: skip
    )
    if status is Status.OPTIMAL:  # on the simulator, as the rig runs it
        tracker = None
        if options.check == "tracked":
            from ..nmpc import NMPCController

            tracker = NMPCController(CpppmsModel(model_params))
        design.check = check = design.simulator_check(model_params, controller=tracker)
        if not check["ok"]:
            design.status = Status.SOLVER_FAILED
            design.message = f"the simulator leaves the design: {check['message']}"
    if strict and design.status is not Status.OPTIMAL:  # the simulator's verdict included
        raise SolverError(f"excitation design: {design.status.value}: {design.message}")
    return design


def _settled(stats: dict, options: DesignOptions) -> bool:
    """Whether IPOPT's "acceptable level" is the criterion's settling (its relative
    change below ``criterion_change`` at each of the last ``acceptable_iter``
    iterations), not a stall: IPOPT also stops at an acceptable point when its steps
    become tiny, and its own test reads the objective as it scales it."""
    return bool(_last_change(stats, options.acceptable_iter) < options.criterion_change)


def _last_change(stats: dict, k: int) -> float:
    """The largest relative change of the objective, ``|f_i - f_{i-1}| / max(1,
    |f_i|)``, over IPOPT's last ``k`` iterations (inf if it holds fewer or a
    non-finite one)."""
    obj = np.asarray(stats.get("iterations", {}).get("obj", []), float)
    k = int(k)
    if obj.size < k + 1 or not np.all(np.isfinite(obj[-(k + 1) :])):
        return math.inf
    tail = obj[-(k + 1) :]
    return float(np.max(np.abs(np.diff(tail)) / np.maximum(1.0, np.abs(tail[1:]))))


def _last_mu(stats: dict) -> float:
    """IPOPT's barrier parameter at its last iteration (0.1, its default start, if the
    statistics hold none)."""
    mu = stats.get("iterations", {}).get("mu", [])
    return float(mu[-1]) if len(mu) and np.isfinite(mu[-1]) and mu[-1] > 0 else 0.1


#: the options that shape the design's NLP: a continued design must share them
_SHAPE = ("duration", "intervals", "degree", "periods", "return_to_start", "robust",
          "criterion", "e_power", "tension_margin", "pressure_margin")  # fmt: skip


def _check_initial(initial, pars, model_params, options) -> None:
    """Refuse a design to continue from that is not of this problem."""
    if not isinstance(initial, ExcitationDesign):
        raise OptionError(f"initial must be an ExcitationDesign, got {type(initial).__name__}")
    sol = initial.solution
    if not sol:
        raise OptionError("initial holds no solution to continue from")
    names = [p.name for p in pars]
    if sol["names"] != names:
        raise OptionError(f"initial designs {sol['names']}, this design {names}")
    if sol["params"] != model_params:
        raise OptionError("initial was designed on another model's parameters")
    differ = [k for k in _SHAPE if getattr(options, k) != getattr(initial.options, k)]
    if differ:
        raise OptionError(
            "initial has other "
            + ", ".join(
                f"{k} ({getattr(initial.options, k)} != {getattr(options, k)})" for k in differ
            )  # fmt: skip
        )


def _active(tr: _Transcription, parts: dict) -> dict:
    """Which bounds the design touches (within 1 %)."""
    out = {}
    if np.any(np.abs(parts["v"]) >= 0.99 * tr.v_max):
        out["winch rate"] = float(np.abs(parts["v"]).max())
    if np.any(np.abs(parts["U"]) >= 0.99 * tr.U_max):
        out["valve voltage"] = float(np.abs(parts["U"]).max())
    P = parts["x"][:, 8]
    if np.any(P <= tr.P_lo + 0.01 * (tr.P_hi - tr.P_lo)) or np.any(
        P >= tr.P_hi - 0.01 * (tr.P_hi - tr.P_lo)
    ):
        out["pressure"] = [float(P.min()), float(P.max())]
    return out
