"""Built-in skeletons and motions, generated here with no downloads.

- `default_character()`: a 27-bone humanoid (metres, Y up, facing +Z) with a procedural walk,
  as a `Character`; `default_skeleton()` and `walk_cycle()` are its two halves.
- `humanoid(scheme)`: CMU subject 01's skeleton (offsets rounded from `cmu_01_01.bvh`, in CMU
  units of about 5.6 cm) with the bone names of a common naming scheme.
- `chain(n)`: a simple open chain.

The walk is built the way an animator would: foot paths first (planted during stance, an arc
during swing), the pelvis path, then a closed-form two-bone leg solve per frame, so the feet
really stay planted during contact. It is set-up code in numpy float64: nothing compiles.
"""

from __future__ import annotations

import numpy as np

from . import _npquat as nq
from .mesh import Character
from .pose import Motion, Pose
from .skeleton import Skeleton

__all__ = [
    "default_character",
    "default_skeleton",
    "walk_cycle",
    "humanoid",
    "chain",
    "with_static_root",
]

_THIGH, _SHIN, _ANKLE_HEIGHT = 0.45, 0.43, 0.08

_BONES = [
    # name, parent, offset (parent frame, metres)
    ("Hips", None, (0.0, 0.0, 0.0)),
    ("Spine", "Hips", (0.0, 0.10, 0.0)),
    ("Spine1", "Spine", (0.0, 0.12, 0.0)),
    ("Spine2", "Spine1", (0.0, 0.12, 0.0)),
    ("Neck", "Spine2", (0.0, 0.14, 0.0)),
    ("Head", "Neck", (0.0, 0.10, 0.02)),
    ("Head_End", "Head", (0.0, 0.18, 0.0)),
    ("LeftShoulder", "Spine2", (0.04, 0.10, 0.0)),
    ("LeftArm", "LeftShoulder", (0.14, 0.0, 0.0)),
    ("LeftForeArm", "LeftArm", (0.28, 0.0, 0.0)),
    ("LeftHand", "LeftForeArm", (0.25, 0.0, 0.0)),
    ("LeftHand_End", "LeftHand", (0.10, 0.0, 0.0)),
    ("RightShoulder", "Spine2", (-0.04, 0.10, 0.0)),
    ("RightArm", "RightShoulder", (-0.14, 0.0, 0.0)),
    ("RightForeArm", "RightArm", (-0.28, 0.0, 0.0)),
    ("RightHand", "RightForeArm", (-0.25, 0.0, 0.0)),
    ("RightHand_End", "RightHand", (-0.10, 0.0, 0.0)),
    ("LeftUpLeg", "Hips", (0.10, -0.05, 0.0)),
    ("LeftLeg", "LeftUpLeg", (0.0, -_THIGH, 0.0)),
    ("LeftFoot", "LeftLeg", (0.0, -_SHIN, 0.0)),
    ("LeftToeBase", "LeftFoot", (0.0, -_ANKLE_HEIGHT, 0.12)),
    ("LeftToeBase_End", "LeftToeBase", (0.0, 0.0, 0.06)),
    ("RightUpLeg", "Hips", (-0.10, -0.05, 0.0)),
    ("RightLeg", "RightUpLeg", (0.0, -_THIGH, 0.0)),
    ("RightFoot", "RightLeg", (0.0, -_SHIN, 0.0)),
    ("RightToeBase", "RightFoot", (0.0, -_ANKLE_HEIGHT, 0.12)),
    ("RightToeBase_End", "RightToeBase", (0.0, 0.0, 0.06)),
]


def default_character(num_frames: int = 120, fps: float = 30.0) -> Character:
    """The built-in walker: `default_skeleton()` with its `walk_cycle()` as animation "walk".

    **Arguments:** `num_frames` of the walk at `fps`.
    **Returns:** a `Character` without meshes, Y up, in metres; `.skeleton` and `.motion` are
    the two halves.
    """
    return Character(
        default_skeleton(),
        (),
        {"walk": walk_cycle(num_frames, fps)},
        up_axis=1,
        unit=1.0,
        name="jaxik walker",
    )


def default_skeleton() -> Skeleton:
    """The built-in 27-bone humanoid in a T-pose (metres, Y up, facing +Z, 1.72 m tall)."""
    names = [b[0] for b in _BONES]
    parents = [-1 if b[1] is None else names.index(b[1]) for b in _BONES]
    ends = [n.endswith("_End") for n in names]
    return Skeleton(names, parents, np.array([b[2] for b in _BONES]), end_sites=ends)


