"""Rotations: exp and log of rotation vectors (rad), the angle of a rotation, the rotation test."""

from __future__ import annotations

import cv2
import numpy as np


def rotation_from_vector(w) -> np.ndarray:
    """Return the rotation matrix exp([w]x) of a rotation vector ``w`` (rad)."""
    return cv2.Rodrigues(np.asarray(w, float).reshape(3, 1))[0]


def rotation_vector(rotation) -> np.ndarray:
    """Return the rotation vector (rad) of a rotation matrix, log(R); exact for tiny angles too.

    (OpenCV's Rodrigues returns zero below about 1e-5 rad, which hides the errors this is used for.)

    >>> round(float(np.linalg.norm(rotation_vector(rotation_from_vector([1e-7, 0.0, 0.0])))) * 1e7, 9)
    1.0
    """
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(rotation, float)).as_rotvec()


def rotation_angle_deg(rotation) -> float:
    """Return the angle (degrees) of a rotation matrix, e.g. of ``R_estimated @ R_true.T`` (an error).

    >>> round(rotation_angle_deg(rotation_from_vector([0.0, 0.0, np.radians(4.0)])), 9)
    4.0
    """
    return float(np.degrees(np.arccos(np.clip((np.trace(np.asarray(rotation, float)) - 1.0) / 2.0, -1.0, 1.0))))


def is_rotation(rotation, tolerance: float = 1e-6) -> bool:
    """True when ``rotation`` is a finite 3 x 3 matrix with ``R^T R = I`` and ``det R = 1`` (to ``tolerance``)."""
    r = np.asarray(rotation, float)
    return bool(r.shape == (3, 3) and np.isfinite(r).all() and np.abs(r.T @ r - np.eye(3)).max() <= tolerance
                and abs(np.linalg.det(r) - 1.0) <= tolerance)
