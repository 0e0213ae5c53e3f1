"""Sub-pixel steps after the integer disparity: the parabola fit and the affine refinement's kernels."""

import numpy as np
import pytest

from retinalib.dense.refine import (
    _cubic_table,
    _exact_sums_inside,
    _first_step_filters,
    _first_sums,
    _float32_pair,
    _forward_sums,
    _pair_words,
    _window_samples,
    _solve5,
    parabola_subpixel,
    refine_affine,
)
from retinalib.synthetic.stereo import slanted_plane_pair


def test_parabola_moves_only_towards_a_minimum():
    """A convex triple moves d to its vertex (within 1/2), a concave or flat one keeps d."""
    cost = np.array([[[3.0, 1.0, 2.0, 5.0],     # convex: vertex right of 1, towards the lower neighbour
                      [1.0, 2.0, 1.5, 5.0],     # concave (d is a local maximum): keeps 1
                      [1.0, 1.0, 1.0, 1.0],     # flat: keeps 1
                      [2.0, 1.0, 1.0, 3.0]]])   # convex, equal neighbours: vertex half-way (+1/2)
    disp = np.array([[1, 1, 1, 1]])
    out = parabola_subpixel(cost, disp)[0]
    assert out[0] == pytest.approx(1 + 0.5 * (3.0 - 2.0) / (3.0 - 2.0 + 2.0))
    assert out[1] == 1.0 and out[2] == 1.0
    assert out[3] == pytest.approx(1.5)
    # at the ends of the range there is no triple: d stays; invalid pixels are NaN
    ends = parabola_subpixel(cost[:, :2], np.array([[0, -1]]))[0]
    assert ends[0] == 0.0 and np.isnan(ends[1])


def test_concave_triples_in_a_noisy_cost_keep_their_integer():
    rng = np.random.default_rng(3)
    cost = rng.uniform(0, 1, (20, 30, 8))
    disp = rng.integers(1, 7, (20, 30))
    out = parabola_subpixel(cost, disp)
    y, x = np.mgrid[0:20, 0:30]
    cm, c0, cp = cost[y, x, disp - 1], cost[y, x, disp], cost[y, x, disp + 1]
    concave = cm - 2 * c0 + cp < 0
    assert 0.2 < concave.mean() < 0.8  # both kinds occur
    assert np.all(out[concave] == disp[concave])
    moved = out[~concave] - disp[~concave]
    lower = np.where(cp < cm, 1.0, -1.0)[~concave]  # the vertex lies towards the lower neighbour
    assert np.all(moved * lower >= 0) and np.all(np.abs(moved) <= 0.5)


def test_first_step_filters_are_the_window_sums():
    """The precomputed J'WJ of the first Gauss-Newton step against sums over one window."""
    rng = np.random.default_rng(0)
    left = rng.uniform(0, 255, (20, 24)).astype(np.float32)
    weights = np.exp(-0.5 * ((np.arange(5) - 2) / 1.3) ** 2)
    lx, pre = _first_step_filters(left, weights)
    y, x = 9, 11
    u, v = np.meshgrid(np.arange(-2, 3), np.arange(-2, 3))
    win = left[y - 2:y + 3, x - 2:x + 3].astype(float)
    g = 0.5 * (left[y - 2:y + 3, x - 1:x + 4].astype(float) - left[y - 2:y + 3, x - 3:x + 2])
    wt = np.outer(weights, weights)
    m = np.sum(wt * win) / wt.sum()
    jac = np.stack([-g, -g * u, -g * v, win - m, np.ones_like(win)]).reshape(5, -1)
    jtj = (jac * wt.ravel()) @ jac.T
    assert pre[15, y, x] == pytest.approx(m, rel=1e-6)
    np.testing.assert_allclose(pre[:15, y, x], jtj[np.triu_indices(5)], rtol=2e-5, atol=1e-2)
    np.testing.assert_allclose(lx[y, x - 2:x + 3], g[2], rtol=1e-6)


