"""A mocap library on disk: the clips under a folder, how they are split between processes,
and the manifest that makes a stopped run resumable."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

from .._atomic import atomic_write

__all__ = [
    "Clip",
    "find_clips",
    "partition",
    "Manifest",
    "output_name",
    "settings_digest",
    "settings_of",
    "settings_change",
    "identity",
    "SUFFIXES",
]

SUFFIXES = (".bvh", ".ikf", ".gltf", ".glb")
MANIFEST = "manifest.json"
INDEX = "index.json"


@dataclasses.dataclass(frozen=True)
class Clip:
    """One input file: its path, its path relative to the library, its size, and its content
    hash (what `--resume` compares)."""

    path: Path
    rel: str
    size: int

    @functools.cached_property
    def fingerprint(self) -> tuple[str, tuple]:
        """The file's SHA-256 and its identity then (`identity`), read when first asked for:
        by the process that does the clip, just before its job reads the file, so that
        listing a library reads no file and the hashing is shared out with the work."""
        return _digest(self.path)

    @property
    def digest(self) -> str:
        """The file's SHA-256 (`fingerprint`)."""
        return self.fingerprint[0]

    def read(self) -> bytes:
        """The file's bytes, read once: `fingerprint` is then their hash and the identity of
        the file they came from, so that the hash is of exactly what a job parses from them."""
        data, after = _read(self.path)
        self.__dict__["fingerprint"] = (hashlib.sha256(data).hexdigest(), after)
        return data

    def changed(self) -> bool:
        """Whether the file is no longer the one `fingerprint` hashed (replaced, rewritten or
        removed since): what its job read may then not be what the hash says."""
        try:
            return identity(os.stat(self.path)) != self.fingerprint[1]
        except OSError:
            return True


def identity(st: os.stat_result) -> tuple:
    """What tells one version of a file from another without reading it: device, inode, size
    and the modification and change times (a file replaced by a rename, or rewritten in place,
    differs in one of them)."""
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def _digest(path: Path) -> tuple[str, tuple]:
    """The SHA-256 of the bytes read from `path`, with the identity of the file they were read
    from; hashed again when the file changed while it was read."""
    for _ in range(3):
        h = hashlib.sha256()
        with open(path, "rb") as f:
            before = identity(os.fstat(f.fileno()))
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
            after = identity(os.fstat(f.fileno()))
        if before == after:
            break
    return h.hexdigest(), after


def _read(path: Path) -> tuple[bytes, tuple]:
    """The bytes of `path` and the identity of the file they were read from; read again when
    the file changed while it was read."""
    for _ in range(3):
        with open(path, "rb") as f:
            before = identity(os.fstat(f.fileno()))
            data = f.read()
            after = identity(os.fstat(f.fileno()))
        if before == after:
            break
    return data, after


def is_output_folder(folder: Path) -> bool:
    """Whether `folder` is one a batch run wrote: it holds a jaxik manifest or index (a JSON
    object naming its `job`, with its `clips`)."""
    try:
        if (
            (folder / "manifest.journal").is_file()
            or any(folder.glob("manifest-*-of-*.json"))
            or any(folder.glob("jaxik-batch*.lock"))
        ):
            return True  # a run stopped before its manifest, a share of one, a run under way
    except OSError:
        return False
    for name in (MANIFEST, INDEX):
        path = folder / name
        if not path.is_file():
            continue
        try:
            with open(path, "rb") as f:
                data = json.loads(f.read(1 << 20) or b"{}")
        except (OSError, ValueError):
            continue
        if isinstance(data, dict) and isinstance(data.get("job"), str) and "clips" in data:
            return True
    return False


def check_folders(in_dir: Path, out_dir: Path) -> None:
    """A `ValueError` before any work when the outputs would be written over the inputs: the
    output folder is the library, or the library lies inside it (outputs mirror the inputs'
    names, so a clip would be cleaned in place and cleaned again by every rerun)."""
    i, o = Path(in_dir).resolve(), Path(out_dir).resolve()
    if i == o:
        raise ValueError(
            f"the output folder {out_dir} is the library itself: its outputs would be written "
            "over the input files; give another folder (one inside the library is skipped "
            "when reading it)"
        )
    if o in i.parents:
        raise ValueError(
            f"the output folder {out_dir} contains the library {in_dir}: outputs would be "
            "written among the inputs; give a folder outside it, or one inside the library"
        )


