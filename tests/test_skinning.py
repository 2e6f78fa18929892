"""LBS and DQS against independent numpy implementations, rigidity, batching, gradients."""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import random_quaternions
from jaxik import quat
from jaxik.fk import Transforms
from jaxik.mesh import (
    Mesh,
    capsules,
    normalize_weights,
    rest_pose,
    rest_world_transforms,
)
from jaxik.pose import Motion, Pose
from jaxik.skeleton import Skeleton
from jaxik.skinning import dual_quaternion, linear_blend, plan_blocks, skin

# ----------------------------------------------------------------------------------------------
# independent references (scipy rotations, 4x4 matrices, explicit loops over influences)


def np_world(skeleton: Skeleton, root: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """World matrices (frames, bones, 4, 4) for root (frames, 3) and rotations (frames, B, 4)."""
    off = np.asarray(skeleton.offsets, dtype=np.float64)
    f, nb = rot.shape[:2]
    out = np.zeros((f, nb, 4, 4))
    for i, p in enumerate(skeleton.parents):
        local = np.zeros((f, 4, 4))
        local[:, :3, :3] = Rotation.from_quat(rot[:, i][:, [1, 2, 3, 0]]).as_matrix()
        local[:, :3, 3] = root if p < 0 else off[i]
        local[:, 3, 3] = 1.0
        out[:, i] = local if p < 0 else out[:, p] @ local
    return out


def np_lbs(mesh: Mesh, world: np.ndarray) -> np.ndarray:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    infl, w = np.asarray(mesh.influences), np.asarray(mesh.weights, dtype=np.float64)
    mats = world[:, list(mesh.bones)] @ np.asarray(mesh.inverse_bind, dtype=np.float64)
    out = np.zeros((world.shape[0], len(v), 3))
    for k in range(infl.shape[1]):
        m = mats[:, infl[:, k]]  # (F, V, 4, 4)
        out += w[None, :, k, None] * (np.einsum("fvij,vj->fvi", m[..., :3, :3], v) + m[..., :3, 3])
    return out


def _dq(m: np.ndarray):
    """Unit dual quaternion (real, dual), both xyzw, of a rigid 4x4 matrix."""
    r = Rotation.from_matrix(m[:3, :3]).as_quat()  # xyzw
    t = np.array([*m[:3, 3], 0.0])

    def mul(a, b):  # xyzw Hamilton product
        ax, ay, az, aw = a
        bx, by, bz, bw = b
        return np.array(
            [
                aw * bx + ax * bw + ay * bz - az * by,
                aw * by - ax * bz + ay * bw + az * bx,
                aw * bz + ax * by - ay * bx + az * bw,
                aw * bw - ax * bx - ay * by - az * bz,
            ]
        )

    return r, 0.5 * mul(t, r)


def np_dqs(mesh: Mesh, world: np.ndarray) -> np.ndarray:
    """Kavan's DQS, one vertex at a time, hemisphere of the heaviest influence."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    infl, w = np.asarray(mesh.influences), np.asarray(mesh.weights, dtype=np.float64)
    mats = world[:, list(mesh.bones)] @ np.asarray(mesh.inverse_bind, dtype=np.float64)
    out = np.zeros((world.shape[0], len(v), 3))
    for f in range(world.shape[0]):
        dqs = [_dq(m) for m in mats[f]]
        for i in range(len(v)):
            piv = dqs[infl[i, np.argmax(w[i])]][0]
            b0, be = np.zeros(4), np.zeros(4)
            for k in range(infl.shape[1]):
                r, d = dqs[infl[i, k]]
                s = -1.0 if np.dot(r, piv) < 0 else 1.0
                b0 += w[i, k] * s * r
                be += w[i, k] * s * d
            n = np.linalg.norm(b0)
            b0, be = b0 / n, be / n
            # translation 2 * dual * conj(real), rotation from the real part
            x0, y0, z0, w0 = b0
            xe, ye, ze, we = be
            t = 2 * np.array(
                [
                    -we * x0 + xe * w0 - ye * z0 + ze * y0,
                    -we * y0 + xe * z0 + ye * w0 - ze * x0,
                    -we * z0 - xe * y0 + ye * x0 + ze * w0,
                ]
            )
            out[f, i] = Rotation.from_quat(b0).apply(v[i].copy()) + t
    return out


# ----------------------------------------------------------------------------------------------
# fixtures: a small glTF-like rig (non-identity rest rotations) and a random 4-influence mesh


@pytest.fixture(scope="module")
def rig():
    rng = np.random.default_rng(1)
    parents = [-1, 0, 1, 2, 1, 4, 1, 6, 0, 8]
    nb = len(parents)
    offsets = rng.normal(size=(nb, 3))
    offsets[0] = (0.1, 0.9, -0.2)
    rest = random_quaternions(rng, nb)
    sk = Skeleton([f"b{i}" for i in range(nb)], parents, offsets, rest)
    world = rest_world_transforms(sk)
    nv, k = 60, 4
    bones = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9)
    infl = np.stack([rng.choice(nb, size=k, replace=False) for _ in range(nv)])
    w = rng.random((nv, k)) ** 2
    w[:10, 1:] = 0.0  # rigid vertices
    w /= w.sum(axis=1, keepdims=True)
    verts = world[infl[:, 0], :3, 3] + 0.3 * rng.normal(size=(nv, 3))
    faces = rng.integers(0, nv, size=(40, 3))
    mesh = Mesh(verts, faces, infl, w, bones, np.linalg.inv(world), name="random")
    frames = 5
    rot = random_quaternions(rng, frames * nb).reshape(frames, nb, 4)
    root = rng.normal(size=(frames, 3))
    return sk, mesh, Pose(root, rot)


@pytest.fixture(scope="module")
def reference_world(rig):
    sk, _, pose = rig
    return np_world(sk, np.asarray(pose.root_position), np.asarray(pose.rotations))


def _with_layout(mesh, layout):
    """The rig's mesh with a block plan (8-vertex blocks of 6 bones, so padded, partly full
    blocks) when `layout` is "blocks"; the random influences make the automatic plan none."""
    return mesh.with_blocks(8, 6) if layout == "blocks" else mesh


@pytest.mark.parametrize("layout", ["blocks", "dense", "gather"])
def test_lbs_matches_numpy(rig, reference_world, layout):
    sk, mesh, pose = rig
    mesh = _with_layout(mesh, layout)
    got = np.asarray(skin(sk, mesh, pose, layout=layout))
    np.testing.assert_allclose(got, np_lbs(mesh, reference_world), atol=1e-12)


def test_dqs_matches_numpy(rig, reference_world):
    sk, mesh, pose = rig
    got = np.asarray(skin(sk, mesh, pose, method="dqs"))
    np.testing.assert_allclose(got, np_dqs(mesh, reference_world), atol=1e-12)


@pytest.mark.parametrize("method", ["lbs", "dqs"])
def test_rigid_vertices_move_rigidly(rig, reference_world, method):
    sk, mesh, pose = rig
    got = np.asarray(skin(sk, mesh, pose, method=method))[:, :10]
    infl = np.asarray(mesh.influences)[:10, 0]
    mats = reference_world[:, infl] @ np.asarray(mesh.inverse_bind)[infl]
    v = np.asarray(mesh.vertices)[:10]
    expected = np.einsum("fvij,vj->fvi", mats[..., :3, :3], v) + mats[..., :3, 3]
    np.testing.assert_allclose(got, expected, atol=1e-12)
    # and distances between rigid vertices of one bone are preserved
    same = np.flatnonzero(infl == infl[0])
    if len(same) > 1:
        d0 = np.linalg.norm(v[same[0]] - v[same[1]])
        np.testing.assert_allclose(
            np.linalg.norm(got[:, same[0]] - got[:, same[1]], axis=-1), d0, atol=1e-12
        )


@pytest.mark.parametrize("method", ["lbs", "dqs"])
def test_bind_pose_is_identity(rig, method):
    sk, mesh, _ = rig
    got = np.asarray(skin(sk, mesh, rest_pose(sk), method=method))
    np.testing.assert_allclose(got, np.asarray(mesh.vertices), atol=1e-12)


def test_dqs_differs_from_lbs_where_it_should(rig):
    """A blended vertex: DQS keeps the volume LBS loses (not identical, same order)."""
    sk, mesh, pose = rig
    a = np.asarray(skin(sk, mesh, pose))
    b = np.asarray(skin(sk, mesh, pose, method="dqs"))
    assert np.abs(a[:, 10:] - b[:, 10:]).max() > 1e-3


def test_motion_batch_and_chunks(rig):
    sk, mesh, pose = rig
    motion = Motion(pose, 30.0)
    full = np.asarray(skin(sk, mesh, motion))
    chunked = np.asarray(skin(sk, mesh, motion, batch_size=2))
    np.testing.assert_allclose(chunked, full, atol=1e-13)
    per = np.stack([np.asarray(skin(sk, mesh, pose[i])) for i in range(2)])
    np.testing.assert_allclose(full[:2], per, atol=1e-13)
    vm = jax.vmap(lambda p: skin(sk, mesh, p))(pose)
    np.testing.assert_allclose(np.asarray(vm), full, atol=1e-13)


@pytest.mark.parametrize(
    "method, layout", [("lbs", "blocks"), ("lbs", "dense"), ("lbs", "gather"), ("dqs", None)]
)
def test_long_clips_go_in_chunks(rig, method, layout):
    """More frames than CHUNK_FRAMES (a padded last chunk of 6): the same as the reference."""
    from jaxik.skinning import CHUNK_FRAMES

    sk, mesh, _ = rig
    mesh = _with_layout(mesh, layout)
    rng = np.random.default_rng(5)
    frames = CHUNK_FRAMES + 6
    rot = random_quaternions(rng, frames * sk.num_bones).reshape(frames, sk.num_bones, 4)
    root = rng.normal(size=(frames, 3))
    got = np.asarray(skin(sk, mesh, Pose(root, rot), method=method, layout=layout))
    world = np_world(sk, root, rot)
    ref = np_lbs(mesh, world) if method == "lbs" else np_dqs(mesh, world)
    np.testing.assert_allclose(got, ref, atol=1e-12)


@pytest.mark.parametrize("method", ["lbs", "dqs"])
def test_normals_are_unit_and_rotate_rigidly(rig, reference_world, method):
    sk, mesh, pose = rig
    _, n = skin(sk, mesh, pose, method=method, normals=True)
    n = np.asarray(n)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-12)
    infl = np.asarray(mesh.influences)[:10, 0]
    mats = reference_world[:, infl] @ np.asarray(mesh.inverse_bind)[infl]
    expected = np.einsum("fvij,vj->fvi", mats[..., :3, :3], np.asarray(mesh.normals)[:10])
    np.testing.assert_allclose(n[:, :10], expected, atol=1e-12)


def test_float32(rig):
    sk, mesh, pose = rig
    sk32 = Skeleton(
        sk.names,
        sk.parents,
        np.asarray(sk.offsets, np.float32),
        np.asarray(sk.rest_rotations, np.float32),
    )
    out = skin(sk32, mesh.astype(jnp.float32), pose.astype(jnp.float32))
    assert out.dtype == jnp.float32
    ref = np.asarray(skin(sk, mesh, pose))
    np.testing.assert_allclose(np.asarray(out), ref, atol=1e-4 * np.abs(ref).max())


# ----------------------------------------------------------------------------------------------
# the blocked layout: plans, several parts, stale plans, buffers written in place


def _check_plan(mesh: Mesh, plan):
    """Independent check of a plan: each part's vertices each sit in exactly one live slot of
    that part, every block holds its vertices' bones and respects size and cap."""
    infl = np.asarray(mesh.influences)
    vertex, live = np.asarray(plan.vertex), np.asarray(plan.live)
    bones, slot, start = np.asarray(plan.bones), np.asarray(plan.slot), np.asarray(plan.start)
    nv = mesh.num_vertices
    covered = np.zeros(nv, bool)
    for p in range(plan.num_parts):
        part = np.arange(start[p], start[p] + plan.part_size)
        covered[part] = True
        flat_v, flat_live = vertex[p].reshape(-1), live[p].reshape(-1)
        assert sorted(flat_v[flat_live]) == list(part)
        np.testing.assert_array_equal(flat_v[slot[p]], part)
        assert flat_live[slot[p]].all()
        for b in range(plan.num_blocks):
            used = set(infl[vertex[p, b][live[p, b]]].ravel())
            held = set(bones[p, b][bones[p, b] >= 0])
            assert used <= held and len(held) <= plan.cap
    assert covered.all() and start[-1] + plan.part_size == nv


