"""Solvers of the trajectory OCP and their result (docs/trajectory.md).

:class:`TrajectorySolver` builds the NLP of a :class:`~mpc.trajectory.TrajectoryOcp`
once (start, target and a fixed duration are parameters) for IPOPT or fatrop and
returns a :class:`PlanResult`: the plan at its nodes, the solver's status, the
objective, and a check of the plan at ``check_resolution`` times the OCP's time
resolution (the plan's inputs applied to the model with RK4 steps of ``h / 10``,
the plant's smoothed tensions and the pressure against their bounds).
:func:`shortest_min_jerk` bisects the duration of the quintic minimum-jerk step
that keeps every bound, the classical reference a minimum-time plan is compared
with.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from cpppms_ocp import interrupts
from cpppms_ocp.allocation import Allocator
from cpppms_ocp.allocation.kernels import iterations_of
from cpppms_ocp.compiled import have_compiler, quiet_stdout
from cpppms_ocp.errors import ModelInputError, SolverError
from cpppms_ocp.io import atomic_savez, atomic_write_json, json_default
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.qplibs import casadi_blasfeo
from cpppms_ocp.references import Reference, plan_files, plan_reference
from cpppms_ocp.results import (
    Result,
    Status,
    acceptable_reason,
    acceptable_stop,
    converged,
    save_folder,
)

from .ocp import TrajectoryOcp
from .options import TrajectoryOptions

__all__ = ["PlanResult", "TrajectorySolver", "load_plan", "shortest_min_jerk"]

#: times the OCP's resolution at which a plan is checked
CHECK_RESOLUTION = 10
#: largest distance (rad, m) from the minimum-jerk step that still counts as on it
PIN_TOL = 1e-5
#: RK4 steps per checked point (the cable modes need steps under about 9 ms)
_CHECK_SUBSTEPS = 4
_COORD = ("alpha", "beta", "gamma", "h1")
_UNIT = ("rad", "rad", "rad", "m")


@dataclass(frozen=True)
class PlanResult(Result):
    """A planned motion.

    Attributes
    ----------
    status : Status
        OPTIMAL (the solver converged, the values are finite and every bound holds
        at the check's resolution), INFEASIBLE (the message names the bound that
        blocks), ITERATION_LIMIT or SOLVER_FAILED.
    message : str
        The outcome in physical units.
    solver : str
        ``"ipopt"`` or ``"fatrop"``.
    objective : float
        The objective's value (s for minimum time).
    duration : float
        The motion's duration T (s).
    t : ndarray (N + 1,)
        Node times (s).
    q, dq, ddq : ndarray (N + 1, 4)
        Pose (rad, rad, rad, m), rates and accelerations at the nodes.
    pressure : ndarray (N + 1,)
        Muscle pressure (Pa).
    theta : ndarray (N + 1, 5)
        Winch angles (rad).
    tensions : ndarray (N + 1, 5)
        Taut-law cable tensions at the nodes (N).
    v : ndarray (N, 5)
        Winch rates held over each interval (rad/s).
    U : ndarray (N,)
        Valve voltage held over each interval (V).
    iterations : int
    solve_time : float
        Wall time of the solve (s).
    check : dict
        ``resolution``, ``tension_range`` (N) and ``pressure_range`` (Pa) of the plan
        re-integrated at that resolution (plant's smoothed law), ``max_node_error``
        (the re-integration's largest distance from the plan's next node, scaled
        state).
    active : dict
        Bounds active at some node: name -> number of nodes.
    start, target : ndarray (4,)
    options : dict
        The OCP's options (for the record).
    w : ndarray
        The NLP's solution (warm starts).
    """

    status: Status
    message: str
    solver: str
    objective: float
    duration: float
    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    pressure: np.ndarray
    theta: np.ndarray
    tensions: np.ndarray
    v: np.ndarray
    U: np.ndarray
    iterations: int
    solve_time: float
    check: dict = field(default_factory=dict)
    active: dict = field(default_factory=dict)
    start: np.ndarray = field(default_factory=lambda: np.zeros(4))
    target: np.ndarray = field(default_factory=lambda: np.zeros(4))
    options: dict = field(default_factory=dict)
    w: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def summary(self) -> str:
        """The outcome in physical units."""
        head = f"plan ({self.solver}): {self.status.value}"
        if not self.status.ok:
            return f"{head}: {self.message}"
        c = self.check
        lo, hi = c.get("tension_range", [math.nan, math.nan])
        plo, phi = c.get("pressure_range", [math.nan, math.nan])
        return (
            f"{head}, duration {self.duration:.4f} s, objective {self.objective:.6g}, "
            f"{self.iterations} iterations in {self.solve_time:.2f} s; checked at "
            f"{c.get('resolution', 0)}x: tensions {lo:.1f}-{hi:.1f} N, pressure "
            f"{plo / 1e3:.1f}-{phi / 1e3:.1f} kPa"
        )

    # what a figure or an animation reads of a run (cpppms_ocp.results.RunRecord)
    @property
    def q_r(self) -> np.ndarray:
        """The plan is its own reference (a run record's ``q_r``)."""
        return self.q

    @property
    def dq_r(self) -> np.ndarray:
        return self.dq

    @property
    def diverged(self) -> bool:
        return False

    @property
    def diverged_at(self) -> float | None:
        return None

    @property
    def reason(self) -> str:
        return ""

    @property
    def metadata(self) -> dict:
        return {"label": f"plan ({self.options.get('objective', '')}, {self.solver})"}

    def errors(self) -> tuple[np.ndarray, np.ndarray]:
        """Zero: the plan is its own reference."""
        return np.zeros_like(self.q), np.zeros_like(self.dq)

    def reference(self, t_start: float = 0.0) -> Reference:
        """The plan as a :class:`~cpppms_ocp.references.Reference` starting at
        ``t_start`` (s): quintic Hermite pieces through the nodes' ``q, dq, ddq``
        (consistent rates), the start before and the target after.

        Raises
        ------
        SolverError
            When the plan is not OPTIMAL (no reference is made of a failed plan).
        """
        if not self.status.ok:
            raise SolverError(
                f"no reference from a plan that is {self.status.value}: {self.message}"
            )
        return plan_reference(self.t, self.q, self.dq, self.ddq, t_start=t_start)

    def save(self, folder) -> list[str]:
        """``plan.npz`` (the arrays) and ``plan.json`` (status, message, check,
        options), atomically."""
        out = save_folder(folder)
        arrays = {k: getattr(self, k) for k in _ARRAYS}
        atomic_savez(out / "plan.npz", **arrays)
        meta = {
            "format": "cpppms-plan-1",
            "status": self.status.value, "message": self.message, "solver": self.solver,
            "objective": self.objective, "duration": self.duration,
            "iterations": self.iterations, "solve_time": self.solve_time,
            "check": self.check, "active": self.active, "options": self.options,
            "start": self.start.tolist(), "target": self.target.tolist(),
        }  # fmt: skip
        atomic_write_json(out / "plan.json", json.loads(json.dumps(meta, default=json_default)))
        return [str(out / "plan.npz"), str(out / "plan.json")]


_ARRAYS = ("t", "q", "dq", "ddq", "pressure", "theta", "tensions", "v", "U", "w")


def solver_iterations(stats: dict, solver: str) -> tuple[int, int]:
    """A solve's iterations, restoration included, and how many were restoration's.

    IPOPT's ``iter_count`` counts its restoration phase's iterations. fatrop's (its C
    interface's ``iterations_count``) does not: after a restoration phase it is the
    count at which the phase started, and the limit ``max_iter`` is reached on the
    iterations of both. fatrop evaluates the Hessian of the Lagrangian once per
    iteration of either phase, so its total is CasADi's ``n_call_nlp_hess_l`` when
    that is larger (a solve of the home to edge motion at N = 100: ``iter_count``
    54, 151 Hessians, stopped at ``max_iter`` 150).

    Parameters
    ----------
    stats : dict
        The solver's ``stats()``.
    solver : str
        ``"ipopt"`` or ``"fatrop"``.

    Returns
    -------
    (int, int)
        Total iterations, and fatrop's restoration iterations beyond ``iter_count``
        (0 for IPOPT, whose count has them).
    """
    counted = iterations_of(stats)
    if solver != "fatrop":
        return counted, 0
    total = max(counted, int(stats.get("n_call_nlp_hess_l", 0) or 0))
    return total, total - counted


def load_plan(path) -> PlanResult:
    """A plan saved by :meth:`PlanResult.save`.

    Parameters
    ----------
    path : path-like
        The plan's folder, or its ``plan.npz``.

    Raises
    ------
    ModelInputError
        Missing files, or arrays of inconsistent shapes.
    """
    _, npz, meta_file = plan_files(path)
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, ValueError) as exc:
        raise ModelInputError(f"{meta_file}: not a plan's JSON ({exc})") from None
    if meta.get("format") != "cpppms-plan-1":
        raise ModelInputError(f"{meta_file}: format {meta.get('format')!r} is not cpppms-plan-1")
    with np.load(npz) as data:
        missing = [k for k in _ARRAYS if k not in data]
        if missing:
            raise ModelInputError(f"{npz}: missing arrays {', '.join(missing)}")
        arrays = {k: np.asarray(data[k]) for k in _ARRAYS}
    n = arrays["t"].size
    for k in ("q", "dq", "ddq", "theta", "tensions"):
        if arrays[k].shape[0] != n:
            raise ModelInputError(f"{npz}: {k} has {arrays[k].shape[0]} rows, t has {n}")
    return PlanResult(
        status=Status(meta["status"]), message=meta["message"], solver=meta["solver"],
        objective=float(meta["objective"]), duration=float(meta["duration"]),
        iterations=int(meta["iterations"]), solve_time=float(meta["solve_time"]),
        check=meta["check"], active=meta["active"], options=meta["options"],
        start=np.array(meta["start"]), target=np.array(meta["target"]), **arrays,
    )  # fmt: skip


class TrajectorySolver:
    """IPOPT or fatrop on a trajectory OCP, built once.

    Parameters
    ----------
    ocp : TrajectoryOcp
        The problem (its options say the solver, tolerance and iteration limit).

    Notes
    -----
    IPOPT gets the NLP's exact derivatives assembled from the stages' (compiled when
    ``compile`` and a C compiler); fatrop detects the OCP structure of the same NLP
    and reads the same derivatives, with the NLP, from a compiled library
    (:meth:`TrajectoryOcp.nlp_library`; its plugin takes no derivative options):
    a short compile for each N, linked to the stages' libraries, which every N
    shares. Without ``compile`` fatrop differentiates the NLP expanded to SX itself.
    """

    def __init__(self, ocp: TrajectoryOcp):
        if not isinstance(ocp, TrajectoryOcp):
            raise TypeError(f"ocp must be a TrajectoryOcp, got {type(ocp).__name__}")
        self.ocp = ocp
        o = ocp.options
        self.solver_name = o.solver
        compiled = have_compiler() if o.compile is None else bool(o.compile)
        opts: dict[str, Any] = {"print_time": False, "error_on_fail": False}
        #: which BLASFEO fatrop runs on (:func:`cpppms_ocp.qplibs.casadi_blasfeo`)
        self.blasfeo: str | None = None
        if o.solver == "ipopt":
            opts.update(ocp.derivatives(compiled=compiled))
            if compiled:  # the objective and the rows through the compiled stages
                nlp = ocp.nlp(ocp.stage_functions(compiled=True))
                # IPOPT's own f, g and multipliers at the end, not the Lagrangian's
                # gradient from CasADi's AD (which compiled functions do not have)
                opts.update({"no_nlp_grad": True, "calc_lam_p": False, "calc_lam_x": False,
                             "calc_f": False, "calc_g": False})  # fmt: skip
            else:  # as SX, expanded (interpreted)
                nlp = ocp.nlp()
                opts["expand"] = True
            # acceptable_iter 0: no stop at IPOPT's looser "acceptable" tolerance; a
            # solve ends converged to tol or at max_iter
            opts["ipopt"] = {
                "print_level": 0, "sb": "yes", "tol": o.tol, "max_iter": o.max_iter,
                "constr_viol_tol": 1e-8, "mu_strategy": "adaptive", "acceptable_iter": 0,
            }  # fmt: skip
        else:
            # fatrop on the optimised BLASFEO when it is set up (docs/qp-libraries.md)
            self.blasfeo = casadi_blasfeo()
            opts.update({
                "structure_detection": "auto", "equality": ocp.equality,
                "fatrop": {
                    "print_level": 0, "tol": o.tol, "max_iter": o.max_iter,
                    # no stop at fatrop's "acceptable" tolerance (as for IPOPT)
                    "acceptable_iter": o.max_iter + 1,
                    # the barrier started at 1e-3 (not 0.1, whose barrier optimum is a
                    # motion of several seconds) and a dual regularisation of 1e-2
                    # mu^(1/4) (not 1e-8) where the constraint Jacobian loses rank:
                    # fatrop then nears the optimum at N = 100 (docs/trajectory.md)
                    "mu_init": 1e-3, "delta_c_stripe": 1e-2,
                },
            })  # fmt: skip
            if compiled:  # the NLP and its derivatives from one compiled library
                nlp = ocp.nlp_library()
            else:  # the plugin differentiates the NLP itself (expanded, interpreted)
                nlp = ocp.nlp()
                opts["expand"] = True
        with quiet_stdout():
            self._nlp = ca.nlpsol("trajectory_nlp", o.solver, nlp, opts)
        self._fine = _fine_check_function(ocp)
        # the static pre-check's allocation (the largest smallest margin), built once
        self._margin_allocator = Allocator(ocp.model, "nlp", objective="margin")
        self._accel = ocp.acceleration.map(ocp.N + 1)
        self._tension = ocp.tension.map(ocp.N + 1)

    @checked_keywords
    def solve(self, start, target, *, duration: float | None = None, initial=None) -> PlanResult:
        """Plan a motion from ``start`` to ``target`` (poses, at rest at both ends).

        Parameters
        ----------
        start, target : array (4,)
            Poses (rad, rad, rad, m).
        duration : float, optional
            The fixed duration (s) of an OCP with a fixed end time (default: the
            options' ``duration``); ignored when the duration is free.
        initial : PlanResult or ndarray, optional
            Warm start: a previous plan or a vector ``w`` of this OCP. A plan on
            another grid (intervals, integrator or degree) is interpolated onto this
            one (:meth:`TrajectoryOcp.interpolate`), e.g. a coarse plan as the
            start of a finer OCP.

        Returns
        -------
        PlanResult
        """
        ocp, o, m = self.ocp, self.ocp.options, self.ocp.model
        start = m.check_q(start, "start")
        target = m.check_q(target, "target")
        if ocp.fixed_duration:
            duration = o.duration if duration is None else duration
            if duration is None or not (np.isfinite(duration) and duration > 0):
                raise ModelInputError(f"duration = {duration} s must be a positive number")
        blocked = self._precheck(start, target)
        if blocked:
            return self._blocked(start, target, blocked)
        par = ocp.parameters(start, target, duration if ocp.fixed_duration else 0.0)
        if initial is None:
            w0 = ocp.guess(start, target, duration if ocp.fixed_duration else 0.3)
        elif isinstance(initial, PlanResult):  # on its own grid: its w (to rounding)
            w0 = ocp.interpolate(initial)
        else:
            w0 = np.asarray(initial.w if isinstance(initial, PlanResult) else initial, float)
            if w0.size != ocp.nw:
                raise ModelInputError(
                    f"initial has {w0.size} values, the OCP {ocp.nw} (N = {ocp.N} intervals)"
                )
        t0 = time.perf_counter()
        sol = interrupts.call(
            self._nlp, x0=w0, p=par, lbx=ocp.lbw, ubx=ocp.ubw, lbg=ocp.lbg, ubg=ocp.ubg
        )
        wall = time.perf_counter() - t0
        st = self._nlp.stats()
        w = np.array(sol["x"].full()).ravel()
        g = np.array(sol["g"].full()).ravel()
        return self._result(start, target, w, g, float(sol["f"]), st, wall)

    def stats(self) -> dict:
        """The NLP solver's statistics of the last solve, as CasADi reports them: the
        return status, the iteration count and the wall time (s) spent in each of the
        NLP's functions (``t_wall_nlp_f``, ``t_wall_nlp_g``, ``t_wall_nlp_grad_f``,
        ``t_wall_nlp_jac_g``, ``t_wall_nlp_hess_l``), the rest of a solve being the
        solver's own work."""
        return dict(self._nlp.stats())

    # ------------------------------------------------------------------ checks
    def _precheck(self, start, target) -> str:
        """The first bound a start or target pose breaks on its own (workspace box,
        static tension range with the margins), or ""."""
        ocp, m = self.ocp, self.ocp.model
        for name, q in (("start", start), ("target", target)):
            for i in range(4):
                if not ocp.q_lo[i] <= q[i] <= ocp.q_hi[i]:
                    return (
                        f"{name} {_COORD[i]} = {q[i]:.4g} {_UNIT[i]} is outside the workspace "
                        f"[{ocp.q_lo[i]:.4g}, {ocp.q_hi[i]:.4g}] {_UNIT[i]}"
                    )
        alloc = self._margin_allocator
        for name, q in (("start", start), ("target", target)):
            tau = np.array(m.inverse_dynamics(q, np.zeros(4), np.zeros(4)).full()).ravel()
            res = alloc.solve(q, np.zeros(4), tau, strict=False)
            T = np.asarray(res.tensions, float)
            if not res.status.ok or not np.all(np.isfinite(T)):
                return f"no static equilibrium at the {name} pose: {res.message}"
            lo, hi = T - ocp.f_lo, ocp.f_hi - T
            i = int(np.argmin(np.minimum(lo, hi)))
            if min(lo[i], hi[i]) < -1e-6:
                side = (f"< f_min + margin {ocp.f_lo:.1f} N" if lo[i] < hi[i]
                        else f"> f_max - margin {ocp.f_hi:.1f} N")  # fmt: skip
                return (
                    f"at the {name} pose cable {i + 1} needs at least {T[i]:.1f} N {side} in "
                    "every static equilibrium"
                    if lo[i] >= hi[i] else
                    f"at the {name} pose cable {i + 1} would need {T[i]:.1f} N {side}"
                )  # fmt: skip
            P = float(res.pressure)
            if not ocp.P_lo - 1e-6 <= P <= ocp.P_hi + 1e-6:
                return (
                    f"at the {name} pose the support needs P = {P / 1e3:.1f} kPa outside "
                    f"[{ocp.P_lo / 1e3:.1f}, {ocp.P_hi / 1e3:.1f}] kPa"
                )
        return ""

    def _blocked(self, start, target, message) -> PlanResult:
        empty = np.zeros((0, 4))
        return PlanResult(
            status=Status.INFEASIBLE, message=message, solver=self.solver_name,
            objective=math.nan, duration=math.nan, t=np.zeros(0), q=empty, dq=empty,
            ddq=empty, pressure=np.zeros(0), theta=np.zeros((0, 5)),
            tensions=np.zeros((0, 5)), v=np.zeros((0, 5)), U=np.zeros(0), iterations=0,
            solve_time=0.0, start=start, target=target, options=self._options(),
        )  # fmt: skip

    def _options(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in self.ocp.options.to_dict().items()}  # fmt: skip

    def _result(self, start, target, w, g, f, st, wall) -> PlanResult:
        ocp = self.ocp
        p, N = ocp.model.params, ocp.N
        parts = ocp.unpack(w)
        z, u, T = parts["z"], parts["u"], parts["duration"]
        x = z * ocp.scale
        t = np.linspace(0.0, T, N + 1)
        ddq = np.array(self._accel(z.T).full()).T
        tensions = np.array(self._tension(z.T).full()).T
        iterations, resto = solver_iterations(st, self.solver_name)
        # a solver's "acceptable" stop (a looser tolerance than tol) is not converged
        acceptable = acceptable_stop(st)
        solver_ok = converged(st)
        finite = bool(np.all(np.isfinite(w)))
        violation, where = self._worst_violation(w, g)
        check = self._check(z, u, T) if finite else {}
        if finite and ocp.path == "min-jerk":
            check["max_pin_error"] = float(
                np.max(np.abs(x[:, :4] - ocp.pinned_pose(start, target)))
            )
        status, message = Status.OPTIMAL, "converged"
        if not finite:
            status, message = Status.SOLVER_FAILED, "the solver returned non-finite values"
        elif not solver_ok:
            max_iter = self.ocp.options.max_iter
            reason = str(st.get("return_status", "failed"))
            if reason.lstrip("-").isdigit():  # fatrop's C interface reports failure only
                reason = f"not converged after {iterations} iterations"
            if resto:
                reason += f", {resto} of them in its restoration phase"
            limit = iterations >= max_iter
            if limit or "Maximum" in reason or "max_iter" in reason.lower():
                status = Status.ITERATION_LIMIT
                reason = f"stopped at max_iter = {max_iter} ({reason})"
            elif acceptable:
                status = Status.SOLVER_FAILED
                reason = acceptable_reason(st, self.solver_name, self.ocp.options.tol)
            elif violation > 1e-5:
                status = Status.INFEASIBLE
            else:  # a stop on a point that keeps every bound: a failure, not infeasibility
                status = Status.SOLVER_FAILED
                where = where or "every row and bound holds"
                where = f"{where} (largest violation {violation:.2g}, within 1e-5)"
            message = f"{self.solver_name}: {reason}; {where}" if where else reason
        elif violation > 1e-5:
            status, message = Status.INFEASIBLE, f"constraint not met: {where}"
        elif check.get("max_pin_error", 0.0) > PIN_TOL:
            status = Status.INFEASIBLE
            message = (f"the minimum-jerk step cannot be followed within the bounds: the pose "
                       f"stays up to {check['max_pin_error']:.3g} rad or m off it")  # fmt: skip
        else:
            lo, hi = check["tension_range"]
            plo, phi = check["pressure_range"]
            if lo < p.f_min or hi > p.f_max:
                status = Status.INFEASIBLE
                message = (f"between the nodes the tensions reach [{lo:.1f}, {hi:.1f}] N, "
                           f"outside [{p.f_min}, {p.f_max}] N: more intervals needed")  # fmt: skip
            elif plo < p.P_min or phi > p.P_max:
                status = Status.INFEASIBLE
                message = (f"between the nodes the pressure reaches [{plo:.0f}, {phi:.0f}] Pa, "
                           f"outside [{p.P_min:.0f}, {p.P_max:.0f}] Pa")  # fmt: skip
        return PlanResult(
            status=status, message=message, solver=self.solver_name, objective=f,
            duration=T, t=t, q=x[:, :4], dq=x[:, 4:8], ddq=ddq, pressure=x[:, 8],
            theta=x[:, 9:], tensions=tensions, v=u[:, :5], U=u[:, 5],
            iterations=iterations, solve_time=wall, check=check,
            active=self._active(z, u, tensions), start=start, target=target,
            options=self._options(), w=w,
        )  # fmt: skip

    def _check(self, z, u, T) -> dict:
        """The plan's inputs applied to the model at CHECK_RESOLUTION x the OCP's
        resolution (RK4), tensions (plant's smoothed law) and pressure there."""
        ocp = self.ocp
        h = T / ocp.N / CHECK_RESOLUTION
        Zf, Tf = self._fine(z[:-1].T, u.T, h)
        Zf, Tf = np.array(Zf.full()), np.array(Tf.full())
        P = Zf[8, :] * ocp.scale[8]
        end = Zf.reshape(ocp.nz, ocp.N, CHECK_RESOLUTION)[:, :, -1]
        err = float(np.max(np.abs(end - z[1:].T))) if ocp.N else 0.0
        Tn = np.array(self._tension(z.T).full())
        return {
            "resolution": CHECK_RESOLUTION,
            "tension_range": [float(min(Tf.min(), Tn.min())), float(max(Tf.max(), Tn.max()))],
            "pressure_range": [float(min(P.min(), z[0, 8] * ocp.scale[8])),
                               float(max(P.max(), z[0, 8] * ocp.scale[8]))],
            "max_node_error": err,
        }  # fmt: skip

    def _active(self, z, u, tensions) -> dict:
        ocp = self.ocp
        tol = 1e-3
        act: dict[str, int] = {}

        def add(name, n):
            if n:
                act[name] = int(n)

        for i in range(5):
            add(f"cable {i + 1} at f_min + margin", np.sum(tensions[:, i] <= ocp.f_lo + tol))
            add(f"cable {i + 1} at f_max - margin", np.sum(tensions[:, i] >= ocp.f_hi - tol))
            add(f"winch {i + 1} rate at its limit", np.sum(np.abs(u[:, i]) >= ocp.v_max - tol))
        P = z[:, 8] * ocp.scale[8]
        add("pressure at P_min + margin", np.sum(P <= ocp.P_lo + 1.0))
        add("pressure at P_max - margin", np.sum(P >= ocp.P_hi - 1.0))
        add("valve voltage at its limit", np.sum(np.abs(u[:, 5]) >= ocp.U_max - tol))
        return act

    def _worst_violation(self, w, g) -> tuple[float, str]:
        """The largest violation of a row or a variable bound, and its description."""
        ocp = self.ocp
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(w))):
            return math.inf, "non-finite values"
        # the rows in their units (N, rad/s^2, ...), not as the solver saw them scaled
        viol_g = np.maximum(ocp.lbg - g, g - ocp.ubg) * ocp.row_scale
        viol_w = np.maximum(ocp.lbw - w, w - ocp.ubw)
        ig, iw = int(np.argmax(viol_g)), int(np.argmax(viol_w))
        if max(viol_g[ig], viol_w[iw]) <= 0:
            return 0.0, ""
        if viol_g[ig] >= viol_w[iw]:
            return float(viol_g[ig]), _describe_row(ocp, ig, g[ig] * ocp.row_scale[ig])
        return float(viol_w[iw]), _describe_variable(ocp, iw, w[iw])


