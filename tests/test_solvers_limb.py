"""AnalyticLimb (paper eq. 4), WholeBody (the 13-DOF hybrid) and guess_limbs.

References: FK (numpy) of poses built so the target is reachable by construction (a hip rotation and
a rotation of the knee about its hinge), the law of cosines in numpy, the hinge geometry.
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxik import quat
from jaxik.examples import humanoid
from jaxik.pose import Pose
from jaxik.solvers import (
    RESULTS,
    AnalyticLimb,
    JacobianTranspose,
    LevenbergMarquardt,
    LimbMap,
    OrientationTarget,
    PositionTarget,
    Problem,
    WholeBody,
    guess_limbs,
    solve,
    solve_clip,
    solve_limb,
    two_bone,
)
from realclips import np_transforms as fk  # the numpy FK of the tests

LEG = ("LeftUpLeg", "LeftLeg", "LeftFoot")


def _np(x):
    return np.array(x, dtype=np.float64)


def _bent_pose(rng, sk, scale=0.3):
    v = rng.normal(size=(sk.num_bones, 3)) * scale
    return Pose(jnp.asarray(rng.normal(size=3)), quat.exp(jnp.asarray(v)))


@pytest.fixture(scope="module")
def skel(cmu_humanoid):
    return cmu_humanoid


@pytest.fixture(scope="module")
def limb_fn(skel):
    return jax.jit(
        lambda pose, target, swivel, hinge: solve_limb(skel, pose, LEG, target, swivel, hinge)
    )


def _hinge_of(sk, pose, limb):
    """The knee's bend-plane normal in the thigh's frame (what solve_limb keeps fixed)."""
    u, m, e = (sk.index(b) for b in limb)
    a = _np(sk.offsets[m])
    b = _np(quat.rotate(pose.rotations[m], sk.offsets[e]))
    h = np.cross(a, b)
    return h / np.linalg.norm(h)


def _reachable_target(rng, sk, pose, limb, hinge):
    """FK of the limb after a random hip rotation and a knee rotation about `hinge`."""
    u, m, _ = (sk.index(b) for b in limb)
    knee = quat.from_axis_angle(jnp.asarray(hinge), rng.uniform(-0.8, 0.8))
    hip = quat.exp(jnp.asarray(rng.normal(size=3) * 0.5))
    rot = pose.rotations.at[u].set(quat.multiply(pose.rotations[u], hip))
    rot = rot.at[m].set(quat.multiply(knee, pose.rotations[m]))
    moved = Pose(pose.root_position, rot)
    return fk(sk, moved).positions[sk.index(limb[2])]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_limb_is_exact_and_keeps_the_hinge_plane(skel, limb_fn, seed):
    sk = skel
    rng = np.random.default_rng(seed)
    pose = _bent_pose(rng, sk)
    u, m, e = (sk.index(b) for b in LEG)
    h = _hinge_of(sk, pose, LEG)
    target = _reachable_target(rng, sk, pose, LEG, h)
    new, ok = limb_fn(pose, target, 0.0, jnp.zeros(3))
    assert bool(ok)
    t = fk(sk, new)
    assert np.linalg.norm(_np(t.positions[e] - target)) < 1e-10 * sk.height()
    # only the two limb bones moved
    changed = np.abs(_np(new.rotations - pose.rotations)).max(-1) > 0
    assert set(np.flatnonzero(changed)) <= {u, m}
    # the knee only turned about its hinge (fixed in the thigh's frame)
    d = quat.multiply(new.rotations[m], quat.conjugate(pose.rotations[m]))
    axis = _np(d[1:])
    assert np.linalg.norm(np.cross(axis, h)) < 1e-10
    # so the knee stays in the hinge plane: the shin is perpendicular to the world hinge axis
    hw = _np(quat.rotate(t.rotations[u], jnp.asarray(h)))
    assert abs(hw @ _np(t.positions[e] - t.positions[m])) < 1e-10
    assert abs(hw @ _np(t.positions[m] - t.positions[u])) < 1e-10
    # law of cosines (zero offsets from the hinge axis): interior knee angle
    l1, l2 = np.linalg.norm(_np(sk.offsets[m])), np.linalg.norm(_np(sk.offsets[e]))
    big_l = np.linalg.norm(_np(target - t.positions[u]))
    th = _np(t.positions[u] - t.positions[m])
    sh = _np(t.positions[e] - t.positions[m])
    phi = np.arccos(th @ sh / np.linalg.norm(th) / np.linalg.norm(sh))
    np.testing.assert_allclose(np.cos(phi), (l1**2 + l2**2 - big_l**2) / (2 * l1 * l2), atol=1e-10)


def test_straight_limb_bends_about_the_given_hinge(skel, limb_fn):
    """A straight leg has no bend plane: the given hinge (projected across the thigh) is used."""
    sk = skel
    rng = np.random.default_rng(5)
    pose = Pose(jnp.zeros(3), quat.identity((sk.num_bones,)))
    u, m, e = (sk.index(b) for b in LEG)
    a = _np(sk.offsets[m])
    perp = np.cross(a, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    tilted = np.cos(0.5) * perp + np.sin(0.5) * a / np.linalg.norm(a)
    for _ in range(3):
        target = _reachable_target(rng, sk, pose, LEG, perp)
        new, ok = limb_fn(pose, target, 0.0, jnp.asarray(tilted))
        assert bool(ok)
        d = quat.multiply(new.rotations[m], quat.conjugate(pose.rotations[m]))
        assert np.linalg.norm(np.cross(_np(d[1:]), perp)) < 1e-9
        assert np.linalg.norm(_np(fk(sk, new).positions[e] - target)) < 1e-10 * sk.height()


def test_paper_eq4_offsets_formula():
    """Eq. 4 with r < l (signed axial parts) gives the end distance of a hinged two-link."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        h = rng.normal(size=3)
        h /= np.linalg.norm(h)
        a, b = rng.normal(size=3), rng.normal(size=3)
        target_beta = rng.uniform(-2.5, 2.5)
        ident = jnp.asarray([1.0, 0.0, 0.0, 0.0])
        # the reachable distance for this hinge angle, by rotating b about h
        b_rot = _np(quat.rotate(quat.from_axis_angle(jnp.asarray(h), target_beta), jnp.asarray(b)))
        goal = a + b_rot
        qu, ql, ok = two_bone(
            ident, jnp.zeros(3), ident, ident, jnp.asarray(a), jnp.asarray(b),
            jnp.asarray(goal), jnp.asarray(0.0), jnp.asarray(h),
        )  # fmt: skip
        end = _np(quat.rotate(qu, jnp.asarray(a) + quat.rotate(ql, jnp.asarray(b))))
        assert bool(ok)
        np.testing.assert_allclose(end, goal, atol=1e-10)
        # paper eq. 4: cos(phi) = (l1^2 + l2^2 + 2 a_h b_h - L^2) / (2 r1 r2), phi = pi - beta
        l1, l2 = np.linalg.norm(a), np.linalg.norm(b)
        ah, bh = a @ h, b @ h
        r1, r2 = np.sqrt(l1**2 - ah**2), np.sqrt(l2**2 - bh**2)
        big_l = np.linalg.norm(goal)
        cos_phi = (l1**2 + l2**2 + 2 * ah * bh - big_l**2) / (2 * r1 * r2)
        bb = _np(quat.rotate(ql, jnp.asarray(b)))
        ap, bp = a - ah * h, bb - (bb @ h) * h
        interior = np.arccos(-(ap @ bp) / (np.linalg.norm(ap) * np.linalg.norm(bp)))
        np.testing.assert_allclose(np.cos(interior), cos_phi, atol=1e-9)


