"""Writing BVH: channel layouts, Euler angles from quaternions, the text of a file, whole
(`format_text`) or chunk by chunk (`BVHWriter`), from the same header and row code, and the
rows kept from a source file where a frame is the source's own (`_Source`)."""

from __future__ import annotations

import contextlib
import numbers
import os
import re
from dataclasses import dataclass
from typing import BinaryIO

import numpy as np

from .. import _npquat
from .._atomic import atomic_file
from ..pose import Motion, Pose
from ..skeleton import Skeleton
from ._bvh_motion import PoseLayout
from ._bvh_spec import CANONICAL, CHANNEL_NAMES, BVHError, check_root_mode, rotation_axes

_POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
_DEFAULT_JOINT_CHANNELS = ("Zrotation", "Yrotation", "Xrotation")
_DEFAULT_ROOT_CHANNELS = _POSITION_CHANNELS + _DEFAULT_JOINT_CHANNELS
_NAME_OK = re.compile(r"[^\s{}]+( [^\s{}]+)*")
_SOURCE_CHUNK = 1024  # frames of a source file read at a time


def _fmt(x) -> str:
    """Shortest decimal that reads back as the same number, never in exponent notation."""
    return np.format_float_positional(x + x.dtype.type(0), trim="-")


def _layout(skeleton: Skeleton, translations: np.ndarray | None, where: str):
    """Channel names per bone: the skeleton's own, or a default for skeletons built in code."""
    nb = skeleton.num_bones
    if skeleton.channels is not None:
        layout = []
        for i, chans in enumerate(skeleton.channels):
            canon = []
            for c in chans:
                cc = CANONICAL.get(c.lower())
                if cc is None:
                    raise BVHError(
                        f"bone {skeleton.names[i]!r} has unknown channel {c!r}; expected one "
                        f"of {', '.join(CHANNEL_NAMES)}",
                        where,
                    )
                if cc in canon:
                    raise BVHError(f"bone {skeleton.names[i]!r} lists {cc} twice", where)
                canon.append(cc)
            if skeleton.end_sites[i] and canon:
                raise BVHError(f"End Site {skeleton.names[i]!r} has channels {chans}", where)
            layout.append(tuple(canon))
        return layout
    offsets = np.asarray(skeleton.offsets, dtype=np.float64)
    layout = []
    for i in range(nb):
        if skeleton.end_sites[i]:
            layout.append(())
        elif i == 0:
            layout.append(_DEFAULT_ROOT_CHANNELS)
        elif translations is not None and not np.allclose(
            translations[:, i], offsets[i], rtol=1e-6, atol=1e-9
        ):
            layout.append(_POSITION_CHANNELS + _DEFAULT_JOINT_CHANNELS)
        else:
            layout.append(_DEFAULT_JOINT_CHANNELS)
    return layout


def _wrap(deg: np.ndarray) -> np.ndarray:
    """Angles in degrees wrapped to (-180, 180]."""
    return 180.0 - np.mod(180.0 - deg, 360.0)


def _quat_to_angles(q: np.ndarray, axes: str) -> tuple[np.ndarray, np.ndarray]:
    """Angles (degrees) about `axes` of rotations `q (frames, 4)`, and the largest residual
    angle about the axes that have no channel (0 when all three are present)."""
    full = axes + "".join(a for a in "xyz" if a not in axes)
    ang = _npquat.to_euler(q, full)
    if len(axes) == 3:
        return ang, np.zeros(len(q))
    if len(axes) == 2:
        # R_i(a) R_j(b) with |b| > 90 comes back as (a + 180, 180 - b, 180): take the other
        # of the two Euler solutions, the one with no rotation about the missing axis.
        flip = np.abs(ang[:, 2]) > 90.0
        alt = np.stack([ang[:, 0] + 180.0, 180.0 - ang[:, 1], ang[:, 2] + 180.0], axis=-1)
        ang = np.where(flip[:, None], _wrap(alt), ang)
    residual = np.abs(_wrap(ang[:, len(axes) :])).max(axis=-1, initial=0.0)
    return ang[:, : len(axes)], residual


