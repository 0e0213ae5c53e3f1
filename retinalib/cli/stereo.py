"""The stereo, stereo-eval, calibrate and calibrate-rig commands."""

from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

import numpy as np

from retinalib.cli.common import (
    _json_text,
    _Progress,
    _refuse_existing,
    _refuse_inputs_as_outputs,
    _say,
    _verdict_exit,
    _write_set,
)
from retinalib.errors import RetinalibError
from retinalib.findings import present
from retinalib.io.files import (
    check_distinct_outputs,
    check_output_file,
)
from retinalib.io.images import read_image, to_grey


def _run_stereo(args) -> int:
    progress = _Progress(args.quiet)
    options = _stereo_options(args)
    out = check_output_file(args.out, "--out", (".pfm", ".npy"))
    sigma_out = check_output_file(args.sigma_out, "--sigma-out", (".pfm", ".npy")) if args.sigma_out else None
    ply_out = check_output_file(args.ply, "--ply", (".ply",)) if args.ply else None
    preview_out = None if args.no_preview else preview_path(out)
    check_distinct_outputs({"--out": out, "--sigma-out": sigma_out, "--ply": ply_out, "the preview": preview_out,
                            "LEFT": Path(args.left), "RIGHT": Path(args.right)})
    _refuse_inputs_as_outputs([p for p in (out, sigma_out, ply_out, preview_out) if p is not None], [args.calibration])
    _refuse_existing(args, {"--out": out, "--sigma-out": sigma_out, "--ply": ply_out,
                            "the preview (beside --out; --no-preview: none)": preview_out})
    if args.ply and not args.calibration:
        raise RetinalibError("--ply needs --calibration (focal length and baseline)")
    rig = None
    if args.calibration:
        from retinalib.geometry.rig import RigCalibration, row_matching_problem

        rig = RigCalibration.from_json(args.calibration)
        problem = row_matching_problem(rig, f"--calibration {args.calibration}")
        if problem:
            raise RetinalibError(problem)
    left, right = read_image(args.left), read_image(args.right)
    if left.ndim != right.ndim:  # one grey, one colour: match on grey levels, as the matcher does anyway
        left, right = (to_grey(im, path, dtype=None) for path, im in ((args.left, left), (args.right, right)))
    if left.shape[:2] != right.shape[:2]:
        raise RetinalibError(f"{args.left} and {args.right}: the images differ in size ({left.shape[1]} x "
                             f"{left.shape[0]} and {right.shape[1]} x {right.shape[0]}); a stereo pair has one size")
    if rig is not None and tuple(left.shape[1::-1]) != tuple(rig.image_size):
        raise RetinalibError(f"{args.left}: image is {left.shape[1]} x {left.shape[0]}, the calibration is for "
                             f"{rig.image_size[0]} x {rig.image_size[1]}")
    _check_stereo_windows(args, options, left.shape[:2])
    span = f"{args.min_disparity}-{args.min_disparity + args.max_disparity - 1}"
    from retinalib.dense.pair import match_pair  # the matchers (numba) load once the inputs are read and checked
    from retinalib.io.disparity import disparity_bytes

    with progress.stage(f"matching {left.shape[1]} x {left.shape[0]} px ({args.mode} mode, disparities {span} px)"):
        pair = match_pair(left, right, options, rig, where=f"{args.left} / {args.right}",
                          rig_where=f"--calibration {args.calibration}")
    disp, sigma_px = pair.disparity, pair.sigma_px
    files = {out: disparity_bytes(out, disp)}
    if sigma_out is not None:
        files[sigma_out] = disparity_bytes(sigma_out, np.where(np.isfinite(sigma_px), sigma_px,
                                                               np.inf).astype(np.float32))
    n_points = None
    if ply_out is not None:
        from retinalib.io.mesh import points_ply

        pts = pair.points_left_camera().reshape(-1, 3)
        image = pair.left if pair.left.ndim == 3 else np.repeat(pair.left[..., None], 3, axis=2)
        keep = np.isfinite(pts).all(axis=1)
        colour = np.asarray(image).reshape(-1, image.shape[-1])[keep, :3].astype(np.uint8)
        pts = pts[keep]
        n_points = len(pts)
        files[ply_out] = points_ply(pts, colours=colour, comments=["retinalib stereo cloud", f"frame: {pair.frame}",
                                                                   f"length_unit: {pair.length_unit}"])
    valid = np.isfinite(disp)
    finite_sigma = sigma_px[np.isfinite(sigma_px)]
    if preview_out is not None:
        from retinalib.viz.previews import disparity_preview

        frame = "rectified" if rig is not None else "as given, rectified"
        median = f", median sigma {np.median(finite_sigma):.2g} px" if finite_sigma.size else ""
        files[preview_out] = disparity_preview(pair.left, pair.right, disp, sigma_px,
                                               f"disparity for {valid.mean():.1%} of the left image{median}; "
                                               f"{args.mode} mode", pair.reliable, frame)
    _write_set(files)
    report = {"out": str(out), "sigma_out": None if sigma_out is None else str(sigma_out),
              "ply": None if ply_out is None else str(ply_out), "n_ply_points": n_points,
              "ply_frame": None if ply_out is None else pair.frame,
              "length_unit": None if rig is None else pair.length_unit,
              "disparity_frame": "rectified left image" if rig is not None else "left image (given rectified)",
              "shape": list(disp.shape), "density": float(valid.mean()),
              "median_sigma_px": float(np.median(finite_sigma)) if finite_sigma.size else None,
              "mode": args.mode, "min_disparity": args.min_disparity, "max_disparity": args.max_disparity,
              "rectified": rig is not None, "options": options.as_dict(),
              "reliable": pair.reliable, "warnings": pair.warnings,
              "findings": [f.as_dict() for f in present(pair.findings)]}
    sigma_text = "" if report["median_sigma_px"] is None else f", median sigma {report['median_sigma_px']:.2g} px"
    written = ", ".join(str(p) for p in files)
    _say(args, f"disparity for {valid.mean():.1%} of the {disp.shape[1]} x {disp.shape[0]} px left image{sigma_text} "
               f"({args.mode} mode{', rectified with ' + str(args.calibration) if rig is not None else ''}): "
               f"{'reliable' if pair.reliable else 'UNRELIABLE (see the warnings)'}\n"
               f"wrote {written}", report)
    return _verdict_exit(pair.reliable, pair.warnings, "the disparity map is flagged unreliable", "outputs written")


