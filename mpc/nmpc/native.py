"""The RTI step in C on HPIPM's OCP-QP structures (docs/nmpc.md, "The RTI step in C").

One real-time iteration: for each stage, the generated stage Function
(:attr:`~mpc.nmpc.ocp.NMPCOcp.stage_hpipm`) writes the Gauss-Newton QP data of the
stage, dense and column-major, which go straight into HPIPM's ``d_ocp_qp`` through its
setters; then HPIPM's Riccati interior point, optionally after partial condensing.

- Dimensions as they are: the initial state is eliminated (``nx_0 = 0``: the plan
  starts at the measured state, so its step is zero); no state bounds; the 6 inputs
  bounded (``nbu = 6``); the 6 two-sided path rows (5 taut-law tensions, the
  pressure) on the states ``x_1 .. x_N`` as general constraints (``C`` on the state,
  no ``D``), and with ``soft=True`` all 6 soft: HPIPM's own slacks, one per row and
  side (``ns = 6``; ``Zl = Zu = w_slack``, ``zl = zu = w_slack_l1``, slacks >= 0),
  as acados formulates them. The NLP and the other QP backends solve the same OCP
  with the slacks as variables (:mod:`mpc.nmpc.ocp`); the step writes HPIPM's slacks
  into the plan's ``s_k``.
- Memory and workspace are created once per solver (``<prefix>_rti_create``, the
  one place that allocates); ``<prefix>_rti_step`` allocates nothing.
- Options (fixed when the C is generated, from :class:`NMPCOptions`): iteration
  limit, the four tolerances, IPM mode, warm start from the last QP's solution,
  partial condensing to ``qp_cond_horizon`` stages.

:class:`NativeRTI` compiles the step (cached by source hash) and calls it through
ctypes on preallocated arrays; the C package of :mod:`mpc.nmpc.export` carries the
same source, rendered from ``mpc/nmpc/templates/rti.c.in``.
"""

from __future__ import annotations

import ctypes
import os
import tempfile
from pathlib import Path

import numpy as np

from cpppms_ocp.codegen import CPackage, TemplateFile, hpipm_link_args, layout_context
from cpppms_ocp.compiled import compile_sources
from cpppms_ocp.qplibs import qp_libraries

from .ocp import REPORT, NMPCOcp
from .options import NMPCOptions

__all__ = ["TEMPLATES", "NativeRTI", "rti_context", "rti_files", "rti_functions"]

#: the folder of the NMPC's templates
TEMPLATES = Path(__file__).resolve().parent / "templates"

#: how the step's library is loaded: its own scope (the step, the HPIPM and BLASFEO it
#: links) ahead of the process's global one (``RTLD_DEEPBIND``, glibc), so a BLASFEO
#: or HPIPM that something else loaded with ``RTLD_GLOBAL`` (another build, same
#: symbol names) cannot take the calls of the one the step was compiled against: it
#: did, in a test worker that had loaded CasADi's generic BLASFEO globally, and the
#: optimised HPIPM's first solve crashed inside the generic kernels
LOAD_MODE = os.RTLD_LOCAL | getattr(os, "RTLD_DEEPBIND", 0)

#: HPIPM's ``enum hpipm_mode`` by option value
HPIPM_MODES = {"speed_abs": "SPEED_ABS", "speed": "SPEED", "balance": "BALANCE", "robust": "ROBUST"}


def _bounds(ocp: NMPCOcp) -> dict[str, np.ndarray]:
    """Constant bounds of one stage in HPIPM's layout; infinite sides masked (0)."""
    nx, nu = ocp.nx, ocp.nu
    lbu = ocp.lbw[nx : nx + nu]
    ubu = ocp.ubw[nx : nx + nu]
    lg, ug = ocp.path_state_bounds()
    out = {
        "lbu": np.where(np.isfinite(lbu), lbu, 0.0),
        "ubu": np.where(np.isfinite(ubu), ubu, 0.0),
        "lbu_mask": np.isfinite(lbu).astype(float),
        "ubu_mask": np.isfinite(ubu).astype(float),
        "lg": np.where(np.isfinite(lg), lg, 0.0),
        "ug": np.where(np.isfinite(ug), ug, 0.0),
        "lg_mask": np.isfinite(lg).astype(float),
        "ug_mask": np.isfinite(ug).astype(float),
    }
    o = ocp.options
    if ocp.ns:  # the soft rows' weights, per slack (HPIPM's Zl, Zu, zl, zu)
        out["Z"] = np.full(len(lg), float(o.w_slack))
        out["z"] = np.full(len(lg), float(o.w_slack_l1))
    return out


