"""Compiled stereo kernels against slow, obvious references: int16 SGM, fused winner / left-right check, DP, NCC."""

import numpy as np
import pytest

from retinalib.dense import correlation
from retinalib.dense.correlation import ncc_cost_volume
from retinalib.dense.matching import dp_disparity
from retinalib.dense.sgm import COST_SCALE, _sgm, _sgm_disparity, _winner_take_all, left_right_check
from retinalib.synthetic.stereo import depth_step_pair, slanted_plane_pair

DIRECTIONS = [(0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)]


def _sgm_reference_int(cost, p1, p2, directions, guide=None, edge_scale=0.0):
    """Hirschmueller's recursion path by path in int64, P2 lowered across edges and rounded as the kernel does."""
    h, w, nd = cost.shape
    cost = cost.astype(np.int64)
    out = np.zeros_like(cost)
    for dy, dx in DIRECTIONS[:directions]:
        path = np.zeros_like(out)
        for y in (range(h) if dy >= 0 else range(h - 1, -1, -1)):
            for x in (range(w) if dx >= 0 else range(w - 1, -1, -1)):
                py, px = y - dy, x - dx
                if not (0 <= py < h and 0 <= px < w):
                    path[y, x] = cost[y, x]
                    continue
                prev = path[py, px]
                if guide is None:
                    p2_step = p2
                else:  # float32 as in the kernel, then rounded to the integer cost units
                    step = np.float32(abs(guide[y, x] - guide[py, px]))
                    p2_step = int(max(np.float32(p1), np.float32(p2) / (np.float32(1.0) + step / np.float32(edge_scale)))
                                  + np.float32(0.5))
                big = np.iinfo(np.int64).max // 4
                shifted = np.minimum(np.r_[big, prev[:-1]], np.r_[prev[1:], big]) + p1
                path[y, x] = cost[y, x] + np.minimum(np.minimum(prev, shifted), prev.min() + p2_step) - prev.min()
        out += path
    return out


@pytest.mark.parametrize("directions", [4, 8])
@pytest.mark.parametrize("n_disparities", [1, 5, 19])
@pytest.mark.parametrize("guided", [False, True])
def test_int16_sgm_equals_the_integer_recursion(directions, n_disparities, guided):
    """The int16 sweeps are exact: no saturation, the same sums as the recursion in int64."""
    rng = np.random.default_rng(7)
    cost = rng.integers(0, 2048, (8, 13, n_disparities)).astype(np.int16)
    cost[2, 3:6] = 2047  # runs of the worst cost: many ties
    guide = rng.uniform(0, 255, (8, 13)).astype(np.float32) if guided else None
    agg, _ = _sgm(cost, 102.0, 409.0, directions, guide, 8.0, None)
    assert agg.dtype == np.int16
    np.testing.assert_array_equal(agg, _sgm_reference_int(cost, 102, 409, directions, guide, 8.0))


def _wta_lr_reference(agg, tolerance):
    h, w, nd = agg.shape
    left = np.argmin(agg, axis=2)  # first minimum
    out = left.copy()
    for y in range(h):
        for x in range(w):
            d = left[y, x]
            xr = x - d
            if xr < 0:
                out[y, x] = -1
                continue
            diag = [agg[y, xr + k, k] for k in range(nd) if xr + k < w]
            if abs(int(np.argmin(diag)) - d) > tolerance:
                out[y, x] = -1
    return out


@pytest.mark.parametrize("dtype", [np.int16, np.float32])
@pytest.mark.parametrize("tolerance", [0, 1])
def test_fused_winner_and_left_right_check(dtype, tolerance):
    """The winner-take-all and left-right check fused into the second SGM phase equal the separate stages."""
    rng = np.random.default_rng(8)
    cost = rng.integers(0, 40, (7, 30, 9)).astype(dtype)  # small integers: ties along both views
    p1, p2 = (3.0, 12.0)
    agg, disp = _sgm(cost, p1, p2, 8, None, 0.0, tolerance)
    np.testing.assert_array_equal(disp, _wta_lr_reference(agg.astype(np.int64), tolerance))
    np.testing.assert_array_equal(disp, left_right_check(agg, _winner_take_all(agg.astype(np.float32)), tolerance))


def test_int16_path_agrees_with_float_path():
    """Quantising 1 - NCC to int16 (and P1, P2 alike) changes almost no disparity of a slanted plane or a depth step."""
    for left, right, _ in (slanted_plane_pair(np.random.default_rng(3), shape=(90, 120), noise=2.0),
                           depth_step_pair(np.random.default_rng(4), shape=(80, 120))):
        gl, gr = (np.asarray(a, np.float32) for a in (left, right))
        agg_q, textured, disp_q = _sgm_disparity(gl, gr, 24, 5, 0.1, 0.4, 8, 8.0, 1)
        assert agg_q.dtype == np.int16
        cost, _ = ncc_cost_volume(gl, gr, 24, 5)
        agg_f, disp_f = _sgm(cost, 0.1, 0.4, 8, gl, 8.0, 1)
        assert agg_f.dtype == np.float32
        assert np.mean(disp_q == disp_f) >= 0.99
        assert np.mean(disp_q >= 0) > 0.8


