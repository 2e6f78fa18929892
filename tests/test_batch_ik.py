"""`jaxik batch ik` / `jaxik.batch.IK`: a skeleton fitted to joint trajectories (.npz, .csv,
another rig's BVH), checked against an independent numpy FK of what it writes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import BVH_DIR, GLTF_DIR, random_quaternions
from jaxik import batch
from jaxik.cli import main
from jaxik.examples import default_character
from jaxik.io import load_bvh, load_character, save_bvh
from jaxik.pose import Pose
from realclips import np_fk

WALK = BVH_DIR / "cmu_cgspeed_walk_crlf.bvh"
CMU = BVH_DIR / "cmu_01_01.bvh"
WINDOW = 64  # every fit here runs in 64-frame windows: one compiled program per joint set


def _size(sk) -> float:
    return float(np.ptp(sk.rest_world_positions(), axis=0).max())


def _needs(*paths):
    missing = [p for p in paths if not p.exists()]
    if missing:
        pytest.skip(f"shared data file {missing[0]} is absent")


@pytest.fixture(scope="module")
def walk():
    _needs(WALK)
    sk, m = load_bvh(WALK)
    m = m[:150]
    return sk, m, np_fk(sk, m)


# -- the closed-form start (numpy, no compilation) ----------------------------------------------


@pytest.mark.parametrize("rig", ["builtin", "fox"])
def test_the_closed_form_start_reproduces_random_poses_of_the_same_rig(rig):
    """Random rotations of every bone, a random root and a body turned round: every bone's
    position is met to rounding, on a BVH-style rig and on a glTF rig whose rest rotations
    are not the identity."""
    if rig == "fox":
        _needs(GLTF_DIR / "Fox.glb")
        sk = load_character(GLTF_DIR / "Fox.glb").skeleton
    else:
        sk = default_character(2, 30.0).skeleton
    rng = np.random.default_rng(3)
    n = 40
    rot = random_quaternions(rng, n * sk.num_bones).reshape(n, sk.num_bones, 4)
    root = rng.normal(size=(n, 3)) * _size(sk)
    pose = Pose(root, rot)
    from jaxik.pose import Motion

    target = np_fk(sk, Motion(pose, 30.0))
    start = batch.initial_pose(sk, target)
    got = np_fk(sk, Motion(start, 30.0))
    assert np.abs(got - target).max() < 1e-8 * _size(sk)


def test_a_missing_joint_is_left_out_of_the_start(walk):
    sk, m, pos = walk
    target = pos.copy()
    hand = sk.index("LeftHand")
    target[:, hand] = np.nan
    from jaxik.pose import Motion

    got = np_fk(sk, Motion(batch.initial_pose(sk, target), m.fps))
    others = [b for b in range(sk.num_bones) if b != hand]
    assert np.abs(got[:, others] - pos[:, others]).max() < 1e-6 * _size(sk)


# -- reading and matching ------------------------------------------------------------------------


def test_csv_and_npz_layouts_read_the_same_positions(tmp_path):
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(5, 2, 3))
    pos[2, 1, 0] = np.nan
    rows = ["time,left_wrist.x,left_wrist.y,left_wrist.z,Hips_x,Hips_y,Hips_z"]
    for k in range(5):
        vals = ["" if np.isnan(v) else repr(float(v)) for v in pos[k].reshape(-1)]
        rows.append(",".join([f"{k / 25:.4f}", *vals]))
    (tmp_path / "a.csv").write_text("\n".join(rows) + "\n")
    got = batch.read_trajectories(tmp_path / "a.csv")[None]
    assert got.names == ("left_wrist", "Hips") and got.fps == pytest.approx(25.0)
    np.testing.assert_array_equal(got.positions, pos)  # NaN where the cell was empty
    np.savez(tmp_path / "b.npz", left_wrist=pos[:, 0], Hips=pos[:, 1], fps=25.0)
    np.savez(tmp_path / "c.npz", positions=pos, names=np.array(["left_wrist", "Hips"]))
    for name in ("b.npz", "c.npz"):
        t = batch.read_trajectories(tmp_path / name)[None]
        assert t.names == ("left_wrist", "Hips")
        np.testing.assert_array_equal(t.positions, pos)


def test_a_long_csv_is_read_in_blocks_to_the_written_values(tmp_path):
    """CSVs of 2,500 and 5,000 rows (several blocks, CRLF, comments and a blank line
    mid-file, empty cells) read back to the values written, and numpy's peak grows by about
    twice the array's bytes a row (the whole text and a Python float per cell would be about
    twenty times)."""
    import tracemalloc

    rng = np.random.default_rng(5)
    names = [f"j{k}" for k in range(22)]
    peaks = {}
    for n in (2500, 5000):
        pos = rng.normal(size=(n, len(names), 3)) * 100
        pos[rng.random(pos.shape[:2]) < 0.05] = np.nan
        lines = ["# exported", "time," + ",".join(f"{j}.{a}" for j in names for a in "xyz")]
        for k in range(n):
            lines += [""] if k == 100 else ["# a note"] if k == 2400 else []
            cells = ("" if np.isnan(v) else repr(float(v)) for v in pos[k].reshape(-1))
            lines.append(f"{k / 30:.6f}," + ",".join(cells))
        (tmp_path / "long.csv").write_text("\r\n".join(lines) + "\r\n")
        tracemalloc.start()
        got = batch.read_trajectories(tmp_path / "long.csv")[None]
        peaks[n] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert got.names == tuple(names) and got.fps == pytest.approx(30.0, rel=1e-4)
        np.testing.assert_array_equal(got.positions, pos)
    per_row = (peaks[5000] - peaks[2500]) / 2500
    assert per_row < 3 * pos[0].nbytes, (per_row, pos[0].nbytes)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("Hips.x,Hips.y,Hips.z\n1,2,3\n4,five,6\n", r"line 3: Hips.y is 'five'"),
        ("Hips.x,Hips.y\n1,2\n", r"joint 'Hips' has columns \['x', 'y'\], needs x, y, z"),
        ("Hips.x,Hips.y,Hips.z\n1,2,3\n4,5\n", r"line 3: 2 values, the header has 3"),
        ("Hips.x,Hips.y,Hips.z,colour\n", r"column 4 'colour' is not a joint coordinate"),
    ],
)
def test_bad_csv_is_named_by_file_and_line(tmp_path, text, message):
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(ValueError, match=rf"bad\.csv: .*{message}"):
        batch.read_trajectories(tmp_path / "bad.csv")


def test_a_pickled_npz_is_refused_unread(tmp_path):
    np.savez(tmp_path / "p.npz", positions=np.array([{"x": 1}], dtype=object))
    with pytest.raises(ValueError, match="p.npz: .*Python objects"):
        batch.read_trajectories(tmp_path / "p.npz")


def test_joints_match_bones_by_name_namespace_and_mapping():
    sk = default_character(2, 30.0).skeleton
    names = ["mixamorig:LeftHand", "right_hand", "hips", "nose", "wrist_l"]
    pairs, ignored = batch.match_joints(sk, names, {"wrist_l": None})
    got = {names[j]: sk.names[b] for j, b in pairs}
    assert got == {"mixamorig:LeftHand": "LeftHand", "right_hand": "RightHand", "hips": "Hips"}
    assert ignored == ["nose", "wrist_l"]
    with pytest.raises(ValueError, match="'LeftHand' and 'left_hand' both match bone 'LeftHand'"):
        batch.match_joints(sk, ["LeftHand", "left_hand"])
    with pytest.raises(ValueError, match="none of the 2 joints .* names a bone"):
        batch.match_joints(sk, ["nose", "ear"])
    with pytest.raises(ValueError, match="sends 'nose' to 'Head2', which is not a bone"):
        batch.match_joints(sk, ["nose"], {"nose": "Head2"})


# -- the fit ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def same_rig_fit(walk):
    sk, m, pos = walk
    traj = batch.Trajectories(sk.names, pos, m.fps)
    return batch.fit_clip(sk, traj, window=WINDOW)


def test_a_clip_of_the_same_rig_is_reproduced(walk, same_rig_fit):
    sk, m, pos = walk
    r = same_rig_fit
    assert r.windows == 3 and r.scale == 1.0 and r.mismatch < 1e-6
    got = np_fk(sk, r.motion)
    assert np.abs(got - pos).max() < 1e-5 * r.size
    assert np.nanmax(r.residuals) < 1e-5 * r.size  # float32 FK of the check
    np.testing.assert_allclose(r.residuals, np.linalg.norm(got - pos, axis=-1), atol=1e-5 * r.size)


def test_metres_with_scale_give_the_same_fit(walk, same_rig_fit):
    sk, m, pos = walk
    metres = batch.Trajectories(sk.names, pos / 100.0, m.fps)
    auto = batch.fit_clip(sk, metres, scale="auto", window=WINDOW)
    assert auto.scale == pytest.approx(100.0, rel=1e-6)
    np.testing.assert_allclose(
        np_fk(sk, auto.motion), np_fk(sk, same_rig_fit.motion), atol=1e-5 * auto.size
    )


def test_missing_joints_are_left_out_frame_by_frame(walk, same_rig_fit):
    sk, m, pos = walk
    gappy = pos.copy()
    foot = sk.index("LeftFoot")
    gappy[20:40, foot] = np.nan
    r = batch.fit_clip(sk, batch.Trajectories(sk.names, gappy, m.fps), window=WINDOW)
    assert r.compiled == 0  # the same program as the full fit: weights switch joints off
    k = r.bones.index("LeftFoot")
    assert np.isnan(r.residuals[20:40, k]).all() and np.isfinite(r.residuals[:20, k]).all()
    # every other joint is met as closely as with nothing missing, and the foot, filled in
    # from the frames around the gap, lands near where it was
    got = np_fk(sk, r.motion)
    others = [b for b in range(sk.num_bones) if b != foot]
    assert np.abs(got[:, others] - pos[:, others]).max() < 1e-5 * r.size
    assert np.linalg.norm(got[20:40, foot] - pos[20:40, foot], axis=-1).max() < 0.02 * r.size


@pytest.mark.parametrize("gap", [(30, 31), (30, 36)])
def test_a_missing_hand_follows_its_documented_gap_fill(walk, gap):
    """A hand missing at one frame, or a run of them: the fitted hand is where docs/batch.md
    says the fill puts it, its offset from the forearm interpolated in time (`np.interp`,
    computed here), and so as near its true place as that interpolation is."""
    sk, m, pos = walk
    a, b = gap
    hand, fore = sk.index("RightHand"), sk.index("RightForeArm")
    gappy = pos.copy()
    gappy[a:b, hand] = np.nan
    r = batch.fit_clip(sk, batch.Trajectories(sk.names, gappy, m.fps), window=WINDOW)
    got = np_fk(sk, r.motion)
    frames = np.arange(len(pos))
    known = np.ones(len(pos), bool)
    known[a:b] = False
    rel = pos[:, hand] - pos[:, fore]
    fill = pos[:, fore] + np.stack(
        [np.interp(frames, frames[known], rel[known, c]) for c in range(3)], axis=-1
    )
    err_fill = np.linalg.norm(got[a:b, hand] - fill[a:b], axis=-1).max()
    assert err_fill < 1e-3 * r.size
    interp_err = np.linalg.norm(fill[a:b] - pos[a:b, hand], axis=-1).max()
    truth_err = np.linalg.norm(got[a:b, hand] - pos[a:b, hand], axis=-1).max()
    assert truth_err <= interp_err + 1e-3 * r.size
    # the joints measured at those frames are met as without the gap
    others = [k for k in range(sk.num_bones) if k != hand and not sk.end_sites[k]]
    assert np.abs(got[a:b, others] - pos[a:b, others]).max() < 1e-4 * r.size


def test_another_rigs_joints_fit_within_their_length_difference(walk):
    """The cgspeed CMU walk's joints on CMU's own 01_01 skeleton: different proportions (up to
    20 %), so the fit is a compromise; it must be a good one, and better than the start."""
    _needs(CMU)
    sk_src, m, pos = walk
    sk = load_bvh(CMU)[0]
    traj = batch.Trajectories(sk_src.names, pos, m.fps)
    r = batch.fit_clip(sk, traj, scale="auto", window=WINDOW)
    assert 0.1 < r.mismatch < 0.5
    got = np_fk(sk, r.motion)
    bones = [sk.index(b) for b in r.bones]
    joints = [sk_src.index(j) for j in r.joints]
    err = np.linalg.norm(got[:, bones] - r.scale * pos[:, joints], axis=-1)
    np.testing.assert_allclose(r.residuals, err, atol=1e-5 * r.size)
    assert err.max() < 0.04 * r.size
    from jaxik.pose import Motion

    full = np.full((m.num_frames, sk.num_bones, 3), np.nan)
    full[:, bones] = r.scale * pos[:, joints]
    start = np_fk(sk, Motion(batch.initial_pose(sk, full), m.fps))
    # least squares from the start: no frame ends further off, and the clip 15 % closer
    before = np.linalg.norm(start[:, bones] - full[:, bones], axis=-1)
    assert (np.sum(err**2, 1) <= np.sum(before**2, 1) + 1e-9 * r.size**2).all()
    assert np.sqrt(np.mean(err**2)) < 0.85 * np.sqrt(np.mean(before**2))


# -- the batch job and the command --------------------------------------------------------------


@pytest.fixture(scope="module")
def ik_library(walk, tmp_path_factory):
    sk, m, pos = walk
    root = tmp_path_factory.mktemp("trajectories")
    (root / "sub").mkdir()
    np.savez(root / "a.npz", positions=pos[:100], names=np.asarray(sk.names), fps=m.fps)
    rows = ["frame," + ",".join(f"{n}.{a}" for n in sk.names for a in "xyz")]
    rows += [f"{k}," + ",".join(repr(float(v)) for v in pos[k].reshape(-1)) for k in range(40)]
    (root / "sub" / "b.csv").write_text("\n".join(rows) + "\n")
    (root / "broken.csv").write_text("Hips.x,Hips.y,Hips.z\n1,2\n")
    save_bvh(root / "rig.bvh", sk, m[:70])  # another file's joints: here the same rig's
    return root


def test_batch_ik_writes_what_fit_clip_gives_and_names_the_bad_file(walk, ik_library, tmp_path):
    sk, m, pos = walk
    out = tmp_path / "out"
    job = batch.IK(sk, window=WINDOW, fps=120.0)
    summary = batch.run(job, ik_library, out)
    assert summary.done == 3 and [r for r, _ in summary.failed] == ["broken.csv"]
    assert "broken.csv" in summary.failed[0][1] and "line 2" in summary.failed[0][1]
    assert summary.frames == 100 + 40 + 70
    # one joint set and window size: at most one program (none when earlier tests compiled it)
    assert summary.programs <= 1
    index = {c["clip"]: c for c in json.loads((out / "index.json").read_text())["clips"]}
    assert set(index) == {"a.npz", "sub/b.csv", "rig.bvh"}
    for rel, n in (("a.npz", 100), ("sub/b.csv", 40)):
        expect = batch.fit_clip(
            sk, batch.read_trajectories(ik_library / rel)[None], window=WINDOW, fps=120.0
        )
        # written window by window, the file is the one save_bvh writes for the whole fit
        save_bvh(tmp_path / "whole.bvh", sk, expect.motion)
        assert (out / f"{rel}.bvh").read_bytes() == (tmp_path / "whole.bvh").read_bytes()
        got_sk, got_m = load_bvh(out / f"{rel}.bvh")
        assert got_m.num_frames == n and got_sk.names == sk.names
        # the written BVH is the fit (to its 6 decimals) and meets the trajectories
        np.testing.assert_allclose(
            np_fk(sk, got_m), np_fk(sk, expect.motion), atol=1e-4 * expect.size
        )
        assert np.abs(np_fk(sk, got_m) - pos[:n]).max() < 1e-4 * expect.size
        res = np.load(out / f"{rel}.residuals.npz")
        np.testing.assert_allclose(res["residuals"], expect.residuals, rtol=1e-6)
        entry = index[rel]["motions"][0]
        assert entry["joints"] == sk.num_bones and entry["frames_off"] == 0
        assert entry["residual_max"] == pytest.approx(expect.max(), abs=1e-6)
    again = batch.run(job, ik_library, out, resume=True)
    assert again.skipped == 3 and again.done == 0
    # other settings (here the frame rate the BVH is written at) redo every clip
    other = batch.run(batch.IK(sk, window=WINDOW, fps=60.0), ik_library, out, resume=True)
    assert other.skipped == 0 and other.done == 3
    assert load_bvh(out / "sub/b.csv.bvh")[1].fps == pytest.approx(60.0)  # a frame column
    assert load_bvh(out / "a.npz.bvh")[1].fps == pytest.approx(m.fps)  # the file's own rate


def test_the_command_checks_its_options_before_running(walk, ik_library, tmp_path, capsys):
    _needs(WALK)
    (tmp_path / "map.json").write_text('{"nose": "Nose"}')
    (tmp_path / "bad.json").write_text('{"nose": ')
    cases = [
        (["--skeleton", str(tmp_path / "none.bvh")], "--skeleton: no such file"),
        (["--skeleton", str(WALK), "--map", str(tmp_path / "bad.json")], "line 1: not JSON"),
        (["--skeleton", str(WALK), "--map", str(tmp_path / "map.json")], "lacks: Nose"),
        (["--skeleton", str(WALK), "--scale", "big"], "--scale must be a positive number"),
    ]
    for extra, message in cases:
        code = main(["batch", "ik", str(ik_library), str(tmp_path / "o"), *extra])
        err = capsys.readouterr().err
        assert code != 0 and message in err and "Traceback" not in err, err
        assert not (tmp_path / "o").exists()
    # and a good run prints the summary and names the broken file
    out = tmp_path / "cli"
    args = ["--skeleton", str(WALK), "--window", str(WINDOW), "--fps", "120", "--no-progress"]
    code = main(["batch", "ik", str(ik_library), str(out), *args])
    text = capsys.readouterr().out
    assert code == 1 and "3 done, 1 failed" in text and "failed: broken.csv" in text, text
    assert (out / "sub" / "b.csv.bvh").exists() and (out / "a.npz.residuals.npz").exists()


def test_a_joint_never_seen_is_left_out_and_named(walk, same_rig_fit):
    sk, m, pos = walk
    blind = pos.copy()
    blind[:, sk.index("LeftHand")] = np.nan
    r = batch.fit_clip(sk, batch.Trajectories(sk.names, blind, m.fps), window=WINDOW)
    assert r.ignored == ("LeftHand",) and "LeftHand" not in r.joints
    assert r.compiled == 0  # still a target, off at every frame: the same program
    assert r.residuals.shape == (m.num_frames, sk.num_bones - 1)
    assert np.nanmax(r.residuals) < 1e-5 * r.size
    with pytest.raises(ValueError, match="no matched joint has a finite position"):
        batch.fit_clip(sk, batch.Trajectories(sk.names, blind * np.nan, m.fps))


_TWO_DEVICES = """
import sys, jax, numpy as np
jax.config.update("jax_enable_x64", True)
from jaxik import batch
from jaxik.io import load_bvh
sk, m = load_bvh(sys.argv[1])
pos = np.load(sys.argv[2])
r = batch.fit_clip(sk, batch.Trajectories(sk.names, pos, m.fps), window=64)
np.save(sys.argv[3], np.asarray(r.motion.pose.rotations))
print(len(jax.devices()))
"""


def test_two_host_devices_fit_what_one_does(walk, same_rig_fit, tmp_path):
    """The frames of a window split over two CPU devices (38 targets: the size at which
    batched LAPACK kernels hung two host devices on two cores) give the one-device fit."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    sk, m, pos = walk
    np.save(tmp_path / "pos.npy", pos[:64])
    (tmp_path / "two.py").write_text(_TWO_DEVICES)
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(os.environ, XLA_FLAGS=flags.strip())
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1] / "src")
    out = subprocess.run(
        [
            sys.executable,
            str(tmp_path / "two.py"),
            str(WALK),
            str(tmp_path / "pos.npy"),
            str(tmp_path / "rot.npy"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert out.returncode == 0 and out.stdout.split()[-1] == "2", out.stderr[-2000:]
    np.testing.assert_allclose(
        np.load(tmp_path / "rot.npy"),
        np.asarray(same_rig_fit.motion.pose.rotations)[:64],
        atol=1e-9,
    )


def test_batch_ik_memory_grows_by_the_targets_not_the_fit(walk, tmp_path):
    """A clip is fitted and written a window at a time: what `run_clip` allocates grows with
    the clip by its targets and residuals, about 4.4 floats a joint and frame (37 with the fit,
    its start and its FK held whole)."""
    import tracemalloc

    sk, m, pos = walk
    job = batch.IK(sk, window=WINDOW)
    rng = np.random.default_rng(3)
    peaks = {}
    for n in (150, 600):
        p = pos[np.arange(n) % len(pos)] + rng.normal(size=(n, *pos.shape[1:])) * 1e-3
        p[rng.random(p.shape[:2]) < 0.05] = np.nan
        traj = {None: batch.Trajectories(sk.names, p, m.fps)}
        job.run_clip(traj, batch.Clip(tmp_path / "x.npz", "x.npz", 0), tmp_path / "warm")
        tracemalloc.start()
        job.run_clip(traj, batch.Clip(tmp_path / "x.npz", "x.npz", 0), tmp_path / f"out{n}")
        peaks[n] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    per_frame = (peaks[600] - peaks[150]) / 450
    assert per_frame < 8 * 8 * sk.num_bones, (per_frame, peaks)


def test_a_bvh_source_is_read_in_chunks_to_the_loaders_positions(walk, ik_library, monkeypatch):
    """Another rig's BVH, read chunk by chunk through the chunked FK, gives the world
    positions of `load_bvh` and `fk_frames` of the whole clip, bit for bit."""
    # internal: chunks of 16 frames, so the 70-frame file is read in five
    monkeypatch.setattr("jaxik.batch._fk.CHUNK", 16)
    sk, m = load_bvh(ik_library / "rig.bvh")
    (traj,) = batch.read_trajectories(ik_library / "rig.bvh").values()
    want, _ = batch.fk_frames(sk, m.pose)
    assert traj.names == sk.names and traj.fps == pytest.approx(m.fps)
    assert traj.positions.dtype == np.float64
    np.testing.assert_array_equal(traj.positions, want)


def test_float32_trajectories_fit_as_their_float64_values(walk):
    """Positions given in float32 (as `fk_frames` returns them) are fitted in float64, as the
    same values given in float64: the scale, the start and the fit are the same."""
    sk, m, pos = walk
    p32 = (pos[:70] * 0.37).astype(np.float32)
    a = batch.fit_clip(sk, batch.Trajectories(sk.names, p32, m.fps), scale="auto", window=WINDOW)
    b = batch.fit_clip(
        sk, batch.Trajectories(sk.names, p32.astype(np.float64), m.fps), scale="auto", window=WINDOW
    )
    assert a.scale == b.scale
    np.testing.assert_array_equal(a.motion.pose.rotations, b.motion.pose.rotations)
    np.testing.assert_array_equal(a.residuals, b.residuals)
