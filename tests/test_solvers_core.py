"""IK core: Problem, the Jacobians, every Jacobian solver, the driver and its result codes.

References: autodiff Jacobians (for the closed-form one), optimistix's Levenberg-Marquardt
run by `optimistix.least_squares` itself (for the solved residual), the textbook properties of
each step (Buss 2004), finite differences (for the implicit gradients).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from conftest import SOLVERS, max_steps
from jaxik import quat
from jaxik.examples import chain
from jaxik.fk import fk_serial as fk
from jaxik.pose import Pose
from jaxik.skeleton import Skeleton
from jaxik.solvers import (
    RESULTS,
    DampedLeastSquares,
    GaussNewton,
    JacobianTranspose,
    JointLimit,
    LevenbergMarquardt,
    OrientationTarget,
    PositionTarget,
    Problem,
    PseudoInverse,
    solve,
    solve_clip,
)

# the reference FK is the plain serial one, run eagerly (cheaper than compiling `fk` per shape)


def _param(problem, pose0):
    """The full-body parameterisation every Jacobian solver works on."""
    return LevenbergMarquardt().parameterise(problem, pose0)


def _random_pose(rng, skeleton, scale=0.3, base=None):
    n = skeleton.num_bones
    v = jnp.asarray(rng.normal(size=(n, 3)) * scale)
    q0 = skeleton.rest_rotations if base is None else base.rotations
    root = jnp.zeros(3) if base is None else base.root_position
    return Pose(root + jnp.asarray(rng.normal(size=3)) * 0.1, quat.multiply(q0, quat.exp(v)))


def _frame(targets, i):
    return [PositionTarget(t.bone, t.position[i], t.weight) for t in targets]


def _stack(poses):
    return jax.tree.map(lambda *a: jnp.stack(a), *poses)


@pytest.fixture(scope="module")
def chain_skel():
    return chain(6)


@pytest.fixture(scope="module")
def chain_batch(chain_skel):
    """8 random reachable chain problems: a start pose and targets from a perturbed pose."""
    rng = np.random.default_rng(1)
    sk = chain_skel
    starts, goals = [], []
    for _ in range(8):
        a = _random_pose(rng, sk, 0.3)
        b = _random_pose(rng, sk, 0.25, base=a)
        starts.append(a)
        goals.append(fk(sk, b))
    start = _stack(starts)
    goal = _stack(goals)
    targets = [
        PositionTarget("b5_End", goal.positions[:, 6]),
        PositionTarget("b3", goal.positions[:, 3]),
    ]
    return sk, start, targets


def _chain_problem(sk, tip, mid, mid_weight=1.0, **kw):
    """The one problem structure the chain tests share, so each solver compiles once:
    targets on the End Site and on b3 (8 frames), a fixed scale, a fixed root."""
    mid_w = jnp.broadcast_to(jnp.asarray(mid_weight, float), (tip.shape[0],))
    return Problem(
        sk,
        [PositionTarget("b5_End", tip), PositionTarget("b3", mid, mid_w)],
        free_root=False,
        scale=5.0,
        **kw,
    )


def _clip(problem, start, name):
    return solve_clip(problem, start, SOLVERS[name], max_steps=max_steps(name))


@pytest.fixture(scope="module")
def chain_solutions(chain_batch):
    sk, start, targets = chain_batch
    problem = _chain_problem(sk, targets[0].position, targets[1].position)
    return problem, {name: _clip(problem, start, name) for name in SOLVERS}


def _optx_reference(problem, pose0):
    """Minimise the same objective with optimistix.least_squares (its own loop)."""
    param = _param(problem, pose0)

    def fn(x, _):
        r = param.residual_rows(x)
        if problem.has_rest:
            r = jnp.concatenate([r, jnp.sqrt(problem.rest_weight) * x])
        return r

    sol = optx.least_squares(
        fn,
        optx.LevenbergMarquardt(rtol=1e-13, atol=1e-13),
        param.zeros(),
        max_steps=500,
        throw=False,
    )
    return jnp.sqrt(jnp.sum(fn(sol.value, None) ** 2)), param.to_pose(sol.value)


# ----------------------------------------------------------------------------------------------
# Problem construction


def test_problem_validation(chain_skel):
    t = PositionTarget("b5_End", jnp.zeros(3))
    with pytest.raises(ValueError, match="did you mean"):
        Problem(chain_skel, [PositionTarget("b5_end", jnp.zeros(3))])
    with pytest.raises(ValueError, match="at least one target"):
        Problem(chain_skel, [])
    with pytest.raises(ValueError, match="jacobian"):
        Problem(chain_skel, [t], jacobian="numeric")
    with pytest.raises(ValueError, match="last axis of 3"):
        PositionTarget("b1", jnp.zeros(4))
    with pytest.raises(ValueError, match="rest_weight"):
        Problem(chain_skel, [t], rest_weight=-1.0)
    with pytest.raises(ValueError, match="solve_clip"):
        solve(Problem(chain_skel, [PositionTarget("b1", jnp.zeros((2, 3)))]), Pose.rest(chain_skel))


def test_free_parameters_are_the_target_paths(cmu_humanoid):
    sk = cmu_humanoid
    problem = Problem(
        sk,
        [
            PositionTarget("LeftHand", jnp.zeros(3)),
            OrientationTarget("Head", quat.identity()),
        ],
        locked=["Spine"],
    )
    param = _param(problem, Pose.rest(sk))
    names = {sk.names[b] for b in param.free}
    # the hand's position depends on its ancestors only; the head's orientation on itself too
    assert names == {
        "Hips",
        "LowerBack",
        "Spine1",
        "LeftShoulder",
        "LeftArm",
        "LeftForeArm",
        "Neck",
        "Neck1",
        "Head",
    }
    assert param.n == 3 + 3 * len(names)


# ----------------------------------------------------------------------------------------------
# Jacobians


def test_geometric_jacobian_equals_autodiff(cmu_humanoid):
    sk = cmu_humanoid
    rng = np.random.default_rng(3)
    pose = _random_pose(rng, sk, 0.5)
    # animated local translations (BVH position channels) replace the offsets
    tr = sk.offsets * (1.0 + 0.1 * jnp.asarray(rng.normal(size=(sk.num_bones, 1))))
    pose = Pose(pose.root_position, pose.rotations, tr)
    goal = fk(sk, _random_pose(rng, sk, 0.5))
    targets = [
        PositionTarget("LeftHand", goal.positions[sk.index("LeftHand")], 2.0),
        PositionTarget("RightToeBase_End", goal.positions[sk.index("RightToeBase_End")]),
        OrientationTarget("Head", goal.rotations[sk.index("Head")], 0.5),
        OrientationTarget("LeftFoot", goal.rotations[sk.index("LeftFoot")]),
    ]
    # soft joint limits add rows with an autodiff Jacobian of their own
    limits = {"LeftArm": JointLimit(cone=0.2, twist=(-0.1, 0.1)), "Neck": JointLimit(cone=0.05)}
    problem = Problem(sk, targets, locked=["Spine1"], limits=limits)
    param = _param(problem, pose)
    assert param.m == 4 * 3 + 2 * 2

    @eqx.filter_jit
    def jacobians(param, x):
        r, jg, _ = param.linearise(x)
        rows = param.residual_rows
        return r, rows(x), jg, jax.jacrev(rows)(x), jax.jacfwd(rows)(x)

    for _ in range(3):
        x = jnp.asarray(rng.normal(size=param.n) * 0.4)
        r, r2, jg, jr, jf = jacobians(param, x)
        np.testing.assert_allclose(jr, jf, atol=1e-12)
        np.testing.assert_allclose(jg, jr, atol=1e-11)
        np.testing.assert_allclose(r, r2, atol=0)


def test_gradient_at_zero_displacement_is_finite():
    sk = chain(4)
    pose = Pose.rest(sk)
    goal = fk(sk, pose)
    # targets met exactly at x = 0: every norm in the objective is at zero
    problem = Problem(
        sk,
        [
            PositionTarget("b3_End", goal.positions[-1]),
            OrientationTarget("b2", goal.rotations[2]),
        ],
        rest_weight=0.1,
    )
    param = _param(problem, pose)
    g = eqx.filter_jit(jax.grad(lambda x, p: p.objective(x)))(param.zeros(), param)
    assert np.all(np.isfinite(g)) and np.allclose(g, 0.0)
    # (the implicit gradient of a whole solve at a zero-displacement solution is checked in
    # test_implicit_gradient_matches_finite_differences)


# ----------------------------------------------------------------------------------------------
# Step properties (on random linearisations)


@pytest.mark.parametrize("rest", [0.0, 0.3])
def test_step_properties(chain_skel, rest):
    rng = np.random.default_rng(5)
    problem = Problem(
        chain_skel, [PositionTarget("b5_End", jnp.zeros(3))], free_root=False, rest_weight=rest
    )
    param = _param(problem, Pose.rest(chain_skel))
    for m, n in [(6, 18), (18, 6), (9, 9)]:
        for _ in range(5):
            r = jnp.asarray(rng.normal(size=m))
            J = jnp.asarray(rng.normal(size=(m, n)) * rng.random(n) * 2)
            x = jnp.asarray(rng.normal(size=n)) if rest else jnp.zeros(n)
            lam = rest
            ra = jnp.concatenate([r, np.sqrt(lam) * x])
            ja = jnp.concatenate([J, np.sqrt(lam) * jnp.eye(n)])

            def lin_err(dx, ra=ra, ja=ja):
                return float(jnp.sum((ra + ja @ dx) ** 2))

            # the transpose step never increases the linearised error
            dx = JacobianTranspose().direction(param, r, J, x)
            assert lin_err(dx) <= lin_err(0 * dx) + 1e-12
            # Buss's step size is the exact line minimum along J^T e
            for t in (0.9, 1.1):
                assert lin_err(dx) <= lin_err(t * dx) + 1e-12
            # DLS: |dx| <= |e| / (2 lambda); row and column forms agree
            for damping in (0.05, 0.5, 2.0):
                dx = DampedLeastSquares(damping).direction(param, r, J, x)
                assert float(jnp.linalg.norm(dx)) <= float(jnp.linalg.norm(ra)) / (2 * damping)
                ref = -np.linalg.solve(
                    np.asarray(ja.T @ ja) + damping**2 * np.eye(n), np.asarray(ja.T @ ra)
                )
                np.testing.assert_allclose(dx, ref, rtol=1e-9, atol=1e-9)
            # Gauss-Newton and the pseudo-inverse are the (minimum-norm) least-squares step
            ref = -np.linalg.lstsq(np.asarray(ja), np.asarray(ra), rcond=None)[0]
            np.testing.assert_allclose(
                PseudoInverse(max_step=None).direction(param, r, J, x), ref, atol=1e-8
            )
            np.testing.assert_allclose(
                GaussNewton(max_step=None).direction(param, r, J, x), ref, rtol=1e-5, atol=1e-6
            )
            # DLS tends to the pseudo-inverse as the damping goes to zero (full rank here)
            tiny = DampedLeastSquares(1e-7).direction(param, r, J, x)
            np.testing.assert_allclose(tiny, ref, atol=1e-5)


def test_damped_step_row_and_column_forms_agree(chain_skel):
    rng = np.random.default_rng(6)
    problem = Problem(chain_skel, [PositionTarget("b5_End", jnp.zeros(3))], rest_weight=0.2)
    param = _param(problem, Pose.rest(chain_skel))
    r = jnp.asarray(rng.normal(size=6))
    J = jnp.asarray(rng.normal(size=(6, 12)))
    x = jnp.asarray(rng.normal(size=12))
    dls = DampedLeastSquares(np.sqrt(0.3))  # the damped step with mu = 0.3
    row = dls.direction(param, r, J, x)  # m <= n: row space
    # the same system with zero rows padded to m > n takes the column-space branch
    col = dls.direction(param, jnp.concatenate([r, jnp.zeros(8)]), jnp.pad(J, ((0, 8), (0, 0))), x)
    ref = -np.linalg.solve(J.T @ J + (dls.damping**2 + 0.2) * np.eye(12), J.T @ r + 0.2 * x)
    np.testing.assert_allclose(row, ref, rtol=1e-10)
    np.testing.assert_allclose(col, ref, rtol=1e-10)


# ----------------------------------------------------------------------------------------------
# Solvers reach random reachable problems and agree with optimistix


@pytest.mark.parametrize("name", list(SOLVERS))
def test_solvers_reach_chain_targets(chain_solutions, chain_batch, name):
    sk, start, targets = chain_batch
    problem, sols = chain_solutions
    sol = sols[name]
    assert np.all(np.asarray(sol.result == RESULTS.successful)), sol.result
    err = np.asarray(sol.target_errors)
    assert err.max() < 1e-5 * sk.height(), err.max()
    # independent check of the reported errors: FK of the returned pose
    t = fk(sk, sol.pose)
    direct = np.linalg.norm(np.asarray(t.positions[:, 6] - targets[0].position), axis=-1)
    np.testing.assert_allclose(direct, err[:, 0], atol=1e-10)
    if name not in ("transpose",):
        assert np.median(np.asarray(sol.steps)) < 40


def test_steps_ranking(chain_solutions):
    """Indicative iteration counts (ALGORITHMS.md 3): transpose >> pseudo-inverse, SDLS, GN."""
    _, sols = chain_solutions
    med = {k: float(np.median(np.asarray(s.steps))) for k, s in sols.items()}
    assert med["transpose"] > 3 * med["gn"]
    assert med["lm"] <= 20 and med["gn"] <= 20


@pytest.fixture(scope="module")
def rest_case(chain_batch):
    """The chain problems with a rest term, and optimistix.least_squares's optimum of each."""
    sk, start, targets = chain_batch
    problem = _chain_problem(sk, targets[0].position, targets[1].position, rest_weight=0.1)
    tip, mid = targets[0].position, targets[1].position

    def ref(tip_i, mid_i, pose0):
        one = _chain_problem(sk, tip_i[None], mid_i[None], rest_weight=0.1)
        one = eqx.tree_at(
            lambda p: p.targets,
            one,
            tuple(
                PositionTarget(t.bone, t.position[0], t.weight.reshape(-1)[0]) for t in one.targets
            ),
        )
        return _optx_reference(one, pose0)

    ref_res, ref_pose = jax.jit(jax.vmap(ref))(tip, mid, start)
    return problem, ref_res, ref_pose


