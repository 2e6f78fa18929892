"""`jaxik render`: the up axis (from the motion, or --up), the note on thinned clips and GIF
rates, and frame ranges reported in the user's words."""

from __future__ import annotations

import re

import numpy as np
import pytest
from PIL import Image

from conftest import shared_file
from jaxik.cli import main


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def walk_bvh():
    return shared_file("bvh", "cmu_cgspeed_walk_crlf.bvh")  # 344 frames at 120 fps, Y up


def _ink_box(path) -> tuple[int, int]:
    """Width and height of the box around the skeleton's blue pixels."""
    with Image.open(path) as im:
        img = np.asarray(im.convert("RGB")).astype(int)
    blue = (img[..., 2] > img[..., 0] + 60) & (img[..., 2] > 120)
    rows, cols = np.nonzero(blue)
    return int(np.ptp(cols)), int(np.ptp(rows))


def test_up_axis_from_the_motion_and_overridden(capsys, tmp_path, walk_bvh):
    """The walker stands (taller than wide) by default; told Z is up, it lies down."""
    code, out, err = run(capsys, "render", walk_bvh, "-o", tmp_path / "y.png", "--frames", "100")
    assert code == 0 and err == "" and "wrote" in out
    w, h = _ink_box(tmp_path / "y.png")
    assert h > 1.5 * w, (w, h)
    code, _, err = run(
        capsys, "render", walk_bvh, "-o", tmp_path / "z.png", "--frames", "100", "--up", "Z"
    )
    assert code == 0 and err == ""
    w, h = _ink_box(tmp_path / "z.png")
    assert w > 1.5 * h, (w, h)


def test_thinned_clip_says_so_and_the_gif_rate_is_true(capsys, tmp_path, walk_bvh):
    gif = tmp_path / "w.gif"
    code, out, err = run(capsys, "render", walk_bvh, "-o", gif, "--max-frames", "4")
    assert code == 0 and out.startswith("wrote")
    note = re.fullmatch(
        r"render: drawing 4 of 344 frames \(about every 114th\); "
        r"the GIF plays at (\S+) fps \(clip 120 fps\)\n",
        err,
    )
    assert note, err
    with Image.open(gif) as im:
        assert im.n_frames == 4
        stated = float(note.group(1))
        assert 1000.0 / im.info["duration"] == pytest.approx(stated, rel=5e-3)
    # real time: 3 gaps of 114.3 frames at 120 fps, about 1.05 fps
    assert stated == pytest.approx(120 * 3 / 343, rel=0.03)
    # a filmstrip is thinned to 6 panels and says so; no rate for a PNG
    code, _, err = run(capsys, "render", walk_bvh, "-o", tmp_path / "w.png")
    assert code == 0 and err == "render: drawing 6 of 344 frames (about every 69th)\n"


def test_unthinned_gif_states_its_rate(capsys, tmp_path, walk_bvh):
    gif = tmp_path / "s.gif"
    code, _, err = run(capsys, "render", walk_bvh, "-o", gif, "--frames", "0:6:2")
    assert code == 0
    # every other frame of 120 fps is 60 fps real time; a GIF frame lasts at least 20 ms
    assert err.startswith("render: the GIF plays at 50 fps (clip 120 fps), slower than real")
    assert err.count("\n") == 1
    with Image.open(gif) as im:
        assert im.n_frames == 3 and im.info["duration"] == 20


@pytest.mark.parametrize(
    "frames, message",
    [
        ("5:2", "frames 5:2 select no frames (start must be below stop)"),
        ("400:", "frames 400: select no frames (the clip has frames 0 to 343)"),
        ("344", "frame 344 is out of range for a clip of 344 frames"),
        ("0:10:0", "--frames '0:10:0': the step must be positive"),
    ],
)
def test_bad_frame_ranges_in_user_words(capsys, tmp_path, walk_bvh, frames, message):
    code, out, err = run(capsys, "render", walk_bvh, "-o", tmp_path / "x.png", "--frames", frames)
    assert code == 2 and out == ""
    assert err == f"jaxik: error: {message}\n"
    assert "slice(" not in err and "None" not in err
    assert not (tmp_path / "x.png").exists()


def test_max_frames_must_be_positive(capsys, tmp_path, walk_bvh):
    code, _, err = run(capsys, "render", walk_bvh, "-o", tmp_path / "x.gif", "--max-frames", "0")
    assert code == 2 and err == "jaxik: error: --max-frames 0: must be at least 1\n"
