"""Koch's fig. 5 as a study: the fused depth's error against the number of views, on rendered house sequences.

The error is measured along the rays of frame 0's rectified left camera against the exact
scene, on the vertices frame 0 created (the surface fig. 5 follows); lengths in mm, the
house scene's unit. :func:`fusion_error_by_views` runs on given images and depths (notebook
06's fig. 5, known or estimated poses); :func:`house_fall` renders a sequence of a given rig
and image noise first, so that one call answers "how far does the error fall on this rig?".
"""

from __future__ import annotations

import numpy as np

from retinalib import validation as check
from retinalib.dense.options import StereoOptions
from retinalib.dense.sequence.pipeline import RectifiedRig, disparity_search_from_depths, fuse_sequence, stereo_depth
from retinalib.evaluation.metrics import depth_error_summary
from retinalib.synthetic.house import HouseConfig, make_house_sequence


def noisy_grey(images, noise_grey: float, rng: np.random.Generator) -> list[np.ndarray]:
    """8-bit images from renderings in [0, 1] with Gaussian noise of ``noise_grey`` grey levels, in order."""
    noise_grey = check.non_negative_float(noise_grey, "noise_grey")
    return [np.clip(255.0 * im + rng.normal(0.0, noise_grey, im.shape), 0, 255).astype(np.uint8) for im in images]


def house_stereo_options(rig: RectifiedRig, nearest_mm: float, farthest_mm: float) -> StereoOptions:
    """The improved stereo mode with its disparity search covering depths ``nearest_mm``..``farthest_mm`` (eq. 4)."""
    d_min, d_num = disparity_search_from_depths(rig, nearest_mm, farthest_mm)
    return StereoOptions.improved(min_disparity=d_min, max_disparity=d_num)


def fusion_error_by_views(seq, lefts, rights, rig: RectifiedRig, settings: StereoOptions, depths, poses=None):
    """Fuse the sequence (``poses`` known, or ``None``: tracked) and return (result, one row per view).

    Each row: ``views`` fused so far, :func:`~retinalib.evaluation.metrics.depth_error_summary`
    of frame 0's vertices against ``seq``'s exact depth (mm), and their ``mean_depth_mm``.
    """
    rows = []

    def record(k, res):
        pts, sigma = res.points()[:res.reference_vertices], res.sigma[:res.reference_vertices]
        rows.append({"views": k + 1, **depth_error_summary(pts[:, 2] - seq.ray_depth_mm(0, pts), sigma),
                     "mean_depth_mm": float(np.mean(pts[:, 2]))})

    result = fuse_sequence(lefts, rights, rig, settings, poses=poses, depths=depths, extend=False, progress=record)
    return result, rows


def house_fall(config: HouseConfig, noise_grey: float, nearest_mm: float, farthest_mm: float) -> list[dict]:
    """Render ``config``'s sequence with ``noise_grey`` (seeded by ``config.seed``), fuse with the true poses.

    Returns :func:`fusion_error_by_views`'s rows, each with the rig's ``baseline_mm``,
    ``focal_px``, image width and the noise, and ``error_fall`` / ``sigma_fall``: the one-view
    mean |error| and RMS stated sigma over this view's (the factor fig. 5 shows).
    """
    seq = make_house_sequence(config)
    rng = np.random.default_rng(config.seed)
    lefts, rights = noisy_grey(seq.left, noise_grey, rng), noisy_grey(seq.right, noise_grey, rng)
    rig = RectifiedRig(config.focal_px, config.principal_px, config.baseline_mm)
    settings = house_stereo_options(rig, nearest_mm, farthest_mm)
    depths = [stereo_depth(left, right, rig, settings)[:2] for left, right in zip(lefts, rights, strict=True)]
    poses = [seq.relative_motion(0, k) for k in range(config.n_frames)]
    _, rows = fusion_error_by_views(seq, lefts, rights, rig, settings, depths, poses)
    first = rows[0]
    rig_fields = {"image_width_px": config.image_size_px[0], "focal_px": config.focal_px,
                  "baseline_mm": config.baseline_mm, "noise_grey": float(noise_grey), "step_deg": config.step_deg}
    return [{**rig_fields, **r, "error_fall": first["mean_error_mm"] / r["mean_error_mm"],
             "sigma_fall": first["rms_stated_sigma_mm"] / r["rms_stated_sigma_mm"]} for r in rows]

