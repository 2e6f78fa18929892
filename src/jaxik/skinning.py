"""Linear blend skinning and dual-quaternion skinning of a `Mesh` by a pose or a whole motion.

Skinning matrix of linked bone j: `M_j = T_world_bone[bones[j]] @ inverse_bind[j]` (identity at
the bind pose). LBS: `v' = sum_k w_k M_{i_k} v`. DQS (Kavan et al. 2008): the rigid parts of
the `M_j` as unit dual quaternions, blended on the hemisphere of each vertex's heaviest
influence, normalised, applied; a vertex bound to one bone moves exactly rigidly. DQS uses
only the rotation of `inverse_bind` (meshes from the loaders have rigid inverse binds).

The LBS and DQS blends use the bind-local form: `M_j [v; 1] = [R_j | p_j] (inverse_bind[j]
[v; 1])`, so the inverse binds are applied to the vertices once per call, not to the bones once
per frame. Three LBS layouts, all differentiable (docs/skinning.md; numbers in
benchmarks/RESULTS.md):
- blocks (the default for meshes with a plan, `Mesh.blocks`, which `Mesh` makes when it pays):
  vertices grouped into blocks of 64-128 that share at most `cap` bones, within parts of 4,096
  vertices; for each part and chunk of frames one batched product
  `(blocks, size, 4 cap) @ (blocks, 4 cap, frames * 3)`, put back in vertex order in cache;
- dense (the default otherwise, up to `DENSE_MAX_BONES` linked bones): the weights as a
  `(V, J)` matrix, so a chunk of frames is one matrix product `(V, 4J) @ (4J, frames * 3)`;
- gather: per-vertex gathers of the K influence matrices; least arithmetic, but XLA:CPU
  gathers are slow, so it only serves rigs of very many bones without a block plan.
Long clips go `CHUNK_FRAMES` frames at a time, each chunk written in place into the output, so
intermediates stay in cache. `out=` writes into a buffer you donate instead of a fresh one;
`skin(..., batch_size=...)` also runs FK a chunk at a time.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import quat
from ._skin_blocks import SkinBlocks, plan_blocks
from .fk import Transforms, fk
from .mesh import Mesh
from .pose import Motion, Pose
from .quat import planar_multiply, planar_rotate
from .skeleton import Skeleton

__all__ = [
    "skinning_matrices",
    "linear_blend",
    "dual_quaternion",
    "skin",
    "DENSE_MAX_BONES",
    "LAYOUTS",
    "CHUNK_FRAMES",
    "SkinBlocks",
    "plan_blocks",
]

# Without a block plan, above this many linked bones LBS uses the gather layout. The dense
# product costs 24 J flops per vertex and frame against about 100 for the gathers, but XLA:CPU
# gathers run at a few M vertex-frames/s while the product runs at 60+ (24-38 bones, measured
# in benchmarks/bench_skinning.py), so dense wins far beyond human rigs; the bound keeps the
# (V, 4J) weight matrix small.
DENSE_MAX_BONES = 256

# Frames per step of the blends (see _by_chunks). Measured on Fox.glb (1,728 vertices, 10,000
# frames, 2 cores), dense: 16 frames 74-83 M vertex-frames/s, 8: 73, 32-64: 54, 128-256:
# 52-57; blocked: 8: 98, 16: 124, 32: 112 (a step's product output and its
# transpose stay in L1/L2 at 16).
CHUNK_FRAMES = 16

_HIGHEST = jax.lax.Precision.HIGHEST


def _bone_index(bones: tuple[int, ...]):
    if bones == tuple(range(bones[0], bones[0] + len(bones))):
        return slice(bones[0], bones[0] + len(bones))
    return np.asarray(bones, dtype=np.int32)


def _world(mesh: Mesh, transforms: Transforms):
    """World rotation matrices `(*b, J, 3, 3)` and positions `(*b, J, 3)` of the linked bones."""
    idx = _bone_index(mesh.bones)
    return quat.to_matrix(transforms.rotations[..., idx, :]), transforms.positions[..., idx, :]


def _apply_rows(m, x):
    """`m[..., :, :n] @ x` for small `n = x.shape[-2]`, as `n` fused multiply-adds (XLA:CPU runs
    batched tiny dots, and reductions over a short axis, far slower than fused loops)."""
    out = m[..., :, 0, None] * x[..., None, 0, :]
    for c in range(1, x.shape[-2]):
        out = out + m[..., :, c, None] * x[..., None, c, :]
    return out


def _rigid(mesh: Mesh, transforms: Transforms):
    """Rotations `(*b, J, 3, 3)` and translations `(*b, J, 3)` of the skinning matrices."""
    return _skinning_rt(mesh, *_world(mesh, transforms))


def _skinning_rt(mesh: Mesh, r_world, p_world):
    ib = mesh.inverse_bind.astype(r_world.dtype)
    a = _apply_rows(r_world, ib[:, :3, :3])
    t = _apply_rows(r_world, ib[:, :3, 3:])[..., 0] + p_world
    return a, t


def _bind_local(mesh: Mesh, dtype, vertices, bones):
    """Bind-pose positions and normals of `vertices` in the frames of `bones` (index arrays that
    broadcast together to `shape`; returns `(*shape, 3)` each): `inverse_bind[bones] @ [v; 1]`
    and its rotation applied to the normal. Skinning these local points by world transforms
    `[R | p]` is skinning by `[R | p] @ inverse_bind`, without forming that product per frame."""
    ib = mesh.inverse_bind.astype(dtype)[bones]
    v = mesh.vertices.astype(dtype)[vertices]
    n = mesh.normals.astype(dtype)[vertices]
    local = sum(ib[..., :3, c] * v[..., c, None] for c in range(3)) + ib[..., :3, 3]
    normal = sum(ib[..., :3, c] * n[..., c, None] for c in range(3))
    return local, normal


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


def _by_chunks(fn, *args, out=None, size: int | None = None, offset=0):
    """`fn` over the leading (frame) axis of `args` (arrays or pytrees) in chunks of `size`
    (`CHUNK_FRAMES`), each result written in place into full-length buffers (`out`, else zeros),
    at `offset` along their second (vertex) axis when the results cover only some vertices.

    Each chunk's intermediates stay in cache; without this the final (V, frames, 3) ->
    (frames, V, 3) transposes of a long clip run at memory speed and dominate. The last chunk
    overlaps the one before instead of being padded, so nothing is copied at the end.
    """
    size = size or CHUNK_FRAMES
    n = jax.tree.leaves(args)[0].shape[0]

    def write(outs, new, f0):
        def put(o, y):
            at = (jnp.asarray(f0, jnp.int32), jnp.asarray(offset, jnp.int32))
            at += (jnp.int32(0),) * (o.ndim - 2)
            return jax.lax.dynamic_update_slice(o, y.astype(o.dtype), at)

        return jax.tree.map(put, outs, new)

    if n <= size:
        res = fn(*args)
        # written into `out` all the same, so a donated buffer is reused
        return res if out is None else write(out, res, 0)

    def take(f0):
        return jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, f0, size), args)

    if out is None:
        shapes = jax.eval_shape(lambda a: fn(*a), take(0))
        out = jax.tree.map(lambda s: jnp.zeros((n, *s.shape[1:]), s.dtype), shapes)

    def step(c, outs):
        f0 = jnp.minimum(c * size, n - size)  # the last chunk overlaps, never pads
        return write(outs, fn(*take(f0)), f0)

    return jax.lax.fori_loop(0, -(-n // size), step, out)


def _flatten(*xs):
    batch = xs[0].shape[:-3]
    n = math.prod(batch)
    return batch, [x.reshape(n, *x.shape[len(batch) :]) for x in xs]


def _flat_out(out, n: int, nv: int):
    """`out` buffers `(*batch, V, 3)` (one array, or a pair with normals) as `(n, V, 3)`."""
    if out is None:
        return None
    return jax.tree.map(lambda o: o.reshape(n, nv, 3), out)


def _lbs_chunked(make_blend, mesh: Mesh, a, t, normals: bool, out=None):
    """A per-chunk blend `make_blend(mesh, J, dtype, normals)` run over every frame of `(a, t)`
    (any batch shape), into `out` if given."""
    batch, (a, t) = _flatten(a, t)
    blend = make_blend(mesh, a.shape[1], a.dtype, normals)
    res = _by_chunks(blend, a, t, out=_flat_out(out, a.shape[0], mesh.num_vertices))
    return jax.tree.map(lambda y: y.reshape(*batch, mesh.num_vertices, 3), res)


def _weighted_columns(w, local, normal):
    """Product inputs `(..., 4 n)` and `(..., 3 n)` from weights `(..., n)` and bind-local points
    and normals `(..., n, 3)`: column `(j, c)` is `w_j [local_j; 1]_c` (`w_j normal_j`)."""
    ones = jnp.ones((*local.shape[:-1], 1), local.dtype)
    x = w[..., None] * jnp.concatenate([local, ones], axis=-1)
    return x.reshape(*w.shape[:-1], -1), (w[..., None] * normal).reshape(*w.shape[:-1], -1)


def _dense_blend(mesh: Mesh, nj: int, dtype, normals: bool):
    """The dense blend of one chunk of frames: world `(r, p)` -> vertices `(b, V, 3)`."""
    nv = mesh.num_vertices
    local, normal = _bind_local(mesh, dtype, jnp.arange(nv)[:, None], jnp.arange(nj)[None, :])
    x, xn = _weighted_columns(_dense_weights(mesh, dtype), local, normal)  # (V, 4J), (V, 3J)

    def blend(r, p):
        b = r.shape[0]
        m = jnp.concatenate([r, p[..., None]], axis=-1)  # (b, J, 3, 4): rows i, columns c
        m = jnp.transpose(m, (1, 3, 0, 2)).reshape(nj * 4, b * 3)  # (J c, b i)
        out = jnp.matmul(x, m, precision=_HIGHEST).reshape(nv, b, 3).transpose(1, 0, 2)
        if not normals:
            return out
        mn = jnp.transpose(r, (1, 3, 0, 2)).reshape(nj * 3, b * 3)
        nrm = jnp.matmul(xn, mn, precision=_HIGHEST).reshape(nv, b, 3).transpose(1, 0, 2)
        return out, _unit(nrm)

    return blend


def _block_inputs(mesh: Mesh, dtype):
    """The product inputs of every block `(parts, blocks, size, 4 cap)` (normals': `3 cap`), and
    whether every influence of every vertex is among its block's bones (if not, the plan was
    made for other influences)."""
    blk = mesh.blocks
    sv = blk.vertex  # (parts, blocks, size)
    match = mesh.influences[sv][..., None] == blk.bones[:, :, None, None, :]  # (.., size, K, cap)
    w = jnp.where(blk.live[..., None], mesh.weights[sv].astype(dtype), 0)
    wb = jnp.sum(jnp.where(match, w[..., None], 0), axis=-2)  # (parts, blocks, size, cap)
    covered = jnp.all(jnp.any(match, axis=-1) | ~blk.live[..., None])
    bones = jnp.maximum(blk.bones, 0)  # unused bone slots have zero weight
    local, normal = _bind_local(mesh, dtype, sv[..., None], bones[:, :, None, :])
    x, xn = _weighted_columns(wb, local, normal)
    return x, xn, bones, covered


def _lbs_blocks(mesh: Mesh, r, p, normals: bool, out=None):
    """Blocked LBS: for each part of the mesh, for each chunk of frames, one batched product
    over the part's blocks, put back in vertex order while in cache and written in place."""
    batch, (r, p) = _flatten(r, p)
    n, nj = r.shape[:2]
    dtype = jnp.result_type(r.dtype, p.dtype)
    r, p = r.astype(dtype), p.astype(dtype)
    blk = mesh.blocks
    nparts, nb, size = blk.vertex.shape
    cap = blk.bones.shape[-1]
    nv = mesh.num_vertices
    x, xn, bones, covered = _block_inputs(mesh, dtype)
    # the matrices with their columns first: (frames, J, 4 columns, 3 rows)
    m = jnp.transpose(jnp.concatenate([r, p[..., None]], axis=-1), (0, 1, 3, 2))

    def tile(x, bones, slot, mc, k):  # one part, one chunk of b frames: (b, part_size, 3)
        b = mc.shape[0]
        mc = jnp.transpose(mc, (1, 2, 0, 3)).reshape(nj, k, b * 3)[bones]
        y = jnp.einsum("nvk,nkf->nvf", x, mc.reshape(nb, cap * k, b * 3), precision=_HIGHEST)
        return y.reshape(nb * size, b, 3)[slot].transpose(1, 0, 2)

    def part_loop(i, outs):
        xi, xni, bi, si = x[i], xn[i], bones[i], blk.slot[i]

        def chunk(mc):
            new = (tile(xi, bi, si, mc, 4),)
            return (*new, _unit(tile(xni, bi, si, mc[:, :, :3], 3))) if normals else new

        return _by_chunks(chunk, m, out=outs, offset=blk.start[i])

    outs = _flat_out(out, n, nv)
    if outs is None:
        outs = tuple(jnp.zeros((n, nv, 3), dtype) for _ in range(2 if normals else 1))
    elif not normals:
        outs = (outs,)
    # a plan made for other influences (the mesh edited after planning) must not skin silently
    # wrong; checked on the small block inputs, so the output is still written in place
    stale = (
        f"mesh {mesh.name!r}: its block plan (Mesh.blocks) was made for other influences; "
        "rebuild the mesh, call mesh.with_blocks(), or pass layout='dense'"
    )
    x = eqx.error_if(x, ~covered, stale)
    if n:
        res = jax.lax.fori_loop(0, nparts, part_loop, tuple(outs))
    else:  # nothing to skin; the (empty) outputs still carry the check
        res = tuple(eqx.error_if(o, ~covered, stale) for o in outs)
    res = tuple(y.reshape(*batch, nv, 3) for y in res)
    return res if normals else res[0]


