"""Unit quaternions, w-first (wxyz), as pure functions broadcasting over leading axes.

Conventions:
- `q = (w, x, y, z)`; `multiply(a, b)` is the Hamilton product, so `rotate(multiply(a, b), v)
  == rotate(a, rotate(b, v))`.
- `exp(v)` follows Lee & Shin (1999): a rotation by `2 |v|` about `v`; `log` is its inverse.
  Rotation vectors (`from_rotvec`, `to_rotvec`) use the full angle.
- Euler angles: `order` names three axes, e.g. `"zyx"`; intrinsic means each rotation is about
  the already-rotated axes, so intrinsic `"zyx"` is `R_z(a) R_y(b) R_x(c)` (the BVH convention);
  extrinsic `"zyx"` is `R_x(c) R_y(b) R_z(a)`.

Every function has finite gradients at the identity and at a half turn: square roots and
divisions switch to Taylor branches below a dtype-dependent threshold.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "identity",
    "multiply",
    "multiply_fused",
    "rotate_fused",
    "planar_multiply",
    "planar_rotate",
    "conjugate",
    "inverse",
    "normalize",
    "canonical",
    "rotate",
    "to_matrix",
    "from_matrix",
    "from_axis_angle",
    "from_euler",
    "to_euler",
    "exp",
    "log",
    "from_rotvec",
    "to_rotvec",
    "relative",
    "difference",
    "slerp",
    "angle_between",
    "safe_norm",
    "to_xyzw",
    "from_xyzw",
    "EULER_ORDERS",
]

EULER_ORDERS = ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")
_AXIS = {"x": 0, "y": 1, "z": 2}


def _eps(x: Array) -> float:
    """Threshold on squared norms below which Taylor branches are used."""
    return 1e-12 if x.dtype == jnp.float64 else 1e-6


def _float(x: ArrayLike) -> Array:
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def identity(shape: tuple[int, ...] = (), dtype=None) -> Float[Array, "*shape 4"]:
    """Identity quaternions of the given batch shape."""
    q = jnp.zeros((*shape, 4), dtype=dtype or jnp.result_type(float))
    return q.at[..., 0].set(1.0)


def _bilinear(a: Array, b: Array, table: np.ndarray) -> Array:
    """`sum_ij a_i b_j table[i j, k]` over the last axes (broadcasting the others): one outer
    product and one small matrix product. Spelt out per component, a quaternion product is
    some forty operations, and twice that under `jax.jvp`; the whole-body solver's program held
    thousands of them, and XLA's compile time follows the operation count (benchmarks/
    RESULTS.md, "Compact quaternion ops"). Full precision on every backend (a GPU would round
    a float32 matrix product to TF32 by default)."""
    outer = a[..., :, None] * b[..., None, :]
    flat = outer.reshape(outer.shape[:-2] + (a.shape[-1] * b.shape[-1],))
    return jnp.matmul(flat, table.astype(flat.dtype), precision=lax.Precision.HIGHEST)


def _product_table() -> np.ndarray:
    """The Hamilton product's coefficients: `(a b)_k = sum_ij a_i b_j T[4 i + j, k]`."""
    t = np.zeros((4, 4, 4))
    # per component k, its terms (i, j, sign): w = aw bw - ax bx - ay by - az bz and so on
    rows = {
        0: [(0, 0, 1), (1, 1, -1), (2, 2, -1), (3, 3, -1)],
        1: [(0, 1, 1), (1, 0, 1), (2, 3, 1), (3, 2, -1)],
        2: [(0, 2, 1), (1, 3, -1), (2, 0, 1), (3, 1, 1)],
        3: [(0, 3, 1), (1, 2, 1), (2, 1, -1), (3, 0, 1)],
    }
    for k, terms in rows.items():
        for i, j, sign in terms:
            t[i, j, k] = sign
    return t.reshape(16, 4)


