"""A long take in `batch ik` without the take in memory: scratch files for the per-frame
arrays, inputs mapped or spooled, and the clip-wide statistics (median, percentile, gap fill)
computed a chunk at a time to numpy's values, bit for bit."""

from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pytest

# internal: the scratch module's limits, lowered so small clips take the long-take paths
import jaxik.batch._scratch as scratch
from conftest import BVH_DIR
from jaxik import batch

# internal: the chunked gap fill, checked against np.interp over whole columns
from jaxik.batch._targets import fill_gaps
from jaxik.io import load_bvh, save_bvh

WALK = BVH_DIR / "cmu_cgspeed_walk_crlf.bvh"
WINDOW = 64


def test_median_and_percentile_are_numpys_a_chunk_at_a_time(monkeypatch):
    """Normal values, many ties, tiny and huge magnitudes, NaN and inf among them: the
    chunked radix selection gives `np.nanmedian` and `np.percentile` of the finite values
    exactly, for odd and even counts, and NaN where nothing counts."""
    rng = np.random.default_rng(0)
    monkeypatch.setattr(scratch, "CAP", 5)
    checked = 0
    for trial in range(120):
        n = int(rng.integers(1, 900))
        kind = trial % 4
        if kind == 0:
            x = rng.normal(size=(n, 3))
        elif kind == 1:
            x = rng.integers(0, 4, size=(n, 2)).astype(float)  # ties across the ranks
        elif kind == 2:
            x = np.abs(rng.normal(size=n)) * 10.0 ** float(rng.integers(-200, 200))
        else:
            x = -np.abs(rng.normal(size=(n, 2))) * 1e-310  # negative subnormals
        x[rng.random(x.shape) < 0.1] = np.nan
        if trial % 5 == 0:
            x[rng.random(x.shape) < 0.05] = np.inf
        monkeypatch.setattr(scratch, "CHUNK", int(rng.integers(1, 200)))
        finite = x[np.isfinite(x)]
        want_med = np.nanmedian(x) if (~np.isnan(x)).any() else np.nan
        want_p95 = np.percentile(finite, 95) if finite.size else np.nan
        np.testing.assert_array_equal(scratch.nanmedian(x), want_med)
        np.testing.assert_array_equal(scratch.percentile(x, 95), want_p95)
        checked += finite.size > scratch.CAP
    assert checked > 100  # most trials took the selection, not numpy's own call
    assert np.isnan(scratch.nanmedian(np.full(50, np.nan)))
    monkeypatch.setattr(scratch, "CAP", 0)
    for x in ([-1.0, -0.0, -0.0], [-0.0, -0.0], [-0.0, 0.0, -0.0, 5.0]):  # a zero's sign
        got, want = scratch.nanmedian(np.asarray(x)), np.nanmedian(np.asarray(x))
        assert got == want and np.signbit(got) == np.signbit(want), x


def test_scratch_arrays_are_maps_past_the_limit_and_leave_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(scratch, "LIMIT", 1000)
    small = scratch.empty((10, 3), np.float64, tmp_path)
    big = scratch.empty((100, 3), np.float64, tmp_path)
    assert not isinstance(small, np.memmap) and isinstance(big, np.memmap)
    big[:] = 7.0
    assert big.sum() == 2100.0 and list(tmp_path.iterdir()) == []  # unlinked at once
    with pytest.raises(OSError, match="cannot make a scratch file"):
        scratch.empty((100, 3), np.float64, tmp_path / "absent")


def _interp_reference(skeleton, bones, t, valid):
    """Gaps filled over whole columns with np.interp, written here independently."""
    t = t.copy()
    seen = valid.any(0)
    column = {b: k for k, b in enumerate(bones)}
    frames = np.arange(len(t))
    for k in sorted(range(len(bones)), key=lambda k: bones[k]):
        gap = ~valid[:, k]
        if not seen[k] or not gap.any():
            continue
        a = next(
            (column[a] for a in skeleton.ancestors(bones[k]) if a in column and seen[column[a]]),
            None,
        )
        base = 0.0 if a is None else t[:, a]
        rel = t[:, k] - base
        ok = valid[:, k] & (True if a is None else np.isfinite(t[:, a]).all(-1))
        for c in range(3):
            rel[gap, c] = np.interp(frames[gap], frames[ok], rel[ok, c])
        t[gap, k] = (rel + base)[gap]
    return t


@pytest.mark.parametrize("chunk", [1, 7, 64, 5000])
def test_the_chunked_gap_fill_is_np_interp_over_whole_columns(chunk, monkeypatch):
    """Random holes, a joint missing for its first and last frames, one gone for a long run
    crossing many chunks, one seen at a single frame, one never seen: every filled value is
    np.interp's over the whole column, bit for bit."""
    from jaxik.examples import default_character

    sk = default_character(2, 30.0).skeleton
    monkeypatch.setattr(scratch, "CHUNK", chunk)
    rng = np.random.default_rng(4)
    n, bones = 300, list(range(0, sk.num_bones, 2))
    t = rng.normal(size=(n, len(bones), 3)) * 10
    valid = rng.random((n, len(bones))) > 0.15
    valid[:40, 1] = valid[-25:, 2] = False
    valid[30:260, 3] = False
    valid[:, 4] = False
    valid[150, 4] = True
    valid[:, 5] = False
    t[~valid] = np.nan
    want = _interp_reference(sk, bones, t, valid)
    got = fill_gaps(sk, bones, t.copy(), valid)
    np.testing.assert_array_equal(got, want)
    assert np.isnan(got[:, 5]).all() and np.isfinite(got[:, :5]).all()


