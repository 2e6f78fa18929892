"""BVH reading and writing: real files against an independent scipy matrix FK and published
world positions, round trips, messy-but-valid syntax, and bad input that must raise BVHError."""

from __future__ import annotations

import itertools
import os
import re
import time
from pathlib import Path

import equinox as eqx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

# internal: reads of a few bytes, so that small files span many blocks (BLOCK)
import jaxik.io._bvh_motion as bvh_motion
import jaxik.io.bvh as bvh_module
from conftest import random_quaternions, shared_file

# internal: the reader's Euler conversion over the whole file, as the reader always did it
from jaxik import _npquat
from jaxik.fk import fk
from jaxik.io import BVHError, format_bvh_string, load_bvh, parse_bvh_string, save_bvh
from jaxik.io.bvh import iter_bvh
from jaxik.pose import Motion, Pose
from jaxik.skeleton import Skeleton

SMALL_FILES = [
    "biovision_example_bvhio.bvh",
    "fairmotion_sinusoidal.bvh",
    "cmu_cgspeed_walk_crlf.bvh",
]
BIG_FILES = [
    "cmu_01_01.bvh",
    "bvhtools_test3_rigify_meters.bvh",
    "rokoko_jesse_dance.bvh",
    "fair1_zombie_zup.bvh",
]
ALL_FILES = SMALL_FILES + [pytest.param(f, marks=pytest.mark.slow) for f in BIG_FILES]

_jit_fk = eqx.filter_jit(fk)  # compiles once per skeleton structure and frame count


# ---- an independent reader and FK, written for the tests only ---------------------------------


def reference_read(path: Path) -> tuple[list[dict], np.ndarray, float]:
    """Joints in file order (End Sites as leaves) and the MOTION matrix, read naively."""
    text = path.read_bytes().decode("utf-8").replace("\r\n", "\n").replace("\r", "\n")
    head, motion = re.split(r"^\s*MOTION\s*$", text, flags=re.M)
    tokens = head.replace("{", " { ").replace("}", " } ").split()
    joints: list[dict] = []
    stack: list[int] = []
    i = 0
    while i < len(tokens):
        t = tokens[i]
        if t in ("ROOT", "JOINT", "End"):
            parent = stack[-1] if stack else -1
            name = None if t == "End" else tokens[i + 1]
            joints.append({"name": name, "parent": parent, "channels": [], "end": t == "End"})
            i += 2
        elif t == "{":
            stack.append(len(joints) - 1)
            i += 1
        elif t == "}":
            stack.pop()
            i += 1
        elif t == "OFFSET":
            joints[stack[-1]]["offset"] = np.array(tokens[i + 1 : i + 4], dtype=float)
            i += 4
        elif t == "CHANNELS":
            n = int(tokens[i + 1])
            joints[stack[-1]]["channels"] = tokens[i + 2 : i + 2 + n]
            i += 2 + n
        else:
            i += 1
    lines = [ln for ln in motion.split("\n") if ln.strip()]
    frames = int(lines[0].split(":")[1])
    dt = float(lines[1].split(":")[1])
    data = np.array([ln.split() for ln in lines[2 : 2 + frames]], dtype=float)
    return joints, data.reshape(frames, -1), dt


def reference_fk(joints: list[dict], data: np.ndarray, root_offset: str = "replace"):
    """World positions (frames, joints, 3): 4x4 matrices, scipy intrinsic Euler (upper case)."""
    frames = data.shape[0]
    col = 0
    world = []
    for j in joints:
        local = np.tile(np.eye(4), (frames, 1, 1))
        pos = np.tile(j["offset"], (frames, 1))
        axes, cols = "", []
        for c in j["channels"]:
            a = "XYZ".index(c[0].upper())
            if c.lower().endswith("position"):
                if j["parent"] < 0 and root_offset == "add":
                    pos[:, a] += data[:, col]
                else:
                    pos[:, a] = data[:, col]
            else:
                axes += c[0].upper()
                cols.append(col)
            col += 1
        if axes:
            local[:, :3, :3] = Rotation.from_euler(axes, data[:, cols], degrees=True).as_matrix()
        local[:, :3, 3] = pos
        world.append(local if j["parent"] < 0 else world[j["parent"]] @ local)
    return np.stack([w[:, :3, 3] for w in world], axis=1)


def numpy_fk(skeleton: Skeleton, pose: Pose) -> np.ndarray:
    """World positions from wxyz quaternions via scipy matrices (frames, bones, 3)."""
    q = np.asarray(pose.rotations)
    root = np.asarray(pose.root_position)
    off = np.asarray(skeleton.offsets)
    tr = None if pose.translations is None else np.asarray(pose.translations)
    rot_w, pos_w = [], []
    for i, p in enumerate(skeleton.parents):
        r = Rotation.from_quat(np.roll(q[:, i], -1, axis=-1)).as_matrix()
        if p < 0:
            rot_w.append(r)
            pos_w.append(root)
        else:
            o = off[i] if tr is None else tr[:, i]
            pos_w.append(
                pos_w[p] + np.einsum("fij,fj->fi", rot_w[p], np.broadcast_to(o, root.shape))
            )
            rot_w.append(rot_w[p] @ r)
    return np.stack(pos_w, axis=1)


def same_rotations(a, b, atol=1e-9) -> None:
    a, b = np.asarray(a), np.asarray(b)
    err = np.minimum(np.abs(a - b).max(axis=-1), np.abs(a + b).max(axis=-1))
    assert err.size == 0 or err.max() < atol, err.max()


@pytest.fixture(scope="module")
def loaded():
    """Load a shared file once per module: (skeleton, motion, jaxik FK positions)."""
    cache: dict = {}

    def get(name: str, root_offset: str = "replace"):
        key = (name, root_offset)
        if key not in cache:
            skeleton, motion = load_bvh(shared_file("bvh", name), root_offset=root_offset)
            positions = np.asarray(_jit_fk(skeleton, motion.pose).positions)
            cache[key] = (skeleton, motion, positions)
        return cache[key]

    return get


