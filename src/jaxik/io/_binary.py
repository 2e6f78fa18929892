"""Shared helpers for the binary readers and writers: FormatError, a bounds-checked reader,
atomic writes, and the few numpy quaternion/matrix helpers the readers need (io never traces).
"""

from __future__ import annotations

import os
import struct
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["FormatError", "Reader", "Writer", "atomic_write"]


class FormatError(ValueError):
    """A file that does not follow its format, naming the file, the field and the byte offset.

    **Arguments:** `message` what is wrong; `path` the file; `field` the field's name in the
    format's spec (e.g. `bones[3].parent`); `offset` the byte offset of the field, or `None`
    where the format is text (then `line` may be given).
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | os.PathLike | None = None,
        field: str | None = None,
        offset: int | None = None,
        line: int | None = None,
    ):
        self.path = None if path is None else str(path)
        self.field = field
        self.offset = offset
        self.line = line
        self.reason = message
        where = []
        if field is not None:
            where.append(f"field {field}")
        if offset is not None:
            where.append(f"byte offset {offset}")
        if line is not None:
            where.append(f"line {line}")
        text = message if not where else f"{', '.join(where)}: {message}"
        super().__init__(text if self.path is None else f"{self.path}: {text}")


def atomic_write(path: str | os.PathLike, data: bytes, what: str = "file") -> Path:
    """Write `data` to `path` atomically: a temporary file in the same folder, then `os.replace`.

    A crash or an exception leaves either the old file or the new one, never half of one. The
    new file keeps an existing file's permissions (or gets the umask's defaults), and an
    `OSError` names `path`, not the temporary file: "cannot save <what>: ...".
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode & 0o777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    folder = path.parent if str(path.parent) else Path(".")
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        raise OSError(e.errno, f"cannot save {what}: {e.strerror}", os.fspath(path)) from e
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
    return path


class Reader:
    """Little-endian reads from a byte string with bounds checks that raise `FormatError`."""

    def __init__(self, data: bytes, path: str | os.PathLike | None = None):
        self.data = memoryview(data)
        self.path = path
        self.pos = 0

    @property
    def remaining(self) -> int:
        return len(self.data) - self.pos

    def error(self, field: str, message: str, offset: int | None = None) -> FormatError:
        return FormatError(
            message, path=self.path, field=field, offset=self.pos if offset is None else offset
        )

    def need(self, nbytes: int, field: str) -> None:
        if nbytes < 0 or nbytes > self.remaining:
            raise self.error(
                field,
                f"needs {nbytes} bytes but only {self.remaining} remain in a file of "
                f"{len(self.data)} bytes (truncated, or a count that does not fit the file)",
            )

    def scalar(self, fmt: str, field: str):
        size = struct.calcsize("<" + fmt)
        self.need(size, field)
        (value,) = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return value

    def u8(self, field: str) -> int:
        return self.scalar("B", field)

    def u16(self, field: str) -> int:
        return self.scalar("H", field)

    def u32(self, field: str) -> int:
        return self.scalar("I", field)

    def i32(self, field: str) -> int:
        return self.scalar("i", field)

    def f64(self, field: str) -> float:
        return self.scalar("d", field)

    def bytes(self, n: int, field: str) -> bytes:
        self.need(n, field)
        out = bytes(self.data[self.pos : self.pos + n])
        self.pos += n
        return out

    def array(self, dtype, shape: tuple[int, ...], field: str) -> np.ndarray:
        """A little-endian array of `shape`, copied out of the buffer."""
        dt = np.dtype(dtype).newbyteorder("<")
        count = int(np.prod(shape, dtype=np.int64))
        nbytes = count * dt.itemsize
        self.need(nbytes, field)
        out = np.frombuffer(self.data, dtype=dt, count=count, offset=self.pos).reshape(shape)
        self.pos += nbytes
        return out.astype(dt.newbyteorder("="), copy=True)

    def string(self, field: str, max_len: int = 65535) -> str:
        """A UTF-8 string stored as a u16 byte length and the bytes (no terminator)."""
        start = self.pos
        n = self.u16(f"{field}.length")
        if n > max_len:
            raise self.error(field, f"string length {n} exceeds the limit {max_len}", start)
        raw = self.bytes(n, field)
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise self.error(field, f"not valid UTF-8 ({e.reason})", start + 2) from None

    def magic(self, expected: bytes, field: str = "magic") -> None:
        got = self.bytes(len(expected), field) if self.remaining >= len(expected) else None
        if got != expected:
            shown = bytes(self.data[: len(expected)]) if got is None else got
            raise FormatError(
                f"bad magic {shown!r}, expected {expected!r} (not this kind of file)",
                path=self.path,
                field=field,
                offset=0,
            )

    def version(self, known: int, field: str = "header.version") -> int:
        """A u32 format version that must be `known`."""
        at = self.pos
        version = self.u32(field)
        if version != known:
            raise self.error(field, f"unknown version {version} (this reader knows {known})", at)
        return version

    def scalar_dtype(self, field: str = "header.scalar_size") -> type:
        """A u8 scalar size, 4 or 8: the file's float type."""
        at = self.pos
        size = self.u8(field)
        if size not in (4, 8):
            raise self.error(field, f"scalar size {size} is not 4 or 8", at)
        return np.float32 if size == 4 else np.float64

    def finite(self, arr: np.ndarray, field: str, offset: int) -> None:
        if not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr))[0]
            raise self.error(
                field, f"non-finite value at index {tuple(int(i) for i in bad)}", offset
            )


