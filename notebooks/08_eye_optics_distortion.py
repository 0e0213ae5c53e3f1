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
# # 08 · Which distortion model fits the eye's optics?
#
# **Question.** The paper says that the eye's optics add significant non-linear distortion to a
# fundus photograph, estimates it with one of five models (table I, LDU(1)-(5)) and chooses LDU(2),
# kc1 alone, on its real sets; which model the eye's optics actually call for it leaves open. With
# a ray-traced schematic eye (Escudero-Sanz & Navarro 1999, `retinalib.synthetic.schematic_eye`)
# and a fundus camera looking through it (`retinalib.synthetic.schematic_fundus`) we can ask: for a
# 30°, 45° and 50° camera and eyes 21-27 mm long, how well does each distortion model describe
# the traced mapping from the retina to the pixels, which one does BIC pick at a realistic noise
# level, and is LDU(2) enough?
#
# The fits are `retinalib.evaluation.eye_optics` (its docstring holds the definitions below).
#
# **Tables made here:** `model_fit.csv` (per field width, eye, view, centre and model: RMS and
# maximum residual noise-free and noisy, BIC and its rank), `answer.csv` (per field width, view
# and centre: the model BIC picks, and whether LDU(2) is adequate).
# **Figures:** `residual_maps.png`, `rms_vs_field.png`.

# %% [markdown]
# ## The equations
#
# **What the camera records.** The fundus camera is focused at infinity (an emmetropic eye images
# the retina at infinity, so the camera sees it sharp): it records a retinal point $P$ along the
# point's *chief ray*, the ray from $P$ through the centre of the camera's entrance pupil imaged into
# the eye's pupil. The ray leaves the cornea at angle $\theta$ to the camera's axis and lands at
# $c + f_\mathrm{cam} \tan\theta$ along its azimuth: the camera adds nothing, every non-linearity
# is the eye's.
#
# **The ideal camera (the distortion-free reference).** Paraxially, every chief ray passes through
# one point of the vitreous, the *exit pupil point* $s'$, and the view *is* a pinhole there
# (`retinalib.synthetic.schematic_rig.paraxial_pinhole`). The ideal pixel of $P$ is
#
# $$
# u = \pi\big(R\,(P - s)\big), \qquad x_\mathrm{ideal} = c + f\,u, \qquad
# \pi(X) = \left(\frac{X_1}{X_3}, \frac{X_2}{X_3}\right),
# $$
#
# with $c$ the image centre (principal point and distortion centre), the focal length $f$ and the
# orientation $R$ free in every fit (a user knows neither), and the projection centre $s$ either
# **held at the exit pupil point**, $s = s'$ (the distortion the eye adds against its own paraxial
# pinhole), or **fitted** too (the best pinhole of all, as a reconstruction that estimates every
# camera's centre would find it).
#
# **The lens models.** A model moves $u$ to $u_d = D(u; k)$ and the pixel is $c + f u_d$. Table I's
# models are subsets of eq. 13-14 (with $r^2 = u_1^2 + u_2^2$):
#
# $$
# u_d = \left(1 + k_{c1} r^2 + k_{c2} r^4 + k_{c3} r^6\right) u
# + \begin{pmatrix} 2 k_{c4} u_1 u_2 + k_{c5} (r^2 + 2 u_1^2) \\
#                   k_{c4} (r^2 + 2 u_2^2) + 2 k_{c5} u_1 u_2 \end{pmatrix},
# $$
#
# LDU(1) $\{k_{c1}, k_{c2}, k_{c3}\}$, LDU(2) $\{k_{c1}\}$, LDU(3) $\{k_{c4}, k_{c5}\}$, LDU(4)
# $\{k_{c4}\}$, LDU(5) all five. Brown-Conrady (OpenCV's $k_1, k_2, p_1, p_2, k_3$) is the same
# model as LDU(5); it is fitted with OpenCV's own projection as a check of the fits. The
# one-parameter division model is $u = u_d / (1 + \lambda \lVert u_d \rVert^2)$, i.e.
# $u_d = 2u / (1 + \sqrt{1 - 4 \lambda r^2})$; "pinhole" is no distortion.
#
# **Fit and selection.** Each model is fitted by least squares to $n$ traced pixels, noise-free and
# with Gaussian noise $\sigma$ per coordinate. Its RMS is that of the 2-D residual length, and
#
# $$
# \mathrm{BIC} = N \ln\frac{\mathrm{RSS}}{N} + p \ln N, \qquad N = 2n,
# $$
#
# with $p$ the model's coefficients (retinalib's `model_bic` convention: $f$, $R$ and a fitted centre
# are common to every model and dropped), on the noisy fit. The paper's e2 (eq. 22) measures a 3-D
# reconstruction against its sphere; a fit of one view's 2-D mapping has no reconstruction, so e2
# does not apply here and none is reported.

