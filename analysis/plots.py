"""Figures (matplotlib, Agg backend), written atomically."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cpppms_ocp.io import atomic_write_bytes  # noqa: E402
from cpppms_ocp.model import CpppmsModel  # noqa: E402

__all__ = ["save_figure", "study_figures"]


def save_figure(fig, path: Path, formats=("png",)) -> list[str]:
    """Save ``fig`` as ``path`` with each suffix in ``formats``, atomically."""
    out = []
    for fmt in formats:
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt, dpi=120, bbox_inches="tight")
        target = Path(path).with_suffix("." + fmt)
        atomic_write_bytes(target, buf.getvalue())
        out.append(str(target))
    plt.close(fig)
    return out


def _label(name, res):
    return f"{name} (diverged at {res.diverged_at:.2f} s)" if res.diverged else name


def study_figures(runs: dict, out: Path) -> list[str]:
    """Figs. 11-18 of the paper for every run, overlaid."""
    out = Path(out)
    files: list[str] = []
    model = None
    # Fig. 11: end-effector path (x-y projection of r_OE), reference and actual
    fig, ax = plt.subplots(figsize=(5.5, 5))
    first = True
    for name, res in runs.items():
        if model is None:
            model = CpppmsModel()
        f = model.end_effector.map(len(res.t))
        rE = np.array(f(res.q.T).full())
        if first:
            rR = np.array(f(res.q_r.T).full())
            ax.plot(rR[0], rR[1], "k--", lw=1.5, label="reference")
            first = False
        ax.plot(rE[0], rE[1], lw=1, label=_label(name, res))
    ax.set_xlabel("x_E (m)")
    ax.set_ylabel("y_E (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("Fig. 11: end-effector tracking (projection on the base plane)")
    ax.legend(fontsize=7)
    files += save_figure(fig, out / "fig11_end_effector")

    def series(fig_id, title, getter, ylabels, fname):
        n = len(ylabels)
        fig, axes = plt.subplots(n, 1, figsize=(7, 1.9 * n + 0.6), sharex=True, squeeze=False)
        for name, res in runs.items():
            data = getter(res)
            for i in range(n):
                axes[i, 0].plot(
                    res.t, data[:, i] if data.ndim > 1 else data, lw=0.9, label=_label(name, res)
                )
        for i, yl in enumerate(ylabels):
            axes[i, 0].set_ylabel(yl)
            axes[i, 0].grid(alpha=0.3)
        axes[-1, 0].set_xlabel("t (s)")
        axes[0, 0].set_title(f"Fig. {fig_id}: {title}")
        axes[0, 0].legend(fontsize=7, loc="best")
        return save_figure(fig, out / fname)

    files += series(
        12,
        "angle errors q - q_r",
        lambda r: r.errors()[0][:, :3],
        ["e_alpha (rad)", "e_beta (rad)", "e_gamma (rad)"],
        "fig12_angle_errors",
    )
    files += series(
        13,
        "angle-rate errors",
        lambda r: r.errors()[1][:, :3],
        ["de_alpha (rad/s)", "de_beta (rad/s)", "de_gamma (rad/s)"],
        "fig13_angle_rate_errors",
    )
    files += series(
        14,
        "support length error",
        lambda r: r.errors()[0][:, 3],
        ["e_h1 (m)"],
        "fig14_length_error",
    )
    files += series(
        15,
        "support length-rate error",
        lambda r: r.errors()[1][:, 3],
        ["de_h1 (m/s)"],
        "fig15_length_rate_error",
    )
    files += series(
        16,
        "pulley angles",
        lambda r: r.theta,
        [f"theta_{i} (rad)" for i in range(1, 6)],
        "fig16_pulley_angles",
    )
    files += series(17, "muscle pressure", lambda r: r.pressure, ["P (Pa)"], "fig17_pressure")
    files += series(18, "valve voltage", lambda r: r.U, ["U_p (V)"], "fig18_valve_voltage")
    return files
