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
# # 06 · Fusing a stereo sequence: tracking and Kalman fusion (Koch 1995, §3.3-§4, fig. 5)
#
# **Question.** One stereo pair gives a depth map with an error that grows with the square of
# the distance. A sequence of pairs sees the same surface again and again: how fast does the
# fused model's depth error fall with the number of views when the camera poses are known,
# and how much is lost when the motion is estimated from the images themselves? Koch reports
# a mean depth error falling from 3.5 mm (one view) to about 0.6 mm after 9 views with known
# poses, and about 1 mm when the motion is estimated (230 mm baseline at 1.3 m, 4° per frame).
#
# The scene is `retinalib.synthetic.house`: a textured house on a turntable, turning 4° per
# frame in front of a rectified rig with the paper's baseline and distance, rendered by exact
# ray casting, so every depth, pose and face is known.
#
# **Figures:** `house_frames.png`, `fig5_depth_error.png`, `error_correlation.png`, `tracking_error.png`,
# `surfaces.png`, `fused_model.png`, `novel_view.png`.
# **Tables:** `fig5_depth_error.csv`, `error_correlation.csv`, `tracking.csv`, `surfaces.csv`.

# %% [markdown]
# ## The equations
#
# **Depth from one pair (eq. 4-7).** A rectified pair with focal length $f$ and baseline $b$
# sees a point at disparity $d$; its depth and its standard deviation from the matching
# uncertainty $\sigma_d$ are
#
# $$ Z = \frac{f\,b}{d}, \qquad \sigma_Z = \frac{Z}{d}\,\sigma_d = \frac{Z^2}{f\,b}\,\sigma_d . $$
#
# **Camera motion from image gradients (eq. 8-11).** Between frames $k$ and $k+1$ the left
# camera moves rigidly, $X' = R X + t$. A pixel $x$ of depth $Z$ moves to
# $x' = \pi\big(K(R\,Z K^{-1}\tilde x + t)\big)$, and brightness constancy $I_{k+1}(x') = I_k(x)$,
# linearised in the rotation $\delta\omega$ and translation $\delta t$, gives one equation per
# pixel with a gradient above the noise:
#
# $$ \nabla I^\top \frac{\partial x'}{\partial X'}\Big[\,[R X]_\times^\top\;\; \mathbb{1}\,\Big]
#    \begin{pmatrix}\delta\omega\\ \delta t\end{pmatrix} = I_k(x) - I_{k+1}(x'), $$
#
# stacked as $A\,\delta p = r$ and solved as a Gauss-Markov estimate with weights $W$ (robust
# Huber weights here), $\delta p = (A^\top W A)^{-1} A^\top W r$, with covariance
# $\Sigma_p = \hat\sigma^2 (A^\top W A)^{-1}$ (eq. 11). The linearisation is iterated and run
# coarse to fine on an image pyramid.
#
# **Kalman fusion per vertex (eq. 12-14).** A model vertex with depth variance $P$ is
# predicted into frame $k$ (depth $Z_k$, variance $P_k = P + J\Sigma_p J^\top$ with the pose's
# covariance), compared with the measured depth $z$ of variance $R = \sigma_Z^2$ at its pixel,
# and updated along the ray:
#
# $$ K = \frac{P_k}{P_k + R}, \qquad Z_k^+ = Z_k + K\,(z - Z_k), \qquad P^+ = (1 - K)\,P_k . $$
#
# With $n$ independent measurements of equal variance the fused standard deviation falls as
# $\sigma_Z/\sqrt{n}$: a factor 3 after 9 views.
#
# **Intuition: direct tracking.** Every textured pixel of known depth predicts where it must
# appear in the next image for a given motion; the motion that makes the two images agree
# best is the estimate. Hundreds of thousands of pixels vote, so the estimate is far more
# precise than any single pixel, and its covariance says how precise.
#
# **Intuition: Kalman fusion.** Each vertex keeps a running weighted mean of what every view
# measured at it, each measurement weighted by the inverse of its variance; a measurement that
# disagrees by more than three standard deviations (an occlusion, a mismatch) is rejected.
# Errors in the poses enter as extra variance, and a pose error that accumulates over the
# frames (drift) is the part no averaging removes.

# %% tags=["parameters"]
SEED = 0
IMAGE_WIDTH_PX = 640
N_FRAMES = 9
STEP_DEG = 4.0
IMAGE_NOISE_GREY = 1.0
NEAREST_MM = 900.0
FARTHEST_MM = 2000.0
SMOOTHNESS = 10.0
KOCH_BASELINE_MM = 40.0
KOCH_NOISE_GREY = 4.0
LONG_FRAMES = 25
LONG_STEP_DEG = 2.0
ROUND_FRAMES = 25
ROUND_STEP_DEG = 15.0
QUICK = False

# %%
import dataclasses

import matplotlib.pyplot as plt
import numpy as np
import pyvista as pv

from retinalib.dense.sequence.pipeline import RectifiedRig, fuse_sequence, stereo_depth
from retinalib.evaluation.metrics import error_correlation_by_lag
from retinalib.evaluation.sequences import fusion_error_by_views, house_fall, house_stereo_options, noisy_grey
from retinalib.geometry.rotation import rotation_angle_deg
from retinalib.synthetic.house import HouseConfig, make_house_sequence
from retinalib.viz.plotting import save_figure, save_image, save_table

