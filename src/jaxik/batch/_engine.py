"""The batch engine: run one job over every clip of a library, in one process or several, with
few compilations, atomic per-clip outputs, a resumable manifest, a progress bar and a summary.

A job is what `_share` describes. The engine finds the clips, takes the output folder's lock,
clears what a stopped run left there, splits the clips between processes, skips what
`--resume` finds done, catches each clip's failure (reported by path and message, the run goes
on), stops in order on SIGTERM and SIGINT, and counts XLA compilations (JAX's own monitoring
events) so a run can show it compiled a handful of programs, not one per clip.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from .._atomic import atomic_write
from ._control import (
    OutputLock,
    Stopped,
    printable,
    remove_leftovers,
    stop_on_signals,
    timestamp,
)
from ._library import (
    SUFFIXES,
    Clip,
    Manifest,
    check_folders,
    find_clips,
    partition,
    select,
    settings_digest,
    settings_of,
)
from ._processes import spawned
from ._share import Outcome, Summary, compilations, run_share, share_name

__all__ = ["Outcome", "Summary", "run", "plan", "compilations", "distributed", "Stopped"]

# a process of a multi-host job touches its share's manifest this often, and process 0 takes
# a share untouched for `peer_timeout` seconds for a dead process's
HEARTBEAT = 2.0


def _share_files(out_dir: Path) -> list[Path]:
    return sorted({*out_dir.glob("manifest-*-of-*.json"), *out_dir.glob("manifest-*-of-*.journal")})


def _manifests(out_dir: Path, job: str) -> list[Manifest]:
    found = [Manifest(out_dir, job)]
    names = sorted({p.with_suffix(".json").name for p in _share_files(out_dir)})
    found += [Manifest(out_dir, job, n) for n in names]
    return found


def _selected(job, in_dir: Path, out_dir: Path, selection=((), ())):
    """The library's clips for `job` that the patterns `selection` keep, and those they drop
    with why."""
    found = find_clips(in_dir, getattr(job, "suffixes", SUFFIXES), exclude=out_dir)
    return select(found, *selection)


def _clips(job, in_dir: Path, out_dir: Path, selection=((), ())) -> list[Clip]:
    return _selected(job, in_dir, out_dir, selection)[0]


def plan(
    job,
    in_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    include: Sequence[str] = (),
    exclude: Sequence[str] = (),
) -> list[tuple[str, str]]:
    """What `run` with these arguments would do, without doing it: `(clip, what)` per clip
    found under `in_dir`, `what` being `"run"` (with `resume`, `"run: WHY"`: not done before,
    content or settings changed, naming the settings) or `"skip: REASON"` (left out by a
    pattern, or done before from the same content and settings with `resume`). Raises as
    `run` does."""
    in_dir, out_dir = Path(in_dir), Path(out_dir)
    check_folders(in_dir, out_dir)
    kept, dropped = _selected(job, in_dir, out_dir, (tuple(include), tuple(exclude)))
    out = [(rel, f"skip: {why}") for rel, why in dropped]
    previous = _manifests(out_dir, job.name) if resume and out_dir.exists() else []
    settings, values = settings_digest(job), settings_of(job)
    for clip in kept:
        if not resume:
            out.append((clip.rel, "run"))
        elif any(m.is_done(clip, out_dir, settings) for m in previous):
            out.append((clip.rel, "skip: done before, same content and settings"))
        else:
            why = [m.redo_reason(clip, out_dir, settings, values) for m in previous]
            known = [w for w in why if w != "not done before"]
            out.append((clip.rel, f"run: {(known or why or ['not done before'])[0]}"))
    return sorted(out)


def distributed(
    coordinator: str | None = None, processes: int | None = None, process_id: int | None = None
) -> tuple[int, int]:
    """Join a multi-process job through JAX's distributed runtime and return this process's
    `(index, count)` for `run(..., process=...)`. With no arguments the cluster environment
    JAX understands (SLURM, Open MPI, Kubernetes, cloud TPU) says who is who.

    The runtime is left as soon as that is known: the processes share nothing but the output
    folder, and a runtime kept would abort every process a minute or two after one of them
    died (its heartbeats missed), losing the index of what the others did."""
    import jax

    given = [coordinator, processes, process_id]
    if any(g is not None for g in given) and not all(g is not None for g in given):
        raise ValueError("give the coordinator, the process count and this process's id, or none")
    jax.distributed.initialize(coordinator, processes, process_id)
    who = jax.process_index(), jax.process_count()
    jax.distributed.shutdown()
    return who


# -- the run ---------------------------------------------------------------------------------


class _Bar:
    """tqdm over clips, with frames/s; silent when `enabled` is False."""

    def __init__(self, total: int, job: str, enabled: bool):
        self.bar = None
        self.frames = 0
        self.t0 = time.perf_counter()
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=f"batch {job}", unit="clip", file=sys.stderr)

    def update(self, rel: str, frames: int, status: str) -> None:
        self.frames += frames
        if self.bar is not None:
            rate = self.frames / max(time.perf_counter() - self.t0, 1e-9)
            self.bar.set_postfix_str(
                f"{rate:,.0f} frames/s, {status} {printable(rel)}", refresh=False
            )
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _stderr(text: str) -> None:
    print(f"{timestamp()} jaxik batch: {printable(text)}", file=sys.stderr, flush=True)


def run(
    job,
    in_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    jobs: int = 1,
    progress: bool = False,
    process: tuple[int, int] | None = None,
    wait: float = 3600.0,
    include: Sequence[str] = (),
    exclude: Sequence[str] = (),
    log: Callable[[str], None] | None = None,
    peer_timeout: float = 120.0,
) -> Summary:
    """Run `job` over every clip under `in_dir`, writing under `out_dir`.

    **Arguments:**
    - `job`: e.g. `jaxik.batch.FK()`.
    - `resume`: skip clips the manifest records as done from the same content and settings
      (with their outputs present); changed and failed clips are done again.
    - `jobs`: local processes (this one and `jobs - 1` spawned; each compiles for itself;
      they claim the files largest first). Spawned processes import the calling script, so
      a script passing `jobs > 1` must guard the call with `if __name__ == "__main__":`.
    - `progress`: a progress bar on stderr (clips, frames/s, ETA).
    - `process`: `(index, count)` of this process in a multi-process job started elsewhere
      (e.g. one per host with `jax.distributed`, see `distributed`); it handles only its share
      and writes its own manifest, `manifest-INDEX-of-COUNT.json`; process 0 then waits for
      every share (the output folder must be shared), merges them into `manifest.json` and
      writes `index.json` and the summary of the whole job. A share untouched for
      `peer_timeout` seconds (each process touches its own every two seconds) is a dead
      process's: what it finished is kept, the clip it held is named.
    - `wait`: how long process 0 waits for the other shares in all, in seconds.
    - `include`, `exclude`: shell patterns on each clip's path in the library (`walks/*`,
      `*_tpose.bvh`): only clips matching an `include` (all, when none is given) and no
      `exclude` run. `plan` says what a run would do, and why, without doing it.
    - `log`: called with each event worth telling as it happens (a stale lock taken over,
      leftovers removed, a process that died); default: a timestamped line on stderr.

    **Raises:** `ValueError` before any work when `out_dir` is `in_dir` or contains it (the
    outputs would be written over the inputs), or when another run holds `out_dir`'s lock
    (`jaxik-batch.lock`, naming its pid and host). Output folders of earlier runs inside the
    library are never read as clips. `Stopped` (a `KeyboardInterrupt`) on SIGTERM or SIGINT,
    after an orderly stop: the clips in flight abandoned (their outputs rolled back), the
    manifest and `index.json` written for what is done; its `summary` says what that is.

    **Returns:** a `Summary`; `out_dir/index.json` lists every clip done with its outputs
    (written by the whole job, not by one share of it).
    """
    in_dir, out_dir = Path(in_dir), Path(out_dir)
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    check_folders(in_dir, out_dir)
    selection = (tuple(include), tuple(exclude))
    clips = _clips(job, in_dir, out_dir, selection)
    out_dir.mkdir(parents=True, exist_ok=True)
    say = log or _stderr
    notes: list[str] = []

    def note(text: str) -> None:
        notes.append(text)
        say(text)

    name = "jaxik-batch.lock" if process is None else "jaxik-batch-{}-of-{}.lock".format(*process)
    lock = OutputLock(out_dir, name).acquire(job.name, note)
    start = time.perf_counter()
    try:
        with stop_on_signals() as signals:
            if process is not None:
                waits = (wait, peer_timeout)
                summary, stop = _share_of_job(
                    job, out_dir, clips, resume, process, progress, signals, waits, note
                )
            else:
                summary, stop = _local(
                    job, out_dir, clips, resume, jobs, progress, signals, note, say
                )
            if stop is None and signals.received is not None:
                stop = Stopped(signals.received)  # after the clips were done: only recorded
            summary.seconds = time.perf_counter() - start
            summary.notes = notes + [n for n in summary.notes if n not in notes]
            done = {c["clip"] for c in summary.clips}
            whole = process is None or process[0] == 0  # a summary of the whole job
            for c in clips:
                if c.rel not in done and (stop is not None or whole):
                    summary.clips.append({"clip": c.rel, "status": "not run", "messages": []})
            if stop is not None:
                summary.stopped = stop.signal
                stop.summary = summary
                raise stop
    finally:
        lock.release()
    return summary


def _local(job, out_dir, clips, resume, jobs, progress, signals, note, log):
    """The whole job in this process and `jobs - 1` spawned ones: `(summary, stop)`."""
    previous = _tidy(out_dir, job.name, resume, note)
    bar = _Bar(len(clips), job.name, progress)
    stop = None
    summary = None
    try:
        if jobs == 1:
            try:
                summary = run_share(job, out_dir, 0, 1, resume, bar.update, clips, previous)
                signals.raising = False
            except Stopped as e:
                signals.raising = False
                stop, summary = e, e.summary or summary
        else:
            got = spawned(job, out_dir, jobs, resume, bar.update, clips, previous, log, signals)
            stop = got.stop
            summary = Summary(job.name)
            for part in got.parts:
                summary.merge(part)
            summary.notes += got.notes
            _merge_local(out_dir, job.name, jobs, resume, got.lost, stop is not None, summary)
    finally:
        signals.raising = False
        bar.close()
    summary = summary or Summary(job.name)
    summary.processes = jobs
    _write_index(out_dir, job.name, clips)
    return summary, stop


def _tidy(out_dir: Path, job: str, resume: bool, note) -> list[Manifest]:
    """Under the lock, before a local run: remove the temporary files a killed run left, and
    the manifest shares of an earlier multi-process run (with `resume` folded into
    `manifest.json` first, so nothing they record is lost); returns the manifests `resume`
    compares against (none without it)."""
    removed = remove_leftovers(out_dir)
    if removed:
        note(
            f"removed {len(removed)} temporary file(s) an earlier run left "
            f"(e.g. {removed[0].relative_to(out_dir)})"
        )
    for lock in out_dir.glob("jaxik-batch-*-of-*.lock"):  # a multi-host job's, if dead
        if OutputLock(out_dir, lock.name).clear_stale():
            note(f"removed the stale lock {lock.name} of a process gone from this host")
    stale = _share_files(out_dir)
    previous: list[Manifest] = []
    if resume:
        folded = Manifest(out_dir, job)
        folded.merge(_manifests(out_dir, job)[1:])
        if stale:
            folded.save()
        previous = [folded]
    for p in stale:
        p.unlink(missing_ok=True)
    if stale:
        kept = "; what they record is kept in manifest.json" if resume else ""
        note(f"removed {len(stale)} manifest share file(s) of an earlier run{kept}")
    return previous


def _merge_local(out_dir, job, jobs, resume, lost, stopping, summary) -> None:
    """Merge the local processes' shares into `manifest.json` and remove them. A clip a dead
    process held is failed (named with what ended the process), or abandoned when the run was
    stopped (not recorded: `--resume` does it)."""
    merged = Manifest(out_dir, job)
    if not resume:
        merged.entries = {}
    shares = [Manifest(out_dir, job, share_name(k, jobs)) for k in range(jobs)]
    merged.merge(shares)
    for rel, k, cause in lost:
        message = f"abandoned: process {k} {cause}"
        if stopping:
            if not any(c["clip"] == rel for c in summary.clips):  # its process said so
                summary.clips.append({"clip": rel, "status": "abandoned", "messages": [message]})
            continue
        summary.failed.append((rel, message))
        summary.clips.append({"clip": rel, "status": "failed", "frames": 0, "messages": [message]})
        merged.entries[rel] = {"digest": None, "status": "failed", "message": message}
    merged.complete = not stopping and all(s.complete for s in shares)
    merged.save()
    for k in range(jobs):
        share = out_dir / share_name(k, jobs)
        share.unlink(missing_ok=True)
        share.with_suffix(".journal").unlink(missing_ok=True)


def _share_of_job(job, out_dir, clips, resume, process, progress, signals, waits, note):
    """This process's share of a multi-host job (`process`: index, count): `(summary,
    stop)`, the whole job's summary on process 0."""
    index, count = process
    mine = partition(clips, index, count)
    previous = _manifests(out_dir, job.name) if resume else []
    bar = _Bar(len(mine), job.name, progress)
    beating = threading.Event()
    share = out_dir / share_name(index, count)

    def beat():  # the share's mtime says this process is alive
        while not beating.wait(HEARTBEAT):
            try:
                os.utime(share)
            except OSError:
                pass

    heart = threading.Thread(target=beat, name="jaxik-batch-heartbeat", daemon=True)
    heart.start()
    stop = None
    try:
        summary = run_share(
            job, out_dir, index, count, resume, bar.update, mine, previous, journal_starts=True
        )
        signals.raising = False
    except Stopped as e:
        signals.raising = False
        stop, summary = e, e.summary or Summary(job.name)
    finally:
        signals.raising = False
        beating.set()
        bar.close()
    summary.processes = 1
    if index == 0 and count > 1 and stop is None:
        summary = _gather(out_dir, job.name, count, waits, note, summary)
        _write_index(out_dir, job.name, clips)
    return summary, stop


def _gather(out_dir: Path, job: str, count: int, waits, note, own: Summary) -> Summary:
    """Merge the `count` processes' manifest shares into `manifest.json` once every share is
    complete, or its process dead (its share untouched for `peer_timeout` seconds, or `wait`
    seconds in all gone by), then remove the shares; returns the whole job's summary."""
    wait, peer_timeout = waits
    names = [share_name(k, count) for k in range(count)]
    deadline = time.monotonic() + wait
    seen: dict[str, tuple] = {}
    dead: dict[str, str] = {}
    while True:
        shares = [Manifest(out_dir, job, n) for n in names]
        waiting = []
        for n, m in zip(names, shares, strict=True):
            if m.complete or n in dead:
                continue
            try:
                mark = (out_dir / n).stat().st_mtime_ns
            except OSError:
                mark = None
            now = time.monotonic()
            if n not in seen or seen[n][0] != mark:
                seen[n] = (mark, now)
            elif now - seen[n][1] > peer_timeout:
                dead[n] = f"has not been heard of for {peer_timeout:.0f} s"
            if now > deadline and n not in dead:
                dead[n] = f"did not finish within {wait:.0f} s"
            if n not in dead:
                waiting.append(n)
        if not waiting:
            break
        time.sleep(0.5)
    summary = Summary(job)
    merged = Manifest(out_dir, job)
    merged.entries = {}
    merged.merge(shares)
    for k, (n, m) in enumerate(zip(names, shares, strict=True)):
        if n in dead:
            held = f"; the clip it held, {m.held}, is not done" if m.held else ""
            note(f"process {k} of {count} {dead[n]}: taken for dead{held}")
            if m.held:
                message = f"abandoned: process {k} {dead[n]}"
                summary.failed.append((m.held, message))
                merged.entries[m.held] = {"digest": None, "status": "failed", "message": message}
            summary.merge(_from_entries(job, m))
        elif k == 0:
            summary.merge(own)
        else:
            summary.merge(_summary_of(job, m))
    merged.complete = not dead
    merged.save()
    for n in names:
        (out_dir / n).unlink(missing_ok=True)
        (out_dir / n).with_suffix(".journal").unlink(missing_ok=True)
    summary.processes = count
    return summary


def _summary_of(job: str, share: Manifest) -> Summary:
    """A finished share's summary, as its process saved it."""
    data = dict(share.summary or {})
    fields = {f.name for f in dataclasses.fields(Summary)}
    s = Summary(**{k: v for k, v in data.items() if k in fields})
    s.failed = [tuple(x) for x in s.failed]
    s.flagged = [tuple(x) for x in s.flagged]
    return s


def _from_entries(job: str, share: Manifest) -> Summary:
    """What a dead process's share records, as a summary (its clips done and failed)."""
    s = Summary(job)
    for rel, e in sorted(share.entries.items()):
        if e.get("status") == "done":
            s.done += 1
            s.frames += int(e.get("frames", 0))
            s.flagged += [(rel, p) for p in e.get("problems", ())]
            status = "short" if e.get("problems") else "done"
            s.clips.append({"clip": rel, "status": status, "frames": e.get("frames", 0)})
        else:
            s.failed.append((rel, e.get("message", "failed")))
            s.clips.append({"clip": rel, "status": "failed", "messages": [e.get("message", "")]})
    return s


def _write_index(out_dir: Path, job: str, clips: Sequence[Clip]) -> None:
    manifest = Manifest(out_dir, job)
    present = {c.rel for c in clips}
    hidden = ("digest", "status", "settings", "metrics")
    done = [
        {"clip": rel, **{k: v for k, v in e.items() if k not in hidden}}
        for rel, e in sorted(manifest.entries.items())
        if e.get("status") == "done" and rel in present
    ]
    index = {"job": job, "clips": done}
    atomic_write(out_dir / "index.json", json.dumps(index, indent=1).encode(), "index")
