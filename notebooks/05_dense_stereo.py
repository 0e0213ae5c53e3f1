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
# # 05 · Dense stereo, stage by stage (Koch 1995, fig. 3)
#
# **Question.** How far do the paper's correspondence steps go on real pairs: normalised
# cross-correlation along the scan line, dynamic programming with ordering, uniqueness and
# an occlusion cost, then robust least-squares affine patch matching for sub-pixel
# disparity? We measure each step on the Middlebury Motorcycle pair (with ground truth),
# side by side with OpenCV's block matcher and semi-global matcher, check the sub-pixel
# claim (0.05–0.1 px) on synthetic slanted planes with exact disparity, and run the whole
# chain (calibration, rectification, disparity, depth with its uncertainty) on a rendered
# chessboard rig whose every calibration parameter is known (or on your own chessboard pairs).
#
# **Figures:** `motorcycle_stages.png`, `subpixel_accuracy.png`, `rig_fig3.png`, `fundus_stereo.png`.
# **Tables:** `motorcycle_metrics.csv`, `motorcycle_vs_sgbm.csv`, `improved_choices.csv`, `subpixel_accuracy.csv`,
# `rig_calibration.csv`, `rig_calibration_error.csv`, `fundus_stereo.csv`.

# %% [markdown]
# ## The equations
#
# The images are **rectified** first: both are resampled onto two virtual cameras with the
# same focal length $f$ and parallel axes, so every epipolar line is an image row and a left
# pixel $(x, y)$ matches the right pixel $(x - d, y)$; $d$ is its **disparity**.
#
# **Matching cost** (normalised cross-correlation over a square window $W$; the paper uses 5×5 to 7×7):
#
# $$\mathrm{NCC}(x, y, d) = \frac{\sum_{(u,v) \in W} \big(L(x{+}u, y{+}v) - \bar L\big)
#   \big(R(x{+}u{-}d, y{+}v) - \bar R\big)}{\sqrt{\sum_{W} \big(L - \bar L\big)^2 \; \sum_{W} \big(R - \bar R\big)^2}},
#   \qquad C(x, y, d) = 1 - \mathrm{NCC}(x, y, d)$$
#
# $L$, $R$ are the left and right grey images, $\bar L$, $\bar R$ their means over the window.
# $C$ lies in $[0, 2]$; a window whose grey-level standard deviation is below 2 carries no
# match (cost 2).
#
# **Dynamic programming along a scan line** (the paper's faithful mode, after Cox et al.). With
# $a$ left and $b = a - k$ right pixels of the row consumed and current disparity $k$:
#
# $$A(a, k) = \min\Big\{\, A(a{-}1, k) + C(a{-}1, k),\;\; A(a{-}1, k{-}1) + \lambda_{\mathrm{occ}},\;\;
#   A(a, k{+}1) + \lambda_{\mathrm{occ}} \Big\}, \qquad A(0, 0) = 0$$
#
# The three moves are: match left pixel $a{-}1$ at disparity $k$; leave it occluded (seen by
# the left camera only); leave a right pixel occluded. $\lambda_{\mathrm{occ}} = 0.4$ is the
# occlusion cost. Because $a$ and $b$ only grow, the matches keep their left-to-right order
# (ordering constraint) and no pixel is matched twice (uniqueness); backtracking from
# $A(W_{\mathrm{img}}, 0)$ gives each row's integer disparities, occluded left pixels none.
#
# **Semi-global aggregation** (our improved mode, beyond the paper; Hirschmüller 2008). Along
# each of 8 directions $\mathbf r$:
#
# $$L_{\mathbf r}(\mathbf p, d) = C(\mathbf p, d) + \min\Big\{ L_{\mathbf r}(\mathbf p{-}\mathbf r, d),\;
#   L_{\mathbf r}(\mathbf p{-}\mathbf r, d{\pm}1) + P_1,\;
#   \min_k L_{\mathbf r}(\mathbf p{-}\mathbf r, k) + P_2(\mathbf p) \Big\}
#   - \min_k L_{\mathbf r}(\mathbf p{-}\mathbf r, k),
#   \qquad S(\mathbf p, d) = \sum_{\mathbf r} L_{\mathbf r}(\mathbf p, d)$$
#
# $$P_2(\mathbf p) = \max\!\Big(P_1,\; \frac{P_2}{1 + |I(\mathbf p) - I(\mathbf p{-}\mathbf r)| / \tau}\Big),
#   \qquad P_1 = 0.1,\; P_2 = 0.4,\; \tau = 8 \text{ grey levels}$$
#
# $P_1$ penalises a 1 px step of the disparity, $P_2$ a larger jump, lowered where the path
# crosses an intensity edge of the left image $I$. The disparity is $\arg\min_d S$; the
# **left-right check** keeps it only if the right image's own winner at $x - d$ agrees within
# $t$ px ($t = 1$; "strict": $t = 0$).
#
# **Sub-pixel disparity.** First a parabola through the cost at $d-1, d, d+1$:
# $\hat d = d + \tfrac{C(d-1) - C(d+1)}{2\,(C(d-1) - 2C(d) + C(d+1))}$ (clipped to ±½). Then
# the paper's **least-squares affine patch matching** (after Gruen): around each pixel the
# window is matched under
#
# $$L(x{+}u, y{+}v) = a\, R\big(x + u - (d + s_x u + s_y v),\; y + v\big) + b$$
#
# with five unknowns per pixel: the disparity $d$, its slopes $s_x$, $s_y$ (a slanted surface
# shears the window) and a photometric gain $a$ and offset $b$. We minimise
# $\sum_{u,v} w_{uv}\, \rho\big(e_{uv}\big)$ of the residuals $e_{uv}$ by two Gauss-Newton steps
# from $\hat d$, the second with Huber weights $\rho$ (threshold 1.5 times the RMS residual);
# $w_{uv} = 1$ (the paper; faithful mode) or a Gaussian of standard deviation window / 4
# (improved mode). $R$ is sampled by cubic convolution. The paper uses 9×9 to 19×19 windows
# and claims **0.05–0.1 px**. The fit's own uncertainty is
# $\sigma_d^2 = \hat\sigma_e^2 \,[(J^\top W J)^{-1}]_{dd}$ ($\hat\sigma_e^2$: residual variance,
# $J$: the Jacobian of the model, $W$: the weights).
#
# **Depth by space intersection** (eq. 4–5, rectified cameras with baseline $B$ and principal
# point $(c_x, c_y)$):
#
# $$Z = \frac{f\,B}{d}, \qquad X = \frac{(x - c_x)\, Z}{f}, \qquad Y = \frac{(y - c_y)\, Z}{f}$$
#
# **Its covariance, to first order** (eq. 6–7). It has two parts. The matching error of each
# pixel's disparity ($\sigma_d$, from the affine matching) is independent from pixel to pixel;
# the calibration error is *one* error of the rig, shared by every pixel of every map: the
# relative rotation and translation and both cameras' focal lengths, principal points and
# distortion, $\boldsymbol\theta$ (18 numbers), with the covariance $\Sigma_\theta$ of the
# joint chessboard solution:
#
# $$\Sigma_{\mathbf X} = \underbrace{\sigma_d^2\, \frac{\mathbf X}{d} \frac{\mathbf X^\top}{d}}_{\text{matching, per pixel}}
#   + \underbrace{J_\theta\, \Sigma_\theta\, J_\theta^\top}_{\text{rig, shared}}, \qquad
#   J_\theta = \frac{\partial \mathbf X}{\partial \boldsymbol\theta}$$
#
# $$\text{matching term alone:}\qquad \sigma_Z = \frac{Z^2}{f B}\, \sigma_d$$
#
# $\mathbf X = (X, Y, Z)$ is in the baseline's unit (mm for the rendered rig). $J_\theta$ holds the
# rectification fixed at the estimated rig (the matcher measured the right column $x - d$
# through it) and moves the true rig: the point is where the left pixel's ray meets the plane
# the right column back-projects to (`retinalib.dense.depth.rig_depth_covariance`). For two
# pixels $a, b$ the rig term gives a covariance $J_a \Sigma_\theta J_b^\top$ too, so it does not
# average out when a surface is fitted to many points.
#
# **Middlebury metrics** (the benchmark's, not the paper's): over the $N$ pixels with ground
# truth $d^*$,
#
# $$\text{bad-}t = \frac{100\,\%}{N}\, \#\big\{\mathbf p : |\hat d(\mathbf p) - d^*(\mathbf p)| > t\big\}, \qquad
#   \text{avgerr} = \frac{1}{N'} \sum_{\mathbf p} |\hat d(\mathbf p) - d^*(\mathbf p)|$$
#
# $t$ in px (0.5, 1, 2, 4); $N'$ counts the pixels with an estimate. A pixel without an
# estimate counts as bad ("as bad"), or is first filled from its smaller (background) row
# neighbour ("filled", the benchmark's convention for sparse maps).

