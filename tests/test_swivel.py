"""Limbs that stay natural (docs/editing.md, "Limbs"): the closed-form two-bone solve keeps a
limb's swivel continuous and its bend on its side, and the figures that say so.

- `two_bone`: a straight limb bends the way its fallback hinge says; a target moving
  continuously across the limb's plane moves the limb continuously (no branch is chosen per
  call); a limb a little past straight passes back through straight continuously; finite
  gradients at a straight limb.
- The figures (`limb_figures`) fail where they should: a knee mirrored through straight, an
  upper arm swung about its own axis, an elbow path that goes out and back twice.
- Reaches of the hand in front, to the side, above and across the body at 0.1-0.3 of the
  height, the feet pinned on their contacts, on the CMU walk and the Rokoko dance: the
  reaching arm turns no faster than twice the input's fastest plus what the target asks (its
  angular rate as seen from the shoulder, and the bend's), and no limb is bent through
  straight where the input's is not; held at one pose (the clip's middle frame, still), the
  elbow's path is one bump.
- The leg solve (`batch cleanup`): a walk whose knees are straight at heel strike, with the
  root to be lowered there, bends them the way they bend.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import shared_file
from jaxik import quat
from jaxik.batch import cleanup_clip
from jaxik.editing import Reach, detect_contacts, edit

# internal: the figures on motions an edit's report cannot show (constructed flips, cleanups)
from jaxik.editing._limbs import FLIP_ANGLE, bend_angles, limb_figures, path_phases
from jaxik.examples import default_character
from jaxik.ground import estimate_up
from jaxik.io import load_bvh
from jaxik.pose import Motion, Pose
from jaxik.solvers import LimbMap, WholeBody, guess_limbs, solve_limb, two_bone

# internal: the clip's own hinges, handed to WholeBody here as edit hands them to its default
from jaxik.solvers._wholebody import clip_hinges, mean_hinge
from realclips import np_transforms

WAYS = ("front", "side", "above", "across")
SIZES = (0.1, 0.3)  # the range's ends; 0.2 is the default edit's case below
IDENT = jnp.asarray([1.0, 0.0, 0.0, 0.0])


# -- two_bone ---------------------------------------------------------------------------------


def _signed_bend(a, b, hinge) -> np.ndarray:
    """The bend of links `a`, `b` (rows) signed about `hinge` (0 straight)."""
    c = np.cross(a, b)
    return np.arctan2(c @ hinge, np.sum(a * b, axis=-1))


@pytest.fixture(scope="module")
def solve_rows():
    """`two_bone` over rows (one compilation): a limb at the origin, no parent rotation."""

    def row(q_upper, q_lower, a, b, target, hinge):
        return two_bone(IDENT, jnp.zeros(3), q_upper, q_lower, a, b, target, 0.0, hinge)

    return jax.jit(jax.vmap(row))


def _end_and_knee(qu, ql, a, b):
    qu, ql, a, b = (np.asarray(x) for x in (qu, ql, a, b))
    knee = np.asarray(quat.rotate(qu, a))
    lower = np.asarray(quat.rotate(quat.multiply(qu, ql), b))
    return knee + lower, knee, lower


@pytest.mark.parametrize("lean", [1e-4, 1e-3])
def test_a_straight_limb_bends_the_way_its_fallback_says(cmu_humanoid, lean):
    """A leg straight but for a lean of about `lean` radians per axis (within a degree of
    straight) in any direction, backwards too, bent by a target nearer than its length: it
    bends positively about the hinge it is given, whichever way it leans (the solve before
    this took the side from the lean's sign, or the plane from the lean itself: 12 of the 24
    rows bent the other way)."""
    sk = cmu_humanoid
    leg = ("LeftUpLeg", "LeftLeg", "LeftFoot")
    u, k, e = (sk.index(b) for b in leg)
    rng = np.random.default_rng(0)
    n = 24
    rot = np.tile(np.asarray(quat.identity((sk.num_bones,))), (n, 1, 1))
    rot[:, k] = np.asarray(quat.exp(jnp.asarray(rng.normal(size=(n, 3)) * lean)))
    poses = Pose(jnp.zeros((n, 3)), jnp.asarray(rot))
    world = np_transforms(sk, poses)
    length = np.linalg.norm(world.positions[0, e] - world.positions[0, u])
    down = world.positions[:, e] - world.positions[:, u]
    targets = world.positions[:, u] + rng.uniform(0.75, 0.95, (n, 1)) * down
    targets += rng.normal(size=(n, 3)) * 0.01 * length
    h = np.cross(sk.offsets[k], [0.0, 0.0, 1.0])  # the knee's hinge: the foot goes back (-Z)
    h = jnp.asarray(h / np.linalg.norm(h))
    solve = jax.jit(jax.vmap(lambda p, t: solve_limb(sk, p, leg, t, 0.0, h)))
    new, ok = solve(poses, jnp.asarray(targets))
    assert np.all(np.asarray(ok))
    after = np_transforms(sk, new)
    np.testing.assert_allclose(after.positions[:, e], targets, atol=1e-9 * length)
    a_ = after.positions[:, k] - after.positions[:, u]
    b_ = after.positions[:, e] - after.positions[:, k]
    hw = np.asarray(quat.rotate(jnp.asarray(after.rotations[:, u]), jnp.broadcast_to(h, (n, 3))))
    side = np.sum(np.cross(a_, b_) * hw, axis=-1) / (
        np.linalg.norm(a_, axis=-1) * np.linalg.norm(b_, axis=-1)
    )
    assert side.min() > np.sin(np.radians(10.0)), np.degrees(np.arcsin(side))


@pytest.mark.parametrize(
    "bend,sweep",
    [
        # across the plane in front of the arm
        (1.0, lambda s: np.stack([0.3 + 0 * s, 0.2 + 0 * s, 0.35 * s], -1)),
        # a folded arm asked to straighten towards behind its shoulder, across its plane:
        # nearly opposite the way the straightened arm would point, where an aim taken from
        # the bent-then-straightened limb turns about an axis that flips as the target crosses
        (2.6, lambda s: 0.55 * _unit(np.stack([-0.97 + 0 * s, -0.24 + 0 * s, 0.3 * s], -1))),
    ],
)
def test_a_target_moving_across_the_limb_plane_moves_the_limb_continuously(solve_rows, bend, sweep):
    """A bent arm; its target sweeps on a path across the arm's plane: the elbow and both
    rotations move in steps in proportion to the target's, with no jump anywhere (on the
    second path the solve before this one moved the elbow 30 times as far as the target in
    one step, the upper arm by 9 degrees)."""
    k = 801
    a = np.tile([0.3, 0.0, 0.0], (k, 1))
    b = np.tile([0.27, 0.0, 0.0], (k, 1))
    q_lower = jnp.tile(quat.from_axis_angle(jnp.asarray([0.0, 0.0, 1.0]), bend), (k, 1))
    hinge = np.tile([0.0, 0.0, 1.0], (k, 1))  # the plane: z = 0
    targets = sweep(np.linspace(-1.0, 1.0, k))
    qu, ql, ok = solve_rows(jnp.tile(IDENT, (k, 1)), q_lower, a, b, targets, hinge)
    assert np.all(np.asarray(ok))
    end, knee, _ = _end_and_knee(qu, ql, a, b)
    np.testing.assert_allclose(end, targets, atol=1e-9)
    step = np.linalg.norm(np.diff(targets, axis=0), axis=-1).max()
    assert np.linalg.norm(np.diff(knee, axis=0), axis=-1).max() < 5 * step
    for q in (np.asarray(qu), np.asarray(ql)):
        turn = 2 * np.arccos(np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=-1)), 0, 1))
        assert turn.max() < 10 * step / 0.27, turn.max()


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_a_limb_past_straight_comes_back_through_straight_continuously(solve_rows):
    """A knee locked 2 degrees past straight (bent the other way from its hinge): at its own
    distance it stays as it is; asked to bend further it passes through straight to the
    hinge's side, continuously in the distance asked (exact again from 1.5 times its bend)."""
    k = 2001  # a millimetre in steps of half a micron: near straight the bend is fast
    a = np.tile([0.0, -0.45, 0.0], (k, 1))
    b = np.tile([0.0, -0.45, 0.0], (k, 1))
    h = np.array([1.0, 0.0, 0.0])
    back = quat.from_axis_angle(jnp.asarray(h), -np.radians(2.0))
    now = np.linalg.norm(a[0] + np.asarray(quat.rotate(back, jnp.asarray(b[0]))))
    dist = now - np.linspace(0.0, 0.001, k)
    targets = np.stack([np.zeros(k), -dist, np.zeros(k)], axis=-1)
    qu, ql, _ = solve_rows(
        jnp.tile(IDENT, (k, 1)), jnp.tile(back, (k, 1)), a, b, targets, np.tile(h, (k, 1))
    )
    end, knee, lower = _end_and_knee(qu, ql, a, b)
    hw = np.asarray(quat.rotate(qu, jnp.asarray(np.tile(h, (k, 1)))))
    bends = np.array([_signed_bend(knee[i : i + 1], lower[i : i + 1], hw[i])[0] for i in range(k)])
    assert bends[0] == pytest.approx(-np.radians(2.0), abs=1e-9)  # as it was
    assert bends[-1] > np.radians(3.0)  # bent the hinge's way
    assert np.abs(np.diff(bends)).max() < np.radians(0.2)  # no jump
    exact = np.abs(bends) >= 1.5 * np.radians(2.0) - 1e-9
    np.testing.assert_allclose(end[exact], targets[exact], atol=1e-9)
    miss = np.linalg.norm(end - targets, axis=-1).max()
    assert miss < 0.45 * np.radians(2.0) ** 2  # short of it in between, by l beta0^2 / 4


