"""Displacement layers on disk: `.json` (readable, diff-able) or `.npz` (compact), written
atomically; reading checks the format, the version and every level's shape."""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from .._atomic import atomic_write
from ..editing import DisplacementLayer

__all__ = ["save_layer", "load_layer"]


def save_layer(layer: DisplacementLayer, path: str | os.PathLike) -> Path:
    """Write a layer as `.json` or `.npz` (by suffix), atomically; returns the path."""
    path = Path(path)
    d = layer.to_dict()
    if path.suffix.lower() == ".json":
        data = json.dumps(d).encode()
    elif path.suffix.lower() == ".npz":
        buf = io.BytesIO()
        arrays = {f"level{k}": np.asarray(lv["control_points"]) for k, lv in enumerate(d["levels"])}
        meta = {k: v for k, v in d.items() if k != "levels"}
        meta["levels"] = [{"t0": lv["t0"], "t1": lv["t1"]} for lv in d["levels"]]
        np.savez(buf, meta=np.asarray(json.dumps(meta)), **arrays)
        data = buf.getvalue()
    else:
        raise ValueError(f"{path}: a layer is saved as .json or .npz, not {path.suffix!r}")
    return atomic_write(path, data, "layer")


def load_layer(path: str | os.PathLike) -> DisplacementLayer:
    """Read a layer written by `save_layer` (`.json` or `.npz`)."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}:{e.lineno}: not valid JSON ({e.msg})") from None
        return DisplacementLayer.from_dict(d, str(path))
    if path.suffix.lower() == ".npz":
        try:
            with np.load(io.BytesIO(path.read_bytes()), allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                for k, lv in enumerate(meta["levels"]):
                    lv["control_points"] = z[f"level{k}"]
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as e:
            # numpy's own advice for object arrays (load them with pickle) is not for us
            why = "it holds Python objects, which are never loaded" if "pickle" in str(e) else e
            raise ValueError(f"{path}: not a displacement layer file ({why})") from None
        return DisplacementLayer.from_dict(meta, str(path))
    raise ValueError(f"{path}: a layer is read from .json or .npz, not {path.suffix!r}")
