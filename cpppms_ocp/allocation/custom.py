"""Allocation NLPs users write themselves, and the built-in objectives.

:class:`AllocationNLP` is a builder on the model's CasADi symbols: the tensions
``T`` (5, N) and the pressure ``P`` (Pa) are the decision variables, the pose ``q``,
velocity ``dq`` and demand ``w`` are parameters, and the user adds an objective,
constraints, extra variables (e.g. an epigraph variable) and named parameters (e.g.
the previous allocation). The wrench balance ``H(q) f(T, P) = w`` and the bounds
``f_min <= T <= f_max``, ``P_min <= P <= P_max`` are always part of the problem.
:meth:`Allocator.from_nlp <cpppms_ocp.allocation.Allocator.from_nlp>` returns an
:class:`~cpppms_ocp.allocation.Allocator`
with the same ``solve`` and :class:`~cpppms_ocp.allocation.AllocationResult`; the
problem is solved by ``casadi.qpsol`` (HiGHS) when it is an LP or a QP, else by
``casadi.nlpsol`` (IPOPT by default), built once with the online data as parameters.

Built-in objectives (:data:`OBJECTIVES`, ``Allocator(model, "nlp", objective=...)``)
in the scaled variables ``y = [T / f_mean, P / P_mean]``:

``"l2"``
    ``1/2 sum_i w_i (y_i - 1)^2``, the default (the smoothed-law NLP of
    :mod:`.nlp`).
``"max-tension"``
    minimise the largest tension (an LP with an epigraph variable).
``"margin"``
    maximise the smallest distance to any bound, each scaled by its range (the
    optimally safe allocation; an LP).
``"smooth"``
    closest to the previous allocation (parameter ``previous``, default the last
    solution; a QP).
``"stiffness"``
    maximise the torsional stiffness of the platform: ``log det`` of the angle block
    of the full static stiffness (``CpppmsModel.stiffness``: elastic and geometric
    cable terms, spring, muscle, gravity) after eliminating h1, a smooth concave
    surrogate of its smallest eigenvalue (IPOPT).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from .. import interrupts
from ..compiled import quiet_stdout
from ..errors import ModelInputError, OptionError
from ..model import CpppmsModel
from ..options import check_number, checked_keywords
from ..results import converged
from .base import AllocationBackend, Attempt
from .kernels import check_vector, iterations_of
from .problem import RECOVERY, AllocationProblem

__all__ = ["OBJECTIVES", "AllocationNLP", "CustomBackend", "builtin_objective"]

OBJECTIVES = ("l2", "max-tension", "margin", "smooth", "stiffness")


class AllocationNLP:
    """Builder of an allocation NLP on the model's symbols.

    Parameters
    ----------
    model : CpppmsModel
        The model (structure matrix, support force, bounds).

    Attributes
    ----------
    T : casadi.SX (5,)
        Cable tensions (N), decision variables.
    P : casadi.SX
        Muscle pressure (Pa), a decision variable.
    q, dq, w : casadi.SX (4,)
        Pose, velocity and demand: parameters of every solve.

    Examples
    --------
    >>> nlp = AllocationNLP(model)                                 # doctest: +SKIP
    >>> nlp.minimize(ca.sumsqr(nlp.T - 80.0))                      # doctest: +SKIP
    >>> alloc = Allocator.from_nlp(nlp)                            # doctest: +SKIP
    """

    def __init__(self, model: CpppmsModel):
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        self.model = model
        self.problem = AllocationProblem(model)
        p = model.params
        self._y = ca.SX.sym("y", 6)  # scaled: T / f_mean, P / P_mean
        self.T = self._y[:5] * p.f_mean
        self.P = self._y[5] * p.P_mean
        self.q, self.dq, self.w = (self.problem.sym[k] for k in ("q", "dq", "w"))
        self._extra: list[tuple[Any, float, float, float]] = []  # (sym, lb, ub, x0)
        self._params: dict[str, tuple[Any, np.ndarray | None]] = {}
        self._objective = None
        self._g: list[tuple[Any, float, float]] = []

    def variable(self, name: str, size: int = 1, *, lb=-np.inf, ub=np.inf, init=0.0):
        """Add a decision variable (scaled to O(1) by the user).

        Parameters
        ----------
        name : str
            Its name.
        size : int
            Its length.
        lb, ub : float
            Bounds.
        init : float
            Initial guess.

        Returns
        -------
        casadi.SX
        """
        size = check_number("size", size, ge=1, integer=True)
        lb, ub = _bounds(f"variable {name!r}", lb, ub)
        init = check_number("init", init)
        x = ca.SX.sym(name, size)
        self._extra.append((x, lb, ub, init))
        return x

    def parameter(self, name: str, size: int = 1, default=None):
        """Add a named parameter, given to every ``solve`` as a keyword.

        Parameters
        ----------
        name : str
            Its name (the keyword of ``Allocator.solve``).
        size : int
            Its length.
        default : array, optional
            The value when a solve does not give one; None: required.

        Returns
        -------
        casadi.SX
        """
        if name in self._params or name in ("q", "dq", "w", "strict"):
            raise OptionError(f"parameter name {name!r} is taken")
        sym = ca.SX.sym(name, size)
        value = None if default is None else np.asarray(default, dtype=float).reshape(size)
        self._params[name] = (sym, value)
        return sym

    def minimize(self, expr) -> None:
        """Set the objective (a scalar expression of the symbols)."""
        expr = self._expression("the objective", expr)
        if expr.numel() != 1:
            raise OptionError(f"the objective must be a scalar, got shape {expr.shape}")
        self._objective = expr

    def subject_to(self, expr, lb=-np.inf, ub=np.inf) -> None:
        """Add constraints ``lb <= expr <= ub`` (elementwise).

        Parameters
        ----------
        expr : casadi.SX
            Expression of the symbols.
        lb, ub : float
            Bounds.
        """
        n = len(self._g) + 1
        expr = ca.vec(self._expression(f"constraint {n}", expr))
        lb, ub = _bounds(f"constraint {n}", lb, ub)
        self._g.append((expr, lb, ub))

    def _expression(self, what: str, expr) -> ca.SX:
        """``expr`` as SX of this problem's symbols only (variables, parameters, q,
        dq, w), else an OptionError naming the foreign symbols."""
        try:
            expr = ca.SX(expr)
        except (NotImplementedError, TypeError, RuntimeError):
            raise OptionError(
                f"{what} must be a CasADi SX expression of the problem's symbols, got "
                f"{type(expr).__name__} (MX or another problem's symbols are not allowed)"
            ) from None
        known = {s.name() for s in self._symbols()}
        foreign = sorted({s.name() for s in ca.symvar(expr)} - known)
        if foreign:
            mine = [x.name() for x, *_ in self._extra] + list(self._params)
            raise OptionError(
                f"{what} uses symbol(s) {foreign} of no variable or parameter of this "
                f"problem (its symbols: T, P, q, dq, w{''.join(', ' + n for n in mine)})"
            )
        return expr

    def _symbols(self) -> list:
        syms = [self._y, self.q, self.dq, self.w]
        syms += [x for x, *_ in self._extra] + [s for s, _ in self._params.values()]
        return [e for s in syms for e in ca.symvar(s)]

    # ------------------------------------------------------------------ codegen
    def function(self, name: str = "alloc_custom", *, max_iter: int = 50) -> ca.Function:
        """The problem as one code-generable Function, solved by CasADi's SQP with
        the qrqp QP solver: ``name(q, dq, w, <parameters>) -> (T, P)``.

        Parameters
        ----------
        name : str
            The Function's name (its C symbol).
        max_iter : int
            SQP iteration limit.

        Returns
        -------
        casadi.Function
        """
        if self._objective is None:
            raise OptionError("no objective: call minimize(expr) first")
        x, g, par, (lbx, ubx, x0, lbg, ubg) = self._assemble()
        quiet = {"print_iter": False, "print_header": False, "print_info": False}
        solver = ca.nlpsol(
            f"{name}_sqp",
            "sqpmethod",
            {"x": x, "p": par, "f": self._objective, "g": g},
            {
                "qpsol": "qrqp",
                "qpsol_options": {**quiet, "error_on_fail": False},
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "print_time": False,
                "max_iter": int(max_iter),
                "error_on_fail": False,
            },
        )
        ins = [ca.MX.sym("q", 4), ca.MX.sym("dq", 4), ca.MX.sym("w", 4)]
        ins += [ca.MX.sym(n, s.numel()) for n, (s, _) in self._params.items()]
        sol = solver(x0=x0, p=ca.vertcat(*ins), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        p = self.model.params
        y = sol["x"][:6]
        names = ["q", "dq", "w", *self._params]
        return ca.Function(name, ins, [y[:5] * p.f_mean, y[5] * p.P_mean], names, ["T", "P"])

    def export(self, out, *, prefix: str = "cpppms_alloc", max_iter: int = 50) -> list[str]:
        """Write a C99 package of the problem (:meth:`function`): ``<prefix>_solve``,
        a CSV harness and a Makefile (``gcc -std=c99 -O2 -Wall -Wextra -Werror``).

        Parameters
        ----------
        out : path-like
            Output folder.
        prefix : str
            Name prefix of every C symbol.
        max_iter : int
            SQP iteration limit.

        Returns
        -------
        list of str
            The files written.
        """
        from ..codegen import (
            QRQP_UNUSED,
            CPackage,
            TemplateFile,
            makefile_context,
            shared_template,
            void_unused_parameters,
        )

        fn = self.function(f"{prefix}_fn", max_iter=max_iter)
        pkg = CPackage(
            prefix, {"fn": fn}, patch=lambda src: void_unused_parameters(src, QRQP_UNUSED)
        )
        n_par = sum(s.numel() for s, _ in self._params.values())
        listed = ", ".join(f"{n} ({s.numel()})" for n, (s, _) in self._params.items()) or "none"
        parameters = [
            {"index": 3 + i, "offset": k, "name": n}
            for i, (n, k) in enumerate(zip(self._params, _offsets(self._params)))
        ]
        context = pkg.context(
            n_par=n_par, listed=listed, parameters=parameters,
            functions=pkg.function_context(["fn"]),
        )  # fmt: skip
        folder = Path(__file__).resolve().parent / "templates"
        files = {
            f"{prefix}.h": TemplateFile(folder / "nlp.h.in", context),
            f"{prefix}.c": TemplateFile(folder / "nlp.c.in", context),
            "cpppms_csv.h": TemplateFile(shared_template("cpppms_csv.h"), {}),
            "main.c": TemplateFile(folder / "nlp_harness.c.in", context),
            "Makefile": TemplateFile(
                shared_template("Makefile.in"),
                makefile_context(pkg, programs=(("harness", "main"),)),
            ),
        }
        return pkg.write(out, files)

    # ------------------------------------------------------------------ build
    def _assemble(self):
        prob = self.problem
        H = self.model.structure_matrix(self.q)
        f_p = self.model.support_force(self.q, self.P)
        balance = H @ ca.vertcat(self.T, f_p) - self.w
        extra = [x for x, *_ in self._extra]
        x = ca.vertcat(self._y, *extra)
        lbx = np.concatenate([prob.y_lo, *[np.full(v.numel(), lb) for v, lb, _, _ in self._extra]])
        ubx = np.concatenate([prob.y_hi, *[np.full(v.numel(), ub) for v, _, ub, _ in self._extra]])
        x0 = np.concatenate([prob.y_ref, *[np.full(v.numel(), i0) for v, _, _, i0 in self._extra]])
        g = [balance] + [e for e, _, _ in self._g]
        lbg = np.concatenate([np.zeros(4), *[np.full(e.numel(), lb) for e, lb, _ in self._g]])
        ubg = np.concatenate([np.zeros(4), *[np.full(e.numel(), ub) for e, _, ub in self._g]])
        par = ca.vertcat(self.q, self.dq, self.w, *[s for s, _ in self._params.values()])
        return x, ca.vertcat(*g), par, (lbx, ubx, x0, lbg, ubg)


class CustomBackend(AllocationBackend):
    """The backend of a user-written (or built-in) allocation NLP.

    Parameters
    ----------
    nlp : AllocationNLP
        The problem.
    solver : str or None
        Solver plugin (see :meth:`Allocator.from_nlp`).
    options : dict or None
        Plugin options.
    name : str
        The method name in results.
    tol : float
        Feasibility tolerance (scaled units).
    """

    method = "custom"

    @checked_keywords
    def __init__(self, nlp: AllocationNLP, solver, options, *, name: str, tol: float):
        super().__init__(nlp.problem, None)
        self.nlp = nlp
        self._name = name
        fname = "alloc_" + "_".join(
            filter(None, "".join(c if c.isalnum() else "_" for c in name).split("_"))
        )
        x, g, par, self._bounds = nlp._assemble()
        f = nlp._objective
        self._param_names = list(nlp._params)
        linear = bool(ca.is_linear(g, x)) and bool(ca.is_quadratic(f, x))
        self.kind = "qp" if linear else "nlp"
        if self.kind == "qp":
            plugin = solver or "highs"
            opts = {"error_on_fail": False, **(options or {})}
            if plugin == "highs":
                opts.setdefault("highs", {"output_flag": False})
            with quiet_stdout():
                self._solver = ca.qpsol(fname, plugin, {"x": x, "p": par, "f": f, "g": g}, opts)
        else:
            plugin = solver or "ipopt"
            opts = {"error_on_fail": False, "print_time": False, **(options or {})}
            if plugin == "ipopt":
                opts["ipopt"] = {
                    "print_level": 0,
                    "sb": "yes",
                    "tol": 1e-10,
                    "constr_viol_tol": 1e-10,
                    "bound_relax_factor": 0.0,
                    "acceptable_iter": 0,  # converged to tol, or not (no looser stop)
                    **opts.get("ipopt", {}),
                }
            self._solver = ca.nlpsol(fname, plugin, {"x": x, "p": par, "f": f, "g": g}, opts)
        self.plugin = plugin
        self._n_y = 6
        self._last_y = None

    @property
    def name(self) -> str:
        """The method's name in results."""
        return f"{self._name}/{self.plugin}"

    def reset(self) -> None:
        """Forget the warm start and the previous solution."""
        super().reset()
        self._last_y = None

    def parameters(self, values: dict[str, Any]) -> np.ndarray:
        """The named parameters' values in order (defaults filled, checked)."""
        unknown = sorted(set(values) - set(self._param_names))
        if unknown:
            raise OptionError(
                f"unknown parameter(s) {unknown} of {self._name}; "
                f"valid: {', '.join(self._param_names) or 'none'}"
            )
        out = []
        p = self.problem.model.params
        for name in self._param_names:
            sym, default = self.nlp._params[name]
            if name in values:
                out.append(check_vector(name, values[name], sym.numel()))
            elif name == "previous" and self._last_y is not None:  # the last allocation
                out.append(self._last_y * np.r_[np.full(5, p.f_mean), p.P_mean])
            elif default is not None:
                out.append(default)
            else:
                raise ModelInputError(f"{self._name} needs the parameter {name!r}")
        return np.concatenate(out) if out else np.zeros(0)

    def solve(self, q, dq, w, **parameters) -> Attempt:
        """One solve; returns the recovery of the scaled solution."""
        lbx, ubx, x0, lbg, ubg = self._bounds
        par = np.concatenate([q, dq, w, self.parameters(parameters)])
        args = dict(p=par, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, x0=x0)
        if self._warm is not None:
            args.update(self._warm)
        sol = interrupts.call(self._solver, **args)  # Ctrl-C kept through the solver
        stats = self._solver.stats()
        xs = np.array(sol["x"].full()).ravel()
        y = xs[: self._n_y]
        ok = converged(stats) and bool(np.all(np.isfinite(xs)))
        violation, violated = self._violation(xs, np.array(sol["g"].full()).ravel())
        if ok:
            self._warm = {"x0": sol["x"], "lam_x0": sol["lam_x"], "lam_g0": sol["lam_g"]}
            self._last_y = y.copy()
        else:
            self._warm = None
        out = self.problem.recover_numeric(q, dq, w, y)
        detail = "" if ok else f"{self.plugin}: {stats.get('return_status', '')}"
        cost = float(sol["f"])
        return Attempt(
            out[: RECOVERY.size], y, iterations_of(stats), ok, detail, cost, violation, violated
        )

    def _violation(self, xs: np.ndarray, g: np.ndarray) -> tuple[float, str]:
        """The largest violation of the user's constraints (rows of ``g`` after the
        balance) and of their variables' bounds, relative to ``max(1, |bound|)``,
        and the worst one named."""
        lbx, ubx, _, lbg, ubg = self._bounds
        worst, what = 0.0, ""
        rows = [(f"constraint {i - 3} (subject_to, in order)", g[i], lbg[i], ubg[i])
                for i in range(4, len(g))]  # fmt: skip
        rows += [(f"variable entry {i - 5}", xs[i], lbx[i], ubx[i]) for i in range(6, len(xs))]
        for name, v, lo, hi in rows:
            if not np.isfinite(v):
                return math.inf, f"{name} is not finite"
            for bound, excess in ((lo, lo - v), (hi, v - hi)):
                rel = excess / max(1.0, abs(bound)) if np.isfinite(bound) else 0.0
                if rel > worst:
                    side = ">=" if bound == lo else "<="
                    worst, what = rel, f"{name} = {v:.6g} does not hold {side} {bound:.6g}"
        return worst, what


