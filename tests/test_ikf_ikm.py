""".ikf and .ikm: bit-exact round trips, a reader written from docs/formats.md, corruption."""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_bvh_files, shared_file
from jaxik.io import FormatError
from jaxik.io.ikf import IKF_MAGIC, iter_ikf, load_ikf, save_ikf
from jaxik.io.ikm import IKM_MAGIC, load_ikm, save_ikm
from jaxik.mesh import Mesh, capsules
from jaxik.pose import Motion, Pose
from jaxik.skeleton import Skeleton

BVH_FILES = shared_bvh_files()


def _bvh():
    from jaxik.io.bvh import format_bvh_string, load_bvh

    return load_bvh, format_bvh_string


# ----------------------------------------------------------------------------------------------
# a reader written from the spec in docs/formats.md alone (struct, no jaxik code)


def spec_read_ikf(data: bytes) -> dict:
    pos = 0

    def take(fmt):
        nonlocal pos
        vals = struct.unpack_from("<" + fmt, data, pos)
        pos += struct.calcsize("<" + fmt)
        return vals if len(vals) > 1 else vals[0]

    def string():
        n = take("H")
        nonlocal pos
        s = data[pos : pos + n].decode()
        pos += n
        return s

    assert data[:8] == b"\x89IKF\r\n\x1a\n"
    pos = 8
    out = {"version": take("I"), "flags": take("I"), "size": take("B"), "up": take("B")}
    out["hand"], _ = take("B"), take("B")
    out["unit"], out["bones"], out["keys"], out["fps"] = take("d"), take("I"), take("I"), take("d")
    out["name"], out["animation"] = string(), string()
    f = "f" if out["size"] == 4 else "d"
    bones = []
    for _ in range(out["bones"]):
        b = {"name": string(), "parent": take("i"), "children": take("I"), "first": take("I")}
        b["flags"] = take("I")
        b["matrix"] = np.array(take(f * 16)).reshape(4, 4)
        b["quat"] = np.array(take(f * 4))
        b["channels"] = string()
        bones.append(b)
    n = take("I")
    out["child_list"] = list(take("I" * n)) if n > 1 else ([take("I")] if n == 1 else [])
    per = 1 + 7 * out["bones"]
    keys = np.array(take(f * per * out["keys"])).reshape(out["keys"], per) if out["keys"] else None
    out["bone_headers"], out["key_block"], out["end"] = bones, keys, pos
    return out


def spec_read_ikm(data: bytes) -> list[dict]:
    pos = 0

    def take(fmt):
        nonlocal pos
        vals = struct.unpack_from("<" + fmt, data, pos)
        pos += struct.calcsize("<" + fmt)
        return vals

    def string():
        nonlocal pos
        (n,) = take("H")
        s = data[pos : pos + n].decode()
        pos += n
        return s

    def arr(dt, shape):
        nonlocal pos
        a = np.frombuffer(data, dt, int(np.prod(shape)), pos).reshape(shape)
        pos += a.nbytes
        return a

    assert data[:8] == b"\x89IKM\r\n\x1a\n"
    pos = 8
    (version,) = take("I")
    (size,) = take("B")
    pos += 3
    nb, count = take("II")
    dt = "<f4" if size == 4 else "<f8"
    meshes = []
    for _ in range(count):
        m = {"name": string()}
        nv, nf, k, nj = take("IIII")
        m["linked"] = []
        for _ in range(nj):
            (b,) = take("I")
            m["linked"].append((b, string(), arr(dt, (4, 4))))
        m["influences"] = arr("<u4", (nv, k))
        m["weights"] = arr(dt, (nv, k))
        m["vertices"] = arr(dt, (nv, 3))
        m["normals"] = arr(dt, (nv, 3))
        m["faces"] = arr("<u4", (nf, 3))
        meshes.append(m)
    assert pos == len(data) and version == 1 and nb > 0
    return meshes


# ----------------------------------------------------------------------------------------------
# BVH -> .ikf -> BVH


