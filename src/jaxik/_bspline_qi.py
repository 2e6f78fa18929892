"""The quasi-interpolant's numerics: per-cell moments of the samples, their restriction to
coarser lattices, and every window's 7x7 local least-squares solve (the method and its
rank-deficiency rule are described in `jaxik.bspline`'s docstring)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._bspline_basis import SUBDIVISION, bspline_basis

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


class Moments(NamedTuple):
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


def snap(times: Array, t0: Array, t1: Array, cells) -> tuple[Array, Array, Array, Array]:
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


def segment_sums(data: Array, segments: Array, count: int) -> Array:
    # Indices are clipped to the lattice; XLA:CPU's segment sum beats `.at[].add` here.
    return jax.ops.segment_sum(data, segments, count, mode="promise_in_bounds")


def sample_grams(snapped, weights, size: int) -> tuple[Array, Array]:
    """Per-cell Gram blocks `(size, 4, 4)` and per-knot weights `(size + 1,)` of the samples."""
    k, on_knot, c, u = snapped
    b = bspline_basis(u)
    w_cell = jnp.where(on_knot, 0, weights)
    wb = w_cell[:, None] * b
    gram = segment_sums((wb[:, :, None] * b[:, None, :]).reshape(-1, 16), c, size)
    return gram.reshape(-1, 4, 4), segment_sums(weights - w_cell, k, size + 1)


def push_data(coef: Array, values: Array, row: Array, size: int) -> tuple[Array, Array]:
    """`row_sums` by one scatter over the samples (any order)."""
    both = segment_sums(coef[:, :, None] * values[:, None, :], row, 2 * size + 1)
    return jnp.moveaxis(both[:size], 1, 0), both[size:, 0]


def pull_data(coef, values, count: Array) -> tuple[Array, Array]:
    """`row_sums` for samples in time order: each row gathers its samples, the k-th of every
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
def row_sums(coef: Array, values: Array, row: Array, size: int) -> tuple[Array, Array]:
    """Sums over the samples of each row: `(4, size, C)` of `coef[s, a] * values[s]` over the
    samples in row `r < size` (a cell), and `(size + 1, C)` of `coef[s, 0] * values[s]` over
    those in row `size + k` (a knot).

    Sorted rows (times in order, as a clip's frames are) holding a few samples each are
    gathered (`pull_data`); otherwise, and for derivatives, one scatter (`push_data`). Both
    compute the same sums, in different orders of addition.
    """
    n = row.shape[0]
    # rows in time order (knot k is 2k, cell c is 2c + 1): sorted times give sorted rows
    timed = jnp.where(row < size, 2 * row + 1, 2 * (row - size))
    count = segment_sums(jnp.ones_like(row), timed, 2 * size + 1)
    most = jnp.max(count)
    in_order = jnp.all(timed[1:] >= timed[:-1])
    gather = in_order & (most * (size + 1) <= 2 * n)
    return jax.lax.cond(
        gather,
        lambda: pull_data(coef, values, count),
        lambda: push_data(coef, values, row, size),
    )


@row_sums.defjvp
def _row_sums_jvp(size, primals, tangents):
    # The sums are bilinear in (coef, values); the scatter form is transposable (reverse mode).
    coef, values, row = primals
    d_coef, d_values, _ = tangents
    out = row_sums(coef, values, row, size)
    a = push_data(d_coef, values, row, size)
    b = push_data(coef, d_values, row, size)
    return out, jax.tree.map(jnp.add, a, b)


def sample_data(snapped, coef_weights, values, size: int, gather: bool = True):
    """Per-cell sums `w B_a z` `(4, size, C)` and per-knot sums `w z` `(size + 1, C)`.

    A cell sample adds `w B_a z` to row `c`, a knot sample adds `(w z, 0, 0, 0)` to row
    `size + k` (`row_sums`). `coef_weights` is `w` (or 1 when the values are already
    weighted, as with per-channel weights). `gather=False` always scatters (`push_data`):
    less to compile, where the sums are not the time that matters.
    """
    k, on_knot, c, u = snapped
    wb = coef_weights[:, None] * bspline_basis(u)
    coef = jnp.where(on_knot[:, None], jnp.zeros_like(wb).at[:, 0].set(coef_weights), wb)
    row = jnp.where(on_knot, size + k, c)
    return (row_sums if gather else push_data)(coef, values, row, size)


def sample_moments(times, values, weights, t0, t1, cells: int) -> Moments:
    snapped = snap(times, t0, t1, cells)
    gram, knot_weight = sample_grams(snapped, weights, cells)
    cell, knot = sample_data(snapped, weights, values, cells)
    return Moments(gram, knot_weight, cell, knot)