# %% tags=["parameters"]
SEED = 0
MAX_DISPARITY = 64
WINDOW = 7  # correlation window of the faithful mode (the paper: 5-7)
IMPROVED_WINDOW = 5  # the improved mode's: its paths supply the support
REFINE_WINDOW = 9
N_PLANES = 8
CALIBRATION_DIR = ""  # optional: a folder of leftNN / rightNN (.jpg, .png) chessboard pairs; empty: rendered set
RIG_MAX_DISPARITY = 96
FUNDUS_SIZE_PX = 600
QUICK = False

# %%
import tempfile

import cv2
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display
from skimage.data import stereo_motorcycle

from retinalib.dense.correlation import to_grey
from retinalib.dense.matching import compute_disparity, integer_disparity
from retinalib.dense.options import StereoOptions
from retinalib.dense.refine import parabola_subpixel, refine_affine
from retinalib.evaluation import stereo as ev
from retinalib.viz.plotting import save_figure, save_table, show_map

NOTEBOOK = "05_dense_stereo"
n_planes = 2 if QUICK else N_PLANES
left, right, gt = stereo_motorcycle()
gt_known = gt[np.isfinite(gt)]
print(f"Motorcycle {left.shape[1]} x {left.shape[0]}, ground truth {np.isfinite(gt).mean():.0%} defined, largest true "
      f"disparity {gt_known.max():.1f} px; {np.mean(gt_known >= MAX_DISPARITY):.0%} of the known pixels lie at or "
      f"beyond the search range of {MAX_DISPARITY} px")
with_bad = lambda cmap: plt.get_cmap(cmap).with_extremes(bad="0.8")  # noqa: E731  grey: no disparity

# %% [markdown]
# ## Motorcycle: the steps and OpenCV, side by side
#
# OpenCV settings: StereoBM block 15; StereoSGBM 3-way, block 5, P1 = 8·25, P2 = 32·25,
# uniqueness 10, speckle filter 100 px / 2 px. Our two modes share the cost $1 - \mathrm{NCC}$
# and the sub-pixel step:
#
# * **faithful** (the paper): 7 px NCC, one dynamic programme per scan line, a parabola, then
#   the affine patch matching with a uniform 9 px window;
# * **improved** (beyond the paper): 5 px NCC summed along 8 semi-global paths with the
#   edge-lowered P2, winner-take-all, the left-right check (1 px, or 0 px in the "strict"
#   row), the affine matching with a Gaussian-weighted window, SGBM's speckle filter.
#
# **Intuition (faithful: NCC + dynamic programming).** NCC compares the *shape* of the grey
# levels in two windows, not their brightness, so a camera with a different gain or offset
# still matches. One window alone is ambiguous where the texture repeats or is faint; the
# dynamic programme therefore solves a whole row at once: it prefers a left-to-right order of
# matches (true for most surfaces) and pays a fixed price for declaring a pixel occluded
# rather than forcing a bad match. It fails where the row alone says nothing: across weak
# texture (no window matches well, pixels stay empty), and each row is solved independently
# of its neighbours, which shows as horizontal streaks.
#
# **Intuition (improved: semi-global paths + left-right check).** Instead of one row, the
# cost is smoothed along eight straight paths through each pixel: a disparity that is cheap
# for the neighbours along many directions wins, even where the pixel's own window is flat,
# so weakly textured areas fill in. Small steps are cheap ($P_1$), jumps expensive ($P_2$)
# except across intensity edges, where depth edges usually lie. The left-right check then
# matches in both directions and keeps a pixel only if both agree: occluded pixels and wrong
# matches rarely agree. It fails on large textureless areas (the paths carry a guess, not a
# measurement) and, like every window method, fattens foreground objects at depth edges.

