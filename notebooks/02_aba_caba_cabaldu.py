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
# # 02 · ABA, CABA and CABA-LDU under noise and lens distortion (figs. 6–8)
#
# **Question.** The paper claims that constraining the affine bundle adjustment with an
# ellipsoid (CABA) lowers the 3-D registration error e1 (eq. 21) against plain ABA, and that
# updating the lens distortion (CABA-LDU) lowers it further when the images are distorted.
# Does this hold, and where?
#
# We run the paper's four conditions (clean, noise only, distortion only, both) with the
# noise variance swept over the paper's range (0 to 10 px²) and several trials per level, on
# four scene families:
#
# 1. **the paper's set, exact affine cameras** (`affine_90`): the paper's 90° cap seen by
#    weak-perspective cameras, where the affine model is exactly right;
# 2. **the paper's own regime, a distant camera** (`distant_90`): real pinhole cameras
#    `DISTANT_CAMERA_MM` from the globe centre with a narrow field of view
#    (`DISTANT_FIELD_OF_VIEW_DEG`), so that the relative depth δ/Dz of eq. 7 is a few per cent,
#    the size the paper quotes, and the whole cap is in every frame; the views keep the ETDRS
#    arrangement.
#    This is the geometry the paper's affine argument assumes;
# 3. **the paper's set, perspective cameras at the eye's nodal point** (`perspective_90`): the
#    same cap through a fundus camera's geometry;
# 4. **an ETDRS-sized cap, perspective** (`perspective_40`): the smaller cap
#    (`REALISTIC_ARC_DEG`) that four ETDRS views share.
#
# The table printed after the set-up cell gives each family's numbers. As in the paper's
# synthetic runs the distortion update is **CABA-LDU(5)** (all five coefficients); CABA-LDU(2)
# (kc1 only, the paper's choice on real sets) is a second line.
#
# **Figures and tables made here:** `fig6_surfaces.png` (original vs CABA surface),
# `fig7_<family>.png` (e1 against noise variance, without and with distortion),
# `fig8_per_point.png` (per-point errors ABA vs CABA, CABA vs CABA-LDU), `e1_summary.csv`,
# `conditioning.csv`, `noise_only_k.csv`, `rho_sweep.csv` (with `rho_sweep.png`), and
# `reports/benchmarks/02_aba_caba_cabaldu/runtimes.csv` (beside the paper's Matlab 6/15/55 s;
# timings live with the benchmarks because they vary between runs).

