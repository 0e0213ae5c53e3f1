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
# # 07 · A cohort through the batch: the curvature of a few hundred synthetic eyes
#
# **Question.** A study of retinal shape measures a cohort, not one eye. Over eyes drawn
# from published adult distributions (axial length, spherical, oblate and prolate posterior
# poles) and varied acquisitions (field separation, stereo baseline, tilt, image orientation,
# lens distortion, pixel noise, missed points), how well does the default method
# (persp-caba-ldu) agree with the true curvature, which share of the eyes does it flag as
# unreliable, and why? And does the estimate follow eye size as the truth does?
#
# The eyes come from `retinalib.synthetic.cohort`, a generator written from the data contract
# and the physical geometry, independently of the scenes the estimators were developed on
# (its docstring gives the distributions and their sources). They run through
# `retinalib.apps.batch`, the engine behind `retinalib batch`: Dask tasks of a few sets each on a
# LocalCluster of worker processes, one row per set in a Parquet / CSV table.
#
# **Figures:** `agreement.png`, `curvature_vs_axial_length.png`.
# **Tables:** `agreement.csv`, `reasons.csv`, `size_trend.csv`.

# %% [markdown]
# ## The equations
#
# **Curvature (eq. 23).** A chord of length $l$ on a sphere of radius $R$ subtends at the
# centre the angle
#
# $$ \theta = 2 \arcsin\frac{l}{2R} . $$
#
# The estimate $\hat\theta$ uses the reconstructed points' largest chord and fitted sphere;
# the truth $\theta$ the same points' true positions and their least-squares sphere (for a
# sphere eye exactly the globe's radius).
#
# **Agreement (Bland-Altman).** With the differences $d_i = \hat\theta_i - \theta_i$ over $n$
# eyes, the bias and the 95 % limits of agreement are
#
# $$ \bar d = \frac{1}{n}\sum_i d_i, \qquad \bar d \pm 1.96\, s_d, \qquad
#    s_d^2 = \frac{1}{n-1}\sum_i (d_i - \bar d)^2 . $$
#
# The method also states its own uncertainty, $\hat\theta \pm 1.96\,\sigma_{\hat\theta}$
# (propagated from the Jacobian at the solution); an honest interval holds the truth for about
# 95 % of the eyes.
#
# **Eye size.** The camera's projection centre is the eye's nodal point, about 7.3 mm
# behind the cornea, so $D \approx \mathrm{AL} - 7.3$ mm in front of the retina, and a field of
# half-angle $\alpha$ spans a chord $l \approx 2 D \tan\alpha$. On a sphere of radius
# $R = \mathrm{AL}/2$, eq. 23 then gives $\sin(\theta/2) = l / 2R = 2 D \tan\alpha / \mathrm{AL}$, that is
#
# $$ \sin\frac{\theta}{2} \approx \Big(2 - \frac{14.6\ \text{mm}}{\mathrm{AL}}\Big)\tan\alpha,
#    \qquad R_{\text{pole}} = \frac{a^2}{c} \ \text{(ellipsoid, semi-axes } a, c = \mathrm{AL}/2), $$
#
# so over the same field a longer eye shows a *larger* curvature angle, and more so when it is
# prolate ($c > a$: a pole more curved than a sphere of its length). The cohort's truth gives
# the slope; the estimate should have the same.
#
# **Batch speed.** $n$ sets of $t$ seconds on $w$ workers take about $n t / w + n\,o / w + T_0$:
# the engine's overhead $o$ per set and the cluster's start $T_0$ are what separate the batch
# from a $w$-fold speed-up.
#
# **Intuition: agreement, not correlation.** Estimates that correlate with the truth can still
# be off by a constant or by an error that grows with the value; Bland-Altman plots the
# difference against the mean so both show, and its limits say how far one eye's estimate may
# be from the truth.
#
# **Intuition: the unreliable share.** The trust checks flag a result when the data cannot
# support it (a solver that did not converge, competing minima, structure left in the
# residuals, an interval too wide). On a cohort the flag should catch the large errors and
# leave the rest: the agreement of the reliable eyes is then what a study may quote, and the
# share flagged is what it costs.

# %% tags=["parameters"]
SEED = 2026
N_EYES = 300
QUICK_EYES = 8
WORKERS = 2
METHOD = "persp-caba-ldu"
SPHERE_SHARE = 0.4
NOISE_PX_MAX = 1.0
N_SHAPE_EYES = 40
QUICK = False

