"""Key frames set in FK mode, turned into displacement layers over a base motion."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from .. import quat
from .._concrete import require_concrete
from ..bspline import (
    BSpline,
    fit_quasi_interpolant,
)
from ..pose import Motion, Pose
from ..skeleton import Skeleton
from ._layers import DisplacementLayer, fit_displacement

if TYPE_CHECKING:
    pass


@dataclasses.dataclass
class Keyframes:
    """Sparse keys: per bone `(time, local rotation)` and for the root `(time, translation)`.

    Times are in seconds. `to_motion` interpolates them (slerp, or a cubic B-spline in the
    tangent space); `to_layer` turns them into a displacement layer on top of an existing
    motion, which is how the paper combines keys set live with reused motion data.
    """

    rotation_keys: dict[str, list[tuple[float, tuple[float, float, float, float]]]] = (
        dataclasses.field(default_factory=dict)
    )
    root_keys: list[tuple[float, tuple[float, float, float]]] = dataclasses.field(
        default_factory=list
    )

    def set_rotation(self, bone: str, t: float, rotation) -> Keyframes:
        r = np.asarray(rotation, np.float64)
        if r.shape != (4,) or not np.all(np.isfinite(r)) or np.linalg.norm(r) < 1e-8:
            raise ValueError(
                f"key for {bone!r} at t={t}: rotation must be 4 finite numbers, got {r.tolist()}"
            )
        keys = [k for k in self.rotation_keys.get(bone, []) if k[0] != float(t)]
        keys.append((float(t), tuple(r / np.linalg.norm(r))))
        self.rotation_keys[bone] = sorted(keys)
        return self

    def set_root(self, t: float, translation) -> Keyframes:
        p = np.asarray(translation, np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(
                f"root key at t={t}: translation must be 3 finite numbers, got {p.tolist()}"
            )
        self.root_keys = sorted(
            [k for k in self.root_keys if k[0] != float(t)] + [(float(t), tuple(p))]
        )
        return self

    @classmethod
    def from_motion(cls, skeleton: Skeleton, motion: Motion, every: int = 10) -> Keyframes:
        """Keys every `every` frames (and at the last frame) of an existing motion."""
        require_concrete(
            "Keyframes.from_motion", "the keys", "make the keys outside and pass them in", motion
        )
        idx = sorted(set(range(0, motion.num_frames, max(1, every))) | {motion.num_frames - 1})
        rot = np.asarray(motion.pose.rotations, np.float64)
        root = np.asarray(motion.pose.root_position, np.float64)
        k = cls()
        for f in idx:
            t = f / motion.fps
            k.set_root(t, root[f])
            for b, name in enumerate(skeleton.names):
                if not skeleton.end_sites[b]:
                    k.set_rotation(name, t, rot[f, b])
        return k

    def _check(self, skeleton: Skeleton) -> None:
        for name in self.rotation_keys:
            skeleton.index(name)

    def to_motion(
        self,
        skeleton: Skeleton,
        fps: float,
        *,
        num_frames: int | None = None,
        interpolation: str = "slerp",
    ) -> Motion:
        """Interpolate the keys into a motion (bones without keys keep their rest rotation).

        **Arguments:** `interpolation` is `"slerp"` (piecewise, C0) or `"bspline"` (a cubic
        B-spline through the keys' rotation vectors relative to the rest pose: smooth).
        """
        self._check(skeleton)
        if interpolation not in ("slerp", "bspline"):
            raise ValueError(f"interpolation must be 'slerp' or 'bspline', got {interpolation!r}")
        last = max(
            [k[0] for keys in self.rotation_keys.values() for k in keys]
            + [k[0] for k in self.root_keys]
            + [0.0]
        )
        n = int(num_frames) if num_frames is not None else int(round(last * fps)) + 1
        t = np.arange(n) / fps
        rest = np.asarray(skeleton.rest_rotations, np.float64)
        rot = np.tile(rest, (n, 1, 1))
        for name, keys in self.rotation_keys.items():
            b = skeleton.index(name)
            kt = np.array([k[0] for k in keys])
            kq = np.array([k[1] for k in keys])
            rot[:, b] = _interp_rotations(kt, kq, t, rest[b], interpolation)
        root = np.zeros((n, 3))
        if self.root_keys:
            kt = np.array([k[0] for k in self.root_keys])
            kp = np.array([k[1] for k in self.root_keys])
            root = _interp_values(kt, kp, t, interpolation)
        return Motion(Pose(root, rot), fps)

    def to_layer(
        self, skeleton: Skeleton, motion: Motion, cells: int | None = None
    ) -> DisplacementLayer:
        """A displacement layer that makes `motion` pass through these keys (for keyed bones)."""
        self._check(skeleton)
        n = motion.num_frames
        times_s = sorted(
            {k[0] for keys in self.rotation_keys.values() for k in keys}
            | {k[0] for k in self.root_keys}
        )
        if not times_s:
            raise ValueError("no keys to make a layer from")
        frames = np.array([min(max(t * motion.fps, 0.0), n - 1) for t in times_s])
        fi = np.clip(np.round(frames).astype(int), 0, n - 1)
        cells = cells or max(1, min(len(frames) * 2, n - 1))
        levels: list[BSpline] = []
        current = motion
        # A few residual passes (levels of the same size): sparse keys give rank-deficient
        # local fits, so one pass need not hit them exactly; each pass fits what is left.
        for _ in range(24):
            rot = np.asarray(current.pose.rotations, np.float64)
            root = np.asarray(current.pose.root_position, np.float64)
            d_root = np.zeros((len(frames), 3))
            d_rot = np.zeros((len(frames), skeleton.num_bones, 3))
            w = np.zeros(len(frames))
            for k, t in enumerate(times_s):
                for name, keys in self.rotation_keys.items():
                    for kt, kq in keys:
                        if kt == t:
                            b = skeleton.index(name)
                            d_rot[k, b] = np.asarray(quat.difference(rot[fi[k], b], np.asarray(kq)))
                            w[k] = 1.0
                for kt, kp in self.root_keys:
                    if kt == t:
                        d_root[k] = np.asarray(kp) - root[fi[k]]
                        w[k] = 1.0
            if levels and max(np.abs(d_rot).max(), np.abs(d_root).max()) < 1e-10:
                break
            curve = fit_displacement(frames, d_root, d_rot, cells, w, t0=0.0, t1=float(n - 1))
            levels.append(curve)
            current = DisplacementLayer((curve,), skeleton.names, n, motion.fps).apply(current)
        return DisplacementLayer(tuple(levels), skeleton.names, n, motion.fps)


def _interp_values(kt, kv, t, interpolation):
    if len(kt) == 1:
        return np.tile(kv[0], (len(t), 1))
    if interpolation == "slerp":
        return np.stack([np.interp(t, kt, kv[:, c]) for c in range(kv.shape[1])], axis=-1)
    cells = max(1, len(kt) - 1)
    curve = fit_quasi_interpolant(kt, kv, cells, t0=kt[0], t1=kt[-1])
    return np.asarray(curve.evaluate(np.clip(t, kt[0], kt[-1])))


def _interp_rotations(kt, kq, t, rest, interpolation):
    if interpolation == "slerp":
        i = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 1)
        j = np.minimum(i + 1, len(kt) - 1)
        span = np.where(j > i, kt[j] - kt[i], 1.0)
        u = np.clip((t - kt[i]) / span, 0.0, 1.0)
        return np.asarray(quat.slerp(kq[i], kq[j], u))
    # tangent space around the rest rotation, made continuous across key signs
    v = np.asarray(quat.difference(np.broadcast_to(rest, kq.shape), kq))
    vt = _interp_values(kt, v, t, "bspline")
    return np.asarray(quat.multiply(np.broadcast_to(rest, (len(t), 4)), quat.exp(vt)))
