"""The moving root: a static bone (or chain) above the pelvis, as production rigs have, changes
no result of the edit, the contacts, the up axis, batch cleanup, batch ik, the report or the
pictures, and the static bones are never changed (ALGORITHMS.md 6c).

Every variant is built from a clip by wrapping its root in static bones: at the origin (the
reduced clip is then bit for bit the original, so the results are too), or turned and moved
with the pelvis's channels compensated (the same world motion, other numbers in the file);
through a BVH file with six channels on both, or with none on the static bone."""

from __future__ import annotations

import re

import numpy as np
import pytest

import jaxik
from conftest import shared_file
from jaxik.batch import Trajectories, cleanup_clip, fit_clip
from jaxik.editing import Pin, Reach, detect_contacts, edit
from jaxik.examples import default_character, with_static_root
from jaxik.io import format_bvh_string, parse_bvh_string
from realclips import np_fk

TURN = np.array([np.cos(0.35), 0.3 * np.sin(0.35), np.sin(0.35), 0.2 * np.sin(0.35)])
TURN = TURN / np.linalg.norm(TURN)
PLACE = np.array([40.0, 3.0, -25.0])


def wrap(sk, motion, names=("joint_Root",), rot=None, pos=None, scale=1.0):
    """The clip with static bones `names` above its root (`examples.with_static_root`); the
    tests check its world positions against the plain clip's with their own numpy FK."""
    pos = None if pos is None else np.asarray(pos, np.float64) * scale
    return with_static_root(sk, motion, names, rot, pos)


def through_bvh(sk, motion, static_channels=True):
    """The wrapped clip written as BVH (six channels on the static bone and the pelvis) and read
    back; with `static_channels=False` the static bone keeps its OFFSET only (`CHANNELS 0`)."""
    text = format_bvh_string(sk, motion, decimals=9)
    if not static_channels:
        lines = text.split("\n")
        i = next(k for k, line in enumerate(lines) if "CHANNELS" in line)
        lines[i] = re.sub(r"CHANNELS 6 .*", "CHANNELS 0", lines[i])
        m = next(k for k, line in enumerate(lines) if line.startswith("Frame Time"))
        lines[m + 1 :] = [" ".join(r.split()[6:]) if r.strip() else r for r in lines[m + 1 :]]
        text = "\n".join(lines)
    return parse_bvh_string(text)


def world(sk, motion):
    return np_fk(sk, motion)


@pytest.fixture(scope="module")
def walker():
    c = default_character(90, 30.0)
    return c.skeleton, c.motion


def variants(sk, motion):
    """name -> (skeleton, motion, static bone count)."""
    return {
        "origin": (*wrap(sk, motion), 1),
        "origin, six channels in a file": (*through_bvh(*wrap(sk, motion)), 1),
        "origin, no channels on the static bone": (
            *through_bvh(*wrap(sk, motion), static_channels=False),
            1,
        ),
        "turned and moved chain of two": (
            *wrap(sk, motion, ("Armature", "Reference"), TURN, PLACE, scale=0.01),
            2,
        ),
    }


# -- finding it ------------------------------------------------------------------------------


def test_the_moving_root_is_the_pelvis_below_static_bones(walker):
    sk, m = walker
    assert jaxik.moving_root(sk, m).bone == 0
    assert jaxik.moving_root(sk, m).is_identity
    plain = world(sk, m)
    for name, (s, mo, k) in variants(sk, m).items():
        # the same animation, every world position (files round to their decimals)
        assert np.abs(world(s, mo)[:, k:] - plain).max() < 1e-6, name
        frame = jaxik.moving_root(s, mo)
        assert frame.name == sk.names[0], name
        assert frame.static == tuple(range(k)), name
        assert frame.describe().startswith(f"{sk.names[0]} (")
    s, mo, _ = variants(sk, m)["turned and moved chain of two"]
    assert jaxik.moving_root(s, mo).describe() == (
        f"{sk.names[0]} (Armature, Reference above it are static)"
    )


