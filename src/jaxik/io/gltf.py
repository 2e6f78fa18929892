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

This module holds the public functions and the frame-rate rule; the container and accessors
are in `_gltf_container.py`, nodes, rig, animations and meshes in `_gltf_read.py`, and the
writer in `_gltf_write.py`.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .._atomic import atomic_write
from ..mesh import Character, Mesh, rest_world_transforms
from ..pose import Motion, Pose
from ..skeleton import Skeleton
from ._gltf_container import GltfFile
from ._gltf_keys import animation_channels, key_chunks, sample_range
from ._gltf_read import NodeTree, Rig, rigid_mesh, skinned_mesh, unique_names
from ._gltf_write import encode

__all__ = ["load_gltf", "save_gltf", "iter_gltf", "GltfChunks", "FPS_CANDIDATES"]

# Frame rates tried, in order, when load_gltf is given no fps (and the file's animation has no
# `extras.fps`, which save_gltf writes): the first on which every key time lands (within 1e-3
# frame and the float32 time's last place, `_slack`) wins; otherwise the rate of the median
# key spacing.
FPS_CANDIDATES = (24.0, 25.0, 30.0, 60.0, 50.0, 48.0, 120.0, 100.0)
_ANIM_SCALE_TOL = 1e-4  # relative change of an animated scale that earns a warning


def _slack(t, fps: float):
    """How far from its frame a key time stored in float32 (as glTF stores them) may be, in
    frames: 1e-3, plus a unit in the last place of the time (6e-5 s 15 minutes in, which at
    120 fps is 0.007 frames)."""
    ulp = np.spacing(np.abs(np.asarray(t, np.float64)).astype(np.float32)).astype(np.float64)
    return 1e-3 + fps * ulp


def _aligned(t: np.ndarray, fps: float) -> bool:
    x = t * fps
    return bool((np.abs(x - np.round(x)) < _slack(t, fps)).all())


def _infer_fps(all_times: list, hint=None) -> float:
    """The animation's frame rate: the writer's `extras.fps`, a common rate on which every
    key lands, or else the rate of the median key spacing. The times (arrays or `KeyTimes`)
    are read a range at a time, every rate tried on each range; only the median spacing, for
    keys no rate fits, needs them all at once."""
    rates = list(FPS_CANDIDATES)
    if isinstance(hint, int | float) and not isinstance(hint, bool) and 0 < hint < 1e5:
        rates.insert(0, float(hint))
    distinct = list({id(times): times for times in all_times}.values())  # channels share them
    for times in distinct:
        for t in key_chunks(times):
            rates = [fps for fps in rates if _aligned(t, fps)]
    if rates:
        return rates[0]
    t = np.unique(np.concatenate([t for times in distinct for t in key_chunks(times)]))
    if len(t) > 1:
        return float(np.clip(1.0 / np.median(np.diff(t)), 1.0, 1000.0))
    return 30.0


def _rig(f: GltfFile, scene):
    """The node tree, the rig, the skeleton from the rest TRS, its rest offsets per bone and
    rest world transforms."""
    nodes = NodeTree(f)
    if nodes.n == 0:
        raise f.error("the file has no nodes", "nodes")
    rig = Rig(f, nodes, scene)
    t0, r0, s0 = nodes.t[None], nodes.r[None], nodes.s[None]
    _, rest_rot, rest_off = rig.pose_arrays(t0, r0, s0)
    dtype = np.float64  # the constructors store what jax allows (float32 without x64)
    skeleton = Skeleton(
        rig.names, rig.parents, rest_off[0].astype(dtype), rest_rot[0].astype(dtype)
    )
    return nodes, rig, skeleton, rest_off, rest_world_transforms(skeleton)


class GltfChunks:
    """A glTF file opened to be read a chunk of frames at a time (`iter_gltf`): `skeleton`,
    `path`, and `animations`, by name, each with `skeleton`, `fps`, `num_frames`,
    `animation`, `dtype` and `arrays()`, the chunks as `(root_position, rotations,
    translations or None)` float64 arrays whose concatenation is `load_gltf`'s motion, bit
    for bit. The file and its buffer files are opened, not read: each chunk reads the keys its
    frames fall between (meshes are not read)."""

    def __init__(self, path, chunk: int = 4096, *, fps=None, scene=None):
        if chunk < 1:
            raise ValueError(f"chunk must be a positive number of frames, got {chunk}")
        self.path, self.chunk = os.fspath(path), int(chunk)
        path = Path(path)
        f = GltfFile(path, mapped=True)
        _, rig, self.skeleton, rest_off, rest_world = _rig(f, scene)
        nodes = rig.nodes
        found = _animations(f, nodes, rig, rest_off, rest_world, fps, path, lazy=True)
        self.animations = {name: _AnimationChunks(self, anim) for name, anim in found.items()}


class _AnimationChunks:
    def __init__(self, source: GltfChunks, anim: GltfAnimation):
        self.path, self.chunk, self.skeleton = source.path, source.chunk, source.skeleton
        self.fps, self.num_frames, self.animation = anim.fps, anim.num_frames, anim.animation
        self.dtype = np.dtype(np.float64)
        self._anim = anim

    def arrays(self):
        for lo in range(0, self.num_frames, self.chunk):
            yield self._anim.arrays(lo, lo + self.chunk)


