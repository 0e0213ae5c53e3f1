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
# # 03b · Affine or perspective cameras? (beyond the paper)
#
# **Question.** Notebook 02 showed that on perspective ETDRS-like views the affine methods
# lose the depth scale. Is that the data or the model? We compare the paper's affine
# methods (ABA, CABA, CABA-LDU) with calibrated perspective bundle adjustment (persp,
# persp-caba, persp-caba-ldu: known focal length, the same sphere prior and distortion
# models), and ask whether the perspective model's stated uncertainty can be trusted.
#
# The test eye: radius `EYE_RADIUS_MM`, every view turned by about `POSE_JITTER_DEG` and moved by
# about `POSE_JITTER_MM` at random (printed below). Distortion is the paper's k.
#
# **Figures:** `conditioning.png` (singular values of W; the eq.-16 residual and the
# curvature against the depth scale), `error_vs_noise.png`, `error_vs_distortion.png`,
# `coverage.png`. **Tables:** `error_vs_noise.csv`, `error_vs_distortion.csv`, `coverage.csv`.

# %% [markdown]
# ## The equations
#
# **Affine camera (the paper's model).** View $i$ maps a retina point $X_j$ (3-D) to the image by
#
# $$
# x_{ij} = A_i X_j + t_i, \qquad A_i \in \mathbb{R}^{2 \times 3},\ t_i \in \mathbb{R}^2 ,
# $$
#
# 8 parameters per view (we estimate general affine cameras; the Euclidean upgrade of eq. 16
# then asks the rows of $A_i$ to be orthogonal and of equal length). Depth enters only linearly,
# so every point of the view is scaled by the same factor whatever its depth.
#
# **Calibrated pinhole camera (persp, not in the paper).** With rotation $R_i$, projection
# centre $C_i$ (mm), focal length $f$ and principal point $c$ (px, both known from calibration;
# here the scene's own),
#
# $$
# x_{ij} = c + f\, \frac{\big(R_i (X_j - C_i)\big)_{1,2}}{\big(R_i (X_j - C_i)\big)_3} ,
# $$
#
# followed, for persp-caba-ldu, by the distortion of eq. 13-14 on $u = (x - c)/f$.
#
# **Why $\delta / D_z$ decides (eq. 7).** Write a point's depth as $Z = D_z + \Delta$, with $D_z$
# the depth of the reference plane and $|\Delta| \le \delta$ the relief of the retina about it. Then
#
# $$
# \frac{f X}{Z} = \frac{f X}{D_z} \left( 1 - \frac{\Delta}{D_z} + O\!\left(\frac{\Delta^2}{D_z^2}\right) \right) ,
# $$
#
# so the affine camera ($f X / D_z$, the first term) errs by a fraction up to $\delta / D_z$ of a
# point's distance from the image centre. The paper argues the affine model from
# $\delta / D_z$ = 3-6 % for ETDRS; the next cell prints ours and what that fraction is in px.
#
# **The perspective bundle adjustment with the sphere prior.** persp-caba and persp-caba-ldu
# minimise
#
# $$
# E = \sum_{i,j} \big\lVert x_{ij} - \hat x_{ij}(R_i, C_i, X_j, k) \big\rVert^2
# + \rho \left( \frac{f}{Z_0} \right)^2 \sum_j \big( \lVert X_j - c_s \rVert - R_s \big)^2 ,
# $$
#
# over the poses, the points, the sphere (centre $c_s$, radius $R_s$) and for -ldu the free
# coefficients $k$ of one table-I model ("auto": none or one of the five, chosen by BIC as in
# notebook 03). $Z_0$ is the mean depth of the points in their views, so $f / Z_0$ turns mm into
# px and $\rho = 1$ (our default) weighs a prior residual like one pixel. Unlike the affine CABA
# (eq. 12, an ellipsoid), the prior is a sphere: a perspective reconstruction is metric up to
# a similarity, and an ellipsoid's extra freedom would absorb exactly the depth-scale error.
# persp is the same without the prior ($\rho = 0$).
#
# **Curvature (eq. 23).** A chord of length $r$ between two retina points on the sphere of
# radius $R$ spans the angle
#
# $$
# \theta = 2 \arcsin \frac{r}{2R} ;
# $$
#
# the errors below are for the largest chord (the two points farthest apart), in degrees.
#
# **The z-score of the coverage figure.** persp-caba-ldu states a standard deviation
# $\hat\sigma_\theta$ for its $\hat\theta$ by the delta method,
# $\hat\sigma_\theta^2 = \nabla\theta^\top \hat\Sigma\, \nabla\theta$, with $\hat\Sigma$ the covariance of
# the chord's two end points and the sphere $(c_s, R_s)$ from the Gauss-Newton matrix at the
# solution, scaled by the residual variance. Against the truth $\theta$ (the same two points on
# the true sphere),
#
# $$
# z = \frac{\hat\theta - \theta}{\hat\sigma_\theta}
# $$
#
# should be standard normal if the stated uncertainty is right, and the 95 % interval
# $\hat\theta \pm 1.96\, \hat\sigma_\theta$ covers $\theta$ exactly when $|z| < 1.96$.

