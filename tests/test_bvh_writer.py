"""BVHWriter: a BVH file written chunk by chunk is byte for byte the file `save_bvh` writes for
the whole motion, with the same checks and frame numbers, and atomic like it."""

from __future__ import annotations

import re

import numpy as np
import pytest

from conftest import random_quaternions, shared_file
from jaxik import examples
from jaxik.io import BVHError, load_bvh, parse_bvh_string, save_bvh
from jaxik.io.bvh import BVHWriter
from jaxik.pose import Motion, Pose
from jaxik.skeleton import Skeleton

# a skeleton with its own channels (orders other than ZYX, a joint with position channels, one
# with a single rotation channel), so the loaded-layout path needs no shared data
OWN_CHANNELS = """HIERARCHY
ROOT Hips
{
\tOFFSET 1 2 3
\tCHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
\tJOINT Chest
\t{
\t\tOFFSET 0 5 0
\t\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\t\tJOINT Elbow
\t\t{
\t\t\tOFFSET 4 0 0
\t\t\tCHANNELS 1 Zrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 3 0 0
\t\t\t}
\t\t}
\t}
\tJOINT Leg
\t{
\t\tOFFSET 1 -4 0
\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t}
}
MOTION
Frames: 1
Frame Time: 0.04
0 0 0 0 0 0 0 5 0 0 0 0 0 0 0 0
"""

LOADED = ["cmu_01_01.bvh", "rokoko_jesse_dance.bvh", "bvhtools_test3_rigify_meters.bvh"]


def random_split(rng: np.random.Generator, n: int) -> list[int]:
    """Consecutive chunk sizes adding up to `n`, small and large mixed."""
    sizes = []
    while sum(sizes) < n:
        sizes.append(int(min(n - sum(sizes), rng.choice([1, 2, 7, 64, 500, 4096]))))
    return sizes


def splits(rng: np.random.Generator, n: int) -> list[list[int]]:
    return [[n], random_split(rng, n), random_split(rng, n)]


def chunk(pose: Pose, a: int, b: int) -> Pose:
    tr = None if pose.translations is None else pose.translations[a:b]
    return Pose(pose.root_position[a:b], pose.rotations[a:b], tr)


def write_chunks(path, skeleton, motion, sizes, **kw) -> None:
    with BVHWriter(path, skeleton, motion.num_frames, motion.fps, **kw) as w:
        a = 0
        for m in sizes:
            w.write(chunk(motion.pose, a, a + m))
            a += m
        assert w.written == motion.num_frames


def assert_same_file(tmp_path, skeleton, motion, sizes, **kw) -> None:
    save_bvh(tmp_path / "whole.bvh", skeleton, motion, **kw)
    write_chunks(tmp_path / "chunked.bvh", skeleton, motion, sizes, **kw)
    whole = (tmp_path / "whole.bvh").read_bytes()
    assert (tmp_path / "chunked.bvh").read_bytes() == whole, sizes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["chunked.bvh", "whole.bvh"]


def with_translations(skeleton: Skeleton, motion: Motion, bones, seed=0) -> Motion:
    """`motion` with translations that differ from the offsets of `bones` in every frame."""
    rng = np.random.default_rng(seed)
    n = motion.num_frames
    tr = np.broadcast_to(np.asarray(skeleton.offsets), (n, skeleton.num_bones, 3)).copy()
    for b in bones:
        tr[:, b] += rng.normal(size=(n, 3)) * 0.05
    return Motion(Pose(motion.pose.root_position, motion.pose.rotations, tr), motion.fps)


def message(fn) -> str:
    with pytest.raises(BVHError) as info:
        fn()
    return str(info.value)


# ---- the same bytes as save_bvh ---------------------------------------------------------------


