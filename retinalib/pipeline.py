"""The curvature pipeline: correspondences -> affine SfM -> Euclidean upgrade -> sphere -> curvature."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from retinalib import __version__
from retinalib.errors import InputError, UpgradeError
from retinalib.sfm.bundle import BundleProblem, BundleResult, Quadric, adjust
from retinalib.sfm.distortion import DistortionFrame
from retinalib.sfm.factorization import factorize, validate_observations
from retinalib.sfm.upgrade import FLATNESS_LIMIT, UpgradeReport, euclidean_upgrade
from retinalib.surface.curvature import Curvature, curvature
from retinalib.surface.fit import SphereFit, fit_ellipsoid, fit_sphere_reference, surface_error

#: "none" is the factorization alone (the paper's no-BA baseline of fig. 7).
PIPELINE_METHODS = ("none", "aba", "caba", "caba-ldu")


@dataclass
class CurvatureResult:
    """Everything the pipeline computed; :meth:`as_dict` gives the ``result.json`` contract."""

    method: str
    distortion_model: int | None
    rho: float
    image_size: tuple[int, int]
    points: np.ndarray  # Euclidean reconstruction (n, 3), camera-0 frame, image-0 pixel units
    sphere: SphereFit
    curvature: Curvature
    surface_error: float
    upgrade: UpgradeReport
    bundle: BundleResult | None
    affine_points: np.ndarray
    affine_cameras: np.ndarray
    singular_values: np.ndarray
    runtime_s: float
    extra: dict = field(default_factory=dict)

    @property
    def distortion_k(self) -> np.ndarray:
        return np.zeros(5) if self.bundle is None else self.bundle.distortion_k

    def as_dict(self) -> dict:
        b = self.bundle
        sv = self.singular_values
        return {
            "retinalib_version": __version__,
            "method": self.method,
            "distortion_model": self.distortion_model,
            "rho": self.rho,
            "image_size": list(self.image_size),
            "n_views": int(self.affine_cameras.shape[0]),
            "n_points": int(len(self.points)),
            "radius": self.sphere.radius,
            "radius_units": "image-0 pixels (affine reconstructions have no absolute scale)",
            "center": self.sphere.center.tolist(),
            "curvature_deg": self.curvature.as_dict(),
            "surface_error": self.surface_error,
            "reprojection_rms_px": float("nan") if b is None else b.reprojection_rms_px,
            "distortion_k": self.distortion_k.tolist(),
            "converged": True if b is None else b.converged,
            "iterations": 0 if b is None else b.iterations,
            "status": "factorization only" if b is None else b.status,
            "cost_history": [] if b is None else b.cost_history,
            "runtime_s": self.runtime_s,
            "w_singular_value_ratio_4_to_3": float(sv[3] / sv[2]) if len(sv) > 3 else 0.0,
            "upgrade": self.upgrade.as_dict(),
            **self.extra,
        }


def initial_quadric(points) -> tuple[Quadric, float]:
    """Return the CABA start: the linear sphere fit as a quadric, and the prior's gradient scale g0."""
    sphere = fit_sphere_reference(points)
    q = Quadric.from_sphere(sphere.center, sphere.radius)
    y = points - q.origin
    g0 = float(np.median(np.linalg.norm(2.0 * (y @ q.a + q.b), axis=1)))
    return q, g0


