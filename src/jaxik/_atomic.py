"""Atomic file writes: every file jaxik saves (formats, layers, pictures, reports) goes
through `atomic_write` (bytes in hand) or `atomic_file` (an output written as it is computed),
so a failed save never leaves half a file or loses the old one."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

__all__ = ["atomic_write", "atomic_file"]


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, what: str = "file") -> Iterator[BinaryIO]:
    """A new binary file (open for writing and reading back) that replaces `path` once the
    block ends without an exception: a temporary file in the same folder, then `os.replace`.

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

    def failed(e: OSError) -> OSError:
        return OSError(e.errno, f"cannot save {what}: {e.strerror}", os.fspath(path))

    tmp = None
    try:
        try:
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
        except OSError as e:
            raise failed(e) from e
        with os.fdopen(fd, "w+b") as f:
            yield f
            try:
                f.flush()
                os.fsync(f.fileno())
            except OSError as e:
                raise failed(e) from e
        try:
            os.chmod(tmp, mode)
            os.replace(tmp, path)
        except OSError as e:
            raise failed(e) from e
        tmp = None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def atomic_write(path: str | os.PathLike, data: bytes, what: str = "file") -> Path:
    """Write `data` to `path` atomically (see `atomic_file`)."""
    path = Path(path)
    with atomic_file(path, what) as f:
        try:
            f.write(data)
        except OSError as e:
            raise OSError(e.errno, f"cannot save {what}: {e.strerror}", os.fspath(path)) from e
    return path
