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


# In the page. viser's client opens its websocket in a web worker, so a hook on the page's
# `WebSocket` sees nothing: the worker's messages to the page are timed instead (a pose
# reaches the page), and the pose drawn is read from the canvas's pixels. The WebGL context
# keeps its drawing buffer (`preserveDrawingBuffer`), so a probe reads a block of pixels at
# every animation frame and times the first frame, after a message came, whose block differs
# from the one marked before the pointer moved.
HOOK = """
window.__arrivals = [];
const NativeWorker = window.Worker;
window.Worker = function (...args) {
  const w = new NativeWorker(...args);
  w.addEventListener("message", () => window.__arrivals.push(performance.now()));
  return w;
};
window.Worker.prototype = NativeWorker.prototype;
const getContext = HTMLCanvasElement.prototype.getContext;
HTMLCanvasElement.prototype.getContext = function (type, attrs) {
  const gl = type === "webgl2" || type === "webgl";
  const ctx = getContext.call(this, type, gl ? { ...attrs, preserveDrawingBuffer: true } : attrs);
  if (gl && ctx) window.__gl = ctx;
  return ctx;
};
window.__read = (box) => {
  const gl = window.__gl, c = gl.canvas, r = c.getBoundingClientRect();
  const s = gl.drawingBufferWidth / r.width;
  const x = Math.round((box[0] - r.left) * s), w = Math.round(box[2] * s);
  const h = Math.round(box[3] * s);
  const y = gl.drawingBufferHeight - Math.round((box[1] - r.top) * s) - h;
  const px = new Uint8Array(w * h * 4);
  gl.readPixels(x, y, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
  return px;
};
window.__mark = (box) => { window.__ref = window.__read(box); return performance.now(); };
window.__changedAfter = (t, box) => new Promise((done) => {
  const step = () => {
    const now = performance.now(), px = window.__read(box), ref = window.__ref;
    let d = 0;
    for (let i = 0; i < px.length; i++) if (i % 4 !== 3) d += Math.abs(px[i] - ref[i]);
    const arrived = window.__arrivals.find((a) => a > t);
    // a change before any message came is the page's own (a hover), not a pose drawn
    if (d > 3 * 40 && arrived !== undefined) { done([now - t, arrived - t]); return; }
    if (now - t > 5000) { done([-1, arrived === undefined ? -1 : arrived - t]); return; }
    requestAnimationFrame(step);
  };
  requestAnimationFrame(step);
});
"""


def _screen(cam, point, box) -> tuple[float, float]:
    """Where a world point shows on the canvas `box` (x, y, width, height) for a viser
    camera (its position, look-at, up direction and vertical field of view)."""
    eye, at = np.asarray(cam.position, np.float64), np.asarray(cam.look_at, np.float64)
    fwd = (at - eye) / np.linalg.norm(at - eye)
    right = np.cross(fwd, np.asarray(cam.up_direction, np.float64))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    d = np.asarray(point, np.float64) - eye
    z = d @ fwd
    f = 1.0 / np.tan(cam.fov / 2)
    aspect = box["width"] / box["height"]
    x, y = f * (d @ right) / z / aspect, f * (d @ up) / z
    return box["x"] + (x + 1) / 2 * box["width"], box["y"] + (1 - y) / 2 * box["height"]