def rti_context(
    pkg: CPackage, ocp: NMPCOcp, options: NMPCOptions, headers: tuple[str, ...],
    libraries=None,
) -> dict:  # fmt: skip
    """The context of ``rti.h.in`` and ``rti.c.in`` (``mpc/nmpc/templates/``).

    Parameters
    ----------
    pkg : CPackage
        A package whose functions include :func:`rti_functions` (its prefix is the
        step's; their work sizes size the step's arrays).
    ocp : NMPCOcp
        The OCP.
    options : NMPCOptions
        The QP options (``qp_*``).
    headers : tuple of str
        The headers of the generated Functions.
    libraries : QPLibraries, optional
        The HPIPM/BLASFEO build (default the selected one): its condensing horizon
        when ``options.qp_cond_horizon`` is None.

    Returns
    -------
    dict
    """
    N = ocp.N
    cond = options.qp_cond_horizon
    if cond is None:
        cond = (libraries or qp_libraries()).cond_horizon
    cond = int(cond)
    if cond >= N:
        cond = 0  # N blocks of one stage: the OCP itself
    fns = pkg.function_context(["stage", "terminal", "report"])
    o = options
    return pkg.context(
        N=N,
        nx=ocp.nx,
        nu=ocp.nu,
        ns=len(ocp.path_state_bounds()[0]) if ocp.ns else 0,
        ng=len(ocp.path_state_bounds()[0]),
        nstage=ocp.nstage,
        nw=ocp.nw,
        nref=ocp.nref,
        npar=ocp.n_par,
        casadi_headers=list(headers),
        bounds={k: v.tolist() for k, v in _bounds(ocp).items()},
        cond=cond,
        report=layout_context(REPORT),
        work={
            # the stage function's arguments (5) and results (10) at least
            "n_arg": max(max(f["n_arg"] for f in fns), 5),
            "n_res": max(max(f["n_res"] for f in fns), 10),
            "n_iw": max(f["n_iw"] for f in fns),
            "n_w": max(f["n_w"] for f in fns),
        },
        qp={
            "iter_max": int(o.qp_iter_max),
            "mode": o.qp_mode,
            "hpipm_mode": HPIPM_MODES[o.qp_mode],
            "tol_stat": o.qp_tol_stat,
            "tol_eq": o.qp_tol_eq,
            "tol_ineq": o.qp_tol_ineq,
            "tol_comp": o.qp_tol_comp,
            "warm_start": int(o.qp_warm_start),
            "fallback": bool(o.qp_fallback),
            "blocks": cond or N,
        },
    )


def rti_files(pkg: CPackage, ocp: NMPCOcp, options: NMPCOptions,
              headers: tuple[str, ...], libraries=None) -> dict[str, TemplateFile]:  # fmt: skip
    """``<prefix>_rti.h`` and ``<prefix>_rti.c``.

    Parameters
    ----------
    pkg, ocp, options, headers, libraries
        As for :func:`rti_context`.

    Returns
    -------
    dict
        File name to template and context.
    """
    context = rti_context(pkg, ocp, options, headers, libraries)
    return {
        f"{pkg.name}_rti.h": TemplateFile(TEMPLATES / "rti.h.in", context),
        f"{pkg.name}_rti.c": TemplateFile(TEMPLATES / "rti.c.in", context),
    }


def rti_functions(ocp: NMPCOcp) -> dict:
    """The generated Functions the RTI step calls, by role: ``stage`` and ``terminal``
    (the QP data; independent of the horizon) and ``report``.

    Parameters
    ----------
    ocp : NMPCOcp
        The OCP.

    Returns
    -------
    dict
    """
    return {"stage": ocp.stage_hpipm, "terminal": ocp.terminal_hpipm, "report": ocp.report_fn}


