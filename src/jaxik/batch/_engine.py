"""The batch engine: run one job over every clip of a library, in one process or several, with
few compilations, atomic per-clip outputs, a resumable manifest, a progress bar and a summary.

A job is an object with a `name`, `run_clip(data, clip, out_dir) -> Outcome` and
optionally `programs()` (how many of its own programs this process has compiled),
`suffixes` (the files it reads; default `.bvh .ikf .gltf .glb`), `load(clip)` (what
`run_clip` receives; default the clip's `jaxik.io.load_character`) and `settings()` (what
its outputs depend on besides the input: a resumed run redoes clips done with others). The
engine finds the clips, splits them between processes, skips what `--resume` finds done,
catches each clip's failure (reported by path and message, the run goes on), and counts XLA
compilations (JAX's own monitoring events) so a run can show it compiled a handful of
programs, not one per clip.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from queue import Empty

from .._atomic import atomic_write
from ._library import (
    MANIFEST,
    SUFFIXES,
    Clip,
    Manifest,
    check_folders,
    find_clips,
    partition,
    select,
    settings_digest,
)

__all__ = ["Outcome", "Summary", "run", "plan", "compilations", "distributed"]


@dataclasses.dataclass
class Outcome:
    """What a job did with one clip: files written (relative to the output folder), frames
    processed, and figures for the summary (summed over clips, e.g. skate before/after)."""

    outputs: list[str]
    frames: int
    metrics: dict[str, float] = dataclasses.field(default_factory=dict)
    info: dict = dataclasses.field(default_factory=dict)  # kept in the manifest and index
    # what falls short of the job's quality thresholds (an edit that did not converge, frames
    # off their targets): the outputs are written, but the run exits non-zero
    problems: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class Summary:
    """The end of a run: clips done, failed (path and message) and skipped, frames, seconds,
    compilations, and the jobs' figures (summed over clips; those named `max ...` take the
    largest). `flagged`: clips done whose results fall short of the job's thresholds (path
    and what), written but counted against the run, as failures are (`ok`)."""

    job: str
    done: int = 0
    failed: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    skipped: int = 0
    frames: int = 0
    seconds: float = 0.0
    compilations: int = 0
    programs: int = 0
    processes: int = 1
    metrics: dict[str, float] = dataclasses.field(default_factory=dict)
    flagged: list[tuple[str, str]] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No clip failed or fell short: what a run's exit status says."""
        return not self.failed and not self.flagged

    def merge(self, other: Summary) -> None:
        self.done += other.done
        self.failed += other.failed
        self.flagged += other.flagged
        self.skipped += other.skipped
        self.frames += other.frames
        self.compilations += other.compilations
        self.programs += other.programs
        for k, v in other.metrics.items():
            if k in self.metrics and k.startswith("max "):
                self.metrics[k] = max(self.metrics[k], v)
            else:
                self.metrics[k] = self.metrics.get(k, 0.0) + v

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def text(self) -> str:
        lines = [
            f"jaxik batch {self.job}: {self.done} done, {len(self.failed)} failed, "
            f"{self.skipped} skipped (already done); {self.frames:,} frames in "
            f"{self.seconds:.1f} s ({self.frames_per_second:,.0f} frames/s, "
            f"{self.processes} process{'es' if self.processes > 1 else ''}); "
            f"{self.programs} job program{'s' if self.programs != 1 else ''} compiled "
            f"({self.compilations} XLA compilations in all, with file reading's small ones)"
        ]
        for k, v in sorted(self.metrics.items()):
            lines.append(f"  {k}: {v:.6g}")
        if self.flagged:
            lines.append(f"  {len(self.flagged)} done but short of the thresholds:")
        for rel, message in self.flagged:
            lines.append(f"  short: {rel}: {message}")
        for rel, message in self.failed:
            lines.append(f"  failed: {rel}: {message}")
        return "\n".join(lines)


# -- compilation count ---------------------------------------------------------------------

_COMPILES = [0]
_LISTENING = [False]


def _listen() -> None:
    if _LISTENING[0]:
        return
    import jax

    def on_event(event: str, duration: float, **kwargs) -> None:
        # JAX times a program it loads from the persistent cache as a backend compile too,
        # after its cache-retrieval event: each retrieval takes one compile back
        if event == "/jax/core/compile/backend_compile_duration":
            _COMPILES[0] += 1
        elif event == "/jax/compilation_cache/cache_retrieval_time_sec":
            _COMPILES[0] -= 1

    jax.monitoring.register_event_duration_secs_listener(on_event)
    _LISTENING[0] = True


def compilations() -> int:
    """XLA backend compilations in this process since the engine first ran (persistent-cache
    hits do not count)."""
    _listen()
    return _COMPILES[0]


