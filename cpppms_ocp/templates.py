"""C from template files: a small renderer for the ``*.in`` files of the packages.

The generated C of every exported package is written as C in template files beside
the Python that fills them (``cpppms_ocp/templates/``, ``mpc/templates/``,
``mpc/nmpc/templates/``, ``mpc/estimation/templates/``), in the ``@name@`` style
of CMake's ``configure_file`` and autoconf (``@`` is not a C token), with line
directives for the few places the C differs by option:

``@name@``, ``@name.field@``
    The value of ``name`` in the context (a key of a mapping, then of a nested
    mapping): a string as it is, an integer, a float as its shortest round-trip
    literal (``repr``), a bool as ``1``/``0``, a list of numbers as a comma-separated
    list of C literals (``INFINITY`` for an infinite value), for initialisers
    ``{@values@}``. An unknown name, a non-finite float, or any other type raises
    :class:`TemplateError` naming the file and the line.
``@@``
    A literal ``@``.
``@if name@`` / ``@elif name@`` / ``@else@`` / ``@endif@``, on their own line
    Keep the lines of the first true branch (``not name`` negates; a value is true
    as Python's ``bool``).
``@for item in name@`` / ``@endfor@``, on their own line
    Repeat the lines for each entry of the list ``name`` with ``item`` bound to it.
``@include file@``, on its own line
    The lines of another template, rendered with the same context: a bare name is
    looked up beside the including file, then in ``cpppms_ocp/templates/``; a path
    with ``/`` is relative to the folder of the packages
    (``mpc/estimation/templates/ekf_bench.c.in``).

A directive line disappears from the output with its newline. The context is plain
data (strings, numbers, booleans, lists and dicts of them): each package saves the
context of every file it rendered beside it (``template_context.json``), so a
package can be rendered again from it (:func:`render_saved`).
"""

from __future__ import annotations

import json
import math
import numbers
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .errors import CpppmsError
from .options import checked_keywords

__all__ = [
    "CONTEXT_FILE",
    "TemplateError",
    "render",
    "render_file",
    "render_saved",
    "template_path",
]

#: the file of a package that holds the context of every file rendered into it
CONTEXT_FILE = "template_context.json"

#: the shared templates and static C files
SHARED = Path(__file__).resolve().parent / "templates"
#: the folder the packages (cpppms_ocp, mpc, analysis) are in
ROOT = Path(__file__).resolve().parent.parent

_NAME = r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*"
_VALUE = re.compile(rf"@@|@({_NAME})@")
_DIRECTIVE = re.compile(r"^[ \t]*@(if|elif|else|endif|for|endfor|include)\b([^@]*)@[ \t]*$")
_FOR = re.compile(rf"^\s*([A-Za-z_][A-Za-z0-9_]*)\s+in\s+({_NAME})\s*$")
_COND = re.compile(rf"^\s*(not\s+)?({_NAME})\s*$")


class TemplateError(CpppmsError, ValueError):
    """A template cannot be rendered: unknown name, bad value or bad directive."""


def template_path(package_dir: str | Path, name: str) -> Path:
    """The template ``name`` in ``package_dir/templates`` (or the shared ones).

    Parameters
    ----------
    package_dir : path-like
        A package's folder (``Path(__file__).parent`` of its module).
    name : str
        File name in its ``templates/`` folder.

    Returns
    -------
    Path
    """
    for folder in (Path(package_dir) / "templates", SHARED):
        path = folder / name
        if path.is_file():
            return path
    raise TemplateError(f"no template {name!r} in {Path(package_dir) / 'templates'} or {SHARED}")


def _lookup(context: Mapping[str, Any], name: str, where: str) -> Any:
    value: Any = context
    for part in name.split("."):
        if isinstance(value, Mapping) and part in value:
            value = value[part]
        else:
            raise TemplateError(f"{where}: unknown name {name!r}")
    return value


def _literal(v: Any, name: str, where: str) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, numbers.Integral):
        return str(int(v))
    if isinstance(v, numbers.Real):
        v = float(v)
        if math.isinf(v):
            return "INFINITY" if v > 0 else "-INFINITY"
        if math.isnan(v):
            raise TemplateError(f"{where}: {name} = nan is not a C literal")
        return repr(v)
    raise TemplateError(f"{where}: {name} = {v!r} is not a number")


def _text(value: Any, name: str, where: str) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)):
        return ", ".join(_literal(v, name, where) for v in value)
    if isinstance(value, numbers.Real) and math.isinf(float(value)):
        raise TemplateError(f"{where}: {name} = {value!r} is not finite (use a list for bounds)")
    return _literal(value, name, where)


def _substitute(line: str, context: Mapping[str, Any], where: str) -> str:
    def one(m: re.Match) -> str:
        if m.group(0) == "@@":
            return "@"
        return _text(_lookup(context, m.group(1), where), m.group(1), where)

    return _VALUE.sub(one, line)


def _truth(expr: str, context: Mapping[str, Any], where: str) -> bool:
    m = _COND.match(expr)
    if not m:
        raise TemplateError(f"{where}: a condition is a name or 'not name', got {expr.strip()!r}")
    value = bool(_lookup(context, m.group(2), where))
    return not value if m.group(1) else value


