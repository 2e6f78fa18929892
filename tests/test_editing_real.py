"""A mid-clip reach on real clips (CMU through cgspeed, Rokoko's folded rest pose, over
the whole clip and its first 150 frames) and on the built-in walk with its rest pose laid on
the floor: the reach holds, frames a second away are bit-identical, the root stays smooth."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import rest_on_the_floor
from jaxik.editing import Reach, detect_contacts, edit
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
    ("rokoko_jesse_dance.bvh", 150),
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
