"""Pictures of skeletons and skinned meshes with matplotlib: figures, PNG filmstrips, GIFs.

Every function returns (or writes) figures built without pyplot, so nothing is left open and
any backend works; in a notebook, a returned `Figure` displays itself. The camera is fixed over
everything drawn in one call (all frames of all motions): the data is turned so its up axis is
up, framed with equal axes, and seen from the front-left (for Y-up data from +Z, the glTF
front; for Z-up data from -Y, Blender's front), slightly from above.
"""

from __future__ import annotations

import io
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import matplotlib

if "matplotlib.pyplot" not in sys.modules and not os.environ.get("MPLBACKEND"):
    matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection  # noqa: E402

from .fk import fk  # noqa: E402
from .mesh import Character, Mesh, capsules  # noqa: E402
from .pose import Motion, Pose  # noqa: E402
from .skeleton import Skeleton  # noqa: E402
from .skinning import skin  # noqa: E402

__all__ = [
    "plot_skeleton",
    "render_frames",
    "save_gif",
    "render",
    "save_figure",
    "select_frames",
]

_COLORS = ("#1f5fa8", "#c2452d", "#2e8540", "#7a4fa3", "#b8860b", "#3a3a3a")
_LIGHT = np.array([-0.4, -0.7, 0.6]) / np.linalg.norm([-0.4, -0.7, 0.6])


def _to_display(points: np.ndarray, up: int) -> np.ndarray:
    """Turn data so that its up axis is display Z (a proper rotation, nothing is mirrored)."""
    p = np.asarray(points, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    if up == 1:
        return np.stack([x, -z, y], axis=-1)
    if up == 0:
        return np.stack([-z, y, x], axis=-1)
    return p


def _as_frames(pose_or_motion) -> Pose:
    """A Pose with exactly one leading frame axis."""
    pose = pose_or_motion.pose if isinstance(pose_or_motion, Motion) else pose_or_motion
    if not isinstance(pose, Pose):
        raise TypeError(f"expected a Pose or a Motion, got {type(pose_or_motion).__name__}")
    if not pose.batch_shape:
        return Pose(
            pose.root_position[None],
            pose.rotations[None],
            None if pose.translations is None else pose.translations[None],
        )
    if len(pose.batch_shape) > 1:
        raise ValueError(f"pose has batch shape {pose.batch_shape}; pass one frame axis")
    return pose


def _num_frames(pose_or_motion) -> int:
    return _as_frames(pose_or_motion).batch_shape[0]


def select_frames(frames, num_frames: int, max_count: int | None = None) -> list[int]:
    """Frame indices from `frames` (an index, a sequence, a slice or `None` = all).

    With `max_count`, a longer selection is thinned to that many evenly spaced frames (first
    and last kept). Out-of-range indices raise ValueError.
    """
    if frames is None:
        idx = list(range(num_frames))
    elif isinstance(frames, slice):
        idx = list(range(num_frames))[frames]
    elif isinstance(frames, int | np.integer):
        idx = [int(frames)]
    else:
        idx = [int(f) for f in frames]
    if not idx:
        raise ValueError(
            f"the frame selection {frames!r} is empty for a clip of {num_frames} frames"
        )
    for f in idx:
        if not -num_frames <= f < num_frames:
            raise ValueError(f"frame {f} is out of range for a clip of {num_frames} frames")
    idx = [f % num_frames for f in idx]
    if max_count is not None and len(idx) > max_count:
        pick = np.round(np.linspace(0, len(idx) - 1, max_count)).astype(int)
        idx = [idx[i] for i in pick]
    return idx


def _resolve_mesh(skeleton: Skeleton, mesh) -> tuple[Mesh, ...]:
    if mesh is None or mesh is False:
        return ()
    if mesh is True:
        return (capsules(skeleton),)
    if isinstance(mesh, Mesh):
        return (mesh,)
    return tuple(mesh)


class _Scene:
    """Joint positions (and skinned meshes) of chosen frames, in display coordinates."""

    def __init__(self, skeleton: Skeleton, pose: Pose, frames: list[int], meshes, up: int, method):
        n = pose.batch_shape[0]
        idx = np.asarray([min(f, n - 1) for f in frames])
        sub = pose[idx]
        self.joints = _to_display(np.asarray(fk(skeleton, sub).positions), up)  # (k, bones, 3)
        self.meshes = []
        for m in meshes:
            verts = np.asarray(skin(skeleton, m, sub, method=method))
            self.meshes.append((_to_display(verts, up), np.asarray(m.faces)))
        self.parents = skeleton.parents

    def points(self) -> np.ndarray:
        pts = [self.joints.reshape(-1, 3)]
        pts += [v.reshape(-1, 3) for v, _ in self.meshes]
        return np.concatenate(pts)


class _Camera:
    def __init__(self, points: np.ndarray, elev: float = 12.0, azim: float = -60.0):
        lo, hi = points.min(axis=0), points.max(axis=0)
        self.centre = 0.5 * (lo + hi)
        self.radius = 0.55 * float(max(np.max(hi - lo), 1e-9))
        self.floor = float(lo[2])
        self.elev, self.azim = elev, azim

    def apply(self, ax) -> None:
        c, r = self.centre, self.radius
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[2] - r, c[2] + r)
        ax.set_box_aspect((1, 1, 1), zoom=1.35)
        ax.view_init(elev=self.elev, azim=self.azim)
        ax.set_axis_off()

    def view_dir(self) -> np.ndarray:
        e, a = np.deg2rad(self.elev), np.deg2rad(self.azim)
        return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def _draw_floor(ax, cam: _Camera) -> None:
    c, r = cam.centre, cam.radius
    ticks = np.linspace(-r, r, 7)
    segs = [[(c[0] + t, c[1] - r, cam.floor), (c[0] + t, c[1] + r, cam.floor)] for t in ticks]
    segs += [[(c[0] - r, c[1] + t, cam.floor), (c[0] + r, c[1] + t, cam.floor)] for t in ticks]
    ax.add_collection3d(Line3DCollection(segs, colors="#d0d0d0", linewidths=0.5, zorder=0))


