"""Curvature through the eye's optics (#26, item 4): the perspective pipeline on views traced through a schematic eye.

Retinal points of a known sphere (the schematic eye's retina) are imaged into the four ETDRS views of
:func:`retinalib.synthetic.schematic_fundus.etdrs_views` along their chief rays (exact traced pixels, then
Gaussian noise), and ``persp-caba-ldu`` reconstructs them from the pixels alone, told the image centre as
principal point and one of two focal lengths (:data:`FOCAL_CHOICES`): the fundus camera's own, ``f`` of
``f tan θ`` for rays leaving the cornea at θ (what a chessboard calibration of the camera gives), or the
focal length of the view's paraxially exact pinhole inside the eye (the field on the retina). The
estimate is compared with the curvature of the true points on the true sphere (eq. 23, the same chords).

No correspondence matching is involved: what this measures is whether the pinhole-plus-LDU camera model
of the pipeline describes a fundus camera looking through the eye's optics.
"""

from __future__ import annotations

import numpy as np

from retinalib.curvature.chords import curvature
from retinalib.curvature.perspective.adjustment import Intrinsics
from retinalib.curvature.perspective_route import reconstruct_curvature_perspective
from retinalib.errors import RetinalibError
from retinalib.synthetic.scene import SceneConfig
from retinalib.synthetic.schematic_eye import SchematicEye
from retinalib.synthetic.schematic_fundus import etdrs_views, retina_to_pixel
from retinalib.synthetic.schematic_rig import paraxial_pinhole

#: Retinal points are drawn within this angle of the posterior pole, seen from the retina's centre.
CAP_HALF_ANGLE_DEG = 30.0
#: The focal lengths the reconstruction may be told: the camera's calibrated one, or the paraxial pinhole's.
FOCAL_CHOICES = ("camera", "paraxial")


def traced_observations(eye: SchematicEye, field_deg: float, n_points: int, rng: np.random.Generator,
                        noise_px: float = 0.0):
    """Return (observations (4, n, 2) px, true points (n, 3) mm in the eye's optical frame, focal px of the
    paraxial pinhole, image size).

    Points are spread over the retina (polar angle as the square root of a uniform draw, i.e. evenly over the area)
    within :data:`CAP_HALF_ANGLE_DEG` of the pole and kept where all four views see them.
    """
    config = SceneConfig(field_of_view_deg=float(field_deg))
    views = etdrs_views(eye, config)
    centre = np.asarray(eye.retina_center_mm, float)
    radius = float(abs(eye.retina_semi_axes_mm[0]))
    polar = np.radians(CAP_HALF_ANGLE_DEG) * np.sqrt(rng.random(4 * n_points))
    azimuth = rng.uniform(0.0, 2.0 * np.pi, 4 * n_points)
    points = centre + radius * np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth),
                                         np.cos(polar)], axis=1)
    w, h = config.image_size_px
    obs = np.array([retina_to_pixel(view, points, strict=False) for view in views])
    seen = np.all(np.isfinite(obs).all(axis=2) & (obs[..., 0] >= 0) & (obs[..., 0] <= w - 1)
                  & (obs[..., 1] >= 0) & (obs[..., 1] <= h - 1), axis=0)
    keep = np.flatnonzero(seen)[:n_points]
    obs = obs[:, keep] + rng.normal(0.0, noise_px, obs[:, keep].shape)
    return obs, points[keep], float(paraxial_pinhole(views[0])[0][0, 0]), (w, h)


