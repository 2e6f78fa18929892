"""glTF 2.0 reader and writer, checked against an independent reading of the same files.

The reference side uses pygltflib for the container and JSON, its own accessor decoding and
scipy for rotations, and composes node matrices the plain way (parent @ T R S), so none of
jaxik's own glTF, quaternion or FK code is on the reference side.
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import struct
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pygltflib
import pytest
from scipy.spatial.transform import Rotation, Slerp

from conftest import shared_file
from jaxik.fk import fk
from jaxik.io import FormatError
from jaxik.io.gltf import iter_gltf, load_gltf, save_gltf
from jaxik.mesh import Character, capsules, rest_pose
from jaxik.pose import Motion, Pose
from jaxik.skeleton import Skeleton
from jaxik.skinning import skin

FILES = ["RiggedSimple.glb", "RiggedFigure.glb", "CesiumMan.glb", "Fox.glb", "SimpleSkin.gltf"]
_NP = {
    5120: np.int8,
    5121: np.uint8,
    5122: np.int16,
    5123: np.uint16,
    5125: np.uint32,
    5126: np.float32,
}
_N = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


# ----------------------------------------------------------------------------------------------
# the independent reference


class Raw:
    """A glTF file read with pygltflib and plain numpy/scipy."""

    def __init__(self, path: Path):
        self.g = pygltflib.GLTF2().load(str(path))
        self.buffers = []
        for b in self.g.buffers:
            if b.uri is None:
                self.buffers.append(self.g.binary_blob())
            else:
                self.buffers.append(base64.b64decode(b.uri.split(",", 1)[1]))
        n = len(self.g.nodes)
        self.parent = [-1] * n
        for i, nd in enumerate(self.g.nodes):
            for c in nd.children:
                self.parent[c] = i

    def acc(self, i: int) -> np.ndarray:
        a = self.g.accessors[i]
        bv = self.g.bufferViews[a.bufferView]
        dt = np.dtype(_NP[a.componentType])
        k = _N[a.type]
        start = (bv.byteOffset or 0) + (a.byteOffset or 0)
        stride = bv.byteStride or dt.itemsize * k
        buf = self.buffers[bv.buffer]
        out = np.stack(
            [np.frombuffer(buf, dt, k, start + r * stride) for r in range(a.count)]
        ).astype(np.float64)
        if a.normalized:
            out = out / np.iinfo(dt).max
        return out

    def local(self, i: int, trs: dict | None = None) -> np.ndarray:
        nd = self.g.nodes[i]
        if nd.matrix is not None:
            return np.array(nd.matrix, dtype=np.float64).reshape(4, 4).T
        t = np.array(nd.translation or [0, 0, 0], dtype=np.float64)
        r = np.array(nd.rotation or [0, 0, 0, 1], dtype=np.float64)
        s = np.array(nd.scale or [1, 1, 1], dtype=np.float64)
        if trs and i in trs:
            t = trs[i].get("translation", t)
            r = trs[i].get("rotation", r)
            s = trs[i].get("scale", s)
        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat(r).as_matrix() @ np.diag(s)
        m[:3, 3] = t
        return m

    def world(self, i: int, trs: dict | None = None) -> np.ndarray:
        m = self.local(i, trs)
        p = self.parent[i]
        return m if p < 0 else self.world(p, trs) @ m

    def sample(self, anim: int, t: float) -> dict:
        """Node TRS of animation `anim` at time `t` (LINEAR samplers only, as in these files)."""
        out: dict = {}
        a = self.g.animations[anim]
        for ch in a.channels:
            s = a.samplers[ch.sampler]
            assert s.interpolation == "LINEAR"
            times = self.acc(s.input)[:, 0]
            vals = self.acc(s.output)
            tc = float(np.clip(t, times[0], times[-1]))
            if ch.target.path == "rotation":
                v = (
                    Slerp(times, Rotation.from_quat(vals))([tc]).as_quat()[0]
                    if len(times) > 1
                    else vals[0]
                )
            else:
                v = np.array([np.interp(tc, times, vals[:, c]) for c in range(vals.shape[1])])
            out.setdefault(ch.target.node, {})[ch.target.path] = v
        return out

    def skinned(self):
        """(mesh node, skin, positions, joints, weights) of every skinned primitive, in order."""
        for i, nd in enumerate(self.g.nodes):
            if nd.mesh is None or nd.skin is None:
                continue
            pos, joints, weights = [], [], []
            for p in self.g.meshes[nd.mesh].primitives:
                pos.append(self.acc(p.attributes.POSITION))
                joints.append(self.acc(p.attributes.JOINTS_0).astype(int))
                weights.append(self.acc(p.attributes.WEIGHTS_0))
            yield (
                i,
                self.g.skins[nd.skin],
                np.concatenate(pos),
                np.concatenate(joints),
                np.concatenate(weights),
            )

    def ibm(self, skin) -> np.ndarray:
        return self.acc(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)

    def skin_vertices(self, skin, pos, joints, weights, trs=None) -> np.ndarray:
        """Reference LBS in the glTF way: sum_k w_k (joint world @ IBM) v."""
        mats = np.stack([self.world(j, trs) for j in skin.joints]) @ self.ibm(skin)
        w = weights / weights.sum(axis=1, keepdims=True)
        vh = np.concatenate([pos, np.ones((len(pos), 1))], axis=1)
        per = np.einsum("vkij,vj->vki", mats[joints], vh)[..., :3]
        return np.einsum("vk,vki->vi", w, per)


@pytest.fixture(scope="module")
def loaded():
    cache: dict = {}

    def get(name: str):
        if name not in cache:
            path = shared_file("gltf", name)
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", "RiggedFigure.glb: mesh", UserWarning)
                cache[name] = (load_gltf(path), Raw(path))
        return cache[name]

    return get


def _size(points: np.ndarray) -> float:
    return float(np.ptp(points.reshape(-1, 3), axis=0).max())


def np_fk(skeleton, pose) -> np.ndarray:
    """World 4x4 matrices (frames, bones, 4, 4) of a Pose with one frame axis (scipy, numpy)."""
    rot = np.asarray(pose.rotations, dtype=np.float64)
    root = np.asarray(pose.root_position, dtype=np.float64)
    off = np.asarray(skeleton.offsets, dtype=np.float64)
    tr = None if pose.translations is None else np.asarray(pose.translations, dtype=np.float64)
    f, nb = rot.shape[:2]
    out = np.zeros((f, nb, 4, 4))
    for i, p in enumerate(skeleton.parents):
        local = np.zeros((f, 4, 4))
        local[:, :3, :3] = Rotation.from_quat(rot[:, i][:, [1, 2, 3, 0]]).as_matrix()
        local[:, :3, 3] = root if p < 0 else (off[i] if tr is None else tr[:, i])
        local[:, 3, 3] = 1
        out[:, i] = local if p < 0 else out[:, p] @ local
    return out


def np_lbs(mesh, world: np.ndarray) -> np.ndarray:
    """Reference LBS of a jaxik Mesh by world matrices (frames, bones, 4, 4)."""
    mats = world[:, list(mesh.bones)] @ np.asarray(mesh.inverse_bind, dtype=np.float64)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    vh = np.concatenate([v, np.ones((len(v), 1))], 1)
    infl, w = np.asarray(mesh.influences), np.asarray(mesh.weights, dtype=np.float64)
    return np.einsum("vk,fvkij,vj->fvi", w, mats[:, infl], vh)[..., :3]


def _rest(skeleton):
    return np_fk(skeleton, jax_tree_expand(rest_pose(skeleton)))


def jax_tree_expand(pose):
    from jaxik.pose import Pose

    return Pose(pose.root_position[None], pose.rotations[None], None)


# ----------------------------------------------------------------------------------------------
# reading the five shared files


@pytest.mark.parametrize("name", FILES)
def test_bind_matrices_are_identity_at_rest(loaded, name):
    char, raw = loaded(name)
    for node, skin_, _, _, _ in raw.skinned():
        mesh_world = raw.world(node)
        for j, ibm in zip(skin_.joints, raw.ibm(skin_), strict=True):
            np.testing.assert_allclose(
                np.linalg.inv(mesh_world) @ raw.world(j) @ ibm, np.eye(4), atol=1e-5
            )
    world = _rest(char.skeleton)[0]
    for mesh in char.meshes:
        mats = world[list(mesh.bones)] @ np.asarray(mesh.inverse_bind)
        np.testing.assert_allclose(mats, np.tile(np.eye(4), (len(mesh.bones), 1, 1)), atol=1e-5)
    # the skeleton's joints sit where the file's joints are
    by_name = {n: i for i, n in enumerate(char.skeleton.names)}
    pos = world[:, :3, 3]
    joints = {j for s in raw.g.skins for j in s.joints}
    for j in joints:
        nd = raw.g.nodes[j]
        b = by_name[nd.name] if nd.name else by_name[f"node{j}"]
        np.testing.assert_allclose(pos[b], raw.world(j)[:3, 3], atol=1e-5 * _size(pos))


@pytest.mark.parametrize("name", FILES)
def test_skinning_at_rest_reproduces_bind_vertices(loaded, name):
    char, raw = loaded(name)
    meshes = list(raw.skinned())
    assert len(char.meshes) == len(meshes)
    for mesh, (node, _, pos, _, _) in zip(char.meshes, meshes, strict=True):
        world = raw.world(node)
        expected = pos @ world[:3, :3].T + world[:3, 3]
        got = np.asarray(skin(char.skeleton, mesh, rest_pose(char.skeleton)))
        np.testing.assert_allclose(got, expected, atol=1e-5 * _size(expected))
        np.testing.assert_allclose(np.asarray(mesh.vertices), expected, atol=1e-5 * _size(expected))


@pytest.mark.parametrize("name", FILES)
def test_animations_match_the_keys(loaded, name):
    char, raw = loaded(name)
    by_name = {n: i for i, n in enumerate(char.skeleton.names)}
    joints = sorted({j for s in raw.g.skins for j in s.joints})
    bones = [by_name[raw.g.nodes[j].name or f"node{j}"] for j in joints]
    assert len(char.animations) == len(raw.g.animations)
    for a, (anim_name, motion) in enumerate(char.animations.items()):
        assert anim_name == (raw.g.animations[a].name or f"animation{a}")
        keys = np.unique(
            np.concatenate([raw.acc(s.input)[:, 0] for s in raw.g.animations[a].samplers])
        )
        frames = np.round(keys * motion.fps).astype(int)
        assert np.all(np.abs(keys * motion.fps - frames) < 1e-3), "keys land on frames"
        assert motion.num_frames == frames.max() + 1
        pick = np.unique(np.linspace(0, len(keys) - 1, 6).astype(int))
        world = np_fk(char.skeleton, motion.pose[frames[pick]])
        pos = world[..., :3, 3]
        size = _size(pos)
        for row, k in enumerate(pick):
            trs = raw.sample(a, float(keys[k]))
            expected = np.stack([raw.world(j, trs)[:3, 3] for j in joints])
            np.testing.assert_allclose(pos[row, bones], expected, atol=2e-5 * size)
        # the skinned mesh at the middle key follows the file's own skinning
        row = len(pick) // 2
        trs = raw.sample(a, float(keys[pick[row]]))
        for mesh, (_, skin_, p, j, w) in zip(char.meshes, raw.skinned(), strict=True):
            expected = raw.skin_vertices(skin_, p, j, w, trs)
            got = np_lbs(mesh, world[row : row + 1])[0]
            np.testing.assert_allclose(got, expected, atol=2e-5 * _size(expected))


def test_rigged_figure_unnormalised_weights_warn():
    path = shared_file("gltf", "RiggedFigure.glb")
    with pytest.warns(UserWarning, match=r"31 of 370 vertices have skin weights summing"):
        char = load_gltf(path)
    np.testing.assert_allclose(np.asarray(char.meshes[0].weights).sum(axis=1), 1.0, atol=1e-12)


def test_fox_has_three_named_animations(loaded):
    char, _ = loaded("Fox.glb")
    assert list(char.animations) == ["Survey", "Walk", "Run"]
    assert char.up_axis == 1 and char.unit == 1.0


# ----------------------------------------------------------------------------------------------
# writing


def _same_rotations(a, b, atol):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(b * sign, a, atol=atol)


def assert_same_character(char, back, size):
    sk, sk2 = char.skeleton, back.skeleton
    assert sk2.names == sk.names and sk2.parents == sk.parents
    np.testing.assert_allclose(np.asarray(sk2.offsets), np.asarray(sk.offsets), atol=1e-6 * size)
    _same_rotations(sk.rest_rotations, sk2.rest_rotations, 1e-6)
    assert list(back.animations) == list(char.animations)
    for key, m in char.animations.items():
        m2 = back.animations[key]
        assert m2.num_frames == m.num_frames and m2.fps == m.fps
        p, p2 = m.pose, m2.pose
        np.testing.assert_allclose(
            np.asarray(p2.root_position), np.asarray(p.root_position), atol=1e-6 * size
        )
        _same_rotations(p.rotations, p2.rotations, 1e-6)
        assert (p.translations is None) == (p2.translations is None)
        if p.translations is not None:
            np.testing.assert_allclose(
                np.asarray(p2.translations)[:, 1:],
                np.asarray(p.translations)[:, 1:],
                atol=1e-6 * size,
            )
    assert len(back.meshes) == len(char.meshes)
    for mesh, mesh2 in zip(char.meshes, back.meshes, strict=True):
        np.testing.assert_allclose(
            np.asarray(mesh2.vertices), np.asarray(mesh.vertices), atol=1e-6 * size
        )
        np.testing.assert_array_equal(np.asarray(mesh2.faces), np.asarray(mesh.faces))
        np.testing.assert_allclose(
            np.asarray(mesh2.inverse_bind), np.asarray(mesh.inverse_bind), atol=1e-6 * size
        )
        assert mesh2.bones == mesh.bones
        # same skinning weights per (vertex, bone), whatever the influence order
        np.testing.assert_allclose(_dense_weights(mesh2), _dense_weights(mesh), atol=1e-6)


def _dense_weights(mesh) -> np.ndarray:
    dense = np.zeros((mesh.num_vertices, len(mesh.bones)))
    rows = np.arange(mesh.num_vertices)[:, None]
    np.add.at(dense, (rows, np.asarray(mesh.influences)), np.asarray(mesh.weights))
    return dense


@pytest.mark.parametrize(
    "name, suffix",
    [(n, ".glb") for n in FILES] + [("SimpleSkin.gltf", ".gltf"), ("CesiumMan.glb", ".gltf")],
)
def test_save_load_round_trip(loaded, tmp_path, name, suffix):
    char, _ = loaded(name)
    back = load_gltf(save_gltf(tmp_path / f"out{suffix}", char))
    assert_same_character(char, back, _size(_rest(char.skeleton)[0][:, :3, 3]))


def test_save_bare_skeleton_with_capsules(tmp_path):
    from jaxik.examples import default_character

    walker = default_character(num_frames=10)
    sk, mo = walker.skeleton, walker.motion
    char = Character(sk, [capsules(sk)], {"walk": mo})
    back = load_gltf(save_gltf(tmp_path / "walk.glb", char))
    assert back.motion.fps == 30.0
    w1, w2 = np_fk(sk, mo.pose), np_fk(back.skeleton, back.motion.pose)
    np.testing.assert_allclose(w2[..., :3, 3], w1[..., :3, 3], atol=1e-6)
    np.testing.assert_allclose(np_lbs(back.meshes[0], w2), np_lbs(char.meshes[0], w1), atol=1e-5)


def test_save_is_atomic(tmp_path, loaded):
    char, _ = loaded("SimpleSkin.gltf")
    m = char.meshes[0]
    bad = type(m)(
        m.vertices, m.faces, m.influences, m.weights, (0, 99), m.inverse_bind, None, "bad"
    )
    target = tmp_path / "keep.glb"
    target.write_bytes(b"old")
    with pytest.raises(ValueError, match="links bone 99"):
        save_gltf(target, char.skeleton, char.motion, meshes=[bad])
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.glb"]


# ----------------------------------------------------------------------------------------------
# hand-made files: samplers, scale, several roots


def _pack(doc: dict, blob: bytes) -> bytes:
    doc = dict(doc, buffers=[{"byteLength": len(blob)}])
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    blob = blob + b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    return b"".join(
        [
            struct.pack("<4sII", b"glTF", 2, total),
            struct.pack("<II", len(js), 0x4E4F534A),
            js,
            struct.pack("<II", len(blob), 0x004E4942),
            blob,
        ]
    )


def _unpack(data: bytes) -> tuple[dict, bytes, int]:
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + jlen])
    blen = struct.unpack_from("<I", data, 20 + jlen)[0]
    return doc, data[28 + jlen : 28 + jlen + blen], 28 + jlen


class Blob:
    def __init__(self):
        self.data = bytearray()
        self.views, self.accs = [], []

    def add(self, arr, ctype=5126, atype="VEC3") -> int:
        arr = np.ascontiguousarray(arr, dtype=_NP[ctype])
        while len(self.data) % 4:
            self.data.append(0)
        self.views.append({"buffer": 0, "byteOffset": len(self.data), "byteLength": arr.nbytes})
        self.data.extend(arr.tobytes())
        acc = {
            "bufferView": len(self.views) - 1,
            "componentType": ctype,
            "count": arr.size // _N[atype],
            "type": atype,
        }
        if atype == "VEC3" and ctype == 5126:
            acc["min"] = arr.reshape(-1, 3).min(0).tolist()
            acc["max"] = arr.reshape(-1, 3).max(0).tolist()
        self.accs.append(acc)
        return len(self.accs) - 1


def _two_bone_doc(blob: Blob, *, top_scale=None, leaf_scale=None, mid_scale=None, two_roots=False):
    """An upright strip skinned to a chain root -> mid -> leaf, under an 'Armature' node."""
    verts = np.array([[x, y, 0.0] for y in (0.0, 0.5, 1.0, 1.5, 2.0) for x in (-0.1, 0.1)])
    faces = np.array(
        [[2 * i, 2 * i + 1, 2 * i + 3, 2 * i, 2 * i + 3, 2 * i + 2] for i in range(4)]
    ).reshape(-1)
    joints = np.zeros((10, 4), np.uint8)
    weights = np.zeros((10, 4), np.float32)
    joints[:, 0] = [0, 0, 0, 0, 1, 1, 1, 1, 2, 2]
    joints[:, 1] = [1, 1, 1, 1, 2, 2, 0, 0, 0, 0]
    weights[:, 0] = [1, 1, 0.7, 0.7, 0.5, 0.5, 0.8, 0.8, 1, 1]
    weights[:, 1] = 1 - weights[:, 0]
    nodes = [
        {
            "name": "Armature",
            "children": [1, 4] if not two_roots else [1],
            "scale": top_scale or [1, 1, 1],
        },
        {"name": "root", "children": [2], "translation": [0, 0, 0]},
        {
            "name": "mid",
            "children": [3],
            "translation": [0, 1.0, 0],
            "scale": mid_scale or [1, 1, 1],
        },
        {"name": "leaf", "translation": [0, 1.0, 0], "scale": leaf_scale or [1, 1, 1]},
        {"name": "body", "mesh": 0, "skin": 0},
    ]
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": nodes}
    if two_roots:
        nodes[2]["children"] = []
        nodes[3]["translation"] = [0.5, 1.0, 0]
        nodes[0]["children"] = [1]
        doc["scenes"] = [{"nodes": [0, 3, 4]}]
    # inverse bind = inverse of the joints' rest world matrices (computed the plain way)
    tmp = dict(doc, buffers=[])
    raw_world = _worlds(tmp)
    ibm = np.stack([np.linalg.inv(raw_world[j]) for j in (1, 2, 3)]).transpose(0, 2, 1).reshape(-1)
    doc["meshes"] = [
        {
            "primitives": [
                {
                    "attributes": {
                        "POSITION": blob.add(verts),
                        "JOINTS_0": blob.add(joints, 5121, "VEC4"),
                        "WEIGHTS_0": blob.add(weights, 5126, "VEC4"),
                    },
                    "indices": blob.add(faces, 5123, "SCALAR"),
                }
            ]
        }
    ]
    doc["skins"] = [{"joints": [1, 2, 3], "inverseBindMatrices": blob.add(ibm, 5126, "MAT4")}]
    return doc, verts, joints, weights


def _worlds(doc, trs=None):
    nodes = doc["nodes"]
    parent = {c: i for i, nd in enumerate(nodes) for c in nd.get("children", [])}

    def local(i):
        nd = nodes[i]
        t = np.array(nd.get("translation", [0, 0, 0]), float)
        r = np.array(nd.get("rotation", [0, 0, 0, 1]), float)
        s = np.array(nd.get("scale", [1, 1, 1]), float)
        if trs and i in trs:
            t, r, s = trs[i].get("t", t), trs[i].get("r", r), trs[i].get("s", s)
        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat(r).as_matrix() @ np.diag(s)
        m[:3, 3] = t
        return m

    def world(i):
        return local(i) if i not in parent else world(parent[i]) @ local(i)

    return {i: world(i) for i in range(len(nodes))}


def _ref_skin(doc, verts, joints, weights, trs=None):
    w = _worlds(doc, trs)
    ibm = [np.linalg.inv(_worlds(doc)[j]) for j in (1, 2, 3)]
    mats = np.stack([w[j] @ ibm[k] for k, j in enumerate((1, 2, 3))])
    vh = np.concatenate([verts, np.ones((len(verts), 1))], 1)
    return np.einsum("vk,vkij,vj->vi", weights.astype(float), mats[joints.astype(int)], vh)[:, :3]


def test_step_and_cubicspline_samplers(tmp_path):
    blob = Blob()
    doc, *_ = _two_bone_doc(blob)
    times = np.array([0.0, 1.0, 2.0], np.float32)
    q = Rotation.from_euler("z", [[0], [40], [90]], degrees=True).as_quat().astype(np.float32)
    # CUBICSPLINE translation of 'mid': (in-tangent, value, out-tangent) per key
    vals = np.array(
        [
            [0, 1, 0],
            [0, 1.0, 0],
            [0.5, 0, 0],
            [0, 0, 1],
            [0, 1.5, 0],
            [0, 0, 2],
            [1, 0, 0],
            [0, 1.2, 0],
            [0, 0, 0],
        ],
        np.float32,
    )
    t_in = blob.add(times, 5126, "SCALAR")
    doc["animations"] = [
        {
            "name": "mix",
            "samplers": [
                {"input": t_in, "output": blob.add(q, 5126, "VEC4"), "interpolation": "STEP"},
                {"input": t_in, "output": blob.add(vals), "interpolation": "CUBICSPLINE"},
            ],
            "channels": [
                {"sampler": 0, "target": {"node": 3, "path": "rotation"}},
                {"sampler": 1, "target": {"node": 2, "path": "translation"}},
            ],
        }
    ]
    doc["accessors"], doc["bufferViews"] = blob.accs, blob.views
    path = tmp_path / "mix.glb"
    path.write_bytes(_pack(doc, bytes(blob.data)))
    char = load_gltf(path, fps=4)
    m = char.animation("mix")
    assert m.num_frames == 9
    sk = char.skeleton
    leaf, mid = sk.names.index("leaf"), sk.names.index("mid")
    for f in range(9):
        t = f / 4
        k = min(int(t), 1)
        # STEP: the value of the key at or before t
        expect_q = q[min(int(np.floor(t + 1e-9)), 2)]
        got = np.asarray(m.pose.rotations[f, leaf])
        got_xyzw = np.concatenate([got[1:], got[:1]])
        assert min(np.abs(got_xyzw - expect_q).max(), np.abs(got_xyzw + expect_q).max()) < 1e-6
        # Hermite with tangents scaled by the key interval (1 s here)
        s = t - k
        p0, m0 = vals[3 * k + 1], vals[3 * k + 2]
        p1, m1 = vals[3 * k + 4], vals[3 * k + 3]
        h = (
            (2 * s**3 - 3 * s**2 + 1) * p0
            + (s**3 - 2 * s**2 + s) * m0
            + (-2 * s**3 + 3 * s**2) * p1
            + (s**3 - s**2) * m1
        )
        np.testing.assert_allclose(np.asarray(m.pose.translations[f, mid]), h, atol=1e-6)


def _chunks_equal_load(path, chunk, **kw) -> None:
    """`iter_gltf`'s chunks, concatenated, are `load_gltf`'s motions bit for bit."""
    whole = load_gltf(path, **kw)
    got = iter_gltf(path, chunk, **kw)
    assert list(got.animations) == list(whole.animations)
    for name, anim in got.animations.items():
        m = whole.animations[name]
        assert anim.num_frames == m.num_frames and anim.fps == m.fps
        parts = list(anim.arrays())
        assert max(len(q) for _, q, _ in parts) == min(chunk, anim.num_frames)
        for k, field in enumerate(("root_position", "rotations", "translations")):
            want = getattr(m.pose, field)
            if want is None:
                assert parts[0][k] is None
            else:
                np.testing.assert_array_equal(
                    np.concatenate([x[k] for x in parts]), np.asarray(want), err_msg=field
                )


@pytest.mark.parametrize("chunk", [1, 5, 4096])
def test_a_long_animation_read_in_chunks_is_load_gltfs(tmp_path, chunk):
    """60 keys of STEP rotations, CUBICSPLINE translations and LINEAR rotations sampled at a
    rate the keys do not land on (7 fps over 0.37 s keys): every chunk reads only the keys its
    frames fall between, and the chunks are `load_gltf`'s motion bit for bit; a NaN among the
    values is named as `load_gltf` names it."""
    rng = np.random.default_rng(8)
    n = 60
    times = (np.arange(n) * 0.37).astype(np.float32)
    q = Rotation.random(n, random_state=1).as_quat().astype(np.float32)
    q2 = Rotation.random(n, random_state=2).as_quat().astype(np.float32)
    vals = rng.normal(size=(3 * n, 3)).astype(np.float32)
    for bad in (False, True):
        blob = Blob()
        doc, *_ = _two_bone_doc(blob)
        t_in = blob.add(times, 5126, "SCALAR")
        out = vals.copy()
        if bad:
            out[100, 1] = np.nan
        doc["animations"] = [
            {
                "name": "long",
                "samplers": [
                    {"input": t_in, "output": blob.add(q, 5126, "VEC4"), "interpolation": "STEP"},
                    {"input": t_in, "output": blob.add(out), "interpolation": "CUBICSPLINE"},
                    {"input": t_in, "output": blob.add(q2, 5126, "VEC4")},
                ],
                "channels": [
                    {"sampler": 0, "target": {"node": 3, "path": "rotation"}},
                    {"sampler": 1, "target": {"node": 2, "path": "translation"}},
                    {"sampler": 2, "target": {"node": 2, "path": "rotation"}},
                ],
            }
        ]
        doc["accessors"], doc["bufferViews"] = blob.accs, blob.views
        path = tmp_path / f"long{bad}.glb"
        path.write_bytes(_pack(doc, bytes(blob.data)))
        if not bad:
            _chunks_equal_load(path, chunk, fps=7)
            assert iter_gltf(path, chunk, fps=7).animations["long"].num_frames == 154
            continue
        with pytest.raises(FormatError, match="non-finite value .* in element 100") as whole:
            load_gltf(path, fps=7)
        with pytest.raises(FormatError) as chunked:
            iter_gltf(path, chunk, fps=7)
        assert str(chunked.value) == str(whole.value)


def _own_times_doc(times_per_channel, quats) -> tuple[dict, bytes]:
    """The two-bone rig with one rotation channel per (times, quaternions) pair, each channel
    with its own time accessor, as exporters that key each bone apart write them."""
    blob = Blob()
    doc, *_ = _two_bone_doc(blob)
    samplers, channels = [], []
    for c, (t, q) in enumerate(zip(times_per_channel, quats, strict=True)):
        t_in = blob.add(np.asarray(t, np.float32), 5126, "SCALAR")
        samplers.append({"input": t_in, "output": blob.add(q, 5126, "VEC4")})
        channels.append({"sampler": c, "target": {"node": 1 + c % 3, "path": "rotation"}})
    doc["animations"] = [{"name": "own", "samplers": samplers, "channels": channels}]
    doc["accessors"], doc["bufferViews"] = blob.accs, blob.views
    return doc, bytes(blob.data)


def _small_strides(monkeypatch, check: int, stride: int) -> None:
    # internal: the keys read and checked at a time, made small so short files cross them
    from jaxik.io import _gltf_keys

    monkeypatch.setattr(_gltf_keys.KeyTimes, "CHECK", check)
    monkeypatch.setattr(_gltf_keys.KeyTimes, "STRIDE", stride)
    monkeypatch.setattr(_gltf_keys.KeyValues, "CHECK", check)


def test_reading_a_long_animation_in_chunks_holds_the_chunk(tmp_path, monkeypatch):
    """numpy's peak while reading every chunk of an animation whose three channels each have
    their own key times does not grow with the keys: the times are read a range at a time
    like the values (one time in a stride kept); loading it whole grows by every key and
    every node's TRS and bone's pose a frame."""
    import tracemalloc

    _small_strides(monkeypatch, 256, 64)
    peaks = {}
    for n in (2000, 2000, 20000):  # the first round warms up
        t = np.arange(n) / 30
        q = [Rotation.random(n, random_state=k).as_quat().astype(np.float32) for k in range(3)]
        doc, data = _own_times_doc([t, t, t], q)
        path = tmp_path / f"t{n}.glb"
        path.write_bytes(_pack(doc, data))
        for how in ("chunks", "whole"):
            tracemalloc.start()
            if how == "whole":
                frames = load_gltf(path, fps=30).animations["own"].num_frames
            else:
                (anim,) = iter_gltf(path, 256).animations.values()
                assert anim.fps == 30.0
                frames = sum(len(q) for _, q, _ in anim.arrays())
            peaks[how, n] = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            assert frames == n
    grow = {h: (peaks[h, 20000] - peaks[h, 2000]) / 18000 for h in ("chunks", "whole")}
    # bytes a frame: three float64 times a key would be 24, a time kept in 64 is 0.4
    assert grow["chunks"] < 4, grow
    assert grow["whole"] > 50, grow


@pytest.mark.parametrize("check, stride", [(64, 16), (6, 4), (4, 8), (5, 2)])
def test_key_times_read_a_stride_at_a_time_are_searched_as_numpy_searches_them(
    tmp_path, monkeypatch, check, stride
):
    """`KeyTimes.searchsorted` over strides of keys equals `np.searchsorted` over every key
    time, on either side, at every key, between keys and beyond both ends, whatever the keys
    checked at a time and the stride; and animations of irregular keys (no common rate) read
    in chunks are `load_gltf`'s bit for bit."""
    # internal: the channels read lazily, their KeyTimes searched
    from jaxik.io import _gltf_keys

    # internal: the mapped container those channels are read from
    from jaxik.io._gltf_container import GltfFile

    _small_strides(monkeypatch, check, stride)
    rng = np.random.default_rng(11)
    times = [np.cumsum(rng.uniform(0.001, 0.05, size=n)).astype(np.float32) for n in (1, 17, 300)]
    quats = [Rotation.random(len(t), random_state=5).as_quat().astype(np.float32) for t in times]
    doc, data = _own_times_doc(times, quats)
    path = tmp_path / "irregular.glb"
    path.write_bytes(_pack(doc, data))
    f = GltfFile(path, mapped=True)
    chans = _gltf_keys.animation_channels(f, 0, lazy=True)
    for (_, _, _, keys, _), t in zip(chans, times, strict=True):
        t = t.astype(np.float64)
        assert isinstance(keys, _gltf_keys.KeyTimes) and len(keys) == len(t)
        probes = np.concatenate([t, (t[:-1] + t[1:]) / 2, [t[0] - 1, t[-1] + 1, -5.0, 0.0]])
        for side in ("left", "right"):
            np.testing.assert_array_equal(
                keys.searchsorted(probes, side), np.searchsorted(t, probes, side)
            )
        np.testing.assert_array_equal(keys[3:40], t[3:40])
        assert keys[-1] == t[-1] and keys[0] == t[0]
    for chunk in (1, 7, 100):
        _chunks_equal_load(path, chunk)
        _chunks_equal_load(path, chunk, fps=24)


