"""Skinning throughput: JAX (dense and sparse LBS, DQS) against numpy, in one run.

    .venv/bin/python -m benchmarks.bench_skinning [--frames 10000] [--quick]

Cases (float32, XLA:CPU):
1. Fox.glb (1728 vertices, 24 bones, 4 influences) over 10,000 frames (its Survey clip tiled);
   all frames at once, output 10,000 x 1728 x 3 floats = 207 MB.
2. A 50,000-vertex mesh (4 smooth influences per vertex from the nearest bones) on the CMU
   skeleton (cmu_01_01.bvh, 38 bones), 10,000 frames streamed in chunks of 256 (the whole
   output would be 6 GB); each chunk is computed, waited for and dropped (the sparse layout,
   about 10x slower, streams 2048 frames).

For each: compile time (first call minus a second call), run time, vertices x frames per second
for LBS alone (world transforms given) and for FK + LBS (`jaxik.skinning.skin`), and two numpy
baselines timed in the same run on a subset of frames: a gather + einsum LBS (the textbook
form) and the same dense matrix product the JAX dense layout uses (numpy with BLAS).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxik.fk import Transforms, fk
from jaxik.mesh import Mesh, rest_world_transforms
from jaxik.pose import Motion, Pose
from jaxik.skeleton import Skeleton
from jaxik.skinning import dual_quaternion, linear_blend, skin

DATA = Path(
    os.environ.get("JAXIK_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


def _timed(fn, *args, repeat: int = 3):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return max(first - best, 0.0), best


def _np_world(transforms: Transforms, bones, ibm) -> np.ndarray:
    """Skinning matrices (F, J, 3, 4) in numpy from world rotations/positions."""
    q = np.asarray(transforms.rotations)[:, list(bones)]
    p = np.asarray(transforms.positions)[:, list(bones)]
    w, x, y, z = (q[..., i] for i in range(4))
    r = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    a = r @ ibm[:, :3, :3]
    t = np.einsum("fjik,jk->fji", r, ibm[:, :3, 3]) + p
    return np.concatenate([a, t[..., None]], axis=-1).astype(np.float32)


def np_lbs_gather(m: np.ndarray, verts, infl, weights) -> np.ndarray:
    """Textbook numpy LBS: gather the K matrices of each vertex, blend, apply."""
    blend = np.einsum("vk,fvkij->fvij", weights, m[:, infl])
    return np.einsum("fvij,vj->fvi", blend[..., :3], verts) + blend[..., 3]


def np_lbs_dense(m: np.ndarray, x: np.ndarray) -> np.ndarray:
    """numpy LBS as one BLAS product (V, 4J) @ (4J, F*3), the JAX dense layout, written out
    as (F, V, 3) like the JAX result."""
    f, j = m.shape[:2]
    mt = np.transpose(m, (1, 3, 0, 2)).reshape(j * 4, f * 3)
    return np.ascontiguousarray((x @ mt).reshape(-1, f, 3).transpose(1, 0, 2))


def _dense_x(mesh: Mesh) -> np.ndarray:
    v = np.asarray(mesh.vertices, np.float32)
    nv, nj = v.shape[0], len(mesh.bones)
    w = np.zeros((nv, nj), np.float32)
    np.add.at(w, (np.arange(nv)[:, None], np.asarray(mesh.influences)), np.asarray(mesh.weights))
    vh = np.concatenate([v, np.ones((nv, 1), np.float32)], 1)
    return (w[:, :, None] * vh[:, None, :]).reshape(nv, nj * 4)


def _tile(motion: Motion, frames: int) -> Motion:
    reps = -(-frames // motion.num_frames)
    p = motion.pose
    tile = lambda a: jnp.concatenate([a] * reps, axis=0)[:frames]  # noqa: E731
    return Motion(Pose(tile(p.root_position), tile(p.rotations), None), motion.fps)


def _report(name, value, unit=""):
    print(f"  {name:<52s} {value}{unit}")


def _numpy_baselines(mesh: Mesh, tr: Transforms, frames: int):
    ibm = np.asarray(mesh.inverse_bind, np.float64)
    m = _np_world(tr, mesh.bones, ibm)
    v = np.asarray(mesh.vertices, np.float32)
    infl, w = np.asarray(mesh.influences), np.asarray(mesh.weights, np.float32)
    x = _dense_x(mesh)
    out = {}
    for label, fn in (
        ("numpy gather+einsum", lambda: np_lbs_gather(m, v, infl, w)),
        ("numpy dense BLAS", lambda: np_lbs_dense(m, x)),
    ):
        fn()
        best = np.inf
        for _ in range(2):
            t0 = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t0)
        out[label] = mesh.num_vertices * frames / best
    return out, m


def bench_fox(frames: int, quick: bool) -> None:
    from jaxik.io.gltf import load_gltf

    path = DATA / "gltf" / "Fox.glb"
    if not path.exists():
        print(f"Fox.glb: skipped ({path} is absent)")
        return
    char = load_gltf(path)
    sk = char.skeleton
    sk = Skeleton(
        sk.names,
        sk.parents,
        np.asarray(sk.offsets, np.float32),
        np.asarray(sk.rest_rotations, np.float32),
    )
    mesh = char.meshes[0].astype(jnp.float32)
    motion = _tile(char.animation("Survey"), frames).pose.astype(jnp.float32)
    motion = Motion(motion, 24.0)
    nv = mesh.num_vertices
    print(
        f"\nFox.glb: {nv} vertices, {len(mesh.bones)} bones, "
        f"{mesh.num_influences} influences, {frames} frames"
    )
    tr = eqx.filter_jit(fk)(sk, motion.pose)
    jax.block_until_ready(tr)
    results = {}
    for label, fn in (
        (
            "LBS dense (transforms given)",
            eqx.filter_jit(lambda m, t: linear_blend(m, t, dense=True)),
        ),
        (
            "LBS sparse/gather (transforms given)",
            eqx.filter_jit(lambda m, t: linear_blend(m, t, dense=False)),
        ),
        ("DQS (transforms given)", eqx.filter_jit(dual_quaternion)),
    ):
        c, r = _timed(fn, mesh, tr, repeat=2 if quick else 3)
        results[label] = nv * frames / r
        _report(
            label,
            f"{nv * frames / r / 1e6:8.1f} M vertex-frames/s",
            f"  (run {r * 1e3:.0f} ms, compile {c:.2f} s)",
        )
    c, r = _timed(lambda: skin(sk, mesh, motion, dense=True), repeat=2 if quick else 3)
    _report(
        "FK + LBS dense, skin(motion)",
        f"{nv * frames / r / 1e6:8.1f} M vertex-frames/s",
        f"  (run {r * 1e3:.0f} ms, compile {c:.2f} s)",
    )
    sub = min(frames, 1000)
    base, _ = _numpy_baselines(mesh, Transforms(tr.rotations[:sub], tr.positions[:sub]), sub)
    for label, rate in base.items():
        _report(f"{label} ({sub} frames)", f"{rate / 1e6:8.1f} M vertex-frames/s")
    best_jax = results["LBS dense (transforms given)"]
    _report(
        "ratio JAX dense / numpy gather+einsum", f"{best_jax / base['numpy gather+einsum']:8.1f}x"
    )
    _report("ratio JAX dense / numpy dense BLAS", f"{best_jax / base['numpy dense BLAS']:8.1f}x")
    _report(
        "ratio JAX sparse / numpy gather+einsum",
        f"{results['LBS sparse/gather (transforms given)'] / base['numpy gather+einsum']:8.1f}x",
    )


def _synthetic_mesh(sk: Skeleton, nv: int, k: int = 4, seed: int = 0) -> Mesh:
    """Points scattered around the bone segments, weighted to their k nearest bones."""
    rng = np.random.default_rng(seed)
    world = rest_world_transforms(sk)
    pos = world[:, :3, 3]
    segs = [
        (p, c)
        for c, p in enumerate(sk.parents)
        if p >= 0 and np.linalg.norm(pos[c] - pos[p]) > 1e-6
    ]
    pick = rng.integers(0, len(segs), nv)
    a = pos[[segs[i][0] for i in pick]]
    b = pos[[segs[i][1] for i in pick]]
    t = rng.random((nv, 1))
    height = np.ptp(pos, axis=0).max()
    v = a + t * (b - a) + rng.normal(scale=0.03 * height, size=(nv, 3))
    d = np.linalg.norm(v[:, None, :] - pos[None, :, :], axis=-1)
    infl = np.argsort(d, axis=1)[:, :k]
    w = 1.0 / (np.take_along_axis(d, infl, 1) + 1e-3 * height) ** 2
    w /= w.sum(axis=1, keepdims=True)
    faces = np.stack([np.arange(nv - 2), np.arange(1, nv - 1), np.arange(2, nv)], 1)
    return Mesh(
        v.astype(np.float32),
        faces,
        infl,
        w.astype(np.float32),
        tuple(range(sk.num_bones)),
        np.linalg.inv(world).astype(np.float32),
        None,
        "synthetic",
    )


def bench_cmu(frames: int, quick: bool, nv: int = 50_000, chunk: int = 256) -> None:
    path = DATA / "bvh" / "cmu_01_01.bvh"
    try:
        from jaxik.io.bvh import load_bvh
    except ImportError:
        load_bvh = None
    if load_bvh is not None and path.exists():
        sk, motion = load_bvh(path)
        what = "cmu_01_01.bvh"
    else:
        from jaxik.character import default_skeleton, walk_cycle

        sk, motion = default_skeleton(), walk_cycle(120)
        what = "the built-in skeleton (cmu_01_01.bvh or load_bvh unavailable)"
    sk = Skeleton(
        sk.names,
        sk.parents,
        np.asarray(sk.offsets, np.float32),
        np.asarray(sk.rest_rotations, np.float32),
    )
    mesh = _synthetic_mesh(sk, nv)
    motion = _tile(motion, frames)
    pose = motion.pose.astype(jnp.float32)
    print(
        f"\n{what}: {nv} vertices, {len(mesh.bones)} bones, 4 influences, "
        f"{frames} frames in chunks of {chunk}"
    )
    n_chunks = -(-frames // chunk)
    fk_j = eqx.filter_jit(fk)
    for dense in (True, False):
        blend = eqx.filter_jit(lambda m, t, dense=dense: linear_blend(m, t, dense=dense))
        first = Pose(pose.root_position[:chunk], pose.rotations[:chunk])
        tr0 = fk_j(sk, first)
        compile_t, run_t = _timed(blend, mesh, tr0, repeat=1)
        t0 = time.perf_counter()
        done = 0
        # the slow sparse layout streams 8 chunks (2048 frames), which is enough for a rate
        for i in range(4 if quick else n_chunks if dense else min(n_chunks, 8)):
            p = Pose(
                pose.root_position[i * chunk : (i + 1) * chunk],
                pose.rotations[i * chunk : (i + 1) * chunk],
            )
            if p.batch_shape[0] != chunk:
                break
            jax.block_until_ready(blend(mesh, fk_j(sk, p)))
            done += chunk
        total = time.perf_counter() - t0
        label = "dense" if dense else "sparse/gather"
        _report(
            f"FK + LBS {label}, streamed ({done} frames)",
            f"{nv * done / total / 1e6:8.1f} M vertex-frames/s",
            f"  ({total:.1f} s, compile {compile_t:.2f} s)",
        )
        _report(
            f"LBS {label} alone, one chunk",
            f"{nv * chunk / run_t / 1e6:8.1f} M vertex-frames/s",
            f"  ({run_t * 1e3:.0f} ms per {chunk} frames)",
        )
        if dense:
            dense_rate = nv * chunk / run_t
        else:
            sparse_rate = nv * chunk / run_t
    sub = 32
    tr = fk_j(sk, Pose(pose.root_position[:sub], pose.rotations[:sub]))
    base, _ = _numpy_baselines(mesh, tr, sub)
    for label, rate in base.items():
        _report(f"{label} ({sub} frames)", f"{rate / 1e6:8.1f} M vertex-frames/s")
    _report(
        "ratio JAX dense / numpy gather+einsum", f"{dense_rate / base['numpy gather+einsum']:8.1f}x"
    )
    _report("ratio JAX dense / numpy dense BLAS", f"{dense_rate / base['numpy dense BLAS']:8.1f}x")
    _report(
        "ratio JAX sparse / numpy gather+einsum",
        f"{sparse_rate / base['numpy gather+einsum']:8.1f}x",
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--quick", action="store_true", help="fewer repeats and chunks")
    args = ap.parse_args()
    print(
        f"jax {jax.__version__}, backend {jax.default_backend()}, "
        f"{os.cpu_count()} CPU cores, float32"
    )
    bench_fox(args.frames, args.quick)
    bench_cmu(args.frames, args.quick)


if __name__ == "__main__":
    main()
