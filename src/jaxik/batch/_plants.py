"""Foot plants: where `batch cleanup` holds each planted foot and toe (`plant_pins`), and the
figures it is judged by (`foot_skate`, `contact_miss`, `sunk`)."""

from __future__ import annotations

import bisect
import dataclasses

import numpy as np

from ..editing import Pin
from ..editing._constraints import true_runs
from ._legs import merged_runs

__all__ = ["JOIN_NEAR", "foot_skate", "plant_pins", "contact_miss", "sunk"]

# contact runs less than an ease apart join into one plant only where the foot is within this
# many standing heights of where it was (detect_contacts' own height tolerance): a foot that
# lifts for a frame or two is still planted, one that jumps (a cut between takes, a glitch)
# is planted anew
JOIN_NEAR = 0.02


def foot_skate(skeleton, positions: np.ndarray, contacts, up_axis: int) -> np.ndarray:
    """Per contact (a `Pin` naming a bone and its frames), the bone's horizontal path length
    over those frames in `positions (frames, bones, 3)`, in the positions' units."""
    out = np.zeros(len(contacts))
    steps = {}  # per bone: its horizontal step from each frame to the next, computed once
    for k, c in enumerate(contacts):
        bone = skeleton.index(c.bone)
        if bone not in steps:
            p = np.delete(np.asarray(positions[:, bone], np.float64), up_axis, 1)
            steps[bone] = np.linalg.norm(np.diff(p, axis=0), axis=-1)
        a, b = c.frames
        out[k] = steps[bone][a : b - 1].sum()
    return out


def plant_pins(skeleton, positions: np.ndarray, contacts, up, ease: float) -> list[Pin]:
    """`Pin`s that hold each planted foot at one point (see the module's docstring).

    A plant is a run of frames where a foot or one of its toes is in contact (runs less than
    `ease` frames apart joined: a foot that lifts for a frame or two is still planted, and
    two points held that close together could not both be met; not where the foot has moved
    more than `JOIN_NEAR` standing heights between them, as at a cut between takes). Each of
    the foot and its toes that touches the ground in the plant is pinned over the whole
    plant: the foot at the mean of its positions there with the up component at its ground
    level (its 2nd-percentile height in the clip, the level `detect_contacts` measures from),
    a toe at its own ground level, the foot bone's length from the foot's point towards where
    the toe lies from it over the plant (`_toe_point`), so the two can hold at once and
    neither goes below the floor it stands on. (Pinned over their own frames instead, one bone
    would ease back to its original path while the other is still held, and the two targets
    would pull the foot apart.) A toe without a planted foot (on tiptoe) is held at its own
    mean position, likewise lowered to its ground level; a foot whose toe stays up is held
    alone.
    """
    n = positions.shape[0]
    gap = max(1, int(round(ease)))
    # (bone index, start) per contact, looked up once: a bone name's index is not free
    starts = [(skeleton.index(c.bone), c.frames[0]) for c in contacts]
    names = {bone for bone, _ in starts}
    begins = {bone: sorted(f for k, f in starts if k == bone) for bone in names}
    ground: dict[int, float] = {}
    pins = []
    for foot in sorted(b for b in names if skeleton.parents[b] not in names):
        toes = [b for b in sorted(names) if skeleton.parents[b] == foot]
        group = [foot, *toes]
        mask = np.zeros(n, bool)
        for (bone, _), c in zip(starts, contacts, strict=True):
            if bone in group:
                mask[c.frames[0] : c.frames[1]] = True
        path = np.asarray(positions[:, foot], np.float64)
        for a, b in merged_runs(true_runs(mask), gap, path, JOIN_NEAR * up.height):
            # the bones of the group with a contact starting in the plant
            touching = [
                bone
                for bone in group
                if bisect.bisect_left(begins[bone], b) > bisect.bisect_left(begins[bone], a)
            ]
            held = {}
            for bone in touching:
                point = positions[a:b, bone].astype(np.float64).mean(axis=0)
                if bone not in ground:  # the bone's ground level, once per bone
                    ground[bone] = np.percentile(positions[:, bone, up.axis], 2)
                point[up.axis] = ground[bone]
                held[bone] = point
            if foot in held:
                for toe in touching[1:]:
                    held[toe] = _toe_point(
                        positions[a:b, foot], positions[a:b, toe], held[foot], held[toe], up
                    )
            for bone in touching:
                pins.append(Pin(skeleton.names[bone], (a, b), tuple(held[bone]), ease=ease))
    return pins


def _toe_point(foot_path, toe_path, foot_point, own_point, up) -> np.ndarray:
    """Where a toe is held with its foot: at its own ground level (its own point's height, so
    it neither sinks below the floor it stands on nor floats), at the foot bone's length from
    the foot's point, towards where it lies from the foot over the plant. An offset averaged
    over the plant would carry the heel's rise into the toe's height and sink it."""
    d = np.asarray(toe_path, np.float64) - np.asarray(foot_path, np.float64)
    length = float(np.linalg.norm(d, axis=-1).mean())
    rise = float(own_point[up.axis] - foot_point[up.axis])
    flat = d.mean(axis=0)
    flat[up.axis] = 0.0
    norm = float(np.linalg.norm(flat))
    if norm <= 1e-9 * max(length, 1e-300) or abs(rise) >= length:
        return own_point  # a toe straight below or above its foot: its own point
    point = np.array(foot_point, np.float64)
    point += flat * (np.sqrt(length * length - rise * rise) / norm)
    point[up.axis] = own_point[up.axis]
    return point


def sunk(result, skeleton, before_pos, after_pos, contacts, up):
    """`result` (a `CleanupResult`) with its `penetration`: per contact bone, how far its
    lowest point after (`after_pos`, any object indexed `[:, bone]`) is below its lowest point
    in the input (`before_pos`), the largest over the bones, in standing heights."""
    depth = 0.0
    for bone in sorted({skeleton.index(c.bone) for c in contacts}):
        low = float(np.min(np.asarray(before_pos[:, bone], np.float64)[:, up.axis]))
        now = float(np.min(np.asarray(after_pos[:, bone], np.float64)[:, up.axis]))
        depth = max(depth, low - now)
    return dataclasses.replace(result, penetration=depth / up.height)


def contact_miss(skeleton, positions, contacts, pins) -> float:
    """The largest distance of a contact bone from its plant's point over its own contact
    frames (where the leg solve holds it), in the positions' units."""
    held: dict[str, list] = {}  # per bone, its pins in frame order (they do not overlap)
    for p in pins:
        held.setdefault(p.bone, []).append(p)
    starts = {}
    for bone, ps in held.items():
        ps.sort(key=lambda p: p.frames[0])
        starts[bone] = [p.frames[0] for p in ps]
    miss = 0.0
    for c in contacts:
        if c.bone not in held:
            continue
        a, b = c.frames
        k = bisect.bisect_right(starts[c.bone], a) - 1
        p = held[c.bone][k] if k >= 0 else None
        if p is not None and p.frames[0] <= a and b <= p.frames[1]:
            bone = skeleton.index(c.bone)
            d = positions[a:b, bone] - np.asarray(p.position, np.float32)
            miss = max(miss, float(np.sqrt((d * d).sum(axis=-1)).max()))
    return miss


# window edits in this process that compiled (a rig's first, or a new layout)