@pytest.mark.parametrize("case", ["decrease", "repeat", "negative", "nan", "vec3"])
def test_bad_key_times_are_named_alike_when_read_a_range_at_a_time(tmp_path, monkeypatch, case):
    """Key times read a range at a time fail as read whole, with the same message, wherever
    the bad key is (here past the first range checked, or at a range's first key)."""
    _small_strides(monkeypatch, 32, 8)
    t = np.arange(100, dtype=np.float32) / 30
    if case == "decrease":
        t[50] = t[48]  # inside the second range
    elif case == "repeat":
        t[64] = t[63]  # the first key of the third range repeats the last of the second
    elif case == "negative":
        t[0] = -1.0 / 30
    elif case == "nan":
        t[70] = np.nan
    q = Rotation.random(100, random_state=6).as_quat().astype(np.float32)
    doc, data = _own_times_doc([t], [q])
    if case == "vec3":
        doc["accessors"][doc["animations"][0]["samplers"][0]["input"]].update(type="VEC3", count=33)
    path = tmp_path / f"{case}.glb"
    path.write_bytes(_pack(doc, data))
    with pytest.raises(FormatError) as whole:
        load_gltf(path)
    with pytest.raises(FormatError) as chunked:
        iter_gltf(path, 10)
    assert str(chunked.value) == str(whole.value)
    want = {"nan": "non-finite value .* in element 70", "vec3": "must be SCALAR"}
    assert re.search(want.get(case, "non-negative and strictly increasing"), str(whole.value))