def _parse(lines: list[str], source: str) -> list:
    """Lines into a tree: text lines (str), ("if", [(cond, body)], else_body),
    ("for", var, name, body), ("include", file)."""
    stack: list[tuple[str, Any, list, int]] = []
    root: list = []
    current = root
    for no, line in enumerate(lines, 1):
        m = _DIRECTIVE.match(line.rstrip("\n"))
        if not m:
            current.append((no, line))
            continue
        kind, arg = m.group(1), m.group(2).strip()
        where = f"{source}:{no}"
        if kind == "if":
            node = ["if", [(arg, [], where)], None]
            current.append(node)
            stack.append(("if", node, current, no))
            current = node[1][0][1]
        elif kind in ("elif", "else"):
            if not stack or stack[-1][0] != "if" or stack[-1][1][2] is not None:
                raise TemplateError(f"{where}: @{kind}@ without an open @if@")
            node = stack[-1][1]
            if kind == "elif":
                node[1].append((arg, [], where))
                current = node[1][-1][1]
            else:
                node[2] = []
                current = node[2]
        elif kind == "endif":
            if not stack or stack[-1][0] != "if":
                raise TemplateError(f"{where}: @endif@ without an open @if@")
            current = stack.pop()[2]
        elif kind == "for":
            fm = _FOR.match(arg)
            if not fm:
                raise TemplateError(f"{where}: expected '@for item in name@', got {arg!r}")
            node = ["for", fm.group(1), fm.group(2), [], where]
            current.append(node)
            stack.append(("for", node, current, no))
            current = node[3]
        elif kind == "endfor":
            if not stack or stack[-1][0] != "for":
                raise TemplateError(f"{where}: @endfor@ without an open @for@")
            current = stack.pop()[2]
        else:  # include
            if not re.fullmatch(r"[\w\-]+(?:/[\w\-]+)*\.[\w.]+", arg) or ".." in arg:
                raise TemplateError(f"{where}: @include@ takes a file name, got {arg!r}")
            current.append(["include", arg, where])
    if stack:
        kind, _, _, no = stack[-1]
        raise TemplateError(f"{source}:{no}: @{kind}@ is never closed")
    return root


def _emit(tree: list, context: Mapping[str, Any], source: str, folder: Path, out: list, depth: int):
    for node in tree:
        if isinstance(node, tuple):
            no, line = node
            out.append(_substitute(line, context, f"{source}:{no}"))
        elif node[0] == "if":
            for cond, body, where in node[1]:
                if _truth(cond, context, where):
                    _emit(body, context, source, folder, out, depth)
                    break
            else:
                if node[2] is not None:
                    _emit(node[2], context, source, folder, out, depth)
        elif node[0] == "for":
            _, var, name, body, where = node
            items = _lookup(context, name, where)
            if not isinstance(items, Sequence) or isinstance(items, str):
                raise TemplateError(f"{where}: {name} is not a list")
            for item in items:
                _emit(body, {**context, var: item}, source, folder, out, depth)
        else:  # include
            _, fname, where = node
            if depth > 8:
                raise TemplateError(f"{where}: @include@ nested too deep")
            if "/" in fname:
                path = ROOT / fname
            else:
                path = folder / fname if (folder / fname).is_file() else SHARED / fname
            if not path.is_file():
                raise TemplateError(f"{where}: no template {fname!r} to include")
            text = path.read_text()
            sub = _parse(text.splitlines(keepends=True), path.name)
            _emit(sub, context, path.name, path.parent, out, depth + 1)


@checked_keywords
def render(text: str, context: Mapping[str, Any], *, source: str = "<template>",
           folder: str | Path | None = None) -> str:  # fmt: skip
    """Render template ``text`` with ``context`` (module docstring).

    Parameters
    ----------
    text : str
        The template.
    context : mapping
        Names to values (plain data).
    source : str
        The template's name, for error messages.
    folder : path-like, optional
        Where ``@include@`` looks first (then the shared templates).

    Returns
    -------
    str

    Examples
    --------
    >>> render("static const double lb[@n@] = {@lb@};\\n", {"n": 2, "lb": [0.5, float("-inf")]})
    'static const double lb[2] = {0.5, -INFINITY};\\n'
    """
    out: list[str] = []
    tree = _parse(text.splitlines(keepends=True), source)
    _emit(tree, context, source, Path(folder) if folder else SHARED, out, 0)
    return "".join(out)


def render_file(path: str | Path, context: Mapping[str, Any]) -> str:
    """Render the template file ``path`` with ``context``.

    Parameters
    ----------
    path : path-like
        The template (``@include@`` looks beside it first).
    context : mapping
        Names to values.

    Returns
    -------
    str
    """
    path = Path(path)
    return render(path.read_text(), context, source=path.name, folder=path.parent)


def render_saved(folder: str | Path) -> dict[str, str]:
    """Render every file of a generated package again from the context it saved
    (``template_context.json``), with this installation's templates.

    Parameters
    ----------
    folder : path-like
        The package's folder.

    Returns
    -------
    dict
        File name to its text (equal to the package's file when the templates and
        the context are those it was generated with).
    """
    saved = json.loads((Path(folder) / CONTEXT_FILE).read_text())
    out = {}
    for fname, entry in saved["files"].items():
        out[fname] = render_file(ROOT / entry["template"], entry["context"])
    return out
