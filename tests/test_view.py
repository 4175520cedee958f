"""The 3-D view and the animations (issue 16): the drawing is the model's geometry,
an animation has the frames its duration and rate ask for, the CLI writes them."""

import math
import shutil

import numpy as np
import pytest
from conftest import random_poses
from PIL import Image

from analysis.view import PlatformView, animate_run, pose_figure
from cpppms_ocp import OptionError, make_reference
from cpppms_ocp.cli import main
from mpc import PDController, SimulationResult, simulate


def test_cable_end_points_are_the_models_attachment_points(model, rng):
    p = model.params
    view = PlatformView(model)
    # the exits from eq. 1, independently of the model's functions
    A = np.array([[p.Ra * math.cos(f), p.Ra * math.sin(f), 0.0] for f in p.phi])
    for q in random_poses(rng, 8):
        view.draw(q, np.linspace(p.f_min, p.f_max, 5), p.P_mean, q_ref=model.home)
        seg = view.cable_segments()
        B = np.array(model.cable_attachments(q).full()).T
        np.testing.assert_allclose(seg[:, 0], A, atol=1e-12)
        np.testing.assert_allclose(seg[:, 1], B, atol=1e-12)
        # each drawn cable is as long as the model's cable
        S = np.array(model.cable_lengths(q).full()).ravel()
        np.testing.assert_allclose(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1), S, rtol=1e-12)


def test_colours_follow_the_fixed_tension_scale(model):
    p = model.params
    view = PlatformView(model)
    view.draw(model.home, [p.f_min, p.f_min, p.f_max, p.f_max, p.f_mean], p.P_max)
    cols = [line.get_color() for line in view.cables]
    cmap = __import__("matplotlib").colormaps["coolwarm"]
    np.testing.assert_allclose(cols[0], cmap(0.0))
    np.testing.assert_allclose(cols[2], cmap(1.0))


@pytest.fixture(scope="module")
def short_run(model, tmp_path_factory):
    run = simulate(model, PDController(model), make_reference("nod"), 0.4, 1e-3)
    folder = tmp_path_factory.mktemp("run")
    run.save(folder, "pd")
    return folder / "pd"


@pytest.mark.slow
def test_an_animation_has_the_expected_frames(short_run, tmp_path):
    run = SimulationResult.load(short_run)
    files = animate_run(run, tmp_path / "a.gif", fps=20)
    with Image.open(files[0]) as im:
        assert im.n_frames == len(np.arange(0.0, 0.4 + 1e-9, 1 / 20))  # 9
    animate_run(run, tmp_path / "b.gif", fps=20, speedup=2.0)
    with Image.open(tmp_path / "b.gif") as im:
        assert im.n_frames == 5
    with pytest.raises(OptionError, match=r"must end in .gif or .mp4"):
        animate_run(run, tmp_path / "a.avi")
    with pytest.raises(OptionError, match=r"fps = 0 must be a finite number > 0"):
        animate_run(run, tmp_path / "a.gif", fps=0)
    if shutil.which("ffmpeg") is None:
        with pytest.raises(OptionError, match=r"needs ffmpeg on the PATH"):
            animate_run(run, tmp_path / "a.mp4")


@pytest.mark.slow
def test_cli_pose_and_animate(short_run, tmp_path, capsys):
    assert (
        main(["pose", "--q", "0.1", "0.3", "-0.2", "0.42", "--out", str(tmp_path / "p.png")]) == 0
    )
    with Image.open(tmp_path / "p.png") as im:
        assert im.size[0] > 300
    assert (
        main(["animate", str(short_run) + ".npz", "--out", str(tmp_path / "r.gif"), "--quiet"]) == 0
    )
    assert (tmp_path / "r.gif").exists()
    capsys.readouterr()
    assert main(["animate", str(tmp_path / "none.npz"), "--out", str(tmp_path / "x.gif")]) == 2
    assert "a saved run is a .npz" in capsys.readouterr().err
    assert main(["pose", "--q", "0", "0", "0", "0.6", "--out", str(tmp_path / "p.png")]) == 2
    assert "h1 = 0.6 m" in capsys.readouterr().err


def test_pose_figure_checks_its_file(model, tmp_path):
    with pytest.raises(OptionError, match=r"must end in .png, .pdf or .svg"):
        pose_figure(model, model.home, tmp_path / "p.jpg")
    assert pose_figure(model, model.home, tmp_path / "p.svg")[0].endswith("p.svg")


@pytest.mark.slow
def test_compare_animate_writes_one_gif_per_controller(tmp_path, capsys):
    out = tmp_path / "cmp"
    code = main(
        ["compare", "--t-final", "0.3", "--controllers", "pd (tuned),smc (tuned)",
         "--no-figures", "--quiet", "--animate", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    gifs = sorted(p.name for p in (out / "animations").glob("*.gif"))
    assert gifs == ["pd__tuned.gif", "smc__tuned.gif"]
    capsys.readouterr()
    assert main(["compare", "--animate", "--t-final", "0.3"]) == 2
    assert "--animate needs --out" in capsys.readouterr().err
