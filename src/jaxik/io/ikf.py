"""The `.ikf` skeleton file (Ju & Im 2008, Fig. 3): a binary, little-endian, versioned format.

SKELETON HEADER, one BONE HEADER per bone, the CHILD BONE INDEX LIST, then ANIMATION KEY FRAME
INFORMATION (per key: time, and per bone a displacement and a rotation quaternion). The byte
layout is specified in docs/formats.md; this module follows it field by field. Reading
validates every field and raises `FormatError` naming the field and its byte offset. Writing
is atomic, and float64 (or float32) data round-trips bit for bit.
"""

from __future__ import annotations

import dataclasses
import mmap
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .. import _npquat
from .._atomic import atomic_write
from ..mesh import Character
from ..pose import Motion, Pose
from ..skeleton import Skeleton
from ._binary import FormatError, OpenFile, Reader, Writer

__all__ = ["load_ikf", "save_ikf", "iter_ikf", "IKFChunks", "IKF_MAGIC", "IKF_VERSION"]

IKF_MAGIC = b"\x89IKF\r\n\x1a\n"
IKF_VERSION = 1

_FLAG_TRANSLATIONS = 1  # header flags: displacements of non-root bones are animated
_FLAG_CHANNELS = 2  # header flags: bones carry BVH channel layouts
_BONE_END_SITE = 1  # bone flags
_CHANNELS = {"Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"}
_MIN_BONE_BYTES = 2 + 4 + 4 + 4 + 4 + 2  # empty name, parent, child count/first, flags, channels
_HANDS = {"right": 0, "left": 1}


def _mirror_z(pos: np.ndarray, quat: np.ndarray):
    """Left-handed to right-handed: mirror across the XY plane (z -> -z)."""
    p = pos.copy()
    p[..., 2] *= -1
    q = quat.copy()
    q[..., 1] *= -1
    q[..., 2] *= -1
    return p, q


