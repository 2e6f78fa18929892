"""`jaxik demo`: the main job on the built-in character (or any BVH).

The right hand reaches a point mid-clip while the feet stay planted on their detected
contacts; the edit is a hierarchical displacement map. Written to the output folder:
`edited.bvh`, `layer.json`, `curves.png` (joint angles and displacement before/after, the
paper's Fig. 11-12), `filmstrip.png`, `before_after.gif` and `report.md`.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ._moved import moved

__all__ = ["run_demo", "reach_target"]


class _Progress:
    """Progress on stderr, shown only once a step has taken over a second.

    On a terminal it is one bar redrawn in place; anywhere else (a log file, CI) a plain line
    per update, since carriage returns there pile up as one unreadable line.
    """

    def __init__(self, total: int, label: str, stream=None):
        self.total, self.label, self.stream = total, label, stream or sys.stderr
        self.start = time.perf_counter()
        self.done = 0
        self.shown = False
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty())

    def update(self, note: str = "") -> None:
        self.done += 1
        if not self.shown and time.perf_counter() - self.start < 1.0:
            return
        self.shown = True
        if not self.tty:
            self.stream.write(f"{self.label} {self.done}/{self.total} {note}\n")
            self.stream.flush()
            return
        width = 24
        fill = int(width * min(self.done, self.total) / max(self.total, 1))
        bar = "#" * fill + "-" * (width - fill)
        self.stream.write(f"\r{self.label} [{bar}] {self.done}/{self.total} {note:<40}")
        self.stream.flush()

    def close(self) -> None:
        if self.shown and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _step(label: str, log: Callable[[str], None]):
    """Context manager timing one demo step and printing it if it took over a second."""

    class _Timer:
        def __enter__(self):
            self.t = time.perf_counter()
            return self

        def __exit__(self, *exc):
            self.seconds = time.perf_counter() - self.t
            if exc[0] is None:
                log(f"  {label:<34} {self.seconds:6.2f} s")

    return _Timer()


def _forward(positions: np.ndarray, up: int, height: float) -> np.ndarray:
    """Unit facing direction on the floor: the root's travel, or +Z for a motion in place."""
    travel = positions[-1, 0] - positions[0, 0]
    travel[up] = 0.0
    if np.linalg.norm(travel) < 0.05 * height:
        travel = np.zeros(3)
        travel[2 if up == 1 else 1] = 1.0
    return travel / np.linalg.norm(travel)


def reach_target(skeleton, motion, hand: str, frame: int, up_axis=None) -> np.ndarray:
    """A reach the arm can make: 18 % of the height ahead of the hand and 22 % above it,
    brought within 90 % of the arm's length from the shoulder when that is farther.

    Ahead is the character's facing (its travel, or +Z for a motion in place); measured from
    the hand at `frame`, so it is a gesture from wherever the hand is, and never out of the
    arm's reach whatever the pose.
    """
    import jax

    from .fk import fk
    from .ground import estimate_up

    pos = np.asarray(jax.jit(fk)(skeleton, motion.pose).positions)
    up = estimate_up(skeleton, motion, up_axis)
    fwd = _forward(pos, up.axis, up.height)
    lift = np.zeros(3)
    lift[up.axis] = 1.0
    h = skeleton.index(hand)
    elbow = skeleton.parents[h]
    shoulder = skeleton.parents[elbow]
    p = pos[frame]
    arm = np.linalg.norm(p[h] - p[elbow]) + np.linalg.norm(p[elbow] - p[shoulder])
    target = p[h] + 0.18 * up.height * fwd + 0.22 * up.height * lift
    away = target - p[shoulder]
    if np.linalg.norm(away) > 0.9 * arm:
        target = p[shoulder] + 0.9 * arm * away / np.linalg.norm(away)
    return target


def _filmstrip_frames(frame: int, ease: float, fps: float, n: int) -> list[int]:
    """Before the blend, rising, the reach, returning, after: the reach read as one gesture."""
    picks = [frame - ease - 0.5 * fps, frame - ease / 2, frame, frame + ease / 2]
    picks.append(frame + ease + 0.5 * fps)
    return sorted({int(round(min(max(f, 0), n - 1))) for f in picks})


