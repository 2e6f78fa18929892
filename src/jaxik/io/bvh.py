"""BVH motion capture files: read into `Skeleton` + `Motion`, write them back.

Conventions (see docs/bvh.md):
- Rotations compose intrinsically in the order the channels are listed:
  `Zrotation Yrotation Xrotation` is `R_z R_y R_x`. Angles in the file are degrees; rotations
  come back as wxyz quaternions.
- Root position channels replace the root OFFSET (`root_offset="replace"`, the default: Blender,
  bvhio, CMU, LAFAN1, Rokoko) or are added to it (`root_offset="add"`, some Rigify exports).
  In both modes the OFFSET is kept in `skeleton.offsets[0]`, so saving can write it back.
- Position channels on non-root joints replace that joint's OFFSET; they become
  `Pose.translations` (`None` when the file has none).
- End Sites become leaf bones with `end_sites=True`, identity rotations and channels `()`, named
  `<Parent>_End` (`<Parent>_End2`, ... where that name is taken).

Parsing and writing are plain numpy: nothing here is traced or jitted. This module reads the
hierarchy and holds the public functions; the MOTION rows are read block by block in
`_bvh_motion.py` (so `iter_bvh` can hand out a long take in chunks), the writer's channel
layouts, Euler angles and `BVHWriter` (a long take written in chunks) are in `_bvh_write.py`.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from .._atomic import atomic_write
from ..pose import Motion, Pose
from ..skeleton import Skeleton
from ._bvh_motion import PoseLayout, Text, motion_rows, show
from ._bvh_spec import CANONICAL, CHANNEL_NAMES, BVHError, check_root_mode
from ._bvh_write import BVHWriter, format_text

__all__ = [
    "BVHError",
    "BVHChunks",
    "load_bvh",
    "iter_bvh",
    "save_bvh",
    "BVHWriter",
    "parse_bvh_string",
    "format_bvh_string",
    "CHANNEL_NAMES",
]

_TOKEN = re.compile(r"[{}]|[^\s{}]+")
_BINARY = re.compile(r"[\x00-\x08\x0e-\x1f\x7f]")
_FRAMES = re.compile(r"^\s*frames\s*:\s*(.*?)\s*$", re.IGNORECASE)
_MOTION_LINE = re.compile(r"^[^\S\n]*MOTION[^\S\n]*$", re.IGNORECASE | re.MULTILINE)
# `_rig` of each hierarchy read, by its text (`_read_head`)
_HEADS: dict = {}
_FRAME_TIME = re.compile(r"^\s*frame\s+time\s*:\s*(.*?)\s*$", re.IGNORECASE)


# ----------------------------------------------------------------------------------------------
# reading


@dataclass
class _Node:
    name: str
    parent: int
    line: int
    end_site: bool = False
    offset: tuple[float, float, float] | None = None
    channels: tuple[str, ...] = ()
    channels_line: int = 0
    has_children: bool = False


@dataclass
class _Lexer:
    """Tokens of the hierarchy, read line by line so the MOTION block is never tokenised;
    `fill` appends the next block's lines to `lines` (False at the end of the file)."""

    lines: list[str]
    path: str
    fill: Callable[[], bool] = lambda: False
    row: int = 0
    buf: list[tuple[str, int]] = field(default_factory=list)

    def error(self, reason: str, line: int | None = None) -> BVHError:
        return BVHError(reason, self.path, line if line is not None else max(self.row, 1))

    def peek(self) -> tuple[str, int] | None:
        while not self.buf and (self.row < len(self.lines) or self.fill()):
            self.row += 1
            self.buf = [(t, self.row) for t in reversed(_TOKEN.findall(self.lines[self.row - 1]))]
        return self.buf[-1] if self.buf else None

    def next(self, expected: str) -> tuple[str, int]:
        tok = self.peek()
        if tok is None:
            raise self.error(f"unexpected end of file, expected {expected}", len(self.lines))
        return self.buf.pop()

    def expect(self, word: str, after: str) -> int:
        tok, line = self.next(f"{word!r} {after}")
        if tok.lower() != word.lower():
            raise self.error(f"expected {word!r} {after}, got {show(tok)}", line)
        return line

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            value = float(tok)
        except ValueError:
            raise self.error(f"expected {what}, got {show(tok)}", line) from None
        if not np.isfinite(value):
            raise self.error(f"expected {what}, got {show(tok)} (not a finite number)", line)
        return value

    def name(self, keyword: str, line: int) -> str:
        """The rest of the keyword's line up to an opening brace, spaces kept single."""
        parts = []
        while (tok := self.peek()) is not None and tok[1] == line and tok[0] != "{":
            parts.append(self.buf.pop()[0])
        if not parts:
            raise self.error(f"expected a joint name after {keyword}", line)
        return " ".join(parts)


