"""Parameterisations: map a flat parameter vector `x` to a pose, residuals and Jacobians.

`FullBody` is the general one (root translation plus one tangent displacement per free bone);
`WholeBodyParam` (in `_wholebody.py`) builds another on top of it. Solvers and the driver only
see the `AbstractParam` interface; `solver.parameterise(problem, pose0)` makes one.
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from equinox import AbstractVar
from jaxtyping import Array

from .. import quat
from ..fk import compose_pose
from ..pose import Pose
from ._problem import OrientationTarget, PositionTarget, Problem


def _eps(dtype) -> float:
    return float(jnp.finfo(dtype).eps)


def norm(v: Array) -> Array:
    """Euclidean norm over the last axis, exact down to zero, with a zero (not NaN) gradient
    at zero (`quat.safe_norm` flushes norms below ~1e-6 to zero in float32: too coarse for
    reporting errors)."""
    n2 = jnp.sum(v * v, axis=-1)
    pos = n2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0)


def effective_atol(atol: float, dtype) -> float:
    """A tolerance no tighter than the dtype allows (float32 cannot reach 1e-8)."""
    return max(float(atol), 100.0 * _eps(dtype))


def effective_rtol(rtol: float, dtype) -> float:
    """A relative stall threshold the dtype can resolve."""
    return max(float(rtol), 10.0 * _eps(dtype))


class AbstractParam(eqx.Module):
    """The interface solvers see: parameters `x` of size `n`, residual rows `r(x)`.

    `x = 0` is the initial pose `pose0`. The objective is
    `0.5 |r(x)|^2 + 0.5 rest_weight |x|^2`; the rest term is left to the solvers (it has the
    Jacobian `sqrt(rest_weight) I`, so it is cheaper to handle in closed form). Made by
    `solver.parameterise(problem, pose0)`.
    """

    n: AbstractVar[int]
    problem: AbstractVar[Problem]
    pose0: AbstractVar[Pose]

    @abc.abstractmethod
    def to_pose(self, x: Array) -> Pose: ...

    @abc.abstractmethod
    def evaluate(self, x: Array) -> tuple[Array, Array]:
        """Residual rows `(m,)` and scaled per-target errors `(targets,)` at `x`."""

    @abc.abstractmethod
    def linearise(self, x: Array) -> tuple[Array, Array, Array]:
        """Residual `(m,)`, Jacobian `(m, n)` and scaled per-target errors at `x`."""

    def residual_rows(self, x: Array) -> Array:
        """The residual rows `(m,)` at `x`."""
        return self.evaluate(x)[0]

    def evaluate_with_pose(self, x: Array) -> tuple[Pose, Array, Array]:
        """The pose at `x` with its residual rows and scaled errors (one pass)."""
        r, err = self.evaluate(x)
        return self.to_pose(x), r, err

    @property
    def dtype(self):
        return self.pose0.rotations.dtype

    @property
    def rest_weight(self) -> Array:
        return self.problem.rest_weight.astype(self.dtype)

    @property
    def has_rest(self) -> bool:
        return self.problem.has_rest

    def zeros(self) -> Array:
        return jnp.zeros((self.n,), self.dtype)

    def weights(self) -> Array:
        return jnp.stack([t.weight for t in self.problem.targets]).astype(self.dtype)

    def cost(self, r: Array, x: Array) -> Array:
        """The objective at `x` from its residual rows `r`."""
        return 0.5 * (jnp.sum(r * r) + self.rest_weight * jnp.sum(x * x))

    def gradient(self, r: Array, J: Array, x: Array) -> Array:
        """The objective's gradient `J^T r + rest_weight x` from the linearisation at `x`."""
        g = J.T @ r
        return g + self.rest_weight * x if self.has_rest else g

    def objective(self, x: Array) -> Array:
        """`0.5 |r(x)|^2 + 0.5 rest_weight |x|^2`."""
        return self.cost(self.evaluate(x)[0], x)

    def inputs_finite(self) -> Array:
        leaves = [self.pose0.root_position, self.pose0.rotations, self.problem.rest_weight]
        if self.pose0.translations is not None:
            leaves.append(self.pose0.translations)
        leaves.append(self.problem.skeleton.offsets)
        for t in self.problem.targets:
            leaves.append(t.position if isinstance(t, PositionTarget) else t.rotation)
            leaves.append(t.weight)
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves]))


