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
# # 04 · Curvature from four ETDRS images (tables II and III, fig. 9)
#
# **Question.** From four fundus images (fields 1 and 2, each a stereo pair) to the retinal
# curvature, as the paper does on its real sets: vessel bifurcations matched across the
# images, the 3-D reconstruction, the vertical and horizontal curvature (eq. 23) and the
# fovea–optic-disc angle. Which distortion model do e2 and BIC pick on such sets (table II),
# and how close do the curvatures come to the truth (table III)? The paper reports 25.1° /
# 19.5° and a fovea–disc angle of 14.1° ± 2.2° (anatomy: ≈ 17.8°).
#
# No public ETDRS sets are available offline, so six eyes are rendered from a real fundus
# photograph (`skimage.data.retina()`) wrapped onto spheres and Atchison-like ellipsoids of
# radius 11–13 mm, with and without lens distortion (`retinalib.synthetic.fundus`); the
# renderer's exact geometry is the truth and is used for nothing else. Set `USER_IMAGE_DIR`
# to a folder with `F1A.png`, `F1B.png`, `F2A.png`, `F2B.png` (and optionally `calib.json`
# from `retinalib calibrate`) to run the same steps on your own images.
#
# **Figures:** `overlay_<eye>.png` (matched bifurcations), `fig9_sphere.png` (one eye, large),
# `fig9_grid.png` (all six eyes).
# **Tables:** `table3.csv` (curvature and fovea–disc angle per eye), `table2_eyes_e2.csv`,
# `table2_eyes_bic.csv`, `table2_eyes_selection.csv` (table II on the six eyes),
# `correspondence_accuracy.csv`.

# %% [markdown]
# ## The equations
#
# A retina point $X_j$ (mm) is seen in view $i$ by a calibrated pinhole camera with rotation
# $R_i$, projection centre $C_i$, focal length $f$ and principal point $p$, through the lens
# distortion $d(\cdot\,; k)$ of eq. 13–14 (coefficients $k = (k_{c1}, \dots, k_{c5})$, radial
# and tangential, in coordinates divided by $f$):
#
# $$ x_{ij} = p + f\, d\!\left(\pi\big(R_i (X_j - C_i)\big);\, k\right), \qquad \pi(x, y, z) = (x/z,\; y/z). $$
#
# The paper's affine route replaces the pinhole by $x_{ij} = A_i X_j + t_i$ (eq. 11); both fit
# a sphere prior (eq. 12) and, for the LDU variants, one distortion model of table I. The
# surface error e2 measures how well the reconstruction lies on its sphere (centre $c$, radius
# $R$), in the project's form of eq. 22 (notebook 03 runs the paper's written sum beside it):
#
# $$ e_2 = \frac{1}{R}\sqrt{\frac{1}{n}\sum_{j=1}^{n} \big(\lVert X_j - c \rVert - R\big)^2 }, $$
#
# and the Bayesian information criterion compares models with different numbers $p$ of free
# distortion coefficients on the $N$ observed coordinates with residual sum of squares RSS:
#
# $$ \mathrm{BIC} = N \ln\frac{\mathrm{RSS}}{N} + p \ln N . $$
#
# The curvature of a chord of length $\ell$ on the sphere is the angle it subtends at the
# centre (eq. 23), taken for the vertical, horizontal and largest chords of the
# reconstructed points:
#
# $$ \theta = 2 \arcsin\frac{\ell}{2R}, $$
#
# and the fovea–disc angle is the angle at $c$ between the two landmarks $F$ and $D$ on the
# sphere, $\cos\alpha = \frac{(F - c)\cdot(D - c)}{\lVert F - c\rVert\,\lVert D - c\rVert}$.
#
# **Intuition: the perspective route (persp-caba-ldu).** Each image pins a bundle of rays from
# its camera centre; where the rays of one bifurcation in four views meet is the point in 3-D.
# With the focal length known and a stereo baseline in mm, the meeting points carry real depth,
# so the sphere through them has a real radius. Its weakness is the short baseline: a few
# tenths of a pixel of matching error move the points along the rays.
#
# **Intuition: the affine route (CABA, CABA-LDU).** An affine camera treats every point as
# equally far away, which holds when the relief is small against the camera distance (notebook
# 01's δ/Dz). A fundus camera sits at the eye's nodal point, only about 17 mm from a retina
# that curves by several mm, so this assumption fails here and the Euclidean upgrade can
# flatten the depth axis ("collapsed" in the tables: no curvature can be read off).
#
# **Intuition: e2 against BIC.** e2 rewards the model whose points lie best on a sphere, but
# more distortion freedom can always bend the points onto one, right or wrong. BIC looks at the
# reprojection residuals instead and charges each extra coefficient $\ln N$, so it only adds a
# coefficient that explains more than noise.

