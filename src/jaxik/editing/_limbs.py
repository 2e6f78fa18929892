"""How natural an edit leaves the two-bone limbs: figures measured in numpy on the world
transforms (FK) of the input and the edited motion, over a window of frames.

For each limb `(upper, lower, end)` (shoulder, elbow, wrist; hip, knee, ankle):

- **Speed.** The largest joint angular speed in the window, radians per frame: the angle
  between consecutive local rotations of the upper and lower bones, edited (`speed`) and
  input (`speed_input`). An edit that moves a limb has to turn it as fast as its target
  demands (`demand`): the angular rate, per frame, of the rotation that takes the input's
  upper-joint-to-end direction onto the edited one (in the upper bone's parent frame: the end
  as seen from the shoulder or hip), plus the rate of change of the bend's change. A swivel
  that swings (the plane of the limb turning about its own axis, which no target asks for)
  shows as `speed` far above `2 speed_input + demand`.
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
  sine: a limb folded right up is neither).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from .. import _npquat as nq
from ..solvers._wholebody import mean_hinge

__all__ = ["LimbFigure", "LimbFigures", "limb_figures", "bend_angles", "path_phases", "FLIP_ANGLE"]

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


def _local(rot: np.ndarray, parents, bone: int) -> np.ndarray:
    p = parents[bone]
    return rot[:, bone] if p < 0 else nq.multiply(nq.conjugate(rot[:, p]), rot[:, bone])


def _parent_rot(rot: np.ndarray, parents, bone: int) -> np.ndarray:
    p = parents[bone]
    return np.tile(nq.IDENTITY, (len(rot), 1)) if p < 0 else rot[:, p]


def bend_angles(rot, pos, limb: tuple[int, int, int], hinge: np.ndarray) -> np.ndarray:
    """Per frame, the bend of the middle joint (radians, 0 straight) signed about `hinge`
    (upper-bone frame): positive where the limb bends the way the hinge says."""
    u, m, e = limb
    a, b = pos[:, m] - pos[:, u], pos[:, e] - pos[:, m]
    c = np.cross(a, b)
    h = nq.rotate(rot[:, u], np.broadcast_to(hinge, c.shape))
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


def _one(skeleton, before, after, frames: np.ndarray, limb, floor: float) -> LimbFigure:
    u, m, e = limb
    parents = skeleton.parents
    rb, pb = before
    ra, pa = after
    hinge = mean_hinge(rb, pb, limb)
    rb, pb, ra, pa = rb[frames], pb[frames], ra[frames], pa[frames]

    def fastest(rot):
        return max(float(_speed(_local(rot, parents, j)).max(initial=0.0)) for j in (u, m))

    # the end as seen from the upper joint, in the upper bone's parent frame
    def aim(rot, pos):
        return nq.rotate(nq.conjugate(_parent_rot(rot, parents, u)), _unit(pos[:, e] - pos[:, u]))

    turn = nq.arc(aim(rb, pb), aim(ra, pa))
    # the distance to the end decides how far the limb bends, not which way
    bend_change = np.abs(bend_angles(ra, pa, limb, hinge)) - np.abs(
        bend_angles(rb, pb, limb, hinge)
    )
    demand = 0.0
    if len(frames) > 1:
        demand = float(np.max(_speed(turn) + np.abs(np.diff(bend_change))))
    flipped = _flipped(bend_angles(rb, pb, limb, hinge), bend_angles(ra, pa, limb, hinge))
    d = pa[:, m] - pb[:, m]
    big = float(np.linalg.norm(d, axis=-1).max(initial=0.0))
    names = tuple(skeleton.names[j] for j in limb)
    return LimbFigure(
        names,  # type: ignore[arg-type]
        fastest(ra),
        fastest(rb),
        demand,
        path_phases(d, floor),
        int(flipped.sum()),
        big,
        path_phases(pa[:, e] - pb[:, e], floor, _direction(d), big),
    )


def _flipped(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Frames where `after` bends the other way from `before` (signed bends about the hinge):
    backwards past `FLIP_ANGLE` where the input is not, or forwards past it where the input is
    clearly backwards (past four times it). Measured on the bend's sine, so that a limb folded
    right up, whose plane is as undefined as a straight one's, is not taken as backwards; a
    knee locked a little past straight in the input that bends forwards is not counted
    either: that is the way it bends."""
    sb, sa, lim = np.sin(before), np.sin(after), np.sin(FLIP_ANGLE)
    return ((sa < -lim) & (sb >= -lim)) | ((sb < -np.sin(4.0 * FLIP_ANGLE)) & (sa > lim))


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
