"""What the studio previews is what Apply makes: one problem for the live drag and the edit,
locks that hold in the world, targets out of reach shown rather than forced, FK keys that
change the motion locally, the timeline's markers, and the small promises of issue 28
(a drag keeps its frame, the curves survive hide/show and weight and mark the target's frame,
any animation of a file).

References: world positions by a numpy FK (`realclips.numpy_fk`), the document's height
(`doc.up.height`) as the unit of every tolerance. One document is applied once per module
(the edit compiles once), the other checks reuse its compiled programs where they can.
"""

from __future__ import annotations

import numpy as np
import pytest

import jaxik
from conftest import shared_file
from jaxik.studio import Document, StudioError
from realclips import numpy_fk, quat_gap

FRAMES, FPS = 60, 30.0
# the target 8 frames from the clip's end: its ease of 0.5 s (15 frames) is shrunk to 8,
# the case where a lock near the ends must still hold
TARGET_FRAME, KEY_FRAME = 51, 20
LOCKED = ("LeftFoot", "LeftHand")


def world(skeleton, pose):
    """World positions and rotations (float64) of a pose or a clip."""
    rot, pos = numpy_fk(
        skeleton.parents, skeleton.offsets, pose.root_position, pose.rotations, pose.translations
    )
    return pos, rot


def turn(q, axis, degrees):
    """`q` turned by `degrees` about its own `axis` (wxyz)."""
    h = np.deg2rad(degrees) / 2
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    r = np.concatenate([[np.cos(h)], np.sin(h) * a])
    w1, v1, w2, v2 = q[0], np.asarray(q[1:]), r[0], r[1:]
    return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])


@pytest.fixture(scope="module")
def walker():
    return jaxik.default_character(FRAMES, FPS)


@pytest.fixture(scope="module")
def scene(walker):
    """The issue's session: the left foot and hand locked in the world, Spine keyed +25
    degrees at frame 20, the right hand dragged at frame 51 near the clip's end, whose ease
    the edit shrinks (contacts on), previewed, then applied."""
    doc = Document(walker)
    sk = doc.skeleton
    for bone in LOCKED:
        doc.set_lock(bone)
    doc.set_frame(KEY_FRAME)
    spine = np.asarray(doc.pose_at().rotations[sk.index("Spine")], np.float64)
    doc.rotate(turn(spine, (1, 0, 0), 25), "Spine")
    keyed = doc.key()
    below_key = doc.motion_below(0)
    doc.set_frame(TARGET_FRAME)
    hand = doc.display().positions[sk.index("RightHand")]
    doc.set_target(hand + np.array([0.0, 0.15, 0.2]), "RightHand", drag=True)
    doc.end_drag()
    preview = doc.display()
    before = doc.motion
    layer = doc.apply()
    return doc, keyed, below_key, preview, before, layer


def test_apply_gives_the_frame_the_drag_showed(scene):
    doc, _, _, preview, _, layer = scene
    assert preview.solved and preview.gaps == ()
    h = doc.up.height
    after = doc.display(TARGET_FRAME)
    assert not after.solved  # the motion itself now, no live solve
    gap = np.linalg.norm(after.positions - preview.positions, axis=-1)
    assert gap.max() <= 1e-3 * h, f"{doc.skeleton.names[int(gap.argmax())]}: {gap.max():.3g}"
    # the drag did move the body: the check above could fail
    pos, _ = world(doc.skeleton, doc.motion_below(len(doc.layers) - 1).frame(TARGET_FRAME))
    assert np.linalg.norm(after.positions - pos, axis=-1).max() > 0.05 * h
    assert layer.kind == "edit" and "every constraint holds" in doc.message
    assert "shrunk to 8 frames" in doc.message  # the near-end case


