"""`main`: one parser built from every command module's `add_parser`, one error path.

Compiled programs are kept on disk (`jaxik._cache`, set up by `import jaxik` at the first
program compiled), so a second `jaxik edit` or `demo` starts fast."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from . import _batch, _cache, _edit, _files, _inspect, _studio
from ._common import CLIError, error_message

__all__ = ["main", "build_parser"]

# each adds its commands, in the order `jaxik --help` lists them
COMMAND_MODULES = (_inspect, _files, _edit, _batch, _studio, _cache)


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


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 not done, 2 error)."""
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
