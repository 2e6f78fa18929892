"""The studio's document model (`jaxik.studio.Document`) without a browser: every action as
one undo step, the history's limit and drags, live IK and apply respecting targets, locks and
foot contacts, layers added in order, FK keys, files written and read back, and two threads
acting on one document.

References are computed here: world positions by a numpy FK, layers applied one after the
other with `DisplacementLayer.apply`, Euler angles with scipy, files read back with jaxik's
loaders. The document is float32, so positions compare within float32 tolerances. Few
structures compile: the live IK compiles once per set of locks, `jaxik.edit` once per edit.
"""

from __future__ import annotations

import sys
import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxik
from conftest import shared_file
from jaxik.examples import walk_cycle
from jaxik.studio import Document, StudioError, Target, export, read_upload, safe_name
from realclips import numpy_fk, quat_gap

FRAMES, FPS = 60, 30.0
LOCKS = ("LeftForeArm", "Spine2")  # the elbow on the reaching arm, and the chest


def positions(skeleton, pose) -> np.ndarray:
    """World joint positions of a pose or a motion's pose, by the numpy FK of the tests (float64;
    an eager `jaxik.fk` compiles its ops anew for every shape)."""
    return numpy_fk(
        skeleton.parents, skeleton.offsets, pose.root_position, pose.rotations, pose.translations
    )[1]


def axis_angle(axis, degrees) -> np.ndarray:
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    h = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(h)], np.sin(h) * axis])


def undoable(doc: Document) -> tuple:
    """What undo must restore: layers (by object), targets, locks, the contacts switch."""
    return (doc.layers, doc.targets, doc.locks, doc.keep_contacts)


def same_undoable(a: tuple, b: tuple) -> bool:
    layers_a, layers_b = a[0], b[0]
    return (
        len(layers_a) == len(layers_b)
        and all(x.layer is y.layer and x == y for x, y in zip(layers_a, layers_b, strict=True))
        and a[1:] == b[1:]
    )


def content(state: dict) -> dict:
    """`state()` without the history counters, the message and the un-keyed rotations."""
    return {k: v for k, v in state.items() if k not in ("undo", "redo", "message", "pending")}


def assert_motion_close(a, b, atol=1e-6):
    np.testing.assert_allclose(
        np.asarray(a.pose.root_position), np.asarray(b.pose.root_position), atol=atol, rtol=0
    )
    gap = quat_gap(a.pose.rotations, b.pose.rotations)
    assert gap.max() <= atol, f"rotations differ by {gap.max():.3g}"


def motion_gap(a, b) -> float:
    return max(
        float(quat_gap(a.pose.rotations, b.pose.rotations).max()),
        float(np.abs(np.asarray(a.pose.root_position) - np.asarray(b.pose.root_position)).max()),
    )


@pytest.fixture(scope="module")
def walker():
    return jaxik.default_character(FRAMES, FPS)


@pytest.fixture(scope="module")
def layered(walker):
    """Two key layers: "keys 1" from FK keys (LeftArm at frames 20 and 40, the second refits
    the same layer) and "keys 2" taken from a faster walk over the motion with the first."""
    doc = Document(walker)
    q1, q2 = axis_angle((1, 0.3, 0), 50), axis_angle((0, 0.4, 1), -40)
    doc.set_frame(20)
    doc.rotate(q1, "LeftArm")
    doc.key()
    doc.set_frame(40)
    doc.rotate(q2, "LeftArm")
    doc.key()
    other = walk_cycle(FRAMES, FPS, period=0.8)
    doc.take_keys(other, every=10, bones=["LeftArm", "LeftUpLeg", "Spine"])
    return doc, {20: q1, 40: q2}


# -- actions and history --------------------------------------------------------------------


