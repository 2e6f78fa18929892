"""Skinning throughput: JAX (blocked, dense and gather LBS, DQS) against numpy, in one run.

    .venv/bin/python -m benchmarks.bench_skinning [--frames 10000] [--quick]

Cases (float32, XLA:CPU):
1. Fox.glb (1728 vertices, 24 bones, 4 influences) over 10,000 frames (its Survey clip tiled);
   all frames at once, output 10,000 x 1728 x 3 floats = 207 MB.
2. A 50,000-vertex mesh (4 smooth influences per vertex from the nearest bones) on the CMU
   skeleton (cmu_01_01.bvh, 38 bones), 10,000 frames streamed in chunks of 256 (the whole
   output would be 6 GB); each chunk is computed, waited for and dropped, or written into the
   previous chunk's buffer (`out=`, donated).

For each: compile time (first call minus a second call), run time, vertices x frames per second
for LBS alone (world transforms given) and for FK + LBS (`jaxik.skinning.skin`), each into a
fresh output and into a donated buffer; and numpy baselines timed in the same run:
- "numpy textbook": gather the K matrices of every vertex, blend, apply (einsum), all frames
  of a subset at once (1,000 Fox frames, 32 CMU frames: its intermediates are 5-D);
- "numpy tiled": the same over tiles of frames x vertices (the fastest of 8-32 frames x
  1,024 / 4,096 / all vertices on a trial, picked in the run) over the same frames as JAX, into
  a fresh output and into a reused buffer: the fastest numpy form found (its intermediates
  stay in cache), 1.5-2.5x the textbook form;
- "numpy BLAS": the dense matrix product `(V, 4J) @ (4J, frames * 3)` with numpy's BLAS.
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


def _np_inputs(mesh: Mesh, tr: Transforms):
    ibm = np.asarray(mesh.inverse_bind, np.float64)
    m = _np_world(tr, mesh.bones, ibm)
    v = np.asarray(mesh.vertices, np.float32)
    return m, v, np.asarray(mesh.influences), np.asarray(mesh.weights, np.float32)


def _best_time(fn, repeat: int = 2) -> float:
    fn()
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def np_lbs_tiled(m, v, infl, w, frames: int, verts: int, out=None) -> np.ndarray:
    """The textbook numpy LBS over tiles of `frames` frames x `verts` vertices (so its 5-D
    intermediates stay in cache), into `out` (a fresh array if None)."""
    if out is None:
        out = np.empty((m.shape[0], len(v), 3), np.float32)
    for s in range(0, m.shape[0], frames):
        for a in range(0, len(v), verts):
            b = a + verts
            out[s : s + frames, a:b] = np_lbs_gather(m[s : s + frames], v[a:b], infl[a:b], w[a:b])
    return out


def _numpy_baselines(mesh: Mesh, tr: Transforms, one_shot: int, quick: bool):
    """numpy rates (vertex-frames/s): textbook and BLAS on the first `one_shot` frames, tiled
    on all of `tr`'s frames (into a fresh output, and into a reused buffer)."""
    m, v, infl, w = _np_inputs(mesh, tr)
    frames = m.shape[0]
    nv = mesh.num_vertices
    out = {}
    sub = m[:one_shot]
    out["numpy textbook"] = nv * one_shot / _best_time(lambda: np_lbs_gather(sub, v, infl, w))
    x = _dense_x(mesh)
    out["numpy BLAS"] = nv * one_shot / _best_time(lambda: np_lbs_dense(sub, x))
    # the tile that runs fastest on a trial of the frames
    trial = m[: min(frames, 64 if nv > 10_000 else 512)]
    tiles = [(f, c) for f in (8, 16, 32) for c in sorted({1024, 4096, nv}) if c <= nv]
    tile = min(tiles, key=lambda t: _best_time(lambda: np_lbs_tiled(trial, v, infl, w, *t), 1))
    rep = 1 if quick else 2
    name = f"numpy tiled ({tile[0]} frames x {tile[1]} vertices)"
    t = _best_time(lambda: np_lbs_tiled(m, v, infl, w, *tile), rep)
    out[f"{name}, fresh output"] = nv * frames / t
    buf = np.empty((frames, nv, 3), np.float32)
    t = _best_time(lambda: np_lbs_tiled(m, v, infl, w, *tile, out=buf), rep)
    out[f"{name}, into a buffer"] = nv * frames / t
    return out


