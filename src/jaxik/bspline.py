"""Uniform cubic B-splines, BA and quasi-interpolant fitting, and multilevel fits.

A `BSpline` on `[t0, t1]` with `m` cells has `m + 3` control points `phi_-1 .. phi_m+1`
(stored at rows `0 .. m + 2`). Fitting takes scattered samples `(times, values, weights)`
that need not be sorted, uniform or dense:

- `fit_ba`: one level of multilevel B-spline approximation (Lee, Wolberg & Shin 1997).
- `fit_quasi_interpolant`: for every control point `phi_i`, the weighted least-squares fit of
  the 7 B-splines `B_i-3 .. B_i+3` to the samples in its window (in cell units, the open
  interval `(i - 2, i + 2)` where `B_i` is non-zero), keeping the middle coefficient
  (Lee, Yoo & Lee 2005; the paper's chapter 3).
- `fit_multilevel`: level 0 on `base_cells` cells, then the residual on twice as many cells,
  and so on, with either fit.

How the quasi-interpolant is computed: the 7x7 normal equations of a window are sums of
per-cell 4x4 Gram blocks (and of per-knot blocks), accumulated with one scatter over the
samples (each sample touches 4 basis functions); the middle row of each window's solution
depends only on the sample times and weights, so all channels with the same weights share it
(per-channel weights: one solve per distinct weight column), and the windows of all levels
are solved at once as one batch. For the multilevel fit the per-cell sums are
accumulated once on the finest lattice and restricted exactly to the coarser ones (the
coarse basis pieces are fixed combinations of the fine ones); the residual sums of a level
are the data's minus the Gram blocks times the sum of the previous levels (refined), so the
samples are touched only once more per level, to report the residual. Because the quasi-
interpolant reproduces every spline on its lattice, the sum of the levels equals (up to
rounding) the single-level quasi-interpolant on the finest lattice; the coarse levels give
the intermediate approximations and the early stop.

Rank-deficiency rule. Each window's fit is solved in a basis of discrete orthogonal
polynomials of degree 0..6 of its 7 coefficients, in that order, by an LDL^T factorisation
that drops a direction whose pivot is at most `rcond` times the largest diagonal entry
(`rcond` defaults to `1000 eps` of the dtype): its coefficient is set to zero. When the
samples determine the 7 coefficients this is exactly the local least-squares fit. When they
do not (few samples, the ends of the clip, a handful of constrained frames), the fit is the
least-squares one over the lowest-degree polynomials the samples determine: samples at 2
times give a line, 3 a parabola (so data at the knots give the classical
`(-f_i-1 + 8 f_i - f_i+1) / 6`), 4 a cubic; B-splines beyond the ends of the clip never take
part. Samples at a single time determine only a constant: a window at an end of the clip takes
it (the curve holds the value to the edge), an interior window takes the minimum-norm fit,
which for one sample is what BA gives: a smooth bump through the sample instead of a plateau.
A window without samples gives 0, so a fit from a few frames is exactly zero 4 cells away from
them. Nothing is divided by a dropped pivot or by zero: no NaN.

This module imports only jax, equinox, numpy and jaxtyping: it sits at the bottom of jaxik.
"""

from __future__ import annotations

import functools
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "BSpline",
    "MultilevelBSpline",
    "evaluate_displacement",
    "fit_ba",
    "fit_displacement",
    "fit_displacement_multilevel",
    "fit_multilevel",
    "fit_quasi_interpolant",
]

Method = Literal["quasi_interpolant", "ba"]
_METHODS = ("quasi_interpolant", "ba")

# With `levels=None` and a tolerance, never build more levels than this.
_MAX_LEVELS = 16


# ---------------------------------------------------------------------------------------------
# Basis, location, refinement


def _basis(u: Array, derivative: int = 0) -> Array:
    """The 4 uniform cubic B-spline pieces (or their derivatives in `u`) at `u`, stacked last."""
    v = 1 - u
    if derivative == 0:
        # B_1 and B_2 written symmetrically, so both are accurate near either end of the cell.
        b = (v * v * v / 6, (3 * u * u * u - 6 * u * u + 4) / 6)
        b += ((3 * v * v * v - 6 * v * v + 4) / 6, u * u * u / 6)
    elif derivative == 1:
        b = (-v * v / 2, (1.5 * u - 2) * u, -(1.5 * v - 2) * v, u * u / 2)
    elif derivative == 2:
        b = (v, 3 * u - 2, 3 * v - 2, u)
    elif derivative == 3:
        one = jnp.ones_like(u)
        b = (-one, 3 * one, -3 * one, one)
    else:
        raise ValueError(f"derivative must be 0, 1, 2 or 3, got {derivative!r}")
    return jnp.stack(b, axis=-1)


def _locate(times: Array, t0: Array, t1: Array, cells, clamp: bool) -> tuple[Array, Array]:
    """Cell index and local coordinate `u` in [0, 1] (outside the domain unless `clamp`).

    `cells` is an int or a traced integer scalar."""
    span = t1 - t0
    span = jnp.where(span > 0, span, 1)
    s = (times - t0) * (cells / span)
    if clamp:
        s = jnp.clip(s, 0, cells)
    c = jnp.clip(jnp.floor(s), 0, cells - 1)
    return c.astype(jnp.int32), s - c


def _evaluate_at(control_points: Array, c: Array, u: Array, derivative: int = 0) -> Array:
    """Sum of the 4 control rows `c .. c + 3` weighted by the basis at `u`."""
    b = _basis(u.astype(control_points.dtype), derivative)
    # `c` is clipped to the cells, so the rows exist: a plain row gather, without the bounds
    # checks and negative-index wrapping of `x[i]`.
    numbers = jax.lax.GatherDimensionNumbers(
        offset_dims=(c.ndim,), collapsed_slice_dims=(0,), start_index_map=(0,)
    )
    rows = [
        jax.lax.gather(
            control_points,
            (c + a)[..., None],
            numbers,
            (1, *control_points.shape[1:]),
            mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS,
        )
        for a in range(4)
    ]
    return sum(b[..., a, None] * rows[a] for a in range(4))


def _refine(control_points: Array, xp=jnp) -> Array:
    """Exact knot halving: the same curve on twice as many cells.

    `phi'_2i = (phi_i-1 + 6 phi_i + phi_i+1) / 8`, `phi'_2i+1 = (phi_i + phi_i+1) / 2`.
    `xp=np` runs it on the host (no compilation for each new size).
    """
    p = control_points
    edge = (p[:-1] + p[1:]) / 2
    vertex = (p[:-2] + 6 * p[1:-1] + p[2:]) / 8
    inner = xp.stack([edge[:-1], vertex], axis=1).reshape((-1, *p.shape[1:]))
    return xp.concatenate([inner, edge[-1:]], axis=0)


def _subdivision_blocks() -> np.ndarray:
    """`S[h, a, b]`: coarse piece `a` of a cell = sum_b S[h, a, b] fine piece `b` of half `h`."""
    coarse = np.eye(4)
    edge = (coarse[:-1] + coarse[1:]) / 2
    vertex = (coarse[:-2] + 6 * coarse[1:-1] + coarse[2:]) / 8
    fine = np.empty((5, 4))
    fine[0::2] = edge
    fine[1::2] = vertex
    return np.stack([fine[h : h + 4].T for h in range(2)])


_SUBDIVISION = _subdivision_blocks()


@functools.partial(jax.jit, static_argnames=("derivative",))
def _evaluate_curve(control_points, t0, t1, times, derivative: int):
    times = jnp.asarray(times)
    dtype = jnp.result_type(control_points, times)
    cells = control_points.shape[0] - 3
    c, u = _locate(times.astype(dtype), t0, t1, cells, clamp=False)
    out = _evaluate_at(control_points.astype(dtype), c, u, derivative)
    if derivative:
        out = out * (cells / (t1 - t0)) ** derivative
    return out


@functools.partial(jax.jit, static_argnames=("derivative",))
def _evaluate_levels(control_points, t0, t1, times, derivative: int):
    return sum(_evaluate_curve(cp, t0, t1, times, derivative) for cp in control_points)


_refine_jit = jax.jit(_refine)


def _check_derivative(derivative) -> None:
    if derivative not in (0, 1, 2, 3) or isinstance(derivative, bool):
        raise ValueError(f"derivative must be 0, 1, 2 or 3, got {derivative!r}")


@jax.jit
def _collapse(control_points):
    out = control_points[0]
    for cp in control_points[1:]:
        out = _refine(out) + cp
    return out


# ---------------------------------------------------------------------------------------------
# Curves


