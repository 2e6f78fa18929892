"""Hierarchical displacement-map editing: constraints hold, locks hold, the edit is local."""

from __future__ import annotations

import numpy as np
import pytest

from jaxik.batch import compilations
from jaxik.editing import Lock, Pin, Reach, UnreachableError, detect_contacts, edit
from jaxik.examples import default_character
from jaxik.io import parse_bvh_string
from jaxik.io.bvh import format_bvh_string
from jaxik.pose import Motion, Pose
from jaxik.skeleton import Skeleton
from jaxik.solvers import LevenbergMarquardt as LM
from realclips import np_fk, np_transforms

FEET = ["LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase"]


def _positions(sk, motion):
    # numpy, bone by bone: an eager jaxik FK compiles its ops anew for every clip length
    return np_fk(sk, motion)


@pytest.fixture(scope="module")
def walk_edit():
    """Two reaches (one with the spine locked nowhere) and planted feet on the built-in walk."""
    c = default_character(120, 30.0)
    sk, m = c.skeleton, c.motion
    before = _positions(sk, m)
    hand = sk.index("RightHand")
    up = np.array([0.0, 0.3, 0.25])
    reaches = [
        Reach("RightHand", 40, tuple(before[40, hand] + up)),
        Reach("LeftHand", 80, tuple(before[80, sk.index("LeftHand")] + [0.1, 0.35, 0.2])),
    ]
    pins = detect_contacts(sk, m, FEET)
    locks = [Lock("Neck"), Lock("Head")]
    result = edit(sk, m, [*reaches, *pins, *locks])
    return sk, m, before, _positions(sk, result.motion), reaches, pins, result


def test_constraints_hold_within_tol(walk_edit):
    sk, m, before, after, reaches, pins, result = walk_edit
    rep = result.report
    standing = np.percentile(np.ptp(before[..., 1], axis=1), 95)  # Y up, over the clip
    assert rep.converged and rep.tol == pytest.approx(1e-3 * standing)
    for r in reaches:
        err = np.linalg.norm(after[r.frame, sk.index(r.bone)] - np.asarray(r.position))
        assert err <= rep.tol, (r.bone, err)
    for p in pins:
        b, (a, e) = sk.index(p.bone), p.frames
        assert np.linalg.norm(after[a:e, b] - before[a:e, b], axis=-1).max() <= rep.tol
    # the reaches really moved the hands (the edit is not a no-op)
    assert rep.initial_max_error > 100 * rep.tol


def test_error_never_grows_from_level_to_level(walk_edit):
    rep = walk_edit[-1].report
    errs = [rep.initial_max_error] + [lv.max_error for lv in rep.levels]
    assert all(b <= a * (1 + 1e-9) for a, b in zip(errs, errs[1:], strict=False)), errs
    cells = [lv.cells for lv in rep.levels]
    assert all(b in (a, 2 * a) for a, b in zip(cells, cells[1:], strict=False))


def test_locked_bones_bit_identical(walk_edit):
    sk, m, *_, result = walk_edit
    for name in ("Neck", "Head"):
        b = sk.index(name)
        np.testing.assert_array_equal(result.motion.pose.rotations[:, b], m.pose.rotations[:, b])
    # a bone that the edit does use did change (by more than a degree somewhere)
    arm = sk.index("RightArm")
    change = np.asarray(result.motion.pose.rotations[:, arm] - m.pose.rotations[:, arm])
    assert np.abs(change).max() > 0.01


def test_displacement_is_smooth(walk_edit):
    sk, m, before, after, *_ = walk_edit
    d = after - before  # world displacement of every bone
    scale = np.abs(d).max()
    jumps = np.abs(np.diff(d, axis=0)).max()
    bends = np.abs(np.diff(d, 2, axis=0)).max()
    # a reach eased over 15 frames rises over several frames, and without kinks: a one-frame
    # spike would change by about its size per frame and bend by twice its change
    assert jumps < 0.35 * scale, (jumps, scale)
    assert bends < 0.6 * jumps, (bends, jumps)