def test_each_action_is_one_undo_step_and_undo_redo_restore_it(walker, layered):
    doc = Document(walker)
    doc.set_frame(10)
    doc.select("RightArm")  # view state: no step
    assert doc.state()["undo"] == 0 and doc.state()["selection"] == "RightArm"
    hand = tuple(positions(doc.skeleton, doc.motion.frame(10))[doc.skeleton.index("LeftHand")])
    p1 = (hand[0] + 0.1, hand[1] + 0.05, hand[2])
    p2 = (hand[0], hand[1] + 0.1, hand[2] + 0.1)
    other_layer = layered[0].layers[1].layer

    def expect_target(bone, position, window, ease):
        return [{"bone": bone, "frame": 10, "position": position, "window": window, "ease": ease}]

    def rotate_and_key():
        doc.rotate(axis_angle((0, 0, 1), 30), "LeftArm")
        assert doc.state()["pending"] == ["LeftArm"]
        assert doc.state()["undo"] == undo0  # an FK rotation not keyed is not history
        doc.key()

    # (action, what state() says after it, as a function of the state before)
    steps = [
        (lambda: doc.set_lock("Spine2"), lambda s: {**s, "locks": ["Spine2"]}),
        (
            lambda: doc.toggle_lock(),  # the selection's
            lambda s: {**s, "locks": ["RightArm", "Spine2"]},
        ),
        (lambda: doc.set_keep_contacts(False), lambda s: {**s, "keep_contacts": False}),
        (
            lambda: doc.set_target(p1, "LeftHand", window=2, ease=0.25),
            lambda s: {**s, "targets": expect_target("LeftHand", p1, 2, 0.25)},
        ),
        (
            lambda: doc.set_timing(4, None, "LeftHand"),
            lambda s: {**s, "targets": expect_target("LeftHand", p1, 4, None)},
        ),
        (  # a new position at the same frame replaces the target and keeps its timing
            lambda: doc.set_target(p2, "LeftHand"),
            lambda s: {**s, "targets": expect_target("LeftHand", p2, 4, None)},
        ),
        (lambda: doc.remove_target("LeftHand"), lambda s: {**s, "targets": []}),
        (
            rotate_and_key,
            lambda s: {
                **s,
                "layers": [{"name": "keys 1", "kind": "keys", "enabled": True, "weight": 1.0}],
            },
        ),
        (
            # as many keys as `layered` takes: their fit is already compiled
            lambda: doc.take_keys(frames=(0, FRAMES), every=10, bones=["LeftUpLeg"]),
            lambda s: {
                **s,
                "layers": [
                    *s["layers"],
                    {"name": "keys 2", "kind": "keys", "enabled": True, "weight": 1.0},
                ],
            },
        ),
        (
            lambda: doc.toggle_layer(0),
            lambda s: {**s, "layers": [{**s["layers"][0], "enabled": False}, s["layers"][1]]},
        ),
        (
            lambda: doc.set_layer_weight(1, 0.5),
            lambda s: {**s, "layers": [s["layers"][0], {**s["layers"][1], "weight": 0.5}]},
        ),
        (
            lambda: doc.add_layer(other_layer, "walk"),
            lambda s: {
                **s,
                "layers": [
                    *s["layers"],
                    {"name": "walk", "kind": "file", "enabled": True, "weight": 1.0},
                ],
            },
        ),
        (lambda: doc.delete_layer(0), lambda s: {**s, "layers": s["layers"][1:]}),
    ]
    for k, (act, expected) in enumerate(steps):
        before, kept, motion = doc.state(), undoable(doc), doc.motion
        undo0 = before["undo"]
        act()
        after, changed = doc.state(), undoable(doc)
        assert content(after) == content(expected(before)), f"step {k}"
        assert (after["undo"], after["redo"]) == (undo0 + 1, 0), f"step {k}"
        assert doc.history.next_undo is not None
        doc.undo()
        assert same_undoable(undoable(doc), kept), f"step {k}: undo"
        assert content(doc.state()) == content(before)
        assert_motion_close(doc.motion, motion, atol=0.0)
        assert doc.state()["redo"] == 1
        doc.redo()
        assert same_undoable(undoable(doc), changed), f"step {k}: redo"
        assert content(doc.state()) == content(after)
    # "keys 1" was deleted: the taken keys, then the added file layer, are left
    assert [lay.layer for lay in doc.layers][-1] is other_layer
    # a locked bone can be neither moved nor rotated, and nothing is recorded
    n = doc.state()["undo"]
    with pytest.raises(StudioError, match="Spine2 is locked"):
        doc.set_target((0, 1, 0), "Spine2")
    with pytest.raises(StudioError, match="Spine2 is locked"):
        doc.rotate((1, 0, 0, 0), "Spine2")
    assert doc.state()["undo"] == n
    # setting what is already set is no step
    doc.set_lock("Spine2")
    doc.set_keep_contacts(False)
    assert doc.state()["undo"] == n


def test_sixty_undo_steps_and_the_limit_drops_the_oldest(walker):
    doc = Document(walker)  # the default history keeps at least 60 steps
    points = [(0.01 * k, 1.0, 0.3) for k in range(61)]
    for p in points:
        doc.set_target(p, "LeftHand")
    assert doc.state()["undo"] == 61
    for k in reversed(range(61)):
        assert doc.targets == (Target("LeftHand", 0, points[k]),)
        doc.undo()
    assert doc.targets == ()
    with pytest.raises(StudioError, match="nothing to undo"):
        doc.undo()
    for k in range(61):
        doc.redo()
        assert doc.targets[0].position == points[k]
    with pytest.raises(StudioError, match="nothing to redo"):
        doc.redo()

    small = Document(walker, history=5)
    for p in points[:8]:
        small.set_target(p, "LeftHand")
    assert small.state()["undo"] == 5
    for _ in range(5):
        small.undo()
    assert small.targets[0].position == points[2]  # the three oldest steps were dropped
    with pytest.raises(StudioError):
        small.undo()
    with pytest.raises(ValueError, match="history"):
        Document(walker, history=0)


