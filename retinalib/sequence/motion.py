"""Direct camera-motion estimation from image gradients and depth (Koch 1995, eq. 8-11).

Between two frames of the left camera, the rigid motion ``X' = R X + t`` (points in camera
coordinates, mm) moves a pixel ``x`` of known depth ``Z`` to ``x' = pi(K (R Z K^-1 x~ + t))``.
Brightness constancy ``I'(x') = I(x)`` linearised in the six motion parameters gives one
equation per pixel (the optical-flow constraint of eq. 8 with the flow written as the
motion field of eq. 9-10):

    grad I'(x') . J_x(x) [dw; dt] = I(x) - I'(x'),

stacked over every pixel whose gradient is above the noise level, and solved as a
Gauss-Markov estimate (eq. 11): ``[dw; dt] = (A^T W A)^-1 A^T W r`` with covariance
``sigma^2 (A^T W A)^-1``, ``sigma^2`` the weighted residual variance. The linearisation is
iterated (the second image is re-sampled at the current ``x'``) and run coarse to fine on
an image pyramid, so motions of several pixels converge. Robust (Huber) weights keep
occlusions and depth edges from pulling the estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from retinalib import validation as check
from retinalib.errors import InputError


#: Fewest pixels the full-resolution solve may rest on (six unknowns, but a handful of pixels is no estimate).
MIN_PIXELS = 200


@dataclass(frozen=True)
class MotionEstimate:
    """Motion ``X' = R X + t`` between two frames with its 6 x 6 covariance (rotation vector rad, then mm)."""

    rotation: np.ndarray
    translation_mm: np.ndarray
    covariance: np.ndarray
    residual_sigma: float  # grey levels (image units) of the final weighted residuals
    n_pixels: int
    iterations: int

    @property
    def rotation_vector(self) -> np.ndarray:
        return cv2.Rodrigues(self.rotation)[0].ravel()


def rotation_from_vector(w) -> np.ndarray:
    """Return the rotation matrix exp([w]x) of a rotation vector ``w`` (rad)."""
    return cv2.Rodrigues(np.asarray(w, float).reshape(3, 1))[0]


def rotation_angle_deg(rotation) -> float:
    """Return the angle (degrees) of a rotation matrix, e.g. of ``R_estimated @ R_true.T`` (an error).

    >>> round(rotation_angle_deg(rotation_from_vector([0.0, 0.0, np.radians(4.0)])), 9)
    4.0
    """
    return float(np.degrees(np.arccos(np.clip((np.trace(np.asarray(rotation, float)) - 1.0) / 2.0, -1.0, 1.0))))


def _sample(image, x, y):
    """Bilinear samples of ``image`` at float pixel positions ``x``, ``y`` (1-D); NaN outside."""
    h, w = image.shape
    n = len(x)
    pad = -n % 1024  # remap wants maps under 32767 rows: fold the list into 1024 columns
    mx = np.pad(np.asarray(x, np.float32), (0, pad)).reshape(-1, 1024)
    my = np.pad(np.asarray(y, np.float32), (0, pad)).reshape(-1, 1024)
    out = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    out = out.ravel()[:n].astype(float)
    return np.where((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1), out, np.nan)


def _half_depth(z):
    """Depth at half resolution: the mean of the finite depths in each 2 x 2 block (NaN where none)."""
    h, w = z.shape
    zz = z[: h - h % 2, : w - w % 2].reshape(h // 2, 2, w // 2, 2)
    ok = np.isfinite(zz)
    count = ok.sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, np.where(ok, zz, 0.0).sum(axis=(1, 3)) / count, np.nan)


