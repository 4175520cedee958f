"""Allocation of the redundant actuators (eq. 44 and the performance index below it).

Five cable tensions and the muscle pressure must produce the demanded generalized
force ``w`` (4,): ``H(q) f = w`` with ``f = [T_1..T_5, f_p(P)]``. The support force is
affine in the pressure (docs/spec.md section 3), so in the scaled variables
``y = [T / f_mean, P / P_mean]`` the problem is a QP (:class:`AllocationProblem`).
The paper writes absolute deviations but calls the problem a quadratic programme; we
use the squared (QP) form and list it in docs/allocation.md.

One backend per method behind one interface (:class:`Allocator`):

``"realtime"`` (:mod:`.realtime`)
    Exact active-set enumeration in closed form (:func:`closed_form_qp`), compiled;
    DAQP's least-violation QP for infeasible demands.
``"qp"`` (:mod:`.qp`)
    The exact QP through ``casadi.conic`` with a selectable backend, warm-started.
``"nlp"`` (:mod:`.nlp`)
    IPOPT in the pulley angles and the pressure on the smoothed cable law.

The symbolic kernels (:mod:`.kernels`) are shared with the controllers and the C
export.
"""

from .allocator import BACKENDS, Allocator, static_demand
from .base import AllocationBackend, Attempt
from .custom import OBJECTIVES, AllocationNLP, CustomBackend, builtin_objective
from .kernels import closed_form_qp, closed_form_qp_function, least_violation_pdas
from .options import (
    METHODS,
    QP_BACKENDS,
    ClosedFormOptions,
    NLPOptions,
    QPOptions,
    RealtimeOptions,
)
from .problem import RECOVERY, AllocationProblem
from .result import AllocationResult, AllocationStatus
from .trajectory import TrajectoryAllocation, allocate_trajectory

__all__ = [
    "BACKENDS",
    "OBJECTIVES",
    "AllocationNLP",
    "CustomBackend",
    "builtin_objective",
    "METHODS",
    "QP_BACKENDS",
    "RECOVERY",
    "AllocationBackend",
    "AllocationProblem",
    "AllocationResult",
    "AllocationStatus",
    "Allocator",
    "Attempt",
    "ClosedFormOptions",
    "NLPOptions",
    "QPOptions",
    "RealtimeOptions",
    "TrajectoryAllocation",
    "allocate_trajectory",
    "closed_form_qp",
    "closed_form_qp_function",
    "least_violation_pdas",
    "static_demand",
]