@pytest.mark.parametrize("root_offset", ["replace", "add"])
@pytest.mark.parametrize("decimals", [6, 2])
def test_default_layout_matches_save_bvh(tmp_path, root_offset, decimals):
    sk, motion = examples.default_skeleton(), examples.walk_cycle(700)
    rng = np.random.default_rng(1)
    for sizes in splits(rng, 700):
        assert_same_file(tmp_path, sk, motion, sizes, root_offset=root_offset, decimals=decimals)
    assert_same_file(tmp_path, sk, motion[:40], [1] * 40, root_offset=root_offset)


def test_translations_on_a_code_built_skeleton_match_save_bvh(tmp_path):
    sk = examples.default_skeleton()
    motion = with_translations(sk, examples.walk_cycle(300), [3, 9, 19])
    rng = np.random.default_rng(2)
    for sizes in [*splits(rng, 300), [1] * 300]:
        assert_same_file(tmp_path, sk, motion, sizes)
    text = (tmp_path / "chunked.bvh").read_text()
    assert text.count("CHANNELS 6") == 4  # the root and the three translated joints


@pytest.mark.parametrize("root_offset", ["replace", "add"])
def test_own_channels_match_save_bvh(tmp_path, root_offset):
    sk, _ = parse_bvh_string(OWN_CHANNELS)
    rng = np.random.default_rng(3)
    n = 257
    q = random_quaternions(rng, n * sk.num_bones).reshape(n, sk.num_bones, 4)
    elbow, end = sk.names.index("Elbow"), sk.names.index("Elbow_End")
    angle = rng.uniform(-np.pi, np.pi, n)  # the elbow turns about Z only
    q[:, elbow] = np.stack([np.cos(angle / 2), 0 * angle, 0 * angle, np.sin(angle / 2)], -1)
    q[:, end] = [1.0, 0.0, 0.0, 0.0]
    root = rng.normal(size=(n, 3)) * 10
    motion = with_translations(sk, Motion(Pose(root, q), 25.0), [sk.names.index("Chest")])
    for sizes in [*splits(rng, n), [1] * n]:
        assert_same_file(tmp_path, sk, motion, sizes, root_offset=root_offset)


@pytest.mark.slow
@pytest.mark.parametrize("name", LOADED)
@pytest.mark.parametrize("root_offset", ["replace", "add"])
def test_loaded_files_match_save_bvh(tmp_path, name, root_offset):
    sk, motion = load_bvh(shared_file("bvh", name), root_offset=root_offset)
    rng = np.random.default_rng(4)
    for sizes in splits(rng, motion.num_frames):
        assert_same_file(tmp_path, sk, motion, sizes, root_offset=root_offset)
    assert_same_file(tmp_path, sk, motion[:30], [1] * 30, root_offset=root_offset)


@pytest.mark.parametrize("translations", [False, True])
def test_zero_frames_matches_save_bvh(tmp_path, translations):
    sk, motion = examples.default_skeleton(), examples.walk_cycle(10)
    if translations:
        motion = with_translations(sk, motion, [3])
    empty = motion[:0]
    assert_same_file(tmp_path, sk, empty, [])
    assert_same_file(tmp_path, sk, empty, [0, 0])
    text = (tmp_path / "chunked.bvh").read_text()
    assert re.search(r"\nMOTION\nFrames: 0\nFrame Time: [0-9.]+\n\Z", text)


# ---- the same checks, with the clip's frame numbers ---------------------------------------------


def compare_messages(tmp_path, sk, motion, sizes):
    path = tmp_path / "out.bvh"
    whole = message(lambda: save_bvh(path, sk, motion))
    chunked = message(lambda: write_chunks(path, sk, motion, sizes))
    assert chunked == whole
    assert not list(tmp_path.iterdir())
    return whole