# ---- real files ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ALL_FILES)
def test_fk_matches_independent_matrix_fk(loaded, name):
    skeleton, motion, positions = loaded(name)
    joints, data, dt = reference_read(shared_file("bvh", name))
    assert skeleton.num_bones == len(joints)
    assert list(skeleton.parents) == [j["parent"] for j in joints]
    assert list(skeleton.end_sites) == [j["end"] for j in joints]
    for j, n, ch in zip(joints, skeleton.names, skeleton.channels, strict=True):
        if not j["end"]:
            assert n == j["name"] and list(ch) == j["channels"]
        else:
            assert n.startswith(f"{joints[j['parent']]['name']}_End") and ch == ()
    assert len(set(skeleton.names)) == skeleton.num_bones
    assert motion.num_frames == data.shape[0]
    assert motion.fps == pytest.approx(1.0 / dt, rel=1e-12)
    ref = reference_fk(joints, data)
    scale = np.abs(ref).max()
    np.testing.assert_allclose(positions, ref, rtol=0, atol=1e-9 * scale)


def test_published_positions_biovision(loaded):
    skeleton, _, positions = loaded("biovision_example_bvhio.bvh")
    p = positions[0]
    np.testing.assert_allclose(
        p[skeleton.index("LeftLowLeg")], [0.900007, 17.2952, 92.9663], atol=1e-3
    )
    np.testing.assert_allclose(
        p[skeleton.index("LeftFoot")], [-0.391913, 9.47834, 108.424], atol=1e-3
    )


def test_published_positions_fairmotion_sinusoid(loaded):
    skeleton, _, positions = loaded("fairmotion_sinusoidal.bvh")
    np.testing.assert_allclose(positions[100, skeleton.index("child2")], [-8, 11, 5], atol=1e-9)
    np.testing.assert_allclose(positions[100, skeleton.index("base")], [-3, 6, 5], atol=1e-9)
    # child3 is a leaf joint without an End Site: a plain joint, not an End Site
    assert skeleton.names[-1] == "child3" and not any(skeleton.end_sites)


@pytest.mark.parametrize("name", ALL_FILES)
def test_round_trip(loaded, name, tmp_path):
    skeleton, motion, positions = loaded(name)
    out = tmp_path / name
    save_bvh(out, skeleton, motion)
    sk2, m2 = load_bvh(out)
    assert sk2.names == skeleton.names and sk2.parents == skeleton.parents
    assert sk2.end_sites == skeleton.end_sites and sk2.channels == skeleton.channels
    np.testing.assert_allclose(sk2.offsets, skeleton.offsets, rtol=1e-6, atol=0)
    assert m2.num_frames == motion.num_frames
    assert m2.fps == pytest.approx(motion.fps, rel=1e-6)
    p1, p2 = motion.pose, m2.pose
    np.testing.assert_allclose(p2.root_position, p1.root_position, rtol=1e-6, atol=1e-9)
    same_rotations(p2.rotations, p1.rotations, atol=1e-7)
    assert (p1.translations is None) == (p2.translations is None)
    if p1.translations is not None:
        np.testing.assert_allclose(p2.translations, p1.translations, rtol=1e-6, atol=1e-9)
    scale = np.abs(positions).max()
    np.testing.assert_allclose(_jit_fk(sk2, p2).positions, positions, rtol=0, atol=1e-6 * scale)

    # the file's own numbers come back wherever they are the principal Euler solution
    # (middle angle within +-90, the others within +-180); positions always do
    joints, data, _ = reference_read(shared_file("bvh", name))
    _, data2, _ = reference_read(out)
    kinds = [c for j in joints for c in j["channels"]]
    is_pos = np.array([c.endswith("position") for c in kinds])
    np.testing.assert_allclose(data2[:, is_pos], data[:, is_pos], rtol=1e-6, atol=1e-9)
    principal = np.ones_like(data, dtype=bool)
    col = 0
    for j in joints:
        rot = [col + k for k, c in enumerate(j["channels"]) if c.endswith("rotation")]
        if len(rot) == 3:
            ok = (np.abs(data[:, rot]) < 180).all(axis=1) & (np.abs(data[:, rot[1]]) < 90)
            principal[:, rot] = ok[:, None]
        col += len(j["channels"])
    np.testing.assert_allclose(data2[principal], data[principal], rtol=1e-6, atol=1e-6)
    if name not in ("cmu_01_01.bvh", "rokoko_jesse_dance.bvh"):
        assert principal.all()  # these files' values come back exactly


@pytest.mark.slow
def test_root_offset_add_puts_rigify_feet_on_the_floor(loaded):
    name = "bvhtools_test3_rigify_meters.bvh"
    sk, m_add, pos_add = loaded(name, "add")
    _, m_rep, pos_rep = loaded(name, "replace")
    np.testing.assert_allclose(
        m_add.pose.root_position, m_rep.pose.root_position + np.asarray(sk.offsets[0]), atol=1e-12
    )
    feet = [sk.index(n) for n in ("foot.L", "foot.R", "foot.L_End", "foot.R_End")]
    lowest_add = pos_add[:, feet, 1].min(axis=1)  # Y up, metres
    lowest_rep = pos_rep[:, feet, 1].min(axis=1)
    assert abs(np.median(lowest_add)) < 0.02
    assert np.abs(lowest_add).max() < 0.06
    assert np.median(lowest_rep) < -0.5  # replace sinks the character by the root OFFSET
    # and the "add" file round-trips when saved in the same mode
    text = format_bvh_string(sk, m_add, root_offset="add")
    _, back = parse_bvh_string(text, root_offset="add")
    np.testing.assert_allclose(back.pose.root_position, m_add.pose.root_position, atol=1e-6)


@pytest.mark.slow
def test_cmu_parse_time():
    path = shared_file("bvh", "cmu_01_01.bvh")
    load_bvh(shared_file("bvh", "fairmotion_sinusoidal.bvh"))  # JAX start-up is not parsing
    t0 = time.perf_counter()
    _, motion = load_bvh(path)
    elapsed = time.perf_counter() - t0
    print(f"\nload_bvh(cmu_01_01.bvh): {elapsed * 1e3:.0f} ms for {motion.num_frames} frames")
    assert motion.num_frames == 2752
    assert elapsed < 1.5


def test_accepts_str_and_pathlike():
    path = shared_file("bvh", "fairmotion_sinusoidal.bvh")
    a, _ = load_bvh(str(path))
    b, _ = load_bvh(path)
    assert a.names == b.names


# ---- messy but valid syntax --------------------------------------------------------------------