def test_layer_reproduces_the_edit_and_saves_as_bvh(walk_edit, tmp_path):
    sk, m, *_, result = walk_edit
    again = result.layer.apply(m, sk)
    np.testing.assert_allclose(again.pose.rotations, result.motion.pose.rotations, atol=1e-12)
    np.testing.assert_allclose(
        again.pose.root_position, result.motion.pose.root_position, atol=1e-12
    )
    sk2, m2 = parse_bvh_string(format_bvh_string(sk, result.motion))
    np.testing.assert_allclose(_positions(sk2, m2), _positions(sk, result.motion), atol=1e-5)


def test_a_second_edit_compiles_nothing(walk_edit):
    """Same constrained frames and bones, new target positions: every level and the IK reuse
    the first edit's compilations (the cell count is data, the IK a module-level function)."""
    sk, m, before, _, reaches, pins, first = walk_edit
    moved = [
        Reach(r.bone, r.frame, tuple(np.asarray(r.position) + [0.05, -0.05, 0.0])) for r in reaches
    ]
    before_compiles = compilations()
    second = edit(sk, m, [*moved, *pins, Lock("Neck"), Lock("Head")])
    compiles = compilations() - before_compiles
    assert second.report.converged and len(second.report.levels) > 1
    assert compiles == 0, f"{compiles} compilations in a repeated edit"
    hand = sk.index("RightHand")
    after = _positions(sk, second.motion)
    assert np.linalg.norm(after[40, hand] - moved[0].position) <= second.report.tol


def test_an_edit_at_other_frames_with_the_hands_swapped_compiles_nothing(walk_edit):
    """The hands swapped and the frames moved (one window cut by the clip's end): the solved
    frames differ in number a little and the weight patterns differ, but both are padded to
    the same buckets, so the IK and the fit compiled by the first edit serve this one too."""
    sk, m, before, _, reaches, pins, first = walk_edit
    moved = [
        Reach("LeftHand", 37, tuple(before[37, sk.index("LeftHand")] + [0.05, 0.3, 0.2])),
        Reach("RightHand", 106, tuple(before[106, sk.index("RightHand")] + [0.05, 0.3, 0.2])),
    ]
    before_compiles = compilations()
    # keep_ends=False: the window stays cut by the clip's end (by default its ease would be
    # shrunk to keep the last frame, with a warning)
    second = edit(sk, m, [*moved, *pins, Lock("Neck"), Lock("Head")], keep_ends=False)
    compiles = compilations() - before_compiles
    assert second.report.constrained_frames != first.report.constrained_frames
    assert second.report.converged
    assert compiles == 0, f"{compiles} compilations in an edit of the same shape bucket"


def test_flat_skeleton_edits():
    """A skeleton with no vertical extent (height 0) scales by its largest extent instead."""
    sk = Skeleton(["root", "a", "b"], [-1, 0, 1], np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0]]))
    m = Motion(Pose.rest(sk, (20,)), 30.0)
    # the default 15-frame ease would reach both ends of the 20 frames: shrunk, with a warning
    with pytest.warns(UserWarning, match=r"Reach b@10: its ease of 15 frames .* shrunk to 9"):
        result = edit(sk, m, [Reach("b", 10, (1.5, 0.0, 1.0))])
    assert result.report.converged and 0 < result.report.tol <= 1e-2
    end = _positions(sk, result.motion)[10, 2]
    assert np.linalg.norm(end - [1.5, 0.0, 1.0]) <= result.report.tol
    with pytest.raises(ValueError, match="rest_weight must be a non-negative number"):
        edit(sk, m, [Reach("b", 10, (1.5, 0.0, 1.0), ease=5.0)], rest_weight=-1.0)