def find_clips(
    root: str | os.PathLike, suffixes: Sequence[str] = SUFFIXES, exclude: Path | None = None
) -> list[Clip]:
    """Every file under `root` (recursively, sorted, hidden files and folders skipped) whose
    suffix is one of `suffixes`; `exclude` is a folder to leave out (the output folder when it
    lies inside the library), and so is every folder an earlier batch run wrote
    (`is_output_folder`): a run's outputs are never read as its library's clips."""
    root = Path(root)
    if not root.is_dir():
        raise NotADirectoryError(f"{root} is not a folder")
    wanted = {s.lower() for s in suffixes}
    ex = None if exclude is None else Path(exclude).resolve()
    clips = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        dirnames[:] = sorted(
            d
            for d in dirnames
            if not d.startswith(".")
            and (here / d).resolve() != ex
            and not is_output_folder(here / d)
        )
        for name in sorted(filenames):
            p = here / name
            if name.startswith(".") or p.suffix.lower() not in wanted:
                continue
            clips.append(Clip(p, p.relative_to(root).as_posix(), p.stat().st_size))
    return sorted(clips, key=lambda c: c.rel)


def select(
    clips: Sequence[Clip], include: Sequence[str] = (), exclude: Sequence[str] = ()
) -> tuple[list[Clip], list[tuple[str, str]]]:
    """The clips whose path in the library matches one of `include` (all, when empty) and none
    of `exclude` (shell patterns, `fnmatch`, on the `/`-separated relative path: `walks/*`,
    `*_tpose.bvh`), and the others with the reason each is left out."""
    import fnmatch

    kept, dropped = [], []
    for c in clips:
        hit = next((p for p in exclude if fnmatch.fnmatchcase(c.rel, p)), None)
        if hit is not None:
            dropped.append((c.rel, f"excluded by {hit!r}"))
        elif include and not any(fnmatch.fnmatchcase(c.rel, p) for p in include):
            dropped.append((c.rel, "matches no --include pattern"))
        else:
            kept.append(c)
    return kept, dropped


def partition(clips: Sequence[Clip], index: int, count: int) -> list[Clip]:
    """The clips process `index` of `count` handles: the largest file goes to the least loaded
    process (by bytes, a proxy for parsing time), deterministically on every process."""
    if not 0 <= index < count:
        raise ValueError(f"process index {index} is not in 0..{count - 1}")
    loads = [0] * count
    mine = []
    for clip in sorted(clips, key=lambda c: (-c.size, c.rel)):
        k = min(range(count), key=lambda j: (loads[j], j))
        loads[k] += clip.size
        if k == index:
            mine.append(clip)
    return sorted(mine, key=lambda c: c.rel)


def settings_of(job) -> dict:
    """What a job's outputs depend on besides its input: the job's name, jaxik's version, and
    `job.settings()` (options, the skeleton it fits) or, for a job without that method, its
    public attributes of plain values (`FK`'s `rotations` and `chunk`)."""
    from .._version import __version__

    if hasattr(job, "settings"):
        own = dict(job.settings())
    else:
        plain = (bool, int, float, str, type(None))
        own = {
            k: v
            for k, v in sorted(vars(job).items())
            if not k.startswith("_") and isinstance(v, plain)
        }
    return {"job": job.name, "jaxik": __version__, **own}


