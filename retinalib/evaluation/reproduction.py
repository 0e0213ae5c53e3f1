"""The reproduction table: each quantitative claim of the paper the notebooks test, the paper's value, ours.

Built from the tables the notebooks write (never by hand), as ``reports/tables/reproduction.md``.
Each claim is a small record (:class:`Claim`) with two separate verdicts: whether the *ordering*
the paper claims holds (CABA below ABA, ...) and whether the *accuracy* it reports is reached
(a usable e1, a value inside the paper's range). A claim can hold in one sense and fail in the
other; disagreements stay in the table with the reason.

An ordering between methods run on the same trials is judged on the paired differences
(:mod:`retinalib.evaluation.evidence`): ``agree`` only beyond 2 standard errors in the paper's
direction, ``disagree`` beyond 2 against it, ``inconclusive`` within. Pooled means alone decide
only where no paired table exists (and say so).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from retinalib.curvature.affine.bundle import DEFAULT_RHO
from retinalib.evaluation.evidence import PairedComparison, comparison_of
from retinalib.io.files import atomic_write_text

#: The paper's range of the relative depth δ/Dz for ETDRS images (eq. 7).
PAPER_DELTA_OVER_DZ = (0.03, 0.06)
#: The paper's prior weight (eq. 12: rho = 1 by default).
PAPER_RHO = 1.0


def mean_by_method(rows, key: str) -> dict:
    """``{method: mean of key}`` over table rows, methods in the order they first appear."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    return {m: float(np.mean([r[key] for r in rows if r["method"] == m])) for m in methods}


def interval_coverage(rows) -> float:
    """The share of rows whose z-score (estimate - truth over the stated sigma) lies inside the 95 % interval."""
    return float(np.mean([abs(r["z"]) < 1.96 for r in rows]))


def _load(tables: Path, notebook: str, name: str):
    path = tables / notebook / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _e1(summary, family, distorted, method):
    return next(r["mean_e1"] for r in summary if r["family"] == family and r["distortion"] == distorted
                and r["method"] == method)


def _collapse_note(summary, family, distorted, methods) -> str:
    """Return the collapse rates of ``methods`` for one family and setting, or "" where no run collapsed.

    >>> rows = [{"family": "f", "distortion": True, "method": "ABA", "upgrade_collapse_fraction": 0.25},
    ...         {"family": "f", "distortion": True, "method": "CABA", "upgrade_collapse_fraction": 0.0}]
    >>> _collapse_note(rows, "f", True, ("ABA", "CABA"))
    'upgrade collapsed in ABA 25%, CABA 0% of runs (in the means)'
    >>> _collapse_note(rows, "f", True, ("CABA",))
    ''
    """
    rows = {r["method"]: r for r in summary if r["family"] == family and r["distortion"] == distorted}
    rates = {m: rows[m].get("upgrade_collapse_fraction", 0.0) for m in methods if m in rows}
    if not any(rates.values()):
        return ""
    return "upgrade collapsed in " + ", ".join(f"{m} {v:.0%}" for m, v in rates.items()) + " of runs (in the means)"


#: e1 (eq. 21) below which a reconstruction has a usable shape: the accuracy part of the fig. 7 claims.
USABLE_E1 = 0.1
#: A mean e1 difference below this is rounding, not an ordering: noise-free runs recover the shape to
#: ~1e-14, and which of two exact recoveries is 1e-14 lower says nothing about the methods.
E1_RESOLUTION = 1e-9


@dataclass(frozen=True)
class Claim:
    """One claim of the paper against our number; ``None`` for a verdict the claim does not make.

    >>> Claim("x", "A below B", "A 1, B 2", ordering=True, accuracy=False).verdicts()
    ('agree', 'disagree')
    >>> Claim("x", "A below B", "A - B = -0.001 ± 0.002", ordering="inconclusive").verdicts()
    ('inconclusive', 'n/a')
    """

    claim: str
    paper: str
    ours: str
    ordering: bool | str | None = None  # does the ordering hold? (or the paired verdict: agree/disagree/inconclusive)
    accuracy: bool | str | None = None  # is the accuracy / value the paper reports reached? ("untested": no test)
    note: str = ""

    def verdicts(self) -> tuple[str, str]:
        return tuple("n/a" if v is None else v if isinstance(v, str) else ("agree" if v else "disagree")
                     for v in (self.ordering, self.accuracy))

    def row(self) -> dict:
        ordering, accuracy = self.verdicts()
        return {"claim": self.claim, "paper": self.paper, "ours": self.ours, "ordering": ordering,
                "accuracy": accuracy, "note": self.note}


def ordering_claim(claim: str, paper: str, values: dict, lower: str, higher: str, usable_below: float | None = None,
                   note: str = "") -> Claim:
    """The paper claims ``values[lower] <= values[higher]``; with ``usable_below`` also that ``lower`` is accurate.

    >>> c = ordering_claim("fig. 7", "CABA below ABA", {"ABA": 0.2, "CABA": 0.15}, "CABA", "ABA", usable_below=0.1)
    >>> c.verdicts(), c.ours
    (('agree', 'disagree'), 'CABA 0.1500, ABA 0.2000')
    """
    ours = f"{lower} {values[lower]:.4f}, {higher} {values[higher]:.4f}"
    accurate = None if usable_below is None else bool(values[lower] < usable_below)
    return Claim(claim, paper, ours, ordering=bool(values[lower] <= values[higher]), accuracy=accurate, note=note)


