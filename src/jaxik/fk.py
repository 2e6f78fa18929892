"""Forward kinematics, every form in one place: level-parallel over a clip (`fk`), a scan over
levels for deep trees, a single pose for solvers (`fk_pose`, `compose_pose`), and a serial
reference (`fk_serial`); plus the planar quaternion ops that skinning shares.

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
Trees deeper than `SCAN_DEPTH` (tails, ropes, long spines) run the same compose as one
`lax.scan` over levels padded to the widest level: unrolled, the gradient's compile time grows
faster than the depth (11-17 s at 20 levels, minutes at 40), while the scan compiles once
(about 2 s for the gradient at any depth) but runs 1.5-3x slower than the unrolled levels.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import quat
from .pose import Pose
from .skeleton import Skeleton, tree_levels

__all__ = [
    "Transforms",
    "fk",
    "fk_pose",
    "fk_serial",
    "fk_matrices",
    "world_positions",
    "compose_pose",
    "level_plan",
    "LevelPlan",
    "planar_multiply",
    "planar_rotate",
    "SCAN_DEPTH",
]

# Trees with more depth levels than this run FK as a scan over levels. Measured (10,000 frames,
# float32, benchmarks/bench_fk.py): unrolled, 12 levels compile in 1.9 s (gradient 7.7-8.4 s)
# and run 0.9-1.6 M frames/s, 20 levels in 3.4 s (gradient 16.7 s) at 0.87 M; as a scan any
# depth compiles in 0.8 s (gradient 2-2.5 s), 17-22 levels at 0.56-1.0 M frames/s. Human rigs
# (6-13 levels in the test data) stay unrolled.
SCAN_DEPTH = 16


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


def planar_multiply(a, b):
    """Hamilton product of quaternions given as component planes `(w, x, y, z)`."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def planar_rotate(q, v):
    """Rotate vectors given as planes `(x, y, z)` by quaternion planes `(w, x, y, z)`."""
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

    if len(skeleton.levels) > SCAN_DEPTH:
        rot_w, pos_w = _fk_scan(skeleton, q_planes, p_root, off)
        rot_w = jnp.moveaxis(rot_w, 1, 0).reshape(*batch, nb, 4)
        pos_w = jnp.moveaxis(pos_w, 1, 0).reshape(*batch, nb, 3)
        return Transforms(rot_w, pos_w)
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
            r = planar_multiply(pr, q)
            d = planar_rotate(pr, o)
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


class LevelPlan(NamedTuple):
    """A tree's depth levels padded to the widest one, for FK as a scan over levels.

    `bones (levels, width)`: the bone in each slot (padding repeats the level's first bone);
    `parent_slots (levels, width)`: each slot's parent slot one level up (0 for padding and the
    root level); `valid (levels, width)`: real slots; `flat (bones,)`: each bone's flat slot
    `level * width + k`.
    """

    width: int
    bones: np.ndarray
    parent_slots: np.ndarray
    valid: np.ndarray
    flat: np.ndarray


@functools.lru_cache(maxsize=128)
def level_plan(parents: tuple[int, ...]) -> LevelPlan:
    """The padded level layout of the tree `parents` (stored parents first), cached."""
    levels = tree_levels(parents)
    width = max(len(level) for level in levels)
    bones = np.zeros((len(levels), width), np.int32)
    slots = np.zeros((len(levels), width), np.int32)
    valid = np.zeros((len(levels), width), bool)
    flat = np.zeros(len(parents), np.int32)
    slot = {}
    for d, level in enumerate(levels):
        bones[d, : len(level)] = level
        bones[d, len(level) :] = level[0]
        valid[d, : len(level)] = True
        for k, b in enumerate(level):
            slot[b] = k
            flat[b] = d * width + k
            if d:
                slots[d, k] = slot[parents[b]]
    for a in (bones, slots, valid, flat):
        a.flags.writeable = False
    return LevelPlan(width, bones, slots, valid, flat)


