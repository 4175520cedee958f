"""Allocation of the redundant actuators (eq. 44 and the performance index below it).

Five cable tensions and the muscle pressure must produce the demanded generalized
force ``w`` (4,): ``H(q) f = w`` with ``f = [T_1..T_5, f_p(P)]``. The support force is
affine in the pressure, ``f_p = f0(q) + df_dP(q) P`` (MODEL.md section 3), so in the
scaled variables ``y = [T / f_mean, P / P_mean]`` the problem is the QP

    minimise    1/2 sum_i w_i (y_i - 1)^2
    subject to  A(q) y = b(q, w),   y_lo <= y <= y_hi

with ``A = [H_T f_mean, H_p df_dP P_mean]``, ``b = w - H_p f0``: tensions near the mean
force and pressure near the mean pressure, each term scaled by its mean so they weigh
alike (MODEL.md section 5). The paper writes absolute deviations but calls the problem
a quadratic programme; we use the squared (QP) form and list it in docs/allocation.md.

Three interchangeable methods return the same :class:`AllocationResult`:

``"nlp"``
    IPOPT (``casadi.nlpsol``) in the pulley angles and the pressure on the smoothed
    cable law, built once with (q, dq, w) as parameters, warm-started.
``"qp"``
    The exact QP through ``casadi.conic`` with a selectable backend, warm-started.
``"realtime"``
    Exact active-set enumeration on the 2-D null space of A: every face of the box
    with at most two active bounds gives a closed-form candidate, the cheapest feasible
    one is the optimum. A fixed-size graph of CasADi operations (no iterations),
    code-generable. Infeasible demands fall back to a bounded-iteration ``qrqp``
    least-violation QP inside the same Function.

Infeasible demands give status ``INFEASIBLE`` with the least-violation allocation
(tensions and pressure inside their bounds, smallest residual ``|H f - w|``) and a
message naming what saturates; ``strict=True`` raises :class:`SolverError` instead.
"""

from __future__ import annotations

import enum
import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import casadi as ca
import numpy as np

from .compiled import BufferedFunction, compile_function, have_compiler, quiet_stdout
from .errors import ModelInputError, OptionError, SolverError
from .model import CpppmsModel

__all__ = [
    "AllocationProblem",
    "AllocationResult",
    "AllocationStatus",
    "Allocator",
    "QP_BACKENDS",
    "METHODS",
]

Method = Literal["nlp", "qp", "realtime"]
METHODS: tuple[str, ...] = get_args(Method)
QPBackend = Literal["qpoases", "osqp", "hpipm", "qrqp", "daqp", "highs", "proxqp"]
QP_BACKENDS: tuple[str, ...] = get_args(QPBackend)


class AllocationStatus(str, enum.Enum):
    """Outcome of an allocation."""

    OPTIMAL = "optimal"
    """The demand is met within tolerance, all bounds hold."""
    INFEASIBLE = "infeasible"
    """No admissible tensions and pressure meet the demand; the least-violation
    allocation is returned."""
    SOLVER_FAILED = "solver_failed"
    """The solver stopped without a usable answer (see the message)."""


@dataclass(frozen=True)
class AllocationResult:
    """Result of one allocation; every method returns this type.

    Attributes
    ----------
    tensions : ndarray (5,)
        Cable tensions T_1..T_5 (N).
    theta : ndarray (5,)
        Pulley angles giving those tensions by the inverse cable law (rad).
    pressure : float
        Absolute muscle pressure (Pa).
    support_force : float
        Net support push f_p (N).
    status : AllocationStatus
    residual : ndarray (4,)
        ``H f - w`` (N m, N m, N m, N).
    residual_norm : float
        Euclidean norm of ``residual``.
    active : dict
        Active bounds by actuator name, e.g. ``{"cable 3": "upper"}``.
    iterations : int
        Solver iterations (1 for the closed-form path).
    solve_time : float
        Wall time of the solve (s).
    message : str
        Human-readable outcome in physical units.
    method : str
        ``"nlp"``, ``"qp"`` or ``"realtime"`` (with the backend for ``"qp"``).
    cost : float
        Objective value ``1/2 sum w_i (y_i - 1)^2``.
    w : ndarray (4,)
        The demanded generalized force.
    """

    tensions: np.ndarray
    theta: np.ndarray
    pressure: float
    support_force: float
    status: AllocationStatus
    residual: np.ndarray
    residual_norm: float
    active: dict[str, str]
    iterations: int
    solve_time: float
    message: str
    method: str
    cost: float
    w: np.ndarray = field(repr=False)

    @property
    def success(self) -> bool:
        """True when the status is OPTIMAL."""
        return self.status is AllocationStatus.OPTIMAL

    @property
    def forces(self) -> np.ndarray:
        """Actuator forces ``f = [T_1..T_5, f_p]`` (N)."""
        return np.append(self.tensions, self.support_force)


