"""Level-parallel FK against the serial reference, an independent numpy matrix FK, and FD."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import random_quaternions
from jaxik.fk import clip_fk, fk, fk_matrices, fk_serial, frame_bucket
from jaxik.pose import Pose
from jaxik.skeleton import Skeleton
from realclips import numpy_fk


def random_tree(rng, n):
    """Random tree stored parents-before-children but not depth-sorted."""
    parents = [-1] + [int(rng.integers(0, i)) for i in range(1, n)]
    return Skeleton([f"b{i}" for i in range(n)], parents, rng.normal(size=(n, 3)))


def numpy_matrix_fk(parents, offsets, root, quats, translations=None):
    """Independent 4x4 homogeneous-matrix FK, bone by bone, with scipy rotations."""
    batch = quats.shape[:-2]
    q = quats.reshape(-1, len(parents), 4)
    r = root.reshape(-1, 3)
    t = None if translations is None else translations.reshape(-1, len(parents), 3)
    out = np.zeros((q.shape[0], len(parents), 4, 4))
    for f in range(q.shape[0]):
        for i, p in enumerate(parents):
            local = np.eye(4)
            local[:3, :3] = Rotation.from_quat(np.roll(q[f, i], -1)).as_matrix()
            if p < 0:
                local[:3, 3] = r[f]
                out[f, i] = local
            else:
                local[:3, 3] = offsets[i] if t is None else t[f, i]
                out[f, i] = out[f, p] @ local
    return out.reshape(*batch, len(parents), 4, 4)


@pytest.fixture(scope="module")
def tree():
    return random_tree(np.random.default_rng(3), 23)


@pytest.mark.parametrize("batch", [(), (7,), (2, 3)])
def test_fk_matches_numpy_matrices_and_serial(tree, batch):
    rng = np.random.default_rng(1)
    n = tree.num_bones
    q = random_quaternions(rng, int(np.prod(batch)) * n).reshape(*batch, n, 4)
    root = rng.normal(size=(*batch, 3))
    pose = Pose(root, q)
    ref = numpy_matrix_fk(tree.parents, np.asarray(tree.offsets), root, q)
    # jitted: eager, every op of the level compose compiles on its own (2 s per batch shape)
    out, matrices = jax.jit(lambda s, p: (fk(s, p), fk_matrices(s, p)))(tree, pose)
    assert out.positions.shape == (*batch, n, 3) and out.rotations.shape == (*batch, n, 4)
    np.testing.assert_allclose(out.positions, ref[..., :3, 3], atol=1e-10)
    np.testing.assert_allclose(matrices, ref, atol=1e-10)
    ser = fk_serial(tree, pose)
    np.testing.assert_allclose(out.positions, ser.positions, atol=1e-12)
    np.testing.assert_allclose(out.rotations, ser.rotations, atol=1e-12)


def test_fk_with_animated_translations(tree):
    rng = np.random.default_rng(2)
    n = tree.num_bones
    q = random_quaternions(rng, 4 * n).reshape(4, n, 4)
    root, tr = rng.normal(size=(4, 3)), rng.normal(size=(4, n, 3))
    ref = numpy_matrix_fk(tree.parents, None, root, q, tr)
    out = jax.jit(fk)(tree, Pose(root, q, tr))
    np.testing.assert_allclose(out.positions, ref[..., :3, 3], atol=1e-10)
    np.testing.assert_allclose(
        fk_serial(tree, Pose(root, q, tr)).positions, out.positions, atol=1e-12
    )


def test_clip_fk_pads_to_a_bucket_and_cuts_back(tree):
    """The clip's frames padded to their bucket, run on the skeleton named by index, and cut
    back: the matrices' positions and rotations of the clip itself, with animated
    translations; a rig that differs only in its names reads the same numbers."""
    rng = np.random.default_rng(4)
    n = tree.num_bones
    frames = 37
    assert frame_bucket(frames) == 40 and frame_bucket(40) == 40 and frame_bucket(3) == 8
    q = random_quaternions(rng, frames * n).reshape(frames, n, 4)
    root, tr = rng.normal(size=(frames, 3)), rng.normal(size=(frames, n, 3))
    ref = numpy_matrix_fk(tree.parents, None, root, q, tr)
    rot, pos = clip_fk(tree, Pose(root, q, tr))
    assert rot.shape == (frames, n, 4) and pos.shape == (frames, n, 3)
    np.testing.assert_allclose(pos, ref[..., :3, 3], atol=1e-10)
    mats = Rotation.from_quat(np.roll(rot.reshape(-1, 4), -1, axis=-1)).as_matrix()
    np.testing.assert_allclose(mats.reshape(frames, n, 3, 3), ref[..., :3, :3], atol=1e-10)
    renamed = Skeleton([f"other{i}" for i in range(n)], tree.parents, tree.offsets)
    none, again = clip_fk(renamed, Pose(root, q, tr), rotations=False)
    assert none is None and np.array_equal(again, pos)
    with pytest.raises(ValueError, match="at least one frame"):
        clip_fk(tree, Pose(root[:0], q[:0], tr[:0]))


def test_fk_float32_jit_vmap(tree):
    rng = np.random.default_rng(4)
    n = tree.num_bones
    q = random_quaternions(rng, 6 * n).reshape(6, n, 4).astype(np.float32)
    root = rng.normal(size=(6, 3)).astype(np.float32)
    sk32 = Skeleton(tree.names, tree.parents, np.asarray(tree.offsets, np.float32))
    out = jax.jit(fk)(sk32, Pose(root, q))
    assert out.positions.dtype == jnp.float32
    vm = jax.jit(jax.vmap(lambda r, qq: fk(sk32, Pose(r, qq)).positions))(root, q)
    np.testing.assert_allclose(vm, out.positions, atol=1e-5)
    ref = numpy_matrix_fk(tree.parents, np.asarray(tree.offsets), root, q.astype(np.float64))
    np.testing.assert_allclose(out.positions, ref[..., :3, 3], atol=1e-4)


def test_fk_rejects_wrong_bone_count(tree):
    with pytest.raises(ValueError, match="pose has 3 bones but the skeleton has 23"):
        fk(tree, Pose(np.zeros(3), np.tile([1.0, 0, 0, 0], (3, 1))))


def _fd(f, x, h=1e-6):
    g = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        g.flat[i] = (f(x + e) - f(x - e)) / (2 * h)
    return g


def _fd_loss(params, skeleton, base, root, target):
    from jaxik import quat

    n = skeleton.num_bones
    v, off = params[: 3 * n].reshape(n, 3), params[3 * n :].reshape(n, 3)
    skel = Skeleton(skeleton.names, skeleton.parents, off)
    pose = Pose(root, quat.multiply(base, quat.exp(v)))
    return jnp.sum((fk(skel, pose).positions - target) ** 2)


# one compilation for both cases (the data are arguments); the finite differences call it too
_fd_value_and_grad = jax.jit(jax.value_and_grad(_fd_loss))


@pytest.mark.parametrize("at_identity", [True, False])
def test_gradient_through_fk_matches_finite_differences(at_identity):
    from jaxik import quat

    rng = np.random.default_rng(5)
    sk = random_tree(rng, 9)
    base = quat.identity((9,)) if at_identity else random_quaternions(rng, 9)
    data = (sk, jnp.asarray(base), jnp.asarray(rng.normal(size=3)), rng.normal(size=(9, 3)))
    x0 = np.concatenate([np.zeros(27), np.asarray(sk.offsets).ravel()])
    g = np.asarray(_fd_value_and_grad(x0, *data)[1])
    assert np.all(np.isfinite(g)) and np.abs(g[:27]).max() > 1e-3
    fd = _fd(lambda x: float(_fd_value_and_grad(x, *data)[0]), x0)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# deep trees (tails, ropes): FK runs as a scan over levels past SCAN_DEPTH


def deep_tree(rng, depth: int, branches: int = 12) -> Skeleton:
    """A spine of `depth` bones with `branches` side bones hanging off random spine bones but
    the last (so `depth` levels, some wide, most one bone wide), not depth-sorted."""
    parents = [-1] + list(range(depth - 1))
    parents += [int(rng.integers(0, depth - 1)) for _ in range(branches)]
    return Skeleton(
        [f"b{i}" for i in range(len(parents))], parents, rng.normal(size=(len(parents), 3))
    )


@pytest.mark.parametrize("extra", [0, 1, 25])
def test_deep_trees_match_numpy_matrices(extra):
    """Both sides of SCAN_DEPTH (that many levels unrolled, one or 25 more as a scan):
    positions equal an independent matrix FK, with rest offsets and with animated translations,
    for a 2-D batch."""
    from jaxik.fk import SCAN_DEPTH

    depth = SCAN_DEPTH + extra
    rng = np.random.default_rng(depth)
    sk = deep_tree(rng, depth)
    assert len(sk.levels) == depth
    n = sk.num_bones
    q = random_quaternions(rng, 6 * n).reshape(2, 3, n, 4)
    root, tr = rng.normal(size=(2, 3, 3)), rng.normal(size=(2, 3, n, 3))
    empty = Pose(np.zeros((0, 3)), np.zeros((0, n, 4)))  # an empty clip
    # the three in one compiled function: 2.3 s where apart (and the empty clip eager) 4 s
    out, moved, empty = jax.jit(lambda s, *poses: tuple(fk(s, p) for p in poses))(
        sk, Pose(root, q), Pose(root, q, tr), empty
    )
    ref = numpy_matrix_fk(sk.parents, np.asarray(sk.offsets), root, q)
    np.testing.assert_allclose(out.positions, ref[..., :3, 3], atol=1e-9)
    np.testing.assert_allclose(fk_serial(sk, Pose(root, q)).rotations, out.rotations, atol=1e-12)
    ref = numpy_matrix_fk(sk.parents, None, root, q, tr)
    np.testing.assert_allclose(moved.positions, ref[..., :3, 3], atol=1e-9)
    assert empty.positions.shape == (0, n, 3) and empty.rotations.shape == (0, n, 4)


# ----------------------------------------------------------------------------------------------
# long clips: FK runs over chunks of a few thousand frames (a scan), padded where the frame
# count has no exact split; both sides must equal a bone-by-bone FK (numpy for values,
# fk_serial for derivatives). The tests make
# chunks small (the chunk rule's floor, 256 frames) so that clips of ~1,000 frames have several.


@pytest.fixture
def small_chunks(monkeypatch):
    import importlib

    module = importlib.import_module("jaxik.fk")  # `jaxik.fk` the attribute is the function
    monkeypatch.setattr(module, "CHUNK_BONE_FRAMES", 1)
    return 256


def _long_clip(rng, sk, frames):
    n = sk.num_bones
    q = rng.permutation(random_quaternions(rng, frames * n)).reshape(frames, n, 4)
    return q, rng.normal(size=(frames, 3)), rng.normal(size=(frames, n, 3))


@pytest.mark.parametrize("batch", [(4, 256), (1_009,)])  # an exact split; a prime, padded
def test_long_clip_matches_serial(tree, batch, small_chunks):
    rng = np.random.default_rng(7)
    n = tree.num_bones
    q, root, tr = _long_clip(rng, tree, int(np.prod(batch)))
    q, root, tr = q.reshape(*batch, n, 4), root.reshape(*batch, 3), tr.reshape(*batch, n, 3)
    sk32 = Skeleton(tree.names, tree.parents, np.asarray(tree.offsets, np.float32))
    poses = (Pose(root, q), Pose(root, q, tr))
    # the three in one compiled function (fewer compilations); the bone-by-bone reference in
    # numpy (fk_serial jitted compiles for seconds per shape)
    *outs, out32 = jax.jit(lambda s, s32, p32, *p: (*(fk(s, x) for x in p), fk(s32, p32)))(
        tree, sk32, Pose(root.astype(np.float32), q.astype(np.float32)), *poses
    )
    offsets = np.asarray(tree.offsets)
    for out, pose in zip(outs, poses, strict=True):
        ref_rot, ref_pos = numpy_fk(tree.parents, offsets, root, q, pose.translations)
        assert out.positions.shape == (*batch, n, 3)
        np.testing.assert_allclose(out.positions, ref_pos, atol=1e-11)
        np.testing.assert_allclose(out.rotations, ref_rot, atol=1e-12)
    assert out32.positions.dtype == jnp.float32
    ref = numpy_fk(tree.parents, offsets, root, q)[1]
    np.testing.assert_allclose(out32.positions, ref, atol=2e-4)


def test_chunk_sets_the_scan_and_leaves_the_values(tree):
    """`fk(..., chunk=k)`: any chunk (an exact split, a padded one, one chunk) gives the
    bone-by-bone FK's positions and rotations."""
    rng = np.random.default_rng(11)
    q, root, _ = _long_clip(rng, tree, 211)  # a prime: chunk 64 pads
    outs = jax.jit(lambda s, p: [fk(s, p, chunk=c) for c in (64, 211, 10**6)])(tree, Pose(root, q))
    ref_rot, ref_pos = numpy_fk(tree.parents, np.asarray(tree.offsets), root, q)
    for out in outs:
        np.testing.assert_allclose(out.positions, ref_pos, atol=1e-11)
        np.testing.assert_allclose(out.rotations, ref_rot, atol=1e-12)


