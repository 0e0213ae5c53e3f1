"""The reproduction table: each quantitative claim of the paper the notebooks test, the paper's value, ours.

Built from the tables the notebooks write (never by hand), as ``reports/tables/reproduction.md``.
Each claim is a small record (:class:`Claim`) with two separate verdicts: whether the *ordering*
the paper claims holds (CABA below ABA, ...) and whether the *accuracy* it reports is reached
(a usable e1, a value inside the paper's range). A claim can hold in one sense and fail in the
other; disagreements stay in the table with the reason.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from retinalib.curvature.affine.bundle import DEFAULT_RHO
from retinalib.io.files import atomic_write_text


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


@dataclass(frozen=True)
class Claim:
    """One claim of the paper against our number; ``None`` for a verdict the claim does not make.

    >>> Claim("x", "A below B", "A 1, B 2", ordering=True, accuracy=False).verdicts()
    ('agree', 'disagree')
    """

    claim: str
    paper: str
    ours: str
    ordering: bool | None = None  # does the ordering the paper claims hold?
    accuracy: bool | None = None  # is the accuracy / value the paper reports reached?
    note: str = ""

    def verdicts(self) -> tuple[str, str]:
        return tuple("n/a" if v is None else ("agree" if v else "disagree") for v in (self.ordering, self.accuracy))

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
                out.append(range_claim(f"relative depth δ/Dz (eq. 7), {label}, cap-wide", "3–6 % for ETDRS", 0.0,
                                       0.065, min(vals), max(vals), note=notes[prefix]))
            field = [r["delta_over_dz_one_field"] for r in validity
                     if r["set"].startswith(prefix) and "delta_over_dz_one_field" in r]
            if field:
                out.append(range_claim(f"relative depth δ/Dz (eq. 7), {label}, one field as the paper measures it",
                                       "3–6 % for ETDRS", 0.0, 0.065, min(field), max(field),
                                       note="the points one view sees, against the plane at their mean depth: "
                                            "the paper's quantity; small δ/Dz in one field does not make the "
                                            "four-view set affine (see notebook 02)"))
    summary = _load(tables, "02_aba_caba_cabaldu", "e1_summary")
    if summary:
        methods = {r["method"] for r in summary}
        ldu_label = "CABA-LDU(5)" if "CABA-LDU(5)" in methods else "CABA-LDU(2)"  # the paper's synthetic runs: LDU(5)
        for family in dict.fromkeys(r["family"] for r in summary):
            for distorted in (False, True):
                e1 = {m: _e1(summary, family, distorted, m) for m in ("ABA", "CABA", ldu_label)}
                cond = "noise and distortion" if distorted else "noise only"
                failed = min(e1["ABA"], e1["CABA"]) >= USABLE_E1
                note = ("both fail under perspective (affine misfit, upgrade collapse): the ordering carries no "
                        "information" if failed else "")
                collapsed = _collapse_note(summary, family, distorted, ("ABA", "CABA"))
                out.append(ordering_claim(f"fig. 7: e1 of CABA <= ABA ({family}, {cond})", "CABA below ABA", e1,
                                          "CABA", "ABA", usable_below=USABLE_E1,
                                          note="; ".join(filter(None, (note, collapsed)))))
                if distorted:
                    close = e1["CABA"] * 0.95 < e1[ldu_label] <= e1["CABA"]
                    out.append(ordering_claim(f"fig. 7b: e1 of CABA-LDU <= CABA ({family}, with distortion)",
                                              "CABA-LDU below CABA", e1, ldu_label, "CABA", usable_below=USABLE_E1,
                                              note="equal within 5 %" if close else ""))
    rho_rows = _load(tables, "02_aba_caba_cabaldu", "rho_sweep")
    for family, noise in dict.fromkeys((r["family"], r["noise_px"]) for r in rho_rows or []):
        sel = [r for r in rho_rows if r["family"] == family and r["noise_px"] == noise]
        best = min(sel, key=lambda r: r["mean_e1_caba"])
        at_default = next((r["mean_e1_caba"] for r in sel if r["rho"] == DEFAULT_RHO), float("nan"))
        out.append(ordering_claim(f"fig. 7, the prior's weight rho swept: best CABA <= ABA ({family}, noise "
                                  f"{noise:g} px)", "CABA below ABA",
                                  {"CABA": best["mean_e1_caba"], "ABA": best["mean_e1_aba"]}, "CABA", "ABA",
                                  usable_below=USABLE_E1,
                                  note=f"best of the swept rho, chosen on these trials (optimistic): rho = "
                                       f"{best['rho']:g}; at the default rho = {DEFAULT_RHO:g}: CABA {at_default:.4f}"))
    runtimes = _load(tables.parent / "benchmarks", "02_aba_caba_cabaldu", "runtimes")
    if runtimes:
        for r in runtimes:  # rounded to a bound so that the table is identical between runs
            bound = next(b for b in (0.01, 0.1, 1.0, 10.0, np.inf) if r["bundle_adjustment_s"] < b)
            out.append(Claim(f"run time of {r['method']}, 4 views x 300 points", f"{r['paper_matlab_s']:.0f} s (Matlab)",
                             f"under {bound:g} s", accuracy=bool(bound <= r["paper_matlab_s"]),
                             note="medians in reports/benchmarks/02_aba_caba_cabaldu/runtimes.csv; other hardware"))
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
        out.append(Claim("table III: fovea-optic disc angle", "14.1° ± 2.2° (anatomy 17.8°)",
                         f"truth {m['true_fovea_disc_deg']:.1f}°, persp-caba-ldu {m['persp_fovea_disc_deg']:.1f}°",
                         note="renderer scaled to the anatomical angle"))
    out += _eyes_table2_claims(tables)
    out += _stereo_claims(tables)
    out += _sequence_claims(tables)
    return out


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


def _sequence_claims(tables: Path) -> list[Claim]:
    """Koch's fig. 5: depth error against the number of views fused (notebook 06)."""
    rows = _load(tables, "06_sequence_fusion", "fig5_depth_error")
    if not rows:
        return []
    known = [r for r in rows if r["poses"] == "known"]
    tracked = [r for r in rows if r["poses"] == "estimated"]
    falls = all(b["mean_error_mm"] < a["mean_error_mm"] for a, b in zip(known, known[1:]))
    return [Claim(f"Koch fig. 5: fused depth error with known poses, 1 -> {len(known)} views", "3.5 mm -> 0.6 mm",
                  f"{known[0]['mean_error_mm']:.2f} mm -> {known[-1]['mean_error_mm']:.2f} mm (mean absolute error)",
                  ordering=falls, accuracy=bool(known[-1]["mean_error_mm"] <= 0.6),
                  note="rendered house, our camera is sharper than Koch's (one-view error "
                       f"{known[0]['mean_error_mm']:.2f} mm against 3.5 mm); ordering: falls with every view"),
            Claim(f"Koch fig. 5: with estimated motion, {len(tracked)} views", "about 1 mm",
                  f"{tracked[-1]['mean_error_mm']:.2f} mm", ordering=bool(
                      tracked[-1]["mean_error_mm"] >= known[-1]["mean_error_mm"] - 1e-9),
                  accuracy=bool(tracked[-1]["mean_error_mm"] <= 1.0),
                  note="ordering: estimated poses cost accuracy against known ones; direct tracking chained frame "
                       "to frame")]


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
    radial = [r for r in e2 if r["set"] in ("low-order radial", "full radial", "paper k")]
    helps = [float(np.mean([r["CABA"] / r[m] for r in radial])) for m in ("LDU(3)", "LDU(4)")]
    out.append(Claim("table II: tangential models help little", "LDU(3), LDU(4) close to CABA",
                     f"e2 gain CABA/LDU(3) {helps[0]:.2f}x, CABA/LDU(4) {helps[1]:.2f}x on radial sets",
                     ordering=max(helps) < 2.0))
    paper_k = next((s for s in selection if s["set"] == "paper k"), None)
    if paper_k:
        out.append(Claim("table II: LDU(2) (kc1 only) is best", "LDU(2)",
                         f"e2 picks {paper_k['selected_by_e2']}, BIC picks {paper_k['selected_by_bic']} (synthetic "
                         "paper k)", ordering=paper_k["selected_by_e2"] == "LDU(2)",
                         note="on synthetic data with all five coefficients the full model is right; the paper's real "
                              "sets may have mostly kc1"))
    n_bic = sum(s["bic_right"] for s in selection)
    out.append(Claim("(added) BIC picks the smallest model containing the truth", "not in paper",
                     f"{n_bic} of {len(selection)} sets (e2: {sum(s['e2_right'] for s in selection)})",
                     note=f"models compared: CABA, {', '.join(ldu_models)}"))
    return out