def settings_digest(job) -> str:
    """A hash of `settings_of(job)`, recorded with every clip, so `--resume` redoes clips done
    with other settings (or another version of jaxik)."""
    text = json.dumps(settings_of(job), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def settings_change(old: dict | None, new: dict) -> str:
    """The settings that differ between `old` and `new`, as `name: old -> new` (or "other
    settings" when the old ones are not known)."""
    if not old:
        return "other settings"
    keys = sorted(set(old) | set(new), key=str)
    diff = [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys if old.get(k) != new.get(k)]
    return ", ".join(diff) or "other settings"


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def output_name(rel: str, animation: str | None, suffix: str) -> str:
    """Where a clip's output goes, relative to the output folder: the input's relative path
    with `suffix` appended (`walks/01_01.bvh` -> `walks/01_01.bvh.npz`, so `a.bvh` and
    `a.glb` do not collide), and the animation's name for files holding several."""
    if animation is None:
        return rel + suffix
    return f"{rel}.{_UNSAFE.sub('_', animation).strip('_') or 'animation'}{suffix}"


class Manifest:
    """What a run has done, per input: its hash, status, outputs and figures.

    `record` appends the clip's entry to a journal beside the manifest (one JSON line,
    flushed), so a stopped run loses at most the clip in progress, and recording costs the
    same for the ten-thousandth clip as for the first; `save` writes the whole manifest
    atomically and removes the journal. Reading a manifest replays its journal (a line cut
    short by a crash is skipped).
    """

    def __init__(self, out_dir: Path, job: str, name: str = MANIFEST):
        self.path = Path(out_dir) / name
        self.journal = self.path.with_suffix(".journal")
        self.job = job
        self.entries: dict[str, dict] = {}
        # each settings digest the entries name, with the settings themselves (`settings_of`)
        self.settings: dict[str, dict] = {}
        self.complete = False  # a process's share says so when it has finished
        self.summary: dict | None = None  # a finished share's summary (`Summary` fields)
        self.held: str | None = None  # the clip a share started and has not recorded
        self._log = None
        if self.path.exists():
            try:
                data = json.loads(self.path.read_text())
            except (OSError, json.JSONDecodeError):
                data = {}  # unreadable: start over (the outputs are rewritten atomically)
            if data.get("job") == job:
                self.entries = dict(data.get("clips", {}))
                self.settings = dict(data.get("settings", {}))
                self.complete = bool(data.get("complete", False))
                self.summary = data.get("summary")
        self._replay()

    def _replay(self) -> None:
        try:
            lines = self.journal.read_bytes().splitlines()
        except OSError:
            return
        for line in lines:
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # the line a crash cut short
            if not isinstance(rec, dict) or rec.get("job") != self.job:
                continue
            if "clip" in rec:
                self.entries[rec["clip"]] = rec.get("entry", {})
                self.complete = False  # the journal postdates the last whole save
                if rec["clip"] == self.held:
                    self.held = None
            elif isinstance(rec.get("start"), str):
                self.held = rec["start"]
            elif isinstance(rec.get("settings"), dict):
                self.settings.update(rec["settings"])

    def is_done(self, clip: Clip, out_dir: Path, settings: str | None = None) -> bool:
        """True when `clip` was done from the same content with the same job settings (their
        digest, `settings_digest`; `None`: whatever they were) and its outputs are all there."""
        e = self.entries.get(clip.rel)
        return bool(
            e
            and e.get("status") == "done"
            and e.get("digest") == clip.digest
            and (settings is None or e.get("settings") == settings)
            and all((Path(out_dir) / o).exists() for o in e.get("outputs", ()))
        )

    def redo_reason(self, clip: Clip, out_dir: Path, settings: str, values: dict) -> str:
        """Why `--resume` does `clip` again (`is_done` is false), in words: not done before,
        failed, its content or settings changed (naming them), an output missing."""
        e = self.entries.get(clip.rel)
        if not e:
            return "not done before"
        if e.get("status") != "done":
            return "failed before"
        if e.get("digest") != clip.digest:
            return "content changed"
        if e.get("settings") != settings:
            old = self.settings.get(e.get("settings"))
            return f"settings changed ({settings_change(old, values)})"
        missing = [o for o in e.get("outputs", ()) if not (Path(out_dir) / o).exists()]
        return f"output {missing[0]} missing" if missing else "done"

    def note_settings(self, digest: str, values: dict) -> None:
        """Keep the settings a digest stands for, journalled with the first clip using it."""
        if self.settings.get(digest) != values:
            self.settings[digest] = values
            self._write({"job": self.job, "settings": {digest: values}})

    def begin(self, rel: str) -> None:
        """Journal that this share starts `rel`: if it dies, the run can say which clip it
        held (`held`)."""
        self._write({"job": self.job, "start": rel})

    def record(self, clip: Clip, **entry) -> None:
        """Add `clip`'s entry, appended to the journal at once."""
        self.keep(clip.rel, {"digest": clip.digest, **entry})

    def keep(self, rel: str, entry: dict) -> None:
        """Add an entry as it stands (one an earlier run recorded), journalled like `record`."""
        self.entries[rel] = entry
        self._write({"job": self.job, "clip": rel, "entry": entry})

    def _write(self, record: dict) -> None:
        if self._log is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.journal, "ab")  # noqa: SIM115 - closed by save()
        self._log.write((json.dumps(record) + "\n").encode())
        self._log.flush()

    def merge(self, others: Iterable[Manifest]) -> None:
        for m in others:
            self.entries.update(m.entries)
            self.settings.update(m.settings)

    def save(self) -> None:
        """Write the whole manifest atomically, then drop the journal it now holds."""
        data = {
            "job": self.job,
            "complete": self.complete,
            "settings": self.settings,
            "clips": dict(sorted(self.entries.items())),
        }
        if self.summary is not None:
            data["summary"] = self.summary
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(self.path, json.dumps(data, indent=1).encode(), "manifest")
        if self._log is not None:
            self._log.close()
            self._log = None
        self.journal.unlink(missing_ok=True)

    def close(self) -> None:
        """Close the journal without saving (what an interrupted run leaves)."""
        if self._log is not None:
            self._log.close()
            self._log = None
