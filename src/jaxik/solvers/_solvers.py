"""Jacobian IK solvers: one `init / step / terminate` shape, driven by `_driver.py`'s loop.

Every solver minimises `0.5 |r(x)|^2 + 0.5 lam |x|^2` (`lam` = the problem's `rest_weight`).
The classic IK steps (Buss 2004; Buss & Kim 2005) are written for the residual stacked with
the rest rows, `[r; sqrt(lam) x]` with Jacobian `[J; sqrt(lam) I]`, so that with `lam = 0`
they are exactly the textbook formulas.

The linearised family (transpose, pseudo-inverse, DLS, SDLS, Gauss-Newton, LM) shares one
`init / step` body (`_AbstractLinearised`): each solver supplies its step `direction` and, for
the two that only take steps lowering the objective, a step rule (GN's halving, LM's damping).
"""

import abc
from typing import Generic, TypeVar

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jax.tree_util as jtu
import numpy as np
from equinox import AbstractVar
from jaxtyping import Array, Bool, Float

from ._param import AbstractParam, FullBody, effective_atol, effective_rtol
from ._problem import Problem
from ._results import RESULTS

__all__ = [
    "AbstractIKState",
    "AbstractIKSolver",
    "AbstractStoppingSolver",
    "JacobianTranspose",
    "PseudoInverse",
    "DampedLeastSquares",
    "SelectivelyDampedLeastSquares",
    "GaussNewton",
    "LevenbergMarquardt",
]


class AbstractIKState(eqx.Module):
    """What the driver loop and `terminate` read from any solver's loop state.

    - `err`: `(targets,)` scaled per-target errors at the current `x` (position error over the
      problem's scale, or radians).
    - `cost`: the objective at the current `x`.
    - `stalled`: the last step was negligible.
    - `fresh`: not evaluated yet: `init` may return such a state, and the first `step` then
      only evaluates `x0` (the driver does not count it). That keeps a single copy of FK and
      the Jacobian in the compiled loop.
    """

    err: AbstractVar[Float[Array, " targets"]]
    cost: AbstractVar[Float[Array, ""]]
    stalled: AbstractVar[Bool[Array, ""]]
    fresh: AbstractVar[Bool[Array, ""]]


class AbstractIKSolver(eqx.Module):
    """Base of all IK solvers, what `solve` drives: hyperparameters here, loop state in a
    separate `AbstractIKState`.

    `parameterise(problem, pose0) -> AbstractParam` (the full body by default),
    `init(param, x0) -> state`, `step(param, x, state) -> (x, state)`,
    `terminate(param, x, state) -> (done, result)`. A solver with its own tolerances derives
    from `AbstractStoppingSolver`; `WholeBody` derives from this class directly (its inner
    solver's tolerances apply).
    """

    def parameterise(self, problem: Problem, pose0) -> AbstractParam:
        """The parameterisation this solver works on (`x = 0` is `pose0`)."""
        return FullBody(problem, pose0)

    @abc.abstractmethod
    def init(self, param: AbstractParam, x: Array) -> AbstractIKState: ...

    @abc.abstractmethod
    def step(
        self, param: AbstractParam, x: Array, state: AbstractIKState
    ) -> tuple[Array, AbstractIKState]: ...

    @abc.abstractmethod
    def terminate(
        self, param: AbstractParam, x: Array, state: AbstractIKState
    ) -> tuple[Bool[Array, ""], RESULTS]: ...


