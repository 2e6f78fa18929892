"""A BVH file written back from the file it was read from keeps that file's own MOTION rows,
byte for byte, wherever a frame is still the file's (`save_bvh(..., source=)`,
`BVHWriter(source=)`): every row of a clip saved unedited, whatever the file's number
formatting, line ends and root mode; exactly the frames an edit leaves alone, the others read
back as the edited motion; `jaxik edit` and `jaxik convert`; `batch cleanup` streamed and
whole; the studio's export; and a source of another rig refused."""

from __future__ import annotations

import re

import numpy as np
import pytest

from conftest import shared_file
from jaxik import batch
from jaxik.cli import main
from jaxik.demo import reach_target
from jaxik.editing import Reach, edit
from jaxik.ground import estimate_up
from jaxik.io import BVHWriter, iter_bvh, load_bvh, save_bvh
from jaxik.pose import Motion, Pose
from jaxik.skeleton import Skeleton
from jaxik.solvers import guess_limbs

WALK = "cmu_cgspeed_walk_crlf.bvh"
FILES = [
    (WALK, "replace"),  # mixed CRLF and LF line ends, zeros written "0"
    ("rokoko_jesse_dance.bvh", "replace"),  # 4 decimals, a root OFFSET, unwrapped angles
    ("bvhtools_test3_rigify_meters.bvh", "add"),  # metres, root channels added to the OFFSET
    ("biovision_example_bvhio.bvh", "replace"),  # 2 decimals, tabs, leading spaces
    ("fairmotion_sinusoidal.bvh", "replace"),  # a leading tab, one decimal
]


def rows(path) -> list[bytes]:
    """The MOTION rows of a file, as bytes without their line ends (CRLF, CR or LF: the
    writer ends every line with LF), blank lines skipped."""
    data = path.read_bytes().replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    lines = data.split(b"\n")
    k = next(i for i, ln in enumerate(lines) if ln.strip().lower().startswith(b"frame time"))
    return [ln for ln in lines[k + 1 :] if ln.strip()]


def same_rows(a, b) -> np.ndarray:
    """Per frame, whether two files' MOTION rows are the same bytes."""
    ra, rb = rows(a), rows(b)
    assert len(ra) == len(rb)
    return np.array([x == y for x, y in zip(ra, rb, strict=True)])


def unchanged(before: Motion, after: Motion) -> np.ndarray:
    """Per frame, whether every channel of `after` is exactly `before`'s (as `EditReport`)."""
    p, q = before.pose, after.pose
    same = np.all(np.asarray(p.rotations) == np.asarray(q.rotations), axis=(1, 2))
    return same & np.all(np.asarray(p.root_position) == np.asarray(q.root_position), axis=1)


def cut(src, dst, frames: int) -> None:
    """The first `frames` rows of `src`, its own bytes (numbers and line ends), as `dst`."""
    lines = src.read_bytes().splitlines(keepends=True)
    k = next(i for i, ln in enumerate(lines) if ln.strip().lower().startswith(b"frames:"))
    end = lines[k][len(lines[k].rstrip(b"\r\n")) :]
    lines[k] = b"Frames: %d" % frames + end
    dst.write_bytes(b"".join(lines[: k + 2 + frames]))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("name, root_offset", FILES)
def test_a_clip_saved_with_its_source_keeps_every_row(tmp_path, name, root_offset, dtype):
    """Loaded and saved back unedited, in float64 or float32 (`jaxik edit` without x64):
    every row is the file's, and the file reads back as the motion exactly. Without the
    source the rows are the writer's own, not the file's."""
    src = shared_file("bvh", name)
    sk, m = load_bvh(src, root_offset=root_offset)
    m = Motion(m.pose.astype(dtype), m.fps)
    out = tmp_path / "out.bvh"
    assert save_bvh(out, sk, m, root_offset=root_offset, source=src) == m.num_frames
    assert rows(out) == rows(src)
    assert b"\r" not in out.read_bytes()
    _, back = load_bvh(out, root_offset=root_offset)
    for a, b in (
        (m.pose.root_position, back.pose.root_position),
        (m.pose.rotations, back.pose.rotations),
    ):
        np.testing.assert_array_equal(np.asarray(b).astype(dtype), np.asarray(a))
    assert save_bvh(tmp_path / "plain.bvh", sk, m, root_offset=root_offset) == 0
    assert rows(tmp_path / "plain.bvh") != rows(src)


