"""FK throughput on the CMU 31-joint skeleton tiled to 100,000 frames (float32).

Run: `python -m benchmarks.bench_fk [--frames N] [--repeats R]`. Prints the jaxik figures, the
plain-numpy quaternion FK baseline timed in the same run, their ratio, and compile times.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxik
from jaxik.fk import fk
from jaxik.pose import Pose
from jaxik.skeleton import Skeleton

ROOT = Path(__file__).resolve().parents[1]
CMU = ROOT.parent / "shared" / "data" / "bvh" / "cmu_01_01.bvh"


def load_clip() -> tuple[Skeleton, np.ndarray, np.ndarray, str]:
    """CMU skeleton (31 joints, End Sites dropped) and its rotations/root as float32."""
    from jaxik.io import load_bvh

    if not CMU.exists():
        raise SystemExit(f"needs {CMU} (the shared data folder)")
    sk, motion = load_bvh(CMU)
    keep = [i for i, e in enumerate(sk.end_sites) if not e]
    remap = {old: new for new, old in enumerate(keep)}
    parents = [remap[sk.parents[i]] if sk.parents[i] >= 0 else -1 for i in keep]
    offsets = np.asarray(sk.offsets, np.float32)[keep]
    skel = Skeleton([sk.names[i] for i in keep], parents, offsets)
    rot = np.asarray(motion.pose.rotations, np.float32)[:, keep]
    root = np.asarray(motion.pose.root_position, np.float32)
    return skel, rot, root, f"{CMU.name} ({len(keep)} joints, {motion.num_frames} frames)"


def numpy_fk(parents, offsets, root, rot):
    """Plain-numpy quaternion FK, vectorised over frames, bone by bone (the baseline)."""
    n, b = rot.shape[:2]
    wr = np.empty_like(rot)
    wp = np.empty((n, b, 3), rot.dtype)
    for i, p in enumerate(parents):
        q = rot[:, i]
        if p < 0:
            wr[:, i], wp[:, i] = q, root
            continue
        a = wr[:, p]
        aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
        bw, bx, by, bz = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        wr[:, i, 0] = aw * bw - ax * bx - ay * by - az * bz
        wr[:, i, 1] = aw * bx + ax * bw + ay * bz - az * by
        wr[:, i, 2] = aw * by - ax * bz + ay * bw + az * bx
        wr[:, i, 3] = aw * bz + ax * by - ay * bx + az * bw
        u = a[:, 1:]
        t = 2.0 * np.cross(u, offsets[i])
        wp[:, i] = wp[:, p] + offsets[i] + aw[:, None] * t + np.cross(u, t)
    return wr, wp


def timeit(f, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), float(np.min(ts))


def interleaved(fns: dict, rounds: int, repeats: dict) -> dict:
    """Median and best wall time of each callable, timed in alternating rounds so that a load
    change on a shared machine hits every figure alike."""
    ts = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            for _ in range(repeats.get(k, 1)):
                t = time.perf_counter()
                jax.block_until_ready(f())
                ts[k].append(time.perf_counter() - t)
    return {k: (float(np.median(v)), float(np.min(v))) for k, v in ts.items()}


def _deep_row(rng, depth: int, frames: int, scan_depth: int) -> dict:
    parents = [-1] + list(range(depth - 1)) + [int(rng.integers(0, depth)) for _ in range(12)]
    nb = len(parents)
    offsets = rng.normal(size=(nb, 3)).astype(np.float32)
    sk = Skeleton([f"b{i}" for i in range(nb)], parents, offsets)
    q = rng.normal(size=(frames, nb, 4))
    q = (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32)
    root = rng.normal(size=(frames, 3)).astype(np.float32)
    pose = Pose(jnp.asarray(root), jnp.asarray(q))
    t0 = time.perf_counter()
    fk_c = jax.jit(fk).lower(sk, pose).compile()
    c_fk = time.perf_counter() - t0

    def loss(offsets, rotations):
        s = Skeleton(sk.names, sk.parents, offsets)
        return jnp.mean(fk(s, Pose(pose.root_position, rotations)).positions ** 2)

    t0 = time.perf_counter()
    g_c = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(sk.offsets, pose.rotations).compile()
    c_g = time.perf_counter() - t0
    run, _ = timeit(lambda: fk_c(sk, pose), 5)
    g_run, _ = timeit(lambda: g_c(sk.offsets, pose.rotations), 5)
    np_run, _ = timeit(lambda: numpy_fk(sk.parents, offsets, root, q), 2)
    return {
        "depth": len(sk.levels),
        "path": "scan" if len(sk.levels) > scan_depth else "unrolled",
        "compile_fk_s": c_fk,
        "compile_grad_s": c_g,
        "fk_frames_per_s": frames / run,
        "grad_frames_per_s": frames / g_run,
        "numpy_frames_per_s": frames / np_run,
    }


def deep_trees(frames: int = 10_000, spines=(12, 16, 20, 40, 80)) -> list[dict]:
    """Compile and run times of FK and its gradient on spines of that many bones with 12 side
    bones (a tail or a rope): up to `SCAN_DEPTH` levels unrolled, deeper trees as a scan.
    numpy quaternion FK on the same tree is the baseline."""
    from jaxik.fk import SCAN_DEPTH

    rng = np.random.default_rng(0)
    rows = []
    print(f"\nDeep trees ({frames:,} frames, float32; a scan past {SCAN_DEPTH} levels)")
    for spine in spines:
        r = _deep_row(rng, spine, frames, SCAN_DEPTH)
        rows.append(r)
        print(
            f"  {r['depth']:3d} levels ({r['path']:8s}) compile fk {r['compile_fk_s']:5.2f} s, "
            f"grad {r['compile_grad_s']:5.2f} s; fk {r['fk_frames_per_s'] / 1e6:6.2f} M frames/s, "
            f"grad {r['grad_frames_per_s'] / 1e6:6.3f} M, "
            f"numpy {r['numpy_frames_per_s'] / 1e6:6.3f} M "
            f"({r['fk_frames_per_s'] / r['numpy_frames_per_s']:5.1f}x)"
        )
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args(argv)

    skel, rot, root, what = load_clip()
    reps = -(-args.frames // rot.shape[0])
    rot = np.tile(rot, (reps, 1, 1))[: args.frames]
    root = np.tile(root, (reps, 1))[: args.frames]
    n = rot.shape[0]
    pose = Pose(jnp.asarray(root), jnp.asarray(rot))

    t0 = time.perf_counter()
    fk_c = jax.jit(fk).lower(skel, pose).compile()
    compile_fk = time.perf_counter() - t0

    def loss(offsets, rotations, root_position):
        s = Skeleton(skel.names, skel.parents, offsets)
        return jnp.mean(fk(s, Pose(root_position, rotations)).positions ** 2)

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
    t0 = time.perf_counter()
    grad_c = grad.lower(skel.offsets, pose.rotations, pose.root_position).compile()
    compile_grad = time.perf_counter() - t0

    out = fk_c(skel, pose)
    wr, wp = numpy_fk(skel.parents, np.asarray(skel.offsets), root, rot)
    err = float(np.abs(np.asarray(out.positions) - wp).max())

    off = np.asarray(skel.offsets)
    times = interleaved(
        {
            "fk": lambda: fk_c(skel, pose),
            "grad": lambda: grad_c(skel.offsets, pose.rotations, pose.root_position),
            "numpy": lambda: numpy_fk(skel.parents, off, root, rot),
        },
        rounds=max(1, args.repeats // 2),
        repeats={"fk": 2, "grad": 2},
    )
    (fk_med, fk_min), (g_med, g_min), (np_med, np_min) = times["fk"], times["grad"], times["numpy"]
    res = {
        "clip": what,
        "frames": n,
        "dtype": "float32",
        "jax": jax.__version__,
        "jaxik": jaxik.__version__,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "devices": str(jax.devices()),
        "fk_frames_per_s": n / fk_med,
        "fk_frames_per_s_best": n / fk_min,
        "grad_frames_per_s": n / g_med,
        "grad_frames_per_s_best": n / g_min,
        "numpy_frames_per_s": n / np_med,
        "numpy_frames_per_s_best": n / np_min,
        "ratio_vs_numpy": np_med / fk_med,
        "ratio_vs_numpy_best": np_min / fk_min,
        "compile_fk_s": compile_fk,
        "compile_grad_s": compile_grad,
        "max_abs_diff_vs_numpy": err,
    }
    print(f"FK benchmark: {what} tiled to {n:,} frames, float32, {res['devices']}")
    print("  (median / best of interleaved rounds)")
    print(f"  jaxik fk            {n / fk_med / 1e6:8.2f} / {n / fk_min / 1e6:.2f} M frames/s")
    print(f"  numpy quaternion FK {n / np_med / 1e6:8.2f} / {n / np_min / 1e6:.2f} M frames/s")
    print(f"  ratio               {np_med / fk_med:8.1f} / {np_min / fk_min:.1f} x")
    print(f"  grad of loss        {n / g_med / 1e6:8.2f} / {n / g_min / 1e6:.2f} M frames/s")
    print(f"  compile fk          {compile_fk:8.2f} s   compile grad {compile_grad:.2f} s")
    print(f"  max |fk - numpy|    {err:.2e}")
    res["deep_trees"] = deep_trees()
    outdir = ROOT / "benchmarks" / "out"
    outdir.mkdir(exist_ok=True)
    (outdir / "fk.json").write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
