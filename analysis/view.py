"""See the platform: a 3-D drawing of the CPPPMS at a pose, and animations of runs.

The drawing comes from the model's own geometry (:meth:`PlatformView.geometry`):
the cable exits A_i on the Bottom-platform, the attachments B_i on the Up-platform
(``CpppmsModel.cable_attachments``), the support from the base centre O to its tip
C, the end effector E. Cables are coloured by tension on the fixed scale
[f_min, f_max], the support by pressure on [P_min, P_max]; the reference pose is a
grey ghost. Figures are made without pyplot (no backend, no window).
"""

from __future__ import annotations

import io
import math
import os
import shutil
import subprocess
import textwrap
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib import cm, colors, ticker
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from cpppms_ocp.errors import OptionError
from cpppms_ocp.io import atomic_write_bytes
from cpppms_ocp.model import CpppmsModel
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.results import RunRecord

__all__ = [
    "ANIMATION_FORMATS",
    "PAPER_INSTANTS",
    "PlatformView",
    "animate_run",
    "pose_figure",
    "poses_figure",
]

#: file suffixes :func:`animate_run` writes (mp4 needs ffmpeg on the PATH)
ANIMATION_FORMATS = (".gif", ".mp4")
TENSION_CMAP, PRESSURE_CMAP = "coolwarm", "viridis"


class PlatformView:
    """A 3-D drawing of the CPPPMS whose artists are updated in place.

    Parameters
    ----------
    model : CpppmsModel
        The platform (geometry and bounds).
    figsize : (float, float)
        Figure size in inches.
    dpi : int
        Resolution of the rendered frames.
    ax : Axes3D, optional
        Draw into these axes of an existing figure (a panel of a grid) instead of a
        figure of its own; the figure then carries the colour bars.
    """

    @checked_keywords
    def __init__(self, model: CpppmsModel, figsize=(6.4, 5.2), dpi: int = 90, *, ax=None):
        if not isinstance(model, CpppmsModel):
            raise TypeError(f"model must be a CpppmsModel, got {type(model).__name__}")
        self.model = model
        p = model.params
        self.tension_norm = colors.Normalize(p.f_min, p.f_max)
        self.pressure_norm = colors.Normalize(p.P_min, p.P_max)
        if ax is None:
            self.fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
            self.canvas = FigureCanvasAgg(self.fig)
            self.ax = self.fig.add_subplot(projection="3d")
        else:
            self.fig, self.ax, self.canvas = ax.figure, ax, None
        self._colorbars = ax is None
        # polygon orders: the exits by phi, the attachments by psi
        self._order_A = np.argsort(np.mod(np.array(p.phi), 2 * math.pi))
        self._order = np.argsort(np.mod(np.array(p.psi), 2 * math.pi))
        self._build_artists()

    # ------------------------------------------------------------------ geometry
    def geometry(self, q) -> dict[str, np.ndarray]:
        """Points of the drawing at pose ``q`` (m, in K_O).

        Parameters
        ----------
        q : array (4,)
            Pose (rad, rad, rad, m).

        Returns
        -------
        dict
            ``A`` (3, 5) cable exits, ``B`` (3, 5) attachments, ``C`` (3,) support
            tip, ``E`` (3,) end effector, ``O`` (3,) base centre.
        """
        m = self.model
        B = np.array(m.cable_attachments(q).full())
        S = np.array(m.cable_lengths(q).full()).ravel()
        s = np.array(m.cable_directions(q).full())
        return {
            "A": B - s * S,  # A_i = B_i - S_i s_i: the model's own cable geometry
            "B": B,
            "C": np.array([0.0, 0.0, float(q[3])]),
            "E": np.array(m.end_effector(q).full()).ravel(),
            "O": np.zeros(3),
        }

    # ------------------------------------------------------------------ artists
    def _build_artists(self) -> None:
        ax, m, p = self.ax, self.model, self.model.params
        g = self.geometry(m.home)
        A = g["A"][:, self._order_A]
        self.base = Poly3DCollection([A.T], facecolor="0.85", edgecolor="0.4", alpha=0.6)
        ax.add_collection3d(self.base)
        self.up = Poly3DCollection([g["B"].T], facecolor="tab:orange", edgecolor="k", alpha=0.5)
        ax.add_collection3d(self.up)
        self.ghost = Poly3DCollection(
            [g["B"].T], facecolor="none", edgecolor="0.45", linestyle="--", linewidth=1.0
        )
        ax.add_collection3d(self.ghost)
        self.cables = [ax.plot([], [], [], lw=2.2)[0] for _ in range(5)]
        (self.support,) = ax.plot([], [], [], lw=6, solid_capstyle="butt")
        (self.effector,) = ax.plot([], [], [], "k.", ms=6)
        self.text = ax.text2D(0.02, 0.98, "", transform=ax.transAxes, va="top", fontsize=8)
        r = 1.25 * max(p.Ra, p.Rb)
        ax.set_xlim(-r, r)
        ax.set_ylim(-r, r)
        ax.set_zlim(0.0, p.h1_range[1] + p.h2)
        ax.set_box_aspect((2 * r, 2 * r, p.h1_range[1] + p.h2))
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        if self._colorbars:
            self.colorbars(ax)

    def colorbars(self, ax, shrink: float = 0.55, location: str = "right") -> None:
        """The tension and pressure colour bars beside ``ax`` (one axes or a list)."""
        sm_T = cm.ScalarMappable(self.tension_norm, TENSION_CMAP)
        sm_P = cm.ScalarMappable(self.pressure_norm, PRESSURE_CMAP)
        kw = {"ax": ax, "shrink": shrink, "location": location}
        self.fig.colorbar(sm_T, pad=0.02, label="cable tension (N)", **kw)
        bar = self.fig.colorbar(sm_P, pad=0.08, label="muscle pressure (kPa)", **kw)
        bar.formatter = ticker.FuncFormatter(lambda v, _: f"{v / 1e3:.0f}")
        bar.update_ticks()

    def draw(self, q, tensions=None, pressure=None, q_ref=None, text: str = "") -> None:
        """Put the platform at ``q``.

        Parameters
        ----------
        q : array (4,)
            Pose (rad, rad, rad, m).
        tensions : array (5,), optional
            Cable tensions (N) for the colours (grey if None).
        pressure : float, optional
            Muscle pressure (Pa) for the support's colour (grey if None).
        q_ref : array (4,), optional
            Reference pose, drawn as a ghost.
        text : str
            Caption in the upper left corner.
        """
        g = self.geometry(q)
        A, B, C = g["A"], g["B"], g["C"]
        self.up.set_verts([B[:, self._order].T])
        for i, line in enumerate(self.cables):
            line.set_data_3d([A[0, i], B[0, i]], [A[1, i], B[1, i]], [A[2, i], B[2, i]])
            if tensions is None:
                line.set_color("0.5")
            else:
                line.set_color(_cmap(TENSION_CMAP)(self.tension_norm(float(tensions[i]))))
        self.support.set_data_3d([0.0, C[0]], [0.0, C[1]], [0.0, C[2]])
        self.support.set_color(
            "0.5" if pressure is None else _cmap(PRESSURE_CMAP)(self.pressure_norm(pressure))
        )
        self.effector.set_data_3d([g["E"][0]], [g["E"][1]], [g["E"][2]])
        if q_ref is None:
            self.ghost.set_visible(False)
        else:
            self.ghost.set_visible(True)
            self.ghost.set_verts([self.geometry(q_ref)["B"][:, self._order].T])
        self.text.set_text(text)

    def cable_segments(self) -> np.ndarray:
        """The drawn cables' end points, (5, 2, 3): A_i then B_i (m)."""
        return np.array([np.array(line.get_data_3d()).T for line in self.cables])

    def render(self) -> np.ndarray:
        """The current drawing as an RGB image (H, W, 3) of uint8 (a view with a
        figure of its own)."""
        if self.canvas is None:
            raise TypeError("a view drawn into another figure's axes renders with that figure")
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