def save_ikf(
    path: str | os.PathLike,
    skeleton: Skeleton | Character,
    motion: Motion | None = None,
    *,
    up_axis: int | None = None,
    unit: float | None = None,
    name: str | None = None,
    animation_name: str | None = None,
) -> Path:
    """Write a skeleton (and optionally one motion) as an `.ikf` file, atomically.

    **Arguments:**
    - `path`: the file.
    - `skeleton`: a `Skeleton`, or a `Character` (its skeleton, first animation, up axis, unit
      and name are used unless given here).
    - `motion`: the key frames (one key per frame, at `k / fps`); `None` writes no keys.
    - `up_axis`: 0/1/2 for X/Y/Z (default: the character's, else guessed from the rest pose).
    - `unit`: metres per unit, `None` for unknown (stored as 0).
    - `name`, `animation_name`: labels stored in the header.

    Numbers are stored as float64, or float32 when the skeleton's offsets are float32.
    **Returns:** the path written.
    """
    if isinstance(skeleton, Character):
        char = skeleton
        skeleton = char.skeleton
        if motion is None and char.animations:
            animation_name = animation_name or next(iter(char.animations))
            motion = char.animations[animation_name]
        up_axis = char.up_axis if up_axis is None else up_axis
        unit = char.unit if unit is None else unit
        name = char.name if name is None else name
    up = skeleton.up_axis() if up_axis is None else int(up_axis)
    if up not in (0, 1, 2):
        raise ValueError(f"up_axis must be 0, 1 or 2, got {up_axis}")
    unit_v = 0.0 if unit is None else float(unit)
    if not np.isfinite(unit_v) or unit_v < 0:
        raise ValueError(f"unit must be a non-negative number of metres, got {unit}")
    dt = np.float32 if np.asarray(skeleton.offsets).dtype == np.float32 else np.float64
    size = np.dtype(dt).itemsize
    nb = skeleton.num_bones
    offsets = np.asarray(skeleton.offsets)
    rest = np.asarray(skeleton.rest_rotations)
    pose = None if motion is None else motion.pose
    if pose is not None and (pose.rotations.ndim != 3 or pose.num_bones != nb):
        raise ValueError(
            f"motion rotations have shape {pose.rotations.shape}, expected (frames, {nb}, 4)"
        )
    flags = 0
    if pose is not None and pose.translations is not None:
        flags |= _FLAG_TRANSLATIONS
    if skeleton.channels is not None:
        flags |= _FLAG_CHANNELS
    keys = 0 if pose is None else pose.batch_shape[0]
    w = Writer()
    w.raw(IKF_MAGIC)
    w.u32(IKF_VERSION)
    w.u32(flags)
    w.u8(size)
    w.u8(up)
    w.u8(_HANDS["right"])
    w.u8(0)
    w.f64(unit_v)
    w.u32(nb)
    w.u32(keys)
    w.f64(30.0 if motion is None else float(motion.fps))
    w.string(name or "")
    w.string(animation_name or "")
    children = [skeleton.children(i) for i in range(nb)]
    first = np.concatenate([[0], np.cumsum([len(c) for c in children])])[:-1]
    for i in range(nb):
        w.string(skeleton.names[i])
        w.i32(skeleton.parents[i])
        w.u32(len(children[i]))
        w.u32(int(first[i]))
        w.u32(_BONE_END_SITE if skeleton.end_sites[i] else 0)
        m = np.eye(4)
        m[:3, :3] = _npquat.to_matrix(rest[i])  # normalised in float64
        m[:3, 3] = offsets[i]
        m = m.astype(dt)
        m[:3, 3] = offsets[i]  # exact, whatever the matrix arithmetic did
        w.array(m, dt)
        w.array(rest[i], dt)
        w.string(" ".join(skeleton.channels[i]) if skeleton.channels is not None else "")
    w.u32(nb - 1)
    w.array(np.asarray([c for ch in children for c in ch], dtype=np.uint32), np.uint32)
    if pose is not None:
        disp = np.empty((keys, nb, 3), dtype=dt)
        if pose.translations is not None:
            disp[:] = np.asarray(pose.translations)
        else:
            disp[:] = offsets[None]
        disp[:, 0] = np.asarray(pose.root_position)
        rot = np.asarray(pose.rotations).astype(dt, copy=False)
        times = (np.arange(keys, dtype=np.float64) / float(motion.fps)).astype(dt)
        block = np.concatenate(
            [times[:, None], np.concatenate([disp, rot], axis=-1).reshape(keys, nb * 7)], axis=1
        )
        w.array(block, dt)
    return atomic_write(path, w.getvalue())


def load_ikf(path: str | os.PathLike) -> Character:
    """Read an `.ikf` file.

    **Returns:** a `Character` with the skeleton (End Sites and BVH channel layouts kept), no
    meshes (they live in `.ikm` files), the key frames as one `Motion` named by the file's
    animation name (`"motion"` when empty; none when the file has no keys), `up_axis`, `unit`
    (`None` when stored as 0) and `name` (the file stem when empty). Keys that are not at
    `k / fps` (as the file's precision stores it) are resampled to the header's rate
    (displacements linearly, rotations by slerp).
    A left-handed file is mirrored across its XY plane into our right-handed frame.

    **Raises:** `FormatError` naming the field and byte offset for bad magic, an unknown
    version, counts that do not fit the file, indices out of range, non-finite numbers,
    inconsistent children lists or trailing bytes; `OSError` if the file cannot be read.
    """
    path = Path(path)
    head = _parse(path, path.read_bytes())
    _check_keys(head)
    motion = None
    if head.keys:
        disp, rot = _key_arrays(head, head.block)
        if not head.uniform:
            disp, rot = _resample(head.block[:, 0].astype(np.float64), disp, rot, head.fps)
        motion = Motion(Pose(*_pose(head, disp, rot)), head.fps)
    anims = {} if motion is None else {head.animation: motion}
    return Character(
        _skeleton(head),
        (),
        anims,
        up_axis=head.up,
        unit=head.unit if head.unit > 0 else None,
        name=head.name or path.stem,
    )


