"""Euclidean upgrade of an affine reconstruction by affine self-calibration (Quan 1996, eq. 16).

For the upgrade ``X_e = D^{-1} X_a`` with ``X = D D^T``, each affine camera's rows ``a_i, b_i``
give the 2 x 2 matrix ``M_i = [a_i; b_i] X [a_i; b_i]^T``, which is ``lambda_i^2 K K^T`` for
the Euclidean view ``lambda_i K R_i`` with the intrinsic matrix ``K`` (upper triangular:
aspect ratio and skew). Two forms of the metric constraints are implemented
(:data:`UPGRADE_CONSTRAINTS`):

* ``"square_pixels"`` (the project's default): ``K`` is the identity up to scale (square
  pixels, no skew), so every ``M_i`` is proportional to the identity::

      a_i X a_i^T = b_i X b_i^T,     a_i X b_i^T = 0,

  linear in the six entries of the symmetric X: 2 constraints per view.
* ``"equal_ratio"`` (eq. 16 as Quan writes it): ``K`` is unknown but shared by all views, so
  consecutive views' ``M_i`` are proportional, written as equal ratios of their entries::

      m11_i / m22_i = m11_j / m22_j,    m12_i / m22_i = m12_j / m22_j,     j = i + 1,

  quadratic in X: 2 constraints per pair of consecutive views, 2 fewer than the square-pixel
  form has on the same views. The intrinsics follow (:attr:`UpgradeReport.pixel_aspect`,
  :attr:`UpgradeReport.pixel_skew`).

Why the project's default differs: a fundus camera's sensor has square pixels and no skew,
which gives the upgrade two more constraints; with four ETDRS views the equal-ratio form has
6 constraints on 5 unknowns and fixes the depth scale even more weakly (notebook 02 runs both).

Both start from the linear square-pixel solution (or the sphere's, with a prior) and are
refined by Levenberg-Marquardt over a Cholesky factor D (so X stays positive definite).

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
#: The forms of the metric constraints (see the module docstring): the project's and Quan's eq. 16.
UPGRADE_CONSTRAINTS = ("square_pixels", "equal_ratio")


def _sym_row(u, w) -> np.ndarray:
    """Coefficients of u X w^T in x = (X11, X22, X33, X12, X13, X23)."""
    return np.array([u[0] * w[0], u[1] * w[1], u[2] * w[2], u[0] * w[1] + u[1] * w[0],
                     u[0] * w[2] + u[2] * w[0], u[1] * w[2] + u[2] * w[1]])


def _sym_matrix(x) -> np.ndarray:
    return np.array([[x[0], x[3], x[4]], [x[3], x[1], x[5]], [x[4], x[5], x[2]]])


def _upper(x_mat) -> np.ndarray:
    """Inverse of :func:`_sym_matrix`: (X11, X22, X33, X12, X13, X23)."""
    return np.array([x_mat[0, 0], x_mat[1, 1], x_mat[2, 2], x_mat[0, 1], x_mat[0, 2], x_mat[1, 2]])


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
    constraints: str = "square_pixels"  # one of UPGRADE_CONSTRAINTS
    pixel_aspect: float = 1.0  # alpha_x / alpha_y of the Euclidean cameras' common K (1: square pixels)
    pixel_skew: float = 0.0  # s / alpha_y of that K (0: no skew)

    def as_dict(self) -> dict:
        return {"conditioning": self.conditioning, "metric_residual": self.metric_residual,
                "flatness": self.flatness, "sphere_weight": self.sphere_weight,
                "singular_values": self.singular_values.tolist(), "constraints": self.constraints,
                "pixel_aspect": self.pixel_aspect, "pixel_skew": self.pixel_skew}


def _nearest_positive(x_mat) -> np.ndarray:
    w, v = np.linalg.eigh(0.5 * (x_mat + x_mat.T))
    if w[-1] <= 0:  # the sign of a homogeneous solution is free
        w = -w[::-1]
        v = v[:, ::-1]
    w = np.maximum(w, w[-1] * 1e-6)
    return (v * w) @ v.T


def _view_matrices(cameras, x_mat) -> np.ndarray:
    """The 2 x 2 matrices M_i = A_i X A_i^T of every view, each divided by its trace."""
    m = np.einsum("irc,cd,isd->irs", cameras[:, :, :3], x_mat, cameras[:, :, :3])
    return m / (m[:, 0, 0] + m[:, 1, 1])[:, None, None]


def _metric_residuals(cameras, x_mat) -> np.ndarray:
    """Square-pixel residuals: every M_i against the identity (divided by its trace)."""
    m = np.einsum("irc,cd,isd->irs", cameras[:, :, :3], x_mat, cameras[:, :, :3])
    tr = m[:, 0, 0] + m[:, 1, 1]
    return np.concatenate([(m[:, 0, 0] - m[:, 1, 1]) / tr, 2 * m[:, 0, 1] / tr])


def _equal_ratio_residuals(cameras, x_mat) -> np.ndarray:
    """Quan's eq. 16: the ratios m11 / m22 and m12 / m22 equal in consecutive views (cross-multiplied)."""
    m = _view_matrices(cameras, x_mat)
    i, j = m[:-1], m[1:]
    return np.concatenate([i[:, 0, 0] * j[:, 1, 1] - i[:, 1, 1] * j[:, 0, 0],
                           i[:, 0, 1] * j[:, 1, 1] - i[:, 1, 1] * j[:, 0, 1]])