def test_gradients_are_finite_at_a_straight_limb():
    a = jnp.asarray([0.0, -0.45, 0.0])
    b = jnp.asarray([0.0, -0.42, 0.0])

    def end(target, q_lower, hinge):
        qu, ql, _ = two_bone(IDENT, jnp.zeros(3), IDENT, q_lower, a, b, target, 0.0, hinge)
        return jnp.sum(quat.rotate(qu, a + quat.rotate(ql, b)) * jnp.asarray([0.3, 1.0, 0.2]))

    grad = jax.jit(jax.grad(end, argnums=(0, 1, 2)))
    h = jnp.asarray([1.0, 0.0, 0.0])
    for target in ([0.0, -0.8, 0.05], [0.0, -0.87, 0.0], [0.0, -0.95, 0.0]):  # in, at, past reach
        g = grad(jnp.asarray(target), IDENT, h)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g), target


# -- the figures fail where they should -------------------------------------------------------


@pytest.fixture(scope="module")
def walker():
    c = default_character(150, 30.0)
    sk, m = c.skeleton, c.motion
    return sk, m, np_transforms(sk, m.pose)


def test_path_phases_counts_out_and_back():
    t = np.linspace(0.0, 1.0, 101)[:, None]
    bump = np.sin(np.pi * t) * [0.0, 0.0, 1.0]
    assert path_phases(bump) == 1
    assert path_phases(np.sin(2 * np.pi * t) * [0.0, 0.0, 1.0]) == 2  # out ahead, back behind
    twice = np.abs(np.sin(2 * np.pi * t)) * [0.0, 1.0, 0.0]
    assert path_phases(twice) == 2  # out and back twice
    assert path_phases(bump * 1e-6, floor=1e-3) == 0