# ---------------------------------------------------------------- helpers
def _fine_check_function(ocp: TrajectoryOcp) -> ca.Function:
    """``(Z0 (14 x N), U (6 x N), h) -> (Z (14 x N R), T (5 x N R))``: the state
    and the plant's tensions every ``h`` from every node under its interval's input,
    R = CHECK_RESOLUTION points per interval, each reached by 4 RK4 steps."""
    z, u, h = ca.SX.sym("z", ocp.nz), ca.SX.sym("u", 6), ca.SX.sym("h")
    f = ocp.dynamics
    zs, Ts = [], []
    zk = z
    hs = h / _CHECK_SUBSTEPS
    for _ in range(CHECK_RESOLUTION):
        for _ in range(_CHECK_SUBSTEPS):  # RK4 steps well inside its stability limit
            k1 = f(zk, u)
            k2 = f(zk + hs / 2 * k1, u)
            k3 = f(zk + hs / 2 * k2, u)
            k4 = f(zk + hs * k3, u)
            zk = zk + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        xa = ca.DM(ocp.scale) * zk
        zs.append(zk)
        Ts.append(ocp.model.tensions_smooth(xa[:4], xa[4:8], xa[9:]))
    interval = ca.Function("traj_check_interval", [z, u, h], [ca.horzcat(*zs), ca.horzcat(*Ts)])
    Z0, U, H = ca.MX.sym("Z0", ocp.nz, ocp.N), ca.MX.sym("U", 6, ocp.N), ca.MX.sym("h")
    Zs, Tf = interval.map(ocp.N)(Z0, U, H)
    return ca.Function("traj_check", [Z0, U, H], [Zs, Tf])