# %% [markdown]
# ## The equations
#
# View i is an affine camera $[A_i\,|\,\mathbf t_i]$ (2 × 3 and 2 × 1, notebook 01) and point j
# is $\mathbf X_j$; $\mathbf x_{ij}$ is its observed image position (px), v = 4 views, n points.
# The start of every method is the rank-3 factorization of notebook 01 ("no-BA").
#
# **ABA (eq. 11)**: the affine bundle adjustment minimises the reprojection error
#
# $$\min_{\{A_i, \mathbf t_i\}, \{\mathbf X_j\}} \; \sum_{i=1}^{v} \sum_{j=1}^{n}
#   \left\| A_i \mathbf X_j + \mathbf t_i - \mathbf x_{ij} \right\|^2 .$$
#
# The paper counts 6 parameters per camera (centred data); we keep $\mathbf t_i$ (8 per camera)
# because distortion does not commute with centring. The affine gauge (12 degrees of freedom)
# is fixed by holding camera 0 and half of camera 1.
#
# **CABA (eq. 12)** adds the ellipsoid prior: every point should lie on one quadric
#
# $$f(\mathbf X) = \mathbf y^\top A\, \mathbf y + 2\, \mathbf b^\top \mathbf y - 1
#   = \mathbf M^\top Q\, \mathbf M, \qquad \mathbf y = \mathbf X - \mathbf o, \quad
#   \mathbf M = \begin{bmatrix} \mathbf y \\ 1 \end{bmatrix}, \quad
#   Q = \begin{bmatrix} A & \mathbf b \\ \mathbf b^\top & -1 \end{bmatrix},$$
#
# $$\min_{\{A_i, \mathbf t_i\}, \{\mathbf X_j\}, Q} \; \sum_{i,j}
#   \left\| A_i \mathbf X_j + \mathbf t_i - \mathbf x_{ij} \right\|^2
#   + \rho \sum_{j=1}^{n} \left( \frac{f(\mathbf X_j)}{g_0} \right)^2 .$$
#
# Q is symmetric with 9 free entries (its 3 × 3 part A, not a camera matrix: 6; b: 3). The
# paper writes the prior term as $\rho \sum_j \mathbf M_j^\top Q\, \mathbf M_j$. Where we deviate
# from it: the quadric is written in a frame centred at $\mathbf o$, the centre of the initial
# linear sphere fit, with the constant term fixed at −1 (normalising at the centroid, which nearly lies on the
# surface, is ill-conditioned); the prior enters as a squared residual divided by $g_0$, the
# median norm of $\nabla f$ over the points at the start, so $f / g_0$ is about each point's
# distance to the ellipsoid in image-0 pixels and **ρ = 1 weighs it like one pixel of
# reprojection error**. The figures use ρ = `DEFAULT_RHO` (its value is printed below; the
# section on the prior's weight is the evidence for it).
#
# **Lens distortion (eq. 13–14)**, in normalised coordinates $\mathbf u = (u, v) = (\mathbf x -
# \mathbf c) / s$ about the image centre $\mathbf c$, with $r^2 = u^2 + v^2$:
#
# $$\begin{aligned}
# u_d &= u\,(1 + k_1 r^2 + k_2 r^4 + k_3 r^6) + 2 k_4 u v + k_5 (r^2 + 2 u^2), \\
# v_d &= v\,(1 + k_1 r^2 + k_2 r^4 + k_3 r^6) + k_4 (r^2 + 2 v^2) + 2 k_5 u v,
# \end{aligned} \qquad \mathbf x_d = \mathbf c + s\, \mathbf u_d = d(\mathbf x; \mathbf k).$$
#
# $k_1..k_3$ are radial, $k_4, k_5$ tangential (Bouguet's $p_1, p_2$); the paper's synthetic
# distortion is $\mathbf k$ = [0.03, −0.08, 0.02, 0.01, −0.02]. The scale $s$ is the focal length
# in px (OpenCV's convention; the nodal-point families) or half the image width (the distant
# family): the same k is much stronger under the second when the view is narrow.
#
# **CABA-LDU (eq. 15)** estimates the free coefficients of one model m of table I with the rest:
#
# $$\min_{\{A_i, \mathbf t_i\}, \{\mathbf X_j\}, Q, \mathbf k_m} \; \sum_{i,j}
#   \left\| d(A_i \mathbf X_j + \mathbf t_i;\, \mathbf k) - \mathbf x_{ij} \right\|^2
#   + \rho \sum_j \left( \frac{f(\mathbf X_j)}{g_0} \right)^2 ,$$
#
# with LDU(5) = all five coefficients and LDU(2) = $k_1$ only.
#
# **Euclidean upgrade (eq. 16, Quan 1996)**: the affine points are $\mathbf X_e = D^{-1} \mathbf X_a$
# in a Euclidean frame. With $\mathcal X = D D^\top$ and $\mathbf a_i, \mathbf b_i$ the two rows
# of $A_i$, one common camera with square pixels and no skew gives, per view,
#
# $$\mathbf a_i\, \mathcal X\, \mathbf a_i^\top = \mathbf b_i\, \mathcal X\, \mathbf b_i^\top,
#   \qquad \mathbf a_i\, \mathcal X\, \mathbf b_i^\top = 0 ,$$
#
# linear in the 6 entries of the symmetric $\mathcal X$ (5 up to scale), refined with $\mathcal X$
# kept positive definite. Its conditioning is $\sigma_5 / \sigma_1$ of this 2v × 6 system. When the
# views barely rotate, the depth axis is almost free (the bas-relief ambiguity) and the upgraded
# points can **collapse** onto a plane: we call an upgrade collapsed when the smallest standard
# deviation of the points is below `FLATNESS_LIMIT` times the largest (value printed below). A
# collapsed reconstruction has no curvature: the tables say "collapsed" or give the collapse
# rate beside means over the other runs, never a curvature of 0°.
#
# **e1 (eq. 21)**: the 3-D registration error after the closed-form similarity (scale s,
# rotation R, translation T; Horn 1987, mirror image allowed) that best aligns the reconstruction
# $\hat{\mathbf X}_j$ onto the truth $\mathbf X_j$:
#
# $$e_1 = \frac{\sqrt{\frac{1}{n} \sum_j \left\| s R \hat{\mathbf X}_j + \mathbf T - \mathbf X_j \right\|^2}}
#   {\sqrt{\frac{1}{n} \sum_j \left\| \mathbf X_j - \bar{\mathbf X} \right\|^2}} ,$$
#
# normalised by the truth's RMS size (the library's definition), so e1 = 0.01 is an error of 1 %
# of the cap's size. Noise is stated as a standard deviation σ (px) throughout; fig. 7 plots
# against the variance σ² (px²) as the paper does, with σ on a second axis.
#
# **Intuition (no-BA).** The factorization alone: the best rank-3 fit to the images, in one
# SVD. For complete data with independent Gaussian noise it is already the maximum-likelihood
# affine reconstruction; it cannot use any knowledge of the shape.
#
# **Intuition (ABA).** Adjusts cameras and points to fit the images better. It should help when
# data are missing or the noise is not uniform; here (every point in every view, iid noise) it
# has nothing left to improve, so it coincides with no-BA by construction.
#
# **Intuition (CABA).** Adds "the points lie on an ellipsoid": noise that pushes a point off the
# surface is pulled back, so it should lower e1 when the prior is true. It fails when the prior
# is weighted too weakly (it changes nothing) or when the affine model itself is wrong (the
# prior then bends a wrong shape onto an ellipsoid).
#
# **Intuition (CABA-LDU(5) and CABA-LDU(2)).** Also estimates the lens distortion, so the
# cameras need not explain distortion as shape. It should help when the images are distorted;
# with all five coefficients it can also absorb part of the perspective error of a non-affine
# camera. It fails when the model cannot express the distortion (LDU(2) has no tangential
# terms) and it can invent a distortion where there is none (checked below).

# %% tags=["parameters"]
SEED = 0
N_TRIALS = 10
MAX_VARIANCE_PX2 = 10.0
N_LEVELS = 9
ARC_DEG = 90.0
REALISTIC_ARC_DEG = 40.0
N_POINTS = 300
DISTANT_CAMERA_MM = 60.0
DISTANT_FIELD_OF_VIEW_DEG = 20.0
FIG8_VARIANCE_PX2 = 0.0
UPGRADE_NOISE_PX = 1.0
WORKERS = 2  # processes running the sweep's scenes (the rows do not depend on it)
QUICK = False

# %%
import dataclasses
from functools import partial

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display
from tqdm.auto import tqdm

from retinalib.curvature.affine.bundle import DEFAULT_RHO
from retinalib.curvature.affine.factorization import affine_singular_value_ratio
from retinalib.curvature.affine.upgrade import FLATNESS_LIMIT, UPGRADE_CONSTRAINTS
from retinalib.evaluation.evidence import PairedComparison, paired_table
from retinalib.evaluation.studies import (
    COLLAPSED,
    PAPER_METHODS,
    collapse_summary,
    describe_curvature,
    evaluate,
    median_runtimes,
    noise_levels_px,
    prior_weight_sweep,
    process_pool,
    sweep,
)
from retinalib.geometry.distortion import PAPER_DISTORTION_K, distort_pixels
from retinalib.synthetic.scene import (
    SceneConfig,
    affine_validity_ratio,
    distant_camera_config,
    field_relative_depth,
    make_scene,
)
from retinalib.viz.plotting import add_sigma_axis, plot_error_curves, save_figure, save_table