def paired_claim(claim: str, paper: str, comparison: PairedComparison, lower: str, higher: str,
                 means: dict | None = None, usable_below: float | None = None, note: str = "") -> Claim:
    """The paper claims ``lower`` below ``higher``: judged on the paired differences (``comparison``).

    ``means``: the two methods' means, shown beside the evidence; with ``usable_below`` the accuracy
    verdict says whether ``lower``'s mean is below it.

    >>> c = paired_claim("fig. 7", "CABA below ABA", PairedComparison(110, -0.001, 0.0018, 61), "CABA", "ABA",
    ...                  {"CABA": 0.0457, "ABA": 0.0467}, usable_below=0.1)
    >>> c.verdicts(), c.ours
    (('inconclusive', 'agree'), 'CABA 0.0457, ABA 0.0467; CABA - ABA = -0.0010 ± 0.0018 (SE, n = 110; CABA lower in 61)')
    """
    shown = "" if means is None else f"{lower} {means[lower]:.4f}, {higher} {means[higher]:.4f}; "
    accurate = None if usable_below is None or means is None else bool(means[lower] < usable_below)
    return Claim(claim, paper, shown + comparison.text(lower, higher), ordering=comparison.verdict, accuracy=accurate,
                 note=note)


def range_claim(claim: str, paper: str, lo: float, hi: float, ours_lo: float, ours_hi: float, fmt: str = ".1%",
                note: str = "") -> Claim:
    """The paper gives the range [lo, hi]; ours spans [ours_lo, ours_hi] and must lie inside it.

    >>> range_claim("depth", "3-6 %", 0.03, 0.06, 0.041, 0.044).verdicts()
    ('n/a', 'agree')
    >>> range_claim("depth", "3-6 %", 0.03, 0.06, 0.06, 0.11).accuracy
    False
    """
    return Claim(claim, paper, f"{ours_lo:{fmt}}–{ours_hi:{fmt}}", accuracy=bool(lo <= ours_lo and ours_hi <= hi),
                 note=note)


def claims(tables: Path) -> list[Claim]:
    """Return the claims, from the notebook tables under ``tables`` (a claim whose table is missing is left out)."""
    out: list[Claim] = []
    validity = _load(tables, "01_synthetic_sphere", "affine_validity")
    if validity:
        notes = {"90": "the paper's synthetic cap is far deeper than one ETDRS field",
                 "40": "the cap four 30° views share reaches and passes the top of the paper's range"}
        for prefix, label in (("90", "paper's 90° synthetic cap"), ("40", "ETDRS-sized 40° cap")):
            vals = [r["delta_over_dz"] for r in validity if r["set"].startswith(prefix)]
            if vals:
                out.append(range_claim(f"relative depth δ/Dz (eq. 7), {label}, cap-wide", "3–6 % for ETDRS",
                                       *PAPER_DELTA_OVER_DZ, min(vals), max(vals), note=notes[prefix]))
            field = [r["delta_over_dz_one_field"] for r in validity
                     if r["set"].startswith(prefix) and "delta_over_dz_one_field" in r]
            if field:
                out.append(range_claim(f"relative depth δ/Dz (eq. 7), {label}, one field as the paper measures it",
                                       "3–6 % for ETDRS", *PAPER_DELTA_OVER_DZ, min(field), max(field),
                                       note="the points one view sees, against the plane at their mean depth: "
                                            "the paper's quantity; small δ/Dz in one field does not make the "
                                            "four-view set affine (see notebook 02)"))
    out += _family_depth_claims(tables)
    out += _fig7_claims(tables)
    out += _fig8_claims(tables)
    out += _noise_only_claims(tables)
    out += _rho_claims(tables)
    out += _upgrade_form_claims(tables)
    out += _runtime_claims(tables)
    out += _table2_claims(tables)
    out += _added_claims(tables)
    table3 = _load(tables, "04_real_set_curvature", "table3")
    if table3:
        m = {k: float(np.mean([r[k] for r in table3])) for k in ("true_vertical_deg", "true_horizontal_deg",
                                                                  "persp_vertical_deg", "persp_horizontal_deg",
                                                                  "true_fovea_disc_deg", "persp_fovea_disc_deg")}
        out.append(Claim("table III: curvature vertical / horizontal on real sets", "25.1° / 19.5°",
                         f"rendered eyes: truth {m['true_vertical_deg']:.1f}° / {m['true_horizontal_deg']:.1f}°, "
                         f"persp-caba-ldu from images {m['persp_vertical_deg']:.1f}° / {m['persp_horizontal_deg']:.1f}°",
                         note="no real ETDRS sets offline; same magnitude because the chords span the region common "
                              "to four 30° views"))
        affine = [r for r in table3 if "affine_vertical_deg" in r]
        if affine:
            ok = [r for r in affine if not isinstance(r["affine_vertical_deg"], str)]
            shown = "; ".join(f"{r['eye']}: {r['affine_vertical_deg']:.1f}° / {r['affine_horizontal_deg']:.1f}° "
                              f"(truth {r['true_vertical_deg']:.1f}° / {r['true_horizontal_deg']:.1f}°)" for r in ok)
            near = [r for r in ok if abs(r["affine_vertical_deg"] - r["true_vertical_deg"]) <= 5.0
                    and abs(r["affine_horizontal_deg"] - r["true_horizontal_deg"]) <= 5.0]
            out.append(Claim("table III with the paper's own method (affine CABA-LDU, model by e2): curvature on "
                             "four-image sets", "25.1° / 19.5°",
                             f"upgrade collapsed on {len(affine) - len(ok)} of {len(affine)} rendered eyes"
                             + (f"; {shown}" if shown else ""),
                             accuracy=bool(len(near) == len(affine)),
                             note="accuracy: every eye within 5° of its truth; the perspective rows above are the "
                                  "project's route, not the paper's"))
        out.append(Claim("table III: fovea-optic disc angle", "14.1° ± 2.2° (anatomy 17.8°)",
                         f"truth {m['true_fovea_disc_deg']:.1f}°, persp-caba-ldu {m['persp_fovea_disc_deg']:.1f}°",
                         ordering="untested", accuracy="untested",
                         note="true by construction: the renderer is scaled to the anatomical angle, so agreement "
                              "with anatomy tests nothing; only the reconstruction's error against the rendered "
                              "truth is measured here"))
    out += _eyes_table2_claims(tables)
    out += _eye_optics_claims(tables)
    out += _through_eye_claims(tables)
    out += _fovea_disc_claims(tables)
    out += _stereo_claims(tables)
    out += _sequence_claims(tables)
    return out


