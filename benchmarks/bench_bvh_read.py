"""BVH reading: `load_bvh` against the reader it replaced (every line split into Python
string tokens, one `np.array` of all of them, Euler angles converted over the whole take),
timed in the same run, on the shared files and on two synthetic long takes.

Run: `python -m benchmarks.bench_bvh_read [--frames 55040] [--repeats 3]`. The long takes are
the CMU walk tiled to `--frames` frames and a LAFAN1-like rig (22 joints, 6 channels each,
`%.6f`) of as many frames, written to a temporary folder. Prints MB/s and frames/s end to
end, and apart for the parse (text to a float64 array) and the Euler conversion (to
quaternions), median and best of interleaved rounds, and the ratio to the baseline.
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

import jaxik

# internal: the block reader's parse and its Euler conversion, to time them apart
from jaxik.io import _bvh_motion, load_bvh, parse_bvh_string
from jaxik.pose import Pose

ROOT = Path(__file__).resolve().parents[1]
BVH = ROOT.parent / "shared" / "data" / "bvh"
FILES = [
    "cmu_01_01.bvh",
    "bvhtools_test3_rigify_meters.bvh",
    "rokoko_jesse_dance.bvh",
    "fair1_zombie_zup.bvh",
    "cmu_cgspeed_walk_crlf.bvh",
]
LAFAN = [  # (name, parent)
    ("Hips", -1), ("LeftUpLeg", 0), ("LeftLeg", 1), ("LeftFoot", 2), ("LeftToe", 3),
    ("RightUpLeg", 0), ("RightLeg", 5), ("RightFoot", 6), ("RightToe", 7), ("Spine", 0),
    ("Spine1", 9), ("Spine2", 10), ("Neck", 11), ("Head", 12), ("LeftShoulder", 11),
    ("LeftArm", 14), ("LeftForeArm", 15), ("LeftHand", 16), ("RightShoulder", 11),
    ("RightArm", 18), ("RightForeArm", 19), ("RightHand", 20),
]  # fmt: skip


# ---- the baseline: the reader as it was, its MOTION part --------------------------------------


def _about_axis(axis, angle):
    q = np.zeros((*angle.shape, 4))
    q[..., 0] = np.cos(0.5 * angle)
    q[..., axis + 1] = np.sin(0.5 * angle)
    return q


def _multiply(a, b):
    aw, ax, ay, az = (a[..., k] for k in range(4))
    bw, bx, by, bz = (b[..., k] for k in range(4))
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def _from_euler(degrees, axes):
    angles = np.deg2rad(np.asarray(degrees, np.float64))
    q = _about_axis("xyz".index(axes[0]), angles[..., 0])
    for k in range(1, len(axes)):
        q = _multiply(q, _about_axis("xyz".index(axes[k]), angles[..., k]))
    return q


def old_parse(raw: bytes, nchan: int) -> np.ndarray:
    """Decode, split into lines, split every MOTION line into tokens, check the row lengths,
    one `np.array` of every token (the replaced `_parse_motion_data`, its common path)."""
    text = raw.decode("utf-8-sig").replace("\r\n", "\n").replace("\r", "\n")
    lines = text.split("\n")
    if lines and not lines[-1]:
        lines.pop()
    start = next(k for k, ln in enumerate(lines) if ln.lower().lstrip().startswith("frame time"))
    rows = []
    for k in range(start + 1, len(lines)):
        toks = lines[k].split()
        if toks:
            rows.append(toks)
    counts = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
    assert (counts == nchan).all()
    flat = list(itertools.chain.from_iterable(rows))
    data = np.array(flat, dtype=np.float64).reshape(len(rows), nchan)
    assert np.isfinite(data).all()
    return data


def old_euler(data: np.ndarray, channels) -> np.ndarray:
    """Every rotation order's bones converted over all frames at once."""
    rotations = np.zeros((len(data), len(channels), 4))
    rotations[..., 0] = 1.0
    groups: dict[str, tuple[list[int], list[list[int]]]] = {}
    col = 0
    for i, chans in enumerate(channels):
        rot = [col + k for k, c in enumerate(chans) if c.endswith("rotation")]
        col += len(chans)
        if rot:
            axes = "".join(c[0].lower() for c in chans if c.endswith("rotation"))
            bones, cols = groups.setdefault(axes, ([], []))
            bones.append(i)
            cols.append(rot)
    for axes, (bones, cols) in groups.items():
        rotations[:, bones] = _from_euler(data[:, np.asarray(cols)], axes)
    return rotations


