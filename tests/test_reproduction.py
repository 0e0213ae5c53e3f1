"""The claims records of the reproduction table: each rule can fail, and a failed rule says "disagree"."""

import json

from retinalib.evaluation.reproduction import Claim, claims, ordering_claim, range_claim, write_reproduction_table


def _summary_row(family, distorted, method, e1):
    return {"family": family, "distortion": distorted, "method": method, "mean_e1": e1}


def _write_tables(root, summary):
    folder = root / "tables" / "02_aba_caba_cabaldu"
    folder.mkdir(parents=True)
    (folder / "e1_summary.json").write_text(json.dumps(summary))
    validity = root / "tables" / "01_synthetic_sphere"
    validity.mkdir(parents=True)
    (validity / "affine_validity.json").write_text(json.dumps([{"set": "40 deg", "delta_over_dz": 0.11},
                                                               {"set": "40 deg", "delta_over_dz": 0.06}]))


def test_ordering_and_accuracy_are_judged_separately():
    holds = ordering_claim("c", "A below B", {"A": 0.05, "B": 0.06}, "A", "B", usable_below=0.1)
    inverted = ordering_claim("c", "A below B", {"A": 0.07, "B": 0.06}, "A", "B", usable_below=0.1)
    inaccurate = ordering_claim("c", "A below B", {"A": 0.5, "B": 0.6}, "A", "B", usable_below=0.1)
    assert holds.verdicts() == ("agree", "agree")
    assert inverted.verdicts() == ("disagree", "agree")
    assert inaccurate.verdicts() == ("agree", "disagree")
    assert Claim("c", "p", "o").verdicts() == ("n/a", "n/a")
    assert range_claim("d", "3-6 %", 0.03, 0.06, 0.05, 0.07).verdicts() == ("n/a", "disagree")


def test_claims_come_from_the_notebook_tables(tmp_path):
    summary = []
    for distorted in (False, True):
        summary += [_summary_row("good", distorted, "ABA", 0.02), _summary_row("good", distorted, "CABA", 0.01),
                    _summary_row("good", distorted, "CABA-LDU(5)", 0.005),
                    _summary_row("inverted", distorted, "ABA", 0.02), _summary_row("inverted", distorted, "CABA", 0.03),
                    _summary_row("inverted", distorted, "CABA-LDU(5)", 0.04)]
    _write_tables(tmp_path, summary)
    found = {c.claim: c for c in claims(tmp_path / "tables")}
    assert found["fig. 7: e1 of CABA <= ABA (good, noise only)"].verdicts() == ("agree", "agree")
    assert found["fig. 7: e1 of CABA <= ABA (inverted, noise only)"].verdicts() == ("disagree", "agree")
    assert found["fig. 7b: e1 of CABA-LDU <= CABA (inverted, with distortion)"].ordering is False
    assert found["relative depth δ/Dz (eq. 7), ETDRS-sized 40° cap, cap-wide"].accuracy is False  # 6-11 % is outside 3-6 %
    text = write_reproduction_table(tmp_path).read_text()
    assert "| claim | paper | ours | ordering | accuracy | note |" in text
    assert "| fig. 7: e1 of CABA <= ABA (inverted, noise only) | CABA below ABA | CABA 0.0300, ABA 0.0200 | disagree | " \
           "agree |" in text


