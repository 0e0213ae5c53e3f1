"""Euclidean upgrade of an affine reconstruction by affine self-calibration (Quan 1996, eq. 16).

With one common affine camera of square pixels and no skew, each Euclidean view is a
scaled orthographic projection, so for the upgrade ``X_e = D^{-1} X_a`` the rows
``a_i, b_i`` of every affine camera satisfy (eq. 16, with ``X = D D^T``)::

    a_i X a_i^T = b_i X b_i^T,     a_i X b_i^T = 0.

These are linear in the six entries of the symmetric X; the linear solution is refined
by Gauss-Newton over a Cholesky factor D (so X stays positive definite).

With ETDRS-like views (rotations of 5-20 degrees) these constraints barely fix the depth
scale: the bas-relief ambiguity. An ellipsoid fitted in the affine frame (CABA's Q) gives
independent evidence, because a sphere is a sphere only at the true metric: its quadratic
part must be proportional to ``X^{-1}``. :func:`euclidean_upgrade` can add that
constraint with a weight (``sphere_weight``); the report states how well the camera
constraints alone determine X, so an ill-conditioned upgrade is never silent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize

from retinalib import validation as check
from retinalib.errors import InputError, UpgradeError

#: Below this ratio of the smallest to largest standard deviation the reconstruction is flat.
FLATNESS_LIMIT = 1e-3


def _sym_row(u, w) -> np.ndarray:
    """Coefficients of u X w^T in x = (X11, X22, X33, X12, X13, X23)."""
    return np.array([u[0] * w[0], u[1] * w[1], u[2] * w[2], u[0] * w[1] + u[1] * w[0],
                     u[0] * w[2] + u[2] * w[0], u[1] * w[2] + u[2] * w[1]])


def _sym_matrix(x) -> np.ndarray:
    return np.array([[x[0], x[3], x[4]], [x[3], x[1], x[5]], [x[4], x[5], x[2]]])


def _check_cameras(cameras, min_views: int = 1) -> np.ndarray:
    cams = check.finite_array(cameras, "cameras", shape=(None, 2, 4), min_shape=(min_views, None, None))
    norms = np.linalg.norm(cams[:, :, :3], axis=2)
    if not (norms > 0).all():
        i, r = np.argwhere(~(norms > 0))[0]
        raise InputError(f"cameras: row {r} of camera {i} is zero (not an affine camera)")
    return cams


def metric_constraints(cameras) -> np.ndarray:
    """Return the 2v x 6 linear system of eq. 16 (rows normalised by |a||b|)."""
    rows = []
    for a, b in _check_cameras(cameras)[:, :, :3]:
        norm = np.linalg.norm(a) * np.linalg.norm(b)
        rows.append((_sym_row(a, a) - _sym_row(b, b)) / norm)
        rows.append(_sym_row(a, b) / norm)
    return np.array(rows)


@dataclass
class UpgradeReport:
    """The upgrade ``D`` (X_e = D^{-1} X_a), Euclidean cameras and points, and its conditioning."""

    d: np.ndarray
    cameras: np.ndarray  # (v, 2, 4) Euclidean (scaled orthographic) cameras
    points: np.ndarray  # (n, 3)
    singular_values: np.ndarray  # of the normalised camera-constraint system (descending)
    conditioning: float  # sigma_5 / sigma_1: near 0 means the depth scale is undetermined
    metric_residual: float  # RMS of the normalised eq.-16 residuals at the solution
    flatness: float  # smallest / largest standard deviation of the Euclidean points
    sphere_weight: float

    def as_dict(self) -> dict:
        return {"conditioning": self.conditioning, "metric_residual": self.metric_residual,
                "flatness": self.flatness, "sphere_weight": self.sphere_weight,
                "singular_values": self.singular_values.tolist()}


def _nearest_positive(x_mat) -> np.ndarray:
    w, v = np.linalg.eigh(0.5 * (x_mat + x_mat.T))
    if w[-1] <= 0:  # the sign of a homogeneous solution is free
        w = -w[::-1]
        v = v[:, ::-1]
    w = np.maximum(w, w[-1] * 1e-6)
    return (v * w) @ v.T


def _metric_residuals(cameras, x_mat) -> np.ndarray:
    m = np.einsum("irc,cd,isd->irs", cameras[:, :, :3], x_mat, cameras[:, :, :3])
    tr = m[:, 0, 0] + m[:, 1, 1]
    return np.concatenate([(m[:, 0, 0] - m[:, 1, 1]) / tr, 2 * m[:, 0, 1] / tr])


def metric_residual_rms(cameras) -> float:
    """Return the RMS of the normalised eq.-16 residuals of cameras taken as Euclidean (X = I)."""
    cams = np.asarray(cameras, float)
    if cams.ndim != 3 or cams.shape[1:] not in ((2, 3), (2, 4)):
        raise InputError(f"cameras must have shape (views, 2, 3) or (views, 2, 4), got {cams.shape}")
    return float(np.sqrt(np.mean(_metric_residuals(cams, np.eye(3)) ** 2)))


def _sphere_residuals(x_mat, quadric_a) -> np.ndarray:
    """Residuals of X A_q = I (up to scale): zero when the affine ellipsoid maps to a sphere."""
    prod = x_mat @ quadric_a
    prod = prod / (np.trace(prod) / 3.0)
    return (prod - np.eye(3)).reshape(-1)


def euclidean_upgrade(cameras, points, quadric_a=None, sphere_weight: float = 0.0,
                      strict: bool = True) -> UpgradeReport:
    """Upgrade affine cameras (v, 2, 4) and points (n, 3) to a Euclidean reconstruction.

    Parameters
    ----------
    cameras, points
        The affine reconstruction.
    quadric_a
        Quadratic part (3 x 3) of an ellipsoid fitted to the affine points (CABA's Q);
        used only when ``sphere_weight > 0``.
    sphere_weight
        Weight of the sphere constraint ``X A_q ~ I`` relative to the camera constraints.
    strict
        Raise :class:`UpgradeError` if the result is flat (collapsed depth axis).

    The Euclidean frame is camera 0's: x and y along its image axes, z along its viewing
    direction, with the mirror chosen so that the sphere centre lies on the camera side
    of the points (the retina is seen from inside the globe).
    """
    sphere_weight = check.non_negative_float(sphere_weight, "sphere_weight")
    use_sphere = quadric_a is not None and sphere_weight > 0
    # eq. 16 gives 2 constraints per view on the 5 unknowns of X (up to scale); the sphere adds 5 more
    cams = _check_cameras(cameras, 2 if use_sphere else 3)
    pts = check.finite_array(points, "points", shape=(None, 3), min_shape=(4, None))
    if use_sphere:
        qa = check.finite_array(quadric_a, "quadric_a", shape=(3, 3))
    system = metric_constraints(cams)
    sv = np.linalg.svd(system, compute_uv=False)
    sv = np.concatenate([sv, np.zeros(6 - len(sv))]) if len(sv) < 6 else sv
    if use_sphere:
        try:
            x0 = _nearest_positive(np.linalg.inv(0.5 * (qa + qa.T)))
        except np.linalg.LinAlgError:
            raise InputError("quadric_a is singular: not the quadratic part of an ellipsoid") from None
    else:
        x0 = _nearest_positive(_sym_matrix(np.linalg.svd(system)[2][-1]))

    def residuals(theta):
        d = np.array([[1.0, 0, 0], [theta[0], theta[1], 0], [theta[2], theta[3], theta[4]]])
        x_mat = d @ d.T
        r = _metric_residuals(cams, x_mat)
        if use_sphere:
            r = np.concatenate([r, sphere_weight * _sphere_residuals(x_mat, qa)])
        return r

    chol = np.linalg.cholesky(x0 / x0[0, 0])
    theta0 = np.array([chol[1, 0], chol[1, 1], chol[2, 0], chol[2, 1], chol[2, 2]])
    sol = scipy.optimize.least_squares(residuals, theta0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    t = sol.x
    d = np.array([[1.0, 0, 0], [t[0], t[1], 0], [t[2], t[3], t[4]]])
    metric_res = metric_residual_rms(cams[:, :, :3] @ d)
    # Rotate into camera 0's frame: rows of A_0 D are its image axes in the Euclidean frame.
    a0 = cams[0, :, :3] @ d
    ex = a0[0] / np.linalg.norm(a0[0])
    ey = a0[1] - (a0[1] @ ex) * ex
    ey /= np.linalg.norm(ey)
    rot = np.stack([ex, ey, np.cross(ex, ey)])
    scale = np.linalg.norm(a0[0])  # camera 0 becomes unit-scale orthographic: points in image-0 pixels
    d_total = d @ rot.T / scale  # X_e = d_total^{-1} X_a
    e_pts = np.linalg.solve(d_total, pts.T).T
    e_cams = np.concatenate([cams[:, :, :3] @ d_total, cams[:, :, 3:]], axis=2)
    # Depth reversal: put the retina behind its centre of curvature as seen from camera 0.
    from retinalib.geometry.quadric import fit_sphere_reference

    centred = e_pts - e_pts.mean(axis=0)
    std = np.sqrt(np.linalg.eigvalsh(centred.T @ centred / len(pts)).clip(min=0))
    flatness = float(std[0] / std[-1]) if std[-1] > 0 else 0.0
    if strict and flatness < FLATNESS_LIMIT:
        raise UpgradeError(
            f"Euclidean upgrade collapsed the depth axis (flatness {flatness:.2e} < {FLATNESS_LIMIT}; "
            f"camera-constraint conditioning sigma5/sigma1 = {sv[4] / sv[0]:.2e}); "
            "the views have too little rotation to fix the depth scale"
        )
    if flatness >= FLATNESS_LIMIT:
        center = fit_sphere_reference(e_pts).center
        if center[2] > e_pts[:, 2].mean():
            flip = np.diag([1.0, 1.0, -1.0])
            e_pts = e_pts @ flip
            e_cams[:, :, :3] = e_cams[:, :, :3] @ flip
            d_total = d_total @ flip
    return UpgradeReport(d_total, e_cams, e_pts, sv, float(sv[4] / sv[0]), metric_res, flatness,
                         float(sphere_weight if use_sphere else 0.0))