def test_large_p2_falls_back_to_float32():
    """Where eight paths' sums could overflow int16 the stage stays in float32."""
    left, right, _ = slanted_plane_pair(np.random.default_rng(5), shape=(40, 60))
    agg, _, disp = _sgm_disparity(left.astype(np.float32), right.astype(np.float32), 16, 5, 0.1, 5.0, 8, 8.0, 1)
    assert agg.dtype == np.float32 and np.mean(disp >= 0) > 0.5


def test_ncc_int16_is_the_rounded_float_volume():
    rng = np.random.default_rng(6)
    left = rng.uniform(0, 255, (25, 50)).astype(np.float32)
    right = np.roll(left, -4, axis=1) + rng.normal(0, 3, left.shape).astype(np.float32)
    right[:, 30:40] = 100.0  # textureless windows in the right image
    cost_f, textured = ncc_cost_volume(left, right, 10, 5)
    cost_q, textured_q = correlation._ncc_volume(left, right, 10, 5, COST_SCALE)
    assert cost_q.dtype == np.int16 and np.array_equal(textured, textured_q)
    assert np.abs(cost_q - np.round(cost_f.astype(np.float64) * COST_SCALE)).max() <= 1
    assert np.all(cost_q[:, 37, :6] == 2047)  # right pixels 32-37 see only the flat band: BAD_COST


def _dp_reference(cost, occlusion):
    """Cox et al.'s scan-line DP, state by state (the original formulation)."""
    h, w, nd = cost.shape
    disp = np.full((h, w), -1)
    for y in range(h):
        acc = np.full((w + 1, nd), np.inf, np.float32)
        move = np.zeros((w + 1, nd), int)
        acc[0, 0] = 0.0
        for a in range(w + 1):
            for k in range(nd - 1, -1, -1):
                b = a - k
                if b < 0:
                    continue
                best, mv = (acc[a, k] if a == 0 and k == 0 else np.inf), 0
                if a >= 1 and b >= 1 and acc[a - 1, k] + cost[y, a - 1, k] < best:
                    best, mv = acc[a - 1, k] + cost[y, a - 1, k], 0
                if a >= 1 and k >= 1 and acc[a - 1, k - 1] + occlusion < best:
                    best, mv = acc[a - 1, k - 1] + occlusion, 1
                if k + 1 < nd and b >= 1 and acc[a, k + 1] + occlusion < best:
                    best, mv = acc[a, k + 1] + occlusion, 2
                acc[a, k], move[a, k] = best, mv
        a, k = w, 0
        while a > 0 or k > 0:
            if move[a, k] == 0:
                disp[y, a - 1] = k
                a -= 1
            elif move[a, k] == 1:
                a, k = a - 1, k - 1
            else:
                k += 1
    return disp


@pytest.mark.parametrize("shape", [(3, 14, 1), (3, 14, 4), (4, 20, 9)])
def test_dp_equals_the_state_by_state_recursion(shape):
    rng = np.random.default_rng(9)
    cost = rng.choice(np.float32([0.0, 0.25, 0.5, 1.0, 2.0]), shape)  # coarse values: ties between moves
    for occlusion in (0.25, 0.6):
        disp = dp_disparity(cost, occlusion)
        np.testing.assert_array_equal(disp, _dp_reference(cost.astype(np.float32), np.float32(occlusion)))
        for row in disp:  # ordering and uniqueness: matched right pixels strictly increase along the row
            x = np.flatnonzero(row >= 0)
            assert np.all(np.diff(x - row[x]) > 0)


def test_large_p1_falls_back_to_float32_too():
    """P2 lowered at an edge never goes below P1: with P1 > P2 a path may exceed its cost by P1, and the int16
    sums of eight paths would wrap (review finding: negative sums won the winner-take-all)."""
    left, right, _ = slanted_plane_pair(np.random.default_rng(5), shape=(40, 80))
    gl, gr = left.astype(np.float32), right.astype(np.float32)
    agg, _, disp = _sgm_disparity(gl, gr, 16, 5, 3.0, 0.4, 8, 8.0, 1)
    assert agg.min() >= 0
    cost, _ = ncc_cost_volume(gl, gr, 16, 5)
    _, disp_f = _sgm(cost, 3.0, 0.4, 8, gl, 8.0, 1)
    assert np.mean(disp == disp_f) >= 0.99
