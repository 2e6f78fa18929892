"""The baseline `batch fk` is measured against: the script a user writes instead, a plain
numpy BVH parse and FK per file, one `.npz` of world positions each. Nothing of jaxik.

Run: `python -m benchmarks.numpy_fk IN_DIR OUT_DIR` (prints the seconds and frames).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

_AXES = {"X": 0, "Y": 1, "Z": 2}


def parse(text: str):
    """`(names, parents, offsets (J, 3), channels per joint, frame time, rows (F, C))` of a
    BVH file's text; End Sites are joints without channels."""
    head, motion = text.split("MOTION", 1)
    tok = head.split()
    names, parents, offsets, channels = [], [], [], []
    stack: list[int] = []
    i = 0
    while i < len(tok):
        t = tok[i]
        if t in ("ROOT", "JOINT"):
            names.append(tok[i + 1])
            i += 2
        elif t == "End":
            names.append(names[stack[-1]] + "_end")
            i += 2
        elif t == "{":
            parents.append(stack[-1] if stack else -1)
            channels.append([])
            stack.append(len(names) - 1)
            i += 1
        elif t == "}":
            stack.pop()
            i += 1
        elif t == "OFFSET":
            offsets.append([float(x) for x in tok[i + 1 : i + 4]])
            i += 4
        elif t == "CHANNELS":
            n = int(tok[i + 1])
            channels[stack[-1]] = tok[i + 2 : i + 2 + n]
            i += 2 + n
        else:
            i += 1
    lines = motion.split("\n", 3)
    frames = int(lines[1].split(":")[1])
    dt = float(lines[2].split(":")[1])
    rows = np.array(lines[3].split(), np.float64).reshape(frames, -1)
    return names, parents, np.array(offsets), channels, dt, rows


def _rotation(angles: np.ndarray, axis: int) -> np.ndarray:
    """Rotation matrices `(F, 3, 3)` about one axis by `angles` degrees."""
    a = np.radians(angles)
    c, s = np.cos(a), np.sin(a)
    r = np.zeros((len(a), 3, 3))
    j, k = (axis + 1) % 3, (axis + 2) % 3
    r[:, axis, axis] = 1.0
    r[:, j, j], r[:, j, k], r[:, k, j], r[:, k, k] = c, -s, s, c
    return r


def fk(parents, offsets, channels, rows) -> np.ndarray:
    """World positions `(F, J, 3)`: each joint's channels in the order written (intrinsic
    rotations, positions replacing its offset)."""
    f = len(rows)
    world_r = [None] * len(parents)
    world_p = np.zeros((f, len(parents), 3))
    col = 0
    for j, p in enumerate(parents):
        local_p = np.broadcast_to(offsets[j], (f, 3)).copy()
        local_r = np.broadcast_to(np.eye(3), (f, 3, 3))
        for name in channels[j]:
            axis = _AXES[name[0]]
            if name.endswith("position"):
                local_p[:, axis] = rows[:, col]
            else:
                local_r = local_r @ _rotation(rows[:, col], axis)
            col += 1
        if p < 0:
            world_r[j], world_p[:, j] = local_r, local_p
        else:
            world_r[j] = world_r[p] @ local_r
            world_p[:, j] = world_p[:, p] + np.einsum("fij,fj->fi", world_r[p], local_p)
    return world_p


def main(src: Path, out: Path) -> tuple[float, int]:
    t0 = time.perf_counter()
    frames = 0
    for path in sorted(src.rglob("*.bvh")):
        names, parents, offsets, channels, dt, rows = parse(path.read_text())
        pos = fk(parents, offsets, channels, rows).astype(np.float32)
        target = out / path.relative_to(src).with_suffix(".npz")
        target.parent.mkdir(parents=True, exist_ok=True)
        np.savez(target, positions=pos, bones=np.asarray(names), fps=1.0 / dt)
        frames += len(rows)
    return time.perf_counter() - t0, frames


if __name__ == "__main__":
    seconds, frames = main(Path(sys.argv[1]), Path(sys.argv[2]))
    print(f"{seconds:.3f} s, {frames} frames")
