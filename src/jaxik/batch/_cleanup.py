"""`batch cleanup`: foot-skate cleanup of every clip, written back as BVH.

Each foot plant (a run of frames where the foot or its toe is in ground contact, as
`jaxik.detect_contacts` decides) becomes `Pin`s with a `position`: the foot bone held at one
point (the mean of its original positions over its contact frames, lowered to its ground
level) and the toe at the point the mean foot-to-toe offset puts it, so the two are held
rigidly consistent. Outside the pins' frames plus their ease every channel of every frame
is bit-for-bit the input. Two methods hold the points:

- `"legs"` (the default, `_legs.hold_plants`): each contact bone is held over its own
  contact frames by closed-form leg IK on smoothly eased targets, the root lowered where a
  leg cannot reach; nothing but the legs and the root's height moves.
- `"edit"`: `jaxik.edit` moves the motion onto the pins with its locality and smoothness
  guarantees, the whole body free, on windows as below.

**Few compilations (`"edit"`).** `edit` compiles for the shape of its motion, of its solved
frames and of its fit's weight patterns, so editing each clip whole would compile once per clip
length and contact layout. A clip is instead cut into fixed windows of `window` frames (a
shorter clip padded by repeating its last frame), overlapping by `overlap` frames and cross-
faded there. Every window is edited as the same layout: its frames, then a still tail (its last
frame repeated) holding one dummy pin per contact bone, where the pinned bone already is (those
pins are met before the first step: they change nothing, and a frame outside every support
separates them from the window, so nothing of the tail reaches it). The dummies give every
window the same weight patterns, and the first one is lengthened so that every window solves
the same number of frames. So a rig compiles one set of edit programs, whatever
its clips' lengths and contacts. Contacts and skate are measured on chunked FK
(`fk_frames`), which compiles once per rig too.

**Skate**, the figure written per clip: for every contact `(bone, start, stop)` found on the
*input*, the horizontal path length of that bone over its contact frames,
`sum_{f=start}^{stop-2} |h(p[f+1]) - h(p[f])|`, `h` dropping the up axis component; a clip's
skate is the sum over its contacts, measured on the input (`before`) and on the cleaned motion
(`after`) over the same frames, in the file's units and in standing heights.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from .. import _npquat
from ..editing import Pin, contact_bones, detect_contacts, edit
from ..editing._limbs import LimbFigures
from ..ground import estimate_up
from ..pose import Motion, Pose
from ..rootframe import moving_root
from ._engine import Outcome, compilations
from ._fk import UP_FRAMES, chunked_animations, fk_frames, open_chunks
from ._legs import hold_plants, leg_figures
from ._library import Clip, output_name
from ._plants import contact_miss, foot_skate, plant_pins, sunk

__all__ = [
    "LIFT",
    "Cleanup",
    "CleanupResult",
    "cleanup_clip",
    "foot_skate",
    "plant_pins",
    "contact_miss",
    "apply_legs",
    "leg_mover",
    "held",
    "sunk",
    "untouched",
]

WINDOW = 512
OVERLAP = 32
EASE = 0.15  # seconds: a skate correction is a fraction of a foot; it needs no long blend
# a pinned bone within this fraction of the standing height of its point: edit's default
# (1e-3) leaves a wobble of that size, which adds up over a long contact
TOL = 5e-4
# a leg joint may turn up to its bound (twice the input's fastest plus what the plants ask):
# the natural-edit figure itself, so a clip past it is one a reviewer should look at
LIMB_EXCESS = 1.0
# a contact ends where its bone starts to rise off the ground (a heel turning about its toe,
# a toe pushing off), at the frame from which it stays this many standing heights above its
# lowest in the contact (a quarter of detect_contacts' height tolerance: 8 mm on 1.7 m); held
# at its point through the start of its rise, the heel's rise would be flattened
LIFT = 0.005
METHODS = ("legs", "edit")
CHUNK = 4096  # frames per read of a streamed clip (and per FK call)


@dataclasses.dataclass(frozen=True)
class CleanupResult:
    """A cleaned clip: `motion` (None from `cleanup_stream`, which writes it); the `contacts`
    found on the input (`Pin`s without position) and the `pins` held; per contact its skate
    (horizontal path length) `before` and `after`; `height` (standing height) and `up_axis`;
    `converged` (every contact bone within `tol`
    of its point over its contact frames, for `method="legs"`; every window's edit met every
    pin within its tolerance, for `"edit"`); `windows` (edits run) and `compiled` (those of
    them that compiled anything: a new rig or layout; 0 once the rig's programs exist);
    `unreachable` ((frame, leg) rows of `"legs"` whose target stayed out of the leg's reach:
    the leg is straight and aimed at it), `miss` (the largest distance of a contact bone
    from its point over its contact frames, in standing heights; `"legs"` only) and
    `penetration` (how far the lowest point of any contact bone went below its lowest point in
    the input, in standing heights: 0 when no bone sinks into the floor it stands on);
    `legs` (the legs' `limb_figures` over the clip: knees flipped through straight, joint
    speeds against the input's; None for a clip with nothing held, which is the input)."""

    motion: Motion | None
    contacts: list
    pins: list
    before: np.ndarray
    after: np.ndarray
    height: float
    up_axis: int
    converged: bool
    windows: int
    compiled: int
    unreachable: int = 0
    miss: float = 0.0
    penetration: float = 0.0
    legs: LimbFigures | None = None

    @property
    def skate_before(self) -> float:
        return float(self.before.sum())

    @property
    def skate_after(self) -> float:
        return float(self.after.sum())


def _window_starts(n: int, window: int, overlap: int) -> list[int]:
    if n <= window:
        return [0]
    starts = list(range(0, n - window, window - overlap))
    return starts + [n - window] if starts[-1] != n - window else starts


def _support(frames: int, pins, ease: int) -> np.ndarray:
    """Frames a set of positioned pins lets the edit change (`edit`'s rule: the held frames
    and `ease - 1` frames either side, with an integer ease)."""
    f = np.arange(frames)
    mask = np.zeros(frames, bool)
    for p in pins:
        a, b = p.frames
        mask |= (f > a - ease) & (f < b - 1 + ease)
    return mask


def _layout(window: int, ease: int, bones: int) -> tuple[int, int]:
    """`(frames, solved)` of every window's edit: the window, its ease past the end, a free
    frame, then the dummy pins (each 1 frame and 2 of ease either side, a free frame between),
    the first lengthened by up to the whole window."""
    solved = window + ease - 1 + 5 * bones
    frames = 2 * window + 2 * ease + 6 * bones + 2
    return frames, solved


def _blend(ra, qa, rb, qb, w: np.ndarray):
    """Cross-fade two edits of the same frames (root `r*`, rotations `q*`): `w` 0 gives `a`,
    1 gives `b` (root linear, rotations normalised-linear on the shorter arc). Frames where
    both agree are kept as they are, so frames neither edit changed stay bit-identical."""
    sign = np.where(np.sum(qa * qb, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    q = (1 - w[:, None, None]) * qa + w[:, None, None] * sign * qb
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    r = (1 - w[:, None]) * ra + w[:, None] * rb
    same = np.all(qa == qb, axis=(1, 2)) & np.all(ra == rb, axis=1)
    q[same], r[same] = qa[same], ra[same]
    return r.astype(ra.dtype), q.astype(qa.dtype)


def cleanup_clip(
    skeleton,
    motion: Motion,
    *,
    window: int = WINDOW,
    overlap: int = OVERLAP,
    ease: float = EASE,
    tol: float = TOL,
    ik_steps: int = 5,
    up_axis=None,
    method: str = "legs",
) -> CleanupResult:
    """Remove foot skate from one clip: the single-clip form of `Cleanup` (same result).

    **Arguments:**
    - `skeleton`, `motion`: the clip; its feet are `contact_bones(skeleton)`.
    - `window`, `overlap`: frames per edit and frames shared (cross-faded) by neighbours.
    - `ease`: seconds over which a pin blends in and out (at least 3 frames, whole frames).
    - `tol`: how close a pinned bone must come to its point, in standing heights.
    - `ik_steps`: IK iterations per edit level.
    - `up_axis`: overrides the up axis (default: from the motion, `jaxik.ground.estimate_up`
      on the chunked FK's positions of `UP_FRAMES` evenly spread frames, repeated for a
      shorter clip).
    - `method`: `"legs"` holds the plants with closed-form leg IK on the eased foot targets
      (`_legs`: only the legs move, no windows; `window`, `overlap` and `ik_steps` do not
      apply); `"edit"` runs `jaxik.edit` on overlapping windows (the whole body may move, with
      the edit's multilevel displacement map).

    **Returns:** a `CleanupResult`.
    """
    check_options(method, window, overlap)
    n = motion.num_frames
    if n < 2:
        raise ValueError("cleanup needs a motion of at least 2 frames")
    if method == "edit":
        # the window edits move "the root": on a rig with static bones above the moving root
        # they run on the rig below it (the leg solve lowers the moving root itself)
        frame = moving_root(skeleton, motion)
        if not frame.is_identity:
            reduced = frame.reduce(motion)
            out = cleanup_clip(
                frame.skeleton,
                reduced,
                window=window,
                overlap=overlap,
                ease=ease,
                tol=tol,
                ik_steps=ik_steps,
                up_axis=up_axis,
                method=method,
            )
            return dataclasses.replace(out, motion=frame.restore(out.motion, motion, reduced))
    rot = np.asarray(motion.pose.rotations)
    root = np.asarray(motion.pose.root_position)
    trans = None if motion.pose.translations is None else np.asarray(motion.pose.translations)

    def pose(idx) -> Pose:  # indexed on the host: a device gather would compile per length
        return Pose(root[idx], rot[idx], None if trans is None else trans[idx])

    positions, world_rot = fk_frames(skeleton, pose(slice(None)), rotations=True)
    spread = np.linspace(0, n - 1, UP_FRAMES).round().astype(int)
    up = estimate_up(
        skeleton, Motion(pose(spread), motion.fps), up_axis, positions=positions[spread]
    )
    bones = contact_bones(skeleton)
    contacts = detect_contacts(
        skeleton, motion, bones, up_axis=up, positions=positions, lift_tol=LIFT * up.height
    )
    e = max(3, int(round(ease * motion.fps)))
    pins = plant_pins(skeleton, positions, contacts, up, float(e))
    before = foot_skate(skeleton, positions, contacts, up.axis)
    if not pins:
        return untouched(Motion(pose(slice(None)), motion.fps), contacts, before, up)
    if method == "legs":
        cleaned, compiled, unreachable = _hold_with_legs(
            skeleton, motion, pose, positions, world_rot, contacts, pins, up, e
        )
        after_pos, after_rot = fk_frames(skeleton, cleaned.pose, rotations=True)
        r = held(
            skeleton, cleaned, after_pos, contacts, pins, before, up, tol, compiled, unreachable
        )
        figures = leg_figures(skeleton, (world_rot, positions), (after_rot, after_pos))
        return dataclasses.replace(
            sunk(r, skeleton, positions, after_pos, contacts, up), legs=figures
        )
    else:
        edits = WindowEdits(
            skeleton, positions, pins, n, motion.fps, window, overlap, e, up, tol, ik_steps
        )
        out_root, out_rot = root.copy(), rot.copy()
        covered = 0  # frames [0, covered) hold their final values, except the next overlap
        for a, b in edits.windows():
            new_root, new_rot = edits.solve(a, b, pose(slice(a, b)))
            out_root[a:b], out_rot[a:b] = crossfade(
                out_root[a:covered], out_rot[a:covered], new_root, new_rot
            )
            covered = b
        cleaned = Motion(Pose(out_root, out_rot, trans), motion.fps)
        after_pos, after_rot = fk_frames(skeleton, cleaned.pose, rotations=True)
        r = edited(skeleton, cleaned, after_pos, contacts, pins, before, up, edits)
        figures = leg_figures(skeleton, (world_rot, positions), (after_rot, after_pos))
        return dataclasses.replace(
            sunk(r, skeleton, positions, after_pos, contacts, up), legs=figures
        )


class WindowEdits:
    """`method="edit"`: the clip in overlapping windows of `window` frames, each held by one
    `edit` of the pins that reach it, with dummy pins past its end so that every window has
    the same layout (one set of programs per rig). `windows()` gives each window's frames;
    `solve(a, b, pose)` its edit from the input `pose` of those frames (a window no pin
    reaches is the input), counting `runs`, `compiled` and whether all `converged`; the
    caller cross-fades neighbours (`crossfade`). `positions` is read at each window's last
    frame, for the contact bones only."""

    def __init__(
        self,
        skeleton,
        positions,
        pins,
        frames: int,
        fps: float,
        window: int,
        overlap: int,
        ease: int,
        up,
        tol: float,
        ik_steps: int,
    ):
        self.skeleton, self.positions, self.pins = skeleton, positions, pins
        self.n, self.fps = frames, fps
        self.window, self.overlap, self.ease, self.up = window, overlap, ease, up
        self.tol, self.ik_steps = tol, ik_steps
        self.bones = contact_bones(skeleton)
        self.frames, self.solved = _layout(window, ease, len(self.bones))
        # the coarsest cell about a third of the ease (edit's default), its count a multiple of
        # a power of two just covering the frames, so the finest lattice (cells doubling up to
        # one per frame) is no larger than it must be and the same for every window
        doublings = max(0, math.floor(math.log2(ease / 3.0)))
        self.base = math.ceil((self.frames - 1) / 2**doublings)
        self.converged, self.runs, self.compiled = True, 0, 0

    def windows(self) -> list[tuple[int, int]]:
        return [
            (s, min(s + self.window, self.n))
            for s in _window_starts(self.n, self.window, self.overlap)
        ]

    def solve(self, s: int, stop: int, pose: Pose):
        """`(root (m, 3), rotations (m, bones, 4))` of frames `s..stop` held, from their input
        `pose` (numpy arrays)."""
        sk, e = self.skeleton, self.ease
        local = [
            Pin(p.bone, (max(p.frames[0], s) - s, min(p.frames[1], stop) - s), p.position, p.ease)
            for p in self.pins
            if p.frames[0] < stop and p.frames[1] > s
        ]
        root, rot = np.asarray(pose.root_position), np.asarray(pose.rotations)
        if not local:
            return root, rot
        idx = np.concatenate([np.arange(stop - s), np.full(self.frames - (stop - s), stop - s - 1)])
        trans = pose.translations
        sub = Pose(root[idx], rot[idx], None if trans is None else np.asarray(trans)[idx])
        have = int(_support(self.frames, local, e).sum())
        dummies, at = [], self.window + e + 3
        for k, name in enumerate(self.bones):
            length = 1 + (self.solved - 5 * len(self.bones) - have if k == 0 else 0)
            still = tuple(float(x) for x in self.positions[stop - 1, sk.index(name)])
            dummies.append(Pin(name, (at, at + length), still, ease=3.0))
            at += length + 5
        before_edit = compilations()
        result = edit(
            sk,
            Motion(sub, self.fps),
            local + dummies,
            ease=float(e),
            keep_ends=False,  # a window's ends are the clip's only at its first and last
            up_axis=self.up,
            base_cells=self.base,
            tol=self.tol * self.up.height,
            ik_steps=self.ik_steps,
        )
        self.converged &= result.report.converged
        self.runs += 1
        self.compiled += compilations() > before_edit
        done = result.motion.pose  # sliced on the host: on the device it compiles per length
        return (
            np.asarray(done.root_position, root.dtype)[: stop - s],
            np.asarray(done.rotations, rot.dtype)[: stop - s],
        )


def edited(skeleton, motion, after_pos, contacts, pins, before, up, edits) -> CleanupResult:
    """The result of the window edits (whole or streamed) from the cleaned motion's positions
    `after_pos`: its skate after, and the edits' figures."""
    after = foot_skate(skeleton, after_pos, contacts, up.axis)
    return CleanupResult(
        motion,
        contacts,
        pins,
        before,
        after,
        up.height,
        up.axis,
        edits.converged,
        edits.runs,
        edits.compiled,
    )


def crossfade(prev_root, prev_rot, new_root, new_rot):
    """A window's output from its first frame: its edit (`new_*`) cross-faded over the frames
    it shares with the windows before (`prev_*`, their output from this window's first frame
    on: empty where none is shared), then the edit alone."""
    shared = len(prev_root)
    if not shared:
        return new_root, new_rot
    w = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, shared + 1) / (shared + 1))
    r, q = _blend(prev_root, prev_rot, new_root[:shared], new_rot[:shared], w)
    return np.concatenate([r, new_root[shared:]]), np.concatenate([q, new_rot[shared:]])


def _problem(r: CleanupResult, name: str | None, options: dict, limb_excess: float) -> str:
    """What in one animation's result falls short (empty when nothing does): not converged,
    a knee bent through straight where the input's is not, or a leg joint turning faster
    than `limb_excess` times its bound (twice the input's fastest plus what the plants ask).
    """
    what = []
    if not r.converged:
        what.append(
            f"not converged (a contact bone misses its point by {r.miss:.3g} heights; "
            f"tolerance {options['tol']:.3g})"
            if options["method"] == "legs"
            else f"not converged (a window's edit missed its pins' tolerance {options['tol']:.3g})"
        )
    legs = r.legs
    if legs is not None and legs.flips:
        worst = max(legs.limbs, key=lambda f: f.flips)
        what.append(
            f"a knee bent through straight where the input's is not ({legs.flips} frame(s); "
            f"{worst.limb[1]} {worst.flips})"
        )
    if legs is not None and legs.excess > limb_excess:
        worst = max(legs.limbs, key=lambda f: f.speed / max(f.speed_bound, 1e-12))
        what.append(
            f"{worst.limb[1]} turns at {np.degrees(worst.speed):.1f} deg/frame, "
            f"{legs.excess:.2f} times its bound of {np.degrees(worst.speed_bound):.1f} "
            f"(twice the input's {np.degrees(worst.speed_input):.1f} plus what the plants "
            f"ask; the limit is {limb_excess:g} times)"
        )
    return ((f"{name}: " if name else "") + "; ".join(what)) if what else ""


def _leg_entries(legs: LimbFigures | None) -> dict:
    """The index's figures of the legs (`CleanupResult.legs`): knee frames bent through
    straight where the input's are not, the fastest leg joint and the input's (degrees per
    frame) and the largest ratio of a joint's speed to its bound (at most 1 when natural)."""
    if legs is None:
        return dict.fromkeys(
            ("knee_flips", "leg_speed_deg", "leg_speed_input_deg", "leg_speed_excess")
        )
    return {
        "knee_flips": legs.flips,
        "leg_speed_deg": round(float(np.degrees(legs.speed)), 4),
        "leg_speed_input_deg": round(float(np.degrees(legs.speed_input)), 4),
        "leg_speed_excess": round(legs.excess, 4),
    }


def check_options(method: str, window: int, overlap: int) -> None:
    """A `ValueError` for a method, window or overlap `cleanup_clip` cannot run."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if window < 16:
        raise ValueError(f"window must be at least 16 frames, got {window}")
    if not 0 <= overlap < window // 2:
        raise ValueError(f"overlap must be in 0..{window // 2 - 1} frames, got {overlap}")


def untouched(motion, contacts, before, up) -> CleanupResult:
    """The result for a clip with nothing to hold: the input, its skate as it was."""
    return CleanupResult(
        motion, contacts, [], before, before.copy(), up.height, up.axis, True, 0, 0
    )


def held(
    skeleton, motion, after_pos, contacts, pins, before, up, tol, compiled, unreachable
) -> CleanupResult:
    """The result of the leg solve (whole or streamed) from the cleaned motion's positions
    `after_pos`: its skate after, and how far the contact bones miss their points."""
    after = foot_skate(skeleton, after_pos, contacts, up.axis)
    miss = contact_miss(skeleton, after_pos, contacts, pins) / up.height
    return CleanupResult(
        motion,
        contacts,
        pins,
        before,
        after,
        up.height,
        up.axis,
        miss <= tol,
        0,
        compiled,
        unreachable,
        miss,
    )


def _hold_with_legs(skeleton, motion, pose, positions, world_rot, contacts, pins, up, e):
    """`method="legs"`: the cleaned motion, whether the leg solve compiled, and the (frame,
    leg) rows left out of reach."""
    inp = pose(slice(None))
    rot = np.asarray(inp.rotations)
    trans = None if inp.translations is None else np.asarray(inp.translations, np.float64)
    root = np.asarray(inp.root_position)
    before_compiles = compilations()
    new_root, legs, changed, unreachable = hold_plants(
        skeleton, root, rot, trans, positions, world_rot, pins, contacts, e, up.axis
    )
    unreachable = int(unreachable.sum())
    compiled = int(compilations() > before_compiles)
    out_rot, out_root = rot.copy(), root.copy()
    out_trans = None if inp.translations is None else np.array(inp.translations)
    mover = leg_mover(skeleton, motion)
    apply_legs(out_rot, out_root, new_root, legs, changed, 0, out_trans, mover)
    return Motion(Pose(out_root, out_rot, out_trans), motion.fps), compiled, unreachable


def apply_legs(rot, root, new_root, legs, changed, start: int, trans=None, mover=None) -> None:
    """Write the leg solve's frames `start .. start + len(rot)` into `rot` and `root` (a
    clip's, or one chunk of it), where `changed`.

    With `mover` (`leg_mover`'s moving root below static bones) the root's lowering goes into
    that bone's translation in `trans`, turned into its static parent's frame, and `root` (a
    static bone's) is left as it is."""
    sl = slice(start, start + len(rot))
    rows = np.flatnonzero(changed[sl])
    if not len(rows):
        return
    for bone, q in legs.items():
        rot[rows, bone] = q[sl][rows].astype(rot.dtype)
    if mover is None:
        root[rows] = new_root[sl][rows].astype(root.dtype)
        return
    bone, inv = mover
    if trans is None:
        return  # the moving root has no translation to lower: the legs only
    drop = new_root[sl][rows] - np.asarray(root[rows], np.float64)
    local = np.asarray(trans[rows, bone], np.float64) + _npquat.rotate(inv, drop)
    trans[rows, bone] = local.astype(trans.dtype)


def leg_mover(skeleton, motion: Motion):
    """`(bone, inverse rotation of its static parent)` of the clip's moving root when static
    bones lie above it (the leg solve lowers that bone, never a static one), else None."""
    frame = moving_root(skeleton, motion)
    if frame.is_identity:
        return None
    return frame.bone, _npquat.conjugate(frame.static_rotation(motion))


_COMPILED = [0]


def _output(clip: Clip, animation: str | None, out_dir: Path) -> tuple[str, Path]:
    """A cleaned animation's output, relative and under `out_dir` (its folder made): a BVH
    clip's own name, else `output_name`'s (`animation`: of a file of several)."""
    if animation is None and clip.rel.lower().endswith(".bvh"):
        rel = clip.rel
    else:
        rel = output_name(clip.rel, animation, ".bvh")
    path = Path(out_dir) / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    return rel, path


class Cleanup:
    """The `batch cleanup` job: every clip with its feet held still on their contacts
    (`cleanup_clip`), written as BVH mirroring the library (`walks/a.bvh` -> `walks/a.bvh`;
    other formats and files of several animations get `.bvh` appended, as `output_name`
    says). The manifest and `index.json` list per clip its contacts and skate before and
    after (file units and standing heights); the summary sums them.

    **Arguments:** as `cleanup_clip`, and `chunk`: a BVH file is read `chunk` frames at a
    time and its output written as it is computed (`cleanup_stream`), so a long take's memory
    is its legs' and feet's columns, not the whole clip; other formats load the clip whole;
    `limb_excess`: a clip whose leg joints turn faster than this many times their bound
    (`LimbFigures.excess`), or whose knees bend through straight where the input's do not,
    is flagged (named in the summary; the run exits non-zero), its output written all the
    same.
    """

    name = "cleanup"

    @staticmethod
    def programs() -> int:
        """Clip solves in this process so far that compiled: window edits of `"edit"` (one set
        of edit programs per rig and window layout) and the leg solve of `"legs"` (one program
        per process, whatever the rig); measured with `compilations`, not assumed."""
        return _COMPILED[0]

    def __init__(
        self,
        *,
        window: int = WINDOW,
        overlap: int = OVERLAP,
        ease: float = EASE,
        tol: float = TOL,
        ik_steps: int = 5,
        method: str = "legs",
        chunk: int = CHUNK,
        limb_excess: float = LIMB_EXCESS,
    ):
        if chunk < 1:
            raise ValueError(f"chunk must be a positive number of frames, got {chunk}")
        self.chunk = int(chunk)  # not a setting: the output is the same for every chunk
        check_options(method, window, overlap)
        if not (ease >= 0 and math.isfinite(ease)):
            raise ValueError(f"ease must be a non-negative number of seconds, got {ease}")
        if ik_steps < 1:
            raise ValueError(f"ik_steps must be at least 1, got {ik_steps}")
        self.options = dict(window=int(window), overlap=int(overlap), ease=float(ease))
        if not tol > 0:
            raise ValueError(f"tol must be a positive fraction of the height, got {tol}")
        self.options.update(tol=float(tol), ik_steps=int(ik_steps), method=method)
        if not (limb_excess > 0 and math.isfinite(limb_excess)):
            raise ValueError(f"limb_excess must be a positive number, got {limb_excess}")
        self.limb_excess = float(limb_excess)

    def settings(self) -> dict:
        return dict(self.options, limb_excess=self.limb_excess)

    def load(self, clip: Clip):
        """What `run_clip` takes: a BVH, `.ikf` or glTF file opened to be read in chunks
        (`iter_bvh`, `iter_ikf`, `iter_gltf`; `open_chunks`)."""
        return open_chunks(clip.path, self.chunk)

    def run_clip(self, character, clip: Clip, out_dir: Path) -> Outcome:
        from ..io import save_bvh

        streams = chunked_animations(character, clip.rel)
        if streams is not None:
            from ._stream import cleanup_stream  # it builds on this module

            several, done = len(streams) > 1, []
            for name, stream in streams.items():
                rel, path = _output(clip, name if several else None, out_dir)
                r = cleanup_stream(stream, path, **self.options)
                done.append((rel, name, stream.num_frames, r))
            return self._outcome(done, character)
        if not character.animations:
            raise ValueError(f"{clip.rel} has no motion, only a rest pose")
        several = len(character.animations) > 1
        sk = character.skeleton
        done = []
        for name, motion in character.animations.items():
            r = cleanup_clip(sk, motion, **self.options)
            rel, path = _output(clip, name if several else None, out_dir)
            save_bvh(path, sk, r.motion)
            done.append((rel, name, motion.num_frames, r))
        return self._outcome(done, character)

    def _outcome(self, done, character) -> Outcome:
        """The `Outcome` of a clip's animations `done`: `(output, animation, frames,
        CleanupResult)` each."""
        outputs, frames, motions = [], 0, []
        metrics = {"contacts": 0.0, "skate before (heights)": 0.0, "skate after (heights)": 0.0}
        for rel, name, num_frames, r in done:
            _COMPILED[0] += r.compiled
            outputs.append(rel)
            frames += num_frames
            worst = float(r.after.max() / r.height) if len(r.after) else 0.0
            motions.append(
                {
                    "animation": name,
                    "frames": num_frames,
                    "contacts": len(r.contacts),
                    "skate_before": round(r.skate_before, 6),
                    "skate_after": round(r.skate_after, 6),
                    "skate_before_heights": round(r.skate_before / r.height, 6),
                    "skate_after_heights": round(r.skate_after / r.height, 6),
                    "worst_contact_after_heights": round(worst, 6),
                    "height": round(r.height, 6),
                    "converged": r.converged,
                    "windows": r.windows,
                    "windows_compiled": r.compiled,
                    "method": self.options["method"],
                    "legs_unreachable": r.unreachable,
                    "penetration_heights": round(r.penetration, 6),
                    "worst_miss_heights": round(r.miss, 6),
                    **_leg_entries(r.legs),
                }
            )
            metrics["contacts"] += len(r.contacts)
            metrics["skate before (heights)"] += r.skate_before / r.height
            metrics["skate after (heights)"] += r.skate_after / r.height
            metrics["clips not converged"] = metrics.get("clips not converged", 0.0) + (
                not r.converged
            )
        bones = character.skeleton.num_bones
        several = len(done) > 1
        problems = [
            _problem(r, name if several else None, self.options, self.limb_excess)
            for _, name, _, r in done
        ]
        return Outcome(
            outputs,
            frames,
            metrics,
            info={"bones": bones, "motions": motions},
            problems=[p for p in problems if p],
        )