# %%
maps = {name: ev.opencv_disparity(matcher, left, right) for name, matcher in ev.opencv_matchers(MAX_DISPARITY).items()}
# one options object per mode: the preset, with this notebook's parameters
faithful = StereoOptions.faithful(max_disparity=MAX_DISPARITY, window=WINDOW, refine_window=REFINE_WINDOW)
improved = StereoOptions.improved(max_disparity=MAX_DISPARITY, window=IMPROVED_WINDOW, refine_window=REFINE_WINDOW)
disp_int, cost, _ = integer_disparity(left, right, faithful)
maps["NCC + DP (integer)"] = np.where(disp_int >= 0, disp_int, np.inf).astype(np.float32)
maps["NCC + DP + parabola"] = np.where(disp_int >= 0, parabola_subpixel(cost, disp_int), np.inf).astype(np.float32)
maps["faithful (+ affine matching)"] = compute_disparity(left, right, faithful).disparity
maps["improved (8 paths + LR check)"] = compute_disparity(left, right, improved).disparity
maps["improved, strict LR check"] = compute_disparity(left, right, improved.replace(lr_tolerance=0)).disparity
metrics_rows = [ev.metrics_row(name, d, gt) for name, d in maps.items()]
save_table(metrics_rows, NOTEBOOK, "motorcycle_metrics", f"Middlebury metrics on Motorcycle ({left.shape[1]} x "
           f"{left.shape[0]}, {MAX_DISPARITY} disparities): our steps and modes beside OpenCV BM and SGBM; bad-t in "
           "percent, avgerr and rms in px, missing disparities counted as bad or filled from the background")
print(f"{'method':32s} density  bad-0.5  bad-1  bad-2  bad-4  avgerr (filled, px)")
for r in metrics_rows:
    print(f"{r['method']:32s} {r['density']:.3f}   {r['bad_0.5_filled']:6.2f} {r['bad_1_filled']:6.2f} "
          f"{r['bad_2_filled']:6.2f} {r['bad_4_filled']:6.2f}  {r['avgerr_filled']:.2f}")

# %%
fig, axes = plt.subplots(2, 3, figsize=(15, 7), layout="constrained")
panels = [("ground truth", gt)] + [(k, maps[k]) for k in ("NCC + DP (integer)", "faithful (+ affine matching)",
                                                          "improved (8 paths + LR check)", "OpenCV SGBM")]
axes[0, 0].imshow(left)
axes[0, 0].set_title("left image", fontsize=11)
for ax, (title, img) in zip(axes.ravel()[1:], panels, strict=True):
    im = ax.imshow(np.where(np.isfinite(img), img, np.nan), cmap=with_bad("viridis"), vmin=0, vmax=MAX_DISPARITY)
    ax.set_title(title, fontsize=11)
for ax in axes.ravel():
    ax.axis("off")
fig.colorbar(im, ax=axes, shrink=0.8, label="disparity (px), one scale for all five maps")
save_figure(fig, NOTEBOOK, "motorcycle_stages", "Motorcycle: left image, ground truth, our integer dynamic programme, "
            "the faithful and improved modes, and OpenCV SGBM, all on one disparity scale in px (grey: no disparity)")

# %% [markdown]
# ## Where bad-0.5 stands against SGBM
#
# The table above counts every pixel. To see *why* the improved mode and SGBM differ, we compare
# them on the pixels **both** match, split into three kinds of pixel: those within 3 px of a
# true disparity jump of more than 2 px (**depth edges**), and the interior ones whose 7 px
# window is **weakly** or **strongly textured** (grey-level standard deviation below or above
# 20). Then three questions the table cannot answer: does the affine matching help SGBM's own
# disparities; what does each of the improved mode's design choices buy; and how much of the
# filled bad-0.5 comes from pixels the matcher left empty (which the filling, not the matcher,
# decides)?

# %%
impr, sgbm = maps["improved (8 paths + LR check)"], maps["OpenCV SGBM"]
regions = ev.image_regions(left, gt)
paired = ev.paired_error_rows(impr, sgbm, gt, regions, names=("improved", "sgbm"))
save_table(paired, NOTEBOOK, "motorcycle_vs_sgbm", "Motorcycle, on the pixels both the improved mode and SGBM match: "
           "share of those pixels per region, median / 90th / 99th percentile of the absolute disparity error (px) "
           "and the percentage off by more than 0.5 and 2 px")
print(f"{'region':15s} share   median (px)     90th pct (px)    % > 0.5 px       % > 2 px     (improved | SGBM)")
for r in paired:
    print(f"{r['region']:15s} {r['share']:5.2f}   {r['improved_median_px']:.3f} | {r['sgbm_median_px']:.3f}   "
          f"{r['improved_p90_px']:6.3f} | {r['sgbm_p90_px']:6.3f}   {r['improved_bad_0.5']:5.1f} | "
          f"{r['sgbm_bad_0.5']:5.1f}    {r['improved_bad_2']:5.1f} | {r['sgbm_bad_2']:5.1f}")