# -- one process -----------------------------------------------------------------------------


def _manifests(out_dir: Path, job: str) -> list[Manifest]:
    found = [Manifest(out_dir, job)]
    for p in sorted(out_dir.glob("manifest-*.json")):
        found.append(Manifest(out_dir, job, p.name))
    return found


def _load(job, clip: Clip):
    if hasattr(job, "load"):
        return job.load(clip)
    from ..io import load_character

    return load_character(clip.path)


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
    found under `in_dir`, `what` being `"run"` or `"skip: REASON"` (left out by a pattern, or
    done before from the same content and settings with `resume`). Raises as `run` does."""
    in_dir, out_dir = Path(in_dir), Path(out_dir)
    check_folders(in_dir, out_dir)
    kept, dropped = _selected(job, in_dir, out_dir, (tuple(include), tuple(exclude)))
    out = [(rel, f"skip: {why}") for rel, why in dropped]
    previous = _manifests(out_dir, job.name) if resume and out_dir.exists() else []
    settings = settings_digest(job)
    for clip in kept:
        done = any(m.is_done(clip, out_dir, settings) for m in previous)
        out.append((clip.rel, "skip: done before, same content and settings" if done else "run"))
    return sorted(out)


def _one_process(
    job,
    in_dir: Path,
    out_dir: Path,
    index: int,
    count: int,
    resume: bool,
    report: Callable[[str, int, str], None] | None,
    claim: Callable[[], Clip | None] | None = None,
    previous: list[Manifest] | None = None,
    selection=((), ()),
) -> Summary:
    """Run `job` over this process's share of the library: the clips `claim` hands out (the
    next clip, `None` when none is left; local processes share one count, so a process that
    started late or got short clips takes more), else its fixed `partition`. `previous`: the
    manifests `--resume` compares against, read once before any process started writing."""
    start = time.perf_counter()
    before = compilations()
    programs = job.programs() if hasattr(job, "programs") else 0
    if claim is None:
        clips = partition(_clips(job, in_dir, out_dir, selection), index, count)
    else:
        clips = iter(claim, None)
    name = MANIFEST if count == 1 else f"manifest-{index}-of-{count}.json"
    if previous is None:
        previous = _manifests(out_dir, job.name) if resume else []
    mine = Manifest(out_dir, job.name, name)
    if not resume or claim is not None:
        # a share of claimed clips records only what it does now: a clip another process
        # did last time (in a share file an interrupted run left) must not override it
        mine.entries = {}
    # written at once, so a share an earlier run completed no longer says it is complete
    mine.complete = False
    mine.save()
    summary = Summary(job.name)
    settings = settings_digest(job)
    try:
        for clip in clips:
            _one_clip(job, clip, out_dir, settings, previous, mine, summary, report)
        mine.complete = True
        mine.save()
    finally:
        mine.close()
    summary.compilations = compilations() - before
    if hasattr(job, "programs"):
        summary.programs = job.programs() - programs
    summary.seconds = time.perf_counter() - start
    return summary


def _one_clip(job, clip, out_dir, settings, previous, mine, summary, report) -> None:
    """Do one clip (or skip it, done before), recording it in `mine` and `summary`."""
    done = next((m for m in previous if m.is_done(clip, out_dir, settings)), None)
    if done is not None:
        mine.keep(clip.rel, done.entries[clip.rel])
        summary.skipped += 1
        for problem in done.entries[clip.rel].get("problems", ()):
            summary.flagged.append((clip.rel, problem))  # still short: still counted
        if report:
            report(clip.rel, 0, "skipped")
        return
    t0 = time.perf_counter()
    try:
        outcome = job.run_clip(_load(job, clip), clip, out_dir)
    except KeyboardInterrupt:
        raise
    except Exception as e:  # one bad clip never stops the run
        message = str(e) or type(e).__name__
        if clip.rel not in message and str(clip.path) not in message:
            message = f"{type(e).__name__}: {message}"
        summary.failed.append((clip.rel, message))
        mine.record(clip, status="failed", message=message)
        if report:
            report(clip.rel, 0, "failed")
        return
    flagged = [(clip.rel, p) for p in outcome.problems]
    summary.merge(
        Summary(job.name, done=1, frames=outcome.frames, metrics=outcome.metrics, flagged=flagged)
    )
    mine.record(
        clip,
        status="done",
        settings=settings,
        outputs=outcome.outputs,
        frames=outcome.frames,
        seconds=round(time.perf_counter() - t0, 4),
        **({"problems": list(outcome.problems)} if outcome.problems else {}),
        **outcome.info,
    )
    if report:
        report(clip.rel, outcome.frames, "done")


# A spawned process's end of the run: the clips in claiming order, the shared count of clips
# claimed so far and the progress queue, set by `_attach` when the process starts (they can
# only be handed over then, not with each task)
_SHARED: dict = {}


def _claimer(clips: Sequence[Clip], claimed) -> Callable[[], Clip | None]:
    """The next clip no process has claimed yet (`claimed`: a shared count), `None` when none
    is left."""

    def claim():
        with claimed.get_lock():
            k = claimed.value
            claimed.value = k + 1
        return clips[k] if k < len(clips) else None

    return claim


def _attach(clips, claimed, queue) -> None:
    _SHARED.update(clips=clips, claimed=claimed, queue=queue)


def _worker(job, in_dir, out_dir, index, count, resume, x64, previous):
    """A spawned process: clips claimed from the shared count, progress through the queue,
    closed by a `None` (after its last report, which the queue keeps in order); it computes in
    the precision the parent does (`jax_enable_x64`), so every share is done alike."""
    queue = _SHARED["queue"]
    try:
        if x64:
            import jax

            jax.config.update("jax_enable_x64", True)

        def report(rel, frames, status):
            queue.put((rel, frames, status))

        claim = _claimer(_SHARED["clips"], _SHARED["claimed"])
        return _one_process(job, in_dir, out_dir, index, count, resume, report, claim, previous)
    finally:
        queue.put(None)


def distributed(
    coordinator: str | None = None, processes: int | None = None, process_id: int | None = None
) -> tuple[int, int]:
    """Join a multi-process job through JAX's distributed runtime and return this process's
    `(index, count)` for `run(..., process=...)`. With no arguments the cluster environment
    JAX understands (SLURM, Open MPI, Kubernetes, cloud TPU) says who is who."""
    import jax

    given = [coordinator, processes, process_id]
    if any(g is not None for g in given) and not all(g is not None for g in given):
        raise ValueError("give the coordinator, the process count and this process's id, or none")
    jax.distributed.initialize(coordinator, processes, process_id)
    return jax.process_index(), jax.process_count()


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
            self.bar.set_postfix_str(f"{rate:,.0f} frames/s, {status} {rel}", refresh=False)
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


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
) -> Summary:
    """Run `job` over every clip under `in_dir`, writing under `out_dir`.

    **Arguments:**
    - `job`: e.g. `jaxik.batch.FK()`.
    - `resume`: skip clips the manifest records as done from the same content (with their
      outputs present); changed and failed clips are done again.
    - `jobs`: local processes (this one and `jobs - 1` spawned; each compiles for itself;
      they claim the files largest first). Spawned processes import the calling script, so
      a script passing `jobs > 1` must guard the call with `if __name__ == "__main__":`.
    - `progress`: a progress bar on stderr (clips, frames/s, ETA).
    - `process`: `(index, count)` of this process in a multi-process job started elsewhere
      (e.g. one per host with `jax.distributed`, see `distributed`); it handles only its share
      and writes its own manifest, `manifest-INDEX-of-COUNT.json`; process 0 then waits for
      every share (the output folder must be shared), merges them into `manifest.json` and
      writes `index.json`. `None`: this run is the whole job.
    - `wait`: how long process 0 waits for the other shares, in seconds.
    - `include`, `exclude`: shell patterns on each clip's path in the library (`walks/*`,
      `*_tpose.bvh`): only clips matching an `include` (all, when none is given) and no
      `exclude` run. `plan` says what a run would do, and why, without doing it.

    **Raises:** `ValueError` before any work when `out_dir` is `in_dir` or contains it (the
    outputs would be written over the inputs). Output folders of earlier runs inside the
    library (they hold a manifest) are never read as clips.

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
    start = time.perf_counter()
    if process is not None:
        index, count = process
        bar = _Bar(len(partition(clips, index, count)), job.name, progress)
        try:
            summary = _one_process(
                job, in_dir, out_dir, index, count, resume, bar.update, selection=selection
            )
        finally:
            bar.close()
        summary.processes = 1
        if index == 0:
            _gather(out_dir, job.name, count, wait)
            _write_index(out_dir, job.name, clips)
        return summary
    bar = _Bar(len(clips), job.name, progress)
    try:
        if jobs == 1:
            summary = _one_process(
                job, in_dir, out_dir, 0, 1, resume, bar.update, selection=selection
            )
        else:
            summary = _spawned(job, in_dir, out_dir, jobs, resume, bar, clips)
    finally:
        bar.close()
    summary.processes = jobs
    summary.seconds = time.perf_counter() - start
    _write_index(out_dir, job.name, clips)
    return summary


