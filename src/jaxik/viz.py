"""Pictures of skeletons and skinned meshes with matplotlib: figures, PNG filmstrips, GIFs.

Every function returns (or writes) figures built without pyplot, so nothing is left open and
any backend works; in a notebook, a returned `Figure` displays itself. The camera is fixed over
everything drawn in one call (all frames of all motions, and the target `Marker`s shown): the
data is turned so its up axis is up, framed with equal axes, and seen from the front-left (for
Y-up data from +Z, the glTF front; for Z-up data from -Y, Blender's front), slightly from above.
The up axis and the floor level come from the motion (`jaxik.ground.estimate_up`), since a rest
pose lying on the floor (LAFAN1, Rokoko) says nothing about which way is up.
"""

from __future__ import annotations

import dataclasses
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
from mpl_toolkits.mplot3d import proj3d  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection  # noqa: E402

from ._editplot import continuous_euler, plot_edit_curves  # noqa: E402
from .fk import fk  # noqa: E402
from .ground import estimate_up  # noqa: E402
from .mesh import Character, Mesh, capsules  # noqa: E402
from .pose import Motion, Pose  # noqa: E402
from .rootframe import moving_root  # noqa: E402
from .skeleton import Skeleton  # noqa: E402
from .skinning import skin  # noqa: E402

__all__ = [
    "Marker",
    "plot_skeleton",
    "render_frames",
    "save_gif",
    "render",
    "save_figure",
    "select_frames",
    "gif_frame_rate",
    "plot_edit_curves",
    "continuous_euler",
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


def _describe_frames(frames: slice) -> str:
    """A slice in the words of `--frames`: `frames 5:2`, `frames 0:100:4`, `frames :3`."""
    a, b, c = ("" if v is None else str(v) for v in (frames.start, frames.stop, frames.step))
    return f"frames {a}:{b}" + (f":{c}" if c else "")


def select_frames(frames, num_frames: int, max_count: int | None = None) -> list[int]:
    """Frame indices from `frames` (an index, a sequence, a slice or `None` = all).

    With `max_count`, a longer selection is thinned to that many evenly spaced frames (first
    and last kept). Out-of-range indices and empty selections raise ValueError.
    """
    if frames is None:
        idx = list(range(num_frames))
    elif isinstance(frames, slice):
        if frames.step is not None and frames.step == 0:
            raise ValueError(f"{_describe_frames(frames)}: the step must not be 0")
        idx = list(range(num_frames))[frames]
    elif isinstance(frames, int | np.integer):
        idx = [int(frames)]
    else:
        idx = [int(f) for f in frames]
    if not idx:
        if not isinstance(frames, slice):
            raise ValueError("the frame list is empty")
        if num_frames == 0:
            why = "the clip has no frames"
        elif (frames.step or 1) < 0:
            why = "a negative step needs start above stop"
        elif slice(frames.start, None).indices(num_frames)[0] >= num_frames:
            why = f"the clip has frames 0 to {num_frames - 1}"
        else:
            why = "start must be below stop"
        raise ValueError(f"{_describe_frames(frames)} select no frames ({why})")
    for f in idx:
        if not -num_frames <= f < num_frames:
            raise ValueError(f"frame {f} is out of range for a clip of {num_frames} frames")
    idx = [f % num_frames for f in idx]
    if max_count is not None and len(idx) > max_count:
        pick = np.round(np.linspace(0, len(idx) - 1, max_count)).astype(int)
        idx = [idx[i] for i in pick]
    return idx


def gif_frame_rate(frames: Sequence[int], clip_fps: float, fps: float | None = None) -> float:
    """The rate a GIF of clip frames `frames` plays at (what `save_gif` writes).

    **Arguments:** `frames` the clip frame indices shown; `clip_fps` the clip's rate; `fps` the
    rate asked for (default: the clip's, slowed by any thinning so the GIF keeps real time).
    **Returns:** frames per second after rounding each frame's time to whole centiseconds (all
    a GIF can store), and at most 50, since viewers slow down shorter frames.
    """
    if fps is None:
        span = float(np.abs(np.diff(np.asarray(frames, dtype=np.float64))).sum())
        fps = clip_fps * (len(frames) - 1) / span if span else clip_fps
    fps = float(fps)
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"a GIF frame rate must be a positive number, got {fps:g}")
    return 100.0 / max(round(100.0 / fps), 2)


