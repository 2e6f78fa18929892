"""Compilations, counted (not timed): what a later edit of the same rig compiles, JAX's
persistent cache on by default (in a fresh process with its own home), `jaxik cache` and
the notice while XLA compiles."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxik

# internal: the cache's threshold and the notice the command line and the studio show
from jaxik._cache import MIN_COMPILE_SECONDS, CompileNotice
from jaxik.batch import compilations
from jaxik.editing import Lock, Reach, detect_contacts, edit
from jaxik.examples import default_character
from jaxik.solvers import LevenbergMarquardt
from realclips import np_fk

FEET = ["LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase"]


def _reach(sk, m, bone, frame, lift=(0.0, 0.3, 0.25)):
    world = np_fk(sk, m)  # numpy: an eager FK would compile for every clip length
    return Reach(bone, frame, tuple(world[frame, sk.index(bone)] + np.asarray(lift)))


def _counted(fn):
    before = compilations()
    out = fn()
    return out, compilations() - before


@pytest.fixture(scope="module")
def first():
    """A reach of the right hand with the feet planted, on 120 frames of the built-in walk."""
    c = default_character(120, 30.0)
    sk, m = c.skeleton, c.motion
    pins = detect_contacts(sk, m, FEET)
    result = edit(sk, m, [_reach(sk, m, "RightHand", 60), *pins])
    assert result.report.converged
    return sk, m, pins, result


def test_a_take_of_another_length_compiles_nothing(first):
    """Another take of the rig, 7 frames shorter: the clip is padded to the same bucket of
    frames, so the FK, IK, fit and apply programs of the first edit serve it."""
    sk, m, *_ = first
    shorter = default_character(113, 30.0).motion
    assert shorter.num_frames != m.num_frames
    pins = detect_contacts(sk, shorter, FEET)
    result, n = _counted(lambda: edit(sk, shorter, [_reach(sk, shorter, "RightHand", 56), *pins]))
    assert result.report.converged
    assert result.motion.num_frames == shorter.num_frames
    assert n == 0, f"{n} compilations for a take of another length"


def test_a_second_target_compiles_nothing(first):
    """A reach of the left hand beside the right's: every limb end is already a target (off
    where nothing constrains it), and the solved frames stay in their bucket."""
    sk, m, pins, _ = first
    cons = [_reach(sk, m, "RightHand", 60), _reach(sk, m, "LeftHand", 62), *pins]
    result, n = _counted(lambda: edit(sk, m, cons))
    assert result.report.converged and len(result.report.constraints) == len(pins) + 2
    assert n == 0, f"{n} compilations for a second target"


def test_a_rig_with_other_bone_names_compiles_nothing(first):
    """The same rig exported with a prefix on every bone name (as Mixamo's are): the
    programs see bones by index, so the first edit's serve it, with the same result."""
    sk, m, pins, same = first
    renamed = jaxik.Skeleton(
        [f"mixamorig:{n}" for n in sk.names],
        sk.parents,
        sk.offsets,
        sk.rest_rotations,
        sk.end_sites,
    )
    moved = [jaxik.Pin(f"mixamorig:{p.bone}", p.frames) for p in pins]
    reach = _reach(sk, m, "RightHand", 60)
    cons = [Reach(f"mixamorig:{reach.bone}", reach.frames, reach.position), *moved]
    result, n = _counted(lambda: edit(renamed, m, cons))
    assert n == 0, f"{n} compilations for a renamed rig"
    np.testing.assert_array_equal(result.motion.pose.rotations, same.motion.pose.rotations)


def test_a_lock_of_a_bone_no_target_hangs_from_compiles_nothing(first):
    """Locking the head and neck (no target below them): no solver would move them, so the
    locks stay out of the IK's structure, and the edit is the first one to the bit."""
    sk, m, pins, plain = first
    cons = [_reach(sk, m, "RightHand", 60), *pins, Lock("Head"), Lock("Neck")]
    result, n = _counted(lambda: edit(sk, m, cons))
    assert n == 0, f"{n} compilations for a lock of the head"
    np.testing.assert_array_equal(result.motion.pose.rotations, plain.motion.pose.rotations)


@pytest.fixture(scope="module")
def with_lm(first):
    """The first edit's reach solved by Levenberg-Marquardt (which takes locks as data)."""
    sk, m, pins, _ = first
    cons = [_reach(sk, m, "RightHand", 60), *pins]
    result = edit(sk, m, cons, solver=LevenbergMarquardt())
    assert result.report.converged
    return sk, m, cons, result


def test_a_lock_the_ik_must_respect_compiles_nothing(with_lm):
    """A lock on the spine, above the reaching hand, which the IK must leave alone: the
    Jacobian solvers take locks as a mask (data), so the first edit's IK serves it; the
    locked bone keeps the input's rotations to the bit and the reach still holds, by the
    other joints."""
    sk, m, cons, plain = with_lm
    spine = sk.index("Spine1")
    assert spine in sk.ancestors(sk.index("RightHand"))
    result, n = _counted(lambda: edit(sk, m, [*cons, Lock("Spine1")], solver=LevenbergMarquardt()))
    assert n == 0, f"{n} compilations for a lock the IK must respect"
    assert result.report.converged
    np.testing.assert_array_equal(
        result.motion.pose.rotations[:, spine], m.pose.rotations[:, spine]
    )
    # the spine did move in the edit without the lock: the lock is what kept it
    assert (
        np.abs(np.asarray(plain.motion.pose.rotations[:, spine] - m.pose.rotations[:, spine])).max()
        > 1e-6
    )


def test_a_rig_of_another_size_compiles_nothing(with_lm):
    """The same rig and take 8 % larger: the IK's length scale is data, so nothing compiles,
    and the edit is about the first one scaled (the IK's scale is rounded to 3 digits, and the
    tolerances follow the height, so the joints differ by a little)."""
    sk, m, cons, plain = with_lm
    k = 1.08
    big = jaxik.Skeleton(
        sk.names, sk.parents, np.asarray(sk.offsets) * k, sk.rest_rotations, sk.end_sites
    )
    pose = jaxik.Pose(np.asarray(m.pose.root_position) * k, m.pose.rotations)
    bigger = jaxik.Motion(pose, m.fps)
    scaled = [
        Reach(c.bone, c.frames, tuple(np.asarray(c.position) * k)) if isinstance(c, Reach) else c
        for c in cons
    ]
    result, n = _counted(lambda: edit(big, bigger, scaled, solver=LevenbergMarquardt()))
    assert n == 0, f"{n} compilations for a rig of another size"
    assert result.report.converged
    np.testing.assert_allclose(
        result.motion.pose.rotations, plain.motion.pose.rotations, rtol=0, atol=5e-3
    )


# -- the persistent cache, in fresh processes ----------------------------------------------------

_PROGRAM = textwrap.dedent(
    """
    import json, sys
    import jax
    import jaxik
    from jaxik import _cache
    from jaxik.batch import compilations
    before = compilations()
    walk = jaxik.default_character(40, 30.0)
    jax.jit(jaxik.fk)(walk.skeleton, walk.motion.pose).positions.block_until_ready()
    st = _cache.status()
    print(json.dumps({
        "folder": None if st.folder is None else str(st.folder),
        "on": st.on,
        "reason": st.reason,
        "dir": jax.config.jax_compilation_cache_dir,
        "minimum": jax.config.jax_persistent_cache_min_compile_time_secs,
        "compiled": compilations() - before,
    }))
    """
)


def _fresh(tmp_path, code: str = _PROGRAM, **env):
    """Run `code` in a fresh process whose home cache is under `tmp_path`, with none of the
    test run's cache settings; returns its last line of output, parsed."""
    clean = {
        k: v
        for k, v in os.environ.items()
        if k
        not in (
            "JAXIK_COMPILATION_CACHE",
            "JAX_COMPILATION_CACHE_DIR",
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
        )
    }
    clean.update(XDG_CACHE_HOME=str(tmp_path / "home"), JAX_PLATFORMS="cpu", **env)
    run = subprocess.run(
        [sys.executable, "-c", code], env=clean, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr
    return run.stdout.strip().splitlines()


def test_the_cache_is_on_by_default_and_a_second_process_compiles_nothing(tmp_path):
    folder = tmp_path / "home" / "jaxik" / "jax"
    quiet = _fresh(tmp_path, "import jaxik; print(1)")
    assert quiet == ["1"] and not folder.exists()  # an import writes nothing
    cold = json.loads(_fresh(tmp_path)[-1])
    assert cold["on"] and cold["dir"] == str(folder) and cold["folder"] == str(folder)
    assert cold["minimum"] == MIN_COMPILE_SECONDS and cold["compiled"] > 0
    assert list(folder.glob("*-cache")), "nothing was written to the cache"
    warm = json.loads(_fresh(tmp_path)[-1])
    assert warm["compiled"] < cold["compiled"], (cold, warm)
    # `jaxik cache info` and `clear` on that folder
    cli = "import jaxik.cli as c; c.main(['cache', 'info']); c.main(['cache', 'clear'])"
    lines = _fresh(tmp_path, cli)
    assert lines[0] == f"folder:  {folder}" and "jaxik's default folder" in lines[1]
    count = len(list(folder.glob("*-cache")))
    assert count == 0 and lines[-1].startswith("removed ") and " 0 compiled" not in lines[-1]


def test_the_users_folder_and_off_are_respected(tmp_path):
    mine = tmp_path / "mine"
    chosen = json.loads(_fresh(tmp_path, JAX_COMPILATION_CACHE_DIR=str(mine))[-1])
    assert chosen["dir"] == str(mine) and "JAX_COMPILATION_CACHE_DIR" in chosen["reason"]
    assert chosen["minimum"] == MIN_COMPILE_SECONDS  # short programs are kept
    assert not (tmp_path / "home").exists()
    off = json.loads(_fresh(tmp_path, JAXIK_COMPILATION_CACHE="off")[-1])
    assert off["dir"] is None and not off["on"] and off["minimum"] == 1.0
    assert not (tmp_path / "home").exists()


_EDIT = textwrap.dedent(
    """
    import collections, json
    import jax
    import numpy as np
    import jaxik
    from jaxik.batch import compilations
    walk = jaxik.default_character(60, 30.0)
    sk, m = walk.skeleton, walk.motion
    pins = jaxik.detect_contacts(sk, m)
    hand = np.asarray(jaxik.fk_serial(sk, m.frame(30)).positions)[sk.index("RightHand")]
    traced = collections.Counter()
    def listen(event, value, **kwargs):
        if event == "/jax/core/compile/jaxpr_trace_duration":
            traced[kwargs.get("fun_name")] += 1
    jax.monitoring.register_scalar_listener(listen)
    before = compilations()
    result = jaxik.edit(sk, m, [jaxik.Reach("RightHand", 30, hand + [0.0, 0.2, 0.2]), *pins])
    assert result.report.converged
    print(json.dumps({"traced": traced, "compiled": compilations() - before}))
    """
)

# the edit's programs (the errors, the IK, the fit, the apply at the solved frames and at
# every frame, the gather of the solved frames, the fit's masks and the safeguard's scales),
# which jaxik keeps as executables beside JAX's cache; its FK of the clip is the program
# `detect_contacts` ran on the same padded frames before the count starts, so it traces none
_KEPT = {
    "constraint_errors": 1,
    "_solve_frames": 1,
    "_fit_level": 1,
    "_apply_curve": 2,
    "_take": 1,
    "_times": 2,
}


def test_a_warm_process_runs_the_first_edit_without_tracing_anything(tmp_path):
    """The first edit of a process traces each of its programs once; a second process loads
    every one of them from the cache and traces nothing at all (tracing and lowering the
    whole-body IK took longer than JAX's cache takes to load it; the host's set-up puts its
    numbers on the device without an eager op). Where the kept executables are lost while
    JAX's own cache still has the programs (an upgrade of jaxik changes every key), the next
    process compiles them afresh and keeps them, so the one after it traces nothing again."""
    cold = json.loads(_fresh(tmp_path, _EDIT)[-1])
    assert {k: cold["traced"].get(k, 0) for k in _KEPT} == _KEPT, cold
    warm = json.loads(_fresh(tmp_path, _EDIT)[-1])
    assert warm["traced"] == {} and warm["compiled"] == 0, warm
    # a damaged entry is dropped and its program traced again (JAX's cache still has it); the
    # small programs' entries are damaged, so the compile that keeps them again is short
    kept = list((tmp_path / "home" / "jaxik" / "jax").glob("*-program"))
    # and the FK that `detect_contacts` and the edit share
    assert len(kept) == sum(_KEPT.values()) + 1
    small = ("fk", "constraint_errors", "_take", "_times")
    damaged = [p for p in kept if p.name.split("-")[0] in {f"jaxik_{n}" for n in small}]
    assert len(damaged) == sum(_KEPT.get(n, 0) for n in small) + 1
    for path in damaged:
        path.write_bytes(b"z" + path.read_bytes()[1:200])
    again = json.loads(_fresh(tmp_path, _EDIT)[-1])
    assert {k: again["traced"].get(k, 0) for k in _KEPT} == {
        k: v if k in small else 0 for k, v in _KEPT.items()
    }, again
    after = json.loads(_fresh(tmp_path, _EDIT)[-1])
    assert after["traced"] == {} and after["compiled"] == 0, after


_BATCH_FK = textwrap.dedent(
    """
    import collections, json, sys
    from pathlib import Path
    import jax
    import jaxik
    from jaxik import batch
    lib, out = Path(sys.argv[1]), Path(sys.argv[2])
    if not lib.exists():
        lib.mkdir()
        for n in (40, 90):
            walk = jaxik.default_character(n, 30.0)
            jaxik.save_bvh(lib / f"walk{n}.bvh", walk.skeleton, walk.motion)
    traced = collections.Counter()
    def listen(event, value, **kwargs):
        if event == "/jax/core/compile/jaxpr_trace_duration":
            traced[kwargs.get("fun_name")] += 1
    jax.monitoring.register_scalar_listener(listen)
    s = batch.run(batch.FK(), lib, out, log=lambda m: None)
    assert s.ok and s.done == 2, s.text()
    print(json.dumps({"traced": traced}))
    """
)


def test_a_warm_batch_fk_loads_its_fk_program_without_tracing_it(tmp_path):
    """`batch fk`'s FK program is kept as an executable: a second process runs a library
    without tracing it, where a library of short clips spent most of a rig's first call
    tracing and lowering; both processes write the same positions."""
    lib = tmp_path / "lib"
    runs = []
    for k in range(2):
        code = _BATCH_FK.replace("sys.argv[1]", repr(str(lib))).replace(
            "sys.argv[2]", repr(str(tmp_path / f"out{k}"))
        )
        runs.append(json.loads(_fresh(tmp_path, code)[-1])["traced"])
    assert runs[0].get("_rows_fk") == 1, runs[0]
    assert "_rows_fk" not in runs[1], runs[1]
    for name in ("walk40.bvh.npz", "walk90.bvh.npz"):
        a, b = (np.load(tmp_path / f"out{k}" / name)["positions"] for k in range(2))
        assert a.shape[0] in (40, 90) and np.array_equal(a, b)


# -- the notice ----------------------------------------------------------------------------------


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _compile_something(k: int):
    # a program of its own (the constant is part of it), compiled now
    return jax.jit(lambda x: jnp.sin(x) * k + jnp.cos(x * k))(jnp.arange(5.0)).block_until_ready()


def test_the_notice_speaks_only_while_xla_compiles():
    log = io.StringIO()
    with CompileNotice("the test program", log, after=0.0, tick=0.01) as notice:
        _compile_something(3)
        while not notice.shown:  # the watcher speaks at its next tick
            _compile_something(4 + len(log.getvalue()))
    lines = log.getvalue().splitlines()
    assert lines[0].startswith("compiling the test program (") and lines[0].endswith("...")
    assert lines[-1].startswith("compiled the test program in ") and len(lines) == 2
    tty = _Terminal()
    with CompileNotice("the test program", tty, after=0.0, tick=0.01) as notice:
        while not notice.shown:
            _compile_something(100 + len(tty.getvalue()))
    assert "\r" in tty.getvalue() and tty.getvalue().endswith("\n")
    said = []
    with CompileNotice("nothing", after=0.0, tick=0.01, say=said.append):
        pass  # nothing compiles: nothing said
    assert said == []


def test_filter_jit_compiles_with_options_and_falls_back_without_unknown_ones():
    # internal: the edit's programs compile through it (the classic emitters on XLA:CPU)
    from jaxik._xla import filter_jit

    def f(skeleton, scale, pose):
        return jaxik.fk(skeleton, pose).positions * scale

    walk = default_character(12, 30.0)
    want = jax.jit(f, static_argnums=1)(walk.skeleton, 2.0, walk.motion.pose)
    for options in ({"xla_cpu_use_fusion_emitters": False}, {"xla_no_such_option_here": True}):
        got = filter_jit(f, options)(walk.skeleton, 2.0, walk.motion.pose)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