def _fig7_claims(tables: Path) -> list[Claim]:
    """Fig. 7 / 7b: CABA below ABA, CABA-LDU below CABA, per family and setting, on the paired trials."""
    summary = _load(tables, "02_aba_caba_cabaldu", "e1_summary")
    if not summary:
        return []
    paired = _load(tables, "02_aba_caba_cabaldu", "e1_paired") or []
    methods = {r["method"] for r in summary}
    ldu_label = "CABA-LDU(5)" if "CABA-LDU(5)" in methods else "CABA-LDU(2)"  # the paper's synthetic runs: LDU(5)
    out = []
    for family in dict.fromkeys(r["family"] for r in summary):
        for distorted in (False, True):
            e1 = {m: _e1(summary, family, distorted, m) for m in ("ABA", "CABA", ldu_label)}
            cond = "noise and distortion" if distorted else "noise only"
            failed = min(e1["ABA"], e1["CABA"]) >= USABLE_E1
            note = ("both fail under perspective (affine misfit, upgrade collapse): the ordering carries no "
                    "information" if failed else "")
            collapsed = _collapse_note(summary, family, distorted, ("ABA", "CABA"))
            pairs = [("CABA", "ABA", f"fig. 7: e1 of CABA <= ABA ({family}, {cond})", "CABA below ABA",
                      [note, collapsed])]
            if distorted:
                pairs.append((ldu_label, "CABA", f"fig. 7b: e1 of CABA-LDU <= CABA ({family}, with distortion)",
                              "CABA-LDU below CABA", []))
            for lower, higher, claim, paper, notes in pairs:
                rows = [r for r in paired if r["family"] == family and r["distorted"] == distorted
                        and r["lower"] == lower and r["higher"] == higher]
                overall = next((r for r in rows if r["variance_px2"] == "all"), None)
                if overall is None:  # no trials: the pooled means, said so
                    out.append(ordering_claim(claim, paper, e1, lower, higher, usable_below=USABLE_E1,
                                              note="; ".join(filter(None, [*notes, "pooled means, no paired trials"]))))
                    continue
                against = [r["variance_px2"] for r in rows if r["variance_px2"] != "all" and r["verdict"] == "disagree"
                           and abs(r["mean_difference"]) >= E1_RESOLUTION]
                if against:
                    notes = [*notes, f"{lower} above {higher} beyond 2 SE at noise variance "
                                     f"{', '.join(f'{v:g}' for v in against)} px²"]
                out.append(paired_claim(claim, paper, comparison_of(overall), lower, higher, e1,
                                        usable_below=USABLE_E1, note="; ".join(filter(None, notes))))
    return out


def _fig8_claims(tables: Path) -> list[Claim]:
    """Fig. 8: the method with the prior (or the distortion update) better on most points of one trial."""
    out = []
    for r in _load(tables, "02_aba_caba_cabaldu", "fig8_shares") or []:
        comp = comparison_of(r)
        out.append(Claim(f"fig. 8: per-point error of {r['lower']} below {r['higher']} for most points ({r['family']})",
                         "most points", f"{r['share_lower']:.0%} of {r['n']} points; mean difference "
                         f"{comp.mean_difference:+.3g} ± {comp.standard_error:.2g} mm (SE)",
                         ordering=r["sign_verdict"],
                         note="one trial (the paper's figure): a description of it, not a test of the method"
                              + ("; an upgrade collapsed" if r.get("upgrade_collapsed") else "")))
    return out


#: The size of k the paper reports CABA-LDU(5) estimating on undistorted data ("1e-3 to 1e-4").
PAPER_NOISE_ONLY_K = 1e-3


def _noise_only_claims(tables: Path) -> list[Claim]:
    """The paper's noise-only check: on data without distortion CABA-LDU(5) estimates k near zero."""
    out = []
    for r in _load(tables, "02_aba_caba_cabaldu", "noise_only_k") or []:
        out.append(Claim(f"noise only: CABA-LDU(5) estimates no distortion on undistorted data ({r['family']})",
                         "k of 1e-3 to 1e-4", f"median max |k| {r['median_max_abs_k']:.3g} (|kc1| "
                         f"{r['median_abs_kc1']:.3g}), moving points by up to {r['median_largest_shift_px']:.3g} px",
                         accuracy=bool(r["median_max_abs_k"] <= PAPER_NOISE_ONLY_K),
                         note="medians over noise levels and trials; the shift says what the coefficients do"))
    return out