class AbstractStoppingSolver(AbstractIKSolver):
    """An IK solver with its own stopping rule: the tolerances every such solver shares and the
    `terminate` built on them.

    The tolerances are keyword-only, so a solver's own main hyperparameter can be given
    positionally (`DampedLeastSquares(0.1, atol=1e-6)`):
    - `atol`: target tolerance (position error over the problem's scale, or radians), floored
      at 100 eps of the dtype; the solve stops once every active target is within it.
    - `reach_tol`: a stalled solve short of `atol` is `unreachable`, except that with a rest
      term (which keeps targets off by design) every active target within `reach_tol` is a
      success.
    """

    atol: float = eqx.field(default=1e-8, kw_only=True)
    reach_tol: float = eqx.field(default=1e-3, kw_only=True)

    def terminate(self, param: AbstractParam, x: Array, state: AbstractIKState):
        """Done when every active target is within `atol`, or when the steps have stalled.

        A stalled solve short of `atol` is `unreachable`, except that with a rest term every
        active target within `reach_tol` is a success. A `fresh` state is never done.
        """
        active = param.weights() > 0
        atol = effective_atol(self.atol, param.dtype)
        reached = jnp.all((state.err <= atol) | ~active)
        done = (reached | state.stalled) & ~state.fresh
        if param.has_rest:
            # the rest term keeps targets off by design: "close" is good enough (a weight of
            # 0 keeps nothing off, and is tested as data so that traced or not agree)
            close = jnp.all((state.err <= max(self.reach_tol, atol)) | ~active)
            reached = reached | (close & (param.rest_weight > 0))
        result = RESULTS.where(reached, RESULTS.successful, RESULTS.unreachable)
        return done, result


def _small_step(dx: Array, x: Array, rtol: float) -> Array:
    return jnp.max(jnp.abs(dx)) <= rtol * (1.0 + jnp.max(jnp.abs(x)))


def _small_change(cost_old: Array, cost_new: Array, rtol: float) -> Array:
    """A negligible relative change of the objective: slow linear convergence, e.g. a limb
    straightening towards an unreachable target, counts as a stall too."""
    return jnp.abs(cost_old - cost_new) <= rtol * cost_old


def _clip_step(dx: Array, max_step: float | None) -> Array:
    if max_step is None:
        return dx
    big = jnp.max(jnp.abs(dx))
    return dx * jnp.minimum(1.0, max_step / jnp.where(big > 0, big, 1.0))


def _damped_step(param: AbstractParam, r: Array, J: Array, x: Array, mu: Array) -> Array:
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
    return -jsl.cho_solve(jsl.cho_factor(a), param.gradient(r, J, x))


def _augmented(param: AbstractParam, r: Array, J: Array, x: Array) -> tuple[Array, Array]:
    """The residual and Jacobian with the rest rows stacked under them."""
    if not param.has_rest:
        return r, J
    s = jnp.sqrt(param.rest_weight)
    return (
        jnp.concatenate([r, s * x]),
        jnp.concatenate([J, s * jnp.eye(J.shape[1], dtype=J.dtype)], axis=0),
    )


_Rule = TypeVar("_Rule")


class _LinState(AbstractIKState, Generic[_Rule]):
    """The linearisation at the current `x` and the step rule's own state (`None` for the
    plain steps)."""

    r: Float[Array, " m"]
    J: Float[Array, "m n"]
    err: Float[Array, " targets"]
    cost: Float[Array, ""]
    stalled: Bool[Array, ""]
    fresh: Bool[Array, ""]
    rule: _Rule


def _all_finite(tree) -> Array:
    leaves = jtu.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves]))


