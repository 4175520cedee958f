"""Property-based (hypothesis, seeded): random bad values (NaN, inf, negative, huge,
wrong shape, wrong type) thrown at the public entry points always raise a
``CpppmsError``/``ValueError`` naming the argument; never a silent result."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cpppms_ocp import Allocator, CpppmsModel, Params, make_reference
from mpc import NMPCOptions, PDController, SMCOptions, StudySettings, simulate

MODEL = CpppmsModel()
ALLOC = Allocator(MODEL, "realtime")
PD = PDController(MODEL)
NOD = make_reference("nod")
ERRORS = (ValueError,)  # every project error for bad input is a ValueError

non_finite = st.sampled_from([math.nan, math.inf, -math.inf])
wrong_type = st.sampled_from(["abc", None, {"a": 1}, object()])


def bad_vector(n):
    """A vector of n numbers with one bad entry, or the wrong shape, or the wrong type."""
    good = st.lists(st.floats(-0.1, 0.1), min_size=n, max_size=n)
    one_bad = st.tuples(good, st.integers(0, n - 1), non_finite).map(
        lambda t: [v if i != t[1] else t[2] for i, v in enumerate(t[0])]
    )
    shape = st.integers(0, 12).filter(lambda k: k != n).map(lambda k: [0.0] * k)
    return st.one_of(one_bad, shape, wrong_type, st.just("1,2,3,4"))


def raises_naming(name, call):
    with pytest.raises(ERRORS) as info:
        call()
    assert name in str(info.value), f"{name!r} not in {info.value}"


@settings(max_examples=60, deadline=None)
@given(which=st.sampled_from(["q", "dq", "w"]), data=st.data())
def test_allocator_solve(which, data):
    value = data.draw(bad_vector(4))
    args = {"q": MODEL.home, "dq": np.zeros(4), "w": np.array(MODEL.gravity(MODEL.home).full())}
    args[which] = value
    raises_naming(which, lambda: ALLOC.solve(args["q"], args["dq"], args["w"]))


@settings(max_examples=40, deadline=None)
@given(value=bad_vector(9))
def test_controller_step(value):
    raises_naming("x", lambda: PD.step(0.0, value, NOD))


numbers_bad = st.one_of(non_finite, wrong_type, st.floats(-1e300, 0.0), st.just(0))


@settings(max_examples=40, deadline=None)
@given(name=st.sampled_from(["t_final", "dt_control", "dt_log", "substep"]), value=numbers_bad)
def test_simulate_settings(name, value):
    if value is None and name in ("t_final", "dt_log", "dt_control"):
        return  # None is the documented default (Params.t_final, Params.dt_log, 1 ms)
    raises_naming(name, lambda: simulate(MODEL, PD, NOD, **{name: value}))


@settings(max_examples=40, deadline=None)
@given(name=st.sampled_from(["period", "duration", "h1"]), value=numbers_bad)
def test_make_reference(name, value):
    raises_naming(name, lambda: make_reference("step", **{name: value}))


VECTORS = ("phi", "inertia", "smc_C1", "smc_nb", "cable_law")
SCALARS = [n for n in Params.names() if n not in VECTORS]


@settings(max_examples=80, deadline=None)
@given(name=st.sampled_from(SCALARS), value=st.one_of(non_finite, wrong_type))
def test_params_fields(name, value):
    raises_naming(name, lambda: Params(**{name: value}))


@settings(max_examples=80, deadline=None)
@given(
    cls=st.sampled_from([NMPCOptions, SMCOptions, StudySettings]),
    data=st.data(),
)
def test_options_fields(cls, data):
    numeric = [
        n
        for n in cls.names()
        if cls.__dataclass_fields__[n].metadata["kind"] in ("number", "int", "vector")
    ]
    name = data.draw(st.sampled_from(numeric))
    value = data.draw(st.one_of(non_finite, st.sampled_from(["abc", {"a": 1}, object()])))
    raises_naming(name, lambda: cls(**{name: value}))


@settings(max_examples=40, deadline=None)
@given(
    fn=st.sampled_from(["mass_matrix", "structure_matrix", "cable_lengths", "gravity"]),
    value=bad_vector(4),
)
def test_model_functions(fn, value):
    raises_naming("q", lambda: getattr(MODEL, fn)(value))