def test_locked_bones_hold_in_the_world_over_the_whole_clip(scene):
    doc, _, _, _, before, _ = scene
    sk, h = doc.skeleton, doc.up.height
    pos0, rot0 = world(sk, before.pose)
    pos1, rot1 = world(sk, doc.motion.pose)
    for bone in LOCKED:
        i = sk.index(bone)
        travel = np.linalg.norm(pos1[:, i] - pos0[:, i], axis=-1)
        assert travel.max() <= 1e-3 * h, f"{bone} moved {travel.max():.3g}"
        assert quat_gap(rot1[:, i], rot0[:, i]).max() < 2e-2, bone
    # the reaching arm moved: the locks held while something else did not
    hand = sk.index("RightHand")
    assert np.linalg.norm(pos1[TARGET_FRAME, hand] - pos0[TARGET_FRAME, hand]) > 0.1 * h


def test_the_planted_foot_and_its_toes_hold_in_the_preview(scene):
    """The right foot is planted at the target frame: the preview keeps it and its toe."""
    doc, _, _, preview, before, _ = scene
    sk, h = doc.skeleton, doc.up.height
    pos0, _ = world(sk, before.frame(TARGET_FRAME))
    for bone in ("RightFoot", "RightToeBase", *LOCKED):
        i = sk.index(bone)
        assert np.linalg.norm(preview.positions[i] - pos0[i]) <= 1e-3 * h, bone


def test_a_key_changes_the_motion_around_it_only(scene):
    doc, keyed, below, *_ = scene
    sk = doc.skeleton
    spine = sk.index("Spine")
    after = keyed.layer.apply(below)
    rot0, rot1 = np.asarray(below.pose.rotations), np.asarray(after.pose.rotations)
    changed = np.flatnonzero(quat_gap(rot0, rot1).max(axis=1) > 0)
    ease = 0.5 * FPS
    assert changed.min() > KEY_FRAME - ease and KEY_FRAME in changed
    # exactly the keyed rotation at the key, no other bone turned there
    key = keyed.keys.rotation_keys["Spine"][0][1]
    assert quat_gap(rot1[KEY_FRAME, spine], key) < 1e-5
    others = np.delete(np.arange(sk.num_bones), spine)
    assert quat_gap(rot1[KEY_FRAME, others], rot0[KEY_FRAME, others]).max() < 1e-5
    # the frames an ease or more before the key are bit for bit the motion below
    np.testing.assert_array_equal(
        rot1[: int(KEY_FRAME - ease) + 1], rot0[: int(KEY_FRAME - ease) + 1]
    )


def test_a_rotation_lock_is_its_own_kind(walker):
    doc = Document(walker)
    doc.set_lock("LeftForeArm", kind="rotation")
    assert doc.rot_locks == {"LeftForeArm"} and doc.locks == frozenset()
    doc.set_lock("LeftForeArm")  # the world kind replaces it, one step
    assert doc.locks == {"LeftForeArm"} and doc.rot_locks == frozenset()
    assert doc.history.next_undo == "lock LeftForeArm"
    doc.undo()
    assert doc.rot_locks == {"LeftForeArm"}
    with pytest.raises(StudioError, match="lock kind"):
        doc.set_lock("Spine", kind="local")


def test_out_of_reach_moves_as_far_as_it_goes_and_the_body_stays(scene, walker):
    doc0 = scene[0]
    doc = Document(walker)
    sk, h = doc.skeleton, doc.up.height
    for bone in LOCKED:  # the scene's structure: its compiled live solve
        doc.set_lock(bone)
    doc.set_frame(TARGET_FRAME)
    start = doc.display().positions
    hand = sk.index("RightHand")
    far = start[hand] + np.array([0.0, 100.0, 0.0])  # 100 m up
    doc.set_target(far, "RightHand")
    shown = doc.display()
    assert len(shown.gaps) == 1
    bone, target, reached, distance = shown.gaps[0]
    assert bone == "RightHand" and np.allclose(target, far)
    assert distance == pytest.approx(np.linalg.norm(far - reached))
    assert 98.0 < distance < 100.0
    # the hand went up, the root no further than the edit's cap, the held bones held
    assert reached[1] > start[hand, 1] + 0.05 * h
    root = sk.index("Hips")
    assert np.linalg.norm(shown.positions[root] - start[root]) <= 0.1 * h * 1.01
    for b in ("LeftFoot", "LeftHand", "RightFoot"):
        i = sk.index(b)
        assert np.linalg.norm(shown.positions[i] - start[i]) <= 5e-3 * h, b
    assert doc0 is not doc


