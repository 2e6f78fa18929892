"""How natural an edit leaves the two-bone limbs: figures measured in numpy on the world
transforms (FK) of the input and the edited motion, over a window of frames.

For each limb `(upper, lower, end)` (shoulder, elbow, wrist; hip, knee, ankle):

- **Speed.** The largest joint angular speed in the window, radians per frame: the angle
  between consecutive local rotations of the upper and lower bones, edited (`speed`) and
  input (`speed_input`). An edit that moves a limb has to turn it as fast as its target
  demands (`demand`): the angular rate, per frame, of the rotation that takes the input's
  upper-joint-to-end direction onto the edited one (in the upper bone's parent frame: the end
  as seen from the shoulder or hip), plus the rate of change of the bend's change or of the
  change of the upper bone's angle from that direction, whichever is faster. Both follow from
  the end's distance: the upper bone turns in the limb's plane by that angle's change (what
  `two_bone` turns it by), slower than the bend near straight but faster near folded (a
  forearm `l2` shorter than the upper arm `l1`, folded, turns the upper arm about `l2 / (l1 -
  l2)` times as fast as the elbow unfolds), and at a coarse frame rate a fold and unfold fall
  in a frame or two. A swivel that swings (the plane of the limb turning about its own axis,
  which no target asks for) shows as `speed` far above `2 speed_input + demand`.
- **Phases.** The middle joint's displacement from its input path, `d(t)`, is one bump under
  a reach: projected on its own direction of largest displacement it rises, then falls, once.
  `phases` counts the out-and-back phases of that projection (runs of frames beyond a quarter
  of the largest, on either side: a swing to the other side is a phase of its own), so a
  single bump gives 1 and an elbow that goes out to the side on the way in and back behind on
  the way out gives 2 (0: it did not move). `end_phases` counts the same of the end joint's
  displacement along the middle joint's direction, with the same threshold: what the target
  asks for there. A target held still while the body moves on (a reach during a walk) asks
  the hand itself to go out ahead and come back behind, and the elbow with it.
- **Flips.** The bend angle signed about the limb's hinge (the input's bend-plane normal in
  the upper bone's frame, summed over every frame of the input, so it points the way the
  limb bends): `flips` counts the frames where the edited limb is bent backwards past
  `FLIP_ANGLE` and the input is not (its middle joint went through straight and the input's
  did not), or forwards past it where the input is clearly bent backwards (on the bend's
  sine: a limb folded right up is neither). How far backwards an input bend is still
  straight (noise about its hinge) depends on how much of a hinge the limb is: `FLIP_ANGLE`
  times `agreement^8` (the measured hinge's agreement, weighted as the limb solve's `trust`
  weights it), so a knee whose every frame bends in one plane has the whole band, and a limb
  whose input bends both ways (a rig's knee that is no hinge) keeps the side its input is on,
  however slightly; where such an input goes through straight itself and the edit's limb
  is bent, the edit's goes through with it, which its speed shows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from .. import _npquat as nq
from ..solvers._wholebody import measured_hinge

__all__ = [
    "LimbFigure",
    "LimbFigures",
    "LimbStream",
    "limb_figures",
    "bend_angles",
    "path_phases",
    "FLIP_ANGLE",
]

FLIP_ANGLE = np.radians(5.0)  # a bend the other way smaller than this is noise around straight
SPEED_FLOOR = 1e-4  # radians per frame: slower than this is still
_PHASE_FLOOR = 0.25  # of the largest displacement: frames below it are the bump's feet


@dataclasses.dataclass(frozen=True)
class LimbFigure:
    """One limb's figures over a window (see the module docstring); angles in radians."""

    limb: tuple[str, str, str]
    speed: float
    speed_input: float
    demand: float
    phases: int
    flips: int
    displacement: float  # the middle joint's largest displacement from its input path
    end_phases: int  # the end's displacement's phases along the middle joint's direction

    @property
    def speed_bound(self) -> float:
        """`2 speed_input + demand`: what a natural edit stays under."""
        return 2.0 * self.speed_input + self.demand