SMALL = """HIERARCHY
ROOT base
{
\tOFFSET 0.0 0.0 0.0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
\tJOINT child1
\t{
\t\tOFFSET 0.0 5.0 0.0
\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0.0 3.0 0.0
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 10 20 30 40 50 60
4 5 6 15 25 35 45 55 65
"""

# every feature at once: mixed orders, 3- and 6-channel joints, position channels on a
# non-root joint, a leaf joint without End Site, an End Site name that needs a suffix, a
# non-zero root OFFSET, tabs, blank lines, `.0083333`, `{` on the JOINT line, a space in a name
MESSY = """HIERARCHY

ROOT Hips
{
  OFFSET\t1.5 90 -2
\tCHANNELS 6 Zposition Xposition Yposition Yrotation Xrotation Zrotation

  JOINT Spine {
    OFFSET 0 10 0
    CHANNELS 6 Xposition Yposition Zposition Xrotation Zrotation Yrotation
    JOINT Spine_End
    {
      OFFSET 0 4 .5
      CHANNELS 3 Zrotation Yrotation Xrotation
    }
    End Site
    {
      OFFSET 0 1 0
    }
  }
  JOINT Left Leg
  {
\t\tOFFSET -3 -1 0
    CHANNELS 2 Zrotation Xrotation
    JOINT LeftKnee
    {
      OFFSET 0 -40 0
      CHANNELS 1 Xrotation
      End Site
      {
        OFFSET 0 -40 0
      }
    }
  }
}

MOTION

Frames:\t3
Frame Time:\t.0083333

0.5 2 88 10 -20 30 .1 10.2 -.3 45 -60 150 5 -10 170 12 120 -30
-.5 2.5 89 -170 80 -175 0 10 0 -5 89.9 10 0 0 0 150 100 -95

0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0
"""


def test_messy_file_loads_and_matches_independent_fk(tmp_path):
    path = tmp_path / "messy.bvh"
    path.write_text(MESSY.replace("Left Leg", "LeftLeg"))
    sk, m = load_bvh(path)
    assert sk.names == (
        "Hips",
        "Spine",
        "Spine_End",
        "Spine_End2",  # the End Site of Spine: "Spine_End" is a joint's name
        "LeftLeg",
        "LeftKnee",
        "LeftKnee_End",
    )
    assert sk.end_sites == (False, False, False, True, False, False, True)
    assert sk.channels[4] == ("Zrotation", "Xrotation") and sk.channels[3] == ()
    assert m.num_frames == 3 and m.fps == pytest.approx(1 / 0.0083333, rel=1e-12)
    # Spine's position channels replace its OFFSET; the other bones keep theirs
    np.testing.assert_allclose(m.pose.translations[:, 1], [[0.1, 10.2, -0.3], [0, 10, 0], [0] * 3])
    np.testing.assert_allclose(m.pose.translations[:, 2], np.tile([0, 4, 0.5], (3, 1)))
    # root channels Z X Y replace the root OFFSET
    np.testing.assert_allclose(m.pose.root_position[0], [2, 88, 0.5])
    joints, data, _ = reference_read(path)
    np.testing.assert_allclose(numpy_fk(sk, m.pose), reference_fk(joints, data), atol=1e-10)
    # the names with a space survive too
    sk_space, _ = parse_bvh_string(MESSY)
    assert sk_space.names[4] == "Left Leg"
    sk3, m3 = parse_bvh_string(format_bvh_string(sk_space, m))
    assert sk3.names == sk_space.names and sk3.channels == sk_space.channels
    np.testing.assert_allclose(numpy_fk(sk3, m3.pose), reference_fk(joints, data), atol=1e-6)


def test_partial_rotation_channels_round_trip_values():
    # R_z(a) R_x(b) with |b| > 90 has a principal ZXY solution with Y = 180; saving must
    # pick the other solution so that the file's two channels carry the rotation
    sk, m = parse_bvh_string(MESSY)
    data = reference_read_text(format_bvh_string(sk, m))
    np.testing.assert_allclose(data[:, 12:15], [[5, -10, 170], [0, 0, 0], [0, 0, 0]], atol=1e-6)
    np.testing.assert_allclose(
        data[:, 15:], [[12, 120, -30], [150, 100, -95], [0, 0, 0]], atol=1e-6
    )


def reference_read_text(text: str) -> np.ndarray:
    lines = [ln for ln in text.split("MOTION")[1].split("\n") if ln.strip()][2:]
    return np.array([ln.split() for ln in lines], dtype=float)


@pytest.mark.parametrize("ending", ["\r\n", "\r", "mixed"])
def test_line_endings(ending):
    base_sk, base_m = parse_bvh_string(SMALL)
    lines = SMALL.split("\n")
    if ending == "mixed":
        text = "".join(ln + ("\r\n" if k % 3 else "\n") for k, ln in enumerate(lines[:-1]))
    else:
        text = ending.join(lines)
    sk, m = parse_bvh_string(text)
    assert sk.names == base_sk.names and sk.channels == base_sk.channels
    np.testing.assert_array_equal(m.pose.rotations, base_m.pose.rotations)
    np.testing.assert_array_equal(m.pose.root_position, base_m.pose.root_position)


def test_crlf_error_lines_count_crlf_as_one_line(tmp_path):
    path = tmp_path / "bad.bvh"
    path.write_bytes(
        _edit("Yrotation Zrotation", "Yrotation Qrotation").replace("\n", "\r\n").encode()
    )
    with pytest.raises(
        BVHError, match=rf"^{re.escape(str(path))}:9: unknown channel name 'Qrotation'"
    ):
        load_bvh(path)


def test_letter_case_bom_and_latin1(tmp_path):
    base_sk, base_m = parse_bvh_string(SMALL)
    sk, m = parse_bvh_string("\ufeff" + SMALL.lower())  # names here are lower case already
    assert sk.names == base_sk.names and sk.channels == base_sk.channels
    np.testing.assert_array_equal(m.pose.rotations, base_m.pose.rotations)
    path = tmp_path / "latin1.bvh"
    path.write_bytes(SMALL.replace("child1", "Kn\u00e9e").encode("latin-1"))
    sk, _ = load_bvh(path)
    assert sk.names[1] == "Kn\u00e9e"