@pytest.mark.parametrize("base_cells", [None, 16])
def test_edit_is_exactly_zero_outside_the_reach_and_its_ease(base_cells):
    """Whatever the cell width (16 cells: 15 frames, as wide as the ease), every channel of
    every frame outside the reach plus its ease is bit-identical to the input."""
    c = default_character(241, 30.0)
    sk, m = c.skeleton, c.motion
    before = _positions(sk, m)
    target = before[60, sk.index("RightHand")] + [0.0, 0.2, 0.2]
    # the zeroing is the fit's, whatever the IK: LM compiles fastest
    result = edit(
        sk, m, [Reach("RightHand", 60, tuple(target))], base_cells=base_cells, solver=LM()
    )
    after = _positions(sk, result.motion)
    assert result.report.converged
    ease = 15  # 0.5 s at 30 fps
    same = np.all(np.asarray(result.motion.pose.rotations) == np.asarray(m.pose.rotations), (1, 2))
    same &= np.all(
        np.asarray(result.motion.pose.root_position) == np.asarray(m.pose.root_position), 1
    )
    changed = np.flatnonzero(~same)
    assert changed.min() > 60 - ease and changed.max() < 60 + ease, changed
    assert len(changed) > 10  # the reach is a gesture over the ease, not a one-frame spike
    assert result.report.unchanged_frames == int(same.sum())
    assert result.report.windows == ((60 - ease + 1, 60 + ease),)
    np.testing.assert_array_equal(after[: 60 - ease + 1], before[: 60 - ease + 1])


def test_unreachable_targets_are_named_before_solving():
    # the clip and the solver of the test above: its IK, fit and FK compilations serve here
    c = default_character(241, 30.0)
    sk, m = c.skeleton, c.motion
    pos = _positions(sk, m)
    far = pos[30, 0] + [0.0, 0.5, 5.0]  # 5 m from the hips of a 1.7 m character
    with pytest.raises(
        UnreachableError, match=r"Reach RightHand@30: the target is 5\.\d* from the root"
    ) as e:
        edit(
            sk,
            m,
            [
                Reach("RightHand", 30, tuple(far)),
                Reach("LeftHand", 30, tuple(pos[30, sk.index("LeftHand")])),
            ],
        )
    assert [c.name for c in e.value.constraints] == ["Reach RightHand@30"]
    c = e.value.constraints[0]
    assert c.distance > c.limit and not c.reachable
    # without the check the edit runs, keeps the root within its cap and reports the failure
    result = edit(
        sk, m, [Reach("RightHand", 30, tuple(far))], check_reach=False, max_levels=3, solver=LM()
    )
    rep = result.report
    assert not rep.converged and [c.name for c in rep.failed] == ["Reach RightHand@30"]
    shift = np.linalg.norm(
        np.asarray(result.motion.pose.root_position - m.pose.root_position), axis=-1
    )
    assert shift.max() <= 1.05 * rep.max_root_shift


def test_bad_constraints_name_the_problem():
    c = default_character(30, 30.0)
    sk, m = c.skeleton, c.motion
    with pytest.raises(
        ValueError, match="Reach RightHand@40: frame 40 outside the motion's frames 0..29"
    ):
        edit(sk, m, [Reach("RightHand", 40, (0, 1, 0))])
    with pytest.raises(ValueError, match="no bone named 'RightHnad'"):
        edit(sk, m, [Reach("RightHnad", 4, (0, 1, 0))])
    with pytest.raises(ValueError, match="Pin LeftFoot@20:40: frames 20:40 are outside"):
        edit(sk, m, [Pin("LeftFoot", (20, 40))])
    with pytest.raises(ValueError, match="at least one Reach or Pin"):
        edit(sk, m, [Lock("Spine")])


