"""One problem for the preview and Apply: what a frame's live IK shows is what Apply makes of
that frame.

At a frame the constraints in effect are the targets (each eased in and out as its `Reach`
is), the foot contacts with their toes (clear of a reach of the same limb), the world locks
(the bone's world position and orientation as the motion below has them) and the
rotation-only locks. The live solve meets them with the solver, pulls, root cap and
tolerance of the edit; a target out of reach is approached as far as the body goes with
everything else held (the root never past the cap), and the gap is reported.

Apply makes each target frame the previewed pose exactly, with a displacement bump that is
exact at the frame and exactly zero beyond the target's window and ease (`bump_level`), and
then runs `jaxik.edit` over the clip: the locks' and contacts' world paths held at every frame
the edit touches, every bone held at the target frames, the targets (as far as they reach)
over their windows. The layer is the bump followed by the edit's levels.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import TYPE_CHECKING

import equinox as eqx
import numpy as np

from .. import _npquat
from .. import solvers as ik
from .._xla import filter_jit
from ..bspline import BSpline
from ..editing import DisplacementLayer, Lock, Pin, Reach, default_solver
from ..editing._plan import ik_length_scale
from ..fk import clip_fk
from ..pose import Motion, Pose
from ._live import draw, pins_clear_of

if TYPE_CHECKING:
    from ._document import Document
    from ._model import Target

__all__ = [
    "FrameSolve",
    "apply_targets",
    "bump_level",
    "ease_weight",
    "held_bones",
    "in_effect",
    "solve_at",
    "solver_for",
    "target_ease",
]

IK_STEPS = 30  # the edit's IK steps per level
REST_WEIGHT = 1e-3  # the edit's pull towards the current pose
ROOT_WEIGHT = 1.0  # the edit's root-stay pull
ROOT_CAP = 0.1  # of the height: the edit's default `max_root_shift`
TOL = 1e-3  # of the height: the edit's default tolerance
MIN_EASE = 3.0  # frames: the edit's narrowest ease
SHORT = 5.0  # a target further than this many tolerances from its bone is out of reach
BISECTIONS = 7  # how finely "as far as it goes" is found (1/128 of the way)
REFINE = 3  # solves from the last one at most, while they still halve what is left


def target_ease(t: Target, fps: float, num_frames: int) -> float:
    """A target's ease in frames, as the edit takes it: 0.5 s by default, at least 3, shrunk
    where it would reach the clip's first or last frame (`keep_ends`)."""
    e = max(MIN_EASE, (0.5 if t.ease is None else t.ease) * fps)
    a, b = _held_range(t, num_frames)
    room = min(a, num_frames - b)
    return e if e <= room else max(float(room), MIN_EASE)


def ease_weight(f: float, a: int, b: int, e: float) -> float:
    """1 on `[a, b)`, a raised cosine to 0 over `e` frames either side (the edit's blend)."""
    if a <= f <= b - 1:
        return 1.0
    d = a - f if f < a else f - (b - 1)
    return 0.5 + 0.5 * float(np.cos(np.pi * d / e)) if d < e else 0.0


def in_effect(doc: Document, frame: int) -> bool:
    """Whether a target is in effect at `frame` (its window or ease covers it)."""
    n = doc.num_frames
    return any(
        ease_weight(frame, *_held_range(t, n), target_ease(t, doc.fps, n)) > 0 for t in doc.targets
    )


def _held_range(t: Target, n: int) -> tuple[int, int]:
    return max(0, t.frame - t.window), min(n, t.frame + t.window + 1)


def _cached(doc: Document, key, make):
    """`make()` kept on the document under `key` (the state is part of every key: a drag's
    updates of one structure reuse what does not depend on the target's position)."""
    cache = doc.memo
    if key not in cache:
        if len(cache) > 512:
            cache.clear()
        cache[key] = make()
    return cache[key]


def _structure(doc: Document):
    """What the solver and the held bones depend on: not the targets' positions."""
    bones = tuple(sorted({(t.bone, t.frame, t.window, t.ease) for t in doc.targets}))
    return (bones, doc.locks, doc.rot_locks, doc.keep_contacts, id(doc.motion))