def _check_options(root_offset: str, decimals: int) -> None:
    check_root_mode(root_offset)
    if not isinstance(decimals, int) or not 0 <= decimals <= 17:
        raise ValueError(f"decimals must be an integer from 0 to 17, got {decimals!r}")


def _pose_arrays(skeleton: Skeleton, pose: Pose, start: int, where: str):
    """`(rotations, root_position, translations or None)` of `pose` as numpy, checked for
    shape and finite values; `start` is the clip's number of the pose's first frame."""
    nb = skeleton.num_bones
    rot = np.asarray(pose.rotations)
    if rot.ndim != 3 or rot.shape[1] != nb:
        raise BVHError(
            f"the motion's rotations have shape {rot.shape}, expected (frames, {nb}, 4) for "
            "this skeleton",
            where,
        )
    root = np.asarray(pose.root_position, dtype=np.float64)
    trans = None if pose.translations is None else np.asarray(pose.translations, np.float64)
    for what, arr in (("rotations", rot), ("root_position", root), ("translations", trans)):
        if arr is None:
            continue
        bad = ~np.isfinite(arr)
        if bad.any():
            idx = np.argwhere(bad)[0]
            at = f"at frame {start + idx[0]}"
            if what != "root_position":
                at = f"of bone {skeleton.names[idx[1]]!r} {at}"
            raise BVHError(f"cannot save non-finite {what} (NaN or inf) {at}", where)
    return rot, root, trans


@dataclass
class _Plan:
    """What the header and every row of a file share, from the skeleton-level checks."""

    skeleton: Skeleton
    root_offset: str
    decimals: int
    where: str
    offsets: np.ndarray  # float64; the header writes the skeleton's own dtype
    children: list[list[int]]
    order: list[int]  # the joints (not End Sites) depth first: the order of the row's columns
    # channels per bone, or None for a skeleton without `channels`, whose default layout
    # depends on the motion's translations
    layout: list[tuple[str, ...]] | None


def _plan(skeleton: Skeleton, root_offset: str, decimals: int, where: str) -> _Plan:
    """The skeleton-level checks (finite offsets, names BVH can hold, channels, End Sites)."""
    offsets = np.asarray(skeleton.offsets).astype(np.float64)
    bad = ~np.isfinite(offsets)
    if bad.any():
        name = skeleton.names[np.argwhere(bad)[0][0]]
        raise BVHError(f"cannot save non-finite offsets (NaN or inf) of bone {name!r}", where)
    bad_names = [n for n in skeleton.names if not _NAME_OK.fullmatch(n)]
    if bad_names:
        raise BVHError(
            f"bone name {bad_names[0]!r} cannot be written to BVH (braces, tabs, newlines or "
            "repeated spaces)",
            where,
        )
    layout = None if skeleton.channels is None else _layout(skeleton, None, where)
    nb = skeleton.num_bones
    children: list[list[int]] = [[] for _ in range(nb)]
    for i, p in enumerate(skeleton.parents):
        if p >= 0:
            children[p].append(i)
    for i in range(nb):
        if skeleton.end_sites[i] and children[i]:
            raise BVHError(f"End Site {skeleton.names[i]!r} has children", where)
    order, stack = [], [0]
    while stack:
        i = stack.pop()
        if not skeleton.end_sites[i]:
            order.append(i)
            stack += reversed(children[i])
    return _Plan(skeleton, root_offset, decimals, where, offsets, children, order, layout)