def test_a_drag_is_one_step_until_it_ends(walker, layered):
    doc = Document(walker)
    doc.set_target((0.3, 1.0, 0.2), "LeftHand")
    path = [(0.3, 1.0 + 0.01 * k, 0.2) for k in range(10)]
    for p in path:
        doc.set_target(p, "LeftHand", drag=True)
    assert doc.state()["undo"] == 2
    assert doc.targets[0].position == path[-1]
    doc.set_target((0.0, 1.0, 0.5), "RightHand", drag=True)  # another bone: another step
    assert doc.state()["undo"] == 3
    doc.end_drag()
    doc.set_target((0.0, 1.1, 0.5), "RightHand", drag=True)
    doc.set_target((0.0, 1.2, 0.5), "RightHand", drag=True)
    assert doc.state()["undo"] == 4
    doc.set_frame(5)  # another tab moving the frame does not end it (its frame is kept)
    doc.set_frame(0)
    doc.end_drag()
    doc.set_target((0.0, 1.3, 0.5), "RightHand", drag=True)
    assert doc.state()["undo"] == 5
    doc.undo()
    doc.undo()
    doc.undo()
    assert [t.bone for t in doc.targets] == ["LeftHand"]
    assert doc.targets[0].position == path[-1]
    doc.undo()  # the whole drag went in one step
    assert doc.targets[0].position == (0.3, 1.0, 0.2)
    # a weight slider's drag is one step as well
    doc.add_layer(layered[0].layers[0].layer)
    n = doc.state()["undo"]
    for w in np.linspace(1.0, 0.2, 9):
        doc.set_layer_weight(0, w, drag=True)
    assert doc.state()["undo"] == n + 1 and doc.layers[0].weight == pytest.approx(0.2)
    doc.undo()
    assert doc.layers[0].weight == 1.0


def test_a_new_action_clears_redo(walker):
    doc = Document(walker)
    doc.set_lock("Spine")
    doc.set_lock("Hips")
    doc.undo()
    assert doc.state()["redo"] == 1
    doc.set_lock("Neck")
    assert doc.state()["redo"] == 0 and doc.locks == {"Spine", "Neck"}
    with pytest.raises(StudioError, match="nothing to redo"):
        doc.redo()


# -- live IK -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def live(walker):
    """A document with the LOCKS and a left-hand target at a frame where both feet are
    planted (frame 18 of the walk), 14 cm from where the hand is."""
    doc = Document(walker)
    for bone in LOCKS:
        doc.set_lock(bone, kind="rotation")
    frame = 18
    doc.set_frame(frame)
    world = positions(doc.skeleton, doc.motion.frame(frame))
    target = world[doc.skeleton.index("LeftHand")] + np.array([0.0, 0.1, 0.1])
    doc.set_target(target, "LeftHand")
    return doc, frame, target


def planted_feet(doc: Document, frame: int) -> list[str]:
    """Feet with a contact detected at `frame` (a toe's contact holds its foot)."""
    sk = doc.skeleton
    out = set()
    for pin in jaxik.detect_contacts(sk, doc.motion, up_axis=doc.up):
        a, b = pin.frames
        if a <= frame < b:
            name = sk.names[sk.index(pin.bone)]
            out.add(name.replace("ToeBase", "Foot"))
    return sorted(out)


def test_live_ik_reaches_the_target_with_locks_and_planted_feet(live):
    doc, frame, target = live
    sk = doc.skeleton
    pose = doc.pose_at(frame)
    world = positions(sk, pose)
    error = np.linalg.norm(world[sk.index("LeftHand")] - target)
    assert error < 1e-3, f"LeftHand is {error:.3g} m from its target"
    shown = doc.display(frame)
    assert shown.solved
    np.testing.assert_allclose(shown.positions, world, atol=1e-5)
    # the locked bones' local rotations are the frame's own
    original = doc.motion.frame(frame)
    for bone in LOCKS:
        i = sk.index(bone)
        assert quat_gap(pose.rotations[i], original.rotations[i]) < 1e-6, bone
    # other bones did move for it
    assert quat_gap(pose.rotations, original.rotations).max() > 1e-2
    # both feet are planted at this frame and stay where they were
    feet = planted_feet(doc, frame)
    assert feet == ["LeftFoot", "RightFoot"]
    before = positions(sk, original)
    slip = [np.linalg.norm(world[sk.index(f)] - before[sk.index(f)]) for f in feet]
    assert max(slip) < 1e-3, dict(zip(feet, slip, strict=True))
    assert shown.residual == pytest.approx(max(error, *slip), abs=2e-5)


def test_live_ik_without_contacts_moves_the_feet(live):
    """The feet check above could fail: with the contacts off the same reach moves them."""
    doc, frame, target = live
    sk = doc.skeleton
    doc.set_keep_contacts(False)
    try:
        world = positions(sk, doc.pose_at(frame))
    finally:
        doc.undo()
    assert doc.keep_contacts
    before = positions(sk, doc.motion.frame(frame))
    feet = [sk.index("LeftFoot"), sk.index("RightFoot")]
    assert np.linalg.norm(world[feet] - before[feet], axis=-1).min() > 1e-2
    assert np.linalg.norm(world[sk.index("LeftHand")] - target) < 1e-3


