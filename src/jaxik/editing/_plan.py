"""Planning an edit: constraints as per-frame targets with their ease, the frames to solve,
where the edit may be non-zero, reachability, and the IK solver to use."""

from __future__ import annotations

import dataclasses
import warnings
from typing import TYPE_CHECKING

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .. import _concrete, quat
from .._xla import device_array
from ..fk import fk, frame_bucket
from ..pose import Motion, Pose
from ..skeleton import Skeleton
from ._constraints import Lock, Pin, Reach, host_value
from ._report import ConstraintReport

if TYPE_CHECKING:
    pass


class Constraints(eqx.Module):
    """All constraints as dense per-frame arrays over the frames solved by IK.

    Which frames those are is not part of it (the plan keeps them): the IK compiled for one
    window serves any window whose solved frames pad to the same bucket, anywhere in the
    clip.
    """

    pos_bones: tuple[int, ...] = eqx.field(static=True)
    positions: Array  # (F, P, 3)
    pos_weights: Array  # (F, P) 1 where active
    rot_bones: tuple[int, ...] = eqx.field(static=True)
    rotations: Array  # (F, R, 4)
    rot_weights: Array  # (F, R)
    root_weights: Array  # (F,) weight of the root-stay target (the root where it is)


@dataclasses.dataclass
class Plan:
    cons: Constraints
    locked: tuple[int, ...]
    frames: np.ndarray  # (F,) the solved frames, sorted, then the last repeated as padding
    support: np.ndarray  # (n,) bool: frames the edit may change
    hold: np.ndarray  # (F, P) bool: samples that are constraints (not ease)
    valid: np.ndarray  # (F,) bool: False on the rows that only pad F to its bucket
    items: list  # (constraint, bone index, (a, b), ease: None for a pin of the input's path,
    # 0 for a pin of a path of its own)
    # `items` are the caller's constraints; the arrays also hold the limb ends they imply
    min_ease: float


def _ease_weight(f: np.ndarray, a: int, b: int, e: float) -> np.ndarray:
    """1 on `[a, b)`, a raised cosine to 0 over `e` frames on each side, 0 beyond."""
    f = np.asarray(f, np.float64)
    s = np.zeros_like(f)
    s[(f >= a) & (f <= b - 1)] = 1.0
    if e > 0:
        for dist in (a - f, f - (b - 1)):
            ramp = (dist > 0) & (dist < e)
            s[ramp] = 0.5 + 0.5 * np.cos(np.pi * dist[ramp] / e)
    return s


def solve_bucket(count: int) -> int:
    """What a count is padded to (`frame_bucket`). The solved frames (IK rows) and the fit's
    weight patterns are padded so, so that edits whose windows or constraints differ a little
    share one compiled IK and fit (at most a quarter more rows)."""
    return frame_bucket(count)


# How much coarser than a level's lattice the root's displacement is fitted.
ROOT_COARSER = 4

# The narrowest ease: a cubic B-spline bump on a one-frame lattice spans 4 frames, and the
# frames where the edit must be exactly zero may not fall inside any surviving basis function.
_MIN_EASE = 3.0


def _fit_ease(c, a: int, b: int, n: int, e: float) -> float:
    """The ease of a target held over `[a, b)`, shrunk (with a warning that names it) where
    it would reach the clip's first or last frame: an edit changes no frame beyond a target's
    ease, and a clip's ends (where takes are cut and joined) should stay as they are."""
    room = min(a, n - b)  # frames strictly between the hold and the clip's ends
    if e <= room:
        return e
    fitted = max(float(room), _MIN_EASE)
    both = a < e and n - b < e
    ends = "first and last frames" if both else ("first frame" if a < e else "last frame")
    verb = "stay" if both else "stays"
    kept = f"{verb} as in the input" if fitted <= room else f"still change{'s' * (not both)}"
    warnings.warn(
        f"{c.name}: its ease of {e:g} frames reaches the clip's {ends} (of {n}); shrunk to "
        f"{fitted:g} frames, so the {ends} {kept}",
        stacklevel=5,
    )
    return fitted