# %%
import collections
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from retinalib.apps import batch
from retinalib.synthetic.cohort import CohortConfig, agreement, with_truth, write_cohort
from retinalib.viz.plotting import save_figure, save_table

NOTEBOOK = "07_cohort"
n_eyes = QUICK_EYES if QUICK else N_EYES
work = Path(tempfile.mkdtemp(prefix="retinalib-cohort-"))
config = CohortConfig(sphere_share=SPHERE_SHARE, noise_px_range=(0.2, NOISE_PX_MAX))
folders = write_cohort(work / "sets", n_eyes, seed=SEED, config=config)
print(f"{n_eyes} eyes written to {work / 'sets'} (seed {SEED})")

# %% [markdown]
# ## The batch
#
# `run_batch` starts a LocalCluster of `WORKERS` worker processes (one thread each, one numba
# thread each), sends the sets in tasks of up to 8 (the largest first, single sets last: a task
# costs the scheduler a few milliseconds), journals each row as its set completes and writes
# `results.parquet` and `results.csv`. The same call with `scheduler="tcp://..."` runs on a
# cluster; `retinalib batch SETS_DIR --out RESULTS_DIR` is the command.

# %%
summary = batch.run_batch(work / "sets", work / "results", method=METHOD, n_workers=WORKERS, dashboard=False)
rows = with_truth(work / "sets", batch.read_table(work / "results"))
print(f"{summary.n_sets} sets in {summary.wall_s:.1f} s ({summary.n_sets / summary.wall_s:.1f} sets/s, the cluster's "
      f"start included): {summary.n_failed} failed, {summary.n_unreliable} unreliable")
save_table([{"eyes": n_eyes, "workers": WORKERS, "wall_s": summary.wall_s, "sets_per_s": n_eyes / summary.wall_s,
             "mean_set_runtime_s": float(np.mean([r["runtime_s"] for r in rows if r["runtime_s"] is not None]))}],
           NOTEBOOK, "batch_timing", "Wall time of the cohort's batch (the cluster's start included)",
           section="benchmarks")

# %% [markdown]
# ## Estimated against true curvature
#
# Left: each eye's estimate against its truth, reliable and flagged eyes apart, with the
# method's 95 % intervals. Right: Bland-Altman, the difference against the mean, with the
# bias and the limits of agreement of the reliable eyes.

# %%
ok = [r for r in rows if r["status"] == "ok"]
good = [r for r in ok if r["reliable"]]
flagged = [r for r in ok if not r["reliable"]]
pick = lambda subset, key: np.array([r[key] for r in subset], float)
stats = {name: agreement(pick(s, "curvature_deg"), pick(s, "true_curvature_deg"))
         for name, s in (("reliable", good), ("all results", ok)) if len(s) >= 2}
covered = lambda s: float(np.mean([r["curvature_lo95_deg"] <= r["true_curvature_deg"] <= r["curvature_hi95_deg"]
                                   for r in s])) if s else float("nan")
table = [{"eyes": name, **st, "interval_coverage": covered(good if name == "reliable" else ok)}
         for name, st in stats.items()]
save_table(table, NOTEBOOK, "agreement", f"Bland-Altman agreement of {METHOD} with the true curvature (deg) and the "
           "share of true values inside the method's 95 % interval")
for row in table:
    print(f"{row['eyes']}: n = {row['n']}, bias {row['bias']:+.2f} deg, SD {row['sd']:.2f} deg, limits of agreement "
          f"{row['lower_limit']:+.2f} .. {row['upper_limit']:+.2f} deg, median |error| {row['median_abs']:.2f} deg; "
          f"95 % interval holds the truth for {row['interval_coverage']:.0%}")

# %%
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5))
for subset, colour, label in ((good, "C0", "reliable"), (flagged, "C3", "flagged unreliable")):
    if subset:
        t, e = pick(subset, "true_curvature_deg"), pick(subset, "curvature_deg")
        err = np.abs(np.array([[r["curvature_lo95_deg"], r["curvature_hi95_deg"]] for r in subset], float).T - e)
        ax1.errorbar(t, e, yerr=np.nan_to_num(err), fmt="o", ms=3, color=colour, alpha=0.6, label=label)
        ax2.plot((t + e) / 2, e - t, "o", ms=3, color=colour, alpha=0.6, label=label)
