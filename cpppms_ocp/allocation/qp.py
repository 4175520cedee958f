"""``method="qp"``: the exact QP through ``casadi.conic`` (a selectable backend),
warm-started; the least-violation QP of the same backend when it is infeasible."""

from __future__ import annotations

import casadi as ca
import numpy as np

from .. import interrupts
from ..compiled import BufferedFunction, quiet_stdout
from ..errors import OptionError
from .base import AllocationBackend, Attempt
from .kernels import (
    backend_defaults,
    iterations_of,
    least_violation_conic,
    meets,
    solve_least_violation,
)

__all__ = ["QPBackend"]


class QPBackend(AllocationBackend):
    """The allocation QP through a ``casadi.conic`` plugin.

    Parameters
    ----------
    problem : AllocationProblem
        The problem.
    options : QPOptions
        Backend, its options, tolerance, warm start.
    """

    method = "qp"

    def __init__(self, problem, options):
        super().__init__(problem, options)
        backend = options.backend
        if not ca.has_conic(backend):
            raise OptionError(f"QP backend {backend!r} is not available in this CasADi")
        user = dict(options.backend_options or {})
        with quiet_stdout():  # qpOASES prints a licence banner on construction
            self._qp = ca.conic(
                "alloc_qp",
                backend,
                {"h": ca.Sparsity.diag(6), "a": ca.Sparsity.dense(4, 6)},
                {**backend_defaults(backend), **user},
            )
        with quiet_stdout():  # qpOASES prints its licence banner with its memory
            self._qp_fast = BufferedFunction(self._qp, via_call=backend == "hpipm")
        self._qp_in = {n: i for i, n in enumerate(self._qp.name_in())}
        fixed = self._qp_fast.inputs
        fixed[self._qp_in["h"]][:] = problem.weights
        fixed[self._qp_in["g"]][:] = -problem.weights * problem.y_ref
        fixed[self._qp_in["lbx"]][:] = problem.y_lo
        fixed[self._qp_in["ubx"]][:] = problem.y_hi
        self._lv = least_violation_conic(backend, user)
        with quiet_stdout():  # and the least-violation solver's, at its first solve
            solve_least_violation(self._lv, ca.DM.zeros(4, 6), ca.DM.zeros(4), problem)

    @property
    def name(self) -> str:
        """``"qp/<backend>"``."""
        return f"qp/{self.options.backend}"

    def solve(self, q, dq, w) -> Attempt:
        """One warm-started QP; the least-violation QP if it fails."""
        prob = self.problem
        A, b = prob.constraints_numeric(q, w)
        buf, idx = self._qp_fast.inputs, self._qp_in
        buf[idx["a"]][:] = A.T.ravel()  # column-major
        buf[idx["lba"]][:] = b
        buf[idx["uba"]][:] = b
        warm = self.options.warm_start and self._warm is not None
        for key in ("x0", "lam_x0", "lam_a0"):
            buf[idx[key]][:] = self._warm[key] if warm else 0.0
        interrupts.call(self._qp_fast._eval)  # Ctrl-C kept through the QP solver
        x, _, lam_a, lam_x = (o.copy() for o in self._qp_fast.outputs)
        stats = self._qp_fast.stats()
        ok = bool(stats.get("success", False))
        iters = iterations_of(stats)
        if ok and np.isfinite(x).all() and meets(A, b, x, prob, self.options.tol):
            self._warm = {"x0": x, "lam_x0": lam_x, "lam_a0": lam_a}
            return Attempt(prob.recover_numeric(q, dq, w, x), x, iters, True, "")
        self._warm = None
        y_lv = np.array(solve_least_violation(self._lv, ca.DM(A), ca.DM(b), prob).full()).ravel()
        lv_stats = self._lv.stats()
        lv_ok = bool(lv_stats.get("success", False))
        detail = (
            "infeasible" if lv_ok else f"{self.options.backend}: {stats.get('return_status', '')}"
        )
        out = prob.recover_numeric(q, dq, w, y_lv)
        return Attempt(out, y_lv, iters + iterations_of(lv_stats), lv_ok, detail)