class BSpline(eqx.Module):
    """A uniform cubic B-spline curve with vector values on `[t0, t1]`.

    With `m = control_points.shape[0] - 3` cells of width `h = (t1 - t0) / m`, the curve is
    `f(t) = sum_j phi_j B((t - t0) / h - j)` for `j = -1 .. m + 1`, where `B` is the cubic
    B-spline centred at 0 with support `[-2, 2]`; row `j + 1` of `control_points` is `phi_j`.
    It is a pytree: jit, vmap and grad go through it.
    """

    control_points: Float[Array, "cells_plus_3 channels"]
    t0: Float[Array, ""]
    t1: Float[Array, ""]

    def __init__(
        self,
        control_points: Float[ArrayLike, "cells_plus_3 channels"],
        t0: Float[ArrayLike, ""],
        t1: Float[ArrayLike, ""],
    ):
        """Build a curve from its control points and time domain.

        **Arguments:**

        - `control_points`: `(m + 3, channels)`, with `m >= 1` cells.
        - `t0`, `t1`: start and end of the domain, `t0 < t1` (same units as the times).
        """
        cp = jnp.asarray(control_points)
        if not jnp.issubdtype(cp.dtype, jnp.floating):
            cp = cp.astype(jnp.result_type(float))
        if cp.ndim != 2 or cp.shape[0] < 4:
            raise ValueError(
                "control_points must have shape (cells + 3, channels) with at least one cell, "
                f"got shape {cp.shape}; use jax.vmap to work with several curves"
            )
        if _is_concrete(t0, t1):  # check on the host: no device round trip, no compilation
            t0, t1 = np.asarray(t0, dtype=cp.dtype), np.asarray(t1, dtype=cp.dtype)
            if t0.shape == () == t1.shape and not t0 < t1:
                raise ValueError(f"t0 must be smaller than t1, got t0={t0}, t1={t1}")
        self.control_points = cp
        self.t0 = jnp.asarray(t0, dtype=cp.dtype)
        self.t1 = jnp.asarray(t1, dtype=cp.dtype)
        if self.t0.shape != () or self.t1.shape != ():
            raise ValueError(f"t0 and t1 must be scalars, got {self.t0.shape}, {self.t1.shape}")

    @property
    def cells(self) -> int:
        """Number of cells `m`."""
        return self.control_points.shape[0] - 3

    @property
    def channels(self) -> int:
        """Number of channels (columns of the values)."""
        return self.control_points.shape[1]

    def evaluate(
        self, times: Float[ArrayLike, "*times"], derivative: int = 0
    ) -> Float[Array, "*times channels"]:
        """Values (or time derivatives) of the curve at any array of times.

        Times outside `[t0, t1]` extend the first or last polynomial piece.

        **Arguments:**

        - `times`: any shape, same units as `t0`, `t1`.
        - `derivative`: 0 (values), 1, 2 (per unit time, squared) or 3 (piecewise constant).

        **Returns:**

        Array of shape `times.shape + (channels,)`.
        """
        _check_derivative(derivative)
        return _evaluate_curve(self.control_points, self.t0, self.t1, times, derivative)

    def __call__(self, times: Float[ArrayLike, "*times"]) -> Float[Array, "*times channels"]:
        """Values of the curve at `times` (same as `evaluate(times)`)."""
        return self.evaluate(times)

    def refine(self) -> BSpline:
        """The same curve on twice as many cells (exact knot halving).

        **Returns:**

        A `BSpline` with `2 m + 3` control points on the same domain.
        """
        return BSpline(_refine_jit(self.control_points), self.t0, self.t1)


class MultilevelBSpline(eqx.Module):
    """A sum of B-spline levels on the same domain, level `l` with `base_cells * 2**l` cells."""

    levels: tuple[BSpline, ...]
    residuals: Float[Array, " levels"] | None

    def __init__(
        self, levels: tuple[BSpline, ...], residuals: Float[ArrayLike, " levels"] | None = None
    ):
        """Group fitted levels.

        **Arguments:**

        - `levels`: the levels, coarse to fine; each has twice the cells of the one before.
        - `residuals`: `(levels,)`, the largest absolute residual over the samples (with
          positive weight) and channels after each level, or None when not computed.
        """
        levels = tuple(levels)
        if not levels:
            raise ValueError("a MultilevelBSpline needs at least one level")
        for coarse, fine in zip(levels[:-1], levels[1:], strict=True):
            if fine.cells != 2 * coarse.cells or fine.channels != coarse.channels:
                raise ValueError(
                    "each level must have twice the cells and the same channels as the one "
                    f"before, got {coarse.control_points.shape} then {fine.control_points.shape}"
                )
        self.levels = levels
        self.residuals = None if residuals is None else jnp.asarray(residuals)

    @property
    def num_levels(self) -> int:
        """Number of levels."""
        return len(self.levels)

    @property
    def t0(self) -> Float[Array, ""]:
        """Start of the domain."""
        return self.levels[0].t0

    @property
    def t1(self) -> Float[Array, ""]:
        """End of the domain."""
        return self.levels[0].t1

    def evaluate(
        self, times: Float[ArrayLike, "*times"], derivative: int = 0
    ) -> Float[Array, "*times channels"]:
        """Sum of the levels (or of their derivatives) at any array of times.

        **Arguments:**

        - `times`: any shape.
        - `derivative`: 0, 1, 2 or 3, as in `BSpline.evaluate`.

        **Returns:**

        Array of shape `times.shape + (channels,)`.
        """
        _check_derivative(derivative)
        cps = tuple(level.control_points for level in self.levels)
        return _evaluate_levels(cps, self.t0, self.t1, times, derivative)

    def __call__(self, times: Float[ArrayLike, "*times"]) -> Float[Array, "*times channels"]:
        """Values at `times` (same as `evaluate(times)`)."""
        return self.evaluate(times)

    def collapse(self) -> BSpline:
        """One `BSpline` on the finest lattice equal to the sum of the levels.

        Each level is refined by exact knot halving and added to the next (Horner-like), so the
        result agrees with `evaluate` up to rounding.

        **Returns:**

        A `BSpline` with `base_cells * 2**(levels - 1) + 3` control points.
        """
        cps = tuple(level.control_points for level in self.levels)
        return BSpline(_collapse(cps), self.levels[-1].t0, self.levels[-1].t1)


# ---------------------------------------------------------------------------------------------
# Input checks (on concrete inputs only; under jit nothing can be checked)


def _is_concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _prepare(times, values, weights, t0, t1, name: str = "values", per_channel: bool = False):
    """Convert and check the samples: arrays of one floating dtype, values `(samples, C)`.

    Weights are `(samples,)`, or with `per_channel` also `(samples, C)`.

    Concrete inputs are checked (and converted with numpy, which costs no compilation);
    traced ones (under jit) can only have their shapes checked.
    """
    concrete = _is_concrete(times, values, weights, t0, t1)
    xp = np if concrete else jnp
    times = xp.asarray(times)
    values = xp.asarray(values)
    if times.ndim != 1:
        raise ValueError(f"times must be one-dimensional (samples,), got shape {times.shape}")
    if values.ndim not in (1, 2):
        raise ValueError(f"{name} must have shape (samples, channels), got shape {values.shape}")
    if values.shape[0] != times.shape[0]:
        raise ValueError(
            f"{name} has {values.shape[0]} samples but times has {times.shape[0]} "
            f"(shapes {values.shape} and {times.shape})"
        )
    if times.shape[0] == 0:
        raise ValueError("at least one sample is needed, got none")
    if values.ndim == 1:
        values = values[:, None]
    if weights is not None:
        weights = xp.asarray(weights)
        if per_channel and weights.ndim == 2:
            if weights.shape != values.shape:
                raise ValueError(
                    f"per-channel weights must have shape (samples, channels) = "
                    f"{values.shape}, got {weights.shape}"
                )
        elif weights.shape != times.shape:
            also = f" or (samples, channels) = {values.shape}" if per_channel else ""
            raise ValueError(
                f"weights must have shape (samples,) = {times.shape}{also}, got {weights.shape}"
            )
    dtype = jnp.result_type(times, values, *([] if weights is None else [weights]), 1.0)
    times = times.astype(dtype, copy=False)
    values = values.astype(dtype, copy=False)
    weights = xp.ones_like(times) if weights is None else weights.astype(dtype, copy=False)
    auto = t0 is None and t1 is None
    t0 = xp.min(times) if t0 is None else xp.asarray(t0, dtype=dtype)
    t1 = xp.max(times) if t1 is None else xp.asarray(t1, dtype=dtype)
    if t0.shape != () or t1.shape != ():
        raise ValueError(f"t0 and t1 must be scalars, got shapes {t0.shape} and {t1.shape}")
    if concrete:
        _check_finite("times", times)
        _check_finite(name, values)
        _check_finite("weights", weights)
        if not (np.isfinite(t0) and np.isfinite(t1)):
            raise ValueError(f"t0 and t1 must be finite, got t0={t0}, t1={t1}")
        if not t0 < t1:
            hint = " (all sample times are equal: pass t0 and t1)" if auto else ""
            raise ValueError(f"t0 must be smaller than t1, got t0={t0}, t1={t1}{hint}")
        outside = np.flatnonzero((times < t0) | (times > t1))
        if outside.size:
            i = int(outside[0])
            raise ValueError(
                f"{outside.size} sample times lie outside [t0, t1] = [{t0}, {t1}], "
                f"first times[{i}] = {times[i]}"
            )
        negative = np.argwhere(weights < 0)
        if negative.size:
            i = tuple(int(x) for x in negative[0])
            where = ", ".join(map(str, i))
            raise ValueError(f"weights must be non-negative, got weights[{where}] = {weights[i]}")
    return times, values, weights, t0, t1


