"""The stereo-sequence subcommands: ``synth-house`` and ``fuse`` (Koch 1995, §3.3-§4).

A sequence folder holds frames ``NN_left.png`` / ``NN_right.png`` (NN = 00, 01, ... without
gaps) and is fused into one model with ``retinalib fuse SEQUENCE_DIR --calibration rig.json
--out DIR [--poses poses.json]``. Registered into :mod:`retinalib.cli` by :func:`add_parsers`.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from retinalib.errors import RetinalibError
from retinalib.findings import present

FRAME_PATTERN = re.compile(r"^(\d+)_(left|right)\.png$")
FUSE_OUTPUTS = ("model.ply", "model_mesh.ply", "model.obj", "model.mtl", "model_texture.png", "poses.json",
                "frames.csv", "preview.png")
HOUSE_FILES = ("rig.json", "poses_true.json", "manifest.json")


def add_parsers(sub, output_options, positive_int, finite_float) -> None:
    """Add ``synth-house`` and ``fuse`` to the command line's subparsers."""
    sh = sub.add_parser("synth-house", help="render a synthetic stereo sequence (a turning house) with its truth")
    sh.add_argument("--out", required=True, help="folder for NN_left.png, NN_right.png, rig.json, poses_true.json, "
                                                 "manifest.json")
    sh.add_argument("--frames", type=positive_int, default=9, help="number of frames, 2 to 60 (default 9)")
    sh.add_argument("--width-px", type=positive_int, default=640,
                    help="image width in px, 160 to 1280 (height 3/4 of it; default 640)")
    sh.add_argument("--step-deg", type=finite_float, default=4.0,
                    help="turn of the object per frame in degrees, -20 to 20 (default 4, Koch's)")
    sh.add_argument("--seed", type=positive_int, default=1, help="seed of the textures (default 1)")
    output_options(sh)

    fu = sub.add_parser("fuse", help="fuse a rectified or calibrated stereo sequence into one model (Kalman)")
    fu.add_argument("sequence", help="folder of NN_left.png / NN_right.png frames (NN = 00, 01, ...)")
    fu.add_argument("--calibration", required=True,
                    help="rig.json from calibrate-rig (or synth-house): the frames are rectified with it; lengths "
                         "are in its translation's unit (mm for a rig calibrated with a square size in mm)")
    fu.add_argument("--out", required=True, help="folder for model.ply (all fused vertices), model_mesh.ply and "
                                                 "model.obj/.mtl/_texture.png (frame 0's textured wire-frame), "
                                                 "poses.json, frames.csv, preview.png")
    fu.add_argument("--poses", default=None,
                    help="known poses (JSON: {\"frames\": [{\"rotation\": 3x3, \"translation\": 3}, ...]}: world -> "
                         "left camera of each frame, X_k = R_k X + t_k, in the rig's unit; any world frame, the model "
                         "is in frame 0's); without it the motion is tracked from the images")
    fu.add_argument("--boundary-fusion", action="store_true",
                    help="grow the wire-frame at its open boundaries with every frame (Koch 1995, section 4.3): each "
                         "frame's new surface is triangulated and zipped onto the mesh, so views all round the object "
                         "close it; model_mesh.ply is then this grown mesh (every frame's triangles, no texture) "
                         "instead of frame 0's wire-frame, with each vertex's sigma and the frame that created it; "
                         "model.obj stays frame 0's textured wire-frame; model.ply holds the fused vertices (a new one only where a triangle uses it); "
                         "after the last frame the narrow gaps no view saw into (slits along a ridge or a corner) are "
                         "bridged between measured vertices (a ragged border trimmed first where that lets a slit "
                         "close; poses.json counts the triangles bridged and trimmed), wide openings (surface never "
                         "seen) stay open")
    fu.add_argument("--keep-gaps", action="store_true",
                    help="with --boundary-fusion: leave the narrow gaps open (no triangle that no view measured)")
    fu.add_argument("--depth-range", nargs=2, type=finite_float, default=None, metavar=("NEAR", "FAR"),
                    help="depths the scene spans, in the rig's unit: sets the disparity search (default: found "
                         "from the first pair by a coarse OpenCV SGBM)")
    from retinalib.cli.common import _preview_option

    _preview_option(fu, "preview.png (the model seen from frame 0's left camera, per frame the vertices fused, "
                        "added and gated)")
    output_options(fu)


