# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
#   kernelspec:
#     display_name: retinalib (.venv)
#     language: python
#     name: retinalib
# ---

# %% [markdown]
# # 04 · Curvature from four ETDRS images (table III, fig. 9)
#
# **Question.** From four fundus images (fields 1 and 2, each a stereo pair) to the retinal
# curvature, as the paper does on its real sets: vessel bifurcations matched across the
# images, the 3-D reconstruction, the vertical and horizontal curvature (eq. 23) and the
# fovea–optic-disc angle. The paper reports 25.1° / 19.5° and 14.1° ± 2.2° (anatomy:
# ≈ 17.8°).
#
# No public ETDRS sets are available offline, so six eyes are rendered from a real fundus
# photograph (`skimage.data.retina()`) wrapped onto spheres and Atchison-like ellipsoids of
# radius 11–13 mm, with and without lens distortion (`retinalib.synthetic.fundus`); the
# renderer's exact geometry is the truth. Set `USER_IMAGE_DIR` to a folder with `F1A.png`,
# `F1B.png`, `F2A.png`, `F2B.png` (and optionally `calib.json` from `retinalib calibrate`) to
# run the same steps on your own images.
#
# **Figures:** `overlay_<eye>.png` (matched bifurcations), `fig9_sphere.png`.
# **Tables:** `table3.csv` (curvature and fovea–disc angle per eye), `correspondence_accuracy.csv`.

# %% tags=["parameters"]
SEED = 0
IMAGE_SIZE_PX = 1000
USER_IMAGE_DIR = ""
N_EYES = 6
QUICK = False

# %%
from pathlib import Path

import cv2
import matplotlib.pyplot as plt
import numpy as np
import pyvista as pv

from retinalib.imaging.correspondences import find_correspondences, overlay_png
from retinalib.pipeline import MetricScale, reconstruct_curvature, reconstruct_curvature_perspective
from retinalib.plotting import save_figure, save_image, save_table
from retinalib.sfm.distortion import nominal_focal_px
from retinalib.sfm.perspective import Intrinsics
from retinalib.surface.curvature import curvature
from retinalib.surface.fit import fit_sphere_reference
from retinalib.synthetic.fundus import landmarks, make_fundus_eye, six_eyes, texture_to_surface

NOTEBOOK = "04_real_set_curvature"
PAPER = {"vertical_deg": 25.1, "horizontal_deg": 19.5, "fovea_disc_deg": 14.1, "anatomical_fovea_disc_deg": 17.8}
eyes = six_eyes()[: (2 if QUICK else N_EYES)]


def angle_deg(a, b, center):
    u, v = a - center, b - center
    return float(np.degrees(np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))


def ray_sphere(origin, direction, center, radius):
    """Far intersection of a ray with a sphere (the retina is seen from inside the globe)."""
    d = direction / np.linalg.norm(direction)
    oc = origin - center
    b = oc @ d
    return origin + (-b + np.sqrt(b * b - (oc @ oc - radius**2))) * d

# %% [markdown]
# ## Rendered eyes: images → correspondences → curvature
#
# Each set is reconstructed twice: with the paper's affine CABA-LDU (the distortion model
# chosen by BIC, as notebook 03 recommends) and with the calibrated perspective
# persp-caba-ldu of notebook 03b (the renderer's focal length plays the calibration). The
# perspective start comes from the images alone (essential matrix of the pair with the
# widest parallax, then PnP); the one metric input is the stereo baseline between F1A and
# F1B (the camera's pupil shift, known from the acquisition), so radii are in mm. The
# fovea and disc are located once in the photograph; in a reconstruction, their view-0
# pixels are traced from view 0's *estimated* pose onto the fitted sphere.

