"""One process's share of a batch run: its clips done one by one (or skipped, done before),
each failure caught and named, each clip hashed as its job reads it, recorded in the share's
manifest as it finishes; and what a run reports (`Outcome` per clip, `Summary` per run).

A job is an object with a `name`, `run_clip(data, clip, out_dir) -> Outcome` and
optionally `programs()` (how many of its own programs this process has compiled),
`suffixes` (the files it reads; default `.bvh .ikf .gltf .glb`), `load(clip)` (what
`run_clip` receives; default the clip's `jaxik.io.load_character`), `settings()` (what
its outputs depend on besides the input: a resumed run redoes clips done with others) and
`hashes_what_it_reads` (true: its `load` sets the clip's `fingerprint` from what it reads,
`Clip.read`; otherwise the engine hashes the file just before `load`).
"""

from __future__ import annotations

import dataclasses
import functools
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from .._atomic import sync, unsynced
from .._cache import CompileNotice
from ._control import Stopped, printable, timestamp
from ._library import MANIFEST, Clip, Manifest, settings_digest, settings_of

__all__ = ["Outcome", "Summary", "compilations", "run_share", "share_name"]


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
    and what), written but counted against the run, as failures are (`ok`).

    `clips` has one record per clip of the run (`clip`, `status`: done, short, failed,
    skipped, abandoned or not run; `frames`, `seconds`, `figures`, `messages`, `outputs`):
    what `--report` and `--junit` list. `notes`: what the run did besides the clips (a stale
    lock taken over, leftovers removed, a process that died and of what). `stopped`: the
    signal that stopped the run, `None` when it ran to the end."""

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
    clips: list[dict] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)
    stopped: int | None = None

    @property
    def ok(self) -> bool:
        """No clip failed, fell short or was left undone and the run was not stopped: what its
        exit status says."""
        undone = any(c["status"] in ("abandoned", "not run") for c in self.clips)
        return not self.failed and not self.flagged and self.stopped is None and not undone

    def merge(self, other: Summary) -> None:
        self.done += other.done
        self.failed += other.failed
        self.flagged += other.flagged
        self.skipped += other.skipped
        self.frames += other.frames
        self.compilations += other.compilations
        self.programs += other.programs
        self.clips += other.clips
        self.notes += [n for n in other.notes if n not in self.notes]
        for k, v in other.metrics.items():
            if k in self.metrics and k.startswith("max "):
                self.metrics[k] = max(self.metrics[k], v)
            else:
                self.metrics[k] = self.metrics.get(k, 0.0) + v

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def text(self) -> str:
        """The summary as lines of text; file names that are not UTF-8 are escaped
        (`printable`), so printing it never fails."""
        head = f"jaxik batch {self.job}"
        if self.stopped is not None:
            head += f" (stopped by {signal.Signals(self.stopped).name})"
        lines = [
            f"{head}: {self.done} done, {len(self.failed)} failed, "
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
        left = [c["clip"] for c in self.clips if c["status"] in ("abandoned", "not run")]
        if left:
            lines.append(f"  {len(left)} not done (run again with --resume to do them)")
        for note in self.notes:
            lines.append(f"  note: {note}")
        return "\n".join(printable(line) for line in lines)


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


# -- one share -------------------------------------------------------------------------------


class _Recorder:
    """The share's manifest lines, written in order on a thread of their own: a clip's outputs
    (written by `atomic_file` without an fsync each, `unsynced`) and their folders are synced
    to disk first, so that a crash of the machine never leaves a clip recorded whose output
    is not on disk, and the clips that follow are computed meanwhile rather than waiting on
    each file's fsync. A line is written within milliseconds of its clip's end."""

    def __init__(self):
        self._queue: queue.Queue = queue.Queue()
        self._error: BaseException | None = None
        self._drop = False
        self.held = None  # the clip's line to put, from its summary's record to its put
        self._thread = threading.Thread(target=self._work, name="jaxik-batch-record", daemon=True)
        self._thread.start()

    def put(self, paths: Sequence[Path], record: Callable[[], None], failed=None) -> None:
        """Run `record()` once `paths` are on disk; `failed(message)` instead if they cannot
        be synced."""
        self._queue.put((list(paths), record, failed))
        self.held = None  # after the put: a stop between the two journals the line twice

    def settle(self, summary: Summary, current: str) -> bool:
        """After a stop during clip `current`: True when the summary already has its record
        (the stop came as it ended), its line then put if it was not yet."""
        if not summary.clips or summary.clips[-1]["clip"] != current:
            return False
        if self.held is not None:
            self.put(*self.held)
        return True

    def _work(self) -> None:
        while (item := self._queue.get()) is not None:
            paths, record, failed = item
            if self._drop or self._error is not None:
                continue
            try:
                try:
                    sync(paths)
                except OSError as e:
                    if failed is None:
                        raise
                    failed(f"{e.filename}: cannot be synced to disk: {e.strerror}")
                    continue
                record()
            except BaseException as e:  # re-raised by close(), on the share's thread
                self._error = e

    def close(self, drop: bool = False) -> None:
        """Wait for every line put so far (`drop`: write no more of them).

        **Raises:** what writing a line raised."""
        self._drop = self._drop or drop
        self._queue.put(None)
        self._thread.join()
        if self._error is not None:
            error, self._error = self._error, None
            raise error


# a clip whose programs take this long to compile says so (its rig's first, as a rule: the
# others reuse them), checked this often; a clip that compiles nothing stays silent
NOTICE_AFTER = 1.0
NOTICE_TICK = 1.0


def _say(line: str) -> None:
    print(f"{timestamp()} jaxik batch: {printable(line)}", file=sys.stderr, flush=True)


class _CompileWatch:
    """What `jaxik._cache.CompileNotice` says, for each clip of a share: a timestamped line on
    stderr once XLA has compiled for `NOTICE_AFTER` seconds during the clip ("compiling the fk
    programs for walks/a.bvh (first time; cached for next time) ..."), and one with the time
    when the clip is done; a program loaded from the persistent cache says nothing.

    One thread watches every clip of the share, waking once every `NOTICE_TICK` seconds: a
    notice's own thread per clip, or a wake-up per clip, costs more than a short clip's FK
    on a loaded machine (each hands the interpreter's lock over)."""

    def __init__(self):
        from .._cache import install

        install()
        self._lock = threading.Lock()
        self._current: list | None = None  # [what, compile seconds, programs, said]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def begin(self, job, clip: Clip) -> None:
        with self._lock:
            self._current = [f"the {job.name} programs for {clip.rel}", *_compiling(), False]
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._watch, name="jaxik-batch-compiling", daemon=True
            )
            self._thread.start()

    def end(self) -> None:
        with self._lock:
            now, self._current = self._current, None
            if now is not None and now[3]:
                busy, compiled = _compiling()
                n = compiled - now[2]
                programs = f", {n} programs" if n > 1 else ""
                _say(f"compiled {now[0]} in {busy - now[1]:.1f} s{programs}")

    def _watch(self) -> None:
        while not self._stop.wait(NOTICE_TICK):
            with self._lock:
                now = self._current
                if now is None or now[3] or _compiling()[0] - now[1] < NOTICE_AFTER:
                    continue
                now[3] = True
                _say(f"{CompileNotice(now[0]).text()} ...")

    def close(self) -> None:
        self._stop.set()


def _compiling() -> tuple[float, int]:
    """Seconds XLA has compiled in this process (the compile under way counted to now) and
    the programs it compiled, as `CompileNotice` counts them."""
    from .._cache import compilations as programs_compiled
    from .._cache import compile_seconds

    return compile_seconds(), programs_compiled()


def share_name(index: int, count: int) -> str:
    """The manifest of process `index` of `count` (`manifest.json` for a run of one)."""
    return MANIFEST if count == 1 else f"manifest-{index}-of-{count}.json"


def _load(job, clip: Clip):
    if hasattr(job, "load"):
        return job.load(clip)
    from ..io import load_character

    return load_character(clip.path)


def run_share(
    job,
    out_dir: Path,
    index: int,
    count: int,
    resume: bool,
    report: Callable[[str, int, str], None] | None,
    clips: Iterable[Clip],
    previous: Sequence[Manifest],
    *,
    fresh: bool = False,
    started: Callable[[str], None] | None = None,
    writable: Callable[[], bool] | None = None,
    journal_starts: bool = False,
) -> Summary:
    """Run `job` over `clips` (a list, or an iterator over the clips claimed from a count
    the local processes share) as process `index` of `count`, recording them in its manifest
    (`share_name`). `previous`: the manifests `--resume` compares against, read once before
    any process started writing; `fresh`: this share records only what it does now (a share
    of claimed clips, or a run without `resume`). `started(rel)` is told each clip as it
    starts, `report(rel, frames, status)` as it ends. `writable()` false: the run this
    share belongs to is gone (a worker whose parent was killed), and a stop writes nothing.
    `journal_starts`: each clip's start is journalled too, so that a share that dies says
    what it held (a process of a multi-host job, watched only through its files); a finished
    share keeps its summary in its manifest for the process that merges them.

    **Raises:** `Stopped` (SIGTERM, SIGINT; a `KeyboardInterrupt` becomes one) with the
    summary of what was done before it, after saving the share's manifest (not complete)."""
    start = time.perf_counter()
    before = compilations()
    programs = job.programs() if hasattr(job, "programs") else 0
    mine = Manifest(out_dir, job.name, share_name(index, count))
    if fresh or not resume:
        mine.entries = {}
    # written at once, so a share an earlier run completed no longer says it is complete
    mine.complete = False
    settings, values = settings_digest(job), settings_of(job)
    mine.note_settings(settings, values)
    mine.save()
    summary = Summary(job.name)

    def finish() -> Summary:
        summary.compilations = compilations() - before
        if hasattr(job, "programs"):
            summary.programs = job.programs() - programs
        summary.seconds = time.perf_counter() - start
        return summary

    recorder = _Recorder()
    notices = _CompileWatch()
    if journal_starts:
        told = started

        def started(rel: str) -> None:
            recorder.put((), lambda: mine.begin(rel))
            if told:
                told(rel)

    current = None  # the clip in progress, abandoned if the run stops
    try:
        for clip in clips:
            current = clip.rel
            given = (settings, previous, index)
            _one_clip(
                job, clip, out_dir, given, (mine, recorder, notices), summary, report, started
            )
            current = None
        recorder.close()
        mine.complete = True
        if count > 1:
            mine.summary = dataclasses.asdict(finish())
        mine.save()
    except KeyboardInterrupt as e:
        keep = writable is None or writable()
        if current is not None and recorder.settle(summary, current):
            current = None  # done (or failed) as the stop came, not abandoned
        recorder.close(drop=not keep)
        if keep:
            mine.save()  # what is done, not complete: a consistent manifest for --resume
        stop = e if isinstance(e, Stopped) else Stopped(signal.SIGINT)
        if current is not None:
            message = f"abandoned: {stop} while it ran"
            _record(summary, current, "abandoned", messages=[message], process=index)
        stop.summary = finish()
        stop.summary.stopped = stop.signal
        raise stop from None
    finally:
        # after an error, the clips still waiting for their sync go unrecorded (done again)
        recorder.close(drop=True)
        notices.close()
        mine.close()
    return finish()


def _record(summary: Summary, clip: str, status: str, **fields) -> None:
    summary.clips.append({"clip": clip, "status": status, **fields})


def _one_clip(job, clip, out_dir, given, mine, summary, report, started) -> None:
    """Do one clip (or skip it, done before), recording it in `mine` and `summary`. The clip's
    hash is of the file its job is about to read; a file that changed by the time the job
    ends (replaced, rewritten) is done again from what it is then, so the manifest never
    pairs an output with the hash of other content."""
    settings, previous, index = given
    mine, recorder, notices = mine
    done = next((m for m in previous if m.is_done(clip, out_dir, settings)), None)
    if done is not None:
        entry = done.entries[clip.rel]
        recorder.put((), lambda: mine.keep(clip.rel, entry))
        summary.skipped += 1
        problems = list(entry.get("problems", ()))
        for problem in problems:
            summary.flagged.append((clip.rel, problem))  # still short: still counted
        _record(
            summary,
            clip.rel,
            "skipped",
            frames=entry.get("frames", 0),
            figures=entry.get("metrics", {}),
            process=index,
            messages=["done before, same content and settings", *problems],
            outputs=entry.get("outputs", []),
        )
        if report:
            report(clip.rel, 0, "skipped")
        return
    if started:
        started(clip.rel)
    written: list[Path] = []  # what the job replaced, synced before the clip is recorded
    for attempt in range(3):
        t0 = time.perf_counter()
        try:
            if not getattr(job, "hashes_what_it_reads", False):
                clip.fingerprint  # noqa: B018 - the hash of what the job is about to read
            notices.begin(job, clip)
            try:
                with unsynced() as files:
                    try:
                        outcome = job.run_clip(_load(job, clip), clip, out_dir)
                    finally:
                        written += files
            finally:
                notices.end()
            if clip.changed():
                if attempt == 2:
                    raise ValueError(
                        f"{clip.path}: the file changed each time it was read; left undone"
                    )
                clip = Clip(clip.path, clip.rel, clip.path.stat().st_size)  # hashed anew
                continue
        except KeyboardInterrupt:
            raise
        except Exception as e:  # one bad clip never stops the run
            message = str(e) or type(e).__name__
            if clip.rel not in message and str(clip.path) not in message:
                message = f"{type(e).__name__}: {message}"
            summary.failed.append((clip.rel, message))
            failed = functools.partial(mine.record, clip, status="failed", message=message)
            recorder.put((), failed)
            _record(summary, clip.rel, "failed", frames=0, messages=[message], process=index)
            if report:
                report(clip.rel, 0, "failed")
            return
        break
    seconds = round(time.perf_counter() - t0, 4)
    figures = {k: float(v) for k, v in outcome.metrics.items()}
    flagged = [(clip.rel, p) for p in outcome.problems]
    entry = {
        "status": "done",
        "settings": settings,
        "outputs": outcome.outputs,
        "frames": outcome.frames,
        "seconds": seconds,
        **({"problems": list(outcome.problems)} if outcome.problems else {}),
        **({"metrics": figures} if figures else {}),
        **outcome.info,
    }

    def unsaved(message: str) -> None:  # on the recorder's thread
        summary.failed.append((clip.rel, message))
        mine.record(clip, status="failed", message=message)

    # a stop between the summary's record and the put still journals the clip (`settle`)
    recorder.held = (written, lambda: mine.record(clip, **entry), unsaved)
    summary.merge(
        Summary(job.name, done=1, frames=outcome.frames, metrics=outcome.metrics, flagged=flagged)
    )
    _record(
        summary,
        clip.rel,
        "short" if outcome.problems else "done",
        frames=outcome.frames,
        seconds=seconds,
        figures=figures,
        messages=list(outcome.problems),
        outputs=list(outcome.outputs),
        process=index,
    )
    recorder.put(*recorder.held)
    if report:
        report(clip.rel, outcome.frames, "done")