def _leg(hip_world, pelvis_rot, ankle_target, foot_world_rot):
    """Closed-form two-bone solve: thigh, knee (hinge about X) and ankle local rotations."""
    d = nq.rotate(nq.conjugate(pelvis_rot), ankle_target - hip_world)
    reach = np.clip(np.linalg.norm(d, axis=-1), abs(_THIGH - _SHIN) + 1e-6, _THIGH + _SHIN - 1e-6)
    cos_phi = (_THIGH**2 + _SHIN**2 - reach**2) / (2 * _THIGH * _SHIN)
    knee = np.pi - np.arccos(np.clip(cos_phi, -1, 1))  # flexion, shin swings back (+X rotation)
    chain = np.stack(
        [np.zeros_like(knee), -_THIGH - _SHIN * np.cos(knee), -_SHIN * np.sin(knee)], axis=-1
    )
    q_thigh = nq.arc(chain, d)
    q_knee = nq.from_axis_angle(np.array([1.0, 0, 0]), knee)
    shin_world = nq.multiply(nq.multiply(pelvis_rot, q_thigh), q_knee)
    q_ankle = nq.multiply(nq.conjugate(shin_world), foot_world_rot)
    return q_thigh, q_knee, q_ankle


def walk_cycle(
    num_frames: int = 120, fps: float = 30.0, *, period: float = 1.1, stride: float = 1.1
) -> Motion:
    """A procedural walk along +Z for `default_skeleton()`, feet planted during stance.

    **Arguments:** `num_frames` at `fps`; `period` seconds per gait cycle (two steps);
    `stride` metres travelled per cycle.
    **Returns:** a `Motion` with float64 arrays.
    """
    if num_frames < 1:
        raise ValueError(f"num_frames must be at least 1, got {num_frames}")
    sk = default_skeleton()
    idx = {n: i for i, n in enumerate(sk.names)}
    t = np.arange(num_frames) / fps
    phase = (t / period) % 1.0
    speed = stride / period
    duty = 0.6

    yaw = np.deg2rad(4.0) * np.sin(2 * np.pi * t / period)
    roll = np.deg2rad(2.0) * np.sin(2 * np.pi * t / period + np.pi / 2)
    y_axis, z_axis, x_axis = np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), np.array([1.0, 0, 0])
    pelvis = nq.multiply(nq.from_axis_angle(y_axis, yaw), nq.from_axis_angle(z_axis, roll))
    hips = np.stack(
        [
            0.02 * np.sin(2 * np.pi * t / period),
            0.92 + 0.015 * np.cos(4 * np.pi * t / period),
            speed * t,
        ],
        axis=-1,
    )
    rot = np.tile(np.array([1.0, 0, 0, 0]), (num_frames, sk.num_bones, 1))
    rot[:, 0] = pelvis

    for side, sign, offset_phase in (("Left", 1.0, 0.0), ("Right", -1.0, 0.5)):
        ph = (phase + offset_phase) % 1.0
        cycle = np.floor(t / period + offset_phase)
        stance = ph < duty
        # the foot lands at the start of stance, directly ahead of where the hips will be
        land_z = speed * period * (cycle - offset_phase) + 0.5 * duty * stride
        swing_s = np.clip((ph - duty) / (1 - duty), 0, 1)
        ease = 0.5 - 0.5 * np.cos(np.pi * swing_s)
        foot_z = np.where(stance, land_z, land_z + stride * ease)
        lift = np.where(stance, 0.0, 0.09 * np.sin(np.pi * swing_s))
        ankle = np.stack([np.full(num_frames, sign * 0.11), _ANKLE_HEIGHT + lift, foot_z], axis=-1)
        pitch = np.where(stance, 0.0, np.deg2rad(15.0) * np.sin(np.pi * swing_s))
        foot_rot = nq.multiply(nq.from_axis_angle(y_axis, yaw), nq.from_axis_angle(x_axis, pitch))
        hip_world = hips + nq.rotate(pelvis, sk.offsets[idx[f"{side}UpLeg"]])
        thigh, knee, ankle_q = _leg(hip_world, pelvis, ankle, foot_rot)
        rot[:, idx[f"{side}UpLeg"]] = thigh
        rot[:, idx[f"{side}Leg"]] = knee
        rot[:, idx[f"{side}Foot"]] = ankle_q
        # arms hang and swing against the leg on the same side
        swing = np.deg2rad(18.0) * np.sin(2 * np.pi * (ph / 1.0) + np.pi / 2) * -1
        down = nq.from_axis_angle(z_axis, np.full(num_frames, -sign * np.deg2rad(78.0)))
        rot[:, idx[f"{side}Arm"]] = nq.multiply(nq.from_axis_angle(x_axis, -swing), down)
        elbow = np.deg2rad(12.0) + np.deg2rad(8.0) * (0.5 + 0.5 * np.sin(2 * np.pi * ph))
        rot[:, idx[f"{side}ForeArm"]] = nq.from_axis_angle(y_axis, sign * elbow)

    counter = nq.from_axis_angle(y_axis, -1.5 * yaw)
    rot[:, idx["Spine1"]] = counter
    rot[:, idx["Neck"]] = nq.from_axis_angle(y_axis, 0.5 * yaw)
    return Motion(Pose(hips, rot), fps)


