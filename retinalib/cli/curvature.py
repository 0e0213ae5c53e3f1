"""The curvature and curvature-images commands: options in, a request out, results written as one set."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from retinalib.cli.common import (
    _distortion_model,
    _output_options,
    _plain_float,
    _positive_float,
    _preview_option,
    _Progress,
    _refuse_inputs_as_outputs,
    _rho,
    _say,
    _verdict_exit,
)
from retinalib.curvature.methods import AFFINE_METHODS, PERSPECTIVE_METHODS
from retinalib.io.files import (
    check_output_folder,
    format_rows,
    to_jsonable,
    write_outputs,
)


def _curvature_options(c) -> None:
    """Add the options shared by ``curvature`` and ``curvature-images``."""
    c.add_argument("--method", choices=AFFINE_METHODS + PERSPECTIVE_METHODS, default=None,
                   help="calibrated perspective (default persp-caba-ldu): persp, persp-caba, persp-caba-ldu; "
                        "affine (the paper's; fails on real fundus geometry): none (factorization only), aba, "
                        "caba, caba-ldu")
    c.add_argument("--distortion-model", type=_distortion_model, default=None, metavar="1..5|auto",
                   help="LDU model of table I, or auto (lowest BIC, no distortion included); default auto for "
                        "persp-caba-ldu (none to estimate with --calibration), 2 for caba-ldu (the paper's)")
    c.add_argument("--calibration", default=None,
                   help="calibration JSON from `retinalib calibrate` (camera_matrix, dist_coeffs, image_size; or "
                        "focal_px + principal_px): its distortion is removed before the adjustment")
    c.add_argument("--focal-px", type=_plain_float, default=None,
                   help="focal length in pixels, principal point at the image centre (default: the CSV sidecar's "
                        "focal_px, else estimated from the images with a prior from --field-deg, and said so)")
    c.add_argument("--field-deg", type=_plain_float, default=None,
                   help="without a focal length: the camera's field of view in degrees across the aperture's "
                        "diameter (found in the images, or the sidecar's aperture), else across the image width; "
                        "the prior of the focal length the adjustment estimates (1 to 170; default 30, the ETDRS "
                        "field)")
    c.add_argument("--baseline-mm", type=_plain_float, default=None,
                   help="metric scale: distance in mm between the projection centres of two images (default the "
                        "stereo pair identified from the geometry; see --baseline-images); without a metric input "
                        "lengths are relative")
    c.add_argument("--baseline-images", nargs=2, default=None, metavar=("ID_A", "ID_B"),
                   help="the two images of --baseline-mm (image ids of the CSV, or F1A..F2B)")
    c.add_argument("--camera-distance-mm", type=_plain_float, default=None,
                   help="metric scale: distance in mm from the first image's projection centre (nodal point) to "
                        "the globe centre")
    c.add_argument("--rho", type=_rho, default=None,
                   help="weight of the sphere / ellipsoid prior, 0 to 1e6, dimensionless (1: a prior residual "
                        "weighs like one pixel; default 10 for the affine methods, from notebook 02's sweep, "
                        "and 1 for the persp methods)")
    c.add_argument("--optics", choices=("eye", "pinhole"), default=None,
                   help="eye (default, or the CSV sidecar's optics): the images came through an eye's cornea and "
                        "lens, whose bias on the curvature (measured through a ray-traced schematic eye, notebook "
                        "08) no check can see: the result names it (result.json's eye_optics, a warning); pinhole: "
                        "images rendered without an eye's optics (synth and synth-fundus's default), nothing to name")
    _preview_option(c, "preview.png (points and sphere from the front and the side, residuals per image)")
    c.add_argument("--sphere-weight", type=_positive_float, default=0.0,
                   help="affine only: weight of the sphere constraint in the Euclidean upgrade, dimensionless "
                        "(default 0: eq. 16)")
    _output_options(c)


CURVATURE_OUTPUTS = ("result.json", "points.csv", "timings.json", "preview.png")


IMAGE_OUTPUTS = ("correspondences.csv", "overlay.png") + CURVATURE_OUTPUTS


#: What an earlier run may have left in --out (timing.json: the name before timings.json). ``curvature`` never
#: claims correspondences.csv or overlay.png: its own input may be a correspondences.csv in that folder.
EARLIER_CURVATURE_OUTPUTS = CURVATURE_OUTPUTS + ("timing.json",)


EARLIER_IMAGE_OUTPUTS = IMAGE_OUTPUTS + ("timing.json",)


def _run_curvature(args) -> int:
    progress = _Progress(args.quiet)
    check_output_folder(args.out, CURVATURE_OUTPUTS, overwrite=args.overwrite, earlier=EARLIER_CURVATURE_OUTPUTS)
    _refuse_inputs_as_outputs([Path(args.out) / n for n in EARLIER_CURVATURE_OUTPUTS],
                              [args.correspondences, Path(args.correspondences).with_suffix(".json"), args.calibration])
    from retinalib.curvature.request import CurvatureOptions, curvature_from_csv  # the solvers: after parsing

    result, table = curvature_from_csv(args.correspondences, CurvatureOptions.from_namespace(args), progress)
    text = _result_text(result, {"source": str(args.correspondences), "image_ids": table.image_ids,
                                 "point_ids": table.point_ids})
    d = json.loads(text)
    files = {"result.json": text, "points.csv": _points_csv(result), "timings.json": _timing_text(result),
             **_preview(args, result, d, table.image_ids)}
    write_outputs(args.out, files, earlier=EARLIER_CURVATURE_OUTPUTS)
    _say(args, _curvature_summary(d, args.out, list(files)), text)
    return _finish(result)


def _preview(args, result, d: dict, image_ids) -> dict:
    """``{"preview.png": bytes}`` (:func:`retinalib.viz.previews.curvature_preview`) of ``result`` and its
    ``result.json`` ``d``, or nothing with --no-preview."""
    if args.no_preview:
        return {}
    from retinalib.viz.previews import curvature_preview

    curv = d["curvature_deg"]["largest_chord"]
    interval = (d.get("curvature_interval95_deg") or {}).get("largest_chord")
    title = "curvature undefined" if curv is None else f"curvature {curv:.3g} deg over the largest chord" + (
        "" if not interval or None in interval else f" (95 %: {interval[0]:.3g}-{interval[1]:.3g})")
    rms = result.image_rms_px()
    return {"preview.png": curvature_preview(result.points, d["center"], d["radius"], f"{title}; {d['method']}",
                                             bool(result.reliable), d["length_unit"],
                                             None if rms is None else dict(zip(image_ids, rms, strict=True)))}


def _number_with_sigma(value, sigma, digits: int = 3) -> str:
    if value is None:
        return "undefined"
    if sigma is None or not np.isfinite(sigma):
        return f"{value:.{digits}g}"
    return f"{value:.{digits}g} ± {sigma:.2g}"


def _curvature_summary(d: dict, out, names) -> str:
    """Two lines: the curvature with its uncertainty (and the radius with its unit), then what was written."""
    curv = d["curvature_deg"]["largest_chord"]
    sigma = (d.get("curvature_sigma_deg") or {}).get("largest_chord")
    if d.get("radius_mm") is not None:
        radius = f"radius {_number_with_sigma(d['radius_mm'], d.get('radius_sigma_mm'))} mm"
    else:
        radius = f"radius {_number_with_sigma(d['radius'], d.get('radius_sigma'))} {d['length_unit']}"
    model = d.get("distortion_model")
    distortion = "no distortion" if model is None else f"distortion LDU({model})"
    verdict = "reliable" if d.get("reliable") else "UNRELIABLE (see the warnings)"
    curv_text = "undefined" if curv is None else f"{_number_with_sigma(curv, sigma)} deg"
    optics = d.get("eye_optics")
    if optics is not None and optics.get("largest_chord_interval_with_optics_deg") is not None:
        a, b = optics["largest_chord_interval_with_optics_deg"]
        curv_text += f" ({a:.3g}-{b:.3g} deg with the eye's optics)"
    return (f"curvature {curv_text} over the largest chord, {radius}; {d['method']}, {distortion}, "
            f"RMS {d['reprojection_rms_px']:.3g} px over {d['n_points']} points in {d['n_views']} images: {verdict}\n"
            f"wrote {', '.join(str(Path(out) / n) for n in names)}")


def _finish(result) -> int:
    """Print the result's warnings (assumptions included) on stderr; return 3 if it is unreliable, else 0."""
    return _verdict_exit(result.reliable, result.warnings, "the result is flagged unreliable", "outputs written")