def _header(plan: _Plan, layout, frames: int, fps: float) -> str:
    """The text from HIERARCHY to the `Frame Time:` line, newline included."""
    skeleton = plan.skeleton
    offsets_native = np.asarray(skeleton.offsets)
    lines = ["HIERARCHY"]
    stack: list[tuple[int, int, bool]] = [(0, 0, True)]
    while stack:
        i, depth, opening = stack.pop()
        ind = "\t" * depth
        if not opening:
            lines.append(f"{ind}}}")
            continue
        off = " ".join(_fmt(v) for v in offsets_native[i])
        if skeleton.end_sites[i]:
            lines += [f"{ind}End Site", f"{ind}{{", f"{ind}\tOFFSET {off}", f"{ind}}}"]
            continue
        lines += [f"{ind}{'ROOT' if i == 0 else 'JOINT'} {skeleton.names[i]}", f"{ind}{{"]
        lines.append(f"{ind}\tOFFSET {off}")
        lines.append(" ".join([f"{ind}\tCHANNELS {len(layout[i])}", *layout[i]]).rstrip())
        stack.append((i, depth, False))
        stack += [(c, depth + 1, True) for c in reversed(plan.children[i])]
    lines += ["MOTION", f"Frames: {frames}", f"Frame Time: {_fmt(np.float64(1.0 / fps))}"]
    return "\n".join(lines) + "\n"


def _rows(plan: _Plan, layout, rot, root, trans, start: int, root_max: float, keep=None) -> str:
    """The MOTION lines of frames `start, start + 1, ...` (arrays from `_pose_arrays`), each
    with its newline, checked against `layout`; frame numbers in errors count from `start`.
    `root_max` is the largest |root_position| the position tolerance scales with. `keep`: a
    line a frame, the text written for that frame instead of its numbers (None: the numbers)."""
    skeleton, offsets, where = plan.skeleton, plan.offsets, plan.where
    frames = rot.shape[0]
    scale = max(1.0, float(np.abs(offsets).max(initial=0.0)), root_max)
    pos_tol = 1e-5 * scale

    def columns(i: int) -> list[np.ndarray]:
        name = skeleton.names[i]
        out = []
        chans = layout[i]
        present = {c[0].lower() for c in chans if c.endswith("position")}
        if i == 0:
            base = root
            target = root - offsets[0] if plan.root_offset == "add" else root
        else:
            base = trans[:, i] if trans is not None else np.broadcast_to(offsets[i], (frames, 3))
            target = base
        for a, axis in enumerate("xyz"):
            if axis not in present:
                dev = np.abs(base[:, a] - offsets[i, a]) if frames else np.zeros(0)
                if dev.size and dev.max() > pos_tol:
                    k = int(dev.argmax())
                    what = "root_position" if i == 0 else "translation"
                    raise BVHError(
                        f"bone {name!r} has no {axis.upper()}position channel, but its "
                        f"{what} differs from its OFFSET by {dev[k]:.6g} at frame {start + k}",
                        where,
                    )
        axes = rotation_axes(chans)
        if axes:
            angles, residual = _quat_to_angles(rot[:, i], axes)
        else:
            angles = np.zeros((frames, 0))
            w = np.abs(rot[:, i, 0]) / np.maximum(np.linalg.norm(rot[:, i], axis=-1), 1e-300)
            residual = np.rad2deg(2.0 * np.arccos(np.clip(w, 0.0, 1.0)))
        if frames and residual.max() > 1e-3:
            k = int(residual.argmax())
            raise BVHError(
                f"bone {name!r} has rotation channels only about {axes.upper() or 'no axes'}, "
                f"but its rotation at frame {start + k} turns {residual[k]:.6g} degrees about "
                "another axis",
                where,
            )
        for c in chans:
            a = _npquat.AXIS[c[0].lower()]
            if c.endswith("position"):
                out.append(target[:, a])
            else:
                out.append(angles[:, axes.index(c[0].lower())])
        return out

    cols = [col for i in plan.order for col in columns(i)]
    if cols and frames:
        data = np.round(np.stack(cols, axis=-1), plan.decimals) + 0.0  # -0.0 becomes 0.0
        row = " ".join([f"%.{plan.decimals}f"] * data.shape[1])
        if keep is None:
            return "".join([row % tuple(r) + "\n" for r in data.tolist()])
        return "".join(
            [
                (row % tuple(r) if k is None else k) + "\n"
                for k, r in zip(keep, data.tolist(), strict=True)
            ]
        )
    return "\n" * frames


