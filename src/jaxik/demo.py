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

__all__ = ["run_demo", "reach_target"]


class _Progress:
    """A one-line progress bar on stderr, shown only once a step has taken over a second."""

    def __init__(self, total: int, label: str, stream=None):
        self.total, self.label, self.stream = total, label, stream or sys.stderr
        self.start = time.perf_counter()
        self.done = 0
        self.shown = False

    def update(self, note: str = "") -> None:
        self.done += 1
        if not self.shown and time.perf_counter() - self.start < 1.0:
            return
        self.shown = True
        width = 24
        fill = int(width * self.done / max(self.total, 1))
        bar = "#" * fill + "-" * (width - fill)
        self.stream.write(f"\r{self.label} [{bar}] {self.done}/{self.total} {note:<40}")
        self.stream.flush()

    def close(self) -> None:
        if self.shown:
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


def _forward(skeleton, motion, positions: np.ndarray, up: int) -> np.ndarray:
    """Unit facing direction on the floor: the root's travel, or +Z for a motion in place."""
    travel = positions[-1, 0] - positions[0, 0]
    travel[up] = 0.0
    if np.linalg.norm(travel) < 0.05 * skeleton.height():
        travel = np.zeros(3)
        travel[2 if up == 1 else 1] = 1.0
    return travel / np.linalg.norm(travel)


def reach_target(skeleton, motion, hand: str, frame: int) -> np.ndarray:
    """A point a demanding reach away: ahead of and above where the hand is at `frame`."""
    import jax

    from .fk import fk

    pos = np.asarray(jax.jit(fk)(skeleton, motion.pose).positions)
    up = skeleton.up_axis()
    h = skeleton.height()
    fwd = _forward(skeleton, motion, pos, up)
    lift = np.zeros(3)
    lift[up] = 1.0
    return pos[frame, skeleton.index(hand)] + 0.18 * h * fwd + 0.22 * h * lift


def _foot_bones(skeleton) -> tuple[list[str], str]:
    from .solvers import guess_limbs

    limbs = guess_limbs(skeleton)
    feet = [limbs.left_leg[-1], limbs.right_leg[-1]]
    hand = limbs.right_arm[-1]
    names = [skeleton.names[skeleton.index(f)] for f in feet]
    # the toe bones keep the planted foot flat, not just the ankle in place
    for f in list(names):
        for c in skeleton.children(f):
            if not skeleton.end_sites[c]:
                names.append(skeleton.names[c])
    return names, skeleton.names[skeleton.index(hand)]


