"""Project exceptions. All are ``ValueError`` subclasses where they concern bad input."""

from __future__ import annotations

__all__ = ["CpppmsError", "ParameterError", "ModelInputError", "OptionError", "SolverError"]


class CpppmsError(Exception):
    """Base class of every cpppms-ocp exception."""


class ParameterError(CpppmsError, ValueError):
    """A parameter is missing, unknown, or outside its valid range."""


class ModelInputError(CpppmsError, ValueError):
    """A numeric input to a model function is malformed or outside the valid range."""


class OptionError(CpppmsError, ValueError):
    """An unknown option, or an option value outside its valid set."""


class SolverError(CpppmsError, RuntimeError):
    """A solver did not return a usable solution and ``strict=True`` was asked.

    Parameters
    ----------
    message : str
        What failed, in physical units.
    result : object, optional
        The non-optimal result (e.g. an AllocationResult).
    """

    def __init__(self, message: str, result=None):
        super().__init__(message)
        self.result = result
