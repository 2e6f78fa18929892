"""`--jobs N`: this process and N - 1 spawned ones claim a library's clips largest first from
one count in shared memory, each recording its share in its own manifest.

Each spawned process has a pipe to this one (hello, the clip it starts, each clip's report,
its summary at the end) and dies with its run: from its first line of Python, before it
imports the calling script and jaxik (JAX takes seconds, more on a loaded machine), through
`_BOOT`, which exits at once if the parent goes, then through `_control.guard_parent`, which
abandons a clip in flight in order. This process watches
the pipes and the processes from a thread: a process that died is reported as what it was
(killed by signal N, out of memory) with the clip it held, and the others go on; one that
could not start (a script without a `__main__` guard) or whose share failed stops this one at
its next claim, and the others after their clip. When this one is stopped (SIGTERM, SIGINT) it
sends the others SIGTERM, so each abandons its clip in flight cleanly, and waits for them.

No server process is started: it would import JAX to pass the clips along and hold up the
start by as long.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
from collections.abc import Callable, Sequence
from multiprocessing import popen_spawn_posix, spawn, util
from multiprocessing.context import reduction, set_spawning_popen
from pathlib import Path

from ._control import (
    ORPHAN_POLL,
    ORPHAN_STATUS,
    Signals,
    Stopped,
    exit_cause,
    guard_parent,
    oom_kills,
    orphaned,
    stop_on_signals,
)
from ._library import Clip, Manifest
from ._share import Summary, run_share

__all__ = ["spawned", "Spawned", "BROKEN"]

BROKEN = (
    "a spawned batch process stopped before finishing its share ({error}); a script that calls "
    'jaxik.batch.run(..., jobs=N) must do so under `if __name__ == "__main__":` and be run '
    "from a file, since the processes are spawned and import it"
)
STOP_WAIT = 30.0  # seconds a stopped run waits for its processes before killing them

# What a spawned process runs before multiprocessing's own start (which imports the calling
# script, then this module to unpickle its work, and with them JAX): the parent-death signal
# set to SIGKILL (Linux; `CDLL(None)` is the process's own libc, found without a search), and
# a thread that polls the parent's pid and exits, until `guard_parent` takes over. Nothing is
# written before then, so nothing is left half done. Only the standard library, and names
# that leave no trace in the process's `__main__`.
_BOOT = """\
def _jaxik_boot(parent, status, poll):
    import os, sys, threading, time
    try:
        import ctypes
        ctypes.CDLL(None).prctl(1, 9, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:
        os._exit(status)
    def watch():
        while True:
            guarded = getattr(sys.modules.get("jaxik.batch._control"), "GUARDED", None)
            if guarded is not None and guarded.is_set():
                return
            if os.getppid() != parent:
                os._exit(status)
            time.sleep(poll)
    threading.Thread(target=watch, name="jaxik-boot-watch", daemon=True).start()
_jaxik_boot({parent}, {status}, {poll})
del _jaxik_boot
"""


class _GuardedPopen(popen_spawn_posix.Popen):
    """multiprocessing's POSIX spawn, the process running `_BOOT` first."""

    def _launch(self, process_obj):
        # CPython's `popen_spawn_posix.Popen._launch`, with `_BOOT` before `spawn_main`
        from multiprocessing import resource_tracker

        tracker_fd = resource_tracker.getfd()
        self._fds.append(tracker_fd)
        prep_data = spawn.get_preparation_data(process_obj._name)
        fp = io.BytesIO()
        set_spawning_popen(self)
        try:
            reduction.dump(prep_data, fp)
            reduction.dump(process_obj, fp)
        finally:
            set_spawning_popen(None)
        parent_r = child_w = child_r = parent_w = None
        try:
            parent_r, child_w = os.pipe()
            child_r, parent_w = os.pipe()
            cmd = spawn.get_command_line(tracker_fd=tracker_fd, pipe_handle=child_r)
            if len(cmd) >= 3 and cmd[-3] == "-c":
                boot = _BOOT.format(parent=os.getpid(), status=ORPHAN_STATUS, poll=ORPHAN_POLL)
                cmd[-2] = boot + cmd[-2]
            self._fds.extend([child_r, child_w])
            self.pid = util.spawnv_passfds(spawn.get_executable(), cmd, self._fds)
            self.sentinel = parent_r
            with open(parent_w, "wb", closefd=False) as f:
                f.write(fp.getbuffer())
        finally:
            close = [fd for fd in (parent_r, parent_w) if fd is not None]
            self.finalizer = util.Finalize(self, util.close_fds, close)
            for fd in (child_r, child_w):
                if fd is not None:
                    os.close(fd)


class _GuardedProcess(multiprocessing.get_context("spawn").Process):
    """A spawned process guarded from its first line (`_BOOT`; POSIX only: elsewhere from
    `guard_parent` on)."""

    @staticmethod
    def _Popen(process_obj):
        if os.name != "posix":
            return multiprocessing.get_context("spawn").Process._Popen(process_obj)
        return _GuardedPopen(process_obj)


def _claimer(clips: Sequence[Clip], claimed) -> Callable[[], Clip | None]:
    """The next clip no process has claimed yet (`claimed`: a shared count), `None` when none
    is left."""

    def claim():
        with claimed.get_lock():
            k = claimed.value
            claimed.value = k + 1
        return clips[k] if k < len(clips) else None

    return claim


def _run_out(claimed, n: int) -> None:
    with claimed.get_lock():  # nothing left to claim: every process stops after its clip
        claimed.value = max(claimed.value, n)


def worker(job, out_dir, index, count, resume, x64, previous, order, claimed, conn, parent):
    """A spawned process: it dies with `parent`, claims clips from the shared count and tells
    the parent through `conn` what it does; it computes in the parent's precision
    (`jax_enable_x64`), so every share is done alike."""
    guard_parent(parent)

    def send(*message):
        conn.send(message)

    with stop_on_signals(restore=False):
        try:
            send("hello", os.getpid())
            if x64:
                import jax

                jax.config.update("jax_enable_x64", True)

            def report(rel, frames, status):
                send("clip", rel, frames, status)

            claim = _claimer(order, claimed)
            clips = iter(claim, None)
            summary = run_share(
                job, out_dir, index, count, resume, report, clips, previous, fresh=True,
                started=lambda rel: send("start", rel), writable=lambda: not orphaned(parent),
            )  # fmt: skip
            send("end", summary)
        except KeyboardInterrupt as e:
            for s in (signal.SIGTERM, signal.SIGINT):
                signal.signal(s, signal.SIG_IGN)
            if orphaned(parent):
                os._exit(ORPHAN_STATUS)
            with contextlib.suppress(OSError):
                send("stopped", getattr(e, "signal", signal.SIGINT), getattr(e, "summary", None))
        except BaseException as e:
            if orphaned(parent):
                os._exit(ORPHAN_STATUS)
            with contextlib.suppress(OSError):
                send("error", f"{type(e).__name__}: {e}")
        finally:
            conn.close()


@dataclasses.dataclass
class Share:
    """A spawned process as this one sees it."""

    index: int
    process: multiprocessing.process.BaseProcess
    conn: multiprocessing.connection.Connection
    pid: int | None = None  # said by the process itself once it started
    held: str | None = None  # the clip it is on
    summary: Summary | None = None
    stopped: int | None = None  # the signal it stopped on
    error: str | None = None
    ended: bool = False  # its pipe closed


@dataclasses.dataclass
class Spawned:
    """What the spawned processes did: their summaries, the clips dead ones held (clip,
    process, what ended it), notes, and the stop that ended the run (or `None`)."""

    parts: list[Summary]
    lost: list[tuple[str, int, str]]
    notes: list[str]
    stop: Stopped | None


def spawned(
    job,
    out_dir: Path,
    jobs: int,
    resume: bool,
    update,
    clips,
    previous: list[Manifest],
    log,
    signals: Signals,
) -> Spawned:
    """Run `job` over `clips` in this process and `jobs - 1` spawned ones (see the module's
    docstring); `update(rel, frames, status)` gets every process's reports, `log(text)` what
    happens to the processes as it happens. `signals` (`stop_on_signals`) raise `Stopped`
    until every process is done, and are only recorded after."""
    import jax

    x64 = bool(jax.config.jax_enable_x64)
    ctx = multiprocessing.get_context("spawn")
    order = sorted(clips, key=lambda c: (-c.size, c.rel))
    claimed = ctx.Value("q", 0)
    shares: list[Share] = []
    oom_before = oom_kills()
    lock = threading.Lock()
    state = {"error": None, "interrupted": None, "stopping": False}
    notes: list[str] = []

    def say(text: str) -> None:
        notes.append(text)
        log(text)

    try:
        for k in range(1, jobs):
            r, w = ctx.Pipe(duplex=False)
            args = (job, out_dir, k, jobs, resume, x64, previous, order, claimed, w, os.getpid())
            p = _GuardedProcess(target=worker, args=args, name=f"jaxik-batch-{k}", daemon=True)
            p.start()
            w.close()  # the process's end only: its pipe reads as closed once it is gone
            shares.append(Share(k, p, r))
    except BaseException:
        for s in shares:
            s.process.kill()
        raise

    def ended(s: Share) -> None:
        s.process.join(10)
        s.ended = True
        if s.summary is not None and s.stopped is None and s.error is None:
            return
        code = s.process.exitcode
        if s.pid is None and s.error is None and code is not None and code > 0:
            s.error = BROKEN.format(error=f"exit status {code}")
        if s.error is not None:
            state["error"] = state["error"] or s.error
            return
        if s.stopped is not None:
            cause = f"stopped by {signal.Signals(s.stopped).name}"
        else:
            cause = exit_cause(code, oom_before)
        s.error = cause
        if not state["stopping"]:
            held = f"; the clip it held, {s.held}, is not done" if s.held else ""
            say(f"process {s.index} (pid {s.pid or s.process.pid}) {cause}{held}")

    def watch() -> None:
        live = {s.conn: s for s in shares}
        while live:
            for c in multiprocessing.connection.wait(list(live), timeout=0.5):
                s = live[c]
                try:
                    message = c.recv()
                except Exception:  # closed, or a message cut short by its sender's death
                    del live[c]
                    c.close()
                    ended(s)
                    continue
                kind, rest = message[0], message[1:]
                if kind == "hello":
                    s.pid = rest[0]
                elif kind == "start":
                    s.held = rest[0]
                elif kind == "clip":
                    s.held = None
                    with lock:
                        update(*rest)
                elif kind == "end":
                    s.summary = rest[0]
                elif kind == "stopped":
                    s.stopped, s.summary = rest
                    if s.stopped == signal.SIGINT and not state["stopping"]:
                        state["interrupted"] = s.stopped  # Ctrl-C: the whole run stops
                elif kind == "error":
                    s.error = rest[0]

    watcher = threading.Thread(target=watch, name="jaxik-batch-watch", daemon=True)
    watcher.start()
    next_clip = _claimer(order, claimed)

    def claim():
        if state["error"]:  # another share failed or could not start: this one stops too
            raise RuntimeError(state["error"])
        if state["interrupted"]:
            raise Stopped(state["interrupted"])
        return next_clip()

    def own_update(*args):
        with lock:
            update(*args)

    stop = None
    own = None
    try:
        own = run_share(
            job, out_dir, 0, jobs, resume, own_update, iter(claim, None), previous, fresh=True
        )
        while watcher.is_alive():  # the others finish their clips; a signal may come meanwhile
            watcher.join(0.2)
    except Stopped as e:
        stop = e
        own = e.summary or own
    except BaseException:
        signals.raising = False
        _run_out(claimed, len(order))
        watcher.join()
        raise
    signals.raising = False
    if stop is not None:
        state["stopping"] = True
        _run_out(claimed, len(order))
        for s in shares:
            if s.process.is_alive():
                with contextlib.suppress(OSError):
                    os.kill(s.process.pid, signal.SIGTERM)
        watcher.join(STOP_WAIT)
    for s in shares:
        s.process.join(STOP_WAIT if stop is not None else 10)
        if s.process.is_alive():
            s.process.kill()
            s.process.join()
    watcher.join()
    if stop is None and state["error"]:
        raise RuntimeError(state["error"])
    if stop is None and state["interrupted"]:
        stop = Stopped(state["interrupted"])
    parts = [own, *(s.summary for s in shares if s.summary is not None)]
    lost = [(s.held, s.index, s.error or "") for s in shares if s.held]
    return Spawned([p for p in parts if p is not None], lost, notes, stop)