# role, parent role, offset (CMU subject 01), End Site?
_CMU = [
    ("Hips", None, (0.0, 0.0, 0.0), False),
    ("LHipJoint", "Hips", (0.0, 0.0, 0.0), False),
    ("LeftUpLeg", "LHipJoint", (1.363, -1.795, 0.839), False),
    ("LeftLeg", "LeftUpLeg", (2.448, -6.726, 0.0), False),
    ("LeftFoot", "LeftLeg", (2.562, -7.040, 0.0), False),
    ("LeftToeBase", "LeftFoot", (0.158, -0.433, 2.323), False),
    ("LeftToeBase_End", "LeftToeBase", (0.0, 0.0, 1.190), True),
    ("RHipJoint", "Hips", (0.0, 0.0, 0.0), False),
    ("RightUpLeg", "RHipJoint", (-1.306, -1.795, 0.839), False),
    ("RightLeg", "RightUpLeg", (-2.543, -6.986, 0.0), False),
    ("RightFoot", "RightLeg", (-2.568, -7.056, 0.0), False),
    ("RightToeBase", "RightFoot", (-0.165, -0.453, 2.363), False),
    ("RightToeBase_End", "RightToeBase", (0.0, 0.0, 1.211), True),
    ("LowerBack", "Hips", (0.0, 0.0, 0.0), False),
    ("Spine", "LowerBack", (0.028, 2.036, -0.193), False),
    ("Spine1", "Spine", (0.057, 2.049, -0.043), False),
    ("Neck", "Spine1", (0.0, 0.0, 0.0), False),
    ("Neck1", "Neck", (-0.054, 1.746, 0.172), False),
    ("Head", "Neck1", (0.104, 1.761, -0.124), False),
    ("Head_End", "Head", (0.037, 1.770, -0.062), True),
    ("LeftShoulder", "Spine1", (0.0, 0.0, 0.0), False),
    ("LeftArm", "LeftShoulder", (3.362, 1.201, -0.311), False),
    ("LeftForeArm", "LeftArm", (4.983, 0.0, 0.0), False),
    ("LeftHand", "LeftForeArm", (3.484, 0.0, 0.0), False),
    ("LeftHand_End", "LeftHand", (0.715, 0.0, 0.0), True),
    ("RightShoulder", "Spine1", (0.0, 0.0, 0.0), False),
    ("RightArm", "RightShoulder", (-3.137, 1.374, -0.405), False),
    ("RightForeArm", "RightArm", (-5.242, 0.0, 0.0), False),
    ("RightHand", "RightForeArm", (-3.444, 0.0, 0.0), False),
    ("RightHand_End", "RightHand", (-0.623, 0.0, 0.0), True),
]

_RENAME = {
    "cmu": {},
    "mixamo": {
        "LHipJoint": None,
        "RHipJoint": None,
        "LowerBack": None,
        "Spine": "Spine",
        "Spine1": "Spine1",
        "Neck": "Spine2",
        "Neck1": "Neck",
        "LeftToeBase_End": "LeftToe_End",
        "RightToeBase_End": "RightToe_End",
        "Head_End": "HeadTop_End",
    },
    "lafan": {
        "LHipJoint": None,
        "RHipJoint": None,
        "LowerBack": None,
        "Neck": "Spine2",
        "Neck1": "Neck",
        "LeftToeBase": "LeftToe",
        "RightToeBase": "RightToe",
        "LeftToeBase_End": "LeftToe_End",
        "RightToeBase_End": "RightToe_End",
    },
}