@pytest.mark.parametrize("what", ["rotations", "root_position", "translations"])
def test_non_finite_reports_the_clip_frame(tmp_path, what):
    sk = examples.default_skeleton()
    motion = with_translations(sk, examples.walk_cycle(100), [4])
    root = np.array(motion.pose.root_position)
    rot = np.array(motion.pose.rotations)
    tr = np.array(motion.pose.translations)
    {"rotations": rot, "root_position": root, "translations": tr}[what][73, ..., 1] = np.nan
    bad = Motion(Pose(root, rot, tr), motion.fps)
    text = compare_messages(tmp_path, sk, bad, [30, 30, 40])
    assert f"non-finite {what}" in text and "at frame 73" in text
    assert text.startswith(str(tmp_path / "out.bvh"))


def test_missing_channel_reports_the_clip_frame(tmp_path):
    sk, _ = parse_bvh_string(OWN_CHANNELS)
    n = 50
    rot = np.tile([1.0, 0.0, 0.0, 0.0], (n, sk.num_bones, 1))
    rot[41, sk.names.index("Elbow")] = [np.cos(0.1), np.sin(0.1), 0.0, 0.0]  # about X
    motion = Motion(Pose(np.zeros((n, 3)), rot), 25.0)
    text = compare_messages(tmp_path, sk, motion, [20, 1, 29])
    assert "'Elbow' has rotation channels only about Z" in text and "at frame 41" in text

    tr = np.broadcast_to(np.asarray(sk.offsets), (n, sk.num_bones, 3)).copy()
    tr[37, sk.names.index("Leg"), 2] += 0.5
    motion = Motion(Pose(np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, sk.num_bones, 1)), tr), 25)
    text = compare_messages(tmp_path, sk, motion, [36, 14])
    assert "'Leg' has no Zposition channel" in text and "by 0.5 at frame 37" in text


def test_default_layout_comes_from_the_first_chunk(tmp_path):
    sk = examples.default_skeleton()
    motion = with_translations(sk, examples.walk_cycle(60), [5])
    tr = np.array(motion.pose.translations)
    tr[:40, 5] = np.asarray(sk.offsets)[5]  # still at its offset in the first chunk
    motion = Motion(Pose(motion.pose.root_position, motion.pose.rotations, tr), motion.fps)
    save_bvh(tmp_path / "whole.bvh", sk, motion)  # position channels for Head: no error
    text = message(lambda: write_chunks(tmp_path / "chunked.bvh", sk, motion, [40, 20]))
    found = re.search(r"bone 'Head' has no Xposition channel, .* at frame (\d+)$", text)
    assert found and 40 <= int(found.group(1)) < 60, text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["whole.bvh"]


def test_skeleton_checks_happen_when_the_writer_is_made(tmp_path):
    sk = examples.default_skeleton()
    bad = Skeleton(
        [*sk.names[:-1], "Right{Toe}_End"], sk.parents, sk.offsets, end_sites=sk.end_sites
    )
    with pytest.raises(BVHError, match=r"bone name 'Right\{Toe\}_End' cannot be written"):
        BVHWriter(tmp_path / "out.bvh", bad, 10, 30.0)
    offsets = np.array(sk.offsets)
    offsets[2, 1] = np.inf
    bad = Skeleton(sk.names, sk.parents, offsets, end_sites=sk.end_sites)
    with pytest.raises(BVHError, match="non-finite offsets .* of bone 'Spine1'"):
        BVHWriter(tmp_path / "out.bvh", bad, 10, 30.0)
    assert not list(tmp_path.iterdir())


def test_a_chunk_that_fails_its_checks_writes_nothing(tmp_path):
    sk, motion = examples.default_skeleton(), examples.walk_cycle(90)
    rot = np.array(motion.pose.rotations[30:60])
    rot[5, 2] = np.nan
    with BVHWriter(tmp_path / "out.bvh", sk, 90, motion.fps) as w:
        w.write(chunk(motion.pose, 0, 30))
        with pytest.raises(BVHError, match="at frame 35"):
            w.write(Pose(motion.pose.root_position[30:60], rot))
        assert w.written == 30
        w.write(chunk(motion.pose, 30, 90))
    save_bvh(tmp_path / "whole.bvh", sk, motion)
    assert (tmp_path / "out.bvh").read_bytes() == (tmp_path / "whole.bvh").read_bytes()


