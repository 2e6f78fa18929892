"""Joint trajectories, the input of `batch ik`: named 3D positions per frame, read from `.npz`
or `.csv` (a pose estimator's output, another rig's joints), or computed from a character
file's motion; and how their names are matched to a skeleton's bones."""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from . import _scratch

__all__ = ["Trajectories", "read_trajectories", "match_joints", "TRAJECTORY_SUFFIXES"]

TRAJECTORY_SUFFIXES = (".npz", ".csv")
_NAME_KEYS = ("names", "joints", "bones")
_TIME_COLUMNS = ("frame", "time", "t", "timestamp", "seconds")
_AXIS_COLUMN = re.compile(r"^(.*?)[\s._:/-]*\(?([xyzXYZ])\)?$")


@dataclasses.dataclass(frozen=True)
class Trajectories:
    """Named joint positions over a clip.

    - `names`: one name per joint.
    - `positions`: `(frames, joints, 3)` float64 (float32 where a long take's float32 array
      is kept in a scratch file); NaN where a joint is missing at a frame (an occluded
      keypoint): such a frame's fit leaves that joint out.
    - `fps`: frames per second, `None` when the file does not say.
    """

    names: tuple[str, ...]
    positions: np.ndarray
    fps: float | None = None

    def __post_init__(self):
        p = self.positions
        if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] != len(self.names):
            raise ValueError(
                f"positions must be (frames, {len(self.names)} joints, 3), got {p.shape}"
            )

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])


def _fail(path, message: str) -> ValueError:
    return ValueError(f"{path}: {message}")


def _fps(value, path) -> float | None:
    if value is None:
        return None
    fps = float(np.asarray(value).reshape(-1)[0]) if np.size(value) else float("nan")
    if not (math.isfinite(fps) and fps > 0):
        raise _fail(path, f"fps must be a positive number, got {fps}")
    return fps


def _npz(path: Path, scratch) -> Trajectories:
    big = path.stat().st_size > _scratch.LIMIT
    try:
        if big:  # streamed into scratch files: never read whole
            arrays = _npz_members(path, scratch)
        else:  # one read: the file may change under a resumed run
            data = np.load(io.BytesIO(path.read_bytes()), allow_pickle=False)
            arrays = {k: data[k] for k in data.files}
    except _scratch.ScratchError:
        raise
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
        msg = str(e)
        if "allow_pickle" in msg or "Object arrays" in msg:
            msg = "it holds Python objects (pickled data), which are not read"
        raise _fail(path, f"not a readable .npz of joint positions: {msg}") from None
    fps = _fps(arrays.pop("fps", None), path)
    if "positions" in arrays:
        pos = arrays["positions"]
        key = next((k for k in _NAME_KEYS if k in arrays), None)
        if key is None:
            raise _fail(path, f"'positions' needs the joints' names beside it ({_NAME_KEYS})")
        names = tuple(str(n) for n in np.asarray(arrays[key]).reshape(-1))
        if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[1] != len(names):
            raise _fail(
                path,
                f"'positions' must be (frames, {len(names)} joints, 3) for the "
                f"{len(names)} names in {key!r}, got {pos.shape}",
            )
        _numbers(pos, path)
        if not (isinstance(pos, np.memmap) and pos.dtype in (np.float32, np.float64)):
            pos = _float64(pos, scratch)  # a scratch file's float32 is fitted as it is
    else:
        joints = {
            k: v
            for k, v in arrays.items()  # np.load hands other members (not arrays) as bytes
            if isinstance(v, np.ndarray) and v.ndim == 2 and v.shape[1] == 3
        }
        if not joints:
            raise _fail(
                path,
                "found no joint positions: expected 'positions' (frames, joints, 3) with "
                "'names', or one (frames, 3) array per joint",
            )
        lengths = {v.shape[0] for v in joints.values()}
        if len(lengths) > 1:
            raise _fail(path, f"the joints' arrays have different frame counts {sorted(lengths)}")
        names = tuple(joints)
        for v in joints.values():
            _numbers(v, path)
        n = lengths.pop()
        pos = _scratch.empty((n, len(names), 3), np.float64, scratch)
        for a, b in _scratch.spans(n):
            for k, v in enumerate(joints.values()):
                pos[a:b, k] = v[a:b]
    return Trajectories(names, pos, fps)