def old_load(path: Path, nchan: int):
    """The whole read: hierarchy (today's code, a small part), MOTION rows, Euler angles,
    `Pose` (cast and moved as `load_bvh` does)."""
    raw = path.read_bytes()
    skeleton = parse_bvh_string(_header(raw))[0]
    data = old_parse(raw, nchan)
    root = np.repeat(np.asarray(skeleton.offsets[:1], np.float64), len(data), axis=0)
    return skeleton, Pose(root, old_euler(data, skeleton.channels))


# ---- the block reader, its parts -------------------------------------------------------------


def _header(raw: bytes) -> str:
    """The file up to its MOTION rows, with `Frames: 0`."""
    text = raw[: raw.index(b"\n", raw.lower().index(b"frame time")) + 1].decode("utf-8-sig")
    head, _, rest = text.partition("Frames:")
    return head + "Frames: 0\n" + rest[rest.index("\n") + 1 :]


def new_parse(path: Path, nchan: int, frames: int) -> np.ndarray:
    """The MOTION rows read from the file in blocks, checked, as `load_bvh` reads them."""
    with open(path, "rb") as f:
        start = f.read(1 << 16).lower().index(b"frame time")
        f.seek(start)
        start += f.readline().__len__()
    text = _bvh_motion.Text.of_file(path).resumed(start)
    rows = _bvh_motion.motion_rows(
        text.blocks(), text.decode, frames, 0, [""] * nchan, str(path), 0
    )
    return np.concatenate(list(rows))


def new_euler(data: np.ndarray, skeleton):
    layout = _bvh_motion.PoseLayout(skeleton.channels, np.asarray(skeleton.offsets), "replace")
    return layout.arrays(data)[1]


# ---- inputs ---------------------------------------------------------------------------------


def tiled_cmu(folder: Path, frames: int) -> Path:
    raw = (BVH / "cmu_01_01.bvh").read_bytes()
    start = raw.index(b"\n", raw.lower().index(b"frame time")) + 1
    rows = raw[start:].rstrip(b"\n").split(b"\n")
    body = b"\n".join(rows[k % len(rows)] for k in range(frames)) + b"\n"
    head = _header(raw).replace("Frames: 0", f"Frames: {frames}").encode()
    path = folder / f"cmu_tiled_{frames}.bvh"
    path.write_bytes(head + body)
    return path