def run_demo(
    out_dir: str | os.PathLike = "jaxik-demo",
    input_path: str | os.PathLike | None = None,
    *,
    frames: int | None = None,
    gif: bool = True,
    up_axis: str | int | None = None,
    log: Callable[[str], None] = print,
) -> dict:
    """Run the main job and write its files; returns a summary dict.

    **Arguments:**
    - `out_dir`: output folder (created).
    - `input_path`: a BVH file to edit instead of the built-in walk.
    - `frames`: use only the first this many frames of the input.
    - `gif`: also write the animated GIF (the slowest step).
    - `up_axis`: override the up axis (default: decided from the motion).
    """
    import jax

    from . import viz
    from ._atomic import atomic_write
    from ._cache import CompileNotice
    from .editing import Reach, contact_bones, detect_contacts, edit
    from .examples import default_character
    from .fk import fk
    from .ground import estimate_up
    from .io import load_bvh, save_bvh, save_layer
    from .pose import Motion
    from .solvers import guess_limbs

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    log(f"jaxik demo -> {out}/")
    with _step("load", log) as s:
        if input_path is None:
            walker = default_character(150, 30.0)
            skeleton, motion = walker.skeleton, walker.motion
            source = "built-in character, procedural walk"
        else:
            skeleton, motion = load_bvh(input_path)
            source = str(input_path)
        if frames is not None:
            motion = motion[: int(frames)]
        if motion.num_frames < 10:
            raise ValueError(
                f"{source}: the demo needs at least 10 frames, got {motion.num_frames}"
            )
    timings["load"] = s.seconds

    up = estimate_up(skeleton, motion, up_axis)
    log(f"  up axis {up.describe()}, standing height {up.height:.4g}")
    feet = contact_bones(skeleton)
    arms = guess_limbs(skeleton)
    arm = arms.right_arm or arms.left_arm
    if arm is None:
        raise ValueError(f"{source}: the demo needs an arm to reach with; none was recognised")
    hand = skeleton.names[skeleton.index(arm[-1])]
    frame = motion.num_frames // 2
    target = reach_target(skeleton, motion, hand, frame, up)
    with _step("detect foot contacts", log) as s:
        pins = detect_contacts(skeleton, motion, feet, up_axis=up)
    timings["contacts"] = s.seconds
    log(f"  {len(pins)} foot contacts ({', '.join(feet)})")
    ease = 0.5 * motion.fps
    constraints = [Reach(hand, frame, tuple(target), ease=ease), *pins]

    bar = _Progress(8, "  editing")

    def level_done(r) -> None:
        notice.done()  # the first level has compiled: the bar takes the line
        bar.update(f"level {r.level}: max error {r.max_error:.2e}")

    with _step("edit (IK + B-spline levels)", log) as s:
        with CompileNotice("the edit for this rig", bar.stream) as notice:
            result = edit(skeleton, motion, constraints, up_axis=up, progress=level_done)
        bar.close()
    timings["edit"] = s.seconds
    edited = result.motion

    with _step("write edited.bvh and layer.json", log) as s:
        save_bvh(out / "edited.bvh", skeleton, Motion(edited.pose, motion.fps))
        save_layer(result.layer, out / "layer.json")
    timings["save"] = s.seconds

    pos_before = np.asarray(jax.jit(fk)(skeleton, motion.pose).positions)
    pos_after = np.asarray(jax.jit(fk)(skeleton, edited.pose).positions)
    hi = skeleton.index(hand)
    chain = [skeleton.parents[skeleton.parents[hi]], skeleton.parents[hi]]
    n = motion.num_frames
    window = (frame - ease - motion.fps, frame + ease + motion.fps + 1)
    marker = viz.Marker(
        tuple(target), frames=(int(frame - ease), int(frame + ease) + 1), label="target"
    )

    with _step("curves.png", log) as s:
        fig = viz.plot_edit_curves(skeleton, motion, edited, result, chain, frame, window=window)
        viz.save_figure(fig, out / "curves.png")
    timings["curves"] = s.seconds
    show = _filmstrip_frames(frame, ease, motion.fps, n)
    with _step("filmstrip.png", log) as s:
        viz.render_frames(
            skeleton,
            [motion, edited],
            show,
            out / "filmstrip.png",
            labels=["original", "edited"],
            up_axis=up.axis,
            markers=[marker],
        )
    timings["filmstrip"] = s.seconds
    if gif:
        with _step("before_after.gif", log) as s:
            viz.save_gif(
                skeleton,
                [motion, edited],
                out / "before_after.gif",
                labels=["original", "edited"],
                up_axis=up.axis,
                max_frames=90,
                markers=[marker],
            )
        timings["gif"] = s.seconds

    rep = result.report
    reach_err = float(np.linalg.norm(pos_after[frame, hi] - target))
    pin_err = [c.max_error for c in rep.constraints if c.name.startswith("Pin")]
    # bones other than the reaching arm, away from the reach: the body is untouched there
    arm = set(skeleton.subtree(chain[0]))
    others = [b for b in range(skeleton.num_bones) if b not in arm]
    far = np.abs(np.arange(n) - frame) > motion.fps
    body_far = float(np.abs(pos_after[far][:, others] - pos_before[far][:, others]).max(initial=0))
    summary = {
        "source": source,
        "frames": n,
        "bones": skeleton.num_bones,
        "up": rep.up,
        "height": rep.height,
        "reach": {"bone": hand, "frame": frame, "target": target.tolist(), "error": reach_err},
        "pins": len(pins),
        "max_pin_error": float(max(pin_err, default=0.0)),
        "levels": len(rep.levels),
        "converged": rep.converged,
        "tol": rep.tol,
        "edit_seconds": rep.seconds,
        "untouched_frames": rep.unchanged_frames,
        "frames_over_1s_away": int(far.sum()),
        "body_change_over_1s_away": body_far,
        "root_accel": rep.root_accel,
        "root_accel_original": rep.root_accel_original,
        "seconds": time.perf_counter() - t_all,
        "timings": timings,
        "files": sorted(p.name for p in out.iterdir() if not p.name.startswith(".")),
    }
    report = [
        "# jaxik demo report",
        "",
        f"Source: {source}; {n} frames at {motion.fps:g} fps, {skeleton.num_bones} bones; "
        f"up axis {rep.up}, standing height {rep.height:.4g}.",
        "",
        f"Edit: {hand} reaches {np.round(target, 3).tolist()} at frame {frame}, blending in "
        f"and out over {ease / motion.fps:g} s; {len(pins)} foot pins from detected contacts "
        f"({', '.join(feet)}).",
        "",
        "## Constraints",
        "",
        rep.constraint_table(),
        "",
        f"Tolerance {rep.tol:.3g} (skeleton units); converged: {rep.converged}.",
        "",
        "## Locality and smoothness",
        "",
        f"Frames the edit leaves exactly unchanged: {rep.unchanged_frames} of {n} "
        f"(it may differ from zero only on frames "
        f"{', '.join(f'{a}:{b}' for a, b in rep.windows)}).",
        f"Frames more than 1 s from the reach: {int(far.sum())}; largest change of any bone "
        f"there: {body_far:.3g}.",
        f"Root: largest shift {rep.root_shift:.3g} (cap {rep.max_root_shift:.3g}); largest "
        f"per-frame acceleration in the edit window {rep.root_accel:.3g} against the "
        f"original's {rep.root_accel_original:.3g} there.",
        "",
        "## Constraint error per level",
        "",
        rep.table(),
        "",
        "## Timings (seconds, first run includes JIT compilation)",
        "",
        "| step | s |",
        "|---|---:|",
        *[f"| {k} | {v:.2f} |" for k, v in timings.items()],
        "",
        "Files: " + ", ".join(f"`{f}`" for f in summary["files"] + ["report.md"]),
        "",
    ]
    atomic_write(out / "report.md", "\n".join(report).encode())
    summary["files"] = sorted(set(summary["files"]) | {"report.md"})
    log("")
    log(f"  {'constraint':<26} {'error':>10}  holds")
    for c in rep.constraints[:1] + tuple(c for c in rep.constraints[1:] if not c.holds):
        log(f"  {c.name:<26} {c.max_error:10.2e}  {'yes' if c.holds else 'NO'}")
    log(f"  {'feet (' + str(len(pins)) + ' pins)':<26} {summary['max_pin_error']:10.2e}")
    log(
        f"  unchanged frames: {rep.unchanged_frames} of {n}; root acceleration "
        f"{rep.root_accel:.3g} (original {rep.root_accel_original:.3g})"
    )
    log(f"  levels used: {len(rep.levels)}, converged: {rep.converged}, tol {rep.tol:.2e}")
    log(f"  wrote {', '.join(summary['files'])} in {summary['seconds']:.1f} s")
    return summary


# Pictures live in jaxik.viz.
__getattr__ = moved(__name__, {"plot_edit_curves": "jaxik.viz"})
