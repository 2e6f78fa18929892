"""`main`: one parser built from every command module's `add_parser`, one error path."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from . import _batch, _edit, _files, _inspect, _studio
from ._common import CLIError, error_message

__all__ = ["main", "build_parser"]

# each adds its commands, in the order `jaxik --help` lists them
COMMAND_MODULES = (_inspect, _files, _edit, _batch, _studio)


def build_parser() -> argparse.ArgumentParser:
    """The `jaxik` parser; every subcommand sets `run(args) -> exit status`."""
    from .._version import __version__

    parser = argparse.ArgumentParser(
        prog="jaxik", description="Differentiable JAX kinematics for character animation."
    )
    parser.add_argument("--version", action="version", version=f"jaxik {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMAND_MODULES:
        module.add_parser(sub)
    return parser


def compilation_cache() -> None:
    """Keep compiled programs on disk, so a second `jaxik edit` or `demo` starts fast.

    The folder is `$XDG_CACHE_HOME/jaxik/jax` (default `~/.cache/jaxik/jax`), private to the
    user (JAX runs what it finds there). `JAX_COMPILATION_CACHE_DIR` chooses another;
    `JAXIK_COMPILATION_CACHE=off` turns it off.
    """
    if os.environ.get("JAXIK_COMPILATION_CACHE", "").lower() in ("off", "0", "no"):
        return
    import jax

    if jax.config.jax_compilation_cache_dir:
        return  # the user chose one
    from pathlib import Path

    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    folder = base / "jaxik" / "jax"
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError:
        return  # a read-only home: compile every time rather than fail
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # JAX keeps only programs that took a second to compile by default; a batch job's FK and
    # leg programs take a fraction of that each, and a process pays all of them at start-up
    shortest = 0.1  # seconds
    jax.config.update("jax_persistent_cache_min_compile_time_secs", shortest)
    # processes this one spawns (`batch --jobs N`) read both from the environment
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(folder)
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(shortest)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 not done, 2 error)."""
    compilation_cache()
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help / --version (0) or a usage error argparse has printed (2)
        return e.code if isinstance(e.code, int) else 2
    try:
        return int(args.run(args))
    except BrokenPipeError:  # the reader went away (`jaxik fk f.bvh | head`): not our error
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 0
    except (CLIError, OSError, ValueError) as e:
        print(f"jaxik: error: {error_message(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxik: interrupted", file=sys.stderr)
        return 130
