"""Compiled CasADi Functions and fast in-place evaluation from Python.

:func:`compile_function` generates C for a ``casadi.Function`` with CasADi's code
generator, compiles it with the system C compiler into a cache keyed by the hash of
the generated source (so a Function is compiled once per machine, not once per
process), and loads it back with ``casadi.external``.

:class:`BufferedFunction` evaluates a Function in place on preallocated numpy
arrays through ``Function.buffer()``, which skips CasADi's per-call argument
conversion (about 8-25 µs per call from Python) and leaves only the evaluation.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import logging
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np

from . import interrupts
from .options import checked_keywords

__all__ = [
    "BufferedFunction",
    "cache_dir",
    "compile_function",
    "compile_sources",
    "have_compiler",
    "quiet_stdout",
]


@contextlib.contextmanager
def quiet_stdout():
    """Silence C-level writes to stdout (solver banners) inside the block."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # captured or replaced stdout
        yield
        return
    sys.stdout.flush()
    _c_flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), fd)
            yield
    finally:
        _c_flush()  # C's buffered stdout (solver banners) goes to /dev/null too
        os.dup2(saved, fd)
        os.close(saved)


def _c_flush() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - no C runtime symbols
        pass


def cache_dir() -> Path:
    """Folder of compiled Functions: ``$CPPPMS_CACHE`` or ``~/.cache/cpppms-ocp``."""
    root = os.environ.get("CPPPMS_CACHE")
    path = Path(root) if root else Path.home() / ".cache" / "cpppms-ocp"
    path.mkdir(parents=True, exist_ok=True)
    return path


#: compiled C lines per second of gcc -O2 on the generated code (measured on the
#: 2-core test machine: 139 k lines in 45 s), for the notice before a long compile
_LINES_PER_SECOND = 3000.0
#: a compile expected to take longer than this (s) is announced
_NOTICE_AFTER = 5.0
_log = logging.getLogger("cpppms_ocp.compile")


def _announce(name: str, n_lines: int) -> None:
    """Log (INFO, ``cpppms_ocp.compile``) a compile that will take a while: the CLI
    prints it as one line before the work."""
    seconds = n_lines / _LINES_PER_SECOND
    if seconds >= _NOTICE_AFTER:
        _log.info(
            "compiling %s (%d lines of C), about %.0f s, once: the cache keeps it", name,
            n_lines, seconds,
        )  # fmt: skip


def have_compiler(cc: str | None = None) -> bool:
    """True if a C compiler (``$CC``, default ``gcc``) is on the PATH.

    Parameters
    ----------
    cc : str, optional
        Compiler command (default ``$CC`` or ``gcc``).

    Returns
    -------
    bool
    """
    return shutil.which(cc or os.environ.get("CC", "gcc")) is not None


@contextlib.contextmanager
def _one_compiler(target: Path):
    """Hold an exclusive lock beside ``target`` while it is made: a second process
    that needs the same file waits for the first instead of compiling it again (its
    caller checks again whether the file exists). Interruptible by Ctrl-C."""
    lock = target.parent / f".{target.name}.lock"
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


