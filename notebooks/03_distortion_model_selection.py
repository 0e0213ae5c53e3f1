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
# # 03 · Which lens-distortion model? (table II)
#
# **Question.** The paper compares five CABA-LDU distortion models (table I) by the surface
# approximation error e2 (eq. 22) over six image sets and finds that every LDU model beats
# plain CABA, that the tangential models help little, and that the low-order radial LDU(2)
# is best. Does model selection by e2 pick the right model when we know the true distortion?
#
# Table I reading used here (our copy is partly unreadable; see `retinalib.sfm.distortion`):
# LDU(1) = kc1..kc3, LDU(2) = kc1, LDU(3) = kc4, kc5, LDU(4) = kc4, LDU(5) = all five.
#
# e2 rewards the most spherical reconstruction whatever the number of parameters, so we add
# a criterion the paper lacks: the Bayesian information criterion of the reprojection
# residuals, BIC = N ln(RSS / N) + p ln N, which charges every extra coefficient.
#
# **Tables made here:** `table2_e2.csv` (e2 per set and model, table II layout),
# `table2_bic.csv`, `selection.csv` (the model each criterion picks against the truth).
# **Figure:** `e2_by_model.png`.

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

from retinalib.pipeline import reconstruct_curvature
from retinalib.plotting import save_figure, save_table
from retinalib.sfm.distortion import DISTORTION_MODELS, PAPER_DISTORTION_K
from retinalib.synthetic.scene import SceneConfig, make_scene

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
MODELS = [("CABA", "caba", None)] + [(f"LDU({m})", "caba-ldu", m) for m in sorted(DISTORTION_MODELS)]
base = SceneConfig(arc_deg=ARC_DEG, n_points=N_POINTS, noise_px=NOISE_PX, camera_model="affine")
print(f"{len(TRUE_DISTORTION)} sets x {n_trials} trials x {len(MODELS)} models; exact affine cameras, "
      f"{ARC_DEG:.0f}° cap, noise {NOISE_PX} px")

# %% [markdown]
# The sets use exact affine (weak-perspective) cameras so that the only thing the models
# can disagree about is the distortion; notebook 02 shows that under perspective the LDU
# update also absorbs perspective effects, which would confound the comparison.

# %%
def bic(result, n_obs):
    """BIC of the reprojection residuals; the parameter count differs between models only by |k|."""
    rss = result.bundle.reprojection_rms_px ** 2 * n_obs
    n_k = 0 if result.distortion_model is None else len(DISTORTION_MODELS[result.distortion_model])
    return n_obs * np.log(rss / n_obs) + n_k * np.log(n_obs)


records = []
for set_name, k in tqdm(TRUE_DISTORTION.items(), desc="sets"):
    for trial in range(n_trials):
        scene = make_scene(dataclasses.replace(base, distortion_k=k), SEED + trial)
        n_obs = scene.observations_px.size
        for label, method, model in MODELS:
            res = reconstruct_curvature(scene.observations_px, base.image_size_px, method=method,
                                        distortion_model=model, distortion_scale_px=base.focal_px, strict=False)
            records.append({"set": set_name, "trial": trial, "model": label, "e2": res.surface_error,
                            "bic": bic(res, n_obs), "reprojection_rms_px": res.bundle.reprojection_rms_px,
                            "k": res.distortion_k.tolist()})

# %% [markdown]
# ## Table II: e2 per set and model
#
# Mean over trials; the smallest e2 of each row is the model the paper's criterion selects.

# %%
def table(key):
    rows = []
    for set_name in TRUE_DISTORTION:
        row = {"set": set_name}
        for label, _, _ in MODELS:
            row[label] = float(np.mean([r[key] for r in records if r["set"] == set_name and r["model"] == label]))
        rows.append(row)
    return rows


e2_table, bic_table = table("e2"), table("bic")
save_table(e2_table, NOTEBOOK, "table2_e2", "Table II layout: mean surface approximation error e2 per true distortion "
           "(rows) and CABA / CABA-LDU model (columns)")
save_table(bic_table, NOTEBOOK, "table2_bic", "Mean BIC of the reprojection residuals per set and model (lower is better)")
labels = [m[0] for m in MODELS]
print("set".ljust(18) + "".join(f"{m:>10s}" for m in labels))
for row in e2_table:
    print(row["set"].ljust(18) + "".join(f"{row[m]:10.2e}" for m in labels))

# %%
selection = []
for e2_row, bic_row in zip(e2_table, bic_table):
    by_e2 = min(labels, key=lambda m: e2_row[m])
    by_bic = min(labels, key=lambda m: bic_row[m])
    selection.append({"set": e2_row["set"], "true_model": TRUE_MODEL[e2_row["set"]], "selected_by_e2": by_e2,
                      "selected_by_bic": by_bic, "e2_right": by_e2 == TRUE_MODEL[e2_row["set"]],
                      "bic_right": by_bic == TRUE_MODEL[e2_row["set"]],
                      "all_ldu_beat_caba_e2": all(e2_row[m] < e2_row["CABA"] for m in labels[1:])})
save_table(selection, NOTEBOOK, "selection", "Model selected by e2 (the paper's criterion) and by BIC, against the "
           "smallest model containing the true distortion")
for s in selection:
    print(f"{s['set']:18s} truth {s['true_model']:7s} e2 picks {s['selected_by_e2']:7s} BIC picks {s['selected_by_bic']}")

# %%
fig, ax = plt.subplots(figsize=(10, 4))
width = 0.8 / len(labels)
for i, m in enumerate(labels):
    ax.bar(np.arange(len(e2_table)) + i * width, [row[m] for row in e2_table], width, label=m)
ax.set_xticks(np.arange(len(e2_table)) + 0.4 - width / 2, [row["set"] for row in e2_table])
ax.set_yscale("log")
ax.set_ylabel("e2 (RMS distance to sphere / R)")
ax.legend(ncol=6, fontsize=8)
save_figure(fig, NOTEBOOK, "e2_by_model", "e2 per true distortion and model (log scale)", data=e2_table)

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
print("- e2 never charges for parameters, so a larger model can only tie or win by fitting noise; BIC "
      "separates 'needs the coefficient' from 'can use it'.")
