"""`jaxik edit` (reach, pin and lock on a BVH clip) and `jaxik demo` (the main job)."""

from __future__ import annotations

import argparse
import re
import sys

from ._common import CLIError, add_command, load

__all__ = ["add_parser"]


def add_parser(subparsers) -> None:
    """Add `edit` and `demo` to the `jaxik` subcommands."""
    add_command(
        subparsers,
        "edit",
        "edit a BVH: reach targets, pinned bones, locked bones (displacement maps)",
        _add_edit,
        _run_edit,
    )
    add_command(
        subparsers,
        "demo",
        "the main job: the built-in character's hand reaches mid-walk, feet planted",
        _add_demo,
        _run_demo,
    )


_REACH = re.compile(r"^(?P<bone>[^@]+)@(?P<a>-?\d+)(?::(?P<b>-?\d+))?=(?P<xyz>.+)$")
_PIN = re.compile(r"^(?P<bone>[^@]+)@(?P<a>-?\d+):(?P<b>-?\d+)$")


def _parse_reach(text: str) -> tuple[str, int | tuple[int, int], tuple[float, float, float]]:
    """`BONE@FRAME=x,y,z` -> (bone, frame, position); `BONE@A:B=x,y,z` -> (bone, (A, B), ...)."""
    m = _REACH.match(text.strip())
    if not m:
        raise CLIError(
            f"--reach {text!r}: expected BONE@FRAME=x,y,z or BONE@START:STOP=x,y,z, "
            "e.g. RightHand@120=10,150,30"
        )
    parts = m["xyz"].split(",")
    try:
        xyz = tuple(float(p) for p in parts)
    except ValueError:
        raise CLIError(
            f"--reach {text!r}: coordinates {m['xyz']!r} are not three numbers"
        ) from None
    if len(xyz) != 3 or not all(abs(v) < float("inf") for v in xyz):
        raise CLIError(f"--reach {text!r}: coordinates {m['xyz']!r} are not three finite numbers")
    frame = int(m["a"]) if m["b"] is None else (int(m["a"]), int(m["b"]))
    return m["bone"], frame, xyz


def _parse_pin(text: str) -> tuple[str, int, int]:
    """`BONE@START:STOP` -> (bone, start, stop), stop exclusive."""
    m = _PIN.match(text.strip())
    if not m:
        raise CLIError(f"--pin {text!r}: expected BONE@START:STOP, e.g. LeftFoot@30:60")
    return m["bone"], int(m["a"]), int(m["b"])


def _add_up(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--up",
        choices=("X", "Y", "Z", "x", "y", "z"),
        help="the up axis (default: decided from the motion, Y when unclear)",
    )


