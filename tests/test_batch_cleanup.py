"""`jaxik.batch.Cleanup` / `jaxik batch cleanup` on a library cut from the shared walks, with
both methods (the leg solve and the windowed edit): skate measured here from FK of the files
written, frames outside the holds against the input, the batch against the single-clip
function, a corrupted file, and the compilations; then the leg solve's own guarantees (only the
legs and the root's height move, held bones on their points, no pops) and its easing and root
curves against their definitions."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from conftest import BVH_DIR
from jaxik import batch, detect_contacts, fk
from jaxik.cli import main
from jaxik.editing import contact_bones

# internal: the limb figures over a whole clip, the reference of the streamed ones
from jaxik.editing._limbs import limb_figures
from jaxik.ground import estimate_up
from jaxik.io import load_bvh, save_bvh
from jaxik.solvers import guess_limbs
from realclips import np_transforms

CMU = BVH_DIR / "cmu_01_01.bvh"
CRLF = BVH_DIR / "cmu_cgspeed_walk_crlf.bvh"
pytestmark = pytest.mark.skipif(
    not (CMU.exists() and CRLF.exists()), reason=f"needs {CMU} and {CRLF} (shared data)"
)
WINDOW = 256  # small windows so a clip spans several (and their cross-fades)
OPTIONS = dict(window=WINDOW)
CHUNK = 97  # the leg solve streams its files in chunks this small, so its plants span several


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    root = tmp_path_factory.mktemp("library")
    sk, m = load_bvh(CMU)
    (root / "walks").mkdir()
    save_bvh(root / "walks" / "a.bvh", sk, m[100:700])  # walking, 600 frames
    save_bvh(root / "walks" / "b.bvh", sk, m[160:490])  # the same walk, other cuts
    other_sk, other_m = load_bvh(CRLF)
    save_bvh(root / "crlf.bvh", other_sk, other_m[:300])
    text = (root / "crlf.bvh").read_text().splitlines()
    (root / "broken.bvh").write_text("\n".join(text[:30] + ["ROOT oops {"]))
    return root, {"walks/a.bvh": 600, "walks/b.bvh": 330, "crlf.bvh": 300}


@pytest.fixture(scope="module", params=["legs", "edit"])
def method(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def first_run(library, tmp_path_factory, method):
    root, _ = library
    out = tmp_path_factory.mktemp("out")
    before = batch.compilations()
    summary = batch.run(batch.Cleanup(**OPTIONS, method=method, chunk=CHUNK), root, out)
    return out, summary, batch.compilations() - before


def _positions(sk, motion) -> np.ndarray:
    return np.asarray(jax.jit(fk)(sk, motion.pose).positions, np.float64)


def _travel(p: np.ndarray, axis: int) -> float:
    """Horizontal path length of one bone's positions `(frames, 3)`."""
    h = np.delete(p, axis, axis=1)
    return float(np.sqrt((np.diff(h, axis=0) ** 2).sum(axis=1)).sum())


def test_every_good_clip_is_done_and_the_bad_one_is_named(library, first_run):
    root, lengths = library
    out, summary, _ = first_run
    assert summary.done == len(lengths)
    assert [rel for rel, _ in summary.failed] == ["broken.bvh"]
    assert "broken.bvh" in summary.failed[0][1] and ":31:" in summary.failed[0][1]
    assert summary.frames == sum(lengths.values())
    for rel, n in lengths.items():
        sk, m = load_bvh(out / rel)
        assert m.num_frames == n
    text = summary.text()
    assert "skate before (heights)" in text and "skate after (heights)" in text


