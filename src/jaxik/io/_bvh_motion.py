"""The MOTION block of a BVH file, read in blocks: the file's text in blocks of whole lines, the
rows of each block checked and parsed, and the pose arrays of the rows.

A block in the common plain form (ASCII decimals separated by spaces and tabs) is parsed by
numpy's C text reader, which rounds each token as `float()` does; any other block, and any
block where that reader refuses something, goes through the exact reader that splits lines
into tokens and reports the first bad one. The checks over the whole block keep `load_bvh`'s
order (the row count, then a row of the wrong length, then a token that is not a number, then
a non-finite value) even when the first problem is found in one block and a graver one later.
"""

from __future__ import annotations

import codecs
import io
import itertools
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import BinaryIO

import numpy as np

from .. import _npquat
from ._bvh_spec import BVHError, rotation_axes

__all__ = ["BLOCK", "Text", "motion_rows", "PoseLayout", "show"]

BLOCK = 1 << 18  # bytes per read: numpy's reader is fastest on blocks that stay in cache
EULER_BLOCK = 8192  # rotations per Euler conversion: its temporaries stay in cache (3x faster)
# the bytes of the plain form; others (nan, inf, hex, "_", ",", other spaces) go the exact way
_PLAIN = b"0123456789+-.eE \t\n"


def show(token: str) -> str:
    """A token quoted for an error message, shortened if long."""
    return repr(token if len(token) <= 40 else token[:37] + "...")


def _lf(raw: bytes) -> bytes:
    return raw.replace(b"\r\n", b"\n").replace(b"\r", b"\n") if b"\r" in raw else raw


class Text:
    """The text of a BVH file as `load_bvh` reads it, in blocks of whole lines (bytes, CRLF and
    lone CR made LF), so that a long file is never in memory at once.

    The text is UTF-8 (a BOM dropped) where the whole file is valid UTF-8, else Latin-1, as
    old exporters write names. Which one is decided, by reading the file through once, only
    when a block holds a byte that is not ASCII: an ASCII file is read once.
    """

    def __init__(
        self,
        opener: Callable[[], BinaryIO],
        *,
        encoding: str | None = None,
        errors: str = "strict",
        bom: bool = False,
        start: int = 0,
        size: int | None = None,
    ):
        self.opener, self.encoding, self.errors, self.bom = opener, encoding, errors, bom
        self.start, self.size = start, size or BLOCK
        self.position = start  # the file offset just past the last block handed out

    @classmethod
    def of_file(cls, path) -> Text:
        return cls(lambda: open(path, "rb"), bom=True)

    @classmethod
    def of_bytes(cls, data: bytes) -> Text:
        """The text of a file's bytes already read, decoded as the file's would be."""
        return cls(lambda: io.BytesIO(data), bom=True)

    @classmethod
    def of_string(cls, text: str) -> Text:
        data = text.encode("utf-8", "surrogatepass")  # any str, lone surrogates too
        return cls(lambda: io.BytesIO(data), encoding="utf-8", errors="surrogatepass")

    def resumed(self, start: int) -> Text:
        """The same text from file offset `start` (the start of a block) on."""
        return Text(
            self.opener,
            encoding=self.encoding,
            errors=self.errors,
            bom=self.bom,
            start=start,
            size=self.size,
        )

    def blocks(self) -> Iterator[bytes]:
        with self.opener() as f:
            f.seek(self.start)
            pending, size = b"", self.size
            while True:
                raw = f.read(size)
                buf = pending + raw if pending else raw
                if not raw:
                    if buf:
                        self.position += len(buf)
                        yield _lf(buf)
                    return
                # the last line end, a CR at the very end excepted (its LF may follow)
                cut = max(buf.rfind(b"\n"), buf.rfind(b"\r", 0, len(buf) - 1)) + 1
                if not cut:
                    pending, size = buf, 2 * size  # a long line: read on, in growing steps
                    continue
                self.position += cut
                pending, size = buf[cut:], self.size
                yield _lf(buf[:cut])

    def decode(self, block: bytes, first: bool = False) -> str:
        """A block's text; `first`: the block starts the file (a BOM there is dropped)."""
        if block.isascii():
            return block.decode("ascii")
        if self.encoding is None:
            self.encoding = self._whole_file_encoding()
        codec = "utf-8-sig" if first and self.bom and self.encoding == "utf-8" else self.encoding
        text = block.decode(codec, self.errors)
        return text[1:] if first and text.startswith("\ufeff") else text

    def _whole_file_encoding(self) -> str:
        decoder = codecs.getincrementaldecoder("utf-8")()
        try:
            with self.opener() as f:
                for raw in iter(lambda: f.read(1 << 20), b""):
                    decoder.decode(raw)
            decoder.decode(b"", final=True)
        except UnicodeDecodeError:
            return "latin-1"
        return "utf-8"


