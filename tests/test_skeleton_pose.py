"""Skeleton validation and queries, Pose and Motion behaviour."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from jaxik import quat
from jaxik.pose import Motion, Pose
from jaxik.skeleton import Skeleton

NAMES = ["hips", "spine", "head", "lleg", "lfoot", "rleg"]
PARENTS = [-1, 0, 1, 0, 3, 0]


@pytest.fixture
def skel():
    off = np.array([[0, 0, 0], [0, 1, 0], [0, 1, 0], [0.2, -0.1, 0], [0, -1, 0], [-0.2, -0.1, 0]])
    return Skeleton(NAMES, PARENTS, off)


@pytest.mark.parametrize(
    "names, parents, match",
    [
        (["a", "b", "a"], [-1, 0, 0], "duplicate bone name 'a'"),
        (["a", "b", "c"], [-1, -1, 0], "2 roots"),
        (["a", "b"], [-1, 5], "bone 'b' has parent index 5, out of range"),
        (["a", "b", "c"], [-1, 2, 1], "bone 'b' is in a cycle"),
        (["a", "b", "c"], [-1, 2, 0], "bone 'b' comes before its parent"),
        (["a", "b"], [1, 0], "no root"),
        (["a", "b"], [-1, 1], "bone 'b' is its own parent"),
        (["a", ""], [-1, 0], "empty or non-string name"),
        (["a"], [-1, 0], "1 bone names but 2 parent"),
    ],
)
def test_bad_topology_names_the_bone(names, parents, match):
    with pytest.raises(ValueError, match=match):
        Skeleton(names, parents[: max(len(parents), 1)], np.zeros((len(names), 3)))


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"offsets must have shape \(2, 3\)"):
        Skeleton(["a", "b"], [-1, 0], np.zeros((3, 3)))
    with pytest.raises(ValueError, match="rest_rotations"):
        Skeleton(["a", "b"], [-1, 0], np.zeros((2, 3)), rest_rotations=np.zeros((2, 3)))


def test_queries(skel):
    assert skel.index("head") == 2 and skel.index(-1) == 5
    with pytest.raises(ValueError, match="no bone named 'haed'.*head"):
        skel.index("haed")
    with pytest.raises(ValueError, match="out of range"):
        skel.index(6)
    assert skel.children("hips") == (1, 3, 5)
    assert skel.chain("hips", "lfoot") == (0, 3, 4)
    assert skel.chain("lleg", "lfoot") == (3, 4)
    with pytest.raises(ValueError, match="not a descendant"):
        skel.chain("spine", "lfoot")
    assert skel.subtree("hips") == tuple(range(6))
    assert skel.subtree("lleg") == (3, 4)
    assert skel.ancestors("lfoot") == (3, 0)
    assert skel.levels == ((0,), (1, 3, 5), (2, 4))
    assert skel.depth_order == (0, 1, 3, 5, 2, 4)
    # height: head at y=2, foot at y=-1.1
    np.testing.assert_allclose(skel.height(), 3.1)
    assert skel.up_axis() == 1
    assert skel.tree().splitlines()[:2] == ["hips", "  spine"]


def test_rest_world_positions_with_rest_rotations():
    # a 90 degree rest rotation about z at the root turns the child's offset x -> y
    rest = np.array([[np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], [1, 0, 0, 0]])
    sk = Skeleton(["a", "b"], [-1, 0], np.array([[0, 0, 0], [1.0, 0, 0]]), rest_rotations=rest)
    np.testing.assert_allclose(sk.rest_world_positions()[1], [0, 1, 0], atol=1e-12)


def test_pose_validation_and_indexing(rng):
    with pytest.raises(ValueError, match="batch shapes differ"):
        Pose(np.zeros((3, 3)), np.zeros((4, 2, 4)))
    with pytest.raises(ValueError, match="rotations must have shape"):
        Pose(np.zeros(3), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="translations must have shape"):
        Pose(np.zeros((2, 3)), np.zeros((2, 5, 4)), np.zeros((2, 4, 3)))
    p = Pose(rng.normal(size=(5, 3)), rng.normal(size=(5, 2, 4)))
    assert p.batch_shape == (5,) and p.num_bones == 2
    np.testing.assert_array_equal(p[2].rotations, p.rotations[2])
    with pytest.raises(IndexError):
        p[0][0]


def test_motion_slicing_and_resampling(rng):
    n = 31
    q = quat.from_euler(np.stack([np.linspace(0, 2, n)] * 3, -1) * [1, 0.5, -0.3], "zyx")
    q = np.stack([q, quat.identity((n,))], axis=1)
    root = np.stack([np.linspace(0, 3, n), np.zeros(n), np.zeros(n)], -1)
    m = Motion(Pose(root, q), fps=30)
    assert m.num_frames == n and np.isclose(m.duration, 1.0)
    assert m[::2].fps == 15 and m[::2].num_frames == 16
    with pytest.raises(IndexError, match="frame 31"):
        m.frame(31)
    with pytest.raises(ValueError, match="fps"):
        Motion(m.pose, fps=0)
    r = m.resample(120)
    assert r.num_frames == 121
    t_new = np.arange(121) / 120
    slerp = Slerp(np.arange(n) / 30, Rotation.from_quat(np.roll(np.asarray(q[:, 0]), -1, -1)))
    ref = np.roll(slerp(t_new).as_quat(), 1, -1)
    got = np.asarray(r.pose.rotations[:, 0])
    d = np.minimum(np.abs(got - ref).max(-1), np.abs(got + ref).max(-1))
    assert d.max() < 1e-9
    np.testing.assert_allclose(r.pose.root_position[:, 0], t_new * 3, atol=1e-12)
