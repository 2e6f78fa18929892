"""The studio's document: one authoring session as plain Python, testable without a browser.

It holds the character (skeleton, meshes, base motion), the key layers added over the base
motion, the IK targets set at frames, the locked bones, the selection and the current frame,
and an undo/redo history. Every user action is one method; the view layer only renders what
`display` returns and calls these methods. Actions are serialised by one lock, so two
browser tabs editing at once see one consistent document.

What is undoable: every change to layers, targets, locks and keys (one step per action; a
drag's stream of target updates is one step). Selection, the current frame and FK
rotations not yet keyed are view state, as in an animation package: they are not history.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .. import quat
from .. import solvers as ik
from ..editing import DisplacementLayer, Edit, Pin, detect_contacts
from ..ground import Up, estimate_up
from ..mesh import Character, Mesh, capsules
from ..pose import Motion, Pose
from ..rootframe import moving_root
from ._keys import (
    Marker,
    apply_message,
    gaps_of,
    key_pending,
    markers,
    moved_state,
    taken_keys,
)
from ._live import draw, rotation_order
from ._model import Applied, Display, History, Layer, State, StudioError, Target, serialised
from ._solve import FrameSolve, apply_targets, in_effect, solve_at

__all__ = ["Document"]

HISTORY = 100  # undo steps kept: a session of small drags and keys goes back a long way
LOCK_KINDS = {"world": "locks", "rotation": "rot_locks"}


# One lock around each whole action (it reads the state, then commits a new one), so two
# threads acting at once never build on a state that the other has replaced.
@serialised(
    "select set_frame end_drag set_lock toggle_lock set_keep_contacts set_target set_timing "
    "remove_target solve_frame pose_at euler rotate key take_keys toggle_layer "
    "set_layer_weight delete_layer add_layer apply state move_marker delete_marker "
    "set_animation",
    lock="_lock",
)
class Document:
    """One studio session over a character. See the module docstring for what is undoable.

    **Arguments:** `character` (its animation `animation`, by default the first, is the base
    motion; a character without one is edited from its rest pose); `source`, the file it came
    from (for messages and default export names); `history`, undo steps kept.
    """

    def __init__(
        self,
        character: Character,
        source: str = "built-in",
        history: int = HISTORY,
        animation: str | None = None,
    ):
        if history < 1:
            raise ValueError(f"history must be at least 1, got {history}")
        self._lock = threading.RLock()
        self._listeners: list[Callable[[str], None]] = []
        self._history = int(history)
        self._reset(character, source, animation)

    # -- set-up ---------------------------------------------------------------------------

    def _reset(self, character: Character, source: str, animation: str | None = None) -> None:
        sk = character.skeleton
        names = list(character.animations)
        if animation is not None and animation not in names:
            raise StudioError(
                f"{source} has no animation {animation!r} (it has {', '.join(names) or 'none'})"
            )
        self.animation = animation if animation is not None else (names[0] if names else None)
        if character.animations:
            base = character.animations[self.animation]
        else:
            base = Motion(Pose.rest(sk, (1,)), 30.0)
        if base.num_frames == 0:
            raise StudioError(f"{source}: the animation has no frames")
        self.character = character
        self.source = source
        self.skeleton = sk
        self.base = Motion(
            Pose(
                np.asarray(base.pose.root_position, np.float32),
                np.asarray(base.pose.rotations, np.float32),
                None
                if base.pose.translations is None
                else np.asarray(base.pose.translations, np.float32),
            ),
            base.fps,
        )
        self.meshes: tuple[Mesh, ...] = tuple(character.meshes) or (capsules(sk),)
        self.bare = not character.meshes  # the meshes are capsules made here
        self.up: Up = estimate_up(sk, self.base)
        self.root_frame = moving_root(sk, self.base)
        try:
            limbs = ik.guess_limbs(sk)
            self.limb_ends = tuple(sk.names[sk.index(ch[-1])] for ch in limbs.limbs().values())
        except ValueError:
            self.limb_ends = ()
        self._state = State()
        self.history = History(self._history)
        self._motions: dict = {}
        self._contacts: dict = {}
        self._preview: dict = {}
        self.memo: dict = {}  # what the live solve derives from the state (`_solve.py`)
        self.selection: str | None = None
        self.frame = 0
        self.pending: dict[str, tuple[float, float, float, float]] = {}
        self.applied: Applied | None = None
        self.message = ""

    def copy(self) -> Document:
        """A document on the same character and state, without the history (the studio
        compiles an apply on one in the background)."""
        with self._lock:
            new = object.__new__(Document)
            new.__dict__.update(self.__dict__)  # the rig, the state, the frame
            new._lock, new._listeners, new.history = threading.RLock(), [], History(1)
            new._motions, new._contacts = dict(self._motions), dict(self._contacts)
            new._preview, new.memo, new.pending = dict(self._preview), {}, {}
        return new

    @property
    def animations(self) -> tuple[str, ...]:
        """The character's animations by name (the base motion is `animation`)."""
        return tuple(self.character.animations)

    def set_animation(self, name: str) -> None:
        """Edit another animation of the character; like opening a file, this clears the
        history (the layers and targets belong to the motion they were made on)."""
        if name == self.animation:
            return
        self._reset(self.character, self.source, name)
        self._changed("file")

    def open(self, path: str | Path, source: str | None = None) -> None:
        """Replace the session by the character in `path` (.bvh, .glb/.gltf, .ikf [+ .ikm]),
        named `source` in messages and default export names (default: the path).

        The file is read first; a file that cannot be read raises `StudioError` with the
        reader's message and changes nothing. Opening clears the history.
        """
        from ._files import read_character

        character = read_character(path)
        with self._lock:
            self._reset(character, str(path) if source is None else source)
        self._changed("file")

    # -- listeners --------------------------------------------------------------------------

    def subscribe(self, callback: Callable[[str], None]) -> None:
        """Call `callback(what)` after every change; `what` is "file", "edit", "frame",
        "selection", "pose" or "message"."""
        self._listeners.append(callback)

    def _changed(self, what: str) -> None:
        # listeners run holding the lock, so one view refresh never interleaves another's
        with self._lock:
            for cb in list(self._listeners):
                cb(what)

    def locked(self):
        """The document's lock, to read several things as one state (`with doc.locked():`)."""
        return self._lock

    @property
    def last_apply(self) -> Applied | None:
        """The last apply, while its layer is in the document (None after it is undone)."""
        a = self.applied
        if a is None:  # hidden, shown or weighted, it is the same layer: its curves stay
            return None
        return a if any(lay.layer is a.layer.layer for lay in self.layers) else None

    # -- history ------------------------------------------------------------------------------

    def _commit(self, state: State, label: str, merge: object = None) -> None:
        """Make `state` current as one undo step (`merge`: consecutive commits with the same
        key are one step, as a drag's updates are)."""
        with self._lock:
            self.history.push(label, self._state, merge)
            self._state = state
        self._changed("edit")

    def end_drag(self) -> None:
        """Close the current drag: the next update starts a new undo step."""
        self.history.merge = None

    def undo(self) -> str:
        """Undo the last action; returns its label. StudioError when there is nothing to undo."""
        with self._lock:
            label, self._state = self.history.undo(self._state)
            self.pending.clear()
            self.message = f"undid: {label}"
        self._changed("edit")
        return label

    def redo(self) -> str:
        with self._lock:
            label, self._state = self.history.redo(self._state)
            self.message = f"redid: {label}"
        self._changed("edit")
        return label

    # -- what is there ----------------------------------------------------------------------

    @property
    def layers(self) -> tuple[Layer, ...]:
        return self._state.layers

    @property
    def targets(self) -> tuple[Target, ...]:
        return self._state.targets

    @property
    def locks(self) -> frozenset[str]:
        """The world locks: bones held where they are in the world."""
        return self._state.locks

    @property
    def rot_locks(self) -> frozenset[str]:
        """The rotation-only locks: bones whose local rotation is never changed."""
        return self._state.rot_locks

    @property
    def keep_contacts(self) -> bool:
        return self._state.keep_contacts

    @property
    def num_frames(self) -> int:
        return self.base.num_frames

    @property
    def fps(self) -> float:
        return self.base.fps

    def bone_name(self, bone: str | int) -> str:
        """The name of `bone` (a name or an index); StudioError for no such bone."""
        return self._bone(bone)

    def _bone(self, bone: str | int) -> str:
        try:
            return self.skeleton.names[self.skeleton.index(bone)]
        except (ValueError, IndexError, KeyError):
            raise StudioError(f"{self.source} has no bone {bone!r}") from None

    def _frame_index(self, frame: int) -> int:
        f = int(frame)
        if not 0 <= f < self.num_frames:
            raise StudioError(f"frame {frame} is outside the clip (0 to {self.num_frames - 1})")
        return f

    def motion_below(self, index: int | None = None) -> Motion:
        """The base motion with the enabled layers below `index` added (all when `None`)."""
        layers = self._state.layers if index is None else self._state.layers[:index]
        key = tuple(layers)  # holds the layers, so no id in it is reused while cached
        with self._lock:
            if key in self._motions:
                return self._motions[key]
            motion = self.base if not layers else self.motion_below(len(layers) - 1)
            if layers:
                active = layers[-1].active()
                if active is not None:
                    motion = active.apply(motion)
            if len(self._motions) > 64:
                self._motions.clear()
            self._motions[key] = motion
            return motion

    @property
    def motion(self) -> Motion:
        """The current motion: the base with every enabled layer added, in order."""
        return self.motion_below(None)

    def contacts(self, motion: Motion | None = None) -> tuple[Pin, ...]:
        """The foot contacts detected on `motion` (default: the current motion)."""
        motion = self.motion if motion is None else motion
        cached = self._contacts.get(id(motion))
        if cached is None or cached[0] is not motion:  # an id is reused once its motion is gone
            try:
                pins = tuple(detect_contacts(self.skeleton, motion, up_axis=self.up))
            except ValueError:  # no feet to find contacts of
                pins = ()
            self._contacts = {id(motion): (motion, pins)}
        return self._contacts[id(motion)][1]

    # -- view state -------------------------------------------------------------------------

    def select(self, bone: str | int | None) -> None:
        """Select a bone (None clears the selection)."""
        self.selection = None if bone is None else self._bone(bone)
        self._changed("selection")

    def set_frame(self, frame: int) -> None:
        """Go to `frame`; FK rotations not keyed are dropped, as in an animation package."""
        f = self._frame_index(frame)
        if f != self.frame:  # a drag's steps stay one step: they name their frame
            self.frame = f
            self.pending.clear()
        self._changed("frame")

    # -- locks --------------------------------------------------------------------------------

    def set_lock(self, bone: str | int, locked: bool = True, kind: str = "world") -> None:
        """Lock a bone or unlock it. `kind` "world": the bone keeps its world position and
        orientation (through drags and apply, over the edit's window and ease); "rotation":
        only its local rotation is never changed (it moves with its parents)."""
        if kind not in LOCK_KINDS:
            raise StudioError(f"lock kind must be 'world' or 'rotation', got {kind!r}")
        name = self._bone(bone)
        field = LOCK_KINDS[kind]
        locks = set(getattr(self._state, field))
        locks.add(name) if locked else locks.discard(name)
        if frozenset(locks) == getattr(self._state, field):
            return
        other = {"locks": "rot_locks", "rot_locks": "locks"}[field]
        rest = getattr(self._state, other) - ({name} if locked else set())
        word = ("lock" if kind == "world" else "lock the rotation of") if locked else "unlock"
        state = dataclasses.replace(self._state, **{field: frozenset(locks), other: rest})
        self._commit(state, f"{word} {name}")

    def toggle_lock(self, bone: str | int | None = None, kind: str = "world") -> bool:
        """Toggle the lock of `bone` (default: the selection); returns whether it is locked."""
        name = self._bone(self._need_selection(bone))
        on = name in (self.locks if kind == "world" else self.rot_locks)
        self.set_lock(name, not on, kind)
        return not on

    def _need_selection(self, bone):
        if bone is None:
            if self.selection is None:
                raise StudioError("select a bone first")
            return self.selection
        return bone

    def set_keep_contacts(self, on: bool) -> None:
        """Whether the feet stay on their detected contacts (in live IK and in apply)."""
        if bool(on) != self.keep_contacts:
            self._commit(
                dataclasses.replace(self._state, keep_contacts=bool(on)),
                "keep contacts" if on else "free contacts",
            )

    # -- IK mode ------------------------------------------------------------------------------

    def set_target(
        self,
        position: Sequence[float],
        bone: str | int | None = None,
        *,
        window: int | None = None,
        ease: float | None = None,
        drag: bool = False,
        frame: int | None = None,
    ) -> Target:
        """Put `bone` (default: the selection) at world `position` at `frame` (default: the
        current one; a drag passes the frame where it began).

        The frame's pose is re-solved live (whole-body IK, feet on their contacts, locked
        bones untouched). `window` (frames either side) and `ease` (seconds) say how the
        target becomes a `Reach` at apply; they default to the bone's target at this frame,
        else 0 frames and the edit's default ease. `drag=True` folds consecutive updates of
        one bone into one undo step (call `end_drag` when the drag ends).
        """
        name = self._bone(self._need_selection(bone))
        p = tuple(float(x) for x in np.asarray(position, np.float64).reshape(-1))
        if len(p) != 3 or not all(math.isfinite(x) for x in p):
            raise StudioError(f"target for {name} must be 3 finite numbers, got {position!r}")
        if name in self.locks | self.rot_locks:
            raise StudioError(f"{name} is locked: unlock it to move it")
        f = self.frame if frame is None else self._frame_index(frame)
        old = self._target(name, f)
        window = (old.window if old else 0) if window is None else int(window)
        ease = (old.ease if old else None) if ease is None else float(ease)
        if window < 0 or (ease is not None and not (math.isfinite(ease) and ease >= 0)):
            raise StudioError(f"window must be >= 0 frames and ease >= 0 s, got {window}, {ease}")
        t = Target(name, f, p, window, ease)
        rest = tuple(x for x in self.targets if (x.bone, x.frame) != (name, f))
        self._commit(
            dataclasses.replace(self._state, targets=(*rest, t)),
            f"move {name} at frame {f}",
            merge=("drag", name, f) if drag else None,
        )
        return t

    def _target(self, bone: str, frame: int) -> Target | None:
        for t in self.targets:
            if (t.bone, t.frame) == (bone, frame):
                return t
        return None

    def set_timing(self, window: int, ease: float | None, bone: str | int | None = None) -> None:
        """Set the window (frames either side) and ease (seconds) of the target of `bone`
        (default: the selection) at the current frame."""
        name = self._bone(self._need_selection(bone))
        old = self._target(name, self.frame)
        if old is None:
            raise StudioError(f"{name} has no target at frame {self.frame}")
        if int(window) < 0 or (ease is not None and not (math.isfinite(ease) and ease >= 0)):
            raise StudioError(f"window must be >= 0 frames and ease >= 0 s, got {window}, {ease}")
        new = dataclasses.replace(old, window=int(window), ease=ease)
        targets = tuple(new if t == old else t for t in self.targets)
        self._commit(dataclasses.replace(self._state, targets=targets), f"time {name}")

    def remove_target(self, bone: str | int | None = None, frame: int | None = None) -> None:
        """Remove the target of `bone` (default: the selection) at `frame` (default: current)."""
        name = self._bone(self._need_selection(bone))
        f = self.frame if frame is None else self._frame_index(frame)
        old = self._target(name, f)
        if old is None:
            raise StudioError(f"{name} has no target at frame {f}")
        targets = tuple(t for t in self.targets if t != old)
        self._commit(dataclasses.replace(self._state, targets=targets), f"remove {name} target")

    def solve_frame(self, frame: int | None = None, *, pending: bool = True) -> FrameSolve | None:
        """The live solve of `frame` (default: current): the problem Apply solves there
        (`_solve.py`), or None where no target is in effect. `pending=False` leaves out the
        FK rotations not yet keyed (Apply's view of the frame)."""
        f = self.frame if frame is None else self._frame_index(frame)
        if not in_effect(self, f):
            return None
        extra = pending and f == self.frame and self.pending
        key = (self._state, f, tuple(sorted(self.pending.items())) if extra else ())
        if key not in self._preview:
            if len(self._preview) > 256:
                self._preview.clear()
            pose0 = self._frame_pose(f) if extra else self.motion.frame(f)
            self._preview[key] = solve_at(self, f, pose0)
        return self._preview[key]

    def _frame_pose(self, f: int) -> Pose:
        pose = self.motion.frame(f)
        if f == self.frame and self.pending:
            rot = np.array(pose.rotations)
            for bone, q in self.pending.items():
                rot[self.skeleton.index(bone)] = q
            pose = Pose(pose.root_position, rot, pose.translations)
        return pose

    def pose_at(self, frame: int | None = None) -> Pose:
        """The pose shown at `frame` (default: current): the live IK solve where the frame has
        targets, the current motion's frame otherwise, with FK rotations not yet keyed."""
        f = self.frame if frame is None else self._frame_index(frame)
        solved = self.solve_frame(f)
        return solved.pose if solved is not None else self._frame_pose(f)

    def display(self, frame: int | None = None, *, ghost: bool = False) -> Display:
        """World joints, rotations and skinned meshes at `frame` (`ghost`: of the base motion)."""
        f = self.frame if frame is None else self._frame_index(frame)
        with self._lock:
            s = None if ghost else self.solve_frame(f)
            if ghost:
                pose, solved, residual = self.base.frame(f), False, 0.0
            else:
                pose, solved, residual = (
                    (s.pose, True, s.residual)
                    if s is not None
                    else (self._frame_pose(f), False, 0.0)
                )
            meshes = () if ghost else self.meshes
            pos, rot, verts = draw(self.skeleton, meshes, pose)
        return Display(
            f,
            np.asarray(pos),
            np.asarray(rot),
            tuple(np.asarray(v) for v in verts),
            solved,
            residual,
            gaps=() if s is None else gaps_of(self, f, s),
        )

    # -- FK mode ------------------------------------------------------------------------------

    def rotation_order(self, bone: str | int | None = None) -> str:
        """The Euler order of `bone`'s channels, e.g. "zxy" (intrinsic, as BVH reads them)."""
        return rotation_order(self.skeleton, self.skeleton.index(self._need_selection(bone)))

    def euler(self, bone: str | int | None = None) -> tuple[float, float, float]:
        """`bone`'s local rotation at the current frame as degrees in its channel order."""
        name = self._bone(self._need_selection(bone))
        q = self.pose_at().rotations[self.skeleton.index(name)]
        ang = quat.to_euler(jnp.asarray(q), self.rotation_order(name), degrees=True)
        return tuple(float(a) for a in np.asarray(ang))

    def rotate(
        self, rotation: Sequence[float], bone: str | int | None = None, *, degrees: bool = False
    ) -> None:
        """Set `bone`'s (default: the selection) local rotation at the current frame, not yet
        keyed: a quaternion (wxyz), or with `degrees=True` Euler angles in the bone's channel
        order. `key` keeps it; moving to another frame drops it."""
        name = self._bone(self._need_selection(bone))
        if name in self.locks:
            raise StudioError(f"{name} is locked: unlock it to rotate it")
        r = np.asarray(rotation, np.float64).reshape(-1)
        if degrees:
            if r.shape != (3,) or not np.all(np.isfinite(r)):
                raise StudioError(f"angles for {name} must be 3 finite numbers, got {rotation!r}")
            r = np.asarray(quat.from_euler(r, self.rotation_order(name), degrees=True))
        if r.shape != (4,) or not np.all(np.isfinite(r)) or np.linalg.norm(r) < 1e-8:
            raise StudioError(f"rotation for {name} must be a nonzero quaternion, got {r.tolist()}")
        self.pending[name] = tuple(float(x) for x in r / np.linalg.norm(r))
        self._changed("pose")

    def key(self) -> Layer:
        """Key the FK rotations set at the current frame into the top key layer (a new one
        when the top layer is not a key layer), refitted over the motion below it: each key
        a bump that eases in and out around its frame (`_keys.key_layer`)."""
        if not self.pending:
            raise StudioError("nothing to key: rotate a joint first")
        layers, new = key_pending(self)
        bones = ", ".join(sorted(self.pending))
        self.pending.clear()
        self._commit(
            dataclasses.replace(self._state, layers=layers), f"key {bones} at frame {self.frame}"
        )
        return new

    # -- the timeline's markers ----------------------------------------------------------------

    @property
    def state_value(self) -> State:
        """The undoable state itself."""
        return self._state

    def markers(self) -> tuple[Marker, ...]:
        """The targets and keys on the timeline, in frame order."""
        return markers(self)

    def move_marker(self, marker: Marker, frame: int) -> None:
        """Move a target or a frame of keys to `frame` (one undo step)."""
        state, label = moved_state(self, marker, self._frame_index(frame))
        self._commit(state, label)

    def delete_marker(self, marker: Marker) -> None:
        """Delete a target or a frame of keys (one undo step; a key layer left without keys
        goes with it)."""
        state, label = moved_state(self, marker, None)
        self._commit(state, label)

    def take_keys(
        self,
        source: Motion | str | Path | None = None,
        *,
        frames: tuple[int, int] | None = None,
        every: int = 10,
        at: int | None = None,
        bones: Sequence[str] | None = None,
        root: bool = False,
    ) -> Layer:
        """FK mode (b): reuse keys of a motion as a new key layer over the current motion.

        **Arguments:** `source`: the loaded base motion (None), another `Motion` of this
        skeleton, or a file of one (BVH, glTF, .ikf with the same bone names); `frames`:
        `(start, stop)` of the source to take (default: all); `every`: one key per so many
        frames; `at`: the frame the first key lands on (default: `start`); `bones`: keyed
        bones (default: every bone with channels); `root`: key the root translation too.
        """
        layers, new = taken_keys(self, source, frames, every, at, bones, root)
        self._commit(dataclasses.replace(self._state, layers=layers), new[1])
        return new[0]

    def new_name(self, stem: str) -> str:
        names = {lay.name for lay in self.layers}
        k = 1
        while f"{stem} {k}" in names:
            k += 1
        return f"{stem} {k}"

    @property
    def num_bones(self) -> int:
        return self.skeleton.num_bones

    # -- layers -------------------------------------------------------------------------------

    def _layer_index(self, index: int) -> int:
        i = int(index)
        if not 0 <= i < len(self.layers):
            raise StudioError(f"there is no layer {index} (the document has {len(self.layers)})")
        return i

    def _set_layer(self, index: int, label: str, **changes) -> None:
        i = self._layer_index(index)
        layers = list(self.layers)
        layers[i] = dataclasses.replace(layers[i], **changes)
        self._commit(dataclasses.replace(self._state, layers=tuple(layers)), label)

    def toggle_layer(self, index: int) -> None:
        i = self._layer_index(index)
        lay = self.layers[i]
        self._set_layer(
            i, f"{'hide' if lay.enabled else 'show'} {lay.name}", enabled=not lay.enabled
        )

    def set_layer_weight(self, index: int, weight: float, *, drag: bool = False) -> None:
        """Scale layer `index` (0 removes its effect, 1 as made; any finite number)."""
        w = float(weight)
        if not math.isfinite(w):
            raise StudioError(f"layer weight must be a finite number, got {weight!r}")
        i = self._layer_index(index)
        lay = self.layers[i]
        layers = list(self.layers)
        layers[i] = dataclasses.replace(lay, weight=w)
        self._commit(
            dataclasses.replace(self._state, layers=tuple(layers)),
            f"weight {lay.name}",
            merge=("weight", i) if drag else None,
        )

    def delete_layer(self, index: int) -> None:
        i = self._layer_index(index)
        name = self.layers[i].name
        layers = self.layers[:i] + self.layers[i + 1 :]
        self._commit(dataclasses.replace(self._state, layers=layers), f"delete {name}")

    def add_layer(self, layer: DisplacementLayer, name: str | None = None) -> Layer:
        """Add a displacement layer (e.g. one loaded with `jaxik.load_layer`) on top."""
        if tuple(layer.bone_names) != tuple(self.skeleton.names):
            raise StudioError(f"the layer's bones differ from {self.source}'s skeleton")
        new = Layer(name or self.new_name("layer"), layer, "file")
        self._commit(
            dataclasses.replace(self._state, layers=(*self.layers, new)), f"add {new.name}"
        )
        return new

    # -- apply ----------------------------------------------------------------------------------

    def apply(self, progress: Callable | None = None) -> Layer:
        """Apply every target to the clip as a new layer: each target frame becomes the pose
        its live solve shows, the locks and contacts hold in the world, and `jaxik.edit` (a
        multilevel B-spline displacement) carries the targets over their windows and eases
        (`_solve.apply_targets`). A target out of reach is applied as far as it goes, and
        named with its gap in `message`, as is a constraint that does not hold."""
        if not self.targets:
            raise StudioError("no IK targets to apply: move a bone first")
        before = self.motion
        try:
            layer, result, previews, notes = apply_targets(self, progress)
        except ValueError as e:
            raise StudioError(f"apply failed: {e}") from None
        name = self.new_name("IK edit")
        new = Layer(name, layer, "edit", report=result.report)
        first = self.targets[0]
        # the joints the edit panel draws curves of: the first target's two parents
        bones = tuple(reversed(self.skeleton.ancestors(first.bone)[:2])) or (0,)
        self._commit(
            dataclasses.replace(self._state, layers=(*self.layers, new), targets=()),
            f"apply {len(self.targets)} target(s)",
        )
        after = Edit(new.layer.apply(before, self.skeleton), new.layer, result.report)
        self.applied = Applied(after, before, first.frame, bones, new)
        self.message = apply_message(self, name, result.report, previews, notes)
        self._changed("message")
        return new

    # -- state for scripts, tests and the view ----------------------------------------------

    def state(self) -> dict:
        """The document as plain data (JSON-ready): what a script or a test checks."""
        return {
            "source": self.source,
            "frames": self.num_frames,
            "fps": self.fps,
            "frame": self.frame,
            "selection": self.selection,
            "locks": sorted(self.locks),
            "rot_locks": sorted(self.rot_locks),
            "keep_contacts": self.keep_contacts,
            "targets": [dataclasses.asdict(t) for t in self.targets],
            "layers": [
                {"name": lay.name, "kind": lay.kind, "enabled": lay.enabled, "weight": lay.weight}
                for lay in self.layers
            ],
            "pending": sorted(self.pending),
            "undo": len(self.history.undo_steps),
            "redo": len(self.history.redo_steps),
            "message": self.message,
            "up": self.up.describe(),
        }
