"""A batch run's exit status tells a pipeline what happened: a clip that falls short of the
job's thresholds (a cleanup that did not converge, fitted frames off their targets) is
written but named in the summary, kept in the index with what fell short, and the run exits
non-zero, on a first run and on a `--resume` that skips it."""

from __future__ import annotations

import json

import numpy as np
import pytest

import jaxik
from conftest import shared_file
from jaxik.batch import Cleanup, run
from jaxik.examples import default_character
from realclips import np_fk


@pytest.fixture()
def library(tmp_path):
    lib = tmp_path / "lib"
    lib.mkdir()
    c = default_character(90, 30.0)
    jaxik.save_bvh(lib / "walk.bvh", c.skeleton, c.motion)
    return lib


def test_a_cleanup_short_of_its_tolerance_is_flagged_and_the_run_fails(library, tmp_path, capsys):
    out = tmp_path / "out"
    fine = run(Cleanup(), library, tmp_path / "fine")
    assert fine.ok and fine.done == 1
    s = run(Cleanup(tol=1e-12), library, out)
    assert s.done == 1 and not s.failed and not s.ok
    ((rel, what),) = s.flagged
    assert rel == "walk.bvh" and "not converged" in what
    assert "short: walk.bvh: not converged" in s.text()
    index = json.loads((out / "index.json").read_text())
    assert "not converged" in index["clips"][0]["problems"][0]
    assert (out / "walk.bvh").exists()  # written all the same
    # the command line exits non-zero, on the first run and on a resume that skips the clip
    args = ["batch", "cleanup", str(library), str(out), "--tol", "1e-12", "--no-progress"]
    assert jaxik.cli.main([*args, "--resume"]) == 1
    printed = capsys.readouterr().out
    assert "1 skipped" in printed and "short: walk.bvh" in printed
    assert jaxik.cli.main(["batch", "cleanup", str(library), str(tmp_path / "ok")]) == 0


def test_a_cleanup_whose_legs_turn_past_their_bound_is_flagged(library, tmp_path):
    """The leg figures' limit is an option: at a small fraction of the bound the same clip's
    knees are over it, named with their speed, and the run fails."""
    fine = run(Cleanup(), library, tmp_path / "fine")
    index = json.loads((tmp_path / "fine" / "index.json").read_text())
    line = index["clips"][0]["motions"][0]
    assert fine.ok and line["knee_flips"] == 0 and 0 < line["leg_speed_excess"] <= 1.0
    s = run(Cleanup(limb_excess=line["leg_speed_excess"] / 2), library, tmp_path / "strict")
    assert not s.ok and s.done == 1
    ((rel, what),) = s.flagged
    assert rel == "walk.bvh" and "deg/frame" in what and "times its bound" in what
    with pytest.raises(ValueError, match="limb_excess"):
        Cleanup(limb_excess=0.0)
    # the command line's option, strict and loose
    args = ["batch", "cleanup", str(library), "--no-progress"]
    strict = str(line["leg_speed_excess"] / 2)
    assert jaxik.cli.main([*args, str(tmp_path / "cli"), "--limb-excess", strict]) == 1
    assert jaxik.cli.main([*args, str(tmp_path / "cli2"), "--limb-excess", "1"]) == 0


def test_a_knee_whose_input_passes_through_straight_swings_round_not_snaps(tmp_path):
    """A real rig whose knees are no hinge (Rigify's): where its input knee passes through
    straight while the cleanup has it bent, the knee's hinge turns over the ease instead of
    reversing in one frame (which turns it faster than its bound): the clip is not flagged,
    its knees within their bound and bent through straight nowhere."""
    path = shared_file("bvh", "bvhtools_test3_rigify_meters.bvh")
    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / "rigify.bvh").write_bytes(path.read_bytes())
    s = run(Cleanup(), lib, tmp_path / "out")
    assert s.ok and not s.flagged, s.flagged
    line = json.loads((tmp_path / "out" / "index.json").read_text())["clips"][0]["motions"][0]
    assert line["knee_flips"] == 0 and 0 < line["leg_speed_excess"] < 1.0


def test_batch_ik_with_frames_off_their_targets_exits_non_zero(tmp_path, capsys):
    c = default_character(40, 30.0)
    sk = c.skeleton
    pos = np_fk(sk, c.motion)
    # the right hand's trajectory pulled 30 % of a height away over half the clip: no pose of
    # the rig can follow it
    pos[20:, sk.index("RightHand")] += [0.0, 0.0, 0.5]
    lib = tmp_path / "traj"
    lib.mkdir()
    np.savez(lib / "take.npz", **{n: pos[:, i] for i, n in enumerate(sk.names)})
    rig = tmp_path / "rig.bvh"
    jaxik.save_bvh(rig, sk, c.motion[0:2])
    code = jaxik.cli.main(["batch", "ik", str(lib), str(tmp_path / "out"), "--skeleton", str(rig)])
    printed = capsys.readouterr().out
    assert code == 1
    assert "short: take.npz: " in printed and "frames off their targets" in printed
