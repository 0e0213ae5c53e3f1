"""The eye's optics named in every curvature of images from an eye (#26, item 4; retinalib.curvature.eye_optics)."""

import csv
import json

import numpy as np
import pytest

from retinalib.cli.main import main
from retinalib.curvature import eye_optics
from retinalib.curvature.request import CurvatureOptions, curvature_from_csv
from retinalib.errors import InputError
from retinalib.evaluation.through_the_eye import curvature_through_eye

TABLE = eye_optics.__file__.rsplit("/retinalib/", 1)[0] + \
    "/reports/tables/08_eye_optics_distortion/curvature_through_eye.csv"


def test_the_named_ranges_are_the_committed_measurement():
    """MEASURED_BIAS_DEG is what notebook 08's table gives: regenerating the table with another answer fails here."""
    with open(TABLE, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert eye_optics.bias_ranges(rows) == eye_optics.MEASURED_BIAS_DEG


def test_ranges_between_and_beyond_the_measured_fields():
    assert eye_optics.bias_range_deg(30.2)[0] == eye_optics.MEASURED_BIAS_DEG[30.0]
    (lo, hi), how = eye_optics.bias_range_deg(40.0)
    a, b = eye_optics.MEASURED_BIAS_DEG[30.0]
    c, d = eye_optics.MEASURED_BIAS_DEG[45.0]
    assert (lo, hi) == (min(a, c), max(b, d)) and "30° and 45°" in how
    assert eye_optics.bias_range_deg(20.0) == (eye_optics.MEASURED_BIAS_DEG[30.0],
                                               "measured at 30°, the nearest measured field to 20°")
    assert eye_optics.bias_range_deg(60.0)[0] == eye_optics.MEASURED_BIAS_DEG[50.0]
    report = eye_optics.eye_optics_report(25.0, 1.0, 30.0, "persp-caba-ldu")
    lo, hi = eye_optics.MEASURED_BIAS_DEG[30.0]
    # an angle of the largest chord is at least 0
    assert report["largest_chord_interval_with_optics_deg"] == pytest.approx([max(0.0, 25.0 - hi - 1.96),
                                                                              25.0 - lo + 1.96])


@pytest.mark.parametrize("axial_mm, seed", [(21.0, 5001), (25.0, 5002)])
def test_the_interval_with_the_optics_covers_a_traced_eye(axial_mm, seed):
    """Fresh seeds through the traced eye (30° field, 0.5 px, 200 points), not those the ranges were measured on: the
    interval with the optics holds the truth. Measured: 21 mm, error +5.1 deg with a stated sigma of 2.2 (its own
    checks flag it); 25 mm, error -8.5 with sigma 4.8 (called reliable). Two draws only: notebook 08's table is the
    measurement, this checks that the range read off it is not narrower than a new eye needs."""
    row = curvature_through_eye(axial_mm, 30.0, 0.5, seed, n_points=200)
    assert row["failed"] is None
    report = eye_optics.eye_optics_report(row["curvature_deg"], row["sigma_deg"], 30.0, "persp-caba-ldu")
    a, b = report["largest_chord_interval_with_optics_deg"]
    assert a <= row["true_curvature_deg"] <= b


#: Eyes between and beside the measured ones (21, 23, 25, 27 mm), the measured fields, seeds the table did not use.
UNMEASURED_EYES_MM = (22.0, 23.92, 24.5, 26.0)


@pytest.mark.slow
def test_the_interval_stated_with_the_optics_covers_90_to_99_percent_of_unmeasured_eyes():
    """The acceptance of #26 item 4 for images from an eye: the interval the result states with the optics (the
    summary line's, result.json's ``eye_optics``) holds the true curvature in 90-99 % of the reliable results, on
    traced eyes the named ranges were not read off (4 axial lengths x 30/45/50 degrees x 5 seeds, 0.5 px, 300
    points). Measured: 45 of 49 (92 %); the pinhole interval alone 47 %; 11 of the 60 runs failed or were flagged."""
    covered, pinhole, flagged = [], [], 0
    for axial_mm in UNMEASURED_EYES_MM:
        for field in (30.0, 45.0, 50.0):
            for s in range(5):
                row = curvature_through_eye(axial_mm, field, 0.5, 5000 + 97 * s + int(10 * axial_mm) + int(field))
                if row["failed"] is not None or not row["reliable"]:
                    flagged += 1
                    continue
                a, b = eye_optics.eye_optics_report(row["curvature_deg"], row["sigma_deg"], field,
                                                    "persp-caba-ldu")["largest_chord_interval_with_optics_deg"]
                covered.append(a <= row["true_curvature_deg"] <= b)
                pinhole.append(abs(row["z"]) < 1.96)
    assert len(covered) >= 40, flagged
    assert 0.90 <= np.mean(covered) <= 0.99, (np.mean(covered), len(covered))
    assert np.mean(pinhole) < 0.7  # why the optics are named: the pinhole interval alone misses most


def _scene_csv(folder, optics=None):
    """A ``retinalib synth`` set (its sidecar says "pinhole"), its sidecar's optics replaced by ``optics``."""
    assert main(["synth", "--out", str(folder), "--noise-px", "0.5", "--quiet"]) == 0
    path = folder / "correspondences.csv"
    sidecar = json.loads(path.with_suffix(".json").read_text())
    assert sidecar.pop("optics") == "pinhole"
    if optics is not None:
        sidecar["optics"] = optics
    path.with_suffix(".json").write_text(json.dumps(sidecar))
    return path


def test_images_from_an_eye_carry_the_bias_and_pinhole_ones_do_not(tmp_path, capsys):
    path = _scene_csv(tmp_path / "e")
    result, _ = curvature_from_csv(path)
    assert result.eye_optics is not None and any(f.check == "eye optics" and not f.critical for f in result.findings)
    assert result.reliable  # named, not flagged: no check can tell the bias from the eye's shape
    d = result.as_dict()
    lo, hi = eye_optics.MEASURED_BIAS_DEG[30.0]
    est = d["curvature_deg"]["largest_chord"]
    a, b = d["eye_optics"]["largest_chord_interval_with_optics_deg"]
    assert a < est - hi and b > est - lo
    plain, _ = curvature_from_csv(path, CurvatureOptions(optics="pinhole"))
    assert plain.eye_optics is None and not any(f.check == "eye optics" for f in plain.findings)
    # the sidecar may say it; an option overrides the sidecar
    pinhole = _scene_csv(tmp_path / "p", optics="pinhole")
    assert curvature_from_csv(pinhole)[0].eye_optics is None
    assert curvature_from_csv(pinhole, CurvatureOptions(optics="eye"))[0].eye_optics is not None
    # the command line: the range in the summary, the warning on stderr, exit 0
    out = tmp_path / "out"
    assert main(["curvature", str(path), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "with the eye's optics" in captured.out and "eye's own optics bias" in captured.err
    assert json.loads((out / "result.json").read_text())["eye_optics"]["bias_deg"] == [lo, hi]


def test_a_bad_optics_is_refused(tmp_path, capsys):
    with pytest.raises(InputError, match="optics"):
        CurvatureOptions(optics="lens")
    path = _scene_csv(tmp_path / "b", optics="spectacles")
    assert main(["curvature", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "optics must be" in err[0] and not (tmp_path / "o").exists()
    assert np.isfinite(eye_optics.camera_field_deg(1866.0, 1000))


def test_fovea_disc_angle_through_the_traced_eye():
    """#26 item 6: the fovea-disc angle from the optics, not from the renderer's scaling. The visual angle of 15.5 deg
    traced through the Navarro eyes puts the disc 3.8-5.1 mm from the fovea along the retina (anatomy: about 4-5 mm,
    growing with the globe), 20.6-21.6 deg at the retina's centre: above the 17.8 deg the paper calls anatomical and
    its 14.1 ± 2.2 measured."""
    from retinalib.evaluation.through_the_eye import fovea_disc_rows

    rows = fovea_disc_rows()
    by = {r["axial_length_mm"]: r for r in rows}
    assert 4.0 <= by[23.0]["fovea_disc_on_retina_mm"] <= 5.0 and 4.0 <= by[25.0]["fovea_disc_on_retina_mm"] <= 5.0
    distances = [r["fovea_disc_on_retina_mm"] for r in rows]
    assert distances == sorted(distances)  # a longer eye's larger globe spreads the same visual angle further
    for r in rows:
        assert r["low_deg"] < r["fovea_disc_at_retina_centre_deg"] < r["high_deg"]
        # the retinal angle is larger than the visual one (the eye's optics magnify), the fovea's offset barely matters
        assert r["fovea_disc_at_retina_centre_deg"] > r["visual_angle_deg"] + 3.0
        assert abs(r["fovea_disc_at_retina_centre_deg"] - r["fovea_on_axis_deg"]) < 0.3
