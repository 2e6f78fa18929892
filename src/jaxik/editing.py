"""Motion editing with hierarchical displacement maps (Lee & Shin 1999; Ju & Im 2008, ch. 3).

An edit adds a smooth displacement to a motion so that constraints hold: a hand reaches a
point at a frame (`Reach`), a foot stays planted over a range (`Pin`), a bone is never edited
(`Lock`). Level `l` of the edit solves IK at every constrained frame of the current motion,
turns the solutions into displacement samples (root translation and `ln(q^-1 q_target)` per
bone), fits them with one cubic B-spline level of `base_cells * 2**l` cells (the
quasi-interpolant of `jaxik.bspline`), and applies it to every frame (`p + v`, `q exp(v)`).
Levels stop once every constraint is within `tol`. Every level's control points whose basis
functions reach a frame outside the constraints' windows (plus their ease) are zero, so the
displacement there is exactly zero (docs/editing.md says why this keeps the hierarchy).

The result is a `DisplacementLayer` (the paper's second kind of key-frame values, added to the
motion data): it can be applied, scaled, saved and loaded, and applied to another take of the
same skeleton.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from . import quat
from .bspline import (
    BSpline,
    _evaluate_padded,
    _fit_qi_grouped,
    _refine,
    _weight_groups,
    evaluate_displacement,
    fit_displacement,
    fit_quasi_interpolant,
)
from .fk import fk
from .pose import Motion, Pose
from .skeleton import Skeleton

if TYPE_CHECKING:
    from .ground import Up

__all__ = [
    "Reach",
    "Pin",
    "Lock",
    "contact_bones",
    "ConstraintReport",
    "UnreachableError",
    "detect_contacts",
    "DisplacementLayer",
    "LevelReport",
    "EditReport",
    "Edit",
    "edit",
    "apply_layers",
    "load_layer",
    "Keyframes",
]

LAYER_FORMAT = "jaxik.DisplacementLayer"
LAYER_VERSION = 1


# ---------------------------------------------------------------------------------------------
# Constraints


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


def _ease_frames(ease, what: str) -> float | None:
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
        object.__setattr__(self, "ease", _ease_frames(self.ease, what))
        if self.rotation is not None:
            r = _vec(self.rotation, 4, f"{what}.rotation")
            n = math.sqrt(sum(x * x for x in r))
            if n < 1e-8:
                raise ValueError(f"{what}.rotation is a zero quaternion")
            object.__setattr__(self, "rotation", tuple(x / n for x in r))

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
    """

    bone: str | int
    frames: tuple[int, int]
    position: tuple[float, float, float] | None = None
    ease: float | None = None

    def __post_init__(self):
        what = f"Pin({self.bone!r})"
        object.__setattr__(self, "frames", _frame_range(self.frames, what))
        object.__setattr__(self, "ease", _ease_frames(self.ease, what))
        if self.position is not None:
            object.__setattr__(self, "position", _vec(self.position, 3, f"{what}.position"))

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


def _vec(x, n: int, what: str) -> tuple[float, ...]:
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.shape != (n,):
        raise ValueError(f"{what} needs {n} numbers, got {np.asarray(x).tolist()}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} has a non-finite value: {a.tolist()}")
    return tuple(float(v) for v in a)


def contact_bones(skeleton: Skeleton) -> list[str]:
    """The bones that touch the ground in a walk: both feet (leg ends) and their toes.

    The toes keep a planted foot flat, not just the ankle in place. Raises `ValueError` when
    the skeleton has no legs that `jaxik.solvers.guess_limbs` recognises.
    """
    from .solvers import guess_limbs

    limbs = guess_limbs(skeleton)
    legs = [leg for leg in (limbs.left_leg, limbs.right_leg) if leg]
    if not legs:
        raise ValueError("no legs found (no bones named like LeftFoot / foot.L / L_Ankle)")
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
) -> list[Pin]:
    """Find ground-contact ranges of `bones` (low and slow) and return them as `Pin`s.

    A frame is in contact when the bone is within `height_tol` of its own low level in the
    clip (its 2nd-percentile height, so one glitched frame does not set it) and moves slower
    than `speed_tol`. Defaults are relative to the character's standing height `H` and the
    up axis, both decided from the motion (`jaxik.ground.estimate_up`; `up_axis` overrides
    the axis): `height_tol = 0.02 H`, `speed_tol = 0.3 H` per second. Ranges shorter than
    `min_frames` are dropped. `bones=None` takes `contact_bones(skeleton)`.

    **Returns:** one `Pin` (position `None`: the bone stays on its original path) per contact range.
    """
    from .ground import estimate_up

    bones = contact_bones(skeleton) if bones is None else bones
    up = estimate_up(skeleton, motion, up_axis)
    h = up.height
    height_tol = 0.02 * h if height_tol is None else float(height_tol)
    speed_tol = 0.3 * h if speed_tol is None else float(speed_tol)
    idx = [skeleton.index(b) for b in bones]
    n = motion.num_frames
    if n == 0:
        return []
    pos = np.asarray(jax.jit(fk)(skeleton, motion.pose).positions)[:, idx]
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
        for start, stop in _runs(contact):
            if stop - start >= min_frames:
                pins.append(Pin(skeleton.names[b], (start, stop)))
    return pins


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


# ---------------------------------------------------------------------------------------------
# Displacement layers


def _displace(pose: Pose, root: Array, rot: Array) -> Pose:
    """`m (+) d`: root `p + v0`, rotations `q exp(v_i)`."""
    return Pose(
        pose.root_position + root,
        quat.multiply(pose.rotations, quat.exp(rot)),
        pose.translations,
    )