class _Source:
    """The MOTION rows of the BVH file a motion came from (`save_bvh`'s `source`: a path or a
    `BVHChunks`), read a chunk at a time in step with the frames written, and which of them a
    frame keeps: those whose pose, read as the written file will be read (its OFFSETs, the
    writer's `root_offset`), is the frame's exactly, in the frame's dtype."""

    def __init__(self, source, plan: _Plan, where: str):
        from .bvh import BVHChunks, iter_bvh  # bvh.py imports this module, so at use

        if isinstance(source, str | os.PathLike):
            source = iter_bvh(source, _SOURCE_CHUNK)
        elif not isinstance(source, BVHChunks):
            raise TypeError(
                f"source must be a BVH file's path or a BVHChunks, got {type(source).__name__}"
            )
        self.chunks, self.where = source, where
        theirs, ours = source.skeleton, plan.skeleton
        for what, a, b in (
            ("bone names", theirs.names, ours.names),
            ("parents", theirs.parents, ours.parents),
            ("End Sites", theirs.end_sites, ours.end_sites),
        ):
            if tuple(a) != tuple(b):
                self._differ(what, a, b)
        self.channels = tuple(tuple(c) for c in theirs.channels)
        if plan.layout is not None:
            self.check(plan.layout)
        self.offsets = np.asarray(ours.offsets)  # what a Pose without translations holds
        header = [[float(_fmt(v)) for v in row] for row in self.offsets]  # what the file reads
        self.layout = PoseLayout(self.channels, np.asarray(header), plan.root_offset)
        self._rows = None
        self._data: list[np.ndarray] = []
        self._lines: list[str] = []
        self.kept = 0

    def _differ(self, what: str, theirs, ours) -> None:
        theirs, ours = tuple(theirs), tuple(ours)
        if len(theirs) != len(ours):
            diff = f"{len(theirs)} bones there, {len(ours)} here"
        else:
            i = next(k for k, (a, b) in enumerate(zip(theirs, ours, strict=True)) if a != b)
            diff = f"bone {i} ({self.chunks.skeleton.names[i]!r}) has {theirs[i]!r} there, "
            diff += f"{ours[i]!r} here"
        raise ValueError(
            f"{self.where}: the source {self.chunks.path} is another rig ({what} differ: {diff}), "
            "so its MOTION rows cannot be kept; save without source"
        )

    def check(self, layout) -> None:
        """A ValueError unless the rows written have the source's columns."""
        if tuple(tuple(c) for c in layout) != self.channels:
            self._differ("channels", self.channels, (tuple(c) for c in layout))

    def lines(self, layout, pose: Pose) -> list[str | None]:
        """What to write for each frame of `pose`, the file's next frames: the source's line
        where the frame is the pose that line reads as, else None. Reads the source no further
        than these frames; `advance` moves past them once they are written."""
        self.check(layout)
        m = len(pose.rotations)
        if self._rows is None:
            self._rows = self.chunks.rows(text=True)
        while sum(len(d) for d in self._data) < m:
            got = next(self._rows, None)
            if got is None:
                break
            self._data.append(got[0])
            self._lines += got[1]
        if not self._data:
            return [None] * m
        data = np.concatenate(self._data) if len(self._data) > 1 else self._data[0]
        self._data = [data]
        k = min(m, len(data))
        root, rot, trans = self.layout.arrays(data[:k])
        mr, mq = np.asarray(pose.root_position)[:k], np.asarray(pose.rotations)[:k]
        same = np.all(root.astype(mr.dtype) == mr, axis=1)
        same &= np.all(rot.astype(mq.dtype) == mq, axis=(1, 2))
        if trans is not None or pose.translations is not None:
            shape = (k, *self.offsets.shape)
            mt = pose.translations
            mt = np.broadcast_to(self.offsets, shape) if mt is None else np.asarray(mt)[:k]
            st = np.broadcast_to(self.layout.offsets, shape) if trans is None else trans
            same &= np.all(st[:, 1:].astype(mt.dtype) == mt[:, 1:], axis=(1, 2))  # root unused
        out = [ln if ok else None for ln, ok in zip(self._lines[:k], same, strict=True)]
        return out + [None] * (m - k)

    def advance(self, m: int, kept: int) -> None:
        """Past `m` frames written, `kept` of them the source's lines."""
        if self._data:
            self._data = [self._data[0][m:]]
        del self._lines[:m]
        self.kept += kept

    def close(self) -> None:
        if self._rows is not None:
            self._rows.close()


