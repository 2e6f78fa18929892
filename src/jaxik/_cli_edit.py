"""The `jaxik edit` and `jaxik demo` commands (wired into `jaxik.cli.COMMANDS`)."""

from __future__ import annotations

import argparse
import re

__all__ = ["add_edit", "run_edit", "add_demo", "run_demo_command", "parse_reach", "parse_pin"]

_REACH = re.compile(r"^(?P<bone>[^@]+)@(?P<frame>-?\d+)=(?P<xyz>.+)$")
_PIN = re.compile(r"^(?P<bone>[^@]+)@(?P<a>-?\d+):(?P<b>-?\d+)$")


def _error(message: str) -> Exception:
    from .cli import CLIError

    return CLIError(message)


def parse_reach(text: str) -> tuple[str, int, tuple[float, float, float]]:
    """`BONE@FRAME=x,y,z` -> (bone, frame, position)."""
    m = _REACH.match(text.strip())
    if not m:
        raise _error(f"--reach {text!r}: expected BONE@FRAME=x,y,z, e.g. RightHand@120=10,150,30")
    parts = m["xyz"].split(",")
    try:
        xyz = tuple(float(p) for p in parts)
    except ValueError:
        raise _error(f"--reach {text!r}: coordinates {m['xyz']!r} are not three numbers") from None
    if len(xyz) != 3 or not all(abs(v) < float("inf") for v in xyz):
        raise _error(f"--reach {text!r}: coordinates {m['xyz']!r} are not three finite numbers")
    return m["bone"], int(m["frame"]), xyz


def parse_pin(text: str) -> tuple[str, int, int]:
    """`BONE@START:STOP` -> (bone, start, stop), stop exclusive."""
    m = _PIN.match(text.strip())
    if not m:
        raise _error(f"--pin {text!r}: expected BONE@START:STOP, e.g. LeftFoot@30:60")
    return m["bone"], int(m["a"]), int(m["b"])


def add_edit(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="the BVH file to edit")
    p.add_argument("-o", "--output", required=True, help="the edited BVH file to write")
    p.add_argument(
        "--reach",
        action="append",
        default=[],
        metavar="BONE@FRAME=x,y,z",
        help="put BONE at world position x,y,z at FRAME (repeatable)",
    )
    p.add_argument(
        "--pin",
        action="append",
        default=[],
        metavar="BONE@START:STOP",
        help="hold BONE where it is over frames START..STOP-1 (repeatable)",
    )
    p.add_argument(
        "--keep-contacts",
        action="store_true",
        help="pin the feet on their detected ground contacts",
    )
    p.add_argument(
        "--lock",
        action="append",
        default=[],
        metavar="BONE",
        help="never change BONE's local rotation (repeatable)",
    )
    p.add_argument("--tol", type=float, default=None, help="constraint tolerance (file units)")
    p.add_argument(
        "--plot", metavar="CURVES.png", help="also write joint-angle/displacement curves"
    )
    p.add_argument("--layer", metavar="LAYER.json", help="also write the displacement layer")


def _constraints(args, skeleton, motion):
    from .editing import Lock, Pin, Reach, detect_contacts

    n = motion.num_frames
    out = []
    for text in args.reach:
        bone, frame, xyz = parse_reach(text)
        skeleton.index(bone)
        if not 0 <= frame < n:
            raise _error(f"--reach {text!r}: frame {frame} is out of range 0..{n - 1}")
        out.append(Reach(bone, frame, xyz))
    for text in args.pin:
        bone, a, b = parse_pin(text)
        skeleton.index(bone)
        if not (0 <= a < b <= n):
            raise _error(f"--pin {text!r}: frames {a}:{b} must satisfy 0 <= start < stop <= {n}")
        out.append(Pin(bone, (a, b)))
    for bone in args.lock:
        skeleton.index(bone)
        out.append(Lock(bone))
    if args.keep_contacts:
        from .demo import _foot_bones

        feet, _ = _foot_bones(skeleton)
        out.extend(detect_contacts(skeleton, motion, feet))
    if not any(not isinstance(c, Lock) for c in out):
        raise _error("nothing to edit: give at least one --reach, --pin or --keep-contacts")
    return out


def run_edit(args: argparse.Namespace) -> int:
    from .cli import _load
    from .editing import edit
    from .io import save_bvh

    skeleton, motion = _load(args.input)
    constraints = _constraints(args, skeleton, motion)
    result = edit(skeleton, motion, constraints, tol=args.tol)
    save_bvh(args.output, skeleton, result.motion)
    if args.layer:
        result.layer.save(args.layer)
    if args.plot:
        from . import viz
        from .demo import _curves_figure

        reach = next((c for c in constraints if hasattr(c, "frame")), None)
        bone = skeleton.index(reach.bone) if reach else skeleton.index(constraints[0].bone)
        chain = [
            b for b in (skeleton.parents[skeleton.parents[bone]], skeleton.parents[bone]) if b >= 0
        ]
        frame = reach.frame if reach else 0
        viz.save_figure(
            _curves_figure(skeleton, motion, result.motion, result, chain, frame), args.plot
        )
    rep = result.report
    final = rep.levels[-1].max_error if rep.levels else rep.initial_max_error
    print(rep.table())
    print(
        f"wrote {args.output}: {len(rep.levels)} levels, max error {final:.3g}, "
        f"converged: {rep.converged}"
    )
    return 0 if rep.converged else 1


def add_demo(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="jaxik-demo", help="output folder (default ./jaxik-demo)")
    p.add_argument("--input", metavar="FILE.bvh", help="edit this BVH instead of the built-in walk")
    p.add_argument("--frames", type=int, help="use only the first N frames of the input")
    p.add_argument("--no-gif", action="store_true", help="skip the animated GIF")


def run_demo_command(args: argparse.Namespace) -> int:
    from .demo import run_demo

    if args.input is not None:
        from pathlib import Path

        if not Path(args.input).is_file():
            raise _error(f"no such file: {args.input}")
    summary = run_demo(args.out, args.input, frames=args.frames, gif=not args.no_gif)
    return 0 if summary["converged"] else 1