NOTEBOOK = "06_sequence_fusion"
PAPER = {"one_view_mm": 3.5, "known_poses_mm": 0.6, "estimated_poses_mm": 1.0}
n_frames = 4 if QUICK else N_FRAMES
width = 320 if QUICK else IMAGE_WIDTH_PX
config = HouseConfig(image_size_px=(width, width * 3 // 4), focal_px=1.25 * width, n_frames=n_frames,
                     step_deg=STEP_DEG, seed=SEED)
seq = make_house_sequence(config)
rng = np.random.default_rng(SEED)
lefts, rights = noisy_grey(seq.left, IMAGE_NOISE_GREY, rng), noisy_grey(seq.right, IMAGE_NOISE_GREY, rng)
rig = RectifiedRig(config.focal_px, config.principal_px, config.baseline_mm)
settings = house_stereo_options(rig, NEAREST_MM, FARTHEST_MM)
d_min, d_num = settings.min_disparity, settings.max_disparity
print(f"{n_frames} frames of {config.image_size_px[0]} x {config.image_size_px[1]} px, f = {config.focal_px:.0f} px, "
      f"baseline {config.baseline_mm:.0f} mm; disparity search {d_min}..{d_min + d_num} px "
      f"(depths {NEAREST_MM:.0f}-{FARTHEST_MM:.0f} mm)")

# %%
fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
for ax, (title, img) in zip(axes, (("frame 0, left", lefts[0]), ("frame 0, right", rights[0]),
                                   (f"frame {n_frames}, left", lefts[-1])), strict=True):
    ax.imshow(img, cmap="gray", vmin=0, vmax=255)
    ax.set_title(title)
    ax.axis("off")
save_figure(fig, NOTEBOOK, "house_frames", "The synthetic house: the first rectified pair and the last left view "
            f"({STEP_DEG:g}° per frame)")

# %% [markdown]
# ## Depth per frame, then fusion with known and with estimated poses
#
# Each pair goes through the improved stereo mode of notebook 05 (disparity with its
# per-pixel matching sigma), and its depth is fused into the model of frame 0's left camera.
# The error of the model is measured along the rays of frame 0 against the exact scene, on
# the vertices frame 0 created (the surface fig. 5 follows).

# %%
depths = [stereo_depth(l, r, rig, settings)[:2] for l, r in zip(lefts, rights, strict=True)]
true_poses = [seq.relative_motion(0, k) for k in range(n_frames)]

# %%
known, known_rows = fusion_error_by_views(seq, lefts, rights, rig, settings, depths, true_poses)
tracked, tracked_rows = fusion_error_by_views(seq, lefts, rights, rig, settings, depths, None)
fig5 = [{"poses": "known", **r} for r in known_rows] + [{"poses": "estimated", **r} for r in tracked_rows]
save_table(fig5, NOTEBOOK, "fig5_depth_error", "Fig. 5: mean and median absolute depth error (mm) of the fused model, "
           "its RMS stated sigma, the share of vertices within 2 stated sigma of the truth and the vertices' mean "
           "depth (mm), after each view, with known and with estimated poses")
fig, ax = plt.subplots(figsize=(8, 4.8))
for rows, label, colour, style in ((known_rows, "known poses", "tab:blue", "-"),
                                   (tracked_rows, "estimated poses", "tab:red", "--")):
    views = [r["views"] for r in rows]
    ax.plot(views, [r["mean_error_mm"] for r in rows], "o" + style, color=colour, label=f"{label}: mean |error|")
    ax.plot(views, [r["median_error_mm"] for r in rows], "s" + style, color=colour, alpha=0.6, mfc="none",
            label=f"{label}: median |error|")
ax.plot(views, [r["rms_stated_sigma_mm"] for r in known_rows], ":", color="k", label="stated sigma (known poses)")
ax.plot([1, 9], [PAPER["one_view_mm"], PAPER["known_poses_mm"]], "x:", color="tab:blue", ms=10,
        label="Koch: 3.5 mm -> 0.6 mm (known)")
ax.plot([9], [PAPER["estimated_poses_mm"]], "x", color="tab:red", ms=10, label="Koch: ~1 mm (estimated)")
ax.set(xlabel="number of views fused", ylabel="depth error (mm, log scale)", yscale="log", ylim=(0.02, 6.0),
       title="Depth error of the fused model (fig. 5)")
ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9)
save_figure(fig, NOTEBOOK, "fig5_depth_error", "Fig. 5: depth error of the fused model against the number of views, "
            "known and estimated poses, log scale (lines: ours; crosses: Koch's figures)", data=fig5)

# %% [markdown]
# ## Why the error falls so slowly: errors that repeat from frame to frame
#
# If every view measured each surface point with an independent error, nine views would divide
# the error by three. Fig. 5 falls far less. The reason is in the matcher, not the fusion: a
# surface point's sub-pixel disparity error is mostly a *bias* of the texture around it and of
# the image interpolation, and the next frame, 4° further on, sees nearly the same texture at
# nearly the same sub-pixel position, so it makes nearly the same error. Below, each frame's
# measured depth at frame 0's vertices (with the true poses) is compared with the exact depth:
# the errors of one vertex correlate strongly between frames, and the correlation decays only
# slowly with the frames between them. The same stereo step on the exact, noise-free images still
# makes about half the error. Fusion averages the part that changes between frames and keeps
# the rest; the fused sigma says so, because it keeps half of each measurement's variance as
# common to all frames (`retinalib.dense.sequence.fusion.CORRELATED_SHARE`), which is why the stated
# sigma of fig. 5 follows the error instead of falling as $1/\sqrt{n}$.