def test_limb_unreachable_clamps_to_full_extension(skel, limb_fn):
    sk = skel
    rng = np.random.default_rng(7)
    pose = _bent_pose(rng, sk)
    u, m, e = (sk.index(b) for b in LEG)
    hip = fk(sk, pose).positions[u]
    l1, l2 = np.linalg.norm(_np(sk.offsets[m])), np.linalg.norm(_np(sk.offsets[e]))
    direction = jnp.asarray([0.3, -1.0, 0.2]) / np.linalg.norm([0.3, -1.0, 0.2])
    target = hip + 3.0 * (l1 + l2) * direction
    new, ok = limb_fn(pose, target, 0.0, jnp.zeros(3))
    assert not bool(ok)
    t = fk(sk, new)
    w = _np(t.positions[e] - t.positions[u])
    assert np.all(np.isfinite(_np(new.rotations)))
    np.testing.assert_allclose(np.linalg.norm(w), l1 + l2, rtol=1e-9)  # straight
    np.testing.assert_allclose(w / np.linalg.norm(w), _np(direction), atol=1e-9)  # aimed
    # too close: folded, aimed, still finite
    new, ok = limb_fn(pose, hip + 1e-3 * direction, 0.0, jnp.zeros(3))
    assert not bool(ok) and np.all(np.isfinite(_np(new.rotations)))


