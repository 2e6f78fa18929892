"""Linear blend skinning and dual-quaternion skinning of a `Mesh` by a pose or a whole motion.

Skinning matrix of linked bone j: `M_j = T_world_bone[bones[j]] @ inverse_bind[j]` (identity at
the bind pose). LBS: `v' = sum_k w_k M_{i_k} v`. DQS (Kavan et al. 2008): the rigid parts of
the `M_j` as unit dual quaternions, blended on the hemisphere of each vertex's heaviest
influence, normalised, applied; a vertex bound to one bone moves exactly rigidly. DQS uses
only the rotation of `inverse_bind` (meshes from the loaders have rigid inverse binds).

Two LBS layouts, both differentiable (see benchmarks/bench_skinning.py for the numbers):
- dense: the weights as a `(V, J)` matrix, so all frames are one matrix product
  `(V, 4J) @ (4J, frames * 3)` with no gathers; fastest on XLA:CPU for a few dozen bones;
- sparse: per-vertex gathers of the K influence matrices; less arithmetic for many bones.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import quat
from .fk import Transforms, fk
from .mesh import Mesh
from .pose import Motion, Pose
from .skeleton import Skeleton

__all__ = [
    "skinning_matrices",
    "linear_blend",
    "dual_quaternion",
    "skin",
    "DENSE_MAX_BONES",
]

# Above this many linked bones LBS switches to the sparse (gather) layout by default: the dense
# product costs 24 J flops per vertex and frame against about 100 for the gathers.
DENSE_MAX_BONES = 64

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
    a = jnp.matmul(r_world, ib[:, :3, :3], precision=_HIGHEST)
    t = jnp.einsum("...ij,...j->...i", r_world, ib[:, :3, 3], precision=_HIGHEST) + p_world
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


def _flatten(a, t):
    batch = a.shape[:-3]
    n = math.prod(batch)
    return batch, a.reshape(n, *a.shape[-3:]), t.reshape(n, *t.shape[-2:])


def _lbs_dense(mesh: Mesh, a, t, normals: bool):
    batch, a, t = _flatten(a, t)
    n, nj = a.shape[0], a.shape[1]
    dtype = a.dtype
    w = _dense_weights(mesh, dtype)  # (V, J)
    v = mesh.vertices.astype(dtype)
    vh = jnp.concatenate([v, jnp.ones((v.shape[0], 1), dtype)], axis=-1)
    x = (w[:, :, None] * vh[:, None, :]).reshape(v.shape[0], nj * 4)  # (V, 4J)
    m = jnp.concatenate([a, t[..., None]], axis=-1)  # (n, J, 3, 4): rows r, columns c
    m = jnp.transpose(m, (1, 3, 0, 2)).reshape(nj * 4, n * 3)  # (J c, n r)
    out = jnp.matmul(x, m, precision=_HIGHEST).reshape(-1, n, 3).transpose(1, 0, 2)
    out = out.reshape(*batch, -1, 3)
    if not normals:
        return out
    xn = (w[:, :, None] * mesh.normals.astype(dtype)[:, None, :]).reshape(v.shape[0], nj * 3)
    mn = jnp.transpose(a, (1, 3, 0, 2)).reshape(nj * 3, n * 3)
    nrm = jnp.matmul(xn, mn, precision=_HIGHEST).reshape(-1, n, 3).transpose(1, 0, 2)
    return out, _unit(nrm.reshape(*batch, -1, 3))


def _lbs_sparse(mesh: Mesh, a, t, normals: bool):
    batch, a, t = _flatten(a, t)
    dtype = a.dtype
    m = jnp.concatenate([a, t[..., None]], axis=-1).reshape(a.shape[0], a.shape[1], 12)
    g = m[:, mesh.influences]  # (n, V, K, 12)
    blend = jnp.einsum("vk,nvkc->nvc", mesh.weights.astype(dtype), g, precision=_HIGHEST)
    blend = blend.reshape(*blend.shape[:-1], 3, 4)
    v = mesh.vertices.astype(dtype)
    out = jnp.einsum("nvij,vj->nvi", blend[..., :3], v, precision=_HIGHEST) + blend[..., 3]
    out = out.reshape(*batch, -1, 3)
    if not normals:
        return out
    nrm = jnp.einsum("nvij,vj->nvi", blend[..., :3], mesh.normals.astype(dtype), precision=_HIGHEST)
    return out, _unit(nrm.reshape(*batch, -1, 3))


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


def dual_quaternion(mesh: Mesh, transforms: Transforms, *, normals: bool = False):
    """Dual-quaternion skinning of `mesh` by world `transforms` (any batch shape).

    **Arguments:** as `linear_blend`.
    **Returns:** vertices `(*batch, V, 3)`, or `(vertices, normals)` when `normals`.
    """
    idx = _bone_index(mesh.bones)
    qw = transforms.rotations[..., idx, :]
    pw = transforms.positions[..., idx, :]
    dtype = qw.dtype
    ib = mesh.inverse_bind.astype(dtype)
    qi = quat.from_matrix(ib[:, :3, :3])
    q = quat.multiply(qw, jnp.broadcast_to(qi, qw.shape))
    t = quat.rotate(qw, jnp.broadcast_to(ib[:, :3, 3], pw.shape)) + pw
    qe = 0.5 * quat.multiply(jnp.concatenate([jnp.zeros_like(t[..., :1]), t], -1), q)
    batch = q.shape[:-2]
    n = math.prod(batch)
    q = q.reshape(n, -1, 4)[:, mesh.influences]  # (n, V, K, 4)
    qe = qe.reshape(n, -1, 4)[:, mesh.influences]
    w = mesh.weights.astype(dtype)
    pivot = jnp.argmax(w, axis=-1)  # the heaviest influence sets the hemisphere
    q_piv = jnp.take_along_axis(q, pivot[None, :, None, None], axis=2)
    sign = jnp.where(jnp.sum(q * q_piv, -1) < 0, -1.0, 1.0).astype(dtype)
    ws = w * sign  # (n, V, K)
    b0 = jnp.einsum("nvk,nvkc->nvc", ws, q, precision=_HIGHEST)
    be = jnp.einsum("nvk,nvkc->nvc", ws, qe, precision=_HIGHEST)
    n2 = jnp.sum(b0 * b0, -1, keepdims=True)
    inv = 1.0 / jnp.sqrt(jnp.where(n2 > jnp.finfo(dtype).tiny, n2, 1.0))
    c0, ce = b0 * inv, be * inv
    w0, v0 = c0[..., :1], c0[..., 1:]
    we, ve = ce[..., :1], ce[..., 1:]
    trans = 2.0 * (w0 * ve - we * v0 + jnp.cross(v0, ve))
    out = quat.rotate(c0, mesh.vertices.astype(dtype)) + trans
    out = out.reshape(*batch, -1, 3)
    if not normals:
        return out
    nrm = quat.rotate(c0, mesh.normals.astype(dtype))
    return out, nrm.reshape(*batch, -1, 3)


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
