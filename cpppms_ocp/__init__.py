"""cpppms-ocp: CasADi toolkit for the CPPPMS (cable-driven parallel platform with a
pneumatic muscle active support): parameters, the symbolic model, allocation,
references, results and controller-agnostic code generation."""

from ._version import __version__
from .allocation import AllocationResult, Allocator
from .errors import CpppmsError, ModelInputError, OptionError, ParameterError, SolverError
from .model import CpppmsModel, ModelFunction
from .params import Params
from .references import Reference, make_reference
from .results import Layout, Result, Status

__all__ = [
    "AllocationResult",
    "Allocator",
    "CpppmsError",
    "CpppmsModel",
    "Layout",
    "ModelFunction",
    "ModelInputError",
    "OptionError",
    "ParameterError",
    "Params",
    "Reference",
    "Result",
    "SolverError",
    "Status",
    "__version__",
    "make_reference",
]
