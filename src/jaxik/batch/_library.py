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
    "SUFFIXES",
]

SUFFIXES = (".bvh", ".ikf", ".gltf", ".glb")
MANIFEST = "manifest.json"


@dataclasses.dataclass(frozen=True)
class Clip:
    """One input file: its path, its path relative to the library, its size, and its content
    hash (what `--resume` compares)."""

    path: Path
    rel: str
    size: int

    @functools.cached_property
    def digest(self) -> str:
        """The file's SHA-256, read when first asked for: by the process that does the clip,
        so that listing a library reads no file and the hashing is shared out with the work."""
        return _digest(self.path)


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def find_clips(
    root: str | os.PathLike, suffixes: Sequence[str] = SUFFIXES, exclude: Path | None = None
) -> list[Clip]:
    """Every file under `root` (recursively, sorted, hidden files and folders skipped) whose
    suffix is one of `suffixes`; `exclude` is a folder to leave out (the output folder when it
    lies inside the library)."""
    root = Path(root)
    if not root.is_dir():
        raise NotADirectoryError(f"{root} is not a folder")
    wanted = {s.lower() for s in suffixes}
    ex = None if exclude is None else Path(exclude).resolve()
    clips = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        dirnames[:] = sorted(
            d for d in dirnames if not d.startswith(".") and (here / d).resolve() != ex
        )
        for name in sorted(filenames):
            p = here / name
            if name.startswith(".") or p.suffix.lower() not in wanted:
                continue
            clips.append(Clip(p, p.relative_to(root).as_posix(), p.stat().st_size))
    return sorted(clips, key=lambda c: c.rel)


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


def settings_digest(job) -> str | None:
    """A hash of what a job's outputs depend on besides its input (`job.settings()`: options,
    the skeleton it fits), so `--resume` redoes clips done with other settings; `None` for a
    job without settings."""
    if not hasattr(job, "settings"):
        return None
    text = json.dumps(job.settings(), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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
        self.complete = False  # a process's share says so when it has finished
        self._log = None
        if self.path.exists():
            try:
                data = json.loads(self.path.read_text())
            except (OSError, json.JSONDecodeError):
                data = {}  # unreadable: start over (the outputs are rewritten atomically)
            if data.get("job") == job:
                self.entries = dict(data.get("clips", {}))
                self.complete = bool(data.get("complete", False))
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
            if isinstance(rec, dict) and rec.get("job") == self.job and "clip" in rec:
                self.entries[rec["clip"]] = rec.get("entry", {})
                self.complete = False  # the journal postdates the last whole save

    def is_done(self, clip: Clip, out_dir: Path, settings: str | None = None) -> bool:
        """True when `clip` was done from the same content with the same job settings (their
        digest, `settings_digest`) and its outputs are all there."""
        e = self.entries.get(clip.rel)
        return bool(
            e
            and e.get("status") == "done"
            and e.get("digest") == clip.digest
            and e.get("settings") == settings
            and all((Path(out_dir) / o).exists() for o in e.get("outputs", ()))
        )

    def record(self, clip: Clip, **entry) -> None:
        """Add `clip`'s entry, appended to the journal at once."""
        self.keep(clip.rel, {"digest": clip.digest, **entry})

    def keep(self, rel: str, entry: dict) -> None:
        """Add an entry as it stands (one an earlier run recorded), journalled like `record`."""
        self.entries[rel] = entry
        if self._log is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.journal, "ab")  # noqa: SIM115 - closed by save()
        line = json.dumps({"job": self.job, "clip": rel, "entry": entry}) + "\n"
        self._log.write(line.encode())
        self._log.flush()

    def merge(self, others: Iterable[Manifest]) -> None:
        for m in others:
            self.entries.update(m.entries)

    def save(self) -> None:
        """Write the whole manifest atomically, then drop the journal it now holds."""
        data = {
            "job": self.job,
            "complete": self.complete,
            "clips": dict(sorted(self.entries.items())),
        }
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
