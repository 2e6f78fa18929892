"""Linear blend skinning and dual-quaternion skinning of a `Mesh` by a pose or a whole motion.

Skinning matrix of linked bone j: `M_j = T_world_bone[bones[j]] @ inverse_bind[j]` (identity at
the bind pose). LBS: `v' = sum_k w_k M_{i_k} v`. DQS (Kavan et al. 2008): the rigid parts of
the `M_j` as unit dual quaternions, blended on the hemisphere of each vertex's heaviest
influence, normalised, applied; a vertex bound to one bone moves exactly rigidly. DQS uses
only the rotation of `inverse_bind` (meshes from the loaders have rigid inverse binds).

Two LBS layouts, both differentiable (benchmarks/bench_skinning.py has the numbers):
- dense (default up to `DENSE_MAX_BONES` linked bones): the weights as a `(V, J)` matrix, so a
  chunk of frames is one matrix product `(V, 4J) @ (4J, frames * 3)`, no gathers;
- sparse: per-vertex gathers of the K influence matrices; less arithmetic, but XLA:CPU gathers
  are slow, so it only pays (in memory) for very many bones.
Long clips are processed `CHUNK_FRAMES` frames at a time (`lax.map`), which keeps the final
transposes in cache; `skin(..., batch_size=...)` bounds memory further for huge meshes.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import quat
from .fk import Transforms, _qrot, fk
from .mesh import Mesh
from .pose import Motion, Pose
from .skeleton import Skeleton

__all__ = [
    "skinning_matrices",
    "linear_blend",
    "dual_quaternion",
    "skin",
    "DENSE_MAX_BONES",
    "CHUNK_FRAMES",
]

# Above this many linked bones LBS switches to the sparse (gather) layout by default. The dense
# product costs 24 J flops per vertex and frame against about 100 for the gathers, but XLA:CPU
# gathers run at a few M vertex-frames/s while the product runs at 40+ (24-38 bones, measured
# in benchmarks/bench_skinning.py), so dense wins far beyond human rigs; the bound keeps the
# (V, 4J) weight matrix small.
DENSE_MAX_BONES = 256

# Frames per lax.map step inside the blends (see _by_chunks). Measured on Fox.glb (1,728
# vertices, 10,000 frames, 2 cores): 16 frames 74-83 M vertex-frames/s, 8: 73, 32-64: 54,
# 128-256: 52-57 (the product's output and its transpose stay in L1/L2 at 16).
CHUNK_FRAMES = 16

_HIGHEST = jax.lax.Precision.HIGHEST


def _bone_index(bones: tuple[int, ...]):
    if bones == tuple(range(bones[0], bones[0] + len(bones))):
        return slice(bones[0], bones[0] + len(bones))
    return np.asarray(bones, dtype=np.int32)


def _rigid(mesh: Mesh, transforms: Transforms):
    """Rotations `(*b, J, 3, 3)` and translations `(*b, J, 3)` of the skinning matrices."""
    idx = _bone_index(mesh.bones)
    r_world = quat.to_matrix(transforms.rotations[..., idx, :])
    p_world = transforms.positions[..., idx, :]
    ib = mesh.inverse_bind.astype(r_world.dtype)
    # 3x3 products written out: XLA:CPU runs batched tiny dots far slower than fused loops
    a = jnp.sum(r_world[..., :, :, None] * ib[:, None, :3, :3], axis=-2)
    t = jnp.sum(r_world * ib[:, None, :3, 3], axis=-1) + p_world
    return a, t


def skinning_matrices(mesh: Mesh, transforms: Transforms) -> Float[Array, "*batch joints 4 4"]:
    """Skinning matrices `T_world_bone[bones[j]] @ inverse_bind[j]` of every linked bone.

    **Arguments:** `mesh`; `transforms` from `fk` with batch shape `*batch`.
    **Returns:** `(*batch, len(mesh.bones), 4, 4)`; identities at the bind pose.
    """
    a, t = _rigid(mesh, transforms)
    top = jnp.concatenate([a, t[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], a.dtype), (*top.shape[:-2], 1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def _dense_weights(mesh: Mesh, dtype) -> Array:
    nv, nj = mesh.num_vertices, len(mesh.bones)
    rows = jnp.arange(nv)[:, None]
    return jnp.zeros((nv, nj), dtype).at[rows, mesh.influences].add(mesh.weights.astype(dtype))


def _by_chunks(fn, *arrays):
    """`fn` over the leading (frame) axis in chunks of `CHUNK_FRAMES` (lax.map), then joined.

    Each chunk's intermediates stay in cache; without this the final (V, frames, 3) ->
    (frames, V, 3) transposes of a long clip run at memory speed and dominate.
    """
    n = arrays[0].shape[0]
    if n <= CHUNK_FRAMES:
        return fn(*arrays)
    c = -(-n // CHUNK_FRAMES)
    pad = c * CHUNK_FRAMES - n

    def split(x):
        if pad:
            x = jnp.concatenate([x, jnp.broadcast_to(x[-1:], (pad, *x.shape[1:]))], axis=0)
        return x.reshape(c, CHUNK_FRAMES, *x.shape[1:])

    out = jax.lax.map(lambda xs: fn(*xs), tuple(split(x) for x in arrays))
    return jax.tree.map(lambda y: y.reshape(c * CHUNK_FRAMES, *y.shape[2:])[:n], out)


def _flatten(*xs):
    batch = xs[0].shape[:-3]
    n = math.prod(batch)
    return batch, [x.reshape(n, *x.shape[len(batch) :]) for x in xs]


def _lbs_dense(mesh: Mesh, a, t, normals: bool):
    batch, (a, t) = _flatten(a, t)
    nj = a.shape[1]
    dtype = a.dtype
    w = _dense_weights(mesh, dtype)  # (V, J)
    v = mesh.vertices.astype(dtype)
    nv = v.shape[0]
    vh = jnp.concatenate([v, jnp.ones((nv, 1), dtype)], axis=-1)
    x = (w[:, :, None] * vh[:, None, :]).reshape(nv, nj * 4)  # (V, 4J)
    xn = (w[:, :, None] * mesh.normals.astype(dtype)[:, None, :]).reshape(nv, nj * 3)

    def blend(a, t):
        b = a.shape[0]
        m = jnp.concatenate([a, t[..., None]], axis=-1)  # (b, J, 3, 4): rows r, columns c
        m = jnp.transpose(m, (1, 3, 0, 2)).reshape(nj * 4, b * 3)  # (J c, b r)
        out = jnp.matmul(x, m, precision=_HIGHEST).reshape(nv, b, 3).transpose(1, 0, 2)
        if not normals:
            return out
        mn = jnp.transpose(a, (1, 3, 0, 2)).reshape(nj * 3, b * 3)
        nrm = jnp.matmul(xn, mn, precision=_HIGHEST).reshape(nv, b, 3).transpose(1, 0, 2)
        return out, _unit(nrm)

    out = _by_chunks(blend, a, t)
    return jax.tree.map(lambda y: y.reshape(*batch, nv, 3), out)


def _lbs_sparse(mesh: Mesh, a, t, normals: bool):
    batch, (a, t) = _flatten(a, t)
    dtype = a.dtype
    nv, nj = mesh.num_vertices, a.shape[1]
    w = mesh.weights.astype(dtype)[:, :, None, None]  # (V, K, 1, 1)
    vh = jnp.concatenate([mesh.vertices.astype(dtype), jnp.ones((nv, 1), dtype)], axis=-1)
    nrm0 = mesh.normals.astype(dtype)

    def blend(a, t):
        # frames last, so each gathered row (one bone's 12 numbers over the chunk) is contiguous
        m = jnp.concatenate([a, t[..., None]], axis=-1).reshape(-1, nj, 12).transpose(1, 2, 0)
        g = jnp.sum(w * m[mesh.influences], axis=1).reshape(nv, 3, 4, -1)  # (V, 3, 4, b)
        out = jnp.sum(g * vh[:, None, :, None], axis=2).transpose(2, 0, 1)  # (b, V, 3)
        if not normals:
            return out
        n = jnp.sum(g[:, :, :3] * nrm0[:, None, :, None], axis=2).transpose(2, 0, 1)
        return out, _unit(n)

    out = _by_chunks(blend, a, t)
    return jax.tree.map(lambda y: y.reshape(*batch, nv, 3), out)


def _unit(v):
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    tiny = jnp.finfo(v.dtype).tiny
    return v / jnp.sqrt(jnp.where(n2 > tiny, n2, 1.0))


def linear_blend(
    mesh: Mesh, transforms: Transforms, *, normals: bool = False, dense: bool | None = None
):
    """Linear blend skinning of `mesh` by world `transforms` (any batch shape).

    **Arguments:** `mesh`; `transforms` from `fk` with batch `*batch`; `normals` also returns
    skinned unit normals; `dense` picks the layout (`None`: dense up to `DENSE_MAX_BONES`
    linked bones).
    **Returns:** vertices `(*batch, V, 3)`, or `(vertices, normals)` when `normals`.
    """
    a, t = _rigid(mesh, transforms)
    if dense is None:
        dense = len(mesh.bones) <= DENSE_MAX_BONES
    return (_lbs_dense if dense else _lbs_sparse)(mesh, a, t, normals)


def _qmul_planes(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def dual_quaternion(mesh: Mesh, transforms: Transforms, *, normals: bool = False):
    """Dual-quaternion skinning of `mesh` by world `transforms` (any batch shape).

    **Arguments:** as `linear_blend`.
    **Returns:** vertices `(*batch, V, 3)`, or `(vertices, normals)` when `normals`.
    """
    idx = _bone_index(mesh.bones)
    qw = transforms.rotations[..., idx, :]
    pw = transforms.positions[..., idx, :]
    dtype = qw.dtype
    batch = qw.shape[:-2]
    n = math.prod(batch)
    nv = mesh.num_vertices
    ib = mesh.inverse_bind.astype(dtype)
    qi = quat.from_matrix(ib[:, :3, :3])  # (J, 4)
    w = mesh.weights.astype(dtype)
    pivot = jnp.argmax(w, axis=-1)  # the heaviest influence sets the hemisphere
    piv_bone = jnp.take_along_axis(mesh.influences, pivot[:, None], axis=1)
    nj, nk = qw.shape[-2], mesh.num_influences
    # rows: per vertex its pivot bone, then its K influences
    pick = jax.nn.one_hot(jnp.concatenate([piv_bone, mesh.influences], axis=1), nj, dtype=dtype)
    pick = pick.reshape(nv * (nk + 1), nj)
    v = mesh.vertices.astype(dtype).T[:, :, None]  # (3, V, 1)
    nrm0 = mesh.normals.astype(dtype).T[:, :, None]
    w = w[:, :, None]  # (V, K, 1)

    def blend(qw, pw):
        # components first, frames last: planes (J, b)
        qwp = tuple(qw[..., c].T for c in range(4))
        pwp = tuple(pw[..., c].T for c in range(3))
        qip = tuple(qi[:, c][:, None] for c in range(4))
        r = _qmul_planes(qwp, qip)  # skinning rotation, (J, b) planes
        ti = tuple(ib[:, c, 3][:, None] for c in range(3))
        rot_ti = _qrot(qwp, ti)
        t = tuple(pwp[c] + rot_ti[c] for c in range(3))
        d = _qmul_planes((jnp.zeros_like(t[0]), *t), r)
        d = tuple(0.5 * x for x in d)
        # gathers as one-hot products: XLA:CPU runs these far faster than row gathers
        planes = jnp.concatenate([*r, *d], axis=0).reshape(8, nj, -1)  # (8, J, b)
        planes = jnp.transpose(planes, (1, 0, 2)).reshape(nj, -1)  # (J, 8 b)
        g = jnp.matmul(pick, planes, precision=_HIGHEST).reshape(nv, nk + 1, 8, -1)
        piv = tuple(g[:, :1, c] for c in range(4))  # (V, 1, b)
        rg = tuple(g[:, 1:, c] for c in range(4))  # (V, K, b)
        dg = tuple(g[:, 1:, 4 + c] for c in range(4))
        dot = sum(rg[c] * piv[c] for c in range(4))
        ws = jnp.where(dot < 0, -w, w)
        b0 = tuple(jnp.sum(ws * x, axis=1) for x in rg)  # (V, b)
        be = tuple(jnp.sum(ws * x, axis=1) for x in dg)
        n2 = sum(x * x for x in b0)
        inv = 1.0 / jnp.sqrt(jnp.where(n2 > jnp.finfo(dtype).tiny, n2, 1.0))
        c0 = tuple(x * inv for x in b0)
        ce = tuple(x * inv for x in be)
        w0, v0 = c0[0], c0[1:]
        we, ve = ce[0], ce[1:]
        cr = (
            v0[1] * ve[2] - v0[2] * ve[1],
            v0[2] * ve[0] - v0[0] * ve[2],
            v0[0] * ve[1] - v0[1] * ve[0],
        )
        trans = tuple(2.0 * (w0 * ve[c] - we * v0[c] + cr[c]) for c in range(3))
        p = _qrot(c0, tuple(v[c] for c in range(3)))
        out = jnp.stack([p[c] + trans[c] for c in range(3)], axis=-1).transpose(1, 0, 2)
        if not normals:
            return out
        nr = _qrot(c0, tuple(nrm0[c] for c in range(3)))
        return out, jnp.stack(nr, axis=-1).transpose(1, 0, 2)

    out = _by_chunks(blend, qw.reshape(n, -1, 4), pw.reshape(n, -1, 3))
    return jax.tree.map(lambda y: y.reshape(*batch, nv, 3), out)


_METHODS = ("lbs", "dqs")


def _skin_pose(skeleton, mesh, pose, method, normals, dense):
    tr = fk(skeleton, pose)
    if method == "lbs":
        return linear_blend(mesh, tr, normals=normals, dense=dense)
    return dual_quaternion(mesh, tr, normals=normals)


@eqx.filter_jit
def skin(
    skeleton: Skeleton,
    mesh: Mesh,
    pose: Pose | Motion,
    *,
    method: str = "lbs",
    normals: bool = False,
    dense: bool | None = None,
    batch_size: int | None = None,
):
    """Skin `mesh` by a pose (any batch shape) or every frame of a motion; jitted.

    **Arguments:**
    - `skeleton`, `mesh`: the mesh must be linked to this skeleton's bones.
    - `pose`: a `Pose` with batch `*batch`, or a `Motion` (frames are the batch).
    - `method`: `"lbs"` (linear blend) or `"dqs"` (dual quaternion).
    - `normals`: also return skinned unit normals.
    - `dense`: LBS layout, see `linear_blend`.
    - `batch_size`: frames per step (`lax.map` over chunks of the leading axis) to bound
      memory; `None` does all frames at once.

    **Returns:** vertices `(*batch, V, 3)` (`(frames, V, 3)` for a motion), or
    `(vertices, normals)` when `normals`.
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if isinstance(pose, Motion):
        pose = pose.pose
    if pose.num_bones != skeleton.num_bones:
        raise ValueError(
            f"pose has {pose.num_bones} bones but the skeleton has {skeleton.num_bones}"
        )
    batch = pose.batch_shape
    if batch_size is None or not batch or batch[0] <= batch_size:
        return _skin_pose(skeleton, mesh, pose, method, normals, dense)
    if batch_size < 1:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    frames = batch[0]
    chunks = -(-frames // batch_size)
    pad = chunks * batch_size - frames

    def split(x):
        if pad:
            x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0)
        return x.reshape(chunks, batch_size, *x.shape[1:])

    out = jax.lax.map(
        lambda p: _skin_pose(skeleton, mesh, p, method, normals, dense), jax.tree.map(split, pose)
    )
    return jax.tree.map(lambda y: y.reshape(chunks * batch_size, *y.shape[2:])[:frames], out)
