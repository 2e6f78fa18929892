"""A clip's targets for `batch ik`, prepared a chunk of frames at a time: the matched joints'
positions in float64, which of them are present, the scale, and each gap of a joint filled
in for the closed-form start. Every pass reads and writes `CHUNK` frames at a time, and the
per-frame arrays are scratch arrays (`_scratch.empty`), so a long take's preparation holds
a chunk in memory, not the take.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._scratch import empty, nanmedian, spans

__all__ = ["Targets", "prepare", "fill_gaps", "size_of"]


def size_of(skeleton) -> float:
    """The rest pose's largest extent: a length scale that does not depend on which way the
    rest pose lies."""
    return float(np.ptp(skeleton.rest_world_positions(), axis=0).max()) or 1.0


@dataclasses.dataclass
class Targets:
    """`targets (frames, k, 3)` float64 of the matched `bones` (scaled, gaps filled where a
    joint was seen at other frames), `valid (frames, k)` where the input has them, `seen (k)`
    joints present at some frame, the `scale` applied and the `mismatch` of segment lengths
    (as `IKResult` says)."""

    targets: np.ndarray
    valid: np.ndarray
    seen: np.ndarray
    scale: float
    mismatch: float

    def moves(self, k: int, tol: float) -> bool:
        """Whether column `k`'s target moves by more than `tol` over the frames it is seen."""
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for s, e in spans(len(self.targets)):
            ok = self.valid[s:e, k]
            if ok.any():
                x = self.targets[s:e, k][ok]
                lo, hi = np.minimum(lo, x.min(0)), np.maximum(hi, x.max(0))
        return bool(np.isfinite(lo).all() and (hi - lo).max() > tol)

    def subset(self, keep: list[int]) -> Targets:
        """The targets of columns `keep` only."""
        return Targets(
            self.targets[:, keep], self.valid[:, keep], self.seen[keep], self.scale, self.mismatch
        )


def _segments(skeleton, bones: list[int]) -> list[tuple[int, int]]:
    """Pairs (matched bone, its nearest matched ancestor)."""
    chosen = set(bones)
    out = []
    for b in bones:
        for a in skeleton.ancestors(b):
            if a in chosen:
                out.append((a, b))
                break
    return out


def _lengths(skeleton, t: np.ndarray, bones, pairs, scratch) -> tuple[np.ndarray, np.ndarray]:
    """Per segment, its rest length and its median length in `t (frames, k, 3)` of `bones`
    (the bone of each column), NaN where it is never present."""
    rest = skeleton.rest_world_positions()
    column = {b: k for k, b in enumerate(bones)}
    r = np.asarray([np.linalg.norm(rest[b] - rest[a]) for a, b in pairs])
    m = np.full(len(pairs), np.nan)
    d = empty((len(t),), np.float64, scratch)
    with np.errstate(all="ignore"):
        for k, (a, b) in enumerate(pairs):  # a segment at a time
            for s, e in spans(len(t)):
                d[s:e] = np.linalg.norm(t[s:e, column[b]] - t[s:e, column[a]], axis=-1)
            m[k] = nanmedian(d)
    return r, m


def prepare(skeleton, positions, columns, bones, scale, source, scratch=None) -> Targets:
    """The targets of `bones` from `positions[:, columns]` (any float array, a memory map
    too), multiplied by `scale` (`"auto"`: the median ratio of rest to trajectory segment
    lengths), gaps filled (`fill_gaps`).

    **Raises:** `ValueError` (naming `source`) when no matched joint is present, or `"auto"`
    has no segment to measure."""
    n, k = len(positions), len(columns)
    t = empty((n, k, 3), np.float64, scratch)
    valid = empty((n, k), bool, scratch)
    seen = np.zeros(k, bool)
    for s, e in spans(n):
        # float64 whatever the input's precision (float32 from `fk_frames`), as the fit's
        # numpy stages compute
        t[s:e] = positions[s:e, columns]
        valid[s:e] = np.isfinite(t[s:e]).all(-1)
        seen |= valid[s:e].any(0)
    if not seen.any():
        raise ValueError(f"{source}: no matched joint has a finite position at any frame")
    rest_len, traj_len = _lengths(skeleton, t, bones, _segments(skeleton, bones), scratch)
    size = size_of(skeleton)
    use = (rest_len > 1e-6 * size) & np.isfinite(traj_len) & (traj_len > 0)
    if scale == "auto":
        if not use.any():
            raise ValueError(
                f"{source}: scale 'auto' needs two matched joints on one branch of the "
                "skeleton at some distance; give the scale"
            )
        factor = float(np.median(rest_len[use] / traj_len[use]))
    else:
        factor = float(scale)
        if not (math.isfinite(factor) and factor > 0):
            raise ValueError(f"scale must be a positive number or 'auto', got {scale!r}")
    mismatch = (
        float(np.max(np.abs(factor * traj_len[use] / rest_len[use] - 1.0))) if use.any() else 0.0
    )
    # a segment the rig has of no length (an End Site on its parent) that the trajectories
    # give one: as far apart as lengths can be, `|rig - trajectory| / max(rig, trajectory)`
    with np.errstate(invalid="ignore"):
        none = (rest_len <= 1e-6 * size) & (factor * traj_len > 1e-6 * size)
    if none.any():
        mismatch = max(mismatch, 1.0)
    for s, e in spans(n):
        t[s:e] *= factor
    fill_gaps(skeleton, bones, t, valid, seen)
    return Targets(t, valid, seen, factor, mismatch)


