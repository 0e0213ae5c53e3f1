"""Calibrated perspective bundle adjustment: persp, persp-caba, persp-caba-ldu (beyond the paper).

The paper uses affine cameras; on ETDRS-like views their depth scale is barely
determined (notebook 02). Here each view is a calibrated pinhole camera (known focal
length and principal point), and the unknowns are, per view, a rotation (rotation vector,
updated multiplicatively) and a projection centre (mm), per point ``X_j`` (mm), and for
the ``-ldu`` method the distortion coefficients of one model of table I, on coordinates
normalised by the focal length (the same frame as the synthetic scenes and OpenCV).

Prior: a **sphere in Euclidean space**, ``sqrt(rho) * (f / Z0) * (|X_j - c| - R)``, with the
centre ``c`` and radius ``R`` estimated with everything else. A perspective reconstruction
is metric up to a similarity, so the retina is a sphere (to first order) in this frame;
the affine method needs a general ellipsoid because an affine frame distorts the sphere,
but here the ellipsoid's five extra degrees of freedom would absorb exactly the depth-scale
error that the prior should correct. ``f / Z0`` (focal length over the mean depth) turns
millimetres into pixels, so ``rho = 1`` weighs a prior residual like one pixel.

Gauge (7 dof of a similarity): the pose of the reference pair's first view is held, and the
largest coordinate of the second view's centre (the reference baseline sets the scale).

Start: from the data alone (:mod:`retinalib.curvature.perspective.initialization`); the prior's weight f / Z0
uses one mean depth for every start of a reconstruction, so their costs are comparable.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from retinalib.curvature.affine.bundle import NormalEquations
from retinalib.curvature import levenberg_marquardt as lm
from retinalib.curvature.methods import PERSPECTIVE_METHODS, parse_method
from retinalib.curvature.perspective import _kernels as kernels
from retinalib.errors import InputError
from retinalib.geometry.distortion import DistortionFrame, distort_normalised, kc_from_opencv, model_indices
from retinalib.geometry.rotation import rotation_matrices, rotation_vectors
from retinalib.validation import read_text_input

#: A lens (calibrated or estimated) may move an observation by at most this fraction of its distance
#: from the principal point (fundus-camera lenses: a few per cent, 10 % at the corners at most).
MAX_LENS_DISTORTION = 0.3
N_POSE = 6
N_SPHERE = 4


#: A principal point farther than this fraction of a side from the image centre belongs to another image
#: (a crop or another size): fundus and machine-vision lenses sit within a few per cent of the centre.
MAX_PRINCIPAL_OFFSET = 0.25


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics: focal length and principal point in pixels, for images of ``image_size``."""

    focal_px: float
    principal_px: tuple[float, float]
    image_size: tuple[int, int]
    #: OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]) measured by calibration, if any
    dist_coeffs: tuple[float, ...] | None = None
    #: the calibration's own camera matrix (fx, fy may differ by up to 1 %), used to undistort
    camera_matrix: tuple[tuple[float, ...], ...] | None = None
    #: where the calibration came from (named in errors)
    source: str = "calibration"

    def __post_init__(self):
        w, h = self.image_size
        if not (np.isfinite(self.focal_px) and self.focal_px > 0):
            raise InputError(f"calibration: focal length must be a positive number, got {self.focal_px}")
        if not 0.05 * max(w, h) <= self.focal_px <= 50.0 * max(w, h):
            raise InputError(f"focal length {self.focal_px:g} px is not plausible for a {w} x {h} image "
                             f"(expected {0.05 * max(w, h):g} to {50.0 * max(w, h):g} px, a field of view "
                             "between about 1 and 170 degrees)")
        cx, cy = self.principal_px
        if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
            raise InputError(f"calibration: principal point ({cx}, {cy}) lies outside the {w} x {h} image")
        if abs(cx - (w - 1) / 2.0) > MAX_PRINCIPAL_OFFSET * w or abs(cy - (h - 1) / 2.0) > MAX_PRINCIPAL_OFFSET * h:
            raise InputError(f"calibration: principal point ({cx:g}, {cy:g}) is far from the centre of the {w} x {h} "
                             f"image (more than {100 * MAX_PRINCIPAL_OFFSET:g} % of a side): a calibration of another "
                             "image size or crop?")
        if self.dist_coeffs is not None:
            k = np.asarray(self.dist_coeffs, float)
            if k.ndim != 1 or k.size not in (4, 5, 8) or not np.isfinite(k).all():
                raise InputError(f"calibration: dist_coeffs must be 4, 5 or 8 finite numbers (OpenCV's k1, k2, p1, "
                                 f"p2[, k3[, k4, k5, k6]]), got {self.dist_coeffs}")
            object.__setattr__(self, "dist_coeffs", tuple(float(v) for v in k))

    @property
    def has_distortion(self) -> bool:
        return self.dist_coeffs is not None and any(v != 0.0 for v in self.dist_coeffs)

    @property
    def distortion_kc(self) -> np.ndarray:
        """Return the calibration's distortion as the project's kc1..kc5 (radial k1, k2, k3; tangential p1, p2).

        OpenCV orders its coefficients k1, k2, p1, p2, k3 and normalises by the focal length,
        as :mod:`retinalib.geometry.distortion` does, so the mapping is a reordering (exact for
        square pixels; the rational terms k4..k6, if any, have no kc counterpart).

        >>> Intrinsics(1000.0, (499.5, 499.5), (1000, 1000), (0.1, -0.2, 0.01, 0.02, 0.3)).distortion_kc.tolist()
        [0.1, -0.2, 0.3, 0.01, 0.02]
        """
        return kc_from_opencv(() if self.dist_coeffs is None else self.dist_coeffs)

    def undistort_pixels(self, observations_px: np.ndarray) -> np.ndarray:
        """Return observations (..., 2) with the calibrated distortion removed, on this square-pixel camera.

        Uses OpenCV's own model and iterative inversion (``undistortPointsIter``, to 1e-12)
        with the calibration's camera matrix, then re-projects with ``focal_px`` and
        ``principal_px``; NaN (missing) entries stay NaN.
        """
        import cv2

        obs = np.asarray(observations_px, float)
        if not self.has_distortion:
            return obs.copy()
        k_cam = np.asarray(self.camera_matrix if self.camera_matrix is not None else self._matrix(), float)
        flat = obs.reshape(-1, 2)
        ok = np.isfinite(flat).all(axis=1)
        out = np.full_like(flat, np.nan)
        if ok.any():
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 500, 1e-15)
            dist = np.asarray(self.dist_coeffs, float)
            src = np.ascontiguousarray(flat[ok]).reshape(-1, 1, 2)
            ideal = cv2.undistortPoints(src, k_cam, dist, None, None, None, criteria).reshape(-1, 2)
            # check the inversion: distort again with OpenCV's forward model
            rays = np.concatenate([ideal, np.ones((len(ideal), 1))], axis=1)
            back, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k_cam, dist)
            worst = float(np.max(np.linalg.norm(back.reshape(-1, 2) - flat[ok], axis=1)))
            if not np.isfinite(worst) or worst > 1e-3:
                raise InputError(f"{self.source}: the calibration's distortion cannot be inverted to 1e-3 px at "
                                 f"every observation (worst {worst:.3g} px): coefficients too strong for these "
                                 "image positions")
            undistorted = ideal * self.focal_px + np.asarray(self.principal_px)
            radius = np.linalg.norm(flat[ok] - np.asarray(self.principal_px), axis=1)
            moved = np.linalg.norm(undistorted - flat[ok], axis=1)
            far = radius > 0.1 * max(self.image_size)
            if far.any() and np.max(moved[far] / radius[far]) > MAX_LENS_DISTORTION:
                raise InputError(f"{self.source}: the calibration's distortion moves observations by up to "
                                 f"{100 * np.max(moved[far] / radius[far]):.0f} % of their distance from the "
                                 f"principal point (more than {100 * MAX_LENS_DISTORTION:.0f} %): not a "
                                 "plausible fundus-camera lens; check dist_coeffs")
            out[ok] = undistorted
        return out.reshape(obs.shape)

    def _matrix(self) -> np.ndarray:
        (cx, cy), f = self.principal_px, self.focal_px
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    @property
    def frame(self) -> DistortionFrame:
        return DistortionFrame(tuple(float(v) for v in self.principal_px), float(self.focal_px))

    @classmethod
    def centred(cls, focal_px: float, image_size) -> "Intrinsics":
        """Return intrinsics with the principal point at the image centre."""
        w, h = image_size
        return cls(float(focal_px), ((w - 1) / 2.0, (h - 1) / 2.0), (int(w), int(h)))

    @classmethod
    def from_json(cls, path: str | os.PathLike, image_size=None) -> "Intrinsics":
        """Read a calibration JSON: ``camera_matrix`` (3 x 3, OpenCV) or ``focal_px`` + ``principal_px``.

        The file's ``image_size`` must match ``image_size`` when both are given; non-square
        pixels (fx and fy differing by more than 1 %) are refused.
        """
        path = Path(path)
        text = read_text_input(path, "calibration JSON", max_bytes=16 << 20)
        try:
            data = json.loads(text)
        except (ValueError, RecursionError) as exc:
            raise InputError(f"{path}: cannot read calibration JSON ({exc})") from None
        if not isinstance(data, dict):
            raise InputError(f"{path}: calibration JSON must be an object with 'camera_matrix' or 'focal_px'")
        k = None
        try:
            if "camera_matrix" in data:
                k = np.asarray(data["camera_matrix"], float)
                if k.shape != (3, 3) or not np.isfinite(k).all():
                    raise InputError(f"{path}: camera_matrix must be 3 x 3 finite numbers, got {data['camera_matrix']}")
                if not (np.allclose(k[2], [0.0, 0.0, 1.0]) and k[1, 0] == 0.0 and abs(k[0, 1]) <= 1e-3 * abs(k[0, 0])):
                    raise InputError(f"{path}: camera_matrix must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), "
                                     f"got {k.tolist()}")
                fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
            else:
                fx = fy = float(data["focal_px"])
                cx, cy = (float(v) for v in data["principal_px"])
            size = data.get("image_size", image_size)
            size = () if size is None else tuple(size)
            if any(isinstance(v, bool) or not float(v).is_integer() or v <= 0 for v in size):
                raise InputError(f"{path}: image_size must be two positive integers, got {list(size)}")
            size = tuple(int(v) for v in size)
            dist = data.get("dist_coeffs")
            if dist is not None:
                dist = tuple(float(v) for v in np.asarray(dist, float).ravel())
        except InputError:
            raise
        except (KeyError, TypeError, ValueError, RecursionError) as exc:
            raise InputError(f"{path}: calibration needs 'camera_matrix' or 'focal_px' and 'principal_px' "
                             f"({exc.__class__.__name__}: {exc})") from None
        if len(size) != 2:
            raise InputError(f"{path}: image size unknown (no 'image_size' in the file and none given)")
        if image_size is not None and tuple(image_size) != size:
            raise InputError(f"{path}: calibration is for {size[0]} x {size[1]} images, "
                             f"the correspondences for {image_size[0]} x {image_size[1]}")
        if not (fx > 0 and fy > 0) or abs(fx - fy) > 0.01 * max(fx, fy):
            raise InputError(f"{path}: focal lengths fx = {fx}, fy = {fy}: need positive, square pixels "
                             "(within 1 %)")
        try:
            return cls(0.5 * (fx + fy), (cx, cy), size, dist,
                       None if k is None else tuple(tuple(float(v) for v in row) for row in k), str(path))
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None