def reconstruct_curvature(observations_px, image_size, method: str = "caba", distortion_model: int | None = None,
                          rho: float = 1.0, distortion_scale_px: float | None = None, sphere_weight: float = 0.0,
                          max_iterations: int = 100, strict: bool = True) -> CurvatureResult:
    """Run the full pipeline on observations (v, n, 2) of images of ``image_size`` = (W, H) pixels.

    Parameters
    ----------
    method
        ``none`` (factorization only), ``aba``, ``caba`` or ``caba-ldu``.
    distortion_model
        LDU model 1..5 of table I (CABA-LDU only), or ``"auto"``: the model with the lowest BIC
        of the reprojection residuals.
    rho
        Weight of the ellipsoid prior (eq. 12).
    distortion_scale_px
        Normalisation of the distortion model (default: focal length of a 30-degree field).
    sphere_weight
        Weight of the sphere constraint in the Euclidean upgrade (0: camera constraints only,
        the paper's eq. 16). Needs an ellipsoid: CABA's Q, or one fitted to the affine points.
    strict
        Raise :class:`~retinalib.errors.UpgradeError` on a collapsed (flat) upgrade.
    """
    t0 = time.perf_counter()
    if method not in PIPELINE_METHODS:
        raise InputError(f"method must be one of {', '.join(PIPELINE_METHODS)}, got {method!r}")
    if method == "caba-ldu" and distortion_model is None:
        distortion_model = 2
    if method != "caba-ldu":
        distortion_model = None
    obs = validate_observations(observations_px)
    if distortion_model == "auto":
        fits = {m: reconstruct_curvature(obs, image_size, method, m, rho, distortion_scale_px, sphere_weight,
                                         max_iterations, strict=False) for m in range(1, 6)}
        best, selection = _select_by_bic({m: f.bundle.reprojection_rms_px for m, f in fits.items()}, obs)
        result = fits[best]  # already fitted: only the strict check is left
        if strict and result.upgrade.flatness < FLATNESS_LIMIT:
            raise UpgradeError(f"Euclidean upgrade collapsed the depth axis for the BIC-selected LDU({best}) "
                               f"(flatness {result.upgrade.flatness:.2e} < {FLATNESS_LIMIT})")
        result.extra["model_selection"] = selection
        return result
    frame = DistortionFrame.for_image(tuple(image_size), distortion_scale_px)
    rec = factorize(obs)
    bundle = None
    cams, pts = rec.cameras, rec.points
    quadric_a = None
    if method != "none":
        q0, g0 = initial_quadric(pts)
        problem = BundleProblem(obs, frame, method, distortion_model, rho, quadric_origin=q0.origin, prior_scale=g0)
        bundle = adjust(problem, cams, pts, quadric=q0 if problem.use_prior else None, max_iterations=max_iterations)
        cams, pts = bundle.cameras, bundle.points
        if bundle.quadric is not None:
            quadric_a = bundle.quadric.a
    if sphere_weight > 0 and quadric_a is None:
        quadric_a = fit_ellipsoid(pts).a
    up = euclidean_upgrade(cams, pts, quadric_a=quadric_a, sphere_weight=sphere_weight, strict=strict)
    try:
        sphere = fit_sphere_reference(up.points)
        curv = curvature(up.points, sphere.center, sphere.radius, horizontal_hint=(1.0, 0.0, 0.0))
        e2 = surface_error(up.points, sphere.center, sphere.radius)
    except InputError:
        if strict:
            raise
        # A collapsed (planar) reconstruction is a sphere of infinite radius: curvature 0.
        sphere = SphereFit(np.full(3, np.nan), float("inf"), -1, float("nan"))
        curv = Curvature(0.0, 0.0, 0.0, float("nan"), float("nan"), float("nan"), (-1, -1, -1, -1))
        e2 = float("nan")
    return CurvatureResult(method, distortion_model, float(rho), tuple(int(v) for v in image_size), up.points,
                           sphere, curv, e2, up, bundle, pts, cams, rec.singular_values,
                           time.perf_counter() - t0)


# ---------------------------------------------------------------- model selection


def bic(rss: float, n_obs: int, n_k: int) -> float:
    """Return the BIC of a least-squares fit whose models differ only by ``n_k`` coefficients.

    ``N ln(RSS / N) + p ln N`` with the common parameters (cameras, points) dropped, since
    they are the same for every distortion model.

    >>> bic(100.0, 1000, 1) < bic(100.0, 1000, 3)
    True
    """
    return float(n_obs * np.log(rss / n_obs) + n_k * np.log(n_obs))


def _model_size(model) -> int:
    from retinalib.sfm.distortion import DISTORTION_MODELS

    return 0 if model is None else len(DISTORTION_MODELS[model])


