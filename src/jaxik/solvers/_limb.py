"""Closed-form two-bone limb IK (paper eq. 4; Tolani, Goswami & Badler 2000; Lee & Shin 1999).

A limb is three bones `upper -> lower -> end` (hip, knee, ankle). The lower joint is a hinge
about an axis `h` fixed in the upper bone's frame. Splitting both link vectors into their
parts along `h` (signed `a_h`, `b_h`) and across it (lengths `r1`, `r2`), the distance from
the upper joint to the end joint is

    L^2 = l1^2 + l2^2 + 2 a_h b_h + 2 r1 r2 cos(beta),

with `beta` the hinge angle between the two across-axis parts (the paper's interior angle is
`pi - beta`; with `h` perpendicular to both links `r = l` and this is the law of cosines).
Solving for `beta` places the end at the right distance (on the side the limb bends, chosen
continuously, never per call); the upper bone turns in the limb's plane so the end points
where it did, then the smallest rotation of the upper-joint-to-end axis aims it at the target,
carrying the limb's plane along (its swivel kept, Tolani, Goswami & Badler), and a swivel
angle turns the limb about the upper-joint-to-target axis from there. A straight limb has no
plane: it bends about a fallback hinge (`hinge_axis`), the rest pose's guess or one measured
on the clip, trusted as far as the clip agrees with it (`trust`).
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .. import quat
from ..fk import Transforms, fk_pose
from ..pose import Pose
from ..skeleton import Skeleton
from ._param import AbstractParam
from ._problem import OrientationTarget, PositionTarget
from ._solvers import AbstractIKState, AbstractStoppingSolver

__all__ = ["AnalyticLimb", "solve_limb", "two_bone"]


def _unit(v: Array) -> Array:
    n2 = jnp.sum(v * v, -1, keepdims=True)
    tiny = jnp.finfo(v.dtype).tiny
    return v / jnp.sqrt(jnp.where(n2 > tiny, n2, 1.0))


def _perpendicular(a: Array) -> Array:
    """A unit vector perpendicular to `a` (crossed with its least aligned coordinate axis)."""
    k = jnp.argmin(jnp.abs(a))
    e = jnp.zeros_like(a).at[k].set(1.0)
    return _unit(jnp.cross(a, e))


def _shortest_arc(u: Array, v: Array) -> Array:
    """The smallest rotation taking unit `u` to unit `v` (any half turn when opposite)."""
    d = jnp.sum(u * v)
    c = jnp.cross(u, v)
    opposite = d < -1.0 + 1e3 * jnp.finfo(u.dtype).eps
    q = jnp.concatenate([(1.0 + d)[None], c])
    q_opp = jnp.concatenate([jnp.zeros((1,), u.dtype), _perpendicular(u)])
    return quat.normalize(jnp.where(opposite, q_opp, q))


def _angle_about(h: Array, u: Array, v: Array) -> Array:
    """The angle turning `u` to `v` about unit `h` (both taken across `h`); 0 where either has
    no part across `h` (with a zero, not NaN, gradient)."""
    y, x = jnp.sum(h * jnp.cross(u, v)), jnp.sum(u * v) - jnp.sum(u * h) * jnp.sum(v * h)
    ok = (x * x + y * y) > jnp.finfo(u.dtype).tiny
    return jnp.where(ok, jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0)), 0.0)


# How strongly `hinge_axis` draws a limb's hinge towards its fallback: the sine of the bend
# below which the fallback dominates. The default suits a fallback derived from a rest pose,
# which may point the wrong way on some rigs (a rest folded along one axis, a walker whose
# elbows bend backwards): only a limb within about a degree of straight follows it. A
# fallback measured on the clip itself (`batch cleanup`'s legs) can be trusted further.
FALLBACK_BLEND = float(np.sin(np.radians(1.0)))

# A limb bent the other way from its hinge by less than this is taken as straight (a knee
# locked a little past straight, an edit's level that overshot): asked to bend further, it
# passes through straight to the hinge's side. Bent the other way by more, it keeps its side.
SIDE_GUARD = float(np.radians(30.0))


def trust(agreement: ArrayLike) -> tuple[Array, Array]:
    """`(blend, guard)` for a hinge measured on a clip whose limb's bend planes agree with it
    by `agreement` (`|sum a x b| / sum |a x b|` over the frames, in the upper bone's frame:
    1 for a hinge fixed there, as a knee's or an elbow's is). With `g = agreement^8`,
    `blend = sin(10 deg) g / (1 - g + 1e-3)`, so a limb whose every frame bends in one plane
    bends about the measured hinge whatever its own plane (its own plane near straight, or a
    coarse level of an edit that carried it past straight, is noise), and one whose planes go
    every way keeps its own; the guard widens from `SIDE_GUARD` to 60 degrees with `g`, so
    such a limb carried further past straight still comes back. Works on arrays (traced)."""
    g = jnp.asarray(agreement) ** 8
    blend = jnp.sin(jnp.radians(10.0)) * g / (1.0 - g + 1e-3)
    return blend, SIDE_GUARD + (jnp.radians(60.0) - SIDE_GUARD) * g


# The sine of the bend below which a limb counts as straight (no bend plane of its own).
STRAIGHT = 1e-3


def hinge_axis(a: Array, b: Array, fallback: Array, blend: ArrayLike = FALLBACK_BLEND) -> Array:
    """The axis (upper bone's frame, unit) a limb bends about: its bend plane's normal
    `a x b`, drawn towards `fallback` as the limb straightens, `unit(a x b + w f)` with `f`
    the fallback made perpendicular to `a` and unit and `w = blend |a| |b| (1 - s^2 / (2
    blend)^2)^2` for `s = |a x b| / (|a| |b|)`, zero past `s = 2 blend` (so the fallback
    dominates below a bend of about `asin(blend)`, a clearly bent limb keeps its own plane
    exactly, and the hinge is continuous through straight; below a bend of `asin(STRAIGHT)`
    the limb is straight, its hinge the fallback's). A zero `fallback` means none: the bend
    plane's normal, or for a straight limb any perpendicular. Gradients are finite at a
    straight limb."""
    c = jnp.cross(a, b)
    tiny = jnp.finfo(c.dtype).tiny
    au = _unit(a)
    f = fallback - jnp.sum(fallback * au) * au
    nf2 = jnp.sum(f * f)
    has = nf2 > 1e-12
    fu = f / jnp.sqrt(jnp.where(has, nf2, 1.0))
    ab2 = jnp.sum(a * a) * jnp.sum(b * b)
    ab = jnp.sqrt(jnp.where(ab2 > 0, ab2, 1.0))
    sine = jnp.sqrt(jnp.sum(c * c) + tiny) / ab
    # the fallback's pull fades out by a bend of twice `blend` (sine), so a bent limb bends
    # about its own plane's normal exactly (a tilted hinge could not straighten it fully)
    fade = jnp.square(jnp.maximum(0.0, 1.0 - jnp.square(sine / (2.0 * blend))))
    w = jnp.where(has, blend * ab * fade, 0.0)
    # a bend under STRAIGHT (rounding, a rig's offsets a hair off a line) has no plane at all:
    # the fallback alone, with the bend's own normal ramped in over the next STRAIGHT
    v = c * jnp.clip(sine / STRAIGHT - 1.0, 0.0, 1.0) + w * fu
    nv2 = jnp.sum(v * v)
    degenerate = nv2 <= 1e-12 * ab2
    return jnp.where(degenerate, _perpendicular(a), v / jnp.sqrt(jnp.where(degenerate, 1.0, nv2)))


def _side(beta0: Array, beta: Array, guard: Array, keep: Array) -> Array:
    """The bend (signed about the hinge) of magnitude about `beta >= 0` for a limb bent
    `beta0` now: on its own side, but for a limb bent the other way by less than `guard`,
    which passes through straight to the hinge's side as it is asked to bend from `keep`
    times as far as it is bent to half as far more (short of `beta` in between, by at most
    about `l beta0^2 / 4` for links of length `l`, so the bend is continuous in both). With
    `keep = 1` a limb asked for no change stays as it is; with `keep = 0` (a hinge the clip
    never bends against) it goes to the hinge's side at once."""
    back = (beta0 < 0) & (beta0 > -guard)
    d = jnp.where(back, -beta0, 1.0)
    m = jnp.where(back, jnp.clip(4.0 * (beta + keep * beta0) / d - 1.0, -1.0, 1.0), 1.0)
    return jnp.where(beta0 <= -guard, -beta, m * beta)


def two_bone(
    parent_rotation: Float[Array, " 4"],
    upper_position: Float[Array, " 3"],
    q_upper: Float[Array, " 4"],
    q_lower: Float[Array, " 4"],
    upper_link: Float[Array, " 3"],
    lower_link: Float[Array, " 3"],
    target: Float[Array, " 3"],
    swivel: Float[Array, ""],
    hinge: Float[Array, " 3"],
    guard: Float[ArrayLike, ""] = SIDE_GUARD,
    keep: Float[ArrayLike, ""] = 1.0,
) -> tuple[Array, Array, Array]:
    """New local rotations of the upper and lower bones putting the end joint at `target`
    (the closed form of paper eq. 4 on one limb; `solve_limb` and `WholeBody` build on it).

    The swivel is kept (Tolani, Goswami & Badler): the lower joint turns about `hinge` to the
    bend the target's distance needs, the upper bone turning in the limb's plane so that the
    end stays where it pointed from the upper joint; then the smallest rotation of the
    upper-joint-to-end axis onto the target carries the limb's plane with it. So a target
    that moves continuously moves the limb continuously (no branch is chosen per call), and
    the plane changes only as the target's direction does. The limb bends positively about
    `hinge` (`hinge_axis` points it the way the limb bends), except that one bent the other
    way by more than `guard` (radians; default `SIDE_GUARD`) keeps its side; `keep` (1) says
    whether one bent the other way by less stays so when asked for no change (1) or goes to
    the hinge's side at once (0: a hinge measured on a clip that never bends against it).

    **Arguments:** the upper bone's parent world rotation and the upper joint's world
    position; the current local rotations; the link vectors (upper->lower in the upper frame,
    lower->end in the lower frame); the world target; the swivel angle (radians, about the
    upper-joint-to-target axis, 0 = the limb's own plane carried along); the unit hinge axis
    in the upper bone's frame.

    **Returns:** `(q_upper, q_lower, reachable)`; unreachable targets get the limb fully
    extended (or folded) and aimed at the target.
    """
    dt = target.dtype
    a = upper_link
    b = quat.rotate(q_lower, lower_link)  # lower link in the upper frame
    a_h, b_h = jnp.sum(a * hinge), jnp.sum(b * hinge)
    a_p, b_p = a - a_h * hinge, b - b_h * hinge
    r1, r2 = quat.safe_norm(a_p), quat.safe_norm(b_p)
    to_target = target - upper_position
    ll = jnp.sum(to_target * to_target)
    base = jnp.sum(a * a) + jnp.sum(b * b) + 2.0 * a_h * b_h
    den = 2.0 * r1 * r2
    cos_raw = (ll - base) / jnp.where(den > 0, den, 1.0)
    reachable = (jnp.abs(cos_raw) <= 1.0 + 1e3 * jnp.finfo(dt).eps) | (den <= 0)
    cos_b = jnp.clip(cos_raw, -1.0, 1.0)
    s2 = 1.0 - cos_b * cos_b
    tiny = jnp.finfo(dt).tiny
    sin_b = jnp.where(s2 > tiny, jnp.sqrt(jnp.where(s2 > tiny, s2, 1.0)), 0.0)
    beta0 = _angle_about(hinge, a_p, b_p)  # the bend now, signed about the hinge
    beta = _side(beta0, jnp.arctan2(sin_b, cos_b), jnp.asarray(guard, dt), jnp.asarray(keep, dt))
    bend = quat.from_axis_angle(hinge, jnp.where(den > 0, beta - beta0, 0.0))
    new_lower = quat.multiply(bend, q_lower)
    # the upper bone turns about the hinge so the end points from the upper joint where it did
    reach_now, reach_bent = a + b, a + quat.rotate(bend, b)
    in_plane = quat.from_axis_angle(hinge, _angle_about(hinge, reach_bent, reach_now))
    r_upper = quat.multiply(quat.multiply(parent_rotation, q_upper), in_plane)
    aim = _shortest_arc(_unit(quat.rotate(r_upper, reach_bent)), _unit(to_target))
    turn = quat.from_axis_angle(_unit(to_target), swivel)
    r_upper_new = quat.multiply(quat.multiply(turn, aim), r_upper)
    new_upper = quat.multiply(quat.conjugate(parent_rotation), r_upper_new)
    return new_upper, new_lower, reachable


def limb_chain(skeleton: Skeleton, limb: Sequence[str | int]) -> tuple[int, int, int]:
    """The bone indices of `(upper, lower, end)`, checked to be a parent-child chain."""
    if len(limb) != 3:
        raise ValueError(f"a limb is three bones (upper, lower, end), got {limb!r}")
    u, m, e = (skeleton.index(b) for b in limb)
    if skeleton.parents[m] != u or skeleton.parents[e] != m:
        names = [skeleton.names[i] for i in (u, m, e)]
        raise ValueError(f"limb {names} is not a parent-child chain upper -> lower -> end")
    return u, m, e


def place_limbs(
    skeleton: Skeleton,
    pose: Pose,
    pose_for_axis: Pose,
    limbs: tuple[tuple[int, int, int], ...],
    targets: Array,
    swivels: Array,
    hinges: Array,
    world: Transforms,
    end_rotations: tuple[Array | None, ...],
    blends: Array | None = None,
    guards: Array | None = None,
    keeps: Array | None = None,
) -> tuple[Pose, Array]:
    """Solve disjoint limbs of `pose` at once (one vmapped `two_bone`).

    `world` are the world rotations/positions of `pose`; `targets (L, 3)`, `swivels (L,)`,
    `hinges (L, 3)` (fallback axes for `hinge_axis`; zero rows: none); `end_rotations` a
    world rotation or `None` per limb. The hinge comes from the bend of `pose_for_axis` (the
    initial pose), so that it stays fixed while an outer solver moves the rest of the body.
    `blends (L,)`, `guards (L,)`, `keeps (L,)`: how strongly each limb's hinge is drawn towards
    its fallback (`hinge_axis`; default `FALLBACK_BLEND`), how far past straight it still
    comes back and whether it stays past straight when asked for no change (`two_bone`;
    default `SIDE_GUARD` and 1).
    """
    rot_w, pos_w = world.rotations, world.positions
    off = skeleton.offsets if pose.translations is None else pose.translations
    dt = pose.rotations.dtype
    off = off.astype(dt)
    u, m, e = (np.asarray(c, np.int32) for c in zip(*limbs, strict=True))
    par = np.asarray([skeleton.parents[b] for b in u], np.int32)
    parent_rot = jnp.where(
        (par >= 0)[:, None], rot_w[np.maximum(par, 0)], quat.identity((len(limbs),), dt)
    )
    a = off[m]
    b_axis = quat.rotate(pose_for_axis.rotations[m], off[e])
    blends = jnp.full((len(limbs),), FALLBACK_BLEND, dt) if blends is None else blends
    guards = jnp.full((len(limbs),), SIDE_GUARD, dt) if guards is None else guards
    keeps = jnp.ones((len(limbs),), dt) if keeps is None else keeps
    h = jax.vmap(hinge_axis)(a, b_axis, jnp.asarray(hinges, dt), jnp.asarray(blends, dt))
    qu, ql, ok = jax.vmap(two_bone)(
        parent_rot,
        pos_w[u],
        pose.rotations[u],
        pose.rotations[m],
        a,
        off[e],
        jnp.asarray(targets, dt),
        jnp.asarray(swivels, dt),
        h,
        jnp.asarray(guards, dt),
        jnp.asarray(keeps, dt),
    )
    rot = pose.rotations.at[u].set(qu).at[m].set(ql)
    ends = [k for k, r in enumerate(end_rotations) if r is not None]
    if ends:
        k = np.asarray(ends, np.int32)
        lower_world = quat.multiply(quat.multiply(parent_rot[k], qu[k]), ql[k])
        goal = jnp.stack([end_rotations[i] for i in ends]).astype(dt)
        rot = rot.at[e[k]].set(quat.multiply(quat.conjugate(lower_world), goal))
    return Pose(pose.root_position, rot, pose.translations), ok


def _hinge_rows(hinges, dt) -> Array:
    return jnp.stack(
        [jnp.zeros(3, dt) if h is None else jnp.asarray(h, dt).reshape(3) for h in hinges]
    )


def solve_limb(
    skeleton: Skeleton,
    pose: Pose,
    limb: Sequence[str | int],
    target: Float[ArrayLike, " 3"],
    swivel: Float[ArrayLike, ""] = 0.0,
    hinge: Float[ArrayLike, " 3"] | None = None,
    end_rotation: Float[ArrayLike, " 4"] | None = None,
) -> tuple[Pose, Bool[Array, ""]]:
    """Place the end joint of a two-bone limb exactly on `target` (closed form).

    **Arguments:**
    - `skeleton`, `pose`: an unbatched pose (vmap for many).
    - `limb`: `(upper, lower, end)` bones, e.g. `("LeftUpLeg", "LeftLeg", "LeftFoot")`.
    - `target`: world position for the end joint.
    - `swivel`: radians about the upper-joint-to-target axis; 0 carries the limb's own plane
      along (its swivel kept).
    - `hinge`: the hinge axis in the upper bone's frame that a straight limb bends about (a
      bent limb bends about its own plane's normal, drawn towards `hinge` as it straightens:
      `hinge_axis`); `None`: a straight limb bends about any perpendicular.
    - `end_rotation`: optional world rotation for the end bone (wxyz); otherwise its local
      rotation is kept.

    **Returns:** `(pose, reachable)`; only the limb's local rotations change.
    """
    limb = limb_chain(skeleton, limb)
    er = None if end_rotation is None else jnp.asarray(end_rotation)
    dt = pose.rotations.dtype
    world = fk_pose(skeleton, pose)
    new, ok = place_limbs(
        skeleton,
        pose,
        pose,
        (limb,),
        jnp.asarray(target, dt)[None],
        jnp.asarray(swivel, dt)[None],
        _hinge_rows([hinge], dt),
        world,
        (er,),
    )
    return new, ok[0]


class _LimbState(AbstractIKState):
    r: Float[Array, " m"]
    err: Float[Array, " targets"]
    cost: Float[Array, ""]
    stalled: Bool[Array, ""]
    fresh: Bool[Array, ""]


class AnalyticLimb(AbstractStoppingSolver):
    """The closed-form limb solve as an IK solver: `solve(problem, pose0, AnalyticLimb(limb))`.

    The problem must hold one `PositionTarget` on the limb's end bone (and optionally one
    `OrientationTarget` on it, met exactly too). One step; an unreachable target ends
    `unreachable` with the limb stretched towards it.
    """

    limb: tuple[str | int, str | int, str | int] = eqx.field(static=True)
    swivel: float = 0.0
    hinge: tuple[float, float, float] | None = eqx.field(static=True, default=None)

    def _targets(self, param: AbstractParam):
        problem = param.problem
        sk = problem.skeleton
        u, m, e = limb_chain(sk, self.limb)
        pos = ori = None
        for bone, t in zip(problem.target_bones, problem.targets, strict=True):
            if bone == e and isinstance(t, PositionTarget) and pos is None:
                pos = t
            elif bone == e and isinstance(t, OrientationTarget) and ori is None:
                ori = t
            else:
                raise ValueError(
                    f"AnalyticLimb solves one limb: target on {sk.names[bone]!r} is not one "
                    f"position (and one orientation) target on {sk.names[e]!r}; use WholeBody "
                    "or a Jacobian solver"
                )
        if pos is None:
            raise ValueError(f"AnalyticLimb needs a PositionTarget on {sk.names[e]!r}")
        moved = (u, m, e) if ori is not None else (u, m)
        for b in moved:
            if b in problem.locked:
                raise ValueError(f"AnalyticLimb cannot move locked bone {sk.names[b]!r}")
        return (u, m, e), pos, ori

    def init(self, param, x):
        self._targets(param)  # static checks at trace time
        r, err = jax.eval_shape(param.evaluate, x)
        z = jnp.zeros((), x.dtype)
        false = jnp.asarray(False)
        return _LimbState(
            jnp.zeros(r.shape, r.dtype), jnp.zeros(err.shape, err.dtype), z, false, ~false
        )

    def step(self, param, x, state):
        limb, pos, ori = self._targets(param)
        pose0 = param.pose0
        sk = param.problem.skeleton
        er = None if ori is None else ori.rotation
        dt = pose0.rotations.dtype
        pose, _ = place_limbs(
            sk,
            pose0,
            pose0,
            (limb,),
            pos.position.astype(dt)[None],
            jnp.full((1,), self.swivel, dt),
            _hinge_rows([self.hinge], dt),
            fk_pose(sk, pose0),
            (er,),
        )
        slot = {b: k for k, b in enumerate(param.free)}
        off = 3 if param.problem.free_root else 0
        x_new = x
        for b in limb:
            if b in slot:
                v = quat.difference(pose0.rotations[b], pose.rotations[b])
                x_new = x_new.at[off + 3 * slot[b] : off + 3 * slot[b] + 3].set(v)
        x_new = jnp.where(state.fresh, x, x_new)
        r, err = param.evaluate(x_new)
        return x_new, _LimbState(r, err, param.cost(r, x_new), ~state.fresh, jnp.asarray(False))