def test_frames_zero(tmp_path):
    text = SMALL.split("Frames:")[0] + "Frames: 0\nFrame Time: 0.033333\n"
    sk, m = parse_bvh_string(text)
    assert m.num_frames == 0 and m.pose.rotations.shape == (0, 3, 4)
    assert m.pose.root_position.shape == (0, 3) and m.fps == pytest.approx(30, rel=1e-4)
    save_bvh(tmp_path / "empty.bvh", sk, m)
    sk2, m2 = load_bvh(tmp_path / "empty.bvh")
    assert sk2.names == sk.names and m2.num_frames == 0


def test_euler_conventions_against_scipy():
    orders = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX", "ZX", "Y", "XY"]
    rng = np.random.default_rng(5)
    header = "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n"
    columns = []
    for k, order in enumerate(orders):
        chans = " ".join(f"{a}rotation" for a in order)
        header += f"JOINT j{k}\n{{\nOFFSET 1 0 0\nCHANNELS {len(order)} {chans}\n}}\n"
        columns.append(len(order))
    angles = rng.uniform(-180, 180, size=(4, sum(columns)))
    angles[1, :] = 90.0  # gimbal lock in every order
    data = np.concatenate([np.zeros((4, 3)), angles], axis=1)
    text = header + "}\nMOTION\nFrames: 4\nFrame Time: 0.1\n"
    text += "\n".join(" ".join(repr(float(v)) for v in row) for row in data) + "\n"
    sk, m = parse_bvh_string(text)
    start = 0
    for k, order in enumerate(orders):
        ref = Rotation.from_euler(order, angles[:, start : start + len(order)], degrees=True)
        same_rotations(m.pose.rotations[:, k + 1], np.roll(ref.as_quat(), 1, axis=-1), atol=1e-12)
        start += len(order)
    # and back: saved angles describe the same rotations
    sk2, m2 = parse_bvh_string(format_bvh_string(sk, m, decimals=9))
    same_rotations(m2.pose.rotations, m.pose.rotations, atol=1e-8)


# ---- skeletons built in code ---------------------------------------------------------------------


def test_code_built_skeleton_saves_and_loads(tmp_path):
    rng = np.random.default_rng(2)
    # not depth-first: bone 2 (b) comes before a's child a1 in storage but after it in the file
    names = ["root", "a", "b", "a1", "a1_tip", "b1"]
    parents = [-1, 0, 0, 1, 3, 2]
    offsets = rng.normal(size=(6, 3))
    sk = Skeleton(names, parents, offsets, end_sites=[False, False, False, False, True, False])
    frames = 30
    q = random_quaternions(rng, frames * 6).reshape(frames, 6, 4)
    q[:, 4] = [1, 0, 0, 0]  # End Sites carry no rotation
    q[5, 1] = [np.sqrt(0.5), 0, np.sqrt(0.5), 0]  # a gimbal lock of the default Z Y X order
    root = rng.normal(size=(frames, 3)) * 10
    tr = np.repeat(offsets[None], frames, axis=0)
    tr[:, 5] += rng.normal(size=(frames, 3))  # b1 slides: it needs position channels
    motion = Motion(Pose(root, q, tr), fps=24)
    path = tmp_path / "code.bvh"
    save_bvh(path, sk, motion)
    sk2, m2 = load_bvh(path)
    assert sk2.names == ("root", "a", "a1", "a1_End", "b", "b1")
    assert sk2.channels[0] == (
        "Xposition",
        "Yposition",
        "Zposition",
        "Zrotation",
        "Yrotation",
        "Xrotation",
    )
    assert sk2.channels[1] == ("Zrotation", "Yrotation", "Xrotation")
    assert sk2.channels[5] == (
        "Xposition",
        "Yposition",
        "Zposition",
        "Zrotation",
        "Yrotation",
        "Xrotation",
    )
    assert sk2.channels[3] == () and sk2.end_sites[3]
    order = [0, 1, 3, 4, 2, 5]  # file bone k is code bone order[k]
    assert m2.fps == pytest.approx(24, rel=1e-9)
    np.testing.assert_allclose(sk2.offsets, offsets[order], rtol=1e-12)
    same_rotations(m2.pose.rotations[:, [0, 1, 2, 4, 5]], q[:, [0, 1, 3, 2, 5]], atol=1e-7)
    np.testing.assert_allclose(
        numpy_fk(sk2, m2.pose), numpy_fk(sk, motion.pose)[:, order], atol=1e-5
    )


def test_save_refuses_what_bvh_cannot_hold(tmp_path):
    sk, m = parse_bvh_string(SMALL)
    q = np.asarray(m.pose.rotations).copy()
    # a translation on child1, which has no position channels
    tr = np.repeat(np.asarray(sk.offsets)[None], 2, axis=0)
    tr[1, 1, 0] += 0.5
    with pytest.raises(BVHError, match="'child1' has no Xposition channel.*frame 1"):
        format_bvh_string(sk, Motion(Pose(m.pose.root_position, q, tr), 2.0))
    # a Y rotation on a joint with only Z and X channels
    sk_zx, m_zx = parse_bvh_string(
        SMALL.replace("CHANNELS 3 Xrotation Yrotation Zrotation", "CHANNELS 2 Zrotation Xrotation")
        .replace("10 20 30 40 50 60", "10 20 30 40 50")
        .replace("15 25 35 45 55 65", "15 25 35 45 55")
    )
    q = np.asarray(m_zx.pose.rotations).copy()
    q[0, 1] = np.roll(Rotation.from_euler("y", 10, degrees=True).as_quat(), 1)
    with pytest.raises(BVHError, match="'child1' has rotation channels only about ZX.*frame 0"):
        format_bvh_string(sk_zx, Motion(Pose(m_zx.pose.root_position, q), 2.0))
    bad = Skeleton(["root", "a{"], [-1, 0], np.zeros((2, 3)))
    with pytest.raises(BVHError, match="bone name 'a{'"):
        format_bvh_string(
            bad, Motion(Pose(np.zeros((1, 3)), np.tile([1.0, 0, 0, 0], (1, 2, 1))), 30)
        )
    with pytest.raises(ValueError, match="root_offset"):
        format_bvh_string(sk, m, root_offset="absolute")
    with pytest.raises(ValueError, match="root_offset"):
        parse_bvh_string(SMALL, root_offset="absolute")


# ---- atomic saves -----------------------------------------------------------------------------


def _dir_listing(folder: Path) -> list[str]:
    return sorted(os.listdir(folder))


