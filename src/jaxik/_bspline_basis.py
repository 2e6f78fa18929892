"""Cubic B-spline basis, cell location, evaluation and exact 2x refinement: the lattice
arithmetic shared by `jaxik.bspline`'s curves and its fitting kernels."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._concrete import traced

# ---------------------------------------------------------------------------------------------
# Basis, location, refinement


def bspline_basis(u: Array, derivative: int = 0) -> Array:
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


def locate(times: Array, t0: Array, t1: Array, cells, clamp: bool) -> tuple[Array, Array]:
    """Cell index and local coordinate `u` in [0, 1] (outside the domain unless `clamp`).

    `cells` is an int or a traced integer scalar."""
    span = t1 - t0
    span = jnp.where(span > 0, span, 1)
    s = (times - t0) * (cells / span)
    if clamp:
        s = jnp.clip(s, 0, cells)
    c = jnp.clip(jnp.floor(s), 0, cells - 1)
    return c.astype(jnp.int32), s - c


def evaluate_at(control_points: Array, c: Array, u: Array, derivative: int = 0) -> Array:
    """Sum of the 4 control rows `c .. c + 3` weighted by the basis at `u`."""
    b = bspline_basis(u.astype(control_points.dtype), derivative)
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


def refine_points(control_points: Array, xp=jnp) -> Array:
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


SUBDIVISION = _subdivision_blocks()


@functools.partial(jax.jit, static_argnames=("derivative",))
def evaluate_curve(control_points, t0, t1, times, derivative: int):
    times = jnp.asarray(times)
    dtype = jnp.result_type(control_points, times)
    cells = control_points.shape[0] - 3
    c, u = locate(times.astype(dtype), t0, t1, cells, clamp=False)
    out = evaluate_at(control_points.astype(dtype), c, u, derivative)
    if derivative:
        out = out * (cells / (t1 - t0)) ** derivative
    return out


@functools.partial(jax.jit, static_argnames=("derivative",))
def evaluate_levels(control_points, t0, t1, times, derivative: int):
    return sum(evaluate_curve(cp, t0, t1, times, derivative) for cp in control_points)


refine_jit = jax.jit(refine_points)


def check_derivative(derivative) -> None:
    if derivative not in (0, 1, 2, 3) or isinstance(derivative, bool):
        raise ValueError(f"derivative must be 0, 1, 2 or 3, got {derivative!r}")


@jax.jit
def collapse_levels(control_points):
    out = control_points[0]
    for cp in control_points[1:]:
        out = refine_points(out) + cp
    return out


def is_concrete(*xs) -> bool:
    return not traced(*xs)