def test_the_streamed_writer_keeps_the_same_rows_in_any_chunks(tmp_path):
    """Frames 100..139 and 300 changed: every other row is the file's, and `BVHWriter` with the
    source, in chunks of 1 to the whole clip against source chunks of 5 to 1,000, writes
    `save_bvh`'s bytes and counts the same rows kept."""
    src = shared_file("bvh", WALK)
    sk, m = load_bvh(src)
    n = m.num_frames
    r, q = np.array(m.pose.root_position), np.array(m.pose.rotations)
    q[100:140] = q[200:240]
    r[300] = r[301]
    changed = Motion(Pose(r, q), m.fps)
    want = tmp_path / "want.bvh"
    kept = save_bvh(want, sk, changed, source=src)
    same = same_rows(want, src)
    assert kept == same.sum() == n - 41
    assert not same[100:140].any() and not same[300] and same[:100].all() and same[140:300].all()
    got = tmp_path / "got.bvh"
    for chunk, source_chunk in ((1, 50), (7, 1000), (64, 5), (n, 97)):
        with BVHWriter(got, sk, n, m.fps, source=iter_bvh(src, source_chunk)) as w:
            for a in range(0, n, chunk):
                w.write(changed.pose[a : a + chunk])
        assert w.kept == kept and got.read_bytes() == want.read_bytes(), chunk


def test_the_streamed_writer_reads_its_source_in_step_not_whole(tmp_path):
    """A take of 4,000 frames and one of 12,000, each read and written back with itself as
    the source in chunks of 256: numpy's peak grows by under 100 bytes a frame (about 5
    measured; a source held whole adds some 2,800, its rows' text and numbers)."""
    import tracemalloc

    sk, m = load_bvh(shared_file("bvh", WALK))
    peaks = {}
    for n in (4000, 12000):
        path = tmp_path / f"take{n}.bvh"
        save_bvh(path, sk, Motion(m.pose[np.arange(n) % m.num_frames], m.fps))
        chunks = iter_bvh(path, 256)
        tracemalloc.start()
        with BVHWriter(tmp_path / "out.bvh", sk, n, m.fps, source=iter_bvh(path, 256)) as w:
            for pose in chunks:
                w.write(pose)
        peaks[n] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert w.kept == n
        assert (tmp_path / "out.bvh").read_bytes() == path.read_bytes()
    per_frame = (peaks[12000] - peaks[4000]) / 8000
    assert per_frame < 100, (per_frame, peaks)


@pytest.fixture(scope="module")
def walk_reach():
    """The right hand's reach at mid-clip on the CMU walk, as `jaxik edit --reach` does it."""
    src = shared_file("bvh", WALK)
    sk, m = load_bvh(src)
    hand = sk.names[sk.index(guess_limbs(sk).right_arm[-1])]
    f = m.num_frames // 2
    target = tuple(round(float(v), 3) for v in reach_target(sk, m, hand, f))
    result = edit(sk, m, [Reach(hand, f, target)], up_axis=estimate_up(sk, m))
    assert result.report.converged
    return src, sk, m, hand, f, target, result


def test_an_edit_keeps_the_rows_of_exactly_the_frames_it_leaves(walk_reach, tmp_path):
    """The rows that are the input's are the frames `EditReport.unchanged_frames` counts,
    and read back as them bit for bit; the others read back as the edited motion within what
    6 decimals hold (5e-7 of a unit, 5e-7 of a degree per Euler angle)."""
    src, sk, m, _, _, _, result = walk_reach
    n, rep = m.num_frames, result.report
    out = tmp_path / "edited.bvh"
    kept = save_bvh(out, sk, result.motion, source=src)
    same = same_rows(out, src)
    assert 0 < rep.unchanged_frames < n
    assert kept == same.sum() == rep.unchanged_frames
    np.testing.assert_array_equal(same, unchanged(m, result.motion))
    _, back = load_bvh(out)
    r0, r1 = np.asarray(result.motion.pose.root_position), np.asarray(back.pose.root_position)
    q0, q1 = np.asarray(result.motion.pose.rotations), np.asarray(back.pose.rotations)
    np.testing.assert_array_equal(r1[same], r0[same])
    np.testing.assert_array_equal(q1[same], q0[same])
    assert np.abs(r1[~same] - r0[~same]).max() <= 5.01e-7
    # the angle between unit quaternions up to sign, from |q0 - q1| = 2 sin(angle / 4)
    gap = np.minimum(np.linalg.norm(q1 - q0, axis=-1), np.linalg.norm(q1 + q0, axis=-1))
    angle = np.rad2deg(4 * np.arcsin(gap[~same] / 2))
    assert 0 < angle.max() <= 3 * 5.01e-7


