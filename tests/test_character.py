"""The built-in character: a sane humanoid whose walk keeps the feet planted in stance."""

from __future__ import annotations

import numpy as np
import pytest

from jaxik.character import default_character, default_skeleton
from jaxik.fk import fk_serial


@pytest.fixture(scope="module")
def walk():
    sk, m = default_character(120, 30.0)
    return sk, m, np.asarray(fk_serial(sk, m.pose).positions)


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