NOTEBOOK = "02_aba_caba_cabaldu"
n_trials = 2 if QUICK else N_TRIALS
n_levels = 3 if QUICK else N_LEVELS
noise_px = noise_levels_px(MAX_VARIANCE_PX2, n_levels)
seeds = [SEED + t for t in range(n_trials)]
FAMILIES = {
    "affine_90": SceneConfig(arc_deg=ARC_DEG, n_points=N_POINTS, camera_model="affine"),
    "distant_90": distant_camera_config(arc_deg=ARC_DEG, n_points=N_POINTS, nodal_offset_mm=DISTANT_CAMERA_MM,
                                        field_of_view_deg=DISTANT_FIELD_OF_VIEW_DEG),
    "perspective_90": SceneConfig(arc_deg=ARC_DEG, n_points=N_POINTS),
    "perspective_40": SceneConfig(arc_deg=REALISTIC_ARC_DEG, n_points=N_POINTS),
}
TITLES = {"affine_90": f"exact affine cameras, {ARC_DEG:g}° cap",
          "distant_90": f"distant camera, {ARC_DEG:g}° cap (the paper's regime)",
          "perspective_90": f"nodal-point perspective, {ARC_DEG:g}° cap",
          "perspective_40": f"nodal-point perspective, {REALISTIC_ARC_DEG:g}° cap"}
METHODS = PAPER_METHODS
fmt = lambda v, spec=".4f", unit="": v if v == COLLAPSED else f"{v:{spec}}{unit}"  # noqa: E731  (may say "collapsed")
print(f"{len(FAMILIES)} families x 2 distortion settings x {n_levels} noise levels x {n_trials} trials "
      f"x {len(METHODS)} methods; prior weight DEFAULT_RHO = {DEFAULT_RHO:g}; FLATNESS_LIMIT = {FLATNESS_LIMIT:g}")

# %% [markdown]
# ### The four families in numbers
#
# Per family: the camera's distance from the globe centre, its field of view, the relative
# depth δ/Dz of eq. 7 in view F1A (for one field as the paper measures it, and cap-wide as in
# notebook 01), the fraction of the
# observations inside the frames, the distortion's normalisation, and how far the paper's k
# moves the image corner: through its radial terms (k1..k3) and its tangential terms (k4, k5).

# %%
family_rows = []
for family, config in FAMILIES.items():
    scene = make_scene(config, SEED)
    corner = np.zeros((1, 2))
    k = np.asarray(PAPER_DISTORTION_K)
    shift = lambda kk: float(np.linalg.norm(distort_pixels(corner, kk, config.distortion_frame) - corner))  # noqa: E731
    family_rows.append({"family": family, "camera_from_centre_mm": config.nodal_offset_mm,
                        "field_of_view_deg": config.field_of_view_deg,
                        "delta_over_dz_one_field": field_relative_depth(scene, 0),
                        "delta_over_dz_cap": affine_validity_ratio(scene.points_mm, scene.cameras[0]),
                        "delta_over_dz_one_field_min": min(field_relative_depth(scene, i) for i in range(4)),
                        "delta_over_dz_one_field_max": max(field_relative_depth(scene, i) for i in range(4)),
                        "fraction_in_frame": scene.fraction_in_frame(),
                        "normalisation": f"{config.distortion_normalisation} ({config.distortion_scale_px:.0f} px)",
                        "corner_shift_radial_px": shift(k * [1, 1, 1, 0, 0]),
                        "corner_shift_tangential_px": shift(k * [0, 0, 0, 1, 1])})
display(Markdown("| family | camera from centre | field of view | δ/Dz one field / cap-wide | in frame | "
                 "normalisation | corner shift, radial / tangential |\n|---|---|---|---|---|---|---|\n" + "\n".join(
                     f"| {r['family']} | {r['camera_from_centre_mm']:g} mm | {r['field_of_view_deg']:g}° | "
                     f"{r['delta_over_dz_one_field']:.1%} / {r['delta_over_dz_cap']:.1%} | "
                     f"{r['fraction_in_frame']:.0%} | {r['normalisation']} | "
                     f"{r['corner_shift_radial_px']:.1f} / {r['corner_shift_tangential_px']:.1f} px |"
                     for r in family_rows)))
save_table(family_rows, NOTEBOOK, "families", "The four scene families: camera distance and field of view, relative "
           "depth δ/Dz (eq. 7: largest distance from the plane at the points' mean depth over that depth) in view F1A "
           "for the points it sees and cap-wide, and its range over the four views; share of observations in frame; "
           "how far the paper's k moves the image corner")

# %% [markdown]
# Where the tangential shift is larger than the radial one, LDU(2) (kc1 only) cannot absorb
# the distortion.
#
# ## Fig. 6: the original surface and CABA's reconstruction
#
# One trial at noise σ = 1 px, no distortion. The reconstruction is aligned onto the truth by
# the closed-form similarity of Horn (1987) before plotting, as for e1.

# %%
fig = plt.figure(figsize=(18, 5.5))
fig6_rows = []
for col, family in enumerate(["affine_90", "distant_90", "perspective_90"]):
    scene = make_scene(dataclasses.replace(FAMILIES[family], noise_px=1.0), SEED)
    row = evaluate(scene, "caba", keep_points=True)
    ax = fig.add_subplot(1, 3, col + 1, projection="3d")
    ax.scatter(*scene.points_mm.T, s=4, c="0.5", label="original points")
    ax.scatter(*row["aligned_points"].T, s=4, c="crimson", label="CABA, aligned onto the truth")
    ax.set(xlabel="x (mm)", ylabel="y (mm)", zlabel="z (mm)")
    ax.set_title(f"{TITLES[family]}\ne1 = {row['e1']:.3f}, curvature {describe_curvature(row)} "
                 f"(true {row['true_largest_deg']:.1f}°)", fontsize=10)
    ax.view_init(elev=15, azim=-60)
    fig6_rows += [{"family": family, "point": j, "true_x": t[0], "true_y": t[1], "true_z": t[2],
                   "caba_x": a[0], "caba_y": a[1], "caba_z": a[2]}
                  for j, (t, a) in enumerate(zip(scene.points_mm, row["aligned_points"]))]
