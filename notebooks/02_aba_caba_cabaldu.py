# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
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
# noise variance from 0 to 10 px² and several trials per level, on three scene families:
#
# 1. **the paper's set, exact affine cameras**: the 90° cap seen by weak-perspective cameras,
#    where the affine model is exactly right;
# 2. **the paper's set, perspective cameras**: the same cap through real pinhole cameras;
# 3. **an ETDRS-sized cap, perspective**: the 40° cap that four 30° ETDRS views share.
#
# **Figures and tables made here:** `fig6_surfaces.png` (original vs CABA surface),
# `fig7_<family>.png` (e1 against noise variance, without and with distortion),
# `fig8_per_point.png` (per-point errors ABA vs CABA, CABA vs CABA-LDU), `e1_summary.csv`,
# `conditioning.csv`, and `reports/benchmarks/02_aba_caba_cabaldu/runtimes.csv` (beside the
# paper's Matlab 6/15/55 s; timings live with the benchmarks because they vary between runs).

# %% tags=["parameters"]
SEED = 0
N_TRIALS = 10
MAX_VARIANCE_PX2 = 10.0
N_LEVELS = 11
ARC_DEG = 90.0
REALISTIC_ARC_DEG = 40.0
N_POINTS = 300
FIG8_VARIANCE_PX2 = 4.0
QUICK = False

# %%
import dataclasses
from functools import partial

import matplotlib.pyplot as plt
import numpy as np
from tqdm.auto import tqdm

from retinalib.plotting import plot_error_curves, save_figure, save_table
from retinalib.sfm.distortion import PAPER_DISTORTION_K
from retinalib.sfm.factorization import affine_singular_value_ratio
from retinalib.studies import DEFAULT_METHODS, evaluate, median_runtimes, noise_levels_px, sweep
from retinalib.synthetic.scene import SceneConfig, make_scene

NOTEBOOK = "02_aba_caba_cabaldu"
n_trials = 2 if QUICK else N_TRIALS
n_levels = 3 if QUICK else N_LEVELS
noise_px = noise_levels_px(MAX_VARIANCE_PX2, n_levels)
seeds = [SEED + t for t in range(n_trials)]
FAMILIES = {
    "affine_90": SceneConfig(arc_deg=ARC_DEG, n_points=N_POINTS, camera_model="affine"),
    "perspective_90": SceneConfig(arc_deg=ARC_DEG, n_points=N_POINTS),
    "perspective_40": SceneConfig(arc_deg=REALISTIC_ARC_DEG, n_points=N_POINTS),
}
print(f"{len(FAMILIES)} families x 2 distortion settings x {n_levels} noise levels x {n_trials} trials "
      f"x {len(DEFAULT_METHODS)} methods")

# %% [markdown]
# ## Fig. 6: the original surface and CABA's reconstruction
#
# One trial at noise variance 1 px², no distortion. The reconstruction is aligned onto the
# truth by the closed-form similarity of Horn (1987) before plotting, as for e1.

# %%
fig = plt.figure(figsize=(12, 5))
fig6_rows = []
for col, family in enumerate(["affine_90", "perspective_90"]):
    scene = make_scene(dataclasses.replace(FAMILIES[family], noise_px=1.0), SEED)
    row = evaluate(scene, "caba", keep_points=True)
    ax = fig.add_subplot(1, 2, col + 1, projection="3d")
    ax.scatter(*scene.points_mm.T, s=4, c="0.5", label="original")
    ax.scatter(*row["aligned_points"].T, s=4, c="crimson", label="CABA")
    ax.set_title(f"{family}: e1 = {row['e1']:.3f}, curvature {row['largest_deg']:.1f}° "
                 f"(true {row['true_largest_deg']:.1f}°)", fontsize=9)
    ax.view_init(elev=15, azim=-60)
    ax.legend(fontsize=8)
    fig6_rows += [{"family": family, "point": j, "true_x": t[0], "true_y": t[1], "true_z": t[2],
                   "caba_x": a[0], "caba_y": a[1], "caba_z": a[2]}
                  for j, (t, a) in enumerate(zip(scene.points_mm, row["aligned_points"]))]
save_figure(fig, NOTEBOOK, "fig6_surfaces", "Fig. 6: original points (grey) and the aligned CABA reconstruction (red), "
            "exact affine vs perspective cameras, noise variance 1 px²", data=fig6_rows)

