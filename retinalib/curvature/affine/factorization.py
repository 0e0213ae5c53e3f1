"""Affine factorization (Tomasi-Kanade) and the affine gauge used by bundle adjustment.

Affine cameras are stored as ``(v, 2, 4)`` arrays ``[A | t]``: image = A X + t.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinalib import validation as check
from retinalib.errors import InputError

#: W's third singular value below this fraction of the first means rank < 3.
RANK_TOLERANCE = 1e-6


@dataclass
class AffineReconstruction:
    """Affine cameras (v, 2, 4), points (n, 3), and the singular values of the centred W."""

    cameras: np.ndarray
    points: np.ndarray
    singular_values: np.ndarray

    def project(self) -> np.ndarray:
        """Return the image points (v, n, 2) these cameras and points predict."""
        return project_affine(self.cameras, self.points)


def project_affine(cameras: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Return ``A_i X_j + t_i`` for cameras (v, 2, 4) and points (n, 3), shape (v, n, 2).

    Shapes are checked, values are not (the bundle adjustment calls it on trial steps).
    """
    if np.ndim(cameras) != 3 or np.shape(cameras)[1:] != (2, 4):
        raise InputError(f"cameras must have shape (views, 2, 4), got {np.shape(cameras)}")
    if np.ndim(points) != 2 or np.shape(points)[1] != 3:
        raise InputError(f"points must have shape (n, 3), got {np.shape(points)}")
    return np.matmul(points, cameras[:, :, :3].transpose(0, 2, 1)) + cameras[:, None, :, 3]


def measurement_matrix(observations_px: np.ndarray) -> np.ndarray:
    """Return W (2v x n) of observations (v, n, 2): rows x_1, y_1, x_2, y_2, ..."""
    observations_px = check.as_real_array(observations_px, "observations_px", shape=(None, None, 2))
    v, n, _ = observations_px.shape
    return observations_px.transpose(0, 2, 1).reshape(2 * v, n)


def factorize(observations_px: np.ndarray) -> AffineReconstruction:
    """Return the rank-3 affine factorization W = P M of the centred measurements.

    Raises :class:`InputError` when W has rank below 3 (coplanar or collinear points,
    or views without parallax). The result is put in the gauge of :func:`canonical_gauge`.

    >>> rng = np.random.default_rng(0)
    >>> cams = rng.normal(size=(3, 2, 4)); pts = rng.normal(size=(10, 3))
    >>> rec = factorize(project_affine(cams, pts))
    >>> bool(np.allclose(rec.project(), project_affine(cams, pts)))
    True
    """
    observations_px = validate_observations(observations_px, "observations_px", min_points=4)
    w = measurement_matrix(observations_px)
    t = w.mean(axis=1)
    u, s, vt = np.linalg.svd(w - t[:, None], full_matrices=False)
    scale = s[0] if s.size and s[0] > 0 else 1.0
    if s.size < 3 or s[2] < RANK_TOLERANCE * scale:
        rank = int(np.sum(s > RANK_TOLERANCE * scale))
        what = "collinear" if rank <= 1 else "coplanar"
        raise InputError(
            f"correspondences are degenerate: the centred measurement matrix has rank {rank} < 3 "
            f"(points {what}, or images without parallax); a 3-D reconstruction is impossible"
        )
    root = np.sqrt(s[:3])
    p = u[:, :3] * root
    m = (vt[:3].T * root)
    v = observations_px.shape[0]
    cameras = np.concatenate([p.reshape(v, 2, 3), t.reshape(v, 2, 1)], axis=2)
    cameras, points = canonical_gauge(cameras, m)
    return AffineReconstruction(cameras, points, s)


def apply_affine(cameras: np.ndarray, points: np.ndarray, h: np.ndarray, h_t: np.ndarray):
    """Return cameras and points after the change of frame X' = H X + h_t (images unchanged)."""
    h_inv = np.linalg.inv(h)
    a = cameras[:, :, :3] @ h_inv
    t = cameras[:, :, 3] - np.einsum("irc,c->ir", a, h_t)
    return np.concatenate([a, t[:, :, None]], axis=2), points @ h.T + h_t


def canonical_gauge(cameras: np.ndarray, points: np.ndarray):
    """Return cameras and points in the frame where camera 0 is ``[I_2 0 | t_0]`` and points are centred.

    The third axis is camera 0's viewing direction, scaled like the other two, so point
    coordinates are in image-0 pixels plus a depth of comparable size.
    """
    a0 = cameras[0, :, :3]
    h_inv = np.empty((3, 3))
    h_inv[:, :2] = np.linalg.pinv(a0)
    null = np.linalg.svd(a0)[2][2]
    h_inv[:, 2] = null * np.linalg.norm(h_inv[:, :2], axis=0).mean()
    centroid = points.mean(axis=0)
    h = np.linalg.inv(h_inv)
    return apply_affine(cameras, points, h, -h @ centroid)


def affine_singular_value_ratio(observations_px: np.ndarray) -> float:
    """Return sigma_4 / sigma_3 of the centred W: ~0 for affine data, large under perspective."""
    observations_px = validate_observations(observations_px, "observations_px", min_points=4)
    w = measurement_matrix(observations_px)
    s = np.linalg.svd(w - w.mean(axis=1, keepdims=True), compute_uv=False)
    if s.size < 4:
        return 0.0
    return float(s[3] / s[2])


def validate_observations(observations_px: np.ndarray, where: str = "observations", min_views: int = 2,
                          min_points: int = 6) -> np.ndarray:
    """Return observations as a float (v, n, 2) array after type, shape and finiteness checks."""
    obs = check.as_real_array(observations_px, where)
    if obs.ndim != 3 or obs.shape[2] != 2:
        raise InputError(f"{where}: expected an array (views, points, 2), got shape {obs.shape}")
    if obs.shape[0] < min_views or obs.shape[1] < min_points:
        raise InputError(f"{where}: need at least {min_views} views and {min_points} points, "
                         f"got {obs.shape[0]} x {obs.shape[1]}")
    bad = ~np.isfinite(obs)
    if bad.any():
        i, j, c = np.argwhere(bad)[0]
        raise InputError(f"{where}: non-finite value in view {i}, point {j}, coordinate {'xy'[c]}")
    return obs