def _numbers(a: np.ndarray, path) -> None:
    if not np.issubdtype(a.dtype, np.number):
        raise _fail(path, f"positions are {a.dtype}, not numbers")


def _float64(a: np.ndarray, scratch) -> np.ndarray:
    """`a` as float64, copied a chunk at a time into a scratch array when large."""
    if a.dtype == np.float64 and not isinstance(a, np.memmap):
        return a
    out = _scratch.empty(a.shape, np.float64, scratch)
    for s, e in _scratch.spans(len(a)):
        out[s:e] = a[s:e]
    return out


def _npz_members(path: Path, scratch) -> dict[str, np.ndarray]:
    """A large `.npz`'s arrays without reading them whole: each member streamed through the
    zip reader (which checks its size and CRC) into a scratch array, or read when small.
    Members that are not `.npy` arrays (and folders) are left out, as `np.load` leaves them
    unread; arrays of Python objects are refused unread."""
    out = {}
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            if info.is_dir():
                continue
            with zf.open(info) as member:
                if member.read(6) != b"\x93NUMPY":
                    continue
                version = tuple(member.read(2))
                read = (
                    np.lib.format.read_array_header_1_0
                    if version == (1, 0)
                    else np.lib.format.read_array_header_2_0
                )
                shape, fortran, dtype = read(member)
                if dtype.hasobject:
                    raise ValueError("Object arrays cannot be loaded when allow_pickle=False")
                shape = tuple(shape)
                nbytes = math.prod(shape) * dtype.itemsize
                a = _scratch.empty(shape[::-1] if fortran else shape, dtype, scratch)
                flat = a.reshape(-1).view(np.uint8)
                done = 0
                while done < nbytes:
                    got = member.readinto(memoryview(flat[done : done + (16 << 20)]))
                    if not got:
                        raise EOFError(f"member {info.filename!r} ends within its array")
                    done += got
                if member.read(1):
                    raise ValueError(f"member {info.filename!r} holds more than its array")
                out[info.filename.removesuffix(".npy")] = a.T if fortran else a
    return out


_CSV_BLOCK = 1024  # rows parsed (a Python float a cell) before they are packed into an array


def _data_rows(reader):
    """`(line, row)` of a CSV reader's records that are neither blank nor `#` comments."""
    for r in reader:
        if r and not r[0].lstrip().startswith("#"):
            yield reader.line_num, r


