"""Figures of an identification: measured against fitted channels, the intervals."""

from __future__ import annotations

import io

import numpy as np

from cpppms_ocp.io import atomic_write_bytes


def atomic_savefig(fig, path) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())
    return str(path)


#: the channels shown (index into FIT_CHANNELS) and their labels
_SHOWN = ((8, "IMU beta", "rad"), (5, "support length", "m"), (6, "pressure", "Pa"),
          (0, "load cell 1", "N"), (11, "IMU rate y", "rad/s"))  # fmt: skip


def plot_fit(result, path) -> str:
    """The measured samples and the fitted model's readings of five channels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(_SHOWN), 1, figsize=(8, 9), sharex=True)
    for ax, (j, name, unit) in zip(axes, _SHOWN):
        ok = np.isfinite(result.measured[:, j])
        ax.plot(result.t[ok], result.measured[ok, j], ".", ms=1.5, color="0.6", label="measured")
        ax.plot(result.t[ok], result.simulated[ok, j], "-", lw=1.0, color="C0", label="model")
        ax.set_ylabel(f"{name} [{unit}]", fontsize=8)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"identification: {result.status.value}, residual scale "
                 f"{result.residual_scale:.3f}")  # fmt: skip
    fig.tight_layout()
    out = atomic_savefig(fig, path)
    plt.close(fig)
    return out


def plot_intervals(result, path) -> str:
    """Each estimate's 95 % interval relative to its typical size (its scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pars = result.parameters
    scale = np.array([p.scale for p in pars])
    nominal = np.array([p.nominal for p in pars])
    est = (result.estimates - nominal) / scale
    half = (result.intervals[:, 1] - result.intervals[:, 0]) / 2 / scale
    fig, ax = plt.subplots(figsize=(8, 0.3 * len(pars) + 1.5))
    y = np.arange(len(pars))
    ax.errorbar(est, y, xerr=half, fmt="o", ms=3, capsize=2)
    ax.axvline(0.0, color="0.7", lw=0.8)
    ax.set_yticks(y, [p.name for p in pars], fontsize=8)
    ax.set_xlabel("(estimate - nominal) / scale, with its 95 % interval")
    fig.tight_layout()
    out = atomic_savefig(fig, path)
    plt.close(fig)
    return out