# %%
from retinalib.dense.sequence.fusion import measure_points

reference = known.points()[:known.reference_vertices]
per_frame = []
for k in range(n_frames):
    xk, z_meas, _ = measure_points(reference, *true_poses[k], *depths[k], config.focal_px, config.principal_px)
    per_frame.append(z_meas - seq.ray_depth_mm(k, xk))  # the measured depth's error along frame k's ray
per_frame = np.array(per_frame)
seen_by_all = np.all(np.isfinite(per_frame), axis=0) & np.all(np.abs(per_frame) < 5.0, axis=0)  # not occluded
errors = per_frame[:, seen_by_all]
correlation_rows = error_correlation_by_lag(errors)
exact = [np.round(255.0 * im).astype(np.uint8) for im in (seq.left[0], seq.right[0])]
z_exact = stereo_depth(exact[0], exact[1], rig, settings)[0]
x0, z0_exact, _ = measure_points(reference, np.eye(3), np.zeros(3), z_exact, np.ones_like(z_exact),
                                 config.focal_px, config.principal_px)
bias = (z0_exact - seq.ray_depth_mm(0, x0))[seen_by_all]
fused_of_all = errors.mean(axis=0)
save_table(correlation_rows, NOTEBOOK, "error_correlation", "Correlation of one vertex's depth error between two "
           f"frames, by the frames between them ({int(seen_by_all.sum())} vertices of frame 0 seen by every frame)")
fig, ax = plt.subplots(figsize=(7, 4))
ax.plot([r["frames_apart"] for r in correlation_rows], [r["correlation"] for r in correlation_rows], "o-")
ax.axhline(0.0, color="k", lw=0.8)
ax.set(xlabel="frames between the two measurements", ylabel="correlation of their depth errors", ylim=(-0.1, 1.0),
       title="The same surface point, measured again: the same error")
save_figure(fig, NOTEBOOK, "error_correlation", "Correlation of a vertex's depth error between frames against the "
            "number of frames between them: independent errors would give 0", data=correlation_rows)
print(f"one frame's median |error| {np.median(np.abs(errors[0])):.3f} mm; with the exact, noise-free images "
      f"{np.nanmedian(np.abs(bias)):.3f} mm (the matcher's bias); the mean of all {n_frames} frames' measurements "
      f"{np.median(np.abs(fused_of_all)):.3f} mm, where independent errors would give "
      f"{np.median(np.abs(errors[0])) / np.sqrt(n_frames):.3f} mm")

# %% [markdown]
# ## Fig. 5 on Koch's terms, and where our fall stops
#
# Koch's one view had a standard deviation of 3.5 mm, ours 0.9 mm: his camera was coarser and
# noisier. A fall is comparable only between similar one-view errors, so here the same house is
# seen by a **narrower, noisier rig** (`KOCH_BASELINE_MM`, `KOCH_NOISE_GREY` grey levels of
# noise), whose one-view stated sigma comes near his. Koch's fig. 5 plots the fused depth's
# *standard deviation*; we show it (stated sigma) beside the measured error. Second, on the
# default rig a **longer sequence** (`LONG_FRAMES` frames, `LONG_STEP_DEG`° apart) shows where
# the fall of the measured error stops. Known poses throughout: this is fusion, not tracking.
#
# Two reference points: n independent measurements of equal variance give at most a factor
# √n (3 for nine views); Koch's ×5.8 over nine views is more than that, so his views cannot
# have been independent equal measurements (a gate that removes the first view's mismatches,
# or later views that measure better, would do it).

# %%
koch_config = dataclasses.replace(config, baseline_mm=KOCH_BASELINE_MM)
koch_rows = house_fall(koch_config, KOCH_NOISE_GREY, NEAREST_MM, FARTHEST_MM)
long_config = dataclasses.replace(config, n_frames=6 if QUICK else LONG_FRAMES, step_deg=LONG_STEP_DEG)
long_rows = house_fall(long_config, IMAGE_NOISE_GREY, NEAREST_MM, FARTHEST_MM)
fall_rows = ([{"run": "Koch-like rig", **r} for r in koch_rows] + [{"run": "long sequence", **r} for r in long_rows])
save_table(fall_rows, NOTEBOOK, "fig5_fall", "Fig. 5's fall on other rigs (known poses): a narrower, noisier rig whose "
           "one-view stated sigma is near Koch's 3.5 mm, and a longer sequence on the default rig; per view the mean and "
           "median |depth error| (mm), RMS stated sigma, the share within 2 sigma, and the falls (one view over this "
           "view) of the error and the stated sigma")
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
ax = axes[0]
views = [r["views"] for r in koch_rows]
ax.plot(views, [r["mean_error_mm"] for r in koch_rows], "o-", label="mean |error|")
ax.plot(views, [r["rms_stated_sigma_mm"] for r in koch_rows], "s--", label="stated sigma")
ax.plot(views, [koch_rows[0]["mean_error_mm"] / np.sqrt(v) for v in views], ":", color="0.5",
        label="one view / sqrt(n) (independent errors)")
