"""Identifying a rig from its own data (docs/identification.md).

- :mod:`~mpc.identification.record`: the experiment data format (CSV, NPZ), its
  checked reader, and records of the simulated rig with their truth;
- :mod:`~mpc.identification.parameters`: the parameters a fit can estimate;
- :mod:`~mpc.identification.fit`: the multiple-shooting Gauss-Newton fit, its
  covariance, intervals and identifiability report.
"""

from .fit import FIT_CHANNELS, LOSSES, IdentificationResult, identify
from .parameters import GROUPS, IdentParameter, parameter_names, parameter_set
from .record import (
    CHANNEL_COLUMNS,
    COMMAND_COLUMNS,
    FORMAT,
    CommandPlayback,
    ExperimentRecord,
    ValveExcitation,
    load_commands,
    load_excitation,
    load_record,
    record_experiment,
    save_record,
)

__all__ = [
    "CHANNEL_COLUMNS",
    "COMMAND_COLUMNS",
    "FIT_CHANNELS",
    "FORMAT",
    "GROUPS",
    "LOSSES",
    "CommandPlayback",
    "ExperimentRecord",
    "IdentParameter",
    "IdentificationResult",
    "ValveExcitation",
    "identify",
    "load_commands",
    "load_excitation",
    "load_record",
    "parameter_names",
    "parameter_set",
    "record_experiment",
    "save_record",
]
