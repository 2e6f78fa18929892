"""`jaxik batch fk` end to end (read, FK, write) on a synthetic library cut from the shared BVH
files, against the same work done clip by clip with the single-file API, in the same run.

Run: `python -m benchmarks.bench_batch [--clips 200] [--min-frames 600] [--max-frames 6000]`.
The library (clips of random length, tiled from the CMU, Rigify and zombie takes, three rigs)
is written once to a temporary folder. Prints frames/s for the clip-by-clip baseline (each new
clip length compiles again), `batch fk` with 1 and with 2 processes, and the compilations.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from jaxik import batch
from jaxik.io import load_bvh, save_bvh
from jaxik.pose import Motion

ROOT = Path(__file__).resolve().parents[1]
BVH = ROOT.parent / "shared" / "data" / "bvh"
SOURCES = ["cmu_01_01.bvh", "bvhtools_test3_rigify_meters.bvh", "fair1_zombie_zup.bvh"]


def make_library(folder: Path, clips: int, lo: int, hi: int, seed: int = 0) -> int:
    """`clips` BVH files of `lo`..`hi` frames (tiled from the sources); returns the frames."""
    rng = np.random.default_rng(seed)
    takes = []
    for name in SOURCES:
        if not (BVH / name).exists():
            raise SystemExit(f"needs {BVH / name} (the shared data folder)")
        takes.append(load_bvh(BVH / name))
    total = 0
    for k in range(clips):
        sk, m = takes[k % len(takes)]
        n = int(rng.integers(lo, hi + 1))
        idx = np.arange(n) % m.num_frames
        clip = Motion(m.pose[idx], m.fps)
        path = folder / f"rig{k % len(takes)}" / f"clip{k:04d}.bvh"
        path.parent.mkdir(parents=True, exist_ok=True)
        save_bvh(path, sk, clip)
        total += n
    return total


def clip_by_clip(folder: Path, out: Path) -> tuple[float, int]:
    """The baseline: load, jit FK and save each clip on its own (a new length compiles)."""
    from jaxik.fk import fk

    program = jax.jit(fk)
    t0 = time.perf_counter()
    frames = 0
    before = batch.compilations()
    for path in sorted(folder.rglob("*.bvh")):
        sk, m = load_bvh(path)
        pos = np.asarray(program(sk, m.pose).positions, np.float32)
        target = out / path.relative_to(folder).with_suffix(".npz")
        target.parent.mkdir(parents=True, exist_ok=True)
        np.savez(target, positions=pos)
        frames += m.num_frames
    return time.perf_counter() - t0, batch.compilations() - before


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clips", type=int, default=200)
    ap.add_argument("--min-frames", type=int, default=600)
    ap.add_argument("--max-frames", type=int, default=6000)
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        lib = tmp / "library"
        t0 = time.perf_counter()
        frames = make_library(lib, args.clips, args.min_frames, args.max_frames)
        print(f"library: {args.clips} clips, {frames:,} frames ({time.perf_counter() - t0:.0f} s)")
        base_s, base_compiles = clip_by_clip(lib, tmp / "baseline")
        print(
            f"clip by clip: {base_s:.1f} s, {frames / base_s:,.0f} frames/s, "
            f"{base_compiles} XLA compilations"
        )
        figures = {"clips": args.clips, "frames": frames, "baseline_s": base_s}
        for jobs in (1, 2):
            # a fresh process per run, as a user starts it (no programs compiled before)
            cmd = [
                sys.executable,
                "-c",
                "import sys, json; from jaxik import batch; "
                f"s = batch.run(batch.FK(), {str(lib)!r}, {str(tmp / f'out{jobs}')!r}, "
                f"jobs={jobs}); print(json.dumps([s.seconds, s.frames, s.programs, "
                "s.compilations, len(s.failed)]))",
            ]
            done = subprocess.run(cmd, capture_output=True, text=True, check=True)
            secs, n, programs, compiles, failed = json.loads(done.stdout.splitlines()[-1])
            assert n == frames and failed == 0, done.stdout
            print(
                f"batch fk, {jobs} process{'es' if jobs > 1 else ''}: {secs:.1f} s, "
                f"{n / secs:,.0f} frames/s ({base_s / secs:.2f}x clip by clip), "
                f"{programs} FK programs, {compiles} XLA compilations"
            )
            figures[f"jobs{jobs}_s"] = secs
            figures[f"jobs{jobs}_programs"] = programs
    figures.update(machine=platform.processor() or platform.machine(), jax=jax.__version__)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
