"""Implicit derivatives of IK solves in both modes: `jax.jvp`, `jacfwd`, `jacrev`, `hessian`
and `vmap` of `solve`, `solve_clip` and `WholeBody`.

References: central finite differences of the jitted solve (float64, relative 1e-5), for
targets, skeleton offsets and the initial (rest-term) pose; and each mode against the other
(1e-8), which only the one rule for both can satisfy.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxik
from jaxik import quat
from jaxik.examples import chain
from jaxik.solvers import (
    LevenbergMarquardt,
    LimbMap,
    PositionTarget,
    Problem,
    WholeBody,
    solve,
    solve_clip,
)

# runs until the dtype stops it: the implicit function theorem needs a stationary point
EXACT = LevenbergMarquardt(rtol=1e-14, atol=1e-14, ftol=0.0, rest_rtol=0.0)
# Finite-difference step. With a rest term a solve converges linearly and stops about 1e-9
# short of its compromise, where the last digits XLA's fusion decides: a difference reads that
# as noise of about 1e-9 / step (measured: up to 2e-5 of the derivative at a step of 1e-4,
# 1.5e-5 at 1e-3). Richardson's extrapolation of steps 5e-3 and 2.5e-3 (`_central`) has an
# error of order step^4 (the whole body's, with its closed-form limbs, 1.5e-6 relative; 3e-5
# at 1e-2) and keeps the noise near 1e-6.
EPS = 5e-3
REST = 0.05


def _unit(rng, *shape):
    v = rng.normal(size=shape)
    return jnp.asarray(v / np.linalg.norm(v))


def _central(f, args, tangents, eps=EPS):
    """Central difference of `f` along `tangents` (a tuple matching `args`), Richardson's
    extrapolation of steps `eps` and `eps / 2`: `(4 D(eps / 2) - D(eps)) / 3`."""

    def difference(h):
        plus = f(*(a + h * t for a, t in zip(args, tangents, strict=True)))
        minus = f(*(a - h * t for a, t in zip(args, tangents, strict=True)))
        return (plus - minus) / (2 * h)

    return (4.0 * difference(eps / 2) - difference(eps)) / 3.0


def _same_in_reverse(f, x, t, jvp, seed=0):
    """Reverse mode is the transpose of forward mode: `<u, J t> = <J^T u, t>` for a random
    cotangent `u` (one reverse pass instead of a whole `jacrev`)."""
    u = _unit(np.random.default_rng(seed), *jvp.shape)
    (ct,) = jax.jit(lambda a, c: jax.vjp(f, a)[1](c))(x, u)
    lhs, rhs = float(jnp.vdot(u, jvp)), float(jnp.vdot(ct, t))
    assert abs(lhs) > 1e-4
    assert abs(lhs - rhs) <= 1e-8 * (1.0 + abs(lhs))


def _close(a, b, rtol):
    a, b = np.asarray(a), np.asarray(b)
    scale = np.abs(b).max()
    assert scale > 1e-3, "a derivative this small checks nothing"
    np.testing.assert_array_less(np.abs(a - b).max(), rtol * scale)


@pytest.fixture(scope="module")
def case():
    """A 6-bone chain, a bent start pose and two targets off it (reachable)."""
    rng = np.random.default_rng(3)
    sk = chain(6)
    q0 = quat.exp(jnp.asarray(rng.normal(size=(sk.num_bones, 3)) * 0.25))
    pose0 = jaxik.Pose(jnp.zeros(3), q0)
    at = jaxik.fk(sk, pose0).positions
    tip = at[6] + jnp.asarray([0.3, -0.2, 0.1])
    mid = at[3] + jnp.asarray([0.05, 0.1, 0.0])
    return sk, pose0, tip, mid


def _chain_fn(case, rest=REST):
    """Pose readout (world positions and local rotations) of a solve, as a function of the
    tip target, the skeleton offsets and a tangent displacement of `pose0`'s rotations."""
    sk, pose0, _, mid = case

    def f(tip, offsets, v0):
        s = jaxik.Skeleton(sk.names, sk.parents, offsets)
        p0 = jaxik.Pose(pose0.root_position, quat.multiply(pose0.rotations, quat.exp(v0)))
        problem = Problem(
            s,
            [PositionTarget("b5_End", tip), PositionTarget("b3", mid)],
            rest_weight=rest,
            free_root=False,
            scale=5.0,
        )
        pose = solve(problem, p0, EXACT, max_steps=500).pose
        world = jaxik.fk(s, pose).positions
        return jnp.concatenate([world[2:].ravel(), pose.rotations[1:5].ravel()])

    return f