def fill_gaps(skeleton, bones, t: np.ndarray, valid: np.ndarray, seen=None) -> np.ndarray:
    """Targets `t (frames, k, 3)` of `bones` (the bone of each column) with each gap of a bone
    seen at other frames filled in, in place: its offset from its nearest matched ancestor
    interpolated linearly over time (held at the ends), as `np.interp` does, two passes a
    chunk at a time per bone. Parents come first, so an ancestor's own gaps are already
    filled."""
    if seen is None:
        seen = np.zeros(len(bones), bool)
        for s, e in spans(len(t)):
            seen |= valid[s:e].any(0)
    column = {b: k for k, b in enumerate(bones)}
    for k in sorted(range(len(bones)), key=lambda k: bones[k]):
        if seen[k]:
            b = bones[k]
            a = next(
                (column[a] for a in skeleton.ancestors(b) if a in column and seen[column[a]]),
                None,
            )
            _fill_column(t, valid, k, a)
    return t


def _fill_column(t, valid, k: int, a: int | None) -> None:
    n = len(t)

    def chunk(s, e):
        base = 0.0 if a is None else t[s:e, a]
        rel = t[s:e, k] - base
        ok = valid[s:e, k] & (True if a is None else np.isfinite(t[s:e, a]).all(-1))
        return base, rel, ok

    # forward: the last frame with an offset before each chunk (and whether any gap is)
    before, last, gaps = [], (-1, None), False
    for s, e in spans(n):
        before.append(last)
        _, rel, ok = chunk(s, e)
        gaps |= not valid[s:e, k].all()
        if ok.any():
            i = int(np.flatnonzero(ok)[-1])
            last = (s + i, rel[i].copy())
    if not gaps or last[0] < 0:
        return
    # backward: the next frame with an offset after each frame, then each gap interpolated
    nxt: tuple[int, np.ndarray | None] = (n, None)
    for (s, e), (p0, pv0) in zip(reversed(list(spans(n))), reversed(before), strict=True):
        base, rel, ok = chunk(s, e)
        frames = np.arange(s, e)
        gap = ~valid[s:e, k]
        prev = np.maximum.accumulate(np.where(ok, frames, -1))
        after = np.minimum.accumulate(np.where(ok, frames, n)[::-1])[::-1]
        if gap.any():
            g = np.flatnonzero(gap)
            p, q = prev[g], after[g]
            pv = _at(rel, p - s, p >= s, pv0, len(g))
            p = np.where(p >= s, p, p0)
            qv = _at(rel, q - s, q < e, nxt[1], len(g))
            q = np.where(q < e, q, nxt[0])
            x = frames[g].astype(np.float64)[:, None]
            xp, xq = p.astype(np.float64)[:, None], q.astype(np.float64)[:, None]
            with np.errstate(all="ignore"):
                slope = (qv - pv) / (xq - xp)
                out = slope * (x - xp) + pv
                redo = np.isnan(out)  # np.interp tries the other end, then a flat segment
                out = np.where(redo, slope * (x - xq) + qv, out)
                out = np.where(np.isnan(out) & redo & (pv == qv), pv, out)
            out = np.where((p < 0)[:, None], qv, out)  # held at the ends
            out = np.where((q >= n)[:, None], pv, out)
            t[s + g, k] = out + (base if a is None else base[g])
        if ok.any():
            i = int(np.flatnonzero(ok)[0])
            nxt = (s + i, rel[i].copy())


def _at(rel, index, inside, outside, m: int) -> np.ndarray:
    """`rel[index]` where `inside`, else the carried `outside` value (zeros when none)."""
    got = rel[np.clip(index, 0, len(rel) - 1)]
    fill = np.zeros(3) if outside is None else outside
    return np.where(inside[:, None], got, np.broadcast_to(fill, (m, 3)))
