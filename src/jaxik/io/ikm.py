"""The `.ikm` mesh file (Ju & Im 2008, Fig. 5): MESH COUNT, then per mesh its LINKED BONE
INFORMATION (linked bones with inverse bind matrices, per-vertex bone slots and weights) and
MESH INFORMATION (vertices, normals, faces). Binary, little-endian, versioned; the byte layout
is in docs/formats.md. Reading validates every field (`FormatError` with field and offset);
writing is atomic; data round-trips bit for bit.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .._atomic import atomic_write
from ..mesh import Mesh, normalize_weights
from ..skeleton import Skeleton
from ._binary import Reader, Writer

__all__ = ["load_ikm", "save_ikm", "IKM_MAGIC", "IKM_VERSION"]

IKM_MAGIC = b"\x89IKM\r\n\x1a\n"
IKM_VERSION = 1


def save_ikm(path: str | os.PathLike, meshes: Mesh | Sequence[Mesh], skeleton: Skeleton) -> Path:
    """Write skinned meshes of `skeleton` as an `.ikm` file, atomically.

    **Arguments:** `path`; `meshes` (one or several, each linked to `skeleton`'s bones);
    `skeleton` (its bone count and the linked bones' names are stored, so a reader can check
    it has the right skeleton). Numbers are float64, or float32 when the first mesh's vertices
    are float32.
    **Returns:** the path written.
    """
    meshes = (meshes,) if isinstance(meshes, Mesh) else tuple(meshes)
    for m in meshes:
        m.check(skeleton)
    dt = np.float32 if meshes and np.asarray(meshes[0].vertices).dtype == np.float32 else np.float64
    w = Writer()
    w.raw(IKM_MAGIC)
    w.u32(IKM_VERSION)
    w.u8(np.dtype(dt).itemsize)
    w.raw(b"\0\0\0")
    w.u32(skeleton.num_bones)
    w.u32(len(meshes))
    for m in meshes:
        w.string(m.name)
        w.u32(m.num_vertices)
        w.u32(m.num_faces)
        w.u32(m.num_influences)
        w.u32(len(m.bones))
        ibm = np.asarray(m.inverse_bind)
        for j, b in enumerate(m.bones):
            w.u32(b)
            w.string(skeleton.names[b])
            w.array(ibm[j], dt)
        w.array(np.asarray(m.influences), np.uint32)
        w.array(np.asarray(m.weights), dt)
        w.array(np.asarray(m.vertices), dt)
        w.array(np.asarray(m.normals), dt)
        w.array(np.asarray(m.faces), np.uint32)
    return atomic_write(path, w.getvalue())


def load_ikm(path: str | os.PathLike, skeleton: Skeleton | None = None) -> tuple[Mesh, ...]:
    """Read the meshes of an `.ikm` file.

    **Arguments:** `path`; `skeleton` (optional): when given, its bone count and the linked
    bones' names must match the file's.
    **Returns:** the meshes; weights that do not sum to one are normalised with a warning.
    **Raises:** `FormatError` naming the field and byte offset (bad magic, unknown version,
    counts that do not fit the file, bone/slot/face indices out of range, negative or
    non-finite weights, non-finite vertices, trailing bytes, a skeleton that does not match);
    `OSError` if the file cannot be read.
    """
    path = Path(path)
    r = Reader(path.read_bytes(), path)
    r.magic(IKM_MAGIC)
    r.version(IKM_VERSION)
    dt = r.scalar_dtype()
    size = np.dtype(dt).itemsize
    at = r.pos
    if r.bytes(3, "header.reserved") != b"\0\0\0":
        raise r.error("header.reserved", "reserved bytes are not 0", at)
    at = r.pos
    nb = r.u32("header.bone_count")
    if skeleton is not None and nb != skeleton.num_bones:
        raise r.error(
            "header.bone_count",
            f"file is for {nb} bones but the skeleton has {skeleton.num_bones}",
            at,
        )
    at = r.pos
    count = r.u32("header.mesh_count")
    if count * 18 > r.remaining:
        raise r.error(
            "header.mesh_count", f"{count} meshes cannot fit in the {r.remaining} bytes left", at
        )
    meshes = []
    for k in range(count):
        f = f"meshes[{k}]"
        name = r.string(f"{f}.name")
        counts = {}
        for what in ("vertex_count", "face_count", "influence_count", "linked_bone_count"):
            counts[what] = (r.pos, r.u32(f"{f}.{what}"))
        nv, nf, ni, nj = (counts[w][1] for w in counts)
        need = nj * (4 + 2 + 16 * size) + nv * ni * (4 + size) + nv * 6 * size + nf * 12
        if need > r.remaining:
            big = max(counts, key=lambda w: counts[w][1])
            raise r.error(
                f"{f}.{big}",
                f"counts (vertices {nv}, faces {nf}, influences {ni}, linked bones {nj}) need at "
                f"least {need} bytes but {r.remaining} remain",
                counts[big][0],
            )
        if nv and ni == 0:
            raise r.error(
                f"{f}.influence_count",
                "vertices need at least one influence",
                counts["influence_count"][0],
            )
        if nj == 0:
            raise r.error(
                f"{f}.linked_bone_count",
                "a mesh must link at least one bone",
                counts["linked_bone_count"][0],
            )
        bones, ibms = [], []
        for j in range(nj):
            jf = f"{f}.linked_bones[{j}]"
            at = r.pos
            b = r.u32(f"{jf}.bone")
            if b >= nb:
                raise r.error(f"{jf}.bone", f"bone index {b} out of range for {nb} bones", at)
            if b in bones:
                raise r.error(f"{jf}.bone", f"bone {b} is linked twice", at)
            at = r.pos
            bname = r.string(f"{jf}.name")
            if skeleton is not None and skeleton.names[b] != bname:
                raise r.error(
                    f"{jf}.name",
                    f"bone {b} is {bname!r} in the file but {skeleton.names[b]!r} in the skeleton",
                    at,
                )
            at = r.pos
            m = r.array(dt, (4, 4), f"{jf}.inverse_bind")
            r.finite(m, f"{jf}.inverse_bind", at)
            bones.append(b)
            ibms.append(m)
        at = r.pos
        infl = r.array(np.uint32, (nv, ni), f"{f}.influences")
        if infl.size and infl.max() >= nj:
            v, c = (int(x) for x in np.argwhere(infl >= nj)[0])
            raise r.error(
                f"{f}.influences[{v}][{c}]",
                f"linked bone slot {int(infl[v, c])} out of range for {nj} linked bones",
                at + 4 * (v * ni + c),
            )
        at = r.pos
        weights = r.array(dt, (nv, ni), f"{f}.weights")
        bad = ~np.isfinite(weights) | (weights < 0)
        if bad.any():
            v, c = (int(x) for x in np.argwhere(bad)[0])
            raise r.error(
                f"{f}.weights[{v}][{c}]",
                f"weight {weights[v, c]} is {'negative' if weights[v, c] < 0 else 'not finite'}",
                at + size * (v * ni + c),
            )
        at = r.pos
        verts = r.array(dt, (nv, 3), f"{f}.vertices")
        r.finite(verts, f"{f}.vertices", at)
        at = r.pos
        normals = r.array(dt, (nv, 3), f"{f}.normals")
        r.finite(normals, f"{f}.normals", at)
        at = r.pos
        faces = r.array(np.uint32, (nf, 3), f"{f}.faces")
        if faces.size and faces.max() >= nv:
            i, c = (int(x) for x in np.argwhere(faces >= nv)[0])
            raise r.error(
                f"{f}.faces[{i}][{c}]",
                f"vertex index {int(faces[i, c])} out of range for {nv} vertices",
                at + 4 * (3 * i + c),
            )
        weights = normalize_weights(weights, f"{path.name}: mesh {name!r}").astype(dt, copy=False)
        meshes.append(
            Mesh(
                verts,
                faces.astype(np.int64),
                infl.astype(np.int64),
                weights,
                bones,
                np.stack(ibms),
                normals,
                name,
            )
        )
    if r.remaining:
        raise r.error("end", f"{r.remaining} unexpected trailing bytes after the last mesh")
    return tuple(meshes)
