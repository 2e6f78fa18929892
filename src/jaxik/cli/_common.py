"""What every command shares: the one user-error type, the one file loader, the x64 switch.

Commands import this module; it imports no command.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..mesh import Character
    from ..pose import Motion
    from ..skeleton import Skeleton

__all__ = ["CLIError", "Loaded", "add_command", "error_message", "load", "x64"]


class CLIError(Exception):
    """A user error (bad file, bad option value), printed as one line `jaxik: error: <message>`."""


def error_message(e: BaseException) -> str:
    """The one line `main` prints for a user error: OSErrors name their file, not an errno."""
    filename = getattr(e, "filename", None)
    if isinstance(e, FileNotFoundError) and filename:
        text = f"no such file: {filename}"
    elif isinstance(e, IsADirectoryError) and filename:
        text = f"{filename} is a folder, not a file"
    elif isinstance(e, OSError) and filename and e.strerror:
        text = f"{filename}: {e.strerror}"
    else:
        text = str(e)
    return " ".join(text.split()) or type(e).__name__


def add_command(
    subparsers,
    name: str,
    text: str,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int],
) -> None:
    """Add the command `name` (`text` is its help) whose `run(args)` returns the exit status."""
    p = subparsers.add_parser(name, help=text, description=text)
    add_arguments(p)
    p.set_defaults(run=run)


@dataclass(frozen=True)
class Loaded:
    """A file read for a command: its character and the motion picked (None: only a rest pose).

    A BVH file becomes a character without meshes whose one animation is named after the file.
    """

    character: Character
    motion: Motion | None
    animation: str | None
    bvh: bool

    @property
    def skeleton(self) -> Skeleton:
        return self.character.skeleton


def load(
    path: str,
    *,
    animation: str | None = None,
    root_offset: str | None = None,
    fps: float | None = None,
    other_suffixes_as_bvh: bool = True,
) -> Loaded:
    """Read a .bvh, .ikf (+ .ikm), .gltf or .glb file; failures are `CLIError`s naming it.

    **Arguments:** `animation` to pick (default: the first); `root_offset` for BVH files
    (`"replace"` or `"add"`); `fps` resampling rate for glTF; `other_suffixes_as_bvh`: read a
    file with another suffix as BVH (else refuse it, listing the suffixes that are read).
    """
    from ..io import load_bvh, load_character
    from ..mesh import Character

    p = Path(path)
    suffix = p.suffix.lower()
    as_bvh = other_suffixes_as_bvh and suffix not in (".ikf", ".gltf", ".glb")
    if root_offset is not None and not as_bvh:
        raise CLIError(f"--root-offset applies to BVH files only, not {path}")
    try:
        if p.is_dir():
            raise IsADirectoryError(path)
        if as_bvh:
            skeleton, motion = load_bvh(path, root_offset=root_offset or "replace")
            char = Character(skeleton, (), {p.stem: motion}, name=p.stem)
        else:
            char = load_character(path, fps=fps)
    except FileNotFoundError:
        raise CLIError(f"no such file: {path}") from None
    except IsADirectoryError:
        raise CLIError(f"{path} is a folder, not a file") from None
    except OSError as e:
        raise CLIError(f"cannot read {path}: {e.strerror or e}") from None
    bvh = as_bvh or suffix == ".bvh"
    if bvh and animation is not None and animation != p.stem:
        raise CLIError(f"{path} has one motion, {p.stem}: no --animation to pick")
    if not char.animations:
        if animation is not None:
            raise CLIError(f"{path} has no animations, only the rest pose")
        return Loaded(char, None, None, bvh)
    name = next(iter(char.animations)) if animation is None else animation
    if name not in char.animations:
        raise CLIError(
            f"{path} has no animation {name!r}; it has {', '.join(map(repr, char.animations))}"
        )
    return Loaded(char, char.animations[name], name, bvh)


def x64():
    """64-bit floats for the duration of a command, so printed numbers are exact to 1e-9."""
    import jax

    return jax.enable_x64(True)
