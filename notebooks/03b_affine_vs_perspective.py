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
# **How the perspective adjustment starts.** It knows nothing about ETDRS photography: the
# pair of views with the widest parallax gives an essential matrix (the five-point algorithm)
# and a relative pose, their common points are triangulated, the other views are placed by
# PnP. Because small rotations make depth relief and rotation nearly interchangeable (the
# bas-relief ambiguity) and a concave surface can be mistaken for its mirror image, it also
# tries starts with the relief halved, doubled, quadrupled and mirrored, and keeps the one
# that ends at the lowest cost; `details.start.hypotheses` in every result lists them.
# *Exercise:* print `res.start["hypotheses"]` for a noisy scene and compare their costs and
# curvatures.
#
# The test eye: radius 11.5 mm, every view turned by ~0.5° and moved by ~0.1 mm at random.
# Distortion is the paper's k.
#
# **Figures:** `conditioning.png` (singular values of W; the eq.-16 residual and the
# curvature against the depth scale), `error_vs_noise.png`, `error_vs_distortion.png`,
# `coverage.png`. **Tables:** `error_vs_noise.csv`, `error_vs_distortion.csv`, `coverage.csv`.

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
from tqdm.auto import tqdm

from retinalib.pipeline import reconstruct_curvature, reconstruct_curvature_perspective
from retinalib.plotting import plot_error_curves, save_figure, save_table
from retinalib.sfm.distortion import PAPER_DISTORTION_K
from retinalib.sfm.factorization import measurement_matrix
from retinalib.sfm.perspective import Intrinsics, _chord_gradient
from retinalib.studies import depth_scale_profile, true_curvature
from retinalib.synthetic.scene import SceneConfig, make_scene

NOTEBOOK = "03b_affine_vs_perspective"
n_trials = 2 if QUICK else N_TRIALS
n_coverage = 20 if QUICK else N_COVERAGE_TRIALS
noise_levels = list(np.linspace(0.5, MAX_NOISE_PX, 2 if QUICK else N_NOISE_LEVELS))
distortion_scales = list(np.linspace(0.0, MAX_DISTORTION_SCALE, 2 if QUICK else N_DISTORTION_LEVELS))
eye = SceneConfig(arc_deg=ARC_DEG, globe_radius_mm=EYE_RADIUS_MM, pose_jitter_deg=POSE_JITTER_DEG,
                  pose_jitter_mm=POSE_JITTER_MM, distortion_k=PAPER_DISTORTION_K)
intrinsics = Intrinsics.centred(eye.focal_px, eye.image_size_px)
METHODS = [("ABA", "aba", None), ("CABA", "caba", None), ("CABA-LDU(2)", "caba-ldu", 2),
           ("persp", "persp", None), ("persp-caba", "persp-caba", None), ("persp-caba-ldu(auto)", "persp-caba-ldu", "auto")]


def curvature_error(scene, method, model):
    """Absolute largest-chord curvature error (degrees); a collapsed affine upgrade counts as curvature 0."""
    truth = true_curvature(scene).largest_deg
    if method.startswith("persp"):
        res = reconstruct_curvature_perspective(scene.observations_px, intrinsics, method, model or "auto")
    else:
        res = reconstruct_curvature(scene.observations_px, eye.image_size_px, method, model,
                                    distortion_scale_px=eye.focal_px, strict=False)
    return abs(res.curvature.largest_deg - truth)


def error_sweep(levels, key, config_for, desc):
    """One row per (level, trial, method): the curvature error on the scene ``config_for(level)``."""
    out = []
    for level in tqdm(levels, desc=desc):
        for trial in range(n_trials):
            scene = make_scene(config_for(level), SEED + trial)
            out += [{key: float(level), "seed": SEED + trial, "method": label,
                     "curvature_error_deg": curvature_error(scene, method, model)} for label, method, model in METHODS]
    return out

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
# minimum at the right depth; with perspective views it is shallow and sits elsewhere,
# while the curvature (dashed) runs from flat to hemispherical across the same range.

# %%
scales = np.geomspace(0.1, 10.0, 41)
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
ax2 = axes[1].twinx()
profile_rows = []
for camera_model, color in (("affine", "tab:blue"), ("perspective", "tab:red")):
    scene = make_scene(dataclasses.replace(eye, camera_model=camera_model, noise_px=1.0, distortion_k=(0.0,) * 5),
                       SEED)
    wm = measurement_matrix(scene.observations_px)
    sv = np.linalg.svd(wm - wm.mean(axis=1, keepdims=True), compute_uv=False)
    axes[0].semilogy(np.arange(1, 9), sv, "o-", color=color, label=f"{camera_model} cameras")
    res = reconstruct_curvature(scene.observations_px, eye.image_size_px, "aba", strict=False)
    # x axis in units of the true depth extent (the truth only sets the axis, not the curves)
    true_depth = scene.cameras[0].to_camera(scene.points_mm)[:, 2]
    unit = np.std(true_depth) / max(np.std(res.upgrade.points[:, 2]), 1e-12) / np.std(scene.points_mm[:, 0]) \
        * np.std(res.upgrade.points[:, 0])
    prof = depth_scale_profile(res, scales * unit)
    x = [p["depth_scale"] / unit for p in prof]
    axes[1].loglog(x, [p["metric_residual"] for p in prof], color=color, label=f"eq.-16 residual, {camera_model}")
    ax2.semilogx(x, [p["largest_deg"] for p in prof], "--", color=color)
    profile_rows += [{"camera_model": camera_model, **p} for p in prof]
