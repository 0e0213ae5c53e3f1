"""The ``retinalib`` command.

Errors in the input become one line on stderr and exit code 2, with no traceback and no
output files: results are computed in full before anything is written, and every file
is written atomically.
"""

from __future__ import annotations

import argparse
import json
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

EXIT_INPUT = 2


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose usage errors are one line and exit 2."""

    def error(self, message):
        self.exit(EXIT_INPUT, f"{self.prog}: error: {message}\n")


def _positive_float(text):
    value = float(text)
    if not np.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def _distortion_model(text):
    if text == "auto":
        return text
    if text in {"1", "2", "3", "4", "5"}:
        return int(text)
    raise argparse.ArgumentTypeError(f"expected 1..5 or auto, got {text!r}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="retinalib", description="Retinal curvature by structure from motion, and dense stereo.")
    parser.add_argument("--version", action="version", version=f"retinalib {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    c = sub.add_parser("curvature", help="curvature from a correspondence CSV (point_id,image_id,x,y)")
    c.add_argument("correspondences", help="CSV with header point_id,image_id,x,y")
    c.add_argument("--image-size", nargs=2, type=int, metavar=("W", "H"),
                   help="image size in pixels (else read from a JSON sidecar CORR.json: {'image_size': [W, H]})")
    c.add_argument("--method", choices=PIPELINE_METHODS + PERSPECTIVE_PIPELINE_METHODS, default="caba-ldu",
                   help="affine: none (factorization only), aba, caba, caba-ldu (default); calibrated "
                        "perspective (needs --focal-px or --calibration): persp, persp-caba, persp-caba-ldu")
    c.add_argument("--distortion-model", type=_distortion_model, default=None, metavar="1..5|auto",
                   help="LDU model of table I, or auto (lowest BIC); default 2 for caba-ldu (the paper's), "
                        "auto for persp-caba-ldu")
    c.add_argument("--calibration", default=None,
                   help="calibration JSON (camera_matrix, or focal_px + principal_px; image_size) for persp methods")
    c.add_argument("--rho", type=_positive_float, default=1.0, help="weight of the ellipsoid prior (default 1)")
    c.add_argument("--sphere-weight", type=_positive_float, default=0.0,
                   help="weight of the sphere constraint in the Euclidean upgrade (default 0: eq. 16 alone)")
    c.add_argument("--focal-px", type=float, default=None,
                   help="focal length in pixels: the camera's for persp methods, the distortion normalisation "
                        "for affine ones (default there: focal length of a 30-degree field)")
    c.add_argument("--out", required=True, help="output folder for result.json and points.csv")

    ci = sub.add_parser("curvature-images", help="curvature from the four ETDRS images (F1A F1B F2A F2B)")
    ci.add_argument("images", nargs=4, metavar="IMAGE", help="F1A F1B F2A F2B")
    ci.add_argument("--method", choices=PIPELINE_METHODS + PERSPECTIVE_PIPELINE_METHODS, default="caba-ldu",
                    help="as for curvature; persp* need --calibration or --focal-px")
    ci.add_argument("--distortion-model", type=_distortion_model, default=None, metavar="1..5|auto")
    ci.add_argument("--calibration", default=None, help="camera calibration JSON (from `retinalib calibrate`)")
    ci.add_argument("--focal-px", type=float, default=None)
    ci.add_argument("--rho", type=_positive_float, default=1.0)
    ci.add_argument("--sphere-weight", type=_positive_float, default=0.0)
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
    g = s.add_mutually_exclusive_group()
    g.add_argument("--distortion", nargs=5, type=float, metavar="K", help="kc1..kc5")
    g.add_argument("--paper-distortion", action="store_true", help=f"use the paper's k = {list(PAPER_DISTORTION_K)}")
    return parser


def _run_curvature(args) -> int:
    table = read_correspondences(args.correspondences)
    size = args.image_size
    if size is None:
        size = read_image_size_sidecar(args.correspondences)
        if size is None:
            raise RetinalibError(f"{args.correspondences}: image size unknown; pass --image-size W H "
                                 "or put {'image_size': [W, H]} in a JSON sidecar of the same name")
    size = validate_image_size(tuple(size))
    if args.focal_px is not None and not (np.isfinite(args.focal_px) and args.focal_px > 0):
        raise RetinalibError(f"--focal-px must be a positive number, got {args.focal_px}")
    result = _reconstruct(args, table.observations_px, size)
    text = _result_text(result, {"source": str(args.correspondences), "image_ids": table.image_ids,
                                 "point_ids": table.point_ids})
    write_outputs(args.out, {"result.json": text, "points.csv": _points_csv(result)})
    sys.stdout.write(text)
    return 0


def _reconstruct(args, observations_px, size):
    """Run the affine or perspective pipeline chosen by ``args.method``."""
    if args.method in PERSPECTIVE_PIPELINE_METHODS:
        intrinsics = _intrinsics(args, size)
        return reconstruct_curvature_perspective(observations_px, intrinsics, method=args.method,
                                                 distortion_model=args.distortion_model or "auto", rho=args.rho)
    if args.calibration:
        raise RetinalibError("--calibration applies to the persp methods; affine methods take --focal-px")
    return reconstruct_curvature(observations_px, size, method=args.method,
                                 distortion_model=args.distortion_model or 2, rho=args.rho,
                                 distortion_scale_px=args.focal_px, sphere_weight=args.sphere_weight)


def _result_text(result, extra: dict) -> str:
    return json.dumps(to_jsonable({**result.as_dict(), **extra}), indent=2) + "\n"


def _points_csv(result) -> str:
    return format_rows(["X", "Y", "Z"], [tuple(p) for p in result.points])


def _run_curvature_images(args) -> int:
    from retinalib.imaging.correspondences import correspondence_rows, find_correspondences, overlay_png
    from retinalib.plotting import _atomic_bytes

    names = [str(p) for p in args.images]
    images = [_read_image(p) for p in names]
    corr = find_correspondences(images, names=names)
    size = (images[0].shape[1], images[0].shape[0])
    result = _reconstruct(args, corr.points_px, size)
    ids = ["F1A", "F1B", "F2A", "F2B"]
    text = _result_text(result, {"source_images": dict(zip(ids, names, strict=True)),
                                 "n_correspondences": int(corr.points_px.shape[1])})
    png = overlay_png(images, corr, ids)
    write_outputs(args.out, {"correspondences.csv": format_rows(["point_id", "image_id", "x", "y"],
                                                                correspondence_rows(corr, ids)),
                             "result.json": text, "points.csv": _points_csv(result)})
    _atomic_bytes(Path(args.out) / "overlay.png", png)
    sys.stdout.write(text)
    return 0


def _intrinsics(args, size):
    from retinalib.sfm.perspective import Intrinsics

    if args.calibration and args.focal_px is not None:
        raise RetinalibError("give either --calibration or --focal-px, not both")
    if args.calibration:
        return Intrinsics.from_json(args.calibration, size)
    if args.focal_px is None:
        raise RetinalibError(f"method {args.method} needs the camera's focal length: --focal-px F or "
                             "--calibration calib.json")
    return Intrinsics.centred(args.focal_px, size)


def _read_image(path: str):
    import cv2

    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise RetinalibError(f"{path}: cannot read image (missing, corrupt or not an image)")
    if image.ndim == 3:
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

        from retinalib.plotting import _atomic_bytes

        buf = io.BytesIO()
        np.save(buf, image, allow_pickle=False)
        _atomic_bytes(path, buf.getvalue())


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
                         distortion_k=tuple(k), camera_model=args.camera_model)
    out = save_scene(make_scene(config, args.seed), args.out)
    print(f"wrote {out / 'correspondences.csv'}, {out / 'truth_points.csv'}, {out / 'manifest.json'}")
    return 0


def _opencv_error():
    import cv2

    return cv2.error


def main(argv=None) -> int:
    """Run the command line; return the exit code."""
    args = build_parser().parse_args(argv)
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
    except (RetinalibError, ValueError, OSError, _opencv_error()) as exc:
        message = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        sys.stderr.write(f"retinalib: error: {message}\n")
        return EXIT_INPUT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
