"""The ``retinalib`` command.

Errors in the input become one line on stderr and exit code 2, with no traceback and no
output files: every output path is checked before the work starts, results are computed
in full before anything is written, and all of a command's files are written as one set
(unique temporary files, then renames). Each command prints a short human summary on
stdout (``--json`` prints the full JSON instead); work that lasts more than a couple of
seconds reports its stage on stderr (``--quiet`` silences it). Ctrl-C ends with exit code
130 and no partial files.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np

from retinalib import __version__
from retinalib.errors import RetinalibError
from retinalib.io import (check_distinct_outputs, check_output_file, check_output_folder, format_rows,
                          read_correspondences, read_sidecar, to_jsonable, validate_image_size, write_files,
                          write_outputs)
from retinalib.pipeline import (PERSPECTIVE_DEFAULT_RHO, PERSPECTIVE_PIPELINE_METHODS, PIPELINE_METHODS,
                                reconstruct_curvature, reconstruct_curvature_focal_unknown,
                                reconstruct_curvature_perspective)
from retinalib.sfm.bundle import DEFAULT_RHO
from retinalib.sfm.distortion import PAPER_DISTORTION_K

EXIT_INTERNAL = 1
EXIT_INPUT = 2
EXIT_UNRELIABLE = 3
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C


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


def _rho(text):
    value = _positive_float(text)
    if value > 1e6:
        raise argparse.ArgumentTypeError(f"expected a weight between 0 and 1e6, got {text!r}")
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
  1  internal error (a bug: please report it)
  130  interrupted (Ctrl-C): nothing written, or the whole set if the interrupt came while writing"""


def _plain_positive_int(text):
    value = _plain_int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a whole number > 0, got {text!r}")
    return value


def _plain_non_negative_int(text):
    value = _plain_int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return value


def _finite_float(text):
    value = _plain_float(text)
    if not np.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _strictly_positive_float(text):
    value = _plain_float(text)
    if not np.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def _square_size(text):
    value = _strictly_positive_float(text)
    if value > MAX_SQUARE_SIZE:
        raise argparse.ArgumentTypeError(f"expected a square side up to {MAX_SQUARE_SIZE:g} (in mm, a 10 m square), "
                                         f"got {text!r}")
    return value


#: Larger chessboard squares are a unit mistake (and make OpenCV's calibration ill-conditioned).
MAX_SQUARE_SIZE = 1e4


def _length_unit(text):
    if not (0 < len(text) <= 20 and text.isprintable() and text.strip() == text):
        raise argparse.ArgumentTypeError(f"expected a short unit name such as mm, got {text!r}")
    return text