def _sparse_blend(mesh: Mesh, nj: int, dtype, normals: bool):
    """The gather blend of one chunk of frames, `(a, t) -> vertices (b, V, 3)`."""
    nv = mesh.num_vertices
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

    return blend


def _unit(v):
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    tiny = jnp.finfo(v.dtype).tiny
    return v / jnp.sqrt(jnp.where(n2 > tiny, n2, 1.0))


LAYOUTS = ("blocks", "dense", "gather")


def _layout(mesh: Mesh, layout: str | None) -> str:
    if layout is None:
        if mesh.blocks is not None:
            layout = "blocks"
        else:
            layout = "dense" if len(mesh.bones) <= DENSE_MAX_BONES else "gather"
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS} or None, got {layout!r}")
    if layout == "blocks" and mesh.blocks is None:
        raise ValueError(f"mesh {mesh.name!r} has no block plan; make one with mesh.with_blocks()")
    if layout == "blocks" and mesh.blocks.num_vertices != mesh.num_vertices:
        raise ValueError(
            f"mesh {mesh.name!r} has {mesh.num_vertices} vertices but its block plan "
            f"(Mesh.blocks) was made for {mesh.blocks.num_vertices}; rebuild the mesh, call "
            "mesh.with_blocks(), or pass layout='dense'"
        )
    return layout


