"""Execute every notebook in notebooks/ (the README links them: they must run)."""

from __future__ import annotations

from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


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
    assert any(cell.get("outputs") for cell in nb.cells if cell.cell_type == "code")


def test_generated_notebooks_match_their_generator():
    """tools/make_notebooks.py writes two notebooks; its code cells are what is committed."""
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
    ]:
        made = ["".join(c["source"]) for c in make()["cells"]]
        path = next(p for p in NOTEBOOKS if p.stem == name)
        kept = ["".join(c["source"]) for c in json.loads(path.read_text())["cells"]]
        assert made == kept, f"{path.name} differs from tools/make_notebooks.py"