class DisplacementLayer(eqx.Module):
    """A motion displacement: B-spline levels applied in order to a base motion.

    Level curves have `3 + 3 * bones` channels (root translation, then one rotation-vector
    displacement per bone) over frame indices `[0, num_frames - 1]`. Root levels add up;
    rotation levels compose, `q exp(v_0) exp(v_1) ...` (Lee & Shin), which is why a layer keeps
    its levels rather than one summed curve.
    """

    levels: tuple[BSpline, ...]
    bone_names: tuple[str, ...] = eqx.field(static=True)
    num_frames: int = eqx.field(static=True)
    fps: float = eqx.field(static=True)
    scale: float = eqx.field(static=True, default=1.0)

    def _check(self, skeleton_names: Sequence[str] | None, motion: Motion) -> None:
        if motion.pose.num_bones != len(self.bone_names):
            raise ValueError(
                f"layer is for {len(self.bone_names)} bones, the motion has {motion.pose.num_bones}"
            )
        if skeleton_names is not None and tuple(skeleton_names) != self.bone_names:
            diff = [a for a, b in zip(self.bone_names, skeleton_names, strict=False) if a != b]
            raise ValueError(f"layer bone names differ from the skeleton's (first: {diff[:1]})")

    def displacement(self, frames: Float[ArrayLike, " n"]) -> list[tuple[Array, Array]]:
        """Per level, the `(root (n, 3), rotations (n, bones, 3))` displacement at `frames`."""
        f = jnp.clip(
            jnp.asarray(frames, dtype=self.levels[0].control_points.dtype), 0, self.num_frames - 1
        )
        return [
            tuple(self.scale * x for x in evaluate_displacement(level, f)) for level in self.levels
        ]

    def apply(self, motion: Motion, skeleton: Skeleton | None = None) -> Motion:
        """The motion with this layer added, frame by frame (by frame index; frames past the
        layer's end hold its last value). Works on another take of the same skeleton."""
        self._check(None if skeleton is None else skeleton.names, motion)
        pose = motion.pose
        for root, rot in self.displacement(np.arange(motion.num_frames)):
            pose = _displace(
                pose, root.astype(pose.root_position.dtype), rot.astype(pose.rotations.dtype)
            )
        return Motion(pose, motion.fps)

    def scaled(self, factor: float) -> DisplacementLayer:
        """The same layer with every displacement multiplied by `factor` (0 removes it)."""
        return dataclasses.replace(self, scale=self.scale * float(factor))

    # -- files ------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        return {
            "format": LAYER_FORMAT,
            "version": LAYER_VERSION,
            "bone_names": list(self.bone_names),
            "num_frames": self.num_frames,
            "fps": self.fps,
            "scale": self.scale,
            "levels": [
                {
                    "t0": float(lv.t0),
                    "t1": float(lv.t1),
                    "control_points": np.asarray(lv.control_points, np.float64).tolist(),
                }
                for lv in self.levels
            ],
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> DisplacementLayer:
        try:
            if d.get("format") != LAYER_FORMAT:
                raise ValueError(f"not a displacement layer (format {d.get('format')!r})")
            if int(d["version"]) > LAYER_VERSION:
                raise ValueError(f"layer version {d['version']} is newer than this jaxik reads")
            names = tuple(str(n) for n in d["bone_names"])
            levels = []
            for k, lv in enumerate(d["levels"]):
                cp = np.asarray(lv["control_points"], dtype=np.float64)
                if cp.ndim != 2 or cp.shape[1] != 3 + 3 * len(names):
                    raise ValueError(
                        f"level {k} control points have shape {cp.shape}, expected "
                        f"(cells + 3, {3 + 3 * len(names)})"
                    )
                if not np.all(np.isfinite(cp)):
                    raise ValueError(f"level {k} has non-finite control points")
                levels.append(BSpline(cp, float(lv["t0"]), float(lv["t1"])))
            if not levels:
                raise ValueError("a layer needs at least one level")
            return cls(
                tuple(levels),
                names,
                int(d["num_frames"]),
                float(d["fps"]),
                float(d.get("scale", 1.0)),
            )
        except (KeyError, TypeError) as e:
            raise ValueError(f"{source}: malformed displacement layer ({e!r})") from None
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None

    def save(self, path: str | os.PathLike) -> None:
        """Write the layer as `.json` or `.npz` (by suffix), atomically."""
        path = Path(path)
        d = self.to_dict()
        if path.suffix.lower() == ".json":
            data = json.dumps(d).encode()
        elif path.suffix.lower() == ".npz":
            import io

            buf = io.BytesIO()
            arrays = {
                f"level{k}": np.asarray(lv["control_points"]) for k, lv in enumerate(d["levels"])
            }
            meta = {k: v for k, v in d.items() if k != "levels"}
            meta["levels"] = [{"t0": lv["t0"], "t1": lv["t1"]} for lv in d["levels"]]
            np.savez(buf, meta=np.asarray(json.dumps(meta)), **arrays)
            data = buf.getvalue()
        else:
            raise ValueError(f"{path}: a layer is saved as .json or .npz, not {path.suffix!r}")
        from .io._binary import atomic_write

        atomic_write(path, data)


