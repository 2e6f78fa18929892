"""World locks hold through Apply where the edit is wide or the solver bends every joint.

Two sessions of issue 28 that let a lock drift: a target held over a window of 8 frames on a
real walk (the holds Apply adds where its bump moved the locked bones eased into the frames
next to them: the target frame's pose and the frames past the bump were pulled towards a
neighbouring frame's position), and a head locked in the world, which makes the solver
Levenberg-Marquardt (its pull towards the start left the preview's head off its place, and
with it the frame Apply pins to the preview).

References: world positions by a numpy FK (`realclips.numpy_fk`), the document's height as
the unit of every tolerance. Each session is applied once per module.
"""

from __future__ import annotations

import numpy as np
import pytest

import jaxik
from conftest import shared_file
from jaxik.editing import Pin, Reach, default_solver
from jaxik.solvers import LevenbergMarquardt
from jaxik.studio import Document
from realclips import np_transforms, quat_gap

WINDOW = 8  # frames either side of the target frame held


def world(skeleton, pose):
    """World positions and rotations (float64) of a pose or a clip."""
    t = np_transforms(skeleton, pose)
    return t.positions, t.rotations


def session(doc: Document, locks, frame: int, move, **timing):
    """Lock `locks` in the world, move the right hand by `move` heights at `frame`, preview
    it and apply: `(preview, motion before, layer)`."""
    for bone in locks:
        doc.set_lock(bone)
    doc.set_frame(frame)
    sk, h = doc.skeleton, doc.up.height
    hand = doc.display().positions[sk.index("RightHand")].astype(np.float64)
    doc.set_target(hand + np.asarray(move) * h, "RightHand", **timing)
    preview = doc.display()
    before = doc.motion
    return preview, before, doc.apply()


def assert_locks_hold(doc, before, locks, frame, preview):
    """Every lock within 1e-3 of the height of its place at every frame (position) and turned
    by under 1e-2 (quaternion distance); every bone at `frame` within 1e-3 of the height of
    the preview."""
    sk, h = doc.skeleton, doc.up.height
    pos0, rot0 = world(sk, before.pose)
    pos1, rot1 = world(sk, doc.motion.pose)
    for bone in locks:
        i = sk.index(bone)
        travel = np.linalg.norm(pos1[:, i] - pos0[:, i], axis=-1)
        at = int(travel.argmax())
        assert travel.max() <= 1e-3 * h, f"{bone} moved {travel.max() / h:.3g} h at frame {at}"
        assert quat_gap(rot1[:, i], rot0[:, i]).max() < 1e-2, bone
    gap = np.linalg.norm(pos1[frame] - preview.positions, axis=-1)
    worst = sk.names[int(gap.argmax())]
    assert gap.max() <= 1e-3 * h, f"{worst} is {gap.max() / h:.3g} h from the preview"
    # the edit did move the body there: the checks above could fail
    hand = sk.index("RightHand")
    assert np.linalg.norm(pos1[frame, hand] - pos0[frame, hand]) > 0.1 * h


# -- a window of 8 frames on a real walk ----------------------------------------------------------

CMU_LOCKS = ("LeftFoot", "LeftHand")  # a foot that plants and lifts, a hand that swings
CMU_FRAME = 60


@pytest.fixture(scope="module")
def cmu_window():
    """One second of CMU 01_01 (120 fps) from frame 400 (tests/test_studio_document.py's cut,
    whose programs it shares), LeftFoot and LeftHand locked in the world, the right hand
    raised and moved aside at frame 60, held 8 frames either side."""
    skeleton, motion = jaxik.load_bvh(shared_file("bvh", "cmu_01_01.bvh"))
    character = jaxik.Character(skeleton, (), {"cut": motion[400:520]}, name="cmu_01_01")
    doc = Document(character, source="cmu_01_01.bvh")
    up = np.eye(3)[doc.up.axis]
    side = np.eye(3)[(doc.up.axis + 1) % 3]
    preview, before, layer = session(
        doc, CMU_LOCKS, CMU_FRAME, 0.1 * up + 0.1 * side, window=WINDOW
    )
    return doc, preview, before, layer


@pytest.mark.slow
def test_locks_hold_over_a_wide_window_on_a_real_walk(cmu_window):
    doc, preview, before, _ = cmu_window
    assert preview.solved and preview.gaps == ()
    assert "every constraint holds" in doc.message, doc.message
    assert_locks_hold(doc, before, CMU_LOCKS, CMU_FRAME, preview)
    # the locks' holds are a few pins of their paths, not a reach at every frame
    names = [c.name for c in doc.layers[-1].report.constraints]
    assert not any(n.startswith(("Reach LeftFoot", "Reach LeftHand")) for n in names), names
    # the hand is held where the preview put it over the whole window
    sk, h = doc.skeleton, doc.up.height
    pos1, _ = world(sk, doc.motion.pose)
    hand = pos1[CMU_FRAME - WINDOW : CMU_FRAME + WINDOW + 1, sk.index("RightHand")]
    reach = np.linalg.norm(hand - preview.positions[sk.index("RightHand")], axis=-1)
    assert reach.max() <= 1e-3 * h, f"the hand is off by {reach.max() / h:.3g} h"