sgbm_refined, _ = refine_affine(to_grey(left), to_grey(right), np.where(np.isfinite(sgbm), sgbm, np.nan),
                                REFINE_WINDOW, weight_sigma_px=improved.weight_sigma_px)
sgbm_refined = np.where(np.isfinite(sgbm), sgbm_refined, np.inf)
sgbm_plus = ev.metrics_row("OpenCV SGBM + our affine matching", sgbm_refined, gt)
by_name = {r["method"]: r for r in metrics_rows}
print(f"\nSGBM's filled bad-0.5 {by_name['OpenCV SGBM']['bad_0.5_filled']:.1f} %, after our affine matching "
      f"{sgbm_plus['bad_0.5_filled']:.1f} % (bad-2 {by_name['OpenCV SGBM']['bad_2_filled']:.1f} -> "
      f"{sgbm_plus['bad_2_filled']:.1f} %)")
choices = [ev.metrics_row("improved (all choices)", impr, gt, key="variant")]  # the map of the metrics table
choices += ev.improved_ablation_rows(left, right, gt, MAX_DISPARITY, IMPROVED_WINDOW, REFINE_WINDOW)
save_table(choices, NOTEBOOK, "improved_choices", "Motorcycle, the improved mode with each of its design choices "
           "undone in turn: Middlebury metrics (bad-t in percent, avgerr in px)")
print(f"\n{'improved mode variant':40s} bad-0.5  bad-2  avgerr (filled)")
for r in choices:
    print(f"{r['variant']:40s} {r['bad_0.5_filled']:6.2f} {r['bad_2_filled']:6.2f}  {r['avgerr_filled']:.3f}")
missing = {name: ev.missing_share_of_bad(maps[name], gt) for name in ("improved (8 paths + LR check)", "OpenCV SGBM")}
print("\nshare of the filled bad-0.5 pixels that had no disparity: "
      + ", ".join(f"{k} {v:.0%}" for k, v in missing.items()))

# %%
edge, weak = ({r["region"]: r for r in paired}[k] for k in ("depth edges", "weak texture"))
overall = paired[0]
vs = lambda a, b: "below" if a < b else "above"  # noqa: E731  the prose follows the numbers
display(Markdown(
    f"**Reading it.** Where both match, the improved mode's median error is {overall['improved_median_px']:.3f} px, "
    f"{vs(overall['improved_median_px'], overall['sgbm_median_px'])} SGBM's {overall['sgbm_median_px']:.3f} px "
    f"(where the affine matching converges it is precise), but its share off by more than 0.5 px is "
    f"{overall['improved_bad_0.5']:.1f} %, {vs(overall['improved_bad_0.5'], overall['sgbm_bad_0.5'])} SGBM's "
    f"{overall['sgbm_bad_0.5']:.1f} %: the tails decide bad-0.5, not the median. In weakly textured interiors "
    f"({weak['share']:.0%} of the common pixels) {weak['improved_bad_0.5']:.1f} % against {weak['sgbm_bad_0.5']:.1f} % "
    f"are off by more than 0.5 px; the refinement corrects only what lies within 1.5 px of its start. At depth edges "
    f"({edge['share']:.0%}) both fatten the foreground: {edge['improved_bad_2']:.1f} % against "
    f"{edge['sgbm_bad_2']:.1f} % off by more than 2 px. Our affine matching applied to SGBM's disparities takes its "
    f"filled bad-0.5 from {by_name['OpenCV SGBM']['bad_0.5_filled']:.1f} % to {sgbm_plus['bad_0.5_filled']:.1f} %. "
    f"Undoing one design choice of the improved mode at a time takes its filled bad-0.5 from "
    f"{choices[0]['bad_0.5_filled']:.1f} % to {min(r['bad_0.5_filled'] for r in choices[1:]):.1f}-"
    f"{max(r['bad_0.5_filled'] for r in choices[1:]):.1f} % (table `improved_choices`). And "
    f"{missing['improved (8 paths + LR check)']:.0%} of the improved mode's filled bad-0.5 pixels are ones it left "
    f"empty: how the gaps are filled matters as much as the matching. The strict left-right check (table above) "
    f"keeps fewer, surer matches: filled bad-0.5 {by_name['improved, strict LR check']['bad_0.5_filled']:.1f} % at "
    f"density {by_name['improved, strict LR check']['density']:.2f}, but fewer pixels carry a measurement (its "
    f"\"as bad\" columns)."))

# %% [markdown]
# ## Sub-pixel accuracy on exact slanted planes
#
# Textured planes with disparity $d_0 + s_x (x - c_x) + s_y (y - c_y)$ are rendered exactly
# (grey noise σ = 0, 1 or 2 grey levels in turn), matched by the faithful NCC + DP (integer),
# then refined by the parabola and by the affine matching with 9, 15 and 19 px windows.
#
# **Intuition (affine sub-pixel matching).** The integer search can only say "12 or 13 px";
# the parabola guesses between them from three cost values, and is biased towards whole
# pixels. The affine matching instead slides and shears the right window continuously until
# it best reproduces the left one, pixel by pixel of the window, so every pixel in it
# contributes to the estimate: a larger window averages more noise away. The shear ($s_x$,
# $s_y$) lets it follow a slanted surface, the gain and offset a brightness change. It fails
# where the window straddles two surfaces (one disparity cannot explain both), where the
# texture is too weak to pin the shift, and when the start is more than about a pixel off
# (Gauss-Newton only converges locally).

# %%
rng = np.random.default_rng(SEED)
acc_rows = ev.subpixel_plane_rows(rng, n_planes, WINDOW)
save_table(acc_rows, NOTEBOOK, "subpixel_accuracy", "RMS disparity error on exact slanted planes (px): integer DP, "
           "parabola, affine matching with 9/15/19 px windows, and the RMS of the matching's own predicted sigma")