def held_bones(doc: Document, frame: int) -> list[str]:
    """The bones held in the world at `frame`: the world locks, and with the contacts on the
    contact bones planted there (a toe's foot with it) that no reach of their limb moves."""
    return _cached(doc, ("held", frame, _structure(doc)), lambda: _held(doc, frame))


def _held(doc: Document, frame: int) -> list[str]:
    sk = doc.skeleton
    out = set(doc.locks)
    if doc.keep_contacts:
        reaches = [t.reach(doc.num_frames, doc.fps) for t in doc.targets]
        default = max(MIN_EASE, 0.5 * doc.fps)
        for pin in pins_clear_of(sk, doc.contacts(), reaches, default):
            a, b = pin.frames
            if a <= frame < b:
                i = sk.index(pin.bone)
                out.add(sk.names[i])
                p = sk.parents[i]
                if sk.names[i] not in doc.limb_ends and p >= 0 and sk.names[p] in doc.limb_ends:
                    out.add(sk.names[p])
    return sorted(out)


def _contact_bones(doc: Document) -> set[str]:
    return _cached(doc, ("contacts", id(doc.motion)), lambda: _contacts_of(doc))


def _contacts_of(doc: Document) -> set[str]:
    sk = doc.skeleton
    names = {sk.names[sk.index(p.bone)] for p in doc.contacts()}
    for name in list(names):
        p = sk.parents[sk.index(name)]
        if name not in doc.limb_ends and p >= 0 and sk.names[p] in doc.limb_ends:
            names.add(sk.names[p])
    return names


def solver_for(doc: Document):
    """The solver of the preview and of Apply: `default_solver` of the document's targets,
    world locks, contacts and rotation locks (the whole-body solver unless a target or a
    world lock is off the limb ends, or a limb has a rotation lock)."""
    key = ("solver", tuple(sorted({t.bone for t in doc.targets})), *_structure(doc)[1:])
    return _cached(doc, key, lambda: _solver(doc))


def _solver(doc: Document):
    rf = doc.root_frame
    names = rf.skeleton.names
    cons = [Reach(names[rf.index(t.bone)], 0, (0.0, 0.0, 0.0)) for t in doc.targets]
    held = set(doc.locks) | (_contact_bones(doc) if doc.keep_contacts else set())
    cons += [Pin(names[rf.index(b)], (0, 1)) for b in sorted(held)]
    cons += [Lock(names[rf.index(b)]) for b in sorted(doc.rot_locks)]
    return default_solver(rf.skeleton, cons)


def _live_solve(problem, pose0, solver):
    return ik.solve(problem, pose0, solver, max_steps=IK_STEPS)


# kept as executables (`jaxik._xla.filter_jit`): a studio started again loads the live IK and
# the Apply's FK without tracing them (the whole-body IK took seconds to trace and lower)
_solve = filter_jit(_live_solve)


@dataclasses.dataclass(frozen=True)
class FrameSolve:
    """A frame's live solve: the pose (full rig), where each reached bone got to, and how far
    each target is from it (0 where reached)."""

    pose: Pose
    achieved: dict[str, np.ndarray]
    gaps: dict[str, float]
    residual: float  # largest error of the held bones and the reachable targets


def _goals(doc: Document, frame: int, world: np.ndarray) -> dict[str, np.ndarray]:
    """Each target in effect at `frame`: its bone's goal there, blended from the bone's own
    path as the target's `Reach` is (the strongest target of a bone holds)."""
    sk, n = doc.skeleton, doc.num_frames
    goals: dict[str, tuple[float, np.ndarray]] = {}
    for t in doc.targets:
        a, b = _held_range(t, n)
        s = ease_weight(frame, a, b, target_ease(t, doc.fps, n))
        if s <= 0 or s <= goals.get(t.bone, (0.0, None))[0]:
            continue
        own = world[sk.index(t.bone)]
        goals[t.bone] = (s, (1 - s) * own + s * np.asarray(t.position, np.float64))
    return {bone: g for bone, (_, g) in goals.items()}