# -- a head locked with Levenberg-Marquardt ----------------------------------------------------

HEAD_LOCKS = ("Head",)
HEAD_FRAME = 30


@pytest.fixture(scope="module")
def head_lock():
    """The walker with the head locked in the world, the right hand raised and moved forward
    at frame 30 (a reach the chest must help with), held 2 frames either side with an ease of
    0.2 s (tests/test_studio_document.py's apply: the same edit programs)."""
    doc = Document(jaxik.default_character(60, 30.0))
    start = doc.display(HEAD_FRAME).positions.astype(np.float64)
    move = (0.0, 0.09, 0.12)
    preview, before, layer = session(doc, HEAD_LOCKS, HEAD_FRAME, move, window=2, ease=0.2)
    return doc, start, preview, before, layer


def test_a_head_lock_holds_with_levenberg_marquardt(head_lock):
    doc, start, preview, before, _ = head_lock
    sk, h = doc.skeleton, doc.up.height
    # a head lock is off the limb ends: the edit's default solver bends every joint
    solver = default_solver(sk, [Pin("Head", (0, 1)), Reach("RightHand", 0, (0.0, 0.0, 0.0))])
    assert isinstance(solver, LevenbergMarquardt)
    assert preview.solved and preview.gaps == ()
    # the preview holds the head where it is and reaches the target
    head = sk.index("Head")
    assert np.linalg.norm(preview.positions[head] - start[head]) <= 1e-3 * h
    assert preview.residual <= 1e-3 * h
    assert "every constraint holds" in doc.message, doc.message
    assert_locks_hold(doc, before, HEAD_LOCKS, HEAD_FRAME, preview)


# -- a pin of a path of its own ----------------------------------------------------------------


def test_a_path_pin_holds_its_frames_and_blends_into_no_other():
    """Where a reach's ease covers a pinned bone, a pin of a path given frame by frame holds
    exactly its frames, and the frames next to it keep their own pin (the input's path): no
    blend towards the path's first or last point (a reach per frame would ease into both)."""
    # internal: the plan's per-frame targets show this without a full solve
    from jaxik.editing._plan import plan_edit

    walker = jaxik.default_character(60, 30.0)
    sk, motion = walker.skeleton, walker.animations[next(iter(walker.animations))]
    pos, rot = world(sk, motion.pose)
    foot, hand = sk.index("LeftFoot"), sk.index("RightHand")
    a, b = 24, 36
    path = pos[a:b, foot] + np.array([0.0, 0.05, 0.0])  # another path than the input's
    cons = [
        Reach("RightHand", (28, 33), tuple(pos[30, hand] + 0.1), ease=8.0),
        Pin("LeftFoot", (0, 60)),  # the input's own path everywhere
        Pin("LeftFoot", (a, b), path, rotation=rot[a:b, foot]),
    ]
    plan = plan_edit(sk, motion, cons, pos, rot, 15.0, 1.0)
    frames = plan.frames[plan.valid]
    k = plan.cons.pos_bones.index(foot)
    targets = np.asarray(plan.cons.positions, np.float64)[: len(frames), k]
    inside = (frames >= a) & (frames < b)
    np.testing.assert_allclose(targets[inside], path[frames[inside] - a], atol=1e-6)
    np.testing.assert_allclose(targets[~inside], pos[frames[~inside], foot], atol=1e-6)
    # the reach's ease covers frames on both sides of the path
    assert (frames < a).sum() >= 3 and (frames >= b).sum() >= 3
    assert plan.hold[: len(frames), k].all()  # every one a constraint, none an ease
    # the report measures the pin against its own path
    assert [c.name for c, *_ in plan.items][-1] == "Pin LeftFoot@24:36"
    # a path is held frame by frame: an ease, a wrong length or a lone rotation is refused
    with pytest.raises(ValueError, match="no ease"):
        Pin("LeftFoot", (a, b), path, ease=3.0)
    with pytest.raises(ValueError, match=r"12 rows of 3 .*, or 3 numbers \(one point\)"):
        Pin("LeftFoot", (a, b), path[:-1])
    # one point in a row of its own, over several frames, is that point held (no path); over
    # one frame it is a path of one row
    point = Pin("LeftFoot", (a, b), path[:1])
    assert not point.path and point.position == tuple(float(v) for v in path[0])
    assert Pin("LeftFoot", (a, a + 1), path[:1]).path
    with pytest.raises(ValueError, match="only with a path"):
        Pin("LeftFoot", (a, b), rotation=rot[a:b, foot])
