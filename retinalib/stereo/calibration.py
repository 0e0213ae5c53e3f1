"""Stereo rig calibration (OpenCV) with the covariance of the relative orientation, and rectification.

Each camera: intrinsics with radial distortion (k1, k2) from chessboard views
(``cv2.calibrateCamera``); the rig: rotation and translation of the right camera relative to
the left (``cv2.stereoCalibrate`` with the intrinsics fixed). OpenCV does not report the
uncertainty of the relative orientation, so it is computed here from the Jacobian of the
same least-squares problem at its solution: unknowns are the relative pose (rotation vector,
translation) and every board pose seen by the left camera; residuals are the corner
reprojections in both cameras; ``Cov = s^2 (J^T J)^-1`` with ``s^2`` the residual variance,
marginalised on the six relative-pose parameters (Koch 1995, sensor calibration).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from retinalib.errors import InputError


def _grey(image, name: str) -> np.ndarray:
    img = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE) if isinstance(image, (str, os.PathLike)) else np.asarray(image)
    if img is None:
        raise InputError(f"{name}: cannot read image")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img, np.uint8)


def find_corners(image, pattern=(9, 6), name: str = "image") -> np.ndarray:
    """Return the sub-pixel inner corners (N, 2) of a ``pattern`` (columns, rows) chessboard, or raise."""
    grey = _grey(image, name)
    found, corners = cv2.findChessboardCorners(grey, tuple(pattern),
                                               flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        raise InputError(f"{name}: no {pattern[0]}x{pattern[1]} chessboard found (wrong --pattern, or no board)")
    corners = cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
    return corners.reshape(-1, 2)


def board_points(pattern=(9, 6), square_size: float = 1.0) -> np.ndarray:
    """Return the chessboard's inner corners in its own plane (N, 3), row by row."""
    cols, rows = pattern
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_size
    return np.concatenate([grid, np.zeros((len(grid), 1))], axis=1).astype(np.float64)


