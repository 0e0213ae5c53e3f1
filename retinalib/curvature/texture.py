"""Fig. 9 geometry: a fundus view traced onto the estimated sphere, from the estimate alone.

Everything here uses the *estimated* camera of a perspective reconstruction (rotation,
projection centre, focal length and the estimated lens distortion), never a renderer's
truth: a pixel ``x`` of view ``i`` is undistorted with the estimated ``k`` (eq. 13-14,
inverted), turned into the ray ``C_i + t R_i^T [u, v, 1]^T`` and intersected with the
fitted sphere. The retina is seen from inside the globe, so the far intersection is the
one on the retina. The mesh is a polar grid over the view's circular aperture, so its
border is the aperture's circle rather than a staircase of projected vertices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinalib import validation as check
from retinalib.errors import InputError
from retinalib.geometry.distortion import undistort_pixels


def angle_deg(a, b, center) -> float:
    """Return the angle (degrees) at ``center`` between the points ``a`` and ``b``.

    The fovea-optic-disc angle of table III is this angle with the sphere's centre.

    >>> round(angle_deg([1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 0.0]), 6)
    90.0
    """
    u = np.asarray(a, float) - np.asarray(center, float)
    v = np.asarray(b, float) - np.asarray(center, float)
    cos = u @ v / (np.linalg.norm(u) * np.linalg.norm(v))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def ray_sphere_hits(origins, directions, center, radius) -> tuple[np.ndarray, np.ndarray]:
    """Return the near and far intersections (..., 3) of rays with a sphere, NaN where a ray misses it.

    ``origins`` broadcast against ``directions`` (..., 3) (any length); the roots of
    ``|o + t d - c|^2 = r^2``, smaller first (the near one may lie behind the origin).
    """
    d = np.asarray(directions, float)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.asarray(center, float)
    oc = np.broadcast_to(np.asarray(origins, float), d.shape) - c
    b = np.sum(oc * d, axis=-1)
    disc = b * b - (np.sum(oc * oc, axis=-1) - float(radius) ** 2)
    root = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
    return oc + c + (-b - root)[..., None] * d, oc + c + (-b + root)[..., None] * d


def ray_sphere_far(origins, directions, center, radius) -> np.ndarray:
    """Return the far intersection (n, 3) of rays with a sphere, NaN where a ray misses it.

    ``origins`` (3,) or (n, 3), ``directions`` (n, 3) (any length). "Far" is the larger root
    of ``|o + t d - c|^2 = r^2``: for a camera inside the globe, the retina in front of it.

    >>> ray_sphere_far([0.0, 0.0, 0.0], [[0.0, 0.0, 1.0]], [0.0, 0.0, 0.0], 2.0).tolist()
    [[0.0, 0.0, 2.0]]
    """
    return ray_sphere_hits(origins, np.atleast_2d(np.asarray(directions, float)), center, radius)[1]


@dataclass(frozen=True)
class EstimatedView:
    """One view of a perspective reconstruction, in the result's length unit.

    ``rotation`` maps world to camera coordinates, ``center`` is the projection centre,
    ``focal_px`` / ``principal_px`` the pinhole and ``distortion_k`` (kc1..kc5, normalised
    by the focal length) the distortion the adjustment estimated.
    """

    rotation: np.ndarray
    center: np.ndarray
    focal_px: float
    principal_px: tuple[float, float]
    distortion_k: np.ndarray

    @classmethod
    def of(cls, result, view: int, intrinsics) -> "EstimatedView":
        """Return view ``view`` of a :class:`~retinalib.curvature.result.PerspectiveCurvatureResult`.

        ``intrinsics`` are the ones the reconstruction was given. Calibrated distortion, if any,
        was removed before the adjustment, so pixels must be undistorted with it first (use
        ``intrinsics.undistort_pixels``); this view then handles the estimated part only.
        """
        adj = result.adjustment
        n_views = adj.rotations.shape[0]
        if not check.is_int(view) or not 0 <= view < n_views:
            raise InputError(f"view must be an index 0..{n_views - 1} of the reconstruction, got {view!r}")
        return cls(np.asarray(adj.rotations[view], float), result.length_scale * np.asarray(adj.centers_mm[view]),
                   float(intrinsics.focal_px), tuple(float(v) for v in intrinsics.principal_px),
                   np.asarray(result.distortion_k, float))

    def rays(self, pixels_px) -> np.ndarray:
        """Return the world directions (n, 2 -> n, 3) of pixels, the estimated distortion removed."""
        from retinalib.geometry.distortion import DistortionFrame

        px = check.as_real_array(pixels_px, "pixels_px", shape=(None, 2))
        ideal = undistort_pixels(px, self.distortion_k, DistortionFrame(self.principal_px, self.focal_px))
        uv = (ideal - np.asarray(self.principal_px)) / self.focal_px
        return np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ self.rotation

    def on_sphere(self, pixels_px, center, radius) -> np.ndarray:
        """Return the points (n, 3) of the sphere that pixels of this view see."""
        return ray_sphere_far(self.center, self.rays(pixels_px), center, radius)