def _check_finite(name: str, x: Array) -> None:
    x_np = np.asarray(x)
    bad = ~np.isfinite(x_np)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        kind = "NaN" if np.isnan(x_np[index]) else "inf"
        raise ValueError(
            f"{name} contains {bad.sum()} non-finite entries, first {name}{list(index)} = {kind}"
        )


def _check_cells(name: str, cells) -> int:
    if isinstance(cells, bool) or not isinstance(cells, int | np.integer) or cells < 1:
        raise ValueError(f"{name} must be a positive int, got {cells!r}")
    return int(cells)


def _check_method(method) -> None:
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")


def _default_rcond(dtype) -> float:
    # Rounding leaves dependent directions with relative pivots of a few hundred eps at most;
    # real data in a window give pivots far above this in float64 (the smallest in a dense
    # window at the clip's end is about 1e-5).
    return float(1000 * np.finfo(dtype).eps)


# ---------------------------------------------------------------------------------------------
# Fitting kernels
#
# Quasi-interpolant bookkeeping on a lattice of m cells. A sample at cell coordinate s lies
# either on a knot k (s == k up to rounding) or inside cell c with local coordinate u in (0, 1).
# The window of control row j (paper index i = j - 1) is the open interval (i - 2, i + 2) where
# B_i is non-zero: cells j - 3 .. j and knots j - 2 .. j. Knot samples are kept apart from the
# cells because a knot on the window's boundary must not count in it; this is what makes data
# at the knots give the classical (-f_i-1 + 8 f_i - f_i+1) / 6.
#
# Layouts are chosen for XLA:CPU (measured): channels last and contiguous, batches of
# small matrices with the batch last, and explicit sums of shifted slices rather than small
# einsums, which it runs several times slower.

# Basis values at a knot (u = 0: B_3 vanishes) and at the middle of a cell.
_KNOT_BASIS = np.array([1.0, 4.0, 1.0]) / 6
_HALF_BASIS = np.array([1.0, 23.0, 23.0, 1.0]) / 48


class _Moments(NamedTuple):
    """Per-lattice sums over the samples (weights `w`, values `z`, basis pieces `B_a`)."""

    gram: Array  # (m, 4, 4): sum over the samples inside cell c of w B_a B_b
    knot_weight: Array  # (m + 1,): sum over the samples on knot k of w
    cell: Array  # (4, m, C): sum over the samples inside cell c of w B_a z
    knot: Array  # (m + 1, C): sum over the samples on knot k of w z


def _local_basis(lo: int, hi: int) -> np.ndarray:
    """Basis (columns) of a window's 7 local coefficients, of which `lo .. hi` exist.

    Discrete orthonormal polynomials of degree 0, 1, ... on the existing coefficients (nested:
    the first `d + 1` span the coefficient sequences of the polynomials of degree `<= d`),
    then unit vectors on the coefficients beyond the ends of the clip (never determined).
    """
    k = np.arange(lo, hi + 1)
    vander = np.vander((k - 3.0) / 3, hi - lo + 1, increasing=True)
    q, r = np.linalg.qr(vander)
    basis = np.zeros((7, 7))
    basis[lo : hi + 1, : hi - lo + 1] = q * np.sign(np.diag(r))
    for col, missing in enumerate([*range(lo), *range(hi + 1, 7)]):
        basis[missing, hi - lo + 1 + col] = 1
    return basis


def _snap(times: Array, t0: Array, t1: Array, cells) -> tuple[Array, Array, Array, Array]:
    """Knot index, knot flag, cell index and local coordinate of every sample.

    `cells` is an int or a traced integer scalar."""
    span = t1 - t0
    span = jnp.where(span > 0, span, 1)
    s = jnp.clip((times - t0) * (cells / span), 0, cells)
    k = jnp.round(s)
    # Within rounding of a knot counts as on it (times computed as t0 + k h, say).
    eps = jnp.finfo(times.dtype).eps
    tol = 4 * eps * cells * (1 + jnp.maximum(jnp.abs(t0), jnp.abs(t1)) / span)
    on_knot = jnp.abs(s - k) <= tol
    c = jnp.clip(jnp.floor(s), 0, cells - 1)
    return k.astype(jnp.int32), on_knot, c.astype(jnp.int32), s - c


def _segment_sum(data: Array, segments: Array, count: int) -> Array:
    # Indices are clipped to the lattice; XLA:CPU's segment sum beats `.at[].add` here.
    return jax.ops.segment_sum(data, segments, count, mode="promise_in_bounds")


def _sample_grams(snapped, weights, size: int) -> tuple[Array, Array]:
    """Per-cell Gram blocks `(size, 4, 4)` and per-knot weights `(size + 1,)` of the samples."""
    k, on_knot, c, u = snapped
    b = _basis(u)
    w_cell = jnp.where(on_knot, 0, weights)
    wb = w_cell[:, None] * b
    gram = _segment_sum((wb[:, :, None] * b[:, None, :]).reshape(-1, 16), c, size)
    return gram.reshape(-1, 4, 4), _segment_sum(weights - w_cell, k, size + 1)


def _push_data(coef: Array, values: Array, row: Array, size: int) -> tuple[Array, Array]:
    """`_row_sums` by one scatter over the samples (any order)."""
    both = _segment_sum(coef[:, :, None] * values[:, None, :], row, 2 * size + 1)
    return jnp.moveaxis(both[:size], 1, 0), both[size:, 0]


def _pull_data(coef, values, count: Array) -> tuple[Array, Array]:
    """`_row_sums` for samples in time order: each row gathers its samples, the k-th of every
    row in pass k, as many passes as the fullest row has samples. On XLA:CPU a gather of whole
    rows of channels is about twice as fast as the scatter when rows hold a few samples each.
    `count` is the samples per row in time order (knot 0, cell 0, knot 1, ...)."""
    n = values.shape[0]
    start = jnp.cumsum(count) - count

    def gather(start, count, width):
        def body(carry):
            k, total = carry
            i = jnp.minimum(start + k, n - 1)
            ok = (k < count)[:, None, None]
            return k + 1, total + jnp.where(ok, coef[i, :width, None] * values[i][:, None], 0)

        zero = jnp.zeros((start.shape[0], width, values.shape[1]), values.dtype)
        most = jnp.max(count)
        return jax.lax.while_loop(lambda c: c[0] < most, body, (0, zero))[1]

    cell = gather(start[1::2], count[1::2], 4)
    knot = gather(start[0::2], count[0::2], 1)
    return jnp.moveaxis(cell, 1, 0), knot[:, 0]


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _row_sums(coef: Array, values: Array, row: Array, size: int) -> tuple[Array, Array]:
    """Sums over the samples of each row: `(4, size, C)` of `coef[s, a] * values[s]` over the
    samples in row `r < size` (a cell), and `(size + 1, C)` of `coef[s, 0] * values[s]` over
    those in row `size + k` (a knot).

    Sorted rows (times in order, as a clip's frames are) holding a few samples each are
    gathered (`_pull_data`); otherwise, and for derivatives, one scatter (`_push_data`). Both
    compute the same sums, in different orders of addition.
    """
    n = row.shape[0]
    # rows in time order (knot k is 2k, cell c is 2c + 1): sorted times give sorted rows
    timed = jnp.where(row < size, 2 * row + 1, 2 * (row - size))
    count = _segment_sum(jnp.ones_like(row), timed, 2 * size + 1)
    most = jnp.max(count)
    in_order = jnp.all(timed[1:] >= timed[:-1])
    gather = in_order & (most * (size + 1) <= 2 * n)
    return jax.lax.cond(
        gather,
        lambda: _pull_data(coef, values, count),
        lambda: _push_data(coef, values, row, size),
    )


@_row_sums.defjvp
def _row_sums_jvp(size, primals, tangents):
    # The sums are bilinear in (coef, values); the scatter form is transposable (reverse mode).
    coef, values, row = primals
    d_coef, d_values, _ = tangents
    out = _row_sums(coef, values, row, size)
    a = _push_data(d_coef, values, row, size)
    b = _push_data(coef, d_values, row, size)
    return out, jax.tree.map(jnp.add, a, b)