def _csv(path: Path, scratch) -> Trajectories:
    # Read as a stream of records, packed into arrays a block at a time: a long take's text
    # and per-cell Python objects (about 10x its array) are never held whole, and past
    # `LIMIT` bytes the blocks go to a scratch file mapped at the end.
    with open(path, encoding="utf-8-sig", errors="replace", newline="") as f:
        rows = _data_rows(csv.reader(f))
        first = next(rows, None)
        if first is None:
            raise _fail(
                path, "empty file, expected a header of joint columns (Hips.x, Hips.y, ...)"
            )
        header_line, header = first
        header = [h.strip() for h in header]
        time_col = None
        joints: dict[str, dict[str, int]] = {}
        for c, h in enumerate(header):
            if h.lower() in _TIME_COLUMNS and time_col is None:
                time_col = c
                continue
            m = _AXIS_COLUMN.match(h)
            if not m or not m.group(1):
                raise _fail(
                    path,
                    f"line {header_line}: column {c + 1} {h!r} is not a joint coordinate "
                    "(NAME.x, NAME_y, NAME:z, ...) nor a frame/time column",
                )
            axes = joints.setdefault(m.group(1), {})
            axis = m.group(2).lower()
            if axis in axes:
                raise _fail(path, f"line {header_line}: {m.group(1)} has two {axis} columns")
            axes[axis] = c
        incomplete = [n for n, a in joints.items() if set(a) != {"x", "y", "z"}]
        if incomplete:
            n = incomplete[0]
            raise _fail(
                path,
                f"line {header_line}: joint {n!r} has columns {sorted(joints[n])}, needs x, y, z",
            )
        if not joints:
            raise _fail(path, f"line {header_line}: no joint columns")
        names = tuple(joints)
        # the coordinates, then the time column (if any) as the last column
        keep = [joints[n][a] for n in names for a in "xyz"] + [time_col] * (time_col is not None)
        blocks, block = [], []
        spool = _Spool(scratch)

        def pack(rows) -> None:
            a = np.asarray(rows, np.float64).reshape(len(rows), len(header))
            spool.add(blocks, np.ascontiguousarray(a[:, keep]))

        for line, r in rows:
            if len(r) != len(header):
                raise _fail(path, f"line {line}: {len(r)} values, the header has {len(header)}")
            try:  # an empty cell is a missing joint
                block.append([float(v) if v.strip() else math.nan for v in r])
            except ValueError:
                c, v = next((c, v.strip()) for c, v in enumerate(r) if not _number(v))
                raise _fail(path, f"line {line}: {header[c]} is {v!r}, not a number") from None
            if len(block) == _CSV_BLOCK:
                pack(block)
                block = []
        if block or not spool.rows:
            pack(block)
    data = spool.array(blocks, len(keep))
    n, fps = len(data), None
    if time_col is not None and header[time_col].lower() != "frame" and n > 1:
        times, dt = data[:, -1], _scratch.empty((n - 1,), np.float64, scratch)
        for a, b in _scratch.spans(n - 1):
            dt[a:b] = times[a + 1 : b + 1] - times[a:b]
        finite = all(np.isfinite(dt[a:b]).all() for a, b in _scratch.spans(n - 1))
        step = _scratch.nanmedian(dt) if finite else math.nan
        if not step > 0:
            raise _fail(path, f"the {header[time_col]!r} column does not increase")
        fps = 1.0 / step
    positions = data[:, : 3 * len(names)].reshape(n, len(names), 3)
    return Trajectories(names, positions, fps)


class _Spool:
    """Blocks of rows kept in a list until they pass `LIMIT` bytes, then appended to a
    scratch file, which `array` maps."""

    def __init__(self, folder):
        self.folder, self.file, self.rows, self.nbytes = folder, None, 0, 0

    def add(self, blocks: list, a: np.ndarray) -> None:
        self.rows += len(a)
        self.nbytes += a.nbytes
        if self.file is None and self.nbytes > _scratch.LIMIT:
            self.file = _scratch.temporary(self.folder)
            for b in blocks:
                self.file.write(b.data)
            blocks.clear()
        if self.file is not None:
            self.file.write(a.data)
        else:
            blocks.append(a)

    def array(self, blocks: list, columns: int) -> np.ndarray:
        if self.file is None:
            return blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
        with self.file:
            self.file.flush()
            return np.memmap(self.file, np.float64, "r", shape=(self.rows, columns))


def _number(v: str) -> bool:
    """Whether a CSV cell reads as a number or is empty (a missing joint)."""
    if not v.strip():
        return True
    try:
        float(v)
    except ValueError:
        return False
    return True


def read_trajectories(
    path: str | os.PathLike, scratch: str | os.PathLike | None = None
) -> dict[str | None, Trajectories]:
    """The joint trajectories in a file, by animation (`None` for a file of one clip).

    - `.npz`: `positions (frames, joints, 3)` with the joints' `names` (or `joints`, or
      `bones`, as `batch fk` writes), or one `(frames, 3)` array per joint named by its key;
      optional `fps`. Never unpickled.
    - `.csv`: a header of coordinate columns `NAME.x, NAME.y, NAME.z` (also `_x`, `:x`, ` x`,
      `(x)`), optionally a `frame` or `time` column (seconds: sets the fps); one row per frame;
      an empty cell is a missing joint.
    - `.bvh`, `.ikf`, `.gltf`, `.glb`: every bone's world positions over each animation
      (another rig's joints).

    A long take's positions are not held in memory: once they pass
    `jaxik.batch._scratch.LIMIT` bytes they are written, as they are read, into scratch files
    in `scratch` (default: the system's temporary folder), and the arrays are memory maps of
    them (a `.npz` member streamed through the zip reader, which checks its CRC).

    **Raises:** `ValueError` naming the file (and the line, for CSV) and what is wrong.
    """
    path = Path(path)
    try:
        return _read(path, scratch)
    except _scratch.ScratchError as e:
        raise _scratch.ScratchError(f"{path}: {e}") from None