def _matrix_table() -> np.ndarray:
    """`R - I` of a unit quaternion as `sum_ij q_i q_j D[4 i + j, 3 r + c]` (the matrix of
    `to_matrix`, entry by entry)."""
    d = np.zeros((4, 4, 3, 3))
    w, x, y, z = range(4)
    entries = {
        (0, 0): [(y, y, -2), (z, z, -2)],
        (0, 1): [(x, y, 2), (w, z, -2)],
        (0, 2): [(x, z, 2), (w, y, 2)],
        (1, 0): [(x, y, 2), (w, z, 2)],
        (1, 1): [(x, x, -2), (z, z, -2)],
        (1, 2): [(y, z, 2), (w, x, -2)],
        (2, 0): [(x, z, 2), (w, y, -2)],
        (2, 1): [(y, z, 2), (w, x, 2)],
        (2, 2): [(x, x, -2), (y, y, -2)],
    }
    for (r, c), terms in entries.items():
        for i, j, coef in terms:
            d[i, j, r, c] = coef
    return d.reshape(16, 9)


_PRODUCT = _product_table()
_MATRIX = _matrix_table()


def multiply(
    a: Float[ArrayLike, "*batch 4"], b: Float[ArrayLike, "*batch 4"]
) -> Float[Array, "*batch 4"]:
    """Hamilton product `a b` (apply `b` first, then `a`)."""
    a, b = _float(a), _float(b)
    return _bilinear(a, b, _PRODUCT)