@pytest.mark.parametrize("name", ["gn", "lm", "pinv", "optx"])
def test_rest_weight_agrees_with_optimistix(chain_batch, rest_case, name):
    """With a rest term the optimum is a compromise: every solver finds optimistix's residual."""
    sk, start, _ = chain_batch
    problem, ref_res, ref_pose = rest_case
    # the rest term keeps the targets > reach_tol away: let reach_tol accept that, and run to
    # the optimum rather than stopping close to it
    solver = eqx.tree_at(lambda s: s.reach_tol, SOLVERS[name], 1.0)
    if hasattr(solver, "rest_rtol"):
        solver = eqx.tree_at(lambda s: (s.rest_rtol, s.ftol), solver, (0.0, 0.0))
    sol = solve_clip(problem, start, solver, max_steps=500)
    ok = np.asarray(sol.result == RESULTS.successful)
    assert np.asarray(ref_res).min() > 1e-4  # not zero-residual problems
    # the objective is not convex: compare on the frames that found optimistix's basin
    same = np.abs(np.asarray(sol.residual) - np.asarray(ref_res)) <= 1e-7 * np.asarray(ref_res)
    assert ok.all() and same.sum() >= 6, (np.asarray(sol.residual), np.asarray(ref_res))
    np.testing.assert_allclose(
        fk(sk, sol.pose).positions[same], fk(sk, ref_pose).positions[same], atol=1e-5
    )
    if name == "lm":  # with the default reach_tol the compromise is not "reached"
        res = solve_clip(problem, start, SOLVERS[name], max_steps=500).result
        assert np.all(np.asarray(res == RESULTS.unreachable))