@pytest.fixture(scope="module")
def walk():
    if not WALK.exists():
        pytest.skip(f"shared data file {WALK} is absent")
    sk, m = load_bvh(WALK)
    m = m[:150]
    pos = np.asarray(batch.fk_frames(sk, m.pose)[0], np.float64)
    return sk, m, pos


@pytest.fixture(scope="module")
def sources(walk, tmp_path_factory):
    """One gappy noisy take in every input layout: a stored float64 `.npz`, a compressed
    float32 one, one array per joint, a CSV with a time column, and a BVH."""
    sk, m, pos = walk
    rng = np.random.default_rng(1)
    p = pos + rng.normal(size=pos.shape) * 0.2
    miss = rng.random(p.shape[:2]) < 0.05
    miss[20:120, 5] = miss[:30, 9] = miss[-40:, 12] = True
    p[miss] = np.nan
    p /= 100.0  # metres: the scale is found ("auto")
    root = tmp_path_factory.mktemp("sources")
    names = np.asarray(sk.names)
    np.savez(root / "stored.npz", positions=p, names=names, fps=m.fps)
    np.savez_compressed(root / "packed.npz", positions=p.astype(np.float32), names=names)
    np.savez(root / "joints.npz", **{n: p[:, k] for k, n in enumerate(sk.names)})
    rows = ["time," + ",".join(f"{n}.{a}" for n in sk.names for a in "xyz")]
    for k, row in enumerate(p.reshape(len(p), -1)):
        cells = ("" if np.isnan(v) else repr(float(v)) for v in row)
        rows.append(f"{k / m.fps!r}," + ",".join(cells))
    (root / "take.csv").write_text("\n".join(rows) + "\n")
    save_bvh(root / "rig.bvh", sk, m)
    return root


def _outputs(out):
    index = json.loads((out / "index.json").read_text())["clips"]
    # every figure but whether the window's program compiled here (the first run's did)
    motions = {
        c["clip"]: [{k: v for k, v in e.items() if k != "windows_compiled"} for e in c["motions"]]
        for c in index
    }
    files = {
        f.name: f.read_bytes() if f.suffix == ".bvh" else dict(np.load(f))
        for f in sorted(out.iterdir())
        if f.name.endswith((".bvh", ".residuals.npz"))
    }
    return motions, files


def test_a_long_takes_paths_write_what_memory_does(walk, sources, tmp_path, monkeypatch):
    """Every input layout fitted with every per-frame array in a scratch file, passes of 37
    frames and the selection's statistics: the same BVH bytes, residuals and index figures as
    the fit in memory; the inputs come back as maps of scratch files; no scratch file is left
    beside the outputs."""
    sk, m, _ = walk
    job = batch.IK(sk, window=WINDOW, scale="auto")
    batch.run(job, sources, tmp_path / "memory")
    want_motions, want_files = _outputs(tmp_path / "memory")
    monkeypatch.setattr(scratch, "LIMIT", 0)
    monkeypatch.setattr(scratch, "CHUNK", 37)
    monkeypatch.setattr(scratch, "CAP", 20)
    for name in ("stored.npz", "packed.npz", "joints.npz", "take.csv", "rig.bvh"):
        (traj,) = batch.read_trajectories(sources / name, tmp_path).values()
        assert isinstance(traj.positions, np.memmap), name
    summary = batch.run(job, sources, tmp_path / "maps")
    assert summary.done == 5 and not summary.failed
    got_motions, got_files = _outputs(tmp_path / "maps")
    assert got_motions == want_motions
    assert want_motions["take.csv"][0]["frames"] == m.num_frames
    assert set(got_files) == set(want_files) and len(got_files) == 10
    for name, want in want_files.items():
        if isinstance(want, bytes):
            assert got_files[name] == want, name
        else:
            for key, value in want.items():
                np.testing.assert_array_equal(got_files[name][key], value, err_msg=name)
    leftovers = [p.name for p in (tmp_path / "maps").rglob(".jaxik-scratch*")]
    assert leftovers == []


