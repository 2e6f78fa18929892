"""`jaxik.batch.Cleanup` / `jaxik batch cleanup` on a library cut from the shared walks: skate
measured here from FK of the files written, frames outside the holds against the input, the
batch against the single-clip function, a corrupted file, and the compilations."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from conftest import BVH_DIR
from jaxik import batch, detect_contacts, fk
from jaxik.cli import main
from jaxik.ground import estimate_up
from jaxik.io import load_bvh, save_bvh

CMU = BVH_DIR / "cmu_01_01.bvh"
CRLF = BVH_DIR / "cmu_cgspeed_walk_crlf.bvh"
pytestmark = pytest.mark.skipif(
    not (CMU.exists() and CRLF.exists()), reason=f"needs {CMU} and {CRLF} (shared data)"
)
WINDOW = 256  # small windows so a clip spans several (and their cross-fades)
OPTIONS = dict(window=WINDOW)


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


@pytest.fixture(scope="module")
def first_run(library, tmp_path_factory):
    root, _ = library
    out = tmp_path_factory.mktemp("out")
    before = batch.compilations()
    summary = batch.run(batch.Cleanup(**OPTIONS), root, out)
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
    """Contacts found on the input by `jaxik.detect_contacts`; travel measured here on FK of
    the input and of the written file; the manifest's figures agree with it."""
    root, lengths = library
    out, summary, _ = first_run
    index = {c["clip"]: c for c in json.loads((out / "index.json").read_text())["clips"]}
    for rel in lengths:
        sk, m = load_bvh(root / rel)
        _, cleaned = load_bvh(out / rel)
        up = estimate_up(sk, m)
        contacts = detect_contacts(sk, m)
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
        np.testing.assert_allclose(line["skate_after"], after.sum(), rtol=2e-2)
    total_before = sum(index[r]["motions"][0]["skate_before_heights"] for r in lengths)
    assert summary.metrics["skate before (heights)"] == pytest.approx(total_before, rel=1e-5)
    assert summary.metrics["skate after (heights)"] < 0.2 * total_before


@pytest.fixture(scope="module")
def single(library):
    """The single-clip function on each clip, as loaded from the library."""
    root, lengths = library
    out = {}
    for rel in lengths:
        sk, m = load_bvh(root / rel)
        out[rel] = (sk, m, batch.cleanup_clip(sk, m, **OPTIONS))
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


def test_the_batch_writes_what_the_single_clip_function_gives(library, first_run, single, tmp_path):
    out, _, _ = first_run
    for rel, (sk, _, r) in single.items():
        save_bvh(tmp_path / "one.bvh", sk, r.motion)
        assert (tmp_path / "one.bvh").read_bytes() == (out / rel).read_bytes(), rel
        assert r.converged, rel


def test_contacts_from_given_positions_equal_those_from_the_motion(library):
    """`detect_contacts(..., positions=)` (what the job calls, with the chunked FK's
    positions) finds the same contacts as from the motion alone."""
    root, lengths = library
    for rel in lengths:
        sk, m = load_bvh(root / rel)
        up = estimate_up(sk, m)
        mine = detect_contacts(sk, m, up_axis=up, positions=_positions(sk, m))
        assert mine == detect_contacts(sk, m, up_axis=up), rel
    with pytest.raises(ValueError, match="positions have 3 frames"):
        detect_contacts(sk, m, up_axis=up, positions=_positions(sk, m)[:3])


def test_compilations_are_one_set_per_rig_whatever_the_clip_lengths(library, first_run):
    """Two rigs (the CMU cuts and the other scale of the cgspeed walk, whose IK compiles
    for its own length scale): one window edit compiled for each, however many windows and
    clips; a further library of new lengths compiles nothing."""
    root, _ = library
    out, summary, _ = first_run
    assert summary.programs <= 2, summary.text()
    sk, m = load_bvh(CMU)
    again = root.parent / (root.name + "-lengths")
    again.mkdir()
    for k, (a, n) in enumerate([(120, 280), (200, 450), (130, 700)]):
        save_bvh(again / f"c{k}.bvh", sk, m[a : a + n])
    before = batch.compilations()
    s = batch.run(batch.Cleanup(**OPTIONS), again, again.parent / (again.name + "-out"))
    assert s.done == 3 and s.programs == 0, s.text()
    # file reading may compile a few small programs of its own; the edits none
    assert batch.compilations() - before <= 6, s.text()


def test_resume_and_command_line(library, first_run, tmp_path, capsys):
    root, lengths = library
    out, _, _ = first_run
    again = batch.run(batch.Cleanup(**OPTIONS), root, out, resume=True)
    assert again.done == 0 and again.skipped == len(lengths)
    cli = tmp_path / "cli"
    code = main(["batch", "cleanup", str(root), str(cli), "--window", str(WINDOW)])
    assert code == 1  # the broken file
    text = capsys.readouterr().out
    assert "failed: broken.bvh" in text and f"{len(lengths)} done" in text
    assert "skate after (heights)" in text
    for rel in lengths:
        assert (cli / rel).read_bytes() == (out / rel).read_bytes()
    assert main(["batch", "cleanup", str(root), str(cli), "--window", "8"]) == 2
    assert "window" in capsys.readouterr().err