def test_swivel_turns_the_knee_about_the_hip_target_axis(skel, limb_fn):
    sk = skel
    rng = np.random.default_rng(9)
    pose = _bent_pose(rng, sk)
    u, m, e = (sk.index(b) for b in LEG)
    target = _reachable_target(rng, sk, pose, LEG, _hinge_of(sk, pose, LEG))
    base, _ = limb_fn(pose, target, 0.0, jnp.zeros(3))
    t0 = fk(sk, base)
    axis = _np(target - t0.positions[u])
    axis /= np.linalg.norm(axis)
    k0 = _np(t0.positions[m] - t0.positions[u])
    for psi in (0.4, -1.3, 2.5):
        new, _ = limb_fn(pose, target, psi, jnp.zeros(3))
        t = fk(sk, new)
        assert np.linalg.norm(_np(t.positions[e] - target)) < 1e-10 * sk.height()
        k = _np(t.positions[m] - t.positions[u])
        # the knee moved on the swivel circle by exactly psi about the hip-target axis
        p0, p1 = k0 - (k0 @ axis) * axis, k - (k @ axis) * axis
        ang = np.arctan2(axis @ np.cross(p0, p1), p0 @ p1)
        np.testing.assert_allclose(ang, psi, atol=1e-9)


def test_analytic_limb_solver(skel):
    sk = skel
    rng = np.random.default_rng(11)
    pose = _bent_pose(rng, sk)
    target = _reachable_target(rng, sk, pose, LEG, _hinge_of(sk, pose, LEG))
    goal_rot = quat.exp(jnp.asarray([0.1, 0.2, -0.3]))
    problem = Problem(
        sk, [PositionTarget("LeftFoot", target), OrientationTarget("LeftFoot", goal_rot)]
    )
    sol = solve(problem, pose, AnalyticLimb(LEG))
    assert sol.result == RESULTS.successful and int(sol.steps) == 1
    t = fk(sk, sol.pose)
    assert np.linalg.norm(_np(t.positions[sk.index("LeftFoot")] - target)) < 1e-10
    assert float(quat.angle_between(t.rotations[sk.index("LeftFoot")], goal_rot)) < 1e-9
    far = Problem(
        sk, [PositionTarget("LeftFoot", target + 100.0), OrientationTarget("LeftFoot", goal_rot)]
    )
    assert solve(far, pose, AnalyticLimb(LEG)).result == RESULTS.unreachable
    with pytest.raises(ValueError, match="one limb"):
        solve(Problem(sk, [PositionTarget("Head", target)]), pose, AnalyticLimb(LEG))
    with pytest.raises(ValueError, match="parent-child"):
        solve(problem, pose, AnalyticLimb(("LeftUpLeg", "LeftFoot", "LeftToeBase")))