def test_markers_move_and_delete_each_one_step(scene, walker):
    doc = Document(walker)
    sk = doc.skeleton
    doc.set_frame(20)
    q = np.asarray(doc.pose_at().rotations[sk.index("Spine")], np.float64)
    doc.rotate(turn(q, (0, 0, 1), 20), "Spine")
    doc.key()
    doc.set_frame(40)
    doc.set_target(doc.display().positions[sk.index("Head")] + 0.01, "Head")
    marks = doc.markers()
    assert [(m.kind, m.frame) for m in marks] == [("key", 20), ("target", 40)]
    steps = doc.state()["undo"]
    key = marks[0]
    doc.move_marker(key, 25)
    assert doc.state()["undo"] == steps + 1
    assert [(m.kind, m.frame) for m in doc.markers()] == [("key", 25), ("target", 40)]
    rot = np.asarray(doc.motion.pose.rotations)[:, sk.index("Spine")]
    base = np.asarray(doc.base.pose.rotations)[:, sk.index("Spine")]
    assert quat_gap(rot[25], turn(q, (0, 0, 1), 20)) < 1e-5
    assert quat_gap(rot[20], base[20]) > 1e-3  # still inside the moved key's ease
    assert quat_gap(rot[55:], base[55:]).max() == 0.0
    doc.delete_marker(doc.markers()[1])
    assert doc.targets == () and doc.state()["undo"] == steps + 2
    doc.delete_marker(doc.markers()[0])  # the layer's only key: the layer goes
    assert doc.layers == () and doc.markers() == ()
    doc.undo()
    doc.undo()
    assert [(m.kind, m.frame) for m in doc.markers()] == [("key", 25), ("target", 40)]
    with pytest.raises(StudioError, match="no target"):
        doc.move_marker(type(key)("target", 3, "Head"), 4)


def test_a_drag_belongs_to_the_frame_where_it_began(walker):
    doc = Document(walker)
    doc.set_frame(10)
    p = np.asarray(doc.display().positions[doc.skeleton.index("LeftHand")], np.float64)
    doc.set_target(p + 0.01, "LeftHand", drag=True, frame=10)
    doc.set_frame(12)  # another tab moves the frame mid-drag
    doc.set_target(p + 0.02, "LeftHand", drag=True, frame=10)
    doc.end_drag()
    assert [(t.bone, t.frame) for t in doc.targets] == [("LeftHand", 10)]
    assert np.allclose(doc.targets[0].position, p + 0.02)
    assert doc.state()["undo"] == 1


def test_the_curves_survive_hide_show_and_weight_and_mark_the_target_frame(scene):
    doc = scene[0]
    applied = doc.last_apply
    assert applied is not None and applied.frame == TARGET_FRAME
    i = len(doc.layers) - 1
    doc.toggle_layer(i)
    assert doc.last_apply is applied
    doc.toggle_layer(i)
    doc.set_layer_weight(i, 0.5)
    assert doc.last_apply is applied
    doc.undo()
    doc.undo()
    doc.undo()
    assert doc.last_apply is applied and doc.layers[i].weight == 1.0
    doc.delete_layer(i)
    assert doc.last_apply is None
    doc.undo()
    assert doc.last_apply is applied


def test_any_animation_of_a_file_can_be_edited():
    fox = jaxik.load_character(shared_file("gltf", "Fox.glb"))
    names = tuple(fox.animations)
    assert len(names) == 3
    doc = Document(fox, "Fox.glb", animation=names[1])
    assert doc.animations == names and doc.animation == names[1]
    assert doc.num_frames == fox.animations[names[1]].num_frames
    doc.set_lock(doc.skeleton.names[3])
    doc.set_animation(names[2])
    assert doc.animation == names[2] and doc.locks == frozenset()
    assert doc.num_frames == fox.animations[names[2]].num_frames
    with pytest.raises(StudioError, match="no animation 'Dance'"):
        Document(fox, "Fox.glb", animation="Dance")
