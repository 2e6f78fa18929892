"""`jaxik.batch` / `jaxik batch fk` on a library built here from the shared BVH files: clips cut
to varied lengths and renamed, one corrupted, one of another skeleton."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from conftest import BVH_DIR
from jaxik import batch, fk
from jaxik.cli import main
from jaxik.io import load_bvh, save_bvh

CMU = BVH_DIR / "cmu_01_01.bvh"
OTHER = BVH_DIR / "rokoko_jesse_dance.bvh"
pytestmark = pytest.mark.skipif(
    not (CMU.exists() and OTHER.exists()), reason=f"needs {CMU} and {OTHER} (shared data)"
)
CHUNK = 256  # small chunks so the test clips span several


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    root = tmp_path_factory.mktemp("library")
    sk, m = load_bvh(CMU)
    (root / "walks" / "deep").mkdir(parents=True)
    lengths = {"walks/a.bvh": 100, "walks/deep/b.bvh": 300, "c.bvh": 700}
    for rel, n in lengths.items():
        save_bvh(root / rel, sk, m[40 : 40 + n])
    other_sk, other_m = load_bvh(OTHER)
    save_bvh(root / "other.bvh", other_sk, other_m[:150])
    text = (root / "c.bvh").read_text().splitlines()
    (root / "broken.bvh").write_text("\n".join(text[:40] + ["ROOT oops {"]))
    (root / "notes.txt").write_text("not a clip")
    return root, {**lengths, "other.bvh": 150}


@pytest.fixture(scope="module")
def first_run(library, tmp_path_factory):
    root, _ = library
    out = tmp_path_factory.mktemp("out")
    return out, batch.run(batch.FK(chunk=CHUNK), root, out)


def test_every_good_clip_is_done_and_the_bad_one_is_named(library, first_run):
    root, lengths = library
    out, summary = first_run
    assert summary.done == len(lengths) and summary.skipped == 0
    assert [rel for rel, _ in summary.failed] == ["broken.bvh"]
    message = summary.failed[0][1]
    assert "broken.bvh" in message and ":41:" in message, message  # file and line
    assert summary.frames == sum(lengths.values())
    index = json.loads((out / "index.json").read_text())
    assert sorted(c["clip"] for c in index["clips"]) == sorted(lengths)
    assert "broken.bvh" in summary.text() and "4 done, 1 failed" in summary.text()


def test_positions_equal_fk_of_each_clip(library, first_run):
    root, lengths = library
    out, _ = first_run
    program = jax.jit(fk)
    for rel, n in lengths.items():
        sk, m = load_bvh(root / rel)
        want = np.asarray(program(sk, m.pose).positions)
        with np.load(out / (rel + ".npz")) as z:
            got = z["positions"]
            assert list(z["bones"]) == list(sk.names)
            # the rate the file's rounded frame time stands for, and as read
            assert float(z["fps_as_read"]) == pytest.approx(m.fps)
            assert float(z["fps"]) == round(m.fps) == pytest.approx(m.fps, rel=1e-4)
        assert got.shape == (n, sk.num_bones, 3) and got.dtype == np.float32
        scale = np.ptp(want, axis=(0, 1)).max()
        np.testing.assert_allclose(got, want, rtol=0, atol=2e-6 * scale, err_msg=rel)


def test_one_program_per_rig_whatever_the_clip_lengths(first_run):
    _, summary = first_run
    # two bone trees (the CMU cuts and the other rig), one chunk size each
    assert summary.programs == 2, summary.text()


def test_resume_skips_done_clips_and_redoes_a_changed_one(library, first_run, tmp_path):
    root, lengths = library
    out, _ = first_run
    again = batch.run(batch.FK(chunk=CHUNK), root, out, resume=True)
    assert again.done == 0 and again.skipped == len(lengths) and len(again.failed) == 1
    assert again.programs == 0
    # change one clip (same name, other frames): only it is done again
    sk, m = load_bvh(CMU)
    save_bvh(root / "walks" / "a.bvh", sk, m[500:580])
    before = (out / "c.bvh.npz").stat().st_mtime_ns
    third = batch.run(batch.FK(chunk=CHUNK), root, out, resume=True)
    assert third.done == 1 and third.skipped == len(lengths) - 1
    with np.load(out / "walks" / "a.bvh.npz") as z:
        assert z["positions"].shape[0] == 80
    assert (out / "c.bvh.npz").stat().st_mtime_ns == before  # untouched
    lengths["walks/a.bvh"] = 80


def test_a_clip_that_compiles_says_so_and_one_that_compiles_nothing_is_silent(
    library, tmp_path, capsys, monkeypatch
):
    root, _ = library
    # internal: the notice's threshold and tick, small so that a test-sized compile speaks
    from jaxik.batch import _share

    monkeypatch.setattr(_share, "NOTICE_AFTER", 1e-6)
    monkeypatch.setattr(_share, "NOTICE_TICK", 0.01)
    job = batch.FK(chunk=CHUNK - 56)  # a call size no other test compiles
    capsys.readouterr()
    batch.run(job, root, tmp_path / "cold", include=["walks/a.bvh"])
    err = capsys.readouterr().err
    assert "jaxik batch: compiling the fk programs for walks/a.bvh (" in err, err
    assert "jaxik batch: compiled the fk programs for walks/a.bvh in " in err, err
    assert err.count("compiling") == 1, err  # the start once, not a line a tick
    batch.run(job, root, tmp_path / "warm", include=["walks/a.bvh"])  # nothing to compile
    assert "compil" not in capsys.readouterr().err


def test_two_processes_write_what_one_does(library, first_run, tmp_path):
    root, lengths = library
    out, _ = first_run
    two = tmp_path / "two"
    summary = batch.run(batch.FK(chunk=CHUNK), root, two, jobs=2)
    assert summary.done == len(lengths) and summary.processes == 2
    assert not list(two.glob("manifest-*.json"))  # the shares merged into manifest.json
    manifest = json.loads((two / "manifest.json").read_text())
    assert sorted(manifest["clips"]) == sorted([*lengths, "broken.bvh"])
    for rel in lengths:
        with np.load(out / (rel + ".npz")) as a, np.load(two / (rel + ".npz")) as b:
            np.testing.assert_array_equal(a["positions"], b["positions"])


def test_partition_balances_bytes_and_covers_every_clip(library):
    root, _ = library
    clips = batch.find_clips(root)
    assert [c.rel for c in clips] == sorted(c.rel for c in clips)
    assert "notes.txt" not in {c.rel for c in clips}
    shares = [batch.partition(clips, k, 3) for k in range(3)]
    assert sorted(c.rel for s in shares for c in s) == [c.rel for c in clips]
    with pytest.raises(ValueError, match="process index 3"):
        batch.partition(clips, 3, 3)


def test_frames_split_over_two_devices_equal_one_device(library):
    """The same chunked FK with the chunk sharded over two (forced) CPU devices."""
    root, _ = library
    code = textwrap.dedent(
        f"""
        import jax, numpy as np
        from jaxik import batch
        from jaxik.io import load_bvh
        assert len(jax.local_devices()) == 2
        sk, m = load_bvh({str(root / "c.bvh")!r})
        pos, rot = batch.fk_frames(sk, m.pose, 256, rotations=True)
        np.savez({str(root / "two_devices.npz")!r}, pos=pos, rot=rot)
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    sk, m = load_bvh(root / "c.bvh")
    pos, rot = batch.fk_frames(sk, m.pose, 256, rotations=True)
    with np.load(root / "two_devices.npz") as z:
        np.testing.assert_allclose(z["pos"], pos, rtol=0, atol=1e-5 * np.abs(pos).max())
        np.testing.assert_allclose(z["rot"], rot, rtol=0, atol=1e-6)
    (root / "two_devices.npz").unlink()