# ----------------------------------------------------------------------------------------------
# Locked bones, orientation targets, limits


def test_locked_bones_and_history(chain_batch):
    sk, start, targets = chain_batch
    pose0 = start[2]
    problem = Problem(sk, _frame(targets, 2), locked=["b1", "b4"])
    sol = solve(problem, pose0, LevenbergMarquardt(), max_steps=50, history=True)
    assert sol.result == RESULTS.successful
    for b in (1, 4):
        assert np.array_equal(np.asarray(sol.pose.rotations[b]), np.asarray(pose0.rotations[b]))
    moved = np.abs(np.asarray(sol.pose.rotations - pose0.rotations)).max(-1)
    assert moved[[0, 2, 3]].max() > 1e-3  # the free ones did move
    # the residual history: finite up to the last step, NaN after, non-increasing for LM
    h = np.asarray(sol.history)
    k = int(sol.steps)
    assert h.shape == (51,)
    assert np.all(np.isfinite(h[: k + 1])) and np.all(np.isnan(h[k + 1 :]))
    assert np.all(np.diff(h[: k + 1]) <= 1e-15)  # LM only accepts decreasing steps
    np.testing.assert_allclose(h[k], float(sol.residual), rtol=1e-6, atol=1e-14)
    # the same locks as data (`lock_mask`): one compiled solve for any locks, the same steps
    # and pose to rounding, the locked bones bit-identical
    mask = np.zeros(sk.num_bones)
    mask[[1, 4]] = 1.0
    data = Problem(sk, _frame(targets, 2), lock_mask=mask)
    as_data = solve(data, pose0, LevenbergMarquardt(), max_steps=50)
    assert int(as_data.steps) == k and as_data.result == RESULTS.successful
    for b in (1, 4):
        assert np.array_equal(np.asarray(as_data.pose.rotations[b]), np.asarray(pose0.rotations[b]))
    np.testing.assert_allclose(as_data.pose.rotations, sol.pose.rotations, rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="lock_mask needs one value per bone"):
        Problem(sk, _frame(targets, 2), lock_mask=[1.0])