def test_failed_save_leaves_the_old_file_untouched(tmp_path, monkeypatch):
    sk, m = parse_bvh_string(SMALL)
    path = tmp_path / "keep.bvh"
    save_bvh(path, sk, m)
    before = path.read_bytes()
    mode = path.stat().st_mode

    q = np.asarray(m.pose.rotations).copy()
    q[1, 2, 0] = np.nan
    with pytest.raises(BVHError, match=rf"^{re.escape(str(path))}: .*NaN.*'child1_End' at frame 1"):
        save_bvh(path, sk, Motion(Pose(m.pose.root_position, q), m.fps))
    root = np.asarray(m.pose.root_position).copy()
    root[0, 1] = np.inf
    with pytest.raises(BVHError, match="root_position.*frame 0"):
        save_bvh(path, sk, Motion(Pose(root, m.pose.rotations), m.fps))
    assert path.read_bytes() == before and _dir_listing(tmp_path) == ["keep.bvh"]

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(bvh_module.os, "replace", broken_replace)
    with pytest.raises(OSError, match=re.escape(str(path))):
        save_bvh(path, sk, m)
    monkeypatch.undo()
    assert path.read_bytes() == before and _dir_listing(tmp_path) == ["keep.bvh"]
    assert path.stat().st_mode == mode

    with pytest.raises(FileNotFoundError, match="missing"):
        save_bvh(tmp_path / "missing" / "x.bvh", sk, m)
    with pytest.raises(NotADirectoryError):
        save_bvh(path / "x.bvh", sk, m)  # the "folder" is a file
    (tmp_path / "folder.bvh").mkdir()
    with pytest.raises(IsADirectoryError):
        save_bvh(tmp_path / "folder.bvh", sk, m)
    assert _dir_listing(tmp_path) == ["folder.bvh", "keep.bvh"] and path.read_bytes() == before


def test_save_keeps_normal_permissions(tmp_path):
    sk, m = parse_bvh_string(SMALL)
    save_bvh(tmp_path / "new.bvh", sk, m)
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "new.bvh").stat().st_mode & 0o777 == 0o666 & ~umask


# ---- bad input ----------------------------------------------------------------------------------


def _edit(old: str, new: str) -> str:
    assert old in SMALL
    return SMALL.replace(old, new, 1)


BAD = {
    # name: (file text or bytes, line, expected text in the message)
    "empty": (b"", 1, "empty file, expected 'HIERARCHY'"),
    "blank": (b"\n \t\n\n", 1, "empty file"),
    "binary": (bytes(range(256)) * 8, 1, "binary data (byte 0x00)"),
    "png": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", 2, "binary data (byte 0x1a)"),
    "not bvh": (
        b"hello world\n",
        1,
        "expected 'HIERARCHY' at the start of a BVH file, got 'hello'",
    ),
    "truncated hierarchy": (
        SMALL[: SMALL.index("\t\tEnd Site")],
        9,
        "unexpected end of file, expected '}' closing JOINT child1 (opened at line 6)",
    ),
    "truncated in OFFSET": (SMALL[: SMALL.index(" 5.0 0.0")], 8, "expected 3 numbers after OFFSET"),
    "missing {": (
        _edit("\tJOINT child1\n\t{\n", "\tJOINT child1\n"),
        7,
        "expected '{' after JOINT child1, got 'OFFSET'",
    ),
    "missing }": (
        _edit("\t\t}\n\t}\n", "\t\t}\n"),
        15,
        "expected '}' closing ROOT base (opened at line 2) before MOTION",
    ),
    "extra }": (
        _edit("}\nMOTION", "}\n}\nMOTION"),
        16,
        "expected 'MOTION' after the hierarchy, got '}'",
    ),
    "unknown channel": (
        _edit("Yrotation Xrotation", "Wrotation Xrotation"),
        5,
        "unknown channel name 'Wrotation' in ROOT base",
    ),
    "too few channel names": (
        _edit(
            "CHANNELS 3 Xrotation Yrotation Zrotation", "CHANNELS 4 Xrotation Yrotation Zrotation"
        ),
        10,
        "expected 4 channel names after CHANNELS 4 in JOINT child1, got only 3 before 'End'",
    ),
    "channel count": (
        _edit("CHANNELS 3", "CHANNELS three"),
        9,
        "expected a channel count after CHANNELS, got 'three'",
    ),
    "duplicate channel": (
        _edit("Zrotation Yrotation Xrotation", "Zrotation Zrotation Xrotation"),
        5,
        "channel Zrotation is listed twice",
    ),
    "bad OFFSET": (
        _edit("OFFSET 0.0 5.0 0.0", "OFFSET 0.0 five 0.0"),
        8,
        "expected 3 numbers after OFFSET in JOINT child1, got 'five'",
    ),
    "nan OFFSET": (_edit("OFFSET 0.0 5.0 0.0", "OFFSET 0.0 nan 0.0"), 8, "not a finite number"),
    "no OFFSET": (
        _edit("\t\t\tOFFSET 0.0 3.0 0.0\n", ""),
        12,
        "End Site of child1 (line 10) has no OFFSET",
    ),
    "no joint name": (_edit("JOINT child1", "JOINT"), 6, "expected a joint name after JOINT"),
    "duplicate name": (
        _edit("JOINT child1", "JOINT base"),
        6,
        "duplicate joint name 'base' (first at line 2)",
    ),
    "second root": (_edit("MOTION", "ROOT again\n{\nOFFSET 0 0 0\n}\nMOTION"), 16, "a second ROOT"),
    "no MOTION": (SMALL[: SMALL.index("MOTION")], 15, "unexpected end of file, expected 'MOTION'"),
    "no Frames": (
        _edit("Frames: 2\n", ""),
        17,
        "expected 'Frames: <count>', got 'Frame Time: 0.5'",
    ),
    "negative frames": (
        _edit("Frames: 2", "Frames: -1"),
        17,
        "the frame count must be 0 or more, got -1",
    ),
    "fractional frames": (_edit("Frames: 2", "Frames: 2.5"), 17, "expected an integer frame count"),
    "no Frame Time": (SMALL[: SMALL.index("Frame Time")], 17, "expected 'Frame Time: <seconds>'"),
    "zero Frame Time": (
        _edit("Frame Time: 0.5", "Frame Time: 0"),
        18,
        "positive number of seconds",
    ),
    "tiny Frame Time": (_edit("Frame Time: 0.5", "Frame Time: 5e-324"), 18, "positive number"),
    "odd digit": (_edit("CHANNELS 3", "CHANNELS \u00b3"), 9, "expected a channel count"),
    "huge count, no channels": (
        "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n}\nMOTION\nFrames: 999999999999\nFrame Time: 1\n",
        8,
        "expected 999999999999 frames",
    ),
    "missing value": (
        _edit("4 5 6 15 25 35 45 55 65", "4 5 6 15 25 35 45 55"),
        20,
        "frame 1 has 8 values, expected 9",
    ),
    "extra value": (_edit("1 2 3 10", "1 2 3 0 10"), 19, "frame 0 has 10 values, expected 9"),
    "non-numeric": (
        _edit("4 5 6 15", "4 5 abc 15"),
        20,
        "frame 1: expected a number for base Zposition, got 'abc'",
    ),
    "nan": (
        _edit("10 20 30 40 50 60", "10 20 30 nan 50 60"),
        19,
        "frame 0: child1 Xrotation is 'nan', expected a finite number",
    ),
    "inf": (_edit("4 5 6", "4 -inf 6"), 20, "base Yposition is '-inf', expected a finite number"),
    "fewer frames": (
        _edit("Frames: 2", "Frames: 3"),
        20,
        "expected 3 frames ('Frames:' at line 17), but the file ends after 2",
    ),
    "more frames": (
        _edit("Frames: 2", "Frames: 1"),
        20,
        "more data rows than the 1 frames declared",
    ),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_raises_bvh_error_naming_the_line(case, tmp_path):
    content, line, expected = BAD[case]
    path = tmp_path / "bad.bvh"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(BVHError) as info:
        load_bvh(path)
    err = info.value
    assert isinstance(err, ValueError)
    assert str(err).startswith(f"{path}:{line}: "), str(err)
    assert expected in str(err)
    assert err.line == line and err.path == str(path)


def test_every_truncation_raises_only_bvh_error():
    for k in range(len(SMALL)):
        try:
            parse_bvh_string(SMALL[:k])
        except BVHError:
            pass


TOKENS = ["{", "}", "JOINT", "End", "Site", "OFFSET", "CHANNELS", "3", "7", "-1", "nan", "1e999"]
TOKENS += ["x", "MOTION", "ROOT", "Frames:", "Time:", "Xrotation", "Xposition", "", "\n", "\x00"]


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_mutated_files_raise_only_bvh_error(data):
    parts = re.split(r"(\s+)", SMALL)
    words = [i for i, p in enumerate(parts) if p and not p.isspace()]
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.sampled_from(words))
        parts[i] = data.draw(st.sampled_from(TOKENS))
    try:
        parse_bvh_string("".join(parts))
    except BVHError as e:
        assert re.match(r"<string>:\d+: ", str(e))