@dataclasses.dataclass
class _Head:
    """An `.ikf` file read up to its keys, and the keys' block `(keys, 1 + 7 bones)` (a view
    of the file's bytes, not copied)."""

    r: Reader
    flags: int
    up: int
    hand: int
    unit: float
    nb: int
    keys: int
    fps: float
    name: str
    anim_name: str
    names: list
    parents: list
    ends: list
    mats: list
    quats: list
    chans: list
    at: int  # the keys' byte offset
    key_size: int
    size: int
    block: np.ndarray
    uniform: bool = True

    @property
    def animation(self) -> str:
        return self.anim_name or "motion"


def _parse(path: Path, data) -> _Head:
    """The header, bones and child list read and checked; the keys located (`_check_keys`
    checks them)."""
    r = Reader(data, path)
    r.magic(IKF_MAGIC)
    r.version(IKF_VERSION)
    at = r.pos
    flags = r.u32("header.flags")
    if flags & ~(_FLAG_TRANSLATIONS | _FLAG_CHANNELS):
        raise r.error("header.flags", f"unknown flag bits {flags:#x}", at)
    dt = r.scalar_dtype()
    size = np.dtype(dt).itemsize
    at = r.pos
    up = r.u8("header.up_axis")
    if up > 2:
        raise r.error("header.up_axis", f"up axis {up} is not 0, 1 or 2", at)
    at = r.pos
    hand = r.u8("header.handedness")
    if hand > 1:
        raise r.error("header.handedness", f"handedness {hand} is not 0 (right) or 1 (left)", at)
    at = r.pos
    if r.u8("header.reserved") != 0:
        raise r.error("header.reserved", "reserved byte is not 0", at)
    at = r.pos
    unit = r.f64("header.unit")
    if not np.isfinite(unit) or unit < 0:
        raise r.error("header.unit", f"unit {unit} is not a non-negative number", at)
    at = r.pos
    nb = r.u32("header.bone_count")
    if nb < 1:
        raise r.error("header.bone_count", "bone count is 0", at)
    if nb * _MIN_BONE_BYTES > r.remaining:
        raise r.error(
            "header.bone_count",
            f"{nb} bones need at least {nb * _MIN_BONE_BYTES} bytes but {r.remaining} remain",
            at,
        )
    at_keys = r.pos
    keys = r.u32("header.key_count")
    at = r.pos
    fps = r.f64("header.frame_rate")
    if not np.isfinite(fps) or fps <= 0:
        raise r.error("header.frame_rate", f"frame rate {fps} is not a positive number", at)
    name = r.string("header.name")
    anim_name = r.string("header.animation_name")
    bone_bytes = 16 * size + 4 * size  # matrix + quaternion, the fixed part of a bone header

    names, parents, ends, mats, quats, chans, counts, firsts = [], [], [], [], [], [], [], []
    for i in range(nb):
        f = f"bones[{i}]"
        at = r.pos
        bname = r.string(f"{f}.name")
        if not bname:
            raise r.error(f"{f}.name", "empty bone name", at)
        if bname in names:
            raise r.error(
                f"{f}.name", f"duplicate bone name {bname!r} (bone {names.index(bname)})", at
            )
        at = r.pos
        parent = r.i32(f"{f}.parent")
        if (i == 0 and parent != -1) or (i > 0 and not 0 <= parent < i):
            want = "-1 for the root" if i == 0 else f"in 0..{i - 1} (parents come first)"
            raise r.error(f"{f}.parent", f"parent index {parent} out of range: must be {want}", at)
        at = r.pos
        count = r.u32(f"{f}.child_count")
        if count > nb - 1:
            raise r.error(f"{f}.child_count", f"child count {count} exceeds {nb - 1}", at)
        at = r.pos
        first = r.u32(f"{f}.first_child")
        if first + count > nb - 1:
            raise r.error(
                f"{f}.first_child",
                f"children {first}..{first + count} out of range for a list of {nb - 1}",
                at,
            )
        at = r.pos
        bflags = r.u32(f"{f}.flags")
        if bflags & ~_BONE_END_SITE:
            raise r.error(f"{f}.flags", f"unknown flag bits {bflags:#x}", at)
        r.need(bone_bytes, f"{f}.initial_transform")
        at = r.pos
        m = r.array(dt, (4, 4), f"{f}.initial_transform")
        r.finite(m, f"{f}.initial_transform", at)
        if np.any(m[3] != np.array([0, 0, 0, 1], dt)):
            raise r.error(
                f"{f}.initial_transform", f"bottom row {m[3].tolist()} is not (0, 0, 0, 1)", at
            )
        at_q = r.pos
        q = r.array(dt, (4,), f"{f}.local_frame")
        r.finite(q, f"{f}.local_frame", at_q)
        qn = float(np.linalg.norm(q.astype(np.float64)))
        if abs(qn - 1) > 1e-3:
            raise r.error(f"{f}.local_frame", f"rotation quaternion has norm {qn:.6g}, not 1", at_q)
        err = np.abs(_npquat.to_matrix(q) - m[:3, :3]).max()
        if err > (1e-5 if size == 8 else 1e-4):
            raise r.error(
                f"{f}.initial_transform",
                f"rotation block disagrees with local_frame by {err:.3g}",
                at,
            )
        at = r.pos
        ch = r.string(f"{f}.channels")
        tokens = tuple(ch.split())
        bad = [t for t in tokens if t not in _CHANNELS]
        if bad:
            raise r.error(f"{f}.channels", f"unknown channel {bad[0]!r}", at)
        names.append(bname)
        parents.append(parent)
        ends.append(bool(bflags & _BONE_END_SITE))
        mats.append(m)
        quats.append(q)
        chans.append(tokens)
        counts.append(count)
        firsts.append(first)
    at = r.pos
    nchild = r.u32("children.count")
    if nchild != nb - 1:
        raise r.error("children.count", f"child list has {nchild} entries, expected {nb - 1}", at)
    at_list = r.pos
    child_list = r.array(np.uint32, (nchild,), "children.indices")
    for i in range(nb):
        got = child_list[firsts[i] : firsts[i] + counts[i]].tolist()
        want = [j for j in range(nb) if parents[j] == i]
        if got != want:
            bad_at = at_list + 4 * firsts[i]
            raise r.error(
                f"children.indices[{firsts[i]}]",
                f"children of bone {names[i]!r} are listed as {got} but the parent indices "
                f"say {want}",
                bad_at,
            )
    key_size = (1 + 7 * nb) * size
    if keys * key_size > r.remaining:
        raise r.error(
            "header.key_count",
            f"{keys} keys of {key_size} bytes need {keys * key_size} bytes but "
            f"{r.remaining} remain",
            at_keys,
        )
    at = r.pos
    block = r.view(dt, (keys, 1 + 7 * nb), "keys")
    if r.remaining:
        raise r.error("end", f"{r.remaining} unexpected trailing bytes after the last key")
    return _Head(
        r, flags, up, hand, unit, nb, keys, fps, name, anim_name,
        names, parents, ends, mats, quats, chans, at, key_size, size, block,
    )  # fmt: skip


