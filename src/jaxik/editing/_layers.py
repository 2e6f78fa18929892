"""Displacement layers (the paper's second kind of key-frame values, added to a motion) and
the pose displacement curves they are made of: root translation plus one rotation vector
per bone, fitted with `jaxik.bspline`."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .. import quat
from .._bspline_fits import check_method
from .._xla import device_array, filter_jit
from ..bspline import (
    BSpline,
    Method,
    MultilevelBSpline,
    fit_ba,
    fit_multilevel,
    fit_quasi_interpolant,
)
from ..pose import Motion, Pose
from ..skeleton import Skeleton

if TYPE_CHECKING:
    pass


LAYER_FORMAT = "jaxik.DisplacementLayer"
LAYER_VERSION = 1


def displace(pose: Pose, root: Array, rot: Array) -> Pose:
    """`m (+) d`: root `p + v0`, rotations `q exp(v_i)`."""
    return Pose(
        pose.root_position + root,
        quat.multiply(pose.rotations, quat.exp(rot)),
        pose.translations,
    )


@filter_jit
def _add_level(pose: Pose, level: BSpline, frames, scale, bone: int) -> Pose:
    """`pose` with one level's displacement at `frames` added (to bone `bone`'s translation
    where it is not 0, else to the root). One kept program: eagerly, the evaluation and the
    exponential map were a few dozen programs of one op each, compiled in every process."""
    root, rot = (scale * x for x in evaluate_displacement(level, frames))
    root = root.astype(pose.root_position.dtype)
    rot = rot.astype(pose.rotations.dtype)
    if bone:
        return Pose(
            pose.root_position,
            quat.multiply(pose.rotations, quat.exp(rot)),
            pose.translations.at[:, bone].add(root),
        )
    return displace(pose, root, rot)


class DisplacementLayer(eqx.Module):
    """A motion displacement: B-spline levels applied in order to a base motion.

    Level curves have `3 + 3 * bones` channels (root translation, then one rotation-vector
    displacement per bone) over frame indices `[0, num_frames - 1]`. Root levels add up;
    rotation levels compose, `q exp(v_0) exp(v_1) ...` (Lee & Shin), which is why a layer keeps
    its levels rather than one summed curve.

    `root_bone` names the bone whose translation the three root channels move, in its
    parent's frame, when that is not bone 0: the moving root below static bones
    (`jaxik.moving_root`), whose parent's frame is fixed over the clip.
    """

    levels: tuple[BSpline, ...]
    bone_names: tuple[str, ...] = eqx.field(static=True)
    num_frames: int = eqx.field(static=True)
    fps: float = eqx.field(static=True)
    scale: float = eqx.field(static=True, default=1.0)
    root_bone: str | None = eqx.field(static=True, default=None)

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
        bone = self.bone_names.index(self.root_bone) if self.root_bone else 0
        if bone and pose.translations is None:
            if skeleton is None:
                raise ValueError(
                    f"the layer moves {self.root_bone!r}, which has no animated translation in "
                    "this motion: pass the skeleton (its offsets are the translation)"
                )
            off = jnp.asarray(skeleton.offsets, pose.rotations.dtype)
            pose = Pose(
                pose.root_position,
                pose.rotations,
                jnp.broadcast_to(off, (*pose.rotations.shape[:-1], 3)),
            )
        frames = np.clip(np.arange(motion.num_frames), 0, self.num_frames - 1)
        dt = self.levels[0].control_points.dtype
        # data, not constants: a layer's weight changed in the studio compiles nothing
        at, scale = device_array(frames, dt), device_array(self.scale, dt)
        for level in self.levels:
            pose = _add_level(pose, level, at, scale, bone)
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
            **({"root_bone": self.root_bone} if self.root_bone else {}),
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
                _root_bone(d.get("root_bone"), names),
            )
        except (KeyError, TypeError) as e:
            raise ValueError(f"{source}: malformed displacement layer ({e!r})") from None
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None


def _root_bone(name, names: tuple[str, ...]) -> str | None:
    if name is None:
        return None
    if not isinstance(name, str) or name not in names:
        raise ValueError(f"root_bone {name!r} is not one of the layer's bones")
    return name


def apply_layers(
    motion: Motion, layers: Sequence[DisplacementLayer], skeleton: Skeleton | None = None
) -> Motion:
    """A motion with several layers added in order."""
    for layer in layers:
        motion = layer.apply(motion, skeleton)
    return motion


def _flatten_pose(root, rotations, times_shape):
    root = jnp.asarray(root)
    rotations = jnp.asarray(rotations)
    n = times_shape[0] if times_shape else None
    if root.ndim != 2 or root.shape[1] != 3:
        raise ValueError(f"root displacements must have shape (samples, 3), got {root.shape}")
    if rotations.ndim != 3 or rotations.shape[2] != 3:
        raise ValueError(
            f"rotation displacements must have shape (samples, bones, 3), got {rotations.shape}"
        )
    if root.shape[0] != rotations.shape[0] or (n is not None and root.shape[0] != n):
        raise ValueError(
            f"root {root.shape}, rotations {rotations.shape} and times {times_shape} must have "
            "the same number of samples"
        )
    flat = rotations.reshape(rotations.shape[0], -1)
    return jnp.concatenate([root, flat], axis=1)


def fit_displacement(
    times: Float[ArrayLike, " samples"],
    root: Float[ArrayLike, "samples 3"],
    rotations: Float[ArrayLike, "samples bones 3"],
    cells: int,
    weights: Float[ArrayLike, " samples"] | None = None,
    *,
    t0: Float[ArrayLike, ""] | None = None,
    t1: Float[ArrayLike, ""] | None = None,
    method: Method = "quasi_interpolant",
) -> BSpline:
    """Fit one displacement level for a whole pose: root translation and rotation vectors.

    All `3 + 3 * bones` channels are fitted at once (they share the local systems). Frames
    without samples get no constraint; the displacement fades to zero away from the samples.

    **Arguments:**

    - `times`: `(samples,)` sample times (e.g. constrained frame indices).
    - `root`: `(samples, 3)` root translation displacements.
    - `rotations`: `(samples, bones, 3)` rotation-vector displacements per bone.
    - `cells`: number of cells of the curve.
    - `weights`: optional non-negative sample weights, `(samples,)`; with the quasi-interpolant
      also `(samples, 3 + 3 * bones)`, one column per channel (as `fit_quasi_interpolant`).
    - `t0`, `t1`: the domain (pass the clip's first and last frame times); default the
      smallest and largest sample time.
    - `method`: `"quasi_interpolant"` (default) or `"ba"`.

    **Returns:**

    A `BSpline` with `3 + 3 * bones` channels (root first, then bones in order); read it back
    with `evaluate_displacement`.
    """
    check_method(method)
    flat = _flatten_pose(root, rotations, jnp.shape(times))
    fit = fit_quasi_interpolant if method == "quasi_interpolant" else fit_ba
    return fit(times, flat, cells, weights, t0=t0, t1=t1)


def fit_displacement_multilevel(
    times: Float[ArrayLike, " samples"],
    root: Float[ArrayLike, "samples 3"],
    rotations: Float[ArrayLike, "samples bones 3"],
    base_cells: int,
    levels: int | None = None,
    tol: float | None = None,
    method: Method = "quasi_interpolant",
    *,
    weights: Float[ArrayLike, " samples"] | None = None,
    t0: Float[ArrayLike, ""] | None = None,
    t1: Float[ArrayLike, ""] | None = None,
) -> MultilevelBSpline:
    """Fit a multilevel displacement curve for a whole pose (see `fit_multilevel`).

    **Arguments:**

    - `times`: `(samples,)` sample times.
    - `root`: `(samples, 3)` root translation displacements.
    - `rotations`: `(samples, bones, 3)` rotation-vector displacements per bone.
    - `base_cells`, `levels`, `tol`, `method`, `weights`, `t0`, `t1`: as in `fit_multilevel`.

    **Returns:**

    A `MultilevelBSpline` with `3 + 3 * bones` channels; read it back with
    `evaluate_displacement`.
    """
    flat = _flatten_pose(root, rotations, jnp.shape(times))
    return fit_multilevel(
        times, flat, base_cells, levels, tol, method, weights=weights, t0=t0, t1=t1
    )


def evaluate_displacement(
    curve: BSpline | MultilevelBSpline, times: Float[ArrayLike, "*times"]
) -> tuple[Float[Array, "*times 3"], Float[Array, "*times bones 3"]]:
    """Evaluate a pose displacement curve back into root and per-bone parts.

    **Arguments:**

    - `curve`: a curve from `fit_displacement` or `fit_displacement_multilevel`
      (`3 + 3 * bones` channels).
    - `times`: any shape.

    **Returns:**

    `(root, rotations)` with shapes `times.shape + (3,)` and `times.shape + (bones, 3)`.
    """
    flat = curve.evaluate(times)
    channels = flat.shape[-1]
    if channels < 3 or channels % 3:
        raise ValueError(f"a pose displacement curve has 3 + 3 * bones channels, got {channels}")
    rotations = flat[..., 3:]
    return flat[..., :3], rotations.reshape(*rotations.shape[:-1], (channels - 3) // 3, 3)