ax.plot([1, 9], [PAPER["one_view_mm"], PAPER["known_poses_mm"]], "x:", color="k", ms=10,
        label="Koch: 3.5 mm -> 0.6 mm")
ax.set(xlabel="number of views fused", ylabel="depth (mm, log scale)", yscale="log",
       title=f"Koch-like rig: baseline {KOCH_BASELINE_MM:g} mm, noise {KOCH_NOISE_GREY:g} grey levels")
ax.legend(fontsize=8)
ax = axes[1]
views = [r["views"] for r in long_rows]
ax.plot(views, [r["error_fall"] for r in long_rows], "o-", label="fall of the mean |error|")
ax.plot(views, [r["sigma_fall"] for r in long_rows], "s--", label="fall of the stated sigma")
ax.plot(views, np.sqrt(views), ":", color="0.5", label="sqrt(n) (independent errors)")
ax.set(xlabel="number of views fused", ylabel="one view's value over the fused one",
       title=f"Default rig, {len(long_rows)} frames {LONG_STEP_DEG:g}° apart: where the fall stops")
ax.legend(fontsize=8)
save_figure(fig, NOTEBOOK, "fig5_fall", "Left: fig. 5 on a rig whose one-view error is near Koch's (mean |error| and "
            "stated sigma, with sqrt(n) and Koch's figures); right: the fall of the error and of the stated sigma over "
            "a longer sequence on the default rig, against sqrt(n)", data=fall_rows)
k1, k9 = koch_rows[0], koch_rows[min(8, len(koch_rows) - 1)]
plateau = next((r for r in long_rows if r["mean_error_mm"] <= 1.05 * long_rows[-1]["mean_error_mm"]), long_rows[-1])
print(f"Koch-like rig: one view {k1['rms_stated_sigma_mm']:.2f} mm stated sigma, {k1['mean_error_mm']:.2f} mm mean "
      f"|error|; after {k9['views']} views {k9['rms_stated_sigma_mm']:.2f} mm and {k9['mean_error_mm']:.2f} mm: the error "
      f"falls x{k9['error_fall']:.2f} (sqrt(n) = {np.sqrt(k9['views']):.2f}), the stated sigma x{k9['sigma_fall']:.2f}; "
      f"{k9['within_2_sigma']:.0%} within 2 stated sigma")
print(f"long sequence: the error falls x{long_rows[-1]['error_fall']:.2f} over {len(long_rows)} views and is within 5 % "
      f"of its last value from view {plateau['views']} on")

# %% [markdown]
# **What this shows.** On a rig whose single view is as poor as Koch's, the measured error falls
# about as fast as independent errors allow (√n), because image noise, which changes from frame
# to frame, now dominates the matcher's bias. The stated sigma hardly falls there: fusion takes
# half of every measurement's variance as common to all frames (`CORRELATED_SHARE`, measured on
# the default rig, where the bias dominates), so on this rig it is cautious: the error ends well
# inside it. On the default rig the fall stops after about fifteen to twenty views near ×2.3:
# what is left is the part of the matcher's error that every view repeats.

# %% [markdown]
# ## How good is the tracking?
#
# The estimated pose of each frame (chained frame to frame) against the truth, with the
# standard deviation each step's covariance states.

# %%
track_rows = []
for k in range(1, n_frames):
    r_true, t_true = true_poses[k]
    angle = rotation_angle_deg(tracked.poses[k].rotation @ r_true.T)
    cov = tracked.step_covariances[k]
    track_rows.append({"frame": k, "rotation_error_deg": angle,  # frame 0 is the model's, as in fuse's frames.csv
                       "translation_error_mm": float(np.linalg.norm(tracked.poses[k].translation - t_true)),
                       "step_sigma_rotation_deg": float(np.degrees(np.sqrt(np.trace(cov[:3, :3])))),
                       "step_sigma_translation_mm": float(np.sqrt(np.trace(cov[3:, 3:])))})
# the times go with the benchmarks: tables/ stays the same from run to run with the same seeds
time_rows = [{"frame": k, "tracking_time_s": tracked.log[k]["time_s"]} for k in range(1, n_frames)]
save_table(time_rows, NOTEBOOK, "tracking_times", "Wall time of each frame's tracking and fusion (s)",
           section="benchmarks")
save_table(track_rows, NOTEBOOK, "tracking", "Estimated pose of each frame (chained) against the truth, with the "
           "stated 1-sigma of each frame-to-frame step")
fig, axes = plt.subplots(1, 2, figsize=(12, 4))
frames = [r["frame"] for r in track_rows]
for ax, key, sigma, unit in ((axes[0], "rotation_error_deg", "step_sigma_rotation_deg", "degrees"),
                             (axes[1], "translation_error_mm", "step_sigma_translation_mm", "mm")):
    ax.plot(frames, [r[key] for r in track_rows], "o-", label="error of the chained pose")
    ax.plot(frames, [r[sigma] for r in track_rows], "s:", label="stated sigma of one step")
    ax.set(xlabel="frame (0 = the model's frame, as in fuse)", ylabel=f"error ({unit})")
    ax.legend(loc="upper left")
