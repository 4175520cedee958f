"""Figures, written atomically. They are ``matplotlib.figure.Figure`` objects made
without pyplot, so importing this module selects no backend and opens no window."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from cpppms_ocp.io import atomic_write_bytes
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import checked_keywords, unknown_names_error
from cpppms_ocp.results import RunRecord

__all__ = [
    "DESIGN_FIGURE_FILES",
    "PLAN_FIGURE_FILES",
    "STUDY_FIGURE_FILES",
    "WORKSPACE_FIGURE_FILES",
    "design_figure",
    "new_figure",
    "plan_figure",
    "save_figure",
    "study_figures",
    "workspace_figures",
]

#: the files :func:`study_figures` writes (Figs. 11-19)
STUDY_FIGURE_FILES = (
    "fig11_end_effector.png",
    "fig12_angle_errors.png",
    "fig13_angle_rate_errors.png",
    "fig14_length_error.png",
    "fig15_length_rate_error.png",
    "fig16_pulley_angles.png",
    "fig17_pressure.png",
    "fig18_valve_voltage.png",
    "fig19_poses.png",
)
#: the files :func:`plan_figure` writes
PLAN_FIGURE_FILES = ("plan.png",)
#: the files :func:`design_figure` writes
DESIGN_FIGURE_FILES = ("fig4_design.png", "fig4_design.pdf")
#: the files :func:`workspace_figures` writes
WORKSPACE_FIGURE_FILES = tuple(
    f"{stem}.{ext}"
    for stem in ("fig5_alpha0", "fig6_alpha90", "fig7_workspace3d")
    for ext in ("png", "pdf")
)


_SUBPLOTS = (
    "sharex", "sharey", "squeeze", "width_ratios", "height_ratios", "subplot_kw", "gridspec_kw",
)  # fmt: skip


def new_figure(
    nrows: int = 1, ncols: int = 1, *, figsize=(6.4, 4.8), layout="constrained", **subplots
):
    """A figure and its axes, without pyplot (no backend, no global state).

    Parameters
    ----------
    nrows, ncols : int
        Grid of axes (``nrows = 0``: no axes).
    figsize : (float, float)
        Size in inches.
    layout : str or None
        Matplotlib layout engine; ``"constrained"`` (default) keeps colour bars,
        labels and outside legends from overlapping.
    **subplots
        Passed to ``Figure.subplots`` (``sharex``, ``squeeze``, ...).

    Returns
    -------
    (Figure, Axes or array of Axes)
    """
    unknown = set(subplots) - set(_SUBPLOTS)
    if unknown:
        raise unknown_names_error(
            unknown, "new_figure", ("nrows", "ncols", "figsize", "layout", *_SUBPLOTS)
        )
    fig = Figure(figsize=figsize, layout=layout)
    if nrows == 0:
        return fig, None
    return fig, fig.subplots(nrows, ncols, **subplots)


def save_figure(fig, path: Path, formats=("png",)) -> list[str]:
    """Save ``fig`` as ``path`` with each suffix in ``formats``, atomically.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure.
    path : Path
        Target path; its suffix is replaced by each format.
    formats : tuple of str
        File formats (``"png"``, ``"pdf"``, ...).

    Returns
    -------
    list of str
        The files written.
    """
    out = []
    for fmt in formats:
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt, dpi=120, bbox_inches="tight")
        target = Path(path).with_suffix("." + fmt)
        atomic_write_bytes(target, buf.getvalue())
        out.append(str(target))
    return out


def _label(name, res):
    if len(res.t) == 0:  # diverged before the record started (t_settle)
        return f"{name} (no record: diverged at {res.diverged_at:.2f} s)"
    return f"{name} (diverged at {res.diverged_at:.2f} s)" if res.diverged else name


#: line styles cycled with the colours: runs that overlap (two controllers with the
#: same natural frequency) stay visible
_STYLES = ("-", "--", "-.", ":")


def _bounds_of(runs: dict):
    """The plant's parameters of the runs (their metadata), or the defaults."""
    from cpppms_ocp.params import Params

    for res in runs.values():
        params = res.metadata.get("params")
        if params:
            return Params.from_mapping(params)
    return Params()


