"""The synth and synth-fundus commands: synthetic sets with ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from retinalib._version import __version__
from retinalib.cli.common import _json_text, _Progress, _say
from retinalib.cli.stereo import _named_options
from retinalib.errors import RetinalibError
from retinalib.geometry.distortion import PAPER_DISTORTION_K
from retinalib.io.files import (
    check_output_folder,
    write_outputs,
)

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
    from retinalib.synthetic.fundus import EyeModel, make_fundus_eye, stereo_rig

    progress = _Progress(args.quiet)
    check_output_folder(args.out, FUNDUS_FILES, overwrite=args.overwrite, earlier=FUNDUS_FILES)
    if getattr(args, "eye_model", "pinhole") == "navarro":
        return _run_synth_fundus_navarro(args, progress)
    if args.radius_mm is None:
        args.radius_mm = 12.0
    if not 9.0 <= args.radius_mm <= 15.0:
        raise RetinalibError(f"--radius-mm must be between 9 and 15 mm (a human eye), got {args.radius_mm:g}")
    if not 600 <= args.image_size_px <= 2000:
        raise RetinalibError(f"--image-size-px must be between 600 and 2000 (smaller views show too few vessel "
                             f"bifurcations), got {args.image_size_px}")
    k = PAPER_DISTORTION_K if args.paper_distortion else (0.0,) * 5
    fundus = make_fundus_eye(EyeModel.sphere(args.radius_mm), k, image_size=(args.image_size_px,) * 2)
    files = _render_views(fundus, args.seed, progress)
    focal = fundus.cameras[0].focal_px
    rig = stereo_rig(fundus, 0, 1)
    files["rig_F1.json"] = rig.to_json()
    from retinalib.dense.rectification import rectify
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
               f"--baseline-mm {manifest['baseline_F1A_F1B_mm']:.4g} --optics pinhole --out {out / 'result'}\n"
               f"next: retinalib stereo {out / 'F1A.png'} {out / 'F1B.png'} --calibration {out / 'rig_F1.json'} "
               f"--min-disparity {d_lo} --max-disparity {d_hi - d_lo + 1} --out {out / 'F1_disparity.pfm'} "
               f"--ply {out / 'F1.ply'}", manifest)
    return 0


def _render_views(fundus, seed: int, progress) -> dict:
    import cv2

    files = {}
    with progress.stage("rendering four fundus views"):
        for view, name in enumerate(FUNDUS_FILES[:4]):
            image = fundus.render(view, np.random.default_rng([seed, view]))
            ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            files[name] = png.tobytes()
    return files


def _run_synth_fundus_navarro(args, progress) -> int:
    """``synth-fundus --eye-model navarro``: views through the ray-traced eye, an equivalent (fitted) rig."""
    from retinalib.dense.rectification import rectify
    from retinalib.synthetic.scene import SceneConfig
    from retinalib.synthetic.schematic_fundus import make_schematic_fundus_eye
    from retinalib.synthetic.schematic_rig import equivalent_rig, paraxial_pinhole, true_rectified_disparity

    if args.radius_mm is not None:
        raise RetinalibError("--radius-mm sets the pinhole eye's retina; --eye-model navarro has its own (12 mm)")
    if args.paper_distortion:
        raise RetinalibError("--paper-distortion is a lens model of the pinhole eye; with --eye-model navarro the "
                             "distortion is the eye's own optics")
    if not 600 <= args.image_size_px <= 2000:
        raise RetinalibError(f"--image-size-px must be between 600 and 2000 (smaller views show too few vessel "
                             f"bifurcations), got {args.image_size_px}")
    fundus = make_schematic_fundus_eye(config=SceneConfig(image_size_px=(args.image_size_px,) * 2))
    files = _render_views(fundus, args.seed, progress)
    with progress.stage("fitting the equivalent pinhole rig of F1A-F1B"):
        rig, left, right = equivalent_rig(fundus, 0, 1)
        disparity, vertical = true_rectified_disparity(fundus, rig, rectify(rig), step=4)
    files["rig_F1.json"] = rig.to_json()
    seen = np.isfinite(disparity)
    d_lo, d_hi = int(np.floor(disparity[seen].min())) - 4, int(np.ceil(disparity[seen].max())) + 4
    offset = fundus.optical_from_globe_mm
    baseline = float(np.linalg.norm(left.center_mm - right.center_mm))
    pinholes = [paraxial_pinhole(v) for v in fundus.views]
    manifest = {"kind": "retinalib rendered fundus eye", "retinalib_version": __version__, "seed": args.seed,
                "true_radius_mm": abs(fundus.schematic.retina.radius_mm), "image_size": [args.image_size_px] * 2,
                "focal_px": fundus.config.focal_px, "distortion_k": [0.0] * 5, "views": list(FUNDUS_FILES[:4]),
                "eye_model": fundus.eye_model_summary(),
                "rectified_disparity_range_F1_px": [d_lo, d_hi],
                "rectified_row_error_F1_max_px": float(np.nanmax(np.abs(vertical))),
                "rig_F1_fit_rms_px": [left.rms_px, right.rms_px], "rig_F1_fit_max_px": [left.max_px, right.max_px],
                "baseline_F1A_F1B_mm": baseline,
                "frames": {"cameras": "globe: the retina's centre at the origin, posterior pole on +z",
                           "views_through_eye": "eye optical: the corneal vertex at the origin, +z into the eye",
                           "optical_from_globe_mm": offset.tolist()},
                "cameras": [{"rotation": rot.tolist(), "center_mm": (centre - offset).tolist(), "camera_matrix": k.tolist(),
                             "model": "paraxial pinhole of the view through the eye (no distortion)"}
                            for k, rot, centre in pinholes],
                "views_through_eye": [{"name": v.name, "camera_from_eye": v.camera_from_eye.tolist(),
                                       "pupil_point_mm": v.pupil_point_mm.tolist(), "focal_px": v.focal_px,
                                       "principal_px": list(v.principal_px)} for v in fundus.views]}
    files["manifest.json"] = _json_text(manifest)
    write_outputs(args.out, files, earlier=FUNDUS_FILES)
    out = Path(args.out)
    eye = manifest["eye_model"]
    _say(args, f"rendered four {args.image_size_px} x {args.image_size_px} px views through the {eye['name']} eye "
               f"({eye['equivalent_power_dpt']:.2f} D, axial length {eye['axial_length_mm']:.4g} mm, retina radius "
               f"{eye['retina_radius_mm']:g} mm): a {eye['camera_field_deg']:g} degree camera sees "
               f"{eye['retinal_field_deg']:.3g} degrees of retina (at its centre)\n"
               f"rig_F1.json is the equivalent pinhole rig fitted to the traced views (RMS "
               f"{left.rms_px:.2f} / {right.rms_px:.2f} px, rectified rows off by up to "
               f"{manifest['rectified_row_error_F1_max_px']:.2f} px); baseline {baseline:.4g} mm between exit pupils\n"
               f"wrote {', '.join(str(out / n) for n in FUNDUS_FILES)}\n"
               f"note: curvature-images models pinhole cameras; these views look through the eye's optics "
               f"(their paraxial pinholes are the manifest's cameras), and through them its curvature is biased by "
               f"degrees while looking reliable (notebook 08's curvature_through_eye)\n"
               f"next: retinalib stereo {out / 'F1A.png'} {out / 'F1B.png'} --calibration {out / 'rig_F1.json'} "
               f"--min-disparity {d_lo} --max-disparity {d_hi - d_lo + 1} --out {out / 'F1_disparity.pfm'} "
               f"--ply {out / 'F1.ply'}", manifest)
    return 0


MOTORCYCLE_FILES = ("left.png", "right.png", "gt.pfm")


def _run_example_stereo(args) -> int:
    """Write scikit-image's bundled Middlebury Motorcycle pair (offline) and its ground-truth disparity."""
    import cv2
    from skimage.data import stereo_motorcycle

    from retinalib.io.disparity import disparity_bytes

    out = check_output_folder(args.out, MOTORCYCLE_FILES, overwrite=args.overwrite)
    left, right, gt = stereo_motorcycle()
    png = [cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2BGR))[1].tobytes()
           for im in (left, right)]
    truth = np.where(np.isfinite(gt), gt, np.inf).astype(np.float32)  # inf where the truth is unknown, as ours
    write_outputs(out, {"left.png": png[0], "right.png": png[1], "gt.pfm": disparity_bytes(out / "gt.pfm", truth)},
                  earlier=MOTORCYCLE_FILES)
    known = truth[np.isfinite(truth)]
    _say(args, f"Middlebury Motorcycle (scikit-image's bundled copy, rectified): {left.shape[1]} x {left.shape[0]} px, "
               f"true disparities up to {known.max():.1f} px for {known.size / truth.size:.0%} of the left image\n"
               f"wrote {', '.join(str(out / n) for n in MOTORCYCLE_FILES)}\n"
               f"next: retinalib stereo {out / 'left.png'} {out / 'right.png'} --max-disparity 80 "
               f"--out {out / 'disparity.pfm'}",
         {"files": [str(out / n) for n in MOTORCYCLE_FILES], "image_size": [left.shape[1], left.shape[0]],
          "max_true_disparity_px": float(known.max())})
    return 0
