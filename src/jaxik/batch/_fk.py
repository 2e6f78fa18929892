"""`batch fk`: world positions (and optionally rotations) of every clip, as `.npz`.

Frames are independent in FK, so a clip runs as fixed-size chunks of frames (the last one
padded by repeating its final frame): every clip of a rig compiles one program (two with the
short-clip size), whatever its length. A BVH file is read chunk by chunk (`iter_bvh`), its
rows converted to poses inside the FK program (`rows_pose`), and its `.npz` written as the
chunks come, so a long take's memory is bounded by the chunk, not by the take; other formats
are loaded whole. The skeleton is an argument of the jitted FK, not a
constant in it, so rigs with the same bone tree but other proportions share the program too.
With several local devices each chunk is split over them along the frame axis.
"""

from __future__ import annotations

import contextlib
import functools
import io
import itertools
import math
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .._atomic import atomic_file, atomic_write
from ..io.bvh import BVHChunks, iter_bvh
from ..io.gltf import GltfChunks, iter_gltf
from ..io.ikf import IKFChunks, iter_ikf
from ..pose import Motion, Pose
from ._engine import Outcome
from ._library import Clip, output_name

__all__ = ["FK", "fk_frames"]

CHUNK = 4096
UP_FRAMES = 2000  # frames the up axis and height are estimated from (ground.estimate_up's cap)
SHORT = 512  # clips up to this many frames run in one chunk of this size
# a BVH file up to this size is read whole, once, and hashed and parsed from those bytes;
# a larger one is streamed (memory bounded by the chunk)
WHOLE_BYTES = 8 << 20
# FK calls of up to this many frames run as one chunk, longer ones scanned in chunks of it.
# Measured (best of three, 2-core CPU): as one chunk, 4,096 frames run at 1.4-1.7 M frames/s
# on CMU's 38 bones and 1.0-1.2 M on a 22-joint rig, against 1.1 M and 0.75 M in `fk`'s
# default chunks (1,724 and 2,621 frames); beyond about 16,000 frames the scan pays again.
SCAN = 8192


def _pose_fk(skeleton, pose, rotations: bool):
    from ..fk import fk

    world = fk(skeleton, pose, chunk=SCAN)
    return world if rotations else world.positions


@functools.cache
def _fk_program():
    from .. import _xla

    # kept as an executable (`_xla.filter_jit`): a later process loads it without tracing
    # or lowering, which for a library of short clips is most of a rig's first call
    return _xla.filter_jit(_pose_fk)


def rows_pose(key: tuple, offsets, data):
    """`jaxik.io.bvh.PoseLayout.arrays` in JAX, for a layout given by its `key()`: the `Pose`
    of BVH rows `data (frames, channels)`, computed in `data`'s precision.

    Inside the FK program the Euler conversion fuses with the compose that follows: measured
    on the 22-joint library, numpy's float64 conversion and the copies to float32 were about
    a seventh of a `batch fk` run."""
    import jax.numpy as jnp

    from .. import _npquat

    bones, add, root_cols, moved, groups = key
    m = data.shape[0]
    root = [jnp.broadcast_to(offsets[0, a], (m,)) for a in range(3)]
    for axis, col in root_cols:
        root[axis] = root[axis] + data[:, col] if add else data[:, col]
    translations = None
    if moved:
        translations = jnp.broadcast_to(offsets, (m, bones, 3))
        for bone, axis, col in moved:
            translations = translations.at[:, bone, axis].set(data[:, col])
    per_bone: list = [None] * bones
    for axes, members, cols in groups:
        half = data[:, np.asarray(cols)] * (np.pi / 360.0)  # (frames, members, axes)
        c, s = jnp.cos(half), jnp.sin(half)
        k = range(len(axes))
        w, v = _npquat.compose_axes([c[..., i] for i in k], [s[..., i] for i in k], axes)
        zero = jnp.zeros_like(w)
        q = jnp.stack([w, *(zero if x is None else x for x in v)], -1)
        for j, b in enumerate(members):
            per_bone[b] = q[:, j]
    one = jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0, 0.0], data.dtype), (m, 4))
    rotations = jnp.stack([one if q is None else q for q in per_bone], 1)
    return Pose(jnp.stack(root, -1), rotations, translations)


def _rows_fk(skeleton, data, key: tuple, rotations: bool):
    from ..fk import fk

    world = fk(skeleton, rows_pose(key, skeleton.offsets, data), chunk=SCAN)
    return world if rotations else world.positions


@functools.cache
def _rows_program():
    from .. import _xla

    return _xla.filter_jit(_rows_fk)


