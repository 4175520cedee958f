"""The docs run: every ```python block of README.md and docs/*.md is executed, and
every shell command they quote names a command, script or file that exists (cpppms
subcommands are parsed with the CLI's own parser)."""

import os
import pathlib
import re
import shlex

import pytest

from cpppms_ocp.cli import build_parser

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
COMMAND_WORDS = ("cpppms", "python", "make", "pip", "./", ".venv")


def python_blocks():
    for doc in DOCS:
        for i, m in enumerate(FENCE.finditer(doc.read_text())):
            if m.group(1) == "python":
                yield pytest.param(m.group(2), id=f"{doc.name}-{i}")


def shell_commands():
    """(doc, command) for every quoted command: indented lines and shell fences."""
    for doc in DOCS:
        text = doc.read_text()
        lines = []
        for m in FENCE.finditer(text):
            if m.group(1) in ("sh", "bash", "console", "shell"):
                lines += m.group(2).splitlines()
        text = FENCE.sub("", text)
        lines += [ln[4:] for ln in text.splitlines() if ln.startswith("    ")]
        for ln in lines:
            ln = ln.strip().removeprefix("$ ").strip()
            if ln.startswith(COMMAND_WORDS):
                for cmd in ln.split("&&"):
                    yield pytest.param(doc.name, cmd.strip(), id=f"{doc.name}: {cmd.strip()}")


@pytest.mark.parametrize("code", list(python_blocks()))
def test_python_block_runs(code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "<doc block>", "exec"), {"__name__": "__doc_block__"})


def test_the_docs_have_python_blocks():
    assert len(list(python_blocks())) >= 2


@pytest.mark.parametrize(("doc", "cmd"), list(shell_commands()))
def test_shell_command_exists(doc, cmd):
    words = shlex.split(re.sub(r"\[[^\]]*\]", "", cmd))  # drop [optional] parts
    head = words[0]
    if head == "cpppms":
        try:
            build_parser().parse_args(words[1:])
        except SystemExit as exc:
            pytest.fail(f"{doc}: `{cmd}` is not a valid cpppms command (exit {exc.code})")
    elif head.endswith("python"):
        if words[1] == "-m":
            assert words[2] in ("pip", "pytest"), cmd
        else:
            assert (ROOT / words[1]).exists(), f"{doc}: {words[1]} does not exist"
    elif head == "make":
        assert words[1] == "-C", cmd
    elif head.startswith("./"):
        assert head.startswith(("./build/", "./demo", "./harness", "./bench", "./ekf_harness")), cmd
    elif head == "pip":
        assert words[1] == "install", cmd
    else:
        pytest.fail(f"{doc}: unknown command {head!r}")


def test_docs_cite_only_the_repository():
    for doc in DOCS:
        text = doc.read_text()
        assert "shared/spec" not in text, doc.name
        for link in re.findall(r"\]\(([^)#]+)", text):
            if "://" not in link:
                assert (doc.parent / link).exists() or os.path.exists(ROOT / link), link