def _template(sk_r, rf, pos_bones, rot_bones, locked):
    """The live problem of one structure, with placeholder targets (`solve_at` fills them)."""
    names = sk_r.names
    targets = [ik.PositionTarget(names[rf.index(b)], np.zeros(3), 0.0) for b in pos_bones]
    targets += [
        ik.OrientationTarget(names[rf.index(b)], np.array([1.0, 0, 0, 0]), 0.0) for b in rot_bones
    ]
    targets.append(ik.PositionTarget(0, np.zeros(3), ROOT_WEIGHT))
    scale = ik_length_scale(sk_r)
    return ik.Problem(sk_r, targets, locked=locked, rest_weight=REST_WEIGHT, scale=scale)


def _leaves(problem) -> list:
    out = []
    for t in problem.targets:
        out += [t.position if isinstance(t, ik.PositionTarget) else t.rotation, t.weight]
    return out


def solve_at(doc: Document, frame: int, pose0: Pose) -> FrameSolve | None:
    """The live solve of `frame` from `pose0` (the frame of the motion below, with FK
    rotations not yet keyed), or None where no target is in effect."""
    sk = doc.skeleton
    p0, r0, _ = draw(sk, (), pose0)
    pos0, rot0 = np.asarray(p0, np.float64), np.asarray(r0, np.float64)
    goals = _goals(doc, frame, pos0)
    if not goals:
        return None
    rf = doc.root_frame
    sk_r = rf.skeleton
    names = sk_r.names
    held = held_bones(doc, frame)
    contacts = _contact_bones(doc)
    pos_bones = sorted(set(doc.limb_ends) | contacts | set(doc.locks) | set(goals))
    rot_bones = sorted(contacts | set(doc.locks))
    one = _clip(pose0, doc.fps)
    reduced = rf.reduce(one)
    start = reduced.frame(0)
    root0 = np.asarray(start.root_position, np.float64)
    h = doc.up.height
    cap, tol = ROOT_CAP * h, TOL * h
    locked = sorted(names[rf.index(b)] for b in doc.rot_locks)
    solver = solver_for(doc)

    key = ("problem", tuple(pos_bones), tuple(rot_bones), tuple(locked), id(sk_r))
    template = _cached(doc, key, lambda: _template(sk_r, rf, pos_bones, rot_bones, locked))

    def problem(aims: dict[str, np.ndarray], root_goal, root_weight):
        values = []
        for bone in pos_bones:
            on = bone in aims or bone in held
            values += [aims.get(bone, pos0[sk.index(bone)]), 1.0 if on else 0.0]
        for bone in rot_bones:
            w = 1.0 if bone in held and bone not in aims else 0.0
            values += [rot0[sk.index(bone)], w]
        values += [root_goal, root_weight]
        # the template's arrays replaced: no checks, no device copies per update
        leaves = _leaves(template)
        new = [np.asarray(v, x.dtype).reshape(x.shape) for v, x in zip(values, leaves, strict=True)]
        return eqx.tree_at(_leaves, template, new)

    def solved(aims: dict[str, np.ndarray], pose: Pose) -> Pose:
        """One solve from `pose`, the joints' pull and the root-stay pull towards it (as each
        of the edit's levels pulls towards the current pose), the root no further than the
        cap from where it started."""
        here = np.asarray(pose.root_position, np.float64)
        sol = _solve(problem(aims, here, ROOT_WEIGHT), pose, solver)
        root = np.asarray(sol.pose.root_position, np.float64)
        shift = float(np.linalg.norm(root - root0))
        if shift > cap:  # the root no further than the edit lets it go
            capped = root0 + (root - root0) * (cap / shift)
            sol = _solve(problem(aims, capped, 1e3), pose, solver)
        return sol.pose

    def once(aims: dict[str, np.ndarray]) -> Pose:
        """The solve towards `aims`; where it comes close (within the out-of-reach bound)
        but a held bone or an aim is still off by more than the tolerance, solved again from
        its own result while that at least halves what is left. The pull towards the start
        leaves a joint-space solver (LM) short of every target by a fraction of the way (a
        locked head millimetres off its place, which Apply would then pin there); each solve
        from the last divides what is left by that fraction, as the edit's levels, each
        pulled towards the current pose, do. A solve that is not close is out of reach: the
        search for how far the body goes takes it as it is."""
        pose, worst = solved(aims, start), SHORT * tol / 0.5
        for _ in range(REFINE):
            _, reach, hold = errors(pose, aims)
            now = max(hold, *reach.values())
            if now <= tol or now > 0.5 * worst:
                break
            pose, worst = solved(aims, pose), now
        return pose

    def errors(pose_r, aims):
        world = np.asarray(draw(sk_r, (), pose_r)[0], np.float64)
        reach = {b: float(np.linalg.norm(world[rf.index(b)] - g)) for b, g in aims.items()}
        hold = [float(np.linalg.norm(world[rf.index(b)] - pos0[sk.index(b)])) for b in held]
        return world, reach, max(hold, default=0.0)

    pose_r = once(goals)
    world, reach, hold = errors(pose_r, goals)
    if max(reach.values()) > SHORT * tol or hold > SHORT * tol:
        # out of reach: the largest step towards the goals that the body makes with the held
        # bones held and the root within its cap (a bisection; the start pose holds all)
        # no body reaches further than twice its height from where the bone is: search there
        far = max(float(np.linalg.norm(g - pos0[sk.index(b)])) for b, g in goals.items())
        lo, hi, best = 0.0, min(1.0, 2.0 * h / max(far, 1e-12)), (start, None)
        for _ in range(BISECTIONS):
            mid = 0.5 * (lo + hi)
            aims = {b: pos0[sk.index(b)] + mid * (g - pos0[sk.index(b)]) for b, g in goals.items()}
            trial = once(aims)
            _, r, hd = errors(trial, aims)
            if max(r.values()) <= SHORT * tol and hd <= SHORT * tol:
                lo, best = mid, (trial, aims)
            else:
                hi = mid
        pose_r = best[0]
        world, _, hold = errors(pose_r, goals)
    achieved = {b: world[rf.index(b)] for b in goals}
    gaps = {b: float(np.linalg.norm(achieved[b] - goals[b])) for b in goals}
    reached = [g for g in gaps.values() if g <= SHORT * tol]
    gaps = {b: (g if g > SHORT * tol else 0.0) for b, g in gaps.items()}
    residual = max([hold, *reached])
    full = rf.restore(_clip(pose_r, doc.fps), one, reduced)
    return FrameSolve(full.frame(0), achieved, gaps, residual)