@checked_keywords
def compile_function(
    function: ca.Function,
    *,
    flags: tuple[str, ...] = ("-O2",),
    cc: str | None = None,
    patch: Callable[[str], str] | None = None,
    link: tuple[str, ...] = (),
    load: bool = True,
    with_jacobian: bool = False,
    extra: tuple[ca.Function, ...] | list[ca.Function] = (),
) -> ca.Function | Path:
    """Compile ``function`` to a shared library (cached) and load it.

    Parameters
    ----------
    function : casadi.Function
        Any code-generable Function.
    flags : tuple of str
        Compiler optimisation flags.
    cc : str, optional
        C compiler; ``$CC`` or ``gcc`` by default.
    patch : callable, optional
        Applied to the generated C source before compiling (part of the cache key).
    link : tuple of str
        Extra compiler arguments after the source: include folders and libraries.
    load : bool
        Return the loaded Function (default) or the path of the library.
    with_jacobian : bool
        Also compile its Jacobian (``jac_<name>``, CasADi's convention): the loaded
        Function's derivatives are then compiled too.
    extra : sequence of casadi.Function
        More Functions in the same library, under their own names (e.g. the
        ``nlp_*`` functions ``casadi.nlpsol`` reads from a library).

    Returns
    -------
    casadi.Function
        The compiled Function (same name, inputs and outputs).
    """
    cc = cc or os.environ.get("CC", "gcc")
    if not have_compiler(cc):
        raise RuntimeError(f"no C compiler {cc!r} on the PATH; install gcc or set CC")
    name = function.name()
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cg.add(function)
        if with_jacobian:
            cg.add(function.jacobian())
        for f in extra:
            cg.add(f)
        src_path = Path(cg.generate(tmp + os.sep))
        source = src_path.read_bytes()
    if patch is not None:
        source = patch(source.decode()).encode()
    key = hashlib.sha256(source + " ".join((cc, *flags, *link)).encode() + ca.__version__.encode())
    lib = cache_dir() / f"{name}_{key.hexdigest()[:16]}.so"
    if not lib.exists():
        with _one_compiler(lib):
            if not lib.exists():
                _compile_function_source(name, source, lib, cc, flags, link)
    return ca.external(name, str(lib)) if load else lib


def _compile_function_source(name, source, lib, cc, flags, link) -> None:
    """:func:`compile_function`'s compile of ``source`` into ``lib`` (atomic)."""
    _announce(name, source.count(b"\n"))
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        src = Path(tmp) / f"{name}.c"
        src.write_bytes(source)
        out = Path(tmp) / lib.name
        proc = subprocess.run(
            [cc, *flags, "-shared", "-fPIC", str(src), "-o", str(out), *link, "-lm"],
            capture_output=True,
            text=True,
        )
        if proc.returncode != 0:
            raise RuntimeError(f"compiling {name} failed:\n{proc.stderr}")
        os.replace(out, lib)  # atomic: concurrent processes never load a partial file


_INCLUDE = re.compile(r'^#include "([^"]+)"', re.MULTILINE)


@checked_keywords
def compile_sources(
    name: str,
    sources: dict[str, str],
    *,
    flags: tuple[str, ...] = ("-O2",),
    cc: str | None = None,
    link: tuple[str, ...] = (),
) -> Path:
    """Compile C sources (file name to text; the ``.c`` files are compiled, the
    others are headers beside them) into one shared library.

    Each object is cached by the hash of its source, the local headers it includes,
    the compiler, its flags, the CasADi version and (for a source that includes a
    header from outside ``sources``) the include folders, so a large generated file that
    does not change is compiled once however the others change; the library is
    cached by the hash of its objects and the link arguments.

    Parameters
    ----------
    name : str
        Stem of the library's file name.
    sources : dict of str to str
        The files.
    flags : tuple of str
        Compiler optimisation flags.
    cc : str, optional
        C compiler; ``$CC`` or ``gcc`` by default.
    link : tuple of str
        Extra compiler arguments after the sources: include folders and libraries.

    Returns
    -------
    Path
        The library.
    """
    cc = cc or os.environ.get("CC", "gcc")
    if not have_compiler(cc):
        raise RuntimeError(f"no C compiler {cc!r} on the PATH; install gcc or set CC")
    includes = [a for a in link if a.startswith("-I")]
    tag = " ".join((cc, *flags, *includes)).encode() + ca.__version__.encode()
    bare = " ".join((cc, *flags)).encode() + ca.__version__.encode()
    objects = []
    obj_dir = cache_dir() / "objects"
    obj_dir.mkdir(exist_ok=True)
    for fname in sorted(f for f in sources if f.endswith(".c")):
        # the include folders matter only to a source with a header from outside
        external = any(h not in sources for h in _INCLUDE.findall(sources[fname]))
        digest = hashlib.sha256((tag if external else bare) + b"\0" + sources[fname].encode())
        for header in sorted(set(_INCLUDE.findall(sources[fname]))):
            if header in sources:
                digest.update(header.encode() + b"\0" + sources[header].encode())
        obj = obj_dir / f"{Path(fname).stem}_{digest.hexdigest()[:16]}.o"
        if not obj.exists():
            with _one_compiler(obj):
                if not obj.exists():
                    _compile_object(name, fname, sources, obj, cc, flags, includes)
        objects.append(obj)
    key = hashlib.sha256(" ".join([*(o.name for o in objects), *link]).encode())
    lib = cache_dir() / f"{name}_{key.hexdigest()[:16]}.so"
    if not lib.exists():
        with _one_compiler(lib):
            if not lib.exists():
                with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
                    out = Path(tmp) / lib.name
                    cmd = [cc, *flags, "-shared", *map(str, objects), "-o", str(out), *link,
                           "-lm"]  # fmt: skip
                    proc = subprocess.run(cmd, capture_output=True, text=True)
                    if proc.returncode != 0:
                        raise RuntimeError(f"linking {name} failed:\n{proc.stderr}")
                    os.replace(out, lib)
    return lib


