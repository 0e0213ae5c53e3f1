"""The pinhole rig that stands for a stereo pair of views through a schematic eye, and its true disparity.

Paraxially a camera focused at infinity that looks through the eye along rays through pupil point
``s`` is *exactly* a pinhole: in the vitreous every ray of air direction ``theta`` (eye frame) meets
the back focal plane at ``Y = f theta`` (``f = 1 / F``, the front focal length: the nodal rays keep
their angle), and the chief ray to a retinal point ``P`` is the straight line from ``P`` through the
exit pupil point ``s'`` (the image of ``s`` by the lens, ``s' = s / D`` laterally at ``-B n' / D``
behind the lens back, with ``[[A, B], [C, D]]`` the matrix from ``s``'s plane through the lens,
:func:`paraxial_matrix`). So

    pixel ~ K M H (P - s'),   H = [[L / f, 0, s'_x / f], [0, L / f, s'_y / f], [0, 0, 1]]      (1)

with ``L`` the distance from ``s'`` to the back focal plane, ``M`` the camera's axes and ``K`` its
intrinsics: a pinhole at ``s'`` whose camera matrix and rotation are the RQ factors of ``K M H``.
Points on the focal plane have no parallax between two pupil points (an emmetropic retina is at
infinity for the camera); depth off that plane has, with baseline ``|s'_1 - s'_2|``.

The eye's aberrations (its distortion above all) are then fitted as OpenCV's five lens coefficients
(and the camera matrix refined) on exact chief rays, the pinhole's centre and axes held at (1): the
rig is an *approximation* of the traced views, with its fit residual reported, never "exact".
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from retinalib.errors import InputError
from retinalib.synthetic.schematic_eye import paraxial_matrix, paraxial_properties
from retinalib.synthetic.schematic_fundus import EyeView, SchematicFundusEye, pixel_to_retina, retina_to_pixel


@dataclass(frozen=True)
class EquivalentCamera:
    """A pinhole (eye optical frame, mm) with OpenCV distortion fitted to a view through the eye.

    ``rotation`` is camera-from-eye, ``center_mm`` the projection centre (the exit pupil point);
    ``rms_px`` / ``max_px`` the fit's residual over ``n_points`` exact chief rays across the aperture.
    """

    k: np.ndarray
    dist: np.ndarray
    rotation: np.ndarray
    center_mm: np.ndarray
    rms_px: float
    max_px: float
    n_points: int

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        """Return the pixels (n, 2) of points (n, 3) in the eye optical frame."""
        rvec = cv2.Rodrigues(self.rotation)[0]
        tvec = -self.rotation @ self.center_mm
        return cv2.projectPoints(np.asarray(points_mm, np.float64).reshape(-1, 1, 3), rvec, tvec, self.k,
                                 self.dist)[0].reshape(-1, 2)


def paraxial_pinhole(view: EyeView) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(K, camera_from_eye, centre_mm)`` of the paraxially exact pinhole (1) of ``view``."""
    import scipy.linalg

    eye = view.eye
    stop, last = eye.stop_surface, len(eye.surfaces) - 2
    props = paraxial_properties(eye)
    focal_front_mm = eye.index_before * 1000.0 / props.equivalent_power_dpt
    z_focus = eye.vertex_z_mm[last] + props.back_focal_distance_mm
    s = view.pupil_point_mm
    gap = eye.vertex_z_mm[stop] - s[2]  # in front of the stop, in the index before it
    lens = paraxial_matrix(eye, stop, last) @ np.array([[1.0, gap / eye.index_before_surface(stop)], [0.0, 1.0]])
    (_, b), (_, d) = lens  # the image of s: at -B n' / D behind the last surface, magnified 1 / D (det = 1)
    exit_pupil = np.array([s[0] / d, s[1] / d, eye.vertex_z_mm[last] - b * eye.surfaces[last].index_after / d])
    depth = z_focus - exit_pupil[2]
    h = np.array([[depth / focal_front_mm, 0.0, exit_pupil[0] / focal_front_mm],
                  [0.0, depth / focal_front_mm, exit_pupil[1] / focal_front_mm], [0.0, 0.0, 1.0]])
    k = np.array([[view.focal_px, 0.0, view.principal_px[0]], [0.0, view.focal_px, view.principal_px[1]],
                  [0.0, 0.0, 1.0]])
    kk, rot = scipy.linalg.rq(k @ view.camera_from_eye @ h)
    signs = np.diag(np.sign(np.diag(kk)))
    kk, rot = kk @ signs, signs @ rot
    kk = kk / kk[2, 2]
    if abs(kk[0, 1]) > 1e-6 * kk[0, 0]:
        raise InputError(f"view {view.name!r}: its paraxial pinhole has skew {kk[0, 1]:.3g} px; no OpenCV camera "
                         "stands for it")
    kk[0, 1] = 0.0
    return kk, rot, exit_pupil


