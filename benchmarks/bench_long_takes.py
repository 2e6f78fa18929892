"""Long takes through the batch jobs: peak resident memory and time, each against its
baseline timed in this run, each run in a fresh process as a user starts it.

    python -m benchmarks.bench_long_takes [--frames 108000] [--csv] [--ikf N] [--gltf N]
                                          [--own-times] [--skip-ik]

- `batch ik`, with the per-frame arrays in scratch files (the default past 32 MiB) against
  the same fit held in memory. The take is CMU 01_01 on 22 joints (the LAFAN1 joint set),
  tiled to `--frames` frames, its FK'd joint positions with noise and 5 % of the joints
  missing, written as `batch fk` writes positions (float32, an uncompressed `.npz`); `--csv`
  adds the same take as a CSV.
- `batch fk` and `batch cleanup` of an `.ikf` take (`--ikf` frames of CMU 01_01, float32)
  and of a `.glb` one (`--gltf` frames, as `save_gltf` writes it), streamed chunk by chunk
  against the same job's whole-clip path (`load_character`). `--own-times` gives each of
  the `.glb`'s channels a time accessor of its own (the same times), as exporters that key
  each bone apart write them, instead of the one all channels share.

A short take of 1,000 frames gives each configuration's fixed cost (JAX, the compiled code).
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import numpy as np

from jaxik import batch
from jaxik.io import load_bvh, save_bvh

from .bench_batch import BVH, SOURCES, rig22

# Resident memory is sampled every 20 ms from /proc: anonymous pages (what only swap could
# page out) apart from file pages (the maps, which the system drops or writes back as it needs).
_RUN = """
import json, resource, sys, threading, time
peak = {{"RssAnon": 0, "RssFile": 0}}
def sample():
    while True:
        for line in open("/proc/self/status"):
            key = line.split(":")[0]
            if key in peak:
                peak[key] = max(peak[key], int(line.split()[1]))
        time.sleep(0.02)
threading.Thread(target=sample, daemon=True).start()
import jaxik.batch._scratch as scratch
from jaxik import batch
from jaxik.io import load_bvh, load_character
if {memory}:
    scratch.LIMIT = 1 << 62  # every array in memory: the baseline
job = {job}
t0 = time.perf_counter()
if {whole}:  # the job's whole-clip path: each file loaded whole, then its run_clip
    from pathlib import Path
    Path({out!r}).mkdir(parents=True)
    frames, failed, metrics = 0, [], {{}}
    for clip in batch.find_clips({inp!r}, job.suffixes if hasattr(job, "suffixes") else
                                 (".bvh", ".ikf", ".gltf", ".glb")):
        frames += job.run_clip(load_character(clip.path), clip, {out!r}).frames
else:
    s = batch.run(job, {inp!r}, {out!r})
    frames, failed, metrics = s.frames, s.failed, s.metrics