def _sample_data(snapped, coef_weights, values, size: int, gather: bool = True):
    """Per-cell sums `w B_a z` `(4, size, C)` and per-knot sums `w z` `(size + 1, C)`.

    A cell sample adds `w B_a z` to row `c`, a knot sample adds `(w z, 0, 0, 0)` to row
    `size + k` (`_row_sums`). `coef_weights` is `w` (or 1 when the values are already
    weighted, as with per-channel weights). `gather=False` always scatters (`_push_data`):
    less to compile, where the sums are not the time that matters.
    """
    k, on_knot, c, u = snapped
    wb = coef_weights[:, None] * _basis(u)
    coef = jnp.where(on_knot[:, None], jnp.zeros_like(wb).at[:, 0].set(coef_weights), wb)
    row = jnp.where(on_knot, size + k, c)
    return (_row_sums if gather else _push_data)(coef, values, row, size)


def _sample_moments(times, values, weights, t0, t1, cells: int) -> _Moments:
    snapped = _snap(times, t0, t1, cells)
    gram, knot_weight = _sample_grams(snapped, weights, cells)
    cell, knot = _sample_data(snapped, weights, values, cells)
    return _Moments(gram, knot_weight, cell, knot)


def _restrict(moments: _Moments) -> _Moments:
    """The same sums on half as many cells, exactly.

    A coarse cell is two fine cells and the fine knot between them (at u = 1/2); its pieces are
    fixed combinations of the fine pieces (the subdivision blocks).
    """
    gram, knot_weight, cell, knot = moments
    dtype = gram.dtype
    half = jnp.asarray(_HALF_BASIS, dtype)
    kron = jnp.asarray(np.stack([np.kron(b, b) for b in _SUBDIVISION]), dtype)
    flat = gram.reshape(-1, 2, 16)
    gram_c = flat[:, 0] @ kron[0].T + flat[:, 1] @ kron[1].T
    gram_c = gram_c.reshape(-1, 4, 4) + knot_weight[1::2, None, None] * jnp.outer(half, half)
    halves = (cell[:, 0::2], cell[:, 1::2])
    cell_c = jnp.stack(
        [
            sum(
                float(_SUBDIVISION[h, a, b]) * halves[h][b]
                for h in range(2)
                for b in range(4)
                if _SUBDIVISION[h, a, b]
            )
            + float(_HALF_BASIS[a]) * knot[1::2]
            for a in range(4)
        ]
    )
    return _Moments(gram_c, knot_weight[0::2], cell_c, knot[0::2])


class _Laid(NamedTuple):
    """Lattices laid end to end, with 3 empty cells and 2 empty knots around each.

    Window `w` of the result covers cells `w .. w + 3` and knots `w .. w + 2` of these arrays;
    the windows of lattice `l` (`m_l + 3` of them) follow those of lattice `l - 1`. Work on all
    lattices is then one set of operations, and the empty padding makes the basis functions
    that do not exist at the ends of a clip drop out (zero rows and columns).
    """

    gram: Array  # (4, 4, P): batch last
    knot_weight: Array  # (P - 1,)
    cell: Array  # (4, P, C)
    knot: Array  # (P - 1, C)


def _lay_grams(lattices: list[_Moments]) -> _Laid:
    """The Gram blocks and knot weights of the lattices laid end to end (`_Laid`, no data)."""
    dtype = lattices[0].gram.dtype
    gram, knot_weight = [jnp.zeros((3, 4, 4), dtype)], [jnp.zeros((2,), dtype)]
    for lattice in lattices:
        gram += [lattice.gram, gram[0]]
        knot_weight += [lattice.knot_weight, knot_weight[0]]
    return _Laid(
        jnp.moveaxis(jnp.concatenate(gram), 0, -1), jnp.concatenate(knot_weight), None, None
    )


def _lay_data(cell: Array, knot: Array) -> _Laid:
    """One lattice's data moments with the empty cells and knots around it (`_Laid`, no
    Gram parts): the data are laid one lattice at a time (copying all of them end to end cost
    more than the products that read them)."""
    return _Laid(
        None, None, jnp.pad(cell, ((0, 0), (3, 3), (0, 0))), jnp.pad(knot, ((2, 2), (0, 0)))
    )


def _stencils(x: Array, windows: int, at, axis: int = 0, width: int = 4) -> list[Array]:
    """`[x[w + d] for d in range(width)]` along `axis`, for every window `w` (`at is None`:
    slices) or for the windows `at` (indices: one gather for all `d`)."""
    if at is None:
        return [jax.lax.slice_in_dim(x, d, d + windows, axis=axis) for d in range(width)]
    block = jnp.take(x, at[:, None] + np.arange(width), axis=axis)
    return [jax.lax.index_in_dim(block, d, axis=axis + 1, keepdims=False) for d in range(width)]


# Gram entries `(a, b)`, `a <= b`, of one cell (the blocks are symmetric).
_UPPER = [(a, b) for a in range(4) for b in range(a, 4)]


def _window_inputs(laid: _Laid, at=None) -> Array:
    """What each window's normal matrix is made of: `(43, windows)` (or of the windows `at`).

    The 10 distinct Gram entries of its cells `w + d` (d = 0 .. 3), then the sample weight on
    its knots `w + e` (e = 0, 1, 2). The normal matrix, and any fixed change of basis of it, is
    a fixed linear map of these (`_window_map`): one matrix product for all windows.
    """
    gram, knot = laid.gram, laid.knot_weight
    windows = gram.shape[-1] - 3 if at is None else at.shape[0]
    cells = _stencils(gram, windows, at, axis=2)
    rows = [cells[d][a, b] for d in range(4) for a, b in _UPPER]
    return jnp.stack(rows + _stencils(knot, windows, at, width=3))


def _window_map(q: np.ndarray) -> np.ndarray:
    """`(57, 43)`: window inputs to `Q^T G Q` (49 entries), `G[:, 3]` and `tr G`.

    `G` is the window's 7x7 normal matrix: cell `w + d` touches the local basis functions
    `d .. d + 3`, knot `w + e` touches `e + 1 .. e + 3` (basis values `(1, 4, 1) / 6`).
    """
    out = np.zeros((57, 43))
    unit = np.zeros(43)
    for r in range(43):
        unit[:] = 0
        unit[r] = 1
        g = np.zeros((7, 7))
        for d in range(4):
            block = np.zeros((4, 4))
            for (a, b), v in zip(_UPPER, unit[10 * d : 10 * d + 10], strict=True):
                block[a, b] = block[b, a] = v
            g[d : d + 4, d : d + 4] += block
        for e in range(3):
            g[e + 1 : e + 4, e + 1 : e + 4] += unit[40 + e] * np.outer(_KNOT_BASIS, _KNOT_BASIS)
        out[:, r] = np.concatenate([(q.T @ g @ q).reshape(-1), g[:, 3], [np.trace(g)]])
    return out


def _computed(finite: Array, fn, *args):
    """`fn(*args)`, computed once into memory before any consumer reads it.

    XLA:CPU fuses cheap element-wise producers into each consumer, including gathers that read
    each element thousands of times (measured: the residual pass several times slower), and
    neither `optimization_barrier` nor a reduction stops it; the outputs of a conditional it
    cannot decide at compile time are materialised. `fn` runs inside the conditional, so its
    results are written once, where the consumers read them (returning already computed
    values from it would copy them: measured 2-3 ms of the 7-level fit). `finite` is True for
    valid inputs; when it is not (non-finite times) the result is NaN (floats) or 0, as
    meaningless as it would be anyway.
    """

    def invalid(*args):
        def fill(s):
            return jnp.full(
                s.shape, jnp.nan if jnp.issubdtype(s.dtype, jnp.floating) else 0, s.dtype
            )

        return jax.tree.map(fill, jax.eval_shape(fn, *args))

    return jax.lax.cond(finite, fn, invalid, *args)


def _knot_rows(rows: Array) -> list[Array]:
    """Row weight of the knot `w + e` (e = 0, 1, 2) in window `w`: `rows[e+1:e+4] . beta`."""
    beta = _KNOT_BASIS
    return [sum(float(beta[i]) * rows[e + 1 + i] for i in range(3)) for e in range(3)]


def _apply_to_data(rows: Array, laid: _Laid, at=None) -> Array:
    """Each window's kept coefficient from the data's moments: `(windows, C)`.

    `rows` is `(7, windows)`, shared by all channels, or `(7, windows, C)`, one per channel;
    with `at` (window indices, `(windows,)`) the rows apply to those windows' moments.
    """
    windows = rows.shape[1]
    cells = _stencils(laid.cell, windows, at, axis=1)
    knots = _stencils(laid.knot, windows, at, width=3)
    rows = rows if rows.ndim == 3 else rows[:, :, None]
    terms = [rows[d + a] * cells[d][a] for d in range(4) for a in range(4)]
    terms += [alpha * knots[e] for e, alpha in enumerate(_knot_rows(rows))]
    return sum(terms)


