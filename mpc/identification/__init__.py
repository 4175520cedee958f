"""Identifying a rig from its own data (docs/identification.md).

- :mod:`~mpc.identification.record`: the experiment data format (CSV, NPZ), its
  checked reader, and records of the simulated rig with their truth.
"""

from .record import (
    CHANNEL_COLUMNS,
    COMMAND_COLUMNS,
    FORMAT,
    CommandPlayback,
    ExperimentRecord,
    load_commands,
    load_record,
    record_experiment,
    save_record,
)

__all__ = [
    "CHANNEL_COLUMNS",
    "COMMAND_COLUMNS",
    "FORMAT",
    "CommandPlayback",
    "ExperimentRecord",
    "load_commands",
    "load_record",
    "record_experiment",
    "save_record",
]