def _stage_rows(ocp: TrajectoryOcp) -> list[tuple[int, int, str]]:
    """``(first row, rows, kind)`` of every block of rows, in order."""
    out = []
    r = 0
    n0, n1 = ocp.stage0.numel_out(1), ocp.stage.numel_out(1)
    for k in range(ocp.N):
        out.append((r, ocp.nx, f"gap:{k}"))
        r += ocp.nx
        n = n0 if k == 0 else n1
        out.append((r, n, f"stage:{k}"))
        r += n
    out.append((r, ocp.terminal.numel_out(0), f"terminal:{ocp.N}"))
    return out


def _describe_row(ocp: TrajectoryOcp, i: int, value: float) -> str:
    """A row's meaning and its value, in units (for the status of a failed solve)."""
    rest_labels = [*_COORD, *(f"d{c}" for c in _COORD), *(f"dd{c}" for c in _COORD)]
    for first, n, kind in _stage_rows(ocp):
        if not first <= i < first + n:
            continue
        what, k_txt = kind.split(":")
        k, j = int(k_txt), i - first
        if what == "gap":
            return f"the dynamics of interval {k} are not met (gap {abs(value):.3g})"
        if what == "terminal":
            if j >= 5:
                return f"the target's rest condition on {rest_labels[j - 5]} is off by {value:.3g}"
            cable = j + 1
        else:
            nc = ocp.n_colloc_rows
            if j < nc:
                return f"the collocation equations of interval {k} are not met ({value:.3g})"
            if j >= nc + ocp.n_tension_rows:  # stage 0: rest at the start, a fixed duration
                i = j - nc - ocp.n_tension_rows
                if i < 12:
                    return f"the start's rest condition on {rest_labels[i]} is off by {value:.3g}"
                return f"the duration is {value:.3g} s off its fixed value"
            cable = (j - nc) % 5 + 1
        if value > ocp.f_hi:
            bound = f"> f_max - margin {ocp.f_hi:.1f} N"
            return f"cable {cable} would need {value:.1f} N {bound} (node {k})"
        return (
            f"cable {cable} would need {value:.1f} N < f_min + margin {ocp.f_lo:.1f} N (node {k})"
        )
    return f"row {i}"


