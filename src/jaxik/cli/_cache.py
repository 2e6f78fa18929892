"""`jaxik cache info` and `jaxik cache clear`: the compiled programs kept on disk
(`jaxik._cache`)."""

from __future__ import annotations

import argparse

from ._common import add_command

__all__ = ["add_parser"]


def add_parser(subparsers) -> None:
    """Add `cache` (with `info` and `clear`) to the `jaxik` subcommands."""
    add_command(
        subparsers,
        "cache",
        "the compiled programs kept on disk: where, how many, whether on and why; or clear them",
        _arguments,
        _run,
    )


def _arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "action",
        nargs="?",
        choices=("info", "clear"),
        default="info",
        help="info (default): folder, size, entries, whether on and why; clear: remove them",
    )


def _size(n: int) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def _run(args: argparse.Namespace) -> int:
    from .. import _cache

    st = _cache.status()
    if args.action == "clear":
        count, size = _cache.clear()
        where = st.folder if st.folder is not None else "no folder"
        print(f"removed {count} compiled programs ({_size(size)}) from {where}")
        return 0
    entries = st.entries()
    print(f"folder:  {st.folder if st.folder is not None else '-'}")
    print(f"status:  {st.reason}")
    print(f"entries: {len(entries)} compiled programs, {_size(st.size())}")
    if st.on:
        minimum = _cache.min_compile_seconds()
        print(f"kept:    programs that take {minimum:g} s or more to compile")
    return 0