def test_orientation_targets_reach_1e6_rad():
    sk = chain(5)
    rng = np.random.default_rng(8)
    a = _random_pose(rng, sk, 0.3)
    goal = fk(sk, _random_pose(rng, sk, 0.3, base=a))
    problem = Problem(
        sk,
        [
            OrientationTarget("b4", goal.rotations[4]),
            OrientationTarget("b2", goal.rotations[2]),
            PositionTarget("b4_End", goal.positions[5]),
        ],
    )
    for solver in (LevenbergMarquardt(),):
        sol = solve(problem, a, solver)
        assert sol.result == RESULTS.successful
        got = fk(sk, sol.pose).rotations
        for k, b in ((0, 4), (1, 2)):
            ang = float(quat.angle_between(got[b], goal.rotations[b]))
            assert ang < 1e-6
            np.testing.assert_allclose(float(sol.target_errors[k]), ang, atol=1e-9)


def test_joint_limit_is_respected(chain_skel):
    sk = chain_skel
    goal = jnp.asarray([3.0, 1.0, 0.0])  # to the side: needs a big bend at b0
    lim = Problem(
        sk,
        [PositionTarget("b5_End", goal)],
        free_root=False,
        limits={"b0": JointLimit(cone=0.3, weight=1e4)},
    )
    pose0 = Pose.rest(sk)
    free = _chain_problem(sk, jnp.broadcast_to(goal, (8, 3)), jnp.zeros((8, 3)), 0.0)
    batch = jax.tree.map(lambda v: jnp.broadcast_to(v, (8, *v.shape)), pose0)
    a = _clip(free, batch, "lm").pose[0]
    b = solve(lim, pose0, max_steps=200)

    def swing(pose):
        d = quat.multiply(quat.conjugate(sk.rest_rotations[0]), pose.rotations[0])
        axis = sk.offsets[1] / jnp.linalg.norm(sk.offsets[1])
        twist = jnp.concatenate([d[:1], jnp.dot(d[1:], axis) * axis])
        sw = quat.multiply(d, quat.conjugate(quat.normalize(twist)))
        return float(quat.angle_between(quat.identity(), sw))

    assert swing(a) > 0.5
    assert swing(b.pose) < 0.3 + 1e-3