def _added_claims(tables: Path) -> list[Claim]:
    out = []
    noise_rows = _load(tables, "03b_affine_vs_perspective", "error_vs_noise")
    if noise_rows:
        methods = list(dict.fromkeys(r["method"] for r in noise_rows))
        means = {m: float(np.mean([r["curvature_error_deg"] for r in noise_rows if r["method"] == m])) for m in methods}
        out.append(Claim("(added) curvature error, affine vs calibrated perspective (ETDRS eye, paper's k)",
                         "not in paper (affine only)", ", ".join(f"{m} {v:.2f}°" for m, v in means.items()),
                         note="mean over noise levels and trials; notebook 03b"))
    coverage = _load(tables, "03b_affine_vs_perspective", "coverage")
    if coverage:
        hit = float(np.mean([abs(r["z"]) < 1.96 for r in coverage]))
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
             "*ordering*: does the order the paper claims hold (e.g. CABA's e1 below ABA's)? *accuracy*: is the "
             f"accuracy or value the paper reports reached (for fig. 7, a usable shape: e1 < {USABLE_E1:g})? "
             "n/a: the claim makes no such statement.", "",
             "| claim | paper | ours | ordering | accuracy | note |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['claim']} | {r['paper']} | {r['ours']} | {r['ordering']} | {r['accuracy']} | {r['note']} |"
              for r in rows]
    tables.mkdir(parents=True, exist_ok=True)
    path = tables / "reproduction.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
