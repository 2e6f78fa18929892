"""Motion-editing benchmark: 1,000 CMU frames, both feet pinned on their contacts, one reach.

Run: `python -m benchmarks.bench_edit`. The first `edit` call includes JIT compilation; the
second, identical call is the time after compile. Prints levels, errors and timings.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import jax
import numpy as np

import jaxik
from jaxik.editing import Reach, detect_contacts, edit
from jaxik.fk import fk
from jaxik.io import load_bvh

ROOT = Path(__file__).resolve().parents[1]
CMU = ROOT.parent / "shared" / "data" / "bvh" / "cmu_01_01.bvh"
FEET = ["LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase"]


def main():
    if not CMU.exists():
        raise SystemExit(f"needs {CMU} (the shared data folder)")
    skeleton, motion = load_bvh(CMU)
    motion = motion[:1000]
    pos = np.asarray(jax.jit(fk)(skeleton, motion.pose).positions)
    frame = 500
    hand = skeleton.index("RightHand")
    target = pos[frame, hand] + np.array([0.0, 3.0, 2.5])  # CMU units (~5.6 cm): 17 cm up
    t = time.perf_counter()
    pins = detect_contacts(skeleton, motion, FEET)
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
    rep = again.report
    final = rep.levels[-1].max_error if rep.levels else rep.initial_max_error
    res = {
        "clip": f"{CMU.name}, first 1000 frames, {skeleton.num_bones} bones",
        "pins": len(pins),
        "constrained_frames": rep.constrained_frames,
        "levels": len(rep.levels),
        "converged": rep.converged,
        "tol": rep.tol,
        "initial_max_error": rep.initial_max_error,
        "final_max_error": final,
        "first_call_s": t_first,
        "compile_s_estimate": t_first - t_run,
        "after_compile_s": t_run,
        "contacts_s": t_contacts,
        "jax": jax.__version__,
        "jaxik": jaxik.__version__,
        "machine": platform.machine(),
        "x64": bool(jax.config.jax_enable_x64),
    }
    print(f"edit benchmark: {res['clip']}, {len(pins)} foot pins, reach at frame {frame}")
    print(rep.table())
    print(
        f"  levels {res['levels']}, converged {rep.converged}, final max error {final:.3g} "
        f"(tol {rep.tol:.3g})"
    )
    print(
        f"  first call {t_first:.2f} s (compile ~{res['compile_s_estimate']:.2f} s), "
        f"after compile {t_run:.3f} s (median of 3)"
    )
    out = ROOT / "benchmarks" / "out"
    out.mkdir(exist_ok=True)
    (out / "edit.json").write_text(json.dumps(res, indent=2))
    assert np.allclose(first.motion.pose.rotations, again.motion.pose.rotations)
    return res


if __name__ == "__main__":
    main()
