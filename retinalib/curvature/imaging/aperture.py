"""The camera aperture of a fundus photograph: the bright circular field on a dark background.

The frame may be padded (black borders around the whole circle) or cropped (the circle cut by
the image border, as in many fundus cameras whose sensor is narrower than the field stop). The
circle is found in five steps:

1. intensity: the red channel of a colour image (the brightest, so the highest field-to-background
   contrast), or the channel mean where the red channel is clipped (>= 10 % of the pixels at its
   maximum, where blooming would widen the field); grey images as they are; alpha is ignored;
2. a Gaussian smoothing (sigma ~ 1 px per 800 px of the frame) against noise and JPEG ringing,
   Otsu's threshold, the largest bright connected component with its holes (vessels, the disc's
   dark rim, labels inside the field) filled;
3. the edge level is re-set to the half level between the background and the field just inside
   the edge (vignetting makes the field's rim much darker than its centre, and Otsu's level
   depends on the whole histogram), the component re-taken at that level (where the field still
   darkens across the rim ring, the level is a little high: about -0.1 px in radius measured on
   strongly vignetted synthetic fields);
4. the sub-pixel edge: the level contour (marching squares) of the smoothed image in a narrow band
   around the component's outline only, less the points within 2 px of the image border (there
   the border, not the aperture, bounds the field);
5. an algebraic (Kasa) circle fit, then a geometric least-squares fit with Huber loss and a few
   trimmed re-fits (points farther than max(1.5 px, 3 robust sigma) from the circle are dropped:
   the notch or tab that many cameras put on the field stop, vessels crossing the edge).

Coordinates are in pixels, origin at the centre of the top-left pixel, x to the right, y down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, optimize
from skimage import filters, measure

from retinalib.errors import InputError

# less of a circle than this gives no trustworthy diameter; above a quarter circle (a quarter disc
# in a corner is the classic case of too little arc) with margin, below the ~1/3 circle that a frame
# half the field's diameter tall still shows
MIN_BOUNDARY_FRACTION = 0.30
MAX_RESIDUAL_FRACTION = 0.02  # RMS edge residual above this share of the radius: not a circle
MAX_BACKGROUND_RATIO = 0.5  # the background must be darker than half the field at its rim
BORDER_PX = 2.0  # edge points this close to the image border are the crop, not the aperture
CROPPED_PX = 1.0  # the circle overhangs the frame by more than this: cropped
CENTRE_MARGIN = 0.25  # the centre may lie outside the frame by this share of the frame at most
MIN_SIZE_PX = 16


@dataclass(frozen=True)
class Aperture:
    """The fitted aperture circle of one image, with its diagnostics."""

    center_px: tuple[float, float]  # (x, y)
    diameter_px: float
    cropped: bool  # True when the image border cuts the circle
    boundary_fraction: float  # share of the circumference seen as an aperture edge (0..1)
    residual_px: float  # RMS distance of the kept (inlier) edge points from the circle

    def as_dict(self) -> dict:
        """Return the fields as plain floats, bools and lists (JSON-ready)."""
        return {"center_px": [float(self.center_px[0]), float(self.center_px[1])],
                "diameter_px": float(self.diameter_px), "cropped": bool(self.cropped),
                "boundary_fraction": float(self.boundary_fraction),
                "residual_px": float(self.residual_px)}


def _intensity(image, name: str) -> np.ndarray:
    """Return the 2-D float intensity the aperture is found in (see the module docstring, step 1)."""
    img = np.asarray(image)
    numeric = np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)
    if img.dtype == bool or not numeric:
        raise InputError(f"{name}: expected an integer or float image, got dtype {img.dtype}")
    if img.ndim == 3 and img.shape[2] in (1, 3, 4):
        if img.shape[2] == 1:
            img = img[..., 0]
        else:
            red = img[..., 0]
            # a clipped red channel blooms past the field stop; the mean of the channels does less
            clipped = red.size and np.mean(red >= red.max()) >= 0.10 and red.max() > red.min()
            img = img[..., :3].astype(np.float64).mean(axis=2) if clipped else red
    if img.ndim != 2:
        raise InputError(f"{name}: expected a grey (H, W) or colour (H, W, 3 or 4) image, "
                         f"got shape {img.shape}")
    if min(img.shape) < MIN_SIZE_PX:
        raise InputError(f"{name}: image of shape {img.shape} is too small (or empty) to find an aperture in")
    img = img.astype(np.float64)
    if not np.all(np.isfinite(img)):
        raise InputError(f"{name}: image has {int(np.sum(~np.isfinite(img)))} non-finite values")
    lo = img.min()
    # black is 0; an image with negative values is taken to have its black at its minimum
    return img - lo if lo < 0 else img


def _field(s: np.ndarray, level: float) -> np.ndarray:
    """Return the largest connected component of ``s > level``, holes filled (empty if none)."""
    labels, n = ndimage.label(s > level)
    if n == 0:
        return np.zeros(s.shape, bool)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return ndimage.binary_fill_holes(labels == np.argmax(sizes))


def _fit_circle(x: np.ndarray, y: np.ndarray, iterations: int = 4):
    """Return (cx, cy, r, inlier mask) of a robust circle fit to points (x, y)."""
    # Kasa: x^2 + y^2 + D x + E y + F = 0 is linear in (D, E, F); centred coordinates for conditioning
    mx, my = x.mean(), y.mean()
    u, v = x - mx, y - my
    a = np.column_stack([u, v, np.ones_like(u)])
    (d, e, f), *_ = np.linalg.lstsq(a, -(u * u + v * v), rcond=None)
    cu, cv = -d / 2, -e / 2
    p = np.array([cu, cv, np.sqrt(max(cu * cu + cv * cv - f, 1e-12))])

    def resid(q, uu, vv):
        return np.hypot(uu - q[0], vv - q[1]) - q[2]

    def inliers(q):
        dist = resid(q, u, v)
        sigma = 1.4826 * np.median(np.abs(dist - np.median(dist)))  # MAD: robust to the outliers
        return np.abs(dist) <= max(1.5, 3.0 * sigma)

    # Huber first (the algebraic fit is pulled by outliers), then trimmed re-fits on the inliers
    p = optimize.least_squares(resid, p, args=(u, v), loss="huber", f_scale=1.0).x
    keep = inliers(p)
    for _ in range(iterations):
        if keep.sum() < 3:
            break
        p = optimize.least_squares(resid, p, args=(u[keep], v[keep]), loss="huber", f_scale=1.0).x
        new = inliers(p)
        if np.array_equal(new, keep):
            break
        keep = new
    return p[0] + mx, p[1] + my, abs(p[2]), keep


def find_aperture(image, name: str = "image") -> Aperture:
    """Return the :class:`Aperture` (circular camera field) of a fundus image; raise InputError if none."""
    g = _intensity(image, name)
    h, w = g.shape
    if g.max() <= 0:
        raise InputError(f"{name}: image is black; no bright field to find an aperture in")
    if np.ptp(g) <= 1e-9 * g.max():
        raise InputError(f"{name}: image is uniform; no dark background around a field "
                         "(the field fills the frame)")
    sigma_px = max(1.0, min(h, w) / 800.0)
    s = ndimage.gaussian_filter(g, sigma_px, mode="nearest")
    band_px = int(np.ceil(3 * sigma_px)) + 2

    def levels(mask):
        """Background (far outside) and field-rim (just inside the edge) medians of ``s``, the
        distances to the outline inside and outside; None if either region is empty."""
        d_in = ndimage.distance_transform_edt(mask)
        d_out = ndimage.distance_transform_edt(~mask)
        outside = d_out > band_px
        # the rim just inside the blurred edge: vignetting darkens the field towards the edge, so
        # a ring deeper inside would set the half level too high and the edge too far in
        rim = (d_in > band_px) & (d_in <= band_px + 3)
        if outside.sum() < 10 or rim.sum() < 10:
            return None
        return float(np.median(s[outside])), float(np.median(s[rim])), d_in, d_out

    field = _field(s, filters.threshold_otsu(s))
    lv = levels(field)
    if lv is None:
        raise InputError(f"{name}: no dark background around the field (the field fills the frame)")
    level = 0.5 * (lv[0] + lv[1])
    field = _field(s, level)
    lv = levels(field)
    if lv is None:
        raise InputError(f"{name}: no dark background around the field (the field fills the frame)")
    background, rim, d_in, d_out = lv
    outside = d_out > band_px
    # a fundus background is (near) black; a bright-textured frame split by Otsu is not
    if background > MAX_BACKGROUND_RATIO * rim:
        raise InputError(f"{name}: no dark background around the field (the field fills the frame; "
                         f"'background' {background:.3g} vs field rim {rim:.3g})")
    edge_of_frame = np.zeros((h, w), bool)
    edge_of_frame[[0, -1], :] = edge_of_frame[:, [0, -1]] = True
    if not (outside & edge_of_frame).any():
        raise InputError(f"{name}: the dark region does not reach the image border; "
                         "no aperture around the field")

    # the level contour in a band around the field's outline only: inside set bright, outside dark
    band = s.copy()
    band[d_in > band_px] = max(s.max(), level + 1.0)
    band[d_out > band_px] = min(s.min(), level - 1.0)
    contours = measure.find_contours(band, level)
    pts = np.concatenate(contours) if contours else np.zeros((0, 2))
    y, x = pts[:, 0], pts[:, 1]
    # the image border, not the aperture, bounds the field there
    away = (x >= BORDER_PX) & (x <= w - 1 - BORDER_PX) & (y >= BORDER_PX) & (y <= h - 1 - BORDER_PX)
    x, y = x[away], y[away]
    if len(x) < 20:
        raise InputError(f"{name}: only {len(x)} aperture edge points away from the image border")
    cx, cy, r, keep = _fit_circle(x, y)
    if r < 4.0:
        raise InputError(f"{name}: fitted aperture radius {r:.2f} px is too small")

    # share of the circumference covered by kept edge points: angular bins about 3 px of arc long
    n_bins = int(np.clip(2 * np.pi * r / 3.0, 8, 720))
    ang = np.arctan2(y[keep] - cy, x[keep] - cx)
    bins = np.floor((ang + np.pi) / (2 * np.pi) * n_bins).astype(int) % n_bins
    boundary_fraction = len(np.unique(bins)) / n_bins
    d_keep = np.hypot(x[keep] - cx, y[keep] - cy) - r
    residual_px = float(np.sqrt(np.mean(d_keep ** 2)))

    if boundary_fraction < MIN_BOUNDARY_FRACTION:
        raise InputError(f"{name}: the aperture edge covers only {100 * boundary_fraction:.1f} % "
                         f"of a circle (needs {100 * MIN_BOUNDARY_FRACTION:.0f} %); too little to trust a diameter")
    if residual_px > MAX_RESIDUAL_FRACTION * r:
        raise InputError(f"{name}: the field's edge is not a circle (RMS residual {residual_px:.2f} px, "
                         f"{100 * residual_px / r:.1f} % of the radius {r:.1f} px)")
    if not (-CENTRE_MARGIN * w <= cx <= (1 + CENTRE_MARGIN) * w
            and -CENTRE_MARGIN * h <= cy <= (1 + CENTRE_MARGIN) * h):
        raise InputError(f"{name}: fitted aperture centre ({cx:.0f}, {cy:.0f}) px lies far outside "
                         f"the {w} x {h} image")
    # pixel (i, j) covers [j - 0.5, j + 0.5]: the frame spans -0.5 .. w - 0.5
    overhang_px = max(r - (cx + 0.5), r - (w - 0.5 - cx), r - (cy + 0.5), r - (h - 0.5 - cy))
    return Aperture((float(cx), float(cy)), float(2 * r), bool(overhang_px > CROPPED_PX),
                    float(boundary_fraction), residual_px)
