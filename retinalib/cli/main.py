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
import os
import signal
import sys
import threading
import warnings

from retinalib._version import __version__
from retinalib.cli.common import (
    EXIT_CODES_HELP,
    EXIT_INPUT,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    _finite_float,
    _json_text,
    _length_unit,
    _output_options,
    _Parser,
    _plain_int,
    _plain_non_negative_int,
    _plain_positive_int,
    _positive_float,
    _preview_option,
    _Progress,
    _say,
    _square_size,
    _strictly_positive_float,
    _verdict_exit,
)
from retinalib.cli.curvature import _curvature_options, _run_curvature, _run_curvature_images
from retinalib.cli.stereo import _run_calibrate, _run_calibrate_rig, _run_stereo, _run_stereo_eval
from retinalib.cli.synth import _run_example_stereo, _run_synth, _run_synth_fundus
from retinalib.errors import RetinalibError, naming_flags
from retinalib.geometry.distortion import PAPER_DISTORTION_K
from retinalib.io.files import (
    check_output_folder,
    single_writer,
    write_outputs,
)
from retinalib.io.images import read_image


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
                    help="folder for correspondences.csv, overlay.png, result.json, points.csv, timings.json, preview.png")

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
    _preview_option(st, "NAME_preview.png beside --out (the pair as matched, disparity and sigma in colour)")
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
    sf.add_argument("--radius-mm", type=_finite_float, default=None,
                    help="radius of the spherical model retina in mm, 9 to 15 (default 12; pinhole eye only)")
    sf.add_argument("--eye-model", choices=("pinhole", "navarro"), default="pinhole",
                    help="pinhole: a camera at the eye's nodal point with a lens distortion (default); navarro: a "
                         "fundus camera looking through the ray-traced Escudero-Sanz & Navarro (1999) eye, 543 nm")
    sf.add_argument("--image-size-px", type=_plain_positive_int, default=1000,
                    help="side of the square images in px, 600 to 2000 (default 1000; smaller views show too few "
                         "vessel bifurcations for curvature-images)")
    sf.add_argument("--paper-distortion", action="store_true",
                    help=f"render through the paper's lens distortion k = {list(PAPER_DISTORTION_K)}")
    sf.add_argument("--seed", type=_plain_non_negative_int, default=0, help="random seed of the sensor noise")
    _output_options(sf)
    ex = sub.add_parser("example-stereo", help="write a real rectified stereo pair with its ground truth (scikit-image's "
                                               "Middlebury Motorcycle, offline) to try stereo and stereo-eval on")
    ex.add_argument("--out", required=True, help="folder for left.png, right.png, gt.pfm (disparity, inf where unknown)")
    _output_options(ex)
    from retinalib.cli import batch as cli_batch
    from retinalib.cli import sequence as cli_sequence

    cli_sequence.add_parsers(sub, _output_options, _plain_positive_int, _finite_float)
    cli_batch.add_parsers(sub, COMMANDS)
    return parser


def _opencv_error():
    import cv2

    return cv2.error


def _interrupted(signum, frame):  # pragma: no cover - exercised by a subprocess test
    """SIGINT handler of the command: end at once with exit code 130.

    Outputs are only written inside :func:`retinalib.io.files.write_files`, which holds SIGINT back,
    so at any moment this runs nothing is half-written. Exiting here (``os._exit``) rather than
    raising ``KeyboardInterrupt`` matters: an exception raised while numba loads or runs a
    compiled kernel can leave its worker threads in a state where Python's shutdown segfaults.
    """
    from retinalib.io import files as outputs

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
    except KeyboardInterrupt:  # before the handler below: nothing has started
        sys.stderr.write("\nretinalib: interrupted (Ctrl-C); no output written\n")
        return EXIT_INTERRUPTED
    global _STDERR_FD
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = None
    if in_main_thread:
        if _STDERR_FD is None:
            _STDERR_FD = os.dup(2)
        previous = signal.signal(signal.SIGINT, _interrupted)
    try:
        with warnings.catch_warnings(), naming_flags(), single_writer():  # flags named; one writer per output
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
    from retinalib.cli import sequence as cli_sequence

    return cli_sequence.run_synth_house(args, _Progress(args.quiet), _say, _json_text, write_outputs,
                                        check_output_folder)


def _run_fuse(args) -> int:
    from retinalib.cli import sequence as cli_sequence

    return cli_sequence.run_fuse(args, _Progress(args.quiet), _say, _json_text, read_image, write_outputs,
                                 check_output_folder, _verdict_exit)


COMMANDS = {"curvature": _run_curvature, "curvature-images": _run_curvature_images, "stereo": _run_stereo,
            "stereo-eval": _run_stereo_eval, "calibrate": _run_calibrate, "calibrate-rig": _run_calibrate_rig,
            "synth": _run_synth, "synth-fundus": _run_synth_fundus, "synth-house": _run_synth_house,
            "fuse": _run_fuse, "example-stereo": _run_example_stereo}


def run() -> None:
    """Console entry point: exit with :func:`main`'s code."""
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    run()
