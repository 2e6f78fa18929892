"""`batch fk`: world positions (and optionally rotations) of every clip, as `.npz`.

Frames are independent in FK, so a clip runs as fixed-size chunks of frames (the last one
padded by repeating its final frame): every clip of a rig compiles one program (two with the
short-clip size), whatever its length. A BVH file is read chunk by chunk (`iter_bvh`) and its
`.npz` written as the chunks come, so a long take's memory is bounded by the chunk, not by the
take; other formats are loaded whole. The skeleton is an argument of the jitted FK, not a
constant in it, so rigs with the same bone tree but other proportions share the program too.
With several local devices each chunk is split over them along the frame axis.
"""

from __future__ import annotations

import contextlib
import functools
import io
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .._atomic import atomic_file, atomic_write
from ..io.bvh import BVHChunks, iter_bvh
from ..pose import Pose
from ._engine import Outcome
from ._library import Clip, output_name

__all__ = ["FK", "fk_frames"]

CHUNK = 4096
SHORT = 512  # clips up to this many frames run in one chunk of this size


@functools.cache
def _fk_program():
    from .. import _xla
    from ..fk import fk

    return _xla.jit(fk)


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
    """The jitted FK of one rig at one chunk size, called chunk by chunk (float32 numpy in and
    out); a short chunk is padded by repeating its last frame."""

    def __init__(self, skeleton, frames: int, chunk: int):
        import jax
        import jax.numpy as jnp

        self.program = _fk_program()
        self.size = min(chunk, SHORT) if frames <= SHORT else chunk
        self.skeleton = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), skeleton)
        self.sharding = _sharding(self.size)
        self.first = True

    def __call__(self, rot, root, trans, rotations: bool):
        import jax

        m = len(rot)
        if m < self.size:
            idx = np.minimum(np.arange(self.size), m - 1)
            rot, root = rot[idx], root[idx]
            trans = None if trans is None else trans[idx]
        parts = [rot, root, trans]
        if self.sharding is not None:
            parts = [None if p is None else jax.device_put(p, self.sharding) for p in parts]
        args = (self.skeleton, Pose(parts[1], parts[0], parts[2]))
        if self.first:  # every chunk of a clip has the first one's shapes
            self.first = False
            _SIGNATURES.add(
                (jax.tree.structure(args), tuple((x.shape, x.dtype) for x in jax.tree.leaves(args)))
            )
        world = self.program(*args)
        pos = np.asarray(world.positions)[:m]
        return pos, (np.asarray(world.rotations)[:m] if rotations else None)


def as_float32(a):
    return None if a is None else np.asarray(a, np.float32)


def fk_frames(skeleton, pose: Pose, chunk: int = CHUNK, *, rotations: bool = False):
    """World positions `(frames, bones, 3)` (and rotations `(frames, bones, 4)`) of a clip's
    pose, computed in chunks of `chunk` frames (numpy float32 out)."""
    n = pose.rotations.shape[0]
    run = ChunkedFK(skeleton, n, chunk)
    rot, root, trans = (
        as_float32(pose.rotations),
        as_float32(pose.root_position),
        as_float32(pose.translations),
    )
    pos_out = np.empty((n, skeleton.num_bones, 3), np.float32)
    rot_out = np.empty((n, skeleton.num_bones, 4), np.float32) if rotations else None
    for a in range(0, n, run.size):
        b = min(a + run.size, n)
        pos, r = run(rot[a:b], root[a:b], None if trans is None else trans[a:b], rotations)
        pos_out[a:b] = pos
        if rot_out is not None:
            rot_out[a:b] = r
    return pos_out, rot_out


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
        """What `run_clip` takes for `clip`: a BVH file opened to be read `chunk` frames at a
        time (`jaxik.io.bvh.iter_bvh`), so that a long take's memory is bounded by the chunk;
        a file of another format loaded whole (`jaxik.io.load_character`)."""
        if clip.path.suffix.lower() == ".bvh":
            return iter_bvh(clip.path, self.chunk)
        from ..io import load_character

        return load_character(clip.path)

    def _run_stream(self, clip_in: BVHChunks, clip: Clip, out_dir: Path) -> Outcome:
        """A BVH file chunk by chunk: FK of each chunk written to the `.npz` as it comes
        (rotations through a temporary file, a zip member being written at a time)."""
        sk, n = clip_in.skeleton, clip_in.num_frames
        run = ChunkedFK(sk, n, self.chunk)
        rel = output_name(clip.rel, None, ".npz")
        path = Path(out_dir) / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.ExitStack() as stack:
            f = stack.enter_context(atomic_file(path, "positions"))
            spool = tempfile.TemporaryFile(dir=path.parent) if self.rotations else None
            if spool is not None:
                stack.enter_context(spool)
            zf = stack.enter_context(zipfile.ZipFile(f, "w", zipfile.ZIP_STORED))
            with zf.open("positions.npy", "w", force_zip64=True) as member:
                _npy_header(member, (n, sk.num_bones, 3), "<f4")
                done = 0
                for root, rot, trans in clip_in.arrays():
                    pos, r = run(
                        as_float32(rot), as_float32(root), as_float32(trans), self.rotations
                    )
                    member.write(np.ascontiguousarray(pos, "<f4").data)
                    if spool is not None:
                        spool.write(np.ascontiguousarray(r, "<f4").data)
                    done += len(pos)
            if done != n:  # the reader checks the row count; this guards the header's shape
                raise ValueError(f"{clip.rel}: read {done} frames, the file declares {n}")
            small = {
                "bones": np.asarray(sk.names),
                "parents": np.asarray(sk.parents, np.int32),
                "fps": np.float64(clip_in.fps),
            }
            for key, value in small.items():
                with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, value)
            if spool is not None:
                spool.seek(0)
                with zf.open("rotations.npy", "w", force_zip64=True) as member:
                    _npy_header(member, (n, sk.num_bones, 4), "<f4")
                    shutil.copyfileobj(spool, member, 1 << 20)
        motions = [{"animation": Path(clip_in.path).stem, "frames": n, "fps": clip_in.fps}]
        return Outcome([rel], n, info={"bones": sk.num_bones, "motions": motions})

    def run_clip(self, character, clip: Clip, out_dir: Path) -> Outcome:
        if isinstance(character, BVHChunks):
            return self._run_stream(character, clip, out_dir)
        if not character.animations:
            raise ValueError(f"{clip.rel} has no motion, only a rest pose")
        several = len(character.animations) > 1
        outputs, frames, info = [], 0, []
        sk = character.skeleton
        for name, motion in character.animations.items():
            pos, rot = fk_frames(sk, motion.pose, self.chunk, rotations=self.rotations)
            arrays = {
                "positions": pos,
                "bones": np.asarray(sk.names),
                "parents": np.asarray(sk.parents, np.int32),
                "fps": np.float64(motion.fps),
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