def test_a_long_take_at_120_fps_keeps_its_rate_and_frames(tmp_path):
    """Key times are float32: 15 minutes in, they are up to 3e-5 s off `k / fps`, more than
    1e-3 of a frame at 120 fps. The writer's rate and the frame count still hold (a
    tolerance of 1e-3 frame alone rejected the rate, took the median spacing, 120.03 fps,
    and added 26 frames to a 15-minute take)."""
    sk = Skeleton(["root", "a"], [-1, 0], [[0, 1.0, 0], [0, 0.5, 0]])
    n, fps = 108_000, 120.00048000192001  # 15 minutes
    rot = np.zeros((n, 2, 4))
    angle = np.arange(n) * 1e-3
    rot[:, 0, 0] = 1.0
    rot[:, 1, 0], rot[:, 1, 1] = np.cos(angle), np.sin(angle)
    path = save_gltf(tmp_path / "long.glb", sk, Motion(Pose(np.zeros((n, 3)), rot), fps))
    (anim,) = iter_gltf(path).animations.values()
    assert anim.fps == fps and anim.num_frames == n
    m = load_gltf(path).motion
    assert m.fps == fps and m.num_frames == n


def test_a_gltf_file_cut_short_while_it_is_read_is_named(tmp_path):
    """The buffers are read where the chunks ask (positioned reads): a file truncated after
    it was opened raises a `FormatError` naming it, not a bus error."""
    path = tmp_path / "fox.glb"
    path.write_bytes(shared_file("gltf", "Fox.glb").read_bytes())
    anim = iter_gltf(path, 8).animations["Run"]
    path.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(FormatError, match=r"fox\.glb.*changed while it was read"):
        list(anim.arrays())


