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

The pyramid reaches motions of a few pixels at the coarsest level; beyond that (a fast
turn, a large step) the linearisation converges to a wrong motion. :func:`sparse_motion`
gives a start from the data that does not depend on the motion's size: SIFT features of the
first image with their depth, matched in the second, and the camera pose by PnP with RANSAC.
The direct method then refines it; the pipeline compares both (see
:mod:`retinalib.dense.reliability`).

Lengths are in the depth's unit (the rig's): nothing here assumes millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from retinalib import validation as check
from retinalib.dense.features import feature_image, image_noise_sigma, sift
from retinalib.errors import InputError
from retinalib.geometry import camera
from retinalib.geometry.rotation import rotation_angle_deg, rotation_from_vector, rotation_vector

__all__ = ["MIN_PIXELS", "MotionEstimate", "SparseMotion", "estimate_motion", "rotation_angle_deg",
           "rotation_from_vector", "sparse_motion"]

#: Fewest pixels the full-resolution solve may rest on (six unknowns, but a handful of pixels is no estimate).
MIN_PIXELS = 200
#: Side (px) of the blocks within which a stereo depth map's errors are taken as one shared error when they are
#: propagated into the motion's covariance. Measured on the house (320 x 240, improved matcher): the disparity
#: errors of pixels 1, 2, 4, 8, 16 and 32 px apart correlate by 0.64, 0.35, 0.19, 0.09, 0.07 and 0.06, an
#: effective correlated area of about 200 px^2, a 14 px square.
DEPTH_ERROR_BLOCK_PX = 16


@dataclass(frozen=True)
class MotionEstimate:
    """Motion ``X' = R X + t`` between two frames with its 6 x 6 covariance (rotation vector rad, then translation).

    The covariance is eq. 11's ``s^2 (A^T W A)^-1`` of a left perturbation at the second
    camera's centre, ``X' -> exp([dw]x) X' + dt`` (``dw`` in rad, ``dt`` in the depth's unit),
    plus, when the depth map's sigma was given, the part its errors bring (``depth_covariance``,
    included in ``covariance``).
    ``residual_sigma`` is the robust residual's standard deviation and ``noise_sigma`` the
    images' own noise (grey levels); ``texture_sigma`` the grey-level spread of the pixels used;
    ``flow_px`` the median image motion of those pixels and ``correction_px`` the median distance
    the solve moved them from the start it was given (px, full resolution).
    """

    rotation: np.ndarray
    translation: np.ndarray
    covariance: np.ndarray
    residual_sigma: float
    n_pixels: int
    iterations: int
    noise_sigma: float = float("nan")
    texture_sigma: float = float("nan")
    flow_px: float = float("nan")
    correction_px: float = float("nan")
    depth_covariance: np.ndarray | None = None

    @property
    def rotation_vector(self) -> np.ndarray:
        return rotation_vector(self.rotation)


def _sample(image, x, y):
    """Bilinear samples of ``image`` at float pixel positions ``x``, ``y`` (1-D); NaN outside."""
    h, w = image.shape
    n = len(x)
    if n == 0:  # cv2.remap refuses an empty map (a model without vertices, e.g. a mesh grown from nothing yet)
        return np.zeros(0)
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
    points = camera.back_project(xx, yy, zz, focal_px, principal_px)
    return points, image[yy, xx].astype(float), np.stack([gx[yy, xx], gy[yy, xx]], axis=1).astype(float)


