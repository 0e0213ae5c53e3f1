"""The ``retinalib`` command.

Errors in the input become one line on stderr and exit code 2, with no traceback and no
output files: results are computed in full before anything is written, and every file
is written atomically.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import sys
import warnings
from pathlib import Path

import numpy as np

from retinalib import __version__
from retinalib.errors import RetinalibError
from retinalib.io import (format_rows, read_correspondences, read_image_size_sidecar, to_jsonable,
                          validate_image_size, write_outputs)
from retinalib.pipeline import (PERSPECTIVE_PIPELINE_METHODS, PIPELINE_METHODS, reconstruct_curvature,
                                reconstruct_curvature_perspective)
from retinalib.sfm.distortion import PAPER_DISTORTION_K

EXIT_INTERNAL = 1
EXIT_INPUT = 2
EXIT_UNRELIABLE = 3


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose usage errors are one line and exit 2."""

    def error(self, message):
        self.exit(EXIT_INPUT, f"retinalib: error: {message} (see {self.prog} --help)\n")


def _plain_float(text):
    """A plain decimal number (no '1_000', ' 1e3', '0x10', 'nan'); finiteness is checked by each option."""
    from retinalib.io import NUMBER_PATTERN

    if not NUMBER_PATTERN.fullmatch(text) and text.lower() not in ("inf", "+inf", "-inf", "nan"):
        raise argparse.ArgumentTypeError(f"expected a plain decimal number, got {text!r}")
    return float(text)


def _plain_int(text):
    if not re.fullmatch(r"[+-]?[0-9]+", text):
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}")
    return int(text)


def _positive_float(text):
    value = _plain_float(text)
    if not np.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def _distortion_model(text):
    if text == "auto":
        return text
    if text in {"1", "2", "3", "4", "5"}:
        return int(text)
    raise argparse.ArgumentTypeError(f"expected 1..5 or auto, got {text!r}")


EXIT_CODES_HELP = """exit codes:
  0  result written and reliable
  2  bad input (one line on stderr, nothing written)
  3  result written but flagged unreliable ("reliable": false; each warning on stderr)
  1  internal error (a bug: please report it)"""


