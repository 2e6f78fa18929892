"""The studio's files: reading characters through jaxik's checked readers, uploads, exports.

No path is taken from a file name: uploads and exports keep only a cleaned base name, and an
export lands in the studio's output folder or is refused.
"""

from __future__ import annotations

import contextlib
import re
import tempfile
from pathlib import Path

from ..io import load_bvh, load_character, load_layer, save_bvh, save_gltf, save_ikf, save_ikm
from ..mesh import Character
from ..pose import Motion
from ..skeleton import Skeleton
from ._document import Document
from ._model import StudioError

__all__ = [
    "EXPORTS",
    "READS",
    "export",
    "motion_of",
    "read_character",
    "read_upload",
    "safe_name",
]

READS = (".bvh", ".glb", ".gltf", ".ikf")
EXPORTS = {"bvh": ".bvh", "glb": ".glb", "ikf": ".ikf", "layers": ".json"}
UPLOAD_LIMIT = 64 * 2**20  # bytes; a 1-hour 120 fps BVH of 60 bones is about 60 MB


def read_character(path: str | Path) -> Character:
    """A .bvh, .glb/.gltf or .ikf (+ its .ikm) file as a Character; StudioError otherwise."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in READS:
        raise StudioError(
            f"{p.name}: cannot open {suffix or 'a file without a suffix'} files "
            f"(the studio reads {', '.join(READS)})"
        )
    try:
        if p.is_dir():
            raise StudioError(f"{p} is a folder, not a file")
        if suffix == ".bvh":
            skeleton, motion = load_bvh(p)
            return Character(skeleton, (), {p.stem: motion}, name=p.stem)
        return load_character(p)
    except StudioError:
        raise
    except FileNotFoundError:
        raise StudioError(f"no such file: {p}") from None
    except OSError as e:
        raise StudioError(f"cannot read {p}: {e.strerror or e}") from None
    except (ValueError, KeyError, IndexError, TypeError) as e:
        text = " ".join(str(e).split()) or type(e).__name__
        raise StudioError(text if p.name in text else f"{p.name}: {text}") from None


def motion_of(source, skeleton: Skeleton, into: str) -> tuple[Motion, str]:
    """The motion of `source` (a `Motion`, or a file of one) for a skeleton with the bone
    names of `skeleton` (the document `into`), and a label for messages."""
    if isinstance(source, Motion):
        return source, "a motion"
    ch = read_character(source)
    if ch.skeleton.names != skeleton.names:
        missing = [n for n in skeleton.names if n not in ch.skeleton.names]
        first = missing[0] if missing else "none, their order differs"
        raise StudioError(
            f"{Path(source).name}: its skeleton is not {into}'s (first bone missing: {first})"
        )
    if not ch.animations:
        raise StudioError(f"{Path(source).name} has no animation to take keys from")
    return ch.motion, Path(source).name


def safe_name(name: str, default: str = "untitled") -> str:
    """A base name with no folder part, no leading dot and only `[A-Za-z0-9._-]`."""
    base = re.split(r"[\\/]", str(name))[-1]
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", base).lstrip("._-")[:100]
    return base or default


def _inside(folder: Path, name: str) -> Path:
    folder = folder.resolve()
    path = (folder / name).resolve()
    if path.parent != folder:
        raise StudioError(f"refusing to write {name!r} outside {folder}")
    return path


@contextlib.contextmanager
def _uploaded(name: str, content: bytes, limit: int):
    if len(content) > limit:
        raise StudioError(
            f"{safe_name(name)} is {len(content) / 2**20:.1f} MB; uploads are limited to "
            f"{limit / 2**20:.0f} MB (open large files by path: jaxik studio FILE)"
        )
    with tempfile.TemporaryDirectory(prefix="jaxik-upload-") as tmp:
        path = Path(tmp) / safe_name(name)
        path.write_bytes(content)
        try:
            yield path
        except StudioError as e:  # the user knows the file by its name, not the temporary path
            raise StudioError(str(e).replace(str(path), path.name)) from None


def read_upload(
    doc: Document, purpose: str, name: str, content: bytes, limit: int = UPLOAD_LIMIT
) -> str:
    """Act on an uploaded file: `purpose` "open" (a character), "keys" (take keys from its
    motion) or "layer" (a displacement layer .json/.npz). Returns a message for the view;
    a bad file raises StudioError and changes nothing."""
    with _uploaded(name, content, limit) as path:
        if purpose == "open":
            doc.open(path, source=safe_name(name))
            return f"opened {doc.source}"
        if purpose == "keys":
            layer = doc.take_keys(path)
            return f"{layer.name}: keys from {safe_name(name)}"
        if purpose == "layer":
            try:
                layer = load_layer(path)
            except (OSError, ValueError) as e:
                raise StudioError(" ".join(str(e).split())) from None
            return f"added {doc.add_layer(layer, Path(safe_name(name)).stem).name}"
    raise StudioError(f"unknown upload purpose {purpose!r}")


def _save_bvh(path: Path, sk: Skeleton, motion: Motion, source: str) -> None:
    """`save_bvh`, keeping the rows of the BVH file the document was opened from (`source`)
    where a frame is still as that file has it. `source` is a label, the path of a file
    opened by path but an upload's bare name, which may name another file or none: one that
    cannot lend its rows (another rig, changed since) is not used."""
    p = Path(source)
    if p.suffix.lower() == ".bvh" and p.is_file():
        try:
            save_bvh(path, sk, motion, source=p)
            return
        except (OSError, ValueError):
            pass  # a fault of the motion or of `path` is raised again below
    save_bvh(path, sk, motion)


def export(doc: Document, kind: str, folder: str | Path, name: str | None = None) -> list[Path]:
    """Write the current motion (or the layers) into `folder` as `kind`: "bvh", "glb",
    "ikf" (with an .ikm when the character has meshes) or "layers" (one .json per enabled
    layer, weight applied). Returns the files written (each atomically)."""
    if kind not in EXPORTS:
        raise StudioError(f"cannot export {kind!r}; choose one of {', '.join(EXPORTS)}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    stem = Path(safe_name(name or Path(doc.source).stem or "motion", "motion"))
    stem = stem.stem if stem.suffix.lower() in (*EXPORTS.values(), ".ikm", ".gltf") else stem.name
    with doc.locked():  # one character and motion, even if another tab opens a file
        sk, motion, meshes, bare, up = doc.skeleton, doc.motion, doc.meshes, doc.bare, doc.up
        layers = doc.layers
    anim = stem
    try:
        if kind == "bvh":
            path = _inside(folder, stem + ".bvh")
            _save_bvh(path, sk, motion, doc.source)
            return [path]
        if kind == "glb":
            path = _inside(folder, stem + ".glb")
            save_gltf(path, sk, {anim: motion}, meshes=() if bare else meshes)
            return [path]
        if kind == "ikf":
            path = _inside(folder, stem + ".ikf")
            save_ikf(path, sk, motion, up_axis=up.axis, animation_name=anim)
            out = [path]
            if not bare:
                mesh_path = _inside(folder, stem + ".ikm")
                save_ikm(mesh_path, meshes, sk)
                out.append(mesh_path)
            return out
        from ..io import save_layer

        out = []
        for k, lay in enumerate(layers):
            active = lay.active()
            if active is None:
                continue
            path = _inside(folder, f"{stem}-{k}-{safe_name(lay.name, 'layer')}.json")
            save_layer(active, path)
            out.append(path)
        if not out:
            raise StudioError("no enabled layers to export")
        return out
    except StudioError:
        raise
    except (OSError, ValueError) as e:
        raise StudioError(f"export {kind} failed: {' '.join(str(e).split())}") from None
