"""Target markers, the shared camera, and the up axis and floor taken from the motion."""

from __future__ import annotations

import numpy as np
import pytest
from mpl_toolkits.mplot3d import proj3d
from PIL import Image

from jaxik import Motion, Pose, Skeleton
from jaxik.examples import default_character
from jaxik.fk import fk
from jaxik.ground import estimate_up
from jaxik.viz import Marker, gif_frame_rate, plot_skeleton, render_frames, save_gif

CRIMSON = np.array([220, 20, 60])  # matplotlib's "crimson"
DPI = 60  # small pictures keep the file fast; a marker is still ~20 px across


@pytest.fixture(scope="module")
def walk():
    c = default_character(num_frames=12)
    sk, mo = c.skeleton, c.motion
    pos = np.asarray(fk(sk, mo.pose).positions, dtype=np.float64)
    return sk, mo, pos


def _pixels(fig_or_path) -> np.ndarray:
    if hasattr(fig_or_path, "canvas"):
        fig_or_path.canvas.draw()
        return np.asarray(fig_or_path.canvas.buffer_rgba())[..., :3].astype(int)
    with Image.open(fig_or_path) as im:
        return np.asarray(im.convert("RGB")).astype(int)


def _crimson(img: np.ndarray) -> np.ndarray:
    """Mask of the marker's fill colour (antialiased edges and the faint drop line excluded)."""
    return np.all(np.abs(img - CRIMSON) < 30, axis=-1)