def _compile_object(name, fname, sources, obj, cc, flags, includes) -> None:
    """:func:`compile_sources`' compile of ``fname`` into ``obj`` (atomic: concurrent
    processes never see a partial file)."""
    _announce(f"{name} ({fname})", sources[fname].count("\n"))
    obj_dir = obj.parent
    with tempfile.TemporaryDirectory(dir=obj_dir) as tmp:
        for other, text in sources.items():
            (Path(tmp) / other).write_text(text)
        out = Path(tmp) / obj.name
        cmd = [cc, *flags, "-fPIC", f"-I{tmp}", *includes, "-c", str(Path(tmp) / fname)]
        proc = subprocess.run([*cmd, "-o", str(out)], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling {fname} of {name} failed:\n{proc.stderr}")
        os.replace(out, obj)


class BufferedFunction:
    """In-place evaluation of a Function with dense vector inputs and outputs.

    Parameters
    ----------
    function : casadi.Function
        The arrays hold the nonzeros of each input and output (for dense column
        vectors, the vectors themselves).
    via_call : bool
        Evaluate through an ordinary call instead of ``Function.buffer()``, with the
        same arrays. Needed for CasADi's HPIPM interface (CasADi 3.8.2): evaluated
        through a buffer, it returns the first call's solution on every later call
        (``tests/test_allocation.py::test_each_qp_backend`` checks a sequence).

    Examples
    --------
    >>> fast = BufferedFunction(f)          # doctest: +SKIP
    >>> out0, out1 = fast(q, w)             # numpy arrays, copies of the outputs
    """

    @checked_keywords
    def __init__(self, function: ca.Function, *, via_call: bool = False):
        self.function = function
        self.inputs = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self.outputs = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        if via_call:
            self._buffer = None
            self._eval = self._call
            return
        self._buffer, self._eval = function.buffer()
        for i, a in enumerate(self.inputs):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(r))

    def __call__(self, *args) -> list[np.ndarray]:
        for dst, src in zip(self.inputs, args):
            dst[:] = src
        try:
            self._eval()
        except Exception:
            interrupts.check()  # a Ctrl-C that came out as another error
            raise
        interrupts.check()  # a Ctrl-C the evaluation (a solver inside) swallowed
        return [r.copy() for r in self.outputs]

    def _call(self) -> None:
        f = self.function
        args = [ca.DM(f.sparsity_in(i), a) for i, a in enumerate(self.inputs)]
        for dst, res in zip(self.outputs, f.call(args)):
            dst[:] = res.nonzeros()

    def stats(self) -> dict:
        """Statistics of the last evaluation (solvers: status, iterations, ...)."""
        return self.function.stats() if self._buffer is None else self._buffer.stats()