class NativeRTI:
    """The RTI step in C (module docstring), compiled once per machine and called
    through ctypes.

    Parameters
    ----------
    ocp : NMPCOcp
        The OCP.
    options : NMPCOptions
        The QP options (``qp_*``).

    Attributes
    ----------
    library : Path
        The compiled shared library (cache).
    status, iterations : int
        HPIPM's status and iteration count of the last step.
    """

    prefix = "cpppms_nmpc"

    def __init__(self, ocp: NMPCOcp, options: NMPCOptions):
        self.ocp = ocp
        name = self.prefix
        functions = rti_functions(ocp)
        # two generated files: the QP data (the same for every horizon, compiled
        # once) and the report (which depends on it)
        packages = [
            CPackage(name, {r: functions[r] for r in ("stage", "terminal")}, file=f"{name}_qp"),
            CPackage(name, {"report": functions["report"]}, file=f"{name}_report"),
        ]
        sources = {}
        with tempfile.TemporaryDirectory() as tmp:
            for pkg in packages:
                files = pkg.generate(Path(tmp))
                sources.update({Path(f).name: Path(f).read_text() for f in files})
        headers = tuple(f"{p.file}.h" for p in packages)
        #: the HPIPM and BLASFEO the step links (:func:`cpppms_ocp.qplibs.qp_libraries`)
        self.libraries = qp_libraries()
        every = CPackage(name, functions)  # the sizes of all three, for the step's arrays
        files = rti_files(every, ocp, options, headers, self.libraries)
        #: the partial condensing horizon in use (0: none)
        self.cond_horizon = int(files[f"{name}_rti.c"].context["cond"])
        sources.update(CPackage.render(files))
        self.library = compile_sources(
            name, sources, flags=("-O3", "-march=native"), link=hpipm_link_args(self.libraries)
        )
        so = ctypes.CDLL(str(self.library), mode=LOAD_MODE)
        self.libraries.check_loaded()
        dptr = ctypes.POINTER(ctypes.c_double)
        create, step = getattr(so, f"{name}_rti_create"), getattr(so, f"{name}_rti_step")
        self._free, self._residuals = (
            getattr(so, f"{name}_rti_free"),
            getattr(so, f"{name}_rti_residuals"),
        )
        create.restype = ctypes.c_void_p
        step.argtypes = [ctypes.c_void_p, dptr, dptr, dptr, dptr, ctypes.POINTER(ctypes.c_int)]
        step.restype = ctypes.c_int
        self._residuals.argtypes = [ctypes.c_void_p, dptr]
        self._timings = getattr(so, f"{name}_rti_timings")
        self._timings.argtypes = [ctypes.c_void_p, dptr]
        self._free.argtypes = [ctypes.c_void_p]
        self._so = so
        self._handle = create()
        if not self._handle:
            raise MemoryError("the RTI solver's memory could not be allocated")
        self.w_lin = np.zeros(ocp.nw)
        self.par = np.zeros(ocp.n_par)
        self.w = np.zeros(ocp.nw)
        #: the last step's report (:attr:`~mpc.nmpc.ocp.NMPCOcp.report_fn`, laid out as
        #: :data:`~mpc.nmpc.ocp.REPORT`)
        self.report = np.zeros(REPORT.size)
        self._iter = ctypes.c_int(0)
        self._res = np.zeros(4)
        self._args = (
            ctypes.c_void_p(self._handle),
            self.w_lin.ctypes.data_as(dptr),
            self.par.ctypes.data_as(dptr),
            self.w.ctypes.data_as(dptr),
            self.report.ctypes.data_as(dptr),
            ctypes.byref(self._iter),
        )
        self._step = step
        self.status, self.iterations = -1, 0

    def __del__(self):
        handle, free = getattr(self, "_handle", None), getattr(self, "_free", None)
        if handle and free is not None:
            free(ctypes.c_void_p(handle))
            self._handle = None

    def step(self, w_lin: np.ndarray, par: np.ndarray) -> np.ndarray:
        """One RTI: the new plan (a copy) from ``w_lin`` and ``par``; the QP's status
        and iterations in :attr:`status` and :attr:`iterations` (status -1: a
        generated function reported an error; 3: NaN, or a plan not finite)."""
        self.w_lin[:] = w_lin
        self.par[:] = par
        self.run()
        return self.w.copy()

    def run(self) -> int:
        """One RTI on the arrays :attr:`w_lin` and :attr:`par` as they are, into
        :attr:`w` (no copies); returns and stores the status."""
        self.status = int(self._step(*self._args))
        self.iterations = self._iter.value
        return self.status

    def timings(self) -> tuple[float, float]:
        """Wall times of the last step in C (s): the QP data, the QP solve."""
        t = np.zeros(2)
        self._timings(
            ctypes.c_void_p(self._handle), t.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        )
        return float(t[0]), float(t[1])

    def residuals(self) -> np.ndarray:
        """Largest residuals of the last QP: stationarity, equality, inequality,
        complementarity."""
        self._residuals(
            ctypes.c_void_p(self._handle), self._res.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        )
        return self._res.copy()