def format_text(
    skeleton: Skeleton, motion: Motion, root_offset: str, decimals: int, where: str, source=None
) -> tuple[str, int]:
    """The BVH text of `skeleton` and `motion`, checked, and how many of its rows are the
    source's (`save_bvh`'s `source`, or None); `where` names the target in errors."""
    _check_options(root_offset, decimals)
    rot, root, trans = _pose_arrays(skeleton, motion.pose, 0, where)
    plan = _plan(skeleton, root_offset, decimals, where)
    layout = plan.layout if plan.layout is not None else _layout(skeleton, trans, where)
    root_max = float(np.abs(root).max(initial=0))
    keep = None
    if source is not None:
        src = _Source(source, plan, where)
        try:
            keep = src.lines(layout, motion.pose)
        finally:
            src.close()
    body = _rows(plan, layout, rot, root, trans, 0, root_max, keep)
    kept = 0 if keep is None else sum(k is not None for k in keep)
    return _header(plan, layout, rot.shape[0], motion.fps) + body, kept


class BVHWriter:
    """A BVH file written chunk by chunk, so a long take is never held whole, as text or as
    arrays: the file is the one `save_bvh` writes for the concatenated chunks.

    **Arguments:** `path`, `skeleton`, `root_offset`, `decimals` and `source` as in
    `save_bvh`; `frames`, the clip's frame count, which the header declares before the first
    row; `fps`.

    **Use:** `with BVHWriter(path, skeleton, frames, fps) as w:`, then `w.write(pose)` for
    consecutive chunks: `Pose`s of `(m, bones, 4)` rotations, `(m, 3)` root positions and
    translations or `None`. The file replaces `path` when the block ends, and only if it ends
    without an exception and the chunks hold exactly `frames` frames.

    Each chunk gets `save_bvh`'s checks, its errors numbering frames from the clip's start; a
    chunk that fails them writes nothing. Two decisions `save_bvh` takes over the whole motion
    are taken from what has been written: a skeleton without `channels` gets the default
    layout of the first chunk with frames (position channels on the joints whose translations
    differ from their offsets there; a later chunk that needs another one raises), and the
    position tolerance scales with the largest root position so far. Give the skeleton
    `channels` to fix the layout in advance. Where a motion has several problems, the one
    reported is the first in the first chunk holding any, which may not be the one `save_bvh`
    would report first.

    `source` (a BVH file's path, or the `BVHChunks` of one) keeps, as `save_bvh`'s does,
    the source's own MOTION row for every frame whose pose is the source's: it is read a chunk
    at a time in step with the frames written (never whole), and `kept` counts those frames.

    **Raises:** `ValueError` for a bad `frames`, `fps`, `root_offset` or `decimals`, and
    `BVHError` for a skeleton BVH cannot hold, when it is created; `ValueError` for a source of
    another rig (its bones, parents, End Sites or, for a skeleton without `channels`, the first
    chunk's channels differ), when it is created or at that chunk; `BVHError` from `write` for
    a chunk that cannot be written or that goes past `frames`, or a source that cannot be
    read, and at the end of the block when fewer frames were written; `OSError` naming `path`
    when the file cannot be written (or the source's when it cannot be read). In every case no
    file is created and an existing one is left untouched.

    **Example:** `with BVHWriter("take.bvh", sk, n, 120.0) as w: for pose in chunks: w.write(pose)`
    """

    def __init__(
        self,
        path: str | os.PathLike,
        skeleton: Skeleton,
        frames: int,
        fps: float,
        root_offset: str = "replace",
        decimals: int = 6,
        *,
        source=None,
    ):
        if isinstance(frames, bool) or not isinstance(frames, numbers.Integral) or frames < 0:
            raise ValueError(f"frames must be a non-negative integer, got {frames!r}")
        try:
            rate = float(fps)
        except (TypeError, ValueError):
            rate = float("nan")
        if not (np.isfinite(rate) and rate > 0):
            raise ValueError(f"fps must be a positive finite number, got {fps!r}")
        _check_options(root_offset, decimals)
        self.path = path
        self.frames = int(frames)
        self.fps = rate
        self._where = os.fspath(path)
        self._plan = _plan(skeleton, root_offset, decimals, self._where)
        self._layout = self._plan.layout
        self._source = None if source is None else _Source(source, self._plan, self._where)
        self._written = 0  # rows in the file, its header written once this is > 0
        self._root_max = 0.0
        self._open: contextlib.AbstractContextManager[BinaryIO] | None = None
        self._file: BinaryIO | None = None
        self._state = "ready"  # then "open", then "closed"; "broken" after a partial write

    @property
    def written(self) -> int:
        """The frames written so far."""
        return self._written

    @property
    def kept(self) -> int:
        """The frames written so far as the source's own rows (0 without a source)."""
        return 0 if self._source is None else self._source.kept

    def __enter__(self) -> BVHWriter:
        if self._state != "ready":
            raise ValueError(f"this BVHWriter for {self._where} has been used; make another")
        opening = atomic_file(self.path, "BVH file")
        self._file = opening.__enter__()
        self._open = opening
        self._state = "open"
        return self

    def write(self, pose: Pose) -> None:
        """Write the next `len(pose)` frames."""
        if self._state != "open":
            raise ValueError(
                f"cannot write to the BVHWriter for {self._where}: "
                + {
                    "ready": "it is not open (use it in a `with` block)",
                    "closed": "it is closed",
                    "broken": "an earlier write failed part way",
                }[self._state]
            )
        if not isinstance(pose, Pose):
            raise TypeError(f"BVHWriter.write takes a Pose, got {type(pose).__name__}")
        plan = self._plan
        rot, root, trans = _pose_arrays(plan.skeleton, pose, self._written, self._where)
        m = rot.shape[0]
        if self._written + m > self.frames:
            raise BVHError(
                f"a chunk of {m} frames after {self._written} makes {self._written + m}, the "
                f"header declares {self.frames}",
                self._where,
            )
        if not m:
            return
        layout = self._layout
        if layout is None:
            layout = _layout(plan.skeleton, trans, self._where)
        root_max = max(self._root_max, float(np.abs(root).max()))
        keep = None if self._source is None else self._source.lines(layout, pose)
        text = _rows(plan, layout, rot, root, trans, self._written, root_max, keep)
        if not self._written:
            text = _header(plan, layout, self.frames, self.fps) + text
        self._state = "broken"  # until the chunk is all written
        self._put(self._file, text)
        self._state = "open"
        if keep is not None:
            self._source.advance(m, sum(k is not None for k in keep))
        self._layout, self._root_max, self._written = layout, root_max, self._written + m

    def _put(self, file: BinaryIO, text: str) -> None:
        try:
            file.write(text.encode("utf-8"))
        except OSError as e:
            raise OSError(e.errno, f"cannot save BVH file: {e.strerror}", self._where) from e

    def __exit__(self, exc_type, exc, tb):
        opened, file, failed = self._open, self._file, self._state == "broken"
        self._state, self._open, self._file = "closed", None, None
        if self._source is not None:
            self._source.close()
        if exc_type is None:
            try:
                if failed:
                    raise BVHError("a chunk could not be written whole", self._where)
                if self._written != self.frames:
                    raise BVHError(
                        f"wrote {self._written} frames, the header declares {self.frames}",
                        self._where,
                    )
                if not self.frames:  # no chunk with frames wrote the header
                    layout = self._layout
                    if layout is None:
                        layout = _layout(self._plan.skeleton, None, self._where)
                    self._put(file, _header(self._plan, layout, 0, self.fps))
            except BaseException as e:
                opened.__exit__(type(e), e, e.__traceback__)
                raise
        return opened.__exit__(exc_type, exc, tb)