def _curve_operator(rows: Array, laid: _Laid, at=None) -> Array:
    """What each window's coefficient takes from a curve on its lattice: `(7, windows)`.

    Fitting the samples of a spline `psi` gives, in window `w` (control row `j`), the sum over
    offsets `o = -3 .. 3` of `K[o + 3, w] * psi[j + o]`: the window rows applied to the Gram
    blocks. The multilevel fit subtracts this from the data part for the levels above. With
    `at`, the rows are those of the windows `at` (and `j` their control rows).
    """
    windows = rows.shape[-1]
    cells = _stencils(laid.gram, windows, at, axis=2)
    knots = _stencils(laid.knot_weight, windows, at, width=3)
    out = [0.0] * 7
    for d in range(4):
        for b in range(4):
            out[d + b] = out[d + b] + sum(rows[d + a] * cells[d][a, b] for a in range(4))
    for e, alpha in enumerate(_knot_rows(rows)):
        for i in range(3):
            out[e + i + 1] = out[e + i + 1] + float(_KNOT_BASIS[i]) * alpha * knots[e]
    return jnp.stack(out)


def _ldl_loop(h: Array, b: Array, floor: Array) -> tuple[Array, Array]:
    """`_ldl_solve` as `fori_loop`s (less to compile)."""
    k = h.shape[0]
    index = jnp.arange(k)

    def factor(j, carry):
        a, low, inv, rank = carry
        d = a[j, j]
        keep = d > floor
        inv_d = jnp.where(keep, 1 / jnp.where(keep, d, 1), 0)
        col = jnp.where((index > j)[:, None], a[:, j] * inv_d, 0)
        a = a - col[:, None] * a[j][None]  # eliminate direction j from the rows below
        return a, low.at[:, j].set(col), inv.at[j].set(inv_d), rank + keep

    zeros = jnp.zeros_like(b)
    rank = jnp.zeros(b.shape[1:], jnp.int32)
    _, low, inv, rank = jax.lax.fori_loop(0, k, factor, (h, jnp.zeros_like(h), zeros, rank))
    y = jax.lax.fori_loop(0, k, lambda j, y: y - low[:, j] * y[j], b)
    z = y * inv

    def back(i, x):
        j = k - 1 - i
        return x.at[j].set(z[j] - jnp.sum(low[:, j] * x, axis=0))

    return jax.lax.fori_loop(0, k, back, zeros), rank


def _ldl_solve(h: Array, b: Array, rcond: Array, unroll: bool = True) -> tuple[Array, Array]:
    """Solve `H x = b` for a batch `(k, k, W)` of PSD matrices, dropping weak directions.

    LDL^T without pivoting, in the order of the basis. A direction whose pivot (the part of its
    diagonal not explained by the earlier directions) is `<= rcond * max_i H_ii` is dropped: its
    coefficient is zero and the solve goes on with the others, so the result is the least-
    squares solution over the earliest directions the data determine. No division by a dropped
    pivot, so no NaN. Whole-batch operations with the batch on the last axis: on XLA:CPU far
    cheaper than one LAPACK call per small matrix. `unroll=True` unrolls the `k` steps, each on
    the trailing block (measured: 3x faster than the `fori_loop` of in-place updates at 5,000
    windows, but twice the compile time; `unroll=False` is the loop). Returns `x` and the
    number of directions kept (the rank), `(W,)`.
    """
    k = h.shape[0]
    # Relative to the largest diagonal, not the direction's own: a direction the samples barely
    # touch has a diagonal at rounding level, and so would its pivot.
    floor = rcond * jnp.max(jnp.diagonal(h), axis=-1)
    if not unroll:
        return _ldl_loop(h, b, floor)
    cols, invs, rank = [], [], jnp.zeros(b.shape[1:], jnp.int32)
    a = h
    for _ in range(k):  # eliminate the leading direction of the trailing block
        d = a[0, 0]
        keep = d > floor
        inv_d = jnp.where(keep, 1 / jnp.where(keep, d, 1), 0)
        col = a[1:, 0] * inv_d
        a = a[1:, 1:] - col[:, None] * a[0, 1:][None]
        cols.append(col)
        invs.append(inv_d)
        rank = rank + keep
    y, rest = [], b
    for j in range(k):  # forward: L y = b
        y.append(rest[0])
        rest = rest[1:] - cols[j] * rest[0]
    x = [y[k - 1] * invs[k - 1]]
    for j in reversed(range(k - 1)):  # back: L^T x = D^-1 y
        x.insert(0, y[j] * invs[j] - jnp.sum(cols[j] * jnp.stack(x), axis=0))
    return jnp.stack(x), rank


def _window_rows(laid: _Laid, cells, rcond: Array, offsets=None, lattices=None):
    """Middle row of every window's local least-squares fit: `(7, windows)`.

    The fit is solved in the polynomial basis of `_local_basis`, dropping the directions the
    samples do not determine (`_ldl_solve`). When the window determines all its B-spline
    coefficients this is the plain local least-squares fit; when it does not, the fit is the
    lowest-degree one the samples determine: 2 sample times give a line, 3 a parabola (so data
    at the knots give `(-f_i-1 + 8 f_i - f_i+1) / 6`), 4 a cubic. B-splines beyond the ends of
    the clip are never determined and get no weight. Samples at a single time determine only a
    constant: at the ends of the clip the window takes it; inside, it takes the minimum-norm
    fit instead, `phi = G[:, 3] . r / tr(G)^2` (G has rank one), which is what BA gives for an
    isolated sample: a bump that peaks at the sample and fades smoothly, not a plateau.

    **Arguments:**

    - `laid`: the lattices' Gram blocks and knot weights (`_Laid`; the data part is unused).
    - `cells`: the lattice size, one for all windows or one per window `(windows,)`; static
      (int or numpy) or traced (the editing loop pads every level to the finest lattice and
      compiles once).
    - `rcond`: relative pivot below which a direction counts as undetermined.
    - `offsets`: each window's index within its lattice, `(windows,)` (default `0, 1, ...`).
    - `lattices`: `(starts, cells)` of the lattices (their first laid window and size), to
      also solve their end rows (`_Ends`) in the same batch; the result is then
      `(rows, ends)`.
    """
    inputs = _window_inputs(laid)
    dtype, windows = inputs.dtype, inputs.shape[-1]
    j = np.arange(windows) if offsets is None else np.asarray(offsets)
    lo = 3 - np.minimum(j, 3)
    hi_raw = cells + 5 - j
    hi = (np if isinstance(hi_raw, np.ndarray) else jnp).clip(hi_raw, 3, 6)
    interior = (lo == 0) & (hi_raw >= 6)
    static = isinstance(interior, np.ndarray)
    if lattices is not None:  # the end rows: their sources' systems, another coefficient
        at, target, source, kept = _end_sources(*lattices)
    if static:
        # Interior windows share one basis: one matrix product maps every window's inputs to
        # its normal matrix in that basis (on XLA:CPU several times faster than building the
        # matrices and transforming them); the few windows at the ends of each lattice get
        # their own map.
        out = jnp.asarray(_WINDOW_MAPS[0, 3], dtype) @ inputs
        q = jnp.asarray(_BASES[0, 3], dtype)
        rhs = jnp.broadcast_to(q[3][:, None], (7, windows))
        ends = np.flatnonzero(~interior)
        if ends.size:
            maps = jnp.asarray(_WINDOW_MAPS[lo[ends], hi[ends] - 3], dtype)
            out = out.at[:, ends].set(jnp.einsum("erk,ke->re", maps, inputs[:, ends]))
            q_ends = jnp.asarray(np.moveaxis(_BASES[lo[ends], hi[ends] - 3], 0, -1), dtype)
            rhs = rhs.at[:, ends].set(q_ends[3])
        h = out[:49].reshape(7, 7, windows)
        if lattices is not None:
            q_at = jnp.asarray(np.moveaxis(_BASES[lo[at], hi[at] - 3], 0, -1), dtype)
    else:  # traced lattice size: where the ends are is known only at run time
        out = jnp.asarray(_WINDOW_MAPS_PLAIN, dtype) @ inputs
        g = out[:49].reshape(7, 7, windows)
        q = jnp.moveaxis(jnp.asarray(_BASES, dtype)[lo, hi - 3], 0, -1)  # (7, 7, windows)
        h, rhs = jnp.einsum("iaw,ijw,jbw->abw", q, g, q), q[3]
        if lattices is not None:
            q_at = q[:, :, at]
    extra = None
    if lattices is not None:  # row `kept` of each source's basis
        extra = (h[:, :, at], q_at[kept, :, np.arange(kept.size)].T)
    # A traced lattice size is editing's (a few hundred windows, where compile time matters
    # more than run time): the loop there.
    x, rank, x_at = _ldl_solve_with(h, rhs, rcond, extra, unroll=static)
    if static:
        rows = q @ x
        if ends.size:
            rows = rows.at[:, ends].set(jnp.einsum("iaw,aw->iw", q_ends, x[:, ends]))
    else:
        rows = jnp.einsum("iaw,aw->iw", q, x)
    g3, trace = out[49:56], out[56]
    trace = jnp.where(trace > 0, trace, 1)
    isolated = (rank == 1) & interior
    rows = jnp.where(isolated, g3 / trace**2, rows)
    if lattices is None:
        return rows
    return rows, _Ends(jnp.einsum("iaw,aw->iw", q_at, x_at), at, target, source)


