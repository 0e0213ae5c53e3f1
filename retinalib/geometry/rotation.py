"""Rotations: exp and log of rotation vectors (rad), one or many, the angle of a rotation, the rotation test.

The formulas are the compiled ones of :mod:`retinalib.geometry._kernels` (which the bundle
adjustments' inner loops call too), tested against scipy's ``Rotation``. They are imported where
they are called, so that a module that only names rotations (a rig file's reader, the command
line's checks) starts without numba.
"""

from __future__ import annotations

import numpy as np


def rotation_from_vector(w) -> np.ndarray:
    """Return the rotation matrix exp([w]x) of a rotation vector ``w`` (rad) (Rodrigues' formula)."""
    from retinalib.geometry import _kernels

    return _kernels.rodrigues(np.require(np.asarray(w, float).reshape(3), requirements=("C", "W")))


def rotation_vector(rotation) -> np.ndarray:
    """Return the rotation vector (rad) of a rotation matrix, log(R); exact for tiny angles and near pi too.

    (OpenCV's Rodrigues returns zero below about 1e-5 rad, which hides the errors this is used for.)

    >>> round(float(np.linalg.norm(rotation_vector(rotation_from_vector([1e-7, 0.0, 0.0])))) * 1e7, 9)
    1.0
    """
    from retinalib.geometry import _kernels

    return _kernels.log_rotation(np.require(np.asarray(rotation, float).reshape(3, 3), requirements=("C", "W")))


def rotation_matrices(rotvecs: np.ndarray) -> np.ndarray:
    """Return the rotation matrices (m, 3, 3) of rotation vectors (m, 3) (:func:`rotation_from_vector` of each).

    >>> bool(np.allclose(rotation_matrices(np.array([[0.0, 0.0, np.pi / 2]]))[0] @ [1, 0, 0], [0, 1, 0]))
    True
    """
    from retinalib.geometry import _kernels

    return _kernels.rodrigues_many(np.require(np.asarray(rotvecs, float).reshape(-1, 3), requirements=("C", "W")))


def rotation_vectors(matrices: np.ndarray) -> np.ndarray:
    """Return the rotation vectors (m, 3) of rotation matrices (m, 3, 3) (the inverse of :func:`rotation_matrices`).

    >>> rv = np.array([[0.1, -0.2, 0.3], [0.0, 0.0, 0.0]])
    >>> bool(np.allclose(rotation_vectors(rotation_matrices(rv)), rv))
    True
    """
    from retinalib.geometry import _kernels

    return _kernels.log_rotation_many(np.require(np.asarray(matrices, float).reshape(-1, 3, 3),
                                                 requirements=("C", "W")))


def rotation_angle_deg(rotation) -> float:
    """Return the angle (degrees) of a rotation matrix, e.g. of ``R_estimated @ R_true.T`` (an error).

    The norm of :func:`rotation_vector`: exact for tiny angles too, where ``arccos`` of the
    trace loses all digits (an error of 1e-7 rad would read 9.9e-8).

    >>> round(rotation_angle_deg(rotation_from_vector([0.0, 0.0, np.radians(4.0)])), 9)
    4.0
    """
    return float(np.degrees(np.linalg.norm(rotation_vector(rotation))))


def is_rotation(rotation, tolerance: float = 1e-6) -> bool:
    """True when ``rotation`` is a finite 3 x 3 matrix with ``R^T R = I`` and ``det R = 1`` (to ``tolerance``)."""
    r = np.asarray(rotation, float)
    return bool(r.shape == (3, 3) and np.isfinite(r).all() and np.abs(r.T @ r - np.eye(3)).max() <= tolerance
                and abs(np.linalg.det(r) - 1.0) <= tolerance)
