"""`jaxik info` and `jaxik fk` on real files, and their one-line errors."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_file
from jaxik.cli import main


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _rest_positions(path: Path) -> np.ndarray:
    """Rest-pose positions (root at the origin) from the OFFSETs summed down each chain."""
    positions: list[np.ndarray] = []
    parents: list[int] = []
    stack: list[int] = []
    pending = -1
    for line in path.read_text().splitlines():
        t = line.split()
        if not t:
            continue
        if t[0] in ("ROOT", "JOINT", "End"):
            pending = stack[-1] if stack else -1
        elif t[0] == "{":
            parents.append(pending)
            positions.append(np.zeros(3))
            stack.append(len(positions) - 1)
        elif t[0] == "}":
            stack.pop()
        elif t[0] == "OFFSET":
            i = stack[-1]
            p = parents[i]
            positions[i] = np.zeros(3) if p < 0 else positions[p] + np.array(t[1:4], dtype=float)
        elif t[0] == "MOTION":
            break
    return np.array(positions)


def _standing_height(path: Path, axis: int) -> float:
    """The 95th percentile over frames of the extent of all bones along `axis` (numpy, from
    `jaxik.fk` world positions): how tall the character stands over the clip."""
    import jax

    from jaxik.fk import fk
    from jaxik.io import load_bvh

    skeleton, motion = load_bvh(path)
    pos = np.asarray(jax.jit(fk)(skeleton, motion.pose).positions, dtype=np.float64)
    return float(np.percentile(np.ptp(pos[..., axis], axis=1), 95))


def test_info_biovision(capsys):
    path = shared_file("bvh", "biovision_example_bvhio.bvh")
    code, out, err = run(capsys, "info", str(path))
    assert code == 0 and err == ""
    assert re.search(r"^bones:\s+23 \(18 joints, 5 End Sites\)$", out, re.M)
    assert re.search(r"^frames:\s+2$", out, re.M)
    fps = float(re.search(r"^fps:\s+(\S+)", out, re.M).group(1))
    assert fps == pytest.approx(1 / 0.033333, rel=1e-5)
    assert re.search(r"^rotation orders:\s+ZXY \(18 joints\)$", out, re.M)
    assert re.search(r"^up:\s+Y \(from the motion\)$", out, re.M)
    height = re.search(r"^height:\s+(\S+) \((.*)\)$", out, re.M)
    assert height.group(2) == "standing extent along Y over the clip, file units"
    assert float(height.group(1)) == pytest.approx(_standing_height(path, 1), rel=1e-5)
    # the tree: every joint of the file, End Sites marked, children indented under parents
    names = re.findall(r"JOINT\s+(\S+)", path.read_text())
    for name in names:
        assert re.search(rf"^\s*{name}  Zrotation Xrotation Yrotation$", out, re.M)
    assert out.count("(End Site)") == 5
    assert re.search(
        r"^Hips  Xposition Yposition Zposition Zrotation Xrotation Yrotation$", out, re.M
    )
    assert re.search(r"^    LeftLowLeg  ", out, re.M)  # Hips > LeftUpLeg > LeftLowLeg


@pytest.mark.slow
def test_info_mixed_orders(capsys):
    path = shared_file("bvh", "fair1_zombie_zup.bvh")
    code, out, _ = run(capsys, "info", str(path))
    assert code == 0
    text = path.read_text()
    orders = Counter(
        "".join(c[0] for c in m.split() if c.endswith("rotation"))
        for m in re.findall(r"CHANNELS \d+ ([^\n]*)", text)
    )
    line = re.search(r"^rotation orders:\s+(.*)$", out, re.M).group(1)
    for order, n in orders.items():
        assert f"{order} ({n} joints)" in line
    assert re.search(r"^frames:\s+779$", out, re.M)
    # Z-up file: the motion says so, and the height is measured along Z
    assert re.search(r"^up:\s+Z \(from the motion\)$", out, re.M)
    height = re.search(r"^height:\s+(\S+) \(standing extent along Z over the clip", out, re.M)
    assert float(height.group(1)) == pytest.approx(_standing_height(path, 2), rel=1e-5)


def test_info_standing_height_of_a_clip_whose_rest_pose_lies_down(capsys):
    """Rokoko's rest pose lies on the floor (20 cm tall along Y); the dancer stands 171.6."""
    path = shared_file("bvh", "rokoko_jesse_dance.bvh")
    code, out, err = run(capsys, "info", str(path))
    assert code == 0 and err == ""
    assert re.search(r"^up:\s+Y \(from the motion\)$", out, re.M)
    height = re.search(r"^height:\s+(\S+) \(standing extent along Y over the clip", out, re.M)
    reference = _standing_height(path, 1)
    assert float(height.group(1)) == pytest.approx(reference, rel=1e-5)
    assert reference == pytest.approx(171.6, rel=0.15)
    assert np.ptp(_rest_positions(path)[:, 1]) < 0.5 * reference, "the rest pose is no guide"
    # --up overrides the axis; the height is then measured along it
    code, out, _ = run(capsys, "info", str(path), "--up", "z")
    assert code == 0 and re.search(r"^up:\s+Z \(given\)$", out, re.M)
    height = re.search(r"^height:\s+(\S+) \(standing extent along Z", out, re.M)
    assert float(height.group(1)) == pytest.approx(_standing_height(path, 2), rel=1e-5)
    code, _, err = run(capsys, "info", str(path), "--up", "W")
    assert code == 2 and "invalid choice" in err