# ----------------------------------------------------------------------------------------------
# guess_limbs


@pytest.mark.parametrize("scheme,prefix", [("cmu", ""), ("mixamo", "mixamorig:"), ("lafan", "")])
def test_guess_limbs_naming_schemes(scheme, prefix):
    sk = humanoid(scheme, prefix)
    lm = guess_limbs(sk)
    assert lm.left_leg == tuple(prefix + n for n in LEG)
    assert lm.right_arm == tuple(prefix + n for n in ("RightArm", "RightForeArm", "RightHand"))
    assert lm.pelvis == prefix + "Hips"
    assert lm.spine[-1] in (prefix + "Spine1", prefix + "Spine2")
    hinges = dict(lm.hinges)
    # knees bend backwards: the hinge is the lateral (+X) axis here; elbows about the vertical
    assert hinges["left_leg"][0] > 0.9 and hinges["right_leg"][0] > 0.9
    assert abs(hinges["left_arm"][1]) > 0.99


def test_guess_limbs_other_conventions():
    from jaxik.skeleton import Skeleton

    names = ["pelvis", "spine", "chest", "upper_arm.L", "forearm.L", "hand.L",
             "upper_arm.R", "forearm.R", "hand.R", "thigh.L", "shin.L", "foot.L",
             "thigh.R", "shin.R", "foot.R"]  # fmt: skip
    parents = [-1, 0, 1, 2, 3, 4, 2, 6, 7, 0, 9, 10, 0, 12, 13]
    off = np.ones((15, 3))
    lm = guess_limbs(Skeleton(names, parents, off))
    assert lm.left_leg == ("thigh.L", "shin.L", "foot.L")
    assert lm.left_arm == ("upper_arm.L", "forearm.L", "hand.L")
    assert lm.spine == ("spine", "chest")
    with pytest.raises(ValueError, match="no limbs"):
        guess_limbs(Skeleton(["a", "b"], [-1, 0], np.ones((2, 3))))


def _rig(names: list[str], parents: list[int]):
    from jaxik.skeleton import Skeleton

    return Skeleton(names, parents, np.ones((len(names), 3)))


def test_guess_limbs_reads_the_words_around_a_prefix_and_numbers():
    """3ds Max Biped names (`Bip01 L Calf`) and glTF samples' (`b_LeftFoot01_017`, the Fox's):
    the side and the bone's kind are words of the name, around a prefix and numbers."""
    biped = _rig(
        ["Bip01 Pelvis", "Bip01 Spine", "Bip01 Spine1", "Bip01 L Clavicle", "Bip01 L UpperArm",
         "Bip01 L Forearm", "Bip01 L Hand", "Bip01 R Clavicle", "Bip01 R UpperArm",
         "Bip01 R Forearm", "Bip01 R Hand", "Bip01 L Thigh", "Bip01 L Calf", "Bip01 L Foot",
         "Bip01 L Toe0", "Bip01 R Thigh", "Bip01 R Calf", "Bip01 R Foot", "Bip01 R Toe0"],
        [-1, 0, 1, 2, 3, 4, 5, 2, 7, 8, 9, 0, 11, 12, 13, 0, 15, 16, 17],
    )  # fmt: skip
    lm = guess_limbs(biped)
    assert lm.left_leg == ("Bip01 L Thigh", "Bip01 L Calf", "Bip01 L Foot")
    assert lm.right_leg == ("Bip01 R Thigh", "Bip01 R Calf", "Bip01 R Foot")
    assert lm.left_arm == ("Bip01 L UpperArm", "Bip01 L Forearm", "Bip01 L Hand")
    assert lm.spine == ("Bip01 Spine", "Bip01 Spine1", "Bip01 L Clavicle")[:2]
    fox = _rig(
        ["_rootJoint", "b_Root_00", "b_Hip_01", "b_LeftLeg01_015", "b_LeftLeg02_016",
         "b_LeftFoot01_017", "b_LeftFoot02_018", "b_RightLeg01_019", "b_RightLeg02_020",
         "b_RightFoot01_021", "b_RightFoot02_022"],
        [-1, 0, 1, 2, 3, 4, 5, 2, 7, 8, 9],
    )  # fmt: skip
    lm = guess_limbs(fox)
    assert lm.left_leg == ("b_LeftLeg01_015", "b_LeftLeg02_016", "b_LeftFoot01_017")
    assert lm.right_leg == ("b_RightLeg01_019", "b_RightLeg02_020", "b_RightFoot01_021")
    assert lm.left_arm is None and lm.right_arm is None


