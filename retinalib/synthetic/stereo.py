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


def depth_step_pair(rng: np.random.Generator, shape=(120, 160), d_back: int = 6, d_front: int = 14,
                    blur_px: float = 1.5):
    """Return (left, right, true disparity of the left image) for a textured step: a near plane before a far one.

    The left image's columns from the middle on see the near (fronto-parallel) plane at
    ``d_front``, the others the far plane at ``d_back`` (whole pixels, so the right image
    is exact: every left pixel is copied to ``x - d``, the near plane drawn last as it hides
    the far one). Right pixels that see a background point hidden from the left camera get
    fresh texture. Far-plane pixels left of the edge that the near plane hides from the right
    camera (``d_front - d_back`` columns) have no match: their disparity is NaN. The depth edge
    is where a window-based matcher fattens the foreground.
    """
    h, w = shape
    if not 0 < d_back < d_front < w // 2:
        raise ValueError(f"need 0 < d_back < d_front < width / 2, got {d_back}, {d_front}")

    def texture():
        t = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), blur_px)
        return (t - t.min()) / (np.ptp(t) + 1e-12) * 255.0

    left, right = texture(), texture()
    disparity = np.full((h, w), float(d_back))
    disparity[:, w // 2:] = d_front
    for d, cols in ((d_back, slice(d_back, w // 2)), (d_front, slice(w // 2, w))):
        x = np.arange(w)[cols]
        right[:, x - d] = left[:, x]
    disparity[:, w // 2 - (d_front - d_back):w // 2] = np.nan
    return left.astype(np.float32), right.astype(np.float32), disparity
