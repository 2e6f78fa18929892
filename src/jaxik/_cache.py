"""Compiled programs: JAX's persistent compilation cache on by default, and a notice while XLA
compiles.

Every first action in jaxik waits on XLA (the first `jaxik.edit` of a rig compiles for tens of
seconds on a small CPU), and JAX keeps nothing between processes unless told where. So jaxik
turns JAX's persistent cache on for its users, in `$XDG_CACHE_HOME/jaxik/jax` (default
`~/.cache/jaxik/jax`), at the first program compiled after `import jaxik` (a mere import
writes nothing), in the library, notebooks, the command line and the studio alike:

- `JAXIK_COMPILATION_CACHE=off` (or `0`, `no`, `false`) leaves JAX as it is;
- a folder the user chose (`JAX_COMPILATION_CACHE_DIR`, `jax_compilation_cache_dir`) is kept,
  and so is `jax_enable_compilation_cache=False`;
- JAX keeps only programs that took a second to compile by default; jaxik lowers that to
  `MIN_COMPILE_SECONDS` (unless the user set it), since a tool pays all of its small
  programs at start-up too.

The folder is private to the user (JAX runs what it finds there). `jaxik cache info` and
`jaxik cache clear` report and empty it.

JAX's cache keeps XLA's output, but a process still traces and lowers every program to find
its key: for the edit's whole-body IK that is seconds of Python, more than loading the
program takes. So jaxik keeps its own programs (`jaxik._xla.filter_jit`) in the same folder
too, as executables keyed on what decides them without tracing (`program_key`: the
function, jaxik's source, the versions, the backend, the arguments' static part and array
shapes), and a warm process loads them without tracing (`load_program`, `save_program`).

`CompileNotice` says "compiling ... (first time; cached for next time)" with the elapsed time
while XLA works, from JAX's own monitoring events: on a terminal one ticking line, elsewhere a
line when it starts and one when it ends. Programs loaded from the cache take a moment and
say nothing.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import pickle
import re
import sys
import threading
import time
import zlib
from pathlib import Path

__all__ = [
    "CacheStatus",
    "CompileNotice",
    "MIN_COMPILE_SECONDS",
    "clear",
    "compile_seconds",
    "default_folder",
    "drop_program",
    "enable",
    "install",
    "keeps_programs",
    "load_program",
    "min_compile_seconds",
    "program_key",
    "retrievals",
    "save_program",
    "status",
]

# Programs that compile faster than this are not written (tiny eager ops would be thousands
# of files that load no faster than they compile).
MIN_COMPILE_SECONDS = 0.1
_OFF = ("off", "0", "no", "false")
_ENTRY = "-cache"  # JAX's LRU cache names an entry `<key>-cache` (and its `<key>-atime`)
# jaxik's own programs: a suffix of their own, so JAX's cache (its eviction included) never
# reads them as its entries
_PROGRAM = "-program"
_PROGRAM_FORMAT = 1


@dataclasses.dataclass(frozen=True)
class CacheStatus:
    """Where compiled programs are kept and why: `folder` (None: nowhere), `on`, `reason`."""

    folder: Path | None
    on: bool
    reason: str

    def entries(self) -> list[Path]:
        """The cached programs in the folder."""
        if self.folder is None or not self.folder.is_dir():
            return []
        return sorted([*self.folder.glob(f"*{_ENTRY}"), *self.folder.glob(f"*{_PROGRAM}")])

    def size(self) -> int:
        """Bytes the folder's entries take (programs and their access times)."""
        if self.folder is None or not self.folder.is_dir():
            return 0
        return sum(p.stat().st_size for p in self.folder.glob("*-*") if p.is_file())


def default_folder() -> Path:
    """jaxik's own folder: `$XDG_CACHE_HOME/jaxik/jax`, default `~/.cache/jaxik/jax`."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "jaxik" / "jax"


def _switched_off() -> bool:
    return os.environ.get("JAXIK_COMPILATION_CACHE", "").strip().lower() in _OFF


def status() -> CacheStatus:
    """Whether compiled programs are kept, where, and why; reads the settings, changes none."""
    import jax

    chosen = jax.config.jax_compilation_cache_dir
    if not jax.config.jax_enable_compilation_cache:
        return CacheStatus(None, False, "off: jax_enable_compilation_cache is False")
    if chosen and not _ENABLED[0]:
        by = "JAX_COMPILATION_CACHE_DIR" if os.environ.get("JAX_COMPILATION_CACHE_DIR") else None
        return CacheStatus(Path(chosen), True, f"on: {by or 'jax_compilation_cache_dir'} chose it")
    if _switched_off():
        return CacheStatus(None, False, "off: JAXIK_COMPILATION_CACHE=off")
    if _ENABLED[0]:
        return CacheStatus(Path(chosen), True, "on: jaxik's default folder")
    folder = default_folder()
    if _writable(folder):
        return CacheStatus(folder, True, "on: jaxik's default folder")
    return CacheStatus(None, False, f"off: {folder} cannot be created or written")


def min_compile_seconds() -> float:
    """How long a program must take to compile to be kept, once the first compile after
    `import jaxik` has lowered JAX's default (`MIN_COMPILE_SECONDS`, unless the user chose)."""
    import jax

    value = jax.config.jax_persistent_cache_min_compile_time_secs
    own = "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" in os.environ
    if _switched_off() or own or value != 1.0:
        return value
    return MIN_COMPILE_SECONDS


