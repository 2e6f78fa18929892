"""jaxik as users run it: float32, XLA's default flags and optimisation level.

The rest of the suite runs with x64 and XLA at -O0 (tests/conftest.py); these tests run in a
process of their own (`JAXIK_TEST_FLOAT32=1 pytest tests/test_float32.py`, part of `make
test`) and are skipped in the float64 one. References are numpy float64 (FK, skinning), exact
reproduction (cubic B-splines) and central differences; tolerances are float32's, stated
here once: positions to `POS` of the body's size, derivatives to `GRAD` relative.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxik
from conftest import SOLVERS, max_steps
from jaxik import quat
from jaxik.bspline import fit_multilevel, fit_quasi_interpolant
from jaxik.examples import chain, default_character, humanoid
from jaxik.solvers import (
    AnalyticLimb,
    JacobianTranspose,
    LevenbergMarquardt,
    PositionTarget,
    Problem,
    WholeBody,
    guess_limbs,
    solve,
    solve_clip,
)

pytestmark = pytest.mark.float32

POS = 2e-5  # float32 FK of a 20-bone chain: a few eps per level, relative to the body's size
REACH = 1e-4  # IK targets met (relative to the body's size): float32 stalls near 10 eps
GRAD = 1e-2  # derivatives against float32 central differences


def test_the_process_runs_float32():
    assert not jax.config.jax_enable_x64
    assert jnp.zeros(3).dtype == jnp.float32


# -- numpy float64 references -------------------------------------------------------------------


def _np_rotate(q, v):
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _np_multiply(a, b):
    w1, v1, w2, v2 = a[..., :1], a[..., 1:], b[..., :1], b[..., 1:]
    return np.concatenate(
        [w1 * w2 - np.sum(v1 * v2, -1, keepdims=True), w1 * v2 + w2 * v1 + np.cross(v1, v2)], -1
    )


def _np_fk(skeleton, pose):
    """World rotations and positions, bone by bone in float64 (parents come first)."""
    parents = skeleton.parents
    off = np.asarray(skeleton.offsets, np.float64)
    q = np.asarray(pose.rotations, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    root = np.asarray(pose.root_position, np.float64)
    rot, pos = np.zeros(q.shape), np.zeros((*q.shape[:-1], 3))
    for i, p in enumerate(parents):
        if p < 0:
            rot[..., i, :], pos[..., i, :] = q[..., i, :], root
        else:
            rot[..., i, :] = _np_multiply(rot[..., p, :], q[..., i, :])
            pos[..., i, :] = pos[..., p, :] + _np_rotate(rot[..., p, :], off[i])
    return rot, pos


def _rel(err, size):
    return float(np.max(err) / size)


@pytest.fixture(scope="module")
def walker():
    c = default_character(40, 30.0)
    return c.skeleton, c.motion


# -- FK and skinning --------------------------------------------------------------------------


def test_fk_matches_float64_numpy(walker):
    sk, m = walker
    world = jax.jit(jaxik.fk)(sk, m.pose)
    assert world.positions.dtype == jnp.float32
    _, ref = _np_fk(sk, m.pose)
    assert _rel(np.abs(np.asarray(world.positions, np.float64) - ref), sk.height()) < POS


def test_skinning_matches_float64_numpy(walker):
    sk, m = walker
    mesh = jaxik.capsules(sk)
    verts = np.asarray(jaxik.skin(sk, mesh, m.pose[:5]), np.float64)
    rot, pos = _np_fk(sk, m.pose[:5])
    v = np.concatenate([np.asarray(mesh.vertices, np.float64), np.ones((mesh.num_vertices, 1))], 1)
    local = np.einsum("jab,vb->jva", np.asarray(mesh.inverse_bind, np.float64), v)[..., :3]
    bones = np.asarray(mesh.bones)[np.asarray(mesh.influences)]  # (V, K) skeleton bones
    links = np.asarray(mesh.influences)
    w = np.asarray(mesh.weights, np.float64)
    ref = np.zeros(verts.shape)
    for k in range(w.shape[1]):
        lk = local[links[:, k], np.arange(mesh.num_vertices)]  # (V, 3) in the bone's frame
        b = bones[:, k]
        ref += w[:, k, None] * (_np_rotate(rot[:, b], lk) + pos[:, b])
    assert _rel(np.abs(verts - ref), sk.height()) < POS


# -- IK: every solver, the whole body ---------------------------------------------------------


@pytest.fixture(scope="module")
def chain_case():
    """8 reachable chain problems: start poses and targets from poses near them."""
    rng = np.random.default_rng(1)
    sk = chain(6)
    v0 = rng.normal(size=(8, sk.num_bones, 3)) * 0.3
    q0 = quat.exp(jnp.asarray(v0, jnp.float32))
    start = jaxik.Pose(jnp.zeros((8, 3)), q0)
    goal = jaxik.Pose(
        start.root_position,
        quat.multiply(q0, quat.exp(jnp.asarray(rng.normal(size=v0.shape) * 0.25, jnp.float32))),
    )
    _, at = _np_fk(sk, goal)
    problem = Problem(
        sk,
        [PositionTarget("b5_End", at[:, 6]), PositionTarget("b3", at[:, 3])],
        free_root=False,
        scale=5.0,
    )
    return sk, start, problem, at


@pytest.mark.parametrize("name", sorted(set(SOLVERS) - {"optx"}))  # jaxik's own
def test_every_solver_reaches_its_targets(chain_case, name):
    sk, start, problem, at = chain_case
    solver = SOLVERS[name]
    if name == "transpose":  # float32 stalls before the float64 suite's 1e-6
        solver = JacobianTranspose(atol=1e-4)
    sols = solve_clip(problem, start, solver, max_steps=max_steps(name))
    assert sols.pose.rotations.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(sols.pose.rotations)))
    _, got = _np_fk(sk, sols.pose)
    err = np.linalg.norm(got[:, [6, 3]] - at[:, [6, 3]], axis=-1)
    tol = 2e-3 if name == "transpose" else REACH  # linear convergence: it stops at atol
    assert _rel(err, 5.0) < tol, (name, err.max())


def test_analytic_limb_places_the_end_exactly(chain_case):
    sk, start, _, at = chain_case
    limb = ("b3", "b4", "b5")
    pose0 = jax.tree.map(lambda a: a[0], start)
    _, p0 = _np_fk(sk, pose0)
    target = p0[5] + np.asarray([0.05, -0.1, 0.02])
    sol = solve(Problem(sk, [PositionTarget("b5", target)]), pose0, AnalyticLimb(limb))
    _, got = _np_fk(sk, sol.pose)
    assert _rel(np.linalg.norm(got[5] - target), 5.0) < REACH


def test_whole_body_reaches_hands_feet_and_head():
    sk = humanoid("cmu")
    rng = np.random.default_rng(4)
    v = jnp.asarray(rng.normal(size=(sk.num_bones, 3)) * 0.1, jnp.float32)
    pose0 = jaxik.Pose(jnp.zeros(3), quat.multiply(sk.rest_rotations, quat.exp(v)))
    lm = guess_limbs(sk)
    goal = pose0.rotations
    for b in (lm.pelvis, *(limb[0] for limb in lm.limbs().values())):
        i = sk.index(b)
        goal = goal.at[i].set(
            quat.multiply(goal[i], quat.exp(jnp.asarray(rng.normal(size=3) * 0.15, jnp.float32)))
        )
    _, at = _np_fk(sk, jaxik.Pose(pose0.root_position + 0.5, goal))
    bones = ("LeftFoot", "RightFoot", "LeftHand", "RightHand")
    problem = Problem(sk, [PositionTarget(b, at[sk.index(b)]) for b in bones])
    sol = solve(problem, pose0, WholeBody(lm), max_steps=100)
    _, got = _np_fk(sk, sol.pose)
    err = [np.linalg.norm(got[sk.index(b)] - at[sk.index(b)]) for b in bones]
    assert _rel(err, sk.height()) < REACH, err


# -- editing -------------------------------------------------------------------------------


def test_edit_meets_a_reach_and_leaves_the_rest(walker):
    sk, m = walker
    at = jaxik.fk(sk, m.pose).positions
    hand = sk.index("RightHand") if "RightHand" in sk.names else sk.num_bones - 1
    target = np.asarray(at[20, hand]) + np.asarray([0.0, 0.08, 0.06])
    # the default whole-body solver is compiled by the whole-body test; LM keeps this one short
    result = jaxik.edit(
        sk, m, [jaxik.Reach(hand, 20, target, ease=6.0)], solver=LevenbergMarquardt()
    )
    _, got = _np_fk(sk, result.motion.pose)
    assert _rel(np.linalg.norm(got[20, hand] - target), sk.height()) < 1e-3
    # outside the reach's frames plus its ease the clip is unchanged, bit for bit
    for f in (0, 5, 35, 39):
        assert np.array_equal(
            np.asarray(result.motion.pose.rotations[f]), np.asarray(m.pose.rotations[f])
        ), f


# -- B-spline fits -----------------------------------------------------------------------------


def test_bspline_fits_reproduce_cubics():
    """The quasi-interpolant and the multilevel fit reproduce cubics (which cubic B-splines
    span): to float32 rounding."""
    t = jnp.linspace(0.0, 2.0, 61, dtype=jnp.float32)
    y = jnp.stack([t**3 - 2 * t**2 + 0.5, -0.3 * t**3 + t], axis=-1)
    for curve in (fit_quasi_interpolant(t, y, 8), fit_multilevel(t, y, 2, levels=3)):
        assert curve(t).dtype == jnp.float32
        assert _rel(np.abs(np.asarray(curve(t)) - np.asarray(y)), 4.0) < 1e-5


# -- gradients -----------------------------------------------------------------------------


def _central(f, x, t, eps):
    return (f(x + eps * t) - f(x - eps * t)) / (2 * eps)


def test_fk_gradient_matches_central_differences(walker):
    sk, m = walker
    pose = m.pose[10]

    def loss(offsets):
        s = jaxik.Skeleton(sk.names, sk.parents, offsets)
        return jnp.sum(jaxik.fk(s, pose).positions * jnp.asarray([0.3, 1.0, -0.5]))

    x = jnp.asarray(sk.offsets)
    t = jnp.asarray(np.random.default_rng(0).normal(size=x.shape), jnp.float32)
    g = jax.jit(jax.grad(loss))(x)
    fd = _central(jax.jit(loss), x, t, 1e-2)
    np.testing.assert_allclose(float(jnp.vdot(g, t)), float(fd), rtol=GRAD)


def test_solve_derivatives_match_central_differences(chain_case):
    """Forward and reverse implicit derivatives of a solve in float32 (targets off the start
    pose by a fifth of a bone, a rest term: one well-defined compromise)."""
    sk, start, _, _ = chain_case
    pose0 = jax.tree.map(lambda a: a[0], start)
    _, p0 = _np_fk(sk, pose0)
    at = jnp.asarray(p0 + 0.2, jnp.float32)
    solver = LevenbergMarquardt(atol=0.0, ftol=0.0, rest_rtol=0.0)

    def f(tip):
        p = Problem(
            sk,
            [PositionTarget("b5_End", tip), PositionTarget("b3", at[3])],
            rest_weight=0.05,
            free_root=False,
            scale=5.0,
        )
        return solve(p, pose0, solver, max_steps=100).pose.rotations[1:5].ravel()

    x = at[6]
    t = jnp.asarray([0.6, -0.64, 0.48], jnp.float32)
    _, jvp = jax.jit(lambda a, b: jax.jvp(f, (a,), (b,)))(x, t)
    fd = _central(jax.jit(f), x, t, 3e-2)
    scale = float(np.abs(fd).max())
    assert scale > 1e-2
    assert float(np.abs(jvp - fd).max()) < GRAD * scale
    u = jnp.linspace(-1.0, 1.0, jvp.shape[0], dtype=jnp.float32)
    (ct,) = jax.jit(lambda a, c: jax.vjp(f, a)[1](c))(x, u)
    np.testing.assert_allclose(float(jnp.vdot(ct, t)), float(jnp.vdot(u, jvp)), rtol=1e-4)
