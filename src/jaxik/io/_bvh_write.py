"""Writing BVH: channel layouts, Euler angles from quaternions, the text of a file."""

from __future__ import annotations

import re

import numpy as np

from .. import _npquat
from ..pose import Motion
from ..skeleton import Skeleton
from ._bvh_spec import CANONICAL, CHANNEL_NAMES, BVHError, check_root_mode, rotation_axes

_POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
_DEFAULT_JOINT_CHANNELS = ("Zrotation", "Yrotation", "Xrotation")
_DEFAULT_ROOT_CHANNELS = _POSITION_CHANNELS + _DEFAULT_JOINT_CHANNELS
_NAME_OK = re.compile(r"[^\s{}]+( [^\s{}]+)*")


def _fmt(x) -> str:
    """Shortest decimal that reads back as the same number, never in exponent notation."""
    return np.format_float_positional(x + x.dtype.type(0), trim="-")


def _layout(skeleton: Skeleton, translations: np.ndarray | None, where: str):
    """Channel names per bone: the skeleton's own, or a default for skeletons built in code."""
    nb = skeleton.num_bones
    if skeleton.channels is not None:
        layout = []
        for i, chans in enumerate(skeleton.channels):
            canon = []
            for c in chans:
                cc = CANONICAL.get(c.lower())
                if cc is None:
                    raise BVHError(
                        f"bone {skeleton.names[i]!r} has unknown channel {c!r}; expected one "
                        f"of {', '.join(CHANNEL_NAMES)}",
                        where,
                    )
                if cc in canon:
                    raise BVHError(f"bone {skeleton.names[i]!r} lists {cc} twice", where)
                canon.append(cc)
            if skeleton.end_sites[i] and canon:
                raise BVHError(f"End Site {skeleton.names[i]!r} has channels {chans}", where)
            layout.append(tuple(canon))
        return layout
    offsets = np.asarray(skeleton.offsets, dtype=np.float64)
    layout = []
    for i in range(nb):
        if skeleton.end_sites[i]:
            layout.append(())
        elif i == 0:
            layout.append(_DEFAULT_ROOT_CHANNELS)
        elif translations is not None and not np.allclose(
            translations[:, i], offsets[i], rtol=1e-6, atol=1e-9
        ):
            layout.append(_POSITION_CHANNELS + _DEFAULT_JOINT_CHANNELS)
        else:
            layout.append(_DEFAULT_JOINT_CHANNELS)
    return layout


def _wrap(deg: np.ndarray) -> np.ndarray:
    """Angles in degrees wrapped to (-180, 180]."""
    return 180.0 - np.mod(180.0 - deg, 360.0)


def _quat_to_angles(q: np.ndarray, axes: str) -> tuple[np.ndarray, np.ndarray]:
    """Angles (degrees) about `axes` of rotations `q (frames, 4)`, and the largest residual
    angle about the axes that have no channel (0 when all three are present)."""
    full = axes + "".join(a for a in "xyz" if a not in axes)
    ang = _npquat.to_euler(q, full)
    if len(axes) == 3:
        return ang, np.zeros(len(q))
    if len(axes) == 2:
        # R_i(a) R_j(b) with |b| > 90 comes back as (a + 180, 180 - b, 180): take the other
        # of the two Euler solutions, the one with no rotation about the missing axis.
        flip = np.abs(ang[:, 2]) > 90.0
        alt = np.stack([ang[:, 0] + 180.0, 180.0 - ang[:, 1], ang[:, 2] + 180.0], axis=-1)
        ang = np.where(flip[:, None], _wrap(alt), ang)
    residual = np.abs(_wrap(ang[:, len(axes) :])).max(axis=-1, initial=0.0)
    return ang[:, : len(axes)], residual


