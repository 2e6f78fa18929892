"""Jitted fitting drivers behind `jaxik.bspline`'s public fits: one BA level, one
quasi-interpolant (per channel group), all levels of a multilevel fit, and the residuals."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._bspline_basis import bspline_basis, evaluate_at, is_concrete, locate, refine_points
from ._bspline_qi import (
    Ends,
    Laid,
    Moments,
    apply_to_data,
    curve_operator,
    end_sources,
    lay_data,
    lay_grams,
    materialised,
    restrict,
    sample_data,
    sample_grams,
    sample_moments,
    segment_sums,
    snap,
    window_rows,
    with_ends,
)


def default_rcond(dtype) -> float:
    # Rounding leaves dependent directions with relative pivots of up to about 2,000 eps
    # (measured: 1,770 eps on frames at the knots, and each XLA fusion choice rounds them
    # differently), so the floor sits a decade above: a pivot at rounding level must never
    # decide a window's rank, or two compilations of one fit disagree. Real data in a window
    # give pivots far above it in float64 (the smallest in a dense window at the clip's end is
    # about 1e-5; a window its samples cover in part, about 1e-9).
    return float(1e4 * np.finfo(dtype).eps)


def _ba_level(times, residual, weights, t0, t1, cells: int) -> Array:
    c, u = locate(times, t0, t1, cells, clamp=True)
    b = bspline_basis(u)
    wb2 = weights[:, None] * b * b
    proposal = (b / jnp.sum(b * b, axis=-1, keepdims=True))[:, :, None] * residual[:, None, :]
    index = (c[:, None] + jnp.arange(4)).reshape(-1)
    channels = residual.shape[1]
    num = segment_sums((wb2[:, :, None] * proposal).reshape(-1, channels), index, cells + 3)
    den = segment_sums(wb2.reshape(-1), index, cells + 3)
    return jnp.where(den[:, None] > 0, num / jnp.where(den > 0, den, 1)[:, None], 0)


def _evaluate_samples(times, t0, t1, control_points) -> Array:
    c, u = locate(times, t0, t1, control_points.shape[0] - 3, clamp=True)
    return evaluate_at(control_points, c, u)


@functools.partial(jax.jit, static_argnames=("cells",))
def fit_ba_jit(times, values, weights, t0, t1, cells):
    return _ba_level(times, values, weights, t0, t1, cells)


@functools.partial(jax.jit, static_argnames=("cells",))
def fit_qi_jit(times, values, weights, t0, t1, rcond, cells):
    moments = sample_moments(times, values, weights, t0, t1, cells)
    grams, data = lay_grams([moments]), lay_data(moments.cell, moments.knot)
    laid = Laid(grams.gram, grams.knot_weight, data.cell, data.knot)
    rows, ends = window_rows(laid, cells, rcond, lattices=([0], [cells]))
    return with_ends(apply_to_data(rows, laid), ends, laid)


def fit_qi_grouped(times, values, weights, group, t0, t1, rcond, cells, size: int):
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
    snapped = snap(times, t0, t1, cells)

    def rows_of(w):
        laid = lay_grams([Moments(*sample_grams(snapped, w, size), None, None)])
        rows, ends = window_rows(laid, cells, rcond, lattices=([0], [cells]))
        return rows, ends.rows

    rows, end_rows = jax.vmap(rows_of, in_axes=1)(weights)
    rows = jnp.moveaxis(rows[group], 0, -1)  # (7, W, C)
    at, target, source = end_sources([0], [cells])[:3]
    ends = Ends(jnp.moveaxis(end_rows[group], 0, -1), at, target, source)
    w = weights[:, group]
    weighted = jnp.where(w > 0, w * values, 0)
    # editing calls this with a few constrained frames per lattice: scattered (compiles less)
    cell, knot = sample_data(snapped, jnp.ones_like(times), weighted, size, gather=False)
    laid = lay_data(cell, knot)
    return with_ends(apply_to_data(rows, laid), ends, laid)


def evaluate_padded(control_points: Array, cells, t0, t1, times: Array) -> Array:
    """Evaluate a curve of `cells` cells (may be traced) stored in a longer buffer."""
    c, u = locate(times, t0, t1, cells, clamp=True)
    return evaluate_at(control_points, c, u)


@functools.partial(jax.jit, static_argnames=("cells",))
def fit_qi_grouped_jit(times, values, weights, group, t0, t1, rcond, cells):
    return fit_qi_grouped(times, values, weights, group, t0, t1, rcond, cells, cells)


def weight_groups(weights, channels: int):
    """`(samples, G)` distinct weight columns and each channel's column, `(C,)`.

    Concrete weights are deduplicated (numpy, no compilation); traced ones cannot be, so each
    channel is its own group.
    """
    if weights.ndim == 1:
        return weights[:, None], np.zeros(channels, np.int32)
    if is_concrete(weights):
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
        return sample_moments(times, values, weights, t0, t1, cells[-1])

    lattices = [materialised(finite, moments, times, values, weights)]
    for _ in cells[1:]:  # each from the next finer, computed once (not re-fused per use)
        lattices.insert(0, materialised(finite, restrict, lattices[0]))
    sizes = np.concatenate([np.full(m + 3, m) for m in cells])
    offsets = np.concatenate([np.arange(m + 3) for m in cells])
    starts = np.cumsum([0] + [m + 3 for m in cells])
    at, target, source = (np.asarray(x) for x in end_sources(starts[:-1], cells)[:3])

    def solve(laid):
        rows, ends = window_rows(laid, sizes, rcond, offsets, lattices=(starts[:-1], cells))
        operators = (curve_operator(rows, laid), curve_operator(ends.rows, laid, ends.at))
        return rows, ends.rows, operators

    # Only the Gram parts go into the conditionals (operands they do not read are still
    # copied); laid apart, once (laid inside `solve`, each use re-fused the concatenation).
    grams = [Moments(m.gram, m.knot_weight, None, None) for m in lattices]
    laid = materialised(finite, lay_grams, grams)
    rows, end_rows, (operator, end_operator) = materialised(finite, solve, laid)

    def level_fit(lattice, rows, end_rows, operator, end_operator, total, level, m):
        laid = lay_data(lattice.cell, lattice.knot)
        start, end = starts[level], slice(4 * level, 4 * level + 4)
        phi = apply_to_data(rows, laid)
        phi_end = apply_to_data(end_rows, laid, at[end] - start)
        if total is not None:
            refined = refine_points(total)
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
        phi, total = materialised(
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
        total = phi if total is None else refine_points(total) + phi
        residual = values - _evaluate_samples(times, t0, t1, total)
        phis.append(phi)
        maxima.append(_max_residual(residual, weights))
    return phis, jnp.stack(maxima)


@functools.partial(jax.jit, static_argnames=("base_cells", "levels", "method", "with_residuals"))
def fit_multilevel_jit(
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


METHODS = ("quasi_interpolant", "ba")


def check_method(method) -> None:
    """ValueError unless `method` names a fit (`jaxik.bspline.Method`)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