def test_a_buffer_that_cannot_be_read_is_named_by_the_chunked_reader_too(tmp_path):
    """A buffer uri naming a folder: both readers raise the same `FormatError`, naming the
    file and the field."""
    doc = json.loads(shared_file("gltf", "SimpleSkin.gltf").read_text())
    doc["buffers"][0]["uri"] = "adir"
    (tmp_path / "adir").mkdir()
    path = tmp_path / "dirbin.gltf"
    path.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=r"dirbin\.gltf.*buffers\[0\]\.uri.*cannot read") as whole:
        load_gltf(path)
    with pytest.raises(FormatError) as chunked:
        iter_gltf(path)
    assert str(chunked.value) == str(whole.value)


@pytest.mark.parametrize("name", ["CesiumMan.glb", "RiggedFigure.glb"])
def test_still_nodes_above_the_root_give_the_frame_loops_values(name):
    """Nodes above the root (an armature) that do not move are composed once for every frame:
    bit for bit what the frame-by-frame loop gives, which runs when one of them moves at one
    frame (the other frames' inputs are the same)."""
    # internal: the container the rig is read from
    from jaxik.io._gltf_container import GltfFile

    # internal: the rig's pose arrays, on both of their paths
    from jaxik.io._gltf_read import NodeTree, Rig

    f = GltfFile(shared_file("gltf", name))
    nodes = NodeTree(f)
    rig = Rig(f, nodes, None)
    assert rig.above
    rng = np.random.default_rng(9)
    frames = 40
    t = np.repeat(nodes.t[None], frames, 0) + rng.normal(size=(frames, nodes.n, 3)) * 0.1
    q = Rotation.random(frames * nodes.n, random_state=4).as_quat()[:, [3, 0, 1, 2]]
    q = q.reshape(frames, nodes.n, 4)
    for j in rig.above:  # still above the root
        t[:, j], q[:, j] = nodes.t[j], nodes.r[j]
    s = np.repeat(nodes.s[None], frames, 0)
    still = rig.pose_arrays(t, q, s)
    moved_t = t.copy()
    moved_t[7, rig.above[0]] += 1.0
    looped = rig.pose_arrays(moved_t, q, s)
    keep = np.arange(frames) != 7
    for a, b in zip(still, looped, strict=True):
        np.testing.assert_array_equal(a[keep], b[keep])
    assert not np.array_equal(still[0][7], looped[0][7])