def format_text(
    skeleton: Skeleton, motion: Motion, root_offset: str, decimals: int, where: str
) -> str:
    """The BVH text of `skeleton` and `motion`, checked; `where` names the target in errors."""
    check_root_mode(root_offset)
    if not isinstance(decimals, int) or not 0 <= decimals <= 17:
        raise ValueError(f"decimals must be an integer from 0 to 17, got {decimals!r}")
    nb = skeleton.num_bones
    pose = motion.pose
    rot = np.asarray(pose.rotations)
    if rot.ndim != 3 or rot.shape[1] != nb:
        raise BVHError(
            f"the motion's rotations have shape {rot.shape}, expected (frames, {nb}, 4) for "
            "this skeleton",
            where,
        )
    frames = rot.shape[0]
    root = np.asarray(pose.root_position, dtype=np.float64)
    trans = None if pose.translations is None else np.asarray(pose.translations, np.float64)
    offsets_native = np.asarray(skeleton.offsets)
    offsets = offsets_native.astype(np.float64)
    for what, arr in (
        ("rotations", rot),
        ("root_position", root),
        ("translations", trans),
        ("offsets", offsets[None]),
    ):
        if arr is None:
            continue
        bad = ~np.isfinite(arr)
        if bad.any():
            idx = np.argwhere(bad)[0]
            if what == "root_position":
                at = f"at frame {idx[0]}"
            elif what == "offsets":
                at = f"of bone {skeleton.names[idx[1]]!r}"
            else:
                at = f"of bone {skeleton.names[idx[1]]!r} at frame {idx[0]}"
            raise BVHError(f"cannot save non-finite {what} (NaN or inf) {at}", where)
    bad_names = [n for n in skeleton.names if not _NAME_OK.fullmatch(n)]
    if bad_names:
        raise BVHError(
            f"bone name {bad_names[0]!r} cannot be written to BVH (braces, tabs, newlines or "
            "repeated spaces)",
            where,
        )
    layout = _layout(skeleton, trans, where)
    children: list[list[int]] = [[] for _ in range(nb)]
    for i, p in enumerate(skeleton.parents):
        if p >= 0:
            children[p].append(i)
    for i in range(nb):
        if skeleton.end_sites[i] and children[i]:
            raise BVHError(f"End Site {skeleton.names[i]!r} has children", where)

    scale = max(1.0, float(np.abs(offsets).max(initial=0.0)), float(np.abs(root).max(initial=0)))
    pos_tol = 1e-5 * scale

    def columns(i: int) -> list[np.ndarray]:
        name = skeleton.names[i]
        out = []
        chans = layout[i]
        present = {c[0].lower() for c in chans if c.endswith("position")}
        if i == 0:
            base = root
            target = root - offsets[0] if root_offset == "add" else root
        else:
            base = trans[:, i] if trans is not None else np.broadcast_to(offsets[i], (frames, 3))
            target = base
        for a, axis in enumerate("xyz"):
            if axis not in present:
                dev = np.abs(base[:, a] - offsets[i, a]) if frames else np.zeros(0)
                if dev.size and dev.max() > pos_tol:
                    k = int(dev.argmax())
                    what = "root_position" if i == 0 else "translation"
                    raise BVHError(
                        f"bone {name!r} has no {axis.upper()}position channel, but its "
                        f"{what} differs from its OFFSET by {dev[k]:.6g} at frame {k}",
                        where,
                    )
        axes = rotation_axes(chans)
        if axes:
            angles, residual = _quat_to_angles(rot[:, i], axes)
        else:
            angles = np.zeros((frames, 0))
            w = np.abs(rot[:, i, 0]) / np.maximum(np.linalg.norm(rot[:, i], axis=-1), 1e-300)
            residual = np.rad2deg(2.0 * np.arccos(np.clip(w, 0.0, 1.0)))
        if frames and not skeleton.end_sites[i] and residual.max() > 1e-3:
            k = int(residual.argmax())
            raise BVHError(
                f"bone {name!r} has rotation channels only about {axes.upper() or 'no axes'}, "
                f"but its rotation at frame {k} turns {residual[k]:.6g} degrees about another "
                "axis",
                where,
            )
        for c in chans:
            a = _npquat.AXIS[c[0].lower()]
            if c.endswith("position"):
                out.append(target[:, a])
            else:
                out.append(angles[:, axes.index(c[0].lower())])
        return out

    lines = ["HIERARCHY"]
    cols: list[np.ndarray] = []
    stack: list[tuple[int, int, bool]] = [(0, 0, True)]
    while stack:
        i, depth, opening = stack.pop()
        ind = "\t" * depth
        if not opening:
            lines.append(f"{ind}}}")
            continue
        off = " ".join(_fmt(v) for v in offsets_native[i])
        if skeleton.end_sites[i]:
            lines += [f"{ind}End Site", f"{ind}{{", f"{ind}\tOFFSET {off}", f"{ind}}}"]
            continue
        lines += [f"{ind}{'ROOT' if i == 0 else 'JOINT'} {skeleton.names[i]}", f"{ind}{{"]
        lines.append(f"{ind}\tOFFSET {off}")
        lines.append(" ".join([f"{ind}\tCHANNELS {len(layout[i])}", *layout[i]]).rstrip())
        cols += columns(i)
        stack.append((i, depth, False))
        stack += [(c, depth + 1, True) for c in reversed(children[i])]
    lines += ["MOTION", f"Frames: {frames}", f"Frame Time: {_fmt(np.float64(1.0 / motion.fps))}"]
    if cols and frames:
        data = np.round(np.stack(cols, axis=-1), decimals) + 0.0  # + 0.0 turns -0.0 into 0.0
        row = " ".join([f"%.{decimals}f"] * data.shape[1])
        lines += [row % tuple(r) for r in data.tolist()]
    elif frames:
        lines += [""] * frames
    return "\n".join(lines) + "\n"
