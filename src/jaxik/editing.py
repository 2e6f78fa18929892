"""Motion editing with hierarchical displacement maps (Lee & Shin 1999; Ju & Im 2008, ch. 3).

An edit adds a smooth displacement to a motion so that constraints hold: a hand reaches a
point at a frame (`Reach`), a foot stays planted over a range (`Pin`), a bone is never edited
(`Lock`). Level `l` of the edit solves IK at every constrained frame of the current motion,
turns the solutions into displacement samples (root translation and `ln(q^-1 q_target)` per
bone), fits them with one cubic B-spline level of `base_cells * 2**l` cells (the
quasi-interpolant of `jaxik.bspline`), and applies it to every frame (`p + v`, `q exp(v)`).
Levels stop once every constraint is within `tol`. Frames far from every constraint get no
samples, so the displacement there is exactly zero.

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
    _weight_groups,
    evaluate_displacement,
    fit_displacement,
    fit_quasi_interpolant,
)
from .fk import fk
from .pose import Motion, Pose
from .skeleton import Skeleton

__all__ = [
    "Reach",
    "Pin",
    "Lock",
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


@dataclasses.dataclass(frozen=True)
class Reach:
    """Put `bone` at world `position` at `frame` (optionally with world `rotation`, wxyz)."""

    bone: str | int
    frame: int
    position: tuple[float, float, float]
    rotation: tuple[float, float, float, float] | None = None

    def __post_init__(self):
        object.__setattr__(
            self, "position", _vec(self.position, 3, f"Reach({self.bone!r}).position")
        )
        if self.rotation is not None:
            r = _vec(self.rotation, 4, f"Reach({self.bone!r}).rotation")
            n = math.sqrt(sum(x * x for x in r))
            if n < 1e-8:
                raise ValueError(f"Reach({self.bone!r}).rotation is a zero quaternion")
            object.__setattr__(self, "rotation", tuple(x / n for x in r))


@dataclasses.dataclass(frozen=True)
class Pin:
    """Hold `bone` in place over frames `start <= f < stop` (a foot plant).

    `position=None` keeps the bone where it is in the original motion, frame by frame, so the
    edit cannot drag it; a `position` holds it at that one world point over the whole range
    (which also removes sliding, e.g. pass the mean of the original positions). Pins of
    neighbouring bones (ankle and toe) stay consistent with the default; fixed points must be
    chosen consistently by the caller, or they may be unreachable together.
    """

    bone: str | int
    frames: tuple[int, int]
    position: tuple[float, float, float] | None = None

    def __post_init__(self):
        fr = self.frames
        if isinstance(fr, range | slice):
            if fr.step not in (None, 1):
                raise ValueError(
                    f"Pin({self.bone!r}) frames must be contiguous, got step {fr.step}"
                )
            fr = (fr.start, fr.stop)
        if len(fr) != 2 or int(fr[0]) >= int(fr[1]):
            raise ValueError(
                f"Pin({self.bone!r}) frames must be (start, stop) with start < stop, got {fr}"
            )
        object.__setattr__(self, "frames", (int(fr[0]), int(fr[1])))
        if self.position is not None:
            object.__setattr__(
                self, "position", _vec(self.position, 3, f"Pin({self.bone!r}).position")
            )


@dataclasses.dataclass(frozen=True)
class Lock:
    """Never edit the local rotation of `bone` (the paper's lock function)."""

    bone: str | int


def _vec(x, n: int, what: str) -> tuple[float, ...]:
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.shape != (n,):
        raise ValueError(f"{what} needs {n} numbers, got {np.asarray(x).tolist()}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} has a non-finite value: {a.tolist()}")
    return tuple(float(v) for v in a)


def detect_contacts(
    skeleton: Skeleton,
    motion: Motion,
    bones: Sequence[str | int],
    *,
    height_tol: float | None = None,
    speed_tol: float | None = None,
    min_frames: int = 3,
) -> list[Pin]:
    """Find ground-contact ranges of `bones` (low and slow) and return them as `Pin`s.

    A frame is in contact when the bone is within `height_tol` of its lowest height in the
    clip and moves slower than `speed_tol`. Defaults are relative to the skeleton's height `H`:
    `height_tol = 0.02 H`, `speed_tol = 0.3 H` per second. Ranges shorter than `min_frames`
    are dropped.

    **Returns:** one `Pin` (position `None`: the bone stays on its original path) per contact range.
    """
    h = skeleton.height()
    height_tol = 0.02 * h if height_tol is None else float(height_tol)
    speed_tol = 0.3 * h if speed_tol is None else float(speed_tol)
    up = skeleton.up_axis()
    idx = [skeleton.index(b) for b in bones]
    pos = np.asarray(jax.jit(fk)(skeleton, motion.pose).positions)[:, idx]
    pins: list[Pin] = []
    n = motion.num_frames
    for k, b in enumerate(idx):
        p = pos[:, k]
        height = p[:, up]
        vel = np.zeros(n)
        if n > 1:
            d = np.linalg.norm(np.diff(p, axis=0), axis=-1) * motion.fps
            vel[1:-1] = np.maximum(d[:-1], d[1:]) * 0.5 + np.minimum(d[:-1], d[1:]) * 0.5
            vel[0], vel[-1] = d[0], d[-1]
        contact = (height <= height.min() + height_tol) & (vel <= speed_tol)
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
class EditReport:
    """Per level: cells, max and mean constraint error (skeleton units) and seconds spent."""

    levels: tuple[LevelReport, ...]
    initial_max_error: float
    tol: float
    converged: bool
    constrained_frames: int
    seconds: float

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


@dataclasses.dataclass(frozen=True)
class Edit:
    """The edited motion, the displacement layer that makes it, and the report."""

    motion: Motion
    layer: DisplacementLayer
    report: EditReport


class _Constraints(eqx.Module):
    """All constraints as dense per-frame arrays over the constrained frames."""

    frames: tuple[int, ...] = eqx.field(static=True)  # sorted constrained frame indices
    pos_bones: tuple[int, ...] = eqx.field(static=True)
    positions: Array  # (F, P, 3)
    pos_weights: Array  # (F, P) 1 where active
    rot_bones: tuple[int, ...] = eqx.field(static=True)
    rotations: Array  # (F, R, 4)
    rot_weights: Array  # (F, R)


def _gather_constraints(
    skeleton: Skeleton, motion: Motion, constraints
) -> tuple[_Constraints, tuple[int, ...]]:
    n = motion.num_frames
    reaches, pins, locked = [], [], []
    for c in constraints:
        if isinstance(c, Reach):
            if not 0 <= c.frame < n:
                raise ValueError(
                    f"Reach({c.bone!r}) frame {c.frame} is outside the motion's 0..{n - 1}"
                )
            reaches.append((skeleton.index(c.bone), c))
        elif isinstance(c, Pin):
            a, b = c.frames
            if a < 0 or b > n:
                raise ValueError(f"Pin({c.bone!r}) frames {a}:{b} are outside the motion's 0:{n}")
            pins.append((skeleton.index(c.bone), c))
        elif isinstance(c, Lock):
            locked.append(skeleton.index(c.bone))
        else:
            raise ValueError(f"unknown constraint {c!r}: use Reach, Pin or Lock")
    if not reaches and not pins:
        raise ValueError("edit needs at least one Reach or Pin constraint")

    frames = sorted({c.frame for _, c in reaches} | {f for _, c in pins for f in range(*c.frames)})
    slot = {f: k for k, f in enumerate(frames)}
    pos_bones = tuple(sorted({b for b, _ in reaches} | {b for b, _ in pins}))
    rot_bones = tuple(sorted({b for b, c in reaches if c.rotation is not None}))
    F, P, R = len(frames), len(pos_bones), len(rot_bones)
    positions = np.zeros((F, P, 3))
    pw = np.zeros((F, P))
    rotations = np.tile(np.array([1.0, 0, 0, 0]), (F, max(R, 1), 1))[:, :R]
    rw = np.zeros((F, R))
    world = None
    if any(c.position is None for _, c in pins):
        world = np.asarray(jax.jit(fk)(skeleton, motion.pose).positions)
    for b, c in pins:
        a, e = c.frames
        for f in range(a, e):
            target = np.asarray(c.position) if c.position is not None else world[f, b]
            positions[slot[f], pos_bones.index(b)] = target
            pw[slot[f], pos_bones.index(b)] = 1.0
    for b, c in reaches:  # a Reach overrides a Pin of the same bone at that frame
        positions[slot[c.frame], pos_bones.index(b)] = c.position
        pw[slot[c.frame], pos_bones.index(b)] = 1.0
        if c.rotation is not None:
            rotations[slot[c.frame], rot_bones.index(b)] = c.rotation
            rw[slot[c.frame], rot_bones.index(b)] = 1.0
    dtype = motion.pose.rotations.dtype
    cons = _Constraints(
        tuple(int(f) for f in frames),
        pos_bones,
        jnp.asarray(positions, dtype),
        jnp.asarray(pw, dtype),
        rot_bones,
        jnp.asarray(rotations, dtype),
        jnp.asarray(rw, dtype),
    )
    return cons, tuple(sorted(set(locked)))


def _constraint_errors(skeleton: Skeleton, pose: Pose, cons: _Constraints) -> Array:
    """Per constrained frame and bone, the position error (and rotation error times height)."""
    world = fk(skeleton, pose)
    p = world.positions[:, list(cons.pos_bones)]
    e = jnp.sqrt(jnp.sum((p - cons.positions) ** 2, axis=-1)) * cons.pos_weights
    return e


def edit(
    skeleton: Skeleton,
    motion: Motion,
    constraints: Sequence[Reach | Pin | Lock],
    *,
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
    - `base_cells`: cells of the coarsest level; default one cell per second of motion.
    - `max_levels`: most levels to fit. Cells double per level up to about one cell per frame;
      levels past that refit the remaining error at that finest size. Default: up to 4 such
      extra passes.
    - `tol`: stop once every constraint is within this distance; default `1e-3` of the
      skeleton's height (of its largest rest extent for a flat skeleton).
    - `solver`: the IK solver for the constrained frames (default Levenberg-Marquardt).
    - `ik_steps`: IK iterations per level.
    - `rest_weight`: pull of the IK towards the current pose (minimal displacement).
    - `progress`: called with each level's report as it finishes.

    **Returns:** `Edit(motion, layer, report)`.
    """
    from . import solvers as ik

    t_start = time.perf_counter()
    n = motion.num_frames
    if n < 2:
        raise ValueError("edit needs a motion of at least 2 frames")
    cons, locked = _gather_constraints(skeleton, motion, constraints)
    height = _size(skeleton)
    tol = 1e-3 * height if tol is None else float(tol)
    if not rest_weight >= 0:
        raise ValueError(f"rest_weight must be a non-negative number, got {rest_weight!r}")
    if base_cells is None:
        base_cells = max(1, round((n - 1) / motion.fps))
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
    solver = ik.LevenbergMarquardt() if solver is None else solver

    frames = np.asarray(cons.frames)

    pull = jnp.asarray(rest_weight, motion.pose.rotations.dtype)  # data: no recompile

    def solve_frames(sub: Pose) -> Pose:
        return _solve_frames(skeleton, cons, sub, locked, solver, ik_steps, pull, height)

    errors = _errors
    dtype = motion.pose.rotations.dtype
    times = jnp.asarray(frames, dtype)
    channel_weights = _channel_weights(skeleton, cons, locked)
    columns, group = _weight_groups(channel_weights, channel_weights.shape[1])
    weights = jnp.asarray(columns, dtype)
    t_end = float(n - 1)
    all_frames = jnp.arange(n, dtype=dtype)

    current = motion
    err = np.asarray(errors(skeleton, current.pose[frames], cons))
    initial = float(err.max())
    levels: list[BSpline] = []
    reports: list[LevelReport] = []
    converged = initial <= tol
    level = 0
    while not converged and level < max_levels:
        t0 = time.perf_counter()
        cells = min(base_cells * 2**level, finest)
        sub = current.pose[frames]
        solved = solve_frames(sub)
        jax.block_until_ready(solved.rotations)
        t_ik = time.perf_counter() - t0
        m = np.int32(cells)
        cp = _fit_level(sub, solved, times, weights, group, m, finest, t_end)
        # Safeguard: a level may overshoot where constraints of different frames compete;
        # halve it until the worst error does not grow (or drop it), so levels never hurt.
        prev = reports[-1].max_error if reports else initial
        for scale in (1.0, 0.5, 0.25, 0.0):
            trial = _apply_curve(sub, cp * scale, m, times, t_end)
            err = np.asarray(errors(skeleton, trial, cons))
            if err.max() <= prev or scale == 0.0:
                break
        if scale > 0.0:
            cp = cp * scale
            levels.append(BSpline(np.asarray(cp)[: cells + 3], 0.0, t_end))  # host slice
            current = Motion(_apply_curve(current.pose, cp, m, all_frames, t_end), current.fps)
        else:
            err = np.asarray(errors(skeleton, sub, cons))
        active = np.asarray(cons.pos_weights) > 0
        rep = LevelReport(
            level,
            cells,
            float(err.max()),
            float(err[active].mean()),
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
    report = EditReport(
        tuple(reports), initial, tol, converged, len(frames), time.perf_counter() - t_start
    )
    return Edit(current, layer, report)


def _size(skeleton: Skeleton) -> float:
    """The skeleton's height, or for a flat one its largest rest extent (1 if it has none)."""
    for size in (skeleton.height(), float(np.ptp(skeleton.rest_world_positions(), axis=0).max())):
        if np.isfinite(size) and size > 0:
            return float(size)
    return 1.0


def _channel_weights(skeleton: Skeleton, cons: _Constraints, locked) -> np.ndarray:
    """Per constrained frame and displacement channel, whether the IK there determines it.

    A bone's rotation is determined at a frame only if it lies on the path from the root to a
    bone constrained at that frame; elsewhere the IK leaves it alone (a zero that says
    nothing), and counting that zero would fight the constraints of other frames (a foot pin
    next to a hand reach would pull the arm back). So those samples get weight 0, and each
    channel is fitted from the frames that constrain it. Root translation is determined at
    every constrained frame.
    """
    active = np.zeros((len(cons.frames), skeleton.num_bones), bool)
    pw, rw = np.asarray(cons.pos_weights) > 0, np.asarray(cons.rot_weights) > 0
    for bones, w in ((cons.pos_bones, pw), (cons.rot_bones, rw)):
        for k, b in enumerate(bones):
            for j in (b, *skeleton.ancestors(b)):
                active[:, j] |= w[:, k]
    active[:, list(locked)] = False
    root = np.ones((len(cons.frames), 3))
    return np.concatenate([root, np.repeat(active, 3, axis=1).astype(float)], axis=1)


@functools.partial(jax.jit, static_argnames=("size", "t_end"))
def _fit_level(sub, solved, times, weights, group, cells, size, t_end):
    """One level's control points from the IK displacement samples, `(size + 3, channels)`.

    Every channel is fitted from its own samples (`weights[:, group[c]]`); channels sharing a
    weight pattern share the local solves. `cells` is traced and the buffer padded to the
    finest lattice (`size`), so all levels of an edit run one compiled function; rows past
    `cells + 2` are zero.
    """
    d_root = solved.root_position - sub.root_position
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
    """IK at every constrained frame at once, each from its current pose.

    Module-level and jitted on its arguments (the constraint arrays are data), so repeated
    edits with the same constrained frames, bones and solver reuse one compilation.
    """
    from . import solvers as ik

    targets = [
        ik.PositionTarget(b, cons.positions[:, k], weight=cons.pos_weights[:, k])
        for k, b in enumerate(cons.pos_bones)
    ] + [
        ik.OrientationTarget(b, cons.rotations[:, k], weight=cons.rot_weights[:, k])
        for k, b in enumerate(cons.rot_bones)
    ]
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