sec = time.perf_counter() - t0
time.sleep(0.05)
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
anon, files = peak["RssAnon"] / 1024, peak["RssFile"] / 1024
print(json.dumps([sec, frames, rss, anon, files, len(failed), metrics]))
"""


def run(job: str, inp: Path, out: Path, memory: bool = False, whole: bool = False) -> dict:
    code = _RUN.format(job=job, memory=memory, whole=whole, inp=str(inp), out=str(out))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(done.stderr[-3000:])
    sec, frames, rss, anon, files, failed, metrics = json.loads(done.stdout.splitlines()[-1])
    if failed:
        raise SystemExit(f"{inp}: the fit failed")
    return {
        "seconds": sec,
        "frames": frames,
        "peak_rss_mb": rss,
        "peak_anon_mb": anon,
        "peak_file_mb": files,
        "metrics": metrics,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=108_000, help="the long take (1 h at 30 fps)")
    ap.add_argument("--csv", action="store_true", help="also the take as a CSV")
    ap.add_argument("--ikf", type=int, default=0, metavar="FRAMES", help="also an .ikf take")
    ap.add_argument("--gltf", type=int, default=0, metavar="FRAMES", help="also a .glb take")
    ap.add_argument("--own-times", action="store_true", help="a time accessor per glTF channel")
    ap.add_argument("--skip-ik", action="store_true", help="only the .ikf take")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()
    if not (BVH / SOURCES[0]).exists():
        raise SystemExit(f"needs {BVH / SOURCES[0]} (the shared data folder)")
    sk, m = rig22(*load_bvh(BVH / SOURCES[0]))
    pos = np.asarray(batch.fk_frames(sk, m.pose)[0], np.float64)
    size = float(np.ptp(sk.rest_world_positions(), axis=0).max())
    tmp = Path(tempfile.mkdtemp(prefix="jaxik-long-takes-"))
    figures: dict = {
        "machine": platform.processor() or platform.machine(),
        "jax": jax.__version__,
        "joints": sk.num_bones,
    }
    try:
        rig = tmp / "rig22.bvh"
        save_bvh(rig, sk, m[:1])
        if args.ikf:
            bench_file(tmp, args.ikf, "ikf", figures)
        if args.gltf:
            bench_file(tmp, args.gltf, "glb", figures, own_times=args.own_times)
        if args.skip_ik:
            return
        rng = np.random.default_rng(7)
        cases = [("short", "npz", 1000), ("long", "npz", args.frames)]
        cases += [("long", "csv", args.frames)] if args.csv else []
        for label, fmt, n in cases:
            folder = tmp / f"{label}-{fmt}"
            folder.mkdir()
            noise = rng.normal(scale=0.003 * size, size=(n, *pos.shape[1:]))
            p = pos[np.arange(n) % len(pos)] + noise
            p[rng.random(p.shape[:2]) < 0.05] = np.nan
            if fmt == "npz":
                np.savez(
                    folder / "take.npz",
                    positions=p.astype(np.float32),
                    names=np.asarray(sk.names),
                    fps=30.0,
                )
            else:
                cols = ",".join(f"{j}.{a}" for j in sk.names for a in "xyz")
                flat = p.reshape(n, -1)
                np.savetxt(folder / "take.csv", flat, delimiter=",", header=cols, comments="")
            del p, noise
            for memory in (True, False):
                key = f"{label} {fmt}, {'in memory' if memory else 'scratch files'}"
                out = tmp / f"out-{label}-{fmt}-{memory}"
                r = run(f"batch.IK(load_bvh({str(rig)!r})[0])", folder, out, memory)
                figures[key] = r
                print(
                    f"{key}: {r['frames']:,} frames in {r['seconds']:.1f} s "
                    f"({r['frames'] / r['seconds']:,.0f} frames/s), peak anonymous "
                    f"{r['peak_anon_mb']:.0f} MB, file pages {r['peak_file_mb']:.0f} MB, "
                    f"RSS {r['peak_rss_mb']:.0f} MB",
                    flush=True,
                )
                shutil.rmtree(out)
        for fmt in ("npz", "csv")[: 1 + args.csv]:
            for how in ("in memory", "scratch files"):
                grow = (
                    figures[f"long {fmt}, {how}"]["peak_anon_mb"]
                    - figures[f"short npz, {how}"]["peak_anon_mb"]
                )
                per = grow * 2**20 / (args.frames - 1000)
                figures[f"anonymous growth, {fmt}, {how}"] = per
                print(f"{fmt}, {how}: anonymous peak grows {grow:.0f} MB, {per:.0f} bytes a frame")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if args.json:
            args.json.write_text(json.dumps(figures, indent=1))


def give_own_times(path: Path) -> None:
    """Rewrite a `.glb` so that every animation sampler has a time accessor of its own: a copy
    of the times it shared, appended to the binary chunk."""
    data = path.read_bytes()
    (js_len,) = struct.unpack_from("<I", data, 12)
    doc = json.loads(data[20 : 20 + js_len])
    blob = bytearray(data[20 + js_len + 8 :])
    used = set()
    for anim in doc.get("animations", []):
        for smp in anim["samplers"]:
            if smp["input"] not in used:
                used.add(smp["input"])
                continue
            acc = dict(doc["accessors"][smp["input"]])
            view = doc["bufferViews"][acc["bufferView"]]
            start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
            blob += bytes(-len(blob) % 4)
            doc["bufferViews"].append(
                {"buffer": 0, "byteOffset": len(blob), "byteLength": 4 * acc["count"]}
            )
            blob += blob[start : start + 4 * acc["count"]]
            acc.update(bufferView=len(doc["bufferViews"]) - 1, byteOffset=0)
            doc["accessors"].append(acc)
            smp["input"] = len(doc["accessors"]) - 1
    blob += bytes(-len(blob) % 4)
    doc["buffers"][0]["byteLength"] = len(blob)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    head = struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(js) + 8 + len(blob))
    chunks = struct.pack("<II", len(js), 0x4E4F534A) + js
    chunks += struct.pack("<II", len(blob), 0x004E4942) + bytes(blob)
    path.write_bytes(head + chunks)


def bench_file(tmp: Path, frames: int, suffix: str, figures: dict, own_times=False) -> None:
    from jaxik.io import save_gltf
    from jaxik.io.ikf import save_ikf

    sk, m = load_bvh(BVH / SOURCES[0])
    for label, n in (("short", 1000), ("long", frames)):
        (tmp / f"{suffix}-{label}").mkdir()
        idx = np.arange(n) % m.num_frames
        save = save_ikf if suffix == "ikf" else save_gltf
        take = tmp / f"{suffix}-{label}" / f"take.{suffix}"
        save(take, sk, type(m)(m.pose[idx], m.fps))
        if own_times:
            give_own_times(take)
    for job in ("batch.FK()", "batch.Cleanup()"):
        for whole in (True, False):
            for label in ("short", "long"):
                out = tmp / f"out-{suffix}"
                r = run(job, tmp / f"{suffix}-{label}", out, whole=whole)
                shutil.rmtree(out)
                how = "loaded whole" if whole else "streamed"
                key = f".{suffix}{' (own times)' * own_times} {label}, {job}, {how}"
                figures[key] = r
                print(
                    f"{key}: {r['frames']:,} frames in {r['seconds']:.2f} s "
                    f"({r['frames'] / r['seconds']:,.0f} frames/s), peak anonymous "
                    f"{r['peak_anon_mb']:.0f} MB",
                    flush=True,
                )


if __name__ == "__main__":
    main()
