"""`batch cleanup`'s leg solve after a contact ends, on shared clips: the foot's own motion
from where it was held is kept whole through the ease out (its heel's rise included), the
correction fading to zero; no contact end gets a jump the input does not have; and a knee
the input bends a little past straight, held where the root must be lowered, still meets its
plant (the zombie's left knee, bent backwards by up to 5 degrees while planted).

The references are computed here in numpy from FK of the input and of the cleaned motion."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_file
from jaxik.batch import cleanup_clip
from jaxik.io import load_bvh
from realclips import np_transforms

CLIPS = ("fair1_zombie_zup.bvh", "cmu_01_01.bvh")
EASE = 0.15  # seconds: `Cleanup`'s default ease


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x * x)


@pytest.fixture(scope="module", params=CLIPS)
def cleaned(request):
    sk, m = load_bvh(shared_file("bvh", request.param))
    if request.param.startswith("cmu_01_01"):
        m = m[900:1300]  # a walk with a foot that lifts off alone, its toe not held
    r = cleanup_clip(sk, m)
    before = np_transforms(sk, m.pose).positions
    after = np_transforms(sk, r.motion.pose).positions
    ease = max(3, int(round(EASE * m.fps)))
    return request.param, sk, m, r, before, after, ease


def _lone_lift_offs(sk, r, frames: int, ease: int):
    """Foot contacts `(bone, end)` whose ease out no other contact of the foot or its toes
    reaches (a contact's hold weighs on the frames up to an ease either side of it): the
    ease out of the foot's hold alone."""
    names = {c.bone for c in r.contacts}
    out = []
    for c in r.contacts:
        b = sk.index(c.bone)
        if sk.names[sk.parents[b]] in names or c.frames[1] + ease > frames:
            continue
        group = {c.bone, *(sk.names[k] for k in sk.children(b))}
        end = c.frames[1]
        if not any(
            x is not c
            and x.bone in group
            and x.frames[0] < end + 2 * ease
            and x.frames[1] + ease > end
            for x in r.contacts
        ):
            out.append((b, end))
    return out


def test_the_ease_out_keeps_the_foots_own_motion(cleaned):
    """Over the ease after a lone foot's contact ends, the foot is its input path plus the
    hold's offset at the contact's last frame, faded by the smoothstep: its own rise above
    where it was held is kept whole (the rule before scaled that motion by `1 - s^3`, 0.6-1
    cm off on these contacts)."""
    name, sk, m, r, before, after, ease = cleaned
    lifts = _lone_lift_offs(sk, r, m.num_frames, ease)
    assert lifts, name
    for bone, end in lifts:
        t = np.arange(end, end + ease)
        s = _smoothstep(1.0 - (t - (end - 1)) / ease)
        offset = after[end - 1, bone] - before[end - 1, bone]
        want = before[t, bone] + s[:, None] * offset
        miss = np.linalg.norm(after[t, bone] - want, axis=-1).max()
        assert miss < 1e-5 * r.height, (name, sk.names[bone], end, miss / r.height)
        # the rule before: the foot's motion from its last held frame scaled by 1 - s^3
        old = want + (s**3)[:, None] * (before[end - 1, bone] - before[t, bone])
        assert np.linalg.norm(old - want, axis=-1).max() > 1e-3 * r.height


def test_contact_ends_get_no_jump_and_plants_are_met(cleaned):
    """The acceleration the cleanup adds to a contact bone within an ease of a contact's end
    stays under the input's own largest there, and every contact bone is on its plant's
    point over its contact frames (to 1e-4 of the height; the zombie's left knee, bent
    backwards while planted, missed by 6e-4 when the root was lowered into the band where
    such a knee passes back through straight)."""
    name, sk, m, r, before, after, ease = cleaned
    n = m.num_frames
    near = np.zeros((sk.num_bones, n), bool)
    for c in r.contacts:
        near[sk.index(c.bone), max(0, c.frames[1] - ease) : c.frames[1] + ease] = True
    inner = near[:, 1:-1].T  # (frames - 2, bones), the frames a second difference has

    def largest(p):
        return np.linalg.norm(np.diff(p, 2, axis=0), axis=-1)[inner].max()

    assert largest(after - before) <= largest(before), name
    pins: dict[str, list] = {}
    for p in r.pins:
        pins.setdefault(p.bone, []).append(p)
    worst = 0.0
    for c in r.contacts:
        a, b = c.frames
        (pin,) = [p for p in pins[c.bone] if p.frames[0] <= a and b <= p.frames[1]]
        d = after[a:b, sk.index(c.bone)] - np.asarray(pin.position)
        worst = max(worst, float(np.linalg.norm(d, axis=-1).max()))
    assert worst < 1e-4 * r.height, (name, worst / r.height)
    assert r.converged