def browser(
    size: tuple[int, int], locks: tuple[str, ...], steps: int, mesh: bool, shots: Path | None = None
) -> dict:
    """Pointer move -> pose drawn in headless Chromium (software WebGL), dragging the gizmo's
    sideways arrow on the CMU skeleton: to the first frame whose pixels on the upper arm
    changed, to the first message from the socket's worker, and the server's share of each
    update (received -> sent). `shots`: a screenshot after the drag."""
    import shutil

    from playwright.sync_api import sync_playwright

    from jaxik.studio import serve

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    view = serve(CMU, port=_free_port(), out=tempfile.mkdtemp(), warm_up=False, block=False)
    doc = view.doc
    doc.set_frame(300)
    for bone in locks:
        doc.set_lock(bone)
    view.scene.show_mesh = mesh
    doc.select("RightHand")
    hand = doc.display().positions[doc.skeleton.index("RightHand")].astype(np.float64)
    for k in range(3):  # compile the live solve of this structure before the browser comes
        view.drag(tuple(hand + 0.01 * k), end=k == 2)
    while doc.targets:
        doc.undo()
    out: dict = {"size": f"{size[0]}x{size[1]}", "locks": list(locks), "mesh": mesh}
    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=chromium,
            args=["--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--no-sandbox"],
        )
        page = b.new_page(viewport={"width": size[0], "height": size[1]})
        page.add_init_script(HOOK)
        page.goto(f"http://127.0.0.1:{view.server.get_port()}")
        page.wait_for_selector("canvas", timeout=60000)
        time.sleep(3.0)
        client = next(iter(view.server.get_clients().values()))
        view.scene.frame_bone(doc.skeleton.index("RightHand"))
        time.sleep(2.0)
        box = page.locator("canvas").first.bounding_box()
        h = view.scene.height
        up = np.zeros(3)
        up[doc.up.axis] = 1.0
        # the gizmo's sideways arrow: the hand moves out, the upper arm with it, and the
        # probe's block on the upper arm is clear of the arrow (at the hand's height)
        sk = doc.skeleton
        at = np.asarray(_screen(client.camera, hand, box))

        def shown(a):  # how far a tenth of the height along world axis `a` moves on screen
            return np.linalg.norm(_screen(client.camera, hand + np.eye(3)[a] * 0.1 * h, box) - at)

        # the sideways arrow (drawn on its axis' positive side) that points away from the
        # body on screen: with the mesh drawn, a grip on an arrow across the chest lands on
        # the mesh, whose click selects a bone instead of dragging
        pos = doc.display().positions
        out_of_body = at - np.asarray(_screen(client.camera, pos[sk.index("Spine")], box))

        def away(a):
            d = np.asarray(_screen(client.camera, hand + np.eye(3)[a] * 0.1 * h, box)) - at
            return float(np.dot(d, out_of_body)) / max(np.linalg.norm(out_of_body), 1e-9)

        sideways = [a for a in range(3) if a != doc.up.axis]
        side = max(sideways, key=away if max(map(away, sideways)) > 5 else shown)
        axis = np.eye(3)[side]
        grip = hand + axis * 0.25 * h * 0.8  # on the gizmo's arrow
        x, y = _screen(client.camera, grip, box)
        far = _screen(client.camera, grip + axis * 0.15 * h, box)
        arm = 0.5 * (pos[sk.index("RightArm")] + pos[sk.index("RightForeArm")])
        ax, ay = _screen(client.camera, arm, box)
        probe = [float(ax) - 20, float(ay) - 20, 40.0, 40.0]  # page pixels: the upper arm
        page.mouse.move(x, y)
        page.mouse.down()
        view.drag_seconds.clear()
        drawn, arrived = [], []
        for k in range(steps):
            s = (k + 1) / steps
            tx, ty = x + s * (far[0] - x), y + s * (far[1] - y)
            t = page.evaluate("(b) => window.__mark(b)", probe)
            page.mouse.move(tx, ty)
            ms, got = page.evaluate("([t, b]) => window.__changedAfter(t, b)", [t, probe])
            if ms >= 0:  # -1: the block did not change within 5 s
                drawn.append(ms / 1e3)
            if got >= 0:
                arrived.append(got / 1e3)
        page.mouse.up()
        time.sleep(1.0)
        if shots is not None:
            page.screenshot(path=str(shots))
        b.close()
    server = list(view.drag_seconds)
    out["updates_solved"] = len(server)
    out["pointer_to_pixels_changed"] = _pct(drawn) if drawn else None
    out["pointer_to_pose_in_page"] = _pct(arrived) if arrived else None
    out["moves_drawn"] = f"{len(drawn)} of {steps}"
    out["server_share"] = _pct(server) if server else None
    out["targets"] = len(doc.targets)
    view.server.stop()
    return out


WALK = ROOT.parent / "shared" / "data" / "bvh" / "cmu_cgspeed_walk_crlf.bvh"


def screenshots(folder: Path) -> list[Path]:
    """docs/studio.md's series on the CMU walk: a drag of the right hand with the left foot
    locked, the same frame after Apply (the original as a ghost), and a key with the
    timeline's markers."""
    import shutil

    from playwright.sync_api import sync_playwright

    from jaxik.studio import serve

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    view = serve(WALK, port=_free_port(), out=tempfile.mkdtemp(), warm_up=False, block=False)
    doc = view.doc
    sk = doc.skeleton
    # a frame where the left foot is planted, half a second (the ease) from the clip's ends
    pin = next(
        p
        for p in doc.contacts()
        if p.bone == "LeftFoot" and p.frames[0] > doc.fps / 2 and p.frames[1] - p.frames[0] >= 20
    )
    frame = (pin.frames[0] + pin.frames[1]) // 2
    paths = []
    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=chromium,
            args=["--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--no-sandbox"],
        )
        page = b.new_page(viewport={"width": 1400, "height": 900})
        page.goto(f"http://127.0.0.1:{view.server.get_port()}")
        page.wait_for_selector("canvas", timeout=60000)
        time.sleep(3.0)

        def shot(name: str) -> None:
            for button in page.locator("[class*=Notification] button").all():
                button.click()
            time.sleep(2.5)
            path = folder / name
            page.screenshot(path=str(path))
            paths.append(path)

        doc.set_frame(frame)
        doc.set_lock("LeftFoot")
        doc.select("RightHand")
        hand = doc.display().positions[sk.index("RightHand")].astype(np.float64)
        up = np.eye(3)[doc.up.axis] * doc.up.height
        doc.set_target(tuple(hand + 0.2 * up), drag=True)
        doc.end_drag()
        shot("studio-1-drag.png")
        doc.apply()
        view.ghost.value = True  # the original beside the result
        shot("studio-2-applied.png")
        view.ghost.value = False
        doc.set_frame(frame + 60)
        doc.select("Spine")
        q = np.asarray(doc.pose_at().rotations[sk.index("Spine")], np.float64)
        turn = np.array([np.cos(np.deg2rad(10)), np.sin(np.deg2rad(10)), 0.0, 0.0])
        w1, v1, w2, v2 = q[0], q[1:], turn[0], turn[1:]
        doc.rotate(np.r_[w1 * w2 - v1 @ v2, w1 * v2 + w2 * v1 + np.cross(v1, v2)])
        doc.key()
        shot("studio-3-markers.png")
        b.close()
    view.server.stop()
    return paths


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
        # the baseline: the edit of the same reach with the contacts, as `jaxik.edit` alone
        target = doc.targets[0]
        cons = [target.reach(doc.num_frames, doc.fps), *doc.contacts()]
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