# id -> (skeleton, its float32 copy): `ChunkedFK`'s, kept with the skeleton so the id stays its
_DEVICE_RIGS: dict = {}

# (tree structure, chunk shapes) of every FK call so far: each compiles once, so its size is
# the number of FK programs this process compiled
_SIGNATURES: set = set()


def _sharding(frames: int):
    """Frame-axis sharding over the local devices, or None with one device (or a chunk that
    does not split evenly)."""
    import jax

    devices = jax.local_devices()
    if len(devices) < 2 or frames % len(devices):
        return None
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    return NamedSharding(Mesh(np.asarray(devices), ("frames",)), PartitionSpec("frames"))


class ChunkedFK:
    """The jitted FK of one rig, called chunk by chunk (float32 numpy in and out): each chunk
    is run in calls of one size, the last call padded by repeating its last frame, so every
    clip of a rig compiles one program (two with the short-clip size).

    `submit` starts a chunk and `fetch` waits for it, so that the caller can read the next
    chunk while XLA computes this one; calling the object does both. With `positions_only`
    the program leaves the world rotations out (about a third faster: `batch fk` without
    `--rotations`); otherwise they are computed and handed out on request, so that callers
    asking for both share one program."""

    def __init__(self, skeleton, frames: int, chunk: int, *, positions_only: bool = False):
        import jax
        import jax.numpy as jnp

        self.size = min(chunk, SHORT) if frames <= SHORT else chunk
        # the clips of a rig share its `Skeleton` (the BVH reader keeps one per header), and
        # so its float32 copy on the device
        held = _DEVICE_RIGS.get(id(skeleton))
        if held is None or held[0] is not skeleton:
            if len(_DEVICE_RIGS) >= 64:
                _DEVICE_RIGS.pop(next(iter(_DEVICE_RIGS), None), None)
            held = (skeleton, jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), skeleton))
            _DEVICE_RIGS[id(skeleton)] = held
        self.skeleton = held[1]
        self.sharding = _sharding(self.size)
        self.full = not positions_only
        self.key = None

    def _calls(self, arrays, program, *, key=None):
        import jax

        m = len(arrays[0])
        started = []
        for a in range(0, m, self.size):
            b = min(a + self.size, m)
            idx = None if b - a == self.size else np.minimum(np.arange(a, a + self.size), b - 1)
            parts = [x if x is None else (x[a:b] if idx is None else x[idx]) for x in arrays]
            if self.sharding is not None:
                parts = [x if x is None else jax.device_put(x, self.sharding) for x in parts]
            args = (self.skeleton, *parts)
            if key is None:
                args = (self.skeleton, Pose(parts[1], parts[0], parts[2]))
            if not started:  # every call of a clip has the first one's shapes
                leaves = tuple((x.shape, x.dtype) for x in jax.tree.leaves(args))
                _SIGNATURES.add((jax.tree.structure(args), leaves, program, key, self.full))
            world = program(*args, self.full) if key is None else program(*args, key, self.full)
            started.append((world, b - a))
        return started

    def _check(self, rotations: bool) -> None:
        if rotations and not self.full:
            raise ValueError("this FK leaves the rotations out (positions_only)")

    def submit(self, rot, root, trans, rotations: bool):
        """Start FK of one chunk of pose arrays; `fetch` the result."""
        self._check(rotations)
        return self._calls([rot, root, trans], _fk_program()), rotations

    def submit_rows(self, data, layout, rotations: bool):
        """Start FK of one chunk of BVH rows `data (frames, channels)` laid out as `layout` (a
        `PoseLayout`), converted inside the program; `fetch` the result."""
        self._check(rotations)
        if self.key is None:
            self.key = layout.key()
        data = np.asarray(data, np.float32)
        return self._calls([data], _rows_program(), key=self.key), rotations

    def fetch(self, handle):
        """`(positions (frames, bones, 3), rotations (frames, bones, 4) or None)` of a chunk
        `submit` started."""
        started, rotations = handle
        pos = [np.asarray(w.positions if self.full else w)[:m] for w, m in started]
        rot = [np.asarray(w.rotations)[:m] for w, m in started] if rotations else None
        one = len(started) == 1
        return (pos[0] if one else np.concatenate(pos)), (
            None if rot is None else (rot[0] if one else np.concatenate(rot))
        )

    def __call__(self, rot, root, trans, rotations: bool):
        return self.fetch(self.submit(rot, root, trans, rotations))


def as_float32(a):
    return None if a is None else np.asarray(a, np.float32)


