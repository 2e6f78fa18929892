"""Up axis, standing height and floor from the motion (`jaxik.ground`), on real clips from
several sources, checked with an independent numpy FK; a rest pose laid on the floor (the
animation unchanged) gives the same answers."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import BVH_DIR, rest_on_the_floor
from jaxik.editing import contact_bones, detect_contacts
from jaxik.ground import estimate_up
from jaxik.io import load_bvh
from realclips import FILES, clip, np_fk, standing


@pytest.mark.parametrize("name", [*FILES, "builtin"])
def test_up_axis_and_height_from_the_motion(name):
    sk, m = clip(name)
    pos = np_fk(sk, m)
    up = estimate_up(sk, m)
    axis = FILES.get(name, 1)
    assert up.axis == axis and up.source == "from the motion", up
    # within 15 % of the standing extent along the true up axis, computed here
    assert abs(up.height - standing(pos, axis)) <= 0.15 * standing(pos, axis)
    # the floor is where the lowest bone is in most frames
    low = pos[..., axis].min(axis=1)
    assert np.percentile(low, 1) - 0.05 * up.height <= up.floor <= np.median(low)
    # the same decision from given positions (here numpy's FK), with no FK of its own
    given = estimate_up(sk, m, positions=pos)
    assert (given.axis, given.source) == (up.axis, up.source)
    np.testing.assert_allclose(
        [given.height, given.floor], [up.height, up.floor], rtol=1e-9, atol=1e-12 * up.height
    )
    with pytest.raises(ValueError, match="positions have shape"):
        estimate_up(sk, m, positions=pos[:-1])


@pytest.mark.parametrize("name", ["rokoko_jesse_dance.bvh", "fair1_zombie_zup.bvh", "builtin"])
def test_a_rest_pose_that_does_not_stand_changes_nothing(name):
    sk, m = clip(name)
    lying, same = rest_on_the_floor(sk, m)
    np.testing.assert_allclose(
        np_fk(lying, same),
        np_fk(sk, m),
        atol=1e-9 * standing(np_fk(sk, m), 1 if name != "fair1_zombie_zup.bvh" else 2),
    )
    # the rest pose really lies down: its own guess is off
    assert abs(lying.height() - sk.height()) > 0.1 * sk.height() or lying.up_axis() != sk.up_axis()
    a, b = estimate_up(sk, m), estimate_up(lying, same)
    assert (a.axis, a.source) == (b.axis, b.source)
    assert b.height == pytest.approx(a.height, rel=1e-9)
    feet = contact_bones(sk)
    assert detect_contacts(sk, m, feet) == detect_contacts(lying, same, feet)


def test_bare_skeleton_falls_back_to_the_rest_pose_and_weak_evidence_to_y():
    sk, m = clip("builtin")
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


@pytest.mark.parametrize("turn", [False, True])
def test_a_quadrupeds_head_leads_its_feet_along_the_floor(turn):
    """The Fox walks on four legs: its head is ahead of its hind feet, not above them, so the
    floor decides (the lowest bone keeps one level along +Y, glTF's up). The whole motion
    turned so that +Z is up gives +Z."""
    import warnings

    from scipy.spatial.transform import Rotation

    from conftest import shared_file
    from jaxik.io import load_gltf
    from jaxik.pose import Motion, Pose

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fox = load_gltf(shared_file("gltf", "Fox.glb"))
    turned = Rotation.from_euler("x", 90, degrees=True)  # +Y goes to +Z
    for name, m in fox.animations.items():
        pose = m.pose
        if turn:
            root = turned.apply(np.array(pose.root_position))
            rot = np.array(pose.rotations)
            r0 = Rotation.from_quat(rot[:, 0][:, [1, 2, 3, 0]])
            rot[:, 0] = (turned * r0).as_quat()[:, [3, 0, 1, 2]]
            m = Motion(Pose(root, rot, pose.translations), m.fps)
        up = estimate_up(fox.skeleton, m)
        assert up.axis == (2 if turn else 1) and up.source == "from the motion", (name, up)
        pos = np_fk(fox.skeleton, m)
        assert abs(up.height - standing(pos, up.axis)) <= 0.15 * standing(pos, up.axis)


def test_a_walks_short_cuts_stand_by_their_head_not_a_passing_floor():
    """Cut into one-second pieces, the CMU walk is +Y up in every piece: over a second the
    lowest bone can keep a level along the walking direction too (a foot planted), but the
    head is not above the feet along it, so that floor does not outvote the head."""
    from conftest import shared_file
    from jaxik.pose import Motion

    sk, m = load_bvh(shared_file("bvh", "cmu_01_01.bvh"))
    pos = np_fk(sk, m)
    n = int(m.fps)
    for a in range(0, m.num_frames - n, n // 2):
        cut = Motion(m.pose[np.arange(a, a + n)], m.fps)
        up = estimate_up(sk, cut, positions=pos[a : a + n])
        assert up.axis == 1 and up.alignment > 0.9, (a, up)