def test_a_frame_without_targets_shows_the_motion_exactly(live):
    doc, frame, _ = live
    other = frame + 20  # past the target's ease of 0.5 s
    pose, expected = doc.pose_at(other), doc.motion.frame(other)
    np.testing.assert_array_equal(np.asarray(pose.rotations), np.asarray(expected.rotations))
    np.testing.assert_array_equal(
        np.asarray(pose.root_position), np.asarray(expected.root_position)
    )
    shown = doc.display(other)
    assert not shown.solved and shown.residual == 0.0
    np.testing.assert_allclose(shown.positions, positions(doc.skeleton, expected), atol=1e-6)
    ghost = doc.display(frame, ghost=True)  # the base motion, even at the target's frame
    np.testing.assert_allclose(
        ghost.positions, positions(doc.skeleton, doc.base.frame(frame)), atol=1e-6
    )


# -- apply ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def applied(walker):
    """The LOCKS, a left-hand target at frame 30 held 2 frames either side with a 0.2 s ease,
    applied."""
    doc = Document(walker)
    for bone in LOCKS:
        doc.set_lock(bone, kind="rotation")
    doc.set_frame(30)
    world = positions(doc.skeleton, doc.motion.frame(30))
    target = world[doc.skeleton.index("LeftHand")] + np.array([0.0, 0.08, 0.1])
    doc.set_target(target, "LeftHand", window=2, ease=0.2)
    targets, state, before = doc.targets, doc.state(), doc.motion
    layer = doc.apply()
    return doc, layer, before, targets, state


def test_apply_adds_a_layer_equal_to_the_edit(applied):
    doc, layer, before, targets, state = applied
    assert doc.targets == ()
    assert doc.layers[-1] is layer and layer.kind == "edit" and layer.name == "IK edit 1"
    assert doc.state()["undo"] == state["undo"] + 1
    assert "every constraint holds" in doc.message
    assert_motion_close(doc.motion, layer.layer.apply(before), atol=1e-7)
    # the target is reached over its window
    sk, t = doc.skeleton, targets[0]
    world = positions(sk, doc.motion.pose)[:, sk.index("LeftHand")]
    held = range(t.frame - t.window, t.frame + t.window + 1)
    errors = np.linalg.norm(world[list(held)] - np.asarray(t.position), axis=-1)
    assert errors.max() < 2.5e-3, errors  # the edit's tolerance: 1e-3 of the 1.7 m height


def test_apply_keeps_locks_and_frames_outside_the_ease(applied):
    doc, layer, before, targets, _ = applied
    sk, t = doc.skeleton, targets[0]
    after = doc.motion
    for bone in LOCKS:
        i = sk.index(bone)
        gap = quat_gap(after.pose.rotations[:, i], before.pose.rotations[:, i])
        assert gap.max() < 1e-6, bone
    ease = t.ease * doc.fps  # frames
    lo, hi = t.frame - t.window - ease, t.frame + t.window + ease
    frames = np.arange(doc.num_frames)
    outside = (frames <= lo) | (frames >= hi)
    assert outside.sum() > doc.num_frames // 2
    for field in ("rotations", "root_position"):
        a, b = getattr(after.pose, field), getattr(before.pose, field)
        np.testing.assert_array_equal(np.asarray(a)[outside], np.asarray(b)[outside])
    assert quat_gap(after.pose.rotations[t.frame], before.pose.rotations[t.frame]).max() > 1e-2


def test_apply_undo_brings_the_targets_back(applied):
    doc, layer, before, targets, state = applied
    assert doc.last_apply is not None and doc.last_apply.layer is layer
    doc.undo()
    try:
        assert doc.targets == targets and doc.layers == ()
        assert content(doc.state()) == content(state)
        assert_motion_close(doc.motion, before, atol=0.0)
        assert doc.last_apply is None  # its curves are not shown for an edit undone
    finally:
        doc.redo()
    assert doc.layers == (layer,) and doc.layers[0].layer is layer.layer
    assert doc.targets == ()
    assert doc.last_apply is not None and doc.last_apply.layer is doc.layers[0]


def test_live_ik_over_applied_layers(applied):
    """A frame's live solve starts from the motion with the layers (here the applied edit)."""
    doc, layer, *_ = applied
    sk, n = doc.skeleton, doc.state()["undo"]
    doc.set_frame(45)
    start = positions(sk, doc.motion.frame(45))
    assert motion_gap(doc.motion, doc.base) > 1e-2
    target = start[sk.index("LeftHand")] + np.array([0.0, 0.1, 0.1])
    doc.set_target(target, "LeftHand")  # the live fixture's bone and locks: no new compile
    try:
        world = positions(sk, doc.pose_at())
        assert np.linalg.norm(world[sk.index("LeftHand")] - target) < 1e-3
        assert doc.display().solved
    finally:
        doc.undo()
        doc.set_frame(30)
    assert doc.state()["undo"] == n and doc.layers == (layer,)