class DenseCoupling:
    """Global x point blocks W_j (n, P, 3) stored densely (the sphere prior's rank-one rows included)."""

    def __init__(self, w):
        self.w = np.ascontiguousarray(w)

    def dense(self) -> np.ndarray:
        return self.w

    def times(self, dg) -> np.ndarray:
        """Return W_j^T dg for every point, (n, 3)."""
        return np.tensordot(self.w, dg, axes=([1], [0]))

    def schur(self, v_inv, gp):
        """Return sum_j W_j V_j^-1 W_j^T and sum_j W_j V_j^-1 gp_j (the compiled kernel)."""
        return kernels.schur(self.w, v_inv, np.ascontiguousarray(gp))


class PerspectiveProblem:
    """Residuals and analytic normal equations of calibrated perspective bundle adjustment."""

    def __init__(self, observations_px, intrinsics: Intrinsics, method: str = "persp", distortion_model=None,
                 rho: float = 1.0, depth: float = 17.0, gauge: tuple[int, int, int] = (0, 1, 0)):
        spec = parse_method(method, PERSPECTIVE_METHODS)
        if not 0 <= rho <= 1e6:  # also refuses NaN
            raise InputError(f"rho must be a number between 0 and 1e6 (1 weighs a prior residual like one pixel), "
                             f"got {rho}")
        obs = np.asarray(observations_px, float)
        self.visible = np.isfinite(obs).all(axis=2)  # (v, n): missing observations are NaN
        self.obs = np.where(self.visible[..., None], obs, 0.0)
        self.n_observations = int(self.visible.sum())
        self.n_views, self.n_points = self.obs.shape[:2]
        self.intrinsics = intrinsics
        self.frame = intrinsics.frame
        self.method = spec.name
        self.model = (distortion_model or 2) if spec.distortion else None
        self.k_index = list(model_indices(self.model)) if self.model else []
        self.n_k = len(self.k_index)
        self.use_prior = spec.prior
        self.prior_weight = np.sqrt(rho) * intrinsics.focal_px / depth
        self.n_global = N_POSE * self.n_views + self.n_k + (N_SPHERE if self.use_prior else 0)
        fixed_view, scale_view, scale_axis = gauge
        free = np.ones(self.n_global, bool)
        free[N_POSE * fixed_view:N_POSE * (fixed_view + 1)] = False  # the reference view's pose
        free[N_POSE * scale_view + 3 + scale_axis] = False  # one coordinate of another centre (scale)
        self.gauge = (int(fixed_view), int(scale_view), int(scale_axis))
        self.free = free
        self.free_index = np.flatnonzero(free)

    # ------------------------------------------------------------ packing
    def pack(self, rotations, centers_mm, k_free=None, sphere=None) -> np.ndarray:
        rv = rotation_vectors(rotations)
        parts = [np.concatenate([rv, np.asarray(centers_mm, float)], axis=1).reshape(-1)]
        parts.append(np.zeros(self.n_k) if k_free is None else np.asarray(k_free, float))
        if self.use_prior:
            parts.append(np.asarray(sphere, float))
        return np.concatenate(parts)

    def unpack(self, g):
        nc = N_POSE * self.n_views
        poses = g[:nc].reshape(self.n_views, N_POSE)
        rotations = rotation_matrices(poses[:, :3])
        k = np.zeros(5)
        k[self.k_index] = g[nc:nc + self.n_k]
        sphere = g[nc + self.n_k:] if self.use_prior else None
        return rotations, poses[:, 3:], k, sphere

    def retract(self, g, dg):
        """Return the parameters after ``dg``: rotations R <- exp(d omega) R, everything else additive."""
        out = g + dg
        nc = N_POSE * self.n_views
        rv = g[:nc].reshape(self.n_views, N_POSE)[:, :3]
        drv = dg[:nc].reshape(self.n_views, N_POSE)[:, :3]
        new = rotation_vectors(np.matmul(rotation_matrices(drv), rotation_matrices(rv)))
        out[:nc].reshape(self.n_views, N_POSE)[:, :3] = new
        return out

    # ------------------------------------------------------------ residuals
    def _camera_points(self, g, points):
        rotations, centers, k, sphere = self.unpack(g)
        pc = np.matmul(points[None] - centers[:, None], rotations.transpose(0, 2, 1))  # (v, n, 3)
        return rotations, pc, k, sphere

    def predict(self, g, points):
        _, pc, k, _ = self._camera_points(g, points)
        uv = pc[..., :2] / pc[..., 2:3]
        return self.frame.to_pixels(distort_normalised(uv, k)), uv

    def residuals(self, g, points) -> np.ndarray:
        pred, _ = self.predict(g, points)
        r = (pred - self.obs)[self.visible].reshape(-1)
        if not self.use_prior:
            return r
        sphere = self.unpack(g)[3]
        d = np.linalg.norm(points - sphere[:3], axis=1)
        return np.concatenate([r, self.prior_weight * (d - sphere[3])])

    def cost(self, g, points) -> float:
        rotations, centers, k, sphere = self.unpack(g)
        cx, cy = self.frame.center_px
        return float(kernels.residual_sum(rotations, centers, np.ascontiguousarray(points, float), k, self.obs,
                                          self.visible, self.frame.scale_px, cx, cy,
                                          np.zeros(4) if sphere is None else np.asarray(sphere, float),
                                          self.prior_weight, self.use_prior))

    def reprojection_rms_px(self, g, points) -> float:
        """Return the RMS over observations of the reprojection error (pixels, x and y together)."""
        pred, _ = self.predict(g, points)
        return float(np.sqrt(np.mean(np.sum((pred - self.obs) ** 2, axis=-1)[self.visible])))

    @lm.one_blas_thread()
    def solve(self, g0, points, max_iterations: int = 200, ftol: float = 1e-5, xtol: float = 1e-10,
              keep_normal_equations: bool = False, accelerate: bool = True):
        """Minimise the cost from ``g0``, ``points`` by the compiled Levenberg-Marquardt loop.

        The same algorithm, damping and stopping rules as
        :func:`retinalib.curvature.affine.bundle.levenberg_marquardt`, without Python in the loop; with
        ``accelerate=False`` (the plain steps) it is tested to give the Python driver's solution. With
        ``accelerate`` (the default) each step has the affine driver's geodesic acceleration, r'' taken
        along the rotations' retraction (:func:`retinalib.curvature.perspective._kernels.geodesic_gradient`).
        The plain steps creep along the curved valleys of eyes seen through their optics and stop by ftol
        (a relative decrease below 1e-5 per step) short of the minimum: on a 27 mm eye traced at 50 degrees
        as in notebook 08 (seed 13, not one of its table's) the fits of the automatic model choice stopped
        0.04-0.9 in cost above it (#28: the same fits run to ftol 1e-10 reach the minima the accelerated ones
        reach, in 88-107 iterations instead of 21-29).
        Returns a :class:`~retinalib.curvature.affine.bundle.SolverResult`.
        """
        import time

        from retinalib.curvature.affine.bundle import SolverResult

        t0 = time.perf_counter()
        cx, cy = self.frame.center_px
        g, pts, history, _, iterations, status = kernels.levenberg_marquardt(
            np.asarray(g0, float).copy(), np.ascontiguousarray(points, float), np.asarray(self.k_index, np.int64),
            self.obs, self.visible, self.frame.scale_px, cx, cy, self.prior_weight, self.use_prior, self.free,
            int(max_iterations), float(ftol), float(xtol), bool(accelerate))
        ne = self.normal_equations(g, pts) if keep_normal_equations else None
        return SolverResult(g, pts, history.tolist(), int(iterations), status != lm.MAX_ITERATIONS, lm.STATUS[status],
                            time.perf_counter() - t0, ne)

    def normal_equations(self, g, points) -> NormalEquations:
        """Return J^T J and J^T r split for the Schur complement (compiled; equal to the reference, tested)."""
        rotations, centers, k, sphere = self.unpack(g)
        cx, cy = self.frame.center_px
        u, gc, w, vblk, gp = kernels.normal_equations(
            rotations, centers, np.ascontiguousarray(points, float), k, np.asarray(self.k_index, np.int64), self.obs,
            self.visible, self.frame.scale_px, cx, cy, np.zeros(4) if sphere is None else np.asarray(sphere, float),
            self.prior_weight, self.use_prior)
        return NormalEquations(u, gc, DenseCoupling(w), vblk, gp)