def _curves_figure(skeleton, before, after, edit_result, hand_chain, frame):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from . import quat

    n = before.num_frames
    t = np.arange(n)
    fig = Figure(figsize=(11, 7.5), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)
    colors = ["tab:blue", "tab:orange", "tab:green"]
    for b, style in zip(hand_chain, ["-", "--"], strict=False):
        qb = np.asarray(quat.to_euler(before.pose.rotations[:, b], "zyx", degrees=True))
        qa = np.asarray(quat.to_euler(after.pose.rotations[:, b], "zyx", degrees=True))
        for c in range(3):
            axes[0].plot(t, qb[:, c], style, color=colors[c], alpha=0.35, lw=1)
            axes[0].plot(
                t,
                qa[:, c],
                style,
                color=colors[c],
                lw=1.6,
                label=f"{skeleton.names[b]} {'ZYX'[c]}",
            )
    axes[0].set_ylabel("joint angle (deg)")
    axes[0].set_title("Joint angles before (faint) and after (solid) the edit")
    axes[0].legend(ncol=3, fontsize=7, loc="upper left")
    layer = edit_result.layer
    total = np.zeros((n, 3))
    for k, (root, rot) in enumerate(layer.displacement(t)):
        mag = np.linalg.norm(np.asarray(rot[:, hand_chain[0]]), axis=-1)
        axes[1].plot(
            t, np.rad2deg(2 * mag), lw=1.2, label=f"level {k} ({layer.levels[k].cells} cells)"
        )
        total += np.asarray(root)
    axes[1].set_ylabel(f"{skeleton.names[hand_chain[0]]}\nrotation displacement (deg)")
    axes[1].set_title("Displacement by level (each level fits what the coarser ones left)")
    axes[1].legend(fontsize=7, ncol=3)
    for c in range(3):
        axes[2].plot(t, total[:, c], color=colors[c], label="XYZ"[c])
    axes[2].set_ylabel("root displacement")
    axes[2].set_xlabel("frame")
    axes[2].legend(fontsize=7)
    for ax in axes:
        ax.axvline(frame, color="k", lw=0.8, ls=":")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def run_demo(
    out_dir: str | os.PathLike = "jaxik-demo",
    input_path: str | os.PathLike | None = None,
    *,
    frames: int | None = None,
    gif: bool = True,
    log: Callable[[str], None] = print,
) -> dict:
    """Run the main job and write its files; returns a summary dict.

    **Arguments:**
    - `out_dir`: output folder (created).
    - `input_path`: a BVH file to edit instead of the built-in walk.
    - `frames`: use only the first this many frames of the input.
    - `gif`: also write the animated GIF (the slowest step).
    """
    import jax

    from . import viz
    from .character import default_character
    from .editing import Reach, detect_contacts, edit
    from .fk import fk
    from .io import load_bvh, save_bvh
    from .pose import Motion

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    log(f"jaxik demo -> {out}/")
    with _step("load", log) as s:
        if input_path is None:
            skeleton, motion = default_character(150, 30.0)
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

    feet, hand = _foot_bones(skeleton)
    frame = motion.num_frames // 2
    target = reach_target(skeleton, motion, hand, frame)
    with _step("detect foot contacts", log) as s:
        pins = detect_contacts(skeleton, motion, feet)
        # a planted foot under the reach would fight it less than one left free: keep all
    timings["contacts"] = s.seconds
    constraints = [Reach(hand, frame, tuple(target)), *pins]

    bar = _Progress(8, "  editing")
    with _step("edit (IK + B-spline levels)", log) as s:
        result = edit(
            skeleton,
            motion,
            constraints,
            progress=lambda r: bar.update(f"level {r.level}: max error {r.max_error:.2e}"),
        )
        bar.close()
    timings["edit"] = s.seconds
    edited = result.motion

    with _step("write edited.bvh and layer.json", log) as s:
        save_bvh(out / "edited.bvh", skeleton, Motion(edited.pose, motion.fps))
        result.layer.save(out / "layer.json")
    timings["save"] = s.seconds

    pos_before = np.asarray(jax.jit(fk)(skeleton, motion.pose).positions)
    pos_after = np.asarray(jax.jit(fk)(skeleton, edited.pose).positions)
    hi = skeleton.index(hand)
    chain = [skeleton.parents[skeleton.parents[hi]], skeleton.parents[hi]]

    with _step("curves.png", log) as s:
        fig = _curves_figure(skeleton, motion, edited, result, chain, frame)
        viz.save_figure(fig, out / "curves.png")
    timings["curves"] = s.seconds
    show = sorted({0, max(frame - 15, 0), frame, min(frame + 15, motion.num_frames - 1)})
    with _step("filmstrip.png", log) as s:
        viz.render_frames(
            skeleton, [motion, edited], show, out / "filmstrip.png", labels=["original", "edited"]
        )
    timings["filmstrip"] = s.seconds
    if gif:
        with _step("before_after.gif", log) as s:
            viz.save_gif(
                skeleton,
                [motion, edited],
                out / "before_after.gif",
                labels=["original", "edited"],
                max_frames=60,
            )
        timings["gif"] = s.seconds

    rep = result.report
    pin_err = []
    for p in pins:
        b = skeleton.index(p.bone)
        a, e = p.frames
        pin_err.append(np.linalg.norm(pos_after[a:e, b] - pos_before[a:e, b], axis=-1).max())
    reach_err = float(np.linalg.norm(pos_after[frame, hi] - target))
    untouched = [
        f for f in range(motion.num_frames) if np.abs(pos_after[f] - pos_before[f]).max() == 0.0
    ]
    summary = {
        "source": source,
        "frames": motion.num_frames,
        "bones": skeleton.num_bones,
        "reach": {"bone": hand, "frame": frame, "target": target.tolist(), "error": reach_err},
        "pins": len(pins),
        "max_pin_error": float(max(pin_err)) if pin_err else 0.0,
        "levels": len(rep.levels),
        "converged": rep.converged,
        "tol": rep.tol,
        "edit_seconds": rep.seconds,
        "untouched_frames": len(untouched),
        "seconds": time.perf_counter() - t_all,
        "timings": timings,
        "files": sorted(p.name for p in out.iterdir() if not p.name.startswith(".")),
    }
    report = [
        "# jaxik demo report",
        "",
        f"Source: {source}; {motion.num_frames} frames at {motion.fps:g} fps, "
        f"{skeleton.num_bones} bones.",
        "",
        f"Edit: {hand} reaches {np.round(target, 3).tolist()} at frame {frame}; "
        f"{len(pins)} foot pins from detected contacts ({', '.join(feet)}).",
        "",
        "## Constraint error per level",
        "",
        rep.table(),
        "",
        f"Tolerance {rep.tol:.3g} (skeleton units); converged: {rep.converged}.",
        f"Reach error {reach_err:.3g}; worst pinned-bone drift {summary['max_pin_error']:.3g}.",
        f"Frames the edit leaves exactly unchanged: {len(untouched)} of {motion.num_frames}.",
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
    from .io._binary import atomic_write

    atomic_write(out / "report.md", "\n".join(report).encode())
    summary["files"] = sorted(set(summary["files"]) | {"report.md"})
    log("")
    log(f"  {'constraint':<22} {'error':>10}")
    log(f"  {hand + ' reach @' + str(frame):<22} {reach_err:10.2e}")
    log(f"  {'feet (' + str(len(pins)) + ' pins)':<22} {summary['max_pin_error']:10.2e}")
    log(f"  levels used: {len(rep.levels)}, converged: {rep.converged}, tol {rep.tol:.2e}")
    log(f"  wrote {', '.join(summary['files'])} in {summary['seconds']:.1f} s")
    return summary
