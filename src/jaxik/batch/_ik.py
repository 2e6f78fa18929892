"""`batch ik`: a skeleton's rotations fitted to joint trajectories, written as BVH.

**The fit** of one clip (`fit_clip`) has two stages:

1. *A closed-form start.* The root gets the rigid rotation and translation that best carry
   the rest pose's matched joints onto the frame's (Kabsch); then bone by bone, parents first,
   each bone turns so that the rest directions to its nearest matched descendants point at
   their targets (Kabsch again, on unit directions, with a small pull towards not turning, so
   one direction gives the shortest arc and none leaves the bone as its parent carries it).
   On trajectories of the same rig this already reproduces the pose; it starts every frame
   near its answer, facing the right way, so the solver below never has to turn a body round.
2. *Least squares.* `solve_clip` (Levenberg-Marquardt by default) moves every bone and the
   root to minimise the distance of each matched bone to its target, with a light pull
   towards the start (`rest_weight`, which fixes the twists positions cannot see). Frames run
   in fixed windows of `window` frames (the last one padded), so a rig and joint set compile
   one program, whatever the clips' lengths.

A joint missing at a frame (NaN, or an empty CSV cell) is left out of that frame's fit.
Joints are matched to bones by name (`match_joints`), or through a `mapping`.

**Residuals**, per frame and joint: the distance from the fitted bone to its target, in the
skeleton's units and in skeleton sizes (the rest pose's largest extent).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import _npquat
from .._atomic import atomic_file
from ..pose import Motion, Pose
from ..rootframe import RootFrame, moving_root
from ._engine import Outcome, compilations
from ._fk import exact_fps, fk_frames
from ._library import SUFFIXES, Clip, output_name
from ._scratch import empty, percentile, spans, write_npy_header
from ._targets import fill_gaps, prepare, size_of
from ._trajectories import TRAJECTORY_SUFFIXES, Trajectories, match_joints, read_trajectories

__all__ = ["IK", "IKResult", "Fit", "FitWindow", "fit_clip", "initial_pose"]

WINDOW = 256
SHORT = 32  # clips up to this many frames run in one window of this size
STEPS = 5  # from the closed-form start, 5 steps give 99.9 % of what 20 do (cross-rig walk)
REST_WEIGHT = 1e-5
_EPS = 1e-10  # the pull towards not turning, against unit-weight directions


def _anchors(skeleton, matched: set[int]) -> list[list[int]]:
    """Per bone, its nearest matched descendants: for each child, the child if matched, else
    the first matched bones down that child's branch."""
    out: list[list[int]] = []
    for b in range(skeleton.num_bones):
        found: list[int] = []
        stack = list(skeleton.children(b))
        while stack:
            c = stack.pop()
            if c in matched:
                found.append(c)
            else:
                stack.extend(skeleton.children(c))
        out.append(sorted(found))
    return out


def _kabsch(u: np.ndarray, v: np.ndarray, w: np.ndarray, eps: float = _EPS) -> np.ndarray:
    """Per frame, the rotation matrix `R` maximising `sum_k w_k v_k . R u_k + eps tr(R)`
    (`u, v (frames, k, 3)`, `w (frames, k)`): for unit directions, with one direction the
    shortest arc, with none the identity."""
    k = np.einsum("fk,fki,fkj->fij", w, u, v) + eps * np.eye(3)
    uu, _, vt = np.linalg.svd(k)
    r = np.einsum("fij,fjk->fik", vt.transpose(0, 2, 1), uu.transpose(0, 2, 1))
    flip = np.linalg.det(r) < 0
    if flip.any():
        d = np.ones((len(r), 3))
        d[flip, 2] = -1.0
        r = np.einsum("fij,fj,fjk->fik", vt.transpose(0, 2, 1), d, uu.transpose(0, 2, 1))
    return r