def preview_path(out: Path) -> Path:
    """Where ``stereo`` writes its preview: beside ``--out``, ``NAME_preview.png`` (disparity.pfm: disparity_preview.png)."""
    return out.with_name(f"{out.stem}_preview.png")


def _stereo_options(args):
    """The ``stereo`` flags as one :class:`StereoOptions` (the mode's preset where a flag is not given)."""
    from retinalib.dense.options import StereoOptions

    for flag, value in (("--window", args.window), ("--refine-window", args.refine_window)):
        if value is not None and (value < 3 or value % 2 == 0):
            raise RetinalibError(f"{flag} {value}: a window side must be odd and at least 3 px")
    return StereoOptions.preset(args.mode, max_disparity=args.max_disparity, min_disparity=args.min_disparity,
                                window=args.window, refine_window=args.refine_window)


def _check_stereo_windows(args, options, shape) -> None:
    """Name the option when a window or the disparity range does not fit the (rectified) images."""
    h, w = shape
    for flag, value in (("--window", options.window), ("--refine-window", options.refine_window)):
        if value > min(h, w):
            raise RetinalibError(f"{flag} {value} is larger than the {w} x {h} px images {args.left}, {args.right}: "
                                 "the images are too small for their windows")
    if args.max_disparity >= w:
        raise RetinalibError(f"--max-disparity {args.max_disparity} must be smaller than the image width {w} px")
    if args.min_disparity + args.max_disparity > w:
        raise RetinalibError(f"--min-disparity {args.min_disparity} + --max-disparity {args.max_disparity} exceed the "
                             f"image width {w} px: no search range is left")