def _cmap(name: str):
    return matplotlib.colormaps[name]


def _pose_caption(q, tensions, pressure) -> str:
    T = ", ".join(f"{v:.0f}" for v in tensions)
    return (
        f"q = [{', '.join(f'{v:.3f}' for v in q)}] (rad, m)\n"
        f"T = [{T}] N, P = {pressure / 1e3:.1f} kPa"
    )


@checked_keywords
def pose_figure(model: CpppmsModel, q, out, *, tensions=None, pressure=None) -> list[str]:
    """The still 3-D picture at pose ``q``; by default with the tensions and pressure
    the realtime allocator gives for holding the pose at rest.

    Parameters
    ----------
    model : CpppmsModel
        The platform.
    q : array (4,)
        Pose (rad, rad, rad, m).
    out : path-like
        Image file (``.png``, ``.pdf`` or ``.svg``).
    tensions : array (5,), optional
        Tensions to show (N); default the allocation's.
    pressure : float, optional
        Pressure to show (Pa); default the allocation's.

    Returns
    -------
    list of str
        The file written.
    """
    out = Path(out)
    if out.suffix not in (".png", ".pdf", ".svg"):
        raise OptionError(f"out = {str(out)!r} must end in .png, .pdf or .svg")
    q = model.check_q(q)
    caption = ""
    if tensions is None or pressure is None:
        from cpppms_ocp.allocation import Allocator, static_demand

        res = Allocator(model, "realtime").solve(q, np.zeros(4), static_demand(model, q))
        tensions = res.tensions if tensions is None else tensions
        pressure = res.pressure if pressure is None else pressure
        caption = f"\nallocation: {res.message}"
    view = PlatformView(model)
    view.draw(q, tensions, pressure, text=_pose_caption(q, tensions, pressure) + caption)
    buf = io.BytesIO()
    view.fig.savefig(buf, format=out.suffix[1:])
    atomic_write_bytes(out, buf.getvalue())
    return [str(out)]


