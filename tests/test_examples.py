"""The built-in examples: a sane humanoid whose walk keeps the feet planted in stance, the CMU
humanoid under three naming schemes, and the open chain."""

from __future__ import annotations

import numpy as np
import pytest

from jaxik.examples import chain, default_character, default_skeleton, humanoid, walk_cycle
from jaxik.fk import fk_serial
from jaxik.mesh import Character


@pytest.fixture(scope="module")
def walk():
    c = default_character(120, 30.0)
    sk, m = c.skeleton, c.motion
    return sk, m, np.asarray(fk_serial(sk, m.pose).positions)


def test_default_character_is_the_walker():
    c = default_character(12, 24.0)
    assert isinstance(c, Character)
    assert list(c.animations) == ["walk"] and c.meshes == ()
    assert (c.up_axis, c.unit, c.name) == (1, 1.0, "jaxik walker")
    assert c.skeleton.names == default_skeleton().names
    np.testing.assert_array_equal(c.motion.pose.rotations, walk_cycle(12, 24.0).pose.rotations)
    with pytest.raises(ValueError, match="bare has no animations"):
        _ = Character(c.skeleton, name="bare").motion


def test_skeleton_shape():
    sk = default_skeleton()
    assert 20 <= sk.num_bones <= 30
    assert 1.6 < sk.height() < 1.9 and sk.up_axis() == 1
    for name in ("LeftUpLeg", "LeftLeg", "LeftFoot", "RightArm", "RightForeArm", "RightHand"):
        sk.index(name)
    assert sum(sk.end_sites) == 5


def test_walk_is_unit_quaternions_and_moves_forward(walk):
    sk, m, pos = walk
    assert m.num_frames == 120 and m.fps == 30.0
    np.testing.assert_allclose(np.linalg.norm(m.pose.rotations, axis=-1), 1.0, atol=1e-9)
    speed = (pos[-1, 0, 2] - pos[0, 0, 2]) / m.duration
    assert 0.7 < speed < 1.5  # a walking pace, m/s
    # nothing goes through the floor, the head stays up
    assert pos[..., 1].min() > -1e-6
    assert pos[:, sk.index("Head_End"), 1].min() > 1.55


@pytest.mark.parametrize("side", ["Left", "Right"])
def test_feet_planted_during_stance(walk, side):
    sk, m, pos = walk
    foot = pos[:, sk.index(f"{side}Foot")]
    on_ground = foot[:, 1] < 0.08 + 1e-6
    assert 0.4 < on_ground.mean() < 0.8  # a stance phase of about 60 %
    both = on_ground[1:] & on_ground[:-1]
    step = np.linalg.norm(np.diff(foot, axis=0), axis=-1)
    assert step[both].max() < 1e-6  # planted feet do not slide
    assert step[~both].max() > 0.05  # and they do swing


def test_humanoid_schemes_share_the_rest_pose():
    cmu = humanoid("cmu")
    assert cmu.num_bones == 30 and sum(cmu.end_sites) == 5
    ends = cmu.rest_world()[1][np.flatnonzero(cmu.end_sites)]
    for scheme, head in (("mixamo", "mixamorig:HeadTop_End"), ("lafan", "mixamorig:Head_End")):
        sk = humanoid(scheme, "mixamorig:")
        assert sk.num_bones == 27 and all(n.startswith("mixamorig:") for n in sk.names)
        got = sk.rest_world()[1][np.flatnonzero(sk.end_sites)]
        np.testing.assert_allclose(got, ends, atol=1e-12)  # merged bones keep every end in place
        sk.index(head)
    with pytest.raises(ValueError, match="unknown naming scheme 'bip'"):
        humanoid("bip")


def test_chain_is_open_and_seeded():
    sk = chain(4, length=2.0, seed=1)
    assert sk.parents == (-1, 0, 1, 2, 3) and sk.names[-1] == "b3_End"
    np.testing.assert_array_equal(sk.offsets, chain(4, length=2.0, seed=1).offsets)
    assert not np.array_equal(sk.offsets, chain(4, length=2.0, seed=2).offsets)