def test_an_unreachable_target_is_applied_as_far_as_it_goes(walker, applied):
    """The `applied` fixture's structure (its locks, bone, frame and timing), so the live
    solve and the edit it compiled serve here; only the target is 5 m to the side."""
    doc = Document(walker)
    for bone in LOCKS:
        doc.set_lock(bone, kind="rotation")
    doc.set_frame(30)
    doc.set_target((5.0, 1.0, 0.0), "LeftHand", window=2, ease=0.2)
    shown = doc.display()
    assert [g[0] for g in shown.gaps] == ["LeftHand"] and shown.gaps[0][3] > 3.0
    doc.apply()
    assert "LeftHand@30 out of reach by" in doc.message, doc.message
    after = positions(doc.skeleton, doc.motion.frame(30))
    np.testing.assert_allclose(after, shown.positions, atol=1e-3 * doc.up.height)
    root = doc.skeleton.index("Hips")
    start = positions(doc.skeleton, doc.base.frame(30))
    assert np.linalg.norm(after[root] - start[root]) <= 0.1 * doc.up.height * 1.01
    with pytest.raises(StudioError, match="no IK targets"):
        Document(walker).apply()


# -- layers in order -----------------------------------------------------------------------------


def test_layers_apply_in_order(layered):
    doc, _ = layered
    a, b = (lay.layer for lay in doc.layers)
    assert [lay.name for lay in doc.layers] == ["keys 1", "keys 2"]
    ordered = b.apply(a.apply(doc.base))
    assert_motion_close(doc.motion, ordered, atol=1e-7)
    assert_motion_close(doc.motion_below(1), a.apply(doc.base), atol=1e-7)
    # these two layers do not commute: the other order is another motion
    assert motion_gap(a.apply(b.apply(doc.base)), ordered) > 1e-3
    # the second layer was fitted over the first: it passes the taken keys at their frames
    other = walk_cycle(FRAMES, FPS, period=0.8)
    arm = doc.skeleton.index("LeftArm")
    for f in range(0, FRAMES, 10):
        gap = quat_gap(doc.motion.pose.rotations[f, arm], other.pose.rotations[f, arm])
        assert gap < 1e-4, f


def test_layer_toggle_weight_and_delete(layered):
    doc, _ = layered
    (first, second), base = doc.layers, doc.base
    n = doc.state()["undo"]
    only_second = second.layer.apply(base)
    try:
        doc.toggle_layer(0)
        hidden = doc.motion
        assert_motion_close(hidden, only_second, atol=1e-7)
        doc.undo()
        doc.set_layer_weight(0, 0.0)  # weight 0 is the layer disabled
        assert_motion_close(doc.motion, hidden, atol=0.0)
        doc.set_layer_weight(1, 0.0)
        assert_motion_close(doc.motion, base, atol=0.0)  # nothing left: the base itself
        doc.set_layer_weight(1, 1.0)
        doc.set_layer_weight(0, 0.5)
        half = second.layer.apply(first.layer.scaled(0.5).apply(base))
        assert_motion_close(doc.motion, half, atol=1e-7)
        assert motion_gap(doc.motion, hidden) > 1e-3
        assert motion_gap(doc.motion, second.layer.apply(first.layer.apply(base))) > 1e-3
        doc.set_layer_weight(0, 1.0)
        doc.delete_layer(0)
        assert doc.layers == (second,)
        assert_motion_close(doc.motion, only_second, atol=1e-7)
        with pytest.raises(StudioError, match="no layer 3"):
            doc.toggle_layer(3)
        with pytest.raises(StudioError, match="finite"):
            doc.set_layer_weight(0, float("nan"))
    finally:
        while doc.state()["undo"] > n:
            doc.undo()
    assert doc.layers == (first, second)


# -- FK keys ---------------------------------------------------------------------------------


def test_keys_hold_the_keyed_rotations(layered):
    doc, keyed = layered
    first = doc.layers[0]
    assert sorted(t for t, _ in first.keys.rotation_keys["LeftArm"]) == [20 / FPS, 40 / FPS]
    arm = doc.skeleton.index("LeftArm")
    below = doc.motion_below(1)  # the base with the FK keys only
    for frame, q in keyed.items():
        gap = quat_gap(below.pose.rotations[frame, arm], q)
        assert gap < 1e-5, f"LeftArm at frame {frame} is {gap:.3g} from its key"


def test_set_frame_drops_rotations_not_keyed(layered):
    doc, _ = layered
    sk, n = doc.skeleton, doc.state()["undo"]
    doc.set_frame(20)
    q = axis_angle((0, 1, 0), 35)
    doc.rotate(q, "RightArm")
    assert quat_gap(doc.pose_at().rotations[sk.index("RightArm")], q) < 1e-6  # float32
    assert doc.state()["pending"] == ["RightArm"]
    doc.set_frame(21)
    assert doc.state()["pending"] == []
    doc.set_frame(20)
    np.testing.assert_array_equal(
        np.asarray(doc.pose_at().rotations), np.asarray(doc.motion.frame(20).rotations)
    )
    assert doc.state()["undo"] == n
    with pytest.raises(StudioError, match="nothing to key"):
        doc.key()