#: the paper's Fig. 19: the instants its poses are drawn at (s)
PAPER_INSTANTS = (1.6, 3.3, 6.6, 8.3)


@checked_keywords
def poses_figure(
    runs: dict, out, *, instants=PAPER_INSTANTS, model: CpppmsModel | None = None
) -> list[str]:
    """Fig. 19 of the paper: the platform's poses at a few instants of each run, one
    row per run and one column per instant, each panel as the 3-D view draws it
    (cables coloured by tension, the support by pressure, the reference as a grey
    ghost). A run that diverged before an instant, or whose record ends before it,
    is named in that panel, not drawn.

    The PNG carries the instants drawn in its ``Description`` text chunk
    (``"instants (s): 1.6, 3.3, 6.6, 8.3"``).

    Parameters
    ----------
    runs : dict
        Label to a run (:class:`~cpppms_ocp.results.RunRecord`).
    out : path-like
        ``.png`` file.
    instants : sequence of float
        Times of the columns (s), >= 0, increasing; default the paper's.
    model : CpppmsModel, optional
        The platform; default the first run's plant parameters.

    Returns
    -------
    list of str
        The file written.
    """
    out = Path(out)
    if out.suffix != ".png":
        raise OptionError(f"out = {str(out)!r} must end in .png")
    bad = [name for name, run in runs.items() if not isinstance(run, RunRecord)]
    if bad or not runs:
        raise TypeError(f"runs must map names to run records (RunRecord); not records: {bad}")
    times = np.asarray(instants, dtype=float).reshape(-1)
    if times.size == 0 or not np.all(np.isfinite(times)) or np.any(times < 0):
        raise OptionError(f"instants = {list(instants)} s must be finite times >= 0")
    if np.any(np.diff(times) <= 0):
        raise OptionError(f"instants = {times.tolist()} s must increase")
    if model is None:
        from cpppms_ocp.params import Params

        params = next(iter(runs.values())).metadata.get("params")
        model = CpppmsModel(Params.from_mapping(params) if params else Params())
    nr, nc = len(runs), len(times)
    fig = Figure(figsize=(3.3 * nc, 3.0 * nr + 1.2), dpi=100, layout="constrained")
    canvas = FigureCanvasAgg(fig)
    axes = [[fig.add_subplot(nr, nc, i * nc + j + 1, projection="3d") for j in range(nc)]
            for i in range(nr)]  # fmt: skip
    view = None
    for i, (name, run) in enumerate(runs.items()):
        for j, t in enumerate(times):
            ax = axes[i][j]
            title = f"{name}, t = {t:g} s"
            note = _pose_note(run, t)
            if note:
                ax.set_axis_off()
                ax.text2D(0.5, 0.5, f"{name}:\n{note}", transform=ax.transAxes, ha="center",
                          va="center", fontsize=9, color="firebrick", wrap=True)  # fmt: skip
                ax.set_title(title, fontsize=9)
                continue
            k = int(np.argmin(np.abs(run.t - t)))
            view = PlatformView(model, ax=ax)
            view.draw(run.q[k], run.tensions[k], float(run.pressure[k]), q_ref=run.q_r[k])
            err = float(np.max(np.abs(run.q[k, :3] - run.q_r[k, :3])))
            ax.set_title(f"{title}\nangle error {err:.1e} rad", fontsize=9)
            ax.view_init(elev=20, azim=-60)
            ax.set_xticklabels([])
            ax.set_yticklabels([])
            ax.set_zticklabels([])
            ax.set_xlabel("")
            ax.set_ylabel("")
            ax.set_zlabel("")
    if view is not None:
        view.colorbars([a for row in axes for a in row], shrink=0.35, location="bottom")
    fig.suptitle("Fig. 19: poses at the instants (grey dashes: the reference)", fontsize=10)
    buf = io.BytesIO()
    canvas.print_png(
        buf, metadata={"Description": "instants (s): " + ", ".join(f"{t:g}" for t in times)}
    )
    atomic_write_bytes(out, buf.getvalue())
    return [str(out)]


