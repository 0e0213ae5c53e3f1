"""The curvature pipeline: correspondences -> affine SfM -> Euclidean upgrade -> sphere -> curvature."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from retinalib import __version__
from retinalib.errors import InputError, UpgradeError
from retinalib.sfm.bundle import DEFAULT_RHO, BundleProblem, BundleResult, Quadric, adjust
from retinalib.sfm.distortion import DistortionFrame, model_indices
from retinalib.sfm.factorization import factorize
from retinalib.sfm.upgrade import FLATNESS_LIMIT, UpgradeReport, euclidean_upgrade
from retinalib.surface.curvature import Curvature, curvature
from retinalib.surface.fit import SphereFit, fit_ellipsoid, fit_sphere_reference, surface_error

#: "none" is the factorization alone (the paper's no-BA baseline of fig. 7).
PIPELINE_METHODS = ("none", "aba", "caba", "caba-ldu")


AFFINE_UNIT = "image-0 pixels (an affine reconstruction has no absolute scale)"


class ResultContract:
    """One ``result.json`` contract for every method: :meth:`as_dict` from the fields of :meth:`contract`.

    Keys (units in the names; a length is in ``length_unit``, and ``radius_mm``,
    ``radius_sigma_mm`` and ``center_mm`` exist only when a metric scale was given):
    ``retinalib_version, method, distortion_model, distortion_source, distortion_k, rho,
    image_size, n_views, n_points, n_observations, length_unit, radius, radius_sigma,
    center, curvature_deg {vertical, horizontal, largest_chord}, curvature_sigma_deg,
    curvature_interval95_deg, surface_error, reprojection_rms_px, residual_sigma_px,
    converged, iterations, status, reliable, warnings, details`` (method-specific
    diagnostics). Run times are not part of it (``runtime_s`` is an attribute), so the
    same input gives the same file.
    """

    def contract(self) -> dict:  # pragma: no cover - implemented by each result
        raise NotImplementedError

    def as_dict(self) -> dict:
        c = self.contract()
        curv = c.pop("curvature")
        sigma = c.pop("curvature_sigma_deg")
        metric = c.pop("metric")
        details = c.pop("details")
        out = {"retinalib_version": __version__}
        for key in ("method", "distortion_model", "distortion_source", "distortion_k", "rho", "image_size",
                    "n_views", "n_points", "n_observations", "length_unit", "radius", "radius_sigma", "center"):
            out[key] = c.pop(key)
        if metric:
            out["radius_mm"], out["radius_sigma_mm"], out["center_mm"] = out["radius"], out["radius_sigma"], out["center"]
        out["curvature_deg"] = curv.as_dict()
        out["curvature_sigma_deg"] = sigma
        out["curvature_interval95_deg"] = None if sigma is None else {
            k: [max(0.0, val - 1.96 * sigma[k]), min(180.0, val + 1.96 * sigma[k])] for k, val in curv.as_dict().items()}
        out.update(c)
        out["details"] = details
        return out


@dataclass
class CurvatureResult(ResultContract):
    """Everything the affine pipeline computed; :meth:`as_dict` gives the ``result.json`` contract."""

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
    reliable: bool = True
    warnings: list = field(default_factory=list)
    residual_sigma_px: float = float("nan")

    @property
    def distortion_k(self) -> np.ndarray:
        return np.zeros(5) if self.bundle is None else self.bundle.distortion_k

    @property
    def radius(self) -> float:
        return self.sphere.radius

    def contract(self) -> dict:
        b = self.bundle
        sv = self.singular_values
        v, n = self.affine_cameras.shape[0], len(self.points)
        return {
            "method": self.method,
            "distortion_model": self.distortion_model,
            "distortion_source": "estimated" if self.distortion_model is not None else "none",
            "distortion_k": self.distortion_k.tolist(),
            "rho": self.rho,
            "image_size": list(self.image_size),
            "n_views": int(v),
            "n_points": int(n),
            "n_observations": int(v * n),
            "length_unit": AFFINE_UNIT,
            "radius": self.sphere.radius,
            "radius_sigma": None,
            "center": self.sphere.center.tolist(),
            "metric": False,
            "curvature": self.curvature,
            "curvature_sigma_deg": None,
            "surface_error": self.surface_error,
            "reprojection_rms_px": self.extra.get("reprojection_rms_px", float("nan")) if b is None
            else b.reprojection_rms_px,
            "residual_sigma_px": self.residual_sigma_px,
            "converged": True if b is None else b.converged,
            "iterations": 0 if b is None else b.iterations,
            "status": "factorization only" if b is None else b.status,
            "reliable": self.reliable,
            "warnings": list(self.warnings),
            "details": {
                "w_singular_value_ratio_4_to_3": float(sv[3] / sv[2]) if len(sv) > 3 else 0.0,
                "upgrade": self.upgrade.as_dict(),
                "cost_history": [] if b is None else b.cost_history,
                **{k: val for k, val in self.extra.items() if k != "reprojection_rms_px"},
            },
        }


def initial_quadric(points) -> tuple[Quadric, float]:
    """Return the CABA start: the linear sphere fit as a quadric, and the prior's gradient scale g0."""
    sphere = fit_sphere_reference(points)
    q = Quadric.from_sphere(sphere.center, sphere.radius)
    y = points - q.origin
    g0 = float(np.median(np.linalg.norm(2.0 * (y @ q.a + q.b), axis=1)))
    return q, g0