def test_a_static_pelvis_whose_children_move_is_the_root(walker):
    """In place: the pelvis holds still, its legs and spine move; no single child holds all
    that moves, so the pelvis is the root (the legs are not cut off)."""
    sk, m = walker
    s, mo = wrap(sk, m)
    q = np.array(mo.pose.rotations)
    tr = np.array(mo.pose.translations)
    q[:, 1] = q[0, 1]
    tr[:, 1] = tr[0, 1]
    still = jaxik.Motion(jaxik.Pose(mo.pose.root_position, q, tr), mo.fps)
    assert jaxik.moving_root(s, still).name == sk.names[0]
    # a clip where nothing moves keeps bone 0
    frozen = jaxik.Motion(jaxik.Pose(mo.pose.root_position, np.broadcast_to(q[0], q.shape), tr), 30)
    assert jaxik.moving_root(s, frozen).bone == 0


def test_root_override_and_its_errors(walker):
    sk, m = walker
    s, mo = wrap(sk, m)
    assert jaxik.moving_root(s, mo, "joint_Root").bone == 0
    spine = sk.children(0)[0]
    with pytest.raises(ValueError, match=rf"{sk.names[0]!r} above it moves"):
        jaxik.moving_root(s, mo, sk.names[spine])
    with pytest.raises(ValueError, match="no bone named 'Hipz'"):
        jaxik.moving_root(s, mo, "Hipz")
    with pytest.raises(ValueError, match="'joint_Root' is static above the moving root"):
        edit(s, mo, [Pin("joint_Root", (0, 10))])


def test_reduce_then_restore_gives_the_clip_back_bit_for_bit(walker):
    sk, m = walker
    for name, (s, mo, _) in variants(sk, m).items():
        frame = jaxik.moving_root(s, mo)
        reduced = frame.reduce(mo)
        back = frame.restore(reduced, mo, reduced)
        for a, b in (
            (back.pose.rotations, mo.pose.rotations),
            (back.pose.root_position, mo.pose.root_position),
            (back.pose.translations, mo.pose.translations),
        ):
            assert np.array_equal(np.asarray(a), np.asarray(b)), name
        # the reduced clip's world motion is the wrapped clip's, bone for bone
        w = world(frame.skeleton, reduced)
        w_full = world(s, mo)[:, list(frame.bones)]
        assert np.abs(w - w_full).max() < 1e-9 * np.ptp(w_full)
    # at the origin the reduced clip is the unwrapped clip (through a file like it), number
    # for number
    s, mo, _ = variants(sk, m)["origin, six channels in a file"]
    reduced = jaxik.moving_root(s, mo).reduce(mo)
    _, plain = parse_bvh_string(format_bvh_string(sk, m, decimals=9))
    assert np.array_equal(np.asarray(reduced.pose.rotations), np.asarray(plain.pose.rotations))
    assert np.array_equal(
        np.asarray(reduced.pose.root_position), np.asarray(plain.pose.root_position)
    )
    assert reduced.pose.translations is None


# -- the edit ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def edits(walker):
    """One reach with planted feet on the walker and on each of its wrapped variants."""
    sk, m = walker
    before = world(sk, m)
    # beyond the arm's reach (upper arm plus forearm) from the shoulder, forward and up: the
    # pelvis must move for it
    arm = sk.index("RightArm")
    reach = 0.28 + 0.25
    aim = np.array([-0.3, 0.5, 0.8]) / np.linalg.norm([-0.3, 0.5, 0.8])
    target = tuple(before[45, arm] + (reach + 0.06) * aim)

    def run(s, mo):
        pins = detect_contacts(s, mo)
        return pins, edit(s, mo, [Reach("RightHand", 45, target), *pins])

    out = {"plain": (sk, m, 0, *run(sk, m))}
    for name, (s, mo, k) in variants(sk, m).items():
        out[name] = (s, mo, k, *run(s, mo))
    return out


def test_wrapped_edits_equal_the_plain_one(edits):
    sk, m, _, pins0, r0 = edits["plain"]
    after0 = world(sk, r0.motion)
    height = r0.report.height
    for name, (s, mo, k, pins, r) in edits.items():
        if name == "plain":
            continue
        assert [(p.bone, p.frames) for p in pins] == [(p.bone, p.frames) for p in pins0], name
        after = world(s, r.motion)[:, k:]
        assert np.abs(after - after0).max() <= 1e-6 * height, name
        # the static bones never change, bit for bit
        q, q_in = np.asarray(r.motion.pose.rotations), np.asarray(mo.pose.rotations)
        assert np.array_equal(q[:, :k], q_in[:, :k]), name
        assert np.array_equal(
            np.asarray(r.motion.pose.root_position), np.asarray(mo.pose.root_position)
        )
        a, b = r.report, r0.report
        assert a.converged and b.converged
        assert a.unchanged_frames == b.unchanged_frames and a.windows == b.windows, name
        for field in ("root_shift", "root_accel", "root_accel_original", "height"):
            assert abs(getattr(a, field) - getattr(b, field)) <= 1e-6 * height, (name, field)
        assert a.up == b.up
        assert a.root.startswith(f"{sk.names[0]} (") and "static" in a.root
        assert f"root {a.root}:" in a.summary()