def _pose_note(run, t: float) -> str:
    """Why ``run`` has no pose at ``t`` ('' if it has one)."""
    if run.diverged and run.diverged_at is not None and run.diverged_at <= t:
        reason = textwrap.fill(run.reason, 34)
        return f"diverged at t = {run.diverged_at:.2f} s\n{reason}"
    if len(run.t) == 0 or t > run.t[-1] + 1e-9:
        end = f"{run.t[-1]:g} s" if len(run.t) else "no record"
        return f"no pose: the record ends at {end}" if len(run.t) else "no record"
    return ""


@checked_keywords
def animate_run(
    run: RunRecord,
    out,
    *,
    model: CpppmsModel | None = None,
    fps: float = 25.0,
    speedup: float = 1.0,
    progress: bool = False,
) -> list[str]:
    """An animation of a closed-loop run: the platform, cables coloured by tension,
    the support by pressure, the reference as a ghost, time and tracking error on
    screen. A diverged run ends where it stopped, with the reason.

    Parameters
    ----------
    run : RunRecord
        The run (:class:`~cpppms_ocp.results.RunRecord`; the simulator's result is
        one, and so is a saved run loaded back).
    out : path-like
        ``.gif`` (Pillow) or ``.mp4`` (needs ffmpeg on the PATH).
    model : CpppmsModel, optional
        The platform; default the run's plant parameters (``metadata["params"]``)
        or the defaults.
    fps : float
        Frames per second of the file, > 0.
    speedup : float
        Simulated seconds per second of animation, > 0.
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    list of str
        The file written.
    """
    out = Path(out)
    if out.suffix not in ANIMATION_FORMATS:
        raise OptionError(f"out = {str(out)!r} must end in {' or '.join(ANIMATION_FORMATS)}")
    if out.suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise OptionError(f"out = {str(out)!r}: .mp4 needs ffmpeg on the PATH; write a .gif")
    for name, value in (("fps", fps), ("speedup", speedup)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise OptionError(f"{name} = {value!r} must be a number > 0")
        if not 0 < value < math.inf:
            raise OptionError(f"{name} = {value!r} must be a finite number > 0")
    if not isinstance(run, RunRecord):
        raise TypeError(f"run must be a run record (cpppms_ocp.results.RunRecord), got {run!r}")
    if len(run.t) == 0:
        raise OptionError("the run logged no sample: nothing to animate")
    if model is None:
        from cpppms_ocp.params import Params

        params = run.metadata.get("params")
        model = CpppmsModel(Params.from_mapping(params) if params else Params())
    times = np.arange(0.0, float(run.t[-1]) + 1e-9, speedup / fps)
    index = np.clip(np.searchsorted(run.t, times - 1e-9), 0, len(run.t) - 1)
    view = PlatformView(model)
    name = run.metadata.get("label") or run.metadata.get("controller", {}).get("controller", "")
    frames = []
    steps = range(len(index))
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc=f"animate {name}", unit="frame", leave=False)
    e_q = run.q - run.q_r
    for k in steps:
        i = int(index[k])
        caption = (
            f"{name}  t = {run.t[i]:.2f} s\n"
            f"|e_angle| = {np.max(np.abs(e_q[i, :3])):.2e} rad, |e_h1| = {abs(e_q[i, 3]):.2e} m"
        )
        if run.diverged and k == len(index) - 1:
            caption += f"\ndiverged at t = {run.diverged_at:.3f} s: {run.reason}"
        view.draw(run.q[i], run.tensions[i], float(run.pressure[i]), run.q_r[i], caption)
        frames.append(view.render())
    if out.suffix == ".gif":
        data = _gif(frames, fps)
    else:
        data = _mp4(frames, fps)
    atomic_write_bytes(out, data)
    return [str(out)]


def _gif(frames: list[np.ndarray], fps: float) -> bytes:
    from PIL import Image

    images = [
        Image.fromarray(f).quantize(colors=128, method=Image.Quantize.FASTOCTREE) for f in frames
    ]
    buf = io.BytesIO()
    images[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=int(round(1000.0 / fps)),
        loop=0,
        disposal=1,
    )
    return buf.getvalue()


def _mp4(frames: list[np.ndarray], fps: float) -> bytes:
    h, w, _ = frames[0].shape
    h2, w2 = h - h % 2, w - w % 2  # yuv420p needs even sizes
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"cpppms-{os.getpid()}.mp4"
    cmd = [
        "ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
        "-s", f"{w2}x{h2}", "-r", f"{fps:g}", "-i", "-", "-pix_fmt", "yuv420p", str(tmp),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
    for f in frames:
        proc.stdin.write(np.ascontiguousarray(f[:h2, :w2]).tobytes())
    proc.stdin.close()
    if proc.wait() != 0:
        raise RuntimeError("ffmpeg failed to write the animation")
    try:
        return tmp.read_bytes()
    finally:
        tmp.unlink(missing_ok=True)