#: What each Middlebury number means, printed with ``stereo-eval``'s metrics.
STEREO_EVAL_LEGEND = {
    "n_evaluated": "pixels with a known ground-truth disparity (finite and > 0)",
    "density": "fraction (0-1) of those pixels that have an estimate",
    "as_bad": "metrics where a pixel without an estimate counts as wrong",
    "filled": "metrics after filling each pixel without an estimate with the smaller of its nearest valid "
              "neighbours along the row (background fill, Middlebury's convention for sparse maps)",
    "bad_T_percent": "percentage of evaluated pixels whose error exceeds T px",
    "avgerr_px": "mean absolute disparity error in px over pixels with an estimate",
    "rms_px": "root-mean-square disparity error in px over pixels with an estimate",
}


def _labelled_metrics(metrics: dict) -> dict:
    """Rename Middlebury metrics so that each key says its unit (``bad_2`` -> ``bad_2_percent``)."""
    out = {}
    for key, value in metrics.items():
        if isinstance(value, dict):
            value = _labelled_metrics(value)
        elif key.startswith("bad_"):
            key = f"{key}_percent"
        elif key in ("avgerr", "rms"):
            key = f"{key}_px"
        out[key] = value
    return out


def _run_stereo_eval(args) -> int:
    from retinalib.evaluation.metrics import middlebury_metrics
    from retinalib.io.disparity import disparity_shape, read_disparity

    # the sizes from the headers first: a mismatch is reported without reading either file's data
    shape, truth_shape = disparity_shape(args.disparity), disparity_shape(args.ground_truth)
    if shape != truth_shape:
        raise RetinalibError(f"{args.disparity} ({shape[1]} x {shape[0]}) and {args.ground_truth} "
                             f"({truth_shape[1]} x {truth_shape[0]}) differ in size")
    estimate, truth = read_disparity(args.disparity), read_disparity(args.ground_truth)
    try:
        metrics = middlebury_metrics(estimate, truth, scale=args.scale)
    except RetinalibError as exc:
        raise RetinalibError(f"{args.disparity} against {args.ground_truth}: {exc}") from None
    sys.stdout.write(_json_text({"disparity": str(args.disparity), "ground_truth": str(args.ground_truth),
                                 "scale": args.scale, **_labelled_metrics(metrics), "legend": STEREO_EVAL_LEGEND}))
    return 0


def _pattern(text: str) -> tuple[int, int]:
    from retinalib.dense.calibration import PATTERN_SIDE_RANGE

    match = re.fullmatch(r"\s*([0-9]+)\s*[xX]\s*([0-9]+)\s*", text)
    lo, hi = PATTERN_SIDE_RANGE
    if not match:
        raise RetinalibError(f"--pattern {text!r}: expected COLSxROWS inner corners, e.g. 9x6")
    cols, rows = int(match.group(1)), int(match.group(2))
    if not (lo <= cols <= hi and lo <= rows <= hi):
        raise RetinalibError(f"--pattern {text!r}: each side must count {lo} to {hi} inner corners")
    return cols, rows


#: Library argument names in calibration messages and the command-line options they come from.
CALIBRATION_OPTIONS = {"left_images": "--left", "right_images": "--right", "square_size": "--square-size",
                       "pattern": "--pattern"}


def _named_options(options: dict, function, *arguments, **keywords):
    """Call a library function; in its error message, name the command-line ``options`` (argument -> flag)."""
    try:
        return function(*arguments, **keywords)
    except RetinalibError as exc:
        message = str(exc)
        for name, flag in options.items():
            message = re.sub(rf"(?<![-\w]){name}(?![-\w])", flag, message)
        raise RetinalibError(message) from None


