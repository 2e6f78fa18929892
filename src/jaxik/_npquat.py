"""Quaternions in numpy (wxyz, float64): the twin of `jaxik.quat` for code that must not
compile or depend on JAX's x64 flag (file readers and writers, rest-pose set-up).

`jaxik.quat` is the differentiable, jittable version; tests check the two agree.
"""

from __future__ import annotations

import numpy as np

AXIS = {"x": 0, "y": 1, "z": 2}
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product `a b`, broadcasting over leading axes."""
    # by components: several times faster than np.cross and a concatenate on long clips
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    aw, ax, ay, az = (a[..., k] for k in range(4))
    bw, bx, by, bz = (b[..., k] for k in range(4))
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def conjugate(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`jaxik.quat.difference` in float64 numpy: `v = ln(a^-1 b)` on the shortest arc, so
    that `a exp(v) == b`."""
    r = multiply(conjugate(a), b)
    r = np.where(r[..., :1] < 0, -r, r)
    w, u = r[..., :1], r[..., 1:]
    s = np.linalg.norm(u, axis=-1, keepdims=True)
    # atan2(s, w) / s, and its limit 1 / w (w is 1 there) for a rotation of (next to) nothing
    ratio = np.where(s > 1e-12, np.arctan2(s, w) / np.where(s > 1e-12, s, 1.0), 1.0)
    return ratio * u


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors `v (..., 3)` by unit quaternions `q (..., 4)`."""
    q, v = np.asarray(q, np.float64), np.asarray(v, np.float64)
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + q[..., :1] * t + np.cross(u, t)


def normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions; zero (or tiny) ones become the identity."""
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(n > 1e-12, q / np.where(n > 1e-12, n, 1.0), IDENTITY)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices `(..., 3, 3)` of quaternions `(..., 4)` (normalised first)."""
    w, x, y, z = np.moveaxis(normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (w >= 0) of rotation matrices `(..., 3, 3)` (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    rows = [
        [
            1 + tr,
            m[..., 2, 1] - m[..., 1, 2],
            m[..., 0, 2] - m[..., 2, 0],
            m[..., 1, 0] - m[..., 0, 1],
        ],
        [
            m[..., 2, 1] - m[..., 1, 2],
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            m[..., 0, 1] + m[..., 1, 0],
            m[..., 0, 2] + m[..., 2, 0],
        ],
        [
            m[..., 0, 2] - m[..., 2, 0],
            m[..., 0, 1] + m[..., 1, 0],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            m[..., 1, 2] + m[..., 2, 1],
        ],
        [
            m[..., 1, 0] - m[..., 0, 1],
            m[..., 0, 2] + m[..., 2, 0],
            m[..., 1, 2] + m[..., 2, 1],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ],
    ]
    cands = np.stack([np.stack(r, -1) for r in rows], -2)
    pivots = np.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-arc slerp, `t` broadcasting over the leading axes."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    t = np.asarray(t, dtype=np.float64)[..., None]
    d = np.sum(a * b, -1, keepdims=True)
    b = np.where(d < 0, -b, b)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    close = s < 1e-9
    safe = np.where(close, 1.0, s)
    wa = np.where(close, 1 - t, np.sin((1 - t) * theta) / safe)
    wb = np.where(close, t, np.sin(t * theta) / safe)
    return normalize(wa * a + wb * b)


def about_axis(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotations by `angle` (radians) about coordinate axis 0, 1 or 2."""
    angle = np.asarray(angle, np.float64)
    q = np.zeros((*angle.shape, 4))
    q[..., 0] = np.cos(0.5 * angle)
    q[..., axis + 1] = np.sin(0.5 * angle)
    return q


def from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations by `angle` (radians) about unit vectors `axis (..., 3)`."""
    axis, angle = np.asarray(axis, np.float64), np.asarray(angle, np.float64)[..., None]
    return np.concatenate([np.cos(0.5 * angle), np.sin(0.5 * angle) * axis], -1)


def arc(c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Shortest-arc rotations turning directions `c` into directions `d`."""
    c = np.asarray(c, np.float64)
    d = np.asarray(d, np.float64)
    c = c / np.linalg.norm(c, axis=-1, keepdims=True)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    q = np.concatenate([1.0 + np.sum(c * d, -1, keepdims=True), np.cross(c, d)], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def from_euler(degrees: np.ndarray, axes: str) -> np.ndarray:
    """Intrinsic rotations about `axes` (one to three of "xyz", in order) of angles in degrees
    `(..., len(axes))`."""
    half = np.deg2rad(np.asarray(degrees, np.float64)) * 0.5
    c, s = np.cos(half), np.sin(half)
    w, v = compose_axes(
        [c[..., k] for k in range(len(axes))], [s[..., k] for k in range(len(axes))], axes
    )
    out = np.empty((*w.shape, 4))
    out[..., 0] = w
    for i in range(3):
        out[..., i + 1] = 0.0 if v[i] is None else v[i]
    return out


def compose_axes(c, s, axes: str):
    """The product of the rotations about `axes` whose half angles have cosines `c[k]` and sines
    `s[k]` (one array per axis), as `(w, [x, y, z])` with `None` for a component that is zero.

    Pure arithmetic on the arrays' operators, so numpy and JAX arrays both go through it
    (`batch fk` converts BVH angles inside its XLA program with it)."""
    # Each factor is (cos, sin * e_axis): composed component by component, with the zero
    # components skipped, it is about twice as fast as general products (BVH loading spends a
    # third of its time here).
    w = c[0]
    v: list = [None, None, None]
    v[AXIS[axes[0]]] = s[0]
    for k in range(1, len(axes)):
        a = AXIS[axes[k]]
        ck, sk = c[k], s[k]
        # (w, v) (ck, sk e_a) = (w ck - sk v_a, w sk e_a + ck v + sk (v x e_a))
        b, d = (a + 1) % 3, (a + 2) % 3  # v x e_a has v_d at b and -v_b at d
        new_w = w * ck if v[a] is None else w * ck - sk * v[a]
        new = [None, None, None]
        new[a] = w * sk if v[a] is None else w * sk + ck * v[a]
        vb, vd = v[b], v[d]
        new[b] = _sum(None if vb is None else ck * vb, None if vd is None else sk * vd)
        new[d] = _sum(None if vd is None else ck * vd, None if vb is None else -sk * vb)
        w, v = new_w, new
    return w, v


def _sum(a, b):
    if a is None:
        return b
    return a if b is None else a + b


def to_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles in degrees, the twin of `quat.to_euler(q, order, degrees=True)`:
    same formulas and gimbal-lock rule (middle angle in [-90, 90]; at lock the last is 0)."""
    m = to_matrix(q)
    i, j, k = (AXIS[c] for c in order)
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    b = np.arctan2(s * m[..., i, k], np.sqrt(m[..., i, i] ** 2 + m[..., i, j] ** 2))
    locked = np.sqrt(m[..., i, i] ** 2 + m[..., i, j] ** 2) < 1e-7
    a = np.where(
        locked,
        np.arctan2(s * m[..., k, j], m[..., j, j]),
        np.arctan2(-s * m[..., j, k], m[..., k, k]),
    )
    c = np.where(locked, 0.0, np.arctan2(-s * m[..., i, j], m[..., i, i]))
    return np.rad2deg(np.stack([a, b, c], axis=-1))