keys = ["rms_integer_px", "rms_parabola_px", "rms_affine_9_px", "rms_affine_15_px", "rms_affine_19_px"]
floor_px = 3e-3
fig, ax = plt.subplots(figsize=(8, 4.5), layout="constrained")
ax.boxplot([np.maximum([r[k] for r in acc_rows], floor_px) for k in keys],
           tick_labels=["integer", "parabola", "affine 9 px", "affine 15 px", "affine 19 px"])
ax.axhspan(0.05, 0.1, color="orange", alpha=0.25, label="paper's claim 0.05-0.1 px")
ax.set_yscale("log")
ax.set_ylim(floor_px, 1.0)
ax.set_xlabel("disparity step (window of the affine matching)")
ax.set_ylabel("RMS disparity error (px)")
ax.set_title(f"Sub-pixel accuracy on {len(acc_rows)} exact slanted planes")
ax.legend(loc="upper right")
save_figure(fig, NOTEBOOK, "subpixel_accuracy", f"Sub-pixel accuracy on {len(acc_rows)} synthetic slanted planes "
            "(boxes: quartiles over the planes, whiskers: range; log scale, values below 0.003 px would be drawn at "
            "that floor), with the paper's claimed band", data=acc_rows)
noisy = [r for r in acc_rows if r["noise_grey"] > 0]
sigma_ratio = float(np.median([r["rms_affine_9_px"] / r["rms_predicted_sigma_9_px"] for r in noisy]))
clean = [r["rms_affine_9_px"] for r in acc_rows if r["noise_grey"] == 0]
print(f"noisy planes (1-2 grey levels), 9 px window: the RMS error is {sigma_ratio:.2f} times the RMS predicted sigma")
print(f"noise-free planes, 9 px window: RMS error {np.median(clean):.3f} px (interpolation alone: no noise to "
      "predict)")
loud = ev.subpixel_plane_rows(np.random.default_rng(SEED + 1), 1 if QUICK else 3, WINDOW, refine_windows=(9,),
                              noise_grey=(4.0,))
loud_ratio = float(np.median([r["rms_affine_9_px"] / r["rms_predicted_sigma_9_px"] for r in loud]))
print(f"planes with 4 grey levels of noise, 9 px window: the RMS error is {loud_ratio:.2f} times the RMS predicted "
      "sigma")

# %% [markdown]
# The matching also predicts its own uncertainty, each pixel's $\sigma_d$, which the depth
# covariance below uses. The textbook formula (the residual variance times the inverse normal
# matrix) is optimistic here, for two reasons, and `refine_affine` corrects both:
#
# 1. The right image is *interpolated*: the cubic averages its noise, so the residuals see
#    less of it than the disparity does. The noise variance is re-estimated with the
#    interpolation's own weights and both images' noise is propagated.
# 2. The noise also enters the Jacobian (the right image's gradient), an errors-in-variables
#    term that grows like the noise variance squared over the texture's gradient energy. Its
#    form is derived; its one coefficient was fitted on planes other than these and is tested
#    on others again (`tests/test_stereo_sigma.py`, band 0.8-1.25).
#
# The printed ratios (error over predicted sigma) should therefore lie near 1. Where they do
# not, at 1-2 grey levels, the interpolation error seen on the noise-free planes (the
# renderer's cubic is not ours) is as large as the noise's share, and no noise model predicts it.

# %% [markdown]
# ## A calibrated rig: calibration, rectification, disparity, depth and its uncertainty (fig. 3)
#
# By default the rig is a **rendered** binocular chessboard set: 12 pairs of 640 x 480 images
# of a 9 x 6 board (25 mm squares) in front of a textured wall, drawn by
# `retinalib.synthetic.chessboard` from the committed manifest
# `data_synthetic/chessboard_rig/manifest.json` into a temporary folder (the images are
# checked byte for byte against the manifest's sha256). Everything a calibration estimates is
# known there: each camera's focal lengths, principal point and radial distortion (k1, k2),
# the rotation of the right camera and the 60 mm baseline. The renderer undistorts every pixel
# with OpenCV's own lens model, so the model OpenCV calibrates is exactly the one that made
# the images; what remains is the corner finder's error on blurred, noisy images.
#
# Point `CALIBRATION_DIR` at a folder of your own `leftNN` / `rightNN` (.jpg or .png) pairs
# (9 x 6 inner corners) to run the same chain on a real rig; lengths are then in squares and
# there is no truth to compare with.
#
# The calibration refines both cameras and the relative pose together; its covariance comes
# from the Jacobian of that least-squares problem. The figure's pair is the first whose corner
# disparities fit the search range (near boards exceed it). The depth's uncertainty follows
# eq. 6–7 with each pixel's $\sigma_d$ from the affine matching and the rig's systematic term
# from the calibration's 18 x 18 covariance. Pixels the affine matching did not refine have no
# $\sigma_d$ and stay grey in the σZ panel.
#
# **Intuition (depth uncertainty grows with $Z^2$).** Depth comes from disparity, and disparity
# shrinks like $1/Z$: a board twice as far shifts half as much between the views. A fixed
# matching error of, say, 0.05 px is therefore a larger *fraction* of a small disparity, and
# $\sigma_Z = Z^2 \sigma_d / (f B)$: twice the distance, four times the depth error. A longer
# baseline $B$ or focal length $f$ buys it back. The calibration's terms differ: an error of
# $B$ or $f$ scales every depth (it grows like $Z$: a 0.1 % error of $B$ is a 0.1 % error of every
# depth); an error of the rotation or of a principal point acts like a constant disparity
# offset, which grows like $Z^2$ as the matching term does; an error of the distortion grows
# towards the image corners, where the boards gave little evidence. The last panel fits the
# power of $Z$ in $\sigma_Z / \sigma_d$ over the pixels: above 2 where the rig's term adds to
# the matching one.

