"""The template renderer of the generated C (cpppms_ocp.templates): known answers for
every construct, and an error for every mistake (a name, a value, a directive)."""

import math

import pytest

from cpppms_ocp.templates import SHARED, TemplateError, render, render_file


def test_values_are_c_literals():
    ctx = {"n": 3, "x": 0.1, "on": True, "name": "cpppms", "v": [1.0, -math.inf, 2]}
    text = "@name@[@n@] = {@v@}; x = @x@; on = @on@; mail@@host\n"
    assert render(text, ctx) == "cpppms[3] = {1.0, -INFINITY, 2}; x = 0.1; on = 1; mail@host\n"
    # a float is its shortest round-trip literal
    assert float(render("@x@", {"x": 1 / 3})) == 1 / 3


def test_dotted_names_reach_into_mappings():
    ctx = {"row": {"theta": 10, "size": 34}}
    assert render("v + @row.theta@ of @row.size@", ctx) == "v + 10 of 34"


def test_branches_keep_the_first_true_one():
    text = "a\n@if x@\nX\n@elif not y@\nnot Y\n@else@\nelse\n@endif@\nb\n"
    assert render(text, {"x": True, "y": True}) == "a\nX\nb\n"
    assert render(text, {"x": False, "y": False}) == "a\nnot Y\nb\n"
    assert render(text, {"x": 0, "y": [1]}) == "a\nelse\nb\n"


def test_loops_bind_each_item():
    text = "@for f in fns@\nstatic double w_@f.role@[@f.n@];\n@endfor@\n"
    ctx = {"fns": [{"role": "step", "n": 4}, {"role": "plant", "n": 1}]}
    assert render(text, ctx) == "static double w_step[4];\nstatic double w_plant[1];\n"
    assert render(text, {"fns": []}) == ""


def test_include_renders_another_file_with_the_same_context(tmp_path):
    (tmp_path / "part.in").write_text("int @name@;\n")
    (tmp_path / "main.in").write_text("/* top */\n@include part.in@\n")
    assert render_file(tmp_path / "main.in", {"name": "k"}) == "/* top */\nint k;\n"
    # a bare name falls back to the shared templates
    (tmp_path / "b.in").write_text("@include buffers.c.in@\n")
    out = render_file(tmp_path / "b.in", {"functions": [{"role": "f", "n_arg": 1, "n_res": 2,
                                                        "n_iw": 1, "n_w": 3}]})  # fmt: skip
    assert "static casadi_real w_f[3];" in out and (SHARED / "buffers.c.in").exists()


@pytest.mark.parametrize(
    "text, ctx, match",
    [
        ("@missing@", {}, r"<template>:1: unknown name 'missing'"),
        ("ok\n@a.b@", {"a": {}}, r":2: unknown name 'a.b'"),
        ("@x@", {"x": float("nan")}, "not a C literal"),
        ("@x@", {"x": math.inf}, "not finite"),
        ("@x@", {"x": object()}, "is not a number"),
        ("@if x@\n", {"x": 1}, r":1: @if@ is never closed"),
        ("@endif@\n", {}, "without an open @if@"),
        ("@else@\n", {}, "without an open @if@"),
        ("@for x of y@\n@endfor@\n", {}, "expected '@for item in name@'"),
        ("@for x in y@\n@endfor@\n", {"y": 3}, "y is not a list"),
        ("@if a + b@\n@endif@\n", {}, "a condition is a name"),
        ("@include ../secret@\n", {}, "takes a file name"),
        ("@include nothing_here.in@\n", {}, "no template 'nothing_here.in'"),
    ],
)
def test_every_mistake_is_a_template_error(text, ctx, match):
    with pytest.raises(TemplateError, match=match):
        render(text, ctx)


def test_c_and_makefile_text_passes_through():
    """What C and make write (braces, ``$@``, ``#if``) is left as it is."""
    text = "#if A\nint f(void) { return x[0]; }\n#endif\n%.o: %.c\n\t$(CC) -o $@ $<\n"
    assert render(text, {}) == text
