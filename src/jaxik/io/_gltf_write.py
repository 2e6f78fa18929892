"""Writing glTF: a skeleton, skinned meshes and motions as one JSON document and one binary
buffer, packed as .glb or as .gltf with the buffer embedded."""

from __future__ import annotations

import base64
import json
import struct
from collections.abc import Mapping, Sequence

import numpy as np

from ..mesh import Mesh, rest_world_transforms
from ..pose import Motion
from ..skeleton import Skeleton
from ._gltf_container import CHUNK_BIN, CHUNK_JSON, COMPONENTS, GLB_MAGIC, TYPES, unit_rows


class Builder:
    """Accessors and buffer views over one growing, 4-byte aligned binary buffer."""

    def __init__(self):
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(
        self,
        data: np.ndarray,
        ctype: int,
        atype: str,
        *,
        target: int | None = None,
        minmax=False,
        normalized=False,
    ) -> int:
        data = np.ascontiguousarray(data, dtype=np.dtype(COMPONENTS[ctype]).newbyteorder("<"))
        while len(self.blob) % 4:
            self.blob.append(0)
        view = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": data.nbytes}
        if target is not None:
            view["target"] = target
        self.blob.extend(data.tobytes())
        self.views.append(view)
        ncomp = TYPES[atype]
        acc = {
            "bufferView": len(self.views) - 1,
            "componentType": ctype,
            "count": data.size // ncomp,
            "type": atype,
        }
        if normalized:
            acc["normalized"] = True
        if minmax:
            flat = data.reshape(-1, ncomp)
            conv = float if ctype == 5126 else int
            acc["min"] = [conv(x) for x in flat.min(axis=0)]
            acc["max"] = [conv(x) for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _xyzw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def _weights32(infl: np.ndarray, w: np.ndarray):
    """4 (or 8) influences per vertex sorted by weight, float32 weights summing to one."""
    k = infl.shape[1]
    width = 4 if k <= 4 else 8
    if k > 8:
        order = np.argsort(-w, axis=1)[:, :8]
        infl, w = np.take_along_axis(infl, order, 1), np.take_along_axis(w, order, 1)
        w = w / w.sum(axis=1, keepdims=True)
        k = 8
    order = np.argsort(-w, axis=1, kind="stable")
    infl, w = np.take_along_axis(infl, order, 1), np.take_along_axis(w, order, 1)
    ji = np.zeros((len(w), width), np.int64)
    wi = np.zeros((len(w), width))
    ji[:, :k], wi[:, :k] = infl, w
    # merge duplicate joints, zero-weight slots point at joint 0 (the validator's rules)
    for a in range(width):
        for b in range(a + 1, width):
            dup = (ji[:, a] == ji[:, b]) & (wi[:, b] > 0) & (wi[:, a] > 0)
            wi[dup, a] += wi[dup, b]
            wi[dup, b] = 0
    ji[wi <= 0] = 0
    w32 = (wi / wi.sum(axis=1, keepdims=True)).astype(np.float32)
    w32[:, 0] += np.float32(1.0) - w32.sum(axis=1, dtype=np.float32)
    return ji, w32


def encode(
    skeleton: Skeleton, anims: Mapping[str, Motion], meshes: Sequence[Mesh], *, glb: bool
) -> bytes:
    """The bytes of a .glb (`glb=True`) or .gltf file; see `jaxik.io.gltf.save_gltf`."""
    nb = skeleton.num_bones
    off = np.asarray(skeleton.offsets, dtype=np.float64)
    rest = np.asarray(skeleton.rest_rotations, dtype=np.float64)
    children = [[] for _ in range(nb)]
    for i, p in enumerate(skeleton.parents):
        if p >= 0:
            children[p].append(i)
    buf = Builder()
    nodes = []
    for i in range(nb):
        nd: dict = {"name": skeleton.names[i]}
        if np.any(off[i] != 0):
            nd["translation"] = [float(x) for x in off[i].astype(np.float32)]
        q = _xyzw(rest[i]).astype(np.float32)
        if np.any(q != np.array([0, 0, 0, 1], np.float32)):
            nd["rotation"] = [float(x) for x in q]
        if children[i]:
            nd["children"] = children[i]
        nodes.append(nd)
    rest_world = rest_world_transforms(skeleton)
    skins, gl_meshes, scene_nodes = [], [], [0]
    if not meshes:
        ibm = np.linalg.inv(rest_world).transpose(0, 2, 1).reshape(nb, 16)
        skins.append(
            {
                "joints": list(range(nb)),
                "skeleton": 0,
                "inverseBindMatrices": buf.add(ibm, 5126, "MAT4"),
                "name": "armature",
            }
        )
    for k, mesh in enumerate(meshes):
        mesh.check(skeleton)
        v = np.asarray(mesh.vertices, dtype=np.float32)
        n = np.asarray(mesh.normals, dtype=np.float64)
        n = unit_rows(n).astype(np.float32)
        faces = np.asarray(mesh.faces)
        ji, wi = _weights32(np.asarray(mesh.influences), np.asarray(mesh.weights, dtype=np.float64))
        jtype = 5121 if len(mesh.bones) <= 256 else 5123
        attrs = {
            "POSITION": buf.add(v, 5126, "VEC3", target=34962, minmax=True),
            "NORMAL": buf.add(n, 5126, "VEC3", target=34962),
        }
        for s in range(ji.shape[1] // 4):
            attrs[f"JOINTS_{s}"] = buf.add(ji[:, 4 * s : 4 * s + 4], jtype, "VEC4", target=34962)
            attrs[f"WEIGHTS_{s}"] = buf.add(wi[:, 4 * s : 4 * s + 4], 5126, "VEC4", target=34962)
        itype = 5123 if mesh.num_vertices < 65535 else 5125
        prim = {
            "attributes": attrs,
            "indices": buf.add(faces.reshape(-1), itype, "SCALAR", target=34963),
            "mode": 4,
        }
        gl_meshes.append({"name": mesh.name, "primitives": [prim]})
        ibm = np.asarray(mesh.inverse_bind, dtype=np.float64).transpose(0, 2, 1).reshape(-1, 16)
        skins.append(
            {
                "joints": list(mesh.bones),
                "skeleton": 0,
                "inverseBindMatrices": buf.add(ibm, 5126, "MAT4"),
                "name": f"{mesh.name}_skin",
            }
        )
        nodes.append({"name": mesh.name, "mesh": k, "skin": k})
        scene_nodes.append(len(nodes) - 1)
    gl_anims = []
    for name, motion in anims.items():
        pose = motion.pose
        rot = np.asarray(pose.rotations, dtype=np.float64)
        if rot.ndim != 3 or rot.shape[1] != nb:
            raise ValueError(
                f"animation {name!r} has rotations of shape {rot.shape}, expected (frames, {nb}, 4)"
            )
        frames = rot.shape[0]
        times = (np.arange(frames) / motion.fps).astype(np.float32)
        t_acc = buf.add(times, 5126, "SCALAR", minmax=True)
        samplers: list[dict] = []
        channels: list[dict] = []

        def channel(node, what, values, atype, samplers=samplers, channels=channels, t_acc=t_acc):
            out = buf.add(values.astype(np.float32), 5126, atype)
            samplers.append({"input": t_acc, "output": out, "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": what}})

        channel(0, "translation", np.asarray(pose.root_position, dtype=np.float64), "VEC3")
        q = _xyzw(rot)
        # consecutive keys on the same hemisphere, so any slerp takes the short way
        flip = np.cumsum(np.sum(q[1:] * q[:-1], -1) < 0, axis=0) % 2 == 1
        q[1:][flip] *= -1
        for i in range(nb):
            channel(i, "rotation", q[:, i], "VEC4")
        if pose.translations is not None:
            tr = np.asarray(pose.translations, dtype=np.float64)
            for i in range(1, nb):
                channel(i, "translation", tr[:, i], "VEC3")
        gl_anims.append(
            {
                "name": str(name),
                "samplers": samplers,
                "channels": channels,
                "extras": {"fps": float(motion.fps)},
            }
        )
    doc: dict = {
        "asset": {"version": "2.0", "generator": "jaxik"},
        "scene": 0,
        "scenes": [{"nodes": scene_nodes}],
        "nodes": nodes,
    }
    if gl_meshes:
        doc["meshes"] = gl_meshes
    if skins:
        doc["skins"] = skins
    if gl_anims:
        doc["animations"] = gl_anims
    while len(buf.blob) % 4:
        buf.blob.append(0)
    doc["accessors"] = buf.accessors
    doc["bufferViews"] = buf.views
    if glb:
        doc["buffers"] = [{"byteLength": len(buf.blob)}]
        js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
        js += b" " * (-len(js) % 4)
        total = 12 + 8 + len(js) + 8 + len(buf.blob)
        data = b"".join(
            [
                struct.pack("<4sII", GLB_MAGIC, 2, total),
                struct.pack("<II", len(js), CHUNK_JSON),
                js,
                struct.pack("<II", len(buf.blob), CHUNK_BIN),
                bytes(buf.blob),
            ]
        )
    else:
        uri = "data:application/octet-stream;base64," + base64.b64encode(bytes(buf.blob)).decode(
            "ascii"
        )
        doc["buffers"] = [{"byteLength": len(buf.blob), "uri": uri}]
        data = json.dumps(doc, indent=1).encode("utf-8")
    return data