def test_skate_during_contacts_drops_below_one_percent_of_the_height(library, first_run):
    """Contacts found on the input by `jaxik.detect_contacts`, ending where the bone starts
    to rise (0.005 heights above its lowest in the contact, as `batch cleanup` ends them);
    travel measured here on FK of the input and of the written file; the manifest's figures
    agree with it."""
    root, lengths = library
    out, summary, _ = first_run
    index = {c["clip"]: c for c in json.loads((out / "index.json").read_text())["clips"]}
    for rel in lengths:
        sk, m = load_bvh(root / rel)
        _, cleaned = load_bvh(out / rel)
        up = estimate_up(sk, m)
        contacts = detect_contacts(sk, m, lift_tol=0.005 * up.height)
        assert len(contacts) >= 6, rel  # a walk: several steps of both feet
        p0, p1 = _positions(sk, m), _positions(sk, cleaned)
        before, after = [], []
        for c in contacts:
            b, (a, e) = sk.index(c.bone), c.frames
            before.append(_travel(p0[a:e, b], up.axis))
            after.append(_travel(p1[a:e, b], up.axis))
        before, after = np.array(before), np.array(after)
        assert after.max() < 0.01 * up.height, (rel, after.max() / up.height)
        assert after.sum() < 0.2 * before.sum(), rel
        line = index[rel]["motions"][0]
        assert line["contacts"] == len(contacts)
        np.testing.assert_allclose(line["skate_before"], before.sum(), rtol=2e-3)
        # a held bone's path is rounding-level jitter, the file's 6 decimals add their own
        np.testing.assert_allclose(
            line["skate_after"], after.sum(), rtol=2e-2, atol=1e-4 * up.height
        )
    total_before = sum(index[r]["motions"][0]["skate_before_heights"] for r in lengths)
    assert summary.metrics["skate before (heights)"] == pytest.approx(total_before, rel=1e-5)
    assert summary.metrics["skate after (heights)"] < 0.2 * total_before


@pytest.fixture(scope="module")
def single(library, method):
    """The single-clip function on each clip, as loaded from the library."""
    root, lengths = library
    out = {}
    for rel in lengths:
        sk, m = load_bvh(root / rel)
        out[rel] = (sk, m, batch.cleanup_clip(sk, m, **OPTIONS, method=method))
    return out


def test_frames_outside_the_holds_and_their_ease_are_the_input(library, first_run, single):
    """In memory, bit for bit: every window's edit is exactly zero outside its pins' frames
    plus ease (edit zeroes every control point reaching such a frame), and the cross-fade
    keeps frames both windows left alone. In the file, within what 6 decimals of degrees
    and units let a read-write round trip keep."""
    out, _, _ = first_run
    for rel, (_, m, r) in single.items():
        n = m.num_frames
        ease = max(3, round(0.15 * m.fps))
        f = np.arange(n)
        touched = np.zeros(n, bool)
        for p in r.pins:
            a, b = p.frames
            touched |= (f > a - ease) & (f < b - 1 + ease)
        free = ~touched
        assert free.sum() >= 0.05 * n, rel  # the swing phases' middles are left alone
        rot0, rot1 = np.asarray(m.pose.rotations), np.asarray(r.motion.pose.rotations)
        root0, root1 = np.asarray(m.pose.root_position), np.asarray(r.motion.pose.root_position)
        assert np.array_equal(rot1[free], rot0[free]) and np.array_equal(root1[free], root0[free])
        assert not np.array_equal(rot1[touched], rot0[touched])  # the holds did change frames
        _, written = load_bvh(out / rel)
        q0, q1 = rot0[free], np.asarray(written.pose.rotations)[free]
        angle = 2 * np.arccos(np.clip(np.abs((q0 * q1).sum(axis=-1)), 0, 1))
        assert angle.max() < 1e-5, rel
        np.testing.assert_allclose(
            np.asarray(written.pose.root_position)[free], root0[free], rtol=0, atol=2e-6
        )


