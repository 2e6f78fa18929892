"""glTF 2.0 (.gltf and .glb): skinned characters in (`load_gltf`), and out (`save_gltf`).

Plain numpy and json: nothing here is traced. The reader validates the container, buffers,
accessors, skins and animations it uses and raises `FormatError` naming the JSON field (e.g.
`accessors[4]`) and, where the bytes are in the file, the byte offset.

How glTF nodes become one `Skeleton` (docs/formats.md has the long form):
- bones are the joints of every skin, plus the nodes on the paths between them and their
  lowest common ancestor, which becomes the root (bone 0); joints under several scene roots
  get a synthetic identity root called `scene_root`. A file without skins uses all nodes.
- the transform of the nodes above the root (a Z-up to Y-up matrix, an Armature) is folded
  into the root bone: its rest rotation and `offsets[0]` are world values, and so are the
  root's animated rotations and `root_position`.
- bones are stored depth first, children in file order; unnamed nodes are called `node<i>`.
- scale: a static uniform scale is baked exactly (into the offsets below the node and into the
  inverse bind matrices); a non-uniform scale is accepted only on nodes without child bones
  (it goes into their inverse bind matrices); anything else raises `FormatError`. Animated
  scale cannot be represented: a warning says how far it strays from the rest scale, and the
  rest scale is kept.
- meshes: the vertices are brought to the skeleton's world frame at bind (`B v`, with `B` the
  common `T_world_joint @ inverse_bind` of the used joints, the mesh node's world matrix for
  well-formed files), so skinning matrices are identities at rest. Meshes on nodes without a
  skin are bound rigidly to their nearest bone.
"""

from __future__ import annotations

import base64
import json
import math
import os
import struct
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..mesh import Character, Mesh, normalize_weights, rest_world_transforms, vertex_normals
from ..pose import Motion, Pose
from ..skeleton import Skeleton
from ._binary import (
    FormatError,
    atomic_write,
    quat_from_matrix,
    quat_multiply,
    quat_normalize,
    quat_slerp,
    quat_to_matrix,
)

__all__ = ["load_gltf", "save_gltf", "FPS_CANDIDATES"]

# Frame rates tried, in order, when load_gltf is given no fps (and the file's animation has no
# `extras.fps`, which save_gltf writes): the first on which every key time lands (within 1e-3
# frame) wins; otherwise the rate of the median key spacing.
FPS_CANDIDATES = (24.0, 25.0, 30.0, 60.0, 50.0, 48.0, 120.0, 100.0)

_GLB_MAGIC = b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_COMPONENTS = {5120: "i1", 5121: "u1", 5122: "i2", 5123: "u2", 5125: "u4", 5126: "f4"}
_TYPES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_SCALE_TOL = 1e-5  # relative spread below which a scale counts as uniform
_ANIM_SCALE_TOL = 1e-4  # relative change of an animated scale that earns a warning


# ----------------------------------------------------------------------------------------------
# container, buffers, accessors


