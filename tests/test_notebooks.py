"""Execute every notebook in notebooks/ (the README links them: they must run), and compare
the numbers each prints with those stored in it: the outputs a reader sees without running
it (tools/run_notebooks.py stores them) are what the code gives."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))

_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
# lines about time depend on the machine, not on the code; so do the rows of the reports'
# tables, which carry timing columns (their figures are printed again on lines of their own)
_TIMING = re.compile(r"\d\s*[mu]?s\b|\b[mu]s/|/s\b|\btook\b|\bseconds?\b|compil", re.IGNORECASE)


def printed_numbers(nb) -> list[tuple[int, str, list[float]]]:
    """`(cell, line, numbers)` for every printed line (stream outputs) but timings."""
    out = []
    for k, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        for o in cell.get("outputs", []):
            if o.get("output_type") != "stream" or o.get("name") != "stdout":
                continue
            for line in "".join(o.get("text", "")).splitlines():
                if not _TIMING.search(line) and not line.lstrip().startswith("|"):
                    out.append((k, line, [float(x) for x in _NUMBER.findall(line)]))
    return out


def same_numbers(stored, fresh, rtol=2e-2, atol=1e-6) -> list[str]:
    """The lines whose numbers differ (relative `rtol`; below `atol` counts as zero: errors
    at rounding level)."""
    if [(k, len(n)) for k, _, n in stored] != [(k, len(n)) for k, _, n in fresh]:
        return [f"printed lines differ: {[s for _, s, _ in stored]} vs {[s for _, s, _ in fresh]}"]
    bad = []
    for (_, a, na), (_, b, nb_) in zip(stored, fresh, strict=True):
        if not all(
            math.isclose(x, y, rel_tol=rtol, abs_tol=atol) for x, y in zip(na, nb_, strict=True)
        ):
            bad.append(f"stored {a!r}, now {b!r}")
    return bad


@pytest.mark.slow
@pytest.mark.notebook
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    from conftest import SHARED_DATA

    monkeypatch.setenv("JAXIK_SHARED_DATA", str(SHARED_DATA))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYDEVD_DISABLE_FILE_VALIDATION", "1")
    nb = nbformat.read(path, as_version=4)
    stored = printed_numbers(nb)
    assert stored, f"{path.name} is stored without its outputs (tools/run_notebooks.py)"
    assert any(
        "image/png" in o.get("data", {}) for cell in nb.cells for o in cell.get("outputs", [])
    ), f"{path.name} is stored without its plots"
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    )
    client.execute()
    errors = [
        o
        for cell in nb.cells
        if cell.cell_type == "code"
        for o in cell.get("outputs", [])
        if o.get("output_type") == "error"
    ]
    assert not errors, errors
    bad = same_numbers(stored, printed_numbers(nb))
    assert not bad, "\n".join(bad)


def test_generated_notebooks_match_their_generator():
    """tools/make_notebooks.py writes three notebooks; its code cells are what is committed."""
    import importlib.util
    import json

    nbformat = pytest.importorskip("nbformat")
    del nbformat
    tool = Path(__file__).resolve().parents[1] / "tools" / "make_notebooks.py"
    spec = importlib.util.spec_from_file_location("make_notebooks", tool)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for make, name in [
        (module.motion_editing, "motion_editing"),
        (module.differentiable_fitting, "differentiable_motion_fitting"),
        (module.keypoint_fitting, "bone_lengths_from_keypoints"),
    ]:
        made = ["".join(c["source"]) for c in make()["cells"]]
        path = next(p for p in NOTEBOOKS if p.stem == name)
        kept = ["".join(c["source"]) for c in json.loads(path.read_text())["cells"]]
        assert made == kept, f"{path.name} differs from tools/make_notebooks.py"