_BROKEN = (
    "a spawned batch process stopped before finishing its share ({error}); a script that calls "
    'jaxik.batch.run(..., jobs=N) must do so under `if __name__ == "__main__":` and be run '
    "from a file, since the processes are spawned and import it"
)


def _spawned(job, in_dir, out_dir, jobs, resume, bar, clips) -> Summary:
    """`jobs` processes: this one and `jobs - 1` spawned ones claim clips largest first (this
    one starts at once, the others after importing JAX, about 2 s); a thread passes their
    progress to the bar. The manifests `--resume` compares against are read here once, before
    any process writes its share.

    The claims are a count in shared memory and the progress a pipe, handed to the processes
    as they start: no server process, which would import jaxik (and JAX) to unpickle the
    clips and hold up the start by as long. A spawned share that fails (its error, or a
    `RuntimeError` for a process that died: it could not start, or was killed) stops this
    share at its next claim; when this share fails or is interrupted, the count is run out,
    so the others stop after the clip they are on."""
    import threading
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    import jax

    x64 = bool(jax.config.jax_enable_x64)
    previous = _manifests(out_dir, job.name) if resume else []
    ctx = multiprocessing.get_context("spawn")
    order = sorted(clips, key=lambda c: (-c.size, c.rel))
    claimed, queue = ctx.Value("q", 0), ctx.Queue()
    lock, abort, failed = threading.Lock(), threading.Event(), []

    def update(*args):
        with lock:
            bar.update(*args)

    def drain():
        ended = 0
        while ended < jobs - 1 and not abort.is_set():
            try:
                item = queue.get(timeout=0.2)
            except Empty:
                continue
            except (EOFError, OSError):  # the pipe went away (interrupted)
                return
            if item is None:
                ended += 1
            else:
                update(*item)

    def ended(future) -> None:
        if not future.cancelled() and future.exception() is not None:
            failed.append(future.exception())
            abort.set()

    next_clip = _claimer(order, claimed)

    def claim():
        if failed:  # another share failed: this one stops too, with its error
            error = failed[0]
            if isinstance(error, BrokenProcessPool):
                raise RuntimeError(_BROKEN.format(error=error))
            raise error
        return next_clip()

    pool = ProcessPoolExecutor(
        jobs - 1, mp_context=ctx, initializer=_attach, initargs=(order, claimed, queue)
    )
    reader = threading.Thread(target=drain, daemon=True)
    try:
        shares = [
            pool.submit(_worker, job, in_dir, out_dir, k, jobs, resume, x64, previous)
            for k in range(1, jobs)
        ]
        for share in shares:
            share.add_done_callback(ended)
        reader.start()
        own = _one_process(job, in_dir, out_dir, 0, jobs, resume, update, claim, previous)
        try:
            parts = [own, *(share.result() for share in shares)]
        except BrokenProcessPool as e:
            raise RuntimeError(_BROKEN.format(error=e)) from None
    except BaseException:
        abort.set()
        with claimed.get_lock():  # nothing left to claim: the others stop after this clip
            claimed.value = len(order)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        if reader.is_alive():
            reader.join()
        queue.close()
        queue.join_thread()
    summary = Summary(job.name)
    for part in parts:
        summary.merge(part)
    _gather(out_dir, job.name, jobs, 0.0)
    return summary