def test_command_line(library, tmp_path, capsys):
    root, lengths = library
    out = tmp_path / "cli"
    assert main(["batch", "fk", str(root), str(out), "--chunk", "256", "--rotations"]) == 1
    text = capsys.readouterr().out
    assert "failed: broken.bvh" in text and f"{len(lengths)} done" in text
    with np.load(out / "c.bvh.npz") as z:
        assert z["rotations"].shape == (700, z["positions"].shape[1], 4)
    assert main(["batch", "fk", str(root / "missing"), str(out)]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert main(["batch", "fk", str(root), str(out), "--jobs", "0"]) == 2


def test_two_hosts_through_jax_distributed_write_what_one_process_does(
    library, first_run, tmp_path
):
    """Two processes on loopback joined by `jax.distributed`, two CPU devices each: the same
    files as one process, one manifest and one index."""
    import socket

    root, lengths = library
    out, _ = first_run
    hosts = tmp_path / "hosts"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-c",
                "import sys; from jaxik.cli import main; sys.exit(main(sys.argv[1:]))",
                "batch", "fk", str(root), str(hosts), "--chunk", str(CHUNK),
                "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                "--process-id", str(k),
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for k in range(2)
    ]  # fmt: skip
    results = [p.communicate(timeout=300) for p in procs]
    # process 0 prints the whole job's summary and exits 1 for the bad file wherever it was
    # done; process 1 its own share's
    assert procs[0].returncode == 1, results
    whole = results[0][0]
    assert f"{len(lengths)} done, 1 failed" in whole and "failed: broken.bvh" in whole, whole
    assert "2 processes" in whole
    assert procs[1].returncode == (1 if "failed: broken.bvh" in results[1][0] else 0), results
    manifest = json.loads((hosts / "manifest.json").read_text())
    assert sorted(manifest["clips"]) == sorted([*lengths, "broken.bvh"])
    assert not list(hosts.glob("manifest-*.json"))
    index = json.loads((hosts / "index.json").read_text())
    assert sorted(c["clip"] for c in index["clips"]) == sorted(lengths)
    for rel in lengths:
        with np.load(out / (rel + ".npz")) as a, np.load(hosts / (rel + ".npz")) as b:
            np.testing.assert_allclose(b["positions"], a["positions"], rtol=0, atol=1e-4)


def test_programs_loaded_from_the_persistent_cache_are_not_counted(tmp_path):
    """JAX reports a program loaded from its disk cache as a backend compile too; the count
    must not (a second process with the cache compiles nothing)."""
    code = (
        "import jax, jax.numpy as jnp; from jaxik import batch; "
        f"jax.config.update('jax_compilation_cache_dir', {str(tmp_path)!r}); "
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0); "
        "b = batch.compilations(); "
        "jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T + 3)(jnp.ones((8, 8))).block_until_ready(); "
        "print(batch.compilations() - b)"
    )
    counts = [
        int(
            subprocess.run(
                [sys.executable, "-c", code], capture_output=True, text=True, check=True
            ).stdout.split()[-1]
        )
        for _ in range(2)
    ]
    assert counts[0] >= 1 and counts[1] == 0, counts