handles, labels = ax.get_legend_handles_labels()
fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=10, markerscale=3)
save_figure(fig, NOTEBOOK, "fig6_surfaces", "Fig. 6: original points (grey) and the aligned CABA reconstruction (red), "
            "exact affine cameras, a distant perspective camera, and perspective cameras at the nodal point, noise "
            "σ = 1 px; axes in mm", data=fig6_rows)

# %% [markdown]
# ## Fig. 7: e1 against noise variance
#
# Each curve is the mean over trials; the band covers the 16th–84th percentile. The left
# panel of each family is "noise only" (its variance-0 point is the clean condition), the
# right panel "noise and distortion" with the paper's k (its variance-0 point is "distortion
# only"). A collapsed Euclidean upgrade (a flat reconstruction) stays in these means with the
# e1 of its flat result: it is the method's output. The exact-affine family is drawn on a log
# axis with a floor at e1 = `E1_FLOOR`: noise-free recoveries there are exact to rounding error
# and are drawn at the floor (the caption says so).

# %%
all_rows = []
with process_pool(WORKERS) as pool:
    for family, base in FAMILIES.items():
        for distorted in (False, True):
            config = dataclasses.replace(base, distortion_k=PAPER_DISTORTION_K if distorted else (0.0,) * 5)
            rows = sweep(config, noise_px, seeds, methods=METHODS, pool=pool,
                         progress=partial(tqdm, desc=f"{family} dist={distorted}"))
            for r in rows:
                r.update(family=family, distorted=distorted, variance_px2=r["noise_px"] ** 2)
            all_rows += rows

E1_FLOOR = 1e-6
for family in FAMILIES:
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), layout="constrained")
    for ax, distorted in zip(axes, (False, True)):
        sel = [r for r in all_rows if r["family"] == family and r["distorted"] == distorted]
        if family == "affine_90":
            ax.set_yscale("log")
        plot_error_curves(ax, sel, "e1", x="variance_px2", x_label="noise variance σ² (px²)",
                          y_label="e1 (eq. 21)", floor=E1_FLOOR if family == "affine_90" else None, legend=False)
        add_sigma_axis(ax)
        ax.set_title(f"{'noise and distortion' if distorted else 'noise only'}")
    fig.suptitle(f"Fig. 7: 3-D error e1 against noise, {TITLES[family]}")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside right upper", fontsize=9)
    floor_note = (f" Log axis: values below {E1_FLOOR:g} (exact noise-free recoveries) are drawn at {E1_FLOOR:g}."
                  if family == "affine_90" else "")
    save_figure(fig, NOTEBOOK, f"fig7_{family}", f"Fig. 7a/7b, {TITLES[family]}: mean e1 against the noise variance "
                f"σ² (px², σ on the top axis) for no-BA, ABA, CABA, CABA-LDU(5) and CABA-LDU(2), without (left) "
                f"and "
                f"with (right) the paper's distortion (no-BA coincides with ABA and is drawn under it); shaded: "
                f"16th-84th percentile over {n_trials} trials; collapsed upgrades included with the e1 of their flat "
                f"result.{floor_note}",
                data=[{**{k: r[k] for k in ("family", "distorted", "variance_px2", "seed", "method", "e1")},
                       "curvature_error_deg": COLLAPSED if r["upgrade_failed"] else r["curvature_error_deg"],
                       "upgrade_failed": r["upgrade_failed"]} for r in all_rows if r["family"] == family])

# %% [markdown]
# ### The summary table
#
# `mean_e1` is over every run (as fig. 7); `upgrade_collapse_fraction` is the share of runs
# whose upgrade collapsed; the `_not_collapsed` columns are means over the other runs only
# ("collapsed" where every run collapsed). A collapsed run has no curvature, so its
# curvature error is never averaged in.

# %%
summary = []
for family in FAMILIES:
    for distorted in (False, True):
        for label, _, _ in METHODS:
            sel = [r for r in all_rows
                   if r["family"] == family and r["distorted"] == distorted and r["method"] == label]
            stats = collapse_summary(sel, ("e1", "curvature_error_deg"))
            summary.append({"family": family, "distortion": distorted, "method": label, "n_runs": stats["n_runs"],
                            "mean_e1": float(np.mean([r["e1"] for r in sel])),
                            "upgrade_collapse_fraction": stats["upgrade_collapse_fraction"],
                            "mean_e1_not_collapsed": stats["mean_e1_not_collapsed"],
                            "mean_curvature_error_deg_not_collapsed": stats["mean_curvature_error_deg_not_collapsed"],
                            "mean_reprojection_rms_px": float(np.nanmean([r["reprojection_rms_px"] for r in sel]))
                            if label != "no-BA" else float("nan")})
save_table(summary, NOTEBOOK, "e1_summary", "Mean e1 over all noise levels and trials (collapsed upgrades included, as "
           "in fig. 7), the upgrade collapse rate, and e1 and curvature error over the runs whose upgrade did not "
           "collapse ('collapsed' where all did), per family, distortion setting and method; reprojection RMS: n/a "
           "(nan) for no-BA, which has no adjustment")
for row in summary:
    print(f"{row['family']:15s} dist={row['distortion']!s:5s} {row['method']:12s} e1 = {row['mean_e1']:.4f}  "
          f"collapsed {row['upgrade_collapse_fraction']:4.0%}  not collapsed: e1 = {fmt(row['mean_e1_not_collapsed'])}"
          f", curv err = {fmt(row['mean_curvature_error_deg_not_collapsed'], '.2f', '°')}")

# %% [markdown]
# ### Is the difference real? Paired trials
#
# Every method runs on the same scenes (same seed, same noise level), so two methods can be
# compared trial by trial: the difference d = e1(A) - e1(B) of each pair removes the scene's own
# difficulty, which dominates the spread of the curves above. The table gives, per family and
# setting, the mean of d with its standard error (SE) over all levels and trials, and per noise
# level; "A below B" is *agree* only when the mean is below zero by more than 2 SE, *disagree*
# when above by more than 2 SE, and *inconclusive* in between. Two curves that look apart can
# be inconclusive, and two that look together can differ consistently.