def humanoid(scheme: str = "cmu", prefix: str = "") -> Skeleton:
    """CMU subject 01's skeleton named after `scheme` (`"cmu"`, `"mixamo"`, `"lafan"`).

    Bones a scheme lacks (CMU's zero-length `LHipJoint`, `LowerBack`) are merged into their
    parent; every name gets `prefix` (e.g. `"mixamorig:"`).
    """
    if scheme not in _RENAME:
        raise ValueError(f"unknown naming scheme {scheme!r}; one of {', '.join(_RENAME)}")
    rename = _RENAME[scheme]
    names, parents, offsets, ends = [], [], [], []
    where: dict[str, int] = {}
    carry: dict[str, tuple[str | None, np.ndarray]] = {}  # dropped bone -> (kept ancestor, offset)
    for role, parent, off, end in _CMU:
        off = np.asarray(off)
        anchor, extra = parent, np.zeros(3)
        while anchor in carry:
            anchor, more = carry[anchor]
            extra = extra + more
        new = rename.get(role, role)
        if new is None:
            carry[role] = (anchor, off + extra)
            continue
        where[role] = len(names)
        names.append(prefix + new)
        parents.append(-1 if anchor is None else where[anchor])
        offsets.append(off + extra)
        ends.append(end)
    return Skeleton(names, parents, np.asarray(offsets), end_sites=ends)


def chain(n: int = 6, length: float = 1.0, seed: int = 0) -> Skeleton:
    """An open chain of `n` bones with unequal, non-collinear links plus an End Site."""
    rng = np.random.default_rng(seed)
    offsets = [np.zeros(3)]
    for _ in range(n):
        d = np.array([0.0, 1.0, 0.0]) + 0.3 * rng.normal(size=3)
        offsets.append(length * (0.6 + 0.8 * rng.random()) * d / np.linalg.norm(d))
    names = [f"b{i}" for i in range(n)] + [f"b{n - 1}_End"]
    ends = [False] * n + [True]
    return Skeleton(names, list(range(-1, n)), np.asarray(offsets), end_sites=ends)


def with_static_root(
    skeleton: Skeleton,
    motion: Motion,
    names: tuple[str, ...] = ("joint_Root",),
    rotation=None,
    position=None,
) -> tuple[Skeleton, Motion]:
    """The same clip on a production-style rig: static bones `names` above its root, as
    exporters put an `Armature` or a `joint_Root` above the pelvis.

    The first static bone holds world `rotation` (wxyz) and `position` at every frame, the
    others are identities at its origin, and the old root's translation and rotation are
    expressed in their frame, so every world position is unchanged: what a clip's results
    must not depend on (`jaxik.moving_root`). Numpy only; the old root gets animated
    translations (a BVH file then writes six channels on both).

    **Returns:** `(skeleton, motion)` with `len(names)` more bones at the top.
    """
    k, n = len(names), skeleton.num_bones
    rot = nq.IDENTITY if rotation is None else nq.normalize(np.asarray(rotation, np.float64))
    pos = np.zeros(3) if position is None else np.asarray(position, np.float64)
    off = np.zeros((k + n, 3))
    off[k:] = np.asarray(skeleton.offsets, np.float64)
    parents = [-1, *range(k - 1), k - 1, *[p + k for p in skeleton.parents[1:]]]
    rest = np.tile(nq.IDENTITY, (k + n, 1))
    rest[k:] = np.asarray(skeleton.rest_rotations, np.float64)
    wrapped = Skeleton(
        [*names, *skeleton.names], parents, off, rest, [False] * k + list(skeleton.end_sites)
    )
    f = motion.num_frames
    q = np.asarray(motion.pose.rotations, np.float64)
    out_q = np.tile(nq.IDENTITY, (f, k + n, 1))
    out_q[:, 0] = rot
    out_q[:, k:] = q
    inv = nq.conjugate(rot)
    out_q[:, k] = nq.multiply(inv, q[:, 0])
    tr = np.broadcast_to(off, (f, k + n, 3)).copy()
    if motion.pose.translations is not None:
        tr[:, k + 1 :] = np.asarray(motion.pose.translations, np.float64)[:, 1:]
    tr[:, k] = nq.rotate(inv, np.asarray(motion.pose.root_position, np.float64) - pos)
    dtype = motion.pose.rotations.dtype
    pose = Pose(np.broadcast_to(pos, (f, 3)).astype(dtype), out_q.astype(dtype), tr.astype(dtype))
    return wrapped, Motion(pose, motion.fps)
