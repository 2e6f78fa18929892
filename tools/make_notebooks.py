"""Write the motion-editing and differentiable-fitting notebooks (run from the repo root)."""

from __future__ import annotations

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

FIND_DATA = '''\
import os
from pathlib import Path

def find_shared(name):
    """A file in shared/data (env JAXIK_SHARED_DATA, or a shared/ folder above the cwd)."""
    roots = [Path(os.environ["JAXIK_SHARED_DATA"])] if "JAXIK_SHARED_DATA" in os.environ else []
    roots += [p / "shared" / "data" for p in [Path.cwd(), *Path.cwd().parents]]
    for r in roots:
        if (r / name).exists():
            return r / name
    return None
'''


def motion_editing():
    cells = [
        new_markdown_cell(
            "# Motion editing with hierarchical displacement maps\n\n"
            "The paper's editing (Ju & Im 2008, ch. 3; Lee & Shin 1999): make the right hand "
            "reach a point at one frame while both feet stay planted on their detected contacts. "
            "Each level solves IK at every constrained frame, fits the displacement with one "
            "more cubic B-spline level (twice the cells of the last), and adds it to the motion. "
            "Runs on `cmu_01_01.bvh` when the shared data is present, on the built-in walk "
            "otherwise."
        ),
        new_code_cell(
            FIND_DATA
            + '''
import time
import jax
import numpy as np
import matplotlib.pyplot as plt
from jaxik import fk
from jaxik.examples import default_character
from jaxik.editing import Reach, detect_contacts, edit
from jaxik.io import load_bvh
from jaxik.demo import reach_target

path = find_shared("bvh/cmu_01_01.bvh")
if path is not None:
    skeleton, motion = load_bvh(path)
    motion = motion[:600]
    hand, feet = "RightHand", ["LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase"]
else:
    walker = default_character(150, 30.0)
    skeleton, motion = walker.skeleton, walker.motion
    hand, feet = "RightHand", ["LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase"]
from jaxik.ground import estimate_up
up = estimate_up(skeleton, motion)  # from the motion, not the rest pose
print(motion.num_frames, "frames,", skeleton.num_bones, "bones; up", up.describe(), "height", round(up.height, 2))'''
        ),
        new_code_cell(
            '''frame = motion.num_frames // 2
target = reach_target(skeleton, motion, hand, frame)
pins = detect_contacts(skeleton, motion, feet)
print(len(pins), "foot contacts:", [(p.bone, p.frames) for p in pins][:6], "...")
t = time.perf_counter()
result = edit(skeleton, motion, [Reach(hand, frame, tuple(target)), *pins])
print(f"edit took {time.perf_counter() - t:.2f} s (first call includes compilation)")
print(result.report.table())
print(result.report.constraint_table().splitlines()[2])  # the reach; every pin follows
print(result.report.summary())'''
        ),
        new_markdown_cell("## Constraint error level by level"),
        new_code_cell(
            '''rep = result.report
errs = [rep.initial_max_error] + [lv.max_error for lv in rep.levels]
fig, ax = plt.subplots(figsize=(6, 3.5))
ax.semilogy(range(-1, len(rep.levels)), errs, "o-", label="max constraint error")
ax.semilogy(range(len(rep.levels)), [lv.mean_error for lv in rep.levels], "s--", label="mean")
ax.axhline(rep.tol, color="k", lw=0.8, ls=":", label="tolerance")
ax.set_xlabel("level (-1 = before editing)")
ax.set_ylabel("error (skeleton units)")
ax.legend()
assert all(b <= a * (1 + 1e-6) for a, b in zip(errs[1:], errs[2:])), "error grew"'''
        ),
        new_markdown_cell(
            "## Displacement by level and the edited joint angles\n\n"
            "Coarse levels carry the broad motion of the reach; finer ones correct what is left "
            "near the constrained frames. Outside the reach and its ease (0.5 s each side, shaded) "
            "the displacement is exactly zero."
        ),
        new_code_cell(
            '''from jaxik.viz import plot_edit_curves
hi = skeleton.index(hand)
chain = [skeleton.parents[skeleton.parents[hi]], skeleton.parents[hi]]
window = (frame - motion.fps, frame + motion.fps)
plot_edit_curves(skeleton, motion, result.motion, result, chain, frame, window=window)'''
        ),
        new_code_cell(
            '''before = np.asarray(jax.jit(fk)(skeleton, motion.pose).positions)
after = np.asarray(jax.jit(fk)(skeleton, result.motion.pose).positions)
fig, ax = plt.subplots(1, 2, figsize=(11, 3.5))
ax[0].plot(before[:, hi, up.axis], label="original")
ax[0].plot(after[:, hi, up.axis], label="edited")
ax[0].axvline(frame, color="k", ls=":")
ax[0].set_title(f"{hand} height")
ax[0].legend()
for f in feet[::2]:
    b = skeleton.index(f)
    ax[1].plot(np.linalg.norm(after[:, b] - before[:, b], axis=-1), label=f)
ax[1].set_title("foot drift from the original (pinned during contact)")
ax[1].legend()
print("reach error", np.linalg.norm(after[frame, hi] - target))'''
        ),
        new_code_cell(
            '''from jaxik import viz
step = int(motion.fps // 4)
marker = viz.Marker(tuple(target), label="target")
viz.render_frames(skeleton, [motion, result.motion], [frame - 2 * step, frame, frame + 2 * step], labels=["original", "edited"], markers=[marker])'''
        ),
    ]
    return new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}})