def load_layer(path: str | os.PathLike) -> DisplacementLayer:
    """Read a layer written by `DisplacementLayer.save` (`.json` or `.npz`)."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}:{e.lineno}: not valid JSON ({e.msg})") from None
        return DisplacementLayer.from_dict(d, str(path))
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                for k, lv in enumerate(meta["levels"]):
                    lv["control_points"] = z[f"level{k}"]
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"{path}: not a displacement layer file ({e})") from None
        return DisplacementLayer.from_dict(meta, str(path))
    raise ValueError(f"{path}: a layer is read from .json or .npz, not {path.suffix!r}")


def apply_layers(
    motion: Motion, layers: Sequence[DisplacementLayer], skeleton: Skeleton | None = None
) -> Motion:
    """A motion with several layers added in order."""
    for layer in layers:
        motion = layer.apply(motion, skeleton)
    return motion


# ---------------------------------------------------------------------------------------------
# The edit


@dataclasses.dataclass(frozen=True)
class LevelReport:
    level: int
    cells: int
    max_error: float
    mean_error: float
    seconds: float
    ik_seconds: float
    step: float = 1.0  # 1 = the level as fitted; < 1 = damped by the safeguard; 0 = dropped


@dataclasses.dataclass(frozen=True)
class ConstraintReport:
    """One constraint's outcome: its worst position error over its frames, and whether it holds.

    For a `Reach` the frames are the held ones (not the ease); for a `Pin` all of its frames.
    The error is the position's (a target's rotation is not checked here). For a target found
    out of reach before solving, `limit` is the farthest the chain can reach from the root
    (chain length plus the allowed root shift) and `distance` the target's distance from the
    root; both are `nan` otherwise.
    """

    name: str
    bone: str
    frames: tuple[int, int]
    max_error: float
    holds: bool
    distance: float = float("nan")
    limit: float = float("nan")

    @property
    def reachable(self) -> bool:
        return not self.distance > self.limit


@dataclasses.dataclass(frozen=True)
class EditReport:
    """What an edit did: per level the error and time; per constraint its error; locality.

    **Fields:** `levels` (`LevelReport`s), `initial_max_error`, `tol`, `converged` (every
    constraint within `tol`), `constrained_frames` (frames solved by IK), `seconds`;
    `constraints` (`ConstraintReport`s), `unchanged_frames` of `num_frames` (frames whose
    every channel is exactly as in the input), `windows` (frame ranges `(start, stop)` where
    the edit may differ from zero), `root_shift` (largest root displacement), `root_accel` and
    `root_accel_original` (largest per-frame root acceleration inside the windows, edited and
    input), `up` (how the up axis was decided) and `height` (standing height used for the
    defaults), `max_root_shift`.
    """

    levels: tuple[LevelReport, ...]
    initial_max_error: float
    tol: float
    converged: bool
    constrained_frames: int
    seconds: float
    constraints: tuple[ConstraintReport, ...] = ()
    unchanged_frames: int = 0
    num_frames: int = 0
    windows: tuple[tuple[int, int], ...] = ()
    root_shift: float = 0.0
    root_accel: float = 0.0
    root_accel_original: float = 0.0
    up: str = ""
    height: float = float("nan")
    max_root_shift: float = float("nan")

    @property
    def failed(self) -> tuple[ConstraintReport, ...]:
        """The constraints that do not hold."""
        return tuple(c for c in self.constraints if not c.holds)

    def table(self) -> str:
        rows = [
            "| level | cells | step | max error | mean error | IK s | level s |",
            "|---:|---:|---:|---:|---:|---:|---:|",
            f"| start | - | - | {self.initial_max_error:.3g} | - | - | - |",
        ]
        for lv in self.levels:
            rows.append(
                f"| {lv.level} | {lv.cells} | {lv.step:g} | {lv.max_error:.3g} | "
                f"{lv.mean_error:.3g} | "
                f"{lv.ik_seconds:.3f} | {lv.seconds:.3f} |"
            )
        return "\n".join(rows)

    def constraint_table(self) -> str:
        """Every constraint with its final error and whether it holds, as a markdown table."""
        rows = ["| constraint | frames | max error | holds |", "|---|---|---:|---|"]
        for c in self.constraints:
            a, b = c.frames
            rows.append(
                f"| {c.name} | {a}:{b} | {c.max_error:.3g} | {'yes' if c.holds else 'NO'} |"
            )
        return "\n".join(rows)

    def summary(self) -> str:
        """A few lines: convergence, failures by name, locality and the root's smoothness."""
        spans = ", ".join(f"{a}:{b}" for a, b in self.windows) or "none"
        lines = [
            f"converged: {self.converged} (tolerance {self.tol:.3g}); up axis {self.up}, "
            f"height {self.height:.4g}",
            f"frames the edit leaves exactly unchanged: {self.unchanged_frames} of "
            f"{self.num_frames} (edit windows {spans})",
            f"root: largest shift {self.root_shift:.3g} (cap {self.max_root_shift:.3g}); "
            f"largest per-frame acceleration in the windows {self.root_accel:.3g} "
            f"(input {self.root_accel_original:.3g})",
        ]
        if self.failed:
            lines.append(
                "failed: " + "; ".join(f"{c.name} (error {c.max_error:.3g})" for c in self.failed)
            )
        return "\n".join(lines)


class UnreachableError(ValueError):
    """Targets that no pose can meet, found before solving; `constraints` names them."""

    def __init__(self, constraints: Sequence[ConstraintReport]):
        self.constraints = tuple(constraints)
        parts = [
            f"{c.name}: the target is {c.distance:.4g} from the root, but the chain reaches "
            f"at most {c.limit:.4g} (bone lengths plus the allowed root shift)"
            for c in self.constraints
        ]
        super().__init__("unreachable: " + "; ".join(parts))


@dataclasses.dataclass(frozen=True)
class Edit:
    """The edited motion, the displacement layer that makes it, and the report."""

    motion: Motion
    layer: DisplacementLayer
    report: EditReport


class _Constraints(eqx.Module):
    """All constraints as dense per-frame arrays over the frames solved by IK.

    Which frames those are is not part of it (the plan keeps them): the IK compiled for one
    window serves a window of the same length anywhere in the clip.
    """

    pos_bones: tuple[int, ...] = eqx.field(static=True)
    positions: Array  # (F, P, 3)
    pos_weights: Array  # (F, P) 1 where active
    rot_bones: tuple[int, ...] = eqx.field(static=True)
    rotations: Array  # (F, R, 4)
    rot_weights: Array  # (F, R)
    root_weights: Array  # (F,) weight of the root-stay target (the root where it is)