@pytest.mark.skipif(not BVH_FILES, reason="shared BVH files are absent")
@pytest.mark.parametrize("path", BVH_FILES, ids=lambda p: p.name)
def test_bvh_ikf_bvh_is_bit_exact(tmp_path, path):
    load_bvh, format_bvh = _bvh()
    sk, mo = load_bvh(path)
    a = save_ikf(tmp_path / "a.ikf", sk, mo, name="take", animation_name=path.stem)
    char = load_ikf(a)
    sk2, mo2 = char.skeleton, char.motion
    assert format_bvh(sk2, mo2) == format_bvh(sk, mo)
    assert (sk2.names, sk2.parents, sk2.end_sites, sk2.channels) == (
        sk.names,
        sk.parents,
        sk.end_sites,
        sk.channels,
    )
    for x, y in [
        (sk.offsets, sk2.offsets),
        (sk.rest_rotations, sk2.rest_rotations),
        (mo.pose.root_position, mo2.pose.root_position),
        (mo.pose.rotations, mo2.pose.rotations),
    ]:
        assert np.array_equal(np.asarray(x), np.asarray(y))
    assert (mo.pose.translations is None) == (mo2.pose.translations is None)
    if mo.pose.translations is not None:
        assert np.array_equal(np.asarray(mo.pose.translations), np.asarray(mo2.pose.translations))
    assert mo2.fps == mo.fps and list(char.animations) == [path.stem]
    # the spec reader sees the same numbers
    spec = spec_read_ikf(a.read_bytes())
    assert spec["end"] == a.stat().st_size
    assert [b["name"] for b in spec["bone_headers"]] == list(sk.names)
    assert [b["parent"] for b in spec["bone_headers"]] == list(sk.parents)
    keys = spec["key_block"].reshape(mo.num_frames, 1 + 7 * sk.num_bones)
    np.testing.assert_array_equal(keys[:, 1:4], np.asarray(mo.pose.root_position))
    np.testing.assert_array_equal(keys[:, 0], np.arange(mo.num_frames) / mo.fps)
    # and a second save is byte for byte the first
    b = save_ikf(tmp_path / "b.ikf", char)
    assert b.read_bytes() == a.read_bytes()


def test_ikf_keeps_gltf_rest_rotations_and_frame(tmp_path):
    from jaxik.io.gltf import load_gltf

    char = load_gltf(shared_file("gltf", "Fox.glb"))
    out = save_ikf(tmp_path / "fox.ikf", char)
    back = load_ikf(out)
    assert back.up_axis == 1 and back.unit == 1.0 and back.name == "Fox"
    assert list(back.animations) == ["Survey"]
    assert np.array_equal(
        np.asarray(back.skeleton.rest_rotations), np.asarray(char.skeleton.rest_rotations)
    )
    spec = spec_read_ikf(out.read_bytes())
    for b, q in zip(spec["bone_headers"], np.asarray(char.skeleton.rest_rotations), strict=True):
        w, x, y, z = q
        r = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        np.testing.assert_allclose(b["matrix"][:3, :3], r, atol=1e-12)
    assert spec["child_list"] == [
        c for i in range(char.skeleton.num_bones) for c in char.skeleton.children(i)
    ]


def _small():
    sk = Skeleton(["root", "a", "b"], [-1, 0, 1], [[0, 1.0, 0], [0, 0.5, 0], [0.5, 0, 0]])
    rot = np.zeros((3, 3, 4))
    rot[..., 0] = 1.0
    rot[1, 1] = [np.cos(0.3), np.sin(0.3), 0, 0]
    rot[2, 2] = [np.cos(0.4), 0, 0, np.sin(0.4)]
    root = np.array([[0, 1.0, 0], [0.1, 1.0, 0], [0.2, 1.1, 0]])
    return sk, Motion(Pose(root, rot), 10.0)


