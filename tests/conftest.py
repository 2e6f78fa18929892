"""Shared fixtures: x64 for numerics, the shared real-data folder, random rotations, the one
table of IK solvers, the CMU-named humanoid."""

from __future__ import annotations

import os
from pathlib import Path


# The suite's time is mostly XLA compilation, and most of that is LLVM optimising the
# generated code (measured: the editing tests take 29 s at -O0, 64 s at the default). Tests
# check results, not speed, and LLVM without fast-math keeps IEEE semantics at every level, so
# they compile at -O0; notebooks and subprocesses started by the tests inherit it. Benchmarks
# and users get the default. Set XLA_FLAGS yourself to override.
#
# XLA:CPU's fusion emitters (the default in recent jaxlibs) generate MLIR per fusion and compile
# it through a longer pipeline; the classic emitters give the same IEEE arithmetic, fused
# differently, for about a quarter less of the suite's CPU time (measured: 250 s). A result
# that changes with the fusion is a rounding-level decision, which no test may depend on. XLA
# aborts on a flag it does not know (older jaxlibs lack this one, newer ones may drop it), so
# the first process tries it in a subprocess and passes its answer on through the environment.
def _classic_emitters(flags: str) -> str:
    import subprocess
    import sys

    flag = "--xla_cpu_use_fusion_emitters=false"
    if "xla_cpu_use_fusion_emitters" in flags:
        return ""
    known = os.environ.get("JAXIK_TEST_CLASSIC_EMITTERS")
    if known is None:
        probe = "import jax; jax.jit(lambda x: x + 1)(1.0).block_until_ready()"
        env = {**os.environ, "XLA_FLAGS": f"{flags} {flag}", "JAX_PLATFORMS": "cpu"}
        try:
            ok = (
                subprocess.run(
                    [sys.executable, "-c", probe], env=env, capture_output=True, timeout=120
                ).returncode
                == 0
            )
        except (OSError, subprocess.TimeoutExpired):
            ok = False
        known = os.environ["JAXIK_TEST_CLASSIC_EMITTERS"] = "1" if ok else "0"
    return f" {flag}" if known == "1" else ""


# JAXIK_TEST_FLOAT32=1 runs the tests marked `float32` (and only those) as users run jaxik:
# float32, XLA's own flags at its default optimisation level. `make test` runs them so, in a
# process of their own after the suite (x64 is process-wide, and the flags are read once).
FLOAT32 = os.environ.get("JAXIK_TEST_FLOAT32", "") == "1"

if not FLOAT32:
    _flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in _flags:
        _flags += " --xla_backend_optimization_level=0"
    _flags += _classic_emitters(_flags)
    os.environ["XLA_FLAGS"] = _flags.strip()

# jaxik turns the persistent compilation cache on at its first program (the library and
# `jaxik.cli.main`, which tests call in-process, alike): the tests must not read or fill the
# user's (compile-count tests would see cache hits, and a stale cache could hide a change).
# Subprocesses inherit this; tests of the default start theirs without it, in a home of
# their own.
os.environ["JAXIK_COMPILATION_CACHE"] = "off"

# One compilation cache for this run, shared by the xdist workers and the subprocesses the
# tests start: many files compile the same programs (FK, skinning and edits of the built-in
# walker), and each is then compiled once. It is new for every run (made by the first process
# to load this file, removed by it at exit), so no earlier run's programs are ever read, and
# a compile-count test only sees fewer compilations, never a stale program.
# JAXIK_TEST_COMPILATION_CACHE=off compiles everything in every process.
_OWN_CACHE = False
if os.environ.get("JAXIK_TEST_COMPILATION_CACHE", "").lower() != "off":
    if "JAXIK_TEST_CACHE_DIR" not in os.environ:
        import tempfile

        os.environ["JAXIK_TEST_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxik-test-jax-")
        _OWN_CACHE = True
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ["JAXIK_TEST_CACHE_DIR"]
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402  (after XLA_FLAGS)
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", not FLOAT32)
if "JAX_COMPILATION_CACHE_DIR" in os.environ:
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    # every program, however small: the workers and the processes the tests start (commands,
    # notebook kernels, batch workers) each compile the same eager ops and small programs,
    # which the later ones then load (RESULTS.md, "Test suite")
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if _OWN_CACHE:
        import atexit
        import shutil

        atexit.register(shutil.rmtree, os.environ["JAXIK_TEST_CACHE_DIR"], True)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("JAXIK_SHARED_DATA", REPO.parent / "shared" / "data"))
BVH_DIR = SHARED_DATA / "bvh"
GLTF_DIR = SHARED_DATA / "gltf"


def solver_table():
    """Every Jacobian IK solver, and the optimistix reference, as tests compare them; with
    `max_steps(name)` the step budget each needs (the transpose method converges linearly)."""
    import optimistix as optx

    from jaxik.solvers import (
        DampedLeastSquares,
        GaussNewton,
        JacobianTranspose,
        LevenbergMarquardt,
        Optimistix,
        PseudoInverse,
        SelectivelyDampedLeastSquares,
    )

    return {
        "transpose": JacobianTranspose(atol=1e-6),
        "pinv": PseudoInverse(),
        "dls": DampedLeastSquares(1e-3),
        "sdls": SelectivelyDampedLeastSquares(),
        "gn": GaussNewton(),
        "lm": LevenbergMarquardt(),
        "optx": Optimistix(optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12)),
    }