lims = [min(pick(ok, "true_curvature_deg")) - 3, max(pick(ok, "true_curvature_deg")) + 3]
ax1.plot(lims, lims, "k--", lw=1)
ax1.set(xlabel="true curvature (deg)", ylabel="estimated curvature (deg)", title="estimate against truth")
if "reliable" in stats:
    for value, style, name in ((stats["reliable"]["bias"], "-", "bias (reliable eyes)"),
                               (stats["reliable"]["lower_limit"], ":", "95 % limits of agreement"),
                               (stats["reliable"]["upper_limit"], ":", None)):
        ax2.axhline(value, color="C0", ls=style, lw=1, label=name)
    ax2.set(xlim=lims, ylim=(stats["reliable"]["lower_limit"] * 3, stats["reliable"]["upper_limit"] * 3))
ax2.set(xlabel="mean of estimate and truth (deg)", ylabel="estimate - truth (deg)", title="Bland-Altman")
ax1.legend()
ax2.legend(fontsize=8)
save_figure(fig, NOTEBOOK, "agreement", f"{METHOD} on {n_eyes} synthetic eyes: estimate against truth with 95 % "
            "intervals, and Bland-Altman with the reliable eyes' bias and limits (flagged eyes off the scale are cut)",
            data=[{k: r[k] for k in ("set_id", "true_curvature_deg", "curvature_deg", "curvature_sigma_deg", "reliable")}
                  for r in ok])

# %% [markdown]
# ## Why eyes fail or are flagged
#
# A failed set is a row with its error; a flagged one keeps its result with `reliable` false
# and its warnings. Each is counted under the short reason of `retinalib.apps.batch.reasons`, and
# the flagged eyes' errors show whether the flag caught the wrong answers.

# %%
counts = collections.Counter(why for r in rows for why in batch.reasons(r))
reasons_table = [{"reason": why, "eyes": n, "share": n / n_eyes} for why, n in counts.most_common()]
save_table(reasons_table or [{"reason": "none", "eyes": 0, "share": 0.0}], NOTEBOOK, "reasons",
           "Why eyes failed (an error row) or were flagged unreliable, by short reason (an eye may have several)")
print(f"failed: {summary.n_failed} of {n_eyes} ({summary.n_failed / n_eyes:.1%}); flagged: {len(flagged)} "
      f"({len(flagged) / n_eyes:.1%})")
for row in reasons_table:
    print(f"  {row['reason']}: {row['eyes']}")
if flagged:
    print(f"|error| of the flagged eyes: median {np.median(np.abs(pick(flagged, 'curvature_deg') - pick(flagged, 'true_curvature_deg'))):.1f} deg"
          f" (reliable eyes: {stats['reliable']['median_abs']:.2f} deg)" if "reliable" in stats else "")

# %% [markdown]
# ## Curvature against eye size
#
# The truth changes with axial length as the equations above say (the nodal point sits
# relatively farther from the globe centre in a longer eye, and long eyes are prolate); a
# least-squares line through the estimates of the reliable eyes should have the truth's slope.

# %%
al = pick(good, "axial_length_mm")
slope = lambda y: float(np.polyfit(al, y, 1)[0]) if len(good) >= 3 else float("nan")
trend = [{"quantity": "true curvature", "slope_deg_per_mm": slope(pick(good, "true_curvature_deg"))},
         {"quantity": "estimated curvature", "slope_deg_per_mm": slope(pick(good, "curvature_deg"))}]
save_table(trend, NOTEBOOK, "size_trend", "Slope of the curvature against axial length over the reliable eyes "
           "(least squares), truth and estimate")
fig, ax = plt.subplots(figsize=(7, 5))
for shape, marker in (("sphere", "o"), ("oblate", "s"), ("prolate", "^")):
    sub = [r for r in good if r["shape"] == shape]
    ax.plot(pick(sub, "axial_length_mm"), pick(sub, "curvature_deg"), marker, ms=4, alpha=0.6, label=f"{shape}, estimate")