@pytest.fixture(scope="module")
def limb_mesh():
    """40 bones; each vertex uses 4 bones among 6 of consecutive index (like a body's limbs),
    in a shuffled vertex order: blocks pay, and the automatic plan must find them. A shallow
    tree (3 children per bone) keeps FK's compile short."""
    rng = np.random.default_rng(11)
    nb, nv = 40, 700
    parents = [-1] + [(i - 1) // 3 for i in range(1, nb)]
    sk = Skeleton([f"b{i}" for i in range(nb)], parents, 0.1 * rng.normal(size=(nb, 3)))
    world = rest_world_transforms(sk)
    base = rng.integers(0, nb - 6, nv)
    infl = np.stack([b + rng.choice(6, size=4, replace=False) for b in base])
    w = rng.random((nv, 4)) + 0.05
    w /= w.sum(axis=1, keepdims=True)
    verts = world[infl[:, 0], :3, 3] + 0.05 * rng.normal(size=(nv, 3))
    faces = rng.integers(0, nv, size=(100, 3))
    mesh = Mesh(verts, faces, infl, w, tuple(range(nb)), np.linalg.inv(world), name="limbs")
    rot = random_quaternions(rng, 21 * nb).reshape(21, nb, 4)
    return sk, mesh, Pose(rng.normal(size=(21, 3)), rot)


def test_automatic_plan_is_valid_and_cheaper_than_dense(limb_mesh):
    _, mesh, _ = limb_mesh
    plan = mesh.blocks
    assert plan is not None
    _check_plan(mesh, plan)
    dense_work = mesh.num_vertices * len(mesh.bones)
    assert plan.num_parts * plan.num_blocks * plan.size * plan.cap < 0.5 * dense_work
    # random influences over all bones: no plan pays, so Mesh keeps dense LBS
    rng = np.random.default_rng(2)
    spread = np.stack([rng.choice(40, size=4, replace=False) for _ in range(700)])
    assert plan_blocks(spread, None, 40) is None


@pytest.mark.parametrize("part_size", [None, 128, 250])
def test_blocks_in_parts_match_numpy_with_normals(limb_mesh, part_size):
    """Parts of 128 (the last one overlapping) and 250 vertices, 21 frames (a chunk of 16 and
    an overlapping last chunk): vertices and unit normals equal the dense layout's, and the
    vertices an explicit numpy LBS."""
    sk, mesh, pose = limb_mesh
    m = mesh.with_blocks(64, 8, part_size) if part_size else mesh
    _check_plan(m, m.blocks)
    v, n = skin(sk, m, pose, normals=True, layout="blocks")
    vd, nd = skin(sk, m, pose, normals=True, layout="dense")
    world = np_world(sk, np.asarray(pose.root_position), np.asarray(pose.rotations))
    np.testing.assert_allclose(np.asarray(v), np_lbs(m, world), atol=1e-12)
    np.testing.assert_allclose(np.asarray(n), np.asarray(nd), atol=1e-12)
    np.testing.assert_allclose(np.asarray(v), np.asarray(vd), atol=1e-12)


def test_a_stale_plan_raises(limb_mesh):
    """Influences replaced after planning (eqx.tree_at skips the constructor): the blocked
    layout refuses to skin with a message that says what to do, instead of a wrong mesh."""
    sk, mesh, pose = limb_mesh
    infl = np.asarray(mesh.influences)
    stale = eqx.tree_at(lambda m: m.influences, mesh, jnp.asarray(infl[::-1].copy()))
    with pytest.raises(RuntimeError, match="block plan .* made for other influences"):
        jax.block_until_ready(skin(sk, stale, pose[:2]))
    with pytest.raises(ValueError, match="has no block plan"):
        skin(sk, eqx.tree_at(lambda m: m.blocks, mesh, None), pose[:2], layout="blocks")
    # vertices added after planning would be left unskinned: refused before tracing
    grown = eqx.tree_at(
        lambda m: (m.vertices, m.normals, m.influences, m.weights),
        mesh,
        tuple(
            jnp.concatenate([a, a[:5]])
            for a in (mesh.vertices, mesh.normals, mesh.influences, mesh.weights)
        ),
    )
    with pytest.raises(ValueError, match="has 705 vertices but its block plan"):
        skin(sk, grown, pose[:2])


@pytest.mark.parametrize("layout", ["blocks", "dense", "gather"])
def test_out_buffer_is_donated_and_written(limb_mesh, layout):
    sk, mesh, pose = limb_mesh
    want = np.asarray(skin(sk, mesh, pose, layout=layout))
    buf = jnp.full((21, mesh.num_vertices, 3), np.nan)
    got = skin(sk, mesh, pose, layout=layout, out=buf)
    assert buf.is_deleted()
    np.testing.assert_array_equal(np.asarray(got), want)
    # FK + skinning 8 frames at a time into a buffer, with normals
    bufs = (jnp.zeros_like(got), jnp.zeros_like(got))
    v, n = skin(sk, mesh, pose, layout=layout, normals=True, batch_size=8, out=bufs)
    np.testing.assert_allclose(np.asarray(v), want, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(n), axis=-1), 1.0, atol=1e-12)
    # a short clip (one chunk) is written into the donated buffer as well
    short = jnp.zeros((3, mesh.num_vertices, 3))
    np.testing.assert_array_equal(
        np.asarray(skin(sk, mesh, pose[:3], layout=layout, out=short)), want[:3]
    )
    assert short.is_deleted()
    with pytest.raises(ValueError, match=r"out buffer must be \(21, 700, 3\) float64"):
        skin(sk, mesh, pose, layout=layout, out=jnp.zeros((20, 700, 3)))
    with pytest.raises(ValueError, match="must be a pair"):
        skin(sk, mesh, pose, layout=layout, normals=True, out=jnp.zeros((21, 700, 3)))
    with pytest.raises(ValueError, match="must be one buffer"):
        skin(sk, mesh, pose, layout=layout, out=(jnp.zeros((21, 700, 3)),))