@pytest.mark.parametrize("name", ["Fox.glb", "CesiumMan.glb", "SimpleSkin.gltf"])
def test_shared_files_read_in_chunks_are_load_gltfs(name):
    _chunks_equal_load(shared_file("gltf", name), 7)


@pytest.mark.parametrize("case", ["uniform_top", "leaf_nonuniform", "uniform_mid"])
def test_static_scale_is_baked_exactly(tmp_path, case):
    blob = Blob()
    opts = {
        "uniform_top": dict(top_scale=[0.01, 0.01, 0.01]),
        "leaf_nonuniform": dict(leaf_scale=[1.0, 2.0, 0.5]),
        "uniform_mid": dict(mid_scale=[1.5, 1.5, 1.5]),
    }[case]
    doc, verts, joints, weights = _two_bone_doc(blob, **opts)
    times = np.array([0.0, 1.0], np.float32)
    q = Rotation.from_euler("xz", [[0, 0], [20, 50]], degrees=True).as_quat().astype(np.float32)
    t_in = blob.add(times, 5126, "SCALAR")
    doc["animations"] = [
        {
            "samplers": [{"input": t_in, "output": blob.add(q, 5126, "VEC4")}],
            "channels": [{"sampler": 0, "target": {"node": 2, "path": "rotation"}}],
        }
    ]
    doc["accessors"], doc["bufferViews"] = blob.accs, blob.views
    path = tmp_path / "scaled.glb"
    path.write_bytes(_pack(doc, bytes(blob.data)))
    char = load_gltf(path, fps=1)
    mesh = char.meshes[0]
    rest = np.asarray(skin(char.skeleton, mesh, rest_pose(char.skeleton)))
    np.testing.assert_allclose(rest, _ref_skin(doc, verts, joints, weights), atol=1e-6)
    moved = np.asarray(skin(char.skeleton, mesh, char.motion.pose[1]))
    ref = _ref_skin(doc, verts, joints, weights, {2: {"r": q[1].astype(float)}})
    np.testing.assert_allclose(moved, ref, atol=1e-6)
    # joints where the file puts them
    pos = np.asarray(fk(char.skeleton, char.motion.pose[1]).positions)
    w = _worlds(doc, {2: {"r": q[1].astype(float)}})
    for b, n in enumerate((1, 2, 3)):
        np.testing.assert_allclose(pos[b], w[n][:3, 3], atol=1e-6)