# ----------------------------------------------------------------------------------------------
# Small closed forms for the geometric Jacobian


def _hat(v: Array) -> Array:
    """Cross-product matrices `[v]x` of `(..., 3)` vectors."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def _so3_right_jacobian(phi: Array) -> Array:
    """`J_r(phi)`: `Exp(phi + d) ~ Exp(phi) Exp(J_r(phi) d)` for rotation vectors `phi`."""
    t2 = jnp.sum(phi * phi, -1)[..., None, None]
    small = t2 < 1e-4
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    a = jnp.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - jnp.cos(t)) / t2s)
    b = jnp.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (t - jnp.sin(t)) / (t2s * t))
    k = _hat(phi)
    return jnp.eye(3, dtype=phi.dtype) - a * k + b * (k @ k)


def _so3_left_jacobian_inverse(phi: Array) -> Array:
    """`J_l(phi)^-1`: `Log(Exp(w) Exp(phi)) ~ phi + J_l(phi)^-1 w`, for `|phi| <= pi`."""
    t2 = jnp.sum(phi * phi, -1)[..., None, None]
    small = t2 < 1e-4
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    half = 0.5 * t
    # 1/t^2 - (1 + cos t) / (2 t sin t), with (1 + cos t) / sin t = cot(t/2), finite at t = pi
    c = jnp.where(
        small,
        1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0,
        1.0 / (t * t) - jnp.cos(half) / (2.0 * t * jnp.sin(half)),
    )
    k = _hat(phi)
    return jnp.eye(3, dtype=phi.dtype) - 0.5 * k + c * (k @ k)


# ----------------------------------------------------------------------------------------------
# Joint limits (soft penalties)


def _limit_rows(rest: Array, q: Array, axis: Array, cone, lo, hi, weight) -> Array:
    """Swing-cone and twist-range penalty rows for local rotations `q` of some bones."""
    d = quat.canonical(quat.multiply(quat.conjugate(rest), q))
    w, u = d[..., 0], d[..., 1:]
    ua = jnp.sum(u * axis, -1)
    twist = 2.0 * jnp.arctan2(ua, w)  # in (-pi, pi] since w >= 0
    perp = u - ua[..., None] * axis
    # swing angle = 2 atan2(|u_perp|, sqrt(w^2 + ua^2))
    swing = 2.0 * jnp.arctan2(quat.safe_norm(perp), jnp.sqrt(w * w + ua * ua))
    sw = jnp.sqrt(weight)
    over_cone = sw * jnp.maximum(swing - cone, 0.0)
    outside = sw * (jnp.maximum(twist - hi, 0.0) + jnp.minimum(twist - lo, 0.0))
    return jnp.concatenate([over_cone, outside])


class FullBody(AbstractParam):
    """Root translation (3, if free) and a displacement `v_j` per free bone (3 each).

    FK runs on the reduced tree of target bones and their ancestors only: the other bones
    cannot change any residual. The free bones are the ancestors of position targets and the
    ancestors-or-selves of orientation targets, minus locked bones and End Sites.
    """

    problem: Problem
    pose0: Pose
    n: int = eqx.field(static=True)
    reduced: tuple[int, ...] = eqx.field(static=True)  # original indices, parents first
    free: tuple[int, ...] = eqx.field(static=True)  # original indices of free bones
    free_slots: tuple[int, ...] = eqx.field(static=True)  # positions of free bones in `reduced`
    pos_targets: tuple[int, ...] = eqx.field(static=True)  # target numbers
    ori_targets: tuple[int, ...] = eqx.field(static=True)
    pos_mask: tuple[tuple[bool, ...], ...] = eqx.field(static=True)  # (pos targets, free)
    ori_mask: tuple[tuple[bool, ...], ...] = eqx.field(static=True)
    limit_slots: tuple[int, ...] = eqx.field(static=True)  # index into `free` per limit
    limit_data: tuple = eqx.field(static=True)
    reduced_parents: tuple[int, ...] = eqx.field(static=True)  # parents within `reduced`

    def __init__(self, problem: Problem, pose0: Pose):
        sk = problem.skeleton
        if pose0.batch_shape:
            raise ValueError(
                f"solve takes a single pose, got batch shape {pose0.batch_shape}; "
                "use solve_clip for a clip or jax.vmap for a batch"
            )
        if pose0.num_bones != sk.num_bones:
            raise ValueError(f"pose has {pose0.num_bones} bones, the skeleton {sk.num_bones}")
        fs = problem.frame_shape()
        if fs:
            raise ValueError(
                f"targets have a frame axis {fs}; use solve_clip (or jax.vmap over the problem)"
            )
        dtype = jnp.result_type(pose0.rotations.dtype, pose0.root_position.dtype, float)
        self.pose0 = pose0.astype(dtype)
        self.problem = problem
        locked = set(problem.locked)
        movers: set[int] = set()
        closure: set[int] = set()
        for bone, t in zip(problem.target_bones, problem.targets, strict=True):
            anc = sk.ancestors(bone)
            closure.add(bone)
            closure.update(anc)
            movers.update(anc)
            if isinstance(t, OrientationTarget):
                movers.add(bone)
        # the static bones above the moving root are a frame of reference, never parameters
        locked |= set(sk.ancestors(problem.root))
        free = tuple(sorted(b for b in movers if b not in locked and not sk.end_sites[b]))
        self.reduced = tuple(sorted(closure))
        slot = {b: k for k, b in enumerate(self.reduced)}
        self.reduced_parents = tuple(
            -1 if k == 0 else slot[sk.parents[b]] for k, b in enumerate(self.reduced)
        )
        self.free = free
        self.free_slots = tuple(slot[b] for b in free)
        self.pos_targets = tuple(
            k for k, t in enumerate(problem.targets) if isinstance(t, PositionTarget)
        )
        self.ori_targets = tuple(
            k for k, t in enumerate(problem.targets) if isinstance(t, OrientationTarget)
        )

        def mask(targets, include_self):
            rows = []
            for k in targets:
                b = problem.target_bones[k]
                above = set(sk.ancestors(b)) | ({b} if include_self else set())
                rows.append(tuple(j in above for j in free))
            return tuple(rows)

        self.pos_mask = mask(self.pos_targets, False)
        self.ori_mask = mask(self.ori_targets, True)
        fslot = {b: k for k, b in enumerate(free)}
        lim_slots, lim_data = [], []
        for bone, lim, axis in problem.limits:
            if bone in fslot:
                lim_slots.append(fslot[bone])
                lim_data.append((axis, lim.cone, lim.twist[0], lim.twist[1], lim.weight))
        self.limit_slots = tuple(lim_slots)
        self.limit_data = tuple(lim_data)
        self.n = 3 * len(free) + (3 if problem.free_root else 0)

    # -- parameters -> pose ----------------------------------------------------------------

    def _split(self, x: Array) -> tuple[Array, Array]:
        if self.problem.free_root:
            return x[:3], x[3:].reshape(-1, 3)
        return jnp.zeros((3,), x.dtype), x.reshape(-1, 3)

    def _keep(self) -> Array | None:
        """`(free,)`: 0 for the free bones that `Problem.lock_mask` locks (as data), else 1;
        `None` without a mask."""
        mask = self.problem.lock_mask
        if mask is None or not self.free:
            return None
        locked = mask[np.asarray(self.free, dtype=np.int32)] != 0
        return jnp.where(locked, 0.0, 1.0).astype(self.dtype)

    def _free_rotations(self, v: Array, base: Pose | None = None) -> Array:
        base = self.pose0 if base is None else base
        q0 = base.rotations[np.asarray(self.free, dtype=np.int32)]
        keep = self._keep()
        if keep is not None:  # exp(0) is the identity exactly: a locked bone is bit-identical
            v = v * keep[:, None]
        return quat.multiply_fused(q0, quat.exp(v))  # every free bone, once a step

    def _moving_root_shift(self, t: Array, base: Pose) -> Array:
        """The moving root's local translation change for a world shift `scale * t`: its
        parent's world rotation (static bones only above it) turned back."""
        shift = self.problem.scale * t
        q = None
        for a in reversed(self.problem.skeleton.ancestors(self.problem.root)):
            qa = base.rotations[a]
            q = qa if q is None else quat.multiply(q, qa)
        return quat.rotate(quat.conjugate(q), shift)

    def _local_offsets(self, base: Pose) -> Array:
        if base.translations is not None:
            return base.translations
        off = self.problem.skeleton.offsets.astype(self.dtype)
        return jnp.broadcast_to(off, base.rotations.shape[:-1] + (3,))

    def to_pose(self, x: Array) -> Pose:
        t, v = self._split(x)
        rot = self.pose0.rotations
        if self.free:
            rot = rot.at[np.asarray(self.free, dtype=np.int32)].set(self._free_rotations(v))
        if self.problem.root == 0:
            root = self.pose0.root_position + self.problem.scale * t
            return Pose(root, rot, self.pose0.translations)
        tr = self._local_offsets(self.pose0)
        if self.problem.free_root:
            tr = tr.at[self.problem.root].add(self._moving_root_shift(t, self.pose0))
        return Pose(self.pose0.root_position, rot, tr)

    def _reduced_fk(self, x: Array, base: Pose | None = None):
        """World rotations/positions of the reduced tree, and the free bones' new rotations
        (displacements `x` from `base`, by default `pose0`)."""
        base = self.pose0 if base is None else base
        t, v = self._split(x)
        red = np.asarray(self.reduced, dtype=np.int32)
        rot = base.rotations[red]
        qf = None
        if self.free:
            qf = self._free_rotations(v, base)
            rot = rot.at[np.asarray(self.free_slots, dtype=np.int32)].set(qf)
        if base.translations is None:
            off = self.problem.skeleton.offsets[red].astype(self.dtype)
        else:
            off = base.translations[red]
        if self.problem.root == 0:
            root = base.root_position + self.problem.scale * t
        else:
            root = base.root_position
            if self.problem.root in self.reduced and self.problem.free_root:
                k = self.reduced.index(self.problem.root)
                off = off.at[k].add(self._moving_root_shift(t, base))
        rot_w, pos_w = compose_pose(self.reduced_parents, rot, root, off)
        return rot_w, pos_w, qf

    # -- residuals -------------------------------------------------------------------------

    def _slots(self, targets) -> np.ndarray:
        slot = {b: k for k, b in enumerate(self.reduced)}
        return np.asarray([slot[self.problem.target_bones[k]] for k in targets], dtype=np.int32)

    def _residual(self, x: Array, base: Pose | None = None):
        rot_w, pos_w, qf = self._reduced_fk(x, base)
        tg = self.problem.targets
        s = self.problem.scale
        rows, errs = [], []
        parts = {}
        if self.pos_targets:
            goal = jnp.stack([tg[k].position for k in self.pos_targets]).astype(self.dtype)
            w = jnp.stack([tg[k].weight for k in self.pos_targets]).astype(self.dtype)
            d = (pos_w[self._slots(self.pos_targets)] - goal) / s
            rows.append((jnp.sqrt(w)[:, None] * d).reshape(-1))
            errs.append(norm(d))
            parts["pos"] = (pos_w, w)
        if self.ori_targets:
            goal = jnp.stack([tg[k].rotation for k in self.ori_targets]).astype(self.dtype)
            w = jnp.stack([tg[k].weight for k in self.ori_targets]).astype(self.dtype)
            phi = 2.0 * quat.difference(goal, rot_w[self._slots(self.ori_targets)])
            rows.append((jnp.sqrt(w)[:, None] * phi).reshape(-1))
            errs.append(norm(phi))
            parts["ori"] = (goal, phi, w)
        if self.limit_slots:
            rows.append(self._limit_residual(qf))
        order = np.argsort(np.asarray(self.pos_targets + self.ori_targets))
        err = jnp.concatenate(errs)[order]
        return jnp.concatenate(rows), err, (rot_w, pos_w, parts)

    def _limit_residual(self, qf: Array) -> Array:
        sl = np.asarray(self.limit_slots, dtype=np.int32)
        bones = np.asarray(self.free, dtype=np.int32)[sl]
        rest = self.problem.skeleton.rest_rotations[bones].astype(self.dtype)
        axis, cone, lo, hi, wt = (
            np.asarray(c, dtype=np.float64) for c in zip(*self.limit_data, strict=True)
        )
        return _limit_rows(
            rest,
            qf[sl],
            jnp.asarray(axis, self.dtype),
            jnp.asarray(cone, self.dtype),
            jnp.asarray(lo, self.dtype),
            jnp.asarray(hi, self.dtype),
            jnp.asarray(wt, self.dtype),
        )

    def _below_root(self, targets) -> list[bool]:
        sk, root = self.problem.skeleton, self.problem.root
        bones = [self.problem.target_bones[k] for k in targets]
        return [b == root or root in sk.ancestors(b) for b in bones]

    def evaluate(self, x: Array) -> tuple[Array, Array]:
        r, err, _ = self._residual(x)
        return r, err

    def evaluate_pose(self, pose: Pose) -> tuple[Array, Array]:
        """Residual rows and scaled per-target errors of any pose (same skeleton)."""
        r, err, _ = self._residual(jnp.zeros((self.n,), self.dtype), pose)
        return r, err

    @property
    def m(self) -> int:
        return 3 * len(self.problem.targets) + 2 * len(self.limit_slots)

    def jacobian_mode(self) -> str:
        mode = self.problem.jacobian
        if mode == "auto":
            return "geometric"
        if mode == "autodiff":
            return "rev" if self.m < self.n else "fwd"
        return mode

    def linearise(self, x: Array) -> tuple[Array, Array, Array]:
        mode = self.jacobian_mode()
        if mode == "geometric":
            return self._geometric(x)

        def rows(y):
            r, err, _ = self._residual(y)
            return r, (r, err)

        jac = jax.jacrev if mode == "rev" else jax.jacfwd
        J, (r, err) = jac(rows, has_aux=True)(x)
        return r, J, err

    def _geometric(self, x: Array):
        """Closed-form Jacobian from one FK pass (column for axis a of joint j: a x (p - p_j))."""
        r, err, (rot_w, pos_w, parts) = self._residual(x)
        s = self.problem.scale
        nf = len(self.free)
        _, v = self._split(x)
        dt = self.dtype
        blocks = []
        if nf:
            fs = np.asarray(self.free_slots, dtype=np.int32)
            rf = quat.to_matrix(rot_w[fs])  # (F, 3, 3) world rotation of each free bone
            keep = self._keep()
            if keep is None:
                m_world = 2.0 * rf @ _so3_right_jacobian(2.0 * v)  # d(world angular)/d v_j
            else:  # a bone locked as data turns by exp(0 v): its columns are zero
                m_world = 2.0 * rf @ _so3_right_jacobian(2.0 * v * keep[:, None])
                m_world = m_world * keep[:, None, None]
        if self.pos_targets:
            w = parts["pos"][1]
            pe = pos_w[self._slots(self.pos_targets)]  # (P, 3)
            rows = []
            if self.problem.free_root:
                eye = jnp.broadcast_to(jnp.eye(3, dtype=dt), (len(pe), 3, 3))
                if self.problem.root:  # only the targets below the moving root follow it
                    below = np.asarray(self._below_root(self.pos_targets), dtype=np.float64)
                    eye = eye * jnp.asarray(below, dt)[:, None, None]
                rows.append(eye)
            if nf:
                d = pe[:, None, :] - pos_w[fs][None, :, :]  # (P, F, 3)
                blk = -_hat(d) @ m_world[None]  # (P, F, 3, 3)
                blk = blk * jnp.asarray(self.pos_mask, dt)[..., None, None] / s
                rows.append(jnp.moveaxis(blk, 1, 2).reshape(len(pe), 3, 3 * nf))
            jp = jnp.concatenate(rows, axis=-1) * jnp.sqrt(w)[:, None, None]
            blocks.append(jp.reshape(3 * len(pe), self.n))
        if self.ori_targets:
            goal, phi, w = parts["ori"]
            no = len(self.ori_targets)
            rows = []
            if self.problem.free_root:
                rows.append(jnp.zeros((no, 3, 3), dt))
            if nf:
                left = _so3_left_jacobian_inverse(phi) @ jnp.swapaxes(quat.to_matrix(goal), -1, -2)
                blk = left[:, None] @ m_world[None]  # (O, F, 3, 3)
                blk = blk * jnp.asarray(self.ori_mask, dt)[..., None, None]
                rows.append(jnp.moveaxis(blk, 1, 2).reshape(no, 3, 3 * nf))
            jo = jnp.concatenate(rows, axis=-1) * jnp.sqrt(w)[:, None, None]
            blocks.append(jo.reshape(3 * no, self.n))
        if self.limit_slots:
            lim = lambda x_: self._limit_residual(self._free_rotations(self._split(x_)[1]))  # noqa: E731
            blocks.append(jax.jacfwd(lim)(x))
        return r, jnp.concatenate(blocks, axis=0), err