# %%
rows, acc_rows, fig9 = [], [], None
for name, eye, k in eyes:
    fe = make_fundus_eye(eye, k, image_size=(IMAGE_SIZE_PX, IMAGE_SIZE_PX))
    images = [fe.render(v, np.random.default_rng(SEED + v)) for v in range(4)]
    corr = find_correspondences(images)
    truth3d = fe.surface_points(0, corr.points_px[0])
    err = np.concatenate([np.linalg.norm(corr.points_px[v] - fe.project(v, truth3d), axis=1) for v in range(1, 4)])
    acc_rows.append({"eye": name, "n_correspondences": corr.points_px.shape[1], "median_error_px": float(np.median(err)),
                     "p95_error_px": float(np.percentile(err, 95))})
    if name == eyes[0][0]:
        png = overlay_png(images, corr, ["F1A", "F1B", "F2A", "F2B"])
        save_image(cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB),
                   NOTEBOOK, f"overlay_{name}", f"Matched bifurcations in the four rendered views of eye {name}")
    # truth: sphere fitted to the true surface points (exact for spheres), same chord rule
    fit_t = fit_sphere_reference(truth3d)
    true_c = curvature(truth3d, fit_t.center, fit_t.radius, horizontal_hint=fe.cameras[0].rotation[0])
    lm = landmarks(fe.texture)
    lm3d = texture_to_surface(fe, np.stack([lm["fovea"], lm["disc"]]))
    true_angle = angle_deg(lm3d[0], lm3d[1], np.zeros(3))
    lm_px = fe.project(0, lm3d)  # where fovea and disc appear in view 0
    intr = Intrinsics.centred(fe.config.focal_px, fe.config.image_size_px)
    baseline_mm = float(np.linalg.norm(fe.cameras[1].center_mm - fe.cameras[0].center_mm))
    persp = reconstruct_curvature_perspective(corr.points_px, intr, "persp-caba-ldu",
                                              metric=MetricScale.baseline(baseline_mm, (0, 1)))
    center, radius = persp.center, persp.radius  # mm, in the reconstruction's own frame
    rot0, c0 = persp.adjustment.rotations[0], persp.length_scale * persp.adjustment.centers_mm[0]
    rays = np.concatenate([(lm_px - np.asarray(intr.principal_px)) / intr.focal_px, np.ones((2, 1))], axis=1) @ rot0
    est_lm = [ray_sphere(c0, r, center, radius) for r in rays]
    affine = reconstruct_curvature(corr.points_px, fe.config.image_size_px, "caba-ldu", "auto",
                                   distortion_scale_px=fe.config.focal_px, strict=False)
    rows.append({"eye": name, "semi_axes_mm": list(eye.semi_axes_mm), "distortion": bool(any(k)),
                 "true_vertical_deg": true_c.vertical_deg, "true_horizontal_deg": true_c.horizontal_deg,
                 "persp_vertical_deg": persp.curvature.vertical_deg, "persp_horizontal_deg": persp.curvature.horizontal_deg,
                 "persp_sigma_vertical_deg": persp.curvature_info["sigma_deg"]["vertical"],
                 "affine_vertical_deg": affine.curvature.vertical_deg, "affine_horizontal_deg": affine.curvature.horizontal_deg,
                 "true_fovea_disc_deg": true_angle, "persp_fovea_disc_deg": angle_deg(est_lm[0], est_lm[1], center),
                 "persp_radius_mm": radius, "n_correspondences": corr.points_px.shape[1]})
    if fig9 is None:
        fig9 = (persp, images[0], fe)
save_table(rows, NOTEBOOK, "table3", "Table III layout: vertical/horizontal curvature and fovea-disc angle per rendered eye, "
           "truth vs persp-caba-ldu vs affine CABA-LDU (BIC model)")
save_table(acc_rows, NOTEBOOK, "correspondence_accuracy", "Bifurcation correspondences per rendered set and their "
           "error against the renderer (px)")
for r in rows:
    print(f"{r['eye']:12s} truth {r['true_vertical_deg']:5.1f}/{r['true_horizontal_deg']:5.1f}  persp "
          f"{r['persp_vertical_deg']:5.1f}/{r['persp_horizontal_deg']:5.1f} (±{r['persp_sigma_vertical_deg']:.1f})  affine "
          f"{r['affine_vertical_deg']:5.1f}/{r['affine_horizontal_deg']:5.1f}  fovea-disc truth {r['true_fovea_disc_deg']:.1f}, "
          f"persp {r['persp_fovea_disc_deg']:.1f}")

# %% [markdown]
# ## Fig. 9: the fundus image on the estimated sphere
#
# The vertices of the estimated spherical cap are projected into view F1A (estimated pose,
# distortion and focal length) to texture it with that image.

# %%
persp, image0, fe0 = fig9
center, radius = persp.center, persp.radius
axis = persp.points.mean(axis=0) - center
axis /= np.linalg.norm(axis)
cap = pv.Sphere(radius=radius, center=center, direction=axis, theta_resolution=120, phi_resolution=120,
                end_phi=35.0)
