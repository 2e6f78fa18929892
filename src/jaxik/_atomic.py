"""Atomic file writes: every file jaxik saves (formats, layers, pictures, reports) goes
through `atomic_write` (bytes in hand) or `atomic_file` (an output written as it is computed),
so a failed save never leaves half a file or loses the old one.

Inside `unsynced()` the files are replaced without their own fsync and listed instead, for a
caller that makes a batch of them durable at once (`sync`, off its critical path) before it
records them: an fsync per file is a large part of a short clip's cost in `batch fk`
(benchmarks/RESULTS.md)."""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

__all__ = ["atomic_write", "atomic_file", "unsynced", "sync"]

_LOCAL = threading.local()  # `.written`: the list `unsynced` collects into, on its thread


@contextlib.contextmanager
def unsynced() -> Iterator[list[Path]]:
    """Within the block, `atomic_file` on this thread skips its fsync and appends each path it
    replaced to the list yielded: the files are whole once replaced (a crashed process leaves
    the old file or the new one), but only `sync(paths)` puts them on disk against a crash of
    the machine."""
    outer = getattr(_LOCAL, "written", None)
    _LOCAL.written = written = []
    try:
        yield written
    finally:
        _LOCAL.written = outer
        if outer is not None:
            outer.extend(written)


def sync(paths: Iterable[str | os.PathLike]) -> None:
    """Put files `unsynced` wrote, and the folders holding their names, on disk (fsync each
    once).

    **Raises:** `OSError` naming the file that could not be synced."""
    folders: dict[str, None] = {}
    for path in paths:
        path = os.fspath(path)
        folders[os.path.dirname(path) or "."] = None
        _fsync(path)
    for folder in folders:
        _fsync(folder)


def _fsync(name: str) -> None:
    fd = os.open(name, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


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
                if getattr(_LOCAL, "written", None) is None:
                    os.fsync(f.fileno())
            except OSError as e:
                raise failed(e) from e
        try:
            os.chmod(tmp, mode)
            os.replace(tmp, path)
        except OSError as e:
            raise failed(e) from e
        tmp = None
        written = getattr(_LOCAL, "written", None)
        if written is not None:
            written.append(path)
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