def _bone_segments(scene: _Scene, k: int) -> list:
    p = scene.joints[k]
    segs = [(p[pa], p[i]) for i, pa in enumerate(scene.parents) if pa >= 0]
    return segs or [(p[0], p[0])]  # a lone root: a point (matplotlib cannot draw no segments)


def _mesh_polys(scene: _Scene, k: int, cam: _Camera) -> list[Poly3DCollection]:
    """The skinned meshes of frame `k`, shaded, faces sorted far to near."""
    toward_camera = cam.view_dir()
    polys = []
    for verts, faces in scene.meshes:
        v = verts[k]
        tri = v[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)
        order = np.argsort(tri.mean(axis=1) @ toward_camera)  # far faces first
        light = _LIGHT + 0.6 * toward_camera
        light /= np.linalg.norm(light)
        shade = 0.3 + 0.7 * np.clip(n @ light, 0.0, 1.0)
        base = np.asarray(matplotlib.colors.to_rgb("#c9b8a6"))
        colors = np.clip(shade[:, None] * base, 0, 1)
        polys.append(
            Poly3DCollection(tri[order], facecolors=colors[order], edgecolors="none", linewidths=0)
        )
    return polys


def _draw_frame(ax, scene: _Scene, k: int, cam: _Camera, color: str) -> None:
    _draw_floor(ax, cam)
    for poly in _mesh_polys(scene, k, cam):
        ax.add_collection3d(poly)
    p = scene.joints[k]
    segs = [(p[pa], p[i]) for i, pa in enumerate(scene.parents) if pa >= 0]
    width, alpha = (0.9, 0.7) if scene.meshes else (2.0, 1.0)
    if segs:
        lines = Line3DCollection(segs, colors=color, linewidths=width, alpha=alpha, zorder=3)
        ax.add_collection3d(lines)
    ax.scatter(
        p[:, 0], p[:, 1], p[:, 2], s=4 if scene.meshes else 6, c=color, depthshade=False, zorder=4
    )


def _new_axes(fig: Figure, rows: int, cols: int, i: int):
    ax = fig.add_subplot(rows, cols, i, projection="3d", computed_zorder=False)
    return ax


def _prepare(skeleton, motions, frames, mesh, up_axis, method, max_count):
    motions = list(motions) if isinstance(motions, list | tuple) else [motions]
    if not motions:
        raise ValueError("no motions to draw")
    poses = [_as_frames(m) for m in motions]
    longest = max(p.batch_shape[0] for p in poses)
    idx = select_frames(frames, longest, max_count)
    up = skeleton.up_axis() if up_axis is None else int(up_axis)
    meshes = _resolve_mesh(skeleton, mesh)
    scenes = [_Scene(skeleton, p, idx, meshes, up, method) for p in poses]
    cam = _Camera(np.concatenate([s.points() for s in scenes]), azim=_azimuth(scenes))
    return motions, idx, scenes, cam


