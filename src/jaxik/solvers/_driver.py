"""The one IK driver loop, `solve`, `solve_clip` and implicit differentiation of solutions."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import lineax as lx
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..pose import Motion, Pose
from ..quat import safe_norm
from ._param import AbstractParam, norm
from ._problem import OrientationTarget, PositionTarget, Problem
from ._results import RESULTS
from ._solvers import AbstractIKSolver, AbstractIKState, LevenbergMarquardt

__all__ = ["Solution", "solve", "solve_clip"]


class Solution(eqx.Module):
    """What every IK solve returns, whatever the solver.

    - `pose`: the solved `Pose` (the best one found, finite whenever the inputs were).
    - `residual`: `|[r; sqrt(rest_weight) x]|`, the norm of the weighted residual (position
      errors divided by the problem's `scale`, rotation errors in radians, the rest term).
    - `target_errors`: `(targets,)` per-target errors: distances in skeleton units for
      position targets, angles in radians for orientation targets.
    - `steps`: number of solver steps taken.
    - `result`: a `RESULTS` item; `RESULTS[sol.result]` is its message.
    - `history`: with `history=True`, `(max_steps + 1,)` residual norms after each step
      (entry 0 is the initial pose), NaN after the last step; otherwise `None`.
    - `root_travel`: how far the root moved from `pose0`, in skeleton units: a target met by
      carrying the whole body there shows here (`Problem(root_weight=...)` holds it back).
    """

    pose: Pose
    residual: Float[Array, "*frames"]
    target_errors: Float[Array, "*frames targets"]
    steps: Int[Array, "*frames"]
    result: RESULTS
    history: Float[Array, "*frames steps"] | None = None
    root_travel: Float[Array, "*frames"] | None = None


class _Carry(eqx.Module):
    x: Float[Array, " n"]
    state: AbstractIKState  # its array leaves; the rest is closed over
    steps: Int[Array, ""]
    done: Bool[Array, ""]
    result: RESULTS
    best_x: Float[Array, " n"]
    best_cost: Float[Array, ""]
    history: Float[Array, " steps"] | None


def _run(param: AbstractParam, solver: AbstractIKSolver, max_steps: int, history: bool):
    """Drive `solver` on `param` with `lax.while_loop`; returns the best `x` found.

    A solver may return a `fresh` (unevaluated) state from `init`: the loop's first pass then
    only evaluates `x0` and is not counted as a step, so FK and the Jacobian are compiled once.
    """
    x0 = param.zeros()
    ok_in = param.inputs_finite()
    state0 = solver.init(param, x0)
    dyn0, static = eqx.partition(state0, eqx.is_array)
    done0, result0 = solver.terminate(param, x0, state0)
    result0 = RESULTS.where(ok_in, result0, RESULTS.nonfinite_input)
    done0 = done0 | ~ok_in
    if max_steps <= 0:
        result0 = RESULTS.where(done0, result0, RESULTS.max_steps_reached)
        done0 = done0 | ~state0.fresh
    hist0 = None
    if history:
        hist0 = jnp.full((max_steps + 1,), jnp.nan, x0.dtype)
        hist0 = hist0.at[0].set(jnp.where(state0.fresh, jnp.nan, jnp.sqrt(2.0 * state0.cost)))
    carry0 = _Carry(
        x0,
        dyn0,
        jnp.asarray(0, jnp.int32),
        done0,
        result0,
        x0,
        jnp.where(ok_in & ~state0.fresh, state0.cost, jnp.inf),
        hist0,
    )

    def cond(c: _Carry):
        return ~c.done

    def body(c: _Carry):
        state = eqx.combine(c.state, static)
        counted = ~state.fresh
        x, state = solver.step(param, c.x, state)
        dyn, _ = eqx.partition(state, eqx.is_array)
        steps = c.steps + counted.astype(jnp.int32)
        cost = state.cost
        finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(x))
        better = finite & (cost < c.best_cost)
        done, result = solver.terminate(param, x, state)
        result = RESULTS.where(finite, result, RESULTS.nonfinite)
        done = done | ~finite
        out_of_steps = ~done & (steps >= max_steps)
        result = RESULTS.where(out_of_steps, RESULTS.max_steps_reached, result)
        hist = c.history
        if hist is not None:
            hist = hist.at[steps].set(jnp.sqrt(2.0 * cost))
        return _Carry(
            x,
            dyn,
            steps,
            done | out_of_steps,
            result,
            jnp.where(better, x, c.best_x),
            jnp.where(better, cost, c.best_cost),
            hist,
        )

    final = jax.lax.while_loop(cond, body, carry0)
    return final.best_x, final.steps, final.result, final.history


# ----------------------------------------------------------------------------------------------
# Implicit differentiation. The solution x* solves F(x*, theta) = grad_x f(x*, theta) = 0, so
# its tangent is dx* = -H^-1 dF (H = dF/dx, the exact Hessian of the objective at x*, and dF
# the derivative of F along the inputs' tangent). This is a forward-mode rule (a custom JVP):
# JAX transposes it for reverse mode, so jvp, jacfwd, jacrev, hessian and vmap all see the
# same derivative, and the loop itself is never differentiated.
#
# Without a rest term an under-determined problem (fewer residual rows than parameters, the
# usual case) has a whole manifold of solutions: H is singular along the null space of the
# residual Jacobian J, or nearly so (the second-order terms of a residual of 1e-8 leave
# eigenvalues of that size there, which a plain pseudo-inverse of H would invert). The tangent
# is taken in J's row space, the change of parameters that changes residuals, which is the
# minimum-norm change when the targets are met: with P the projector onto that row space,
# (P H P + s (I - P)) dx = -P dF (s only keeps the system well scaled; the right-hand side has
# no part outside P). A positive rest weight makes every direction count (P = I).


@eqx.filter_custom_jvp
def _solve_x(inputs, max_steps, history):
    problem, pose0, solver = inputs
    return _run(solver.parameterise(problem, pose0), solver, max_steps, history)


def _second_derivatives(diff, nondiff, x):
    """At `x`: the objective's Hessian `H` in `x`, its mixed derivatives `C` in the inputs
    `diff` and `x` (a tree like `diff`, each leaf with a trailing axis of `n`, so that `dF` is
    `C` contracted with the inputs' tangent), the residual Jacobian `J` and the rest weight.

    One forward pass per parameter over one reverse pass for the gradient in `x` and the
    inputs together. `C` is then a value like `H`, and the tangent depends on the inputs'
    tangent through that contraction only, which reverse mode transposes as cheaply; a
    forward pass along the inputs' tangent instead would be a second program as large as
    this one, and its transpose a third (measured: half the whole-body solve's compile time
    in both modes). The residual rows ride along: their tangents are the columns of `J`."""

    def objective(x, d):
        problem, pose0, solver = eqx.combine(d, nondiff)
        param = solver.parameterise(problem, pose0)
        r = param.residual_rows(x)
        return param.cost(r, x), (r, param.rest_weight)

    def parts(x):
        grads, (r, lam) = jax.grad(objective, argnums=(0, 1), has_aux=True)(x, diff)
        return (grads, r), lam

    ((hess, cross), J), lam = jax.jacfwd(parts, has_aux=True)(x)
    return hess, cross, J, lam


def _is_none(x) -> bool:
    return x is None


@_solve_x.def_jvp
def _solve_x_jvp(primals, tangents):
    inputs, max_steps, history = primals
    t_inputs = tangents[0]
    # the primal through the rule itself, so that a derivative of this tangent (hessian,
    # jacfwd of jacrev) is implicit too
    out = _solve_x(inputs, max_steps, history)
    x_star = out[0]
    t_out = jtu.tree_map(lambda _: None, out)
    no_tangent = jtu.tree_map(_is_none, t_inputs, is_leaf=_is_none)
    nondiff, diff = eqx.partition(inputs, no_tangent, is_leaf=_is_none)
    if not jtu.tree_leaves(diff):
        return out, t_out
    hess, cross, J, lam = _second_derivatives(diff, nondiff, x_star)
    d_grad = sum(
        jnp.tensordot(t, c, axes=t.ndim)
        for t, c in zip(jtu.tree_leaves(t_inputs), jtu.tree_leaves(cross), strict=True)
    )
    t_x = _implicit_tangent(hess, J, lam, d_grad)
    return out, (t_x, *t_out[1:])


def _implicit_tangent(hess, J, lam, d_grad):
    """`dx = -(P H P + s (I - P))^-1 P d_grad` (see above), solved by lineax."""
    hess = 0.5 * (hess + hess.T)
    n = hess.shape[0]
    eye = jnp.eye(n, dtype=hess.dtype)
    row_space = jnp.linalg.pinv(J) @ J
    proj = jnp.where(lam > 0, eye, row_space)
    scale = jnp.maximum(jnp.trace(hess) / n, jnp.finfo(hess.dtype).tiny)
    system = proj @ hess @ proj + scale * (eye - proj)
    operator = lx.MatrixLinearOperator(0.5 * (system + system.T), lx.symmetric_tag)
    return -lx.linear_solve(operator, proj @ d_grad, lx.SVD()).value


# ----------------------------------------------------------------------------------------------


def _prepared(solver, problem):
    """The solver with what it decides from the rig's values decided here, on the host, so
    the answer is the same whether or not the caller traces (`WholeBody.for_problem`)."""
    from ._wholebody import WholeBody

    if isinstance(solver, WholeBody) and isinstance(problem, Problem):
        return solver.for_problem(problem)
    return solver


def _check(problem, pose0, solver, max_steps):
    if not isinstance(problem, Problem):
        raise ValueError(f"problem must be a jaxik.solvers.Problem, got {type(problem).__name__}")
    if not isinstance(pose0, Pose):
        raise ValueError(f"pose0 must be a jaxik.Pose, got {type(pose0).__name__}")
    if not isinstance(solver, AbstractIKSolver):
        raise ValueError(f"solver must be an IK solver, got {solver!r}")
    if int(max_steps) != max_steps or max_steps < 0:
        raise ValueError(f"max_steps must be a non-negative integer, got {max_steps!r}")
    # the closed-form solvers place their limbs whatever a mask says
    from ._limb import AnalyticLimb
    from ._wholebody import WholeBody

    if problem.lock_mask is not None and isinstance(solver, AnalyticLimb | WholeBody):
        raise ValueError(
            f"{type(solver).__name__} does not take Problem(lock_mask=...): give its locks "
            "as Problem(locked=...)"
        )
    if problem.root != 0 and isinstance(solver, AnalyticLimb | WholeBody):
        raise ValueError(
            f"{type(solver).__name__} translates bone 0 only, not "
            f"Problem(root={problem.skeleton.names[problem.root]!r}): use a Jacobian solver"
        )


def solve(
    problem: Problem,
    pose0: Pose,
    solver: AbstractIKSolver = LevenbergMarquardt(),
    *,
    max_steps: int = 100,
    throw: bool = False,
    history: bool = False,
) -> Solution:
    """Solve one IK problem from the initial pose `pose0`.

    **Arguments:**
    - `problem`: a `Problem` whose targets have no frame axis.
    - `pose0`: the initial pose (unbatched); the rest term pulls towards it.
    - `solver`: any IK solver (`LevenbergMarquardt()` by default).
    - `max_steps`: the step budget.
    - `throw`: raise (a runtime error carrying the `RESULTS` message) unless successful.
    - `history`: record the residual norm after every step in `Solution.history`.

    **Returns:** a `Solution`. Jittable, vmappable, and differentiable in forward and reverse
    mode (`jvp`, `jacfwd`, `jacrev`, `grad`, `hessian`) with respect to the targets, weights,
    `rest_weight`, skeleton offsets and `pose0`, through the implicit function theorem at
    the solution (docs/ik.md, "Differentiating a solution").
    """
    return _solve(
        problem,
        pose0,
        _prepared(solver, problem),
        max_steps=max_steps,
        throw=throw,
        history=history,
    )


@eqx.filter_jit
def _solve(problem, pose0, solver, *, max_steps, throw, history) -> Solution:
    _check(problem, pose0, solver, max_steps)
    max_steps = int(max_steps)
    x, steps, result, hist = _solve_x((problem, pose0, solver), max_steps, bool(history))
    param = solver.parameterise(problem, pose0)
    pose, r, err = param.evaluate_with_pose(x)
    full = jnp.concatenate([r, jnp.sqrt(param.rest_weight) * x]) if param.has_rest else r
    kinds = np.asarray([isinstance(t, PositionTarget) for t in problem.targets])
    errors = jnp.where(kinds, err * problem.scale, err)
    if problem.root == 0:
        travel = safe_norm(
            pose.root_position - pose0.root_position.astype(pose.root_position.dtype)
        )
    else:  # the moving root's local translation moved as far as it did in the world
        k = problem.root
        before = (
            problem.skeleton.offsets[k] if pose0.translations is None else pose0.translations[k]
        )
        travel = safe_norm(pose.translations[k] - before.astype(pose.translations.dtype))
    sol = Solution(pose, norm(full), errors, steps, result, hist, travel)
    if throw:
        sol = result.error_if(sol, result != RESULTS.successful)
    return sol


def _per_frame(problem: Problem, frames: int) -> tuple:
    """The problem's target arrays broadcast to a leading frame axis."""
    fs = problem.frame_shape()
    if fs not in ((), (frames,)):
        raise ValueError(f"targets have frame shape {fs}, the clip has {frames} frames")
    out = []
    for t in problem.targets:
        value = t.position if isinstance(t, PositionTarget) else t.rotation
        value = jnp.broadcast_to(value, (frames, value.shape[-1]))
        weight = jnp.broadcast_to(t.weight, (frames,))
        out.append((value, weight))
    return tuple(out)


def _with_targets(problem: Problem, arrays) -> Problem:
    targets = []
    for t, (value, weight) in zip(problem.targets, arrays, strict=True):
        if isinstance(t, PositionTarget):
            targets.append(PositionTarget(t.bone, value, weight))
        else:
            targets.append(OrientationTarget(t.bone, value, weight))
    return eqx.tree_at(lambda p: p.targets, problem, tuple(targets))


def solve_clip(
    problem: Problem,
    motion: Motion | Pose,
    solver: AbstractIKSolver = LevenbergMarquardt(),
    *,
    max_steps: int = 100,
    throw: bool = False,
    history: bool = False,
) -> Solution:
    """Solve every frame of a clip in one jitted call, each frame starting from its own pose.

    Targets may carry a leading frame axis (`(frames, 3)` positions, `(frames,)` weights) or
    none (the same target for every frame); a weight of 0 switches a target off for a frame.
    With several JAX devices the frames are sharded across them (each device runs its own
    loop, so a slow frame only holds up its own device).

    **Returns:** a `Solution` whose fields have a leading frame axis.
    """
    return _solve_clip(
        problem,
        motion,
        _prepared(solver, problem),
        max_steps=max_steps,
        throw=throw,
        history=history,
    )


@eqx.filter_jit
def _solve_clip(problem, motion, solver, *, max_steps, throw, history) -> Solution:
    pose = motion.pose if isinstance(motion, Motion) else motion
    if len(pose.batch_shape) != 1:
        raise ValueError(f"solve_clip needs poses with one frame axis, got {pose.batch_shape}")
    _check(problem, pose[0], solver, max_steps)
    frames = pose.batch_shape[0]
    arrays = _per_frame(problem, frames)
    base = _with_targets(problem, jtu.tree_map(lambda a: a[0], arrays))  # unbatched structure

    def one(arr, p, base):
        return solve(_with_targets(base, arr), p, solver, max_steps=max_steps, history=history)

    devices = jax.devices()
    if len(devices) > 1 and frames >= len(devices):
        sol = _sharded(one, arrays, pose, base, devices)
    else:
        sol = jax.vmap(one, in_axes=(0, 0, None))(arrays, pose, base)
    if throw:
        bad = jnp.any(sol.result != RESULTS.successful)
        sol = eqx.error_if(sol, bad, "IK failed on some frames (see Solution.result per frame)")
    return sol


def _sharded(one, arrays, pose, base, devices):
    from jax.sharding import PartitionSpec as P

    nd = len(devices)
    frames = pose.batch_shape[0]
    pad = (-frames) % nd
    if pad:
        # repeat the last frame; its solutions are dropped below
        arrays, pose = jtu.tree_map(
            lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]), (arrays, pose)
        )
    mesh = jax.make_mesh(
        (nd,), ("frames",), axis_types=(jax.sharding.AxisType.Auto,), devices=devices
    )
    dyn_base, static_base = eqx.partition(base, eqx.is_array)
    # On CPU devices each device's program runs on a thread of XLA's intra-op pool, and the
    # batched LAPACK kernels (the Cholesky of a vmapped solve) fan out into that same pool:
    # with as many devices as pool threads every thread waits on work none is free to run,
    # and the solve hangs (measured with 2 host devices on 2 cores, from about 30 targets).
    # One frame at a time on each device the kernels get a single matrix and do not fan out.
    one_at_a_time = devices[0].platform == "cpu"

    def local(arr, p, db):
        b = eqx.combine(db, static_base)
        if one_at_a_time:
            return jax.lax.map(lambda a: one(a[0], a[1], b), (arr, p))
        return jax.vmap(one, in_axes=(0, 0, None))(arr, p, b)

    fn = jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(P("frames"), P("frames"), P()),
        out_specs=P("frames"),
        check_vma=False,
    )
    sol = fn(arrays, pose, dyn_base)
    if pad:
        sol = jtu.tree_map(lambda a: a[:frames], sol)
    return sol