# %% [markdown]
# **Intuition: the affine methods (ABA, CABA, CABA-LDU).** They treat every view as a distant
# camera: depth only shifts and scales the image as a whole. That makes the reconstruction a
# linear problem (factorization), which is why the paper uses it, but the depth relief then
# shows only through the small rotations between views, and the bas-relief ambiguity (a
# deeper surface seen under smaller rotations looks the same) leaves the depth scale loose. It
# works when $\delta/D_z$ times the image size is below the noise; it fails when perspective
# moves points by more than that, because the model then has to bend the surface to explain it.
#
# **Intuition: the calibrated perspective camera (persp).** Knowing $f$, the division by the
# true depth of every point is modelled, so depth differences change the image in a way the
# affine camera cannot mimic: perspective itself carries depth information. It needs a
# calibrated focal length and a non-linear start (below), and noise can still trade relief for
# rotation when the views differ by only a few degrees.
#
# **Intuition: the sphere prior (persp-caba).** It adds one statement: the points lie near a
# sphere. A stretched or flattened reconstruction is no longer a sphere, so the prior pins the
# depth scale where the images leave it loose. It fails if the retina is far from spherical
# (then the prior biases the shape).
#
# **Intuition: the distortion update (persp-caba-ldu).** A lens bends the image radially and
# tangentially; without a model for it the bundle adjustment explains the bending with a wrong
# shape. Estimating the table-I coefficients removes that error; "auto" lets BIC keep none when
# the data show no distortion.
#
# **How the perspective adjustment starts.** It knows nothing about ETDRS photography: the
# pair of views with the widest parallax gives an essential matrix (the five-point algorithm)
# and a relative pose, their common points are triangulated, the other views are placed by
# PnP. Because small rotations make depth relief and rotation nearly interchangeable (the
# bas-relief ambiguity) and a concave surface can be mistaken for its mirror image, it also
# tries starts with the relief halved, doubled, quadrupled and mirrored, and keeps the one
# that ends at the lowest cost; `res.start["hypotheses"]` of every perspective result lists
# them with their costs.

# %% tags=["parameters"]
SEED = 0
N_TRIALS = 10
N_COVERAGE_TRIALS = 100
MAX_NOISE_PX = 2.0
N_NOISE_LEVELS = 4
NOISE_FOR_DISTORTION_PX = 1.0
MAX_DISTORTION_SCALE = 2.0
N_DISTORTION_LEVELS = 5
ARC_DEG = 40.0
EYE_RADIUS_MM = 11.5
POSE_JITTER_DEG = 0.5
POSE_JITTER_MM = 0.1
QUICK = False

# %%
import dataclasses

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D
from tqdm.auto import tqdm

from retinalib.evaluation.selection_studies import bas_relief_profile, coverage_row, error_sweep, mean_table
from retinalib.geometry.distortion import PAPER_DISTORTION_K
from retinalib.synthetic.scene import SceneConfig, affine_validity_ratio, field_relative_depth, make_scene
from retinalib.viz.plotting import plot_error_curves, save_figure, save_table