def _describe_variable(ocp: TrajectoryOcp, i: int, value: float) -> str:
    N, nstage, nx = ocp.N, ocp.nstage, ocp.nx
    k, j = divmod(i, nstage)
    names = [*_COORD, *(f"d{c}" for c in _COORD), "P", *(f"theta_{n}" for n in range(1, 6))]
    if k < N and j >= nx:
        j -= nx
        if j < 5:
            return f"winch {j + 1} rate {value:.3g} rad/s beyond its limit {ocp.v_max:.3g} rad/s"
        if j == 5:
            return f"valve voltage {value:.3g} V beyond its limit {ocp.U_max:.3g} V"
        j = (j - 6) % ocp.nz
    if j == nx - 1:
        lo, hi = ocp.options.duration_bounds
        return f"duration {value:.4g} s outside [{lo}, {hi}] s"
    if j == 8:
        P = value * ocp.scale[8]
        return (f"pressure {P / 1e3:.1f} kPa outside [{ocp.P_lo / 1e3:.1f}, "
                f"{ocp.P_hi / 1e3:.1f}] kPa (node {k})")  # fmt: skip
    return (f"{names[j]} = {value:.4g} outside [{ocp.z_lo[j]:.4g}, {ocp.z_hi[j]:.4g}] "
            f"(node {k})")  # fmt: skip


