"""The studio's values: targets, layers, the undoable state, what a frame displays."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from ..editing import DisplacementLayer, Edit, Keyframes, Reach
from ..pose import Motion

__all__ = [
    "Applied",
    "Display",
    "History",
    "Layer",
    "State",
    "StudioError",
    "Target",
    "serialised",
]


class StudioError(ValueError):
    """A user error shown in the interface by its message (a bad file, an unreachable target)."""


@dataclasses.dataclass(frozen=True)
class Target:
    """An IK pose set at a frame: `bone` goes to world `position` at `frame`.

    It becomes a `Reach` held over `frame - window .. frame + window` that blends in and out
    over `ease` seconds (the edit's default of 0.5 s when `None`).
    """

    bone: str
    frame: int
    position: tuple[float, float, float]
    window: int = 0
    ease: float | None = None

    def reach(self, num_frames: int, fps: float) -> Reach:
        a = max(0, self.frame - self.window)
        b = min(num_frames, self.frame + self.window + 1)
        ease = None if self.ease is None else self.ease * fps
        return Reach(self.bone, (a, b), self.position, ease=ease)


@dataclasses.dataclass(frozen=True, eq=False)
class Layer:
    """A displacement layer over the motion below it: an applied IK edit, FK keys, or a file.

    `weight` scales it (0 removes it, 1 as made); `keys` are the key frames of an FK layer,
    kept so that a new key refits it; `report` is an IK edit's report.
    """

    name: str
    layer: DisplacementLayer
    kind: str = "edit"  # "edit" (IK applied to the clip), "keys" (FK keys), "file"
    enabled: bool = True
    weight: float = 1.0
    keys: Keyframes | None = dataclasses.field(default=None, compare=False)
    report: object | None = dataclasses.field(default=None, compare=False)

    # A DisplacementLayer holds arrays (no hash, no plain ==): layers are the same when they
    # hold the same DisplacementLayer object, so a State can key the document's caches.
    def __eq__(self, other) -> bool:
        if not isinstance(other, Layer):
            return NotImplemented
        return self.layer is other.layer and self._fields() == other._fields()

    def __hash__(self) -> int:
        return hash((id(self.layer), self._fields()))

    def _fields(self) -> tuple:
        return (self.name, self.kind, self.enabled, self.weight)

    def active(self) -> DisplacementLayer | None:
        if not self.enabled or self.weight == 0:
            return None
        return self.layer if self.weight == 1 else self.layer.scaled(self.weight)


@dataclasses.dataclass(frozen=True)
class State:
    """The undoable part of a document."""

    layers: tuple[Layer, ...] = ()
    targets: tuple[Target, ...] = ()
    locks: frozenset[str] = frozenset()  # held in the world
    keep_contacts: bool = True
    rot_locks: frozenset[str] = frozenset()  # only their local rotation kept


@dataclasses.dataclass(frozen=True)
class Display:
    """What the view draws at one frame: world joints, rotations and skinned meshes."""

    frame: int
    positions: np.ndarray  # (bones, 3)
    rotations: np.ndarray  # (bones, 4) world, wxyz
    vertices: tuple[np.ndarray, ...]  # per mesh (V, 3)
    solved: bool  # the pose is a live IK solve of the frame's targets
    residual: float  # largest error of that solve's held bones and reached targets
    gaps: tuple = ()  # (bone, target, reached, distance) of each target out of reach


@dataclasses.dataclass(frozen=True)
class Applied:
    """The last "apply": the edit, the motion before it, its first target's frame, the
    joints its curves show, and the layer it made (undo removes that layer, and with it the
    curves)."""

    result: Edit
    before: Motion
    frame: int
    bones: tuple[int, ...]
    layer: object = None


class History:
    """Undo and redo stacks of `(label, state)`, at most `limit` undo steps.

    `push` records the state an action replaces; consecutive pushes with the same `merge`
    key (not None) are one step, as the updates of one drag are.
    """

    def __init__(self, limit: int):
        self.limit = int(limit)
        self.undo_steps: list[tuple[str, object]] = []
        self.redo_steps: list[tuple[str, object]] = []
        self.merge: object = None

    def push(self, label: str, previous, merge: object = None) -> None:
        if merge is None or merge != self.merge or not self.undo_steps:
            self.undo_steps.append((label, previous))
            del self.undo_steps[: -self.limit]
        self.merge = merge
        self.redo_steps.clear()

    def undo(self, current):
        """The label and state before the last action (StudioError when there is none)."""
        if not self.undo_steps:
            raise StudioError("nothing to undo")
        label, state = self.undo_steps.pop()
        self.redo_steps.append((label, current))
        self.merge = None
        return label, state

    def redo(self, current):
        if not self.redo_steps:
            raise StudioError("nothing to redo")
        label, state = self.redo_steps.pop()
        self.undo_steps.append((label, current))
        self.merge = None
        return label, state

    @property
    def next_undo(self) -> str | None:
        return self.undo_steps[-1][0] if self.undo_steps else None


def serialised(names: str, lock: str):
    """A class decorator: each method in `names` (space-separated) runs holding the
    instance's re-entrant lock attribute `lock`, so that an action, which reads the state and
    then commits a new one, is never interleaved with another thread's."""

    def wrap(cls):
        for name in names.split():
            method = getattr(cls, name)

            def run(self, *args, _method=method, **kwargs):
                with getattr(self, lock):
                    return _method(self, *args, **kwargs)

            setattr(cls, name, functools.wraps(method)(run))
        return cls

    return wrap