def fitted_camera(view: EyeView, image_size: tuple[int, int], aperture: float = 0.48,
                  grid: int = 31) -> EquivalentCamera:
    """Return the pinhole (1) of ``view`` with distortion and camera matrix fitted to exact chief rays.

    The rays are those of a ``grid`` x ``grid`` lattice of pixels inside the circular aperture
    (``aperture`` times the larger image side from the centre, as ``FundusEye.render`` draws it);
    the centre and axes stay at (1), so only what a lens can do is fitted.
    """
    from scipy.optimize import least_squares

    w, h = image_size
    xs, ys = np.meshgrid(np.linspace(0, w - 1, grid), np.linspace(0, h - 1, grid))
    pixels = np.column_stack([xs.ravel(), ys.ravel()])
    pixels = pixels[np.hypot(pixels[:, 0] - (w - 1) / 2, pixels[:, 1] - (h - 1) / 2) <= aperture * max(w, h)]
    points = pixel_to_retina(view, pixels)
    seen = np.isfinite(points).all(axis=1)
    if seen.sum() < 30:
        raise InputError(f"view {view.name!r}: only {int(seen.sum())} pixels see the retina; no camera can be fitted")
    pixels, points = pixels[seen], points[seen]
    k0, rot, centre = paraxial_pinhole(view)
    rvec, tvec = cv2.Rodrigues(rot)[0], -rot @ centre

    def camera(x):
        return np.array([[x[0], 0.0, x[2]], [0.0, x[1], x[3]], [0.0, 0.0, 1.0]]), x[4:9]

    def residual(x):
        k, dist = camera(x)
        return (cv2.projectPoints(points.reshape(-1, 1, 3), rvec, tvec, k, dist)[0].reshape(-1, 2) - pixels).ravel()

    x0 = np.array([k0[0, 0], k0[1, 1], k0[0, 2], k0[1, 2], 0.0, 0.0, 0.0, 0.0, 0.0])
    fit = least_squares(residual, x0, x_scale=np.array([100.0, 100.0, 10.0, 10.0, 0.1, 0.1, 0.01, 0.01, 0.1]))
    k, dist = camera(fit.x)
    err = np.linalg.norm(fit.fun.reshape(-1, 2), axis=1)
    return EquivalentCamera(k, dist.copy(), rot, centre, float(np.sqrt(np.mean(err ** 2))), float(err.max()), len(err))


def equivalent_rig(fundus: SchematicFundusEye, left: int = 0, right: int = 1):
    """Return ``(RigCalibration, left EquivalentCamera, right EquivalentCamera)`` for two views through the eye.

    ``X_right = R X_left + T`` between the fitted pinholes (mm, the eye's real vitreous space); the
    rig's reprojection RMS fields are the fits' residuals against the traced views.
    """
    from retinalib.geometry.rig import RigCalibration

    size = tuple(fundus.config.image_size_px)
    cl, cr = fitted_camera(fundus.views[left], size), fitted_camera(fundus.views[right], size)
    rot = cr.rotation @ cl.rotation.T
    trans = cr.rotation @ (cl.center_mm - cr.center_mm)
    rig = RigCalibration(size, cl.k, cl.dist, cr.k, cr.dist, rot, trans, cl.rms_px, cr.rms_px,
                         float(np.hypot(cl.rms_px, cr.rms_px) / np.sqrt(2)), np.zeros((6, 6)), 0, length_unit="mm")
    return rig, cl, cr


def true_rectified_disparity(fundus: SchematicFundusEye, rig, rect, left: int = 0, right: int = 1, step: int = 1):
    """Return ``(disparity, vertical_px)``: for every ``step``-th rectified left pixel (rows and columns),
    the exact disparity and row error.

    A rectified left pixel is taken back through ``rect`` and the rig's left camera to its pixel in the
    traced view, then to the retina (exact), into the right traced view (exact) and through the rig's
    right camera and ``rect`` into the rectified right image. ``vertical_px`` is that point's row
    minus the left row: zero for a perfect rig; its size says what the rig's approximation costs.
    NaN off the retina.
    """
    w, h = fundus.config.image_size_px
    if isinstance(step, bool) or not isinstance(step, int) or step < 1:
        raise InputError(f"step must be a whole number >= 1, got {step!r}")
    yy, xx = np.mgrid[0:h:step, 0:w:step].astype(np.float64)
    p1 = rect.p_left
    rays = np.stack([(xx - p1[0, 2]) / p1[0, 0], (yy - p1[1, 2]) / p1[1, 1], np.ones_like(xx)], axis=-1)
    rays_cam = rays.reshape(-1, 3) @ rect.r_left  # R1 turns the camera into the rectified frame
    raw_left = cv2.projectPoints(rays_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), rig.k_left,
                                 rig.dist_left)[0].reshape(-1, 2)
    points = pixel_to_retina(fundus.views[left], raw_left)
    seen = np.isfinite(points).all(axis=1)
    raw_right = np.full_like(raw_left, np.nan)
    raw_right[seen] = retina_to_pixel(fundus.views[right], points[seen], strict=False)
    seen &= np.isfinite(raw_right).all(axis=1)
    rect_right = np.full_like(raw_left, np.nan)
    rect_right[seen] = cv2.undistortPoints(raw_right[seen].reshape(-1, 1, 2), rig.k_right, rig.dist_right,
                                           R=rect.r_right, P=rect.p_right).reshape(-1, 2)
    disparity = xx.reshape(-1) - rect_right[:, 0]
    vertical = rect_right[:, 1] - yy.reshape(-1)
    return disparity.reshape(xx.shape), vertical.reshape(xx.shape)
