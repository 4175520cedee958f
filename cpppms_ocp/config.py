"""Reading TOML configuration files: every error names the file and what is wrong,
unknown tables are refused with the valid names."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from .errors import OptionError
from .options import checked_keywords

__all__ = ["load_toml", "table"]


@checked_keywords
def load_toml(path: str | os.PathLike, *, tables: Sequence[str] | None = None) -> dict[str, Any]:
    """Read a TOML file.

    Parameters
    ----------
    path : path-like
        The file.
    tables : sequence of str, optional
        The top-level tables (and keys) the file may hold; others raise.

    Returns
    -------
    dict

    Raises
    ------
    OptionError
        The file is missing, unreadable, not valid TOML, empty, or holds an unknown
        table.
    """
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise OptionError(f"config file {p} does not exist") from None
    except IsADirectoryError:
        raise OptionError(f"config file {p} is a folder, not a TOML file") from None
    except OSError as exc:
        raise OptionError(f"config file {p} cannot be read: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise OptionError(f"config file {p} is not valid TOML: {exc}") from None
    if tables is not None:
        unknown = sorted(set(data) - set(tables))
        if unknown:
            raise OptionError(f"{p}: unknown table(s) {unknown}; valid: {', '.join(tables)}")
    if not data:  # a file given but holding nothing: not a silent run of the defaults
        raise OptionError(
            f"config file {p} is empty: it sets nothing (leave the option out to run the defaults)"
        )
    return data


def table(data: dict[str, Any], name: str, source: str = "config") -> dict[str, Any]:
    """``data[name]`` if it is a table (a missing one is empty), else an error.

    Parameters
    ----------
    data : dict
        A parsed TOML document.
    name : str
        The table's name.
    source : str
        What the document is (for the message).

    Returns
    -------
    dict
    """
    value = data.get(name, {})
    if not isinstance(value, dict):
        raise OptionError(f"{source}: [{name}] must be a table, got {name} = {value!r}")
    return value