NOTEBOOK = "03b_affine_vs_perspective"
n_trials = 2 if QUICK else N_TRIALS
n_coverage = min(N_COVERAGE_TRIALS, 20) if QUICK else N_COVERAGE_TRIALS
seeds = [SEED + t for t in range(n_trials)]
noise_levels = list(np.linspace(0.5, MAX_NOISE_PX, 2 if QUICK else N_NOISE_LEVELS))
distortion_scales = list(np.linspace(0.0, MAX_DISTORTION_SCALE, 2 if QUICK else N_DISTORTION_LEVELS))
eye = SceneConfig(arc_deg=ARC_DEG, globe_radius_mm=EYE_RADIUS_MM, pose_jitter_deg=POSE_JITTER_DEG,
                  pose_jitter_mm=POSE_JITTER_MM, distortion_k=PAPER_DISTORTION_K)
METHODS = [("ABA", "aba", None), ("CABA", "caba", None), ("CABA-LDU(2)", "caba-ldu", 2),
           ("persp", "persp", None), ("persp-caba", "persp-caba", None), ("persp-caba-ldu(auto)", "persp-caba-ldu", "auto")]
labels = [m[0] for m in METHODS]
ERROR_FLOOR_DEG = 1e-2  # curvature errors below this are exact for any clinical purpose; drawn at the floor
first = make_scene(eye, SEED)
one_field = field_relative_depth(first, 0)
print(f"eye: radius {EYE_RADIUS_MM} mm, {ARC_DEG:.0f}° cap, pose jitter {POSE_JITTER_DEG}° / {POSE_JITTER_MM} mm, "
      f"{n_trials} trials per level, {n_coverage} coverage trials")
print(f"δ/Dz (eq. 7): {one_field:.1%} for one field (as the paper measures it; paper: 3-6 %), "
      f"{affine_validity_ratio(first.points_mm, first.cameras[0]):.1%} cap-wide")
print(f"first-order perspective effect at the image edge ({eye.image_size_px[0] / 2:.0f} px from the centre): up to "
      f"{one_field * eye.image_size_px[0] / 2:.0f} px, against a noise σ of {NOISE_FOR_DISTORTION_PX} px")

# %% [markdown]
# ## Conditioning, shown plainly
#
# Left: the singular values of the centred measurement matrix W. Exact affine cameras give
# rank 3; perspective views add a 4th singular value almost as large as the 3rd, i.e. the
# non-affine part of the images is as large as the parallax that carries depth.
#
# Right: take the ABA reconstruction after its Euclidean upgrade and stretch its depth axis
# by s (and the cameras by 1/s): the images do not change, only the metric constraints of
# eq. 16 can tell which s is right. With exact affine cameras their residual has a clear
# minimum at the right depth (s = 1, about 6x below its value at s = 1.6). With perspective
# views it has no minimum in the range at all: it keeps falling towards ever deeper
# reconstructions (at s = 10 it is 9x below its value at the true depth), so the metric
# constraints point the wrong way, while the curvature (dashed) runs from flat to
# hemispherical across the same range.

# %%
fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
ax2 = axes[1].twinx()
profile_rows = []
for camera_model, color in (("affine", "tab:blue"), ("perspective", "tab:red")):
    scene = make_scene(dataclasses.replace(eye, camera_model=camera_model, noise_px=1.0, distortion_k=(0.0,) * 5),
                       SEED)
    prof = bas_relief_profile(scene, np.geomspace(0.1, 10.0, 41))
    sv = prof["singular_values"]
    axes[0].semilogy(np.arange(1, len(sv) + 1), sv, "o-", color=color, label=f"{camera_model} cameras")
    x = [p["relative_depth_scale"] for p in prof["rows"]]
    axes[1].loglog(x, [p["metric_residual"] for p in prof["rows"]], color=color)
    ax2.semilogx(x, [p["largest_deg"] for p in prof["rows"]], "--", color=color)
    profile_rows += [{"camera_model": camera_model, **p} for p in prof["rows"]]
axes[0].set(xlabel="singular value index", ylabel="singular value of centred W (px)",
            title="W is rank 3 only for affine cameras (1 px noise)")
axes[0].legend(loc="upper right")
axes[1].set(xlabel="depth stretch s (1 = true depth)", ylabel="eq.-16 metric residual, normalised (solid)",
            title="Bas-relief: the metric constraints barely fix the depth")
