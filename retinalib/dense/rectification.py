"""Rectification of a calibrated rig (OpenCV): image rows made epipolar lines, and whether a rig's rows can be matched at all."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from retinalib.geometry.rig import (
    RigCalibration,
    stereo_rectify,
)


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
    r1, r2, p1, p2, q, _, _ = stereo_rectify(rig, alpha)
    ml = cv2.initUndistortRectifyMap(rig.k_left, rig.dist_left, r1, p1, rig.image_size, cv2.CV_32FC1)
    mr = cv2.initUndistortRectifyMap(rig.k_right, rig.dist_right, r2, p2, rig.image_size, cv2.CV_32FC1)
    return Rectification(r1, r2, p1, p2, q, ml, mr)


def rectify_pair(rect: Rectification, left, right):
    """Return the rectified left and right images (bilinear resampling).

    The matcher sees the resampled images, so the interpolation's error becomes disparity
    error. Measured: on the independent verged sequence (tests/independent_sequence.py,
    480 x 360, 1 grey level of noise) Lanczos resampling lowers one pair's median depth error
    from 0.34 to 0.26 mm, but on the rendered fundus pair (noisier against its texture) it raises
    the improved mode's mean disparity error from 0.41 to 0.47 px and the faithful mode's from
    0.50 to 0.62 px (cubic: in between; Lanczos and a 0.7 px Gaussian: mixed). Bilinear is kept.
    """
    return (cv2.remap(np.asarray(left), *rect.maps_left, cv2.INTER_LINEAR),
            cv2.remap(np.asarray(right), *rect.maps_right, cv2.INTER_LINEAR))


def rectified_corner_offsets(rig: RigCalibration, rect: Rectification, corners_left, corners_right) -> np.ndarray:
    """Return the vertical disparity (y_left - y_right, px) of matched corners after rectification."""
    yl = cv2.undistortPoints(np.asarray(corners_left, np.float64).reshape(-1, 1, 2), rig.k_left, rig.dist_left,
                             R=rect.r_left, P=rect.p_left).reshape(-1, 2)[:, 1]
    yr = cv2.undistortPoints(np.asarray(corners_right, np.float64).reshape(-1, 1, 2), rig.k_right, rig.dist_right,
                             R=rect.r_right, P=rect.p_right).reshape(-1, 2)[:, 1]
    return yl - yr