# %% [markdown]
# **Intuition: what "distortion" means here.** A perfect camera through a perfect eye would be a
# pinhole: straight lines on a plane in front of it stay straight in the image. The eye is not
# perfect: its cornea and lens bend rays far from the axis more than a paraxial lens would, so the
# image of the retina is stretched or squeezed more at the edge than at the centre. Against a
# pinhole at the exit pupil, points land further out than the pinhole puts them (**pincushion**,
# $k_{c1} > 0$) or further in (**barrel**, $k_{c1} < 0$).
#
# **Intuition: why the projection centre matters.** The retina is curved, so moving a pinhole's
# centre deeper into the eye changes where the retina's edge lands in the image in the same
# radial way as a distortion coefficient does. A pinhole at the exit pupil needs distortion; a
# pinhole further back may need none. Which of the two a reconstruction sees depends on whether it
# fixes or estimates each camera's centre, and a retina's depth can trade against both (the
# near-ambiguity `docs/design.md` describes): this is why we report both.
#
# **Intuition: BIC against noise.** With $\sigma$ = 0.25 px the noisy RMS cannot fall below
# $\sigma\sqrt 2$; a coefficient is worth its $\ln N$ only if it removes a misfit that the noise
# does not hide. A systematic misfit far below $\sigma$ is invisible to BIC and harmless to a
# reconstruction; we call LDU(2) *adequate* where its noise-free RMS is at most $\sigma$ on every eye.

# %% tags=["parameters"]
SEED = 0
NOISE_PX = 0.25
N_POINTS = 200
OFF_AXIS_DEG = 8.0
FIELDS_DEG = "30, 45, 50"  # camera field widths in air (deg), comma-separated (papermill takes literals)
AXIAL_LENGTHS_MM = "21, 23, 25, 27"  # eyes (mm), comma-separated
CURVATURE_NOISE_PX = 0.5
CURVATURE_SEEDS = 3
QUICK = False

# %%
import time

import matplotlib.pyplot as plt
import numpy as np

from retinalib.evaluation import eye_optics
from retinalib.synthetic.schematic_eye import SchematicEye
from retinalib.viz.plotting import save_figure, save_table

NOTEBOOK = "08_eye_optics_distortion"
t_start = time.perf_counter()
n_points = 60 if QUICK else N_POINTS
fields = [float(v) for v in FIELDS_DEG.split(",")]
axial_lengths = [float(v) for v in AXIAL_LENGTHS_MM.split(",")]
axial_lengths = axial_lengths[1:2] if QUICK else axial_lengths
rng = np.random.default_rng(SEED)
navarro = SchematicEye.navarro_1999()
views = {"centred": 0.0, f"field at +{OFF_AXIS_DEG:g} deg": OFF_AXIS_DEG}
print(f"Navarro eye: axial length {navarro.axial_length_mm:.2f} mm; {len(fields)} fields x "
      f"{len(axial_lengths)} eyes x {len(views)} views x 2 centres x {len(eye_optics.FIT_MODELS)} models, "
      f"{n_points} points, noise σ = {NOISE_PX} px")

