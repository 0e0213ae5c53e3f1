"""A rectified stereo sequence to one fused model: stereo depth per frame, tracking, Kalman fusion.

Per frame k (Koch 1995, §3.3-§4): dense disparity of the rectified pair with its per-pixel
matching sigma (:func:`retinalib.stereo.matching.compute_disparity`), depth and its standard
deviation (eq. 4-7, matching term only: the rig's baseline and focal errors are one shared
scale of the whole sequence, not independent per frame), then the camera motion from frame
k-1 by the direct method (eq. 8-11, :mod:`retinalib.sequence.motion`) unless the poses are
given, the fusion of the depth into the model (eq. 12-14, :mod:`retinalib.sequence.fusion`)
and its extension where new surface appears.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from retinalib.errors import InputError
from retinalib.sequence.fusion import FusedModel, back_project, compose, extend_model, fuse_frame, init_model
from retinalib.sequence.motion import estimate_motion
from retinalib.stereo.matching import compute_disparity
from retinalib.stereo.options import StereoOptions


@dataclass(frozen=True)
class RectifiedRig:
    """A rectified pair's geometry: focal length and principal point (px), baseline (mm)."""

    focal_px: float
    principal_px: tuple[float, float]
    baseline_mm: float

    def depth_from_disparity(self, disparity_px, sigma_px) -> tuple[np.ndarray, np.ndarray]:
        """Depth Z = f b / d (eq. 4) and its matching standard deviation Z sigma_d / d (eq. 6); inf / NaN where none."""
        d = np.asarray(disparity_px, float)
        ok = np.isfinite(d) & (d > 0)
        z = np.where(ok, self.focal_px * self.baseline_mm / np.where(ok, d, 1.0), np.inf)
        s = np.where(ok & np.isfinite(sigma_px), z * np.asarray(sigma_px, float) / np.where(ok, d, 1.0), np.nan)
        return z, s


@dataclass
class SequenceResult:
    """The fused model, per-frame poses (reference -> frame, with covariance) and a per-frame log."""

    model: FusedModel
    rotations: list
    translations_mm: list
    pose_covariances: list  # 6 x 6 of each frame-to-frame step (None for given poses and frame 0)
    log: list = field(default_factory=list)
    reference_vertices: int = 0  # the first ones come from frame 0
    reference_pixels: np.ndarray | None = None  # (n, 2) their pixels in frame 0 (on the step_px grid)
    step_px: int = 2


def disparity_search_from_depths(rig: RectifiedRig, near: float, far: float, multiple: int = 16) -> tuple[int, int]:
    """Return (min_disparity, num_disparities) covering depths ``near``..``far`` (the rig's unit), eq. 4.

    >>> disparity_search_from_depths(RectifiedRig(800.0, (319.5, 239.5), 230.0), 900.0, 2000.0)
    (92, 128)
    """
    if not (np.isfinite(near) and np.isfinite(far) and 0 < near < far):
        raise InputError(f"depth range must be 0 < NEAR < FAR, got {near:g} {far:g}")
    d_min = int(np.floor(rig.focal_px * rig.baseline_mm / far))
    num = int(np.ceil((rig.focal_px * rig.baseline_mm / near - d_min) / multiple)) * multiple
    return d_min, max(num, multiple)