ax.plot(al, pick(good, "true_curvature_deg"), "k.", ms=2, label="truth")
if len(good) >= 3:  # the least-squares lines whose slopes the table gives
    span = np.array([min(al), max(al)])
    for key, row, style in (("true_curvature_deg", trend[0], "k--"), ("curvature_deg", trend[1], "C3-")):
        fit = np.polyfit(al, pick(good, key), 1)
        ax.plot(span, np.polyval(fit, span), style, lw=1.5,
                label=f"{row['quantity']}: {row['slope_deg_per_mm']:+.2f} deg/mm")
ax.set(xlabel="axial length (mm)", ylabel="curvature over the largest chord (deg)")
ax.legend(fontsize=8)
save_figure(fig, NOTEBOOK, "curvature_vs_axial_length", "Estimated curvature of the reliable eyes against axial "
            "length, by posterior pole shape, with the truth", data=[{k: r[k] for k in ("set_id", "axial_length_mm",
            "shape", "curvature_deg", "true_curvature_deg")} for r in good])
for row in trend:
    print(f"{row['quantity']}: {row['slope_deg_per_mm']:+.2f} deg per mm of axial length")

# %% [markdown]
# ## Retinal shape beyond the sphere: asphericity against axial length
#
# Myopia research describes the retina as a conicoid of revolution, $x^2 + y^2 + (1+Q) z^2 = 2Rz$
# (vertex radius $R$, asphericity $Q$: 0 a sphere, $> 0$ oblate, $< 0$ prolate). Atchison et al.
# (2005) report emmetropic retinas oblate, becoming less oblate or prolate as myopic eyes
# elongate; the cohort's generator follows that trend (dashed). `result.json` reports the fitted
# conicoid (`retinal_shape`) only for methods without a sphere prior, since the prior pulls every
# point onto one sphere; so here each of the first `N_SHAPE_EYES` eyes is reconstructed with
# `persp`. The intervals drawn are the ones `result.json` states: the hull of the profile-likelihood
# interval (Q refitted with the rest free, so it follows the valley of near-spheres where the
# fit's axis is barely determined; lopsided, or open on one side) and the linearised one, both
# widened by what the reconstruction's covariance of its points adds. Where the fitted vertex lies
# off the points' cap, Q describes the surface where no point is, and no interval is stated (open at
# both ends; drawn grey, without a bar, as are the intervals the points leave open on both sides). On the tests' simulated retinas the stated interval
# covers the truth in 96 % of seeds (`tests/test_conicoid.py`); whether it does on this cohort's
# eyes, whose generator was written separately, is what the printed share says.

# %%
from retinalib.evaluation.studies import asphericity_rows

shape_rows = asphericity_rows(sorted((work / "sets").glob("eye_*"))[: 6 if QUICK else N_SHAPE_EYES])
save_table(shape_rows, NOTEBOOK, "asphericity", "Conicoid asphericity Q per eye: the truth (Q = a²/c² - 1 of the "
           "generator's ellipsoid of revolution), persp's estimate, its linearised sigma and its stated (profile) 95 % "
           "interval q_low .. q_high (too narrow: see the text), the "
           "model BIC chose, whether the fitted vertex lies on the points' cap, and the error of a refused set")
estimated = [r for r in shape_rows if r["q"] is not None]
bounded = [r for r in estimated if np.isfinite([r["q_low"], r["q_high"]]).any()]
unbounded = [r for r in estimated if r not in bounded]
axial = np.linspace(21.0, 27.0, 50)
fig, ax = plt.subplots(figsize=(7, 5))
ax.plot(axial, ((11.9 + 0.3 * (axial - 23.5)) / (axial / 2)) ** 2 - 1, "k--",
        label="generator's trend (a = 11.9 + 0.3 (AL - 23.5) mm, c = AL / 2)")
ax.plot([r["axial_length_mm"] for r in shape_rows], [r["true_q"] for r in shape_rows], "k.", label="true Q")
reach = 5.0  # an interval open on one side is drawn this far
ax.errorbar([r["axial_length_mm"] for r in bounded], [r["q"] for r in bounded],
            yerr=[[min(r["q"] - r["q_low"], reach) for r in bounded],
                  [min(r["q_high"] - r["q"], reach) for r in bounded]],
            fmt="o", color="tab:blue", alpha=0.6, ms=4, label="persp's estimate, stated 95 % interval")
ax.plot([r["axial_length_mm"] for r in unbounded], [r["q"] for r in unbounded], "o", color="0.6", ms=4,
        label="persp's estimate, no finite end (vertex off the cap, or Q unbounded)")
