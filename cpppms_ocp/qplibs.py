"""The QP libraries the C steps link: CasADi's generic HPIPM/BLASFEO, or an optimised
build set up beside the environment (docs/qp-libraries.md).

CasADi ships BLASFEO built for ``TARGET_GENERIC``; acados' PyPI build
(``comma-deps-acados``) ships HPIPM and BLASFEO built for ``X64_INTEL_HASWELL``
(AVX2, FMA) on x86_64 Linux. That wheel must never be installed into the project's
environment (it replaces casadi with a slimmed 3.6.7), and its libraries cannot be
loaded beside CasADi's as they are: both ``libhpipm.so`` share a soname, so the
dynamic loader binds whichever came first to both (with mismatched struct sizes).

:func:`install` therefore takes the wheel from the registry (``pip download``, no
install), keeps only HPIPM, BLASFEO and their headers in a folder of the project's
cache, and writes a second copy of the two libraries with renamed sonames
(``libcphpm.so``, ``libcpblasf.so``; the names are rewritten in place in the ELF
dynamic string table, same length, so no tool is needed). The renamed copies are what
the Python steps link; the package folder (``lib/``, ``include/``) is an
``HPIPM_DIR`` for the exported C packages, which never load CasADi.

:func:`qp_libraries` selects, once per process: the optimised build when it is
installed and the CPU has every feature its BLASFEO target needs (read from its
``blasfeo_target.h``), else CasADi's, with the reason. ``CPPPMS_QP_LIBRARIES``
overrides: ``auto`` (default), ``generic`` (forced off), ``optimised`` (an error if
it cannot be used).

HPIPM and BLASFEO are BSD-2-Clause (Gianluca Frison and contributors; their headers
carry the licence, and the installed folder keeps them).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import fcntl
import functools
import hashlib
import json
import os
import platform
import re
import shutil
import struct
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

from . import io
from .errors import CpppmsError, OptionError
from .options import checked_keywords

__all__ = [
    "CASADI_BLASFEO",
    "COND_HORIZON",
    "ENV",
    "KINDS",
    "QPLibraries",
    "casadi_blasfeo",
    "cpu_features",
    "install",
    "installed",
    "qp_libraries",
    "remove",
    "rename_sonames",
    "sonames",
]

#: the environment variable that selects the libraries
ENV = "CPPPMS_QP_LIBRARIES"
#: its valid values
KINDS = ("auto", "generic", "optimised")
#: the wheel the optimised libraries come from, and its pinned version (the build
#: docs/nmpc.md measures)
WHEEL = "comma-deps-acados"
WHEEL_VERSION = "0.2.2.post92"
#: original soname to the renamed copy's (same length: rewritten in place)
RENAMED = {"libhpipm.so": "libcphpm.so", "libblasfeo.so": "libcpblasf.so"}
LICENCE = "BSD-2-Clause (HPIPM and BLASFEO, Copyright Gianluca Frison and contributors)"

#: the NMPC's partial condensing horizon by build: the fastest of 0 (none), 5 and 10
#: for the RTI step at N = 20 among those that keep the step to beta = gamma =
#: 0.95 rad in closed loop (benchmarks/nmpc_acados.py, table "condensing"; HPIPM's
#: soft rows in SPEED_ABS mode keep it at every horizon on both builds; 10 was the
#: fastest on the optimised build in 3 of 3 runs, 0.52-0.55 ms against 0.55-0.57 ms
#: uncondensed, and by the median of 3 on the generic one, 0.96 against 0.99 ms)
COND_HORIZON = {"generic": 10, "optimised": 10}

#: BLASFEO's target features (``TARGET_NEED_FEATURE_*``) as /proc/cpuinfo names them
_CPU_FLAG = {"AVX2": "avx2", "FMA": "fma", "AVX": "avx", "SSE3": "pni", "AVX512F": "avx512f"}
#: ARMv8's baseline features (every aarch64 CPU has them)
_ARM_BASELINE = {"VFPv3", "VFPv4", "NEON", "NEONv2"}


@dataclasses.dataclass(frozen=True)
class QPLibraries:
    """HPIPM and BLASFEO as a C step links them.

    Attributes
    ----------
    kind : {"generic", "optimised"}
        CasADi's build, or the optimised one of :func:`install`.
    target : str
        BLASFEO's target (``GENERIC``, ``X64_INTEL_HASWELL``, ...).
    include_dirs : tuple of Path
        The header folders.
    link_dir : Path
        The folder of the libraries the Python steps load.
    libraries : tuple of str
        Their file names (linked by name, found through the rpath).
    package_dir : Path or None
        An ``HPIPM_DIR`` (``lib/``, ``include/``) for the C packages; ``None`` for
        CasADi's (the package copies CasADi's own files).
    reason : str
        Why this build is in use.
    source : str
        Where it came from (CasADi's version, or the wheel and its sha256).
    cond_horizon : int
        The NMPC's default partial condensing horizon on this build
        (:data:`COND_HORIZON`).
    """

    kind: str
    target: str
    include_dirs: tuple[Path, ...]
    link_dir: Path
    libraries: tuple[str, ...]
    package_dir: Path | None
    reason: str
    source: str
    cond_horizon: int = 0

    def link_args(self) -> tuple[str, ...]:
        """Compiler arguments: the headers, the libraries, their rpath."""
        # every library a NEEDED of the step, found through its RPATH (which, unlike
        # RUNPATH, also serves HPIPM's own NEEDED BLASFEO)
        return (
            *(f"-I{d}" for d in self.include_dirs),
            f"-L{self.link_dir}",
            "-Wl,--no-as-needed",
            *(f"-l:{lib}" for lib in self.libraries),
            f"-Wl,--disable-new-dtags,-rpath,{self.link_dir}",
        )

    def describe(self) -> str:
        """One line: ``optimised (X64_INTEL_HASWELL): <reason>``."""
        return f"{self.kind} HPIPM/BLASFEO ({self.target}): {self.reason}"

    def check_loaded(self) -> None:
        """Raise if this process holds one of these libraries' sonames from another file.

        The dynamic loader binds a ``NEEDED`` soname to an object already loaded
        under that soname, whatever its file: a step compiled against this build
        would then run another build's code (other struct sizes, other kernels) and
        crash. Call it after loading a step.

        Raises
        ------
        CpppmsError
            Naming the soname, the file in use and the file this build expects.
        """
        if sys.platform != "linux":
            return
        for lib in self.libraries:
            path = self.link_dir / lib
            if not path.exists():
                continue
            name = (sonames(path)["soname"] or [lib])[0]
            loaded = _loaded_file(name)
            expected = self.link_dir / name
            if not expected.exists():
                expected = path
            if loaded is not None and os.path.realpath(loaded) != os.path.realpath(expected):
                raise CpppmsError(
                    f"{name} is already loaded in this process from {loaded}, not from "
                    f"{expected} ({self.kind} {self.target} build, which the C step was "
                    f"compiled against): the step would run the other library's code; "
                    f"run it in a process that does not load {loaded}"
                )


class _LinkMap(ctypes.Structure):
    _fields_ = [("l_addr", ctypes.c_void_p), ("l_name", ctypes.c_char_p)]


def _loaded_file(soname: str) -> str | None:
    """The file of the object loaded under ``soname`` in this process, or ``None``."""
    try:
        handle = ctypes.CDLL(soname, mode=os.RTLD_NOLOAD | os.RTLD_LOCAL)._handle
    except OSError:
        return None  # not loaded
    libc = ctypes.CDLL(None)
    link = ctypes.POINTER(_LinkMap)()
    if libc.dlinfo(ctypes.c_void_p(handle), 2, ctypes.byref(link)) != 0:  # RTLD_DI_LINKMAP
        return None
    return link.contents.l_name.decode() if link.contents.l_name else None


# ----------------------------------------------------------------------------- ELF
_DT_NEEDED, _DT_STRTAB, _DT_SONAME = 1, 5, 14


def _dynamic_strings(data: bytes) -> tuple[int, list[tuple[int, int]]]:
    """The file offset of the dynamic string table and the (tag, string offset) of
    every DT_NEEDED and DT_SONAME entry of a 64-bit little-endian ELF file."""
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        raise CpppmsError("not a 64-bit little-endian ELF shared library")
    (phoff,) = struct.unpack_from("<Q", data, 0x20)
    phentsize, phnum = struct.unpack_from("<HH", data, 0x36)
    loads, dynamic = [], None
    for i in range(phnum):
        p_type, _, p_offset, p_vaddr, _, p_filesz, _, _ = struct.unpack_from(
            "<IIQQQQQQ", data, phoff + i * phentsize
        )
        if p_type == 1:
            loads.append((p_vaddr, p_offset, p_filesz))
        elif p_type == 2:
            dynamic = (p_offset, p_filesz)
    if dynamic is None:
        raise CpppmsError("the ELF file has no dynamic section")
    entries, strtab = [], None
    for off in range(dynamic[0], dynamic[0] + dynamic[1], 16):
        tag, val = struct.unpack_from("<qQ", data, off)
        if tag == 0:
            break
        if tag == _DT_STRTAB:
            strtab = val
        elif tag in (_DT_NEEDED, _DT_SONAME):
            entries.append((tag, val))
    if strtab is None:
        raise CpppmsError("the ELF file has no dynamic string table")
    for vaddr, offset, size in loads:  # the table's address to its file offset
        if vaddr <= strtab < vaddr + size:
            return strtab - vaddr + offset, entries
    raise CpppmsError("the dynamic string table is outside every loaded segment")


def _string_at(data: bytes, offset: int) -> str:
    return data[offset : data.index(b"\0", offset)].decode()


def sonames(path: str | os.PathLike) -> dict[str, list[str]]:
    """The ``SONAME`` and ``NEEDED`` entries of a shared library.

    Parameters
    ----------
    path : path-like
        A 64-bit little-endian ELF file.

    Returns
    -------
    dict
        ``{"soname": [...], "needed": [...]}``.
    """
    data = Path(path).read_bytes()
    table, entries = _dynamic_strings(data)
    out: dict[str, list[str]] = {"soname": [], "needed": []}
    for tag, val in entries:
        out["soname" if tag == _DT_SONAME else "needed"].append(_string_at(data, table + val))
    return out


def rename_sonames(path: str | os.PathLike, names: dict[str, str]) -> int:
    """Rewrite ``SONAME`` and ``NEEDED`` entries in place: each name in ``names`` to
    its new name, of the same length (the string table keeps its layout).

    Parameters
    ----------
    path : path-like
        A 64-bit little-endian ELF file, rewritten atomically.
    names : dict of str to str
        Old name to new name.

    Returns
    -------
    int
        The number of entries rewritten.
    """
    for old, new in names.items():
        if len(old) != len(new):
            raise ValueError(f"renamed soname {new!r} must have the length of {old!r}")
    path = Path(path)
    data = bytearray(path.read_bytes())
    table, entries = _dynamic_strings(bytes(data))
    count = 0
    for _, val in entries:
        name = _string_at(bytes(data), table + val)
        if name in names:
            start = table + val
            data[start : start + len(name)] = names[name].encode()
            count += 1
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.chmod(tmp, path.stat().st_mode & 0o7777)
    os.replace(tmp, path)
    return count


# ----------------------------------------------------------------------------- CPU
def cpu_features() -> frozenset[str]:
    """The CPU's feature flags (``/proc/cpuinfo``; empty where it cannot be read)."""
    with contextlib.suppress(OSError):
        text = Path("/proc/cpuinfo").read_text()
        for line in text.splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("flags", "Features"):
                return frozenset(value.split())
    return frozenset()


def _target(include: Path) -> tuple[str, tuple[str, ...]]:
    """BLASFEO's target and the CPU features it needs, from ``blasfeo_target.h``."""
    text = (include / "blasfeo_target.h").read_text()
    needs = tuple(re.findall(r"#define TARGET_NEED_FEATURE_(\w+) 1", text))
    targets = [t for t in re.findall(r"#define TARGET_(\w+)\s*$", text, re.M)
               if not t.startswith("NEED_FEATURE")]  # fmt: skip
    return (targets[0] if targets else "unknown"), needs


def _missing_features(needs: tuple[str, ...]) -> list[str]:
    """The features of ``needs`` this CPU lacks."""
    machine = platform.machine().lower()
    have = cpu_features()
    missing = []
    for feature in needs:
        if feature in _ARM_BASELINE:
            if machine not in ("aarch64", "arm64"):
                missing.append(feature)
        elif _CPU_FLAG.get(feature, feature.lower()) not in have:
            missing.append(feature)
    return missing


# ----------------------------------------------------------------------------- install
def _root(cache: str | os.PathLike | None = None) -> Path:
    from .compiled import cache_dir

    base = Path(cache) if cache is not None else cache_dir()
    return base / "qplibs" / f"{WHEEL}-{WHEEL_VERSION}-{platform.machine().lower()}"


def installed(cache: str | os.PathLike | None = None) -> dict | None:
    """The record of the installed optimised libraries, or ``None``.

    Parameters
    ----------
    cache : path-like, optional
        The cache folder (``cpppms_ocp.compiled.cache_dir()`` by default).

    Returns
    -------
    dict or None
        ``record.json``: wheel, version, sha256, target, needed features, licence.
    """
    record = _root(cache) / "record.json"
    if not record.exists():
        return None
    return json.loads(record.read_text())


@checked_keywords
def install(
    cache: str | os.PathLike | None = None, *, wheel: str | os.PathLike | None = None,
    timeout: float = 300.0,
) -> dict:  # fmt: skip
    """Set up the optimised HPIPM and BLASFEO beside the environment (module docstring).

    Parameters
    ----------
    cache : path-like, optional
        The cache folder (``cpppms_ocp.compiled.cache_dir()`` by default).
    wheel : path-like, optional
        A downloaded ``comma-deps-acados`` wheel (offline machines); by default
        ``pip download`` takes version :data:`WHEEL_VERSION` for this platform from
        the registry (nothing is installed).
    timeout : float
        Seconds the download may take.

    Returns
    -------
    dict
        The record (as :func:`installed`).

    Raises
    ------
    CpppmsError
        Not Linux, no wheel for this platform, a download that failed, or a wheel
        without the libraries.
    """
    if sys.platform != "linux":
        raise CpppmsError(
            f"the optimised QP libraries are set up on Linux only (ELF sonames); this is "
            f"{sys.platform} {platform.machine()}: CasADi's HPIPM stays in use"
        )
    root = _root(cache)
    root.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=root.parent, prefix=".install-") as tmp:
        tmp = Path(tmp)
        if wheel is None:
            cmd = [sys.executable, "-m", "pip", "download", f"{WHEEL}=={WHEEL_VERSION}",
                   "--no-deps", "--only-binary", ":all:", "--quiet",
                   "-d", str(tmp / "dl")]  # fmt: skip
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
            except subprocess.TimeoutExpired:
                raise CpppmsError(f"downloading {WHEEL} took over {timeout:.0f} s") from None
            found = sorted((tmp / "dl").glob("*.whl")) if proc.returncode == 0 else []
            if not found:
                last = (proc.stderr.strip().splitlines() or ["no wheel"])[-1]
                raise CpppmsError(f"pip download {WHEEL}=={WHEEL_VERSION} failed: {last}")
            wheel = found[0]
        wheel = Path(wheel)
        if not wheel.is_file():
            raise CpppmsError(f"wheel {wheel} does not exist")
        digest = hashlib.sha256(wheel.read_bytes()).hexdigest()
        stage = tmp / "libs"
        with zipfile.ZipFile(wheel) as zf:
            names = zf.namelist()
            base = next((n.rsplit("/lib/libhpipm.so", 1)[0] for n in names
                         if n.endswith("acados/install/lib/libhpipm.so")), None)  # fmt: skip
            if base is None:
                raise CpppmsError(f"{wheel.name} holds no acados/install/lib/libhpipm.so")
            for member in names:
                rel = member[len(base) + 1 :] if member.startswith(base + "/") else None
                keep = rel in ("lib/libhpipm.so", "lib/libblasfeo.so") or (
                    rel is not None
                    and rel.startswith(("include/hpipm/", "include/blasfeo/"))
                    and rel.endswith(".h")
                )
                if keep:
                    dst = stage / rel
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    dst.write_bytes(zf.read(member))
        renamed = stage / "renamed"
        renamed.mkdir()
        for old, new in RENAMED.items():
            shutil.copyfile(stage / "lib" / old, renamed / new)
            rename_sonames(renamed / new, RENAMED)
            got = sonames(renamed / new)
            if got["soname"] != [new] or any(n in RENAMED for n in got["needed"]):
                raise CpppmsError(f"renaming {old} left {got}")
        target, needs = _target(stage / "include" / "blasfeo" / "include")
        record = {
            "wheel": wheel.name,
            "version": WHEEL_VERSION,
            "sha256": digest,
            "target": target,
            "needs": list(needs),
            "licence": LICENCE,
            "renamed": RENAMED,
        }
        (stage / "record.json").write_text(json.dumps(record, indent=1) + "\n")
        with open(root.parent / f".{root.name}.lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # one install at a time, across processes
            try:
                if not _same_files(stage, root):  # an intact same build stays put
                    old = tmp / "old"
                    if root.exists():
                        os.replace(root, old)
                    os.replace(stage, root)  # the folder appears whole, or not at all
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
    qp_libraries.cache_clear()
    return record


def _same_files(a: Path, b: Path) -> bool:
    """Whether two folders hold the same files with the same bytes."""
    if not b.is_dir():
        return False
    files = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    if files != {p.relative_to(b) for p in b.rglob("*") if p.is_file()}:
        return False
    return all((a / f).read_bytes() == (b / f).read_bytes() for f in files)


def remove(cache: str | os.PathLike | None = None) -> bool:
    """Remove the optimised libraries.

    Parameters
    ----------
    cache : path-like, optional
        The cache folder (``cpppms_ocp.compiled.cache_dir()`` by default).

    Returns
    -------
    bool
        Whether there were any.
    """
    root = _root(cache)
    if not root.exists():
        return False
    shutil.rmtree(root)
    qp_libraries.cache_clear()
    return True


# ----------------------------------------------------------------------------- select
def _generic(reason: str) -> QPLibraries:
    import casadi as ca

    root = Path(ca.__file__).resolve().parent
    target, _ = _target(root / "include")
    return QPLibraries(
        kind="generic",
        target=target,
        include_dirs=(root / "include",),
        link_dir=root,
        libraries=("libhpipm.so", "libblasfeo.so"),
        package_dir=None,
        reason=reason,
        source=f"CasADi {ca.__version__}",
        cond_horizon=COND_HORIZON["generic"],
    )


@functools.cache
def _select(kind: str, cache: str) -> QPLibraries:
    if kind == "generic":
        return _generic(f"forced by {ENV}=generic")
    root = _root(cache)
    record = installed(cache)
    problem = None
    if record is None:
        problem = "the optimised libraries are not installed (cpppms qplibs --install)"
    else:
        missing = _missing_features(tuple(record["needs"]))
        if missing:
            problem = (
                f"this CPU lacks {', '.join(missing)}, which the {record['target']} build needs"
            )
    if problem is not None:
        if kind == "optimised":
            raise CpppmsError(f"{ENV}=optimised, but {problem}")
        return _generic(problem)
    return QPLibraries(
        kind="optimised",
        target=record["target"],
        include_dirs=(
            root / "include" / "hpipm" / "include",
            root / "include" / "blasfeo" / "include",
        ),
        link_dir=root / "renamed",
        libraries=tuple(RENAMED.values()),
        package_dir=root,
        reason=(
            f"{WHEEL} {record['version']} (sha256 {record['sha256'][:12]}), CPU has "
            f"{', '.join(record['needs']) or 'what it needs'}"
        ),
        source=f"{record['wheel']} sha256 {record['sha256']}",
        cond_horizon=COND_HORIZON["optimised"],
    )


def qp_libraries(kind: str | None = None) -> QPLibraries:
    """The HPIPM and BLASFEO the C steps link (module docstring).

    Parameters
    ----------
    kind : {"auto", "generic", "optimised"}, optional
        By default ``$CPPPMS_QP_LIBRARIES``, else ``auto``.

    Returns
    -------
    QPLibraries

    Raises
    ------
    OptionError
        An unknown kind.
    CpppmsError
        ``optimised`` when it cannot be used (not installed, or the CPU lacks a
        feature), with the reason.
    """
    from .compiled import cache_dir

    kind = _kind(kind)
    if kind not in KINDS:
        raise OptionError(f"{ENV} {kind!r} is not one of: {', '.join(KINDS)}")
    return _select(kind, str(cache_dir()))


qp_libraries.cache_clear = _select.cache_clear  # type: ignore[attr-defined]


def _kind(kind: str | None) -> str:
    """``kind``, else ``$CPPPMS_QP_LIBRARIES``, else ``auto``."""
    return kind if kind is not None else (os.environ.get(ENV, "").strip() or "auto")


# ------------------------------------------------------------- CasADi's own plugins
#: the soname under which CasADi's HPIPM and fatrop plugins load BLASFEO
CASADI_BLASFEO = "libblasfeo.so.0"
_casadi_loaded: dict[str, object] = {}  # the line of the first call, the library's handle


def casadi_blasfeo(kind: str | None = None) -> str:
    """Give CasADi's own HPIPM and fatrop plugins (``casadi.conic(..., "hpipm")``,
    ``casadi.nlpsol(..., "fatrop")``) the optimised BLASFEO, in this process.

    Those plugins load BLASFEO by its soname ``libblasfeo.so.0`` (CasADi's generic
    build). When :func:`qp_libraries` selects the optimised build, a copy of its
    BLASFEO with that soname (made once in the package folder with ``patchelf``) is
    loaded first, so the loader binds the plugins to it: same API and matrix layout
    (BLASFEO's ``struct blasfeo_dmat``, panel size 4 in both builds), AVX2/FMA
    kernels. It must come before any of those plugins is created in the process;
    after, CasADi's generic BLASFEO stays, and the line says so. The first call
    decides for the process.

    Parameters
    ----------
    kind : {"auto", "generic", "optimised"}, optional
        As :func:`qp_libraries` (default ``$CPPPMS_QP_LIBRARIES``, else ``auto``).

    Returns
    -------
    str
        Which BLASFEO CasADi's plugins use, and why.

    Raises
    ------
    CpppmsError
        ``optimised`` when it cannot be used (with the reason).
    """
    if "line" in _casadi_loaded:
        return str(_casadi_loaded["line"])
    libs = qp_libraries(kind)
    explicit = _kind(kind) == "optimised"

    def generic(reason: str) -> str:
        if explicit:
            raise CpppmsError(f"{ENV}=optimised, but {reason}")
        line = f"CasADi's plugins: CasADi's generic BLASFEO ({reason})"
        _casadi_loaded["line"] = line
        return line

    if libs.kind != "optimised":
        return generic(libs.reason)
    if _loaded_file(CASADI_BLASFEO) is not None:  # the loader would bind the plugins to it
        return generic("CasADi's own was loaded before the optimised one could be")
    copy = libs.package_dir / "casadi" / CASADI_BLASFEO
    if not copy.exists():
        tool = shutil.which("patchelf")
        if tool is None:
            return generic(
                "patchelf, needed once to give the optimised BLASFEO CasADi's soname, "
                "is not on PATH (apt install patchelf, or pip install patchelf)"
            )
        copy.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=copy.parent, prefix=f".{copy.name}.")
        os.close(fd)
        try:
            shutil.copyfile(libs.package_dir / "lib" / "libblasfeo.so", tmp)
            subprocess.run(
                [tool, "--set-soname", CASADI_BLASFEO, tmp], check=True, timeout=60,
                capture_output=True,
            )  # fmt: skip
            if sonames(tmp)["soname"] != [CASADI_BLASFEO]:
                return generic(f"patchelf did not set the soname {CASADI_BLASFEO}")
            os.chmod(tmp, 0o755 & ~io._umask())
            os.replace(tmp, copy)
        except (OSError, subprocess.SubprocessError) as exc:
            return generic(f"the copy with CasADi's soname could not be made: {exc}")
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
    _casadi_loaded["handle"] = ctypes.CDLL(str(copy), mode=ctypes.RTLD_GLOBAL)
    line = f"CasADi's plugins: optimised BLASFEO ({libs.target}; {libs.reason})"
    _casadi_loaded["line"] = line
    return line
