"""The batch engine's bookkeeping, with a job that compiles nothing: the manifest's journal
(constant cost per clip, replayed after a crash), resuming an interrupted run, clips hashed
only by the process that does them; and the batch programs' compiler options."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxik import batch

# internal: the batch programs' compile options, checked against plain jax.jit
from jaxik import _xla  # isort: skip

# internal: the hashing find_clips must not do, counted
from jaxik.batch import _library  # isort: skip


class Copy:
    """Copies each `.txt` clip, upper-cased; raises KeyboardInterrupt at the clip named
    `stop_at` (what Ctrl-C does mid-run)."""

    name = "copy"
    suffixes = (".txt",)

    def __init__(self, stop_at=None, fail_at=None, share=False, spawned_interrupt=False):
        self.stop_at, self.fail_at = stop_at, fail_at
        # `share`: this process's first clip waits until a spawned one has done a clip, so
        # that the run is shared whatever the machine's speed; `spawned_interrupt`: a spawned
        # process is interrupted at its first clip, and this one takes 0.1 s a clip
        self.parent = os.getpid() if share or spawned_interrupt else None
        self.spawned_interrupt = spawned_interrupt
        self.seen: list[str] = []

    def load(self, clip):
        return clip.path.read_text()

    def settings(self):
        return {}  # the attributes above steer the test, not the outputs

    def run_clip(self, text, clip, out_dir):
        if clip.rel == self.stop_at:
            raise KeyboardInterrupt
        if clip.rel == self.fail_at:
            raise ValueError(f"{clip.rel}: no good")
        self.seen.append(clip.rel)
        if self.parent is not None:
            (out_dir / (clip.rel + ".pid")).write_text(str(os.getpid()))
        if self.spawned_interrupt and os.getpid() != self.parent:
            raise KeyboardInterrupt
        if self.spawned_interrupt:
            time.sleep(0.1)
        if os.getpid() == self.parent and len(self.seen) == 1:
            t0 = time.monotonic()
            while not any(
                p.read_text() not in ("", str(self.parent)) for p in out_dir.glob("*.pid")
            ):
                assert time.monotonic() - t0 < 120, "no spawned process did a clip"
                time.sleep(0.05)
        (out_dir / (clip.rel + ".out")).write_text(text.upper())
        return batch.Outcome([clip.rel + ".out"], len(text))


@pytest.fixture
def library(tmp_path):
    root = tmp_path / "lib"
    root.mkdir()
    for k in range(12):
        (root / f"c{k:02d}.txt").write_text(f"clip {k} " * (k + 1))
    return root


def test_recording_a_clip_appends_one_journal_line_and_rewrites_nothing(tmp_path, library):
    clips = batch.find_clips(library, (".txt",))
    m = batch.Manifest(tmp_path, "copy")
    m.save()
    saved = (tmp_path / "manifest.json").read_bytes()
    size = 0
    for k, clip in enumerate(clips):
        m.record(clip, status="done", outputs=[], frames=k)
        line = json.dumps({"job": "copy", "clip": clip.rel, "entry": m.entries[clip.rel]}).encode()
        size += len(line) + 1
        assert m.journal.stat().st_size == size  # one line, whatever came before
    assert (tmp_path / "manifest.json").read_bytes() == saved
    # a reader (a resumed run) sees every recorded clip, and a line a crash cut short is skipped
    with open(m.journal, "ab") as f:
        f.write(b'{"job": "copy", "clip": "c99.txt", "ent')
    again = batch.Manifest(tmp_path, "copy")
    assert again.entries == m.entries and not again.complete
    m.complete = True
    m.save()
    assert not m.journal.exists()
    final = json.loads((tmp_path / "manifest.json").read_text())
    assert final["complete"] and final["clips"] == m.entries
    assert batch.Manifest(tmp_path, "other").entries == {}  # another job's journal is not read


def test_an_interrupted_run_resumes_where_it_stopped(tmp_path, library):
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt) as stopped:
        batch.run(Copy(stop_at="c05.txt"), library, out)
    # the stop saves what was done, not complete, and says so in its summary
    saved = json.loads((out / "manifest.json").read_text())
    assert sorted(saved["clips"]) == [f"c{k:02d}.txt" for k in range(5)] and not saved["complete"]
    assert not (out / "manifest.journal").exists()
    assert stopped.value.summary.done == 5 and stopped.value.exit_status == 130
    job = Copy()
    summary = batch.run(job, library, out, resume=True)
    assert summary.skipped == 5 and summary.done == 7
    assert job.seen == [f"c{k:02d}.txt" for k in range(5, 12)]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and len(manifest["clips"]) == 12
    assert not (out / "manifest.journal").exists()
    # a third run, interrupted at the one clip changed since, keeps what it skipped
    (library / "c11.txt").write_text("changed")
    with pytest.raises(KeyboardInterrupt):
        batch.run(Copy(stop_at="c11.txt"), library, out, resume=True)
    m = batch.Manifest(out, "copy")
    done = [c.rel for c in batch.find_clips(library, (".txt",)) if m.is_done(c, out)]
    assert done == [f"c{k:02d}.txt" for k in range(11)]


def test_three_processes_claim_every_clip_once_and_report_each_to_the_bar(
    tmp_path, library, capsys
):
    out = tmp_path / "out"
    summary = batch.run(Copy(fail_at="c03.txt", share=True), library, out, jobs=3, progress=True)
    assert summary.processes == 3 and summary.done == 11
    assert summary.failed == [("c03.txt", "c03.txt: no good")]
    assert summary.frames == sum(len(p.read_text()) for p in library.glob("*.txt")) - len(
        (library / "c03.txt").read_text()
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert sorted(manifest["clips"]) == [f"c{k:02d}.txt" for k in range(12)]
    for k in range(12):
        if k != 3:
            text = (library / f"c{k:02d}.txt").read_text()
            assert (out / f"c{k:02d}.txt.out").read_text() == text.upper()
    assert len({p.read_text() for p in out.glob("*.pid")}) >= 2
    # every clip's report reached the bar, the spawned processes' last ones too
    assert "12/12" in capsys.readouterr().err.split("\r")[-1]


def test_a_spawned_share_interrupted_stops_this_one_at_its_next_clip(tmp_path, library):
    out, raised = tmp_path / "out", []

    def run():  # in a thread, so that a run that waits for the dead share fails, not hangs
        try:
            batch.run(Copy(spawned_interrupt=True), library, out, jobs=2)
        except BaseException as e:
            raised.append(e)

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(120)
    assert not worker.is_alive(), "the run waits for a share that stopped"
    assert len(raised) == 1 and isinstance(raised[0], KeyboardInterrupt), raised
    done = len(list(out.glob("*.out")))
    assert 1 <= done < 11, done  # this process stopped before the clips left were all done


def test_a_script_that_spawns_unguarded_fails_with_the_fix_not_a_hang(tmp_path, library):
    """A script calling `batch.run(..., jobs=2)` without a `__main__` guard: the spawned
    process cannot start (it would run the script again), so the run stops with a message
    that says what to do, instead of waiting for it."""
    script = tmp_path / "unguarded.py"
    script.write_text(
        "from jaxik import batch\n"
        "class Upper:\n"
        "    name, suffixes = 'upper', ('.txt',)\n"
        "    def load(self, clip):\n"
        "        return clip.path.read_text()\n"
        "    def run_clip(self, text, clip, out_dir):\n"
        "        import time; time.sleep(0.2)\n"
        "        (out_dir / (clip.rel + '.out')).write_text(text.upper())\n"
        "        return batch.Outcome([clip.rel + '.out'], len(text))\n"
        f"batch.run(Upper(), {str(library)!r}, {str(tmp_path / 'out')!r}, jobs=2)\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120, env=env
    )
    assert done.returncode != 0
    assert 'must do so under `if __name__ == "__main__":`' in done.stderr.splitlines()[-1]


def test_a_share_an_earlier_run_completed_is_not_complete_once_a_new_one_starts(tmp_path, library):
    out = tmp_path / "out"
    batch.run(Copy(), library, out, process=(1, 2))
    assert batch.Manifest(out, "copy", "manifest-1-of-2.json").complete
    first = batch.partition(batch.find_clips(library, (".txt",)), 1, 2)[0].rel
    with pytest.raises(KeyboardInterrupt):
        batch.run(Copy(stop_at=first), library, out, process=(1, 2))
    assert not batch.Manifest(out, "copy", "manifest-1-of-2.json").complete


def test_listing_a_library_reads_no_file_and_the_digest_is_the_contents_sha256(
    library, monkeypatch
):
    reads = []
    real = _library._digest
    monkeypatch.setattr(_library, "_digest", lambda p: reads.append(p) or real(p))
    clips = batch.find_clips(library, (".txt",))
    assert len(clips) == 12 and reads == []
    want = hashlib.sha256((library / "c03.txt").read_bytes()).hexdigest()
    assert clips[3].digest == want and clips[3].digest == want
    assert len(reads) == 1  # read once, then kept


def test_batch_programs_compile_with_the_cpu_options_or_without_an_unknown_one():
    x = jnp.linspace(-3.0, 3.0, 101)

    def f(v):
        return jnp.sin(v) * jnp.exp(-v * v) + jnp.tanh(3 * v)

    want = np.asarray(jax.jit(f)(x))
    got = _xla.jit(f, options=dict(_xla.CPU_OPTIONS))(x)
    np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-6)
    unknown = _xla.jit(f, options={"xla_no_such_option_anywhere": True})
    np.testing.assert_array_equal(np.asarray(unknown(x)), want)
    bad = _xla.jit(lambda v: v @ v, options={"xla_no_such_option_anywhere": True})
    with pytest.raises(TypeError):  # other errors are not taken for an unknown option
        bad(jnp.ones((2, 3)))