# %%
paired = paired_table(all_rows, (("CABA", "ABA"), ("CABA-LDU(5)", "CABA"), ("CABA-LDU(2)", "CABA")))
save_table(paired, NOTEBOOK, "e1_paired", "Paired differences of e1 between two methods on the same trials, per family "
           "and distortion setting, over all noise levels ('all') and per noise variance (px²): n pairs, mean "
           "difference lower - higher with its standard error, pairs where the first is lower, and the verdict on "
           "'lower below higher' (agree / disagree beyond 2 SE, inconclusive within)")
for r in paired:
    if r["variance_px2"] == "all":
        print(f"{r['family']:15s} dist={r['distorted']!s:5s} {r['lower']:12s} - {r['higher']:5s} = "
              f"{r['mean_difference']:+.4f} ± {r['standard_error']:.4f} (n = {r['n']}): {r['verdict']}")

# %% [markdown]
# ## Fig. 8: per-point errors
#
# As in the paper: one trial with the paper's distortion, noise-free by default (the variance
# is a parameter, `FIG8_VARIANCE_PX2`); each dot is one point, its 3-D error (mm, after
# alignment) under one method against another. Points below the y = x line are better
# reconstructed by the method on the y axis. A method whose upgrade collapsed is named so in
# the axis label.

# %%
fig, axes = plt.subplots(3, 2, figsize=(11, 14), layout="constrained")
fig8_rows, fig8_shares = [], []
for r_idx, family in enumerate(["affine_90", "distant_90", "perspective_40"]):
    config = dataclasses.replace(FAMILIES[family], noise_px=float(np.sqrt(FIG8_VARIANCE_PX2)),
                                 distortion_k=PAPER_DISTORTION_K)
    scene = make_scene(config, SEED)
    runs = {label: evaluate(scene, method, model, keep_points=True) for label, method, model in METHODS[1:]}
    err = {label: run["per_point_error"] for label, run in runs.items()}
    mark = lambda m: f"{m} (upgrade collapsed)" if runs[m]["upgrade_failed"] else m  # noqa: E731
    for c_idx, (xm, ym) in enumerate([("ABA", "CABA"), ("CABA", "CABA-LDU(5)")]):
        ax = axes[r_idx, c_idx]
        ax.scatter(err[xm], err[ym], s=5)
        lim = max(err[xm].max(), err[ym].max()) * 1.05
        ax.plot([0, lim], [0, lim], "k--", lw=1)
        share = PairedComparison.of(err[ym], err[xm])
        below = share.n_lower / share.n
        fig8_shares.append({"family": family, "lower": ym, "higher": xm, "share_lower": below,
                            "upgrade_collapsed": bool(runs[xm]["upgrade_failed"] or runs[ym]["upgrade_failed"]),
                            **share.row(), "sign_verdict": share.sign_verdict})
        ax.set(xlabel=f"{mark(xm)}: error (mm)", ylabel=f"{mark(ym)}: error (mm)", xlim=(0, lim), ylim=(0, lim),
               title=f"{TITLES[family]}\n{below:.0%} of points better with {ym}")
        ax.title.set_fontsize(10)
    fig8_rows += [{"family": family, "point": j, **{f"{m}_error_mm": float(e[j]) for m, e in err.items()},
                   **{f"{m}_upgrade_collapsed": runs[m]["upgrade_failed"] for m in runs}}
                  for j in range(len(scene.points_mm))]
save_figure(fig, NOTEBOOK, "fig8_per_point", f"Fig. 8: per-point 3-D error (mm), ABA vs CABA (left) and CABA vs "
            f"CABA-LDU(5) (right), one trial at noise variance {FIG8_VARIANCE_PX2:g} px² with the paper's distortion, "
            "three families; dashed: y = x; a collapsed upgrade is named in the axis label", data=fig8_rows)
save_table(fig8_shares, NOTEBOOK, "fig8_shares", "Fig. 8 in numbers: per family, the share of points whose 3-D error is "
           "lower with the first method, the paired mean difference (mm) with its SE over the points, and the sign "
           "verdict on 'lower for most points' (beyond 2 binomial SE of one half; the points of one trial are not "
           "independent trials, so this is a description of the trial, not a test of the method)")

# %% [markdown]
# ## The paper's noise-only check: does CABA-LDU(5) invent a distortion?
#
# On data without distortion the estimated k should stay small. Coefficients alone mislead
# (radial terms of opposite sign cancel), so the table also gives how far the estimated
# distortion moves the observations: the median over noise levels and trials of the largest
# shift, in px.

# %%
noise_only = []
for family, config in FAMILIES.items():
    sel = [r for r in all_rows if r["family"] == family and not r["distorted"] and r["method"] == "CABA-LDU(5)"]
    shifts = []
    for r in sel:
        obs = make_scene(dataclasses.replace(config, noise_px=r["noise_px"]), r["seed"]).observations_px
        moved = distort_pixels(obs, np.asarray(r["distortion_k"]), config.distortion_frame)
        shifts.append(float(np.linalg.norm(moved - obs, axis=-1).max()))
    noise_only.append({"family": family, "median_abs_kc1": float(np.median([abs(r["distortion_k"][0]) for r in sel])),
                       "median_max_abs_k": float(np.median([np.max(np.abs(r["distortion_k"])) for r in sel])),
                       "median_largest_shift_px": float(np.median(shifts))})
save_table(noise_only, NOTEBOOK, "noise_only_k", "CABA-LDU(5) on undistorted data (noise only): median |kc1|, median "
           "largest |k| and the median largest shift the estimated distortion gives an observation (px)")
for r in noise_only:
    print(f"{r['family']:15s} |kc1| {r['median_abs_kc1']:.4f}, max |k| {r['median_max_abs_k']:.4f}, "
          f"largest shift {r['median_largest_shift_px']:.1f} px")

