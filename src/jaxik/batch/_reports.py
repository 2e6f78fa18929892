"""A batch run's reports for other programs: `write_report` (JSON: the run, then every clip
with its status, figures and messages) and `write_junit` (JUnit XML, one test case per clip,
which CI systems show as a table of passes and failures)."""

from __future__ import annotations

import json
import os
import signal
import socket
import xml.etree.ElementTree as ET
from pathlib import Path

from .._atomic import atomic_write
from ._control import printable, timestamp
from ._share import Summary

__all__ = ["write_report", "write_junit", "report_data"]

# each clip status as JUnit sees it: a failed clip an error, one short of the thresholds a
# failure, one done before or never reached skipped
_JUNIT = {"failed": "error", "short": "failure", "abandoned": "error"}


def report_data(summary: Summary) -> dict:
    """The JSON report of a run: its totals and every clip, names escaped where they are not
    UTF-8 (`printable`)."""
    clips = [
        {
            **c,
            "clip": printable(c["clip"]),
            "messages": [printable(m) for m in c.get("messages", ())],
        }
        for c in sorted(summary.clips, key=lambda c: c["clip"])
    ]
    counts: dict[str, int] = {}
    for c in clips:
        counts[c["status"]] = counts.get(c["status"], 0) + 1
    return {
        "job": summary.job,
        "finished": timestamp(),
        "host": socket.gethostname(),
        "ok": summary.ok,
        "stopped": None if summary.stopped is None else signal.Signals(summary.stopped).name,
        "done": summary.done,
        "failed": len(summary.failed),
        "short": len(summary.flagged),
        "skipped": summary.skipped,
        "statuses": counts,
        "frames": summary.frames,
        "seconds": round(summary.seconds, 3),
        "processes": summary.processes,
        "compilations": summary.compilations,
        "figures": summary.metrics,
        "notes": [printable(n) for n in summary.notes],
        "clips": clips,
    }


def write_report(summary: Summary, path: str | os.PathLike) -> Path:
    """Write `report_data(summary)` to `path` as JSON, atomically."""
    text = json.dumps(report_data(summary), indent=1, default=float)
    return atomic_write(path, text.encode(), "report")


def write_junit(summary: Summary, path: str | os.PathLike) -> Path:
    """Write the run as JUnit XML to `path`, atomically: one `testcase` per clip (its time,
    its figures as properties), `error` for a clip that failed or was abandoned, `failure`
    for one short of the thresholds, `skipped` for one done before or not reached."""
    data = report_data(summary)
    clips = data["clips"]
    errors = sum(_JUNIT.get(c["status"]) == "error" for c in clips)
    failures = sum(_JUNIT.get(c["status"]) == "failure" for c in clips)
    skipped = sum(c["status"] in ("skipped", "not run") for c in clips)
    suites = ET.Element("testsuites", name=f"jaxik batch {summary.job}")
    suite = ET.SubElement(
        suites,
        "testsuite",
        name=f"jaxik batch {summary.job}",
        tests=str(len(clips)),
        errors=str(errors),
        failures=str(failures),
        skipped=str(skipped),
        time=f"{summary.seconds:.3f}",
        timestamp=data["finished"],
        hostname=data["host"],
    )
    for c in clips:
        case = ET.SubElement(
            suite,
            "testcase",
            classname=f"jaxik.batch.{summary.job}",
            name=c["clip"],
            time=f"{float(c.get('seconds', 0.0)):.3f}",
        )
        figures = c.get("figures") or {}
        if figures:
            props = ET.SubElement(case, "properties")
            for k, v in sorted(figures.items()):
                ET.SubElement(props, "property", name=k, value=f"{v:.6g}")
        text = "\n".join(c.get("messages", ()))
        kind = _JUNIT.get(c["status"])
        if kind is not None:
            ET.SubElement(
                case, kind, message=text.splitlines()[0] if text else c["status"]
            ).text = text
        elif c["status"] in ("skipped", "not run"):
            reason = "not run (the run stopped first)" if c["status"] == "not run" else text
            ET.SubElement(case, "skipped", message=reason or "skipped")
    ET.indent(suites)
    return atomic_write(path, ET.tostring(suites, encoding="utf-8", xml_declaration=True), "report")