def _output_options(p, overwrite: bool = True) -> None:
    """Add --json, --quiet (and --overwrite) to a subcommand."""
    p.add_argument("--json", action="store_true",
                   help="print the full JSON result on stdout instead of the short summary")
    p.add_argument("--quiet", action="store_true",
                   help="no progress messages on stderr (warnings and errors are still printed)")
    if overwrite:
        p.add_argument("--overwrite", action="store_true",
                       help="replace the results of an earlier run at --out (refused otherwise)")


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
    c.add_argument("--sphere-weight", type=_positive_float, default=0.0,
                   help="affine only: weight of the sphere constraint in the Euclidean upgrade, dimensionless "
                        "(default 0: eq. 16)")
    _output_options(c)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="retinalib", description="Retinal curvature by structure from motion, and dense stereo.")
    parser.add_argument("--version", action="version", version=f"retinalib {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    c = sub.add_parser("curvature", help="curvature from a correspondence CSV (point_id,image_id,x,y)",
                       epilog=EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("correspondences", help="CSV with header point_id,image_id,x,y (pixels)")
    c.add_argument("--image-size", nargs=2, type=_plain_int, metavar=("W", "H"),
                   help="image size in pixels (else read from a JSON sidecar CORR.json: {'image_size': [W, H]})")
    _curvature_options(c)
    c.add_argument("--out", required=True, help="output folder for result.json, points.csv and timings.json")

    ci = sub.add_parser("curvature-images", help="curvature from 2 to 7 fundus images (e.g. the ETDRS F1A F1B F2A F2B)",
                        epilog=EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    ci.add_argument("images", nargs="+", metavar="IMAGE",
                    help="2 to 7 images of one eye; their ids are the file names when every name is an ETDRS role "
                         "(F1A.png, F2R.jpg, f3.tif, ...), else F1A F1B F2A F2B for four images and image1.. for "
                         "others; stereo pairs and fields are identified from the geometry and checked against "
                         "the names")
    _curvature_options(ci)
    ci.add_argument("--out", required=True,
                    help="folder for correspondences.csv, overlay.png, result.json, points.csv, timings.json")

    st = sub.add_parser("stereo", help="dense disparity of a rectified stereo pair (Koch 1995)")
    st.add_argument("left", help="rectified left image")
    st.add_argument("right", help="rectified right image")
    st.add_argument("--out", required=True, help="disparity of the left image in px, .pfm (inf where none) or .npy")
    st.add_argument("--max-disparity", type=_plain_positive_int, default=64,
                    help="number of disparities searched, px, from --min-disparity (default 64; less than the "
                         "image width)")
    st.add_argument("--min-disparity", type=_plain_non_negative_int, default=0,
                    help="smallest disparity searched, px (default 0; converging views such as a fundus camera's "
                         "need a large one, e.g. what synth-fundus prints)")
    st.add_argument("--mode", choices=("faithful", "improved"), default="improved",
                    help="improved (default, what to run): 8-path semi-global aggregation + left-right check + "
                         "Gaussian-weighted affine refinement + speckle filter; faithful: correlation + scan-line DP "
                         "+ affine refinement, the paper's method, for reproduction")
    st.add_argument("--window", type=_plain_positive_int, default=None,
                    help="correlation window side in px (odd, 5-7 in the paper; default 7 faithful, 5 improved)")
    st.add_argument("--refine-window", type=_plain_positive_int, default=9,
                    help="affine matching window side in px (odd, 9-19; default 9)")
    st.add_argument("--calibration", default=None,
                    help="rig.json from calibrate-rig: rectify LEFT/RIGHT first (else they must be rectified)")
    st.add_argument("--ply", default=None,
                    help="also write the coloured point cloud, .ply, in the rig's length unit (needs --calibration)")
    st.add_argument("--sigma-out", default=None,
                    help="also write each disparity's least-squares standard deviation in px, .pfm or .npy "
                         "(inf where none): the matching term of the depth covariance")
    _output_options(st)

    ca = sub.add_parser("calibrate", help="calibrate one camera from chessboard images (OpenCV)",
                        epilog=EXIT_CODES_HELP.replace("result", "calibration"),
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    ca.add_argument("images", nargs="+", help="chessboard images (at least 3 distinct views)")
    ca.add_argument("--pattern", default="9x6", help="inner corners, COLSxROWS, each 3 to 50 (default 9x6)")
    ca.add_argument("--square-size", type=_square_size, default=1.0,
                    help="side of one square, in the unit you want lengths in (e.g. mm; default 1)")
    ca.add_argument("--out", required=True, help="calib.json (camera_matrix, dist_coeffs, image_size)")
    _output_options(ca)

    cr = sub.add_parser("calibrate-rig", help="calibrate a stereo rig from chessboard pairs (OpenCV)",
                        epilog=EXIT_CODES_HELP.replace("result", "calibration"),
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    cr.add_argument("--left", nargs="+", required=True, help="left chessboard images (at least 3 distinct views)")
    cr.add_argument("--right", nargs="+", required=True, help="right chessboard images, same order")
    cr.add_argument("--pattern", default="9x6", help="inner corners, COLSxROWS, each 3 to 50 (default 9x6)")
    cr.add_argument("--square-size", type=_square_size, default=1.0,
                    help="side of one square, in the unit of the baseline (e.g. mm; default 1)")
    cr.add_argument("--length-unit", type=_length_unit, default=None,
                    help="name of --square-size's unit (e.g. mm), written into rig.json as length_unit: stereo and "
                         "fuse then name it in their outputs (default: none, 'the rig's translation unit')")
    cr.add_argument("--out", required=True, help="rig.json")
    _output_options(cr)

    ev = sub.add_parser("stereo-eval", help="Middlebury metrics of a disparity map against ground truth (JSON)")
    ev.add_argument("disparity", help=".pfm or .npy, px (inf or NaN where none)")
    ev.add_argument("ground_truth", help=".pfm or .npy, px (inf or <= 0 where unknown)")
    ev.add_argument("--scale", type=_strictly_positive_float, default=1.0,
                    help="multiply the estimate by this factor first (e.g. 2 for a half-resolution estimate)")

    s = sub.add_parser("synth", help="write a synthetic ETDRS set (correspondences + sidecar + truth + manifest)")
    s.add_argument("--out", required=True, help="output folder (e.g. data_synthetic/my_set)")
    s.add_argument("--seed", type=_plain_non_negative_int, default=0, help="random seed, a whole number >= 0")
    s.add_argument("--arc-deg", type=_finite_float, default=90.0,
                   help="angular extent of the retinal cap seen from the globe centre, degrees, in (0, 180) "
                        "(default 90, the paper's fig. 5)")
    s.add_argument("--n-points", type=_plain_positive_int, default=300, help="number of retinal points (default 300)")
    s.add_argument("--noise-px", type=_positive_float, default=0.0,
                   help="image noise as a standard deviation in px (fig. 7 plots the variance, px^2 = this "
                        "squared; default 0)")
    s.add_argument("--camera-model", choices=("perspective", "affine"), default="perspective")
    s.add_argument("--field-of-view-deg", type=_finite_float, default=30.0,
                   help="horizontal field of view of every view, degrees (default 30, the ETDRS field)")
    s.add_argument("--keep-outside-frame", action="store_true",
                   help="also write the observations that fall outside the images (the paper's synthetic study "
                        "keeps them; a real camera cannot, and curvature refuses them)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--distortion", nargs=5, type=_finite_float, metavar="K",
                   help="kc1..kc5 of the paper's model (eq. 13-14), normalised by the focal length")
    g.add_argument("--paper-distortion", action="store_true", help=f"use the paper's k = {list(PAPER_DISTORTION_K)}")
    _output_options(s)

    sf = sub.add_parser("synth-fundus", help="render four ETDRS fundus images of a model eye (+ rig JSON, truth)")
    sf.add_argument("--out", required=True, help="output folder for F1A.png F1B.png F2A.png F2B.png, rig_F1.json, "
                                                 "manifest.json")
    sf.add_argument("--radius-mm", type=_finite_float, default=12.0,
                    help="radius of the spherical model retina in mm, 9 to 15 (default 12)")
    sf.add_argument("--image-size-px", type=_plain_positive_int, default=1000,
                    help="side of the square images in px, 600 to 2000 (default 1000; smaller views show too few "
                         "vessel bifurcations for curvature-images)")
    sf.add_argument("--paper-distortion", action="store_true",
                    help=f"render through the paper's lens distortion k = {list(PAPER_DISTORTION_K)}")
    sf.add_argument("--seed", type=_plain_non_negative_int, default=0, help="random seed of the sensor noise")
    _output_options(sf)
    from retinalib import cli_batch, cli_sequence

    cli_sequence.add_parsers(sub, _output_options, _plain_positive_int, _finite_float)
    cli_batch.add_parsers(sub, COMMANDS)
    return parser


CURVATURE_OUTPUTS = ("result.json", "points.csv", "timings.json")
IMAGE_OUTPUTS = ("correspondences.csv", "overlay.png") + CURVATURE_OUTPUTS
#: What an earlier run may have left in --out (timing.json: the name before timings.json). ``curvature`` never
#: claims correspondences.csv or overlay.png: its own input may be a correspondences.csv in that folder.
EARLIER_CURVATURE_OUTPUTS = CURVATURE_OUTPUTS + ("timing.json",)
EARLIER_IMAGE_OUTPUTS = IMAGE_OUTPUTS + ("timing.json",)

#: ``curvature-images`` takes this many images of one eye (two: one stereo pair; seven: the ETDRS fields).
MIN_IMAGES, MAX_IMAGES = 2, 7

#: Progress is reported for a stage still running after this many seconds.
PROGRESS_DELAY_S = 2.0


def _progress_delay_s() -> float:
    """:data:`PROGRESS_DELAY_S`, or ``$RETINALIB_PROGRESS_DELAY_S`` (the interrupt tests announce stages sooner)."""
    try:
        return max(0.0, float(os.environ.get("RETINALIB_PROGRESS_DELAY_S", PROGRESS_DELAY_S)))
    except ValueError:
        return PROGRESS_DELAY_S


class _Progress:
    """Stage messages on stderr for work that takes longer than :data:`PROGRESS_DELAY_S` (none with ``--quiet``).

    A stage that ends sooner prints nothing, so quick commands (and quick failures) keep stderr to
    the one line that matters.
    """

    def __init__(self, quiet: bool):
        self.quiet = quiet

    @contextlib.contextmanager
    def stage(self, text: str):
        if self.quiet:
            yield
            return
        t0 = time.perf_counter()
        shown = threading.Event()

        def announce():
            shown.set()
            sys.stderr.write(f"retinalib: {text} ...\n")
            sys.stderr.flush()

        timer = threading.Timer(_progress_delay_s(), announce)
        timer.daemon = True
        timer.start()
        try:
            yield
        finally:
            timer.cancel()
        if shown.is_set():
            sys.stderr.write(f"retinalib: {text}: done in {time.perf_counter() - t0:.1f} s\n")
            sys.stderr.flush()


def _say(args, summary: str, payload) -> None:
    """Print the human summary, or with --json the full JSON (``payload``: a dict or JSON text)."""
    if getattr(args, "json", False):
        sys.stdout.write(payload if isinstance(payload, str) else _json_text(payload))
    else:
        sys.stdout.write(summary.rstrip("\n") + "\n")


def _json_text(value) -> str:
    """Indented, strictly valid JSON (NaN and inf become null)."""
    return json.dumps(to_jsonable(value), indent=2, allow_nan=False) + "\n"


def _run_curvature(args) -> int:
    progress = _Progress(args.quiet)
    check_output_folder(args.out, CURVATURE_OUTPUTS, overwrite=args.overwrite, earlier=EARLIER_CURVATURE_OUTPUTS)
    _refuse_inputs_as_outputs([Path(args.out) / n for n in EARLIER_CURVATURE_OUTPUTS],
                              [args.correspondences, Path(args.correspondences).with_suffix(".json"), args.calibration])
    result, table = curvature_from_csv(args, progress)
    text = _result_text(result, {"source": str(args.correspondences), "image_ids": table.image_ids,
                                 "point_ids": table.point_ids})
    write_outputs(args.out, {"result.json": text, "points.csv": _points_csv(result),
                             "timings.json": _timing_text(result)}, earlier=EARLIER_CURVATURE_OUTPUTS)
    _say(args, _curvature_summary(json.loads(text), args.out, CURVATURE_OUTPUTS), text)
    return _finish(result)


def curvature_from_csv(args, progress=None):
    """Read, check and reconstruct ``args.correspondences`` as ``retinalib curvature`` does; return (result, table).

    ``args`` is the ``curvature`` subcommand's namespace (``retinalib.batch`` parses one per set, so a
    set in a batch gives the same answer as the command). A metric scale not given by the options may
    come from the sidecar's ``baseline_mm`` (+ ``baseline_images``) or ``camera_distance_mm``.
    """
    progress = progress or _Progress(True)
    table = read_correspondences(args.correspondences)
    size = args.image_size
    where = "--image-size"
    sidecar_path = Path(args.correspondences).with_suffix(".json")
    sidecar = read_sidecar(args.correspondences)
    _sidecar_metric(args, sidecar_path, sidecar)
    if size is not None and sidecar.get("image_size") is not None and tuple(size) != tuple(sidecar["image_size"]):
        raise RetinalibError(f"--image-size {size[0]} {size[1]} contradicts {sidecar_path} "
                             f"({sidecar['image_size'][0]} x {sidecar['image_size'][1]})")
    if size is None:
        size = sidecar.get("image_size")
        where = str(sidecar_path)
        if size is None:
            raise RetinalibError(f"{args.correspondences}: image size unknown; pass --image-size W H "
                                 "or put {'image_size': [W, H]} in a JSON sidecar of the same name")
    size = validate_image_size(tuple(size), where)
    table.require_inside(size)
    _validate_curvature_options(args, size, table.image_ids, sidecar.get("focal_px"))
    with progress.stage(f"reconstructing with {args.method or 'persp-caba-ldu'} ({table.n_points} points, "
                        f"{table.n_views} images)"):
        try:
            aperture = None if "aperture" not in sidecar else (*sidecar["aperture"], f"{sidecar_path}")
            if aperture is not None:
                _check_inside_aperture(table.observations_px, aperture)
            result = _reconstruct(args, table, size, sidecar_focal_px=sidecar.get("focal_px"), aperture=aperture)
        except RetinalibError as exc:
            if str(args.correspondences) in str(exc):
                raise
            raise RetinalibError(f"{args.correspondences}: {exc}") from None
    return result, table


def _sidecar_metric(args, sidecar_path: Path, data: dict) -> None:
    """Take a persp method's metric scale from the sidecar ``data`` (:func:`read_sidecar`: ``baseline_mm``,
    ``baseline_images``, ``camera_distance_mm``) when no option gives one."""
    if (args.method or "persp-caba-ldu") not in PERSPECTIVE_PIPELINE_METHODS or not data \
            or args.baseline_mm is not None or args.camera_distance_mm is not None:
        return
    for key in ("baseline_mm", "camera_distance_mm"):
        value = data.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise RetinalibError(f"{sidecar_path}: {key} must be a length in mm, got {value!r}")
    if data.get("baseline_mm") is not None and data.get("camera_distance_mm") is not None:
        raise RetinalibError(f"{sidecar_path}: give one metric scale, baseline_mm or camera_distance_mm, not both")
    images = data.get("baseline_images")
    if images is not None and not (isinstance(images, list) and len(images) == 2
                                   and all(isinstance(v, str) for v in images) and "baseline_mm" in data):
        raise RetinalibError(f"{sidecar_path}: baseline_images must be two image ids and needs baseline_mm, "
                             f"got {images!r}")
    args.baseline_mm, args.camera_distance_mm = data.get("baseline_mm"), data.get("camera_distance_mm")
    args.baseline_images = args.baseline_images or images
    args.metric_source = str(sidecar_path)  # errors in these values name the sidecar, not flags never given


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
    return (f"curvature {curv_text} over the largest chord, {radius}; {d['method']}, {distortion}, "
            f"RMS {d['reprojection_rms_px']:.3g} px over {d['n_points']} points in {d['n_views']} images: {verdict}\n"
            f"wrote {', '.join(str(Path(out) / n) for n in names)}")


def _validate_curvature_options(args, size, image_ids, sidecar_focal_px=None) -> None:
    """Check the camera, metric and method options against the data before any long work starts."""
    method = args.method or "persp-caba-ldu"
    if method in PERSPECTIVE_PIPELINE_METHODS:
        _intrinsics(args, size, sidecar_focal_px)
        _metric(args, image_ids)
    elif getattr(args, "field_deg", None) is not None:
        raise RetinalibError("--field-deg applies to the persp methods (the affine ones estimate no focal length)")
    elif args.focal_px is not None:
        _check_focal(args.focal_px, size)


def _finish(result) -> int:
    """Print the result's warnings (assumptions included) on stderr; return 3 if it is unreliable, else 0."""
    return _verdict_exit(result.reliable, result.warnings, "the result is flagged unreliable", "outputs written")


def _verdict_exit(reliable: bool, warnings_, flagged: str, written: str) -> int:
    """Print each warning on stderr; when not ``reliable`` say so (``flagged``; ``written``) and return 3, else 0."""
    for message in warnings_:
        sys.stderr.write(f"retinalib: warning: {message}\n")
    if not reliable:
        sys.stderr.write(f"retinalib: {flagged} (\"reliable\": false); {written}\n")
        return EXIT_UNRELIABLE
    return 0


def _metric(args, image_ids):
    """Return the MetricScale of --baseline-mm / --camera-distance-mm, or None."""
    from retinalib.pipeline import MetricScale

    source = getattr(args, "metric_source", None)
    name = (lambda key: f"{source}: {key.lstrip('-').replace('-', '_')}") if source else (lambda key: key)
    if args.baseline_mm is not None and args.camera_distance_mm is not None:
        raise RetinalibError("give one metric scale: --baseline-mm or --camera-distance-mm, not both")
    for flag, value in ((name("--baseline-mm"), args.baseline_mm),
                        (name("--camera-distance-mm"), args.camera_distance_mm)):
        if value is not None and not (np.isfinite(value) and 0.01 <= value <= 1000):
            raise RetinalibError(f"{flag} must be a length in mm between 0.01 and 1000, got {value!r}")
    if args.baseline_images is not None and args.baseline_mm is None:
        raise RetinalibError("--baseline-images needs --baseline-mm")
    if args.baseline_mm is not None:
        if not args.baseline_images:
            return MetricScale.baseline(args.baseline_mm)  # on the stereo pair the reconstruction identifies
        views, label = [], name("--baseline-images")
        for image in args.baseline_images:
            if image not in image_ids:
                raise RetinalibError(f"{label}: no image {image!r} (images: {', '.join(image_ids)})")
            views.append(image_ids.index(image))
        if views[0] == views[1]:
            raise RetinalibError(f"{label}: give two different images")
        return MetricScale.baseline(args.baseline_mm, tuple(views))
    if args.camera_distance_mm is not None:
        return MetricScale.camera_distance(args.camera_distance_mm, 0)
    return None


def _reconstruct(args, table, size, sidecar_focal_px=None, aperture=None):
    """Run the perspective (default) or affine pipeline chosen by ``args.method`` on a correspondence table."""
    method = args.method or "persp-caba-ldu"
    if method in PERSPECTIVE_PIPELINE_METHODS:
        intrinsics, source, assumptions, prior = _intrinsics(args, size, sidecar_focal_px, aperture)
        if args.sphere_weight:
            raise RetinalibError("--sphere-weight applies to the affine methods only")
        model = args.distortion_model if args.distortion_model is not None else "auto"
        options = dict(method=method, distortion_model=model,
                       rho=PERSPECTIVE_DEFAULT_RHO if args.rho is None else args.rho,
                       metric=_metric(args, table.image_ids), view_names=table.image_ids)
        if prior is not None:
            return reconstruct_curvature_focal_unknown(table.observations_px, prior, size, **options)
        return reconstruct_curvature_perspective(table.observations_px, intrinsics, focal_source=source,
                                                 assumptions=assumptions, **options)
    if getattr(args, "field_deg", None) is not None:
        raise RetinalibError("--field-deg applies to the persp methods (the affine ones estimate no focal length)")
    if args.calibration:
        raise RetinalibError("--calibration applies to the persp methods; affine methods take --focal-px")
    if args.baseline_mm is not None or args.camera_distance_mm is not None:
        raise RetinalibError("an affine reconstruction has no metric scale: --baseline-mm and --camera-distance-mm "
                             "need a persp method")
    if args.focal_px is None and sidecar_focal_px is not None:
        _check_focal(sidecar_focal_px, size, "the sidecar's focal_px")
        args.focal_px = sidecar_focal_px
    if args.focal_px is not None:
        _check_focal(args.focal_px, size)
    table.require_complete()
    return reconstruct_curvature(table.observations_px, size, method=method,
                                 distortion_model=args.distortion_model or 2,
                                 rho=DEFAULT_RHO if args.rho is None else args.rho,
                                 distortion_scale_px=args.focal_px, sphere_weight=args.sphere_weight, strict=False)


def _result_text(result, extra: dict) -> str:
    return json.dumps(to_jsonable({**result.as_dict(), **extra}), indent=2) + "\n"


def _timing_text(result) -> str:
    """``timings.json``: kept apart from ``result.json`` so that the result is byte-identical across runs."""
    return json.dumps({"runtime_s": result.runtime_s}, indent=2) + "\n"


def _points_csv(result) -> str:
    return format_rows(["X", "Y", "Z"], [tuple(p) for p in result.points])


#: Smaller images cannot show the vessel bifurcations the matcher needs.
MIN_FUNDUS_SIDE_PX = 64


def _run_curvature_images(args) -> int:
    from retinalib.imaging.correspondences import correspondence_rows, overlay_png

    progress = _Progress(args.quiet)
    check_output_folder(args.out, IMAGE_OUTPUTS, overwrite=args.overwrite, earlier=EARLIER_IMAGE_OUTPUTS)
    _refuse_inputs_as_outputs([Path(args.out) / n for n in EARLIER_IMAGE_OUTPUTS], [*args.images, args.calibration])
    result, corr, images, ids, names = curvature_from_images(args, progress)
    text = _result_text(result, {"source_images": dict(zip(ids, names, strict=True)),
                                 "n_correspondences": int(corr.points_px.shape[1])})
    png = overlay_png(images, corr, ids)
    write_outputs(args.out, {"correspondences.csv": format_rows(["point_id", "image_id", "x", "y"],
                                                                correspondence_rows(corr, ids)),
                             "result.json": text, "points.csv": _points_csv(result),
                             "timings.json": _timing_text(result), "overlay.png": png},
                  earlier=EARLIER_IMAGE_OUTPUTS)
    _say(args, _curvature_summary(json.loads(text), args.out, IMAGE_OUTPUTS), text)
    return _finish(result)


def curvature_from_images(args, progress=None):
    """Match and reconstruct the 2-7 ``args.images`` as ``retinalib curvature-images`` does.

    Returns (result, correspondences, images, image ids, file names); ``args`` is the subcommand's namespace.
    """
    from retinalib.imaging.correspondences import find_correspondences
    from retinalib.io import CorrespondenceTable

    from retinalib.sfm.roles import named_fields

    progress = progress or _Progress(True)
    names = [str(p) for p in args.images]
    if not MIN_IMAGES <= len(names) <= MAX_IMAGES:
        raise RetinalibError(f"curvature-images takes {MIN_IMAGES} to {MAX_IMAGES} images of one eye, got {len(names)}")
    images = [_read_image(p) for p in names]
    for name, image in zip(names, images, strict=True):
        if min(image.shape[:2]) < MIN_FUNDUS_SIDE_PX:
            raise RetinalibError(f"{name}: image is {image.shape[1]} x {image.shape[0]} px; a fundus photograph "
                                 f"needs at least {MIN_FUNDUS_SIDE_PX} px per side to show vessel bifurcations")
        if image.shape[:2] != images[0].shape[:2]:
            raise RetinalibError(f"{name}: image is {image.shape[1]} x {image.shape[0]} px, {names[0]} is "
                                 f"{images[0].shape[1]} x {images[0].shape[0]}: the images differ in size (the four views must have one)")
    for a in range(len(images)):
        for b in range(a + 1, len(images)):
            if images[a].shape == images[b].shape and np.array_equal(images[a], images[b]):
                raise RetinalibError(f"{names[a]} and {names[b]} are the same image: {len(names)} different views "
                                     "are needed")
    size = (images[0].shape[1], images[0].shape[0])
    stems = [Path(n).stem.upper() for n in names]
    if named_fields(stems) is not None:  # the file names carry the roles
        twice = next((s for s in stems if stems.count(s) > 1), None)
        if twice is not None:
            raise RetinalibError(f"{', '.join(n for n, s in zip(names, stems) if s == twice)}: two images are named "
                                 f"for role {twice}; one image per role")
        # matching takes the first image as its reference: in the roles' order any order gives one answer
        order = sorted(range(len(names)), key=lambda k: (named_fields([stems[k]])[stems[k]], stems[k]))
        names, images, stems = [names[k] for k in order], [images[k] for k in order], [stems[k] for k in order]
        ids = stems
    elif len(names) == 4:
        ids = ["F1A", "F1B", "F2A", "F2B"]  # the documented order
    else:
        ids = [f"image{k + 1}" for k in range(len(names))]
    _validate_curvature_options(args, size, ids)
    count = {2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven"}[len(names)]
    with progress.stage(f"matching vessel bifurcations across the {count} images"):
        try:
            corr = find_correspondences(images, names=names)
        except RetinalibError as exc:
            raise RetinalibError(f"{', '.join(names)}: {exc}") from None
    table = CorrespondenceTable([str(j) for j in range(corr.points_px.shape[1])], ids, corr.points_px, "images")
    with progress.stage(f"reconstructing with {args.method or 'persp-caba-ldu'} ({table.n_points} points)"):
        result = _reconstruct(args, table, size, aperture=_images_aperture(images, names, args))
    return result, corr, images, ids, names


#: Observations may lie this far outside an aperture (a share of its radius: the edge is blurred) ...
APERTURE_EDGE_SHARE = 0.03
#: ... and this share of them anywhere outside it.
APERTURE_OUTSIDE_SHARE = 0.01


def _check_inside_aperture(observations_px, aperture) -> None:
    """Refuse a sidecar's aperture that the points do not lie in (it sets the camera's prior)."""
    (cx, cy), diameter, where = aperture
    obs = observations_px[np.isfinite(observations_px).all(axis=2)]
    outside = np.hypot(obs[:, 0] - cx, obs[:, 1] - cy) > 0.5 * diameter * (1 + APERTURE_EDGE_SHARE)
    if outside.mean() > APERTURE_OUTSIDE_SHARE:
        raise RetinalibError(f"{where}: {int(outside.sum())} of {len(obs)} observations lie outside the aperture "
                             f"(centre ({cx:g}, {cy:g}), diameter {diameter:g} px): is it the aperture of these images?")


def _images_aperture(images, names, args):
    """Return (centre, diameter px, where) of the images' circular field, or None (then the width is used).

    Only needed without a focal length. The median over the images; each image's own circle is found
    by :func:`retinalib.imaging.aperture.find_aperture`, and an image without one is skipped.
    """
    from retinalib.errors import InputError
    from retinalib.imaging.aperture import find_aperture

    if args.calibration or args.focal_px is not None:
        return None
    found = []
    for name, image in zip(names, images, strict=True):
        try:
            found.append(find_aperture(image, name))
        except InputError:
            continue
    if not found:
        return None
    centre = tuple(float(np.median([a.center_px[i] for a in found])) for i in (0, 1))
    diameter = float(np.median([a.diameter_px for a in found]))
    return centre, diameter, f"found in {len(found)} of {len(images)} images"


def _check_focal(focal_px, size, where: str = "--focal-px") -> None:
    from retinalib.errors import InputError
    from retinalib.sfm.perspective import Intrinsics

    if not (np.isfinite(focal_px) and focal_px > 0):
        raise RetinalibError(f"{where} must be a positive finite number of pixels, got {focal_px!r}")
    try:
        Intrinsics.centred(focal_px, size)
    except InputError as exc:
        raise RetinalibError(f"{where}: {exc}") from None


def _intrinsics(args, size, sidecar_focal_px=None, aperture=None):
    """Return (intrinsics, where the focal length came from, assumptions to report, focal prior or None).

    Without a focal length the prior is the field (``--field-deg``, 30 degrees) over ``aperture``'s
    diameter with the principal point at its centre (``aperture``: (centre (x, y), diameter px,
    where it came from)), else over the image width; the adjustment then estimates f.
    """
    from retinalib.pipeline import FocalPrior
    from retinalib.sfm.perspective import Intrinsics

    if args.calibration and args.focal_px is not None:
        raise RetinalibError("give either --calibration or --focal-px, not both")
    field = getattr(args, "field_deg", None)
    if field is not None and (args.calibration or args.focal_px is not None or sidecar_focal_px is not None):
        given = "--calibration" if args.calibration else "--focal-px" if args.focal_px is not None else \
            "the sidecar's focal_px"
        raise RetinalibError(f"--field-deg sets the prior of a focal length nobody gave: not with --focal-px or "
                             f"--calibration (here {given} gives it)")
    if field is not None and not (np.isfinite(field) and MIN_FIELD_DEG <= field <= MAX_FIELD_DEG):
        raise RetinalibError(f"--field-deg must be between {MIN_FIELD_DEG:g} and {MAX_FIELD_DEG:g} degrees, got "
                             f"{field:g}")
    if args.calibration:
        return Intrinsics.from_json(args.calibration, size), "calibration", (), None
    if args.focal_px is not None:
        _check_focal(args.focal_px, size)
        return Intrinsics.centred(args.focal_px, size), "--focal-px", (), None
    if sidecar_focal_px is not None:
        _check_focal(sidecar_focal_px, size, "the sidecar's focal_px")
        return Intrinsics.centred(sidecar_focal_px, size), "sidecar focal_px", (), None
    field = ASSUMED_FIELD_OF_VIEW_DEG if field is None else field
    if aperture is not None:
        (cx, cy), diameter, where = aperture
        prior = FocalPrior.from_field(field, diameter, (cx, cy), f"assuming a {field:g}-degree field over the "
                                      f"aperture's diameter {diameter:.0f} px ({where}), principal point at its "
                                      f"centre ({cx:.0f}, {cy:.0f})")
    else:
        w, h = size
        prior = FocalPrior.from_field(field, w, ((w - 1) / 2.0, (h - 1) / 2.0),
                                      f"assuming a {field:g}-degree field over the image width {w} px (no aperture "
                                      "known), principal point at the image centre")
    return Intrinsics(prior.focal_px, prior.principal_px, size), "estimated", (), prior


ASSUMED_FIELD_OF_VIEW_DEG = 30.0
#: The fields of view --field-deg accepts (fundus cameras: 20-60 degrees; wide-field ones up to ~200 are
#: not pinhole cameras).
MIN_FIELD_DEG, MAX_FIELD_DEG = 1.0, 170.0


def _read_image(path: str):
    """Return an image as RGB (or grey) uint8 or float, refusing what cannot be a photograph."""
    import cv2

    if not Path(path).is_file():
        raise RetinalibError(f"{path}: cannot read image (no such file)")
    from retinalib.io import quiet_native_stderr

    with quiet_native_stderr():
        # ANYDEPTH | ANYCOLOR: keeps 16-bit and grey images and, unlike IMREAD_UNCHANGED, applies the EXIF
        # orientation, as the calibration's reader does: one pixel frame for every command
        image = cv2.imread(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if image is None:
        raise RetinalibError(f"{path}: cannot read image (corrupt or not an image)")
    if image.dtype == np.uint16:  # 16-bit photographs: keep the top 8 bits, as the matcher expects
        image = (image // 257).astype(np.uint8)
    if np.issubdtype(image.dtype, np.floating) and not np.isfinite(image).all():
        raise RetinalibError(f"{path}: image has NaN or infinite pixels")
    if np.issubdtype(image.dtype, np.floating) and image.size and image.min() >= 0.0 and image.max() <= 1.0:
        image = image * 255.0  # a float image in [0, 1] (TIFF): the commands work in grey levels 0-255
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB if image.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
    return image


def _refuse_inputs_as_outputs(outputs, inputs) -> None:
    """Refuse an output path that names one of the command's input files (it would be destroyed)."""
    sources = {Path(os.path.abspath(p)): str(p) for p in inputs if p}
    for path in outputs:
        key = Path(os.path.abspath(path))
        if key in sources:
            raise RetinalibError(f"--out: writing {path} would replace the input {sources[key]}; choose another "
                                 "output folder or file name")


def _refuse_existing(args, paths: dict) -> None:
    """Refuse to replace existing output files (``{flag: path}``) unless --overwrite was given."""
    for flag, path in paths.items():
        if path is not None and (path.exists() or path.is_symlink()) and not args.overwrite:
            raise RetinalibError(f"{flag} {path}: already exists; pass --overwrite to replace it or choose another "
                                 "name")


def _write_set(files: dict) -> None:
    """Create the folders and write ``{path: text or bytes}`` as one set."""
    for path in files:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_files(files)


def _run_stereo(args) -> int:
    from retinalib.stereo.pair import match_pair
    from retinalib.stereo.pfm import disparity_bytes

    progress = _Progress(args.quiet)
    options = _stereo_options(args)
    out = check_output_file(args.out, "--out", (".pfm", ".npy"))
    sigma_out = check_output_file(args.sigma_out, "--sigma-out", (".pfm", ".npy")) if args.sigma_out else None
    ply_out = check_output_file(args.ply, "--ply", (".ply",)) if args.ply else None
    check_distinct_outputs({"--out": out, "--sigma-out": sigma_out, "--ply": ply_out,
                            "LEFT": Path(args.left), "RIGHT": Path(args.right)})
    _refuse_inputs_as_outputs([p for p in (out, sigma_out, ply_out) if p is not None], [args.calibration])
    _refuse_existing(args, {"--out": out, "--sigma-out": sigma_out, "--ply": ply_out})
    if args.ply and not args.calibration:
        raise RetinalibError("--ply needs --calibration (focal length and baseline)")
    rig = None
    if args.calibration:
        from retinalib.stereo.calibration import RigCalibration, row_matching_problem

        rig = RigCalibration.from_json(args.calibration)
        problem = row_matching_problem(rig, f"--calibration {args.calibration}")
        if problem:
            raise RetinalibError(problem)
    left, right = _read_image(args.left), _read_image(args.right)
    if left.ndim != right.ndim:  # one grey, one colour: match on grey levels, as the matcher does anyway
        import cv2

        left, right = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) if im.ndim == 3 else im for im in (left, right))
    if left.shape[:2] != right.shape[:2]:
        raise RetinalibError(f"{args.left} and {args.right}: the images differ in size ({left.shape[1]} x "
                             f"{left.shape[0]} and {right.shape[1]} x {right.shape[0]}); a stereo pair has one size")
    if rig is not None and tuple(left.shape[1::-1]) != tuple(rig.image_size):
        raise RetinalibError(f"{args.left}: image is {left.shape[1]} x {left.shape[0]}, the calibration is for "
                             f"{rig.image_size[0]} x {rig.image_size[1]}")
    _check_stereo_windows(args, options, left.shape[:2])
    span = f"{args.min_disparity}-{args.min_disparity + args.max_disparity - 1}"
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
        from retinalib.ply import ply_bytes

        pts = pair.points_left_camera().reshape(-1, 3)
        image = pair.left if pair.left.ndim == 3 else np.repeat(pair.left[..., None], 3, axis=2)
        keep = np.isfinite(pts).all(axis=1)
        colour = np.asarray(image).reshape(-1, image.shape[-1])[keep, :3].astype(np.uint8)
        pts = pts[keep]
        n_points = len(pts)
        files[ply_out] = ply_bytes({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "red": colour[:, 0],
                                    "green": colour[:, 1], "blue": colour[:, 2]},
                                   comments=["retinalib stereo cloud", f"frame: {pair.frame}",
                                             f"length_unit: {pair.length_unit}"])
    _write_set(files)
    valid = np.isfinite(disp)
    finite_sigma = sigma_px[np.isfinite(sigma_px)]
    report = {"out": str(out), "sigma_out": None if sigma_out is None else str(sigma_out),
              "ply": None if ply_out is None else str(ply_out), "n_ply_points": n_points,
              "ply_frame": None if ply_out is None else pair.frame,
              "length_unit": None if rig is None else pair.length_unit,
              "disparity_frame": "rectified left image" if rig is not None else "left image (given rectified)",
              "shape": list(disp.shape), "density": float(valid.mean()),
              "median_sigma_px": float(np.median(finite_sigma)) if finite_sigma.size else None,
              "mode": args.mode, "min_disparity": args.min_disparity, "max_disparity": args.max_disparity,
              "rectified": rig is not None, "options": options.as_dict(),
              "reliable": pair.reliable, "warnings": pair.warnings}
    sigma_text = "" if report["median_sigma_px"] is None else f", median sigma {report['median_sigma_px']:.2g} px"
    written = ", ".join(str(p) for p in files)
    _say(args, f"disparity for {valid.mean():.1%} of the {disp.shape[1]} x {disp.shape[0]} px left image{sigma_text} "
               f"({args.mode} mode{', rectified with ' + str(args.calibration) if rig is not None else ''}): "
               f"{'reliable' if pair.reliable else 'UNRELIABLE (see the warnings)'}\n"
               f"wrote {written}", report)
    return _verdict_exit(pair.reliable, pair.warnings, "the disparity map is flagged unreliable", "outputs written")


def _stereo_options(args):
    """The ``stereo`` flags as one :class:`StereoOptions` (the mode's preset where a flag is not given)."""
    from retinalib.stereo.options import StereoOptions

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
    from retinalib.metrics import middlebury_metrics
    from retinalib.stereo.pfm import read_disparity

    estimate, truth = read_disparity(args.disparity), read_disparity(args.ground_truth)
    if estimate.shape != truth.shape:
        raise RetinalibError(f"{args.disparity} ({estimate.shape[1]} x {estimate.shape[0]}) and {args.ground_truth} "
                             f"({truth.shape[1]} x {truth.shape[0]}) differ in size")
    try:
        metrics = middlebury_metrics(estimate, truth, scale=args.scale)
    except RetinalibError as exc:
        raise RetinalibError(f"{args.disparity} against {args.ground_truth}: {exc}") from None
    sys.stdout.write(_json_text({"disparity": str(args.disparity), "ground_truth": str(args.ground_truth),
                                 "scale": args.scale, **_labelled_metrics(metrics), "legend": STEREO_EVAL_LEGEND}))
    return 0


def _pattern(text: str) -> tuple[int, int]:
    from retinalib.stereo.calibration import PATTERN_SIDE_RANGE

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
    from retinalib.stereo.calibration import calibrate_camera, calibration_warnings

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
    from retinalib.stereo.calibration import calibrate_rig, rig_warnings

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


#: SceneConfig fields and the synth options that set them.
SYNTH_OPTIONS = {"arc_deg": "--arc-deg", "n_points": "--n-points", "noise_px": "--noise-px",
                 "distortion_k": "--distortion", "field_of_view_deg": "--field-of-view-deg"}


def _run_synth(args) -> int:
    from retinalib.synthetic.scene import SCENE_FILES, SceneConfig, in_frame_observations, make_scene, save_scene

    check_output_folder(args.out, SCENE_FILES, overwrite=args.overwrite)
    k = PAPER_DISTORTION_K if args.paper_distortion else (args.distortion or (0.0,) * 5)
    config = _named_options(SYNTH_OPTIONS, SceneConfig, arc_deg=args.arc_deg, n_points=args.n_points,
                            noise_px=args.noise_px, distortion_k=tuple(k), camera_model=args.camera_model,
                            field_of_view_deg=args.field_of_view_deg)
    scene = make_scene(config, args.seed)
    kept = np.isfinite(in_frame_observations(scene)).all(axis=2)
    if not args.keep_outside_frame and int(kept.any(axis=0).sum()) < 6:
        raise RetinalibError(f"--arc-deg {args.arc_deg:g} / --field-of-view-deg {args.field_of_view_deg:g}: only "
                             f"{int(kept.any(axis=0).sum())} points are seen inside two images; widen the field of "
                             "view or use --keep-outside-frame")
    out = save_scene(scene, args.out, in_frame_only=not args.keep_outside_frame, overwrite=args.overwrite)
    corr = out / "correspondences.csv"
    w, h = config.image_size_px
    if args.keep_outside_frame:
        seen = f"all {scene.observations_px.shape[0] * config.n_points} observations written " \
               f"({scene.fraction_in_frame():.0%} inside the frames)"
    else:
        seen = (f"{int(kept.sum())} of {kept.size} observations lie inside the {w} x {h} frames "
                f"({int(kept.any(axis=0).sum())} of {config.n_points} points seen in at least two views)")
    manifest = json.loads((out / "manifest.json").read_text())
    baseline_mm = float(np.linalg.norm(scene.cameras[0].center_mm - scene.cameras[1].center_mm))
    _say(args, f"synthetic ETDRS set: {seen}; focal length {config.focal_px:.2f} px and the image size are in "
               f"{corr.with_suffix('.json')}; true radius {scene.true_radius_mm:g} mm, baseline of the first two "
               f"views {baseline_mm:.4g} mm\n"
               f"wrote {', '.join(str(out / n) for n in SCENE_FILES)}\n"
               f"next: retinalib curvature {corr} --baseline-mm {baseline_mm:.4g} --baseline-images 0 1 "
               f"--out {out / 'result'}", manifest)
    return 0


FUNDUS_FILES = ("F1A.png", "F1B.png", "F2A.png", "F2B.png", "rig_F1.json", "manifest.json")


def _run_synth_fundus(args) -> int:
    import cv2

    from retinalib.synthetic.fundus import EyeModel, make_fundus_eye, stereo_rig

    progress = _Progress(args.quiet)
    check_output_folder(args.out, FUNDUS_FILES, overwrite=args.overwrite, earlier=FUNDUS_FILES)
    if not 9.0 <= args.radius_mm <= 15.0:
        raise RetinalibError(f"--radius-mm must be between 9 and 15 mm (a human eye), got {args.radius_mm:g}")
    if not 600 <= args.image_size_px <= 2000:
        raise RetinalibError(f"--image-size-px must be between 600 and 2000 (smaller views show too few vessel "
                             f"bifurcations), got {args.image_size_px}")
    k = PAPER_DISTORTION_K if args.paper_distortion else (0.0,) * 5
    fundus = make_fundus_eye(EyeModel.sphere(args.radius_mm), k, image_size=(args.image_size_px,) * 2)
    files = {}
    with progress.stage("rendering four fundus views"):
        for view, name in enumerate(FUNDUS_FILES[:4]):
            image = fundus.render(view, np.random.default_rng([args.seed, view]))
            ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            files[name] = png.tobytes()
    focal = fundus.cameras[0].focal_px
    rig = stereo_rig(fundus, 0, 1)
    files["rig_F1.json"] = rig.to_json()
    from retinalib.stereo.calibration import rectify
    from retinalib.synthetic.fundus import true_rectified_disparity

    truth = true_rectified_disparity(fundus, rectify(rig))
    truth = truth[np.isfinite(truth)]
    d_lo, d_hi = int(np.floor(truth.min())) - 4, int(np.ceil(truth.max())) + 4
    manifest = {"kind": "retinalib rendered fundus eye", "retinalib_version": __version__, "seed": args.seed,
                "true_radius_mm": args.radius_mm, "image_size": [args.image_size_px] * 2, "focal_px": focal,
                "distortion_k": list(k), "views": list(FUNDUS_FILES[:4]),
                "rectified_disparity_range_F1_px": [d_lo, d_hi],
                "baseline_F1A_F1B_mm": float(np.linalg.norm(fundus.cameras[0].center_mm - fundus.cameras[1].center_mm)),
                "cameras": [{"rotation": c.rotation.tolist(), "center_mm": c.center_mm.tolist()}
                            for c in fundus.cameras]}
    files["manifest.json"] = _json_text(manifest)
    write_outputs(args.out, files, earlier=FUNDUS_FILES)
    out = Path(args.out)
    views = " ".join(str(out / n) for n in FUNDUS_FILES[:4])
    _say(args, f"rendered a {args.radius_mm:g} mm model eye: four {args.image_size_px} x {args.image_size_px} px "
               f"views, focal length {focal:.2f} px, F1A-F1B baseline {manifest['baseline_F1A_F1B_mm']:.3g} mm\n"
               f"wrote {', '.join(str(out / n) for n in FUNDUS_FILES)}\n"
               f"next: retinalib curvature-images {views} --focal-px {focal:.2f} "
               f"--baseline-mm {manifest['baseline_F1A_F1B_mm']:.4g} --out {out / 'result'}\n"
               f"next: retinalib stereo {out / 'F1A.png'} {out / 'F1B.png'} --calibration {out / 'rig_F1.json'} "
               f"--min-disparity {d_lo} --max-disparity {d_hi - d_lo + 1} --out {out / 'F1_disparity.pfm'} "
               f"--ply {out / 'F1.ply'}", manifest)
    return 0


def _opencv_error():
    import cv2

    return cv2.error


def _interrupted(signum, frame):  # pragma: no cover - exercised by a subprocess test
    """SIGINT handler of the command: end at once with exit code 130.

    Outputs are only written inside :func:`retinalib.io.write_files`, which holds SIGINT back,
    so at any moment this runs nothing is half-written. Exiting here (``os._exit``) rather than
    raising ``KeyboardInterrupt`` matters: an exception raised while numba loads or runs a
    compiled kernel can leave its worker threads in a state where Python's shutdown segfaults.
    """
    from retinalib import io as outputs

    try:
        sys.stdout.flush()
    except (OSError, ValueError):
        pass
    done = "the outputs were written before it" if outputs.OUTPUTS_WRITTEN else "no output written"
    os.write(_STDERR_FD if _STDERR_FD is not None else 2, f"\nretinalib: interrupted (Ctrl-C); {done}\n".encode())
    os._exit(EXIT_INTERRUPTED)


#: A copy of stderr taken when the command starts: the interrupt message is seen even while a C
#: library's chatter is being sent to /dev/null.
_STDERR_FD = None


def main(argv=None) -> int:
    """Run the command line; return the exit code (130 after Ctrl-C, with no partial output files)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # usage errors (one line, exit 2), --help and --version
        return int(exc.code or 0)
    global _STDERR_FD
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = None
    if in_main_thread:
        if _STDERR_FD is None:
            _STDERR_FD = os.dup(2)
        previous = signal.signal(signal.SIGINT, _interrupted)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # numerical warnings are reported in the outputs
            return COMMANDS[args.command](args)
    except KeyboardInterrupt:  # raised before our handler was installed, or by a caller's own handler
        sys.stderr.write("\nretinalib: interrupted (Ctrl-C); no output written\n")
        return EXIT_INTERRUPTED
    except (RetinalibError, OSError, _opencv_error()) as exc:
        message = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        sys.stderr.write(f"retinalib: error: {message}\n")
        return EXIT_INPUT
    except MemoryError:
        sys.stderr.write("retinalib: error: out of memory (is an input far larger than intended?)\n")
        return EXIT_INPUT
    except Exception as exc:  # a bug, not bad input: say so (RETINALIB_DEBUG=1 shows the traceback)
        if os.environ.get("RETINALIB_DEBUG"):
            raise
        message = str(exc).splitlines()[0] if str(exc) else ""
        sys.stderr.write(f"retinalib: internal error (please report it): {exc.__class__.__name__}: {message}\n")
        return EXIT_INTERNAL
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


def _run_synth_house(args) -> int:
    from retinalib import cli_sequence

    return cli_sequence.run_synth_house(args, _Progress(args.quiet), _say, _json_text, write_outputs,
                                        check_output_folder)


def _run_fuse(args) -> int:
    from retinalib import cli_sequence

    return cli_sequence.run_fuse(args, _Progress(args.quiet), _say, _json_text, _read_image, write_outputs,
                                 check_output_folder, _verdict_exit)


COMMANDS = {"curvature": _run_curvature, "curvature-images": _run_curvature_images, "stereo": _run_stereo,
            "stereo-eval": _run_stereo_eval, "calibrate": _run_calibrate, "calibrate-rig": _run_calibrate_rig,
            "synth": _run_synth, "synth-fundus": _run_synth_fundus, "synth-house": _run_synth_house,
            "fuse": _run_fuse}


def run() -> None:
    """Console entry point: exit with :func:`main`'s code."""
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    run()