def _solve_level(points, values, grad_from, target, focal_px, principal_px, rotation, translation, iterations, tol):
    """Gauss-Newton iterations of eq. 11 at one pyramid level.

    Returns (R, t, normal matrix, sigma, mask of the pixels used, the last linearisation, iterations);
    the linearisation holds the Jacobian rows ``a``, the weights ``w`` and ``grad`` = dI'/dX' of the pixels used.
    """
    gx = cv2.Sobel(target, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(target, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    ata, sigma, it = np.eye(6), np.nan, 0
    ok, last = np.zeros(len(points), bool), {}
    for it in range(1, iterations + 1):
        xp = points @ rotation.T + translation
        z = xp[:, 2]
        u, v = camera.project(xp, focal_px, principal_px)
        i2, ix, iy = _sample(target, u, v), _sample(gx, u, v), _sample(gy, u, v)
        ok = np.isfinite(i2) & np.isfinite(ix) & np.isfinite(iy) & (z > 0)
        if ok.sum() < 12:
            raise InputError(f"motion estimation: only {int(ok.sum())} pixels remain in view; the frames do not "
                             "overlap or the depth is wrong")
        r = (values - i2)[ok]
        xo, yo, zo = xp[ok, 0], xp[ok, 1], z[ok]
        # d(u, v)/dX' (2 x 3 per pixel) times dX'/d(dw, dt) = [-[X']x | I]: the perturbation
        # exp([dw]x) X' + dt acts at the second camera's centre, as the update below applies it
        du = np.stack([focal_px / zo, np.zeros_like(zo), -focal_px * xo / zo**2], axis=1)
        dv = np.stack([np.zeros_like(zo), focal_px / zo, -focal_px * yo / zo**2], axis=1)
        # the mean of both images' gradients (as in ESM): noise in one image's gradient alone biases the
        # motion towards zero (errors in variables), the mean halves that noise and converges faster
        gxm, gym = 0.5 * (ix[ok] + grad_from[ok, 0]), 0.5 * (iy[ok] + grad_from[ok, 1])
        grad = gxm[:, None] * du + gym[:, None] * dv  # (n, 3): d I' / d X'
        a = np.concatenate([np.cross(xp[ok], grad), grad], axis=1)  # d I'/d dw = X' x grad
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
        sigma = float(np.sqrt(np.sum(w * r**2) / max(np.sum(w) - 6.0, 1.0)))
        last = {"a": a, "w": w, "grad": grad}
        if np.linalg.norm(step[:3]) < tol and np.linalg.norm(step[3:]) < tol * float(np.median(zo)):
            break
    return rotation, translation, ata, sigma, ok, last, it


def _depth_error_term(points, pixels_xy, rotation, jac, weights, grad, depth_sigma, block_px: int):
    """``sum_b g_b g_b^T``: the depth map's errors seen by the normal equations, one shared error per block.

    A pixel's depth error ``e_Z`` moves its predicted position, changing its residual by
    ``d e_Z`` with ``d = dI'/dX' . R ray``. Errors shared within a ``block_px`` block (the
    matcher's correlated errors) contribute ``g_b = sum_{i in b} w_i a_i d_i sigma_Z,i`` each; the
    motion's covariance gains ``N^-1 (sum_b g_b g_b^T) N^-1``.
    """
    ray = points / points[:, 2:3]
    d = np.einsum("ni,ni->n", grad, ray @ rotation.T)
    contrib = jac * (weights * d * depth_sigma)[:, None]
    cols = 1 + int(pixels_xy[:, 0].max()) // block_px
    _, index = np.unique((pixels_xy[:, 1] // block_px) * cols + pixels_xy[:, 0] // block_px, return_inverse=True)
    g = np.zeros((index.max() + 1, 6))
    np.add.at(g, index, contrib)
    return g.T @ g


def estimate_motion(image_from, depth_from, image_to, focal_px: float, principal_px, levels: int = 4,
                    initial=None, iterations: int = 12, min_gradient: float | None = None,
                    max_depth_step: float = 0.02, tol: float = 1e-7, smooth_px: float = 0.0,
                    depth_sigma=None) -> MotionEstimate:
    """Estimate the camera motion ``X_to = R X_from + t`` from two grey images and the first one's depth.

    Parameters
    ----------
    image_from, image_to
        Grey images (H, W) of the same camera, any intensity scale (float or uint8).
    depth_from
        Depth Z (H, W) of ``image_from`` (any length unit, the translation comes out in it; inf
        or NaN where unknown).
    focal_px, principal_px
        The (rectified) camera's intrinsics at full resolution.
    levels
        Pyramid levels, coarse to fine (each halves the image); 1 = full resolution only.
    initial
        Starting ``(R, t)``, e.g. :func:`sparse_motion`'s or the previous frame's motion;
        identity by default.
    min_gradient
        Pixels with a smaller gradient magnitude (image units per px) are not used; default
        three times the noise level of :func:`image_noise_sigma`.
    smooth_px
        Standard deviation (px) of a Gaussian applied to both images first: noisy gradients
        in the linearisation bias the motion towards zero (errors in variables).
    max_depth_step
        Pixels whose 3 x 3 neighbourhood spans more than this relative depth are left out
        (depth edges, where the motion field is not smooth).
    depth_sigma
        Standard deviation (H, W) of ``depth_from`` when known (a stereo depth map's). Its errors
        are propagated into the covariance (:func:`_depth_error_term`): eq. 11 alone treats every
        residual as independent noise, but a stereo depth map's errors are shared by neighbouring
        pixels and move the estimate as one.
    """
    a = check.as_real_array(image_from, "image_from", shape=(None, None)).astype(np.float32)
    b = check.as_real_array(image_to, "image_to", shape=(None, None)).astype(np.float32)
    z = np.asarray(depth_from, float)
    if a.shape != b.shape or z.shape != a.shape:
        raise InputError(f"motion estimation: image_from {a.shape}, image_to {b.shape} and depth {z.shape} must have "
                         "the same shape")
    focal_px = check.positive_float(focal_px, "focal_px")
    levels = check.positive_int(levels, "levels")
    noise = image_noise_sigma(a)
    if smooth_px > 0:  # noise in the gradients biases the estimate (errors in variables): smooth both images
        a, b = (cv2.GaussianBlur(im, (0, 0), smooth_px) for im in (a, b))
    if min_gradient is None:
        min_gradient = 3.0 * (image_noise_sigma(a) if smooth_px > 0 else noise) + 1e-6
    rotation, translation = (np.eye(3), np.zeros(3)) if initial is None else (np.asarray(initial[0], float),
                                                                               np.asarray(initial[1], float))
    start = (rotation, translation)
    pyramid = [(a, b, z, 1.0)]
    for _ in range(levels - 1):
        pa, pb, pz, s = pyramid[-1]
        pyramid.append((cv2.pyrDown(pa), cv2.pyrDown(pb), _half_depth(pz), s * 0.5))
    total, full = 0, None
    for pa, pb, pz, s in reversed(pyramid):
        h, w = pa.shape
        if pz.shape != (h, w):  # pyrDown rounds odd sizes up
            pz = np.pad(pz, ((0, max(h - pz.shape[0], 0)), (0, max(w - pz.shape[1], 0))), constant_values=np.nan)[:h, :w]
        f, c = focal_px * s, ((principal_px[0] + 0.5) * s - 0.5, (principal_px[1] + 0.5) * s - 0.5)
        pts, vals, grads = _pixels(pz, pa, f, c, min_gradient * (1.0 if s == 1.0 else 0.5), max_depth_step)
        if len(pts) < (12 if s == 1.0 else MIN_PIXELS):  # a coarse level with few pixels is a guess: skip it
            continue
        rotation, translation, ata, sigma, ok, linear, its = _solve_level(pts, vals, grads, pb, f, c, rotation,
                                                                          translation, iterations, tol)
        total += its
        if s == 1.0:
            full = (pts, vals, ata, sigma, ok, linear)
    if total == 0 or full is None:
        raise InputError("motion estimation: no pixel has both a depth and an image gradient above the noise "
                         "(a textureless frame?)")
    pts, vals, ata, sigma, ok, linear = full
    if ok.sum() < MIN_PIXELS:
        raise InputError(f"motion estimation: only {int(ok.sum())} pixels with depth and gradient at full resolution "
                         f"(at least {MIN_PIXELS} needed): too little texture or depth in the first frame")
    x0, y0 = camera.project(pts, focal_px, principal_px)
    try:
        n_inv = np.linalg.inv(ata)
    except np.linalg.LinAlgError:
        raise InputError("motion estimation: singular normal equations at full resolution") from None
    cov, extra = sigma**2 * n_inv, None
    if depth_sigma is not None:
        sz = np.asarray(depth_sigma, float)
        if sz.shape != z.shape:
            raise InputError(f"motion estimation: depth_sigma {sz.shape} must have the depth's shape {z.shape}")
        pixels = np.stack([np.round(x0), np.round(y0)], axis=1).astype(int)[ok]
        s_used = sz[pixels[:, 1], pixels[:, 0]]
        known = np.isfinite(s_used)
        s_used = np.where(known, s_used, np.median(s_used[known]) if known.any() else 0.0)
        extra = n_inv @ _depth_error_term(pts[ok], pixels, rotation, linear["a"], linear["w"], linear["grad"], s_used,
                                          DEPTH_ERROR_BLOCK_PX) @ n_inv
        extra = 0.5 * (extra + extra.T)
        cov = cov + extra
    cov = 0.5 * (cov + cov.T)
    u1, v1 = camera.project(pts[ok] @ rotation.T + translation, focal_px, principal_px)
    us, vs = camera.project(pts[ok] @ start[0].T + start[1], focal_px, principal_px)
    flow = float(np.median(np.hypot(u1 - x0[ok], v1 - y0[ok])))
    correction = float(np.median(np.hypot(u1 - us, v1 - vs)))
    return MotionEstimate(rotation, translation, cov, sigma, int(ok.sum()), total, noise_sigma=noise,
                          texture_sigma=float(np.std(vals[ok])), flow_px=flow, correction_px=correction,
                          depth_covariance=extra)


@dataclass(frozen=True)
class SparseMotion:
    """Motion ``X_to = R X_from + t`` from sparse features by PnP: the start of the direct method.

    ``n_matches`` feature matches passed the ratio test and had a depth; ``n_inliers`` agree with
    the pose to ``reprojection_px``; ``rms_px`` is the inliers' reprojection RMS.
    """

    rotation: np.ndarray
    translation: np.ndarray
    n_matches: int
    n_inliers: int
    rms_px: float


#: Fewest PnP inliers for a sparse start (six unknowns; fewer is no evidence).
MIN_SPARSE_INLIERS = 25


def sparse_motion(image_from, depth_from, image_to, focal_px: float, principal_px, max_features: int = 1000,
                  ratio: float = 0.8, reprojection_px: float = 2.0) -> SparseMotion | None:
    """Estimate the motion from SIFT features of ``image_from`` with depth, matched in ``image_to`` (PnP, RANSAC).

    Independent of the motion's size (the direct method's basin is a few pixels at its
    coarsest level); None when fewer than :data:`MIN_SPARSE_INLIERS` matches agree. Features on
    a depth edge (the 3 x 3 depth spread above 2 %) are not used. OpenCV's RANSAC draws from its
    own fixed-seed generator, so the result is reproducible.
    """
    a, b = feature_image(image_from), feature_image(image_to)
    z = np.asarray(depth_from, float)
    detector = sift(max_features)
    ka, da = detector.detectAndCompute(a, None)
    kb, db = detector.detectAndCompute(b, None)
    if da is None or db is None or len(ka) < MIN_SPARSE_INLIERS or len(kb) < MIN_SPARSE_INLIERS:
        return None
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    if len(good) < MIN_SPARSE_INLIERS:
        return None
    pa = np.array([ka[m.queryIdx].pt for m in good], float)
    pb = np.array([kb[m.trainIdx].pt for m in good], float)
    zf = np.where(np.isfinite(z), z, np.nan).astype(np.float32)
    za = _sample(zf, pa[:, 0], pa[:, 1])
    lo = -cv2.dilate(-np.nan_to_num(zf, nan=np.inf), np.ones((3, 3), np.uint8))
    hi = cv2.dilate(np.nan_to_num(zf, nan=0.0), np.ones((3, 3), np.uint8))
    xi = np.clip(np.round(pa[:, 0]).astype(int), 0, z.shape[1] - 1)
    yi = np.clip(np.round(pa[:, 1]).astype(int), 0, z.shape[0] - 1)
    smooth = (hi[yi, xi] - lo[yi, xi]) <= 0.02 * za
    keep = np.isfinite(za) & (za > 0) & smooth
    if keep.sum() < MIN_SPARSE_INLIERS:
        return None
    cx, cy = principal_px
    obj = camera.back_project(pa[keep, 0], pa[keep, 1], za[keep], focal_px, principal_px)
    k = np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])
    found, rvec, tvec, inliers = cv2.solvePnPRansac(obj, pb[keep], k, None, reprojectionError=float(reprojection_px),
                                                    iterationsCount=500, confidence=0.999,
                                                    flags=cv2.SOLVEPNP_EPNP)
    if not found or inliers is None or len(inliers) < MIN_SPARSE_INLIERS:
        return None
    idx = inliers.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[idx], pb[keep][idx], k, None, rvec, tvec)
    proj = cv2.projectPoints(obj[idx], rvec, tvec, k, None)[0].reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((proj - pb[keep][idx]) ** 2, axis=1))))
    return SparseMotion(rotation_from_vector(rvec), tvec.ravel(), int(keep.sum()), len(idx), rms)