def _gather(out_dir: Path, job: str, count: int, wait: float) -> None:
    """Merge the `count` processes' manifest shares into `manifest.json` once every share is
    complete (polling up to `wait` seconds), then remove the shares."""
    if count == 1:
        return  # a single process writes manifest.json itself
    names = [f"manifest-{k}-of-{count}.json" for k in range(count)]
    deadline = time.monotonic() + wait
    while True:
        shares = [Manifest(out_dir, job, n) for n in names]
        missing = [n for n, m in zip(names, shares, strict=True) if not m.complete]
        if not missing:
            break
        if time.monotonic() > deadline:
            raise TimeoutError(
                f"{out_dir}: shares {', '.join(missing)} did not finish within {wait:.0f} s; "
                "rerun with --resume to finish them"
            )
        time.sleep(0.5)
    merged = Manifest(out_dir, job)
    merged.entries = {}
    merged.merge(shares)
    merged.complete = True
    merged.save()
    for n in names:
        (out_dir / n).unlink()


def _write_index(out_dir: Path, job: str, clips: Sequence[Clip]) -> None:
    manifest = Manifest(out_dir, job)
    present = {c.rel for c in clips}
    done = [
        {"clip": rel, **{k: v for k, v in e.items() if k not in ("digest", "status", "settings")}}
        for rel, e in sorted(manifest.entries.items())
        if e.get("status") == "done" and rel in present
    ]
    index = {"job": job, "clips": done}
    atomic_write(out_dir / "index.json", json.dumps(index, indent=1).encode(), "index")
