"""Cubic B-splines, BA, the quasi-interpolant and multilevel fits (jaxik.bspline).

References are independent of the code under test: scipy's BSpline and make_lsq_spline on the
same knots, closed forms, analytic derivatives of polynomials and finite differences. Most
tests share one data set and one lattice, so each jitted kernel compiles only a few times.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline as ScipyBSpline
from scipy.interpolate import make_lsq_spline

from conftest import shared_file
from jaxik.bspline import (
    BSpline,
    MultilevelBSpline,
    fit_ba,
    fit_multilevel,
    fit_quasi_interpolant,
)
from jaxik.editing import evaluate_displacement, fit_displacement, fit_displacement_multilevel

T0, T1, CELLS = 0.5, 2.5, 16  # the lattice most tests share
H = (T1 - T0) / CELLS
GRID = np.linspace(T0, T1, 501)


def knots(t0: float, t1: float, cells: int) -> np.ndarray:
    """Knot vector of the uniform cubic B-spline on [t0, t1] with `cells` cells (scipy)."""
    return t0 + (t1 - t0) * np.arange(-3, cells + 4) / cells


def scipy_curve(control_points, t0, t1) -> ScipyBSpline:
    cp = np.asarray(control_points)
    return ScipyBSpline(knots(float(t0), float(t1), cp.shape[0] - 3), cp, 3, extrapolate=True)


COEFFS = np.array([[1.0, -2.0, 0.5, 0.3], [0.2, 1.5, -1.0, 2.0], [-3.0, 0.0, 0.0, -0.7]])


def cubic(t: np.ndarray, order: int = 0) -> np.ndarray:
    """Three cubic polynomials (or a derivative), as channels: the analytic reference."""
    return np.stack([np.polynomial.Polynomial(c).deriv(order)(t) for c in COEFFS], axis=-1)


def smooth(t: np.ndarray) -> np.ndarray:
    """Three smooth channels that no spline reproduces."""
    return np.stack([np.sin(3 * t), np.exp(t) * np.cos(5 * t), 1 / (1 + t**2)], axis=-1)


def add(a: BSpline, b: BSpline) -> BSpline:
    return BSpline(a.control_points + b.control_points, a.t0, a.t1)


def partial_sums(ml: MultilevelBSpline) -> list[BSpline]:
    """Sum of the first l + 1 levels, on lattice l, for every l."""
    out = [ml.levels[0]]
    for level in ml.levels[1:]:
        out.append(add(out[-1].refine(), level))
    return out


@pytest.fixture(scope="module")
def dense() -> np.ndarray:
    """Dense scattered times on [T0, T1]: unsorted, non-uniform, with both ends."""
    rng = np.random.default_rng(7)
    t = np.concatenate([[T0, T1], T0 + (T1 - T0) * rng.beta(0.8, 1.2, 3998)])
    return rng.permutation(t)


@pytest.fixture(scope="module")
def random_spline() -> BSpline:
    return BSpline(np.random.default_rng(3).normal(size=(CELLS + 3, 3)), T0, T1)


@pytest.fixture(scope="module")
def fitted_cubic(dense) -> BSpline:
    weights = np.random.default_rng(1).uniform(0.1, 2.0, dense.shape)
    return fit_quasi_interpolant(dense, cubic(dense), CELLS, weights)


# ---------------------------------------------------------------------------------------------
# Curves


def test_evaluate_matches_scipy_bspline(random_spline):
    ref = scipy_curve(random_spline.control_points, T0, T1)
    for order in range(4):
        got = np.asarray(random_spline.evaluate(GRID, derivative=order))
        np.testing.assert_allclose(got, ref(GRID, nu=order), rtol=1e-11, atol=1e-11 * 10**order)
    # any array of times; outside the domain the end pieces extend
    grid = np.array([[T0 - 0.1, T0], [1.3, T1 + 0.2]])
    assert random_spline(grid).shape == (2, 2, 3)
    np.testing.assert_allclose(np.asarray(random_spline(grid)), ref(grid), rtol=1e-11, atol=1e-11)


def test_derivatives_against_finite_differences(random_spline):
    t = GRID + 0.3 * H  # off the knots, where the third derivative jumps
    step = 1e-5
    for order in (1, 2):
        ahead = random_spline.evaluate(t + step, order - 1)
        behind = random_spline.evaluate(t - step, order - 1)
        fd = np.asarray(ahead - behind) / (2 * step)
        got = np.asarray(random_spline.evaluate(t, order))
        np.testing.assert_allclose(got, fd, rtol=1e-6, atol=1e-5 * 10**order)


def test_derivatives_of_a_fitted_cubic_are_analytic(fitted_cubic):
    for order in range(4):
        np.testing.assert_allclose(
            np.asarray(fitted_cubic.evaluate(GRID, order)), cubic(GRID, order), atol=1e-9
        )


def test_grad_with_respect_to_control_points_and_times(random_spline):
    # times on knots and at both ends are included: gradients stay finite there
    t = jnp.asarray(np.concatenate([np.linspace(T0, T1, 33), [T0 + 5 * H]]))

    def loss(cp, times):
        return jnp.sum(BSpline(cp, T0, T1).evaluate(times) ** 2)

    g_cp, g_t = jax.grad(loss, argnums=(0, 1))(random_spline.control_points, t)
    assert np.all(np.isfinite(g_cp)) and np.all(np.isfinite(g_t))
    # d/dcp sum f^2 = 2 B^T f with B the design matrix (scipy)
    design = ScipyBSpline.design_matrix(np.asarray(t), knots(T0, T1, CELLS), 3).toarray()
    f = design @ np.asarray(random_spline.control_points)
    np.testing.assert_allclose(np.asarray(g_cp), 2 * design.T @ f, rtol=1e-10, atol=1e-10)
    df = scipy_curve(random_spline.control_points, T0, T1)(np.asarray(t), nu=1)
    np.testing.assert_allclose(np.asarray(g_t), 2 * np.sum(f * df, axis=1), rtol=1e-9, atol=1e-9)


def test_vmap_over_curves_and_jit():
    cps = jnp.asarray(np.random.default_rng(0).normal(size=(5, CELLS + 3, 3)))
    batched = jax.vmap(lambda cp: BSpline(cp, T0, T1).evaluate(GRID, 1))(cps)
    assert batched.shape == (5, GRID.size, 3)
    curves = jax.vmap(lambda cp: BSpline(cp, T0, T1))(cps)
    again = jax.jit(jax.vmap(lambda c: c.evaluate(GRID, 1)))(curves)
    for k in range(5):
        ref = scipy_curve(cps[k], T0, T1)(GRID, nu=1)
        np.testing.assert_allclose(np.asarray(batched[k]), ref, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(np.asarray(again[k]), ref, rtol=1e-10, atol=1e-10)


def test_float32_fit_and_evaluate(dense):
    t32 = jnp.asarray(dense, jnp.float32)
    curve = fit_quasi_interpolant(t32, jnp.asarray(smooth(dense), jnp.float32), CELLS)
    assert curve.control_points.dtype == jnp.float32
    out = curve.evaluate(jnp.asarray(GRID, jnp.float32), 1)
    assert out.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(out)))
    in64 = fit_quasi_interpolant(dense, smooth(dense), CELLS)
    np.testing.assert_allclose(
        np.asarray(curve(GRID)), np.asarray(in64(GRID)), atol=3e-5 * np.abs(smooth(GRID)).max()
    )


@settings(max_examples=25, deadline=None)
@given(
    cells=st.sampled_from([1, 2, 3, 7]),
    seed=st.integers(0, 2**32 - 1),
    span=st.floats(0.1, 100.0),
)
def test_refinement_leaves_the_curve_unchanged(cells, seed, span):
    rng = np.random.default_rng(seed)
    curve = BSpline(rng.normal(size=(cells + 3, 2)), -1.0, -1.0 + span)
    fine = curve.refine()
    assert fine.cells == 2 * cells
    t = np.linspace(-1.0, -1.0 + span, 41)
    ref = scipy_curve(curve.control_points, -1.0, -1.0 + span)
    got = scipy_curve(fine.control_points, -1.0, -1.0 + span)  # on the halved knots
    for order in range(3):
        np.testing.assert_allclose(
            got(t, nu=order), ref(t, nu=order), rtol=1e-10, atol=1e-10 / span**order
        )


# ---------------------------------------------------------------------------------------------
# The quasi-interpolant


def test_quasi_interpolant_reproduces_cubic_polynomials(fitted_cubic):
    np.testing.assert_allclose(np.asarray(fitted_cubic(GRID)), cubic(GRID), atol=1e-10)


def test_quasi_interpolant_reproduces_splines_on_its_lattice(dense, random_spline):
    values = scipy_curve(random_spline.control_points, T0, T1)(dense)
    curve = fit_quasi_interpolant(dense, values, CELLS)
    np.testing.assert_allclose(
        np.asarray(curve.control_points), np.asarray(random_spline.control_points), atol=1e-10
    )
    np.testing.assert_allclose(
        np.asarray(curve(GRID)), np.asarray(random_spline(GRID)), rtol=1e-10, atol=1e-10
    )


def test_closed_form_for_data_at_the_knots():
    m = 20
    k = np.arange(m + 1.0)  # the knots of [0, m] with m cells
    f = np.stack([np.sin(0.7 * k) + 0.1 * k**2, np.exp(-0.2 * k)], axis=-1)
    phi = np.asarray(fit_quasi_interpolant(k, f, m, t0=0.0, t1=float(m)).control_points)
    # rows 2 .. m hold phi_1 .. phi_m-1, whose windows hold the knots i - 1, i, i + 1
    np.testing.assert_allclose(phi[2 : m + 1], (-f[:-2] + 8 * f[1:-1] - f[2:]) / 6, atol=1e-12)
    # the end rows take their coefficients from the window of phi_1 (phi_m-1 at the other
    # end), which holds the knots 0, 1, 2: the parabola p through them, whose B-spline
    # coefficient at knot i is p(i) - p''/6
    for knots_, rows in [([0, 1, 2], {0: -1, 1: 0}), ([m - 2, m - 1, m], {m + 1: m, m + 2: m + 1})]:
        for channel in range(2):
            p = np.polynomial.Polynomial.fit(knots_, f[knots_, channel], 2).convert()
            for row, knot in rows.items():
                expected = p(knot) - p.deriv(2)(knot) / 6
                np.testing.assert_allclose(phi[row, channel], expected, atol=1e-12)


def test_a_step_at_the_first_sample_does_not_overshoot():
    """A clip whose first (last) frame jumps, as mocap clips often do at frame 0: the end
    control points come from a window that holds the first cells, so the fit near the jump
    is as good as global least squares (it overshot by 7x its error when the end rows were
    fitted from their own one- or two-cell windows)."""
    for n, m in [(400, 20), (1000, 250)]:
        t = np.linspace(0.0, 1.0, n)
        y = -np.ones(n)
        y[0], y[-1] = 0.0, 1.0
        fit = np.asarray(fit_quasi_interpolant(t, y, m)(t))[:, 0]
        lsq = make_lsq_spline(t, y, knots(0.0, 1.0, m), k=3)(t)
        err, lsq_err = np.abs(fit - y).max(), np.abs(lsq - y).max()
        assert err <= 1.05 * lsq_err, (n, m, err, lsq_err)
        assert np.abs(fit[[0, -1]] - lsq[[0, -1]]).max() < 0.05 * 2, (fit[[0, -1]], lsq[[0, -1]])


def test_convergence_order_about_four():
    # ALGORITHMS.md section 5: sin(2 pi t), 8000 samples, 8/16/32/64 cells
    t = np.random.default_rng(0).uniform(0, 1, 8000)
    ml = fit_multilevel(t, np.sin(2 * np.pi * t), 8, levels=4, t0=0.0, t1=1.0)
    # The quasi-interpolant reproduces every spline on its lattice, so the sum of the first
    # l + 1 levels is the single-level fit on lattice l (checked on `dense` below): one fit
    # gives the four errors.
    grid = np.linspace(0, 1, 20001)
    truth = np.sin(2 * np.pi * grid)
    errors = np.array([np.abs(np.asarray(s(grid))[:, 0] - truth).max() for s in partial_sums(ml)])
    assert errors[0] < 2e-3 and errors[-1] < 5e-7, errors
    assert np.all(errors[:-1] / errors[1:] > 12), errors


def test_per_channel_weights_equal_separate_fits(dense):
    """Each channel fitted with its own weight column equals fitting it alone, concrete
    (columns deduplicated) or traced (one group per channel); an all-zero column gives 0."""
    values = np.concatenate([smooth(dense), cubic(dense)[:, :2]], axis=1)
    w = np.ones_like(values)
    w[dense < 1.2, 1] = 0.0  # a channel constrained on part of the clip only
    w[:, 2] = np.where(dense > 2.0, 0.5, 0.0)
    w[:, 3] = 0.0
    w[:, 4] = w[:, 1]  # shares channel 1's pattern
    # The cut at t = 1.2 leaves a window its samples cover in small part, with a real pivot of
    # about 1e-9 that amplifies each compilation's rounding to ~1e-7 in its coefficients. The
    # grouping is what is tested here, so the fits drop directions below 1e-6: the two paths
    # then agree to ~1e-8 under any fusion.
    rcond = 1e-6
    curve = fit_quasi_interpolant(dense, values, CELLS, w, rcond=rcond)
    alone = np.stack(
        [
            np.asarray(
                fit_quasi_interpolant(
                    dense, values[:, k], CELLS, w[:, k], rcond=rcond
                ).control_points
            )[:, 0]
            for k in range(values.shape[1])
        ],
        axis=1,
    )
    cp = np.asarray(curve.control_points)
    np.testing.assert_allclose(cp, alone, rtol=0, atol=1e-7)
    assert np.all(cp[:, 3] == 0.0)
    assert np.any(cp[:, 1] != cp[:, 0])  # the weights changed the fit
    traced = jax.jit(
        lambda ww: fit_quasi_interpolant(dense, values, CELLS, ww, rcond=rcond).control_points
    )
    np.testing.assert_allclose(np.asarray(traced(w)), alone, rtol=0, atol=1e-7)


def test_padded_fit_with_traced_cells_equals_the_static_fit():
    """The fit editing uses: cell count traced, control points in a longer buffer. Equal to
    `fit_quasi_interpolant` on that many cells, for channels constrained everywhere, from
    t = 16 on, only inside 12..20 (partial domain) and nowhere; exactly zero past the curve."""
    # internal: the traced-cells kernel editing uses, checked against the public fit
    from jaxik._bspline_fits import default_rcond, fit_qi_grouped, weight_groups

    size = 48
    eps = default_rcond(np.float64)
    fit = jax.jit(lambda t, v, w, g, c: fit_qi_grouped(t, v, w, g, 0.0, 40.0, eps, c, size))
    rng = np.random.default_rng(5)
    t = np.concatenate([np.arange(41.0), rng.uniform(0, 40, 400)])  # frames and scattered
    values = np.stack([np.sin(t / 5), np.cos(t / 3), (t / 40) ** 3, np.sin(t)], axis=1)
    w = np.ones_like(values)
    w[t < 16, 1] = 0.0
    w[(t < 12) | (t > 20), 2] = 0.0
    w[:, 3] = 0.0
    columns, group = weight_groups(w, 4)
    # Tolerance: a window that samples cover in small part fits a cubic extrapolated over
    # several cells, and the two paths' different rounding grows there to ~1e-6 relative
    # (1e-9 elsewhere); a wrong cell count or offset gives errors of order 1.
    for m in (1, 3, 40):
        got = np.asarray(fit(t, values, columns, group, np.int32(m)))
        ref = np.asarray(fit_quasi_interpolant(t, values, m, w, t0=0.0, t1=40.0).control_points)
        tol = 1e-5 * max(1.0, np.abs(ref).max())
        np.testing.assert_allclose(got[: m + 3], ref, rtol=0, atol=tol, err_msg=f"m={m}")
        assert np.all(got[m + 3 :] == 0), f"m={m}: rows past the curve"
        assert np.all(got[:, 3] == 0)


def test_vmap_over_fits_equals_a_loop(dense):
    """Fits batched with `jax.vmap` (over values, weights and times) equal unbatched fits."""
    rng = np.random.default_rng(11)
    # the shared data set unsorted and sorted: the loop's fits are the shape `fitted_cubic`
    # compiled
    times = np.stack([dense, np.sort(dense)])
    values = np.stack([smooth(times[0]), cubic(times[1])])
    weights = rng.uniform(0.2, 1.0, times.shape)

    def fit(t, v, w):
        return fit_quasi_interpolant(t, v, CELLS, w, t0=T0, t1=T1).control_points

    batched = np.asarray(jax.vmap(fit)(times, values, weights))
    for k in range(2):
        np.testing.assert_allclose(batched[k], fit(times[k], values[k], weights[k]), atol=1e-9)


def test_agrees_with_scipy_make_lsq_spline(dense, random_spline):
    x = np.sort(dense)
    t = knots(T0, T1, CELLS)
    weights = np.random.default_rng(5).uniform(0.5, 2.0, x.shape)
    # spline data: both are exact (scipy's weights multiply the residuals, ours their squares)
    y = scipy_curve(random_spline.control_points, T0, T1)(x)
    lsq = make_lsq_spline(x, y, t, k=3, w=np.sqrt(weights))
    qi = fit_quasi_interpolant(x, y, CELLS, weights)
    np.testing.assert_allclose(np.asarray(qi.control_points), lsq.c, atol=1e-10)
    # smooth data: both are O(h^4) approximations and agree to that order
    lsq = make_lsq_spline(x, smooth(x), t, k=3)
    qi = fit_quasi_interpolant(x, smooth(x), CELLS)
    lsq_err = np.abs(lsq(GRID) - smooth(GRID)).max()
    diff = np.abs(np.asarray(qi(GRID)) - lsq(GRID)).max()
    assert lsq_err < 1e-2 and diff < 3 * lsq_err


def test_locality(dense):
    z = smooth(dense)
    base = fit_quasi_interpolant(dense, z, CELLS)
    lo, hi = T0 + 7 * H, T0 + 9 * H  # change the samples in cells 7 and 8
    inside = (dense >= lo) & (dense <= hi)
    changed = fit_quasi_interpolant(dense, np.where(inside[:, None], z + 1.0, z), CELLS)
    diff = np.abs(np.asarray(changed(GRID) - base(GRID))).max(axis=1)
    # a sample at s moves the control points i whose window (i - 2, i + 2) holds it, and those
    # move the curve on (i - 2, i + 2): nothing changes 4 cells or more away
    far = (GRID <= lo - 4 * H) | (GRID >= hi + 4 * H)
    assert diff[far].max() < 1e-12
    assert diff[(GRID > lo - 3 * H) & (GRID < lo - 2 * H)].max() > 1e-6  # and it reaches 3
    assert diff[(GRID > hi + 2 * H) & (GRID < hi + 3 * H)].max() > 1e-6
    assert diff[np.abs(GRID - (lo + hi) / 2) < H / 2].min() > 0.5


# Sparse data: 4 samples, 2 channels, 16 cells on [0, 4] (h = 0.25); zero weights drop samples.
SPARSE_CELLS, SPARSE_T1 = 16, 4.0


def sparse_fit(t, z, w=None):
    return fit_quasi_interpolant(t, z, SPARSE_CELLS, w, t0=0.0, t1=SPARSE_T1)


def test_sparse_samples_follow_the_rank_rule():
    grid = np.linspace(0, SPARSE_T1, 801)
    h = SPARSE_T1 / SPARSE_CELLS
    # 3 interior samples 4 cells apart (a 4th with zero weight): every window holding one holds
    # only it and takes the minimum-norm fit, phi_i = z B_i(s) / sum_k B_k(s)^2 (what BA gives)
    t = np.array([1.1, 2.1, 3.1, 2.6])
    z = np.array([[1.0, -2.0], [0.5, 4.0], [-1.0, 3.0], [50.0, 50.0]])
    curve = sparse_fit(t, z, [1.0, 1.0, 1.0, 0.0])
    b = ScipyBSpline.design_matrix(t[:3], knots(0.0, SPARSE_T1, SPARSE_CELLS), 3).toarray()
    expected = (b / np.sum(b**2, axis=1, keepdims=True)).T @ z[:3]
    np.testing.assert_allclose(np.asarray(curve.control_points), expected, atol=1e-12)
    np.testing.assert_allclose(np.asarray(curve(t[:3])), z[:3], atol=1e-12)  # interpolated
    far = np.min(np.abs(grid[:, None] - t[None, :3]), axis=1) >= 4 * h
    assert np.all(np.asarray(curve(grid))[far] == 0)
    # samples only at one end: a line is reproduced there, zero 4 cells past the last sample
    t = np.linspace(0.0, 0.3, 4)
    line = np.stack([2.0 - 3.0 * t, t], axis=-1)
    curve = sparse_fit(t, line)
    near = np.linspace(0, 0.25, 6)  # up to 4 cells: windows beyond hold a single sample
    np.testing.assert_allclose(
        np.asarray(curve(near)), np.stack([2 - 3 * near, near], -1), atol=1e-12
    )
    assert np.all(np.asarray(curve(grid[grid >= 1.3])) == 0)
    # one sample on a knot: interpolated, and the same with or without zero-weight samples
    one = sparse_fit([1.0, 2.0, 2.5, 3.0], [[5.0, 1.0]] * 4, [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(one(1.0)), [5.0, 1.0], atol=1e-12)
    moved = sparse_fit(
        [1.0, 0.1, 3.9, 2.2], [[5.0, 1.0], [7.0, 7.0], [8, 8], [9, 9]], [1.0, 0.0, 0.0, 0.0]
    )
    np.testing.assert_array_equal(np.asarray(one.control_points), moved.control_points)


def test_sparse_gradients_are_finite():
    # with respect to the values the fit is linear: its gradient is the transposed fit
    t = np.array([0.3, 0.35, 0.5, 3.2])  # one on a knot, three sharing windows

    def loss(values):
        return jnp.sum(sparse_fit(t, values, np.ones(4))(GRID * 2) ** 2)

    value_and_grad = jax.jit(jax.value_and_grad(loss))  # the differences' values too
    values = np.random.default_rng(6).normal(size=(4, 2))
    g = np.asarray(value_and_grad(jnp.asarray(values))[1])
    assert np.all(np.isfinite(g))
    ahead, behind = values.copy(), values.copy()
    ahead[2, 1] += 1e-6
    behind[2, 1] -= 1e-6
    fd = (value_and_grad(jnp.asarray(ahead))[0] - value_and_grad(jnp.asarray(behind))[0]) / 2e-6
    assert g[2, 1] == pytest.approx(float(fd), rel=1e-6)


# ---------------------------------------------------------------------------------------------
# BA


def test_single_ba_level_does_not_reproduce_constants(dense):
    curve = fit_ba(dense, np.full((dense.size, 3), 2.0), CELLS)
    err = np.abs(np.asarray(curve(GRID)) - 2.0).max()
    assert err > 0.05  # documented: one BA level smooths, it is not a projection


def test_ba_against_its_formula(dense):
    z = smooth(dense)
    w = np.random.default_rng(2).uniform(0.2, 1.0, dense.size)
    got = np.asarray(fit_ba(dense, z, CELLS, w).control_points)
    b = ScipyBSpline.design_matrix(dense, knots(T0, T1, CELLS), 3).toarray()
    proposal = b[:, :, None] * z[:, None, :] / np.sum(b**2, axis=1)[:, None, None]
    num = np.einsum("n,nj,njc->jc", w, b**2, proposal)
    den = np.einsum("n,nj->j", w, b**2)
    np.testing.assert_allclose(got, num / den[:, None], rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# Multilevel (on `dense`: 2, 4, 8, 16 cells)


@pytest.fixture(scope="module")
def multilevel(dense) -> MultilevelBSpline:
    return fit_multilevel(dense, smooth(dense), 2, levels=4)


def test_multilevel_sum_equals_collapse_and_scipy(multilevel):
    ml = multilevel
    assert ml.num_levels == 4 and [lv.cells for lv in ml.levels] == [2, 4, 8, 16]
    by_scipy = sum(scipy_curve(lv.control_points, T0, T1)(GRID) for lv in ml.levels)
    np.testing.assert_allclose(np.asarray(ml(GRID)), by_scipy, atol=1e-12)
    collapsed = ml.collapse()
    assert collapsed.cells == 16
    for order in range(3):
        np.testing.assert_allclose(
            np.asarray(collapsed.evaluate(GRID, order)),
            np.asarray(ml.evaluate(GRID, order)),
            atol=1e-11 * 10**order,
        )


def test_multilevel_residuals_and_finest_fit(dense, multilevel):
    z = smooth(dense)
    sums = partial_sums(multilevel)
    expected = [np.abs(np.asarray(s(dense)) - z).max() for s in sums]
    np.testing.assert_allclose(np.asarray(multilevel.residuals), expected, rtol=1e-9)
    assert np.all(np.diff(expected) < 0)
    # every partial sum is the single-level quasi-interpolant on its lattice; on the finest:
    single = fit_quasi_interpolant(dense, z, CELLS)
    np.testing.assert_allclose(
        np.asarray(multilevel.collapse().control_points),
        np.asarray(single.control_points),
        atol=1e-11,
    )


def test_multilevel_under_jit_with_tolerance(dense, multilevel):
    z = smooth(dense)
    tol = float(multilevel.residuals[1]) * 1.01
    # under jit the shapes stay fixed: the levels after the first within tol are zero and the
    # residuals stay put
    jitted = jax.jit(lambda t, z: fit_multilevel(t, z, 2, levels=4, tol=tol))(dense, z)
    assert jitted.num_levels == 4
    assert all(np.all(np.asarray(lv.control_points) == 0) for lv in jitted.levels[2:])
    np.testing.assert_allclose(jitted.levels[1].control_points, multilevel.levels[1].control_points)
    np.testing.assert_allclose(
        np.asarray(jitted.residuals), np.asarray(multilevel.residuals)[[0, 1, 1, 1]], rtol=1e-12
    )


def test_multilevel_ba_matches_its_definition_and_stops_at_tolerance(dense):
    z = smooth(dense)
    ml = fit_multilevel(dense, z, 2, levels=4, method="ba", tol=0.0)
    assert ml.num_levels == 4
    residual = z
    for level in ml.levels:
        one = fit_ba(dense, residual, level.cells)
        np.testing.assert_allclose(level.control_points, one.control_points, atol=1e-12)
        residual = residual - np.asarray(level(dense))
    res = np.asarray(ml.residuals)
    assert np.all(np.diff(res) < 0)
    assert res[-1] == pytest.approx(np.abs(residual).max(), rel=1e-9)
    # the levels after the first within tol are zero, traced or not; trimmed() drops them
    stopped = fit_multilevel(dense, z, 2, levels=4, method="ba", tol=float(res[1]) * 1.01)
    assert stopped.num_levels == 4
    assert all(np.all(np.asarray(lv.control_points) == 0) for lv in stopped.levels[2:])
    np.testing.assert_allclose(np.asarray(stopped.residuals), res[[0, 1, 1, 1]])
    early = stopped.trimmed()
    assert early.num_levels == 2
    np.testing.assert_allclose(np.asarray(early.residuals), res[:2])
    np.testing.assert_allclose(
        np.asarray(early(GRID)), np.asarray(MultilevelBSpline(ml.levels[:2], res[:2])(GRID))
    )


def test_multilevel_residuals_can_be_skipped(dense):
    shapes = jax.eval_shape(
        lambda t, z: fit_multilevel(t, z, 2, levels=4, residuals=False), dense, smooth(dense)
    )
    assert shapes.residuals is None and shapes.num_levels == 4
    with_tol = jax.eval_shape(
        lambda t, z: fit_multilevel(t, z, 2, levels=4, tol=0.1, residuals=False),
        dense,
        smooth(dense),
    )
    assert with_tol.residuals.shape == (4,)  # the tolerance needs them


def test_multilevel_levels_from_tolerance():
    # without `levels`, at most as many levels as it takes for a cell per sample (8 samples:
    # 1, 2, 4, 8 cells); traced, so nothing is trimmed and nothing is compiled
    t = np.linspace(0, 1, 8)
    shapes = jax.eval_shape(lambda t: fit_multilevel(t, jnp.sin(3 * t), 1, tol=1e-3), t)
    assert [lv.control_points.shape for lv in shapes.levels] == [(4, 1), (5, 1), (7, 1), (11, 1)]


# ---------------------------------------------------------------------------------------------
# Motion helpers


def test_displacement_helpers_round_trip():
    frames = np.arange(0.0, 60.0)
    bones = 5
    root = np.stack([np.sin(frames / 9), np.cos(frames / 7), frames / 60], axis=-1)
    periods = 4 + 6 * np.random.default_rng(4).uniform(size=(1, bones, 3))
    rot = 0.1 * np.sin(frames[:, None, None] / periods)
    curve = fit_displacement(frames, root, rot, 12, t0=0.0, t1=59.0)
    assert curve.channels == 3 + 3 * bones
    flat = fit_quasi_interpolant(frames, np.concatenate([root, rot.reshape(60, -1)], 1), 12)
    np.testing.assert_allclose(curve.control_points, flat.control_points, atol=1e-14)
    query = np.array([[0.0, 10.5], [33.0, 59.0]])
    r, q = evaluate_displacement(curve, query)
    assert r.shape == (2, 2, 3) and q.shape == (2, 2, bones, 3)
    values = np.asarray(flat(query))
    np.testing.assert_allclose(np.asarray(r), values[..., :3])
    np.testing.assert_allclose(np.asarray(q), values[..., 3:].reshape(2, 2, bones, 3))
    with pytest.raises(ValueError, match="rotation displacements"):
        fit_displacement(frames, root, rot[..., :2], 12)
    with pytest.raises(ValueError, match="same number of samples"):
        fit_displacement(frames, root[:-1], rot[:-1], 12)


def test_displacement_multilevel_without_bones(dense, multilevel):
    # a root-only pose: the same channels as the shared multilevel fit
    no_bones = np.zeros((dense.size, 0, 3))
    ml = fit_displacement_multilevel(dense, smooth(dense), no_bones, 2, levels=4)
    expected = multilevel.collapse().control_points
    np.testing.assert_array_equal(ml.collapse().control_points, expected)
    root, rot = evaluate_displacement(ml, GRID)
    assert root.shape == (GRID.size, 3) and rot.shape == (GRID.size, 0, 3)
    np.testing.assert_allclose(np.asarray(root), np.asarray(multilevel(GRID)))


# ---------------------------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"values": np.array([0.0, np.nan, 1.0, 2.0])}, "values contains 1 non-finite"),
        ({"times": np.array([0.0, 1.0, np.inf, 3.0])}, "times contains 1 non-finite"),
        ({"times": np.array([0.0, 1.0, 2.0, 3.5]), "t1": 3.0}, "outside [t0, t1]"),
        ({"times": np.array([-0.5, 1.0, 2.0, 3.0]), "t0": 0.0}, "first times[0] = -0.5"),
        ({"values": np.zeros(3)}, "values has 3 samples but times has 4"),
        ({"values": np.zeros((4, 2, 2))}, "values must have shape (samples, channels)"),
        ({"times": np.zeros((4, 1))}, "times must be one-dimensional"),
        ({"weights": np.array([1.0, -1.0, 1.0, 1.0])}, "weights must be non-negative"),
        ({"weights": np.ones(3)}, "weights must have shape (samples,)"),
        ({"t0": 3.0, "t1": 0.0}, "t0 must be smaller than t1"),
        ({"times": np.ones(4)}, "all sample times are equal"),
        ({"cells": 0}, "cells must be a positive int"),
        ({"cells": 2.5}, "cells must be a positive int"),
    ],
)
def test_bad_input_raises_value_error(kwargs, message):
    args = {"times": np.array([0.0, 1.0, 2.0, 3.0]), "values": np.zeros(4), "cells": 4}
    args.update(kwargs)
    for fit in (fit_quasi_interpolant, fit_ba):
        with pytest.raises(ValueError, match=re.escape(message)):
            fit(**args)


def test_bad_per_channel_weights_raise():
    times, values = np.array([0.0, 1.0, 2.0, 3.0]), np.zeros((4, 2))
    with pytest.raises(ValueError, match=re.escape("(samples, channels) = (4, 2), got (4, 3)")):
        fit_quasi_interpolant(times, values, 4, np.ones((4, 3)))
    w = np.ones((4, 2))
    w[2, 1] = -1
    with pytest.raises(ValueError, match=re.escape("weights[2, 1] = -1.0")):
        fit_quasi_interpolant(times, values, 4, w)
    with pytest.raises(ValueError, match=re.escape("weights must have shape (samples,)")):
        fit_ba(times, values, 4, np.ones((4, 2)))


def test_bad_multilevel_and_curve_arguments_raise():
    t, z = np.linspace(0, 1, 10), np.zeros(10)
    with pytest.raises(ValueError, match="give levels, tol or both"):
        fit_multilevel(t, z, 4)
    with pytest.raises(ValueError, match="method must be one of"):
        fit_multilevel(t, z, 4, levels=2, method="lsq")
    with pytest.raises(ValueError, match="tol must be a non-negative number"):
        fit_multilevel(t, z, 4, tol=-1.0)
    with pytest.raises(ValueError, match="levels must be a positive int"):
        fit_multilevel(t, z, 4, levels=0)
    with pytest.raises(ValueError, match="base_cells must be a positive int"):
        fit_multilevel(t, z, -2, levels=2)
    with pytest.raises(ValueError, match=re.escape("values contains 10 non-finite")):
        fit_multilevel(t, np.full(10, np.nan), 4, levels=2)
    with pytest.raises(ValueError, match=re.escape("control_points must have shape")):
        BSpline(np.zeros((3, 2)), 0.0, 1.0)
    with pytest.raises(ValueError, match="t0 must be smaller than t1"):
        BSpline(np.zeros((5, 2)), 1.0, 1.0)
    with pytest.raises(ValueError, match="derivative must be 0, 1, 2 or 3"):
        BSpline(np.zeros((5, 2)), 0.0, 1.0).evaluate(0.5, derivative=4)
    with pytest.raises(ValueError, match="twice the cells"):
        levels = (BSpline(np.zeros((5, 1)), 0, 1), BSpline(np.zeros((6, 1)), 0, 1))
        MultilevelBSpline(levels, [0.0, 0.0])


# ---------------------------------------------------------------------------------------------
# Real data


def _bvh_channels(path) -> tuple[np.ndarray, np.ndarray]:
    """Frame times and raw channel values of a BVH file's MOTION block (numpy only)."""
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip().startswith("Frame Time"))
    dt = float(lines[start].split(":")[1])
    rows = [[float(v) for v in line.split()] for line in lines[start + 1 :] if line.strip()]
    return np.arange(len(rows)) * dt, np.array(rows)