def restrict(moments: Moments) -> Moments:
    """The same sums on half as many cells, exactly.

    A coarse cell is two fine cells and the fine knot between them (at u = 1/2); its pieces are
    fixed combinations of the fine pieces (the subdivision blocks).
    """
    gram, knot_weight, cell, knot = moments
    dtype = gram.dtype
    half = jnp.asarray(_HALF_BASIS, dtype)
    kron = jnp.asarray(np.stack([np.kron(b, b) for b in SUBDIVISION]), dtype)
    flat = gram.reshape(-1, 2, 16)
    gram_c = flat[:, 0] @ kron[0].T + flat[:, 1] @ kron[1].T
    gram_c = gram_c.reshape(-1, 4, 4) + knot_weight[1::2, None, None] * jnp.outer(half, half)
    halves = (cell[:, 0::2], cell[:, 1::2])
    cell_c = jnp.stack(
        [
            sum(
                float(SUBDIVISION[h, a, b]) * halves[h][b]
                for h in range(2)
                for b in range(4)
                if SUBDIVISION[h, a, b]
            )
            + float(_HALF_BASIS[a]) * knot[1::2]
            for a in range(4)
        ]
    )
    return Moments(gram_c, knot_weight[0::2], cell_c, knot[0::2])


class Laid(NamedTuple):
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


def lay_grams(lattices: list[Moments]) -> Laid:
    """The Gram blocks and knot weights of the lattices laid end to end (`Laid`, no data)."""
    dtype = lattices[0].gram.dtype
    gram, knot_weight = [jnp.zeros((3, 4, 4), dtype)], [jnp.zeros((2,), dtype)]
    for lattice in lattices:
        gram += [lattice.gram, gram[0]]
        knot_weight += [lattice.knot_weight, knot_weight[0]]
    return Laid(
        jnp.moveaxis(jnp.concatenate(gram), 0, -1), jnp.concatenate(knot_weight), None, None
    )


def lay_data(cell: Array, knot: Array) -> Laid:
    """One lattice's data moments with the empty cells and knots around it (`Laid`, no
    Gram parts): the data are laid one lattice at a time (copying all of them end to end cost
    more than the products that read them)."""
    return Laid(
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


def _window_inputs(laid: Laid, at=None) -> Array:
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


def materialised(finite: Array, fn, *args):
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


def apply_to_data(rows: Array, laid: Laid, at=None) -> Array:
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


def curve_operator(rows: Array, laid: Laid, at=None) -> Array:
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


def window_rows(laid: Laid, cells, rcond: Array, offsets=None, lattices=None):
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

    - `laid`: the lattices' Gram blocks and knot weights (`Laid`; the data part is unused).
    - `cells`: the lattice size, one for all windows or one per window `(windows,)`; static
      (int or numpy) or traced (the editing loop pads every level to the finest lattice and
      compiles once).
    - `rcond`: relative pivot below which a direction counts as undetermined.
    - `offsets`: each window's index within its lattice, `(windows,)` (default `0, 1, ...`).
    - `lattices`: `(starts, cells)` of the lattices (their first laid window and size), to
      also solve their end rows (`Ends`) in the same batch; the result is then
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
        at, target, source, kept = end_sources(*lattices)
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
    return rows, Ends(jnp.einsum("iaw,aw->iw", q_at, x_at), at, target, source)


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


class Ends(NamedTuple):
    """The end control points of each lattice, fitted from a neighbour's window.

    Rows `0, 1` of a lattice of `m` cells (`phi_-1`, `phi_0`) keep coefficients 1 and 2 of the
    local fit of window 2 (`phi_1`'s, which holds every B-spline non-zero on the first cell);
    rows `m + 1, m + 2` keep coefficients 4 and 5 of window `m`'s. Their own windows, cut by
    the end of the clip, hold one or two cells: fitted there alone, a step or a glitch at the
    first frame made them overshoot by more than the step (cmu_01_01's frame 0 at 1,280 cells:
    an error of 1.22 where global least squares has 0.37, as these rows have).
    """

    rows: Array  # (7, n) or (7, n, C): the rows, applied to the moments of the windows `at`
    at: Array  # (n,) laid window of the source
    target: Array  # (n,) laid window (= control row) the coefficient goes to
    source: Array  # (n,) the source's control row within its lattice


def end_sources(starts, cells):
    """`Ends` index arrays `(at, target, source)` for lattices starting at laid window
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


def with_ends(coefficients: Array, ends: Ends, laid: Laid) -> Array:
    """`coefficients` `(windows, C)` with the end rows replaced by their fits."""
    return coefficients.at[ends.target].set(apply_to_data(ends.rows, laid, ends.at))
