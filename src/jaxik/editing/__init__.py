"""Motion editing with hierarchical displacement maps (Lee & Shin 1999; Ju & Im 2008, ch. 3).

An edit adds a smooth displacement to a motion so that constraints hold: a hand reaches a
point at a frame (`Reach`), a foot stays planted over a range (`Pin`), a bone is never edited
(`Lock`). Level `l` of the edit solves IK at every constrained frame of the current motion,
turns the solutions into displacement samples (root translation and `ln(q^-1 q_target)` per
bone), fits them with one cubic B-spline level of `base_cells * 2**l` cells (the
quasi-interpolant of `jaxik.bspline`), and applies it to every frame (`p + v`, `q exp(v)`).
Levels stop once every constraint is within `tol`. Every level's control points whose basis
functions reach a frame outside the constraints' windows (plus their ease) are zero, so the
displacement there is exactly zero (docs/editing.md says why this keeps the hierarchy).

The result is a `DisplacementLayer` (the paper's second kind of key-frame values, added to the
motion data): it can be applied, scaled, saved and loaded, and applied to another take of the
same skeleton.
"""

from .._moved import moved
from ._constraints import Lock, Pin, Reach, contact_bones, detect_contacts
from ._edit import edit
from ._keyframes import Keyframes
from ._layers import (
    DisplacementLayer,
    apply_layers,
    evaluate_displacement,
    fit_displacement,
    fit_displacement_multilevel,
)
from ._plan import default_solver
from ._report import ConstraintReport, Edit, EditReport, LevelReport, UnreachableError

__all__ = [
    "Reach",
    "Pin",
    "Lock",
    "contact_bones",
    "ConstraintReport",
    "UnreachableError",
    "detect_contacts",
    "DisplacementLayer",
    "LevelReport",
    "EditReport",
    "Edit",
    "edit",
    "default_solver",
    "apply_layers",
    "fit_displacement",
    "fit_displacement_multilevel",
    "evaluate_displacement",
    "Keyframes",
]


# Layer files are read and written by jaxik.io.
__getattr__ = moved(__name__, {"load_layer": "jaxik.io", "save_layer": "jaxik.io"})