def _clip(pose: Pose, fps: float) -> Motion:
    """One pose as a one-frame motion (in numpy)."""
    t = None if pose.translations is None else np.asarray(pose.translations)[None]
    return Motion(
        Pose(np.asarray(pose.root_position)[None], np.asarray(pose.rotations)[None], t), fps
    )


# -- Apply ----------------------------------------------------------------------------------


def bump_level(
    num_frames: int,
    frame: int,
    displacement: np.ndarray,
    window: int,
    ease: float,
    others: tuple[int, ...] = (),
) -> BSpline:
    """A displacement level on a one-frame lattice that is exactly `displacement` at `frame`,
    1 over the window, eases to 0 over `ease` frames (a raised cosine of the control points)
    and is exactly 0 beyond, and at each frame of `others` (the ease stops short of them).

    A cubic B-spline on knots at every frame is `(c[k-1] + 4 c[k] + c[k+1]) / 6` at frame `k`
    (control point `c[k]` centred there), so three equal control points make it exact at the
    middle one and three zeros make it zero.
    """
    n = int(num_frames)
    centres = np.arange(n + 2) - 1.0  # control point k is centred at frame k - 1
    # 1 out to the window's edge (and the neighbours of `frame`, for exactness), 0 from one
    # frame short of the ease's end: frames `window + ease` away or more stay as they are
    plateau = max(int(window), 1)
    end = max(window + ease - 1, plateau)
    left = [frame - o - 1 for o in others if o < frame]  # the neighbours' rows stay zero
    right = [o - frame - 1 for o in others if o > frame]
    prof = np.zeros(n + 2)
    for k, c in enumerate(centres):
        d = abs(c - frame)
        stop = min([end, *(left if c < frame else right)])
        if d <= plateau:
            prof[k] = 1.0
        elif d < stop:
            prof[k] = 0.5 + 0.5 * np.cos(np.pi * (d - plateau) / (stop - plateau))
    for o in others:
        prof[(np.abs(centres - o) <= 1)] = 0.0
    cp = prof[:, None] * np.asarray(displacement, np.float64)[None, :]
    return BSpline(np.asarray(cp), 0.0, float(n - 1))


