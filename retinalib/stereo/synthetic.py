"""Synthetic rectified stereo pairs with exact disparity: textured slanted planes."""

from __future__ import annotations

import cv2
import numpy as np


def slanted_plane_pair(rng: np.random.Generator, shape=(200, 240), d0: float = 12.3, slope_x: float = 0.05,
                       slope_y: float = -0.03, blur_px: float = 1.5, noise: float = 0.0):
    """Return (left, right, true disparity of the left image) for a textured slanted plane.

    The left image is band-limited noise (Gaussian blur ``blur_px``) in 0..255; the true
    disparity is ``d0 + slope_x (x - cx) + slope_y (y - cy)``; the right image samples the
    same texture at ``x - d(x, y)`` exactly (bicubic on the band-limited texture), so the
    disparity is known to far below 0.01 px. ``noise`` adds Gaussian grey-level noise.
    """
    h, w = shape
    texture = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), blur_px)
    texture = (texture - texture.min()) / (np.ptp(texture) + 1e-12) * 255.0
    cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    disparity = d0 + slope_x * (xx - cx) + slope_y * (yy - cy)
    # right pixel xr sees the left point x with x - d(x, y) = xr: solve the plane for x
    x_of_right = (xx + d0 - slope_x * cx + slope_y * (yy - cy)) / (1.0 - slope_x)
    right = cv2.remap(texture, x_of_right.astype(np.float32), yy.astype(np.float32), cv2.INTER_CUBIC,
                      borderMode=cv2.BORDER_REFLECT)
    left = texture.copy()
    if noise > 0:
        left = left + rng.normal(0, noise, left.shape).astype(np.float32)
        right = right + rng.normal(0, noise, right.shape).astype(np.float32)
    return left.astype(np.float32), right.astype(np.float32), disparity