ax2.set_ylabel("largest-chord curvature (degrees, dashed)")
handles = [Line2D([], [], color="tab:blue", label="affine cameras"),
           Line2D([], [], color="tab:red", label="perspective cameras"),
           Line2D([], [], color="k", label="eq.-16 residual"), Line2D([], [], color="k", ls="--", label="curvature")]
axes[1].legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=4, fontsize=9)
save_figure(fig, NOTEBOOK, "conditioning", "Left: singular values of the centred measurement matrix W for exact "
            "affine and for perspective views (1 px noise). Right: the eq.-16 residual (solid) and the largest-chord "
            "curvature (dashed) of the ABA reconstruction as its depth is stretched by s", data=profile_rows)


# %% [markdown]
# ## Curvature error against noise (paper's distortion)

# %%
def floored(rows):  # the log axis starts at the floor: exact recoveries are drawn there
    return [{**r, "curvature_error_deg": max(r["curvature_error_deg"], ERROR_FLOOR_DEG)} for r in rows]


def error_figure(rows, x, x_label, title):
    fig, ax = plt.subplots(figsize=(9, 4.5))
    plot_error_curves(ax, floored(rows), "curvature_error_deg", x=x, x_label=x_label, methods=labels)
    ax.set(yscale="log", ylabel="largest-chord curvature error (degrees)", title=title)
    ax.set_ylim(bottom=ERROR_FLOOR_DEG)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9, title="method")
    return fig


band = f"shaded: 16th-84th percentile over {n_trials} trials"
rows = error_sweep(noise_levels, "noise_px", lambda noise: dataclasses.replace(eye, noise_px=float(noise)), METHODS,
                   seeds, progress=lambda levels: tqdm(levels, desc="noise"))
save_table(rows, NOTEBOOK, "error_vs_noise", "Largest-chord curvature error (degrees) per trial, noise level σ (px) "
           "and method, with the paper's distortion")
fig = error_figure(rows, "noise_px", "noise σ (px)", "Curvature error, affine vs calibrated perspective")
save_figure(fig, NOTEBOOK, "error_vs_noise", f"Mean largest-chord curvature error against the noise σ for the affine "
            f"and perspective methods, paper's distortion (log scale; {band}; errors below {ERROR_FLOOR_DEG:g}° drawn "
            "at that floor)")

# %% [markdown]
# ## Curvature error against distortion strength
#
# The paper's k scaled by a factor, at `NOISE_FOR_DISTORTION_PX` noise.

# %%
drows = error_sweep(distortion_scales, "distortion_scale", lambda factor: dataclasses.replace(
    eye, noise_px=NOISE_FOR_DISTORTION_PX, distortion_k=tuple(factor * np.array(PAPER_DISTORTION_K))), METHODS,
    seeds, progress=lambda levels: tqdm(levels, desc="distortion"))
save_table(drows, NOTEBOOK, "error_vs_distortion", "Largest-chord curvature error (degrees) vs a multiple of the "
           f"paper's k, noise σ = {NOISE_FOR_DISTORTION_PX} px")
fig = error_figure(drows, "distortion_scale", "distortion (multiple of the paper's k)",
                   f"Curvature error against lens distortion (noise σ = {NOISE_FOR_DISTORTION_PX} px)")
save_figure(fig, NOTEBOOK, "error_vs_distortion", "Mean largest-chord curvature error against the distortion "
            f"strength (a multiple of the paper's k) at noise σ = {NOISE_FOR_DISTORTION_PX} px (log scale; {band}; "
            f"errors below {ERROR_FLOOR_DEG:g}° drawn at that floor)")

# %% [markdown]
# ## Can the stated uncertainty be trusted?
#
# persp-caba-ldu (here with LDU(5), all five coefficients) reports $\hat\sigma_\theta$ for the
# curvature (the delta method above). Over many noisy scenes, the 95 % interval should cover
# the truth about 95 % of the time and the z-scores should look standard normal.

# %%
cov_rows = [coverage_row(make_scene(dataclasses.replace(eye, noise_px=1.0), SEED + trial), 5)
            for trial in tqdm(range(n_coverage), desc="coverage")]