def plan_edit(
    skeleton: Skeleton,
    motion: Motion,
    constraints,
    world_pos: np.ndarray,
    world_rot: np.ndarray,
    default_ease: float,
    root_weight: float,
    limb_ends: frozenset[int] = frozenset(),
    keep_ends: bool = True,
) -> Plan:
    n = motion.num_frames
    items, locked = [], []
    for c in constraints:
        if isinstance(c, Reach):
            a, b = c.frames
            if a < 0 or b > n:
                at = f"frame {a}" if b == a + 1 else f"frames {a}:{b}"
                raise ValueError(f"{c.name}: {at} outside the motion's frames 0..{n - 1}")
            e = default_ease if c.ease is None else c.ease
            e = max(e, _MIN_EASE)
            e = _fit_ease(c, a, b, n, e) if keep_ends else e
            items.append((c, skeleton.index(c.bone), (a, b), e))
        elif isinstance(c, Pin):
            a, b = c.frames
            if a < 0 or b > n:
                raise ValueError(f"{c.name}: frames {a}:{b} are outside the motion's 0:{n}")
            e = None
            if c.path:  # held frame by frame: no blend, a target of its own at every frame
                e = 0.0
            elif c.position is not None:
                e = max(default_ease if c.ease is None else c.ease, _MIN_EASE)
                e = _fit_ease(c, a, b, n, e) if keep_ends else e
            items.append((c, skeleton.index(c.bone), (a, b), e))
        elif isinstance(c, Lock):
            locked.append(skeleton.index(c.bone))
        else:
            raise ValueError(f"unknown constraint {c!r}: use Reach, Pin or Lock")
    if not items:
        raise ValueError("edit needs at least one Reach or Pin constraint")
    # A bone held on its path below a limb end (a toe, a finger) holds the limb end too: the
    # closed-form limb solve places the end bone, and only through it the bones below.
    implied = []
    for _, b, frames, e in items:
        p = skeleton.parents[b]
        if e is None and b not in limb_ends and p in limb_ends:
            implied.append((Pin(skeleton.names[p], frames), p, frames, None))
    items_reported = list(items)
    items = items + implied

    all_frames = np.arange(n)
    support = np.zeros(n, bool)
    for _, _, (a, b), e in items:
        if e is not None:
            support |= _ease_weight(all_frames, a, b, e) > 0
    frames = np.flatnonzero(support)
    slot = {int(f): k for k, f in enumerate(frames)}
    # Every limb end the solver places in closed form is a target, off (weight 0) where no
    # constraint is on it, so a reach of one hand and a reach of the other share one
    # compiled IK: an end without a target keeps its limb's rotations all the same.
    pos_bones = tuple(sorted({b for _, b, _, _ in items} | set(limb_ends)))
    # a pin that keeps the original path keeps the bone's orientation too (a planted foot
    # stays flat, so its toes need not pull it round)
    rot_bones = tuple(
        sorted({b for c, b, _, e in items if e is None or getattr(c, "rotation", None) is not None})
    )
    F, P, R = len(frames), len(pos_bones), len(rot_bones)
    # targets that are off at a frame sit where the bone is in the input (their weight is 0;
    # a closed-form limb solve must not read a meaningless target)
    positions = world_pos[frames][:, list(pos_bones)].copy()
    pw = np.zeros((F, P))
    hold = np.zeros((F, P), bool)
    rotations = world_rot[frames][:, list(rot_bones)].copy()
    rw = np.zeros((F, R))
    # pass-through pins first, so that a target of the same bone at a frame overrides them
    _check_overlaps(skeleton, items)
    # Pass-through pins first; a target then overrides them where its ease weight is above 0,
    # and where two targets of one bone blend into each other the stronger one holds the frame
    # (so a reach held at a frame is never replaced by another's ease).
    strength = np.zeros((F, P))
    # which target sets each sample, and with what ease weight: a value being differentiated
    # enters the arrays through them (`_traced_values`)
    base_rot = rotations.copy()
    owner, coef = np.full((F, P), -1), np.zeros((F, P))
    rot_owner, rot_coef = np.full((F, R), -1), np.zeros((F, R))
    values: list = []  # (position, rotation) of each target, as given
    order = sorted(items, key=lambda it: it[3] is not None)
    for c, b, (a, e_stop), e in order:
        k = pos_bones.index(b)
        if e is None:
            r = rot_bones.index(b)
            for f in range(a, e_stop):
                if f in slot:
                    positions[slot[f], k] = world_pos[f, b]
                    pw[slot[f], k] = hold[slot[f], k] = 1.0
                    rotations[slot[f], r] = world_rot[f, b]
                    rw[slot[f], r] = 1.0
            continue
        s = _ease_weight(frames, a, e_stop, e)
        on = s > strength[:, k]
        strength[on, k] = s[on]
        rotation = getattr(c, "rotation", None)
        path = e == 0.0  # one value per frame of the pin's own: nothing to blend, no tracer
        if path:
            row = frames[on] - a
            target = np.asarray(c.position, np.float64)[row]
        else:
            values.append((c.position, rotation))
            target = _value(c.position, c)
            owner[on, k], coef[on, k] = len(values) - 1, s[on]
        positions[on, k] = (1 - s[on, None]) * world_pos[frames[on], b] + s[on, None] * target
        pw[on, k] = 1.0
        hold[on, k] = s[on] >= 1.0
        if b in rot_bones:
            r = rot_bones.index(b)
            if rotation is None:
                rw[on, r] = 0.0  # this target leaves the bone's orientation free
                rot_owner[on, r] = -1
            elif path:
                rotations[on, r] = np.asarray(rotation, np.float64)[row]
                rw[on, r] = 1.0
                rot_owner[on, r] = -1
            else:
                value = _value(rotation, c)
                q = np.asarray(quat.slerp(world_rot[frames[on], b], value, s[on]))
                rotations[on, r] = q
                rw[on, r] = 1.0
                rot_owner[on, r], rot_coef[on, r] = len(values) - 1, s[on]
    root_w = np.full(F, float(root_weight))
    if 0 in pos_bones:  # a target on the root itself: the root-stay pull must not fight it
        root_w[pw[:, pos_bones.index(0)] > 0] = 0.0
    # Pad the rows to a bucket with copies of the last solved frame that ask for nothing: no
    # target, no root-stay pull (so their IK changes nothing) and, in the fit, no weight.
    pad = solve_bucket(F) - F if F else 0
    valid = np.r_[np.ones(F, bool), np.zeros(pad, bool)]
    if pad:
        frames = np.r_[frames, np.repeat(frames[-1:], pad)]
        positions, rotations = (
            np.concatenate([x, np.repeat(x[-1:], pad, 0)]) for x in (positions, rotations)
        )
        pw, rw, hold, strength = (
            np.concatenate([x, np.zeros((pad, x.shape[1]), x.dtype)])
            for x in (pw, rw, hold, strength)
        )
        owner, coef, rot_owner, rot_coef, base_rot = (
            np.concatenate([x, np.repeat(x[-1:], pad, 0)])
            for x in (owner, coef, rot_owner, rot_coef, base_rot)
        )
        root_w = np.r_[root_w, np.zeros(pad)]
    dtype = motion.pose.rotations.dtype
    # converted on the host: `jnp.asarray(x, dtype)` of a numpy array compiles a program
    positions, rotations = device_array(positions, dtype), device_array(rotations, dtype)
    if _concrete.traced(values):
        positions, rotations = _traced_values(
            values, positions, rotations, (owner, coef), (rot_owner, rot_coef), base_rot
        )
    cons = Constraints(
        pos_bones,
        positions,
        device_array(pw, dtype),
        rot_bones,
        rotations,
        device_array(rw, dtype),
        device_array(root_w, dtype),
    )
    # a path's values change at every frame: the coarsest level is then one a frame wide
    eases = [_MIN_EASE if e == 0 else e for *_, e in items if e is not None]
    return Plan(
        cons=cons,
        frames=frames,
        locked=tuple(sorted(set(locked))),
        support=support,
        hold=hold,
        valid=valid,
        items=items_reported,
        min_ease=min(eases, default=default_ease),
    )


