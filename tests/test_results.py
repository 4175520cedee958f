"""The shared mechanisms: typed options, the one status enum, named layouts, and the
result protocol of every result type."""

import dataclasses

import numpy as np
import pytest

from cpppms_ocp import Allocator, CpppmsModel, OptionError, ParameterError, Params, Status
from cpppms_ocp.options import option, options_class
from cpppms_ocp.results import Layout, Result
from mpc import NMPCOptions, PDController, PDOptions, SMCOptions, StudySettings, simulate


@options_class
class Demo:
    """A demo options class."""

    n: int = option(3, kind="int", ge=1)
    gain: float = option(1.0, gt=0.0, lt=10.0, unit="V")
    mode: str = option("a", kind="choice", choices=("a", "b"))
    w: tuple = option((1.0, 1.0), kind="vector", size=2, gt=0.0)


def test_options_validate_on_construction():
    assert Demo(n=np.int64(5)).n == 5 and isinstance(Demo(n=np.int64(5)).n, int)
    assert Demo(w=2.0).w == (2.0, 2.0)
    with pytest.raises(
        OptionError,
        match=r"unknown option\(s\) \['gian'\] for Demo; valid options: n, gain, mode, w",
    ):
        Demo(gian=1)
    with pytest.raises(OptionError, match=r"gain = 10 V must be in \(0, 10\) V"):
        Demo(gain=10)
    with pytest.raises(OptionError, match=r"gain = nan V must be finite"):
        Demo(gain=float("nan"))
    with pytest.raises(OptionError, match=r"n = 0 must be an integer >= 1"):
        Demo(n=0)
    with pytest.raises(OptionError, match=r"n = 2.5 must be an integer >= 1"):
        Demo(n=2.5)
    with pytest.raises(OptionError, match=r"mode = 'c' is not valid; valid: a, b"):
        Demo(mode="c")
    with pytest.raises(OptionError, match=r"w must be a number or 2 finite numbers"):
        Demo(w=[1, 2, 3])
    d = Demo()
    with pytest.raises(dataclasses.FrozenInstanceError):
        d.n = 4
    assert d.replace(n=4).n == 4
    with pytest.raises(OptionError, match="gain"):
        d.replace(gain=-1)
    assert Demo.from_mapping({"n": 2}).n == 2


def test_every_options_class_rejects_unknown_names():
    for cls in (NMPCOptions, PDOptions, SMCOptions, StudySettings):
        with pytest.raises(OptionError, match=r"unknown option\(s\) \['bogus'\]"):
            cls(bogus=1)
    with pytest.raises(ParameterError, match=r"unknown parameter\(s\) \['bogus'\] for Params"):
        Params(bogus=1)


def test_layout_names_slices():
    L = Layout([("T", 5), ("P", 1), ("r", 4)])
    assert (L.size, L.T, L.P, L.r) == (10, slice(0, 5), 5, slice(6, 10))
    v = np.arange(10.0)
    parts = L.unpack(v)
    assert parts["P"] == 5.0 and parts["r"].tolist() == [6, 7, 8, 9]
    assert L.extend([("x", 2)]).x == slice(10, 12)
    with pytest.raises(ValueError, match="reserved"):
        Layout([("size", 1)])
    with pytest.raises(AttributeError):
        L.missing  # noqa: B018


def test_status_and_result_protocol(tmp_path):
    assert Status.OPTIMAL.ok and Status.COMPLETED.ok and not Status.INFEASIBLE.ok
    assert Status.OPTIMAL == "optimal"  # a str enum: JSON and comparisons stay plain
    model = CpppmsModel()
    res = Allocator(model, "realtime").solve(model.home, np.zeros(4), [0, 60, 0, 0])
    assert isinstance(res, Result) and res.status is Status.INFEASIBLE
    assert "cable 5 at f_max 200 N" in res.summary()
    assert res.save(tmp_path / "a") == [str(tmp_path / "a" / "allocation.json")]
    from cpppms_ocp.references import make_reference

    run = simulate(model, PDController(model), make_reference("nod"), 0.05, 1e-3)
    assert run.status is Status.COMPLETED and "completed" in run.summary()
    files = run.save(tmp_path / "runs", "pd")
    assert all(f.startswith(str(tmp_path)) for f in files) and len(files) == 2
    assert set(run.alloc_status.tolist()) <= {s.value for s in Status}