class _AbstractLinearised(AbstractStoppingSolver, Generic[_Rule]):
    """A solver whose step is a function of the linearisation `(r, J)` at the current `x`.

    One `init / step` body: propose `dx`, evaluate `x + dx` (residual, Jacobian, errors: the
    only FK of the loop), take the step or not, detect a stall. The textbook steps take every
    step; a solver with a step rule (`admits`, `rule_update`) takes only those that do not
    raise the objective, and adapts its rule to the outcome.

    Tolerances besides `atol` and `reach_tol` (keyword-only):
    - `rtol`: a step below `rtol * (1 + |x|)` has stalled;
    - `ftol`: so has a taken step changing the objective by less than this fraction (slow
      progress towards an unreachable target);
    - `rest_rtol`: with a rest term, stop once every active target is within `reach_tol` and a
      step improves the objective by less than this fraction; 0 runs to full convergence, as
      exact implicit gradients need.
    """

    rtol: float = eqx.field(default=1e-10, kw_only=True)
    ftol: float = eqx.field(default=1e-6, kw_only=True)
    rest_rtol: float = eqx.field(default=1e-3, kw_only=True)

    @abc.abstractmethod
    def direction(self, param: AbstractParam, r: Array, J: Array, x: Array) -> Array:
        """The step `dx` from the linearisation at `x`."""

    def rule_init(self, x: Array) -> _Rule:
        """The step rule's initial state; `None`: no rule, every step is taken."""
        return None  # type: ignore[return-value]

    def propose(self, param: AbstractParam, x: Array, state: _LinState[_Rule]) -> Array:
        """The step to try from `x` (the rule may scale or damp it)."""
        return self.direction(param, state.r, state.J, x)

    def admits(
        self, param: AbstractParam, x: Array, dx: Array, state: _LinState[_Rule], cost: Array
    ) -> Bool[Array, ""] | None:
        """`None`: every step is taken, even one raising the objective (the textbook steps).
        Otherwise a step is taken where this holds and its objective `cost` is finite and no
        higher than the current one."""
        return None

    def rule_update(
        self,
        param: AbstractParam,
        x: Array,
        dx: Array,
        old: _LinState[_Rule],
        new: _LinState[_Rule],
        accept: Bool[Array, ""],
        cost: Array,
    ) -> _Rule:
        """The rule's state after the trial step `dx` from `old` (objective `cost`), taken
        where `accept`; `new` is the state after it, holding the old rule."""
        return old.rule

    def init(self, param, x):
        """An unevaluated state of the right shapes (the first step evaluates `x0`)."""
        r, err = jax.eval_shape(param.evaluate, x)
        return _LinState(
            jnp.zeros(r.shape, r.dtype),
            jnp.zeros((r.shape[0], x.shape[0]), r.dtype),
            jnp.zeros(err.shape, err.dtype),
            jnp.zeros((), x.dtype) + jnp.inf,
            jnp.asarray(False),
            jnp.asarray(True),
            self.rule_init(x),
        )

    def step(self, param, x, state):
        fresh = state.fresh
        dx = jnp.where(fresh, 0.0, self.propose(param, x, state))
        x_try = x + dx
        r, J, err = param.linearise(x_try)
        cost = param.cost(r, x_try)
        ok = self.admits(param, x, dx, state, cost)
        if ok is None:
            accept = None
            new = _LinState(r, J, err, cost, state.stalled, fresh, state.rule)
            x_new = x_try
        else:
            accept = fresh | (ok & (cost <= state.cost) & jnp.isfinite(cost))

            def pick(a, b):
                return jnp.where(accept, a, b)

            new = _LinState(
                pick(r, state.r),
                pick(J, state.J),
                pick(err, state.err),
                pick(cost, state.cost),
                state.stalled,
                fresh,
                state.rule,
            )
            x_new = pick(x_try, x)
        settled = _small_change(state.cost, cost, effective_rtol(self.ftol, x.dtype))
        settled = settled | self._rest_settled(param, err, state.cost, cost)
        if accept is not None:
            settled = accept & settled
        stalled = _small_step(dx, x, effective_rtol(self.rtol, x.dtype)) | settled
        rule = new.rule
        if accept is not None:
            rule = self.rule_update(param, x, dx, state, new, accept, cost)
            # a rule state no longer finite (LM's damping after many rejected steps) is a stall
            stalled = stalled | ~_all_finite(rule)
        stalled = stalled & ~fresh
        return x_new, _LinState(new.r, new.J, new.err, new.cost, stalled, jnp.asarray(False), rule)

    def _rest_settled(self, param, err: Array, cost_old: Array, cost_new: Array) -> Array:
        """With a rest term: every active target within `reach_tol` and the objective
        improving by less than `rest_rtol` a step. A small rest weight is only balanced by
        second-order terms of the target residuals, so the last digits of the compromise come
        at a slow linear rate; they are not worth tens of steps (and within vmap every frame
        waits for the slowest)."""
        if not param.has_rest or not self.rest_rtol > 0:
            return jnp.asarray(False)
        active = param.weights() > 0
        tol = max(self.reach_tol, effective_atol(self.atol, err.dtype))
        close = jnp.all((err <= tol) | ~active) & (param.rest_weight > 0)
        return close & _small_change(cost_old, cost_new, self.rest_rtol)


