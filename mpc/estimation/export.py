"""The EKF in the exported C packages: its generated function and the files of its
API, shared by the SMC/PD packages (:mod:`mpc.export`) and the NMPC's
(:mod:`mpc.nmpc.export`).

The API is ``<prefix>_ekf.h`` / ``<prefix>_ekf.c`` (templates ``ekf.h.in``,
``ekf.c.in`` in ``mpc/estimation/templates/``; static memory, no malloc):
``<prefix>_ekf_reset(x0, enc0)``, ``<prefix>_ekf_update(enc, U, y, x_hat, d)`` over
the generated ``<prefix>_ekf_step``
(:attr:`~mpc.estimation.ExtendedKalmanFilter.step_function`: the readings of one
instant, NaN for none, the winch ramp between two encoder readings, the gate), and
``<prefix>_ekf_lowpass(d, d_filt)``, the disturbance's low-pass of the Python
controllers (:class:`~mpc.protocols.DisturbanceFilter`). ``ekf_main.c`` is the
harness ``ekf_harness in.csv out.csv`` (its row: :data:`EKF_ROW`); a package's
``bench.c`` times the update with ``ekf_bench.c.in``. The Python filter's history
(delayed readings), NIS monitor, range checks and start from the first readings are
not in C: a C user feeds the readings of each instant (docs/estimation.md).
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np

from cpppms_ocp.codegen import CPackage, TemplateFile, csv_columns, layout_context
from cpppms_ocp.model import DISTURBANCE, CpppmsModel
from cpppms_ocp.results import Layout

from .ekf import ExtendedKalmanFilter
from .sensors import Sensors

__all__ = ["EKF_ROW", "TEMPLATES", "bench_measurement", "ekf_bench_context", "ekf_files",
           "ekf_functions", "ekf_group"]  # fmt: skip

#: the folder of the EKF's templates
TEMPLATES = Path(__file__).resolve().parent / "templates"

#: an input row of ``ekf_harness``: reset (1: reset to x0 with the winches at theta0
#: first), x0, theta0, the encoders' reading, the voltage applied over the step and
#: the readings taken at its end (NaN: none)
EKF_ROW = Layout([("reset", 1), ("x0", 9), ("theta0", 5), ("enc", 5), ("U", 1), ("y", 13)])
#: an output row of ``ekf_harness``
EKF_OUT = Layout([("x_hat", 9), ("d", DISTURBANCE.size)])


def ekf_functions(ekf: ExtendedKalmanFilter) -> dict[str, ca.Function]:
    """The package function of the EKF: its step.

    Parameters
    ----------
    ekf : ExtendedKalmanFilter
        The filter to generate (built with ``compile=False``: its graph is generated).

    Returns
    -------
    dict
        ``{"ekf_step": ...}`` for :class:`cpppms_ocp.codegen.CPackage`.
    """
    return {"ekf_step": ekf.step_function}


def ekf_group(prefix: str) -> dict[str, tuple[str, ...]]:
    """The generated file of the EKF's function (``CPackage(groups=...)``): it
    compiles apart from the controller's, in parallel with ``make -j``.

    Parameters
    ----------
    prefix : str
        The package's prefix.

    Returns
    -------
    dict
        ``{"<prefix>_ekf_casadi": ("ekf_step",)}``.
    """
    return {f"{prefix}_ekf_casadi": ("ekf_step",)}


def ekf_files(pkg: CPackage, ekf: ExtendedKalmanFilter, tau: float) -> dict[str, TemplateFile]:
    """The EKF's files of a package: ``<prefix>_ekf.h``, ``<prefix>_ekf.c`` and the
    harness ``ekf_main.c``.

    Parameters
    ----------
    pkg : CPackage
        The package (its functions include :func:`ekf_functions`).
    ekf : ExtendedKalmanFilter
        The filter (its step and initial covariance).
    tau : float
        Time constant of the disturbance's low-pass (s), >= 0 (0 passes the estimate
        through).

    Returns
    -------
    dict
        File name to template and context.
    """
    dt = ekf.options.dt
    A = ekf.layout
    d_index = [*range(A.d.start, A.d.stop), A.d_P, A.kappa]
    gate = ekf.options.gate
    context = pkg.context(
        roles=("ekf_step",),
        nxi=ekf.nx,
        ny=ekf.n_y,
        nd=DISTURBANCE.size,
        layout=", ".join(f"{name} ({size})" for name, size in A.parts),
        nnz_F=ekf.F_sparsity.nnz(),
        d_index=d_index,
        gate=f"{gate:g}" if gate > 0 else "no",
        gate2=float(gate**2) if gate > 0 else "INFINITY",
        dt=dt,
        tau=float(tau),
        alpha=1.0 if tau == 0.0 else float(-np.expm1(-dt / tau)),
        sigma2=[float(v) ** 2 for v in ekf.initial_sigma()],
        functions=pkg.function_context(["ekf_step"]),
    )
    harness = pkg.context(
        row=layout_context(EKF_ROW),
        in_columns=csv_columns(EKF_ROW),
        out_columns=csv_columns(EKF_OUT),
    )
    return {
        f"{pkg.name}_ekf.h": TemplateFile(TEMPLATES / "ekf.h.in", context),
        f"{pkg.name}_ekf.c": TemplateFile(TEMPLATES / "ekf.c.in", context),
        "ekf_main.c": TemplateFile(TEMPLATES / "ekf_harness.c.in", harness),
    }


def bench_measurement(model: CpppmsModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The benches' EKF input: a tracking state, the winch angles of taut cables and
    their exact measurement (13).

    Parameters
    ----------
    model : CpppmsModel
        The package's model.

    Returns
    -------
    x : ndarray (9,)
    theta : ndarray (5,)
    y : ndarray (13,)
    """
    x = np.array([0.001, 0.211, -0.109, 0.4005, 0.001, 0.051, 0.011, 0.0, 3.0e5])
    S = np.array(model.cable_lengths(x[:4]).full()).ravel()
    theta = (S - 4e-3) / model.params.R_p  # taut cables
    m = Sensors(model).exact(0.0, x, theta)
    y = np.r_[m.tensions, m.h1, m.pressure, m.orientation, m.body_rates]
    return x, theta, y


def ekf_bench_context(model: CpppmsModel, calls: str) -> dict:
    """The ``bench`` context of ``ekf_bench.c.in``: time ``<prefix>_ekf_update`` on
    the exact measurement of a taut state, the winches still
    (:func:`bench_measurement`). The snippet defines ``t_ekf`` (s per update) and
    ``ekf_status``, and calls ``cpppms_now()`` and adds to the bench's ``sink``.

    Parameters
    ----------
    model : CpppmsModel
        The package's model.
    calls : str
        C expression of the number of timed updates.

    Returns
    -------
    dict
    """
    x, theta, y = bench_measurement(model)
    return {"x": x.tolist(), "theta": theta.tolist(), "y": y.tolist(), "calls": calls}