def test_the_batch_writes_what_the_single_clip_function_gives(
    library, first_run, single, method, tmp_path
):
    out, _, _ = first_run
    index = {c["clip"]: c for c in json.loads((out / "index.json").read_text())["clips"]}
    for rel, (sk, _, r) in single.items():
        save_bvh(tmp_path / "one.bvh", sk, r.motion)
        assert (tmp_path / "one.bvh").read_bytes() == (out / rel).read_bytes(), rel
        assert r.converged, rel
        # the streamed batch's leg figures are the whole clip's; a clip past them is flagged
        line = index[rel]["motions"][0]
        assert line["knee_flips"] == r.legs.flips, rel
        assert line["leg_speed_excess"] == round(r.legs.excess, 4), rel
        assert line["leg_speed_deg"] == round(float(np.degrees(r.legs.speed)), 4), rel
        natural = r.legs.flips == 0 and r.legs.excess <= 1.0
        assert natural == (not index[rel].get("problems")), (rel, index[rel].get("problems"))
        if method == "legs":  # the leg solve keeps the knees natural on these walks
            assert natural, (rel, r.legs)
        if method == "legs":  # each contact bone on its point (float32 FK), where it is held
            assert r.miss < 1e-5, (rel, r.miss)


def test_contacts_from_given_positions_equal_those_from_the_motion(library):
    """`detect_contacts(..., positions=)` (what the job calls, with the chunked FK's
    positions) finds the same contacts as from the motion alone; ended where the bone starts
    to rise (`lift_tol`), each is the start of one of them."""
    root, lengths = library
    for rel in lengths:
        sk, m = load_bvh(root / rel)
        up = estimate_up(sk, m)
        mine = detect_contacts(sk, m, up_axis=up, positions=_positions(sk, m))
        assert mine == detect_contacts(sk, m, up_axis=up), rel
        lift = 0.005 * up.height
        lifted = detect_contacts(sk, m, up_axis=up, positions=_positions(sk, m), lift_tol=lift)
        assert lifted == detect_contacts(sk, m, up_axis=up, lift_tol=lift), rel
        whole = {(c.bone, c.frames[0]): c.frames[1] for c in mine}
        assert all(whole[c.bone, c.frames[0]] >= c.frames[1] for c in lifted), rel
    with pytest.raises(ValueError, match="positions have 3 frames"):
        detect_contacts(sk, m, up_axis=up, positions=_positions(sk, m)[:3])


def test_compilations_are_one_set_per_rig_whatever_the_clip_lengths(library, first_run, method):
    """Two rigs (the CMU cuts and the other scale of the cgspeed walk, whose IK compiles
    for its own length scale): one window edit compiled for each, however many windows and
    clips (the leg solve: one program for both); a further library of new lengths compiles
    nothing."""
    root, _ = library
    out, summary, _ = first_run
    assert summary.programs <= 2, summary.text()
    sk, m = load_bvh(CMU)
    again = root.parent / f"{root.name}-lengths-{method}"
    again.mkdir()
    for k, (a, n) in enumerate([(120, 280), (200, 450), (130, 700)]):
        save_bvh(again / f"c{k}.bvh", sk, m[a : a + n])
    before = batch.compilations()
    s = batch.run(
        batch.Cleanup(**OPTIONS, method=method), again, again.parent / (again.name + "-out")
    )
    assert s.done == 3 and s.programs == 0, s.text()
    # file reading may compile a few small programs of its own; the edits none
    assert batch.compilations() - before <= 6, s.text()


def test_resume_and_command_line(library, first_run, method, tmp_path, capsys):
    root, lengths = library
    out, _, _ = first_run
    again = batch.run(batch.Cleanup(**OPTIONS, method=method), root, out, resume=True)
    assert again.done == 0 and again.skipped == len(lengths)
    cli = tmp_path / "cli"
    flags = ["--window", str(WINDOW), "--method", method, "--chunk", "50"]  # other chunks
    code = main(["batch", "cleanup", str(root), str(cli), *flags])
    assert code == 1  # the broken file
    text = capsys.readouterr().out
    assert "failed: broken.bvh" in text and f"{len(lengths)} done" in text
    assert "skate after (heights)" in text
    for rel in lengths:
        assert (cli / rel).read_bytes() == (out / rel).read_bytes()
    assert main(["batch", "cleanup", str(root), str(cli), "--window", "8"]) == 2
    assert "window" in capsys.readouterr().err
    assert main(["batch", "cleanup", str(root), str(cli), "--chunk", "0"]) == 2
    assert "chunk must be a positive number of frames" in capsys.readouterr().err
    if method == "legs":  # the other method's settings: resume redoes the clip
        small = tmp_path / "small"
        small.mkdir()
        sk, m = load_bvh(root / "crlf.bvh")
        save_bvh(small / "crlf.bvh", sk, m[:120])  # one window of the edit: a cheap redo
        assert batch.run(batch.Cleanup(**OPTIONS), small, tmp_path / "small_out").done == 1
        job = batch.Cleanup(**OPTIONS, method="edit")
        other = batch.run(job, small, tmp_path / "small_out", resume=True)
        assert other.skipped == 0 and other.done == 1