def _value(x, c) -> np.ndarray:
    """A target's value on the host (that of the primal when it is being differentiated)."""
    value = host_value(x)
    if value is None:
        raise ValueError(
            f"{c.name}: edit decides its levels from the values of its targets, so it runs "
            "outside jax.jit (jax.grad, jvp, jacfwd and jacrev of it work)"
        )
    return value


def _traced_values(values, positions, rotations, pos_cells, rot_cells, base_rot):
    """The target arrays with the targets being differentiated in them: each sample a target
    sets is `(1 - s) p + s target` (a slerp for a rotation), as on the host, and the same
    value; its derivative reaches the target."""
    dtype = positions.dtype
    for (owner, coef), k, xs in ((pos_cells, 0, positions), (rot_cells, 1, rotations)):
        cells = np.nonzero(owner >= 0)
        used = sorted({int(i) for i in owner[cells]})
        if not _concrete.traced([values[i][k] for i in used]):
            continue
        stack = jnp.stack([jnp.asarray(values[i][k], dtype) for i in used])
        given = stack[np.searchsorted(used, owner[cells])]
        s = jnp.asarray(coef[cells], dtype)
        if k == 0:
            # the host value plus the change of the target: exactly the host's arrays
            host = jnp.stack([jnp.asarray(host_value(values[i][k]), dtype) for i in used])
            delta = s[:, None] * (given - host[np.searchsorted(used, owner[cells])])
            positions = xs.at[cells].add(delta)
        else:
            start = jnp.asarray(base_rot[cells], dtype)
            rotations = xs.at[cells].set(quat.slerp(start, given, s))
    return positions, rotations