# %% [markdown]
# ## Fig. 7: e1 against noise variance
#
# Each curve is the mean over trials; the band covers the 16th–84th percentile. The left
# panel of each family is "noise only" (its variance-0 point is the clean condition), the
# right panel "noise and distortion" with the paper's k = [0.03, −0.08, 0.02, 0.01, −0.02]
# (its variance-0 point is "distortion only"). A failed Euclidean upgrade (a flat
# reconstruction) stays in the means: it is the method's result.

# %%
all_rows = []
for family, base in FAMILIES.items():
    for distorted in (False, True):
        config = dataclasses.replace(base, distortion_k=PAPER_DISTORTION_K if distorted else (0.0,) * 5)
        rows = sweep(config, noise_px, seeds, progress=partial(tqdm, desc=f"{family} dist={distorted}"))
        for r in rows:
            r.update(family=family, distorted=distorted, variance_px2=r["noise_px"] ** 2)
        all_rows += rows

for family in FAMILIES:
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=False)
    for ax, distorted in zip(axes, (False, True)):
        sel = [r for r in all_rows if r["family"] == family and r["distorted"] == distorted]
        plot_error_curves(ax, sel, "e1", x="variance_px2", x_label="noise variance (px²)")
        ax.set_title(f"{family}: {'noise and distortion' if distorted else 'noise only'}")
        if family == "affine_90":
            ax.set_yscale("log")
    save_figure(fig, NOTEBOOK, f"fig7_{family}", f"Fig. 7a/7b for {family}: e1 vs noise variance, "
                "no-BA / ABA / CABA / CABA-LDU(2), without (left) and with (right) the paper's distortion",
                data=[{k: r[k] for k in ("family", "distorted", "variance_px2", "seed", "method", "e1",
                                         "curvature_error_deg", "upgrade_failed")} for r in all_rows
                      if r["family"] == family])

# %%
summary = []
for family in FAMILIES:
    for distorted in (False, True):
        for label, _, _ in DEFAULT_METHODS:
            sel = [r for r in all_rows if r["family"] == family and r["distorted"] == distorted and r["method"] == label]
            summary.append({"family": family, "distortion": distorted, "method": label,
                            "mean_e1": float(np.mean([r["e1"] for r in sel])),
                            "mean_curvature_error_deg": float(np.mean([r["curvature_error_deg"] for r in sel])),
                            "upgrade_collapse_fraction": float(np.mean([r["upgrade_failed"] for r in sel])),
                            "mean_reprojection_rms_px": float(np.nanmean([r["reprojection_rms_px"] for r in sel]))
                            if label != "no-BA" else float("nan")})
save_table(summary, NOTEBOOK, "e1_summary", "Mean e1, curvature error and upgrade collapse rate over all noise levels "
           "and trials, per family, distortion setting and method")
for row in summary:
    print(f"{row['family']:15s} dist={row['distortion']!s:5s} {row['method']:12s} e1 = {row['mean_e1']:.4f}  "
          f"curv err = {row['mean_curvature_error_deg']:6.2f}°  collapsed {row['upgrade_collapse_fraction']:.0%}")

# %% [markdown]
# ## Fig. 8: per-point errors
#
# For one trial at noise variance 4 px² with the paper's distortion, each dot is one point:
# its 3-D error (mm, after alignment) under one method against another. Points below the
# y = x line are better reconstructed by the method on the y axis.

# %%
fig, axes = plt.subplots(2, 2, figsize=(10, 9))
fig8_rows = []
for r_idx, family in enumerate(["affine_90", "perspective_40"]):
    config = dataclasses.replace(FAMILIES[family], noise_px=float(np.sqrt(FIG8_VARIANCE_PX2)),
                                 distortion_k=PAPER_DISTORTION_K)
    scene = make_scene(config, SEED)
    err = {label: evaluate(scene, method, model, keep_points=True)["per_point_error"]
           for label, method, model in DEFAULT_METHODS[1:]}
    for c_idx, (xm, ym) in enumerate([("ABA", "CABA"), ("CABA", "CABA-LDU(2)")]):
        ax = axes[r_idx, c_idx]
        ax.scatter(err[xm], err[ym], s=5)
        lim = max(err[xm].max(), err[ym].max()) * 1.05
        ax.plot([0, lim], [0, lim], "k--", lw=1)
        below = float(np.mean(err[ym] < err[xm]))
        ax.set(xlabel=f"{xm} error (mm)", ylabel=f"{ym} error (mm)", xlim=(0, lim), ylim=(0, lim),
               title=f"{family}: {below:.0%} of points better with {ym}")
        ax.title.set_fontsize(9)
    fig8_rows += [{"family": family, "point": j, **{f"{m}_error_mm": float(e[j]) for m, e in err.items()}}
                  for j in range(len(scene.points_mm))]
