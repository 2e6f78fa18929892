"""What the BVH reader and writer share: the error type, the channel names, root-offset modes."""

from __future__ import annotations

CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
# lower-case spelling -> the spelling files and `Skeleton.channels` use
CANONICAL = {c.lower(): c for c in CHANNEL_NAMES}
ROOT_MODES = ("replace", "add")


class BVHError(ValueError):
    """A BVH file that cannot be read or a motion that cannot be written as BVH.

    The message starts with `path:line:` where the line is known. `path`, `line` and `reason`
    are also kept as attributes.
    """

    def __init__(self, reason: str, path: str | None = None, line: int | None = None):
        self.reason = reason
        self.path = path
        self.line = line
        where = path or ""
        if line is not None:
            where = f"{where}:{line}" if where else f"line {line}"
        super().__init__(f"{where}: {reason}" if where else reason)


def rotation_axes(channels) -> str:
    """The rotation axes of one bone's BVH channels, in file order and lower case
    (`Zrotation Xrotation Yrotation` -> "zxy"); "" for a bone without rotation channels."""
    return "".join(c[0].lower() for c in channels if c.lower().endswith("rotation"))


def check_root_mode(root_offset: str) -> str:
    """`root_offset` if it is one of `ROOT_MODES`, else a `ValueError` naming it."""
    if root_offset not in ROOT_MODES:
        raise ValueError(f"root_offset must be 'replace' or 'add', got {root_offset!r}")
    return root_offset
