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
# # 03 · Which lens-distortion model? (table II)
#
# **Question.** The paper compares five CABA-LDU distortion models (table I) by the surface
# approximation error e2 (eq. 22) over six image sets and finds that every LDU model beats
# plain CABA, that the tangential models help little, and that the low-order radial LDU(2)
# is best. Does model selection by e2 pick the right model when we know the true distortion?
#
# e2 rewards the most spherical reconstruction whatever the number of parameters, so we add
# a criterion the paper lacks: the Bayesian information criterion (BIC) of the reprojection
# residuals, which charges every extra coefficient. It is the same score the pipeline's
# `distortion_model="auto"` uses (`retinalib.curvature.model_selection.model_bic`); the fits are
# `retinalib.curvature.affine_route.compare_distortion_models`.
#
# **Tables made here:** `table2_e2.csv` (e2 per set and model, table II layout),
# `table2_bic.csv`, `table2_e2_as_written.csv` (eq. 22 as the paper writes it), `selection.csv`
# (the model each criterion picks against the truth).
# **Figure:** `e2_by_model.png`.

# %% [markdown]
# ## The equations
#
# **Lens distortion (eq. 13-14).** An image point $x$ (px) is first normalised,
# $u = (x - c)/s$, with $c$ the image centre and $s$ a length in px (here the focal length,
# OpenCV's convention). With $r^2 = u_1^2 + u_2^2$ the distorted point is
#
# $$
# \begin{pmatrix} u_{d,1} \\ u_{d,2} \end{pmatrix}
# = \left(1 + k_{c1} r^2 + k_{c2} r^4 + k_{c3} r^6\right) \begin{pmatrix} u_1 \\ u_2 \end{pmatrix}
# + \begin{pmatrix} 2 k_{c4} u_1 u_2 + k_{c5} (r^2 + 2 u_1^2) \\
#                   k_{c4} (r^2 + 2 u_2^2) + 2 k_{c5} u_1 u_2 \end{pmatrix},
# \qquad x_d = c + s\, u_d .
# $$
#
# $k_{c1}, k_{c2}, k_{c3}$ are radial (they move a point along the ray from the centre),
# $k_{c4}, k_{c5}$ tangential (a decentred lens). The paper's synthetic distortion (fig. 7b, 8)
# is $k = [0.03, -0.08, 0.02, 0.01, -0.02]$.
#
# **The five models of table I.** CABA-LDU estimates only the coefficients its model frees; the
# others stay 0. Our copy of table I is partly unreadable; the reading used here (see
# `retinalib.geometry.distortion`) is
#
# $$
# \text{LDU(1)}: \{k_{c1}, k_{c2}, k_{c3}\}, \quad \text{LDU(2)}: \{k_{c1}\}, \quad
# \text{LDU(3)}: \{k_{c4}, k_{c5}\}, \quad \text{LDU(4)}: \{k_{c4}\}, \quad
# \text{LDU(5)}: \{k_{c1}, \dots, k_{c5}\},
# $$
#
# so LDU(1) is full radial, LDU(2) low-order radial, LDU(3) and LDU(4) tangential and LDU(5)
# everything; plain CABA is the model with no coefficient.
#
# **Surface approximation error (the project's form of eq. 22).** With the sphere (centre $\hat c$, radius $\hat R$)
# fitted to the $n$ reconstructed points $\hat X_j$ by the linear method of eq. 17-20,
#
# $$
# e_2 = \frac{1}{\hat R} \sqrt{\frac{1}{n} \sum_{j=1}^{n} \left( \lVert \hat X_j - \hat c \rVert - \hat R \right)^2 } ,
# $$
#
# the RMS distance of the points to their own sphere relative to its radius (dimensionless,
# because an affine reconstruction has no absolute scale).
#
# **BIC (not in the paper).** For a model with $p$ free distortion coefficients,
#
# $$
# \mathrm{BIC} = N \ln \frac{\mathrm{RSS}}{N} + p \ln N, \qquad
# \mathrm{RSS} = \sum_{i=1}^{v} \sum_{j=1}^{n} \lVert x_{ij} - \hat x_{ij} \rVert^2 ,
# $$
#
# where $x_{ij}$ is point $j$ observed in view $i$ (px), $\hat x_{ij}$ its reprojection by the
# fitted cameras, points and distortion, $v$ the number of views and $N = 2 v n$ the number of
# image coordinates. The cameras and points are common to every model, so their parameter
# count is the same for all and dropped; $p$ = 0 for CABA. (The code floors RSS at
# $10^{-30} N$ so that exact data keep a finite logarithm.) Lower is better.