_CHECK_KEYS = 4096  # keys checked at a time: a few MB of temporaries, whatever the take


def _check_keys(head: _Head) -> None:
    """Every key checked a chunk of keys at a time, with `load_ikf`'s messages and order: the
    first non-finite time, else displacement, else rotation; then a rotation whose norm is
    not 1; then a time not after the one before. Sets `head.uniform` (keys at `k / fps`)."""
    r, block, nb, size, at, fps = head.r, head.block, head.nb, head.size, head.at, head.fps
    chunk = _CHECK_KEYS
    first: dict[str, tuple] = {}
    t0, last, worst, latest = None, None, 0.0, 0.0
    for a in range(0, head.keys, chunk):
        rows = block[a : a + chunk]
        times = rows[:, 0].astype(np.float64)
        keys = rows[:, 1:].reshape(len(rows), nb, 7)
        for what, arr in (("time", rows[:, :1]), ("displacement", keys[..., :3]),
                          ("rotation", keys[..., 3:])):  # fmt: skip
            bad = ~np.isfinite(arr)
            if what not in first and bad.any():
                k, b = (int(x) for x in np.argwhere(bad)[0][:2])
                first[what] = (a + k, None if what == "time" else b)
        norms = np.linalg.norm(keys[..., 3:].astype(np.float64), axis=-1)
        off = np.abs(norms - 1) > 1e-3
        if "norm" not in first and off.any():
            k, b = (int(x) for x in np.argwhere(off)[0])
            first["norm"] = (a + k, b, float(norms[k, b]))
        steps = np.diff(times if last is None else np.concatenate([[last], times]))
        if "order" not in first and np.any(steps <= 0):
            first["order"] = (a + int(np.argmax(steps <= 0)) + (last is None),)
        t0 = times[0] if t0 is None else t0
        uniform = (a + np.arange(len(rows))) / fps
        with np.errstate(invalid="ignore"):
            worst = max(worst, float(np.abs(times - t0 - uniform).max()))
            latest = max(latest, float(np.abs(times).max()))
        last = times[-1]
    for what in ("time", "displacement", "rotation"):
        if what in first:
            k, b = first[what]
            col = 0 if b is None else 1 + 7 * b + (0 if what == "displacement" else 3)
            field = f"keys[{k}].time" if b is None else f"keys[{k}].bones[{b}].{what}"
            raise r.error(field, f"non-finite {what}", at + (k * (1 + 7 * nb) + col) * size)
    if "norm" in first:
        k, b, n = first["norm"]
        raise r.error(
            f"keys[{k}].bones[{b}].rotation",
            f"rotation quaternion has norm {n:.6g}, not 1",
            at + (k * (1 + 7 * nb) + 4 + 7 * b) * size,
        )
    if "order" in first:
        (k,) = first["order"]
        raise r.error(
            f"keys[{k}].time", "key times are not strictly increasing", at + k * head.key_size
        )
    # keys at k / fps as the file's precision stores them (a float32 time at 15 minutes is
    # 6e-5 s off k / fps, which is not a key out of place)
    ulp = float(np.spacing(np.asarray(latest, block.dtype))) if head.keys else 0.0
    head.uniform = not (head.keys > 1 and worst > 1e-6 / fps + 1e-9 + 4 * ulp)


