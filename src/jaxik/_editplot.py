"""Curves of an edit (the paper's Figs. 11-12): joint angles before and after, each level's
displacement, the root's; shown through `jaxik.viz.plot_edit_curves`."""

from __future__ import annotations

import numpy as np

from . import quat

__all__ = ["plot_edit_curves"]


def plot_edit_curves(skeleton, before, after, edit_result, bones, frame, window=None):
    """The paper's Figs. 11-12 for an edit: joint angles of `bones` before and after, each
    level's rotation displacement of the first bone, and the root displacement.

    **Arguments:** `skeleton`; the `before` and `after` motions; the `Edit`; `bones` (indices,
    e.g. the shoulder and elbow of the reaching arm); `frame`, marked by a dotted line;
    `window`, optional `(start, stop)` frames to show (default: the whole clip). The edit's
    windows are shaded. **Returns:** a matplotlib `Figure`.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = before.num_frames
    a, b = (0, n) if window is None else (max(0, int(window[0])), min(n, int(window[1])))
    t = np.arange(a, b)
    fig = Figure(figsize=(11, 7.5), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)
    colors = ["tab:blue", "tab:orange", "tab:green"]
    for bone, style in zip(bones, ["-", "--"], strict=False):
        # unwrapped over time, so an angle passing 180 degrees is not drawn as a jump
        qb = np.rad2deg(
            np.unwrap(np.asarray(quat.to_euler(before.pose.rotations[a:b, bone], "zyx")), axis=0)
        )
        qa = np.rad2deg(
            np.unwrap(np.asarray(quat.to_euler(after.pose.rotations[a:b, bone], "zyx")), axis=0)
        )
        for c in range(3):
            axes[0].plot(t, qb[:, c], style, color=colors[c], alpha=0.35, lw=1)
            axes[0].plot(
                t,
                qa[:, c],
                style,
                color=colors[c],
                lw=1.6,
                label=f"{skeleton.names[bone]} {'ZYX'[c]}",
            )
    axes[0].set_ylabel("joint angle (deg)")
    axes[0].set_title("Joint angles before (faint) and after (solid) the edit")
    axes[0].legend(ncol=3, fontsize=7, loc="upper left")
    layer = edit_result.layer
    total = np.zeros((len(t), 3))
    for k, (root, rot) in enumerate(layer.displacement(t)):
        mag = np.linalg.norm(np.asarray(rot[:, bones[0]]), axis=-1)
        axes[1].plot(
            t, np.rad2deg(2 * mag), lw=1.2, label=f"level {k} ({layer.levels[k].cells} cells)"
        )
        total += np.asarray(root)
    axes[1].set_ylabel(f"{skeleton.names[bones[0]]}\nrotation displacement (deg)")
    axes[1].set_title("Displacement by level (each level fits what the coarser ones left)")
    axes[1].legend(fontsize=7, ncol=3)
    for c in range(3):
        axes[2].plot(t, total[:, c], color=colors[c], label="XYZ"[c])
    axes[2].set_ylabel("root displacement")
    axes[2].set_xlabel("frame")
    axes[2].legend(fontsize=7)
    for ax in axes:
        for w0, w1 in edit_result.report.windows:
            ax.axvspan(w0, w1 - 1, color="0.85", alpha=0.5, lw=0, zorder=0)
        ax.axvline(frame, color="k", lw=0.8, ls=":")
        ax.grid(alpha=0.3)
        ax.set_xlim(a, max(b - 1, a + 1))
    axes[2].text(
        0.01,
        0.04,
        "shaded: where the edit may differ from zero; elsewhere it is exactly zero",
        transform=axes[2].transAxes,
        fontsize=7,
        color="0.3",
    )
    fig.tight_layout()
    return fig
