"""Forward kinematics: level-parallel (one compose per tree depth) and a serial reference.

World transform of bone i: `R_i = R_parent(i) q_i`, `P_i = P_parent(i) + R_parent(i) offset_i`;
the root takes `P_0 = root_position`, `R_0 = q_0`.

Why level-parallel and laid out this way (measured on XLA:CPU, see benchmarks/RESULTS.md):
- one compose per depth level makes the sequential length the tree depth (about 8-10 for a
  human), not the bone count;
- an unrolled per-bone chain fused by XLA compiles for minutes and runs slowly, so levels are
  separated by `lax.optimization_barrier`;
- inside, quaternion components are separate planes shaped `(bones_in_level, frames)` with the
  long frame axis last, so every elementwise op streams contiguous memory;
- each level keeps its own arrays (no scatter into one buffer), which keeps the gradient fast.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import quat
from .pose import Pose
from .skeleton import Skeleton

__all__ = ["Transforms", "fk", "fk_serial", "fk_matrices", "world_positions"]


class Transforms(eqx.Module):
    """World rotations `(*batch, bones, 4)` (wxyz) and positions `(*batch, bones, 3)`."""

    rotations: Float[Array, "*batch bones 4"]
    positions: Float[Array, "*batch bones 3"]

    def matrices(self) -> Float[Array, "*batch bones 4 4"]:
        """World 4x4 homogeneous matrices `T_world_bone`."""
        r = quat.to_matrix(self.rotations)
        top = jnp.concatenate([r, self.positions[..., :, None]], axis=-1)
        bottom = jnp.broadcast_to(
            jnp.asarray([0.0, 0.0, 0.0, 1.0], r.dtype), (*top.shape[:-2], 1, 4)
        )
        return jnp.concatenate([top, bottom], axis=-2)


def _as_slice(idx: tuple[int, ...]) -> slice | np.ndarray:
    if len(idx) and idx == tuple(range(idx[0], idx[0] + len(idx))):
        return slice(idx[0], idx[0] + len(idx))
    return np.asarray(idx, dtype=np.int32)


def _plan(skeleton: Skeleton):
    """Static per-level index data: bones of each level, and their parents' slots one level up."""
    slot = {}
    plan = []
    for level in skeleton.levels:
        for k, b in enumerate(level):
            slot[b] = k
        parents = tuple(slot[skeleton.parents[b]] for b in level) if plan else ()
        plan.append((_as_slice(level), _as_slice(parents) if plan else None))
    order = skeleton.depth_order
    inverse = np.argsort(np.asarray(order))
    restore = (
        None if order == tuple(range(len(order))) else _as_slice(tuple(int(i) for i in inverse))
    )
    return plan, restore


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _qrot(q, v):
    w, x, y, z = q
    vx, vy, vz = v
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def _take(planes, idx):
    return tuple(p[idx] for p in planes)


def fk(skeleton: Skeleton, pose: Pose) -> Transforms:
    """World rotations and positions of every bone, level by level.

    **Arguments:**
    - `skeleton`: the bone tree; its `offsets` may be traced (to fit bone lengths).
    - `pose`: root translation `(*batch, 3)` and local rotations `(*batch, bones, 4)`, any batch
      shape, float32 or float64. Rotations are used as given (normalise them first if needed).

    **Returns:** `Transforms` with world rotations `(*batch, bones, 4)` and positions
    `(*batch, bones, 3)`.
    """
    rot, root = pose.rotations, pose.root_position
    nb = skeleton.num_bones
    if rot.shape[-2] != nb:
        raise ValueError(f"pose has {rot.shape[-2]} bones but the skeleton has {nb}")
    batch = rot.shape[:-2]
    n = math.prod(batch)
    dtype = jnp.result_type(rot.dtype, root.dtype, skeleton.offsets.dtype)
    # components first, frames last: (4, bones, n) and (3, n)
    q_planes = jnp.moveaxis(rot.reshape(n, nb, 4).astype(dtype), (1, 2), (1, 0))
    q_planes = tuple(q_planes[c] for c in range(4))  # each (bones, n)
    p_root = root.reshape(n, 3).astype(dtype).T
    if pose.translations is None:
        off = skeleton.offsets.astype(dtype).T[:, :, None]  # (3, bones, 1)
    else:
        off = jnp.moveaxis(pose.translations.reshape(n, nb, 3).astype(dtype), (1, 2), (1, 0))

    plan, restore = _plan(skeleton)
    out_r, out_p = [], []
    prev_r = prev_p = None
    for depth, (bones, parents) in enumerate(plan):
        q = _take(q_planes, bones)
        if depth == 0:
            r = q
            p = tuple(p_root[c][None, :] for c in range(3))
        else:
            pr = _take(prev_r, parents)
            pp = _take(prev_p, parents)
            o = tuple(jnp.broadcast_to(off[c][bones], q[0].shape) for c in range(3))
            r = _qmul(pr, q)
            d = _qrot(pr, o)
            p = tuple(pp[c] + d[c] for c in range(3))
        r, p = jax.lax.optimization_barrier((r, p))
        out_r.append(r)
        out_p.append(p)
        prev_r, prev_p = r, p

    rot_w = jnp.stack([jnp.concatenate([lv[c] for lv in out_r], axis=0) for c in range(4)], -1)
    pos_w = jnp.stack([jnp.concatenate([lv[c] for lv in out_p], axis=0) for c in range(3)], -1)
    if restore is not None:
        rot_w, pos_w = rot_w[restore], pos_w[restore]
    # (bones, n, c) -> (*batch, bones, c)
    rot_w = jnp.moveaxis(rot_w, 1, 0).reshape(*batch, nb, 4)
    pos_w = jnp.moveaxis(pos_w, 1, 0).reshape(*batch, nb, 3)
    return Transforms(rot_w, pos_w)


def fk_serial(skeleton: Skeleton, pose: Pose) -> Transforms:
    """Plain bone-by-bone FK, the reference the level-parallel `fk` is tested against."""
    rot, root = pose.rotations, pose.root_position
    dtype = jnp.result_type(rot.dtype, root.dtype, skeleton.offsets.dtype)
    rs, ps = [], []
    for i, p in enumerate(skeleton.parents):
        qi = rot[..., i, :].astype(dtype)
        if p < 0:
            rs.append(qi)
            ps.append(root.astype(dtype))
        else:
            rs.append(quat.multiply(rs[p], qi))
            o = skeleton.offsets[i] if pose.translations is None else pose.translations[..., i, :]
            ps.append(ps[p] + quat.rotate(rs[p], o.astype(dtype)))
    return Transforms(jnp.stack(rs, axis=-2), jnp.stack(ps, axis=-2))


def fk_matrices(skeleton: Skeleton, pose: Pose) -> Float[Array, "*batch bones 4 4"]:
    """World 4x4 matrices `T_world_bone` of every bone."""
    return fk(skeleton, pose).matrices()


def world_positions(skeleton: Skeleton, pose: Pose) -> Float[Array, "*batch bones 3"]:
    """World positions of every bone (shorthand for `fk(...).positions`)."""
    return fk(skeleton, pose).positions