def test_skeleton_only_and_float32(tmp_path):
    sk, mo = _small()
    back = load_ikf(save_ikf(tmp_path / "s.ikf", sk))
    assert back.animations == {}
    with pytest.raises(ValueError, match="has no animations"):
        _ = back.motion
    sk32 = Skeleton(sk.names, sk.parents, np.asarray(sk.offsets, np.float32))
    mo32 = mo.pose.astype(np.float32)
    p = save_ikf(tmp_path / "s32.ikf", sk32, Motion(mo32, mo.fps))
    assert spec_read_ikf(p.read_bytes())["size"] == 4
    back = load_ikf(p)
    assert np.asarray(back.skeleton.offsets).dtype == np.float32
    assert np.array_equal(np.asarray(back.motion.pose.rotations), np.asarray(mo32.rotations))


def test_left_handed_file_is_mirrored(tmp_path):
    sk, mo = _small()
    p = save_ikf(tmp_path / "r.ikf", sk, mo)
    data = bytearray(p.read_bytes())
    data[18] = 1  # header.handedness = left
    q = tmp_path / "l.ikf"
    q.write_bytes(bytes(data))
    right, left = load_ikf(p), load_ikf(q)
    from jaxik.fk import fk

    a = np.asarray(fk(right.skeleton, right.motion.pose).positions)
    b = np.asarray(fk(left.skeleton, left.motion.pose).positions)
    np.testing.assert_allclose(b, a * [1, 1, -1], atol=1e-12)


def test_uneven_key_times_are_resampled(tmp_path):
    sk, mo = _small()
    p = save_ikf(tmp_path / "k.ikf", sk, mo)
    data = bytearray(p.read_bytes())
    per = (1 + 7 * sk.num_bones) * 8
    start = len(data) - 3 * per
    struct.pack_into("<d", data, start + 2 * per, 0.3)  # keys at 0, 0.1, 0.3 s
    q = tmp_path / "k2.ikf"
    q.write_bytes(bytes(data))
    m = load_ikf(q).motion
    assert m.num_frames == 4 and m.fps == 10.0
    root = np.asarray(m.pose.root_position)
    expected = np.asarray(mo.pose.root_position)
    np.testing.assert_allclose(root[2], 0.5 * (expected[1] + expected[2]), atol=1e-12)
    # rotations: halfway on the arc between keys 1 and 2 (bone b turns 0 -> 0.8 rad about Z)
    q_b = np.asarray(m.pose.rotations)[2, 2]
    np.testing.assert_allclose(2 * np.arctan2(q_b[3], q_b[0]), 0.4, atol=1e-12)


def test_save_is_atomic(tmp_path):
    sk, mo = _small()
    target = tmp_path / "keep.ikf"
    target.write_bytes(b"old")
    bad = Motion(Pose(mo.pose.root_position, mo.pose.rotations[:, :2]), 10.0)
    with pytest.raises(ValueError, match="expected"):
        save_ikf(target, sk, bad)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.ikf"]


# ----------------------------------------------------------------------------------------------
# .ikm


@pytest.fixture(scope="module")
def gltf_char():
    from jaxik.io.gltf import load_gltf

    return load_gltf(shared_file("gltf", "CesiumMan.glb"))


def test_ikm_round_trip_is_bit_exact(tmp_path, gltf_char):
    from jaxik.examples import default_skeleton

    for sk, meshes in [
        (default_skeleton(), (capsules(default_skeleton()),)),
        (gltf_char.skeleton, gltf_char.meshes),
    ]:
        a = save_ikm(tmp_path / "a.ikm", meshes, sk)
        back = load_ikm(a, sk)
        assert save_ikm(tmp_path / "b.ikm", back, sk).read_bytes() == a.read_bytes()
        spec = spec_read_ikm(a.read_bytes())
        for m, m2, s in zip(meshes, back, spec, strict=True):
            assert m2.name == m.name and m2.bones == m.bones
            for f in ("vertices", "normals", "faces", "influences", "weights", "inverse_bind"):
                assert np.array_equal(np.asarray(getattr(m, f)), np.asarray(getattr(m2, f))), f
            np.testing.assert_array_equal(s["vertices"], np.asarray(m.vertices))
            np.testing.assert_array_equal(s["faces"], np.asarray(m.faces))
            assert [b for b, _, _ in s["linked"]] == list(m.bones)
            assert [n for _, n, _ in s["linked"]] == [sk.names[b] for b in m.bones]