def test_the_figures_see_a_knee_flipped_through_straight(walker):
    sk, m, before = walker
    leg = guess_limbs(sk).left_leg
    u, k, e = (sk.index(b) for b in leg)
    h = mean_hinge(before.rotations, before.positions, (u, k, e))
    bends = bend_angles(before.rotations, before.positions, (u, k, e), h)
    # mirror the knee's bend through straight on a few frames (about its hinge)
    frames = np.arange(40, 44)
    rot = np.array(m.pose.rotations, np.float64)
    for f in frames:
        turn = quat.from_axis_angle(jnp.asarray(h), -2.0 * bends[f])
        rot[f, k] = np.asarray(quat.multiply(turn, rot[f, k]))
    after = np_transforms(sk, Pose(m.pose.root_position, rot, m.pose.translations))
    fig = limb_figures(sk, before, after, (30, 60), [leg])
    assert fig.flips == len(frames) and bends[frames].min() > FLIP_ANGLE
    assert fig.excess > 1.0  # the knee snapped there and back
    same = limb_figures(sk, before, before, (30, 60), [leg])
    assert (same.flips, same.phases) == (0, 0) and same.excess == pytest.approx(0.5)


def test_the_figures_see_an_upper_arm_swung_about_its_own_axis(walker):
    """The swivel swung by 90 degrees for 6 frames: the elbow goes round and back (a
    displacement the hand does not have), far faster than the input turns."""
    sk, m, before = walker
    arm = guess_limbs(sk).right_arm
    u, k, e = (sk.index(b) for b in arm)
    p = before.positions
    frames = np.arange(70, 76)
    rot = np.array(m.pose.rotations, np.float64)
    parent_rot = np.asarray(before.rotations)[frames, sk.parents[u]]
    for i, f in enumerate(frames):
        axis = p[f, e] - p[f, u]  # the shoulder-to-wrist axis, in the parent's frame
        local = np.asarray(quat.rotate(quat.conjugate(jnp.asarray(parent_rot[i])), axis))
        turn = quat.from_axis_angle(jnp.asarray(local), np.pi / 2)
        rot[f, u] = np.asarray(quat.multiply(turn, rot[f, u]))
    after = np_transforms(sk, Pose(m.pose.root_position, rot, m.pose.translations))
    fig = limb_figures(sk, before, after, (60, 90), [arm]).limbs[0]
    np.testing.assert_allclose(after.positions[:, e], p[:, e], atol=1e-9)  # the hand stays
    assert fig.end_phases == 0 and fig.phases >= 1
    assert fig.speed > 2.0 * fig.speed_bound