# ---- the block reader: same values and messages as a whole-file, token-by-token read --------


def old_pose(path: Path):
    """The MOTION block as the reader always read it, whole: every token through float()
    (np.array of strings), every rotation order converted over all frames at once."""
    joints, data, _ = reference_read(path)
    nb = len(joints)
    root = np.tile(joints[0]["offset"], (len(data), 1))
    rotations = np.tile([1.0, 0, 0, 0], (len(data), nb, 1))
    translations = None
    col = 0
    for i, j in enumerate(joints):
        rot, axes = [], ""
        for c in j["channels"]:
            axis = "XYZ".index(c[0].upper())
            if c.lower().endswith("position"):
                if i == 0:
                    root[:, axis] = data[:, col]
                else:
                    if translations is None:
                        translations = np.tile([jj["offset"] for jj in joints], (len(data), 1, 1))
                    translations[:, i, axis] = data[:, col]
            else:
                rot.append(col)
                axes += c[0].lower()
            col += 1
        if rot:
            rotations[:, i] = _npquat.from_euler(data[:, rot], axes)
    return root, rotations, translations


def bits(a) -> np.ndarray:
    return np.asarray(a, np.float64).view(np.uint64)


def same_pose_bits(pose, root, rotations, translations) -> None:
    np.testing.assert_array_equal(bits(pose.root_position), bits(root))
    np.testing.assert_array_equal(bits(pose.rotations), bits(rotations))
    assert (pose.translations is None) == (translations is None)
    if translations is not None:
        np.testing.assert_array_equal(bits(pose.translations), bits(translations))


def chunks_pose(path, chunk, **kw) -> Pose:
    parts = list(iter_bvh(path, chunk, **kw))
    assert all(len(p.rotations) == chunk for p in parts[:-1])
    t = [p.translations for p in parts]
    return Pose(
        np.concatenate([p.root_position for p in parts]),
        np.concatenate([p.rotations for p in parts]),
        None if t[0] is None else np.concatenate(t),
    )


@pytest.mark.parametrize("name", ALL_FILES)
def test_values_are_bit_identical_to_a_whole_file_token_by_token_read(loaded, name):
    path = shared_file("bvh", name)
    _, motion, _ = loaded(name)
    want = old_pose(path)
    same_pose_bits(motion.pose, *want)
    same_pose_bits(chunks_pose(path, 1000), *want)


POSITIONS = """HIERARCHY
ROOT base
{
OFFSET 0 0 0
CHANNELS 3 Xposition Yposition Zposition
JOINT child
{
OFFSET 0 1 0
CHANNELS 3 Xposition Yposition Zposition
End Site
{
OFFSET 0 1 0
}
}
}
MOTION
Frames: %d
Frame Time: 0.1
"""
TOKENS_OK = ["1e-05", "-0", "+1", ".5", "5.", "007", "-0.0", "1E+3", "2.5e2", "-.25e-1"]


def odd_text(rng, frames: int, tokens: tuple[str, ...], seps: tuple[str, ...]):
    """MOTION rows of 6 values with tabs, runs of spaces, trailing blanks, blank lines and
    every line end, and the values float() reads from them."""
    values, out = [], [POSITIONS % frames]
    seps, ends = [" ", "\t", "  ", " \t ", *seps], ["\n", "\r\n", "\r"]
    for _ in range(frames):
        toks = [
            str(rng.choice(TOKENS_OK + list(tokens))) if rng.random() < 0.4 else repr(float(v))
            for v in rng.normal(size=6) * 10.0 ** rng.integers(-6, 6)
        ]
        values.append([float(t) for t in toks])
        row = "".join(t + str(rng.choice(seps)) for t in toks)[: -1 if rng.random() < 0.5 else None]
        out.append(row + str(rng.choice(ends)))
        if rng.random() < 0.2:
            out.append(str(rng.choice(["", " ", "\t "])) + str(rng.choice(ends)))
    return "".join(out), np.asarray(values)