# %% [markdown]
# ## Fit every model to every view
#
# For each eye (`SchematicEye.with_axial_length`: the vitreous chamber takes the change, the retina
# grows with it) and field width, the camera looks along the eye's axis (centred) and at an ETDRS
# field `OFF_AXIS_DEG` off it (the eye turned about its centre of rotation, the camera re-centred on
# the pupil). `N_POINTS` pixels uniform over the circular aperture are traced to the retina; every
# model is fitted with the centre held at the exit pupil and with it fitted.

# %%
studies, model_rows = {}, []
for axial in axial_lengths:
    eye = navarro.with_axial_length(float(axial))
    for field in fields:
        for view_name, off_axis in views.items():
            held = eye_optics.study_view(eye_optics.view_through_eye(eye, field, off_axis), n_points, NOISE_PX, rng)
            for study in (held, eye_optics.refit(held, "fitted")):
                studies[(axial, field, view_name, study.centre)] = study
                model_rows += [{"field_deg": field, "axial_length_mm": axial, "view": view_name, **row,
                                "kind": eye_optics.distortion_kind(study)} for row in study.rows()]
save_table(model_rows, NOTEBOOK, "model_fit",
           "Per field width (deg, in air), axial length (mm), view, projection centre (exit pupil held or fitted) "
           "and lens model: RMS and maximum of the 2-D residual (px) of the noise-free and of the noisy fit "
           f"(σ = {NOISE_PX} px per coordinate), BIC of the noisy fit (model_bic convention), its difference to the "
           "best and its rank (1 = selected), the model's coefficients and parameters, the fitted focal length, "
           "how far behind the exit pupil the fitted centre lies (mm), and the sign of LDU(2)'s kc1 "
           "(pincushion > 0, barrel < 0)")
print(f"{len(studies)} studies, {len(model_rows)} fits, {time.perf_counter() - t_start:.1f} s so far")

# %% [markdown]
# ## The answer per field width
#
# `answer` gathers the eyes: the model BIC picks on each eye (in the order of `axial_lengths_mm`),
# the one picked most often, the pinhole's and LDU(2)'s worst noise-free RMS over the eyes, and
# whether LDU(2) is adequate (its systematic misfit at most σ on every eye).

# %%
answer = eye_optics.answer_rows(model_rows, NOISE_PX)
save_table(answer, NOTEBOOK, "answer",
           "Per camera field width (deg), view and projection centre, over the eyes: the model BIC picks on each eye "
           "and most often; the worst noise-free RMS (px) of the pinhole and of LDU(2) and LDU(2)'s worst maximum "
           "residual and BIC excess over the selected model; LDU(2) adequate where its noise-free RMS is at most "
           f"the noise σ = {NOISE_PX} px on every eye")
for r in answer:
    print(f"{r['field_deg']:>3g}°  {r['view']:<18} centre {r['centre']:<10}  BIC: {r['bic_pick_most_eyes']:<13} "
          f"pinhole {r['pinhole_rms_exact_px_max']:.4f} px, LDU(2) {r['ldu2_rms_exact_px_max']:.4f} px -> "
          f"{'adequate' if r['ldu2_adequate'] else 'not adequate'}")
kinds = sorted({r["kind"] for r in model_rows if r["centre"] == "exit pupil"})
kc1 = [r["coefficients"][0] for r in model_rows if r["model"] == "LDU(2)" and r["centre"] == "exit pupil"]
print(f"against the exit pupil pinhole the eye's distortion is {', '.join(kinds)}: LDU(2) kc1 "
      f"{min(kc1):.3f} to {max(kc1):.3f}")