def _rho_claims(tables: Path) -> list[Claim]:
    """CABA below ABA at the paper's rho = 1, at the figures' rho, and at the best swept rho (optimistic)."""
    rho_rows = _load(tables, "02_aba_caba_cabaldu", "rho_sweep") or []
    out = []
    for family, noise in dict.fromkeys((r["family"], r["noise_px"]) for r in rho_rows):
        sel = [r for r in rho_rows if r["family"] == family and r["noise_px"] == noise]
        best = min(sel, key=lambda r: r["mean_e1_caba"])
        chosen = {"the paper's": next((r for r in sel if r["rho"] == PAPER_RHO), None),
                  "the figures'": next((r for r in sel if r["rho"] == DEFAULT_RHO), None), "the best swept": best}
        for which, r in chosen.items():
            if r is None or (which == "the best swept" and r["rho"] in (PAPER_RHO, DEFAULT_RHO)):
                continue
            claim = (f"fig. 7 at {which} prior weight rho = {r['rho']:g}: CABA <= ABA ({family}, noise {noise:g} px)")
            means = {"CABA": r["mean_e1_caba"], "ABA": r["mean_e1_aba"]}
            note = "chosen on these trials (optimistic)" if which == "the best swept" else ""
            if "paired_n" in r:
                comp = comparison_of(r, "paired_")
                out.append(paired_claim(claim, "CABA below ABA", comp, "CABA", "ABA", means, usable_below=USABLE_E1,
                                        note=note))
            else:
                out.append(ordering_claim(claim, "CABA below ABA", means, "CABA", "ABA", usable_below=USABLE_E1,
                                          note="; ".join(filter(None, [note, "pooled means, no paired trials"]))))
    return out


def _runtime_claims(tables: Path) -> list[Claim]:
    """The paper's run times: the ordering ABA < CABA < CABA-LDU and its ratios (6 : 15 : 55 s in Matlab)."""
    runtimes = _load(tables.parent / "benchmarks", "02_aba_caba_cabaldu", "runtimes")
    if not runtimes or len(runtimes) < 2:
        return []
    ours = [r["bundle_adjustment_s"] for r in runtimes]
    paper = [r["paper_matlab_s"] for r in runtimes]
    names = " < ".join(r["method"] for r in runtimes)
    # one significant digit: the ratios move between runs, the table should not
    ratio = " : ".join(f"{float(f'{v / ours[0]:.1g}'):g}" for v in ours)
    return [Claim(f"run times, 4 views x 300 points: {names}", f"{' : '.join(f'{v:g}' for v in paper)} s (Matlab), "
                  f"ratio 1 : {' : '.join(f'{v / paper[0]:.1f}' for v in paper[1:])}", f"ratio about {ratio}",
                  ordering=all(a < b for a, b in zip(ours, ours[1:])),
                  note="medians of the bundle adjustments in reports/benchmarks/02_aba_caba_cabaldu/runtimes.csv "
                       "(other hardware; the absolute times do not compare with 2009 Matlab)")]


def _eyes_table2_claims(tables: Path) -> list[Claim]:
    """Table II's selection on the six rendered eyes, per route (notebook 04)."""
    selection = _load(tables, "04_real_set_curvature", "table2_eyes_selection")
    out = []
    for route in dict.fromkeys(s["method"] for s in selection or []):
        sel = [s for s in selection if s["method"] == route]
        collapsed = sum(s["n_collapsed"] for s in sel)
        out.append(Claim(f"table II on rendered eyes ({route} route): e2 selects the distortion model", "LDU(2) "
                         "selected on the real sets", f"e2 picks the true model on {sum(s['e2_right'] for s in sel)} "
                         f"of {len(sel)} eyes, BIC on {sum(s['bic_right'] for s in sel)}",
                         note=(f"{collapsed} of {6 * len(sel)} affine fits collapsed; " if route == "affine" else "")
                              + "true model: the smallest of table I containing the eye's distortion"))
    return out


def _eye_optics_claims(tables: Path) -> list[Claim]:
    """Which distortion model the traced schematic eye's optics call for, per field width (notebook 08's answer).

    >>> rows = [{"field_deg": f, "view": v, "centre": c, "bic_pick_most_eyes": "LDU(2)", "ldu2_rms_exact_px_max": 0.01,
    ...          "ldu2_adequate": True, "noise_px": 0.25} for f in (30, 50) for v in ("centred", "off") for c in
    ...         ("exit pupil", "fitted")]
    >>> import json, tempfile; d = Path(tempfile.mkdtemp()); (d / "08_eye_optics_distortion").mkdir()
    >>> _ = (d / "08_eye_optics_distortion" / "answer.json").write_text(json.dumps(rows))
    >>> c = _eye_optics_claims(d)[0]; c.verdicts(), c.ours.startswith("BIC picks per field 30° / 50°")
    (('n/a', 'agree'), True)
    """
    answer = _load(tables, "08_eye_optics_distortion", "answer")
    if not answer:
        return []
    fields = list(dict.fromkeys(r["field_deg"] for r in answer))

    def part(view, centre):
        rows = [next(r for r in answer if (r["field_deg"], r["view"], r["centre"]) == (f, view, centre)) for f in fields]
        return (f"{view}, centre {centre}: " + " / ".join(r["bic_pick_most_eyes"] for r in rows) + "; LDU(2) misfit "
                + " / ".join(f"{r['ldu2_rms_exact_px_max']:.3g}" for r in rows) + " px")

    views = list(dict.fromkeys(r["view"] for r in answer))
    parts = [part(v, c) for c in ("exit pupil", "fitted") for v in views
             if any((r["view"], r["centre"]) == (v, c) for r in answer)]
    fitted = [r for r in answer if r["centre"] == "fitted"]
    held = [r for r in answer if r["centre"] == "exit pupil"]
    noise = answer[0]["noise_px"]
    return [Claim("(added) the distortion model that fits the eye's optics, per field width (ray-traced Navarro eye, "
                  "21-27 mm)", "open question; LDU(2) on its real sets",
                  f"BIC picks per field {' / '.join(f'{f:g}°' for f in fields)}: " + "; ".join(parts),
                  accuracy=bool(fitted) and all(r["ldu2_adequate"] for r in fitted),
                  note=f"accuracy: LDU(2)'s noise-free misfit at most the noise σ = {noise:g} px on every eye and view "
                       "with the projection centre fitted (as a reconstruction estimating each camera's centre can); "
                       f"with it held at the exit pupil LDU(2) is adequate on {sum(r['ldu2_adequate'] for r in held)} "
                       f"of {len(held)} field/view rows; e2 does not apply to a 2-D mapping fit; notebook 08")]