# -- the leg solve ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def legs_walk():
    """The CMU walk cut, cleaned by the leg solve, with both FKs."""
    sk, m = load_bvh(CMU)
    m = m[100:700]
    r = batch.cleanup_clip(sk, m, method="legs")
    return sk, m, r, _positions(sk, m), _positions(sk, r.motion)


def test_legs_move_only_the_legs_and_the_roots_height(legs_walk):
    from jaxik.solvers import guess_limbs

    sk, m, r, _, _ = legs_walk
    limbs = guess_limbs(sk)
    legs = {sk.index(b) for leg in (limbs.left_leg, limbs.right_leg) for b in leg}
    rot0, rot1 = np.asarray(m.pose.rotations), np.asarray(r.motion.pose.rotations)
    moved = np.flatnonzero(np.any(rot0 != rot1, axis=(0, 2)))
    assert set(moved.tolist()) == legs  # every leg bone moves somewhere, nothing else
    d = np.asarray(r.motion.pose.root_position) - np.asarray(m.pose.root_position)
    up = estimate_up(sk, m)
    assert np.all(np.delete(d, up.axis, axis=1) == 0)
    assert d[:, up.axis].max() <= 0 and d[:, up.axis].min() < 0  # lowered where legs fall short
    assert -d[:, up.axis].min() < 0.05 * up.height


def test_legs_hold_each_contact_bone_on_its_point_without_pops(legs_walk):
    """Held bones on their plant's point over their own contact frames (FK here); no frame's
    foot step larger than the input's largest (a pop) and the second differences of the foot
    paths stay of the input's order (the eased targets are C1)."""
    sk, m, r, p0, p1 = legs_walk
    up = estimate_up(sk, m)
    assert r.converged and r.miss <= 5e-4
    for c in r.contacts:
        a, b = c.frames
        pin = next(p for p in r.pins if p.bone == c.bone and p.frames[0] <= a and b <= p.frames[1])
        err = np.linalg.norm(p1[a:b, sk.index(c.bone)] - np.asarray(pin.position), axis=-1)
        assert err.max() <= 5e-4 * up.height, (c.bone, c.frames, err.max() / up.height)
    for bone in contact_bones(sk):
        k = sk.index(bone)
        step0 = np.linalg.norm(np.diff(p0[:, k], axis=0), axis=-1)
        step1 = np.linalg.norm(np.diff(p1[:, k], axis=0), axis=-1)
        # catching up with the input path after a hold is faster than the input moves, by
        # 1.3x at most here (the edit: 1.4x); a pop would be many times the largest step
        assert step1.max() <= 1.5 * step0.max(), (bone, step1.max() / step0.max())
        acc0 = np.linalg.norm(np.diff(p0[:, k], 2, axis=0), axis=-1)
        acc1 = np.linalg.norm(np.diff(p1[:, k], 2, axis=0), axis=-1)
        assert acc1.max() <= 1.5 * acc0.max(), (bone, acc1.max() / acc0.max())


