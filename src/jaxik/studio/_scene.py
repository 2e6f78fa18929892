"""The studio's 3D scene in viser: ground grid, skinned meshes, bones, joints, ghost, gizmo.

It draws what `Document.display` returns and turns clicks into a bone choice; it holds no
document state of its own.
"""

from __future__ import annotations

import numpy as np
import trimesh

from ..rootframe import moving_root
from ._document import Document
from ._model import Display

__all__ = ["Scene", "nearest_joint", "timeline_strip"]

UP = {0: "+x", 1: "+y", 2: "+z"}
PLANE = {0: "yz", 1: "xz", 2: "xy"}  # the grid's plane for each up axis
BONE = (235, 235, 235)
JOINT = (250, 250, 250)
SELECTED = (255, 200, 40)
LOCKED = (230, 40, 40)
ROT_LOCKED = (170, 60, 220)  # a rotation-only lock: it moves with its parents
GAP = (255, 30, 30)  # a target out of reach, and the line from where the bone got to
KEY = (60, 140, 255)
TARGET = (255, 120, 20)
GHOST = (120, 160, 255)
SKIN = (170, 185, 205)


def nearest_joint(positions: np.ndarray, origin, direction, radius: float) -> int | None:
    """The joint nearest the ray `origin + t direction` (t > 0), if it passes within
    `radius` of one; clicking near a joint, through the mesh, selects it."""
    d = np.asarray(direction, np.float64)
    d = d / max(np.linalg.norm(d), 1e-12)
    rel = positions - np.asarray(origin, np.float64)
    t = rel @ d
    dist = np.linalg.norm(rel - t[:, None] * d, axis=-1)
    dist[t <= 0] = np.inf
    k = int(np.argmin(dist))
    return k if dist[k] <= radius else None


def timeline_strip(markers, frame: int, num_frames: int, width: int = 480) -> np.ndarray:
    """The timeline as a picture `(24, width, 3)`: targets orange, keys blue, the current
    frame white."""
    img = np.full((24, width, 3), 60, np.uint8)
    img[10:14] = 110

    def x(f):
        return int(round(f / max(num_frames - 1, 1) * (width - 1)))

    for m in markers:
        c = x(m.frame)
        if m.kind == "target":
            img[2:12, max(c - 2, 0) : c + 3] = TARGET
        else:
            img[12:22, max(c - 2, 0) : c + 3] = KEY
    c = x(frame)
    img[:, max(c - 1, 0) : c + 1] = 255
    return img


def _children(doc: Document, frame) -> np.ndarray:
    """The bones drawn as a segment from their parent: every bone below the moving root
    (`frame`; a static bone at the origin above the pelvis is no limb, and its line would
    cross the scene)."""
    parents = np.asarray(doc.skeleton.parents)
    body = np.zeros(len(parents), bool)
    body[list(frame.bones[1:])] = True
    return np.nonzero(body & (parents >= 0))[0]


def _segments(doc: Document, positions: np.ndarray, child: np.ndarray) -> np.ndarray:
    parents = np.asarray(doc.skeleton.parents)
    return np.stack([positions[parents[child]], positions[child]], axis=1).astype(np.float32)


