"""Plain meshes through trimesh (OBJ, PLY, STL, OFF, static GLB), and characters by suffix.

- `load_mesh` / `save_mesh`: static triangle meshes; with a skeleton, `load_mesh` binds the
  mesh rigidly to one bone (a prop in a hand).
- `load_character` / `save_character`: any of BVH, .ikf (+ .ikm beside it), glTF/GLB, chosen
  by suffix; what `jaxik convert` uses.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._atomic import atomic_write
from ..mesh import Character, Mesh, rest_world_transforms, vertex_normals
from ..skeleton import Skeleton
from ._binary import FormatError

__all__ = [
    "load_mesh",
    "save_mesh",
    "load_character",
    "save_character",
    "CHARACTER_SUFFIXES",
    "MESH_SUFFIXES",
]

CHARACTER_SUFFIXES = (".bvh", ".ikf", ".gltf", ".glb")
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")


def load_mesh(
    path: str | os.PathLike, skeleton: Skeleton | None = None, bone: str | int = 0
) -> Mesh | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a static triangle mesh (all geometry of a scene, in world coordinates).

    **Arguments:** `path` (any format trimesh reads: .obj, .ply, .stl, .off, .glb, ...);
    `skeleton` and `bone`: when a skeleton is given, the mesh is returned as a `Mesh` bound
    rigidly to `bone`, its vertices taken as world coordinates at the skeleton's rest pose.
    **Returns:** `(vertices (V, 3), faces (F, 3), normals (V, 3))` as numpy arrays, or a `Mesh`.
    **Raises:** `FormatError` if trimesh cannot read a triangle mesh from the file.
    """
    import trimesh

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for malformed files
        raise FormatError(f"trimesh cannot read it ({type(e).__name__}: {e})", path=path) from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise FormatError("no triangles in the file", path=path)
    v = np.asarray(loaded.vertices, dtype=np.float64)
    f = np.asarray(loaded.faces, dtype=np.int64)
    n = vertex_normals(v, f)
    if skeleton is None:
        return v, f, n
    b = skeleton.index(bone)
    inv = np.linalg.inv(rest_world_transforms(skeleton)[b])[None]
    nv = len(v)
    return Mesh(v, f, np.zeros((nv, 1), np.int64), np.ones((nv, 1)), (b,), inv, n, path.stem)


def save_mesh(
    path: str | os.PathLike,
    mesh: Mesh | tuple[np.ndarray, np.ndarray],
    vertices: np.ndarray | None = None,
) -> Path:
    """Write a static triangle mesh through trimesh (format from the suffix), atomically.

    **Arguments:** `path`; `mesh` a `Mesh` or `(vertices, faces)`; `vertices` (optional)
    replaces the mesh's vertices, e.g. one frame of `jaxik.skinning.skin`.
    **Returns:** the path written.
    """
    import trimesh

    path = Path(path)
    if isinstance(mesh, Mesh):
        v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    else:
        v, f = (np.asarray(x) for x in mesh)
    if vertices is not None:
        v = np.asarray(vertices)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    suffix = path.suffix.lower().lstrip(".")
    if not suffix:
        raise ValueError(f"{path}: no suffix to choose a mesh format from")
    tm = trimesh.Trimesh(vertices=np.asarray(v, dtype=np.float64), faces=f, process=False)
    data = tm.export(file_type=suffix)
    if isinstance(data, str):
        data = data.encode("utf-8")
    return atomic_write(path, bytes(data))


def _ikm_beside(path: Path) -> Path:
    return path.with_suffix(".ikm")


def _character_suffix(path: Path, verb: str) -> str:
    """`path`'s lower-case suffix, or a ValueError naming the suffixes characters use."""
    suffix = path.suffix.lower()
    if suffix not in CHARACTER_SUFFIXES:
        raise ValueError(
            f"{path}: cannot {verb} {suffix or 'files without a suffix'!r}; "
            f"use one of {', '.join(CHARACTER_SUFFIXES)}"
        )
    return suffix


def load_character(path: str | os.PathLike, *, fps: float | None = None) -> Character:
    """Read a character from .bvh, .ikf (with the .ikm of the same stem, if any), .gltf or .glb.

    **Arguments:** `path`; `fps` resampling rate for glTF animations (see `load_gltf`).
    **Returns:** a `Character`; a BVH file's motion is named after the file.
    """
    path = Path(path)
    suffix = _character_suffix(path, "read")
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    if suffix == ".bvh":
        from .bvh import load_bvh

        skeleton, motion = load_bvh(path)
        return Character(skeleton, (), {path.stem: motion}, name=path.stem)
    if suffix == ".ikf":
        from .ikf import load_ikf
        from .ikm import load_ikm

        char = load_ikf(path)
        mesh_path = _ikm_beside(path)
        if mesh_path.exists():
            meshes = load_ikm(mesh_path, char.skeleton)
            return Character(
                char.skeleton, meshes, char.animations, char.up_axis, char.unit, char.name
            )
        return char
    from .gltf import load_gltf

    return load_gltf(path, fps=fps)


def save_character(
    path: str | os.PathLike, character: Character, *, animation: str | None = None
) -> list[Path]:
    """Write a character as .bvh, .ikf (+ .ikm when it has meshes), .gltf or .glb.

    BVH and .ikf hold one motion: `animation` picks it (default the first; the rest pose as
    a single frame when there is none). glTF holds them all.
    **Returns:** the paths written.
    """
    from ..mesh import rest_pose
    from ..pose import Motion, Pose

    path = Path(path)
    suffix = _character_suffix(path, "write")
    if suffix in (".gltf", ".glb"):
        from .gltf import save_gltf

        return [save_gltf(path, character)]
    sk = character.skeleton
    if character.animations:
        name = animation or next(iter(character.animations))
        motion = character.animation(name)
    else:
        name = animation or "rest"
        rest = rest_pose(sk)
        motion = Motion(Pose(rest.root_position[None], rest.rotations[None]), 30.0)
    if suffix == ".bvh":
        from .bvh import save_bvh

        save_bvh(path, sk, motion)
        return [path]
    from .ikf import save_ikf
    from .ikm import save_ikm

    out = [
        save_ikf(
            path,
            sk,
            motion,
            up_axis=character.up_axis,
            unit=character.unit,
            name=character.name,
            animation_name=name,
        )
    ]
    if character.meshes:
        out.append(save_ikm(_ikm_beside(path), character.meshes, sk))
    return out
