"""Notebook 04's analysis of one rendered ETDRS set: table III row, table II rows, fig. 9 inputs.

A rendered eye (:mod:`retinalib.synthetic.fundus`) goes through the steps a user's four images
go through: bifurcation correspondences from the images, the perspective reconstruction
(persp-caba-ldu, the renderer's focal length as the calibration, the F1A-F1B baseline as
the metric input) and the paper's affine CABA / CABA-LDU with each distortion model of
table I. The renderer's geometry is used only for the truth columns, never by an estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinalib.curvature.affine_route import compare_distortion_models
from retinalib.curvature.chords import curvature
from retinalib.curvature.imaging.correspondences import Correspondences, find_correspondences
from retinalib.curvature.perspective.adjustment import Intrinsics
from retinalib.curvature.perspective_route import reconstruct_curvature_perspective
from retinalib.curvature.result import MetricScale, PerspectiveCurvatureResult
from retinalib.curvature.texture import EstimatedView, angle_deg
from retinalib.geometry.distortion import smallest_model_containing
from retinalib.geometry.quadric import fit_sphere_reference
from retinalib.synthetic.fundus import EyeModel, FundusEye, landmarks, make_fundus_eye, texture_to_surface

#: How a run whose Euclidean upgrade flattened the depth axis appears in a table (never as 0.0).
COLLAPSED = "collapsed"
VIEW_NAMES = ("F1A", "F1B", "F2A", "F2B")


@dataclass
class RenderedEyeAnalysis:
    """Everything notebook 04 shows of one rendered eye."""

    name: str
    fundus: FundusEye
    images: list
    correspondences: Correspondences
    intrinsics: Intrinsics
    perspective: PerspectiveCurvatureResult
    landmarks_estimated: np.ndarray  # (2, 3) fovea, disc on the estimated sphere (mm)
    table3_row: dict
    table2_rows: list
    accuracy_row: dict


def _model_label(model) -> str:
    return "CABA" if model is None else f"LDU({model})"


def _affine_value(row: dict, key: str):
    return COLLAPSED if row["collapsed"] else row[key]


def analyse_rendered_eye(name: str, eye: EyeModel, distortion_k, image_size_px: int, seed: int) -> RenderedEyeAnalysis:
    """Render eye ``name`` (views drawn with seeds ``seed`` .. ``seed + 3``) and reconstruct it.

    Truth: the curvature (eq. 23) of the sphere fitted to the true surface points under the
    bifurcations, by the same chord rule as the estimates, and the fovea-disc angle at that
    sphere's centre (the estimate's angle is at the estimated sphere's centre; for an
    ellipsoidal eye the angle at the globe's own centre is also given, a different quantity).
    The fovea and disc are located once in the photograph; their view-0 pixels are traced
    from the *estimated* pose and distortion onto the estimated sphere.
    """
    fe = make_fundus_eye(eye, distortion_k, image_size=(image_size_px, image_size_px))
    images = [fe.render(v, np.random.default_rng(seed + v)) for v in range(4)]
    corr = find_correspondences(images)
    truth3d = fe.surface_points(0, corr.points_px[0])
    err = np.concatenate([np.linalg.norm(corr.points_px[v] - fe.project(v, truth3d), axis=1) for v in range(1, 4)])
    fit_t = fit_sphere_reference(truth3d)
    true_c = curvature(truth3d, fit_t.center, fit_t.radius, horizontal_hint=fe.cameras[0].rotation[0])
    lm = landmarks(fe.texture)
    lm3d = texture_to_surface(fe, np.stack([lm["fovea"], lm["disc"]]))
    intr = Intrinsics.centred(fe.config.focal_px, fe.config.image_size_px)
    baseline_mm = float(np.linalg.norm(fe.cameras[1].center_mm - fe.cameras[0].center_mm))
    persp = reconstruct_curvature_perspective(corr.points_px, intr, "persp-caba-ldu", view_names=list(VIEW_NAMES),
                                              metric=MetricScale.baseline(baseline_mm, (0, 1)))
    est_lm = EstimatedView.of(persp, 0, intr).on_sphere(fe.project(0, lm3d), persp.center, persp.radius)
    table2 = compare_distortion_models(corr.points_px, fe.config.image_size_px, distortion_scale_px=fe.config.focal_px)
    affine = min(table2[1:], key=lambda r: r["bic"])  # CABA-LDU with the BIC-selected model, as "auto" does
    row = {"eye": name, "semi_axes_mm": list(eye.semi_axes_mm), "true_distortion": _model_label(
               smallest_model_containing(distortion_k)),
           "true_vertical_deg": true_c.vertical_deg, "true_horizontal_deg": true_c.horizontal_deg,
           "persp_vertical_deg": persp.curvature.vertical_deg, "persp_horizontal_deg": persp.curvature.horizontal_deg,
           "persp_sigma_vertical_deg": persp.curvature_info["sigma_deg"]["vertical"],
           "persp_reliable": bool(persp.reliable), "persp_distortion_model": _model_label(
               persp.adjustment.distortion_model),
           "affine_model": affine["model"], "affine_vertical_deg": _affine_value(affine, "vertical_deg"),
           "affine_horizontal_deg": _affine_value(affine, "horizontal_deg"),
           "true_fovea_disc_deg": angle_deg(lm3d[0], lm3d[1], fit_t.center),
           "true_fovea_disc_at_globe_centre_deg": angle_deg(lm3d[0], lm3d[1], np.zeros(3)),
           "persp_fovea_disc_deg": angle_deg(est_lm[0], est_lm[1], persp.center),
           "true_radius_mm": float(fit_t.radius), "persp_radius_mm": float(persp.radius),
           "persp_radius_sigma_mm": persp.radius_sigma, "n_correspondences": int(corr.points_px.shape[1])}
    accuracy = {"eye": name, "n_correspondences": int(corr.points_px.shape[1]), "median_error_px": float(np.median(err)),
                "p95_error_px": float(np.percentile(err, 95))}
    t2 = [{"eye": name, "true_model": row["true_distortion"], "method": "affine", **r} for r in table2]
    t2 += perspective_model_rows(persp, name, row["true_distortion"])
    return RenderedEyeAnalysis(name, fe, images, corr, intr, persp, est_lm, row, t2, accuracy)


def perspective_model_rows(result: PerspectiveCurvatureResult, eye: str, true_model: str) -> list[dict]:
    """Return table II rows (persp-caba and the five LDU models) from a persp-caba-ldu "auto" result.

    The "auto" run already fitted every model from one start and kept each one's e2 (eq. 22),
    reprojection RMS and k beside its BIC (``model_selection``): no fit is repeated here.
    """
    sel = result.model_selection
    if not sel or "per_model" not in sel:
        raise ValueError("the result has no per-model fits: run persp-caba-ldu with distortion_model='auto'")
    return [{"eye": eye, "true_model": true_model, "method": "perspective",
             "model": _model_label(None if key == "none" else int(key)), "e2": fit["e2"], "bic": sel["scores"][key],
             "reprojection_rms_px": fit["reprojection_rms_px"], "distortion_k": fit["distortion_k"],
             "vertical_deg": None, "horizontal_deg": None, "collapsed": False}
            for key, fit in sel["per_model"].items()]


def model_selection_rows(table2_rows: list[dict]) -> list[dict]:
    """Return per eye and method the model e2 selects (the paper's rule), the one BIC selects, and the true one.

    Collapsed fits are not candidates for e2 (their e2 measures a flattened reconstruction).

    >>> rows = [{"eye": "a", "method": "affine", "true_model": "CABA", "model": m, "e2": e, "bic": b, "collapsed": c}
    ...         for m, e, b, c in (("CABA", 2e-3, 10.0, False), ("LDU(2)", 1e-3, 12.0, False), ("LDU(5)", 0.0, 9.0, True))]
    >>> model_selection_rows(rows)[0]["selected_by_e2"], model_selection_rows(rows)[0]["selected_by_bic"]
    ('LDU(2)', 'LDU(5)')
    """
    out = []
    for eye, method in dict.fromkeys((r["eye"], r["method"]) for r in table2_rows):
        rows = [r for r in table2_rows if r["eye"] == eye and r["method"] == method]
        usable = [r for r in rows if not r["collapsed"]]
        by_e2 = min(usable, key=lambda r: r["e2"])["model"] if usable else COLLAPSED
        by_bic = min(rows, key=lambda r: r["bic"])["model"]
        true = rows[0]["true_model"]
        out.append({"eye": eye, "method": method, "true_model": true, "selected_by_e2": by_e2,
                    "selected_by_bic": by_bic, "e2_right": by_e2 == true, "bic_right": by_bic == true,
                    "n_collapsed": sum(r["collapsed"] for r in rows)})
    return out