@dataclasses.dataclass(frozen=True)
class Marker:
    """A target point drawn as a large X (with its label) on the frames it belongs to.

    **Fields:**
    - `position`: (3,) world position in the skeleton's coordinates (file units).
    - `frames`: `None` for every frame, or `(start, stop)`: drawn on frames start <= f < stop.
    - `label`: text drawn beside the marker, or `None`.
    - `color`: a matplotlib colour.
    """

    position: tuple[float, float, float]
    frames: tuple[int, int] | None = None
    label: str | None = None
    color: str = "crimson"

    def __post_init__(self):
        try:
            p = np.asarray(self.position, dtype=np.float64)
        except (TypeError, ValueError):
            p = np.zeros(0)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"a marker position must be 3 finite numbers, got {self.position}")
        object.__setattr__(self, "position", tuple(float(v) for v in p))
        if self.frames is not None:
            try:
                start, stop = (int(f) for f in self.frames)
            except (TypeError, ValueError):
                raise ValueError(
                    f"marker frames must be None or (start, stop), got {self.frames}"
                ) from None
            if start >= stop:
                raise ValueError(f"marker frames {start}:{stop}: start must be below stop")
            object.__setattr__(self, "frames", (start, stop))
        if not matplotlib.colors.is_color_like(self.color):
            raise ValueError(f"marker colour {self.color} is not a matplotlib colour")

    def shows(self, frame: int) -> bool:
        """Whether the marker is drawn on clip frame `frame`."""
        return self.frames is None or self.frames[0] <= frame < self.frames[1]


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

    def __init__(
        self, skeleton: Skeleton, pose: Pose, frames: list[int], meshes, up: int, method, body
    ):
        n = pose.batch_shape[0]
        idx = np.asarray([min(f, n - 1) for f in frames])
        sub = pose[idx]
        joints = _to_display(np.asarray(fk(skeleton, sub).positions), up)  # (k, bones, 3)
        self.meshes = []
        for m in meshes:
            verts = np.asarray(skin(skeleton, m, sub, method=method))
            self.meshes.append((_to_display(verts, up), np.asarray(m.faces)))
        # only the body below the moving root: a static bone at the origin is no limb, and
        # framing it would shrink a character that walks away from it
        where = {b: k for k, b in enumerate(body)}
        self.joints = joints[:, list(body)]
        self.parents = tuple(where.get(skeleton.parents[b], -1) for b in body)

    def points(self) -> np.ndarray:
        pts = [self.joints.reshape(-1, 3)]
        pts += [v.reshape(-1, 3) for v, _ in self.meshes]
        return np.concatenate(pts)


class _Camera:
    """Equal-axis limits over `points` (display coordinates), with the floor at `floor`."""

    def __init__(
        self,
        points: np.ndarray,
        floor: float | None = None,
        elev: float = 12.0,
        azim: float = -60.0,
    ):
        lo, hi = points.min(axis=0), points.max(axis=0)
        self.points = points
        self.floor = float(lo[2]) if floor is None else float(floor)
        # the floor is in view even when the frames drawn are all off the ground (a jump)
        lo[2], hi[2] = min(lo[2], self.floor), max(hi[2], self.floor)
        self.centre = 0.5 * (lo + hi)
        self.radius = 0.55 * float(max(np.max(hi - lo), 1e-9))
        self.elev, self.azim = elev, azim

    def apply(self, ax) -> None:
        c, r = self.centre, self.radius
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[2] - r, c[2] + r)
        ax.set_box_aspect((1, 1, 1), zoom=1.35)
        ax.view_init(elev=self.elev, azim=self.azim)
        ax.set_axis_off()

    def fit(self, ax, reach: float = 0.42) -> None:
        """Widen the view until every point lies within `reach` of the panel's centre.

        The zoomed box cuts off its own corners, where a point far to the side (a target
        beside the body) can lie; this measures where the points project in `ax` (one panel
        of the size all panels share) and grows the radius to bring them in.
        """
        p = self.points
        for _ in range(3):  # perspective makes the projection not quite linear in the radius
            self.apply(ax)
            x2, y2, _ = proj3d.proj_transform(p[:, 0], p[:, 1], p[:, 2], ax.get_proj())
            frac = ax.transAxes.inverted().transform(ax.transData.transform(np.c_[x2, y2]))
            worst = float(np.abs(frac - 0.5).max())
            if worst <= reach:
                return
            self.radius *= 1.02 * worst / reach

    def view_dir(self) -> np.ndarray:
        e, a = np.deg2rad(self.elev), np.deg2rad(self.azim)
        return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def _draw_floor(ax, cam: _Camera) -> None:
    c, r = cam.centre, cam.radius
    ticks = np.linspace(-r, r, 7)
    segs = [[(c[0] + t, c[1] - r, cam.floor), (c[0] + t, c[1] + r, cam.floor)] for t in ticks]
    segs += [[(c[0] - r, c[1] + t, cam.floor), (c[0] + r, c[1] + t, cam.floor)] for t in ticks]
    ax.add_collection3d(Line3DCollection(segs, colors="#d0d0d0", linewidths=0.5, zorder=0))