def _select_by_bic(rms_by_model: dict, obs: np.ndarray):
    """Return the model with the lowest BIC given each model's reprojection RMS, and the scores."""
    n_obs = obs.size  # coordinates
    scores = {m: bic(rms**2 * (n_obs // 2), n_obs, _model_size(m)) for m, rms in rms_by_model.items()}
    best = min(scores, key=scores.get)
    return best, {"criterion": "BIC of the reprojection residuals", "scores": scores, "selected": best}


# ---------------------------------------------------------------- perspective pipeline

PERSPECTIVE_PIPELINE_METHODS = ("persp", "persp-caba", "persp-caba-ldu")


@dataclass
class PerspectiveCurvatureResult:
    """Result of the calibrated perspective pipeline; :meth:`as_dict` follows the ``result.json`` contract."""

    adjustment: object  # retinalib.sfm.perspective.PerspectiveResult
    curvature_info: dict
    surface_error: float
    image_size: tuple[int, int]
    rho: float
    runtime_s: float
    model_selection: dict | None = None

    @property
    def points(self) -> np.ndarray:
        return self.adjustment.points

    @property
    def curvature(self) -> Curvature:
        return self.curvature_info["curvature"]

    @property
    def distortion_k(self) -> np.ndarray:
        return self.adjustment.distortion_k

    def as_dict(self) -> dict:
        adj, info = self.adjustment, self.curvature_info
        return {
            "retinalib_version": __version__,
            "method": adj.method,
            "distortion_model": adj.distortion_model,
            "rho": self.rho,
            "image_size": list(self.image_size),
            "n_views": int(adj.rotations.shape[0]),
            "n_points": int(len(adj.points)),
            "radius": info["radius"],
            "radius_units": "mm if the nominal ETDRS baseline is right (scale is fixed by camera 1's centre)",
            "radius_sigma": info["radius_sigma"],
            "center": np.asarray(info["center"]).tolist(),
            "curvature_deg": self.curvature.as_dict(),
            "curvature_sigma_deg": info["sigma_deg"],
            "surface_error": self.surface_error,
            "reprojection_rms_px": adj.reprojection_rms_px,
            "residual_sigma_px": adj.residual_sigma_px,
            "distortion_k": adj.distortion_k.tolist(),
            "converged": adj.converged,
            "iterations": adj.iterations,
            "status": adj.status,
            "cost_history": adj.cost_history,
            "runtime_s": self.runtime_s,
            "focal_px": adj.problem.intrinsics.focal_px,
            "principal_px": list(adj.problem.intrinsics.principal_px),
            "model_selection": self.model_selection,
        }


def reconstruct_curvature_perspective(observations_px, intrinsics, method: str = "persp-caba-ldu",
                                      distortion_model="auto", rho: float = 1.0,
                                      max_iterations: int = 200) -> PerspectiveCurvatureResult:
    """Run the calibrated perspective pipeline (beyond the paper); see :mod:`retinalib.sfm.perspective`.

    ``distortion_model`` is 1..5 or ``"auto"``: every model of table I is fitted and the one
    with the lowest BIC of the reprojection residuals kept (notebook 03 shows BIC finds the
    true model where the paper's e2 does not).
    """
    from retinalib.sfm.perspective import curvature_with_uncertainty, perspective_adjust

    t0 = time.perf_counter()
    if method not in PERSPECTIVE_PIPELINE_METHODS:
        raise InputError(f"method must be one of {', '.join(PERSPECTIVE_PIPELINE_METHODS)}, got {method!r}")
    obs = validate_observations(observations_px)
    selection = None
    if method == "persp-caba-ldu" and distortion_model == "auto":
        fits = {m: perspective_adjust(obs, intrinsics, method, m, rho, max_iterations) for m in range(1, 6)}
        best, selection = _select_by_bic({m: f.reprojection_rms_px for m, f in fits.items()}, obs)
        adj = fits[best]
    else:
        adj = perspective_adjust(obs, intrinsics, method, None if distortion_model == "auto" else distortion_model,
                                 rho, max_iterations)
    info = curvature_with_uncertainty(adj)
    e2 = surface_error(adj.points, info["center"], info["radius"])
    return PerspectiveCurvatureResult(adj, info, e2, tuple(intrinsics.image_size), float(rho),
                                      time.perf_counter() - t0, selection)