# %% tags=["parameters"]
SEED = 0
IMAGE_SIZE_PX = 1000
USER_IMAGE_DIR = ""
N_EYES = 6
FIG9_AZIMUTH_DEG = 45.0
FIG9_ELEVATION_DEG = 25.0
QUICK = False

# %%
from pathlib import Path

import cv2
import matplotlib.pyplot as plt
import numpy as np
from tqdm.auto import tqdm

from retinalib.curvature.imaging.correspondences import find_correspondences, overlay_png
from retinalib.curvature.perspective.adjustment import Intrinsics
from retinalib.curvature.perspective_route import reconstruct_curvature_perspective
from retinalib.curvature.texture import EstimatedView
from retinalib.evaluation.rendered_eyes import COLLAPSED, VIEW_NAMES, analyse_rendered_eye, model_selection_rows
from retinalib.geometry.distortion import nominal_focal_px
from retinalib.synthetic.fundus import six_eyes
from retinalib.viz.fundus_cap import cap_plotter, render_cap, textured_cap
from retinalib.viz.plotting import save_figure, save_image, save_table

NOTEBOOK = "04_real_set_curvature"
PAPER = {"vertical_deg": 25.1, "horizontal_deg": 19.5, "fovea_disc_deg": 14.1, "anatomical_fovea_disc_deg": 17.8}
eyes = six_eyes()[: (2 if QUICK else N_EYES)]

# %% [markdown]
# ## Rendered eyes: images → correspondences → curvature
#
# Each set is reconstructed with the calibrated perspective persp-caba-ldu of notebook 03b
# (the renderer's focal length plays the calibration; the distortion model chosen by BIC) and
# with the paper's affine CABA and CABA-LDU under each model of table I. The perspective start
# comes from the images alone (essential matrix of the pair with the widest parallax, then
# PnP); the one metric input is the stereo baseline between F1A and F1B (the camera's pupil
# shift, known from the acquisition), so radii are in mm. The fovea and disc are located once
# in the photograph; in a reconstruction, their view-0 pixels are traced through view 0's
# *estimated* pose and distortion onto the fitted sphere.

# %%
analyses = [analyse_rendered_eye(name, eye, k, IMAGE_SIZE_PX, SEED) for name, eye, k in tqdm(eyes, desc="eyes")]
rows = [a.table3_row for a in analyses]
save_table(rows, NOTEBOOK, "table3", "Table III layout: vertical/horizontal curvature and fovea-disc angle per rendered "
           "eye, truth vs persp-caba-ldu vs affine CABA-LDU (BIC model; 'collapsed' where the upgrade flattened it)")
save_table([a.accuracy_row for a in analyses], NOTEBOOK, "correspondence_accuracy", "Bifurcation correspondences per "
           "rendered set and their error against the renderer (px)")
first = analyses[0]
png = overlay_png(first.images, first.correspondences, list(VIEW_NAMES))
save_image(cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB),
           NOTEBOOK, f"overlay_{first.name}", f"Matched bifurcations in the four rendered views of eye {first.name}")
for r in rows:
    affine = "collapsed" if r["affine_vertical_deg"] == COLLAPSED else \
        f"{r['affine_vertical_deg']:5.1f}/{r['affine_horizontal_deg']:5.1f}"
    print(f"{r['eye']:12s} truth {r['true_vertical_deg']:5.1f}/{r['true_horizontal_deg']:5.1f}°  persp "
          f"{r['persp_vertical_deg']:5.1f}/{r['persp_horizontal_deg']:5.1f}° (±{r['persp_sigma_vertical_deg']:.1f}, "
          f"{r['persp_distortion_model']})  affine {affine}  fovea-disc truth {r['true_fovea_disc_deg']:.1f}°, "
          f"persp {r['persp_fovea_disc_deg']:.1f}°  radius truth {r['true_radius_mm']:.1f}, persp "
          f"{r['persp_radius_mm']:.1f} ± {r['persp_radius_sigma_mm']:.1f} mm")

# %% [markdown]
# ## Table II on the six eyes: which distortion model?
#
# For every eye, CABA (no distortion) and CABA-LDU with each of the five models of table I
# are fitted, once by the paper's affine route and once by the perspective route (whose
# "auto" run fits all six models from one start). The tables give e2 and BIC per model; the
# selection table compares each criterion's pick with the smallest model that contains the
# eye's true distortion. Three eyes have none (CABA is right), two the paper's five
# coefficients (LDU(5)) and one a pure barrel kc1 = −0.2 (LDU(2)).

# %%
table2 = [r for a in analyses for r in a.table2_rows]
models = list(dict.fromkeys(r["model"] for r in table2))


