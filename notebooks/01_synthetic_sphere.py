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
# # 01 · The paper's synthetic retina (fig. 5)
#
# **Question.** What does the synthetic set of Chanwimaluang et al. look like: a partial
# sphere of curvature 90° with n = 300 points, seen by four cameras in the ETDRS setting
# (fields 1 and 2, each a stereo pair)? And is the affine camera justified for it?
#
# **Figures and tables made here**
#
# - `scene_3d.png`: the points and the four projection centres in the eye, axes in mm.
# - `synthetic_images.png`: the four synthetic images of the points.
# - `affine_validity.csv`: the relative depth δ/Dz of eq. 7 per view, beside the paper's 3–6 %.
# - `w_singular_values.csv`: singular values of the centred measurement matrix W.
#
# The set is written to `data_synthetic/` with a manifest (seed, parameters, version).

# %% [markdown]
# ## The equations
#
# **The affine camera.** View i maps a 3-D point $\mathbf X_j$ (mm) to an image point (px) by
#
# $$\mathbf x_{ij} = \begin{bmatrix} x_{ij} \\ y_{ij} \end{bmatrix} = A_i \mathbf X_j + \mathbf t_i ,$$
#
# with $A_i$ a 2 × 3 matrix and $\mathbf t_i$ a 2-vector. The paper counts 6 parameters per
# camera because it centres the data first (the translation drops out); the library keeps
# $\mathbf t_i$ (8 parameters per camera) because lens distortion (notebook 02) does not commute
# with centring. Our synthetic images are made by real pinhole cameras
# ($x = f X_c / Z_c + c_x$ in the camera frame), except in the "exact affine" set below, which
# uses weak perspective ($Z_c$ replaced by its mean).
#
# **The measurement matrix and its rank-3 factorization (Tomasi–Kanade, as the paper uses it).**
# Stack the n observations of the v views into a 2v × n matrix and subtract each row's mean:
#
# $$W = \begin{bmatrix} x_{11} & \cdots & x_{1n} \\ y_{11} & \cdots & y_{1n} \\ \vdots & & \vdots \\
#   y_{v1} & \cdots & y_{vn} \end{bmatrix}, \qquad
#   \tilde W = W - \bar{\mathbf w}\,\mathbf 1^\top = \underbrace{\begin{bmatrix} A_1 \\ \vdots \\ A_v
#   \end{bmatrix}}_{P\ (2v \times 3)} \underbrace{\begin{bmatrix} \tilde{\mathbf X}_1 & \cdots &
#   \tilde{\mathbf X}_n \end{bmatrix}}_{M\ (3 \times n)} .$$
#
# For exact affine cameras $\tilde W$ has rank 3, so the SVD $\tilde W = U \Sigma V^\top$ gives
#
# $$P = U_3 \Sigma_3^{1/2}, \qquad M = \Sigma_3^{1/2} V_3^\top ,$$
#
# unique up to an affine change of frame $P H^{-1},\ H M$ (the library fixes it by making
# camera 0 $[I_2\ 0]$). The singular values $\sigma_1 \ge \sigma_2 \ge \dots$ of $\tilde W$ measure how
# affine the images are: $\sigma_4 / \sigma_3 = 0$ for affine cameras without noise.
#
# **When is the affine camera justified? (eq. 7).** Expanding the pinhole projection about the
# mean depth $D_z$ of the scene, $f X / Z = (f / D_z)\, X\, (1 - (Z - D_z)/D_z + \dots)$: the
# affine model's relative error is of the order of
#
# $$\frac{\delta}{D_z}, \qquad D_z = \frac{1}{|V_i|}\sum_{j \in V_i} Z_{ij}, \qquad
#   \delta = \max_{j \in V_i} |Z_{ij} - D_z| \qquad \text{(eq. 7)},$$
#
# where $Z_{ij}$ is the depth of point j in camera i's frame and $V_i$ the points that view i
# sees (inside its frame). The paper quotes **δ/Dz ≈ 3–6 %** for one ETDRS field. We also give a
# cap-wide version, $(\max_j Z_{ij} - \min_j Z_{ij}) / \operatorname{mean}_j Z_{ij}$ over every point
# of the cap (in frame or not), which is what the factorization of the whole set has to absorb.
#
# **Intuition (affine camera and factorization).** Far from a shallow object, every point is
# magnified by about the same factor, so projection becomes linear and all views together form
# a matrix of rank 3: three numbers per point explain every image. The SVD finds those three
# numbers in one step, without any starting guess. It fails when the depth range is not small
# against the distance (points nearer the camera are magnified more, which no linear map can
# express: a 4th singular value appears) and when the views barely rotate (the depth axis is
# then weakly fixed; notebook 02).

