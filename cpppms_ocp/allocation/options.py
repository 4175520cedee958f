"""Typed options of the allocation methods (one class per method)."""

from __future__ import annotations

from typing import Literal, get_args

from ..options import option, options_class

__all__ = [
    "METHODS",
    "QP_BACKENDS",
    "ClosedFormOptions",
    "NLPOptions",
    "QPOptions",
    "RealtimeOptions",
]

Method = Literal["nlp", "qp", "realtime", "closed-form", "puncture", "barycenter"]
METHODS: tuple[str, ...] = get_args(Method)
QPBackend = Literal["qpoases", "osqp", "hpipm", "qrqp", "daqp", "highs", "proxqp"]
QP_BACKENDS: tuple[str, ...] = get_args(QPBackend)


@options_class
class _Common:
    """Options every allocation method takes.

    Attributes
    ----------
    strict : bool
        Raise :class:`~cpppms_ocp.errors.SolverError` instead of returning a
        non-optimal result.
    weights : 6 floats or None
        Objective weights (cables 1-5, pressure), > 0; default ones.
    tol : float
        Feasibility tolerance in scaled units (bounds and residual of ``A y = b``).
    warm_start : bool
        Start each solve from the previous solution (``"nlp"``, ``"qp"``).
    """

    strict: bool = option(False, kind="bool")
    weights: tuple[float, ...] | None = option(None, kind="vector", size=6, gt=0.0)
    tol: float = option(1e-9, gt=0.0)
    warm_start: bool = option(True, kind="bool")


@options_class
class RealtimeOptions(_Common):
    """Options of ``Allocator(model, "realtime")`` (see :class:`_Common` too).

    Attributes
    ----------
    max_iter : int
        Iteration limit of the least-violation fallback (DAQP), >= 1.
    compile : bool or None
        Compile the closed-form Function with the system C compiler (cached);
        ``None``: if a compiler is available.
    """

    max_iter: int = option(100, kind="int", ge=1)
    compile: bool | None = option(None, kind="bool", none_ok=True)


@options_class
class QPOptions(_Common):
    """Options of ``Allocator(model, "qp")``.

    Attributes
    ----------
    backend : str
        One of :data:`QP_BACKENDS` (``casadi.conic`` plugins).
    backend_options : dict or None
        Options passed to the backend.
    """

    backend: str = option("qpoases", kind="choice", choices=QP_BACKENDS)
    backend_options: dict | None = option(None, kind="mapping", none_ok=True)


@options_class
class NLPOptions(_Common):
    """Options of ``Allocator(model, "nlp")``.

    Attributes
    ----------
    max_iter : int
        IPOPT iteration limit, >= 1.
    ipopt_tol : float
        IPOPT convergence tolerance, > 0.
    ipopt_options : dict or None
        Further IPOPT options.
    objective : {"l2", "max-tension", "margin", "smooth", "stiffness"}
        The allocation's objective (:mod:`cpppms_ocp.allocation.custom`); the
        others than ``"l2"`` are solved in the tensions and pressure directly (LPs
        and QPs by HiGHS, ``"stiffness"`` by IPOPT).
    """

    max_iter: int = option(200, kind="int", ge=1)
    ipopt_tol: float = option(1e-12, gt=0.0)
    ipopt_options: dict | None = option(None, kind="mapping", none_ok=True)
    objective: str = option(
        "l2", kind="choice", choices=("l2", "max-tension", "margin", "smooth", "stiffness")
    )


@options_class
class ClosedFormOptions(_Common):
    """Options of ``Allocator(model, "closed-form")`` (the improved closed form),
    ``"puncture"`` and ``"barycenter"``: ``strict``, ``weights``, ``tol``,
    ``warm_start`` (unused: no iterations)."""


OPTIONS = {
    "realtime": RealtimeOptions,
    "qp": QPOptions,
    "nlp": NLPOptions,
    "closed-form": ClosedFormOptions,
    "puncture": ClosedFormOptions,
    "barycenter": ClosedFormOptions,
}
