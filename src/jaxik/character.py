"""The built-in default character: a 27-bone humanoid (metres, Y up, facing +Z) and a walk.

Everything is generated here, no downloads. The walk is built the way an animator would:
foot paths first (planted during stance, an arc during swing), the pelvis path, then a
closed-form two-bone leg solve per frame, so the feet really stay planted during contact.
"""

from __future__ import annotations

import numpy as np

from . import quat
from .pose import Motion, Pose
from .skeleton import Skeleton

__all__ = ["default_skeleton", "walk_cycle", "default_character"]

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


def default_skeleton() -> Skeleton:
    """The built-in 27-bone humanoid in a T-pose (metres, Y up, facing +Z, 1.72 m tall)."""
    names = [b[0] for b in _BONES]
    parents = [-1 if b[1] is None else names.index(b[1]) for b in _BONES]
    ends = [n.endswith("_End") for n in names]
    return Skeleton(names, parents, np.array([b[2] for b in _BONES]), end_sites=ends)


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _arc(c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Shortest-arc quaternions turning direction c into direction d."""
    c = c / np.linalg.norm(c, axis=-1, keepdims=True)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    q = np.concatenate([1.0 + np.sum(c * d, -1, keepdims=True), np.cross(c, d)], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _leg(hip_world, pelvis_rot, ankle_target, foot_world_rot):
    """Closed-form two-bone solve: thigh, knee (hinge about X) and ankle local rotations."""
    d = _np(quat.rotate(quat.conjugate(pelvis_rot), ankle_target - hip_world))
    reach = np.clip(np.linalg.norm(d, axis=-1), abs(_THIGH - _SHIN) + 1e-6, _THIGH + _SHIN - 1e-6)
    cos_phi = (_THIGH**2 + _SHIN**2 - reach**2) / (2 * _THIGH * _SHIN)
    knee = np.pi - np.arccos(np.clip(cos_phi, -1, 1))  # flexion, shin swings back (+X rotation)
    chain = np.stack(
        [np.zeros_like(knee), -_THIGH - _SHIN * np.cos(knee), -_SHIN * np.sin(knee)], axis=-1
    )
    q_thigh = _arc(chain, d)
    q_knee = _np(quat.from_axis_angle(np.array([1.0, 0, 0]), knee))
    shin_world = _np(quat.multiply(quat.multiply(pelvis_rot, q_thigh), q_knee))
    q_ankle = _np(quat.multiply(quat.conjugate(shin_world), foot_world_rot))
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
    pelvis = _np(
        quat.multiply(quat.from_axis_angle(y_axis, yaw), quat.from_axis_angle(z_axis, roll))
    )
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
        foot_rot = _np(
            quat.multiply(quat.from_axis_angle(y_axis, yaw), quat.from_axis_angle(x_axis, pitch))
        )
        hip_world = hips + _np(quat.rotate(pelvis, sk.offsets[idx[f"{side}UpLeg"]]))
        thigh, knee, ankle_q = _leg(hip_world, pelvis, ankle, foot_rot)
        rot[:, idx[f"{side}UpLeg"]] = thigh
        rot[:, idx[f"{side}Leg"]] = knee
        rot[:, idx[f"{side}Foot"]] = ankle_q
        # arms hang and swing against the leg on the same side
        swing = np.deg2rad(18.0) * np.sin(2 * np.pi * (ph / 1.0) + np.pi / 2) * -1
        down = quat.from_axis_angle(z_axis, np.full(num_frames, -sign * np.deg2rad(78.0)))
        rot[:, idx[f"{side}Arm"]] = _np(quat.multiply(quat.from_axis_angle(x_axis, -swing), down))
        elbow = np.deg2rad(12.0) + np.deg2rad(8.0) * (0.5 + 0.5 * np.sin(2 * np.pi * ph))
        rot[:, idx[f"{side}ForeArm"]] = _np(quat.from_axis_angle(y_axis, sign * elbow))

    counter = _np(quat.from_axis_angle(y_axis, -1.5 * yaw))
    rot[:, idx["Spine1"]] = counter
    rot[:, idx["Neck"]] = _np(quat.from_axis_angle(y_axis, 0.5 * yaw))
    return Motion(Pose(hips, rot), fps)


def default_character(num_frames: int = 120, fps: float = 30.0) -> tuple[Skeleton, Motion]:
    """The built-in skeleton and its walk."""
    return default_skeleton(), walk_cycle(num_frames, fps)