def fk_frames(
    skeleton,
    pose: Pose,
    chunk: int = CHUNK,
    *,
    rotations: bool = False,
    positions_only: bool = False,
):
    """World positions `(frames, bones, 3)` (and rotations `(frames, bones, 4)`) of a clip's
    pose, computed in chunks of `chunk` frames (numpy float32 out); `positions_only` runs
    `ChunkedFK`'s positions-only program (`batch fk` without rotations streams with it)."""
    n = pose.rotations.shape[0]
    run = ChunkedFK(skeleton, n, chunk, positions_only=positions_only)
    rot, root, trans = (
        as_float32(pose.rotations),
        as_float32(pose.root_position),
        as_float32(pose.translations),
    )
    return run(rot, root, trans, rotations)


def open_chunks(source: Path | Clip, chunk: int):
    """A BVH, `.ikf` or glTF file opened to be read `chunk` frames at a time (`BVHChunks`,
    `IKFChunks`, `GltfChunks`), or another format's file loaded whole
    (`jaxik.io.load_character`).

    `source` a library's `Clip`: its `fingerprint` is of what is read. A BVH file of up to
    `WHOLE_BYTES` is read once, hashed and parsed from those bytes; any other is hashed just
    before it is opened (`Clip.changed` then tells whether it was replaced meanwhile)."""
    path = source.path if isinstance(source, Clip) else source
    suffix = Path(path).suffix.lower()
    if isinstance(source, Clip):
        if suffix == ".bvh" and source.size <= WHOLE_BYTES:
            return iter_bvh(path, chunk, data=source.read())
        source.fingerprint  # noqa: B018 - the hash of what is about to be read
    if suffix == ".bvh":
        return iter_bvh(path, chunk)
    if suffix == ".ikf":
        return iter_ikf(path, chunk)
    if suffix in (".gltf", ".glb"):
        return iter_gltf(path, chunk)
    from ..io import load_character

    return load_character(path)


def chunked_animations(source, where: str) -> dict | None:
    """A chunked file's animations by name, each read chunk by chunk (`arrays()`), or None
    for a `Character` loaded whole. The name of a BVH file's one motion is its stem; of an
    `.ikf` file's, the file's animation name.

    **Raises:** `ValueError` naming the file (`where`) when it has no motion."""
    if isinstance(source, BVHChunks):
        return {Path(source.path).stem: source}
    if isinstance(source, IKFChunks):
        found = {source.animation: source} if source.num_frames else {}
    elif isinstance(source, GltfChunks):
        found = source.animations
    else:
        return None
    if not found:
        raise ValueError(f"{where} has no motion, only a rest pose")
    return found


def exact_fps(fps: float) -> float:
    """The frame rate a file's rate stands for: `fps` is `1 / frame time` of a frame time
    written with a few decimals (BVH's `Frame Time: 0.0333333`); where a whole number of
    frames a second, or an NTSC rate (`k * 1000 / 1001`), is within the rounding of those
    decimals (half a unit of the last one), that rate; else `fps` as it is. The decimals are
    the fewest that give the frame time back, which is what the file wrote less any trailing
    zeros (a coarser rounding, so the test only widens)."""
    if not (math.isfinite(fps) and fps > 0):
        return fps
    dt = 1.0 / fps
    # the decimals of the frame time as written (1 / fps may differ from it in the last bit)
    places = next((k for k in range(1, 13) if abs(round(dt, k) - dt) <= 1e-12 * dt), None)
    if places is None:
        return fps
    half = 0.5 * 10.0**-places
    lo, hi = 1.0 / (dt + half), 1.0 / max(dt - half, 1e-300)
    near = round(fps)
    for rate in (float(near), round(fps * 1.001) * 1000.0 / 1001.0):
        if rate > 0 and lo <= rate <= hi:
            return rate
    return fps


def describe(skeleton, spread: Motion, positions, fps: float, clip: Clip, units: str) -> dict:
    """What an output `.npz` says about where it came from: `source` (the input's path in the
    library) and `source_sha256` (of the bytes read), `units` (of its positions: the source
    format's, `"m"` for glTF, `"as in the source"` for formats that do not say), `up_axis`
    (0-2) and `height` (standing, those units) from `ground.estimate_up` on the `spread`
    frames and their `positions`, `end_sites` (per bone: a BVH End Site, no channels of its
    own), `fps` (`exact_fps`) and `fps_as_read`."""
    from ..ground import estimate_up

    if spread.num_frames == 0:  # no frame to decide from: the rest pose's evidence
        spread, positions = None, None
    up = estimate_up(skeleton, spread, positions=positions)
    return {
        "source": np.asarray(clip.rel),
        "source_sha256": np.asarray(clip.digest),
        "units": np.asarray(units),
        "up_axis": np.int32(up.axis),
        "height": np.float64(up.height),
        "end_sites": np.asarray(skeleton.end_sites, bool),
        "fps": np.float64(exact_fps(fps)),
        "fps_as_read": np.float64(fps),
    }


