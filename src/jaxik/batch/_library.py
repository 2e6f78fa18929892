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
INDEX = "index.json"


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


def is_output_folder(folder: Path) -> bool:
    """Whether `folder` is one a batch run wrote: it holds a jaxik manifest or index (a JSON
    object naming its `job`, with its `clips`)."""
    try:
        if (folder / "manifest.journal").is_file() or any(folder.glob("manifest-*-of-*.json")):
            return True  # a run stopped before its manifest, or a share of one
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