def _fk_scan(skeleton: Skeleton, q_planes, p_root, off):
    """The level compose as a scan; returns world `(bones, n, 4)` and `(bones, n, 3)`."""
    plan = level_plan(skeleton.parents)
    width, bones, parents, flat = plan.width, plan.bones, plan.parent_slots, plan.flat
    q_all = jnp.stack(q_planes)  # (4, bones, n)
    root = bones[0]
    r0 = q_all[:, root]  # (4, W, n); slots past the roots are padding
    p0 = jnp.broadcast_to(p_root[:, None, :], (3, width, p_root.shape[-1]))

    def level(carry, idx):
        prev_r, prev_p = carry
        b, par = idx
        q = q_all[:, b]
        pr = tuple(prev_r[c][par] for c in range(4))
        pp = prev_p[:, par]
        o = tuple(jnp.broadcast_to(off[c][b], q[0].shape) for c in range(3))
        r = jnp.stack(planar_multiply(pr, tuple(q)))
        d = planar_rotate(pr, o)
        p = jnp.stack([pp[c] + d[c] for c in range(3)])
        return (r, p), (r, p)

    _, (rs, ps) = jax.lax.scan(level, (r0, p0), (jnp.asarray(bones[1:]), jnp.asarray(parents[1:])))
    n = p_root.shape[-1]
    rs = jnp.concatenate([r0[None], rs], axis=0)  # (levels, 4, W, n)
    ps = jnp.concatenate([p0[None], ps], axis=0)
    slots = len(skeleton.levels) * width
    rot = jnp.moveaxis(rs, 1, -1).reshape(slots, n, 4)[flat]  # (bones, n, 4)
    pos = jnp.moveaxis(ps, 1, -1).reshape(slots, n, 3)[flat]
    return rot, pos


def compose_pose(
    parents: tuple[int, ...], rotations: Array, root: Array, offsets: Array
) -> tuple[Array, Array]:
    """World rotations `(bones, 4)` and positions `(bones, 3)` of one pose of the tree
    `parents`, as one `lax.scan` step per depth level over padded levels.

    This is the form for a solver's inner loop (and `jax.jacfwd` through it): the scan body
    compiles once whatever the tree, so a solver loop (FK and Jacobian, at init and step)
    compiles in about a second where the unrolled level-parallel `fk` takes several, and at
    run time it is within a factor of two of `fk` (measured, 1,000 CMU frames). `parents` may
    be a sub-tree (a solver's target bones and their ancestors), so it takes arrays, not a
    `Skeleton`.
    """
    plan = level_plan(tuple(parents))
    idx, width = plan.bones, plan.width
    valid = plan.valid[..., None]
    q = jnp.where(valid, rotations[idx], jnp.asarray([1.0, 0.0, 0.0, 0.0], rotations.dtype))
    o = jnp.where(valid, offsets[idx], 0.0)
    r0 = q[0]
    p0 = jnp.broadcast_to(root, (width, 3))

    def level(carry, xs):
        prev_r, prev_p = carry
        q_l, o_l, parent = xs
        pr = prev_r[parent]
        r = quat.multiply(pr, q_l)
        p = prev_p[parent] + quat.rotate(pr, o_l)
        return (r, p), (r, p)

    if idx.shape[0] == 1:
        rs, ps = r0[None], p0[None]
    else:
        parent = jnp.asarray(plan.parent_slots[1:])
        _, (rs, ps) = jax.lax.scan(level, (r0, p0), (q[1:], o[1:], parent))
        rs = jnp.concatenate([r0[None], rs])
        ps = jnp.concatenate([p0[None], ps])
    return rs.reshape(-1, 4)[plan.flat], ps.reshape(-1, 3)[plan.flat]


def fk_pose(skeleton: Skeleton, pose: Pose) -> Transforms:
    """FK of a single pose (no batch axes) by `compose_pose`: the form solvers differentiate."""
    if pose.rotations.ndim != 2:
        raise ValueError(f"fk_pose takes one pose, got batch shape {pose.rotations.shape[:-2]}")
    off = skeleton.offsets if pose.translations is None else pose.translations
    dt = pose.rotations.dtype
    rot, pos = compose_pose(
        skeleton.parents, pose.rotations, pose.root_position.astype(dt), off.astype(dt)
    )
    return Transforms(rot, pos)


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