@pytest.mark.parametrize("weight_sigma_px", [None, 9 / 4])
def test_one_and_two_steps_from_the_parabola(weight_sigma_px):
    """The first step (left-image Jacobian) gets within 0.05 px RMS, the second (exact, Huber) lower.

    Measured: 0.036 / 0.039 px after one step (uniform / Gaussian), 0.023 / 0.028 after two.
    """
    left, right, gt = slanted_plane_pair(np.random.default_rng(2), shape=(100, 120), noise=1.0)
    start = np.round(gt) + 0.3 * np.sign(gt - np.round(gt))  # within 0.2 px, no parabola needed here
    inner = (slice(15, -15), slice(30, -15))
    rms = {}
    for it in (1, 2):
        d, ok = refine_affine(left, right, start, 9, it, weight_sigma_px=weight_sigma_px)
        assert ok[inner].mean() > 0.99
        rms[it] = float(np.sqrt(np.mean((d - gt)[inner] ** 2)))
    assert rms[1] < 0.05 and rms[2] < 0.035 and rms[2] < rms[1]


@pytest.mark.parametrize("hk", [np.inf, 12.0])
def test_flat_second_step_sums_match_the_row_kernel(hk):
    """The vectorised exact-Jacobian sums (window inside the image) against the per-row kernel.

    Sheared, scaled and offset window with and without Huber weights: all 21 sums agree to float32 rounding.
    """
    rng = np.random.default_rng(4)
    h, w = 30, 60
    left = rng.uniform(0, 255, (h, w)).astype(np.float32)
    right = rng.uniform(0, 255, (h, w)).astype(np.float32)
    weights = np.exp(-0.5 * ((np.arange(9) - 4) / 2.25) ** 2).astype(np.float32)
    tab = _cubic_table(right)
    y, x, d, sx, sy, ga, gb = 15, 40, 17.37, 0.08, -0.05, 1.1, -3.0
    m = left[y, x]
    ref = np.empty(23)
    _forward_sums(left, tab, y, x, d, sx, sy, np.float32(ga), np.float32(gb), m, np.float32(hk), weights, ref)
    uo, vo, wo, roff, loff, w_sum, w2_sum = _window_samples(weights, w)
    acc = np.empty(23, np.float32)
    i_ref = np.floor(x - d)
    _exact_sums_inside(left.reshape(-1), tab.reshape(-1).view(np.uint64), y * w + x, y * w + int(i_ref), np.float32(x - d - i_ref),
                       np.float32(sx), np.float32(sy), np.float32(ga), np.float32(gb), m, np.float32(hk),
                       uo, vo, wo, roff, loff, acc)
    scale = np.abs(ref[:21]).max()
    np.testing.assert_allclose(acc[:21], ref[:21], rtol=1e-4, atol=1e-6 * scale)
    assert w_sum == pytest.approx(ref[21]) and w2_sum == pytest.approx(ref[22])
    if np.isfinite(hk):  # the Huber weights act: fewer effective samples than the plain weight sum
        assert ref[14] < 0.9 * w_sum


def test_solve5_and_the_inverse_entry():
    """The unrolled Cholesky solve equals numpy's; a rank-deficient matrix gives [a^-1]_00 = 0."""
    rng = np.random.default_rng(6)
    j = rng.normal(size=(40, 5)) * [30.0, 100.0, 100.0, 20.0, 1.0]
    a, b = j.T @ j, rng.normal(size=5)
    upper = a[np.triu_indices(5)]
    *x, inv00 = _solve5(*upper, *b)
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-9)
    assert inv00 == pytest.approx(np.linalg.inv(a)[0, 0], rel=1e-9)
    j[:, 4] = j[:, 3] * 0.5  # rank 4: not positive definite
    assert _solve5(*(j.T @ j)[np.triu_indices(5)], *b)[5] == 0.0
    assert _solve5(*np.zeros(15), *b)[5] == 0.0  # a zero matrix (a flat window)