class AllocationProblem:
    """The allocation problem of a model, separate from any solver.

    Parameters
    ----------
    model : CpppmsModel
    weights : sequence of 6 float, optional
        Weights w_i of the scaled objective (cables 1-5, pressure); default ones.
    """

    def __init__(self, model: CpppmsModel, weights=None):
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        self.model = model
        p = model.params
        wts = np.ones(6) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
        if wts.shape != (6,) or not np.all(np.isfinite(wts)) or np.any(wts <= 0):
            raise OptionError(f"weights must be 6 positive finite numbers, got {weights!r}")
        self.weights = wts
        self.scale = np.array([p.f_mean] * 5 + [p.P_mean])
        self.y_lo = np.array([p.f_min / p.f_mean] * 5 + [p.P_min / p.P_mean])
        self.y_hi = np.array([p.f_max / p.f_mean] * 5 + [p.P_max / p.P_mean])
        self.y_ref = np.ones(6)
        self._w_list = self.weights.tolist()
        self._lo_list, self._hi_list = self.y_lo.tolist(), self.y_hi.tolist()

        q, dq = ca.SX.sym("q", 4), ca.SX.sym("dq", 4)
        w = ca.SX.sym("w", 4)
        H = model.structure_matrix(q)
        f0, df_dP = model.support_affine(q)
        A = ca.horzcat(H[:, :5] * p.f_mean, H[:, 5] * df_dP * p.P_mean)
        b = w - H[:, 5] * f0
        self.sym = {"q": q, "dq": dq, "w": w, "A": A, "b": b}
        self.linear_constraints = ca.Function(
            "alloc_constraints", [q, w], [ca.densify(A), b], ["q", "w"], ["A", "b"]
        )
        self._constraints_fast = BufferedFunction(self.linear_constraints)
        y = ca.SX.sym("y", 6)
        self.sym["y"] = y
        self.recovery_expr = self._recovery(q, dq, w, y)
        self.recover = ca.Function(
            "alloc_recover", [q, dq, w, y], [self.recovery_expr], ["q", "dq", "w", "y"], ["out"]
        )
        self._recover_fast = BufferedFunction(self.recover)

    def _recovery(self, q, dq, w, y):
        """Packed ``[T (5), theta (5), P, f_p, residual (4)]`` (16) from scaled y."""
        p = self.model.params
        H = self.model.structure_matrix(q)
        f0, df_dP = self.model.support_affine(q)
        T = y[:5] * p.f_mean
        P = y[5] * p.P_mean
        f_p = f0 + df_dP * P
        theta = self.model.winch_angles(q, dq, T)
        return ca.vertcat(T, theta, P, f_p, H @ ca.vertcat(T, f_p) - w)

    def constraints_numeric(self, q, w) -> tuple[np.ndarray, np.ndarray]:
        """``(A (4x6), b (4,))`` as numpy arrays, evaluated in place."""
        A_vec, b = self._constraints_fast(q, w)
        return A_vec.reshape(6, 4).T, b

    def recover_numeric(self, q, dq, w, y) -> np.ndarray:
        """Evaluate the packed recovery (see :meth:`_recovery`) in place."""
        return self._recover_fast(q, dq, w, y)[0]

    def cost(self, y) -> float:
        """Objective ``1/2 sum w_i (y_i - 1)^2`` of scaled variables."""
        return 0.5 * sum(wi * (yi - 1.0) ** 2 for wi, yi in zip(self._w_list, y.tolist()))

    def describe(self, y, residual, status: AllocationStatus, tol: float) -> tuple[dict, str]:
        """Active bounds and a message in physical units."""
        p = self.model.params
        names = self.model.actuator_names
        active: dict[str, str] = {}
        parts = []
        yl = y.tolist()
        if status is AllocationStatus.OPTIMAL and all(
            lo + tol < v < hi - tol for lo, v, hi in zip(self._lo_list, yl, self._hi_list)
        ):
            return active, "optimal: no bound active"
        for i in range(6):
            if yl[i] <= self._lo_list[i] + tol:
                active[names[i]] = "lower"
            elif yl[i] >= self._hi_list[i] - tol:
                active[names[i]] = "upper"
            else:
                continue
            if i < 5:
                bound = "f_min" if active[names[i]] == "lower" else "f_max"
                value = p.f_min if bound == "f_min" else p.f_max
                parts.append(f"{names[i]} at {bound} {value:g} N")
            else:
                bound = "P_min" if active[names[i]] == "lower" else "P_max"
                value = p.P_min if bound == "P_min" else p.P_max
                parts.append(f"support pressure at {bound} {value:g} Pa")
        sat = ", ".join(parts) if parts else "no bound active"
        if status is AllocationStatus.OPTIMAL:
            return active, f"optimal: {sat}"
        res = []
        for k in np.argsort(-np.abs(residual)):
            if abs(residual[k]) > 1e-6:
                res.append(
                    f"{abs(residual[k]):.3g} {self.model.wrench_units[k]} in "
                    f"{self.model.wrench_names[k]}"
                )
        resid = "; residual " + ", ".join(res) if res else ""
        return active, f"{status.value}: {sat}{resid}"


