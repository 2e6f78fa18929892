"""Skeleton: bone-tree topology (static, computed once in numpy) plus rest offsets (arrays)."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from . import _npquat

__all__ = ["Skeleton", "tree_levels", "as_array", "close_names", "rig_key"]


def as_array(x) -> Array:
    """`jnp.asarray` that compiles nothing for numpy input: it is cast in numpy to the dtype
    JAX uses (float64 to float32 unless x64 is on) and moved with `jax.device_put`, where
    `jnp.asarray` compiles a small program per shape (measured, jax 0.10), which a library of
    clips of many lengths would pay once per clip."""
    if isinstance(x, np.ndarray | np.generic):
        return jax.device_put(np.asarray(x, jax.dtypes.canonicalize_dtype(x.dtype)))
    return jnp.asarray(x)


_SIDES = {"l": "left", "r": "right", "lft": "left", "rt": "right", "rgt": "right"}


def _words(name: str) -> frozenset[str]:
    """A bone name's words, lower case, sides spelled out: `RightHand`, `Hand_R`,
    `hand.r` and `mixamorig:RightHand` all give {right, hand} (with the prefix's word)."""
    import re

    spaced = re.sub(r"([a-z0-9])([A-Z])", r"\1 \2", name)
    words = [w.lower() for w in re.split(r"[^A-Za-z0-9]+", spaced) if w]
    return frozenset(_SIDES.get(w, w) for w in words)


def close_names(name: str, names: Sequence[str], n: int = 3) -> list[str]:
    """Up to `n` of `names` close to `name`: the same words in another order or convention
    (`Hand_R` for `RightHand`), then close spellings, case aside."""
    import difflib

    words = _words(name)
    same = [x for x in names if words and _words(x) == words]
    same += [x for x in names if words and words < _words(x)]
    lower = {x.lower(): x for x in names}
    spelled = difflib.get_close_matches(name.lower(), list(lower), n=n, cutoff=0.6)
    out = list(dict.fromkeys([*same, *(lower[x] for x in spelled)]))
    return out[:n]


def rig_key(skeleton: Skeleton) -> tuple:
    """What identifies a rig for host-side caches of what follows from its rest pose alone
    (its limbs, its size): names, parents, offsets and rest rotations. A library's clips of
    one rig each load a `Skeleton` of their own, equal under this key."""
    return (
        tuple(skeleton.names),
        tuple(skeleton.parents),
        np.asarray(skeleton.offsets, np.float64).tobytes(),
        np.asarray(skeleton.rest_rotations, np.float64).tobytes(),
    )


def tree_levels(parents: Sequence[int]) -> tuple[tuple[int, ...], ...]:
    """Bone indices grouped by depth (root level first) of a tree stored parents first: the
    one place depth levels are computed (`Skeleton.levels`, FK's plans, the solvers' reduced
    trees)."""
    depth = [0] * len(parents)
    for i, p in enumerate(parents):
        depth[i] = 0 if p < 0 else depth[p] + 1
    out: list[list[int]] = [[] for _ in range(max(depth, default=-1) + 1)]
    for i, d in enumerate(depth):
        out[d].append(i)
    return tuple(tuple(level) for level in out)


def _validate(names: tuple[str, ...], parents: tuple[int, ...]) -> None:
    n = len(names)
    if n == 0:
        raise ValueError("a skeleton needs at least one bone")
    if len(parents) != n:
        raise ValueError(f"{n} bone names but {len(parents)} parent indices")
    seen: dict[str, int] = {}
    for i, name in enumerate(names):
        if not isinstance(name, str) or not name:
            raise ValueError(f"bone {i} has an empty or non-string name {name!r}")
        if name in seen:
            raise ValueError(f"duplicate bone name {name!r} (bones {seen[name]} and {i})")
        seen[name] = i
    roots = [names[i] for i, p in enumerate(parents) if p < 0]
    if len(roots) != 1:
        if not roots:
            raise ValueError("the skeleton has no root (every bone has a parent): a cycle")
        raise ValueError(f"the skeleton has {len(roots)} roots ({', '.join(roots)}); it needs one")
    if parents[0] >= 0:
        raise ValueError(f"the root must be bone 0, but bone 0 {names[0]!r} has a parent")
    for i, p in enumerate(parents):
        if p >= n:
            raise ValueError(f"bone {names[i]!r} has parent index {p}, out of range for {n} bones")
        if p == i:
            raise ValueError(f"bone {names[i]!r} is its own parent (a cycle)")
        if p > i:
            # A parent after its child is either a cycle or an unsorted tree; tell which.
            j, hops = i, 0
            while j >= 0 and hops <= n:
                j, hops = parents[j], hops + 1
            what = "is in a cycle" if hops > n else "comes before its parent"
            raise ValueError(
                f"bone {names[i]!r} {what} ({names[p]!r}, index {p}); "
                "bones must be stored parents before children"
            )


class Skeleton(eqx.Module):
    """A bone tree with rest offsets, stored parents before children.

    Topology (names, parents, End Site flags, depth levels) is static Python data; `offsets`
    and `rest_rotations` are arrays, so they can be differentiated (fit bone lengths) and
    batched. `rest_rotations` are the local rotations of the rest (bind) pose; a `Pose` holds
    full local rotations, so for BVH skeletons (identity rest) the two coincide.

    **Arguments:**
    - `names`: unique bone names.
    - `parents`: parent index per bone, `-1` for the root (bone 0), each parent before its child.
    - `offsets`: `(bones, 3)` translation of each bone from its parent, in the parent's frame.
    - `rest_rotations`: optional `(bones, 4)` wxyz local rotations of the rest pose.
    - `end_sites`: optional flags marking BVH End Sites (leaf bones with no channels).
    - `channels`: optional per-bone BVH channel names as read from a file (e.g.
      `("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")`, `()` for
      End Sites), so that saving keeps the file's layout; `None` for skeletons built in code.
    """

    names: tuple[str, ...] = eqx.field(static=True)
    parents: tuple[int, ...] = eqx.field(static=True)
    offsets: Float[Array, "bones 3"]
    rest_rotations: Float[Array, "bones 4"]
    end_sites: tuple[bool, ...] = eqx.field(static=True)
    levels: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    channels: tuple[tuple[str, ...], ...] | None = eqx.field(static=True)

    def __init__(
        self,
        names: Sequence[str],
        parents: Sequence[int],
        offsets: Float[ArrayLike, "bones 3"],
        rest_rotations: Float[ArrayLike, "bones 4"] | None = None,
        end_sites: Sequence[bool] | None = None,
        channels: Sequence[Sequence[str]] | None = None,
    ):
        names = tuple(str(n) for n in names)
        parents = tuple(int(p) for p in parents)
        _validate(names, parents)
        n = len(names)
        offsets = as_array(offsets)
        if not jnp.issubdtype(offsets.dtype, jnp.floating):
            offsets = offsets.astype(jnp.result_type(float))
        if offsets.shape != (n, 3):
            raise ValueError(f"offsets must have shape ({n}, 3), got {offsets.shape}")
        if rest_rotations is None:
            rest = np.zeros((n, 4), dtype=offsets.dtype)
            rest[:, 0] = 1.0
            rest_rotations = as_array(rest)
        if isinstance(rest_rotations, np.ndarray):
            rest_rotations = as_array(rest_rotations.astype(offsets.dtype, copy=False))
        rest_rotations = jnp.asarray(rest_rotations, dtype=offsets.dtype)
        if rest_rotations.shape != (n, 4):
            raise ValueError(f"rest_rotations must have shape ({n}, 4), got {rest_rotations.shape}")
        ends = tuple(bool(e) for e in end_sites) if end_sites is not None else (False,) * n
        if len(ends) != n:
            raise ValueError(f"end_sites has {len(ends)} flags for {n} bones")
        self.names = names
        self.parents = parents
        self.offsets = offsets
        self.rest_rotations = rest_rotations
        self.end_sites = ends
        self.levels = tree_levels(parents)
        if channels is not None:
            channels = tuple(tuple(str(c) for c in ch) for ch in channels)
            if len(channels) != n:
                raise ValueError(f"channels lists {len(channels)} bones for {n} bones")
        self.channels = channels

    @property
    def num_bones(self) -> int:
        return len(self.names)

    @property
    def depth_order(self) -> tuple[int, ...]:
        """Bone indices sorted by depth (level by level)."""
        return tuple(i for level in self.levels for i in level)

    def index(self, bone: str | int) -> int:
        """Index of a bone given by name or index; ValueError naming close matches otherwise."""
        if isinstance(bone, int | np.integer):
            i = int(bone)
            if not -self.num_bones <= i < self.num_bones:
                raise ValueError(f"bone index {i} is out of range for {self.num_bones} bones")
            return i % self.num_bones
        try:
            return self.names.index(bone)
        except ValueError:
            close = close_names(str(bone), self.names)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ValueError(f"no bone named {bone!r} in this skeleton{hint}") from None

    def children(self, bone: str | int) -> tuple[int, ...]:
        """Indices of the direct children of a bone."""
        i = self.index(bone)
        return tuple(j for j, p in enumerate(self.parents) if p == i)

    def ancestors(self, bone: str | int) -> tuple[int, ...]:
        """Indices from the bone's parent up to the root."""
        out, j = [], self.parents[self.index(bone)]
        while j >= 0:
            out.append(j)
            j = self.parents[j]
        return tuple(out)

    def chain(self, start: str | int, end: str | int) -> tuple[int, ...]:
        """Bone indices from `start` down to its descendant `end`, both included."""
        a, b = self.index(start), self.index(end)
        path = [b]
        while path[-1] != a:
            p = self.parents[path[-1]]
            if p < 0:
                raise ValueError(f"bone {self.names[b]!r} is not a descendant of {self.names[a]!r}")
            path.append(p)
        return tuple(reversed(path))

    def subtree(self, bone: str | int) -> tuple[int, ...]:
        """Indices of a bone and all its descendants, in storage order."""
        i = self.index(bone)
        inside = np.zeros(self.num_bones, dtype=bool)
        inside[i] = True
        for j in range(i + 1, self.num_bones):
            p = self.parents[j]
            inside[j] = p >= 0 and inside[p]
        return tuple(int(j) for j in np.flatnonzero(inside))

    def rest_world(self, *, root_offset: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """World rotations `(bones, 4)` and positions `(bones, 3)` of the rest pose, in float64
        numpy (no compilation, independent of JAX's x64 flag).

        The root sits at the origin (as `Pose.rest` puts it), or at its rest translation
        `offsets[0]` with `root_offset=True` (`mesh.rest_pose`, where glTF rigs bind their
        meshes). Composed level by level, the
        same convention as `jaxik.fk`.
        """
        off = np.asarray(self.offsets, dtype=np.float64)
        rest = _npquat.normalize(np.asarray(self.rest_rotations, dtype=np.float64))
        rot = np.empty_like(rest)
        pos = np.empty_like(off)
        root = self.levels[0]
        rot[list(root)] = rest[list(root)]
        pos[list(root)] = off[list(root)] if root_offset else 0.0
        parents = np.asarray(self.parents)
        for level in self.levels[1:]:
            b = np.asarray(level)
            p = parents[b]
            pos[b] = pos[p] + _npquat.rotate(rot[p], off[b])
            rot[b] = _npquat.multiply(rot[p], rest[b])
        return rot, pos

    def rest_world_positions(self) -> np.ndarray:
        """World positions `(bones, 3)` of the rest pose with the root at the origin (numpy)."""
        return self.rest_world()[1]

    def up_axis(self) -> int:
        """Guess of the up axis (1 for Y, 2 for Z): the larger rest extent of the two."""
        ext = np.ptp(self.rest_world_positions(), axis=0)
        return 2 if ext[2] > 1.2 * ext[1] else 1

    def height(self) -> float:
        """Rest-pose extent along the guessed up axis, in the file's units."""
        return float(np.ptp(self.rest_world_positions()[:, self.up_axis()]))

    def tree(self) -> str:
        """The bone tree as indented text, one bone a line."""
        lines = []
        depth = {b: d for d, level in enumerate(self.levels) for b in level}

        def visit(i: int) -> None:
            tag = " (End Site)" if self.end_sites[i] else ""
            lines.append(f"{'  ' * depth[i]}{self.names[i]}{tag}")
            for c in self.children(i):
                visit(c)

        visit(0)
        return "\n".join(lines)