def _unit(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    ok = n[..., 0] > 0
    return np.where(n > 0, x / np.where(n > 0, n, 1.0), 0.0), ok


def initial_pose(skeleton, targets: np.ndarray) -> Pose:
    """The closed-form start of the fit (stage 1 above) for `targets (frames, bones, 3)`, NaN
    where a bone has no target at a frame. numpy float64, no compilation.

    A bone missing at some frames but seen at others is first filled in over its gaps (its
    offset from its nearest matched ancestor, interpolated in time), so that its parent does
    not turn towards a grandchild as if the bone between kept its rest pose."""
    t = np.asarray(targets, np.float64)
    valid = np.isfinite(t).all(-1)
    if not valid.all() and valid.any():
        t = fill_gaps(skeleton, list(range(skeleton.num_bones)), t.copy(), valid)
    return _closed_form(skeleton, t)


def _closed_form(skeleton, t: np.ndarray) -> Pose:
    """`initial_pose` of targets whose gaps are filled (NaN only for bones never seen): frame
    by frame, so a clip's windows give the whole clip's start."""
    frames, nb = t.shape[:2]
    valid = np.isfinite(t).all(-1)
    t = np.where(valid[..., None], t, 0.0)
    matched = set(np.flatnonzero(valid.any(0)).tolist())
    rest_rot, rest_pos = skeleton.rest_world()
    local_rest = _npquat.normalize(np.asarray(skeleton.rest_rotations, np.float64))
    off = np.asarray(skeleton.offsets, np.float64)
    size = size_of(skeleton)
    anchors = _anchors(skeleton, matched)

    # the root: the rigid motion carrying the rest pose's matched bones onto the targets
    w = valid.astype(np.float64)
    count = np.maximum(w.sum(1, keepdims=True), 1.0)
    c_t = (w[..., None] * t).sum(1) / count
    c_r = (w[..., None] * rest_pos[None]).sum(1) / count
    a = rest_pos[None] - c_r[:, None]
    b = t - c_t[:, None]
    r = _kabsch(a, b, w, 1e-12 * size * size)
    rigid = _npquat.from_matrix(r)
    root = c_t - np.einsum("fij,fj->fi", r, c_r)
    if 0 in matched:
        root = np.where(valid[:, :1], t[:, 0], root)

    world_rot = np.empty((frames, nb, 4))
    world_pos = np.empty((frames, nb, 3))
    local = np.empty((frames, nb, 4))
    for bone in range(nb):
        p = skeleton.parents[bone]
        if p < 0:
            default = _npquat.multiply(rigid, local_rest[bone])
            world_pos[:, bone] = root
        else:
            default = _npquat.multiply(world_rot[:, p], local_rest[bone])
            world_pos[:, bone] = world_pos[:, p] + _npquat.rotate(world_rot[:, p], off[bone])
        ds = anchors[bone]
        turned = default
        if ds:
            # the rest directions to the anchors, in this bone's frame, then in the world
            o = _npquat.rotate(_npquat.conjugate(rest_rot[bone]), rest_pos[ds] - rest_pos[bone])
            u, ok_u = _unit(_npquat.rotate(default[:, None], o[None]))
            v, ok_v = _unit(t[:, ds] - world_pos[:, bone, None])
            ok = ok_v & ok_u & valid[:, ds] & (np.linalg.norm(o, axis=-1) > 1e-9 * size)
            if ok.any():
                turn = _npquat.from_matrix(_kabsch(u, v, ok.astype(np.float64)))
                turned = _npquat.normalize(_npquat.multiply(turn, default))
        world_rot[:, bone] = turned
        local[:, bone] = (
            turned if p < 0 else _npquat.multiply(_npquat.conjugate(world_rot[:, p]), turned)
        )
    return Pose(root, _npquat.normalize(local))


@functools.cache
def _program(steps: int):
    import equinox as eqx

    from ..solvers import solve_clip

    @eqx.filter_jit
    def fit(problem, pose, solver):
        return solve_clip(problem, pose, solver, max_steps=steps).pose

    return fit


@dataclasses.dataclass
class IKResult:
    """One clip fitted.

    - `motion`: the fitted motion (`None` from `batch ik`, which writes it window by window).
    - `residuals (frames, joints)`: the distance of each matched bone to its target, NaN where
      the joint is missing.
    - `joints`, `bones`: the matched joint and bone names, in the same order; `ignored`: the
      joints matching no bone, or never seen.
    - `scale`: what the trajectories were multiplied by; `size`: the skeleton's rest extent.
    - `mismatch`: the largest relative difference between a matched segment's length in the
      rest pose and in the scaled trajectories (median over frames); 1 where the rig's
      segment has no length (a zero-offset End Site) and the trajectories' has one.
    - `windows`: the windows solved; `compiled`: how many of them compiled.
    """

    motion: Motion | None
    residuals: np.ndarray
    joints: tuple[str, ...]
    bones: tuple[str, ...]
    ignored: tuple[str, ...]
    scale: float
    size: float
    mismatch: float
    windows: int
    compiled: int

    # a chunk of frames at a time: the residuals of a long take may be a scratch file's map
    def rms(self) -> float:
        count, total = 0, 0.0
        for a, b in spans(len(self.residuals)):
            r = self.residuals[a:b]
            r = r[np.isfinite(r)]
            count, total = count + r.size, total + float(np.sum(r * r))
        return math.sqrt(total / count) if count else 0.0

    def max(self) -> float:
        return float(self.joint_max().max(initial=0.0))

    def joint_max(self) -> np.ndarray:
        """Per joint, its largest finite residual (-1 where it has none)."""
        worst = np.full(self.residuals.shape[1], -1.0)
        for a, b in spans(len(self.residuals)):
            r = self.residuals[a:b]
            worst = np.maximum(worst, np.where(np.isfinite(r), r, -1.0).max(0, initial=-1.0))
        return worst

    def p95(self) -> float:
        """The 95th percentile of the finite residuals (0 when none is)."""
        p = percentile(self.residuals, 95)
        return 0.0 if math.isnan(p) else p

    def measured(self) -> int:
        """How many residuals are finite (joint frames fitted)."""
        return sum(
            int(np.isfinite(self.residuals[a:b]).sum()) for a, b in spans(len(self.residuals))
        )

    def frames_over(self, tol: float) -> int:
        """Frames where some joint is further than `tol` (skeleton units) from its target."""
        return sum(
            int((np.nan_to_num(self.residuals[a:b], nan=0.0) > tol).any(1).sum())
            for a, b in spans(len(self.residuals))
        )


def fit_clip(
    skeleton,
    trajectories: Trajectories,
    *,
    mapping: Mapping[str, str | None] | None = None,
    scale: float | str = 1.0,
    fps: float | None = None,
    window: int = WINDOW,
    steps: int = STEPS,
    rest_weight: float = REST_WEIGHT,
    solver=None,
    source: str = "trajectories",
    scratch=None,
) -> IKResult:
    """Fit `skeleton`'s rotations (and root position) to `trajectories` (see the module's
    docstring).

    **Arguments:**
    - `mapping`: `{joint: bone}` for joints whose names do not match (see `match_joints`).
    - `scale`: factor the positions are multiplied by before fitting (e.g. 100 for metres onto
      a centimetre rig), or `"auto"`: the median ratio of the skeleton's segment lengths to
      the trajectories'.
    - `fps`: the motion's rate when the trajectories do not carry one (default 30).
    - `window`: frames per `solve_clip` call; `steps`: solver iterations per frame.
    - `rest_weight`: the pull towards the closed-form start; `solver`: default
      `LevenbergMarquardt()`.
    - `source`: the name used in error messages (the file).
    - `scratch`: the folder of a long take's scratch files (default: the system's temporary
      folder, which may be memory: give a folder on disk for takes of hours).
    """
    fit = Fit(
        skeleton,
        trajectories,
        mapping=mapping,
        scale=scale,
        fps=fps,
        source=source,
        scratch=scratch,
    )
    parts = list(fit.windows(window=window, steps=steps, rest_weight=rest_weight, solver=solver))
    root = np.concatenate([p.root for p in parts])
    rot = np.concatenate([p.rotations for p in parts])
    if fit.frame.is_identity:
        motion = Motion(Pose(root, rot), fit.fps)
    else:
        motion = Motion(fit.full_pose(root, rot), fit.fps)
    return fit.result(motion, np.concatenate([p.residuals for p in parts]))


class FitWindow(NamedTuple):
    """One window of a fit: frames `start..start + len`, the fitted `root (m, 3)` and unit
    local `rotations (m, bones, 4)`, the `residuals (m, joints)` (NaN where a joint is
    missing), and whether its solve compiled."""

    start: int
    root: np.ndarray
    rotations: np.ndarray
    residuals: np.ndarray
    compiled: bool


class Fit:
    """A clip's fit prepared: joints matched, the scale found, the targets scaled and their
    gaps filled for the start, the whole clip's only state (a float64 position and a flag per
    joint and frame, in scratch files in `scratch` when large: `jaxik.batch._scratch`).
    `windows()` then fits the clip a window at a time, so that a long take's fit, start and
    residual FK are never held whole (`batch ik` writes each window as it comes); `fit_clip`
    collects them.

    **Attributes:** `pairs` (joint index, bone) used, `ignored` joint names, `scale`, `size`,
    `mismatch`, `fps`, `num_frames`, `windows_done`, `compiled` (as in `IKResult`)."""

    def __init__(
        self,
        skeleton,
        trajectories: Trajectories,
        *,
        mapping=None,
        scale=1.0,
        fps=None,
        source: str = "trajectories",
        scratch=None,
    ):
        pairs, ignored = match_joints(skeleton, trajectories.names, mapping, source)
        n = trajectories.num_frames
        if n == 0:
            raise ValueError(f"{source}: no frames")
        bones = [b for _, b in pairs]
        prepared = prepare(
            skeleton, trajectories.positions, [j for j, _ in pairs], bones, scale, source, scratch
        )
        self.full = skeleton
        self.frame = fit_root(skeleton, bones, prepared)
        if not self.frame.is_identity:
            # the fit moves the moving root; the static bones above it keep their rest pose,
            # and a joint matched to one of them (an origin bone's fixed trajectory) is dropped
            keep = [k for k, b in enumerate(bones) if b in self.frame.bones]
            dropped = [trajectories.names[pairs[k][0]] for k in range(len(pairs)) if k not in keep]
            ignored = list(ignored) + dropped
            pairs = [(pairs[k][0], self.frame.bones.index(pairs[k][1])) for k in keep]
            bones = [b for _, b in pairs]
            prepared = prepared.subset(keep)
            skeleton = self.frame.skeleton
        # A joint never seen stays a target, off at every frame: clips of a library that lack
        # a joint here and there share one program. It is reported with the unmatched ones.
        seen = prepared.seen
        ignored += [trajectories.names[j] for k, (j, _) in enumerate(pairs) if not seen[k]]
        self.skeleton, self.pairs, self.names = skeleton, pairs, trajectories.names
        self.bones, self.seen, self.ignored = bones, seen, tuple(ignored)
        self.targets, self.valid = prepared.targets, prepared.valid  # filled where not valid
        self.scale, self.mismatch = prepared.scale, prepared.mismatch
        self.size, self.num_frames = size_of(skeleton), n
        self.fps = trajectories.fps or fps or 30.0
        self.windows_done = self.compiled = 0

    def windows(
        self,
        *,
        window: int = WINDOW,
        steps: int = STEPS,
        rest_weight: float = REST_WEIGHT,
        solver=None,
    ):
        """The fit, window by window (`FitWindow`s in order): the closed-form start and
        `solve_clip` on `window` frames (the last window padded with its last frame), and the
        residuals from FK of the fitted window."""
        import jax.numpy as jnp

        from ..solvers import LevenbergMarquardt, PositionTarget, Problem

        if window < 1 or steps < 1:
            raise ValueError(f"window and steps must be positive, got {window} and {steps}")
        sk, n, bones = self.skeleton, self.num_frames, self.bones
        solver = LevenbergMarquardt() if solver is None else solver
        program = _program(int(steps))
        size_w = min(window, SHORT) if n <= SHORT else window
        dtype = jnp.result_type(float)
        shown = np.flatnonzero(self.seen)
        self.windows_done = self.compiled = 0  # this pass's
        for a in range(0, n, size_w):
            b = min(a + size_w, n)
            idx = np.minimum(np.arange(a, a + size_w), n - 1)  # pad with the last frame
            full = np.full((b - a, sk.num_bones, 3), np.nan)
            full[:, bones] = np.where(self.seen[:, None], self.targets[a:b], np.nan)
            start = _closed_form(sk, full)
            valid, goal = (
                self.valid[idx],
                np.where(self.valid[idx, :, None], self.targets[idx], 0.0),
            )
            targets = [
                PositionTarget(
                    bone, jnp.asarray(goal[:, k], dtype), jnp.asarray(valid[:, k], dtype)
                )
                for k, bone in enumerate(bones)
            ]
            problem = Problem(sk, targets, rest_weight=rest_weight, scale=self.size)
            pad = np.minimum(np.arange(size_w), b - a - 1)
            pose0 = Pose(
                jnp.asarray(start.root_position[pad], dtype),
                jnp.asarray(start.rotations[pad], dtype),
            )
            before = compilations()
            pose = program(problem, pose0, solver)
            compiled = compilations() > before
            self.windows_done += 1
            self.compiled += compiled
            root = np.asarray(pose.root_position, np.float64)[: b - a]
            rot = _npquat.normalize(np.asarray(pose.rotations, np.float64)[: b - a])
            fitted, _ = fk_frames(sk, Pose(root, rot))
            res = np.linalg.norm(
                np.asarray(fitted, np.float64)[:, bones] - self.targets[a:b], axis=-1
            )
            res = np.where(self.valid[a:b], res, np.nan)
            yield FitWindow(a, root, rot, res[:, shown], compiled)

    def full_pose(self, root: np.ndarray, rotations: np.ndarray) -> Pose:
        """A fitted window's pose on the rig given (the static bones above the moving root at
        their rest pose), with the offsets as translations where it has position channels."""
        if self.frame.is_identity:
            return _with_offsets(self.full, Pose(root, rotations))
        sk, m = self.full, len(root)
        off = np.asarray(sk.offsets, np.float64)
        base = Pose(
            np.broadcast_to(off[0], (m, 3)),
            np.broadcast_to(np.asarray(sk.rest_rotations, np.float64), (m, sk.num_bones, 4)),
            np.broadcast_to(off, (m, *off.shape)),
        )
        fitted = Motion(Pose(root, rotations), self.fps)
        return self.frame.restore(fitted, Motion(base, self.fps)).pose

    def result(self, motion: Motion | None, residuals: np.ndarray) -> IKResult:
        """The `IKResult` of the fitted `motion` (None where it was written, not kept) and its
        windows' `residuals`."""
        pairs = [p for p, s in zip(self.pairs, self.seen, strict=True) if s]
        return IKResult(
            motion,
            residuals,
            tuple(self.names[j] for j, _ in pairs),
            tuple(self.skeleton.names[b] for _, b in pairs),
            self.ignored,
            self.scale,
            self.size,
            self.mismatch,
            self.windows_done,
            self.compiled,
        )


def _save_residuals(path: Path, r: IKResult, about: dict) -> None:
    """`residuals (frames, joints)` float32, `joints`, `bones` and the arrays of `about`: an
    `.npz` written atomically, the residuals a chunk at a time."""
    with atomic_file(path, "residuals") as f, zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as zf:
        with zf.open("residuals.npy", "w", force_zip64=True) as member:
            write_npy_header(member, r.residuals.shape, "<f4")
            for a, b in spans(len(r.residuals)):
                member.write(np.ascontiguousarray(r.residuals[a:b], "<f4").data)
        for key, value in (("joints", r.joints), ("bones", r.bones), *about.items()):
            with zf.open(f"{key}.npy", "w") as member:
                np.lib.format.write_array(member, np.asarray(value))


# windows in this process whose solve compiled (a rig's first, or a new joint set)
_COMPILED = [0]


class IK:
    """The `batch ik` job: every trajectory file fitted onto one skeleton (`fit_clip`),
    written as BVH (`a.npz` -> `a.npz.bvh`, as `output_name` says) with its residuals
    (`a.npz.residuals.npz`: `residuals (frames, joints)`, `joints`, `bones`). The manifest and
    `index.json` list per clip the joints used and left out, the scale, the bone-length
    mismatch and the residuals (RMS, 95th percentile, largest, the worst joint, frames off by
    more than `tol`), in skeleton units and sizes; the summary adds them up.

    **Arguments:**
    - `skeleton`: the `Skeleton` to fit (`jaxik.io.load_character(path).skeleton`; the
      output BVH keeps its channel layout).
    - `tol`: the residual, as a fraction of the skeleton's size, beyond which a frame counts
      as off (default 0.01).
    - the rest as `fit_clip`.
    """

    name = "ik"
    suffixes = TRAJECTORY_SUFFIXES + SUFFIXES

    @staticmethod
    def programs() -> int:
        """Windows in this process so far whose solve compiled (one per rig, joint set and
        window size; measured with `compilations`)."""
        return _COMPILED[0]

    def __init__(
        self,
        skeleton,
        *,
        mapping: Mapping[str, str | None] | None = None,
        scale: float | str = 1.0,
        fps: float | None = None,
        window: int = WINDOW,
        steps: int = STEPS,
        rest_weight: float = REST_WEIGHT,
        tol: float = 0.01,
    ):
        if window < 1:
            raise ValueError(f"window must be a positive number of frames, got {window}")
        if steps < 1:
            raise ValueError(f"steps must be at least 1, got {steps}")
        if scale != "auto" and not (isinstance(scale, int | float) and scale > 0):
            raise ValueError(f"scale must be a positive number or 'auto', got {scale!r}")
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps}")
        if not (math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a positive fraction of the skeleton's size, got {tol}")
        if rest_weight < 0:
            raise ValueError(f"rest_weight must be non-negative, got {rest_weight}")
        self.skeleton = skeleton
        self.tol = float(tol)
        self.options = dict(
            mapping=dict(mapping or {}),
            scale=scale,
            fps=fps,
            window=int(window),
            steps=int(steps),
            rest_weight=float(rest_weight),
        )

    def load(self, clip: Clip):
        """The clip itself: `run_clip` reads it, its scratch files beside the outputs."""
        return clip

    def settings(self) -> dict:
        sk = self.skeleton
        rig = hashlib.sha256(repr((sk.names, sk.parents, sk.channels)).encode())
        for a in (sk.offsets, sk.rest_rotations):
            rig.update(np.asarray(a, np.float64).tobytes())
        return {**self.options, "tol": self.tol, "skeleton": rig.hexdigest()}

    def run_clip(self, trajectories, clip: Clip, out_dir: Path) -> Outcome:
        from ..io import BVHWriter

        sk = self.skeleton
        if isinstance(trajectories, Clip):
            Path(out_dir).mkdir(parents=True, exist_ok=True)  # the scratch files' folder
            trajectories = read_trajectories(trajectories.path, scratch=out_dir)
        several = len(trajectories) > 1
        outputs, frames, motions, problems = [], 0, [], []
        metrics = {"joint frames": 0.0, "frames off": 0.0}
        opts = {k: self.options[k] for k in ("mapping", "scale", "fps")}
        solve = {k: self.options[k] for k in ("window", "steps", "rest_weight")}
        for name, traj in trajectories.items():
            rel = output_name(clip.rel, name if several else None, ".bvh")
            res_rel = output_name(clip.rel, name if several else None, ".residuals.npz")
            for target in (rel, res_rel):
                (Path(out_dir) / target).parent.mkdir(parents=True, exist_ok=True)
            fit = Fit(sk, traj, source=clip.rel, scratch=out_dir, **opts)
            residuals = empty((fit.num_frames, int(fit.seen.sum())), np.float64, out_dir)
            with BVHWriter(Path(out_dir) / rel, sk, fit.num_frames, fit.fps) as writer:
                for w in fit.windows(**solve):
                    writer.write(fit.full_pose(w.root, w.rotations))
                    residuals[w.start : w.start + len(w.residuals)] = w.residuals
            r = fit.result(None, residuals)
            fps = fit.fps
            del fit  # the targets, before the figures
            _COMPILED[0] += r.compiled
            about = {
                "source": clip.rel,
                # none for trajectories handed over in memory, with no file behind them
                "source_sha256": clip.digest if Path(clip.path).exists() else "",
                "units": "the skeleton's",
                "scale": np.float64(r.scale),
                "end_sites": np.asarray(sk.end_sites, bool),
                "fps": np.float64(exact_fps(fps)),
                "fps_as_read": np.float64(fps),
            }
            _save_residuals(Path(out_dir) / res_rel, r, about)
            outputs += [rel, res_rel]
            frames += traj.num_frames
            worst = r.joint_max()  # a pass over the residuals; `r.max()` is its largest
            largest = float(worst.max(initial=0.0))
            off = r.frames_over(self.tol * r.size)
            motions.append(
                {
                    "animation": name,
                    "frames": traj.num_frames,
                    "joints": len(r.joints),
                    "ignored": list(r.ignored),
                    "scale": round(r.scale, 9),
                    "length_mismatch": round(r.mismatch, 6),
                    "size": round(r.size, 6),
                    "residual_rms": round(r.rms(), 6),
                    "residual_p95": round(r.p95(), 6),
                    "residual_max": round(largest, 6),
                    "residual_max_sizes": round(largest / r.size, 6),
                    "worst_joint": r.joints[int(worst.argmax())],
                    "frames_off": off,
                    "windows": r.windows,
                    "windows_compiled": r.compiled,
                }
            )
            metrics["joint frames"] += float(r.measured())
            metrics["frames off"] += off
            if off:
                problems.append(
                    (f"{name}: " if several else "")
                    + f"{off} of {traj.num_frames} frames off their targets by more than "
                    f"{self.tol:g} of the skeleton's size (largest {largest / r.size:.3g} sizes, "
                    f"at {r.joints[int(worst.argmax())]})"
                )
            metrics["max residual (sizes)"] = max(
                metrics.get("max residual (sizes)", 0.0), largest / r.size
            )
        return Outcome(outputs, frames, metrics, info={"motions": motions}, problems=problems)


def fit_root(skeleton, bones: list[int], prepared) -> RootFrame:
    """The bone a fit moves: from the top of the tree down, a bone whose target (if it has
    one) stays put passes the role to the one child below which every other matched bone
    lies, when that child can translate (position channels, or a rig built in code). So an
    `Armature` or a `joint_Root` at the origin above `Hips` stays at rest, and the pelvis
    carries the motion, as in the rig's own files."""
    matched = dict(zip(bones, range(len(bones)), strict=True))
    tol = 1e-6 * size_of(skeleton)
    chans = skeleton.channels
    b = 0
    while True:
        k = matched.get(b)
        if k is not None and prepared.moves(k, tol):
            break
        below = {m for m in matched if m != b and m in set(skeleton.subtree(b))}
        holder = [c for c in skeleton.children(b) if below <= set(skeleton.subtree(c))]
        if not below or not holder:
            break
        c = holder[0]
        if chans is not None and not any(x.endswith("position") for x in chans[c]):
            break
        b = c
    return moving_root(skeleton, None, b)


def _with_offsets(skeleton, pose: Pose) -> Pose:
    """The pose with the skeleton's offsets as translations when the skeleton has position
    channels below the root (a BVH then writes them; the fit keeps every bone's length)."""
    chans = skeleton.channels
    if pose.translations is not None:
        return pose
    if chans is None or not any(c.endswith("position") for cs in chans[1:] for c in cs):
        return pose
    off = np.asarray(skeleton.offsets, np.float64)
    trans = np.broadcast_to(off, (pose.rotations.shape[0], *off.shape)).copy()
    return Pose(pose.root_position, pose.rotations, trans)
