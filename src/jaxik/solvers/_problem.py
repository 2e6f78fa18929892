"""IK problem definition: targets, locked bones, the rest (minimal-displacement) term."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..skeleton import Skeleton

__all__ = ["PositionTarget", "OrientationTarget", "JointLimit", "Problem"]

_JACOBIANS = ("auto", "geometric", "autodiff", "fwd", "rev")


def _float_array(x: ArrayLike) -> Array:
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


class PositionTarget(eqx.Module):
    """Put a bone's world position (its joint, or an End Site) at `position`.

    **Arguments:**
    - `bone`: bone name or index; End Sites are bones too (e.g. `"LeftToeBase_End"`).
    - `position`: `(*frames, 3)` world position, in the skeleton's units. A leading frame axis
      is only allowed with `solve_clip` (or under `jax.vmap`).
    - `weight`: `(*frames)` non-negative weight; `0` switches the target off (for a frame).
    """

    bone: str | int = eqx.field(static=True)
    position: Float[Array, "*frames 3"] = eqx.field(converter=_float_array)
    weight: Float[Array, "*frames"] = eqx.field(default=1.0, converter=_float_array)

    def __check_init__(self):
        if self.position.shape[-1:] != (3,):
            raise ValueError(
                f"PositionTarget({self.bone!r}): position needs a last axis of 3, "
                f"got shape {self.position.shape}"
            )


class OrientationTarget(eqx.Module):
    """Give a bone a world rotation (wxyz unit quaternion).

    **Arguments:**
    - `bone`: bone name or index.
    - `rotation`: `(*frames, 4)` world rotation, wxyz.
    - `weight`: `(*frames)` non-negative weight; the residual is the rotation vector (radians)
      from the target to the bone's rotation, times `sqrt(weight)`.
    """

    bone: str | int = eqx.field(static=True)
    rotation: Float[Array, "*frames 4"] = eqx.field(converter=_float_array)
    weight: Float[Array, "*frames"] = eqx.field(default=1.0, converter=_float_array)

    def __check_init__(self):
        if self.rotation.shape[-1:] != (4,):
            raise ValueError(
                f"OrientationTarget({self.bone!r}): rotation needs a last axis of 4 (wxyz), "
                f"got shape {self.rotation.shape}"
            )


class JointLimit(eqx.Module):
    """Soft limits on one bone's local rotation relative to its rest rotation.

    The rotation `rest^-1 q` is split into swing (moving the bone's `axis`) and twist (about
    `axis`); the penalty residuals are `sqrt(weight) * max(swing - cone, 0)` and
    `sqrt(weight) * (twist outside [twist_min, twist_max])`, in radians.

    **Arguments:**
    - `cone`: largest swing angle (radians, in [0, pi]).
    - `twist`: `(twist_min, twist_max)` in radians, within (-pi, pi].
    - `axis`: the twist axis in the bone's rest frame; `None` uses the direction to the bone's
      first child (its length axis), or +Y for a leaf.
    - `weight`: penalty weight.
    """

    cone: float = eqx.field(static=True, default=float(np.pi))
    twist: tuple[float, float] = eqx.field(static=True, default=(-float(np.pi), float(np.pi)))
    axis: tuple[float, float, float] | None = eqx.field(static=True, default=None)
    weight: float = eqx.field(static=True, default=1.0)

    def __check_init__(self):
        if not 0.0 <= self.cone <= np.pi:
            raise ValueError(f"JointLimit cone {self.cone} is not in [0, pi]")
        lo, hi = self.twist
        if not -np.pi <= lo <= hi <= np.pi:
            raise ValueError(f"JointLimit twist range {self.twist} is not within [-pi, pi]")
        if self.weight < 0:
            raise ValueError(f"JointLimit weight {self.weight} is negative")


Target = PositionTarget | OrientationTarget


def _limit_axis(skeleton: Skeleton, bone: int, axis) -> tuple[float, float, float]:
    """The twist axis of a joint limit (unit, in the bone's rest frame)."""
    if axis is not None:
        a = np.asarray(axis, dtype=np.float64)
    else:
        kids = skeleton.children(bone)
        if isinstance(skeleton.offsets, jax.core.Tracer):  # no value to read: ask for it
            raise ValueError("give JointLimit(axis=...) when the skeleton is traced")
        off = np.asarray(skeleton.offsets, dtype=np.float64)
        a = off[kids[0]] if kids else np.array([0.0, 1.0, 0.0])
        if np.linalg.norm(a) < 1e-12:
            a = np.array([0.0, 1.0, 0.0])
    n = np.linalg.norm(a)
    if a.shape != (3,) or not n > 1e-12:
        raise ValueError(f"JointLimit axis for bone {skeleton.names[bone]!r} is {axis!r}")
    return tuple(float(c) for c in a / n)


class Problem(eqx.Module):
    """A whole-body IK problem: targets on bones, locked bones and a rest term.

    Parameters are tangent displacements from the initial pose `pose0` given to `solve`: the
    root translation (in units of `scale`) and one rotation displacement `v_i` per free bone,
    its local rotation becoming `q_i exp(v_i)`. Only bones on the paths from the targets to
    the root are free (the others cannot change any residual), minus the locked ones.

    The least-squares objective is
    `sum_k w_k |e_k|^2 + rest_weight * |x|^2 (+ joint-limit penalties)`, where `e_k` is
    `(position - target) / scale` for a position target (dimensionless: `scale` defaults to the
    skeleton height, so the same weights suit any units) and the rotation vector (radians) from
    the target to the bone's world rotation for an orientation target.

    **Arguments:**
    - `skeleton`: the bone tree; its offsets may be traced (gradients flow to them).
    - `targets`: any number of `PositionTarget` / `OrientationTarget`, on any bones.
    - `locked`: bones (names or indices) whose local rotations never change.
    - `free_root`: whether the root translation is a parameter.
    - `rest_weight`: weight of the pull towards `pose0` (the minimal-displacement term);
      `None` (the default) leaves the term out. Any number or array, traced or not, keeps it,
      and a weight of 0 then solves exactly as no term does.
    - `limits`: optional `{bone: JointLimit}` soft joint limits.
    - `jacobian`: `"auto"` (closed-form geometric Jacobian, autodiff for joint limits),
      `"geometric"`, `"autodiff"` (reverse or forward mode chosen by shape), `"fwd"`, `"rev"`.
    - `scale`: length that position errors are divided by; default `skeleton.height()`. It is
      data (a scalar array), so problems of other scales share one compiled solve.
    - `root`: the bone whose translation the root translation moves (name or index); default
      bone 0. On a rig whose moving root sits below static bones (`jaxik.moving_root`), give
      it: the translation goes to that bone's local translation and the bones above it are
      not parameters, so their channels never change. Solvers on the full-body parameters
      honour it; `WholeBody` and `AnalyticLimb` take bone 0 only.
    - `lock_mask`: optional `(bones,)` array, non-zero for the bones whose local rotations
      never change: locks as data, so a solve compiled for one set of locks serves every
      other (`locked` removes its bones from the parameters, a new structure). The bones
      stay parameters whose rotation displacement is multiplied by 0; solvers on the
      full-body parameters (every Jacobian solver) honour it, `WholeBody` refuses it.
    """

    skeleton: Skeleton
    targets: tuple[Target, ...]
    rest_weight: Float[Array, ""]
    locked: tuple[int, ...] = eqx.field(static=True)
    free_root: bool = eqx.field(static=True)
    limits: tuple[tuple[int, JointLimit, tuple[float, float, float]], ...] = eqx.field(static=True)
    jacobian: str = eqx.field(static=True)
    scale: Float[Array, ""]
    lock_mask: Float[Array, " bones"] | None
    root: int = eqx.field(static=True)
    target_bones: tuple[int, ...] = eqx.field(static=True)
    has_rest: bool = eqx.field(static=True)

    def __init__(
        self,
        skeleton: Skeleton,
        targets: Sequence[Target] | Target,
        locked: Sequence[str | int] = (),
        free_root: bool = True,
        rest_weight: float | ArrayLike | None = None,
        limits: Mapping[str | int, JointLimit] | None = None,
        jacobian: str = "auto",
        scale: float | ArrayLike | None = None,
        lock_mask: ArrayLike | None = None,
        root: str | int | None = None,
    ):
        if isinstance(targets, PositionTarget | OrientationTarget):
            targets = (targets,)
        targets = tuple(targets)
        if not targets:
            raise ValueError("a Problem needs at least one target")
        for t in targets:
            if not isinstance(t, PositionTarget | OrientationTarget):
                raise ValueError(
                    f"targets must be PositionTarget or OrientationTarget, got {type(t).__name__}"
                )
        if jacobian not in _JACOBIANS:
            raise ValueError(f"jacobian={jacobian!r} is not one of {', '.join(_JACOBIANS)}")
        if isinstance(locked, str | int):
            locked = (locked,)
        self.skeleton = skeleton
        self.targets = targets
        self.target_bones = tuple(skeleton.index(t.bone) for t in targets)
        self.locked = tuple(sorted({skeleton.index(b) for b in locked}))
        self.free_root = bool(free_root)
        # whether the rest rows exist depends on whether a weight was given, never on its
        # value: a weight of 0 traced or not solves alike (the rules that a rest term relaxes
        # test `rest_weight > 0` as data)
        self.has_rest = rest_weight is not None
        if isinstance(rest_weight, int | float) and rest_weight < 0:
            raise ValueError(f"rest_weight must be non-negative, got {rest_weight}")
        self.rest_weight = _float_array(0.0 if rest_weight is None else rest_weight)
        if self.rest_weight.ndim:
            raise ValueError(
                f"rest_weight must be a scalar, got shape {self.rest_weight.shape} "
                "(use per-target weights for per-frame control)"
            )
        lims = {}
        for bone, lim in (limits or {}).items():
            if not isinstance(lim, JointLimit):
                raise ValueError(f"limits[{bone!r}] must be a JointLimit, got {lim!r}")
            b = skeleton.index(bone)
            lims[b] = (b, lim, _limit_axis(skeleton, b, lim.axis))
        self.limits = tuple(lims[b] for b in sorted(lims))
        self.jacobian = jacobian
        if scale is None:
            if isinstance(skeleton.offsets, jax.core.Tracer):  # no value to read: ask for it
                raise ValueError(
                    "cannot compute the skeleton height from traced offsets; pass scale="
                )
            scale = skeleton.height()
            if not np.isfinite(scale) or scale <= 0:
                scale = 1.0
        if isinstance(scale, jax.core.Tracer):
            if scale.shape != ():
                raise ValueError(f"scale must be a scalar, got shape {scale.shape}")
            self.scale = scale
        else:
            if np.ndim(scale) != 0:
                raise ValueError(f"scale must be a scalar, got shape {np.shape(scale)}")
            value = float(scale)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"scale must be a positive number, got {value}")
            # a Python float stays weakly typed: float32 problems stay float32 under x64
            self.scale = (
                jnp.asarray(value) if isinstance(scale, int | float) else jnp.asarray(scale)
            )
        if lock_mask is not None:
            lock_mask = _float_array(lock_mask)
            if lock_mask.shape != (skeleton.num_bones,):
                raise ValueError(
                    f"lock_mask needs one value per bone ({skeleton.num_bones}), "
                    f"got shape {lock_mask.shape}"
                )
        self.lock_mask = lock_mask
        self.root = 0 if root is None else skeleton.index(root)

    @property
    def num_targets(self) -> int:
        return len(self.targets)

    def frame_shape(self) -> tuple[int, ...]:
        """Leading frame axes shared by the targets' arrays (`()` for a single frame)."""
        shapes = set()
        for t in self.targets:
            value = t.position if isinstance(t, PositionTarget) else t.rotation
            for s in (value.shape[:-1], t.weight.shape):
                if s:
                    shapes.add(s)
        if len(shapes) > 1:
            raise ValueError(f"targets have different frame shapes: {sorted(shapes)}")
        return shapes.pop() if shapes else ()
