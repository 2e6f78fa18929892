"""`Optimistix`: any optimistix least-squares solver (or minimiser) behind the IK interface."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float

from ._param import _AbstractParam
from ._results import RESULTS
from ._solvers import AbstractIKSolver

__all__ = ["Optimistix"]


class _Residual(eqx.Module):
    """The full residual `[r; sqrt(lam) x]` as an optimistix function `fn(y, args)`."""

    param: _AbstractParam
    scalar: bool = eqx.field(static=True)

    def __call__(self, y, args):
        del args
        r, _ = self.param.evaluate(y)
        if self.param.has_rest:
            r = jnp.concatenate([r, jnp.sqrt(self.param.rest_weight) * y])
        if self.scalar:
            return 0.5 * jnp.sum(r * r), None
        return r, None


class _OptxState(eqx.Module):
    inner: Any
    r: Float[Array, " m"]
    err: Float[Array, " targets"]
    cost: Float[Array, ""]
    stalled: Bool[Array, ""]
    failed: Bool[Array, ""]
    fresh: Bool[Array, ""] = eqx.field(default_factory=lambda: jnp.asarray(False))


class Optimistix(AbstractIKSolver):
    """Run an optimistix solver on the same residuals, through the same driver loop.

    The reference checker for the hand-written solvers: `Optimistix(optx.LevenbergMarquardt(
    rtol=1e-10, atol=1e-10))`. Any `optx.AbstractLeastSquaresSolver` works, and so does an
    `optx.AbstractMinimiser` (e.g. `optx.BFGS`) on `0.5 |r|^2`. The optimistix solver's own
    termination counts as a stall (then `reach_tol` decides between success and
    `unreachable`); a failure it reports gives `RESULTS.inner_solver_failed`.
    """

    solver: optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser
    atol: float = 1e-8
    rtol: float = 0.0
    ftol: float = 0.0
    reach_tol: float = 1e-3

    def _fn(self, param):
        return _Residual(param, isinstance(self.solver, optx.AbstractMinimiser))

    def _info(self, param, y):
        r, err = param.evaluate(y)
        cost = 0.5 * jnp.sum(r * r)
        if param.has_rest:
            cost = cost + 0.5 * param.rest_weight * jnp.sum(y * y)
        return r, err, cost

    def init(self, param, x):
        fn = self._fn(param)
        f_struct, aux_struct = jax.eval_shape(lambda y: fn(y, None), x)
        inner = self.solver.init(fn, x, None, {}, f_struct, aux_struct, frozenset())
        r, err, cost = self._info(param, x)
        false = jnp.asarray(False)
        return _OptxState(inner, r, err, cost, false, false)

    def step(self, param, x, state):
        fn = self._fn(param)
        y, inner, _ = self.solver.step(fn, x, None, {}, state.inner, frozenset())
        done, res = self.solver.terminate(fn, y, None, {}, inner, frozenset())
        failed = res != optx.RESULTS.successful
        r, err, cost = self._info(param, y)
        return y, _OptxState(inner, r, err, cost, done | failed, failed)

    def terminate(self, param, x, state):
        done, result = super().terminate(param, x, state)
        return done, RESULTS.where(state.failed, RESULTS.inner_solver_failed, result)
