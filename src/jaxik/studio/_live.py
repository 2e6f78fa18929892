"""What the studio computes per frame: the displayed joints and meshes, the live IK solve of
a frame's targets, Euler orders, and key frames taken from a motion."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import equinox as eqx
import numpy as np

from .. import solvers as ik
from ..editing import Keyframes, Lock, Pin, Reach, default_solver
from ..fk import fk_pose
from ..io import rotation_axes
from ..pose import Motion, Pose
from ..skeleton import Skeleton
from ..skinning import skin

__all__ = ["draw", "keys_from_motion", "pins_clear_of", "rotation_order", "solve_live"]

IK_STEPS = 30  # per live solve: WholeBody places limbs in closed form, so few are needed
REST_WEIGHT = 1e-3  # pull of a live solve towards the frame's own pose


@eqx.filter_jit
def draw(skeleton: Skeleton, meshes, pose: Pose):
    """World positions and rotations of one pose, and each mesh skinned to it (one program)."""
    world = fk_pose(skeleton, pose)
    verts = tuple(skin(skeleton, m, pose) for m in meshes)
    return world.positions, world.rotations, verts


@eqx.filter_jit
def _solve(problem, pose0, solver):
    return ik.solve(problem, pose0, solver, max_steps=IK_STEPS)


def solve_live(
    skeleton: Skeleton,
    pose0: Pose,
    at: Mapping[str, Sequence[float]],
    held: set[str],
    limb_ends: Sequence[str],
    locks: Sequence[str],
) -> tuple[Pose, float]:
    """Solve one frame: bones `at` their targets, the limb ends in `held` where they are,
    the `locks` untouched; returns the pose and the largest error of the targets that are on.

    Every limb end is a target (switched off, weight 0, unless reached or held), so the
    problem's structure, and its compiled program, is the same from frame to frame and from
    one drag update to the next. `default_solver` picks the whole-body solver (limbs in
    closed form) unless a reached bone is not a limb end or its limb has a locked bone (then
    Levenberg-Marquardt): one compilation per set of locks, non-limb targets and solver.
    """
    world0 = np.asarray(draw(skeleton, (), pose0)[0])
    goals = []
    for end in limb_ends:
        on = end in at or end in held
        pos = at.get(end, tuple(world0[skeleton.index(end)]))
        goals.append(ik.PositionTarget(end, pos, 1.0 if on else 0.0))
    for bone, pos in at.items():
        if bone not in limb_ends:
            goals.append(ik.PositionTarget(bone, pos))
    locks = sorted(locks)
    problem = ik.Problem(skeleton, goals, locked=locks, rest_weight=REST_WEIGHT)
    cons = [Reach(b, 0, p) for b, p in at.items()] + [Lock(b) for b in locks]
    sol = _solve(problem, pose0, default_solver(skeleton, cons))
    pose = Pose(
        np.asarray(sol.pose.root_position),
        np.asarray(sol.pose.rotations),
        None if sol.pose.translations is None else np.asarray(sol.pose.translations),
    )
    on = np.asarray([float(g.weight) > 0 for g in goals])
    residual = float(np.max(np.asarray(sol.target_errors) * on, initial=0.0))
    return pose, residual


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