def _read(path: Path, scratch) -> dict[str | None, Trajectories]:
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return {None: _npz(path, scratch)}
    if suffix == ".csv":
        return {None: _csv(path, scratch)}
    return _chunked(path, scratch)


def _chunked(path: Path, scratch) -> dict[str | None, Trajectories]:
    """Every animation's bones' world positions, read and computed a chunk at a time
    (`open_chunks`: `iter_bvh`, `iter_ikf`, `iter_gltf`; the chunked FK): the positions of
    `load_character` and `fk_frames`, without the clip's pose held whole."""
    from ._fk import CHUNK, ChunkedFK, as_float32, chunked_animations, open_chunks

    try:
        streams = chunked_animations(open_chunks(path, CHUNK), str(path))
    except ValueError as e:
        if "has no motion" not in str(e):
            raise
        raise _fail(path, "has no motion, only a rest pose") from None
    if streams is None:
        raise _fail(path, "is not a file of joint trajectories nor of a rig's motion")
    out = {}
    for name, clip in streams.items():
        sk, n = clip.skeleton, clip.num_frames
        if n == 0:
            raise _fail(path, "has no motion, only a rest pose")
        run = ChunkedFK(sk, n, CHUNK)
        pos = _scratch.empty((n, sk.num_bones, 3), np.float64, scratch)
        a = 0
        for root, rot, trans in clip.arrays():
            p, _ = run(as_float32(rot), as_float32(root), as_float32(trans), False)
            pos[a : a + len(p)] = p
            a += len(p)
        out[name if len(streams) > 1 else None] = Trajectories(sk.names, pos, float(clip.fps))
    return out


def _key(name: str) -> str:
    """A name as matching compares it: no namespace (`mixamorig:`), case or separators."""
    return re.sub(r"[^0-9a-z]", "", name.rsplit(":", 1)[-1].lower())


def match_joints(
    skeleton, names, mapping: Mapping[str, str | None] | None = None, source: str = "trajectories"
) -> tuple[list[tuple[int, int]], list[str]]:
    """Pairs `(joint index, bone index)` of the trajectories' joints that name a bone, and the
    names of the joints left out.

    A joint matches the bone of its exact name, else the one bone whose name is the same
    without namespace, case and separators (`mixamorig:LeftArm` = `left_arm`). `mapping`
    (`{joint: bone}`, a bone of `None` or `""` leaves the joint out) comes first.

    **Raises:** `ValueError` when a mapping names a bone the skeleton lacks, two joints land
    on one bone, or no joint names a bone.
    """
    mapping = dict(mapping or {})
    bones = {n: i for i, n in enumerate(skeleton.names)}
    keyed: dict[str, list[int]] = {}
    for i, n in enumerate(skeleton.names):
        keyed.setdefault(_key(n), []).append(i)
    pairs, ignored, taken = [], [], {}
    for j, name in enumerate(names):
        if name in mapping:
            target = mapping[name]
            if not target:
                ignored.append(name)
                continue
            if target not in bones:
                raise ValueError(
                    f"the mapping sends {name!r} to {target!r}, which is not a bone of the "
                    f"skeleton (bones: {', '.join(skeleton.names[:8])}, ...)"
                )
            b = bones[target]
        elif name in bones:
            b = bones[name]
        elif len(keyed.get(_key(name), ())) == 1:
            b = keyed[_key(name)][0]
        else:
            ignored.append(name)
            continue
        if b in taken:
            raise ValueError(
                f"{source}: joints {taken[b]!r} and {name!r} both match bone "
                f"{skeleton.names[b]!r}; map one of them elsewhere (or to null)"
            )
        taken[b] = name
        pairs.append((j, b))
    if not pairs:
        shown = ", ".join(list(names)[:6]) + (", ..." if len(names) > 6 else "")
        raise ValueError(
            f"{source}: none of the {len(names)} joints ({shown}) names a bone of the skeleton "
            f"({', '.join(skeleton.names[:6])}, ...); give a mapping of joint names to bones"
        )
    return pairs, ignored
