"""`jaxik batch JOB IN_DIR OUT_DIR`: a job over every clip of a library (`jaxik.batch`)."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

from ._common import CLIError, add_command

__all__ = ["add_parser"]


def add_parser(subparsers) -> None:
    """Add `batch` (with its jobs as sub-subcommands) to the `jaxik` subcommands."""
    add_command(
        subparsers,
        "batch",
        "run a job over every clip under a folder (fk, cleanup, ik; resumable, multi-process)",
        _add_batch,
        _run_batch,
    )


def _common_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="the library: a folder, searched recursively")
    p.add_argument("output", help="the output folder (created; mirrors the library's layout)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="skip clips already done from the same content and job settings (per the "
        "output's manifest.json)",
    )
    p.add_argument(
        "--jobs", type=int, default=1, help="local processes sharing the files (default 1)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--include",
        action="append",
        default=[],
        metavar="PATTERN",
        help="only clips whose path in the library matches (shell pattern, e.g. 'walks/*'; "
        "repeatable)",
    )
    p.add_argument(
        "--exclude",
        action="append",
        default=[],
        metavar="PATTERN",
        help="leave out clips whose path in the library matches (repeatable)",
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="print what would run and what would be skipped, and why; write nothing",
    )
    p.add_argument(
        "--report",
        metavar="FILE.json",
        help="write a JSON report: the run, and every clip with its status, figures, messages",
    )
    p.add_argument(
        "--junit",
        metavar="FILE.xml",
        help="write the run as JUnit XML (one test case per clip) for CI systems",
    )
    g = p.add_argument_group(
        "several hosts (jax.distributed; the output folder must be shared between them)"
    )
    g.add_argument(
        "--distributed",
        action="store_true",
        help="join a multi-process job; without the three options below, the cluster "
        "environment (SLURM, Open MPI, ...) says who is who",
    )
    g.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    g.add_argument("--num-processes", type=int, help="processes in the job")
    g.add_argument("--process-id", type=int, help="this process's id, 0 .. N-1")
    g.add_argument(
        "--peer-timeout",
        type=float,
        default=120.0,
        metavar="SECONDS",
        help="process 0 takes a process whose share has not changed for this long for dead, "
        "and writes the index of what is done (default 120)",
    )


def _add_batch(p: argparse.ArgumentParser) -> None:
    jobs = p.add_subparsers(dest="job", metavar="JOB", required=True)
    fk = jobs.add_parser(
        "fk",
        help="world positions of every clip as .npz (one per clip, plus index.json)",
        description="World positions (and with --rotations, world rotations) of every frame "
        "of every clip, as float32 .npz files mirroring the library, plus index.json.",
    )
    _common_options(fk)
    fk.add_argument("--rotations", action="store_true", help="also write world rotations")
    fk.add_argument(
        "--chunk", type=int, default=4096, help="frames per FK call (bounds memory; default 4096)"
    )

    cl = jobs.add_parser(
        "cleanup",
        help="foot-skate cleanup of every clip, written as BVH (plus index.json)",
        description="Hold every planted foot (and toe) still at one point over its detected "
        "ground contact, changing nothing outside the contacts and their ease: by default "
        "with closed-form leg IK on smoothly eased foot targets (the root lowered where a "
        "leg cannot reach), or with --method edit by a whole-body displacement-map edit "
        "(jaxik.edit) in overlapping windows. Each clip is written as BVH mirroring the "
        "library, with its foot skate (horizontal travel of the feet during contacts) before "
        "and after in index.json and the summary.",
    )
    _common_options(cl)
    cl.add_argument(
        "--method",
        choices=("legs", "edit"),
        default="legs",
        help="legs: only the legs (and the root's height) move, fast; edit: jaxik.edit on "
        "windows, the whole body may move (default legs)",
    )
    cl.add_argument(
        "--ease",
        type=float,
        default=0.15,
        metavar="SECONDS",
        help="blend each hold in and out over this long (default 0.15 s; at least 3 frames)",
    )
    cl.add_argument(
        "--tol",
        type=float,
        default=5e-4,
        metavar="HEIGHTS",
        help="how close a held bone must come to its point, in standing heights (default 0.0005)",
    )
    cl.add_argument(
        "--limb-excess",
        type=float,
        default=1.0,
        metavar="RATIO",
        help="flag a clip whose hip or knee turns faster than this many times its bound, twice "
        "the input's fastest plus what the plants ask (default 1); a knee bent through straight "
        "where the input's is not is always flagged",
    )
    cl.add_argument(
        "--window",
        type=int,
        default=512,
        help="--method edit: frames per edit; clips are edited in overlapping windows of this "
        "many frames, so a library compiles once per rig (default 512)",
    )
    cl.add_argument(
        "--overlap", type=int, default=32, help="frames neighbouring windows share (default 32)"
    )
    cl.add_argument(
        "--ik-steps",
        type=int,
        default=5,
        help="--method edit: IK iterations per level (default 5)",
    )
    cl.add_argument(
        "--chunk",
        type=int,
        default=4096,
        help="--method legs: a BVH file is read and written this many frames at a time, "
        "keeping only its legs' and feet's columns whole (bounds memory; default 4096)",
    )

    ik = jobs.add_parser(
        "ik",
        help="fit a skeleton to joint trajectories (.npz/.csv), written as BVH with residuals",
        description="Fit the skeleton's rotations and root to every trajectory file of the "
        "library: .npz (positions (frames, joints, 3) with names, as batch fk writes, or one "
        "(frames, 3) array per joint), .csv (columns NAME.x NAME.y NAME.z, optional frame or "
        "time column; an empty cell is a missing joint), or another rig's .bvh/.ikf/.gltf/.glb "
        "(its joints' world positions). Joints match bones by name (namespace, case and "
        "separators aside) or through --map. Each clip is written as BVH with its residuals "
        "(.residuals.npz), and index.json lists the residuals per clip.",
    )
    _common_options(ik)
    ik.add_argument(
        "--skeleton", required=True, metavar="FILE", help="the rig to fit (.bvh, .ikf, .gltf, .glb)"
    )
    ik.add_argument(
        "--map",
        metavar="JSON",
        help='a JSON object of joint names to bone names ({"left_wrist": "LeftHand", ...}; '
        "null leaves a joint out)",
    )
    ik.add_argument(
        "--scale",
        default="1",
        help="multiply the positions by this (e.g. 100 for metres onto a centimetre rig), or "
        "'auto' for the skeleton's bone lengths over the trajectories' (default 1)",
    )
    ik.add_argument(
        "--fps", type=float, help="frame rate when the files do not give one (default 30)"
    )
    ik.add_argument(
        "--window", type=int, default=256, help="frames per solve (one compiled program; 256)"
    )
    ik.add_argument("--steps", type=int, default=5, help="solver iterations per frame (5)")
    ik.add_argument(
        "--tol",
        type=float,
        default=0.01,
        metavar="SIZES",
        help="residual, in skeleton sizes, beyond which a frame counts as off (default 0.01)",
    )


def _run_batch(args: argparse.Namespace) -> int:
    from .. import batch
    from ..batch import printable, timestamp

    src, out = Path(args.input), Path(args.output)
    if not src.is_dir():
        raise CLIError(f"{src} is not a folder" if src.exists() else f"no such folder: {src}")
    if args.jobs < 1:
        raise CLIError(f"--jobs must be at least 1, got {args.jobs}")
    if args.job == "fk":
        if args.chunk < 1:
            raise CLIError(f"--chunk must be a positive number of frames, got {args.chunk}")
        job = batch.FK(rotations=args.rotations, chunk=args.chunk)
    elif args.job == "cleanup":
        try:
            job = batch.Cleanup(
                window=args.window,
                overlap=args.overlap,
                ease=args.ease,
                tol=args.tol,
                ik_steps=args.ik_steps,
                method=args.method,
                chunk=args.chunk,
                limb_excess=args.limb_excess,
            )
        except ValueError as e:
            raise CLIError(str(e)) from None
    elif args.job == "ik":
        job = _ik_job(args)
    else:  # pragma: no cover - argparse only offers the jobs above
        raise CLIError(f"unknown job {args.job!r}")
    select = {"include": args.include, "exclude": args.exclude}
    # a file name that is not UTF-8 is printed escaped, never the end of the run
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(AttributeError, ValueError):
            stream.reconfigure(errors="backslashreplace")
    if args.dry_run:
        try:
            planned = batch.plan(job, src, out, resume=args.resume, **select)
        except ValueError as e:
            raise CLIError(str(e)) from None
        for rel, what in planned:
            print(printable(f"{rel}: {what}"))
        runs = sum(what.startswith("run") for _, what in planned)
        print(f"dry run: {runs} of {len(planned)} clips would run; nothing written")
        return 0
    if not args.peer_timeout > 0:
        raise CLIError(
            f"--peer-timeout must be a positive number of seconds, got {args.peer_timeout}"
        )
    progress = not args.no_progress and sys.stderr.isatty()
    process = None
    named = (args.coordinator, args.num_processes, args.process_id)
    if args.distributed or any(v is not None for v in named):
        if args.jobs != 1:
            raise CLIError("--jobs and --distributed do not combine: start one process per share")
        process = batch.distributed(*named)
    stamped = not sys.stdout.isatty()  # a log file, where each line says when

    def say(text: str, stream=None) -> None:
        for line in printable(text).splitlines():
            print(f"{timestamp()} {line}" if stamped else line, file=stream or sys.stdout)
        (stream or sys.stdout).flush()

    try:
        summary = batch.run(
            job,
            src,
            out,
            resume=args.resume,
            jobs=args.jobs,
            progress=progress,
            process=process,
            log=lambda text: say(f"jaxik batch: {text}", sys.stderr),
            peer_timeout=args.peer_timeout,
            **select,
        )
        status = 0 if summary.ok else 1
    except batch.Stopped as e:
        if e.summary is None:  # stopped before the first clip: nothing to sum up
            say(f"jaxik batch: {e} before any clip was done", sys.stderr)
            return e.exit_status
        summary, status = e.summary, e.exit_status
    say(summary.text())
    for path, write in ((args.report, batch.write_report), (args.junit, batch.write_junit)):
        if path:
            write(summary, path)
    return status


def _ik_job(args: argparse.Namespace):
    import json

    from .. import batch
    from ..io import load_character

    path = Path(args.skeleton)
    try:
        skeleton = load_character(path).skeleton
    except (OSError, ValueError) as e:
        raise CLIError(f"--skeleton: {e}") from None
    mapping = None
    if args.map:
        try:
            mapping = json.loads(Path(args.map).read_text())
        except OSError as e:
            raise CLIError(f"--map: cannot read {args.map}: {e.strerror or e}") from None
        except json.JSONDecodeError as e:
            raise CLIError(f"--map: {args.map} line {e.lineno}: not JSON ({e.msg})") from None
        bad = not isinstance(mapping, dict) or any(
            not isinstance(k, str) or not (v is None or isinstance(v, str))
            for k, v in mapping.items()
        )
        if bad:
            raise CLIError(f"--map: {args.map} must be a JSON object of joint names to bone names")
        unknown = sorted(v for v in mapping.values() if v and v not in skeleton.names)
        if unknown:
            raise CLIError(
                f"--map: {args.map} names bones the skeleton {path.name} lacks: "
                f"{', '.join(unknown[:5])}"
            )
    scale = args.scale
    if scale != "auto":
        try:
            scale = float(scale)
        except ValueError:
            raise CLIError(f"--scale must be a positive number or 'auto', got {scale!r}") from None
    try:
        return batch.IK(
            skeleton,
            mapping=mapping,
            scale=scale,
            fps=args.fps,
            window=args.window,
            steps=args.steps,
            tol=args.tol,
        )
    except ValueError as e:
        raise CLIError(str(e)) from None
