"""Toes on their own ground: `batch cleanup` (the leg solve) on every shared clip, with the
toe held at its own ground level against the rule it replaces (the foot's point plus the
foot-to-toe offset averaged over the plant, heel rise included), in the same run.

Run: `python -m benchmarks.bench_contacts [toes|rise|knees|easeout]` (default `toes`).

`toes`: per clip and rule: the toe contacts, how many of
them sit more than 0.3 % of the standing height (0.5 cm on a 1.7 m figure) below the toe's own
ground level (its 2nd-percentile height in the input) at their lowest, the deepest, the
penetration figure of `CleanupResult` (the lowest point of any contact bone below its lowest
in the input), the largest heel (foot bone) rise over a toe contact before and after, and the
skate after. Heights are standing heights.

`rise`: `batch cleanup` with its contacts ending where their bone starts to rise off the
ground (`detect_contacts(lift_tol=)`: a heel turning about its toe, a toe pushing off)
against contacts that run on while the bone is low and slow (the rule it replaces), in the
same run: the heel's largest rise over a toe contact (over the toe contacts of the rule
replaced, so both are measured on the same frames), the skate after over each rule's own
contacts and over the replaced rule's
(which take in the frames the new rule leaves free, where the input's foot rolls), and the
largest acceleration the cleanup adds to a contact bone within an ease of a contact's end
(a jump there), in standing heights per frame squared.

`knees`: the legs' figures (`CleanupResult.legs`) with the knee's hinge turned no faster than
half a turn over the ease (`_legs._steady`) against the hinge of each frame's own (the rule
it replaces): knee flips, the worst joint's speed against its bound, and how many (frame,
leg) rows the steady hinge changes.

`easeout`: the leg solve's ease out of a hold after its contact ends, the input's own motion
from where the bone was held kept whole under a fading correction (`_legs._eased`), against
the rule it replaces (that motion scaled by `1 - s^3`), on every shared clip with legs at its
own rate and, where faster, resampled to 30 fps: the heel's rise (over the toe contacts of
contacts that run on while low and slow, as `rise`), the skate after, the contact bones'
horizontal travel over the ease after each contact's end (output and input), the largest
acceleration the cleanup adds there and the output's own largest there (the input's beside
it), penetration, knee flips and the legs' speed excess.
"""

from __future__ import annotations

import contextlib
import platform
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

import jaxik

# internal: the rules being replaced are re-created here as the baselines
from jaxik.batch import _cleanup, _legs, _plants, cleanup_clip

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


def _rise_row(sk, motion, r, before, ref) -> str:
    up, h = r.up_axis, r.height
    after = np.asarray(jax.jit(jaxik.fk)(sk, r.motion.pose).positions, np.float64)
    names = {sk.index(c.bone) for c in ref}
    rise_in = rise_out = 0.0
    for c in ref:
        b, (a, stop) = sk.index(c.bone), c.frames
        if sk.parents[b] in names:
            foot = sk.parents[b]
            rise_in = max(rise_in, np.ptp(before[a:stop, foot, up]) / h)
            rise_out = max(rise_out, np.ptp(after[a:stop, foot, up]) / h)
    bones = sorted(names)
    added = np.linalg.norm(np.diff(after[:, bones] - before[:, bones], 2, axis=0), axis=-1)
    ease = max(3, int(round(0.15 * motion.fps)))
    near = np.zeros(motion.num_frames, bool)
    for c in [*r.contacts, *ref]:
        near[max(0, c.frames[1] - ease) : c.frames[1] + ease] = True
    jump = float(added[near[1:-1]].max(initial=0.0)) / h
    wider = _plants.foot_skate(sk, after, ref, up).sum() / h
    return (
        f"heel rise {rise_in:.3f} -> {rise_out:.3f} h, skate after {r.skate_after / h:.4f} h "
        f"(over the replaced rule's contacts {wider:.4f}; input {r.skate_before / h:.4f}), "
        f"jump at contact ends {jump:.4f} h/frame^2"
    )


@contextlib.contextmanager
def _swapped(module, name: str, value):
    """`module.name` set to `value` inside the block, and put back however it ends."""
    keep = getattr(module, name)
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, keep)


def rise() -> None:
    for path in sorted(BVH.glob("*.bvh")):
        sk, motion = jaxik.load_bvh(path)
        if motion.num_frames < 3:
            continue
        before = np.asarray(jax.jit(jaxik.fk)(sk, motion.pose).positions, np.float64)
        rows = {}
        try:
            for name, value in (("low and slow", np.inf), ("until it rises", _cleanup.LIFT)):
                with _swapped(_cleanup, "LIFT", value):
                    rows[name] = cleanup_clip(sk, motion)
        except ValueError as e:
            print(f"{path.name}: skipped ({e})")
            continue
        ref = rows["low and slow"].contacts
        for name, r in rows.items():
            print(f"{path.name} [{name}]: {_rise_row(sk, motion, r, before, ref)}")