axes[0].set_title("rotation")
axes[1].set_title("translation")
save_figure(fig, NOTEBOOK, "tracking_error", "Tracking: error of each frame's chained pose against the truth, and the "
            "standard deviation one frame-to-frame step states")

# %% [markdown]
# ## The fused model
#
# The vertices of the model fused with estimated poses (including those added where new
# surface came into view), coloured by their fused standard deviation, seen from a viewpoint
# no camera had.

# %%
full = fuse_sequence(lefts, rights, rig, settings, depths=depths)
cloud = pv.PolyData(full.points())
cloud["sigma_mm"] = full.sigma
plotter = pv.Plotter(off_screen=True, window_size=(900, 650))
plotter.set_background("white")
plotter.add_points(cloud, scalars="sigma_mm", cmap="viridis", point_size=2, clim=(0.0, 1.0),
                   scalar_bar_args={"title": "fused sigma (mm; 1 and above: yellow)", "color": "black"})
centre = np.median(full.points(), axis=0)
plotter.camera_position = [tuple(centre + [-1400.0, -1100.0, -900.0]), tuple(centre), (0.0, -1.0, 0.0)]
plotter.show_axes()
shot = plotter.screenshot(return_img=True)
plotter.close()
save_image(shot, NOTEBOOK, "fused_model", "The fused model (estimated poses) from a new viewpoint, coloured by each "
           "vertex's fused standard deviation (mm)")
plt.figure(figsize=(9, 6.5))
plt.imshow(shot)
plt.axis("off");

# %% [markdown]
# ## Surfaces of one frame: segmentation and thin-plate interpolation (Koch §3, fig. 3)
#
# Before a depth map becomes a wire-frame, Koch splits it into smooth surfaces and
# interpolates each one. **Segmentation:** every pixel gets a surface normal from a plane
# fitted to its neighbourhood; the 2-D histogram of the normals (a Lambert equal-area map of
# directions) has one peak per surface orientation, its valleys are the boundaries; each
# pixel joins its nearest peak, and each orientation class is cut into connected pieces at
# depth jumps (`retinalib.dense.sequence.surfaces.segment_by_normals`). **Thin plate:** within each
# segment the depth $z$ minimises
#
# $$ E(z) = \sum_{\text{measured}} \frac{(z - d)^2}{\sigma^2} + \lambda \sum \left(z_{xx}^2 + 2 z_{xy}^2 + z_{yy}^2\right), $$
#
# which fills holes and smooths noise but never smooths across a segment boundary; it is
# solved by multigrid (Terzopoulos) and checked against a direct sparse solve in the tests.
# Here it is applied to $1/Z$, in which a plane seen in perspective is exactly affine.

# %%
from retinalib.dense.sequence.surfaces import segment_by_normals, thin_plate_fill

z0, s0 = depths[0]
measured = np.where(np.isfinite(z0) & np.isfinite(s0) & (s0 > 0), z0, np.nan)
labels = segment_by_normals(measured, config.focal_px, config.principal_px)
filled = thin_plate_fill(measured, s0, labels, SMOOTHNESS, inverse_depth=True)
truth0, faces0 = seq.depth_mm[0], seq.face_index[0]
surface_rows = [{"face": seq.faces[f].name, "pixels": int(np.sum(faces0 == f)),
                 "share_in_one_segment": float(np.bincount(labels[(faces0 == f) & (labels >= 0)]).max()
                                               / np.sum(faces0 == f)),
                 "measured_share": float(np.mean(np.isfinite(measured[faces0 == f]))),
                 "filled_share": float(np.mean(np.isfinite(filled[faces0 == f]))),
                 "mean_error_measured_mm": float(np.nanmean(np.abs(measured - truth0)[faces0 == f])),
                 "mean_error_filled_mm": float(np.nanmean(np.abs(filled - truth0)[faces0 == f]))}
                for f in np.unique(faces0[faces0 >= 0]) if np.sum((faces0 == f) & (labels >= 0)) > 0]
save_table(surface_rows, NOTEBOOK, "surfaces", "Frame 0: each true face's share in its dominant segment, the share of "
           "its pixels with a depth before and after the thin-plate fill, and the mean |depth error| (mm)")
fig, axes = plt.subplots(1, 4, figsize=(20, 4.2))
valid = truth0[np.isfinite(truth0)]
n_segments = int(labels.max()) + 1 if (labels >= 0).any() else 1
segment_colours = plt.get_cmap("tab10" if n_segments <= 10 else "tab20", n_segments)  # one colour per segment
segment_range = (-0.5, n_segments - 0.5)
for ax, (title, img, cmap, lim, unit) in zip(axes, (
        ("measured depth", measured, "magma", (valid.min(), valid.max()), "mm"),
        ("segments (normal histogram)", np.where(labels >= 0, labels, np.nan), segment_colours, segment_range,
         "segment"),
        (f"thin-plate fill (lambda = {SMOOTHNESS:g})", filled, "magma", (valid.min(), valid.max()), "mm"),
        ("|error| after the fill", np.abs(filled - truth0), "viridis", (0.0, 1.0), "mm")), strict=True):
    shown = ax.imshow(img, cmap=cmap, vmin=None if lim is None else lim[0], vmax=None if lim is None else lim[1])
    bar = fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.02, label=unit)
    if unit == "segment":
        bar.set_ticks(range(n_segments))
    ax.set_title(title)
    ax.axis("off")
