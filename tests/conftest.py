"""Shared fixtures: x64 for numerics, the shared real-data folder, random rotations."""

from __future__ import annotations

import os
from pathlib import Path

# The suite's time is mostly XLA compilation, and most of that is LLVM optimising the
# generated code (measured: the editing tests take 29 s at -O0, 64 s at the default). Tests
# check results, not speed, and LLVM without fast-math keeps IEEE semantics at every level, so
# they compile at -O0; notebooks and subprocesses started by the tests inherit it. Benchmarks
# and users get the default. Set XLA_FLAGS yourself to override.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    ).strip()

import jax  # noqa: E402  (after XLA_FLAGS)
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("JAXIK_SHARED_DATA", REPO.parent / "shared" / "data"))
BVH_DIR = SHARED_DATA / "bvh"
GLTF_DIR = SHARED_DATA / "gltf"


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


# Files that take longest (mostly XLA compilation) run first, so that with `pytest -n 2
# --dist loadfile` (make test) the two workers finish together instead of one waiting on a
# heavy file handed out last. Only the order changes; every test still runs.
_HEAVY_FIRST = (
    "test_notebooks.py",
    "test_solvers_core.py",
    "test_cli_edit.py",
    "test_editing.py",
    "test_solvers_limb.py",
    "test_solvers_cmu.py",
    "test_bspline.py",
    "test_gltf.py",
)


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return _HEAVY_FIRST.index(name) if name in _HEAVY_FIRST else len(_HEAVY_FIRST)

    items.sort(key=rank)  # stable: the order within a file is kept


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
