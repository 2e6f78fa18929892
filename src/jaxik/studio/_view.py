"""The studio's panels in viser, and the glue: GUI events become `Document` actions, every
document change redraws the scene and refreshes the panels.

viser's scene and GUI are shared by every connected browser tab, so two tabs show one
document. GUI callbacks run on viser's worker threads; the document serialises actions, and
gizmo drags are coalesced (only the newest position waiting is solved), so a slow frame never
builds a queue behind the pointer.
"""

from __future__ import annotations

import collections
import json
import threading
import time
import traceback
from pathlib import Path

import numpy as np

from .. import quat
from .._atomic import atomic_write
from .._cache import CompileNotice
from ._document import Document
from ._files import UPLOAD_LIMIT, export, read_upload
from ._model import StudioError
from ._scene import Scene, timeline_strip
from ._warm import Warmer

__all__ = ["StudioView"]

MODES = ("IK: move the bone", "FK: rotate the joint")
NONE = "(no bone)"


def _from_user(event) -> bool:
    """GUI callbacks also fire when the server sets a value; only a browser's event is a
    user action."""
    return getattr(event, "client", None) is not None


class StudioView:
    """Panels and scene over one document. `out_dir` receives exports; `state_file`, when
    given, is rewritten (atomically) with `Document.state()` after every change."""

    def __init__(
        self,
        server,
        doc: Document,
        out_dir: str | Path,
        *,
        upload_limit: int = UPLOAD_LIMIT,
        state_file: str | Path | None = None,
    ):
        self.server = server
        self.doc = doc
        self.out_dir = Path(out_dir)
        self.upload_limit = int(upload_limit)
        self.state_file = None if state_file is None else Path(state_file)
        self.note = "starting"
        self.error = ""
        self.compiling = ""  # what XLA compiles for the running apply, while it does
        self.warmer = Warmer(doc, self._note)  # the background compiles
        self._playing = False
        self._drag_lock = threading.Lock()
        self._drag_next = None
        self._drag_busy = False
        self._layers_shown = None
        self._layer_handles: list = []
        self._curves_of = None
        self._player = None
        self._strip_key = None
        self._markers: dict = {}
        self.drag_seconds: collections.deque = collections.deque(maxlen=10000)
        self.scene = Scene(server, self._pick)
        self._build_gui()
        self._limit_uploads()
        self.scene.build(doc, self._gizmo)
        self.scene.set_mode(True)
        doc.subscribe(self._changed)
        self._refresh("file")

    # -- panels -------------------------------------------------------------------------------

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.set_panel_label("jaxik studio")
        self.status = gui.add_markdown("")
        self.undo = gui.add_button("Undo", disabled=True)
        self.redo = gui.add_button("Redo", disabled=True)
        self.undo.on_click(self._guarded(lambda e: self.doc.undo()))
        self.redo.on_click(self._guarded(lambda e: self.doc.redo()))
        with gui.add_folder("Timeline"):
            self.frame = gui.add_slider("Frame", 0, 1, 1, 0)
            self.play = gui.add_button("Play")
            self.ghost = gui.add_checkbox("Ghost of the original", False)
            self.mesh = gui.add_checkbox("Mesh", True)
            self.follow = gui.add_checkbox("Follow the character", True)
            self.frame_bone = gui.add_button("Frame the selected bone")
            self.strip = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="Markers")
            self.marker = gui.add_dropdown("Marker", (NONE,), initial_value=NONE)
            self.marker_to = gui.add_number("Move the marker to frame", 0, min=0, step=1)
            self.marker_go = gui.add_button("Go to the marker")
            self.marker_move = gui.add_button("Move the marker")
            self.marker_delete = gui.add_button("Delete the marker")
            self.animation = gui.add_dropdown("Animation", (NONE,), initial_value=NONE)
        self.follow.on_update(self._guarded(lambda e: self._follow(e.target.value)))
        self.frame_bone.on_click(self._guarded(lambda e: self._frame_selected()))
        self.marker_go.on_click(self._guarded(lambda e: self._marker_action("go")))
        self.marker_move.on_click(self._guarded(lambda e: self._marker_action("move")))
        self.marker_delete.on_click(self._guarded(lambda e: self._marker_action("delete")))
        self.animation.on_update(self._guarded(self._animation_chosen))
        self.frame.on_update(self._guarded(self._frame_moved))
        self.play.on_click(self._guarded(lambda e: self._toggle_play()))
        self.ghost.on_update(self._guarded(lambda e: self._show(ghost=self.ghost.value)))
        self.mesh.on_update(self._guarded(lambda e: self._show(mesh=self.mesh.value)))
        with gui.add_folder("Bone"):
            self.bone = gui.add_dropdown("Bone", (NONE,), initial_value=NONE)
            self.mode = gui.add_dropdown("Mode", MODES, initial_value=MODES[0])
            self.lock = gui.add_button("Lock", disabled=True)
            self.rot_lock = gui.add_button("Lock rotation only", disabled=True)
            self.locks = gui.add_markdown("")
        self.bone.on_update(self._guarded(self._bone_chosen))
        self.mode.on_update(self._guarded(lambda e: self._mode_changed()))
        self.lock.on_click(self._guarded(lambda e: self.doc.toggle_lock()))
        self.rot_lock.on_click(self._guarded(lambda e: self.doc.toggle_lock(kind="rotation")))
        with gui.add_folder("IK"):
            self.target = gui.add_vector3("Target", (0.0, 0.0, 0.0), step=0.01, disabled=True)
            self.window = gui.add_number("Window (frames each side)", 0, min=0, step=1)
            self.ease = gui.add_number("Ease (s)", 0.5, min=0.0, step=0.05)
            self.contacts = gui.add_checkbox("Feet stay on their contacts", True)
            self.remove = gui.add_button("Remove target", disabled=True)
            self.apply = gui.add_button("Apply to the clip", disabled=True, color="green")
            self.target_list = gui.add_markdown("")
        self.target.on_update(self._guarded(self._target_typed))
        self.window.on_update(self._guarded(self._timing))
        self.ease.on_update(self._guarded(self._timing))
        self.contacts.on_update(
            self._guarded(lambda e: _from_user(e) and self.doc.set_keep_contacts(e.target.value))
        )
        self.remove.on_click(self._guarded(lambda e: self.doc.remove_target()))
        self.apply.on_click(self._guarded(lambda e: self.apply_clip()))
        with gui.add_folder("Edit curves", expand_by_default=False):
            self.curves = gui.add_image(np.zeros((8, 8, 3), np.uint8), visible=False)
            self.report = gui.add_markdown("Apply an IK edit to see its curves.")
        with gui.add_folder("FK"):
            self.angles = [gui.add_slider(f"{a} rotation", -180.0, 180.0, 0.5, 0.0) for a in "XYZ"]
            self.key = gui.add_button("Key", disabled=True)
            self.take_from = gui.add_number("Take keys from frame", 0, min=0, step=1)
            self.take_to = gui.add_number("to frame", 1, min=1, step=1)
            self.take_every = gui.add_number("every", 10, min=1, step=1)
            self.take_at = gui.add_number("landing at frame", 0, min=0, step=1)
            self.take_sub = gui.add_checkbox("Only the bone and its children", True)
            self.take = gui.add_button("Take keys from the loaded motion")
            self.take_file = gui.add_upload_button("Take keys from a file", mime_type="*/*")
        for s in self.angles:
            s.on_update(self._guarded(self._angle_moved))
        self.key.on_click(self._guarded(lambda e: self.doc.key()))
        self.take.on_click(self._guarded(lambda e: self._take_keys()))
        self.take_file.on_upload(self._guarded(lambda e: self._upload(e, "keys")))
        with gui.add_folder("Layers"):
            self.layer_box = gui.add_folder("Layers over the base motion")
        with gui.add_folder("File"):
            self.open = gui.add_upload_button("Open a character (.bvh .glb .gltf .ikf)")
            self.add_layer = gui.add_upload_button("Add a layer (.json .npz)")
            self.export_name = gui.add_text("Export name", "motion")
            self.exports = {
                kind: gui.add_button(f"Export {label}")
                for kind, label in (
                    ("bvh", "BVH"),
                    ("glb", "GLB"),
                    ("ikf", ".ikf (+ .ikm)"),
                    ("layers", "layers (.json)"),
                )
            }
            self.out_note = gui.add_markdown(f"Exports go to `{self.out_dir.resolve()}`")
        self.open.on_upload(self._guarded(lambda e: self._upload(e, "open")))
        self.add_layer.on_upload(self._guarded(lambda e: self._upload(e, "layer")))
        for kind, button in self.exports.items():
            button.on_click(self._guarded(lambda e, kind=kind: self._export(kind)))

    # -- errors -------------------------------------------------------------------------------

    def _guarded(self, fn):
        """A callback whose user errors show in the status panel and as a notification."""

        def run(event):
            if _from_user(event):
                self.error = ""  # a new action: the last one's error no longer applies
            try:
                fn(event)
            except (StudioError, ValueError) as e:
                self._fail(str(e), getattr(event, "client", None))
                self._restore()
            except Exception as e:  # a bug: keep the studio alive and say what happened
                traceback.print_exc()
                self._fail(f"internal error: {type(e).__name__}: {e}", None)

        return run

    def _restore(self) -> None:
        """A refused value goes back to the document's in its box (frame, target, timing)."""
        try:
            self._panels()
            marker = self._markers.get(self.marker.value)
            self.marker_to.value = marker.frame if marker is not None else self.doc.frame
        except Exception:  # a drawing bug must not hide the refusal
            traceback.print_exc()

    def _limit_uploads(self) -> None:
        """Refuse an upload over the limit from its declared size, before any of it is kept:
        viser then drops its parts as they come."""
        gui = self.server.gui
        states = getattr(gui, "_current_file_upload_states", None)
        iface = getattr(gui, "_websock_interface", None)
        if states is None or iface is None:
            return
        import importlib

        # viser has no public hook on an upload's first message (its declared size)
        messages = importlib.import_module("viser._messages")

        def start(client_id, message) -> None:
            if message.size_bytes <= self.upload_limit:
                return
            states.pop(message.transfer_uuid, None)
            # the browser's button waits for the transfer to end: say it has (its parts are
            # then dropped as they come, the transfer being unknown)
            iface.queue_message(
                messages.FileTransferPartAck(
                    source_component_uuid=message.source_component_uuid,
                    transfer_uuid=message.transfer_uuid,
                    transferred_bytes=message.size_bytes,
                    total_bytes=message.size_bytes,
                )
            )
            mb = message.size_bytes / 2**20
            text = (
                f"{message.filename} is {mb:.1f} MB; uploads are limited to "
                f"{self.upload_limit / 2**20:.0f} MB (open large files by path: jaxik studio FILE)"
            )
            client = self.server.get_clients().get(client_id)
            self._fail(text, client)

        iface.register_handler(messages.FileTransferStartUpload, start)

    def _fail(self, text: str, client) -> None:
        self.error = " ".join(text.split())
        self.show_status()
        for c in [client] if client is not None else self.server.get_clients().values():
            c.add_notification("jaxik studio", self.error, color="red", auto_close_seconds=8)

    # -- events ---------------------------------------------------------------------------------

    def _pick(self, bone: int) -> None:
        self._guarded(lambda e: self.doc.select(bone))(None)

    def _bone_chosen(self, event) -> None:
        if not _from_user(event):
            return
        name = self._bone_names.get(self.bone.value)
        self.doc.select(name)

    def _frame_moved(self, event) -> None:
        if _from_user(event):
            self.doc.set_frame(int(self.frame.value))

    def _mode_changed(self) -> None:
        self.scene.set_mode(self.mode.value == MODES[0])
        self._redraw()

    def _show(self, *, ghost=None, mesh=None) -> None:
        if ghost is not None:
            self.scene.show_ghost = bool(ghost)
        if mesh is not None:
            self.scene.show_mesh = bool(mesh)
        self._redraw()

    def _target_typed(self, event) -> None:
        if _from_user(event) and self.doc.selection is not None:
            self.doc.set_target(self.target.value, **self._timing_values())

    def _timing_values(self) -> dict:
        return {"window": int(self.window.value), "ease": float(self.ease.value)}

    def _timing(self, event) -> None:
        doc = self.doc
        if not _from_user(event) or doc.selection is None:
            return
        if any(t.bone == doc.selection and t.frame == doc.frame for t in doc.targets):
            v = self._timing_values()
            doc.set_timing(v["window"], v["ease"])

    def _angle_moved(self, event) -> None:
        if _from_user(event) and self.doc.selection is not None:
            self.doc.rotate([s.value for s in self.angles], degrees=True)

    def _gizmo(self, event, end: bool) -> None:
        if event.client is not None:
            self.drag(tuple(event.target.position), tuple(event.target.wxyz), end=end)

    def drag(self, position, wxyz=(1.0, 0.0, 0.0, 0.0), *, end: bool = False) -> None:
        """A gizmo update of the selected bone: in IK mode re-solve the frame with the bone
        at `position`, in FK mode turn the joint to world rotation `wxyz`; `end` closes the
        drag's undo step. Only the newest update waiting is processed, so updates arriving
        faster than they are solved are dropped rather than queued."""
        if self.doc.selection is None:
            return
        with self._drag_lock:
            # an end waiting is never dropped: the newer update closes the drag instead
            ended = end or (self._drag_next is not None and self._drag_next[2])
            self._drag_next = (position, wxyz, ended)
            if self._drag_busy:
                return
            self._drag_busy = True
        try:
            while True:
                with self._drag_lock:
                    job, self._drag_next = self._drag_next, None
                    if job is None:
                        self._drag_busy = False
                        return
                t0 = time.perf_counter()
                self._guarded(lambda e, job=job: self._drag_to(*job))(None)
                # the server's share of a drag: update received -> pose sent
                self.drag_seconds.append(time.perf_counter() - t0)
        finally:
            with self._drag_lock:
                self._drag_busy = False

    def _drag_to(self, position, wxyz, end: bool) -> None:
        doc = self.doc
        if self.mode.value == MODES[0]:
            # the frame where the drag began, whatever another tab did to the frame since
            frame = self.scene.drag_frame if self.scene.drag_frame is not None else doc.frame
            doc.set_target(position, drag=True, frame=frame, **self._timing_values())
        else:
            sk = doc.skeleton
            b = sk.index(doc.selection)
            p = sk.parents[b]
            parent = self.scene.last.rotations[p] if p >= 0 else np.array([1.0, 0, 0, 0])
            local = quat.multiply(quat.conjugate(parent), np.asarray(wxyz))
            doc.rotate(np.asarray(local))
        if end:
            doc.end_drag()
            self.warmer.structure()

    def _follow(self, on: bool) -> None:
        self.scene.follow = bool(on)
        self._redraw()

    def _frame_selected(self) -> None:
        doc = self.doc
        if doc.selection is None:
            raise StudioError("select a bone first")
        self.scene.frame_bone(doc.skeleton.index(doc.selection))

    def _marker_action(self, action: str) -> None:
        doc = self.doc
        marker = self._markers.get(self.marker.value)
        if marker is None:
            raise StudioError("choose a marker first")
        if action == "go":
            doc.set_frame(marker.frame)
        elif action == "move":
            doc.move_marker(marker, int(self.marker_to.value))
        else:
            doc.delete_marker(marker)

    def _animation_chosen(self, event) -> None:
        if _from_user(event) and self.animation.value in self.doc.animations:
            self.doc.set_animation(self.animation.value)

    def _toggle_play(self) -> None:
        with self._drag_lock:  # two quick clicks start one player
            if self._playing:
                self._playing = False
                return
            if self._player is not None and self._player.is_alive():
                return
            self._playing = True
            self._player = threading.Thread(target=self._play_loop, daemon=True, name="jaxik-play")
        self.play.label = "Pause"
        self._player.start()

    def _play_loop(self) -> None:
        doc = self.doc
        start, t0 = doc.frame, time.perf_counter()
        try:
            while self._playing:
                f = (start + int((time.perf_counter() - t0) * doc.fps)) % doc.num_frames
                if f != doc.frame:
                    doc.set_frame(f)
                time.sleep(1 / 120)
        finally:
            self._playing = False
            self.play.label = "Play"

    def _take_keys(self) -> None:
        doc = self.doc
        bones = None
        if self.take_sub.value and doc.selection is not None:
            sk = doc.skeleton
            root = sk.index(doc.selection)
            bones = [n for i, n in enumerate(sk.names) if i == root or root in sk.ancestors(i)]
        a = int(self.take_from.value)
        b = min(int(self.take_to.value), doc.num_frames)
        layer = doc.take_keys(
            frames=(a, b), every=int(self.take_every.value), at=int(self.take_at.value), bones=bones
        )
        self._say(f"{layer.name}: keys of frames {a}:{b}")

    def _upload(self, event, purpose: str) -> None:
        if not _from_user(event):
            return
        f = event.target.value
        self._say(read_upload(self.doc, purpose, f.name, f.content, self.upload_limit))

    def _export(self, kind: str) -> None:
        paths = export(self.doc, kind, self.out_dir, self.export_name.value)
        self._say("wrote " + ", ".join(p.name for p in paths))

    def apply_clip(self) -> None:
        """What the Apply button does: the document's apply, with the status line saying so
        while it runs and never left saying it after."""
        self.apply.disabled = True
        if self.warmer.busy():
            # it compiles what this apply runs: two compilations of one program on two cores
            # take as long as one after the other, and the second one is wasted
            self._say("applying the edit to the clip (waiting for the background compile)")
            self.warmer.wait()
        self._say("applying the edit to the clip")
        done = False
        try:
            # the compile's ticks go to their own line: the document's message is the apply's
            with CompileNotice("the edit for this rig", say=self._compile_line):
                self.doc.apply()
            self._say(self.doc.message)
            done = True
        finally:
            self.compiling = ""
            self.apply.disabled = not self.doc.targets
            if not done:  # the error says what happened; "applying" is over
                self.doc.message = ""
            self.show_status()
        self.ghost.value = True  # the result with the original as a ghost

    def _curves(self) -> None:
        """The joint-angle and displacement curves of the last apply (the paper's Figs. 11-12)."""
        applied = self.doc.last_apply
        if applied is None:
            return
        from ..viz import figure_rgb, plot_edit_curves

        after = applied.result.motion
        fig = plot_edit_curves(
            self.doc.skeleton, applied.before, after, applied.result, applied.bones, applied.frame
        )
        self.curves.image = figure_rgb(fig)
        self.curves.visible = True
        self.report.content = applied.result.report.constraint_table()
        self._curves_of = applied

    def _say(self, text: str) -> None:
        self.error = ""
        self.doc.message = text
        self.show_status()

    def _compile_line(self, text: str) -> None:
        self.compiling = text
        self.show_status()

    # -- refresh --------------------------------------------------------------------------------

    def _changed(self, what: str) -> None:
        try:
            self._refresh(what)
        except Exception:  # a drawing bug must not break the action that caused it
            traceback.print_exc()

    def _refresh(self, what: str) -> None:
        doc = self.doc
        if what == "edit" and doc.history.merge is None:  # not in the middle of a drag
            self.warmer.structure()
        if what == "file":
            self.scene.build(doc, self._gizmo)
            self.scene.set_mode(self.mode.value == MODES[0])
            sk = doc.skeleton
            depth = [0] * sk.num_bones
            for i, p in enumerate(sk.parents):
                depth[i] = depth[p] + 1 if p >= 0 else 0
            labels = ["· " * d + n for d, n in zip(depth, sk.names, strict=True)]
            self._bone_names = {NONE: None, **dict(zip(labels, sk.names, strict=True))}
            self._bone_labels = {n: lab for lab, n in self._bone_names.items()}
            self.bone.options = tuple(self._bone_names)
            self.frame.max = max(1, doc.num_frames - 1)
            self.take_to.value = doc.num_frames
            self._layers_shown = None
            names = doc.animations or (NONE,)
            self.animation.options = names
            self.animation.value = doc.animation or NONE
            self.animation.visible = len(doc.animations) > 1
            self.follow.value = self.scene.follow
        self._panels()  # ends with the status, which rewrites the state file
        self._redraw()

    def _write_state(self) -> None:
        if self.state_file is not None:
            state = {**self.doc.state(), "note": self.note, "error": self.error}
            state["height"] = self.doc.up.height
            shown = getattr(self.scene, "last", None)
            if shown is not None:  # what the scene last drew: tests compare it with Apply's
                state["shown"] = {
                    "frame": shown.frame,
                    "solved": shown.solved,
                    "positions": np.asarray(shown.positions, np.float64).tolist(),
                    "gaps": [[g[0], g[3]] for g in shown.gaps],
                }
            atomic_write(self.state_file, json.dumps(state, indent=1).encode())

    def _redraw(self) -> None:
        doc = self.doc
        with doc.locked():
            self.scene.draw(doc, doc.display())
        self._write_state()

    def _panels(self) -> None:
        doc = self.doc
        sel = doc.selection
        self.frame.value = doc.frame
        self.bone.value = self._bone_labels.get(sel, NONE)
        self.undo.disabled = not doc.history.undo_steps
        self.redo.disabled = not doc.history.redo_steps
        self.undo.label = f"Undo {doc.history.next_undo}" if doc.history.undo_steps else "Undo"
        self.lock.disabled = sel is None
        self.lock.label = (
            "Lock" if sel is None else (f"Unlock {sel}" if sel in doc.locks else f"Lock {sel}")
        )
        self.rot_lock.disabled = sel is None
        self.rot_lock.label = (
            "Lock rotation only"
            if sel is None or sel not in doc.rot_locks
            else f"Unlock the rotation of {sel}"
        )
        self.locks.content = (
            "Locked in the world: "
            + (", ".join(sorted(doc.locks)) or "none")
            + "; rotation only: "
            + (", ".join(sorted(doc.rot_locks)) or "none")
        )
        self.contacts.value = doc.keep_contacts
        here = next((t for t in doc.targets if (t.bone, t.frame) == (sel, doc.frame)), None)
        self.target.disabled = sel is None or sel in doc.locks | doc.rot_locks
        if sel is not None:
            pos = here.position if here else doc.display().positions[doc.skeleton.index(sel)]
            self.target.value = tuple(round(float(x), 4) for x in pos)
            order = doc.rotation_order(sel)
            for s, axis, a in zip(self.angles, order, doc.euler(sel), strict=True):
                s.label = f"{axis.upper()} rotation"
                s.value = float(a)  # unrounded: moving one slider sends the others back
        if here is not None:
            self.window.value = here.window
            if here.ease is not None:
                self.ease.value = here.ease
        self.remove.disabled = here is None
        self.apply.disabled = not doc.targets
        self.key.disabled = not doc.pending
        self.target_list.content = "Targets: " + (
            ", ".join(
                f"{t.bone}@{t.frame}" + (f"±{t.window}" if t.window else "") for t in doc.targets
            )
            or "none"
        )
        self._layer_panel()
        self._marker_panel()
        applied = doc.last_apply
        if applied is None and self._curves_of is not None:  # its layer was undone
            self.curves.visible = False
            self.report.content = "Apply an IK edit to see its curves."
            self._curves_of = None
        elif applied is not None and applied is not self._curves_of:
            self._curves()
        self.show_status()

    def _marker_panel(self) -> None:
        """The markers' list and the timeline strip (redrawn only when they or the frame
        change)."""
        doc = self.doc
        marks = doc.markers()
        self._markers = {m.label: m for m in marks}
        options = tuple(self._markers) or (NONE,)
        if tuple(self.marker.options) != options:
            keep = self.marker.value if self.marker.value in options else options[0]
            self.marker.options = options
            self.marker.value = keep
        key = (marks, doc.frame, doc.num_frames)
        if key != self._strip_key:
            self.strip.image = timeline_strip(marks, doc.frame, doc.num_frames)
            self._strip_key = key

    def _layer_panel(self) -> None:
        """The layer rows: rebuilt when layers come or go, otherwise updated in place (so a
        weight slider being dragged is not replaced under the pointer)."""
        doc = self.doc
        shape = tuple((id(lay.layer), lay.name) for lay in doc.layers)
        if self._layers_shown == shape:
            for k, lay in enumerate(doc.layers):
                on, w, _ = self._layer_handles[3 * k : 3 * k + 3]
                on.value, w.value = lay.enabled, lay.weight
            return
        for h in self._layer_handles:
            h.remove()
        self._layer_handles = []
        with self.layer_box:
            if not doc.layers:
                self._layer_handles.append(self.server.gui.add_markdown("No layers yet."))
            for i, lay in enumerate(doc.layers):
                on = self.server.gui.add_checkbox(f"{i + 1}. {lay.name}", lay.enabled)
                w = self.server.gui.add_slider(f"weight {i + 1}", 0.0, 2.0, 0.05, lay.weight)
                rm = self.server.gui.add_button(f"Delete {lay.name}")
                on.on_update(
                    self._guarded(lambda e, i=i: _from_user(e) and self.doc.toggle_layer(i))
                )
                w.on_update(
                    self._guarded(
                        lambda e, i=i: (
                            _from_user(e)
                            and self.doc.set_layer_weight(i, e.target.value, drag=True)
                        )
                    )
                )
                rm.on_click(self._guarded(lambda e, i=i: self.doc.delete_layer(i)))
                self._layer_handles += [on, w, rm]
        self._layers_shown = shape

    def show_status(self) -> None:
        doc = self.doc
        lines = [
            f"**{Path(doc.source).name}**: {doc.skeleton.num_bones} bones, {doc.num_frames} "
            f"frames at {doc.fps:.4g} fps; up {doc.up.describe()}",
            f"*{self.note}*",
        ]
        if self.compiling:
            lines.append(f"*{self.compiling}*")
        if self.error:
            lines.append(f"**Error:** {self.error}")
        elif doc.message:
            lines.append(doc.message)
        self.status.content = "\n\n".join(lines)
        self._write_state()

    # -- start-up -------------------------------------------------------------------------------

    def warm_up(self, apply: bool = True) -> threading.Thread:
        """Compile in the background (`Warmer.start_up`), with a note in the status panel."""
        return self.warmer.start_up(apply)

    def _note(self, text: str) -> None:
        self.note = text
        self.show_status()
