"""Typed, validated options: one mechanism for every options class of the toolkit.

An options class is a frozen, keyword-only dataclass made with :func:`options_class`
whose fields are declared with :func:`option`. Every field is checked on
construction (type, range, choices, finiteness); an unknown keyword raises
:class:`~cpppms_ocp.errors.OptionError` listing the valid names; ``replace`` returns
a validated copy. The allocator, the controllers, the NMPC and the study use it
(:class:`cpppms_ocp.allocation.RealtimeOptions`, :class:`mpc.SMCOptions`,
:class:`mpc.NMPCOptions`, :class:`mpc.StudySettings`, ...).

Example
-------
>>> from cpppms_ocp.options import option, options_class
>>> @options_class
... class Demo:
...     horizon: int = option(20, kind="int", ge=2, doc="stages")
>>> Demo(horizon=5).horizon
5
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any, Literal

from .errors import OptionError

__all__ = [
    "Kind",
    "check_number",
    "check_value",
    "checked_keywords",
    "option",
    "options_class",
    "reject_unknown_keywords",
    "unknown_names_error",
]

Kind = Literal["number", "int", "bool", "choice", "vector", "mapping", "any"]


def option(
    default: Any,
    *,
    kind: Kind = "number",
    doc: str = "",
    unit: str = "",
    choices: Sequence[Any] | None = None,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    size: int | None = None,
    none_ok: bool = False,
    broadcast: bool = True,
) -> Any:
    """Declare one option field.

    Parameters
    ----------
    default : object
        Default value (``None`` allowed with ``none_ok``).
    kind : {"number", "int", "bool", "choice", "vector", "mapping", "any"}
        ``"number"``: a finite real (stored as float); ``"int"``: an integer (numpy
        integers accepted, stored as int); ``"bool"``; ``"choice"``: one of
        ``choices``; ``"vector"``: a number or ``size`` finite numbers (stored as a
        tuple of floats, a number broadcast); ``"mapping"``: a dict (or None).
    doc : str
        One-line description (for error messages and docs).
    unit : str
        SI unit, quoted in error messages.
    choices : sequence, optional
        Valid values of a ``"choice"`` option.
    gt, ge, lt, le : float, optional
        Bounds of a numeric option (each element of a vector).
    size : int, optional
        Length of a ``"vector"`` (None: any length >= 1, no broadcast).
    none_ok : bool
        ``None`` is a valid value (meaning: a default resolved later).
    broadcast : bool
        A ``"vector"`` takes a number (or one entry) for all its entries; False: it
        needs exactly ``size`` (e.g. the five cable exit angles).

    Returns
    -------
    dataclasses.Field
    """
    meta = {
        "kind": kind,
        "doc": doc,
        "unit": unit,
        "choices": tuple(choices) if choices is not None else None,
        "gt": gt,
        "ge": ge,
        "lt": lt,
        "le": le,
        "size": size,
        "none_ok": none_ok or default is None,
        "broadcast": broadcast,
    }
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: default.copy(), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _range_text(meta: Mapping[str, Any]) -> str:
    lo = (
        f"[{meta['ge']:g}"
        if meta["ge"] is not None
        else (f"({meta['gt']:g}" if meta["gt"] is not None else "(-inf")
    )
    hi = (
        f"{meta['le']:g}]"
        if meta["le"] is not None
        else (f"{meta['lt']:g})" if meta["lt"] is not None else "inf)")
    )
    return f"{lo}, {hi}"


def _bound_error(name: str, value: Any, meta: Mapping[str, Any]) -> str | None:
    """The violated bound as text, or None."""
    unit = f" {meta['unit']}" if meta["unit"] else ""
    has_upper = meta["lt"] is not None or meta["le"] is not None
    has_lower = meta["gt"] is not None or meta["ge"] is not None
    ok = (
        (meta["gt"] is None or value > meta["gt"])
        and (meta["ge"] is None or value >= meta["ge"])
        and (meta["lt"] is None or value < meta["lt"])
        and (meta["le"] is None or value <= meta["le"])
    )
    if ok:
        return None
    if has_upper and has_lower:
        return f"must be in {_range_text(meta)}{unit}"
    if meta["gt"] is not None:
        return f"must be > {meta['gt']:g}"
    if meta["ge"] is not None:
        return f"must be >= {meta['ge']:g}"
    if meta["lt"] is not None:
        return f"must be < {meta['lt']:g}"
    return f"must be <= {meta['le']:g}"


def check_value(name: str, value: Any, meta: Mapping[str, Any]) -> Any:
    """Validate one option value against its field metadata; return it normalised.

    Raises :class:`OptionError` naming the option, its value and the valid range.

    Parameters
    ----------
    name : str
        The option's name.
    value : object
        The value.
    meta : mapping
        The field's metadata (:func:`option`).

    Returns
    -------
    object
        The value, normalised (floats, ints, tuples).
    """
    unit = f" {meta['unit']}" if meta["unit"] else ""
    if value is None and meta["none_ok"]:
        return None
    kind = meta["kind"]
    if kind == "bool":
        if not isinstance(value, bool):
            raise OptionError(f"{name} = {value!r} must be True or False")
        return value
    if kind == "choice":
        if value not in meta["choices"]:
            valid = ", ".join(str(c) for c in meta["choices"])
            raise OptionError(f"{name} = {value!r} is not valid; valid: {valid}")
        return value
    if kind == "mapping":
        if not isinstance(value, Mapping):
            raise OptionError(f"{name} = {value!r} must be a table (dict) of options")
        return dict(value)
    if kind == "any":
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            bound = _bound_error(name, -math.inf, meta) or ""
            raise OptionError(f"{name} = {value!r} must be an integer {bound[8:]}".rstrip())
        value = int(value)
        err = _bound_error(name, value, meta)
        if err:
            raise OptionError(f"{name} = {value!r} must be an integer {err[8:]}")
        return value
    if kind == "number":
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise OptionError(
                f"{name} = {value!r} must be a number{unit and ' (' + unit[1:] + ')'}"
            )
        value = float(value)
        if not math.isfinite(value):
            raise OptionError(f"{name} = {value!r}{unit} must be finite")
        err = _bound_error(name, value, meta)
        if err:
            shown = int(value) if value == int(value) and abs(value) < 1e15 else value
            raise OptionError(f"{name} = {shown!r}{unit} {err}")
        return value
    # vector
    n = meta["size"]
    broadcast = meta.get("broadcast", True) and n is not None
    if n is None:
        want = "one or more finite numbers"
    else:
        want = f"a number or {n} finite numbers" if broadcast else f"{n} finite numbers"
    if isinstance(value, numbers.Real) and not isinstance(value, bool) and (broadcast or n is None):
        items = [float(value)] * (n or 1)
    else:
        try:
            if isinstance(value, (str, bytes)) or any(isinstance(v, (bool, str)) for v in value):
                raise TypeError(value)
            items = [float(v) for v in value]
        except (TypeError, ValueError) as exc:
            raise OptionError(f"{name} must be {want}, got {value!r}") from exc
        if len(items) == 1 and broadcast:
            items = items * n
    if (len(items) != n if n is not None else not items) or not all(
        math.isfinite(v) for v in items
    ):
        raise OptionError(f"{name} must be {want}, got {value!r}")
    for v in items:
        err = _bound_error(name, v, meta)
        if err:
            raise OptionError(f"{name} = {items}{unit} {err} (each entry)")
    return tuple(items)


def check_number(
    name: str,
    value: Any,
    *,
    unit: str = "",
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    integer: bool = False,
) -> float | int:
    """Validate one numeric argument (finite, a number, in range) like an option.

    Parameters
    ----------
    name : str
        The argument's name (for the message).
    value : object
        The value.
    unit : str
        Its SI unit.
    gt, ge, lt, le : float, optional
        Bounds.
    integer : bool
        Require an integer.

    Returns
    -------
    float or int

    Raises
    ------
    OptionError
        Naming the argument, its value and the valid range.
    """
    meta = {
        "kind": "int" if integer else "number",
        "unit": unit,
        "gt": gt,
        "ge": ge,
        "lt": lt,
        "le": le,
        "none_ok": False,
        "choices": None,
        "size": None,
    }
    return check_value(name, value, meta)


def unknown_names_error(
    unknown: Sequence[str], owner: str, valid: Sequence[str], error=OptionError, what="option"
) -> Exception:
    """The error for unknown keywords: names them and lists the valid ones.

    Parameters
    ----------
    unknown : sequence of str
        The unknown names.
    owner : str
        What they were given to.
    valid : sequence of str
        The valid names.
    error : type
        Exception class.
    what : str
        Noun for the message.

    Returns
    -------
    Exception
    """
    return error(
        f"unknown {what}(s) {sorted(unknown)} for {owner}; valid {what}s: {', '.join(valid)}"
    )


def reject_unknown_keywords(cls: type, error=OptionError, what: str = "option") -> type:
    """Wrap ``cls.__init__`` (a dataclass's) so that unknown keywords raise ``error``
    naming them and listing the valid field names (not a bare ``TypeError``).

    Parameters
    ----------
    cls : type
        A dataclass.
    error : type
        Exception raised for unknown keywords.
    what : str
        Noun for the message (``"option"``, ``"parameter"``).

    Returns
    -------
    type
        ``cls``, its ``__init__`` wrapped.
    """
    init = cls.__init__
    valid = tuple(f.name for f in dataclasses.fields(cls))

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):
        unknown = set(kwargs) - set(valid)
        if unknown:
            raise unknown_names_error(unknown, cls.__name__, valid, error, what)
        init(self, *args, **kwargs)

    cls.__init__ = __init__
    return cls


def checked_keywords(fn):
    """Decorator: an unknown keyword argument of ``fn`` raises :class:`OptionError`
    naming it and listing the valid ones (instead of Python's bare ``TypeError``).

    Parameters
    ----------
    fn : callable
        A function or a class's ``__init__``.

    Returns
    -------
    callable
    """
    sig = inspect.signature(fn)
    if any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
        raise TypeError(f"{fn.__qualname__} takes **kwargs: it checks its own keywords")
    valid = tuple(
        n
        for n, p in sig.parameters.items()
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and n not in ("self", "cls")
    )
    owner = fn.__qualname__.removesuffix(".__init__")

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        unknown = set(kwargs) - set(valid)
        if unknown:
            raise unknown_names_error(unknown, owner, valid)
        return fn(*args, **kwargs)

    return wrapper


def _post_init(self) -> None:
    error = type(self)._error
    try:
        for f in dataclasses.fields(self):
            value = check_value(f.name, getattr(self, f.name), f.metadata)
            object.__setattr__(self, f.name, value)
    except OptionError as exc:
        if error is OptionError:
            raise
        raise error(str(exc)) from None
    extra = getattr(self, "_check", None)
    if extra is not None:
        extra()


def _replace(self, **changes: Any):
    """A validated copy with some options changed (unknown names raise)."""
    return type(self)(**{**self.to_dict(), **changes})


def _to_dict(self) -> dict[str, Any]:
    """The options as plain data (vectors as lists, as JSON and TOML write them)."""
    return {
        f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
        for f in dataclasses.fields(self)
    }


def _names(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def _resolve(self, defaults: Mapping[str, Any]):
    """A copy where every ``None`` option named in ``defaults`` takes that value."""
    changes = {k: v for k, v in defaults.items() if getattr(self, k) is None}
    return self.replace(**changes) if changes else self


def _from_mapping(cls, data: Mapping[str, Any] | None = None, *, owner: str | None = None):
    """Build from a mapping (e.g. a TOML table); unknown keys raise with the valid names."""
    data = dict(data or {})
    unknown = set(data) - set(cls.names())
    if unknown:
        raise unknown_names_error(
            unknown, owner or cls.__name__, cls.names(), cls._error, cls._what
        )
    return cls(**data)


def options_class(cls: type | None = None, *, error: type = OptionError, what: str = "option"):
    """Make ``cls`` an options class: a frozen keyword-only dataclass whose fields are
    validated on construction, with ``replace``, ``to_dict``, ``names``,
    ``resolve`` and ``from_mapping``; unknown keywords raise ``error``.

    Parameters
    ----------
    cls : type
        The class body with fields declared by :func:`option`; cross-field checks
        go in a method ``_check(self)``. Without it: a decorator with ``error`` and
        ``what`` set (``@options_class(error=ParameterError, what="parameter")``).
    error : type
        Exception of a bad or unknown value (an :class:`OptionError` subclass or
        another project ``ValueError``).
    what : str
        Noun of the fields in messages (``"option"``, ``"parameter"``).

    Returns
    -------
    type
    """
    if cls is None:
        return functools.partial(_make_options_class, error=error, what=what)
    return _make_options_class(cls, error=error, what=what)


def _make_options_class(cls: type, *, error: type, what: str) -> type:
    cls._error, cls._what = error, what
    cls.__post_init__ = _post_init
    cls.replace = _replace
    cls.to_dict = _to_dict
    cls.names = classmethod(_names)
    cls.resolve = _resolve
    cls.from_mapping = classmethod(_from_mapping)
    cls = dataclasses.dataclass(frozen=True, kw_only=True)(cls)
    return reject_unknown_keywords(cls, error=error, what=what)


option = checked_keywords(option)
check_number = checked_keywords(check_number)
options_class = checked_keywords(options_class)