def _describe(node: _Node) -> str:
    if node.end_site:
        return f"End Site of {node.name}"
    return f"{'ROOT' if node.parent < 0 else 'JOINT'} {node.name}"


def _parse_channels(lex: _Lexer, node: _Node, line: int) -> None:
    what = f"in {_describe(node)}"
    if node.end_site:
        raise lex.error(f"an End Site has no channels (CHANNELS {what})", line)
    if node.channels_line:
        raise lex.error(f"second CHANNELS {what} (first at line {node.channels_line})", line)
    if node.has_children:
        raise lex.error(f"CHANNELS {what} must come before its child joints", line)
    tok, tline = lex.next("a channel count after CHANNELS")
    if not (tok.isascii() and tok.isdigit()):
        raise lex.error(f"expected a channel count after CHANNELS, got {show(tok)}", tline)
    count = int(tok)
    if count > 6:
        raise lex.error(f"CHANNELS {count} {what}: at most 6 channels are possible", tline)
    names: list[str] = []
    for k in range(count):
        tok, tline = lex.next(f"{count} channel names after CHANNELS {count}")
        canon = CANONICAL.get(tok.lower())
        if canon is None:
            if tok.upper() in ("JOINT", "END", "OFFSET", "CHANNELS", "MOTION", "}", "{"):
                raise lex.error(
                    f"expected {count} channel names after CHANNELS {count} {what}, got only "
                    f"{k} before {show(tok)}",
                    tline,
                )
            raise lex.error(
                f"unknown channel name {show(tok)} {what}; expected one of "
                f"{', '.join(CHANNEL_NAMES)}",
                tline,
            )
        if canon in names:
            raise lex.error(f"channel {canon} is listed twice {what}", tline)
        names.append(canon)
    node.channels = tuple(names)
    node.channels_line = line


def _parse_hierarchy(lex: _Lexer) -> list[_Node]:
    first = lex.peek()
    if first is None:
        raise lex.error("empty file, expected 'HIERARCHY'", 1)
    lex.expect("HIERARCHY", "at the start of a BVH file")
    line = lex.expect("ROOT", "after HIERARCHY")
    nodes = [_Node(lex.name("ROOT", line), -1, line)]
    lex.expect("{", f"after ROOT {nodes[0].name}")
    stack = [0]
    while stack:
        cur = nodes[stack[-1]]
        tok, line = lex.next(f"'}}' closing {_describe(cur)} (opened at line {cur.line})")
        word = tok.upper()
        if word == "OFFSET":
            if cur.offset is not None:
                raise lex.error(f"second OFFSET in {_describe(cur)}", line)
            what = f"3 numbers after OFFSET in {_describe(cur)}"
            cur.offset = (lex.number(what), lex.number(what), lex.number(what))
        elif word == "CHANNELS":
            _parse_channels(lex, cur, line)
        elif word in ("JOINT", "END"):
            if cur.end_site:
                raise lex.error(
                    f"an End Site cannot have children ({tok} in {_describe(cur)})", line
                )
            if word == "JOINT":
                node = _Node(lex.name("JOINT", line), stack[-1], line)
            else:
                lex.expect("Site", "after 'End'")
                node = _Node(cur.name, stack[-1], line, end_site=True)
            lex.expect("{", f"after {_describe(node)}")
            cur.has_children = True
            nodes.append(node)
            stack.append(len(nodes) - 1)
        elif tok == "}":
            if cur.offset is None:
                raise lex.error(f"{_describe(cur)} (line {cur.line}) has no OFFSET", line)
            stack.pop()
        elif word in ("MOTION", "ROOT"):
            raise lex.error(
                f"expected '}}' closing {_describe(cur)} (opened at line {cur.line}) before {tok}",
                line,
            )
        else:
            expected = (
                "OFFSET or '}'" if cur.end_site else "OFFSET, CHANNELS, JOINT, End Site or '}'"
            )
            raise lex.error(
                f"expected {expected} in {_describe(cur)} (opened at line {cur.line}), "
                f"got {show(tok)}",
                line,
            )
    tok, line = lex.next("'MOTION' after the hierarchy")
    if tok.upper() == "ROOT":
        raise lex.error("a second ROOT: files with several skeletons are not supported", line)
    if tok.upper() != "MOTION":
        raise lex.error(f"expected 'MOTION' after the hierarchy, got {show(tok)}", line)
    if lex.buf:  # the rest of the MOTION line; peek() would read on into the next one
        raise lex.error(f"unexpected {show(lex.buf[-1][0])} after MOTION", line)
    return nodes


