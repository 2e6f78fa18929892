"""`WholeBody`: the paper's hybrid IK (limbs in closed form inside the residual, few DOFs left).

Parameters: pelvis translation (3) and rotation (3), one chest rotation (3, shared evenly by
the spine bones), and a swivel angle per solved limb: 13 for four limbs instead of the 37+
of the full body. For any value of them the limbs with a position target on their end bone
are placed by `two_bone` (exactly, when reachable); the residual is then that of the whole
`Problem` at the resulting pose, so unreachable limbs pull the pelvis, and other targets
(the head, a toe) are met by the pelvis and chest. An inner Jacobian solver (Levenberg-Marquardt by
default; the paper uses the transpose or the pseudo-inverse) optimises these parameters, with
an autodiff Jacobian (forward mode: few parameters).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .. import _npquat, quat
from .._concrete import traced
from ..fk import fk_pose
from ..pose import Pose
from ..skeleton import Skeleton
from ._limb import FALLBACK_BLEND, SIDE_GUARD, limb_chain, place_limbs, trust
from ._param import AbstractParam, FullBody
from ._problem import OrientationTarget, PositionTarget, Problem
from ._solvers import AbstractIKSolver, LevenbergMarquardt

__all__ = ["LimbMap", "guess_limbs", "WholeBody", "clip_hinges", "mean_hinge", "measured_hinge"]

_LIMBS = ("left_leg", "right_leg", "left_arm", "right_arm")


class LimbMap(eqx.Module):
    """Which bones are the pelvis, the spine and the four limbs of a skeleton.

    **Arguments:**
    - `pelvis`: the bone whose rotation is the pelvis rotation (usually the root).
    - `spine`: bones sharing the chest rotation (e.g. `("LowerBack", "Spine", "Spine1")`);
      may be empty.
    - `left_leg`, `right_leg`, `left_arm`, `right_arm`: `(upper, lower, end)` chains such as
      `("LeftUpLeg", "LeftLeg", "LeftFoot")`, or `None`.
    - `hinges`: optional `{limb name: axis}`, the hinge axis in the upper bone's frame used when
      the limb is straight in the initial pose (a bent limb keeps its own bend plane). By
      default it comes from the rest pose: knees bend backwards, elbows forwards.
    """

    pelvis: str | int = eqx.field(static=True)
    spine: tuple[str | int, ...] = eqx.field(static=True)
    left_leg: tuple[str | int, str | int, str | int] | None = eqx.field(static=True)
    right_leg: tuple[str | int, str | int, str | int] | None = eqx.field(static=True)
    left_arm: tuple[str | int, str | int, str | int] | None = eqx.field(static=True)
    right_arm: tuple[str | int, str | int, str | int] | None = eqx.field(static=True)
    hinges: tuple[tuple[str, tuple[float, float, float]], ...] = eqx.field(static=True)

    def __init__(
        self,
        pelvis: str | int,
        spine: Sequence[str | int] = (),
        left_leg: Sequence[str | int] | None = None,
        right_leg: Sequence[str | int] | None = None,
        left_arm: Sequence[str | int] | None = None,
        right_arm: Sequence[str | int] | None = None,
        hinges: Mapping[str, Sequence[float]] | None = None,
    ):
        self.pelvis = pelvis
        self.spine = tuple(spine)
        for name, limb in zip(_LIMBS, (left_leg, right_leg, left_arm, right_arm), strict=True):
            if limb is not None and len(tuple(limb)) != 3:
                raise ValueError(f"LimbMap {name} must be (upper, lower, end), got {limb!r}")
            setattr(self, name, None if limb is None else tuple(limb))
        hinges = dict(hinges or {})
        for name in hinges:
            if name not in _LIMBS:
                raise ValueError(f"LimbMap hinges: unknown limb {name!r}; one of {_LIMBS}")
        self.hinges = tuple(
            (k, tuple(float(c) for c in np.asarray(v, float).reshape(3)))
            for k, v in sorted(hinges.items())
        )

    def limbs(self) -> dict[str, tuple]:
        """The limbs that are set, by name."""
        return {n: getattr(self, n) for n in _LIMBS if getattr(self, n) is not None}

    def hinge(self, name: str) -> tuple[float, float, float] | None:
        return dict(self.hinges).get(name)


# ----------------------------------------------------------------------------------------------
# Guessing a limb map from bone names


def _norm(name: str) -> str:
    return re.sub(r"[^a-z0-9]", "", name.split(":")[-1].lower())


_ENDS = {"leg": ("foot", "ankle"), "arm": ("hand", "wrist")}
_LOWERS = {
    "leg": ("leg", "lowleg", "lowerleg", "shin", "calf", "knee"),
    "arm": ("forearm", "lowarm", "lowerarm", "elbow"),
}


def _side_forms(keys: Sequence[str], side: str) -> set[str]:
    tags = ("left", "l") if side == "left" else ("right", "r")
    return {t + k for t in tags for k in keys} | {k + t for t in tags for k in keys}


# words that lead a bone's name without saying what it is: 3ds Max Biped's "Bip01 L Foot",
# glTF samples' "b_LeftFoot01", Rigify's "DEF-", "ORG-", "MCH-" layers, HumanIK's
# "Character1_", Mixamo's prefix where an exporter wrote its colon as "_"
_PREFIX_WORDS = ("bip", "b", "def", "org", "mch", "bn", "jnt", "j", "mixamorig", "character")
_SIDE_WORDS = {"left": ("left", "l"), "right": ("right", "r")}


def _words(name: str) -> list[str]:
    """A bone name's words, lower case, digits dropped: `"b_LeftFoot01_017"` -> `["b", "left",
    "foot"]`, `"Bip01 L Calf"` -> `["bip", "l", "calf"]`, `"LFoot"` -> `["l", "foot"]`."""
    words = re.findall(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+", name.split(":")[-1])
    return [w.lower() for w in words]


def _side_and_core(name: str) -> tuple[str | None, str]:
    """The side a name's words give (`None`: neither or both) and the rest joined, without
    leading prefix words: `"Bip01 L Foot"` -> `("left", "foot")`."""
    words = _words(name)
    sides = {s for s, tags in _SIDE_WORDS.items() if any(w in tags for w in words)}
    rest = [w for w in words if not any(w in tags for tags in _SIDE_WORDS.values())]
    while len(rest) > 1 and rest[0] in _PREFIX_WORDS:
        rest = rest[1:]
    return (sides.pop() if len(sides) == 1 else None), "".join(rest)


def _find_all(skeleton: Skeleton, keys: Sequence[str], side: str) -> list[int]:
    """The bones named as `keys` on `side`, in the skeleton's order: by the whole name
    (`LeftFoot`, `foot.L`, `L_Ankle`, after a `prefix:`), else by its words around a prefix
    and numbers (`Bip01 L Foot`, `b_LeftFoot01_017`)."""
    forms = _side_forms(keys, side)
    hits = [i for i, n in enumerate(skeleton.names) if _norm(n) in forms]
    if not hits:
        want = {(side, k) for k in keys}
        hits = [i for i, n in enumerate(skeleton.names) if _side_and_core(n) in want]
    return hits


def _named_chain(skeleton: Skeleton, kind: str, side: str) -> tuple[int, int, int] | None:
    """A limb named only as a chain (`leg_joint_L_1` -> `leg_joint_L_2` -> `leg_joint_L_3`,
    as CesiumMan's are): the first three bones whose words hold `kind` and `side`, each the
    parent of the next."""
    found = [
        i
        for i, n in enumerate(skeleton.names)
        if kind in _words(n) and _side_and_core(n)[0] == side
    ]
    if len(found) < 3:
        return None
    upper, lower, end = found[:3]
    if skeleton.parents[lower] != upper or skeleton.parents[end] != lower:
        return None
    return upper, lower, end


def _guess_limb(skeleton: Skeleton, kind: str, side: str) -> tuple[int, int, int] | None:
    """The first limb of `kind` on `side` from the bones named as its end, else as its
    middle, else from a chain named by limb and side (`_named_chain`)."""
    for end in _find_all(skeleton, _ENDS[kind], side):
        limb = _three_joints(skeleton, skeleton.parents[end], end)
        if limb is not None:
            return limb
    # no hand bone (e.g. some Rigify exports): the forearm's only child is the wrist
    for lower in _find_all(skeleton, _LOWERS[kind], side):
        if len(skeleton.children(lower)) == 1:
            limb = _three_joints(skeleton, lower, skeleton.children(lower)[0])
            if limb is not None:
                return limb
    chain = _named_chain(skeleton, kind, side)
    return None if chain is None else _three_joints(skeleton, chain[1], chain[2])


def _pieces(a: str, b: str) -> bool:
    """Whether `a` and `b` are Blender's names for the pieces of one bone (`shin.L`,
    `shin.L.001`, as Rigify's deform bones are cut)."""
    return any(re.fullmatch(re.escape(x) + r"\.\d{3}", y) for x, y in ((a, b), (b, a)))


def _three_joints(skeleton: Skeleton, lower: int, end: int):
    """`(upper, lower, end)` with `upper` the parent of `lower`, or None: no parent, a
    segment of no length, or a limb in pieces (`shin.L` -> `shin.L.001` -> `foot.L`), which
    no three joints describe."""
    if lower < 0 or skeleton.parents[lower] < 0:
        return None
    upper = skeleton.parents[lower]
    names = skeleton.names
    if _pieces(names[upper], names[lower]) or _pieces(names[lower], names[end]):
        return None
    try:
        off = np.asarray(skeleton.offsets, dtype=np.float64)
    except Exception:  # traced offsets (inside jit): trust the names
        return upper, lower, end
    if np.linalg.norm(off[lower]) < 1e-9 or np.linalg.norm(off[end]) < 1e-9:
        return None
    return upper, lower, end


def guess_limbs(skeleton: Skeleton) -> LimbMap:
    """Guess the `LimbMap` from bone names: CMU, Mixamo (`mixamorig:` prefixes), LAFAN1,
    Biovision, Rigify-style `thigh.L` / `shin.L` / `foot.L`, SMPL-style `L_Knee`, 3ds Max
    Biped's `Bip01 L Foot`, glTF samples' `b_LeftFoot01_017` and `leg_joint_L_3`.

    Limbs are found from their end bones (`*Foot`/`*Ankle`, `*Hand`/`*Wrist`: the whole
    name, else its words around a prefix and numbers) with the parent and grand-parent as the
    lower and upper bones; where no bone names the end or the middle, the first three of a
    side's chain of bones named `leg` (or `arm`) with that side. The pelvis is the root; the
    spine is the path from the root to the bone the arms hang from. (Hinge axes for straight
    limbs are derived from the rest pose by `WholeBody` unless the map gives them.) Raises
    `ValueError` when no limb is found; check the result on an unusual rig.
    """
    found = {}
    for name in _LIMBS:
        side, kind = name.split("_")
        limb = _guess_limb(skeleton, kind, side)
        if limb is not None:
            found[name] = limb
    if not found:
        raise ValueError(
            "guess_limbs found no limbs (no bones named like LeftFoot / foot.L / L_Ankle or "
            "LeftHand / hand.L / L_Wrist); give a LimbMap"
        )
    # spine: from the root to the bone the arms hang from (the root itself excluded)
    arms = [found[n][0] for n in ("left_arm", "right_arm") if n in found]
    spine: tuple[int, ...] = ()
    if len(arms) == 2:
        paths = [(*reversed(skeleton.ancestors(a)), a) for a in arms]
        spine = tuple(p[0] for p in zip(*paths, strict=False) if len(set(p)) == 1)[1:]
    elif arms:  # one arm: up to its clavicle's parent
        spine = tuple(reversed(skeleton.ancestors(arms[0])))[1:-1]
    names = skeleton.names
    try:
        hinges = _rest_hinges(skeleton, found)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        hinges = {}  # traced skeleton: WholeBody derives them in the traced graph instead
    return LimbMap(
        names[0],
        tuple(names[b] for b in spine),
        hinges=hinges,
        **{k: tuple(names[b] for b in v) for k, v in found.items()},
    )


def _rest_hinges(skeleton: Skeleton, limbs) -> dict[str, np.ndarray]:
    """`_default_hinges` in numpy, for a concrete skeleton (no compilation needed)."""
    rot, pos = skeleton.rest_world()
    return _hinges_from_rest(skeleton, limbs, rot, pos, np)


def _hinges_from_rest(skeleton, limbs, rot, pos, xp):
    """Knees bend so the foot moves backwards, elbows so the hand moves forwards; forward is
    lateral x up, flipped to the toes' side when the feet have toes. `xp` is np or jnp."""
    dt = pos.dtype
    # `Skeleton.up_axis` from these positions: the same rule traced or not
    ext = xp.max(pos, axis=0) - xp.min(pos, axis=0)
    up = xp.where(
        ext[2] > 1.2 * ext[1], xp.asarray([0.0, 0.0, 1.0], dt), xp.asarray([0.0, 1.0, 0.0], dt)
    )
    lateral = xp.asarray([1.0, 0.0, 0.0], dt)
    for left, right in (("left_leg", "right_leg"), ("left_arm", "right_arm")):
        if left in limbs and right in limbs:
            lateral = pos[limbs[left][0]] - pos[limbs[right][0]]
            break
    lateral = lateral - xp.dot(lateral, up) * up
    lateral = lateral / xp.maximum(xp.sqrt(xp.sum(lateral * lateral)), 1e-30)
    forward = xp.cross(lateral, up)
    for name in ("left_leg", "right_leg"):
        if name in limbs and skeleton.children(limbs[name][2]):
            end = limbs[name][2]
            toe = pos[skeleton.children(end)[0]] - pos[end]
            forward = xp.where(xp.dot(toe, forward) < 0, -forward, forward)
            break
    out = {}
    for name, (u, m, _) in limbs.items():
        link = pos[m] - pos[u]
        bend = -forward if name.endswith("leg") else forward  # where the end moves
        h = xp.cross(link, bend)
        norm = xp.sqrt(xp.sum(h * h))
        h = xp.where(norm > 1e-9 * xp.sqrt(xp.sum(link * link)), h, xp.cross(link, up))
        h = h / xp.maximum(xp.sqrt(xp.sum(h * h)), 1e-30)
        q = rot[u]
        xq = _npquat if xp is np else quat
        out[name] = xq.rotate(xq.conjugate(q), h)  # into the upper bone's frame
    return out


def _default_hinges(skeleton: Skeleton, limbs: dict[str, tuple[int, int, int]]) -> dict:
    """Hinge axes (upper-bone frame) for straight limbs, from the rest pose (traceable)."""
    dt = skeleton.offsets.dtype
    world = fk_pose(skeleton, Pose(jnp.zeros(3, dt), skeleton.rest_rotations))
    rot, pos = world.rotations, world.positions
    return _hinges_from_rest(skeleton, limbs, rot, pos, jnp)


# ----------------------------------------------------------------------------------------------


def measured_hinge(rotations, positions, limb: tuple[int, int, int]) -> np.ndarray:
    """A limb's hinge in its upper bone's frame measured on a motion, with how well the motion
    agrees with it: `sum c / sum |c|` over frames, `c` the bend plane's normal `a x b` (upper
    and lower links, world) turned into the upper bone's frame (where a knee's or an elbow's
    hinge is fixed). The sum weights the clearly bent frames, so it points the way the limb
    bends; its length (at most 1) is the agreement: 1 when every frame bends in one plane,
    near 0 when the planes go every way. Zero for a limb never bent.

    **Arguments:** world `rotations (frames, bones, 4)` and `positions (frames, bones, 3)`
    (numpy), `limb` the bone indices `(upper, lower, end)`.
    """
    u, m, e = limb
    rot = np.asarray(rotations, np.float64)
    pos = np.asarray(positions, np.float64)
    a, b = pos[:, m] - pos[:, u], pos[:, e] - pos[:, m]
    c = _npquat.rotate(_npquat.conjugate(rot[:, u]), np.cross(a, b))
    total = float(np.linalg.norm(c, axis=-1).sum())
    scale = np.max(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), initial=0.0)
    s = c.sum(axis=0)
    return s / total if np.linalg.norm(s) > 1e-9 * max(scale, 1e-30) else np.zeros(3)


def mean_hinge(rotations, positions, limb: tuple[int, int, int]) -> np.ndarray:
    """`measured_hinge` made unit (zero for a limb never bent): the way the limb bends."""
    h = measured_hinge(rotations, positions, limb)
    n = np.linalg.norm(h)
    return h / n if n > 0 else h


def clip_hinges(skeleton: Skeleton, rotations, positions, limbs: LimbMap | None = None):
    """Every limb's `measured_hinge` on a motion's world transforms, as `WholeBody(hinges=...)`
    takes them: `(4, 3)` in the order left leg, right leg, left arm, right arm (zero rows for
    the limbs `limbs` lacks; default `guess_limbs`), each row's length its agreement."""
    limbs = guess_limbs(skeleton) if limbs is None else limbs
    out = np.zeros((len(_LIMBS), 3))
    for k, name in enumerate(_LIMBS):
        chain = getattr(limbs, name)
        if chain is not None:
            out[k] = measured_hinge(rotations, positions, limb_chain(skeleton, chain))
    return out


class WholeBodyParam(AbstractParam):
    """`WholeBody`'s parameters: root translation (if free), pelvis and chest rotations (if
    not locked) and one swivel angle per placed limb; residuals are the full body's
    (`full`) at the pose with the limbs placed in closed form."""

    problem: Problem
    pose0: Pose
    full: FullBody
    n: int = eqx.field(static=True)
    pelvis: int = eqx.field(static=True)  # -1 when not a parameter
    spine: tuple[int, ...] = eqx.field(static=True)
    limbs: tuple = eqx.field(static=True)  # (name, (u, m, e), pos target k, ori target k|None)
    hinges: tuple  # arrays: axes in the upper bones' frames
    blends: tuple  # arrays: how strongly each limb's hinge is drawn towards its fallback
    guards: tuple  # arrays: how far past straight a limb still comes back (`two_bone`)
    keeps: tuple  # arrays: whether a limb past straight stays so when asked for no change

    def __init__(self, problem: Problem, pose0: Pose, limbmap: LimbMap, measured=None):
        self.full = FullBody(problem, pose0)
        self.problem = problem
        self.pose0 = self.full.pose0
        sk = problem.skeleton
        locked = set(problem.locked)
        pelvis = sk.index(limbmap.pelvis)
        self.pelvis = -1 if pelvis in locked else pelvis
        spine = tuple(sk.index(b) for b in limbmap.spine)
        self.spine = tuple(b for b in spine if b not in locked and b != pelvis)
        limbs, hinges, blends, guards, keeps = [], [], [], [], []
        chains = {name: limb_chain(sk, chain) for name, chain in limbmap.limbs().items()}
        missing = {k: v for k, v in chains.items() if limbmap.hinge(k) is None}
        defaults = _default_hinges(sk, missing) if missing else {}
        for name, chain in limbmap.limbs().items():
            u, m, e = limb_chain(sk, chain)
            pos = [
                k
                for k, (b, t) in enumerate(zip(problem.target_bones, problem.targets, strict=True))
                if b == e and isinstance(t, PositionTarget)
            ]
            ori = [
                k
                for k, (b, t) in enumerate(zip(problem.target_bones, problem.targets, strict=True))
                if b == e and isinstance(t, OrientationTarget)
            ]
            moved = (u, m, e) if ori else (u, m)
            if not pos or any(b in locked for b in moved):
                continue  # nothing to place, or not allowed to: the limb keeps its rotations
            limbs.append((name, (u, m, e), pos[0], ori[0] if ori else None))
            given = limbmap.hinge(name)
            dt = self.pose0.rotations.dtype
            rest = (defaults[name] if given is None else jnp.asarray(given)).astype(dt)
            blend, guard = jnp.asarray(FALLBACK_BLEND, dt), jnp.asarray(SIDE_GUARD, dt)
            keep = jnp.ones((), dt)
            if measured is not None:  # the clip's own, trusted as far as the clip agrees
                row = jnp.asarray(measured, dt)[_LIMBS.index(name)]
                agreement = jnp.sqrt(jnp.sum(row * row))
                has = agreement > 0
                rest = jnp.where(has, row / jnp.where(has, agreement, 1.0), rest)
                b, g = trust(jnp.minimum(agreement, 1.0))
                blend = jnp.where(has, jnp.maximum(b, blend), blend)
                guard = jnp.where(has, g, guard)
                # a clip that never bends this limb against its hinge says that an edit's
                # level which left it past straight left it wrong: back at once
                keep = jnp.where(has, 1.0 - jnp.minimum(agreement, 1.0) ** 64, keep)
            hinges.append(rest)
            blends.append(blend)
            guards.append(guard)
            keeps.append(keep)
        self.limbs = tuple(limbs)
        self.hinges = tuple(hinges)
        self.blends = tuple(blends)
        self.guards = tuple(guards)
        self.keeps = tuple(keeps)
        n = 3 if problem.free_root else 0
        n += 3 if self.pelvis >= 0 else 0
        n += 3 if self.spine else 0
        self.n = n + len(self.limbs)

    def _split(self, x):
        k = 0
        out = {}
        for key, size, on in (
            ("t", 3, self.problem.free_root),
            ("pelvis", 3, self.pelvis >= 0),
            ("chest", 3, bool(self.spine)),
            ("swivel", len(self.limbs), True),
        ):
            if on:
                out[key] = x[k : k + size]
                k += size
        return out

    def to_pose(self, x: Array) -> Pose:
        p = self._split(x)
        pose0 = self.pose0
        root = pose0.root_position
        if "t" in p:
            root = root + self.problem.scale * p["t"]
        rot = pose0.rotations
        if "pelvis" in p:
            rot = rot.at[self.pelvis].set(quat.multiply(rot[self.pelvis], quat.exp(p["pelvis"])))
        if "chest" in p:
            idx = np.asarray(self.spine, np.int32)
            share = quat.exp(p["chest"] / len(self.spine))
            rot = rot.at[idx].set(quat.multiply(rot[idx], share))
        pose = Pose(root, rot, pose0.translations)
        if not self.limbs:
            return pose
        world = fk_pose(self.problem.skeleton, pose)
        tg = self.problem.targets
        solved, _ = place_limbs(
            self.problem.skeleton,
            pose,
            pose0,
            tuple(limb for _, limb, _, _ in self.limbs),
            jnp.stack([tg[kp].position for _, _, kp, _ in self.limbs]),
            p["swivel"],
            jnp.stack(self.hinges),
            world,
            tuple(None if ko is None else tg[ko].rotation for _, _, _, ko in self.limbs),
            jnp.stack(self.blends),
            jnp.stack(self.guards),
            jnp.stack(self.keeps),
        )
        # A limb whose end target is switched off (weight 0, e.g. at the frames of a clip
        # where it has no constraint) keeps its rotations: its target position means nothing.
        # The same for an end bone whose orientation target is off.
        rot = solved.rotations
        for _, (u, m, e), kp, ko in self.limbs:
            on = jnp.asarray(tg[kp].weight) > 0
            idx = np.asarray([u, m], np.int32)
            rot = rot.at[idx].set(jnp.where(on, rot[idx], pose.rotations[idx]))
            if ko is not None:
                on_end = on & (jnp.asarray(tg[ko].weight) > 0)
                rot = rot.at[e].set(jnp.where(on_end, rot[e], pose.rotations[e]))
        return Pose(solved.root_position, rot, solved.translations)

    def evaluate(self, x):
        return self.full.evaluate_pose(self.to_pose(x))

    def evaluate_with_pose(self, x):
        pose = self.to_pose(x)  # the limbs are solved once, not once per output
        r, err = self.full.evaluate_pose(pose)
        return pose, r, err

    def linearise(self, x):
        def rows(y):
            r, err = self.evaluate(y)
            return r, (r, err)

        jac, (r, err) = jax.jacfwd(rows, has_aux=True)(x)
        return r, jac, err


class WholeBody(AbstractIKSolver):
    """The paper's whole-body IK: limbs in closed form, 13 parameters left to `solver`.

    **Arguments:**
    - `limbs`: a `LimbMap`; `None` guesses it from the bone names (`guess_limbs`).
    - `solver`: the inner step: `LevenbergMarquardt()` by default (the robust one);
      `JacobianTranspose()` or `PseudoInverse()` as in the paper, or `GaussNewton()`. Its
      tolerances apply.

    - `hinges`: optional `(4, 3)` array, each limb's hinge measured on the clip being solved
      (`clip_hinges`; left leg, right leg, left arm, right arm; a zero row: none; a row's
      length is how well the clip's frames agree with it). A limb near straight bends the
      way its hinge says (`hinge_axis`); by default that is the rest pose's guess (knees
      backwards, elbows forwards: wrong on a rest folded along one axis, or a take whose
      elbows bend the other way), trusted only within about a degree of straight. The clip's
      own is trusted as far as the clip agrees with it (`trust`): a limb that bends in one
      plane bends about it, and frames that an edit's coarse level carried past straight
      (by tens of degrees, at times) bend back the way the input bends. Data, not static:
      clips of one rig share one compiled solve.

    A limb is solved in closed form when its end bone has a `PositionTarget` and its bones
    are not locked; an `OrientationTarget` on the end bone is then met exactly too. Limbs
    without a target keep their local rotations.
    """

    limbs: LimbMap | None = None
    solver: AbstractIKSolver = LevenbergMarquardt()
    hinges: Array | None = None

    def __check_init__(self):
        if not isinstance(self.solver, AbstractIKSolver):
            raise ValueError(f"WholeBody solver must be an IK solver, got {self.solver!r}")

    def for_problem(self, problem) -> WholeBody:
        """This solver with its `LimbMap` guessed from `problem`'s skeleton on the host, where
        the bone offsets have values: `solve` and `solve_clip` call it before tracing, so the
        guess (zero-length segments dropped, the rest pose's up axis) is the same whether or
        not the call is traced. A skeleton traced by the caller (offsets being fitted) leaves
        the guess to the traced graph, which trusts the names and takes Y as up."""
        if self.limbs is not None or traced(problem.skeleton):
            return self
        return eqx.tree_at(
            lambda s: s.limbs, self, guess_limbs(problem.skeleton), is_leaf=lambda x: x is None
        )

    def parameterise(self, problem, pose0):
        limbs = self.limbs if self.limbs is not None else guess_limbs(problem.skeleton)
        return WholeBodyParam(problem, pose0, limbs, self.hinges)

    # the inner solver runs on WholeBody's parameters, with its own state and stopping rule
    def init(self, param, x):
        return self.solver.init(param, x)

    def step(self, param, x, state):
        return self.solver.step(param, x, state)

    def terminate(self, param, x, state):
        return self.solver.terminate(param, x, state)
