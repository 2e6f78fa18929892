"""Whole-clip IK on CMU 01_01: 1,000 frames, 5 position targets from the clip 30 frames later.

Run: `python -m benchmarks.bench_ik [--frames N] [--x64] [--repeats R] [--quick]`.

For each solver (one jitted `solve_clip` call over the clip, every frame starting from its own
pose) it prints frame-solves per second, steps (median, p90), final error (median and max of
each frame's largest target error, over the skeleton height), and compile time apart from run
time. Baselines timed in the same run: `scipy.optimize.least_squares` frame by frame on the
same residuals and Jacobian (jitted), and optimistix's Levenberg-Marquardt vmapped over the
clip (`optimistix.least_squares`, its own loop and its own autodiff Jacobian).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[1]
BONES = ("LeftHand", "RightHand", "LeftFoot", "RightFoot", "Head")


def _data() -> Path:
    env = os.environ.get("JAXIK_SHARED_DATA")
    path = Path(env) if env else ROOT.parent / "shared" / "data"
    path = path / "bvh" / "cmu_01_01.bvh"
    if not path.exists():
        raise SystemExit(f"needs {path} (the shared data folder)")
    return path


def _timed(fn, repeats):
    ts = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return out, min(ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--start", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--x64", action="store_true", help="float64 (default float32)")
    ap.add_argument("--scipy-frames", type=int, default=100)
    ap.add_argument("--quick", action="store_true", help="GN/LM and the baselines only")
    args = ap.parse_args(argv)
    if args.x64:
        jax.config.update("jax_enable_x64", True)

    import equinox as eqx
    import jax.numpy as jnp
    import jax.tree_util as jtu
    import numpy as np
    import optimistix as optx
    import scipy.optimize

    from jaxik.fk import fk
    from jaxik.io import load_bvh
    from jaxik.solvers import (
        RESULTS,
        DampedLeastSquares,
        GaussNewton,
        JacobianTranspose,
        LevenbergMarquardt,
        PositionTarget,
        Problem,
        PseudoInverse,
        SelectivelyDampedLeastSquares,
        WholeBody,
        guess_limbs,
        solve_clip,
    )

    sk, motion = load_bvh(_data())
    dtype = jnp.float64 if args.x64 else jnp.float32
    n, s = args.frames, args.start
    clip = motion[s : s + n]
    clip_pose = clip.pose.astype(dtype)
    later = jax.jit(lambda p: fk(sk, p).positions)(motion[s + 30 : s + 30 + n].pose)
    height = sk.height()
    targets = [PositionTarget(b, later[:, sk.index(b)].astype(dtype)) for b in BONES]
    problem = Problem(sk, targets)
    auto = Problem(sk, targets, jacobian="autodiff")
    fwd = Problem(sk, targets, jacobian="fwd")
    print(
        f"jaxik IK benchmark: {n} frames of cmu_01_01.bvh ({sk.num_bones} bones), "
        f"{len(BONES)} position targets from 30 frames later, "
        f"{'float64' if args.x64 else 'float32'}; jax {jax.__version__}, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
        f"devices {len(jax.devices())}"
    )

    rows = []

    def run(name, prob, solver, steps=100):
        f = jax.jit(lambda p, c: solve_clip(p, c, solver, max_steps=steps))
        t = time.perf_counter()
        compiled = f.lower(prob, clip_pose).compile()
        compile_s = time.perf_counter() - t
        sol, run_s = _timed(lambda: compiled(prob, clip_pose), args.repeats)
        st = np.asarray(sol.steps)
        err = np.asarray(sol.target_errors).max(-1) / height
        ok = float(np.mean(np.asarray(sol.result == RESULTS.successful)))
        rows.append(
            (name, n / run_s, np.median(st), np.percentile(st, 90), np.median(err), err.max(),
             compile_s, run_s, ok)
        )  # fmt: skip
        print(
            f"  {name:34s} {n / run_s:9.0f} solves/s  steps {np.median(st):.0f}/"
            f"{np.percentile(st, 90):.0f}  err {np.median(err):.1e}/{err.max():.1e}  "
            f"compile {compile_s:.2f} s  run {run_s * 1e3:.1f} ms  ok {ok:.3f}",
            flush=True,
        )

    run("GaussNewton (geometric J)", problem, GaussNewton())
    run("LevenbergMarquardt (geometric J)", problem, LevenbergMarquardt())
    run("GaussNewton (autodiff J, rev)", auto, GaussNewton())
    run("LevenbergMarquardt (autodiff J, rev)", auto, LevenbergMarquardt())
    run("GaussNewton (autodiff J, fwd)", fwd, GaussNewton())
    if not args.quick:
        run("DampedLeastSquares(1e-3)", problem, DampedLeastSquares(1e-3))
        run("PseudoInverse", problem, PseudoInverse())
        run("SelectivelyDampedLeastSquares", problem, SelectivelyDampedLeastSquares())
        run("JacobianTranspose (atol 1e-5)", problem, JacobianTranspose(atol=1e-5), 3000)
        run("WholeBody(LM), 13 DOF", problem, WholeBody(guess_limbs(sk)))
        run("WholeBody(GaussNewton), 13 DOF", problem, WholeBody(guess_limbs(sk), GaussNewton()))

    # -- baseline 1: optimistix LM vmapped over the clip, its own loop and Jacobian ---------
    # per frame: the target positions, and the same residuals and Jacobian as the solvers'
    arrays = tuple(t.position for t in targets)

    def one_param(arr, pose):
        one = Problem(sk, [PositionTarget(b, p) for b, p in zip(BONES, arr, strict=True)])
        return LevenbergMarquardt().parameterise(one, pose)

    def optx_one(arr, pose):
        param = one_param(arr, pose)
        sol = optx.least_squares(
            lambda x, _: param.residual_rows(x),
            optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6),
            param.zeros(),
            max_steps=100,
            throw=False,
        )
        err = param.evaluate(sol.value)[1]
        return err, sol.stats["num_steps"]

    f = jax.jit(jax.vmap(optx_one))
    t = time.perf_counter()
    compiled = f.lower(arrays, clip_pose).compile()
    c_optx = time.perf_counter() - t
    (err, st), r_optx = _timed(lambda: compiled(arrays, clip_pose), max(1, args.repeats // 2))
    err = np.asarray(err).max(-1)
    st = np.asarray(st)
    stats = (np.median(st), np.percentile(st, 90), np.median(err), err.max())
    rows.append(("optimistix LM, vmapped (baseline)", n / r_optx, *stats, c_optx, r_optx, 1.0))
    print(f"  {rows[-1][0]:34s} {n / r_optx:9.0f} solves/s  compile {c_optx:.2f} s", flush=True)

    # -- baseline 2: scipy least_squares frame by frame, same residuals and Jacobian --------
    res_fn = eqx.filter_jit(lambda x, arr, pose: one_param(arr, pose).residual_rows(x))
    jac_fn = eqx.filter_jit(lambda x, arr, pose: one_param(arr, pose).linearise(x)[1])
    m = min(args.scipy_frames, n)
    frames = [jtu.tree_map(lambda a, i=i: a[i], arrays) for i in range(m)]
    poses = [clip_pose[i] for i in range(m)]
    x0 = np.zeros(one_param(frames[0], poses[0]).n)
    res_fn(jnp.asarray(x0, dtype), frames[0], poses[0])  # compile outside the timing
    jac_fn(jnp.asarray(x0, dtype), frames[0], poses[0])
    t = time.perf_counter()
    nfev, errs = [], []
    for arr, pose in zip(frames, poses, strict=True):
        out = scipy.optimize.least_squares(
            lambda x, arr=arr, pose=pose: np.asarray(res_fn(jnp.asarray(x, dtype), arr, pose)),
            x0,
            jac=lambda x, arr=arr, pose=pose: np.asarray(jac_fn(jnp.asarray(x, dtype), arr, pose)),
            method="trf",
            xtol=1e-10,
            ftol=1e-10,
            gtol=1e-10,
        )
        nfev.append(out.njev)
        errs.append(np.linalg.norm(out.fun.reshape(-1, 3), axis=-1).max())  # / height already
    r_scipy = (time.perf_counter() - t) * n / m
    errs = np.asarray(errs)
    stats = (np.median(nfev), np.percentile(nfev, 90), np.median(errs), errs.max())
    rows.append(("scipy least_squares loop (baseline)", n / r_scipy, *stats, 0.0, r_scipy, 1.0))
    print(f"  {rows[-1][0]:34s} {n / r_scipy:9.0f} solves/s  (on {m} frames)", flush=True)

    print()
    print("| solver | frame-solves/s | steps median / p90 | error median / max (x height) "
          "| compile (s) | vs scipy | vs optimistix |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, rate, smed, sp90, emed, emax, comp, _, ok in rows:
        note = "" if ok == 1.0 else f" ({ok:.1%} successful)"
        print(
            f"| {name}{note} | {rate:,.0f} | {smed:.0f} / {sp90:.0f} | {emed:.1e} / {emax:.1e} "
            f"| {comp:.2f} | {rate * r_scipy / n:.0f}x | {rate * r_optx / n:.1f}x |"
        )


if __name__ == "__main__":
    main()