def _curvature_options(c) -> None:
    """Add the options shared by ``curvature`` and ``curvature-images``."""
    c.add_argument("--method", choices=PIPELINE_METHODS + PERSPECTIVE_PIPELINE_METHODS, default=None,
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
                   help="focal length in pixels, principal point at the image centre (without it or "
                        "--calibration a 30-degree horizontal field of view is assumed, and said so)")
    c.add_argument("--baseline-mm", type=_plain_float, default=None,
                   help="metric scale: distance in mm between the projection centres of two images (default the "
                        "first two; see --baseline-images); without a metric input lengths are relative")
    c.add_argument("--baseline-images", nargs=2, default=None, metavar=("ID_A", "ID_B"),
                   help="the two images of --baseline-mm (image ids of the CSV, or F1A..F2B)")
    c.add_argument("--camera-distance-mm", type=_plain_float, default=None,
                   help="metric scale: distance in mm from the first image's projection centre (nodal point) to "
                        "the globe centre")
    c.add_argument("--rho", type=_positive_float, default=1.0,
                   help="weight of the sphere / ellipsoid prior, 0 to 1e6 (default 1: a prior residual weighs like "
                        "one pixel)")
    c.add_argument("--sphere-weight", type=_positive_float, default=0.0,
                   help="affine only: weight of the sphere constraint in the Euclidean upgrade (default 0: eq. 16)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="retinalib", description="Retinal curvature by structure from motion, and dense stereo.")
    parser.add_argument("--version", action="version", version=f"retinalib {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    c = sub.add_parser("curvature", help="curvature from a correspondence CSV (point_id,image_id,x,y)",
                       epilog=EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("correspondences", help="CSV with header point_id,image_id,x,y")
    c.add_argument("--image-size", nargs=2, type=_plain_int, metavar=("W", "H"),
                   help="image size in pixels (else read from a JSON sidecar CORR.json: {'image_size': [W, H]})")
    _curvature_options(c)
    c.add_argument("--out", required=True, help="output folder for result.json and points.csv")

    ci = sub.add_parser("curvature-images", help="curvature from the four ETDRS images (F1A F1B F2A F2B)",
                        epilog=EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    ci.add_argument("images", nargs=4, metavar="IMAGE", help="F1A F1B F2A F2B")
    _curvature_options(ci)
    ci.add_argument("--out", required=True, help="folder for correspondences.csv, overlay.png, result.json, points.csv")

    st = sub.add_parser("stereo", help="dense disparity of a rectified stereo pair (Koch 1995)")
    st.add_argument("left", help="rectified left image")
    st.add_argument("right", help="rectified right image")
    st.add_argument("--out", required=True, help="disparity of the left image, .pfm (inf where none) or .npy")
    st.add_argument("--max-disparity", type=int, default=64)
    st.add_argument("--mode", choices=("faithful", "improved"), default="faithful",
                    help="faithful: correlation + scan-line DP (the paper); improved: 8-path aggregation + LR check")
    st.add_argument("--window", type=int, default=None,
                    help="correlation window (odd, 5-7 in the paper; default 7 faithful, 5 improved)")
    st.add_argument("--refine-window", type=int, default=9, help="affine matching window (odd, 9-19)")
    st.add_argument("--calibration", default=None,
                    help="rig.json from calibrate-rig: rectify LEFT/RIGHT first (else they must be rectified)")
    st.add_argument("--ply", default=None, help="also write the coloured point cloud (needs --calibration)")
    st.add_argument("--sigma-out", default=None,
                    help="also write each disparity's least-squares standard deviation in px, .pfm or .npy "
                         "(inf where none): the matching term of the depth covariance")

    ca = sub.add_parser("calibrate", help="calibrate one camera from chessboard images (OpenCV)")
    ca.add_argument("images", nargs="+", help="chessboard images")
    ca.add_argument("--pattern", default="9x6", help="inner corners, COLSxROWS (default 9x6)")
    ca.add_argument("--square-size", type=float, default=1.0)
    ca.add_argument("--out", required=True, help="calib.json (camera_matrix, dist_coeffs, image_size)")

    cr = sub.add_parser("calibrate-rig", help="calibrate a stereo rig from chessboard pairs (OpenCV)")
    cr.add_argument("--left", nargs="+", required=True, help="left chessboard images")
    cr.add_argument("--right", nargs="+", required=True, help="right chessboard images, same order")
    cr.add_argument("--pattern", default="9x6", help="inner corners, COLSxROWS (default 9x6)")
    cr.add_argument("--square-size", type=float, default=1.0, help="square size (sets the unit of the baseline)")
    cr.add_argument("--out", required=True, help="rig.json")

    ev = sub.add_parser("stereo-eval", help="Middlebury metrics of a disparity map against ground truth")
    ev.add_argument("disparity", help=".pfm or .npy")
    ev.add_argument("ground_truth", help=".pfm or .npy (inf or <= 0 where unknown)")
    ev.add_argument("--scale", type=float, default=1.0, help="multiply the estimate by this factor first")

    s = sub.add_parser("synth", help="write a synthetic ETDRS set (correspondences + manifest)")
    s.add_argument("--out", required=True, help="output folder (e.g. data_synthetic/paper_fig5)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--arc-deg", type=float, default=90.0)
    s.add_argument("--n-points", type=int, default=300)
    s.add_argument("--noise-px", type=_positive_float, default=0.0)
    s.add_argument("--camera-model", choices=("perspective", "affine"), default="perspective")
    s.add_argument("--field-of-view-deg", type=_positive_float, default=30.0,
                   help="horizontal field of view of every view (default 30, the ETDRS field)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--distortion", nargs=5, type=float, metavar="K", help="kc1..kc5")
    g.add_argument("--paper-distortion", action="store_true", help=f"use the paper's k = {list(PAPER_DISTORTION_K)}")
    return parser


CURVATURE_OUTPUTS = ("result.json", "points.csv", "timing.json")
IMAGE_OUTPUTS = ("correspondences.csv", "overlay.png") + CURVATURE_OUTPUTS


def _run_curvature(args) -> int:
    from retinalib.io import check_output_folder

    check_output_folder(args.out, CURVATURE_OUTPUTS)
    table = read_correspondences(args.correspondences)
    size = args.image_size
    where = "--image-size"
    sidecar = read_image_size_sidecar(args.correspondences)
    if size is not None and sidecar is not None and tuple(size) != tuple(sidecar):
        raise RetinalibError(f"--image-size {size[0]} {size[1]} contradicts "
                             f"{Path(args.correspondences).with_suffix('.json')} ({sidecar[0]} x {sidecar[1]})")
    if size is None:
        size = sidecar
        where = str(Path(args.correspondences).with_suffix(".json"))
        if size is None:
            raise RetinalibError(f"{args.correspondences}: image size unknown; pass --image-size W H "
                                 "or put {'image_size': [W, H]} in a JSON sidecar of the same name")
    size = validate_image_size(tuple(size), where)
    table.require_inside(size)
    result = _reconstruct(args, table, size)
    text = _result_text(result, {"source": str(args.correspondences), "image_ids": table.image_ids,
                                 "point_ids": table.point_ids})
    write_outputs(args.out, {"result.json": text, "points.csv": _points_csv(result),
                             "timing.json": _timing_text(result)})
    sys.stdout.write(text)
    return _finish(result)


def _finish(result) -> int:
    """Print the result's warnings (assumptions included) on stderr; return 3 if it is unreliable, else 0."""
    for message in result.warnings:
        sys.stderr.write(f"retinalib: warning: {message}\n")
    if not result.reliable:
        sys.stderr.write("retinalib: the result is flagged unreliable (\"reliable\": false); outputs written\n")
        return EXIT_UNRELIABLE
    return 0


def _metric(args, image_ids):
    """Return the MetricScale of --baseline-mm / --camera-distance-mm, or None."""
    from retinalib.pipeline import MetricScale

    if args.baseline_mm is not None and args.camera_distance_mm is not None:
        raise RetinalibError("give one metric scale: --baseline-mm or --camera-distance-mm, not both")
    for flag, value in (("--baseline-mm", args.baseline_mm), ("--camera-distance-mm", args.camera_distance_mm)):
        if value is not None and not (np.isfinite(value) and 0.01 <= value <= 1000):
            raise RetinalibError(f"{flag} must be a length in mm between 0.01 and 1000, got {value!r}")
    if args.baseline_images is not None and args.baseline_mm is None:
        raise RetinalibError("--baseline-images needs --baseline-mm")
    if args.baseline_mm is not None:
        ids = args.baseline_images or image_ids[:2]
        views = []
        for name in ids:
            if name not in image_ids:
                raise RetinalibError(f"--baseline-images: no image {name!r} (images: {', '.join(image_ids)})")
            views.append(image_ids.index(name))
        if views[0] == views[1]:
            raise RetinalibError("--baseline-images: give two different images")
        return MetricScale.baseline(args.baseline_mm, tuple(views))
    if args.camera_distance_mm is not None:
        return MetricScale.camera_distance(args.camera_distance_mm, 0)
    return None


def _reconstruct(args, table, size):
    """Run the perspective (default) or affine pipeline chosen by ``args.method`` on a correspondence table."""
    method = args.method or "persp-caba-ldu"
    if method in PERSPECTIVE_PIPELINE_METHODS:
        intrinsics, source, assumptions = _intrinsics(args, size)
        if args.sphere_weight:
            raise RetinalibError("--sphere-weight applies to the affine methods only")
        model = args.distortion_model if args.distortion_model is not None else "auto"
        return reconstruct_curvature_perspective(table.observations_px, intrinsics, method=method,
                                                 distortion_model=model, rho=args.rho,
                                                 metric=_metric(args, table.image_ids), view_names=table.image_ids,
                                                 focal_source=source, assumptions=assumptions)
    if args.calibration:
        raise RetinalibError("--calibration applies to the persp methods; affine methods take --focal-px")
    if args.baseline_mm is not None or args.camera_distance_mm is not None:
        raise RetinalibError("an affine reconstruction has no metric scale: --baseline-mm and --camera-distance-mm "
                             "need a persp method")
    if args.focal_px is not None:
        _check_focal(args.focal_px, size)
    table.require_complete()
    return reconstruct_curvature(table.observations_px, size, method=method,
                                 distortion_model=args.distortion_model or 2, rho=args.rho,
                                 distortion_scale_px=args.focal_px, sphere_weight=args.sphere_weight, strict=False)


def _result_text(result, extra: dict) -> str:
    return json.dumps(to_jsonable({**result.as_dict(), **extra}), indent=2) + "\n"


def _timing_text(result) -> str:
    return json.dumps({"runtime_s": result.runtime_s}, indent=2) + "\n"


def _points_csv(result) -> str:
    return format_rows(["X", "Y", "Z"], [tuple(p) for p in result.points])


def _run_curvature_images(args) -> int:
    from retinalib.imaging.correspondences import correspondence_rows, find_correspondences, overlay_png
    from retinalib.io import CorrespondenceTable, check_output_folder

    check_output_folder(args.out, IMAGE_OUTPUTS)
    names = [str(p) for p in args.images]
    images = [_read_image(p) for p in names]
    for a in range(len(images)):
        for b in range(a + 1, len(images)):
            if images[a].shape == images[b].shape and np.array_equal(images[a], images[b]):
                raise RetinalibError(f"{names[a]} and {names[b]} are the same image: four different views are needed")
    corr = find_correspondences(images, names=names)
    size = (images[0].shape[1], images[0].shape[0])
    ids = ["F1A", "F1B", "F2A", "F2B"]
    table = CorrespondenceTable([str(j) for j in range(corr.points_px.shape[1])], ids, corr.points_px, "images")
    result = _reconstruct(args, table, size)
    text = _result_text(result, {"source_images": dict(zip(ids, names, strict=True)),
                                 "n_correspondences": int(corr.points_px.shape[1])})
    png = overlay_png(images, corr, ids)
    write_outputs(args.out, {"correspondences.csv": format_rows(["point_id", "image_id", "x", "y"],
                                                                correspondence_rows(corr, ids)),
                             "result.json": text, "points.csv": _points_csv(result),
                             "timing.json": _timing_text(result), "overlay.png": png})
    sys.stdout.write(text)
    return _finish(result)


def _check_focal(focal_px, size) -> None:
    from retinalib.errors import InputError
    from retinalib.sfm.perspective import Intrinsics

    if not (np.isfinite(focal_px) and focal_px > 0):
        raise RetinalibError(f"--focal-px must be a positive finite number of pixels, got {focal_px!r}")
    try:
        Intrinsics.centred(focal_px, size)
    except InputError as exc:
        raise RetinalibError(f"--focal-px: {exc}") from None


def _intrinsics(args, size):
    """Return (intrinsics, where the focal length came from, assumptions to report)."""
    from retinalib.sfm.distortion import nominal_focal_px
    from retinalib.sfm.perspective import Intrinsics

    if args.calibration and args.focal_px is not None:
        raise RetinalibError("give either --calibration or --focal-px, not both")
    if args.calibration:
        return Intrinsics.from_json(args.calibration, size), "calibration", ()
    if args.focal_px is not None:
        _check_focal(args.focal_px, size)
        return Intrinsics.centred(args.focal_px, size), "--focal-px", ()
    focal = nominal_focal_px(size, ASSUMED_FIELD_OF_VIEW_DEG)
    note = (f"no --focal-px or --calibration: assuming a {ASSUMED_FIELD_OF_VIEW_DEG:g}-degree horizontal field of "
            f"view (the ETDRS field), focal length {focal:.1f} px, principal point at the image centre")
    return Intrinsics.centred(focal, size), "assumed", (note,)


ASSUMED_FIELD_OF_VIEW_DEG = 30.0


@contextlib.contextmanager
def _quiet_stderr():
    """Silence what C libraries (libpng, OpenCV's loader) print on stderr, so our one line is the only one."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _read_image(path: str):
    """Return an image as RGB (or grey) uint8 or float, refusing what cannot be a photograph."""
    import cv2

    if not Path(path).is_file():
        raise RetinalibError(f"{path}: cannot read image (no such file)")
    with _quiet_stderr():
        image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise RetinalibError(f"{path}: cannot read image (corrupt or not an image)")
    if image.dtype == np.uint16:  # 16-bit photographs: keep the top 8 bits, as the matcher expects
        image = (image // 257).astype(np.uint8)
    if np.issubdtype(image.dtype, np.floating) and not np.isfinite(image).all():
        raise RetinalibError(f"{path}: image has NaN or infinite pixels")
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB if image.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
    return image


def _write_map(path: Path, image) -> None:
    """Write a float map atomically as PFM or .npy (by the file name)."""
    from retinalib.stereo.pfm import write_pfm

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".pfm":
        write_pfm(path, image)
    else:
        import io

        from retinalib.io import atomic_write_bytes

        buf = io.BytesIO()
        np.save(buf, image, allow_pickle=False)
        atomic_write_bytes(path, buf.getvalue())


def _run_stereo(args) -> int:
    from retinalib.stereo.matching import compute_disparity

    out = Path(args.out)
    sigma_out = Path(args.sigma_out) if args.sigma_out else None
    for flag, path in (("--out", out), ("--sigma-out", sigma_out)):
        if path is not None and path.suffix.lower() not in (".pfm", ".npy"):
            raise RetinalibError(f"{flag} {path}: use a .pfm or .npy file name")
    left, right = _read_image(args.left), _read_image(args.right)
    rect = None
    if args.calibration:
        from retinalib.stereo.calibration import RigCalibration, rectify, rectify_pair

        rig = RigCalibration.from_json(args.calibration)
        if tuple(left.shape[1::-1]) != tuple(rig.image_size):
            raise RetinalibError(f"{args.left}: image is {left.shape[1]} x {left.shape[0]}, the calibration is for "
                                 f"{rig.image_size[0]} x {rig.image_size[1]}")
        rect = rectify(rig)
        left, right = rectify_pair(rect, left, right)
    elif args.ply:
        raise RetinalibError("--ply needs --calibration (focal length and baseline)")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        disp, sigma_px = compute_disparity(left, right, args.max_disparity, args.mode, args.window,
                                           args.refine_window, return_sigma=True)
    for w in caught:
        if issubclass(w.category, RuntimeWarning) and "no valid matches" in str(w.message):
            sys.stderr.write(f"retinalib: warning: {w.message}\n")
    _write_map(out, disp)
    if sigma_out is not None:
        _write_map(sigma_out, np.where(np.isfinite(sigma_px), sigma_px, np.inf).astype(np.float32))
    if args.ply:
        from retinalib.stereo.depth import triangulate_rectified, write_ply

        pts = triangulate_rectified(disp, rect.focal_px, rect.baseline, (rect.p_left[0, 2], rect.p_left[1, 2]))
        colors = left if left.ndim == 3 else np.repeat(left[..., None], 3, axis=2)
        write_ply(args.ply, pts, colors)
    valid = np.isfinite(disp)
    print(json.dumps({"out": str(out), "shape": list(disp.shape), "density": float(valid.mean()),
                      "mode": args.mode, "max_disparity": args.max_disparity, "rectified": rect is not None}))
    return 0


def _run_stereo_eval(args) -> int:
    from retinalib.metrics import middlebury_metrics
    from retinalib.stereo.pfm import read_disparity

    metrics = middlebury_metrics(read_disparity(args.disparity), read_disparity(args.ground_truth), scale=args.scale)
    print(json.dumps(metrics, indent=2))
    return 0


def _pattern(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise RetinalibError(f"--pattern {text!r}: expected COLSxROWS, e.g. 9x6") from None
    return cols, rows


def _run_calibrate(args) -> int:
    from retinalib.io import atomic_write_text
    from retinalib.stereo.calibration import calibrate_camera

    calib = calibrate_camera(args.images, _pattern(args.pattern), args.square_size)
    atomic_write_text(args.out, calib.to_json())
    print(json.dumps({"out": args.out, "rms_px": calib.rms_px, "n_views": calib.n_views,
                      "camera_matrix": calib.camera_matrix.tolist()}))
    return 0


def _run_calibrate_rig(args) -> int:
    from retinalib.io import atomic_write_text
    from retinalib.stereo.calibration import calibrate_rig

    rig = calibrate_rig(args.left, args.right, _pattern(args.pattern), args.square_size)
    atomic_write_text(args.out, rig.to_json())
    print(json.dumps({"out": args.out, "rms_stereo_px": rig.rms_stereo_px, "baseline": rig.baseline,
                      "pose_sigma": rig.pose_sigma.tolist(), "n_views": rig.n_views}))
    return 0


def _run_synth(args) -> int:
    from retinalib.synthetic.scene import SceneConfig, make_scene, save_scene

    k = PAPER_DISTORTION_K if args.paper_distortion else (args.distortion or (0.0,) * 5)
    config = SceneConfig(arc_deg=args.arc_deg, n_points=args.n_points, noise_px=args.noise_px,
                         distortion_k=tuple(k), camera_model=args.camera_model,
                         field_of_view_deg=args.field_of_view_deg)
    scene = make_scene(config, args.seed)
    out = save_scene(scene, args.out)
    print(f"wrote {out / 'correspondences.csv'} (+ .json sidecar), {out / 'truth_points.csv'}, {out / 'manifest.json'};"
          f" {scene.fraction_in_frame():.0%} of the observations lie inside the images (curvature refuses the rest)")
    return 0


def _opencv_error():
    import cv2

    return cv2.error


def main(argv=None) -> int:
    """Run the command line; return the exit code."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # usage errors (one line, exit 2), --help and --version
        return int(exc.code or 0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # numerical warnings are reported in the outputs
            if args.command == "curvature":
                return _run_curvature(args)
            if args.command == "stereo":
                return _run_stereo(args)
            if args.command == "curvature-images":
                return _run_curvature_images(args)
            if args.command == "stereo-eval":
                return _run_stereo_eval(args)
            if args.command == "calibrate-rig":
                return _run_calibrate_rig(args)
            if args.command == "calibrate":
                return _run_calibrate(args)
            return _run_synth(args)
    except (RetinalibError, OSError, _opencv_error()) as exc:
        message = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        sys.stderr.write(f"retinalib: error: {message}\n")
        return EXIT_INPUT
    except Exception as exc:  # a bug, not bad input: say so (RETINALIB_DEBUG=1 shows the traceback)
        if os.environ.get("RETINALIB_DEBUG"):
            raise
        message = str(exc).splitlines()[0] if str(exc) else ""
        sys.stderr.write(f"retinalib: internal error (please report it): {exc.__class__.__name__}: {message}\n")
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