_COMMON = {
    "strict": False,
    "weights": None,
    "tol": 1e-9,
    "warm_start": True,
}
_OPTIONS: dict[str, dict[str, Any]] = {
    "nlp": {**_COMMON, "max_iter": 200, "ipopt_tol": 1e-12, "ipopt_options": None},
    "qp": {**_COMMON, "backend": "qpoases", "backend_options": None},
    "realtime": {**_COMMON, "max_iter": 100, "compile": None},
}


class Allocator:
    """Allocate tensions and pressure for a demanded generalized force.

    Parameters
    ----------
    model : CpppmsModel
    method : {"nlp", "qp", "realtime"}
        Solver strategy (module docstring). Default ``"realtime"``.
    strict : bool
        Raise :class:`SolverError` instead of returning a non-optimal result.
    weights : sequence of 6 float, optional
        Objective weights (cables 1-5, pressure).
    tol : float
        Feasibility tolerance in scaled units (bounds and residual of ``A y = b``).
    warm_start : bool
        Start each solve from the previous solution (``"nlp"``, ``"qp"``).
    backend : str
        ``"qp"`` only: one of ``QP_BACKENDS``.
    backend_options : dict
        ``"qp"`` only: options passed to the backend.
    max_iter : int
        ``"nlp"``: IPOPT iterations; ``"realtime"``: iterations of the least-violation
        fallback.
    ipopt_tol : float
        ``"nlp"`` only: IPOPT convergence tolerance.
    ipopt_options : dict
        ``"nlp"`` only: further IPOPT options.
    compile : bool or None
        ``"realtime"`` only: compile the Function with the system C compiler (cached,
        see :mod:`cpppms_ocp.compiled`). ``None`` (default): compile if a compiler
        is available.
    """

    def __init__(self, model: CpppmsModel, method: Method = "realtime", **options: Any):
        if method not in METHODS:
            raise OptionError(
                f"method = {method!r} is not valid; valid methods: {', '.join(METHODS)}"
            )
        valid = _OPTIONS[method]
        unknown = sorted(set(options) - set(valid))
        if unknown:
            raise OptionError(
                f"unknown option(s) {unknown} for method {method!r}; valid options: "
                f"{', '.join(sorted(valid))}"
            )
        opts = {**valid, **options}
        if not (isinstance(opts["tol"], (int, float)) and opts["tol"] > 0):
            raise OptionError(f"tol = {opts['tol']!r} must be a positive number")
        self.model = model
        self.method = method
        self.options = opts
        self.problem = AllocationProblem(model, opts["weights"])
        self._warm: dict[str, Any] | None = None
        if method == "qp":
            if opts["backend"] not in QP_BACKENDS:
                raise OptionError(
                    f"backend = {opts['backend']!r} is not valid; valid backends: "
                    f"{', '.join(QP_BACKENDS)}"
                )
            if not ca.has_conic(opts["backend"]):
                raise OptionError(f"QP backend {opts['backend']!r} is not available in this CasADi")
            self._build_qp()
        elif method == "nlp":
            self._build_nlp()
        else:
            self._build_realtime()

    # ------------------------------------------------------------------ API
    @property
    def name(self) -> str:
        return f"qp/{self.options['backend']}" if self.method == "qp" else self.method

    def reset(self) -> None:
        """Forget the warm start."""
        self._warm = None

    def solve(self, q, dq, w, strict: bool | None = None) -> AllocationResult:
        """Allocate for pose ``q`` (4,), velocity ``dq`` (4,) and demand ``w`` (4,).

        ``w`` is in N m for the three angles and N along the support axis. Poses
        outside the model's valid range raise :class:`ModelInputError`.
        """
        q = self.model.check_q(q)
        dq = self.model.check_dq(dq)
        w = _check_vector("w", w, 4)
        t0 = time.perf_counter()
        out, y, iterations, solver_ok, detail = self._solve(q, dq, w)
        elapsed = time.perf_counter() - t0
        return self._finish(q, w, out, y, iterations, solver_ok, detail, elapsed, strict)

    # ------------------------------------------------------------- helpers
    def _finish(self, q, w, out, y, iterations, solver_ok, detail, elapsed, strict):
        prob = self.problem
        tol = self.options["tol"]
        residual = out[12:16]
        if detail == "optimal" and math.isfinite(out.sum()):
            # closed form: bounds and equality hold by construction; packed cost, norm
            active, message = prob.describe(y, residual, AllocationStatus.OPTIMAL, 1e3 * tol)
            return AllocationResult(
                out[0:5],
                out[5:10],
                float(out[10]),
                float(out[11]),
                AllocationStatus.OPTIMAL,
                residual,
                float(out[24]),
                active,
                iterations,
                elapsed,
                message,
                self.name,
                float(out[23]),
                w,
            )
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(out))):
            status = AllocationStatus.SOLVER_FAILED
        else:
            in_bounds = bool(
                np.all(y >= prob.y_lo - 10 * tol) and np.all(y <= prob.y_hi + 10 * tol)
            )
            meets = float(np.linalg.norm(residual)) <= 1e3 * tol * max(
                1.0, float(np.linalg.norm(w))
            )
            if in_bounds and meets:
                status = AllocationStatus.OPTIMAL
            elif in_bounds and (solver_ok or detail == "infeasible"):
                status = AllocationStatus.INFEASIBLE
            else:
                status = AllocationStatus.SOLVER_FAILED
        active, message = prob.describe(y, residual, status, 1e3 * tol)
        if status is AllocationStatus.SOLVER_FAILED and detail:
            message += f" ({detail})"
        if status is not AllocationStatus.OPTIMAL:
            self._warm = None
        result = AllocationResult(
            tensions=out[0:5],
            theta=out[5:10],
            pressure=float(out[10]),
            support_force=float(out[11]),
            status=status,
            residual=residual,
            residual_norm=math.sqrt(sum(r * r for r in residual.tolist())),
            active=active,
            iterations=int(iterations),
            solve_time=elapsed,
            message=message,
            method=self.name,
            cost=prob.cost(y),
            w=w,
        )
        if (self.options["strict"] if strict is None else strict) and not result.success:
            raise SolverError(f"allocation failed at q = {q.tolist()}: {message}", result)
        return result

    def _solve(self, q, dq, w):
        if self.method == "realtime":
            return self._solve_realtime(q, dq, w)
        if self.method == "qp":
            return self._solve_qp(q, dq, w)
        return self._solve_nlp(q, dq, w)

    # ------------------------------------------------------------- realtime
    def _build_realtime(self) -> None:
        prob = self.problem
        A, b = prob.sym["A"], prob.sym["b"]
        q, dq, w = prob.sym["q"], prob.sym["dq"], prob.sym["w"]
        y, found = closed_form_qp(A, b, prob.weights, prob.y_lo, prob.y_hi, self.options["tol"])
        rec = prob._recovery(q, dq, w, y)
        d = y - 1.0
        cost = 0.5 * ca.sum1(ca.DM(prob.weights) * d * d)
        packed = ca.cse(ca.vertcat(rec, y, found, cost, ca.norm_2(rec[12:16])))
        self.function = ca.Function(
            "allocate_realtime", [q, dq, w], [packed], ["q", "dq", "w"], ["out"]
        )
        compile_ = self.options["compile"]
        if compile_ is None:
            compile_ = have_compiler()
        self.compiled = bool(compile_)
        self._rt = BufferedFunction(compile_function(self.function) if compile_ else self.function)
        # least-violation fallback (rare): DAQP, an exact dual active-set method with a
        # bounded iteration count (qrqp reports success on wrong answers here)
        self._lv = least_violation_conic(
            "daqp", {"daqp": {"iter_limit": int(self.options["max_iter"])}}
        )

    def _solve_realtime(self, q, dq, w):
        packed = self._rt(q, dq, w)[0]
        y = packed[16:22]
        if packed[22] > 0.5:
            return packed, y, 1, True, "optimal"
        A, b = self.problem.constraints_numeric(q, w)
        y = np.array(
            solve_least_violation(self._lv, ca.DM(A), ca.DM(b), self.problem).full()
        ).ravel()
        stats = self._lv.stats()
        ok = bool(stats.get("success", False))
        out = self.problem.recover_numeric(q, dq, w, y)
        return (
            out,
            y,
            1 + _iterations(stats),
            ok,
            "infeasible" if ok else "qrqp: " + str(stats.get("return_status", "")),
        )

    # ------------------------------------------------------------------- qp
    def _build_qp(self) -> None:
        prob = self.problem
        backend = self.options["backend"]
        user = dict(self.options["backend_options"] or {})
        with quiet_stdout():  # qpOASES prints a licence banner on construction
            self._qp = ca.conic(
                "alloc_qp",
                backend,
                {"h": ca.Sparsity.diag(6), "a": ca.Sparsity.dense(4, 6)},
                {**_backend_defaults(backend), **user},
            )
        self._qp_fast = BufferedFunction(self._qp, via_call=backend == "hpipm")
        self._qp_in = {n: i for i, n in enumerate(self._qp.name_in())}
        fixed = self._qp_fast.inputs
        fixed[self._qp_in["h"]][:] = prob.weights
        fixed[self._qp_in["g"]][:] = -prob.weights * prob.y_ref
        fixed[self._qp_in["lbx"]][:] = prob.y_lo
        fixed[self._qp_in["ubx"]][:] = prob.y_hi
        self._lv = least_violation_conic(backend, user)

    def _solve_qp(self, q, dq, w):
        prob = self.problem
        A, b = prob.constraints_numeric(q, w)
        buf, idx = self._qp_fast.inputs, self._qp_in
        buf[idx["a"]][:] = A.T.ravel()  # column-major
        buf[idx["lba"]][:] = b
        buf[idx["uba"]][:] = b
        warm = self.options["warm_start"] and self._warm is not None
        for key in ("x0", "lam_x0", "lam_a0"):
            buf[idx[key]][:] = self._warm[key] if warm else 0.0
        self._qp_fast._eval()
        x, _, lam_a, lam_x = (o.copy() for o in self._qp_fast.outputs)
        stats = self._qp_fast.stats()
        ok = bool(stats.get("success", False))
        iters = _iterations(stats)
        if ok and np.isfinite(x).all() and _meets(A, b, x, prob, self.options["tol"]):
            self._warm = {"x0": x, "lam_x0": lam_x, "lam_a0": lam_a}
            return prob.recover_numeric(q, dq, w, x), x, iters, True, ""
        self._warm = None
        y_lv = np.array(solve_least_violation(self._lv, ca.DM(A), ca.DM(b), prob).full()).ravel()
        lv_stats = self._lv.stats()
        lv_ok = bool(lv_stats.get("success", False))
        detail = (
            "infeasible"
            if lv_ok
            else f"{self.options['backend']}: {stats.get('return_status', '')}"
        )
        out = prob.recover_numeric(q, dq, w, y_lv)
        return out, y_lv, iters + _iterations(lv_stats), lv_ok, detail

    # ------------------------------------------------------------------ nlp
    def _build_nlp(self) -> None:
        prob = self.problem
        model = self.model
        p = model.params
        q, dq, w = prob.sym["q"], prob.sym["dq"], prob.sym["w"]
        z = ca.SX.sym("z", 6)  # z[:5]: tension-scaled pulley coordinates, z[5]: P / P_mean
        theta = model.winch_angles(q, dq, z[:5] * p.f_mean)  # affine in z
        T = model.tensions_smooth(q, dq, theta)
        P = z[5] * p.P_mean
        H = model.structure_matrix(q)
        # q is a parameter, so the muscle switch is a constant: the exact law is smooth
        f_p = model.support_force(q, P)
        y = ca.vertcat(T / p.f_mean, z[5])
        d = y - prob.y_ref
        f = 0.5 * ca.sum1(prob.weights * d * d)
        par = ca.vertcat(q, dq, w)
        g = ca.vertcat(H @ ca.vertcat(T, f_p) - w, T)
        ipopt = {
            "tol": self.options["ipopt_tol"],
            "max_iter": int(self.options["max_iter"]),
            "print_level": 0,
            "sb": "yes",
            "mu_strategy": "adaptive",
            "bound_relax_factor": 0.0,
            "constr_viol_tol": 1e-10,
            **(self.options["ipopt_options"] or {}),
        }
        nlp_opts = {"ipopt": ipopt, "print_time": False, "error_on_fail": False}
        self._nlp = ca.nlpsol("alloc_nlp", "ipopt", {"x": z, "p": par, "f": f, "g": g}, nlp_opts)
        # report the exact inverse law for the optimal tensions (the smoothing is an
        # optimiser device: these angles give the tensions on the exact plant)
        theta_exact = model.winch_angles(q, dq, T)
        packed = ca.vertcat(T, theta_exact, P, f_p, H @ ca.vertcat(T, f_p) - w, y)
        self._nlp_out = BufferedFunction(ca.Function("alloc_nlp_out", [z, par], [packed]))
        # least violation in the same variables
        rho = 1e-6
        r = H @ ca.vertcat(T, f_p) - w
        f_lv = 0.5 * ca.dot(r, r) + rho * f
        self._nlp_lv = ca.nlpsol(
            "alloc_nlp_lv", "ipopt", {"x": z, "p": par, "f": f_lv, "g": T}, nlp_opts
        )
        self._z_lo = np.concatenate([0.5 * prob.y_lo[:5], prob.y_lo[5:]])
        self._z_hi = np.concatenate([1.5 * prob.y_hi[:5], prob.y_hi[5:]])

    def _solve_nlp(self, q, dq, w):
        prob = self.problem
        p = self.model.params
        par = np.concatenate([q, dq, w])
        lbg = np.concatenate([w * 0.0, np.full(5, p.f_min)])
        ubg = np.concatenate([w * 0.0, np.full(5, p.f_max)])
        args = dict(p=par, lbx=self._z_lo, ubx=self._z_hi, lbg=lbg, ubg=ubg, x0=prob.y_ref)
        if self.options["warm_start"] and self._warm is not None:
            args.update(self._warm)
        sol = self._nlp(**args)
        stats = self._nlp.stats()
        out = self._nlp_out(np.array(sol["x"].full()).ravel(), par)[0]
        ok = bool(stats.get("success", False))
        iters = int(stats.get("iter_count", 0))
        if ok:
            self._warm = {"x0": sol["x"], "lam_x0": sol["lam_x"], "lam_g0": sol["lam_g"]}
            return out[:16], out[16:22], iters, True, ""
        self._warm = None
        sol = self._nlp_lv(
            p=par,
            lbx=self._z_lo,
            ubx=self._z_hi,
            lbg=np.full(5, p.f_min),
            ubg=np.full(5, p.f_max),
            x0=prob.y_ref,
        )
        stats_lv = self._nlp_lv.stats()
        out = self._nlp_out(np.array(sol["x"].full()).ravel(), par)[0]
        lv_ok = bool(stats_lv.get("success", False))
        detail = "infeasible" if lv_ok else f"ipopt: {stats.get('return_status', '')}"
        return out[:16], out[16:22], iters + int(stats_lv.get("iter_count", 0)), lv_ok, detail