@dataclass
class PerspectiveResult:
    """Outcome of one perspective bundle adjustment."""

    method: str
    rotations: np.ndarray
    centers_mm: np.ndarray
    points: np.ndarray
    distortion_k: np.ndarray
    distortion_model: int | None
    sphere: np.ndarray | None  # (cx, cy, cz, R) of the prior, None for persp
    cost_history: list
    iterations: int
    converged: bool
    status: str
    reprojection_rms_px: float
    runtime_s: float
    residual_sigma_px: float
    problem: PerspectiveProblem
    normal_equations: NormalEquations

    def _inverses(self):
        """Return (V^-1 per point, S^-1 with the gauge removed), computed once per result."""
        cached = getattr(self, "_inverse_cache", None)
        if cached is None:
            ne, prob = self.normal_equations, self.problem
            # a point its rays do not fix (behind a camera, at infinity) has a singular block: its
            # own covariance is unbounded (see :meth:`covariance`), the rest is taken without it
            self.undetermined = np.linalg.matrix_rank(ne.vblk) < 3
            v_inv = np.linalg.pinv(ne.vblk) if self.undetermined.any() else np.linalg.inv(ne.vblk)
            reduced, _ = ne.coupling.schur(v_inv, ne.gp)
            free = prob.free_index
            s_inv = np.zeros((prob.n_global, prob.n_global))
            s_inv[np.ix_(free, free)] = np.linalg.pinv((ne.u - reduced)[np.ix_(free, free)], rcond=1e-14)
            cached = self._inverse_cache = (v_inv, s_inv)
        return cached

    def predicted_px(self) -> np.ndarray:
        """The observations (v, n, 2) the solution predicts, through its lens, in the problem's pixels."""
        prob = self.problem
        g = prob.pack(self.rotations, self.centers_mm, self.distortion_k[prob.k_index], self.sphere)
        return prob.predict(g, self.points)[0]

    def global_covariance(self) -> np.ndarray:
        """Return the covariance of the global parameters (poses, distortion, sphere), zero on the gauge.

        ``sigma^2 S^-1`` with S the undamped Schur complement of the points; see :meth:`covariance`.
        """
        return self.residual_sigma_px ** 2 * self._inverses()[1]

    def variance_of_point_function(self, gradient) -> float:
        """Return the variance of a scalar function of the points from its gradient (n, 3) wrt every point.

        ``g^T Cov(X) g`` without forming Cov(X) (see :meth:`covariance`):
        ``sum_a g_a^T V_a^-1 g_a + h^T S^-1 h``, ``h = sum_a W_a V_a^-1 g_a``; the gauge's directions are
        zero in S^-1, so the function should not change with the gauge (a shape, not a position). Infinite
        when a point the function depends on is not fixed by its rays.
        """
        grad = np.asarray(gradient, float)
        if grad.shape != self.points.shape:
            raise InputError(f"gradient: expected shape {self.points.shape} (one 3-vector per point), got {grad.shape}")
        v_inv, s_inv = self._inverses()
        if np.any(self.undetermined & (np.abs(grad).sum(axis=1) > 0)):
            return float("inf")
        own = np.einsum("ni,nij,nj->", grad, v_inv, grad)
        h = np.einsum("npi,nij,nj->p", self.normal_equations.coupling.dense(), v_inv, grad)
        return float(self.residual_sigma_px ** 2 * (own + h @ s_inv @ h))

    def covariance(self, point_indices) -> np.ndarray:
        """Return the joint covariance of the given points (3 each) and the sphere (c, R) at the solution.

        From the undamped Gauss-Newton matrix with the gauge removed, scaled by the residual
        variance: Cov(g) = S^-1 (S the Schur complement), Cov(X_a, g) = -V_a^-1 W_a^T S^-1,
        Cov(X_a, X_b) = delta_ab V_a^-1 + V_a^-1 W_a^T S^-1 W_b V_b^-1. A point the data do not
        fix (a singular block) has infinite variance.
        """
        ne, prob = self.normal_equations, self.problem
        v_inv, s_inv = self._inverses()
        if any(self.undetermined[a] for a in point_indices):
            m = 3 * len(list(point_indices)) + (N_SPHERE if prob.use_prior else 0)
            return np.full((m, m), np.inf)
        w_all = ne.coupling.dense()
        idx = list(point_indices)
        blocks = [v_inv[a] @ w_all[a].T for a in idx]  # V_a^-1 W_a^T, (3, P)
        m = 3 * len(idx) + (N_SPHERE if prob.use_prior else 0)
        cov = np.zeros((m, m))
        for p_, a in enumerate(idx):
            for q_, b in enumerate(idx):
                c = blocks[p_] @ s_inv @ blocks[q_].T
                if a == b:
                    c = c + v_inv[a]
                cov[3 * p_:3 * p_ + 3, 3 * q_:3 * q_ + 3] = c
        if prob.use_prior:
            ss = slice(prob.n_global - N_SPHERE, prob.n_global)
            base = 3 * len(idx)
            cov[base:, base:] = s_inv[ss, ss]
            for p_ in range(len(idx)):
                cx = -blocks[p_] @ s_inv[:, ss]
                cov[3 * p_:3 * p_ + 3, base:] = cx
                cov[base:, 3 * p_:3 * p_ + 3] = cx.T
        return self.residual_sigma_px ** 2 * cov