@dataclasses.dataclass
class _Plan:
    cons: _Constraints
    locked: tuple[int, ...]
    frames: np.ndarray  # (F,) the solved frames, sorted
    support: np.ndarray  # (n,) bool: frames the edit may change
    hold: np.ndarray  # (F, P) bool: samples that are constraints (not ease)
    items: list  # (constraint, bone index, (a, b), ease or None for a pass-through pin)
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


# How much coarser than a level's lattice the root's displacement is fitted.
_ROOT_COARSER = 4

# The narrowest ease: a cubic B-spline bump on a one-frame lattice spans 4 frames, and the
# frames where the edit must be exactly zero may not fall inside any surviving basis function.
_MIN_EASE = 3.0


def _plan(
    skeleton: Skeleton,
    motion: Motion,
    constraints,
    world_pos: np.ndarray,
    world_rot: np.ndarray,
    default_ease: float,
    root_weight: float,
    limb_ends: frozenset[int] = frozenset(),
) -> _Plan:
    n = motion.num_frames
    items, locked = [], []
    for c in constraints:
        if isinstance(c, Reach):
            a, b = c.frames
            if a < 0 or b > n:
                at = f"frame {a}" if b == a + 1 else f"frames {a}:{b}"
                raise ValueError(f"{c.name}: {at} outside the motion's frames 0..{n - 1}")
            e = default_ease if c.ease is None else c.ease
            items.append((c, skeleton.index(c.bone), (a, b), max(e, _MIN_EASE)))
        elif isinstance(c, Pin):
            a, b = c.frames
            if a < 0 or b > n:
                raise ValueError(f"{c.name}: frames {a}:{b} are outside the motion's 0:{n}")
            e = None
            if c.position is not None:
                e = max(default_ease if c.ease is None else c.ease, _MIN_EASE)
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
    pos_bones = tuple(sorted({b for _, b, _, _ in items}))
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
        target = np.asarray(c.position)
        positions[on, k] = (1 - s[on, None]) * world_pos[frames[on], b] + s[on, None] * target
        pw[on, k] = 1.0
        hold[on, k] = s[on] >= 1.0
        if b in rot_bones:
            r = rot_bones.index(b)
            rotation = getattr(c, "rotation", None)
            if rotation is None:
                rw[on, r] = 0.0  # this target leaves the bone's orientation free
            else:
                q = np.asarray(
                    quat.slerp(world_rot[frames[on], b], np.asarray(rotation), s[on, None])
                )
                rotations[on, r] = q
                rw[on, r] = 1.0
    root_w = np.full(F, float(root_weight))
    if 0 in pos_bones:  # a target on the root itself: the root-stay pull must not fight it
        root_w[pw[:, pos_bones.index(0)] > 0] = 0.0
    dtype = motion.pose.rotations.dtype
    cons = _Constraints(
        pos_bones,
        jnp.asarray(positions, dtype),
        jnp.asarray(pw, dtype),
        rot_bones,
        jnp.asarray(rotations, dtype),
        jnp.asarray(rw, dtype),
        jnp.asarray(root_w, dtype),
    )
    eases = [e for *_, e in items if e is not None]
    return _Plan(
        cons=cons,
        frames=frames,
        locked=tuple(sorted(set(locked))),
        support=support,
        hold=hold,
        items=items_reported,
        min_ease=min(eases, default=default_ease),
    )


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


def _check_reach(skeleton, plan: _Plan, world_pos, max_root_shift, tol) -> list[ConstraintReport]:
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
        dist = np.linalg.norm(np.asarray(c.position) - world_pos[f, 0], axis=-1)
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


def _cell_mask(support: np.ndarray, cells: int, size: int, dtype=np.float64) -> np.ndarray:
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