def test_the_edit_moves_the_pelvis_not_the_static_bone(edits):
    """The report's root figures are the pelvis's: the edit shifts it (as on the plain clip),
    while the static bone's channels stay at their values."""
    _, _, _, _, r0 = edits["plain"]
    assert r0.report.root_shift > 0
    s, mo, k, _, r = edits["turned and moved chain of two"]
    moved = np.abs(np.asarray(r.motion.pose.translations)[:, k] - mo.pose.translations[:, k])
    assert moved.max() > 0


def test_the_wrapped_layer_reproduces_the_edit(edits, tmp_path):
    for name in ("origin, six channels in a file", "turned and moved chain of two"):
        s, mo, k, _, r = edits[name]
        assert r.layer.root_bone == s.names[k]
        jaxik.save_layer(r.layer, tmp_path / "layer.json")
        layer = jaxik.load_layer(tmp_path / "layer.json")
        assert layer.root_bone == s.names[k]
        again = layer.apply(mo, s)
        height = r.report.height
        assert np.abs(world(s, again) - world(s, r.motion)).max() <= 1e-6 * height, name
        q = np.asarray(again.pose.rotations)
        assert np.array_equal(q[:, :k], np.asarray(mo.pose.rotations)[:, :k])


def test_up_axis_and_floor_ignore_a_static_bone_far_from_the_body(walker):
    """An armature at the origin, 40 m from where the walker walks: the floor and height are
    the body's, and a Z-up armature (not compensated) turns the up axis with it."""
    sk, m = walker
    up0 = jaxik.estimate_up(sk, m)
    far = np.asarray(m.pose.root_position) + [4000.0, 0.0, 0.0]
    moved = jaxik.Motion(jaxik.Pose(far, m.pose.rotations, m.pose.translations), m.fps)
    s, mo = wrap(sk, moved, pos=np.zeros(3))
    up = jaxik.estimate_up(s, mo)
    assert (up.axis, up.source) == (up0.axis, up0.source)
    assert abs(up.height - up0.height) <= 1e-9 * up0.height
    assert abs(up.floor - up0.floor) <= 1e-9 * up0.height
    # the static bone turns the whole clip Z-up: the clip is Z-up, its height unchanged
    s, mo = wrap(sk, m)
    q = np.array(mo.pose.rotations)
    q[:, 0] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]
    zup = jaxik.Motion(jaxik.Pose(mo.pose.root_position, q, mo.pose.translations), m.fps)
    up = jaxik.estimate_up(s, zup)
    assert up.axis == 2 and abs(up.height - up0.height) <= 1e-6 * up0.height


def test_pictures_draw_no_bone_from_the_static_origin(walker):
    """The picture of a wrapped clip, set 40 m from the origin, has the plain clip's segments
    and view: no line from the origin to the pelvis, the floor under the feet."""
    pytest.importorskip("matplotlib")
    from matplotlib.collections import LineCollection

    import jaxik.viz as viz

    sk, m = walker
    far = np.asarray(m.pose.root_position) + [0.0, 0.0, 4000.0]
    moved = jaxik.Motion(jaxik.Pose(far, m.pose.rotations, m.pose.translations), m.fps)
    s, mo = wrap(sk, moved)

    def drawn(skeleton, motion):
        fig = viz.plot_skeleton(skeleton, motion, frames=[0, 40])
        ax = fig.axes[0]
        segs = [c for c in ax.collections if isinstance(c, LineCollection)]
        lims = np.array([ax.get_xlim(), ax.get_ylim(), ax.get_zlim()])
        out = [np.asarray(c._segments3d, np.float64) for c in segs], lims
        import matplotlib.pyplot as plt

        plt.close(fig)
        return out

    (a, lim_a), (b, lim_b) = drawn(sk, moved), drawn(s, mo)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.shape == y.shape and np.abs(x - y).max() < 1e-6
    assert np.abs(lim_a - lim_b).max() < 1e-6


# -- batch cleanup and batch ik on shared clips ---------------------------------------------


