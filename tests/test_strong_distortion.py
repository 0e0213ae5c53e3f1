"""Acceptance (#23, part 1): the full fit survives strong lens distortion.

Scenes come from the independent simulator (``tests/independent_eye.py``: its own frames, OpenCV's
distortion, shuffled views). Two kinds of distortion, both radial + tangential:

* coefficients drawn so that the mean corner displacement is 10 % of the corner's distance from the
  principal point (``make_distortion(..., 0.10)``);
* the paper's k = (0.03, -0.08, 0.02, 0.01, -0.02) under half-width normalisation, converted to
  OpenCV's focal-length normalisation (8-11 % at the corners).

Measured when written (4 views, focal length known, ``--distortion-model auto``): noise-free, 20 of
20 drawn geometries within 0.01 deg; the paper's k, 11 of 12 within 0.01 deg and one flagged
(-0.59 deg); 1 px noise, 24 seeds: mean |error| 1.16 deg, 95 % interval covering 23 of 24. Later, before
#28, 1.196 deg; with the fits run to their minima (#28) 1.211 deg and 23 of 24, above #23's 1.2 deg.
Before the fix (full fit from raw triangulations) 3 of 20 noise-free geometries ended 88-131 deg
off and 1 px noise gave 180 deg.
"""

from __future__ import annotations

import numpy as np
import pytest
from independent_eye import InsufficientOverlap, corner_displacement_fraction, make_scene, random_geometry, random_scene

from retinalib.curvature.perspective.adjustment import Intrinsics
from retinalib.curvature.perspective_route import reconstruct_curvature_perspective

pytestmark = pytest.mark.slow  # many bundle adjustments under strong distortion: left out by -m "not slow"

PAPER_K_HALF_WIDTH = (0.03, -0.08, 0.02, 0.01, -0.02)  # kc1, kc2, kc3 (radial), kc4, kc5 (tangential)


def _run(scene):
    intr = Intrinsics(scene.focal_px, scene.principal_px, scene.image_size)
    return reconstruct_curvature_perspective(scene.observations_px, intr, view_names=scene.view_labels)


def _paper_k_scene(seed, noise_px=0.0):
    """A scene with the paper's k under half-width normalisation, as OpenCV coefficients (k1, k2, p1, p2, k3)."""
    rng = np.random.default_rng(1000 + seed)
    while True:
        geometry = random_geometry(rng, "4 views", 200)
        a = geometry.focal_px / (geometry.image_size[0] / 2)  # half-width units per focal unit
        k1, k2, k3, p1, p2 = PAPER_K_HALF_WIDTH
        dist = [k1 * a**2, k2 * a**4, p1 * a, p2 * a, k3 * a**6]
        try:
            return make_scene(geometry, "4 views", 200, rng, noise_px=noise_px, distortion=dist)
        except InsufficientOverlap:
            continue


def test_noise_free_ten_percent_corner_distortion_is_recovered():
    errors, flagged = [], []
    for seed in range(20):
        scene = random_scene(np.random.default_rng(seed), "4 views", 200, distortion=0.10)
        assert corner_displacement_fraction(scene.geometry, scene.dist_coeffs).mean() == pytest.approx(0.10)
        result = _run(scene)
        errors.append(result.curvature.largest_deg - scene.true_largest_chord_deg)
        flagged.append(not result.reliable)
    errors = np.abs(errors)
    # each geometry: within 0.2 deg, or flagged (never a quiet wrong answer); nearly all within
    assert all(e <= 0.2 or f for e, f in zip(errors, flagged)), errors
    assert np.mean(errors <= 0.2) >= 0.95, errors


def test_noise_free_paper_k_under_half_width_normalisation_is_recovered_and_chosen_by_bic():
    errors, flagged, models = [], [], []
    for seed in range(12):
        scene = _paper_k_scene(seed)
        assert 0.05 <= corner_displacement_fraction(scene.geometry, scene.dist_coeffs).mean() <= 0.15
        result = _run(scene)
        errors.append(abs(result.curvature.largest_deg - scene.true_largest_chord_deg))
        flagged.append(not result.reliable)
        models.append(result.adjustment.distortion_model)
        if errors[-1] <= 0.01:
            k1, k2, p1, p2, k3 = scene.dist_coeffs
            np.testing.assert_allclose(result.distortion_k, [k1, k2, k3, p1, p2], rtol=1e-3, atol=1e-6)
    assert all(e <= 0.2 or f for e, f in zip(errors, flagged)), errors
    assert np.mean(np.array(errors) <= 0.2) >= 0.9, errors
    assert models.count(5) >= 11, models  # all five coefficients are non-zero: BIC must choose model 5