def test_nonuniform_scale_above_child_bones_raises(tmp_path):
    blob = Blob()
    doc, *_ = _two_bone_doc(blob, mid_scale=[1.0, 2.0, 1.0])
    doc["accessors"], doc["bufferViews"] = blob.accs, blob.views
    path = tmp_path / "bad.glb"
    path.write_bytes(_pack(doc, bytes(blob.data)))
    with pytest.raises(FormatError, match=r"nodes\[2\]\.scale.*non-uniform scale"):
        load_gltf(path)


def test_animated_scale_warns(tmp_path):
    blob = Blob()
    doc, *_ = _two_bone_doc(blob)
    t_in = blob.add(np.array([0.0, 1.0], np.float32), 5126, "SCALAR")
    doc["animations"] = [
        {
            "samplers": [
                {"input": t_in, "output": blob.add(np.array([[1, 1, 1], [2, 2, 2]], np.float32))}
            ],
            "channels": [{"sampler": 0, "target": {"node": 2, "path": "scale"}}],
        }
    ]
    doc["accessors"], doc["bufferViews"] = blob.accs, blob.views
    path = tmp_path / "scale_anim.glb"
    path.write_bytes(_pack(doc, bytes(blob.data)))
    with pytest.warns(UserWarning, match="animated scale is not represented"):
        load_gltf(path)


