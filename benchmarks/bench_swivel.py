"""Limbs that stay natural: the swivel figures of reaches and of `batch cleanup`'s leg solve on
every shared BVH clip (and the built-in walker), before and after, in the same run.

Run: `python -m benchmarks.bench_swivel [--baseline REF] [--sizes 0.1,0.2,0.3] [--rates
clip,30] [--clips NAME,...]`.

Each clip gets reaches of the right hand at its middle frame, in front, to the side, above
and across the body, by each size times the standing height (brought within 95 % of the arm's
length from the shoulder), with the feet pinned on their contacts (`detect_contacts`), by
`jaxik.edit`; and `batch cleanup`'s leg solve (`cleanup_clip`, the default method). Three
runs, each in a fresh process on the same machine: `before`, the package at git `REF`
(default `HEAD`, extracted with `git archive`); `after`, the working tree; `after+hinges`,
the working tree with the edit's whole-body solver given the clip's own hinges
(`WholeBody(hinges=clip_hinges(...))`, what `edit` passes once wired). Each run saves the
edited frames; this process computes every figure with the working tree's
`limb_figures` (docs/editing.md, "Limbs"): per case the reaching arm's largest joint speed
against twice the input's plus what the target asks (`excess`, at most 1 when natural), the
elbow's out-and-back phases against the hand's along the same direction, and the frames bent
through straight where the input is not (every limb); per cleaned clip the knees' flips and
speed. Every clip runs at its own frame rate and, where faster, resampled to 30 fps
(`--rates`; `Motion.resample`): a coarse rate puts a fold and unfold of the elbow into a
frame or two. Clips are labelled `name@fps`. Prints the tables and totals; writes
`benchmarks/out/swivel.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BVH = ROOT.parent / "shared" / "data" / "bvh"
DIRECTIONS = ("front", "side", "above", "across")


def clips() -> list[str]:
    """The shared BVH files with limbs and at least a second of frames, and the walker."""
    names = [p.name for p in sorted(BVH.glob("*.bvh"))] if BVH.exists() else []
    return [
        n for n in names if n not in ("biovision_example_bvhio.bvh", "fairmotion_sinusoidal.bvh")
    ] + ["builtin"]


def load(name: str):
    import jaxik

    if name == "builtin":
        c = jaxik.default_character(150, 30.0)
        return c.skeleton, c.motion
    return jaxik.load_bvh(BVH / name)


def runs(names, rates) -> list[tuple[str, str, float | None]]:
    """`(label, clip, fps)` per clip and rate: `"clip"` its own (fps None), a number that
    rate where the clip is faster (a clip at it or slower is run at its own rate once)."""
    out = []
    for name in names:
        _, m = load(name)
        seen = set()
        for rate in rates:
            fps = None if rate == "clip" or float(rate) >= m.fps - 0.5 else float(rate)
            label = f"{name}@{m.fps if fps is None else fps:g}"
            if label not in seen:
                seen.add(label)
                out.append((label, name, fps))
    return out


def load_at(name: str, fps):
    sk, m = load(name)
    return sk, (m if fps is None else m.resample(fps))


def reach_targets(skeleton, motion, frame: int, sizes) -> dict[str, np.ndarray]:
    """`{"front 0.1": target, ...}` for the right hand at `frame` (public API only, so the
    baseline's package computes the same targets)."""
    import jaxik
    from jaxik.solvers import guess_limbs

    up = jaxik.estimate_up(skeleton, motion)
    pos = np.asarray(jax.jit(jaxik.fk)(skeleton, motion.pose).positions, np.float64)
    limbs = guess_limbs(skeleton)
    shoulder, elbow, hand = (skeleton.index(b) for b in limbs.right_arm)
    other = skeleton.index(limbs.left_arm[0])
    lift = np.zeros(3)
    lift[up.axis] = 1.0
    side = pos[frame, shoulder] - pos[frame, other]
    side -= (side @ lift) * lift
    side /= np.linalg.norm(side)
    ahead = np.cross(side, lift)
    n = motion.num_frames
    travel = pos[min(n - 1, frame + 10), 0] - pos[max(0, frame - 10), 0]
    travel -= (travel @ lift) * lift
    toes = skeleton.children(skeleton.index(limbs.right_leg[2])) if limbs.right_leg else []
    if np.linalg.norm(travel) > 1e-3 * up.height:
        ahead = ahead if ahead @ travel > 0 else -ahead
    elif toes:
        ahead = ahead if ahead @ (pos[frame, toes[0]] - pos[frame, hand]) > 0 else -ahead
    ways = {"front": ahead, "side": side, "above": lift, "across": (ahead - side) / np.sqrt(2)}
    arm = np.linalg.norm(pos[frame, hand] - pos[frame, elbow]) + np.linalg.norm(
        pos[frame, elbow] - pos[frame, shoulder]
    )
    out = {}
    for way in DIRECTIONS:
        for size in sizes:
            t = pos[frame, hand] + size * up.height * ways[way]
            away = t - pos[frame, shoulder]
            if np.linalg.norm(away) > 0.95 * arm:
                t = pos[frame, shoulder] + 0.95 * arm * away / np.linalg.norm(away)
            out[f"{way} {size:g}"] = t
    return out


def worker(out: Path, variant: str, sizes, cases) -> None:
    """One run: every case's edited frames (and each clip's cleanup) into `out` (.npz)."""
    import jaxik
    from jaxik import batch
    from jaxik.editing import Reach, detect_contacts, edit
    from jaxik.solvers import LimbMap, WholeBody, guess_limbs

    saved: dict[str, np.ndarray] = {}
    info: dict[str, dict] = {}
    for label, name, fps in cases:
        sk, m = load_at(name, fps)
        frame = m.num_frames // 2
        hand = guess_limbs(sk).right_arm[-1]
        pins = detect_contacts(sk, m)
        solver = None
        if variant == "after+hinges":
            # internal: the clip's own hinges, which `edit` does not pass to its solver yet
            from jaxik.solvers._wholebody import clip_hinges

            lm = guess_limbs(sk)
            world = jax.jit(jaxik.fk)(sk, m.pose)
            hinges = jax.numpy.asarray(clip_hinges(sk, world.rotations, world.positions, lm))
            limbs = LimbMap(
                lm.pelvis, lm.spine, lm.left_leg, lm.right_leg, lm.left_arm, lm.right_arm
            )
            solver = WholeBody(limbs, hinges=hinges)
        for case, target in reach_targets(sk, m, frame, sizes).items():
            t = time.perf_counter()
            r = edit(sk, m, [Reach(hand, frame, tuple(target)), *pins], solver=solver)
            seconds = time.perf_counter() - t
            lo = min(a for a, _ in r.report.windows)
            hi = max(b for _, b in r.report.windows)
            key = f"{label}|{case}"
            saved[key + "|rot"] = np.asarray(r.motion.pose.rotations)[lo:hi]
            saved[key + "|root"] = np.asarray(r.motion.pose.root_position)[lo:hi]
            info[key] = {
                "lo": lo,
                "hi": hi,
                "converged": bool(r.report.converged),
                "seconds": seconds,
            }
            print(f"{variant}: {key} {seconds:.2f} s", file=sys.stderr)
        if name != "builtin" and variant != "after+hinges":
            t = time.perf_counter()
            c = batch.cleanup_clip(sk, m)
            key = f"{label}|cleanup"
            saved[key + "|rot"] = np.asarray(c.motion.pose.rotations)
            saved[key + "|root"] = np.asarray(c.motion.pose.root_position)
            info[key] = {
                "converged": bool(c.converged),
                "miss": float(c.miss),
                "unreachable": int(c.unreachable),
                "seconds": time.perf_counter() - t,
            }
    np.savez(out, **saved)
    out.with_suffix(".json").write_text(json.dumps(info))


def baseline_src(ref: str, into: Path) -> Path:
    """`src/` of the package at git `ref`, extracted under `into`."""
    archive = into / "src.tar"
    with archive.open("wb") as f:
        subprocess.run(["git", "archive", ref, "src"], cwd=ROOT, stdout=f, check=True)
    with tarfile.open(archive) as t:
        t.extractall(into, filter="data")
    return into / "src"


def run(variant: str, src: Path, out: Path, sizes, extra) -> None:
    env = {**os.environ, "PYTHONPATH": str(src)}
    cmd = [sys.executable, "-m", "benchmarks.bench_swivel", "--worker", str(out)]
    cmd += ["--variant", variant, "--sizes", ",".join(f"{s:g}" for s in sizes), *extra]
    subprocess.run(cmd, cwd=ROOT, env=env, check=True)


def figures(results: dict[str, tuple], sizes, cases) -> dict:
    """Every variant's figures, computed here with the working tree's `limb_figures`."""
    import jaxik

    # internal: the figures of motions the baseline's package made (its reports have none)
    from jaxik.editing._limbs import limb_figures
    from jaxik.pose import Pose
    from jaxik.solvers import guess_limbs

    table: dict[str, dict] = {}
    for name, clip_name, fps in cases:
        sk, m = load_at(clip_name, fps)
        lm = guess_limbs(sk)
        arm = tuple(lm.right_arm)
        legs = [leg for leg in (lm.left_leg, lm.right_leg) if leg]
        run_fk = jax.jit(jaxik.fk)
        before = run_fk(sk, m.pose)
        height = jaxik.estimate_up(sk, m).height
        rot0 = np.asarray(m.pose.rotations)
        root0 = np.asarray(m.pose.root_position)
        for variant, (saved, info) in results.items():
            for key, meta in info.items():
                clip, case = key.split("|")
                if clip != name:
                    continue
                rot, root = rot0.copy(), root0.copy()
                if case == "cleanup":
                    rot, root = saved[key + "|rot"], saved[key + "|root"]
                    frames, limbs = np.arange(m.num_frames), legs
                else:
                    lo, hi = meta["lo"], meta["hi"]
                    rot[lo:hi], root[lo:hi] = saved[key + "|rot"], saved[key + "|root"]
                    frames, limbs = np.arange(lo, hi), None
                after = run_fk(sk, Pose(root, rot, m.pose.translations))
                f = limb_figures(sk, before, after, frames, limbs, floor=1e-2 * height)
                mine = next(
                    (x for x in f.limbs if x.limb == tuple(sk.names[sk.index(b)] for b in arm)),
                    None,
                )
                row = {
                    "flips": f.flips,
                    "excess": round(f.excess, 3),
                    "converged": meta["converged"],
                    "seconds": round(meta["seconds"], 3),
                }
                if case == "cleanup":
                    row.update(miss=meta["miss"], unreachable=meta["unreachable"])
                    row.update(speed=round(float(np.degrees(f.speed)), 2))
                    row.update(speed_input=round(float(np.degrees(f.speed_input)), 2))
                elif mine is not None:
                    row.update(
                        speed=round(float(np.degrees(mine.speed)), 2),
                        speed_input=round(float(np.degrees(mine.speed_input)), 2),
                        demand=round(float(np.degrees(mine.demand)), 2),
                        arm_excess=round(mine.speed / max(mine.speed_bound, 1e-4), 3),
                        phases=mine.phases,
                        hand_phases=mine.end_phases,
                    )
                table.setdefault(f"{name}|{case}", {})[variant] = row
    return table


def report(table: dict, variants) -> dict:
    print(
        "\nreaches: the right arm's largest joint speed (deg/frame) / its bound (2 input + "
        "demand), elbow phases / the hand's, frames bent through straight (every limb)"
    )
    head = "| clip | reach | " + " | ".join(variants) + " |"
    print(head)
    print("|---|---|" + "---|" * len(variants))
    totals = {v: {"flips": 0, "over": 0, "extra_phases": 0, "cases": 0} for v in variants}
    for key, row in table.items():
        clip, case = key.split("|")
        if case == "cleanup":
            continue
        cells = []
        for v in variants:
            r = row.get(v)
            if r is None or "speed" not in r:
                cells.append("-")
                continue
            bound = 2 * r["speed_input"] + r["demand"]
            cells.append(
                f"{r['speed']:.1f}/{bound:.1f} ph {r['phases']}/{r['hand_phases']} fl {r['flips']}"
            )
            t = totals[v]
            t["cases"] += 1
            t["flips"] += r["flips"]
            t["over"] += r["arm_excess"] > 1.0
            t["extra_phases"] += r["phases"] > max(1, r["hand_phases"])
        print(f"| {clip} | {case} | " + " | ".join(cells) + " |")
    print("\ncleanup (legs): knee flips, the knees' largest speed (deg/frame, input), miss")
    print("| clip | " + " | ".join(v for v in variants if v != "after+hinges") + " |")
    print("|---|" + "---|" * (len(variants) - 1))
    for key, row in table.items():
        clip, case = key.split("|")
        if case != "cleanup":
            continue
        cells = []
        for v in variants:
            r = row.get(v)
            if v == "after+hinges":
                continue
            cells.append(
                f"flips {r['flips']}, speed {r['speed']:.1f} ({r['speed_input']:.1f}), "
                f"miss {r['miss']:.1e}{'' if r['converged'] else ' NOT converged'}"
            )
            totals[v].setdefault("knee_flips", 0)
            totals[v]["knee_flips"] += r["flips"]
        print(f"| {clip} | " + " | ".join(cells) + " |")
    print("\ntotals:", json.dumps(totals, indent=1))
    return totals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default="HEAD", help="git ref of the `before` package")
    ap.add_argument("--sizes", default="0.1,0.2,0.3", help="reach sizes, in standing heights")
    ap.add_argument("--rates", default="clip,30", help="frame rates: clip (its own), numbers")
    ap.add_argument("--clips", default="", help="comma-separated clip names (default: all)")
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--variant", default="after", help=argparse.SUPPRESS)
    args = ap.parse_args()
    sizes = [float(s) for s in args.sizes.split(",")]
    names = [n for n in clips() if not args.clips or n in args.clips.split(",")]
    cases = runs(names, args.rates.split(","))
    extra = ["--rates", args.rates, "--clips", ",".join(names)]
    if args.worker is not None:
        worker(args.worker, args.variant, sizes, cases)
        return
    variants = ("before", "after", "after+hinges")
    results = {}
    with tempfile.TemporaryDirectory(prefix="jaxik-swivel-") as tmp:
        tmp = Path(tmp)
        src = {"before": baseline_src(args.baseline, tmp), "after": ROOT / "src"}
        src["after+hinges"] = src["after"]
        t0 = time.perf_counter()
        for v in variants:
            out = tmp / f"{v.replace('+', '_')}.npz"
            run(v, src[v], out, sizes, extra)
            results[v] = (dict(np.load(out)), json.loads(out.with_suffix(".json").read_text()))
        seconds = time.perf_counter() - t0
        table = figures(results, sizes, cases)
    totals = report(table, variants)
    ref = subprocess.run(
        ["git", "rev-parse", "--short", args.baseline], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    meta = {
        "baseline": f"{args.baseline} ({ref})",
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "seconds": round(seconds, 1),
    }
    print("\n" + json.dumps(meta))
    out = ROOT / "benchmarks" / "out"
    out.mkdir(exist_ok=True)
    (out / "swivel.json").write_text(
        json.dumps({"meta": meta, "totals": totals, "cases": table}, indent=1)
    )


if __name__ == "__main__":
    main()
