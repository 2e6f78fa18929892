"""Pictures (non-blank, right size, animated) and the convert/render commands."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.figure import Figure
from PIL import Image

from conftest import shared_bvh_files, shared_file
from jaxik.cli import main
from jaxik.examples import default_character
from jaxik.mesh import capsules
from jaxik.viz import plot_skeleton, render_frames, save_gif, select_frames


@pytest.fixture(scope="module")
def walk():
    c = default_character(num_frames=12)
    return c.skeleton, c.motion


def _ink(path) -> np.ndarray:
    """Fraction of non-white pixels per colour class of a PNG."""
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).astype(int)


def _assert_not_blank(path, min_ink=0.003):
    img = _ink(path)
    dark = np.any(img < 200, axis=-1)
    assert dark.mean() > min_ink, f"{path}: only {dark.mean():.4f} of the pixels are drawn"
    # the skeleton colour (blue lines) is there
    blue = (img[..., 2] > img[..., 0] + 60) & (img[..., 2] > 120)
    assert blue.sum() > 50


def test_plot_skeleton_returns_a_figure(walk, tmp_path):
    sk, mo = walk
    fig = plot_skeleton(sk, mo, frames=[0, 6], title="walk")
    assert isinstance(fig, Figure) and len(fig.axes) == 2
    fig.savefig(tmp_path / "p.png")
    _assert_not_blank(tmp_path / "p.png")
    one = plot_skeleton(sk, mo.frame(3))
    assert len(one.axes) == 1


def test_filmstrip_compares_motions_with_one_camera(walk, tmp_path):
    sk, mo = walk
    path = tmp_path / "strip.png"
    fig = render_frames(sk, [mo, mo[::2]], slice(0, 6), path, labels=["a", "b"], max_panels=3)
    assert path.exists() and len(fig.axes) == 6
    lims = {(ax.get_xlim(), ax.get_ylim(), ax.get_zlim()) for ax in fig.axes}
    assert len(lims) == 1, "every panel uses the same camera"
    with Image.open(path) as im:
        w, h = im.size
    assert 1.2 * h < w < 1.8 * h  # 3 frames by 2 motions
    _assert_not_blank(path)


def test_mesh_render_is_shaded(walk, tmp_path):
    sk, mo = walk
    path = tmp_path / "mesh.png"
    render_frames(sk, [mo], [0], path, mesh=capsules(sk), panel_size=3)
    img = _ink(path)
    body = (
        (np.abs(img[..., 0] - 0xC9) < 60) & (np.abs(img[..., 2] - 0xA6) < 60) & (img.sum(-1) < 700)
    )
    assert body.sum() > 500, "the shaded body is drawn"
    shades = np.unique(img[body].sum(-1) // 12)
    assert len(shades) > 5, "faces are shaded differently"


def test_gif_is_animated(walk, tmp_path):
    sk, mo = walk
    path = save_gif(sk, [mo, mo], tmp_path / "walk.gif", frames=slice(0, 12, 4), labels=["x", "y"])
    with Image.open(path) as im:
        assert im.n_frames == 3
        frames = []
        for k in range(im.n_frames):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB")).astype(int))
        assert abs(im.info["duration"] - 1000 / 7.5) <= 10  # GIF stores centiseconds
    assert np.abs(frames[0] - frames[2]).sum() > 0


def test_mesh_gif_draws_each_frame_once(walk, tmp_path):
    """Each GIF frame shows the shaded body once: earlier frames' meshes are removed (a
    leftover would add body pixels frame after frame)."""
    sk, mo = walk
    n = mo.num_frames
    frames = [0, n // 2, n - 1]
    path = save_gif(sk, [mo], tmp_path / "body.gif", frames=frames, mesh=capsules(sk))
    counts = []
    with Image.open(path) as im:
        for k in range(im.n_frames):
            im.seek(k)
            img = np.asarray(im.convert("RGB")).astype(int)
            body = (np.abs(img[..., 0] - 0xC9) < 60) & (np.abs(img[..., 2] - 0xA6) < 60)
            counts.append(int((body & (img.sum(-1) < 700)).sum()))
    assert len(counts) == 3 and min(counts) > 200, counts
    assert max(counts) < 1.3 * min(counts), counts


def test_select_frames():
    assert select_frames(None, 5) == [0, 1, 2, 3, 4]
    assert select_frames(slice(1, None, 2), 6) == [1, 3, 5]
    assert select_frames(-1, 4) == [3]
    assert select_frames(None, 100, 4) == [0, 33, 66, 99]
    with pytest.raises(ValueError, match="frame 9 is out of range"):
        select_frames([9], 4)
    with pytest.raises(ValueError, match="the frame list is empty"):
        select_frames([], 4)


@pytest.mark.parametrize(
    "frames, message",
    [
        (slice(5, 2), "frames 5:2 select no frames (start must be below stop)"),
        (slice(3, 3), "frames 3:3 select no frames (start must be below stop)"),
        (slice(-1, -3), "frames -1:-3 select no frames (start must be below stop)"),
        (slice(20, None), "frames 20: select no frames (the clip has frames 0 to 9)"),
        (slice(None, 0), "frames :0 select no frames (start must be below stop)"),
        (slice(0, 5, 0), "frames 0:5:0: the step must not be 0"),
        (slice(2, 5, -1), "frames 2:5:-1 select no frames (a negative step needs start above"),
    ],
)
def test_select_frames_errors_in_user_words(frames, message):
    with pytest.raises(ValueError) as e:
        select_frames(frames, 10)
    assert message in str(e.value)
    assert "slice(" not in str(e.value) and "None" not in str(e.value)


# ----------------------------------------------------------------------------------------------
# the commands


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_render_png_and_gif(capsys, tmp_path):
    glb = shared_file("gltf", "RiggedSimple.glb")
    code, out, err = _run(
        capsys, "render", glb, "-o", tmp_path / "r.png", "--mesh", "--frames", "0:40:20"
    )
    assert code == 0 and err == "" and "wrote" in out
    img = _ink(tmp_path / "r.png")
    assert np.any(img < 200, axis=-1).mean() > 0.003
    code, out, err = _run(capsys, "render", glb, "-o", tmp_path / "r.gif", "--frames", "0:3")
    assert code == 0
    with Image.open(tmp_path / "r.gif") as im:
        assert im.n_frames == 3


@pytest.mark.skipif(not shared_bvh_files(), reason="shared BVH files are absent")
def test_cli_convert_round_trip(capsys, tmp_path):
    from jaxik.io.bvh import format_bvh_string, load_bvh

    bvh = shared_file("bvh", "fairmotion_sinusoidal.bvh")
    code, out, _ = _run(capsys, "convert", bvh, tmp_path / "s.ikf", "--mesh")
    assert code == 0 and (tmp_path / "s.ikm").exists() and "1 mesh" in out
    assert _run(capsys, "convert", tmp_path / "s.ikf", tmp_path / "s.glb")[0] == 0
    assert _run(capsys, "convert", tmp_path / "s.ikf", tmp_path / "back.bvh")[0] == 0
    assert format_bvh_string(*load_bvh(tmp_path / "back.bvh")) == format_bvh_string(*load_bvh(bvh))
    code, out, _ = _run(capsys, "convert", tmp_path / "s.glb", tmp_path / "g.bvh")
    assert code == 0 and "120 frames at 60 fps" in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["render", "{tmp}/missing.bvh", "-o", "{tmp}/x.png"], "no such file: {tmp}/missing.bvh"),
        (["render", "{glb}", "-o", "{tmp}/x.jpg"], "render writes .png or .gif"),
        (["render", "{glb}", "-o", "{tmp}/x.png", "--frames", "a:b"], "--frames 'a:b'"),
        (["render", "{glb}", "-o", "{tmp}/x.png", "--frames", "500"], "frame 500 is out of range"),
        (["render", "{glb}", "-o", "{tmp}/x.png", "--animation", "Jump"], "no animation 'Jump'"),
        (["convert", "{glb}", "{tmp}/x.fbx"], "cannot write {tmp}/x.fbx"),
        (["convert", "{tmp}/bad.glb", "{tmp}/x.bvh"], "header.magic"),
        (["convert", "{tmp}/x.txt", "{tmp}/x.bvh"], "cannot read '.txt'"),
    ],
)
def test_cli_errors_are_one_line(capsys, tmp_path, argv, message):
    glb = shared_file("gltf", "RiggedSimple.glb")
    (tmp_path / "bad.glb").write_bytes(b"NOPE" + bytes(20))
    (tmp_path / "x.txt").write_text("hello")
    fill = {"tmp": str(tmp_path), "glb": str(glb)}
    code, out, err = _run(capsys, *(a.format(**fill) for a in argv))
    assert code == 2 and out == ""
    assert err.startswith("jaxik: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert message.format(**fill) in err
