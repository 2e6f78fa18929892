"""Toes on their own ground: `batch cleanup` holds a toe at its own ground level, so no held
bone goes below the floor the input stands on, on every shared walk and dance."""

from __future__ import annotations

import json

import numpy as np
import pytest

import jaxik
from conftest import shared_file
from jaxik.batch import cleanup_clip
from realclips import np_fk

CLIPS = ["cmu_cgspeed_walk_crlf.bvh", "fair1_zombie_zup.bvh", "rokoko_jesse_dance.bvh"]
SINK = 0.003  # of the standing height: 0.5 cm on a 1.7 m figure


@pytest.fixture(scope="module", params=CLIPS)
def cleaned(request):
    sk, m = jaxik.load_bvh(shared_file("bvh", request.param))
    r = cleanup_clip(sk, m)
    return request.param, sk, m, r, np_fk(sk, m), np_fk(sk, r.motion)


def test_no_contact_bone_goes_below_its_lowest_point_in_the_input(cleaned):
    name, sk, m, r, before, after = cleaned
    up, h = r.up_axis, r.height
    depth = 0.0
    for bone in sorted({sk.index(c.bone) for c in r.contacts}):
        depth = max(depth, before[:, bone, up].min() - after[:, bone, up].min())
    assert depth / h == pytest.approx(r.penetration, abs=1e-6), name
    assert r.penetration <= 1e-3, name


def test_a_held_toe_keeps_its_own_ground_level(cleaned):
    """Over every toe contact the toe's lowest point is within 0.3 % of a height of its own
    ground level (its 2nd-percentile height in the input), not the foot's level plus an
    offset averaged over the heel's rise."""
    name, sk, m, r, before, after = cleaned
    up, h = r.up_axis, r.height
    held = {p.bone for p in r.pins}
    toes = [
        c for c in r.contacts if c.bone in held and sk.names[sk.parents[sk.index(c.bone)]] in held
    ]
    assert toes, name
    for c in toes:
        b, (a, stop) = sk.index(c.bone), c.frames
        ground = np.percentile(before[:, b, up], 2)
        assert abs(after[a:stop, b, up].min() - ground) <= SINK * h, (name, c)


def test_the_index_reports_the_penetration(tmp_path):
    from jaxik.batch import Cleanup, run

    src = shared_file("bvh", "cmu_cgspeed_walk_crlf.bvh")
    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / "walk.bvh").write_bytes(src.read_bytes())
    run(Cleanup(), lib, tmp_path / "out")
    index = json.loads((tmp_path / "out" / "index.json").read_text())
    (clip,) = index["clips"] if "clips" in index else index.values()
    motions = clip["info"]["motions"] if "info" in clip else clip["motions"]
    assert motions[0]["penetration_heights"] <= 1e-3


def test_a_contact_ends_before_its_bone_rises_off_the_ground(cleaned):
    """A heel turning about its toe, a toe pushing off, are low and slow for a few frames
    more, but no longer planted: every contact's last frame is within a quarter of the
    height tolerance (0.005 heights) of the bone's lowest in the contact, on the input's
    FK computed here."""
    name, sk, m, r, before, after = cleaned
    up, h = r.up_axis, r.height
    for c in r.contacts:
        z = before[c.frames[0] : c.frames[1], sk.index(c.bone), up]
        assert z[-1] - z.min() <= 0.005 * h + 1e-9 * h, (name, c)


def test_the_heel_rises_as_the_input_does_while_its_toe_is_down():
    """Over each run of frames where the input's toe is low (within 0.02 heights of its
    ground level), the output's foot bone rises at least two thirds as far as the input's
    at the largest such rise (a heel held through the start of its rise keeps less):
    measured on FK computed here, the runs found here."""
    sk, m = jaxik.load_bvh(shared_file("bvh", "cmu_cgspeed_walk_crlf.bvh"))
    r = cleanup_clip(sk, m)
    before, after = np_fk(sk, m), np_fk(sk, r.motion)
    up, h = r.up_axis, r.height
    rise_in = rise_out = 0.0
    for toe in ("LeftToeBase", "RightToeBase"):
        t = sk.index(toe)
        z = before[:, t, up]
        low = np.concatenate([[False], z <= np.percentile(z, 2) + 0.02 * h, [False]])
        edges = np.flatnonzero(np.diff(low.astype(int)))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            foot = sk.parents[t]
            rise_in = max(rise_in, np.ptp(before[a:b, foot, up]))
            rise_out = max(rise_out, np.ptp(after[a:b, foot, up]))
    assert rise_in > 0.05 * h
    assert rise_out >= 2 / 3 * rise_in, (rise_in / h, rise_out / h)
