"""Foot plants held by closed-form leg IK: `batch cleanup`'s `method="legs"`.

The whole-body edit (`method="edit"`) solves every constrained frame at every level of its
multilevel fit; for foot skate, where only the legs need to move and each by a fraction of a
foot, that is far more than the job needs. Here each leg `(upper, lower, foot)` is solved per
frame in closed form (`two_bone`, paper eq. 4), after its foot's target has been eased in
time:

- **Targets.** Each contact bone (a foot, its first toe) is held over its own contact runs
  (`detect_contacts`' runs of that bone, joined across gaps shorter than the ease) at its
  plant's point `P` (`plant_pins`). A run `[a, b)` has the weight `s(t)`: 1 on it, falling to 0
  over `ease` frames either side with the quintic smoothstep `x^3 (10 - 15 x + 6 x^2)`, so it is
  nonzero only on frames `edit` would change (`a - ease < t < b - 1 + ease`). `p` is the
  bone's input path and `anchor` the path at the run's nearer end (inside the run, the
  target is `P` itself). Easing in, the target is `p + s (P - anchor) + s^3 (anchor - p)`: the
  bone keeps its own approach, shifted by the small offset `P - anchor`, and is drawn onto its
  end position only late (`s^3`), so a landing foot is not pulled towards the ground early,
  and it arrives with zero velocity, matching the hold. Easing out, the target is `p + s (P -
  anchor)`: the bone's own motion from where it was held, `p - anchor`, kept whole, carried
  by a correction that fades to zero. A contact ends where its bone starts to rise, so that
  motion is the heel's rise about a held toe, or a toe's push-off; scaled down near the
  run's end (as a factor `1 - s^3` would), the rise would be flattened over the whole ease.
  The target leaves the hold at the input's own speed there, which the input's foot has too.
  Weights of runs closer than two eases add, normalised where they pass 1.
- **Foot and toe together.** A bone not held follows the other rigidly: the foot turns about a
  held toe as the heel lifts, the toe rides on a held foot. Where both are held the foot turns
  (smallest arc) so its toe points at the toe's target, and the ankle's target moves onto the
  sphere of the foot's length about it, so a held toe is met exactly; by the share of the toe's
  weight the foot's lacks, so a held foot stays on its point while its toe eases out.
- **Reach.** A target beyond a leg's reach (its straightest in the input, at most 0.9995 of
  thigh plus shin) lowers the root: the least lowering each frame needs, made a smooth curve
  that is at least the need (`root_drop`) and faded with the weights, so it is zero wherever
  no weight acts. A leg not held at such a frame is solved back onto its input foot position.
  A knee the input bends a little past straight passes back through straight as it is asked
  to bend further (`two_bone`), falling short of targets that ask for between once and 1.5
  times its input bend; where the smoothed lowering puts a fully weighted row there, the
  root is lowered on (the lowering recomputed, at most `BAND_PASSES` times) until that knee
  bends the hinge's way by 1.5 times its input bend, where it meets the target again.
- **The solve.** The rest of the body is the input's, so each leg's frame is independent: one
  vmapped closed form over every (frame, leg) row of the frames with a nonzero weight, in
  fixed chunks, so it compiles once per process whatever the rig. The knee's hinge is the
  frame's own bend plane drawn towards the clip's mean bend plane (in the thigh's frame,
  where a knee's hinge is fixed) as far as the clip's planes agree with it (`hinge_axis`,
  `trust` of `LegStats.agreement`: a knee whose every frame bends in one plane bends about
  it), the rest pose's for a leg that never bends; the knee bends the way that hinge says, so
  a knee straight at heel strike, with the root lowered, bends the way the leg bends. That
  hinge turns no faster than half a turn over the ease (`_steady`): where the input's knee
  passes through straight while the solve keeps it bent (a rig whose knee is no hinge, its
  bend plane's normal reversing from one frame to the next), the solved knee swings round
  over the ease instead of snapping through in one frame.

Frames with every weight zero are the input bit for bit, and only the legs' bones and the
root's height change. Where lowering the root cannot bring a target in reach (a horizontal
shortfall), the leg is straight and aimed at it; such rows are counted.
"""

from __future__ import annotations

import bisect
import functools

import numpy as np

from .. import _npquat as nq

__all__ = [
    "hold_plants",
    "leg_figures",
    "leg_stream",
    "Holds",
    "leg_stats",
    "LegStats",
    "merged_runs",
    "plant_weights",
    "root_drop",
    "smoothstep",
    "window_margin",
]