save_figure(fig, NOTEBOOK, "fig8_per_point", "Fig. 8: per-point 3-D error, ABA vs CABA and CABA vs CABA-LDU(2), "
            "noise variance 4 px² with the paper's distortion", data=fig8_rows)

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
save_table(runtimes, NOTEBOOK, "runtimes", "Median run time (4 views x 300 points, perspective 90° set) beside the "
           "paper's Matlab times", section="benchmarks")
for r in runtimes:
    print(f"{r['method']:12s} paper {r['paper_matlab_s']:5.1f} s   ours {r['bundle_adjustment_s'] * 1e3:7.1f} ms (BA), "
          f"{r['pipeline_s'] * 1e3:7.1f} ms (pipeline)")

# %% [markdown]
# ## Why the perspective families fail: conditioning
#
# Two numbers explain the perspective results. σ4/σ3 of the centred measurement matrix
# shows how far the images are from rank 3 (0 for affine cameras); the fraction of trials
# whose Euclidean upgrade (eq. 16) collapsed to a plane shows how weakly the small ETDRS
# rotations fix the depth scale (the bas-relief ambiguity).

# %%
conditioning = []
for family, base in FAMILIES.items():
    ratio = np.mean([affine_singular_value_ratio(make_scene(dataclasses.replace(base, noise_px=1.0), s).observations_px)
                     for s in seeds])
    for label, _, _ in DEFAULT_METHODS:
        sel = [r for r in all_rows if r["family"] == family and r["method"] == label]
        conditioning.append({"family": family, "method": label, "sigma4_over_sigma3": float(ratio),
                             "median_upgrade_conditioning": float(np.median([r["upgrade_conditioning"] for r in sel])),
                             "upgrade_collapse_fraction": float(np.mean([r["upgrade_failed"] for r in sel]))})
save_table(conditioning, NOTEBOOK, "conditioning", "σ4/σ3 of W (1 px noise), upgrade conditioning σ5/σ1 of eq. 16 "
           "and the fraction of collapsed upgrades, per family and method")
for c in conditioning:
    print(f"{c['family']:15s} {c['method']:12s} σ4/σ3 = {c['sigma4_over_sigma3']:.3f}  "
          f"σ5/σ1 = {c['median_upgrade_conditioning']:.1e}  collapsed {c['upgrade_collapse_fraction']:.0%}")

# %% [markdown]
# ## Summary
#
# The findings of this run, with its numbers:

# %%
def mean_e1(family, distorted, method):
    return next(r["mean_e1"] for r in summary if r["family"] == family and r["distortion"] == distorted
                and r["method"] == method)


for family in FAMILIES:
    for distorted in (False, True):
        aba, caba, ldu = (mean_e1(family, distorted, m) for m in ("ABA", "CABA", "CABA-LDU(2)"))
        verdict = "CABA <= ABA, as the paper says" if caba <= aba else "CABA > ABA, against the paper"
        if min(aba, caba) > 0.1:
            verdict += "; but both fail (e1 > 0.1), so the ordering carries no information"
        print(f"- {family}, {'with' if distorted else 'without'} distortion: mean e1 ABA {aba:.4f}, CABA {caba:.4f} "
              f"({verdict}); CABA-LDU(2) {ldu:.4f} ({'<=' if ldu <= caba else '>'} CABA).")
print("- With exact affine cameras ABA equals the factorization: the SVD is already the maximum-likelihood affine "
      "estimate for Gaussian noise, so only the prior (CABA) can remove noise.")
print(f"- Bundle adjustment of 4 x {N_POINTS} takes {bundle_s['CABA-LDU(2)'] * 1e3:.0f} ms for CABA-LDU(2) here, "
      f"against the paper's 55 s in Matlab.")
