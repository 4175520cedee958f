"""cpppms-ocp: CasADi toolkit for the CPPPMS (cable-driven parallel platform with a
pneumatic muscle active support): parameters, the symbolic model, allocation,
references, results and controller-agnostic code generation.

The names below load their modules when first used (PEP 562), so that ``cpppms``
starts, and answers Ctrl-C, before CasADi is imported.
"""

import importlib

from ._version import __version__

#: public name to the module that defines it
_LAZY = {
    "AllocationResult": ".allocation",
    "Allocator": ".allocation",
    "CpppmsError": ".errors",
    "ModelInputError": ".errors",
    "OptionError": ".errors",
    "ParameterError": ".errors",
    "SolverError": ".errors",
    "CpppmsModel": ".model",
    "ModelFunction": ".model",
    "Params": ".params",
    "Reference": ".references",
    "make_reference": ".references",
    "Layout": ".results",
    "Result": ".results",
    "Status": ".results",
}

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


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