def _check_overlaps(skeleton: Skeleton, items) -> None:
    """Two targets of one bone held over common frames contradict each other: name them."""
    held = [(c, b, fr) for c, b, fr, e in items if e is not None]
    for i, (c1, b1, (a1, e1)) in enumerate(held):
        for c2, b2, (a2, e2) in held[i + 1 :]:
            lo, hi = max(a1, a2), min(e1, e2)
            if b1 == b2 and lo < hi:
                raise ValueError(
                    f"{c1.name} and {c2.name} both hold {skeleton.names[b1]} at frames "
                    f"{lo}:{hi}; give them separate frames"
                )


def reachability(skeleton, plan: Plan, world_pos, max_root_shift, tol) -> list[ConstraintReport]:
    """Targets farther from the root than the chain's length plus the root shift allows."""
    out = []
    for c, b, (a, stop), e in plan.items:
        if e is None or c.position is None:
            continue
        path = [b, *skeleton.ancestors(b)][:-1]  # the bones between the root and the target
        parents = [skeleton.parents[j] for j in path]
        f = np.arange(a, stop)
        links = np.linalg.norm(world_pos[f][:, path] - world_pos[f][:, parents], axis=-1)
        limit = links.sum(axis=1) + max_root_shift
        dist = np.linalg.norm(host_value(c.position) - world_pos[f, 0], axis=-1)
        worst = int(np.argmax(dist - limit))
        if dist[worst] > limit[worst] + tol:
            out.append(
                ConstraintReport(
                    c.name,
                    skeleton.names[b],
                    (a, stop),
                    float("nan"),
                    False,
                    float(dist[worst]),
                    float(limit[worst]),
                )
            )
    return out


def cell_mask(support: np.ndarray, cells: int, size: int, dtype=np.float64) -> np.ndarray:
    """`(size + 3,)`: 1 for the control points whose basis function stays inside `support`.

    Control point row `k` (`phi_{k-1}`) is non-zero only on frames `((k - 3) h, (k + 1) h)`,
    `h` the cell width in frames; keeping only those whose span holds no frame outside the
    support makes the level exactly zero there, whatever its data (the closed span, so a
    rounding of the evaluation point at a knot cannot leak a tiny value).
    """
    n = len(support)
    h = (n - 1) / cells
    # where the evaluation (in `dtype`) may put a frame next to a knot in the wrong cell
    slack = max(1e-6, 8 * float(np.finfo(dtype).eps) * n)
    outside = np.concatenate([[0], np.cumsum(~support)])
    k = np.arange(cells + 3)
    lo = np.clip(np.ceil((k - 3) * h - slack).astype(int), 0, n)
    hi = np.clip(np.floor((k + 1) * h + slack).astype(int) + 1, 0, n)
    mask = np.zeros(size + 3)
    mask[: cells + 3] = (outside[np.maximum(hi, lo)] - outside[lo]) == 0
    return mask


