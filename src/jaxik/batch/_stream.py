"""`batch cleanup` of a BVH file streamed in chunks (`cleanup_stream`): `cleanup_clip`'s leg
solve or window edits, window by window, with memory bounded by the chunk."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..editing import contact_bones, detect_contacts
from ..ground import estimate_up
from ..pose import Motion, Pose
from ._cleanup import (
    EASE,
    LIFT,
    OVERLAP,
    TOL,
    WINDOW,
    WindowEdits,
    apply_legs,
    check_options,
    cleanup_clip,
    crossfade,
    edited,
    foot_skate,
    held,
    leg_mover,
    plant_pins,
    sunk,
    untouched,
)
from ._engine import compilations
from ._fk import UP_FRAMES, ChunkedFK, as_float32
from ._legs import (
    BoneColumns,
    Holds,
    hold_plants,
    leg_chains,
    leg_stats,
    leg_stream,
    window_margin,
)

__all__ = ["cleanup_stream"]


def cleanup_stream(
    clip_in,
    path,
    *,
    ease: float = EASE,
    tol: float = TOL,
    up_axis=None,
    method: str = "legs",
    window: int = WINDOW,
    overlap: int = OVERLAP,
    ik_steps: int = 5,
):
    """`cleanup_clip` of a BVH file opened with `iter_bvh`, written to `path` as it is
    computed: the same file, byte for byte, as `save_bvh` of `cleanup_clip`'s motion with the
    file as its `source` (a frame left as it was keeps the file's own row), with
    memory bounded by the chunk (`clip_in.chunk` frames, and with `method="edit"` the window)
    but for a few numbers a frame (the contact bones' positions, before and after, and each
    leg's bend).

    The file is read twice (once when it is a single chunk, kept for the second pass). First,
    chunk by chunk, the FK of every frame gives the contact bones' paths (and `UP_FRAMES`
    spread frames, for the up axis) and each leg's `leg_stats`; from those the contacts and
    pins follow as in `cleanup_clip`. Then each chunk is solved (`hold_plants`) in a window
    reaching `window_margin` frames past it on either side (two eases, and the spread of the
    root's lowering for each of its passes: a frame's solve reads no frame farther away),
    written with its legs and root replaced, and its FK kept for the skate after. With
    `method="edit"` the windows are edited as soon as their frames are read, and the frames
    before the next window's start, final then, are written.

    **Returns:** a `CleanupResult` whose `motion` is None (it is in the file).
    """
    import jax

    from ..io.bvh import BVHWriter

    check_options(method, window, overlap)
    sk, n, fps = clip_in.skeleton, clip_in.num_frames, clip_in.fps
    if n < 2:
        raise ValueError("cleanup needs a motion of at least 2 frames")
    nb = sk.num_bones
    # the dtype the loaded file's arrays have (load_bvh's float64 or an .ikf file's precision,
    # float32 unless x64), so both paths compute alike
    dt = jax.dtypes.canonicalize_dtype(getattr(clip_in, "dtype", np.float64))
    bones = contact_bones(sk)
    contact = sorted({sk.index(b) for b in bones})
    legs = leg_chains(sk)
    near = sorted({b for u, _, f in legs for b in (u, f)})  # positions a window's solve reads
    turned = sorted({f for *_, f in legs} | {sk.parents[u] for u, *_ in legs if sk.parents[u] >= 0})
    spread = np.linspace(0, n - 1, UP_FRAMES).round().astype(int)
    paths = {b: np.empty((n, 3), np.float32) for b in contact}
    spread_pos = np.empty((len(spread), nb, 3), np.float32)
    spread_pose: list = [np.empty((len(spread), 3), dt), np.empty((len(spread), nb, 4), dt), None]
    stats = None
    run = ChunkedFK(sk, n, clip_in.chunk)
    legs_method = method == "legs"
    figures = leg_stream(sk)  # the legs' figures, the input's hinge on the first pass

    def chunks():
        a = 0
        for r, q, t in clip_in.arrays():
            r, q, t = r.astype(dt), q.astype(dt), None if t is None else t.astype(dt)
            yield a, r, q, t
            a += len(q)
        if a != n:  # the reader checks the row count; this guards the arrays' size
            raise ValueError(f"{clip_in.path}: read {a} frames, the file declares {n}")

    def wide(t):  # translations as the whole-clip path hands them to the leg solve
        return None if t is None else t.astype(np.float64)

    # a clip of one chunk is read once: its arrays and FK are kept for the second pass
    one = n <= clip_in.chunk
    first: list = []
    for a, r, q, t in chunks():
        b = a + len(q)
        p, w = run(as_float32(q), as_float32(r), as_float32(t), True)
        figures.add_input(figures.pick(w, p))
        if one:
            first.append((a, r, q, t, p, w))
        for bone in contact:
            paths[bone][a:b] = p[:, bone]
        if legs_method:
            stats = leg_stats(sk, q, wide(t), p, stats)
        k = np.flatnonzero((spread >= a) & (spread < b))
        spread_pos[k] = p[spread[k] - a]
        spread_pose[0][k], spread_pose[1][k] = r[spread[k] - a], q[spread[k] - a]
        if t is not None:
            if spread_pose[2] is None:
                spread_pose[2] = np.empty((len(spread), nb, 3), dt)
            spread_pose[2][k] = t[spread[k] - a]
    spread_motion = Motion(Pose(*spread_pose), fps)
    up = estimate_up(sk, spread_motion, up_axis, positions=spread_pos)
    mover = leg_mover(sk, spread_motion)
    if mover is not None and not legs_method:
        # the window edits of a rig with static bones above its moving root run on the rig
        # below it, which the whole-clip path builds: that path, on the clip read whole
        options = dict(ease=ease, tol=tol, up_axis=up_axis, method=method)
        options.update(window=window, overlap=overlap, ik_steps=ik_steps)
        return _whole(clip_in, chunks, path, options)
    positions = BoneColumns(n, nb, paths)
    lift = LIFT * up.height
    contacts = detect_contacts(
        sk, _Length(n, fps), bones, up_axis=up, positions=positions, lift_tol=lift
    )
    e = max(3, int(round(ease * fps)))
    pins = plant_pins(sk, positions, contacts, up, float(e))
    before = foot_skate(sk, positions, contacts, up.axis)
    after_cols = {b: np.empty((n, 3), np.float32) for b in contact}

    def again():
        yield from first
        if not one:
            for a, r, q, t in chunks():
                yield (a, r, q, t, *run(as_float32(q), as_float32(r), as_float32(t), True))

    if pins and not legs_method:
        edits = WindowEdits(sk, positions, pins, n, fps, window, overlap, e, up, tol, ik_steps)
        keep = (after_cols, figures)
        _edit_stream(edits, again(), path, sk, run, keep, _bvh_source(clip_in))
        after_pos = BoneColumns(n, nb, after_cols)
        r = edited(sk, None, after_pos, contacts, pins, before, up, edits)
        r = sunk(r, sk, positions, after_pos, contacts, up)
        return dataclasses.replace(r, legs=figures.figures())
    margin = window_margin(e)
    holds = Holds(sk, pins, contacts, n, e) if legs_method else None
    unreachable = 0
    before_compiles = compilations()
    kept: list[dict] = []  # the chunks read but not yet written, and the margin before them

    def window(w0: int, w1: int, key: str):
        return _span(kept, w0, w1, key)

    def solve(c: dict, r_out, q_out, t_out) -> None:
        nonlocal unreachable
        a, b = c["a"], c["b"]
        w0, w1 = max(0, a - margin), min(n, b + margin)
        trans = None if c["t"] is None else window(w0, w1, "t")
        new_root, new_legs, changed, missed = hold_plants(
            sk,
            window(w0, w1, "r"),
            window(w0, w1, "q"),
            wide(trans),
            BoneColumns(w1 - w0, nb, {bone: window(w0, w1, f"p{bone}") for bone in near}),
            BoneColumns(w1 - w0, nb, {bone: window(w0, w1, f"w{bone}") for bone in turned}),
            pins,
            contacts,
            e,
            up.axis,
            start=w0,
            frames=n,
            paths=paths,
            stats=stats,
            holds=holds,
        )
        centre = slice(a - w0, b - w0)
        unreachable += int(missed[centre].sum())
        legs_here = {bone: q[centre] for bone, q in new_legs.items()}
        apply_legs(q_out, r_out, new_root[centre], legs_here, changed[centre], 0, t_out, mover)

    with BVHWriter(path, sk, n, fps, source=_bvh_source(clip_in)) as writer:

        def flush(upto: int) -> None:
            # write every kept chunk whose window (margin frames past it) has been read
            while True:
                todo = [c for c in kept if not c["done"]]
                if not todo or (todo[0]["b"] + margin > upto and upto < n):
                    return
                c = todo[0]
                r, q, t = c["r"], c["q"], c["t"]
                if pins:  # on copies: the next chunk's window reads this one's input
                    r, q = r.copy(), q.copy()
                    t = t if t is None or mover is None else t.copy()
                    solve(c, r, q, t)
                _write(writer, run, (after_cols, figures), c["a"], r, q, t, c["fig"])
                c["done"] = True
                # the chunks no window still to come reaches
                kept[:] = [k for k in kept if k["b"] > c["b"] - margin]

        for a, r, q, t, p, w in again():
            c = {"a": a, "b": a + len(q), "r": r, "q": q, "t": t, "done": False}
            c["fig"] = figures.pick(w, p)  # the input's columns the legs' figures read
            if pins:  # what the leg solve reads (nothing is solved without pins)
                c.update({f"p{bone}": p[:, bone].copy() for bone in near})
                c.update({f"w{bone}": w[:, bone].copy() for bone in turned})
            kept.append(c)
            flush(c["b"])
        flush(n)
    if not pins:
        return untouched(None, contacts, before, up)
    compiled = int(compilations() > before_compiles)
    after_pos = BoneColumns(n, nb, after_cols)
    r = held(sk, None, after_pos, contacts, pins, before, up, tol, compiled, unreachable)
    r = sunk(r, sk, positions, after_pos, contacts, up)
    return dataclasses.replace(r, legs=figures.figures())


def _edit_stream(edits, chunks, path, sk, run, keep, source=None) -> None:
    """`method="edit"` of a streamed clip: each window edited once the chunks `(a, root,
    rotations, translations, ...)` reach its end, cross-faded with the output held back from
    the window before, and the frames before the next window's start written (with their FK
    kept for the skate after), keeping the rows of `BVHWriter`'s `source`."""
    from ..io.bvh import BVHWriter

    n = edits.n
    kept: list[dict] = []  # the input not yet written
    out: list = [0, None, None]  # output frames from out[0] on: held back for the next window

    with BVHWriter(path, sk, n, edits.fps, source=source) as writer:

        def write(upto: int) -> None:
            base = out[0]
            if upto <= base:
                return
            r, q = out[1][: upto - base], out[2][: upto - base]
            t = None if kept[0]["t"] is None else _span(kept, base, upto, "t")
            before = (_span(kept, base, upto, "fr"), _span(kept, base, upto, "fp"))
            _write(writer, run, keep, base, r, q, t, before)
            out[:] = [upto, out[1][upto - base :], out[2][upto - base :]]
            kept[:] = [c for c in kept if c["b"] > upto]

        windows = edits.windows()
        _, figures = keep
        for a, r, q, t, p, w in chunks:
            fr, fp = figures.pick(w, p)
            kept.append({"a": a, "b": a + len(q), "r": r, "q": q, "t": t, "fr": fr, "fp": fp})
            while windows and windows[0][1] <= a + len(q):
                s, stop = windows.pop(0)
                pose = Pose(
                    _span(kept, s, stop, "r"),
                    _span(kept, s, stop, "q"),
                    None if t is None else _span(kept, s, stop, "t"),
                )
                new_root, new_rot = edits.solve(s, stop, pose)
                if out[1] is None:
                    out[:] = [s, new_root, new_rot]
                else:
                    base = out[0]
                    seg = crossfade(out[1][s - base :], out[2][s - base :], new_root, new_rot)
                    out[1] = np.concatenate([out[1][: s - base], seg[0]])
                    out[2] = np.concatenate([out[2][: s - base], seg[1]])
                write(windows[0][0] if windows else n)