def test_two_targets_of_one_bone_keep_their_own_held_frames():
    """Reaches 10 frames apart with 15-frame eases blend into each other; each still holds
    its own frame (the stronger target wins a frame), and targets held over common frames
    are refused by name."""
    # internal: which samples an edit holds shows only in its plan, not without solving
    from jaxik.editing._plan import plan_edit

    c = default_character(90, 30.0)
    sk, m = c.skeleton, c.motion
    world = np_transforms(sk, m.pose)
    pos, rot = world.positions, world.rotations
    a, b = (0.1, 1.3, 0.5), (0.3, 1.2, 0.6)
    cons = [Reach("RightHand", 40, a), Reach("RightHand", 50, b)]
    plan = plan_edit(sk, m, cons, pos, rot, 15.0, 1.0)
    k = plan.cons.pos_bones.index(sk.index("RightHand"))
    slot = {int(f): i for i, f in enumerate(plan.frames)}
    for f, target in ((40, a), (50, b)):
        assert plan.hold[slot[f], k]
        np.testing.assert_allclose(plan.cons.positions[slot[f], k], target)
    assert plan.hold[:, k].sum() == 2  # only the two held frames are constraints
    with pytest.raises(
        ValueError, match="Reach RightHand@40:46 and Reach RightHand@44:50 both hold"
    ):
        edit(sk, m, [Reach("RightHand", (40, 46), a), Reach("RightHand", (44, 50), b)])
    with pytest.raises(ValueError, match="tol must be a non-negative length"):
        edit(sk, m, [Reach("RightHand", 40, a)], tol=-1.0)


def test_default_solver_is_whole_body_only_where_it_can_meet_every_target():
    from jaxik import solvers as ik
    from jaxik.editing import default_solver

    sk = default_character(10, 30.0).skeleton
    hand = Reach("RightHand", 5, (0.0, 1.0, 0.0))
    toe = Pin("LeftToeBase", (0, 5))
    assert isinstance(default_solver(sk, [hand, toe, Lock("Head")]), ik.WholeBody)
    # a head reach, a locked elbow on the reaching arm, a fixed toe: joints WholeBody lacks
    for cons in (
        [Reach("Head", 5, (0.0, 1.8, 0.0))],
        [hand, Lock("RightForeArm")],
        [Pin("LeftToeBase", (0, 5), position=(0.0, 0.0, 0.0))],
    ):
        assert isinstance(default_solver(sk, cons), ik.LevenbergMarquardt), cons


def test_a_reach_with_a_rotation_holds_it_and_blends_into_it():
    """A Reach with a world rotation held over frames: the plan's rotation targets are the
    rotation at the held frames and, over the ease, the slerp (numpy, in the test) from the
    bone's own rotation by the ease weight, which rises from 0 to 1."""
    # internal: the plan is where the blended rotation targets show
    from jaxik.editing._plan import plan_edit

    c = default_character(90, 30.0)
    sk, m = c.skeleton, c.motion
    world = np_transforms(sk, m.pose)
    pos, rot = world.positions, world.rotations
    q = np.array([np.cos(0.4), 0.0, np.sin(0.4), 0.0])
    hand = sk.index("RightHand")
    plan = plan_edit(
        sk, m, [Reach("RightHand", (40, 46), (0.2, 1.3, 0.5), q, 8.0)], pos, rot, 15.0, 1.0
    )
    r = plan.cons.rot_bones.index(hand)
    got = np.asarray(plan.cons.rotations[:, r])
    for i, f in enumerate(plan.frames):
        if 40 <= f < 46:
            assert abs(abs(got[i] @ q) - 1) < 1e-6, f
    before = [i for i, f in enumerate(plan.frames) if f < 40]
    assert len(before) >= 3
    dots = [abs(got[i] @ q) for i in before]
    assert np.all(np.diff(dots) >= -1e-9)  # nearer the held frames, nearer the rotation
    # each eased target lies on the arc from the bone's own rotation to q
    for i in before:
        own = rot[plan.frames[i], hand]
        own = own * np.sign(own @ q)
        full = np.arccos(np.clip(abs(own @ q), -1, 1))
        part = np.arccos(np.clip(abs(own @ got[i]), -1, 1)) + np.arccos(
            np.clip(abs(got[i] @ q), -1, 1)
        )
        assert abs(part - full) < 1e-5