class Writer:
    """Little-endian writes into a growing byte buffer (the mirror of `Reader`)."""

    def __init__(self):
        self.parts: list[bytes] = []

    def scalar(self, fmt: str, value) -> None:
        self.parts.append(struct.pack("<" + fmt, value))

    def u8(self, v: int) -> None:
        self.scalar("B", v)

    def u16(self, v: int) -> None:
        self.scalar("H", v)

    def u32(self, v: int) -> None:
        self.scalar("I", v)

    def i32(self, v: int) -> None:
        self.scalar("i", v)

    def f64(self, v: float) -> None:
        self.scalar("d", v)

    def raw(self, b: bytes) -> None:
        self.parts.append(bytes(b))

    def array(self, arr: np.ndarray, dtype) -> None:
        self.parts.append(
            np.ascontiguousarray(arr, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()
        )

    def string(self, s: str) -> None:
        raw = s.encode("utf-8")
        if len(raw) > 65535:
            raise ValueError(f"string of {len(raw)} bytes is too long to store (limit 65535)")
        self.u16(len(raw))
        self.parts.append(raw)

    def getvalue(self) -> bytes:
        return b"".join(self.parts)


# numpy quaternion helpers (wxyz), float64; io never imports jax


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices `(..., 3, 3)` of unit quaternions `(..., 4)` (wxyz)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (w >= 0) of rotation matrices `(..., 3, 3)` (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = np.stack(
        [
            np.stack(
                [
                    1 + tr,
                    m[..., 2, 1] - m[..., 1, 2],
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] - m[..., 0, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    m[..., 2, 1] - m[..., 1, 2],
                    1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                ],
                -1,
            ),
            np.stack(
                [
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                    m[..., 1, 2] + m[..., 2, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
                ],
                -1,
            ),
        ],
        -2,
    )
    pivots = np.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product `a b` of wxyz quaternions."""
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    w = aw * bw - np.sum(av * bv, -1, keepdims=True)
    v = aw * bv + bw * av + np.cross(av, bv)
    return np.concatenate([w, v], -1)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    ident = np.zeros_like(q)
    ident[..., 0] = 1.0
    return np.where(n > 1e-12, q / np.where(n > 1e-12, n, 1.0), ident)


def quat_slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-arc slerp of wxyz quaternions, `t` broadcasting over the leading axes."""
    t = np.asarray(t, dtype=np.float64)[..., None]
    d = np.sum(a * b, -1, keepdims=True)
    b = np.where(d < 0, -b, b)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    close = s < 1e-9
    safe = np.where(close, 1.0, s)
    wa = np.where(close, 1 - t, np.sin((1 - t) * theta) / safe)
    wb = np.where(close, t, np.sin(t * theta) / safe)
    return quat_normalize(wa * a + wb * b)