class JacobianTranspose(_AbstractLinearised[None]):
    """Jacobian transpose with Buss's step size: `dx = -alpha J^T r`,
    `alpha = <e, J J^T e> / |J J^T e|^2` (the exact line minimum of the linearised error, which
    therefore never increases). Cheap per step but slow to converge: give it many steps.
    """

    # linear convergence: a step or a change of the objective is small long before the end
    rtol: float = eqx.field(default=1e-12, kw_only=True)
    ftol: float = eqx.field(default=1e-12, kw_only=True)

    def direction(self, param, r, J, x):
        g = param.gradient(r, J, x)
        jg = J @ g
        den = jnp.sum(jg * jg)
        if param.has_rest:
            den = den + param.rest_weight * jnp.sum(g * g)
        num = jnp.sum(g * g)
        alpha = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)
        return -alpha * g


class PseudoInverse(_AbstractLinearised[None]):
    """Moore-Penrose pseudo-inverse step (paper eq. 3) by SVD: `dx = -J^+ r`, singular values
    below `rcond * s_max` cut. `max_step` caps the largest parameter change of one step
    (`None`: no cap).
    """

    rcond: float = 1e-6
    max_step: float | None = 1.0

    def direction(self, param, r, J, x):
        ra, ja = _augmented(param, r, J, x)
        u, s, vt = jnp.linalg.svd(ja, full_matrices=False)
        keep = s > self.rcond * s[0]
        inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
        dx = -(vt.T @ (inv * (u.T @ ra)))
        return _clip_step(dx, self.max_step)


class DampedLeastSquares(_AbstractLinearised[None]):
    """Damped least squares: `dx = -J^T (J J^T + damping^2 I)^-1 r`.

    Bounded at singular poses: `|dx| <= |r| / (2 damping)`. Tends to the pseudo-inverse as
    `damping -> 0`. `damping` is in the residual's units (position error / scale, radians).
    """

    damping: float = 1e-2

    def __check_init__(self):
        if not self.damping > 0:
            raise ValueError(f"DampedLeastSquares damping must be positive, got {self.damping}")

    def direction(self, param, r, J, x):
        return _damped_step(param, r, J, x, jnp.asarray(self.damping**2, J.dtype))


class SelectivelyDampedLeastSquares(_AbstractLinearised[None]):
    """Buss & Kim (2005) selectively damped least squares.

    Each singular direction `i` of `J` gets its own clamp `gamma_i = min(1, N_i / M_i)
    gamma_max`, with `N_i` the summed effector norms of `u_i` and `M_i` the effector motion
    one unit along `v_i` would cause; the total step is clamped to `gamma_max` too (in
    parameter units: `gamma_max = pi/8` is a rotation of up to pi/4).
    """

    gamma_max: float = float(np.pi / 8)
    rcond: float = 1e-10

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


class _Halving(eqx.Module):
    alpha: Float[Array, ""]  # step-length factor (halved after a rejected step)