def _result_dtype(transforms: Transforms):
    return jnp.result_type(transforms.rotations.dtype, transforms.positions.dtype)


def _check_out(out, shape, dtype, normals: bool):
    """`out` (a pair as a tuple with normals), or ValueError unless it holds buffers of `shape`
    and `dtype`."""
    if out is None:
        return None
    if normals and not (isinstance(out, tuple | list) and len(out) == 2):
        raise ValueError("with normals=True, out must be a pair (vertices, normals) of buffers")
    if not normals and isinstance(out, tuple | list):
        raise ValueError("with normals=False, out must be one buffer, not a sequence")
    bufs = out if normals else (out,)
    for o in bufs:
        if tuple(o.shape) != tuple(shape) or o.dtype != dtype:
            raise ValueError(
                f"out buffer must be {tuple(shape)} {jnp.dtype(dtype).name}, "
                f"got {tuple(o.shape)} {jnp.dtype(o.dtype).name}"
            )
    return tuple(out) if normals else out


def linear_blend(
    mesh: Mesh,
    transforms: Transforms,
    *,
    normals: bool = False,
    layout: str | None = None,
    out=None,
):
    """Linear blend skinning of `mesh` by world `transforms` (any batch shape).

    **Arguments:**
    - `mesh`; `transforms` from `fk` with batch `*batch`.
    - `normals`: also return skinned unit normals.
    - `layout`: `"blocks"`, `"dense"` or `"gather"` (see the module docstring); `None` takes
      blocks when the mesh has a plan (`Mesh.blocks`), else dense up to `DENSE_MAX_BONES` linked
      bones, else gather.
    - `out`: a buffer `(*batch, V, 3)` of the result's dtype (with `normals`, a pair) to write
      into. Donate it at your `jax.jit` boundary (`donate_argnums`) and the result reuses its
      memory; a long clip then skips allocating (and the OS zeroing) a fresh output.

    **Returns:** vertices `(*batch, V, 3)`, or `(vertices, normals)` when `normals`.
    """
    layout = _layout(mesh, layout)
    shape = (*transforms.rotations.shape[:-2], mesh.num_vertices, 3)
    out = _check_out(out, shape, _result_dtype(transforms), normals)
    if layout == "gather":
        return _lbs_chunked(_sparse_blend, mesh, *_rigid(mesh, transforms), normals, out)
    if layout == "dense":
        return _lbs_chunked(_dense_blend, mesh, *_world(mesh, transforms), normals, out)
    return _lbs_blocks(mesh, *_world(mesh, transforms), normals, out)


