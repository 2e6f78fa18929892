"""`edit`: the level loop of a hierarchical displacement edit (solve IK at the constrained
frames, fit a B-spline level to the displacements, apply it, stop when every constraint
holds) and its final report; the method is described in `jaxik.editing`."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from .. import _concrete, _npquat, quat
from .._bspline_basis import refine_points
from .._bspline_fits import default_rcond, evaluate_padded, fit_qi_grouped, weight_groups
from .._xla import device_array, filter_jit
from ..bspline import (
    BSpline,
)
from ..fk import indexed, kept_fk, pad_frames
from ..pose import Motion, Pose
from ..rootframe import RootFrame, constraint_bones, moving_root
from ..skeleton import Skeleton
from ..solvers import LimbMap, WholeBody
from ..solvers._wholebody import clip_hinges
from ._constraints import Lock, Pin, Reach, ease_frames, host_value, true_runs
from ._layers import DisplacementLayer, displace
from ._plan import (
    ROOT_COARSER,
    Constraints,
    Plan,
    cell_mask,
    constraint_errors,
    default_solver,
    ik_length_scale,
    limb_end_bones,
    plan_edit,
    reachability,
    root_acceleration,
    solve_bucket,
)
from ._report import ConstraintReport, Edit, EditReport, LevelReport, UnreachableError

if TYPE_CHECKING:
    from ..ground import Up


def edit(
    skeleton: Skeleton,
    motion: Motion,
    constraints: Sequence[Reach | Pin | Lock],
    *,
    root: str | int | None = None,
    ease: float | None = None,
    keep_ends: bool = True,
    up_axis: int | str | Up | None = None,
    max_root_shift: float | None = None,
    root_weight: float = 1.0,
    check_reach: bool = True,
    base_cells: int | None = None,
    max_levels: int | None = None,
    tol: float | None = None,
    solver=None,
    ik_steps: int = 30,
    rest_weight: float = 1e-3,
    progress: Callable[[LevelReport], None] | None = None,
) -> Edit:
    """Edit a motion so that constraints hold, with a hierarchical displacement map.

    **Arguments:**
    - `skeleton`, `motion`: the base motion.
    - `constraints`: `Reach`, `Pin` and `Lock` objects.
    - `root`: the moving root (a bone name or index); by default the first bone from the top
      whose channels move over the clip (`jaxik.moving_root`). Every root term (the IK's root
      translation and root-stay pull, `max_root_shift`, the report's root figures, the up
      axis and floor) acts on it; the static bones above it are never changed.
    - `ease`: default blend in/out, in frames, for constraints without their own; default
      0.5 s at the clip's fps (at least 3 frames). Outside every target's frames plus ease the
      edit is exactly zero on every channel.
    - `keep_ends`: shrink an ease that would reach the clip's first or last frame, with a
      warning naming the constraint, so the clip's ends (where takes are cut and joined)
      stay as they are; `False` keeps every ease (a window of a longer clip).
    - `up_axis`: `"X"`/`"Y"`/`"Z"` (or 0/1/2) to override the up axis; by default it and the
      standing height come from the motion (`jaxik.ground.estimate_up`).
    - `max_root_shift`: about the farthest the root may move for the edit (the IK samples
      are capped; the fitted curve may pass it by a few per cent); default 10 % of the
      standing height. Targets beyond the chain's length plus this from the root are
      unreachable.
    - `root_weight`: IK weight of the pull that keeps the root where it is (a target weighs 1,
      a joint's pull `rest_weight`), so the joints do the reaching; 0 lets the root move as
      freely as the joints (up to `max_root_shift`).
    - `check_reach`: raise `UnreachableError` before solving when a target is out of reach;
      `False` solves anyway (the report marks the failures).
    - `base_cells`: cells of the coarsest level; default a cell width of a third of the
      smallest ease, so the coarsest level is one smooth bump the width of the blend.
    - `max_levels`: most levels to fit. Cells double per level up to about one cell per frame;
      levels past that refit the remaining error at that finest size. Default: up to 4 such
      extra passes.
    - `tol`: stop once every constraint is within this distance; default `1e-3` of the
      standing height.
    - `solver`: the IK solver for the solved frames; default the paper's whole-body solver
      (`jaxik.solvers.WholeBody`, limbs in closed form) when every target is on a hand or
      foot (or a pinned toe) of an unlocked limb that `guess_limbs` recognises,
      Levenberg-Marquardt otherwise.
    - `ik_steps`: IK iterations per level.
    - `rest_weight`: pull of the IK towards the current pose (minimal displacement).
    - `progress`: called with each level's report as it finishes.

    **Returns:** `Edit(motion, layer, report)`; `report.converged` is true only when every
    constraint holds, and `report.failed` names those that do not.

    **Derivatives:** `jax.grad`, `jvp`, `jacfwd` and `jacrev` of a function of the edited
    motion (or layer) with respect to the positions and rotations of `Reach` and `Pin`
    targets work, run eagerly (not under `jax.jit`: the levels, the safeguard's steps and the
    stop are decided on the values). They are the derivatives of the edit so decided, each
    IK solve by the implicit function theorem, so they match differences of the edit where
    its solves converge (`rest_rtol=0` in the solver). On a rig whose moving root is below
    static bones the edit does not differentiate.
    """
    for c in constraints:
        if _traced(c) and any(
            host_value(x) is None for x in (c.position, c.rotation) if x is not None
        ):
            raise ValueError(
                f"{c.name}: edit decides its levels from the values of its targets, so it "
                "runs outside jax.jit (jax.grad, jvp, jacfwd and jacrev of it work)"
            )
    frame = moving_root(skeleton, motion, root)
    if not frame.is_identity and any(_traced(c) for c in constraints):
        raise ValueError(
            f"edit differentiates only on a rig whose moving root is bone 0; here it is "
            f"{frame.name!r}, below static bones"
        )
    if frame.is_identity:
        out = _edit_rooted(skeleton, motion, constraints, **kwargs_of(locals()))
        return Edit(out.motion, out.layer, _named_root(out.report, frame))
    reduced = frame.reduce(motion)
    out = _edit_rooted(
        frame.skeleton, reduced, constraint_bones(frame, constraints), **kwargs_of(locals())
    )
    full = frame.restore(out.motion, motion, reduced)
    return Edit(full, _lift_layer(frame, out.layer, motion), _named_root(out.report, frame))


def kwargs_of(scope: dict) -> dict:
    """The keyword arguments of `edit` that pass on unchanged to the rooted edit."""
    return {k: scope[k] for k in _PASSED}


_PASSED = (
    "ease",
    "keep_ends",
    "up_axis",
    "max_root_shift",
    "root_weight",
    "check_reach",
    "base_cells",
    "max_levels",
    "tol",
    "solver",
    "ik_steps",
    "rest_weight",
    "progress",
)


def _lift_layer(frame: RootFrame, layer: DisplacementLayer, motion: Motion) -> DisplacementLayer:
    """The reduced rig's layer as the full rig's: the root channels move the moving root's
    translation in its (static) parent's frame, each bone's rotation channels go to its bone."""
    inv = _npquat.conjugate(frame.static_rotation(motion))
    levels = []
    cols = (3 + 3 * np.asarray(frame.bones)[:, None] + np.arange(3)).ravel()
    for lv in layer.levels:
        cp = np.asarray(lv.control_points, np.float64)
        full = np.zeros((cp.shape[0], 3 + 3 * frame.full.num_bones))
        full[:, :3] = _npquat.rotate(inv, cp[:, :3])
        full[:, cols] = cp[:, 3:]
        levels.append(BSpline(jnp.asarray(full, lv.control_points.dtype), lv.t0, lv.t1))
    return DisplacementLayer(
        tuple(levels),
        frame.full.names,
        layer.num_frames,
        layer.fps,
        layer.scale,
        frame.name,
    )


def _named_root(report: EditReport, frame: RootFrame) -> EditReport:
    return dataclasses.replace(report, root=frame.describe())


def _edit_rooted(
    skeleton: Skeleton,
    motion: Motion,
    constraints: Sequence[Reach | Pin | Lock],
    *,
    ease,
    keep_ends,
    up_axis,
    max_root_shift,
    root_weight,
    check_reach,
    base_cells,
    max_levels,
    tol,
    solver,
    ik_steps,
    rest_weight,
    progress,
) -> Edit:
    """`edit` on a rig whose bone 0 is the moving root."""
    from ..ground import estimate_up

    t_start = time.perf_counter()
    n = motion.num_frames
    if n < 2:
        raise ValueError("edit needs a motion of at least 2 frames")
    # Every program sees the clip padded to a bucket of frames (the last frame repeated), so
    # takes of other lengths run the programs compiled for the first; per-frame results are
    # those of the clip itself, and the padding is cut off on the host.
    padded = pad_frames(motion.pose, solve_bucket(n))
    # The programs see bones by index only, so rigs that differ only in their bone names (a
    # prefix, another naming scheme) share them; the IK too unless the caller's solver names
    # bones.
    anonymous = indexed(skeleton)
    world = kept_fk(anonymous, padded)
    world_pos = np.asarray(world.positions, np.float64)[:n]
    world_rot = np.asarray(world.rotations, np.float64)[:n]
    up = estimate_up(skeleton, motion, up_axis, positions=world_pos)
    height = up.height
    tol = 1e-3 * height if tol is None else float(tol)
    if not tol >= 0:
        raise ValueError(f"tol must be a non-negative length, got {tol}")
    if not rest_weight >= 0:
        raise ValueError(f"rest_weight must be a non-negative number, got {rest_weight!r}")
    if not root_weight >= 0:
        raise ValueError(f"root_weight must be a non-negative number, got {root_weight!r}")
    default_ease = 0.5 * motion.fps if ease is None else ease_frames(ease, "edit")
    max_root_shift = 0.1 * height if max_root_shift is None else float(max_root_shift)
    if not max_root_shift >= 0:
        raise ValueError(f"max_root_shift must be a non-negative length, got {max_root_shift}")

    chosen = solver is None
    if chosen:
        solver = default_solver(skeleton, constraints)
    if chosen and isinstance(solver, WholeBody) and solver.hinges is None:
        # the limbs bend about the clip's own hinges (as data: every clip of a rig shares the
        # compiled solve), so a level that carries an elbow past straight bends it back the
        # way the input bends, not the way the rest pose guesses
        hinges = clip_hinges(skeleton, world_rot, world_pos, solver.limbs)
        dt = motion.pose.rotations.dtype
        limbs = _indexed(skeleton, solver.limbs)
        solver = WholeBody(limbs, solver.solver, _data(hinges, dt))
    ik_skeleton = anonymous if chosen else skeleton
    plan = plan_edit(
        skeleton,
        motion,
        constraints,
        world_pos,
        world_rot,
        default_ease,
        root_weight,
        limb_end_bones(skeleton, solver),
        keep_ends,
    )
    unreachable = reachability(skeleton, plan, world_pos, max_root_shift, tol)
    if unreachable and check_reach:
        raise UnreachableError(unreachable)
    cons, locked = plan.cons, plan.locked
    # a target being differentiated: the levels are decided on the primal's values and every
    # array the result is made of stays traced (device ops, not host ones)
    traced = _concrete.traced(cons.positions, cons.rotations)
    host = host_value if traced else np.asarray
    # The Jacobian solvers take the locks as data (a mask), so a lock added or removed
    # compiles nothing. `WholeBody` takes them as structure: there a lock that moves nothing
    # in the IK (its bone is not above a target and carries no orientation target) is left
    # out, so locking a head or a neck compiles nothing new either. The fit keeps every
    # locked bone's channels at zero.
    if isinstance(solver, WholeBody):
        above = {b for t in (*cons.pos_bones, *cons.rot_bones, 0) for b in skeleton.ancestors(t)}
        ik_locked = tuple(b for b in locked if b in above | set(cons.rot_bones))
        lock_mask = None
    else:
        ik_locked = ()
        mask = np.zeros(skeleton.num_bones)
        mask[list(locked)] = 1.0
        lock_mask = jax.device_put(mask.astype(motion.pose.rotations.dtype))  # no program

    if base_cells is None:
        base_cells = max(1, math.ceil((n - 1) / max(plan.min_ease / 3.0, 1.0)))
    if base_cells < 1:
        raise ValueError(f"base_cells must be at least 1, got {base_cells}")
    finest = base_cells
    while finest < n - 1:
        finest *= 2
    if max_levels is None:
        # double up to about one cell per frame, then up to 4 more passes at that finest level
        max_levels = int(round(math.log2(finest / base_cells))) + 5
    if max_levels < 1:
        raise ValueError(f"max_levels must be at least 1, got {max_levels}")

    frames = plan.frames
    # the edit's numbers are put on the device as data (`_data`): converted by jnp, each
    # would be a program of its own, compiled again in every process
    ik_scale = _data(ik_length_scale(skeleton), motion.pose.rotations.dtype)
    dtype = motion.pose.rotations.dtype
    pull = _data(rest_weight, dtype)  # data: no recompile
    cap = _data(max_root_shift, dtype)
    root_rows = np.asarray(motion.pose.root_position)
    input_root = _data(root_rows[frames], dtype) if len(frames) else None
    hold = np.asarray(plan.hold, dtype)  # the errors are weighed on the host
    times = _data(frames, dtype)
    at = device_array(frames, np.int32)  # the solved frames' rows, gathered in a program
    t_end = float(n - 1)
    last = _data(t_end, dtype)  # data: clips of other lengths share the programs
    all_frames = _data(np.arange(len(padded.root_position)), dtype)
    # the fit's buffer is padded too: one size for every clip length of a frame bucket (the
    # finest lattice is under twice the frames), rows past a level's cells are zero
    size = solve_bucket(max(finest, 2 * (len(padded.root_position) - 1)))

    current = padded  # every frame of the clip, padded
    levels: list[BSpline] = []
    reports: list[LevelReport] = []
    initial = 0.0
    if len(frames):
        err = host(_errors(anonymous, _take(current, at), cons)) * hold
        initial = float(err.max())
        channel_weights = _channel_weights(skeleton, cons, locked) * plan.valid[:, None]
        columns, group = weight_groups(channel_weights, channel_weights.shape[1])
        # the count of weight patterns is a shape of the fit: padded with unused zero
        # columns to a bucket, so edits of other frames or bones reuse one compiled fit
        spare = solve_bucket(columns.shape[1]) - columns.shape[1]
        columns = np.concatenate([columns, np.zeros((columns.shape[0], spare))], axis=1)
        weights = device_array(columns, dtype)
    converged = initial <= tol
    level = 0
    while not converged and level < max_levels:
        t0 = time.perf_counter()
        cells = min(base_cells * 2**level, finest)
        sub = _take(current, at)
        solved = _solve_frames(
            ik_skeleton, cons, sub, ik_locked, solver, ik_steps, pull, ik_scale, lock_mask
        )
        jax.block_until_ready(solved.rotations)
        t_ik = time.perf_counter() - t0
        m = np.int32(cells)
        mask = device_array(cell_mask(plan.support, cells, size, dtype)[:, None], dtype)
        fit_args = (sub, solved, input_root, cap, times, weights, group)
        cp = _times(_fit_level(*fit_args, m, last, size), mask)
        root_cells = max(base_cells, cells // ROOT_COARSER)
        if root_cells < cells:
            # The root is fitted on a lattice 4 times coarser (never coarser than the coarsest)
            # and refined exactly to this one: the root displacement stays a sum of smooth
            # bumps (a root curve as fine as the joints' is what makes the whole body pop),
            # while later levels can still correct it. The same compiled fit (cells are data).
            coarse = _fit_level(*fit_args, np.int32(root_cells), last, size)
            keep = cell_mask(plan.support, root_cells, size, dtype)[: root_cells + 3, None]
            xp = jnp if traced else np
            root = (coarse if traced else np.asarray(coarse))[: root_cells + 3, :3] * keep
            for _ in range(round(math.log2(cells // root_cells))):
                root = refine_points(root, xp)
            if traced:
                cp = cp.at[: cells + 3, :3].set(root)
            else:
                cp = np.array(cp)  # host: shapes change per level, so no eager op compiles
                cp[: cells + 3, :3] = root
                cp = jax.device_put(cp)
        # Safeguard: a level may overshoot where constraints of different frames compete;
        # halve it until the worst error does not grow (or drop it), so levels never hurt.
        prev = reports[-1].max_error if reports else initial
        for scale in (1.0, 0.5, 0.25, 0.0):
            trial = _apply_curve(sub, _times(cp, _data(scale, dtype)), m, times, last)
            err = host(_errors(anonymous, trial, cons)) * hold
            if err.max() <= prev or scale == 0.0:
                break
        if scale > 0.0:
            cp = _times(cp, _data(scale, dtype))
            # sliced on the host and put on the device as it is (no program per level size)
            kept = cp[: cells + 3] if traced else jax.device_put(np.asarray(cp)[: cells + 3])
            levels.append(BSpline(kept, 0.0, t_end))
            current = _apply_curve(current, cp, m, all_frames, last)
        else:
            err = host(_errors(anonymous, sub, cons)) * hold
        rep = LevelReport(
            level,
            cells,
            float(err.max()),
            float(err[plan.hold].mean()) if plan.hold.any() else 0.0,
            time.perf_counter() - t0,
            t_ik,
            scale,
        )
        reports.append(rep)
        if progress is not None:
            progress(rep)
        converged = rep.max_error <= tol
        level += 1

    if not levels:  # already satisfied: an empty (zero) layer
        levels.append(
            BSpline(
                jnp.zeros((base_cells + 3, 3 + 3 * skeleton.num_bones), dtype), 0.0, float(n - 1)
            )
        )
    layer = DisplacementLayer(tuple(levels), skeleton.names, n, motion.fps)
    after = kept_fk(anonymous, current) if current is not padded else world
    edited = Motion(_cut(current, n, traced), motion.fps) if current is not padded else motion
    before_world = (np.asarray(world.rotations)[:n], np.asarray(world.positions)[:n])
    after_world = (host(after.rotations)[:n], host(after.positions)[:n])
    report = _final_report(
        skeleton,
        motion,
        Motion(jax.tree.map(host, edited.pose), motion.fps) if traced else edited,
        (before_world, after_world),
        plan,
        unreachable,
        world_pos,
        tol,
        up,
        max_root_shift,
    )
    report = dataclasses.replace(
        report,
        levels=tuple(reports),
        initial_max_error=initial,
        constrained_frames=int(plan.valid.sum()),
        seconds=time.perf_counter() - t_start,
    )
    return Edit(edited, layer, report)


def _traced(c) -> bool:
    """Whether a constraint holds a value being differentiated."""
    return _concrete.traced(getattr(c, "position", None), getattr(c, "rotation", None))


def _indexed(skeleton: Skeleton, limbs: LimbMap) -> LimbMap:
    """`limbs` with bone indices for names."""
    chains = {k: tuple(skeleton.index(b) for b in v) for k, v in limbs.limbs().items()}
    spine = tuple(skeleton.index(b) for b in limbs.spine)
    hinges = {k: v for k, v in limbs.hinges}
    return LimbMap(skeleton.index(limbs.pelvis), spine, hinges=hinges, **chains)


def _cut(pose: Pose, n: int, traced: bool = False) -> Pose:
    """The first `n` frames of a padded pose (on the host: no program per clip length; a
    traced pose is sliced as it is)."""

    def cut(x):
        return x[:n] if traced else jax.device_put(np.asarray(x)[:n])

    t = pose.translations
    return Pose(cut(pose.root_position), cut(pose.rotations), None if t is None else cut(t))


def _final_report(
    skeleton,
    before: Motion,
    after: Motion,
    worlds,
    plan: Plan,
    unreachable,
    world_pos,
    tol,
    up,
    cap,
) -> EditReport:
    """The report of the edit `before` -> `after`; `worlds` are both motions' world
    `(rotations, positions)`."""
    after_pos = np.asarray(worlds[1][1], np.float64)
    flagged = {c.name: c for c in unreachable}
    out = []
    for c, b, (a, stop), e in plan.items:
        if e is None:
            target = world_pos[a:stop, b]
        else:
            target = host_value(c.position)
        err = float(np.linalg.norm(after_pos[a:stop, b] - target, axis=-1).max())
        d = flagged.get(c.name)
        out.append(
            ConstraintReport(
                c.name,
                skeleton.names[b],
                (a, stop),
                err,
                err <= tol,
                d.distance if d else float("nan"),
                d.limit if d else float("nan"),
            )
        )
    r0 = np.asarray(before.pose.root_position, np.float64)
    r1 = np.asarray(after.pose.root_position, np.float64)
    same = np.all(
        np.asarray(before.pose.rotations) == np.asarray(after.pose.rotations), axis=(1, 2)
    ) & np.all(r0 == r1, axis=1)
    inside = np.flatnonzero(plan.support)
    # the limbs' figures in each window, the worst of each; a middle joint moved by less than
    # 1 % of the height has no phases (its path is noise)
    from ._limbs import limb_figures

    windows = true_runs(plan.support)
    figs = [limb_figures(skeleton, *worlds, w, floor=1e-2 * up.height) for w in windows]
    return EditReport(
        levels=(),
        initial_max_error=0.0,
        tol=tol,
        converged=all(c.holds for c in out),
        constrained_frames=0,
        seconds=0.0,
        constraints=tuple(out),
        unchanged_frames=int(same.sum()),
        num_frames=before.num_frames,
        windows=tuple(true_runs(plan.support)),
        root_shift=float(np.linalg.norm(r1 - r0, axis=-1).max()),
        root_accel=root_acceleration(r1, inside),
        root_accel_original=root_acceleration(r0, inside),
        up=up.describe(),
        height=up.height,
        max_root_shift=cap,
        limb_speed=max((f.speed for f in figs), default=0.0),
        limb_speed_original=max((f.speed_input for f in figs), default=0.0),
        limb_demand=max((f.demand for f in figs), default=0.0),
        limb_excess=max((f.excess for f in figs), default=0.0),
        limb_phases=max((f.phases for f in figs), default=0),
        limb_end_phases=max((f.end_phases for f in figs), default=0),
        limb_flips=sum(f.flips for f in figs),
    )


def _channel_weights(skeleton: Skeleton, cons: Constraints, locked) -> np.ndarray:
    """Per solved frame and displacement channel, whether the IK there determines it.

    A bone's rotation is determined at a frame only if it lies on the path from the root to a
    bone constrained at that frame; elsewhere the IK leaves it alone (a zero that says
    nothing), and counting that zero would fight the constraints of other frames (a foot pin
    next to a hand reach would pull the arm back). So those samples get weight 0, and each
    channel is fitted from the frames that constrain it. Root translation is determined at
    every solved frame.
    """
    active = np.zeros((cons.pos_weights.shape[0], skeleton.num_bones), bool)
    pw, rw = np.asarray(cons.pos_weights) > 0, np.asarray(cons.rot_weights) > 0
    for bones, w in ((cons.pos_bones, pw), (cons.rot_bones, rw)):
        for k, b in enumerate(bones):
            for j in (b, *skeleton.ancestors(b)):
                active[:, j] |= w[:, k]
    active[:, list(locked)] = False
    root = np.ones((cons.pos_weights.shape[0], 3))
    return np.concatenate([root, np.repeat(active, 3, axis=1).astype(float)], axis=1)


@filter_jit
def _fit_level(sub, solved, input_root, cap, times, weights, group, cells, t_end, size):
    """One level's control points from the IK displacement samples, `(size + 3, channels)`.

    The root's total displacement from `input_root` is first limited to `cap`. Every channel
    is fitted from its own samples (`weights[:, group[c]]`); channels sharing a weight
    pattern share the local solves. `cells` is traced and the buffer padded to the finest
    lattice (`size`), so all levels of an edit run one compiled function; rows past
    `cells + 2` are zero. `t_end` (the clip's last frame) is data too.
    """
    total = solved.root_position - input_root
    n2 = jnp.sum(total * total, axis=-1, keepdims=True)
    # a root that did not move (0) has the derivative of an unlimited one, not a NaN
    norm = jnp.where(n2 > 0, jnp.sqrt(jnp.where(n2 > 0, n2, 1.0)), 0.0)
    limited = total * jnp.minimum(1.0, cap / jnp.maximum(norm, jnp.finfo(norm.dtype).tiny))
    d_root = input_root + limited - sub.root_position
    d_rot = quat.difference(sub.rotations, solved.rotations)
    values = jnp.concatenate([d_root, d_rot.reshape(d_rot.shape[0], -1)], axis=1)
    rcond = default_rcond(values.dtype)
    return fit_qi_grouped(times, values, weights, group, 0.0, t_end, rcond, cells, size)


@filter_jit
def _apply_curve(pose, control_points, cells, frames, t_end):
    """`pose (+) curve(frames)` for poses with a leading frame axis matching `frames`."""
    flat = evaluate_padded(control_points, cells, 0.0, t_end, frames)
    rot = flat[:, 3:].reshape(flat.shape[0], -1, 3)
    return displace(pose, flat[:, :3], rot)


@filter_jit
def _solve_frames(
    skeleton, cons: Constraints, sub: Pose, locked, solver, steps, rest_weight, scale, lock_mask
):
    """IK at every solved frame at once, each from its current pose.

    Module-level and jitted on its arguments (the constraint arrays are data), so repeated
    edits with the same solved frames, bones and solver reuse one compilation. The root-stay
    target pulls the root towards where it is with `root_weight`, far above the joints' pull
    (`rest_weight`), so the joints do the reaching and the root moves only for what they cannot
    reach; as it pulls towards the current pose, not the input, later levels can move the root
    further and the constraints are still met exactly (up to `max_root_shift`).
    """
    from .. import solvers as ik

    # the first bone's world position is the root position (no FK of the clip to find it)
    dt = jnp.result_type(sub.rotations.dtype, sub.root_position.dtype, skeleton.offsets.dtype)
    root = sub.root_position.astype(dt)
    targets = (
        [
            ik.PositionTarget(b, cons.positions[:, k], weight=cons.pos_weights[:, k])
            for k, b in enumerate(cons.pos_bones)
        ]
        + [
            ik.OrientationTarget(b, cons.rotations[:, k], weight=cons.rot_weights[:, k])
            for k, b in enumerate(cons.rot_bones)
        ]
        + [ik.PositionTarget(0, root, weight=cons.root_weights)]
    )
    problem = ik.Problem(
        skeleton,
        targets,
        locked=locked,
        rest_weight=rest_weight,
        scale=scale,
        lock_mask=lock_mask,
    )
    return ik.solve_clip(problem, Motion(sub, 1.0), solver, max_steps=steps).pose


# XLA:CPU's classic emitters (`jaxik._xla`): the whole-body IK compiles in less time and runs
# faster with them (benchmarks/RESULTS.md, "Start-up")
_errors = filter_jit(constraint_errors)


def _data(x, dtype):
    """A number or numpy array as device data of `dtype`; a value being differentiated stays
    the traced array it is."""
    return jnp.asarray(x, dtype) if _concrete.traced(x) else device_array(x, dtype)


@filter_jit
def _take(pose: Pose, rows) -> Pose:
    """Frames `rows` of a pose: kept, so a later process gathers without tracing."""
    return pose[rows]


@filter_jit
def _times(x, w):
    """`x * w` (a weight per row, or a number as data: one program for every value), kept as
    `_take` is."""
    return x * w