def _writable(folder: Path) -> bool:
    probe = folder
    while not probe.exists():
        probe = probe.parent
    return os.access(probe, os.W_OK | os.X_OK)


_ENABLED = [False]  # jaxik set the folder in this process
_LOCK = threading.Lock()


def enable() -> CacheStatus:
    """Turn the persistent cache on as the module docstring says (once; idempotent) and return
    its status. A home that cannot be written leaves it off: compiling every time beats
    failing."""
    import jax

    with _LOCK:
        if _ENABLED[0] or _switched_off() or not jax.config.jax_enable_compilation_cache:
            return status()
        chosen = jax.config.jax_compilation_cache_dir
        if not chosen:
            folder = default_folder()
            try:
                folder.mkdir(parents=True, exist_ok=True, mode=0o700)
            except OSError:
                return status()
            jax.config.update("jax_compilation_cache_dir", str(folder))
            _ENABLED[0] = True
            chosen = str(folder)
            # processes this one spawns (`batch --jobs N`) read it from the environment
            os.environ["JAX_COMPILATION_CACHE_DIR"] = chosen
        if min_compile_seconds() != jax.config.jax_persistent_cache_min_compile_time_secs:
            jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
            os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(MIN_COMPILE_SECONDS)
    return status()


def clear() -> tuple[int, int]:
    """Remove the cached programs (JAX's entry files only, never anything else in the folder);
    returns (entries, bytes) removed."""
    st = status()
    if st.folder is None or not st.folder.is_dir():
        return 0, 0
    count = size = 0
    for p in st.folder.glob("*-*"):
        if p.is_file() and p.name.endswith((_ENTRY, "-atime", _PROGRAM)):
            count += p.name.endswith((_ENTRY, _PROGRAM))
            size += p.stat().st_size
            p.unlink(missing_ok=True)
    return count, size


# -- jaxik's programs, kept without tracing ---------------------------------------------------


@functools.cache
def _environment() -> str:
    """What decides a traced program besides its arguments: jaxik's source (every module, as
    any may be traced), the versions of the libraries that trace and compile it, the backend
    and its devices, and XLA's flags."""
    import importlib.metadata as md

    import jax

    digest = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    versions = []
    for dist in ("jax", "jaxlib", "equinox", "lineax", "optimistix", "numpy"):
        try:
            versions.append(f"{dist}={md.version(dist)}")
        except md.PackageNotFoundError:
            versions.append(f"{dist}=none")
    devices = jax.devices()
    return "|".join(
        [
            digest.hexdigest(),
            *versions,
            sys.version,
            devices[0].platform,
            devices[0].client.platform_version,
            devices[0].device_kind,
            str(len(devices)),
            os.environ.get("XLA_FLAGS", ""),
        ]
    )


def program_key(name: str, parts: tuple) -> str | None:
    """The file name under which program `name` (a module-level function's qualified name)
    with `parts` (its arguments' static part, array tree and shapes, options; `repr`-able)
    is kept, or None where `parts` has no stable text (an object known by its address, as a
    function is, would never be found again). Numbers are written in full, so that two
    static arrays that print alike never share a program."""
    import jax
    import numpy as np

    with np.printoptions(threshold=sys.maxsize, floatmode="unique"):
        text = repr(parts)
    if " at 0x" in text or " object at " in text:
        return None
    config = (
        jax.config.jax_enable_x64,
        jax.config.jax_default_matmul_precision,
        jax.config.jax_numpy_dtype_promotion,
    )
    full = f"{_PROGRAM_FORMAT}|{name}|{_environment()}|{config!r}|{text}"
    short = re.sub(r"[^A-Za-z0-9_]", "_", name.rsplit(".", 1)[-1])[:40]
    return f"jaxik_{short}-{hashlib.sha256(full.encode()).hexdigest()}{_PROGRAM}"


def _program_folder() -> Path | None:
    st = enable()
    return st.folder if st.on and st.folder is not None else None