@pytest.fixture(scope="module")
def chain_edit():
    """A 4-bone chain's 24-frame clip and a scalar of its edit by a Reach of the end bone,
    as a function of the target's position and rotation (7 numbers)."""
    import jax
    import jax.numpy as jnp

    from jaxik import quat

    sk = Skeleton(
        ["root", "a", "b", "c"],
        [-1, 0, 1, 2],
        np.array([[0.0, 0, 0], [0, 1, 0], [0, 1, 0], [0.5, 0.5, 0]]),
    )
    t = np.linspace(0.0, 1.0, 24)
    rv = 0.3 * np.stack([np.sin(2 * t + i)[:, None] * [1.0, 0.5, 0.2] for i in range(4)], 1)
    m = Motion(Pose(np.c_[t, 0 * t, 0 * t], np.asarray(quat.exp(rv))), 30.0)
    end = np_fk(sk, m)[12, 3]
    x0 = np.r_[end + [0.2, 0.1, 0.15], np.cos(0.3), 0.0, np.sin(0.3), 0.0]
    weights = (np.arange(24 * 4 * 4).reshape(24, 4, 4) % 7) / 7.0
    # a solve run to convergence (no early stop on a rest term) and a rest pull that
    # converges fast: the implicit derivative is the derivative of what the solver returns
    solver = LM(rest_rtol=0.0, ftol=1e-14)

    def scalar(x):
        reach = Reach("c", 12, x[:3], rotation=x[3:], ease=6.0)
        out = edit(sk, m, [reach], solver=solver, ik_steps=60, max_levels=2, rest_weight=0.1)
        pose = out.motion.pose
        return jnp.sum(pose.rotations * weights) + jnp.sum(pose.root_position**2)

    return jax, jnp, scalar, x0


def test_edit_differentiates_in_both_modes_against_central_differences(chain_edit):
    """Forward and reverse mode of a scalar of an edit with respect to a Reach's position and
    rotation agree with central differences of the edit itself (float64) and with each other,
    and the edit traced gives the value it gives run on numbers."""
    jax, jnp, scalar, x0 = chain_edit
    h = 1e-3  # the solves stop at ~1e-10: smaller steps see that noise, larger its curvature
    fd = np.array(
        [
            (scalar(jnp.asarray(x0 + h * e)) - scalar(jnp.asarray(x0 - h * e))) / (2 * h)
            for e in np.eye(7)
        ]
    )
    assert np.abs(fd[:3]).min() > 1e-2  # the position matters...
    assert np.abs(fd[3:]).max() > 1e-2  # ...and so does the rotation
    # forward mode: the linearised edit (`jax.jvp`'s programs, compiled once); reverse mode:
    # its transpose, which is what `jax.grad` runs (the two share one linearisation, so the
    # test compiles one set of programs for each mode rather than one per entry point)
    value, forward = jax.linearize(scalar, jnp.asarray(x0))
    # the same value to the solves' convergence (the traced programs round differently, and
    # the solves stop at steps of ~1e-10)
    assert float(value) == pytest.approx(float(scalar(jnp.asarray(x0))), rel=1e-8)
    (grad,) = jax.linear_transpose(forward, jnp.asarray(x0))(jnp.ones_like(value))
    scale = np.abs(fd).max()
    np.testing.assert_allclose(grad, fd, rtol=0, atol=1e-5 * scale)
    v = np.linspace(-1.0, 1.0, 7)
    np.testing.assert_allclose(forward(jnp.asarray(v)), fd @ v, rtol=1e-5)
    # the Jacobian by columns (forward) equals the one by rows (reverse)
    columns = np.array([forward(jnp.asarray(e)) for e in np.eye(7)])
    np.testing.assert_allclose(columns, grad, rtol=1e-8, atol=0)
    with pytest.raises(ValueError, match="outside jax.jit"):
        jax.jit(scalar)(jnp.asarray(x0))
