"""Nonlinear MPC with tension and pressure bounds (docs/nmpc.md).

- :mod:`.options`: :class:`NMPCOptions`, typed and validated;
- :mod:`.ocp`: :class:`NMPCOcp`, the problem description (stage functions,
  transcription, bounds, layout as public attributes);
- :mod:`.safety`: the safety filter and the inner loops;
- :mod:`.controller`: :class:`NMPCController` (solvers and runtime state);
- :mod:`.export`: the C package of the real-time iteration;
- :mod:`.verify`: :func:`prediction_error` against CVODES.
"""

from .controller import NMPCController, NMPCStats, sample_reference
from .ocp import NMPCOcp, shift_plan
from .options import NMPCOptions
from .safety import inner_loop, plan_filter, pressure_guard
from .verify import prediction_error

__all__ = [
    "NMPCController",
    "NMPCOcp",
    "NMPCOptions",
    "NMPCStats",
    "inner_loop",
    "plan_filter",
    "prediction_error",
    "pressure_guard",
    "sample_reference",
    "shift_plan",
]
