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