def _sigma_list(values) -> str:
    return "" if values is None else f" ± {values:.2g}"


def _run_calibrate(args) -> int:
    from retinalib.dense.calibration import calibrate_camera, calibration_warnings

    progress = _Progress(args.quiet)
    out = check_output_file(args.out, "--out", (".json",))
    _refuse_inputs_as_outputs([out], args.images)
    _refuse_existing(args, {"--out": out})
    pattern = _pattern(args.pattern)
    with progress.stage(f"finding {pattern[0]}x{pattern[1]} corners in {len(args.images)} images and calibrating"):
        calib = _named_options(CALIBRATION_OPTIONS, calibrate_camera, args.images, pattern, args.square_size)
    verdict = calibration_warnings(calib)
    d = {**json.loads(calib.to_json()), "reliable": not verdict, "warnings": verdict}
    text = _json_text(d)
    _write_set({out: text})
    k = np.asarray(calib.camera_matrix)
    std = d.get("std_intrinsics") or {}
    _say(args, f"focal length fx {k[0, 0]:.2f}{_sigma_list(std.get('fx'))}, fy {k[1, 1]:.2f}"
               f"{_sigma_list(std.get('fy'))} px; principal point ({k[0, 2]:.1f}, {k[1, 2]:.1f}) px; "
               f"reprojection RMS {calib.rms_px:.3g} px over {calib.n_views} views: "
               f"{'reliable' if not verdict else 'UNRELIABLE (see the warnings)'}\nwrote {out}", d)
    return _calibration_exit(verdict)


def _calibration_exit(verdict) -> int:
    """Print a calibration's warnings; exit code 3 when there are any (the file is written, flagged)."""
    return _verdict_exit(not verdict, verdict, "the calibration is flagged unreliable", "file written")


def _run_calibrate_rig(args) -> int:
    from retinalib.dense.calibration import calibrate_rig, rig_warnings

    progress = _Progress(args.quiet)
    out = check_output_file(args.out, "--out", (".json",))
    _refuse_inputs_as_outputs([out], [*args.left, *args.right])
    _refuse_existing(args, {"--out": out})
    pattern = _pattern(args.pattern)
    if len(args.left) != len(args.right):
        raise RetinalibError(f"--left has {len(args.left)} images and --right {len(args.right)}: give the pairs in the "
                             "same order, one right image per left image")
    for a, b in zip(args.left, args.right, strict=True):
        if os.path.abspath(a) == os.path.abspath(b) or (os.path.exists(a) and os.path.exists(b)
                                                        and os.path.samefile(a, b)):
            raise RetinalibError(f"--left {a} and --right {b}: the same file; a pair holds one image from each camera")
    with progress.stage(f"finding corners in {len(args.left)} pairs and calibrating the rig"):
        rig = _named_options(CALIBRATION_OPTIONS, calibrate_rig, args.left, args.right, pattern, args.square_size)
    rig.length_unit = args.length_unit
    verdict = rig_warnings(rig)
    d = {**json.loads(rig.to_json()), "reliable": not verdict, "warnings": verdict}
    text = _json_text(d)
    _write_set({out: text})
    angle_deg = float(np.degrees(np.linalg.norm(rig.pose_sigma[:3])))
    unit = rig.length_unit or "(unit of --square-size)"
    _say(args, f"baseline {rig.baseline:.4g} ± {rig.sigma_baseline:.2g} {unit}; rotation sigma "
               f"{angle_deg:.2g} deg; stereo reprojection RMS {rig.rms_stereo_px:.3g} px over {rig.n_views} pairs: "
               f"{'reliable' if not verdict else 'UNRELIABLE (see the warnings)'}\nwrote {out}", d)
    return _calibration_exit(verdict)