def _family_depth_claims(tables: Path) -> list[Claim]:
    """δ/Dz (eq. 7) of notebook 02's families that claim the paper's regime, over the four views."""
    families = _load(tables, "02_aba_caba_cabaldu", "families") or []
    return [range_claim(f"relative depth δ/Dz (eq. 7), {f['family']} (notebook 02's 'paper's regime'), one field",
                        "3–6 % for ETDRS", *PAPER_DELTA_OVER_DZ, f["delta_over_dz_one_field_min"],
                        f["delta_over_dz_one_field_max"],
                        note=f"camera {f['camera_from_centre_mm']:g} mm from the globe centre, "
                             f"{f['field_of_view_deg']:g}° field, the whole cap in every view; range over the four views")
            for f in families if f["family"].startswith("distant")]


def _upgrade_form_claims(tables: Path) -> list[Claim]:
    """Eq. 16 as Quan writes it (equal ratios, unknown shared intrinsics) beside the project's square-pixel form."""
    rows = _load(tables, "02_aba_caba_cabaldu", "upgrade_forms")
    if not rows:
        return []
    out = []
    for family in dict.fromkeys(r["family"] for r in rows):
        by = {r["form"]: r for r in rows if r["family"] == family}
        if set(by) != {"square_pixels", "equal_ratio"}:
            continue
        sq, eq = by["square_pixels"], by["equal_ratio"]
        comp = comparison_of(eq, "paired_")
        out.append(Claim(f"eq. 16 as written (Quan's equal ratios, shared unknown intrinsics) against the project's "
                         f"square-pixel form, CABA, {family}", "the paper's upgrade",
                         f"median e1 {eq['median_e1']:.4f} against {sq['median_e1']:.4f}, collapsed "
                         f"{eq['upgrade_collapse_fraction']:.0%} against {sq['upgrade_collapse_fraction']:.0%}, "
                         f"conditioning {eq['median_upgrade_conditioning']:.1e} against "
                         f"{sq['median_upgrade_conditioning']:.1e}, estimated pixel aspect {eq['median_pixel_aspect']:.3g}; "
                         + comp.text("equal-ratio", "square-pixel"),
                         note="not a claim of the paper: why the project's form differs. A fundus sensor has square "
                              "pixels; assuming so gives 8 constraints on four views instead of 6, and the small ETDRS "
                              "rotations need them (notebook 02)"))
    return out


#: Koch's fig. 5: the mean standard deviation of the fused depth, one view and all nine (mm), and with
#: estimated motion after nine views (about 1 mm).
KOCH_FIG5_MM = (3.5, 0.6, 1.0)


def _sequence_claims(tables: Path) -> list[Claim]:
    """Koch's fig. 5 on his terms: the fall of the fused depth's standard deviation as a factor over the
    views (his plotted quantity is the stated standard deviation, ours is beside the measured error),
    and what estimated motion costs against known poses (notebook 06)."""
    rows = _load(tables, "06_sequence_fusion", "fig5_depth_error")
    if not rows:
        return []
    known = [r for r in rows if r["poses"] == "known"]
    tracked = [r for r in rows if r["poses"] == "estimated"]
    one, last, moving = KOCH_FIG5_MM
    paper_fall = one / last
    sigma_fall = known[0]["rms_stated_sigma_mm"] / known[-1]["rms_stated_sigma_mm"]
    error_fall = known[0]["mean_error_mm"] / known[-1]["mean_error_mm"]
    falls = all(b["rms_stated_sigma_mm"] < a["rms_stated_sigma_mm"] for a, b in zip(known, known[1:]))
    n = len(known)
    out = [Claim(f"Koch fig. 5: the fused depth's standard deviation falls with the views (known poses, 1 -> {n})",
                 f"{one:g} mm -> {last:g} mm: x{paper_fall:.1f}",
                 f"stated sigma {known[0]['rms_stated_sigma_mm']:.2f} -> {known[-1]['rms_stated_sigma_mm']:.2f} mm: "
                 f"x{sigma_fall:.1f}; mean |error| {known[0]['mean_error_mm']:.2f} -> {known[-1]['mean_error_mm']:.2f} "
                 f"mm: x{error_fall:.1f}",
                 ordering=falls, accuracy=bool(sigma_fall >= paper_fall),
                 note=f"the fall is what transfers between cameras (Koch's one view: {one:g} mm, our rendered house: "
                      f"{known[0]['rms_stated_sigma_mm']:.2f} mm); independent errors would allow x{n ** 0.5:.1f}, "
                      "and ours are correlated between views (the same matcher's bias on the same surface: notebook 06's "
                      "error_correlation table), so the fall stops early; ordering: falls with every view")]
    if "mean_depth_mm" in known[-1]:
        relative = known[-1]["mean_error_mm"] / known[-1]["mean_depth_mm"]
        out.append(Claim(f"Koch: the fused depth error is below 1 per mille of the distance ({n} views, known poses)",
                         "below 1 per mille", f"{1000 * relative:.2f} per mille ({known[-1]['mean_error_mm']:.3f} mm at "
                         f"{known[-1]['mean_depth_mm']:.0f} mm)", accuracy=bool(relative < 1e-3),
                         note="mean absolute error over the mean depth of the vertices frame 0 created"))
    out += _fall_claims(tables, paper_fall)
    out += _closing_claims(tables)
    if tracked:
        penalty = tracked[-1]["mean_error_mm"] / known[-1]["mean_error_mm"]
        out.append(Claim(f"Koch fig. 5: estimated motion costs accuracy against known poses ({len(tracked)} views)",
                         f"about {moving:g} mm against {last:g} mm: x{moving / last:.1f}",
                         f"mean |error| {tracked[-1]['mean_error_mm']:.3f} mm against {known[-1]['mean_error_mm']:.3f} "
                         f"mm: x{penalty:.2f}",
                         ordering=bool(tracked[-1]["mean_error_mm"] >= known[-1]["mean_error_mm"] - 1e-9),
                         note="direct tracking chained frame to frame on exact renderings: the motion is nearly exact, "
                              "so the penalty is far smaller than Koch's"))
    return out