def test_a_long_takes_memory_does_not_grow_with_its_frames(walk, tmp_path, monkeypatch):
    """`run_clip` from a stored `.npz`, with the long-take paths: numpy's peak grows by less
    than a float a joint and frame from 128 to 512 frames (in memory it is about 7.7)."""
    sk, _, pos = walk
    monkeypatch.setattr(scratch, "LIMIT", 0)
    monkeypatch.setattr(scratch, "CHUNK", 64)
    monkeypatch.setattr(scratch, "CAP", 64)
    job = batch.IK(sk, window=WINDOW)
    rng = np.random.default_rng(3)
    peaks = {}
    for n in (128, 128, 512):  # the first run warms up
        p = pos[np.arange(n) % len(pos)] + rng.normal(size=(n, *pos.shape[1:])) * 1e-3
        p[rng.random(p.shape[:2]) < 0.05] = np.nan
        path = tmp_path / f"x{n}.npz"
        np.savez(path, positions=p, names=np.asarray(sk.names), fps=30.0)
        del p
        clip = batch.Clip(path, path.name, 0)
        tracemalloc.start()
        job.run_clip(job.load(clip), clip, tmp_path / f"out{n}")
        peaks[n] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    per_frame = (peaks[512] - peaks[128]) / 384
    assert per_frame < 8 * sk.num_bones, (per_frame, peaks)


def test_a_large_npz_is_read_as_np_load_reads_it_and_its_damage_named(tmp_path, monkeypatch):
    """Past the limit, a `.npz` with a member that is not an array and a folder entry reads
    the arrays `np.load` reads; a member cut short or with a flipped byte is refused naming
    the file, as the small path refuses it."""
    import zipfile

    rng = np.random.default_rng(6)
    pos = rng.normal(size=(40, 2, 3))
    np.savez(tmp_path / "a.npz", positions=pos, names=np.asarray(["Hips", "Head"]))
    np.savez(tmp_path / "j.npz", Hips=pos[:, 0], Head=pos[:, 1])
    for name in ("a.npz", "j.npz"):
        with zipfile.ZipFile(tmp_path / name, "a") as zf:
            zf.writestr("notes.json", '{"a": 1}')
            zf.writestr("extra/", "")
    for limit in (1 << 40, 0):  # read whole, then streamed
        monkeypatch.setattr(scratch, "LIMIT", limit)
        for name in ("a.npz", "j.npz"):
            (got,) = batch.read_trajectories(tmp_path / name, tmp_path).values()
            assert isinstance(got.positions, np.memmap) == (limit == 0)
            assert got.names == ("Hips", "Head")
            np.testing.assert_array_equal(got.positions, pos)
    raw = (tmp_path / "a.npz").read_bytes()
    at = raw.index(pos.tobytes()[:64]) + 100
    flipped = bytearray(raw)
    flipped[at] ^= 0xFF
    (tmp_path / "flipped.npz").write_bytes(bytes(flipped))
    with zipfile.ZipFile(tmp_path / "short.npz", "w") as zf:
        with zf.open("positions.npy", "w") as m:
            scratch.write_npy_header(m, (41, 2, 3), "<f8")  # one frame more than it holds
            m.write(pos.tobytes())
        zf.writestr("names.npy", b"")
    for name, why in (("flipped.npz", "CRC"), ("short.npz", "ends within its array")):
        with pytest.raises(ValueError, match=rf"{name}: not a readable .npz.*{why}"):
            batch.read_trajectories(tmp_path / name, tmp_path)


def test_a_scratch_file_that_cannot_be_made_names_the_input_and_the_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(scratch, "LIMIT", 0)
    pos = np.zeros((10, 1, 3))
    np.savez(tmp_path / "a.npz", positions=pos, names=np.asarray(["Hips"]))
    (tmp_path / "a.csv").write_text("Hips.x,Hips.y,Hips.z\n" + "1,2,3\n" * 10)
    for name in ("a.npz", "a.csv"):
        with pytest.raises(scratch.ScratchError) as err:
            batch.read_trajectories(tmp_path / name, tmp_path / "absent")
        message = str(err.value)
        assert message.startswith(str(tmp_path / name)) and "absent" in message, message
        assert "cannot make a scratch file" in message


def test_run_clip_makes_its_output_folder_before_its_scratch_files(
    walk, sources, tmp_path, monkeypatch
):
    sk, m, _ = walk
    monkeypatch.setattr(scratch, "LIMIT", 0)
    job = batch.IK(sk, window=WINDOW, scale="auto")
    clip = batch.Clip(sources / "take.csv", "take.csv", 0)
    out = job.run_clip(job.load(clip), clip, tmp_path / "fresh" / "out")
    assert out.frames == m.num_frames and (tmp_path / "fresh" / "out" / "take.csv.bvh").exists()


def test_a_full_disk_is_an_error_when_the_scratch_file_is_made(tmp_path, monkeypatch):
    """The file's room is reserved when it is made (`posix_fallocate`): no room is a
    `ScratchError` then, not a bus error when the map is written later."""
    import errno
    import os

    if not hasattr(os, "posix_fallocate"):
        pytest.skip("this system cannot reserve a file's room")

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(scratch, "LIMIT", 0)
    monkeypatch.setattr(os, "posix_fallocate", full)
    with pytest.raises(scratch.ScratchError, match=rf"1 MiB in {tmp_path}: No space left"):
        scratch.empty((1 << 17,), np.float64, tmp_path)
    assert list(tmp_path.iterdir()) == []