def _sphere_start(points) -> np.ndarray:
    """Return (cx, cy, cz, R) of the linear sphere fit (eq. 17-20) as the prior's start."""
    from retinalib.geometry.quadric import fit_sphere_reference

    fit = fit_sphere_reference(points, candidates=20)  # a start: a few reference points suffice
    return np.array([*fit.center, fit.radius])


def mean_depth(start, visible) -> float:
    """Return the mean depth of the observed points in their views (the prior's f / Z0 scale)."""
    pc = np.matmul(start.points[None] - start.centers[:, None], start.rotations.transpose(0, 2, 1))
    return float(np.mean(pc[..., 2][visible]))


def prepare(observations_px, intrinsics: Intrinsics, start, method: str = "persp-caba-ldu",
            distortion_model: int | None = None, rho: float = 1.0, k_start=None, depth: float | None = None,
            sphere_start=None):
    """Return (problem, g0, points0): the adjustment problem of ``start`` (a :class:`StartGeometry`).

    The gauge holds the reference pair's first view and the largest coordinate of the
    second view's centre (so the reference baseline stays the unit of length). ``depth``
    sets the prior's weight f / Z0 (default: the start's mean depth); starts whose costs are
    compared must share it, or their objectives differ. The prior's sphere starts at
    ``sphere_start`` or the linear fit to the start's points.
    """
    a, b = start.reference_pair
    axis = int(np.argmax(np.abs(start.centers[b] - start.centers[a])))
    obs = np.asarray(observations_px, float)
    visible = np.isfinite(obs).all(axis=2)
    if depth is None:
        depth = mean_depth(start, visible)
    problem = PerspectiveProblem(obs, intrinsics, method, distortion_model, rho, depth=depth, gauge=(a, b, axis))
    sphere = None
    if problem.use_prior:
        sphere = _sphere_start(start.points) if sphere_start is None else np.asarray(sphere_start, float)
    k_free = None if k_start is None else np.asarray(k_start, float)[problem.k_index]
    return problem, problem.pack(start.rotations, start.centers, k_free, sphere), np.array(start.points, float)


