"""Retinal shape beyond the sphere: a conicoid of revolution (vertex radius R, asphericity Q) with a free axis.

**The surface.** In its vertex frame (origin at the vertex, z along the axis of revolution,
positive from the vertex towards the centre of curvature, i.e. into the concave side) the conicoid is

    x^2 + y^2 + (1 + Q) z^2 - 2 R z = 0,

the form myopia research writes retinal shape in (Atchison, Pritchard, Schmid, Scott, Jones, Pope,
"Shape of the retinal surface in emmetropia and myopia", IOVS 46:2698-2707, 2005; the conic
constant of Baker's conicoid equation). ``R`` is the radius of curvature at the vertex and
``Q`` the asphericity:

- ``Q = 0``: a sphere of radius R;
- ``Q > 0``: an oblate ellipsoid (flattened along the axis: equatorial semi-axis
  ``R / sqrt(1 + Q)`` longer than the axial one ``R / (1 + Q)``); Atchison 2005's emmetropic
  retinas, whose ``Q`` falls as the eye elongates in myopia;
- ``-1 < Q < 0``: a prolate ellipsoid (elongated along the axis, axial semi-axis the longer);
- ``Q = -1``: a paraboloid (``z = (x^2 + y^2) / 2R``); ``Q < -1``: a hyperboloid (one sheet of two).

The convention is Atchison 2005's (and optics' conic constant ``k = Q``): same sign, same
meaning (Q > 0 oblate, Q < 0 prolate), Q dimensionless; for a retina seen from the front the
concave side faces the pupil, so +z points forwards from the posterior vertex. An ellipsoid of revolution with axial semi-axis ``c`` and equatorial
``a`` (the cohort's globe, :mod:`retinalib.synthetic.cohort`) is the conicoid with ``R = a^2 / c``
and ``Q = a^2 / c^2 - 1``, so the ellipsoid-of-revolution fit is this one (``semi_axes``).

**The fit** (:func:`fit_conicoid`): 7 parameters (vertex 3, axis direction 2, R, Q) by nonlinear
least squares on the Sampson distance ``F / |grad F|`` of the implicit form
``F = |X - V|^2 + Q z^2 - 2 R z`` (``z = (X - V) . a``): the first-order geometric distance
(Taubin 1991; Sampson 1982). Its error against the true orthogonal distance ``d`` is of order
``d^2 / R`` (0.02 mm of noise on a 12 mm retina: 3e-5 mm, a 0.2 % change of a residual), so the
estimate and its covariance are the geometric fit's to that precision; on points exactly on a
conicoid both are exact. The start is the least-squares (geometric) sphere with Q = 0 and the
axis through the sphere's centre and the points' centroid. The covariance of the parameters is
``s^2 (J^T J)^+`` (J the Jacobian of the distances at the solution, ``s^2 = RSS / (n - 7)``); at
``Q = 0`` the axis is undetermined (any axis through the centre is the same sphere) and the
pseudo-inverse leaves that null direction out, which does not touch R and Q (they are estimable).

**The interval of Q** (:attr:`ConicoidFit.asphericity_interval95`) is the hull of the profile-likelihood
interval (:func:`profile_asphericity_interval`) and ``Q +- 1.96 sigma``
(:attr:`ConicoidFit.asphericity_hull_interval95`), and it is open (-inf, +inf) when the fitted vertex
lies off the points' cap (:attr:`ConicoidFit.vertex_in_cap`). Near a sphere the fit can slide along a
valley of near-spheres (axis tilted, vertex off the cap) where the linearised sigma is small, and there
the linearised interval covered Q in 62-77 % of the tests' caps for Q != 0 (the profile: 88-93 %); at
and near Q = 0, where the axis is not identified, the profile under-covers instead (89 %; 82 % at
0.002 mm, where the linearised one gives 92 %). A vertex off the cap is an extrapolation: the conicoid's
Q then describes the surface where no point is, the likelihood's regular theory does not hold, and
away from the sphere the hull missed the truth for a quarter to 40 % of such fits; so no finite
interval is stated. With that the
stated interval covered Q in 93-96 % of the tests' caps (0.015 mm) and through persp (0.5 px), with
15-38 % of the intervals open; the hull alone, 88-96 %. Its linearised part is also what keeps a
sphere from being called a conicoid (:func:`choose_shape`).

**Sphere or conicoid.** Both are scored by the BIC of their geometric residuals,
``n ln(RSS / n) + p ln n`` (:func:`retinalib.geometry.information.bic`, the one the distortion choice uses; n = number of points),
with ``p = 4`` for the sphere and ``p = 7`` for the conicoid; :func:`choose_shape` takes the
conicoid only when its BIC is lower **and** Q's 95 % interval excludes 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import NamedTuple

import numpy as np

from retinalib import validation as check
from retinalib.errors import InputError
from retinalib.geometry.information import bic
from retinalib.geometry.quadric import SphereGeometricFit, fit_sphere_geometric

#: The conicoid's parameter count (vertex 3, axis direction 2, R, Q) and the sphere's (centre 3, radius).
CONICOID_PARAMETERS = 7
#: The fit starts from the sphere with Q = 0; where that run does not converge, or its vertex lies off the
#: points' cap, it starts again from the next Q here (the lowest cost wins): from Q = 0 alone the axis,
#: which a near-sphere does not determine, can wander off the cap into the valley of near-spheres.
START_ASPHERICITIES = (0.0, -0.5, 0.5)
#: A fit with ``1 + Q`` at most this is a paraboloid (:attr:`ConicoidFit.semi_axes`): its semi-axes would be over
#: 1e8 vertex radii long, and an exact paraboloid fits ``1 + Q`` of a few 1e-16, of either sign, whatever the BLAS.
PARABOLOID_TOLERANCE = 1e-8
#: Two-sided 95 % normal quantile of the intervals.
Z95 = 1.959963984540054
#: The profile interval of Q is searched this far from the estimate; an end not reached there is open (inf).
PROFILE_Q_REACH = 10.0
#: ... and its ends are located to this precision in Q.
PROFILE_Q_TOLERANCE = 0.005
#: Each Q is refitted from the cap's own conicoid and from four with their axis tilted this far from it: in the
#: valley of near-spheres a refit from one start can stay in the wrong basin.
PROFILE_START_TILT_DEG = 20.0
#: Past the first Q above the limit this many more steps are tried, for where the profile dips back below it.
PROFILE_LOOKAHEAD = 2



@dataclass(frozen=True)
class ConicoidFit:
    """A conicoid of revolution fitted to points, with the sphere fitted to the same points.

    ``vertex`` (3,) and ``axis`` (3,, unit, from the vertex towards the centre of curvature) in
    the points' frame; ``vertex_radius`` (R) in the points' length unit; ``asphericity`` (Q,
    dimensionless, Atchison 2005's sign: module docstring); ``covariance_rq`` the 2 x 2 covariance
    of (R, Q); ``rms_distance`` the RMS Sampson (first-order geometric) distance; ``rss`` its sum of
    squares; ``sphere`` the geometric sphere fit; ``converged`` and ``iterations`` of the optimiser.
    """

    vertex: np.ndarray
    axis: np.ndarray
    vertex_radius: float
    asphericity: float
    covariance_rq: np.ndarray
    rms_distance: float
    rss: float
    n_points: int
    sphere: SphereGeometricFit
    converged: bool
    iterations: int
    vertex_angle_deg: float = float("nan")
    cap_half_angle_deg: float = float("nan")
    points: np.ndarray | None = field(default=None, repr=False, compare=False)  # what was fitted (the profile)
    variance_factor: float = 1.0  # the points' noise variance over what their residuals alone give (:meth:`inflated`)

    def inflated(self, factor: float) -> "ConicoidFit":
        """This fit with its uncertainty widened: the covariance of (R, Q) and the profile's RSS limit scaled by
        ``factor`` (>= 1: where the points' errors are correlated, their residuals understate the noise; see
        :func:`retinalib.curvature.shape.retinal_shape`)."""
        factor = float(factor)
        if not np.isfinite(factor) or factor < 1.0:
            raise InputError(f"factor: the variance factor must be a finite number >= 1, got {factor}")
        return replace(self, covariance_rq=self.covariance_rq * factor, variance_factor=self.variance_factor * factor)

    @property
    def vertex_in_cap(self) -> bool:
        """Whether the vertex lies within the points' cap: seen from the sphere's centre, its angle from the
        points' mean direction (``vertex_angle_deg``) is at most the farthest point's (``cap_half_angle_deg``).

        A vertex outside is an extrapolation, and there the interval of Q is not to be trusted: near a
        sphere the axis is barely determined and the fit can slide far off the cap along that valley,
        where its linearised sigma is small (0.015 mm on a 50-degree cap: 15-21 % of fits have their
        vertex outside; their linearised intervals cover Q in 0-29 % of seeds for Q != 0, their hull
        intervals in 67-76 % at Q = -0.5 and +0.3). The stated interval is open for them
        (:attr:`asphericity_interval95`).
        """
        return bool(self.vertex_angle_deg <= self.cap_half_angle_deg)

    @property
    def vertex_radius_sigma(self) -> float:
        return float(np.sqrt(max(self.covariance_rq[0, 0], 0.0)))

    @property
    def asphericity_sigma(self) -> float:
        return float(np.sqrt(max(self.covariance_rq[1, 1], 0.0)))

    @property
    def vertex_radius_interval95(self) -> tuple[float, float]:
        s = Z95 * self.vertex_radius_sigma
        return (self.vertex_radius - s, self.vertex_radius + s)

    @property
    def asphericity_wald_interval95(self) -> tuple[float, float]:
        """Q +- 1.96 sigma (linearised): too narrow where the fit lies in the valley of near-spheres."""
        s = Z95 * self.asphericity_sigma
        return (self.asphericity - s, self.asphericity + s)

    @cached_property
    def asphericity_profile_interval95(self) -> tuple[float, float]:
        """The 95 % profile-likelihood interval of Q (:func:`profile_asphericity_interval`); the linearised
        one for a fit that does not hold its points."""
        if self.points is None:
            return self.asphericity_wald_interval95
        return profile_asphericity_interval(self, variance_factor=self.variance_factor)

    @property
    def asphericity_hull_interval95(self) -> tuple[float, float]:
        """The hull of the profile and the linearised 95 % intervals of Q, wherever the vertex lies.

        Each fails where the other holds: the linearised one in the valley of near-spheres (axis tilted,
        vertex off the cap: coverage 62-77 % for Q != 0 on the tests' caps, the profile 88-93 %), the profile
        one at and near Q = 0, where the axis is not identified (89 %; 82 % at 0.002 mm, where the linearised
        one gives 92 %). The hull covered 88-93 % at 0.015 mm and 92-94 % at 0.002 mm (100 seeds per Q = -0.5,
        -0.2, 0, +0.3; tests/test_conicoid.py); where the fit is nearly linear the two agree and it is no
        wider.
        """
        (a, b), (c, d) = self.asphericity_wald_interval95, self.asphericity_profile_interval95
        return (min(a, c), max(b, d))

    @property
    def asphericity_interval95(self) -> tuple[float, float]:
        """The stated 95 % interval of Q: :attr:`asphericity_hull_interval95` when the vertex lies within the
        points' cap, else open, (-inf, +inf).

        Off the cap the hull held the truth for 67 / 90 / 100 / 76 % of the fits at Q = -0.5 / -0.2 / 0 / +0.3
        (0.015 mm, 50-degree cap, 15-21 such fits per 100 seeds), through persp for 61 / 97 / 100 / 72 % (28-38
        per 100): away from the sphere it is not to be trusted there, so it states nothing. Measured over 100 seeds per Q = -0.5 /
        -0.2 / 0 / +0.3 (tests/test_conicoid.py): on the caps the stated interval covered 93 / 95 / 93 / 96 %
        (the hull 88 / 93 / 93 / 92 %), with 15-21 % of the intervals open; through persp at 0.5 px
        (:func:`retinalib.curvature.shape.retinal_shape`), 96 / 96 / 96 / 96 % (the hull 85 / 95 / 96 / 88 %),
        with 28-38 % open, and among the fits with their vertex in the cap 94 / 94 / 94 / 94 %.
        """
        if not self.vertex_in_cap:
            return (-np.inf, np.inf)
        return self.asphericity_hull_interval95

    @property
    def bic(self) -> float:
        """BIC of the conicoid (p = 7) on the points' geometric residuals."""
        return bic(self.rss, self.n_points, CONICOID_PARAMETERS)

    @property
    def bic_sphere(self) -> float:
        """BIC of the sphere (p = 4) on the same points."""
        return self.sphere.bic

    @property
    def semi_axes(self) -> tuple[float, float] | None:
        """(axial, equatorial) semi-axes ``R / (1 + Q)``, ``R / sqrt(1 + Q)`` of the ellipsoid of
        revolution; None when ``Q <= -1`` (a paraboloid or hyperboloid has none), or ``1 + Q`` is below
        :data:`PARABOLOID_TOLERANCE` (a paraboloid to rounding: an exact one fits ``1 + Q`` of 1e-16 or so)."""
        if 1.0 + self.asphericity <= PARABOLOID_TOLERANCE:
            return None
        q1 = 1.0 + self.asphericity
        return (self.vertex_radius / q1, self.vertex_radius / np.sqrt(q1))

    @property
    def shape(self) -> str:
        """``"conicoid"`` or ``"sphere"``: :func:`choose_shape`."""
        return choose_shape(self)

    def distances(self, points) -> np.ndarray:
        """Return the signed Sampson distances of ``points`` (n, 3) to this conicoid."""
        pts = check.finite_array(points, "points", shape=(None, 3))
        return _sampson(pts, self.vertex, self.axis, self.vertex_radius, self.asphericity)


def choose_shape(fit: ConicoidFit) -> str:
    """Return ``"conicoid"`` when it beats the sphere by BIC and Q's 95 % hull interval excludes 0, else ``"sphere"``.

    The hull (:attr:`ConicoidFit.asphericity_hull_interval95`), not the stated interval, decides, so that a
    conicoid the points prefer is still named when its vertex lies off the cap (the caller reports it as
    undetermined, :func:`retinalib.curvature.shape.retinal_shape`). The hull's linearised part is what
    vetoes: where BIC prefers the conicoid the profile interval nearly always excludes 0 (the RSS fell
    by more than about 3 ln n s^2). Through persp at 0.5 px (points with correlated errors) BIC with the
    profile's veto alone called 8 of 100 spherical retinas conicoids; with the hull's, once the
    reconstruction's covariance widens it (:func:`retinalib.curvature.shape.retinal_shape`), none
    (tests/test_conicoid.py).

    >>> rng = np.random.default_rng(3)
    >>> r, phi = 5.0 * np.sqrt(rng.random(200)), rng.uniform(0, 2 * np.pi, 200)
    >>> pts = points_on_conicoid(12.0, 0.3, r, phi) + rng.normal(0, 0.002, (200, 3))
    >>> choose_shape(fit_conicoid(pts)), choose_shape(fit_conicoid(points_on_conicoid(12.0, 0.0, r, phi)
    ...                                                             + rng.normal(0, 0.002, (200, 3))))
    ('conicoid', 'sphere')
    """
    if fit.bic >= fit.bic_sphere:
        return "sphere"
    lo, hi = fit.asphericity_hull_interval95
    return "sphere" if lo <= 0.0 <= hi else "conicoid"


def points_on_conicoid(vertex_radius: float, asphericity: float, radial, azimuth_rad, axis=(0.0, 0.0, 1.0),
                       vertex=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Return points (n, 3) of the conicoid at distance ``radial`` from its axis and azimuth ``azimuth_rad``.

    The sheet through the vertex: ``z = rho^2 / (R (1 + sqrt(1 - (1 + Q) rho^2 / R^2)))`` (the
    sag of the conic, exact for every Q), turned so that +z is ``axis`` and moved to ``vertex``.

    >>> points_on_conicoid(2.0, -1.0, [2.0], [0.0]).round(12).tolist()  # paraboloid: z = rho^2 / 2R
    [[2.0, 0.0, 1.0]]
    """
    r = check.positive_float(vertex_radius, "vertex_radius")
    q = check.finite_float(asphericity, "asphericity")
    rho = check.finite_array(radial, "radial", shape=(None,))
    phi = check.finite_array(azimuth_rad, "azimuth_rad", shape=(len(rho),))
    if np.any((1.0 + q) * rho**2 > r**2):
        raise InputError(f"radial: the conicoid R = {r:g}, Q = {q:g} reaches only rho <= R / sqrt(1 + Q) = "
                         f"{r / np.sqrt(1.0 + q):g} from its axis, got up to {np.max(rho):g}")
    z = rho**2 / (r * (1.0 + np.sqrt(1.0 - (1.0 + q) * rho**2 / r**2)))
    local = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)
    a = _unit(check.finite_array(axis, "axis", shape=(3,)), "axis")
    e1, e2 = _perpendicular(a)
    return local @ np.stack([e1, e2, a]) + check.finite_array(vertex, "vertex", shape=(3,))


def _unit(v: np.ndarray, name: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not n > 0:
        raise InputError(f"{name} must be a non-zero vector, got {v.tolist()}")
    return v / n


def _perpendicular(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing the unit ``a`` to a right-handed orthonormal frame (e1, e2, a)."""
    helper = np.eye(3)[int(np.argmin(np.abs(a)))]
    e2 = np.cross(a, helper)
    e2 /= np.linalg.norm(e2)
    return np.cross(e2, a), e2


def _sampson(pts, vertex, axis, r, q) -> np.ndarray:
    """Sampson distance ``F / |grad F|`` of ``F = |d|^2 + Q z^2 - 2 R z``, ``d = X - V``, ``z = d . a``
    (compiled: :func:`retinalib.geometry._kernels.conicoid_sampson`)."""
    from retinalib.geometry import _kernels

    return _kernels.conicoid_sampson(_c(pts), _c(vertex), _c(axis), float(r), float(q))


def _sampson_jacobian(x, p, a0, e1, e2) -> np.ndarray:
    """Return d r / d p (n, 7) of the Sampson distance ``r = F / g``, ``g = |grad F| = 2 |w|``.

    With ``d = X - V``, ``z = d . a``, ``w = d + (Q z - R) a``: ``dF/dV = -2 w``, ``dF/da = 2 (Q z - R) d``,
    ``dF/dR = -2 z``, ``dF/dQ = z^2``; ``dw/dV = -I - Q a a^T``, ``dw/da = (Q z - R) I + Q a d^T``,
    ``dw/dR = -a``, ``dw/dQ = z a``; ``dg = 2 w^T dw / |w|``; ``dr = dF / g - F dg / g^2``; the axis
    ``a = (a0 + alpha e1 + beta e2) / |.|``, so ``da/dalpha = (I - a a^T) e1 / |.|``. Compiled
    (:func:`retinalib.geometry._kernels.conicoid_sampson_jacobian`): the profile of Q evaluates it some
    thousand times per fit.
    """
    from retinalib.geometry import _kernels

    return _kernels.conicoid_sampson_jacobian(_c(x), _c(p), _c(a0), _c(e1), _c(e2))


class _Solution(NamedTuple):
    """One MINPACK run (:func:`_minpack`): the parameters, the residuals there, RSS / 2, evaluations, converged."""

    x: np.ndarray
    fun: np.ndarray
    cost: float
    evaluations: int
    converged: bool


def _minpack(residual, jacobian, x0, tolerance: float, max_evaluations: int) -> _Solution:
    """Levenberg-Marquardt of MINPACK (``scipy.optimize.leastsq``, the routine ``least_squares(method="lm")``
    runs, without its per-evaluation wrappers: the same iterates, in half the time on these small problems)."""
    from scipy.optimize import leastsq

    with np.errstate(over="ignore"):  # leastsq also inverts R for a covariance we do not use
        x, _, info, _, status = leastsq(residual, x0, Dfun=jacobian, full_output=True, ftol=tolerance,
                                        xtol=tolerance, gtol=tolerance, maxfev=max_evaluations)
    fun = info["fvec"]
    return _Solution(x, fun, 0.5 * float(fun @ fun), int(info["nfev"]), status in (1, 2, 3, 4))  # 1-4: converged


def _c(values) -> np.ndarray:
    """``values`` as a C-contiguous float64 array (what the compiled kernels take)."""
    return np.ascontiguousarray(values, dtype=float)


def fit_conicoid(points, sphere: SphereGeometricFit | None = None, max_evaluations: int = 150) -> ConicoidFit:
    """Fit a conicoid of revolution ``x^2 + y^2 + (1 + Q) z^2 - 2 R z = 0`` with a free axis to ``points``.

    Nonlinear least squares (scipy's Levenberg-Marquardt, MINPACK, analytic Jacobian) on
    the Sampson distance over 7 parameters: the vertex, two angles that turn the start's axis, R
    and Q; started from the geometric sphere (``sphere``, default :func:`fit_sphere_geometric`) with
    Q = 0, the axis from the points' centroid through the sphere's centre and the vertex where it
    leaves the sphere on the points' side. The returned axis points from the vertex towards the
    centre of curvature (R > 0). The covariance of (R, Q) is ``s^2 (J^T J)^+`` restricted to them,
    ``s^2 = RSS / (n - 7)`` (module docstring). Needs at least 8 points; the cap should span enough
    angle for Q to show (its effect on the sag grows as rho^4 / R^3: 0.045 Q mm at rho = 5 mm,
    R = 12 mm).

    >>> r, phi = np.linspace(0.5, 5.0, 30), np.linspace(0.0, 12 * np.pi, 30)
    >>> fit = fit_conicoid(points_on_conicoid(12.0, -0.5, r, phi, axis=(0.1, 0.2, 1.0), vertex=(1.0, 0.0, 2.0)))
    >>> round(fit.vertex_radius, 9), round(fit.asphericity, 9), (np.round(fit.vertex, 9) + 0.0).tolist()
    (12.0, -0.5, [1.0, 0.0, 2.0])
    """
    pts = check.finite_array(points, "points", shape=(None, 3))
    n = len(pts)
    if n < CONICOID_PARAMETERS + 1:
        raise InputError(f"points: a conicoid (7 parameters) needs at least {CONICOID_PARAMETERS + 1} points, got {n}")
    max_evaluations = check.positive_int(max_evaluations, "max_evaluations")
    sph = fit_sphere_geometric(pts) if sphere is None else sphere
    shift = pts.mean(axis=0)
    x = pts - shift
    centre = sph.center - shift
    a0 = _unit(centre, "the sphere centre's offset from the centroid") if np.linalg.norm(centre) > 1e-12 * sph.radius \
        else np.array([0.0, 0.0, 1.0])
    e1, e2 = _perpendicular(a0)
    scale = sph.radius  # lengths in units of the sphere radius: a well-scaled problem

    def unpack(p):
        a = a0 + p[3] * e1 + p[4] * e2
        return p[:3], a / np.linalg.norm(a), p[5], p[6]

    xs = x / scale

    def residual(p):
        v, a, r, q = unpack(p)
        return _sampson(xs, v, a, r, q)

    def jacobian(p):
        return _sampson_jacobian(xs, p, a0, e1, e2)

    v0 = (centre - sph.radius * a0) / scale
    rays = xs - centre / scale  # directions of the points from the sphere's centre
    rays /= np.linalg.norm(rays, axis=1)[:, None]
    mean = _unit(rays.sum(axis=0), "the points' mean direction from the sphere's centre")
    cap = float(np.degrees(np.arccos(np.clip(rays @ mean, -1.0, 1.0))).max())

    def vertex_angle(p):
        v = unpack(p)[0] - centre / scale
        return float(np.degrees(np.arccos(np.clip(mean @ v / max(np.linalg.norm(v), 1e-300), -1.0, 1.0))))

    sol = None
    for q0 in START_ASPHERICITIES:
        p0 = np.concatenate([v0, [0.0, 0.0, 1.0, q0]])
        run = _minpack(residual, jacobian, p0, 1e-12, max_evaluations)
        if sol is None or run.cost < sol.cost * (1.0 - 1e-9):
            sol = run
        if sol.converged and vertex_angle(sol.x) <= cap:  # converged with the vertex on the cap: done
            break
    v, a, r, q = unpack(sol.x)
    if r < 0:  # the same surface seen from its other side: F(-a, -R) = F(a, R)
        a, r = -a, -r
    rss = float(np.sum(sol.fun**2)) * scale**2
    # the Jacobian in the points' units: residuals and lengths (vertex, R) were in units of ``scale``
    units = np.array([scale, scale, scale, 1.0, 1.0, scale, 1.0])
    j = jacobian(sol.x) * scale / units[None, :]
    dof = max(n - CONICOID_PARAMETERS, 1)
    s2 = rss / dof
    norms = np.linalg.norm(j, axis=0)
    norms[norms == 0] = 1.0
    jn = j / norms
    cov_n = np.linalg.pinv(jn.T @ jn, rcond=1e-12, hermitian=True)
    cov = s2 * cov_n / np.outer(norms, norms)
    cov_rq = cov[5:7, 5:7].copy()
    vertex = v * scale + shift
    at = vertex_angle(sol.x)
    return ConicoidFit(vertex, a, float(r * scale), float(q), cov_rq, float(np.sqrt(rss / n)), rss, n,
                       sph, sol.converged, sol.evaluations, at, cap, pts)


def profile_asphericity_interval(fit: ConicoidFit, level: float = 0.95, variance_factor: float = 1.0
                                 ) -> tuple[float, float]:
    """Return the profile-likelihood interval of Q: the Q whose best conicoid (vertex, axis and R refitted)
    raises the RSS by at most ``F(level; 1, n - 7) k s^2`` over the fit's, ``s^2 = RSS / (n - 7)``, ``k``
    the ``variance_factor`` (1 for independent errors; :meth:`ConicoidFit.inflated`).

    Why not Q +- 1.96 sigma: near a sphere the axis is barely determined, and a fit can slide along that
    valley (axis tilted, vertex off the points' cap) to where its linearised sigma is small; the profile
    follows the valley. Each Q is refitted from the previous one's solution, from the cap's own conicoid
    (vertex where the points' mean direction leaves the sphere, axis back through its centre) and from four
    with their axis tilted by :data:`PROFILE_START_TILT_DEG`, the lowest RSS kept (from two starts, a
    valley fit's profile was seen to stay in the wrong basin and leave the true Q outside); the ends are
    bracketed outwards from the estimate, looking :data:`PROFILE_LOOKAHEAD` steps past the first Q above the
    limit for a dip back below it, then found by Brent's method to :data:`PROFILE_Q_TOLERANCE`. An end the RSS does not reach within :data:`PROFILE_Q_REACH` of the
    estimate is open (``-inf`` / ``inf``): the points do not bound Q on that side. Should a refit find a
    lower RSS than the fit's, the search is rerun about it (the interval's centre, then, is not the fit's Q).
    Measured on the tests' caps (100 points, 0.015 mm, 50 degrees, 100 seeds per Q = -0.5, -0.2, 0, +0.3):
    coverage 88 / 93 / 89 / 89 %, the linearised interval's 62 / 77 / 92 / 68 % (tests/test_conicoid.py; with two
    starts instead of six the profile gave 87 / 93 / 85 / 88 %).
    """
    from scipy.optimize import brentq
    from scipy.stats import f as f_dist

    if fit.points is None:
        raise InputError("fit: the profile of Q needs the fitted points (a ConicoidFit from fit_conicoid)")
    pts = fit.points
    n = len(pts)
    shift, scale = pts.mean(axis=0), fit.sphere.radius
    xs = (pts - shift) / scale
    a0 = fit.axis
    e1, e2 = _perpendicular(a0)
    threshold = float(f_dist.ppf(level, 1, max(n - CONICOID_PARAMETERS, 1))) * float(variance_factor)
    fitted = np.concatenate([(fit.vertex - shift) / scale, [0.0, 0.0, fit.vertex_radius / scale]])
    starts = [fitted]
    centre = (fit.sphere.center - shift) / scale
    rays = xs - centre
    mean = rays.sum(axis=0)
    mean /= max(np.linalg.norm(mean), 1e-300)
    u, w = _perpendicular(mean)
    tilt = np.tan(np.radians(PROFILE_START_TILT_DEG))
    for d in (mean, *(mean + tilt * sign * v for v in (u, w) for sign in (-1.0, 1.0))):
        d = d / np.linalg.norm(d)
        cos = float(-d @ a0)  # this start's axis (from its vertex back to the centre) in the chart of the fit's
        if cos > 0.05:
            starts.append(np.concatenate([centre + d * fit.sphere.radius / scale, [-(d @ e1) / cos, -(d @ e2) / cos,
                                                                                    1.0]]))

    def rss_at(q, warm, every_start=True):
        def residual(p):
            a = a0 + p[3] * e1 + p[4] * e2
            return _sampson(xs, p[:3], a / np.linalg.norm(a), p[5], q)

        def jacobian(p):
            return _sampson_jacobian(xs, np.append(p, q), a0, e1, e2)[:, :6]

        best = None
        for start in (warm, *(starts[1:] if every_start else starts[1:2])):
            sol = _minpack(residual, jacobian, start, 1e-10, 100)
            if best is None or sol.cost < best.cost:
                best = sol
        return 2.0 * best.cost * scale**2, best.x

    def search(rss_min, q_hat, x_hat):
        s2 = rss_min / max(n - CONICOID_PARAMETERS, 1)
        lowest = (rss_min, q_hat, x_hat)
        ends = []
        for side in (-1.0, 1.0):
            step = max(2.0 * fit.asphericity_sigma, 0.05)
            inner_q, inner_x, end = q_hat, x_hat, side * np.inf
            outside = []  # the steps beyond inner_q found above the limit (the profile may dip back below it)
            # the distance from q_hat is kept as a number, not recomputed from q: q_hat + 10 - q_hat can round
            # below 10, and a search that compared that against the reach never ended (#28)
            inner_offset = 0.0
            while len(outside) <= PROFILE_LOOKAHEAD:
                offset = min((outside[-1][2] if outside else inner_offset) + step, PROFILE_Q_REACH)
                q = q_hat + side * offset
                rss, x = rss_at(q, outside[-1][1] if outside else inner_x)
                if rss < lowest[0]:
                    lowest = (rss, q, x)
                if (rss - rss_min) / s2 >= threshold:
                    outside.append((q, x, offset))
                else:
                    inner_q, inner_x, inner_offset, outside = q, x, offset, []
                if offset >= PROFILE_Q_REACH:  # the reach: above the limit there, or open
                    break
                step *= 1.6
            if outside:
                first_out = outside[0][0]

                def excess(qq, warm=inner_x):
                    return (rss_at(qq, warm, every_start=False)[0] - rss_min) / s2 - threshold

                end = first_out if excess(inner_q) >= 0.0 else brentq(excess, inner_q, first_out,
                                                                      xtol=PROFILE_Q_TOLERANCE)
            ends.append(float(end))
        return tuple(ends), lowest

    ends, lowest = search(fit.rss, fit.asphericity, fitted)
    if lowest[0] < fit.rss * (1.0 - 1e-9):  # the fit was not the least-squares conicoid: measure against the better one
        ends, _ = search(*lowest)
    return ends



def asphericity_point_gradient(fit: ConicoidFit) -> np.ndarray:
    """Return dQ/dX (n, 3): how the fitted Q moves with each fitted point (Gauss-Newton, by the implicit
    function theorem at the solution: ``dtheta/dX_i = -(J^T J)^+ J_i^T dr_i/dX_i``; the terms in the residual
    times its second derivative are left out, a 10-30 % error at the noise of a reconstruction, checked
    against refits in tests/test_conicoid.py). With a covariance of the points it gives the variance of Q
    the points' correlated errors imply (:func:`retinalib.curvature.shape.retinal_shape`)."""
    if fit.points is None:
        raise InputError("fit: the gradient of Q needs the fitted points (a ConicoidFit from fit_conicoid)")
    pts = fit.points
    shift, scale = pts.mean(axis=0), fit.sphere.radius  # Q is unchanged by a similarity: the frame's own motion drops out
    xs = (pts - shift) / scale
    a = fit.axis
    e1, e2 = _perpendicular(a)
    v, r, q = (fit.vertex - shift) / scale, fit.vertex_radius / scale, fit.asphericity
    jac = _sampson_jacobian(xs, np.concatenate([v, [0.0, 0.0, r, q]]), a, e1, e2)
    dr_dx = -jac[:, :3]  # r_i depends on X_i and the vertex only through X_i - V: d r_i / d X_i = -d r_i / d V
    norms = np.linalg.norm(jac, axis=0)
    norms[norms == 0] = 1.0
    jn = jac / norms
    row = (np.linalg.pinv(jn.T @ jn, rcond=1e-12, hermitian=True) @ jn.T)[6] / norms[6]  # dQ / d r_i
    return -(row[:, None] * dr_dx) / scale