save_figure(fig, NOTEBOOK, "surfaces", "Frame 0 (Koch fig. 3): measured depth, segmentation by the histogram of surface "
            "normals, thin-plate fill per segment, and its error against the exact depth (white: none)")
for r in surface_rows:
    print(f"{r['face']:11s} in one segment {r['share_in_one_segment']:.1%}, depth {r['measured_share']:.0%} -> "
          f"{r['filled_share']:.0%} of its pixels, mean |error| {r['mean_error_measured_mm']:.2f} -> "
          f"{r['mean_error_filled_mm']:.2f} mm")

# %% [markdown]
# ## The textured wire-frame, seen from where no model was built
#
# The fused vertices that frame 0 created keep their neighbours on frame 0's pixel grid; the
# grid is segmented by its normals and triangulated per segment, with few triangles where a
# segment is planar, and textured with frame 0's left image
# (`retinalib.dense.sequence.pipeline.reference_mesh`). Rendered from the pose of the last frame, it
# should look like the last frame's own image, which it never saw: the normalised
# cross-correlation of the two over the pixels both show measures it.

# %%
from retinalib.dense.sequence.pipeline import reference_mesh
from retinalib.viz.meshes import render_mesh

mesh = reference_mesh(full, lefts[0].shape)
novel = render_mesh(mesh, lefts[0], *true_poses[-1], config.focal_px, config.image_size_px).mean(axis=2)
both = (novel > 0) & (seq.left[-1] > 0)
a, b = novel[both] - novel[both].mean(), lefts[-1][both] - lefts[-1][both].mean()
novel_ncc = float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))
fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
for ax, (title, img) in zip(axes, ((f"frame 0's textured model, from frame {n_frames - 1}'s pose", novel),
                                   (f"frame {n_frames - 1}'s own left image", lefts[-1])), strict=True):
    ax.imshow(img, cmap="gray", vmin=0, vmax=255)
    ax.set_title(title)
    ax.axis("off")
save_figure(fig, NOTEBOOK, "novel_view", f"The textured wire-frame of frame 0 ({mesh.n_cells} triangles) rendered "
            f"from the last frame's pose beside that frame's image (normalised cross-correlation {novel_ncc:.2f})")
print(f"wire-frame: {mesh.n_points} vertices, {mesh.n_cells} triangles; novel view against the real frame: "
      f"NCC {novel_ncc:.3f} over {both.mean():.0%} of the image")

# %% [markdown]
# ## Koch §4.3: growing the model at its open boundaries, all round the object
#
# So far new surface only added loose vertices. Koch grows the *wire-frame*: the model's open
# boundaries (edges of one triangle only) are projected into the new view, the surface that
# view sees beyond them is triangulated into new patches, and the patches are zipped to the
# boundary, so that after views all round the object the model closes. Here the house turns
# through a full circle (`ROUND_FRAMES` views, `ROUND_STEP_DEG`° apart) with the true poses, and
# `fuse_sequence(..., boundary_fusion=True)` fuses each frame's depth into the vertices the mesh
# says it sees and grows the mesh (`retinalib.dense.sequence.boundary`). Each frame's depth is the
# exact depth plus eq. 6's error for 0.1 px of disparity, the turntable left out by the renderer's
# face ids: this section tests the growing, not the matching. The house's bottom stands on the
# turntable and is never seen, so its rim is the one boundary a perfect result keeps.
#
# The checks (`retinalib.dense.sequence.mesh_checks`): how much of the true walls and roofs lies
# within a tolerance of the mesh (and of the mesh within it of them), whether every edge has at
# most two triangles (manifold), whether any two triangles cross or lie over each other, and the
# open edges and loops left.

# %%
from retinalib.dense.options import StereoOptions
from retinalib.dense.sequence import mesh_checks
from retinalib.dense.sequence.pipeline import model_mesh

round_config = HouseConfig(image_size_px=(320, 240), focal_px=400.0, n_frames=7 if QUICK else ROUND_FRAMES,
                           step_deg=60.0 if QUICK else ROUND_STEP_DEG, supersample=1, seed=SEED)
round_seq = make_house_sequence(round_config, right=False)
ground_id = next(i for i, face in enumerate(round_seq.faces) if face.name == "ground")
depth_rng = np.random.default_rng(SEED)
ROUND_DISPARITY_SIGMA_PX = 0.1


def object_depth(k):
    """Frame k's exact depth without the turntable, with eq. 6's error for ROUND_DISPARITY_SIGMA_PX (mm)."""
    z = np.where(round_seq.face_index[k] == ground_id, np.inf, round_seq.depth_mm[k])
    sigma = np.where(np.isfinite(z), z**2 * ROUND_DISPARITY_SIGMA_PX / (round_config.focal_px * round_config.baseline_mm),
                     np.nan)
    return np.where(np.isfinite(z), z + depth_rng.normal(size=z.shape) * np.nan_to_num(sigma), np.inf), sigma


round_depths = [object_depth(k) for k in range(round_config.n_frames)]
round_rig = RectifiedRig(round_config.focal_px, round_config.principal_px, round_config.baseline_mm)
round_images = [np.round(255 * im).astype(np.uint8) for im in round_seq.left]
round_poses = [round_seq.relative_motion(0, k) for k in range(round_config.n_frames)]
bottom_y_mm = round_config.house_size_mm[1] / 2
growth = []