def test_guess_limbs_refuses_a_limb_in_pieces_and_takes_the_next_whole_one():
    """Rigify's deform bones cut a leg into pieces (`DEF-shin.L` -> `DEF-shin.L.001` ->
    `DEF-foot.L`): no three joints describe it, so a rig of those alone has no legs, and a
    full rig's whole `ORG-` leg is taken instead, whichever comes first. HumanIK's and an
    underscored Mixamo prefix are read as prefixes."""
    leg = ["thigh.L", "thigh.L.001", "shin.L", "shin.L.001", "foot.L"]
    cut = _rig(["root", *(f"DEF-{b}" for b in leg)], [-1, 0, 1, 2, 3, 4])
    with pytest.raises(ValueError, match="no limbs"):
        guess_limbs(cut)
    org = ["ORG-thigh.L", "ORG-shin.L", "ORG-foot.L"]
    full = _rig([*cut.names, *org], [-1, 0, 1, 2, 3, 4, 0, 6, 7])
    assert guess_limbs(full).left_leg == tuple(org)
    for prefix in ("Character1_", "mixamorig_"):
        names = [prefix + n for n in ("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot")]
        assert guess_limbs(_rig(names, [-1, 0, 1, 2])).left_leg == tuple(names[1:])


def test_guess_limbs_takes_a_chain_named_only_by_limb_and_side():
    """CesiumMan's legs and arms are `leg_joint_L_1 -> _2 -> _3 -> _5`: no foot or knee in the
    names, so the limb is the first three bones of that side's chain. A chain whose bones are
    not parent and child is no limb."""
    names = ["Skeleton_torso_joint_1", "Skeleton_torso_joint_2", "torso_joint_3",
             "Skeleton_arm_joint_L__4_", "Skeleton_arm_joint_L__3_", "Skeleton_arm_joint_L__2_",
             "leg_joint_L_1", "leg_joint_L_2", "leg_joint_L_3", "leg_joint_L_5",
             "leg_joint_R_1", "leg_joint_R_2", "leg_joint_R_3", "leg_joint_R_5"]  # fmt: skip
    parents = [-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 0, 10, 11, 12]
    lm = guess_limbs(_rig(names, parents))
    assert lm.left_leg == ("leg_joint_L_1", "leg_joint_L_2", "leg_joint_L_3")
    assert lm.right_leg == ("leg_joint_R_1", "leg_joint_R_2", "leg_joint_R_3")
    assert lm.left_arm == tuple(names[3:6]) and lm.right_arm is None
    siblings = [-1, 0, 1, 2, 3, 4, 0, 0, 0, 8, 0, 10, 11, 12]  # the left leg's bones side by side
    lm = guess_limbs(_rig(names, siblings))
    assert lm.left_leg is None and lm.right_leg == (
        "leg_joint_R_1",
        "leg_joint_R_2",
        "leg_joint_R_3",
    )


