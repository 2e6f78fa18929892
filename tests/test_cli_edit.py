"""`jaxik demo` and `jaxik edit` end to end, and their one-line errors."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from jaxik.cli import main
from jaxik.examples import default_character
from jaxik.fk import fk_serial
from jaxik.io import load_bvh, save_bvh


def _image_is_not_blank(path):
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        frames = getattr(im, "n_frames", 1)
        arr = np.asarray(im.convert("RGB"), dtype=float)
    assert arr.shape[0] > 50 and arr.shape[1] > 50
    assert arr.std() > 5.0  # not one flat colour
    return frames


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    code = main(["demo", "--out", str(out)])
    assert code == 0
    return out


@pytest.mark.slow
def test_demo_writes_valid_files(demo_dir, capsys):
    names = {p.name for p in demo_dir.iterdir()}
    assert {
        "edited.bvh",
        "layer.json",
        "curves.png",
        "filmstrip.png",
        "before_after.gif",
        "report.md",
    } <= names
    sk, m = load_bvh(demo_dir / "edited.bvh")
    ref = default_character(150, 30.0)
    ref_sk, ref_m = ref.skeleton, ref.motion
    assert sk.names == ref_sk.names and m.num_frames == ref_m.num_frames
    # the edit changed the motion, and the feet are still on the floor
    before = np.asarray(fk_serial(ref_sk, ref_m.pose).positions)
    after = np.asarray(fk_serial(sk, m.pose).positions)
    hand = sk.index("RightHand")
    assert np.abs(after[75, hand] - before[75, hand]).max() > 0.2
    assert after[:, sk.index("LeftToeBase"), 1].min() > -0.01
    for name in ("curves.png", "filmstrip.png"):
        _image_is_not_blank(demo_dir / name)
    assert _image_is_not_blank(demo_dir / "before_after.gif") > 10
    report = (demo_dir / "report.md").read_text()
    assert "| level |" in report and "converged: True" in report


def _walk_bvh(tmp_path):
    walker = default_character(60, 30.0)
    sk, m = walker.skeleton, walker.motion
    path = tmp_path / "walk.bvh"
    save_bvh(path, sk, m)
    return path, sk, m


def _edit_args(path, out, goal):
    """The demo's edit from the command line (a reach at frame 75 with the default 0.5 s
    ease, the feet on their contacts) plus a pin: the demo's compiled IK serves it."""
    return [
        "edit",
        str(path),
        "-o",
        str(out),
        "--reach",
        f"RightHand@75={goal[0]},{goal[1]},{goal[2]}",
        "--keep-contacts",
        "--pin",
        "LeftFoot@0:20",
    ]


