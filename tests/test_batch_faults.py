"""`jaxik batch` left running overnight: real runs killed at a few points (the parent by
SIGKILL, SIGTERM and SIGINT; a worker by SIGKILL and SIGTERM; a peer of a multi-host job), and
after each no process is left, a `--resume` leaves no temporary file, every output equals a
clean run's and the manifest and index agree. Also: a file replaced while it is read, settings
changed between runs, file names that are not UTF-8, and the output folder's lock.

The library is cut from the shared CMU take (or, where ../shared is absent, from the built-in
walk): a few dozen short clips, so that `batch fk` spends its time on the run's machinery."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import jaxik
from conftest import BVH_DIR
from jaxik import batch
from jaxik.examples import default_character

CHUNK = 64
CLIPS = 36
CLI = [
    sys.executable,
    "-c",
    "import sys; from jaxik.cli import main; sys.exit(main(sys.argv[1:]))",
]


def _bvh_rows(path: Path) -> tuple[str, list[str], str]:
    text = path.read_text()
    head, motion = text.split("MOTION", 1)
    lines = [line for line in motion.splitlines() if line.strip()]
    frame_time = next(line for line in lines if line.startswith("Frame Time"))
    rows = [line for line in lines if not line.startswith(("Frames", "Frame Time"))]
    return head + "MOTION\n", rows, frame_time


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    """CLIPS clips of 120-190 frames (cut from the CMU take's text, or the built-in walk)."""
    root = tmp_path_factory.mktemp("faults") / "lib"
    (root / "takes").mkdir(parents=True)
    cmu = BVH_DIR / "cmu_01_01.bvh"
    if cmu.exists():
        head, rows, frame_time = _bvh_rows(cmu)
    else:
        c = default_character(240, 30.0)
        jaxik.save_bvh(root / "walk.tmp.txt", c.skeleton, c.motion)
        head, rows, frame_time = _bvh_rows(root / "walk.tmp.txt")
        (root / "walk.tmp.txt").unlink()
    for k in range(CLIPS):
        n = 120 + 2 * k
        a = (37 * k) % max(len(rows) - n, 1)
        text = head + f"Frames: {n}\n{frame_time}\n" + "\n".join(rows[a : a + n]) + "\n"
        (root / ("takes" if k % 3 else ".") / f"c{k:02d}.bvh").write_text(text)
    return root


def _positions(out: Path) -> dict[str, np.ndarray]:
    found = {}
    for p in sorted(out.rglob("*.npz")):
        with np.load(p) as z:
            found[p.relative_to(out).as_posix()] = z["positions"]
    return found


@pytest.fixture(scope="module")
def reference(library, tmp_path_factory):
    """A clean run's outputs, which every run below must end up equal to."""
    out = tmp_path_factory.mktemp("reference")
    s = batch.run(batch.FK(chunk=CHUNK), library, out)
    assert s.ok and s.done == CLIPS
    return _positions(out)


def _children(pid: int) -> set[int]:
    """The processes whose parent is `pid` (Linux /proc)."""
    found = set()
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            text = status.read_text()
        except OSError:
            continue
        ppid = next((line.split()[1] for line in text.splitlines() if line.startswith("PPid")), "")
        if ppid == str(pid):
            found.add(int(status.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "State:\tZ" not in text  # a zombie has ended; only its parent's wait is missing


def _wait_gone(pids, timeout: float = 20.0) -> float:
    t0 = time.monotonic()
    while any(_alive(p) for p in pids):
        assert time.monotonic() - t0 < timeout, [p for p in pids if _alive(p)]
        time.sleep(0.05)
    return time.monotonic() - t0


def _wait_for(what, proc, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not what():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout, "the run made no progress"
        time.sleep(0.02)


def _leftovers(out: Path) -> list[str]:
    return sorted(
        p.name for p in out.rglob("*") if p.name.endswith(".tmp") or p.name.startswith("manifest-")
    )


def _check_consistent(out: Path) -> dict:
    """The manifest's done clips have their outputs, each loadable; the index lists exactly
    them. Returns the manifest's entries."""
    manifest = json.loads((out / "manifest.json").read_text())
    done = {rel: e for rel, e in manifest["clips"].items() if e["status"] == "done"}
    for rel, e in done.items():
        for o in e["outputs"]:
            with np.load(out / o) as z:
                assert z["positions"].shape[0] == e["frames"], rel
    index = json.loads((out / "index.json").read_text())
    assert sorted(c["clip"] for c in index["clips"]) == sorted(done)
    return manifest["clips"]


def _resume_and_compare(library, out, reference) -> batch.Summary:
    notes: list[str] = []
    s = batch.run(batch.FK(chunk=CHUNK), library, out, resume=True, log=notes.append)
    assert s.ok, s.text()
    s.notes = notes
    assert _leftovers(out) == [], _leftovers(out)
    assert not (out / "jaxik-batch.lock").exists()
    got = _positions(out)
    assert sorted(got) == sorted(reference)
    for rel, want in reference.items():
        np.testing.assert_array_equal(got[rel], want, err_msg=rel)
    entries = _check_consistent(out)
    assert len(entries) == CLIPS and all(e["status"] == "done" for e in entries.values())
    return s


def _start(library, out, *extra) -> subprocess.Popen:
    args = ["batch", "fk", str(library), str(out), "--chunk", str(CHUNK), "--no-progress"]
    return subprocess.Popen(
        [*CLI, *args, *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _outputs(out: Path) -> int:
    return sum(1 for _ in out.rglob("*.npz")) if out.exists() else 0


@pytest.mark.parametrize(
    "sig, after", [("SIGKILL", 2), ("SIGKILL", 14), ("SIGTERM", 8), ("SIGINT", 5)]
)
def test_the_parent_killed_or_stopped_leaves_no_process_and_resumes_clean(
    library, reference, tmp_path, sig, after
):
    out, report = tmp_path / "out", tmp_path / "run.json"
    proc = _start(library, out, "--jobs", "2", "--report", str(report))
    _wait_for(lambda: _outputs(out) >= after, proc)
    pids = {proc.pid, *_children(proc.pid)}  # the worker and multiprocessing's tracker
    assert len(pids) >= 2, pids
    if sig == "SIGTERM":  # while it runs, a second run on the folder is refused
        with pytest.raises(batch.LockError, match=f"in use .*pid {proc.pid} on host"):
            batch.run(batch.FK(chunk=CHUNK), library, out)
    proc.send_signal(getattr(signal, sig))
    stdout, stderr = proc.communicate(timeout=120)
    _wait_gone(pids)
    if sig == "SIGKILL":
        assert proc.returncode == -signal.SIGKILL
    else:
        # an orderly stop: the shell's status, a summary, a consistent manifest and index
        assert proc.returncode == 128 + getattr(signal, sig), (stdout, stderr)
        assert f"(stopped by {sig})" in stdout and "Traceback" not in stderr, (stdout, stderr)
        entries = _check_consistent(out)
        complete = json.loads((out / "manifest.json").read_text())["complete"]
        assert len(entries) == CLIPS or not complete
        assert _leftovers(out) == [] and not (out / "jaxik-batch.lock").exists()
        # the report lists every clip: done, abandoned in flight, or not reached
        data = json.loads(report.read_text())
        assert data["stopped"] == sig and not data["ok"] and len(data["clips"]) == CLIPS
        statuses = [c["status"] for c in data["clips"]]
        assert set(statuses) <= {"done", "abandoned", "not run"}, statuses
        assert statuses.count("done") == sum(e["status"] == "done" for e in entries.values())
    done_before = sum(e.get("status") == "done" for e in batch.Manifest(out, "fk").entries.values())
    s = _resume_and_compare(library, out, reference)
    if sig == "SIGKILL":
        # the dead parent's lock is taken over, with a message naming it
        assert any(f"lock of pid {proc.pid}" in n for n in s.notes), s.notes
    else:
        assert s.skipped == done_before and s.done == CLIPS - done_before


WORKER_SCRIPT = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from jaxik import batch

    class Slow(batch.FK):
        # each clip a little slower, and this process's first waits for the spawned one's
        # first (its start takes seconds, more on a loaded machine), so that the spawned one
        # has clips to do; a marker's name (made at once, unlike its content) says who does
        # which
        def __init__(self, **kw):
            super().__init__(**kw)
            self._parent = os.getpid()

        def run_clip(self, data, clip, out_dir):
            marks, me = Path(sys.argv[3]), os.getpid()
            (marks / f"{me}-{clip.rel.replace('/', '_')}").touch()
            t0 = time.monotonic()
            while me == self._parent and time.monotonic() - t0 < 120:
                if any(not m.name.startswith(f"{me}-") for m in marks.iterdir()):
                    break
                time.sleep(0.05)
            time.sleep(0.1)
            return super().run_clip(data, clip, out_dir)

    if __name__ == "__main__":
        s = batch.run(Slow(chunk=int(sys.argv[4])), sys.argv[1], sys.argv[2], jobs=2)
        print(s.text())
        sys.exit(0 if s.ok else 1)
    """
)


@pytest.mark.parametrize("sig", ["SIGKILL", "SIGTERM"])
def test_a_dead_worker_is_named_with_its_clip_and_the_others_finish(
    library, reference, tmp_path, sig
):
    script, marks, out = tmp_path / "slow.py", tmp_path / "marks", tmp_path / "out"
    script.write_text(WORKER_SCRIPT)
    marks.mkdir()
    proc = subprocess.Popen(
        [sys.executable, str(script), str(library), str(out), str(marks), str(CHUNK)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    def workers():
        return {int(p.name.split("-")[0]) for p in marks.iterdir()} - {proc.pid}

    _wait_for(lambda: workers(), proc)
    (worker,) = workers()
    os.kill(worker, getattr(signal, sig))
    stdout, stderr = proc.communicate(timeout=180)
    _wait_gone([worker])
    held = [p.name.split("-", 1)[1] for p in marks.iterdir() if p.name.startswith(f"{worker}-")]
    cause = "killed by signal 9 (SIGKILL" if sig == "SIGKILL" else "stopped by SIGTERM"
    failed = [line for line in stdout.splitlines() if line.startswith("  failed: ")]
    # the clip the worker held is the one failure, named with what ended the process; the
    # other clips are done by the parent, and the index lists them
    assert proc.returncode == 1, (stdout, stderr)
    assert len(failed) == 1 and f"abandoned: process 1 {cause}" in failed[0], stdout
    lost = failed[0].split(": ")[1]
    assert lost.replace("/", "_") in held, (lost, held)
    entries = _check_consistent(out)
    assert sum(e["status"] == "done" for e in entries.values()) == CLIPS - 1
    assert entries[lost]["status"] == "failed"
    assert f"process 1 (pid {worker}) {cause}" in stderr
    s = _resume_and_compare(library, out, reference)
    assert s.done == 1 and s.skipped == CLIPS - 1


SLOW_START_SCRIPT = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path

    if __name__ == "__mp_main__":  # a spawned worker importing this script: a long import,
        Path(sys.argv[3]).write_text(str(os.getpid()))  # as JAX's is on a loaded machine
        time.sleep(120)

    from jaxik import batch

    if __name__ == "__main__":
        batch.run(batch.FK(chunk=int(sys.argv[4])), sys.argv[1], sys.argv[2], jobs=2)
    """
)


def test_a_worker_still_importing_when_its_parent_dies_is_gone_within_a_second(library, tmp_path):
    """The parent is killed while its spawned worker is still importing the calling script
    (where JAX is imported): the worker goes at once, not after its imports, and writes
    nothing."""
    script, mark, out = tmp_path / "slow_start.py", tmp_path / "worker.pid", tmp_path / "out"
    script.write_text(SLOW_START_SCRIPT)
    proc = subprocess.Popen(
        [sys.executable, str(script), str(library), str(out), str(mark), str(CHUNK)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    _wait_for(lambda: mark.exists() and mark.read_text(), proc)
    worker = int(mark.read_text())
    assert worker in _children(proc.pid)
    proc.kill()
    proc.communicate(timeout=60)
    # 1 s is the aim (the parent-death signal is at once, the poll 0.2 s); 5 s leaves room
    # for a loaded machine, against the two minutes the worker would sleep through
    assert _wait_gone([worker], timeout=5.0) < 5.0
    assert not [p for p in out.rglob("*") if p.name.startswith("manifest-1-")]


def test_a_dead_peer_of_a_multi_host_job_leaves_an_index_of_what_is_done(
    library, reference, tmp_path
):
    """Two processes joined by `jax.distributed` on loopback; process 1 is killed once it has
    written an output. Process 0 finishes its share, takes the silent peer for dead, merges
    what it did and writes the index and the whole job's summary."""
    out = tmp_path / "hosts"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [
        _start(library, out, "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
               "--process-id", str(k), "--peer-timeout", "3")
        for k in range(2)
    ]  # fmt: skip
    share = out / "manifest-1-of-2.journal"

    def started() -> bool:
        return share.exists() and b'"entry"' in share.read_bytes()

    _wait_for(started, procs[1])
    procs[1].kill()
    procs[1].communicate(timeout=60)
    stdout, stderr = procs[0].communicate(timeout=180)
    assert procs[0].returncode == 1, (stdout, stderr)
    assert "process 1 of 2 has not been heard of for 3 s" in stdout, stdout
    assert "2 processes" in stdout
    entries = _check_consistent(out)
    done = [rel for rel, e in entries.items() if e["status"] == "done"]
    assert 1 <= len(done) < CLIPS
    assert not list(out.glob("manifest-*"))
    s = _resume_and_compare(library, out, reference)
    assert s.skipped == len(done)


class Replacing(batch.FK):
    """FK that replaces one input file with other content right after reading it: what a
    take re-exported while a run processes it looks like."""

    def __init__(self, target: Path, content: bytes, **kw):
        super().__init__(**kw)
        self._target, self._content, self._replaced = target, content, False

    def run_clip(self, data, clip, out_dir):
        outcome = super().run_clip(data, clip, out_dir)
        if clip.path == self._target and not self._replaced:
            self._replaced = True
            tmp = self._target.with_name("new.part")
            tmp.write_bytes(self._content)
            os.replace(tmp, self._target)
        return outcome


def test_a_file_replaced_while_it_is_read_is_done_from_what_it_became(library, reference, tmp_path):
    lib = tmp_path / "lib"
    lib.mkdir()
    for name in ("c00.bvh", "c03.bvh", "c06.bvh"):
        (lib / name).write_bytes((library / name).read_bytes())
    new = (library / "c06.bvh").read_bytes()
    out = tmp_path / "out"
    s = batch.run(Replacing(lib / "c03.bvh", new, chunk=CHUNK), lib, out)
    assert s.ok and s.done == 3
    # the output and the recorded hash are both of the content the file has now
    with np.load(out / "c03.bvh.npz") as z:
        np.testing.assert_array_equal(z["positions"], reference["c06.bvh.npz"])
    recorded = batch.Manifest(out, "fk").entries["c03.bvh"]["digest"]
    assert recorded == hashlib.sha256(new).hexdigest()
    again = batch.run(batch.FK(chunk=CHUNK), lib, out, resume=True)
    assert again.skipped == 3 and again.done == 0


def test_changed_settings_are_redone_and_named(library, tmp_path, capsys):
    lib = tmp_path / "lib"
    lib.mkdir()
    for name in ("c00.bvh", "c03.bvh"):
        (lib / name).write_bytes((library / name).read_bytes())
    out = tmp_path / "out"
    assert batch.run(batch.FK(chunk=CHUNK), lib, out).done == 2
    saved = json.loads((out / "manifest.json").read_text())
    (values,) = saved["settings"].values()
    assert values["rotations"] is False and values["chunk"] == CHUNK
    assert values["jaxik"] == jaxik.__version__ and values["job"] == "fk"
    planned = batch.plan(batch.FK(chunk=CHUNK, rotations=True), lib, out, resume=True)
    assert planned == [
        (n, "run: settings changed (rotations: False -> True)") for n in ("c00.bvh", "c03.bvh")
    ]
    # the command line's --rotations --resume redoes every clip, with rotations
    args = ["batch", "fk", str(lib), str(out), "--chunk", str(CHUNK), "--no-progress"]
    assert jaxik.cli.main([*args, "--rotations", "--resume"]) == 0
    assert "2 done" in capsys.readouterr().out
    with np.load(out / "c03.bvh.npz") as z:
        assert z["rotations"].shape[:2] == z["positions"].shape[:2]
    assert jaxik.cli.main([*args, "--rotations", "--resume"]) == 0
    assert "0 done, 0 failed, 2 skipped" in capsys.readouterr().out


def test_file_names_that_are_not_utf8_are_escaped_and_never_end_the_run(library, tmp_path, capsys):
    lib = tmp_path / "lib"
    lib.mkdir()
    good, bad = os.fsdecode(b"caf\xe9.bvh"), os.fsdecode(b"bad\xff.bvh")
    (lib / good).write_bytes((library / "c00.bvh").read_bytes())
    (lib / bad).write_text("HIERARCHY\nROOT Hips {\n")
    out, report, junit = tmp_path / "out", tmp_path / "run.json", tmp_path / "run.xml"
    args = ["batch", "fk", str(lib), str(out), "--no-progress"]
    code = jaxik.cli.main([*args, "--report", str(report), "--junit", str(junit)])
    printed = capsys.readouterr().out
    assert code == 1
    assert "1 done, 1 failed" in printed and "failed: bad\\xff.bvh" in printed, printed
    assert (out / (good + ".npz")).exists()
    data = json.loads(report.read_text())
    by_name = {c["clip"]: c for c in data["clips"]}
    assert by_name["caf\\xe9.bvh"]["status"] == "done" and by_name["caf\\xe9.bvh"]["frames"] == 120
    assert by_name["bad\\xff.bvh"]["status"] == "failed"
    assert "bad" in by_name["bad\\xff.bvh"]["messages"][0]
    xml = junit.read_text(encoding="utf-8")
    assert 'tests="2" errors="1"' in xml and 'name="bad\\xff.bvh"' in xml
    # a log file (stdout not a terminal) gets a timestamp on every line
    assert all(line[:4].isdigit() and "T" in line[:20] for line in printed.splitlines())
    assert jaxik.cli.main([*args, "--dry-run"]) == 0
    assert "caf\\xe9.bvh: run" in capsys.readouterr().out


def _one_clip_and_its_lock(library, tmp_path):
    """A library of one clip, its output folder, and where that folder's lock file goes."""
    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / "c00.bvh").write_bytes((library / "c00.bvh").read_bytes())
    out = tmp_path / "out"
    out.mkdir()
    return lib, out, out / "jaxik-batch.lock"


def test_the_lock_refuses_a_live_run_and_takes_over_a_dead_ones(library, tmp_path):
    lib, out, lock = _one_clip_and_its_lock(library, tmp_path)
    here = socket.gethostname()
    lock.write_text(json.dumps({"pid": os.getpid(), "host": here}))
    with pytest.raises(batch.LockError, match=f"pid {os.getpid()} on host {here}"):
        batch.run(batch.FK(), lib, out)
    lock.write_text(json.dumps({"pid": 12345, "host": "another-host"}))
    code = jaxik.cli.main(["batch", "fk", str(lib), str(out), "--no-progress"])
    assert code == 2 and lock.exists()  # another host's run cannot be seen from here: kept
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    lock.write_text(json.dumps({"pid": gone.pid, "host": here}))
    notes: list[str] = []
    s = batch.run(batch.FK(), lib, out, log=notes.append)
    assert s.ok and s.done == 1 and not lock.exists()
    assert notes == [f"{lock}: taking over the lock of pid {gone.pid} on {here}, which is "
                     "gone (a stopped run)"]  # fmt: skip
    assert any("taking over" in n for n in s.notes)


def test_another_hosts_lock_is_kept_while_renewed_and_taken_over_once_stale(library, tmp_path):
    """A lock from another host is judged by how long ago its time stamp was renewed, by the
    folder's clock: refused while fresh (and when stamped in the future, another clock's),
    taken over, with a note, once unrenewed for ten minutes."""
    lib, out, lock = _one_clip_and_its_lock(library, tmp_path)
    lock.write_text(json.dumps({"pid": 12345, "host": "another-host"}))
    with pytest.raises(batch.LockError, match="renewed 0 s ago; taken over once not renewed"):
        batch.run(batch.FK(), lib, out)
    now = time.time()
    os.utime(lock, (now + 3600, now + 3600))
    with pytest.raises(batch.LockError, match="pid 12345 on host another-host"):
        batch.run(batch.FK(), lib, out)
    os.utime(lock, (now - 700, now - 700))
    notes: list[str] = []
    s = batch.run(batch.FK(), lib, out, log=notes.append)
    assert s.ok and s.done == 1 and not lock.exists()
    taken = [n for n in notes if "taking over" in n]
    assert len(taken) == 1 and "pid 12345 on another-host, not renewed for 70" in taken[0]
    assert not list(out.glob(".jaxik-clock.*"))  # the clock's probe file is gone


def test_a_held_lock_is_renewed_and_a_run_whose_lock_was_taken_stops(tmp_path):
    """The holder renews its lock's time stamp; when another run has taken the lock over (this
    one was suspended past the stale time), it says so and stops as on SIGTERM."""
    # internal: the lock with a renewal period of tenths of a second, as no run waits minutes
    from jaxik.batch._control import OutputLock

    lock = OutputLock(tmp_path, renew=0.05).acquire("fk")
    try:
        os.utime(lock.path, (0, 0))
        deadline = time.time() + 10
        while lock.path.stat().st_mtime < 1 and time.time() < deadline:
            time.sleep(0.02)
        assert lock.path.stat().st_mtime > time.time() - 60
    finally:
        lock.release()
    assert not lock.path.exists() and lock._renewer is None
    holder = textwrap.dedent(
        f"""
        import time
        from jaxik.batch._control import OutputLock
        OutputLock({str(tmp_path)!r}, renew=0.05).acquire("fk", lambda m: print(m, flush=True))
        print("held", flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", holder], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "held"
    (tmp_path / "jaxik-batch.lock").write_text(json.dumps({"pid": 777, "host": "another-host"}))
    said, _ = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGTERM
    assert "lock was taken over (by pid 777 on host another-host)" in said and "stopping" in said


def test_a_process_killed_while_the_cgroup_counted_an_oom_kill_is_said_to_be_out_of_memory(
    monkeypatch,
):
    """The out-of-memory killer's SIGKILL looks like any other; the memory cgroup's count of
    OOM kills, read when the processes start and when one dies, tells them apart."""
    # internal: no test can run a worker out of memory; the count is read through this
    from jaxik.batch import _control  # isort: skip

    monkeypatch.setattr(_control, "oom_kills", lambda: 4)
    assert _control.exit_cause(-9, 3) == (
        "killed by signal 9 (SIGKILL): out of memory (the kernel's OOM killer)"
    )
    assert _control.exit_cause(-9, 4) == "killed by signal 9 (SIGKILL)"
    monkeypatch.setattr(_control, "oom_kills", lambda: None)  # a system that does not say
    assert _control.exit_cause(-9, None).endswith("out of memory, or killed by hand")
    assert _control.exit_cause(-15, 4) == "killed by signal 15 (SIGTERM)"
    assert _control.exit_cause(1) == "exited with status 1"