# %% [markdown]
# **Intuition: the distortion update (CABA-LDU).** An affine camera maps the retina to the
# image by a straight-line (linear) map; lens distortion bends straight lines, so an affine
# model alone either misfits the images or bends the reconstruction instead. Freeing a few
# distortion coefficients lets the bundle adjustment straighten the images first. It helps
# when the freed coefficients describe the real distortion; it fails (it cannot help, or it
# absorbs something else, e.g. perspective, see notebook 02) when they do not.
#
# **Intuition: selection by e2.** The paper keeps the model whose reconstruction lies closest to
# a sphere. A model with more coefficients contains the smaller ones, so it fits the images at
# least as well, also by fitting noise, and its surface comes out about as spherical or, by
# chance, more so. e2 has no charge for a coefficient: it can say which model fits best, never
# that a coefficient was not needed, and between models that all contain the truth it picks
# almost at random.
#
# **Intuition: selection by BIC.** BIC asks how well the model predicts the images
# ($N \ln(\mathrm{RSS}/N)$) and adds $\ln N$ for each coefficient (printed below).
# A needed coefficient lowers the residual term by far more than that; a superfluous one only
# fits noise, which lowers it by about one unit on average (a chi-squared variable with one
# degree of freedom), so it costs more than it gains and the smallest model containing the
# truth wins. It fails when a real but tiny coefficient lowers the residuals by less than its
# charge: then BIC keeps the smaller model (exercise 1).

# %% tags=["parameters"]
SEED = 0
N_TRIALS = 5
N_POINTS = 300
NOISE_PX = 0.5
ARC_DEG = 90.0
QUICK = False

# %%
import dataclasses

import matplotlib.pyplot as plt
import numpy as np
from tqdm.auto import tqdm

from retinalib.curvature.affine_route import compare_distortion_models
from retinalib.evaluation.evidence import PairedComparison
from retinalib.evaluation.selection_studies import mean_table
from retinalib.geometry.distortion import DISTORTION_MODELS, PAPER_DISTORTION_K
from retinalib.synthetic.scene import SceneConfig, make_scene
from retinalib.viz.plotting import save_figure, save_table

NOTEBOOK = "03_distortion_model_selection"
n_trials = 1 if QUICK else N_TRIALS
TRUE_DISTORTION = {
    "none": (0.0, 0.0, 0.0, 0.0, 0.0),
    "low-order radial": (-0.2, 0.0, 0.0, 0.0, 0.0),
    "full radial": (-0.2, 0.15, -0.1, 0.0, 0.0),
    "tangential": (0.0, 0.0, 0.0, 0.01, -0.01),
    "paper k": PAPER_DISTORTION_K,
}
# the model that contains the truth with the fewest coefficients
TRUE_MODEL = {"none": "CABA", "low-order radial": "LDU(2)", "full radial": "LDU(1)", "tangential": "LDU(3)",
              "paper k": "LDU(5)"}
labels = ["CABA"] + [f"LDU({m})" for m in sorted(DISTORTION_MODELS)]  # CABA, and CABA-LDU with each model
base = SceneConfig(arc_deg=ARC_DEG, n_points=N_POINTS, noise_px=NOISE_PX, camera_model="affine")
print(f"{len(TRUE_DISTORTION)} sets x {n_trials} trials x {len(labels)} models; exact affine cameras, "
      f"{ARC_DEG:.0f}° cap, {N_POINTS} points, noise σ = {NOISE_PX} px")

# %% [markdown]
# The sets use exact affine (weak-perspective) cameras so that the only thing the models
# can disagree about is the distortion; notebook 02 shows that under perspective the LDU
# update also absorbs perspective effects, which would confound the comparison.

# %%
records = []
for set_name, k in tqdm(TRUE_DISTORTION.items(), desc="sets"):
    for trial in range(n_trials):
        scene = make_scene(dataclasses.replace(base, distortion_k=k), SEED + trial)
        records += [{"set": set_name, "trial": trial, **row} for row in compare_distortion_models(
            scene.observations_px, base.image_size_px, distortion_scale_px=base.distortion_scale_px)]
n_obs = scene.observations_px.size
print(f"N = {n_obs} image coordinates per set: each extra coefficient costs ln N = {np.log(n_obs):.1f} in BIC")

# %% [markdown]
# ## Table II: e2 per set and model
#
# Mean over trials; the smallest e2 of each row is the model the paper's criterion selects.

