"""Toes on their own ground: `batch cleanup` (the leg solve) on every shared clip, with the
toe held at its own ground level against the rule it replaces (the foot's point plus the
foot-to-toe offset averaged over the plant, heel rise included), in the same run.

Run: `python -m benchmarks.bench_contacts`. Per clip and rule: the toe contacts, how many of
them sit more than 0.3 % of the standing height (0.5 cm on a 1.7 m figure) below the toe's own
ground level (its 2nd-percentile height in the input) at their lowest, the deepest, the
penetration figure of `CleanupResult` (the lowest point of any contact bone below its lowest
in the input), the largest heel (foot bone) rise over a toe contact before and after, and the
skate after. Heights are standing heights.
"""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path

import jax
import numpy as np

import jaxik

# internal: the rule being replaced is re-created here as the baseline
from jaxik.batch import _plants, cleanup_clip

ROOT = Path(__file__).resolve().parents[1]
BVH = ROOT.parent / "shared" / "data" / "bvh"
SINK = 0.003


def _averaged_offset(foot_path, toe_path, foot_point, own_point, up):
    d = np.asarray(toe_path, np.float64) - np.asarray(foot_path, np.float64)
    mean = d.mean(axis=0)
    norm = np.linalg.norm(mean)
    if norm > 0:
        mean *= np.linalg.norm(d, axis=-1).mean() / norm
    return foot_point + mean


def _figures(sk, motion, r) -> dict:
    up, h = r.up_axis, r.height
    before = np.asarray(jax.jit(jaxik.fk)(sk, motion.pose).positions, np.float64)
    after = np.asarray(jax.jit(jaxik.fk)(sk, r.motion.pose).positions, np.float64)
    toes = [
        c
        for c in r.contacts
        if sk.parents[sk.index(c.bone)] in {sk.index(x.bone) for x in r.contacts}
    ]
    sunk, deepest, rise_in, rise_out = 0, 0.0, 0.0, 0.0
    for c in toes:
        b, (a, stop) = sk.index(c.bone), c.frames
        ground = np.percentile(before[:, b, up], 2)
        depth = (ground - after[a:stop, b, up].min()) / h
        sunk += depth > SINK
        deepest = max(deepest, depth)
        foot = sk.parents[b]
        rise_in = max(
            rise_in, (before[a:stop, foot, up].max() - before[a:stop, foot, up].min()) / h
        )
        rise_out = max(
            rise_out, (after[a:stop, foot, up].max() - after[a:stop, foot, up].min()) / h
        )
    return {
        "toe_contacts": len(toes),
        "sunk": int(sunk),
        "deepest": deepest,
        "penetration": r.penetration,
        "heel_rise_in": rise_in,
        "heel_rise_out": rise_out,
        "skate_after": r.skate_after / r.height,
    }


def main() -> None:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    print(f"machine: {platform.processor() or platform.machine()}, jax {jax.__version__}, {commit}")
    if not BVH.exists():
        raise SystemExit(f"{BVH} is absent: this benchmark needs the shared clips")
    own = _plants._toe_point
    for path in sorted(BVH.glob("*.bvh")):
        sk, motion = jaxik.load_bvh(path)
        rows = {}
        for name, rule in (("averaged offset", _averaged_offset), ("own ground", own)):
            _plants._toe_point = rule
            try:
                r = cleanup_clip(sk, motion)
            except ValueError as e:
                print(f"{path.name}: skipped ({e})")
                break
            finally:
                _plants._toe_point = own
            rows[name] = _figures(sk, motion, r)
        for name, f in rows.items():
            print(
                f"{path.name} [{name}]: {f['sunk']} of {f['toe_contacts']} toe contacts sunk "
                f"> {SINK} h (deepest {f['deepest']:.4f} h), penetration {f['penetration']:.4f} h, "
                f"heel rise {f['heel_rise_in']:.3f} -> {f['heel_rise_out']:.3f} h, skate after "
                f"{f['skate_after']:.4f} h"
            )


if __name__ == "__main__":
    main()