@pytest.mark.slow
def test_real_joint_angle_curves():
    t, data = _bvh_channels(shared_file("bvh", "cmu_01_01.bvh"))
    angles = data[:, 9:21]  # the left leg's joint angles, degrees (Fig. 11 of the paper)
    cells = 368  # about 7.5 frames per cell
    qi = fit_quasi_interpolant(t, angles, cells)
    lsq = make_lsq_spline(t, angles, knots(t[0], t[-1], cells), k=3)
    qi_err = np.abs(np.asarray(qi(t)) - angles)
    lsq_err = np.abs(lsq(t) - angles)
    # a local projection: close to global least squares on the same knots
    assert lsq_err.max() <= qi_err.max() < 3 * lsq_err.max()
    assert np.sqrt(np.mean(qi_err**2)) < 1.5 * np.sqrt(np.mean(lsq_err**2))


def test_gathered_moments_equal_the_scatter_and_differentiate():
    """Sorted dense samples (a clip's frames) take the gather path for the data moments; it
    equals the plain scatter, and derivatives (which use the scatter) match finite
    differences."""
    t = np.linspace(0.0, 2.0, 800)  # sorted and dense: the gather path
    z = np.stack([np.sin(3 * t), np.cos(t)], axis=-1)
    perm = np.random.default_rng(12).permutation(len(t))  # out of order: the scatter path
    gathered = fit_quasi_interpolant(t, z, 25, t0=0.0, t1=2.0).control_points
    scattered = fit_quasi_interpolant(t[perm], z[perm], 25, t0=0.0, t1=2.0).control_points
    np.testing.assert_allclose(np.asarray(gathered), np.asarray(scattered), rtol=0, atol=1e-12)
    assert not np.array_equal(np.asarray(gathered), np.asarray(scattered))  # two summations

    def loss(values, times):
        return jnp.sum(fit_quasi_interpolant(times, values, 25, t0=0.0, t1=2.0)(GRID / 2) ** 3)

    # one compiled function for the gradient and the differences' values (eager, the
    # gradient's every op compiles on its own)
    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    g_values, g_times = value_and_grad(jnp.asarray(z), jnp.asarray(t))[1]

    def value(values, times):
        return value_and_grad(values, times)[0]

    for k, (i, j) in enumerate([(100, 0), (401, 1)]):
        dz = np.zeros_like(z)
        dz[i, j] = 1e-6
        fd = (value(z + dz, t) - value(z - dz, t)) / 2e-6
        assert float(g_values[i, j]) == pytest.approx(float(fd), rel=1e-5, abs=1e-9), k
        dt = np.zeros_like(t)
        dt[i] = 1e-7
        fd = (value(z, t + dt) - value(z, t - dt)) / 2e-7
        assert float(g_times[i]) == pytest.approx(float(fd), rel=1e-4, abs=1e-7), k