# %% tags=["parameters"]
SEED = 0
ARC_DEG = 90.0
N_POINTS = 300
REALISTIC_ARC_DEG = 40.0
NOISE_PX = 0.0
QUICK = False
OUT_DIR = "../data_synthetic/paper_fig5"

# %%
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

from retinalib.curvature.affine.factorization import measurement_matrix
from retinalib.synthetic.scene import (
    VIEW_NAMES,
    SceneConfig,
    affine_validity_ratio,
    field_relative_depth,
    make_scene,
    save_scene,
)
from retinalib.viz.plotting import save_figure, save_table

NOTEBOOK = "01_synthetic_sphere"
config = SceneConfig(arc_deg=ARC_DEG, n_points=N_POINTS, noise_px=NOISE_PX)
scene = make_scene(config, SEED)
realistic = make_scene(SceneConfig(arc_deg=REALISTIC_ARC_DEG, n_points=N_POINTS, noise_px=NOISE_PX), SEED)
print(f"focal length {config.focal_px:.1f} px for a {config.field_of_view_deg:.0f}° field on "
      f"{config.image_size_px[0]} px; {scene.n_views} views; {config.n_points} points")

# %% [markdown]
# ## The eye and the cameras
#
# The globe is centred at the origin; the retina points lie on a cap around the posterior
# pole (+z). Each view's projection centre sits near the eye's nodal point, in front of the
# globe centre: fields 1 and 2 are reached by turning the camera about the globe centre, and
# each stereo pair by moving it sideways in the pupil. The cell below gives this run's numbers.

# %%
display(Markdown(
    f"Globe radius {config.globe_radius_mm:g} mm; nodal point {config.nodal_offset_mm:g} mm in front of the globe "
    f"centre; fields turned by ±{config.field_rotation_deg:g}°; stereo pairs ±{config.pupil_shift_mm:g} mm apart "
    f"in the pupil; {config.field_of_view_deg:g}° field of view on {config.image_size_px[0]} × "
    f"{config.image_size_px[1]} px."))

# %%
fig = plt.figure(figsize=(9, 7))
ax = fig.add_subplot(projection="3d")
u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 37), np.linspace(0, np.pi, 19))
r = config.globe_radius_mm
ax.plot_wireframe(r * np.cos(u) * np.sin(v), r * np.sin(u) * np.sin(v), r * np.cos(v), color="0.8", lw=0.4)
ax.scatter(*scene.points_mm.T, s=5, c="crimson", label=f"{config.n_points} retina points ({ARC_DEG:g}° cap)")
centers = np.array([c.center_mm for c in scene.cameras])
ax.scatter(*centers.T, s=40, c="navy", depthshade=False, label="projection centres (F1A, F1B, F2A, F2B)")
for cam in scene.cameras:
    ax.plot(*np.stack([cam.center_mm, cam.center_mm + (r + config.nodal_offset_mm) * cam.rotation[2]]).T,
            color="navy", lw=1)
ax.set(xlabel="x (mm)", ylabel="y (mm)", zlabel="z (mm, towards the posterior pole)",
       title="The synthetic eye: retina points and the four ETDRS views")
ax.set_box_aspect((1, 1, 1))
ax.view_init(elev=20, azim=-35)
ax.legend(loc="upper left", bbox_to_anchor=(0.0, 1.0), fontsize=9)
save_figure(fig, NOTEBOOK, "scene_3d",
            f"Synthetic retina: {config.n_points} points on a {ARC_DEG:g}° cap (red) of a globe of radius "
            f"{config.globe_radius_mm:g} mm (grey wireframe), the four ETDRS projection centres and their viewing axes "
            "(blue); axes in mm",
            data=[{"kind": "point", "x_mm": x, "y_mm": y, "z_mm": z} for x, y, z in scene.points_mm]
            + [{"kind": f"centre {n}", "x_mm": x, "y_mm": y, "z_mm": z} for n, (x, y, z) in zip(VIEW_NAMES, centers)])