def dual_quaternion(mesh: Mesh, transforms: Transforms, *, normals: bool = False, out=None):
    """Dual-quaternion skinning of `mesh` by world `transforms` (any batch shape).

    **Arguments:** as `linear_blend` (but no `layout`).
    **Returns:** vertices `(*batch, V, 3)`, or `(vertices, normals)` when `normals`.
    """
    shape = (*transforms.rotations.shape[:-2], mesh.num_vertices, 3)
    out = _check_out(out, shape, _result_dtype(transforms), normals)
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
        r = planar_multiply(qwp, qip)  # skinning rotation, (J, b) planes
        ti = tuple(ib[:, c, 3][:, None] for c in range(3))
        rot_ti = planar_rotate(qwp, ti)
        t = tuple(pwp[c] + rot_ti[c] for c in range(3))
        d = planar_multiply((jnp.zeros_like(t[0]), *t), r)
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
        p = planar_rotate(c0, tuple(v[c] for c in range(3)))
        out = jnp.stack([p[c] + trans[c] for c in range(3)], axis=-1).transpose(1, 0, 2)
        if not normals:
            return out
        nr = planar_rotate(c0, tuple(nrm0[c] for c in range(3)))
        return out, jnp.stack(nr, axis=-1).transpose(1, 0, 2)

    res = _by_chunks(blend, qw.reshape(n, -1, 4), pw.reshape(n, -1, 3), out=_flat_out(out, n, nv))
    return jax.tree.map(lambda y: y.reshape(*batch, nv, 3), res)