# ----------------------------------------------------------------------------------------------
# gradients against central finite differences


def _check_gradient(loss, params, rng, also_at=None):
    """Finite gradients (also at `also_at`), directional derivatives equal central differences."""
    # one compiled function gives the gradients and, for the differences, the loss values
    value_and_grad = jax.jit(jax.value_and_grad(loss))

    def f(p):
        return value_and_grad(p)[0]

    if also_at is not None:
        assert all(np.all(np.isfinite(np.asarray(g))) for g in value_and_grad(also_at)[1])
    grads = value_and_grad(params)[1]
    for i, g in enumerate(grads):
        assert np.all(np.isfinite(np.asarray(g))), i
        d = jnp.asarray(rng.normal(size=g.shape))

        def shifted(sign, i=i, d=d, h=1e-6):
            p = list(params)
            p[i] = p[i] + sign * h * d
            return f(tuple(p))

        fd = (shifted(1.0) - shifted(-1.0)) / 2e-6
        np.testing.assert_allclose(float(jnp.sum(g * d)), float(fd), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "method, layout", [("lbs", "blocks"), ("lbs", "dense"), ("lbs", "gather"), ("dqs", None)]
)
def test_blend_gradients_match_finite_differences(rig, method, layout):
    """d loss / d (world rotations, world positions, vertices, weights), without FK."""
    _, mesh, pose = rig
    mesh = _with_layout(mesh, layout)
    rng = np.random.default_rng(7)
    q0 = pose.rotations[:2]
    target = jnp.asarray(rng.normal(size=(2, mesh.num_vertices, 3)))

    def loss(params):
        v, pos, verts, weights = params
        tr = Transforms(quat.multiply(q0, quat.exp(v)), pos)
        m = eqx.tree_at(lambda x: (x.vertices, x.weights), mesh, (verts, weights))
        if method == "lbs":
            out = linear_blend(m, tr, layout=layout)
        else:
            out = dual_quaternion(m, tr)
        return jnp.sum((out - target) ** 2)

    zero = jnp.zeros((2, q0.shape[1], 3))
    params = (zero, jnp.asarray(rng.normal(size=(2, q0.shape[1], 3))), mesh.vertices, mesh.weights)
    # at v = 0 (the identity displacement) the gradient is finite as well
    moved = (0.3 * jnp.asarray(rng.normal(size=zero.shape)), *params[1:])
    _check_gradient(loss, moved, rng, also_at=params)