@dataclasses.dataclass(frozen=True)
class LimbFigures:
    """Every limb's `LimbFigure` over one window, and the worst of them."""

    limbs: tuple[LimbFigure, ...] = ()

    @property
    def speed(self) -> float:
        return max((f.speed for f in self.limbs), default=0.0)

    @property
    def speed_input(self) -> float:
        return max((f.speed_input for f in self.limbs), default=0.0)

    @property
    def demand(self) -> float:
        return max((f.demand for f in self.limbs), default=0.0)

    @property
    def excess(self) -> float:
        """The largest `speed / speed_bound` of a limb (at most 1 for a natural edit; bounds
        under `SPEED_FLOOR` count as it, so a limb that does not move is not rounding's)."""
        return max((f.speed / max(f.speed_bound, SPEED_FLOOR) for f in self.limbs), default=0.0)

    @property
    def phases(self) -> int:
        return max((f.phases for f in self.limbs), default=0)

    @property
    def end_phases(self) -> int:
        return max((f.end_phases for f in self.limbs), default=0)

    @property
    def flips(self) -> int:
        return sum(f.flips for f in self.limbs)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _angle(q: np.ndarray) -> np.ndarray:
    """The rotation angle of unit quaternions `(..., 4)`, in [0, pi]."""
    w = np.abs(q[..., 0])
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), w)


def _parent_rot(rot: np.ndarray, parents, bone: int) -> np.ndarray:
    p = parents[bone]
    return np.tile(nq.IDENTITY, (len(rot), 1)) if p < 0 else rot[:, p]


def bend_angles(rot, pos, limb: tuple[int, int, int], hinge: np.ndarray) -> np.ndarray:
    """Per frame, the bend of the middle joint (radians, 0 straight) signed about `hinge`
    (upper-bone frame): positive where the limb bends the way the hinge says."""
    u, m, e = limb
    return _bend(rot[:, u], pos[:, m] - pos[:, u], pos[:, e] - pos[:, m], hinge)


def _bend(rot_u: np.ndarray, a: np.ndarray, b: np.ndarray, hinge: np.ndarray) -> np.ndarray:
    c = np.cross(a, b)
    h = nq.rotate(rot_u, np.broadcast_to(hinge, c.shape))
    side = np.where(np.sum(c * h, axis=-1) < 0, -1.0, 1.0)
    return side * np.arctan2(np.linalg.norm(c, axis=-1), np.sum(a * b, axis=-1))


def path_phases(d: np.ndarray, floor: float = 0.0, along=None, size=None) -> int:
    """Out-and-back phases of a displacement path `d (frames, 3)`: its projection on its own
    direction of largest displacement (or on `along`), counted in runs of frames beyond a
    quarter of its largest size (or of `size`), on either side: a rise and a fall is one; a
    second rise, or a swing to the other side, is another. 0 when it never exceeds `floor`.
    """
    norms = np.linalg.norm(d, axis=-1)
    big = float(norms.max(initial=0.0)) if size is None else float(size)
    if big <= floor:
        return 0
    u = d[int(np.argmax(norms))] / norms.max() if along is None else np.asarray(along)
    p = d @ u
    side = np.where(p > _PHASE_FLOOR * big, 1, np.where(p < -_PHASE_FLOOR * big, -1, 0))
    starts = (side != 0) & (side != np.r_[0, side[:-1]])
    return int(starts.sum())