CHUNK = 2048  # (frame, leg) rows per call: one compiled shape for every clip and rig
# a knee passing back through straight may fall short of its target by this fraction of the
# leg's length (thigh plus shin) before the root is lowered further for it: a tenth of a
# millimetre on a metre's leg; on a leg half the standing height, a tenth of `batch
# cleanup`'s tolerance
BAND_SHORT = 1e-4
BAND_PASSES = 4  # lowerings for such knees, each after the smoothing of the one before


def window_margin(ease: int) -> int:
    """Frames either side of a window of a clip that `hold_plants` reads for the window's
    frames to be the whole clip's: two eases, and the spread of `root_drop` again for its
    first lowering and each further one for a knee bent past straight (`BAND_PASSES`)."""
    return 2 * ease + (BAND_PASSES + 1) * 4 * max(1, (ease - 1) // 4)


def smoothstep(x: np.ndarray) -> np.ndarray:
    """`x^3 (10 - 15 x + 6 x^2)` on [0, 1]: 0 and 1 at the ends, with zero first and second
    derivatives there."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


def plant_weights(frames: int, plant: tuple[int, int], ease: int, start: int = 0) -> np.ndarray:
    """`s(t)` of one plant `[a, b)`: 1 on it, eased to 0 over `ease` frames either side, at
    the frames `start .. start + frames`."""
    a, b = plant
    t = np.arange(start, start + frames, dtype=np.float64)
    before = smoothstep(1.0 - (a - t) / ease)
    after = smoothstep(1.0 - (t - (b - 1)) / ease)
    return np.where(t < a, before, np.where(t > b - 1, after, 1.0))


@functools.cache
def _program():
    import jax
    import jax.numpy as jnp

    from .. import _xla, quat
    from ..solvers._limb import FALLBACK_BLEND, hinge_axis, trust, two_bone

    def row(parent_rot, upper_pos, q_upper, q_lower, a, b, target, fallback, agreement, goal):
        blend, guard = trust(agreement)
        hinge = hinge_axis(a, quat.rotate(q_lower, b), fallback, jnp.maximum(blend, FALLBACK_BLEND))
        zero = target[0] * 0
        new_upper, new_lower, ok = two_bone(
            parent_rot, upper_pos, q_upper, q_lower, a, b, target, zero, hinge, guard
        )
        lower_world = quat.multiply(quat.multiply(parent_rot, new_upper), new_lower)
        foot = quat.multiply(quat.conjugate(lower_world), goal)
        return new_upper, new_lower, foot, ok

    return _xla.jit(jax.vmap(row))


def leg_chains(skeleton) -> list[tuple[int, int, int]]:
    """`(upper, lower, foot)` bone indices of each leg `guess_limbs` finds."""
    from ..solvers import guess_limbs
    from ..solvers._limb import limb_chain

    limbs = guess_limbs(skeleton)
    return [limb_chain(skeleton, leg) for leg in (limbs.left_leg, limbs.right_leg) if leg]


def leg_stream(skeleton):
    """A `LimbStream` of the legs `leg_chains` finds: their figures over a clip streamed
    block by block."""
    from ..editing._limbs import LimbStream

    return LimbStream(skeleton, leg_chains(skeleton))


def leg_figures(skeleton, before_world, after_world):
    """The legs' figures over a whole clip (`LimbStream`'s, so a streamed clip's are the
    same), from the world `(rotations, positions)` of the input and the cleaned motion:
    knees bent through straight where the input's are not (`flips`), and the joints' speed
    against twice the input's plus what the plants ask (`excess`)."""
    stream = leg_stream(skeleton)
    before = stream.pick(*before_world)
    stream.add_input(before)
    stream.add(before, stream.pick(*after_world))
    return stream.figures()


def rest_hinges(skeleton) -> list[np.ndarray]:
    """Each leg's hinge (thigh frame) from the rest pose, as `leg_chains` orders the legs: the
    fallback of a clip whose knees never bend (zero where the rest pose says nothing)."""
    from ..solvers import guess_limbs

    limbs = guess_limbs(skeleton)
    out = []
    for name in ("left_leg", "right_leg"):
        if getattr(limbs, name):
            h = limbs.hinge(name)
            out.append(np.zeros(3) if h is None else np.asarray(h, np.float64))
    return out