ax.axhline(0.0, color="0.6", lw=0.8)
ax.set(xlabel="axial length (mm)", ylabel="asphericity Q (> 0 oblate, < 0 prolate)",
       title="Retinal asphericity against axial length")
ax.legend(fontsize=8)
save_figure(fig, NOTEBOOK, "asphericity_vs_axial_length", "Conicoid asphericity Q against axial length: the "
            "cohort's truth and trend, and persp's estimates with their stated 95 % intervals (grey: no finite end, "
            "the fitted vertex off the points' cap or Q unbounded on both sides)", data=shape_rows)
errors = np.array([r["q"] - r["true_q"] for r in estimated])


def holds(rows):
    return np.mean([r["q_low"] <= r["true_q"] <= r["q_high"] for r in rows]) if rows else float("nan")


print(f"{len(estimated)} of {len(shape_rows)} eyes give a Q: error {np.mean(errors):+.2f} ± {np.std(errors):.2f} "
      f"(mean ± SD); the stated 95 % interval holds the truth for {holds(estimated):.0%} "
      f"({len(unbounded)} with no finite end: {sum(not r['vertex_in_cap'] for r in unbounded)} with the vertex off "
      f"the cap, the others unbounded by the points on both sides; of the {len(bounded)} others {holds(bounded):.0%}); "
      f"reported as a conicoid: {sum(r['model'] == 'conicoid' for r in estimated)}, undetermined (the conicoid won "
      f"by BIC with an absurd Q or its vertex off the cap): {sum(r['model'] == 'undetermined' for r in estimated)}")

# %% [markdown]
# **What this shows.** Four ETDRS views do not determine a retina's asphericity: on these
# near-spherical eyes (true |Q| below 0.1) persp's Q scatters over several units, because the
# relief's error and the unmodelled distortion of these eyes enter it. For many eyes the fitted
# vertex lies off the cap and no interval is stated; the finite intervals are wide where the points
# do not pin the shape down, and still miss the truth for about one eye in four (the printed share;
# 95 % is what a calibrated interval would give, and what the tests' own simulated retinas nearly
# get). `result.json` therefore calls a conicoid that wins by BIC with an implausible Q, or a vertex
# off the cap, "undetermined", and marks every Q interval as not calibrated. The trend
# Atchison et al. report cannot be read from such estimates; it needs more views, a wider field,
# or a measurement of the relief (e.g. the axial length) from elsewhere.

# %% [markdown]
# ## Summary
#
# The numbers above are this run's; the cohort is reproducible from `SEED`. Within the main
# job's minute on two cores the batch runs `N_EYES` eyes (the "a few hundred"); the
# per-set cost and the engine's overhead are in `reports/benchmarks/batch.json`.

# %%
print(f"- {n_eyes} eyes, {summary.n_failed} failed and {len(flagged)} flagged unreliable.")
if "reliable" in stats:
    s = stats["reliable"]
    print(f"- Reliable eyes: bias {s['bias']:+.2f} deg, limits of agreement {s['lower_limit']:+.2f} .. "
          f"{s['upper_limit']:+.2f} deg; their 95 % intervals hold the truth for {table[0]['interval_coverage']:.0%}.")
print(f"- Slope against axial length: truth {trend[0]['slope_deg_per_mm']:+.2f}, estimate "
      f"{trend[1]['slope_deg_per_mm']:+.2f} deg/mm.")

# %% [markdown]
# ## Try it yourself
#
# 1. Set `NOISE_PX_MAX = 3.0`. Noisier bifurcation positions: do the stated intervals and the
#    limits of agreement (`agreement`) widen together, or does one widen more than the other?
#    Watch whether the interval coverage stays near 95 % and whether more eyes are flagged.
#    If the stated σ comes from the residuals of each eye's own fit, should it follow the
#    noise, and what would it mean if the coverage fell?
# 2. Set `SPHERE_SHARE = 1.0`: every eye a sphere, so the sphere prior of persp-caba-ldu is
#    exact. Does the bias change, or is it the noise and not the shape that limits agreement?
# 3. Set `METHOD = "persp"` (no sphere prior, no distortion update) and compare the share
#    flagged and its reasons: which checks does the prior keep quiet, and at what cost in
#    accuracy on the distorted eyes?
