"""Real clips for the editing tests: the shared files, an independent numpy FK, one reach.

Imported by the test modules (not a test module itself, so pytest collects nothing here);
the two tests at the end run in each module that imports them, on that module's `case`
fixture (its own clips).
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_file
from jaxik.demo import reach_target
from jaxik.editing import Reach, detect_contacts, edit
from jaxik.examples import default_character
from jaxik.fk import Transforms
from jaxik.io import load_bvh
from jaxik.solvers import guess_limbs

# file -> expected up axis (0 X, 1 Y, 2 Z)
FILES = {
    "cmu_cgspeed_walk_crlf.bvh": 1,
    "rokoko_jesse_dance.bvh": 1,
    "bvhtools_test3_rigify_meters.bvh": 1,
    "fair1_zombie_zup.bvh": 2,
    "cmu_01_01.bvh": 1,
}


def numpy_fk(parents, offsets, root, quats, translations=None):
    """Bone-by-bone FK in plain numpy (not jaxik's FK), vectorised over any batch axes: world
    rotations `(*batch, bones, 4)` (wxyz, `R_i = R_parent q_i`) and positions
    `(*batch, bones, 3)` (`P_i = P_parent + R_parent o_i`, `o_i` the offset or translation)."""
    q = np.asarray(quats, np.float64)
    root = np.asarray(root, np.float64)
    off = np.asarray(offsets, np.float64)
    tr = None if translations is None else np.asarray(translations, np.float64)
    rot, pos = np.zeros(q.shape), np.zeros((*q.shape[:-1], 3))
    for i, p in enumerate(parents):
        if p < 0:
            rot[..., i, :], pos[..., i, :] = q[..., i, :], root
            continue
        a, b = rot[..., p, :], q[..., i, :]
        w1, v1, w2, v2 = a[..., :1], a[..., 1:], b[..., :1], b[..., 1:]
        rot[..., i, :1] = w1 * w2 - np.sum(v1 * v2, -1, keepdims=True)
        rot[..., i, 1:] = w1 * v2 + w2 * v1 + np.cross(v1, v2)
        o = off[i] if tr is None else tr[..., i, :]
        t = 2 * np.cross(v1, o)
        pos[..., i, :] = pos[..., p, :] + o + w1 * t + np.cross(v1, t)
    return rot, pos


def np_transforms(skeleton, pose) -> Transforms:
    """World rotations and positions of a pose (any batch axes) by `numpy_fk`, as numpy arrays
    in a `Transforms`: the forward reference of the tests (an eager jaxik FK compiles its ops
    anew for every shape)."""
    arrays = (pose.root_position, pose.rotations, pose.translations)
    return Transforms(*numpy_fk(skeleton.parents, skeleton.offsets, *arrays))


def quat_gap(a, b) -> np.ndarray:
    """Distance between unit quaternions up to sign (q and -q are one rotation)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.minimum(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))


def np_fk(skeleton, motion) -> np.ndarray:
    """World positions `(frames, bones, 3)` bone by bone in plain numpy (not jaxik's FK)."""
    return np_transforms(skeleton, motion.pose).positions


def clip(name: str, frames: int | None = None):
    if name == "builtin":
        c = default_character(150, 30.0)
        sk, m = c.skeleton, c.motion
    else:
        sk, m = load_bvh(shared_file("bvh", name))
    return sk, (m if frames is None else m[:frames])


def standing(pos: np.ndarray, axis: int) -> float:
    return float(np.percentile(np.ptp(pos[..., axis], axis=1), 95))


def reach_edit(name: str, frames: int | None):
    """A mid-clip reach of the right hand (the demo's target), feet on their contacts."""
    sk, m = clip(name, frames)
    hand = sk.names[sk.index(guess_limbs(sk).right_arm[-1])]
    f = m.num_frames // 2
    target = reach_target(sk, m, hand, f)
    pins = detect_contacts(sk, m)
    result = edit(sk, m, [Reach(hand, f, tuple(target)), *pins])
    return sk, m, hand, f, target, pins, result


def check_reach_holds_and_stays_local(case) -> None:
    sk, m, hand, f, target, pins, result = case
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


def check_root_stays_smooth(case) -> None:
    sk, m, hand, f, target, pins, result = case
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
def test_mid_clip_reach_holds_and_stays_local(case):
    check_reach_holds_and_stays_local(case)


@pytest.mark.slow
def test_root_stays_smooth_inside_the_edit(case):
    check_root_stays_smooth(case)
