"""`jaxik info` and `jaxik fk`: what a file holds, and world positions at one frame.

Both read .bvh, .ikf, .gltf and .glb (a file with another suffix is read as BVH) and use the
first animation (`--animation` picks another), or the rest pose when there is none.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from dataclasses import replace

from ._common import CLIError, add_command, load, x64

__all__ = ["add_parser"]


def add_parser(subparsers) -> None:
    """Add `info` and `fk` to the `jaxik` subcommands."""
    add_command(
        subparsers,
        "info",
        "show a file's skeleton, frames, fps, up axis, height, channel orders",
        _add_info,
        _run_info,
    )
    add_command(
        subparsers, "fk", "print world positions of every bone at one frame", _add_fk, _run_fk
    )


# ---- info ------------------------------------------------------------------------------------


def _add_info(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="a .bvh, .ikf, .gltf or .glb file")
    p.add_argument("--animation", help="which animation of a glTF file (default: the first)")
    p.add_argument(
        "--up",
        type=str.upper,
        choices=("X", "Y", "Z"),
        help="the up axis to measure the height along (default: decided from the motion)",
    )


def _run_info(args: argparse.Namespace) -> int:
    from ..ground import estimate_up

    with x64():
        loaded = load(args.file, animation=args.animation)
        skeleton, motion, char = loaded.skeleton, loaded.motion, loaded.character
        if args.up is None and not loaded.bvh and motion is None:
            # no motion to judge by: the axis the file declares (glTF is Y up by its spec)
            up = replace(estimate_up(skeleton, None, char.up_axis), source="declared by the file")
        else:
            up = estimate_up(skeleton, motion, args.up)
    joints = [i for i in range(skeleton.num_bones) if not skeleton.end_sites[i]]
    ends = skeleton.num_bones - len(joints)
    clip = motion is not None and motion.num_frames > 0
    over = "standing extent" if clip else "rest pose extent"
    out = [
        f"file:            {args.file}",
        f"bones:           {skeleton.num_bones} ({len(joints)} joints, {ends} End Sites)",
    ]
    if not loaded.bvh and char.animations:
        anims = ", ".join(f"{k} ({m.num_frames} frames)" for k, m in char.animations.items())
        out.append(f"animations:      {anims}; shown: {loaded.animation}")
    if motion is None:
        out += ["frames:          0 (no animation: the rest pose)", "fps:             none"]
    else:
        out += [
            f"frames:          {motion.num_frames}",
            f"fps:             {motion.fps:.6g} (frame time {1.0 / motion.fps:.6g} s, "
            f"duration {motion.duration:.6g} s)",
        ]
    if clip:
        from ..rootframe import moving_root

        out.append(f"root:            {moving_root(skeleton, motion).describe()}")
    out += [
        f"up:              {up.describe()}",
        f"height:          {up.height:.6g} ({over} along {up.name}"
        f"{' over the clip' if clip else ''}, file units)",
    ]
    if char.meshes:
        verts = sum(int(m.vertices.shape[0]) for m in char.meshes)
        out.append(f"meshes:          {len(char.meshes)} ({verts} vertices)")
    if skeleton.channels is not None:
        from ..io import rotation_axes

        channels = skeleton.channels
        orders = Counter(rotation_axes(channels[i]).upper() or "none" for i in joints)
        n_pos = sum(
            1 for i in joints[1:] if any(c.endswith("position") for c in channels[i])
        )  # non-root joints with position channels
        out += [
            "rotation orders: "
            + ", ".join(f"{o} ({n} joint{'s' * (n != 1)})" for o, n in orders.most_common()),
            f"position channels on non-root joints: {n_pos}",
        ]
    else:
        channels = ((),) * skeleton.num_bones
        moved = motion is not None and motion.pose.translations is not None
        out += [
            "rotation orders: none (the file keys quaternions)",
            f"translations:    {'every bone' if moved else 'the root only'}",
        ]
    out += ["", "bone tree (channels):" if skeleton.channels is not None else "bone tree:"]
    depth = {b: d for d, level in enumerate(skeleton.levels) for b in level}
    # bones are stored depth first as in the file, so storage order is the tree order
    for i in range(skeleton.num_bones):
        if skeleton.channels is None:
            out.append(f"{'  ' * depth[i]}{skeleton.names[i]}")
            continue
        tag = "(End Site)" if skeleton.end_sites[i] else " ".join(channels[i]) or "(no channels)"
        out.append(f"{'  ' * depth[i]}{skeleton.names[i]}  {tag}")
    print("\n".join(out))
    return 0


# ---- fk --------------------------------------------------------------------------------------


def _add_fk(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="a .bvh, .ikf, .gltf or .glb file")
    p.add_argument(
        "--frame", type=int, default=0, help="0-based frame (negative counts from the end)"
    )
    p.add_argument("--animation", help="which animation of a glTF file (default: the first)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument(
        "--root-offset",
        choices=("replace", "add"),
        help="BVH: root position channels replace the root OFFSET (default) or add to it",
    )


def _run_fk(args: argparse.Namespace) -> int:
    import numpy as np

    from ..fk import fk
    from ..mesh import rest_pose

    with x64():
        loaded = load(args.file, animation=args.animation, root_offset=args.root_offset)
        skeleton, motion = loaded.skeleton, loaded.motion
        if motion is None:  # only the rest pose: it is frame 0
            if args.frame not in (0, -1):
                raise CLIError(
                    f"frame {args.frame} is out of range: {args.file} has no animation, "
                    "only the rest pose (frame 0)"
                )
            n, frame, pose, fps = 1, 0, rest_pose(skeleton), None
        else:
            n = motion.num_frames
            if n == 0:
                raise CLIError(f"{args.file} has no frames")
            if not -n <= args.frame < n:
                raise CLIError(
                    f"frame {args.frame} is out of range: {args.file} has frames 0 to {n - 1}"
                )
            frame = args.frame % n
            pose, fps = motion.frame(frame), motion.fps
        positions = np.asarray(fk(skeleton, pose).positions, dtype=np.float64)
    time = frame / fps if fps else 0.0
    if args.json:
        doc = {
            "file": args.file,
            "animation": loaded.animation,
            "frame": frame,
            "time": time,
            "positions": {
                name: [float(v) for v in p]
                for name, p in zip(skeleton.names, positions, strict=True)
            },
        }
        print(json.dumps(doc, indent=1))
        return 0
    width = max(4, *(len(s) for s in skeleton.names))
    head = (
        f"frame {frame} of {n} (t = {time:.6g} s)"
        if motion is not None
        else "the rest pose (no animation)"
    )
    out = [
        f"{head}, world positions in file units",
        f"{'bone':<{width}} {'x':>12} {'y':>12} {'z':>12}",
    ]
    for name, (x, y, z) in zip(skeleton.names, positions, strict=True):
        out.append(f"{name:<{width}} {x:12.6f} {y:12.6f} {z:12.6f}")
    print("\n".join(out))
    return 0