def _ik_scale(skeleton: Skeleton) -> float:
    """The length the IK measures position errors in: twice the longest root-to-leaf chain.

    About the standing height of a human, and a property of the skeleton alone (its rest
    offsets' lengths, whatever their directions), so every clip of a skeleton, of any length
    or pose, runs one compiled IK (the scale is a static part of the problem).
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


def _default_solver(skeleton: Skeleton, constraints):
    """The paper's whole-body solver when it can meet every constraint, else LM.

    Limbs in closed form are what make a reach read as a reach: a joint-space least-squares
    step spreads the motion over every joint in proportion to its lever arm, so the spine,
    with the longest, bends most and the head dips for a hand that only had to rise. But
    `WholeBody` moves only the root, pelvis, chest and its two-bone limbs, so it is chosen
    only when every target is on a limb end (a pin that keeps the path may also sit one bone
    below one: a toe) of a limb with no locked bone; a reach of the head, an elbow or a
    finger, or a locked arm, goes to Levenberg-Marquardt, which bends any joint.
    """
    from . import solvers as ik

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


def _limb_ends(skeleton: Skeleton, solver) -> frozenset[int]:
    """The end bones a `WholeBody` solver places in closed form (none for another solver)."""
    from . import solvers as ik

    if not isinstance(solver, ik.WholeBody):
        return frozenset()
    limbs = solver.limbs if solver.limbs is not None else ik.guess_limbs(skeleton)
    return frozenset(skeleton.index(chain[-1]) for chain in limbs.limbs().values())


def _root_accel(root: np.ndarray, frames: np.ndarray) -> float:
    """Largest per-frame acceleration `|p[f+1] - 2 p[f] + p[f-1]|` at the interior `frames`."""
    f = frames[(frames > 0) & (frames < len(root) - 1)]
    if not len(f):
        return 0.0
    acc = root[f + 1] - 2 * root[f] + root[f - 1]
    return float(np.linalg.norm(acc, axis=-1).max())


def _constraint_errors(skeleton: Skeleton, pose: Pose, cons: _Constraints) -> Array:
    """Per solved frame and target bone, the position error (0 where there is no target)."""
    world = fk(skeleton, pose)
    p = world.positions[:, list(cons.pos_bones)]
    e = jnp.sqrt(jnp.sum((p - cons.positions) ** 2, axis=-1)) * cons.pos_weights
    return e


def edit(
    skeleton: Skeleton,
    motion: Motion,
    constraints: Sequence[Reach | Pin | Lock],
    *,
    ease: float | None = None,
    up_axis: int | str | Up | None = None,
    max_root_shift: float | None = None,
    root_weight: float = 1.0,
    check_reach: bool = True,
    base_cells: int | None = None,
    max_levels: int | None = None,
    tol: float | None = None,
    solver=None,
    ik_steps: int = 30,
    rest_weight: float = 1e-3,
    progress: Callable[[LevelReport], None] | None = None,
) -> Edit:
    """Edit a motion so that constraints hold, with a hierarchical displacement map.

    **Arguments:**
    - `skeleton`, `motion`: the base motion.
    - `constraints`: `Reach`, `Pin` and `Lock` objects.
    - `ease`: default blend in/out, in frames, for constraints without their own; default
      0.5 s at the clip's fps (at least 3 frames). Outside every target's frames plus ease the
      edit is exactly zero on every channel.
    - `up_axis`: `"X"`/`"Y"`/`"Z"` (or 0/1/2) to override the up axis; by default it and the
      standing height come from the motion (`jaxik.ground.estimate_up`).
    - `max_root_shift`: about the farthest the root may move for the edit (the IK samples
      are capped; the fitted curve may pass it by a few per cent); default 10 % of the
      standing height. Targets beyond the chain's length plus this from the root are
      unreachable.
    - `root_weight`: IK weight of the pull that keeps the root where it is (a target weighs 1,
      a joint's pull `rest_weight`), so the joints do the reaching; 0 lets the root move as
      freely as the joints (up to `max_root_shift`).
    - `check_reach`: raise `UnreachableError` before solving when a target is out of reach;
      `False` solves anyway (the report marks the failures).
    - `base_cells`: cells of the coarsest level; default a cell width of a third of the
      smallest ease, so the coarsest level is one smooth bump the width of the blend.
    - `max_levels`: most levels to fit. Cells double per level up to about one cell per frame;
      levels past that refit the remaining error at that finest size. Default: up to 4 such
      extra passes.
    - `tol`: stop once every constraint is within this distance; default `1e-3` of the
      standing height.
    - `solver`: the IK solver for the solved frames; default the paper's whole-body solver
      (`jaxik.solvers.WholeBody`, limbs in closed form) when every target is on a hand or
      foot (or a pinned toe) of an unlocked limb that `guess_limbs` recognises,
      Levenberg-Marquardt otherwise.
    - `ik_steps`: IK iterations per level.
    - `rest_weight`: pull of the IK towards the current pose (minimal displacement).
    - `progress`: called with each level's report as it finishes.

    **Returns:** `Edit(motion, layer, report)`; `report.converged` is true only when every
    constraint holds, and `report.failed` names those that do not.
    """
    from .ground import estimate_up

    t_start = time.perf_counter()
    n = motion.num_frames
    if n < 2:
        raise ValueError("edit needs a motion of at least 2 frames")
    up = estimate_up(skeleton, motion, up_axis)
    height = up.height
    tol = 1e-3 * height if tol is None else float(tol)
    if not tol >= 0:
        raise ValueError(f"tol must be a non-negative length, got {tol}")
    if not rest_weight >= 0:
        raise ValueError(f"rest_weight must be a non-negative number, got {rest_weight!r}")
    if not root_weight >= 0:
        raise ValueError(f"root_weight must be a non-negative number, got {root_weight!r}")
    default_ease = 0.5 * motion.fps if ease is None else _ease_frames(ease, "edit")
    max_root_shift = 0.1 * height if max_root_shift is None else float(max_root_shift)
    if not max_root_shift >= 0:
        raise ValueError(f"max_root_shift must be a non-negative length, got {max_root_shift}")

    if solver is None:
        solver = _default_solver(skeleton, constraints)
    world = jax.jit(fk)(skeleton, motion.pose)
    world_pos = np.asarray(world.positions, np.float64)
    world_rot = np.asarray(world.rotations, np.float64)
    plan = _plan(
        skeleton,
        motion,
        constraints,
        world_pos,
        world_rot,
        default_ease,
        root_weight,
        _limb_ends(skeleton, solver),
    )
    unreachable = _check_reach(skeleton, plan, world_pos, max_root_shift, tol)
    if unreachable and check_reach:
        raise UnreachableError(unreachable)
    cons, locked = plan.cons, plan.locked

    if base_cells is None:
        base_cells = max(1, math.ceil((n - 1) / max(plan.min_ease / 3.0, 1.0)))
    if base_cells < 1:
        raise ValueError(f"base_cells must be at least 1, got {base_cells}")
    finest = base_cells
    while finest < n - 1:
        finest *= 2
    if max_levels is None:
        # double up to about one cell per frame, then up to 4 more passes at that finest level
        max_levels = int(round(math.log2(finest / base_cells))) + 5
    if max_levels < 1:
        raise ValueError(f"max_levels must be at least 1, got {max_levels}")

    frames = plan.frames
    ik_scale = _ik_scale(skeleton)
    dtype = motion.pose.rotations.dtype
    pull = jnp.asarray(rest_weight, dtype)  # data: no recompile
    cap = jnp.asarray(max_root_shift, dtype)
    input_root = jnp.asarray(motion.pose.root_position[frames], dtype) if len(frames) else None
    hold = jnp.asarray(plan.hold, dtype)
    times = jnp.asarray(frames, dtype)
    t_end = float(n - 1)
    all_frames = jnp.arange(n, dtype=dtype)

    current = motion
    levels: list[BSpline] = []
    reports: list[LevelReport] = []
    initial = 0.0
    if len(frames):
        err = np.asarray(_errors(skeleton, current.pose[frames], cons) * hold)
        initial = float(err.max())
        channel_weights = _channel_weights(skeleton, cons, locked)
        columns, group = _weight_groups(channel_weights, channel_weights.shape[1])
        weights = jnp.asarray(columns, dtype)
    converged = initial <= tol
    level = 0
    while not converged and level < max_levels:
        t0 = time.perf_counter()
        cells = min(base_cells * 2**level, finest)
        sub = current.pose[frames]
        solved = _solve_frames(skeleton, cons, sub, locked, solver, ik_steps, pull, ik_scale)
        jax.block_until_ready(solved.rotations)
        t_ik = time.perf_counter() - t0
        m = np.int32(cells)
        mask = jnp.asarray(_cell_mask(plan.support, cells, finest, dtype), dtype)
        fit_args = (sub, solved, input_root, cap, times, weights, group)
        cp = _fit_level(*fit_args, m, finest, t_end) * mask[:, None]
        root_cells = max(base_cells, cells // _ROOT_COARSER)
        if root_cells < cells:
            # The root is fitted on a lattice 4 times coarser (never coarser than the coarsest)
            # and refined exactly to this one: the root displacement stays a sum of smooth
            # bumps (a root curve as fine as the joints' is what makes the whole body pop),
            # while later levels can still correct it. The same compiled fit (cells are data).
            coarse = _fit_level(*fit_args, np.int32(root_cells), finest, t_end)
            keep = _cell_mask(plan.support, root_cells, finest, dtype)[: root_cells + 3, None]
            root = np.asarray(coarse)[: root_cells + 3, :3] * keep
            for _ in range(round(math.log2(cells // root_cells))):
                root = _refine(root, np)
            cp = np.array(cp)  # host: shapes change per level, so no eager device op compiles
            cp[: cells + 3, :3] = root
            cp = jnp.asarray(cp)
        # Safeguard: a level may overshoot where constraints of different frames compete;
        # halve it until the worst error does not grow (or drop it), so levels never hurt.
        prev = reports[-1].max_error if reports else initial
        for scale in (1.0, 0.5, 0.25, 0.0):
            trial = _apply_curve(sub, cp * scale, m, times, t_end)
            err = np.asarray(_errors(skeleton, trial, cons) * hold)
            if err.max() <= prev or scale == 0.0:
                break
        if scale > 0.0:
            cp = cp * scale
            levels.append(BSpline(np.asarray(cp)[: cells + 3], 0.0, t_end))  # host slice
            current = Motion(_apply_curve(current.pose, cp, m, all_frames, t_end), current.fps)
        else:
            err = np.asarray(_errors(skeleton, sub, cons) * hold)
        rep = LevelReport(
            level,
            cells,
            float(err.max()),
            float(err[plan.hold].mean()) if plan.hold.any() else 0.0,
            time.perf_counter() - t0,
            t_ik,
            scale,
        )
        reports.append(rep)
        if progress is not None:
            progress(rep)
        converged = rep.max_error <= tol
        level += 1

    if not levels:  # already satisfied: an empty (zero) layer
        levels.append(
            BSpline(
                jnp.zeros((base_cells + 3, 3 + 3 * skeleton.num_bones), dtype), 0.0, float(n - 1)
            )
        )
    layer = DisplacementLayer(tuple(levels), skeleton.names, n, motion.fps)
    report = _final_report(
        skeleton, motion, current, plan, unreachable, world_pos, tol, up, max_root_shift
    )
    report = dataclasses.replace(
        report,
        levels=tuple(reports),
        initial_max_error=initial,
        constrained_frames=len(frames),
        seconds=time.perf_counter() - t_start,
    )
    return Edit(current, layer, report)


def _final_report(
    skeleton, before: Motion, after: Motion, plan: _Plan, unreachable, world_pos, tol, up, cap
) -> EditReport:
    after_pos = np.asarray(jax.jit(fk)(skeleton, after.pose).positions, np.float64)
    flagged = {c.name: c for c in unreachable}
    out = []
    for c, b, (a, stop), e in plan.items:
        if e is None:
            target = world_pos[a:stop, b]
        else:
            target = np.asarray(c.position)
        err = float(np.linalg.norm(after_pos[a:stop, b] - target, axis=-1).max())
        d = flagged.get(c.name)
        out.append(
            ConstraintReport(
                c.name,
                skeleton.names[b],
                (a, stop),
                err,
                err <= tol,
                d.distance if d else float("nan"),
                d.limit if d else float("nan"),
            )
        )
    r0 = np.asarray(before.pose.root_position, np.float64)
    r1 = np.asarray(after.pose.root_position, np.float64)
    same = np.all(
        np.asarray(before.pose.rotations) == np.asarray(after.pose.rotations), axis=(1, 2)
    ) & np.all(r0 == r1, axis=1)
    inside = np.flatnonzero(plan.support)
    return EditReport(
        levels=(),
        initial_max_error=0.0,
        tol=tol,
        converged=all(c.holds for c in out),
        constrained_frames=0,
        seconds=0.0,
        constraints=tuple(out),
        unchanged_frames=int(same.sum()),
        num_frames=before.num_frames,
        windows=tuple(_runs(plan.support)),
        root_shift=float(np.linalg.norm(r1 - r0, axis=-1).max()),
        root_accel=_root_accel(r1, inside),
        root_accel_original=_root_accel(r0, inside),
        up=up.describe(),
        height=up.height,
        max_root_shift=cap,
    )


def _channel_weights(skeleton: Skeleton, cons: _Constraints, locked) -> np.ndarray:
    """Per solved frame and displacement channel, whether the IK there determines it.

    A bone's rotation is determined at a frame only if it lies on the path from the root to a
    bone constrained at that frame; elsewhere the IK leaves it alone (a zero that says
    nothing), and counting that zero would fight the constraints of other frames (a foot pin
    next to a hand reach would pull the arm back). So those samples get weight 0, and each
    channel is fitted from the frames that constrain it. Root translation is determined at
    every solved frame.
    """
    active = np.zeros((cons.pos_weights.shape[0], skeleton.num_bones), bool)
    pw, rw = np.asarray(cons.pos_weights) > 0, np.asarray(cons.rot_weights) > 0
    for bones, w in ((cons.pos_bones, pw), (cons.rot_bones, rw)):
        for k, b in enumerate(bones):
            for j in (b, *skeleton.ancestors(b)):
                active[:, j] |= w[:, k]
    active[:, list(locked)] = False
    root = np.ones((cons.pos_weights.shape[0], 3))
    return np.concatenate([root, np.repeat(active, 3, axis=1).astype(float)], axis=1)


@functools.partial(jax.jit, static_argnames=("size", "t_end"))
def _fit_level(sub, solved, input_root, cap, times, weights, group, cells, size, t_end):
    """One level's control points from the IK displacement samples, `(size + 3, channels)`.

    The root's total displacement from `input_root` is first limited to `cap`. Every channel
    is fitted from its own samples (`weights[:, group[c]]`); channels sharing a weight
    pattern share the local solves. `cells` is traced and the buffer padded to the finest
    lattice (`size`), so all levels of an edit run one compiled function; rows past
    `cells + 2` are zero.
    """
    total = solved.root_position - input_root
    norm = jnp.sqrt(jnp.sum(total * total, axis=-1, keepdims=True))
    limited = total * jnp.minimum(1.0, cap / jnp.maximum(norm, jnp.finfo(norm.dtype).tiny))
    d_root = input_root + limited - sub.root_position
    d_rot = quat.difference(sub.rotations, solved.rotations)
    values = jnp.concatenate([d_root, d_rot.reshape(d_rot.shape[0], -1)], axis=1)
    rcond = 1000 * jnp.finfo(values.dtype).eps
    return _fit_qi_grouped(times, values, weights, group, 0.0, t_end, rcond, cells, size)


@functools.partial(jax.jit, static_argnames=("t_end",))
def _apply_curve(pose, control_points, cells, frames, t_end):
    """`pose (+) curve(frames)` for poses with a leading frame axis matching `frames`."""
    flat = _evaluate_padded(control_points, cells, 0.0, t_end, frames)
    rot = flat[:, 3:].reshape(flat.shape[0], -1, 3)
    return _displace(pose, flat[:, :3], rot)


@eqx.filter_jit
def _solve_frames(
    skeleton, cons: _Constraints, sub: Pose, locked, solver, steps, rest_weight, scale
):
    """IK at every solved frame at once, each from its current pose.

    Module-level and jitted on its arguments (the constraint arrays are data), so repeated
    edits with the same solved frames, bones and solver reuse one compilation. The root-stay
    target pulls the root towards where it is with `root_weight`, far above the joints' pull
    (`rest_weight`), so the joints do the reaching and the root moves only for what they cannot
    reach; as it pulls towards the current pose, not the input, later levels can move the root
    further and the constraints are still met exactly (up to `max_root_shift`).
    """
    from . import solvers as ik

    targets = (
        [
            ik.PositionTarget(b, cons.positions[:, k], weight=cons.pos_weights[:, k])
            for k, b in enumerate(cons.pos_bones)
        ]
        + [
            ik.OrientationTarget(b, cons.rotations[:, k], weight=cons.rot_weights[:, k])
            for k, b in enumerate(cons.rot_bones)
        ]
        + [ik.PositionTarget(0, fk(skeleton, sub).positions[:, 0], weight=cons.root_weights)]
    )
    problem = ik.Problem(skeleton, targets, locked=locked, rest_weight=rest_weight, scale=scale)
    return ik.solve_clip(problem, Motion(sub, 1.0), solver, max_steps=steps).pose


_errors = jax.jit(_constraint_errors)


# ---------------------------------------------------------------------------------------------
# Key frames


@dataclasses.dataclass
class Keyframes:
    """Sparse keys: per bone `(time, local rotation)` and for the root `(time, translation)`.

    Times are in seconds. `to_motion` interpolates them (slerp, or a cubic B-spline in the
    tangent space); `to_layer` turns them into a displacement layer on top of an existing
    motion, which is how the paper combines keys set live with reused motion data.
    """

    rotation_keys: dict[str, list[tuple[float, tuple[float, float, float, float]]]] = (
        dataclasses.field(default_factory=dict)
    )
    root_keys: list[tuple[float, tuple[float, float, float]]] = dataclasses.field(
        default_factory=list
    )

    def set_rotation(self, bone: str, t: float, rotation) -> Keyframes:
        r = np.asarray(rotation, np.float64)
        if r.shape != (4,) or not np.all(np.isfinite(r)) or np.linalg.norm(r) < 1e-8:
            raise ValueError(
                f"key for {bone!r} at t={t}: rotation must be 4 finite numbers, got {r.tolist()}"
            )
        keys = [k for k in self.rotation_keys.get(bone, []) if k[0] != float(t)]
        keys.append((float(t), tuple(r / np.linalg.norm(r))))
        self.rotation_keys[bone] = sorted(keys)
        return self

    def set_root(self, t: float, translation) -> Keyframes:
        p = np.asarray(translation, np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(
                f"root key at t={t}: translation must be 3 finite numbers, got {p.tolist()}"
            )
        self.root_keys = sorted(
            [k for k in self.root_keys if k[0] != float(t)] + [(float(t), tuple(p))]
        )
        return self

    @classmethod
    def from_motion(cls, skeleton: Skeleton, motion: Motion, every: int = 10) -> Keyframes:
        """Keys every `every` frames (and at the last frame) of an existing motion."""
        idx = sorted(set(range(0, motion.num_frames, max(1, every))) | {motion.num_frames - 1})
        rot = np.asarray(motion.pose.rotations, np.float64)
        root = np.asarray(motion.pose.root_position, np.float64)
        k = cls()
        for f in idx:
            t = f / motion.fps
            k.set_root(t, root[f])
            for b, name in enumerate(skeleton.names):
                if not skeleton.end_sites[b]:
                    k.set_rotation(name, t, rot[f, b])
        return k

    def _check(self, skeleton: Skeleton) -> None:
        for name in self.rotation_keys:
            skeleton.index(name)

    def to_motion(
        self,
        skeleton: Skeleton,
        fps: float,
        *,
        num_frames: int | None = None,
        interpolation: str = "slerp",
    ) -> Motion:
        """Interpolate the keys into a motion (bones without keys keep their rest rotation).

        **Arguments:** `interpolation` is `"slerp"` (piecewise, C0) or `"bspline"` (a cubic
        B-spline through the keys' rotation vectors relative to the rest pose: smooth).
        """
        self._check(skeleton)
        if interpolation not in ("slerp", "bspline"):
            raise ValueError(f"interpolation must be 'slerp' or 'bspline', got {interpolation!r}")
        last = max(
            [k[0] for keys in self.rotation_keys.values() for k in keys]
            + [k[0] for k in self.root_keys]
            + [0.0]
        )
        n = int(num_frames) if num_frames is not None else int(round(last * fps)) + 1
        t = np.arange(n) / fps
        rest = np.asarray(skeleton.rest_rotations, np.float64)
        rot = np.tile(rest, (n, 1, 1))
        for name, keys in self.rotation_keys.items():
            b = skeleton.index(name)
            kt = np.array([k[0] for k in keys])
            kq = np.array([k[1] for k in keys])
            rot[:, b] = _interp_rotations(kt, kq, t, rest[b], interpolation)
        root = np.zeros((n, 3))
        if self.root_keys:
            kt = np.array([k[0] for k in self.root_keys])
            kp = np.array([k[1] for k in self.root_keys])
            root = _interp_values(kt, kp, t, interpolation)
        return Motion(Pose(root, rot), fps)

    def to_layer(
        self, skeleton: Skeleton, motion: Motion, cells: int | None = None
    ) -> DisplacementLayer:
        """A displacement layer that makes `motion` pass through these keys (for keyed bones)."""
        self._check(skeleton)
        n = motion.num_frames
        times_s = sorted(
            {k[0] for keys in self.rotation_keys.values() for k in keys}
            | {k[0] for k in self.root_keys}
        )
        if not times_s:
            raise ValueError("no keys to make a layer from")
        frames = np.array([min(max(t * motion.fps, 0.0), n - 1) for t in times_s])
        fi = np.clip(np.round(frames).astype(int), 0, n - 1)
        cells = cells or max(1, min(len(frames) * 2, n - 1))
        levels: list[BSpline] = []
        current = motion
        # A few residual passes (levels of the same size): sparse keys give rank-deficient
        # local fits, so one pass need not hit them exactly; each pass fits what is left.
        for _ in range(24):
            rot = np.asarray(current.pose.rotations, np.float64)
            root = np.asarray(current.pose.root_position, np.float64)
            d_root = np.zeros((len(frames), 3))
            d_rot = np.zeros((len(frames), skeleton.num_bones, 3))
            w = np.zeros(len(frames))
            for k, t in enumerate(times_s):
                for name, keys in self.rotation_keys.items():
                    for kt, kq in keys:
                        if kt == t:
                            b = skeleton.index(name)
                            d_rot[k, b] = np.asarray(quat.difference(rot[fi[k], b], np.asarray(kq)))
                            w[k] = 1.0
                for kt, kp in self.root_keys:
                    if kt == t:
                        d_root[k] = np.asarray(kp) - root[fi[k]]
                        w[k] = 1.0
            if levels and max(np.abs(d_rot).max(), np.abs(d_root).max()) < 1e-10:
                break
            curve = fit_displacement(frames, d_root, d_rot, cells, w, t0=0.0, t1=float(n - 1))
            levels.append(curve)
            current = DisplacementLayer((curve,), skeleton.names, n, motion.fps).apply(current)
        return DisplacementLayer(tuple(levels), skeleton.names, n, motion.fps)


def _interp_values(kt, kv, t, interpolation):
    if len(kt) == 1:
        return np.tile(kv[0], (len(t), 1))
    if interpolation == "slerp":
        return np.stack([np.interp(t, kt, kv[:, c]) for c in range(kv.shape[1])], axis=-1)
    cells = max(1, len(kt) - 1)
    curve = fit_quasi_interpolant(kt, kv, cells, t0=kt[0], t1=kt[-1])
    return np.asarray(curve.evaluate(np.clip(t, kt[0], kt[-1])))


def _interp_rotations(kt, kq, t, rest, interpolation):
    if interpolation == "slerp":
        i = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 1)
        j = np.minimum(i + 1, len(kt) - 1)
        span = np.where(j > i, kt[j] - kt[i], 1.0)
        u = np.clip((t - kt[i]) / span, 0.0, 1.0)
        return np.asarray(quat.slerp(kq[i], kq[j], u))
    # tangent space around the rest rotation, made continuous across key signs
    v = np.asarray(quat.difference(np.broadcast_to(rest, kq.shape), kq))
    vt = _interp_values(kt, v, t, "bspline")
    return np.asarray(quat.multiply(np.broadcast_to(rest, (len(t), 4)), quat.exp(vt)))
