"""The :class:`Allocator`: one interface over the allocation backends."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from ..errors import ModelInputError, OptionError, SolverError
from ..model import CpppmsModel
from ..options import unknown_names_error
from ..results import Status
from .base import AllocationBackend, Attempt
from .closed_form import BarycenterBackend, ClosedFormBackend, PunctureBackend
from .custom import AllocationNLP, CustomBackend, builtin_objective
from .kernels import check_vector
from .nlp import NLPBackend
from .options import METHODS, OPTIONS, Method, _Common
from .problem import RECOVERY, AllocationProblem
from .qp import QPBackend
from .realtime import REALTIME, RealtimeBackend
from .result import AllocationResult

__all__ = ["BACKENDS", "DEMAND_LIMIT", "Allocator", "static_demand"]

#: the largest demand entry :meth:`Allocator.solve` takes (N m, N): about a thousand
#: times what the cables and the muscle produce (a larger one is a unit or sign
#: error, not an infeasible demand)
DEMAND_LIMIT = 1e5

#: The backend class of each method.
BACKENDS: dict[str, type[AllocationBackend]] = {
    "realtime": RealtimeBackend,
    "qp": QPBackend,
    "nlp": NLPBackend,
    "closed-form": ClosedFormBackend,
    "puncture": PunctureBackend,
    "barycenter": BarycenterBackend,
}


class Allocator:
    """Allocate tensions and pressure for a demanded generalized force.

    Five cable tensions and the muscle pressure must produce the demand ``w`` (4,):
    ``H(q) f = w`` with ``f = [T_1..T_5, f_p(P)]`` (eq. 44 and the index below it;
    :class:`AllocationProblem`). Three interchangeable methods return the same
    :class:`AllocationResult`: ``"realtime"`` (exact closed form, the default),
    ``"qp"`` (``casadi.conic``), ``"nlp"`` (IPOPT on the smoothed cable law, or a
    built-in ``objective``) and ``"closed-form"`` (the improved closed form of the
    cable-robot literature: fast, feasible when it succeeds, not always optimal),
    ``"puncture"`` (the puncture method: the minimum-norm allocation, or where its
    segment to the improved closed form enters the bounds) and ``"barycenter"`` (the
    mean of the admissible polygon's vertices).
    Infeasible demands give status ``INFEASIBLE`` with the least-violation
    allocation and a message naming what saturates; ``strict=True`` raises
    :class:`~cpppms_ocp.errors.SolverError` instead.

    Parameters
    ----------
    model : CpppmsModel
        The model.
    method : {"nlp", "qp", "realtime", "closed-form", "puncture", "barycenter"}
        Solver strategy. Default ``"realtime"``.
    **options
        The method's options: :class:`RealtimeOptions`, :class:`QPOptions` or
        :class:`NLPOptions` (``strict``, ``weights``, ``tol``, ``warm_start`` for
        all; ``backend``, ``backend_options`` for ``"qp"``; ``max_iter``,
        ``ipopt_tol``, ``ipopt_options`` for ``"nlp"``; ``max_iter``, ``compile``
        for ``"realtime"``). Unknown names raise :class:`OptionError`.
    """

    def __init__(self, model: CpppmsModel, method: Method = "realtime", **options: Any):
        if method not in METHODS:
            raise OptionError(
                f"method = {method!r} is not valid; valid methods: {', '.join(METHODS)}"
            )
        cls = OPTIONS[method]
        unknown = set(options) - set(cls.names())
        if unknown:
            raise unknown_names_error(unknown, f"method {method!r}", cls.names())
        self.model = model
        self.method = method
        self.options = cls(**options)
        objective = getattr(self.options, "objective", "l2")
        if objective != "l2":
            nlp = builtin_objective(model, objective, self.options.weights)
            self.backend = CustomBackend(
                nlp, None, None, name=f"nlp-{objective}", tol=self.options.tol
            )
            self.problem = self.backend.problem
        else:
            self.problem = AllocationProblem(model, self.options.weights)
            self.backend = BACKENDS[method](self.problem, self.options)

    @classmethod
    def from_nlp(
        cls,
        nlp: AllocationNLP,
        solver: str | None = None,
        options: dict | None = None,
        *,
        name: str = "custom",
        strict: bool = False,
        tol: float = 1e-7,
    ) -> Allocator:
        """The allocator solving a user-written :class:`AllocationNLP`.

        Parameters
        ----------
        nlp : AllocationNLP
            The problem (with its objective set).
        solver : str, optional
            A ``casadi.nlpsol`` plugin (default ``"ipopt"``) or, for an LP or QP, a
            ``casadi.qpsol`` plugin (default ``"highs"``).
        options : dict, optional
            Options of the solver plugin.
        name : str
            The method name in results.
        strict : bool
            Raise instead of returning a non-optimal result.
        tol : float
            Feasibility tolerance of the result check (scaled units).

        Returns
        -------
        Allocator
        """
        if nlp._objective is None:
            raise OptionError("no objective: call nlp.minimize(expr) first")
        backend = CustomBackend(nlp, solver, options, name=name, tol=tol)
        return cls.with_backend(nlp.model, backend, strict=strict, tol=tol)

    @classmethod
    def with_backend(
        cls, model: CpppmsModel, backend: AllocationBackend, *, strict=False, tol=1e-9
    ) -> Allocator:
        """An allocator over a prebuilt backend (user-written NLPs,
        :meth:`~cpppms_ocp.allocation.AllocationNLP.allocator`).

        Parameters
        ----------
        model : CpppmsModel
            The model.
        backend : AllocationBackend
            The backend.
        strict : bool
            Raise instead of returning a non-optimal result.
        tol : float
            Feasibility tolerance (scaled units).

        Returns
        -------
        Allocator
        """
        self = cls.__new__(cls)
        self.model = model
        self.method = backend.method
        self.options = _Common(strict=strict, tol=tol)
        self.problem = backend.problem
        self.backend = backend
        return self

    @property
    def name(self) -> str:
        """The method as reported in results (``"qp/<backend>"`` for QPs)."""
        return self.backend.name

    @property
    def compiled(self) -> bool:
        """True if the realtime Function runs compiled."""
        return bool(getattr(self.backend, "compiled", False))

    @property
    def function(self):
        """The realtime method's closed-form ``casadi.Function``."""
        return self.backend.function

    def reset(self) -> None:
        """Forget the warm start."""
        self.backend.reset()

    def solve(self, q, dq, w, strict: bool | None = None, **parameters) -> AllocationResult:
        """Allocate for pose ``q`` (4,), velocity ``dq`` (4,) and demand ``w`` (4,).

        Parameters
        ----------
        q : array (4,)
            Pose (rad, rad, rad, m); outside the model's valid range it raises
            :class:`~cpppms_ocp.errors.ModelInputError`.
        dq : array (4,)
            Velocity (rad/s, m/s).
        w : array (4,)
            Demanded generalized force (N m for the three angles, N along the support),
            each entry within :data:`DEMAND_LIMIT` (else ``ModelInputError``).
        strict : bool, optional
            Override the ``strict`` option for this call.
        **parameters
            Named parameters of a user-written or built-in NLP (e.g. ``previous``
            of ``objective="smooth"``); other methods take none.

        Returns
        -------
        AllocationResult
        """
        q = self.model.check_q(q)
        dq = self.model.check_dq(dq)
        w = check_vector("w", w, 4)
        if max(abs(v) for v in w.tolist()) > DEMAND_LIMIT:
            raise ModelInputError(
                f"w = {w.tolist()} (N m, N m, N m, N) is out of range: a demand beyond "
                f"{DEMAND_LIMIT:g} N m or N is a thousand times what the actuators give"
            )
        t0 = time.perf_counter()
        if parameters and not hasattr(self.backend, "parameters"):
            raise OptionError(
                f"unknown option(s) {sorted(parameters)} for Allocator.solve of method "
                f"{self.name!r}; it takes no parameters"
            )
        attempt = self.backend.solve(q, dq, w, **parameters)
        elapsed = time.perf_counter() - t0
        result = self._finish(w, attempt, elapsed)
        if (self.options.strict if strict is None else strict) and not result.success:
            raise SolverError(f"allocation failed at q = {q.tolist()}: {result.message}", result)
        return result

    def _meets(self, w, residual) -> bool:
        """``|H f - w|`` within tolerance, relative to the demand; False when any of
        it is not finite (an overflowing demand is never met)."""
        r_max = max(abs(r) for r in residual.tolist())  # 4 entries: plain floats are fastest
        w_max = max(abs(v) for v in w.tolist())
        tol = 1e3 * self.options.tol * max(1.0, w_max)
        return math.isfinite(r_max) and math.isfinite(tol) and r_max <= tol

    def _status(self, w, attempt: Attempt, residual) -> Status:
        """OPTIMAL only when the solver said so, the values are finite, the demand is
        met, the bounds hold and so does every constraint the user posed; INFEASIBLE
        for a successful least-violation solve within the bounds; else
        SOLVER_FAILED (the solver's own status in the message)."""
        prob, tol = self.problem, self.options.tol
        y, out = attempt.y, attempt.out
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(out[: RECOVERY.size]))):
            return Status.SOLVER_FAILED
        in_bounds = bool(np.all(y >= prob.y_lo - 10 * tol) and np.all(y <= prob.y_hi + 10 * tol))
        meets = self._meets(w, residual)
        posed = math.isfinite(attempt.violation) and attempt.violation <= 1e3 * tol
        if attempt.solver_ok and in_bounds and meets and posed:
            return Status.OPTIMAL
        if in_bounds and attempt.solver_ok and attempt.detail == "infeasible":
            return Status.INFEASIBLE
        return Status.SOLVER_FAILED

    def _finish(self, w, attempt: Attempt, elapsed: float) -> AllocationResult:
        prob, tol = self.problem, self.options.tol
        out, y = attempt.out, attempt.y
        residual = out[RECOVERY.residual]
        if attempt.detail == "optimal":
            # closed form: the bounds hold by construction; the packed norm and cost.
            # The balance is checked, relative to the demand: an overflowing demand
            # passes the construction but not this
            norm = float(out[REALTIME.norm])
            w_max = max(abs(v) for v in w.tolist())
            if norm <= 1e3 * tol * max(1.0, w_max) and math.isfinite(out.sum()):
                active, message = prob.describe(y, residual, Status.OPTIMAL, 1e3 * tol)
                return AllocationResult(
                    tensions=out[RECOVERY.T],
                    theta=out[RECOVERY.theta],
                    pressure=float(out[RECOVERY.P]),
                    support_force=float(out[RECOVERY.f_p]),
                    status=Status.OPTIMAL,
                    residual=residual,
                    residual_norm=norm,
                    active=active,
                    iterations=int(attempt.iterations),
                    solve_time=elapsed,
                    message=message,
                    method=self.name,
                    cost=float(out[REALTIME.cost]),
                    w=w,
                )
        status = self._status(w, attempt, residual)
        active, message = prob.describe(y, residual, status, 1e3 * tol)
        if status is Status.SOLVER_FAILED and attempt.detail:
            message += f" ({attempt.detail})"
        if status is not Status.OPTIMAL and attempt.violated:
            message += f"; {attempt.violated}"
        if not np.all(np.isfinite(out[: RECOVERY.size])):
            demand = ", ".join(f"{v:.4g}" for v in w.tolist())
            message += f"; no finite allocation for the demand w = [{demand}] (N m, N)"
        if status is not Status.OPTIMAL:
            self.backend.reset()
        return AllocationResult(
            tensions=out[RECOVERY.T],
            theta=out[RECOVERY.theta],
            pressure=float(out[RECOVERY.P]),
            support_force=float(out[RECOVERY.f_p]),
            status=status,
            residual=residual,
            residual_norm=_norm(residual),
            active=active,
            iterations=int(attempt.iterations),
            solve_time=elapsed,
            message=message,
            method=self.name,
            cost=prob.cost(y) if attempt.cost is None else attempt.cost,
            w=w,
        )


def static_demand(model: CpppmsModel, q) -> np.ndarray:
    """Generalized force that holds pose ``q`` at rest: ``g(q)`` (N m, N).

    Parameters
    ----------
    model : CpppmsModel
        The model.
    q : array (4,)
        Pose (rad, rad, rad, m).

    Returns
    -------
    ndarray (4,)
    """
    return np.array(model.gravity(q).full()).ravel()


def _norm(v: np.ndarray) -> float:
    """Euclidean norm without overflow of the squares; inf if an entry is not finite
    (a residual that cannot be computed is not met)."""
    scale = float(np.max(np.abs(v))) if v.size else 0.0
    if not math.isfinite(scale):
        return math.inf
    if scale == 0.0:
        return scale
    return scale * math.sqrt(sum((r / scale) ** 2 for r in v.tolist()))