def test_joints_under_several_roots_get_a_synthetic_root(tmp_path):
    blob = Blob()
    doc, verts, joints, weights = _two_bone_doc(blob, two_roots=True)
    doc["accessors"], doc["bufferViews"] = blob.accs, blob.views
    path = tmp_path / "roots.glb"
    path.write_bytes(_pack(doc, bytes(blob.data)))
    char = load_gltf(path)
    assert char.skeleton.names[0] == "scene_root"
    assert set(char.skeleton.names[1:]) == {"Armature", "root", "mid", "leaf"}
    rest = np.asarray(skin(char.skeleton, char.meshes[0], rest_pose(char.skeleton)))
    np.testing.assert_allclose(rest, _ref_skin(doc, verts, joints, weights), atol=1e-6)


# ----------------------------------------------------------------------------------------------
# corrupted files


@pytest.fixture(scope="module")
def simple_glb(tmp_path_factory) -> bytes:
    return shared_file("gltf", "RiggedSimple.glb").read_bytes()


def _write(tmp_path, data: bytes) -> Path:
    p = tmp_path / "broken.glb"
    p.write_bytes(data)
    return p


def _edit(data: bytes, fn_doc=None, fn_bin=None) -> bytes:
    doc, binary, _ = _unpack(data)
    binary = bytearray(binary)
    if fn_doc:
        fn_doc(doc)
    if fn_bin:
        fn_bin(doc, binary)
    return _pack(doc, bytes(binary))


def _attr(doc, name):
    return doc["meshes"][0]["primitives"][0]["attributes"][name]


def _poke(doc, binary, acc, element, value, dtype):
    a = doc["accessors"][acc]
    v = doc["bufferViews"][a["bufferView"]]
    stride = v.get("byteStride", np.dtype(dtype).itemsize * 4)
    off = v.get("byteOffset", 0) + a.get("byteOffset", 0) + element * stride
    binary[off : off + np.dtype(dtype).itemsize] = np.array([value], dtype).tobytes()


@pytest.mark.parametrize(
    "case, match",
    [
        ("truncated", r"header\.length.*truncated"),
        ("magic", r"header\.magic.*bad magic"),
        ("chunk_too_long", r"chunks\[0\]\.length"),
        ("count_too_large", r"accessors\[\d+\]\.count.*needs \d+ bytes"),
        (
            "joint_out_of_range",
            r"accessors\[\d+\].*joint index 7 at vertex 0 out of range for a skin of 2",
        ),
        ("negative_weight", r"accessors\[\d+\].*negative weight"),
        ("nan_weight", r"accessors\[\d+\].*non-finite"),
        ("face_index", r"accessors\[0\].*vertex index 500"),
        ("node_index", r"nodes\[0\]\.children\[0\].*out of range"),
        ("json", r"chunks\[0\].*not valid JSON"),
    ],
)
def test_corrupted_glb_raises_format_error(tmp_path, simple_glb, case, match):
    data = simple_glb
    if case == "truncated":
        data = data[: len(data) // 2]
    elif case == "magic":
        data = b"glTX" + data[4:]
    elif case == "chunk_too_long":
        data = data[:12] + struct.pack("<I", 10**6) + data[16:]
    elif case == "count_too_large":
        data = _edit(data, lambda d: d["accessors"][_attr(d, "POSITION")].update(count=10**6))
    elif case == "joint_out_of_range":
        data = _edit(data, fn_bin=lambda d, b: _poke(d, b, _attr(d, "JOINTS_0"), 0, 7, np.uint16))
    elif case == "negative_weight":
        data = _edit(
            data, fn_bin=lambda d, b: _poke(d, b, _attr(d, "WEIGHTS_0"), 0, -0.5, np.float32)
        )
    elif case == "nan_weight":
        data = _edit(
            data, fn_bin=lambda d, b: _poke(d, b, _attr(d, "WEIGHTS_0"), 0, np.nan, np.float32)
        )
    elif case == "face_index":

        def bad_index(d, b):
            a = d["accessors"][0]
            v = d["bufferViews"][a["bufferView"]]
            off = v.get("byteOffset", 0) + a.get("byteOffset", 0)
            b[off : off + 2] = np.array([500], np.uint16).tobytes()

        data = _edit(data, fn_bin=bad_index)
    elif case == "node_index":
        data = _edit(data, lambda d: d["nodes"][0].update(children=[99]))
    elif case == "json":
        doc, binary, _ = _unpack(data)
        js = b"{not json" + b" " * 3
        data = b"".join(
            [
                struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(js) + 8 + len(binary)),
                struct.pack("<II", len(js), 0x4E4F534A),
                js,
                struct.pack("<II", len(binary), 0x004E4942),
                binary,
            ]
        )
    with pytest.raises(FormatError, match=match):
        load_gltf(_write(tmp_path, data))