# %% [markdown]
# ## The four synthetic images
#
# The grey square is the image frame of one ETDRS field. The paper's 90° cap is much wider
# than one field: most of its points fall outside the frames, which the paper's synthetic
# study ignores (every point is kept, as factorization needs). A smaller cap, in orange, is
# what four real ETDRS views can share.

# %%
fig, axes = plt.subplots(1, 4, figsize=(16, 4.0), sharex=True, sharey=True, layout="constrained")
w, h = config.image_size_px
for i, ax in enumerate(axes):
    ax.add_patch(plt.Rectangle((-0.5, -0.5), w, h, color="0.9", label="image frame"))
    ax.scatter(*scene.observations_px[i].T, s=4, c="crimson", label=f"{ARC_DEG:g}° cap")
    ax.scatter(*realistic.observations_px[i].T, s=4, c="darkorange", label=f"{REALISTIC_ARC_DEG:g}° cap")
    ax.set(title=VIEW_NAMES[i], xlabel="x (px)", aspect="equal")
axes[0].set_ylabel("y (px, down)")
axes[0].invert_yaxis()
axes[-1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=9, markerscale=3)
fig.suptitle(f"Synthetic images (fraction of the {ARC_DEG:g}° cap inside the frames: {scene.fraction_in_frame():.0%})")
save_figure(fig, NOTEBOOK, "synthetic_images",
            f"The four synthetic ETDRS images (F1A, F1B, F2A, F2B) of the {ARC_DEG:g}° cap (red) and the "
            f"{REALISTIC_ARC_DEG:g}° cap (orange); grey: the image frame",
            data=[{"view": VIEW_NAMES[i], "point": j, "x": float(x), "y": float(y)}
                  for i in range(scene.n_views) for j, (x, y) in enumerate(scene.observations_px[i])])

# %% [markdown]
# ## Is the affine camera justified? (eq. 7)
#
# `delta_over_dz_one_field` is eq. 7 as the paper measures it (the points one view sees,
# against the plane at their mean depth); `delta_over_dz` is the cap-wide figure.

# %%
validity = []
for label, sc in ((f"{ARC_DEG:g}° cap (paper fig. 5)", scene),
                  (f"{REALISTIC_ARC_DEG:g}° cap (ETDRS overlap)", realistic)):
    for i, (name, cam) in enumerate(zip(VIEW_NAMES, sc.cameras)):
        validity.append({"set": label, "view": name, "delta_over_dz": affine_validity_ratio(sc.points_mm, cam),
                         "delta_over_dz_one_field": field_relative_depth(sc, i)})
save_table(validity, NOTEBOOK, "affine_validity", "Relative depth δ/Dz (eq. 7) per view: cap-wide, and for one field "
           "as the paper measures it (points in the view, against the reference plane at their mean depth); paper: "
           "3–6 % for ETDRS")
for row in validity:
    print(f"{row['set']:32s} {row['view']}: δ/Dz = {row['delta_over_dz']:.1%} cap-wide, "
          f"{row['delta_over_dz_one_field']:.1%} for the field this view sees")

# %% [markdown]
# ## Conditioning of the measurement matrix
#
# For exact affine cameras the centred W has rank 3. Perspective effects add a 4th singular
# value; when it is close to the 3rd, the affine structure (and its depth scale) is weakly
# determined. This is the heart of notebook 02's results. The exact-affine set gets the same
# noise `NOISE_PX` as the others.

# %%
sv_rows = []
exact_affine = make_scene(SceneConfig(arc_deg=REALISTIC_ARC_DEG, n_points=N_POINTS, noise_px=NOISE_PX,
                                      camera_model="affine"), SEED)
for label, sc in ((f"{ARC_DEG:g}° perspective", scene), (f"{REALISTIC_ARC_DEG:g}° perspective", realistic),
                  (f"{REALISTIC_ARC_DEG:g}° exact affine", exact_affine)):
    wm = measurement_matrix(sc.observations_px)
    s = np.linalg.svd(wm - wm.mean(axis=1, keepdims=True), compute_uv=False)
    sv_rows.append({"set": label, **{f"sigma_{k + 1}": float(v) for k, v in enumerate(s[:6])},
                    "sigma4_over_sigma3": float(s[3] / s[2])})