def test_euler_round_trips_rotate_in_degrees(layered):
    doc, _ = layered
    sk = doc.skeleton
    doc.set_frame(25)
    angles = (10.0, -20.0, 30.0)
    assert doc.rotation_order("RightArm") == "zyx"  # no BVH channels: the default order
    doc.rotate(angles, "RightArm", degrees=True)
    try:
        assert doc.euler("RightArm") == pytest.approx(angles, abs=1e-4)  # float32
        # intrinsic z, then y, then x: scipy's upper-case orders
        x, y, z, w = Rotation.from_euler("ZYX", angles, degrees=True).as_quat()
        assert quat_gap(doc.pose_at().rotations[sk.index("RightArm")], (w, x, y, z)) < 1e-6
    finally:
        doc.set_frame(0)
    with pytest.raises(StudioError, match="3 finite numbers"):
        doc.rotate((1.0, 2.0), "RightArm", degrees=True)
    with pytest.raises(StudioError, match="nonzero quaternion"):
        doc.rotate((0, 0, 0, 0), "RightArm")


# -- files ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def for_export(walker, layered):
    """Three layers: the FK keys at weight 0.5, the taken keys hidden, the FK keys again."""
    doc = Document(walker, source="walk.bvh")
    a, b = (lay.layer for lay in layered[0].layers)
    doc.add_layer(a, "half")
    doc.set_layer_weight(0, 0.5)
    doc.add_layer(b, "hidden")
    doc.toggle_layer(1)
    doc.add_layer(a, "again")
    return doc


@pytest.mark.parametrize("kind", ["bvh", "glb", "ikf"])
def test_exports_read_back_as_the_current_motion(for_export, kind, tmp_path):
    doc = for_export
    (path,) = export(doc, kind, tmp_path, "take 1")
    assert path == tmp_path.resolve() / f"take_1.{kind}"
    if kind == "bvh":
        skeleton, motion = jaxik.load_bvh(path)
    else:
        ch = jaxik.load_character(path)
        skeleton, motion = ch.skeleton, ch.motion
    assert skeleton.names == doc.skeleton.names
    assert (motion.num_frames, motion.fps) == (doc.num_frames, doc.fps)
    # BVH text keeps 6 decimals of degrees; glTF and .ikf store float32
    gap = np.abs(positions(skeleton, motion.pose) - positions(doc.skeleton, doc.motion.pose))
    assert gap.max() < 1e-5, f"{kind}: joints differ by {gap.max():.3g} m"
    assert motion_gap(doc.motion, doc.base) > 1e-2  # the layers are in the file


def test_layer_export_writes_each_enabled_layer_with_its_weight(for_export, tmp_path):
    doc = for_export
    paths = export(doc, "layers", tmp_path, "walk")
    assert [p.name for p in paths] == ["walk-0-half.json", "walk-2-again.json"]
    loaded = [jaxik.load_layer(p) for p in paths]
    assert_motion_close(jaxik.apply_layers(doc.base, loaded), doc.motion, atol=1e-6)
    # read back through an upload, a layer file adds one undoable layer
    other = Document(doc.character)
    message = read_upload(other, "layer", "../half.json", paths[0].read_bytes())
    assert message == "added half" and other.state()["undo"] == 1
    assert_motion_close(other.motion, doc.layers[0].layer.scaled(0.5).apply(doc.base), 1e-6)


def test_export_names_stay_in_the_folder(for_export, tmp_path):
    folder = tmp_path / "out"
    (path,) = export(for_export, "bvh", folder, "../../x")
    assert path == folder.resolve() / "x.bvh"
    (path,) = export(for_export, "glb", folder, "a/../../b.glb")
    assert path == folder.resolve() / "b.glb"
    (path,) = export(for_export, "ikf", folder)  # the default: the source's stem
    assert path == folder.resolve() / "walk.ikf"
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == [
        "b.glb",
        "walk.ikf",
        "x.bvh",
    ]
    with pytest.raises(StudioError, match="cannot export 'obj'"):
        export(for_export, "obj", folder)


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("../../etc/passwd", "passwd"),
        ("C:\\Users\\me\\walk.bvh", "walk.bvh"),
        ("..hidden.bvh", "hidden.bvh"),
        (".bashrc", "bashrc"),
        ("my take (2).glb", "my_take_2_.glb"),
        ("ünïcode name.bvh", "n_code_name.bvh"),
        ("..", "untitled"),
        ("", "untitled"),
        ("a/b/", "untitled"),
    ],
)
def test_safe_name(name, expected):
    got = safe_name(name)
    assert got == expected
    assert "/" not in got and "\\" not in got and not got.startswith(".")
    assert all(c.isascii() and (c.isalnum() or c in "._-") for c in got)


