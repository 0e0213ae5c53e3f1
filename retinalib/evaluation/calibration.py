"""A rig calibration against a rendering's truth, parameter by parameter, in units of its own sigmas."""

from __future__ import annotations

import numpy as np

from retinalib.geometry.rotation import rotation_vector
from retinalib.synthetic.chessboard import ChessboardRigTruth


def _rotation_angle(r: np.ndarray) -> float:
    """The angle (rad) of a rotation; exact below 1e-5 rad, where ``cv2.Rodrigues`` returns zero."""
    return float(np.linalg.norm(rotation_vector(r)))


def calibration_error_rows(rig_calibration, truth: ChessboardRigTruth) -> list[dict]:
    """Compare a rig calibration with the rendering's truth, parameter by parameter.

    Parameters
    ----------
    rig_calibration : retinalib.geometry.rig.RigCalibration
        Calibrated with ``square_size = truth.square_size_mm``, so its translation is in mm.
    truth : ChessboardRigTruth

    Returns
    -------
    list of dict
        One row per parameter with ``parameter``, ``unit``, ``true``, ``estimate``, ``sigma``
        (the calibration's own 1-sigma; NaN where it reports none), ``error`` (estimate - true)
        and ``error_over_sigma``. Rows: fx, fy, cx, cy (px), k1, k2 of each camera (OpenCV's
        standard deviations from ``calibrateCameraExtended``), the baseline (mm; sigma
        propagated from the covariance of ``T``), the rotation's angle error
        ``|log(R_est R_true^T)|`` (mrad) and the translation direction's angle error (mrad).
        For the two angle errors, which are lengths of 3-vectors (2-vectors), ``sigma`` is the
        root of the trace of the covariance of that vector (of the rotation vector; of ``T``
        projected perpendicular to itself, divided by ``|T|``): the RMS error the calibration
        expects, so ``error_over_sigma`` is about 1 on average there too (never signed).
    """
    rows = []

    def row(name, unit, true, est, sigma):
        err = float(est - true)
        rows.append({"parameter": name, "unit": unit, "true": float(true), "estimate": float(est),
                     "sigma": float(sigma), "error": err,
                     "error_over_sigma": float(err / sigma) if sigma > 0 and np.isfinite(sigma) else float("nan")})

    for side, k_true, d_true, k_est, d_est, std in (
            ("left", truth.k_left, truth.dist_left, rig_calibration.k_left, rig_calibration.dist_left,
             rig_calibration.std_left),
            ("right", truth.k_right, truth.dist_right, rig_calibration.k_right, rig_calibration.dist_right,
             rig_calibration.std_right)):
        std = np.full(9, np.nan) if std is None else np.asarray(std, np.float64).ravel()
        d_est = np.asarray(d_est, np.float64).ravel()
        for idx, (name, (r, c)) in enumerate((("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2)))):
            row(f"{name}_{side}", "px", k_true[r, c], k_est[r, c], std[idx])
        for idx, name in ((4, "k1"), (5, "k2")):
            row(f"{name}_{side}", "1", d_true[idx - 4], d_est[idx - 4], std[idx])
    t_est = np.asarray(rig_calibration.translation, np.float64).ravel()
    cov_t = np.asarray(rig_calibration.pose_covariance)[3:, 3:]
    b_est = float(np.linalg.norm(t_est))
    direction = t_est / b_est
    row("baseline", "mm", truth.baseline_mm, b_est, float(np.sqrt(direction @ cov_t @ direction)))
    r_err = _rotation_angle(np.asarray(rig_calibration.rotation) @ truth.rotation.T)
    cov_r = np.asarray(rig_calibration.pose_covariance)[:3, :3]
    row("rotation_angle_error", "mrad", 0.0, 1e3 * r_err, 1e3 * float(np.sqrt(np.trace(cov_r))))
    t_true = truth.translation_mm / truth.baseline_mm
    d_err = float(np.arctan2(np.linalg.norm(np.cross(direction, t_true)), direction @ t_true))
    perp = np.eye(3) - np.outer(direction, direction)
    row("translation_direction_error", "mrad", 0.0, 1e3 * d_err,
        1e3 * float(np.sqrt(np.trace(perp @ cov_t @ perp))) / b_est)
    return rows