def _plain_rows(block: bytes, nchan: int) -> np.ndarray | None:
    """The rows of a block in the plain form, by numpy's C reader; None wherever the exact
    reader could differ or has something to report: another byte, a row of another length, a
    token that is not a number, a non-finite value (`1e999`)."""
    if nchan == 0 or block.translate(None, _PLAIN):
        return None
    if not block.strip():  # blank lines only (numpy would warn "input contained no data")
        return np.empty((0, nchan))
    try:
        data = np.loadtxt(io.BytesIO(block), np.float64, comments=None, ndmin=2)
    except ValueError:
        return None
    if data.shape[1] != nchan or not np.isfinite(data).all():
        return None
    return data


def _plain_lines(block: bytes) -> list[str]:
    """The non-blank lines of a block in the plain form (ASCII), without their line ends: the
    rows numpy's reader reads, one a line, blank lines skipped."""
    return [ln.decode("ascii") for ln in block.split(b"\n") if ln.strip()]


def _split_rows(text: str, line: int) -> tuple[list[list[str]], list[int], list[str]]:
    """The non-blank lines of a block as tokens, their line numbers and their text."""
    lines = text.split("\n")
    if text.endswith("\n"):
        lines.pop()
    rows, numbers, texts = [], [], []
    for k, ln in enumerate(lines):
        toks = ln.split()
        if toks:
            rows.append(toks)
            numbers.append(line + k + 1)
            texts.append(ln)
    return rows, numbers, texts


def _exact_rows(rows, numbers, first, columns, path) -> tuple[np.ndarray | None, tuple | None]:
    """The values of a block's rows read token by token, or its gravest problem as
    `(rank, BVHError)`: 0 a row of the wrong length, 1 a token that is not a number, 2 a
    non-finite value, each the first of its kind."""
    nchan = len(columns)
    for k, toks in enumerate(rows):
        if len(toks) != nchan:
            reason = f"frame {first + k} has {len(toks)} values, expected {nchan} (one per channel)"
            return None, (0, BVHError(reason, path, numbers[k]))
    flat = list(itertools.chain.from_iterable(rows))
    try:
        data = np.array(flat, dtype=np.float64).reshape(len(rows), nchan)
    except ValueError:
        data = np.empty((len(rows), nchan))  # token by token, to say where the bad one is
        for k, toks in enumerate(rows):
            for c, tok in enumerate(toks):
                try:
                    data[k, c] = float(tok)
                except ValueError:
                    reason = (
                        f"frame {first + k}: expected a number for {columns[c]}, got {show(tok)}"
                    )
                    return None, (1, BVHError(reason, path, numbers[k]))
    finite = np.isfinite(data)
    if not finite.all():
        k, c = (int(i) for i in np.argwhere(~finite)[0])
        reason = f"frame {first + k}: {columns[c]} is {show(rows[k][c])}, expected a finite number"
        return None, (2, BVHError(reason, path, numbers[k]))
    return data, None


