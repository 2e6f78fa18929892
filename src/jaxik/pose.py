"""Pose (root translation + local rotations) and Motion (a pose with a frame axis, at an fps)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from . import quat
from .skeleton import Skeleton, as_array

__all__ = ["Pose", "Motion"]


class Pose(eqx.Module):
    """Root translation and local (parent-relative) rotations, for any batch shape.

    **Arguments:**
    - `root_position`: `(*batch, 3)` world translation of the root bone.
    - `rotations`: `(*batch, bones, 4)` wxyz local rotations (full local rotations, rest
      rotation included).
    - `translations`: optional `(*batch, bones, 3)` animated local translations that replace
      the skeleton's rest offsets (BVH position channels on non-root joints, glTF translation
      channels). `None` (the usual case) uses `Skeleton.offsets`. The root's entry is unused.
    """

    root_position: Float[Array, "*batch 3"]
    rotations: Float[Array, "*batch bones 4"]
    translations: Float[Array, "*batch bones 3"] | None = None

    def __init__(
        self,
        root_position: Float[ArrayLike, "*batch 3"],
        rotations: Float[ArrayLike, "*batch bones 4"],
        translations: Float[ArrayLike, "*batch bones 3"] | None = None,
    ):
        root_position = as_array(root_position)
        rotations = as_array(rotations)
        if rotations.ndim < 2 or rotations.shape[-1] != 4:
            raise ValueError(f"rotations must have shape (*batch, bones, 4), got {rotations.shape}")
        if root_position.shape[-1:] != (3,):
            raise ValueError(
                f"root_position must have shape (*batch, 3), got {root_position.shape}"
            )
        if root_position.shape[:-1] != rotations.shape[:-2]:
            raise ValueError(
                f"batch shapes differ: root_position {root_position.shape[:-1]} vs "
                f"rotations {rotations.shape[:-2]}"
            )
        if translations is not None:
            translations = as_array(translations)
            if translations.shape != (*rotations.shape[:-1], 3):
                raise ValueError(
                    f"translations must have shape {(*rotations.shape[:-1], 3)}, "
                    f"got {translations.shape}"
                )
        self.root_position = root_position
        self.rotations = rotations
        self.translations = translations

    @classmethod
    def rest(cls, skeleton: Skeleton, batch: tuple[int, ...] = ()) -> Pose:
        """The skeleton's rest pose (root at the origin), broadcast to `batch`."""
        rot = jnp.broadcast_to(skeleton.rest_rotations, (*batch, *skeleton.rest_rotations.shape))
        return cls(jnp.zeros((*batch, 3), skeleton.offsets.dtype), rot)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.rotations.shape[:-2])

    @property
    def num_bones(self) -> int:
        return int(self.rotations.shape[-2])

    def __getitem__(self, index) -> Pose:
        if not self.batch_shape:
            raise IndexError("cannot index a Pose without batch axes")
        t = None if self.translations is None else self.translations[index]
        return Pose(self.root_position[index], self.rotations[index], t)

    def astype(self, dtype) -> Pose:
        t = None if self.translations is None else self.translations.astype(dtype)
        return Pose(self.root_position.astype(dtype), self.rotations.astype(dtype), t)


class Motion(eqx.Module):
    """A `Pose` whose first batch axis is time, sampled at `fps` frames per second."""

    pose: Pose
    fps: float = eqx.field(static=True)

    def __init__(self, pose: Pose, fps: float):
        if not pose.batch_shape:
            raise ValueError("a Motion's pose needs a leading frame axis")
        fps = float(fps)
        if not np.isfinite(fps) or fps <= 0:
            raise ValueError(f"fps must be a positive number, got {fps}")
        self.pose = pose
        self.fps = fps

    @property
    def num_frames(self) -> int:
        return int(self.pose.rotations.shape[0])

    def __len__(self) -> int:
        return self.num_frames

    @property
    def duration(self) -> float:
        """Seconds from the first frame to the last."""
        return max(self.num_frames - 1, 0) / self.fps

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.num_frames) / self.fps

    def frame(self, i: int) -> Pose:
        """The pose at frame `i` (0-based; negative counts from the end)."""
        n = self.num_frames
        if not -n <= i < n:
            raise IndexError(f"frame {i} is out of range for a motion of {n} frames")
        return self.pose[i]

    def __getitem__(self, index: slice) -> Motion:
        if not isinstance(index, slice):
            raise TypeError("index a Motion with a slice; use frame(i) for one pose")
        step = index.step or 1
        return Motion(self.pose[index], self.fps / abs(step))

    def resample(self, fps: float) -> Motion:
        """The same motion at another frame rate: root linear, rotations slerped."""
        fps = float(fps)
        if not np.isfinite(fps) or fps <= 0:
            raise ValueError(f"fps must be a positive number, got {fps}")
        n = self.num_frames
        if n < 2:
            return Motion(self.pose, fps)
        m = int(np.floor(self.duration * fps + 1e-9)) + 1
        u = np.arange(m) * (self.fps / fps)
        i0 = np.clip(np.floor(u).astype(int), 0, n - 2)
        t = jnp.asarray(u - i0, self.pose.rotations.dtype)
        p, r = self.pose.root_position, self.pose.rotations
        root = p[i0] + t[:, None] * (p[i0 + 1] - p[i0])
        rot = quat.slerp(r[i0], r[i0 + 1], t[:, None])
        tr = self.pose.translations
        if tr is not None:
            tr = tr[i0] + t[:, None, None] * (tr[i0 + 1] - tr[i0])
        return Motion(Pose(root, rot, tr), fps)