def _time_blend(rates: dict, key: str, label: str, fn, args, nvf: int, repeat: int, per=""):
    """Time `fn(*args)` (`nvf` vertex-frames), store its rate as `rates[key]` and report it."""
    c, r = _timed(fn, *args, repeat=repeat)
    rates[key] = nvf / r
    _report(
        label,
        f"{nvf / r / 1e6:8.1f} M vertex-frames/s",
        f"  ({'run ' if not per else ''}{r * 1e3:.0f} ms{per}, compile {c:.2f} s)",
    )


def _donated_rate(fn, shape, nvf: float, repeat: int) -> float:
    """Rate of `fn(out) -> result` with `out` donated: each call writes into the last result."""
    buf = [jnp.zeros(shape, jnp.float32)]

    def call():
        buf[0] = fn(buf[0])
        return buf[0]

    _, run_t = _timed(call, repeat=repeat)
    return nvf / run_t


def _ratios(rates: dict, base: dict) -> None:
    fresh = next(v for k, v in base.items() if k.endswith("fresh output"))
    reused = next(v for k, v in base.items() if k.endswith("into a buffer"))
    blocks = rates["LBS blocks"]
    _report("ratio JAX blocks / numpy textbook", f"{blocks / base['numpy textbook']:8.1f}x")
    _report("ratio JAX blocks / numpy tiled (fresh outputs)", f"{blocks / fresh:8.1f}x")
    into = rates["LBS blocks, into a donated buffer"] / reused
    _report("ratio JAX blocks / numpy tiled (into buffers)", f"{into:8.1f}x")
    _report("ratio JAX blocks / numpy BLAS", f"{blocks / base['numpy BLAS']:8.1f}x")
    dense = rates["LBS dense"] / base["numpy textbook"]
    _report("ratio JAX dense / numpy textbook", f"{dense:8.1f}x")