def _azimuth(scenes) -> float:
    """Front-left view; for a clip that travels, the front view closest to side-on."""
    travel = max((s.joints[-1, 0, :2] - s.joints[0, 0, :2] for s in scenes), key=np.linalg.norm)
    size = max(float(np.ptp(s.joints[0], axis=0).max()) for s in scenes)
    if np.linalg.norm(travel) < 0.5 * size:
        return -60.0
    d = travel / np.linalg.norm(travel)
    cands = np.deg2rad([-30.0, -60.0, -120.0, -150.0])
    side = np.abs(np.cos(cands) * d[1] - np.sin(cands) * d[0])
    return float(np.rad2deg(cands[int(np.argmax(side + 1e-3 * (cands == cands[1])))]))


def plot_skeleton(
    skeleton: Skeleton,
    pose_or_motion: Pose | Motion,
    frames=None,
    *,
    mesh: Mesh | Sequence[Mesh] | bool | None = None,
    up_axis: int | None = None,
    method: str = "lbs",
    max_panels: int = 6,
    color: str = _COLORS[0],
    title: str | None = None,
) -> Figure:
    """A figure of a pose, or a row of frames of a motion, seen from one fixed camera.

    **Arguments:**
    - `skeleton`; `pose_or_motion`: a `Pose` (no batch or one frame axis) or a `Motion`.
    - `frames`: index, sequence, slice or `None` (the whole clip, thinned to `max_panels`).
    - `mesh`: a skinned `Mesh` (or several) to draw shaded, `True` for `capsules(skeleton)`.
    - `up_axis`: 0/1/2 for X/Y/Z up (default: guessed from the rest pose).
    - `method`: skinning method for the mesh, `"lbs"` or `"dqs"`.
    **Returns:** a matplotlib `Figure`.
    """
    return render_frames(
        skeleton,
        [pose_or_motion],
        frames,
        None,
        mesh=mesh,
        up_axis=up_axis,
        method=method,
        max_panels=max_panels,
        labels=None if title is None else [title],
        colors=[color],
    )


def render_frames(
    skeleton: Skeleton,
    motions: Sequence[Motion | Pose],
    frames=None,
    path: str | os.PathLike | None = None,
    *,
    labels: Sequence[str] | None = None,
    mesh: Mesh | Sequence[Mesh] | bool | None = None,
    up_axis: int | None = None,
    method: str = "lbs",
    max_panels: int = 6,
    colors: Sequence[str] | None = None,
    panel_size: float = 2.6,
    dpi: int = 100,
) -> Figure:
    """A filmstrip comparing motions: one row per motion, one column per frame, one camera.

    **Arguments:** `skeleton`; `motions` over it (a shorter one holds its last frame);
    `frames` as in `plot_skeleton`; `path` writes a PNG (atomically) when given; `labels` per
    row; the rest as in `plot_skeleton`.
    **Returns:** the `Figure`.
    """
    motions, idx, scenes, cam = _prepare(
        skeleton, motions, frames, mesh, up_axis, method, max_panels
    )
    rows, cols = len(scenes), len(idx)
    fig = Figure(figsize=(panel_size * cols, panel_size * rows + 0.3), dpi=dpi)
    FigureCanvasAgg(fig)
    colors = list(colors or _COLORS)
    for r, scene in enumerate(scenes):
        for c, f in enumerate(idx):
            ax = _new_axes(fig, rows, cols, r * cols + c + 1)
            _draw_frame(ax, scene, c, cam, colors[r % len(colors)])
            cam.apply(ax)
            head = f"frame {f}" if labels is None else f"{labels[r]}: frame {f}"
            ax.set_title(head, fontsize=8)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.92, wspace=0, hspace=0.08)
    if path is not None:
        save_figure(fig, path)
    return fig


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int | None = None) -> Path:
    """Write a figure as PNG (or any format matplotlib knows from the suffix), atomically."""
    from .io._binary import atomic_write

    buf = io.BytesIO()
    suffix = Path(path).suffix.lstrip(".").lower() or "png"
    fig.savefig(buf, format=suffix, dpi=dpi or fig.dpi, facecolor="white")
    return atomic_write(path, buf.getvalue())