# %%
e2_table = mean_table(records, "set", "model", "e2", rows=TRUE_DISTORTION, columns=labels)
bic_table = mean_table(records, "set", "model", "bic", rows=TRUE_DISTORTION, columns=labels)
save_table(e2_table, NOTEBOOK, "table2_e2", "Table II layout: mean surface approximation error e2 per true distortion "
           "(rows) and CABA / CABA-LDU model (columns)")
save_table(bic_table, NOTEBOOK, "table2_bic", "Mean BIC of the reprojection residuals per set and model "
           "(lower is better)")
print("e2".ljust(18) + "".join(f"{m:>10s}" for m in labels))
for row in e2_table:
    print(row["set"].ljust(18) + "".join(f"{row[m]:10.2e}" for m in labels))
print("\nBIC".ljust(19) + "".join(f"{m:>10s}" for m in labels))
for row in bic_table:
    print(row["set"].ljust(18) + "".join(f"{row[m]:10.0f}" for m in labels))

# %% [markdown]
# ### Do the tangential models help? Paired, per set
#
# The paper finds that the tangential models LDU(3) and LDU(4) "help little". Per set, each
# trial's e2 of LDU(3) and LDU(4) is compared with CABA's on the same scene: the paired
# difference of log10 e2 (negative: the tangential model fits better) with its standard error.
# A tangential model cannot express a radial distortion, so on the radial sets the answer is
# known before running; the sets with tangential terms are the test.

# %%
tangential = []
for set_name in TRUE_DISTORTION:
    by_model = {m: {r["trial"]: np.log10(r["e2"]) for r in records if r["set"] == set_name and r["model"] == m}
                for m in ("CABA", "LDU(3)", "LDU(4)")}
    trials = sorted(by_model["CABA"])
    for model in ("LDU(3)", "LDU(4)"):
        comp = PairedComparison.of([by_model[model][t] for t in trials], [by_model["CABA"][t] for t in trials])
        tangential.append({"set": set_name, "model": model,
                           "tangential_terms": bool(np.any(np.asarray(TRUE_DISTORTION[set_name])[3:] != 0.0)),
                           **comp.row()})
save_table(tangential, NOTEBOOK, "tangential_paired", "LDU(3) and LDU(4) against CABA, paired over the trials of each "
           "set: n, mean difference of log10 e2 (model - CABA; negative: the tangential model fits better) with its "
           "standard error, trials where the model is lower, and the verdict on 'model below CABA' (beyond 2 SE)")
for r in tangential:
    print(f"{r['set']:18s} {r['model']}: log10 e2 - CABA's = {r['mean_difference']:+.2f} ± {r['standard_error']:.2f} "
          f"({r['verdict']} that it fits better)")

# %% [markdown]
# ### Eq. 22 as the paper writes it
#
# The paper's eq. 22 is the sum over the points of $M_j^T Q M_j$, with $Q$ the fitted sphere's
# 4 x 4 matrix: each term is $|X_j - c|^2 - R^2 = (d_j - R)(d_j + R)$. Written so it is signed
# (points inside and outside the sphere cancel), a sum (it grows with the number of points) and
# in squared lengths (it changes with the reconstruction's scale, which an affine reconstruction
# leaves free). The e2 above is the project's form: the RMS of $d_j - R$ over $R$. Here both run
# side by side; "selects" takes the smallest magnitude of the written sum.

# %%
e2w_table = mean_table(records, "set", "model", "e2_as_written", rows=TRUE_DISTORTION, columns=labels)
save_table(e2w_table, NOTEBOOK, "table2_e2_as_written", "Table II layout with eq. 22 as the paper writes it: the mean "
           "over trials of the sum of M^T Q M (signed, squared length units of each reconstruction's own scale), per "
           "true distortion (rows) and model (columns)")
print("eq. 22 as written".ljust(18) + "".join(f"{m:>10s}" for m in labels))
for row in e2w_table:
    print(row["set"].ljust(18) + "".join(f"{row[m]:10.2e}" for m in labels))

# %%
selection = []
for e2_row, bic_row, e2w_row in zip(e2_table, bic_table, e2w_table):
    by_e2 = min(labels, key=lambda m: e2_row[m])
    by_bic = min(labels, key=lambda m: bic_row[m])
    by_e2w = min(labels, key=lambda m: abs(e2w_row[m]))
    selection.append({"set": e2_row["set"], "true_model": TRUE_MODEL[e2_row["set"]], "selected_by_e2": by_e2,
                      "selected_by_bic": by_bic, "e2_right": by_e2 == TRUE_MODEL[e2_row["set"]],
                      "bic_right": by_bic == TRUE_MODEL[e2_row["set"]],
                      "all_ldu_beat_caba_e2": all(e2_row[m] < e2_row["CABA"] for m in labels[1:]),
                      "selected_by_e2_as_written": by_e2w, "e2_as_written_right": by_e2w == TRUE_MODEL[e2_row["set"]]})
