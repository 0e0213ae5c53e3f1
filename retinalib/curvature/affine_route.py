"""The paper's route: correspondences -> affine SfM (ABA, CABA, CABA-LDU) -> Euclidean upgrade -> sphere -> curvature."""

from __future__ import annotations

import time

import numpy as np

from retinalib.curvature.affine.bundle import DEFAULT_RHO, BundleProblem, Quadric, adjust
from retinalib.curvature.affine.factorization import factorize
from retinalib.curvature.affine.upgrade import FLATNESS_LIMIT, euclidean_upgrade
from retinalib.curvature.chords import Curvature, curvature
from retinalib.curvature.methods import AFFINE_METHODS, distortion_candidates, parse_method
from retinalib.curvature.model_selection import model_bic, select_by_bic
from retinalib.curvature.result import CurvatureResult
from retinalib.curvature.tracks import validate_tracks
from retinalib.errors import InputError, UpgradeError
from retinalib.findings import present
from retinalib.geometry.distortion import DistortionFrame
from retinalib.geometry.quadric import (
    SphereFit,
    fit_ellipsoid,
    fit_sphere_reference,
    surface_error,
    surface_error_as_written,
)

def initial_quadric(points) -> tuple[Quadric, float]:
    """Return the CABA start: the linear sphere fit as a quadric, and the prior's gradient scale g0."""
    sphere = fit_sphere_reference(points)
    q = Quadric.from_sphere(sphere.center, sphere.radius)
    y = points - q.origin
    g0 = float(np.median(np.linalg.norm(2.0 * (y @ q.a + q.b), axis=1)))
    return q, g0


def reconstruct_curvature(observations_px, image_size, method: str = "caba", distortion_model: int | str | None = None,
                          rho: float = DEFAULT_RHO, distortion_scale_px: float | None = None, sphere_weight: float = 0.0,
                          max_iterations: int = 100, strict: bool = True,
                          upgrade_constraints: str = "square_pixels") -> CurvatureResult:
    """Run the full pipeline on observations (v, n, 2) of images of ``image_size`` = (W, H) pixels.

    Parameters
    ----------
    method
        ``none`` (factorization only: the paper's no-BA baseline of fig. 7), ``aba``, ``caba`` or
        ``caba-ldu`` (:data:`~retinalib.curvature.methods.AFFINE_METHODS`).
    distortion_model
        LDU model 1..5 of table I (CABA-LDU only; ``None``: model 2), or ``"auto"``: the model with
        the lowest BIC of the reprojection residuals.
    rho
        Weight of the ellipsoid prior (eq. 12); the default ``DEFAULT_RHO`` = 10 is chosen by
        notebook 02's sweep (see ``retinalib.curvature.affine.bundle``).
    distortion_scale_px
        Normalisation of the distortion model (default: focal length of a 30-degree field).
    sphere_weight
        Weight of the sphere constraint in the Euclidean upgrade (0: camera constraints only,
        the paper's eq. 16). Needs an ellipsoid: CABA's Q, or one fitted to the affine points.
    strict
        Raise :class:`~retinalib.errors.UpgradeError` on a collapsed (flat) upgrade.
    upgrade_constraints
        The metric constraints of the upgrade: ``"square_pixels"`` (the project's form) or
        ``"equal_ratio"`` (Quan's eq. 16 as written, one unknown K shared by the views; 4 views
        or more); see :mod:`retinalib.curvature.affine.upgrade`.
    """
    t0 = time.perf_counter()
    spec = parse_method(method, AFFINE_METHODS)
    models = distortion_candidates(spec, distortion_model, default=2)
    from retinalib import validation as check

    image_size = check.image_size(image_size, "image_size")
    max_iterations = check.positive_int(max_iterations, "max_iterations")
    rho = check.non_negative_float(rho, "rho", maximum=1e6)
    sphere_weight = check.non_negative_float(sphere_weight, "sphere_weight")
    if distortion_scale_px is not None:
        distortion_scale_px = check.positive_float(distortion_scale_px, "distortion_scale_px")
    obs = validate_tracks(check.as_real_array(observations_px, "observations_px", shape=(None, None, 2)),
                          complete=True)
    if obs.shape[0] < MIN_AFFINE_VIEWS:
        raise InputError(f"the affine methods need at least {MIN_AFFINE_VIEWS} views for the Euclidean upgrade "
                         f"(eq. 16 gives 2 constraints per view on 5 unknowns), got {obs.shape[0]}; a stereo pair "
                         "needs a persp method")
    if len(models) > 1:  # "auto"
        fits = {m: reconstruct_curvature(obs, image_size, spec.name, m, rho, distortion_scale_px, sphere_weight,
                                         max_iterations, strict=False, upgrade_constraints=upgrade_constraints)
                for m in models}
        best, selection = select_by_bic({m: f.bundle.reprojection_rms_px for m, f in fits.items()}, obs.size)
        result = fits[best]  # already fitted: only the strict check is left
        if strict and result.upgrade.flatness < FLATNESS_LIMIT:
            raise UpgradeError(f"Euclidean upgrade collapsed the depth axis for the BIC-selected LDU({best}) "
                               f"(flatness {result.upgrade.flatness:.2e} < {FLATNESS_LIMIT})")
        result.extra["model_selection"] = selection
        return result
    distortion_model = models[0]
    frame = DistortionFrame.for_image(tuple(image_size), distortion_scale_px)
    rec = factorize(obs)
    bundle = None
    cams, pts = rec.cameras, rec.points
    quadric_a = None
    n_params = 8 * obs.shape[0] - 12 + 3 * obs.shape[1]
    if spec.adjusted:
        q0, g0 = initial_quadric(pts)
        problem = BundleProblem(obs, frame, spec.name, distortion_model, rho, quadric_origin=q0.origin, prior_scale=g0)
        bundle = adjust(problem, cams, pts, quadric=q0 if problem.use_prior else None, max_iterations=max_iterations)
        cams, pts = bundle.cameras, bundle.points
        predicted = problem.predict(problem.pack(cams, bundle.distortion_k[problem.k_index], bundle.quadric), pts)[0]
        n_params += problem.n_k
        if bundle.quadric is not None:
            quadric_a = bundle.quadric.a
    else:
        from retinalib.curvature.affine.factorization import project_affine

        predicted = project_affine(cams, pts)
    residuals = predicted - obs
    rss = float(np.sum(residuals**2))
    extra = {"reprojection_rms_px": float(np.sqrt(rss / (obs.shape[0] * obs.shape[1])))}
    if sphere_weight > 0 and quadric_a is None:
        quadric_a = fit_ellipsoid(pts).a
    up = euclidean_upgrade(cams, pts, quadric_a=quadric_a, sphere_weight=sphere_weight, strict=strict,
                           constraints=upgrade_constraints)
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
    from retinalib.curvature import reliability as rl

    structure = rl.residual_structure(obs, residuals, np.ones(obs.shape[:2], bool))
    extra["residual_structure"] = structure
    findings = [rl.check_convergence(True if bundle is None else bundle.converged,
                                     "" if bundle is None else bundle.status, 0 if bundle is None else bundle.iterations),
                rl.check_affine_validity(rec.singular_values),
                rl.check_upgrade(up.flatness, up.conditioning, FLATNESS_LIMIT),
                rl.check_residual_structure(structure),
                rl.check_curvature_range(curv.largest_deg)]
    sigma = float(np.sqrt(rss / max(obs.size - n_params, 1)))
    return CurvatureResult(spec.name, distortion_model, float(rho), tuple(int(v) for v in image_size), up.points,
                           sphere, curv, e2, up, bundle, pts, cams, rec.singular_values,
                           time.perf_counter() - t0, extra, sigma, present(findings))