def curvature_through_eye(axial_length_mm: float | None, field_deg: float, noise_px: float, seed: int,
                          n_points: int = 300, method: str = "persp-caba-ldu", focal: str = "camera") -> dict:
    """One reconstruction of a traced Navarro eye (``axial_length_mm`` None: the model's own 23.9 mm): a row.

    ``focal``: ``"camera"`` (the fundus camera's calibrated focal length) or ``"paraxial"`` (the paraxial
    pinhole's inside the eye); see the module docstring. ``checks``: the critical checks that failed, "; "-separated.
    """
    from retinalib import validation as check
    from retinalib.geometry.distortion import focal_px_of_field

    focal = check.choice(focal, "focal", FOCAL_CHOICES)
    eye = SchematicEye.navarro_1999()
    if axial_length_mm is not None:
        eye = eye.with_axial_length(float(axial_length_mm))
    rng = np.random.default_rng(seed)
    obs, points, paraxial_px, (w, h) = traced_observations(eye, field_deg, n_points, rng, noise_px)
    focal_px = focal_px_of_field(w, field_deg) if focal == "camera" else paraxial_px
    truth = curvature(points, np.asarray(eye.retina_center_mm, float), float(abs(eye.retina_semi_axes_mm[0])),
                      horizontal_hint=(1.0, 0.0, 0.0))
    row = {"axial_length_mm": float(eye.axial_length_mm), "field_deg": float(field_deg), "noise_px": float(noise_px),
           "seed": int(seed), "n_points": int(points.shape[0]), "focal": focal, "focal_px": focal_px,
           "true_curvature_deg": truth.largest_deg}
    try:
        res = reconstruct_curvature_perspective(obs, Intrinsics(focal_px, ((w - 1) / 2.0, (h - 1) / 2.0), (w, h)),
                                                method, "auto")
    except RetinalibError as exc:
        return {**row, "curvature_deg": None, "error_deg": None, "sigma_deg": None, "z": None, "reliable": False,
                "checks": "", "distortion_model": None, "failed": str(exc).splitlines()[0]}
    sigma = float(res.curvature_info["sigma_deg"]["largest_chord"])
    error = res.curvature.largest_deg - truth.largest_deg
    return {**row, "curvature_deg": res.curvature.largest_deg, "error_deg": error, "sigma_deg": sigma,
            "z": error / sigma if sigma > 0 else None, "reliable": bool(res.reliable),
            "checks": "; ".join(sorted({f.check for f in res.findings if f.critical})),  # why not reliable
            "distortion_model": (res.model_selection or {}).get("selected"), "failed": None}


#: The fovea lies this far temporal of the optic disc's centre as a visual angle (Rohrschneider 2004: 15.5 ± 1.1
#: degrees horizontally, in 104 eyes by scanning-laser perimetry).
FOVEA_DISC_VISUAL_DEG = (15.5, 1.1)
#: The fovea's angle from the eye's optical axis (angle alpha, about 5 degrees temporal).
FOVEA_OFF_AXIS_DEG = 5.0


def fovea_disc_rows(axial_lengths_mm=(21.0, 23.0, 25.0, 27.0), visual_deg: tuple[float, float] = FOVEA_DISC_VISUAL_DEG,
                    fovea_off_axis_deg: float = FOVEA_OFF_AXIS_DEG) -> list[dict]:
    """The fovea-disc angle at the retina's centre (table III's quantity) implied by the visual angle between them,
    traced through the Navarro eye of each axial length (#26 item 6): a row per eye.

    The fovea is seen ``fovea_off_axis_deg`` off the optical axis and the disc ``visual_deg[0]`` beyond it (in air,
    along the horizontal meridian); each is traced to the retina along its chief ray
    (:func:`~retinalib.synthetic.schematic_fundus.retinal_eccentricity_deg`) and the angle between them is taken at
    the retina's centre of curvature, with the range for the visual angle's standard deviation ``visual_deg[1]``.
    Also the fovea on the axis, and the distance between them along the retina (mm).
    """
    from retinalib.synthetic.schematic_fundus import retinal_eccentricity_deg

    mean, sd = (float(v) for v in visual_deg)
    eye0 = SchematicEye.navarro_1999()
    rows = []
    for length in axial_lengths_mm:
        eye = eye0.with_axial_length(float(length))
        a = fovea_off_axis_deg
        fovea, disc, low, high, on_axis = retinal_eccentricity_deg(eye, [a, a + mean, a + mean - sd, a + mean + sd,
                                                                          mean])
        radius = float(abs(eye.retina_semi_axes_mm[0]))
        rows.append({"axial_length_mm": float(length), "visual_angle_deg": mean, "retina_radius_mm": radius,
                     "fovea_disc_at_retina_centre_deg": float(disc - fovea),
                     "low_deg": float(low - fovea), "high_deg": float(high - fovea),
                     "fovea_on_axis_deg": float(on_axis),
                     "fovea_disc_on_retina_mm": float(np.radians(disc - fovea) * radius)})
    return rows