def test_bad_uploads_and_files_change_nothing(walker, tmp_path):
    doc = Document(walker)
    doc.set_lock("Spine")
    doc.set_target((0.3, 1.0, 0.2), "LeftHand")
    state, kept, skeleton = doc.state(), undoable(doc), doc.skeleton
    good = export(doc, "bvh", tmp_path, "good")[0].read_text()

    with pytest.raises(StudioError, match=r"big\.bvh is .* limited to"):
        read_upload(doc, "open", "big.bvh", good.encode(), limit=100)
    lines = good.splitlines()
    corrupt = "\n".join([*lines[:-3], "0 1 2 x 4", *lines[-2:]]) + "\n"
    bad = tmp_path / "bad.bvh"
    bad.write_text(corrupt)
    with pytest.raises(ValueError) as parser:
        jaxik.load_bvh(bad)
    expected = str(parser.value).replace(str(bad), "bad.bvh")
    assert expected.startswith("bad.bvh:")  # the parser names the file and the line
    with pytest.raises(StudioError) as upload:
        read_upload(doc, "open", "bad.bvh", corrupt.encode())
    assert str(upload.value) == expected
    with pytest.raises(StudioError) as opened:
        doc.open(bad)
    assert str(opened.value) == str(parser.value)
    with pytest.raises(StudioError, match="cannot open .txt"):
        doc.open(tmp_path / "notes.txt")
    with pytest.raises(StudioError, match="no such file"):
        doc.open(tmp_path / "missing.bvh")
    with pytest.raises(StudioError, match="not a displacement layer"):
        read_upload(doc, "layer", "x.json", b'{"format": "other"}')
    with pytest.raises(StudioError, match="unknown upload purpose"):
        read_upload(doc, "paint", "good.bvh", good.encode())
    assert doc.state() == state
    assert same_undoable(undoable(doc), kept) and doc.skeleton is skeleton

    # a good upload replaces the session, under its cleaned name from the first notice on
    seen = []
    doc.subscribe(lambda what: seen.append((what, doc.source)))
    assert read_upload(doc, "open", "../../good.bvh", good.encode()) == "opened good.bvh"
    assert seen[0] == ("file", "good.bvh")
    s = doc.state()
    assert (s["source"], s["frames"], s["undo"], s["targets"], s["locks"]) == (
        "good.bvh",
        FRAMES,
        0,
        [],
        [],
    )


# -- threads -------------------------------------------------------------------------------------