#: The affine Euclidean upgrade (eq. 16) needs this many views.
MIN_AFFINE_VIEWS = 3


def _e2_as_written(res) -> float:
    """The paper's eq. 22 as written on a result's points and sphere (NaN for a collapsed, infinite sphere)."""
    if not np.isfinite(res.sphere.radius):
        return float("nan")
    return surface_error_as_written(res.points, res.sphere.center, res.sphere.radius)


def compare_distortion_models(observations_px, image_size, distortion_scale_px: float | None = None,
                              rho: float = DEFAULT_RHO) -> list[dict]:
    """Fit CABA and CABA-LDU with each model of table I; return one row per model (table II).

    Each row: ``model`` ("CABA", "LDU(1)".."LDU(5)"), ``e2`` (eq. 22 in the project's form, the
    paper's criterion), ``e2_as_written`` (eq. 22 as the paper writes it:
    :func:`~retinalib.geometry.quadric.surface_error_as_written`),
    ``bic`` (:func:`model_bic`), ``reprojection_rms_px``, ``distortion_k`` (kc1..kc5), the
    curvature ``vertical_deg`` / ``horizontal_deg`` (eq. 23) and ``collapsed`` (the Euclidean
    upgrade flattened the depth axis: e2 and the curvature then mean nothing).
    """
    obs = np.asarray(observations_px, float)
    rows = []
    for model in (None, 1, 2, 3, 4, 5):
        res = reconstruct_curvature(obs, image_size, "caba" if model is None else "caba-ldu", model, rho,
                                    distortion_scale_px, strict=False)
        rms = res.bundle.reprojection_rms_px
        rows.append({"model": "CABA" if model is None else f"LDU({model})", "e2": float(res.surface_error),
                     "e2_as_written": _e2_as_written(res),
                     "bic": model_bic(rms, obs.size, model), "reprojection_rms_px": float(rms),
                     "distortion_k": [float(v) for v in res.distortion_k],
                     "vertical_deg": res.curvature.vertical_deg, "horizontal_deg": res.curvature.horizontal_deg,
                     "collapsed": bool(res.upgrade.flatness < FLATNESS_LIMIT)})
    return rows
