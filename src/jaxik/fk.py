"""Forward kinematics, every form in one place: level-parallel over a clip (`fk`), a scan over
levels for deep trees, a single pose for solvers (`fk_pose`, `compose_pose`), and a serial
reference (`fk_serial`); the planar quaternion ops it runs on, which skinning shares, are
`quat.planar_multiply` and `quat.planar_rotate`.

World transform of bone i: `R_i = R_parent(i) q_i`, `P_i = P_parent(i) + R_parent(i) offset_i`;
the root takes `P_0 = root_position`, `R_0 = q_0`.

Why level-parallel and laid out this way (measured on XLA:CPU, see benchmarks/RESULTS.md):
- one compose per depth level makes the sequential length the tree depth (about 8-10 for a
  human), not the bone count;
- an unrolled per-bone chain fused by XLA compiles for minutes and runs slowly, so levels are
  separated by `lax.optimization_barrier`;
- inside, quaternion components are separate planes shaped `(bones_in_level, frames)` with the
  long frame axis last and bones in depth order, so every elementwise op streams contiguous
  memory and each level's bones are a slice;
- each level keeps its own arrays (no scatter into one buffer), which keeps the gradient fast;
- a long clip runs in chunks of a few thousand frames (a `lax.scan`, each chunk recomputed in
  the backward pass), so each chunk's planes stay in cache: about twice as fast as FK over the
  whole clip at once, and its gradient about 1.7x (100,000 frames of 31 bones).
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
from .quat import planar_multiply, planar_rotate
from .skeleton import Skeleton, tree_levels

__all__ = [
    "Transforms",
    "fk",
    "fk_pose",
    "fk_serial",
    "fk_matrices",
    "world_positions",
    "compose_pose",
    "SCAN_DEPTH",
    "CHUNK_BONE_FRAMES",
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


def _as_index(idx) -> slice | np.ndarray:
    """A static index as a slice where it is a contiguous range (no gather), else an array."""
    idx = tuple(int(i) for i in idx)
    if len(idx) and idx == tuple(range(idx[0], idx[0] + len(idx))):
        return slice(idx[0], idx[0] + len(idx))
    return np.asarray(idx, dtype=np.int32)


class _DepthPlan(NamedTuple):
    """Bones reordered by depth (`order`: stored index of each row; `restore`: back), and per
    level its rows and its parents' rows within the level above (`None` for the root level)."""

    order: slice | np.ndarray
    restore: slice | np.ndarray
    levels: tuple[tuple[slice, np.ndarray | None], ...]


@functools.lru_cache(maxsize=128)
def _depth_plan(parents: tuple[int, ...]) -> _DepthPlan:
    levels = tree_levels(parents)
    order = [b for level in levels for b in level]
    row = {b: i for i, b in enumerate(order)}
    plan, start = [], 0
    for d, level in enumerate(levels):
        prev = start - len(levels[d - 1]) if d else 0
        # Parents as a gather even where contiguous: measured, its transpose (a scatter-add in
        # cache) makes the gradient faster than the pad-and-add of a slice.
        par = np.asarray([row[parents[b]] - prev for b in level], np.int32) if d else None
        plan.append((slice(start, start + len(level)), par))
        start += len(level)
    return _DepthPlan(_as_index(order), _as_index(np.argsort(order)), tuple(plan))


# Frames per chunk: about this many bone-frames (2,000 frames of 31 bones, 1 MB of float32
# input), so that a chunk's planes stay in cache between the level passes over them. Measured
# at 100,000 frames: 1,000-6,000 frames per chunk run within noise of each other.
CHUNK_BONE_FRAMES = 1 << 16