@pytest.fixture(scope="module")
def chain_f(case):
    return jax.jit(_chain_fn(case))


@pytest.fixture(scope="module")
def args(case):
    sk, pose0, tip, _ = case
    return tip, jnp.asarray(sk.offsets), jnp.zeros((sk.num_bones, 3))


@pytest.mark.parametrize("which", ["targets", "offsets", "rest pose", "all"])
def test_jvp_matches_central_differences(case, chain_f, args, which):
    rng = np.random.default_rng(["targets", "offsets", "rest pose", "all"].index(which))
    tangents = [jnp.zeros_like(a) for a in args]
    pick = {"targets": (0,), "offsets": (1,), "rest pose": (2,), "all": (0, 1, 2)}[which]
    for k in pick:
        tangents[k] = _unit(rng, *args[k].shape)
    tangents = tuple(tangents)
    _, jvp = jax.jit(lambda a, t: jax.jvp(chain_f, a, t))(args, tangents)
    _close(jvp, _central(chain_f, args, tangents), 1e-5)


def test_jacfwd_equals_jacrev(chain_f, args):
    fwd = jax.jit(jax.jacfwd(chain_f, argnums=(0, 1)))(*args)
    rev = jax.jit(jax.jacrev(chain_f, argnums=(0, 1)))(*args)
    for a, b in zip(fwd, rev, strict=True):
        assert np.abs(a).max() > 1e-2
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-8)


def test_hessian_matches_differences_of_the_gradient(chain_f, args):
    weights = jnp.linspace(-1.0, 1.0, chain_f(*args).shape[0])

    def loss(tip):
        return jnp.sum(weights * chain_f(tip, *args[1:]) ** 3)

    hess = jax.jit(jax.hessian(loss))(args[0])
    grad = jax.jit(jax.grad(loss))
    fd = jnp.stack([_central(grad, (args[0],), (e,)) for e in jnp.eye(3)], axis=1)
    _close(hess, fd, 1e-5)
    np.testing.assert_allclose(hess, hess.T, atol=1e-10)


def test_minimum_norm_change_without_a_rest_term(case):
    """No rest term, fewer residual rows than parameters: a whole family of poses meets the
    targets. At a solution the derivative is the minimum-norm change, which is what a solve
    started from that solution does to first order (finite differences)."""
    sk, pose0, _, _ = case
    at = jaxik.fk(sk, pose0).positions  # pose0 itself meets these targets

    def g(t):
        problem = Problem(
            sk,
            [PositionTarget("b5_End", t), PositionTarget("b3", at[3])],
            free_root=False,
            scale=5.0,
        )
        return solve(problem, pose0, EXACT, max_steps=500).pose.rotations[1:5].ravel()

    g = jax.jit(g)
    t = _unit(np.random.default_rng(7), 3)
    _, jvp = jax.jit(lambda a, b: jax.jvp(g, (a,), (b,)))(at[6], t)
    _close(jvp, _central(g, (at[6],), (t,)), 1e-5)
    _same_in_reverse(g, at[6], t, jvp)


def test_solve_clip_and_vmap_in_both_modes(case):
    """`solve_clip` over frames: its forward derivative frame by frame equals `solve`'s, and
    reverse mode equals forward mode."""
    sk, pose0, tip, mid = case
    rng = np.random.default_rng(5)
    tips = tip + jnp.asarray(rng.normal(size=(3, 3)) * 0.1)
    poses = jax.tree.map(lambda a: jnp.stack([a] * 3), pose0)

    def clip(tips):
        problem = Problem(
            sk,
            [PositionTarget("b5_End", tips), PositionTarget("b3", mid)],
            rest_weight=REST,
            free_root=False,
            scale=5.0,
        )
        return solve_clip(problem, poses, EXACT, max_steps=500).pose.rotations[:, 1:5]

    t = _unit(rng, 3, 3)
    _, jvp = jax.jit(lambda a, b: jax.jvp(clip, (a,), (b,)))(tips, t)
    _close(jvp, _central(jax.jit(clip), (tips,), (t,)), 1e-5)
    _same_in_reverse(clip, tips, t, jvp)
    # frames do not interact: a tangent on frame 1 moves frame 1 only
    one = jnp.zeros_like(t).at[1].set(t[1])
    _, jvp1 = jax.jit(lambda a, b: jax.jvp(clip, (a,), (b,)))(tips, one)
    assert np.abs(jvp1[1]).max() > 1e-3
    assert np.abs(jvp1[0]).max() == 0.0 and np.abs(jvp1[2]).max() == 0.0