def _result_text(result, extra: dict) -> str:
    return json.dumps(to_jsonable({**result.as_dict(), **extra}), indent=2) + "\n"


def _timing_text(result) -> str:
    """``timings.json``: kept apart from ``result.json`` so that the result is byte-identical across runs."""
    return json.dumps({"runtime_s": result.runtime_s}, indent=2) + "\n"


def _points_csv(result) -> str:
    return format_rows(["X", "Y", "Z"], [tuple(p) for p in result.points])


def _run_curvature_images(args) -> int:
    progress = _Progress(args.quiet)
    check_output_folder(args.out, IMAGE_OUTPUTS, overwrite=args.overwrite, earlier=EARLIER_IMAGE_OUTPUTS)
    _refuse_inputs_as_outputs([Path(args.out) / n for n in EARLIER_IMAGE_OUTPUTS], [*args.images, args.calibration])
    from retinalib.curvature.request import CurvatureOptions, curvature_from_images

    result, corr, images, ids, names = curvature_from_images(args.images, CurvatureOptions.from_namespace(args), progress)
    from retinalib.curvature.imaging.correspondences import correspondence_rows, overlay_png

    text = _result_text(result, {"source_images": dict(zip(ids, names, strict=True)),
                                 "n_correspondences": int(corr.points_px.shape[1])})
    png = overlay_png(images, corr, ids)
    d = json.loads(text)
    files = {"correspondences.csv": format_rows(["point_id", "image_id", "x", "y"], correspondence_rows(corr, ids)),
             "overlay.png": png, "result.json": text, "points.csv": _points_csv(result),
             "timings.json": _timing_text(result), **_preview(args, result, d, ids)}
    write_outputs(args.out, files, earlier=EARLIER_IMAGE_OUTPUTS)
    _say(args, _curvature_summary(d, args.out, list(files)), text)
    return _finish(result)