@pytest.mark.parametrize("name", ["CesiumMan.glb", "Fox.glb"])
def test_the_gltf_samples_have_legs_whose_feet_are_their_lowest_bones(name):
    """On the shared glTF characters the guessed legs go down from the hips: the end lower than
    the knee, the knee lower than the hip, the toes (the feet's children) lowest of all."""
    from conftest import shared_file
    from jaxik.io import load_gltf

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sk = load_gltf(shared_file("gltf", name)).skeleton
    lm = guess_limbs(sk)
    _, pos = sk.rest_world()
    pos = np.asarray(pos)
    up = 1  # glTF is +Y up
    for leg in (lm.left_leg, lm.right_leg):
        hip, knee, foot = (sk.index(b) for b in leg)
        assert pos[hip, up] > pos[knee, up] > pos[foot, up]
        for toe in sk.children(foot):
            assert pos[toe, up] <= pos[foot, up] + 1e-6
    left, right = (pos[sk.index(leg[2])] for leg in (lm.left_leg, lm.right_leg))
    assert np.linalg.norm(left - right) > 0.05 * np.ptp(pos[:, up])  # two legs, apart


# ----------------------------------------------------------------------------------------------
# WholeBody


def _whole_body_problem(sk, rng, locked=()):
    """Targets from a goal pose that differs from pose0 only in WholeBody's parameters (pelvis
    translation and rotation, one rotation shared by the spine bones) and in the limbs, so
    every target is reachable by construction."""
    pose0 = _bent_pose(rng, sk, 0.25)
    lm = guess_limbs(sk)
    rot = pose0.rotations
    pelvis = sk.index(lm.pelvis)
    rot = rot.at[pelvis].set(
        quat.multiply(rot[pelvis], quat.exp(jnp.asarray(rng.normal(size=3)) * 0.2))
    )
    spine = [sk.index(b) for b in lm.spine if b not in locked]
    share = quat.exp(jnp.asarray(rng.normal(size=3)) * 0.3 / len(spine))
    for b in spine:
        rot = rot.at[b].set(quat.multiply(rot[b], share))
    for limb in lm.limbs().values():
        for b in limb[:2]:
            i = sk.index(b)
            rot = rot.at[i].set(
                quat.multiply(rot[i], quat.exp(jnp.asarray(rng.normal(size=3)) * 0.2))
            )
    goal = Pose(pose0.root_position + jnp.asarray(rng.normal(size=3) * 0.5), rot)
    gp = fk(sk, goal).positions
    pre = sk.names[0].split(":")[0] + ":" if ":" in sk.names[0] else ""
    bones = [pre + b for b in ("LeftFoot", "RightFoot", "LeftHand", "RightHand", "Head")]
    targets = [PositionTarget(b, gp[sk.index(b)]) for b in bones]
    return Problem(sk, targets, locked=locked), pose0


@pytest.fixture(scope="module")
def wb_case(skel):
    return _whole_body_problem(skel, np.random.default_rng(21))


def test_whole_body_reaches_targets(skel, wb_case):
    """The paper's variant: the transpose step on the 13 parameters (LM is the default, tested
    on the Mixamo-named skeleton and on CMU data)."""
    inner = JacobianTranspose(atol=1e-7)
    """Frame 0 reachable; frame 1 the same with the left foot's target 1000 units away."""
    problem, pose0 = wb_case
    far = problem.targets[0].position + jnp.asarray([1000.0, 0.0, 0.0])
    both = eqx.tree_at(
        lambda p: tuple(t.position for t in p.targets),
        problem,
        tuple(
            jnp.stack([t.position, far if k == 0 else t.position])
            for k, t in enumerate(problem.targets)
        ),
    )
    start = jax.tree.map(lambda a: jnp.stack([a, a]), pose0)
    # the reachable frame converges in about 550 steps; the unreachable one runs all of them
    sols = solve_clip(both, start, WholeBody(guess_limbs(skel), inner), max_steps=1000)
    sol = jax.tree.map(lambda a: a[0], sols)
    assert sol.result == RESULTS.successful, RESULTS[sol.result]
    errs = _np(sol.target_errors)
    assert errs.max() < 1e-5 * skel.height()
    # independent FK check; the hands and feet are exact (closed form), the head is solved
    p = fk(skel, sol.pose).positions
    for k, t in enumerate(problem.targets):
        np.testing.assert_allclose(
            np.linalg.norm(_np(p[skel.index(t.bone)] - t.position)), errs[k], atol=1e-9
        )
    # only pelvis, spine and limb bones moved
    lm = guess_limbs(skel)
    allowed = {skel.index(b) for limb in lm.limbs().values() for b in limb[:2]}
    allowed |= {skel.index(lm.pelvis)} | {skel.index(b) for b in lm.spine}
    moved = np.flatnonzero(np.abs(_np(sol.pose.rotations - pose0.rotations)).max(-1) > 0)
    assert set(moved) <= allowed
    # the unreachable frame: finite, reported, the leg stretched towards its target
    bad = jax.tree.map(lambda a: a[1], sols)
    assert bad.result != RESULTS.successful
    assert np.all(np.isfinite(_np(bad.pose.rotations)))
    q = fk(skel, bad.pose).positions
    u, m, e = (skel.index(b) for b in LEG)
    leg = np.linalg.norm(_np(q[e] - q[u]))
    full = np.linalg.norm(_np(skel.offsets[m])) + np.linalg.norm(_np(skel.offsets[e]))
    np.testing.assert_allclose(leg, full, rtol=1e-6)