# ----------------------------------------------------------------------------
# solver building blocks (shared with the controllers and the C export)
# ----------------------------------------------------------------------------
def closed_form_qp(A, b, weights, lo, hi, tol: float = 1e-9, fixed_last=None):
    """Exact solution of ``min 1/2 sum w_i (y_i - 1)^2, A y = b, lo <= y <= hi``.

    ``A`` is 4x6 (a 2-D null space). With the projected inverse Hessian
    ``G = D^-1 - D^-1 A^T (A D^-1 A^T)^-1 A D^-1`` every face with active set S,
    ``|S| <= 2``, has the closed-form minimiser ``y_S = y0 + G[:, S] G[S, S]^-1
    (beta_S - y0_S)``. The optimum of the convex QP lies on one such face (in two
    dimensions a vertex needs two active bounds), so the cheapest feasible candidate
    is optimal. 73 candidates, a fixed graph of CasADi operations.

    ``fixed_last`` (symbolic or numeric) fixes ``y[5]`` to that value (the support
    pressure measured rather than chosen): the candidates are then the faces that
    contain ``y[5] = fixed_last``.

    Returns
    -------
    y : SX/MX (6,)
        The optimum (or the unconstrained minimiser when nothing is feasible).
    found : SX/MX scalar
        1 if a feasible candidate exists.
    """
    n = 6
    wts = np.asarray(weights, dtype=float)
    Dinv = ca.DM(np.diag(1.0 / wts))
    ones = ca.DM.ones(n)
    K = A @ Dinv @ A.T
    K = 0.5 * (K + K.T)
    AtKinv = ca.solve(K, A).T  # (K^-1 A)^T = A^T K^-1 (K symmetric)
    y0 = ones + Dinv @ AtKinv @ (b - A @ ones)
    G = Dinv - Dinv @ AtKinv @ A @ Dinv
    lo_dm, hi_dm = ca.DM(lo), ca.DM(hi)
    big = 1e30
    gscale = float(np.max(1.0 / wts))

    def cost(y):
        d = y - ones
        return 0.5 * ca.sum1(ca.DM(wts) * d * d)

    def feasible(y):
        ok = 1
        for i in range(n):
            ok = ok * (y[i] >= lo_dm[i] - tol) * (y[i] <= hi_dm[i] + tol)
        return ok

    bounds = [(i, lo[i]) for i in range(n)] + [(i, hi[i]) for i in range(n)]
    if fixed_last is not None:
        lo_dm, hi_dm = ca.DM(lo), ca.DM(hi)
        bounds = [(i, lo[i]) for i in range(n - 1)] + [(i, hi[i]) for i in range(n - 1)]
        j = n - 1
        gjj = G[j, j]
        valid = gjj > 1e-12 * gscale
        base = y0 + G[:, j] * (fixed_last - y0[j]) / ca.if_else(valid, gjj, 1.0)
        # with y[5] fixed, the remaining freedom is a line: G restricted to it
        Gf = G - G[:, j] @ G[j, :] / ca.if_else(valid, gjj, 1.0)
        y0, G = base, Gf
        cands = [(y0, valid)]
        for k, beta in bounds:
            gkk = G[k, k]
            ok = valid * (gkk > 1e-12 * gscale)
            cands.append(
                (y0 + G[:, k] * (beta - y0[k]) / ca.if_else(gkk > 1e-12 * gscale, gkk, 1.0), ok)
            )
        best_y, best_c = y0, big
        for y, ok in cands:
            c = ca.if_else(ok * feasible(y), cost(y), big)
            better = c < best_c
            best_y = ca.if_else(better, y, best_y)
            best_c = ca.if_else(better, c, best_c)
        return best_y, best_c < big
    # cost(y0 + G alpha) = cost(y0) + 1/2 alpha^T G alpha: G D G = G and D (y0 - 1) is
    # orthogonal to the range of G (A G = 0), so no candidate needs its full cost.
    cost0 = cost(y0)

    def feasible_except(y, skip):
        ok = 1
        for i in range(n):
            if i not in skip:
                ok = ok * (y[i] >= lo_dm[i] - tol) * (y[i] <= hi_dm[i] + tol)
        return ok

    best_y, best_c = y0, ca.if_else(feasible(y0), cost0, big)

    def consider(y, c, ok):
        nonlocal best_y, best_c
        c = ca.if_else(ok, c, big)
        better = c < best_c
        best_y = ca.if_else(better, y, best_y)
        best_c = ca.if_else(better, c, best_c)

    for j, beta in bounds:
        gjj = G[j, j]
        valid = gjj > 1e-12 * gscale
        r = beta - y0[j]
        step = r / ca.if_else(valid, gjj, 1.0)
        y = y0 + G[:, j] * step
        consider(y, cost0 + 0.5 * r * step, valid * feasible_except(y, (j,)))
    for j, k in itertools.combinations(range(n), 2):
        gjj, gkk, gjk = G[j, j], G[k, k], G[j, k]
        det = gjj * gkk - gjk * gjk
        valid = det > 1e-12 * gscale * gscale
        inv = 1.0 / ca.if_else(valid, det, 1.0)
        a11, a12, a22 = gkk * inv, -gjk * inv, gjj * inv  # inverse of [[gjj, gjk], [gjk, gkk]]
        for bj in (lo[j], hi[j]):
            rj = bj - y0[j]
            for bk in (lo[k], hi[k]):
                rk = bk - y0[k]
                cj = a11 * rj + a12 * rk
                ck = a12 * rj + a22 * rk
                y = y0 + G[:, j] * cj + G[:, k] * ck
                consider(y, cost0 + 0.5 * (rj * cj + rk * ck), valid * feasible_except(y, (j, k)))
    return best_y, best_c < big