@pytest.fixture(scope="module")
def walk():
    sk, m = jaxik.load_bvh(shared_file("bvh", "cmu_cgspeed_walk_crlf.bvh"))
    return sk, m


def test_cleanup_of_a_wrapped_walk_equals_the_plain_one(walk, tmp_path):
    # internal: the streamed path itself, against the whole clip
    from jaxik.batch._stream import cleanup_stream
    from jaxik.io import iter_bvh

    sk, m = walk
    r0 = cleanup_clip(sk, m)
    after0 = world(sk, r0.motion)
    height = r0.height
    # at the origin the results are the plain clip's (to 1e-6 of height); turned and 40 units
    # away, the leg solve's float32 FK of the wrapped rig rounds at that distance (2e-6 of its
    # coordinates), so to a few float32 steps
    for place, rot, tol in ((None, None, 1e-6), (PLACE, TURN, 2e-5)):
        s, mo = wrap(sk, m, ("joint_Root",), rot, place)
        path = tmp_path / "wrapped.bvh"
        jaxik.save_bvh(path, s, mo, decimals=9)
        s, mo = jaxik.load_bvh(path)
        r = cleanup_clip(s, mo)
        assert r.converged and r0.converged
        assert len(r.contacts) == len(r0.contacts)
        assert np.abs(r.before - r0.before).max() <= tol * height
        assert np.abs(r.after - r0.after).max() <= tol * height
        assert np.abs(world(s, r.motion)[:, 1:] - after0).max() <= tol * height
        q, q_in = np.asarray(r.motion.pose.rotations), np.asarray(mo.pose.rotations)
        assert np.array_equal(q[:, 0], q_in[:, 0])
        assert np.array_equal(
            np.asarray(r.motion.pose.root_position), np.asarray(mo.pose.root_position)
        )
        # the leg solve lowered the pelvis where a leg could not reach, as on the plain clip
        dropped = np.any(np.asarray(r0.motion.pose.root_position) != m.pose.root_position, -1)
        tr = np.asarray(r.motion.pose.translations)[:, 1]
        assert dropped.any() and np.array_equal(
            dropped, np.any(tr != mo.pose.translations[:, 1], -1)
        )
        # streamed, the same bytes as the whole clip's
        out = tmp_path / "streamed.bvh"
        cleanup_stream(iter_bvh(path, 97), out)
        whole = tmp_path / "whole.bvh"
        jaxik.save_bvh(whole, s, r.motion, source=path)
        assert out.read_bytes() == whole.read_bytes()


def test_batch_ik_onto_a_wrapped_rig_moves_the_pelvis(walk):
    """Trajectories of every joint (the static bone's included, fixed at the origin) fitted
    onto the wrapped rig: the fit is the plain rig's, and the static bone stays at rest."""
    sk, m = walk
    m = m[0:60]
    s, mo = through_bvh(*wrap(sk, m))
    w0, w = world(sk, m), world(s, mo)
    joints = [i for i in range(sk.num_bones) if not sk.end_sites[i]]
    joints2 = [i for i in range(s.num_bones) if not s.end_sites[i]]
    t0 = Trajectories(tuple(sk.names[i] for i in joints), w0[:, joints], m.fps)
    t = Trajectories(tuple(s.names[i] for i in joints2), w[:, joints2], m.fps)
    r0, r = fit_clip(sk, t0), fit_clip(s, t)
    size = np.ptp(sk.rest_world_positions(), axis=0).max()
    assert np.nanmax(r.residuals) <= 1e-4 * size
    assert abs(np.nanmax(r.residuals) - np.nanmax(r0.residuals)) <= 1e-6 * size
    assert "joint_Root" in r.ignored
    assert np.abs(world(s, r.motion)[:, 1:] - world(sk, r0.motion)).max() <= 1e-6 * size
    assert np.array_equal(np.asarray(r.motion.pose.root_position), np.zeros((60, 3)))
    assert np.array_equal(
        np.asarray(r.motion.pose.rotations)[:, 0], np.tile([1.0, 0, 0, 0], (60, 1))
    )


def test_info_names_the_moving_root(walker, tmp_path, capsys):
    sk, m = walker
    s, mo = wrap(sk, m, ("Armature", "Reference"))
    path = tmp_path / "wrapped.bvh"
    jaxik.save_bvh(path, s, mo)
    assert jaxik.cli.main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"root:            {sk.names[0]} (Armature, Reference above it are static)" in out