def _draw_marker(ax, marker: Marker, p: np.ndarray, cam: _Camera, panel_size: float) -> list:
    """A large outlined X at display point `p`, a dashed drop line to the floor, the label.

    Drawn above everything else (the axes order by zorder), so a target behind the body is
    still seen. Returns the artists, for a GIF to show and hide.
    """
    size = (6.0 * panel_size) ** 2  # points^2: about a twelfth of the panel across
    drop = Line3DCollection(
        [[tuple(p), (p[0], p[1], cam.floor)]],
        colors=marker.color,
        linewidths=0.8,
        linestyles="dashed",
        alpha=0.5,
        zorder=5,
    )
    ax.add_collection3d(drop)
    cross = ax.scatter(
        [p[0]],
        [p[1]],
        [p[2]],
        s=size,
        marker="X",
        c=[marker.color],
        edgecolors="#1a1a1a",
        linewidths=0.7,
        depthshade=False,
        zorder=6,
    )
    artists = [drop, cross]
    if marker.label:
        # beside the X, on the side toward the panel's middle so it is not cut off
        x2, y2, _ = proj3d.proj_transform(p[0], p[1], p[2], ax.get_proj())
        right = ax.transAxes.inverted().transform(ax.transData.transform((x2, y2)))[0] > 0.6
        pad = " " * 6
        text = f"{marker.label}{pad}" if right else f"{pad}{marker.label}"
        artists.append(
            ax.text(
                *p, text, ha="right" if right else "left", color=marker.color, fontsize=7, zorder=7
            )
        )
    return artists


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


def _as_markers(markers) -> list[Marker]:
    if markers is None:
        return []
    if isinstance(markers, Marker):
        return [markers]
    out = list(markers)
    for m in out:
        if not isinstance(m, Marker):
            raise TypeError(f"markers must be viz.Marker objects, got {type(m).__name__}")
    return out


def _ground(skeleton: Skeleton, motions: list, up_axis) -> tuple[int, float | None]:
    """The up axis and the floor level (display z) for one drawing.

    The first Motion decides both, over its whole clip. Without one, the axis is the rest
    pose's guess and the floor the lowest bone of the frames drawn (a bare pose can stand
    anywhere, so the rest pose's floor would be wrong).
    """
    motion = next((m for m in motions if isinstance(m, Motion)), None)
    if motion is not None and motion.num_frames:
        up = estimate_up(skeleton, motion, up_axis)
        return up.axis, up.floor
    return estimate_up(skeleton, None, up_axis).axis, None


def _prepare(skeleton, motions, frames, mesh, up_axis, method, max_count, markers=None):
    motions = list(motions) if isinstance(motions, list | tuple) else [motions]
    if not motions:
        raise ValueError("no motions to draw")
    poses = [_as_frames(m) for m in motions]
    markers = _as_markers(markers)
    longest = max(p.batch_shape[0] for p in poses)
    idx = select_frames(frames, longest, max_count)
    up, floor = _ground(skeleton, motions, up_axis)
    meshes = _resolve_mesh(skeleton, mesh)
    clip = next((m for m in motions if isinstance(m, Motion)), None)
    body = moving_root(skeleton, clip).bones
    scenes = [_Scene(skeleton, p, idx, meshes, up, method, body) for p in poses]
    if floor is None:
        floor = float(np.percentile(np.concatenate([s.joints[..., 2].min(-1) for s in scenes]), 5))
    for s in scenes:
        for verts, _ in s.meshes:
            # a mesh's soles lie below the lowest bone: the floor is where they stand
            floor = min(floor, float(np.percentile(verts[..., 2].min(-1), 5)))
    shown = [m for m in markers if any(m.shows(f) for f in idx)]
    spots = _to_display(np.array([m.position for m in shown]).reshape(-1, 3), up)
    points = np.concatenate([s.points() for s in scenes] + [spots])
    cam = _Camera(points, floor=floor, azim=_azimuth(scenes))
    return motions, idx, scenes, cam, list(zip(shown, spots, strict=True))