def least_violation_conic(backend: str, options: dict | None = None) -> ca.Function:
    """A box-constrained QP solver (6 variables, no linear constraints) for the
    least-violation problem."""
    opts = {**_backend_defaults(backend, n_con=0), **(options or {})}
    with quiet_stdout():
        return ca.conic(
            f"alloc_lv_{backend}",
            backend,
            {"h": ca.Sparsity.dense(6, 6), "a": ca.Sparsity(0, 6)},
            opts,
        )


def solve_least_violation(solver: ca.Function, A, b, prob: AllocationProblem, rho: float = 1e-6):
    """``min 1/2 |A y - b|^2 + rho/2 |y - 1|_W^2`` over the box, with ``solver``."""
    W = ca.DM(np.diag(prob.weights))
    Hm = A.T @ A + rho * W
    g = -A.T @ b - rho * W @ ca.DM(prob.y_ref)
    sol = solver(h=Hm, g=g, lbx=prob.y_lo, ubx=prob.y_hi, x0=ca.DM(prob.y_ref))
    # the solver enforces the box; clipping removes its round-off only
    return ca.DM(np.clip(np.array(sol["x"].full()).ravel(), prob.y_lo, prob.y_hi))


def _backend_defaults(backend: str, n_con: int = 4) -> dict[str, Any]:
    base: dict[str, Any] = {"error_on_fail": False}
    if backend == "qpoases":
        base.update({"printLevel": "none", "sparse": False})
    elif backend == "osqp":
        base.update(
            {
                "osqp": {
                    "verbose": False,
                    "eps_abs": 1e-10,
                    "eps_rel": 1e-10,
                    "polish": True,
                    "max_iter": 20000,
                }
            }
        )
    elif backend == "qrqp":
        base.update({"print_iter": False, "print_header": False, "print_info": False})
    elif backend == "hpipm":
        # a single-stage problem: no OCP structure to detect
        base.update({"N": 0, "nx": [6], "nu": [0], "ng": [n_con]})
    elif backend == "daqp":
        base.update({})
    elif backend == "highs":
        base.update({"highs": {"output_flag": False}})
    elif backend == "proxqp":
        base.update({"proxqp": {"eps_abs": 1e-11}})
    return base


