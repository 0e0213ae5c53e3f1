"""Lens distortion models of the paper (eq. 13-14) and the five LDU subsets (table I).

The full model has five coefficients ``kc = [kc1, kc2, kc3, kc4, kc5]``: radial
``kc1..kc3`` (r^2, r^4, r^6) and tangential ``kc4, kc5`` (Bouguet's p1, p2). It acts on
normalised image coordinates ``u = (x - c) / s`` where ``c`` is the image centre and
``s`` the normalisation scale in pixels (a focal length; see :func:`nominal_focal_px`).

Table I of our copy of the paper is partly unreadable; we use this reading, which is
consistent with the text (``docs/design.md``):

======  ======================  =================================
model   free coefficients       meaning
======  ======================  =================================
1       kc1, kc2, kc3           full radial
2       kc1                     low-order radial
3       kc4, kc5                tangential
4       kc4                     one tangential coefficient
5       kc1 .. kc5              radial and tangential
======  ======================  =================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinalib import validation as check
from retinalib.errors import InputError

#: Indices (0-based into kc1..kc5) that each LDU model of table I leaves free.
DISTORTION_MODELS: dict[int, tuple[int, ...]] = {
    1: (0, 1, 2),
    2: (0,),
    3: (3, 4),
    4: (3,),
    5: (0, 1, 2, 3, 4),
}

#: The paper's synthetic distortion (fig. 7b, 8).
PAPER_DISTORTION_K = (0.03, -0.08, 0.02, 0.01, -0.02)


def model_indices(model: int) -> tuple[int, ...]:
    """Return the free coefficient indices of LDU model ``model`` (1..5).

    >>> model_indices(2)
    (0,)
    """
    if not check.is_int(model) or model not in DISTORTION_MODELS:
        raise InputError(f"distortion model must be one of 1..5, got {model!r}")
    return DISTORTION_MODELS[model]


def smallest_model_containing(k) -> int | None:
    """Return the LDU model of table I with the fewest coefficients that can express ``k`` exactly.

    None when ``k`` is zero (no distortion: CABA), 5 when no smaller model frees every
    non-zero coefficient. This is the "right answer" a model-selection criterion should give.

    >>> smallest_model_containing((0.03, 0.0, 0.0, 0.0, 0.0)), smallest_model_containing((0, 0, 0, 0.01, -0.02))
    (2, 3)
    >>> smallest_model_containing((0.0,) * 5) is None, smallest_model_containing((0.03, -0.08, 0.02, 0.01, -0.02))
    (True, 5)
    """
    k = _finite_k(k)
    used = {i for i in range(5) if k[i] != 0.0}
    if not used:
        return None
    fits = [m for m, free in DISTORTION_MODELS.items() if used <= set(free)]
    return min(fits, key=lambda m: len(DISTORTION_MODELS[m]))


def nominal_focal_px(image_size: tuple[int, int], field_of_view_deg: float = 30.0) -> float:
    """Return the focal length in pixels of a camera whose horizontal field is ``field_of_view_deg``.

    Used as the default distortion normalisation for an image of size ``(W, H)``: an
    ETDRS field is 30 degrees wide.

    >>> round(nominal_focal_px((1000, 1000)), 1)
    1866.0
    """
    image_size = check.image_size(image_size, "image_size")
    fov = check.positive_float(field_of_view_deg, "field_of_view_deg")
    if not fov < 180.0:
        raise InputError(f"field_of_view_deg must be between 0 and 180 degrees, got {field_of_view_deg!r}")
    return focal_px_of_field(max(image_size), fov)


def focal_px_of_field(length_px: float, field_of_view_deg: float) -> float:
    """Return the focal length (px) of a pinhole camera whose field ``field_of_view_deg`` spans ``length_px``.

    >>> round(focal_px_of_field(1000.0, 30.0), 1)
    1866.0
    """
    return float(0.5 * length_px / np.tan(np.radians(field_of_view_deg) / 2.0))


def field_of_view_deg_of_focal(length_px: float, focal_px: float) -> float:
    """Return the field (degrees) that ``length_px`` spans in a pinhole camera of ``focal_px``: the inverse of
    :func:`focal_px_of_field`.

    >>> round(field_of_view_deg_of_focal(1000.0, focal_px_of_field(1000.0, 30.0)), 9)
    30.0
    """
    return float(np.degrees(2.0 * np.arctan(0.5 * float(length_px) / float(focal_px))))


@dataclass(frozen=True)
class DistortionFrame:
    """Image centre ``center_px`` (x, y) and normalisation ``scale_px`` of the distortion model."""

    center_px: tuple[float, float]
    scale_px: float

    @classmethod
    def for_image(cls, image_size: tuple[int, int], scale_px: float | None = None) -> "DistortionFrame":
        """Return the frame centred on an image of ``(W, H)`` pixels (origin at the top-left pixel centre)."""
        w, h = image_size = check.image_size(image_size, "image_size")
        scale = nominal_focal_px(image_size) if scale_px is None else check.positive_float(scale_px, "scale_px")
        return cls(((w - 1) / 2.0, (h - 1) / 2.0), scale)

    def normalise(self, xy_px: np.ndarray) -> np.ndarray:
        """Return normalised coordinates of pixel coordinates ``xy_px`` (..., 2)."""
        return (np.asarray(xy_px, float) - np.asarray(self.center_px)) / self.scale_px

    def to_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Return pixel coordinates of normalised coordinates ``uv`` (..., 2)."""
        return np.asarray(uv, float) * self.scale_px + np.asarray(self.center_px)


