"""glTF animation keys: the channels of an animation validated (`animation_channels`), their
key times and values read whole or, from a mapped file, a range of keys at a time
(`KeyTimes`, `KeyValues`), and their sampling at frame times (`sample`, `sample_range`)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from .. import _npquat
from ._gltf_container import GltfFile

_TIMES_ERROR = "key times must be non-negative and strictly increasing"


def animation_channels(f: GltfFile, a: int, lazy: bool = False):
    """Animation `a`'s node channels, validated: `(node, path, interpolation, key times, values)`
    with rotations as wxyz; morph-weight channels and channels without a node are skipped.
    With `lazy` (a mapped file), times and values are `KeyTimes` and `KeyValues`,
    checked but not kept."""
    anim = f.doc["animations"][a]
    af = f"animations[{a}]"
    samplers = f.require(anim, "samplers", list, f"{af}.samplers")
    out, opened = [], {}
    for c, ch in enumerate(f.require(anim, "channels", list, f"{af}.channels")):
        cf = f"{af}.channels[{c}]"
        s = f.require(ch, "sampler", int, f"{cf}.sampler")
        if not 0 <= s < len(samplers):
            raise f.error(f"sampler {s} out of range for {len(samplers)} samplers", f"{cf}.sampler")
        target = f.require(ch, "target", dict, f"{cf}.target")
        path = f.require(target, "path", str, f"{cf}.target.path")
        if path not in ("translation", "rotation", "scale", "weights"):
            raise f.error(f"unknown target path {path!r}", f"{cf}.target.path")
        if "node" not in target or path == "weights":
            continue
        node = f.index(target, "node", "nodes", f"{cf}.target")
        smp = samplers[s]
        sf = f"{af}.samplers[{s}]"
        interp = smp.get("interpolation", "LINEAR")
        if interp not in ("LINEAR", "STEP", "CUBICSPLINE"):
            raise f.error(f"unknown interpolation {interp!r}", f"{sf}.interpolation")
        t_in = f.require(smp, "input", int, f"{sf}.input")
        if lazy:
            if t_in not in opened:  # a time accessor channels share is checked once
                opened[t_in] = KeyTimes(f, t_in, f"{sf}.input")
            times = opened[t_in]
        else:
            times = f.accessor(t_in, f"{sf}.input")
            if times.shape[1] != 1:
                raise f.error("input accessor must be SCALAR", f"{sf}.input")
            times = times[:, 0]
            if np.any(np.diff(times) <= 0) or times[0] < 0:
                raise f.error(_TIMES_ERROR, f"{sf}.input")
        output = f.require(smp, "output", int, f"{sf}.output")
        if lazy:
            values = KeyValues(f, output, f"{sf}.output", path == "rotation")
        else:
            values = f.accessor(output, f"{sf}.output")
        width = 4 if path == "rotation" else 3
        need = len(times) * (3 if interp == "CUBICSPLINE" else 1)
        if values.shape != (need, width):
            raise f.error(
                f"output has shape {values.shape}, expected ({need}, {width}) for {len(times)} "
                f"{interp} keys of {path}",
                f"{sf}.output",
            )
        if path == "rotation" and not lazy:
            values = np.concatenate([values[:, 3:], values[:, :3]], axis=1)
        out.append((node, path, interp, times, values))
    return out


class KeyTimes:
    """A sampler's input accessor (its key times) read a range of keys at a time from a
    mapped file (`f.rows`), checked as `animation_channels` checks times read whole, in its
    order (a non-finite time anywhere, then the accessor's type, then the order), `CHECK`
    keys at a time. It keeps one time in `STRIDE`, so finding where frames fall among the keys
    (`searchsorted`) reads one stride of keys, not all of them: a long take's memory holds
    neither its key times nor its values."""

    CHECK = 1 << 16  # keys checked at a time when the channel is opened
    STRIDE = 1 << 10  # keys a kept time stands for

    def __init__(self, f: GltfFile, index: int, field: str):
        self.f, self.index, self.field = f, index, field
        self.n, ordered, last, marks = f.count(index, field), True, None, []
        scalar = f.components(index, field) == 1
        for k, t in enumerate(self.chunks()):  # a non-finite time raises as it is read
            lo = k * self.CHECK
            if scalar and ordered:
                head = t[0] < 0 if last is None else t[0] <= last
                ordered = not (head or np.any(np.diff(t) <= 0))
            marks.append(t[-lo % self.STRIDE :: self.STRIDE])  # keys 0, STRIDE, 2 STRIDE...
            last = t[-1]
        if not scalar:
            raise f.error("input accessor must be SCALAR", field)
        if not ordered:
            raise f.error(_TIMES_ERROR, field)
        self.last, self.marks = float(last), np.concatenate(marks)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, k):
        """Times `k` (a slice of step 1) read from the file, or the time of key `k`."""
        if isinstance(k, slice):
            lo, hi, step = k.indices(self.n)
            if step != 1:
                raise ValueError("key times are read in ranges of step 1")
            return self.rows(lo, max(lo, hi))
        k = range(self.n)[k]
        return self.last if k == self.n - 1 else float(self.rows(k, k + 1)[0])

    def rows(self, lo: int, hi: int) -> np.ndarray:
        return self.f.rows(self.index, self.field, lo, hi)[:, 0]

    def chunks(self) -> Iterator[np.ndarray]:
        """Every key time, `CHECK` at a time."""
        for lo in range(0, self.n, self.CHECK):
            yield self.rows(lo, min(lo + self.CHECK, self.n))

    def searchsorted(self, x, side: str = "left") -> np.ndarray:
        """`np.searchsorted` over every key time, from the kept times and one stride of keys
        per value of `x`."""
        x = np.atleast_1d(np.asarray(x, np.float64))
        block = np.searchsorted(self.marks, x, side) - 1  # the stride each value falls in
        out = np.zeros(x.shape, np.int64)
        for i in np.flatnonzero(block >= 0):
            lo = int(block[i]) * self.STRIDE
            keys = self.rows(lo, min(lo + self.STRIDE, self.n))
            out[i] = lo + np.searchsorted(keys, x[i], side)
        return out


def key_chunks(times) -> Iterator[np.ndarray]:
    """A channel's key times (an array or `KeyTimes`) a range at a time."""
    if isinstance(times, np.ndarray):
        yield times
    else:
        yield from times.chunks()


class KeyValues:
    """A sampler's output accessor read a range of keys at a time from a mapped file
    (`f.rows`), rotations reordered to wxyz: what `sample_range` reads of a long animation."""

    CHECK = 1 << 16  # rows checked at a time when the channel is opened

    def __init__(self, f: GltfFile, index: int, field: str, rotation: bool):
        self.f, self.index, self.field, self.rotation = f, index, field, rotation
        self.shape = (f.count(index, field), f.components(index, field))
        for lo in range(0, self.shape[0], self.CHECK):  # every value checked, as when read
            f.rows(index, field, lo, min(lo + self.CHECK, self.shape[0]))

    def __len__(self) -> int:
        return self.shape[0]

    def rows(self, lo: int, hi: int) -> np.ndarray:
        v = self.f.rows(self.index, self.field, lo, hi)
        return np.concatenate([v[:, 3:], v[:, :3]], axis=1) if self.rotation else v


def sample(times, values, interp, frame_times, is_rotation):
    """Values of one sampler at `frame_times` (clamped outside the keys)."""
    n = len(times)
    if interp == "CUBICSPLINE":
        a, v, b = values[0::3], values[1::3], values[2::3]
    else:
        v = values
    if n == 1:
        out = np.repeat(v[:1], len(frame_times), axis=0)
        return _npquat.normalize(out) if is_rotation else out
    k = np.clip(np.searchsorted(times, frame_times, side="right") - 1, 0, n - 2)
    t0, t1 = times[k], times[k + 1]
    dt = np.where(t1 > t0, t1 - t0, 1.0)
    u = np.clip((frame_times - t0) / dt, 0.0, 1.0)
    before, after = frame_times <= times[0], frame_times >= times[-1]
    if interp == "STEP":
        out = np.where(u[:, None] >= 1.0, v[k + 1], v[k])
    elif interp == "CUBICSPLINE":
        u2, u3 = u * u, u * u * u
        h00 = (2 * u3 - 3 * u2 + 1)[:, None]
        h10 = (u3 - 2 * u2 + u)[:, None]
        h01 = (-2 * u3 + 3 * u2)[:, None]
        h11 = (u3 - u2)[:, None]
        out = h00 * v[k] + h10 * dt[:, None] * b[k] + h01 * v[k + 1] + h11 * dt[:, None] * a[k + 1]
    elif is_rotation:
        out = _npquat.slerp(v[k], v[k + 1], u)
    else:
        out = v[k] + u[:, None] * (v[k + 1] - v[k])
    out = np.where(before[:, None], v[0], out)
    out = np.where(after[:, None], v[-1], out)
    return _npquat.normalize(out) if is_rotation else out


def sample_range(times, values, interp, frame_times, is_rotation):
    """`sample` at `frame_times`, reading of `times` and `values` (arrays, or `KeyTimes` and
    `KeyValues`) only the keys those frames fall between, with a key more on either side, so
    that every frame meets the keys and clamps it meets among all the keys."""
    if isinstance(values, np.ndarray):
        return sample(times, values, interp, frame_times, is_rotation)
    n = len(times)
    if len(frame_times):
        ends = frame_times[[0, -1]]
        k = (
            np.searchsorted(times, ends, "right")
            if isinstance(times, np.ndarray)
            else times.searchsorted(ends, "right")
        ) - 1
        lo, hi = max(0, int(k[0]) - 1), min(n, int(k[1]) + 3)
    else:
        lo, hi = 0, min(n, 2)
    per = 3 if interp == "CUBICSPLINE" else 1
    return sample(times[lo:hi], values.rows(per * lo, per * hi), interp, frame_times, is_rotation)