@dataclass
class RigCalibration:
    """Intrinsics of both cameras, the relative orientation and its covariance."""

    image_size: tuple[int, int]
    k_left: np.ndarray
    dist_left: np.ndarray
    k_right: np.ndarray
    dist_right: np.ndarray
    rotation: np.ndarray  # right camera from left camera
    translation: np.ndarray  # in board units (square_size)
    rms_left_px: float
    rms_right_px: float
    rms_stereo_px: float
    pose_covariance: np.ndarray  # 6 x 6: rotation vector (rad), translation
    n_views: int

    @property
    def pose_sigma(self) -> np.ndarray:
        """Standard deviations of (rotation vector [rad], translation) of the right camera."""
        return np.sqrt(np.diag(self.pose_covariance))

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.translation))

    def to_json(self) -> str:
        return json.dumps({
            "image_size": list(self.image_size), "camera_matrix_left": self.k_left.tolist(),
            "dist_left": self.dist_left.ravel().tolist(), "camera_matrix_right": self.k_right.tolist(),
            "dist_right": self.dist_right.ravel().tolist(), "rotation": self.rotation.tolist(),
            "translation": self.translation.ravel().tolist(), "rms_left_px": self.rms_left_px,
            "rms_right_px": self.rms_right_px, "rms_stereo_px": self.rms_stereo_px,
            "pose_covariance": self.pose_covariance.tolist(), "pose_sigma": self.pose_sigma.tolist(),
            "n_views": self.n_views}, indent=2) + "\n"

    @classmethod
    def from_json(cls, path) -> "RigCalibration":
        try:
            d = json.loads(Path(path).read_text())
            return cls(tuple(d["image_size"]), np.array(d["camera_matrix_left"]), np.array(d["dist_left"]),
                       np.array(d["camera_matrix_right"]), np.array(d["dist_right"]), np.array(d["rotation"]),
                       np.array(d["translation"]), d["rms_left_px"], d["rms_right_px"], d["rms_stereo_px"],
                       np.array(d["pose_covariance"]), d["n_views"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{path}: not a rig calibration JSON ({exc})") from None


def _pose_covariance(obj, corners_l, corners_r, rig_r, rig_t, poses, k1, d1, k2, d2):
    """Covariance of the relative pose from the Jacobian of the joint reprojection problem."""
    n_views = len(poses)
    n_par = 6 + 6 * n_views
    rows, resid = [], []
    rvec_rig = cv2.Rodrigues(rig_r)[0]
    for i, (rv, tv) in enumerate(poses):
        # left camera: depends on the board pose only
        proj, jac = cv2.projectPoints(obj, rv, tv, k1, d1)
        j = np.zeros((2 * len(obj), n_par))
        j[:, 6 + 6 * i:6 + 6 * i + 6] = jac[:, :6]
        rows.append(j)
        resid.append((proj.reshape(-1, 2) - corners_l[i]).reshape(-1))
        # right camera: pose = rig o board pose
        r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = cv2.composeRT(rv, tv, rvec_rig,
                                                                                              rig_t)
        proj, jac = cv2.projectPoints(obj, r3, t3, k2, d2)
        jr, jt = jac[:, 0:3], jac[:, 3:6]
        j = np.zeros((2 * len(obj), n_par))
        j[:, 0:3] = jr @ dr3dr2 + jt @ dt3dr2
        j[:, 3:6] = jr @ dr3dt2 + jt @ dt3dt2
        j[:, 6 + 6 * i:6 + 6 * i + 3] = jr @ dr3dr1 + jt @ dt3dr1
        j[:, 6 + 6 * i + 3:6 + 6 * i + 6] = jr @ dr3dt1 + jt @ dt3dt1
        rows.append(j)
        resid.append((proj.reshape(-1, 2) - corners_r[i]).reshape(-1))
    jac_all = np.concatenate(rows)
    r = np.concatenate(resid)
    dof = max(len(r) - n_par, 1)
    s2 = float(r @ r / dof)
    cov = s2 * np.linalg.inv(jac_all.T @ jac_all)
    return cov[:6, :6]


def calibrate_rig(left_images, right_images, pattern=(9, 6), square_size: float = 1.0) -> RigCalibration:
    """Calibrate a stereo rig from pairs of chessboard images (paths or arrays)."""
    if len(left_images) != len(right_images):
        raise InputError(f"{len(left_images)} left and {len(right_images)} right images: need pairs")
    if len(left_images) < 3:
        raise InputError(f"need at least 3 chessboard pairs, got {len(left_images)}")
    obj = board_points(pattern, square_size)
    corners_l, corners_r, size = [], [], None
    for k, (li, ri) in enumerate(zip(left_images, right_images, strict=True)):
        name_l = str(li) if isinstance(li, (str, os.PathLike)) else f"left image {k}"
        name_r = str(ri) if isinstance(ri, (str, os.PathLike)) else f"right image {k}"
        gl, gr = _grey(li, name_l), _grey(ri, name_r)
        if gl.shape != gr.shape or (size is not None and gl.shape[::-1] != size):
            raise InputError(f"{name_l}, {name_r}: image sizes differ ({gl.shape[::-1]} vs {gr.shape[::-1]})")
        size = gl.shape[::-1]
        corners_l.append(find_corners(gl, pattern, name_l))
        corners_r.append(find_corners(gr, pattern, name_r))
    objs = [obj.astype(np.float32)] * len(corners_l)
    cl = [c.astype(np.float32) for c in corners_l]
    cr = [c.astype(np.float32) for c in corners_r]
    flags = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST  # radial k1, k2 (Koch's model)
    rms_l, k1, d1, rv_l, tv_l = cv2.calibrateCamera(objs, cl, size, None, None, flags=flags)
    rms_r, k2, d2, _, _ = cv2.calibrateCamera(objs, cr, size, None, None, flags=flags)
    rms_s, k1, d1, k2, d2, rot, trans, _, _ = cv2.stereoCalibrate(
        objs, cl, cr, k1, d1, k2, d2, size, flags=cv2.CALIB_FIX_INTRINSIC,
        criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-10))
    poses = list(zip(rv_l, tv_l, strict=True))
    cov = _pose_covariance(obj, corners_l, corners_r, rot, trans, poses, k1, d1, k2, d2)
    return RigCalibration(tuple(size), k1, d1, k2, d2, rot, trans.ravel(), float(rms_l), float(rms_r), float(rms_s),
                          cov, len(corners_l))


@dataclass
class Rectification:
    """Rectifying rotations and projections (OpenCV ``stereoRectify``) and the remap tables."""

    r_left: np.ndarray
    r_right: np.ndarray
    p_left: np.ndarray
    p_right: np.ndarray
    q: np.ndarray
    maps_left: tuple
    maps_right: tuple

    @property
    def focal_px(self) -> float:
        return float(self.p_left[0, 0])

    @property
    def baseline(self) -> float:
        """Baseline in calibration units (positive)."""
        return float(abs(self.p_right[0, 3] / self.p_right[0, 0]))


def rectify(rig: RigCalibration, alpha: float = 0.0) -> Rectification:
    """Return the rectification of ``rig`` onto coplanar virtual cameras (rows are epipolar lines)."""
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(rig.k_left, rig.dist_left, rig.k_right, rig.dist_right,
                                                rig.image_size, rig.rotation, rig.translation.reshape(3, 1), alpha=alpha,
                                                flags=cv2.CALIB_ZERO_DISPARITY)
    ml = cv2.initUndistortRectifyMap(rig.k_left, rig.dist_left, r1, p1, rig.image_size, cv2.CV_32FC1)
    mr = cv2.initUndistortRectifyMap(rig.k_right, rig.dist_right, r2, p2, rig.image_size, cv2.CV_32FC1)
    return Rectification(r1, r2, p1, p2, q, ml, mr)


def rectify_pair(rect: Rectification, left, right):
    """Return the rectified left and right images."""
    return (cv2.remap(np.asarray(left), *rect.maps_left, cv2.INTER_LINEAR),
            cv2.remap(np.asarray(right), *rect.maps_right, cv2.INTER_LINEAR))


def rectified_corner_offsets(rig: RigCalibration, rect: Rectification, corners_left, corners_right) -> np.ndarray:
    """Return the vertical disparity (y_left - y_right, px) of matched corners after rectification."""
    yl = cv2.undistortPoints(np.asarray(corners_left, np.float64).reshape(-1, 1, 2), rig.k_left, rig.dist_left,
                             R=rect.r_left, P=rect.p_left).reshape(-1, 2)[:, 1]
    yr = cv2.undistortPoints(np.asarray(corners_right, np.float64).reshape(-1, 1, 2), rig.k_right, rig.dist_right,
                             R=rect.r_right, P=rect.p_right).reshape(-1, 2)[:, 1]
    return yl - yr


@dataclass
class CameraCalibration:
    """One camera's intrinsics and distortion (OpenCV's model), from chessboard views."""

    image_size: tuple[int, int]
    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray  # k1, k2, p1, p2, k3 (OpenCV order)
    rms_px: float
    n_views: int
    std_intrinsics: np.ndarray  # fx, fy, cx, cy, k1, k2, p1, p2, k3 ... standard deviations (OpenCV)

    def to_json(self) -> str:
        return json.dumps({"image_size": list(self.image_size), "camera_matrix": self.camera_matrix.tolist(),
                           "dist_coeffs": self.dist_coeffs.ravel().tolist(), "rms_px": self.rms_px,
                           "n_views": self.n_views, "std_intrinsics": self.std_intrinsics.ravel().tolist()},
                          indent=2) + "\n"

    def undistort_points(self, points_px) -> np.ndarray:
        """Return pixel points (N, 2) with the lens distortion removed (same camera matrix)."""
        pts = np.asarray(points_px, np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(pts, self.camera_matrix, self.dist_coeffs, P=self.camera_matrix).reshape(-1, 2)


def calibrate_camera(images, pattern=(9, 6), square_size: float = 1.0) -> CameraCalibration:
    """Calibrate one camera from chessboard images (Zhang's method via ``cv2.calibrateCameraExtended``)."""
    if len(images) < 3:
        raise InputError(f"need at least 3 chessboard images, got {len(images)}")
    obj = board_points(pattern, square_size).astype(np.float32)
    corners, size = [], None
    for k, image in enumerate(images):
        name = str(image) if isinstance(image, (str, os.PathLike)) else f"image {k}"
        grey = _grey(image, name)
        if size is not None and grey.shape[::-1] != size:
            raise InputError(f"{name}: image size {grey.shape[::-1]} differs from the first image's {size}")
        size = grey.shape[::-1]
        corners.append(find_corners(grey, pattern, name).astype(np.float32))
    rms, k, dist, _, _, std_in, _, _ = cv2.calibrateCameraExtended([obj] * len(corners), corners, size, None, None)
    return CameraCalibration(tuple(size), k, dist.ravel(), float(rms), len(corners), std_in.ravel())
