"""What the studio computes per frame: the displayed joints and meshes, Euler orders, key
frames taken from a motion, and the contacts clear of a reach (the live solve itself is
`_solve.py`'s)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .._xla import filter_jit
from ..editing import Keyframes, Pin, Reach
from ..fk import fk_pose
from ..io import rotation_axes
from ..pose import Motion, Pose
from ..skeleton import Skeleton
from ..skinning import skin

__all__ = ["draw", "keys_from_motion", "pins_clear_of", "rotation_order"]


@filter_jit
def draw(skeleton: Skeleton, meshes, pose: Pose):
    """World positions and rotations of one pose, and each mesh skinned to it (one program)."""
    world = fk_pose(skeleton, pose)
    verts = tuple(skin(skeleton, m, pose) for m in meshes)
    return world.positions, world.rotations, verts


def rotation_order(skeleton: Skeleton, bone: int) -> str:
    """A bone's Euler order from its BVH channels (`Zrotation Xrotation Yrotation` -> "zxy");
    "zyx" for a bone without three rotation channels."""
    order = rotation_axes(skeleton.channels[bone]) if skeleton.channels is not None else ""
    return order if len(order) == 3 and len(set(order)) == 3 else "zyx"


def keys_from_motion(
    skeleton: Skeleton,
    source: Motion,
    frames: tuple[int, int],
    every: int,
    at: int,
    fps: float,
    num_frames: int,
    bones: set[str] | None,
    skip: set[str],
    root: bool,
) -> Keyframes:
    """Keys every `every` frames of `source[frames]`, landing from frame `at` of a clip of
    `num_frames` at `fps`: the local rotations of `bones` (default all with channels) but
    not of `skip`, and with `root` the root translation."""
    rot = np.asarray(source.pose.rotations, np.float64)
    rootp = np.asarray(source.pose.root_position, np.float64)
    keys = Keyframes()
    a, b = frames
    for f in range(a, b, every):
        g = at + (f - a)
        if g >= num_frames:
            break
        t = g / fps
        for i, name in enumerate(skeleton.names):
            if skeleton.end_sites[i] or name in skip or (bones is not None and name not in bones):
                continue
            keys.set_rotation(name, t, rot[f, i])
        if root:
            keys.set_root(t, rootp[f])
    return keys


def pins_clear_of(
    skeleton: Skeleton, pins: Sequence[Pin], reaches: Sequence[Reach], ease: float
) -> list[Pin]:
    """The contact pins that do not fight a reach: a pin of the reached bone, its parent or
    a child is dropped where its frames come within the reach's ease (its own, or `ease`
    frames when it has none) of the reach's frames."""
    out = []
    for pin in pins:
        b = skeleton.index(pin.bone)
        family = {b, skeleton.parents[b], *skeleton.children(b)}
        clash = any(
            skeleton.index(r.bone) in family
            and pin.frames[0] < r.frames[1] + (ease if r.ease is None else r.ease)
            and r.frames[0] - (ease if r.ease is None else r.ease) < pin.frames[1]
            for r in reaches
        )
        if not clash:
            out.append(pin)
    return out