@pytest.fixture(scope="module")
def whole_body():
    """The whole-body solver on the smallest body it serves: pelvis, a chest, a head, one leg
    and one arm (two closed-form limbs, the chest turn, the root), from a random bent pose."""
    names = ["hips", "chest", "thigh", "shin", "foot", "arm", "forearm", "hand", "head"]
    parents = [-1, 0, 0, 2, 3, 1, 5, 6, 1]
    offsets = np.array(
        [
            [0.0, 0.0, 0.0],
            [0.0, 0.25, 0.0],
            [0.1, -0.05, 0.0],
            [0.0, -0.45, 0.02],
            [0.0, -0.42, -0.02],
            [-0.2, 0.3, 0.0],
            [-0.28, 0.0, -0.02],
            [-0.25, 0.0, 0.02],
            [0.0, 0.35, 0.0],
        ]
    )
    sk = jaxik.Skeleton(names, parents, offsets)
    limbs = LimbMap("hips", ("chest",), left_leg=names[2:5], right_arm=names[5:8])
    rng = np.random.default_rng(2)
    v = jnp.asarray(rng.normal(size=(sk.num_bones, 3)) * 0.15)

    @jax.jit  # one small program: eagerly, FK compiles each of its ~70 operations on its own
    def start(v):
        pose0 = jaxik.Pose(jnp.zeros(3), quat.multiply(sk.rest_rotations, quat.exp(v)))
        return pose0, jaxik.fk(sk, pose0).positions

    pose0, at = start(v)
    bones = ("foot", "hand", "head")
    goal = jnp.stack([at[sk.index(b)] for b in bones]) + jnp.asarray(
        rng.normal(size=(3, 3)) * 0.01 * sk.height()
    )
    solver = WholeBody(limbs, EXACT)

    def f(goal):
        problem = Problem(
            sk, [PositionTarget(b, goal[k]) for k, b in enumerate(bones)], rest_weight=0.01
        )
        pose = solve(problem, pose0, solver, max_steps=300).pose
        return jaxik.fk(sk, pose).positions.ravel() / sk.height()

    return f, goal


@pytest.mark.slow
def test_whole_body_in_both_modes(whole_body):
    f, goal = whole_body
    rng = np.random.default_rng(9)
    t = _unit(rng, *goal.shape)
    u = _unit(rng, *jax.eval_shape(f, goal).shape)

    @jax.jit
    def both(a, t, u):  # one program: the two modes share the solve and the Hessian
        y, lin = jax.linearize(f, a)
        (ct,) = jax.linear_transpose(lin, a)(u)
        return y, lin(t), ct

    _, jvp, ct = both(goal, t, u)
    # the differences take the primal from the same program (no second compilation)
    _close(jvp, _central(lambda a: both(a, t, u)[0], (goal,), (t,)), 1e-5)
    lhs, rhs = float(jnp.vdot(u, jvp)), float(jnp.vdot(ct, t))
    assert abs(lhs) > 1e-4 and abs(lhs - rhs) <= 1e-8 * (1.0 + abs(lhs))


def test_a_rest_weight_of_zero_solves_alike_traced_or_not(case):
    """The rest term exists when a weight is given, whatever its value or whether it is
    traced; a weight of 0 then solves as no term does (the same steps, the same result)."""
    sk, pose0, tip, mid = case
    targets = [PositionTarget("b5_End", tip + 3.0), PositionTarget("b3", mid)]  # unreachable

    def run(weight):
        problem = Problem(sk, targets, rest_weight=weight, free_root=False, scale=5.0)
        return problem.has_rest, solve(problem, pose0, LevenbergMarquardt(), max_steps=60)

    eager_has, eager = run(0.0)
    traced_has, traced = eqx.filter_jit(run)(jnp.asarray(0.0))
    _, none = run(None)
    assert eager_has and traced_has and not Problem(sk, targets).has_rest
    for sol in (traced, none):
        assert int(sol.steps) == int(eager.steps) and sol.result == eager.result
        # the same steps, to rounding: the programs differ (a constant weight, a traced one,
        # none; the scale a constant inside the jit, data outside it), XLA folds them
        # differently, and the stalled compromise with an unreachable target amplifies it
        np.testing.assert_allclose(sol.pose.rotations, eager.pose.rotations, rtol=0, atol=1e-10)
