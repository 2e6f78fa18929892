"""Execute the notebooks in place, keeping their outputs, with small PNGs (run from the repo
root after `python tools/make_notebooks.py`): what the notebooks show when opened unrun.

They run in the test suite's configuration (XLA at -O0, the classic emitters: see
tests/conftest.py), so that tests/test_notebooks.py, re-running them there, compares like
with like.
"""

from __future__ import annotations

import base64
import io
import os
import sys
from pathlib import Path

import nbclient
import nbformat
from PIL import Image

FLAGS = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"


def shrink_png(data: str, width: int = 900, colours: int = 96) -> str:
    """A plot's PNG at most `width` pixels wide, in a palette of `colours`: a few tens of KB."""
    image = Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")
    if image.width > width:
        image = image.resize((width, round(image.height * width / image.width)), Image.LANCZOS)
    image = image.quantize(colours, method=Image.Quantize.MEDIANCUT)
    out = io.BytesIO()
    image.save(out, format="PNG", optimize=True)
    return base64.b64encode(out.getvalue()).decode("ascii")


def run(path: Path) -> None:
    nb = nbformat.read(path, as_version=4)
    nbclient.NotebookClient(
        nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    ).execute()
    for cell in nb.cells:
        for output in cell.get("outputs", []):
            data = output.get("data", {})
            if "image/png" in data:
                data["image/png"] = shrink_png(data["image/png"])
    nbformat.write(nb, path)


if __name__ == "__main__":
    os.environ.setdefault("XLA_FLAGS", FLAGS)
    os.environ.setdefault("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    os.environ["JAXIK_COMPILATION_CACHE"] = "off"
    names = sys.argv[1:] or sorted(str(p) for p in Path("notebooks").glob("*.ipynb"))
    for name in names:
        print(name, flush=True)
        run(Path(name))
