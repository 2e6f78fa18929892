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
            "Adam (optax) on the mean squared marker error, its learning rate warmed up over "
            "the first 50 steps and then decayed along a cosine. Every bone with a non-zero "
            "offset has markers at both its ends, so its length is observable; the root has no "
            "length."
        ),
        new_code_cell(
            '''import optax

def loss(params):
    cp, log_scale = params
    return jnp.mean(jnp.sum((positions(cp, log_scale) - observed) ** 2, -1))

steps = 1000
schedule = optax.warmup_cosine_decay_schedule(0.0, 0.02, 50, steps, end_value=2e-4)
optimiser = optax.adam(schedule)

@jax.jit
def step(params, state):
    value, grads = jax.value_and_grad(loss)(params)
    updates, state = optimiser.update(grads, state, params)
    return optax.apply_updates(params, updates), state, value

params = (jnp.zeros_like(jnp.asarray(true_cp)), jnp.zeros(nb))
state = optimiser.init(params)
history = []
t = time.perf_counter()
for _ in range(steps):
    params, state, value = step(params, state)
    history.append(float(value))
print(f"{len(history)} steps in {time.perf_counter() - t:.1f} s, loss {history[0]:.3g} -> {history[-1]:.3g}")
assert history[-1] < 1e-2 * history[0]'''
        ),
        new_code_cell(
            '''seen = [b for b in range(1, nb) if np.linalg.norm(np.asarray(skeleton.offsets[b])) > 0]
rec = np.exp(np.asarray(params[1]))
fig, ax = plt.subplots(1, 2, figsize=(12, 3.8))
ax[0].semilogy(history)
ax[0].set_xlabel("optax Adam step")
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


def keypoint_fitting():
    cells = [
        new_markdown_cell(
            "# Bone lengths and motion from noisy 3-D keypoints\n\n"
            "A performer with other proportions than the rig is seen as noisy 3-D keypoints "
            "(one per joint, 1 cm noise, as a multi-camera pose estimator gives them). We fit "
            "the rig's bone lengths and its motion to them: IK gives the start (every frame "
            "solved with `solve_clip`, the template's lengths), then Adam (optax) runs on the "
            "keypoint error with gradients through `jaxik.fk` with respect to every bone length, "
            "the root path and every rotation; the legs' lengths are then fitted once more "
            "with gradients through the closed-form limb IK. `jaxik batch ik` (its Python entry, "
            "`jaxik.batch.fit_clip`) fits the motion alone on the rig as it is: the comparison "
            "shows what fitting the lengths buys."
        ),
        new_code_cell(
            '''import time
import jax
import jax.numpy as jnp
import numpy as np
import matplotlib.pyplot as plt
import optax
from jaxik import Pose, Skeleton, fk, quat
from jaxik.batch import Trajectories, fit_clip
from jaxik.examples import default_character
from jaxik.solvers import LevenbergMarquardt, PositionTarget, Problem, solve_clip

jax.config.update("jax_enable_x64", True)
walker = default_character(60, 30.0)
template, motion = walker.skeleton, walker.motion
n, nb = motion.num_frames, template.num_bones
rng = np.random.default_rng(1)

# the hidden performer: every bone up to +-12 % off the template
true_scale = np.clip(np.exp(rng.normal(size=nb) * 0.06), 0.88, 1.12)
true_scale[0] = 1.0
performer = Skeleton(template.names, template.parents, template.offsets * true_scale[:, None])
truth = fk(performer, motion.pose).positions
keypoints = np.asarray(truth) + rng.normal(size=truth.shape) * 0.01  # 1 cm noise
print(keypoints.shape, "keypoints (frames, joints, xyz), in metres")'''
        ),
        new_markdown_cell(
            "## The start: IK on the template\n\n"
            "Every frame from the rest pose, a `PositionTarget` per keypoint, one `solve_clip` "
            "call. With the template's lengths the keypoints cannot all be met: the residual "
            "is the length mismatch plus the noise."
        ),
        new_code_cell(
            '''rest = Pose(jnp.zeros((n, 3)), jnp.broadcast_to(template.rest_rotations, (n, nb, 4)))
problem = Problem(template, [PositionTarget(b, keypoints[:, b]) for b in range(nb)])
t = time.perf_counter()
start = solve_clip(problem, rest, LevenbergMarquardt(), max_steps=50)
print(f"IK start: {time.perf_counter() - t:.1f} s (with compilation)")

def rms(positions, reference=keypoints):
    return float(np.sqrt(np.mean(np.sum((np.asarray(positions) - np.asarray(reference)) ** 2, -1))))

print(f"IK start: keypoint RMS error {100 * rms(fk(template, start.pose).positions):.2f} cm")'''
        ),
        new_markdown_cell(
            "## Lengths and motion together, by gradients through FK\n\n"
            "The unknowns: a log-scale per bone, the root path and a rotation vector per bone and "
            "frame (a displacement of the IK start). Adam with a warm-up and a cosine decay."
        ),
        new_code_cell(
            '''base = start.pose

def fitted(params):
    log_scale, root, v = params
    skeleton = Skeleton(template.names, template.parents, template.offsets * jnp.exp(log_scale)[:, None])
    pose = Pose(base.root_position + root, quat.multiply(base.rotations, quat.exp(v)))
    return skeleton, pose

def loss(params):
    skeleton, pose = fitted(params)
    return jnp.mean(jnp.sum((fk(skeleton, pose).positions - keypoints) ** 2, -1))

steps = 600
optimiser = optax.adam(optax.warmup_cosine_decay_schedule(0.0, 0.01, 30, steps, end_value=1e-4))

@jax.jit
def step(params, state):
    value, grads = jax.value_and_grad(loss)(params)
    updates, state = optimiser.update(grads, state, params)
    return optax.apply_updates(params, updates), state, value

params = (jnp.zeros(nb), jnp.zeros((n, 3)), jnp.zeros((n, nb, 3)))
state = optimiser.init(params)
history = []
t = time.perf_counter()
for _ in range(steps):
    params, state, value = step(params, state)
    history.append(float(value))
print(f"{steps} Adam steps in {time.perf_counter() - t:.1f} s")
skeleton, pose = fitted(params)
print(f"joint fit: keypoint RMS error {100 * rms(fk(skeleton, pose).positions):.2f} cm")
seen = [b for b in range(1, nb) if np.linalg.norm(np.asarray(template.offsets[b])) > 0]
scale = np.exp(np.asarray(params[0]))
lengths = np.linalg.norm(np.asarray(template.offsets), axis=-1)
err = 1000 * np.abs(scale - true_scale)[seen] * lengths[seen]  # mm
start_err = 1000 * np.abs(1.0 - true_scale)[seen] * lengths[seen]
print(f"bone-length error: template median {np.median(start_err):.1f} mm, max {start_err.max():.1f} mm")
print(f"bone-length error: fitted   median {np.median(err):.1f} mm, max {err.max():.1f} mm")
assert err.max() < 0.25 * start_err.max()'''
        ),
        new_markdown_cell(
            "## The legs' lengths by gradients through IK\n\n"
            "The same lengths another way: for given thigh and shin lengths, the closed-form "
            "limb solve (`solve_limb`) puts each foot exactly on its keypoint, and the knee "
            "it gives is compared with the knee's keypoint. The gradient of that error with "
            "respect to the lengths goes through the IK itself. The rest of the body is the "
            "joint fit's; the legs start from the template's lengths."
        ),
        new_code_cell(
            '''from jaxik.solvers import solve_limb

legs = [("LeftUpLeg", "LeftLeg", "LeftFoot"), ("RightUpLeg", "RightLeg", "RightFoot")]
knees = np.array([template.index(leg[1]) for leg in legs])
feet = np.array([template.index(leg[2]) for leg in legs])
leg_bones = np.concatenate([knees, feet])  # their offsets are the thigh and shin lengths
base = np.asarray(skeleton.offsets).copy()
base[leg_bones] = np.asarray(template.offsets)[leg_bones]

def with_legs(log_leg):
    factor = jnp.ones(nb).at[leg_bones].set(jnp.exp(log_leg))
    return Skeleton(template.names, template.parents, jnp.asarray(base) * factor[:, None])

def knee_error(log_leg):
    sk = with_legs(log_leg)

    def one(p, kp):
        for leg, foot in zip(legs, feet):
            p, _ = solve_limb(sk, p, leg, kp[foot])  # the foot on its keypoint, in closed form
        return jnp.sum((fk(sk, p).positions[knees] - kp[knees]) ** 2)

    return jnp.mean(jax.vmap(one)(pose, jnp.asarray(keypoints)))

value_and_grad = jax.jit(jax.value_and_grad(knee_error))
zero = jnp.zeros(len(leg_bones))
_, g = value_and_grad(zero)
h, e = 1e-6, np.eye(len(leg_bones))
fd = np.array([(value_and_grad(zero + h * d)[0] - value_and_grad(zero - h * d)[0]) / (2 * h) for d in e])
print(f"gradient through the IK against central differences: largest difference {np.abs(np.asarray(g) - fd).max():.1e} of {np.abs(fd).max():.1e}")
assert np.allclose(g, fd, rtol=1e-5, atol=1e-9 * np.abs(fd).max())

leg_optimiser = optax.adam(0.01)
log_leg, leg_state = zero, leg_optimiser.init(zero)
for _ in range(200):
    value, g = value_and_grad(log_leg)
    updates, leg_state = leg_optimiser.update(g, leg_state, log_leg)
    log_leg = optax.apply_updates(log_leg, updates)
true_len = lengths[leg_bones] * true_scale[leg_bones]
for name, got in [
    ("template", lengths[leg_bones]),
    ("joint fit (FK gradients)", lengths[leg_bones] * scale[leg_bones]),
    ("through the leg IK", lengths[leg_bones] * np.exp(np.asarray(log_leg))),
]:
    print(f"thigh and shin lengths, {name:25s} worst error {1000 * np.abs(got - true_len).max():5.1f} mm")
assert np.abs(lengths[leg_bones] * np.exp(np.asarray(log_leg)) - true_len).max() < 0.5 * np.abs(lengths[leg_bones] - true_len).max()'''
        ),
        new_markdown_cell(
            "## Against `jaxik batch ik`\n\n"
            "`fit_clip` is what `jaxik batch ik` runs on each file: a closed-form start and "
            "`solve_clip` in windows, on the rig's own lengths. On the template it leaves the "
            "length mismatch in the residual; on the fitted skeleton it comes down to the "
            "noise, as the joint fit does."
        ),
        new_code_cell(
            '''names = template.names
on_template = fit_clip(template, Trajectories(names, keypoints, 30.0))
on_fitted = fit_clip(skeleton, Trajectories(names, keypoints, 30.0))
rows = [
    ("batch ik, template lengths", fk(template, on_template.motion.pose).positions),
    ("batch ik, fitted lengths", fk(skeleton, on_fitted.motion.pose).positions),
    ("joint fit (FK gradients)", fk(skeleton, pose).positions),
]
print(f"{'':28s} RMS to keypoints  to the true joints (the noise: {100 * rms(truth):.2f} cm)")
for name, p in rows:
    print(f"{name:28s} {100 * rms(p):8.2f} cm {100 * rms(p, truth):12.2f} cm")
to_truth = [rms(p, truth) for _, p in rows]
assert to_truth[1] < 0.9 * to_truth[0] and to_truth[2] < 0.9 * to_truth[0]'''
        ),
        new_code_cell(
            '''fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
ax[0].semilogy(history)
ax[0].set_xlabel("optax Adam step")
ax[0].set_ylabel("mean squared keypoint error (m$^2$)")
ax[0].set_title("joint fit")
x = np.arange(len(seen))
ax[1].bar(x - 0.2, true_scale[seen], 0.4, label="performer")
ax[1].bar(x + 0.2, scale[seen], 0.4, label="fitted")
ax[1].axhline(1.0, color="k", lw=0.6)
ax[1].set_xticks(x, [names[b] for b in seen], rotation=80, fontsize=6)
ax[1].set_ylim(0.8, 1.2)
ax[1].set_ylabel("bone length / template")
ax[1].legend(fontsize=8)
def per_frame(p):  # RMS distance to the true joints per frame, cm
    return 100 * np.sqrt(np.mean(np.sum((np.asarray(p) - np.asarray(truth)) ** 2, -1), -1))

ax[2].plot(per_frame(fk(template, on_template.motion.pose).positions), label="batch ik, template")
ax[2].plot(per_frame(fk(skeleton, on_fitted.motion.pose).positions), label="batch ik, fitted")
ax[2].plot(per_frame(fk(skeleton, pose).positions), "--", label="joint fit")
ax[2].set_xlabel("frame")
ax[2].set_ylabel("RMS to the true joints (cm)")
ax[2].legend(fontsize=8)
fig.tight_layout()'''
        ),
    ]
    return new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}})


if __name__ == "__main__":
    nbformat.write(motion_editing(), "notebooks/motion_editing.ipynb")
    nbformat.write(differentiable_fitting(), "notebooks/differentiable_motion_fitting.ipynb")
    nbformat.write(keypoint_fitting(), "notebooks/bone_lengths_from_keypoints.ipynb")
