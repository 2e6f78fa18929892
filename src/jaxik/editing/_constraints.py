"""Edit constraints: reaches, pins and locks, with their windows and ease; foot contacts."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import jax
import numpy as np

from .._concrete import require_concrete
from ..fk import clip_fk
from ..pose import Motion
from ..skeleton import Skeleton

if TYPE_CHECKING:
    from ..ground import Up


def _frame_range(frames, what: str) -> tuple[int, int]:
    """`frame`, `(start, stop)`, `range` or `slice` -> `(start, stop)`, stop exclusive."""
    if isinstance(frames, int | np.integer):
        return int(frames), int(frames) + 1
    if isinstance(frames, range | slice):
        if frames.step not in (None, 1):
            raise ValueError(f"{what} frames must be contiguous, got step {frames.step}")
        if frames.start is None or frames.stop is None:
            raise ValueError(f"{what} frames need a start and a stop")
        frames = (frames.start, frames.stop)
    try:
        a, b = (int(f) for f in frames)
    except (TypeError, ValueError):
        raise ValueError(f"{what} frames must be a frame or (start, stop), got {frames}") from None
    if a >= b:
        raise ValueError(f"{what} frames {a}:{b}: start must be below stop (stop is exclusive)")
    return a, b


def ease_frames(ease, what: str) -> float | None:
    if ease is None:
        return None
    e = float(ease)
    if not (np.isfinite(e) and e >= 0):
        raise ValueError(f"{what} ease must be a non-negative number of frames, got {ease}")
    return e


@dataclasses.dataclass(frozen=True)
class Reach:
    """Put `bone` at world `position` (optionally with world `rotation`, wxyz) for a while.

    **Arguments:**
    - `bone`: name or index.
    - `frame`: one frame, or `(start, stop)` (stop exclusive): the target is held over it.
    - `position`: world position, in the skeleton's units.
    - `rotation`: optional world rotation, wxyz.
    - `ease`: frames over which the bone blends from its own path to the target before
      `start` and back after `stop - 1`; `None` takes the edit's default (0.5 s at the clip's
      fps); less than 3 frames counts as 3. Outside the frames plus ease the edit leaves the
      motion exactly as it was.

    Positions and rotations are stored as tuples of floats, except a value being
    differentiated (a JAX tracer inside `jax.grad`, `jvp`, `jacfwd` or `jacrev`), which stays
    an array: `edit` then differentiates with respect to it (the bone, frames and ease make
    the plan and stay static).
    """

    bone: str | int
    frame: int | tuple[int, int]
    position: tuple[float, float, float]
    rotation: tuple[float, float, float, float] | None = None
    ease: float | None = None

    def __post_init__(self):
        what = f"Reach({self.bone!r})"
        a, b = _frame_range(self.frame, what)
        object.__setattr__(self, "frame", a if b == a + 1 else (a, b))
        object.__setattr__(self, "position", _vec(self.position, 3, f"{what}.position"))
        object.__setattr__(self, "ease", ease_frames(self.ease, what))
        if self.rotation is not None:
            r = _vec(self.rotation, 4, f"{what}.rotation")
            value = host_value(r) if isinstance(r, jax.core.Tracer) else np.asarray(r)
            if value is not None and math.sqrt(float(np.sum(value * value))) < 1e-8:
                raise ValueError(f"{what}.rotation is a zero quaternion")
            if isinstance(r, jax.core.Tracer):
                r = r / jax.numpy.sqrt(jax.numpy.sum(r * r))
            else:
                n = math.sqrt(sum(x * x for x in r))
                r = tuple(x / n for x in r)
            object.__setattr__(self, "rotation", r)

    @property
    def frames(self) -> tuple[int, int]:
        """The held frames as `(start, stop)`, stop exclusive."""
        return _frame_range(self.frame, "Reach")

    @property
    def name(self) -> str:
        a, b = self.frames
        at = f"{a}" if b == a + 1 else f"{a}:{b}"
        return f"Reach {self.bone}@{at}"


@dataclasses.dataclass(frozen=True)
class Pin:
    """Hold `bone` in place over frames `start <= f < stop` (a foot plant).

    `position=None` keeps the bone where it is in the original motion, frame by frame, so the
    edit cannot drag it: such a pin asks for no change, so it only matters where another
    constraint edits the motion. A `position` holds the bone at that one world point over the
    whole range (which also removes sliding, e.g. pass the mean of the original positions);
    it blends in and out over `ease` frames like a `Reach`. Pins of neighbouring bones (ankle
    and toe) stay consistent with the default; fixed points must be chosen consistently by
    the caller, or they may be unreachable together.

    A `position` of one point per frame, `(stop - start, 3)`, is a *path*: the bone is held
    on it frame by frame, with its world `rotation` per frame `(stop - start, 4)` (wxyz) when
    given, and nothing is blended (no `ease`): a frame next to the range is not pulled
    towards the path, and a reach of the bone cannot ease into the range. Unlike a pin of the
    input's own path, a given path does not also hold the limb end above a toe: pin that too.
    A path is numbers, not a value being differentiated. One point as a row of its own,
    `(1, 3)` (a slice `positions[f : f + 1]`), over several frames is that point, held.
    """

    bone: str | int
    frames: tuple[int, int]
    position: tuple[float, float, float] | tuple[tuple[float, ...], ...] | None = None
    ease: float | None = None
    rotation: tuple[tuple[float, ...], ...] | None = None

    def __post_init__(self):
        what = f"Pin({self.bone!r})"
        object.__setattr__(self, "frames", _frame_range(self.frames, what))
        object.__setattr__(self, "ease", ease_frames(self.ease, what))
        a, b = self.frames
        if b - a > 1 and np.shape(self.position) == (1, 3):
            # one point in a row of its own (`positions[f : f + 1]`) over several frames is
            # that point, held: a path of one row cannot cover them
            object.__setattr__(self, "position", self.position[0])
        if self.position is not None and np.ndim(self.position) == 2:
            if self.ease is not None:
                raise ValueError(f"{what}: a path is held frame by frame, with no ease")
            object.__setattr__(self, "position", _path(self.position, b - a, 3, what))
            if self.rotation is not None:
                r = np.asarray(_path(self.rotation, b - a, 4, what + ".rotation"))
                norm = np.linalg.norm(r, axis=-1, keepdims=True)
                if norm.min() < 1e-8:
                    raise ValueError(f"{what}.rotation has a zero quaternion")
                object.__setattr__(self, "rotation", _path(r / norm, b - a, 4, what))
        elif self.rotation is not None:
            raise ValueError(f"{what}: a rotation is held only with a path of positions")
        elif self.position is not None:
            object.__setattr__(self, "position", _vec(self.position, 3, f"{what}.position"))

    @property
    def path(self) -> bool:
        """Whether the pin holds a path of its own (one point per frame)."""
        return self.position is not None and np.ndim(self.position) == 2

    @property
    def name(self) -> str:
        a, b = self.frames
        return f"Pin {self.bone}@{a}:{b}"


@dataclasses.dataclass(frozen=True)
class Lock:
    """Never edit the local rotation of `bone` (the paper's lock function)."""

    bone: str | int

    @property
    def name(self) -> str:
        return f"Lock {self.bone}"


def _vec(x, n: int, what: str):
    """`n` finite numbers as a tuple of floats; a JAX tracer (a value being differentiated)
    stays the array it is, flattened, so `jax.grad` of an edit reaches it."""
    if isinstance(x, jax.core.Tracer):
        if x.size != n:
            raise ValueError(f"{what} needs {n} numbers, got an array of shape {x.shape}")
        value = host_value(x)
        if value is not None and not np.all(np.isfinite(value)):
            raise ValueError(f"{what} has a non-finite value: {value.ravel().tolist()}")
        return jax.numpy.ravel(x)
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.shape != (n,):
        raise ValueError(f"{what} needs {n} numbers, got {np.asarray(x).tolist()}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} has a non-finite value: {a.tolist()}")
    return tuple(float(v) for v in a)


def _path(x, frames: int, n: int, what: str) -> tuple:
    """`(frames, n)` finite numbers as a tuple of tuples of floats (hashable, as a pin is)."""
    if isinstance(x, jax.core.Tracer):
        raise ValueError(f"{what}: a path is numbers, not a value being differentiated")
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (frames, n):
        point = f", or {n} numbers (one point)" if n == 3 else ""
        raise ValueError(
            f"{what} needs {frames} rows of {n} numbers (one a frame, a path){point}, got "
            f"shape {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} has a non-finite value")
    return tuple(tuple(float(v) for v in row) for row in a)


def host_value(x) -> np.ndarray | None:
    """The value of `x` on the host, float64: under `jax.grad`/`jvp`/`jacfwd`/`jacrev` run
    eagerly that of the primal (the edit's levels and safeguard are decisions on values);
    `None` under `jax.jit`, where there is no value yet."""
    if isinstance(x, jax.core.Tracer):
        x = jax.lax.stop_gradient(x)
        if isinstance(x, jax.core.Tracer):
            return None
    return np.asarray(x, np.float64)


def contact_bones(skeleton: Skeleton) -> list[str]:
    """The bones that touch the ground in a walk: both feet (leg ends) and their toes.

    The toes keep a planted foot flat, not just the ankle in place. Raises `ValueError` when
    the skeleton has no legs that `jaxik.solvers.guess_limbs` recognises.
    """
    from ..solvers import guess_limbs

    message = "no legs found (no bones named like LeftFoot / foot.L / L_Ankle)"
    try:
        limbs = guess_limbs(skeleton)
    except ValueError:  # no limbs at all: the feet are what this needs, say so
        raise ValueError(message) from None
    legs = [leg for leg in (limbs.left_leg, limbs.right_leg) if leg]
    if not legs:
        raise ValueError(message)
    names = [skeleton.names[skeleton.index(leg[-1])] for leg in legs]
    for f in list(names):
        for c in skeleton.children(f):
            if not skeleton.end_sites[c]:
                names.append(skeleton.names[c])
    return names


def detect_contacts(
    skeleton: Skeleton,
    motion: Motion,
    bones: Sequence[str | int] | None = None,
    *,
    height_tol: float | None = None,
    speed_tol: float | None = None,
    min_frames: int = 3,
    up_axis: int | str | Up | None = None,
    positions: np.ndarray | None = None,
    lift_tol: float | None = None,
) -> list[Pin]:
    """Find ground-contact ranges of `bones` (low and slow) and return them as `Pin`s.

    A frame is in contact when the bone is within `height_tol` of its own low level in the
    clip (its 2nd-percentile height, so one glitched frame does not set it) and moves slower
    than `speed_tol`. Defaults are relative to the character's standing height `H` and the
    up axis, both decided from the motion (`jaxik.ground.estimate_up`; `up_axis` overrides
    the axis): `height_tol = 0.02 H`, `speed_tol = 0.3 H` per second. Ranges shorter than
    `min_frames` are dropped. `bones=None` takes `contact_bones(skeleton)`. `positions`:
    the motion's world positions `(frames, bones, 3)` when already computed (no FK is run;
    with an `Up` as `up_axis` nothing compiles, as a batch over clips of many lengths wants),
    or an object indexed like them holding at least `bones`' columns.

    `lift_tol`: a contact ends where its bone starts to rise off the ground, at the frame from
    which it stays more than `lift_tol` above its lowest in the contact (a heel turning about
    its toe, a toe pushing off, are low and slow a few frames more but no longer planted).
    `None` (the default): a contact runs on while the bone is low and slow, which suits pins
    that keep a bone on its own path (`edit`'s); `batch cleanup`, which holds each contact
    at one point and so would flatten the rise, passes `0.005 H`.

    **Returns:** one `Pin` (position `None`: the bone stays on its original path) per contact range.
    """
    from ..ground import estimate_up

    require_concrete(
        "detect_contacts",
        "the contact ranges (as many as the clip has)",
        "find the contacts outside and pass the Pins in",
        motion,
        positions,
    )
    bones = contact_bones(skeleton) if bones is None else bones
    up = estimate_up(skeleton, motion, up_axis)
    h = up.height
    height_tol = 0.02 * h if height_tol is None else float(height_tol)
    speed_tol = 0.3 * h if speed_tol is None else float(speed_tol)
    if lift_tol is not None and not float(lift_tol) >= 0.0:
        raise ValueError(f"lift_tol must be a height of 0 or more, got {lift_tol}")
    lift_tol = None if lift_tol is None else float(lift_tol)
    idx = [skeleton.index(b) for b in bones]
    n = motion.num_frames
    if n == 0:
        return []
    if positions is None:
        positions = clip_fk(skeleton, motion.pose, rotations=False)[1]
    # some bones' columns only (a streamed clip's, `batch.cleanup`) are indexed as they are
    pos = (positions if hasattr(positions, "columns") else np.asarray(positions))[:, idx]
    if pos.shape[0] != n:
        raise ValueError(f"positions have {pos.shape[0]} frames, the motion {n}")
    pins: list[Pin] = []
    for k, b in enumerate(idx):
        p = pos[:, k]
        height = p[:, up.axis]
        vel = np.zeros(n)
        if n > 1:
            d = np.linalg.norm(np.diff(p, axis=0), axis=-1) * motion.fps
            vel[1:-1] = np.maximum(d[:-1], d[1:]) * 0.5 + np.minimum(d[:-1], d[1:]) * 0.5
            vel[0], vel[-1] = d[0], d[-1]
        low = np.percentile(height, 2)
        contact = (height <= low + height_tol) & (vel <= speed_tol)
        if lift_tol is not None:
            contact = _until_rise(contact, np.asarray(height, np.float64), lift_tol)
        for start, stop in true_runs(contact):
            if stop - start >= min_frames:
                pins.append(Pin(skeleton.names[b], (start, stop)))
    return pins


def _until_rise(contact: np.ndarray, height: np.ndarray, rise: float) -> np.ndarray:
    """`contact` with each run ending where the bone starts to rise off the ground: at the
    first frame from which, to the run's end, it stays more than `rise` above its lowest in
    the run. Low and slow as it still is there, a heel is turning about its toe, a toe is
    pushing off: held there, the rise would be flattened."""
    out = contact.copy()
    for a, e in true_runs(contact):
        above = height[a:e] > height[a:e].min() + rise
        out[e - int(np.argmin(above[::-1])) : e] = False  # the trailing frames all above
    return out


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]