def _name_bones(nodes: list[_Node], lex: _Lexer) -> list[str]:
    seen: dict[str, int] = {}
    for node in nodes:
        if not node.end_site:
            if node.name in seen:
                raise lex.error(
                    f"duplicate joint name {node.name!r} (first at line {seen[node.name]})",
                    node.line,
                )
            seen[node.name] = node.line
    names = []
    for node in nodes:
        if node.end_site:
            base = f"{node.name}_End"
            name, k = base, 1
            while name in seen:
                k += 1
                name = f"{base}{k}"
            seen[name] = node.line
            names.append(name)
        else:
            names.append(node.name)
    return names


def _next_content(lex: _Lexer, row: int) -> int:
    while (row < len(lex.lines) or lex.fill()) and not lex.lines[row].strip():
        row += 1
    return row


def _parse_motion_header(lex: _Lexer) -> tuple[int, float, int]:
    lines, path = lex.lines, lex.path
    row = _next_content(lex, lex.row)
    if row >= len(lines):
        raise BVHError("unexpected end of file, expected 'Frames: <count>'", path, len(lines))
    m = _FRAMES.match(lines[row])
    if not m:
        got = lines[row].strip()
        raise BVHError(f"expected 'Frames: <count>', got {show(got)}", path, row + 1)
    try:
        frames = int(m.group(1))
    except ValueError:
        raise BVHError(
            f"expected an integer frame count after 'Frames:', got {show(m.group(1))}",
            path,
            row + 1,
        ) from None
    if frames < 0:
        raise BVHError(f"the frame count must be 0 or more, got {frames}", path, row + 1)
    frames_line = row + 1
    row = _next_content(lex, row + 1)
    if row >= len(lines):
        raise BVHError("unexpected end of file, expected 'Frame Time: <seconds>'", path, len(lines))
    m = _FRAME_TIME.match(lines[row])
    if not m:
        got = lines[row].strip()
        raise BVHError(f"expected 'Frame Time: <seconds>', got {show(got)}", path, row + 1)
    try:
        dt = float(m.group(1))
    except ValueError:
        dt = float("nan")
    if not (np.isfinite(dt) and dt > 0 and np.isfinite(1.0 / dt)):
        raise BVHError(
            f"expected a positive number of seconds after 'Frame Time:', got {show(m.group(1))}",
            path,
            row + 1,
        )
    lex.row = row + 1
    return frames, dt, frames_line


@dataclass
class _Head:
    """What precedes the MOTION rows, and where they start."""

    skeleton: Skeleton
    layout: PoseLayout
    frames: int
    dt: float
    frames_line: int
    columns: tuple[str, ...]
    line: int  # lines before the first row (the one after 'Frame Time:')
    rest: list[bytes]  # the blocks already read, from that row on


def _rig(nodes: list[_Node], names: list[str], root_offset: str):
    """`(skeleton, layout, columns)` of a parsed hierarchy: what a header gives its rows."""
    offsets = np.asarray([node.offset for node in nodes], dtype=np.float64)
    offsets.setflags(write=False)  # shared by every file of the rig
    channels = [node.channels for node in nodes]
    skeleton = Skeleton(
        names,
        [node.parent for node in nodes],
        offsets,
        end_sites=[node.end_site for node in nodes],
        channels=channels,
    )
    columns = tuple(f"{names[i]} {c}" for i, node in enumerate(nodes) for c in node.channels)
    layout = PoseLayout(channels, offsets, root_offset)
    return skeleton, layout, columns


