"""The `jaxik` command line.

    jaxik info FILE                  bone tree, frames, fps, up axis, height, channel orders
    jaxik fk FILE --frame N          world positions of every bone (a table, or --json)
    jaxik convert IN OUT             between .bvh, .ikf (+ .ikm) and .gltf/.glb
    jaxik render IN -o OUT.png|.gif  a filmstrip or animation of the skeleton (--mesh)
    jaxik edit IN.bvh -o OUT.bvh --reach RightHand@120=x,y,z [--pin LeftFoot@30:60]
                                     [--keep-contacts] [--lock Spine] [--plot curves.png]
    jaxik demo [--out DIR]           the main job on the built-in character

Adding a command: write `_add_<name>(parser)` to declare its arguments and `_run_<name>(args)
-> int` to run it, then list it in `COMMANDS`. A user error (bad file, bad option value) is
raised as `CLIError`, `OSError` or `ValueError` (`BVHError` is one): `main` prints it as one
line `jaxik: error: ...` on stderr and returns 2, never a traceback.

`info` and `fk` read .bvh, .ikf, .gltf and .glb (a file with another suffix is read as BVH)
and use the first animation (`--animation` picks another), or the rest pose when there is none.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from . import _cli_edit, _cli_mesh

if TYPE_CHECKING:
    from .mesh import Character
    from .pose import Motion
    from .skeleton import Skeleton

__all__ = ["main", "CLIError", "COMMANDS"]


class CLIError(Exception):
    """A user error, printed as one line `jaxik: error: <message>`."""


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


@dataclass(frozen=True)
class _Loaded:
    """What `info` and `fk` read from a file: one motion (None: only the rest pose)."""

    skeleton: Skeleton
    motion: Motion | None
    animation: str | None
    character: Character | None  # None for BVH


def _load(path: str, root_offset: str | None = None, animation: str | None = None) -> _Loaded:
    from pathlib import Path

    from .io import load_bvh
    from .io.mesh import load_character

    suffix = Path(path).suffix.lower()
    bvh = suffix not in (".ikf", ".gltf", ".glb")
    if not bvh and root_offset is not None:
        raise CLIError(f"--root-offset applies to BVH files only, not {path}")
    try:
        if Path(path).is_dir():
            raise IsADirectoryError(path)
        if bvh:
            skeleton, motion = load_bvh(path, root_offset=root_offset or "replace")
            if animation is not None and animation != Path(path).stem:
                raise CLIError(f"{path} has one motion, {Path(path).stem}: no --animation to pick")
            return _Loaded(skeleton, motion, Path(path).stem, None)
        char = load_character(path)
    except FileNotFoundError:
        raise CLIError(f"no such file: {path}") from None
    except IsADirectoryError:
        raise CLIError(f"{path} is a folder, not a file") from None
    except OSError as e:
        raise CLIError(f"cannot read {path}: {e.strerror or e}") from None
    if not char.animations:
        if animation is not None:
            raise CLIError(f"{path} has no animations, only the rest pose")
        return _Loaded(char.skeleton, None, None, char)
    name = next(iter(char.animations)) if animation is None else animation
    if name not in char.animations:
        raise CLIError(
            f"{path} has no animation {name!r}; it has {', '.join(map(repr, char.animations))}"
        )
    return _Loaded(char.skeleton, char.animations[name], name, char)


def _x64():
    """64-bit floats for the duration of a command, so printed numbers are exact to 1e-9."""
    import jax

    return jax.enable_x64(True)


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


def _rotation_order(channels: Sequence[str]) -> str:
    return "".join(c[0].upper() for c in channels if c.endswith("rotation"))


def _run_info(args: argparse.Namespace) -> int:
    from .ground import estimate_up

    with _x64():
        loaded = _load(args.file, animation=args.animation)
        skeleton, motion, char = loaded.skeleton, loaded.motion, loaded.character
        if args.up is None and char is not None and motion is None:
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
    if char is not None and char.animations:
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
    out += [
        f"up:              {up.describe()}",
        f"height:          {up.height:.6g} ({over} along {up.name}"
        f"{' over the clip' if clip else ''}, file units)",
    ]
    if char is not None and char.meshes:
        verts = sum(int(m.vertices.shape[0]) for m in char.meshes)
        out.append(f"meshes:          {len(char.meshes)} ({verts} vertices)")
    if skeleton.channels is not None:
        channels = skeleton.channels
        orders = Counter(_rotation_order(channels[i]) or "none" for i in joints)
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
    depth = [0] * skeleton.num_bones
    for i, p in enumerate(skeleton.parents):
        depth[i] = 0 if p < 0 else depth[p] + 1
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

    from .fk import fk
    from .mesh import rest_pose

    with _x64():
        loaded = _load(args.file, args.root_offset, args.animation)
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


# ---- the command table: add new commands here --------------------------------------------------

COMMANDS: tuple[Command, ...] = (
    Command(
        "info",
        "show a file's skeleton, frames, fps, up axis, height, channel orders",
        _add_info,
        _run_info,
    ),
    Command("fk", "print world positions of every bone at one frame", _add_fk, _run_fk),
    Command(
        "convert",
        "convert between .bvh, .ikf (+ .ikm) and .gltf/.glb",
        _cli_mesh.add_convert,
        _cli_mesh.run_convert,
    ),
    Command(
        "render",
        "draw a skeleton (or skinned mesh) as a PNG filmstrip or a GIF",
        _cli_mesh.add_render,
        _cli_mesh.run_render,
    ),
    Command(
        "edit",
        "edit a BVH: reach targets, pinned bones, locked bones (displacement maps)",
        _cli_edit.add_edit,
        _cli_edit.run_edit,
    ),
    Command(
        "demo",
        "the main job: the built-in character's hand reaches mid-walk, feet planted",
        _cli_edit.add_demo,
        _cli_edit.run_demo_command,
    ),
)


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="jaxik", description="Differentiable JAX kinematics for character animation."
    )
    parser.add_argument("--version", action="version", version=f"jaxik {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in COMMANDS:
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.add_arguments(p)
        p.set_defaults(run=cmd.run)
    return parser


def _compilation_cache() -> None:
    """Keep compiled programs on disk, so a second `jaxik edit` or `demo` starts fast.

    The folder is `$XDG_CACHE_HOME/jaxik/jax` (default `~/.cache/jaxik/jax`), private to the
    user (JAX runs what it finds there). `JAX_COMPILATION_CACHE_DIR` chooses another;
    `JAXIK_COMPILATION_CACHE=off` turns it off.
    """
    if os.environ.get("JAXIK_COMPILATION_CACHE", "").lower() in ("off", "0", "no"):
        return
    import jax

    if jax.config.jax_compilation_cache_dir:
        return  # the user chose one
    from pathlib import Path

    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    folder = base / "jaxik" / "jax"
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError:
        return  # a read-only home: compile every time rather than fail
    jax.config.update("jax_compilation_cache_dir", str(folder))


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 not done, 2 error)."""
    _compilation_cache()
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help / --version (0) or a usage error argparse has printed (2)
        return e.code if isinstance(e.code, int) else 2
    try:
        return int(args.run(args))
    except BrokenPipeError:  # the reader went away (`jaxik fk f.bvh | head`): not our error
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 0
    except (CLIError, OSError, ValueError) as e:
        message = " ".join(str(e).split()) or type(e).__name__
        print(f"jaxik: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxik: interrupted", file=sys.stderr)
        return 130