def _centroid(mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    return np.array([cols.mean(), rows.mean()])


def _display(p) -> np.ndarray:
    """Y-up world -> the display frame (Z up), a rotation about X, as the docs describe."""
    x, y, z = p
    return np.array([x, -z, y])


def _projected_pixel(fig, ax, world) -> np.ndarray:
    """Where matplotlib puts `world` (Y up) in the figure's pixels (x right, y down)."""
    d = _display(world)
    x2, y2, _ = proj3d.proj_transform(d[0], d[1], d[2], ax.get_proj())
    px, py = ax.transData.transform((x2, y2))
    return np.array([px, fig.canvas.get_width_height()[1] - py])


def test_marker_is_drawn_only_with_it_and_where_its_position_projects(walk):
    sk, mo, pos = walk
    hand = pos[6, sk.index("RightHand")]
    target = hand + np.array([0.15, 0.1, 0.2])
    plain = _pixels(render_frames(sk, [mo], [6], dpi=DPI))
    assert _crimson(plain).sum() == 0, "nothing crimson without a marker"
    fig = render_frames(sk, [mo], [6], dpi=DPI, markers=[Marker(target)])
    img = _pixels(fig)
    mask = _crimson(img)
    assert mask.sum() > 40, mask.sum()
    where = _projected_pixel(fig, fig.axes[0], target)
    assert np.linalg.norm(_centroid(mask) - where) < 4, (_centroid(mask), where)
    # away from the marker and its drop line to the floor (a vertical band), the pictures
    # agree: a marker near the body changes no framing
    cols = np.arange(img.shape[1])
    band = np.abs(cols - where[0]) < 20
    assert np.abs(img - plain)[:, ~band].max() == 0


def test_marker_frames_and_every_row_share_one_camera(walk):
    """A marker on frames 3 <= f < 9 shows in the frame-6 column of both rows, at the same
    place in each panel (one camera), and not in the frame-0 or frame-10 columns."""
    sk, mo, pos = walk
    target = pos[:, 0].mean(axis=0) + np.array([0.6, 0.4, 0.0])
    edited = Motion(
        Pose(
            np.asarray(mo.pose.root_position) + np.array([0.0, 0.0, 0.3]),
            mo.pose.rotations,
        ),
        mo.fps,
    )
    fig = render_frames(
        sk, [mo, edited], [0, 6, 10], dpi=DPI, markers=[Marker(target, frames=(3, 9))]
    )
    lims = {(ax.get_xlim(), ax.get_ylim(), ax.get_zlim()) for ax in fig.axes}
    assert len(lims) == 1, "one camera for every panel"
    mask = _crimson(_pixels(fig))
    h = mask.shape[0]
    panels = []
    for ax in fig.axes:  # row 0 then row 1, each frames 0, 6, 10
        x0, y0, x1, y1 = ax.get_window_extent().extents
        panels.append(mask[int(h - y1) : int(h - y0), int(x0) : int(x1)])
    assert [p.sum() > 0 for p in panels] == [False, True, False, False, True, False]
    np.testing.assert_allclose(_centroid(panels[1]), _centroid(panels[4]), atol=1.0)


def test_far_marker_is_framed_in_view(walk):
    sk, mo, pos = walk
    height = float(np.ptp(pos[..., 1]))
    far = pos[0, 0] + np.array([3.0 * height, 0.5 * height, -2.0 * height])
    near = pos[0, 0] + np.array([0.3, 0.0, 0.0])
    counts = []
    for target in (near, far):
        fig = render_frames(sk, [mo], [0], dpi=DPI, markers=[Marker(target)])
        ax = fig.axes[0]
        d = _display(far if target is far else near)
        for lo_hi, v in zip((ax.get_xlim(), ax.get_ylim(), ax.get_zlim()), d, strict=True):
            assert lo_hi[0] < v < lo_hi[1], (lo_hi, v)
        mask = _crimson(_pixels(fig))
        counts.append(int(mask.sum()))
        h, w = mask.shape
        cx, cy = _centroid(mask)
        assert 0.05 * w < cx < 0.95 * w and 0.05 * h < cy < 0.95 * h
    # the far marker is drawn whole, as large as the near one (its size is in points)
    assert counts[1] > 0.8 * counts[0], counts


def test_gif_keeps_one_camera_and_shows_markers_on_their_frames(walk, tmp_path):
    sk, mo, pos = walk
    target = pos[0, sk.index("LeftHand")] + np.array([0.2, 0.3, 0.1])
    path = save_gif(
        sk,
        [mo, mo],
        tmp_path / "m.gif",
        frames=[0, 4, 8, 11],
        markers=[Marker(target, frames=(0, 9), label="goal")],
        dpi=DPI,
    )
    spots = []
    with Image.open(path) as im:
        assert im.n_frames == 4
        for k in range(im.n_frames):
            im.seek(k)
            img = np.asarray(im.convert("RGB")).astype(int)
            mask = _crimson(img)
            half = mask.shape[1] // 2
            left, right = mask[:, :half], mask[:, half:]
            spots.append((left.sum(), right.sum(), _centroid(left) if left.sum() else None))
    assert all(s[0] > 40 and s[1] > 40 for s in spots[:3]), spots
    assert spots[3][0] == 0 and spots[3][1] == 0, "frame 11 is past the marker's frames"
    # the marker stays put from frame to frame: the camera does not move
    for s in spots[1:3]:
        np.testing.assert_allclose(s[2], spots[0][2], atol=1.0)


def test_marker_rejects_bad_values():
    with pytest.raises(ValueError, match="3 finite numbers"):
        Marker((1.0, 2.0))
    with pytest.raises(ValueError, match="3 finite numbers"):
        Marker((1.0, np.nan, 2.0))
    with pytest.raises(ValueError, match=r"marker frames 5:2: start must be below stop") as e:
        Marker((0, 0, 0), frames=(5, 2))
    assert "slice(" not in str(e.value)
    with pytest.raises(ValueError, match="not a matplotlib colour"):
        Marker((0, 0, 0), color="no-such-colour")
    m = Marker(np.array([1, 2, 3]), frames=[2, 4])
    assert m.position == (1.0, 2.0, 3.0) and m.frames == (2, 4)
    assert [m.shows(f) for f in range(1, 6)] == [False, True, True, False, False]
    hash(m)  # frozen and hashable


def _lying(skeleton: Skeleton, motion: Motion) -> tuple[Skeleton, Motion]:
    """The same world positions on a rest pose turned 90 degrees about X (lying along Z):
    offsets R o, local rotations R q R^-1 (the root's q R^-1). Numpy only."""

    def qmul(a, b):
        w1, v1, w2, v2 = a[..., :1], a[..., 1:], b[..., :1], b[..., 1:]
        return np.concatenate(
            [w1 * w2 - np.sum(v1 * v2, -1, keepdims=True), w1 * v2 + w2 * v1 + np.cross(v1, v2)],
            axis=-1,
        )

    r = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])
    r_inv = r * [1, -1, -1, -1]
    rot_m = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=np.float64)
    off = np.asarray(skeleton.offsets, np.float64) @ rot_m.T
    off[0] = np.asarray(skeleton.offsets)[0]
    q = np.asarray(motion.pose.rotations, np.float64)
    new = qmul(qmul(np.broadcast_to(r, q.shape), q), np.broadcast_to(r_inv, q.shape))
    new[:, 0] = qmul(q[:, 0], np.broadcast_to(r_inv, q[:, 0].shape))
    sk = Skeleton(
        skeleton.names,
        skeleton.parents,
        off,
        skeleton.rest_rotations,
        skeleton.end_sites,
        skeleton.channels,
    )
    return sk, Motion(Pose(np.asarray(motion.pose.root_position), new), motion.fps)