def record_growth(k, result):
    y = ((result.mesh.points - round_seq.translations_mm[0]) @ round_seq.rotations[0])[:, 1]
    edges = mesh_checks.boundary_edges(result.mesh.faces)
    summary = mesh_checks.boundary_summary(result.mesh.faces)
    growth.append({"frame": k, "step": "grown", "turn_deg": k * round_config.step_deg,
                   "triangles": len(result.mesh.faces), "bridged": 0, "boundary_edges": summary.boundary_edges,
                   "boundary_loops": summary.boundary_loops,
                   "open_above_rim": int(np.sum(np.any(y[edges] <= bottom_y_mm - 15.0, axis=1))),
                   "loops_off_rim": sum(bool(np.all(y[loop] <= bottom_y_mm - 15.0))
                                        for loop in mesh_checks.boundary_cycles(result.mesh.faces))})


round_result = fuse_sequence(round_images, round_images, round_rig, StereoOptions.improved(), poses=round_poses,
                             depths=round_depths, check_pairs=False, boundary_fusion=True, progress=record_growth)
round_mesh = model_mesh(round_result)
gaps = round_result.gap_closing
record_growth(round_config.n_frames - 1, round_result)  # the mesh after the gap closing
growth[-1].update(step="gaps closed", bridged=gaps.bridged_triangles)
house_triangles = np.array([[f.vertices[0], f.vertices[i], f.vertices[i + 1]] for f in round_seq.faces
                            if f.name != "ground" for i in range(1, len(f.vertices) - 1)])
house_triangles = house_triangles @ round_seq.rotations[0].T + round_seq.translations_mm[0]
COVERAGE_TOLERANCE_MM = 5.2
cover = mesh_checks.surface_coverage(round_mesh.points, round_mesh.faces, house_triangles, COVERAGE_TOLERANCE_MM,
                                     np.random.default_rng(SEED))
final = mesh_checks.boundary_summary(round_mesh.faces)
n_overlapping = len(mesh_checks.overlapping_triangles(round_mesh.points, round_mesh.faces))
closing = [{**row, "reference_covered": cover.reference_covered if row is growth[-1] else None,
            "mesh_on_reference": cover.mesh_on_reference if row is growth[-1] else None,
            "manifold": final.manifold if row is growth[-1] else None,
            "overlapping_pairs": n_overlapping if row is growth[-1] else None} for row in growth]
save_table(closing, NOTEBOOK, "closing_the_model", f"Koch §4.3 on the house turning {round_config.n_frames - 1} x "
           f"{round_config.step_deg:g}° (known poses, exact depth with eq. 6's error for {ROUND_DISPARITY_SIGMA_PX} px): "
           "per frame the triangles, open boundary edges and loops, and the open edges more than 15 mm above the bottom "
           "rim, and the loops that nowhere come within 15 mm of it; the last row after the narrow gaps are closed (bridged triangles), with the share of the true walls and "
           f"roofs within {COVERAGE_TOLERANCE_MM} mm of the mesh and of the mesh within it of them, whether the mesh "
           "is manifold and its overlapping triangle pairs")
fig, ax = plt.subplots(figsize=(7, 3.5))
grown_rows = growth[:-1]
turn = [r["turn_deg"] for r in grown_rows]
for key, marker, label in (("boundary_edges", "o", "open boundary edges"),
                           ("open_above_rim", "s", "... of them above the bottom rim"),
                           ("boundary_loops", "^", "open boundary loops")):
    line, = ax.plot(turn, [r[key] for r in grown_rows], marker + "-", label=label)
    ax.plot([turn[-1] + 12], [growth[-1][key]], marker, color=line.get_color(), markersize=9,
            markerfacecolor="none")
ax.annotate("gaps closed", (turn[-1] + 12, growth[-1]["boundary_edges"]), textcoords="offset points",
            xytext=(-30, 10), fontsize=8)
ax.set(xlabel="turn of the house (degrees)", ylabel="count", xticks=range(0, 361, 90),
       title="Koch §4.3: the open boundary as the views go round")
ax.legend()
save_figure(fig, NOTEBOOK, "closing_the_model", "The model's open boundary (edges, loops, and edges above the never "
            "seen bottom rim) as the house turns through a full circle (Koch §4.3, known poses); the open markers "
            "after the last view: once the narrow gaps are closed", data=closing)
print(f"{round_config.n_frames} views: {growth[-2]['boundary_edges']} open edges in {growth[-2]['boundary_loops']} loops "
      f"({growth[-2]['open_above_rim']} above the bottom rim) before the gap closing; it bridged "
      f"{len(gaps.closed_loops)} loops with {gaps.bridged_triangles} triangles (edges up to {gaps.widest_bridge:.0f} mm, "
      f"{gaps.max_bridge:.0f} mm allowed), trimmed {gaps.trimmed_triangles} triangles off their ragged borders and "
      f"{gaps.island_triangles} of flaps.")
