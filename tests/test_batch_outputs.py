"""Outputs that describe themselves: every `.npz` of `batch fk` and `batch ik` says which file
it came from (its path in the library and the SHA-256 of its bytes), in what units, which
axis is up and how tall the character stands, which bones are End Sites, and the frame rate
the file's rounded frame time stands for. And `batch ik`'s length mismatch counts a segment
the rig has of no length."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

import jaxik
from conftest import shared_file
from jaxik.batch import FK, IK, run

# internal: the frame-rate rule, checked on the frame times files write
from jaxik.batch._fk import exact_fps
from jaxik.examples import default_character
from jaxik.ground import estimate_up
from realclips import np_fk


@pytest.mark.parametrize(
    "frame_time, rate",
    [
        ("0.0333333", 30.0),
        (".0083333", 120.0),
        ("0.010000", 100.0),
        ("0.041667", 24.0),
        ("0.0333667", 30000 / 1001),  # NTSC
        ("0.04", 25.0),
    ],
)
def test_a_rounded_frame_time_stands_for_its_whole_rate(frame_time, rate):
    assert exact_fps(1.0 / float(frame_time)) == rate


def test_a_frame_time_no_round_rate_fits_keeps_its_rate():
    fps = 1.0 / 0.0123456789  # 81.0000007: 81 is ten decimals away, beyond their rounding
    assert exact_fps(fps) == fps
    assert exact_fps(59.94) == 59.94


@pytest.fixture(scope="module")
def fk_library(tmp_path_factory):
    """Two shared clips of other conventions (Z up at 30 fps, Y up at 120 fps), cut short."""
    lib = tmp_path_factory.mktemp("lib")
    clips = {}
    for name in ("fair1_zombie_zup.bvh", "cmu_01_01.bvh"):
        sk, m = jaxik.load_bvh(shared_file("bvh", name))
        jaxik.save_bvh(lib / name, sk, m[:120])
        clips[name] = (sk, m[:120])
    out = tmp_path_factory.mktemp("out")
    summary = run(FK(), lib, out)
    assert summary.ok and summary.done == 2
    return lib, out, clips


@pytest.mark.parametrize(
    "name, axis, rate", [("fair1_zombie_zup.bvh", 2, 30.0), ("cmu_01_01.bvh", 1, 120.0)]
)
def test_batch_fk_outputs_say_where_they_came_from(fk_library, name, axis, rate):
    lib, out, clips = fk_library
    sk, m = clips[name]
    with np.load(out / f"{name}.npz") as z:
        got = {k: z[k] for k in z.files}
    assert str(got["source"]) == name
    assert str(got["source_sha256"]) == hashlib.sha256((lib / name).read_bytes()).hexdigest()
    assert str(got["units"]) == "as in the source"
    up = estimate_up(sk, m)
    assert int(got["up_axis"]) == up.axis == axis
    assert float(got["height"]) == pytest.approx(up.height, rel=1e-4)
    np.testing.assert_array_equal(got["end_sites"], np.asarray(sk.end_sites))
    assert got["end_sites"].any() and not got["end_sites"].all()
    assert float(got["fps"]) == rate  # the file writes 0.0333333 or 0.0083333
    assert float(got["fps_as_read"]) == pytest.approx(m.fps) and float(got["fps_as_read"]) != rate
    np.testing.assert_allclose(got["positions"], np_fk(sk, m), atol=1e-4 * up.height)


def test_batch_ik_counts_a_zero_length_end_site_and_describes_its_outputs(tmp_path):
    """Trajectories of the walker fitted onto the walker with its right hand's End Site
    shrunk to nothing: the segment the trajectories give 10 cm has no length in the rig."""
    c = default_character(30, 30.0)
    sk = c.skeleton
    end = sk.index("RightHand_End")
    offsets = np.array(sk.offsets)
    assert np.linalg.norm(offsets[end]) > 0.05
    offsets[end] = 0.0
    flat = jaxik.Skeleton(sk.names, sk.parents, offsets, end_sites=sk.end_sites)
    lib = tmp_path / "traj"
    lib.mkdir()
    pos = np_fk(sk, c.motion)
    np.savez(lib / "take.npz", positions=pos, names=np.asarray(sk.names), fps=np.float64(30.0))
    plain = run(IK(sk), lib, tmp_path / "plain")
    shrunk = run(IK(flat), lib, tmp_path / "shrunk")
    assert plain.done == shrunk.done == 1
    line = {}
    for name in ("plain", "shrunk"):
        index = json.loads((tmp_path / name / "index.json").read_text())
        line[name] = index["clips"][0]["motions"][0]
    assert line["plain"]["length_mismatch"] < 1e-6
    assert line["shrunk"]["length_mismatch"] == 1.0
    with np.load(tmp_path / "shrunk" / "take.npz.residuals.npz") as z:
        assert str(z["source"]) == "take.npz"
        digest = hashlib.sha256((lib / "take.npz").read_bytes()).hexdigest()
        assert str(z["source_sha256"]) == digest
        np.testing.assert_array_equal(z["end_sites"], np.asarray(sk.end_sites))
        assert float(z["fps"]) == 30.0 and float(z["scale"]) == 1.0


def test_batch_fk_hashes_and_parses_the_same_bytes_of_a_file_rewritten_after_its_read(
    fk_library, tmp_path
):
    """`FK.load` reads a BVH file once: the clip's hash is of those bytes and the rows come
    from them, even when the file is rewritten between the read and the parse."""
    from jaxik.batch import Clip

    lib, _, clips = fk_library
    sk, m = clips["cmu_01_01.bvh"]
    path = tmp_path / "take.bvh"
    path.write_bytes((lib / "cmu_01_01.bvh").read_bytes())
    first = path.read_bytes()
    clip = Clip(path, "take.bvh", path.stat().st_size)
    opened = FK(chunk=50).load(clip)
    jaxik.save_bvh(path, sk, m[7:40])  # another take under the same name
    assert clip.digest == hashlib.sha256(first).hexdigest()
    assert clip.changed()  # so the engine does it again from what the file became
    rows = np.concatenate(list(opened.rows()))
    want = np.array([line.split() for line in first.decode().split("Frame Time")[1].splitlines()[1:]
                     if line.strip()], float)  # fmt: skip
    assert rows.shape == (120, want.shape[1])
    np.testing.assert_array_equal(rows, want)