def iter_gltf(path: str | os.PathLike, chunk: int = 4096, *, fps=None, scene=None) -> GltfChunks:
    """A glTF file opened to be read `chunk` frames at a time (`GltfChunks`): a long
    animation's memory is the chunk, not the clip: key times and values are read a range at
    a time. **Raises:**
    `FormatError` as `load_gltf`."""
    return GltfChunks(path, chunk, fps=fps, scene=scene)


def _animations(f, nodes, rig, rest_off, rest_world, fps, path, lazy=False) -> dict:
    """The file's animations with node channels, as `GltfAnimation`s by name."""
    anims = f.doc.get("animations", [])
    channels = [animation_channels(f, a, lazy) for a in range(len(anims))]
    if fps is not None and (not math.isfinite(float(fps)) or float(fps) <= 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    size = max(float(np.ptp(rest_world[:, :3, 3], axis=0).max()), 1e-9)
    names = unique_names([a.get("name") or f"animation{i}" for i, a in enumerate(anims)])
    out = {}
    for a, chans in enumerate(channels):
        if not chans:
            continue
        extras = anims[a].get("extras")
        hint = extras.get("fps") if isinstance(extras, dict) else None
        rate = float(fps) if fps is not None else _infer_fps([c[3] for c in chans], hint)
        out[names[a]] = GltfAnimation(nodes, rig, chans, rate, names[a], rest_off, size, path)
    return out


class GltfAnimation:
    """One animation sampled at frames `k / fps` (`arrays(lo, hi)`: frames `lo:hi` as
    `(root_position, rotations, translations or None)` float64), a range of frames at a
    time from channels read whole or, from a mapped file, a range of keys at a time. Opening
    it scans every frame once for what the whole clip decides: whether bones below the root
    have animated translations, and (a warning) how far an animated scale strays."""

    SCAN = 4096  # frames the opening scan samples at a time

    def __init__(self, nodes, rig, chans, rate, name, rest_off, size, path):
        self.nodes, self.rig, self.chans, self.fps, self.animation = nodes, rig, chans, rate, name
        t_end = max(c[3][-1] for c in chans)
        self.num_frames = int(math.ceil(t_end * rate - float(_slack(t_end, rate)))) + 1
        moved = False
        strays = {}  # node -> largest relative stray of its animated scale
        for node, what, interp, keys, values in chans:
            if what == "rotation":
                continue
            for lo in range(0, self.num_frames, self.SCAN):
                v = sample_range(keys, values, interp, self._times(lo, lo + self.SCAN), False)
                if what == "translation":
                    if node in rig.bone_of and rig.bone_of[node] != 0:
                        b = rig.bone_of[node]
                        dev = np.abs(rig.parent_scale(b) * v - rest_off[0, b]).max()
                        moved |= bool(dev > 1e-5 * size)
                else:
                    rel = np.abs(v - nodes.s[node]).max() / max(
                        float(np.abs(nodes.s[node]).max()), 1e-30
                    )
                    strays[node] = max(strays.get(node, 0.0), rel)
        for node, rel in strays.items():
            if rel > _ANIM_SCALE_TOL and (node in rig.bone_of or node in rig.above):
                warnings.warn(
                    f"{path.name}: animation {name!r} scales node {nodes.names[node]!r} by "
                    f"up to {rel:.3g} relative to its rest scale; animated scale is not "
                    "represented and was ignored",
                    UserWarning,
                    stacklevel=4,
                )
        self.moved_translation = moved

    def _times(self, lo: int, hi: int) -> np.ndarray:
        return np.arange(lo, min(hi, self.num_frames)) / self.fps

    def arrays(self, lo: int, hi: int):
        times = self._times(lo, hi)
        count, nodes = len(times), self.nodes
        t = np.repeat(nodes.t[None], count, 0)
        r = np.repeat(nodes.r[None], count, 0)
        for node, what, interp, keys, values in self.chans:
            if what == "translation":
                t[:, node] = sample_range(keys, values, interp, times, False)
            elif what == "rotation":
                r[:, node] = sample_range(keys, values, interp, times, True)
        s = np.repeat(nodes.s[None], count, 0)
        root, rot, off = self.rig.pose_arrays(t, r, s)
        trans = off.astype(np.float64) if self.moved_translation else None
        return root.astype(np.float64), rot.astype(np.float64), trans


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
    f = GltfFile(path)
    nodes, rig, skeleton, rest_off, rest_world = _rig(f, scene)
    dtype = np.float64  # the constructors store what jax allows (float32 without x64)
    # meshes
    meshes = []
    for i in range(nodes.n):
        nd = f.doc["nodes"][i]
        if "mesh" not in nd:
            continue
        if "skin" in nd:
            mesh = skinned_mesh(f, nodes, rig, i, rest_world, dtype)
        else:
            mesh = rigid_mesh(f, nodes, rig, i, rest_world, dtype)
        if mesh is not None:
            meshes.append(mesh)
    animations: dict[str, Motion] = {}
    for name, anim in _animations(f, nodes, rig, rest_off, rest_world, fps, path).items():
        root, rot, trans = anim.arrays(0, anim.num_frames)
        animations[name] = Motion(Pose(root, rot, trans), anim.fps)
    return Character(skeleton, meshes, animations, up_axis=1, unit=1.0, name=path.stem)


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
    data = encode(skeleton, anims, meshes, glb=suffix == ".glb")
    return atomic_write(path, data)