save_table(sv_rows, NOTEBOOK, "w_singular_values", "Singular values σ1..σ6 of the centred W (px); σ4/σ3 measures "
           "non-affine effects (0 for exact affine cameras without noise)")
for row in sv_rows:
    print(f"{row['set']:24s} σ3 = {row['sigma_3']:9.1f}  σ4 = {row['sigma_4']:9.3g}  "
          f"σ4/σ3 = {row['sigma4_over_sigma3']:.3g}")

# %%
out = save_scene(scene, OUT_DIR)
print("wrote", out)

# %% [markdown]
# ## Summary
#
# The cell below states the findings with this run's numbers.

# %%
paper_dz = [r["delta_over_dz"] for r in validity if r["set"].startswith(f"{ARC_DEG:g}")]
real_dz = [r["delta_over_dz"] for r in validity if r["set"].startswith(f"{REALISTIC_ARC_DEG:g}")]
field_dz = [r["delta_over_dz_one_field"] for r in validity]
def place(vals):
    """Where the range of ``vals`` lies against the paper's 3-6 %."""
    lo, hi = min(vals), max(vals)
    return ("inside" if 0.03 <= lo and hi <= 0.06 else "above" if lo > 0.06 else "below" if hi < 0.03
            else "partly outside")


print(f"- The paper's {ARC_DEG:g}° cap has a cap-wide δ/Dz of {min(paper_dz):.1%}–{max(paper_dz):.1%}, "
      f"{place(paper_dz)} the 3–6 % the paper quotes for ETDRS; {scene.fraction_in_frame():.0%} of its observations "
      f"fall inside a {config.field_of_view_deg:g}° frame.")
print(f"- A {REALISTIC_ARC_DEG:g}° cap (what four ETDRS views share) has a cap-wide δ/Dz of "
      f"{min(real_dz):.1%}–{max(real_dz):.1%}, {place(real_dz)} the paper's 3–6 %.")
print(f"- Measured as the paper measures it (one field), δ/Dz is {min(field_dz):.1%}–{max(field_dz):.1%} over both "
      f"caps and all views, {place(field_dz)} the paper's 3–6 %.")
print(f"- Under perspective the 4th singular value of W is {sv_rows[1]['sigma4_over_sigma3']:.2f} of the 3rd for the "
      f"{REALISTIC_ARC_DEG:g}° cap (exact affine cameras: {sv_rows[2]['sigma4_over_sigma3']:.1e}): perspective "
      "effects are of the same size as the parallax that carries depth, however small δ/Dz is per field.")

# %% [markdown]
# ## Try it yourself
#
# Change a value in the `parameters` cell, rerun the notebook, and compare with the summary.
#
# 1. Set `NOISE_PX` to `1.0`. The exact-affine row of `w_singular_values.csv` no longer has
#    σ4/σ3 near 1e-14: noise fills every singular value beyond the 3rd, by about
#    σ (√n + √(2v)) ≈ 20 px for 1 px of noise, 300 points and 4 views, against a σ3 of about
#    130 px, so σ4/σ3 rises to about 0.15. It stays well below the perspective rows' (about
#    0.98), which barely move: there the 4th singular value is the perspective effect, not noise.
#    (δ/Dz does not change: it is a property of the geometry.)
# 2. Set `REALISTIC_ARC_DEG` to `20.0`. The smaller cap is shallower: its cap-wide δ/Dz
#    drops to about 40 % of the 40° cap's (about 1–3 % instead of 4–8 %, below the paper's
#    3–6 %). But its σ4/σ3 stays at about 0.99: σ3, the parallax that carries the depth,
#    shrinks with the cap (about 30 px instead of 125 px) as fast as the perspective effect
#    does. A small δ/Dz does not make the depth easier to recover.
# 3. Set `ARC_DEG` to `40.0` (and `OUT_DIR` to a scratch folder, so the paper's set in
#    `data_synthetic/` is not overwritten). The "paper" set becomes the ETDRS-sized cap: the
#    fraction of observations inside the frames (the title of `synthetic_images.png`) rises from
#    about a third to about 90 %, and its δ/Dz rows match the second set's.
#
# (Each prediction above is checked by `tests/test_exercises.py`.)