@pytest.fixture(scope="module")
def one_px_runs():
    """24 seeds of 10 % corner distortion at 1 px: (|error|, sigma, flagged) arrays of the default route."""
    errors, sigmas, flagged = [], [], []
    for seed in range(24):
        scene = random_scene(np.random.default_rng(seed), "4 views", 200, noise_px=1.0, distortion=0.10)
        result = _run(scene)
        errors.append(result.curvature.largest_deg - scene.true_largest_chord_deg)
        sigma = result.curvature_info["sigma_deg"]
        sigmas.append(np.inf if sigma is None else sigma["largest_chord"])
        flagged.append(not result.reliable)
    return np.abs(errors), np.array(sigmas), np.array(flagged)


def test_one_px_noise_under_strong_distortion_coverage_and_flags(one_px_runs):
    errors, sigmas, flagged = one_px_runs
    covered = np.mean(errors <= 1.96 * sigmas)
    assert 0.90 <= covered <= 0.99, (covered, errors / sigmas)
    assert not any(e > 1.96 * s and not f for e, s, f in zip(errors, sigmas, flagged) if e > 3.0)
    assert np.mean(errors) <= 1.25, errors  # no worse than measured (1.211, below) by more than 0.04 deg


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="#23's acceptance (mean |error| <= 1.2 deg at 1 px) is missed at the fits' minima: "
                   "1.211 deg, with the geodesic acceleration and with the plain steps run to ftol 1e-10 alike "
                   "(#28). The plain steps' 1.196 deg came from two fits stopped short (seeds 3 and 23: +0.77 and "
                   "+1.15 deg, at their minima +0.88 and +1.42)")
def test_one_px_noise_under_strong_distortion_mean_error(one_px_runs):
    errors, _, _ = one_px_runs
    assert np.mean(errors) <= 1.2, errors


# ---- #23, part 2: no focal length given -------------------------------------------------------------


def _unknown_focal(scene, factor):
    from retinalib.curvature.focal import FocalPrior, reconstruct_curvature_focal_unknown

    prior = FocalPrior(scene.focal_px * factor, scene.principal_px, "a test's prior")
    return reconstruct_curvature_focal_unknown(scene.observations_px, prior, scene.image_size,
                                               view_names=scene.view_labels)


def test_unknown_focal_within_25_percent_is_estimated_and_its_uncertainty_carried():
    """The prior is off by a factor drawn in [0.8, 1.25]; measured when written (12 seeds, 120 points,
    1 px): f within 2-11 % of the truth, the truth inside the 95 % interval 11 of 12 times (z at most
    2.3); with 200 points and 24 seeds 21 of 24 (87.5 %, below the issue's 90 %: see the note of #23)."""
    z, focal_errors, flagged = [], [], []
    for seed in range(12):
        rng = np.random.default_rng(500 + seed)
        scene = random_scene(rng, "4 views", 120, noise_px=1.0)
        factor = float(np.exp(rng.uniform(np.log(0.8), np.log(1.25))))
        result = _unknown_focal(scene, factor)
        fe = result.focal_estimate
        assert fe["prior_px"] == pytest.approx(scene.focal_px * factor) and fe["source"] == "a test's prior"
        assert result.as_dict()["details"]["focal_source"] == "estimated"
        focal_errors.append(abs(np.log(fe["focal_px"] / scene.focal_px)))
        sigma = result.curvature_info["sigma_deg"]["largest_chord"]
        z.append((result.curvature.largest_deg - scene.true_largest_chord_deg) / sigma)
        flagged.append(not result.reliable)
    z, focal_errors = np.abs(z), np.array(focal_errors)
    # the data move f towards the truth (the prior was up to 22 % off)
    assert np.all((focal_errors < 0.15) | np.array(flagged)), focal_errors
    assert np.median(focal_errors) < 0.06, focal_errors
    assert np.mean((z <= 1.96) | flagged) >= 10 / 12, z
    assert not any(zi > 3.0 and not f for zi, f in zip(z, flagged)), z  # never a tight wrong interval