def test_whole_body_on_mixamo_names_and_locks():
    sk = humanoid("mixamo", "mixamorig:")
    problem, pose0 = _whole_body_problem(sk, np.random.default_rng(4), locked=["mixamorig:Spine1"])
    sol = solve(problem, pose0, WholeBody(solver=LevenbergMarquardt()), max_steps=200)
    assert sol.result == RESULTS.successful, RESULTS[sol.result]
    assert _np(sol.target_errors).max() < 1e-5 * sk.height()
    b = sk.index("mixamorig:Spine1")
    assert np.array_equal(_np(sol.pose.rotations[b]), _np(pose0.rotations[b]))


def test_whole_body_parameter_count(skel, wb_case):
    problem, pose0 = wb_case
    assert WholeBody(guess_limbs(skel)).parameterise(problem, pose0).n == 13
    custom = LimbMap("Hips", ("Spine",), left_leg=LEG)
    one = Problem(skel, [problem.targets[0]], free_root=False)
    assert WholeBody(custom).parameterise(one, pose0).n == 3 + 3 + 1
    with pytest.raises(ValueError, match="upper, lower, end"):
        LimbMap("Hips", left_leg=("a", "b"))


def test_whole_body_switched_off_limb_target_keeps_the_limb(skel, wb_case):
    """A limb whose end target has weight 0 (a frame without that constraint) keeps its
    rotations, whatever its target position says, and so does an end bone whose orientation
    target is off; the limbs with active targets are still placed exactly."""
    problem, pose0 = wb_case
    nowhere = jnp.asarray([1e3, -1e3, 1e3])  # a meaningless position under weight 0
    targets = list(problem.targets)
    targets[0] = PositionTarget(targets[0].bone, nowhere, weight=0.0)  # LeftFoot off
    rf = skel.index("RightFoot")
    targets.append(OrientationTarget(rf, jnp.asarray([0.0, 1.0, 0.0, 0.0]), weight=0.0))
    off = Problem(skel, targets, locked=problem.locked)
    sol = solve(off, pose0, WholeBody(solver=LevenbergMarquardt()), max_steps=200)
    lm = guess_limbs(skel)
    for b in lm.left_leg:  # the switched-off limb: exactly its initial rotations
        i = skel.index(b)
        assert np.array_equal(_np(sol.pose.rotations[i]), _np(pose0.rotations[i])), b
    # the others reach their targets (the right foot too: only its orientation is off)
    p = _np(fk(skel, sol.pose).positions)
    for t in targets[1:-1]:
        assert np.linalg.norm(p[skel.index(t.bone)] - _np(t.position)) < 1e-5 * skel.height()
    assert np.array_equal(_np(sol.pose.rotations[rf]), _np(pose0.rotations[rf]))