# %%
from retinalib.dense.calibration import calibrate_rig, find_corners
from retinalib.dense.rectification import rectify
from retinalib.synthetic.chessboard_files import DEFAULT_MANIFEST, generate_from_manifest
from retinalib.evaluation.calibration import calibration_error_rows

rig_pattern, rig_truth, rig_tmp = (9, 6), None, None
if CALIBRATION_DIR:
    lefts, rights = ev.calibration_pairs(CALIBRATION_DIR)
    rig_square, rig_unit, rig_source = 1.0, "squares", CALIBRATION_DIR
else:
    rig_tmp = tempfile.TemporaryDirectory(prefix="retinalib_chessboard_rig_")
    lefts, rights, rig_truth = generate_from_manifest(DEFAULT_MANIFEST, rig_tmp.name)
    rig_square, rig_unit, rig_source = rig_truth.square_size_mm, "mm", "rendered (data_synthetic/chessboard_rig)"
rig = calibrate_rig(lefts, rights, rig_pattern, rig_square)
rect = rectify(rig)
rig_corners = [(find_corners(lp, rig_pattern), find_corners(rp, rig_pattern)) for lp, rp in zip(lefts, rights,
                                                                                              strict=True)]
rig_rows = [ev.rig_calibration_row(rig, rect, rig_corners, rig_source, rig_unit)]
save_table(rig_rows, NOTEBOOK, "rig_calibration", "Chessboard rig: reprojection RMS (px), baseline and its sigma (unit "
           "column), rotation sigma (mrad), vertical disparity of corners after rectification (px)")
rig_error_rows = calibration_error_rows(rig, rig_truth) if rig_truth is not None else []
if rig_error_rows:
    save_table(rig_error_rows, NOTEBOOK, "rig_calibration_error", "Rendered chessboard rig: each calibrated "
               "parameter against the known truth, with the calibration's own 1-sigma and the error in sigmas")
for r in rig_error_rows:
    print(f"{r['parameter']:28s} true {r['true']:10.4f}  estimate {r['estimate']:10.4f} {r['unit']:4s}  "
          f"sigma {r['sigma']:.2g}  error {r['error']:+.3g} ({r['error_over_sigma']:+.1f} sigma)")
largest = [ev.rectified_corner_disparity(rig, rect, cl, cr).max() for cl, cr in rig_corners]
fig_pair = ev.choose_figure_pair(largest, RIG_MAX_DISPARITY)
print(f"largest corner disparity per pair (px): {np.round(largest, 1).tolist()}; figure pair {fig_pair + 1}")
fig_images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in (lefts[fig_pair], rights[fig_pair])]
depth = ev.rig_depth(rig, rect, *fig_images, RIG_MAX_DISPARITY, WINDOW, REFINE_WINDOW)
z_exponent = ev.depth_sigma_exponent(depth.points[..., 2], depth.sigma_z, depth.sigma_disparity_px)

# %%
fig, axes = plt.subplots(2, 3, figsize=(16, 9), layout="constrained")
for ax, img, side in ((axes[0, 0], depth.left, "left"), (axes[0, 1], depth.right, "right")):
    ax.imshow(img, cmap="gray")
    for y in range(40, img.shape[0], 60):
        ax.axhline(y, color="yellow", lw=0.6)
    ax.set_title(f"rectified {side} view, pair {fig_pair + 1} (rows are epipolar lines)", fontsize=10)
z_mm = depth.points[..., 2]
for ax, img, title, cmap, label in ((axes[0, 2], depth.disparity, "disparity", "viridis", "disparity (px)"),
                                    (axes[1, 0], z_mm, "depth Z (eq. 4-5)", "magma", f"Z ({rig_unit})"),
                                    (axes[1, 1], depth.sigma_z, "its standard deviation (eq. 6-7)", "cividis",
                                     f"σZ ({rig_unit})")):
    show_map(ax, img, title, with_bad(cmap), robust_percent=5).colorbar.set_label(label)
for ax in axes.ravel()[:5]:
    ax.axis("off")
ok = np.isfinite(z_mm) & np.isfinite(depth.sigma_z)
z_range = np.percentile(z_mm[ok], [1, 99])
ok &= (z_mm >= z_range[0]) & (z_mm <= z_range[1])  # a few wild matches would stretch the axis
ax = axes[1, 2]
ax.loglog(z_mm[ok][::7], (depth.sigma_z / depth.sigma_disparity_px)[ok][::7], ".", ms=2, color="0.3", alpha=0.3)
z_line = np.geomspace(*z_range, 20)
ax.loglog(z_line, z_line ** 2 / (rect.focal_px * rect.baseline), color="C3", label="Z² / (f B): matching term only")
ax.set_xlabel(f"depth Z ({rig_unit})")
ax.set_ylabel(f"σZ / σd ({rig_unit} per px)")
ax.set_title(f"σZ / σd grows like $Z^{{{z_exponent:.2f}}}$ (power fitted over the pixels)", fontsize=10)
ax.legend(loc="upper left")
save_figure(fig, NOTEBOOK, "rig_fig3", "Fig. 3 panels for the chessboard rig: the rectified pair with epipolar rows, "
            f"disparity (px), depth Z and its standard deviation from eq. 6-7 ({rig_unit}; colour ranges: 5th-95th "
            "percentile; grey: no value), and the standard deviation of Z per px of matching sigma against depth, with "
            "the Z-squared law of the matching term (every 7th pixel between the 1st and 99th depth percentile)")
print(f"rig ({rig_source}): stereo RMS {rig.rms_stereo_px:.3f} px, baseline {rig.baseline:.3f} ± "
      f"{rig.sigma_baseline:.4f} {rig_unit}, vertical disparity after rectification "
      f"{rig_rows[0]['rectified_vertical_disparity_rms_px']:.3f} px RMS, median matching sigma "
      f"{np.nanmedian(depth.sigma_disparity_px):.3f} px; sigma_Z / sigma_d grows like Z^{z_exponent:.2f}")