def test_plant_weights_and_root_drop_follow_their_definitions():
    """The ease: 1 on the plant, 0 from `ease` frames off, the quintic smoothstep between
    (checked against its formula, and its first and second differences vanishing at both
    ends); nonzero exactly where `edit` may change frames. The root's drop: at least the need
    everywhere, zero farther than `ease - 1` frames from any need."""
    # internal: the ease and the root's drop, checked against their definitions
    from jaxik.batch._legs import plant_weights, root_drop, smoothstep

    x = np.linspace(0, 1, 11)
    np.testing.assert_allclose(smoothstep(x), 10 * x**3 - 15 * x**4 + 6 * x**5, atol=1e-15)
    h = 1e-4
    for end in (0.0, 1.0):
        d1 = (smoothstep(end + h) - smoothstep(end - h)) / (2 * h)
        d2 = (smoothstep(end + h) - 2 * smoothstep(end) + smoothstep(end - h)) / h**2
        assert abs(d1) < 1e-6 and abs(d2) < 1e-2
    n, ease, plant = 80, 9, (30, 45)
    s = plant_weights(n, plant, ease)
    f = np.arange(n)
    assert np.all(s[30:45] == 1)
    support = (f > plant[0] - ease) & (f < plant[1] - 1 + ease)
    assert np.array_equal(s > 0, support)
    j = np.arange(1, ease)
    np.testing.assert_allclose(s[30 - j], smoothstep(1 - j / ease))
    np.testing.assert_allclose(s[44 + j], smoothstep(1 - j / ease))
    rng = np.random.default_rng(3)
    need = np.zeros(200)
    need[rng.choice(200, 12, replace=False)] = rng.uniform(0, 1, 12)
    need[150:160] = np.linspace(0.2, 0.8, 10)
    need[[0, -1]] = 0.5, 0.7  # at the ends too
    drop = root_drop(need, ease)
    assert np.all(drop >= need - 1e-12)
    near = np.zeros(200, bool)
    for k in np.flatnonzero(need > 0):
        near[max(0, k - ease + 1) : k + ease] = True
    assert np.all(drop[~near] == 0) and np.all(drop[need > 0] > 0)
    assert np.all(root_drop(np.zeros(50), ease) == 0)


def test_the_knees_hinge_turns_no_faster_than_half_a_turn_over_the_ease():
    """A hinge (unit, about a thigh along x) that reverses from one frame to the next turns
    round over `span` frames, at most `pi / span` a frame, staying across the thigh, and is
    the frame's own again after `span` frames; one turning slower is kept bit for bit, and a
    gap in the frames starts afresh."""
    # internal: the hinge's continuity in the leg solve, checked against its definition
    from jaxik.batch._legs import _steady

    span, n = 4, 20
    frames = np.arange(n)
    a = np.tile([1.0, 0.0, 0.0], (n, 1))
    own = np.tile([0.0, 0.0, 1.0], (n, 1))
    own[8:] *= -1.0  # the input knee through straight between frames 7 and 8
    got = _steady(own, a, frames, span)
    step = np.arccos(np.clip(np.sum(got[1:] * got[:-1], axis=-1), -1.0, 1.0))
    assert step.max() <= np.pi / span + 1e-12 and step.max() > 0.99 * np.pi / span
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(got[:, 0], 0.0, atol=1e-12)  # across the thigh
    assert np.array_equal(got[:8], own[:8]) and np.array_equal(got[8 + span :], own[8 + span :])
    np.testing.assert_allclose(got[8 + span - 1], own[8 + span - 1], atol=1e-12)
    slow = np.stack([np.zeros(n), np.sin(0.1 * frames), np.cos(0.1 * frames)], axis=-1)
    assert np.array_equal(_steady(slow, a, frames, span), slow)
    gap = np.r_[np.arange(8), np.arange(30, 42)]  # frames 8-29 not solved: no memory across
    assert np.array_equal(_steady(own, a, gap, span), own)


def test_two_processes_write_what_one_does(library, tmp_path):
    """`jobs=2`: this process takes one share and a spawned one the other, computing in this
    process's precision; the files are the one-process run's, byte for byte."""
    root, _ = library
    walks = root / "walks"
    one = batch.run(batch.Cleanup(**OPTIONS), walks, tmp_path / "one")
    two = batch.run(batch.Cleanup(**OPTIONS), walks, tmp_path / "two", jobs=2)
    assert one.done == two.done == 2 and two.processes == 2
    for rel in ("a.bvh", "b.bvh"):
        assert (tmp_path / "two" / rel).read_bytes() == (tmp_path / "one" / rel).read_bytes()
    index = json.loads((tmp_path / "two" / "index.json").read_text())
    assert sorted(c["clip"] for c in index["clips"]) == ["a.bvh", "b.bvh"]


