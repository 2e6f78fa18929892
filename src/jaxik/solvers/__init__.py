"""Whole-body inverse kinematics: one `solve` interface, many solvers.

`Problem` (targets, locked bones, rest term) + a solver -> `solve(problem, pose0, solver)`
or `solve_clip(problem, motion, solver)` -> `Solution`. Writing a solver: derive from
`AbstractStoppingSolver` (tolerances and the shared `terminate`), or from `AbstractIKSolver`
and write `terminate` too; work on an `AbstractParam`, keep the loop state in an
`AbstractIKState`. See docs/ik.md.
"""

from ._driver import Solution as Solution
from ._driver import solve as solve
from ._driver import solve_clip as solve_clip
from ._limb import AnalyticLimb as AnalyticLimb
from ._limb import solve_limb as solve_limb
from ._limb import two_bone as two_bone
from ._optimistix import Optimistix as Optimistix
from ._param import AbstractParam as AbstractParam
from ._problem import JointLimit as JointLimit
from ._problem import OrientationTarget as OrientationTarget
from ._problem import PositionTarget as PositionTarget
from ._problem import Problem as Problem
from ._results import RESULTS as RESULTS
from ._solvers import AbstractIKSolver as AbstractIKSolver
from ._solvers import AbstractIKState as AbstractIKState
from ._solvers import AbstractStoppingSolver as AbstractStoppingSolver
from ._solvers import DampedLeastSquares as DampedLeastSquares
from ._solvers import GaussNewton as GaussNewton
from ._solvers import JacobianTranspose as JacobianTranspose
from ._solvers import LevenbergMarquardt as LevenbergMarquardt
from ._solvers import PseudoInverse as PseudoInverse
from ._solvers import SelectivelyDampedLeastSquares as SelectivelyDampedLeastSquares
from ._wholebody import LimbMap as LimbMap
from ._wholebody import WholeBody as WholeBody
from ._wholebody import guess_limbs as guess_limbs