def builtin_objective(model: CpppmsModel, objective: str, weights=None) -> AllocationNLP:
    """The :class:`AllocationNLP` of a built-in objective (module docstring).

    Parameters
    ----------
    model : CpppmsModel
        The model.
    objective : {"max-tension", "margin", "smooth", "stiffness"}
        Which one (``"l2"`` is the default NLP backend, not built here).
    weights : array (6,), optional
        Weights of ``"smooth"`` (cables 1-5, pressure), default ones.

    Returns
    -------
    AllocationNLP
    """
    if objective not in OBJECTIVES or objective == "l2":
        raise OptionError(
            f"objective = {objective!r} is not valid here; valid: {', '.join(OBJECTIVES[1:])}"
        )
    nlp = AllocationNLP(model)
    p = model.params
    y = nlp._y
    if objective == "max-tension":
        t = nlp.variable("t_max", lb=0.0, init=1.0)  # scaled by f_mean
        nlp.subject_to(y[:5] - t, ub=0.0)
        nlp.minimize(t * p.f_mean)
    elif objective == "margin":
        lo, hi = nlp.problem.y_lo, nlp.problem.y_hi
        m = nlp.variable("margin", lb=-1.0, ub=0.5, init=0.0)
        span = ca.DM(hi - lo)
        nlp.subject_to((y - ca.DM(lo)) / span - m, lb=0.0)
        nlp.subject_to((ca.DM(hi) - y) / span - m, lb=0.0)
        nlp.minimize(-m)
    elif objective == "smooth":
        prev = nlp.parameter("previous", 6, default=np.r_[np.full(5, p.f_mean), p.P_mean])
        scale = ca.DM([p.f_mean] * 5 + [p.P_mean])
        wts = ca.DM(np.ones(6) if weights is None else np.asarray(weights, dtype=float))
        d = y - prev / scale
        nlp.minimize(0.5 * ca.sum1(wts * d * d))
    else:  # stiffness
        K = model.stiffness(nlp.q, nlp.T, nlp.P)[0]
        S = K[:3, :3] - K[:3, 3] @ K[3, :3] / K[3, 3]  # angles, h1 eliminated
        scale = 1.0 / float(p.E * p.A_a * p.Rb**2)  # O(1) entries
        nlp.minimize(-ca.log(ca.det(S * scale)))
    return nlp


def _bounds(what: str, lb, ub) -> tuple[float, float]:
    """``(lb, ub)`` as floats: each a number or an infinity of the right sign, not NaN,
    ``lb <= ub``; else an OptionError naming them."""
    out = []
    for name, v in (("lb", lb), ("ub", ub)):
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise OptionError(f"{what}: {name} = {v!r} must be a number") from None
        if math.isnan(f) or isinstance(v, bool):
            raise OptionError(f"{what}: {name} = {v!r} must be a number (or an infinity)")
        out.append(f)
    if out[0] > out[1]:
        raise OptionError(f"{what}: lb = {out[0]:g} > ub = {out[1]:g}: no value can hold")
    if out[0] == math.inf or out[1] == -math.inf:
        raise OptionError(f"{what}: bounds [{out[0]:g}, {out[1]:g}] leave no value")
    return out[0], out[1]


def _offsets(params: dict) -> list[int]:
    offsets, k = [], 0
    for sym, _ in params.values():
        offsets.append(k)
        k += sym.numel()
    return offsets
