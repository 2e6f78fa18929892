"""Displacement layers, key frames and contact detection (no IK needed)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxik import quat
from jaxik.editing import (
    DisplacementLayer,
    Keyframes,
    Lock,
    Pin,
    Reach,
    apply_layers,
    detect_contacts,
    fit_displacement,
)
from jaxik.examples import default_character
from jaxik.fk import fk_serial
from jaxik.io import load_layer, save_layer
from jaxik.pose import Motion, Pose


@pytest.fixture(scope="module")
def walk():
    c = default_character(90, 30.0)
    return c.skeleton, c.motion


def _layer(sk, n, rng, cells=6):
    frames = np.sort(rng.choice(n, 12, replace=False)).astype(float)
    root = rng.normal(size=(12, 3)) * 0.05
    rot = rng.normal(size=(12, sk.num_bones, 3)) * 0.1
    curve = fit_displacement(frames, root, rot, cells, t0=0.0, t1=float(n - 1))
    return DisplacementLayer((curve,), sk.names, n, 30.0)


def test_layer_apply_is_root_plus_and_q_exp(walk):
    sk, m = walk
    rng = np.random.default_rng(0)
    layer = _layer(sk, m.num_frames, rng)
    out = layer.apply(m, sk)
    ((root, rot),) = layer.displacement(np.arange(m.num_frames))
    np.testing.assert_allclose(out.pose.root_position, m.pose.root_position + root, atol=1e-12)
    # q exp(v) with exp(v) a rotation by 2|v| about v (scipy as the reference)
    r = np.asarray(rot)[10, 3]
    ref = Rotation.from_quat(
        np.roll(np.asarray(m.pose.rotations[10, 3]), -1)
    ) * Rotation.from_rotvec(2 * r)
    got = np.asarray(out.pose.rotations[10, 3])
    want = np.roll(ref.as_quat(), 1)
    assert min(np.abs(got - want).max(), np.abs(got + want).max()) < 1e-9


def test_layer_scale_and_compose(walk):
    sk, m = walk
    rng = np.random.default_rng(1)
    a, b = _layer(sk, m.num_frames, rng), _layer(sk, m.num_frames, rng)
    zero = a.scaled(0.0).apply(m)
    np.testing.assert_allclose(zero.pose.rotations, m.pose.rotations, atol=1e-15)
    both = apply_layers(m, [a, b], sk)
    np.testing.assert_allclose(both.pose.rotations, b.apply(a.apply(m)).pose.rotations, atol=1e-15)
    # rotation levels compose (not commute) in general
    other = apply_layers(m, [b, a])
    assert np.abs(np.asarray(other.pose.rotations) - np.asarray(both.pose.rotations)).max() > 1e-6
    ((r2, _),) = a.scaled(2.0).displacement(np.arange(5))
    ((r1, _),) = a.displacement(np.arange(5))
    np.testing.assert_allclose(r2, 2 * np.asarray(r1), atol=1e-12)


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_layer_save_load_round_trip(walk, tmp_path, suffix):
    sk, m = walk
    layer = _layer(sk, m.num_frames, np.random.default_rng(2)).scaled(0.5)
    path = tmp_path / f"layer{suffix}"
    save_layer(layer, path)
    back = load_layer(path)
    assert back.bone_names == sk.names and back.num_frames == m.num_frames and back.scale == 0.5
    np.testing.assert_array_equal(back.levels[0].control_points, layer.levels[0].control_points)
    np.testing.assert_allclose(back.apply(m).pose.rotations, layer.apply(m).pose.rotations, atol=0)


def test_layer_bad_files(walk, tmp_path):
    sk, m = walk
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match=r"bad.json:1: not valid JSON"):
        load_layer(p)
    good = _layer(sk, m.num_frames, np.random.default_rng(3)).to_dict()
    good["levels"][0]["control_points"][0][0] = float("nan")
    p.write_text(json.dumps(good))
    with pytest.raises(ValueError, match="level 0 has non-finite"):
        load_layer(p)
    with pytest.raises(ValueError, match=r"\.txt"):
        load_layer(tmp_path / "x.txt")
    # a corrupt .npz, and one holding Python objects: named, never unpickled
    z = tmp_path / "bad.npz"
    z.write_bytes(b"PK\x03\x04 not really a zip file")
    with pytest.raises(ValueError, match=r"bad.npz: not a displacement layer file"):
        load_layer(z)
    np.savez(z, meta=np.array([{"levels": []}], dtype=object))
    with pytest.raises(ValueError, match=r"bad.npz: .*Python objects, which are never loaded"):
        load_layer(z)
    # an existing file survives a failed save
    target = tmp_path / "keep.json"
    target.write_text("old")
    with pytest.raises(ValueError):
        save_layer(_layer(sk, m.num_frames, np.random.default_rng(4)), tmp_path / "keep.txt")
    assert target.read_text() == "old"
    with pytest.raises(ValueError, match="layer is for 27 bones"):
        _layer(sk, m.num_frames, np.random.default_rng(5)).apply(
            Motion(Pose(np.zeros((4, 3)), np.tile([1.0, 0, 0, 0], (4, 3, 1))), 30.0)
        )


def test_constraint_validation():
    with pytest.raises(ValueError, match=r"Reach\('RightHand'\).position needs 3 numbers"):
        Reach("RightHand", 3, (1.0, 2.0))
    with pytest.raises(ValueError, match="non-finite"):
        Reach("RightHand", 3, (1.0, float("nan"), 0))
    with pytest.raises(ValueError, match="frames 30:10: start must be below stop"):
        Pin("LeftFoot", (30, 10))
    assert Pin("LeftFoot", range(3, 9)).frames == (3, 9)
    assert Lock("Spine").bone == "Spine"


def test_detect_contacts_finds_the_walks_stance(walk):
    sk, m = walk
    pins = detect_contacts(sk, m, ["LeftFoot", "RightFoot"])
    assert {p.bone for p in pins} == {"LeftFoot", "RightFoot"}
    pos = np.asarray(fk_serial(sk, m.pose).positions)
    for p in pins:
        a, b = p.frames
        foot = pos[a:b, sk.index(p.bone)]
        # inside a detected contact the foot is on the floor and still
        assert foot[:, 1].max() < 0.08 + 0.02 * sk.height()
        assert np.linalg.norm(foot - foot.mean(0), axis=-1).max() < 0.01
    # most stance frames are found (the walk's stance is 60 % of each cycle)
    covered = sum(b - a for p in pins for a, b in [p.frames])
    assert covered > 0.45 * 2 * m.num_frames


def test_keyframes_to_motion_slerp_and_bspline(walk):
    sk, _ = walk
    k = Keyframes()
    q1 = np.asarray(quat.from_euler([0.0, 0.0, 1.0], "zyx"))
    k.set_rotation("LeftArm", 0.0, [1, 0, 0, 0]).set_rotation("LeftArm", 1.0, q1)
    k.set_root(0.0, [0, 1, 0]).set_root(1.0, [0, 1, 2])
    m = k.to_motion(sk, 10.0)
    assert m.num_frames == 11
    b = sk.index("LeftArm")
    # halfway: half the angle about the same axis, root halfway
    half = np.asarray(quat.from_euler([0.0, 0.0, 0.5], "zyx"))
    got = np.asarray(m.pose.rotations[5, b])
    assert min(np.abs(got - half).max(), np.abs(got + half).max()) < 1e-9
    np.testing.assert_allclose(m.pose.root_position[5], [0, 1, 1], atol=1e-12)
    np.testing.assert_allclose(m.pose.rotations[:, 0], np.tile([1.0, 0, 0, 0], (11, 1)))
    smooth = k.set_rotation("LeftArm", 0.5, q1).to_motion(sk, 10.0, interpolation="bspline")
    assert np.all(np.isfinite(np.asarray(smooth.pose.rotations)))
    with pytest.raises(ValueError, match="no bone named 'Nope'"):
        Keyframes().set_rotation("Nope", 0.0, [1, 0, 0, 0]).to_motion(sk, 10.0)
    with pytest.raises(ValueError, match="rotation must be 4 finite numbers"):
        Keyframes().set_rotation("LeftArm", 0.0, [1, 0, 0])


def test_keyframes_as_a_layer_hit_their_keys(walk):
    sk, m = walk
    b = sk.index("RightForeArm")
    key = np.asarray(quat.from_euler([0.0, 0.8, 0.0], "zyx"))
    k = Keyframes().set_rotation("RightForeArm", 1.5, key)
    layer = k.to_layer(sk, m, cells=4)
    out = layer.apply(m, sk)
    got = np.asarray(out.pose.rotations[45, b])
    assert min(np.abs(got - key).max(), np.abs(got + key).max()) < 1e-6
    # other bones untouched
    np.testing.assert_allclose(out.pose.rotations[:, 0], m.pose.rotations[:, 0], atol=1e-15)
