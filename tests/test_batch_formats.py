"""`.ikf` and glTF files through `batch fk`, `batch cleanup` and as `batch ik`'s source: read
chunk by chunk (`jaxik.io.ikf.iter_ikf`, `jaxik.io.gltf.iter_gltf`), with the results of the
file loaded whole; bad files named."""

from __future__ import annotations

import json
import struct
import tracemalloc

import numpy as np
import pytest

from conftest import BVH_DIR, GLTF_DIR
from jaxik import batch
from jaxik.io import load_bvh, load_character
from jaxik.io.ikf import iter_ikf, save_ikf
from jaxik.skeleton import Skeleton

CMU = BVH_DIR / "cmu_01_01.bvh"
pytestmark = pytest.mark.skipif(not CMU.exists(), reason=f"needs {CMU} (shared data)")
CHUNK = 97  # the files are read in chunks this small, so a clip spans several


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    """A walk in float32, the same walk in float64 from a left-handed file, a skeleton with
    no keys, and a file with a NaN rotation in its 200th key."""
    root = tmp_path_factory.mktemp("ikf")
    sk, m = load_bvh(CMU)
    sk = Skeleton(sk.names, sk.parents, np.asarray(sk.offsets, np.float32), end_sites=sk.end_sites)
    m = type(m)(m.pose.astype(np.float32), m.fps)
    save_ikf(root / "walk.ikf", sk, m[100:700], animation_name="walk")
    sk64 = Skeleton(
        sk.names, sk.parents, np.asarray(sk.offsets, np.float64), end_sites=sk.end_sites
    )
    p = save_ikf(root / "left.ikf", sk64, type(m)(m.pose[160:460].astype(np.float64), m.fps))
    data = bytearray(p.read_bytes())
    data[18] = 1  # header.handedness = left
    p.write_bytes(bytes(data))
    save_ikf(root / "bare.ikf", sk)
    p = save_ikf(root / "bad.ikf", sk, m[:300])
    data = bytearray(p.read_bytes())
    assert data[16] == 4  # float32
    per = (1 + 7 * sk.num_bones) * 4
    struct.pack_into("<f", data, len(data) - 100 * per + 4 * 4, float("nan"))
    p.write_bytes(bytes(data))
    return root


@pytest.mark.parametrize("job", ["fk", "cleanup"])
def test_a_streamed_ikf_file_gives_what_it_gives_loaded_whole(library, tmp_path, job):
    make = batch.FK if job == "fk" else batch.Cleanup
    summary = batch.run(make(chunk=CHUNK), library, tmp_path / "stream")
    assert summary.done == 2 and sorted(r for r, _ in summary.failed) == ["bad.ikf", "bare.ikf"]
    failed = dict(summary.failed)
    assert "keys[200].bones[0].rotation" in failed["bad.ikf"] and "non-finite" in failed["bad.ikf"]
    assert "bare.ikf has no motion" in failed["bare.ikf"]
    index = {
        c["clip"]: c for c in json.loads((tmp_path / "stream" / "index.json").read_text())["clips"]
    }
    assert index["walk.ikf"]["motions"][0]["animation"] == "walk"
    whole = tmp_path / "whole"
    whole.mkdir()
    for name in ("walk.ikf", "left.ikf"):
        clip = batch.Clip(library / name, name, 0)
        make(chunk=CHUNK).run_clip(load_character(library / name), clip, whole)
        (out,) = index[name]["outputs"]
        if job == "fk":
            with np.load(tmp_path / "stream" / out) as a, np.load(whole / out) as b:
                assert sorted(a.files) == sorted(b.files)
                for key in a.files:
                    np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name} {key}")
        else:
            assert (tmp_path / "stream" / out).read_bytes() == (whole / out).read_bytes(), name


def test_an_ikf_source_of_batch_ik_is_its_fk_read_in_chunks(library, monkeypatch):
    # internal: chunks of 64 frames, so the 600-frame file is read and FK'd in ten
    monkeypatch.setattr("jaxik.batch._fk.CHUNK", 64)
    character = load_character(library / "left.ikf")
    want, _ = batch.fk_frames(character.skeleton, character.motion.pose)
    (traj,) = batch.read_trajectories(library / "left.ikf").values()
    assert traj.names == character.skeleton.names and traj.fps == character.motion.fps
    np.testing.assert_array_equal(traj.positions, np.asarray(want, np.float64))