def test_a_rig_without_legs_is_named_as_such():
    """A rig whose bones name no feet (a sinusoidal chain) fails with what is missing, not
    with the limb guesser's advice to pass a LimbMap (which the command line cannot)."""
    path = BVH_DIR / "fairmotion_sinusoidal.bvh"
    if not path.exists():
        pytest.skip(f"needs {path} (shared data)")
    sk, m = load_bvh(path)
    with pytest.raises(ValueError, match="no legs found"):
        contact_bones(sk)
    with pytest.raises(ValueError, match="no legs found"):
        batch.cleanup_clip(sk, m)


def test_a_cut_between_takes_starts_new_plants_and_each_is_held(tmp_path):
    """Two cuts of the walk joined (the feet jump at the join, in contact on both sides):
    no plant spans the join, and each contact bone is on its point over its own frames
    right up to it, the other side's ease notwithstanding."""
    sk, m = load_bvh(CMU)
    joined = type(m)(m.pose[np.r_[100:400, 900:1200]], m.fps)
    up = estimate_up(sk, joined)
    contacts = detect_contacts(sk, joined, up_axis=up)
    around = [c for c in contacts if 290 <= c.frames[1] <= 300 or 300 <= c.frames[0] <= 310]
    assert around, "the cuts must have a contact next to the join for this test"
    r = batch.cleanup_clip(sk, joined)
    assert not [p for p in r.pins if p.frames[0] < 300 < p.frames[1]], r.pins
    assert r.converged and r.miss < 1e-5, r.miss


def _tiled_clip(folder, sk, m, frames: int):
    """A library of one clip, `long.bvh`: `m` repeated to `frames` frames."""
    folder.mkdir()
    idx = np.arange(frames) % m.num_frames
    save_bvh(folder / "long.bvh", sk, type(m)(m.pose[idx], m.fps))
    (clip,) = batch.find_clips(folder)
    return clip


def test_streaming_memory_is_the_chunk_plus_a_few_numbers_a_frame(tmp_path):
    """`Cleanup` streams a BVH file (two passes of chunks, each solved in a window of its
    own) and writes what the whole-clip path writes; its peak numpy memory grows by a few
    numbers a frame with the clip's length (the contact bones' paths, each leg's bend), where
    the whole clip's grows by every bone's rotations and positions."""
    import tracemalloc

    from jaxik.io import load_character

    sk, m = load_bvh(CMU)
    job = batch.Cleanup(chunk=512)
    peaks = {}
    for frames in (2000, 4000):
        clip = _tiled_clip(tmp_path / f"lib{frames}", sk, m, frames)
        for how in ("whole", "stream"):
            out = tmp_path / f"{how}{frames}"
            out.mkdir()
            tracemalloc.start()
            data = load_character(clip.path) if how == "whole" else job.load(clip)
            job.run_clip(data, clip, out)
            peaks[how, frames] = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        assert (tmp_path / f"stream{frames}" / "long.bvh").read_bytes() == (
            tmp_path / f"whole{frames}" / "long.bvh"
        ).read_bytes()
    per_frame = {h: (peaks[h, 4000] - peaks[h, 2000]) / 2000 for h in ("whole", "stream")}
    assert per_frame["stream"] < 400, per_frame  # bytes a frame; about 150 measured
    assert per_frame["whole"] > 10 * per_frame["stream"], per_frame


