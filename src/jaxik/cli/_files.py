"""`jaxik convert` and `jaxik render`.

    jaxik convert IN OUT [--animation NAME] [--fps F] [--mesh]
        between .bvh, .ikf (+ .ikm beside it) and .gltf/.glb, chosen by suffix
    jaxik render IN -o OUT.png|.gif [--frames a:b] [--mesh] [--animation NAME] [--dqs]
                 [--up X|Y|Z] [--max-frames N]
        a filmstrip (PNG) or an animation (GIF) of the skeleton, with --mesh the skinned mesh;
        the up axis comes from the motion unless --up is given. When the clip has more frames
        than are drawn, and for every GIF, one line on stderr says what is drawn and how fast
        the GIF plays.

Both read only the suffixes they can write (.bvh, .ikf, .gltf, .glb).
"""

from __future__ import annotations

import argparse
import sys

from ._common import CLIError, add_command, load, x64

__all__ = ["add_parser"]


def add_parser(subparsers) -> None:
    """Add `convert` and `render` to the `jaxik` subcommands."""
    add_command(
        subparsers,
        "convert",
        "convert between .bvh, .ikf (+ .ikm) and .gltf/.glb",
        _add_convert,
        _run_convert,
    )
    add_command(
        subparsers,
        "render",
        "draw a skeleton (or skinned mesh) as a PNG filmstrip or a GIF",
        _add_render,
        _run_render,
    )


def _parse_frames(text: str | None):
    """`a:b`, `a:b:step`, `a:` or `:b` -> a slice (b exclusive); `n` -> frame n; None -> None."""
    if text is None:
        return None
    parts = text.split(":")
    try:
        nums = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise CLIError(f"--frames {text!r}: expected a:b, a:b:step or a frame number") from None
    if len(nums) == 1:
        if nums[0] is None:
            raise CLIError(f"--frames {text!r}: expected a:b, a:b:step or a frame number")
        return nums[0]
    if len(nums) > 3:
        raise CLIError(f"--frames {text!r}: expected a:b, a:b:step or a frame number")
    if len(nums) == 3 and nums[2] is not None and nums[2] <= 0:
        raise CLIError(f"--frames {text!r}: the step must be positive")
    return slice(*nums)


# ---- convert ---------------------------------------------------------------------------------


def _add_convert(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="a .bvh, .ikf, .gltf or .glb file")
    p.add_argument("output", help="the file to write: .bvh, .ikf (+ .ikm), .gltf or .glb")
    p.add_argument("--animation", help="which animation to write to .bvh/.ikf (default: first)")
    p.add_argument("--fps", type=float, help="frame rate for glTF animations (default: from keys)")
    p.add_argument(
        "--mesh", action="store_true", help="add a capsule body when the input has no mesh"
    )


