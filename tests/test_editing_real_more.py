"""A mid-clip reach on more real clips (a Rigify rig in metres, a Z-up zombie over the whole
clip and its first 150 frames, CMU), reaches held over a range, and honest failures."""

from __future__ import annotations

import numpy as np
import pytest

from jaxik.demo import reach_target
from jaxik.editing import Reach, UnreachableError, detect_contacts, edit
from jaxik.examples import default_character
from jaxik.solvers import LevenbergMarquardt as LM
from realclips import (  # the two tests run here on this module's `case` fixture
    np_fk,
    reach_edit,
    test_mid_clip_reach_holds_and_stays_local,  # noqa: F401
    test_root_stays_smooth_inside_the_edit,  # noqa: F401
)

CASES = [
    ("bvhtools_test3_rigify_meters.bvh", None),
    ("fair1_zombie_zup.bvh", None),
    ("fair1_zombie_zup.bvh", 150),
    ("cmu_01_01.bvh", None),
]


@pytest.fixture(scope="module", params=CASES, ids=[f"{n}-{f or 'all'}" for n, f in CASES])
def case(request):
    return reach_edit(*request.param)


# ---------------------------------------------------------------------------------------------
# Windows, ease and honest failures


def test_reach_held_over_a_range_with_its_ease():
    """Held over frames 70-80 with a 10-frame ease: the same 29 solved frames as the built-in
    walk's one-frame reach with the default ease, so the compiled IK is shared."""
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


def test_unreachable_targets_are_named_before_solving():
    c = default_character(60, 30.0)
    sk, m = c.skeleton, c.motion
    pos = np_fk(sk, m)
    far = pos[30, 0] + [0.0, 0.5, 5.0]  # 5 m from the hips of a 1.7 m character
    with pytest.raises(
        UnreachableError, match=r"Reach RightHand@30: the target is 5\.\d* from the root"
    ) as e:
        edit(
            sk,
            m,
            [
                Reach("RightHand", 30, tuple(far)),
                Reach("LeftHand", 30, tuple(pos[30, sk.index("LeftHand")])),
            ],
        )
    assert [c.name for c in e.value.constraints] == ["Reach RightHand@30"]
    c = e.value.constraints[0]
    assert c.distance > c.limit and not c.reachable
    # without the check the edit runs, keeps the root within its cap and reports the failure
    result = edit(
        sk, m, [Reach("RightHand", 30, tuple(far))], check_reach=False, max_levels=3, solver=LM()
    )
    rep = result.report
    assert not rep.converged and [c.name for c in rep.failed] == ["Reach RightHand@30"]
    shift = np.linalg.norm(
        np.asarray(result.motion.pose.root_position - m.pose.root_position), axis=-1
    )
    assert shift.max() <= 1.05 * rep.max_root_shift