class BoneColumns:
    """Some bones' columns of a `(frames, bones, k)` array, indexed as it is for one bone
    (`a[rows, bone]`, `a[rows, bone, component]`) or a list of bones, with its `shape`: what
    the leg solve, the contacts and the skate read of a clip streamed from its file, so that
    only the legs' and feet's columns are kept, not every bone's."""

    def __init__(self, frames: int, bones: int, columns: dict[int, np.ndarray]):
        self.columns = columns
        k = next(iter(columns.values())).shape[1:] if columns else (0,)
        self.shape = (frames, bones, *k)

    def __getitem__(self, key):
        rows, bone, *rest = key
        if isinstance(bone, list | tuple | np.ndarray):
            return np.stack([self[(rows, int(b), *rest)] for b in bone], axis=1)
        try:
            col = self.columns[int(bone)]
        except KeyError:
            raise KeyError(f"bone {bone} is not among the columns kept") from None
        out = col[rows]
        return out[..., rest[0]] if rest else out


def _eased(s: np.ndarray, point: np.ndarray, path: np.ndarray, run, start: int = 0) -> np.ndarray:
    """The displacement `(frames, 3)` at frames `start .. start + len(s)` taking `path` (the
    whole clip's) onto `point` over `run` with weight `s`: `s (point - anchor)`, `anchor` the
    path's own position at the run's nearer end (its own position inside the run, where this
    is `point - path`), plus `s^3 (anchor - path)` before the run only (a landing bone drawn
    onto its anchor late, arriving still); after the run the bone's own motion from its
    anchor is kept whole (the module's docstring)."""
    t = np.arange(start, start + len(s))
    anchor = np.asarray(path[np.clip(t, run[0], run[1] - 1)], np.float64)
    here = np.asarray(path[start : start + len(s)], np.float64)
    land = np.where(t < run[0], s * s * s, 0.0)
    return s[:, None] * (point - anchor) + land[:, None] * (anchor - here)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _mean_hinge(cross: np.ndarray, scale: float) -> np.ndarray:
    """The clip's bend-plane normal in the thigh's frame from `a x b` of every frame (the sum,
    which weights the clearly bent ones), unit, or zero for a leg that never bends; `scale`
    is `max |a| * max |b|` over the clip."""
    c = cross.sum(axis=0)
    n = np.linalg.norm(c)
    return c / n if n > 1e-9 * max(1.0, scale) else c * 0


class LegStats:
    """What the leg solve needs of a leg over the whole clip, gathered a block of frames at a
    time (`add`), so a streamed clip can be solved window by window: the straightest the
    input's leg is (`|hip - foot| / (|a| + |b|)`, at most) and the bend-plane normal
    (`_mean_hinge`), from the same per-frame values whatever the blocks."""

    def __init__(self):
        self.ratio = 0.0
        self.cross: list[np.ndarray] = []
        self.a_max = self.b_max = 0.0

    def add(self, hip, foot_pos, a, b, b_rot) -> None:
        """A block's hip and foot positions, thigh `a`, shin `b` and the shin turned by the
        knee `b_rot`."""
        longest = np.linalg.norm(a, axis=-1) + np.linalg.norm(b, axis=-1)
        own = np.linalg.norm(hip - foot_pos, axis=-1)
        if len(own):
            self.ratio = max(self.ratio, float(np.max(own / longest)))
            self.a_max = max(self.a_max, float(np.abs(a).max()))
            self.b_max = max(self.b_max, float(np.abs(b_rot).max()))
        self.cross.append(np.cross(a, b_rot))

    @property
    def straightest(self) -> float:
        return min(0.9995, self.ratio)

    def hinge(self) -> np.ndarray:
        cross = self.cross[0] if len(self.cross) == 1 else np.concatenate(self.cross)
        return _mean_hinge(cross, self.a_max * self.b_max)

    @property
    def agreement(self) -> float:
        """`|sum a x b| / sum |a x b|`: 1 for a knee that bends in one plane of the thigh's
        frame, near 0 for one whose planes go every way (from the same per-frame values,
        summed in the same order, whatever the blocks they came in)."""
        cross = self.cross[0] if len(self.cross) == 1 else np.concatenate(self.cross)
        spread = float(np.linalg.norm(cross, axis=-1).sum())
        if not spread > 0:
            return 0.0
        return min(1.0, float(np.linalg.norm(cross.sum(axis=0))) / spread)


def _links(offsets, translations, n: int):
    def link(bone):
        return np.broadcast_to(
            offsets[bone] if translations is None else translations[:, bone], (n, 3)
        )

    return link