# ---- atomic, and the frame count checked -----------------------------------------------------


@pytest.mark.parametrize("sizes", [[40, 39], [40, 41], [40, 40, 1], []])
def test_wrong_frame_count_leaves_the_old_file(tmp_path, sizes):
    sk, motion = examples.default_skeleton(), examples.walk_cycle(81)
    path = tmp_path / "out.bvh"
    path.write_bytes(b"old")
    with pytest.raises(BVHError) as info:
        with BVHWriter(path, sk, 80, motion.fps) as w:
            a = 0
            for m in sizes:
                w.write(chunk(motion.pose, a, a + m))
                a += m
    if sum(sizes) < 80:
        assert str(info.value) == f"{path}: wrote {sum(sizes)} frames, the header declares 80"
    else:
        assert "the header declares 80" in str(info.value) and info.value.path == str(path)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bvh"]


def test_an_exception_in_the_block_leaves_no_file(tmp_path):
    sk, motion = examples.default_skeleton(), examples.walk_cycle(20)
    with pytest.raises(KeyError):
        with BVHWriter(tmp_path / "new.bvh", sk, 20, motion.fps) as w:
            w.write(chunk(motion.pose, 0, 10))
            raise KeyError("stop")
    assert not list(tmp_path.iterdir())


def test_writing_outside_the_block_raises(tmp_path):
    sk, motion = examples.default_skeleton(), examples.walk_cycle(20)
    w = BVHWriter(tmp_path / "out.bvh", sk, 20, motion.fps)
    with pytest.raises(ValueError, match="not open"):
        w.write(motion.pose)
    with w:
        w.write(motion.pose)
    with pytest.raises(ValueError, match="closed"):
        w.write(motion.pose)
    with pytest.raises(ValueError, match="has been used"):
        w.__enter__()
    with BVHWriter(tmp_path / "b.bvh", sk, 20, motion.fps) as w2:
        with pytest.raises(TypeError, match="takes a Pose"):
            w2.write(motion)
        w2.write(motion.pose)
    assert (tmp_path / "out.bvh").read_bytes() == (tmp_path / "b.bvh").read_bytes()


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"fps": 0.0}, "fps must be a positive finite number"),
        ({"fps": -30.0}, "fps must be a positive finite number"),
        ({"fps": float("nan")}, "fps must be a positive finite number"),
        ({"fps": float("inf")}, "fps must be a positive finite number"),
        ({"fps": "fast"}, "fps must be a positive finite number"),
        ({"frames": -1}, "frames must be a non-negative integer"),
        ({"frames": 2.0}, "frames must be a non-negative integer"),
        ({"frames": True}, "frames must be a non-negative integer"),
        ({"root_offset": "keep"}, "root_offset must be"),
        ({"decimals": 18}, "decimals must be an integer"),
    ],
)
def test_bad_arguments(tmp_path, kw, match):
    args = {"frames": 10, "fps": 30.0, **kw}
    with pytest.raises(ValueError, match=match):
        BVHWriter(tmp_path / "out.bvh", examples.default_skeleton(), **args)
    assert not list(tmp_path.iterdir())


def test_writer_keeps_no_frames(tmp_path):
    sk, motion = examples.default_skeleton(), examples.walk_cycle(64)
    with BVHWriter(tmp_path / "out.bvh", sk, 64, motion.fps) as w:
        for a in range(0, 64, 16):
            w.write(chunk(motion.pose, a, a + 16))
            held = [v for v in (*vars(w).values(), *vars(w._plan).values())]
            assert not any(isinstance(v, str) and len(v) > 200 for v in held)
            assert not any(getattr(v, "shape", ())[:1] == (16,) for v in held)
