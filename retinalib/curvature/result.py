"""The one result contract of every curvature route, and the metric scale a result may carry."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from retinalib._version import __version__
from retinalib.curvature.affine.bundle import BundleResult
from retinalib.curvature.affine.upgrade import UpgradeReport
from retinalib.curvature.chords import Curvature
from retinalib.errors import InputError
from retinalib.findings import Verdict
from retinalib.geometry.quadric import SphereFit

AFFINE_UNIT = "image-0 pixels (an affine reconstruction has no absolute scale)"


class ResultContract:
    """One ``result.json`` contract for every method: :meth:`as_dict` from the fields of :meth:`contract`.

    Keys (units in the names; a length is in ``length_unit``, and ``radius_mm``,
    ``radius_sigma_mm`` and ``center_mm`` exist only when a metric scale was given):
    ``retinalib_version, method, distortion_model, distortion_source, distortion_k, rho,
    image_size, n_views, n_points, n_observations, length_unit, radius, radius_sigma,
    center, curvature_deg {vertical, horizontal, largest_chord}, curvature_sigma_deg,
    curvature_interval95_deg, eye_optics, surface_error, reprojection_rms_px, residual_sigma_px,
    converged, iterations, status, reliable, warnings, findings, retinal_shape, details``:
    ``findings`` lists the checks behind the warnings as ``{check, critical, message}`` (``check`` a
    stable id); ``eye_optics`` the bias the eye's optics were measured to give at the camera's field and the
    interval it implies (:mod:`retinalib.curvature.eye_optics`; set by the request layer, ``curvature`` and
    ``curvature-images``, for images from an eye; null for rendered images and from the estimators called directly);
    ``retinal_shape`` the sphere or conicoid of revolution fitted to the points
    (:mod:`retinalib.curvature.shape`; null when they cannot carry one); ``details`` holds
    method-specific diagnostics. Run times are not part of it (``runtime_s`` is an attribute), so the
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
        out["eye_optics"] = self.eye_optics
        out.update(c)
        out["retinal_shape"] = self.retinal_shape
        out["details"] = details
        return out

    @property
    def retinal_shape(self) -> dict | None:
        """Sphere or conicoid of revolution fitted to :attr:`points` (:mod:`retinalib.curvature.shape`);
        computed once, on first use."""
        if "_retinal_shape" not in self.__dict__:
            from retinalib.curvature.methods import parse_method
            from retinalib.curvature.shape import retinal_shape

            c = self.contract()
            method = parse_method(c["method"])
            self.__dict__["_retinal_shape"] = retinal_shape(self.points, bool(c["metric"]), method.prior,
                                                            method.perspective, self._point_variance())
        return self.__dict__["_retinal_shape"]

    def _point_variance(self):
        """The variance of a scalar function of :attr:`points` from its gradient, or None where the route
        has no covariance of its points (see :func:`retinalib.curvature.shape.retinal_shape`)."""
        return None

    def image_rms_px(self) -> list[float] | None:
        """The reprojection RMS of each image (px), in the images' order; None where the route keeps no
        per-image residuals (the affine ones)."""
        return None


@dataclass
class CurvatureResult(ResultContract, Verdict):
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
    residual_sigma_px: float = float("nan")
    findings: tuple = ()  # the checks (retinalib.findings.Finding): ``reliable`` and ``warnings`` derive from them
    eye_optics: dict | None = None  # the optics bias named (retinalib.curvature.eye_optics.eye_optics_report)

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
            "findings": [f.as_dict() for f in self.findings],
            "details": {
                "w_singular_value_ratio_4_to_3": float(sv[3] / sv[2]) if len(sv) > 3 else 0.0,
                "upgrade": self.upgrade.as_dict(),
                "cost_history": [] if b is None else b.cost_history,
                **{k: val for k, val in self.extra.items() if k != "reprojection_rms_px"},
            },
        }


@dataclass(frozen=True)
class MetricScale:
    """One metric length that fixes the scale of a perspective reconstruction (fundus images have none).

    ``baseline``: the distance in mm between the projection centres of views ``views[0]``
    and ``views[1]`` (e.g. the pupil shift between the two images of a stereo pair); with
    ``views=()`` the stereo pair the reconstruction identifies (:mod:`retinalib.curvature.roles`).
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
class PerspectiveCurvatureResult(ResultContract, Verdict):
    """Result of the calibrated perspective pipeline; :meth:`as_dict` follows the ``result.json`` contract."""

    adjustment: object  # retinalib.curvature.perspective.adjustment.PerspectiveResult (solution in start units)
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
    focal_source: str  # where f came from: 'given' (a library call), 'calibration', 'focal_px option',
    #                    'sidecar focal_px', 'estimated' (from a FocalPrior) or 'profile'
    radius_sigma: float | None
    model_selection: dict | None = None
    focal_estimate: dict | None = None  # the focal length taken from the images (see FocalPrior)
    roles: dict | None = None  # stereo pairs and fields identified from the geometry (curvature.roles)
    findings: tuple = ()  # the checks (retinalib.findings.Finding): ``reliable`` and ``warnings`` derive from them
    eye_optics: dict | None = None  # the optics bias named (retinalib.curvature.eye_optics.eye_optics_report)

    @property
    def points(self) -> np.ndarray:
        """Return the reconstruction (n, 3) in ``length_unit`` (mm with a metric scale)."""
        return self.adjustment.points * self.length_scale

    def image_rms_px(self) -> list[float]:
        """The reprojection RMS of each image (px) at the solution, over the points it sees."""
        prob = self.adjustment.problem
        r2 = ((self.adjustment.predicted_px() - prob.obs) ** 2).sum(axis=2)
        return [float(np.sqrt(r2[i][prob.visible[i]].mean())) if prob.visible[i].any() else float("nan")
                for i in range(r2.shape[0])]

    def _point_variance(self):
        # a gradient wrt the points in length_unit is length_scale times smaller than wrt the solution's
        return lambda gradient: self.adjustment.variance_of_point_function(np.asarray(gradient) * self.length_scale)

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
            "findings": [f.as_dict() for f in self.findings],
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
