"""Shared helpers for the file readers and writers: FormatError, a bounds-checked reader and
its writing mirror. Quaternion math comes from `jaxik._npquat`, atomic writes from
`jaxik._atomic`.
"""

from __future__ import annotations

import os
import struct

import numpy as np

__all__ = ["FormatError", "Reader", "Writer", "OpenFile"]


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


class OpenFile:
    """A file opened for positioned reads (`pread(n, offset)`) by the chunked readers, kept
    open while any reader of it lives (the file read stays the one opened if another
    replaces it, as atomic writers do) and closed with the last one."""

    def __init__(self, path):
        self.path = path
        self._f = open(path, "rb")  # closed by __del__, or by close()

    def fileno(self) -> int:
        return self._f.fileno()

    def size(self) -> int:
        return os.fstat(self._f.fileno()).st_size

    def pread(self, n: int, offset: int) -> bytes:
        return os.pread(self._f.fileno(), n, offset)

    def close(self) -> None:
        self._f.close()

    def __del__(self):
        f = getattr(self, "_f", None)
        if f is not None:
            f.close()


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

    def view(self, dtype, shape: tuple[int, ...], field: str) -> np.ndarray:
        """A little-endian array of `shape` read in place: a view of the buffer (of a memory
        map, the file's pages), read-only."""
        dt = np.dtype(dtype).newbyteorder("<")
        count = int(np.prod(shape, dtype=np.int64))
        nbytes = count * dt.itemsize
        self.need(nbytes, field)
        out = np.frombuffer(self.data, dtype=dt, count=count, offset=self.pos).reshape(shape)
        self.pos += nbytes
        return out

    def array(self, dtype, shape: tuple[int, ...], field: str) -> np.ndarray:
        """A little-endian array of `shape`, copied out of the buffer."""
        out = self.view(dtype, shape, field)
        return out.astype(out.dtype.newbyteorder("="), copy=True)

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