def _frames(folder: Path) -> list[tuple[Path, Path]]:
    """Return the (left, right) paths of a sequence folder, refusing gaps and missing halves."""
    if not folder.is_dir():
        raise RetinalibError(f"{folder}: no such folder (a sequence is a folder of NN_left.png / NN_right.png)")
    found = {}
    for path in sorted(folder.iterdir()):
        m = FRAME_PATTERN.match(path.name)
        if m:
            sides = found.setdefault(int(m.group(1)), {})
            if m.group(2) in sides:
                raise RetinalibError(f"{folder}: {sides[m.group(2)].name} and {path.name} are both frame "
                                     f"{int(m.group(1)):02d}'s {m.group(2)} image; keep one")
            sides[m.group(2)] = path
    if len(found) < 2:
        raise RetinalibError(f"{folder}: a sequence needs at least 2 frames NN_left.png / NN_right.png, "
                             f"found {len(found)}")
    numbers = sorted(found)
    gap = next((a + 1 for a, b in zip(numbers, numbers[1:]) if b != a + 1), None)  # no range(): numbers may be huge
    if gap is not None:
        raise RetinalibError(f"{folder}: frame {gap:02d} is missing (frames {numbers[0]:02d}..{numbers[-1]:02d} "
                             "must have no gaps)")
    for n in numbers:
        for side in ("left", "right"):
            if side not in found[n]:
                raise RetinalibError(f"{folder}: frame {n:02d} has no {side} image ({n:02d}_{side}.png)")
    return [(found[n]["left"], found[n]["right"]) for n in numbers]


def _frame_comments(frame: str, unit: str) -> list[str]:
    """The PLY / OBJ header lines that name a file's frame and length unit."""
    from retinalib.geometry.pose import CAMERA_AXES

    return [f"frame: {frame} ({CAMERA_AXES})", f"length_unit: {unit}"]


def _model_ply(result) -> bytes:
    """Binary PLY of the fused vertices in frame 0's left camera with each one's stated depth sigma and its parts."""
    from retinalib.io.mesh import points_ply

    pts, model = result.points(), result.model
    sys_sigma = np.zeros(len(pts)) if result.systematic_sigma is None else result.systematic_sigma
    return points_ply(pts, properties={"sigma": result.sigma, "sigma_random": np.sqrt(model.variance),
                                       "sigma_common": model.bias_sigma, "sigma_rig": sys_sigma,
                                       "measurements": model.n_measurements.astype(np.int32)},
                      comments=["retinalib fused model: vertices with the standard deviation of their depth (sigma = "
                                "the fused random part, the matching's part common to all frames and the rig's "
                                "calibration part together)", *_frame_comments(result.frame, result.rig.unit)])


def _grown_mesh_ply(result) -> bytes:
    """Binary PLY of the mesh grown at its open boundaries (Koch §4.3) in frame 0's left camera: vertices with their
    stated depth sigma and the frame that created them, triangles."""
    from retinalib.dense.sequence.boundary import compact
    from retinalib.dense.sequence.pipeline import model_mesh
    from retinalib.io.mesh import points_ply

    mesh = model_mesh(result)
    index = compact(result.mesh)[2]
    return points_ply(mesh.points, mesh.faces, properties={"sigma": result.sigma[index],
                                                            "frame": np.asarray(mesh.segment, np.int32)},
                      comments=["retinalib model grown at its open boundaries (Koch 1995, section 4.3): triangles "
                                "from every frame, sigma = each vertex's stated depth standard deviation, frame = "
                                "the frame that created it", *_frame_comments(result.frame, result.rig.unit)])


def _read_poses(path: str, n_frames: int):
    """The ``--poses`` file's poses, world -> each frame's left camera (checked; converted by fuse_sequence)."""
    from retinalib.dense.sequence.pipeline import checked_pose
    from retinalib.errors import InputError

    from retinalib.validation import read_text_input

    text = read_text_input(path, "--poses file", max_bytes=16 << 20)
    try:
        data = json.loads(text)
        frames = data["frames"]
        raw = [(f["rotation"], f["translation"]) for f in frames]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RetinalibError(f"--poses {path}: not a poses JSON ({exc.__class__.__name__}: {exc})") from None
    if len(raw) != n_frames:
        raise RetinalibError(f"--poses {path}: {len(raw)} poses for {n_frames} frames")
    numbers = [f.get("frame") for f in frames if isinstance(f, dict)]
    if all(isinstance(v, int) and not isinstance(v, bool) for v in numbers) and numbers != list(range(n_frames)):
        raise RetinalibError(f"--poses {path}: the poses are numbered {numbers[:6]}{'...' if n_frames > 6 else ''}, "
                             f"not 0..{n_frames - 1} in order")
    try:
        return [checked_pose(pose, k) for k, pose in enumerate(raw)], data.get("length_unit")
    except InputError as exc:
        raise RetinalibError(f"--poses {path}: {exc}") from None