def planar_multiply(a, b):
    """Hamilton product of quaternions given as component planes `(w, x, y, z)`."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def planar_rotate(q, v):
    """Rotate vectors given as planes `(x, y, z)` by quaternion planes `(w, x, y, z)`."""
    w, x, y, z = q
    vx, vy, vz = v
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def multiply_fused(
    a: Float[ArrayLike, "*batch 4"], b: Float[ArrayLike, "*batch 4"]
) -> Float[Array, "*batch 4"]:
    """`multiply` spelt out component by component (`planar_multiply`): XLA fuses it with the
    operations around it, where `multiply`'s matrix product is a call of its own. For a hot
    loop's body (FK's levels, a solver's parameters): more operations to compile, less time to
    run (benchmarks/RESULTS.md, "Compact quaternion ops"). The same values, to rounding."""
    a, b = _float(a), _float(b)
    return jnp.stack(planar_multiply(jnp.unstack(a, axis=-1), jnp.unstack(b, axis=-1)), -1)


def rotate_fused(
    q: Float[ArrayLike, "*batch 4"], v: Float[ArrayLike, "*batch 3"]
) -> Float[Array, "*batch 3"]:
    """`rotate` spelt out component by component (`planar_rotate`; see `multiply_fused`)."""
    q, v = _float(q), _float(v)
    return jnp.stack(planar_rotate(jnp.unstack(q, axis=-1), jnp.unstack(v, axis=-1)), -1)


def conjugate(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Conjugate `(w, -x, -y, -z)`; the inverse of a unit quaternion."""
    q = _float(q)
    return q * jnp.asarray([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def inverse(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Inverse of any non-zero quaternion (conjugate over squared norm)."""
    q = _float(q)
    return conjugate(q) / jnp.sum(q * q, axis=-1, keepdims=True)


def normalize(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Scale to unit norm; a zero quaternion becomes the identity (with finite gradients)."""
    q = _float(q)
    n2 = jnp.sum(q * q, axis=-1, keepdims=True)
    zero = n2 < _eps(q) ** 2
    safe = jnp.where(zero, 1.0, n2)
    return jnp.where(zero, identity(q.shape[:-1], q.dtype), q / jnp.sqrt(safe))


def canonical(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """The sign representative with `w >= 0` (q and -q are the same rotation)."""
    q = _float(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def _minus_identity(q: Array) -> Array:
    """`to_matrix(q) - I`, `(*batch, 3, 3)`."""
    m = _bilinear(q, q, _MATRIX)
    return m.reshape(m.shape[:-1] + (3, 3))


def rotate(
    q: Float[ArrayLike, "*batch 4"], v: Float[ArrayLike, "*batch 3"]
) -> Float[Array, "*batch 3"]:
    """Rotate vectors `v` by unit quaternions `q`: `v + (R(q) - I) v`, as compact as
    `multiply` (the same polynomial as `v + 2 w (u x v) + 2 u x (u x v)`). The matrix
    applies by a matrix product: summing its rows made the solvers run slower (benchmarks/
    RESULTS.md, "Compact quaternion ops")."""
    q, v = _float(q), _float(v)
    m = _minus_identity(q)
    return v + jnp.matmul(m, v[..., None], precision=lax.Precision.HIGHEST)[..., 0]


def to_matrix(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrices of unit quaternions."""
    q = _float(q)
    return _minus_identity(q) + jnp.eye(3, dtype=q.dtype)


def from_matrix(m: Float[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 4"]:
    """Unit quaternions (w >= 0) of rotation matrices, robust for every rotation.

    Shepperd's method: of the four candidate formulas the one with the largest pivot is used,
    so no branch divides by a small number.
    """
    m = _float(m)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, m21 - m12, m02 - m20, m10 - m01], axis=-1),
            jnp.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], axis=-1),
            jnp.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], axis=-1),
            jnp.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], axis=-1),
        ],
        axis=-2,
    )
    pivots = jnp.stack([tr, m00, m11, m22], axis=-1)
    best = jnp.argmax(pivots, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return canonical(normalize(q))


def from_axis_angle(
    axis: Float[ArrayLike, "*batch 3"], angle: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch 4"]:
    """Rotation by `angle` radians about `axis` (normalised here)."""
    axis, angle = _float(axis), _float(angle)
    n2 = jnp.sum(axis * axis, axis=-1, keepdims=True)
    axis = axis / jnp.sqrt(jnp.where(n2 < _eps(axis), 1.0, n2))
    half = 0.5 * angle[..., None]
    return jnp.concatenate([jnp.cos(half), jnp.sin(half) * axis], axis=-1)


def _check_order(order: str) -> str:
    o = order.lower()
    if o not in EULER_ORDERS:
        raise ValueError(f"Euler order {order!r} is not one of {', '.join(EULER_ORDERS)}")
    return o


def _axis_quat(axis: int, angle: Array) -> Array:
    half = 0.5 * angle
    zeros = jnp.zeros_like(half)
    comps = [jnp.cos(half), zeros, zeros, zeros]
    comps[axis + 1] = jnp.sin(half)
    return jnp.stack(comps, axis=-1)


def from_euler(
    angles: Float[ArrayLike, "*batch 3"],
    order: str = "xyz",
    *,
    intrinsic: bool = True,
    degrees: bool = False,
) -> Float[Array, "*batch 4"]:
    """Quaternions from Euler angles; `angles[..., k]` is the angle about axis `order[k]`.

    **Arguments:** `angles` in radians (or degrees with `degrees=True`); `order` one of
    `EULER_ORDERS` (case-insensitive); `intrinsic` selects rotating (True) or fixed axes.
    **Returns:** unit quaternions `(*batch, 4)`.
    """
    o = _check_order(order)
    angles = _float(angles)
    if angles.shape[-1:] != (3,):
        raise ValueError(f"Euler angles need a last axis of 3, got shape {angles.shape}")
    if degrees:
        angles = jnp.deg2rad(angles)
    qs = [_axis_quat(_AXIS[c], angles[..., k]) for k, c in enumerate(o)]
    if intrinsic:
        return multiply(multiply(qs[0], qs[1]), qs[2])
    return multiply(multiply(qs[2], qs[1]), qs[0])


def to_euler(
    q: Float[ArrayLike, "*batch 4"],
    order: str = "xyz",
    *,
    intrinsic: bool = True,
    degrees: bool = False,
) -> Float[Array, "*batch 3"]:
    """Euler angles of unit quaternions, inverse of `from_euler` with the same arguments.

    The middle angle lies in [-pi/2, pi/2], the others in (-pi, pi]. At gimbal lock (middle
    angle +-pi/2) the last angle is set to zero and the first one carries the rotation.
    """
    o = _check_order(order)
    if not intrinsic:
        # extrinsic (a, b, c) about (i, j, k) == intrinsic (c, b, a) about (k, j, i)
        return to_euler(q, o[::-1], intrinsic=True, degrees=degrees)[..., ::-1]
    m = to_matrix(normalize(q))
    i, j, k = (_AXIS[c] for c in o)
    s = 1.0 if (j - i) % 3 == 1 else -1.0  # +1 for even permutations of (x, y, z)
    sb = s * m[..., i, k]
    cb = jnp.sqrt(jnp.maximum(m[..., i, i] ** 2 + m[..., i, j] ** 2, 0.0))
    b = jnp.arctan2(sb, cb)
    locked = cb < (1e-7 if m.dtype == jnp.float64 else 1e-4)
    a_free = jnp.arctan2(-s * m[..., j, k], m[..., k, k])
    c_free = jnp.arctan2(-s * m[..., i, j], m[..., i, i])
    a_lock = jnp.arctan2(s * m[..., k, j], m[..., j, j])
    a = jnp.where(locked, a_lock, a_free)
    c = jnp.where(locked, 0.0, c_free)
    out = jnp.stack([a, b, c], axis=-1)
    return jnp.rad2deg(out) if degrees else out


def exp(v: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 4"]:
    """Quaternion exponential `(cos|v|, sin|v| v/|v|)`: a rotation by `2|v|` about `v`."""
    v = _float(v)
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    small = n2 < _eps(v)
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    sinc = jnp.where(small, 1.0 - n2 / 6.0 + n2 * n2 / 120.0, jnp.sin(n) / n)
    cos = jnp.where(small, 1.0 - n2 / 2.0 + n2 * n2 / 24.0, jnp.cos(n))
    return jnp.concatenate([cos, sinc * v], axis=-1)


def log(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 3"]:
    """Quaternion logarithm, inverse of `exp`: `|log q| = atan2(|u|, w)` in [0, pi]."""
    q = _float(q)
    w, u = q[..., :1], q[..., 1:]
    s2 = jnp.sum(u * u, axis=-1, keepdims=True)
    small = (s2 < _eps(q)) & (w > 0)
    s = jnp.sqrt(jnp.where(small, 1.0, jnp.maximum(s2, jnp.finfo(q.dtype).tiny)))
    w_safe = jnp.where(small, w, 1.0)
    taylor = (1.0 - s2 / (3.0 * w_safe * w_safe)) / w_safe
    return jnp.where(small, taylor, jnp.arctan2(s, w) / s) * u


def from_rotvec(r: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 4"]:
    """Quaternions of rotation vectors (axis times full angle in radians)."""
    return exp(0.5 * _float(r))


def to_rotvec(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 3"]:
    """Rotation vectors (angle in [0, pi]) of unit quaternions."""
    return 2.0 * log(canonical(q))


def relative(
    a: Float[ArrayLike, "*batch 4"], b: Float[ArrayLike, "*batch 4"]
) -> Float[Array, "*batch 4"]:
    """Shortest-arc `a^-1 b` (sign chosen with w >= 0), so `b == a relative(a, b)` as rotations."""
    return canonical(multiply(conjugate(a), b))


def difference(
    a: Float[ArrayLike, "*batch 4"], b: Float[ArrayLike, "*batch 4"]
) -> Float[Array, "*batch 3"]:
    """Lee & Shin displacement `v = ln(a^-1 b)` on the shortest arc: `a exp(v) == b`."""
    return log(relative(a, b))


def slerp(
    a: Float[ArrayLike, "*batch 4"], b: Float[ArrayLike, "*batch 4"], t: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch 4"]:
    """Spherical linear interpolation on the shortest arc; `t=0` gives `a`, `t=1` gives `b`."""
    a = _float(a)
    t = jnp.asarray(t, dtype=a.dtype)[..., None]
    return multiply(a, exp(t * difference(a, b)))


def angle_between(
    a: Float[ArrayLike, "*batch 4"], b: Float[ArrayLike, "*batch 4"]
) -> Float[Array, "*batch"]:
    """Rotation angle (radians, in [0, pi]) of `a^-1 b`."""
    return 2.0 * safe_norm(difference(a, b))


def safe_norm(v: Float[ArrayLike, "*batch n"]) -> Float[Array, "*batch"]:
    """Euclidean norm over the last axis whose gradient at zero is zero, not NaN."""
    v = _float(v)
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < _eps(v) ** 2
    return jnp.where(small, 0.0, jnp.sqrt(jnp.where(small, 1.0, n2)))


def to_xyzw(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Reorder wxyz to xyzw (scipy, glTF)."""
    q = _float(q)
    return jnp.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def from_xyzw(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Reorder xyzw (scipy, glTF) to wxyz."""
    q = _float(q)
    return jnp.concatenate([q[..., 3:], q[..., :3]], axis=-1)