def test_ikm_float32_and_unnormalised_weights(tmp_path):
    sk, _ = _small()
    m = capsules(sk).astype(np.float32)
    w = np.asarray(m.weights).copy()
    w[:5] = 0.5
    m = Mesh(m.vertices, m.faces, m.influences, w, m.bones, m.inverse_bind, m.normals, "half")
    p = save_ikm(tmp_path / "h.ikm", m, sk)
    with pytest.warns(UserWarning, match="5 of .* vertices have skin weights summing"):
        (back,) = load_ikm(p)
    assert np.asarray(back.vertices).dtype == np.float32
    np.testing.assert_allclose(np.asarray(back.weights).sum(axis=1), 1.0, atol=1e-6)


def test_ikm_checks_the_skeleton(tmp_path):
    sk, _ = _small()
    p = save_ikm(tmp_path / "c.ikm", capsules(sk), sk)
    other = Skeleton(["root", "x", "b"], [-1, 0, 1], np.asarray(sk.offsets))
    with pytest.raises(FormatError, match=r"linked_bones\[1\]\.name.*'a' in the file but 'x'"):
        load_ikm(p, other)
    four = Skeleton(["r", "a", "b", "c"], [-1, 0, 1, 2], np.ones((4, 3)))
    with pytest.raises(FormatError, match="header.bone_count.*3 bones but the skeleton has 4"):
        load_ikm(p, four)


# ----------------------------------------------------------------------------------------------
# corrupted files: offsets below come from the layout in docs/formats.md


@pytest.fixture(scope="module")
def ikf_bytes(tmp_path_factory) -> bytes:
    sk, mo = _small()
    return save_ikf(
        tmp_path_factory.mktemp("ikf") / "ok.ikf", sk, mo, name="", animation_name=""
    ).read_bytes()


def _ikf_bone0_offset() -> int:
    return 44 + 2 + 2  # after the fixed header and two empty strings


@pytest.mark.parametrize(
    "case, match",
    [
        ("truncated_header", r"header\.unit, byte offset 20: needs 8 bytes"),
        ("truncated_keys", r"header\.key_count, byte offset 32: 3 keys of \d+ bytes need"),
        ("empty", r"field magic, byte offset 0: bad magic"),
        ("magic", r"field magic, byte offset 0: bad magic"),
        ("version", r"field header\.version, byte offset 8: unknown version 7"),
        ("scalar", r"header\.scalar_size, byte offset 16: scalar size 3"),
        ("bone_count", r"header\.bone_count, byte offset 28: 1000000 bones need"),
        ("key_count", r"header\.key_count, byte offset 32: 99999 keys"),
        ("parent", r"bones\[0\]\.parent, byte offset 54: parent index 5 out of range"),
        ("child_list", r"children\.indices\[0\].*children of bone 'root'"),
        ("nan_key", r"keys\[1\]\.bones\[0\]\.displacement.*non-finite"),
        ("nan_time", r"keys\[2\]\.time.*non-finite time"),
        ("norm", r"keys\[2\]\.bones\[1\]\.rotation.*has norm 2, not 1"),
        ("order", r"keys\[2\]\.time.*not strictly increasing"),
        # a late key's non-finite displacement comes before an earlier key's bad norm
        ("precedence", r"keys\[2\]\.bones\[0\]\.displacement.*non-finite"),
        ("trailing", r"field end.*4 unexpected trailing bytes"),
    ],
)
def test_corrupted_ikf_raises_format_error(tmp_path, ikf_bytes, case, match, monkeypatch):
    """Each corruption named by its field and byte offset, by `load_ikf` and by the chunked
    reader (`iter_ikf`, checking one key at a time) alike, with the same message."""
    # internal: the chunked reader checks keys one at a time, so every check crosses chunks
    monkeypatch.setattr("jaxik.io.ikf._CHECK_KEYS", 1)
    d = bytearray(ikf_bytes)
    b0 = _ikf_bone0_offset()
    name_len = struct.unpack_from("<H", d, b0)[0]
    if case == "truncated_header":
        d = d[:24]
    elif case == "truncated_keys":
        d = d[:-10]
    elif case == "empty":
        d = bytearray()
    elif case == "magic":
        d[0:8] = b"IKF-BAD!"
    elif case == "version":
        struct.pack_into("<I", d, 8, 7)
    elif case == "scalar":
        d[16] = 3
    elif case == "bone_count":
        struct.pack_into("<I", d, 28, 10**6)
    elif case == "key_count":
        struct.pack_into("<I", d, 32, 99999)
    elif case == "parent":
        assert b0 + 2 + name_len == 54  # 'root'
        struct.pack_into("<i", d, 54, 5)
    elif case == "child_list":
        per = (1 + 7 * 3) * 8
        child_list = len(d) - 3 * per - 2 * 4  # two u32 indices before the keys
        struct.pack_into("<I", d, child_list, 2)
    elif case == "nan_key":
        per = (1 + 7 * 3) * 8
        struct.pack_into("<d", d, len(d) - 2 * per + 8, float("nan"))
    elif case in ("nan_time", "order"):
        per = (1 + 7 * 3) * 8
        struct.pack_into("<d", d, len(d) - per, float("nan") if case == "nan_time" else 0.05)
    elif case in ("norm", "precedence"):
        per = (1 + 7 * 3) * 8
        key = 1 if case == "precedence" else 2
        rot = len(d) - (3 - key) * per + 8 * (1 + 7 * 1 + 3)  # bone 1's quaternion w
        struct.pack_into("<d", d, rot, 2.0 * struct.unpack_from("<d", d, rot)[0])
        if case == "precedence":
            struct.pack_into("<d", d, len(d) - per + 8, float("inf"))
    elif case == "trailing":
        d += b"\0\0\0\0"
    p = tmp_path / "bad.ikf"
    p.write_bytes(bytes(d))
    with pytest.raises(FormatError, match=match) as err:
        load_ikf(p)
    assert str(p) in str(err.value)
    with pytest.raises(FormatError) as chunked:
        iter_ikf(p, 1)
    assert str(chunked.value) == str(err.value)