def test_the_demand_counts_the_upper_bones_turn_as_a_limb_folds(walker):
    """The hand drawn along its own shoulder-to-hand line until the elbow is folded to within
    0.3 rad of its shortest reach, then for one frame to within 0.02 rad, and back: no
    swivel, only the distance changes. Near folded the upper arm turns about `l2 / (l1 - l2)`
    times as fast as the elbow (a fold and unfold in a frame, as at a coarse frame rate), so
    the bend's change (from positions, in numpy) falls short of what the target demands;
    the demand counts the upper arm's turn in the plane, and the motion is within its
    bound."""
    sk, m, before = walker
    arm = guess_limbs(sk).right_arm
    u, k, e = (sk.index(b) for b in arm)
    p = before.positions
    l1 = np.linalg.norm(p[0, k] - p[0, u])
    l2 = np.linalg.norm(p[0, e] - p[0, k])
    assert l1 > l2  # the walker's forearm is the shorter link
    frames = np.arange(60, 101)
    d = p[frames, e] - p[frames, u]
    length = np.linalg.norm(d, axis=-1)
    # the elbow's unfolding from folded, delta (0 folded, pi straight): L^2 = l1^2 + l2^2 -
    # 2 l1 l2 cos(delta)
    own = np.arccos(np.clip((l1 * l1 + l2 * l2 - length**2) / (2 * l1 * l2), -1.0, 1.0))
    x = np.clip(np.where(frames <= 85, (frames - 60) / 25, (100 - frames) / 13), 0, 1)
    w = x**3 * (10 - 15 * x + 6 * x * x)
    delta = np.where(frames == 86, 0.02, (1 - w) * own + w * 0.3)
    reach = np.sqrt(l1 * l1 + l2 * l2 - 2 * l1 * l2 * np.cos(delta))
    targets = p[frames, u] + d / length[:, None] * reach[:, None]
    solve = jax.jit(jax.vmap(lambda q, t: solve_limb(sk, q, arm, t)))
    new, ok = solve(m.pose[60:101], jnp.asarray(targets))
    assert np.all(np.asarray(ok))
    rot = np.array(m.pose.rotations, np.float64)
    rot[frames] = np.asarray(new.rotations)
    after = np_transforms(sk, Pose(m.pose.root_position, rot, m.pose.translations))
    np.testing.assert_allclose(after.positions[frames, e], targets, atol=1e-6 * l1)
    fig = limb_figures(sk, before, after, (55, 106), [arm]).limbs[0]
    assert fig.speed <= fig.speed_bound, fig

    def bend(world):
        a = world.positions[55:106, k] - world.positions[55:106, u]
        b = world.positions[55:106, e] - world.positions[55:106, k]
        return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))

    bend_only = np.abs(np.diff(bend(after) - bend(before))).max()
    assert fig.speed > 2.0 * fig.speed_input + bend_only + 0.2, (fig, bend_only)


# -- reaches ----------------------------------------------------------------------------------


def _clip(name: str):
    return load_bvh(shared_file("bvh", name))


def _middle(sk, m):
    """The 2.4 s about the clip's middle frame, and that frame: the reach's window (its
    half-second ease either side) with a margin, the same motion there; an edit does part of
    its work on every frame of its clip (the whole dance is four times as many)."""
    half = round(1.2 * m.fps)
    mid = m.num_frames // 2
    start = max(0, mid - half)
    return sk, m[start : mid + half], mid - start


def _held(motion: Motion, frame: int) -> Motion:
    """`motion` held still at `frame`, as many frames long (so edits of both share programs)."""
    n = motion.num_frames
    p = motion.pose

    def rep(x):
        return None if x is None else np.repeat(np.asarray(x)[frame : frame + 1], n, 0)

    return Motion(Pose(rep(p.root_position), rep(p.rotations), rep(p.translations)), motion.fps)