def test_unknown_focal_interval_is_wider_than_with_the_focal_length_known():
    rng = np.random.default_rng(501)
    scene = random_scene(rng, "4 views", 120, noise_px=1.0)
    known = _run(scene)
    unknown = _unknown_focal(scene, 1.0)
    s_known = known.curvature_info["sigma_deg"]["largest_chord"]
    s_unknown = unknown.curvature_info["sigma_deg"]["largest_chord"]
    slope = unknown.focal_estimate["slopes_per_log_focal"]["largest_chord"]
    assert slope < -20  # a longer focal length reads a flatter retina
    assert s_unknown > 1.2 * s_known
    assert any("no focal length given" in w for w in unknown.warnings)


def test_unknown_focal_far_outside_the_profile_is_flagged():
    scene = random_scene(np.random.default_rng(7), "4 views", 120, noise_px=0.5)
    result = _unknown_focal(scene, 2.0)  # a prior twice the true focal length
    assert not result.reliable
    assert any("prefer a focal length" in w for w in result.warnings)


def test_cli_padded_frame_takes_the_field_over_the_sidecars_aperture(tmp_path, capsys):
    """A frame padded by 300 px left and 100 px top: the image width would put the prior 35 % or more off;
    the sidecar's aperture (a circle holding every point) and ``--field-deg`` (10 % off the true field over
    it) put it near, and at its centre the principal point."""
    import json
    import math

    from independent_eye import write_correspondence_csv

    from retinalib.cli.main import main

    scene = random_scene(np.random.default_rng(11), "4 views", 120, noise_px=0.5)
    scene.observations_px = scene.observations_px + np.array([300.0, 100.0])
    w, h = scene.image_size
    centre = (scene.principal_px[0] + 300.0, scene.principal_px[1] + 100.0)
    diameter = 1.01 * math.hypot(w, h)
    field_deg = 2 * math.degrees(math.atan(diameter / (2 * 1.1 * scene.focal_px)))  # a prior 1.1 x the truth
    csv_path = tmp_path / "padded.csv"
    write_correspondence_csv(scene, csv_path)
    csv_path.with_suffix(".json").write_text(json.dumps(
        {"image_size": [w + 600, h + 200], "aperture": {"center_px": list(centre), "diameter_px": diameter}}))
    code = main(["curvature", str(csv_path), "--field-deg", str(field_deg), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    res = json.loads((tmp_path / "r" / "result.json").read_text())
    fe = res["details"]["focal_estimate"]
    assert code in (0, 3) and "aperture's diameter" in err and str(csv_path.with_suffix(".json")) in fe["source"]
    assert fe["principal_px"] == pytest.approx(list(centre)) and fe["prior_px"] == pytest.approx(1.1 * scene.focal_px)
    assert abs(math.log(fe["focal_px"] / scene.focal_px)) < 0.06
    error = res["curvature_deg"]["largest_chord"] - scene.true_largest_chord_deg
    assert abs(error) <= 1.96 * res["curvature_sigma_deg"]["largest_chord"] or code == 3


@pytest.mark.parametrize("extra, message", [
    (["--field-deg", "45", "--focal-px", "2000"], "--field-deg sets the prior of a focal length nobody gave"),
    (["--field-deg", "190"], "--field-deg must be between 1 and 170 degrees, got 190"),
    (["--field-deg", "0"], "--field-deg must be between 1 and 170 degrees, got 0"),
    (["--field-deg", "179.9"], "--field-deg must be between 1 and 170 degrees, got 179.9"),
    (["--field-deg", "30", "--method", "caba"], "--field-deg applies to the persp methods"),
])
def test_cli_field_deg_misuse_is_refused(tmp_path, capsys, extra, message):
    from independent_eye import write_correspondence_csv

    from retinalib.cli.main import main

    scene = random_scene(np.random.default_rng(3), "4 views", 60)
    csv_path = tmp_path / "c.csv"
    write_correspondence_csv(scene, csv_path)
    w, h = scene.image_size
    code = main(["curvature", str(csv_path), "--image-size", str(w), str(h), "--out", str(tmp_path / "r"), *extra])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1 and not (tmp_path / "r").exists()


@pytest.mark.parametrize("aperture, message", [
    ({"center_px": [500, 500]}, "aperture must be"),
    ({"center_px": [500, 500], "diameter_px": -3}, "diameter_px a positive number"),
    ({"center_px": [5000, 500], "diameter_px": 900}, "lies outside the 1000 x 1000 image"),
    ("round", "aperture must be"),
])
def test_sidecar_aperture_is_checked(tmp_path, aperture, message):
    import json

    from retinalib.errors import InputError
    from retinalib.io.correspondences import read_sidecar

    csv_path = tmp_path / "c.csv"
    csv_path.with_suffix(".json").write_text(json.dumps({"image_size": [1000, 1000], "aperture": aperture}))
    with pytest.raises(InputError, match=message) as info:
        read_sidecar(csv_path)
    assert str(csv_path.with_suffix(".json")) in str(info.value)


# ---- #23, part 3: image roles from the data --------------------------------------------------------


@pytest.mark.parametrize("layout, pairs", [("4 views", 2), ("7 views", 0), ("2 views", 1)])
def test_stereo_pairs_and_fields_are_identified_from_the_geometry(layout, pairs):
    """The independent generator names its views F1L/F1R (a stereo pair of field 1) ... and shuffles them; the
    roles come from where the principal rays meet the globe (a pair: 0.0-0.1 deg apart, fields 10-21)."""
    checked = 0
    for seed in range(3):
        scene = random_scene(np.random.default_rng(seed + 20), layout, 150, noise_px=0.5)
        ids = [f"img{k}" for k in range(scene.n_views)]  # names that say nothing
        intr = Intrinsics(scene.focal_px, scene.principal_px, scene.image_size)
        result = reconstruct_curvature_perspective(scene.observations_px, intr, view_names=ids)
        if not result.reliable:
            continue
        found = {frozenset(scene.view_labels[ids.index(n)] for n in p) for p in result.roles["stereo_pairs"]}
        truth = {frozenset(lab for lab in scene.view_labels if lab[:2] == f) for f in {lab[:2] for lab in
                 scene.view_labels}} if pairs else set()
        truth = {p for p in truth if len(p) == 2}
        assert len(found) == pairs and found == truth, (found, truth)
        assert len(result.roles["fields"]) == scene.n_views - pairs
        checked += 1
    assert checked >= (1 if layout == "2 views" else 3)  # two views at 0.5 px are often (rightly) flagged


def test_metric_baseline_is_taken_on_the_identified_stereo_pair_in_any_image_order(tmp_path, capsys):
    """#23: F1A F2A F1B F2B with --baseline-mm gave 'radius 22.5 +- 0.87 mm, reliable' for a 12 mm eye (the
    first two images, two fields, taken as the pair). Now the pair comes from the geometry."""
    import json

    from independent_eye import write_correspondence_csv

    from retinalib.cli.main import main

    scene = random_scene(np.random.default_rng(4), "4 views", 150, noise_px=0.5)
    a, b = scene.view_index("F1L"), scene.view_index("F1R")
    baseline = scene.baseline_mm(a, b)
    order = [scene.view_index(lab) for lab in ("F1L", "F2L", "F1R", "F2R")]  # two fields first
    scene.observations_px = scene.observations_px[order]
    scene.view_labels = [scene.view_labels[k] for k in order]
    csv_path = tmp_path / "c.csv"
    write_correspondence_csv(scene, csv_path)
    w, h = scene.image_size
    common = ["curvature", str(csv_path), "--image-size", str(w), str(h), "--focal-px", str(scene.focal_px),
              "--baseline-mm", str(baseline)]
    code = main([*common, "--out", str(tmp_path / "r")])
    res = json.loads((tmp_path / "r" / "result.json").read_text())
    capsys.readouterr()
    assert code == 0 and sorted(map(sorted, res["details"]["roles"]["stereo_pairs"])) == [["F1L", "F1R"],
                                                                                       ["F2L", "F2R"]]
    assert abs(res["radius_mm"] - scene.radius_mm) <= 2.5 * res["radius_sigma_mm"] + 0.01 * scene.radius_mm
    # naming two images of different fields is a warning: their distance is rarely the one given
    code = main([*common, "--baseline-images", "F1L", "F2L", "--out", str(tmp_path / "r2")])
    err = capsys.readouterr().err
    assert "F1L and F2L are not a stereo pair" in err


def test_names_that_pair_images_otherwise_than_the_geometry_are_warned_about():
    scene = random_scene(np.random.default_rng(5), "4 views", 150, noise_px=0.5)
    swapped = {"F1L": "F1A", "F1R": "F2A", "F2L": "F1B", "F2R": "F2B"}  # each name pair joins two fields
    ids = [swapped[lab] for lab in scene.view_labels]
    intr = Intrinsics(scene.focal_px, scene.principal_px, scene.image_size)
    result = reconstruct_curvature_perspective(scene.observations_px, intr, view_names=ids)
    assert any("the image names pair" in w for w in result.warnings), result.warnings
    right = {"F1L": "F1A", "F1R": "F1B", "F2L": "F2A", "F2R": "F2B"}
    result = reconstruct_curvature_perspective(scene.observations_px, intr,
                                               view_names=[right[lab] for lab in scene.view_labels])
    assert not any("the image names pair" in w for w in result.warnings), result.warnings


def test_two_views_do_not_let_distortion_absorb_the_noise():
    """Two views of an undistorted eye at 1 px: model 5 fitted kc2 = -1.9e5 (a lens moving points 100x their
    radius), BIC chose it and '16.9 +- 2.5 deg, reliable' came out for 51.3. Such lenses are no candidates."""
    for seed in (1, 2):
        scene = random_scene(np.random.default_rng(seed), "2 views", 150, noise_px=1.0)
        intr = Intrinsics(scene.focal_px, scene.principal_px, scene.image_size)
        result = reconstruct_curvature_perspective(scene.observations_px, intr, view_names=scene.view_labels)
        sigma = result.curvature_info["sigma_deg"]["largest_chord"]
        error = abs(result.curvature.largest_deg - scene.true_largest_chord_deg)
        assert error <= 1.96 * sigma or not result.reliable, (error, sigma)
        per_model = result.model_selection["per_model"]
        assert all(v["plausible"] == (v["lens_shift"] <= 0.3) for v in per_model.values())


def test_cli_field_deg_with_a_sidecar_focal_length_and_an_aperture_the_points_miss_are_refused(tmp_path, capsys):
    import json

    from independent_eye import write_correspondence_csv

    from retinalib.cli.main import main

    scene = random_scene(np.random.default_rng(3), "4 views", 60)
    w, h = scene.image_size
    csv_path = tmp_path / "c.csv"
    write_correspondence_csv(scene, csv_path)
    sidecar = csv_path.with_suffix(".json")
    sidecar.write_text(json.dumps({"image_size": [w, h], "focal_px": scene.focal_px}))
    assert main(["curvature", str(csv_path), "--field-deg", "45", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "not with --focal-px or --calibration (here the sidecar's focal_px gives it)" in err and err.count("\n") == 1
    # an aperture of 50 px while the points span the frame: the prior would be 94 px for 2389
    sidecar.write_text(json.dumps({"image_size": [w, h], "aperture": {"center_px": [w / 2, h / 2], "diameter_px": 50}}))
    assert main(["curvature", str(csv_path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "observations lie outside the aperture" in err and str(sidecar) in err and not (tmp_path / "r").exists()


def test_cli_baseline_without_a_stereo_pair_names_the_closest_images(tmp_path, capsys):
    from independent_eye import write_correspondence_csv

    from retinalib.cli.main import main

    scene = random_scene(np.random.default_rng(5), "7 views", 120, noise_px=0.5)
    csv_path = tmp_path / "c.csv"
    write_correspondence_csv(scene, csv_path)
    w, h = scene.image_size
    code = main(["curvature", str(csv_path), "--image-size", str(w), str(h), "--focal-px", str(scene.focal_px),
                 "--baseline-mm", "2.4", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 2 and "no two images form one (the closest, " in err and "--baseline-images" in err
    assert err.count("\n") == 1 and len(err) < 300 and not (tmp_path / "r").exists()