@pytest.mark.parametrize("variant", ["float64", "float32", "left-handed", "uneven"])
@pytest.mark.parametrize("chunk", [1, 2, 50])
def test_chunks_of_an_ikf_file_are_load_ikfs_motion(tmp_path, variant, chunk):
    """`iter_ikf`'s chunks, concatenated, are `load_ikf`'s motion bit for bit (root,
    rotations, translations) with its skeleton, rate and animation name: in either precision,
    mirrored from a left-handed file, and resampled from uneven key times."""
    rng = np.random.default_rng(2)
    sk, _ = _small()
    n = 7
    rot = rng.normal(size=(n, 3, 4))
    rot /= np.linalg.norm(rot, axis=-1, keepdims=True)
    trans = np.asarray(sk.offsets) + rng.normal(size=(n, 3, 3)) * 0.1
    mo = Motion(Pose(rng.normal(size=(n, 3)), rot, trans), 10.0)
    if variant == "float32":
        sk = Skeleton(sk.names, sk.parents, np.asarray(sk.offsets, np.float32))
        mo = Motion(mo.pose.astype(np.float32), mo.fps)
    p = save_ikf(tmp_path / "t.ikf", sk, mo, animation_name="walk")
    data = bytearray(p.read_bytes())
    size = 4 if variant == "float32" else 8
    if variant == "left-handed":
        data[18] = 1
    if variant == "uneven":  # the last key 0.3 s late
        per = (1 + 7 * 3) * size
        struct.pack_into("<d", data, len(data) - per, 0.9)
    p.write_bytes(bytes(data))
    want = load_ikf(p)
    got = iter_ikf(p, chunk)
    assert got.animation == "walk" and got.fps == want.motion.fps
    assert got.num_frames == want.motion.num_frames == (10 if variant == "uneven" else n)
    np.testing.assert_array_equal(got.skeleton.offsets, want.skeleton.offsets)
    np.testing.assert_array_equal(got.skeleton.rest_rotations, want.skeleton.rest_rotations)
    parts = list(got.arrays())
    assert max(len(q) for _, q, _ in parts) == min(chunk, got.num_frames)
    for k, field in enumerate(("root_position", "rotations", "translations")):
        whole = np.concatenate([part[k] for part in parts])
        np.testing.assert_array_equal(whole, np.asarray(getattr(want.motion.pose, field)))