def run_synth_house(args, progress, say, json_text, write_outputs, check_output_folder) -> int:
    import cv2

    from retinalib.synthetic.house import HouseConfig, house_rig, make_house_sequence, write_manifest_text

    names = [f"{k:02d}_{s}.png" for k in range(args.frames) for s in ("left", "right")]
    out = Path(args.out)
    # frames of an earlier run: refused without --overwrite, removed with the new set (no stale frame is left)
    earlier = sorted(p.name for p in out.iterdir() if FRAME_PATTERN.match(p.name)) if out.is_dir() else []
    check_output_folder(args.out, names + list(HOUSE_FILES), overwrite=args.overwrite,
                        earlier=earlier + list(HOUSE_FILES))
    if not 2 <= args.frames <= 60 or not 160 <= args.width_px <= 1280 or not -20 <= args.step_deg <= 20:
        raise RetinalibError("synth-house: --frames must be 2 to 60, --width-px 160 to 1280 and --step-deg -20 to 20")
    w = args.width_px
    cfg = HouseConfig(image_size_px=(w, w * 3 // 4), focal_px=1.25 * w, n_frames=args.frames, step_deg=args.step_deg,
                      seed=args.seed)
    with progress.stage(f"rendering {args.frames} stereo pairs"):
        seq = make_house_sequence(cfg)
    files = {}
    for k in range(cfg.n_frames):
        for side, img in (("left", seq.left[k]), ("right", seq.right[k])):
            files[f"{k:02d}_{side}.png"] = cv2.imencode(".png", np.round(255.0 * img).astype(np.uint8))[1].tobytes()
    files["rig.json"] = house_rig(cfg).to_json()
    poses = [seq.relative_motion(0, k) for k in range(cfg.n_frames)]
    files["poses_true.json"] = json_text({
        "convention": "X_k = R X_world + t: world points into frame k's left camera (here the world is frame 0's "
                      "left camera)", "length_unit": "mm",
        "frames": [{"frame": k, "rotation": r.tolist(), "translation": t.tolist()} for k, (r, t) in enumerate(poses)]})
    files["manifest.json"] = write_manifest_text(cfg)
    write_outputs(args.out, files, earlier=earlier)
    z = np.concatenate([d[np.isfinite(d)] for d in seq.depth_mm])
    near, far = float(np.floor(z.min() * 0.95)), float(np.ceil(z.max() * 1.05))
    say(args, f"rendered {cfg.n_frames} stereo pairs of {w} x {w * 3 // 4} px: a house turning {args.step_deg:g} deg "
              f"per frame, {cfg.baseline_mm:g} mm baseline at {cfg.distance_mm:g} mm\n"
              f"wrote {out}/00_left.png ... {out}/{cfg.n_frames - 1:02d}_right.png, rig.json, poses_true.json, "
              f"manifest.json\n"
              f"next: retinalib fuse {out} --calibration {out / 'rig.json'} --depth-range {near:g} {far:g} "
              f"--out {out / 'fused'}", {"frames": cfg.n_frames, "depth_range_mm": [near, far]})
    return 0


def run_fuse(args, progress, say, json_text, read_image, write_outputs, check_output_folder, verdict_exit) -> int:
    import cv2

    from retinalib.dense.options import StereoOptions
    from retinalib.dense.rectification import rectify, rectify_pair
    from retinalib.dense.sequence.mesh import mesh_ply, obj_files
    from retinalib.dense.sequence.pipeline import (
        RectifiedRig,
        disparity_search_from_depths,
        disparity_search_from_pair,
        fuse_sequence,
        reference_mesh,
    )
    from retinalib.geometry.pose import CAMERA_AXES
    from retinalib.geometry.rig import RigCalibration, row_matching_problem
    from retinalib.io.files import format_rows
    from retinalib.io.images import to_grey

    out = check_output_folder(args.out, FUSE_OUTPUTS, overwrite=args.overwrite, earlier=FUSE_OUTPUTS)
    frames = _frames(Path(args.sequence))
    if out.resolve() == Path(args.sequence).resolve():
        raise RetinalibError("--out: choose a folder other than the sequence itself")
    outputs = {(out / n).resolve() for n in FUSE_OUTPUTS}
    for flag, given in (("--calibration", args.calibration), ("--poses", args.poses)):
        if given and Path(given).resolve() in outputs:
            raise RetinalibError(f"--out: writing into {out} would replace the input {flag} {given}; choose another "
                                 "output folder")
    rig = RigCalibration.from_json(args.calibration)
    problem = row_matching_problem(rig, f"--calibration {args.calibration}")
    if problem:
        raise RetinalibError(problem)
    poses = None
    if args.poses:
        poses, poses_unit = _read_poses(args.poses, len(frames))
        if poses_unit is not None and rig.length_unit is not None and poses_unit != rig.length_unit:
            raise RetinalibError(f"--poses {args.poses}: its translations are in {poses_unit}, the rig "
                                 f"{args.calibration}'s in {rig.length_unit}; give both in one unit")
    with progress.stage(f"reading and rectifying {len(frames)} stereo pairs"):
        rect = rectify(rig)
        lefts, rights, first = [], [], None
        for k, (lp, rp) in enumerate(frames):
            a, b = read_image(str(lp)), read_image(str(rp))
            for path, img in ((lp, a), (rp, b)):
                if (img.shape[1], img.shape[0]) != tuple(rig.image_size):
                    raise RetinalibError(f"{path}: {img.shape[1]} x {img.shape[0]} px, but the rig {args.calibration} "
                                         f"was calibrated for {rig.image_size[0]} x {rig.image_size[1]} px")
            if k == 0:
                first = a
            grey = [to_grey(i, str(path), dtype=None) for path, i in ((lp, a), (rp, b))]
            ra, rb = rectify_pair(rect, *grey)
            for path, img in ((lp, ra), (rp, rb)):
                if float(np.std(img)) < 1.0:
                    raise RetinalibError(f"{path}: the image has no texture (grey-level spread {np.std(img):.2g}); "
                                         "nothing to match or track")
            lefts.append(ra)
            rights.append(rb)
    srig = RectifiedRig.from_calibration(rig, rect)
    width = lefts[0].shape[1]
    if args.depth_range is not None:
        try:
            d_min, d_num = disparity_search_from_depths(srig, *args.depth_range)
        except RetinalibError as exc:
            raise RetinalibError(f"--depth-range: {exc}") from None
        if d_min + d_num >= width:
            raise RetinalibError(f"--depth-range {args.depth_range[0]:g} {args.depth_range[1]:g}: asks for disparities "
                                 f"{d_min}..{d_min + d_num} px, beyond the {width} px wide images; the nearest depth "
                                 f"these images can match is about {srig.focal_px * srig.baseline / width:.4g} "
                                 f"({srig.unit})")
    else:
        try:
            d_min, d_num = disparity_search_from_pair(lefts[0], rights[0])
        except RetinalibError as exc:
            raise RetinalibError(f"{exc}; give --depth-range") from None
    settings = StereoOptions.improved(min_disparity=d_min, max_disparity=d_num)
    with progress.stage(f"stereo, tracking and fusion of {len(frames)} frames "
                        f"(disparities {d_min}..{d_min + d_num})"):
        result = fuse_sequence(lefts, rights, srig, settings, poses=poses, rig_where=f"--calibration {args.calibration}",
                               remedy="--depth-range", boundary_fusion=args.boundary_fusion,
                               close_gaps=not args.keep_gaps)
        try:
            mesh = reference_mesh(result, lefts[0].shape)
        except RetinalibError as exc:  # frame 0's depth has no surface: say why the pair gave none
            reasons = "; ".join(result.warnings[:2]) or "its pair gives no smooth surface"
            raise RetinalibError(f"frame 0: {exc} ({reasons})") from None
    unit = srig.unit
    pose_rows = []
    for k in range(len(frames)):
        cov, step_cov = result.pose_covariances[k], result.step_covariances[k]
        pose = result.poses[k]  # None where the motion could not be estimated (the frame was left out)
        pose_rows.append({"frame": k, "image": frames[k][0].name,
                          **(pose.as_dict() if pose is not None else {"rotation": None, "translation": None}),
                          "covariance": None if cov is None else cov.tolist(),
                          "step_covariance": None if step_cov is None else step_cov.tolist(),
                          "tracking": result.log[k].get("pose"), "warnings": result.log[k]["warnings"]})
    sigma = result.sigma
    payload = {"source": "given" if poses else "tracked (sparse features + direct method, eq. 8-11)",
               "frame": f"{result.frame} ({CAMERA_AXES})", "length_unit": unit,
               "convention": "X_k = R X_0 + t: points of frame 0's left camera into frame k's left camera; "
                             "covariance: 6 x 6 of (rotation vector rad, translation) of a left perturbation "
                             "X_k -> exp([dw]x) X_k + dt",
               "frames": pose_rows, "n_vertices": int(len(sigma)),
               "median_sigma": float(np.median(sigma)) if len(sigma) else None,
               "disparity_search_px": [d_min, d_min + d_num - 1],
               "reliable": result.reliable, "warnings": result.warnings,
               "findings": [f.as_dict() for f in present(result.findings)]}
    header = ["frame", "pose", "tracked_from", "fused_into_model", "vertices", "fused", "occluded", "gated", "added",
              "depth_density", "innovation_scatter", "innovation_offset", "sigma_scale", "residual_grey", "noise_grey", "texture_grey", "flow_px",
              "correction_px", "sparse_inliers", "time_s"]
    if args.boundary_fusion:
        header += ["hidden", "held", "mesh_triangles", "boundary_edges", "boundary_loops"]
    csv = format_rows(header, [tuple("" if r.get(h) is None else r.get(h, "") for h in header) for r in result.log],
                      significant_digits=4)
    payload["mesh"] = {"vertices": int(mesh.n_points), "triangles": int(mesh.n_cells)}
    comments = _frame_comments(result.frame, unit)
    texture = cv2.cvtColor(first, cv2.COLOR_GRAY2RGB) if first.ndim == 2 else first
    mesh_file = mesh_ply(mesh, comments)
    if args.boundary_fusion:
        from retinalib.dense.sequence.mesh_checks import boundary_summary

        mesh_file = _grown_mesh_ply(result)
        edges = boundary_summary(result.mesh.faces)
        payload["grown_mesh"] = {"file": "model_mesh.ply", "triangles": int(len(result.mesh.faces)),
                                 "boundary_edges": edges.boundary_edges, "boundary_loops": edges.boundary_loops,
                                 "manifold": edges.manifold}
        closing = result.gap_closing
        if closing is not None:
            payload["grown_mesh"]["gap_closing"] = {
                "bridged_triangles": closing.bridged_triangles, "closed_loops": list(closing.closed_loops),
                "open_loops": list(closing.open_loops), "trimmed_triangles": closing.trimmed_triangles,
                "island_triangles": closing.island_triangles, f"max_bridge_{unit}": closing.max_bridge,
                "note": "bridged triangles join measured vertices across gaps no view saw into; no view measured them"}
    files = {"model.ply": _model_ply(result), "model_mesh.ply": mesh_file,
             **obj_files(mesh, texture, "model", comments), "poses.json": json_text(payload), "frames.csv": csv}
    if not args.no_preview:
        from retinalib.viz.previews import fused_model_preview

        # the model's vertices are kept in frame 0's rectified left camera, the camera whose image they are drawn in
        files["preview.png"] = fused_model_preview(result.model.points, result.sigma, srig.focal_px, srig.principal_px,
                                                   lefts[0].shape[1::-1], result.log,
                                                   f"{len(frames)} frames fused into {len(sigma)} vertices",
                                                   result.reliable, unit)
    write_outputs(args.out, files, earlier=FUSE_OUTPUTS)
    say(args, f"fused {len(frames)} frames into {len(sigma)} vertices (median sigma {payload['median_sigma']:.3g} "
              f"{unit}, poses {payload['source']}); frame 0's wire-frame: {mesh.n_cells} triangles; "
              + (f"grown mesh (model_mesh.ply): {payload['grown_mesh']['triangles']} triangles, "
                 f"{payload['grown_mesh']['boundary_loops']} open boundary loops"
                 + (f" ({result.gap_closing.bridged_triangles} bridged across gaps no view saw into)"
                    if result.gap_closing is not None else "") + "; " if args.boundary_fusion else "")
              + f"in frame 0's left camera: {'reliable' if result.reliable else 'UNRELIABLE (see the warnings)'}\n"
              f"wrote {', '.join(str(out / n) for n in files)}", payload)
    return verdict_exit(result.reliable, result.warnings, "the fused model is flagged unreliable", "outputs written")