def _full_k(k: np.ndarray) -> np.ndarray:
    """Shape check only: the bundle adjustment evaluates trial steps that may be non-finite."""
    k = np.asarray(k, float)
    if k.shape != (5,):
        raise InputError(f"distortion coefficients must have 5 entries kc1..kc5, got shape {k.shape}")
    return k


def _finite_k(k) -> np.ndarray:
    k = check.finite_array(k, "k", shape=(5,))
    return k


def _check_frame(frame) -> "DistortionFrame":
    if not isinstance(frame, DistortionFrame):
        raise InputError(f"frame must be a DistortionFrame, got {type(frame).__name__}")
    return frame


def _as_points(uv) -> tuple[np.ndarray, tuple]:
    """Return ``uv`` (..., 2) as a contiguous, writeable (N, 2) float array for the kernels (one compiled
    version for every caller), and its leading shape."""
    uv = np.asarray(uv, float)
    return np.require(uv.reshape(-1, 2), requirements=("C", "W")), uv.shape[:-1]


def distort_normalised(uv: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Apply eq. 13-14 to normalised coordinates ``uv`` (..., 2) with ``k = kc1..kc5``.

    >>> distort_normalised(np.array([0.5, 0.0]), [0.1, 0, 0, 0, 0])
    array([0.5125, 0.    ])
    """
    from retinalib.geometry import _kernels  # numba loads at the first use (see geometry.rotation)

    k = np.require(_full_k(k), requirements=("C", "W"))
    points, lead = _as_points(uv)
    return _kernels.distort_many(points, k).reshape(lead + (2,))


def distortion_jacobians(uv: np.ndarray, k: np.ndarray, which=(0, 1, 2, 3, 4), with_value: bool = False):
    """Return d(distorted)/d(uv) (..., 2, 2) and d(distorted)/d(kc[which]) (..., 2, len(which)).

    With ``with_value`` the distorted coordinates come first (one pass for the bundle adjustment).
    """
    from retinalib.geometry import _kernels

    k = np.require(_full_k(k), requirements=("C", "W"))
    points, lead = _as_points(uv)
    value, j_uv, j_k = _kernels.distort_many_jacobians(points, k)
    j_uv = j_uv.reshape(lead + (2, 2))
    j_k = np.ascontiguousarray(j_k[:, :, list(which)]).reshape(lead + (2, len(which)))  # C order, as numpy built it
    if with_value:
        return value.reshape(lead + (2,)), j_uv, j_k
    return j_uv, j_k


def undistort_normalised(uv_d: np.ndarray, k: np.ndarray, iterations: int = 20, start=None) -> np.ndarray:
    """Invert :func:`distort_normalised` by Newton's method (exact to ~1e-12 for moderate k).

    ``start`` (same shape as ``uv_d``) is where Newton begins, by default at ``uv_d``; the
    stereo rig's Jacobian starts at the exact answer of the estimated rig, so that the few
    steps a perturbed rig needs converge to rounding.

    >>> k = [0.03, -0.08, 0.02, 0.01, -0.02]
    >>> uv = np.array([[0.2, -0.1], [0.4, 0.3]])
    >>> bool(np.allclose(undistort_normalised(distort_normalised(uv, k), k), uv))
    True
    """
    uv_d = check.as_real_array(uv_d, "uv_d")
    k = _finite_k(k)
    iterations = check.positive_int(iterations, "iterations")
    uv = uv_d.copy() if start is None else np.array(start, float).reshape(uv_d.shape)
    for _ in range(iterations):
        value, j_uv, _ = distortion_jacobians(uv, k, with_value=True)
        resid = value - uv_d
        if np.max(np.abs(resid), initial=0.0) < 1e-14:
            break
        uv = uv - np.linalg.solve(j_uv, resid[..., None])[..., 0]
    return uv


def kc_from_opencv(dist) -> np.ndarray:
    """Return OpenCV's distortion vector (k1, k2, p1, p2, k3[, ...]) as this module's kc1..kc5 (k1, k2, k3, p1, p2).

    Both act on coordinates normalised by the focal length, so for square pixels the mapping is
    a reordering. Missing trailing coefficients are zero; OpenCV's rational and prism terms
    (k4.. onwards) have no kc counterpart and are ignored here (callers that must refuse them do).

    >>> kc_from_opencv([0.1, -0.2, 0.01, 0.02, 0.3]).tolist()
    [0.1, -0.2, 0.3, 0.01, 0.02]
    """
    d = np.zeros(5)
    values = np.asarray(dist, float).ravel()[:5]
    d[:len(values)] = values
    return d[[0, 1, 4, 2, 3]]


def opencv_from_kc(kc) -> np.ndarray:
    """Return kc1..kc5 as OpenCV's (k1, k2, p1, p2, k3), the inverse of :func:`kc_from_opencv`.

    >>> opencv_from_kc([0.1, -0.2, 0.3, 0.01, 0.02]).tolist()
    [0.1, -0.2, 0.01, 0.02, 0.3]
    """
    return np.asarray(_full_k(kc), float)[[0, 1, 3, 4, 2]]


def distort_pixels(xy_px: np.ndarray, k: np.ndarray, frame: DistortionFrame) -> np.ndarray:
    """Apply the distortion to pixel coordinates ``xy_px`` (..., 2) in ``frame``."""
    xy_px = _check_xy(xy_px, "xy_px")
    return _check_frame(frame).to_pixels(distort_normalised(frame.normalise(xy_px), _finite_k(k)))


def undistort_pixels(xy_px: np.ndarray, k: np.ndarray, frame: DistortionFrame) -> np.ndarray:
    """Remove the distortion from pixel coordinates ``xy_px`` (..., 2) in ``frame``."""
    xy_px = _check_xy(xy_px, "xy_px")
    return _check_frame(frame).to_pixels(undistort_normalised(frame.normalise(xy_px), k))


def _check_xy(xy, name) -> np.ndarray:
    """Return coordinates (..., 2) as floats; NaN (a point not seen) is allowed, inf is not."""
    xy = check.as_real_array(xy, name)
    if xy.ndim < 1 or xy.shape[-1] != 2:
        raise InputError(f"{name} must have shape (..., 2), got {xy.shape}")
    if np.isinf(xy).any():
        idx = tuple(int(i) for i in np.argwhere(np.isinf(xy))[0])
        raise InputError(f"{name}: infinite value at index {idx}")
    return xy


def expand_coefficients(free: np.ndarray, model: int | None) -> np.ndarray:
    """Return kc1..kc5 with the ``free`` coefficients of ``model`` in place, zeros elsewhere.

    >>> expand_coefficients(np.array([0.1]), 2)
    array([0.1, 0. , 0. , 0. , 0. ])
    """
    k = np.zeros(5)
    if model is not None:
        idx = list(model_indices(model))
        free = check.finite_array(free, "free", shape=(len(idx),))
        k[idx] = free
    return k
