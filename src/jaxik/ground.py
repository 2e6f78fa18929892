"""Which way is up, where the floor is and how tall the character stands, from the motion.

A rest pose says little about which way is up: LAFAN1 and Rokoko exports rest folded or lying
along the floor, CMU rests in a T-pose. Over the frames of a clip the answer is plain: the
world axis along which the head stays above the feet. `estimate_up` decides it from the
motion when there is one, falls back to the rest pose only for a bare skeleton, and uses
BVH's convention (Y up) when the evidence is weak; the caller can always override it.

Height is the standing extent along that axis: a high percentile (the 95th) of the per-frame
extent of all bones (End Sites included, so the top of the head counts), so a clip that
crouches or lies down for a while still reports the standing height. The floor is a low
percentile of the per-frame lowest bone.

Everything here reads world positions only, so rotating a skeleton's rest offsets and
compensating in the motion (the same animation) gives the same answer.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._concrete import require_concrete
from .fk import clip_fk
from .pose import Motion, Pose
from .rootframe import moving_root
from .skeleton import Skeleton, rig_key

__all__ = ["Up", "estimate_up", "parse_axis"]

AXES = "XYZ"
# Most frames sampled for the evidence: enough for percentiles, cheap on an hour-long take.
_MAX_FRAMES = 2000
# The head-above-feet direction must lie within 60 degrees of an axis in the median frame.
_MIN_ALIGNMENT = 0.5
# where the floor decides against the head: the head still above the feet along the floor's
# axis (within about 80 degrees), over at least a step of motion (half a second)
_FLOOR_ALIGNMENT = 0.2
_FLOOR_SECONDS = 0.5
# The legs (hip to foot) point down within about 37 degrees of an axis in the median frame:
# a biped's and a quadruped's alike, whether it walks in place or travels.
_LEG_ALIGNMENT = 0.8


@dataclasses.dataclass(frozen=True)
class Up:
    """The up axis, standing height and floor level of a character in a clip.

    **Fields:**
    - `axis`: 0, 1 or 2 for X, Y or Z up.
    - `height`: standing extent along `axis`, in the file's units (positive).
    - `floor`: the floor level along `axis` (a low percentile of the per-frame lowest bone).
    - `source`: how `axis` was decided: `"given"`, `"from the motion"`, `"from the rest pose"`
      or `"BVH default, weak evidence"`.
    - `alignment`: for `"from the motion"`, the median cosine between the feet-to-head
      direction and the axis (1 for a character that always stands straight).
    """

    axis: int
    height: float
    floor: float
    source: str
    alignment: float = float("nan")

    @property
    def name(self) -> str:
        return AXES[self.axis]

    def describe(self) -> str:
        """`"Y (from the motion)"`: for printing."""
        return f"{self.name} ({self.source})"


def parse_axis(value) -> int:
    """`"X"`/`"Y"`/`"Z"` (any case) or 0/1/2 -> 0, 1 or 2; ValueError naming the value."""
    if isinstance(value, str) and value.strip().upper() in ("X", "Y", "Z"):
        return AXES.index(value.strip().upper())
    if isinstance(value, int | np.integer) and not isinstance(value, bool) and 0 <= value <= 2:
        return int(value)
    raise ValueError(f"up axis must be X, Y or Z (or 0, 1, 2), got {value!r}")


def _positions(skeleton: Skeleton, motion: Motion, given: np.ndarray | None) -> np.ndarray:
    n = motion.num_frames
    idx = np.unique(np.linspace(0, n - 1, min(n, _MAX_FRAMES)).round().astype(int))
    if given is not None:
        given = np.asarray(given)
        if given.shape != (n, skeleton.num_bones, 3):
            raise ValueError(
                f"positions have shape {given.shape}, the motion needs "
                f"({n}, {skeleton.num_bones}, 3)"
            )
        return given[idx].astype(np.float64)
    # gathered on the host (an eager gather is a few programs per clip length) and run by a
    # kept program (a new `jax.jit(fk)` traces FK again in every process)
    p = motion.pose
    rows = [_rows(x, idx) for x in (p.root_position, p.rotations, p.translations)]
    return np.asarray(clip_fk(skeleton, Pose(*rows), rotations=False)[1], np.float64)


def _rows(x, idx: np.ndarray) -> np.ndarray | None:
    """Rows `idx` of `x` on the host: an array in memory is read as it is, anything else (a
    streamed clip's columns) is indexed first, so only those rows are ever read."""
    import jax

    if x is None:
        return None
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x)[idx]
    return np.asarray(x[idx])