@pytest.mark.parametrize("block", [1, 7, 64, None])
@pytest.mark.parametrize(
    "tokens, seps", [((), ()), (("1_000", "\u0661\u0662"), ()), ((), ("\x0b", "\x0c"))]
)
def test_odd_formatting_reads_what_float_reads(tmp_path, monkeypatch, block, tokens, seps):
    # "1_000" and Arabic-Indic digits are numbers to float(), vertical tab and form feed are
    # white space to str.split: blocks holding them go the exact way, the others numpy's
    if block:
        monkeypatch.setattr(bvh_motion, "BLOCK", block)
    text, values = odd_text(np.random.default_rng(block or 0), 40, tokens, seps)
    path = tmp_path / "odd.bvh"
    path.write_bytes(text.encode())
    poses = [parse_bvh_string(text)[1].pose, load_bvh(path)[1].pose]
    poses += [chunks_pose(path, chunk) for chunk in (1, 3, 40)]
    for pose in poses:
        np.testing.assert_array_equal(bits(pose.root_position), bits(values[:, :3]))
        np.testing.assert_array_equal(bits(pose.translations[:, 1]), bits(values[:, 3:]))


@pytest.mark.parametrize("space", ["\u00a0", "\x85"])
@pytest.mark.parametrize("encoding", ["utf-8", "latin-1"])
def test_other_white_space_in_the_motion_block_of_either_encoding(tmp_path, space, encoding):
    """White space str.split knows (no-break space, NEL) between values, decoded as the whole
    file is: Latin-1 where the bytes are not UTF-8, found only in the MOTION block."""
    text = POSITIONS % 2 + f"1{space}2 3 4 5 6\n7 8 9 10 11{space}12\n"
    path = tmp_path / "space.bvh"
    path.write_bytes(text.encode(encoding))
    for pose in (load_bvh(path)[1].pose, chunks_pose(path, 1)):
        np.testing.assert_array_equal(pose.root_position, [[1, 2, 3], [7, 8, 9]])


def test_every_short_token_reads_as_float_reads_it():
    """Every token of up to 4 characters of "1.+-eE" (and a few others): the value float()
    gives, or the message naming the token."""
    head = POSITIONS.replace("CHANNELS 3 Xposition Yposition Zposition", "CHANNELS 1 Xposition")
    head = head.replace("CHANNELS 1 Xposition", "CHANNELS 3 Xposition Yposition Zposition", 1)
    alphabet = "1.+-eE"
    tokens = ["".join(t) for n in range(1, 5) for t in itertools.product(alphabet, repeat=n)]
    tokens += ["nan", "-inf", "infinity", "1e999", "0x10", "1,5", "1_0", "_1", "1__0", "\u0661"]
    for tok in tokens:
        text = head % 1 + f"0 0 0 {tok}\n"
        try:
            want = float(tok)
        except ValueError:
            with pytest.raises(
                BVHError, match=re.escape(f"expected a number for child Xposition, got {tok!r}")
            ):
                parse_bvh_string(text)
            continue
        if not np.isfinite(want):
            with pytest.raises(
                BVHError, match=re.escape(f"child Xposition is {tok!r}, expected a finite")
            ):
                parse_bvh_string(text)
            continue
        _, m = parse_bvh_string(text)
        assert bits(m.pose.translations[0, 1, 0]) == bits(want), tok


# two problems: the message load_bvh always gave (the row count first, then a row of the wrong
# length, then a token that is not a number, then a non-finite value), wherever each is
ROWS = ["1 2 3 10 20 30 40 50 60", "4 5 6 15 25 35 45 55 65"] * 3
TWO_PROBLEMS = {
    "nan, then a short row": ({0: "1 2 3 nan 20 30 40 50 60", 5: "4 5 6"}, 6, 24, "frame 5 has 3"),
    "a bad token, then a short row": (
        {1: "4 x 6 15 25 35 45 55 65", 4: "1"},
        6,
        23,
        "frame 4 has 1",
    ),
    "nan, then a bad token": (
        {0: "nan " + ROWS[0][2:], 5: "4 5 6 15 25 35 45 55 q"},
        6,
        24,
        "got 'q'",
    ),
    "inf, then 1e999": ({1: "4 5 inf " + ROWS[1][6:], 3: "1e999 " + ROWS[3][2:]}, 6, 20, "'inf'"),
    "a short row, then too few": ({0: "1"}, 7, 24, "expected 7 frames"),
    "a bad token, then too many": ({1: "4 x 6 15 25 35 45 55 65"}, 5, 24, "more data rows"),
}


@pytest.mark.parametrize("case", list(TWO_PROBLEMS))
@pytest.mark.parametrize("block, end", [(16, "\r\n"), (None, "\n")])
def test_the_gravest_problem_is_reported_wherever_it_is(tmp_path, monkeypatch, case, block, end):
    if block:
        monkeypatch.setattr(bvh_motion, "BLOCK", block)
    edits, frames, line, expected = TWO_PROBLEMS[case]
    rows = [edits.get(k, r) for k, r in enumerate(ROWS)]
    head = SMALL.split("Frames:")[0] + f"Frames: {frames}\nFrame Time: 0.5\n"
    path = tmp_path / "two.bvh"
    last = "" if block else "\n"  # the last line ends without a line end: it counts all the same
    path.write_bytes((head + "\n".join(rows) + last).replace("\n", end).encode())
    for read in (lambda: load_bvh(path), lambda: list(iter_bvh(path, 1))):
        with pytest.raises(BVHError) as info:
            read()
        assert info.value.line == line and expected in str(info.value), str(info.value)


@pytest.mark.parametrize("case", list(BAD))
def test_chunks_raise_what_load_bvh_raises(case, tmp_path):
    content, line, expected = BAD[case]
    path = tmp_path / "bad.bvh"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(BVHError) as info:
        list(iter_bvh(path, 1))
    assert str(info.value).startswith(f"{path}:{line}: ") and expected in str(info.value)


