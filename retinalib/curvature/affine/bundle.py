"""Bundle adjustment in the affine space: ABA (eq. 11), CABA (eq. 12), CABA-LDU (eq. 15).

Unknowns: per view an affine camera ``[A | t]`` (8 parameters: the paper's 6 for centred
data plus the translation, which lens distortion needs because it does not commute with
centring), per point ``X_j`` (3), for CABA the ellipsoid ``Q`` (9), for CABA-LDU the free
distortion coefficients of one model of table I.

Residuals (all in pixels):

* reprojection ``d(A_i X_j + t_i; k) - x_ij`` (eq. 11, with the distortion ``d`` of
  eq. 13-14 for CABA-LDU, eq. 15);
* the ellipsoid prior of eq. 12, ``sqrt(rho) * f(X_j) / g0`` with
  ``f(X) = y^T A y + 2 b^T y - 1``, ``y = X - o``. This is ``M^T Q M`` with the
  normalisation ``q10 = -1`` in a frame centred at ``o`` (the centre of the initial
  sphere fit; normalising at the centroid, which nearly lies on the surface, is
  ill-conditioned). ``g0`` is the median gradient norm of ``f`` at the start, so the
  prior residual is about the distance to the ellipsoid in affine units of image-0
  pixels and ``rho = 1`` weighs it like one pixel of reprojection error. The default
  ``DEFAULT_RHO = 10`` comes from notebook 02's sweep (0.01-1000, 1 and 2 px of noise)
  on an earlier distant-camera family (100 mm, 2.7 % relative depth by eq. 7): there CABA
  had a higher e1 than ABA at rho <= 1 and a lower one for every rho >= 10; on exact affine
  cameras rho >= 10 is also the best. rho = 1 was too weak a prior for the ordering the
  paper claims. On the present distant family (60 mm, 4.2 %, inside the paper's 3-6 %)
  rho = 10 is still below ABA at 1 px but level with it at 2 px, where only rho = 100 is
  below: the sweep's table says so, and the default was not re-chosen.

Solver: Levenberg-Marquardt with analytic Jacobians. Each reprojection residual touches
one camera and one point, so the point blocks (3 x 3) are eliminated by the Schur
complement and only the small reduced camera system (8 v + |k| + 9) is factorised: the
cost per iteration is linear in the number of points. The affine gauge (12 dof) is fixed
explicitly by holding camera 0 (8 parameters) and the first row and x-translation of
camera 1 (4 parameters) at their initial values. The cost, the normal equations and the Schur
complement are compiled (:mod:`retinalib.curvature.affine._kernels`, one pass over the observations);
the loop is :func:`levenberg_marquardt` below.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from retinalib import validation as check
from retinalib.curvature.affine.factorization import project_affine, validate_observations
from retinalib.curvature import levenberg_marquardt as lm
from retinalib.curvature.methods import AFFINE_METHODS, METHODS as _ALL_METHODS, parse_method
from retinalib.errors import InputError
from retinalib.geometry.distortion import DistortionFrame, distort_normalised, model_indices

#: The affine methods with a bundle adjustment (aba, caba, caba-ldu).
METHODS = tuple(name for name in AFFINE_METHODS if _ALL_METHODS[name].adjusted)
DEFAULT_RHO = 10.0  # weight of the eq.-12 prior; see the module docstring for the evidence
N_CAMERA = 8
N_QUADRIC = 9


@dataclass(frozen=True)
class Quadric:
    """Ellipsoid ``f(X) = (X-o)^T A (X-o) + 2 b^T (X-o) - 1 = 0`` (the paper's Q, eq. 12)."""

    origin: np.ndarray
    a: np.ndarray
    b: np.ndarray

    @classmethod
    def from_sphere(cls, center, radius) -> "Quadric":
        """Return the quadric of the sphere |X - center| = radius."""
        radius = check.positive_float(radius, "radius")
        return cls(check.finite_array(center, "center", shape=(3,)), np.eye(3) / radius**2, np.zeros(3))

    @classmethod
    def from_vector(cls, origin, q) -> "Quadric":
        """Return the quadric of parameters ``q = (a11, a22, a33, a12, a13, a23, b1, b2, b3)``."""
        q = check.as_real_array(q, "q", shape=(9,))
        origin = check.as_real_array(origin, "origin", shape=(3,))
        a = np.array([[q[0], q[3], q[4]], [q[3], q[1], q[5]], [q[4], q[5], q[2]]])
        return cls(origin, a, np.asarray(q[6:9], float))

    def vector(self) -> np.ndarray:
        a = self.a
        return np.array([a[0, 0], a[1, 1], a[2, 2], a[0, 1], a[0, 2], a[1, 2], *self.b])

    def matrix(self) -> np.ndarray:
        """Return Q (4 x 4) in the frame of ``origin``, with Q[3, 3] = -1."""
        q = np.zeros((4, 4))
        q[:3, :3], q[:3, 3], q[3, :3], q[3, 3] = self.a, self.b, self.b, -1.0
        return q

    def evaluate(self, points: np.ndarray) -> np.ndarray:
        """Return f at points (n, 3): zero on the surface."""
        y = points - self.origin
        return np.einsum("na,ab,nb->n", y, self.a, y) + 2.0 * y @ self.b - 1.0


@dataclass
class BundleResult:
    """Outcome of one bundle adjustment."""

    method: str
    cameras: np.ndarray  # (v, 2, 4)
    points: np.ndarray  # (n, 3)
    distortion_k: np.ndarray  # kc1..kc5 (zeros unless CABA-LDU)
    distortion_model: int | None
    quadric: Quadric | None
    cost_history: list[float] = field(default_factory=list)
    iterations: int = 0
    converged: bool = False
    status: str = ""
    reprojection_rms_px: float = float("nan")
    runtime_s: float = 0.0


class BundleProblem:
    """Residuals and analytic Jacobians of ABA / CABA / CABA-LDU for fixed observations."""

    def __init__(self, observations_px, frame: DistortionFrame, method="aba", distortion_model=None,
                 rho=DEFAULT_RHO, quadric_origin=None, prior_scale=1.0):
        spec = parse_method(method, METHODS)
        if spec.distortion and distortion_model is None:
            raise InputError(f"method {spec.name} needs a distortion model 1..5")
        if not check.is_real(rho) or not 0 <= rho <= 1e6:  # also refuses NaN
            raise InputError(f"rho must be a number between 0 and 1e6 (1 weighs a prior residual like one pixel), "
                             f"got {rho!r}")
        if not isinstance(frame, DistortionFrame):
            raise InputError(f"frame must be a DistortionFrame, got {type(frame).__name__}")
        prior_scale = check.positive_float(prior_scale, "prior_scale")
        # the gauge holds camera 0 and half of camera 1; an affine reconstruction needs 4 points
        self.obs = np.ascontiguousarray(validate_observations(observations_px, "observations_px", min_views=2,
                                                              min_points=4), dtype=float)
        self.n_views, self.n_points = self.obs.shape[:2]
        self.frame = frame
        self.method = spec.name
        self.model = distortion_model if spec.distortion else None
        self.k_index = list(model_indices(self.model)) if self.model else []
        self.use_prior = spec.prior
        self.prior_weight = np.sqrt(rho) / prior_scale
        self.origin = np.zeros(3) if quadric_origin is None else check.finite_array(quadric_origin, "quadric_origin",
                                                                                     shape=(3,))
        self.n_k = len(self.k_index)
        self.n_global = N_CAMERA * self.n_views + self.n_k + (N_QUADRIC if self.use_prior else 0)
        free = np.ones(self.n_global, bool)
        free[:N_CAMERA] = False  # camera 0
        free[N_CAMERA:N_CAMERA + 4] = False  # camera 1: first row and t_x
        self.free = free
        self.free_index = np.flatnonzero(free)
        self._k_index = np.array(self.k_index, dtype=np.int64)  # for the compiled kernels
        self._center = np.array(frame.center_px, dtype=float)

    # ------------------------------------------------------------ packing
    def pack(self, cameras, k_free=None, quadric: Quadric | None = None) -> np.ndarray:
        parts = [np.asarray(cameras, float).reshape(-1)]
        parts.append(np.zeros(self.n_k) if k_free is None else np.asarray(k_free, float))
        if self.use_prior:
            parts.append(quadric.vector())
        return np.concatenate(parts)

    def unpack(self, g: np.ndarray):
        nc = N_CAMERA * self.n_views
        cameras = g[:nc].reshape(self.n_views, 2, 4)
        k = np.zeros(5)
        k[self.k_index] = g[nc:nc + self.n_k]
        q = g[nc + self.n_k:] if self.use_prior else None
        return cameras, k, q

    def quadric(self, g) -> Quadric | None:
        q = self.unpack(g)[2]
        return None if q is None else Quadric.from_vector(self.origin, q)

    # ------------------------------------------------------------ residuals
    def predict(self, g, points):
        """Return predicted image points (v, n, 2) and the undistorted ones."""
        cameras, k, _ = self.unpack(g)
        p = project_affine(cameras, points)
        if self.model is None:
            return p, p
        return self.frame.to_pixels(distort_normalised(self.frame.normalise(p), k)), p

    def _prior(self, q, points):
        y = points - self.origin
        a = np.array([[q[0], q[3], q[4]], [q[3], q[1], q[5]], [q[4], q[5], q[2]]])
        ay = y @ a
        f = np.einsum("na,na->n", ay, y) + 2.0 * y @ q[6:9] - 1.0
        return f, ay, y

    def residuals(self, g, points) -> np.ndarray:
        """Return the stacked residual vector: reprojection (v*n*2), then prior (n) if CABA."""
        pred, _ = self.predict(g, points)
        r = (pred - self.obs).reshape(-1)
        if not self.use_prior:
            return r
        f, _, _ = self._prior(self.unpack(g)[2], points)
        return np.concatenate([r, self.prior_weight * f])

    def cost(self, g, points) -> float:
        """Return half the sum of squared residuals (:meth:`residuals`), compiled."""
        from retinalib.curvature.affine import _kernels

        cameras, k, q = self._kernel_args(g)
        return float(_kernels.cost(cameras, k, q, np.ascontiguousarray(points, dtype=float), self.obs, self._center,
                                   self.frame.scale_px, self.model is not None, self.origin, self.prior_weight,
                                   self.use_prior))

    def retract(self, g, dg):
        """Return the parameters after the step ``dg`` (all of them are additive here)."""
        return g + dg

    def reprojection_rms_px(self, g, points) -> float:
        pred, _ = self.predict(g, points)
        return float(np.sqrt(np.mean(np.sum((pred - self.obs) ** 2, axis=-1))))

    # ------------------------------------------------------------ normal equations
    def _kernel_args(self, g):
        """Return the arguments the compiled kernels (:mod:`retinalib.curvature.affine._kernels`) share."""
        cameras, k, q = self.unpack(g)
        return (np.ascontiguousarray(cameras), k, np.zeros(N_QUADRIC) if q is None else np.ascontiguousarray(q))

    def normal_equations(self, g, points):
        """Return the :class:`NormalEquations` (U, gc, the coupling W in factored form, the point blocks V, gp).

        Uses the structure of the camera Jacobian instead of forming it: for one observation
        ``J_cam = [J_d[:, 0] (x) [X, 1], J_d[:, 1] (x) [X, 1]]`` and ``J_point = J_d A`` with
        ``J_d`` the 2 x 2 distortion Jacobian (identity without distortion), so every block of
        ``J^T J`` is a weighted sum of outer products of ``[X, 1]`` with ``M = J_d^T J_d``
        (compiled: :func:`retinalib.curvature.affine._kernels.normal_equations`).
        Equal to ``J^T J`` and ``J^T r`` of the dense Jacobian that ``tests/test_bundle.py`` writes out in numpy.
        """
        from retinalib.curvature.affine import _kernels

        cameras, k, q = self._kernel_args(g)
        points = np.ascontiguousarray(points, dtype=float)
        u, gc, gv, rk, jq, jx, vblk, gp = _kernels.normal_equations(
            cameras, k, self._k_index, q, points, self.obs, self._center, self.frame.scale_px, self.model is not None,
            self.origin, self.prior_weight, self.use_prior)
        xh = np.concatenate([points, np.ones((self.n_points, 1))], axis=1)  # (n, 4)
        return NormalEquations(u, gc, Coupling(xh, gv, rk, jq, jx, self.use_prior), vblk, gp)

    def geodesic_gradient(self, g, points, dg, dpoints):
        """Return J^T r'' (global part, point part (n, 3)) for the step (``dg``, ``dpoints``): what the geodesic
        acceleration of :func:`levenberg_marquardt` solves for (compiled:
        :func:`retinalib.curvature.affine._kernels.geodesic_gradient`, finite step ``lm.GEODESIC_H``)."""
        from retinalib.curvature.affine import _kernels

        cameras, k, q = self._kernel_args(g)
        d_cams, _, d_q = self._kernel_args(dg)
        nc = N_CAMERA * self.n_views
        return _kernels.geodesic_gradient(
            cameras, k, self._k_index, q, np.ascontiguousarray(points, dtype=float), self.obs, self._center,
            self.frame.scale_px, self.model is not None, self.origin, self.prior_weight, self.use_prior, d_cams,
            np.ascontiguousarray(dg[nc:nc + self.n_k]), d_q, np.ascontiguousarray(dpoints, dtype=float),
            lm.GEODESIC_H)


class Coupling:
    """The global-parameter x point blocks W_j (P x 3) of J^T J, kept in factored form.

    Camera rows: ``W_j[(i, s, c), :] = [X_j, 1]_c * G_ij[s, :]`` with ``G_ij = J_d^T J_d A_i``
    (``gv`` stacks G_ij over (i, s)); distortion rows ``rk`` (n, |k|, 3); the prior's rows
    are the rank-one ``jq_j jx_j^T`` (9 x 3). Never forming W saves memory and lets the
    Schur complement use GEMMs of size O(n v^2) instead of O(n P^2).
    """

    def __init__(self, xh, gv, rk, jq, jx, use_prior: bool):
        self.xh, self.gv, self.rk, self.jq, self.jx, self.use_prior = xh, gv, rk, jq, jx, use_prior

    def dense(self) -> np.ndarray:
        """Return W as (n, P, 3); for tests."""
        n, two_v, _ = self.gv.shape
        cam = self.xh[:, None, :, None] * self.gv[:, :, None, :]  # (n, 2v, 4, 3)
        parts = [cam.reshape(n, two_v * 4, 3), self.rk]
        if self.use_prior:
            parts.append(self.jq[:, :, None] * self.jx[:, None, :])
        return np.concatenate(parts, axis=1)

    def schur(self, v_inv, gp):
        """Return sum_j W_j V_j^-1 W_j^T (P x P) and sum_j W_j V_j^-1 gp_j (P), compiled
        (:func:`retinalib.curvature.affine._kernels.schur`)."""
        from retinalib.curvature.affine import _kernels

        return _kernels.schur(self.xh, self.gv, self.rk, self.jq, self.jx, np.ascontiguousarray(v_inv),
                              np.ascontiguousarray(gp), self.use_prior)

    def times_transpose(self, y) -> np.ndarray:
        """Return sum_j W_j y_j (P) for point vectors ``y`` (n, 3): the transpose of :meth:`times`."""
        from retinalib.curvature.affine import _kernels

        return _kernels.times_transpose(self.xh, self.gv, self.rk, self.jq, self.jx,
                                        np.ascontiguousarray(y, dtype=float), self.use_prior)

    def times(self, dg) -> np.ndarray:
        """Return W_j^T dg for every point, (n, 3)."""
        from retinalib.curvature.affine import _kernels

        return _kernels.times(self.xh, self.gv, self.rk, self.jq, self.jx, np.ascontiguousarray(dg, dtype=float),
                              self.use_prior)


class NormalEquations:
    """``J^T J`` and ``J^T r`` split into global (U, gc), coupling (W) and point (V, gp) parts."""

    def __init__(self, u, gc, coupling: Coupling, vblk, gp):
        self.u, self.gc, self.coupling, self.vblk, self.gp = u, gc, coupling, vblk, gp
        self.damp_u, self.damp_v = lm.damping_scales(u, np.ascontiguousarray(vblk))  # Marquardt's


def _solve_step(problem: BundleProblem, ne: NormalEquations, lam: float):
    """Return the damped Gauss-Newton step (dg, dpoints, predicted decrease, the damped system) by the Schur
    complement; the system solves other right-hand sides (:func:`_solve_damped`)."""
    system = _damped_system(problem, ne, lam)
    dg, dpts = _solve_damped(problem, ne, system, ne.gc, ne.gp, system[3])
    # decrease of the Gauss-Newton model: -(g.d) - 1/2 d^T J^T J d = 1/2 (-(g.d) + lam d^T D d)
    grad_dot = ne.gc @ dg + np.sum(ne.gp * dpts)
    damp = lam * (ne.damp_u @ (dg * dg) + np.sum(ne.damp_v * dpts * dpts))
    return dg, dpts, 0.5 * (-grad_dot + damp), system


def _damped_system(problem: BundleProblem, ne: NormalEquations, lam: float):
    """Return (V^-1, the reduced camera system on the free parameters, Jacobi-scaled, its scale, and
    sum_j W_j V_j^-1 gp_j of the normal equations' gradient) at damping ``lam``."""
    free = problem.free_index
    v_inv = lm.damped_point_inverses(ne.vblk, ne.damp_v, lam)
    reduced, coupled = ne.coupling.schur(v_inv, ne.gp)
    s = ne.u + lam * np.diag(ne.damp_u) - reduced
    sf = s[np.ix_(free, free)]
    # Jacobi scaling: parameters differ by orders of magnitude (pixels, unit-free A, 1/R^2 in Q).
    scale = 1.0 / np.sqrt(np.maximum(np.diag(sf), 1e-300))
    return v_inv, sf * scale[:, None] * scale[None, :], scale, coupled


def _solve_damped(problem: BundleProblem, ne: NormalEquations, system, gc, gp, coupled=None):
    """Return (dg, dpoints) = -(J^T J + lam D)^-1 (gc, gp) with the damped ``system`` of :func:`_damped_system`;
    ``coupled`` is sum_j W_j V_j^-1 gp_j when known (the Schur complement computes it for the gradient)."""
    from retinalib.curvature.affine import _kernels

    v_inv, sf_scaled, scale, _ = system
    free = problem.free_index
    if coupled is None:
        coupled = ne.coupling.times_transpose(_kernels.point_blocks_times(v_inv, gp))
    rhs = -gc + coupled
    dg = np.zeros(problem.n_global)
    try:  # LU on the small (< 200) reduced system; numpy's has the least call overhead
        dg[free] = scale * np.linalg.solve(sf_scaled, scale * rhs[free])
    except np.linalg.LinAlgError:
        dg[free] = scale * np.linalg.lstsq(sf_scaled, scale * rhs[free], rcond=None)[0]
    return dg, -_kernels.point_blocks_times(v_inv, gp + ne.coupling.times(dg))


@dataclass
class SolverResult:
    """Outcome of :func:`levenberg_marquardt`: final global parameters and points, and how it got there."""

    g: np.ndarray
    points: np.ndarray
    cost_history: list[float]
    iterations: int
    converged: bool
    status: str
    runtime_s: float
    normal_equations: object = None  # at the solution, undamped: for covariances


@lm.one_blas_thread()
def levenberg_marquardt(problem, g0, points, max_iterations: int = 100, ftol: float = 1e-5, xtol: float = 1e-10,
                        keep_normal_equations: bool = False, accelerate: bool | None = None) -> SolverResult:
    """Minimise ``problem.cost`` by Levenberg-Marquardt with the Schur complement on the points.

    ``problem`` provides ``cost(g, points)``, ``normal_equations(g, points)`` (whose coupling
    has ``times``, ``times_transpose`` and ``schur``), ``free_index``, ``n_global`` and ``retract(g, dg)`` (the update,
    additive except for rotations). Stops when the relative cost decrease of an accepted step
    is below ``ftol`` and the Gauss-Newton model predicts no more than that to come
    (:func:`~retinalib.curvature.levenberg_marquardt.certified_stop`), the step is below ``xtol``
    relative to the parameters, or after ``max_iterations``. ``ftol = 1e-5`` because on
    perspective data CABA's Gauss-Newton steps converge only linearly along the poorly
    determined ellipsoid (measured: ~4 % less cost per step, i.e. the remaining decrease is
    ~2e-4 of the cost); exact data converge quadratically.

    With ``accelerate`` (the default where the problem has ``geodesic_gradient``: :class:`BundleProblem`,
    whose parameters are all additive) each trial step ``v`` gets the geodesic acceleration of Transtrum and
    Sethna (2012): ``a = -(J^T J + lam D)^-1 J^T r''`` with ``r''`` the residuals' second derivative along
    ``v``, solved with the same damped system, and the step tried is ``v + a / 2`` when
    :func:`~retinalib.curvature.levenberg_marquardt.geodesic_accepted` (else ``v``); after an accelerated
    step the damping may fall by up to :data:`~retinalib.curvature.levenberg_marquardt.ACCELERATED_DECREASE_FLOOR`.
    In the curved valley of CABA-LDU's relief the plain steps creep along the valley's floor (#28): on the
    24 scenes of ``benchmarks/caba_ldu_iterations.py`` the accelerated driver takes 0.54 of the iterations
    (median 32 against 77.5), no final cost is above the plain steps' by more than 1e-5 (relative), and 21
    runs converge instead of 16 (``reports/benchmarks/caba_ldu_iterations.json``). The compiled perspective
    driver (:meth:`retinalib.curvature.perspective.adjustment.PerspectiveProblem.solve`) takes the same
    acceleration along its rotations' retraction by default; the perspective problem has no
    ``geodesic_gradient`` for this driver, which runs it with the plain steps (the compiled driver's
    tested reference).
    """
    max_iterations = check.positive_int(max_iterations, "max_iterations")
    ftol = check.non_negative_float(ftol, "ftol")
    xtol = check.non_negative_float(xtol, "xtol")
    t0 = time.perf_counter()
    g = check.finite_array(g0, "g0", shape=(problem.n_global,)).copy()
    pts = check.finite_array(points, "points", shape=(None, 3)).copy()
    if hasattr(problem, "n_points") and len(pts) != problem.n_points:
        raise InputError(f"points: {len(pts)} points for {problem.n_points} observed ones")
    if accelerate is None:
        accelerate = hasattr(problem, "geodesic_gradient")
    elif accelerate and not hasattr(problem, "geodesic_gradient"):
        raise InputError(f"accelerate=True needs a problem with geodesic_gradient (a BundleProblem), got "
                         f"{type(problem).__name__}")
    cost = problem.cost(g, pts)
    history = [cost]
    lam, nu = lm.START_DAMPING, lm.START_GROWTH
    # the rules as Python (numba's .py_func; the function itself when numba's JIT is disabled)
    accepted, rejected, stop, certified, geodesic_ok = (getattr(f, "py_func", f) for f in (
        lm.accepted_damping, lm.rejected_damping, lm.stop_status, lm.certified_stop, lm.geodesic_accepted))
    status, it = lm.MAX_ITERATIONS, 0
    zero_cost = lm.ZERO_COST_PER_VALUE * problem.obs.size
    ne = None  # the normal equations at the current point, once computed
    for it in range(1, max_iterations + 1):
        if cost <= zero_cost:
            status, it = lm.AT_ZERO, it - 1
            break
        if ne is None:
            ne = problem.normal_equations(g, pts)
        saturated = False
        while not saturated:
            dg, dpts, predicted, system = _solve_step(problem, ne, lam)
            floor = lm.DECREASE_FLOOR
            if accelerate:
                a_g, a_pts = _solve_damped(problem, ne, system, *problem.geodesic_gradient(g, pts, dg, dpts))
                if geodesic_ok(np.sqrt(a_g @ a_g + np.sum(a_pts * a_pts)), np.sqrt(dg @ dg + np.sum(dpts * dpts))):
                    dg, dpts = dg + 0.5 * a_g, dpts + 0.5 * a_pts  # else the plain step is tried
                    floor = lm.ACCELERATED_DECREASE_FLOOR
            g_new, pts_new = problem.retract(g, dg), pts + dpts
            new_cost = problem.cost(g_new, pts_new)
            if np.isfinite(new_cost) and new_cost < cost:
                # the gain is measured against v's predicted decrease (the model's for v + a / 2 would need J a)
                lam, nu = accepted(lam, cost - new_cost, predicted, floor)
                break
            lam, nu, saturated = rejected(lam, nu)
        if saturated:
            status = lm.SATURATED
            break
        step = np.sqrt(dg @ dg + np.sum(dpts * dpts))
        size = np.sqrt(g @ g + np.sum(pts * pts))
        decrease = cost - new_cost
        g, pts, cost = g_new, pts_new, new_cost
        history.append(cost)
        status = stop(decrease, history[-2], step, size, ftol, xtol)
        ne = None
        if status == lm.BELOW_FTOL:  # a minimum, or a short step of a curved valley? (certified_stop)
            ne = problem.normal_equations(g, pts)
            if not certified(_solve_step(problem, ne, lm.CERTIFY_DAMPING)[2], cost, ftol):
                status = stop(np.inf, history[-2], step, size, ftol, xtol)  # the step test still applies
        if status != lm.GOING_ON:
            break
    if status == lm.GOING_ON:  # every iteration ran
        status = lm.MAX_ITERATIONS
    final_ne = (ne if ne is not None else problem.normal_equations(g, pts)) if keep_normal_equations else None
    return SolverResult(g, pts, history, it, status != lm.MAX_ITERATIONS, lm.STATUS[status],
                        time.perf_counter() - t0, final_ne)


def adjust(problem: BundleProblem, cameras, points, quadric: Quadric | None = None, k_free=None,
           max_iterations: int = 100, ftol: float = 1e-5, xtol: float = 1e-10) -> BundleResult:
    """Run ABA / CABA / CABA-LDU from the given start (see :func:`levenberg_marquardt`)."""
    cameras = check.finite_array(cameras, "cameras", shape=(problem.n_views, 2, 4))
    if problem.use_prior and not isinstance(quadric, Quadric):
        raise InputError(f"method {problem.method} needs a start quadric (a Quadric), got {type(quadric).__name__}")
    if problem.n_k:
        k_free = np.zeros(problem.n_k) if k_free is None else check.finite_array(k_free, "k_free", shape=(problem.n_k,))
    sol = levenberg_marquardt(problem, problem.pack(cameras, k_free, quadric), points, max_iterations, ftol, xtol)
    cams, k, _ = problem.unpack(sol.g)
    return BundleResult(
        method=problem.method, cameras=cams.copy(), points=sol.points, distortion_k=k, distortion_model=problem.model,
        quadric=problem.quadric(sol.g), cost_history=sol.cost_history, iterations=sol.iterations,
        converged=sol.converged, status=sol.status, reprojection_rms_px=problem.reprojection_rms_px(sol.g, sol.points),
        runtime_s=sol.runtime_s,
    )