def _azimuth(scenes) -> float:
    """Front-left view; for a clip that travels, the front view closest to side-on."""
    travel = max((s.joints[-1, 0, :2] - s.joints[0, 0, :2] for s in scenes), key=np.linalg.norm)
    size = max(float(np.ptp(s.joints[0], axis=0).max()) for s in scenes)
    if np.linalg.norm(travel) <= 0.5 * size:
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
    up_axis: int | str | None = None,
    method: str = "lbs",
    max_panels: int = 6,
    color: str = _COLORS[0],
    title: str | None = None,
    markers: Sequence[Marker] | None = None,
) -> Figure:
    """A figure of a pose, or a row of frames of a motion, seen from one fixed camera.

    **Arguments:**
    - `skeleton`; `pose_or_motion`: a `Pose` (no batch or one frame axis) or a `Motion`.
    - `frames`: index, sequence, slice or `None` (the whole clip, thinned to `max_panels`).
    - `mesh`: a skinned `Mesh` (or several) to draw shaded, `True` for `capsules(skeleton)`.
    - `up_axis`: `"X"`/`"Y"`/`"Z"` or 0/1/2 (default: from the motion, `estimate_up`; for a
      bare pose, from the rest pose).
    - `method`: skinning method for the mesh, `"lbs"` or `"dqs"`.
    - `markers`: `Marker`s (targets) drawn on the frames they belong to; the camera keeps
      them in view.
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
        markers=markers,
    )


def render_frames(
    skeleton: Skeleton,
    motions: Sequence[Motion | Pose],
    frames=None,
    path: str | os.PathLike | None = None,
    *,
    labels: Sequence[str] | None = None,
    mesh: Mesh | Sequence[Mesh] | bool | None = None,
    up_axis: int | str | None = None,
    method: str = "lbs",
    max_panels: int = 6,
    colors: Sequence[str] | None = None,
    panel_size: float = 2.6,
    dpi: int = 100,
    markers: Sequence[Marker] | None = None,
) -> Figure:
    """A filmstrip comparing motions: one row per motion, one column per frame, one camera.

    **Arguments:** `skeleton`; `motions` over it (a shorter one holds its last frame);
    `frames` as in `plot_skeleton`; `path` writes a PNG (atomically) when given; `labels` per
    row; `markers` drawn in every row of the frames they belong to; the rest as in
    `plot_skeleton`.
    **Returns:** the `Figure`.
    """
    motions, idx, scenes, cam, marks = _prepare(
        skeleton, motions, frames, mesh, up_axis, method, max_panels, markers
    )
    rows, cols = len(scenes), len(idx)
    fig = Figure(figsize=(panel_size * cols, panel_size * rows + 0.3), dpi=dpi)
    FigureCanvasAgg(fig)
    colors = list(colors or _COLORS)
    axes = [_new_axes(fig, rows, cols, i + 1) for i in range(rows * cols)]
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.92, wspace=0, hspace=0.08)
    cam.fit(axes[0])
    for r, scene in enumerate(scenes):
        for c, f in enumerate(idx):
            ax = axes[r * cols + c]
            cam.apply(ax)  # first: the limits are then fixed, whatever is drawn
            _draw_frame(ax, scene, c, cam, colors[r % len(colors)])
            for marker, spot in marks:
                if marker.shows(f):
                    _draw_marker(ax, marker, spot, cam, panel_size)
            head = f"frame {f}" if labels is None else f"{labels[r]}: frame {f}"
            ax.set_title(head, fontsize=8)
    if path is not None:
        save_figure(fig, path)
    return fig


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int | None = None) -> Path:
    """Write a figure as PNG (or any format matplotlib knows from the suffix), atomically."""
    from ._atomic import atomic_write

    buf = io.BytesIO()
    suffix = Path(path).suffix.lstrip(".").lower() or "png"
    fig.savefig(buf, format=suffix, dpi=dpi or fig.dpi, facecolor="white")
    return atomic_write(path, buf.getvalue())


def figure_rgb(fig: Figure) -> np.ndarray:
    """The pixels of a matplotlib figure, `(height, width, 3)` uint8 (drawn with Agg)."""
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
    up_axis: int | str | None = None,
    method: str = "lbs",
    max_frames: int = 120,
    colors: Sequence[str] | None = None,
    panel_size: float = 3.0,
    dpi: int = 80,
    markers: Sequence[Marker] | None = None,
) -> Path:
    """An animated GIF of motions side by side, one fixed camera over the whole clip.

    **Arguments:** `skeleton`; `motions` over it; `path` of the GIF (written atomically);
    `fps` playback rate (default: the first motion's rate, slowed by any thinning; see
    `gif_frame_rate`); `frames` as in `plot_skeleton`, thinned to `max_frames`; `markers`
    shown beside every motion on the frames they belong to; the rest as in `plot_skeleton`.
    **Returns:** the path written.
    """
    from PIL import Image

    from ._atomic import atomic_write

    motions, idx, scenes, cam, marks = _prepare(
        skeleton, motions, frames, mesh, up_axis, method, max_frames, markers
    )
    base = next((m.fps for m in motions if isinstance(m, Motion)), 30.0)
    rate = gif_frame_rate(idx, base, fps)
    cols = len(scenes)
    fig = Figure(figsize=(panel_size * cols, panel_size + 0.3), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = [_new_axes(fig, 1, cols, c + 1) for c in range(cols)]
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.92, wspace=0)
    cam.fit(axes[0])
    colors = list(colors or _COLORS)
    # The camera, the floor, the markers and the artists are set up once; each frame only
    # moves or shows them (redrawing the axes from scratch per frame was most of the time).
    # The limits are set before anything is added and autoscaling is then off, so every
    # frame is seen from the same camera.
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
        shown = [(m, _draw_marker(ax, m, spot, cam, panel_size)) for m, spot in marks]
        artists.append((bones, joints, [], shown))
    images = []
    for k, f in enumerate(idx):
        for c, (ax, scene) in enumerate(zip(axes, scenes, strict=True)):
            bones, joints, meshes, shown = artists[c]
            for old in meshes:
                old.remove()
            meshes[:] = [ax.add_collection3d(poly) for poly in _mesh_polys(scene, k, cam)]
            p = scene.joints[k]
            bones.set_segments(_bone_segments(scene, k))
            joints.set_data_3d(p[:, 0], p[:, 1], p[:, 2])
            for marker, parts in shown:
                for part in parts:
                    part.set_visible(marker.shows(f))
            head = f"frame {f}" if labels is None else f"{labels[c]}  frame {f}"
            ax.set_title(head, fontsize=9)
        images.append(
            Image.fromarray(figure_rgb(fig)).quantize(colors=128, dither=Image.Dither.NONE)
        )
    buf = io.BytesIO()
    # whole centiseconds (what GIF stores), so the file plays at exactly `rate`
    duration = 10 * round(100.0 / rate)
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
    up_axis: int | str | None = None,
    markers: Sequence[Marker] | None = None,
) -> Path:
    """Draw a character's animation (or rest pose) to a PNG filmstrip or a GIF (by suffix).

    **Arguments:** `character`; `path` ending in .png or .gif; `animation` name (default the
    first; the rest pose when there is none); `frames` as in `plot_skeleton`; `mesh` draws the
    character's meshes shaded (a capsule body when it has none); `up_axis` (default: from the
    motion, `estimate_up`, not the file's declared axis, which for BVH is only a guess from
    the rest pose); `markers` as in `plot_skeleton`.
    **Returns:** the path written.
    """
    from .mesh import rest_pose

    suffix = Path(path).suffix.lower()
    if suffix not in (".png", ".gif"):
        raise ValueError(f"render writes .png or .gif, not {suffix or 'a file without a suffix'!r}")
    sk = character.skeleton
    motion = character.animation(animation) if character.animations else rest_pose(sk)
    if up_axis is None and not character.animations:
        up_axis = character.up_axis  # no motion to judge by: the file's axis (glTF: Y)
    meshes = (character.meshes or True) if mesh else None
    if suffix == ".gif":
        return save_gif(
            sk,
            [motion],
            path,
            frames=frames,
            mesh=meshes,
            up_axis=up_axis,
            method=method,
            max_frames=max_frames,
            markers=markers,
        )
    render_frames(
        sk,
        [motion],
        frames,
        path,
        mesh=meshes,
        up_axis=up_axis,
        method=method,
        max_panels=max_panels,
        labels=[character.name],
        markers=markers,
    )
    return Path(path)