@pytest.mark.slow
def test_streamed_window_edits_hold_back_a_window_not_the_clip(tmp_path, monkeypatch):
    """With `method="edit"` a streamed clip keeps its chunks, one window of input and of
    output held back for the cross-fade, and a few numbers a frame: past the first windows
    (which fill the input's second pass, the writer's reading of its source and the held
    chunks), numpy's peak grows by under a kilobyte a frame (6.3 KB for the clip loaded
    whole). Each window's edit is replaced by a cheap one: what an edit holds is the window's,
    whatever the clip's length, and the real edits of thousands of frames would take a minute
    here. A first clip pays the one-time allocations; the two measured ones are long past the
    fill, so their difference is what grows with the clip."""
    import tracemalloc

    # internal: the window edit stubbed, to measure the streaming around it in seconds
    from jaxik.batch._cleanup import WindowEdits

    def solve(self, s, stop, pose):
        root = np.asarray(pose.root_position) + np.float32(1e-3)
        return root, np.array(pose.rotations)

    monkeypatch.setattr(WindowEdits, "solve", solve)
    sk, m = load_bvh(CMU)
    job = batch.Cleanup(chunk=128, method="edit", window=WINDOW)
    peaks = {}
    for frames in (600, 2000, 6000):
        clip = _tiled_clip(tmp_path / f"lib{frames}", sk, m, frames)
        tracemalloc.start()
        job.run_clip(job.load(clip), clip, tmp_path / f"out{frames}")
        peaks[frames] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    per_frame = (peaks[6000] - peaks[2000]) / 4000
    assert 0 < per_frame < 1000, (per_frame, peaks)


@pytest.fixture(scope="module")
def sliding_spine(tmp_path_factory):
    """A CMU walk whose LowerBack has position channels and slides: translations below the
    root, which the streamed edits must hand out with the frames they write."""
    from jaxik.pose import Motion, Pose
    from jaxik.skeleton import Skeleton

    sk, m = load_bvh(CMU)
    m = m[160:320]
    r, q = np.asarray(m.pose.root_position), np.asarray(m.pose.rotations)
    j = sk.index("LowerBack")
    t = np.repeat(np.asarray(sk.offsets)[None], len(q), 0).astype(r.dtype)
    t[:, j, 1] += 0.05 * np.sin(np.arange(len(q)) / 7.0)
    ch = list(sk.channels)
    ch[j] = ("Xposition", "Yposition", "Zposition", *ch[j])
    rig = Skeleton(sk.names, sk.parents, sk.offsets, end_sites=sk.end_sites, channels=tuple(ch))
    root = tmp_path_factory.mktemp("sliding")
    for frames in (65, 160):
        save_bvh(root / f"s{frames}.bvh", rig, Motion(Pose(r, q, t)[:frames], m.fps))
    return root


def test_streamed_window_bookkeeping_matches_the_whole_clip(sliding_spine, tmp_path, monkeypatch):
    """The streamed edit windows' bookkeeping (which frames a window reads, the cross-fade
    with the output held back, the frames written and their translations) for clips of one
    window and a frame and of several, in chunks from 1 frame to more than the clip: the
    bytes of the whole-clip path. Each window's edit is replaced by a cheap one that moves the
    frames by how far the window starts, so neighbours disagree and every cross-fade shows."""
    # internal: the window edit stubbed, to test the streaming around it in seconds
    from jaxik.batch._cleanup import WindowEdits
    from jaxik.io import iter_bvh

    starts = []

    def solve(self, s, stop, pose):
        starts.append(s)
        root = np.asarray(pose.root_position) + np.float32(1e-3 * (s + 1))
        rot = np.asarray(pose.rotations) + np.float32(1e-3 * (s + 1))
        return root, rot / np.linalg.norm(rot, axis=-1, keepdims=True)

    monkeypatch.setattr(WindowEdits, "solve", solve)
    opts = dict(method="edit", window=64, overlap=16)
    for frames, chunks in ((65, (1, 7, 17, 64, 1000)), (160, (5, 16, 17, 50, 100, 1000))):
        path = sliding_spine / f"s{frames}.bvh"
        sk, m = load_bvh(path)
        assert m.pose.translations is not None
        starts.clear()
        want = batch.cleanup_clip(sk, m, **opts)
        assert len(set(starts)) >= 2 and want.pins  # cross-faded windows
        save_bvh(tmp_path / "want.bvh", sk, want.motion)
        for chunk in chunks:
            r = batch.cleanup_stream(iter_bvh(path, chunk), tmp_path / "got.bvh", **opts)
            same = (tmp_path / "got.bvh").read_bytes() == (tmp_path / "want.bvh").read_bytes()
            assert same, (frames, chunk)
            np.testing.assert_array_equal(r.after, want.after)
    with pytest.raises(ValueError, match="method"):
        batch.cleanup_stream(iter_bvh(path, 50), tmp_path / "bad.bvh", method="bogus")