h_img, w_img = depth.disparity.shape
for name, (yy, xx) in (("centre", (h_img // 2, w_img // 2)), ("corner", (20, 20))):
    terms = {t: depth.uncertainty.sigma_z(t)[yy, xx] for t in ("matching", "systematic", "total")}
    print(f"sigma_Z at the {name} (row {yy}, column {xx}), {rig_unit}: " + ", ".join(
        f"{t} {v:.3g}" for t, v in terms.items()))
if rig_tmp is not None:
    rig_tmp.cleanup()

# %% [markdown]
# **Reading the calibration-error table.** Each row is one number the calibration estimates,
# beside the value the images were rendered with. `sigma` is the calibration's *own* claim of
# its uncertainty (one standard deviation, from the residuals and the Jacobian), and
# `error_over_sigma` says how many of those sigmas the estimate actually lands from the truth.
# An honest sigma gives values mostly between -2 and 2 (about 95 % of them for a Gaussian);
# values of 5 or 10 would mean the calibration is overconfident, and every depth interval built
# on it too narrow. For the two angle rows (the rotation's error and the translation
# direction's, in mrad) the error is a length, never negative, and `sigma` is the RMS length the
# covariance expects. The rendered images differ from the model only by the corner finder's
# sub-pixel error; averaged over 12 views of 54 corners, it pins the rig down well (the next
# cell prints how well).

# %%
if rig_error_rows:
    err = {r["parameter"]: r for r in rig_error_rows}
    focal_rel = max(abs(err[f"{k}_{s}"]["error"]) / err[f"{k}_{s}"]["true"] for k in ("fx", "fy")
                    for s in ("left", "right"))
    inside = np.mean([abs(r["error_over_sigma"]) <= 2 for r in rig_error_rows])
    display(Markdown(f"The focal lengths land within {100 * focal_rel:.3f} % of the truth, the baseline "
                     f"{err['baseline']['error']:+.4f} mm from {err['baseline']['true']:.0f} mm; {inside:.0%} of the "
                     f"{len(rig_error_rows)} parameters lie within 2 of their own sigmas."))

# %% [markdown]
# ## The eye: a rendered fundus stereo pair (F1A, F1B)
#
# The two systems meet here: an ETDRS field is a stereo pair. The views of
# `retinalib.synthetic.fundus` are rectified with their exact geometry, matched with the same
# code, and compared with the renderer's exact disparity. The views converge, so the search
# starts at a minimum disparity from the nominal eye: $f B / Z$ with the retina at most
# $Z$ = 18 mm from the camera (12 mm globe radius, 5 mm nodal offset, 1 mm margin). On the
# nasal side of the left view (with the optic disc) the match $x - d$ falls left of the right
# image: no matcher can see it, and both modes leave it empty. The table gives that visible
# share beside each mode's density.

# %%
from retinalib.geometry.distortion import PAPER_DISTORTION_K
from retinalib.synthetic.fundus import EyeModel, make_fundus_eye

fundus = make_fundus_eye(EyeModel.sphere(12.0), PAPER_DISTORTION_K, image_size=(FUNDUS_SIZE_PX, FUNDUS_SIZE_PX))
fundus_eval = ev.fundus_pair_evaluation(fundus, SEED, MAX_DISPARITY, {"faithful": WINDOW, "improved": IMPROVED_WINDOW},
                                        REFINE_WINDOW)
fundus_rows = fundus_eval.rows
save_table(fundus_rows, NOTEBOOK, "fundus_stereo", "Rendered fundus stereo pair F1A/F1B: share of the aperture the "
           "right view sees, density and accuracy against the renderer's exact disparity (missing counted as bad; "
           "bad-t in percent, avgerr and rms in px)")
f_truth = fundus_eval.truth
lo, hi = np.min(f_truth[np.isfinite(f_truth)]), np.max(f_truth[np.isfinite(f_truth)])
fig, axes = plt.subplots(1, 4, figsize=(20, 4.8), layout="constrained")
axes[0].imshow(fundus_eval.left)
axes[0].contour(fundus_eval.visible, levels=[0.5], colors="white", linewidths=1.0)
axes[0].set_title("rectified F1A (white line: edge of what F1B sees)", fontsize=10)
for ax, (title, img) in zip(axes[1:], (("exact disparity", f_truth), ("faithful mode", fundus_eval.maps["faithful"]),
                                        ("improved mode", fundus_eval.maps["improved"])), strict=True):
    show_map(ax, img, title, with_bad("viridis"), vmin=lo, vmax=hi).colorbar.set_label("disparity (px)")
for ax in axes:
    ax.axis("off")
save_figure(fig, NOTEBOOK, "fundus_stereo", "Rendered fundus pair: rectified left view with the edge of the part the "
            "right view sees, the exact disparity, and our two modes (one colour scale in px; grey: no disparity, "
            "or outside the aperture)")
print(f"search from {fundus_eval.min_disparity_px} px (nominal eye) over {MAX_DISPARITY} px; true disparities "
      f"{lo:.1f}-{hi:.1f} px")
for r in fundus_rows:
    print(f"fundus {r['mode']:9s} density {r['density']:.2f} (right view sees {r['visible_in_right_view']:.2f}), "
          f"bad-1 {r['bad_1_as_bad']:.1f} %, avgerr {r['avgerr_as_bad']:.2f} px")

# %% [markdown]
# ## Summary

# %%
ours, sgbm_row = by_name["faithful (+ affine matching)"], by_name["OpenCV SGBM"]
integer = by_name["NCC + DP (integer)"]
print(f"- Motorcycle, filled bad-2: ours (faithful) {ours['bad_2_filled']:.1f} %, SGBM {sgbm_row['bad_2_filled']:.1f} "
      f"%; avgerr {ours['avgerr_filled']:.2f} vs {sgbm_row['avgerr_filled']:.2f} px; density {ours['density']:.2f} vs "
      f"{sgbm_row['density']:.2f}.")
impr_row = by_name["improved (8 paths + LR check)"]
print(f"- Improved mode, filled: bad-2 {impr_row['bad_2_filled']:.1f} %, avgerr {impr_row['avgerr_filled']:.2f} px, "
      f"bad-0.5 {impr_row['bad_0.5_filled']:.1f} %, density {impr_row['density']:.2f} (SGBM "
      f"{sgbm_row['bad_2_filled']:.1f} %, {sgbm_row['avgerr_filled']:.2f} px, {sgbm_row['bad_0.5_filled']:.1f} %, "
      f"{sgbm_row['density']:.2f}).")
strict = by_name["improved, strict LR check"]
print(f"- With the strict left-right check: bad-2 {strict['bad_2_filled']:.1f} %, avgerr {strict['avgerr_filled']:.2f} "
      f"px, bad-0.5 {strict['bad_0.5_filled']:.1f} %, at density {strict['density']:.2f}.")
print(f"- Where both match, median error: improved {overall['improved_median_px']:.3f} px, SGBM "
      f"{overall['sgbm_median_px']:.3f} px; off by more than 0.5 px: {overall['improved_bad_0.5']:.1f} % vs "
      f"{overall['sgbm_bad_0.5']:.1f} %.")
print(f"- The sub-pixel step lowers filled bad-0.5 from {integer['bad_0.5_filled']:.1f} % (integer) to "
      f"{ours['bad_0.5_filled']:.1f} % (SGBM: {sgbm_row['bad_0.5_filled']:.1f} %).")
med = {k: float(np.median([r[k] for r in acc_rows])) for k in keys}
print(f"- Slanted planes, median RMS: integer {med['rms_integer_px']:.3f}, parabola {med['rms_parabola_px']:.3f}, "
      f"affine 9/15/19: {med['rms_affine_9_px']:.3f}/{med['rms_affine_15_px']:.3f}/{med['rms_affine_19_px']:.3f} px "
      "(paper: 0.05-0.1 px).")
fund = {r["mode"]: r for r in fundus_rows}
print(f"- Rendered fundus pair: the right view sees {fund['faithful']['visible_in_right_view']:.0%} of the aperture. "
      f"The faithful matcher gives {fund['faithful']['density']:.0%} of the aperture a disparity (the smooth "
      f"background has little texture in a {WINDOW} px window); where it does, the mean error is "
      f"{fund['faithful']['avgerr_as_bad']:.2f} px.")
print(f"- The improved mode fills {fund['improved']['density']:.0%} of the aperture (its paths carry the vessels' "
      f"evidence into the background), with a mean error of {fund['improved']['avgerr_as_bad']:.2f} px.")
print(f"- Rig ({rig_source}): vertical disparity after rectification "
      f"{rig_rows[0]['rectified_vertical_disparity_rms_px']:.2f} px RMS; sigma_Z / sigma_d grows like "
      f"Z^{z_exponent:.2f} (eq. 6-7: 2 for the matching term, 1 for the calibration's).")
if rig_error_rows:
    worst = max(rig_error_rows, key=lambda r: abs(r["error_over_sigma"]))
    print(f"- Rendered rig against its truth: every parameter within {abs(worst['error_over_sigma']):.1f} of its own "
          f"sigma (largest: {worst['parameter']}); baseline {rig.baseline:.3f} ± {rig.sigma_baseline:.3f} mm for a "
          f"true {rig_truth.baseline_mm:.3f} mm.")

# %% [markdown]
# ## Try it yourself
#
# 1. Set `WINDOW = 11` (the faithful mode's correlation window; the paper uses 5-7) and compare
#    the faithful row of `motorcycle_metrics` with the default run. Does its density rise
#    (do more windows hold enough texture to match)? Its filled bad-0.5 and bad-2 can move in
#    opposite directions: which pixels would a larger window help, and which would it hurt?
#    Think of an 11 px window near a depth edge that holds both surfaces, the nearer one more
#    textured: which disparity wins, and what does that do to the foreground's outline
#    ("fattening")? On the fundus pair (`fundus_stereo`), does the faithful mode's density
#    change, and what does its smooth background need from a window?
# 2. Set `REFINE_WINDOW = 19` (the largest window of the paper's affine matching; the run
#    takes longer, as the matching's cost grows with the window's area). On the slanted
#    planes, which window is the most accurate (see `subpixel_accuracy`)? Then compare the
#    filled bad-0.5 of the faithful and the improved mode on Motorcycle: does the window that
#    wins on planes also win there? Real surfaces are neither planar nor unbroken over
#    19 x 19 px, and a window that straddles a depth edge cannot be explained by one affine
#    patch. On the smooth rendered fundus, does the mean error of both modes fall or rise,
#    and on the rig, the median matching sigma? Does the printed power of Z in the rig's
#    σZ / σd move towards the matching term's 2 or away from it, and the printed centre and
#    corner sigmas? (The rig's shared term does not shrink with the window.)
# 3. Set `MAX_DISPARITY = 48`. The first printed line now says what share of Motorcycle's
#    known pixels lies beyond the search range: the near parts of the motorcycle and the
#    floor, where no method (ours or OpenCV's) can look. How much worse does each row of
#    `motorcycle_metrics` get in bad-2 and bad-4, and how much do the densities drop? The
#    left-right check and SGBM's uniqueness test can reject some of those pixels, but can a
#    matcher tell that the truth lies outside its range, or will it return the best *wrong*
#    disparity inside it? Does the fundus pair change? Compare its true disparities (printed
#    in its cell) with 48 px above the nominal start.