@pytest.fixture(scope="module")
def ikm_bytes(tmp_path_factory) -> bytes:
    sk, _ = _small()
    m = capsules(sk, sections=3, rings=1)
    return save_ikm(tmp_path_factory.mktemp("ikm") / "ok.ikm", m, sk).read_bytes()


def _ikm_layout(d: bytes) -> dict:
    """Byte offsets of the first mesh's sections, from the spec."""
    pos = 24
    (n,) = struct.unpack_from("<H", d, pos)
    pos += 2 + n
    nv, nf, k, nj = struct.unpack_from("<IIII", d, pos)
    out = {"counts": pos, "nv": nv, "nf": nf, "k": k, "nj": nj}
    pos += 16
    out["linked"] = pos
    for _ in range(nj):
        (ln,) = struct.unpack_from("<H", d, pos + 4)
        pos += 4 + 2 + ln + 16 * 8
    out["influences"] = pos
    out["weights"] = pos + 4 * nv * k
    out["vertices"] = out["weights"] + 8 * nv * k
    out["faces"] = out["vertices"] + 2 * 8 * nv * 3
    return out


@pytest.mark.parametrize(
    "case, match",
    [
        ("truncated", r"face_count.*need at least \d+ bytes but \d+ remain"),
        ("truncated_end", r"meshes\[0\]\.faces.*needs \d+ bytes but only \d+ remain"),
        ("magic", r"field magic, byte offset 0: bad magic"),
        ("version", r"header\.version, byte offset 8: unknown version 2"),
        ("mesh_count", r"header\.mesh_count, byte offset 20"),
        ("vertex_count", r"meshes\[0\]\.vertex_count.*need at least"),
        ("bone_index", r"meshes\[0\]\.linked_bones\[0\]\.bone.*bone index 9 out of range for 3"),
        ("slot", r"meshes\[0\]\.influences\[0\]\[0\].*slot 77 out of range"),
        ("negative_weight", r"meshes\[0\]\.weights\[1\]\[0\].*negative"),
        ("nan_weight", r"meshes\[0\]\.weights\[0\]\[0\].*not finite"),
        ("face", r"meshes\[0\]\.faces\[0\]\[1\].*vertex index 123456 out of range"),
        ("trailing", r"unexpected trailing bytes"),
    ],
)
def test_corrupted_ikm_raises_format_error(tmp_path, ikm_bytes, case, match):
    d = bytearray(ikm_bytes)
    lay = _ikm_layout(bytes(d))
    if case == "truncated":
        d = d[: len(d) // 2]
    elif case == "truncated_end":
        d = d[:-5]
    elif case == "magic":
        d[1:4] = b"XYZ"
    elif case == "version":
        struct.pack_into("<I", d, 8, 2)
    elif case == "mesh_count":
        struct.pack_into("<I", d, 20, 10**7)
    elif case == "vertex_count":
        struct.pack_into("<I", d, lay["counts"], 10**7)
    elif case == "bone_index":
        struct.pack_into("<I", d, lay["linked"], 9)
    elif case == "slot":
        struct.pack_into("<I", d, lay["influences"], 77)
    elif case == "negative_weight":
        struct.pack_into("<d", d, lay["weights"] + 8 * lay["k"], -0.25)
    elif case == "nan_weight":
        struct.pack_into("<d", d, lay["weights"], float("nan"))
    elif case == "face":
        struct.pack_into("<I", d, lay["faces"] + 4, 123456)
    elif case == "trailing":
        d += b"\1"
    p = tmp_path / "bad.ikm"
    p.write_bytes(bytes(d))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(FormatError, match=match):
            load_ikm(p)


def test_magic_constants_match_the_spec():
    assert IKF_MAGIC == b"\x89IKF\r\n\x1a\n" and IKM_MAGIC == b"\x89IKM\r\n\x1a\n"
    spec = (Path(__file__).resolve().parents[1] / "docs" / "formats.md").read_text()
    assert "89 49 4B 46 0D 0A 1A 0A" in spec and "89 49 4B 4D 0D 0A 1A 0A" in spec


# ----------------------------------------------------------------------------------------------
# plain meshes through trimesh


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl", ".off"])
def test_plain_mesh_round_trip(tmp_path, suffix):
    from jaxik.io.meshfile import load_mesh, save_mesh

    sk, _ = _small()
    mesh = capsules(sk)
    path = save_mesh(tmp_path / f"body{suffix}", mesh)
    v, f, n = load_mesh(path)
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    np.testing.assert_allclose(v[f], tri, atol=1e-5)  # STL stores float32 triangle soup
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-9)
    bound = load_mesh(path, sk, bone="a")
    assert bound.bones == (1,) and bound.num_vertices == len(v)
    from jaxik.mesh import rest_pose
    from jaxik.skinning import skin

    np.testing.assert_allclose(np.asarray(skin(sk, bound, rest_pose(sk))), v, atol=1e-12)