def test_the_edit_and_convert_commands_keep_the_inputs_rows(walk_reach, tmp_path, capsys):
    """`jaxik edit` (the same reach, so nothing compiles) says how many rows it kept: as many
    as the frames it left unchanged, and its file is the Python edit's saved with the
    source. `jaxik convert` of the unedited clip keeps every row."""
    src, sk, m, hand, f, target, result = walk_reach
    n = m.num_frames
    out = tmp_path / "cli.bvh"
    x, y, z = target
    capsys.readouterr()
    assert main(["edit", str(src), "-o", str(out), "--reach", f"{hand}@{f}={x!r},{y!r},{z!r}"]) == 0
    text = capsys.readouterr().out
    left = int(re.search(r"frames the edit leaves exactly unchanged: (\d+) of", text)[1])
    kept = re.search(r"MOTION rows kept as in (.+): (\d+) of (\d+)", text)
    assert kept[1] == str(src) and int(kept[3]) == n
    assert same_rows(out, src).sum() == left == int(kept[2]) == result.report.unchanged_frames
    save_bvh(tmp_path / "api.bvh", sk, result.motion, source=src)
    assert out.read_bytes() == (tmp_path / "api.bvh").read_bytes()

    converted = tmp_path / "converted.bvh"
    assert main(["convert", str(src), str(converted)]) == 0
    assert f"MOTION rows kept as in {src}: {n} of {n}" in capsys.readouterr().out
    assert rows(converted) == rows(src)


@pytest.fixture(scope="module")
def own_rows(tmp_path_factory):
    """A library of one clip: 300 frames cut from the CMU walk with the file's own bytes."""
    root = tmp_path_factory.mktemp("own_rows")
    cut(shared_file("bvh", WALK), root / "walk.bvh", 300)
    return root


def test_batch_cleanup_streamed_and_whole_write_one_file_keeping_untouched_rows(own_rows, tmp_path):
    """The leg solve: `cleanup_clip` saved with the clip as source, `cleanup_stream` in
    chunks of 97 and of the whole clip, and `batch.run` write the same bytes, whose rows are
    the input's exactly where the cleanup left a frame alone."""
    path = own_rows / "walk.bvh"
    sk, m = load_bvh(path)
    r = batch.cleanup_clip(sk, m)
    want = tmp_path / "want.bvh"
    kept = save_bvh(want, sk, r.motion, source=path)
    same = same_rows(want, path)
    assert 0 < kept < m.num_frames and kept == same.sum()
    np.testing.assert_array_equal(same, unchanged(m, r.motion))
    for chunk in (97, 1000):
        batch.cleanup_stream(iter_bvh(path, chunk), tmp_path / "got.bvh")
        assert (tmp_path / "got.bvh").read_bytes() == want.read_bytes(), chunk
    summary = batch.run(batch.Cleanup(chunk=97), own_rows, tmp_path / "out")
    assert summary.done == 1 and not summary.failed
    assert (tmp_path / "out" / "walk.bvh").read_bytes() == want.read_bytes()