def result_of(problem: PerspectiveProblem, sol) -> PerspectiveResult:
    """Return the :class:`PerspectiveResult` of a solver outcome (``sol.normal_equations`` must be kept)."""
    rot, cen, k, sph = problem.unpack(sol.g)
    dof = max(2 * problem.n_observations - len(problem.free_index) - 3 * problem.n_points, 1)
    pred, _ = problem.predict(sol.g, sol.points)
    sigma = float(np.sqrt(np.sum(((pred - problem.obs) ** 2)[problem.visible]) / dof))
    return PerspectiveResult(problem.method, rot, cen, sol.points, k, problem.model,
                             None if sph is None else sph.copy(), sol.cost_history, sol.iterations, sol.converged,
                             sol.status, problem.reprojection_rms_px(sol.g, sol.points), sol.runtime_s, sigma, problem,
                             sol.normal_equations)


def adjust_from(observations_px, intrinsics: Intrinsics, start, method: str = "persp-caba-ldu",
                distortion_model: int | None = None, rho: float = 1.0, max_iterations: int = 200,
                k_start=None, depth: float | None = None, sphere_start=None) -> PerspectiveResult:
    """Run calibrated perspective bundle adjustment from ``start`` (a :class:`StartGeometry`); see :func:`prepare`."""
    problem, g0, pts0 = prepare(observations_px, intrinsics, start, method, distortion_model, rho, k_start, depth,
                                sphere_start)
    return result_of(problem, problem.solve(g0, pts0, max_iterations, keep_normal_equations=True))


