"""Vessel enhancement and segmentation, skeletons and bifurcation points (scikit-image).

Vessels are dark ridges in the green channel. They are enhanced by the Sato tubeness filter
over a few scales (:func:`sato_tubeness`: scikit-image's ``filters.sato`` with shorter kernels),
segmented by Otsu's threshold inside the camera aperture, cleaned of
small objects and thinned to a one-pixel skeleton; bifurcations are skeleton pixels with
three or more skeleton neighbours, merged when closer than a few pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from skimage import filters, morphology

from retinalib.errors import InputError


@dataclass
class VesselMap:
    """Vesselness (float), the vessel mask, its skeleton and the aperture mask of one image."""

    vesselness: np.ndarray
    mask: np.ndarray
    skeleton: np.ndarray
    aperture: np.ndarray


def green_channel(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Return the green channel (or the grey image) as float in 0..1."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] >= 3:
        img = img[..., 1]
    if img.ndim != 2:
        raise InputError(f"{name}: expected an RGB or grey image, got shape {img.shape}")
    img = img.astype(np.float64)
    return img / 255.0 if img.max() > 1.5 else img


#: Gaussian kernels reach this many of their sigmas (scipy's ``truncate``); beyond it a weight is below 1e-13 of the
#: peak. scikit-image's ``hessian_matrix`` uses 100 for sigmas up to 1 (115 taps at sigma 0.8 / sqrt 2), where
#: nearly every tap is zero to the last bit: at 1000 x 1000 that scale took 70 % of the filter's time.
TUBENESS_TRUNCATE = 8.0


def sato_tubeness(image: np.ndarray, sigmas) -> np.ndarray:
    """Return Sato's tubeness of dark ridges of a 2-D image: the maximum over ``sigmas`` of
    ``sigma^2 max(lambda_1, 0)``, ``lambda_1`` the larger eigenvalue of the Hessian at scale sigma
    (Sato et al., Med. Image Anal. 2:143, 1998, eqs. 9 and 22 in 2-D).

    The Hessian is scikit-image's (``feature.hessian_matrix(..., use_gaussian_derivatives=True)``): two
    successive first-order Gaussian derivatives of sigma / sqrt 2 each (scipy.ndimage, edges reflected),
    so this equals ``skimage.filters.sato(image, sigmas, black_ridges=True)`` to 1e-12 of its maximum
    (tested) with kernels cut at :data:`TUBENESS_TRUNCATE` sigmas, three times faster.
    """
    img = np.asarray(image, np.float64)
    out = np.zeros_like(img)
    for sigma in sigmas:
        kw = dict(sigma=float(sigma) / np.sqrt(2.0), mode="reflect", truncate=TUBENESS_TRUNCATE)
        d_r = ndimage.gaussian_filter(img, order=(1, 0), **kw)
        d_c = ndimage.gaussian_filter(img, order=(0, 1), **kw)
        h_rr = ndimage.gaussian_filter(d_r, order=(1, 0), **kw)
        h_rc = ndimage.gaussian_filter(d_r, order=(0, 1), **kw)
        h_cc = ndimage.gaussian_filter(d_c, order=(0, 1), **kw)
        largest = 0.5 * (h_rr + h_cc) + np.sqrt(h_rc**2 + (0.5 * (h_rr - h_cc)) ** 2)
        np.maximum(out, sigma**2 * np.maximum(largest, 0.0), out=out)
    return out


def segment_vessels(image: np.ndarray, sigmas=(0.8, 1.2, 1.6), min_size_px: int = 20,
                    name: str = "image") -> VesselMap:
    """Return the :class:`VesselMap` of a fundus image; raise if no vessels are found."""
    g = green_channel(image, name)
    aperture = ndimage.binary_erosion(g > 0.02, iterations=6)
    if aperture.mean() < 0.05:
        raise InputError(f"{name}: image is (almost) black; no fundus inside an aperture")
    ves = sato_tubeness(g, sigmas)
    ves[~aperture] = 0.0
    inside = ves[aperture]
    if inside.max() <= 0 or np.std(inside) < 1e-6:
        raise InputError(f"{name}: no detectable vessels (flat vesselness)")
    mask = (ves > filters.threshold_otsu(inside)) & aperture
    mask = morphology.remove_small_objects(mask, max_size=min_size_px)
    if mask.sum() < 10 * min_size_px:
        raise InputError(f"{name}: no detectable vessels ({int(mask.sum())} vessel pixels)")
    skeleton = morphology.skeletonize(mask)
    return VesselMap(ves, mask, skeleton, aperture)


def bifurcations(skeleton: np.ndarray, merge_px: float = 4.0, border_px: int = 10) -> np.ndarray:
    """Return bifurcation points (x, y) of a skeleton: pixels with >= 3 skeleton neighbours, merged."""
    sk = skeleton.astype(np.uint8)
    neighbours = ndimage.convolve(sk, np.ones((3, 3), np.uint8), mode="constant") - sk
    cand = (sk > 0) & (neighbours >= 3)
    labels, n = ndimage.label(ndimage.binary_dilation(cand, iterations=int(np.ceil(merge_px / 2))))
    if n == 0:
        return np.zeros((0, 2))
    centres = np.array(ndimage.center_of_mass(cand, labels, range(1, n + 1)))[:, ::-1]
    h, w = skeleton.shape
    keep = ((centres[:, 0] >= border_px) & (centres[:, 0] < w - border_px) & (centres[:, 1] >= border_px)
            & (centres[:, 1] < h - border_px))
    return centres[keep]