def test_skin_gradient_through_fk(rig):
    """d loss / d (local rotations, root, bone offsets) through fk and LBS."""
    sk, mesh, pose = rig
    rng = np.random.default_rng(8)
    q0 = pose.rotations[:2]
    target = jnp.asarray(rng.normal(size=(2, mesh.num_vertices, 3)))

    def loss(params):
        v, root, offsets = params
        s = Skeleton(sk.names, sk.parents, offsets, sk.rest_rotations)
        out = skin(s, mesh, Pose(root, quat.multiply(q0, quat.exp(v))))
        return jnp.sum((out - target) ** 2)

    params = (
        0.3 * jnp.asarray(rng.normal(size=(2, sk.num_bones, 3))),
        pose.root_position[:2],
        sk.offsets,
    )
    _check_gradient(loss, params, rng)


# ----------------------------------------------------------------------------------------------
# weights and the capsule body


def test_normalize_weights_warns_and_fixes():
    w = np.array([[0.5, 0.5], [0.2, 0.3], [0.0, 0.0]])
    with pytest.warns(UserWarning, match=r"2 of 3 vertices .* \(1 all zero"):
        out = normalize_weights(w, "m")
    np.testing.assert_allclose(out, [[0.5, 0.5], [0.4, 0.6], [1.0, 0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        same = normalize_weights(w[:1], "m")
    assert same is not None and np.array_equal(same, w[:1])


def test_capsules_wrap_the_bones():
    from jaxik.examples import default_skeleton

    sk = default_skeleton()
    mesh = capsules(sk, radius=0.03)
    world = rest_world_transforms(sk)
    pos = world[:, :3, 3]
    v = np.asarray(mesh.vertices)
    bone = np.asarray(mesh.influences)[:, 0]
    assert mesh.num_influences == 1 and np.all(np.asarray(mesh.weights) == 1)
    # capsules come in child order, one per segment parent -> child of non-zero length, each
    # with 2 poles and 2 * rings rings of `sections` vertices; every vertex is 0.03 from its
    # segment and bound to the parent
    per = 2 + 8 * 2 * 2
    segments = [(p, c) for c, p in enumerate(sk.parents) if p >= 0]
    segments = [(p, c) for p, c in segments if np.linalg.norm(pos[c] - pos[p]) > 1e-9]
    assert len(v) == per * len(segments)
    for k, (p, c) in enumerate(segments):
        block = v[k * per : (k + 1) * per]
        assert np.all(bone[k * per : (k + 1) * per] == p)
        a, ab = pos[p], pos[c] - pos[p]
        t = np.clip(((block - a) @ ab) / (ab @ ab), 0, 1)
        d = np.linalg.norm(block - (a + t[:, None] * ab), axis=-1)
        np.testing.assert_allclose(d, 0.03, atol=1e-12)
    # outward faces: the face normal points away from the bone segment
    f = np.asarray(mesh.faces)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    nrm = np.asarray(mesh.normals)[f].mean(axis=1)
    assert np.all(np.sum(n * nrm, axis=-1) > 0)
    # in any pose the capsules follow their bones rigidly
    rng = np.random.default_rng(3)
    rot = random_quaternions(rng, 2 * sk.num_bones).reshape(2, sk.num_bones, 4)
    root = rng.normal(size=(2, 3))
    moved = np.asarray(skin(sk, mesh, Pose(root, rot)))
    w = np_world(sk, root, rot) @ np.linalg.inv(world)  # (frames, bones, 4, 4)
    wb = w[:, bone]
    expected = np.einsum("fvij,vj->fvi", wb[..., :3, :3], v) + wb[..., :3, 3]
    np.testing.assert_allclose(moved, expected, atol=1e-12)