class _File:
    """The parsed JSON, the buffers' bytes, and typed access with validation."""

    def __init__(self, path: Path):
        self.path = path
        raw = path.read_bytes()
        self.bin_offset: int | None = None
        if raw[:4] == _GLB_MAGIC or path.suffix.lower() == ".glb":
            self.doc, self.bin = self._parse_glb(raw)
        else:
            try:
                self.doc = json.loads(raw.decode("utf-8-sig"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise self.error(f"not valid glTF JSON ({e})", "json") from None
            self.bin = None
        if not isinstance(self.doc, dict):
            raise self.error("the JSON is not an object", "json")
        version = str(self._get(self.doc, "asset", dict, "asset").get("version", ""))
        if not version.startswith("2."):
            raise self.error(f"unsupported glTF version {version!r} (need 2.x)", "asset.version")
        self.buffers = [self._buffer(i) for i in range(len(self.doc.get("buffers", [])))]
        self._cache: dict[int, np.ndarray] = {}

    def error(self, message: str, field: str, offset: int | None = None) -> FormatError:
        return FormatError(message, path=self.path, field=field, offset=offset)

    def _parse_glb(self, raw: bytes):
        if len(raw) < 12:
            raise self.error(
                f"file of {len(raw)} bytes is shorter than the 12-byte GLB header", "header", 0
            )
        magic, version, length = struct.unpack_from("<4sII", raw, 0)
        if magic != _GLB_MAGIC:
            raise self.error(f"bad magic {magic!r}, expected {_GLB_MAGIC!r}", "header.magic", 0)
        if version != 2:
            raise self.error(f"unsupported GLB version {version} (need 2)", "header.version", 4)
        if length != len(raw):
            raise self.error(
                f"header says {length} bytes but the file has {len(raw)} (truncated?)",
                "header.length",
                8,
            )
        pos, chunks = 12, []
        while pos < len(raw):
            if pos + 8 > len(raw):
                raise self.error("truncated chunk header", f"chunks[{len(chunks)}]", pos)
            clen, ctype = struct.unpack_from("<II", raw, pos)
            if pos + 8 + clen > len(raw):
                raise self.error(
                    f"chunk of {clen} bytes does not fit the {len(raw) - pos - 8} bytes left",
                    f"chunks[{len(chunks)}].length",
                    pos,
                )
            chunks.append((ctype, pos + 8, raw[pos + 8 : pos + 8 + clen]))
            pos += 8 + clen
        if not chunks or chunks[0][0] != _CHUNK_JSON:
            raise self.error("the first chunk is not JSON", "chunks[0].type", 16)
        try:
            doc = json.loads(chunks[0][2].decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise self.error(f"JSON chunk is not valid JSON ({e})", "chunks[0]", 20) from None
        binary = None
        for ctype, start, data in chunks[1:]:
            if ctype == _CHUNK_BIN:
                binary, self.bin_offset = data, start
                break
        return doc, binary

    def _get(self, obj: dict, key: str, kind, field: str):
        if key not in obj:
            raise self.error(f"missing required property {key!r}", field)
        value = obj[key]
        if kind is int and isinstance(value, bool) or not isinstance(value, kind):
            raise self.error(f"expected {kind.__name__}, got {type(value).__name__}", field)
        return value

    def index(self, obj: dict, key: str, collection: str, field: str) -> int:
        i = self._get(obj, key, int, f"{field}.{key}")
        n = len(self.doc.get(collection, []))
        if not 0 <= i < n:
            raise self.error(f"index {i} out of range for {n} {collection}", f"{field}.{key}")
        return i

    def _buffer(self, i: int) -> bytes:
        b = self.doc["buffers"][i]
        field = f"buffers[{i}]"
        length = self._get(b, "byteLength", int, f"{field}.byteLength")
        uri = b.get("uri")
        if uri is None:
            if i != 0 or self.bin is None:
                raise self.error("buffer without uri needs the GLB BIN chunk", field)
            data = self.bin
        elif uri.startswith("data:"):
            try:
                data = base64.b64decode(uri.split(",", 1)[1], validate=True)
            except (IndexError, ValueError) as e:
                raise self.error(f"bad base64 data URI ({e})", f"{field}.uri") from None
        else:
            from urllib.parse import unquote

            target = self.path.parent / unquote(uri)
            try:
                data = target.read_bytes()
            except OSError as e:
                raise self.error(
                    f"cannot read buffer file {target} ({e.strerror})", f"{field}.uri"
                ) from None
        if len(data) < length:
            raise self.error(
                f"byteLength {length} but only {len(data)} bytes are present (truncated?)",
                f"{field}.byteLength",
            )
        return data

    def file_offset(self, buffer: int, offset: int) -> int | None:
        uri = self.doc["buffers"][buffer].get("uri")
        return self.bin_offset + offset if uri is None and self.bin_offset is not None else None

    def accessor(self, i: int, field: str) -> np.ndarray:
        """Accessor `i` as `(count, components)` (float64 for floats and normalized ints)."""
        if i in self._cache:
            return self._cache[i]
        n_acc = len(self.doc.get("accessors", []))
        if not isinstance(i, int) or not 0 <= i < n_acc:
            raise self.error(f"accessor index {i} out of range for {n_acc} accessors", field)
        a = self.doc["accessors"][i]
        af = f"accessors[{i}]"
        ctype = self._get(a, "componentType", int, f"{af}.componentType")
        if ctype not in _COMPONENTS:
            raise self.error(f"unknown componentType {ctype}", f"{af}.componentType")
        atype = self._get(a, "type", str, f"{af}.type")
        if atype not in _TYPES:
            raise self.error(f"unknown type {atype!r}", f"{af}.type")
        count = self._get(a, "count", int, f"{af}.count")
        if count < 1:
            raise self.error(f"count {count} must be at least 1", f"{af}.count")
        dt = np.dtype(_COMPONENTS[ctype]).newbyteorder("<")
        ncomp = _TYPES[atype]
        if "bufferView" in a:
            out = self._view_data(a, af, dt, ncomp, count)
        else:
            out = np.zeros((count, ncomp), dt)
        if "sparse" in a:
            out = self._sparse(a, af, out, dt, ncomp, count)
        if a.get("normalized", False):
            out = self._denormalize(out)
        elif dt.kind == "f":
            out = out.astype(np.float64)
        else:
            out = out.astype(np.int64)
        if out.dtype.kind == "f" and not np.all(np.isfinite(out)):
            bad = int(np.argwhere(~np.isfinite(out))[0][0])
            raise self.error(f"non-finite value (NaN or inf) in element {bad}", af)
        self._cache[i] = out
        return out

    def _view_data(self, a, af, dt, ncomp, count):
        v = self.index(a, "bufferView", "bufferViews", af)
        view = self.doc["bufferViews"][v]
        vf = f"bufferViews[{v}]"
        b = self.index(view, "buffer", "buffers", vf)
        vlen = self._get(view, "byteLength", int, f"{vf}.byteLength")
        voff = view.get("byteOffset", 0)
        buf = self.buffers[b]
        if voff < 0 or voff + vlen > len(buf):
            raise self.error(
                f"bytes {voff}..{voff + vlen} do not fit buffer {b} of {len(buf)} bytes",
                vf,
                self.file_offset(b, voff),
            )
        aoff = a.get("byteOffset", 0)
        elem = dt.itemsize * ncomp
        if a["type"].startswith("MAT") and dt.itemsize < 4:
            raise self.error("padded matrix layouts are not supported", f"{af}.type")
        stride = view.get("byteStride", elem) or elem
        if stride < elem:
            raise self.error(
                f"byteStride {stride} is smaller than the element size {elem}", f"{vf}.byteStride"
            )
        need = aoff + stride * (count - 1) + elem
        if aoff < 0 or need > vlen:
            raise self.error(
                f"count {count} x stride {stride} from offset {aoff} needs {need} bytes but the "
                f"view has {vlen}",
                f"{af}.count",
                self.file_offset(b, voff + aoff),
            )
        start = voff + aoff
        if stride == elem:
            return np.frombuffer(buf, dt, count * ncomp, start).reshape(count, ncomp).copy()
        rows = np.frombuffer(buf, np.uint8, stride * (count - 1) + elem, start)
        idx = (np.arange(count)[:, None] * stride + np.arange(elem)[None, :]).reshape(-1)
        return rows[idx].view(dt).reshape(count, ncomp).copy()

    def _sparse(self, a, af, out, dt, ncomp, count):
        sp = a["sparse"]
        sf = f"{af}.sparse"
        n = self._get(sp, "count", int, f"{sf}.count")
        if not 1 <= n <= count:
            raise self.error(f"sparse count {n} out of range 1..{count}", f"{sf}.count")
        ind, val = sp.get("indices", {}), sp.get("values", {})
        ictype = ind.get("componentType")
        if ictype not in (5121, 5123, 5125):
            raise self.error(
                f"bad sparse index componentType {ictype}", f"{sf}.indices.componentType"
            )
        fake_i = {
            "bufferView": ind.get("bufferView"),
            "byteOffset": ind.get("byteOffset", 0),
            "type": "SCALAR",
        }
        fake_v = {
            "bufferView": val.get("bufferView"),
            "byteOffset": val.get("byteOffset", 0),
            "type": a["type"],
        }
        idx = self._view_data(
            fake_i, f"{sf}.indices", np.dtype(_COMPONENTS[ictype]).newbyteorder("<"), 1, n
        )
        vals = self._view_data(fake_v, f"{sf}.values", dt, ncomp, n)
        idx = idx[:, 0].astype(np.int64)
        if idx.max() >= count:
            raise self.error(
                f"sparse index {int(idx.max())} out of range for count {count}", f"{sf}.indices"
            )
        out = out.copy()
        out[idx] = vals
        return out

    @staticmethod
    def _denormalize(x):
        kind = x.dtype
        if kind == np.uint8:
            return x / 255.0
        if kind == np.uint16:
            return x / 65535.0
        if kind == np.int8:
            return np.maximum(x / 127.0, -1.0)
        if kind == np.int16:
            return np.maximum(x / 32767.0, -1.0)
        return x.astype(np.float64)


# ----------------------------------------------------------------------------------------------
# node transforms


def _trs_matrix(t, q_wxyz, s) -> np.ndarray:
    m = np.zeros((*np.shape(t)[:-1], 4, 4))
    m[..., :3, :3] = quat_to_matrix(q_wxyz) * np.asarray(s)[..., None, :]
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def _decompose(m: np.ndarray, where: str, err):
    """TRS of an affine matrix without shear or mirroring."""
    if np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise err(f"matrix bottom row {m[3].tolist()} is not (0, 0, 0, 1)", where)
    lin = m[:3, :3]
    s = np.linalg.norm(lin, axis=0)
    if np.any(s <= 1e-12):
        raise err(f"matrix has a zero scale {s.tolist()}", where)
    r = lin / s
    if np.linalg.det(r) < 0:
        raise err("matrix mirrors (negative determinant): not representable as a rotation", where)
    if np.abs(r.T @ r - np.eye(3)).max() > 1e-4:
        raise err("matrix has shear (its columns are not orthogonal)", where)
    return m[:3, 3].copy(), quat_from_matrix(r), s


class _Nodes:
    def __init__(self, f: _File):
        self.f = f
        nodes = f.doc.get("nodes", [])
        if not isinstance(nodes, list):
            raise f.error("nodes must be an array", "nodes")
        self.n = len(nodes)
        self.parent = [-1] * self.n
        self.children: list[list[int]] = []
        self.t = np.zeros((self.n, 3))
        self.r = np.tile([1.0, 0, 0, 0], (self.n, 1))
        self.s = np.ones((self.n, 3))
        self.names: list[str] = []
        for i, nd in enumerate(nodes):
            field = f"nodes[{i}]"
            kids = nd.get("children", [])
            for k, c in enumerate(kids):
                if not isinstance(c, int) or not 0 <= c < self.n:
                    raise f.error(
                        f"child index {c} out of range for {self.n} nodes", f"{field}.children[{k}]"
                    )
                if self.parent[c] >= 0 or c == i:
                    raise f.error(
                        f"node {c} has two parents (or is its own child)", f"{field}.children[{k}]"
                    )
                self.parent[c] = i
            self.children.append(list(kids))
            if "matrix" in nd:
                mat = np.asarray(nd["matrix"], dtype=np.float64)
                if mat.shape != (16,):
                    raise f.error("matrix must have 16 numbers", f"{field}.matrix")
                self.t[i], self.r[i], self.s[i] = _decompose(
                    mat.reshape(4, 4).T, f"{field}.matrix", f.error
                )
            else:
                for key, size in (("translation", 3), ("rotation", 4), ("scale", 3)):
                    if key in nd:
                        v = np.asarray(nd[key], dtype=np.float64)
                        if v.shape != (size,) or not np.all(np.isfinite(v)):
                            raise f.error(f"{key} must be {size} finite numbers", f"{field}.{key}")
                        if key == "translation":
                            self.t[i] = v
                        elif key == "rotation":
                            n = np.linalg.norm(v)
                            if abs(n - 1) > 1e-2:
                                raise f.error(
                                    f"rotation is not a unit quaternion (norm {n:.4g})",
                                    f"{field}.rotation",
                                )
                            self.r[i] = np.concatenate([v[3:], v[:3]]) / n
                        else:
                            self.s[i] = v
            name = nd.get("name")
            self.names.append(str(name) if isinstance(name, str) and name.strip() else f"node{i}")
        # cycles: walking up from any node must end
        for i in range(self.n):
            j, hops = i, 0
            while j >= 0:
                j, hops = self.parent[j], hops + 1
                if hops > self.n:
                    raise f.error(f"node {i} is in a cycle of children", f"nodes[{i}]")

    def path_up(self, i: int) -> list[int]:
        out = [i]
        while self.parent[out[-1]] >= 0:
            out.append(self.parent[out[-1]])
        return out

    def local(self, i: int) -> np.ndarray:
        return _trs_matrix(self.t[i], self.r[i], self.s[i])

    def world(self, i: int) -> np.ndarray:
        m = np.eye(4)
        for j in reversed(self.path_up(i)):
            m = m @ self.local(j)
        return m


def _unique(names: list[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for i, n in enumerate(names):
        if n in seen:
            n = f"{n}_{i}"
        seen[n] = i
        out.append(n)
    return out


def _uniform(s: np.ndarray) -> bool:
    m = float(np.mean(np.abs(s)))
    return bool(np.abs(s - m).max() <= _SCALE_TOL * max(m, 1e-30))


# ----------------------------------------------------------------------------------------------
# skeleton from the node tree


class _Rig:
    """Which nodes are bones, in which order, and how their scales are folded away."""

    def __init__(self, f: _File, nodes: _Nodes, scene: int | None):
        self.f, self.nodes = f, nodes
        scenes = f.doc.get("scenes", [])
        if scene is None:
            scene = f.doc.get("scene", 0 if scenes else None)
        if scenes:
            if not isinstance(scene, int) or not 0 <= scene < len(scenes):
                raise f.error(f"scene {scene} out of range for {len(scenes)} scenes", "scene")
            tops = list(scenes[scene].get("nodes", []))
        else:
            tops = [i for i in range(nodes.n) if nodes.parent[i] < 0]
        in_scene = set()
        stack = list(tops)
        while stack:
            i = stack.pop()
            in_scene.add(i)
            stack.extend(nodes.children[i])
        skins = f.doc.get("skins", [])
        joints: list[int] = []
        for s, skin in enumerate(skins):
            js = f._get(skin, "joints", list, f"skins[{s}].joints")
            for k, j in enumerate(js):
                if not isinstance(j, int) or not 0 <= j < nodes.n:
                    raise f.error(
                        f"joint {j} out of range for {nodes.n} nodes", f"skins[{s}].joints[{k}]"
                    )
                if j not in joints:
                    joints.append(j)
        if not joints:
            joints = sorted(in_scene) if in_scene else list(range(nodes.n))
        joints = [j for j in joints if j in in_scene] or joints
        paths = [nodes.path_up(j)[::-1] for j in joints]  # top .. joint
        common = paths[0]
        for p in paths[1:]:
            k = 0
            while k < min(len(common), len(p)) and common[k] == p[k]:
                k += 1
            common = common[:k]
        self.synthetic = not common
        members = set()
        start = 0 if self.synthetic else len(common) - 1
        for p in paths:
            members.update(p[start:])
        self.above = [] if self.synthetic else common[:-1]  # non-bone ancestors of the root
        order: list[int] = []

        def visit(i: int) -> None:
            order.append(i)
            for c in nodes.children[i]:
                if c in members:
                    visit(c)

        roots = [p[0] for p in paths] if self.synthetic else [common[-1]]
        root_set = set(roots)  # visited in scene order, then any outside the scene's list
        for r in [x for x in tops if x in root_set] + sorted(root_set - set(tops)):
            visit(r)
        self.order = order  # node index per (non-synthetic) bone
        names = [nodes.names[i] for i in order]
        if self.synthetic:
            names = ["scene_root", *names]
        self.names = _unique(names)
        shift = 1 if self.synthetic else 0
        self.bone_of = {n: k + shift for k, n in enumerate(order)}
        self.parents = [-1] * len(self.names)
        for n in order:
            p = nodes.parent[n]
            # a bone whose parent node is no bone hangs from the synthetic root, or is the root
            self.parents[self.bone_of[n]] = self.bone_of.get(p, 0 if self.synthetic else -1)
        self._scales()

    def _above_matrix(self, t=None, r=None, s=None) -> np.ndarray:
        m = np.eye(4)
        for j in self.above:
            m = m @ _trs_matrix(
                self.nodes.t[j] if t is None else t[j],
                self.nodes.r[j] if r is None else r[j],
                self.nodes.s[j] if s is None else s[j],
            )
        return m

    def _scales(self) -> None:
        """Cumulative world scale per bone (3-vector); raise where it is not representable."""
        nodes, nb = self.nodes, len(self.names)
        k = np.ones((nb, 3))
        has_kids = [False] * nb
        for p in self.parents:
            if p >= 0:
                has_kids[p] = True
        top = self._above_matrix()
        for j in self.above:
            if not _uniform(nodes.s[j]):
                raise self.f.error(
                    f"non-uniform scale {nodes.s[j].tolist()} on node {nodes.names[j]!r} above the "
                    "skeleton cannot be represented by a rigid skeleton",
                    f"nodes[{j}].scale",
                )
        self.top_scale = float(np.linalg.norm(top[:3, 0]))
        for n in self.order:
            b = self.bone_of[n]
            p = self.parents[b]
            parent_k = self.top_scale * np.ones(3) if p < 0 or (self.synthetic and p == 0) else k[p]
            k[b] = parent_k * nodes.s[n]
            if has_kids[b] and not _uniform(k[b]):
                raise self.f.error(
                    f"non-uniform scale {nodes.s[n].tolist()} on node {nodes.names[n]!r}, "
                    "which has child bones, cannot be represented by a rigid skeleton",
                    f"nodes[{n}].scale",
                )
        self.k = k

    def parent_scale(self, b: int) -> float:
        p = self.parents[b]
        return float(np.mean(self.k[p])) if p >= 0 else self.top_scale

    def pose_arrays(self, t, r, s):
        """Skeleton-space root position, root world rotation and per-bone offsets/rotations.

        `t`, `r`, `s`: per-node local TRS, shape `(frames, nodes, 3|4|3)`.
        Returns `root_position (F, 3)`, `rotations (F, B, 4)`, `offsets (F, B, 3)`.
        """
        frames = t.shape[0]
        nb = len(self.names)
        rot = np.tile([1.0, 0, 0, 0], (frames, nb, 1))
        off = np.zeros((frames, nb, 3))
        root = np.zeros((frames, 3))
        for b_node in self.order:
            b = self.bone_of[b_node]
            rot[:, b] = r[:, b_node]
            off[:, b] = self.parent_scale(b) * t[:, b_node]
        if self.synthetic:
            return root, rot, off
        # the root's world transform: nodes above (animated or not) then the root's own
        rn = self.order[0]
        for f_ in range(frames):
            top = np.eye(4)
            for j in self.above:
                top = top @ _trs_matrix(
                    t[f_, j], r[f_, j], np.full(3, 1.0) * np.mean(self.nodes.s[j])
                )
            lin = top[:3, :3] / np.linalg.norm(top[:3, 0])
            rot[f_, 0] = quat_normalize(quat_multiply(quat_from_matrix(lin), r[f_, rn]))
            root[f_] = top[:3, 3] + top[:3, :3] @ t[f_, rn]
        off[:, 0] = root
        return root, rot, off


# ----------------------------------------------------------------------------------------------
# animation sampling


def _sample(times, values, interp, frame_times, is_rotation):
    """Values of one sampler at `frame_times` (clamped outside the keys)."""
    n = len(times)
    if interp == "CUBICSPLINE":
        a, v, b = values[0::3], values[1::3], values[2::3]
    else:
        v = values
    if n == 1:
        out = np.repeat(v[:1], len(frame_times), axis=0)
        return quat_normalize(out) if is_rotation else out
    k = np.clip(np.searchsorted(times, frame_times, side="right") - 1, 0, n - 2)
    t0, t1 = times[k], times[k + 1]
    dt = np.where(t1 > t0, t1 - t0, 1.0)
    u = np.clip((frame_times - t0) / dt, 0.0, 1.0)
    before, after = frame_times <= times[0], frame_times >= times[-1]
    if interp == "STEP":
        out = np.where(u[:, None] >= 1.0, v[k + 1], v[k])
    elif interp == "CUBICSPLINE":
        u2, u3 = u * u, u * u * u
        h00 = (2 * u3 - 3 * u2 + 1)[:, None]
        h10 = (u3 - 2 * u2 + u)[:, None]
        h01 = (-2 * u3 + 3 * u2)[:, None]
        h11 = (u3 - u2)[:, None]
        out = h00 * v[k] + h10 * dt[:, None] * b[k] + h01 * v[k + 1] + h11 * dt[:, None] * a[k + 1]
    elif is_rotation:
        out = quat_slerp(v[k], v[k + 1], u)
    else:
        out = v[k] + u[:, None] * (v[k + 1] - v[k])
    out = np.where(before[:, None], v[0], out)
    out = np.where(after[:, None], v[-1], out)
    return quat_normalize(out) if is_rotation else out


def _channels(f: _File, a: int):
    anim = f.doc["animations"][a]
    af = f"animations[{a}]"
    samplers = f._get(anim, "samplers", list, f"{af}.samplers")
    out = []
    for c, ch in enumerate(f._get(anim, "channels", list, f"{af}.channels")):
        cf = f"{af}.channels[{c}]"
        s = f._get(ch, "sampler", int, f"{cf}.sampler")
        if not 0 <= s < len(samplers):
            raise f.error(f"sampler {s} out of range for {len(samplers)} samplers", f"{cf}.sampler")
        target = f._get(ch, "target", dict, f"{cf}.target")
        path = f._get(target, "path", str, f"{cf}.target.path")
        if path not in ("translation", "rotation", "scale", "weights"):
            raise f.error(f"unknown target path {path!r}", f"{cf}.target.path")
        if "node" not in target or path == "weights":
            continue
        node = f.index(target, "node", "nodes", f"{cf}.target")
        smp = samplers[s]
        sf = f"{af}.samplers[{s}]"
        interp = smp.get("interpolation", "LINEAR")
        if interp not in ("LINEAR", "STEP", "CUBICSPLINE"):
            raise f.error(f"unknown interpolation {interp!r}", f"{sf}.interpolation")
        times = f.accessor(f._get(smp, "input", int, f"{sf}.input"), f"{sf}.input")
        if times.shape[1] != 1:
            raise f.error("input accessor must be SCALAR", f"{sf}.input")
        times = times[:, 0]
        if np.any(np.diff(times) <= 0) or times[0] < 0:
            raise f.error("key times must be non-negative and strictly increasing", f"{sf}.input")
        values = f.accessor(f._get(smp, "output", int, f"{sf}.output"), f"{sf}.output")
        width = 4 if path == "rotation" else 3
        need = len(times) * (3 if interp == "CUBICSPLINE" else 1)
        if values.shape != (need, width):
            raise f.error(
                f"output has shape {values.shape}, expected ({need}, {width}) for {len(times)} "
                f"{interp} keys of {path}",
                f"{sf}.output",
            )
        if path == "rotation":
            values = np.concatenate([values[:, 3:], values[:, :3]], axis=1)
        out.append((node, path, interp, times, values))
    return out


def _aligned(t: np.ndarray, fps: float) -> bool:
    x = t * fps
    return bool(np.abs(x - np.round(x)).max() < 1e-3)


def _infer_fps(all_times: list[np.ndarray], hint=None) -> float:
    """The animation's frame rate: the writer's `extras.fps`, a common rate on which every
    key lands, or else the rate of the median key spacing."""
    t = np.unique(np.concatenate(all_times)) if all_times else np.zeros(1)
    if isinstance(hint, int | float) and not isinstance(hint, bool) and 0 < hint < 1e5:
        if _aligned(t, float(hint)):
            return float(hint)
    for fps in FPS_CANDIDATES:
        if _aligned(t, fps):
            return fps
    if len(t) > 1:
        return float(np.clip(1.0 / np.median(np.diff(t)), 1.0, 1000.0))
    return 30.0


# ----------------------------------------------------------------------------------------------
# meshes


def _primitive_faces(f: _File, prim: dict, pf: str, nv: int) -> np.ndarray | None:
    mode = prim.get("mode", 4)
    if "indices" in prim:
        idx = f.accessor(prim["indices"], f"{pf}.indices")
        if idx.shape[1] != 1 or idx.dtype.kind != "i":
            raise f.error("indices must be an unsigned integer SCALAR accessor", f"{pf}.indices")
        idx = idx[:, 0]
        if idx.size and (idx.min() < 0 or idx.max() >= nv):
            bad = int(np.argmax((idx < 0) | (idx >= nv)))
            raise f.error(
                f"vertex index {int(idx[bad])} at element {bad} out of range for {nv} vertices",
                f"accessors[{prim['indices']}]",
            )
    else:
        idx = np.arange(nv)
    if mode == 4:
        if len(idx) % 3:
            raise f.error(f"{len(idx)} indices do not make whole triangles", f"{pf}.indices")
        return idx.reshape(-1, 3)
    if mode == 5:  # strip
        tri = [
            (idx[i], idx[i + 1], idx[i + 2]) if i % 2 == 0 else (idx[i + 1], idx[i], idx[i + 2])
            for i in range(len(idx) - 2)
        ]
        return np.asarray(tri, dtype=np.int64).reshape(-1, 3)
    if mode == 6:  # fan
        tri = [(idx[0], idx[i], idx[i + 1]) for i in range(1, len(idx) - 1)]
        return np.asarray(tri, dtype=np.int64).reshape(-1, 3)
    if mode in (0, 1, 2, 3):
        return None
    raise f.error(f"unknown primitive mode {mode}", f"{pf}.mode")


def _read_mesh(f: _File, m: int, n_joints: int | None):
    """Positions, normals, faces, influences, weights of all triangle primitives of mesh `m`."""
    mesh = f.doc["meshes"][m]
    mf = f"meshes[{m}]"
    parts = []
    for p, prim in enumerate(f._get(mesh, "primitives", list, f"{mf}.primitives")):
        pf = f"{mf}.primitives[{p}]"
        attrs = f._get(prim, "attributes", dict, f"{pf}.attributes")
        pos = f.accessor(
            f._get(attrs, "POSITION", int, f"{pf}.attributes.POSITION"), f"{pf}.attributes.POSITION"
        )
        if pos.shape[1] != 3:
            raise f.error("POSITION must be VEC3", f"{pf}.attributes.POSITION")
        nv = len(pos)
        faces = _primitive_faces(f, prim, pf, nv)
        if faces is None:
            continue
        nrm = None
        if "NORMAL" in attrs:
            nrm = f.accessor(attrs["NORMAL"], f"{pf}.attributes.NORMAL")
            if nrm.shape != (nv, 3):
                raise f.error(
                    f"NORMAL has shape {nrm.shape}, expected ({nv}, 3)", f"{pf}.attributes.NORMAL"
                )
        infl, wts = [], []
        s = 0
        while n_joints is not None and f"JOINTS_{s}" in attrs:
            ja, wa = attrs[f"JOINTS_{s}"], attrs.get(f"WEIGHTS_{s}")
            if wa is None:
                raise f.error(f"JOINTS_{s} without WEIGHTS_{s}", f"{pf}.attributes")
            j = f.accessor(ja, f"{pf}.attributes.JOINTS_{s}")
            w = f.accessor(wa, f"{pf}.attributes.WEIGHTS_{s}")
            if j.shape != (nv, 4) or w.shape != (nv, 4) or j.dtype.kind != "i":
                raise f.error(
                    f"JOINTS_{s}/WEIGHTS_{s} must be VEC4 of {nv} (integer joints)",
                    f"{pf}.attributes.JOINTS_{s}",
                )
            bad = (j < 0) | (j >= n_joints)
            if bad.any():
                v, c = np.argwhere(bad)[0]
                raise f.error(
                    f"joint index {int(j[v, c])} at vertex {v} out of range for a skin of "
                    f"{n_joints} joints",
                    f"accessors[{ja}]",
                )
            if np.any(w < 0):
                v, c = np.argwhere(w < 0)[0]
                raise f.error(f"negative weight {w[v, c]} at vertex {v}", f"accessors[{wa}]")
            infl.append(j)
            wts.append(w)
            s += 1
        parts.append((pos, nrm, faces, infl, wts))
    return parts


def _merge(parts, name: str):
    verts, norms, faces, infl, wts = [], [], [], [], []
    offset = 0
    k = max((4 * len(p[3]) for p in parts), default=0)
    for pos, nrm, fc, ij, ww in parts:
        verts.append(pos)
        norms.append(vertex_normals(pos, fc) if nrm is None else nrm)
        faces.append(fc + offset)
        offset += len(pos)
        if k:
            j = np.concatenate(ij, axis=1) if ij else np.zeros((len(pos), 0), np.int64)
            w = np.concatenate(ww, axis=1) if ww else np.zeros((len(pos), 0))
            pad = k - j.shape[1]
            infl.append(np.pad(j, ((0, 0), (0, pad))))
            wts.append(np.pad(w, ((0, 0), (0, pad))))
    out = [np.concatenate(verts), np.concatenate(norms), np.concatenate(faces)]
    if k:
        out += [np.concatenate(infl), np.concatenate(wts)]
    return out


def _unit_rows(n: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > 1e-30, n / np.where(norm > 1e-30, norm, 1.0), np.array([0.0, 0.0, 1.0]))


def _skinned_mesh(f, nodes, rig, node, rest_world, dtype):
    nd = f.doc["nodes"][node]
    nf = f"nodes[{node}]"
    m = f.index(nd, "mesh", "meshes", nf)
    s = f.index(nd, "skin", "skins", nf)
    skin = f.doc["skins"][s]
    js = skin["joints"]
    name = f.doc["meshes"][m].get("name") or nodes.names[node]
    parts = _read_mesh(f, m, len(js))
    if not parts:
        return None
    merged = _merge(parts, name)
    if len(merged) == 3:
        raise f.error(
            "skinned mesh has no JOINTS_0/WEIGHTS_0", f"meshes[{m}].primitives[0].attributes"
        )
    pos, nrm, faces, infl, w = merged
    if "inverseBindMatrices" in skin:
        ibm_raw = f.accessor(skin["inverseBindMatrices"], f"skins[{s}].inverseBindMatrices")
        if ibm_raw.shape != (len(js), 16):
            raise f.error(
                f"inverseBindMatrices has shape {ibm_raw.shape}, expected ({len(js)}, 16)",
                f"skins[{s}].inverseBindMatrices",
            )
        ibm = ibm_raw.reshape(-1, 4, 4).transpose(0, 2, 1)
    else:
        ibm = np.tile(np.eye(4), (len(js), 1, 1))
    missing = [j for j in js if j not in rig.bone_of]
    if missing:
        raise f.error(
            f"joint node {missing[0]} is not in the scene the skeleton was built from",
            f"skins[{s}].joints",
        )
    bones = [rig.bone_of[j] for j in js]
    scale = np.zeros((len(js), 4, 4))
    scale[:, 3, 3] = 1.0
    for c in range(3):
        scale[:, c, c] = rig.k[bones, c]
    ibm = scale @ ibm
    w = normalize_weights(w, f"{f.path.name}: mesh {name!r}")
    used = np.unique(infl[w > 0])
    bind = rest_world[bones][used] @ ibm[used]  # B_j = T_world_joint @ inverse_bind at rest
    ref = bind.mean(axis=0)
    size = max(float(np.ptp(pos, axis=0).max()), 1e-12)
    spread = np.abs(bind - ref)
    consistent = spread[:, :3, :3].max() <= 1e-4 and spread[:, :3, 3].max() <= 1e-4 * size
    if consistent and abs(np.linalg.det(ref[:3, :3])) > 1e-12:
        pos = pos @ ref[:3, :3].T + ref[:3, 3]
        nrm = _unit_rows(nrm @ np.linalg.inv(ref[:3, :3]))
        ibm = ibm @ np.linalg.inv(ref)
    return Mesh(
        pos.astype(dtype),
        faces,
        infl,
        w.astype(dtype),
        bones,
        ibm.astype(dtype),
        nrm.astype(dtype),
        str(name),
    )


def _rigid_mesh(f, nodes, rig, node, rest_world, dtype):
    nd = f.doc["nodes"][node]
    m = f.index(nd, "mesh", "meshes", f"nodes[{node}]")
    bone = next((rig.bone_of[j] for j in nodes.path_up(node) if j in rig.bone_of), None)
    name = f.doc["meshes"][m].get("name") or nodes.names[node]
    if bone is None:
        warnings.warn(
            f"{f.path.name}: mesh {name!r} on node {node} is not attached to the skeleton; skipped",
            UserWarning,
            stacklevel=3,
        )
        return None
    parts = _read_mesh(f, m, None)
    if not parts:
        return None
    pos, nrm, faces = _merge(parts, name)[:3]
    world = nodes.world(node)
    pos = pos @ world[:3, :3].T + world[:3, 3]
    nrm = _unit_rows(nrm @ np.linalg.inv(world[:3, :3]))
    nv = len(pos)
    inv = np.linalg.inv(rest_world[bone])[None]
    return Mesh(
        pos.astype(dtype),
        faces,
        np.zeros((nv, 1), np.int64),
        np.ones((nv, 1), dtype),
        (bone,),
        inv.astype(dtype),
        nrm.astype(dtype),
        str(name),
    )


# ----------------------------------------------------------------------------------------------
# public: load


def load_gltf(
    path: str | os.PathLike, *, fps: float | None = None, scene: int | None = None
) -> Character:
    """Read a glTF 2.0 file (.gltf with embedded or external buffers, or .glb) as a Character.

    **Arguments:**
    - `path`: the file.
    - `fps`: frame rate the animations are resampled at; `None` picks, per animation, the
      animation's `extras.fps` (written by `save_gltf`) or the first of `FPS_CANDIDATES` on
      which every key lands, else the median key spacing. Frame k is at time k / fps
      from 0 to the last key (values hold before the first key and after the last).
    - `scene`: scene index (default: the file's `scene`, else 0).

    **Returns:** a `Character` with the skeleton (see the module docstring for the node ->
    bone rule), skinned meshes in the skeleton's world frame at bind, and one `Motion` per
    animation (named as in the file, `animation<i>` when unnamed). `up_axis` is 1 (Y) and
    `unit` 1.0 (metres), as the glTF spec prescribes.

    **Raises:** `FormatError` naming the field (and byte offset in a .glb) for anything
    malformed or not representable; `OSError` when the file cannot be read.
    """
    path = Path(path)
    f = _File(path)
    nodes = _Nodes(f)
    if nodes.n == 0:
        raise f.error("the file has no nodes", "nodes")
    rig = _Rig(f, nodes, scene)
    dtype = np.float64  # the constructors store what jax allows (float32 without x64)
    # skeleton from the rest TRS
    t0, r0, s0 = nodes.t[None], nodes.r[None], nodes.s[None]
    _, rest_rot, rest_off = rig.pose_arrays(t0, r0, s0)
    skeleton = Skeleton(
        rig.names, rig.parents, rest_off[0].astype(dtype), rest_rot[0].astype(dtype)
    )
    rest_world = rest_world_transforms(skeleton)
    # meshes
    meshes = []
    for i in range(nodes.n):
        nd = f.doc["nodes"][i]
        if "mesh" not in nd:
            continue
        if "skin" in nd:
            mesh = _skinned_mesh(f, nodes, rig, i, rest_world, dtype)
        else:
            mesh = _rigid_mesh(f, nodes, rig, i, rest_world, dtype)
        if mesh is not None:
            meshes.append(mesh)
    # animations
    anims = f.doc.get("animations", [])
    channels = [_channels(f, a) for a in range(len(anims))]
    if fps is not None and (not math.isfinite(float(fps)) or float(fps) <= 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    size = max(float(np.ptp(rest_world[:, :3, 3], axis=0).max()), 1e-9)
    animations: dict[str, Motion] = {}
    names = _unique([a.get("name") or f"animation{i}" for i, a in enumerate(anims)])
    for a, chans in enumerate(channels):
        if not chans:
            continue
        extras = anims[a].get("extras")
        hint = extras.get("fps") if isinstance(extras, dict) else None
        rate = float(fps) if fps is not None else _infer_fps([c[3] for c in chans], hint)
        t_end = max(c[3][-1] for c in chans)
        count = int(math.ceil(t_end * rate - 1e-3)) + 1
        times = np.arange(count) / rate
        t = np.repeat(nodes.t[None], count, 0)
        r = np.repeat(nodes.r[None], count, 0)
        moved_translation = False
        for node, what, interp, keys, values in chans:
            v = _sample(keys, values, interp, times, what == "rotation")
            if what == "translation":
                t[:, node] = v
                if node in rig.bone_of and rig.bone_of[node] != 0:
                    b = rig.bone_of[node]
                    dev = np.abs(rig.parent_scale(b) * v - rest_off[0, b]).max()
                    moved_translation |= bool(dev > 1e-5 * size)
            elif what == "rotation":
                r[:, node] = v
            else:
                rel = np.abs(v - nodes.s[node]).max() / max(
                    float(np.abs(nodes.s[node]).max()), 1e-30
                )
                if rel > _ANIM_SCALE_TOL and (node in rig.bone_of or node in rig.above):
                    warnings.warn(
                        f"{path.name}: animation {names[a]!r} scales node {nodes.names[node]!r} by "
                        f"up to {rel:.3g} relative to its rest scale; animated scale is not "
                        "represented and was ignored",
                        UserWarning,
                        stacklevel=2,
                    )
        s = np.repeat(nodes.s[None], count, 0)
        root, rot, off = rig.pose_arrays(t, r, s)
        trans = off.astype(dtype) if moved_translation else None
        animations[names[a]] = Motion(Pose(root.astype(dtype), rot.astype(dtype), trans), rate)
    return Character(skeleton, meshes, animations, up_axis=1, unit=1.0, name=path.stem)


# ----------------------------------------------------------------------------------------------
# public: save


class _Builder:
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
        data = np.ascontiguousarray(data, dtype=np.dtype(_COMPONENTS[ctype]).newbyteorder("<"))
        while len(self.blob) % 4:
            self.blob.append(0)
        view = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": data.nbytes}
        if target is not None:
            view["target"] = target
        self.blob.extend(data.tobytes())
        self.views.append(view)
        ncomp = _TYPES[atype]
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


def save_gltf(
    path: str | os.PathLike,
    character: Character | Skeleton,
    animations: Motion | Mapping[str, Motion] | None = None,
    *,
    meshes: Sequence[Mesh] | None = None,
) -> Path:
    """Write a skeleton, its skinned meshes and animations as glTF 2.0, atomically.

    `.glb` writes the binary container, `.gltf` a single JSON file with the buffer embedded as
    a base64 data URI. Each bone is a node (TRS from its rest offset and rotation; the root at
    `offsets[0]`), node i is bone i, and every mesh gets a skin over its linked bones with
    inverse bind matrices, JOINTS_0/WEIGHTS_0 (JOINTS_1/WEIGHTS_1 beyond four influences),
    positions, normals and indices. A skeleton without meshes still gets a skin (so importers
    build an armature). Each motion becomes an animation with LINEAR samplers: root
    translation, every bone's rotation, and translations where `pose.translations` is set.
    Data is stored as float32, as glTF requires.

    **Arguments:** `path` (.glb or .gltf); `character` a `Character` or a `Skeleton`;
    `animations` a `Motion` or a mapping of names to motions (default: the character's);
    `meshes` (default: the character's).
    **Returns:** the path written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".glb", ".gltf"):
        raise ValueError(
            f"save_gltf writes .glb or .gltf, not {suffix or 'a file without a suffix'!r}"
        )
    if isinstance(character, Character):
        skeleton = character.skeleton
        anims = character.animations if animations is None else animations
        meshes = character.meshes if meshes is None else meshes
    else:
        skeleton, anims = character, animations
    if isinstance(anims, Motion):
        anims = {"motion": anims}
    anims = dict(anims or {})
    meshes = tuple(meshes or ())
    nb = skeleton.num_bones
    off = np.asarray(skeleton.offsets, dtype=np.float64)
    rest = np.asarray(skeleton.rest_rotations, dtype=np.float64)
    children = [[] for _ in range(nb)]
    for i, p in enumerate(skeleton.parents):
        if p >= 0:
            children[p].append(i)
    buf = _Builder()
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
        n = _unit_rows(n).astype(np.float32)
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
    if suffix == ".glb":
        doc["buffers"] = [{"byteLength": len(buf.blob)}]
        js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
        js += b" " * (-len(js) % 4)
        total = 12 + 8 + len(js) + 8 + len(buf.blob)
        data = b"".join(
            [
                struct.pack("<4sII", _GLB_MAGIC, 2, total),
                struct.pack("<II", len(js), _CHUNK_JSON),
                js,
                struct.pack("<II", len(buf.blob), _CHUNK_BIN),
                bytes(buf.blob),
            ]
        )
    else:
        uri = "data:application/octet-stream;base64," + base64.b64encode(bytes(buf.blob)).decode(
            "ascii"
        )
        doc["buffers"] = [{"byteLength": len(buf.blob), "uri": uri}]
        data = json.dumps(doc, indent=1).encode("utf-8")
    return atomic_write(path, data)
