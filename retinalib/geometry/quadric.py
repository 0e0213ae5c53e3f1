"""Sphere and ellipsoid fits to reconstructed points, and their approximation errors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.distance import cdist

from retinalib import validation as check
from retinalib.errors import InputError
from retinalib.geometry.information import bic

#: Above this many points only this many evenly spaced reference candidates are tried (eq. 20).
MAX_REFERENCE_CANDIDATES = 400


@dataclass(frozen=True)
class SphereFit:
    """Centre, radius, the chosen reference point index and the total squared error (eq. 20)."""

    center: np.ndarray
    radius: float
    reference_index: int
    total_error: float


def _check_points(points, minimum: int = 4) -> np.ndarray:
    pts = check.finite_array(points, "points", shape=(None, 3))
    if len(pts) < minimum:
        raise InputError(f"points: need at least {minimum} points of shape (n, 3) to fit a surface, got {pts.shape}")
    return pts


def fit_sphere_reference(points, candidates: int = MAX_REFERENCE_CANDIDATES) -> SphereFit:
    """Fit a sphere by the paper's linear point-based method (eq. 17-20).

    Subtracting the sphere equation of a reference point ``X_k`` from that of every
    other point gives linear equations ``2 (X_j - X_k) . c = |X_j|^2 - |X_k|^2`` in the
    centre ``c`` (eq. 18-19); the radius is then the least-squares radius for that centre,
    the mean distance. The reference minimising the total squared radial error is kept
    (eq. 20). All references are solved at once from running sums (O(n) each).

    >>> rng = np.random.default_rng(0)
    >>> d = rng.normal(size=(50, 3)); d /= np.linalg.norm(d, axis=1)[:, None]
    >>> fit = fit_sphere_reference(np.array([1.0, 2.0, 3.0]) + 5.0 * d)
    >>> np.round(fit.center, 6).tolist(), round(fit.radius, 6)
    ([1.0, 2.0, 3.0], 5.0)
    """
    pts = _check_points(points)
    candidates = check.positive_int(candidates, "candidates")
    n = len(pts)
    shift = pts.mean(axis=0)
    x = pts - shift  # centring keeps the normal equations well conditioned
    sq = np.einsum("na,na->n", x, x)
    s1 = x.sum(axis=0)
    s2 = x.T @ x
    s_sq = sq.sum()
    s_xsq = x.T @ sq
    ref = np.arange(n) if n <= candidates else np.unique(np.linspace(0, n - 1, candidates).astype(int))
    xk, sqk = x[ref], sq[ref]
    # sum_j (x_j - x_k)(x_j - x_k)^T and sum_j (x_j - x_k)(|x_j|^2 - |x_k|^2), for every k
    lhs = s2[None] - s1[None, :, None] * xk[:, None, :] - xk[:, :, None] * s1[None, None, :] \
        + n * xk[:, :, None] * xk[:, None, :]
    rhs = s_xsq[None] - xk * s_sq - s1[None] * sqk[:, None] + n * xk * sqk[:, None]
    # A reference whose system is (numerically) singular cannot define a centre: skip it.
    cond = np.linalg.cond(lhs)
    usable = np.isfinite(cond) & (cond < 1e12)
    if not usable.any():
        raise InputError("points are degenerate (coplanar or collinear); no unique sphere")
    ref, xk, lhs, rhs = ref[usable], xk[usable], lhs[usable], rhs[usable]
    centers = np.linalg.solve(lhs, 0.5 * rhs[..., None])[..., 0]
    # scipy's cdist: the same sums as np.linalg.norm along the last axis (bit for bit), at a twentieth of its time
    if len(ref) * n <= 4e6:
        dist = cdist(centers, x)
    else:  # chunk to bound memory on very large clouds
        dist = np.concatenate([cdist(c, x) for c in np.array_split(centers, 16)])
    radii = dist.mean(axis=1)
    errors = np.sum((dist - radii[:, None]) ** 2, axis=1)
    errors[~np.isfinite(errors)] = np.inf
    best = int(np.argmin(errors))
    return SphereFit(centers[best] + shift, float(radii[best]), int(ref[best]), float(errors[best]))


def fit_sphere_algebraic(points) -> SphereFit:
    """Fit a sphere by linear least squares on |X|^2 = 2 c.X + (R^2 - |c|^2): the plain algebraic fit, the
    baseline that :func:`fit_sphere_reference` (eq. 17-20) improves on for a small cap."""
    pts = _check_points(points)
    shift = pts.mean(axis=0)
    x = pts - shift
    design = np.column_stack([2 * x, np.ones(len(x))])
    sol = np.linalg.lstsq(design, np.einsum("na,na->n", x, x), rcond=None)[0]
    c = sol[:3]
    radius = float(np.sqrt(sol[3] + c @ c))
    dist = np.linalg.norm(x - c, axis=1)
    return SphereFit(c + shift, radius, -1, float(np.sum((dist - radius) ** 2)))


@dataclass(frozen=True)
class EllipsoidFit:
    """Quadric ``(X-o)^T A (X-o) + 2 b^T (X-o) = 1``: origin, A (3x3), b, centre and semi-axes."""

    origin: np.ndarray
    a: np.ndarray
    b: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return self.origin - np.linalg.solve(self.a, self.b)

    @property
    def semi_axes(self) -> np.ndarray:
        """Return the semi-axis lengths (ascending); NaN where the quadric is not an ellipsoid."""
        k = 1.0 + self.b @ np.linalg.solve(self.a, self.b)
        eig = np.linalg.eigvalsh(self.a) / k
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.sort(np.where(eig > 0, 1.0 / np.sqrt(eig), np.nan))

    def algebraic(self, points) -> np.ndarray:
        y = np.asarray(points, float) - self.origin
        return np.einsum("na,ab,nb->n", y, self.a, y) + 2 * y @ self.b - 1.0

    def sampson_distance(self, points) -> np.ndarray:
        """Return the first-order (Sampson) point-to-surface distance, exact to O(d^2)."""
        y = np.asarray(points, float) - self.origin
        grad = 2.0 * (y @ self.a + self.b)
        return np.abs(self.algebraic(points)) / np.linalg.norm(grad, axis=1)


def fit_ellipsoid(points, origin=None) -> EllipsoidFit:
    """Fit a general quadric (9 dof) by linear least squares with the constant fixed (q10 = -1).

    ``origin`` (default: centre of :func:`fit_sphere_reference`) should lie well inside
    the surface, so that the normalisation is well conditioned.

    >>> rng = np.random.default_rng(1)
    >>> d = rng.normal(size=(200, 3)); d /= np.linalg.norm(d, axis=1)[:, None]
    >>> fit = fit_ellipsoid(d * [3.0, 2.0, 1.0] + [1.0, 0.0, 0.0])
    >>> np.round(fit.semi_axes, 6).tolist(), (np.round(fit.center, 6) + 0.0).tolist()  # + 0.0: no -0.0
    ([1.0, 2.0, 3.0], [1.0, 0.0, 0.0])
    """
    pts = _check_points(points)
    o = fit_sphere_reference(pts).center if origin is None else check.finite_array(origin, "origin", shape=(3,))
    y = pts - o
    design = np.column_stack([y[:, 0] ** 2, y[:, 1] ** 2, y[:, 2] ** 2, 2 * y[:, 0] * y[:, 1],
                              2 * y[:, 0] * y[:, 2], 2 * y[:, 1] * y[:, 2], 2 * y])
    q = np.linalg.lstsq(design, np.ones(len(y)), rcond=None)[0]
    a = np.array([[q[0], q[3], q[4]], [q[3], q[1], q[5]], [q[4], q[5], q[2]]])
    return EllipsoidFit(o, a, q[6:9])


def sphere_distances(points, center, radius) -> np.ndarray:
    """Return signed point-to-sphere distances (outside positive)."""
    pts = _check_points(points, 1)
    center = check.finite_array(center, "center", shape=(3,))
    radius = check.positive_float(radius, "radius")
    return np.linalg.norm(pts - center, axis=1) - radius


def sphere_matrix(center, radius) -> np.ndarray:
    """Return the 4 x 4 matrix Q of a sphere: M^T Q M = |X - c|^2 - R^2 for M = (X, 1).

    The unnormalised form eq. 22 is written with; CABA's prior (``curvature.affine.bundle.Quadric``)
    holds the same surface scaled by 1 / R^2 about an origin, the form its parameters are adjusted in.

    >>> sphere_matrix(np.array([1.0, 0.0, 0.0]), 2.0)[3]
    array([-1.,  0.,  0., -3.])
    """
    c = check.finite_array(center, "center", shape=(3,))
    radius = check.positive_float(radius, "radius")
    q = np.eye(4)
    q[:3, 3] = q[3, :3] = 0.0 - c  # not -c: no negative zeros
    q[3, 3] = c @ c - radius**2
    return q


def surface_error_as_written(points, center, radius) -> float:
    """Return the paper's eq. 22 as it is written: the sum over the points of M^T Q M (Q: :func:`sphere_matrix`).

    Each term is |X - c|^2 - R^2 = (d - R)(d + R): signed (points inside and outside the
    sphere cancel), summed (it grows with the number of points) and in squared length units
    (it changes with the reconstruction's scale, which an affine reconstruction does not fix).
    It therefore cannot compare models whose reconstructions differ in scale or point count;
    :func:`surface_error` (RMS distance over the radius) is the project's e2 for that reason.

    >>> pts = np.array([[3.0, 0, 0], [0, 1.0, 0], [0, 0, 2.0], [0, 0, -2.0]])  # 1 outside, 1 inside, 2 on
    >>> surface_error_as_written(pts, np.zeros(3), 2.0), round(surface_error(pts, np.zeros(3), 2.0), 6)
    (2.0, 0.353553)
    """
    pts = _check_points(points, 1)
    m = np.column_stack([pts, np.ones(len(pts))])
    return float(np.einsum("ni,ij,nj->", m, sphere_matrix(center, radius), m))


def surface_error(points, center, radius) -> float:
    """Return e2: RMS distance to the fitted sphere relative to its radius (the project's form of eq. 22).

    Dimensionless, because an affine reconstruction has no absolute scale; the paper's eq. 22
    as written (a signed sum of M^T Q M) is :func:`surface_error_as_written`.

    >>> round(surface_error(np.array([[2.0, 0, 0], [0, 2.0, 0], [0, 0, 2.2], [0, 0, -1.8]]), np.zeros(3), 2.0), 12)
    0.070710678119
    """
    d = sphere_distances(points, center, radius)
    return float(np.sqrt(np.mean(d**2)) / float(radius))


#: Parameters of a sphere (centre, radius), as its BIC counts them.
SPHERE_PARAMETERS = 4


@dataclass(frozen=True)
class SphereGeometricFit:
    """The least-squares sphere on geometric distances ``|X - c| - r``: centre, radius, RSS, BIC (p = 4)."""

    center: np.ndarray
    radius: float
    rss: float
    n_points: int

    @property
    def bic(self) -> float:
        return bic(self.rss, self.n_points, SPHERE_PARAMETERS)


def fit_sphere_geometric(points) -> SphereGeometricFit:
    """Fit a sphere by nonlinear least squares on the distances ``|X - c| - r``, started from eq. 17-20.

    >>> rng = np.random.default_rng(0)
    >>> d = rng.normal(size=(40, 3)); d /= np.linalg.norm(d, axis=1)[:, None]
    >>> fit = fit_sphere_geometric(np.array([1.0, 2.0, 3.0]) + 5.0 * d)
    >>> np.round(fit.center, 9).tolist(), round(fit.radius, 9)
    ([1.0, 2.0, 3.0], 5.0)
    """
    from scipy.optimize import least_squares

    pts = check.finite_array(points, "points", shape=(None, 3))
    if len(pts) < SPHERE_PARAMETERS + 1:
        raise InputError(f"points: a sphere needs at least {SPHERE_PARAMETERS + 1} points, got {len(pts)}")
    start = fit_sphere_reference(pts)
    shift = pts.mean(axis=0)
    x = pts - shift

    def residual(p):
        return np.linalg.norm(x - p[:3], axis=1) - p[3]

    def jacobian(p):
        diff = x - p[:3]
        dist = np.linalg.norm(diff, axis=1)
        return np.column_stack([-diff / dist[:, None], -np.ones(len(x))])

    sol = least_squares(residual, np.append(start.center - shift, start.radius), jac=jacobian, method="lm",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    return SphereGeometricFit(sol.x[:3] + shift, float(abs(sol.x[3])), float(np.sum(sol.fun**2)), len(pts))