def test_up_axis_and_floor_come_from_the_motion(walk):
    """A rest pose lying along Z (the rest-pose guess says Z up) draws the same picture as
    the standing one: the up axis comes from the motion. `up_axis="Z"` overrides it."""
    sk, mo, pos = walk
    lsk, lmo = _lying(sk, mo)
    np.testing.assert_allclose(np.asarray(fk(lsk, lmo.pose).positions), pos, atol=1e-9)
    assert lsk.up_axis() == 2, "the rest-pose guess is wrong for this skeleton"
    a = _pixels(plot_skeleton(sk, mo, [5]))
    b = _pixels(plot_skeleton(lsk, lmo, [5]))
    assert np.mean(np.any(np.abs(a - b) > 40, axis=-1)) < 1e-3
    forced = _pixels(plot_skeleton(sk, mo, [5], up_axis="Z"))
    assert np.mean(np.any(np.abs(a - forced) > 40, axis=-1)) > 5e-3
    # the floor grid lies at the motion's floor level (display Z is the up axis)
    fig = plot_skeleton(lsk, lmo, [5])
    grid = fig.axes[0].collections[0]
    levels = {round(float(z), 9) for seg in grid._segments3d for z in np.asarray(seg)[:, 2]}
    assert levels == {round(estimate_up(sk, mo).floor, 9)}


def test_gif_frame_rate():
    # 12 frames of a 120 fps clip, 250 apart: real time is 120 * 11 / 2750 = 0.48 fps,
    # 208 centiseconds per frame
    idx = np.round(np.linspace(0, 2750, 12)).astype(int).tolist()
    assert gif_frame_rate(idx, 120.0) == pytest.approx(100 / 208)
    assert gif_frame_rate(list(range(10)), 120.0) == 50.0  # capped: 2 centiseconds a frame
    assert gif_frame_rate([0, 4, 8], 30.0) == pytest.approx(100 / 13)
    assert gif_frame_rate([0], 24.0, fps=10) == 10.0
    with pytest.raises(ValueError, match="positive"):
        gif_frame_rate([0, 1], 30.0, fps=-1)


def test_edit_curves_draw_euler_angles_without_branch_jumps():
    """A shoulder swinging through the ZYX gimbal region: frame-by-frame Euler angles jump by
    about 180 degrees there, the drawn curves do not, and every frame's drawn triple is still
    the same rotation."""
    import jax.numpy as jnp

    from jaxik import quat
    from jaxik.viz import continuous_euler

    t = np.linspace(0.0, 1.0, 200)
    # yaw sweeps, pitch rises through 90 degrees and back, roll drifts: a smooth path
    angles = np.stack([1.2 * np.sin(2 * t), 1.9 * np.sin(np.pi * t), 0.8 * t], axis=-1)
    q = quat.from_euler(jnp.asarray(angles), "zyx")
    raw = np.asarray(quat.to_euler(q, "zyx"))
    assert np.abs(np.diff(raw, axis=0)).max() > np.deg2rad(90)  # the conversion jumps
    smooth = continuous_euler(raw)
    assert np.abs(np.diff(smooth, axis=0)).max() < np.deg2rad(10)
    back = np.asarray(quat.from_euler(jnp.asarray(smooth), "zyx"))
    same = np.minimum(np.abs(back - np.asarray(q)).max(-1), np.abs(back + np.asarray(q)).max(-1))
    assert same.max() < 1e-9


def test_edited_curves_lie_on_the_original_outside_the_edit():
    """Anchored to the original's curves: frames the edit leaves alone are drawn exactly as
    the original's; an edited stretch crossing the singularity has one jump at most; every
    drawn triple is the edited rotation."""
    import jax.numpy as jnp

    from jaxik import quat
    from jaxik.viz import continuous_euler

    t = np.linspace(0.0, 1.0, 200)
    before = np.stack([0.4 * np.sin(3 * t), 0.9 * np.sin(np.pi * t), 0.3 * t], axis=-1)
    bump = np.where((t > 0.3) & (t < 0.7), np.sin(np.pi * (t - 0.3) / 0.4) ** 2, 0.0)
    after = before + bump[:, None] * np.array([0.5, 1.2, -0.4])  # pitch past 90 degrees
    qb, qa = quat.from_euler(jnp.asarray(before), "zyx"), quat.from_euler(jnp.asarray(after), "zyx")
    eb = continuous_euler(quat.to_euler(qb, "zyx"))
    same = np.abs(np.sum(np.asarray(qb) * np.asarray(qa), axis=-1)) > 1.0 - 1e-9
    assert same.sum() > 100 and (~same).sum() > 50
    ea = continuous_euler(quat.to_euler(qa, "zyx"), anchor=eb, same=same)
    np.testing.assert_array_equal(ea[same], eb[same])
    jumps = np.abs(np.diff(ea, axis=0)).max(-1) > np.deg2rad(20)
    assert jumps.sum() <= 1
    back = np.asarray(quat.from_euler(jnp.asarray(ea), "zyx"))
    ok = np.minimum(np.abs(back - np.asarray(qa)).max(-1), np.abs(back + np.asarray(qa)).max(-1))
    assert ok.max() < 1e-9
