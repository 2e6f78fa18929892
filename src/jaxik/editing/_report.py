"""What an edit reports: each constraint's error, the levels, the unchanged frames, the root."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING

from ..pose import Motion
from ._layers import DisplacementLayer

if TYPE_CHECKING:
    pass


@dataclasses.dataclass(frozen=True)
class LevelReport:
    level: int
    cells: int
    max_error: float
    mean_error: float
    seconds: float
    ik_seconds: float
    step: float = 1.0  # 1 = the level as fitted; < 1 = damped by the safeguard; 0 = dropped


@dataclasses.dataclass(frozen=True)
class ConstraintReport:
    """One constraint's outcome: its worst position error over its frames, and whether it holds.

    For a `Reach` the frames are the held ones (not the ease); for a `Pin` all of its frames.
    The error is the position's (a target's rotation is not checked here). For a target found
    out of reach before solving, `limit` is the farthest the chain can reach from the root
    (chain length plus the allowed root shift) and `distance` the target's distance from the
    root; both are `nan` otherwise.
    """

    name: str
    bone: str
    frames: tuple[int, int]
    max_error: float
    holds: bool
    distance: float = float("nan")
    limit: float = float("nan")

    @property
    def reachable(self) -> bool:
        return not self.distance > self.limit


@dataclasses.dataclass(frozen=True)
class EditReport:
    """What an edit did: per level the error and time; per constraint its error; locality.

    **Fields:** `levels` (`LevelReport`s), `initial_max_error`, `tol`, `converged` (every
    constraint within `tol`), `constrained_frames` (frames solved by IK), `seconds`;
    `constraints` (`ConstraintReport`s), `unchanged_frames` of `num_frames` (frames whose
    every channel is exactly as in the input), `windows` (frame ranges `(start, stop)` where
    the edit may differ from zero), `root_shift` (largest root displacement), `root_accel` and
    `root_accel_original` (largest per-frame root acceleration inside the windows, edited and
    input), `up` (how the up axis was decided) and `height` (standing height used for the
    defaults), `max_root_shift`, `root` (the moving root the root figures measure, with the
    static bones above it); the limbs' figures in the windows (`jaxik.editing._limbs`, radians
    per frame): `limb_speed` and `limb_speed_original` (largest joint angular speed of a
    two-bone limb, edited and input), `limb_demand` (the largest rate the targets ask of a
    limb, as seen from its upper joint), `limb_excess` (the largest `speed / (2 input +
    demand)` of a limb in a window: at most 1 when the swivel is kept), `limb_phases` and
    `limb_end_phases` (the most out-and-back phases of a middle joint's displacement in one
    window, and of its end's along the same direction), `limb_flips` (frames where a middle
    joint is bent through straight and the input's is not).
    """

    levels: tuple[LevelReport, ...]
    initial_max_error: float
    tol: float
    converged: bool
    constrained_frames: int
    seconds: float
    constraints: tuple[ConstraintReport, ...] = ()
    unchanged_frames: int = 0
    num_frames: int = 0
    windows: tuple[tuple[int, int], ...] = ()
    root_shift: float = 0.0
    root_accel: float = 0.0
    root_accel_original: float = 0.0
    up: str = ""
    height: float = float("nan")
    max_root_shift: float = float("nan")
    root: str = ""
    limb_speed: float = 0.0
    limb_speed_original: float = 0.0
    limb_demand: float = 0.0
    limb_excess: float = 0.0
    limb_phases: int = 0
    limb_end_phases: int = 0
    limb_flips: int = 0

    @property
    def failed(self) -> tuple[ConstraintReport, ...]:
        """The constraints that do not hold."""
        return tuple(c for c in self.constraints if not c.holds)

    def table(self) -> str:
        rows = [
            "| level | cells | step | max error | mean error | IK s | level s |",
            "|---:|---:|---:|---:|---:|---:|---:|",
            f"| start | - | - | {self.initial_max_error:.3g} | - | - | - |",
        ]
        for lv in self.levels:
            rows.append(
                f"| {lv.level} | {lv.cells} | {lv.step:g} | {lv.max_error:.3g} | "
                f"{lv.mean_error:.3g} | "
                f"{lv.ik_seconds:.3f} | {lv.seconds:.3f} |"
            )
        return "\n".join(rows)

    def constraint_table(self) -> str:
        """Every constraint with its final error and whether it holds, as a markdown table.

        Constraints of one kind on one bone whose frames touch or overlap (an edit that holds
        a bone frame by frame, as the studio's Apply does) are one row: their frame range,
        the worst error, and "yes" only if every one of them holds."""
        rows = ["| constraint | frames | max error | holds |", "|---|---|---:|---|"]
        for name, (a, b), err, holds in _grouped(self.constraints):
            rows.append(f"| {name} | {a}:{b} | {err:.3g} | {'yes' if holds else 'NO'} |")
        return "\n".join(rows)

    def summary(self) -> str:
        """A few lines: convergence, failures by name, locality and the root's smoothness."""
        spans = ", ".join(f"{a}:{b}" for a, b in self.windows) or "none"
        lines = [
            f"converged: {self.converged} (tolerance {self.tol:.3g}); up axis {self.up}, "
            f"height {self.height:.4g}",
            f"frames the edit leaves exactly unchanged: {self.unchanged_frames} of "
            f"{self.num_frames} (edit windows {spans})",
            f"root{f' {self.root}' if self.root else ''}: largest shift "
            f"{self.root_shift:.3g} (cap {self.max_root_shift:.3g}); "
            f"largest per-frame acceleration in the windows {self.root_accel:.3g} "
            f"(input {self.root_accel_original:.3g})",
            f"limbs: largest joint speed in the windows {self.limb_speed:.3g} rad/frame (input "
            f"{self.limb_speed_original:.3g}, asked by the targets {self.limb_demand:.3g}; "
            f"{self.limb_excess:.2f} of twice the input's plus that); middle joints' paths "
            f"{self.limb_phases} out-and-back phase(s) (their ends' {self.limb_end_phases}); "
            f"{self.limb_flips} frame(s) bent through straight where the input is not",
        ]
        if self.failed:
            lines.append(
                "failed: " + "; ".join(f"{c.name} (error {c.max_error:.3g})" for c in self.failed)
            )
        return "\n".join(lines)


def _grouped(constraints: Sequence[ConstraintReport]) -> list[tuple]:
    """`(name, frames, worst error, all hold)` per run of touching frame ranges of one kind
    of constraint on one bone, in the order of each run's first constraint; a run of one
    keeps its constraint's name, a longer one is named by its kind, bone and count."""
    by: dict[tuple[str, str], list[tuple[int, ConstraintReport]]] = {}
    for k, c in enumerate(constraints):
        by.setdefault((c.name.split(" ", 1)[0], c.bone), []).append((k, c))
    rows, nan = [], float("nan")
    for (kind, bone), members in by.items():
        members.sort(key=lambda m: m[1].frames)
        run = [members[0]]
        for m in [*members[1:], None]:
            if m is not None and m[1].frames[0] <= max(c.frames[1] for _, c in run):
                run.append(m)
                continue
            cs = [c for _, c in run]
            name = cs[0].name if len(cs) == 1 else f"{kind} {bone} ({len(cs)} constraints)"
            frames = (min(c.frames[0] for c in cs), max(c.frames[1] for c in cs))
            worst = max((c.max_error for c in cs if c.max_error == c.max_error), default=nan)
            rows.append((min(k for k, _ in run), name, frames, worst, all(c.holds for c in cs)))
            run = [m]
    return [r[1:] for r in sorted(rows, key=lambda r: r[0])]


class UnreachableError(ValueError):
    """Targets that no pose can meet, found before solving; `constraints` names them."""

    def __init__(self, constraints: Sequence[ConstraintReport]):
        self.constraints = tuple(constraints)
        parts = [
            f"{c.name}: the target is {c.distance:.4g} from the root, but the chain reaches "
            f"at most {c.limit:.4g} (bone lengths plus the allowed root shift)"
            for c in self.constraints
        ]
        super().__init__("unreachable: " + "; ".join(parts))


@dataclasses.dataclass(frozen=True)
class Edit:
    """The edited motion, the displacement layer that makes it, and the report."""

    motion: Motion
    layer: DisplacementLayer
    report: EditReport
