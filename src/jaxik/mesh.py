"""Skinned meshes (`Mesh`), characters (`Character`) and a capsule body for bare skeletons.

Convention: a `Mesh` holds its bind-pose vertices and normals in the skeleton's world frame,
per-vertex influences (indices into `mesh.bones`, the skeleton bones the mesh is linked to) with
weights that sum to one, and one inverse bind matrix per linked bone (world -> bone at bind).
The skinning matrix of linked bone `j` in a pose is `T_world_bone[bones[j]] @ inverse_bind[j]`,
the identity at the bind pose. Loaders normalise weights (with a warning) and bring files to
this convention; see docs/formats.md.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from . import _npquat
from ._concrete import require_concrete, traced
from ._skin_blocks import SkinBlocks, plan_blocks
from .pose import Motion, Pose
from .skeleton import Skeleton

__all__ = [
    "Mesh",
    "Character",
    "capsules",
    "rest_pose",
    "rest_world_transforms",
    "vertex_normals",
    "normalize_weights",
]


def rest_pose(skeleton: Skeleton) -> Pose:
    """The rest (bind) pose: rest rotations with the root at its rest position `offsets[0]`.

    `Pose.rest` puts the root at the origin instead; for glTF rigs the root's rest translation
    (its node translation) is kept in `offsets[0]`, so meshes bind in this pose.
    """
    return Pose(skeleton.offsets[0], skeleton.rest_rotations)


def rest_world_transforms(skeleton: Skeleton) -> np.ndarray:
    """World 4x4 matrices `(bones, 4, 4)` of `rest_pose(skeleton)`, in float64 numpy."""
    rot, pos = skeleton.rest_world(root_offset=True)
    world = np.tile(np.eye(4), (skeleton.num_bones, 1, 1))
    world[:, :3, :3] = _npquat.to_matrix(rot)
    world[:, :3, 3] = pos
    return world


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals `(V, 3)` (numpy); isolated vertices get +Z."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = np.zeros_like(v)
    if len(f):
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        for k in range(3):
            np.add.at(n, f[:, k], fn)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    out = np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), 0.0)
    out[norm[:, 0] == 0] = (0.0, 0.0, 1.0)
    return out


def _vertex_normals_traced(vertices: Array, faces: Array) -> Array:
    """`vertex_normals` in JAX, for vertices known only under a trace."""
    v = vertices
    fn = jnp.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = jnp.zeros_like(v)
    for k in range(3):
        n = n.at[faces[:, k]].add(fn)
    norm2 = jnp.sum(n * n, axis=-1, keepdims=True)
    # a safe norm: isolated vertices (zero sum) get +Z, and no NaN reaches a gradient
    unit = n * jax.lax.rsqrt(jnp.where(norm2 > 0, norm2, 1.0))
    return jnp.where(norm2 > 0, unit, jnp.asarray([0.0, 0.0, 1.0], v.dtype))


def normalize_weights(weights: np.ndarray, name: str = "mesh", *, tol: float = 1e-3) -> np.ndarray:
    """Weights scaled to sum to one per vertex, with a warning, when some sums are off by more
    than `tol`; otherwise the weights unchanged (so files round-trip bit for bit).

    A vertex whose weights are all zero gets its whole weight on its first influence.
    """
    w = np.asarray(weights, dtype=np.float64)
    s = w.sum(axis=-1, keepdims=True)
    off = np.abs(s[:, 0] - 1.0) > tol
    if not off.any():
        return np.asarray(weights)
    zero = s[:, 0] <= 0
    warnings.warn(
        f"{name}: {int(off.sum())} of {len(w)} vertices have skin weights summing to "
        f"{float(s.min()):.4g}..{float(s.max()):.4g}, not 1"
        + (f" ({int(zero.sum())} all zero, bound to their first influence)" if zero.any() else "")
        + "; normalised them",
        UserWarning,
        stacklevel=3,
    )
    out = w / np.where(zero[:, None], 1.0, s)
    if zero.any():
        out[zero] = 0.0
        out[zero, 0] = 1.0
    return out


class Mesh(eqx.Module):
    """A triangle mesh skinned to some bones of a skeleton (see the module docstring).

    **Arguments:**
    - `vertices`: `(V, 3)` bind-pose positions in the skeleton's world frame.
    - `faces`: `(F, 3)` vertex indices, counter-clockwise seen from outside.
    - `influences`: `(V, K)` indices into `bones` (K influences per vertex, unused ones with
      weight 0).
    - `weights`: `(V, K)` skin weights, each row summing to one.
    - `bones`: the skeleton bone index of each linked bone (a glTF skin's joints).
    - `inverse_bind`: `(len(bones), 4, 4)` world -> bone matrices at the bind pose.
    - `normals`: `(V, 3)` unit bind-pose normals; computed from the faces when `None`.
    - `name`: a label for messages and files.
    - `blocks`: the blocked LBS layout (`plan_blocks`); `"auto"` plans one where blocks pay,
      `None` keeps dense LBS. The plan reads the influences and weights, so a mesh built from
      traced ones (inside `jit`) must be given its `blocks`.
    """

    vertices: Float[Array, "vertices 3"]
    faces: Int[Array, "faces 3"]
    normals: Float[Array, "vertices 3"]
    influences: Int[Array, "vertices k"]
    weights: Float[Array, "vertices k"]
    inverse_bind: Float[Array, "joints 4 4"]
    blocks: SkinBlocks | None
    bones: tuple[int, ...] = eqx.field(static=True)
    name: str = eqx.field(static=True)

    def __init__(
        self,
        vertices: Float[ArrayLike, "vertices 3"],
        faces: Int[ArrayLike, "faces 3"],
        influences: Int[ArrayLike, "vertices k"],
        weights: Float[ArrayLike, "vertices k"],
        bones: Sequence[int],
        inverse_bind: Float[ArrayLike, "joints 4 4"],
        normals: Float[ArrayLike, "vertices 3"] | None = None,
        name: str = "mesh",
        blocks: SkinBlocks | str | None = "auto",
    ):
        vertices = jnp.asarray(vertices)
        if not jnp.issubdtype(vertices.dtype, jnp.floating):
            vertices = vertices.astype(jnp.result_type(float))
        faces = jnp.asarray(faces, dtype=jnp.int32)
        influences = jnp.asarray(influences, dtype=jnp.int32)
        weights = jnp.asarray(weights, dtype=vertices.dtype)
        inverse_bind = jnp.asarray(inverse_bind, dtype=vertices.dtype)
        bones = tuple(int(b) for b in bones)
        nv = vertices.shape[0]
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"mesh {name!r}: vertices must be (V, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"mesh {name!r}: faces must be (F, 3), got {faces.shape}")
        if influences.ndim != 2 or influences.shape[0] != nv:
            raise ValueError(f"mesh {name!r}: influences must be ({nv}, K), got {influences.shape}")
        if weights.shape != influences.shape:
            raise ValueError(
                f"mesh {name!r}: weights {weights.shape} and influences {influences.shape} differ"
            )
        if not bones:
            raise ValueError(f"mesh {name!r} is linked to no bones")
        if inverse_bind.shape != (len(bones), 4, 4):
            raise ValueError(
                f"mesh {name!r}: inverse_bind must be ({len(bones)}, 4, 4), "
                f"got {inverse_bind.shape}"
            )
        if normals is None:
            if traced(vertices, faces):
                normals = _vertex_normals_traced(vertices, faces)
            else:
                normals = vertex_normals(np.asarray(vertices), np.asarray(faces))
        normals = jnp.asarray(normals, dtype=vertices.dtype)
        if normals.shape != vertices.shape:
            raise ValueError(f"mesh {name!r}: normals {normals.shape} vs vertices {vertices.shape}")
        self.vertices = vertices
        self.faces = faces
        self.normals = normals
        self.influences = influences
        self.weights = weights
        self.inverse_bind = inverse_bind
        if isinstance(blocks, str):
            if blocks != "auto":
                raise ValueError(f"mesh {name!r}: blocks must be a SkinBlocks, 'auto' or None")
            if traced(influences, weights):
                # the layout is a plan made from the values: without them, a dense layout here
                # and a blocked one eagerly would be two different meshes
                raise ValueError(
                    f"mesh {name!r}: the skinning layout is planned from the influences and "
                    "weights, which are traced here (inside jit, grad or vmap); pass "
                    "blocks=jaxik.skinning.plan_blocks(influences, weights, len(bones)) "
                    "made outside, or blocks=None for dense LBS"
                )
            # out-of-range indices are left for `check` (and the loaders) to report
            fits = influences.size == 0 or (
                int(influences.min()) >= 0 and int(influences.max()) < len(bones)
            )
            blocks = plan_blocks(influences, weights, len(bones)) if fits else None
        elif blocks is not None and not isinstance(blocks, SkinBlocks):
            raise ValueError(f"mesh {name!r}: blocks must be a SkinBlocks, 'auto' or None")
        self.bones = bones
        self.name = str(name)
        self.blocks = blocks

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def num_influences(self) -> int:
        return int(self.influences.shape[1])

    def check(self, skeleton: Skeleton) -> None:
        """Raise ValueError naming the first bad value if this mesh does not fit `skeleton`."""
        nb = skeleton.num_bones
        bad = [b for b in self.bones if not 0 <= b < nb]
        if bad:
            raise ValueError(f"mesh {self.name!r} links bone {bad[0]}, out of range for {nb} bones")
        infl = np.asarray(self.influences)
        if infl.size and (infl.min() < 0 or infl.max() >= len(self.bones)):
            raise ValueError(
                f"mesh {self.name!r}: influence index {int(infl.max())} out of range for "
                f"{len(self.bones)} linked bones"
            )
        f = np.asarray(self.faces)
        if f.size and (f.min() < 0 or f.max() >= self.num_vertices):
            raise ValueError(
                f"mesh {self.name!r}: face index {int(f.max())} out of range for "
                f"{self.num_vertices} vertices"
            )

    def astype(self, dtype) -> Mesh:
        return Mesh(
            self.vertices.astype(dtype),
            self.faces,
            self.influences,
            self.weights.astype(dtype),
            self.bones,
            self.inverse_bind.astype(dtype),
            self.normals.astype(dtype),
            self.name,
            self.blocks,
        )

    def with_blocks(
        self, size: int | None = None, cap: int | None = None, part_size: int | None = None
    ) -> Mesh:
        """This mesh with a blocked LBS layout of `size` vertices and `cap` bones per block in
        parts of `part_size` vertices (`plan_blocks`; a plan is made even where dense LBS would
        be cheaper)."""
        plan = plan_blocks(
            self.influences,
            self.weights,
            len(self.bones),
            size=size or 128,
            cap=cap,
            part_size=part_size,
        )
        return eqx.tree_at(lambda m: m.blocks, self, plan, is_leaf=lambda x: x is None)


class Character(eqx.Module):
    """A skeleton with its skinned meshes and named animations (what `load_gltf` returns).

    **Arguments:**
    - `skeleton`: the bone tree (one root; see docs/formats.md for how glTF nodes map to it).
    - `meshes`: skinned meshes linked to `skeleton`'s bones.
    - `animations`: named motions over `skeleton`.
    - `up_axis`: 0, 1 or 2 for X, Y or Z up (glTF is Y up).
    - `unit`: metres per unit, or `None` when the file does not say.
    - `name`: a label, usually the file name.
    """

    skeleton: Skeleton
    meshes: tuple[Mesh, ...]
    animations: dict[str, Motion]
    up_axis: int = eqx.field(static=True)
    unit: float | None = eqx.field(static=True)
    name: str = eqx.field(static=True)

    def __init__(
        self,
        skeleton: Skeleton,
        meshes: Sequence[Mesh] = (),
        animations: Mapping[str, Motion] | Motion | None = None,
        up_axis: int | None = None,
        unit: float | None = None,
        name: str = "character",
    ):
        if isinstance(animations, Motion):
            animations = {"motion": animations}
        animations = dict(animations or {})
        for key, m in animations.items():
            if m.num_frames and m.pose.num_bones != skeleton.num_bones:
                raise ValueError(
                    f"animation {key!r} has {m.pose.num_bones} bones but the skeleton has "
                    f"{skeleton.num_bones}"
                )
        meshes = tuple(meshes)
        for m in meshes:
            m.check(skeleton)
        up = skeleton.up_axis() if up_axis is None else int(up_axis)
        if up not in (0, 1, 2):
            raise ValueError(f"up_axis must be 0, 1 or 2, got {up_axis}")
        self.skeleton = skeleton
        self.meshes = meshes
        self.animations = animations
        self.up_axis = up
        self.unit = None if unit is None else float(unit)
        self.name = str(name)

    @property
    def motion(self) -> Motion:
        """The first animation (`c.skeleton, c.motion`); ValueError naming `c` when it has none."""
        return self.animation()

    def animation(self, name: str | None = None) -> Motion:
        """The animation called `name` (the first one when `None`); ValueError listing names."""
        if not self.animations:
            raise ValueError(f"{self.name} has no animations")
        if name is None:
            return next(iter(self.animations.values()))
        if name not in self.animations:
            raise ValueError(
                f"{self.name} has no animation {name!r}; it has "
                f"{', '.join(map(repr, self.animations))}"
            )
        return self.animations[name]

    def with_body(self, **capsule_options) -> Character:
        """This character, with a capsule body (`capsules`) when it has no mesh."""
        if self.meshes:
            return self
        return Character(
            self.skeleton,
            (capsules(self.skeleton, **capsule_options),),
            self.animations,
            self.up_axis,
            self.unit,
            self.name,
        )


def _capsule(a: np.ndarray, b: np.ndarray, r: float, sections: int, rings: int):
    """Vertices, outward normals and CCW faces of a capsule from `a` to `b` with radius `r`."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    z = axis / length if length > 0 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    phi = 2 * np.pi * np.arange(sections) / sections
    ring_dirs = np.cos(phi)[:, None] * x + np.sin(phi)[:, None] * y
    verts, norms = [a - r * z], [-z]
    # bottom cap rings, then top cap rings (latitudes from the south pole to the north pole)
    lats = [(-np.pi / 2 + np.pi / 2 * k / rings, a) for k in range(1, rings + 1)]
    lats += [(np.pi / 2 * k / rings, b) for k in range(0, rings)]
    for lat, centre in lats:
        n = np.cos(lat) * ring_dirs + np.sin(lat) * z
        verts.extend(centre + r * n)
        norms.extend(n)
    verts.append(b + r * z)
    norms.append(z)
    verts, norms = np.asarray(verts), np.asarray(norms)
    faces = []
    nr = len(lats)
    top = 1 + nr * sections
    for s in range(sections):
        s1 = (s + 1) % sections
        faces.append((0, 1 + s1, 1 + s))
        for k in range(nr - 1):
            i0, i1 = 1 + k * sections, 1 + (k + 1) * sections
            faces.append((i0 + s, i0 + s1, i1 + s1))
            faces.append((i0 + s, i1 + s1, i1 + s))
        last = 1 + (nr - 1) * sections
        faces.append((last + s, last + s1, top))
    return verts, norms, np.asarray(faces, dtype=np.int64)


def capsules(
    skeleton: Skeleton,
    *,
    radius: float | None = None,
    sections: int = 8,
    rings: int = 2,
    name: str = "capsules",
) -> Mesh:
    """A simple body: one capsule per bone segment (parent -> child), rigidly weighted.

    Each segment from a bone to one of its children is a capsule bound with weight 1 to the
    parent bone (which moves both ends); zero-length segments are skipped, and a skeleton with
    no segment gets a sphere at the root. Built at `rest_pose(skeleton)`.

    **Arguments:** `radius`: capsule radius in skeleton units (default: 0.3 x segment length,
    clipped to [0.006, 0.04] x skeleton height); `sections` around, `rings` per cap.
    **Returns:** a `Mesh` linked to every bone, with one influence per vertex.
    """
    require_concrete(
        "capsules", "the bone offsets", "build the mesh outside and pass it in", skeleton
    )
    if sections < 3 or rings < 1:
        raise ValueError(f"need sections >= 3 and rings >= 1, got {sections} and {rings}")
    world = rest_world_transforms(skeleton)
    pos = world[:, :3, 3]
    height = float(np.ptp(pos, axis=0).max()) if skeleton.num_bones > 1 else 1.0
    height = height if height > 0 else 1.0
    verts, norms, faces, infl = [], [], [], []
    count = 0
    for child, parent in enumerate(skeleton.parents):
        if parent < 0:
            continue
        a, b = pos[parent], pos[child]
        length = float(np.linalg.norm(b - a))
        if length <= 1e-6 * height:
            continue
        r = (
            radius
            if radius is not None
            else float(np.clip(0.3 * length, 0.006 * height, 0.04 * height))
        )
        v, n, f = _capsule(a, b, r, sections, rings)
        verts.append(v)
        norms.append(n)
        faces.append(f + count)
        infl.append(np.full(len(v), parent))
        count += len(v)
    if not verts:
        r = radius if radius is not None else 0.05 * height
        v, n, f = _capsule(pos[0], pos[0], r, sections, rings)
        verts, norms, faces, infl = [v], [n], [f], [np.zeros(len(v), dtype=np.int64)]
    bones = tuple(range(skeleton.num_bones))
    inverse_bind = np.linalg.inv(world)
    dtype = skeleton.offsets.dtype
    return Mesh(
        np.concatenate(verts).astype(dtype),
        np.concatenate(faces),
        np.concatenate(infl)[:, None],
        np.ones((count or len(verts[0]), 1), dtype=dtype),
        bones,
        inverse_bind.astype(dtype),
        np.concatenate(norms).astype(dtype),
        name,
    )