def leg_stats(skeleton, rotations, translations, positions, stats=None) -> list[LegStats]:
    """Each leg's `LegStats` over the frames given (added to `stats`, from earlier blocks)."""
    legs = leg_chains(skeleton)
    stats = [LegStats() for _ in legs] if stats is None else stats
    n = rotations.shape[0]
    link = _links(np.asarray(skeleton.offsets, np.float64), translations, n)
    for st, (upper, lower, foot) in zip(stats, legs, strict=True):
        hip = positions[:, upper].astype(np.float64)
        a, b = link(lower), link(foot)
        st.add(hip, positions[:, foot], a, b, nq.rotate(rotations[:, lower], b))
    return stats


def merged_runs(runs, gap: int, path=None, near: float = 0.0) -> list[tuple[int, int]]:
    """Runs `(start, stop)` closer than `gap` frames joined into one; with `path (frames,
    3)`, only where it moves at most `near` from the one run's last frame to the next one's
    first (a foot that lifts for a frame or two is still planted; one that jumps there, at a
    cut between takes or a glitch, is not)."""
    out: list[tuple[int, int]] = []
    for a, b in runs:
        if (
            out
            and a - out[-1][1] < gap
            and (path is None or np.linalg.norm(path[a] - path[out[-1][1] - 1]) <= near)
        ):
            out[-1] = (out[-1][0], b)
        else:
            out.append((a, b))
    return out


def _own_runs(skeleton, contacts, frames: int, ease: int) -> dict[int, list[tuple[int, int]]]:
    """Each contact bone's own contact runs, runs less than `ease` frames apart joined (as
    `plant_pins` joins a plant's)."""
    from ..editing._constraints import true_runs

    masks: dict[int, np.ndarray] = {}
    index = {name: k for k, name in enumerate(skeleton.names)}
    for c in contacts:
        m = masks.setdefault(index[c.bone], np.zeros(frames, bool))
        m[c.frames[0] : c.frames[1]] = True
    return {b: merged_runs(true_runs(m), max(1, ease)) for b, m in masks.items()}


class Holds:
    """Each contact bone's held runs: its own contact runs (joined across gaps shorter than
    the ease) inside each of its plants, with the plant's point, in frame order; computed
    once per clip, so a window of it picks its runs by bisection, not by a pass over them all.
    """

    def __init__(self, skeleton, pins, contacts, frames: int, ease: int):
        runs = _own_runs(skeleton, contacts, frames, ease)
        self.bones: dict[int, list[tuple[tuple[int, int], np.ndarray]]] = {}
        for pin in pins:
            bone = skeleton.index(pin.bone)
            a, b = pin.frames
            point = np.asarray(pin.position, np.float64)
            found = self.bones.setdefault(bone, [])
            for ra, rb in runs.get(bone, []):
                if ra < b and rb > a:  # the bone's own contact inside this plant
                    found.append(((max(ra, a), min(rb, b)), point))
        for found in self.bones.values():
            found.sort(key=lambda x: x[0])
        self._ends = {b: [r[1] for r, _ in f] for b, f in self.bones.items()}
        self._starts = {b: [r[0] for r, _ in f] for b, f in self.bones.items()}

    def near(self, bone: int, start: int, stop: int, ease: int):
        """The held runs of `bone` whose weight reaches frames `start .. stop` (nonzero on
        `(a - ease, b - 1 + ease)` for a run `[a, b)`), in frame order."""
        if bone not in self.bones:
            return []
        # held runs of one bone do not overlap, so their ends are in order with their starts
        lo = bisect.bisect_right(self._ends[bone], start - ease)
        hi = bisect.bisect_left(self._starts[bone], stop + ease)
        return self.bones[bone][lo:hi]


def _box(x: np.ndarray, w: int, op) -> np.ndarray:
    """`op` (np.max or np.mean) over the `2 w + 1` frames centred on each frame, the ends
    padded with the end values (zeros would pull an average at a clip's end below the need
    there)."""
    from numpy.lib.stride_tricks import sliding_window_view

    padded = np.pad(x, w, mode="edge")
    return op(sliding_window_view(padded, 2 * w + 1), axis=-1)