def _print_numpy(base: dict, one_shot: int, frames: int) -> None:
    for label, r in base.items():
        n = one_shot if label in ("numpy textbook", "numpy BLAS") else frames
        _report(f"{label} ({n} frames)", f"{r / 1e6:8.1f} M vertex-frames/s")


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
    motion = Motion(_tile(char.animation("Survey"), frames).pose.astype(jnp.float32), 24.0)
    nv = mesh.num_vertices
    plan = mesh.blocks
    print(
        f"\nFox.glb: {nv} vertices, {len(mesh.bones)} bones, "
        f"{mesh.num_influences} influences, {frames} frames; block plan: "
        f"{plan.num_parts} part(s) x {plan.num_blocks} blocks of {plan.size} vertices, "
        f"<= {plan.cap} bones each"
    )
    tr = eqx.filter_jit(fk)(sk, motion.pose)
    jax.block_until_ready(tr)
    rep = 2 if quick else 3
    rates = {}
    for label, fn in (
        ("LBS blocks", eqx.filter_jit(lambda m, t: linear_blend(m, t, layout="blocks"))),
        ("LBS dense", eqx.filter_jit(lambda m, t: linear_blend(m, t, layout="dense"))),
        ("LBS gather", eqx.filter_jit(lambda m, t: linear_blend(m, t, layout="gather"))),
        ("DQS", eqx.filter_jit(dual_quaternion)),
    ):
        _time_blend(rates, label, f"{label} (transforms given)", fn, (mesh, tr), nv * frames, rep)
    into = jax.jit(lambda m, t, o: linear_blend(m, t, out=o), donate_argnums=2)
    rate = _donated_rate(lambda o: into(mesh, tr, o), (frames, nv, 3), nv * frames, rep)
    rates["LBS blocks, into a donated buffer"] = rate
    _report("LBS blocks, into a donated buffer", f"{rate / 1e6:8.1f} M vertex-frames/s")
    c, r = _timed(lambda: skin(sk, mesh, motion), repeat=rep)
    _report(
        "FK + LBS blocks, skin(motion)",
        f"{nv * frames / r / 1e6:8.1f} M vertex-frames/s",
        f"  (run {r * 1e3:.0f} ms, compile {c:.2f} s)",
    )
    rate = _donated_rate(lambda o: skin(sk, mesh, motion, out=o), (frames, nv, 3), nv * frames, rep)
    _report("FK + LBS blocks, skin(motion, out=donated)", f"{rate / 1e6:8.1f} M vertex-frames/s")
    one_shot = min(frames, 1000)
    base = _numpy_baselines(mesh, tr, one_shot, quick)
    _print_numpy(base, one_shot, frames)
    _ratios(rates, base)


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
        from jaxik.examples import default_skeleton, walk_cycle

        sk, motion = default_skeleton(), walk_cycle(120)
        what = "the built-in skeleton (cmu_01_01.bvh or load_bvh unavailable)"
    sk = Skeleton(
        sk.names,
        sk.parents,
        np.asarray(sk.offsets, np.float32),
        np.asarray(sk.rest_rotations, np.float32),
    )
    mesh = _synthetic_mesh(sk, nv)
    plan = mesh.blocks
    pose = _tile(motion, frames).pose.astype(jnp.float32)
    print(
        f"\n{what}: {nv} vertices, {len(mesh.bones)} bones, 4 influences, "
        f"{frames} frames in chunks of {chunk}; block plan: {plan.num_parts} parts x "
        f"{plan.num_blocks} blocks of {plan.size} vertices, <= {plan.cap} bones each"
    )
    n_chunks = min(4, frames // chunk) if quick else frames // chunk
    tr0 = eqx.filter_jit(fk)(sk, Pose(pose.root_position[:chunk], pose.rotations[:chunk]))
    rep = 2 if quick else 3
    rates = {}
    for layout in ("blocks", "dense", "gather"):
        blend = eqx.filter_jit(lambda m, t, layout=layout: linear_blend(m, t, layout=layout))
        _time_blend(
            rates,
            f"LBS {layout}",
            f"LBS {layout} alone, one chunk",
            blend,
            (mesh, tr0),
            nv * chunk,
            1 if layout == "gather" else rep,
            per=f" per {chunk} frames",
        )
    into = jax.jit(lambda m, t, o: linear_blend(m, t, out=o), donate_argnums=2)
    rate = _donated_rate(lambda o: into(mesh, tr0, o), (chunk, nv, 3), nv * chunk, rep)
    rates["LBS blocks, into a donated buffer"] = rate
    _report("LBS blocks, one chunk into a donated buffer", f"{rate / 1e6:8.1f} M vertex-frames/s")
    chunks = [
        Pose(
            pose.root_position[i * chunk : (i + 1) * chunk],
            pose.rotations[i * chunk : (i + 1) * chunk],
        )
        for i in range(n_chunks)
    ]
    for reuse in (False, True):
        out = skin(sk, mesh, chunks[0])
        out = jax.block_until_ready(skin(sk, mesh, chunks[0], out=out) if reuse else out)
        t0 = time.perf_counter()
        for p in chunks:
            out = skin(sk, mesh, p, out=out) if reuse else skin(sk, mesh, p)
            jax.block_until_ready(out)
        total = time.perf_counter() - t0
        how = "each into the last one's buffer" if reuse else "fresh outputs"
        _report(
            f"FK + LBS blocks streamed, {how} ({n_chunks * chunk} frames)",
            f"{nv * n_chunks * chunk / total / 1e6:8.1f} M vertex-frames/s",
            f"  ({total:.1f} s)",
        )
    base = _numpy_baselines(mesh, tr0, 32, quick)
    _print_numpy(base, 32, chunk)
    _ratios(rates, base)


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
