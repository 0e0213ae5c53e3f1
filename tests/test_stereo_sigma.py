"""The affine refinement's per-pixel disparity sigma against the actual error on noisy planes.

The planes are rendered exactly (a band-limited texture evaluated at any x by its Fourier
series), so the error is the matching's own. The one calibrated constant of the sigma
(``refine._EIV``, the noise-in-the-Jacobian term) was fitted on other planes (texture blur
1.5 px, slant 0.05 / -0.03, uniform window, noise 2 and 8 grey levels); these use another
texture (blur 2.2 px), other slants, both window weightings and noise 4 and 8.
"""

import numpy as np
import pytest

from retinalib.dense.refine import refine_affine

INNER = (slice(12, -12), slice(30, -16))


def _exact_plane(rng, shape=(90, 150), d0=12.3, slope_x=0.05, slope_y=-0.03, blur_px=2.2, noise=0.0):
    """(left, right, true disparity): the same band-limited texture sampled exactly at x and at x - d(x, y)."""
    h, w = shape
    spec = np.fft.fft2(rng.normal(size=(h, w)))
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    spec *= np.exp(-2.0 * (np.pi * blur_px) ** 2 * (fx ** 2 + fy ** 2))  # a Gaussian blur
    rows = np.fft.ifft(spec, axis=0)  # each row's spectrum along x
    k = np.fft.fftfreq(w) * w

    def sample(x):  # the texture at (x[y, i], y)
        return np.real(np.einsum("yik,yk->yi", np.exp(2j * np.pi * x[:, :, None] * k / w), rows)) / w

    cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    disparity = d0 + slope_x * (xx - cx) + slope_y * (yy - cy)
    left, right = sample(xx), sample((xx + d0 - slope_x * cx + slope_y * (yy - cy)) / (1.0 - slope_x))
    lo, hi = left.min(), left.max()
    left, right = ((a - lo) / (hi - lo) * 255.0 + rng.normal(0.0, noise, a.shape) for a in (left, right))
    return left.astype(np.float32), right.astype(np.float32), disparity


@pytest.mark.parametrize("slope", [(0.0, 0.0), (0.15, 0.1)])
@pytest.mark.parametrize("noise", [4.0, 8.0])
@pytest.mark.parametrize("weight_sigma_px", [None, 9 / 4])
def test_predicted_sigma_matches_the_error(slope, noise, weight_sigma_px):
    """RMS predicted sigma / RMS error within [0.8, 1.25] (measured 0.92-1.12 here; 0.52-0.78 before)."""
    pred, err = [], []
    for seed in (11, 12):
        left, right, gt = _exact_plane(np.random.default_rng(seed), slope_x=slope[0], slope_y=slope[1], noise=noise)
        d, ok, sigma = refine_affine(left, right, np.round(gt), 9, weight_sigma_px=weight_sigma_px, return_sigma=True)
        assert ok[INNER].mean() > 0.99 and np.all(np.isnan(sigma[~ok]))
        pred.append(sigma[INNER])
        err.append((d - gt)[INNER])
    ratio = np.sqrt(np.mean(np.square(pred)) / np.mean(np.square(err)))
    assert 0.8 <= ratio <= 1.25, ratio


def test_sigma_follows_the_noise_and_the_window():
    left, right, gt = _exact_plane(np.random.default_rng(5), noise=3.0)
    left2, right2, _ = _exact_plane(np.random.default_rng(5), noise=6.0)
    rms = {}
    for name, (lf, rt) in {"3": (left, right), "6": (left2, right2)}.items():
        for window in (9, 15):
            _, _, sigma = refine_affine(lf, rt, np.round(gt), window, return_sigma=True)
            rms[name, window] = float(np.sqrt(np.nanmean(sigma[INNER] ** 2)))
    assert 1.8 < rms["6", 9] / rms["3", 9] < 3.0  # the noise and its square (noise in the Jacobian)
    assert rms["3", 15] < 0.7 * rms["3", 9]