# ----------------------------------------------------------------------------------------------
# Failures are values


@pytest.fixture(scope="module")
def straight():
    """chain(6)'s topology with collinear unit links: straight at rest, J rank-deficient."""
    base = chain(6)
    off = jnp.asarray([[0.0, 0.0, 0.0]] + [[0.0, 1.0, 0.0]] * 6)
    return Skeleton(base.names, base.parents, off, end_sites=base.end_sites)


@pytest.mark.parametrize("name", [n for n in SOLVERS if n != "optx"])
def test_unreachable_and_singular_stay_finite(chain_skel, straight, name):
    """Unreachable targets end finite, not successful, with a best effort; a straight chain
    (targets at, inside and beyond full reach, on its line) stays finite."""
    sk = chain_skel
    start = Pose(jnp.zeros((8, 3)), quat.identity((8, sk.num_bones)))
    rng = np.random.default_rng(12)
    far = jnp.asarray(rng.normal(size=(8, 3)) * 0.3 + np.asarray([0.0, 100.0, 0.0]))
    problem = _chain_problem(sk, far, far, mid_weight=0.0)
    sol = _clip(problem, start, name)
    reach = float(np.sum(np.linalg.norm(np.asarray(sk.offsets), axis=-1)))
    dist = np.linalg.norm(np.asarray(far), axis=-1)
    first = np.linalg.norm(np.asarray(far - fk(sk, start).positions[:, -1]), axis=-1)
    err = np.asarray(sol.target_errors)[:, 0]
    assert np.all(np.isfinite(np.asarray(sol.pose.rotations)))
    assert not np.any(np.asarray(sol.result == RESULTS.successful))
    # a best effort: never worse than the start (the non-monotone steps may not improve it)
    assert np.all(dist - reach - 1e-9 <= err) and np.all(err <= first + 1e-9)
    if name == "lm":  # the best effort points the chain at the target (up to ftol's stop)
        np.testing.assert_allclose(err, dist - reach, rtol=1e-4)
        assert np.all(np.asarray(sol.result == RESULTS.unreachable))

    tip = fk(straight, Pose.rest(straight)).positions[-1]
    goals = jnp.stack([tip * f for f in (1.0, 0.9, 0.5, 1.2, 1.0, 0.99, 1.01, 2.0)])
    start = Pose(jnp.zeros((8, 3)), quat.identity((8, straight.num_bones)))
    sol = _clip(_chain_problem(straight, goals, goals, mid_weight=0.0), start, name)
    assert np.all(np.isfinite(np.asarray(sol.pose.rotations)))
    assert np.all(np.isfinite(np.asarray(sol.residual)))