def _displacement(doc: Document, have: Pose, want: Pose) -> np.ndarray:
    """The layer channels that take pose `have` to `want`: the root (the moving root's
    translation where static bones are above it) and one rotation vector per bone."""
    rf = doc.root_frame
    if rf.is_identity:
        root = np.asarray(want.root_position, np.float64) - np.asarray(have.root_position)
    else:
        off = np.asarray(doc.skeleton.offsets, np.float64)

        def tr(p):
            return off[rf.bone] if p.translations is None else np.asarray(p.translations)[rf.bone]

        root = np.asarray(tr(want), np.float64) - tr(have)
    # on the host, in float64: one frame's numbers, where jnp ran a dozen eager ops
    rot = _npquat.difference(np.asarray(have.rotations), np.asarray(want.rotations))
    return np.concatenate([root, rot.reshape(-1)])


def bump_layers(doc: Document, below: Motion, poses: dict[int, Pose], timing: dict) -> list:
    """Levels that make `below` pass through `poses` (frame -> full pose) exactly, each
    frame's bump over its window and ease (`timing`: frame -> (window, ease in frames)).

    The bumps of one pass add up in one level: each is zero at the other frames, so the sum
    is exact at every one; frames closer than two apart need another pass."""
    n, sk = below.num_frames, doc.skeleton
    rf = doc.root_frame
    root_bone = None if rf.is_identity else rf.name
    levels, current = [], below
    frames = sorted(poses)
    for _ in range(4):
        cp, worst = None, 0.0
        for f in frames:
            d = _displacement(doc, current.frame(f), poses[f])
            worst = max(worst, float(np.abs(d).max()))
            if np.abs(d).max() < 1e-9:
                continue
            window, ease = timing[f]
            lv = bump_level(n, f, d, window, ease, tuple(g for g in frames if g != f))
            pts = np.asarray(lv.control_points, np.float64)
            cp = pts if cp is None else cp + pts
        if cp is None or worst < 1e-6:
            break
        lv = BSpline(np.asarray(cp, below.pose.rotations.dtype), 0.0, float(n - 1))
        levels.append(lv)
        layer = DisplacementLayer((lv,), sk.names, n, below.fps, root_bone=root_bone)
        current = layer.apply(current, sk)
    return levels


