"""IK on real data (CMU 01_01), clips, and frames sharded across two host devices.

Reachable targets come from FK of the clip 30 frames later; references are FK (the tests' numpy
one) of the solved poses, the optimistix Levenberg-Marquardt solver, and a Python loop of `solve`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from conftest import SOLVERS, max_steps, shared_file
from jaxik import quat
from jaxik.solvers import (
    RESULTS,
    LevenbergMarquardt,
    Optimistix,
    OrientationTarget,
    PositionTarget,
    Problem,
    WholeBody,
    guess_limbs,
    solve,
    solve_clip,
)
from realclips import np_transforms as fk  # the numpy FK of the tests

BONES = ("LeftHand", "RightHand", "LeftFoot", "RightFoot", "Head")
FRAMES = np.arange(200, 2400, 275)  # 8 frames spread over the take


@pytest.fixture(scope="module")
def cmu():
    from jaxik.io import load_bvh

    sk, motion = load_bvh(shared_file("bvh", "cmu_01_01.bvh"))
    start = motion.pose[FRAMES]
    later = fk(sk, motion.pose[FRAMES + 30])
    return sk, motion, start, later


@pytest.fixture(scope="module")
def cmu_problem(cmu):
    sk, _, _, later = cmu
    targets = [PositionTarget(b, later.positions[:, sk.index(b)]) for b in BONES]
    return Problem(sk, targets)


@pytest.fixture(scope="module")
def reference(cmu, cmu_problem):
    _, _, start, _ = cmu
    ref = Optimistix(optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12))
    return solve_clip(cmu_problem, start, ref, max_steps=200)


CMU_SOLVERS = [n for n in SOLVERS if n != "optx"]  # the reference is the fixture


@pytest.mark.slow
@pytest.mark.parametrize("name", CMU_SOLVERS)
def test_cmu_every_solver_reaches_targets(cmu, cmu_problem, reference, name):
    sk, _, start, later = cmu
    sol = solve_clip(cmu_problem, start, SOLVERS[name], max_steps=max_steps(name, 100))
    assert np.all(np.asarray(sol.result == RESULTS.successful)), RESULTS[sol.result]
    pos = np.asarray(fk(sk, sol.pose).positions)
    for b in BONES:
        i = sk.index(b)
        err = np.linalg.norm(pos[:, i] - np.asarray(later.positions[:, i]), axis=-1)
        assert err.max() < 1e-5 * sk.height(), (b, err.max())
    # the optimistix reference reaches the same (zero) residual
    assert np.all(np.asarray(reference.result == RESULTS.successful))
    # (to within the solver's tolerance: 1e-6 per target for the transpose method)
    np.testing.assert_allclose(sol.residual, reference.residual, atol=3e-6)


@pytest.mark.slow
def test_cmu_whole_body(cmu, cmu_problem):
    sk, _, start, later = cmu
    sol = solve_clip(cmu_problem, start, WholeBody(guess_limbs(sk)), max_steps=100)
    assert np.all(np.asarray(sol.result == RESULTS.successful)), RESULTS[sol.result]
    assert np.asarray(sol.target_errors).max() < 1e-5 * sk.height()
    # the same 13 parameters as the paper, and only pelvis, spine and limbs move
    moved = np.abs(np.asarray(sol.pose.rotations - start.rotations)).max(axis=(0, 2)) > 0
    lm = guess_limbs(sk)
    allowed = {sk.index(b) for limb in lm.limbs().values() for b in limb[:2]}
    allowed |= {sk.index(lm.pelvis)} | {sk.index(b) for b in lm.spine}
    assert set(np.flatnonzero(moved)) <= allowed


@pytest.mark.slow
def test_cmu_orientations_and_end_sites(cmu):
    sk, motion, _, _ = cmu
    f0, f1 = 900, 960
    goal = fk(sk, motion.frame(f1))
    problem = Problem(
        sk,
        [
            OrientationTarget("Head", goal.rotations[sk.index("Head")]),
            OrientationTarget("LeftHand", goal.rotations[sk.index("LeftHand")]),
            PositionTarget("LeftToeBase_End", goal.positions[sk.index("LeftToeBase_End")]),
            PositionTarget("LFingers_End", goal.positions[sk.index("LFingers_End")]),
        ],
        locked=["LowerBack"],
    )
    pose0 = motion.frame(f0)
    sol = solve(problem, pose0, LevenbergMarquardt())
    assert sol.result == RESULTS.successful
    t = fk(sk, sol.pose)
    for b in ("Head", "LeftHand"):
        assert (
            float(quat.angle_between(t.rotations[sk.index(b)], goal.rotations[sk.index(b)])) < 1e-6
        )
    for b in ("LeftToeBase_End", "LFingers_End"):
        assert np.linalg.norm(
            np.asarray(t.positions[sk.index(b)] - goal.positions[sk.index(b)])
        ) < (1e-5 * sk.height())
    i = sk.index("LowerBack")
    assert np.array_equal(np.asarray(sol.pose.rotations[i]), np.asarray(pose0.rotations[i]))


@pytest.mark.slow
def test_cmu_clip_with_weights_equals_loop(cmu):
    """Per-frame weights (0 = off) and a shared target: solve_clip == a loop of solve."""
    sk, _, start, later = cmu
    w = jnp.asarray([1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0])
    hand = PositionTarget("RightHand", later.positions[:, sk.index("RightHand")], w)
    foot = PositionTarget("LeftFoot", later.positions[0, sk.index("LeftFoot")])  # no frame axis
    problem = Problem(sk, [hand, foot], locked=["Spine"])
    clip = solve_clip(problem, start, LevenbergMarquardt(), max_steps=100)
    for i in (0, 1, 5):
        one = Problem(
            sk,
            [PositionTarget("RightHand", hand.position[i], w[i]), foot],
            locked=["Spine"],
        )
        s = solve(one, start[i], LevenbergMarquardt(), max_steps=100)
        np.testing.assert_allclose(s.pose.rotations, clip.pose.rotations[i], atol=1e-12)
        np.testing.assert_allclose(s.target_errors, clip.target_errors[i], atol=1e-12)
        assert int(s.steps) == int(clip.steps[i])
    # frames with the hand switched off leave its bones (not on the foot's path) untouched
    arm = sk.index("RightForeArm")
    np.testing.assert_array_equal(clip.pose.rotations[1, arm], start.rotations[1, arm])


_SHARDED = textwrap.dedent(
    """
    import json, jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp, numpy as np
    from jaxik import quat
    from jaxik.pose import Pose
    from jaxik.fk import fk_serial
    from jaxik.solvers import Problem, PositionTarget, LevenbergMarquardt, solve, solve_clip
    from jaxik.examples import chain
    sk = chain(5)
    rng = np.random.default_rng(0)
    frames = 7  # not a multiple of the device count: padded, then trimmed
    v = rng.normal(size=(frames, sk.num_bones, 3)) * 0.3
    start = Pose(jnp.zeros((frames, 3)), quat.exp(jnp.asarray(v)))
    goal = fk_serial(sk, Pose(start.root_position, quat.exp(jnp.asarray(v * 1.3))))
    problem = Problem(sk, [PositionTarget("b4_End", goal.positions[:, -1])])
    sol = solve_clip(problem, start, LevenbergMarquardt())
    loop = []
    for i in range(frames):
        p = Problem(sk, [PositionTarget("b4_End", goal.positions[i, -1])])
        loop.append(np.asarray(solve(p, start[i], LevenbergMarquardt()).pose.rotations))
    print(json.dumps({
        "devices": len(jax.devices()),
        "sharding": len(sol.pose.rotations.sharding.device_set),
        "diff": float(np.abs(np.stack(loop) - np.asarray(sol.pose.rotations)).max()),
        "ok": bool(np.all(np.asarray(sol.result._value) == 0)),
    }))
    """
)


@pytest.mark.slow
def test_solve_clip_shards_frames_across_devices(tmp_path):
    script = tmp_path / "sharded.py"
    script.write_text(_SHARDED)
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(os.environ, XLA_FLAGS=flags.strip())
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1] / "src")
    out = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["devices"] == 2 and res["sharding"] == 2
    assert res["ok"] and res["diff"] < 1e-12