SOLVERS = solver_table()
STEPS = {"transpose": 20000, "sdls": 200}


def max_steps(name: str, default: int = 200) -> int:
    return STEPS.get(name, default)


def shared_file(*parts: str) -> Path:
    """Path of a file in ../shared/data, skipping the test cleanly when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared data file {path} is absent")
    return path


def shared_bvh_files() -> list[Path]:
    return sorted(BVH_DIR.glob("*.bvh")) if BVH_DIR.exists() else []


def random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    """Unit quaternions (wxyz) mixing uniform, near-identity and near-pi rotations."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    k = n // 3
    small = rng.normal(size=(k, 3)) * 1e-4
    q[:k] = np.concatenate([np.ones((k, 1)), small], axis=-1)
    near_pi = rng.normal(size=(k, 3))
    near_pi /= np.linalg.norm(near_pi, axis=-1, keepdims=True)
    q[k : 2 * k] = np.concatenate([rng.normal(size=(k, 1)) * 1e-4, near_pi], axis=-1)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q


# Files that take longest (mostly XLA compilation; the browser's and the notebooks' kernels
# in processes of their own) run first, so that with `pytest -n 3 --dist loadfile
# --no-loadscope-reorder` (make test) the workers finish together instead of one running a
# heavy file handed out last. xdist orders files by their number of tests unless told not
# to. Only the order changes; every test still runs.
_HEAVY_FIRST = (
    "test_swivel.py",
    "test_notebooks.py",
    "test_implicit_modes.py",
    "test_studio_browser.py",
    "test_batch_cleanup.py",
    "test_solvers_core.py",
    "test_editing.py",
    "test_editing_real_more.py",
    "test_editing_real.py",
    "test_batch_faults.py",
    "test_bspline.py",
    "test_solvers_limb.py",
    "test_solvers_cmu.py",
    "test_batch.py",
    "test_bvh_faithful.py",
    "test_fk.py",
    "test_studio_document.py",
    "test_user_messages.py",
    "test_batch_ik.py",
    "test_compile_counts.py",
    "test_moving_root.py",
    "test_cli_edit.py",
)


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return _HEAVY_FIRST.index(name) if name in _HEAVY_FIRST else len(_HEAVY_FIRST)

    items.sort(key=rank)  # stable: the order within a file is kept
    # each configuration runs its own tests: the float32 set needs its own process
    for item in items:
        if FLOAT32 != (item.get_closest_marker("float32") is not None):
            why = "runs in the float64 suite" if FLOAT32 else "runs with JAXIK_TEST_FLOAT32=1"
            item.add_marker(pytest.mark.skip(reason=why))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def cmu_humanoid():
    """CMU subject 01's skeleton with CMU bone names (`jaxik.examples.humanoid("cmu")`)."""
    from jaxik.examples import humanoid

    return humanoid("cmu")


def rest_on_the_floor(skeleton, motion, seed: int = 0):
    """The same animation on a skeleton whose rest pose does not stand.

    Every bone's rest frame is turned by its own rotation `C_i` (the first lays the body
    along the floor, the others are random): offsets become `C_parent o_i` and local rotations
    `C_parent q_i C_i^-1` (the root's `q_0 C_0^-1`), so every world position of every frame is
    unchanged while the rest pose lies down, as LAFAN1 and Rokoko exports do. Numpy only.
    """
    from jaxik import Motion, Pose, Skeleton

    def qmul(a, b):
        w1, v1, w2, v2 = a[..., :1], a[..., 1:], b[..., :1], b[..., 1:]
        return np.concatenate(
            [w1 * w2 - np.sum(v1 * v2, -1, keepdims=True), w1 * v2 + w2 * v1 + np.cross(v1, v2)],
            axis=-1,
        )

    def qrot(q, v):
        t = 2.0 * np.cross(q[..., 1:], v)
        return v + q[..., :1] * t + np.cross(q[..., 1:], t)

    rng = np.random.default_rng(seed)
    nb = skeleton.num_bones
    lie = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])  # 90 degrees about X
    c = random_quaternions(rng, nb)
    c[0] = lie
    conj = c * np.array([1.0, -1.0, -1.0, -1.0])
    off = np.asarray(skeleton.offsets, np.float64)
    parents = np.asarray(skeleton.parents)
    cp = np.where((parents >= 0)[:, None], c[np.maximum(parents, 0)], [1.0, 0, 0, 0])
    new_off = qrot(cp, off)
    new_off[0] = off[0]
    rot = np.asarray(motion.pose.rotations, np.float64)
    new_rot = qmul(qmul(np.broadcast_to(cp, rot.shape), rot), np.broadcast_to(conj, rot.shape))
    trans = motion.pose.translations
    if trans is not None:
        trans = qrot(np.broadcast_to(cp, (*rot.shape[:-1], 4)), np.asarray(trans, np.float64))
    # the rest rotations stay (identity for BVH): the rest pose is what the new offsets draw
    sk = Skeleton(
        skeleton.names,
        skeleton.parents,
        new_off,
        skeleton.rest_rotations,
        skeleton.end_sites,
        skeleton.channels,
    )
    pose = Pose(np.asarray(motion.pose.root_position, np.float64), new_rot, trans)
    return sk, Motion(pose, motion.fps)