def _with_limb_ends(doc: Document, bones: list[str]) -> list[str]:
    """`bones` and the limb end above each one below it (a toe's foot): the whole-body solve
    places a toe only through its foot, so a toe's path held holds the foot's too."""
    sk, out = doc.skeleton, set(bones)
    for name in bones:
        p = sk.parents[sk.index(name)]
        if name not in doc.limb_ends and p >= 0 and sk.names[p] in doc.limb_ends:
            out.add(sk.names[p])
    return sorted(out)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """`(start, stop)` of each run of True."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [(int(x), int(y)) for x, y in zip(edges[::2], edges[1::2], strict=True)]


def _moved_frames(a: Motion, b: Motion) -> list[int]:
    """The frames where two motions differ."""
    diff = np.any(np.asarray(a.pose.rotations) != np.asarray(b.pose.rotations), axis=(1, 2))
    diff |= np.any(np.asarray(a.pose.root_position) != np.asarray(b.pose.root_position), axis=1)
    if a.pose.translations is not None and b.pose.translations is not None:
        diff |= np.any(
            np.asarray(a.pose.translations) != np.asarray(b.pose.translations), axis=(1, 2)
        )
    return [int(g) for g in np.flatnonzero(diff)]


def apply_targets(doc: Document, progress=None):
    """Apply's edit: `(layer, edit, previews, warnings)`, the layer taking the motion below through
    the previewed target frames exactly and holding the locks and contacts in the world."""
    from ..editing import edit

    sk, n, fps = doc.skeleton, doc.num_frames, doc.fps
    before = doc.motion
    frames = sorted({t.frame for t in doc.targets})
    previews = {f: doc.solve_frame(f, pending=False) for f in frames}
    timing = {}
    for f in frames:
        here = [t for t in doc.targets if t.frame == f]
        # the bump ends 3 frames inside the ease: every frame it moves is one the edit may
        # change, with frames to spare where the edit's corrections of it return to zero
        ease = max(target_ease(t, fps, n) for t in here) - MIN_EASE
        timing[f] = (max(t.window for t in here), ease)
    poses = {f: previews[f].pose for f in frames}
    levels = bump_layers(doc, before, poses, timing)
    rf = doc.root_frame
    root_bone = None if rf.is_identity else rf.name
    bumped = (
        DisplacementLayer(tuple(levels), sk.names, n, fps, root_bone=root_bone).apply(before, sk)
        if levels
        else before
    )
    rot, pos = (np.asarray(x, np.float64) for x in clip_fk(sk, before.pose))
    cons: list = []
    for t in doc.targets:
        a, b = _held_range(t, n)
        # where the preview put the bone (the target, or as far as it goes): every bone is
        # pinned there at the target frame, so an aim even a little off it is a conflict
        aim = previews[t.frame].achieved[t.bone]
        ease = None if t.ease is None else t.ease * fps
        cons.append(Reach(t.bone, (a, b), tuple(aim), ease=ease))
    for f in frames:  # every bone at a target frame as previewed
        cons += [Pin(sk.names[b], (f, f + 1)) for b in rf.bones]
    # the world locks and the contacts on the input's world path: where the bump moved the
    # motion, a pin of that path (positions and rotations) given frame by frame, which blends
    # into no other frame (a reach per frame would ease into its neighbours: a target frame's
    # pose, the frames past the bump, pulled towards the next frame's position); elsewhere a
    # pin of the path, which the bump left as it was
    moved = _moved_frames(before, bumped)
    held: dict[str, np.ndarray] = {}
    for g in moved:
        if g in frames:  # every bone pinned there, at the preview (which holds these)
            continue
        for bone in _with_limb_ends(doc, held_bones(doc, g)):
            held.setdefault(bone, np.zeros(n, bool))[g] = True
    for bone, mask in sorted(held.items()):
        i = sk.index(bone)
        for a, b in _runs(mask):
            cons.append(Pin(bone, (a, b), pos[a:b, i], rotation=rot[a:b, i]))
    paths = [Pin(bone, (0, n)) for bone in sorted(doc.locks)]
    if doc.keep_contacts:
        reaches = [t.reach(n, fps) for t in doc.targets]
        default = max(MIN_EASE, 0.5 * fps)
        paths += pins_clear_of(sk, doc.contacts(before), reaches, default)
    # a pin holds the path of the edit's input: only where that is the input's own
    still = np.ones(n, bool)
    still[moved] = False
    for pin in paths:
        a, b = pin.frames
        for lo, hi in _runs(still[a:b]):
            cons.append(Pin(pin.bone, (a + lo, a + hi)))
    cons += [Lock(b) for b in sorted(doc.rot_locks)]
    with warnings.catch_warnings(record=True) as said:  # shown in the status line
        warnings.simplefilter("always")
        result = edit(
            sk,
            bumped,
            cons,
            up_axis=doc.up,
            solver=solver_for(doc),
            check_reach=False,
            progress=progress,
        )
    notes = tuple(dict.fromkeys(str(w.message) for w in said))
    layer = DisplacementLayer(
        tuple(levels) + tuple(result.layer.levels),
        sk.names,
        n,
        fps,
        root_bone=result.layer.root_bone,
    )
    return layer, result, previews, notes
