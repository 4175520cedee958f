"""Meta-tests in python-control's style, over the public API found by inspection
(every name in the ``__all__`` of every module of the three packages):

every public callable with options (keyword-only parameters or ``**options``)
rejects an unknown keyword, naming it. New public API is covered without editing
a list; a required parameter without a sample value fails the test.
"""

import dataclasses
import importlib
import inspect
import pathlib
import re

import numpy as np
import pytest

from cpppms_ocp import CpppmsError, CpppmsModel, Params, Result, make_reference
from mpc import NMPCStats
from mpc.estimation import EstimatorReport, Measurement

ROOT = pathlib.Path(__file__).resolve().parent.parent
MODEL = CpppmsModel()


def public_callables():
    seen = {}
    for pkg in ("cpppms_ocp", "mpc", "analysis"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            name = ".".join(parts)
            if name == "cpppms_ocp.cli" or name.split(".")[-1].startswith("_"):
                continue
            mod = importlib.import_module(name)
            for attr in getattr(mod, "__all__", []):
                obj = getattr(mod, attr)
                if callable(obj) and getattr(obj, "__module__", "").startswith(
                    ("cpppms_ocp", "mpc", "analysis")
                ):
                    seen.setdefault(f"{obj.__module__}.{obj.__qualname__}", obj)
    return seen


PUBLIC = public_callables()


def _signature(obj):
    target = obj.__init__ if inspect.isclass(obj) else obj
    try:
        return inspect.signature(target)
    except (TypeError, ValueError):
        return None


def _params(obj):
    sig = _signature(obj)
    if sig is None:
        return []
    return [p for n, p in sig.parameters.items() if n not in ("self", "cls")]


def has_options(obj) -> bool:
    if inspect.isclass(obj) and getattr(obj, "_is_protocol", False):
        return False  # a protocol is implemented, not constructed
    if inspect.isclass(obj) and (issubclass(obj, BaseException) or obj.__init__ is object.__init__):
        return False
    records = (NMPCStats, Measurement, EstimatorReport)
    if inspect.isclass(obj) and (issubclass(obj, Result) or obj in records):
        return False  # result records: built by the toolkit, their fields are data
    ps = _params(obj)
    # ``**arrays`` of atomic_savez are data, not options
    return any(
        (p.kind is p.VAR_KEYWORD and p.name in ("options", "kwargs", "subplots"))
        or p.kind is p.KEYWORD_ONLY
        for p in ps
    )


#: sample values for required parameters, by name
SAMPLES = {
    "model": MODEL,
    "plant_model": MODEL,
    "params": Params(),
    "controller": "pd",
    "reference": make_reference("nod"),
    "controllers": {},
    "steps": 2,
    "runs": 1,
    "out": "/nonexistent/never-written",
    "q": MODEL.home,
    "qs": np.array([MODEL.home]),
    "substeps": 1,
    "options": None,
    "name": "demo",
    "functions": {},
    "title": "",
    "ncols": "1",
    "header_out": "",
    "body": "",
    "problem": None,
    "start": (1.0, 2.0),
    "ctrl": None,
    "dt": 1e-3,
    "hold": "zoh",
    "default": 0.0,
    "function": MODEL.cable_lengths,
    "sources": {},
    "path": "/nonexistent/never-written",
    "settings": None,
    "value": 1.0,
    "run": None,
    "tensions": [100.0] * 5,
    "pressure": 3e5,
    "nlp": None,
    "solver": None,
    "times": [0.0, 0.1],
    "pkg": None,
    "text": "",
    "context": {},
    "plan": None,
    "dq": None,
    "ddq": None,
    "target": (0.0, 0.0, 0.0, 0.4),
    "duration": 1.0,
    "record": None,
    "names": "E",
}


def test_inspection_finds_the_api():
    names = set(PUBLIC)
    for expected in (
        "cpppms_ocp.allocation.allocator.Allocator",
        "mpc.nmpc.controller.NMPCController",
        "mpc.simulate.simulate",
        "analysis.workspace.workspace_analysis",
        "cpppms_ocp.params.Params",
    ):
        assert expected in names


@pytest.mark.parametrize("qualname", sorted(q for q, o in PUBLIC.items() if has_options(o)))
def test_unknown_keyword_is_rejected_by_name(qualname):
    obj = PUBLIC[qualname]
    args = []
    for p in _params(obj):
        if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is p.empty:
            assert p.name in SAMPLES, f"add a sample value for parameter {p.name!r}"
            args.append(SAMPLES[p.name])
    with pytest.raises(CpppmsError, match="bogus_option"):  # not a bare TypeError
        obj(*args, bogus_option=1)


def documented_names(doc: str, section: str = "Parameters") -> set[str]:
    """Names listed in a numpydoc section (``name : type`` or ``a, b : type``)."""
    m = re.search(rf"^{section}\n-{{3,}}\n(.*?)(?=^\w[\w ]*\n-{{3,}}\n|\Z)", doc, re.S | re.M)
    if not m:
        return set()
    names = set()
    for line in m.group(1).splitlines():
        head = re.match(r"^(\*{0,2}[A-Za-z_][\w, *]*?)\s*(?::.*)?$", line)
        if head and line and not line.startswith(" "):
            names.update(n.strip().lstrip("*") for n in head.group(1).split(","))
    return names


def _documented(obj) -> set[str]:
    if inspect.isclass(obj) and dataclasses.is_dataclass(obj):
        names = set()
        for cls in obj.__mro__:  # fields of a base options class are documented there
            doc = inspect.getdoc(cls) if cls.__doc__ else ""
            names |= documented_names(doc or "", "Attributes") | documented_names(doc or "")
        return names
    return documented_names(inspect.getdoc(obj) or "")


@pytest.mark.parametrize("qualname", sorted(PUBLIC))
def test_parameters_are_documented(qualname):
    obj = PUBLIC[qualname]
    if inspect.isclass(obj) and "__init__" not in vars(obj) and not dataclasses.is_dataclass(obj):
        return  # inherited constructor: documented on the base class
    if inspect.isclass(obj) and getattr(obj, "_is_protocol", False):
        return  # a protocol's members are documented as attributes and methods
    params = [p for p in _params(obj) if p.kind is not p.VAR_POSITIONAL]
    missing = [p.name for p in params if p.name not in _documented(obj)]
    assert not missing, f"{qualname}: parameters {missing} are not documented (numpydoc)"


def test_the_docstring_check_can_fail():
    def f(a, b):
        """Doc.

        Parameters
        ----------
        a : int
            The a.
        """

    assert documented_names(inspect.getdoc(f)) == {"a"}