def _pixel_shape(cameras, x_mat) -> tuple[float, float]:
    """Aspect ratio alpha_x / alpha_y and skew s / alpha_y of the K that M_i ~ K K^T share (their mean)."""
    m = _view_matrices(cameras, x_mat).mean(axis=0)
    alpha_y = np.sqrt(m[1, 1])
    skew = m[0, 1] / alpha_y
    return float(np.sqrt(max(m[0, 0] - skew**2, 0.0)) / alpha_y), float(skew / alpha_y)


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
                      strict: bool = True, constraints: str = "square_pixels") -> UpgradeReport:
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
    constraints
        ``"square_pixels"`` (the project's form) or ``"equal_ratio"`` (Quan's eq. 16 with an
        unknown intrinsic matrix shared by the views); see the module docstring.

    The Euclidean frame is camera 0's: x and y along its image axes, z along its viewing
    direction, with the mirror chosen so that the sphere centre lies on the camera side
    of the points (the retina is seen from inside the globe). Points are in camera 0's
    pixels (its image rows have unit scale; with ``"equal_ratio"`` its y row, as K is upper
    triangular).
    """
    sphere_weight = check.non_negative_float(sphere_weight, "sphere_weight")
    constraints = check.choice(constraints, "constraints", UPGRADE_CONSTRAINTS)
    equal_ratio = constraints == "equal_ratio"
    use_sphere = quadric_a is not None and sphere_weight > 0
    # 5 unknowns of X (up to scale): the square-pixel form gives 2 constraints per view, the equal-ratio
    # form 2 per consecutive pair; the sphere adds 5 more
    cams = _check_cameras(cameras, 2 if use_sphere else (4 if equal_ratio else 3))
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
        r = _equal_ratio_residuals(cams, x_mat) if equal_ratio else _metric_residuals(cams, x_mat)
        if use_sphere:
            r = np.concatenate([r, sphere_weight * _sphere_residuals(x_mat, qa)])
        return r

    chol = np.linalg.cholesky(x0 / x0[0, 0])
    theta0 = np.array([chol[1, 0], chol[1, 1], chol[2, 0], chol[2, 1], chol[2, 2]])
    sol = scipy.optimize.least_squares(residuals, theta0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    t = sol.x
    d = np.array([[1.0, 0, 0], [t[0], t[1], 0], [t[2], t[3], t[4]]])
    if equal_ratio:
        metric_res = float(np.sqrt(np.mean(_equal_ratio_residuals(cams, d @ d.T) ** 2)))
        # Conditioning from the Jacobian in X's six entries (scale is its null direction).
        x_vec = _upper(d @ d.T)
        step = 1e-7 * np.abs(x_vec).max()
        jac = np.stack([(_equal_ratio_residuals(cams, _sym_matrix(x_vec + step * e))
                         - _equal_ratio_residuals(cams, _sym_matrix(x_vec - step * e))) / (2 * step)
                        for e in np.eye(6)], axis=1)
        sv = np.linalg.svd(jac, compute_uv=False)
        sv = np.concatenate([sv, np.zeros(6 - len(sv))]) if len(sv) < 6 else sv
    else:
        metric_res = metric_residual_rms(cams[:, :, :3] @ d)
    aspect, skew = _pixel_shape(cams, d @ d.T)
    # Rotate into camera 0's frame: rows of A_0 D = K R_0 span its image axes in the Euclidean frame
    # (K upper triangular: the y row is alpha_y r_y alone; without skew either row may lead).
    a0 = cams[0, :, :3] @ d
    if equal_ratio:
        ey = a0[1] / np.linalg.norm(a0[1])
        ex = a0[0] - (a0[0] @ ey) * ey
        ex /= np.linalg.norm(ex)
        scale = np.linalg.norm(a0[1])
    else:
        ex = a0[0] / np.linalg.norm(a0[0])
        ey = a0[1] - (a0[1] @ ex) * ex
        ey /= np.linalg.norm(ey)
        scale = np.linalg.norm(a0[0])  # camera 0 becomes unit-scale orthographic: points in image-0 pixels
    rot = np.stack([ex, ey, np.cross(ex, ey)])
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
                         float(sphere_weight if use_sphere else 0.0), constraints, aspect, skew)
