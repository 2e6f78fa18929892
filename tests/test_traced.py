"""The same answer traced or not: `f(x)` and `jit(f)(x)` for every public name of `jaxik`.

Each name in `jaxik.__all__` is either run here both ways (same pytree structure, same
shapes, the same values to rounding) or listed with the reason it takes no arrays. A name
whose answer needs concrete values (a decision made from data, a variable-length result) must
say so under `jit` with a message naming the argument to give, never return something else.
A new public name fails `test_every_public_name_is_accounted_for` until it is added here.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxik
from jaxik import quat
from jaxik.examples import chain, with_static_root
from jaxik.skinning import plan_blocks

# Public names that take no arrays: namespaces, constants, files, sizes.
NO_ARRAYS = {
    "__version__": "a string",
    "bspline": "a namespace",
    "editing": "a namespace",
    "examples": "a namespace",
    "ground": "a namespace",
    "io": "a namespace",
    "quat": "a namespace",
    "skinning": "a namespace",
    "solvers": "a namespace",
    "CHUNK_BONE_FRAMES": "a constant",
    "SCAN_DEPTH": "a constant",
    "Lock": "a bone name",
    "default_character": "sizes (frames, fps)",
    "load_bvh": "a path",
    "load_character": "a path",
    "load_gltf": "a path",
    "load_ikf": "a path",
    "load_ikm": "a path",
    "load_layer": "a path",
    "load_mesh": "a path",
    "save_bvh": "writes a file",
    "save_character": "writes a file",
    "save_gltf": "writes a file",
    "save_ikf": "writes a file",
    "save_ikm": "writes a file",
    "save_layer": "writes a file",
    "save_mesh": "writes a file",
}


# -- inputs shared by the cases (small, so each case compiles in well under a second) --------


@pytest.fixture(scope="module")
def rig():
    return chain(5, length=0.3, seed=3)


def _pose(skeleton, frames=(), seed=0):
    rng = np.random.default_rng(seed)
    shape = (*frames, skeleton.num_bones)
    q = rng.normal(size=(*shape, 4)) * np.array([4.0, 1.0, 1.0, 1.0])
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    root = rng.normal(size=(*frames, 3)) * 0.1
    return jaxik.Pose(jnp.asarray(root), jnp.asarray(q))


def _motion(skeleton, frames=24, seed=0):
    # a smooth clip: a random pose eased by a sine in time
    t = np.linspace(0, 1, frames)[:, None, None]
    a, b = _pose(skeleton, seed=seed), _pose(skeleton, seed=seed + 1)
    q = np.asarray(quat.normalize(jnp.asarray((1 - t) * a.rotations + t * b.rotations)))
    root = (1 - t[:, 0]) * np.asarray(a.root_position) + t[:, 0] * np.asarray(b.root_position)
    return jaxik.Motion(jaxik.Pose(jnp.asarray(root), jnp.asarray(q)), fps=24.0)


# -- the cases: name -> builder(rig) returning (function, arrays) ------------------------------


def _fk_case(fn, frames=(3,)):
    def build(rig):
        return (lambda pose: fn(rig, pose)), (_pose(rig, frames),)

    return build


def _bspline_data():
    t = np.linspace(0.0, 1.0, 24)
    return jnp.asarray(t), jnp.asarray(np.stack([np.sin(3 * t), np.cos(2 * t) * t], -1))


def _compose(rig):
    pose = _pose(rig)
    return (
        lambda rot, root: jaxik.compose_pose(rig.parents, rot, root, rig.offsets),
        (pose.rotations, pose.root_position),
    )


def _bspline(rig):
    del rig
    return (lambda cp, t: (jaxik.BSpline(cp, 0.0, 1.0), jaxik.BSpline(cp, 0.0, 1.0)(t))), (
        jnp.asarray(np.random.default_rng(1).normal(size=(9, 2))),
        jnp.linspace(0.0, 1.0, 11),
    )


def _quasi(rig):
    del rig

    def f(t, v):
        curve = jaxik.fit_quasi_interpolant(t, v, 6)
        return curve, curve(t)

    return f, _bspline_data()


def _multilevel(rig):
    del rig
    t, v = _bspline_data()
    # a tolerance met at the second level of three: the third is the stop's
    tol = float(jaxik.fit_multilevel(t, v, 2, levels=3, tol=0.0).residuals[1]) * 1.01

    def f(t, v):
        curves = jaxik.fit_multilevel(t, v, 2, levels=3, tol=tol)
        return curves, curves(t)

    return f, (t, v)


def _pose_case(rig):
    pose = _pose(rig, (2,))
    return (lambda r, q: jaxik.Pose(r, q)), (pose.root_position, pose.rotations)


def _motion_case(rig):
    m = _motion(rig, 6)
    return (lambda pose: jaxik.Motion(pose, 24.0)), (m.pose,)


def _transforms(rig):
    pose = _pose(rig, (2,))
    return (lambda q, p: jaxik.Transforms(q, p)), (pose.rotations, pose.root_position[..., None, :])


def _skeleton(rig):
    return (
        lambda off: jaxik.Skeleton(rig.names, rig.parents, off),
        (jnp.asarray(rig.offsets),),
    )


def _position_target(rig):
    return (lambda p: jaxik.PositionTarget(rig.names[-1], p)), (jnp.array([0.2, 0.5, 0.1]),)


def _orientation_target(rig):
    q = quat.normalize(jnp.array([0.9, 0.1, 0.3, -0.2]))
    return (lambda q: jaxik.OrientationTarget(rig.names[-1], q)), (q,)


def _problem(rig):
    def f(p, w):
        return jaxik.Problem(rig, [jaxik.PositionTarget(rig.names[-1], p)], rest_weight=w)

    return f, (jnp.array([0.2, 0.5, 0.1]), jnp.asarray(0.1))


def _solve(rig):
    def f(p, pose0):
        problem = jaxik.Problem(rig, [jaxik.PositionTarget(rig.names[-1], p)])
        return jaxik.solve(problem, pose0, max_steps=10).pose

    return f, (jnp.array([0.3, 0.6, 0.1]), _pose(rig, seed=5))


def _solve_clip(rig):
    def f(p, motion):
        problem = jaxik.Problem(rig, [jaxik.PositionTarget(rig.names[-1], p)])
        return jaxik.solve_clip(problem, motion, max_steps=10).pose

    return f, (jnp.array([0.3, 0.6, 0.1]), _motion(rig, 3).pose)


def _solve_limb(rig):
    def f(pose, target):
        return jaxik.solve_limb(rig, pose, rig.names[1:4], target)

    return f, (_pose(rig, seed=6), jnp.array([0.1, 0.45, 0.2]))


def _skin(rig):
    mesh = jaxik.capsules(rig, sections=4, rings=1)
    return (lambda pose: jaxik.skin(rig, mesh, pose)), (_pose(rig, (2,)),)


def _mesh(rig):
    mesh = jaxik.capsules(rig, sections=4, rings=1)
    blocks = plan_blocks(mesh.influences, mesh.weights, len(mesh.bones), size=8)

    def f(vertices, weights):
        # normals from the traced vertices; the layout, a plan made from values, given
        return jaxik.Mesh(
            vertices,
            mesh.faces,
            mesh.influences,
            weights,
            mesh.bones,
            mesh.inverse_bind,
            blocks=blocks,
        )

    return f, (mesh.vertices, mesh.weights)


def _character(rig):
    def f(pose):
        return jaxik.Character(rig, animations=jaxik.Motion(pose, 24.0), up_axis=1, unit=1.0)

    return f, (_motion(rig, 4).pose,)


def _layer(rig):
    rng = np.random.default_rng(2)
    dof = 3 + 3 * rig.num_bones
    points = [jnp.asarray(rng.normal(size=(cells + 3, dof)) * 0.01) for cells in (2, 4)]

    def f(points, motion):
        levels = tuple(jaxik.BSpline(cp, 0.0, 23.0) for cp in points)
        layer = jaxik.DisplacementLayer(levels, tuple(rig.names), 24, 24.0)
        return layer, jaxik.apply_layers(jaxik.Motion(motion, 24.0), [layer], rig).pose

    return f, (points, _motion(rig).pose)


CASES = {
    "fk": _fk_case(jaxik.fk),
    "fk_pose": _fk_case(jaxik.fk_pose, ()),
    "fk_serial": _fk_case(jaxik.fk_serial),
    "fk_matrices": _fk_case(jaxik.fk_matrices),
    "world_positions": _fk_case(jaxik.world_positions),
    "compose_pose": _compose,
    "BSpline": _bspline,
    "fit_quasi_interpolant": _quasi,
    "fit_multilevel+MultilevelBSpline (with a tolerance)": _multilevel,
    "Pose": _pose_case,
    "Motion": _motion_case,
    "Transforms": _transforms,
    "Skeleton": _skeleton,
    "PositionTarget": _position_target,
    "OrientationTarget": _orientation_target,
    "Problem": _problem,
    "solve": _solve,
    "solve_clip": _solve_clip,
    "solve_limb": _solve_limb,
    "skin": _skin,
    "Mesh": _mesh,
    "Character": _character,
    "DisplacementLayer+apply_layers": _layer,
}


def test_every_public_name_is_accounted_for():
    covered = {
        name.split(".")[0]
        for key in (*CASES, *NEEDS_VALUES)
        for name in key.split(" ")[0].split("+")
    }
    covered |= set(NO_ARRAYS)
    assert set(jaxik.__all__) == covered, (
        f"not covered: {sorted(set(jaxik.__all__) - covered)}; "
        f"listed but not public: {sorted(covered - set(jaxik.__all__))}"
    )


def _split(tree):
    arrays, rest = eqx.partition(tree, eqx.is_array)
    return jax.tree.structure(arrays), jax.tree.leaves(arrays), rest


@pytest.mark.parametrize("name", sorted(CASES))
def test_traced_equals_untraced(name, rig):
    f, args = CASES[name](rig)
    eager = f(*args)
    traced = eqx.filter_jit(f)(*args)
    s_eager, l_eager, r_eager = _split(eager)
    s_traced, l_traced, r_traced = _split(traced)
    assert s_eager == s_traced, f"{name}: structure {s_eager} eagerly, {s_traced} under jit"
    assert eqx.tree_equal(r_eager, r_traced), f"{name}: the non-array parts differ"
    for a, b in zip(l_eager, l_traced, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape and a.dtype == b.dtype, (name, a.shape, b.shape, a.dtype)
        scale = max(1.0, float(np.max(np.abs(a), initial=0.0)))
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-9 * scale, err_msg=name)


# Names whose answer is made from data (a decision, a variable-length list): under jit they
# say what to do instead. name -> builder(rig) returning (function, arrays, words the message
# must hold); each also runs eagerly, so the refusal is the trace's alone.
def _contacts(rig):
    return (
        (lambda pose: jaxik.detect_contacts(rig, jaxik.Motion(pose, 24.0), [rig.names[-1]])),
        (_motion(rig).pose,),
        "pass the Pins in",
    )


def _up(rig):
    return (
        (lambda pose: jaxik.estimate_up(rig, jaxik.Motion(pose, 24.0))),
        (_motion(rig).pose,),
        "pass the Up",
    )


def _root(rig):
    return (
        (lambda pose: jaxik.moving_root(rig, jaxik.Motion(pose, 24.0))),
        (_motion(rig).pose,),
        "give root=",
    )


def _root_frame(rig):
    static, _ = with_static_root(rig, _motion(rig, 2))

    def f(offsets):
        sk = jaxik.Skeleton(static.names, static.parents, offsets, static.rest_rotations)
        return jaxik.RootFrame.make(sk, None, 1)

    return f, (jnp.asarray(static.offsets),), "make the RootFrame outside"


def _capsules(rig):
    def f(offsets):
        return jaxik.capsules(jaxik.Skeleton(rig.names, rig.parents, offsets))

    return f, (jnp.asarray(rig.offsets),), "build the mesh outside"


def _keyframes(rig):
    return (
        (lambda pose: jaxik.Keyframes.from_motion(rig, jaxik.Motion(pose, 24.0))),
        (_motion(rig).pose,),
        "make the keys outside",
    )


def _trimmed(rig):
    del rig
    t, v = _bspline_data()
    return (
        (lambda t, v: jaxik.fit_multilevel(t, v, 2, levels=3, tol=0.0).trimmed()),
        (t, v),
        "under jit",
    )


def _mesh_layout(rig):
    mesh = jaxik.capsules(rig, sections=4, rings=1)

    def f(weights):
        return jaxik.Mesh(
            mesh.vertices, mesh.faces, mesh.influences, weights, mesh.bones, mesh.inverse_bind
        )

    return f, (mesh.weights,), "pass blocks="


def _edit(rig):
    still = _motion(rig, 24)

    def f(p, q):
        reach = jaxik.Reach(rig.names[-1], 12, p)
        pin = jaxik.Pin(rig.names[2], (0, 4), q)
        return jaxik.edit(rig, still, [reach, pin]).motion

    # eagerly it runs (and differentiates: tests/test_editing.py); not repeated here, where
    # only the refusal under jit is the point, which comes before anything compiles
    return f, (jnp.array([0.1, 0.5, 0.2]), jnp.array([0.0, 0.6, 0.0])), "outside jax.jit", False


NEEDS_VALUES = {
    "edit+Reach+Pin": _edit,
    "detect_contacts": _contacts,
    "estimate_up": _up,
    "moving_root": _root,
    "RootFrame": _root_frame,
    "capsules": _capsules,
    "Keyframes": _keyframes,
    "MultilevelBSpline.trimmed": _trimmed,
    "Mesh layout": _mesh_layout,
}


@pytest.mark.parametrize("name", sorted(NEEDS_VALUES))
def test_a_decision_from_values_says_so_under_jit(name, rig):
    f, args, words, *eager = NEEDS_VALUES[name](rig)
    if eager != [False]:
        f(*args)  # eagerly it answers
    with pytest.raises(ValueError, match="traced here|under jit|outside jax.jit") as err:
        eqx.filter_jit(f)(*args)
    assert words in str(err.value), str(err.value)


def test_whole_body_hinges_are_the_same_traced_on_a_z_up_rig():
    """The hinges a WholeBody derives from the rest pose when the skeleton is traced (its
    offsets being fitted) equal the host's guess, on a rig standing along Z: the up axis is
    decided by the same rule inside the graph."""
    from jaxik.examples import humanoid
    from jaxik.solvers import guess_limbs

    # internal: the traced derivation and the chain lookup WholeBody uses
    from jaxik.solvers._wholebody import _default_hinges, limb_chain

    sk = humanoid("cmu")
    turn = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # Y up -> Z up
    zup = jaxik.Skeleton(sk.names, sk.parents, np.asarray(sk.offsets) @ turn.T)
    assert zup.up_axis() == 2
    limbs = guess_limbs(zup)
    chains = {name: limb_chain(zup, chain) for name, chain in limbs.limbs().items()}

    def traced(offsets):
        return _default_hinges(jaxik.Skeleton(zup.names, zup.parents, offsets), chains)

    got = jax.jit(traced)(jnp.asarray(zup.offsets))
    for name in chains:
        np.testing.assert_allclose(np.asarray(got[name]), limbs.hinge(name), atol=1e-12)