def _chord_gradient(xa, xb, radius):
    """Return theta = 2 arcsin(r / 2R) and its gradient wrt (X_a, X_b, R) for r = |X_a - X_b|."""
    diff = xa - xb
    r = float(np.linalg.norm(diff))
    s = np.clip(r / (2.0 * radius), 0.0, 1.0 - 1e-12)
    theta = 2.0 * np.arcsin(s)
    dtheta_dr = 1.0 / (radius * np.sqrt(1.0 - s * s))
    dr = diff / r
    grad = np.concatenate([dtheta_dr * dr, -dtheta_dr * dr, [-dtheta_dr * r / radius]])
    return theta, grad


def sphere_and_curvature(result: PerspectiveResult, horizontal_hint=None):
    """Return (centre, radius, curvature of eq. 23) of a solution: its own sphere for persp-caba(-ldu), one fitted to
    its points for plain persp; the horizontal direction is the first camera's x axis unless ``horizontal_hint``."""
    from retinalib.curvature.chords import curvature
    from retinalib.geometry.quadric import fit_sphere_reference

    hint = result.rotations[0][0] if horizontal_hint is None else horizontal_hint
    if result.sphere is None:
        fit = fit_sphere_reference(result.points)
        center, radius = fit.center, fit.radius
    else:
        center, radius = result.sphere[:3], float(result.sphere[3])
    return center, radius, curvature(result.points, center, radius, horizontal_hint=hint)


