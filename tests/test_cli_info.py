"""`jaxik info` and `jaxik fk` on glTF and .ikf files, checked against the files' own data."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from conftest import shared_file
from jaxik.cli import main


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _bind_positions(path) -> dict[str, np.ndarray]:
    """World positions of the joints at bind time, from the glTF's inverse bind matrices
    (read with pygltflib, not jaxik): for Fox the mesh node is the identity, so a joint's
    rest world position is the translation of its inverse bind matrix, inverted."""
    pygltflib = pytest.importorskip("pygltflib")
    g = pygltflib.GLTF2().load(str(path))
    skin = g.skins[0]
    acc = g.accessors[skin.inverseBindMatrices]
    view = g.bufferViews[acc.bufferView]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    raw = g.binary_blob()[start : start + 64 * acc.count]
    ibm = np.frombuffer(raw, np.float32).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    bind = np.linalg.inv(ibm.astype(np.float64))[:, :3, 3]
    return {g.nodes[j].name: p for j, p in zip(skin.joints, bind, strict=True)}


@pytest.fixture(scope="module")
def fox(tmp_path_factory):
    """Fox.glb, and the same character written without animations (only its rest pose)."""
    from jaxik.io import load_gltf, save_gltf
    from jaxik.mesh import Character

    path = shared_file("gltf", "Fox.glb")
    char = load_gltf(path)
    rest = tmp_path_factory.mktemp("fox") / "fox_rest.glb"
    save_gltf(rest, Character(char.skeleton, char.meshes, {}, up_axis=1, name="fox"))
    return path, char, rest


def _table(out: str) -> dict[str, np.ndarray]:
    rows = {}
    for line in out.splitlines()[2:]:
        name, x, y, z = line.split()
        rows[name] = np.array([float(x), float(y), float(z)])
    return rows


def test_info_gltf(capsys, fox):
    import jax

    from jaxik.fk import fk

    path, char, _ = fox
    code, out, err = run(capsys, "info", path)
    assert code == 0 and err == ""
    assert re.search(r"^bones:\s+24 \(24 joints, 0 End Sites\)$", out, re.M)
    assert re.search(
        r"^animations:\s+Survey \(83 frames\), Walk \(18 frames\), Run \(140 frames\); "
        r"shown: Survey$",
        out,
        re.M,
    )
    assert re.search(r"^frames:\s+83$", out, re.M)
    assert re.search(r"^up:\s+Y \(from the motion\)$", out, re.M)
    assert re.search(r"^meshes:\s+1 \(1728 vertices\)$", out, re.M)
    height = re.search(r"^height:\s+(\S+) \(standing extent along Y over the clip", out, re.M)
    pos = np.asarray(jax.jit(fk)(char.skeleton, char.animation("Survey").pose).positions)
    # the body's extent: the two static nodes above the hip (at the origin) are no part of it
    names = char.skeleton.names
    assert re.search(r"^root:\s+b_Hip_01 \(_rootJoint, b_Root_00 above it are static\)$", out, re.M)
    body = [i for i, n in enumerate(names) if n not in ("_rootJoint", "b_Root_00")]
    reference = np.percentile(np.ptp(pos[:, body, 1], axis=1), 95)
    assert float(height.group(1)) == pytest.approx(reference, rel=1e-5)
    # the bone tree lists every joint, children indented under their parents
    assert re.search(r"^_rootJoint$", out, re.M) and re.search(r"^  b_Root_00$", out, re.M)
    code, out, _ = run(capsys, "info", path, "--animation", "Run")
    assert code == 0 and re.search(r"^frames:\s+140$", out, re.M)


def test_fk_gltf_frame_and_rest_pose(capsys, fox):
    from jaxik.fk import fk

    path, char, rest = fox
    code, out, err = run(capsys, "fk", path, "--animation", "Walk", "--frame", "-1")
    assert code == 0 and err == ""
    assert out.startswith("frame 17 of 18 ")
    rows = _table(out)
    walk = char.animation("Walk")
    expected = np.asarray(fk(char.skeleton, walk.frame(17)).positions)
    for name, p in zip(char.skeleton.names, expected, strict=True):
        np.testing.assert_allclose(rows[name], p, atol=2e-6)
    # a file without animations: the rest pose, which is where the mesh was bound
    code, out, err = run(capsys, "fk", rest, "--json")
    assert code == 0 and err == ""
    doc = json.loads(out)
    assert doc["animation"] is None and doc["frame"] == 0
    bind = _bind_positions(path)
    assert set(bind) <= set(doc["positions"])
    for name, p in bind.items():
        np.testing.assert_allclose(doc["positions"][name], p, atol=1e-3)
    code, out, err = run(capsys, "info", rest)
    assert code == 0 and err == ""
    assert re.search(r"^frames:\s+0 \(no animation: the rest pose\)$", out, re.M)
    assert re.search(r"^up:\s+Y \(declared by the file\)$", out, re.M)
    height = re.search(r"^height:\s+(\S+) \(rest pose extent along Y, file units\)$", out, re.M)
    extent = np.ptp(np.array(list(doc["positions"].values()))[:, 1])
    assert float(height.group(1)) == pytest.approx(extent, rel=1e-5)
    code, _, err = run(capsys, "fk", rest, "--frame", "3")
    assert code == 2 and "only the rest pose" in err and str(rest) in err


def test_info_and_fk_ikf(capsys, tmp_path):
    """An .ikf written from the sinusoid BVH gives fairmotion's published positions."""
    from jaxik.io import load_bvh, save_ikf

    bvh = shared_file("bvh", "fairmotion_sinusoidal.bvh")
    path = tmp_path / "sine.ikf"
    save_ikf(path, *load_bvh(bvh))
    code, out, err = run(capsys, "fk", path, "--frame", "100", "--json")
    assert code == 0 and err == ""
    doc = json.loads(out)
    assert doc["frame"] == 100 and doc["time"] == pytest.approx(100 / 60)
    np.testing.assert_allclose(doc["positions"]["child2"], [-8, 11, 5], atol=1e-4)
    np.testing.assert_allclose(doc["positions"]["base"], [-3, 6, 5], atol=1e-4)
    code, out, err = run(capsys, "info", path)
    assert code == 0 and err == ""
    assert re.search(r"^frames:\s+120$", out, re.M)
    assert re.search(r"^fps:\s+60 ", out, re.M)
    assert re.search(r"^up:\s+\S ", out, re.M) and re.search(r"^height:\s+\S+ \(", out, re.M)


