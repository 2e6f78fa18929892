"""What a user is told: an ease shrunk at a clip's end, close bone names where a name is
wrong, how far a solve moved the root."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import jaxik
from jaxik.editing import Reach, edit
from jaxik.examples import default_character
from jaxik.skeleton import close_names
from jaxik.solvers import LevenbergMarquardt
from realclips import np_fk


@pytest.fixture(scope="module")
def short_walk():
    c = default_character(24, 30.0)
    return c.skeleton, c.motion, np_fk(c.skeleton, c.motion)


def test_an_ease_past_the_clip_is_shrunk_with_a_warning(short_walk):
    """A reach at frame 12 of a 24-frame clip with the default 0.5 s (15-frame) ease would
    change the first and last frames; it is shrunk to the room there is, with a warning that
    names it, and the ends stay exactly as they were."""
    sk, m, before = short_walk
    hand = sk.index("RightHand")
    target = tuple(before[12, hand] + [0.0, 0.05, 0.05])
    with pytest.warns(
        UserWarning,
        match=r"Reach RightHand@12: its ease of 15 frames reaches the "
        r"clip's first and last frames \(of 24\); shrunk to 11 frames",
    ):
        r = edit(sk, m, [Reach("RightHand", 12, target)])
    q0, q1 = np.asarray(m.pose.rotations), np.asarray(r.motion.pose.rotations)
    assert np.array_equal(q0[[0, -1]], q1[[0, -1]])
    assert not np.array_equal(q0[12], q1[12])
    ((a, b),) = r.report.windows
    assert 1 <= a and b <= 23
    # an ease that fits says nothing (the one it was shrunk to: the same edit, compiled once)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = edit(sk, m, [Reach("RightHand", 12, target, ease=11.0)])
    np.testing.assert_array_equal(again.motion.pose.rotations, r.motion.pose.rotations)


def test_a_reach_at_the_first_frames_warns_that_the_first_frame_changes(short_walk):
    sk, m, before = short_walk
    hand = sk.index("RightHand")
    target = tuple(before[1, hand] + [0.0, 0.05, 0.05])
    with pytest.warns(
        UserWarning,
        match=r"first frame \(of 24\); shrunk to 3 frames, so the "
        r"first frame still changes",
    ):
        edit(sk, m, [Reach("RightHand", 1, target, ease=6.0)])


@pytest.mark.parametrize(
    ("asked", "names", "offered"),
    [
        ("RightHand", ["Hips", "Hand_R", "Hand_L", "LowerArm_R"], ["Hand_R"]),
        ("LeftFoot", ["pelvis", "foot.L", "foot.R", "shin.L"], ["foot.L"]),
        ("righthand", ["Hips", "RightHand", "LeftHand"], ["RightHand"]),
        ("Spin", ["Spine", "Spine1", "Hips"], ["Spine", "Spine1"]),
        ("Tail", ["Hips", "Spine"], []),
    ],
)
def test_close_names_find_other_conventions(asked, names, offered):
    assert close_names(asked, names)[: len(offered)] == offered
    if not offered:
        assert close_names(asked, names) == []


def test_the_command_line_offers_close_bone_names(tmp_path, capsys):
    c = default_character(12, 30.0)
    renamed = tuple("Hand_R" if n == "RightHand" else n for n in c.skeleton.names)
    sk = jaxik.Skeleton(renamed, c.skeleton.parents, c.skeleton.offsets)
    path = tmp_path / "walk.bvh"
    jaxik.save_bvh(path, sk, c.motion)
    code = jaxik.cli.main(
        ["edit", str(path), "-o", str(tmp_path / "out.bvh"), "--reach", "RightHand@5=0,1,0"]
    )
    err = capsys.readouterr().err
    assert code != 0
    assert "no bone named 'RightHand'" in err and "did you mean Hand_R" in err
    assert "Traceback" not in err


def test_solve_reports_how_far_the_root_moved():
    """A target beyond the arm: without a root-stay target the solver carries the body there
    (root_travel says how far); with one, the pelvis stays and the hand stops short."""
    c = default_character(2, 30.0)
    sk, pose0 = c.skeleton, c.motion.frame(0)
    at0 = np.asarray(jaxik.fk(sk, pose0).positions)
    far = at0[sk.index("RightHand")] + [0.0, 0.0, 1.0]
    free = jaxik.solve(jaxik.Problem(sk, [jaxik.PositionTarget("RightHand", far)]), pose0)
    travel = float(np.linalg.norm(np.asarray(free.pose.root_position - pose0.root_position)))
    assert float(free.root_travel) == pytest.approx(travel, rel=1e-9)
    assert travel > 0.3 and float(free.target_errors[0]) < 1e-3
    held = jaxik.solve(
        jaxik.Problem(
            sk,
            [jaxik.PositionTarget("RightHand", far), jaxik.PositionTarget(0, at0[0], weight=10.0)],
        ),
        pose0,
        LevenbergMarquardt(),
    )
    assert float(held.root_travel) < 0.1 * travel