def _ldl_solve_with(h: Array, b: Array, rcond: Array, extra, unroll: bool = True):
    """`_ldl_solve` of `h x = b`, and of the systems `extra = (h, b)` in the same batch (one
    compiled solve): `(x, rank, x_extra)`."""
    if extra is None:
        return (*_ldl_solve(h, b, rcond, unroll), None)
    windows = h.shape[-1]
    h = jnp.concatenate([h, extra[0]], axis=-1)
    x, rank = _ldl_solve(h, jnp.concatenate([b, extra[1]], axis=-1), rcond, unroll)
    return x[:, :windows], rank[:windows], x[:, windows:]


# Local bases of every window extent `(lo, hi)`, `lo` in 0..3, `hi` in 3..6, and the maps from
# window inputs to the normal matrix in each basis (and in the B-spline basis itself).
_BASES = np.stack([np.stack([_local_basis(lo, hi) for hi in range(3, 7)]) for lo in range(4)])
_WINDOW_MAPS = np.stack([np.stack([_window_map(q) for q in row]) for row in _BASES])
_WINDOW_MAPS_PLAIN = _window_map(np.eye(7))


class _Ends(NamedTuple):
    """The end control points of each lattice, fitted from a neighbour's window.

    Rows `0, 1` of a lattice of `m` cells (`phi_-1`, `phi_0`) keep coefficients 1 and 2 of the
    local fit of window 2 (`phi_1`'s, which holds every B-spline non-zero on the first cell);
    rows `m + 1, m + 2` keep coefficients 4 and 5 of window `m`'s. Their own windows, cut by
    the end of the clip, hold one or two cells: fitted there alone, a step or a glitch at the
    first frame made them overshoot by more than the step (cmu_01_01's frame 0 at 1,280 cells:
    an error of 1.22 against 0.37 for global least squares; 0.37 now).
    """

    rows: Array  # (7, n) or (7, n, C): the rows, applied to the moments of the windows `at`
    at: Array  # (n,) laid window of the source
    target: Array  # (n,) laid window (= control row) the coefficient goes to
    source: Array  # (n,) the source's control row within its lattice


def _end_sources(starts, cells):
    """`_Ends` index arrays `(at, target, source)` for lattices starting at laid window
    `starts[l]` with `cells[l]` cells (static ints: numpy; or one traced lattice size), and
    the coefficient each end row keeps from its source's fit (static: 1, 2, 4, 5)."""
    xp = np if all(isinstance(m, (int, np.integer)) for m in cells) else jnp
    parts = []
    for start, m in zip(starts, cells, strict=True):
        source = xp.stack([xp.asarray(2), xp.asarray(2), xp.asarray(m), xp.asarray(m)])
        target = xp.stack([xp.asarray(0), xp.asarray(1), xp.asarray(m + 1), xp.asarray(m + 2)])
        parts.append((start + source, start + target, source))
    at, target, source = (xp.concatenate([p[i] for p in parts]) for i in range(3))
    return at, target, source, np.tile([1, 2, 4, 5], len(parts))


def _with_ends(coefficients: Array, ends: _Ends, laid: _Laid) -> Array:
    """`coefficients` `(windows, C)` with the end rows replaced by their fits."""
    return coefficients.at[ends.target].set(_apply_to_data(ends.rows, laid, ends.at))


def _ba_level(times, residual, weights, t0, t1, cells: int) -> Array:
    c, u = _locate(times, t0, t1, cells, clamp=True)
    b = _basis(u)
    wb2 = weights[:, None] * b * b
    proposal = (b / jnp.sum(b * b, axis=-1, keepdims=True))[:, :, None] * residual[:, None, :]
    index = (c[:, None] + jnp.arange(4)).reshape(-1)
    channels = residual.shape[1]
    num = _segment_sum((wb2[:, :, None] * proposal).reshape(-1, channels), index, cells + 3)
    den = _segment_sum(wb2.reshape(-1), index, cells + 3)
    return jnp.where(den[:, None] > 0, num / jnp.where(den > 0, den, 1)[:, None], 0)


def _evaluate_samples(times, t0, t1, control_points) -> Array:
    c, u = _locate(times, t0, t1, control_points.shape[0] - 3, clamp=True)
    return _evaluate_at(control_points, c, u)


@functools.partial(jax.jit, static_argnames=("cells",))
def _fit_ba_jit(times, values, weights, t0, t1, cells):
    return _ba_level(times, values, weights, t0, t1, cells)


@functools.partial(jax.jit, static_argnames=("cells",))
def _fit_qi_jit(times, values, weights, t0, t1, rcond, cells):
    moments = _sample_moments(times, values, weights, t0, t1, cells)
    grams, data = _lay_grams([moments]), _lay_data(moments.cell, moments.knot)
    laid = _Laid(grams.gram, grams.knot_weight, data.cell, data.knot)
    rows, ends = _window_rows(laid, cells, rcond, lattices=([0], [cells]))
    return _with_ends(_apply_to_data(rows, laid), ends, laid)


def _fit_qi_grouped(times, values, weights, group, t0, t1, rcond, cells, size: int):
    """Quasi-interpolant with per-channel sample weights: `(size + 3, C)` control points.

    `weights` is `(samples, G)`, one column per distinct weight pattern, and `group` `(C,)`
    says which column each channel uses: the window solves depend only on the times and the
    weights, so channels of one pattern share them (one batch of `G` solves, not `C`). A
    channel's data moments use its own weights. `cells` may be traced (`<= size`, the static
    buffer): the lattice's cells past `cells` see no samples, so the control rows past
    `cells + 2` come out exactly zero; editing pads every level to its finest lattice so the
    fit compiles once. The caller guarantees `1 <= cells <= size` (a traced value cannot be
    checked here; a larger one would scatter out of the buffer).

    A sample with weight 0 contributes nothing even if its value is not finite (the values
    are masked, not multiplied by 0).
    """
    snapped = _snap(times, t0, t1, cells)

    def rows_of(w):
        laid = _lay_grams([_Moments(*_sample_grams(snapped, w, size), None, None)])
        rows, ends = _window_rows(laid, cells, rcond, lattices=([0], [cells]))
        return rows, ends.rows

    rows, end_rows = jax.vmap(rows_of, in_axes=1)(weights)
    rows = jnp.moveaxis(rows[group], 0, -1)  # (7, W, C)
    at, target, source = _end_sources([0], [cells])[:3]
    ends = _Ends(jnp.moveaxis(end_rows[group], 0, -1), at, target, source)
    w = weights[:, group]
    weighted = jnp.where(w > 0, w * values, 0)
    # editing calls this with a few constrained frames per lattice: scattered (compiles less)
    cell, knot = _sample_data(snapped, jnp.ones_like(times), weighted, size, gather=False)
    laid = _lay_data(cell, knot)
    return _with_ends(_apply_to_data(rows, laid), ends, laid)


def _evaluate_padded(control_points: Array, cells, t0, t1, times: Array) -> Array:
    """Evaluate a curve of `cells` cells (may be traced) stored in a longer buffer."""
    c, u = _locate(times, t0, t1, cells, clamp=True)
    return _evaluate_at(control_points, c, u)


@functools.partial(jax.jit, static_argnames=("cells",))
def _fit_qi_grouped_jit(times, values, weights, group, t0, t1, rcond, cells):
    return _fit_qi_grouped(times, values, weights, group, t0, t1, rcond, cells, cells)


def _weight_groups(weights, channels: int):
    """`(samples, G)` distinct weight columns and each channel's column, `(C,)`.

    Concrete weights are deduplicated (numpy, no compilation); traced ones cannot be, so each
    channel is its own group.
    """
    if weights.ndim == 1:
        return weights[:, None], np.zeros(channels, np.int32)
    if _is_concrete(weights):
        unique, group = np.unique(np.asarray(weights), axis=1, return_inverse=True)
        return unique, group.reshape(-1).astype(np.int32)
    return weights, np.arange(channels, dtype=np.int32)


