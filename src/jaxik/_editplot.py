"""Curves of an edit (the paper's Figs. 11-12): joint angles before and after, each level's
displacement, the root's; shown through `jaxik.viz.plot_edit_curves`."""

from __future__ import annotations

import numpy as np

from . import quat

__all__ = ["plot_edit_curves", "continuous_euler"]


def _follow(e: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Each frame's Euler triple (of its two, and its full turns) nearest the frame before,
    beginning next to `start`."""
    out = np.empty_like(e)
    prev, turn = start, 2.0 * np.pi
    for k in range(len(e)):
        best = None
        for cand in (e[k], e[k] + np.array([np.pi, np.pi - 2.0 * e[k, 1], np.pi])):
            cand = cand + turn * np.round((prev - cand) / turn)
            dist = np.abs(cand - prev).sum()
            if best is None or dist < best[0]:
                best = (dist, cand)
        out[k] = prev = best[1]
    return out


def continuous_euler(angles, anchor=None, same=None) -> np.ndarray:
    """Euler angles `(frames, 3)` (radians, Tait-Bryan) made continuous over time.

    Every rotation has two Euler triples, `(a, b, c)` and `(a + pi, pi - b, c + pi)`, and each
    angle is defined up to full turns. A conversion frame by frame picks the triple with the
    middle angle in [-90, 90] degrees and angles in (-180, 180], so a joint passing near those
    bounds is drawn with jumps of 180 or 360 degrees that it never made. Here each frame takes
    the triple, and the full turns, nearest the previous frame's.

    With `anchor` (the drawn angles of another motion, e.g. the original) and `same` (a bool
    per frame: the rotation equals the anchor's), those frames take the anchor's triple, and
    each stretch between them follows continuously from both ends, switching once where the
    two meet most closely: an edit's curves then lie on the original's outside the edit, and
    where the edited path crosses the Euler singularity (so that no continuous choice can
    come back to the original's triple) the one jump is where it costs least.
    """
    e = np.asarray(angles, np.float64)
    if len(e) == 0:
        return e.copy()
    if anchor is None:
        return _follow(e, e[0])
    anchor = np.asarray(anchor, np.float64)
    same = np.asarray(same, bool)
    out = np.where(same[:, None], anchor, e)
    k, n = 0, len(e)
    while k < n:
        if same[k]:
            k += 1
            continue
        j = k
        while j < n and not same[j]:
            j += 1
        seg = e[k:j]
        fwd = _follow(seg, out[k - 1] if k else seg[0])
        if j == n:
            out[k:j] = fwd
        else:
            back = _follow(seg[::-1], out[j])[::-1]
            if k == 0:
                out[k:j] = back
            else:
                # out[k:k+s] from the left, the rest from the right; the jump at the switch
                left = np.concatenate([out[k - 1][None], fwd])
                right = np.concatenate([back, out[j][None]])
                s = int(np.argmin(np.abs(left - right).sum(-1)))
                out[k : k + s] = fwd[:s]
                out[k + s : j] = back[s:]
        k = j
    return out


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
        rb, ra = before.pose.rotations[a:b, bone], after.pose.rotations[a:b, bone]
        eb = continuous_euler(quat.to_euler(rb, "zyx"))
        same = np.abs(np.sum(np.asarray(rb) * np.asarray(ra), axis=-1)) > 1.0 - 1e-9
        ea = continuous_euler(quat.to_euler(ra, "zyx"), anchor=eb, same=same)
        qb, qa = np.rad2deg(eb), np.rad2deg(ea)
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