def _one_line(err: str, *parts: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxik: error: "), err
    assert "Traceback" not in err
    for p in parts:
        assert p in lines[0], (p, lines[0])


@pytest.mark.parametrize(
    "name, data, command, message",
    [
        ("bad.glb", b"NOPE" + bytes(20), "info", "header.magic"),
        ("short.glb", b"", "fk", "shorter than the 12-byte GLB header"),
        ("bad.gltf", b"hello", "info", "not valid glTF JSON"),
        ("bad.ikf", b"junk" * 10, "fk", "bad magic"),
        ("gone.glb", None, "info", "no such file"),
    ],
)
def test_bad_files_give_one_line_naming_the_file(capsys, tmp_path, name, data, command, message):
    path = tmp_path / name
    if data is not None:
        path.write_bytes(data)
    code, out, err = run(capsys, command, path)
    assert code == 2 and out == ""
    _one_line(err, str(path), message)


def test_option_errors_name_the_file(capsys, fox):
    path = fox[0]
    code, _, err = run(capsys, "fk", path, "--animation", "Jump")
    assert code == 2
    _one_line(err, str(path), "no animation 'Jump'", "'Survey', 'Walk', 'Run'")
    code, _, err = run(capsys, "fk", path, "--root-offset", "add")
    assert code == 2
    _one_line(err, "--root-offset applies to BVH files only", str(path))