@checked_keywords
def study_figures(runs: dict, out: Path, *, instants=None) -> list[str]:
    """Figs. 11-18 of the paper for every run, overlaid, and Fig. 19, the poses at
    ``instants`` (:func:`analysis.view.poses_figure`).

    Readable with a run that diverged: the error figures (12-15) are scaled to the
    runs that ran to the end, a diverged run's curve leaving the axes
    (its legend entry says so); Fig. 11 has the end effector's position error over
    time beside the paths; Fig. 17 is in kPa with the pressure bounds drawn.

    Parameters
    ----------
    runs : dict
        Label to a run (:class:`~cpppms_ocp.results.RunRecord`).
    out : Path
        Output folder.
    instants : sequence of float, optional
        The instants of Fig. 19 (s); default the paper's.

    Returns
    -------
    list of str
        The files written.
    """
    bad = [name for name, res in runs.items() if not isinstance(res, RunRecord)]
    if bad:
        raise TypeError(f"runs {bad} are not run records (cpppms_ocp.results.RunRecord)")
    out = Path(out)
    files: list[str] = []
    p = _bounds_of(runs)
    model = CpppmsModel(p)
    # one colour and line style per run in every figure and axis (a run without a
    # record draws nothing)
    style = {
        name: {"color": f"C{j % 10}", "linestyle": _STYLES[j % len(_STYLES)]}
        for j, name in enumerate(runs)
    }
    # Fig. 11: end-effector path (x-y projection of r_OE) and its position error
    fig, (ax, ax_err) = new_figure(
        1, 2, figsize=(11, 4.8), gridspec_kw={"width_ratios": [1.0, 1.25]}
    )
    first = True
    for name, res in runs.items():
        if len(res.t) == 0:  # named in the legend, nothing to draw
            ax.plot([], [], lw=1, label=_label(name, res), **style[name])
            continue
        f = model.end_effector.map(len(res.t))
        rE, rR = np.array(f(res.q.T).full()), np.array(f(res.q_r.T).full())
        if first:
            ax.plot(rR[0], rR[1], "k", lw=3, alpha=0.25, label="reference")
            first = False
        ax.plot(rE[0], rE[1], lw=1, label=_label(name, res), **style[name])
        err = np.linalg.norm(rE - rR, axis=0) * 1e3
        ax_err.semilogy(res.t, np.maximum(err, 1e-6), lw=0.9, **style[name])
    ax.set_xlabel("x_E (m)")
    ax.set_ylabel("y_E (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("Fig. 11: end-effector path (base-plane projection)", fontsize=10)
    ax.legend(fontsize=7)
    ax_err.set_ylim(bottom=1e-3)  # 1 um: below it the record's own rounding
    ax_err.set_xlabel("t (s)")
    ax_err.set_ylabel("|r_E - r_E,ref| (mm)")
    ax_err.set_title("its position error (log scale)", fontsize=10)
    ax_err.grid(alpha=0.3, which="both")
    files += save_figure(fig, out / "fig11_end_effector")

    def series(fig_id, title, getter, ylabels, fname, *, scale=1.0, zoom=False, bounds=None):
        n = len(ylabels)
        fig, axes = new_figure(n, 1, figsize=(8.5, 1.9 * n + 0.6), sharex=True, squeeze=False)
        ends = []  # what the runs that ran to the end reach, per axis (the zoom)
        off = set()
        for name, res in runs.items():
            if len(res.t) == 0:
                axes[0, 0].plot([], [], lw=0.9, label=_label(name, res), **style[name])
                continue
            data = np.asarray(getter(res), dtype=float) * scale
            data = data if data.ndim > 1 else data[:, None]
            if not res.diverged:
                ends.append(np.nanmax(np.abs(data), axis=0))
            for i in range(n):
                axes[i, 0].plot(res.t, data[:, i], lw=0.9, label=_label(name, res), **style[name])
        if zoom and ends and any(r.diverged for r in runs.values()):
            lim = 1.15 * np.max(np.array(ends), axis=0)
            for i in range(n):
                if lim[i] > 0:
                    axes[i, 0].set_ylim(-lim[i], lim[i])
            off = {name for name, r in runs.items() if r.diverged and len(r.t)}
            title = f"{title} (zoomed to the runs that ran to the end)"
        for i, yl in enumerate(ylabels):
            axes[i, 0].set_ylabel(yl)
            axes[i, 0].grid(alpha=0.3)
            for value, label in bounds or ():
                axes[i, 0].axhline(value, color="firebrick", lw=0.8, ls="--")
                axes[i, 0].annotate(
                    label, (1.0, value), xycoords=("axes fraction", "data"), fontsize=7,
                    color="firebrick", ha="right", va="bottom",
                )  # fmt: skip
        axes[-1, 0].set_xlabel("t (s)")
        axes[0, 0].set_title(f"Fig. {fig_id}: {title}")
        handles, labels = axes[0, 0].get_legend_handles_labels()
        labels = [
            f"{lab} (off scale)" if any(lab.startswith(f"{o} (diverged") for o in off) else lab
            for lab in labels
        ]
        # outside the axes: a legend inside covered the curves (Fig. 16)
        fig.legend(handles, labels, fontsize=7, loc="outside right upper")
        return save_figure(fig, out / fname)

    files += series(
        12,
        "angle errors q - q_r",
        lambda r: r.errors()[0][:, :3],
        ["e_alpha (rad)", "e_beta (rad)", "e_gamma (rad)"],
        "fig12_angle_errors",
        zoom=True,
    )
    files += series(
        13,
        "angle-rate errors",
        lambda r: r.errors()[1][:, :3],
        ["de_alpha (rad/s)", "de_beta (rad/s)", "de_gamma (rad/s)"],
        "fig13_angle_rate_errors",
        zoom=True,
    )
    files += series(
        14,
        "support length error",
        lambda r: r.errors()[0][:, 3],
        ["e_h1 (m)"],
        "fig14_length_error",
        zoom=True,
    )
    files += series(
        15,
        "support length-rate error",
        lambda r: r.errors()[1][:, 3],
        ["de_h1 (m/s)"],
        "fig15_length_rate_error",
        zoom=True,
    )
    files += series(
        16,
        "pulley angles",
        lambda r: r.theta,
        [f"theta_{i} (rad)" for i in range(1, 6)],
        "fig16_pulley_angles",
    )
    files += series(
        17, "muscle pressure", lambda r: r.pressure, ["P (kPa)"], "fig17_pressure",
        scale=1e-3, bounds=((p.P_min / 1e3, "P_min"), (p.P_max / 1e3, "P_max")),
    )  # fmt: skip
    files += series(
        18, "valve voltage", lambda r: r.U, ["U_p (V)"], "fig18_valve_voltage",
        bounds=((-p.U_max, "-U_max"), (p.U_max, "U_max")),
    )  # fmt: skip
    from .view import PAPER_INSTANTS, poses_figure

    files += poses_figure(
        runs, out / "fig19_poses.png", instants=PAPER_INSTANTS if instants is None else instants
    )
    return files


def design_figure(res, out: Path) -> list[str]:
    """Fig. 4: k_r_bar over (nu1, nu2) with the line nu1 = nu2 and the optima.

    Parameters
    ----------
    res : DesignResult
        The sweep.
    out : Path
        Output folder.

    Returns
    -------
    list of str
        The files written (PNG and PDF).
    """
    fig, ax = new_figure(figsize=(6, 5.6))
    cs = ax.contourf(res.nu, res.nu, res.index.T, levels=24, cmap="viridis")
    fig.colorbar(cs, ax=ax, label="k_r_bar (N m/rad)")
    ax.plot(res.nu, res.nu, "r-", lw=1.5, label="nu1 = nu2")
    # a white star vanished on the map's yellow: magenta with a black edge
    ax.plot(
        *res.best_any[:2],
        marker="*",
        ls="none",
        color="magenta",
        mec="k",
        mew=1.0,
        ms=15,
        label=f"best overall ({res.best_any[2]:.0f})",
    )
    ax.plot(*res.best_ordered[:2], "ro", ms=8, label=f"best nu1 <= nu2 ({res.best_ordered[2]:.0f})")
    if res.refined:
        ax.plot(*res.refined[:2], "r+", ms=12, mew=2, label="refined (SLSQP)")
    ax.plot(*res.paper_choice[:2], "ks", ms=7, label=f"paper 1.9 ({res.paper_choice[2]:.0f})")
    ax.set_xlabel("nu1 (rad)")
    ax.set_ylabel("nu2 (rad)")
    ax.set_title("Fig. 4: global minimum torsional stiffness")
    # below the map: inside, the legend hid the optimum it marks
    fig.legend(*ax.get_legend_handles_labels(), fontsize=7, loc="outside lower center", ncols=3)
    return save_figure(fig, out / "fig4_design", ("png", "pdf"))


def workspace_figures(res, out: Path) -> list[str]:
    """Figs. 5-7 (k_r,min maps, 3-D real workspace) and the feasibility maps.

    Parameters
    ----------
    res : WorkspaceResult
        The maps.
    out : Path
        Output folder.

    Returns
    -------
    list of str
        The files written.
    """
    files = []
    deg = np.degrees
    for tag, kr, feas, fig_id in (
        ("alpha0", res.kr_alpha0, res.feas_alpha0, 5),
        ("alpha90", res.kr_alpha90, res.feas_alpha90, 6),
    ):
        fig, axes = new_figure(1, 2, figsize=(11, 4.5))
        pc = axes[0].pcolormesh(deg(res.gamma), deg(res.beta), kr, shading="auto", cmap="viridis")
        axes[0].contour(deg(res.gamma), deg(res.beta), kr, levels=[res.threshold], colors="r")
        fig.colorbar(pc, ax=axes[0], label="k_r,min (N m/rad)")
        axes[0].set_title(
            f"Fig. {fig_id}: k_r,min, {tag.replace('alpha', 'alpha = ')} deg "
            f"(red: {res.threshold:g} N m/rad)"
        )
        axes[1].pcolormesh(
            deg(res.gamma),
            deg(res.beta),
            feas.astype(float),
            shading="auto",
            cmap="RdYlGn",
            vmin=0,
            vmax=1,
        )
        axes[1].set_title("statically feasible (green): tensions and pressure in bounds")
        for ax in axes:
            ax.set_xlabel("gamma (deg)")
            ax.set_ylabel("beta (deg)")
        files += save_figure(fig, out / f"fig{fig_id}_{tag}", ("png", "pdf"))
    fig, _ = new_figure(0, figsize=(11, 5))
    for i, (mask, title) in enumerate(
        (
            (
                res.kr3 > res.threshold,
                f"Fig. 7: real workspace (k_r,min > {res.threshold:g} N m/rad)",
            ),
            (res.feas3 & (res.kr3 > res.threshold), "real and statically feasible"),
        )
    ):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        g = res.grid3[mask]
        sc = ax.scatter(
            deg(g[:, 0]), deg(g[:, 1]), deg(g[:, 2]), c=res.kr3[mask], s=3, cmap="viridis"
        )
        ax.set_xlabel("alpha (deg)")
        ax.set_ylabel("beta (deg)")
        ax.set_zlabel("gamma (deg)")
        ax.set_title(title, fontsize=9)
        fig.colorbar(sc, ax=ax, shrink=0.6, label="k_r,min (N m/rad)")
    files += save_figure(fig, out / "fig7_workspace3d", ("png", "pdf"))
    return files


@checked_keywords
def plan_figure(plan, out: Path, *, bounds=None) -> list[str]:
    """A planned motion over time: the pose, the cable tensions, the pressure and the
    inputs (winch rates, valve voltage), with the bounds.

    Parameters
    ----------
    plan : object
        Any object with ``t``, ``q``, ``tensions``, ``pressure``, ``v``, ``U`` and
        ``summary()`` (the trajectory package's plan result).
    out : Path
        Output folder.
    bounds : dict, optional
        ``f_min``, ``f_max`` (N), ``P_min``, ``P_max`` (Pa) drawn as dashed lines.

    Returns
    -------
    list of str
        The files written.
    """
    t = np.asarray(plan.t)
    fig, axes = new_figure(2, 2, figsize=(11, 7), sharex=True)
    ax = axes[0, 0]
    for i, name in enumerate(("alpha", "beta", "gamma")):
        ax.plot(t, plan.q[:, i], label=f"{name} (rad)")
    ax.plot(t, plan.q[:, 3], "k--", label="h1 (m)")
    ax.set_title("pose")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    for i in range(5):
        ax.plot(t, plan.tensions[:, i], label=f"T{i + 1}")
    ax.set_title("cable tensions (N)")
    ax = axes[1, 0]
    ax.plot(t, np.asarray(plan.pressure) / 1e3, "C0")
    ax.set_title("muscle pressure (kPa)")
    ax = axes[1, 1]
    tu = t[:-1]
    for i in range(5):
        ax.step(tu, plan.v[:, i], where="post", label=f"v{i + 1} (rad/s)")
    ax.step(tu, plan.U, "k", where="post", label="U_p (V)")
    ax.set_title("inputs")
    ax.legend(fontsize=7, ncol=2)
    if bounds:
        for key in ("f_min", "f_max"):
            axes[0, 1].axhline(bounds[key], color="r", ls="--", lw=0.8)
        for key in ("P_min", "P_max"):
            axes[1, 0].axhline(bounds[key] / 1e3, color="r", ls="--", lw=0.8)
    axes[0, 1].legend(fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(plan.summary(), fontsize=8)
    return save_figure(fig, Path(out) / "plan.png")
