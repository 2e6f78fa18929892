"""A batch run's outputs are on disk before the manifest records them (one fsync per output
and folder, off the clips' path), and the BVH reader's one parse per header text gives what a
parse of each file gives."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from jaxik import batch
from jaxik.io import BVHError, iter_bvh, load_bvh, save_bvh
from jaxik.pose import Motion, Pose
from jaxik.skeleton import Skeleton

SKELETON = Skeleton(["hips", "knee", "foot"], [-1, 0, 1], [[0, 1, 0], [0, -0.5, 0], [0, -0.5, 0]])


def _clip(frames: int, seed: int) -> Motion:
    rng = np.random.default_rng(seed)
    rot = rng.normal(size=(frames, 3, 4))
    rot /= np.linalg.norm(rot, axis=-1, keepdims=True)
    return Motion(Pose(rng.normal(size=(frames, 3)), rot), 30.0)


class Resave:
    """Each BVH clip saved again (`save_bvh`, an atomic write): compiles nothing."""

    name = "resave"
    suffixes = (".bvh",)

    def load(self, clip):
        return load_bvh(clip.path)

    def run_clip(self, data, clip, out_dir):
        rel = clip.rel + ".out.bvh"
        (Path(out_dir) / rel).parent.mkdir(parents=True, exist_ok=True)
        save_bvh(Path(out_dir) / rel, *data)
        return batch.Outcome([rel], data[1].num_frames)


def test_each_output_is_synced_before_its_clip_is_journalled(tmp_path, monkeypatch):
    lib, out = tmp_path / "lib", tmp_path / "out"
    (lib / "sub").mkdir(parents=True)
    for k in range(4):
        save_bvh(lib / ("sub" if k % 2 else "") / f"c{k}.bvh", SKELETON, _clip(5 + k, k))
    journal = out / "manifest.journal"
    synced: list[tuple[str, bytes]] = []  # (path, the journal when it was synced)
    real = os.fsync

    def fsync(fd):
        name = os.readlink(f"/proc/self/fd/{fd}")
        synced.append((name, journal.read_bytes() if journal.exists() else b""))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    s = batch.run(Resave(), lib, out, progress=False)
    assert s.done == 4 and not s.failed
    for k in range(4):
        clip = ("sub/" if k % 2 else "") + f"c{k}.bvh"
        output = str((out / (clip + ".out.bvh")).resolve())
        seen = [before for name, before in synced if name == output]
        # synced once, under its own name (not the temporary file's), before its clip was
        # journalled; then its folder
        assert len(seen) == 1, (clip, [name for name, _ in synced])
        assert f'"clip": "{clip}"'.encode() not in seen[0]
        folder = str(Path(output).parent)
        after = [before for name, before in synced if name == folder]
        assert any(f'"clip": "{clip}"'.encode() not in j for j in after), clip
    entries = batch.Manifest(out, "resave").entries
    assert sorted(entries) == sorted(("sub/" if k % 2 else "") + f"c{k}.bvh" for k in range(4))
    # an output's temporary file has no fsync of its own
    assert not any(".out.bvh." in name and name.endswith(".tmp") for name, _ in synced)


def test_a_header_seen_before_gives_the_rig_of_a_parse(tmp_path):
    a, b, c = tmp_path / "a.bvh", tmp_path / "b.bvh", tmp_path / "c.bvh"
    save_bvh(a, SKELETON, _clip(4, 0))
    save_bvh(b, SKELETON, _clip(7, 1))
    other = Skeleton(SKELETON.names, SKELETON.parents, np.asarray(SKELETON.offsets) * 2)
    save_bvh(c, other, _clip(4, 2))
    first, second, third = iter_bvh(a), iter_bvh(b), iter_bvh(c)
    assert second.skeleton is first.skeleton  # one header text, one rig
    assert third.skeleton is not first.skeleton
    np.testing.assert_array_equal(third.skeleton.offsets, np.asarray(other.offsets))
    for path, chunks in ((a, first), (b, second), (c, third)):
        sk, m = load_bvh(path)
        assert chunks.num_frames == m.num_frames
        rows = np.concatenate([p.rotations for p in chunks])
        np.testing.assert_array_equal(rows, np.asarray(m.pose.rotations))
        np.testing.assert_array_equal(np.asarray(sk.offsets), np.asarray(chunks.skeleton.offsets))


def test_a_known_header_still_checks_what_follows_it(tmp_path):
    good, bad = tmp_path / "good.bvh", tmp_path / "bad.bvh"
    save_bvh(good, SKELETON, _clip(3, 0))
    text = good.read_text()
    iter_bvh(good)
    head, _, motion = text.partition("MOTION\n")
    bad.write_text(head + "MOTION\nFrames: x\n" + motion.split("\n", 1)[1])
    with pytest.raises(BVHError, match="bad.bvh.*expected an integer frame count"):
        iter_bvh(bad)