def test_nonfinite_inputs_are_reported(chain_batch, chain_solutions):
    sk, start, targets = chain_batch
    tip = targets[0].position.at[3, 1].set(jnp.nan)
    bad_start = Pose(start.root_position.at[5, 0].set(jnp.inf), start.rotations)
    sol = _clip(_chain_problem(sk, tip, targets[1].position), bad_start, "lm")
    res = np.asarray(sol.result._value)
    bad = int(RESULTS.nonfinite_input._value)
    # one broken frame does not spoil the others
    assert res[3] == bad and res[5] == bad and int(sol.steps[3]) == 0
    assert np.all(res[[0, 1, 2, 4, 6, 7]] == int(RESULTS.successful._value))
    one = Problem(sk, [PositionTarget("b5_End", tip[3])])
    with pytest.raises(Exception, match="NaN or inf"):
        solve(one, start[3], throw=True)


# ----------------------------------------------------------------------------------------------
# Clips, vmap, gradients


def test_solve_clip_equals_a_loop_of_solve(chain_batch, chain_solutions):
    sk, start, targets = chain_batch
    problem, sols = chain_solutions
    clip = sols["lm"]
    for i in range(3):
        p = Problem(sk, _frame(targets, i), free_root=False, scale=5.0)
        one = solve(p, start[i], SOLVERS["lm"], max_steps=200)
        np.testing.assert_allclose(one.pose.rotations, clip.pose.rotations[i], atol=1e-12)
        assert int(one.steps) == int(clip.steps[i])
        np.testing.assert_allclose(one.target_errors, clip.target_errors[i], atol=1e-12)


