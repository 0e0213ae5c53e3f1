"""Invariants of the scan-line dynamic programming (Koch's faithful mode) and the left-right check.

The DP matches each row under the ordering and uniqueness constraints with an occlusion cost
(after Cox et al.): the right positions ``x - d`` of the matched left pixels strictly increase
along the row. On the depth-step pair the far plane's band left of the edge that the near plane
hides from the right camera has no match: the DP and the left-right check should leave it
unmatched rather than fill it with wrong disparities, and keep the visible pixels.
"""

from __future__ import annotations

import numpy as np
import pytest

from retinalib.dense.correlation import ncc_cost_volume
from retinalib.dense.matching import dp_disparity
from retinalib.dense.sgm import left_right_check, sgm_aggregate
from retinalib.synthetic.stereo import depth_step_pair, slanted_plane_pair

MAX_DISPARITY = 24
WINDOW = 7


def _right_positions(disp_row):
    x = np.flatnonzero(disp_row >= 0)
    return x - disp_row[x]


def _assert_ordered_and_unique(disp):
    for y, row in enumerate(disp):
        xr = _right_positions(row)
        assert np.all(xr >= 0), f"row {y}: a match left of the right image"
        assert np.all(np.diff(xr) > 0), f"row {y}: right positions not strictly increasing (ordering)"
        assert len(np.unique(xr)) == len(xr), f"row {y}: two left pixels on one right pixel (uniqueness)"


@pytest.fixture(scope="module", params=[0, 1, 2])
def step(request):
    """The depth-step pair (far plane at 6 px, near at 14 px from the middle column), its DP and its masks."""
    left, right, truth = depth_step_pair(np.random.default_rng(request.param))
    h, w = truth.shape
    cost, _ = ncc_cost_volume(left, right, MAX_DISPARITY, WINDOW)
    cols = np.broadcast_to(np.arange(w), (h, w))
    occluded = np.isnan(truth)  # the far plane's band hidden from the right camera
    visible = ~occluded & (cols - np.nan_to_num(truth) >= 0)
    # visible and clear of the depth edge and of the image borders by more than the window and the search
    clear = visible & (np.abs(cols - w // 2) > 12) & (cols >= MAX_DISPARITY) & (cols < w - WINDOW)
    return cost, truth, occluded, visible, clear


def test_dp_matches_are_ordered_and_unique_on_pairs_and_on_random_costs():
    rng = np.random.default_rng(11)
    left, right, _ = slanted_plane_pair(rng, shape=(40, 120), noise=4.0)
    _assert_ordered_and_unique(dp_disparity(ncc_cost_volume(left, right, 20, 5)[0]))
    for occlusion in (0.0, 0.4, 5.0):  # unrelated costs: the constraints hold whatever the data
        cost = rng.uniform(0.0, 2.0, (12, 50, 16)).astype(np.float32)
        disp = dp_disparity(cost, occlusion)
        _assert_ordered_and_unique(disp)
        assert disp.min() >= -1 and disp.max() < cost.shape[2]


def test_dp_on_the_depth_step(step):
    cost, truth, occluded, _, clear = step
    disp = dp_disparity(cost, 0.4)
    _assert_ordered_and_unique(disp)
    # the visible planes away from the edge are matched, and right (measured 100 %)
    assert np.mean(disp[clear] >= 0) > 0.98
    assert np.mean(disp[clear] == truth[clear]) > 0.98
    # the hidden band is mostly left unmatched (measured 72-78 % over three seeds), not filled
    assert np.mean(disp[occluded] < 0) > 0.6


def test_left_right_check_rejects_the_occluded_band_and_keeps_the_visible(step):
    cost, truth, occluded, visible, clear = step
    agg = sgm_aggregate(cost, 0.1, 0.4, 8)
    winners = np.argmin(agg, axis=2).astype(np.int32)
    checked = left_right_check(agg, winners, 1)
    assert np.all((checked == winners) | (checked == -1))  # the check only removes
    # winner-take-all fills the band with something (a wrong disparity nearly everywhere: measured 78-87 %)
    assert np.mean(np.abs(winners[occluded] - truth[~occluded].min()) > 1) > 0.5
    # the check rejects most of the band (measured 71-77 %) and keeps the visible pixels (99 %; 100 % clear of
    # the edge)
    assert np.mean(checked[occluded] < 0) > 0.6
    assert np.mean(checked[visible] >= 0) > 0.95 and np.mean(checked[clear] >= 0) > 0.99
    assert np.mean(np.abs(checked[clear] - truth[clear]) <= 1) > 0.98
    # a zero tolerance keeps fewer pixels, never more
    strict = left_right_check(agg, winners, 0)
    assert np.all((strict == checked) | (strict == -1))
