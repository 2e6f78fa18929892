"""A mid-clip reach on real clips (CMU through cgspeed, Rokoko's folded rest pose; the short
clip is test_editing_real_more's) and on the built-in walk with its rest pose laid on the
floor: the reach holds, frames a second away are bit-identical, the root stays smooth; and
a reach of the built-in walk held over a range with its ease."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import rest_on_the_floor
from jaxik.demo import reach_target
from jaxik.editing import Reach, detect_contacts, edit
from jaxik.examples import default_character
from realclips import (  # the two tests run here on this module's `case` fixture
    check_reach_holds_and_stays_local,
    check_root_stays_smooth,
    np_fk,
    reach_edit,
    test_mid_clip_reach_holds_and_stays_local,  # noqa: F401
    test_root_stays_smooth_inside_the_edit,  # noqa: F401
)

CASES = [
    ("cmu_cgspeed_walk_crlf.bvh", None),
    ("rokoko_jesse_dance.bvh", None),
]


@pytest.fixture(scope="module", params=CASES, ids=[f"{n}-{f or 'all'}" for n, f in CASES])
def case(request):
    return reach_edit(*request.param)


@pytest.mark.slow
def test_the_same_edit_on_a_lying_rest_pose():
    case = reach_edit("builtin", None)
    check_reach_holds_and_stays_local(case)
    check_root_stays_smooth(case)
    sk, m, hand, f, target, pins, result = case
    lying, same = rest_on_the_floor(sk, m)
    pins2 = detect_contacts(lying, same)
    assert pins2 == pins
    again = edit(lying, same, [Reach(hand, f, tuple(target)), *pins2])
    assert again.report.converged
    np.testing.assert_allclose(
        np_fk(lying, again.motion), np_fk(sk, result.motion), atol=1e-6 * result.report.height
    )
    assert again.report.unchanged_frames == result.report.unchanged_frames


def test_reach_held_over_a_range_with_its_ease():
    """Held over frames 70-80 with a 10-frame ease: the same 29 solved frames as the built-in
    walk's one-frame reach with the default ease (the test above), so the compiled IK and fit
    are shared."""
    c = default_character(150, 30.0)
    sk, m = c.skeleton, c.motion
    before = np_fk(sk, m)
    hand = sk.index("RightHand")
    target = reach_target(sk, m, "RightHand", 75)
    reach = Reach("RightHand", (70, 81), tuple(target), ease=10)
    result = edit(sk, m, [reach, *detect_contacts(sk, m)])
    after = np_fk(sk, result.motion)
    assert result.report.converged
    assert np.linalg.norm(after[70:81, hand] - target, axis=-1).max() <= result.report.tol
    changed = np.flatnonzero(np.abs(after - before).max(axis=(1, 2)) > 0)
    assert changed.min() > 70 - 10 and changed.max() < 80 + 10
    # inside the ease the hand is on its way: between where it was and the target
    d_before = np.linalg.norm(before[65, hand] - target)
    assert 2 * result.report.tol < np.linalg.norm(after[65, hand] - target) < d_before