def _iterations(stats: dict) -> int:
    for key in ("iter_count", "iter", "n_iter", "iterations"):
        if key in stats:
            try:
                return max(int(stats[key]), 0)  # some backends report -1: unknown
            except (TypeError, ValueError):
                pass
    return 0


def _meets(
    A: np.ndarray, b: np.ndarray, y: np.ndarray, prob: AllocationProblem, tol: float
) -> bool:
    r = A @ y - b
    scale = max(1.0, float(np.max(np.abs(A))))
    return bool(
        np.linalg.norm(r) <= 1e3 * tol * scale * max(1.0, np.linalg.norm(b))
        and np.all(y >= prob.y_lo - 10 * tol)
        and np.all(y <= prob.y_hi + 10 * tol)
    )


def _check_vector(name: str, value, n: int) -> np.ndarray:
    """Fast validation of a numeric vector of length n (ModelInputError otherwise)."""
    try:
        v = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ModelInputError(f"{name} must be numeric, got {value!r}") from exc
    if v.shape == (n,) and math.isfinite(v.sum()):
        return v
    if v.shape != (n,):
        raise ModelInputError(f"{name} must have shape ({n},), got {np.shape(value)}")
    if not np.isfinite(v).all():
        raise ModelInputError(f"{name} = {v.tolist()} must be finite")
    return v