# %% [markdown]
# **Reading the answer.** Against the exit pupil pinhole the eye's distortion of a centred view is
# almost purely radial, a low-order pincushion whose kc1 hardly changes with the field width or the
# eye (it is a property of the eye's angular mapping, in normalised coordinates), so one radial
# coefficient leaves a misfit far below the noise and BIC picks a one-coefficient model (LDU(2) or
# the division model, which tie at this noise). An off-axis field is another matter: its distortion
# is not centred on the image, and with the centre held no model of table I removes it. Once the
# centre is fitted, a centred view needs hardly any distortion at all: the best pinhole sits a few
# millimetres behind the exit pupil, and what looked like distortion was the parallax of the
# curved retina. Off axis with the centre fitted, the pinhole alone leaves about a tenth of a pixel
# and one radial coefficient a few hundredths, both below the noise, so LDU(2) (or the division
# model, or on some eyes no coefficient at all) is what BIC asks for. The printed lines above give
# the numbers of this run.

# %% [markdown]
# ## Residual maps
#
# The residual vectors (traced minus fitted, noise-free fit) on a lattice over the aperture, for
# the model BIC selects and for LDU(2), in the eye nearest the Navarro eye's length, at the widest
# field, with the centre held at the exit pupil. Arrows are scaled per panel (the panel's largest
# residual is printed in its title).

# %%
map_eye = min(axial_lengths, key=lambda a: abs(a - navarro.axial_length_mm))
map_rows = []
fig, axes = plt.subplots(2, 2, figsize=(10, 10))
for row, view_name in zip(axes, views):
    study = studies[(map_eye, max(fields), view_name, "exit pupil")]
    for ax, model, label in zip(row, (study.selected(), "LDU(2)"), ("BIC's pick", "the paper's")):
        res = eye_optics.residual_map(study, model)
        map_rows += [{"view": view_name, **r} for r in res]
        xy, d = np.array([[r["x_px"], r["y_px"]] for r in res]), np.array([[r["dx_px"], r["dy_px"]] for r in res])
        ax.quiver(xy[:, 0], xy[:, 1], d[:, 0], d[:, 1], angles="xy", pivot="middle", color="tab:red")
        ax.set(title=f"{view_name}, {label} {model}: max {np.linalg.norm(d, axis=1).max():.3g} px", aspect="equal",
               xlabel="x (px)", ylabel="y (px)")
        ax.invert_yaxis()
save_figure(fig, NOTEBOOK, "residual_maps",
            f"Residual vectors (traced minus fitted, noise-free) of the BIC-selected model and of LDU(2), {map_eye:g} mm "
            f"eye, {max(fields):g}° field, centre held at the exit pupil; top: centred view, bottom: the field "
            f"{OFF_AXIS_DEG:g}° off axis; arrows scaled per panel", data=map_rows)

# %% [markdown]
# ## RMS against field width
#
# The noise-free RMS of each model against the camera's field width (the worst eye), for both views
# and both centres; the dashed line is the noise σ, below which a misfit is invisible to BIC.

# %%
fig, axes = plt.subplots(2, 2, figsize=(12, 9), sharex=True)
rms_rows = []
for ax, (view_name, centre) in zip(axes.ravel(), [(v, c) for v in views for c in eye_optics.CENTRES]):
    for model in eye_optics.FIT_MODELS:
        worst = [max(r["rms_exact_px"] for r in model_rows if (r["view"], r["centre"], r["model"], r["field_deg"])
                     == (view_name, centre, model, f)) for f in fields]
        rms_rows += [{"view": view_name, "centre": centre, "model": model, "field_deg": f, "rms_exact_px_worst_eye": w}
                     for f, w in zip(fields, worst)]
        ax.semilogy(fields, np.maximum(worst, 1e-6), "o-", label=model)
    ax.axhline(NOISE_PX, ls="--", color="k")
    ax.set(title=f"{view_name}, centre {centre}", xlabel="camera field (deg)", ylabel="noise-free RMS (px)")
axes[0, 0].legend(fontsize=8)
save_figure(fig, NOTEBOOK, "rms_vs_field",
            "Noise-free RMS residual (px, log scale, floored at 1e-6; worst eye) of every lens model against the "
            f"camera's field width, centred and {OFF_AXIS_DEG:g}° off-axis views, projection centre held at the exit "
            f"pupil or fitted; dashed: the noise σ = {NOISE_PX} px", data=rms_rows)
print(f"notebook run {time.perf_counter() - t_start:.1f} s")