def _whole(clip_in, chunks, path, options: dict):
    """`cleanup_clip` of the clip read whole (with `options`), written to `path` as its
    output."""
    from ..io.bvh import BVHWriter

    parts = list(chunks())
    r = np.concatenate([p[1] for p in parts])
    q = np.concatenate([p[2] for p in parts])
    t = None if parts[0][3] is None else np.concatenate([p[3] for p in parts])
    motion = Motion(Pose(r, q, t), clip_in.fps)
    out = cleanup_clip(clip_in.skeleton, motion, **options)
    source = _bvh_source(clip_in)
    with BVHWriter(
        path, clip_in.skeleton, clip_in.num_frames, clip_in.fps, source=source
    ) as writer:
        writer.write(out.motion.pose)
    return dataclasses.replace(out, motion=None)


def _bvh_source(clip_in):
    """The `BVHChunks` a clip is streamed from, whose rows its output keeps where a frame is
    left as it was (`BVHWriter`'s `source`); None for the other formats."""
    from ..io.bvh import BVHChunks

    return clip_in if isinstance(clip_in, BVHChunks) else None


def _span(kept: list[dict], a: int, b: int, key: str):
    """Frames `a..b` of `key` from the kept chunks (dicts with their first and end frame `a`,
    `b`), joined. Only the chunks overlapping the range count: a later one's slice stop
    would count from its end."""
    here = [c for c in kept if c["a"] < b and c["b"] > a]
    parts = [c[key][max(a, c["a"]) - c["a"] : min(b, c["b"]) - c["a"]] for c in here]
    parts = [x for x in parts if x is not None and len(x)]
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _write(writer, run, keep, a: int, r, q, t, before) -> None:
    """Frames `a..` (root `r`, rotations `q`, translations `t`) written, and what `keep`
    holds of them, `(columns, figures)`: the contact bones' positions after them (for the
    skate after) and the legs' `LimbStream`, given these frames of the input (`before`, its
    `pick`ed columns) and of the output."""
    writer.write(Pose(r, q, t))
    p, w = run(as_float32(q), as_float32(r), as_float32(t), True)
    after_cols, figures = keep
    for bone, col in after_cols.items():
        col[a : a + len(q)] = p[:, bone]
    figures.add(before, figures.pick(w, p))


class _Length:
    """What `detect_contacts` reads of a motion when given its positions and an `Up`: its
    length and rate (a `Motion` would hold a pose of every frame and bone)."""

    def __init__(self, frames: int, fps: float):
        self.num_frames, self.fps = frames, fps
