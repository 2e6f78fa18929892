"""The blocked linear-blend-skinning layout: vertices grouped into blocks that share a few
bones, so a block's skinning matrices are a small dense product (docs/skinning.md). Planned
once per mesh in numpy; `jaxik.skinning` runs it, `jaxik.mesh.Mesh` stores the plan."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

__all__ = ["SkinBlocks", "plan_blocks", "PART_SIZE"]


class SkinBlocks(eqx.Module):
    """Vertices grouped into blocks that share a few bones: the blocked LBS layout.

    The mesh's vertices are cut into `parts` ranges of `part_size` consecutive vertices (the
    last range ends at the last vertex, so it may overlap the one before), and each part's
    vertices into blocks of `size` slots skinned by at most `cap` of the linked bones. LBS then
    costs `4 cap` products per vertex and frame instead of `4 J` for the dense layout, and each
    part's result is put back in vertex order while it is in cache (`jaxik.skinning`).
    The plan depends only on which bones each vertex uses (weights only order the vertices), so
    it stays valid for any weights, which may be traced and differentiated.

    **Fields:**
    - `vertex`: `(parts, blocks, size)` the mesh vertex in each slot (unused slots repeat one).
    - `live`: `(parts, blocks, size)` whether the slot holds a vertex.
    - `bones`: `(parts, blocks, cap)` linked-bone indices of each block, `-1` where unused.
    - `slot`: `(parts, part_size)` the slot (`block * size + i`) of each vertex of the part.
    - `start`: `(parts,)` the first vertex of each part.
    - `num_vertices`: the vertex count the plan was made for.
    """

    vertex: Int[Array, "parts blocks size"]
    live: Array
    bones: Int[Array, "parts blocks cap"]
    slot: Int[Array, "parts part_size"]
    start: Int[Array, " parts"]
    num_vertices: int = eqx.field(static=True)

    @property
    def num_parts(self) -> int:
        return int(self.vertex.shape[0])

    @property
    def num_blocks(self) -> int:
        """Blocks per part (parts with fewer have empty ones)."""
        return int(self.vertex.shape[1])

    @property
    def size(self) -> int:
        return int(self.vertex.shape[2])

    @property
    def cap(self) -> int:
        return int(self.bones.shape[2])

    @property
    def part_size(self) -> int:
        return int(self.slot.shape[1])


# Per-vertex cost of a layout in units of one multiply-add over the frames: 4 per bone of the
# product plus a fixed part for writing out and transposing the result (measured with
# benchmarks/bench_skinning.py: the relayout costs about as much as 16 bone columns).
_FIXED_COST = 16
_BLOCK_SIZES = (64, 128)
# Vertices per part: a part's product output, 16 frames x 3 floats per slot, stays in L2.
PART_SIZE = 4096


def _greedy_blocks(runs, bone_sets, size: int, cap: int):
    """Cut ordered vertices into blocks of at most `size` vertices and `cap` bones.

    `runs`: `(start, count)` of consecutive vertices sharing one bone set `bone_sets[r]`.
    Returns `(begin, end, bones)` per block.
    """
    blocks = []
    begin, n, bones = 0, 0, set()
    for (start, count), used in zip(runs, bone_sets, strict=True):
        union = bones | used
        if n and len(union) > cap:
            blocks.append((begin, begin + n, bones))
            begin, n, union = start, 0, set(used)
        bones = union
        while count:
            take = min(count, size - n)
            n += take
            count -= take
            if n == size:
                blocks.append((begin, begin + n, bones))
                begin, n = begin + n, 0
                bones = set(used) if count else set()
    if n:
        blocks.append((begin, begin + n, bones))
    return blocks


def _sorted_runs(sets: np.ndarray, dom: np.ndarray):
    """Order of vertices by (heaviest bone, bone set), and the runs of equal keys in it."""
    k = sets.shape[1]
    order = np.lexsort((*(sets[:, i] for i in range(k - 1, -1, -1)), dom))
    keyed = np.column_stack([dom, sets])[order]
    starts = np.flatnonzero(np.r_[True, np.any(keyed[1:] != keyed[:-1], axis=1)])
    counts = np.diff(np.r_[starts, len(order)])
    runs = list(zip(starts.tolist(), counts.tolist(), strict=True))
    return order, runs, [set(row) for row in sets[order[starts]].tolist()]


def plan_blocks(
    influences: Int[ArrayLike, "vertices k"],
    weights: Float[ArrayLike, "vertices k"] | None,
    num_bones: int,
    *,
    size: int | None = None,
    cap: int | None = None,
    part_size: int | None = None,
) -> SkinBlocks | None:
    """A blocked LBS layout for these influences, or `None` when dense LBS is as cheap.

    The vertices are cut into parts of `part_size` consecutive vertices (`PART_SIZE`); in each
    part they are sorted by their heaviest bone, then by their bone set, and cut greedily into
    blocks of at most `size` vertices using at most `cap` distinct bones (`cap` is raised to
    the widest bone set of one vertex when smaller). With `size` or `cap` given that plan is
    returned as it is; otherwise the cheapest of a few candidates, if it does
    at most 3/4 of the dense layout's work.

    **Arguments:** `influences`, `weights`: `(V, K)` as in `Mesh` (weights only order the
    vertices; `None` orders them by their first influence); `num_bones`: linked bones `J`.
    """
    infl = np.asarray(influences, dtype=np.int64)
    if infl.ndim != 2:
        raise ValueError(f"influences must be (V, K), got shape {infl.shape}")
    nv, k = infl.shape
    if nv == 0 or k == 0:
        return None
    if infl.min() < 0 or infl.max() >= num_bones:
        raise ValueError(
            f"influence indices must lie in [0, {num_bones}), got {infl.min()}..{infl.max()}"
        )
    sets = np.sort(infl, axis=1)
    if weights is None:
        dom = infl[:, 0]
    else:
        w = np.asarray(weights)
        dom = infl[np.arange(nv), np.argmax(np.where(np.isfinite(w), w, -np.inf), axis=1)]
    part = min(nv, int(part_size or PART_SIZE))
    if part < 1:
        raise ValueError(f"part_size must be positive, got {part_size}")
    starts = list(range(0, nv - part, part)) + [nv - part]
    parts = [_sorted_runs(sets[s : s + part], dom[s : s + part]) for s in starts]
    widest = max(len(b) for _, _, sets_ in parts for b in sets_)
    if size is not None or cap is not None:
        size = int(size or _BLOCK_SIZES[-1])
        if size < 1:
            raise ValueError(f"block size must be positive, got {size}")
        candidates = [(size, max(int(cap or 2 * k), widest))]
    else:
        caps = sorted({c for c in (k, k + 2, 2 * k, 3 * k, 4 * k) if widest <= c < num_bones})
        candidates = [(s, c) for s in _BLOCK_SIZES for c in caps]
    best = None
    for sz, c in candidates:
        cut = [_greedy_blocks(runs, bone_sets, sz, c) for _, runs, bone_sets in parts]
        cost = len(parts) * max(map(len, cut)) * sz * (4 * c + _FIXED_COST)
        if best is None or cost < best[0]:
            best = (cost, sz, c, cut)
    if best is None:
        return None
    cost, sz, c, cut = best
    if len(candidates) > 1 and cost > 0.75 * nv * (4 * num_bones + _FIXED_COST):
        return None
    nparts, nb = len(parts), max(map(len, cut))
    vertex = np.zeros((nparts, nb, sz), np.int32)
    live = np.zeros((nparts, nb, sz), bool)
    bones = np.full((nparts, nb, c), -1, np.int32)
    slot = np.zeros((nparts, part), np.int32)
    for p, ((order, _, _), blocks, s0) in enumerate(zip(parts, cut, starts, strict=True)):
        vertex[p] = s0  # empty blocks and unused slots repeat the part's first vertex
        for i, (b0, b1, used) in enumerate(blocks):
            members = order[b0:b1]
            vertex[p, i, : len(members)] = s0 + members
            live[p, i, : len(members)] = True
            bones[p, i, : len(used)] = sorted(used)
            slot[p, members] = i * sz + np.arange(len(members))
    return SkinBlocks(
        jnp.asarray(vertex),
        jnp.asarray(live),
        jnp.asarray(bones),
        jnp.asarray(slot),
        jnp.asarray(starts, dtype=jnp.int32),
        nv,
    )