class Scene:
    """The viser scene nodes of one document; `build` after a file opens, `draw` per change."""

    def __init__(self, server, on_pick):
        self.server = server
        self.on_pick = on_pick  # called with a bone index
        self.nodes: list = []
        self.meshes: list = []
        self.gizmo = None
        self.dragging = False
        self.drag_frame: int | None = None  # the frame a drag began at
        self.follow = True
        self._look = np.zeros(3)  # what the camera follows, from the moving root
        self.show_mesh = True
        self.show_ghost = False
        self.ik = True

    def build(self, doc: Document, on_gizmo) -> None:
        """Create every node for `doc`'s character (removing the previous file's)."""
        for node in self.nodes:
            node.remove()
        self.nodes, self.meshes = [], []
        scene = self.server.scene
        up = doc.up
        h = up.height if np.isfinite(up.height) and up.height > 0 else 1.0
        self.height = h
        scene.set_up_direction(UP[up.axis])
        world = doc.display()
        # the floor lies under the moving root's path, wherever the file's origin is
        frame = moving_root(doc.skeleton, doc.motion)
        self.child = _children(doc, frame)
        root = np.asarray(frame.reduce(doc.motion).pose.root_position, np.float64)
        center = np.median(root, axis=0)
        center[up.axis] = up.floor
        travel = np.ptp(np.delete(root, up.axis, axis=1), axis=0).max()
        self.follow = bool(travel > 0.5 * h)  # a clip that travels: the camera follows it
        self.root_bone = frame.bone
        self._look = np.zeros(3)
        span = 6 * h  # the grid moves with the character, so it need not cover the path
        self.grid = scene.add_grid(
            "/ground",
            width=span,
            height=span,
            plane=PLANE[up.axis],
            cell_size=h / 10,
            section_size=h / 2,
            position=tuple(center),
            infinite_grid=False,
            fade_distance=2.0 * span,  # in scene units: a centimetre rig fades at 100
        )
        self.nodes.append(self.grid)
        for k, (mesh, verts) in enumerate(zip(doc.meshes, world.vertices, strict=True)):
            node = scene.add_mesh_simple(
                f"/character/mesh{k}",
                verts.astype(np.float32),
                np.asarray(mesh.faces, np.uint32),
                color=SKIN,
                opacity=0.4,
                side="double",
            )
            node.on_click(self._clicked)
            self.meshes.append(node)
        self.nodes += self.meshes
        self.bones = scene.add_line_segments(
            "/character/bones",
            _segments(doc, world.positions, self.child),
            BONE,
            thickness=0.012 * h,
        )
        ball = trimesh.creation.icosphere(subdivisions=1, radius=0.03 * h)
        n = doc.skeleton.num_bones
        self.joints = scene.add_batched_meshes_simple(
            "/character/joints",
            np.asarray(ball.vertices, np.float32),
            np.asarray(ball.faces, np.uint32),
            batched_wxyzs=np.tile([1.0, 0, 0, 0], (n, 1)),
            batched_positions=world.positions.astype(np.float32),
            batched_colors=np.tile(JOINT, (n, 1)).astype(np.uint8),
            batched_scales=np.ones(n, np.float32),
            lod="off",
        )
        self.joints.on_click(self._clicked)
        self.ghost = scene.add_line_segments(
            "/ghost",
            _segments(doc, world.positions, self.child),
            GHOST,
            thickness=0.008 * h,
            visible=False,
        )
        mark = trimesh.creation.icosphere(subdivisions=1, radius=0.035 * h)

        def marks(name, colour):  # a batch of target markers, none at first
            return scene.add_batched_meshes_simple(
                name,
                np.asarray(mark.vertices, np.float32),
                np.asarray(mark.faces, np.uint32),
                batched_wxyzs=np.zeros((0, 4), np.float32),
                batched_positions=np.zeros((0, 3), np.float32),
                batched_colors=colour,
                lod="off",
            )

        self.targets = marks("/targets", TARGET)
        self.gap_lines = scene.add_line_segments(
            "/gaps", np.zeros((1, 2, 3), np.float32), GAP, thickness=0.01 * h, visible=False
        )
        self.gap_marks = marks("/gap_targets", GAP)
        self.gap_label = scene.add_label("/gap_label", "", visible=False)
        self.nodes += [self.gap_lines, self.gap_marks, self.gap_label]
        self.gizmo = scene.add_transform_controls(
            "/gizmo", scale=0.25 * h, depth_test=False, visible=False
        )
        self.gizmo.on_update(lambda event: self._gizmo_event(event, on_gizmo))
        self.nodes += [self.bones, self.joints, self.ghost, self.targets, self.gizmo]
        self.doc = doc
        self._aim(doc, world.positions, h)

    def _aim(self, doc: Document, positions: np.ndarray, h: float) -> None:
        """Frame the character from the front-side, for new tabs and every open tab."""
        up = doc.up.axis
        look = positions.mean(axis=0)
        side = np.zeros(3)
        side[(up + 1) % 3], side[(up + 2) % 3] = 1.0, 1.0
        eye = look + 1.8 * h * side / np.linalg.norm(side)
        eye[up] += 0.6 * h
        cams = [self.server.initial_camera] + [c.camera for c in self.server.get_clients().values()]
        for cam in cams:
            cam.near, cam.far = 0.01 * h, 200.0 * h
            cam.position = tuple(eye)  # carries the look-at point: set it after
            cam.look_at = tuple(look)

    def frame_bone(self, bone: int) -> None:
        """Aim every open tab's camera at `bone`, close enough to see the limb around it
        (following the character then keeps the bone's place in the view)."""
        if not hasattr(self, "last"):
            return
        at = self.last.positions[bone]
        self._look = np.asarray(at, np.float64) - self.last.positions[self.root_bone]
        for client in self.server.get_clients().values():
            cam = client.camera
            away = np.asarray(cam.position) - np.asarray(cam.look_at)
            away = away / max(np.linalg.norm(away), 1e-12) * 0.8 * self.height
            cam.position = tuple(float(x) for x in at + away)  # carries the look-at point
            cam.look_at = tuple(float(x) for x in at)

    def _follow(self, display: Display) -> None:
        """Keep the floor under the feet, and with `follow` every tab's camera on the
        character: it looks at the moving root (or the bone framed last), from where the user
        put it relative to that point."""
        up = self.doc.up.axis
        root = np.asarray(display.positions[self.root_bone], np.float64)
        ground = root.copy()
        ground[up] = self.doc.up.floor
        self.grid.position = tuple(float(x) for x in ground)
        if not self.follow:
            return
        look = root + self._look
        for client in self.server.get_clients().values():
            cam = client.camera
            old = np.asarray(cam.look_at, np.float64)
            if np.allclose(old, look):
                continue
            # moving the position carries the look-at point with it (viser's camera)
            cam.position = tuple(float(x) for x in np.asarray(cam.position) + look - old)

    def _gizmo_event(self, event, on_gizmo) -> None:
        """The gizmo's drag phases: while it is held, `draw` leaves it where the pointer is,
        and the drag keeps the frame it began at."""
        phase = getattr(event, "phase", "update")
        if phase == "start" or not self.dragging:
            self.drag_frame = self.doc.frame
        if phase == "start":
            self.dragging = True
        elif phase == "end":
            self.dragging = False
        on_gizmo(event, phase == "end")
        if phase == "end":
            self.drag_frame = None

    def _clicked(self, event) -> None:
        self.click(event.ray_origin, event.ray_direction)

    def click(self, origin, direction) -> int | None:
        """A click along the ray `origin + t direction` (from the browser's camera): picks
        the joint the ray passes nearest, within 8 % of the height; returns it (or None)."""
        if not hasattr(self, "last"):
            return None
        k = nearest_joint(self.last.positions, origin, direction, 0.08 * self.height)
        if k is not None:
            self.on_pick(k)
        return k

    def set_mode(self, ik: bool) -> None:
        """IK moves the bone (translation handles), FK turns the joint (rotation rings)."""
        self.ik = ik
        if self.gizmo is None:
            return
        self.gizmo.disable_rotations = ik
        self.gizmo.disable_axes = not ik
        self.gizmo.disable_sliders = not ik

    def draw(self, doc: Document, display: Display, *, move_gizmo: bool = True) -> None:
        """Send one frame: meshes, bones, joints (selected yellow, locked red), the frame's
        targets, the ghost of the original motion and the gizmo at the selected bone."""
        self.last = display
        sk = doc.skeleton
        colors = np.tile(JOINT, (sk.num_bones, 1)).astype(np.uint8)
        scales = np.ones(sk.num_bones, np.float32)
        for names, color in ((doc.locks, LOCKED), (doc.rot_locks, ROT_LOCKED)):
            for name in names:
                colors[sk.index(name)] = color
                scales[sk.index(name)] = 1.5
        if doc.selection is not None:
            colors[sk.index(doc.selection)] = SELECTED
            scales[sk.index(doc.selection)] = 1.8  # out of the body, so it shows
        seg = _segments(doc, display.positions, self.child)
        seg_colors = np.tile(np.asarray(BONE, np.uint8), (len(seg), 2, 1))
        locked = np.isin(self.child, [sk.index(b) for b in doc.locks])
        seg_colors[locked] = LOCKED
        seg_colors[np.isin(self.child, [sk.index(b) for b in doc.rot_locks])] = ROT_LOCKED
        gaps = display.gaps
        short = {g[0] for g in gaps}
        here = [t for t in doc.targets if t.frame == display.frame and t.bone not in short]
        with self.server.atomic():
            self._follow(display)
            self.gap_lines.visible = self.gap_label.visible = bool(gaps)
            self.gap_marks.batched_positions = np.asarray([g[1] for g in gaps], np.float32).reshape(
                -1, 3
            )
            self.gap_marks.batched_wxyzs = np.tile([1.0, 0, 0, 0], (len(gaps), 1)).astype(
                np.float32
            )
            if gaps:
                self.gap_lines.points = np.asarray(
                    [[g[2], g[1]] for g in gaps], np.float32
                ).reshape(-1, 2, 3)
                self.gap_label.text = "; ".join(f"{g[0]} out of reach: {g[3]:.4g}" for g in gaps)
                # beside the bone, where the camera looks (the target may be far out)
                self.gap_label.position = tuple(float(x) for x in gaps[0][2])
            for node, verts in zip(self.meshes, display.vertices, strict=True):
                node.vertices = verts.astype(np.float32)
                node.visible = self.show_mesh
            self.bones.points = seg
            self.bones.colors = seg_colors
            self.joints.batched_positions = display.positions.astype(np.float32)
            self.joints.batched_colors = colors
            self.joints.batched_scales = scales
            self.targets.batched_positions = np.asarray(
                [t.position for t in here], np.float32
            ).reshape(-1, 3)
            self.targets.batched_wxyzs = np.tile([1.0, 0, 0, 0], (len(here), 1)).astype(np.float32)
            self.ghost.visible = self.show_ghost
            if self.show_ghost:
                ghost = doc.display(display.frame, ghost=True)
                self.ghost.points = _segments(doc, ghost.positions, self.child)
            if doc.selection is None:
                self.gizmo.visible = False
            elif move_gizmo and not self.dragging:
                b = sk.index(doc.selection)
                self.gizmo.position = tuple(float(x) for x in display.positions[b])
                # IK moves along the world axes; FK turns about the joint's own
                self.gizmo.wxyz = (
                    (1.0, 0.0, 0.0, 0.0)
                    if self.ik
                    else tuple(float(x) for x in display.rotations[b])
                )
                self.gizmo.visible = doc.selection not in doc.locks | doc.rot_locks