class GaussNewton(_AbstractLinearised[_Halving]):
    """Gauss-Newton: `dx = -(J^T J + lam I)^+ (J^T r + lam x)`, the minimum-norm step when
    the problem is under-determined (row-space Cholesky with a `ridge * mean(diag J J^T)`
    regulariser), with step halving: a step that raises the objective is not taken and the
    next one is half as long (full steps again once they succeed), so the objective never
    increases. Near a solution every full step succeeds: plain Gauss-Newton. `max_step` caps
    the largest parameter change of one step.
    """

    ridge: float = 1e-12
    max_step: float | None = 1.0

    def direction(self, param, r, J, x):
        scale = jnp.sum(J * J) / J.shape[0]
        # a ridge the dtype can represent: float32 needs ~10 eps to keep J J^T definite
        ridge = max(self.ridge, 10.0 * float(jnp.finfo(J.dtype).eps))
        mu = ridge * scale + jnp.finfo(J.dtype).tiny
        return _clip_step(_damped_step(param, r, J, x, mu), self.max_step)

    def rule_init(self, x):
        return _Halving(jnp.ones((), x.dtype))

    def propose(self, param, x, state):
        return state.rule.alpha * self.direction(param, state.r, state.J, x)

    def admits(self, param, x, dx, state, cost):
        return jnp.asarray(True)  # any step that does not raise the objective

    def rule_update(self, param, x, dx, old, new, accept, cost):
        alpha = old.rule.alpha
        return _Halving(jnp.where(accept, jnp.minimum(1.0, 2.0 * alpha), 0.5 * alpha))


class _Nielsen(eqx.Module):
    mu: Float[Array, ""]  # damping
    nu: Float[Array, ""]  # its growth factor after a rejected step


class LevenbergMarquardt(_AbstractLinearised[_Nielsen]):
    """Levenberg-Marquardt with Nielsen's damping update (accept/reject by gain ratio).

    `dx = -(J^T J + (lam + mu) I)^-1 (J^T r + lam x)`; `mu` starts at
    `damping * max(diag(J^T J))` (small: IK usually starts near a solution, and rejected
    steps raise `mu` quickly); a step is accepted when it lowers the objective. Robust at
    singular poses and unreachable targets; as fast as Gauss-Newton near a solution.
    """

    damping: float = 1e-6

    def direction(self, param, r, J, x):
        """The damped step with `mu = damping * max(diag(J^T J))`, LM's first step."""
        return _damped_step(param, r, J, x, self._initial_mu(J))

    def _initial_mu(self, J: Array) -> Array:
        diag = jnp.max(jnp.sum(J * J, axis=0), initial=0.0)
        return self.damping * jnp.maximum(diag, jnp.finfo(J.dtype).eps)

    def _predicted(self, param, x, dx, state) -> Array:
        """The decrease of the objective the damped model predicts for `dx`."""
        g = param.gradient(state.r, state.J, x)
        return 0.5 * (state.rule.mu * jnp.sum(dx * dx) - jnp.sum(g * dx))

    def rule_init(self, x):
        one = jnp.ones((), x.dtype)
        return _Nielsen(one, 2 * one)

    def propose(self, param, x, state):
        return _damped_step(param, state.r, state.J, x, state.rule.mu)

    def admits(self, param, x, dx, state, cost):
        return (self._predicted(param, x, dx, state) > 0) & (cost < state.cost)

    def rule_update(self, param, x, dx, old, new, accept, cost):
        mu, nu = old.rule.mu, old.rule.nu
        pred = self._predicted(param, x, dx, old)
        gain = (old.cost - cost) / jnp.where(pred > 0, pred, 1.0)
        mu_acc = mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
        mu_new = jnp.where(accept, jnp.maximum(mu_acc, jnp.finfo(mu.dtype).tiny), mu * nu)
        # the first pass (`fresh`) only evaluates x0: the damping starts from its Jacobian
        mu_new = jnp.where(old.fresh, self._initial_mu(new.J), mu_new)
        return _Nielsen(mu_new, jnp.where(accept, 2.0, 2.0 * nu))