def reconstruct_curvature(observations_px, image_size, method: str = "caba", distortion_model: int | None = None,
                          rho: float = DEFAULT_RHO, distortion_scale_px: float | None = None, sphere_weight: float = 0.0,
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
        Weight of the ellipsoid prior (eq. 12); the default ``DEFAULT_RHO`` = 10 is chosen by
        notebook 02's sweep (see ``retinalib.sfm.bundle``).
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
    if distortion_model not in (None, "auto", 1, 2, 3, 4, 5) or isinstance(distortion_model, bool):
        raise InputError(f"distortion_model must be 1..5 or 'auto', got {distortion_model!r}")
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
    if distortion_model == "auto":
        fits = {m: reconstruct_curvature(obs, image_size, method, m, rho, distortion_scale_px, sphere_weight,
                                         max_iterations, strict=False) for m in range(1, 6)}
        best, selection = _select_by_bic({m: f.bundle.reprojection_rms_px for m, f in fits.items()}, obs.size)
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
    n_params = 8 * obs.shape[0] - 12 + 3 * obs.shape[1]
    if method != "none":
        q0, g0 = initial_quadric(pts)
        problem = BundleProblem(obs, frame, method, distortion_model, rho, quadric_origin=q0.origin, prior_scale=g0)
        bundle = adjust(problem, cams, pts, quadric=q0 if problem.use_prior else None, max_iterations=max_iterations)
        cams, pts = bundle.cameras, bundle.points
        predicted = problem.predict(problem.pack(cams, bundle.distortion_k[problem.k_index], bundle.quadric), pts)[0]
        n_params += problem.n_k
        if bundle.quadric is not None:
            quadric_a = bundle.quadric.a
    else:
        from retinalib.sfm.factorization import project_affine

        predicted = project_affine(cams, pts)
    residuals = predicted - obs
    rss = float(np.sum(residuals**2))
    extra = {"reprojection_rms_px": float(np.sqrt(rss / (obs.shape[0] * obs.shape[1])))}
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
    from retinalib import reliability as rl

    structure = rl.residual_structure(obs, residuals, np.ones(obs.shape[:2], bool))
    extra["residual_structure"] = structure
    findings = [rl.check_convergence(True if bundle is None else bundle.converged,
                                     "" if bundle is None else bundle.status, 0 if bundle is None else bundle.iterations),
                rl.check_affine_validity(rec.singular_values),
                rl.check_upgrade(up.flatness, up.conditioning, FLATNESS_LIMIT),
                rl.check_residual_structure(structure),
                rl.check_curvature_range(curv.largest_deg)]
    reliable, warnings_ = rl.summarise(findings)
    sigma = float(np.sqrt(rss / max(obs.size - n_params, 1)))
    return CurvatureResult(method, distortion_model, float(rho), tuple(int(v) for v in image_size), up.points,
                           sphere, curv, e2, up, bundle, pts, cams, rec.singular_values,
                           time.perf_counter() - t0, extra, reliable, warnings_, sigma)


#: The affine Euclidean upgrade (eq. 16) needs this many views.
MIN_AFFINE_VIEWS = 3


# ---------------------------------------------------------------- model selection


def bic(rss: float, n_obs: int, n_k: int) -> float:
    """Return the BIC of a least-squares fit whose models differ only by ``n_k`` coefficients.

    ``N ln(RSS / N) + p ln N`` with the common parameters (cameras, points) dropped, since
    they are the same for every distortion model.

    >>> bic(100.0, 1000, 1) < bic(100.0, 1000, 3)
    True
    """
    # exact data leave no residual: floor the RSS so that the logarithm stays finite
    return float(n_obs * np.log(max(rss, 1e-30 * n_obs) / n_obs) + n_k * np.log(n_obs))


def _model_size(model) -> int:
    from retinalib.sfm.distortion import DISTORTION_MODELS

    return 0 if model is None else len(DISTORTION_MODELS[model])


def model_bic(reprojection_rms_px: float, n_obs: int, model) -> float:
    """Return the BIC of a fit with LDU ``model`` (None: no distortion) from its reprojection RMS.

    ``reprojection_rms_px`` is the RMS over the ``n_obs // 2`` observed points of the 2-D
    residual length, so RSS = RMS^2 n_obs / 2 over the ``n_obs`` coordinates.

    >>> bool(np.isclose(model_bic(0.5, 1200, 5) - model_bic(0.5, 1200, None), 5 * np.log(1200)))
    True
    """
    return bic(reprojection_rms_px**2 * (n_obs // 2), n_obs, _model_size(model))


def _select_by_bic(rms_by_model: dict, n_obs: int):
    """Return the model with the lowest BIC given each model's reprojection RMS over ``n_obs`` coordinates."""
    scores = {m: model_bic(rms, n_obs, m) for m, rms in rms_by_model.items()}
    best = min(scores, key=scores.get)
    named = {("none" if m is None else str(m)): val for m, val in scores.items()}
    return best, {"criterion": "BIC of the reprojection residuals", "scores": named, "selected": best}


def compare_distortion_models(observations_px, image_size, distortion_scale_px: float | None = None,
                              rho: float = DEFAULT_RHO) -> list[dict]:
    """Fit CABA and CABA-LDU with each model of table I; return one row per model (table II).

    Each row: ``model`` ("CABA", "LDU(1)".."LDU(5)"), ``e2`` (eq. 22, the paper's criterion),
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
                     "bic": model_bic(rms, obs.size, model), "reprojection_rms_px": float(rms),
                     "distortion_k": [float(v) for v in res.distortion_k],
                     "vertical_deg": res.curvature.vertical_deg, "horizontal_deg": res.curvature.horizontal_deg,
                     "collapsed": bool(res.upgrade.flatness < FLATNESS_LIMIT)})
    return rows


# ---------------------------------------------------------------- perspective pipeline

PERSPECTIVE_PIPELINE_METHODS = ("persp", "persp-caba", "persp-caba-ldu")
# the perspective prior (distance to the sphere in pixels at the mean depth) keeps rho = 1:
# notebook 03b's coverage (97 %) and the independent generator's tests were measured with it
PERSPECTIVE_DEFAULT_RHO = 1.0
#: ``"auto"`` compares these models by BIC: no distortion (None) and the five of table I.
AUTO_DISTORTION_MODELS = (None, 1, 2, 3, 4, 5)
#: The relief factors of the alternative starts (see :func:`retinalib.sfm.initialization.relief_hypotheses`).
RELIEF_FACTORS = (0.5, 2.0, 4.0, -1.0)
#: With ``"auto"`` the starts are compared under the most general model (all five coefficients).
SELECTION_MODEL = 5
#: Starts are compared on at most this many points (evenly spaced); the winner is then fitted on all.
MAX_SELECTION_POINTS = 120
#: Every start gets this many iterations on the selection points ...
SCREEN_ITERATIONS = 200
#: ... and this many of the lowest then continue to convergence.
FINALISTS = 5


@dataclass(frozen=True)
class MetricScale:
    """One metric length that fixes the scale of a perspective reconstruction (fundus images have none).

    ``baseline``: the distance in mm between the projection centres of views ``views[0]``
    and ``views[1]`` (e.g. the pupil shift between the two images of a stereo pair); with
    ``views=()`` the stereo pair the reconstruction identifies (:mod:`retinalib.sfm.roles`).
    ``camera_distance``: the distance in mm of view ``views[0]``'s projection centre (the
    eye's nodal point) from the centre of the globe.
    """

    kind: str
    value_mm: float
    views: tuple[int, ...]

    def __post_init__(self):
        if self.kind not in ("baseline", "camera_distance"):
            raise InputError(f"metric scale kind must be 'baseline' or 'camera_distance', got {self.kind!r}")
        value = self.value_mm
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                or not np.isfinite(value) or not 0.01 <= value <= 1e3:
            raise InputError(f"metric scale: {self.kind} must be a length in mm between 0.01 and 1000, got {value!r}")
        if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0 for v in self.views):
            raise InputError(f"metric scale: views must be view indices (whole numbers >= 0), got {self.views}")
        views = tuple(int(v) for v in self.views)
        if self.kind == "baseline" and views == ():
            pass  # the identified stereo pair
        elif len(views) != (2 if self.kind == "baseline" else 1) or len(set(views)) != len(views):
            raise InputError(f"metric scale: {self.kind} needs {2 if self.kind == 'baseline' else 1} distinct "
                             f"view(s), got {self.views}")
        object.__setattr__(self, "views", views)
        object.__setattr__(self, "value_mm", float(value))

    @classmethod
    def baseline(cls, baseline_mm: float, views=()) -> "MetricScale":
        """Return the scale given by the distance (mm) between two views' projection centres (default: the
        stereo pair the reconstruction identifies)."""
        return cls("baseline", baseline_mm, tuple(views))

    @classmethod
    def camera_distance(cls, distance_mm: float, view: int = 0) -> "MetricScale":
        """Return the scale given by the distance (mm) from one view's projection centre to the globe centre."""
        return cls("camera_distance", distance_mm, (int(view),))

    def describe(self, names) -> str:
        if self.kind == "baseline" and not self.views:
            return f"baseline {self.value_mm:g} mm between the projection centres of the identified stereo pair"
        if self.kind == "baseline":
            a, b = (names[v] for v in self.views)
            return f"baseline {self.value_mm:g} mm between the projection centres of images {a} and {b}"
        return f"{self.value_mm:g} mm from the projection centre of image {names[self.views[0]]} to the globe centre"


@dataclass
class PerspectiveCurvatureResult(ResultContract):
    """Result of the calibrated perspective pipeline; :meth:`as_dict` follows the ``result.json`` contract."""

    adjustment: object  # retinalib.sfm.perspective.PerspectiveResult (solution in start units)
    curvature_info: dict  # curvature, sigma_deg, chords; lengths in ``length_unit``
    surface_error: float
    image_size: tuple[int, int]
    rho: float
    runtime_s: float
    length_unit: str
    length_scale: float  # solution units -> length_unit
    metric: bool
    start: dict
    distortion_source: str
    focal_source: str
    radius_sigma: float | None
    model_selection: dict | None = None
    reliable: bool = True
    warnings: list = field(default_factory=list)
    focal_estimate: dict | None = None  # the focal length taken from the images (see FocalPrior)
    roles: dict | None = None  # stereo pairs and fields identified from the geometry (sfm.roles)

    @property
    def points(self) -> np.ndarray:
        """Return the reconstruction (n, 3) in ``length_unit`` (mm with a metric scale)."""
        return self.adjustment.points * self.length_scale

    @property
    def curvature(self) -> Curvature:
        return self.curvature_info["curvature"]

    @property
    def radius(self) -> float:
        return float(self.curvature_info["radius"]) * self.length_scale

    @property
    def center(self) -> np.ndarray:
        return np.asarray(self.curvature_info["center"]) * self.length_scale

    @property
    def distortion_k(self) -> np.ndarray:
        return self.adjustment.distortion_k

    def contract(self) -> dict:
        adj, info = self.adjustment, self.curvature_info
        return {
            "method": adj.method,
            "distortion_model": adj.distortion_model,
            "distortion_source": self.distortion_source,
            "distortion_k": self.distortion_k.tolist(),
            "rho": self.rho,
            "image_size": list(self.image_size),
            "n_views": int(adj.rotations.shape[0]),
            "n_points": int(len(adj.points)),
            "n_observations": int(adj.problem.n_observations),
            "length_unit": self.length_unit,
            "radius": self.radius,
            "radius_sigma": self.radius_sigma,
            "center": self.center.tolist(),
            "metric": self.metric,
            "curvature": self.curvature,
            "curvature_sigma_deg": info["sigma_deg"],
            "surface_error": self.surface_error,
            "reprojection_rms_px": adj.reprojection_rms_px,
            "residual_sigma_px": adj.residual_sigma_px,
            "converged": adj.converged,
            "iterations": adj.iterations,
            "status": adj.status,
            "reliable": self.reliable,
            "warnings": list(self.warnings),
            "details": {
                "focal_px": adj.problem.intrinsics.focal_px,
                "principal_px": list(adj.problem.intrinsics.principal_px),
                "focal_source": self.focal_source,
                "focal_estimate": self.focal_estimate,
                "roles": None if self.roles is None else {k: v for k, v in self.roles.items() if k != "pair_views"},
                "start": self.start,
                "model_selection": self.model_selection,
                "cost_history": adj.cost_history,
            },
        }


def validate_tracks(observations_px, names=None, complete: bool = False, image_size=None) -> np.ndarray:
    """Return observations (v, n, 2) after checks; NaN marks a point not seen in a view.

    Each point must be seen in at least two views and each view must see at least six
    points; with ``complete`` (the affine methods) every point in every view. Two views
    with identical coordinates for every common point are refused (the same image twice).
    With ``image_size`` every observation must lie inside the image.
    """
    obs = np.asarray(observations_px, float)
    if obs.ndim != 3 or obs.shape[2] != 2:
        raise InputError(f"observations: expected an array (views, points, 2), got shape {obs.shape}")
    v, n, _ = obs.shape
    names = [str(i) for i in range(v)] if names is None else [str(x) for x in names]
    if v < 2 or n < 6:
        raise InputError(f"observations: need at least 2 views and 6 points, got {v} x {n}")
    finite = np.isfinite(obs)
    half = finite[..., 0] != finite[..., 1]
    if half.any() or np.isinf(obs).any():
        i, j = np.argwhere(half | np.isinf(obs).any(axis=2))[0]
        raise InputError(f"observations: image {names[i]}, point {j}: coordinates must both be finite numbers "
                         "(or both NaN for a point not seen)")
    visible = finite[..., 0]
    if complete and not visible.all():
        i, j = np.argwhere(~visible)[0]
        raise InputError(f"point {j} is missing from image {names[i]} ({int((~visible).sum())} missing "
                         "observations): the affine methods need every point in every image; the persp methods "
                         "accept incomplete tracks")
    seen = visible.sum(axis=0)
    if (seen < 2).any():
        j = int(np.flatnonzero(seen < 2)[0])
        raise InputError(f"point {j} is seen in {int(seen[j])} image(s); every point must be seen in at least 2")
    per_view = visible.sum(axis=1)
    if (per_view < MIN_VIEW_POINTS).any():
        i = int(np.flatnonzero(per_view < MIN_VIEW_POINTS)[0])
        raise InputError(f"image {names[i]} sees {int(per_view[i])} points; at least {MIN_VIEW_POINTS} are needed")
    if image_size is not None:
        w, h = image_size
        x, y = obs[..., 0], obs[..., 1]
        with np.errstate(invalid="ignore"):
            outside = visible & ((x < -0.5) | (x > w - 0.5) | (y < -0.5) | (y > h - 0.5))
        if outside.any():
            i, j = np.argwhere(outside)[0]
            raise InputError(f"image {names[i]}, point {j}: ({obs[i, j, 0]:.6g}, {obs[i, j, 1]:.6g}) lies outside the "
                             f"{w} x {h} image ({int(outside.sum())} such observations)")
    for a in range(v):
        for b in range(a + 1, v):
            common = visible[a] & visible[b]
            if common.sum() >= MIN_VIEW_POINTS and np.array_equal(obs[a, common], obs[b, common]):
                raise InputError(f"images {names[a]} and {names[b]} have identical coordinates for all "
                                 f"{int(common.sum())} common points: the same image given twice?")
    return obs


MIN_VIEW_POINTS = 6


def _subset(visible: np.ndarray, limit: int) -> np.ndarray:
    """Return evenly spaced point indices (all if few) keeping every view at >= 12 points."""
    n = visible.shape[1]
    if n <= limit:
        return np.arange(n)
    idx = np.unique(np.linspace(0, n - 1, limit).astype(int))
    if (visible[:, idx].sum(axis=1) < 12).any():
        return np.arange(n)
    return idx


def _place_points(obs, visible, uv, fit) -> np.ndarray:
    """Return a start (n, 3) for every point on the selected cameras and lens ``fit``.

    Candidates per point: its triangulation and, with a sphere prior, where each of its rays
    meets the selected sphere; the one with the lowest cost of the adjustment's own objective
    (reprojection through the lens, plus the prior) is kept. A point seen only by a stereo pair
    triangulates with a depth its noise decides (2 px can put it metres away, and the full
    fit then ends at ~100 px RMS, #23); on the sphere it starts where the prior says.
    """
    from retinalib.sfm.initialization import rays_from_pixels, triangulate
    from retinalib.surface.texture import ray_sphere_hits

    problem = fit.problem
    g = problem.pack(fit.rotations, fit.centers_mm, fit.distortion_k[problem.k_index], fit.sphere)
    cands = [triangulate(uv, visible, fit.rotations, fit.centers_mm)]
    if fit.sphere is not None:
        rays = np.einsum("vji,vnj->vni", fit.rotations, rays_from_pixels(uv))  # world directions
        with np.errstate(invalid="ignore"):
            for hits in ray_sphere_hits(fit.centers_mm[:, None, :], rays, fit.sphere[:3], fit.sphere[3]):
                cands += list(np.where(visible[..., None], hits, np.nan))
    best, best_cost = np.full((obs.shape[1], 3), np.nan), np.full(obs.shape[1], np.inf)
    for x in cands:
        with np.errstate(invalid="ignore", divide="ignore"):
            pred, _ = problem.predict(g, x)  # the adjustment's own projection, through the selected lens
            depth = problem._camera_points(g, x)[1][..., 2]
            r2 = np.where(visible, np.sum((pred - obs) ** 2, axis=2), 0.0)
            r2 = np.where(visible & ~(depth > 0), np.inf, r2)
            cost = r2.sum(axis=0)
            if fit.sphere is not None:
                cost = cost + (problem.prior_weight * (np.linalg.norm(x - fit.sphere[:3], axis=1) - fit.sphere[3]))**2
        better = np.isfinite(cost) & (cost < best_cost)
        best[better], best_cost[better] = x[better], cost[better]
    none = ~np.isfinite(best).all(axis=1)  # no candidate in front of every camera: the triangulation, as it is
    best[none] = cands[0][none]
    return best


def _select_start(obs, intrinsics, method, rho, max_iterations, names, select_model=None):
    """Return (start geometry for the full fit, start report, hypotheses, the selected one, its distortion).

    Every start (the data's and its relief alternatives) is adjusted on up to
    ``MAX_SELECTION_POINTS`` points for ``SCREEN_ITERATIONS`` iterations; the
    ``FINALISTS`` lowest continue to convergence and the lowest cost wins.
    """
    from retinalib.sfm.distortion import undistort_normalised
    from retinalib.sfm.initialization import StartGeometry, data_driven_start, relief_hypotheses
    from retinalib.sfm.perspective import curvature_with_uncertainty, mean_depth, prepare, result_of

    visible = np.isfinite(obs).all(axis=2)
    uv = intrinsics.frame.normalise(np.where(visible[..., None], obs, 0.0))
    sub = _subset(visible, MAX_SELECTION_POINTS)
    try:  # the start and its alternatives need only the selection points
        start = data_driven_start(uv[:, sub], visible[:, sub], intrinsics.focal_px, names)
    except InputError:
        sub = np.arange(obs.shape[1])
        start = data_driven_start(uv, visible, intrinsics.focal_px, names)
    candidates = [start] + relief_hypotheses(start, uv[:, sub], visible[:, sub], RELIEF_FACTORS, names)
    depth = mean_depth(start, visible[:, sub])  # one prior weight f / Z0 for every start: comparable costs
    select_method = "persp" if method == "persp" else "persp-caba"
    if select_model is not None:
        select_method = "persp-caba-ldu"
    report, runs = [], []
    for cand in candidates:
        try:
            problem, g0, pts0 = prepare(obs[:, sub], intrinsics, cand, select_method, select_model, rho, depth=depth)
            sol = problem.solve(g0, pts0, min(SCREEN_ITERATIONS, max_iterations))
            if select_model is not None and select_model != FIRST_STAGE_MODEL:  # also kc1 first (STAGE_BEFORE)
                first, g0, pts0 = prepare(obs[:, sub], intrinsics, cand, select_method, FIRST_STAGE_MODEL, rho,
                                          depth=depth)
                stage = first.solve(g0, pts0, min(SCREEN_ITERATIONS, max_iterations))
                rot, cen, k0, sphere0 = first.unpack(stage.g)
                staged = dataclasses.replace(cand, rotations=rot, centers=cen, points=stage.points)
                _, g0, pts0 = prepare(obs[:, sub], intrinsics, staged, select_method, select_model, rho, k_start=k0,
                                      depth=depth, sphere_start=sphere0)
                stage = problem.solve(g0, pts0, min(SCREEN_ITERATIONS, max_iterations))
                sol = min((sol, stage), key=lambda r: r.cost_history[-1])
            runs.append((problem, sol))
            report.append({"name": cand.name, "screen_cost": float(sol.cost_history[-1])})
        except (InputError, np.linalg.LinAlgError) as exc:
            runs.append(None)
            report.append({"name": cand.name, "screen_cost": float("nan"), "error": str(exc)})
    screen = [r["screen_cost"] if np.isfinite(r["screen_cost"]) else np.inf for r in report]
    order = [i for i in np.argsort(screen, kind="stable") if np.isfinite(screen[i])][:FINALISTS]
    if not order:
        raise InputError("no start led to a solution: " + report[0].get("error", "bundle adjustment failed"))
    fits = {}
    for i in order:
        problem, sol = runs[i]
        if sol.iterations >= min(SCREEN_ITERATIONS, max_iterations):  # still descending: continue
            sol = problem.solve(sol.g, sol.points, max_iterations, keep_normal_equations=True)
        else:
            sol.normal_equations = problem.normal_equations(sol.g, sol.points)
        fit = result_of(problem, sol)
        curv = curvature_with_uncertainty(fit)
        fits[i] = fit
        report[i].update({"cost": float(sol.cost_history[-1]), "reprojection_rms_px": fit.reprojection_rms_px,
                          "curvature_deg": float(curv["curvature"].largest_deg),
                          "sigma_deg": None if curv["sigma_deg"] is None else curv["sigma_deg"]["largest_chord"],
                          "converged": bool(fit.converged)})
    for r in report:
        r.setdefault("cost", float("nan"))
    best = min(fits, key=lambda i: report[i]["cost"])
    fit = fits[best]
    # the full fit continues from the selected solution: its points, and the others placed through its
    # lens (rays of the distorted positions miss by tens of px under strong distortion, #23)
    if np.any(fit.distortion_k != 0.0):
        uv = np.where(visible[..., None], undistort_normalised(uv, fit.distortion_k), 0.0)
    pts = _place_points(obs, visible, uv, fit)
    pts[sub] = fit.points
    if not np.isfinite(pts).all():
        j = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise InputError(f"point {j} cannot be triangulated from the selected cameras (its rays are parallel)")
    geometry = StartGeometry(fit.rotations, fit.centers_mm, pts, start.reference_pair, start.pair_parallax_deg,
                             start.registration_order, candidates[best].name)
    geometry.depth, geometry.sphere = depth, fit.sphere
    info = {**start.as_dict(), "reference_pair": [names[i] for i in start.reference_pair],
            "registration_order": [names[i] for i in start.registration_order],
            "selection_points": int(len(sub)), "selection_method": select_method, "selection_model": select_model,
            "screen_iterations": SCREEN_ITERATIONS, "hypotheses": report, "selected": report[best]["name"]}
    return geometry, info, [report[i] for i in fits], report[best], fit.distortion_k


def _length_scale(adj, metric: MetricScale | None, names, unit_views):
    """Return (scale from solution units, unit name, d(scale)/d(global params) or None) of the result's lengths."""
    prob = adj.problem
    nv = adj.rotations.shape[0]
    grad = np.zeros(prob.n_global)

    def centre_slice(i):
        return slice(6 * i + 3, 6 * i + 6)

    if metric is None:
        a, b = unit_views
        if np.linalg.norm(adj.centers_mm[b] - adj.centers_mm[a]) < 1e-3 * np.ptp(adj.centers_mm, axis=0).max():
            a, b = adj.problem.gauge[:2]  # the first two views share a centre: use the reference pair
        d = adj.centers_mm[b] - adj.centers_mm[a]
        length = float(np.linalg.norm(d))
        unit = (f"reference baseline (the distance between the projection centres of images {names[a]} and "
                f"{names[b]}); no metric scale was given")
        scale = 1.0 / length
        grad[centre_slice(b)] = -d / length**3
        grad[centre_slice(a)] = d / length**3
        return scale, unit, grad
    for v in metric.views:
        if v >= nv:
            raise InputError(f"metric scale refers to view {v}, but there are {nv} views")
    if metric.kind == "baseline":
        a, b = metric.views
        d = adj.centers_mm[b] - adj.centers_mm[a]
        length = float(np.linalg.norm(d))
        if length <= 1e-9 * max(np.ptp(adj.centers_mm), 1e-300):
            raise InputError(f"metric scale: images {names[a]} and {names[b]} share a projection centre, their "
                             "baseline cannot set the scale")
        scale = metric.value_mm / length
        grad[centre_slice(b)] = -metric.value_mm * d / length**3
        grad[centre_slice(a)] = metric.value_mm * d / length**3
        return scale, "mm", grad
    if adj.sphere is None:
        raise InputError("metric scale camera_distance needs the sphere of persp-caba or persp-caba-ldu")
    (i,) = metric.views
    d = adj.centers_mm[i] - adj.sphere[:3]
    length = float(np.linalg.norm(d))
    scale = metric.value_mm / length
    grad[centre_slice(i)] = -metric.value_mm * d / length**3
    grad[prob.n_global - 4:prob.n_global - 1] = metric.value_mm * d / length**3
    return scale, "mm", grad


#: The nested model each distortion model's fit also continues from (distortion in stages, kc1 first):
#: a full model started from the selection's coefficients can stall in the valley where radial
#: terms trade against relief; started from its smaller model's solution it does not (#23).
STAGE_BEFORE = {1: 2, 3: 4, 5: 1}
#: The model the start selection fits before its own (radial kc1 alone).
FIRST_STAGE_MODEL = 2


def _fit_models(obs, intrinsics, method, models, geometry, k_start, rho, max_iterations) -> dict:
    """Return {model: full adjustment} for ``models``, each from the selected start and, where
    ``STAGE_BEFORE`` names one, from its smaller model's solution (the missing coefficients from
    the start); the lower cost wins (the costs share one prior weight, so they compare)."""
    from retinalib.sfm.perspective import adjust_from

    done = {}

    def fit(m):
        if m in done:
            return done[m]
        fit_method = method if m is not None or method == "persp" else "persp-caba"
        runs = [adjust_from(obs, intrinsics, geometry, fit_method, m, rho, max_iterations, k_start=k_start,
                            depth=geometry.depth, sphere_start=geometry.sphere)]
        if m in STAGE_BEFORE:
            prev = fit(STAGE_BEFORE[m])
            k, kept = np.zeros(5) if k_start is None else np.array(k_start, float), list(model_indices(STAGE_BEFORE[m]))
            k[kept] = prev.distortion_k[kept]
            staged = dataclasses.replace(geometry, rotations=prev.rotations, centers=prev.centers_mm,
                                         points=prev.points)
            runs.append(adjust_from(obs, intrinsics, staged, fit_method, m, rho, max_iterations, k_start=k,
                                    depth=geometry.depth, sphere_start=prev.sphere))
        done[m] = min(runs, key=lambda r: r.cost_history[-1])
        done[m].method = method
        return done[m]

    return {m: fit(m) for m in models}


def _baseline_views(metric, roles, names):
    """Return (the metric scale with its baseline's views resolved, a finding or None).

    A baseline without views is taken on the identified stereo pair (the first, if there are
    several: the pupil shift is one per set); none identified is an input error. Named views that
    are not an identified pair get a warning (a distance between other images is not wrong, but
    rarely known).
    """
    from retinalib import reliability as rl

    if metric is None or metric.kind != "baseline":
        return metric, None
    pairs = roles["pair_views"]
    if not metric.views:
        if not pairs:
            ang = np.array(roles["spot_angle_deg"], float) + np.diag(np.full(len(names), np.inf))
            a, b = np.unravel_index(np.nanargmin(ang), ang.shape) if np.isfinite(ang).any() else (0, 1)
            raise InputError(f"the metric baseline needs a stereo pair, and no two images form one (the closest, "
                             f"{names[a]} and {names[b]}, look at retinal spots {ang[a, b]:.1f} deg apart); name the "
                             "baseline's images (--baseline-images)")
        return MetricScale.baseline(metric.value_mm, pairs[0]), None
    if tuple(sorted(metric.views)) in pairs:
        return metric, None
    a, b = metric.views
    angle = roles["spot_angle_deg"][a][b]
    found = "; ".join(" and ".join(p) for p in roles["stereo_pairs"]) or "none"
    return metric, rl.Finding("roles", f"the metric baseline's images {names[a]} and {names[b]} are not a stereo pair "
                                       f"(they look at retinal spots {angle:.1f} deg apart; stereo pairs found: "
                                       f"{found}): the radius in mm is right only if the baseline is the distance "
                                       "between these two images' projection centres", critical=False)


def lens_shift(adj) -> float:
    """Return the largest share of its distance from the principal point by which the fit's distortion
    moves a point it reprojects (0 without distortion); compared with ``MAX_LENS_DISTORTION``."""
    from retinalib.sfm.distortion import distort_normalised

    if not np.any(adj.distortion_k != 0.0):
        return 0.0
    prob = adj.problem
    _, uv = prob.predict(prob.pack(adj.rotations, adj.centers_mm, adj.distortion_k[prob.k_index], adj.sphere),
                         adj.points)
    uv = uv[prob.visible]
    r = np.linalg.norm(uv, axis=1)
    far = r > 0.1 * np.max(r)  # near the centre the ratio is 0/0
    moved = np.linalg.norm(distort_normalised(uv[far], adj.distortion_k) - uv[far], axis=1)
    return float(np.max(moved / r[far])) if far.any() else 0.0


def _fit_summary(adj) -> dict:
    """e2 (eq. 22) against the fit's own sphere, reprojection RMS and k of one candidate model (table II)."""
    if adj.sphere is None:
        fit = fit_sphere_reference(adj.points)
        center, radius = fit.center, fit.radius
    else:
        center, radius = adj.sphere[:3], float(adj.sphere[3])
    return {"e2": float(surface_error(adj.points, center, radius)), "reprojection_rms_px": adj.reprojection_rms_px,
            "distortion_k": [float(v) for v in adj.distortion_k]}


def reconstruct_curvature_perspective(observations_px, intrinsics, method: str = "persp-caba-ldu",
                                      distortion_model="auto", rho: float = PERSPECTIVE_DEFAULT_RHO, max_iterations: int = 1000,
                                      metric: MetricScale | None = None, view_names=None,
                                      focal_source: str = "given", assumptions=()) -> PerspectiveCurvatureResult:
    """Run the calibrated perspective pipeline (beyond the paper) from the data alone.

    ``observations_px`` (v, n, 2), NaN where a point is not seen (each point in >= 2 views,
    any number of views >= 2). Steps: remove the calibrated distortion if ``intrinsics``
    has one (``distortion_source: "calibration"``); a start from the data
    (:mod:`retinalib.sfm.initialization`) and its relief alternatives, each adjusted on up
    to ``MAX_SELECTION_POINTS`` points, the lowest cost kept; the full adjustment
    (:mod:`retinalib.sfm.perspective`) with the sphere prior and, for ``persp-caba-ldu``,
    the distortion model ``distortion_model`` (1..5, or ``"auto"``: no distortion and the
    five models of table I compared by BIC of the reprojection residuals; with a
    calibrated distortion ``"auto"`` estimates none). Lengths are in mm only with a
    ``metric`` scale; otherwise in units of the distance between the first two views'
    projection centres. ``reliable`` and ``warnings`` come from :mod:`retinalib.reliability`
    (``assumptions``: informational warnings to add, such as an assumed focal length).
    """
    from retinalib import reliability as rl
    from retinalib.sfm.perspective import MAX_LENS_DISTORTION, curvature_with_uncertainty
    from retinalib.sfm.roles import check_named_roles, identify_roles

    t0 = time.perf_counter()
    if method not in PERSPECTIVE_PIPELINE_METHODS:
        raise InputError(f"method must be one of {', '.join(PERSPECTIVE_PIPELINE_METHODS)}, got {method!r}")
    if distortion_model != "auto" and distortion_model not in (None, 1, 2, 3, 4, 5) \
            or isinstance(distortion_model, bool):
        raise InputError(f"distortion_model must be 1..5, 'auto' or None, got {distortion_model!r}")
    from retinalib import validation as check

    max_iterations = check.positive_int(max_iterations, "max_iterations")
    rho = check.non_negative_float(rho, "rho", maximum=1e6)
    obs = validate_tracks(check.as_real_array(observations_px, "observations_px", shape=(None, None, 2)), view_names)
    v = obs.shape[0]
    if metric is not None:
        if metric.views and max(metric.views) >= v:
            raise InputError(f"metric scale refers to view {max(metric.views)}, but there are {v} views")
        if metric.kind == "camera_distance" and method == "persp":
            raise InputError("metric scale camera_distance needs the globe's sphere: use persp-caba or persp-caba-ldu")
    names = [str(i) for i in range(v)] if view_names is None else [str(x) for x in view_names]
    distortion_source = "none"
    if intrinsics.has_distortion:
        obs = intrinsics.undistort_pixels(obs)
        distortion_source = "calibration"
    if method != "persp-caba-ldu":
        models = [None]
    elif distortion_model == "auto":
        models = [None] if distortion_source == "calibration" else list(AUTO_DISTORTION_MODELS)
    else:
        models = [distortion_model]
    if any(m is not None for m in models):
        distortion_source = "calibration + estimated" if distortion_source == "calibration" else "estimated"
    # Starts are compared with distortion when it is estimated: radial distortion can mimic a flatter
    # or deeper retina, so a comparison without it may prefer the wrong relief.
    estimated = [m for m in models if m is not None]
    select_model = None if not estimated else (SELECTION_MODEL if len(estimated) > 1 else estimated[0])
    geometry, start_info, hypotheses, best_hyp, k_start = _select_start(obs, intrinsics, method, rho, max_iterations,
                                                                        names, select_model)
    fits = _fit_models(obs, intrinsics, method, models, geometry, k_start, rho, max_iterations)
    selection = None
    shift = {m: lens_shift(f) for m, f in fits.items()}
    if len(models) > 1:
        # a lens no camera has (two views let distortion absorb the noise: kc2 = -2e5) is no candidate
        plausible = {m: f for m, f in fits.items() if shift[m] <= MAX_LENS_DISTORTION}
        best, selection = _select_by_bic({m: f.reprojection_rms_px for m, f in plausible.items()},
                                         2 * fits[models[0]].problem.n_observations)
        selection["per_model"] = {("none" if m is None else str(m)): {**_fit_summary(f), "lens_shift": shift[m],
                                                                      "plausible": m in plausible}
                                  for m, f in fits.items()}
        adj = fits[best]
    else:
        adj = fits[models[0]]
    lens_finding = None if shift[adj.distortion_model] <= MAX_LENS_DISTORTION else rl.Finding(
        "lens", f"the estimated distortion moves image points by up to {100 * shift[adj.distortion_model]:.0f} % of "
                f"their distance from the principal point (a fundus camera's lens: a few per cent): the distortion "
                "model fits the noise, not a lens (too few views?); try --distortion-model none")
    if adj.distortion_model is None and distortion_source == "estimated":
        distortion_source = "none (no distortion model fitted better by BIC)"
    info = curvature_with_uncertainty(adj)
    e2 = surface_error(adj.points, info["center"], info["radius"])
    roles = identify_roles(adj.rotations, adj.centers_mm, info["center"], info["radius"], names)
    metric, role_finding = _baseline_views(metric, roles, names)
    named = check_named_roles(roles, names)
    unit_views = (0, 1)
    scale, unit, grad = _length_scale(adj, metric, names, unit_views)
    radius_sigma = None
    if adj.sphere is not None:
        cov = adj.global_covariance()
        g_r = grad * float(adj.sphere[3])
        g_r[adj.problem.n_global - 1] += scale
        radius_sigma = float(np.sqrt(max(g_r @ cov @ g_r, 0.0)))
    # reliability
    pred, _ = adj.problem.predict(adj.problem.pack(adj.rotations, adj.centers_mm, adj.distortion_k[adj.problem.k_index],
                                                   adj.sphere), adj.points)
    structure = rl.residual_structure(obs, pred - adj.problem.obs, adj.problem.visible)
    sigma_l = None if info["sigma_deg"] is None else info["sigma_deg"]["largest_chord"]
    best_hyp = {**best_hyp}
    findings = [rl.check_convergence(adj.converged, adj.status, adj.iterations),
                rl.check_residual_structure(structure),
                rl.check_curvature_range(info["curvature"].largest_deg),
                rl.check_interval(info["curvature"].largest_deg, sigma_l, adj.residual_sigma_px),
                rl.check_competing_minima(hypotheses, best_hyp, best_hyp.get("sigma_deg"), adj.residual_sigma_px),
                rl.check_surface_side(adj.points, info["center"], adj.rotations[0], adj.centers_mm[0]),
                rl.check_radius_sigma(scale * info["radius"], radius_sigma),
                rl.check_duplicate_views(adj.rotations, adj.centers_mm, names),
                rl.check_prior_weight(rho) if method != "persp" else None,
                rl.check_principal_point(obs, intrinsics.principal_px, intrinsics.image_size),
                rl.check_eye_size(scale * info["radius"]) if metric is not None else None, role_finding,
                lens_finding]
    findings += [rl.Finding("assumption", a, critical=False) for a in assumptions]
    findings.append(None if named is None else rl.Finding("roles", named, critical=False))
    reliable, warnings_ = rl.summarise(findings)
    start_info["residual_structure"] = structure
    return PerspectiveCurvatureResult(adj, info, e2, tuple(intrinsics.image_size), float(rho),
                                      time.perf_counter() - t0, unit, scale, metric is not None, start_info,
                                      distortion_source, focal_source, radius_sigma, selection, reliable, warnings_,
                                      roles=roles)


#: Offsets of log f at which the reconstruction is repeated when the focal length is not known
#: (f from 0.74 to 1.35 times the prior's).
FOCAL_PROFILE_STEPS = (-0.3, -0.15, 0.0, 0.15, 0.3)
#: Standard deviation of log f of a focal length taken from a field angle over an aperture (or the
#: image width): cameras and their stated fields differ by ~10-25 %.
FOCAL_PRIOR_SIGMA = 0.15
#: Fits the search for the profile's minimum may spend (bounded Brent, about the parabola's minimum).
FOCAL_SEARCH_FITS = 5
#: The least standard deviation of log f stated: the profile's own resolution. Noise-free data under
#: strong distortion put the estimate up to 3 % off (each focal length's fit stalls in the kc2-kc3
#: valley at 1e-4 px, which decides a profile of exact data); at ~60 deg per unit of log f, 2 % is
#: 1.2 deg of curvature.
FOCAL_RESOLUTION = 0.02


@dataclass(frozen=True)
class FocalPrior:
    """A focal length nobody measured: ``focal_px`` from a field angle over a length in the image,
    with a standard deviation ``sigma_log`` of log f; ``principal_px`` (x, y); ``source`` says where
    they came from (for ``result.json`` and the warning that names the assumption)."""

    focal_px: float
    principal_px: tuple[float, float]
    source: str
    sigma_log: float = FOCAL_PRIOR_SIGMA

    @classmethod
    def from_field(cls, field_deg: float, length_px: float, principal_px, source: str) -> "FocalPrior":
        """Return the prior of a camera whose field ``field_deg`` spans ``length_px`` (an aperture's diameter)."""
        from retinalib import validation as check
        from retinalib.sfm.distortion import focal_px_of_field

        field_deg = check.positive_float(field_deg, "field_deg")
        if not field_deg < 180.0:
            raise InputError(f"field_deg must be between 0 and 180 degrees, got {field_deg!r}")
        length_px = check.positive_float(length_px, "length_px")
        return cls(focal_px_of_field(length_px, field_deg), tuple(float(v) for v in principal_px), source)


def _profile_fit(x, y):
    """Return the coefficients (a, b, c) of the least-squares parabola a x^2 + b x + c through (x, y)."""
    coef = np.polynomial.Polynomial.fit(np.asarray(x, float), np.asarray(y, float), 2).convert().coef
    coef = np.concatenate([coef, np.zeros(3 - len(coef))])  # convert() drops zero leading terms
    return coef[2], coef[1], coef[0]


def reconstruct_curvature_focal_unknown(observations_px, prior: FocalPrior, image_size, view_names=None,
                                        assumptions=(), **kwargs) -> PerspectiveCurvatureResult:
    """Run :func:`reconstruct_curvature_perspective` with the focal length estimated from the data.

    Curvature depends on f strongly (on the independent generator about -60 deg per unit of log f:
    a focal length 25 % short reads 70 deg for 52), and the images constrain f only weakly (the
    reprojection cost rises by 10-60 sigma^2 over +-25 %). So f is profiled: the reconstruction is
    repeated at ``FOCAL_PROFILE_STEPS`` around the prior, each fit's reprojection chi^2 (against the
    residual variance of the best) plus the prior's (log f / sigma_log)^2 is fitted by a parabola,
    whose minimum is f and whose curvature its standard deviation; the final fit is at that f. The
    interval of every curvature and of the radius then carries the focal length's share:
    sigma^2 = sigma_fit^2 + (d value / d log f)^2 sigma_log f^2, the slope from the profile's fits.
    The principal point is the prior's (an aperture's centre is known to a pixel or so).
    ``result.focal_estimate`` records f, its sigma, the prior and the profile.
    """
    from retinalib import reliability as rl
    from retinalib import validation as check
    from retinalib.sfm.perspective import Intrinsics

    if not isinstance(prior, FocalPrior):
        raise InputError(f"prior must be a FocalPrior, got {type(prior).__name__}")
    fitted = {}  # log-f offset -> reconstruction: the final fit is one the search already made

    def run(step):
        if step not in fitted:
            intr = Intrinsics(prior.focal_px * float(np.exp(step)), prior.principal_px, image_size)
            fitted[step] = reconstruct_curvature_perspective(observations_px, intr, view_names=view_names,
                                                             focal_source="profile", **kwargs)
        return fitted[step]

    # the data's own faults first, once (not as five failed profile fits)
    validate_tracks(check.as_real_array(observations_px, "observations_px", shape=(None, None, 2)), view_names)
    runs, failures = [], []
    for step in FOCAL_PROFILE_STEPS:
        try:
            runs.append((step, run(step)))
        except InputError as exc:
            failures.append(exc)
    if len(runs) < 3:
        if len(failures) == len(FOCAL_PROFILE_STEPS):
            raise failures[len(failures) // 2]  # every focal length fails: the prior's own error says why
        raise InputError("the focal length cannot be estimated: fewer than three of the profile's focal lengths "
                         f"({prior.focal_px:.0f} px x exp({FOCAL_PROFILE_STEPS})) gave a reconstruction ({failures[0]});"
                         " give --focal-px or --calibration")

    steps = np.array([s for s, _ in runs])
    sse = np.array([r.adjustment.reprojection_rms_px ** 2 * r.adjustment.problem.n_observations for _, r in runs])
    var = max(runs[int(np.argmin(sse))][1].adjustment.residual_sigma_px ** 2, 1e-12)
    coarse_objective = sse / var + (steps / prior.sigma_log) ** 2
    lowest = int(np.argmin(coarse_objective))
    start = min(max(lowest - 1, 0), len(steps) - 3)  # the lowest and its neighbours: a failed distant
    near = np.arange(start, start + 3)  # fit would spoil a parabola through all of them
    a, b, _ = _profile_fit(steps[near], coarse_objective[near])
    findings = []
    lo, hi = steps.min(), steps.max()
    if a <= 0 and 0 < lowest < len(steps) - 1:  # no bowl: keep the prior
        step_hat, sigma_step = 0.0, prior.sigma_log
        findings.append(rl.Finding("focal", "the focal length profile has no minimum: the prior's focal length is "
                                   "kept and the interval carries its full uncertainty", critical=True))
    else:
        step_hat = -b / (2 * a) if a > 0 else steps[lowest]
        sigma_step = float(np.sqrt(1.0 / a)) if a > 0 else prior.sigma_log
        if not lo < step_hat < hi:
            findings.append(rl.Finding("focal", f"the images prefer a focal length {np.exp(step_hat):.2f} times "
                                       f"the assumed {prior.focal_px:.0f} px ({prior.source}), outside the profile "
                                       f"({np.exp(lo):.2f}-{np.exp(hi):.2f}): the field or the aperture is wrong; "
                                       "give --focal-px, --field-deg or --calibration", critical=True))
            step_hat = float(np.clip(step_hat, lo, hi))
        else:  # the parabola's minimum is biased where the profile is not one: Brent's search near it
            from scipy.optimize import minimize_scalar

            def objective(step):
                try:
                    r = run(float(step))
                except InputError:
                    return np.inf
                return r.adjustment.reprojection_rms_px ** 2 * r.adjustment.problem.n_observations / var \
                    + (step / prior.sigma_log) ** 2

            half = float(np.clip(2 * sigma_step, FOCAL_RESOLUTION, 0.15))
            best = minimize_scalar(objective, bounds=(max(lo, step_hat - half), min(hi, step_hat + half)),
                                   method="bounded", options={"xatol": FOCAL_RESOLUTION / 2,
                                                              "maxiter": FOCAL_SEARCH_FITS})
            if np.isfinite(best.fun):
                step_hat = float(best.x)
    sigma_step = max(sigma_step, FOCAL_RESOLUTION)
    focal_hat = prior.focal_px * float(np.exp(step_hat))
    result = run(float(step_hat))
    result.focal_source = "estimated"

    def slope(values):  # d value / d log f at the estimate: the profile's two fits either side of it
        j = int(np.clip(np.searchsorted(steps, step_hat) - 1, 0, len(steps) - 2))
        return float((values[j + 1] - values[j]) / (steps[j + 1] - steps[j]))

    info = result.curvature_info
    slopes = {}
    if info["sigma_deg"] is not None:
        sig = {}
        for key in info["sigma_deg"]:
            slopes[key] = slope([r.curvature.as_dict()[key] for _, r in runs])
            sig[key] = float(np.hypot(info["sigma_deg"][key], slopes[key] * sigma_step))
        info["sigma_deg"] = sig
    if result.radius_sigma is not None:
        slopes["radius"] = slope([r.radius for _, r in runs])
        result.radius_sigma = float(np.hypot(result.radius_sigma, slopes["radius"] * sigma_step))
    sigma_l = None if info["sigma_deg"] is None else info["sigma_deg"]["largest_chord"]
    findings += [rl.check_interval(info["curvature"].largest_deg, sigma_l, result.adjustment.residual_sigma_px),
                 rl.check_radius_sigma(result.radius, result.radius_sigma)]
    findings += [rl.Finding("assumption", a, critical=False) for a in assumptions]
    findings.append(rl.Finding("assumption", f"no focal length given: f = {focal_hat:.0f} +- "
                               f"{focal_hat * sigma_step:.0f} px estimated from the images with a prior of "
                               f"{prior.focal_px:.0f} px +- {100 * prior.sigma_log:.0f} % ({prior.source}); the "
                               "interval includes it; give --focal-px or --calibration to replace it", critical=False))
    ok, extra = rl.summarise(findings)
    result.reliable = result.reliable and ok
    result.warnings = list(result.warnings) + [w for w in extra if w not in result.warnings]
    result.focal_estimate = {
        "focal_px": focal_hat, "sigma_px": focal_hat * sigma_step, "sigma_log": sigma_step,
        "prior_px": prior.focal_px, "prior_sigma_log": prior.sigma_log, "source": prior.source,
        "principal_px": list(prior.principal_px), "slopes_per_log_focal": slopes,
        "profile": [{"focal_px": prior.focal_px * float(np.exp(s)), "objective": float(o),
                     "curvature_deg": float(r.curvature.largest_deg), "reprojection_rms_px": r.adjustment.reprojection_rms_px}
                    for (s, r), o in zip(runs, coarse_objective)]}
    return result