def _host(pose: Pose) -> tuple:
    t = pose.translations
    return (
        np.asarray(pose.root_position),
        np.asarray(pose.rotations),
        t if t is None else np.asarray(t),
    )


def _rows_of(arrays, k) -> Pose:
    """The `Pose` of frames `k` of `(root, rotations, translations or None)` arrays."""
    root, rot, trans = arrays
    return Pose(root[k], rot[k], None if trans is None else trans[k])


def _host_pose(root, rot, trans) -> Pose:
    """`Pose(root, rot, trans)` of numpy arrays, holding them as numpy arrays of the dtype
    `Pose` gives them (`jaxik.skeleton.as_array`'s) rather than moving them to the device:
    `describe` reads them back in numpy, once a clip."""
    import jax

    leaves = [a for a in (root, rot, trans) if a is not None]
    leaves = [np.asarray(a, jax.dtypes.canonicalize_dtype(a.dtype)) for a in leaves]
    return jax.tree.unflatten(_pose_structure(trans is not None), leaves)


@functools.cache
def _pose_structure(translations: bool):
    import jax

    trans = np.zeros((1, 1, 3)) if translations else None
    return jax.tree.structure(Pose(np.zeros((1, 3)), np.zeros((1, 1, 4)), trans))


def _joined(poses: list, fps: float) -> Motion:
    """The `Motion` of the spread frames' poses gathered chunk by chunk (`Pose`s or arrays)."""
    parts = [_host(p) if isinstance(p, Pose) else p for p in poses]
    if not parts:
        return Motion(Pose(np.zeros((0, 3)), np.zeros((0, 0, 4))), fps)
    root = np.concatenate([p[0] for p in parts])
    rot = np.concatenate([p[1] for p in parts])
    trans = None
    if parts[0][2] is not None:
        trans = np.concatenate([p[2] for p in parts])
    return Motion(_host_pose(root, rot, trans), fps)


def units_of(path) -> str:
    """The unit a file format fixes for its positions (glTF: metres), or that it fixes none."""
    return "m" if Path(path).suffix.lower() in (".gltf", ".glb") else "as in the source"


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _npy_header(member, shape, dtype) -> None:
    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False}
    np.lib.format.write_array_header_1_0(member, {**header, "shape": tuple(shape)})