def _targets(sk, m, frame, sizes=SIZES):
    """The right hand's reach targets at `frame`: each way, each size times the height,
    brought within 95 % of the arm's length from the shoulder."""
    up = estimate_up(sk, m)
    pos = np_transforms(sk, m.pose[frame]).positions
    limbs = guess_limbs(sk)
    shoulder, elbow, hand = (sk.index(b) for b in limbs.right_arm)
    lift = np.eye(3)[up.axis]
    side = pos[shoulder] - pos[sk.index(limbs.left_arm[0])]
    side = (side - (side @ lift) * lift) / np.linalg.norm(side - (side @ lift) * lift)
    ahead = np.cross(side, lift)
    foot = sk.index(limbs.right_leg[2])
    toe = pos[sk.children(foot)[0]] - pos[foot]
    ahead = ahead if ahead @ toe > 0 else -ahead
    ways = {"front": ahead, "side": side, "above": lift, "across": (ahead - side) / np.sqrt(2)}
    arm = np.linalg.norm(pos[hand] - pos[elbow]) + np.linalg.norm(pos[elbow] - pos[shoulder])
    out = {}
    for way in WAYS:
        for size in sizes:
            t = pos[hand] + size * up.height * ways[way]
            away = t - pos[shoulder]
            if np.linalg.norm(away) > 0.95 * arm:
                t = pos[shoulder] + 0.95 * arm * away / np.linalg.norm(away)
            out[(way, size)] = t
    return out


def _solver(sk, m):
    """`edit`'s default solver, given the clip's own hinges."""
    lm = guess_limbs(sk)
    world = np_transforms(sk, m.pose)
    hinges = jnp.asarray(clip_hinges(sk, world.rotations, world.positions, lm))
    limbs = LimbMap(lm.pelvis, lm.spine, lm.left_leg, lm.right_leg, lm.left_arm, lm.right_arm)
    return WholeBody(limbs, hinges=hinges)


def _reaches(sk, m, solver, frame):
    before = np_transforms(sk, m.pose)
    height = estimate_up(sk, m).height
    pins = detect_contacts(sk, m)
    hand = guess_limbs(sk).right_arm[-1]
    out = {}
    for case, target in _targets(sk, m, frame).items():
        r = edit(sk, m, [Reach(hand, frame, tuple(target)), *pins], solver=solver)
        after = np_transforms(sk, r.motion.pose)
        figs = [limb_figures(sk, before, after, w, floor=1e-2 * height) for w in r.report.windows]
        out[case] = (r, figs)
    return out


# the shared clips (a walk, a dance with a folded rest pose); the built-in walker's arm is
# tested above on constructed motions, and its reaches are the editing tests'
@pytest.fixture(scope="module", params=["cmu_cgspeed_walk_crlf.bvh", "rokoko_jesse_dance.bvh"])
def reaches(request):
    """Every reach on the moving clip and on its middle frame held still (one solver, one
    clip length: one set of compiled programs per clip)."""
    sk, m, frame = _middle(*_clip(request.param))
    solver = _solver(sk, m)
    still = _held(m, frame)
    return sk, _reaches(sk, m, solver, frame), _reaches(sk, still, _solver(sk, still), frame)


def _arm(sk, figs):
    name = sk.names[sk.index(guess_limbs(sk).right_arm[1])]
    return [f for fig in figs for f in fig.limbs if f.limb[1] == name]


def test_reaches_hold_and_turn_the_arm_no_faster_than_the_target_asks(reaches):
    sk, moving, still = reaches
    for kind, cases in (("moving", moving), ("still", still)):
        for case, (r, figs) in cases.items():
            assert r.report.converged, (kind, case, r.report.summary())
            for arm in _arm(sk, figs):
                bound = 2.0 * arm.speed_input + arm.demand
                assert arm.speed <= bound + 1e-6, (kind, case, arm)
            assert r.report.limb_excess == pytest.approx(max(f.excess for f in figs))


def test_reaches_bend_no_limb_through_straight(reaches):
    sk, moving, still = reaches
    for kind, cases in (("moving", moving), ("still", still)):
        for case, (r, figs) in cases.items():
            assert sum(f.flips for f in figs) == 0, (kind, case, [f.limbs for f in figs])
            assert r.report.limb_flips == 0 and "bent through straight" in r.report.summary()