def _long_loss(f, sk, target, weights):
    def loss(q, root, offsets):
        world = f(Skeleton(sk.names, sk.parents, offsets), Pose(root, q))
        return jnp.sum((world.positions - target) ** 2) + jnp.sum(world.rotations * weights)

    return loss


@pytest.mark.parametrize("deep", [False, True])
def test_long_clip_gradient_jvp_equal_serial_and_finite_differences(tree, deep, small_chunks):
    """d loss / d (rotations, root, offsets) over a long clip (padded chunks; for a deep tree
    the level scan) equals autodiff of the bone-by-bone fk_serial (an independent code path)
    in float64 and within float32 rounding in float32; a directional central difference
    agrees; forward mode (`jax.jvp`) equals fk_serial's."""
    from jaxik.fk import SCAN_DEPTH

    rng = np.random.default_rng(11)
    # 23 bones either way: fk_serial's references run op by op, and each op compiles on first
    # use (5 s for a clip's gradient); the second case reuses what the first compiled
    sk = deep_tree(rng, 20, branches=3) if deep else tree
    assert sk.num_bones == tree.num_bones and (len(sk.levels) > SCAN_DEPTH) == deep
    assert max(len(level) for level in sk.levels) > 1  # the scan pads narrow levels
    frames, n = 1_009, sk.num_bones
    q, root, _ = _long_clip(rng, sk, frames)
    target, weights = rng.normal(size=(frames, n, 3)), rng.normal(size=(frames, n, 4))
    args = (jnp.asarray(q), jnp.asarray(root), sk.offsets)
    loss = _long_loss(fk, sk, target, weights)
    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
    got = value_and_grad(*args)[1]
    # fk_serial runs op by op: under jit XLA fuses its bone chain and compiles for minutes
    want = jax.grad(_long_loss(fk_serial, sk, target, weights), argnums=(0, 1, 2))(*args)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-10, atol=1e-8)
    # a directional derivative by central differences, independent of autodiff (the loss
    # values come from the gradient's compiled function: one compilation less)
    v = tuple(rng.normal(size=np.shape(a)) for a in args)
    h = 1e-6
    up = (a + h * d for a, d in zip(args, v, strict=True))
    down = (a - h * d for a, d in zip(args, v, strict=True))
    fd = value_and_grad(*up)[0] - value_and_grad(*down)[0]
    ad = sum(float(jnp.sum(g * d)) for g, d in zip(got, v, strict=True))
    np.testing.assert_allclose(float(fd) / (2 * h), ad, rtol=1e-6)
    # float32: the same gradient within float32 rounding
    args32 = tuple(jnp.asarray(a, jnp.float32) for a in args)
    got32 = jax.jit(
        jax.grad(
            _long_loss(fk, sk, target.astype(np.float32), weights.astype(np.float32)),
            argnums=(0, 1, 2),
        )
    )(*args32)
    for g, w in zip(got32, want, strict=True):
        assert g.dtype == jnp.float32
        np.testing.assert_allclose(g, w, atol=2e-3 * float(jnp.abs(w).max()))

    # forward mode
    def pos(f):
        return lambda q, root, off: f(Skeleton(sk.names, sk.parents, off), Pose(root, q)).positions

    _, t_got = jax.jit(lambda *a: jax.jvp(pos(fk), a, v))(*args)
    _, t_want = jax.jvp(pos(fk_serial), args, v)
    np.testing.assert_allclose(t_got, t_want, rtol=1e-10, atol=1e-9)


def test_jacfwd_equals_jacrev_through_fk(tree):
    """Forward and reverse mode through `fk` agree (solvers and editing may use either)."""
    from jaxik import quat

    rng = np.random.default_rng(12)
    base = random_quaternions(rng, 3 * tree.num_bones).reshape(3, tree.num_bones, 4)
    root = rng.normal(size=(3, 3))

    def positions(v):
        pose = Pose(root, quat.multiply(base, quat.exp(v.reshape(3, -1, 3))))
        return fk(tree, pose).positions

    v0 = jnp.asarray(rng.normal(size=3 * tree.num_bones * 3) * 0.1)
    # jitted: eager, every op of both passes compiles on its own (9 s against 2 s)
    fwd, rev = jax.jit(jax.jacfwd(positions)), jax.jit(jax.jacrev(positions))
    np.testing.assert_allclose(fwd(v0), rev(v0), atol=1e-12)