def _qi_levels(times, values, weights, t0, t1, rcond, cells):
    """Quasi-interpolant levels (coarse to fine), each fitted to the residual of the others.

    The moments are accumulated once, on the finest lattice, and restricted exactly to the
    coarser ones. The window rows depend only on the times and weights: one batched solve for
    all levels. Level `l`'s coefficients are then its data part (its moments through its
    window rows) minus the curve operator applied to the sum of the levels above (refined to
    its lattice): a 7-term product per level. The data moments are never laid end to end
    (copying them cost more than the products).
    """
    finite = jnp.isfinite(t1 - t0)

    def moments(times, values, weights):
        return _sample_moments(times, values, weights, t0, t1, cells[-1])

    lattices = [_computed(finite, moments, times, values, weights)]
    for _ in cells[1:]:  # each from the next finer, computed once (not re-fused per use)
        lattices.insert(0, _computed(finite, _restrict, lattices[0]))
    sizes = np.concatenate([np.full(m + 3, m) for m in cells])
    offsets = np.concatenate([np.arange(m + 3) for m in cells])
    starts = np.cumsum([0] + [m + 3 for m in cells])
    at, target, source = (np.asarray(x) for x in _end_sources(starts[:-1], cells)[:3])

    def solve(laid):
        rows, ends = _window_rows(laid, sizes, rcond, offsets, lattices=(starts[:-1], cells))
        operators = (_curve_operator(rows, laid), _curve_operator(ends.rows, laid, ends.at))
        return rows, ends.rows, operators

    # Only the Gram parts go into the conditionals (operands they do not read are still
    # copied); laid apart, once (laid inside `solve`, each use re-fused the concatenation).
    grams = [_Moments(m.gram, m.knot_weight, None, None) for m in lattices]
    laid = _computed(finite, _lay_grams, grams)
    rows, end_rows, (operator, end_operator) = _computed(finite, solve, laid)

    def level_fit(lattice, rows, end_rows, operator, end_operator, total, level, m):
        laid = _lay_data(lattice.cell, lattice.knot)
        start, end = starts[level], slice(4 * level, 4 * level + 4)
        phi = _apply_to_data(rows, laid)
        phi_end = _apply_to_data(end_rows, laid, at[end] - start)
        if total is not None:
            refined = _refine(total)
            padded = jnp.pad(refined, ((3, 3), (0, 0)))
            phi = phi - sum(operator[o, :, None] * padded[o : o + m + 3] for o in range(7))
            phi_end = phi_end - sum(
                end_operator[o, :, None] * padded[source[end] + o] for o in range(7)
            )
        phi = phi.at[target[end] - start].set(phi_end)
        return phi, phi if total is None else refined + phi

    phis, totals, total = [], [], None
    for level, m in enumerate(cells):
        window, end = (
            slice(int(starts[level]), int(starts[level + 1])),
            slice(4 * level, 4 * level + 4),
        )
        fit = functools.partial(level_fit, level=level, m=m)
        phi, total = _computed(
            finite,
            fit,
            lattices[level],
            rows[:, window],
            end_rows[:, end],
            operator[:, window],
            end_operator[:, end],
            total,
        )
        phis.append(phi)
        totals.append(total)
    return phis, totals


def _max_residual(residual, weights):
    return jnp.max(jnp.where(weights > 0, jnp.max(jnp.abs(residual), axis=-1), 0), axis=-1)


_RESIDUAL_CHUNK = 1024