adj = persp.adjustment
ideal = np.matmul(cap.points - persp.length_scale * adj.centers_mm[0], adj.rotations[0].T)
uv_img = fe0.config.focal_px * ideal[:, :2] / ideal[:, 2:3] + (IMAGE_SIZE_PX - 1) / 2.0
tcoords = np.stack([uv_img[:, 0] / (IMAGE_SIZE_PX - 1), 1.0 - uv_img[:, 1] / (IMAGE_SIZE_PX - 1)], axis=1)
cap.active_texture_coordinates = tcoords
inside = (ideal[:, 2] > 0) & np.all((tcoords >= 0) & (tcoords <= 1), axis=1)
cap = cap.extract_points(inside, adjacent_cells=False).extract_surface()  # only what F1A sees
plotter = pv.Plotter(off_screen=True, window_size=(900, 700))
plotter.add_mesh(cap, texture=pv.numpy_to_texture(image0))
plotter.add_points(persp.points, color="yellow", point_size=6, render_points_as_spheres=True)
plotter.camera_position = [tuple(center - 3.0 * radius * axis + [0.0, -0.8 * radius, 0.0]), tuple(center + 0.8 * radius * axis),
                           (0.0, -1.0, 0.0)]
plotter.camera.Azimuth(40.0)  # oblique, so the curvature shows
plotter.camera.Elevation(15.0)
plotter.camera.Zoom(1.6)
shot = plotter.screenshot(return_img=True)
plotter.close()
save_image(shot, NOTEBOOK, "fig9_sphere", "Fig. 9: view F1A mapped onto the sphere estimated by persp-caba-ldu "
           "(yellow: reconstructed bifurcations)")
plt.figure(figsize=(8, 6))
plt.imshow(shot)
plt.axis("off");

# %% [markdown]
# ## Your own images (optional)

# %%
user = Path(USER_IMAGE_DIR) if USER_IMAGE_DIR else None
if user and user.exists():
    names = [user / f"{v}.png" for v in ("F1A", "F1B", "F2A", "F2B")]
    own = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in names]
    corr = find_correspondences(own, names=[str(p) for p in names])
    size = (own[0].shape[1], own[0].shape[0])
    if (user / "calib.json").exists():
        own_intr, assumed = Intrinsics.from_json(user / "calib.json", size), ()
    else:  # the command line's rule: say which focal length is assumed
        own_intr = Intrinsics.centred(nominal_focal_px(size, 30.0), size)
        assumed = (f"no calib.json: assuming a 30-degree horizontal field of view (focal length "
                   f"{own_intr.focal_px:.0f} px)",)
    res = reconstruct_curvature_perspective(corr.points_px, own_intr, "persp-caba-ldu", assumptions=assumed,
                                            view_names=["F1A", "F1B", "F2A", "F2B"])
    print(f"{user}: {corr.points_px.shape[1]} correspondences, curvature {res.curvature.vertical_deg:.1f}° / "
          f"{res.curvature.horizontal_deg:.1f}°, reliable: {res.reliable}")
    for message in res.warnings:
        print("  warning:", message)
else:
    print("USER_IMAGE_DIR not set: only the rendered eyes were used")

# %% [markdown]
# ## Summary

# %%
mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k.endswith("_deg")}
err_v = np.mean([abs(r["persp_vertical_deg"] - r["true_vertical_deg"]) for r in rows])
err_h = np.mean([abs(r["persp_horizontal_deg"] - r["true_horizontal_deg"]) for r in rows])
aff_v = np.mean([abs(r["affine_vertical_deg"] - r["true_vertical_deg"]) for r in rows])
print(f"- {len(rows)} rendered eyes, {np.mean([a['n_correspondences'] for a in acc_rows]):.0f} correspondences each on "
      f"average, median error {np.median([a['median_error_px'] for a in acc_rows]):.2f} px.")
print(f"- Curvature (vertical / horizontal): truth {mean['true_vertical_deg']:.1f}° / {mean['true_horizontal_deg']:.1f}°, "
      f"persp-caba-ldu {mean['persp_vertical_deg']:.1f}° / {mean['persp_horizontal_deg']:.1f}° (mean abs error "
      f"{err_v:.1f}° / {err_h:.1f}°), affine CABA-LDU {mean['affine_vertical_deg']:.1f}° / {mean['affine_horizontal_deg']:.1f}° "
      f"(mean abs error {aff_v:.1f}° vertical); paper's real sets {PAPER['vertical_deg']}° / {PAPER['horizontal_deg']}°.")
print(f"- Fovea-disc angle: truth {mean['true_fovea_disc_deg']:.1f}°, persp-caba-ldu {mean['persp_fovea_disc_deg']:.1f}°; "
      f"paper {PAPER['fovea_disc_deg']}° ± 2.2°, anatomy {PAPER['anatomical_fovea_disc_deg']}°.")
print("- The chords span only the bifurcations common to all four 30° views, which is why the curvature is ~20-25° "
      "on a sphere whose full extent is much larger: the same reason the paper's real-set values are small.")
