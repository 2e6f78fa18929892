"""FK keys as local bumps, the timeline's markers (keys and targets: moved, deleted), and
what the status line says of a frame's gaps and of an apply."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from ..editing import DisplacementLayer, Keyframes
from ..pose import Pose
from ._model import Layer, StudioError
from ._solve import MIN_EASE, bump_layers

if TYPE_CHECKING:
    from ..pose import Motion
    from ._document import Document
    from ._solve import FrameSolve

__all__ = ["Marker", "apply_message", "gaps_of", "key_layer", "markers", "key_pending"]

KEY_EASE = 0.5  # seconds a key blends in and out over, as a reach does by default


@dataclasses.dataclass(frozen=True)
class Marker:
    """A mark on the timeline: a target (`bone` at `frame`) or the keys of key layer `layer`
    at `frame` (`bone` None: every bone keyed there)."""

    kind: str  # "target" or "key"
    frame: int
    bone: str | None = None
    layer: int | None = None

    @property
    def label(self) -> str:
        if self.kind == "target":
            return f"target {self.bone}@{self.frame}"
        return f"key@{self.frame} (layer {self.layer + 1})"


def _key_frames(keys: Keyframes, fps: float) -> dict[int, dict[str, tuple]]:
    """The keys by frame: frame -> {bone: rotation}."""
    out: dict[int, dict[str, tuple]] = {}
    for bone, ks in keys.rotation_keys.items():
        for t, q in ks:
            out.setdefault(int(round(t * fps)), {})[bone] = tuple(np.asarray(q, np.float64))
    return out


def key_layer(doc: Document, keys: Keyframes, below: Motion) -> DisplacementLayer:
    """The layer taking `below` through `keys` exactly at their frames, each key a bump that
    eases in and out over `KEY_EASE` (stopping short of the neighbouring keys): a key changes
    the motion around it, never the whole clip."""
    sk, n = doc.skeleton, below.num_frames
    by_frame = _key_frames(keys, below.fps)
    if not by_frame or n < 2:
        raise StudioError("no keys to make a layer from")
    poses, timing = {}, {}
    ease = max(MIN_EASE, KEY_EASE * below.fps)
    for f, rots in by_frame.items():
        f = min(max(f, 0), n - 1)
        pose = below.frame(f)
        rot = np.array(pose.rotations)
        for bone, q in rots.items():
            rot[sk.index(bone)] = q
        poses[f] = Pose(pose.root_position, rot, pose.translations)
        timing[f] = (0, ease)
    levels = bump_layers(doc, below, poses, timing)
    rf = doc.root_frame
    root_bone = None if rf.is_identity else rf.name
    if not levels:  # the keys are what the motion already does
        zero = np.zeros((n + 2, 3 + 3 * sk.num_bones), below.pose.rotations.dtype)
        from ..bspline import BSpline

        levels = [BSpline(zero, 0.0, float(n - 1))]
    return DisplacementLayer(tuple(levels), sk.names, n, below.fps, root_bone=root_bone)


def key_pending(doc: Document) -> tuple[tuple[Layer, ...], Layer]:
    """The layers after keying the FK rotations set at the current frame into the top key
    layer (a new one when the top layer is not a key layer), and that layer."""
    layers = list(doc.layers)
    t = doc.frame / doc.fps
    if layers and layers[-1].kind == "keys" and layers[-1].keys is not None:
        index, top = len(layers) - 1, layers[-1]
        keys = _copy(top.keys)
        name = top.name
    else:
        index, top = len(layers), None
        keys, name = Keyframes(), doc.new_name("keys")
    for bone, q in doc.pending.items():
        keys.set_rotation(bone, t, q)
    new = Layer(name, key_layer(doc, keys, doc.motion_below(index)), "keys", keys=keys)
    if top is not None:
        new = dataclasses.replace(new, enabled=top.enabled, weight=top.weight)
        layers[index] = new
    else:
        layers.append(new)
    return tuple(layers), new


def _copy(keys: Keyframes) -> Keyframes:
    return Keyframes({b: list(v) for b, v in keys.rotation_keys.items()}, list(keys.root_keys))


def markers(doc: Document) -> tuple[Marker, ...]:
    """Every target and every key frame of the key layers, in frame order."""
    out = [Marker("target", t.frame, t.bone) for t in doc.targets]
    for i, lay in enumerate(doc.layers):
        if lay.kind == "keys" and lay.keys is not None:
            out += [Marker("key", f, None, i) for f in _key_frames(lay.keys, doc.fps)]
    return tuple(sorted(out, key=lambda m: (m.frame, m.kind, m.bone or "", m.layer or 0)))


def moved_state(doc: Document, marker: Marker, to: int | None):
    """The state with `marker` moved to frame `to` (None: deleted), and a label."""
    have = markers(doc)
    if marker not in have:
        raise StudioError(f"there is no {marker.label} on the timeline")
    state = doc.state_value
    if marker.kind == "target":
        old = next(t for t in doc.targets if (t.bone, t.frame) == (marker.bone, marker.frame))
        rest = tuple(t for t in doc.targets if t != old)
        if to is None:
            return dataclasses.replace(state, targets=rest), f"delete {marker.label}"
        if any((t.bone, t.frame) == (old.bone, to) for t in rest):
            raise StudioError(f"{old.bone} already has a target at frame {to}")
        new = dataclasses.replace(old, frame=to)
        return dataclasses.replace(state, targets=(*rest, new)), f"move {marker.label} to {to}"
    lay = doc.layers[marker.layer]
    keys = Keyframes()
    by_frame = _key_frames(lay.keys, doc.fps)
    if to is not None and to != marker.frame and to in by_frame:
        raise StudioError(f"layer {marker.layer + 1} already has keys at frame {to}")
    for f, rots in by_frame.items():
        if f == marker.frame:
            if to is None:
                continue
            f = to
        for bone, q in rots.items():
            keys.set_rotation(bone, f / doc.fps, q)
    layers = list(doc.layers)
    if not keys.rotation_keys:
        del layers[marker.layer]
    else:
        below = doc.motion_below(marker.layer)
        made = key_layer(doc, keys, below)
        layers[marker.layer] = dataclasses.replace(lay, layer=made, keys=keys)
    label = f"delete {marker.label}" if to is None else f"move {marker.label} to {to}"
    return dataclasses.replace(state, layers=tuple(layers)), label


def gaps_of(doc: Document, frame: int, solve: FrameSolve) -> tuple:
    """`(bone, target, reached, distance)` of each target at `frame` that is out of reach."""
    out = []
    for t in doc.targets:
        if t.frame == frame and solve.gaps.get(t.bone, 0.0) > 0:
            reached = np.asarray(solve.achieved[t.bone], np.float64)
            target = np.asarray(t.position, np.float64)
            out.append((t.bone, target, reached, float(np.linalg.norm(target - reached))))
    return tuple(out)


def apply_message(doc: Document, name: str, report, previews: dict, notes=()) -> str:
    """The status line after an apply: the targets out of reach with their gaps, and the
    constraints that do not hold, by bone."""
    parts = []
    for f, s in sorted(previews.items()):
        for bone, gap in s.gaps.items():
            if gap > 0:
                parts.append(f"{bone}@{f} out of reach by {gap:.3g} (applied as far as it goes)")
    worst: dict[str, float] = {}
    for c in report.failed:
        worst[c.bone] = max(worst.get(c.bone, 0.0), c.max_error)
    if worst:
        parts.append(
            "failed: " + "; ".join(f"{b} (error {e:.3g})" for b, e in sorted(worst.items()))
        )
    text = f"{name}: " + ("; ".join(parts) if parts else "every constraint holds")
    return " ".join([text, *notes])


def taken_keys(doc: Document, source, frames, every, at, bones, root):
    """`Document.take_keys`: the layers with the new key layer on top, and `(layer, label)`."""
    from ._files import motion_of
    from ._live import keys_from_motion

    src, label = (
        (doc.base, "the loaded motion")
        if source is None
        else motion_of(source, doc.skeleton, doc.source)
    )
    if src.pose.num_bones != doc.skeleton.num_bones:
        raise StudioError(f"{label} has {src.pose.num_bones} bones, not {doc.num_bones}")
    a, b = (0, src.num_frames) if frames is None else (int(frames[0]), int(frames[1]))
    if not (0 <= a < b <= src.num_frames):
        raise StudioError(f"frames {a}:{b} are outside {label} (0:{src.num_frames})")
    if int(every) < 1:
        raise StudioError(f"every must be at least 1 frame, got {every}")
    if at is not None and not 0 <= int(at) < doc.num_frames:
        raise StudioError(f"frame {at} is outside the clip (0 to {doc.num_frames - 1})")
    at = a if at is None else int(at)
    wanted = None if bones is None else {doc.bone_name(x) for x in bones}
    sk = doc.skeleton
    skip = set(doc.locks) | set(doc.rot_locks)
    keys = keys_from_motion(
        sk, src, (a, b), int(every), at, doc.fps, doc.num_frames, wanted, skip, root
    )
    if not keys.rotation_keys and not keys.root_keys:
        raise StudioError("no keys taken: every chosen bone is locked or has no channels")
    layers = doc.layers
    layer = keys.to_layer(sk, doc.motion_below(len(layers)))
    new = Layer(doc.new_name("keys"), layer, "keys", keys=keys)
    return (*layers, new), (new, f"take keys from {label}")
