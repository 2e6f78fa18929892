"""The moving root: the bone that carries a clip's motion, below any static bones above it.

Production rigs often put bones at the top of the tree that never move (`root`, `Armature`,
`Reference`, `joint_Root` at the origin, sometimes with six channels that hold one value) and
let the pelvis carry the translation. Everything jaxik means by "the root" (the solvers' root
translation, the edit's root-stay pull, its cap and its smoothness report, the ground and the
contacts, the pictures) must act on the pelvis: a static bone at the origin tilting the body
around it, or a floor measured from it, is what an animator sees as broken.

`moving_root` finds that bone; `RootFrame` re-expresses a clip on the rig below it (the
moving root becomes bone 0, its world transform the root's) and puts an edited clip back,
bit for bit where the edit changed nothing. With no static bone above the moving root the
frame is the identity and hands back the very objects it was given.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from . import _npquat
from ._concrete import require_concrete
from .pose import Motion, Pose
from .skeleton import Skeleton, rig_key

__all__ = ["RootFrame", "moving_root", "varying_bones"]

# A channel that moves by less than this over a clip is float noise, not motion: the angle is
# in radians, the length relative to the rig's size (a BVH file's six decimals are 1e-6 of a
# unit; a degree written to six decimals is 2e-8 rad).
ANGLE_TOL = 1e-6
LENGTH_TOL = 1e-7


# the rest pose's extent per rig (`rig_key`): every clip of a library asks for it
_SIZES: dict = {}


def _rig_size(skeleton: Skeleton) -> float:
    key = rig_key(skeleton)
    if key not in _SIZES:
        if len(_SIZES) >= 64:
            _SIZES.pop(next(iter(_SIZES)))
        ext = np.ptp(skeleton.rest_world_positions(), axis=0).max()
        _SIZES[key] = float(ext) if np.isfinite(ext) and ext > 0 else 1.0
    return _SIZES[key]


def varying_bones(skeleton: Skeleton, motion: Motion) -> np.ndarray:
    """Flags `(bones,)`: the bones whose own channels (local rotation, or translation for the
    root and for bones with animated translations) change over the clip beyond float noise."""
    rot = np.asarray(motion.pose.rotations, np.float64)
    n = rot.shape[0]
    out = np.zeros(skeleton.num_bones, bool)
    if n < 2:
        return out
    # the angle between each frame's rotation and the first's, sign-free
    dot = np.abs(np.einsum("fbk,bk->fb", rot, rot[0]))
    norms = np.linalg.norm(rot, axis=-1) * np.linalg.norm(rot[0], axis=-1)
    cos = np.clip(dot / np.maximum(norms, 1e-300), 0.0, 1.0)
    out |= (2.0 * np.arccos(cos)).max(axis=0) > ANGLE_TOL
    tol = LENGTH_TOL * _rig_size(skeleton)
    root = np.asarray(motion.pose.root_position, np.float64)
    out[0] |= bool(np.abs(root - root[0]).max() > tol)
    tr = motion.pose.translations
    if tr is not None:
        tr = np.asarray(tr, np.float64)
        moved = np.abs(tr - tr[0]).max(axis=(0, 2)) > tol
        moved[0] = False  # the root's entry is unused
        out |= moved
    return out


def moving_root(skeleton: Skeleton, motion: Motion | None = None, root: str | int | None = None):
    """The `RootFrame` of a clip: its moving root and the static bones above it.

    From the top of the tree down, a static bone passes the role on to the one child whose
    subtree holds every bone that moves below it; the first bone that moves (or that shares
    the motion between several children, as a pelvis does) is the moving root, when it can
    carry the body (position channels, or an animated translation in a rig without channel
    names): a bone that only turns on a static parent is a limb, and bone 0 stays the root.
    A clip where nothing moves, or a single frame, keeps bone 0.

    **Arguments:**
    - `skeleton`, `motion`: the rig and the clip (`None`: bone 0, or `root`).
    - `root`: a bone name or index that overrides the search; every bone above it must be
      static over the clip.

    **Raises:** `ValueError` naming the bone when `root` is not in the skeleton, or when a
    bone above it moves.
    """
    if motion is not None and motion.pose.num_bones != skeleton.num_bones:
        raise ValueError(
            f"the motion has {motion.pose.num_bones} bones, the skeleton {skeleton.num_bones}"
        )
    if motion is not None:
        require_concrete(
            "moving_root",
            "which bones move",
            "find the RootFrame outside and pass it in, or give root= and motion=None",
            skeleton,
            motion,
        )
    moves = (
        varying_bones(skeleton, motion)
        if motion is not None
        else np.zeros(skeleton.num_bones, bool)
    )
    if root is not None:
        bone = skeleton.index(root)
        moving = [skeleton.names[a] for a in skeleton.ancestors(bone) if moves[a]]
        if moving:
            raise ValueError(
                f"root {skeleton.names[bone]!r}: {moving[0]!r} above it moves over the clip, "
                "so it is no fixed frame of reference; name a bone with only static bones above"
            )
        return RootFrame.make(skeleton, motion, bone)
    bone = 0
    while not moves[bone]:
        below = [b for b in skeleton.subtree(bone)[1:] if moves[b]]
        if not below:
            return RootFrame.make(skeleton, motion, 0)
        holder = [c for c in skeleton.children(bone) if set(below) <= set(skeleton.subtree(c))]
        if not holder:
            break
        bone = holder[0]
    if bone and moves[bone] and not _carries(skeleton, motion, bone):
        # a bone that only turns on a static parent (a pendulum's link, an arm on a fixed
        # base) is a limb of the tree, not a root below a frame of reference
        return RootFrame.make(skeleton, motion, 0)
    return RootFrame.make(skeleton, motion, bone)


def _carries(skeleton: Skeleton, motion: Motion, bone: int) -> bool:
    """Whether `bone` can carry the body's translation: position channels in the file, or
    (a rig without channel names, as glTF) a translation that moves over the clip."""
    if skeleton.channels is not None:
        return any(c.endswith("position") for c in skeleton.channels[bone])
    tr = motion.pose.translations
    if tr is None:
        return False
    t = np.asarray(tr, np.float64)[:, bone]
    return bool(np.abs(t - t[0]).max() > LENGTH_TOL * _rig_size(skeleton))


@dataclasses.dataclass(frozen=True, eq=False)
class RootFrame:
    """A clip's moving root and the rig below it.

    **Fields:**
    - `bone`, `name`: the moving root in the full skeleton.
    - `static`: the bones above it, top first (empty when it is bone 0).
    - `bones`: the full skeleton's indices of the rig below the moving root (its subtree, in
      storage order): the reduced rig's bone `k` is the full rig's `bones[k]`.
    - `skeleton`: the reduced rig (the full skeleton itself when `static` is empty).
    """

    full: Skeleton
    bone: int
    static: tuple[int, ...]
    bones: tuple[int, ...]
    skeleton: Skeleton

    @classmethod
    def make(cls, skeleton: Skeleton, motion: Motion | None, bone: int) -> RootFrame:
        static = tuple(reversed(skeleton.ancestors(bone)))
        if not static:
            return cls(skeleton, 0, (), tuple(range(skeleton.num_bones)), skeleton)
        require_concrete(
            "RootFrame.make",
            "the static bones' frame",
            "make the RootFrame outside and pass it in",
            skeleton,
            motion,
        )
        bones = skeleton.subtree(bone)
        where = {b: k for k, b in enumerate(bones)}
        parents = [-1] + [where[skeleton.parents[b]] for b in bones[1:]]
        rot_f, pos_f = _rest_frame(skeleton, bone, motion)
        off = np.asarray(skeleton.offsets, np.float64)[list(bones)]
        rest = np.asarray(skeleton.rest_rotations, np.float64)[list(bones)]
        # the reduced root's rest transform is the moving root's in the world, so a rest pose
        # of the reduced rig stands where the full rig's does
        off[0] = pos_f + _npquat.rotate(rot_f, off[0])
        rest[0] = _npquat.multiply(rot_f, rest[0])
        dtype = skeleton.offsets.dtype
        sub = Skeleton(
            [skeleton.names[b] for b in bones],
            parents,
            off.astype(dtype),
            rest.astype(dtype),
            [skeleton.end_sites[b] for b in bones],
            None if skeleton.channels is None else [skeleton.channels[b] for b in bones],
        )
        return cls(skeleton, bone, static, bones, sub)

    @property
    def name(self) -> str:
        return self.full.names[self.bone]

    @property
    def is_identity(self) -> bool:
        return not self.static

    def describe(self) -> str:
        """`Hips (joint_Root above it is static)`, or the root's name alone."""
        if not self.static:
            return self.name
        names = ", ".join(self.full.names[b] for b in self.static)
        verb = "is" if len(self.static) == 1 else "are"
        return f"{self.name} ({names} above it {verb} static)"

    def index(self, bone: str | int) -> int:
        """The reduced rig's index of a full-rig bone; ValueError naming a static bone."""
        i = self.full.index(bone)
        if self.is_identity:
            return i
        try:
            return self.bones.index(i)
        except ValueError:
            what = "is static above" if i in self.static else "is outside the subtree of"
            raise ValueError(
                f"bone {self.full.names[i]!r} {what} the moving root {self.name!r}: nothing "
                "there moves, so it can take no constraint (pass root= to choose another)"
            ) from None

    def _frame(self, motion: Motion) -> tuple[np.ndarray, np.ndarray]:
        return chain_frame(self.full, self.static, motion)

    def _moving_translation(self, motion: Motion) -> np.ndarray:
        tr = motion.pose.translations
        if tr is None:
            off = np.asarray(self.full.offsets, np.float64)[self.bone]
            return np.broadcast_to(off, (motion.num_frames, 3))
        return np.asarray(tr, np.float64)[:, self.bone]

    def reduce(self, motion: Motion) -> Motion:
        """The clip on the reduced rig: the moving root's world translation and rotation as the
        root's, the other bones as they are."""
        if self.is_identity:
            return motion
        require_concrete(
            "RootFrame.reduce", "the static bones' frame", "reduce the clip outside", motion
        )
        pose = motion.pose
        r, p = self._frame(motion)
        rot = np.asarray(pose.rotations, np.float64)
        root = p + _npquat.rotate(r, self._moving_translation(motion))
        sub_rot = rot[:, list(self.bones)].copy()
        sub_rot[:, 0] = _npquat.multiply(r, rot[:, self.bone])
        tr = pose.translations
        dtype = pose.rotations.dtype
        sub_tr = None if tr is None else np.asarray(tr)[:, list(self.bones)]
        if sub_tr is not None and np.array_equal(
            sub_tr[:, 1:],
            np.broadcast_to(np.asarray(self.skeleton.offsets)[1:], sub_tr[:, 1:].shape),
        ):
            # only the moving root's translation was animated, and it is the root's now: the
            # reduced clip is the one an unwrapped file gives, bit for bit
            sub_tr = None
        return Motion(
            Pose(root.astype(dtype), sub_rot.astype(dtype), sub_tr),
            motion.fps,
        )

    def restore(self, edited: Motion, base: Motion, reduced: Motion | None = None) -> Motion:
        """The full rig's clip from an edit of `reduce(base)`: every frame where the edit left
        the reduced clip exactly as it was keeps `base`'s values bit for bit; elsewhere the
        moving root's translation and rotation are put back into its parent's frame. The static
        bones and every bone outside the moving root's subtree keep `base`'s values.

        **Arguments:**
        - `edited`: the edited reduced clip (as many frames as `base`).
        - `base`: the full clip that was reduced.
        - `reduced`: `reduce(base)`, when already computed.
        """
        if self.is_identity:
            return edited
        require_concrete(
            "RootFrame.restore",
            "which frames the edit changed",
            "restore the clip outside",
            edited,
            base,
        )
        if edited.num_frames != base.num_frames:
            raise ValueError(
                f"the edited clip has {edited.num_frames} frames, the base {base.num_frames}"
            )
        reduced = self.reduce(base) if reduced is None else reduced
        e, b0 = edited.pose, reduced.pose
        changed = np.any(np.asarray(e.root_position) != np.asarray(b0.root_position), axis=-1)
        changed |= np.any(np.asarray(e.rotations) != np.asarray(b0.rotations), axis=(1, 2))
        if e.translations is not None and b0.translations is not None:
            changed |= np.any(
                np.asarray(e.translations) != np.asarray(b0.translations), axis=(1, 2)
            )
        pose = base.pose
        dtype = pose.rotations.dtype
        rot = np.array(pose.rotations)
        root = np.array(pose.root_position)
        tr = None if pose.translations is None else np.array(pose.translations)
        f = np.flatnonzero(changed)
        if len(f):
            r, p = self._frame(base)
            r, p = r[f], p[f]
            inv = _npquat.conjugate(r)
            e_rot = np.asarray(e.rotations, np.float64)[f]
            sub = list(self.bones)
            rot[np.ix_(f, sub[1:])] = e_rot[:, 1:].astype(dtype)
            rot[f, self.bone] = _npquat.multiply(inv, e_rot[:, 0]).astype(dtype)
            local = _npquat.rotate(inv, np.asarray(e.root_position, np.float64)[f] - p)
            if tr is None:
                off = np.asarray(self.full.offsets)
                tr = np.broadcast_to(off, (base.num_frames, *off.shape)).astype(dtype)
            tr[f, self.bone] = local.astype(dtype)
            if e.translations is not None:
                e_tr = np.asarray(e.translations)[f]
                tr[np.ix_(f, sub[1:])] = e_tr[:, 1:].astype(dtype)
        return Motion(Pose(root, rot, tr), base.fps)

    def static_rotation(self, motion: Motion | None = None) -> np.ndarray:
        """The world rotation `(4,)` of the moving root's parent (its first frame's)."""
        if self.is_identity:
            return _npquat.IDENTITY.copy()
        if motion is None:
            return _rest_frame(self.full, self.bone, None)[0]
        return self._frame(motion[0:1])[0][0]