def through_eye_summary(tables: Path) -> dict:
    """Per focal length told, the summary of notebook 08's ``curvature_through_eye`` rows that ran.

    ``{focal: {errors, covered, n_reliable, n_reliable_outside, n}}``: the curvature errors (deg), the
    share inside the stated 95 % interval, the results called reliable and those of them outside it.
    """
    rows = [r for r in _load(tables, "08_eye_optics_distortion", "curvature_through_eye") or []
            if r["error_deg"] is not None]
    out = {}
    for focal in dict.fromkeys(r.get("focal", "paraxial") for r in rows):
        sel = [r for r in rows if r.get("focal", "paraxial") == focal]
        inside = [r["z"] is not None and abs(r["z"]) < 1.96 for r in sel]
        out[focal] = {"errors": [r["error_deg"] for r in sel], "covered": float(np.mean(inside)), "n": len(sel),
                      "n_reliable": sum(r["reliable"] for r in sel),
                      "n_reliable_outside": sum(r["reliable"] and not ok for r, ok in zip(sel, inside))}
    return out


def _through_eye_claims(tables: Path) -> list[Claim]:
    """Curvature of persp-caba-ldu on views traced through the schematic eye, per focal length told (notebook 08)."""
    out = []
    for focal, s in through_eye_summary(tables).items():
        errors = s["errors"]
        out.append(Claim(f"(added) curvature through the eye's optics, told the {focal} focal length: persp-caba-ldu on "
                         "the four ETDRS views traced through the Navarro eye (21-27 mm, 30-50° fields)",
                         "not tested (the paper's camera model: pinhole + LDU)",
                         f"mean error {np.mean(errors):+.1f}° (range {min(errors):+.1f} .. {max(errors):+.1f}°, too flat in "
                         f"{sum(e < 0 for e in errors)} of {len(errors)}); the 95 % interval covers in {s['covered']:.0%}; "
                         f"{s['n_reliable']} of {s['n']} called reliable, {s['n_reliable_outside']} of them outside their "
                         "interval", accuracy=bool(s["covered"] >= 0.9),
                         note="exact traced pixels plus noise; camera: the fundus camera's calibrated f, paraxial: the "
                              "pinhole inside the eye; the pinhole-plus-LDU model only approximates a camera looking "
                              "through the eye, and the project's nodal-point renderer cannot show it (notebook 08); "
                              "the commands name the camera-f range in every result of images from an eye "
                              "(retinalib.curvature.eye_optics)"))
    return out


def _fovea_disc_claims(tables: Path) -> list[Claim]:
    """Table III's fovea-disc angle measured through the traced eye, not built into a renderer (notebook 08)."""
    rows = _load(tables, "08_eye_optics_distortion", "fovea_disc") or []
    if not rows:
        return []
    angles = [r["fovea_disc_at_retina_centre_deg"] for r in rows]
    lo, hi = min(r["low_deg"] for r in rows), max(r["high_deg"] for r in rows)
    lengths = [r["axial_length_mm"] for r in rows]
    mm = [r["fovea_disc_on_retina_mm"] for r in rows]
    paper_mean, paper_sd = 14.1, 2.2
    return [Claim(f"(added) table III: fovea-optic disc angle through the traced eye ({rows[0]['visual_angle_deg']:g}° "
                  f"visual angle, Navarro eyes {min(lengths):g}-{max(lengths):g} mm)", "14.1° ± 2.2° (anatomy 17.8°)",
                  f"{min(angles):.1f}-{max(angles):.1f}° at the retina's centre ({lo:.1f}-{hi:.1f}° for the visual "
                  f"angle's ± 1 SD), the disc {min(mm):.1f}-{max(mm):.1f} mm from the fovea along the retina",
                  accuracy=bool(abs(float(np.mean(angles)) - paper_mean) <= 2.0 * paper_sd),
                  note="the visual angle between fovea and disc (Rohrschneider 2004) traced along the chief rays: "
                       "the optics magnify it; accuracy: the paper's mean within 2 of its SDs of ours. Neither the "
                       "paper's 14.1° nor its anatomical 17.8° is what the traced eye gives")]