def _residual_maxima(times, values, weights, t0, t1, totals) -> Array:
    """Largest residual of each level's sum, `(levels,)`, in chunks of samples.

    All levels of a chunk are evaluated together (on XLA:CPU one stacked reduction is several
    times faster than one per level) and the chunks run in a loop: evaluating every sample at
    once needs a temporary of `levels x samples x channels` values, and above about 32 MB the
    allocator maps fresh pages for it on every call (measured: the page faults cost more than
    the arithmetic).
    """
    n = times.shape[0]
    chunk = min(n, _RESIDUAL_CHUNK)
    count = -(-n // chunk)
    pad = count * chunk - n
    times = jnp.pad(times, (0, pad), constant_values=t0).reshape(count, chunk)
    values = jnp.pad(values, ((0, pad), (0, 0))).reshape(count, chunk, -1)
    weights = jnp.pad(weights, (0, pad)).reshape(count, chunk)  # padding has weight 0

    def body(i, best):
        fitted = jnp.stack([_evaluate_samples(times[i], t0, t1, total) for total in totals])
        return jnp.maximum(best, _max_residual(values[i][None] - fitted, weights[i]))

    return jax.lax.fori_loop(0, count, body, jnp.zeros(len(totals), values.dtype))


def _ba_levels(times, values, weights, t0, t1, cells):
    phis, maxima, residual, total = [], [], values, None
    for m in cells:
        phi = _ba_level(times, residual, weights, t0, t1, m)
        total = phi if total is None else _refine(total) + phi
        residual = values - _evaluate_samples(times, t0, t1, total)
        phis.append(phi)
        maxima.append(_max_residual(residual, weights))
    return phis, jnp.stack(maxima)


@functools.partial(jax.jit, static_argnames=("base_cells", "levels", "method", "with_residuals"))
def _fit_multilevel_jit(
    times, values, weights, t0, t1, rcond, tol, base_cells, levels, method, with_residuals
):
    cells = [base_cells * 2**level for level in range(levels)]
    if method == "ba":
        phis, residuals = _ba_levels(times, values, weights, t0, t1, cells)
    else:
        phis, totals = _qi_levels(times, values, weights, t0, t1, rcond, cells)
        if not with_residuals:
            return phis, None
        residuals = _residual_maxima(times, values, weights, t0, t1, totals)
    if tol is not None:
        # Levels after the first one within tolerance are zero (fixed shapes under jit).
        met = residuals <= tol
        done_before = jnp.concatenate([jnp.zeros((1,), bool), jnp.cumsum(met)[:-1] > 0])
        phis = [jnp.where(done_before[level], 0, phi) for level, phi in enumerate(phis)]
        first = jnp.argmax(met)
        stop = jnp.where(jnp.any(met), first, levels - 1)
        residuals = jnp.where(jnp.arange(levels) > stop, residuals[stop], residuals)
    return phis, residuals


# ---------------------------------------------------------------------------------------------
# Public fitting API


def fit_ba(
    times: Float[ArrayLike, " samples"],
    values: Float[ArrayLike, "samples channels"],
    cells: int,
    weights: Float[ArrayLike, " samples"] | None = None,
    *,
    t0: Float[ArrayLike, ""] | None = None,
    t1: Float[ArrayLike, ""] | None = None,
) -> BSpline:
    """Fit one level of multilevel B-spline approximation (BA of Lee, Wolberg & Shin 1997).

    Each sample proposes `w_a z / sum_b w_b^2` to its 4 control points (`w_a` its basis
    values) and each control point takes the `w_a^2`-weighted mean of its proposals; control
    points without samples are 0. One BA level is a smoothing operator: it does not reproduce
    constants, even on dense data (the multilevel sum corrects this).

    **Arguments:**

    - `times`: `(samples,)`, any order, inside `[t0, t1]`.
    - `values`: `(samples, channels)` (or `(samples,)` for one channel).
    - `cells`: number of cells `m` of the fitted curve.
    - `weights`: optional `(samples,)` non-negative sample weights.
    - `t0`, `t1`: the domain; default the smallest and largest sample time.

    **Returns:**

    A `BSpline` with `m + 3` control points.
    """
    cells = _check_cells("cells", cells)
    times, values, weights, t0, t1 = _prepare(times, values, weights, t0, t1)
    return BSpline(_fit_ba_jit(times, values, weights, t0, t1, cells), t0, t1)


def fit_quasi_interpolant(
    times: Float[ArrayLike, " samples"],
    values: Float[ArrayLike, "samples channels"],
    cells: int,
    weights: Float[ArrayLike, " samples"] | Float[ArrayLike, "samples channels"] | None = None,
    *,
    t0: Float[ArrayLike, ""] | None = None,
    t1: Float[ArrayLike, ""] | None = None,
    rcond: float | None = None,
) -> BSpline:
    """Fit a cubic B-spline by local least-squares quasi-interpolation.

    Control point `i` is the middle coefficient of the weighted least-squares fit of the 7
    B-splines `B_i-3 .. B_i+3` to the samples in its window, the open interval `(i - 2, i + 2)`
    in cell units (where `B_i` is non-zero). The result reproduces any cubic spline on the
    lattice (so any cubic polynomial) when every window determines its fit, and has error
    `O(h^4)` on smooth data. A window the samples do not determine is fitted with the lowest-
    degree polynomial they determine (rule in the module docstring); no NaN.

    **Arguments:**

    - `times`: `(samples,)`, any order, inside `[t0, t1]`.
    - `values`: `(samples, channels)` (or `(samples,)` for one channel).
    - `cells`: number of cells `m` of the fitted curve.
    - `weights`: optional non-negative sample weights, `(samples,)`, or `(samples, channels)`
      to weight every channel's samples apart (a channel whose weights are all zero comes out
      zero). Channels with the same weight column share their local solves, so a few distinct
      patterns cost little more than one.
    - `t0`, `t1`: the domain; default the smallest and largest sample time.
    - `rcond`: relative pivot below which a direction of a local fit counts as undetermined;
      default `1000 eps` of the dtype.

    **Returns:**

    A `BSpline` with `m + 3` control points.
    """
    cells = _check_cells("cells", cells)
    times, values, weights, t0, t1 = _prepare(times, values, weights, t0, t1, per_channel=True)
    rcond = _default_rcond(times.dtype) if rcond is None else rcond
    rcond = (np if _is_concrete(rcond) else jnp).asarray(rcond, times.dtype)
    if weights.ndim == 2:
        columns, group = _weight_groups(weights, values.shape[1])
        cp = _fit_qi_grouped_jit(times, values, columns, group, t0, t1, rcond, cells)
        return BSpline(cp, t0, t1)
    return BSpline(_fit_qi_jit(times, values, weights, t0, t1, rcond, cells), t0, t1)


def fit_multilevel(
    times: Float[ArrayLike, " samples"],
    values: Float[ArrayLike, "samples channels"],
    base_cells: int,
    levels: int | None = None,
    tol: float | None = None,
    method: Method = "quasi_interpolant",
    *,
    weights: Float[ArrayLike, " samples"] | None = None,
    t0: Float[ArrayLike, ""] | None = None,
    t1: Float[ArrayLike, ""] | None = None,
    rcond: float | None = None,
    residuals: bool = True,
) -> MultilevelBSpline:
    """Fit a multilevel cubic B-spline: each level fits the residual of the levels before.

    Level `l` has `base_cells * 2**l` cells. Fitting stops after `levels` levels, or after the
    first level whose largest residual is `<= tol`. With `tol` and concrete inputs the levels
    after that one are dropped; under `jax.jit` all levels are kept (fixed shapes) and the ones
    after it are zero. With `tol` and no `levels`, at most as many levels are built as it takes
    for the finest lattice to reach one cell per sample.

    **Arguments:**

    - `times`: `(samples,)`, any order, inside `[t0, t1]`.
    - `values`: `(samples, channels)` (or `(samples,)` for one channel).
    - `base_cells`: cells of level 0.
    - `levels`: maximum number of levels (required if `tol` is None).
    - `tol`: stop once the largest absolute residual (samples with positive weight, all
      channels) is at most this.
    - `method`: `"quasi_interpolant"` (default) or `"ba"`, the fit used for every level.
    - `weights`: optional `(samples,)` non-negative sample weights.
    - `t0`, `t1`: the domain; default the smallest and largest sample time.
    - `rcond`: for the quasi-interpolant, as in `fit_quasi_interpolant`.
    - `residuals`: report the largest residual after each level. For the quasi-interpolant
      this is one more pass over the samples per level (a third to a half of the time of a
      multilevel fit); `False` skips it unless `tol` needs it.

    **Returns:**

    A `MultilevelBSpline`; its `residuals` field holds the largest residual after each level
    (None if not computed).
    """
    base_cells = _check_cells("base_cells", base_cells)
    _check_method(method)
    if levels is None and tol is None:
        raise ValueError("give levels, tol or both")
    if tol is not None and _is_concrete(tol) and not float(tol) >= 0:
        raise ValueError(f"tol must be a non-negative number, got {tol!r}")
    times, values, weights, t0, t1 = _prepare(times, values, weights, t0, t1)
    if levels is None:
        levels = 1
        while levels < _MAX_LEVELS and base_cells * 2 ** (levels - 1) < times.shape[0]:
            levels += 1
    levels = _check_cells("levels", levels)
    rcond = _default_rcond(times.dtype) if rcond is None else rcond
    rcond = (np if _is_concrete(rcond) else jnp).asarray(rcond, times.dtype)
    tol_array = (
        None if tol is None else (np if _is_concrete(tol) else jnp).asarray(tol, times.dtype)
    )
    with_residuals = bool(residuals) or tol is not None
    phis, residuals = _fit_multilevel_jit(
        times,
        values,
        weights,
        t0,
        t1,
        rcond,
        tol_array,
        base_cells,
        levels,
        method,
        with_residuals,
    )
    if tol is not None and _is_concrete(residuals, tol_array):
        met = np.flatnonzero(np.asarray(residuals) <= float(tol))
        if met.size:
            keep = int(met[0]) + 1
            phis, residuals = phis[:keep], residuals[:keep]
    return MultilevelBSpline(tuple(BSpline(phi, t0, t1) for phi in phis), residuals)


# ---------------------------------------------------------------------------------------------
# Motion helpers: displacement curves for a whole pose (root translation + rotation vectors)


def _flatten_pose(root, rotations, times_shape):
    root = jnp.asarray(root)
    rotations = jnp.asarray(rotations)
    n = times_shape[0] if times_shape else None
    if root.ndim != 2 or root.shape[1] != 3:
        raise ValueError(f"root displacements must have shape (samples, 3), got {root.shape}")
    if rotations.ndim != 3 or rotations.shape[2] != 3:
        raise ValueError(
            f"rotation displacements must have shape (samples, bones, 3), got {rotations.shape}"
        )
    if root.shape[0] != rotations.shape[0] or (n is not None and root.shape[0] != n):
        raise ValueError(
            f"root {root.shape}, rotations {rotations.shape} and times {times_shape} must have "
            "the same number of samples"
        )
    flat = rotations.reshape(rotations.shape[0], -1)
    return jnp.concatenate([root, flat], axis=1)


def fit_displacement(
    times: Float[ArrayLike, " samples"],
    root: Float[ArrayLike, "samples 3"],
    rotations: Float[ArrayLike, "samples bones 3"],
    cells: int,
    weights: Float[ArrayLike, " samples"] | None = None,
    *,
    t0: Float[ArrayLike, ""] | None = None,
    t1: Float[ArrayLike, ""] | None = None,
    method: Method = "quasi_interpolant",
) -> BSpline:
    """Fit one displacement level for a whole pose: root translation and rotation vectors.

    All `3 + 3 * bones` channels are fitted at once (they share the local systems). Frames
    without samples get no constraint; the displacement fades to zero away from the samples.

    **Arguments:**

    - `times`: `(samples,)` sample times (e.g. constrained frame indices).
    - `root`: `(samples, 3)` root translation displacements.
    - `rotations`: `(samples, bones, 3)` rotation-vector displacements per bone.
    - `cells`: number of cells of the curve.
    - `weights`: optional non-negative sample weights, `(samples,)`; with the quasi-interpolant
      also `(samples, 3 + 3 * bones)`, one column per channel (as `fit_quasi_interpolant`).
    - `t0`, `t1`: the domain (pass the clip's first and last frame times); default the
      smallest and largest sample time.
    - `method`: `"quasi_interpolant"` (default) or `"ba"`.

    **Returns:**

    A `BSpline` with `3 + 3 * bones` channels (root first, then bones in order); read it back
    with `evaluate_displacement`.
    """
    _check_method(method)
    flat = _flatten_pose(root, rotations, jnp.shape(times))
    fit = fit_quasi_interpolant if method == "quasi_interpolant" else fit_ba
    return fit(times, flat, cells, weights, t0=t0, t1=t1)


def fit_displacement_multilevel(
    times: Float[ArrayLike, " samples"],
    root: Float[ArrayLike, "samples 3"],
    rotations: Float[ArrayLike, "samples bones 3"],
    base_cells: int,
    levels: int | None = None,
    tol: float | None = None,
    method: Method = "quasi_interpolant",
    *,
    weights: Float[ArrayLike, " samples"] | None = None,
    t0: Float[ArrayLike, ""] | None = None,
    t1: Float[ArrayLike, ""] | None = None,
) -> MultilevelBSpline:
    """Fit a multilevel displacement curve for a whole pose (see `fit_multilevel`).

    **Arguments:**

    - `times`: `(samples,)` sample times.
    - `root`: `(samples, 3)` root translation displacements.
    - `rotations`: `(samples, bones, 3)` rotation-vector displacements per bone.
    - `base_cells`, `levels`, `tol`, `method`, `weights`, `t0`, `t1`: as in `fit_multilevel`.

    **Returns:**

    A `MultilevelBSpline` with `3 + 3 * bones` channels; read it back with
    `evaluate_displacement`.
    """
    flat = _flatten_pose(root, rotations, jnp.shape(times))
    return fit_multilevel(
        times, flat, base_cells, levels, tol, method, weights=weights, t0=t0, t1=t1
    )


def evaluate_displacement(
    curve: BSpline | MultilevelBSpline, times: Float[ArrayLike, "*times"]
) -> tuple[Float[Array, "*times 3"], Float[Array, "*times bones 3"]]:
    """Evaluate a pose displacement curve back into root and per-bone parts.

    **Arguments:**

    - `curve`: a curve from `fit_displacement` or `fit_displacement_multilevel`
      (`3 + 3 * bones` channels).
    - `times`: any shape.

    **Returns:**

    `(root, rotations)` with shapes `times.shape + (3,)` and `times.shape + (bones, 3)`.
    """
    flat = curve.evaluate(times)
    channels = flat.shape[-1]
    if channels < 3 or channels % 3:
        raise ValueError(f"a pose displacement curve has 3 + 3 * bones channels, got {channels}")
    rotations = flat[..., 3:]
    return flat[..., :3], rotations.reshape(*rotations.shape[:-1], (channels - 3) // 3, 3)