@pytest.mark.parametrize("method, chunk", [("legs", 5), ("legs", 1000), ("edit", 5)])
def test_a_stream_in_chunks_smaller_than_its_windows_margin_writes_the_same(
    library, tmp_path, method, chunk
):
    """Chunks of 5 frames (windows then span many chunks) and one chunk for the clip write
    the whole-clip path's file, with the same figures; with the window edits too (two
    windows and their cross-fade over 330 frames)."""
    from jaxik.io import iter_bvh

    root, _ = library
    sk, m = load_bvh(root / "walks" / "b.bvh")
    opts = dict(method=method, window=WINDOW) if method == "edit" else {}
    want = batch.cleanup_clip(sk, m, **opts)
    save_bvh(tmp_path / "want.bvh", sk, want.motion)
    got = tmp_path / "got.bvh"
    r = batch.cleanup_stream(iter_bvh(root / "walks" / "b.bvh", chunk), got, **opts)
    assert got.read_bytes() == (tmp_path / "want.bvh").read_bytes()
    np.testing.assert_array_equal(r.after, want.after)
    assert (r.miss, r.unreachable, r.pins) == (want.miss, want.unreachable, want.pins)
    assert (r.windows, r.converged) == (want.windows, want.converged)
    # the legs' figures, measured block by block as the stream goes, are the whole clip's,
    # and `limb_figures`' over the clip from an independent FK of the input and the output
    assert r.legs is not None and want.legs is not None
    assert r.legs.limbs == want.legs.limbs and len(r.legs.limbs) == 2
    limbs = guess_limbs(sk)
    _, out = load_bvh(got)
    ref = limb_figures(
        sk,
        np_transforms(sk, m.pose),
        np_transforms(sk, out.pose),
        np.arange(m.num_frames),
        [limbs.left_leg, limbs.right_leg],
    )
    for f, g in zip(r.legs.limbs, ref.limbs, strict=True):
        assert f.flips == g.flips and f.limb == g.limb
        # the file's 6 decimals and float32 FK against float64 numpy FK
        np.testing.assert_allclose(
            [f.speed, f.speed_input, f.demand], [g.speed, g.speed_input, g.demand], atol=2e-3
        )
    if method == "edit":
        assert r.windows == 2  # an edit per window: the cross-fade is exercised


@pytest.mark.slow
def test_a_streamed_clips_resident_memory_grows_by_a_few_hundred_bytes_a_frame(tmp_path):
    """The whole process's peak (JAX's buffers too, which tracemalloc does not see) when
    cleaning a 4,000-frame clip and then a 40,000-frame one, in chunks of 1,024: every bone's
    rotations alone, as float32, would add 608 bytes a frame on this rig."""
    import subprocess
    import sys

    sk, m = load_bvh(CMU)
    for n in (4000, 40000):
        save_bvh(tmp_path / f"c{n}.bvh", sk, type(m)(m.pose[np.arange(n) % m.num_frames], m.fps))
    code = (
        "import resource, sys, json; from pathlib import Path; from jaxik import batch; "
        "from jaxik.io import iter_bvh; t = Path(sys.argv[1]); peaks = []\n"
        "for n in (4000, 40000):\n"
        "    batch.cleanup_stream(iter_bvh(t / f'c{n}.bvh', 1024), t / f'o{n}.bvh')\n"
        "    peaks.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)\n"
        "print(json.dumps(peaks))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, check=True
    )
    peaks = json.loads(done.stdout.splitlines()[-1])
    per_frame = (peaks[1] - peaks[0]) / 36000
    assert per_frame < 600, (per_frame, peaks)  # about 370 measured