def root_drop(need: np.ndarray, ease: int) -> np.ndarray:
    """A C1 curve `>= need` at every frame: the largest need within `2 w` frames, averaged
    twice over `2 w + 1` frames (`w = max(1, (ease - 1) // 4)`), so it spreads at most
    `4 w` frames past the frames that need it (`ease - 1` for an ease of 5 frames or more;
    the caller fades it with the contacts' weights, which bounds it by the ease anyway). It
    cannot fall below the need: the first average at a frame within `w` of `t` is over maxima
    that each include `t`, and the second average at `t` is over such frames only."""
    if not np.any(need > 0):
        return np.zeros_like(need)
    w = max(1, (ease - 1) // 4)
    return _box(_box(_box(need, 2 * w, np.max), w, np.mean), w, np.mean)


def _solve_hinges(a, b_rot, fallback, agreement) -> np.ndarray:
    """The hinge each row's solve bends about (`hinge_axis` with the blend `trust` gives),
    in numpy: the bend plane's normal, drawn to `fallback` near straight."""
    from ..solvers._limb import FALLBACK_BLEND, STRAIGHT

    g = np.asarray(agreement, np.float64) ** 8
    blend = np.maximum(np.sin(np.radians(10.0)) * g / (1.0 - g + 1e-3), FALLBACK_BLEND)
    c = np.cross(a, b_rot)
    au = _unit(a)
    f = fallback - np.sum(fallback * au, axis=-1, keepdims=True) * au
    nf = np.linalg.norm(f, axis=-1, keepdims=True)
    fu = f / np.where(nf > 1e-6, nf, 1.0)
    ab = np.linalg.norm(a, axis=-1) * np.linalg.norm(b_rot, axis=-1)
    sine = np.linalg.norm(c, axis=-1) / np.where(ab > 0, ab, 1.0)
    fade = np.square(np.maximum(0.0, 1.0 - np.square(sine / (2.0 * blend))))
    w = np.where(nf[:, 0] > 1e-6, blend * ab * fade, 0.0)
    ramp = np.clip(sine / STRAIGHT - 1.0, 0.0, 1.0)
    return _unit(c * ramp[:, None] + (w[:, None] * fu))


def _steady(hinge: np.ndarray, a: np.ndarray, frames: np.ndarray, span: int) -> np.ndarray:
    """`hinge (rows, 3)` (unit, rows in frame order) turned no faster than half a turn over
    `span` frames: each row's hinge is the last of `span` steps from the hinge `span` frames
    before it (or its run's first, across a gap in `frames`), each step turning towards that
    frame's own hinge by at most `pi / span` (about their common normal; about the thigh `a`
    for opposite ones). A knee whose input passes through straight while the solve keeps it
    bent (its plane's normal reversing from one frame to the next) then swings round over
    `span` frames instead of snapping through in one; a hinge that turns slower is kept
    exactly. Each row depends on the `span` frames before it only, so a window of a clip
    gives the whole clip's rows."""
    n = len(hinge)
    if n < 2 or span < 1:
        return hinge
    starts = np.flatnonzero(np.r_[True, np.diff(frames) != 1])
    first = starts[np.searchsorted(starts, np.arange(n), side="right") - 1]
    step = np.pi / span
    state = hinge[np.maximum(first, np.arange(n) - span)]
    for j in range(span - 1, -1, -1):
        want = hinge[np.maximum(first, np.arange(n) - j)]
        cos = np.clip(np.sum(state * want, axis=-1), -1.0, 1.0)
        angle = np.arccos(cos)
        axis = np.cross(state, want)
        size = np.linalg.norm(axis, axis=-1, keepdims=True)
        axis = np.where(size > 1e-9, axis / np.where(size > 1e-9, size, 1.0), _unit(a))
        t = np.minimum(angle, step)[:, None]
        turned = state * np.cos(t) + np.cross(axis, state) * np.sin(t)
        state = np.where((angle > step)[:, None], _unit(turned), want)
    return state


def _band_reach(a, b_rot, fallback, agreement, to_target, drop, up) -> np.ndarray:
    """Per row, NaN, or the distance from the hip that bends its knee the hinge's way by 1.5
    times the input's bend past straight where the solve (`two_bone`, which such a knee
    passes back through straight, continuously) falls short of the target `to_target` (from
    the input's hip) with the hip lowered by `drop`, by more than `BAND_SHORT` of the leg:
    rows whose input knee is bent the other way from the hinge (`_solve_hinges`) by less
    than the guard `trust` gives, asked to bend to between once and 1.5 times that."""
    from ..solvers._limb import SIDE_GUARD

    hinge = _solve_hinges(a, b_rot, fallback, agreement)
    guard = SIDE_GUARD + (np.radians(60.0) - SIDE_GUARD) * np.asarray(agreement) ** 8
    a_h, b_h = np.sum(a * hinge, axis=-1), np.sum(b_rot * hinge, axis=-1)
    a_p, b_p = a - a_h[:, None] * hinge, b_rot - b_h[:, None] * hinge
    rr = 2.0 * np.linalg.norm(a_p, axis=-1) * np.linalg.norm(b_p, axis=-1)
    base = np.sum(a * a, axis=-1) + np.sum(b_rot * b_rot, axis=-1) + 2.0 * a_h * b_h
    beta0 = np.arctan2(np.sum(hinge * np.cross(a_p, b_p), axis=-1), np.sum(a_p * b_p, axis=-1))
    back = (beta0 < 0) & (beta0 > -guard) & (rr > 0)
    d = np.linalg.norm(to_target + drop[:, None] * up, axis=-1)
    cos = (d * d - base) / np.where(rr > 0, rr, 1.0)
    beta = np.arccos(np.clip(cos, -1.0, 1.0))
    back0 = np.where(back, -beta0, 1.0)
    m = np.clip(4.0 * (beta - back0) / back0 - 1.0, -1.0, 1.0)
    reached = np.sqrt(np.maximum(base + rr * np.cos(m * beta), 0.0))
    longest = np.linalg.norm(a, axis=-1) + np.linalg.norm(b_rot, axis=-1)
    short = back & (np.abs(cos) <= 1.0) & (reached - d > BAND_SHORT * longest)
    bent = np.sqrt(np.maximum(base + rr * np.cos(1.5 * back0), 0.0))
    return np.where(short, bent, np.nan)


def _drop_needed(hip, target, reach, up) -> np.ndarray:
    """Per frame, the least lowering `d >= 0` of the hip along `up` that brings `target`
    within `reach` (lowering as far as helps when no lowering is enough)."""
    v = hip - target
    h = v @ up
    disc = h * h - np.sum(v * v, axis=-1) + reach * reach
    d = np.where(disc >= 0, h - np.sqrt(np.maximum(disc, 0.0)), h)
    return np.maximum(d, 0.0)


def hold_plants(
    skeleton,
    root,
    rotations,
    translations,
    positions,
    world_rot,
    pins,
    contacts,
    ease,
    up,
    *,
    start: int = 0,
    frames: int | None = None,
    paths: dict | None = None,
    stats: list[LegStats] | None = None,
    holds: Holds | None = None,
):
    """New root positions and leg rotations (float64) holding `pins` with the legs and a
    lowering of the root where a leg cannot reach.

    `root`, `rotations`, `translations` (or None) are the input's; `positions`, `world_rot` its
    world positions and rotations; `up` the up axis (0-2). The per-bone arrays may be
    `BoneColumns` holding only the bones read here: each leg's upper, lower and foot bones
    (rotations, translations), upper, foot and held toe (positions), foot and the upper's
    parent (world rotations). Returns `(root, legs, changed, unreachable)`: `legs` maps each
    leg bone to its new local rotations `(frames, 4)`, `changed (frames,)` marks the frames
    that differ, `unreachable (frames,)` counts the legs still out of reach at each frame.

    **A window of a clip.** The arrays may hold the frames `start .. start + len(root)` of a
    clip of `frames` frames; then `paths` gives the contact bones' positions over the whole
    clip and `stats` the legs' `leg_stats` over it. A frame's result depends on the frames
    within `ease` of it, so the frames of a window farther than that from its ends (or at the
    clip's ends) are what the whole clip gives, bit for bit; each further lowering for a knee
    bent past straight (the module's docstring) reaches as far again as `root_drop` spreads
    (`window_margin` frames either side cover them all).

    **Reach.** A leg reaches `|a| + |b|` (thigh and shin lengths) straight. A target is
    treated as reachable within `c (|a| + |b|)`, `c` the straightest the input's leg ever is
    (at most 0.9995: a knee is never locked straighter than the input locks it), or the input's
    own extension at that frame when larger. Where a target is out of that reach, the root
    is lowered (`root_drop`, smooth in time) until every leg's target is in it; the legs then
    solve from the lowered hips, and a leg with no plant at such a frame is solved back onto
    its input foot position, so no free foot moves.
    """
    n = rotations.shape[0]
    total_frames = n if frames is None else frames
    legs = leg_chains(skeleton)
    out = {b: np.array(rotations[:, b], np.float64) for leg in legs for b in leg}
    offsets = np.asarray(skeleton.offsets, np.float64)
    parents = skeleton.parents
    u = np.zeros(3)
    u[up] = 1.0
    link = _links(offsets, translations, n)
    if stats is None:
        stats = leg_stats(skeleton, rotations, translations, positions)

    def path(bone):  # the whole clip's (float32, as FK gives it)
        return positions[:, bone] if paths is None else paths[bone]

    here = slice(start, start + n)
    if holds is None:
        holds = Holds(skeleton, pins, contacts, total_frames, ease)
    plan = []  # per leg: (upper, lower, foot, target (n, 3), goal (n, 4), weight total (n,))
    for upper, lower, foot in legs:
        toes = [c for c in holds.bones if parents[c] == foot]
        toe = toes[0] if toes else None
        p_foot = positions[:, foot].astype(np.float64)
        p_toe = None if toe is None else np.asarray(path(toe)[here], np.float64)
        held = {}  # bone -> (weight (n,), displacement with weight (n, 3))
        for bone in (foot, toe):
            if bone is None or bone not in holds.bones:
                continue
            whole = path(bone)
            total, d = np.zeros(n), np.zeros((n, 3))
            own = []  # (run, its displacement there)
            for run, point in holds.near(bone, start, start + n, ease):
                # over the frames its weight reaches only (zero elsewhere): a clip's cost
                # grows with its runs, not with runs times frames
                lo, hi = max(start, run[0] - ease), min(start + n, run[1] + ease)
                w = plant_weights(hi - lo, run, ease, lo)
                total[lo - start : hi - start] += w
                step = _eased(w, point, whole, run, lo)
                d[lo - start : hi - start] += step
                a, b = max(run[0], start), min(run[1], start + n)
                if a < b:
                    own.append((a - start, b - start, step[a - lo : b - lo].copy()))
            d /= np.maximum(1.0, total)[:, None]
            # over its own contact a bone is on its point: the ease of a plant close by (one
            # less than two eases away, as across a cut between takes) blends only outside
            for lo, hi, step in own:
                d[lo:hi] = step
            held[bone] = (total, d)
        zero = (np.zeros(n), np.zeros((n, 3)))
        w_f, a_f = held.get(foot, zero)
        w_t, a_t = held.get(toe, zero)
        # a bone not held follows the other rigidly: the foot turns about a held toe as the
        # heel lifts, the toe rides on a held foot
        d_foot = a_f + (1.0 - np.minimum(1.0, w_f))[:, None] * a_t
        d_toe = a_t + (1.0 - np.minimum(1.0, w_t))[:, None] * a_f
        target = p_foot + d_foot
        goal = world_rot[:, foot].astype(np.float64)
        if p_toe is not None:
            toe_target = p_toe + d_toe
            # a held toe is met exactly when the ankle's target lies on the sphere of the
            # foot's length about the toe's target (a blend of the two targets need not):
            # the target moves onto it as far as the toe is held beyond the foot, all the
            # way when both are, not at all while a held foot's toe eases out
            length = np.linalg.norm(p_toe - p_foot, axis=-1, keepdims=True)
            on_sphere = toe_target - length * _unit(toe_target - target)
            wt, wf = np.minimum(1.0, w_t), np.minimum(1.0, w_f)
            both = 1.0 - wt * wf
            pull = np.where(wt >= 1.0, 1.0, wt * (1.0 - wf) / np.where(both > 0, both, 1.0))
            target = target + pull[:, None] * (on_sphere - target)
            turn = nq.arc(p_toe - p_foot, toe_target - target)
            goal = nq.multiply(turn, goal)
        plan.append((upper, lower, foot, target, goal, w_f + w_t))
    support = np.zeros(n, bool)
    for *_, total in plan:
        support |= total > 0
    if not support.any():
        return np.array(root, np.float64), out, support, np.zeros(n, np.int64)
    f = np.flatnonzero(support)
    rest = rest_hinges(skeleton)
    hinges = []  # per leg: the fallback and agreement of its rows f, and its shin there
    for (_, lower, foot, *_), st, rest_h in zip(plan, stats, rest, strict=True):
        a, b = link(lower), link(foot)
        mean = st.hinge()  # the clip's own; the rest pose's for a leg that never bends
        fallback = np.broadcast_to(mean if np.any(mean) else rest_h, (len(f), 3))
        agreement = np.full(len(f), st.agreement if np.any(mean) else 0.0)
        # the hinge turned no faster than half a turn over the ease: rows whose own hinge
        # turns faster bend about the steady one (an agreement of 1 makes the fallback the
        # hinge), the others are solved as they were
        b_rot = nq.rotate(np.asarray(rotations[f, lower], np.float64), b[f])
        own = _solve_hinges(a[f], b_rot, fallback, agreement)
        steady = _steady(own, a[f], f, ease)
        moved = np.sum(steady * own, axis=-1) < np.cos(1e-6)
        if moved.any():
            fallback = np.where(moved[:, None], steady, fallback)
            agreement = np.where(moved, 1.0, agreement)
        hinges.append((fallback, agreement, b_rot))
    need = np.zeros(n)
    for (upper, lower, foot, target, _, _), st in zip(plan, stats, strict=True):
        hip = positions[:, upper].astype(np.float64)
        longest = np.linalg.norm(link(lower), axis=-1) + np.linalg.norm(link(foot), axis=-1)
        own = np.linalg.norm(hip - positions[:, foot], axis=-1)
        reach = np.maximum(st.straightest * longest, own)
        need = np.maximum(need, np.where(support, _drop_needed(hip, target, reach, u), 0.0))
    # smooth and at least the need inside the plants, then faded with the plants' own
    # weights, so it is zero wherever no weight acts (frames there stay the input's); in the
    # ease frames, where targets near the input's own path, a leg may fall short of its target
    weight = np.minimum(1.0, sum(total for *_, total in plan))
    drop = root_drop(need, ease) * weight
    # a knee the input bends a little past straight falls short where it is asked to bend
    # to between once and 1.5 times that (it passes back through straight there): lowered
    # by the smoothing into that band, such a row is lowered on until its knee bends the
    # hinge's way by 1.5 times, once, where the whole lowering applies
    full = weight[f] >= 1.0
    for _ in range(BAND_PASSES):
        extra = np.zeros(n)
        for (upper, lower, _, target, *_), (fallback, agreement, b_rot) in zip(
            plan, hinges, strict=True
        ):
            hip = positions[f, upper].astype(np.float64)
            to = target[f] - hip
            band = _band_reach(link(lower)[f], b_rot, fallback, agreement, to, drop[f], u)
            rows = full & np.isfinite(band)
            if rows.any():
                g = f[rows]
                extra[g] = np.maximum(extra[g], _drop_needed(hip[rows], target[g], band[rows], u))
        if not np.any(extra > need):
            break
        need = np.maximum(need, extra)
        drop = root_drop(need, ease) * weight
    changed = support
    new_root = np.array(root, np.float64) - drop[:, None] * u
    args = [[] for _ in range(10)]
    for (upper, lower, foot, target, goal, _), (fallback, agreement, _) in zip(
        plan, hinges, strict=True
    ):
        par = parents[upper]
        parent_rot = world_rot[f, par] if par >= 0 else np.tile(nq.IDENTITY, (len(f), 1))
        a, b = link(lower), link(foot)
        hip = positions[f, upper] - drop[f, None] * u
        parts = (
            parent_rot,
            hip,
            rotations[f, upper],
            rotations[f, lower],
            a[f],
            b[f],
            target[f],
            fallback,
            agreement,
            goal[f],
        )
        for k, x in enumerate(parts):
            args[k].append(np.asarray(x, np.float32))
    args = [np.concatenate(x) for x in args]
    m = len(args[0])
    program = _program()
    results = [np.empty((m, 4), np.float32) for _ in range(3)] + [np.empty(m, bool)]
    for s in range(0, m, CHUNK):
        e = min(s + CHUNK, m)
        idx = np.minimum(np.arange(s, s + CHUNK), e - 1)  # the last chunk padded
        got = program(*(x[idx] for x in args))
        for r, g in zip(results, got, strict=True):
            r[s:e] = np.asarray(g)[: e - s]
    reached = results[3].copy()
    unreachable = np.zeros(n, np.int64)
    for k, (upper, lower, foot, *_, total) in enumerate(plan):
        sl = slice(k * len(f), (k + 1) * len(f))
        # a leg neither held nor lowered at a frame keeps its input rotations exactly
        moved = (total[f] > 0) | (drop[f] > 0)
        g = f[moved]
        out[upper][g], out[lower][g], out[foot][g] = (r[sl][moved] for r in results[:3])
        reached[sl] |= ~moved
        unreachable[f] += ~reached[sl]
    return new_root, out, changed, unreachable
