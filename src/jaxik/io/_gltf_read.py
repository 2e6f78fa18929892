"""Reading glTF: the node tree, the bones chosen from it (`Rig`), animation channels and their
sampling, and meshes brought to the skeleton's world frame. `jaxik.io.gltf` documents the rules."""

from __future__ import annotations

import warnings

import numpy as np

from .. import _npquat
from ..mesh import Mesh, normalize_weights, vertex_normals
from ._gltf_container import GltfFile, unit_rows

_SCALE_TOL = 1e-5  # relative spread below which a scale counts as uniform


# ----------------------------------------------------------------------------------------------
# node transforms


def trs_matrix(t, q_wxyz, s) -> np.ndarray:
    """4x4 matrices `(..., 4, 4)` of translations, wxyz rotations and per-axis scales."""
    m = np.zeros((*np.shape(t)[:-1], 4, 4))
    m[..., :3, :3] = _npquat.to_matrix(q_wxyz) * np.asarray(s)[..., None, :]
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def decompose(m: np.ndarray, where: str, err):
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
    return m[:3, 3].copy(), _npquat.from_matrix(r), s


class NodeTree:
    """The file's nodes: parents, children, rest TRS (rotations wxyz) and names, validated."""

    def __init__(self, f: GltfFile):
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
                self.t[i], self.r[i], self.s[i] = decompose(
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
        return trs_matrix(self.t[i], self.r[i], self.s[i])

    def world(self, i: int) -> np.ndarray:
        m = np.eye(4)
        for j in reversed(self.path_up(i)):
            m = m @ self.local(j)
        return m


def unique_names(names: list[str]) -> list[str]:
    """`names` with each repeat made unique by appending `_<index>`."""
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


class Rig:
    """Which nodes are bones, in which order, and how their scales are folded away."""

    def __init__(self, f: GltfFile, nodes: NodeTree, scene: int | None):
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
            js = f.require(skin, "joints", list, f"skins[{s}].joints")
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
        self.names = unique_names(names)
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
            m = m @ trs_matrix(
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
        if all((t[:, j] == t[:1, j]).all() and (r[:, j] == r[:1, j]).all() for j in self.above):
            # the nodes above do not move (none, or an armature): the frame loop below with
            # the same `top` every frame, its rotation for every frame at once
            top = np.eye(4)
            for j in self.above:
                top = top @ trs_matrix(t[0, j], r[0, j], np.full(3, 1.0) * np.mean(self.nodes.s[j]))
            lin = top[:3, :3] / np.linalg.norm(top[:3, 0])
            q = np.broadcast_to(_npquat.from_matrix(lin), (frames, 4))
            rot[:, 0] = _npquat.normalize(_npquat.multiply(q, r[:, rn]))
            if self.above:
                for f_ in range(frames):  # the loop's own matrix-vector products
                    root[f_] = top[:3, 3] + top[:3, :3] @ t[f_, rn]
            else:  # the identity's products are exact in any order
                root[:] = top[:3, 3] + np.einsum("ij,fj->fi", top[:3, :3], t[:, rn])
            off[:, 0] = root
            return root, rot, off
        for f_ in range(frames):
            top = np.eye(4)
            for j in self.above:
                top = top @ trs_matrix(
                    t[f_, j], r[f_, j], np.full(3, 1.0) * np.mean(self.nodes.s[j])
                )
            lin = top[:3, :3] / np.linalg.norm(top[:3, 0])
            rot[f_, 0] = _npquat.normalize(_npquat.multiply(_npquat.from_matrix(lin), r[f_, rn]))
            root[f_] = top[:3, 3] + top[:3, :3] @ t[f_, rn]
        off[:, 0] = root
        return root, rot, off


# ----------------------------------------------------------------------------------------------
# meshes


def _primitive_faces(f: GltfFile, prim: dict, pf: str, nv: int) -> np.ndarray | None:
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


def _read_mesh(f: GltfFile, m: int, n_joints: int | None):
    """Positions, normals, faces, influences, weights of all triangle primitives of mesh `m`."""
    mesh = f.doc["meshes"][m]
    mf = f"meshes[{m}]"
    parts = []
    for p, prim in enumerate(f.require(mesh, "primitives", list, f"{mf}.primitives")):
        pf = f"{mf}.primitives[{p}]"
        attrs = f.require(prim, "attributes", dict, f"{pf}.attributes")
        pos = f.accessor(
            f.require(attrs, "POSITION", int, f"{pf}.attributes.POSITION"),
            f"{pf}.attributes.POSITION",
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


def skinned_mesh(f, nodes, rig, node, rest_world, dtype):
    """The `Mesh` of a node with a skin, in the skeleton's world frame at bind (or `None`)."""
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
        nrm = unit_rows(nrm @ np.linalg.inv(ref[:3, :3]))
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


def rigid_mesh(f, nodes, rig, node, rest_world, dtype):
    """The `Mesh` of a node without a skin, bound rigidly to its nearest bone ancestor (or
    `None`, with a warning, when it has none)."""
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
    nrm = unit_rows(nrm @ np.linalg.inv(world[:3, :3]))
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
