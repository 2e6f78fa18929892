"""Synthetic skeletons for tests, benchmarks and notebooks when no data files are around.

`humanoid(scheme)` is CMU subject 01's skeleton (offsets rounded from `cmu_01_01.bvh`, in CMU
units of about 5.6 cm) with the bone names of a common naming scheme; `chain(n)` is a simple
open chain.
"""

from __future__ import annotations

import numpy as np

from ..skeleton import Skeleton

# role, parent role, offset (CMU subject 01), End Site?
_CMU = [
    ("Hips", None, (0.0, 0.0, 0.0), False),
    ("LHipJoint", "Hips", (0.0, 0.0, 0.0), False),
    ("LeftUpLeg", "LHipJoint", (1.363, -1.795, 0.839), False),
    ("LeftLeg", "LeftUpLeg", (2.448, -6.726, 0.0), False),
    ("LeftFoot", "LeftLeg", (2.562, -7.040, 0.0), False),
    ("LeftToeBase", "LeftFoot", (0.158, -0.433, 2.323), False),
    ("LeftToeBase_End", "LeftToeBase", (0.0, 0.0, 1.190), True),
    ("RHipJoint", "Hips", (0.0, 0.0, 0.0), False),
    ("RightUpLeg", "RHipJoint", (-1.306, -1.795, 0.839), False),
    ("RightLeg", "RightUpLeg", (-2.543, -6.986, 0.0), False),
    ("RightFoot", "RightLeg", (-2.568, -7.056, 0.0), False),
    ("RightToeBase", "RightFoot", (-0.165, -0.453, 2.363), False),
    ("RightToeBase_End", "RightToeBase", (0.0, 0.0, 1.211), True),
    ("LowerBack", "Hips", (0.0, 0.0, 0.0), False),
    ("Spine", "LowerBack", (0.028, 2.036, -0.193), False),
    ("Spine1", "Spine", (0.057, 2.049, -0.043), False),
    ("Neck", "Spine1", (0.0, 0.0, 0.0), False),
    ("Neck1", "Neck", (-0.054, 1.746, 0.172), False),
    ("Head", "Neck1", (0.104, 1.761, -0.124), False),
    ("Head_End", "Head", (0.037, 1.770, -0.062), True),
    ("LeftShoulder", "Spine1", (0.0, 0.0, 0.0), False),
    ("LeftArm", "LeftShoulder", (3.362, 1.201, -0.311), False),
    ("LeftForeArm", "LeftArm", (4.983, 0.0, 0.0), False),
    ("LeftHand", "LeftForeArm", (3.484, 0.0, 0.0), False),
    ("LeftHand_End", "LeftHand", (0.715, 0.0, 0.0), True),
    ("RightShoulder", "Spine1", (0.0, 0.0, 0.0), False),
    ("RightArm", "RightShoulder", (-3.137, 1.374, -0.405), False),
    ("RightForeArm", "RightArm", (-5.242, 0.0, 0.0), False),
    ("RightHand", "RightForeArm", (-3.444, 0.0, 0.0), False),
    ("RightHand_End", "RightHand", (-0.623, 0.0, 0.0), True),
]

_RENAME = {
    "cmu": {},
    "mixamo": {
        "LHipJoint": None,
        "RHipJoint": None,
        "LowerBack": None,
        "Spine": "Spine",
        "Spine1": "Spine1",
        "Neck": "Spine2",
        "Neck1": "Neck",
        "LeftToeBase_End": "LeftToe_End",
        "RightToeBase_End": "RightToe_End",
        "Head_End": "HeadTop_End",
    },
    "lafan": {
        "LHipJoint": None,
        "RHipJoint": None,
        "LowerBack": None,
        "Neck": "Spine2",
        "Neck1": "Neck",
        "LeftToeBase": "LeftToe",
        "RightToeBase": "RightToe",
        "LeftToeBase_End": "LeftToe_End",
        "RightToeBase_End": "RightToe_End",
    },
}


def humanoid(scheme: str = "cmu", prefix: str = "") -> Skeleton:
    """CMU subject 01's skeleton named after `scheme` (`"cmu"`, `"mixamo"`, `"lafan"`).

    Bones a scheme lacks (CMU's zero-length `LHipJoint`, `LowerBack`) are merged into their
    parent; every name gets `prefix` (e.g. `"mixamorig:"`).
    """
    if scheme not in _RENAME:
        raise ValueError(f"unknown naming scheme {scheme!r}; one of {', '.join(_RENAME)}")
    rename = _RENAME[scheme]
    names, parents, offsets, ends = [], [], [], []
    where: dict[str, int] = {}
    carry: dict[str, tuple[str | None, np.ndarray]] = {}  # dropped bone -> (kept ancestor, offset)
    for role, parent, off, end in _CMU:
        off = np.asarray(off)
        anchor, extra = parent, np.zeros(3)
        while anchor in carry:
            anchor, more = carry[anchor]
            extra = extra + more
        new = rename.get(role, role)
        if new is None:
            carry[role] = (anchor, off + extra)
            continue
        where[role] = len(names)
        names.append(prefix + new)
        parents.append(-1 if anchor is None else where[anchor])
        offsets.append(off + extra)
        ends.append(end)
    return Skeleton(names, parents, np.asarray(offsets), end_sites=ends)


def chain(n: int = 6, length: float = 1.0, seed: int = 0) -> Skeleton:
    """An open chain of `n` bones with unequal, non-collinear links plus an End Site."""
    rng = np.random.default_rng(seed)
    offsets = [np.zeros(3)]
    for _ in range(n):
        d = np.array([0.0, 1.0, 0.0]) + 0.3 * rng.normal(size=3)
        offsets.append(length * (0.6 + 0.8 * rng.random()) * d / np.linalg.norm(d))
    names = [f"b{i}" for i in range(n)] + [f"b{n - 1}_End"]
    ends = [False] * n + [True]
    return Skeleton(names, list(range(-1, n)), np.asarray(offsets), end_sites=ends)