def _direction(d: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(d, axis=-1)
    k = int(np.argmax(norms)) if len(d) else 0
    return d[k] / norms[k] if len(d) and norms[k] > 0 else np.zeros(3)


def _speed(q: np.ndarray) -> np.ndarray:
    """Angle between consecutive rotations `(frames, 4)`, per step."""
    if len(q) < 2:
        return np.zeros(0)
    return _angle(nq.multiply(nq.conjugate(q[:-1]), q[1:]))


def _between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The angle between vectors `u` and `v` (rows), in [0, pi]."""
    return np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1))


def _series(parent, rot_u, rot_m, pos_u, pos_m, pos_e, hinge):
    """Per frame of one limb of one motion, what its figures read: the upper and middle
    bones' local rotations, the end as seen from the upper joint (in the upper bone's
    parent's frame, `parent` its world rotation), the bend signed about `hinge` and the upper
    bone's angle from the upper-joint-to-end direction."""
    up = nq.multiply(nq.conjugate(parent), rot_u)
    mid = nq.multiply(nq.conjugate(rot_u), rot_m)
    aim = nq.rotate(nq.conjugate(parent), _unit(pos_e - pos_u))
    bend = _bend(rot_u, pos_m - pos_u, pos_e - pos_m, hinge)
    return up, mid, aim, bend, _between(pos_m - pos_u, pos_e - pos_u)


def _pairs(before, after):
    """`(up, mid)` of the input and the edit, the turn taking the input's end direction onto
    the edit's, the change in how far the limb bends (the distance to the end decides that,
    not which way) and the change in the upper bone's angle from the end direction, per
    frame, from two `_series`."""
    (ub, mb, aim_b, bend_b, off_b), (ua, ma, aim_a, bend_a, off_a) = before, after
    change = np.abs(bend_a) - np.abs(bend_b)
    return ub, mb, ua, ma, nq.arc(aim_b, aim_a), change, off_a - off_b


def _rates(ub, mb, ua, ma, turn, change, off) -> tuple[float, float, float]:
    """The limb's fastest turn of the edit and of the input, and what its target demands,
    over consecutive frames of `_pairs` (0 with fewer than two)."""
    if len(turn) < 2:
        return 0.0, 0.0, 0.0
    in_plane = np.maximum(np.abs(np.diff(change)), np.abs(np.diff(off)))
    return (
        max(float(_speed(ua).max()), float(_speed(ma).max())),
        max(float(_speed(ub).max()), float(_speed(mb).max())),
        float(np.max(_speed(turn) + in_plane)),
    )


def _one(skeleton, before, after, frames: np.ndarray, limb, floor: float) -> LimbFigure:
    u, m, e = limb
    parents = skeleton.parents
    rb, pb = before
    ra, pa = after
    measured = measured_hinge(rb, pb, limb)
    size = np.linalg.norm(measured)
    hinge = measured / size if size > 0 else measured
    rb, pb, ra, pa = rb[frames], pb[frames], ra[frames], pa[frames]

    def series(rot, pos):
        parent = _parent_rot(rot, parents, u)
        return _series(parent, rot[:, u], rot[:, m], pos[:, u], pos[:, m], pos[:, e], hinge)

    sb, sa = series(rb, pb), series(ra, pa)
    speed, speed_input, demand = _rates(*_pairs(sb, sa))
    flipped = _flipped(sb[3], sa[3], FLIP_ANGLE * min(1.0, size) ** 8)
    d = pa[:, m] - pb[:, m]
    big = float(np.linalg.norm(d, axis=-1).max(initial=0.0))
    names = tuple(skeleton.names[j] for j in limb)
    return LimbFigure(
        names,  # type: ignore[arg-type]
        speed,
        speed_input,
        demand,
        path_phases(d, floor),
        int(flipped.sum()),
        big,
        path_phases(pa[:, e] - pb[:, e], floor, _direction(d), big),
    )


def _flipped(before: np.ndarray, after: np.ndarray, band: float = FLIP_ANGLE) -> np.ndarray:
    """Frames where `after` bends the other way from `before` (signed bends about the hinge):
    backwards past `FLIP_ANGLE` where the input is not (bent backwards by no more than `band`,
    what counts as straight for this limb), or forwards past it where the input is clearly
    backwards (past four times it). Measured on the bend's sine, so that a limb folded right
    up, whose plane is as undefined as a straight one's, is not taken as backwards; a knee
    locked a little past straight in the input that bends forwards is not counted either:
    that is the way it bends."""
    sb, sa, lim = np.sin(before), np.sin(after), np.sin(FLIP_ANGLE)
    return ((sa < -lim) & (sb >= -np.sin(band))) | ((sb < -np.sin(4.0 * FLIP_ANGLE)) & (sa > lim))


def _pair(world) -> tuple[np.ndarray, np.ndarray]:
    if hasattr(world, "rotations"):
        return np.asarray(world.rotations, np.float64), np.asarray(world.positions, np.float64)
    rot, pos = world
    return np.asarray(rot, np.float64), np.asarray(pos, np.float64)


def limb_figures(
    skeleton,
    before_world,
    after_world,
    frames,
    limbs: Sequence[Sequence[str | int]] | None = None,
    floor: float = 0.0,
) -> LimbFigures:
    """The limb figures of an edit over a window (module docstring).

    **Arguments:**
    - `skeleton`: the skeleton of both motions.
    - `before_world`, `after_world`: world `(rotations (frames, bones, 4), positions (frames,
      bones, 3))` of the input and the edited motion (a `Transforms`, or the pair), every
      frame of the clip (the hinge comes from the whole input).
    - `frames`: the window, `(start, stop)` or an array of frame indices.
    - `limbs`: `(upper, lower, end)` chains; default every limb `guess_limbs` finds (none
      for a rig it finds none on).
    - `floor`: a middle joint displaced by no more than this has 0 phases (its path is
      noise), in the positions' units.

    **Returns:** `LimbFigures`.
    """
    from ..solvers import guess_limbs
    from ..solvers._limb import limb_chain

    if isinstance(frames, tuple) and len(frames) == 2:
        frames = np.arange(frames[0], frames[1])
    frames = np.asarray(frames, np.int64)
    if limbs is None:
        try:
            limbs = tuple(guess_limbs(skeleton).limbs().values())
        except ValueError:
            limbs = ()
    chains = [limb_chain(skeleton, limb) for limb in limbs]
    before, after = _pair(before_world), _pair(after_world)
    return LimbFigures(tuple(_one(skeleton, before, after, frames, c, floor) for c in chains))


class LimbStream:
    """`limb_figures` of limbs over a whole clip, a block of frames at a time, keeping a few
    numbers per limb (not the clip's frames): what a streamed clip measures its limbs with.

    `pick(rotations, positions)` takes from a block of world transforms of the whole rig the
    columns the figures read. Give every block of the input to `add_input` first (the hinge
    is measured on the whole input), then every block of input and edited motion, in frame
    order, to `add`. `figures()` gives each limb's speed, input speed, demand and flips as
    `limb_figures` over the clip does (to rounding: the hinge's sums are taken per block);
    its out-and-back phases are not measured (0): over a clip of many edits they count the
    edits, not whether each is one bump. `displacement` is the middle joint's largest.
    """

    def __init__(self, skeleton, limbs: Sequence[Sequence[str | int]]):
        from ..solvers._limb import limb_chain

        parents = skeleton.parents
        self.limbs = [limb_chain(skeleton, limb) for limb in limbs]
        self.names = [tuple(skeleton.names[j] for j in c) for c in self.limbs]
        rot = {b for u, m, _ in self.limbs for b in (u, m)}
        rot |= {parents[u] for u, *_ in self.limbs if parents[u] >= 0}
        self._rot = sorted(rot)
        self._pos = sorted({b for c in self.limbs for b in c})
        r, p = {b: k for k, b in enumerate(self._rot)}, {b: k for k, b in enumerate(self._pos)}
        # per limb: columns of the upper's parent (-1: the world), upper, lower; upper, lower, end
        self._at = [(r.get(parents[u], -1), r[u], r[m], p[u], p[m], p[e]) for u, m, e in self.limbs]
        k = len(self.limbs)
        self._sum, self._total, self._scale = np.zeros((k, 3)), np.zeros(k), np.zeros(k)
        self._speed, self._speed_input = np.zeros(k), np.zeros(k)
        self._demand, self._flips, self._big = np.zeros(k), np.zeros(k, np.int64), np.zeros(k)
        self._last: list | None = None  # per limb, the previous frame's values
        self._hinges: list | None = None

    def pick(self, rotations, positions) -> tuple[np.ndarray, np.ndarray]:
        """The columns of world `rotations (frames, bones, 4)` and `positions (frames, bones,
        3)` the figures read, float64."""
        return (
            np.asarray(np.asarray(rotations)[:, self._rot], np.float64),
            np.asarray(np.asarray(positions)[:, self._pos], np.float64),
        )

    def add_input(self, picked) -> None:
        """A block of the input (`pick`ed) for the hinge: `measured_hinge`'s sums."""
        rot, pos = picked
        for k, (_, u, _, pu, pm, pe) in enumerate(self._at):
            a, b = pos[:, pm] - pos[:, pu], pos[:, pe] - pos[:, pm]
            c = nq.rotate(nq.conjugate(rot[:, u]), np.cross(a, b))
            self._sum[k] += c.sum(axis=0)
            self._total[k] += float(np.linalg.norm(c, axis=-1).sum())
            size = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
            self._scale[k] = max(self._scale[k], float(size.max(initial=0.0)))

    def _hinge(self, k: int) -> tuple[np.ndarray, float]:
        s, total = self._sum[k], self._total[k]
        if not np.linalg.norm(s) > 1e-9 * max(self._scale[k], 1e-30):
            return np.zeros(3), 0.0
        measured = s / total
        size = float(np.linalg.norm(measured))
        return measured / size, size

    def add(self, before, after) -> None:
        """The next block of frames of the input and the edited motion (`pick`ed)."""
        if self._hinges is None:
            self._hinges = [self._hinge(k) for k in range(len(self.limbs))]
        last = self._last or [None] * len(self.limbs)
        rb, pb = before
        ra, pa = after
        ident = np.tile(nq.IDENTITY, (len(rb), 1))
        for k, (par, u, m, pu, pm, pe) in enumerate(self._at):
            hinge, size = self._hinges[k]
            sb, sa = (
                _series(
                    ident if par < 0 else rot[:, par],
                    *(rot[:, u], rot[:, m], pos[:, pu], pos[:, pm], pos[:, pe], hinge),
                )
                for rot, pos in ((rb, pb), (ra, pa))
            )
            bend_b, bend_a = sb[3], sa[3]
            here = _pairs(sb, sa)
            if last[k] is not None:  # the step from the block before into this one
                here = tuple(
                    np.concatenate([x[-1:], y]) for x, y in zip(last[k], here, strict=True)
                )
            speed, speed_input, demand = _rates(*here)
            self._speed[k] = max(self._speed[k], speed)
            self._speed_input[k] = max(self._speed_input[k], speed_input)
            self._demand[k] = max(self._demand[k], demand)
            band = FLIP_ANGLE * min(1.0, size) ** 8
            self._flips[k] += int(_flipped(bend_b, bend_a, band).sum())
            d = np.linalg.norm(pa[:, pm] - pb[:, pm], axis=-1)
            self._big[k] = max(self._big[k], float(d.max(initial=0.0)))
            last[k] = tuple(x[-1:] for x in here)
        self._last = last

    def figures(self) -> LimbFigures:
        return LimbFigures(
            tuple(
                LimbFigure(
                    self.names[k],  # type: ignore[arg-type]
                    float(self._speed[k]),
                    float(self._speed_input[k]),
                    float(self._demand[k]),
                    0,
                    int(self._flips[k]),
                    float(self._big[k]),
                    0,
                )
                for k in range(len(self.limbs))
            )
        )