def test_a_reach_from_a_still_pose_moves_the_elbow_in_one_bump(reaches):
    sk, _, still = reaches
    for case, (r, figs) in still.items():
        (arm,) = _arm(sk, figs)
        assert arm.phases == 1, (case, arm)
        assert r.report.limb_phases == 1, (case, r.report.summary())


def test_the_default_edit_bends_no_elbow_through_straight_on_the_dance():
    """The default solver bends the limbs about the clip's own hinges: the rest pose's guess
    is wrong on Rokoko's folded rest, and a coarse level that carries the elbow past straight
    bends back the way the input bends."""
    sk, m, frame = _middle(*_clip("rokoko_jesse_dance.bvh"))  # the programs of `reaches`
    hand = guess_limbs(sk).right_arm[-1]
    target = _targets(sk, m, frame, (0.2,))[("across", 0.2)]
    r = edit(sk, m, [Reach(hand, frame, tuple(target)), *detect_contacts(sk, m)])
    assert r.report.limb_flips == 0, r.report.summary()


# -- the leg solve ----------------------------------------------------------------------------


def _straight_at_heel_strike(sk, m, lift: float):
    """The walk with each knee straightened (to 0.7 degrees, leaning any way) around the
    frames where it is straightest, and the root raised there by `lift`: the planted foot is
    then out of a straight leg's reach, so the leg solve lowers the root onto a straight knee."""
    rng = np.random.default_rng(0)
    world = np_transforms(sk, m.pose)
    rot = np.array(m.pose.rotations, np.float64)
    root = np.array(m.pose.root_position, np.float64)
    n = m.num_frames
    t = np.arange(n)
    raised = np.zeros(n)
    for leg in (guess_limbs(sk).left_leg, guess_limbs(sk).right_leg):
        u, k, e = (sk.index(b) for b in leg)
        a = world.positions[:, k] - world.positions[:, u]
        b = world.positions[:, e] - world.positions[:, k]
        bend = np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))
        for s in range(3, n - 3):
            if bend[s] != bend[s - 3 : s + 4].min() or bend[s] > np.radians(15):
                continue
            w = np.exp(-0.5 * ((t - s) / 4.0) ** 2)
            raised = np.maximum(raised, w)
            for f in np.flatnonzero(w > 1e-3):
                au = a[f] / np.linalg.norm(a[f])
                lean = rng.normal(size=3)
                lean -= (lean @ au) * au
                goal = au + np.radians(0.7) * lean / np.linalg.norm(lean)
                c = np.cross(b[f], goal)
                arc = np.r_[np.linalg.norm(b[f]) * np.linalg.norm(goal) + b[f] @ goal, c]
                arc /= np.linalg.norm(arc)
                part = np.asarray(quat.slerp(IDENT, jnp.asarray(arc), w[f]))  # world
                r_u = jnp.asarray(world.rotations[f, u])
                local = quat.multiply(quat.conjugate(r_u), quat.multiply(jnp.asarray(part), r_u))
                rot[f, k] = np.asarray(quat.multiply(local, jnp.asarray(rot[f, k])))
    up = estimate_up(sk, m)
    root[:, up.axis] += lift * up.height * raised
    return Motion(Pose(root, rot, m.pose.translations), m.fps)


def test_the_leg_solve_bends_a_knee_straight_at_heel_strike_the_way_it_bends():
    """The solve before this one took such a knee's side (or its plane) from the 0.7 degrees
    of lean: knees bent backwards for a frame or two (16 frames here), at up to 55 degrees a
    frame. Now none is bent through straight and the knees turn no faster than the input's
    twice plus what the plants ask."""
    sk, m = load_bvh(shared_file("bvh", "cmu_cgspeed_walk_crlf.bvh"))
    clip = _straight_at_heel_strike(sk, m, 0.01)
    r = cleanup_clip(sk, clip)
    assert r.converged and r.unreachable < 0.1 * clip.num_frames
    drop = np.asarray(clip.pose.root_position) - np.asarray(r.motion.pose.root_position)
    assert drop.max() > 0.005 * r.height  # the root was lowered onto the straight knees
    limbs = guess_limbs(sk)
    legs = [limbs.left_leg, limbs.right_leg]
    before, after = np_transforms(sk, clip.pose), np_transforms(sk, r.motion.pose)
    fig = limb_figures(sk, before, after, np.arange(2, clip.num_frames), legs)  # frame 0: T-pose
    assert fig.flips == 0, fig.limbs
    assert fig.excess <= 1.0, fig.limbs
    assert r.legs is not None and r.legs.flips == 0