@pytest.mark.slow
def test_edit_command_end_to_end(demo_dir, tmp_path, capsys):
    walker = default_character(150, 30.0)
    sk, m = walker.skeleton, walker.motion
    path = tmp_path / "walk.bvh"
    save_bvh(path, sk, m)
    pos = np.asarray(fk_serial(sk, m.pose).positions)
    goal = pos[75, sk.index("RightHand")] + [0.0, 0.3, 0.25]
    out = tmp_path / "out.bvh"
    args = _edit_args(path, out, goal)
    capsys.readouterr()
    code = main(
        [*args, "--plot", str(tmp_path / "curves.png"), "--layer", str(tmp_path / "l.json")]
    )
    captured = capsys.readouterr()
    text = captured.out
    assert code == 0, captured.err
    assert "converged: True" in text
    # every constraint is in the table, the contacts are counted
    assert "| Reach RightHand@75 | 75:76 |" in text
    # the contacts, touching ranges of one bone a row
    assert any(
        line.startswith("| Pin LeftFoot") and "| 0:20 |" in line for line in text.splitlines()
    )
    assert "frames the edit leaves exactly unchanged" in text
    contacts = [line for line in captured.err.splitlines() if line.startswith("--keep-contacts:")]
    assert len(contacts) == 1 and " contacts of " in contacts[0]
    sk2, m2 = load_bvh(out)
    after = np.asarray(fk_serial(sk2, m2.pose).positions)
    assert np.linalg.norm(after[75, sk2.index("RightHand")] - goal) < 2e-3 * 1.7
    # 0.5 s ease at 30 fps: 15 frames; beyond them the file holds the input to BVH precision
    np.testing.assert_allclose(after[:61], pos[:61], atol=1e-5)
    np.testing.assert_allclose(after[90:], pos[90:], atol=1e-5)
    _image_is_not_blank(tmp_path / "curves.png")
    assert (tmp_path / "l.json").stat().st_size > 100
    # the same edit with a tolerance no edit meets: the failures are named, nothing is
    # written, unless --keep-failed asks for the best effort (same constraints: no compile)
    out.unlink()
    code = main([*args, "--tol", "1e-14"])
    captured = capsys.readouterr()
    assert code == 1 and not out.exists()
    assert "edit failed: Reach RightHand@75" in captured.err
    assert "nothing written" in captured.err and "| NO |" in captured.out
    assert main([*args, "--tol", "1e-14", "--keep-failed"]) == 1
    assert out.exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--reach", "RightHnad@10=0,1,0"], "no bone named 'RightHnad'"),
        (["--reach", "RightHand@500=0,1,0"], "frame 500 is out of range 0..59"),
        (["--reach", "RightHand@10=0,1"], "are not three finite numbers"),
        (["--reach", "RightHand@10=a,b,c"], "are not three numbers"),
        (["--reach", "RightHand10=0,1,0"], "expected BONE@FRAME=x,y,z"),
        (["--pin", "LeftFoot@30:10"], "must satisfy 0 <= start < stop <= 60"),
        (["--pin", "LeftFoot"], "expected BONE@START:STOP"),
        (["--lock", "Spine"], "nothing to edit"),
    ],
)
def test_edit_bad_input_one_line(tmp_path, capsys, args, message):
    path, *_ = _walk_bvh(tmp_path)
    code = main(["edit", str(path), "-o", str(tmp_path / "o.bvh"), *args])
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxik: error:") and message in lines[0], err
    assert not (tmp_path / "o.bvh").exists()


def test_edit_and_demo_missing_files(tmp_path, capsys):
    assert (
        main(["edit", str(tmp_path / "nope.bvh"), "-o", str(tmp_path / "o.bvh"), "--pin", "A@0:1"])
        == 2
    )
    assert "no such file" in capsys.readouterr().err
    assert main(["demo", "--input", str(tmp_path / "nope.bvh"), "--out", str(tmp_path)]) == 2
    assert "no such file" in capsys.readouterr().err


def test_unreachable_reach_exits_1_names_it_and_writes_nothing(tmp_path, capsys):
    path, sk, m = _walk_bvh(tmp_path)
    out = tmp_path / "out.bvh"
    code = main(["edit", str(path), "-o", str(out), "--reach", "RightHand@30=0,1,9"])
    err = capsys.readouterr().err
    assert code == 1
    assert "Reach RightHand@30: unreachable: the target is" in err and "nothing written" in err
    assert "Traceback" not in err and not out.exists()


@pytest.mark.parametrize(
    "reach, message",
    [
        ("RightHand@60=1,2,3", "--reach 'RightHand@60=1,2,3': frame 60 is out of range 0..59"),
        ("RightHand@50:70=1,2,3", "frames 50:70 must satisfy 0 <= start < stop <= 60"),
    ],
)
def test_reach_is_a_frame_or_a_range(tmp_path, capsys, reach, message):
    path, *_ = _walk_bvh(tmp_path)
    assert main(["edit", str(path), "-o", str(tmp_path / "o.bvh"), "--reach", reach]) == 2
    assert message in capsys.readouterr().err