def _pixels(depth_mm, image, focal_px, principal_px, min_gradient, max_depth_step):
    """Pixels used at one level: finite depth, gradient above the noise, no depth edge nearby."""
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    z = np.where(np.isfinite(depth_mm), depth_mm, np.nan).astype(np.float32)
    zmax = cv2.dilate(np.nan_to_num(z, nan=0.0), np.ones((3, 3), np.uint8))
    zmin = -cv2.dilate(-np.nan_to_num(z, nan=np.inf), np.ones((3, 3), np.uint8))
    smooth = (zmax - zmin) <= max_depth_step * z
    use = np.isfinite(z) & smooth & (np.hypot(gx, gy) > min_gradient)
    yy, xx = np.nonzero(use)
    zz = z[yy, xx].astype(float)
    cx, cy = principal_px
    points = np.stack([(xx - cx) / focal_px * zz, (yy - cy) / focal_px * zz, zz], axis=1)
    return points, image[yy, xx].astype(float), np.stack([gx[yy, xx], gy[yy, xx]], axis=1).astype(float)


def _solve_level(points, values, grad_from, target, focal_px, principal_px, rotation, translation, iterations, tol):
    """Gauss-Newton iterations of eq. 11 at one pyramid level; returns (R, t, normal matrix, sigma, n, its)."""
    gx = cv2.Sobel(target, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(target, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    cx, cy = principal_px
    ata, sigma, n_used, it = np.eye(6), np.nan, 0, 0
    for it in range(1, iterations + 1):
        rx = points @ rotation.T
        xp = rx + translation
        z = xp[:, 2]
        u, v = focal_px * xp[:, 0] / z + cx, focal_px * xp[:, 1] / z + cy
        i2, ix, iy = _sample(target, u, v), _sample(gx, u, v), _sample(gy, u, v)
        ok = np.isfinite(i2) & np.isfinite(ix) & np.isfinite(iy) & (z > 0)
        if ok.sum() < 12:
            raise InputError(f"motion estimation: only {int(ok.sum())} pixels remain in view; the frames do not "
                             "overlap or the depth is wrong")
        r = (values - i2)[ok]
        xo, yo, zo, rxo = xp[ok, 0], xp[ok, 1], z[ok], rx[ok]
        # d(u, v)/dX' (2 x 3 per pixel) times dX'/d(dw, dt) = [-[R X]x | I]
        du = np.stack([focal_px / zo, np.zeros_like(zo), -focal_px * xo / zo**2], axis=1)
        dv = np.stack([np.zeros_like(zo), focal_px / zo, -focal_px * yo / zo**2], axis=1)
        # the mean of both images' gradients (as in ESM): noise in one image's gradient alone biases the
        # motion towards zero (errors in variables), the mean halves that noise and converges faster
        gxm, gym = 0.5 * (ix[ok] + grad_from[ok, 0]), 0.5 * (iy[ok] + grad_from[ok, 1])
        grad = gxm[:, None] * du + gym[:, None] * dv  # (n, 3): d I' / d X'
        a = np.concatenate([np.cross(rxo, grad), grad], axis=1)  # d I'/d dw = (R X) x grad
        scale = 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-12
        k = 1.345 * scale
        w = k / np.maximum(np.abs(r), k)  # Huber: 1 inside k, k/|r| beyond
        ata = (a * w[:, None]).T @ a
        try:
            step = np.linalg.solve(ata, (a * w[:, None]).T @ r)
        except np.linalg.LinAlgError:
            raise InputError("motion estimation: the image gradients do not determine the motion (singular normal "
                             "equations: too little texture, or frames that do not show the same scene)") from None
        rotation = rotation_from_vector(step[:3]) @ rotation
        translation = rotation_from_vector(step[:3]) @ translation + step[3:]
        n_used = int(ok.sum())
        sigma = float(np.sqrt(np.sum(w * r**2) / max(np.sum(w) - 6.0, 1.0)))
        if np.linalg.norm(step[:3]) < tol and np.linalg.norm(step[3:]) < tol * 1e3:
            break
    return rotation, translation, ata, sigma, n_used, it


def estimate_motion(image_from, depth_from_mm, image_to, focal_px: float, principal_px, levels: int = 4,
                    initial=None, iterations: int = 12, min_gradient: float | None = None,
                    max_depth_step: float = 0.02, tol: float = 1e-7, smooth_px: float = 0.0) -> MotionEstimate:
    """Estimate the camera motion ``X_to = R X_from + t`` from two grey images and the first one's depth.

    Parameters
    ----------
    image_from, image_to
        Grey images (H, W) of the same camera, any intensity scale (float or uint8).
    depth_from_mm
        Depth Z (H, W) of ``image_from`` (mm; inf or NaN where unknown).
    focal_px, principal_px
        The (rectified) camera's intrinsics at full resolution.
    levels
        Pyramid levels, coarse to fine (each halves the image); 1 = full resolution only.
    initial
        Starting ``(R, t)``, e.g. the previous frame's motion; identity by default.
    min_gradient
        Pixels with a smaller gradient magnitude (image units per px) are not used; default
        three times a noise level estimated from the image's Laplacian.
    smooth_px
        Standard deviation (px) of a Gaussian applied to both images first: noisy gradients
        in the linearisation bias the motion towards zero (errors in variables).
    max_depth_step
        Pixels whose 3 x 3 neighbourhood spans more than this relative depth are left out
        (depth edges, where the motion field is not smooth).
    """
    a = check.as_real_array(image_from, "image_from", shape=(None, None)).astype(np.float32)
    b = check.as_real_array(image_to, "image_to", shape=(None, None)).astype(np.float32)
    z = np.asarray(depth_from_mm, float)
    if a.shape != b.shape or z.shape != a.shape:
        raise InputError(f"motion estimation: image_from {a.shape}, image_to {b.shape} and depth {z.shape} must have "
                         "the same shape")
    focal_px = check.positive_float(focal_px, "focal_px")
    levels = check.positive_int(levels, "levels")
    if smooth_px > 0:  # noise in the gradients biases the estimate (errors in variables): smooth both images
        a, b = (cv2.GaussianBlur(im, (0, 0), smooth_px) for im in (a, b))
    if min_gradient is None:
        lap = cv2.Laplacian(a, cv2.CV_32F)
        min_gradient = 3.0 * 1.4826 * float(np.median(np.abs(lap))) / np.sqrt(20.0) + 1e-6
    rotation, translation = (np.eye(3), np.zeros(3)) if initial is None else (np.asarray(initial[0], float),
                                                                               np.asarray(initial[1], float))
    pyramid = [(a, b, z, 1.0)]
    for _ in range(levels - 1):
        pa, pb, pz, s = pyramid[-1]
        pyramid.append((cv2.pyrDown(pa), cv2.pyrDown(pb), _half_depth(pz), s * 0.5))
    total = 0
    for pa, pb, pz, s in reversed(pyramid):
        h, w = pa.shape
        if pz.shape != (h, w):  # pyrDown rounds odd sizes up
            pz = np.pad(pz, ((0, max(h - pz.shape[0], 0)), (0, max(w - pz.shape[1], 0))), constant_values=np.nan)[:h, :w]
        f, c = focal_px * s, ((principal_px[0] + 0.5) * s - 0.5, (principal_px[1] + 0.5) * s - 0.5)
        pts, vals, grads = _pixels(pz, pa, f, c, min_gradient * (1.0 if s == 1.0 else 0.5), max_depth_step)
        if len(pts) < (12 if s == 1.0 else MIN_PIXELS):  # a coarse level with few pixels is a guess: skip it
            continue
        rotation, translation, ata, sigma, n_used, its = _solve_level(pts, vals, grads, pb, f, c, rotation,
                                                                      translation, iterations, tol)
        total += its
    if total == 0:
        raise InputError("motion estimation: no pixel has both a depth and an image gradient above the noise "
                         "(a textureless frame?)")
    if n_used < MIN_PIXELS:
        raise InputError(f"motion estimation: only {n_used} pixels with depth and gradient at full resolution (at "
                         f"least {MIN_PIXELS} needed): too little texture or depth in the first frame")
    try:
        cov = sigma**2 * np.linalg.inv(ata)
    except np.linalg.LinAlgError:
        raise InputError("motion estimation: singular normal equations at full resolution") from None
    return MotionEstimate(rotation, translation, cov, sigma, n_used, total)
