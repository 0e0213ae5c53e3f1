"""Sparse features and image statistics the stereo checks and the tracker share.

SIFT (OpenCV) with a contrast threshold for low-contrast images, the grey uint8 image it is
computed on, matches of a pair that are consistent with one epipolar geometry, and a robust
estimate of an image's noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from retinalib.io.images import to_grey


@dataclass(frozen=True)
class PairMatches:
    """Sparse matches of a pair (SIFT, ratio test, RANSAC on the fundamental matrix): left and right pixels (n, 2)."""

    left: np.ndarray
    right: np.ndarray

    @property
    def vertical_offset_px(self) -> np.ndarray:
        return self.left[:, 1] - self.right[:, 1]

    @property
    def disparity_px(self) -> np.ndarray:
        return self.left[:, 0] - self.right[:, 0]


def feature_image(image) -> np.ndarray:
    """A grey uint8 image for feature detection: uint8 grey kept, colour made grey, any other range stretched to 0-255."""
    img = np.asarray(image)
    img = to_grey(img, dtype=np.uint8 if img.dtype == np.uint8 else np.float32)
    if img.dtype == np.uint8:
        return img
    img = np.asarray(img, np.float32)
    lo, hi = float(np.nanmin(img)), float(np.nanmax(img))
    return np.clip(np.round(255.0 * (img - lo) / max(hi - lo, 1e-12)), 0, 255).astype(np.uint8)


#: SIFT's contrast threshold: OpenCV's 0.04 suits natural photographs; a fundus image's vessels and a rendered
#: texture have less contrast (the rendered fundus pair keeps 16 ratio-test matches at 0.04, 761 at 0.01).
SIFT_CONTRAST = 0.01


def sift(max_features: int = 3000):
    """The SIFT detector the sparse checks and the tracker's sparse start use."""
    return cv2.SIFT_create(nfeatures=int(max_features), contrastThreshold=SIFT_CONTRAST)


#: Features per image for the pair checks: a few hundred matches decide a median and a share (Motorcycle: 1000
#: features give about 300 matches in 0.15 s, 3000 give 1000 in 0.47 s).
PAIR_FEATURES = 1000


def sparse_pair_matches(left, right, max_features: int = PAIR_FEATURES, ratio: float = 0.75) -> PairMatches:
    """Match SIFT features between two images; keep those consistent with one epipolar geometry.

    The ratio test (Lowe) and a mutual best match discard ambiguous features; RANSAC on the
    fundamental matrix (1 px) discards the remaining mismatches without assuming the pair is
    rectified, so the matches can tell whether it is.
    """
    a, b = feature_image(left), feature_image(right)
    detector = sift(max_features)
    ka, da = detector.detectAndCompute(a, None)
    kb, db = detector.detectAndCompute(b, None)
    empty = PairMatches(np.zeros((0, 2)), np.zeros((0, 2)))
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        return empty
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(da, db, k=2)
    backward = {m[0].queryIdx: m[0].trainIdx for m in matcher.knnMatch(db, da, k=1) if m}
    good = [p[0] for p in forward if len(p) == 2 and p[0].distance < ratio * p[1].distance
            and backward.get(p[0].trainIdx) == p[0].queryIdx]
    if len(good) < 8:
        return empty
    pa = np.array([ka[m.queryIdx].pt for m in good], float)
    pb = np.array([kb[m.trainIdx].pt for m in good], float)
    _, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 1.0, 0.999)
    if mask is None:
        return empty
    keep = mask.ravel().astype(bool)
    return PairMatches(pa[keep], pb[keep])


def image_noise_sigma(image) -> float:
    """Return a robust estimate of an image's noise standard deviation (grey levels) from its Laplacian.

    The 4-neighbour Laplacian of white noise of variance s^2 has variance 20 s^2; the median
    absolute value over the image is little affected by the texture's edges (Immerkaer's idea).
    """
    lap = cv2.Laplacian(np.asarray(image, np.float32), cv2.CV_32F)
    return float(1.4826 * np.median(np.abs(lap)) / np.sqrt(20.0))