# `_feet_and_head` per rig (its names, parents and rest pose): a library's clips of one rig
# each load their own `Skeleton`, and guessing the limbs costs more than the rest of the
# estimate on a short clip
_RIGS: dict = {}


def _feet_and_head(skeleton: Skeleton) -> tuple[list[int], int, list[int]] | None:
    """Foot bones (leg ends), the head (the bone farthest from the root outside the limbs) and
    the legs' top joints (hips), foot for foot."""
    key = rig_key(skeleton)
    if key not in _RIGS:
        if len(_RIGS) >= 64:
            _RIGS.pop(next(iter(_RIGS)))
        _RIGS[key] = _find_feet_and_head(skeleton)
    return _RIGS[key]


def _find_feet_and_head(skeleton: Skeleton) -> tuple[list[int], int, list[int]] | None:
    from .solvers import guess_limbs

    try:
        limbs = guess_limbs(skeleton)
    except ValueError:
        return None
    chains = [leg for leg in (limbs.left_leg, limbs.right_leg) if leg]
    legs = [skeleton.index(leg[-1]) for leg in chains]
    hips = [skeleton.index(leg[0]) for leg in chains]
    if not legs:
        return None
    outside = np.ones(skeleton.num_bones, bool)
    for limb in (limbs.left_leg, limbs.right_leg, limbs.left_arm, limbs.right_arm):
        if limb:
            outside[list(skeleton.subtree(limb[0]))] = False
    outside[0] = False
    off = np.linalg.norm(np.asarray(skeleton.offsets, np.float64), axis=-1)
    reach = np.zeros(skeleton.num_bones)
    for i, p in enumerate(skeleton.parents):
        if p >= 0:
            reach[i] = reach[p] + off[i]
    candidates = np.flatnonzero(outside)
    if not len(candidates):
        return None
    return legs, int(candidates[np.argmax(reach[candidates])]), hips


def _from_limbs(pos: np.ndarray, feet: list[int], top: int | list[int]) -> np.ndarray | None:
    """The median direction from the feet to the head (or to the hips, a list), as cosines
    with the three axes."""
    above = pos[:, top].mean(axis=1) if isinstance(top, list) else pos[:, top]
    v = above - pos[:, feet].mean(axis=1)
    norm = np.linalg.norm(v, axis=-1)
    ok = norm > 1e-9 * max(float(norm.max()), 1e-300)
    if not ok.any():
        return None
    return np.median(v[ok] / norm[ok, None], axis=0)