def test_packed_pairs_come_back_in_order():
    """Two float32 per uint64 word (the refinement's gathers): the pair comes back as (first, second)."""
    from numba import njit

    @njit
    def unpack(words):
        out = np.empty((words.size, 2), np.float32)
        for i in range(words.size):
            out[i, 0], out[i, 1] = _float32_pair(words[i])
        return out

    a = np.array([1.5, -2.0, 3.25e-8, np.inf], np.float32)
    b = np.array([7.0, -0.0, 1e30], np.float32)
    out = unpack(_pair_words(a, b))
    np.testing.assert_array_equal(out[:, 0], a)
    np.testing.assert_array_equal(out[:, 1], np.array([7.0, -0.0, 1e30, 0.0], np.float32))
    assert np.signbit(out[1, 1])


def test_first_step_residual_sums_are_the_window_sums():
    """J'We of the first step (left-image Jacobian, right image at one fractional shift) against numpy's sums."""
    rng = np.random.default_rng(5)
    h, w = 24, 40
    left = rng.uniform(0, 255, (h, w)).astype(np.float32)
    right = rng.uniform(0, 255, (h, w)).astype(np.float32)
    weights = np.exp(-0.5 * ((np.arange(7) - 3) / 1.7) ** 2)
    lx, pre = _first_step_filters(left, weights)
    uo, vo, wo, roff, loff, _, _ = _window_samples(weights.astype(np.float32), w)
    y, x, d = 11, 25, 9.3
    xi0 = x - d
    i0 = int(xi0)
    t = xi0 - i0
    m = float(pre[15, y, x])
    acc = np.zeros(23, np.float32)
    _first_sums(_pair_words(right, right.reshape(-1)[1:]), _pair_words(left, lx), y * w + i0 - 1, y * w + x, t, m,
                uo, vo, wo, loff, acc)
    c = np.array([-t ** 3 + 2 * t ** 2 - t, 3 * t ** 3 - 5 * t ** 2 + 2, -3 * t ** 3 + 4 * t ** 2 + t, t ** 3 - t ** 2]) / 2
    u, v = np.meshgrid(np.arange(-3, 4), np.arange(-3, 4))
    rows, cols = y + v, i0 + u
    r_val = sum(c[j] * right[rows, cols - 1 + j].astype(float) for j in range(4))
    lw = left[rows, x + u].astype(float)
    e = r_val - lw
    wt = np.outer(weights, weights)
    g = lx[rows, x + u].astype(float)
    jac = np.stack([-g, -g * u, -g * v, lw - m, np.ones_like(lw)])
    want = np.concatenate([(jac * wt * e).sum(axis=(1, 2)), [(wt * e * e).sum()]])
    np.testing.assert_allclose(acc[15:21], want, rtol=1e-4, atol=1e-3 * np.abs(want).max())


def test_each_pixel_refines_as_if_alone_in_its_row():
    """The kernel steps a whole row at a time (normal equations, then every solve): a pixel's result, mask and
    sigma must not depend on its neighbours, whether they converge, fail or keep iterating beside it."""
    left, right, gt = slanted_plane_pair(np.random.default_rng(8), shape=(40, 90), noise=2.0)
    rng = np.random.default_rng(9)
    start = np.round(gt) + rng.uniform(-0.45, 0.45, gt.shape)
    start[rng.uniform(size=gt.shape) < 0.15] += 3.0  # starts the refinement abandons (beyond its shift limit)
    start[rng.uniform(size=gt.shape) < 0.1] = np.nan  # and pixels with no start
    full = refine_affine(left, right, start, 9, 4, weight_sigma_px=2.25, return_sigma=True)
    picks = [(y, x) for y in (5, 12, 20, 33) for x in (5, 11, 30, 47, 60, 80)]
    kinds = set()
    for y, x in picks:
        alone = np.full_like(start, np.nan)
        alone[y, x] = start[y, x]
        one = refine_affine(left, right, alone, 9, 4, weight_sigma_px=2.25, return_sigma=True)
        assert one[1][y, x] == full[1][y, x]
        np.testing.assert_array_equal([one[0][y, x], one[2][y, x]], [full[0][y, x], full[2][y, x]])
        kinds.add("refined" if full[1][y, x] else "kept" if np.isfinite(start[y, x]) else "none")
    assert {"refined", "kept"} <= kinds  # both outcomes were among the picks