def _key_arrays(head: _Head, rows: np.ndarray):
    """Displacements `(m, bones, 3)` and rotations `(m, bones, 4)` of key rows, in our
    right-handed frame."""
    keys = rows[:, 1:].reshape(len(rows), head.nb, 7)
    disp, rot = keys[..., :3], keys[..., 3:]
    if head.hand == 1:
        return _mirror_z(disp, rot)
    return disp, rot


def _pose(head: _Head, disp: np.ndarray, rot: np.ndarray):
    """`(root, rotations, translations or None)` of frames' displacements and rotations."""
    root = disp[:, 0].copy()
    trans = disp.copy() if head.flags & _FLAG_TRANSLATIONS else None
    if trans is not None:
        trans[:, 0] = head.mats[0][:3, 3]
    return root, rot.copy(), trans


def _skeleton(head: _Head) -> Skeleton:
    offsets = np.stack([m[:3, 3] for m in head.mats])
    rest = np.stack(head.quats)
    if head.hand == 1:
        offsets, rest = _mirror_z(offsets, rest)
    return Skeleton(
        head.names,
        head.parents,
        offsets,
        rest,
        end_sites=head.ends,
        channels=head.chans if head.flags & _FLAG_CHANNELS else None,
    )


class IKFChunks:
    """An `.ikf` file's key frames read `chunk` frames at a time with positioned reads on the
    file (`iter_ikf`): `skeleton`, `fps`, `num_frames`, `animation` (its name, as `load_ikf`
    names it), `dtype` (the file's precision), and `arrays()`, the chunks as
    `(root_position, rotations, translations or None)` numpy arrays in the file's precision
    whose concatenation is `load_ikf`'s motion.

    Every key is checked when the file is opened (a pass over the map), with `load_ikf`'s
    messages. A file whose keys are not at `k / fps` is resampled whole, as `load_ikf` does.
    """

    def __init__(self, path: str | os.PathLike, chunk: int = 4096):
        if chunk < 1:
            raise ValueError(f"chunk must be a positive number of frames, got {chunk}")
        self.path, self.chunk = os.fspath(path), int(chunk)
        p = Path(path)
        # open while the reader lives: the file read is the one opened, even if another
        # replaces it (as atomic writers do)
        self._file = f = OpenFile(p)
        size = f.size()
        data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        try:
            self._head = head = _parse(p, data)  # the map's pages of the header only
            # the keys read with positioned reads, not through the map: a file cut short
            # while it is read is then an error naming it, not a bus error ending the process
            width, dtype = head.block.shape[1], head.block.dtype
            head.block = _KeyRows(f, p, head.at, head.keys, width, dtype)
            _check_keys(head)
        except BaseException:
            f.close()
            raise
        finally:
            _release(getattr(self, "_head", None), data)
        self.skeleton = _skeleton(head)
        self.dtype = head.block.dtype.newbyteorder("=")  # the file's precision
        self.fps = head.fps
        self.animation = head.animation
        self.up_axis, self.name = head.up, head.name or p.stem
        self._whole = None
        if head.keys and not head.uniform:
            block = head.block[:]
            disp, rot = _key_arrays(head, block)
            times = block[:, 0].astype(np.float64)
            self._whole = _pose(head, *_resample(times, disp, rot, head.fps))
        self.num_frames = head.keys if self._whole is None else len(self._whole[0])

    def arrays(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
        n, step = self.num_frames, self.chunk
        for a in range(0, n, step):
            if self._whole is not None:
                root, rot, trans = self._whole
                yield root[a : a + step], rot[a : a + step], _rows(trans, a, step)
            else:
                yield _pose(self._head, *_key_arrays(self._head, self._head.block[a : a + step]))


def _release(head, data) -> None:
    """The header's memory map closed now rather than with the reader (left to the garbage
    collector when an error's traceback still holds a view of it)."""
    try:
        if head is not None:
            head.r.data.release()
        if isinstance(data, mmap.mmap):
            data.close()
    except BufferError:
        pass


class _KeyRows:
    """An `.ikf` file's key block `(keys, 1 + 7 bones)`, read a slice of keys at a time
    (`rows[a:b]`, a positioned read of those bytes)."""

    def __init__(self, file, path: Path, offset: int, keys: int, width: int, dtype):
        self.file, self.path, self.offset, self.dtype = file, path, offset, np.dtype(dtype)
        self.shape = (keys, width)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows: slice) -> np.ndarray:
        a, b, _ = rows.indices(self.shape[0])
        b = max(a, b)
        count = (b - a) * self.shape[1]
        at = self.offset + a * self.shape[1] * self.dtype.itemsize
        raw = self.file.pread(count * self.dtype.itemsize, at)
        out = np.frombuffer(raw, self.dtype, len(raw) // self.dtype.itemsize)
        if len(out) != count:
            raise FormatError(
                f"the file ends within keys {a}..{b - 1}: it changed while it was read",
                path=self.path,
                field="keys",
                offset=self.offset + a * self.shape[1] * self.dtype.itemsize,
            )
        return out.reshape(b - a, self.shape[1])


def _rows(x, a: int, step: int):
    return None if x is None else x[a : a + step]


def iter_ikf(path: str | os.PathLike, chunk: int = 4096) -> IKFChunks:
    """An `.ikf` file opened to be read `chunk` frames at a time (`IKFChunks`): a long take's
    memory is the chunk, not the take. **Raises:** `FormatError` as `load_ikf`."""
    return IKFChunks(path, chunk)


def _resample(times, disp, rot, fps):
    """Key frames at arbitrary times -> frames at k / fps from the first key."""
    n = int(np.floor((times[-1] - times[0]) * fps + 1e-6)) + 1
    t = times[0] + np.arange(n) / fps
    k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    u = np.clip((t - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0)
    d = disp[k] + u[:, None, None] * (disp[k + 1] - disp[k])
    q = _npquat.slerp(rot[k], rot[k + 1], u[:, None])
    return d.astype(disp.dtype), q.astype(rot.dtype)