def _closing_claims(tables: Path) -> list[Claim]:
    """Koch §4.3: the model grown at its open boundaries over views all round (notebook 06's closing_the_model)."""
    rows = _load(tables, "06_sequence_fusion", "closing_the_model") or []
    if len(rows) < 2:
        return []
    grown = [r for r in rows if r.get("step", "grown") == "grown"]
    last = rows[-1]
    quarter = max(1, (len(grown) - 1) // 4)
    falls = all(b["boundary_edges"] <= a["boundary_edges"] for a, b in zip(grown[::quarter], grown[quarter::quarter]))
    closed = last.get("step") == "gaps closed"
    before = grown[-1]
    return [Claim(f"Koch §4.3: surface fusion at open boundaries closes the model after views all round "
                  f"({len(grown) - 1} x {grown[1]['turn_deg']:g}°, known poses, exact depth with eq. 6's error)",
                  "a closed model",
                  f"{last['reference_covered']:.1%} of the true walls and roofs covered, {last['mesh_on_reference']:.1%} "
                  f"of the mesh on them; manifold {last['manifold']}, {last['overlapping_pairs']} overlapping pairs; "
                  + (f"grown: {before['boundary_edges']} open edges in {before['boundary_loops']} loops, "
                     f"{before.get('loops_off_rim', '?')} away from the never-seen bottom rim; after the gap closing "
                     f"({last['bridged']} bridged triangles): " if closed else "")
                  + f"{last['boundary_edges']} open edges in {last['boundary_loops']} loops, "
                    f"{last.get('loops_off_rim', last['boundary_loops'])} away from the bottom rim",
                  ordering=bool(falls),
                  accuracy=bool(last.get("loops_off_rim", last["boundary_loops"]) == 0
                                and last["overlapping_pairs"] == 0 and last["manifold"]
                                and last["reference_covered"] >= 0.95),
                  note="ordering: the open boundary shrinks every quarter turn; accuracy: no open loop away from the "
                       "bottom rim, manifold, no overlaps, >= 95 % covered. Growing alone leaves slits along the roof "
                       "ridge, which the down-looking rig never sees from both sides at once; the gap closing bridges "
                       "them between measured vertices (triangles no view measured, marked). Known poses and "
                       "near-exact depth only: with the matcher's depth (not rerun here) the boundary grew instead")]


def _fall_claims(tables: Path, paper_fall: float) -> list[Claim]:
    """Fig. 5's fall on a rig whose one view is near Koch's, and where the fall stops (notebook 06's fig5_fall)."""
    rows = _load(tables, "06_sequence_fusion", "fig5_fall") or []
    out = []
    koch = [r for r in rows if r["run"] == "Koch-like rig"]
    if koch:
        last = koch[min(8, len(koch) - 1)]
        falls = all(b["mean_error_mm"] < a["mean_error_mm"] for a, b in zip(koch, koch[1:]))
        out.append(Claim(f"Koch fig. 5 on his terms: one view near his 3.5 mm, the fall over {last['views']} views "
                         "(known poses)", f"x{paper_fall:.1f}",
                         f"one view: stated sigma {koch[0]['rms_stated_sigma_mm']:.2f} mm, mean |error| "
                         f"{koch[0]['mean_error_mm']:.2f} mm; fall of the error x{last['error_fall']:.2f}, of the stated "
                         f"sigma x{last['sigma_fall']:.2f} (sqrt(n) = {last['views'] ** 0.5:.1f})",
                         ordering=falls, accuracy=bool(last["sigma_fall"] >= paper_fall),
                         note=f"baseline {koch[0]['baseline_mm']:g} mm, {koch[0]['noise_grey']:g} grey levels of noise; "
                              "Koch's x5.8 exceeds the sqrt(n) that independent equal measurements allow; our stated "
                              f"sigma keeps half of each view's variance as common ({last['within_2_sigma']:.0%} of the "
                              "vertices within 2 sigma): cautious on a noise-dominated rig"))
    long = [r for r in rows if r["run"] == "long sequence"]
    if len(long) > 1:
        plateau = next(r for r in long if r["mean_error_mm"] <= 1.05 * long[-1]["mean_error_mm"])
        out.append(Claim(f"(added) where the fall of the fused error stops (default rig, {len(long)} views "
                         f"{long[0]['step_deg']:g}° apart, known poses)", "not in paper",
                         f"x{long[-1]['error_fall']:.2f} after {len(long)} views, within 5 % of that from view "
                         f"{plateau['views']} on (x{plateau['error_fall']:.2f}); sqrt(n) would be "
                         f"x{len(long) ** 0.5:.1f}",
                         note="what is left is the part of the matcher's error that every view repeats (notebook 06's "
                              "error_correlation table)"))
    return out


def _table2_claims(tables: Path) -> list[Claim]:
    e2 = _load(tables, "03_distortion_model_selection", "table2_e2")
    selection = _load(tables, "03_distortion_model_selection", "selection")
    if not (e2 and selection):
        return []
    out = []
    ldu_models = [k for k in e2[0] if k.startswith("LDU")]
    n_all = sum(s["all_ldu_beat_caba_e2"] for s in selection)
    out.append(Claim("table II: every LDU model beats CABA by e2", "all six sets",
                     f"{n_all} of {len(selection)} synthetic sets", ordering=n_all == len(selection),
                     note="a model that cannot express the true distortion does not help"))
    tangential = _load(tables, "03_distortion_model_selection", "tangential_paired") or []
    for r in (r for r in tangential if r["tangential_terms"]):
        comp = comparison_of(r)
        # "help little" holds unless the tangential model fits better than CABA beyond 2 SE
        out.append(Claim(f"table II: tangential models help little ({r['model']}, set '{r['set']}', which has "
                         "tangential terms)", "LDU(3), LDU(4) close to CABA",
                         f"log10 e2 {comp.text(r['model'], 'CABA', digits=2)}: its e2 "
                         f"{10 ** comp.mean_difference:.2f} x CABA's", ordering={"agree": "disagree", "disagree": "agree"}.get(comp.verdict, "inconclusive"),
                         note="paired over the set's trials; against the claim when the model fits better than CABA "
                              "beyond 2 SE (the factor says how much); the radial-only sets are no test, as a "
                              "tangential model cannot help there by construction (notebook 03's tangential_paired)"))
    paper_k = next((s for s in selection if s["set"] == "paper k"), None)
    if paper_k:
        out.append(Claim("table II: LDU(2) (kc1 only) is best", "LDU(2)",
                         f"e2 picks {paper_k['selected_by_e2']}, BIC picks {paper_k['selected_by_bic']} (synthetic "
                         "paper k)", ordering=paper_k["selected_by_e2"] == "LDU(2)",
                         note="on synthetic data with all five coefficients the full model is right; the paper's real "
                              "sets may have mostly kc1"))
    if selection and "selected_by_e2_as_written" in selection[0]:
        n_w = sum(s["e2_as_written_right"] for s in selection)
        out.append(Claim("table II with eq. 22 as written (sum of M^T Q M): selects the distortion model",
                         "the paper's criterion", f"picks the true model on {n_w} of {len(selection)} sets (the project's "
                         f"e2, RMS distance over R: {sum(s['e2_right'] for s in selection)})",
                         note="as written the sum is signed, grows with the points and is in squared units of each "
                              "reconstruction's own scale, so it cannot compare models; hence the project's form"))
    n_bic = sum(s["bic_right"] for s in selection)
    out.append(Claim("(added) BIC picks the smallest model containing the truth", "not in paper",
                     f"{n_bic} of {len(selection)} sets (e2: {sum(s['e2_right'] for s in selection)})",
                     note=f"models compared: CABA, {', '.join(ldu_models)}"))
    return out


def _added_claims(tables: Path) -> list[Claim]:
    out = []
    noise_rows = _load(tables, "03b_affine_vs_perspective", "error_vs_noise")
    if noise_rows:
        means = mean_by_method(noise_rows, "curvature_error_deg")
        out.append(Claim("(added) curvature error, affine vs calibrated perspective (ETDRS eye, paper's k)",
                         "not in paper (affine only)", ", ".join(f"{m} {v:.2f}°" for m, v in means.items()),
                         note="mean over noise levels and trials; notebook 03b"))
    coverage = _load(tables, "03b_affine_vs_perspective", "coverage")
    if coverage:
        hit = interval_coverage(coverage)
        out.append(Claim("(added) 95 % curvature interval of persp-caba-ldu covers the truth", "not in paper",
                         f"{hit:.0%} of {len(coverage)} trials", note="delta method from the Jacobian at the solution"))
    return out


def _stereo_claims(tables: Path) -> list[Claim]:
    out = []
    planes = _load(tables, "05_dense_stereo", "subpixel_accuracy")
    if planes:
        med = {w: float(np.median([r[f"rms_affine_{w}_px"] for r in planes])) for w in (9, 15, 19)}
        out.append(Claim("Koch 1995: sub-pixel accuracy of the affine patch matching", "0.05–0.1 px",
                         ", ".join(f"{v:.3f} px ({w}x{w})" for w, v in med.items()),
                         accuracy=max(med.values()) <= 0.1,
                         note="exact synthetic slanted planes, grey noise 0-2 levels; notebook 05"))
    moto = _load(tables, "05_dense_stereo", "motorcycle_metrics")
    if moto:
        by = {r["method"]: r for r in moto}
        sgbm = by.get("OpenCV SGBM")
        for mode, label in (("faithful", "faithful (+ affine matching)"), ("improved", "improved (8 paths + LR check)"),
                            ("improved, strict LR check", "improved, strict LR check")):
            ours = by.get(label)
            if not (ours and sgbm):
                continue
            met_bad2 = ours["bad_2_filled"] <= sgbm["bad_2_filled"] and ours["avgerr_filled"] <= sgbm["avgerr_filled"]
            met_bad05 = ours["bad_0.5_filled"] < sgbm["bad_0.5_filled"] - 1.0
            out.append(Claim(f"(added) Motorcycle filled bad-2 / avgerr / bad-0.5, {mode} vs OpenCV SGBM",
                             "not in paper",
                             f"{ours['bad_2_filled']:.1f} % / {ours['avgerr_filled']:.2f} px / "
                             f"{ours['bad_0.5_filled']:.1f} % vs {sgbm['bad_2_filled']:.1f} % / "
                             f"{sgbm['avgerr_filled']:.2f} px / {sgbm['bad_0.5_filled']:.1f} %; density "
                             f"{ours['density']:.2f} vs {sgbm['density']:.2f}",
                             note="target: bad-2 and avgerr no worse " + ("(reached)" if met_bad2 else "(not reached)")
                                  + ", bad-0.5 clearly better " + ("(reached)" if met_bad05 else "(not reached)")))
    return out


def write_reproduction_table(reports: Path) -> Path:
    """Write ``reports/tables/reproduction.md`` from the notebook tables; return its path."""
    tables = reports / "tables"
    rows = [c.row() for c in claims(tables)]
    lines = ["# Reproduction of the paper's quantitative claims", "",
             "Regenerated from the notebook tables by `retinalib.evaluation.reproduction`; do not edit by hand.", "",
             "*ordering*: does the order the paper claims hold (e.g. CABA's e1 below ABA's)? Between methods run "
             "on the same trials it is judged on the paired differences: *agree* only when the mean difference is "
             "beyond 2 standard errors in the paper's direction, *disagree* beyond 2 against it, *inconclusive* "
             "within (the data cannot tell the methods apart). *accuracy*: is the accuracy or value the paper "
             f"reports reached (for fig. 7, a usable shape: e1 < {USABLE_E1:g})? n/a: the claim makes no such "
             "statement; untested: our data cannot test it (the note says why).", "",
             "| claim | paper | ours | ordering | accuracy | note |", "|---|---|---|---|---|---|"]
    cell = lambda text: str(text).replace("|", "\\|")  # noqa: E731 - a |k| in a cell must not end it
    lines += ["| " + " | ".join(cell(r[k]) for k in ("claim", "paper", "ours", "ordering", "accuracy", "note")) + " |"
              for r in rows]
    tables.mkdir(parents=True, exist_ok=True)
    path = tables / "reproduction.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