# %% [markdown]
# ## Curvature through the optics
#
# A lens model that fits the mapping is one question; whether the curvature comes out right is
# another. Here retinal points of the eye's known spherical retina are imaged into the four ETDRS
# views through the traced optics (exact chief-ray pixels plus `CURVATURE_NOISE_PX` of noise) and
# `persp-caba-ldu` (distortion model by BIC) reconstructs them from the pixels alone, told the
# image centre and one of two focal lengths: the **camera's** own (what a chessboard calibration
# of the fundus camera gives: `f` of `f tan θ` for rays leaving the cornea at θ), or that of the
# view's **paraxial** pinhole inside the eye (the field on the retina).
# No image matching is involved (`retinalib.evaluation.through_the_eye`). The estimate is compared
# with the true points' curvature over the same chords (eq. 23); `z` is the error over the stated
# sigma, and `reliable` is the pipeline's own verdict.

# %%
from retinalib.evaluation.through_the_eye import FOCAL_CHOICES, curvature_through_eye

through_rows = [curvature_through_eye(al, f, CURVATURE_NOISE_PX, SEED + 100 * i + s, focal=focal)
                for focal in FOCAL_CHOICES
                for i, (al, f) in enumerate([(al, f) for al in axial_lengths for f in fields])
                for s in range(1 if QUICK else CURVATURE_SEEDS)]
save_table(through_rows, NOTEBOOK, "curvature_through_eye", "persp-caba-ldu (auto) on the four ETDRS views traced "
           f"through the Navarro eye (noise σ = {CURVATURE_NOISE_PX} px): per eye, camera field and seed the true and "
           "estimated largest-chord curvature (deg), the error, the stated sigma, z = error / sigma, the pipeline's "
           "reliable verdict and the distortion model BIC chose")
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), sharey=True)
for ax, focal in zip(axes, FOCAL_CHOICES, strict=True):
    for al in axial_lengths:
        sel = [r for r in through_rows if abs(r["axial_length_mm"] - al) < 0.05 and r["error_deg"] is not None
               and r["focal"] == focal]
        ax.errorbar([r["field_deg"] + 0.4 * (al - 24) for r in sel], [r["error_deg"] for r in sel],
                    yerr=[1.96 * r["sigma_deg"] for r in sel], fmt="o", alpha=0.7, label=f"axial length {al:g} mm")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set(xlabel="camera field (deg)", title=f"told the {focal} focal length")
axes[0].set_ylabel("curvature error (deg), with the stated 95 % interval")
axes[0].legend(fontsize=8)
save_figure(fig, NOTEBOOK, "curvature_through_eye", "Error of the largest-chord curvature of persp-caba-ldu on views "
            "traced through the schematic eye, against the camera's field, per axial length, with the stated 95 % "
            "intervals", data=through_rows)
for focal in FOCAL_CHOICES:
    rows_f = [r for r in through_rows if r["focal"] == focal]
    ok = [r for r in rows_f if r["error_deg"] is not None]
    covered = np.mean([r["z"] is not None and abs(r["z"]) < 1.96 for r in ok]) if ok else float("nan")
    print(f"{focal} focal length: {len(ok)} of {len(rows_f)} reconstructions, mean error "
          f"{np.mean([r['error_deg'] for r in ok]):+.1f}° (range {min(r['error_deg'] for r in ok):+.1f} .. "
          f"{max(r['error_deg'] for r in ok):+.1f}°); the stated 95 % interval holds the truth in {covered:.0%}; "
          f"flagged unreliable: {sum(not r['reliable'] for r in rows_f)}")