def _read_head(text: Text, blocks: Iterator[bytes], name: str, root_offset: str) -> _Head:
    """The hierarchy and the MOTION header, read from the first blocks of the text."""
    lines: list[str] = []
    read: list[tuple[int, bytes]] = []  # each block read: (index of its first line, block)
    chars = [0]

    def fill() -> bool:
        block = next(blocks, None)
        if block is None:
            return False
        part = text.decode(block, first=not read)
        read.append((len(lines), block))
        chars[0] += len(part)
        new = part.split("\n")
        if part.endswith("\n"):
            new.pop()
        lines.extend(new)
        return True

    lex = _Lexer(lines, name, fill)
    while chars[0] < 65536 and fill():
        pass
    prefix = "\n".join(lines)[:65536]
    binary = _BINARY.search(prefix)
    if binary:
        line = prefix.count("\n", 0, binary.start()) + 1
        byte = ord(binary.group())
        raise BVHError(f"binary data (byte 0x{byte:02x}), this is not a text BVH file", name, line)
    # the hierarchy's text, where the MOTION keyword has a line of its own (every writer's
    # way): the key of the rig parsed from it, so that a library's clips of one rig parse
    # and build it once
    motion = _MOTION_LINE.search(prefix)
    key = None if motion is None else (prefix[: motion.end()], root_offset)
    rig = _HEADS.get(key) if key is not None else None
    if rig is None:
        # a file of only white space is reported by the hierarchy's first token ("empty file")
        nodes = _parse_hierarchy(lex)
        names = _name_bones(nodes, lex)
        rig = _rig(nodes, names, root_offset)
        # a parse that ended on that line read those lines and no other: any file that
        # starts with them has this rig
        if key is not None and lex.row == key[0].count("\n") + 1:
            if len(_HEADS) >= 64:
                _HEADS.pop(next(iter(_HEADS), None), None)
            _HEADS[key] = rig
    else:
        lex.row = key[0].count("\n") + 1
    skeleton, layout, columns = rig
    frames, dt, frames_line = _parse_motion_header(lex)

    rest: list[bytes] = []
    for k, (first, block) in enumerate(read):
        if first <= lex.row < (read[k + 1][0] if k + 1 < len(read) else len(lines)):
            pos = 0
            for _ in range(lex.row - first):
                pos = block.index(b"\n", pos) + 1
            rest = [block[pos:]] + [b for _, b in read[k + 1 :]]
            break
    return _Head(skeleton, layout, frames, dt, frames_line, columns, lex.row, rest)


def _rows(head: _Head, text: Text, blocks: Iterator[bytes], name: str, lines: bool = False):
    return motion_rows(
        itertools.chain(head.rest, blocks),
        text.decode,
        head.frames,
        head.frames_line,
        head.columns,
        name,
        head.line,
        lines,
    )


def _read(text: Text, name: str, root_offset: str) -> tuple[Skeleton, Motion]:
    check_root_mode(root_offset)
    with contextlib.closing(text.blocks()) as blocks:
        head = _read_head(text, blocks, name, root_offset)
        parts = list(_rows(head, text, blocks, name))
    nchan = len(head.columns)
    if nchan and parts:
        data = parts[0] if len(parts) == 1 else np.concatenate(parts)
    else:
        data = np.zeros((head.frames, nchan))  # no rows, or one (blank) line per frame
    root, rotations, translations = head.layout.arrays(data)
    return head.skeleton, Motion(Pose(root, rotations, translations), 1.0 / head.dt)


def parse_bvh_string(
    text: str, name: str = "<string>", root_offset: str = "replace"
) -> tuple[Skeleton, Motion]:
    """Parse the text of a BVH file; see `load_bvh`. `name` is used in error messages."""
    return _read(Text.of_string(text), name, root_offset)