def _add_edit(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="the BVH file to edit")
    p.add_argument("-o", "--output", required=True, help="the edited BVH file to write")
    p.add_argument(
        "--reach",
        action="append",
        default=[],
        metavar="BONE@FRAME=x,y,z",
        help="put BONE at world position x,y,z at FRAME, or over frames START:STOP "
        "(stop exclusive) with BONE@START:STOP=x,y,z (repeatable)",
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
    p.add_argument(
        "--ease",
        type=float,
        metavar="SECONDS",
        help="blend each reach in and out over this long (default 0.5 s; at least 3 frames)",
    )
    p.add_argument(
        "--max-root-shift",
        type=float,
        metavar="LENGTH",
        help="farthest the root may move, file units (default 10%% of the standing height)",
    )
    p.add_argument(
        "--root",
        metavar="BONE",
        help="the moving root the root terms act on (default: the first bone from the top "
        "whose channels move; static bones above it never change)",
    )
    _add_up(p)
    p.add_argument("--tol", type=float, default=None, help="constraint tolerance (file units)")
    p.add_argument(
        "--keep-failed",
        action="store_true",
        help="write the output even when a constraint fails (default: write nothing)",
    )
    p.add_argument(
        "--plot", metavar="CURVES.png", help="also write joint-angle/displacement curves"
    )
    p.add_argument("--layer", metavar="LAYER.json", help="also write the displacement layer")


def _moves(skeleton, motion, up) -> bool:
    """Whether the clip moves at all (its root travels or any bone moves a tenth of a height)."""
    import jax
    import numpy as np

    from ..fk import fk

    pos = np.asarray(jax.jit(fk)(skeleton, motion.pose).positions)
    return bool(np.ptp(pos, axis=0).max() > 0.1 * up.height)


def _constraints(args, skeleton, motion, up, log):
    from ..editing import Lock, Pin, Reach, contact_bones, detect_contacts

    n = motion.num_frames
    ease = None
    if args.ease is not None:
        if not args.ease >= 0 or args.ease == float("inf"):
            raise CLIError(f"--ease {args.ease:g}: must be a non-negative number of seconds")
        ease = args.ease * motion.fps
    out = []
    for text in args.reach:
        bone, frame, xyz = _parse_reach(text)
        skeleton.index(bone)
        a, b = (frame, frame + 1) if isinstance(frame, int) else frame
        if isinstance(frame, int) and not 0 <= frame < n:
            raise CLIError(f"--reach {text!r}: frame {frame} is out of range 0..{n - 1}")
        if not (0 <= a < b <= n):
            raise CLIError(
                f"--reach {text!r}: frames {a}:{b} must satisfy 0 <= start < stop <= {n}"
            )
        out.append(Reach(bone, frame, xyz, ease=ease))
    for text in args.pin:
        bone, a, b = _parse_pin(text)
        skeleton.index(bone)
        if not (0 <= a < b <= n):
            raise CLIError(f"--pin {text!r}: frames {a}:{b} must satisfy 0 <= start < stop <= {n}")
        out.append(Pin(bone, (a, b)))
    for bone in args.lock:
        skeleton.index(bone)
        out.append(Lock(bone))
    if args.keep_contacts:
        try:
            feet = contact_bones(skeleton)
        except ValueError as e:
            raise CLIError(f"--keep-contacts: {e}") from None
        pins = detect_contacts(skeleton, motion, feet, up_axis=up)
        frames = sum(p.frames[1] - p.frames[0] for p in pins)
        log(
            f"--keep-contacts: {len(pins)} contacts of {', '.join(feet)} "
            f"({frames} bone-frames, up {up.describe()})"
        )
        if not pins and _moves(skeleton, motion, up):
            log(
                "warning: --keep-contacts found no ground contact in a clip that moves; "
                "check the up axis (--up) or pin the feet with --pin"
            )
        out.extend(pins)
    if not any(not isinstance(c, Lock) for c in out):
        raise CLIError("nothing to edit: give at least one --reach, --pin or --keep-contacts")
    return out


def _window(report, fps: float, n: int) -> tuple[int, int]:
    """Frames to plot: the edit windows plus a second on each side."""
    if not report.windows:
        return 0, n
    a = min(w[0] for w in report.windows)
    b = max(w[1] for w in report.windows)
    pad = int(round(fps))
    return max(0, a - pad), min(n, b + pad)


def _run_edit(args: argparse.Namespace) -> int:
    from .._cache import CompileNotice
    from ..editing import UnreachableError, edit
    from ..ground import estimate_up
    from ..io import save_bvh

    def log(text: str) -> None:
        print(text, file=sys.stderr)

    loaded = load(args.input)
    skeleton, motion = loaded.skeleton, loaded.motion
    if motion is None or motion.num_frames < 2:
        raise CLIError(f"{args.input} has no animation to edit (it needs at least 2 frames)")
    up = estimate_up(skeleton, motion, args.up)
    constraints = _constraints(args, skeleton, motion, up, log)
    try:
        with CompileNotice("the edit for this rig"):
            result = edit(
                skeleton,
                motion,
                constraints,
                root=args.root,
                tol=args.tol,
                up_axis=up,
                max_root_shift=args.max_root_shift,
            )
    except UnreachableError as e:
        for c in e.constraints:
            log(
                f"jaxik: {c.name}: unreachable: the target is {c.distance:.4g} from the root, "
                f"the chain reaches at most {c.limit:.4g} (bone lengths plus the allowed root "
                "shift)"
            )
        log(f"jaxik: nothing written: {len(e.constraints)} target(s) out of reach")
        return 1
    rep = result.report
    print(rep.table())
    print()
    print(rep.constraint_table())
    print()
    print(rep.summary())
    if not rep.converged and not args.keep_failed:
        names = ", ".join(c.name for c in rep.failed)
        log(f"jaxik: edit failed: {names} not within {rep.tol:.3g}; nothing written")
        log("(--keep-failed writes the best effort anyway)")
        return 1
    # a BVH input lends its own rows to the frames the edit leaves as they were
    kept = save_bvh(args.output, skeleton, result.motion, source=args.input if loaded.bvh else None)
    if args.layer:
        from ..io import save_layer

        save_layer(result.layer, args.layer)
    if args.plot:
        from .. import viz
        from ..viz import plot_edit_curves

        reach = next((c for c in constraints if hasattr(c, "frame")), None)
        bone = skeleton.index(reach.bone) if reach else skeleton.index(constraints[0].bone)
        # the two joints above the edited bone (a shoulder and an elbow), as many as there are
        chain = list(reversed([*skeleton.ancestors(bone)][:2])) or [bone]
        frame = reach.frames[0] if reach else 0
        viz.save_figure(
            plot_edit_curves(
                skeleton,
                motion,
                result.motion,
                result,
                chain,
                frame,
                window=_window(rep, motion.fps, motion.num_frames),
            ),
            args.plot,
        )
    final = rep.levels[-1].max_error if rep.levels else rep.initial_max_error
    print(
        f"wrote {args.output}: {len(rep.levels)} levels, max error {final:.3g}, "
        f"converged: {rep.converged}"
    )
    if loaded.bvh:
        print(f"MOTION rows kept as in {args.input}: {kept} of {motion.num_frames}")
    return 0 if rep.converged else 1


def _add_demo(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="jaxik-demo", help="output folder (default ./jaxik-demo)")
    p.add_argument("--input", metavar="FILE.bvh", help="edit this BVH instead of the built-in walk")
    p.add_argument("--frames", type=int, help="use only the first N frames of the input")
    p.add_argument("--no-gif", action="store_true", help="skip the animated GIF")
    _add_up(p)


def _run_demo(args: argparse.Namespace) -> int:
    from ..demo import run_demo

    if args.input is not None:
        from pathlib import Path

        if not Path(args.input).is_file():
            raise CLIError(f"no such file: {args.input}")
    summary = run_demo(
        args.out, args.input, frames=args.frames, gif=not args.no_gif, up_axis=args.up
    )
    return 0 if summary["converged"] else 1