z = np.array([r["z"] for r in cov_rows])
coverage = float(np.mean(np.abs(z) < 1.96))
save_table(cov_rows, NOTEBOOK, "coverage", "persp-caba-ldu (LDU(5)) largest-chord curvature estimates, truth, stated "
           "sigma (degrees) and z-scores over noisy scenes (σ = 1 px)")
fig, ax = plt.subplots(figsize=(7, 4.2))
z_lim = max(4.0, float(np.ceil(np.abs(z).max())))  # every z shown, in bins of 0.5
ax.hist(z, bins=np.arange(-z_lim, z_lim + 0.25, 0.5), density=True, alpha=0.6, label=f"z over {n_coverage} scenes")
grid = np.linspace(-z_lim, z_lim, 200)
ax.plot(grid, np.exp(-grid**2 / 2) / np.sqrt(2 * np.pi), "k-", label="standard normal N(0, 1)")
for edge in (-1.96, 1.96):
    ax.axvline(edge, color="0.5", ls=":", lw=1)
ax.set(xlabel="z = (estimate - truth) / stated σ (dimensionless)", ylabel="probability density",
       title=f"95 % interval covers the truth in {coverage:.0%} of {n_coverage} scenes")
ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9)
save_figure(fig, NOTEBOOK, "coverage", f"Histogram of the z-scores of the persp-caba-ldu curvature against the truth "
            f"over {n_coverage} noisy scenes (σ = 1 px), with the standard normal density; dotted: |z| = 1.96, the 95 % "
            "interval's edges")

# %% [markdown]
# ## Summary

# %%
by_noise = mean_table(rows, "method", "noise_px", "curvature_error_deg", rows=labels)
for row in by_noise:
    print(f"- {row['method']:22s} mean curvature error " + ", ".join(f"{row[n]:.2f}° at σ = {n:.1f} px"
                                                                    for n in noise_levels))
by_distortion = mean_table(drows, "method", "distortion_scale", "curvature_error_deg", rows=labels)
weak, strong = distortion_scales[0], distortion_scales[-1]
for row in by_distortion:
    print(f"- {row['method']:22s} mean curvature error {row[weak]:.2f}° at {weak:g} x k, {row[strong]:.2f}° at "
          f"{strong:g} x k (σ = {NOISE_FOR_DISTORTION_PX} px)")
best = min(labels, key=lambda m: np.mean([r["curvature_error_deg"] for r in rows if r["method"] == m]))
print(f"- Lowest mean error over all noise levels: {best}.")
print(f"- persp-caba-ldu's 95 % curvature interval covered the truth in {coverage:.0%} of {n_coverage} trials "
      f"(z: mean {z.mean():.2f}, sd {z.std():.2f}).")

# %% [markdown]
# What the numbers above show: the affine methods' failure is the model, not the data. The same
# images give a well-determined depth to a calibrated perspective camera.

# %% [markdown]
# ## Try it yourself
#
# 1. Set `MAX_DISTORTION_SCALE` to 4.0 (four times the paper's k). The perspective methods
#    without a distortion model (persp, persp-caba) lose accuracy steeply at the strongest
#    distortion, because they must explain the bent images with a wrong shape, while
#    persp-caba-ldu(auto) stays about where it was at no distortion. CABA-LDU(2) stays far
#    above it at every distortion, from no distortion on: its error is the affine camera's
#    perspective bias, which its kc1 partly absorbs, and it scatters from under a degree to tens
#    of degrees between trials, more than the distortion moves it. Read the summary's second
#    block of lines (and `error_vs_distortion.png`).
# 2. Set `ARC_DEG` to 20.0 (a smaller patch of retina). δ/Dz drops (first printed lines), so
#    perspective should matter less: do the affine methods do better at low noise in
#    `error_vs_noise.png`? The smaller cap also carries less relief. At the highest noise,
#    which methods lose the depth scale (an error near the whole curvature, in the summary's
#    first block of lines), and does persp-caba's sphere prior hold it? Then read the coverage
#    line and `coverage.png`: does the stated 95 % interval still cover the truth about 95 % of
#    the time, and do the z-scores stay close to N(0, 1)? The stated σ comes from linearising
#    the estimate around the solution (the delta method): is that linearisation as good when
#    the relief that fixes the curvature is small against the noise?
#
# (Exercise 1 and the drop of δ/Dz are checked by `tests/test_exercises.py`.)
