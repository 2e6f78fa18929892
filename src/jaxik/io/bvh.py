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

Parsing and writing are plain numpy: nothing here is traced or jitted. This module reads and
holds the public functions; the writer's channel layouts and Euler angles are in `_bvh_write.py`.
"""

from __future__ import annotations

import itertools
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import _npquat
from .._atomic import atomic_write
from ..pose import Motion, Pose
from ..skeleton import Skeleton
from ._bvh_spec import CANONICAL, CHANNEL_NAMES, BVHError, check_root_mode, rotation_axes
from ._bvh_write import format_text

__all__ = [
    "BVHError",
    "load_bvh",
    "save_bvh",
    "parse_bvh_string",
    "format_bvh_string",
    "CHANNEL_NAMES",
]

_TOKEN = re.compile(r"[{}]|[^\s{}]+")
_BINARY = re.compile(r"[\x00-\x08\x0e-\x1f\x7f]")
_FRAMES = re.compile(r"^\s*frames\s*:\s*(.*?)\s*$", re.IGNORECASE)
_FRAME_TIME = re.compile(r"^\s*frame\s+time\s*:\s*(.*?)\s*$", re.IGNORECASE)


def _show(token: str) -> str:
    """A token quoted for an error message, shortened if long."""
    return repr(token if len(token) <= 40 else token[:37] + "...")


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
    """Tokens of the hierarchy, read line by line so the MOTION block is never tokenised."""

    lines: list[str]
    path: str
    row: int = 0
    buf: list[tuple[str, int]] = field(default_factory=list)

    def error(self, reason: str, line: int | None = None) -> BVHError:
        return BVHError(reason, self.path, line if line is not None else max(self.row, 1))

    def peek(self) -> tuple[str, int] | None:
        while not self.buf and self.row < len(self.lines):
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
            raise self.error(f"expected {word!r} {after}, got {_show(tok)}", line)
        return line

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            value = float(tok)
        except ValueError:
            raise self.error(f"expected {what}, got {_show(tok)}", line) from None
        if not np.isfinite(value):
            raise self.error(f"expected {what}, got {_show(tok)} (not a finite number)", line)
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
        raise lex.error(f"expected a channel count after CHANNELS, got {_show(tok)}", tline)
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
                    f"{k} before {_show(tok)}",
                    tline,
                )
            raise lex.error(
                f"unknown channel name {_show(tok)} {what}; expected one of "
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
                f"got {_show(tok)}",
                line,
            )
    tok, line = lex.next("'MOTION' after the hierarchy")
    if tok.upper() == "ROOT":
        raise lex.error("a second ROOT: files with several skeletons are not supported", line)
    if tok.upper() != "MOTION":
        raise lex.error(f"expected 'MOTION' after the hierarchy, got {_show(tok)}", line)
    if lex.buf:  # the rest of the MOTION line; peek() would read on into the next one
        raise lex.error(f"unexpected {_show(lex.buf[-1][0])} after MOTION", line)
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


def _rotation_axes(node: _Node) -> str:
    return rotation_axes(node.channels)


def _next_content(lines: list[str], row: int) -> int:
    while row < len(lines) and not lines[row].strip():
        row += 1
    return row


def _parse_motion_header(lex: _Lexer) -> tuple[int, float, int]:
    lines, path = lex.lines, lex.path
    row = _next_content(lines, lex.row)
    if row >= len(lines):
        raise BVHError("unexpected end of file, expected 'Frames: <count>'", path, len(lines))
    m = _FRAMES.match(lines[row])
    if not m:
        got = lines[row].strip()
        raise BVHError(f"expected 'Frames: <count>', got {_show(got)}", path, row + 1)
    try:
        frames = int(m.group(1))
    except ValueError:
        raise BVHError(
            f"expected an integer frame count after 'Frames:', got {_show(m.group(1))}",
            path,
            row + 1,
        ) from None
    if frames < 0:
        raise BVHError(f"the frame count must be 0 or more, got {frames}", path, row + 1)
    frames_line = row + 1
    row = _next_content(lines, row + 1)
    if row >= len(lines):
        raise BVHError("unexpected end of file, expected 'Frame Time: <seconds>'", path, len(lines))
    m = _FRAME_TIME.match(lines[row])
    if not m:
        got = lines[row].strip()
        raise BVHError(f"expected 'Frame Time: <seconds>', got {_show(got)}", path, row + 1)
    try:
        dt = float(m.group(1))
    except ValueError:
        dt = float("nan")
    if not (np.isfinite(dt) and dt > 0 and np.isfinite(1.0 / dt)):
        raise BVHError(
            f"expected a positive number of seconds after 'Frame Time:', got {_show(m.group(1))}",
            path,
            row + 1,
        )
    lex.row = row + 1
    return frames, dt, frames_line


def _parse_motion_data(
    lex: _Lexer, frames: int, frames_line: int, columns: list[str]
) -> np.ndarray:
    """The MOTION rows as a `(frames, channels)` float64 array, checked row by row."""
    path, lines, start = lex.path, lex.lines, lex.row
    nchan = len(columns)
    rows: list[list[str]] = []
    numbers: list[int] = []
    for k in range(start, len(lines)):
        toks = lines[k].split()
        if toks:
            rows.append(toks)
            numbers.append(k + 1)
    if nchan == 0 and not rows and len(lines) - start >= frames:
        return np.zeros((frames, 0))  # no channels: one (blank) line per frame
    if len(rows) < frames:
        raise BVHError(
            f"expected {frames} frames ('Frames:' at line {frames_line}), but the file ends "
            f"after {len(rows)}",
            path,
            len(lines),
        )
    if len(rows) > frames:
        raise BVHError(
            f"more data rows than the {frames} frames declared at line {frames_line}",
            path,
            numbers[frames],
        )
    counts = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
    bad = np.flatnonzero(counts != nchan)
    if bad.size:
        k = int(bad[0])
        raise BVHError(
            f"frame {k} has {counts[k]} values, expected {nchan} (one per channel)",
            path,
            numbers[k],
        )
    flat = list(itertools.chain.from_iterable(rows))
    try:
        data = np.array(flat, dtype=np.float64).reshape(frames, nchan)
    except ValueError:
        data = np.empty((frames, nchan))  # the slow path, only to say where the bad token is
        for k, toks in enumerate(rows):
            for c, tok in enumerate(toks):
                try:
                    data[k, c] = float(tok)
                except ValueError:
                    raise BVHError(
                        f"frame {k}: expected a number for {columns[c]}, got {_show(tok)}",
                        path,
                        numbers[k],
                    ) from None
    finite = np.isfinite(data)
    if not finite.all():
        k, c = (int(i) for i in np.argwhere(~finite)[0])
        raise BVHError(
            f"frame {k}: {columns[c]} is {_show(rows[k][c])}, expected a finite number",
            path,
            numbers[k],
        )
    return data


def parse_bvh_string(
    text: str, name: str = "<string>", root_offset: str = "replace"
) -> tuple[Skeleton, Motion]:
    """Parse the text of a BVH file; see `load_bvh`. `name` is used in error messages."""
    check_root_mode(root_offset)
    if text.startswith("\ufeff"):
        text = text[1:]
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    lines = text.split("\n")
    if lines and not lines[-1]:
        lines.pop()
    lex = _Lexer(lines, name)
    binary = _BINARY.search(text, 0, 65536)
    if binary:
        line = text.count("\n", 0, binary.start()) + 1
        byte = ord(binary.group())
        raise BVHError(f"binary data (byte 0x{byte:02x}), this is not a text BVH file", name, line)
    if not text.strip():
        raise BVHError("empty file, expected 'HIERARCHY'", name, 1)

    nodes = _parse_hierarchy(lex)
    names = _name_bones(nodes, lex)
    frames, dt, frames_line = _parse_motion_header(lex)
    columns = [f"{names[i]} {c}" for i, node in enumerate(nodes) for c in node.channels]
    data = _parse_motion_data(lex, frames, frames_line, columns)

    nb = len(nodes)
    offsets = np.asarray([node.offset for node in nodes], dtype=np.float64)
    root = np.repeat(offsets[:1], frames, axis=0)
    rotations = np.zeros((frames, nb, 4))
    rotations[..., 0] = 1.0
    translations = None
    groups: dict[str, tuple[list[int], list[list[int]]]] = {}
    col = 0
    for i, node in enumerate(nodes):
        rot_cols = []
        for c in node.channels:
            axis = _npquat.AXIS[c[0].lower()]
            if c.endswith("position"):
                if i == 0:
                    if root_offset == "add":
                        root[:, axis] += data[:, col]
                    else:
                        root[:, axis] = data[:, col]
                else:
                    if translations is None:
                        translations = np.repeat(offsets[None], frames, axis=0)
                    translations[:, i, axis] = data[:, col]
            else:
                rot_cols.append(col)
            col += 1
        if rot_cols:
            bones, cols = groups.setdefault(_rotation_axes(node), ([], []))
            bones.append(i)
            cols.append(rot_cols)
    for axes, (bones, cols) in groups.items():
        rotations[:, bones] = _npquat.from_euler(data[:, np.asarray(cols)], axes)

    skeleton = Skeleton(
        names,
        [node.parent for node in nodes],
        offsets,
        end_sites=[node.end_site for node in nodes],
        channels=[node.channels for node in nodes],
    )
    return skeleton, Motion(Pose(root, rotations, translations), 1.0 / dt)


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
    `1 / Frame Time`.

    **Raises:** `BVHError` (a `ValueError`) naming the file, the line and what was expected;
    `OSError` when the file cannot be read.
    """
    check_root_mode(root_offset)
    raw = Path(path).read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        # old exporters write Latin-1 names; binary data is caught by the parser
        text = raw.decode("latin-1")
    return parse_bvh_string(text, os.fspath(path), root_offset)


# ----------------------------------------------------------------------------------------------
# writing (the channel layouts and Euler angles are in _bvh_write.py)


def format_bvh_string(
    skeleton: Skeleton, motion: Motion, root_offset: str = "replace", decimals: int = 6
) -> str:
    """The text of a BVH file for a skeleton and motion; see `save_bvh`."""
    return format_text(skeleton, motion, root_offset, decimals, "<string>")


def save_bvh(
    path: str | os.PathLike,
    skeleton: Skeleton,
    motion: Motion,
    *,
    root_offset: str = "replace",
    decimals: int = 6,
) -> None:
    """Write a skeleton and motion as a BVH file, atomically.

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
    - `decimals`: digits after the decimal point in the MOTION block.

    **Raises:** `BVHError` if the motion cannot be written (NaN or inf, a rotation or
    translation a joint has no channel for, a name BVH cannot hold); `OSError` naming `path`
    if the file cannot be written. In both cases an existing file is left untouched.
    """
    where = os.fspath(path)
    text = format_text(skeleton, motion, root_offset, decimals, where)
    atomic_write(path, text.encode("utf-8"), "BVH file")
