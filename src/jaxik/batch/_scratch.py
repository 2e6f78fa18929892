"""A long take's per-frame arrays out of memory: scratch files, and the statistics `batch ik`
takes over a whole clip computed a chunk at a time.

An array of more than `LIMIT` bytes is a memory map of an unlinked temporary file (beside
the job's outputs, whose disk has room for them; not `/tmp`, often memory itself), so the
operating system pages it out as the clip is worked through a chunk at a time. Smaller
ones are ordinary arrays.

`nanmedian` and `percentile` give numpy's values (`np.nanmedian`, `np.percentile` of the
finite values) without a copy of the data: up to `CAP` values they are numpy's own; beyond,
the order statistics are selected exactly by radix passes over the floats' bits, then
combined as numpy combines them.
"""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np

__all__ = [
    "LIMIT",
    "CHUNK",
    "ScratchError",
    "empty",
    "temporary",
    "spans",
    "nanmedian",
    "percentile",
    "write_npy_header",
]

LIMIT = 32 << 20  # bytes: a larger array lives in a scratch file
CHUNK = 4096  # frames a pass over a clip takes at a time
CAP = 1 << 20  # values: up to this many, statistics copy them and call numpy
_BITS = 16  # bits of the float's key a radix pass histograms


class ScratchError(OSError):
    """A scratch file that could not be made (no such folder, no room): the message names
    the folder and the size, and the readers prefix the input file."""


def temporary(folder: str | os.PathLike | None, nbytes: int = 0):
    """An unlinked temporary file in `folder` (default: the system's temporary folder) with
    `nbytes` reserved on the disk, so that a full disk is this error now, not a bus error
    when a memory map of the file is written."""
    where = os.fspath(folder) if folder is not None else tempfile.gettempdir()
    f = None
    try:
        f = tempfile.TemporaryFile(dir=folder, prefix=".jaxik-scratch-")
        if nbytes:
            if hasattr(os, "posix_fallocate"):
                os.posix_fallocate(f.fileno(), 0, nbytes)
            else:  # no way to reserve: the file is sized, its blocks found as it is written
                f.truncate(nbytes)
        return f
    except OSError as e:
        if f is not None:
            f.close()
        raise ScratchError(
            f"cannot make a scratch file of {nbytes / 2**20:.0f} MiB in {where}: {e.strerror or e}"
        ) from None


def empty(shape, dtype, folder: str | os.PathLike | None = None) -> np.ndarray:
    """An uninitialised array: in memory up to `LIMIT` bytes, else mapped onto an unlinked
    scratch file in `folder` (`temporary`), freed with the array.

    **Raises:** `ScratchError` when the file cannot be made or its room reserved."""
    dtype = np.dtype(dtype)
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes <= LIMIT or nbytes == 0:
        return np.empty(shape, dtype)
    with temporary(folder, nbytes) as f:
        return np.memmap(f, dtype, "r+", shape=tuple(shape))  # the map keeps the file


def spans(n: int, chunk: int | None = None):
    """`(start, stop)` of consecutive chunks of `chunk` (default `CHUNK`) frames covering
    `range(n)`."""
    chunk = chunk or CHUNK
    for a in range(0, n, chunk):
        yield a, min(a + chunk, n)


def _kept(x: np.ndarray, a: int, b: int, finite: bool) -> np.ndarray:
    v = np.asarray(x[a:b], np.float64).reshape(-1)
    return v[np.isfinite(v)] if finite else v[~np.isnan(v)]


def _keys(v: np.ndarray) -> np.ndarray:
    """Unsigned integers ordered as the floats `v` are (negative floats' bits reversed)."""
    u = v.view(np.uint64)
    return np.where(u >> np.uint64(63), ~u, u | np.uint64(1 << 63))


def _select(x: np.ndarray, ranks, finite: bool) -> list[float]:
    """The values of the given ranks (0-based, ascending) among `x`'s kept values, by passes
    fixing `_BITS` of the key at a time; once few values share the prefix, they are sorted."""
    out = []
    n = len(x)
    for rank in ranks:
        prefix, fixed = np.uint64(0), 0
        while True:
            shift = 64 - fixed - _BITS
            counts = np.zeros(1 << _BITS, np.int64)
            for a, b in spans(n):
                k = _keys(_kept(x, a, b, finite))
                if fixed:
                    k = k[(k >> np.uint64(64 - fixed)) == prefix]
                counts += np.bincount(
                    ((k >> np.uint64(shift)) & np.uint64((1 << _BITS) - 1)).astype(np.int64),
                    minlength=1 << _BITS,
                )
            cum = np.cumsum(counts)
            digit = int(np.searchsorted(cum, rank, side="right"))
            rank -= int(cum[digit - 1]) if digit else 0
            prefix = (prefix << np.uint64(_BITS)) | np.uint64(digit)
            fixed += _BITS
            if counts[digit] <= CAP or fixed == 64:
                break
        found = []
        for a, b in spans(n):
            v = _kept(x, a, b, finite)
            found.append(v[(_keys(v) >> np.uint64(64 - fixed)) == prefix])
        out.append(float(np.sort(np.concatenate(found))[rank]))
    return out


def _count(x: np.ndarray, finite: bool) -> int:
    return sum(len(_kept(x, a, b, finite)) for a, b in spans(len(x)))


def _gathered(x: np.ndarray, finite: bool) -> np.ndarray:
    return np.concatenate([_kept(x, a, b, finite) for a, b in spans(len(x))] or [np.zeros(0)])


def nanmedian(x: np.ndarray) -> float:
    """`np.nanmedian` of all of `x` (NaN when every value is NaN), read a chunk at a time."""
    n = _count(x, False)
    if n <= CAP:
        v = _gathered(x, False)
        return float(np.median(v)) if len(v) else math.nan
    middle = _select(x, sorted({(n - 1) // 2, n // 2}), False)
    return float(np.mean(np.asarray(middle, np.float64)))  # as np.median combines them


def percentile(x: np.ndarray, q: float) -> float:
    """`np.percentile` (linear) of `x`'s finite values, read a chunk at a time; NaN when
    none is finite."""
    n = _count(x, True)
    if n <= CAP:
        v = _gathered(x, True)
        return float(np.percentile(v, q)) if len(v) else math.nan
    virtual = (n - 1) * (np.float64(q) / 100)
    below = min(int(np.floor(virtual)), n - 1)
    lo, hi = (np.float64(v) for v in _select(x, [below, min(below + 1, n - 1)], True))
    gamma = virtual - np.float64(below)
    diff = hi - lo
    return float(hi - diff * (1 - gamma) if gamma >= 0.5 else lo + diff * gamma)


def write_npy_header(member, shape, dtype) -> None:
    """The `.npy` header of a C-ordered array, before its bytes are written as they come."""
    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False}
    np.lib.format.write_array_header_1_0(member, {**header, "shape": tuple(shape)})