def test_reading_an_ikf_file_in_chunks_holds_a_chunk(library, tmp_path, monkeypatch):
    """The map is the file's pages: numpy's peak while checking and reading every chunk of a
    take grows by the chunk, not by the take (loading it whole allocates the take)."""
    # internal: keys checked 256 at a time, as the take's chunks are read
    monkeypatch.setattr("jaxik.io.ikf._CHECK_KEYS", 256)
    sk, m = load_bvh(CMU)
    peaks = {}
    for frames in (1000, 4000):
        idx = np.arange(frames) % m.num_frames
        path = save_ikf(tmp_path / f"t{frames}.ikf", sk, type(m)(m.pose[idx], m.fps))
        tracemalloc.start()
        total = sum(len(q) for _, q, _ in iter_ikf(path, 256).arrays())
        peaks[frames] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert total == frames
    per_frame = (peaks[4000] - peaks[1000]) / 3000
    assert per_frame < 16, per_frame  # a key is 1 + 7 x 38 floats, 1 KB in float32


@pytest.fixture(scope="module")
def gltf_library(tmp_path_factory):
    """The fox (three animations, so three outputs), CesiumMan (one walk; their legs are
    named as glTF samples name them, `b_LeftFoot01_017`, `leg_joint_L_3`), and the CMU walk
    as glTF in two animations."""
    from jaxik.io import save_gltf

    root = tmp_path_factory.mktemp("gltf")
    for name in ("Fox.glb", "CesiumMan.glb"):
        if not (GLTF_DIR / name).exists():
            pytest.skip(f"shared data file {GLTF_DIR / name} is absent")
        (root / name).write_bytes((GLTF_DIR / name).read_bytes())
    sk, m = load_bvh(CMU)
    save_gltf(root / "walk.glb", sk, {"walk": m[100:400], "later": m[400:700]})
    return root


@pytest.mark.parametrize("job", ["fk", "cleanup"])
def test_a_streamed_gltf_file_gives_what_it_gives_loaded_whole(gltf_library, tmp_path, job):
    """Each animation streamed gives the outputs (names, values, bytes) and the figures of
    the file loaded whole; a file the job cannot take fails with the same message."""
    make = batch.FK if job == "fk" else batch.Cleanup
    summary = batch.run(make(chunk=CHUNK), gltf_library, tmp_path / "stream")
    index = json.loads((tmp_path / "stream" / "index.json").read_text())["clips"]
    done = {c["clip"]: c for c in index}
    whole = tmp_path / "whole"
    whole.mkdir()
    for name in ("Fox.glb", "CesiumMan.glb", "walk.glb"):
        clip = batch.Clip(gltf_library / name, name, 0)
        try:
            want = make(chunk=CHUNK).run_clip(load_character(gltf_library / name), clip, whole)
        except ValueError as e:
            assert str(e) in dict(summary.failed)[name]
            continue
        assert done[name]["outputs"] == want.outputs and done[name]["frames"] == want.frames
        assert len(want.outputs) == {"Fox.glb": 3, "CesiumMan.glb": 1, "walk.glb": 2}[name]

        # every figure but whether a program compiled here (the first run's did)
        def figures(motions):
            return [{k: v for k, v in m.items() if k != "windows_compiled"} for m in motions]

        assert figures(done[name]["motions"]) == figures(
            json.loads(json.dumps(want.info["motions"]))
        )
        for out in want.outputs:
            if job == "fk":
                with np.load(tmp_path / "stream" / out) as a, np.load(whole / out) as b:
                    for key in b.files:
                        np.testing.assert_array_equal(a[key], b[key], err_msg=f"{out} {key}")
            else:
                assert (tmp_path / "stream" / out).read_bytes() == (whole / out).read_bytes()
    assert summary.done == 3 and not summary.failed  # cleanup finds every file's legs
    if job == "cleanup":
        # the fox walks and runs in place (+Y up, its feet sliding back at over a height a
        # second): no contacts; taking its forward axis for up found them where its feet
        # were farthest back, and held them there in mid-air
        fox = {m["animation"]: m for m in done["Fox.glb"]["motions"]}
        assert fox["Walk"]["contacts"] == 0 and fox["Run"]["contacts"] == 0
        for m in done["walk.glb"]["motions"]:
            assert m["contacts"] > 0 and m["skate_after"] < 0.01 * m["skate_before"]


def test_a_gltf_source_of_batch_ik_is_its_fk_read_in_chunks(gltf_library, monkeypatch):
    # internal: chunks of 16 frames, so each animation is read and FK'd in several
    monkeypatch.setattr("jaxik.batch._fk.CHUNK", 16)
    character = load_character(gltf_library / "Fox.glb")
    got = batch.read_trajectories(gltf_library / "Fox.glb")
    assert list(got) == list(character.animations)
    for name, motion in character.animations.items():
        want, _ = batch.fk_frames(character.skeleton, motion.pose)
        assert got[name].fps == motion.fps
        np.testing.assert_array_equal(got[name].positions, np.asarray(want, np.float64))
