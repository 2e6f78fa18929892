"""`jaxik batch fk` end to end (read, FK, write) on a synthetic library cut from the shared BVH
files, against the same work done clip by clip with the single-file API, in the same run.

Run: `python -m benchmarks.bench_batch [--clips 200] [--min-frames 600] [--max-frames 6000]`
(the issue's library of short clips: `--min-frames 100 --max-frames 300`).
The library (clips of random length, tiled from the CMU, Rigify and zombie takes, three rigs)
is written once to a temporary folder (`--joints22`: from the CMU take reduced to LAFAN1's 22
joints, the issue's "22-joint clips", about 680 bytes a frame). Prints frames/s and MB/s for
the clip-by-clip baseline (each new clip length compiles again) and `batch fk` with 1 and
with 2 processes, and a plain numpy script (`benchmarks/numpy_fk.py`: parse, FK and `.npz`
per file, what a user writes instead): without a compilation cache, as the command line's
first run has it (an empty cache, which the run's processes share) and with the programs
cached; and the compilations.

`--cleanup N` (N clips of `--cleanup-min`..`--cleanup-max` frames, a library of its own) also
times `batch cleanup` end to end (read, contacts, the holds, write BVH): the default leg solve
with 1 and 2 processes and `--method edit` (windowed edits) with 1, against the same work clip
by clip with one `jaxik edit`-style call per clip (`edit` on the whole clip with the same pins:
every new clip length and contact layout compiles again), with the skate before and after.
`--skip-fk` leaves out the FK part.

`--phases LIBRARY` says only where a fresh `batch fk` run on LIBRARY spends its time (reading
and hashing, the rows' parse, each rig's first FK call, the later calls, the up axis and
height, the rest), with an empty compilation cache and then with the programs cached, each
beside the numpy script.

`--ik N` (N trajectory files of `--ik-min`..`--ik-max` frames: the CMU take's joint positions
with 0.5 % of its size of noise and 5 % of the joints missing at random, as a pose estimator
gives) times `batch ik` onto the CMU rig end to end (read .npz, fit, write BVH and residuals)
against the same fit clip by clip in one window per clip (every new length compiles again).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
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

from . import numpy_fk

ROOT = Path(__file__).resolve().parents[1]
BVH = ROOT.parent / "shared" / "data" / "bvh"
SOURCES = ["cmu_01_01.bvh", "bvhtools_test3_rigify_meters.bvh", "fair1_zombie_zup.bvh"]


def fresh_run(job: str, lib: Path, out: Path, jobs: int = 1, cache: Path | None = None) -> list:
    """`batch.run(<job>, lib, out, jobs=jobs)` in a fresh process, as a user starts it (no programs
    compiled before, or with `cache` the persistent compilation cache `jaxik` keeps, as the
    command line's second run has it); prints its summary and returns `[seconds, frames,
    programs, compilations, failed, metrics]`."""
    code = (
        "import sys, json; from jaxik import batch; from jaxik.io import load_bvh; "
        f"s = batch.run({job}, {str(lib)!r}, {str(out)!r}, jobs={jobs}); "
        "print(s.text(), file=sys.stderr); print(json.dumps([s.seconds, s.frames, s.programs, "
        "s.compilations, len(s.failed), s.metrics]))"
    )
    env = dict(os.environ)
    if cache is not None:
        env.update(JAX_COMPILATION_CACHE_DIR=str(cache))
        env.update(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.1")
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    print(done.stderr.strip())
    return json.loads(done.stdout.splitlines()[-1])


# CMU's joints without the hands' fingers and thumbs, the hands, the hip joints and the
# second neck joint: the 22 joints of a LAFAN1 skeleton (the "22-joint clips")
DROPPED_FOR_22 = (
    "LeftFingerBase", "LFingers", "LThumb", "RightFingerBase", "RFingers", "RThumb",
    "LHipJoint", "RHipJoint", "Neck1",
)  # fmt: skip


def rig22(sk, m):
    """The CMU take on 22 joints: each dropped joint's children hang from its parent at the
    two offsets' sum (its rotation left out), End Sites of dropped joints dropped too."""
    from jaxik.skeleton import Skeleton

    drop = {sk.index(b) for b in DROPPED_FOR_22}
    for i, p in enumerate(sk.parents):  # a dropped joint's End Site goes with it
        if sk.end_sites[i] and p in drop:
            drop.add(i)
    keep = [i for i in range(sk.num_bones) if i not in drop]
    offsets = np.asarray(sk.offsets, np.float64)
    new_parent, off = [], []
    for i in keep:
        p, o = sk.parents[i], offsets[i].copy()
        while p in drop:
            o += offsets[p]
            p = sk.parents[p]
        new_parent.append(-1 if p < 0 else keep.index(p))
        off.append(o)
    small = Skeleton(
        [sk.names[i] for i in keep],
        new_parent,
        np.asarray(off),
        end_sites=[sk.end_sites[i] for i in keep],
        channels=[sk.channels[i] for i in keep],
    )
    pose = m.pose
    rot = np.asarray(pose.rotations)[:, keep]
    return small, Motion(type(pose)(np.asarray(pose.root_position), rot, None), m.fps)


def make_library(
    folder: Path, clips: int, lo: int, hi: int, seed: int = 0, joints22: bool = False
) -> int:
    """`clips` BVH files of `lo`..`hi` frames (tiled from the sources, or with `joints22` from
    the CMU take on 22 joints); returns the frames."""
    rng = np.random.default_rng(seed)
    takes = []
    for name in SOURCES[:1] if joints22 else SOURCES:
        if not (BVH / name).exists():
            raise SystemExit(f"needs {BVH / name} (the shared data folder)")
        takes.append(rig22(*load_bvh(BVH / name)) if joints22 else load_bvh(BVH / name))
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


def cleanup_clip_by_clip(folder: Path, out: Path) -> dict:
    """The baseline: per clip, what `jaxik edit` does with the same pins, one `edit` call on the
    whole clip."""
    from jaxik.editing import contact_bones, detect_contacts, edit
    from jaxik.fk import fk
    from jaxik.ground import estimate_up

    ease = batch.Cleanup().options["ease"]
    t0 = time.perf_counter()
    before = batch.compilations()
    frames, skate0, skate1, failed = 0, 0.0, 0.0, 0
    for path in sorted(folder.rglob("*.bvh")):
        sk, m = load_bvh(path)
        try:
            up = estimate_up(sk, m)
            contacts = detect_contacts(sk, m, contact_bones(sk), up_axis=up)
            pos = np.asarray(jax.jit(fk)(sk, m.pose).positions)
            e = max(3, round(ease * m.fps))
            pins = batch.plant_pins(sk, pos, contacts, up, float(e))
            if pins:
                r = edit(sk, m, pins, ease=float(e), up_axis=up, tol=5e-4 * up.height, ik_steps=5)
                motion = r.motion
            else:
                motion = m
        except ValueError:
            failed += 1
            continue
        target = out / path.relative_to(folder)
        target.parent.mkdir(parents=True, exist_ok=True)
        save_bvh(target, sk, motion)
        after = np.asarray(jax.jit(fk)(sk, motion.pose).positions)
        skate0 += batch.foot_skate(sk, pos, contacts, up.axis).sum() / up.height
        skate1 += batch.foot_skate(sk, after, contacts, up.axis).sum() / up.height
        frames += m.num_frames
    return {
        "seconds": time.perf_counter() - t0,
        "frames": frames,
        "compilations": batch.compilations() - before,
        "skate_before": skate0,
        "skate_after": skate1,
        "failed": failed,
    }


def cleanup_loop(folder: Path, out: Path) -> float:
    """The seconds of a loop over `batch.cleanup_clip` (read, clean, `save_bvh` per file) in a
    fresh process, as a script does it with the same programs on disk as `batch cleanup`."""
    code = (
        "import sys, time; from pathlib import Path; from jaxik import batch; "
        "from jaxik.io import load_bvh, save_bvh; "
        f"src, out = Path({str(folder)!r}), Path({str(out)!r}); t0 = time.perf_counter()\n"
        "for path in sorted(src.rglob('*.bvh')):\n"
        "    sk, m = load_bvh(path); r = batch.cleanup_clip(sk, m)\n"
        "    target = out / path.relative_to(src); target.parent.mkdir(parents=True, "
        "exist_ok=True); save_bvh(target, sk, r.motion)\n"
        "print(time.perf_counter() - t0)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(done.stdout.splitlines()[-1])


def bench_cleanup(tmp: Path, clips: int, lo: int, hi: int, figures: dict) -> None:
    lib = tmp / "cleanup-library"
    frames = make_library(lib, clips, lo, hi, seed=1)
    print(f"cleanup library: {clips} clips, {frames:,} frames")
    # the loop twice, the first leaving its programs on disk, as `batch cleanup` finds them
    loop_s = [cleanup_loop(lib, tmp / f"looped-{k}") for k in range(2)][-1]
    secs = fresh_run("batch.Cleanup()", lib, tmp / "cleaned-beside-loop")[0]
    print(
        f"cleanup_clip loop: {loop_s:.2f} s; batch cleanup (legs, 1 process) just after it: "
        f"{secs:.2f} s ({loop_s / secs:.2f}x the loop)"
    )
    figures["cleanup_loop"] = {"loop_s": loop_s, "batch_s": secs}
    runs = {}
    for label, job, jobs in (
        ("legs, 1 process", "batch.Cleanup()", 1),
        ("legs, 2 processes", "batch.Cleanup()", 2),
        ("edit, 1 process", "batch.Cleanup(method='edit')", 1),
    ):
        secs, n, programs, compiles, failed, metrics = fresh_run(
            job, lib, tmp / f"cleaned-{len(runs)}", jobs
        )
        runs[label] = {
            "batch_s": secs,
            "frames_per_s": n / secs,
            "programs": programs,
            "compilations": compiles,
            "failed": failed,
            "metrics": metrics,
        }
    base = cleanup_clip_by_clip(lib, tmp / "cleaned-baseline")
    print(
        f"cleanup clip by clip (one edit per clip): {base['seconds']:.1f} s, "
        f"{base['frames'] / base['seconds']:,.0f} frames/s, {base['compilations']} XLA "
        f"compilations; skate {base['skate_before']:.3f} -> {base['skate_after']:.3f} heights"
    )
    for label, r in runs.items():
        m = r["metrics"]
        print(
            f"batch cleanup, {label}: {r['batch_s']:.1f} s, {r['frames_per_s']:,.0f} frames/s "
            f"({base['seconds'] / r['batch_s']:.2f}x clip by clip), {r['programs']} solves "
            f"compiled, {r['compilations']} XLA compilations, {r['failed']} failed; skate "
            f"{m.get('skate before (heights)', 0):.3f} -> {m.get('skate after (heights)', 0):.3f}"
            f" heights, {m.get('clips not converged', 0):.0f} clips not converged"
        )
    figures["cleanup"] = {"clips": clips, "frames": frames, "runs": runs, "baseline": base}


def make_trajectories(folder: Path, clips: int, lo: int, hi: int, seed: int = 2):
    """`clips` .npz trajectory files from the CMU take; returns (skeleton, frames)."""
    rng = np.random.default_rng(seed)
    sk, m = load_bvh(BVH / SOURCES[0])
    pos, _ = batch.fk_frames(sk, m.pose)
    size = float(np.ptp(sk.rest_world_positions(), axis=0).max())
    folder.mkdir(parents=True, exist_ok=True)
    total = 0
    for k in range(clips):
        n = int(rng.integers(lo, hi + 1))
        p = pos[(int(rng.integers(m.num_frames)) + np.arange(n)) % m.num_frames].astype(float)
        p += rng.normal(scale=0.005 * size, size=p.shape)
        p[rng.random(p.shape[:2]) < 0.05] = np.nan
        np.savez(folder / f"take{k:04d}.npz", positions=p, names=np.asarray(sk.names), fps=m.fps)
        total += n
    return sk, total


def bench_ik(tmp: Path, clips: int, lo: int, hi: int, figures: dict) -> None:
    lib = tmp / "trajectories"
    sk, frames = make_trajectories(lib, clips, lo, hi)
    print(f"ik library: {clips} trajectory files, {frames:,} frames")
    secs, n, programs, compiles, failed, metrics = fresh_run(
        f"batch.IK(load_bvh({str(BVH / SOURCES[0])!r})[0])", lib, tmp / "fitted"
    )
    t0 = time.perf_counter()
    before = batch.compilations()
    worst = 0.0
    for path in sorted(lib.glob("*.npz")):
        traj = batch.read_trajectories(path)[None]
        r = batch.fit_clip(sk, traj, window=traj.num_frames)
        worst = max(worst, r.max() / r.size)
    base_s, base_compiles = time.perf_counter() - t0, batch.compilations() - before
    print(
        f"ik clip by clip (one window per clip): {base_s:.1f} s, {frames / base_s:,.0f} "
        f"frames/s, {base_compiles} XLA compilations, largest residual {worst:.4f} sizes"
    )
    print(
        f"batch ik, 1 process: {secs:.1f} s, {n / secs:,.0f} frames/s "
        f"({base_s / secs:.2f}x clip by clip), {programs} window fits compiled, "
        f"{compiles} XLA compilations, {failed} failed; largest residual "
        f"{metrics.get('max residual (sizes)', 0):.4f} sizes"
    )
    figures["ik"] = {
        "clips": clips,
        "frames": frames,
        "batch_s": secs,
        "batch_programs": programs,
        "batch_compilations": compiles,
        "batch_metrics": metrics,
        "baseline_s": base_s,
        "baseline_compilations": base_compiles,
    }


def phases(lib: Path, out: Path) -> dict:
    """Where one `batch fk` run's seconds go, by timers around its phases (run it in a fresh
    process, as `--phases` does): the first FK call of each rig (tracing, lowering, loading or
    compiling its program), the later FK calls (submit; wait and copy back), reading, hashing
    and the header, the rows' parse, `describe` (the up axis and height), and the rest (zip
    members, the spread frames' poses, the engine and the manifest)."""
    # internal: timers around the job's own steps, to say where a run's time goes
    from jaxik.batch import _fk
    from jaxik.io.bvh import BVHChunks

    acc: dict[str, float] = {}

    def timed(name, fn):
        def wrapped(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                acc[name] = acc.get(name, 0.0) + time.perf_counter() - t

        return wrapped

    _fk.open_chunks = timed("read, hash, header", _fk.open_chunks)
    _fk.describe = timed("describe (up axis, height)", _fk.describe)
    _fk.ChunkedFK.fetch = timed("FK fetch (wait, copy back)", _fk.ChunkedFK.fetch)
    submit, rows = _fk.ChunkedFK.submit_rows, BVHChunks.rows

    def submit_rows(self, data, layout, rotations):
        known = batch.FK.programs()
        t = time.perf_counter()
        started = submit(self, data, layout, rotations)
        first = batch.FK.programs() > known
        name = "FK first call of a rig (trace, lower, load)" if first else "FK submit"
        acc[name] = acc.get(name, 0.0) + time.perf_counter() - t
        return started

    def timed_rows(self, text=False):
        chunks = rows(self, text)
        while True:
            t = time.perf_counter()
            chunk = next(chunks, None)
            acc["parse rows"] = acc.get("parse rows", 0.0) + time.perf_counter() - t
            if chunk is None:
                return
            yield chunk

    _fk.ChunkedFK.submit_rows, BVHChunks.rows = submit_rows, timed_rows
    s = batch.run(batch.FK(), lib, out)
    acc["rest (zip members, spread poses, engine, manifest)"] = s.seconds - sum(acc.values())
    return {"run_s": s.seconds, "compilations": s.compilations, **acc}


def bench_phases(lib: Path) -> None:
    """`phases` in fresh processes: with an empty compilation cache (the programs compiled)
    and then with it filled (loaded), each beside the numpy script run just after."""
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(Path(tmp) / "jax-cache"))
        env.update(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.1")
        for label in ("empty cache", "programs cached"):
            code = (
                "import json, sys, time; from pathlib import Path; t0 = time.perf_counter(); "
                "import jaxik; t1 = time.perf_counter(); "
                "from benchmarks.bench_batch import phases; "
                f"r = phases(Path({str(lib)!r}), Path({tmp!r}) / {label!r}); "
                "print(json.dumps({'import jax and jaxik': t1 - t0, **r}))"
            )
            done = subprocess.run(
                [sys.executable, "-c", code], capture_output=True, text=True, check=True,
                cwd=ROOT, env=env,
            )  # fmt: skip
            numpy_s, _ = numpy_fk.main(lib, Path(tmp) / f"numpy {label}")
            print(f"{label} (load {os.getloadavg()[0]:.1f}; numpy script after it {numpy_s:.2f} s)")
            for k, v in json.loads(done.stdout.splitlines()[-1]).items():
                print(f"  {k}: {v:.2f}" + ("" if k == "compilations" else " s"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clips", type=int, default=200)
    ap.add_argument("--min-frames", type=int, default=600)
    ap.add_argument("--max-frames", type=int, default=6000)
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--cleanup", type=int, default=0, metavar="CLIPS", help="also bench cleanup")
    ap.add_argument("--cleanup-min", type=int, default=600)
    ap.add_argument("--cleanup-max", type=int, default=2400)
    ap.add_argument("--ik", type=int, default=0, metavar="CLIPS", help="also bench batch ik")
    ap.add_argument("--ik-min", type=int, default=300)
    ap.add_argument("--ik-max", type=int, default=3000)
    ap.add_argument("--skip-fk", action="store_true", help="only the cleanup and ik parts")
    ap.add_argument(
        "--phases",
        type=Path,
        metavar="LIBRARY",
        help="only where a fresh `batch fk` run on LIBRARY spends its time, beside the numpy "
        "script, and exit",
    )
    ap.add_argument(
        "--joints22", action="store_true", help="the fk library from CMU on 22 joints (LAFAN1's)"
    )
    args = ap.parse_args()
    if args.phases:
        bench_phases(args.phases)
        return
    figures: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.cleanup:
            bench_cleanup(tmp, args.cleanup, args.cleanup_min, args.cleanup_max, figures)
        if args.ik:
            bench_ik(tmp, args.ik, args.ik_min, args.ik_max, figures)
        if not args.skip_fk:
            bench_fk(tmp, args, figures)
    figures.update(machine=platform.processor() or platform.machine(), jax=jax.__version__)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))


def bench_fk(tmp: Path, args, figures: dict) -> None:
    """`batch fk` with 1 and 2 processes against FK clip by clip: without a compilation
    cache (the Python API in a fresh process), as the command line's first run has it (its
    cache folder empty: processes of one run share what the others compiled) and as its later
    runs have it (the programs on disk)."""
    lib = tmp / "library"
    t0 = time.perf_counter()
    frames = make_library(lib, args.clips, args.min_frames, args.max_frames, joints22=args.joints22)
    size = sum(p.stat().st_size for p in lib.rglob("*.bvh"))
    print(
        f"library: {args.clips} clips, {frames:,} frames, {size / 1e6:.0f} MB "
        f"({size / frames:.0f} bytes a frame; {time.perf_counter() - t0:.0f} s)"
    )
    base_s, base_compiles = clip_by_clip(lib, tmp / "baseline")
    print(
        f"clip by clip: {base_s:.1f} s, {frames / base_s:,.0f} frames/s, "
        f"{base_compiles} XLA compilations"
    )
    numpy_s, numpy_frames = numpy_fk.main(lib, tmp / "numpy")
    assert numpy_frames == frames
    print(
        f"numpy script (parse + FK + .npz per file): {numpy_s:.2f} s, "
        f"{frames / numpy_s:,.0f} frames/s"
    )
    figures.update(clips=args.clips, frames=frames, bytes=size, baseline_s=base_s, numpy_s=numpy_s)
    cache = tmp / "jax-cache"
    for label, cached in (("no cache", None), ("first run", "empty"), ("programs cached", "full")):
        for jobs in (1, 2):
            if cached == "empty" and cache.exists():
                shutil.rmtree(cache)
            where = None if cached is None else cache
            # the numpy script again just before: on a shared machine the load changes
            # within minutes, and each row's ratio is to the script timed beside it
            shutil.rmtree(tmp / "numpy", ignore_errors=True)
            beside_s, _ = numpy_fk.main(lib, tmp / "numpy")
            secs, n, programs, compiles, failed, _ = fresh_run(
                "batch.FK()", lib, tmp / f"out-{label}-{jobs}", jobs, where
            )
            assert n == frames and failed == 0, (n, frames, failed)
            print(
                f"batch fk, {label}, {jobs} process{'es' if jobs > 1 else ''}: {secs:.2f} s, "
                f"{n / secs:,.0f} frames/s, {size / secs / 1e6:.0f} MB/s "
                f"({base_s / secs:.2f}x clip by clip, {beside_s / secs:.2f}x the numpy script "
                f"timed just before it, {beside_s:.2f} s), {programs} FK programs, "
                f"{compiles} XLA compilations"
            )
            figures[f"{label} jobs{jobs}_s"] = secs
            figures[f"{label} jobs{jobs}_numpy_s"] = beside_s
        if cached == "empty":  # fill the cache for the next rows, as a first run leaves it
            fresh_run("batch.FK()", lib, tmp / "out-fill", 1, cache)


if __name__ == "__main__":
    main()