# %% [markdown]
# **What this shows.** Neither focal length gives the curvature within its interval. Told the
# camera's own (a calibrated fundus camera), the bias follows the eye's length, i.e. its refraction
# (the scaled eyes keep the model's optics): too curved by 2-8° in the 21 mm eye, within about ±5°
# at 23 mm, too flat by 4-15° at 25 mm and worse, mostly flagged, at 27 mm (one 27 mm eye at 50°,
# 54° too flat with a stated sigma of 1.2°, is called reliable: no check sees it). Told the paraxial
# pinhole's (the field on the retina), it is too flat everywhere, by several degrees to more than
# ten. In both cases most results are called reliable and many of those lie outside their
# interval: the pinhole-plus-distortion model only approximates a camera looking through the eye,
# and the project's nodal-point renderer cannot show it. The table gives the numbers per eye,
# field and focal length.
#
# No check can tell this bias from the eye's own shape, so the commands *name* it instead:
# `retinalib.curvature.eye_optics.MEASURED_BIAS_DEG` holds, per field, the lowest and highest
# per-eye median error of the reliable camera-focal results of this table (a test recomputes it
# from the table, so a new measurement cannot leave it stale), and every result of images from
# an eye carries it (`eye_optics` in `result.json`, a warning, and the interval with the optics
# in the summary line). On traced eyes it was not read off (22, 23.9, 24.5 and 26 mm, fresh
# seeds) that interval held the truth in 92 % of the reliable results, the pinhole interval in
# 47 % (`tests/test_eye_optics_bias.py`). It is a property of one schematic eye and an ideal
# camera: a patient's own cornea and lens, and a real camera's design, move it.

# %% [markdown]
# ## The fovea-disc angle through the optics (table III)
#
# The paper reports the angle between the fovea and the optic disc on its reconstructed spheres,
# 14.1° ± 2.2°, beside an anatomical 17.8°. Our pinhole renderer cannot test either: it is
# scaled so that the angle comes out anatomical. The traced eye can. What is known without any
# reconstruction is the *visual* angle between the two, measured by perimetry: the fovea lies
# 15.5° ± 1.1° temporal of the disc's centre (Rohrschneider 2004). Tracing both chief rays into
# each eye (the fovea 5° off the optical axis) gives where they land on the retina and the angle
# between them at the retina's centre, the quantity of table III.

# %%
from retinalib.evaluation.through_the_eye import fovea_disc_rows

fovea_rows = fovea_disc_rows(axial_lengths)
save_table(fovea_rows, NOTEBOOK, "fovea_disc", "The fovea-disc angle at the retina's centre (deg) implied by their "
           "visual angle (15.5 ± 1.1°, Rohrschneider 2004) traced through the Navarro eye of each axial length (fovea "
           "5° off the optical axis; low/high: the visual angle's ± 1 SD; on-axis: the fovea on the axis), and the "
           "distance between them along the retina (mm)")
for r in fovea_rows:
    print(f"{r['axial_length_mm']:g} mm eye: {r['fovea_disc_at_retina_centre_deg']:.1f}° at the retina's centre "
          f"({r['low_deg']:.1f}-{r['high_deg']:.1f}°), {r['fovea_disc_on_retina_mm']:.2f} mm along the retina")

# %% [markdown]
# **What this shows.** The eye's optics magnify the visual angle: 15.5° outside becomes about 21°
# at the retina's centre in every eye from 21 to 27 mm, with the disc 4-5 mm from the fovea along
# the retina (the anatomical distance). Neither the paper's measured 14.1° nor the 17.8° it calls
# anatomical is what this schematic eye gives; both are nearer the *visual* angle than the retinal
# one. The reproduction table carries the comparison as a row.

# %% [markdown]
# ## Try it yourself
#
# 1. Lower `NOISE_PX` to 0.05 (a sub-pixel bifurcation detector at its best) and raise `N_POINTS`
#    to 800: which field widths now make BIC want more than one radial coefficient, and is LDU(2)
#    still adequate?
# 2. Set `OFF_AXIS_DEG` to 15 (fields further apart): how does the off-axis misfit with the centre
#    held grow, and does fitting the centre still rescue a one-coefficient model?
# 3. Extend `AXIAL_LENGTHS_MM` to 20 and 28 mm (the limits `with_axial_length` allows): does the
#    eye's length change kc1 (column `coefficients` of `model_fit`), or only where the best pinhole sits?
