"""Whole-body inverse kinematics: one `solve` interface, many solvers."""

from ._driver import Solution as Solution
from ._driver import solve as solve
from ._driver import solve_clip as solve_clip
from ._optimistix import Optimistix as Optimistix
from ._problem import JointLimit as JointLimit
from ._problem import OrientationTarget as OrientationTarget
from ._problem import PositionTarget as PositionTarget
from ._problem import Problem as Problem
from ._results import RESULTS as RESULTS
from ._solvers import AbstractIKSolver as AbstractIKSolver
from ._solvers import DampedLeastSquares as DampedLeastSquares
from ._solvers import GaussNewton as GaussNewton
from ._solvers import JacobianTranspose as JacobianTranspose
from ._solvers import LevenbergMarquardt as LevenbergMarquardt
from ._solvers import PseudoInverse as PseudoInverse
from ._solvers import SelectivelyDampedLeastSquares as SelectivelyDampedLeastSquares
