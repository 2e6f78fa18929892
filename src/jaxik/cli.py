"""The `jaxik` command line.

    jaxik info FILE.bvh              bone tree, frames, fps, channel orders, height
    jaxik fk FILE.bvh --frame N      world positions of every bone (a table, or --json)
    jaxik convert IN OUT             between .bvh, .ikf (+ .ikm) and .gltf/.glb
    jaxik render IN -o OUT.png|.gif  a filmstrip or animation of the skeleton (--mesh)
    jaxik edit IN.bvh -o OUT.bvh --reach RightHand@120=x,y,z [--pin LeftFoot@30:60]
                                     [--keep-contacts] [--lock Spine] [--plot curves.png]
    jaxik demo [--out DIR]           the main job on the built-in character

Adding a command: write `_add_<name>(parser)` to declare its arguments and `_run_<name>(args)
-> int` to run it, then list it in `COMMANDS`. A user error (bad file, bad option value) is
raised as `CLIError`, `OSError` or `ValueError` (`BVHError` is one): `main` prints it as one
line `jaxik: error: ...` on stderr and returns 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from . import _cli_edit, _cli_mesh

__all__ = ["main", "CLIError", "COMMANDS"]


class CLIError(Exception):
    """A user error, printed as one line `jaxik: error: <message>`."""


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


def _load(path: str, root_offset: str = "replace"):
    from .io import load_bvh

    try:
        return load_bvh(path, root_offset=root_offset)
    except FileNotFoundError:
        raise CLIError(f"no such file: {path}") from None
    except IsADirectoryError:
        raise CLIError(f"{path} is a folder, not a BVH file") from None
    except OSError as e:
        raise CLIError(f"cannot read {path}: {e.strerror or e}") from None


def _x64():
    """64-bit floats for the duration of a command, so printed numbers are exact to 1e-9."""
    import jax

    return jax.enable_x64(True)


# ---- info ------------------------------------------------------------------------------------


def _add_info(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="a .bvh file")


def _rotation_order(channels: Sequence[str]) -> str:
    return "".join(c[0].upper() for c in channels if c.endswith("rotation"))


def _run_info(args: argparse.Namespace) -> int:
    with _x64():
        skeleton, motion = _load(args.file)
    channels = skeleton.channels or ((),) * skeleton.num_bones
    joints = [i for i in range(skeleton.num_bones) if not skeleton.end_sites[i]]
    orders = Counter(_rotation_order(channels[i]) or "none" for i in joints)
    n_pos = sum(
        1 for i in joints[1:] if any(c.endswith("position") for c in channels[i])
    )  # non-root joints with position channels
    up = "XYZ"[skeleton.up_axis()]
    ends = skeleton.num_bones - len(joints)
    out = [
        f"file:            {args.file}",
        f"bones:           {skeleton.num_bones} ({len(joints)} joints, {ends} End Sites)",
        f"frames:          {motion.num_frames}",
        f"fps:             {motion.fps:.6g} (frame time {1.0 / motion.fps:.6g} s, "
        f"duration {motion.duration:.6g} s)",
        f"height:          {skeleton.height():.6g} (rest pose, along {up}, file units)",
        "rotation orders: "
        + ", ".join(f"{o} ({n} joint{'s' * (n != 1)})" for o, n in orders.most_common()),
        f"position channels on non-root joints: {n_pos}",
        "",
        "bone tree (channels):",
    ]
    depth = [0] * skeleton.num_bones
    for i, p in enumerate(skeleton.parents):
        depth[i] = 0 if p < 0 else depth[p] + 1
    # bones are stored depth first as in the file, so storage order is the tree order
    for i in range(skeleton.num_bones):
        tag = "(End Site)" if skeleton.end_sites[i] else " ".join(channels[i]) or "(no channels)"
        out.append(f"{'  ' * depth[i]}{skeleton.names[i]}  {tag}")
    print("\n".join(out))
    return 0


# ---- fk --------------------------------------------------------------------------------------


def _add_fk(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="a .bvh file")
    p.add_argument(
        "--frame", type=int, default=0, help="0-based frame (negative counts from the end)"
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument(
        "--root-offset",
        choices=("replace", "add"),
        default="replace",
        help="root position channels replace the root OFFSET (default) or add to it",
    )


def _run_fk(args: argparse.Namespace) -> int:
    import numpy as np

    from .fk import fk

    with _x64():
        skeleton, motion = _load(args.file, args.root_offset)
        n = motion.num_frames
        if n == 0:
            raise CLIError(f"{args.file} has no frames")
        if not -n <= args.frame < n:
            raise CLIError(
                f"frame {args.frame} is out of range: {args.file} has frames 0 to {n - 1}"
            )
        frame = args.frame % n
        positions = np.asarray(fk(skeleton, motion.frame(frame)).positions, dtype=np.float64)
    time = frame / motion.fps
    if args.json:
        doc = {
            "file": args.file,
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
    out = [
        f"frame {frame} of {n} (t = {time:.6g} s), world positions in file units",
        f"{'bone':<{width}} {'x':>12} {'y':>12} {'z':>12}",
    ]
    for name, (x, y, z) in zip(skeleton.names, positions, strict=True):
        out.append(f"{name:<{width}} {x:12.6f} {y:12.6f} {z:12.6f}")
    print("\n".join(out))
    return 0


# ---- the command table: add new commands here --------------------------------------------------

COMMANDS: tuple[Command, ...] = (
    Command(
        "info", "show a BVH file's skeleton, frames, fps, channel orders", _add_info, _run_info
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


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 not done, 2 error)."""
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
