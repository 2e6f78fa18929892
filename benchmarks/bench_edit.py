"""Motion-editing benchmark: CMU, both feet pinned on their contacts, one mid-clip reach.

Two clips of `cmu_01_01.bvh`: its first 1,000 frames and its first 150. Run:
`python -m benchmarks.bench_edit`. The first `edit` call includes JIT compilation; the
median of three identical later calls is the time after compile. The baseline timed in the
same run is one batched IK solve of the same frames and targets (`solve_clip`, what a single
level costs at least), so the figures show what the multilevel fit adds. Prints levels,
errors, unchanged frames and timings; writes `benchmarks/out/edit.json`.
"""

from __future__ import annotations

import json
import platform
import subprocess
import time
from pathlib import Path

import jax
import numpy as np

import jaxik
from jaxik import solvers as ik
from jaxik.demo import reach_target
from jaxik.editing import Reach, detect_contacts, edit
from jaxik.io import load_bvh

ROOT = Path(__file__).resolve().parents[1]
CMU = ROOT.parent / "shared" / "data" / "bvh" / "cmu_01_01.bvh"


def _ik_baseline(skeleton, motion, result) -> float:
    """Seconds for one batched LM solve of the edit's targets at its solved frames."""
    lo = min(a for a, _ in result.report.windows)
    hi = max(b for _, b in result.report.windows)
    sub = motion[lo:hi]
    goal = jax.jit(jaxik.fk)(skeleton, result.motion[lo:hi].pose).positions
    hand = skeleton.index("RightHand")
    feet = [skeleton.index(b) for b in ("LeftFoot", "RightFoot")]
    targets = [ik.PositionTarget(b, goal[:, b]) for b in (hand, *feet)]
    problem = ik.Problem(skeleton, targets, rest_weight=1e-3)
    solve = jax.jit(lambda p, m: ik.solve_clip(p, m, ik.LevenbergMarquardt(), max_steps=30).pose)
    jax.block_until_ready(solve(problem, sub).rotations)
    runs = []
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(solve(problem, sub).rotations)
        runs.append(time.perf_counter() - t)
    return float(np.median(runs))


def _case(skeleton, motion, label: str) -> dict:
    frame = motion.num_frames // 2
    target = reach_target(skeleton, motion, "RightHand", frame)
    t = time.perf_counter()
    pins = detect_contacts(skeleton, motion)
    t_contacts = time.perf_counter() - t
    constraints = [Reach("RightHand", frame, tuple(target)), *pins]
    t = time.perf_counter()
    first = edit(skeleton, motion, constraints)
    t_first = time.perf_counter() - t
    runs = []
    for _ in range(3):
        t = time.perf_counter()
        again = edit(skeleton, motion, constraints)
        runs.append(time.perf_counter() - t)
    t_run = float(np.median(runs))
    assert np.allclose(first.motion.pose.rotations, again.motion.pose.rotations)
    rep = again.report
    t_ik = _ik_baseline(skeleton, motion, again)
    res = {
        "clip": label,
        "frames": motion.num_frames,
        "pins": len(pins),
        "solved_frames": rep.constrained_frames,
        "levels": len(rep.levels),
        "converged": rep.converged,
        "tol": rep.tol,
        "initial_max_error": rep.initial_max_error,
        "final_max_error": max(c.max_error for c in rep.constraints),
        "unchanged_frames": rep.unchanged_frames,
        "windows": rep.windows,
        "root_accel": rep.root_accel,
        "root_accel_original": rep.root_accel_original,
        "first_call_s": t_first,
        "compile_s_estimate": t_first - t_run,
        "after_compile_s": t_run,
        "baseline_one_ik_solve_s": t_ik,
        "contacts_s": t_contacts,
    }
    print(f"\n{label}: {len(pins)} foot pins, reach at frame {frame}")
    print(rep.table())
    print(rep.summary())
    print(
        f"  first call {t_first:.2f} s (compile ~{res['compile_s_estimate']:.2f} s), "
        f"after compile {t_run:.3f} s (median of 3); one batched IK solve of the same "
        f"frames {t_ik:.3f} s ({t_run / t_ik:.1f}x)"
    )
    return res


def main():
    if not CMU.exists():
        raise SystemExit(f"needs {CMU} (the shared data folder)")
    skeleton, motion = load_bvh(CMU)
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
        ).stdout.strip()
    except OSError:
        commit = "?"
    res = {
        "cases": [
            _case(skeleton, motion[:1000], f"{CMU.name}, first 1000 frames"),
            _case(skeleton, motion[:150], f"{CMU.name}, first 150 frames"),
        ],
        "jax": jax.__version__,
        "jaxik": jaxik.__version__,
        "commit": commit,
        "machine": f"{platform.machine()}, {jax.devices()[0].device_kind}",
        "x64": bool(jax.config.jax_enable_x64),
    }
    out = ROOT / "benchmarks" / "out"
    out.mkdir(exist_ok=True)
    (out / "edit.json").write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