def ik_length_scale(skeleton: Skeleton) -> float:
    """The length the IK measures position errors in: twice the longest root-to-leaf chain.

    About the standing height of a human, and a property of the skeleton alone (its rest
    offsets' lengths, whatever their directions), so every clip of a skeleton, of any length
    or pose, measures its errors alike (the scale is data: rigs of other sizes share the
    compiled IK).
    """
    off = np.linalg.norm(np.asarray(skeleton.offsets, np.float64), axis=-1)
    reach = np.zeros(skeleton.num_bones)
    for i, p in enumerate(skeleton.parents):
        if p >= 0:
            reach[i] = reach[p] + off[i]
    scale = 2.0 * float(reach.max())
    if not (np.isfinite(scale) and scale > 0):
        return 1.0
    # three significant digits: a unit, and the same one for a skeleton whose offsets differ
    # only by rounding (turned rest frames, a file written and read back)
    return float(f"{scale:.3g}")


def default_solver(skeleton: Skeleton, constraints):
    """The paper's whole-body solver when it can meet every constraint, else LM.

    Limbs in closed form are what make a reach read as a reach: a joint-space least-squares
    step spreads the motion over every joint in proportion to its lever arm, so the spine,
    with the longest, bends most and the head dips for a hand that only had to rise. But
    `WholeBody` moves only the root, pelvis, chest and its two-bone limbs, so it is chosen
    only when every target is on a limb end (a pin that keeps the path may also sit one bone
    below one: a toe) of a limb with no locked bone; a reach of the head, an elbow or a
    finger, or a locked arm, goes to Levenberg-Marquardt, which bends any joint.
    """
    from .. import solvers as ik

    try:
        limbs = ik.guess_limbs(skeleton)
    except ValueError:
        return ik.LevenbergMarquardt()
    chains = {
        skeleton.index(ch[-1]): [skeleton.index(b) for b in ch] for ch in limbs.limbs().values()
    }
    locked = {skeleton.index(c.bone) for c in constraints if isinstance(c, Lock)}
    for c in constraints:
        if isinstance(c, Lock):
            continue
        b = skeleton.index(c.bone)
        end = b
        if end not in chains and isinstance(c, Pin) and c.position is None:
            end = skeleton.parents[b]
        if end not in chains or locked & set(chains[end]):
            return ik.LevenbergMarquardt()
    # without `hinges` WholeBody derives them from the rest offsets as data, not as static
    # numbers: takes of one rig whose offsets differ (or whose rest frames are turned) then
    # share one compiled IK
    return ik.WholeBody(
        ik.LimbMap(
            limbs.pelvis,
            limbs.spine,
            limbs.left_leg,
            limbs.right_leg,
            limbs.left_arm,
            limbs.right_arm,
        )
    )


def limb_end_bones(skeleton: Skeleton, solver) -> frozenset[int]:
    """The end bones a `WholeBody` solver places in closed form (none for another solver)."""
    from .. import solvers as ik

    if not isinstance(solver, ik.WholeBody):
        return frozenset()
    limbs = solver.limbs if solver.limbs is not None else ik.guess_limbs(skeleton)
    return frozenset(skeleton.index(chain[-1]) for chain in limbs.limbs().values())


def root_acceleration(root: np.ndarray, frames: np.ndarray) -> float:
    """Largest per-frame acceleration `|p[f+1] - 2 p[f] + p[f-1]|` at the interior `frames`."""
    f = frames[(frames > 0) & (frames < len(root) - 1)]
    if not len(f):
        return 0.0
    acc = root[f + 1] - 2 * root[f] + root[f - 1]
    return float(np.linalg.norm(acc, axis=-1).max())


def constraint_errors(skeleton: Skeleton, pose: Pose, cons: Constraints) -> Array:
    """Per solved frame and target bone, the position error (0 where there is no target)."""
    world = fk(skeleton, pose)
    p = world.positions[:, list(cons.pos_bones)]
    e = jnp.sqrt(jnp.sum((p - cons.positions) ** 2, axis=-1)) * cons.pos_weights
    return e