def _rgb(fig: Figure) -> np.ndarray:
    canvas = FigureCanvasAgg(fig) if not isinstance(fig.canvas, FigureCanvasAgg) else fig.canvas
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def save_gif(
    skeleton: Skeleton,
    motions: Sequence[Motion | Pose],
    path: str | os.PathLike,
    fps: float | None = None,
    *,
    frames=None,
    labels: Sequence[str] | None = None,
    mesh: Mesh | Sequence[Mesh] | bool | None = None,
    up_axis: int | None = None,
    method: str = "lbs",
    max_frames: int = 120,
    colors: Sequence[str] | None = None,
    panel_size: float = 3.0,
    dpi: int = 80,
) -> Path:
    """An animated GIF of motions side by side, one fixed camera over the whole clip.

    **Arguments:** `skeleton`; `motions` over it; `path` of the GIF (written atomically);
    `fps` playback rate (default: the first motion's rate, slowed by any thinning);
    `frames` as in `plot_skeleton`, thinned to `max_frames`; the rest as in `plot_skeleton`.
    **Returns:** the path written.
    """
    from PIL import Image

    from .io._binary import atomic_write

    motions, idx, scenes, cam = _prepare(
        skeleton, motions, frames, mesh, up_axis, method, max_frames
    )
    if fps is None:
        base = next((m.fps for m in motions if isinstance(m, Motion)), 30.0)
        span = (idx[-1] - idx[0]) if len(idx) > 1 else 0
        fps = base * (len(idx) - 1) / span if span else base
    cols = len(scenes)
    fig = Figure(figsize=(panel_size * cols, panel_size + 0.3), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = [_new_axes(fig, 1, cols, c + 1) for c in range(cols)]
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.92, wspace=0)
    colors = list(colors or _COLORS)
    # The camera, the floor and the artists are set up once; each frame only moves them
    # (redrawing the axes from scratch per frame was most of the time).
    artists = []
    for c, (ax, scene) in enumerate(zip(axes, scenes, strict=True)):
        cam.apply(ax)
        _draw_floor(ax, cam)
        color = colors[c % len(colors)]
        width, alpha = (0.9, 0.7) if scene.meshes else (2.0, 1.0)
        bones = Line3DCollection(
            _bone_segments(scene, 0), colors=color, linewidths=width, alpha=alpha, zorder=3
        )
        ax.add_collection3d(bones)
        (joints,) = ax.plot([], [], [], "o", ms=2.2 if scene.meshes else 2.6, color=color, zorder=4)
        artists.append((bones, joints, []))
    images = []
    for k, f in enumerate(idx):
        for c, (ax, scene) in enumerate(zip(axes, scenes, strict=True)):
            bones, joints, meshes = artists[c]
            for old in meshes:
                old.remove()
            meshes[:] = [ax.add_collection3d(poly) for poly in _mesh_polys(scene, k, cam)]
            p = scene.joints[k]
            bones.set_segments(_bone_segments(scene, k))
            joints.set_data_3d(p[:, 0], p[:, 1], p[:, 2])
            head = f"frame {f}" if labels is None else f"{labels[c]}  frame {f}"
            ax.set_title(head, fontsize=9)
        images.append(Image.fromarray(_rgb(fig)).quantize(colors=128, dither=Image.Dither.NONE))
    buf = io.BytesIO()
    duration = max(int(round(1000.0 / fps)), 20)
    images[0].save(
        buf, format="GIF", save_all=True, append_images=images[1:], duration=duration, loop=0
    )
    return atomic_write(path, buf.getvalue())


def render(
    character: Character,
    path: str | os.PathLike,
    *,
    animation: str | None = None,
    frames=None,
    mesh: bool = False,
    method: str = "lbs",
    max_panels: int = 6,
    max_frames: int = 120,
) -> Path:
    """Draw a character's animation (or rest pose) to a PNG filmstrip or a GIF (by suffix).

    **Arguments:** `character`; `path` ending in .png or .gif; `animation` name (default the
    first; the rest pose when there is none); `frames` as in `plot_skeleton`; `mesh` draws the
    character's meshes shaded (a capsule body when it has none).
    **Returns:** the path written.
    """
    from .mesh import rest_pose

    suffix = Path(path).suffix.lower()
    if suffix not in (".png", ".gif"):
        raise ValueError(f"render writes .png or .gif, not {suffix or 'a file without a suffix'!r}")
    sk = character.skeleton
    motion = character.animation(animation) if character.animations else rest_pose(sk)
    meshes = (character.meshes or True) if mesh else None
    if suffix == ".gif":
        return save_gif(
            sk,
            [motion],
            path,
            frames=frames,
            mesh=meshes,
            up_axis=character.up_axis,
            method=method,
            max_frames=max_frames,
        )
    render_frames(
        sk,
        [motion],
        frames,
        path,
        mesh=meshes,
        up_axis=character.up_axis,
        method=method,
        max_panels=max_panels,
        labels=[character.name],
    )
    return Path(path)