@checked_keywords
def shortest_min_jerk(
    model,
    start,
    target,
    options: TrajectoryOptions | None = None,
    *,
    bracket: tuple[float, float] = (0.05, 0.5),
    rel_tol: float = 1e-3,
    max_iter: int = 300,
    tol: float = 1e-6,
) -> tuple[float, PlanResult]:
    """The shortest duration of the quintic minimum-jerk step from ``start`` to
    ``target`` for which inputs exist that keep every bound of the trajectory OCP
    (bisection on the duration; the pose pulled onto the step at every node: on it
    within ``PIN_TOL`` = 1e-5 rad or m counts as followed).

    Parameters
    ----------
    model : CpppmsModel
    start, target : array (4,)
        Poses (rad, rad, rad, m).
    options : TrajectoryOptions, optional
        Intervals, margins and limits (the objective and duration are set here).
    bracket : (float, float)
        Durations (s) to search between; the upper one must be feasible.
    rel_tol : float
        Relative width of the final bracket.
    max_iter : int
        The solver's iteration limit per duration tried (at most the options').
    tol : float
        The solver's tolerance for each duration tried (> 0). A verdict of
        feasibility: the bounds, the pose's distance from the step and the check at
        10x are tested on the solution itself, and the step pulled on by a weight of
        :data:`~mpc.trajectory.ocp.PIN_WEIGHT` leaves the NLP too ill-conditioned
        for the options' default of 1e-10.

    Returns
    -------
    (float, PlanResult)
        The shortest feasible duration (s) found and its plan.

    Raises
    ------
    SolverError
        When the upper end of ``bracket`` is not feasible.
    """
    options = TrajectoryOptions() if options is None else options
    lo, hi = (float(b) for b in bracket)
    if not 0 < lo < hi:
        raise ModelInputError(f"bracket = {bracket} s must be two increasing positive durations")
    # an infeasible duration ends at the iteration limit: a lower one keeps the
    # bisection's failures short
    opts = dataclasses.replace(
        options, objective="effort", duration=hi, max_iter=min(options.max_iter, max_iter),
        tol=tol,
    )  # fmt: skip
    solver = TrajectorySolver(TrajectoryOcp(model, opts, path="min-jerk"))
    best = solver.solve(start, target, duration=hi)
    if not best.status.ok:
        raise SolverError(
            f"the minimum-jerk step of {hi} s is not feasible: {best.message}", result=best
        )
    while (hi - lo) > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        res = solver.solve(start, target, duration=mid, initial=best)
        if res.status.ok:
            hi, best = mid, res
        else:
            lo = mid
    return hi, best