def _bounds(pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(lowest, highest)` `(frames, 3)` of each frame's bones, per axis. Reduced over a
    bones-first copy: numpy reduces the middle axis of `(frames, bones, 3)` a 3-wide row at a
    time, which on a short clip cost more than the rest of the estimate."""
    by_bone = np.ascontiguousarray(np.moveaxis(pos, 1, 0))
    return by_bone.min(axis=0), by_bone.max(axis=0)


def _from_floor(low: np.ndarray, high: np.ndarray) -> int | None:
    """The axis along which the lowest bone stays at one level while the body has extent,
    from each frame's `_bounds`."""
    extent = np.median(high - low, axis=0)
    spread = np.percentile(low, 90, axis=0) - np.percentile(low, 10, axis=0)
    score = spread / np.maximum(extent, 1e-300)
    order = np.argsort(score)
    best, second = score[order[0]], score[order[1]]
    if extent[order[0]] <= 0 or not (best < 0.25 and best < 0.5 * second):
        return None
    return int(order[0])


def estimate_up(
    skeleton: Skeleton,
    motion: Motion | None = None,
    up_axis: int | str | Up | None = None,
    *,
    positions: np.ndarray | None = None,
) -> Up:
    """Decide the up axis, standing height and floor of `skeleton` performing `motion`.

    **Arguments:**
    - `skeleton`; `motion`: the clip (`None` or no frames: the rest pose is the only evidence).
    - `up_axis`: `"X"`/`"Y"`/`"Z"` or 0/1/2 to override the axis (height and floor still come
      from the motion); an `Up` already decided for this clip is returned as it is, so callers
      that pass it on (`edit`, `detect_contacts`) do not decide again.
    - `positions`: the motion's world positions `(frames, bones, 3)` when already computed
      (no FK is run, so nothing compiles: what a batch over many rigs wants).

    **Returns:** an `Up`.

    The axis is the one along which the head stays above the feet (the median direction from
    the feet to the head, over frames, within 60 degrees of it), unless the floor is clear
    along another: the axis along which the lowest bone keeps one level, where the others'
    spread at least twice as much. The floor outvotes the head over a clip of half a second or
    more where the head is above the feet along it too (within about 80 degrees: a
    quadruped's head leads its feet along the ground). Legs that point down (from the hips to
    the feet, within about 37 degrees of an axis in the median frame) decide before either,
    where the head is above the feet along them too: a quadruped walking in place has a floor
    as level along its length as along its legs. A skeleton without named legs is judged by
    its floor alone. When neither is clear, Y (BVH's convention). Static bones above the
    moving root (`jaxik.moving_root`) are no part of the body and count for nothing.
    """
    if isinstance(up_axis, Up):
        return up_axis
    require_concrete(
        "estimate_up",
        "the up axis, height and floor",
        "decide it outside and pass the Up (as up_axis=) to the functions that take one",
        skeleton,
        motion,
        positions,
    )
    given = None if up_axis is None else parse_axis(up_axis)
    if motion is None or motion.num_frames == 0:
        pos = skeleton.rest_world_positions()[None]
        bounds = None
        axis = skeleton.up_axis() if given is None else given
        source = "given" if given is not None else "from the rest pose"
        alignment = float("nan")
    else:
        pos = _positions(skeleton, motion, positions)
        axis, source, alignment = given, "given", float("nan")
        # static bones above the moving root (an armature at the origin) are no part of the
        # body: they would be its floor, or stretch its height to the origin
        body = list(moving_root(skeleton, motion).bones)
        trimmed = len(body) < skeleton.num_bones
        if trimmed:
            pos = pos[:, body]
        bounds = _bounds(pos)
        if given is None:
            found = _feet_and_head(skeleton)
            if found is not None and trimmed:  # their columns among the body's
                where = np.full(skeleton.num_bones, -1)
                where[body] = np.arange(len(body))
                feet, head, hips = [where[f] for f in found[0]], where[found[1]], where[found[2]]
                ok = min(*feet, *hips, head) >= 0
                found = ([int(f) for f in feet], int(head), [int(h) for h in hips]) if ok else None
            cos = _from_limbs(pos, found[0], found[1]) if found else None
            legs = _from_limbs(pos, found[0], found[2]) if found else None
            floor_axis = _from_floor(*bounds)
            # the floor outvotes the head where the head is still above the feet along it
            # (a quadruped's head leads its feet along the ground, but is higher than them)
            # and the clip is long enough for its floor to mean something (a step)
            floored = (
                cos is not None
                and floor_axis is not None
                and cos[floor_axis] >= _FLOOR_ALIGNMENT
                and len(pos) >= _FLOOR_SECONDS * motion.fps
            )
            # legs that point down decide where the head is above the feet along them too:
            # a quadruped's head leads its feet, and one walking in place has no clearer floor
            # along its legs than along its length
            stood = (
                cos is not None
                and legs is not None
                and legs.max() >= _LEG_ALIGNMENT
                and cos[int(np.argmax(legs))] >= _FLOOR_ALIGNMENT
            )
            if stood:
                pick = int(np.argmax(legs))
                axis, source, alignment = pick, "from the motion", float(cos[pick])
            elif cos is not None and (cos.max() >= _MIN_ALIGNMENT or floored):
                pick = floor_axis if floored else int(np.argmax(cos))
                axis, source, alignment = pick, "from the motion", float(cos[pick])
            elif found is None and floor_axis is not None:
                axis, source = floor_axis, "from the motion"
            else:
                axis, source = 1, "BVH default, weak evidence"
    low, high = bounds if bounds is not None else _bounds(pos)
    extent = high[:, axis] - low[:, axis]
    height = float(np.percentile(extent, 95))
    if not np.isfinite(height) or height <= 0:
        # a flat or single-bone skeleton: its largest extent keeps thresholds meaningful
        height = float(np.ptp(pos.reshape(-1, 3), axis=0).max()) or 1.0
    floor = float(np.percentile(low[:, axis], 5))
    return Up(int(axis), height, floor, source, alignment)