def keeps_programs() -> bool:
    """Whether programs are kept in this process (the cache on, on the CPU, one process):
    where not, a program's key and its custom calls are not worth reading. A process of a
    `jax.distributed` run compiles as JAX does: with kept programs, one process of a
    two-process `batch fk` stopped at its first FK call and never went on."""
    import jax

    if _program_folder() is None or _platform() != "cpu":
        return False
    return jax.process_count() == 1


def load_program(key: str):
    """`(compiled, output tree)` kept under `key`, or None (not kept, the cache off, or an
    entry this jaxlib cannot load, which is removed)."""
    folder = _program_folder()
    if folder is None:
        return None
    path = folder / key
    try:
        data = path.read_bytes()
    except OSError:
        return None
    try:
        import jax
        from jax.experimental import serialize_executable

        entry = pickle.loads(_decompress(data))
        if entry["targets"] and not _LAPACK_READY:
            _ready_lapack()
        compiled = serialize_executable.deserialize_and_load(
            entry["payload"], entry["in_tree"], entry["out_tree"]
        )
        return compiled, jax.tree_util.tree_structure(entry["template"])
    except Exception:  # another jaxlib's, or a damaged file: compile again
        path.unlink(missing_ok=True)
        return None


def drop_program(key: str) -> None:
    """Remove the program kept under `key` (one that loaded but does not run)."""
    folder = _program_folder()
    if folder is not None:
        (folder / key).unlink(missing_ok=True)


# Custom calls a kept program may make. jaxlib sets up its LAPACK kernels when it lowers the
# first program that calls one, so a program loaded without lowering would call into nothing
# (a crash, not an error): `_ready_lapack` lowers one first. A program calling anything else
# is not kept.
_SAFE_TARGETS = re.compile(r"lapack_\w+|Sharding|SPMDFullToShardShape|SPMDShardToFullShape")
_LAPACK_READY: list = []


def _ready_lapack() -> None:
    import jax
    import jax.numpy as jnp

    try:  # what JAX's lowering of a LAPACK call runs first
        from jax._src.lib import lapack

        lapack._lapack.initialize()
    except Exception:  # another jaxlib: lower one (tenths of a second, once)
        jax.jit(jnp.linalg.cholesky).lower(jax.ShapeDtypeStruct((2, 2), jnp.float32))
    _LAPACK_READY.append(True)


def _compress(data: bytes) -> bytes:
    try:
        import zstandard
    except ImportError:
        return b"z" + zlib.compress(data, 1)
    return b"s" + zstandard.ZstdCompressor(level=3).compress(data)


def _decompress(data: bytes) -> bytes:
    if data[:1] == b"z":
        return zlib.decompress(data[1:])
    import zstandard

    return zstandard.ZstdDecompressor().decompress(data[1:])


def save_program(key: str, compiled, out_tree, targets) -> bool:
    """Keep `compiled` (a `jax.stages.Compiled` over flat arrays) with the tree its flat
    outputs make; `targets` are the custom calls its program makes. False where it is not
    kept: the cache off, a custom call not known to be safe to load, a program JAX cannot
    serialise, a folder that cannot be written."""
    folder = _program_folder()
    if folder is None or _platform() != "cpu":
        return False
    if not all(_SAFE_TARGETS.fullmatch(t) for t in targets):
        return False
    try:
        import jax
        import numpy as np
        from jax.experimental import serialize_executable

        from ._atomic import atomic_write

        payload, in_tree, flat_tree = serialize_executable.serialize(compiled)
        template = jax.tree_util.tree_unflatten(out_tree, [np.zeros(())] * out_tree.num_leaves)
        entry = {"payload": payload, "in_tree": in_tree, "out_tree": flat_tree}
        entry.update(template=template, targets=sorted(targets))
        atomic_write(folder / key, _compress(pickle.dumps(entry)), "a compiled program")
        return True
    except Exception:  # kept or not, the program runs
        return False


def _platform() -> str:
    """The default backend's platform (`cpu`, `gpu`, ...): programs are kept on the CPU only,
    where every custom call they make is known."""
    import jax

    return jax.default_backend()


# -- compile events --------------------------------------------------------------------------

_TRACE = "/jax/core/compile/jaxpr_trace_duration"
_LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_BACKEND = "/jax/core/compile/backend_compile_duration"
_RETRIEVED = "/jax/compilation_cache/cache_retrieval_time_sec"
_PHASES = (_TRACE, _LOWER, _BACKEND)