def curvature_with_uncertainty(result: PerspectiveResult, horizontal_hint=None) -> dict:
    """Return the curvature of eq. 23 with standard deviations propagated from the solution's covariance.

    For persp-caba(-ldu) the sphere is the bundle adjustment's own (c, R), whose covariance
    is known; for plain persp a sphere is fitted to the points and no uncertainty is given
    (it would need the full covariance of every point).
    """
    pts = result.points
    center, radius, curv = sphere_and_curvature(result, horizontal_hint)
    out = {"curvature": curv, "radius": radius, "center": center, "sigma_deg": None, "radius_sigma": None,
           "chords": {}}
    top, bottom, left, right = curv.extreme_indices
    a, b = curv.largest_indices
    out["chords"] = {"vertical": (top, bottom), "horizontal": (left, right), "largest_chord": (int(a), int(b))}
    if result.sphere is None:
        return out
    sigmas = {}
    for name, (i, j) in out["chords"].items():
        cov = result.covariance([i, j])
        theta, grad = _chord_gradient(pts[i], pts[j], radius)
        full = np.concatenate([grad[:6], np.zeros(3), grad[6:]])  # sphere block is (c, R)
        if not np.isfinite(cov).all():
            sigmas[name] = float("inf")
            continue
        sigmas[name] = float(np.degrees(np.sqrt(max(full @ cov @ full, 0.0))))
    out["sigma_deg"] = sigmas
    out["radius_sigma"] = float(np.sqrt(max(result.covariance([])[3, 3], 0.0)))
    return out