def chain_frame(skeleton: Skeleton, static: Sequence[int], motion: Motion):
    """World rotation `(frames, 4)` and position `(frames, 3)` at the end of the chain `static`
    (bone 0 down to the moving root's parent) at every frame, composed in float64."""
    pose = motion.pose
    rot = np.asarray(pose.rotations, np.float64)
    n = rot.shape[0]
    tr = None if pose.translations is None else np.asarray(pose.translations, np.float64)
    off = np.asarray(skeleton.offsets, np.float64)
    r = np.broadcast_to(_npquat.IDENTITY, (n, 4))
    p = np.zeros((n, 3))
    for k, b in enumerate(static):
        if k == 0:
            link = np.asarray(pose.root_position, np.float64)
        else:
            link = off[b] if tr is None else tr[:, b]
        p = p + _npquat.rotate(r, link)
        r = _npquat.multiply(r, rot[:, b])
    return r, p


def _rest_frame(skeleton: Skeleton, bone: int, motion: Motion | None):
    """World rotation and position of `bone`'s parent at the clip's first frame (the rest pose
    without a clip), float64."""
    if motion is None or motion.num_frames == 0:
        rot, pos = skeleton.rest_world(root_offset=True)
        return rot[skeleton.parents[bone]], pos[skeleton.parents[bone]]
    r, p = chain_frame(skeleton, tuple(reversed(skeleton.ancestors(bone))), motion[0:1])
    return r[0], p[0]


def constraint_bones(frame: RootFrame, constraints: Sequence) -> list:
    """The constraints with each bone renamed for the reduced rig (by name, so an index into
    the full rig cannot point at the wrong bone)."""
    out = []
    for c in constraints:
        k = frame.index(c.bone)
        out.append(dataclasses.replace(c, bone=frame.skeleton.names[k]))
    return out