def test_chunks_of_files_with_boms_crlf_and_no_channels(tmp_path):
    path = tmp_path / "bom.bvh"
    path.write_bytes(b"\xef\xbb\xbf" + SMALL.replace("\n", "\r\n").encode())
    sk, m = load_bvh(path)
    chunks = iter_bvh(path, 1)
    assert chunks.skeleton.names == sk.names and chunks.num_frames == 2 and chunks.fps == m.fps
    for _ in range(2):  # each pass reads the file again
        same_pose_bits(chunks_pose(path, 1), m.pose.root_position, m.pose.rotations, None)
    text = "HIERARCHY\nROOT a\n{\nOFFSET 1 2 3\n}\nMOTION\nFrames: 3\nFrame Time: 1\n\n\n\n"
    path.write_text(text)
    parts = list(iter_bvh(path, 2))
    assert [len(p.rotations) for p in parts] == [2, 1]
    np.testing.assert_array_equal(parts[1].root_position, [[1, 2, 3]])
    with pytest.raises(ValueError, match="chunk"):
        iter_bvh(path, 0)


def test_chunked_reading_is_bounded_by_the_chunk(tmp_path):
    """Peak memory while reading 4096-frame chunks (numpy arrays) is the same for a take 4
    times longer; load_bvh's grows with it."""
    import tracemalloc

    rows = "\n".join(ROWS[:2]) + "\n"
    peaks = {}
    for frames in (20_000, 80_000):
        path = tmp_path / f"long{frames}.bvh"
        path.write_text(
            SMALL.split("Frames:")[0]
            + f"Frames: {frames}\nFrame Time: 0.01\n"
            + rows * (frames // 2)
        )
        for how, read in (
            ("chunks", lambda p=path: sum(len(x[1]) for x in iter_bvh(p, 4096).arrays())),
            ("whole", lambda p=path: load_bvh(p)),
        ):
            tracemalloc.start()
            read()
            peaks[how, frames] = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
    assert peaks["chunks", 80_000] < 1.3 * peaks["chunks", 20_000], peaks
    assert peaks["whole", 80_000] > 3 * peaks["whole", 20_000], peaks
    assert peaks["chunks", 80_000] < peaks["whole", 80_000] / 2, peaks


def test_batch_fk_streams_a_bvh_file_to_the_same_npz(tmp_path):
    """`batch fk`'s chunk-by-chunk path (FK.load, then run_clip) writes what FK of the whole
    loaded clip writes: the same bytes for any chunk size, and the same values within float32
    rounding as FK of the loaded clip (the streamed path converts the file's Euler angles in
    float32 inside its program, the loader in float64)."""
    from jaxik.batch import FK, find_clips
    from jaxik.io import load_character

    lib = tmp_path / "lib"
    lib.mkdir()
    sk, m = load_bvh(shared_file("bvh", "fairmotion_sinusoidal.bvh"))
    save_bvh(lib / "a.bvh", sk, m)
    (clip,) = find_clips(lib)
    job = FK(rotations=True, chunk=64)
    streamed = job.load(clip)
    assert streamed.num_frames == m.num_frames
    a = job.run_clip(streamed, clip, tmp_path / "stream")
    other = FK(chunk=1000)  # positions only: a program of its own
    c = other.run_clip(other.load(clip), clip, tmp_path / "stream1000")
    b = job.run_clip(load_character(clip.path), clip, tmp_path / "whole")
    assert a.outputs == b.outputs == c.outputs and a.frames == b.frames and a.info == b.info
    with (
        np.load(tmp_path / "stream" / a.outputs[0]) as x,
        np.load(tmp_path / "stream1000" / c.outputs[0]) as z,
        np.load(tmp_path / "whole" / b.outputs[0]) as y,
    ):
        assert x.files == y.files and set(z.files) == set(x.files) - {"rotations"}
        for k in x.files:
            assert x[k].dtype == y[k].dtype
            if k in z.files:
                np.testing.assert_array_equal(x[k], z[k])
            if x[k].dtype.kind == "f" and x[k].ndim == 3:
                scale = float(np.abs(y[k]).max())
                eps = float(np.finfo(np.float32).eps)
                np.testing.assert_allclose(x[k], y[k], rtol=0, atol=16 * eps * scale)
            else:
                np.testing.assert_array_equal(x[k], y[k])
    assert sorted(os.listdir(tmp_path / "stream")) == ["a.bvh.npz"]  # no temporary left


@pytest.mark.parametrize("root_offset", ["replace", "add"])
@pytest.mark.parametrize(
    "text",
    [MESSY, POSITIONS % 3 + "1 2 3 4 5 6\n-1 0 2 0.5 -3 7\n9 8 7 6 5 4\n"],
    ids=["messy", "positions"],
)
def test_rows_converted_in_jax_equal_the_readers_arrays(tmp_path, text, root_offset):
    """`batch fk` converts BVH rows to poses inside its XLA program (`rows_pose`, float32):
    on mixed orders, one- and two-axis joints, position channels on a
    non-root joint, a joint without channels and both root modes, it gives the reader's
    float64 arrays to float32 rounding."""
    import jax
    import jax.numpy as jnp

    # internal: the JAX twin of PoseLayout.arrays, checked against it
    from jaxik.batch._fk import rows_pose

    path = tmp_path / "t.bvh"
    path.write_text(text)
    chunks = iter_bvh(path, 2, root_offset=root_offset)
    key = chunks.layout.key()
    offsets = jnp.asarray(chunks.skeleton.offsets, jnp.float32)
    convert = jax.jit(lambda d: rows_pose(key, offsets, d))
    seen = 0
    for data in chunks.rows():
        root, rot, trans = chunks.layout.arrays(data)
        got = convert(jnp.asarray(data, jnp.float32))
        scale = max(1.0, float(np.abs(root).max()))
        np.testing.assert_allclose(np.asarray(got.root_position), root, rtol=0, atol=1e-6 * scale)
        np.testing.assert_allclose(np.asarray(got.rotations), rot, rtol=0, atol=1e-6)
        assert (got.translations is None) == (trans is None)
        if trans is not None:
            np.testing.assert_allclose(np.asarray(got.translations), trans, rtol=0, atol=1e-5)
        seen += len(data)
    assert seen == chunks.num_frames
    assert seen == load_bvh(path, root_offset=root_offset)[1].num_frames