def test_plain_mesh_errors(tmp_path):
    from jaxik.io.meshfile import load_mesh

    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(FormatError, match="bad.obj"):
        load_mesh(bad)
    with pytest.raises(FileNotFoundError):
        load_mesh(tmp_path / "missing.ply")


def test_an_ikf_file_cut_short_while_it_is_read_is_named(tmp_path):
    """The keys are read with positioned reads as the chunks are asked for: a file truncated
    after it was opened raises a `FormatError` naming it (a memory map would end the process
    with a bus error)."""
    sk, mo = _small()
    p = save_ikf(tmp_path / "t.ikf", sk, mo)
    chunks = iter_ikf(p, 1)
    p.write_bytes(p.read_bytes()[:-10])
    with pytest.raises(FormatError, match=r"t\.ikf.*ends within keys 2\.\.2"):
        list(chunks.arrays())


def test_a_float32_file_of_a_long_take_keeps_every_frame_unresampled(tmp_path):
    """float32 times of keys at `k / fps` are up to half a unit in the last place off
    (6e-5 s at 15 minutes): they are still the frames, all of them, bit for bit (a tolerance
    of 1e-6 of a frame resampled such a file and dropped its last frame)."""
    sk, _ = _small()
    sk32 = Skeleton(sk.names, sk.parents, np.asarray(sk.offsets, np.float32))
    n, fps = 108_000, 120.00048000192001  # an hour at CMU's rate
    rng = np.random.default_rng(0)
    rot = rng.normal(size=(n, 3, 4)).astype(np.float32)
    rot /= np.linalg.norm(rot, axis=-1, keepdims=True)
    mo = Motion(Pose(rng.normal(size=(n, 3)).astype(np.float32), rot), fps)
    back = load_ikf(save_ikf(tmp_path / "long.ikf", sk32, mo)).motion
    assert back.num_frames == n
    np.testing.assert_array_equal(np.asarray(back.pose.rotations), rot)
    assert iter_ikf(tmp_path / "long.ikf").num_frames == n


def test_an_ikf_file_replaced_after_it_is_opened_is_still_the_one_read(tmp_path):
    """The chunked reader keeps the file it opened: another file renamed over it (as atomic
    writers do) is not read unchecked in its place."""
    import os

    sk, mo = _small()
    p = save_ikf(tmp_path / "t.ikf", sk, mo)
    want = load_ikf(p).motion
    chunks = iter_ikf(p, 1)
    other = bytearray(p.read_bytes())
    struct.pack_into("<d", other, len(other) - 8, 2.0)  # the last key's last rotation value
    (tmp_path / "new.ikf").write_bytes(bytes(other))
    os.replace(tmp_path / "new.ikf", p)
    got = np.concatenate([q for _, q, _ in chunks.arrays()])
    np.testing.assert_array_equal(got, np.asarray(want.pose.rotations))
