"""`jaxik studio [FILE]`: the authoring tool in the browser (`jaxik.studio`)."""

from __future__ import annotations

import argparse

from ._common import CLIError, add_command

__all__ = ["add_parser"]


def add_parser(subparsers) -> None:
    add_command(
        subparsers,
        "studio",
        "open the authoring tool in the browser on FILE (.bvh, .glb/.gltf, .ikf) or the "
        "built-in character",
        _arguments,
        _run,
    )


def _arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", nargs="?", help="the character or clip (default: the built-in one)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080, or the next free)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1; another lets other machines in: a warning)",
    )
    p.add_argument(
        "--out", default="jaxik-studio", help="folder for exports (default ./jaxik-studio)"
    )
    p.add_argument(
        "--max-upload-mb", type=float, default=64.0, help="largest upload accepted (default 64)"
    )
    p.add_argument("--state", help="rewrite this JSON file with the document's state on changes")
    p.add_argument(
        "--no-warm-up", action="store_true", help="do not compile the live IK at start-up"
    )


def _run(args: argparse.Namespace) -> int:
    if not 0 < args.port < 65536:
        raise CLIError(f"--port must be 1 to 65535, got {args.port}")
    if not args.max_upload_mb > 0:
        raise CLIError(f"--max-upload-mb must be positive, got {args.max_upload_mb}")
    from ..studio import StudioError, serve

    try:
        serve(
            args.file,
            host=args.host,
            port=args.port,
            out=args.out,
            state_file=args.state,
            upload_limit=int(args.max_upload_mb * 2**20),
            warm_up=not args.no_warm_up,
        )
    except StudioError as e:
        raise CLIError(str(e)) from None
    return 0
