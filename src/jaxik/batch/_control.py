"""Run control for `jaxik batch`: an orderly stop on SIGTERM and SIGINT, worker processes that
die with their run, the output folder's lock, what a dead process died of, the leftovers of
stopped runs, and names printable whatever their bytes.

A scheduler stops a job with SIGTERM (then SIGKILL after a grace period), a user with Ctrl-C;
either raises `Stopped` in the main thread of every process of the run, so a clip in flight is
abandoned through the same unwinding as any error (its atomic outputs roll back) and the
manifest keeps what was done. A spawned process also stops when its parent is gone, however
it went (the parent-death signal on Linux, and a poll of the parent's pid everywhere), so no
worker of a killed run goes on writing beside the next one.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import re
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = [
    "Stopped",
    "Signals",
    "stop_on_signals",
    "guard_parent",
    "exit_cause",
    "oom_kills",
    "OutputLock",
    "LockError",
    "remove_leftovers",
    "printable",
    "timestamp",
]

SIGNALS = (signal.SIGTERM, signal.SIGINT)
# how long a process whose parent is gone may take to unwind before it exits anyway (a C call
# in progress, a compilation, delays the Python handler)
ORPHAN_GRACE = 2.0
ORPHAN_POLL = 0.2  # seconds between checks of the parent's pid
ORPHAN_STATUS = 3  # the exit status of a process that stopped because its parent was gone
# set once `guard_parent` watches the parent: the start-up guard a spawned worker runs before
# its imports (`_processes`) then leaves the orderly stop to it
GUARDED = threading.Event()


class Stopped(KeyboardInterrupt):
    """The run was asked to stop: SIGTERM (a scheduler) or SIGINT (Ctrl-C). A subclass of
    `KeyboardInterrupt`, so code that lets Ctrl-C through lets a scheduler's stop through too.

    `signal` is the signal's number, `exit_status` the shell's convention (128 + it: 143 for
    SIGTERM, 130 for SIGINT); `summary` is what the run did before it stopped (set by
    `jaxik.batch.run`, `None` until then)."""

    def __init__(self, signum: int = signal.SIGINT, summary=None):
        super().__init__(signum)
        self.signal = int(signum)
        self.summary = summary

    @property
    def exit_status(self) -> int:
        return 128 + self.signal

    def __str__(self) -> str:
        return f"stopped by {signal.Signals(self.signal).name}"


class Signals:
    """What `stop_on_signals` yields: `received`, the first stop signal (or `None`); while
    `raising` is true that signal raises `Stopped`, once it is false (the clips are done and
    the run is writing its index) it is only recorded, so the end of a run is never cut."""

    def __init__(self):
        self.raising = True
        self.received: int | None = None


@contextlib.contextmanager
def stop_on_signals(restore: bool = True) -> Iterator[Signals]:
    """Within the block, SIGTERM and SIGINT raise `Stopped` in the main thread, once: a second
    signal while the stop unwinds is ignored, so it cannot cut the clean-up short. Outside the
    main thread (where Python cannot set handlers) nothing changes. `restore=False` keeps the
    handlers after the block (a worker process, which exits after it)."""
    state = Signals()
    if threading.current_thread() is not threading.main_thread():
        yield state
        return

    def handler(signum, frame):
        if state.received is not None:
            return
        state.received = signum
        if state.raising:
            raise Stopped(signum)

    old = {s: signal.signal(s, handler) for s in SIGNALS}
    try:
        yield state
    finally:
        if restore:
            for s, h in old.items():
                signal.signal(s, h)


def _set_parent_death_signal(signum: int) -> None:
    """Linux's PR_SET_PDEATHSIG: the kernel sends `signum` to this process when its parent
    dies. Elsewhere (or without libc through ctypes) the poll in `guard_parent` does it."""
    try:
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signum, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def guard_parent(parent: int) -> None:
    """Make this process (a spawned worker) stop within a second of its parent `parent` going:
    the parent-death signal where the system has one, and a thread that polls the parent's pid
    (a dead parent's children are handed to another). Either sends this process SIGTERM,
    which `stop_on_signals` turns into `Stopped`; a process still alive `ORPHAN_GRACE` seconds
    later exits at once (`ORPHAN_STATUS`)."""
    _set_parent_death_signal(signal.SIGTERM)

    def watch():
        while os.getppid() == parent:
            time.sleep(ORPHAN_POLL)
        with contextlib.suppress(OSError):
            os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(ORPHAN_GRACE)
        os._exit(ORPHAN_STATUS)

    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(ORPHAN_STATUS)
    threading.Thread(target=watch, name="jaxik-parent-watch", daemon=True).start()
    GUARDED.set()


def orphaned(parent: int) -> bool:
    """Whether this process's parent `parent` is gone."""
    return os.getppid() != parent


def oom_kills() -> int | None:
    """How many processes the out-of-memory killer has killed in this process's memory cgroup
    (cgroup v2 `memory.events`, v1 `memory.oom_control`), `None` where the system does not
    say: a count that grows while a worker dies of SIGKILL says why it died."""
    try:
        lines = Path("/proc/self/cgroup").read_text().splitlines()
    except OSError:
        return None
    places = []
    for line in lines:
        _, controllers, where = line.split(":", 2)
        if controllers == "":
            places.append(Path("/sys/fs/cgroup" + where) / "memory.events")
        elif "memory" in controllers.split(","):
            base = Path("/sys/fs/cgroup/memory")
            places += [base / where.lstrip("/") / "memory.oom_control", base / "memory.oom_control"]
    for place in places:
        try:
            text = place.read_text()
        except OSError:
            continue
        found = re.search(r"^oom_kill (\d+)$", text, re.M)
        if found:
            return int(found.group(1))
    return None


def exit_cause(exitcode: int | None, oom_before: int | None = None) -> str:
    """What ended a process, from its `multiprocessing` exit code (negative: the signal) and
    the cgroup's OOM-kill count when it started (`oom_kills`)."""
    if exitcode is None:
        return "did not exit"
    if exitcode < 0:
        signum = -exitcode
        try:
            name = signal.Signals(signum).name
        except ValueError:
            name = f"signal {signum}"
        text = f"killed by signal {signum} ({name})"
        now = oom_kills()
        if signum == signal.SIGKILL and oom_before is not None and now is not None:
            if now > oom_before:
                text += ": out of memory (the kernel's OOM killer)"
        elif signum == signal.SIGKILL:
            text += ": out of memory, or killed by hand"
        return text
    if exitcode == ORPHAN_STATUS:
        return "stopped: its parent process was gone"
    return f"exited with status {exitcode}"


# -- the output folder's lock ------------------------------------------------------------------


# A held lock's file has its time stamp renewed this often; one from another host (whose
# processes cannot be seen from here) that has not been renewed for `LOCK_STALE` seconds, by
# the shared folder's own clock, is a run gone with its host. The margin is wide: a run
# suspended for longer and then resumed finds its lock taken and stops.
LOCK_RENEW = 15.0
LOCK_STALE = 600.0


class LockError(ValueError):
    """Another run holds the output folder's lock: the message names its pid and host."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


class OutputLock:
    """The lock of an output folder: a file `name` in it holding the owner's pid, host name,
    start time and command, created exclusively and removed when the run ends.

    While held, a thread renews the file's time stamp every `renew` seconds. A lock left by a
    process that is gone from this host (killed) is taken over, with a message through `log`;
    so is one from another host that has gone `stale` seconds without renewal (its host died
    or lost the folder). A live one is a `LockError` naming the pid and host and the file to
    remove when that run is known to be gone. The file is also `flock`ed while held, so two
    runs taking over one stale lock at once cannot both win. A run whose lock was taken over
    meanwhile (it was suspended past `stale`) says so and stops as on SIGTERM."""

    def __init__(
        self,
        folder: Path,
        name: str = "jaxik-batch.lock",
        *,
        renew: float = LOCK_RENEW,
        stale: float = LOCK_STALE,
    ):
        self.path = Path(folder) / name
        self.fd: int | None = None
        self.renew, self.stale = float(renew), float(stale)
        self._stop_renewing: threading.Event | None = None
        self._renewer: threading.Thread | None = None

    def acquire(self, what: str = "", log: Callable[[str], None] | None = None) -> OutputLock:
        try:
            import fcntl
        except ImportError:  # no flock (Windows): the pid and host alone decide
            fcntl = None
        host = socket.gethostname()
        for _ in range(20):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                try:
                    if fcntl is not None:
                        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    owner = self._owner(fd)
                    raise LockError(self._refusal(owner, self._unrenewed(fd))) from None
                if os.fstat(fd).st_ino != os.stat(self.path).st_ino:
                    os.close(fd)  # removed by its owner meanwhile: try the new file
                    continue
            except FileNotFoundError:
                os.close(fd)
                continue
            except BaseException:
                os.close(fd)
                raise
            owner = self._owner(fd)
            if owner:
                pid, where = owner.get("pid"), owner.get("host")
                idle = self._unrenewed(fd) if where != host else None
                if where != host and (idle is None or idle < self.stale):
                    os.close(fd)
                    raise LockError(self._refusal(owner, idle))
                if where == host and (not isinstance(pid, int) or _alive(pid)):
                    os.close(fd)
                    raise LockError(self._refusal(owner, None))
                why = "which is gone (a stopped run)"
                if where != host:
                    why = f"not renewed for {idle:.0f} s (a run gone with its host)"
                if log is not None:
                    log(f"{self.path}: taking over the lock of pid {pid} on {where}, {why}")
            record = {"pid": os.getpid(), "host": host, "started": timestamp(), "job": what}
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
            os.fsync(fd)
            self.fd = fd
            self._start_renewing(record, log)
            return self
        raise LockError(f"{self.path}: the lock file keeps changing; is another run starting?")

    def _unrenewed(self, fd: int) -> float | None:
        """Seconds since the lock file's time stamp was last renewed, by the folder's clock
        (a file made there now: hosts sharing a folder need not agree on the time); None
        where it cannot be told."""
        import tempfile

        try:
            probe, name = tempfile.mkstemp(
                prefix=".jaxik-clock.", suffix=".tmp", dir=self.path.parent
            )
        except OSError:
            return None
        try:
            return os.fstat(probe).st_mtime - os.fstat(fd).st_mtime
        except OSError:
            return None
        finally:
            os.close(probe)
            with contextlib.suppress(OSError):
                os.unlink(name)

    def _start_renewing(self, record: dict, log) -> None:
        stop = threading.Event()

        def renew() -> None:
            while not stop.wait(self.renew):
                fd = self.fd
                if fd is None:
                    return
                try:
                    ours = os.fstat(fd).st_ino == os.stat(self.path).st_ino
                    owner = self._owner(fd) if ours else {}
                    if ours and (owner.get("pid"), owner.get("host")) == (
                        record["pid"],
                        record["host"],
                    ):
                        os.utime(fd if os.utime in os.supports_fd else self.path)
                        continue
                except OSError:
                    owner = {}
                if stop.is_set():
                    return
                if log is not None:
                    log(
                        f"{self.path}: this run's lock was taken over (by pid "
                        f"{owner.get('pid', '?')} on host {owner.get('host', '?')}) while it "
                        "was not renewed; stopping"
                    )
                os.kill(os.getpid(), signal.SIGTERM)
                return

        self._stop_renewing = stop
        self._renewer = threading.Thread(target=renew, name="jaxik-lock-renew", daemon=True)
        self._renewer.start()

    @staticmethod
    def _owner(fd: int) -> dict:
        try:
            data = json.loads(os.pread(fd, 1 << 16, 0) or b"{}")
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def _refusal(self, owner: dict, idle: float | None) -> str:
        pid, host = owner.get("pid", "?"), owner.get("host", "?")
        started = f", started {owner['started']}" if owner.get("started") else ""
        renewed = ""
        if idle is not None:
            renewed = (
                f", renewed {max(idle, 0.0):.0f} s ago; taken over once not renewed for "
                f"{self.stale:.0f} s"
            )
        return (
            f"the output folder {self.path.parent} is in use by another jaxik batch run "
            f"(pid {pid} on host {host}{started}{renewed}; lock file {self.path}); wait for "
            "it to end, or remove the lock file if that run is gone"
        )

    def clear_stale(self) -> bool:
        """Remove the lock if it names a process gone from this host (a killed run's), or is
        another host's not renewed for `stale` seconds; whether it did."""
        try:
            owner = json.loads(self.path.read_text() or "{}")
            fd = os.open(self.path, os.O_RDONLY)
        except (OSError, ValueError):
            return False
        try:
            idle = self._unrenewed(fd)
        finally:
            os.close(fd)
        if not isinstance(owner, dict):
            return False
        pid = owner.get("pid")
        if owner.get("host") != socket.gethostname():
            if idle is None or idle < self.stale:
                return False
        elif not isinstance(pid, int) or _alive(pid):
            return False
        self.path.unlink(missing_ok=True)
        return True

    def release(self) -> None:
        if self._stop_renewing is not None:
            self._stop_renewing.set()
            if self._renewer is not None and self._renewer is not threading.current_thread():
                self._renewer.join()
            self._stop_renewing = self._renewer = None
        if self.fd is None:
            return
        try:
            if os.fstat(self.fd).st_ino == os.stat(self.path).st_ino:
                self.path.unlink()
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None


# -- leftovers and names ---------------------------------------------------------------------

# `jaxik._atomic.atomic_file`'s temporary files: `.NAME.XXXXXXXX.tmp` beside NAME
_TEMPORARY = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")


def remove_leftovers(out_dir: Path) -> list[Path]:
    """Remove the temporary files of atomic writes that a killed run left in `out_dir` (and
    below), never anything else; returns them. Only under the folder's lock: a live run's
    temporary files are its outputs being written."""
    found = []
    for dirpath, _, filenames in os.walk(out_dir):
        for name in filenames:
            if _TEMPORARY.match(name):
                p = Path(dirpath) / name
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    found.append(p)
    return found


def printable(text: str) -> str:
    """`text` with the bytes of a file name that is not UTF-8 (held as surrogates by Python's
    file-system encoding) written as escapes (`caf\\xe9.bvh`), so that printing it never fails
    whatever the terminal's encoding."""
    if text.isascii():
        return text
    try:
        raw = text.encode("utf-8", "surrogateescape")
    except UnicodeEncodeError:  # a surrogate no file name decodes to
        return text.encode("utf-8", "backslashreplace").decode("utf-8")
    return raw.decode("utf-8", "backslashreplace")


def timestamp() -> str:
    """Now, in local time to the second with its UTC offset (ISO 8601)."""
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")
