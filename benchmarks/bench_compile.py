"""Start-up: every entry point in a fresh process, with a cold and a warm compilation cache.

Run: `python -m benchmarks.bench_compile [--only edit,demo] [--frames 1000]`.

Each entry point runs in its own subprocess three times: with the cache off
(`JAXIK_COMPILATION_CACHE=off`, the baseline: what every process paid before jaxik kept
programs), then with an empty cache folder (cold: compiles and writes) and again with the
same folder (warm). Each run reports its wall time from just before the entry point's first
call (imports and file reading excluded; they are the same in all three), the user-CPU
seconds over the same span (on a shared machine the steadier figure), the XLA compilations it
did (`jaxik.batch.compilations`: programs loaded from the cache do not count) and the programs
JAX traced (a program loaded from JAX's cache is traced and lowered first; the edit's own
programs, which jaxik keeps as executables, are not).

Entry points: `fk` (jitted FK of the clip), `lm` (one `jaxik.solve` with Levenberg-Marquardt:
a hand reach with the root held), `wholebody` (the same with `WholeBody`), `edit`
(`jaxik.edit`: a reach of the right hand mid-clip with the feet on their contacts), `skin`
(`jaxik.skin` of the capsule body over the clip), `demo` (`jaxik demo --no-gif` on the
built-in walk, end to end) and `apply` (the studio's first Apply of a reach, through its
document model `jaxik.studio.Document`). The clip is the first `--frames` frames of the CMU
walk in ../shared/data (the built-in walk where that is absent). Writes
benchmarks/out/compile.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CMU = ROOT.parent / "shared" / "data" / "bvh" / "cmu_01_01.bvh"

_SETUP = """
import json, resource, sys, time, tempfile
import numpy as np
import jax
import jaxik
from jaxik.batch import compilations
frames = {frames}
if {cmu!r}:
    skeleton, motion = jaxik.load_bvh({cmu!r})
    motion = motion[:frames]
else:
    walker = jaxik.default_character()
    skeleton, motion = walker.skeleton, walker.motion
n = motion.num_frames
# before the clock, nothing that compiles an entry point's program (`estimate_up` would
# compile the clip's FK): the frame's world positions by the serial FK, the rest's height
world = np.asarray(jaxik.fk_serial(skeleton, motion.frame(n // 2)).positions)
hand = skeleton.index("RightHand")
lift = 0.1 * skeleton.height() * np.eye(3)[skeleton.up_axis()]
traced = []
jax.monitoring.register_scalar_listener(
    lambda event, value, **kw: traced.append(kw.get("fun_name"))
    if event == "/jax/core/compile/jaxpr_trace_duration" else None
)
c0 = compilations()
u0 = resource.getrusage(resource.RUSAGE_SELF).ru_utime
t0 = time.perf_counter()
"""


_ENTRY = {
    "fk": "jax.block_until_ready(jax.jit(jaxik.fk)(skeleton, motion.pose).positions)",
    "lm": """
root = jaxik.moving_root(skeleton, motion).bone
problem = jaxik.Problem(skeleton, [
    jaxik.PositionTarget(hand, np.asarray(world[hand]) + lift),
    jaxik.PositionTarget(root, np.asarray(world[root]), weight=10.0),
])
jax.block_until_ready(
    jaxik.solve(problem, motion.frame(n // 2), jaxik.solvers.LevenbergMarquardt()).pose)
""",
    "wholebody": """
root = jaxik.moving_root(skeleton, motion).bone
problem = jaxik.Problem(skeleton, [
    jaxik.PositionTarget(hand, np.asarray(world[hand]) + lift),
    jaxik.PositionTarget(root, np.asarray(world[root]), weight=10.0),
])
jax.block_until_ready(jaxik.solve(problem, motion.frame(n // 2), jaxik.solvers.WholeBody()).pose)
""",
    "edit": """
pins = jaxik.detect_contacts(skeleton, motion)
reach = jaxik.Reach("RightHand", n // 2, np.asarray(world[hand]) + lift)
r = jaxik.edit(skeleton, motion, [reach, *pins])
assert r.report.converged, r.report.summary()
""",
    "skin": """
body = jaxik.capsules(skeleton)
jax.block_until_ready(jaxik.skin(skeleton, body, motion))
""",
    "demo": """
import contextlib, io
out = tempfile.mkdtemp()
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    assert jaxik.cli.main(["demo", "--out", out, "--no-gif"]) == 0
""",
    "apply": """
from jaxik.studio import Document
doc = Document(jaxik.Character(skeleton, (), {"clip": motion}), "clip")
doc.set_frame(n // 2)
doc.set_target(tuple(doc.display().positions[hand] + lift), "RightHand")
doc.apply()
""",
}

_REPORT = """
seconds = time.perf_counter() - t0
user = resource.getrusage(resource.RUSAGE_SELF).ru_utime - u0
print(json.dumps(
    {"seconds": seconds, "user": user, "compiled": compilations() - c0, "traced": len(traced)}
))
"""


def _run(name: str, frames: int, cache: Path | None) -> dict:
    code = textwrap.dedent(_SETUP).format(frames=frames, cmu=str(CMU) if CMU.exists() else "")
    code += textwrap.dedent(_ENTRY[name]) + textwrap.dedent(_REPORT)
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")
    }
    if cache is None:
        env["JAXIK_COMPILATION_CACHE"] = "off"
    else:
        env.pop("JAXIK_COMPILATION_CACHE", None)
        env["XDG_CACHE_HOME"] = str(cache)
    run = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=1800
    )
    if run.returncode != 0:
        raise RuntimeError(f"{name}: {run.stderr[-2000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=",".join(_ENTRY), help="comma-separated entry points")
    ap.add_argument("--frames", type=int, default=1000)
    args = ap.parse_args()
    import jax

    names = [s for s in args.only.split(",") if s]
    unknown = sorted(set(names) - set(_ENTRY))
    if unknown:
        ap.error(f"unknown entry points {unknown}; choose from {list(_ENTRY)}")
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True)
    print(
        f"jax {jax.__version__}, {os.cpu_count()} CPUs, {platform.machine()}, commit {commit}"
        + (" with uncommitted changes" if dirty.stdout.strip() else "")
    )
    print(f"load {os.getloadavg()[0]:.2f}; each cell: wall s, user-CPU s, compilations, traces")
    print(f"{'entry point':<12} {'cache off (baseline)':>30} {'cold cache':>30} {'warm cache':>30}")
    results = {}
    for name in names:
        with tempfile.TemporaryDirectory(prefix="jaxik-bench-cache-") as home:
            row = {
                "off": _run(name, args.frames, None),
                "cold": _run(name, args.frames, Path(home)),
                "warm": _run(name, args.frames, Path(home)),
            }
        results[name] = row
        cells = [
            f"{r['seconds']:6.2f} s {r['user']:6.2f} u {r['compiled']:3d} c {r['traced']:3d} t"
            for r in row.values()
        ]
        print(f"{name:<12} {cells[0]:>30} {cells[1]:>30} {cells[2]:>30}", flush=True)
    out = ROOT / "benchmarks" / "out"
    out.mkdir(exist_ok=True)
    (out / "compile.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