def _run_convert(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..io import save_character
    from ..io.meshfile import CHARACTER_SUFFIXES

    out = Path(args.output)
    if out.suffix.lower() not in CHARACTER_SUFFIXES:
        raise CLIError(f"cannot write {args.output}: use one of {', '.join(CHARACTER_SUFFIXES)}")
    if args.fps is not None and not args.fps > 0:
        raise CLIError(f"--fps {args.fps}: must be positive")
    with x64():
        loaded = load(
            args.input, animation=args.animation, fps=args.fps, other_suffixes_as_bvh=False
        )
        char, m = loaded.character, loaded.motion
        if args.mesh:
            char = char.with_body()
        kept = None
        if loaded.bvh and m is not None and out.suffix.lower() == ".bvh":
            from ..io import save_bvh

            # BVH to BVH: every row as the input has it (the frames are the input's)
            kept = save_bvh(out, char.skeleton, m, source=args.input)
            written = [out]
        else:
            written = save_character(out, char, animation=args.animation)
    frames = f"{m.num_frames} frames at {m.fps:g} fps" if m is not None else "rest pose"
    extra = f", {len(char.meshes)} mesh{'es' * (len(char.meshes) != 1)}" if char.meshes else ""
    print(
        f"wrote {', '.join(map(str, written))} ({char.skeleton.num_bones} bones, {frames}{extra})"
    )
    if kept is not None:
        print(f"MOTION rows kept as in {args.input}: {kept} of {m.num_frames}")
    return 0


# ---- render ----------------------------------------------------------------------------------


def _add_render(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="a .bvh, .ikf, .gltf or .glb file")
    p.add_argument("-o", "--output", required=True, help="OUT.png (filmstrip) or OUT.gif")
    p.add_argument(
        "--frames", help="frames a:b (b exclusive), a:b:step or one frame n (default: all)"
    )
    p.add_argument(
        "--mesh", action="store_true", help="draw the skinned mesh (a capsule body if none)"
    )
    p.add_argument("--animation", help="which animation (default: the first)")
    p.add_argument("--dqs", action="store_true", help="dual-quaternion skinning for --mesh")
    p.add_argument(
        "--up",
        type=str.upper,
        choices=("X", "Y", "Z"),
        help="the up axis (default: decided from the motion)",
    )
    p.add_argument(
        "--max-frames",
        type=int,
        metavar="N",
        help="most frames drawn, evenly spaced: PNG panels (default 6), GIF frames (default 120)",
    )


def _ordinal(n: int) -> str:
    tail = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{tail}"


def _drawing_note(idx: list[int], selected: int, total: int, gif_fps: float | None, clip_fps):
    """The stderr line saying which frames are drawn and how fast a GIF plays, or None."""
    import numpy as np

    parts = []
    if len(idx) < selected:
        of = f"{selected} frames" if selected == total else f"{selected} selected frames"
        text = f"drawing {len(idx)} of {of}"
        if len(idx) > 1:
            gaps = set(np.diff(idx).tolist())
            step = round((idx[-1] - idx[0]) / (len(idx) - 1))
            text += f" ({'every' if len(gaps) == 1 else 'about every'} {_ordinal(step)})"
        parts.append(text)
    if gif_fps is not None:
        if len(idx) == 1 or clip_fps is None:  # one frame (of the clip, or the rest pose)
            parts.append("the GIF is a single frame")
        else:
            text = f"the GIF plays at {gif_fps:.3g} fps (clip {clip_fps:.3g} fps)"
            real_time = clip_fps * (len(idx) - 1) / max(abs(idx[-1] - idx[0]), 1)
            if gif_fps < 0.9 * real_time:
                text += ", slower than real time: a GIF frame lasts at least 1/50 s"
            parts.append(text)
    return f"render: {'; '.join(parts)}" if parts else None


def _run_render(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..viz import gif_frame_rate, render, select_frames

    suffix = Path(args.output).suffix.lower()
    if suffix not in (".png", ".gif"):
        raise CLIError(f"cannot write {args.output}: render writes .png or .gif")
    if args.max_frames is not None and args.max_frames < 1:
        raise CLIError(f"--max-frames {args.max_frames}: must be at least 1")
    frames = _parse_frames(args.frames)
    loaded = load(args.input, animation=args.animation, other_suffixes_as_bvh=False)
    char, motion = loaded.character, loaded.motion
    most = args.max_frames or (120 if suffix == ".gif" else 6)
    total = motion.num_frames if motion is not None else 1
    selected = len(select_frames(frames, total))
    idx = select_frames(frames, total, most)
    path = render(
        char,
        args.output,
        animation=args.animation,
        frames=frames,
        mesh=args.mesh,
        method="dqs" if args.dqs else "lbs",
        max_panels=most,
        max_frames=most,
        up_axis=args.up,
    )
    clip_fps = motion.fps if motion is not None else None
    gif_fps = gif_frame_rate(idx, clip_fps or 30.0) if suffix == ".gif" else None
    note = _drawing_note(idx, selected, total, gif_fps, clip_fps)
    if note:
        print(note, file=sys.stderr)
    print(f"wrote {path}")
    return 0
