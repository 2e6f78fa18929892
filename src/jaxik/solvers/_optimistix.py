"""`Optimistix`: any optimistix least-squares solver (or minimiser) behind the IK interface."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float, PyTree

from ._param import AbstractParam
from ._results import RESULTS
from ._solvers import AbstractIKState, AbstractStoppingSolver

__all__ = ["Optimistix"]


class _Residual(eqx.Module):
    """The full residual `[r; sqrt(lam) x]` as an optimistix function `fn(y, args)`."""

    param: AbstractParam
    scalar: bool = eqx.field(static=True)

    def __call__(self, y, args):
        del args
        r, _ = self.param.evaluate(y)
        if self.param.has_rest:
            r = jnp.concatenate([r, jnp.sqrt(self.param.rest_weight) * y])
        if self.scalar:
            return 0.5 * jnp.sum(r * r), None
        return r, None


class _OptxState(AbstractIKState):
    inner: PyTree  # the optimistix solver's own state
    r: Float[Array, " m"]
    err: Float[Array, " targets"]
    cost: Float[Array, ""]
    stalled: Bool[Array, ""]
    failed: Bool[Array, ""]
    fresh: Bool[Array, ""]


class Optimistix(AbstractStoppingSolver):
    """Run an optimistix solver on the same residuals, through the same driver loop.

    The reference checker for the hand-written solvers: `Optimistix(optx.LevenbergMarquardt(
    rtol=1e-10, atol=1e-10))`. Any `optx.AbstractLeastSquaresSolver` works, and so does an
    `optx.AbstractMinimiser` (e.g. `optx.BFGS`) on `0.5 |r|^2`. The optimistix solver's own
    termination counts as a stall (then `reach_tol` decides between success and
    `unreachable`); a failure it reports gives `RESULTS.inner_solver_failed`.
    """

    solver: optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser

    def _fn(self, param):
        return _Residual(param, isinstance(self.solver, optx.AbstractMinimiser))

    def _info(self, param, y):
        r, err = param.evaluate(y)
        return r, err, param.cost(r, y)

    def init(self, param, x):
        fn = self._fn(param)
        f_struct, aux_struct = jax.eval_shape(lambda y: fn(y, None), x)
        inner = self.solver.init(fn, x, None, {}, f_struct, aux_struct, frozenset())
        r, err, cost = self._info(param, x)
        false = jnp.asarray(False)
        return _OptxState(inner, r, err, cost, false, false, false)

    def step(self, param, x, state):
        fn = self._fn(param)
        y, inner, _ = self.solver.step(fn, x, None, {}, state.inner, frozenset())
        done, res = self.solver.terminate(fn, y, None, {}, inner, frozenset())
        failed = res != optx.RESULTS.successful
        r, err, cost = self._info(param, y)
        return y, _OptxState(inner, r, err, cost, done | failed, failed, jnp.asarray(False))

    def terminate(self, param, x, state):
        done, result = super().terminate(param, x, state)
        return done, RESULTS.where(state.failed, RESULTS.inner_solver_failed, result)
