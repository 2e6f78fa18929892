"""A mid-clip reach on more real clips (a Rigify rig in metres, a Z-up zombie over the whole
clip and its first 150 frames, CMU)."""

from __future__ import annotations

import pytest

from realclips import (  # the two tests run here on this module's `case` fixture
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
