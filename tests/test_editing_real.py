"""Editing on real clips from several sources: up axis and height, local reaches, a smooth
root, held contacts and honest failures, checked with an independent numpy FK.

Files: CMU (two conversions), Rokoko (folded rest pose), a Rigify rig in metres, a Z-up
AnimatedDrawings zombie, and the built-in walk; each on a mid-clip reach over the whole clip
and over its first 150 frames. A rest pose laid on the floor (the animation unchanged) must
give the same answers.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import BVH_DIR, rest_on_the_floor, shared_file
from jaxik.character import default_character
from jaxik.demo import reach_target
from jaxik.editing import Reach, UnreachableError, contact_bones, detect_contacts, edit
from jaxik.ground import estimate_up
from jaxik.io import load_bvh
from jaxik.solvers import LevenbergMarquardt as LM
from jaxik.solvers import guess_limbs

# file -> expected up axis (0 X, 1 Y, 2 Z)
FILES = {
    "cmu_cgspeed_walk_crlf.bvh": 1,
    "rokoko_jesse_dance.bvh": 1,
    "bvhtools_test3_rigify_meters.bvh": 1,
    "fair1_zombie_zup.bvh": 2,
    "cmu_01_01.bvh": 1,
}


def np_fk(skeleton, motion) -> np.ndarray:
    """World positions `(frames, bones, 3)` bone by bone in plain numpy (not jaxik's FK)."""
    q = np.asarray(motion.pose.rotations, np.float64)
    root = np.asarray(motion.pose.root_position, np.float64)
    off = np.asarray(skeleton.offsets, np.float64)
    tr = motion.pose.translations
    tr = None if tr is None else np.asarray(tr, np.float64)
    n, nb = q.shape[:2]
    world_q = np.zeros((n, nb, 4))
    pos = np.zeros((n, nb, 3))
    for i, p in enumerate(skeleton.parents):
        if p < 0:
            world_q[:, i], pos[:, i] = q[:, i], root
            continue
        a, b = world_q[:, p], q[:, i]
        w1, v1, w2, v2 = a[:, :1], a[:, 1:], b[:, :1], b[:, 1:]
        world_q[:, i] = np.concatenate(
            [w1 * w2 - np.sum(v1 * v2, -1, keepdims=True), w1 * v2 + w2 * v1 + np.cross(v1, v2)],
            -1,
        )
        o = off[i] if tr is None else tr[:, i]
        t = 2 * np.cross(v1, o)
        pos[:, i] = pos[:, p] + o + w1 * t + np.cross(v1, t)
    return pos


def _clip(name: str, frames: int | None = None):
    if name == "builtin":
        sk, m = default_character(150, 30.0)
    else:
        sk, m = load_bvh(shared_file("bvh", name))
    return sk, (m if frames is None else m[:frames])


def _standing(pos: np.ndarray, axis: int) -> float:
    return float(np.percentile(np.ptp(pos[..., axis], axis=1), 95))


@pytest.mark.parametrize("name", [*FILES, "builtin"])
def test_up_axis_and_height_from_the_motion(name):
    sk, m = _clip(name)
    pos = np_fk(sk, m)
    up = estimate_up(sk, m)
    axis = FILES.get(name, 1)
    assert up.axis == axis and up.source == "from the motion", up
    # within 15 % of the standing extent along the true up axis, computed here
    assert abs(up.height - _standing(pos, axis)) <= 0.15 * _standing(pos, axis)
    # the floor is where the lowest bone is in most frames
    low = pos[..., axis].min(axis=1)
    assert np.percentile(low, 1) - 0.05 * up.height <= up.floor <= np.median(low)


@pytest.mark.parametrize("name", ["rokoko_jesse_dance.bvh", "fair1_zombie_zup.bvh", "builtin"])
def test_a_rest_pose_that_does_not_stand_changes_nothing(name):
    sk, m = _clip(name)
    lying, same = rest_on_the_floor(sk, m)
    np.testing.assert_allclose(
        np_fk(lying, same),
        np_fk(sk, m),
        atol=1e-9 * _standing(np_fk(sk, m), 1 if name != "fair1_zombie_zup.bvh" else 2),
    )
    # the rest pose really lies down: its own guess is off
    assert abs(lying.height() - sk.height()) > 0.1 * sk.height() or lying.up_axis() != sk.up_axis()
    a, b = estimate_up(sk, m), estimate_up(lying, same)
    assert (a.axis, a.source) == (b.axis, b.source)
    assert b.height == pytest.approx(a.height, rel=1e-9)
    feet = contact_bones(sk)
    assert detect_contacts(sk, m, feet) == detect_contacts(lying, same, feet)


def test_bare_skeleton_falls_back_to_the_rest_pose_and_weak_evidence_to_y():
    sk, m = _clip("builtin")
    assert estimate_up(sk).source == "from the rest pose"
    assert estimate_up(sk, m, up_axis="z").axis == 2
    assert estimate_up(sk, m, up_axis="Z").source == "given"
    with pytest.raises(ValueError, match="up axis must be X, Y or Z"):
        estimate_up(sk, m, up_axis="W")
    path = BVH_DIR / "fairmotion_sinusoidal.bvh"  # a 4-bone chain: no legs, no floor
    if path.exists():
        s2, m2 = load_bvh(path)
        up = estimate_up(s2, m2)
        assert up.axis == 1 and up.source == "BVH default, weak evidence"


# ---------------------------------------------------------------------------------------------
# A mid-clip reach on every file, over the whole clip and over its first 150 frames


def _reach_edit(name: str, frames: int | None):
    sk, m = _clip(name, frames)
    hand = sk.names[sk.index(guess_limbs(sk).right_arm[-1])]
    f = m.num_frames // 2
    target = reach_target(sk, m, hand, f)
    pins = detect_contacts(sk, m)
    result = edit(sk, m, [Reach(hand, f, tuple(target)), *pins])
    return sk, m, hand, f, target, pins, result


# Short clips: a reach spread over the whole clip is what fails there first. Two sources (a
# folded rest pose at 100 fps, a Z-up file at 30 fps) keep the suite's compile time bounded;
# every file is edited over its whole length.
SHORT = ["rokoko_jesse_dance.bvh", "fair1_zombie_zup.bvh"]
CASES = [(n, None) for n in FILES] + [(n, 150) for n in SHORT] + [("builtin", None)]


@pytest.fixture(scope="module", params=CASES, ids=[f"{n}-{f or 'all'}" for n, f in CASES])
def reach_edit(request):
    return _reach_edit(*request.param)


@pytest.mark.slow
def test_mid_clip_reach_holds_and_stays_local(reach_edit):
    sk, m, hand, f, target, pins, result = reach_edit
    rep = result.report
    before, after = np_fk(sk, m), np_fk(sk, result.motion)
    assert rep.converged, rep.summary()
    assert np.linalg.norm(after[f, sk.index(hand)] - target) <= rep.tol
    # the reach moved the hand (not a no-op) and the feet held their contacts
    assert np.linalg.norm(before[f, sk.index(hand)] - target) > 20 * rep.tol
    for p in pins:
        b, (a, e) = sk.index(p.bone), p.frames
        assert np.linalg.norm(after[a:e, b] - before[a:e, b], axis=-1).max() <= rep.tol, p
    # frames more than one second from the reach come back unchanged, to BVH precision and
    # in fact bit for bit
    far = np.abs(np.arange(m.num_frames) - f) > m.fps
    np.testing.assert_array_equal(result.motion.pose.rotations[far], m.pose.rotations[far])
    np.testing.assert_array_equal(result.motion.pose.root_position[far], m.pose.root_position[far])
    assert rep.unchanged_frames >= far.sum()
    # every constraint is listed with its error
    assert len(rep.constraints) == 1 + len(pins) and all(c.holds for c in rep.constraints)


@pytest.mark.slow
def test_root_stays_smooth_inside_the_edit(reach_edit):
    sk, m, hand, f, target, pins, result = reach_edit
    window = np.arange(m.num_frames)[np.abs(np.arange(m.num_frames) - f) <= m.fps]
    window = window[(window > 0) & (window < m.num_frames - 1)]

    def accel(root):
        r = np.asarray(root, np.float64)
        return np.linalg.norm(r[window + 1] - 2 * r[window] + r[window - 1], axis=-1).max()

    a0, a1 = accel(m.pose.root_position), accel(result.motion.pose.root_position)
    assert a1 <= 2 * a0 + 1e-9 * result.report.height, (a1, a0)
    shift = np.linalg.norm(
        np.asarray(result.motion.pose.root_position) - np.asarray(m.pose.root_position), axis=-1
    )
    assert shift.max() <= 1.05 * result.report.max_root_shift


@pytest.mark.slow
def test_the_same_edit_on_a_lying_rest_pose():
    sk, m, hand, f, target, pins, result = _reach_edit("builtin", None)
    lying, same = rest_on_the_floor(sk, m)
    pins2 = detect_contacts(lying, same)
    assert pins2 == pins
    again = edit(lying, same, [Reach(hand, f, tuple(target)), *pins2])
    assert again.report.converged
    np.testing.assert_allclose(
        np_fk(lying, again.motion), np_fk(sk, result.motion), atol=1e-6 * result.report.height
    )
    assert again.report.unchanged_frames == result.report.unchanged_frames


# ---------------------------------------------------------------------------------------------
# Windows, ease and honest failures


def test_reach_held_over_a_range_with_its_ease():
    """Held over frames 70-80 with a 10-frame ease: the same 29 solved frames as the built-in
    walk's one-frame reach with the default ease, so the compiled IK is shared."""
    sk, m = default_character(150, 30.0)
    before = np_fk(sk, m)
    hand = sk.index("RightHand")
    target = reach_target(sk, m, "RightHand", 75)
    reach = Reach("RightHand", (70, 81), tuple(target), ease=10)
    result = edit(sk, m, [reach, *detect_contacts(sk, m)])
    after = np_fk(sk, result.motion)
    assert result.report.converged
    assert np.linalg.norm(after[70:81, hand] - target, axis=-1).max() <= result.report.tol
    changed = np.flatnonzero(np.abs(after - before).max(axis=(1, 2)) > 0)
    assert changed.min() > 70 - 10 and changed.max() < 80 + 10
    # inside the ease the hand is on its way: between where it was and the target
    d_before = np.linalg.norm(before[65, hand] - target)
    assert 2 * result.report.tol < np.linalg.norm(after[65, hand] - target) < d_before


def test_unreachable_targets_are_named_before_solving():
    sk, m = default_character(60, 30.0)
    pos = np_fk(sk, m)
    far = pos[30, 0] + [0.0, 0.5, 5.0]  # 5 m from the hips of a 1.7 m character
    with pytest.raises(
        UnreachableError, match=r"Reach RightHand@30: the target is 5\.\d* from the root"
    ) as e:
        edit(
            sk,
            m,
            [
                Reach("RightHand", 30, tuple(far)),
                Reach("LeftHand", 30, tuple(pos[30, sk.index("LeftHand")])),
            ],
        )
    assert [c.name for c in e.value.constraints] == ["Reach RightHand@30"]
    c = e.value.constraints[0]
    assert c.distance > c.limit and not c.reachable
    # without the check the edit runs, keeps the root within its cap and reports the failure
    result = edit(
        sk, m, [Reach("RightHand", 30, tuple(far))], check_reach=False, max_levels=3, solver=LM()
    )
    rep = result.report
    assert not rep.converged and [c.name for c in rep.failed] == ["Reach RightHand@30"]
    shift = np.linalg.norm(
        np.asarray(result.motion.pose.root_position - m.pose.root_position), axis=-1
    )
    assert shift.max() <= 1.05 * rep.max_root_shift
