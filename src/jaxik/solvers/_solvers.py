"""Jacobian IK solvers: one `init / step / terminate` shape, driven by `_driver.run`.

Every solver minimises `0.5 |r(x)|^2 + 0.5 lam |x|^2` (`lam` = the problem's `rest_weight`).
The classic IK steps (Buss 2004; Buss & Kim 2005) are written for the residual stacked with
the rest rows, `[r; sqrt(lam) x]` with Jacobian `[J; sqrt(lam) I]`, so that with `lam = 0`
they are exactly the textbook formulas.
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jaxtyping import Array, Bool, Float

from ._param import _AbstractParam, _FullBody, effective_atol, effective_rtol
from ._problem import Problem
from ._results import RESULTS

__all__ = [
    "AbstractIKSolver",
    "JacobianTranspose",
    "PseudoInverse",
    "DampedLeastSquares",
    "SelectivelyDampedLeastSquares",
    "GaussNewton",
    "LevenbergMarquardt",
]


class AbstractIKSolver(eqx.Module):
    """Base of all IK solvers: hyperparameters here, loop state in a separate Module.

    `init(param, x0) -> state`, `step(param, x, state) -> (x, state)`,
    `terminate(param, x, state) -> (done, result)`. Every state carries the residual `r`,
    the scaled per-target errors `err` and the objective `cost` at the current `x`, a
    `stalled` flag (the last step was negligible) and a `fresh` flag: `init` may return an
    unevaluated state, and the first `step` then only evaluates `x0` (the driver does not
    count it). That keeps a single copy of FK + Jacobian in the compiled loop.

    Concrete solvers define the float fields `atol` (target tolerance: position error over
    the problem's scale, or radians), `rtol` (a step below `rtol * (1 + |x|)` has stalled),
    `ftol` (so has a step changing the objective by less than this fraction: slow progress
    towards an unreachable target), `reach_tol` (see `terminate`) and, where a rest term
    applies, `rest_rtol` (stop once the targets are within `reach_tol` and a step improves
    the objective by less than this fraction; 0 runs to full convergence, as exact implicit
    gradients need), after their own hyperparameters, so that the main hyperparameter can be
    given positionally (`DampedLeastSquares(0.1)`).
    """

    def parameterise(self, problem: Problem, pose0) -> _AbstractParam:
        return _FullBody(problem, pose0)

    @abc.abstractmethod
    def init(self, param: _AbstractParam, x: Array) -> Any: ...

    @abc.abstractmethod
    def step(self, param: _AbstractParam, x: Array, state: Any) -> tuple[Array, Any]: ...

    def terminate(self, param: _AbstractParam, x: Array, state: Any):
        """Done when every active target is within `atol`, or when the steps have stalled.

        A stalled solve short of `atol` is `unreachable`, except that with a rest term (which
        keeps targets off by design) every active target within `reach_tol` is a success.
        A `fresh` state (not evaluated yet) is never done.
        """
        active = param.weights() > 0
        atol = effective_atol(self.atol, param.dtype)
        reached = jnp.all((state.err <= atol) | ~active)
        done = (reached | state.stalled) & ~state.fresh
        if param.has_rest:
            # the rest term keeps targets off by design: "close" is good enough
            close = jnp.all((state.err <= max(self.reach_tol, atol)) | ~active)
            reached = reached | close
        result = RESULTS.where(reached, RESULTS.successful, RESULTS.unreachable)
        return done, result


def _cost(r: Array, x: Array, lam: Array) -> Array:
    return 0.5 * (jnp.sum(r * r) + lam * jnp.sum(x * x))


def _small_step(dx: Array, x: Array, rtol: float) -> Array:
    return jnp.max(jnp.abs(dx)) <= rtol * (1.0 + jnp.max(jnp.abs(x)))


def _small_change(cost_old: Array, cost_new: Array, rtol: float) -> Array:
    """A negligible relative change of the objective: slow linear convergence, e.g. a limb
    straightening towards an unreachable target, counts as a stall too."""
    return jnp.abs(cost_old - cost_new) <= rtol * cost_old


def _stalled(dx, x, cost_old, cost_new, solver) -> Array:
    rtol = effective_rtol(solver.rtol, x.dtype)
    ftol = effective_rtol(solver.ftol, x.dtype)
    return _small_step(dx, x, rtol) | _small_change(cost_old, cost_new, ftol)


def _rest_settled(param, solver, err: Array, cost_old: Array, cost_new: Array) -> Array:
    """With a rest term: every active target within `reach_tol` and the objective improving
    by less than `rest_rtol` a step. A small rest weight is only balanced by second-order
    terms of the target residuals, so the last digits of the compromise come at a slow linear
    rate; they are not worth tens of steps (and within vmap every frame waits for the slowest).
    """
    if not param.has_rest or not solver.rest_rtol > 0:
        return jnp.asarray(False)
    active = param.weights() > 0
    close = jnp.all(
        (err <= max(solver.reach_tol, effective_atol(solver.atol, err.dtype))) | ~active
    )
    return close & _small_change(cost_old, cost_new, solver.rest_rtol)


def _trial(param, solver, x, dx, state, ok):
    """Evaluate `x + dx` and keep it where it lowers the objective (and `ok(cost)`); the
    first (`fresh`) pass only evaluates `x0`. Returns `(x, fields, stalled, accept, cost)`
    with `fields` the new `(r, J, err, cost)` of the state."""
    fresh = state.fresh
    xc = x + dx
    rc, jc, errc = param.linearise(xc)
    cost_c = _cost(rc, xc, param.rest_weight)
    accept = fresh | (ok(cost_c) & (cost_c <= state.cost) & jnp.isfinite(cost_c))
    stalled = (
        _small_step(dx, x, effective_rtol(solver.rtol, x.dtype))
        | (accept & _small_change(state.cost, cost_c, effective_rtol(solver.ftol, x.dtype)))
        | (accept & _rest_settled(param, solver, errc, state.cost, cost_c))
    ) & ~fresh

    def pick(a, b):
        return jnp.where(accept, a, b)

    fields = (pick(rc, state.r), pick(jc, state.J), pick(errc, state.err), pick(cost_c, state.cost))
    return pick(xc, x), fields, stalled, accept, cost_c


def _clip_step(dx: Array, max_step: float | None) -> Array:
    if max_step is None:
        return dx
    big = jnp.max(jnp.abs(dx))
    return dx * jnp.minimum(1.0, max_step / jnp.where(big > 0, big, 1.0))


def _gradient(param: _AbstractParam, r: Array, J: Array, x: Array) -> Array:
    g = J.T @ r
    return g + param.rest_weight * x if param.has_rest else g


def _damped_step(param: _AbstractParam, r: Array, J: Array, x: Array, mu: Array) -> Array:
    """`dx = -(J^T J + (lam + mu) I)^-1 (J^T r + lam x)`, in row space when `m <= n`.

    Row space (`m x m` Cholesky): `dx = -J^T A^-1 (r - (lam/c) J x) - (lam/c) x` with
    `A = J J^T + c I`, `c = lam + mu` (push-through identity). `mu > 0` keeps `A` definite.
    """
    m, n = J.shape
    lam = param.rest_weight
    if m <= n:
        c = mu + lam if param.has_rest else mu
        a = J @ J.T + c * jnp.eye(m, dtype=J.dtype)
        rhs = r
        if param.has_rest:
            ratio = jnp.where(c > 0, lam / jnp.where(c > 0, c, 1.0), 0.0)
            rhs = r - ratio * (J @ x)
        y = jsl.cho_solve(jsl.cho_factor(a), rhs)
        dx = -J.T @ y
        if param.has_rest:
            dx = dx - ratio * x
        return dx
    c = mu + lam if param.has_rest else mu
    a = J.T @ J + c * jnp.eye(n, dtype=J.dtype)
    return -jsl.cho_solve(jsl.cho_factor(a), _gradient(param, r, J, x))


def _augmented(param: _AbstractParam, r: Array, J: Array, x: Array) -> tuple[Array, Array]:
    """The residual and Jacobian with the rest rows stacked under them."""
    if not param.has_rest:
        return r, J
    s = jnp.sqrt(param.rest_weight)
    return (
        jnp.concatenate([r, s * x]),
        jnp.concatenate([J, s * jnp.eye(J.shape[1], dtype=J.dtype)], axis=0),
    )


class _LinState(eqx.Module):
    r: Float[Array, " m"]
    J: Float[Array, "m n"]
    err: Float[Array, " targets"]
    cost: Float[Array, ""]
    stalled: Bool[Array, ""]
    fresh: Bool[Array, ""]


def _fresh_state(param: _AbstractParam, x: Array, cls=None, **extra):
    """An unevaluated state of the right shapes (the first step evaluates `x0`)."""
    r, err = jax.eval_shape(param.evaluate, x)
    z = jnp.zeros((), x.dtype)
    return (cls or _LinState)(
        jnp.zeros(r.shape, r.dtype),
        jnp.zeros((r.shape[0], x.shape[0]), r.dtype),
        jnp.zeros(err.shape, err.dtype),
        z + jnp.inf,
        jnp.asarray(False),
        jnp.asarray(True),
        **extra,
    )


class _AbstractLinearised(AbstractIKSolver):
    """A solver whose step is a function of the linearisation `(r, J)` at the current `x`."""

    @abc.abstractmethod
    def direction(self, param: _AbstractParam, r: Array, J: Array, x: Array) -> Array:
        """The step `dx` from the linearisation at `x`."""

    def init(self, param, x):
        return _fresh_state(param, x)

    def step(self, param, x, state):
        dx = jnp.where(state.fresh, 0.0, self.direction(param, state.r, state.J, x))
        x_new = x + dx
        r, J, err = param.linearise(x_new)
        cost = _cost(r, x_new, param.rest_weight)
        stalled = _stalled(dx, x, state.cost, cost, self)
        stalled = (stalled | _rest_settled(param, self, err, state.cost, cost)) & ~state.fresh
        return x_new, _LinState(r, J, err, cost, stalled, jnp.asarray(False))


class JacobianTranspose(_AbstractLinearised):
    """Jacobian transpose with Buss's step size: `dx = -alpha J^T r`,
    `alpha = <e, J J^T e> / |J J^T e|^2` (the exact line minimum of the linearised error, which
    therefore never increases). Cheap per step but slow to converge: give it many steps.
    """

    atol: float = 1e-8
    rtol: float = 1e-12
    ftol: float = 1e-12
    reach_tol: float = 1e-3
    rest_rtol: float = 1e-3

    def direction(self, param, r, J, x):
        g = _gradient(param, r, J, x)
        jg = J @ g
        den = jnp.sum(jg * jg)
        if param.has_rest:
            den = den + param.rest_weight * jnp.sum(g * g)
        num = jnp.sum(g * g)
        alpha = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)
        return -alpha * g


class PseudoInverse(_AbstractLinearised):
    """Moore-Penrose pseudo-inverse step (paper eq. 3) by SVD: `dx = -J^+ r`, singular values
    below `rcond * s_max` cut. `max_step` caps the largest parameter change of one step
    (`None`: no cap).
    """

    rcond: float = 1e-6
    max_step: float | None = 1.0
    atol: float = 1e-8
    rtol: float = 1e-10
    ftol: float = 1e-6
    reach_tol: float = 1e-3
    rest_rtol: float = 1e-3

    def direction(self, param, r, J, x):
        ra, ja = _augmented(param, r, J, x)
        u, s, vt = jnp.linalg.svd(ja, full_matrices=False)
        keep = s > self.rcond * s[0]
        inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
        dx = -(vt.T @ (inv * (u.T @ ra)))
        return _clip_step(dx, self.max_step)


class DampedLeastSquares(_AbstractLinearised):
    """Damped least squares: `dx = -J^T (J J^T + damping^2 I)^-1 r`.

    Bounded at singular poses: `|dx| <= |r| / (2 damping)`. Tends to the pseudo-inverse as
    `damping -> 0`. `damping` is in the residual's units (position error / scale, radians).
    """

    damping: float = 1e-2
    atol: float = 1e-8
    rtol: float = 1e-10
    ftol: float = 1e-6
    reach_tol: float = 1e-3
    rest_rtol: float = 1e-3

    def __check_init__(self):
        if not self.damping > 0:
            raise ValueError(f"DampedLeastSquares damping must be positive, got {self.damping}")

    def direction(self, param, r, J, x):
        return _damped_step(param, r, J, x, jnp.asarray(self.damping**2, J.dtype))


class SelectivelyDampedLeastSquares(_AbstractLinearised):
    """Buss & Kim (2005) selectively damped least squares.

    Each singular direction `i` of `J` gets its own clamp `gamma_i = min(1, N_i / M_i)
    gamma_max`, with `N_i` the summed effector norms of `u_i` and `M_i` the effector motion
    one unit along `v_i` would cause; the total step is clamped to `gamma_max` too (in
    parameter units: `gamma_max = pi/8` is a rotation of up to pi/4).
    """

    gamma_max: float = float(np.pi / 8)
    rcond: float = 1e-10
    atol: float = 1e-8
    rtol: float = 1e-10
    ftol: float = 1e-6
    reach_tol: float = 1e-3
    rest_rtol: float = 1e-3

    def direction(self, param, r, J, x):
        ra, ja = _augmented(param, r, J, x)
        m, n = ja.shape
        u, s, vt = jnp.linalg.svd(ja, full_matrices=False)
        # effector blocks: 3 rows each (targets, then rest rows per parameter triple);
        # an odd tail (joint-limit rows) forms blocks of its own
        pad = (-m) % 3
        u_p = jnp.pad(u, ((0, pad), (0, 0)))
        j_p = jnp.pad(ja, ((0, pad), (0, 0)))
        blocks_u = jnp.sqrt(jnp.sum(u_p.reshape(-1, 3, u.shape[1]) ** 2, axis=1))  # (E, k)
        rho = jnp.sqrt(jnp.sum(j_p.reshape(-1, 3, n) ** 2, axis=1))  # (E, n)
        n_i = jnp.sum(blocks_u, axis=0)  # (k,)
        keep = s > self.rcond * s[0]
        s_safe = jnp.where(keep, s, 1.0)
        m_i = jnp.sum(jnp.abs(vt) * jnp.sum(rho, axis=0)[None, :], axis=1) / s_safe  # (k,)
        gamma = jnp.minimum(1.0, n_i / jnp.where(m_i > 0, m_i, 1.0)) * self.gamma_max
        alpha = u.T @ (-ra)
        phi = (alpha / s_safe)[:, None] * vt  # (k, n)
        phi = jnp.where(keep[:, None], phi, 0.0)
        phi = _clamp_max_abs(phi, gamma[:, None])
        return _clamp_max_abs(jnp.sum(phi, axis=0), self.gamma_max)


def _clamp_max_abs(w: Array, d) -> Array:
    """Buss & Kim's ClampMaxAbs: scale `w` so its largest entry (last axis) is at most `d`."""
    big = jnp.max(jnp.abs(w), axis=-1, keepdims=True)
    return w * jnp.minimum(1.0, d / jnp.where(big > 0, big, 1.0))


class _GNState(_LinState):
    alpha: Float[Array, ""]  # step-length factor (halved after a rejected step)


class GaussNewton(_AbstractLinearised):
    """Gauss-Newton: `dx = -(J^T J + lam I)^+ (J^T r + lam x)`, the minimum-norm step when
    the problem is under-determined (row-space Cholesky with a `ridge * mean(diag J J^T)`
    regulariser), with step halving: a step that raises the objective is not taken and the
    next one is half as long (full steps again once they succeed), so the objective never
    increases. Near a solution every full step succeeds: plain Gauss-Newton. `max_step` caps
    the largest parameter change of one step.
    """

    ridge: float = 1e-12
    max_step: float | None = 1.0
    atol: float = 1e-8
    rtol: float = 1e-10
    ftol: float = 1e-6
    reach_tol: float = 1e-3
    rest_rtol: float = 1e-3

    def direction(self, param, r, J, x):
        scale = jnp.sum(J * J) / J.shape[0]
        # a ridge the dtype can represent: float32 needs ~10 eps to keep J J^T definite
        ridge = max(self.ridge, 10.0 * float(jnp.finfo(J.dtype).eps))
        mu = ridge * scale + jnp.finfo(J.dtype).tiny
        return _clip_step(_damped_step(param, r, J, x, mu), self.max_step)

    def init(self, param, x):
        return _fresh_state(param, x, _GNState, alpha=jnp.ones((), x.dtype))

    def step(self, param, x, state):
        dx = self.direction(param, state.r, state.J, x)
        dx = jnp.where(state.fresh, 0.0, state.alpha * dx)
        x, fields, stalled, accept, _ = _trial(param, self, x, dx, state, lambda c: True)
        alpha = jnp.where(accept, jnp.minimum(1.0, 2.0 * state.alpha), 0.5 * state.alpha)
        return x, _GNState(*fields, stalled, jnp.asarray(False), alpha)


class _LMState(_LinState):
    mu: Float[Array, ""]
    nu: Float[Array, ""]


class LevenbergMarquardt(AbstractIKSolver):
    """Levenberg-Marquardt with Nielsen's damping update (accept/reject by gain ratio).

    `dx = -(J^T J + (lam + mu) I)^-1 (J^T r + lam x)`; `mu` starts at
    `damping * max(diag(J^T J))` (small: IK usually starts near a solution, and rejected
    steps raise `mu` quickly); a step is accepted when it lowers the objective. Robust at
    singular poses and unreachable targets; as fast as Gauss-Newton near a solution.
    """

    damping: float = 1e-6
    atol: float = 1e-8
    rtol: float = 1e-10
    ftol: float = 1e-6
    reach_tol: float = 1e-3
    rest_rtol: float = 1e-3

    def init(self, param, x):
        one = jnp.ones((), x.dtype)
        return _fresh_state(param, x, _LMState, mu=one, nu=2 * one)

    def step(self, param, x, state):
        fresh = state.fresh
        g = _gradient(param, state.r, state.J, x)
        dx = jnp.where(fresh, 0.0, _damped_step(param, state.r, state.J, x, state.mu))
        pred = 0.5 * (state.mu * jnp.sum(dx * dx) - jnp.sum(g * dx))
        old_cost = state.cost
        x, fields, stalled, accept, cost_c = _trial(
            param, self, x, dx, state, lambda c: (pred > 0) & (c < old_cost)
        )
        gain = (old_cost - cost_c) / jnp.where(pred > 0, pred, 1.0)
        tiny = jnp.finfo(state.mu.dtype).tiny
        mu_acc = state.mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
        mu = jnp.where(accept, jnp.maximum(mu_acc, tiny), state.mu * state.nu)
        diag = jnp.max(jnp.sum(fields[1] * fields[1], axis=0), initial=0.0)
        mu0 = self.damping * jnp.maximum(diag, jnp.finfo(x.dtype).eps)
        mu = jnp.where(fresh, mu0, mu)
        nu = jnp.where(accept, 2.0, 2.0 * state.nu)
        stalled = stalled | (~jnp.isfinite(mu) & ~fresh)
        return x, _LMState(*fields, stalled, jnp.asarray(False), mu, nu)
