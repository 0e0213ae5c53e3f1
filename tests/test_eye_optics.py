"""Notebook 08's fits of lens models to the traced eye (retinalib.evaluation.eye_optics)."""

import numpy as np
import pytest

from retinalib.curvature.model_selection import model_bic
from retinalib.errors import InputError
from retinalib.evaluation import eye_optics
from retinalib.synthetic.schematic_eye import SchematicEye


@pytest.fixture(scope="module")
def eye():
    return SchematicEye.navarro_1999()


@pytest.fixture(scope="module")
def samples(eye):
    return eye_optics.sample_mapping(eye_optics.view_through_eye(eye, 45.0), 120, np.random.default_rng(3))


def _synthetic(samples, model, focal_px, coefficients, rotation_vector=(0.0, 0.0, 0.0)):
    """Pixels that ``model`` itself makes of the sampled retinal points (the truth of a recovery test)."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_rotvec(rotation_vector).as_matrix() @ samples.rotation
    return eye_optics.model_pixels(model, focal_px, rot, samples.centre_mm, coefficients, samples)


def test_the_fit_recovers_a_known_ldu2_distortion_exactly(samples):
    truth_f, truth_kc1 = 1234.5, -0.08
    pixels = _synthetic(samples, "LDU(2)", truth_f, [truth_kc1], (1e-3, -2e-3, 5e-4))
    fit = eye_optics.fit_model("LDU(2)", samples, pixels)
    assert fit.converged and fit.rms_px < 1e-8
    assert fit.focal_px == pytest.approx(truth_f, rel=1e-6)
    assert fit.coefficients[0] == pytest.approx(truth_kc1, rel=1e-6)
    np.testing.assert_allclose(fit.rotation_vector, (1e-3, -2e-3, 5e-4), atol=1e-9)


def test_the_division_model_is_recovered_and_inverted_in_closed_form(samples):
    pixels = _synthetic(samples, "division", 1500.0, [0.15])
    fit = eye_optics.fit_model("division", samples, pixels)
    assert fit.coefficients[0] == pytest.approx(0.15, rel=1e-6) and fit.focal_px == pytest.approx(1500.0, rel=1e-6)
    u = np.array([[0.2, -0.3], [0.0, 0.0], [0.4, 0.1]])
    u_d = eye_optics.divide_normalised(u, 0.15)
    np.testing.assert_allclose(u_d / (1.0 + 0.15 * np.sum(u_d**2, axis=1, keepdims=True)), u, atol=1e-14)


def test_brown_conrady_through_opencv_is_ldu5(samples):
    """OpenCV's (k1, k2, p1, p2, k3) is LDU(5)'s kc1..kc5 reordered: same pixels, same fit."""
    kc = np.array([0.1, -0.05, 0.02, 0.003, -0.002])
    ours = _synthetic(samples, "LDU(5)", 1400.0, kc)
    opencv = _synthetic(samples, "Brown-Conrady", 1400.0, kc[[0, 1, 3, 4, 2]])
    np.testing.assert_allclose(ours, opencv, atol=1e-9)


@pytest.fixture(scope="module")
def studies(eye):
    """The traced eye at the widest field, centred and off-axis, the centre held at the exit pupil."""
    rng = np.random.default_rng(0)
    return {off: eye_optics.study_view(eye_optics.view_through_eye(eye, 50.0, off), 150, 0.25, rng)
            for off in (0.0, 8.0)}


@pytest.mark.parametrize("off_axis", [0.0, 8.0])
def test_residuals_fall_as_models_nest(studies, off_axis):
    study = studies[off_axis]
    for fits in (study.exact, study.noisy):
        for small, large in eye_optics.NESTED:
            assert fits[large].rms_px <= fits[small].rms_px * (1 + 1e-6) + 1e-9, (small, large)
    # Brown-Conrady and LDU(5) are one model: they reach the same residual
    assert study.exact["Brown-Conrady"].rms_px == pytest.approx(study.exact["LDU(5)"].rms_px, rel=1e-3, abs=1e-6)


def test_bic_rows_follow_model_bic_convention(studies):
    study = studies[0.0]
    n = len(study.samples.pixels)
    for row in study.rows():
        m = eye_optics.ldu_number(row["model"])
        if m is not None:
            assert row["bic"] == pytest.approx(model_bic(row["rms_noisy_px"], 2 * n, m), rel=1e-12)
    assert sorted(r["bic_rank"] for r in study.rows()) == list(range(1, len(eye_optics.FIT_MODELS) + 1))


@pytest.mark.parametrize("model, coefficients", [("pinhole", []), ("LDU(2)", [0.1]), ("LDU(4)", [0.004])])
def test_bic_picks_the_smaller_model_that_made_the_data(samples, model, coefficients):
    rng = np.random.default_rng(11)
    clean = _synthetic(samples, model, 1483.0, coefficients)
    noisy = clean + rng.normal(0.0, 0.25, clean.shape)
    scores = {m: eye_optics.fit_model(m, samples, noisy).bic() for m in eye_optics.FIT_MODELS}
    table_one = {m: v for m, v in scores.items() if m == "pinhole" or m.startswith("LDU")}
    assert min(table_one, key=table_one.get) == model
    # over every model: one as small (the division model mimics kc1 to first order, so it may tie with LDU(2))
    assert eye_optics.FIT_MODELS[min(scores, key=scores.get)] == eye_optics.FIT_MODELS[model]


def test_the_eye_adds_pincushion_distortion_against_its_exit_pupil_pinhole(studies):
    """Measured: traced pixels land further out than the exit pupil pinhole's (kc1 about +0.2, every field)."""
    for study in studies.values():
        assert eye_optics.distortion_kind(study) == "pincushion"
        assert 0.1 < study.exact["LDU(2)"].coefficients[0] < 0.3
    centred = studies[0.0]
    # measured: one radial coefficient leaves ~0.01 px on a centred 50-degree view, the pinhole ~2 px
    assert centred.exact["LDU(2)"].rms_px < 0.05 < 1.0 < centred.exact["pinhole"].rms_px
    # and off axis no model with its centre at the image centre removes it (measured ~1.3 px)
    assert min(f.rms_px for f in studies[8.0].exact.values()) > 0.5