def test_streamed_window_edits_keep_the_rows_of_frames_left_alone(own_rows, tmp_path, monkeypatch):
    """The window edits' streamed writing, each window's edit replaced by a cheap one that
    moves ten of its frames: the streamed file in chunks of 7 and of the clip is the whole
    clip's saved with its source, and keeps the rows of the frames no window moved."""
    # internal: the window edit stubbed, to test the streamed writing around it in seconds
    from jaxik.batch._cleanup import WindowEdits

    def solve(self, s, stop, pose):
        root, rot = np.array(pose.root_position), np.array(pose.rotations)
        root[10:20] += root.dtype.type(1.0)
        return root, rot

    monkeypatch.setattr(WindowEdits, "solve", solve)
    path = own_rows / "walk.bvh"
    sk, m = load_bvh(path)
    opts = dict(method="edit", window=64, overlap=16)
    want_r = batch.cleanup_clip(sk, m, **opts)
    want = tmp_path / "want.bvh"
    kept = save_bvh(want, sk, want_r.motion, source=path)
    same = same_rows(want, path)
    assert 0 < kept < m.num_frames and kept == same.sum()
    np.testing.assert_array_equal(same, unchanged(m, want_r.motion))
    for chunk in (7, 1000):
        batch.cleanup_stream(iter_bvh(path, chunk), tmp_path / "got.bvh", **opts)
        assert (tmp_path / "got.bvh").read_bytes() == want.read_bytes(), chunk


def test_the_studios_bvh_export_keeps_the_rows_of_the_file_it_opened(tmp_path, monkeypatch):
    """A document opened from a BVH file (float32) exports every row as the file has it. An
    upload is known by its bare name: where that names another rig's file, the export is
    written from the motion, as without a source."""
    from jaxik.studio import Document, export, read_character, read_upload

    src = shared_file("bvh", WALK)
    doc = Document(read_character(src), str(src))
    (path,) = export(doc, "bvh", tmp_path / "out", "walk")
    assert rows(path) == rows(src)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "walk.bvh").write_bytes(shared_file("bvh", "rokoko_jesse_dance.bvh").read_bytes())
    read_upload(doc, "open", "walk.bvh", src.read_bytes())
    assert doc.source == "walk.bvh"
    (path,) = export(doc, "bvh", tmp_path / "out", "upload")
    save_bvh(tmp_path / "plain.bvh", doc.skeleton, doc.motion)
    assert path.read_bytes() == (tmp_path / "plain.bvh").read_bytes()


def test_a_source_of_another_rig_is_refused_and_nothing_is_written(tmp_path):
    """Another rig's file (other bones; or, for a skeleton without `channels`, another
    rotation order than the default written) raises a ValueError naming it, from `save_bvh`,
    from `BVHWriter` when created or at its first chunk, and no file is written. The same rig
    read with the other root mode lends no row: its rows, read as the file written will be,
    are not the motion's frames (the root OFFSET is not zero), so the file is the one written
    without a source."""
    walk, dance = shared_file("bvh", WALK), shared_file("bvh", "rokoko_jesse_dance.bvh")
    sk, m = load_bvh(walk)
    out = tmp_path / "out.bvh"
    with pytest.raises(ValueError, match=f"source {re.escape(str(dance))} is another rig"):
        save_bvh(out, sk, m, source=dance)
    with pytest.raises(ValueError, match="another rig .bone names differ"):
        BVHWriter(out, sk, m.num_frames, m.fps, source=iter_bvh(dance))
    dsk, dm = load_bvh(dance)
    bare = Skeleton(dsk.names, dsk.parents, dsk.offsets, end_sites=dsk.end_sites)
    with pytest.raises(ValueError, match="channels differ: bone 0 .'Hips'. has"):
        save_bvh(out, bare, dm, source=dance)
    with pytest.raises(ValueError, match="channels differ"):
        with BVHWriter(out, bare, dm.num_frames, dm.fps, source=dance) as w:
            w.write(dm.pose[:10])
    with pytest.raises(TypeError, match="BVH file's path or a BVHChunks"):
        save_bvh(out, sk, m, source=(sk, m))
    assert not out.exists()
    assert np.abs(np.asarray(dsk.offsets)[0]).max() > 0
    assert save_bvh(out, dsk, dm, root_offset="add", source=dance) == 0
    save_bvh(tmp_path / "plain.bvh", dsk, dm, root_offset="add")
    assert out.read_bytes() == (tmp_path / "plain.bvh").read_bytes()