# %% [markdown]
# ## The prior's weight ρ: why the figures use `DEFAULT_RHO`
#
# The prior of CABA (eq. 12) enters the adjustment with the weight ρ: at ρ = 1 a prior
# residual of one unit weighs like one pixel of reprojection error. The figures above use
# ρ = `DEFAULT_RHO` (the cell below prints it), and this sweep is the evidence for that
# choice: ρ over several decades on the exact-affine and distant-camera families (noise σ = 1
# and 2 px, the same trials for every ρ). ABA has no prior: it is the dashed line.
#
# **How far to trust it.** `DEFAULT_RHO` was chosen from this sweep, on this simulator and on
# these trials (seeds offset by 1000 from fig. 7's), but on an earlier distant family (100 mm
# from the globe centre, 2.7 % relative depth by eq. 7, below the paper's 3-6 %): on the present
# one it is no longer the best weight, and the table says where it still puts CABA below ABA.
# A weight chosen on the evidence that then supports it is optimistic in any case. Fig. 7's trials are
# other draws of the same simulator, a fairer check of the same families, but not of real images.

# %%
RHO_VALUES = [0.01, 0.1, 1.0, 10.0, 100.0]
RHO_SWEEP_NOISE_PX = [1.0, 2.0]
rho_rows = []
for family in ("affine_90", "distant_90"):
    for noise in RHO_SWEEP_NOISE_PX:
        scenes = [make_scene(dataclasses.replace(FAMILIES[family], noise_px=noise), SEED + 1000 + s) for s in seeds]
        rho_rows += [{"family": family, "noise_px": noise, **row} for row in prior_weight_sweep(scenes, RHO_VALUES)]
save_table(rho_rows, NOTEBOOK, "rho_sweep", f"Mean e1 of CABA against the prior's weight rho, beside ABA (no prior), "
           f"exact-affine and distant-camera families, noise σ = 1 and 2 px, {n_trials} trials (seeds offset by "
           f"1000); the figures use rho = {DEFAULT_RHO:g}, chosen on the same sweep of an earlier distant family (100 mm)")
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), layout="constrained")
for ax, family in zip(axes, ("affine_90", "distant_90")):
    for noise in RHO_SWEEP_NOISE_PX:
        sel = [r for r in rho_rows if r["family"] == family and r["noise_px"] == noise]
        line, = ax.plot([r["rho"] for r in sel], [r["mean_e1_caba"] for r in sel], marker="o",
                        label=f"CABA, noise σ = {noise:g} px")
        ax.axhline(sel[0]["mean_e1_aba"], color=line.get_color(), ls="--", lw=1, label=f"ABA, noise σ = {noise:g} px")
    ax.axvline(DEFAULT_RHO, color="0.4", ls=":", lw=1.5, label=f"the figures' weight, ρ = {DEFAULT_RHO:g}")
    ax.set(xscale="log", xlabel="prior weight ρ (1: a prior residual weighs like 1 px)", ylabel="mean e1 (eq. 21)",
           title=TITLES[family])
    ax.grid(alpha=0.3)
fig.suptitle("CABA's 3-D error against the weight of its ellipsoid prior (ABA has no prior)")
fig.legend(*axes[0].get_legend_handles_labels(), loc="outside right upper", fontsize=9)
save_figure(fig, NOTEBOOK, "rho_sweep", f"Mean e1 of CABA against the prior's weight ρ (log axis), with ABA (no "
            f"prior) as dashed lines and the figures' ρ = {DEFAULT_RHO:g} dotted, for the exact-affine and distant-camera "
            f"families at noise σ = 1 and 2 px; means over {n_trials} trials")
for family in ("affine_90", "distant_90"):
    for noise in RHO_SWEEP_NOISE_PX:
        sel = [r for r in rho_rows if r["family"] == family and r["noise_px"] == noise]
        best = min(sel, key=lambda r: r["mean_e1_caba"])
        at_default = next(r["mean_e1_caba"] for r in sel if r["rho"] == DEFAULT_RHO)
        print(f"{family:11s} noise {noise:g} px: ABA {sel[0]['mean_e1_aba']:.4f}; CABA at rho = {DEFAULT_RHO:g} "
              f"{at_default:.4f}, best {best['mean_e1_caba']:.4f} at rho = {best['rho']:g}")
at_default = [r for r in rho_rows if r["rho"] == DEFAULT_RHO]
above_default = [r for r in rho_rows if r["rho"] >= DEFAULT_RHO]
display(Markdown(
    f"**This run.** The figures use ρ = {DEFAULT_RHO:g}. At that weight CABA is below ABA in "
    f"{sum(r['caba_below_aba'] for r in at_default)} of the {len(at_default)} swept cases (family × noise); over "
    f"the (ρ, case) pairs with ρ ≥ {DEFAULT_RHO:g} in {sum(r['caba_below_aba'] for r in above_default)} of "
    f"{len(above_default)}, with ρ ≤ 1 in {sum(r['caba_below_aba'] for r in rho_rows if r['rho'] <= 1.0)} of "
    f"{sum(r['rho'] <= 1.0 for r in rho_rows)}. These are the trials the weight was chosen on (optimistic)."))

# %% [markdown]
# ## Run time beside the paper's Matlab
#
# The paper reports 6 s (ABA), 15 s (CABA) and 55 s (CABA-LDU) for four views and 300
# points. Below: the median time of the bundle adjustment alone and of the whole pipeline
# (factorization, adjustment, upgrade, sphere fit) over this notebook's runs.

# %%
paper_s = {"ABA": 6.0, "CABA": 15.0, "CABA-LDU(2)": 55.0}
pipeline_s = median_runtimes([r for r in all_rows if r["family"] == "perspective_90"])
bundle_s = {label: float(np.median([r["bundle_runtime_s"] for r in all_rows
                                    if r["family"] == "perspective_90" and r["method"] == label]))
            for label in paper_s}
runtimes = [{"method": m, "paper_matlab_s": paper_s[m], "bundle_adjustment_s": bundle_s[m],
             "pipeline_s": pipeline_s[m], "speed_up_vs_paper": paper_s[m] / bundle_s[m]} for m in paper_s]
save_table(runtimes, NOTEBOOK, "runtimes", f"Median run time (4 views x {N_POINTS} points, perspective {ARC_DEG:g}° "
           f"set) beside the paper's Matlab times; timed in the sweep, {WORKERS} scenes at a time on this machine's "
           "cores", section="benchmarks")