def test_implicit_gradient_matches_finite_differences(chain_batch):
    sk, start, targets = chain_batch
    pose0 = start[0]
    base_tip, base_mid = targets[0].position[0], targets[1].position[0]
    w = jnp.asarray(0.7)
    solver = LevenbergMarquardt(rtol=1e-14, atol=1e-14, ftol=0.0, rest_rtol=0.0)

    def make(tip, mid, weight):
        return Problem(
            sk, [PositionTarget("b5_End", tip, weight), PositionTarget("b3", mid)], rest_weight=0.05
        )

    def readout(pose):
        p = fk(sk, pose).positions
        return jnp.sum(p[2] * jnp.asarray([1.0, -2.0, 0.5])) + jnp.sum(pose.rotations[1] ** 3)

    def loss(tip, mid, weight, pose0):
        return readout(solve(make(tip, mid, weight), pose0, solver, max_steps=500).pose)

    grad = jax.jit(jax.grad(loss, argnums=(0, 2)))
    g_goal, g_w = grad(base_tip, base_mid, w, pose0)
    loss = jax.jit(loss)  # the 8 finite-difference solves share one compilation
    # finite differences are limited by how exactly the solver converges (about 1e-9 in x):
    # a larger step keeps that noise below the tolerance
    eps = 1e-3
    fd = []
    for k in range(3):
        e = jnp.zeros(3).at[k].set(eps)
        fd.append(
            (loss(base_tip + e, base_mid, w, pose0) - loss(base_tip - e, base_mid, w, pose0))
            / (2 * eps)
        )
    np.testing.assert_allclose(g_goal, np.asarray(fd), rtol=3e-4, atol=1e-6)
    fd_w = (loss(base_tip, base_mid, w + eps, pose0) - loss(base_tip, base_mid, w - eps, pose0)) / (
        2 * eps
    )
    np.testing.assert_allclose(g_w, fd_w, rtol=3e-4, atol=1e-6)

    # and exactly optimistix's implicit adjoint on the same objective
    def loss_optx(tip, weight):
        param = _param(make(tip, base_mid, weight), pose0)

        def fn(x, _):
            return jnp.concatenate([param.residual_rows(x), jnp.sqrt(0.05) * x])

        sol = optx.least_squares(
            fn, optx.LevenbergMarquardt(rtol=1e-13, atol=1e-13), param.zeros(), max_steps=500
        )
        return readout(param.to_pose(sol.value))

    ref = jax.jit(jax.grad(loss_optx, argnums=(0, 1)))(base_tip, w)
    np.testing.assert_allclose(g_goal, ref[0], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(g_w, ref[1], rtol=1e-6, atol=1e-9)

    # at a zero-displacement solution (targets met by pose0 itself): finite, and the pose moves
    # with the target like the minimum-norm IK change
    here = fk(sk, pose0).positions
    g0, gw0 = grad(here[6], here[3], w, pose0)
    assert np.all(np.isfinite(g0)) and np.isfinite(gw0)
    fd0 = (
        loss(here[6] + eps * jnp.eye(3)[0], here[3], w, pose0)
        - loss(here[6] - eps * jnp.eye(3)[0], here[3], w, pose0)
    ) / (2 * eps)
    np.testing.assert_allclose(g0[0], fd0, rtol=1e-3, atol=1e-6)


def test_a_static_root_rig_translates_its_moving_root():
    """`Problem(root="Hips")` on a shared clip wrapped in a static, turned and moved
    `joint_Root`: the solve moves the pelvis's own translation, the static bone's channels
    stay as they were to the bit, and every world position is the unwrapped rig's solve (to
    1e-6 of the height); without `root=` the static bone is what moves."""
    import jaxik
    from conftest import shared_file
    from jaxik.examples import with_static_root
    from jaxik.io import load_bvh

    sk, motion = load_bvh(shared_file("bvh", "cmu_01_01.bvh"))
    first = motion[0:2]
    turn = np.array([np.cos(0.35), 0.3 * np.sin(0.35), np.sin(0.35), 0.2 * np.sin(0.35)])
    wsk, wm = with_static_root(sk, first, rotation=turn, position=(40.0, 3.0, -25.0))
    world = np.asarray(jaxik.fk(sk, first.pose[0]).positions)
    bones = ("LeftHand", "RightFoot", "Head")
    goals = [
        world[sk.index(b)] + d for b, d in zip(bones, np.eye(3) * 0.05 * sk.height(), strict=True)
    ]

    def run(skeleton, pose, **kw):
        targets = [PositionTarget(b, g) for b, g in zip(bones, goals, strict=True)]
        problem = Problem(skeleton, targets, rest_weight=1e-3, scale=sk.height(), **kw)
        return solve(problem, pose, LevenbergMarquardt(), max_steps=60)

    plain = run(sk, first.pose[0])
    moved = run(wsk, wm.pose[0], root="Hips")
    p0, p1 = wm.pose[0], moved.pose
    for a, b in ((p0.rotations[0], p1.rotations[0]), (p0.root_position, p1.root_position)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(p0.translations[0]), np.asarray(p1.translations[0]))
    assert np.abs(np.asarray(p1.translations[1] - p0.translations[1])).max() > 0.1  # the pelvis
    np.testing.assert_allclose(
        np.asarray(jaxik.fk(wsk, p1).positions)[1:],
        np.asarray(jaxik.fk(sk, plain.pose).positions),
        rtol=0,
        atol=1e-6 * sk.height(),
    )
    np.testing.assert_allclose(float(moved.root_travel), float(plain.root_travel), rtol=1e-6)
    bare = run(wsk, wm.pose[0]).pose  # bone 0 carries the translation
    assert np.abs(np.asarray(bare.root_position - p0.root_position)).max() > 0.1
    with pytest.raises(ValueError, match="no bone named 'Hps'"):
        Problem(wsk, [PositionTarget("Head", goals[2])], root="Hps")