_METHODS = ("lbs", "dqs")


def _skin_pose(skeleton, mesh, pose, method, normals, layout, out=None):
    tr = fk(skeleton, pose)
    if method == "lbs":
        return linear_blend(mesh, tr, normals=normals, layout=layout, out=out)
    return dual_quaternion(mesh, tr, normals=normals, out=out)


def _skin(args, out):
    skeleton, mesh, pose, method, normals, layout, batch_size = args
    if batch_size is None or not pose.batch_shape or pose.batch_shape[0] <= batch_size:
        return _skin_pose(skeleton, mesh, pose, method, normals, layout, out)
    # FK and skinning of `batch_size` frames at a time, each written in place into the output
    return _by_chunks(
        lambda p: _skin_pose(skeleton, mesh, p, method, normals, layout),
        pose,
        out=out,
        size=batch_size,
    )


_skin_jit = eqx.filter_jit(_skin)
_skin_into = eqx.filter_jit(_skin, donate="all-except-first")


def skin(
    skeleton: Skeleton,
    mesh: Mesh,
    pose: Pose | Motion,
    *,
    method: str = "lbs",
    normals: bool = False,
    layout: str | None = None,
    batch_size: int | None = None,
    out=None,
):
    """Skin `mesh` by a pose (any batch shape) or every frame of a motion; jitted.

    **Arguments:**
    - `skeleton`, `mesh`: the mesh must be linked to this skeleton's bones.
    - `pose`: a `Pose` with batch `*batch`, or a `Motion` (frames are the batch).
    - `method`: `"lbs"` (linear blend) or `"dqs"` (dual quaternion).
    - `normals`: also return skinned unit normals.
    - `layout`: LBS layout, see `linear_blend`.
    - `batch_size`: frames per step (FK and skinning of that many frames at a time, along the
      leading axis) to bound memory; `None` does all frames at once.
    - `out`: a buffer of the result's shape and dtype (with `normals`, a pair), donated: the
      result is written into its memory and `out` must not be used again. Reusing the previous
      result as `out` when streaming chunks of a clip skips allocating a fresh output.

    **Returns:** vertices `(*batch, V, 3)` (`(frames, V, 3)` for a motion), or
    `(vertices, normals)` when `normals`.
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if method == "lbs":
        _layout(mesh, layout)
    if isinstance(pose, Motion):
        pose = pose.pose
    if pose.num_bones != skeleton.num_bones:
        raise ValueError(
            f"pose has {pose.num_bones} bones but the skeleton has {skeleton.num_bones}"
        )
    if batch_size is not None and batch_size < 1:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    args = (skeleton, mesh, pose, method, normals, layout, batch_size)
    if out is None:
        return _skin_jit(args, None)
    dtype = jax.eval_shape(fk, skeleton, pose).positions.dtype  # FK's own promotion
    out = _check_out(out, (*pose.batch_shape, mesh.num_vertices, 3), dtype, normals)
    return _skin_into(args, out)
