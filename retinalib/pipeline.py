"""The curvature pipeline: correspondences -> affine SfM -> Euclidean upgrade -> sphere -> curvature."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from retinalib import __version__
from retinalib.errors import InputError
from retinalib.sfm.bundle import BundleProblem, BundleResult, Quadric, adjust
from retinalib.sfm.distortion import DistortionFrame
from retinalib.sfm.factorization import factorize, validate_observations
from retinalib.sfm.upgrade import UpgradeReport, euclidean_upgrade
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
        LDU model 1..5 of table I (CABA-LDU only).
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