def _chunks(n: int, bones: int, target: int | None = None) -> tuple[int, int]:
    """How `n` frames are split: `(chunks, frames per chunk)`, `chunks * size >= n`, in
    chunks of about `target` frames (default: `CHUNK_BONE_FRAMES` bone-frames).

    An exact split (no padding) is taken where one exists with chunks of at least half the
    target size: padding costs one more copy of the clip in and one of the result out."""
    target = max(256, CHUNK_BONE_FRAMES // bones) if target is None else max(1, target)
    if n <= target:
        return 1, n
    m = -(-n // target)
    for k in range(m, 2 * m + 1):
        if n % k == 0:
            return k, n // k
    return m, -(-n // m)


def _planes(x, order):
    """`(m, bones, k)` -> `(bones, k, m)`, rows in depth order."""
    m, nb, k = x.shape
    return x.reshape(m, nb * k).T.reshape(nb, k, m)[order]


def _fk_levels(parents: tuple[int, ...], rot, root, off):
    """Level compose of one chunk: `rot (m, bones, 4)`, `root (m, 3)`, `off (bones, 3)` or
    `(m, bones, 3)` -> world rotations `(m, bones, 4)` and positions `(m, bones, 3)`."""
    plan = _depth_plan(parents)
    x = _planes(rot, plan.order)
    q = tuple(x[:, c] for c in range(4))  # each (bones, m), depth order
    if off.ndim == 3:
        t = _planes(off, plan.order)
        o = tuple(t[:, c] for c in range(3))
    else:
        o = tuple(off[plan.order].T[:, :, None])  # each (bones, 1)
    out_r, out_p = [], []
    for depth, (rows, par) in enumerate(plan.levels):
        qd = tuple(c[rows] for c in q)
        if depth == 0:
            r = qd
            p = tuple(root[:, c][None, :] for c in range(3))
        else:
            pr = tuple(c[par] for c in out_r[-1])
            pp = tuple(c[par] for c in out_p[-1])
            od = tuple(jnp.broadcast_to(c[rows], qd[0].shape) for c in o)
            r = planar_multiply(pr, qd)
            d = planar_rotate(pr, od)
            p = tuple(pp[c] + d[c] for c in range(3))
        r, p = jax.lax.optimization_barrier((r, p))
        out_r.append(r)
        out_p.append(p)
    rot_w = jnp.stack([jnp.concatenate([lv[c] for lv in out_r]) for c in range(4)], -1)
    pos_w = jnp.stack([jnp.concatenate([lv[c] for lv in out_p]) for c in range(3)], -1)
    # (bones, m, c) in depth order -> (m, bones, c) in stored order
    return jnp.moveaxis(rot_w[plan.restore], 1, 0), jnp.moveaxis(pos_w[plan.restore], 1, 0)


def _fk_chunked(body, rot, root, off, target: int | None = None):
    """Run `body` (one chunk's FK) over the frames in chunks, as a `lax.scan`.

    Measured on XLA:CPU (100,000 frames, benchmarks/RESULTS.md): a chunk's planes stay in
    cache across the level passes, which about halves the time of FK over the whole clip at
    once. Each chunk is rematerialised in the backward pass (`jax.checkpoint`), so the gradient
    recomputes it in cache instead of reading saved intermediates back from memory. Chunks come
    from a reshape (scan `xs`), never a `dynamic_slice`: the transpose of a slice of the whole
    clip would add a clip-sized zero array per chunk."""
    n, nb = rot.shape[:2]
    chunks, size = _chunks(n, nb, target)
    if chunks == 1:
        return body(rot, root, off)
    pad = chunks * size - n
    per_frame = off.ndim == 3
    if pad:
        rot = jnp.concatenate(
            [rot, jnp.broadcast_to(jnp.asarray([1, 0, 0, 0], rot.dtype), (pad, nb, 4))]
        )
        root = jnp.pad(root, ((0, pad), (0, 0)))
        off = jnp.pad(off, ((0, pad), (0, 0), (0, 0))) if per_frame else off
    step = jax.checkpoint(body)
    xs = (
        rot.reshape(chunks, size, nb, 4),
        root.reshape(chunks, size, 3),
        off.reshape(chunks, size, nb, 3) if per_frame else None,
    )

    def chunk(_, x):
        return None, step(x[0], x[1], x[2] if per_frame else off)

    _, (rot_w, pos_w) = jax.lax.scan(chunk, None, xs)
    rot_w, pos_w = rot_w.reshape(chunks * size, nb, 4), pos_w.reshape(chunks * size, nb, 3)
    return (rot_w[:n], pos_w[:n]) if pad else (rot_w, pos_w)


def fk(skeleton: Skeleton, pose: Pose, *, chunk: int | None = None) -> Transforms:
    """World rotations and positions of every bone, level by level.

    **Arguments:**
    - `skeleton`: the bone tree; its `offsets` may be traced (to fit bone lengths).
    - `pose`: root translation `(*batch, 3)` and local rotations `(*batch, bones, 4)`, any batch
      shape, float32 or float64. Rotations are used as given (normalise them first if needed).
    - `chunk`: frames per chunk of the scan over a long batch (default: about
      `CHUNK_BONE_FRAMES` bone-frames, which suits the forward pass and gradient of clips of
      tens of thousands of frames); a batch of at most `chunk` frames runs as one chunk.
      Measured on XLA:CPU, inputs of a few thousand frames run 1.5-2x faster as one chunk
      than scanned in the default chunks (`batch fk` calls it so). Trees deeper than
      `SCAN_DEPTH` levels run their scan over levels unchunked, whatever `chunk` says.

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
    rot = rot.reshape(n, nb, 4).astype(dtype)
    root = root.reshape(n, 3).astype(dtype)
    if pose.translations is None:
        off = skeleton.offsets.astype(dtype)
    else:
        off = pose.translations.reshape(n, nb, 3).astype(dtype)
    if len(skeleton.levels) > SCAN_DEPTH:
        # Not chunked: measured (10,000 frames, 20 and 40 levels), chunks made the scan's
        # gradient 15-25 % faster but its FK up to 15 % slower; no clear win.
        rot_w, pos_w = _fk_scan(skeleton.parents, rot, root, off)
    else:
        body = functools.partial(_fk_levels, skeleton.parents)
        rot_w, pos_w = _fk_chunked(body, rot, root, off, chunk)
    return Transforms(rot_w.reshape(*batch, nb, 4), pos_w.reshape(*batch, nb, 3))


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


def _fk_scan(parents: tuple[int, ...], rot, root, off):
    """The level compose as a scan over padded levels (same arguments and results as
    `_fk_levels`)."""
    plan = level_plan(parents)
    width, bones, slots_up, flat = plan.width, plan.bones, plan.parent_slots, plan.flat
    m, nb = rot.shape[:2]
    q_all = jnp.moveaxis(rot, 0, -1).transpose(1, 0, 2)  # (4, bones, m)
    if off.ndim == 3:
        off = jnp.moveaxis(off, 0, -1).transpose(1, 0, 2)  # (3, bones, m)
    else:
        off = off.T[:, :, None]  # (3, bones, 1)
    r0 = q_all[:, bones[0]]  # (4, W, m); slots past the roots are padding
    p0 = jnp.broadcast_to(root.T[:, None, :], (3, width, m))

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

    xs = (jnp.asarray(bones[1:]), jnp.asarray(slots_up[1:]))
    _, (rs, ps) = jax.lax.scan(level, (r0, p0), xs)
    rs = jnp.concatenate([r0[None], rs], axis=0)  # (levels, 4, W, m)
    ps = jnp.concatenate([p0[None], ps], axis=0)
    slots = bones.size
    rot_w = jnp.moveaxis(rs, 1, -1).reshape(slots, m, 4)[flat]  # (bones, m, 4)
    pos_w = jnp.moveaxis(ps, 1, -1).reshape(slots, m, 3)[flat]
    return jnp.moveaxis(rot_w, 1, 0), jnp.moveaxis(pos_w, 1, 0)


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
        # fused: a scan's body runs once a level, and matrix products there made the solvers'
        # differentiated FK twice as slow (benchmarks/RESULTS.md, "Compact quaternion ops")
        r = quat.multiply_fused(pr, q_l)
        p = prev_p[parent] + quat.rotate_fused(pr, o_l)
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


# -- one FK program for every clip of a rig (jaxik's own callers; not part of the API) ----------


def frame_bucket(count: int) -> int:
    """What a count of frames is padded to: 8, then 1.25, 1.5, 1.75 or 2 times a power of two
    (at most a quarter more), so that clips and windows of other lengths share a program."""
    if count <= 8:
        return 8
    k = 2 ** (int(count - 1).bit_length() - 1)
    return next(int(k * step) for step in (1.25, 1.5, 1.75, 2.0) if count <= int(k * step))


def pad_frames(pose: Pose, rows: int) -> Pose:
    """`pose` with its last frame repeated up to `rows` frames, on the host (no program)."""

    def pad(x):
        if x is None:
            return None
        x = np.asarray(x)
        # device_put: `jnp.asarray` of a numpy array compiles a copy per shape
        return jax.device_put(np.concatenate([x, np.repeat(x[-1:], rows - len(x), axis=0)]))

    return Pose(pad(pose.root_position), pad(pose.rotations), pad(pose.translations))


def indexed(skeleton: Skeleton) -> Skeleton:
    """The skeleton with its bones named by index and no channel names: a program that sees
    bones by index only is then shared by rigs that differ only in their names."""
    names = tuple(str(i) for i in range(skeleton.num_bones))
    return Skeleton(
        names, skeleton.parents, skeleton.offsets, skeleton.rest_rotations, skeleton.end_sites
    )


@functools.cache
def _kept():
    from ._xla import filter_jit

    return filter_jit(fk)


def kept_fk(skeleton: Skeleton, pose: Pose) -> Transforms:
    """`fk` by one program per skeleton and shapes, kept in jaxik's persistent cache, so a later
    process runs it without tracing; one function for every caller in jaxik (the up axis, the
    contacts, the edit, the studio), so a process compiles each shape once."""
    return _kept()(skeleton, pose)


def clip_fk(
    skeleton: Skeleton, pose: Pose, *, rotations: bool = True
) -> tuple[np.ndarray | None, np.ndarray]:
    """World rotations (`None` unless `rotations`) and positions of a clip `(frames, bones,
    ...)` as numpy arrays of the program's dtype, by `kept_fk` of the clip padded to
    `frame_bucket` frames (its last frame repeated, on the host) on the `indexed` skeleton:
    clips of one rig of nearby lengths, and the rigs that differ only in their names, share
    one program. Only what is asked for is copied to the host (a long take's rotations are
    tens of megabytes)."""
    n = pose.rotations.shape[0]
    if n == 0:
        raise ValueError("clip_fk needs a clip of at least one frame")
    world = kept_fk(indexed(skeleton), pad_frames(pose, frame_bucket(n)))
    rot = np.asarray(world.rotations)[:n] if rotations else None
    return rot, np.asarray(world.positions)[:n]