class _Events:
    """How busy XLA is compiling: compiles in progress (threads may compile at once), the busy
    seconds so far and the programs compiled (cache loads taken back). Tracing and lowering
    are not counted: a program loaded from the cache is traced and lowered too, and a warm
    start must stay silent."""

    def __init__(self):
        self.lock = threading.Lock()
        self.open = 0
        self.opened = 0.0
        self.busy = 0.0
        self.compiled = 0
        self.retrieved = 0
        self.installed = False
        self.decided = False  # whether the first compile has enabled the cache

    def seconds(self) -> float:
        with self.lock:
            extra = time.perf_counter() - self.opened if self.open else 0.0
            return self.busy + extra

    def on_start(self, event: str, value, **kwargs) -> None:
        if event not in _PHASES:
            return
        if not self.decided:
            self.decided = True
            enable()  # before this program's cache lookup
        if event != _BACKEND:
            return
        with self.lock:
            if self.open == 0:
                self.opened = time.perf_counter()
            self.open += 1

    def on_end(self, event: str, duration: float, **kwargs) -> None:
        with self.lock:
            if event == _RETRIEVED:
                self.compiled -= 1
                self.retrieved += 1
            elif event == _BACKEND and self.open > 0:
                self.compiled += 1
                self.open -= 1
                if self.open == 0:
                    self.busy += time.perf_counter() - self.opened


_EVENTS = _Events()


def install() -> None:
    """Listen to JAX's compile events (once per process): the cache is enabled just before the
    first program compiles, and `CompileNotice` and `compilations` read the events."""
    import jax

    with _EVENTS.lock:
        if _EVENTS.installed:
            return
        _EVENTS.installed = True
    jax.monitoring.register_scalar_listener(_EVENTS.on_start)
    jax.monitoring.register_event_duration_secs_listener(_EVENTS.on_end)


def compilations() -> int:
    """Programs XLA compiled in this process since `install` (cache loads do not count)."""
    install()
    return _EVENTS.compiled


def retrievals() -> int:
    """Programs loaded from JAX's persistent cache in this process since `install`."""
    install()
    return _EVENTS.retrieved


def compile_seconds() -> float:
    """Seconds XLA has spent compiling in this process since `install` (a compile under way
    counted to now), as `CompileNotice` counts them."""
    install()
    return _EVENTS.seconds()


class CompileNotice:
    """Say that XLA is compiling while it does, inside a `with` block.

    Silent unless compiling takes `after` seconds in all; then on a terminal one line that
    ticks the elapsed time, elsewhere a line when it starts and one when it ends; with `say`
    (a status panel) the whole line at every tick and the final one. `done()` ends it early
    (before a progress bar takes the line).

    **Arguments:** `what`: the thing compiled ("the edit for this rig"); `stream`: default
    stderr; `say`: a callable given each line instead; `after`: seconds of compiling before
    it speaks; `tick`: seconds between updates.
    """

    def __init__(self, what: str, stream=None, *, say=None, after: float = 1.0, tick=0.25):
        self.what, self.after, self.tick, self.say = what, after, tick, say
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.tty = say is None and bool(isatty and isatty())
        self.shown = self.finished = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def text(self) -> str:
        why = "first time; cached for next time" if status().on else "the cache is off"
        return f"compiling {self.what} ({why})"

    def __enter__(self) -> CompileNotice:
        install()
        self._busy0 = _EVENTS.seconds()
        self._compiled0 = _EVENTS.compiled
        self._t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._watch, name="jaxik-compile", daemon=True)
        self._thread.start()
        return self

    def busy(self) -> float:
        """Seconds spent compiling since the block began."""
        return _EVENTS.seconds() - self._busy0

    def _watch(self) -> None:
        while not self._stop.wait(self.tick):
            with self._lock:
                if self.finished:
                    return
                if not self.shown and self.busy() < self.after:
                    continue
                line = f"{self.text()}: {time.perf_counter() - self._t0:.0f} s"
                first = not self.shown
                self.shown = True
                if self.say is None:
                    if self.tty:
                        self._write(f"\r{line}\x1b[K")
                    elif first:
                        self._write(f"{self.text()} ...\n")
                    continue
            # `say` runs outside the lock: it may wait on the caller's own lock (the studio's
            # document, held by the action that compiles), which `done` would then wait on
            self.say(line)

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):  # a closed stream: the notice is not worth an error
            pass

    def done(self) -> None:
        """End the notice: the line that says how long it took, if it spoke."""
        with self._lock:
            if self.finished:
                return
            self.finished = True
            self._stop.set()
            if not self.shown:
                return
            n = _EVENTS.compiled - self._compiled0
            programs = f", {n} programs" if n > 1 else ""
            line = f"compiled {self.what} in {self.busy():.1f} s{programs}"
            if self.say is None:
                self._write(
                    ("\r" if self.tty else "") + line + ("\x1b[K" if self.tty else "") + "\n"
                )
                return
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()  # the watcher's last line first, then this one
        self.say(line)

    def __exit__(self, *exc) -> None:
        self.done()
        if self._thread is not None:
            self._thread.join()
