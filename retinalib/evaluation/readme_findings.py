"""The README's "Findings so far", written from the notebooks' tables (never typed by hand).

Each finding is one bullet built from the committed tables under ``reports/tables``; a finding
whose table is missing is left out. The main job writes the block between the README's
``findings`` markers (:func:`retinalib.apps.reports.update_readme_block`), and a test compares
the committed README with :func:`findings_markdown` of the committed tables.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from retinalib.evaluation.evidence import comparison_of
from retinalib.evaluation.reproduction import _load, interval_coverage, mean_by_method, through_eye_summary


def _row(rows, **match):
    return next(r for r in rows if all(r[k] == v for k, v in match.items()))


#: How a finding names a paired verdict (:attr:`~retinalib.evaluation.evidence.PairedComparison.verdict`).
VERDICT_WORDS = {"agree": "as the paper says", "disagree": "against the paper",
                 "inconclusive": "within 2 SE: no evidence either way"}


def _paired(paired, family, distorted, lower, higher):
    row = _row(paired, family=family, distorted=distorted, lower=lower, higher=higher, variance_px2="all")
    return comparison_of(row).text(lower, higher)


def _affine_families(tables: Path) -> list[str]:
    summary = _load(tables, "02_aba_caba_cabaldu", "e1_summary")
    paired = _load(tables, "02_aba_caba_cabaldu", "e1_paired")
    families = {f["family"]: f for f in _load(tables, "02_aba_caba_cabaldu", "families") or []}
    conditioning = _load(tables, "02_aba_caba_cabaldu", "conditioning")
    if not (summary and paired and conditioning):
        return []
    e1 = {(r["family"], r["distortion"], r["method"]): r for r in summary}
    out = []
    aba, caba, none = (e1[("affine_90", False, m)] for m in ("ABA", "CABA", "no-BA"))
    out.append(f"With exact affine cameras (the paper's 90° cap, noise only; notebook 02) CABA's prior lowers the mean "
               f"e1 from {aba['mean_e1']:.4f} (ABA) to {caba['mean_e1']:.4f}, x{aba['mean_e1'] / caba['mean_e1']:.1f} "
               f"({_paired(paired, 'affine_90', False, 'CABA', 'ABA')}). No-BA equals ABA (e1 {none['mean_e1']:.4f}): "
               "for complete data the factorization's SVD is already the maximum-likelihood affine estimate.")
    if "distant_90" in families:
        fam = families["distant_90"]
        caba_d = e1[("distant_90", False, "CABA")]
        claims = (("noise only", False, "CABA", "ABA"), ("with the paper's distortion", True, "CABA-LDU(5)", "CABA"))
        compared = [(name, lo, hi, comparison_of(_row(paired, family="distant_90", distorted=d, lower=lo, higher=hi,
                                                      variance_px2="all"))) for name, d, lo, hi in claims]
        held = [name for name, _, _, c in compared if c.verdict == "agree"]
        # the sentence says what the verdicts say: an ordering within 2 SE is no evidence for the paper
        how = ("the paper's orderings hold on paired trials" if len(held) == len(claims) else
               f"the paper's orderings hold on paired trials {held[0]} only" if held else
               "neither of the paper's orderings holds on paired trials")
        parts = "; ".join(f"{name} {c.text(lo, hi)}, {VERDICT_WORDS[c.verdict]}" for name, lo, hi, c in compared)
        out.append(f"In the paper's own regime (a camera {fam['camera_from_centre_mm']:g} mm from the globe centre, "
                   f"{fam['field_of_view_deg']:g}° field, δ/Dz {fam['delta_over_dz_one_field_min']:.1%}-"
                   f"{fam['delta_over_dz_one_field_max']:.1%} by eq. 7) {how}: {parts}. Yet CABA's curvature is off "
                   f"by {caba_d['mean_curvature_error_deg_not_collapsed']:.1f}° on average there: e1 hides the affine "
                   "model's perspective bias in the depth.")
    cond = _row(conditioning, family="perspective_40", method="ABA")
    aba_p, caba_p, ldu2_p = (e1[("perspective_40", True, m)] for m in ("ABA", "CABA", "CABA-LDU(2)"))
    out.append(f"At a fundus camera's own geometry (projection centre at the eye's nodal point, the 40° cap four ETDRS "
               f"views share, paper's distortion) the images are not affine (σ4/σ3 of W = "
               f"{cond['sigma4_over_sigma3']:.2f}) and the Quan upgrade collapses to a plane in "
               f"{aba_p['upgrade_collapse_fraction']:.0%} of ABA and {caba_p['upgrade_collapse_fraction']:.0%} of CABA "
               f"runs (mean e1 {aba_p['mean_e1']:.2f} and {caba_p['mean_e1']:.2f}). The kc1 update of CABA-LDU(2) "
               f"absorbs part of the perspective: e1 {ldu2_p['mean_e1']:.2f}, curvature error "
               f"{ldu2_p['mean_curvature_error_deg_not_collapsed']:.1f}° over the runs that did not collapse "
               f"({ldu2_p['upgrade_collapse_fraction']:.0%} did). This is the bas-relief difficulty of "
               "[docs/design.md](docs/design.md).")
    return out


def _prior_weight(tables: Path) -> list[str]:
    rows = _load(tables, "02_aba_caba_cabaldu", "rho_sweep")
    if not rows:
        return []
    parts = []
    for noise in sorted({r["noise_px"] for r in rows}):
        sel = [r for r in rows if r["family"] == "distant_90" and r["noise_px"] == noise]
        verdicts = ", ".join(f"rho = {r['rho']:g} {comparison_of(r, 'paired_').verdict}" for r in sel)
        parts.append(f"at {noise:g} px: {verdicts}")
    return ["The prior's weight matters (notebook 02's sweep, CABA below ABA in the distant family, paired verdicts): "
            + "; ".join(parts) + ". The affine default is rho = 10; the paper's is 1."]


#: Notebook 03b's label of persp-caba-ldu with the distortion model chosen by BIC.
FULL_PERSPECTIVE_LABEL = "persp-caba-ldu(auto)"


def _perspective(tables: Path) -> list[str]:
    noise = _load(tables, "03b_affine_vs_perspective", "error_vs_noise")
    coverage = _load(tables, "03b_affine_vs_perspective", "coverage")
    if not (noise and coverage):
        return []
    means = mean_by_method(noise, "curvature_error_deg")
    hit = interval_coverage(coverage)
    levels = sorted({r["noise_px"] for r in noise})
    return [f"A calibrated perspective bundle adjustment on the same kind of views (notebook 03b: an ETDRS eye with "
            f"the paper's distortion, noise {levels[0]:g}-{levels[-1]:g} px) has a mean largest-chord curvature error "
            f"of {means[FULL_PERSPECTIVE_LABEL]:.2f}° (persp-caba-ldu, distortion model by BIC), against "
            + ", ".join(f"{m} {v:.1f}°" for m, v in means.items() if m != FULL_PERSPECTIVE_LABEL)
            + f"; its stated 95 % interval covers the truth in {hit:.0%} of {len(coverage)} runs at 1 px."]


def _through_the_eye(tables: Path) -> list[str]:
    summary = through_eye_summary(tables)
    if not summary:
        return []
    parts = [f"told the {focal} focal length, mean error {np.mean(s['errors']):+.1f}° (median |error| "
             f"{np.median(np.abs(s['errors'])):.1f}°), and {s['n_reliable_outside']} of {s['n_reliable']} results "
             "called reliable lie outside their 95 % interval" for focal, s in summary.items()]
    return ["**Through the eye's own optics the curvature is biased.** Views traced through a schematic eye (Navarro "
            "1999, 21-27 mm, 30-50° fields; notebook 08), reconstructed by persp-caba-ldu from exact pixels plus "
            "noise: " + "; ".join(parts) + ". The pinhole-plus-distortion camera model only approximates a fundus "
            "camera looking through the eye, and the project's nodal-point renderer, on which the rows above were "
            "measured, cannot show it. `curvature` and `curvature-images` therefore name the range measured at "
            "the camera's field in every result of images from an eye (`eye_optics` in result.json, a warning, and "
            "the interval with the optics in the summary)."]


def _model_selection(tables: Path) -> list[str]:
    synthetic = _load(tables, "03_distortion_model_selection", "selection")
    eyes = _load(tables, "04_real_set_curvature", "table2_eyes_selection")
    if not synthetic:
        return []
    text = (f"BIC of the reprojection residuals picks the true distortion model on {sum(s['bic_right'] for s in synthetic)} "
            f"of {len(synthetic)} synthetic sets, the paper's e2 on {sum(s['e2_right'] for s in synthetic)} (notebook 03)")
    if eyes:
        persp = [s for s in eyes if s["method"] == "perspective"]
        text += (f"; on the six rendered eyes (perspective route) BIC on {sum(s['bic_right'] for s in persp)} of "
                 f"{len(persp)}, e2 on {sum(s['e2_right'] for s in persp)} (notebook 04)")
    return [text + "."]


def _rendered_eyes(tables: Path) -> list[str]:
    table3 = _load(tables, "04_real_set_curvature", "table3")
    if not table3:
        return []
    rng = lambda key: f"{min(r[key] for r in table3):.0f}-{max(r[key] for r in table3):.0f}"  # noqa: E731
    collapsed = sum(isinstance(r.get("affine_vertical_deg"), str) for r in table3)
    return [f"From four rendered ETDRS images of {len(table3)} model eyes (notebook 04: vessel bifurcations matched "
            f"from the images) persp-caba-ldu gives vertical / horizontal curvatures of {rng('persp_vertical_deg')} / "
            f"{rng('persp_horizontal_deg')}° (truth {rng('true_vertical_deg')} / {rng('true_horizontal_deg')}°), the "
            "magnitude of the paper's real-set 25.1 / 19.5°, because the chords span only the region the four "
            f"30° views share; the affine CABA-LDU collapses on {collapsed} of {len(table3)} eyes."]


def _sequence(tables: Path) -> list[str]:
    fig5 = _load(tables, "06_sequence_fusion", "fig5_depth_error")
    corr = _load(tables, "06_sequence_fusion", "error_correlation")
    fall = _load(tables, "06_sequence_fusion", "fig5_fall")
    if not (fig5 and corr):
        return []
    known = [r for r in fig5 if r["poses"] == "known"]
    tracked = [r for r in fig5 if r["poses"] == "estimated"]
    text = (f"Stereo sequence (notebook 06, a rendered turning house): fusing {len(known)} views with known poses lowers "
            f"the mean depth error from {known[0]['mean_error_mm']:.2f} to {known[-1]['mean_error_mm']:.2f} mm, with "
            f"poses tracked from the images to {tracked[-1]['mean_error_mm']:.2f} mm (Koch: 3.5 -> 0.6 mm, about "
            f"1 mm tracked). It falls more slowly than 1/sqrt(n) because a surface point's matching error repeats "
            f"from frame to frame (correlation {corr[0]['correlation']:.2f} between adjacent frames, "
            f"{corr[-1]['correlation']:.2f} at {corr[-1]['frames_apart']} frames apart); "
            f"{known[-1]['within_2_sigma']:.0%} of the vertices lie within 2 stated sigma of the truth.")
    if fall:
        koch = [r for r in fall if r["run"] == "Koch-like rig"]
        long = [r for r in fall if r["run"] == "long sequence"]
        last = koch[min(8, len(koch) - 1)]
        text += (f" On a rig whose one view is near Koch's ({koch[0]['rms_stated_sigma_mm']:.1f} mm stated sigma) the "
                 f"error falls x{last['error_fall']:.1f} over {last['views']} views (sqrt(n) = "
                 f"{last['views'] ** 0.5:.1f}) while the stated sigma falls only x{last['sigma_fall']:.2f}: cautious "
                 f"there. Over {len(long)} views the fall stops near x{long[-1]['error_fall']:.1f}.")
    return [text]


def _dense_stereo(tables: Path) -> list[str]:
    sub = _load(tables, "05_dense_stereo", "subpixel_accuracy")
    metrics = _load(tables, "05_dense_stereo", "motorcycle_metrics")
    fundus = _load(tables, "05_dense_stereo", "fundus_stereo")
    if not (sub and metrics):
        return []
    rms = {w: float(np.sqrt(np.mean([r[f"rms_affine_{w}_px"] ** 2 for r in sub]))) for w in (9, 15, 19)}
    m = {r["method"]: r for r in metrics}
    ours, sgbm = m.get("improved (8 paths + LR check)"), m.get("OpenCV SGBM")
    noise = sorted({r["noise_grey"] for r in sub})
    text = (f"Dense stereo (notebook 05): the affine sub-pixel matching reaches {min(rms.values()):.3f}-"
            f"{max(rms.values()):.3f} px RMS on slanted planes with {noise[0]:g}-{noise[-1]:g} grey levels of noise "
            "(windows 19 to 9 px; paper: 0.05-0.1 px)")
    if ours and sgbm:
        text += (f"; on Middlebury Motorcycle (missing disparities filled) the improved mode has bad-2 "
                 f"{ours['bad_2_filled']:.1f} % against SGBM's {sgbm['bad_2_filled']:.1f} %, avgerr "
                 f"{ours['avgerr_filled']:.2f} against {sgbm['avgerr_filled']:.2f} px, bad-0.5 {ours['bad_0.5_filled']:.1f} "
                 f"against {sgbm['bad_0.5_filled']:.1f} %")
    if fundus:
        f = {r["mode"]: r for r in fundus}
        text += (f"; on a rendered fundus stereo pair (the right view sees {f['improved']['visible_in_right_view']:.0%} "
                 f"of the aperture) the improved matcher gives {f['improved']['density']:.0%} of the aperture a "
                 f"disparity, the faithful one {f['faithful']['density']:.0%}")
    return [text + ". Speed is in [docs/benchmarks.md](docs/benchmarks.md)."]


def findings_markdown(tables: Path) -> str:
    """The README's findings block: one bullet per finding, from the tables under ``tables``."""
    bullets = (_affine_families(tables) + _prior_weight(tables) + _perspective(tables) + _through_the_eye(tables)
               + _model_selection(tables)
               + _rendered_eyes(tables) + _sequence(tables) + _dense_stereo(tables))
    return "\n".join(f"- {b}" for b in bullets)