def table2_layout(key):
    """One row per eye and route, one column per model; a collapsed affine fit reads 'collapsed'."""
    cells = {(r["eye"], r["method"], r["model"]): COLLAPSED if r["collapsed"] else r[key] for r in table2}
    return [{"eye": eye, "route": route, "true_model": next(r["true_model"] for r in table2 if r["eye"] == eye),
             **{m: cells[eye, route, m] for m in models}} for eye, route in dict.fromkeys((r["eye"], r["method"])
                                                                                         for r in table2)]


save_table(table2_layout("e2"), NOTEBOOK, "table2_eyes_e2", "Table II on the six rendered eyes: e2 (eq. 22) per "
           "model, affine and perspective routes ('collapsed': the affine upgrade flattened the depth axis)")
save_table(table2_layout("bic"), NOTEBOOK, "table2_eyes_bic", "Table II on the six rendered eyes: BIC of the "
           "reprojection residuals per model (lower is better), affine and perspective routes")
selection = model_selection_rows(table2)
save_table(selection, NOTEBOOK, "table2_eyes_selection", "Model selected by e2 and by BIC on each rendered eye, "
           "against the smallest model containing its true distortion")
for s in selection:
    print(f"{s['eye']:12s} {s['method']:11s} true {s['true_model']:7s} e2 picks {s['selected_by_e2']:9s} BIC picks "
          f"{s['selected_by_bic']:7s} ({s['n_collapsed']} of {len(models)} affine fits collapsed)"
          if s["method"] == "affine" else
          f"{s['eye']:12s} {s['method']:11s} true {s['true_model']:7s} e2 picks {s['selected_by_e2']:9s} BIC picks "
          f"{s['selected_by_bic']}")

# %% [markdown]
# ## Fig. 9: each fundus image on its estimated sphere
#
# View F1A of each eye is traced onto the sphere its reconstruction estimated: each pixel of a
# polar grid over the image's aperture (found in the image itself) is undistorted with the
# *estimated* distortion, turned into a ray of the *estimated* camera and intersected with the
# *estimated* sphere, so the picture shows what the reconstruction believes, not the renderer's
# truth. The grey lines are the scale: circles of latitude every 15° and half-meridians every
# 30° of that sphere's posterior half, so a curvature of 30° spans two rings (and the radius in
# each title turns degrees into millimetres, 1° = R π / 180); the yellow dots are the
# reconstructed bifurcations.

# %%
def cap_of(a):
    """Mesh, sphere and viewing axis of eye ``a``'s fig. 9 view (F1A)."""
    res = a.perspective
    mesh = textured_cap(EstimatedView.of(res, 0, a.intrinsics), a.images[0], res.center, res.radius)
    return mesh, res.center, res.radius, res.points.mean(axis=0) - res.center


view_angles = {"azimuth_deg": FIG9_AZIMUTH_DEG, "elevation_deg": FIG9_ELEVATION_DEG}
caps = [cap_of(a) for a in analyses]
shots = [render_cap(mesh, a.images[0], c, r, axis, a.perspective.points, **view_angles)
         for a, (mesh, c, r, axis) in zip(analyses, caps, strict=True)]
save_image(shots[0], NOTEBOOK, "fig9_sphere", f"Fig. 9: view F1A of eye {first.name} mapped onto the sphere "
           "estimated by persp-caba-ldu, with its estimated camera and distortion (grey: circles of latitude every 15° "
           "and half-meridians every 30° of that sphere; yellow: reconstructed bifurcations)")
n_cols = min(3, len(analyses))
n_rows = -(-len(analyses) // n_cols)
fig, axes = plt.subplots(n_rows, n_cols, figsize=(5 * n_cols, 4.6 * n_rows), squeeze=False)
for ax in axes.ravel():
    ax.axis("off")
for ax, a, shot in zip(axes.ravel(), analyses, shots):
    r = a.table3_row
    ax.imshow(shot)
    ax.set_title(f"{a.name}: {r['persp_vertical_deg']:.1f}° / {r['persp_horizontal_deg']:.1f}° "
                 f"(truth {r['true_vertical_deg']:.1f}° / {r['true_horizontal_deg']:.1f}°)\n"
                 f"radius {r['persp_radius_mm']:.1f} mm (truth {r['true_radius_mm']:.1f} mm)", fontsize=11)
save_figure(fig, NOTEBOOK, "fig9_grid", "Fig. 9 for every rendered eye: view F1A on the sphere estimated by "
            "persp-caba-ldu (grey: latitude every 15°, meridians every 30°); titles give the estimated vertical / "
            "horizontal curvature and radius beside the truth")

# %% [markdown]
# **Turn it with the mouse.** In JupyterLab the cell below shows the first eye's cap as an
# interactive 3-D view (pyvista's trame backend); under papermill, and wherever
# `PYVISTA_JUPYTER_BACKEND=static` is set, it is the same picture, static.

# %%
mesh0, center0, radius0, axis0 = caps[0]
cap_plotter(mesh0, first.images[0], center0, radius0, axis0, first.perspective.points, **view_angles).show()

# %% [markdown]
# ## Your own images (optional)

# %%
user = Path(USER_IMAGE_DIR) if USER_IMAGE_DIR else None
if user and user.exists():
    names = [user / f"{v}.png" for v in VIEW_NAMES]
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
                                            view_names=list(VIEW_NAMES))
    print(f"{user}: {corr.points_px.shape[1]} correspondences, curvature {res.curvature.vertical_deg:.1f}° / "
          f"{res.curvature.horizontal_deg:.1f}°, reliable: {res.reliable}")
    for message in res.warnings:
        print("  warning:", message)