for r in runtimes:
    print(f"{r['method']:12s} paper {r['paper_matlab_s']:5.1f} s   ours {r['bundle_adjustment_s'] * 1e3:7.1f} ms (BA), "
          f"{r['pipeline_s'] * 1e3:7.1f} ms (pipeline)")

# %% [markdown]
# ## Why the perspective families fail: conditioning
#
# Two numbers explain the perspective results. σ4/σ3 of the centred measurement matrix
# shows how far the images are from rank 3 (0 for affine cameras); the fraction of runs whose
# Euclidean upgrade (eq. 16) collapsed to a plane shows how weakly the small ETDRS rotations
# fix the depth scale (the bas-relief ambiguity). The upgrade's conditioning σ5/σ1 is a
# property of the cameras and is given for every run, collapsed or not.

# %%
conditioning = []
for family, base in FAMILIES.items():
    ratio = np.mean([affine_singular_value_ratio(make_scene(dataclasses.replace(base, noise_px=1.0), s).observations_px)
                     for s in seeds])
    for label, _, _ in METHODS:
        sel = [r for r in all_rows if r["family"] == family and r["method"] == label]
        conditioning.append({"family": family, "method": label, "sigma4_over_sigma3": float(ratio),
                             "median_upgrade_conditioning": float(np.median([r["upgrade_conditioning"] for r in sel])),
                             "n_runs": len(sel),
                             "upgrade_collapse_fraction": collapse_summary(sel, ())["upgrade_collapse_fraction"]})
save_table(conditioning, NOTEBOOK, "conditioning", "σ4/σ3 of W (1 px noise), the median upgrade conditioning σ5/σ1 "
           "of eq. 16 over all runs, and the fraction of runs (both distortion settings, every noise level) whose "
           "upgrade collapsed, per family and method")
for c in conditioning:
    print(f"{c['family']:15s} {c['method']:12s} σ4/σ3 = {c['sigma4_over_sigma3']:.3f}  "
          f"σ5/σ1 = {c['median_upgrade_conditioning']:.1e}  collapsed {c['upgrade_collapse_fraction']:.0%}")

# %% [markdown]
# ## Eq. 16 as Quan writes it, beside ours
#
# The upgrade above uses the project's form of eq. 16: one camera with **square pixels and no
# skew**, so every view's $M_i = A_i X A_i^\top$ must be proportional to the identity (2
# linear constraints per view, 8 on four views). Quan (1996) assumes less: the intrinsic
# matrix is **unknown but shared**, so consecutive views' $M_i$ must be proportional, written as
# equal ratios $m^{11}_i / m^{22}_i = m^{11}_{i+1} / m^{22}_{i+1}$ and
# $m^{12}_i / m^{22}_i = m^{12}_{i+1} / m^{22}_{i+1}$ (2 quadratic constraints per pair, 6 on
# four views, for the 5 unknowns of $X$). We run both on the same CABA reconstructions (noise
# σ = `UPGRADE_NOISE_PX`, no distortion) and report e1, the curvature error, the collapse rate,
# the conditioning and the pixel shape (aspect ratio and skew) that Quan's form estimates. Why
# ours differs: a fundus camera's sensor has square pixels, and the two extra constraints per
# view are what little the small ETDRS rotations give.

# %%
upgrade_rows = []
for family, base in FAMILIES.items():
    for seed in seeds:
        scene = make_scene(dataclasses.replace(base, noise_px=UPGRADE_NOISE_PX), seed)
        for form in UPGRADE_CONSTRAINTS:
            r = evaluate(scene, "caba", upgrade_constraints=form)
            upgrade_rows.append({"family": family, "seed": seed, "form": form, **{
                k: r[k] for k in ("e1", "curvature_error_deg", "upgrade_conditioning", "upgrade_failed",
                                  "pixel_aspect", "pixel_skew")}})
upgrade_forms = []
for family in FAMILIES:
    rows_f = {form: [r for r in upgrade_rows if r["family"] == family and r["form"] == form]
              for form in UPGRADE_CONSTRAINTS}
    comp = PairedComparison.of([r["e1"] for r in rows_f["equal_ratio"]], [r["e1"] for r in rows_f["square_pixels"]])
    for form, sel in rows_f.items():
        stats = collapse_summary(sel, ("e1", "curvature_error_deg"))
        upgrade_forms.append({"family": family, "form": form, "n_runs": len(sel),
                              "median_e1": float(np.median([r["e1"] for r in sel])),
                              "upgrade_collapse_fraction": stats["upgrade_collapse_fraction"],
                              "mean_curvature_error_deg_not_collapsed": stats["mean_curvature_error_deg_not_collapsed"],
                              "median_upgrade_conditioning": float(np.median([r["upgrade_conditioning"] for r in sel])),
                              "median_pixel_aspect": float(np.median([r["pixel_aspect"] for r in sel])),
                              "median_abs_pixel_skew": float(np.median([abs(r["pixel_skew"]) for r in sel])),
                              **{f"paired_{k}": v for k, v in comp.row().items()}})
save_table(upgrade_forms, NOTEBOOK, "upgrade_forms", f"Euclidean upgrade of the same CABA reconstructions (noise "
           f"σ = {UPGRADE_NOISE_PX:g} px, no distortion, {len(seeds)} trials) with the project's square-pixel form "
           "of eq. 16 and Quan's equal-ratio form (unknown shared intrinsics): median e1, collapse rate, mean "
           "curvature error of the runs that did not collapse, median conditioning σ5/σ1, the estimated pixel "
           "aspect ratio and |skew|; paired_*: e1 of equal-ratio minus square-pixel over the trials")
for r in upgrade_forms:
    print(f"{r['family']:15s} {r['form']:13s} median e1 {r['median_e1']:.4f}  collapsed "
          f"{r['upgrade_collapse_fraction']:4.0%}  σ5/σ1 {r['median_upgrade_conditioning']:.1e}  aspect "
          f"{r['median_pixel_aspect']:.3f}  |skew| {r['median_abs_pixel_skew']:.3f}")