def disparity_search_from_pair(left, right, multiple: int = 16) -> tuple[int, int]:
    """Return (min_disparity, num_disparities) found from one rectified pair by a coarse OpenCV SGBM.

    The pair is matched at a quarter of its size over up to half the image width; the
    2nd-98th percentiles of the valid disparities, widened by 10 % and 4 px, are the search.
    """
    import cv2

    a, b = (cv2.resize(np.asarray(im, np.uint8), None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
            for im in (left, right))
    # half the width, rounded up to SGBM's multiple of 16 (rounding down cut the near parts of a small image off)
    num = min(max(16, -(-(a.shape[1] // 2) // 16) * 16), (a.shape[1] - 6) // 16 * 16)
    if num < 16:
        raise InputError(f"the {left.shape[1]} px wide pair is too narrow to find its disparity range (at least 88 px); "
                         "give --depth-range")
    d = cv2.StereoSGBM_create(0, num, 5, 8 * 25, 32 * 25, 1, 63, 10, 100, 2).compute(a, b).astype(float) / 16.0
    valid = d[d > 0]
    if valid.size < 0.02 * d.size:
        raise InputError("the first pair gives too few matches to find the disparity range; give --depth-range")
    lo, hi = 4.0 * np.percentile(valid, 2), 4.0 * np.percentile(valid, 98)
    d_min = max(0, int(np.floor(0.9 * lo)) - 4)
    span = int(np.ceil((1.1 * hi + 4 - d_min) / multiple)) * multiple
    return d_min, span


def stereo_depth(left, right, rig: RectifiedRig, settings: StereoOptions):
    """Return (depth mm, sigma mm, disparity px) of one rectified pair matched with ``settings``."""
    d, sigma_d = compute_disparity(left, right, settings, return_sigma=True)
    z, s = rig.depth_from_disparity(d, sigma_d)
    return z, s, d


#: Fewest pixels of frame 0 with a depth (a sequence whose first pair barely matches has nothing to fuse).
MIN_DEPTH_DENSITY = 0.01


def checked_pose(pose, k: int):
    """A given pose as (R, t) arrays, refused unless R is a rotation and both are finite."""
    try:
        r, t = np.asarray(pose[0], float), np.asarray(pose[1], float)
    except (TypeError, ValueError, IndexError):
        r = t = None
    if r is None or r.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(r).all() and np.isfinite(t).all()) \
            or not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise InputError(f"frame {k}: rotation must be a 3 x 3 rotation matrix and translation 3 finite numbers")
    return r, t


def _grey(image):
    img = np.asarray(image, np.float32)
    return img.mean(axis=2) if img.ndim == 3 else img


def fuse_sequence(lefts, rights, rig: RectifiedRig, settings: StereoOptions, poses=None, step_px: int = 2,
                  extend: bool = True, depths=None, progress=None) -> SequenceResult:
    """Fuse a rectified stereo sequence into one model (reference = frame 0's left camera).

    ``poses``: optional list of ``(R, t)``, world to each frame's left camera (``X_k = R_k X +
    t_k``, any world frame: they are re-referenced to frame 0's camera); without them the
    motion is tracked frame to frame and chained. ``depths``:
    optional precomputed ``(depth_mm, sigma_mm)`` per frame (skips the stereo step, e.g. to
    compare trackers on the same depth). ``progress(k, result)`` is called after each frame
(frame 0 included) with the result so far.
    """
    n = len(lefts)
    if n < 1 or len(rights) != n:
        raise InputError(f"a sequence needs as many right as left images (got {n} and {len(rights)})")
    if poses is not None and len(poses) != n:
        raise InputError(f"{len(poses)} poses for {n} frames")
    shape = np.shape(lefts[0])
    for k in range(n):
        if np.shape(lefts[k]) != shape or np.shape(rights[k]) != shape:
            raise InputError(f"frame {k}: image size {np.shape(lefts[k])[:2]} / {np.shape(rights[k])[:2]} differs "
                             f"from frame 0's {shape[:2]}")
    if poses is not None:
        poses = [checked_pose(p, k) for k, p in enumerate(poses)]
        r0, t0 = poses[0]  # any world frame: re-reference to frame 0's camera, X_k = R_k R_0^T (X_0 - t_0) + t_k
        poses = [(r @ r0.T, t - r @ r0.T @ t0) for r, t in poses]
    t0 = time.perf_counter()
    z, s = depths[0] if depths is not None else stereo_depth(lefts[0], rights[0], rig, settings)[:2]
    density0 = float(np.mean(np.isfinite(s)))
    if density0 < MIN_DEPTH_DENSITY:
        raise InputError(f"frame 0: depth for only {density0:.1%} of the image: the pair does not match (no texture, "
                         "a wrong disparity search, or images of different scenes)")
    model = init_model(z, s, rig.focal_px, rig.principal_px, step=step_px)
    pixels = back_project(np.where(np.isfinite(s) & (s > 0), z, np.nan), rig.focal_px, rig.principal_px, step_px)[1]
    result = SequenceResult(model, [np.eye(3)], [np.zeros(3)], [None], reference_vertices=len(model.points_mm),
                            reference_pixels=pixels, step_px=step_px)
    result.log.append({"frame": 0, "vertices": len(model.points_mm), "fused": 0, "gated": 0, "added": 0,
                       "depth_density": float(np.isfinite(s).mean()), "time_s": time.perf_counter() - t0})
    if progress is not None:
        progress(0, result)
    z_prev, step, pose = z, None, (np.eye(3), np.zeros(3))
    for k in range(1, n):
        t0 = time.perf_counter()
        z, s = depths[k] if depths is not None else stereo_depth(lefts[k], rights[k], rig, settings)[:2]
        t_stereo = time.perf_counter() - t0
        density = float(np.mean(np.isfinite(s)))
        if density < 0.25 * density0:
            raise InputError(f"frame {k}: depth for only {density:.1%} of the image against {density0:.1%} in frame 0: "
                             "its pair does not match (a right image of another scene, no texture)")
        cov = None
        if poses is None:
            try:
                est = estimate_motion(_grey(lefts[k - 1]), z_prev, _grey(lefts[k]), rig.focal_px, rig.principal_px,
                                      initial=step)
            except InputError as exc:
                raise InputError(f"frame {k - 1} -> {k}: {exc}") from None
            step, cov = (est.rotation, est.translation_mm), est.covariance
            pose = compose(pose, step)
        else:
            pose = (np.asarray(poses[k][0], float), np.asarray(poses[k][1], float))
        model, flags = fuse_frame(model, *pose, z, s, rig.focal_px, rig.principal_px, pose_covariance=cov,
                                  covariance_translation_mm=None if step is None else step[1])
        added = 0
        if extend:
            model, added = extend_model(model, *pose, z, s, rig.focal_px, rig.principal_px, step=step_px)
        result.model = model
        result.rotations.append(pose[0])
        result.translations_mm.append(pose[1])
        result.pose_covariances.append(cov)
        result.log.append({"frame": k, "vertices": len(model.points_mm), "fused": int(np.sum(flags == "fused")),
                           "gated": int(np.sum(flags == "gated")), "added": int(added),
                           "depth_density": float(np.isfinite(s).mean()), "stereo_s": t_stereo,
                           "time_s": time.perf_counter() - t0})
        z_prev = z
        if progress is not None:
            progress(k, result)
    return result


def reference_mesh(result: SequenceResult, rig: RectifiedRig, image_shape):
    """Return the textured wire-frame of the fused vertices frame 0 created (frame 0's pixel grid).

    The fused vertices keep their grid neighbours; the grid's depth is segmented by the
    histogram of normals (:func:`retinalib.sequence.surfaces.segment_by_normals`) and
    triangulated per segment (:func:`retinalib.sequence.mesh.segment_mesh`); texture
    coordinates point into frame 0's left image.
    """
    from retinalib.sequence.mesh import segment_mesh
    from retinalib.sequence.surfaces import segment_by_normals

    h, w = image_shape[:2]
    step = result.step_px
    grid = np.full(((h + step - 1) // step, (w + step - 1) // step, 3), np.nan)
    px = result.reference_pixels.astype(int) // step
    grid[px[:, 1], px[:, 0]] = result.model.points_mm[:result.reference_vertices]
    principal_grid = (rig.principal_px[0] / step, rig.principal_px[1] / step)
    labels = segment_by_normals(grid[..., 2], rig.focal_px / step, principal_grid)
    return segment_mesh(grid, labels, rig.focal_px, rig.principal_px, (w, h))
