"""`jaxik studio` server-side speed: a gizmo drag, an apply, and start-up, with baselines.

Run: `python -m benchmarks.bench_studio [--drags 200] [--frames 1000]`.

- **Drag** (the issue's p95 < 50 ms): the CMU skeleton with its capsule mesh in a real viser
  server; after warm-up, 200 gizmo updates of the right hand, each timed from the update to
  the new pose queued for the browser (live whole-body IK + FK + skinning + scene and panel
  updates). The baselines, timed in the same run: the IK solve alone, and the drawing alone.
- **Apply** (< 1.5 s on a 1,000-frame clip): `Document.apply` of one reach with the feet kept
  on their contacts, after a first apply of the same structure has compiled the edit; the
  baseline is `jaxik.edit` called directly on the same constraints.
- **Start-up** (cold < 10 s to a usable window, warm cache < 5 s): `jaxik studio` in a
  subprocess with an empty, then the same, JAX compilation cache; "usable" is the page
  served and the document loaded (the state file written), "ready" is the background
  compile done. Baseline: `python -c "import jaxik"` in the same run.
Writes benchmarks/out/studio.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import jax
import numpy as np

import jaxik
from jaxik.studio import Document, read_character

ROOT = Path(__file__).resolve().parents[1]
CMU = ROOT.parent / "shared" / "data" / "bvh" / "cmu_01_01.bvh"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(ts) -> dict:
    ms = np.asarray(ts) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p95_ms": float(np.percentile(ms, 95))}


def drag(drags: int) -> dict:
    import viser

    from jaxik.studio import serve

    view = serve(CMU, port=_free_port(), out=tempfile.mkdtemp(), warm_up=False, block=False)
    doc = view.doc
    doc.set_frame(300)
    doc.select("RightHand")
    sk = doc.skeleton
    hand = doc.display().positions[sk.index("RightHand")].astype(np.float64)
    path = [
        hand + 0.15 * doc.up.height * np.array([np.sin(a), 0.5 * np.cos(a), 0.3])
        for a in np.linspace(0, 2 * np.pi, drags)
    ]
    for p in path[:5]:  # warm-up: compiles the live IK and the drawing
        view.drag(tuple(p))
    ts = []
    for p in path:
        t = time.perf_counter()
        view.drag(tuple(p))
        ts.append(time.perf_counter() - t)
    view.drag(tuple(path[-1]), end=True)
    reached = doc.display().positions[sk.index("RightHand")]
    err = float(np.linalg.norm(reached - path[-1]))

    # baselines in the same run, on a document with no view: the solve alone (a new
    # target each time, so nothing is cached), and the drawing of the solved frame
    bare = Document(doc.character, "cmu")
    bare.set_frame(doc.frame)
    bare.select("RightHand")
    solve_ts, draw_ts = [], []
    for p in path[:50]:
        bare.set_target(tuple(p + 1e-4), drag=True)
        t = time.perf_counter()
        bare.solve_frame()
        solve_ts.append(time.perf_counter() - t)
        t = time.perf_counter()
        bare.display()
        draw_ts.append(time.perf_counter() - t)
    view.server.stop()
    assert isinstance(view.server, viser.ViserServer)
    return {
        "drag": _pct(ts),
        "ik_solve_alone": _pct(solve_ts),
        "draw_alone": _pct(draw_ts),
        "final_hand_error": err,
        "undo_steps_for_the_drag": len(doc.history.undo_steps),
        "mesh_vertices": int(sum(len(m.vertices) for m in doc.meshes)),
        "bones": sk.num_bones,
    }


def apply(frames: int) -> dict:
    ch = read_character(CMU)
    motion = ch.motion[:frames]
    doc = Document(jaxik.Character(ch.skeleton, (), {"clip": motion}), "cmu")
    sk = doc.skeleton
    mid = frames // 2
    doc.set_frame(mid)
    doc.select("RightHand")
    hand = doc.display().positions[sk.index("RightHand")].astype(np.float64)
    up = np.zeros(3)
    up[doc.up.axis] = 0.12 * doc.up.height

    t = time.perf_counter()
    doc.set_target(tuple(hand + up))
    doc.apply()
    first = time.perf_counter() - t
    holds = doc.message
    runs, direct = [], []
    for k in range(3):
        doc.undo()
        doc.set_target(tuple(hand + up * (0.8 + 0.1 * k)))
        t = time.perf_counter()
        doc.apply()
        runs.append(time.perf_counter() - t)
        doc.undo()
        cons = doc.constraints()
        t = time.perf_counter()
        result = jaxik.edit(sk, doc.motion, cons, up_axis=doc.up)
        jax.block_until_ready(result.motion.pose.rotations)
        direct.append(time.perf_counter() - t)
        doc.redo()
    return {
        "frames": frames,
        "first_apply_s (compiles)": first,
        "apply_s": float(np.median(runs)),
        "edit_direct_s": float(np.median(direct)),
        "ratio": float(np.median(runs) / np.median(direct)),
        "message": holds,
    }


def start(cache: Path, fresh: bool) -> dict:
    """Seconds from launch to the page served and the document loaded, and to ready."""
    port = _free_port()
    tmp = Path(tempfile.mkdtemp())
    state = tmp / "state.json"
    env = {**os.environ, "XDG_CACHE_HOME": str(cache)}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    exe = Path(sys.executable).with_name("jaxik")
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [
            str(exe),
            "studio",
            str(CMU),
            "--port",
            str(port),
            "--state",
            str(state),
            "--out",
            str(tmp / "out"),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    usable = ready = None
    try:
        while time.perf_counter() - t0 < 180:
            if usable is None and state.exists():
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=2) as r:
                        if r.status == 200:
                            usable = time.perf_counter() - t0
                except OSError:
                    pass
            if usable is not None:
                try:
                    if json.loads(state.read_text()).get("note", "").startswith("ready"):
                        ready = time.perf_counter() - t0
                        break
                except (OSError, ValueError):
                    pass
            time.sleep(0.05)
    finally:
        proc.terminate()
        proc.wait(10)
    return {"cache": "empty" if fresh else "warm", "usable_s": usable, "ready_s": ready}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drags", type=int, default=200)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--skip-start", action="store_true")
    args = ap.parse_args()
    if not CMU.exists():
        raise SystemExit(f"needs {CMU} (the shared data folder)")
    out = {
        "machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.python_version()}",
        "jax": jax.__version__,
        "commit": subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
        ).stdout.strip(),
    }
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import jaxik"], check=True)
    out["import_jaxik_s"] = time.perf_counter() - t
    if not args.skip_start:
        cache = Path(tempfile.mkdtemp())
        out["start_cold"] = start(cache, True)
        out["start_warm"] = start(cache, False)
    out["drag"] = drag(args.drags)
    out["apply"] = apply(args.frames)
    print(json.dumps(out, indent=1))
    (ROOT / "benchmarks" / "out").mkdir(exist_ok=True)
    (ROOT / "benchmarks" / "out" / "studio.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