def differentiable_fitting():
    cells = [
        new_markdown_cell(
            "# Differentiable motion fitting\n\n"
            "Fit a motion to observed marker trajectories by gradient descent through `jaxik.fk`: "
            "the unknowns are the B-spline control points of a displacement map (root translation "
            "and a rotation vector per bone) and the skeleton's bone lengths (one scale per bone). "
            "The markers come from a hidden 'true' skeleton with other proportions and a hidden "
            "displacement, plus noise, so the recovered lengths can be compared with the true ones."
        ),
        new_code_cell(
            '''import time
import jax
import jax.numpy as jnp
import numpy as np
import matplotlib.pyplot as plt
from jaxik import Pose, Skeleton, fk, quat
from jaxik.bspline import BSpline
from jaxik.editing import evaluate_displacement
from jaxik.examples import default_character

jax.config.update("jax_enable_x64", True)
walker = default_character(90, 30.0)
skeleton, motion = walker.skeleton, walker.motion
n, nb = motion.num_frames, skeleton.num_bones
frames = jnp.arange(n, dtype=jnp.float64)
rng = np.random.default_rng(0)

# the hidden truth: longer legs, shorter arms, and a smooth displacement on a few bones
true_scale = np.ones(nb)
for name, s in [("LeftLeg", 1.12), ("RightLeg", 1.12), ("LeftFoot", 1.08), ("RightFoot", 1.08),
                ("LeftForeArm", 0.9), ("RightForeArm", 0.9), ("LeftHand", 0.88), ("RightHand", 0.88),
                ("Spine1", 1.1), ("Spine2", 1.1)]:
    true_scale[skeleton.index(name)] = s
cells = 6
true_cp = np.zeros((cells + 3, 3 + 3 * nb))
for name in ["Spine1", "LeftArm", "RightArm", "Neck"]:
    b = skeleton.index(name)
    true_cp[:, 3 + 3 * b: 6 + 3 * b] = rng.normal(size=(cells + 3, 3)) * 0.12
# optical markers at every joint centre and End Site (a dense marker set)
markers = list(range(nb))

def positions(cp, log_scale):
    root, rot = evaluate_displacement(BSpline(cp, 0.0, float(n - 1)), frames)
    sk = Skeleton(skeleton.names, skeleton.parents, skeleton.offsets * jnp.exp(log_scale)[:, None])
    pose = Pose(motion.pose.root_position + root, quat.multiply(motion.pose.rotations, quat.exp(rot)))
    return fk(sk, pose).positions[:, markers]

observed = positions(jnp.asarray(true_cp), jnp.log(jnp.asarray(true_scale)))
observed = observed + rng.normal(size=observed.shape) * 0.002   # 2 mm marker noise
print(observed.shape, "marker samples")'''
        ),
        new_markdown_cell(
            "Adam on the mean squared marker error (a few lines, so the notebook needs no extra "
            "package). Every bone with a non-zero offset has markers at both its ends, so its "
            "length is observable; the root has no length."
        ),
        new_code_cell(
            '''def loss(params):
    cp, log_scale = params
    return jnp.mean(jnp.sum((positions(cp, log_scale) - observed) ** 2, -1))

@jax.jit
def adam_step(params, m, v, k, lr=0.01, b1=0.9, b2=0.999):
    value, g = jax.value_and_grad(loss)(params)
    m = jax.tree.map(lambda m, g: b1 * m + (1 - b1) * g, m, g)
    v = jax.tree.map(lambda v, g: b2 * v + (1 - b2) * g * g, v, g)
    upd = jax.tree.map(lambda m, v: lr * (m / (1 - b1 ** k)) / (jnp.sqrt(v / (1 - b2 ** k)) + 1e-12), m, v)
    return jax.tree.map(lambda p, u: p - u, params, upd), m, v, value

params = (jnp.zeros_like(jnp.asarray(true_cp)), jnp.zeros(nb))
m = jax.tree.map(jnp.zeros_like, params)
v = jax.tree.map(jnp.zeros_like, params)
history = []
t = time.perf_counter()
for k in range(1, 1001):
    params, m, v, value = adam_step(params, m, v, k)
    history.append(float(value))
print(f"{len(history)} steps in {time.perf_counter() - t:.1f} s, loss {history[0]:.3g} -> {history[-1]:.3g}")
assert history[-1] < 1e-2 * history[0]'''
        ),
        new_code_cell(
            '''seen = [b for b in range(1, nb) if np.linalg.norm(np.asarray(skeleton.offsets[b])) > 0]
rec = np.exp(np.asarray(params[1]))
fig, ax = plt.subplots(1, 2, figsize=(12, 3.8))
ax[0].semilogy(history)
ax[0].set_xlabel("Adam step")
ax[0].set_ylabel("mean squared marker error (m^2)")
ax[0].set_title("loss")
x = np.arange(len(seen))
ax[1].bar(x - 0.2, true_scale[seen], 0.4, label="true")
ax[1].bar(x + 0.2, rec[seen], 0.4, label="recovered")
ax[1].set_xticks(x, [skeleton.names[b] for b in seen], rotation=75, fontsize=7)
ax[1].set_ylim(0.8, 1.2)
ax[1].set_ylabel("bone length scale")
ax[1].legend()
fig.tight_layout()
err = np.abs(rec[seen] - true_scale[seen])
print("bone-length scale error: median", np.median(err), "max", err.max())
assert err.max() < 0.02'''
        ),
    ]
    return new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}})


if __name__ == "__main__":
    nbformat.write(motion_editing(), "notebooks/motion_editing.ipynb")
    nbformat.write(differentiable_fitting(), "notebooks/differentiable_motion_fitting.ipynb")
