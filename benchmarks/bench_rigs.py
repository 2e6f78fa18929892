"""Production-rig benchmark: every shared clip as it is and on a production-style rig (static
bones above its root, `jaxik.examples.with_static_root`), through the edit and batch cleanup.

Run: `python -m benchmarks.bench_rigs [--frames N]`. Per clip (its first N frames, default
600): the moving root found, the up axis and the evidence for it (the legs' and the head's
alignment with it), then a reach of the right hand at 0.2 heights in front and up, with the
feet pinned on their contacts, and `batch cleanup` (the leg solve), each on the plain clip
and on two variants: a `joint_Root` at the origin written to a BVH file with six channels on
both bones and read back, and a chain of two static bones turned and moved with the pelvis's
channels compensated (in memory). Printed and written to `benchmarks/out/rigs.json`: the
reach error, the frames left exactly unchanged, the root shift, the skate before and after
(in heights), each variant's largest distance from the plain clip's result (in heights) and
whether its static bones are bit-identical; the time of each edit with its compile time apart
(a variant of the same rig compiles nothing: the rig below the moving root is the same).
Float64 (x64), so the variants' distances measure the method, not float32 rounding.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxik  # noqa: E402
from jaxik.batch import cleanup_clip  # noqa: E402
from jaxik.editing import Reach, detect_contacts, edit  # noqa: E402
from jaxik.examples import with_static_root  # noqa: E402
from jaxik.solvers import guess_limbs  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BVH = ROOT.parent / "shared" / "data" / "bvh"
TURN = np.array([np.cos(0.35), 0.3 * np.sin(0.35), np.sin(0.35), 0.2 * np.sin(0.35)])


def _world(sk, motion) -> np.ndarray:
    return np.asarray(jax.jit(jaxik.fk)(sk, motion.pose).positions, np.float64)


def _variants(sk, motion, tmp: Path) -> dict:
    s, m = with_static_root(sk, motion)
    path = tmp / "origin.bvh"
    jaxik.save_bvh(path, s, m, decimals=9)
    size = float(np.ptp(sk.rest_world_positions(), axis=0).max())
    out = {"origin, BVH with 6 channels on both": (*jaxik.load_bvh(path), 1)}
    turned = with_static_root(
        sk, motion, ("Armature", "Reference"), TURN, np.array([2.0, 0.1, -1.5]) * size
    )
    out["turned and moved chain of two"] = (*turned, 2)
    return out


def _edit_case(sk, motion, hand: str, frame: int, target) -> dict:
    pins = detect_contacts(sk, motion)
    t = time.perf_counter()
    r = edit(sk, motion, [Reach(hand, frame, tuple(target)), *pins])
    first = time.perf_counter() - t
    t = time.perf_counter()
    edit(sk, motion, [Reach(hand, frame, tuple(target)), *pins])
    again = time.perf_counter() - t
    reach = next(c for c in r.report.constraints if c.name.startswith("Reach"))
    return {
        "result": r,
        "pins": len(pins),
        "reach_error_heights": reach.max_error / r.report.height,
        "converged": r.report.converged,
        "unchanged_frames": r.report.unchanged_frames,
        "frames": r.report.num_frames,
        "root_shift_heights": r.report.root_shift / r.report.height,
        "root": r.report.root,
        "first_s": first,
        "run_s": again,
    }


def _clip(path: Path, frames: int, tmp: Path) -> dict | None:
    sk, motion = jaxik.load_bvh(path)
    motion = motion[: min(frames, motion.num_frames)]
    if motion.num_frames < 60:
        return None
    try:
        limbs = guess_limbs(sk)
    except ValueError:
        return None
    if not limbs.right_arm or not limbs.left_arm or not limbs.left_leg:
        return None
    hand = limbs.right_arm[-1]
    up = jaxik.estimate_up(sk, motion)
    before = _world(sk, motion)
    frame = motion.num_frames // 2
    lift = np.zeros(3)
    lift[up.axis] = 0.15 * up.height
    # in front: up crossed with the left-to-right shoulder line
    side = before[frame, sk.index(limbs.right_arm[0])] - before[frame, sk.index(limbs.left_arm[0])]
    ahead = np.cross(np.eye(3)[up.axis], side)
    fwd = ahead / max(np.linalg.norm(ahead), 1e-9) * 0.13 * up.height
    target = before[frame, sk.index(hand)] + lift + fwd
    plain = _edit_case(sk, motion, hand, frame, target)
    clean = cleanup_clip(sk, motion)
    after0 = _world(sk, plain["result"].motion)
    clean0 = _world(sk, clean.motion)
    row = {
        "clip": path.name,
        "frames": motion.num_frames,
        "moving_root": jaxik.moving_root(sk, motion).describe(),
        "up": up.describe(),
        "height": up.height,
        "edit": {k: v for k, v in plain.items() if k != "result"},
        "cleanup": {
            "skate_before_heights": clean.skate_before / clean.height,
            "skate_after_heights": clean.skate_after / clean.height,
            "converged": clean.converged,
        },
        "variants": {},
    }
    for name, (s, m, k) in _variants(sk, motion, tmp).items():
        v = _edit_case(s, m, hand, frame, target)
        after = _world(s, v["result"].motion)[:, k:]
        c = cleanup_clip(s, m)
        q, q_in = np.asarray(v["result"].motion.pose.rotations), np.asarray(m.pose.rotations)
        qc = np.asarray(c.motion.pose.rotations)
        row["variants"][name] = {
            "moving_root": jaxik.moving_root(s, m).describe(),
            "up": jaxik.estimate_up(s, m).describe(),
            "edit_distance_heights": float(np.abs(after - after0).max() / up.height),
            "cleanup_distance_heights": float(
                np.abs(_world(s, c.motion)[:, k:] - clean0).max() / up.height
            ),
            "skate_after_heights": c.skate_after / c.height,
            "static_bit_identical": bool(
                np.array_equal(q[:, :k], q_in[:, :k])
                and np.array_equal(qc[:, :k], q_in[:, :k])
                and np.array_equal(
                    np.asarray(v["result"].motion.pose.root_position),
                    np.asarray(m.pose.root_position),
                )
            ),
            "edit": {k2: v2 for k2, v2 in v.items() if k2 != "result"},
        }
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=600)
    args = ap.parse_args()
    if not BVH.exists():
        raise SystemExit(f"{BVH} is absent: this benchmark needs the shared clips")
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    print(f"machine: {platform.processor() or platform.machine()}, jax {jax.__version__}, {commit}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in sorted(BVH.glob("*.bvh")):
            row = _clip(path, args.frames, Path(tmp))
            if row is None:
                print(f"{path.name}: skipped (too short, or no arm and legs to edit)")
                continue
            rows.append(row)
            e, c = row["edit"], row["cleanup"]
            print(
                f"{row['clip']} ({row['frames']} frames): root {row['moving_root']}, up "
                f"{row['up']}; reach error {e['reach_error_heights']:.2e} h, unchanged "
                f"{e['unchanged_frames']}/{e['frames']}, root shift "
                f"{e['root_shift_heights']:.3f} h, edit {e['first_s']:.1f} s first / "
                f"{e['run_s']:.2f} s again; cleanup skate {c['skate_before_heights']:.3f} -> "
                f"{c['skate_after_heights']:.4f} h"
            )
            for name, v in row["variants"].items():
                print(
                    f"  {name}: root {v['moving_root']}, up {v['up']}; edit within "
                    f"{v['edit_distance_heights']:.1e} h of the plain clip's (first "
                    f"{v['edit']['first_s']:.1f} s), cleanup within "
                    f"{v['cleanup_distance_heights']:.1e} h, static bones bit-identical: "
                    f"{v['static_bit_identical']}"
                )
    out = ROOT / "benchmarks" / "out"
    out.mkdir(exist_ok=True)
    (out / "rigs.json").write_text(json.dumps({"commit": commit, "clips": rows}, indent=1))


if __name__ == "__main__":
    main()