print(f"After it: {round_mesh.n_cells} triangles; {cover.reference_covered:.2%} of the walls and roofs within "
      f"{COVERAGE_TOLERANCE_MM} mm of the mesh, {cover.mesh_on_reference:.2%} of the mesh within it of them; manifold "
      f"{final.manifold}, {n_overlapping} overlapping pairs, {final.boundary_edges} open edges in {final.boundary_loops} "
      f"loops ({growth[-1]['open_above_rim']} more than 15 mm above the bottom rim)")

# %% [markdown]
# **What this shows.** The grown model covers the walls and roofs and never lays one triangle
# over another, and its open boundary shrinks as the house turns; but growing alone does not
# close it. What is left are thin slits along the roof ridge and near two vertical corners (the
# rig looks down by 12°, so no view sees both sides of the ridge at once), tongues of triangles
# folded over them, and a few flaps hanging on a single vertex. No further view can fill them:
# each adds triangles only where it measures the surface between their corners.
#
# The last step (`retinalib.dense.sequence.closing.close_gaps`) closes them the way a surgeon
# closes a wound, from its edges: each open loop is triangulated between its own measured vertices
# (no vertex is invented), choosing the triangulation that turns least against its neighbours,
# and only when every new edge is short (six median edges here) and no new triangle crosses,
# lies over or folds onto the mesh. A loop that fails has its ragged border trimmed by a ring of
# triangles and is tried again; a loop too wide to bridge is an *opening*, surface no view saw,
# and stays open: here the bottom rim. The bridged triangles are marked (`face_frame` -1): they
# are the model's one surface that no view measured, and a user who wants none of it passes
# `--keep-gaps` to `fuse`.
#
# With the matcher's depth instead of the exact one (measured once while building the growing,
# before the gap closing existed, not rerun here) the truth stayed covered, but only about 94 % of
# the mesh lay within the tolerance of it and the open boundary grew over the turn; and tracking
# the motion at 15° per frame fails after two frames (those frames are flagged and left out).
# Koch's closed all-round model is therefore reached here with known poses and near-exact depth,
# not yet from the images alone.

# %% [markdown]
# ## Summary

# %%
last_k, last_t = known_rows[-1], tracked_rows[-1]
print(f"- One view: mean depth error {known_rows[0]['mean_error_mm']:.2f} mm (median "
      f"{known_rows[0]['median_error_mm']:.2f} mm); Koch {PAPER['one_view_mm']} mm with his camera.")
print(f"- After {n_frames} views with known poses: {last_k['mean_error_mm']:.2f} mm (median "
      f"{last_k['median_error_mm']:.2f} mm), a factor {known_rows[0]['mean_error_mm'] / last_k['mean_error_mm']:.1f}; "
      f"Koch: {PAPER['known_poses_mm']} mm, a factor {PAPER['one_view_mm'] / PAPER['known_poses_mm']:.1f}.")
print(f"- With estimated poses: {last_t['mean_error_mm']:.2f} mm (median {last_t['median_error_mm']:.2f} mm); "
      f"Koch about {PAPER['estimated_poses_mm']} mm. The chained pose of the last frame is off by "
      f"{track_rows[-1]['rotation_error_deg']:.3f}° and {track_rows[-1]['translation_error_mm']:.2f} mm.")
print(f"- The error falls more slowly than sigma / sqrt(n) because a surface point's matching error repeats from frame "
      f"to frame (correlation {correlation_rows[0]['correlation']:.2f} between adjacent frames, "
      f"{correlation_rows[-1]['correlation']:.2f} {correlation_rows[-1]['frames_apart']} frames apart): the matcher's "
      f"bias, which no number of views averages out. The stated sigma keeps it: after {n_frames} views "
      f"{last_k['within_2_sigma']:.0%} of the vertices (known poses) and {last_t['within_2_sigma']:.0%} (estimated) "
      f"lie within 2 stated sigma of the truth.")
print(f"- Tracking took {np.mean([r['tracking_time_s'] for r in time_rows]):.2f} s per frame here (tracking and fusion "
      "only; the stereo step is timed in notebook 05).")

# %% [markdown]
# ## Try it yourself
#
# 1. Set `IMAGE_NOISE_GREY = 4.0`. The stereo matching and the tracking both see more noise.
#    How much does the one-view error (the first row of `fig5_depth_error`) grow? Does the
#    tracking error (`tracking`, `tracking_error.png`) grow faster or slower than the depth
#    error, and does the gap between the known-pose and estimated-pose curves of fig. 5 widen?
#    Think about what each uses: the matcher averages over a window, the direct tracking over
#    every textured pixel of the frame, and a pose error moves every vertex fused after it.
# 2. Set `STEP_DEG = 8.0`. Larger steps leave less overlap between frames and move the image
#    by tens of pixels, beyond what the coarse-to-fine direct method reaches on its own; the
#    sparse features (PnP against the previous frame's depth) give it its start. Does the
#    tracking still converge (`tracking`)? How many of frame 0's vertices are now seen by
#    every frame (the count in the `error_correlation` caption), and does the fused error
#    fall less per view? Why would fewer views of the same vertex change the fall?
# 3. Set `IMAGE_WIDTH_PX = 320` (faster). At half the focal length eq. 6 alone predicts twice
#    the one-view depth error. Is the measured one-view error twice as large, or more? The
#    matching also works on coarser texture: what does that do to the disparity's own
#    precision in px? Does the fused error still reach Koch's 0.6 mm?
