"""The dependency rule, enforced by scanning the imports (ast): ``cpppms_ocp``
imports no other package of ours except in its CLI module (the one composition
root), ``analysis`` never imports ``mpc``, and no module imports form a cycle."""

import ast
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("cpppms_ocp", "mpc", "analysis")
#: the one module allowed to import every package: the CLI composes them
COMPOSITION_ROOTS = {"cpppms_ocp.cli"}
FORBIDDEN = {"cpppms_ocp": {"mpc", "analysis"}, "analysis": {"mpc"}, "mpc": set()}


def module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, pathlib.Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def imports_of(name: str, path: pathlib.Path, known: set[str]) -> set[str]:
    """Our modules that ``name`` imports (at any depth of the file, lazy ones too)."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = base[: len(base) - node.level + 1]
                mod = ".".join(anchor + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


GRAPH = {n: imports_of(n, p, set(modules())) for n, p in modules().items()}


def test_the_scan_sees_every_package():
    assert {n.split(".")[0] for n in GRAPH} == set(PACKAGES)
    assert "cpppms_ocp.allocation.allocator" in GRAPH and "mpc.nmpc.controller" in GRAPH
    # a known edge is found (so an empty graph cannot pass)
    assert "cpppms_ocp.model" in GRAPH["cpppms_ocp.allocation.problem"]


@pytest.mark.parametrize("name", sorted(GRAPH))
def test_no_forbidden_edge(name):
    if name in COMPOSITION_ROOTS:
        return
    top = name.split(".")[0]
    bad = sorted(t for t in GRAPH[name] if t.split(".")[0] in FORBIDDEN[top])
    assert not bad, f"{name} imports {bad}: against the dependency rule"


def test_no_import_cycle():
    """Depth-first search over module edges; package ``__init__`` re-exports count."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(GRAPH[n]):
            # a package's __init__ importing its own submodules is not a cycle edge
            if m.startswith(n + "."):
                continue
            if state.get(m) == 1:
                cycle = stack[stack.index(m) :] + [m]
                if not all(c.startswith(m + ".") or c == m for c in cycle[1:-1]):
                    pytest.fail("import cycle: " + " -> ".join(cycle))
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(GRAPH):
        if n not in state:
            visit(n)


def test_the_scan_finds_a_forbidden_edge(tmp_path):
    """The checker itself: a module of the core that imports mpc is flagged."""
    fake = tmp_path / "bad.py"
    fake.write_text("from mpc.controllers import PDController\n")
    found = imports_of("cpppms_ocp.bad", fake, set(GRAPH))
    assert "mpc.controllers" in found


# ------------------------------------------------------------------ C text, analysis
#: a line of C in a Python string: a preprocessor line, a statement, a brace, a comment
C_LINE = re.compile(
    r"^\s*(#\s*(include|define|ifn?def|if|endif|else)\b|.*;\s*(/\*.*\*/)?\s*$|.*\{\s*$|\}|/\*|\*/)"
)
#: words of the controllers' and the plant's C (they belong in mpc)
CONTROLLER_WORDS = ("theta", "cmd", "ekf", "nmpc", "plant", "winch", "controller", "rti", "smc")


def c_text_lines(source: str) -> list[str]:
    """The lines of C in the string constants of a module (docstrings aside)."""
    tree = ast.parse(source)
    docs = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            first = body[0] if body else None
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docs.add(id(first.value))
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            lines += [line for line in node.value.splitlines() if C_LINE.match(line)]
    return lines


@pytest.mark.parametrize("name", sorted(GRAPH))
def test_no_module_holds_more_than_40_lines_of_c(name):
    """C lives in template files (``*/templates/*.in``), not in Python strings."""
    lines = c_text_lines(modules()[name].read_text())
    assert len(lines) <= 40, f"{name} holds {len(lines)} lines of C text, e.g. {lines[:3]}"


def test_the_c_text_check_can_fail():
    body = "\\n".join(f"  x[{i}] = {i};" for i in range(41))
    module = f'"""doc"""\nX = "int f(void) {{\\n{body}\\n}}"\n'
    assert len(c_text_lines(module)) > 40
    assert c_text_lines('"""int f(void) { return 0; }"""\n') == []  # a docstring is prose


def test_the_core_holds_no_controller_specific_c():
    """cpppms_ocp's templates and C strings are generic (CSV, timing, buffers, make,
    the allocation NLP): the controllers', the EKF's and the plant's C is in mpc."""
    core = ROOT / "cpppms_ocp"
    texts = {p: p.read_text() for p in core.rglob("templates/*")}
    texts.update({p: "\n".join(c_text_lines(p.read_text())) for p in core.rglob("*.py")})
    assert len(texts) > 10
    for path, text in texts.items():
        found = [w for w in CONTROLLER_WORDS if re.search(rf"\b{w}\b", text, re.I)]
        assert not found, f"{path.relative_to(ROOT)} mentions {found}: controller-specific C"
    assert re.search(r"\btheta\b", (ROOT / "mpc/templates/plant.c.in").read_text())  # can fail


def test_analysis_depends_on_no_mpc_type_by_name():
    """analysis draws run records (cpppms_ocp.results.RunRecord), not mpc's types."""
    import mpc

    types = [n for n in mpc.__all__ if n[0].isupper()]
    assert "SimulationResult" in types
    for path in sorted((ROOT / "analysis").rglob("*.py")):
        text = path.read_text()
        named = [n for n in types if re.search(rf"\b{n}\b", text)]
        assert not named and not re.search(r"\bmpc\.", text), (path.name, named)


def test_simulate_probes_no_controller_or_estimator():
    """The simulator uses the protocols (mpc.protocols.Controller,
    mpc.estimation.Estimator): no hasattr, no getattr on anything but itself."""
    text = (ROOT / "mpc" / "simulate.py").read_text()
    assert "hasattr(" not in text
    assert not re.findall(r"getattr\((?!self\b)", text), re.findall(r"getattr\(\w+", text)