class FK:
    """The `batch fk` job: one `.npz` per clip (per animation for files holding several) with
    `positions (frames, bones, 3)` float32 world positions, `rotations (frames, bones, 4)`
    (wxyz) with `rotations=True`, and `bones`, `parents`, `fps`.

    **Arguments:** `rotations` to write world rotations too; `chunk` frames per FK call (and
    per read of a BVH file: what bounds memory on a long take).
    """

    name = "fk"
    hashes_what_it_reads = True  # `load` sets each clip's fingerprint (`open_chunks`)

    @staticmethod
    def programs() -> int:
        """FK programs compiled in this process so far (one per rig and chunk size)."""
        return len(_SIGNATURES)

    def __init__(self, *, rotations: bool = False, chunk: int = CHUNK):
        if chunk < 1:
            raise ValueError(f"chunk must be a positive number of frames, got {chunk}")
        self.rotations = bool(rotations)
        self.chunk = int(chunk)

    def load(self, clip: Clip):
        """What `run_clip` takes for `clip`: a BVH, `.ikf` or glTF file opened to be read
        `chunk` frames at a time (`open_chunks`), so that a long take's memory is bounded by
        the chunk."""
        return open_chunks(clip, self.chunk)

    def _run_stream(self, clip_in, clip: Clip, out_dir: Path, animation=None) -> str:
        """One animation of a file read chunk by chunk: FK of each chunk written to the
        `.npz` as it comes (rotations through a temporary file, a zip member being written at
        a time); returns the output's name (`animation` in it, for a file of several). A BVH
        file's rows are converted inside the FK program; the others' quaternions go in as
        they are."""
        sk, n = clip_in.skeleton, clip_in.num_frames
        run = ChunkedFK(sk, n, self.chunk, positions_only=not self.rotations)
        units = units_of(clip.path)
        rel = output_name(clip.rel, animation, ".npz")
        path = Path(out_dir) / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.ExitStack() as stack:
            f = stack.enter_context(atomic_file(path, "positions"))
            spool = tempfile.TemporaryFile(dir=path.parent) if self.rotations else None
            if spool is not None:
                stack.enter_context(spool)
            zf = stack.enter_context(zipfile.ZipFile(f, "w", zipfile.ZIP_STORED))
            # the up axis and height from evenly spread frames, gathered as the chunks pass
            spread = np.linspace(0, n - 1, min(n, UP_FRAMES)).round().astype(int)
            spread_pos = np.empty((len(spread), sk.num_bones, 3), np.float32)
            poses: list = []
            with zf.open("positions.npy", "w", force_zip64=True) as member:
                _npy_header(member, (n, sk.num_bones, 3), "<f4")
                done, read, pending = 0, 0, None
                bvh = isinstance(clip_in, BVHChunks)
                # one chunk in flight: the next one is read while XLA computes this one
                source = clip_in.rows() if bvh else clip_in.arrays()
                for data in itertools.chain(source, [None]):
                    started = None
                    if data is not None:
                        m = len(data) if bvh else len(data[1])
                        k = spread[(spread >= read) & (spread < read + m)] - read
                        poses.append(clip_in.layout.arrays(data[k]) if bvh else _rows_of(data, k))
                        read += m
                    if data is not None and bvh:
                        started = run.submit_rows(data, clip_in.layout, self.rotations)
                    elif data is not None:
                        rot, root, trans = (as_float32(a) for a in (data[1], data[0], data[2]))
                        started = run.submit(rot, root, trans, self.rotations)
                    if pending is not None:
                        pos, r = run.fetch(pending)
                        member.write(np.ascontiguousarray(pos, "<f4").data)
                        if spool is not None:
                            spool.write(np.ascontiguousarray(r, "<f4").data)
                        k = np.flatnonzero((spread >= done) & (spread < done + len(pos)))
                        spread_pos[k] = pos[spread[k] - done]
                        done += len(pos)
                    pending = started
            if done != n:  # the reader checks the row count; this guards the header's shape
                raise ValueError(f"{clip.rel}: read {done} frames, the file declares {n}")
            small = {
                "bones": np.asarray(sk.names),
                "parents": np.asarray(sk.parents, np.int32),
                **describe(sk, _joined(poses, clip_in.fps), spread_pos, clip_in.fps, clip, units),
            }
            for key, value in small.items():
                with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, value)
            if spool is not None:
                spool.seek(0)
                with zf.open("rotations.npy", "w", force_zip64=True) as member:
                    _npy_header(member, (n, sk.num_bones, 4), "<f4")
                    shutil.copyfileobj(spool, member, 1 << 20)
        return rel

    def run_clip(self, character, clip: Clip, out_dir: Path) -> Outcome:
        streams = chunked_animations(character, clip.rel)
        if streams is not None:
            several = len(streams) > 1
            outputs, info = [], []
            for name, stream in streams.items():
                outputs.append(self._run_stream(stream, clip, out_dir, name if several else None))
                info.append({"animation": name, "frames": stream.num_frames, "fps": stream.fps})
            frames = sum(m["frames"] for m in info)
            bones = character.skeleton.num_bones
            return Outcome(outputs, frames, info={"bones": bones, "motions": info})
        if not character.animations:
            raise ValueError(f"{clip.rel} has no motion, only a rest pose")
        several = len(character.animations) > 1
        outputs, frames, info = [], 0, []
        sk = character.skeleton
        for name, motion in character.animations.items():
            # the streamed path's program (positions only unless rotations are asked for),
            # so a file loaded whole and streamed give the same values at any XLA setting
            pos, rot = fk_frames(
                sk,
                motion.pose,
                self.chunk,
                rotations=self.rotations,
                positions_only=not self.rotations,
            )
            spread = np.linspace(0, motion.num_frames - 1, min(motion.num_frames, UP_FRAMES))
            spread = spread.round().astype(int)
            arrays = {
                "positions": pos,
                "bones": np.asarray(sk.names),
                "parents": np.asarray(sk.parents, np.int32),
                **describe(
                    sk,
                    Motion(_rows_of(_host(motion.pose), spread), motion.fps),
                    pos[spread],
                    motion.fps,
                    clip,
                    units_of(clip.path),
                ),
            }
            if rot is not None:
                arrays["rotations"] = rot
            rel = output_name(clip.rel, name if several else None, ".npz")
            path = Path(out_dir) / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(path, _npz(**arrays), "positions")
            outputs.append(rel)
            frames += motion.num_frames
            info.append({"animation": name, "frames": motion.num_frames, "fps": motion.fps})
        return Outcome(outputs, frames, info={"bones": sk.num_bones, "motions": info})