else:
    print("USER_IMAGE_DIR not set: only the rendered eyes were used")

# %% [markdown]
# ## Summary

# %%
mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k.endswith("_deg") and not k.startswith("affine")}
err_v = np.mean([abs(r["persp_vertical_deg"] - r["true_vertical_deg"]) for r in rows])
err_h = np.mean([abs(r["persp_horizontal_deg"] - r["true_horizontal_deg"]) for r in rows])
collapsed = sum(r["affine_vertical_deg"] == COLLAPSED for r in rows)
acc = [a.accuracy_row for a in analyses]
print(f"- {len(rows)} rendered eyes, {np.mean([a['n_correspondences'] for a in acc]):.0f} correspondences each on "
      f"average, median error {np.median([a['median_error_px'] for a in acc]):.2f} px.")
print(f"- Curvature (vertical / horizontal): truth {mean['true_vertical_deg']:.1f}° / {mean['true_horizontal_deg']:.1f}°, "
      f"persp-caba-ldu {mean['persp_vertical_deg']:.1f}° / {mean['persp_horizontal_deg']:.1f}° (mean abs error "
      f"{err_v:.1f}° / {err_h:.1f}°); paper's real sets {PAPER['vertical_deg']}° / {PAPER['horizontal_deg']}°.")
kept = [r for r in rows if r["affine_vertical_deg"] != COLLAPSED]
kept_err = (f"; where it did not, its vertical curvature is off by "
            f"{np.mean([abs(r['affine_vertical_deg'] - r['true_vertical_deg']) for r in kept]):.1f}° on average"
            if kept else "")
print(f"- Affine CABA-LDU (BIC model): the upgrade collapsed on {collapsed} of {len(rows)} eyes{kept_err}. The camera "
      "at the nodal point is far from affine (notebook 01's δ/Dz): the paper's route does not apply to these sets.")
print(f"- Fovea-disc angle: truth {mean['true_fovea_disc_deg']:.1f}°, persp-caba-ldu {mean['persp_fovea_disc_deg']:.1f}°; "
      f"paper {PAPER['fovea_disc_deg']}° ± 2.2°, anatomy {PAPER['anatomical_fovea_disc_deg']}°.")
for route in ("affine", "perspective"):
    sel = [s for s in selection if s["method"] == route]
    print(f"- Table II, {route} route: e2 picks the true model on {sum(s['e2_right'] for s in sel)} of {len(sel)} "
          f"eyes, BIC on {sum(s['bic_right'] for s in sel)}.")

# %% [markdown]
# The chords span only the bifurcations common to all four 30° views, which is why the curvature
# is ~20-25° on a sphere whose full extent is much larger: the same reason the paper's real-set
# values are small.

# %% [markdown]
# ## Try it yourself
#
# 1. Set `IMAGE_SIZE_PX = 600` (and `QUICK = True` for speed). With fewer pixels per vessel,
#    do you get fewer and less precise bifurcations? Watch `n_correspondences` and
#    `median_error_px` in the correspondence table (`correspondence_accuracy`). Does the
#    curvature's stated ± (the persp column of the printed rows, `table3`) grow with the
#    correspondence error? Why should it: how do fewer points and a larger position error
#    enter the stated σ of a least-squares fit? And does the error against the truth grow by
#    as much as the ± says?
# 2. Change `SEED` to 1 or 2: the rendered noise and illumination change, the eyes do not.
#    How much do the curvatures and the BIC's pick move? That spread is the method's
#    repeatability on one eye; compare it with the stated ±.
# 3. Set `FIG9_AZIMUTH_DEG = 80` and `FIG9_ELEVATION_DEG = 5`: the cap is seen almost edge-on.
#    How does its bend against the globe's lines in `fig9_grid.png` relate to the curvature
#    that table III gives in degrees (each title prints it beside the truth)? The sphere drawn
#    is the estimated one, seen through the estimated camera: could this picture show you that
#    a curvature is wrong, or only what the reconstruction believes?