def load_bvh(path: str | os.PathLike, root_offset: str = "replace") -> tuple[Skeleton, Motion]:
    """Read a BVH file into a skeleton and a motion.

    **Arguments:**
    - `path`: the file.
    - `root_offset`: `"replace"` (default) puts the root position channels in
      `root_position` as they are; `"add"` adds the root OFFSET to them. Either way the OFFSET
      stays in `skeleton.offsets[0]`.

    **Returns:** `(skeleton, motion)`: End Sites are leaf bones (`end_sites=True`), each bone
    keeps its channel names in `skeleton.channels`; `motion.pose` has `root_position`
    `(frames, 3)`, `rotations` `(frames, bones, 4)` (wxyz) and `translations`
    `(frames, bones, 3)` or `None`, float64 where x64 is enabled; `motion.fps` is
    `1 / Frame Time`. The text is UTF-8, or Latin-1 where it is not valid UTF-8.

    **Raises:** `BVHError` (a `ValueError`) naming the file, the line and what was expected;
    `OSError` when the file cannot be read.
    """
    return _read(Text.of_file(path), os.fspath(path), root_offset)


class BVHChunks:
    """A BVH file opened by `iter_bvh`: its skeleton and frame rate, read when it is opened,
    and its motion, read again from the file (or from its bytes, `data`, when given) `chunk`
    frames at a time each time it is iterated.

    **Attributes:** `path`, `skeleton`, `fps`, `num_frames` (as declared by `Frames:`),
    `chunk`.

    Iterating yields `Pose`s of `chunk` frames (the last one shorter) whose concatenation is
    `load_bvh(path).pose`, with the same checks and messages (`BVHError`): a problem is raised
    when the chunk holding it is read, or at the end of the file for those `load_bvh` puts
    first (too few rows), so the chunks before it may have been handed out already.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        chunk: int = 4096,
        root_offset: str = "replace",
        *,
        data: bytes | None = None,
    ):
        if chunk < 1:
            raise ValueError(f"chunk must be a positive number of frames, got {chunk}")
        check_root_mode(root_offset)
        self.path, self.chunk = os.fspath(path), int(chunk)
        text = Text.of_file(path) if data is None else Text.of_bytes(data)
        with contextlib.closing(text.blocks()) as blocks:
            self._head = _read_head(text, blocks, self.path, root_offset)
        self._text = text.resumed(text.position)
        self.skeleton: Skeleton = self._head.skeleton
        self.fps = 1.0 / self._head.dt
        self.num_frames = self._head.frames

    def __iter__(self) -> Iterator[Pose]:
        for arrays in self.arrays():
            yield Pose(*arrays)

    @property
    def layout(self) -> PoseLayout:
        """Where each column of `rows()` goes (`PoseLayout.arrays` turns rows into arrays)."""
        return self._head.layout

    def arrays(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
        """The chunks as numpy float64 arrays `(root_position, rotations, translations or
        None)`, for numpy consumers (no device transfer)."""
        for data in self.rows():
            yield self._head.layout.arrays(data)

    def rows(self, text: bool = False) -> Iterator:
        """The chunks as the file's rows `(frames, channels)` float64, before any conversion:
        for a consumer that converts them itself (`batch fk` does it inside its XLA program).
        With `text=True` each chunk is `(rows, lines)`: `lines` the rows as the file writes
        them, a `str` a frame without its line end (what `save_bvh(..., source=)` copies)."""
        head, n = self._head, self.chunk
        source = self._text.resumed(self._text.start)
        with contextlib.closing(source.blocks()) as blocks:
            rows = _rows(head, source, blocks, self.path, text)
            if not head.columns:
                for _ in rows:  # nothing to read but the checks, to the end of the file
                    pass
                for a in range(0, head.frames, n):
                    m = min(n, head.frames - a)
                    yield (np.zeros((m, 0)), [""] * m) if text else np.zeros((m, 0))
                return
            pending: list[np.ndarray] = []
            lines: list[str] = []
            have = 0
            for block in rows:
                if text:
                    block, new = block
                    lines += new
                if len(block):
                    pending.append(block)
                    have += len(block)
                while have >= n:
                    data = pending[0] if len(pending) == 1 else np.concatenate(pending)
                    yield (data[:n], lines[:n]) if text else data[:n]
                    pending, have = ([data[n:]] if have > n else []), have - n
                    del lines[:n]
            if have:
                data = pending[0] if len(pending) == 1 else np.concatenate(pending)
                yield (data, lines) if text else data


def iter_bvh(
    path: str | os.PathLike,
    chunk: int = 4096,
    *,
    root_offset: str = "replace",
    data: bytes | None = None,
) -> BVHChunks:
    """Open a BVH file to read its motion in chunks, so a long take is never in memory at
    once: memory is bounded by `chunk` frames, not by the file.

    **Arguments:** `path`; `chunk` frames per `Pose` handed out; `root_offset` as in
    `load_bvh`; `data`: the file's bytes, when the caller has read them already (to hash
    exactly what is parsed): they are parsed instead of the file, which `path` still names in
    messages.

    **Returns:** a `BVHChunks` with `skeleton`, `fps` and `num_frames` read now (a bad
    hierarchy or MOTION header raises `BVHError` here, as `load_bvh` would); iterate it for
    the `Pose`s, `(chunk, ...)` arrays as in `load_bvh`, each pass reading the file again.

    **Example:** `for pose in iter_bvh("take.bvh", 4096): ...`
    """
    return BVHChunks(path, chunk, root_offset, data=data)


# ----------------------------------------------------------------------------------------------
# writing (the channel layouts and Euler angles are in _bvh_write.py)


def format_bvh_string(
    skeleton: Skeleton, motion: Motion, root_offset: str = "replace", decimals: int = 6
) -> str:
    """The text of a BVH file for a skeleton and motion; see `save_bvh`."""
    return format_text(skeleton, motion, root_offset, decimals, "<string>")[0]


def save_bvh(
    path: str | os.PathLike,
    skeleton: Skeleton,
    motion: Motion,
    *,
    root_offset: str = "replace",
    decimals: int = 6,
    source: str | os.PathLike | BVHChunks | None = None,
) -> int:
    """Write a skeleton and motion as a BVH file, atomically; with `source`, each frame still
    as the source file has it is written as that file's own row.

    Each bone keeps the channel layout in `skeleton.channels` (as read by `load_bvh`); a
    skeleton built in code gets `Xposition Yposition Zposition Zrotation Yrotation Xrotation`
    on the root, `Zrotation Yrotation Xrotation` on other joints (plus position channels where
    `motion.pose.translations` differ from the offsets), and End Sites for bones flagged
    `end_sites`. Bones are written depth first, children in index order.

    **Arguments:**
    - `path`: the file to write; an existing file is replaced only once the new one is complete.
    - `skeleton`, `motion`: rotations `(frames, bones, 4)` are written as Euler angles in
      degrees in each joint's order (middle angle in [-90, 90], the others in (-180, 180]).
    - `root_offset`: as in `load_bvh`; with `"add"` the root channels hold `root_position`
      minus the root OFFSET, so the file loads back with `root_offset="add"`.
    - `decimals`: digits after the decimal point in the rows written from the motion: with
      the default 6, each angle (degrees) and position (file units) within 5e-7 of the
      motion's.
    - `source`: the BVH file the motion was read from (its path, or its `BVHChunks`), for a
      file that differs from it only where the motion does. Frame `k` is written as the
      source's row `k`, byte for byte but for the line end (LF, as on every line written),
      where the pose that row reads as is frame `k`'s exactly: root position, rotations and
      translations (but the root's, which no file holds) equal as numbers in the motion's
      dtype, the row read as the written file will be, with this `root_offset` and the
      skeleton's OFFSETs. So a kept row reads back as its frame does, whatever its digits; the
      other frames are written from the motion, as without a source, and the rows past the
      source's end too. Its frames past the motion's are not read.

    **Returns:** the number of frames written as the source's rows (0 without a source).

    **Raises:** `BVHError` if the motion cannot be written (NaN or inf, a rotation or
    translation a joint has no channel for, a name BVH cannot hold) or the source cannot be
    read; `ValueError` if the source is another rig (its bone names, parents, End Sites or
    channels are not those written), whose rows could not be kept; `OSError` naming `path` if
    the file cannot be written (or the source if it cannot be read). In every case an
    existing file is left untouched.

    To write a long take chunk by chunk without holding it whole, use `BVHWriter` (the same
    bytes, with `frames` given up front).
    """
    where = os.fspath(path)
    text, kept = format_text(skeleton, motion, root_offset, decimals, where, source)
    atomic_write(path, text.encode("utf-8"), "BVH file")
    return kept
