"""Multilevel quasi-interpolant fit of a long clip: 10,000 frames x 96 channels, 6 levels.

Run: `python -m benchmarks.bench_bspline [--frames N] [--base-cells B] [--levels L] [--x64]`.

Data: the CMU clip cmu_01_01.bvh read with `jaxik.io.load_bvh` (root position and the 31
joints' rotations as rotation vectors, `log q` in jaxik's convention, 3 + 93 = 96 channels),
tiled forwards and backwards (so the joins are continuous) to the frame count. Without the
loader or the file, a smooth synthetic 96-channel walk-like signal (sums of sines), and the
output says so.

Prints the time after compilation (median and best of several runs, `block_until_ready`), the
compile time apart, the largest error over all samples and channels, and scipy's
`make_lsq_spline` on the finest knots timed in the same run (both of its methods), with the
ratio (with and without jaxik's per-level residuals, which scipy does not compute). Errors
are given as the largest and the RMS error over all samples and channels: the mocap clip has a
few glitched frames (frame 0 of the clip, for one) that dominate the largest error of any
smooth fit; rotations are made continuous in time before the log (no branch-cut jumps).
Because the quasi-interpolant is a local projection, at equal knots its error is a little
above global least squares; the last line compares at equal or better RMS error (one more
level for jaxik).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _clip_path() -> Path | None:
    env = os.environ.get("JAXIK_SHARED_DATA")
    candidates = [Path(env)] if env else []
    candidates += [p / "shared" / "data" for p in [ROOT.parent, *Path.cwd().resolve().parents]]
    for base in candidates:
        path = base / "bvh" / "cmu_01_01.bvh"
        if path.exists():
            return path
    return None


def _continuous(q: np.ndarray) -> np.ndarray:
    """Quaternions `(frames, ..., 4)` with signs chosen so each frame is on the hemisphere of
    the previous one (the first frame has w >= 0): a continuous curve in time."""
    q = np.where(q[:1, ..., :1] < 0, -q, q)
    step = np.sign(np.sum(q[1:] * q[:-1], axis=-1, keepdims=True))
    step = np.where(step == 0, 1, step)
    flips = np.concatenate([np.ones_like(step[:1]), np.cumprod(step, axis=0)], axis=0)
    return q * flips


def _rotation_vectors(q: np.ndarray) -> np.ndarray:
    """`log q` for unit wxyz quaternions: axis * half-angle (jaxik: exp(v) turns by 2|v|).

    The quaternions are first made continuous in time, so the rotation vectors are too: taking
    each frame's w >= 0 hemisphere instead puts a jump of about pi into any channel whose
    rotation passes 180 degrees (the CMU hips do), and that jump, not the fit, would then set
    the largest error of every method.
    """
    q = _continuous(q)
    xyz = q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1, keepdims=True)
    angle = np.arctan2(s, q[..., :1])
    scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1), 1.0)
    return xyz * scale


def _mirror_tile(x: np.ndarray, frames: int) -> np.ndarray:
    period = np.concatenate([x, x[::-1]], axis=0)
    reps = -(-frames // period.shape[0])
    return np.concatenate([period] * reps, axis=0)[:frames]


def load_signal(frames: int, channels: int = 96) -> tuple[np.ndarray, np.ndarray, str]:
    """Frame times (s) and a `(frames, channels)` signal, with a description of the source."""
    path = _clip_path()
    try:
        from jaxik.io import load_bvh

        if path is None:
            raise FileNotFoundError("cmu_01_01.bvh not found (set JAXIK_SHARED_DATA)")
        skeleton, motion = load_bvh(path)
        keep = [i for i, end in enumerate(skeleton.end_sites) if not end]
        rot = _rotation_vectors(np.asarray(motion.pose.rotations, np.float64)[:, keep])
        root = np.asarray(motion.pose.root_position, np.float64)
        data = np.concatenate([root, rot.reshape(rot.shape[0], -1)], axis=1)
        if data.shape[1] != channels:  # another rig: tile or cut the channels to the count
            data = np.tile(data, (1, -(-channels // data.shape[1])))[:, :channels]
        fps = float(motion.fps)
        what = (
            f"{path.name} via jaxik.io.load_bvh: root + {len(keep)} joint rotation vectors, "
            f"{motion.num_frames} frames mirror-tiled"
        )
        data = _mirror_tile(data, frames)
    except (ImportError, OSError, AttributeError, ValueError) as err:
        fps = 120.0
        rng = np.random.default_rng(0)
        t = np.arange(frames) / fps
        freq = rng.uniform(0.2, 2.0, (4, channels))
        phase = rng.uniform(0, 2 * np.pi, (4, channels))
        amp = rng.uniform(0.05, 0.5, (4, channels)) / np.arange(1, 5)[:, None]
        data = np.sum(amp * np.sin(2 * np.pi * freq * t[:, None, None] + phase), axis=1)
        what = f"SYNTHETIC sums of sines (CMU clip unavailable: {type(err).__name__}: {err})"
    return np.arange(frames) / fps, data, what


def timeit(f, repeats: int) -> tuple[float, float, float]:
    """Median and best wall time, and median CPU time of this process (steadier when the
    machine is shared), in seconds."""
    ts, cs = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return float(np.median(ts)), float(np.min(ts)), float(np.median(cs))


def knots(t0: float, t1: float, cells: int) -> np.ndarray:
    k = t0 + (t1 - t0) * np.arange(-3, cells + 4) / cells
    k[3], k[cells + 3] = t0, t1  # exactly the data range, as scipy requires
    return k


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--base-cells", type=int, default=40)
    ap.add_argument("--levels", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--x64", action="store_true", help="fit in float64 instead of float32")
    args = ap.parse_args(argv)
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from scipy.interpolate import make_lsq_spline

    import jaxik
    from jaxik.bspline import fit_multilevel

    times, data, what = load_signal(args.frames)
    dtype = jnp.float64 if args.x64 else jnp.float32
    t, z = jnp.asarray(times, dtype), jnp.asarray(data, dtype)
    base, levels = args.base_cells, args.levels
    finest = base * 2 ** (levels - 1)

    def compiled(levels, residuals=True):
        fit = jax.jit(lambda t, z: fit_multilevel(t, z, base, levels=levels, residuals=residuals))
        start = time.perf_counter()
        exe = fit.lower(t, z).compile()
        return exe, time.perf_counter() - start

    def errors(curve):
        e = np.asarray(curve(t), np.float64) - data
        return float(np.abs(e).max()), float(np.sqrt(np.mean(e**2)))

    fit_c, compile_s = compiled(levels)
    ml = fit_c(t, z)
    err, rms = errors(ml.collapse())
    run_med, run_min, run_cpu = timeit(lambda: fit_c(t, z), args.repeats)
    bare_c, _ = compiled(levels, residuals=False)
    bare_med, bare_min, bare_cpu = timeit(lambda: bare_c(t, z), args.repeats)
    # the public call on numpy input, with its input checks (compiled kernels are cached)
    fit_multilevel(times, data.astype(np.dtype(dtype)), base, levels=levels)
    eager_med, _, _ = timeit(
        lambda: fit_multilevel(times, data.astype(np.dtype(dtype)), base, levels=levels).levels,
        max(3, args.repeats // 5),
    )

    scipy = {}
    for method in ("qr", "norm-eq"):
        k = knots(times[0], times[-1], finest)

        def lsq(method=method, k=k):
            return make_lsq_spline(times, data, k, k=3, method=method)

        spline = lsq()
        med, _, cpu = timeit(lsq, 5 if method == "qr" else 15)
        e = spline(times) - data
        scipy[method] = (med, float(np.abs(e).max()), float(np.sqrt(np.mean(e**2))), cpu)
    best = min(scipy, key=lambda m: scipy[m][0])

    # equal or better error: jaxik with one more level against scipy on `finest` knots
    fit_more, compile_more = compiled(levels + 1)
    more = fit_more(t, z)
    err_more, rms_more = errors(more.collapse())
    more_med, _, _ = timeit(lambda: fit_more(t, z), args.repeats)
    more_bare, _ = compiled(levels + 1, residuals=False)
    more_bare_med, _, _ = timeit(lambda: more_bare(t, z), args.repeats)

    res = {
        "data": what,
        "frames": args.frames,
        "channels": data.shape[1],
        "dtype": np.dtype(dtype).name,
        "lattices": [base * 2**lv for lv in range(levels)],
        "jax": jax.__version__,
        "jaxik": jaxik.__version__,
        "machine": f"{platform.machine()} {platform.processor() or ''} "
        f"{os.cpu_count()} cores".strip(),
        "devices": str(jax.devices()),
        "run_ms_median": run_med * 1e3,
        "run_ms_best": run_min * 1e3,
        "run_cpu_ms_median": run_cpu * 1e3,
        "load_average_1min": os.getloadavg()[0],
        "compile_s": compile_s,
        "eager_call_ms_median": eager_med * 1e3,
        "run_ms_median_without_residuals": bare_med * 1e3,
        "run_ms_best_without_residuals": bare_min * 1e3,
        "run_cpu_ms_median_without_residuals": bare_cpu * 1e3,
        "max_error": err,
        "rms_error": rms,
        "residuals_per_level": [float(r) for r in np.asarray(ml.residuals)],
        "scipy_ms": {m: v[0] * 1e3 for m, v in scipy.items()},
        "scipy_max_error": {m: v[1] for m, v in scipy.items()},
        "scipy_rms_error": {m: v[2] for m, v in scipy.items()},
        "scipy_cpu_ms": {m: v[3] * 1e3 for m, v in scipy.items()},
        "ratio_vs_scipy": scipy[best][0] / run_med,
        "more_levels": levels + 1,
        "more_run_ms_median": more_med * 1e3,
        "more_compile_s": compile_more,
        "more_max_error": err_more,
        "more_rms_error": rms_more,
        "more_ratio_vs_scipy": scipy[best][0] / more_med,
        "more_run_ms_median_without_residuals": more_bare_med * 1e3,
        "more_ratio_vs_scipy_without_residuals": scipy[best][0] / more_bare_med,
    }
    print(f"B-spline benchmark: {args.frames:,} frames x {data.shape[1]} channels, {res['dtype']}")
    print(f"  data: {what}")
    print(
        f"  machine: {res['machine']}, jax {jax.__version__}, {res['devices']}, "
        f"load average {res['load_average_1min']:.1f}"
    )
    print(f"  jaxik fit_multilevel, {levels} quasi-interpolant levels ({base}..{finest} cells)")
    print(
        f"    run (jit)       {run_med * 1e3:8.2f} ms median, {run_min * 1e3:.2f} ms best, "
        f"{run_cpu * 1e3:.2f} ms CPU"
    )
    print(
        f"    without the per-level residuals {bare_med * 1e3:.2f} ms median, "
        f"{bare_min * 1e3:.2f} ms best, {bare_cpu * 1e3:.2f} ms CPU"
    )
    print(f"    compile         {compile_s:8.2f} s")
    print(f"    eager call      {eager_med * 1e3:8.2f} ms (numpy in, input checks)")
    print(f"    error           max {err:.2e}, RMS {rms:.2e}")
    print("    residual per level " + " ".join(f"{r:.1e}" for r in res["residuals_per_level"]))
    for method, (med, e, r, cpu) in scipy.items():
        print(
            f"  scipy make_lsq_spline ({finest} cells, {method:7s}) {med * 1e3:8.2f} ms "
            f"({cpu * 1e3:.2f} ms CPU), error max {e:.2e}, RMS {r:.2e}"
        )
    print(f"  ratio (scipy {best} / jaxik)   {res['ratio_vs_scipy']:8.1f} x faster")
    print(
        f"  ratio without residuals (scipy computes none) {scipy[best][0] / bare_med:8.1f} x faster"
    )
    verdict = "equal or better" if rms_more <= scipy[best][2] else "WORSE"
    print(
        f"  at {verdict} RMS error: jaxik {levels + 1} levels ({2 * finest} cells) "
        f"{more_med * 1e3:.2f} ms, error max {err_more:.2e}, RMS {rms_more:.2e}, "
        f"vs scipy {finest} cells: {res['more_ratio_vs_scipy']:.1f} x faster; without "
        f"residuals {more_bare_med * 1e3:.2f} ms, "
        f"{res['more_ratio_vs_scipy_without_residuals']:.1f} x faster"
    )
    outdir = ROOT / "benchmarks" / "out"
    outdir.mkdir(exist_ok=True)
    (outdir / "bspline.json").write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