def test_two_threads_acting_at_once_leave_every_step(walker):
    """50 lock toggles and 50 target moves from two threads, switching as often as Python
    allows: none is lost, and undoing all of them comes back to the start. (Without one lock
    around each whole action, about every other round loses a step.)"""
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        for _ in range(10):
            doc = Document(walker, history=200)
            start = threading.Barrier(2)
            errors = []

            def locks(doc=doc, start=start, errors=errors):
                start.wait()
                try:
                    for _ in range(50):
                        doc.toggle_lock("Spine")
                except Exception as e:  # reported by the assert below
                    errors.append(e)

            def targets(doc=doc, start=start, errors=errors):
                start.wait()
                try:
                    for k in range(50):
                        doc.set_target((0.1, 1.0 + 0.01 * k, 0.2), "LeftHand")
                except Exception as e:  # reported by the assert below
                    errors.append(e)

            threads = [threading.Thread(target=locks), threading.Thread(target=targets)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            assert not errors
            s = doc.state()
            assert s["undo"] == 100
            assert s["locks"] == []  # an even number of toggles
            assert doc.targets == (Target("LeftHand", 0, (0.1, 1.0 + 0.01 * 49, 0.2)),)
            labels = [doc.undo() for _ in range(100)]
            assert sum(label.endswith("lock Spine") for label in labels) == 50
            assert sum(label.startswith("move LeftHand") for label in labels) == 50
            assert doc.targets == () and doc.locks == frozenset()
    finally:
        sys.setswitchinterval(interval)


# -- real data --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cmu_cut():
    """One second of CMU 01_01 (120 fps), from frame 400: a standing, moving subject."""
    skeleton, motion = jaxik.load_bvh(shared_file("bvh", "cmu_01_01.bvh"))
    return jaxik.Character(skeleton, (), {"cut": motion[400:520]}, name="cmu_01_01")


@pytest.mark.slow
def test_cmu_live_ik_with_a_lock(cmu_cut):
    """On a real clip: the live solve reaches the target with the chest locked and the
    feet on their contacts (the apply is tested on the walker; edits of this clip in
    tests/test_editing_real_more.py)."""
    doc = Document(cmu_cut, source="cmu_01_01.bvh")
    sk = doc.skeleton
    # the chest locked, the arm free: the whole-body solver (limbs in closed form) runs
    locks = ("Spine1",)
    doc.set_lock(locks[0], kind="rotation")
    pins = doc.contacts()
    assert pins, "the walk has foot contacts"
    frame = (pins[0].frames[0] + pins[0].frames[1]) // 2  # a frame with a planted foot
    doc.set_frame(frame)
    world = positions(sk, doc.motion.frame(frame))
    hand = sk.index("LeftHand")
    target = world[hand] + np.array([0.0, 2.0, 1.0])  # CMU units, about 6 cm each
    doc.set_target(target, "LeftHand", window=3, ease=0.1)
    height = doc.up.height
    pose = doc.pose_at(frame)
    live = positions(sk, pose)
    assert np.linalg.norm(live[hand] - target) < 1e-3 * height
    lock = sk.index(locks[0])
    before = doc.motion.frame(frame)
    assert quat_gap(pose.rotations[lock], before.rotations[lock]).max() < 1e-6
    held = [p for p in pins if p.frames[0] <= frame < p.frames[1]]
    for pin in held:
        b = sk.index(pin.bone)
        assert np.linalg.norm(live[b] - world[b]) < 1e-3 * height, pin.bone


@pytest.mark.slow
def test_cmu_euler_order_and_bvh_export(cmu_cut, tmp_path):
    doc = Document(cmu_cut, source="cmu_01_01.bvh")
    sk = doc.skeleton
    assert doc.rotation_order("LeftArm") == "zyx"  # the file's Zrotation Yrotation Xrotation
    doc.set_frame(10)
    doc.rotate((25.0, -15.0, 40.0), "LeftArm", degrees=True)
    assert doc.euler("LeftArm") == pytest.approx((25.0, -15.0, 40.0), abs=1e-4)
    doc.key()
    (path,) = export(doc, "bvh", tmp_path)
    assert path.name == "cmu_01_01.bvh"
    skeleton, motion = jaxik.load_bvh(path)
    assert skeleton.names == sk.names and motion.num_frames == doc.num_frames
    gap = np.abs(positions(skeleton, motion.pose) - positions(sk, doc.motion.pose))
    assert gap.max() < 1e-3  # CMU units: text decimals and float32 of a 30-unit body
    key = motion.pose.rotations[10, sk.index("LeftArm")]
    x, y, z, w = Rotation.from_euler("ZYX", (25.0, -15.0, 40.0), degrees=True).as_quat()
    assert quat_gap(key, (w, x, y, z)) < 1e-5


def test_the_constraint_table_groups_per_frame_holds_into_ranges():
    """Apply holds a bone frame by frame: the table has one row per kind, bone and run of
    touching frames, with the run's worst error and "yes" only if every frame holds. The
    reference is the per-frame list itself, grouped here by a scan over frames."""
    from jaxik.editing import ConstraintReport, EditReport, Pin, Reach

    rng = np.random.default_rng(3)
    tol = 1e-3
    per_frame = []  # (kind, bone, frame, error)
    for f in range(10, 20):  # a lock held at each frame the bump moved
        per_frame.append(("Reach", "LeftFoot", f, float(rng.uniform(0, 2e-3))))
    per_frame.append(("Reach", "LeftFoot", 40, 1e-4))  # apart: its own row
    cons = []
    for kind, bone, f, err in per_frame:
        c = Reach(bone, f, (0.0, 0.0, 0.0)) if kind == "Reach" else Pin(bone, (f, f + 1))
        cons.append(ConstraintReport(c.name, bone, (f, f + 1), err, err <= tol))
    # the lock's path pinned around them, and a target of another bone
    cons.append(ConstraintReport(Pin("LeftFoot", (0, 10)).name, "LeftFoot", (0, 10), 0.0, True))
    cons.append(ConstraintReport(Pin("LeftFoot", (20, 60)).name, "LeftFoot", (20, 60), 0.0, True))
    hand = Reach("RightHand", (13, 16), (1.0, 1.0, 1.0))
    cons.insert(3, ConstraintReport(hand.name, "RightHand", (13, 16), 5e-4, True))
    report = EditReport((), 0.0, tol, False, 0, 0.0, constraints=tuple(cons))
    lines = report.constraint_table().splitlines()[2:]
    rows = [[x.strip() for x in line.strip("|").split("|")] for line in lines]

    expected = []
    frames = np.array([f for _, _, f, _ in per_frame[:10]])
    errs = np.array([e for *_, e in per_frame[:10]])
    assert np.all(np.diff(frames) == 1)  # one run
    held = "yes" if (errs <= tol).all() else "NO"
    expected.append(["Reach LeftFoot (10 constraints)", "10:20", f"{errs.max():.3g}", held])
    expected.insert(1, [hand.name, "13:16", "0.0005", "yes"])
    expected.append(["Reach LeftFoot@40", "40:41", "0.0001", "yes"])
    expected += [
        ["Pin LeftFoot@0:10", "0:10", "0", "yes"],
        ["Pin LeftFoot@20:60", "20:60", "0", "yes"],
    ]
    # rows in the order of each run's first constraint: the run of LeftFoot starts first
    assert rows == [expected[0], expected[1], expected[2], expected[3], expected[4]], rows
    assert held == "NO"  # some frame is over the tolerance: the row says so
    # a table with no per-frame runs is as before: one row per constraint
    single = EditReport((), 0.0, tol, True, 0, 0.0, constraints=(cons[-1], cons[3]))
    assert len(single.constraint_table().splitlines()) == 4
