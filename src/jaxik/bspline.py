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
(`rcond` defaults to `10^4 eps` of the dtype): its coefficient is set to zero. When the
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

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._bspline_basis import (
    check_derivative,
    collapse_levels,
    evaluate_curve,
    evaluate_levels,
    is_concrete,
    refine_jit,
)
from ._bspline_fits import (
    check_method,
    default_rcond,
    fit_ba_jit,
    fit_multilevel_jit,
    fit_qi_grouped_jit,
    fit_qi_jit,
    weight_groups,
)
from ._moved import moved

__all__ = [
    "BSpline",
    "MultilevelBSpline",
    "fit_ba",
    "fit_multilevel",
    "fit_quasi_interpolant",
]

Method = Literal["quasi_interpolant", "ba"]

# With `levels=None` and a tolerance, never build more levels than this.
_MAX_LEVELS = 16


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
        if is_concrete(t0, t1):  # check on the host: no device round trip, no compilation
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
        check_derivative(derivative)
        return evaluate_curve(self.control_points, self.t0, self.t1, times, derivative)

    def __call__(self, times: Float[ArrayLike, "*times"]) -> Float[Array, "*times channels"]:
        """Values of the curve at `times` (same as `evaluate(times)`)."""
        return self.evaluate(times)

    def refine(self) -> BSpline:
        """The same curve on twice as many cells (exact knot halving).

        **Returns:**

        A `BSpline` with `2 m + 3` control points on the same domain.
        """
        return BSpline(refine_jit(self.control_points), self.t0, self.t1)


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

    def trimmed(self) -> MultilevelBSpline:
        """The levels up to the last one that is not all zero (at least one), with their
        residuals: what remains of a `fit_multilevel(..., tol=...)` that stopped early. On
        concrete values only: how many levels remain is a decision made from them."""
        if not is_concrete(*(lv.control_points for lv in self.levels)):
            raise ValueError(
                "MultilevelBSpline.trimmed() needs concrete control points: under jit, keep "
                "every level (the zero ones add nothing)"
            )
        nonzero = [bool(np.any(np.asarray(lv.control_points) != 0)) for lv in self.levels]
        keep = max((i + 1 for i, nz in enumerate(nonzero) if nz), default=1)
        residuals = None if self.residuals is None else self.residuals[:keep]
        return MultilevelBSpline(self.levels[:keep], residuals)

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
        check_derivative(derivative)
        cps = tuple(level.control_points for level in self.levels)
        return evaluate_levels(cps, self.t0, self.t1, times, derivative)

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
        return BSpline(collapse_levels(cps), self.levels[-1].t0, self.levels[-1].t1)


# ---------------------------------------------------------------------------------------------
# Input checks (on concrete inputs only; under jit nothing can be checked)


def _prepare(times, values, weights, t0, t1, name: str = "values", per_channel: bool = False):
    """Convert and check the samples: arrays of one floating dtype, values `(samples, C)`.

    Weights are `(samples,)`, or with `per_channel` also `(samples, C)`.

    Concrete inputs are checked (and converted with numpy, which costs no compilation);
    traced ones (under jit) can only have their shapes checked.
    """
    concrete = is_concrete(times, values, weights, t0, t1)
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
    return BSpline(fit_ba_jit(times, values, weights, t0, t1, cells), t0, t1)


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
      default `10^4 eps` of the dtype.

    **Returns:**

    A `BSpline` with `m + 3` control points.
    """
    cells = _check_cells("cells", cells)
    times, values, weights, t0, t1 = _prepare(times, values, weights, t0, t1, per_channel=True)
    rcond = default_rcond(times.dtype) if rcond is None else rcond
    rcond = (np if is_concrete(rcond) else jnp).asarray(rcond, times.dtype)
    if weights.ndim == 2:
        columns, group = weight_groups(weights, values.shape[1])
        cp = fit_qi_grouped_jit(times, values, columns, group, t0, t1, rcond, cells)
        return BSpline(cp, t0, t1)
    return BSpline(fit_qi_jit(times, values, weights, t0, t1, rcond, cells), t0, t1)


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
    first level whose largest residual is `<= tol`: the levels after that one are zero, and
    their residuals repeat its own. All `levels` levels are returned, traced or not, so the
    result has one structure whether or not it runs under `jax.jit`; `trimmed()` drops the
    zero levels on the host. With `tol` and no `levels`, at most as many levels are built as it
    takes for the finest lattice to reach one cell per sample.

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
    check_method(method)
    if levels is None and tol is None:
        raise ValueError("give levels, tol or both")
    if tol is not None and is_concrete(tol) and not float(tol) >= 0:
        raise ValueError(f"tol must be a non-negative number, got {tol!r}")
    times, values, weights, t0, t1 = _prepare(times, values, weights, t0, t1)
    if levels is None:
        levels = 1
        while levels < _MAX_LEVELS and base_cells * 2 ** (levels - 1) < times.shape[0]:
            levels += 1
    levels = _check_cells("levels", levels)
    rcond = default_rcond(times.dtype) if rcond is None else rcond
    rcond = (np if is_concrete(rcond) else jnp).asarray(rcond, times.dtype)
    tol_array = None if tol is None else (np if is_concrete(tol) else jnp).asarray(tol, times.dtype)
    with_residuals = bool(residuals) or tol is not None
    phis, residuals = fit_multilevel_jit(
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
    return MultilevelBSpline(tuple(BSpline(phi, t0, t1) for phi in phis), residuals)


# Pose displacement curves are editing's concept.
__getattr__ = moved(
    __name__,
    {
        "fit_displacement": "jaxik.editing",
        "fit_displacement_multilevel": "jaxik.editing",
        "evaluate_displacement": "jaxik.editing",
    },
)
