"""Atomic file writes: every file jaxik saves (formats, layers, pictures, reports) goes
through `atomic_write`, so a failed save never leaves half a file or loses the old one."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["atomic_write"]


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