def motion_rows(
    blocks: Iterable[bytes],
    decode: Callable[[bytes], str],
    frames: int,
    frames_line: int,
    columns: Sequence[str],
    path: str,
    line: int,
    text: bool = False,
) -> Iterator:
    """The MOTION rows, `(rows, channels)` float64 block by block, checked as `load_bvh` checks
    the whole block.

    **Arguments:** `blocks` of whole lines from the first line after `Frame Time:` on, which
    is line `line + 1`; `decode` a block's text; `frames` as declared at line `frames_line`;
    `columns` the channels' names for messages; `path` for messages; `text`: yield each block
    as `(rows, lines)`, `lines` the rows' text as in the file (a `str` a row, its line end
    dropped), for a writer that copies rows.

    **Raises:** `BVHError` where `load_bvh` reports one. Rows past `frames` are reported at
    once; other problems once the file has been read to its end, as a short file is graver;
    rows are not handed out once a problem is found, those before it are.
    """
    nchan = len(columns)
    start, rows = line, 0
    problem = None
    for block in blocks:
        if not block:
            continue
        lines = block.count(b"\n") + (not block.endswith(b"\n"))
        data = _plain_rows(block, nchan)
        texts = None
        if text and data is not None:
            texts = _plain_lines(block)
            if len(texts) != len(data):  # never seen; the exact reader decides
                data = None
        if data is None or rows + len(data) > frames:
            toks, numbers, texts = _split_rows(decode(block), line)
            if rows + len(toks) > frames:
                raise BVHError(
                    f"more data rows than the {frames} frames declared at line {frames_line}",
                    path,
                    numbers[frames - rows],
                )
            data, found = _exact_rows(toks, numbers, rows, columns, path)
            if found is not None and (problem is None or found[0] < problem[0]):
                problem = found
            rows += len(toks)
        else:
            rows += len(data)
        line += lines
        if problem is None:
            yield (data, texts) if text else data
    no_channels = nchan == 0 and rows == 0 and line - start >= frames  # one blank line a frame
    if rows < frames and not no_channels:
        raise BVHError(
            f"expected {frames} frames ('Frames:' at line {frames_line}), but the file ends "
            f"after {rows}",
            path,
            line,
        )
    if problem is not None:
        raise problem[1]


class PoseLayout:
    """Where each channel of a MOTION row goes: root position, a bone's translation or its
    rotation (bones with the same rotation order converted together).

    **Arguments:** `channels` of each bone in file order; `offsets (bones, 3)`; `root_offset`
    "replace" or "add" (see `load_bvh`).
    """

    def __init__(self, channels, offsets: np.ndarray, root_offset: str):
        self.offsets, self.add = offsets, root_offset == "add"
        self.root: list[tuple[int, int]] = []  # (axis, column)
        self.moved: list[tuple[int, int, int]] = []  # (bone, axis, column)
        groups: dict[str, tuple[list[int], list[list[int]]]] = {}
        col = 0
        for i, chans in enumerate(channels):
            rot_cols = []
            for c in chans:
                axis = _npquat.AXIS[c[0].lower()]
                if not c.endswith("position"):
                    rot_cols.append(col)
                elif i == 0:
                    self.root.append((axis, col))
                else:
                    self.moved.append((i, axis, col))
                col += 1
            if rot_cols:
                bones, cols = groups.setdefault(rotation_axes(chans), ([], []))
                bones.append(i)
                cols.append(rot_cols)
        self.groups = [(a, np.asarray(b), np.asarray(c)) for a, (b, c) in groups.items()]
        self._key: tuple | None = None  # `key()`, made once: the files of a rig share a layout

    def key(self) -> tuple:
        """The layout as nested tuples of ints and strings (hashable: a static argument of a
        jitted program that converts rows itself): `(bones, add, root, moved, groups)` with
        `groups` as `(axes, bones, columns per bone)`."""
        if self._key is None:
            groups = tuple(
                (axes, tuple(int(b) for b in bones), tuple(tuple(int(c) for c in r) for r in cols))
                for axes, bones, cols in self.groups
            )
            self._key = (len(self.offsets), self.add, tuple(self.root), tuple(self.moved), groups)
        return self._key

    def arrays(self, data: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """`(root_position (n, 3), rotations (n, bones, 4), translations (n, bones, 3) or
        None)` of the rows `data (n, channels)`."""
        n, offsets = data.shape[0], self.offsets
        root = np.repeat(offsets[:1], n, axis=0)
        for axis, col in self.root:
            if self.add:
                root[:, axis] += data[:, col]
            else:
                root[:, axis] = data[:, col]
        translations = None
        if self.moved:
            translations = np.repeat(offsets[None], n, axis=0)
            for bone, axis, col in self.moved:
                translations[:, bone, axis] = data[:, col]
        rotations = np.zeros((n, len(offsets), 4))
        rotations[..., 0] = 1.0
        for axes, bones, cols in self.groups:
            step = max(16, EULER_BLOCK // len(bones))
            for a in range(0, n, step):
                angles = data[a : a + step, cols]
                rotations[a : a + step, bones] = _npquat.from_euler(angles, axes)
        return root, rotations, translations
