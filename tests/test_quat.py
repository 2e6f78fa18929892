"""Quaternion laws against scipy.spatial.transform.Rotation, and gradients at identity and pi."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from conftest import random_quaternions
from jaxik import quat

finite = st.floats(-1.0, 1.0, allow_nan=False, width=64)
quats = arrays(np.float64, (4,), elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-3)
vec3 = arrays(np.float64, (3,), elements=st.floats(-10, 10, allow_nan=False, width=64))
SETTINGS = settings(max_examples=60, deadline=None)


def unit(q):
    return q / np.linalg.norm(q)


def sp(q):
    """scipy Rotation of wxyz quaternions."""
    q = np.asarray(q)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))


def assert_same_rotation(a, b, atol=1e-9):
    a, b = np.asarray(a), np.asarray(b)
    d = np.minimum(np.abs(a - b).max(axis=-1), np.abs(a + b).max(axis=-1))
    assert d.max() < atol, d.max()


@SETTINGS
@given(quats, quats, vec3)
def test_multiply_and_rotate_match_scipy(a, b, v):
    a, b = unit(a), unit(b)
    ab = quat.multiply(a, b)
    assert_same_rotation(ab, np.roll((sp(a) * sp(b)).as_quat(), 1))
    np.testing.assert_allclose(quat.rotate(a, v), sp(a).apply(v), atol=1e-9)
    np.testing.assert_allclose(quat.rotate(ab, v), quat.rotate(a, quat.rotate(b, v)), atol=1e-9)


def test_product_and_rotation_are_their_polynomials_for_any_quaternion(rng):
    """Not only unit ones, compact or fused: the Hamilton product written out, and `v + 2 w
    (u x v) + 2 u x (u x v)`, in numpy, with the batch axes broadcast."""
    a, b = rng.normal(size=(5, 1, 4)) * 2.0, rng.normal(size=(1, 6, 4))
    v = rng.normal(size=(6, 3))
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    ham = np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )
    for multiply in (quat.multiply, quat.multiply_fused):
        np.testing.assert_allclose(multiply(a, b), ham, rtol=1e-13, atol=1e-13)
    w, u = a[..., :1], a[..., 1:]
    t = 2.0 * np.cross(u, v)
    for rotate in (quat.rotate, quat.rotate_fused):
        np.testing.assert_allclose(rotate(a, v), v + w * t + np.cross(u, t), atol=1e-12)
    q = unit(rng.normal(size=4))
    np.testing.assert_allclose(quat.to_matrix(q), sp(q).as_matrix(), atol=1e-14)


def _ops(fn, *args) -> int:
    return jax.jit(fn).lower(*args).as_text().count("= stablehlo.")


def test_a_product_and_a_rotation_are_a_few_operations_under_jvp_too():
    """Solver programs differentiate thousands of these, and XLA's compile time follows the
    operation count: spelt out per component they were 49 and 35 operations, 130 and 85 under
    `jax.jvp`."""
    q, v = jnp.ones((7, 4)), jnp.ones((7, 3))

    def jvp(f):
        return lambda x, y, dx, dy: jax.jvp(f, (x, y), (dx, dy))

    assert _ops(quat.multiply, q, q) <= 12 and _ops(jvp(quat.multiply), q, q, q, q) <= 25
    assert _ops(quat.rotate, q, v) <= 16 and _ops(jvp(quat.rotate), q, v, q, v) <= 40


@SETTINGS
@given(quats)
def test_conjugate_inverse_normalize(q):
    u = np.asarray(quat.normalize(q))
    np.testing.assert_allclose(np.linalg.norm(u), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat.multiply(q, quat.inverse(q)), [1, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(quat.multiply(u, quat.conjugate(u)), [1, 0, 0, 0], atol=1e-9)


def test_matrix_round_trip_all_rotations(rng):
    q = random_quaternions(rng, 300)
    # half turns about axes and about diagonals: where naive formulas divide by zero
    extra = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0.6, 0.8, 0], [1, 0, 0, 0.0]])
    q = np.concatenate([q, extra])
    m = np.asarray(quat.to_matrix(q))
    np.testing.assert_allclose(m, sp(q).as_matrix(), atol=1e-9)
    assert_same_rotation(quat.from_matrix(m), q)
    assert np.all(np.asarray(quat.from_matrix(m))[:, 0] >= 0)


@pytest.mark.parametrize("order", quat.EULER_ORDERS)
@pytest.mark.parametrize("intrinsic", [True, False])
def test_euler_matches_scipy_all_orders(order, intrinsic, rng):
    angles = rng.uniform(-np.pi, np.pi, size=(200, 3))
    angles[:, 1] /= 2  # scipy's middle angle range
    seq = order.upper() if intrinsic else order.lower()
    sp_quat = np.roll(Rotation.from_euler(seq, angles).as_quat(), 1, axis=-1)
    q = quat.from_euler(angles, order, intrinsic=intrinsic)
    assert_same_rotation(q, sp_quat)
    back = np.asarray(quat.to_euler(q, order, intrinsic=intrinsic))
    np.testing.assert_allclose(back, angles, atol=1e-8)
    deg = quat.from_euler(np.rad2deg(angles), order.upper(), intrinsic=intrinsic, degrees=True)
    assert_same_rotation(deg, sp_quat)


@pytest.mark.parametrize("order", quat.EULER_ORDERS)
def test_euler_round_trip_at_gimbal_lock(order, rng):
    angles = rng.uniform(-np.pi, np.pi, size=(50, 3))
    angles[:, 1] = np.where(rng.random(50) < 0.5, np.pi / 2, -np.pi / 2)
    q = quat.from_euler(angles, order)
    again = quat.from_euler(quat.to_euler(q, order), order)
    assert_same_rotation(again, q, atol=1e-6)


def test_euler_rejects_bad_order():
    with pytest.raises(ValueError, match="xyy"):
        quat.from_euler(np.zeros(3), "xyy")


@SETTINGS
@given(arrays(np.float64, (3,), elements=st.floats(-1.5, 1.5, allow_nan=False, width=64)))
def test_exp_log_inverse_and_rotvec(v):
    q = quat.exp(v)
    np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat.log(q), v, atol=1e-9)
    # exp(v) rotates by 2|v| about v, so it equals scipy's rotation vector 2v
    assert_same_rotation(q, np.roll(Rotation.from_rotvec(2 * v).as_quat(), 1))
    np.testing.assert_allclose(quat.to_rotvec(quat.from_rotvec(v)), v, atol=1e-9)


def test_to_rotvec_matches_scipy(rng):
    q = random_quaternions(rng, 200)
    np.testing.assert_allclose(quat.to_rotvec(q), sp(q).as_rotvec(), atol=1e-7)


def test_slerp_matches_scipy(rng):
    from scipy.spatial.transform import Slerp

    a, b = random_quaternions(rng, 2)
    t = np.linspace(0, 1, 11)
    ref = Slerp([0, 1], Rotation.concatenate([sp(a), sp(b)]))(t).as_quat()
    assert_same_rotation(quat.slerp(a[None], b[None], t), np.roll(ref, 1, axis=-1))


def test_difference_is_shortest_arc(rng):
    a = random_quaternions(rng, 100)
    b = random_quaternions(rng, 100)
    v = quat.difference(a, b)
    assert np.all(np.linalg.norm(v, axis=-1) <= np.pi / 2 + 1e-9)
    assert_same_rotation(quat.multiply(a, quat.exp(v)), b)
    assert_same_rotation(quat.multiply(a, quat.exp(quat.difference(a, -b))), b)
    ang = np.asarray(quat.angle_between(a, b))
    np.testing.assert_allclose(ang, (sp(a).inv() * sp(b)).magnitude(), atol=1e-7)


def test_xyzw_round_trip(rng):
    q = random_quaternions(rng, 10)
    np.testing.assert_allclose(quat.to_xyzw(q), sp(q).as_quat(), atol=0)
    np.testing.assert_allclose(quat.from_xyzw(quat.to_xyzw(q)), q, atol=0)


def _fd_grad(f, x, h=1e-6):
    g = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        g.flat[i] = (f(x + e) - f(x - e)) / (2 * h)
    return g


@pytest.mark.parametrize(
    "name, point",
    [
        ("exp@0", np.zeros(3)),
        ("exp@pi/2", np.array([0.0, np.pi / 2, 0.0])),
        ("rotvec@pi", np.array([np.pi, 0.0, 0.0])),
    ],
)
def test_gradients_finite_at_identity_and_pi(name, point):
    target = np.array([0.3, -0.2, 0.9])
    v0 = np.array([1.0, 0.5, -0.25])

    def loss_exp(v):
        return jnp.sum((quat.rotate(quat.exp(v), v0) - target) ** 2)

    def loss_rotvec(v):
        return jnp.sum((quat.rotate(quat.from_rotvec(v), v0) - target) ** 2)

    loss = loss_rotvec if name.startswith("rotvec") else loss_exp
    # jitted: eager, every op of the gradient compiles on its own
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    g = np.asarray(value_and_grad(point)[1])
    assert np.all(np.isfinite(g))
    fd = _fd_grad(lambda x: float(value_and_grad(x)[0]), point)
    np.testing.assert_allclose(g, fd, atol=1e-6)


@pytest.mark.parametrize(
    "q",
    [np.array([1.0, 0, 0, 0]), np.array([0.0, 1, 0, 0]), np.array([0.0, 0.6, 0.0, 0.8])],
    ids=["identity", "pi-x", "pi-xz"],
)
def test_log_rotvec_gradients_finite(q):
    for f in (quat.log, quat.to_rotvec):
        g = _JACOBIANS[f.__name__](jnp.asarray(q))
        assert np.all(np.isfinite(np.asarray(g))), f.__name__
    g = _ANGLE_GRAD(jnp.asarray(q))
    assert np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.isfinite(np.asarray(jax.grad(lambda v: quat.safe_norm(v))(jnp.zeros(3)))))


# jitted once for the three cases: eager, every op of a derivative compiles on its own
_JACOBIANS = {f.__name__: jax.jit(jax.jacfwd(f)) for f in (quat.log, quat.to_rotvec)}
_ANGLE_GRAD = jax.jit(jax.grad(lambda x: quat.angle_between(jnp.asarray([1.0, 0, 0, 0]), x)))


def test_log_gradient_matches_finite_differences_near_identity():
    q = np.array([1.0, 1e-5, -2e-5, 3e-6])
    q /= np.linalg.norm(q)
    w = np.array([0.3, -1.0, 2.0])
    g = np.asarray(jax.grad(lambda x: jnp.dot(quat.log(x), w))(q))
    fd = _fd_grad(lambda x: float(np.dot(quat.log(x), w)), q, h=1e-7)
    np.testing.assert_allclose(g, fd, atol=1e-5)


def test_float32_stays_float32(rng):
    q = random_quaternions(rng, 10).astype(np.float32)
    for f in (quat.normalize, quat.canonical, quat.log, quat.to_rotvec):
        assert f(q).dtype == jnp.float32
    assert quat.multiply(q, q).dtype == jnp.float32
    assert quat.exp(np.zeros((2, 3), np.float32)).dtype == jnp.float32
    np.testing.assert_allclose(quat.log(quat.exp(np.full(3, 1e-4, np.float32))), 1e-4, rtol=1e-3)


def test_numpy_twin_agrees(rng):
    # `_npquat` is the numpy twin the file readers use; only a side-by-side check against
    # `jaxik.quat` keeps the two from drifting.
    # internal: the numpy twin of jaxik.quat, checked against it
    from jaxik import _npquat

    a, b = random_quaternions(rng, 60), random_quaternions(rng, 60)
    v, t = rng.normal(size=(60, 3)), rng.uniform(0, 1, 60)
    close = dict(atol=1e-12)
    np.testing.assert_allclose(_npquat.multiply(a, b), quat.multiply(a, b), **close)
    np.testing.assert_allclose(_npquat.conjugate(a), quat.conjugate(a), **close)
    np.testing.assert_allclose(_npquat.rotate(a, v), quat.rotate(a, v), **close)
    np.testing.assert_allclose(_npquat.normalize(3 * a), quat.normalize(3 * a), **close)
    # the displacement: equal to jaxik's, and a exp(v) is b, also for b = a (no rotation)
    d = _npquat.difference(a, b)
    np.testing.assert_allclose(d, quat.difference(a, b), atol=1e-9)
    assert_same_rotation(_npquat.multiply(a, np.asarray(quat.exp(d))), b, atol=1e-12)
    np.testing.assert_allclose(_npquat.difference(a, a), np.zeros((60, 3)), atol=1e-15)
    np.testing.assert_allclose(_npquat.to_matrix(3 * a), quat.to_matrix(a), **close)
    m = np.asarray(quat.to_matrix(a))
    assert_same_rotation(_npquat.from_matrix(m), quat.from_matrix(m), atol=1e-12)
    assert_same_rotation(_npquat.slerp(a, b, t), quat.slerp(a, b, t), atol=1e-9)
    axis = v / np.linalg.norm(v, axis=-1, keepdims=True)
    angle = rng.uniform(-np.pi, np.pi, 60)
    np.testing.assert_allclose(
        _npquat.from_axis_angle(axis, angle), quat.from_axis_angle(axis, angle), **close
    )
    for k, name in enumerate("xyz"):
        np.testing.assert_allclose(
            _npquat.about_axis(_npquat.AXIS[name], angle),
            quat.from_axis_angle(np.eye(3)[k], angle),
            **close,
        )
    degrees = rng.uniform(-180, 180, size=(60, 3))
    degrees[:, 1] /= 2
    for order in ("xyz", "zyx", "yzx", "zxy"):
        assert_same_rotation(
            _npquat.from_euler(degrees, order),
            quat.from_euler(degrees, order, degrees=True),
            atol=1e-12,
        )
        diff = _npquat.to_euler(a, order) - np.asarray(quat.to_euler(a, order, degrees=True))
        np.testing.assert_allclose((diff + 180.0) % 360.0 - 180.0, 0.0, atol=1e-9)