@pytest.mark.slow
def test_a_fitted_centre_lies_behind_the_exit_pupil_and_needs_little_distortion(studies):
    fitted = eye_optics.refit(studies[0.0], "fitted")
    pinhole = fitted.exact["pinhole"]
    assert pinhole.rms_px < 0.05  # measured ~0.005 px: the centred view is nearly a pinhole
    assert 2.0 < pinhole.centre_mm[2] - fitted.samples.centre_mm[2] < 5.0  # measured ~3.4 mm deeper


def test_answer_rows_judge_ldu2_against_the_noise(studies):
    rows = []
    for off, study in studies.items():
        rows += [{"field_deg": 50, "axial_length_mm": 23.92, "view": f"off {off:g}", **r} for r in study.rows()]
    answer = {r["view"]: r for r in eye_optics.answer_rows(rows, 0.25)}
    assert answer["off 0"]["ldu2_adequate"] and not answer["off 8"]["ldu2_adequate"]
    assert answer["off 0"]["bic_pick_most_eyes"] in ("LDU(2)", "division")


def test_bad_inputs_are_refused(eye, samples):
    with pytest.raises(InputError, match="model must be one of"):
        eye_optics.fit_model("LDU(6)", samples)
    with pytest.raises(InputError, match="centre must be one of"):
        eye_optics.fit_model("LDU(2)", samples, centre="nodal")
    with pytest.raises(InputError, match="n_points"):
        eye_optics.sample_mapping(eye_optics.view_through_eye(eye, 30.0), 5, np.random.default_rng(0))
    with pytest.raises(InputError, match="noise_px"):
        eye_optics.study_view(eye_optics.view_through_eye(eye, 30.0), 50, 0.0, np.random.default_rng(0))


@pytest.mark.xfail(strict=True, reason="measured, told the paraxial focal length: -7.2 deg against a stated sigma of "
                   "0.15 deg, called reliable (notebook 08; with the camera's own focal length -1.4 deg): the pinhole-plus-"
                   "LDU model does not describe views through the eye's optics, so the estimators' own interval misses; "
                   "the interval the request layer states with the optics covers (tests/test_eye_optics_bias.py)")
def test_curvature_through_the_optics_lies_within_its_interval_or_is_flagged():
    """The estimator alone (no request layer, so no optics named): right within its pinhole interval, or flagged."""
    from retinalib.evaluation.through_the_eye import curvature_through_eye

    row = curvature_through_eye(None, 30.0, 0.0, 0, focal="paraxial")
    assert row["n_points"] >= 200 and row["failed"] is None
    assert abs(row["z"]) < 1.96 or not row["reliable"], row