def test_paired_evidence_reads_inconclusive_within_noise_and_disagree_against():
    """#25: a difference within its standard error is no evidence; a consistent one against the claim disagrees."""
    import numpy as np

    from retinalib.evaluation.evidence import PairedComparison

    rng = np.random.default_rng(7)
    scene = rng.uniform(0.02, 0.08, 200)  # the trials' own difficulty, shared by both methods
    noise = rng.normal(0, 0.002, (2, 200))
    same = PairedComparison.of(scene + noise[0], scene + noise[1])
    worse = PairedComparison.of(scene + 0.001 + noise[0], scene + noise[1])
    better = PairedComparison.of(scene - 0.001 + noise[0], scene + noise[1])
    assert same.verdict == "inconclusive" and abs(same.mean_difference) < 2 * same.standard_error
    assert worse.verdict == "disagree" and better.verdict == "agree"
    assert PairedComparison.of([0.1], [0.2]).verdict == "inconclusive"  # one pair: no standard error
    ties = PairedComparison.of([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert ties.verdict == "inconclusive" and ties.n_lower == 0


def test_paired_table_matches_runs_by_level_and_trial():
    from retinalib.evaluation.evidence import paired_table

    rows = []
    for var in (0.0, 4.0):
        for seed in range(6):
            base = 0.01 * seed + var
            rows += [{"family": "f", "distorted": False, "variance_px2": var, "seed": seed, "method": "ABA",
                      "e1": base + 0.01},
                     {"family": "f", "distorted": False, "variance_px2": var, "seed": seed, "method": "CABA",
                      "e1": base + (0.001 * seed if var else -0.001 * (seed + 1))}]
    rows = rows[::-1]  # order does not matter: runs are matched on (level, trial)
    rows.pop()  # a run missing for one method drops its pair
    table = {r["variance_px2"]: r for r in paired_table(rows, (("CABA", "ABA"),))}
    assert set(table) == {"all", 0.0, 4.0}
    assert table[4.0]["n"] == 6 and table[4.0]["verdict"] == "agree"  # CABA lower by 0.004-0.01 in every pair
    assert table[0.0]["n"] == 5 and table["all"]["n"] == 11


def test_fig7_claims_use_the_paired_table_when_there_is_one(tmp_path):
    summary = []
    for distorted in (False, True):
        summary += [_summary_row("f", distorted, "ABA", 0.0467), _summary_row("f", distorted, "CABA", 0.0457),
                    _summary_row("f", distorted, "CABA-LDU(5)", 0.03)]
    _write_tables(tmp_path, summary)
    paired = [{"family": "f", "distorted": d, "lower": lo, "higher": hi, "variance_px2": v, "n": 110,
               "mean_difference": md, "standard_error": 0.0018, "n_lower": 61,
               "verdict": "inconclusive" if abs(md) < 0.0036 else ("agree" if md < 0 else "disagree")}
              for d in (False, True) for lo, hi, md in (("CABA", "ABA", -0.0010), ("CABA-LDU(5)", "CABA", 0.009))
              for v in ("all", 7.5)]
    (tmp_path / "tables" / "02_aba_caba_cabaldu" / "e1_paired.json").write_text(json.dumps(paired))
    found = {c.claim: c for c in claims(tmp_path / "tables")}
    pooled_agrees = found["fig. 7: e1 of CABA <= ABA (f, noise only)"]
    assert pooled_agrees.verdicts() == ("inconclusive", "agree")  # pooled means say 0.0457 < 0.0467
    assert "CABA - ABA = -0.0010 ± 0.0018 (SE, n = 110; CABA lower in 61)" in pooled_agrees.ours
    against = found["fig. 7b: e1 of CABA-LDU <= CABA (f, with distortion)"]
    assert against.ordering == "disagree" and "above CABA beyond 2 SE at noise variance 7.5 px²" in against.note


def test_fig7_claims_do_not_read_an_order_into_two_exact_recoveries(tmp_path):
    """Noise-free affine runs recover the shape to ~1e-14: CABA 2e-14 above ABA there, beyond its 2 SE of 8e-15, is
    rounding and is not noted as an ordering against the claim; a real one at 7.5 px² still is."""
    summary = [_summary_row("f", d, m, e1) for d in (False, True)
               for m, e1 in (("ABA", 0.0467), ("CABA", 0.0457), ("CABA-LDU(5)", 0.03))]
    _write_tables(tmp_path, summary)
    paired = [{"family": "f", "distorted": False, "lower": "CABA", "higher": "ABA", "variance_px2": v, "n": n,
               "mean_difference": md, "standard_error": se, "n_lower": 2, "verdict": verdict}
              for v, n, md, se, verdict in (("all", 20, -0.001, 0.0002, "agree"), (0.0, 10, 2.3e-14, 4e-15, "disagree"),
                                            (7.5, 10, 0.004, 0.001, "disagree"))]
    (tmp_path / "tables" / "02_aba_caba_cabaldu" / "e1_paired.json").write_text(json.dumps(paired))
    note = {c.claim: c for c in claims(tmp_path / "tables")}["fig. 7: e1 of CABA <= ABA (f, noise only)"].note
    assert "beyond 2 SE at noise variance 7.5 px²" in note and "0 px" not in note and ", 7.5" not in note


def test_koch_fig5_is_judged_by_the_fall_not_by_the_one_view_level(tmp_path):
    """#25: 0.33 mm from one view already 'met' the 0.6 mm of nine; the claim is the fall (x5.8)."""
    folder = tmp_path / "tables" / "06_sequence_fusion"
    folder.mkdir(parents=True)

    def rows(poses, first, last, n=9):
        return [{"poses": poses, "views": k + 1, "mean_error_mm": first + (last - first) * k / (n - 1),
                 "rms_stated_sigma_mm": 2 * (first + (last - first) * k / (n - 1))} for k in range(n)]

    (folder / "fig5_depth_error.json").write_text(json.dumps(rows("known", 0.33, 0.15) + rows("estimated", 0.33, 0.16)))
    found = {c.claim: c for c in claims(tmp_path / "tables")}
    fall = found["Koch fig. 5: the fused depth's standard deviation falls with the views (known poses, 1 -> 9)"]
    assert fall.verdicts() == ("agree", "disagree") and "x2.2" in fall.ours  # it falls, but 2.2x, not 5.8x
    (folder / "fig5_depth_error.json").write_text(json.dumps(rows("known", 3.5, 0.5) + rows("estimated", 3.5, 1.0)))
    found = {c.claim: c for c in claims(tmp_path / "tables")}
    assert found["Koch fig. 5: the fused depth's standard deviation falls with the views (known poses, 1 -> 9)"] \
        .verdicts() == ("agree", "agree")
    assert found["Koch fig. 5: estimated motion costs accuracy against known poses (9 views)"].ordering is True


def test_noise_only_and_fig8_rows_and_a_table_that_stays_a_table(tmp_path):
    import re

    folder = tmp_path / "tables" / "02_aba_caba_cabaldu"
    folder.mkdir(parents=True)
    (folder / "noise_only_k.json").write_text(json.dumps([
        {"family": "affine_90", "median_abs_kc1": 0.011, "median_max_abs_k": 0.062, "median_largest_shift_px": 20.6},
        {"family": "quiet", "median_abs_kc1": 1e-4, "median_max_abs_k": 5e-4, "median_largest_shift_px": 0.1}]))
    (folder / "fig8_shares.json").write_text(json.dumps([
        {"family": "affine_90", "lower": "CABA", "higher": "ABA", "share_lower": 0.49, "n": 300,
         "mean_difference": -0.00064, "standard_error": 0.00023, "n_lower": 147, "sign_verdict": "inconclusive"}]))
    found = {c.claim: c for c in claims(tmp_path / "tables")}
    assert found["noise only: CABA-LDU(5) estimates no distortion on undistorted data (affine_90)"].accuracy is False
    assert found["noise only: CABA-LDU(5) estimates no distortion on undistorted data (quiet)"].accuracy is True
    fig8 = found["fig. 8: per-point error of CABA below ABA for most points (affine_90)"]
    assert fig8.verdicts() == ("inconclusive", "n/a") and "49% of 300 points" in fig8.ours
    text = write_reproduction_table(tmp_path).read_text()
    rows = [line for line in text.splitlines() if line.startswith("| noise only")]
    assert rows and all(len(re.findall(r"(?<!\\)\|", line)) == 7 for line in rows)  # six cells: |k| is escaped