def static_demand(model: CpppmsModel, q) -> np.ndarray:
    """Generalized force that holds pose ``q`` at rest: ``g(q)`` (N m, N)."""
    return np.array(model.gravity(q).full()).ravel()


def least_violation_pdas(A, b, prob: AllocationProblem, rho: float = 1e-6, iterations: int = 15):
    """Least-violation allocation in CasADi operations (code-generable).

    ``min 1/2 |A y - b|^2 + rho/2 |y - 1|_W^2`` over the box, by a fixed number of
    primal-dual active-set iterations (Hintermueller, Ito and Kunisch): each iteration
    guesses the active bounds from a projected gradient step and solves the reduced
    6x6 system. Returns ``(y, converged)`` where ``converged`` checks the KKT
    conditions (bounds and multiplier signs) at the last iterate.
    """
    W = ca.DM(np.diag(prob.weights))
    Q = A.T @ A + rho * W
    c = -A.T @ b - rho * W @ ca.DM(prob.y_ref)
    lo, hi = ca.DM(prob.y_lo), ca.DM(prob.y_hi)
    y = ca.DM(np.clip(prob.y_ref, prob.y_lo, prob.y_hi))
    scale = ca.mmax(ca.fabs(ca.diag(Q)))
    for _ in range(iterations):
        mu = Q @ y + c
        trial = y - mu / scale
        m_lo = trial < lo
        m_hi = trial > hi
        fixed = m_lo + m_hi
        free = 1 - fixed
        y_fix = m_lo * lo + m_hi * hi
        Df = ca.diag(free)
        M = Df @ Q @ Df + ca.diag(fixed)
        y = ca.solve(M, free * (-(c + Q @ y_fix)) + y_fix)
    mu = Q @ y + c
    tol = 1e-7 * scale
    inside = ca.mmin(y - lo) >= -1e-9
    inside = inside * (ca.mmax(y - hi) <= 1e-9)
    at_lo = y <= lo + 1e-9
    at_hi = y >= hi - 1e-9
    free_ok = ca.mmax(ca.fabs(mu * (1 - at_lo) * (1 - at_hi))) <= tol
    sign_ok = (ca.mmin(mu * at_lo) >= -tol) * (ca.mmax(mu * at_hi) <= tol)
    return ca.fmin(ca.fmax(y, lo), hi), inside * free_ok * sign_ok