def test_fk_table_published_values(capsys):
    path = shared_file("bvh", "biovision_example_bvhio.bvh")
    code, out, err = run(capsys, "fk", str(path), "--frame", "0")
    assert code == 0 and err == ""
    rows = {}
    for line in out.splitlines()[2:]:
        name, x, y, z = line.split()
        rows[name] = [float(x), float(y), float(z)]
    assert len(rows) == 23
    np.testing.assert_allclose(rows["LeftLowLeg"], [0.900007, 17.2952, 92.9663], atol=1e-3)
    np.testing.assert_allclose(rows["LeftFoot"], [-0.391913, 9.47834, 108.424], atol=1e-3)
    # the root sits at the file's root position channels of frame 0
    np.testing.assert_allclose(rows["Hips"], [8.03, 35.01, 88.36], atol=1e-6)


def test_fk_json_published_values(capsys):
    path = shared_file("bvh", "fairmotion_sinusoidal.bvh")
    code, out, err = run(capsys, "fk", str(path), "--frame", "100", "--json")
    assert code == 0 and err == ""
    doc = json.loads(out)
    assert doc["frame"] == 100 and doc["time"] == pytest.approx(100 / 60)
    np.testing.assert_allclose(doc["positions"]["child2"], [-8, 11, 5], atol=1e-9)
    np.testing.assert_allclose(doc["positions"]["base"], [-3, 6, 5], atol=1e-9)
    code, out, _ = run(capsys, "fk", str(path), "--frame", "-20", "--json")
    assert code == 0 and json.loads(out)["frame"] == 100


def _one_line_error(err: str, *parts: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxik: error: ") and "Traceback" not in err
    for p in parts:
        assert p in lines[0]


def test_errors_are_one_line(capsys, tmp_path):
    path = shared_file("bvh", "fairmotion_sinusoidal.bvh")
    code, out, err = run(capsys, "fk", str(path), "--frame", "120")
    assert code == 2 and out == ""
    _one_line_error(err, "frame 120 is out of range", "frames 0 to 119")

    code, _, err = run(capsys, "info", str(tmp_path / "nope.bvh"))
    assert code == 2
    _one_line_error(err, "no such file", "nope.bvh")

    code, _, err = run(capsys, "fk", str(tmp_path))
    assert code == 2
    _one_line_error(err, "is a folder")

    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 3 Xrotation Wrotation\n")
    code, _, err = run(capsys, "info", str(bad))
    assert code == 2
    _one_line_error(err, f"{bad}:5:", "unknown channel name 'Wrotation'")

    empty = tmp_path / "empty.bvh"
    empty.write_text("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n}\nMOTION\nFrames: 0\nFrame Time: 1\n")
    code, _, err = run(capsys, "fk", str(empty))
    assert code == 2
    _one_line_error(err, "has no frames")


def test_usage_errors(capsys):
    code, _, err = run(capsys)
    assert code == 2 and "jaxik: error:" in err
    code, _, err = run(capsys, "fk", "x.bvh", "--frame", "abc")
    assert code == 2 and "invalid int value" in err
    code, _, err = run(capsys, "demo", "--frames", "many")
    assert code == 2 and "invalid int value" in err
    assert run(capsys, "--help")[0] == 0


def test_console_script_info():
    path = shared_file("bvh", "fairmotion_sinusoidal.bvh")
    exe = Path(sys.executable).with_name("jaxik")
    if not exe.exists():
        pytest.skip("the jaxik console script is not installed in this environment")
    proc = subprocess.run(
        [str(exe), "info", str(path)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"^frames:\s+120$", proc.stdout, re.M)
    assert re.search(r"^      child3  Xrotation Yrotation Zrotation$", proc.stdout, re.M)