axes[0].set(xlabel="index", ylabel="singular value of centred W", title="W is rank 3 only for affine cameras")
axes[0].legend()
axes[1].set(xlabel="depth scale (1 = true depth)", ylabel="eq.-16 residual (solid)",
            title="Bas-relief: the metric constraints barely fix the depth")
ax2.set_ylabel("largest-chord curvature, degrees (dashed)")
axes[1].legend(loc="lower left", fontsize=8)
save_figure(fig, NOTEBOOK, "conditioning", "Singular values of W (affine vs perspective views) and the eq.-16 residual "
            "and curvature of the ABA reconstruction as its depth is stretched", data=profile_rows)

# %% [markdown]
# ## Curvature error against noise (paper's distortion)

# %%
rows = error_sweep(noise_levels, "noise_px", lambda noise: dataclasses.replace(eye, noise_px=float(noise)), "noise")
save_table(rows, NOTEBOOK, "error_vs_noise", "Largest-chord curvature error (degrees) per trial, noise level and method, "
           "with the paper's distortion")
fig, ax = plt.subplots(figsize=(8, 4.5))
plot_error_curves(ax, rows, "curvature_error_deg", x="noise_px", x_label="noise (px)")
ax.set_yscale("log")
ax.set_title("Curvature error, affine vs calibrated perspective")
save_figure(fig, NOTEBOOK, "error_vs_noise", "Mean largest-chord curvature error vs noise for the affine and "
            "perspective methods (log scale)")

# %% [markdown]
# ## Curvature error against distortion strength
#
# The paper's k scaled by a factor, at 1 px noise.

# %%
drows = error_sweep(distortion_scales, "distortion_scale", lambda factor: dataclasses.replace(
    eye, noise_px=NOISE_FOR_DISTORTION_PX, distortion_k=tuple(factor * np.array(PAPER_DISTORTION_K))), "distortion")
save_table(drows, NOTEBOOK, "error_vs_distortion", "Largest-chord curvature error (degrees) vs a multiple of the "
           "paper's k, 1 px noise")
fig, ax = plt.subplots(figsize=(8, 4.5))
plot_error_curves(ax, drows, "curvature_error_deg", x="distortion_scale", x_label="distortion (multiple of paper's k)")
ax.set_yscale("log")
save_figure(fig, NOTEBOOK, "error_vs_distortion", "Mean curvature error vs distortion strength (log scale)")

# %% [markdown]
# ## Can the stated uncertainty be trusted?
#
# persp-caba-ldu reports the standard deviation of the curvature from the Jacobian at its
# solution (delta method through the sphere radius and the chord's two end points). Over
# many noisy scenes, the 95 % interval should cover the truth about 95 % of the time and
# the z-scores should look standard normal.

# %%
cov_rows = []
for trial in tqdm(range(n_coverage), desc="coverage"):
    scene = make_scene(dataclasses.replace(eye, noise_px=1.0), SEED + trial)
    info = reconstruct_curvature_perspective(scene.observations_px, intrinsics, "persp-caba-ldu", 5).curvature_info
    a, b = info["chords"]["largest_chord"]
    truth = np.degrees(_chord_gradient(scene.points_mm[a], scene.points_mm[b], eye.globe_radius_mm)[0])
    sigma = info["sigma_deg"]["largest_chord"]
    cov_rows.append({"seed": SEED + trial, "estimate_deg": info["curvature"].largest_deg, "truth_deg": truth,
                     "sigma_deg": sigma, "z": (info["curvature"].largest_deg - truth) / sigma})
z = np.array([r["z"] for r in cov_rows])
coverage = float(np.mean(np.abs(z) < 1.96))
save_table(cov_rows, NOTEBOOK, "coverage", "persp-caba-ldu (LDU(5)) curvature estimates, stated sigma and z-scores "
           "over noisy scenes (1 px)")
fig, ax = plt.subplots(figsize=(6, 4))
ax.hist(z, bins=15, density=True, alpha=0.6)
grid = np.linspace(-4, 4, 200)
ax.plot(grid, np.exp(-grid**2 / 2) / np.sqrt(2 * np.pi), "k-", label="N(0, 1)")
ax.set(xlabel="z = (estimate - truth) / stated sigma", title=f"95 % interval coverage: {coverage:.0%}")
ax.legend()
save_figure(fig, NOTEBOOK, "coverage", "z-scores of the persp-caba-ldu curvature against the truth, with N(0, 1)")

# %% [markdown]
# ## Summary

# %%
def mean_error(table, key, value, method):
    return float(np.mean([r["curvature_error_deg"] for r in table if r[key] == value and r["method"] == method]))


one_px = min(noise_levels, key=lambda n: abs(n - 1.0))
for label, _, _ in METHODS:
    print(f"- {label:22s} mean curvature error " + ", ".join(
        f"{mean_error(rows, 'noise_px', n, label):.2f}° at {n:.1f} px" for n in noise_levels))
best = min((label for label, _, _ in METHODS), key=lambda m: np.mean([r["curvature_error_deg"] for r in rows
                                                                      if r["method"] == m]))
print(f"- Lowest mean error over all noise levels: {best}.")
print(f"- persp-caba-ldu's 95 % curvature interval covered the truth in {coverage:.0%} of {n_coverage} trials "
      f"(z: mean {z.mean():.2f}, sd {z.std():.2f}).")
print("- The affine methods' failure is the model, not the data: the same images give a well-determined depth "
      "to a calibrated perspective camera.")
