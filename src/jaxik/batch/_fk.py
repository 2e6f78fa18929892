"""`batch fk`: world positions (and optionally rotations) of every clip, as `.npz`.

Frames are independent in FK, so a clip runs as fixed-size chunks of frames (the last one
padded by repeating its final frame): every clip of a rig compiles one program (two with the
short-clip size), whatever its length, and memory is bounded by the chunk. The skeleton is an
argument of the jitted FK, not a constant in it, so rigs with the same bone tree but other
proportions share the program too. With several local devices each chunk is split over them
along the frame axis.
"""

from __future__ import annotations

import functools
import io
from pathlib import Path

import numpy as np

from .._atomic import atomic_write
from ..pose import Pose
from ._engine import Outcome
from ._library import Clip, output_name

__all__ = ["FK", "fk_frames"]

CHUNK = 4096
SHORT = 512  # clips up to this many frames run in one chunk of this size


@functools.cache
def _fk_program():
    import jax

    from ..fk import fk

    return jax.jit(fk)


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


def fk_frames(skeleton, pose: Pose, chunk: int = CHUNK, *, rotations: bool = False):
    """World positions `(frames, bones, 3)` (and rotations `(frames, bones, 4)`) of a clip's
    pose, computed in chunks of `chunk` frames (numpy float32 out)."""
    import jax
    import jax.numpy as jnp

    program = _fk_program()
    n = pose.rotations.shape[0]
    size = min(chunk, SHORT) if n <= SHORT else chunk
    dtype = jnp.float32
    rot = np.asarray(pose.rotations, np.float32)
    root = np.asarray(pose.root_position, np.float32)
    trans = None if pose.translations is None else np.asarray(pose.translations, np.float32)
    sk = jax.tree.map(lambda a: jnp.asarray(a, dtype), skeleton)
    sharding = _sharding(size)
    pos_out = np.empty((n, skeleton.num_bones, 3), np.float32)
    rot_out = np.empty((n, skeleton.num_bones, 4), np.float32) if rotations else None
    for a in range(0, n, size):
        b = min(a + size, n)
        idx = np.minimum(np.arange(a, a + size), n - 1)  # pad with the last frame
        parts = [rot[idx], root[idx], None if trans is None else trans[idx]]
        if sharding is not None:
            parts = [None if p is None else jax.device_put(p, sharding) for p in parts]
        args = (sk, Pose(parts[1], parts[0], parts[2]))
        if a == 0:  # every chunk of a clip has the first one's shapes
            _SIGNATURES.add(
                (jax.tree.structure(args), tuple((x.shape, x.dtype) for x in jax.tree.leaves(args)))
            )
        world = program(*args)
        pos_out[a:b] = np.asarray(world.positions)[: b - a]
        if rotations:
            rot_out[a:b] = np.asarray(world.rotations)[: b - a]
    return pos_out, rot_out


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


class FK:
    """The `batch fk` job: one `.npz` per clip (per animation for files holding several) with
    `positions (frames, bones, 3)` float32 world positions, `rotations (frames, bones, 4)`
    (wxyz) with `rotations=True`, and `bones`, `parents`, `fps`.

    **Arguments:** `rotations` to write world rotations too; `chunk` frames per FK call.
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

    def run_clip(self, character, clip: Clip, out_dir: Path) -> Outcome:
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