save_table(selection, NOTEBOOK, "selection", "Model selected by e2 (the paper's criterion, in the project's form), by "
           "BIC and by eq. 22 as written (smallest magnitude), against the smallest model containing the true "
           "distortion")
for s in selection:
    print(f"{s['set']:18s} truth {s['true_model']:7s} e2 picks {s['selected_by_e2']:7s} "
          f"BIC picks {s['selected_by_bic']:7s} eq. 22 as written picks {s['selected_by_e2_as_written']}")

# %%
E2_FLOOR = 1e-6  # below this a reconstruction is exact for a lecture's purpose; drawn at the floor
fig, ax = plt.subplots(figsize=(10, 4.5))
width = 0.8 / len(labels)
for i, m in enumerate(labels):
    ax.bar(np.arange(len(e2_table)) + i * width, [max(row[m], E2_FLOOR) for row in e2_table], width,
           label="CABA (no distortion)" if m == "CABA" else f"CABA-{m}")
ax.set_xticks(np.arange(len(e2_table)) + 0.4 - width / 2, [row["set"] for row in e2_table])
ax.set_yscale("log")
ax.set_ylim(bottom=E2_FLOOR / 3)  # floored bars stay visible as stubs up to the dotted line
ax.axhline(E2_FLOOR, color="0.4", ls=":", lw=1)
ax.set_xlabel("true distortion of the synthetic set")
ax.set_ylabel("e2 = RMS distance to sphere / radius")
ax.set_title(f"Surface error e2 of each distortion model (noise σ = {NOISE_PX} px)")
ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9, title="model")
ax.grid(axis="y", alpha=0.3)
save_figure(fig, NOTEBOOK, "e2_by_model", f"Surface approximation error e2 (eq. 22, log scale, mean over {n_trials} "
            f"trial{'s' * (n_trials != 1)}) per true distortion and CABA / CABA-LDU model; values below "
            f"{E2_FLOOR:g} (exact recoveries) are drawn at that floor (dotted line)", data=e2_table)

# %% [markdown]
# ## Summary

# %%
paper = next(s for s in selection if s["set"] == "paper k")
n_e2 = sum(s["e2_right"] for s in selection)
n_bic = sum(s["bic_right"] for s in selection)
print(f"- e2 picks the smallest true model in {n_e2} of {len(selection)} sets, BIC in {n_bic} of {len(selection)}.")
print(f"- With the paper's k, e2 selects {paper['selected_by_e2']} (paper: LDU(2) best on its real sets); "
      f"BIC selects {paper['selected_by_bic']}.")
print(f"- Every LDU model beats CABA by e2 in {sum(s['all_ldu_beat_caba_e2'] for s in selection)} of {len(selection)} "
      "sets (paper: in all its sets).")

# %% [markdown]
# e2 never charges for parameters, so a larger model can only tie or win by fitting noise; BIC
# separates 'needs the coefficient' from 'can use it'.

# %% [markdown]
# ## Try it yourself
#
# 1. Set `NOISE_PX` to 2.0. The tangential set's coefficients (0.01) now move the points by
#    less than the noise can reveal: BIC keeps plain CABA there, a smaller model than the truth
#    (it keeps only what the data can support), while on the paper's k, with its larger radial
#    terms, it still finds LDU(5). e2, on the other hand, picks the same model on all five sets
#    as at 0.5 px: it follows the shape, not the noise.
# 2. Set `NOISE_PX` to 0.0. Every model that contains the true distortion now recovers it
#    exactly, so its e2 is drawn at the 1e-6 floor and its reprojection residuals, and so its
#    BIC, are rounding error. Which model does each criterion pick now (the `selection` table
#    and its printout), and does it still pick the smallest true model? Ask yourself what a
#    comparison of rounding errors between exact models can mean, and whether the same picks
#    would come out on another machine. Selection by residuals needs noise to mean anything.
# 3. Set `N_POINTS` to 60. With a fifth of the points neither criterion gets worse: BIC stays
#    right on all five sets, and e2 misses the same two sets as at 300 points, "none" and
#    "low-order radial": its misses come from its blindness to the number of coefficients, not
#    from a lack of points.
#
# (The predictions above are checked by `tests/test_exercises.py`.)