def lafan_like(folder: Path, frames: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    chans = "CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation"
    offsets = rng.normal(scale=10, size=(len(LAFAN), 3))
    lines, depth = ["HIERARCHY"], []
    for i, (name, parent) in enumerate(LAFAN):
        while depth and depth[-1] != parent:
            depth.pop()
            lines.append("}")
        lines += [f"{'ROOT' if parent < 0 else 'JOINT'} {name}", "{"]
        lines += ["OFFSET " + " ".join(f"{v:.6f}" for v in offsets[i]), chans]
        depth.append(i)
    lines += ["}"] * len(depth)
    lines += ["MOTION", f"Frames: {frames}", "Frame Time: 0.033333"]
    t = np.arange(frames)[:, None, None] / 30.0
    phase = rng.uniform(0, 6.3, size=(1, len(LAFAN), 3))
    angles = 60 * np.sin(t * rng.uniform(0.5, 3, size=(1, len(LAFAN), 3)) + phase)
    pos = np.broadcast_to(offsets, (frames, len(LAFAN), 3)).copy()
    pos[:, 0] += np.cumsum(rng.normal(size=(frames, 3)), axis=0)
    values = np.concatenate([pos, angles], axis=-1).reshape(frames, -1)
    path = folder / f"lafan_like_{frames}.bvh"
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
        np.savetxt(f, values, fmt="%.6f")
    return path


# ---- timing ---------------------------------------------------------------------------------


def interleaved(fns: dict, rounds: int) -> dict:
    """Median and best wall time of each callable, in alternating rounds (a load change on a
    shared machine hits every figure alike)."""
    ts = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            ts[k].append(time.perf_counter() - t)
    return {k: (float(np.median(v)), float(np.min(v))) for k, v in ts.items()}


def bench_file(path: Path, rounds: int) -> dict:
    sk, motion = load_bvh(path)
    nchan, n, size = sum(map(len, sk.channels)), motion.num_frames, path.stat().st_size
    data = old_parse(path.read_bytes(), nchan)
    got = new_parse(path, nchan, n)
    assert np.array_equal(data.view(np.uint64), got.view(np.uint64)), path
    same = old_euler(data, sk.channels).view(np.uint64) == new_euler(data, sk).view(np.uint64)
    assert same.all(), path
    times = interleaved(
        {
            "old": lambda: old_load(path, nchan),
            "new": lambda: load_bvh(path),
            "old_parse": lambda: old_parse(path.read_bytes(), nchan),
            "new_parse": lambda: new_parse(path, nchan, n),
            "old_euler": lambda: old_euler(data, sk.channels),
            "new_euler": lambda: new_euler(data, sk),
        },
        rounds,
    )
    row = {"file": path.name, "bytes": size, "frames": n, "bones": sk.num_bones, "channels": nchan}
    for k, (med, best) in times.items():
        row[k] = {"s": med, "best_s": best, "MB_per_s": size / med / 1e6, "frames_per_s": n / med}
    for part in ("", "_parse", "_euler"):
        row[f"ratio{part}"] = times[f"old{part}"][0] / times[f"new{part}"][0]
    return row


def show(row: dict) -> None:
    print(
        f"{row['file']}: {row['bytes'] / 1e6:.1f} MB, {row['frames']:,} frames, "
        f"{row['bones']} bones, {row['channels']} channels ({row['bytes'] / row['frames']:.0f} "
        "bytes a frame)"
    )
    for part, what in (("", "load_bvh  "), ("_parse", "parse     "), ("_euler", "euler     ")):
        old, new = row[f"old{part}"], row[f"new{part}"]
        mb = "" if part == "_euler" else f"{old['MB_per_s']:6.1f} -> {new['MB_per_s']:6.1f} MB/s, "
        print(
            f"  {what} {mb}{old['frames_per_s'] / 1e3:7.1f}k -> {new['frames_per_s'] / 1e3:7.1f}k "
            f"frames/s ({row[f'ratio{part}']:.1f}x; best {old['best_s'] * 1e3:.0f} -> "
            f"{new['best_s'] * 1e3:.0f} ms)"
        )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=55_040)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if not (BVH / FILES[0]).exists():
        raise SystemExit(f"needs {BVH / FILES[0]} (the shared data folder)")
    print("BVH reading: the replaced reader -> load_bvh (median of interleaved rounds)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        paths = [BVH / f for f in FILES if (BVH / f).exists()]
        paths += [tiled_cmu(Path(tmp), args.frames), lafan_like(Path(tmp), args.frames)]
        for path in paths:
            rows.append(bench_file(path, max(args.repeats, 3 if path.parent == BVH else 1)))
            show(rows[-1])
    res = {
        "jaxik": jaxik.__version__,
        "numpy": np.__version__,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "files": rows,
    }
    outdir = ROOT / "benchmarks" / "out"
    outdir.mkdir(exist_ok=True)
    (outdir / "bvh_read.json").write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