# ----------------------------------------------------------------------------------------------
# external tools (recorded in docs/formats.md)

GV_DIR = Path("/tmp/gv")
BPY_PYTHON = Path("/tmp/bpyenv/bin/python")


def _exported(tmp_path, loaded) -> list[Path]:
    from jaxik.examples import default_character

    out = []
    for name in ("CesiumMan.glb", "Fox.glb", "SimpleSkin.gltf"):
        char, _ = loaded(name)
        out.append(save_gltf(tmp_path / f"{Path(name).stem}_out.glb", char))
    walker = default_character(num_frames=30)
    sk, mo = walker.skeleton, walker.motion
    out.append(
        save_gltf(tmp_path / "walk_capsules.gltf", Character(sk, [capsules(sk)], {"walk": mo}))
    )
    out.append(save_gltf(tmp_path / "walk_bare.glb", sk, mo))
    return out


VALIDATE_JS = r"""
// Validate a glTF/GLB file with the Khronos validator; prints the JSON report.
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");
const file = process.argv[2];
const data = new Uint8Array(fs.readFileSync(file));
validator
  .validateBytes(data, {
    uri: path.basename(file),
    externalResourceFunction: (uri) =>
      new Promise((resolve, reject) => {
        fs.readFile(path.join(path.dirname(file), decodeURIComponent(uri)), (err, d) =>
          err ? reject(err.toString()) : resolve(new Uint8Array(d)));
      }),
  })
  .then((report) => { console.log(JSON.stringify(report)); })
  .catch((err) => { console.error(err); process.exit(2); });
"""


@pytest.mark.external
def test_gltf_validator_reports_no_errors(tmp_path, loaded):
    modules = GV_DIR / "node_modules"
    if not (modules / "gltf-validator").exists() or not shutil.which("node"):
        pytest.skip(
            "gltf-validator is not installed in /tmp/gv (cd /tmp/gv; npm install gltf-validator)"
        )
    script = tmp_path / "validate.js"
    script.write_text(VALIDATE_JS)
    env = dict(os.environ, NODE_PATH=str(modules))
    for path in _exported(tmp_path, loaded):
        res = subprocess.run(
            ["node", str(script), str(path)], capture_output=True, text=True, timeout=120, env=env
        )
        assert res.returncode == 0, res.stderr
        issues = json.loads(res.stdout)["issues"]
        assert issues["numErrors"] == 0, (path.name, issues["messages"][:5])


BLENDER_SCRIPT = r"""
import sys, json, bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=sys.argv[-2])
out = {"rest": {}, "frames": {}}
arms = [ob for ob in bpy.data.objects if ob.type == "ARMATURE"]
for ob in arms:
    for b in ob.data.bones:
        out["rest"][b.name] = list(ob.matrix_world @ b.head_local)
for f in (0, 5, 10):
    bpy.context.scene.frame_set(f)
    out["frames"][f] = {
        pb.name: list(ob.matrix_world @ pb.head) for ob in arms for pb in ob.pose.bones
    }
json.dump(out, open(sys.argv[-1], "w"))
"""


def _blender_frame(p: np.ndarray) -> np.ndarray:
    """glTF is Y up, Blender Z up: (x, y, z) -> (x, -z, y)."""
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


@pytest.mark.external
def test_blender_imports_same_joint_positions(tmp_path, loaded):
    if not BPY_PYTHON.exists():
        pytest.skip("bpy is not installed in /tmp/bpyenv (see docs/formats.md)")
    from jaxik.examples import default_skeleton, walk_cycle

    script = tmp_path / "probe.py"
    script.write_text(BLENDER_SCRIPT)
    # at 24 fps (Blender's default scene rate) glTF key k is Blender frame k
    walk24 = save_gltf(tmp_path / "walk24.glb", default_skeleton(), walk_cycle(12, 24.0))
    for path in [*_exported(tmp_path, loaded), walk24]:
        back = load_gltf(path)
        out = tmp_path / f"{path.stem}.json"
        res = subprocess.run(
            [str(BPY_PYTHON), str(script), str(path), str(out)],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert res.returncode == 0, res.stderr[-2000:]
        got = json.loads(out.read_text())
        pos = np.asarray(fk(back.skeleton, rest_pose(back.skeleton)).positions)
        size = _size(pos)
        names = back.skeleton.names
        expected = dict(zip(names, _blender_frame(pos), strict=True))
        assert set(got["rest"]) == set(names), (path.name, sorted(got["rest"])[:5])
        for n in names:
            np.testing.assert_allclose(
                got["rest"][n], expected[n], atol=1e-4 * size, err_msg=f"{path.name}: {n}"
            )
        if path == walk24:
            frames = _blender_frame(np.asarray(fk(back.skeleton, back.motion.pose).positions))
            for f, heads in got["frames"].items():
                for b, n in enumerate(names):
                    np.testing.assert_allclose(
                        heads[n], frames[int(f), b], atol=1e-5, err_msg=f"frame {f}: {n}"
                    )


def test_buffer_files_outside_the_gltf_folder_are_refused(tmp_path):
    """A buffer file in (or below) the glTF's folder is read; an absolute path or `..` out
    of the folder is refused by name (an uploaded glTF could otherwise read any file)."""
    from jaxik import default_character

    c = default_character(10, 30.0)
    save_gltf(tmp_path / "a.gltf", c)
    doc = json.loads((tmp_path / "a.gltf").read_text())
    blob = base64.b64decode(doc["buffers"][0]["uri"].split(",", 1)[1])
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "buf.bin").write_bytes(blob)
    outside = tmp_path.parent / f"{tmp_path.name}-buf.bin"
    outside.write_bytes(blob)
    for uri, ok in (
        ("sub/buf.bin", True),
        (f"../{outside.name}", False),
        (str(outside), False),
        (f"file://{outside}", False),
    ):
        doc["buffers"][0]["uri"] = uri
        (tmp_path / "a.gltf").write_text(json.dumps(doc))
        if ok:
            got = load_gltf(tmp_path / "a.gltf")
            assert got.skeleton.names == c.skeleton.names
        else:
            with pytest.raises(ValueError, match="outside the file's folder"):
                load_gltf(tmp_path / "a.gltf")
    outside.unlink()
