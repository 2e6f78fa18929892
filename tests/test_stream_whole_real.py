"""`batch cleanup`'s leg solve streamed in chunks (`cleanup_stream` of `iter_bvh`) against the
whole clip (`cleanup_clip`, saved with the file as its source), on real takes: the Z-up
zombie and a stretch of the Rigify clip (metres, root channels added to its OFFSET, a knee
bent past straight), each cut to a few hundred frames with the file's own bytes. Chunk
boundaries fall inside eased plants, where a window reaching too few frames past its chunk
would change rows."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import shared_file
from jaxik import batch
from jaxik.io import iter_bvh, load_bvh, save_bvh

# file -> the frames cut from it: the zombie's first ten seconds; the Rigify clip's stretch
# with its knees locked past straight at heel strike (the root lowered there)
CLIPS = {
    "fair1_zombie_zup.bvh": (0, 300),
    "bvhtools_test3_rigify_meters.bvh": (1700, 2150),
}
CHUNKS = (37, 97)


def cut(src, dst, start: int, stop: int) -> None:
    """Rows `start .. stop` of `src` with its own bytes (numbers and line ends), as `dst`."""
    lines = src.read_bytes().splitlines(keepends=True)
    k = next(i for i, ln in enumerate(lines) if ln.strip().lower().startswith(b"frames:"))
    end = lines[k][len(lines[k].rstrip(b"\r\n")) :]
    head = [*lines[:k], b"Frames: %d" % (stop - start) + end, lines[k + 1]]
    dst.write_bytes(b"".join(head + lines[k + 2 + start : k + 2 + stop]))


def rows(path) -> list[bytes]:
    """The MOTION rows of a file, without their line ends, blank lines skipped."""
    data = path.read_bytes().replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    lines = data.split(b"\n")
    k = next(i for i, ln in enumerate(lines) if ln.strip().lower().startswith(b"frame time"))
    return [ln for ln in lines[k + 1 :] if ln.strip()]


@dataclasses.dataclass
class Case:
    path: object  # the cut take
    want: object  # `cleanup_clip`'s motion saved with the take as its source
    result: batch.CleanupResult
    changed: np.ndarray  # per frame, whether the whole clip's row is not the take's


@pytest.fixture(scope="module", params=sorted(CLIPS))
def case(request, tmp_path_factory):
    folder = tmp_path_factory.mktemp("stream_whole")
    path = folder / request.param
    cut(shared_file("bvh", request.param), path, *CLIPS[request.param])
    sk, m = load_bvh(path)
    r = batch.cleanup_clip(sk, m)
    want = folder / "want.bvh"
    save_bvh(want, sk, r.motion, source=path)
    changed = np.array([a != b for a, b in zip(rows(want), rows(path), strict=True)])
    return Case(path, want, r, changed)


@pytest.mark.slow
@pytest.mark.parametrize("chunk", CHUNKS)
def test_streamed_cleanup_writes_the_whole_clips_bytes(case, chunk, tmp_path):
    """In chunks smaller than the take, the streamed file is the whole clip's byte for byte,
    and its figures (contacts, pins, skate, reach) are the whole clip's."""
    r = case.result
    n = len(case.changed)
    # the cleanup did hold plants, and the chunks cut through frames it changed
    assert r.pins and case.changed.any()
    assert any(case.changed[b - 1] and case.changed[b] for b in range(chunk, n, chunk))
    got = tmp_path / "got.bvh"
    s = batch.cleanup_stream(iter_bvh(case.path, chunk), got)
    assert s.motion is None
    assert got.read_bytes() == case.want.read_bytes()
    assert [(c.bone, c.frames) for c in s.contacts] == [(c.bone, c.frames) for c in r.contacts]
    assert [(p.bone, p.frames) for p in s.pins] == [(p.bone, p.frames) for p in r.pins]
    np.testing.assert_array_equal([p.position for p in s.pins], [p.position for p in r.pins])
    np.testing.assert_array_equal(s.before, r.before)
    np.testing.assert_array_equal(s.after, r.after)
    assert (s.up_axis, s.height, s.unreachable) == (r.up_axis, r.height, r.unreachable)
    assert (s.converged, s.miss, s.penetration) == (r.converged, r.miss, r.penetration)


@pytest.mark.slow
def test_the_whole_clips_file_keeps_the_takes_rows_where_it_left_frames_alone(case):
    """The whole clip's file keeps the take's own row exactly where the cleanup left every
    channel of a frame as it was, and the up axis is the file's (Z for the zombie, Y for the
    Rigify clip)."""
    assert case.result.up_axis == (2 if case.path.name.startswith("fair1_zombie") else 1)
    _, m = load_bvh(case.path)
    p, q = m.pose, case.result.motion.pose
    left = np.all(np.asarray(p.rotations) == np.asarray(q.rotations), axis=(1, 2))
    left &= np.all(np.asarray(p.root_position) == np.asarray(q.root_position), axis=1)
    np.testing.assert_array_equal(~case.changed, left)


@pytest.mark.slow
def test_a_window_short_of_the_margin_changes_rows(case, tmp_path, monkeypatch):
    """The comparison above sees a window too short for its chunk: with the windows reaching
    2 frames past their chunks, some rows are not the whole clip's."""
    # internal: the windows' margin shortened, to show these takes depend on it at chunk edges
    from jaxik.batch import _stream

    monkeypatch.setattr(_stream, "window_margin", lambda ease: 2)
    got = tmp_path / "short.bvh"
    batch.cleanup_stream(iter_bvh(case.path, 97), got)
    differ = [a != b for a, b in zip(rows(got), rows(case.want), strict=True)]
    assert 0 < sum(differ) < len(differ)