# %% [markdown]
# ## Summary
#
# The findings of this run, with its numbers:

# %%
def summary_row(family, distorted, method):
    return next(r for r in summary if r["family"] == family and r["distortion"] == distorted and r["method"] == method)


for family in FAMILIES:
    for distorted in (False, True):
        aba, caba, ldu5, ldu2 = (summary_row(family, distorted, m) for m in ("ABA", "CABA", "CABA-LDU(5)",
                                                                            "CABA-LDU(2)"))
        pair = next(r for r in paired if r["family"] == family and r["distorted"] == distorted
                    and (r["lower"], r["higher"]) == ("CABA", "ABA") and r["variance_px2"] == "all")
        verdict = {"agree": "CABA below ABA beyond 2 SE of the paired differences, as the paper says",
                   "disagree": "CABA above ABA beyond 2 SE of the paired differences, against the paper",
                   "inconclusive": "CABA and ABA within 2 SE on the paired trials: no evidence either way"}[pair["verdict"]]
        verdict += f" (CABA - ABA = {pair['mean_difference']:+.4f} ± {pair['standard_error']:.4f})"
        if min(aba["mean_e1"], caba["mean_e1"]) > 0.1:
            verdict += "; but both fail (e1 > 0.1), so the ordering carries no information"
        print(f"- {TITLES[family]}, {'with' if distorted else 'without'} distortion: mean e1 ABA {aba['mean_e1']:.4f}, "
              f"CABA {caba['mean_e1']:.4f} ({verdict}); CABA-LDU(5) {ldu5['mean_e1']:.4f} "
              f"({'<=' if ldu5['mean_e1'] <= caba['mean_e1'] else '>'} CABA), CABA-LDU(2) {ldu2['mean_e1']:.4f}; "
              f"upgrades collapsed: ABA {aba['upgrade_collapse_fraction']:.0%}, CABA "
              f"{caba['upgrade_collapse_fraction']:.0%}, CABA-LDU(5) {ldu5['upgrade_collapse_fraction']:.0%}, "
              f"CABA-LDU(2) {ldu2['upgrade_collapse_fraction']:.0%}.")
for family in ("affine_90", "distant_90"):
    for noise in RHO_SWEEP_NOISE_PX:
        sel = [r for r in rho_rows if r["family"] == family and r["noise_px"] == noise]
        below = [f"{r['rho']:g}" for r in sel if r["caba_below_aba"]]
        best = min(sel, key=lambda r: r["mean_e1_caba"])
        print(f"- Prior weight, {TITLES[family]}, noise σ = {noise:g} px: CABA is below ABA (e1 "
              f"{sel[0]['mean_e1_aba']:.4f}) for rho in {{{', '.join(below)}}} of "
              f"{{{', '.join(f'{v:g}' for v in RHO_VALUES)}}}; "
              f"its lowest e1 {best['mean_e1_caba']:.4f} is at rho = {best['rho']:g} (chosen on these trials, so "
              "optimistic).")
print(f"- Bundle adjustment of 4 x {N_POINTS} takes {bundle_s['CABA-LDU(2)'] * 1e3:.0f} ms for CABA-LDU(2) here, "
      f"against the paper's 55 s in Matlab.")

# %% [markdown]
# The no-BA and ABA curves coincide by construction: for complete data with independent Gaussian
# noise the factorization's SVD is already the maximum-likelihood affine estimate, so ABA runs 0-1
# iterations and only the prior (CABA) or the distortion update can change the result.

# %% [markdown]
# ## Try it yourself
#
# Change a value in the `parameters` cell and rerun (with `QUICK = True` it takes well under a
# minute; the numbers then come from 2 trials and 3 noise levels).
#
# 1. Set `FIG8_VARIANCE_PX2` to `4.0` (σ = 2 px) and look at `fig8_per_point.png`. With exact
#    affine cameras the prior now helps most points (the share better with CABA rises from
#    about half to about two thirds: noise pushes points off the sphere and the prior pulls
#    them back), and CABA-LDU(5) still beats CABA on every point because the distortion is
#    still there. In the 40° perspective family the upgrades of the three methods drawn (ABA,
#    CABA, CABA-LDU(5)) now collapse, and the axis labels say so. The distant family can go
#    either way: one trial is not a mean (compare fig. 7).
# 2. Set `MAX_VARIANCE_PX2` to `40.0` (σ up to about 6.3 px). In the noise-only panel of the
#    exact-affine family the ABA and CABA curves keep growing like σ, not σ², so their last
#    point is about twice that of the 10 px² run (CABA-LDU(5)'s a little more, about 2.2–2.5
#    times), and CABA stays well below ABA: where the affine model is right the prior helps at
#    every noise level. In the right panel the distortion adds an offset that does not grow
#    with σ, and at large noise CABA-LDU(5) loses its lead over CABA: its five extra
#    coefficients fit part of the noise too.
# 3. Set `DISTANT_CAMERA_MM` to `300.0` and `DISTANT_FIELD_OF_VIEW_DEG` to `4.0` (a farther,
#    narrower camera that still sees the whole cap). The family table shows δ/Dz falling from
#    4.2 % to about 1 % and `conditioning.csv` σ4/σ3 falling to about a third: the images are
#    more affine, and without distortion CABA's e1 about halves. With the paper's distortion it
#    does not fall but rises a little (about 0.040 to 0.045 at σ = 1 px, the mean over `N_TRIALS`
#    scenes): normalised by half the image width the same k bends a 4° view far more in angle, and the
#    upgrade's conditioning σ5/σ1 drops about five-fold. Now look at the ρ sweep: does its best
#    weight stay at `DEFAULT_RHO`, which was chosen on an earlier 100 mm geometry? ρ weighs
#    the prior's residual (about a distance in image-0 pixels) against the reprojection error:
#    which of the two changes when the camera moves away and its field narrows, and why would
#    a weight chosen on one geometry then not transfer to another?
#
# (The predictions above, all but the ρ sweep's, are checked by `tests/test_exercises.py`.)