def first_apply(structure_warm: bool) -> dict:
    """The first Apply of a new structure (the chest's rotation locked, the right hand
    reached) on the built-in walker, after the start-up warm-up: the view's Apply with the
    background compile of the structure (`structure_warm`) or without it; then a later
    Apply of the same structure (another target). Timed from the click, compile included."""
    # internal: the count of programs compiled in this process
    from jaxik._cache import compilations
    from jaxik.studio import serve

    view = serve(port=_free_port(), out=tempfile.mkdtemp(), block=False, log=lambda s: None)
    view.warmer.wait()  # the start-up warm-up: the walker's hand reach compiled
    view.warmer.enabled = structure_warm
    doc = view.doc
    sk = doc.skeleton
    t = time.perf_counter()
    doc.set_lock("Spine2", kind="rotation")
    doc.set_frame(80)
    doc.select("RightHand")
    hand = doc.display().positions[sk.index("RightHand")].astype(np.float64)
    up = np.eye(3)[doc.up.axis] * doc.up.height
    doc.set_target(tuple(hand + 0.15 * up))
    live = time.perf_counter() - t
    posing = 20.0  # what an animator spends looking at the pose before Apply
    time.sleep(posing)
    c, t = compilations(), time.perf_counter()
    view.apply_clip()
    first, first_compiles = time.perf_counter() - t, compilations() - c
    message = doc.message
    doc.set_frame(60)
    hand = doc.display().positions[sk.index("RightHand")].astype(np.float64)
    doc.set_target(tuple(hand + 0.1 * up))
    c, t = compilations(), time.perf_counter()
    view.apply_clip()
    later, later_compiles = time.perf_counter() - t, compilations() - c
    view.server.stop()
    return {
        "structure_warm": structure_warm,
        "set_up_s (live IK of the new structure compiles)": live,
        "posing_s": posing,
        "first_apply_s": first,
        "first_apply_compiles": first_compiles,
        "later_apply_s": later,
        "later_apply_compiles": later_compiles,
        "message": message,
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
    ap.add_argument("--skip-browser", action="store_true")
    ap.add_argument("--skip-drag", action="store_true")
    ap.add_argument("--screenshots", type=Path, help="write docs/studio.md's pictures here")
    ap.add_argument("--skip-apply", action="store_true")
    ap.add_argument("--steps", type=int, default=40, help="pointer moves per browser drag")
    ap.add_argument("--probe-shot", type=Path, help="a screenshot after the first browser drag")
    ap.add_argument(
        "--first-apply",
        choices=("warm", "cold"),
        help="only the first Apply of a new structure, with or without its background compile",
    )
    args = ap.parse_args()
    if args.first_apply:
        print(json.dumps(first_apply(args.first_apply == "warm"), indent=1))
        return
    if not CMU.exists():
        raise SystemExit(f"needs {CMU} (the shared data folder)")
    if args.screenshots is not None:
        for path in screenshots(args.screenshots):
            print(path)
        return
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
    if not args.skip_drag:
        out["drag"] = drag(args.drags)
        print(json.dumps(out["drag"], indent=1), flush=True)
    if not args.skip_browser:
        out["browser"] = [
            browser((1400, 900), ("LeftFoot", "Head"), args.steps, True, args.probe_shot),
            browser((900, 600), ("LeftFoot", "Head"), args.steps, False),
            browser((1400, 900), (), args.steps, True),
        ]
        print(json.dumps(out["browser"], indent=1), flush=True)
    if not args.skip_apply:
        out["apply"] = apply(args.frames)
    print(json.dumps(out, indent=1))
    (ROOT / "benchmarks" / "out").mkdir(exist_ok=True)
    (ROOT / "benchmarks" / "out" / "studio.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
