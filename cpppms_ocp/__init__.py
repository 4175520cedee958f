"""cpppms-ocp: CasADi toolkit for the CPPPMS (cable-driven parallel platform with a
pneumatic muscle active support)."""

from .errors import CpppmsError, ModelInputError, OptionError, ParameterError, SolverError
from .model import CpppmsModel, ModelFunction
from .params import Params

__version__ = "0.1.0"

__all__ = [
    "CpppmsError",
    "CpppmsModel",
    "ModelFunction",
    "ModelInputError",
    "OptionError",
    "ParameterError",
    "Params",
    "SolverError",
    "__version__",
]