def knees() -> None:
    steady = _legs._steady
    changed = [0]

    def counted(hinge, a, frames, span):
        out = steady(hinge, a, frames, span)
        changed[0] += int((np.sum(out * hinge, axis=-1) < np.cos(1e-6)).sum())
        return out

    for path in sorted(BVH.glob("*.bvh")):
        sk, motion = jaxik.load_bvh(path)
        for name, rule in (("own hinge", lambda h, *_: h), ("steady hinge", counted)):
            changed[0] = 0
            try:
                with _swapped(_legs, "_steady", rule):
                    r = cleanup_clip(sk, motion)
            except ValueError as e:
                print(f"{path.name}: skipped ({e})")
                break
            if r.legs is None:
                print(f"{path.name}: nothing held")
                break
            worst = max(r.legs.limbs, key=lambda f: f.speed / max(f.speed_bound, 1e-4))
            print(
                f"{path.name} [{name}]: knee flips {r.legs.flips}, excess {r.legs.excess:.2f} "
                f"({worst.limb[1]} {np.degrees(worst.speed):.1f} deg/frame, bound "
                f"{np.degrees(worst.speed_bound):.1f}), rows changed {changed[0]}, skate after "
                f"{r.skate_after / r.height:.4f} h, unreachable {r.unreachable}"
            )


def _old_eased(s, point, path, run, start=0):
    t = np.arange(start, start + len(s))
    anchor = np.asarray(path[np.clip(t, run[0], run[1] - 1)], np.float64)
    here = np.asarray(path[start : start + len(s)], np.float64)
    return s[:, None] * (point - anchor) + (s * s * s)[:, None] * (anchor - here)


def _ease_row(sk, motion, r, before, ref) -> str:
    up, h = r.up_axis, r.height
    after = np.asarray(jax.jit(jaxik.fk)(sk, r.motion.pose).positions, np.float64)
    names = {sk.index(c.bone) for c in ref}
    rise_out = 0.0
    for c in ref:
        b, (a, stop) = sk.index(c.bone), c.frames
        if sk.parents[b] in names:
            rise_out = max(rise_out, np.ptp(after[a:stop, sk.parents[b], up]) / h)
    ease = max(3, int(round(0.15 * motion.fps)))
    n = motion.num_frames
    travel = np.zeros(2)
    near = np.zeros((len(sk.names), n), bool)
    for c in r.contacts:
        b, stop = sk.index(c.bone), c.frames[1]
        near[b, max(0, stop - ease) : stop + ease] = True
        e = min(n, stop + ease)
        for k, pos in enumerate((after, before)):
            step = np.diff(np.delete(pos[stop - 1 : e, b], up, -1), axis=0)
            travel[k] += np.linalg.norm(step, axis=-1).sum() / h
    acc = {}
    for k, pos in (("added", after - before), ("out", after), ("in", before)):
        a2 = np.linalg.norm(np.diff(pos, 2, axis=0), axis=-1)  # (frames - 2, bones)
        acc[k] = float(np.max(a2.T[near[:, 1:-1]], initial=0.0)) / h
    f = r.legs
    return (
        f"rise {rise_out:.4f} h, skate after {r.skate_after / h:.5f} h, ease-out travel "
        f"{travel[0]:.4f} (input {travel[1]:.4f}) h, jump added {acc['added']:.4f}, out "
        f"{acc['out']:.4f} (input {acc['in']:.4f}) h/frame^2, penetration "
        f"{r.penetration:.4f} h, flips {0 if f is None else f.flips}, excess "
        f"{0.0 if f is None else f.excess:.3f}, miss {r.miss:.1e}, unreachable {r.unreachable}"
    )


def easeout() -> None:
    for path in sorted(BVH.glob("*.bvh")):
        sk, clip = jaxik.load_bvh(path)
        rates = [clip] + ([clip.resample(30.0)] if clip.fps > 30.5 else [])
        for motion in rates:
            if motion.num_frames < 3:
                continue
            label = f"{path.name} @{motion.fps:g}"
            before = np.asarray(jax.jit(jaxik.fk)(sk, motion.pose).positions, np.float64)
            try:
                with _swapped(_cleanup, "LIFT", np.inf):
                    ref = cleanup_clip(sk, motion).contacts
                rows = {}
                for name, rule in (("1 - s^3", _old_eased), ("kept", _legs._eased)):
                    with _swapped(_legs, "_eased", rule):
                        rows[name] = cleanup_clip(sk, motion)
            except ValueError as e:
                print(f"{label}: skipped ({e})")
                break
            h, up = rows["kept"].height, rows["kept"].up_axis
            names = {sk.index(c.bone) for c in ref}
            rise_in = max(
                (
                    np.ptp(before[c.frames[0] : c.frames[1], sk.parents[b], up]) / h
                    for c in ref
                    if sk.parents[b := sk.index(c.bone)] in names
                ),
                default=0.0,
            )
            print(f"{label}: heel rise in the input {rise_in:.4f} h")
            for name, r in rows.items():
                print(f"  [{name}] {_ease_row(sk, motion, r, before, ref)}")


def main() -> None:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    print(f"machine: {platform.processor() or platform.machine()}, jax {jax.__version__}, {commit}")
    if not BVH.exists():
        raise SystemExit(f"{BVH} is absent: this benchmark needs the shared clips")
    what = sys.argv[1] if len(sys.argv) > 1 else "toes"
    if what in ("rise", "knees", "easeout"):
        return {"rise": rise, "knees": knees, "easeout": easeout}[what]()
    own = _plants._toe_point
    for path in sorted(BVH.glob("*.bvh")):
        sk, motion = jaxik.load_bvh(path)
        rows = {}
        for name, rule in (("averaged offset", _averaged_offset), ("own ground", own)):
            try:
                with _swapped(_plants, "_toe_point", rule):
                    r = cleanup_clip(sk, motion)
            except ValueError as e:
                print(f"{path.name}: skipped ({e})")
                break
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
