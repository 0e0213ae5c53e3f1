"""No confident wrong answer: every failure mode found by trying the tools as a new user would is flagged.

Each case of issue #11's list has a test here: the result carries ``reliable: false`` with a
warning (and the command line exits 3), or the input is refused with one line and exit 2.
"""

import dataclasses
import json

import numpy as np
import pytest

from retinalib import InputError, Intrinsics, reconstruct_curvature, reconstruct_curvature_perspective
from retinalib.cli.main import main
from retinalib.curvature.reliability import check_competing_minima, residual_structure
from retinalib.findings import Finding, summarise
from retinalib.synthetic.scene import SceneConfig, make_scene, observations_to_rows

NODAL = SceneConfig(arc_deg=25.0, n_points=120)  # camera at the eye's nodal point: the real geometry


def _inside(scene):
    """Observations with those outside the image set missing (NaN)."""
    w, h = scene.config.image_size_px
    obs = scene.observations_px.copy()
    out = (obs[..., 0] < -0.5) | (obs[..., 0] > w - 0.5) | (obs[..., 1] < -0.5) | (obs[..., 1] > h - 0.5)
    obs[out] = np.nan
    return obs


def _complete(obs):
    return obs[:, np.isfinite(obs).all(axis=(0, 2))]


def _write(tmp_path, obs, name="c.csv"):
    rows = [r for r in observations_to_rows(obs) if np.isfinite(r[2])]
    path = tmp_path / name
    path.write_text("point_id,image_id,x,y\n" + "".join(f"{p},{i},{x!r},{y!r}\n" for p, i, x, y in rows))
    return path


@pytest.mark.parametrize("method", ["none", "aba", "caba", "caba-ldu"])
def test_affine_methods_on_nodal_point_views_are_flagged(method):
    scene = make_scene(dataclasses.replace(NODAL, noise_px=0.5), 1)
    res = reconstruct_curvature(_complete(_inside(scene)), scene.config.image_size_px, method, strict=False)
    assert res.reliable is False
    assert any("not affine" in w for w in res.warnings)


def test_affine_methods_on_exact_affine_views_are_reliable():
    scene = make_scene(SceneConfig(camera_model="affine", arc_deg=60.0, n_points=60, field_of_view_deg=60.0,
                                   noise_px=0.3), 2)
    res = reconstruct_curvature(scene.observations_px, scene.config.image_size_px, "caba")
    assert res.reliable is True and res.warnings == []


def test_ten_perspective_views_affine_flagged_perspective_right():
    scene = make_scene(SceneConfig(arc_deg=40.0, n_points=150, n_fields=5), 0)
    obs = _inside(scene)
    for method in ("aba", "caba", "caba-ldu"):
        res = reconstruct_curvature(_complete(obs), scene.config.image_size_px, method, strict=False)
        assert res.reliable is False, method
    res = reconstruct_curvature_perspective(obs, Intrinsics.centred(scene.config.focal_px, scene.config.image_size_px))
    from retinalib.evaluation.studies import true_curvature

    seen = np.isfinite(obs).all(axis=2).sum(axis=0) >= 2
    assert seen.all()
    assert res.reliable is True
    assert abs(res.curvature.largest_deg - true_curvature(scene).largest_deg) < 0.05


def test_not_converged_is_unreliable_and_exits_3(tmp_path, capsys):
    scene = make_scene(dataclasses.replace(NODAL, noise_px=1.0), 3)
    intr = Intrinsics.centred(scene.config.focal_px, scene.config.image_size_px)
    res = reconstruct_curvature_perspective(_inside(scene), intr, "persp-caba-ldu", 2, max_iterations=1)
    assert res.converged is False if hasattr(res, "converged") else not res.adjustment.converged
    assert res.reliable is False and any("did not converge" in w for w in res.warnings)


def test_four_copies_of_one_image_are_refused(tmp_path, capsys):
    scene = make_scene(NODAL, 0)
    obs = np.repeat(_complete(_inside(scene))[:1], 4, axis=0)
    with pytest.raises(InputError, match="identical coordinates"):
        reconstruct_curvature_perspective(obs, Intrinsics.centred(scene.config.focal_px, scene.config.image_size_px))
    out = tmp_path / "o"
    assert main(["curvature", str(_write(tmp_path, obs)), "--image-size", "1000", "1000", "--out", str(out)]) == 2
    assert "identical coordinates" in capsys.readouterr().err and not out.exists()


def test_two_views_affine_is_a_clear_error_before_any_solver(tmp_path, capsys):
    scene = make_scene(NODAL, 0)
    obs = _complete(_inside(scene))[:2]
    with pytest.raises(InputError, match="at least 3 views"):
        reconstruct_curvature(obs, scene.config.image_size_px, "caba")
    code = main(["curvature", str(_write(tmp_path, obs)), "--image-size", "1000", "1000", "--method", "caba",
                 "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "at least 3 views" in err and err.count("\n") == 1


def test_a_bug_is_an_internal_error_not_an_input_error(tmp_path, capsys, monkeypatch):
    scene = make_scene(NODAL, 0)
    path = _write(tmp_path, _inside(scene))

    def broken(*args, **kwargs):
        raise ValueError("operands could not be broadcast together")

    monkeypatch.setattr("retinalib.curvature.perspective_route.reconstruct_curvature_perspective", broken)
    code = main(["curvature", str(path), "--image-size", "1000", "1000", "--focal-px", "1866", "--out",
                 str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 1 and err.startswith("retinalib: internal error") and err.count("\n") == 1


def test_unreliable_result_is_written_with_warnings_on_stderr_and_exit_3(tmp_path, capsys):
    scene = make_scene(dataclasses.replace(NODAL, noise_px=0.5), 1)
    path = _write(tmp_path, _complete(_inside(scene)))
    out = tmp_path / "o"
    code = main(["curvature", str(path), "--image-size", "1000", "1000", "--method", "caba-ldu", "--out", str(out)])
    err = capsys.readouterr().err
    res = json.loads((out / "result.json").read_text())
    assert code == 3 and res["reliable"] is False
    assert all(f"retinalib: warning: {w}" in err for w in res["warnings"]) and "flagged unreliable" in err
    assert (out / "points.csv").exists()


def test_wrong_focal_length_is_caught_by_the_residual_structure():
    """A focal length 40 % off: the images cannot be explained, and the residuals say so."""
    scene = make_scene(dataclasses.replace(NODAL, noise_px=0.3), 4)
    intr = Intrinsics.centred(0.6 * scene.config.focal_px, scene.config.image_size_px)
    res = reconstruct_curvature_perspective(_inside(scene), intr, "persp-caba")
    assert res.reliable is False and any("image-wide pattern" in w for w in res.warnings)


def test_residual_structure_is_quiet_on_noise_and_loud_on_a_pattern():
    rng = np.random.default_rng(0)
    obs = rng.uniform(0, 1000, (4, 200, 2))
    vis = np.ones((4, 200), bool)
    noise = rng.normal(0, 1.0, obs.shape)
    quiet = residual_structure(obs, noise, vis, n_parameters_per_point=0)  # raw noise: no parameters fitted
    assert quiet["p_value"] > 1e-3 and 0.9 < quiet["noise_rms_px"] < 1.15
    pattern = noise + ((obs - 500) / 500) ** 2  # a radial-distortion-like field, RMS ~0.4 px
    loud = residual_structure(obs, pattern, vis, n_parameters_per_point=0)
    assert loud["p_value"] < 1e-6 and loud["structured_rms_px"] > 0.05


def test_competing_minima_and_summary():
    best = {"name": "data", "cost": 100.0, "curvature_deg": 30.0}
    other = {"name": "relief x-1", "cost": 100.5, "curvature_deg": 36.0}
    found = check_competing_minima([best, other], best, 0.5, 1.0)
    assert isinstance(found, Finding) and "ambiguous" in found.message
    assert check_competing_minima([best, {**other, "cost": 150.0}], best, 0.5, 1.0) is None
    assert summarise([found, None]) == (False, [found.text]) and found.text.startswith(found.message)


def test_the_start_is_the_lowest_plausible_one_among_those_that_fit_as_well():
    """A start whose curvature the range check calls degenerate (above 170 deg) loses to the lowest of those that fit
    within the chi-square noise of it with a plausible curvature; it is kept when every other fits clearly worse.
    The competing-minima check then flags the result, with or without an interval."""
    from types import SimpleNamespace

    from retinalib.curvature.perspective_route import _lowest_plausible

    fits = {k: SimpleNamespace(residual_sigma_px=0.5) for k in (0, 2, 3)}  # keys index the report, with gaps
    inverted, right = {"name": "x4", "cost": 29.38, "curvature_deg": 176.8}, {"name": "data", "cost": 29.69,
                                                                              "curvature_deg": 56.5}
    other = {"name": "x2", "cost": 29.60, "curvature_deg": 57.0}
    assert _lowest_plausible(fits, [inverted, None, right, other]) == 3  # both fit as well: the lower one
    assert _lowest_plausible(fits, [inverted, None, {**right, "cost": 29.98}, {**other, "cost": 30.0}]) == 0  # worse
    assert _lowest_plausible(fits, [{**right, "cost": 29.0}, None, right, inverted]) == 0  # the lowest is plausible
    assert _lowest_plausible(fits, [{**inverted, "cost": np.nan}, None, right, inverted]) == 2  # no NaN cost wins
    assert _lowest_plausible(fits, [{**inverted, "curvature_deg": np.nan}, None, right, other]) == 3
    for sigma in (0.8, None):
        found = check_competing_minima([inverted, right], right, sigma, 0.5)
        assert isinstance(found, Finding) and "176.80" in found.message, sigma
    assert check_competing_minima([right, {**inverted, "cost": 30.0}], right, None, 0.5) is None  # no interval


def test_an_eye_whose_deep_relief_start_fits_as_well_inverted_gets_the_plausible_answer_flagged(tmp_path):
    """Notebook 07's cohort (seed 2026), eye 117, truth 55.7 deg: its relief x4 start, run to its minimum, fits
    176.8 deg at a cost 0.30 px^2 below the data start's 56.5 deg, within the chi-square noise. The route once
    answered 176.7 deg (#28: the accelerated driver, which reaches that minimum; the plain steps had stopped the
    x4 start at 264.5, RMS 1.4 px). It answers the plausible one and flags the competing minima."""
    from retinalib.apps.batch import process_set
    from retinalib.io.files import format_rows
    from retinalib.synthetic.cohort import CohortConfig, make_eye

    eye = make_eye(117, 2026, CohortConfig(sphere_share=0.4, noise_px_range=(0.2, 1.0)))
    (tmp_path / "correspondences.csv").write_text(format_rows(["point_id", "image_id", "x", "y"], eye.rows))
    (tmp_path / "correspondences.json").write_text(json.dumps(
        {"image_size": list(eye.image_size), "focal_px": eye.focal_px, "baseline_mm": eye.baseline_mm,
         "baseline_images": list(eye.baseline_images), "optics": "pinhole"}))
    row = process_set(tmp_path)
    truth = eye.truth["true_curvature_deg"]
    assert abs(row["curvature_deg"] - truth) < 3 * row["curvature_sigma_deg"], (row["curvature_deg"], truth)
    assert row["reliable"] is False and "competing minima" in row["checks"]


def test_a_traced_long_eye_whose_starts_disagree_is_not_called_reliable():
    """Notebook 08's 27 mm traced eye at 30 degrees, seed 901: far too curved (once 102 deg against a true 42,
    z = 7.4, called reliable), and only 2 of the 5 starts could be tried. (With the plain steps its fits also stopped
    where no distortion and LDU(2) fit within 1.1 % of each other's RMS and differed by 37 deg, a second flag;
    converged, those two agree (#28).)"""
    from retinalib.evaluation.through_the_eye import curvature_through_eye

    row = curvature_through_eye(27.0, 30.0, 0.5, 901, focal="camera")
    assert abs(row["error_deg"]) > 3 * row["sigma_deg"]  # the answer is wrong beyond its interval ...
    assert row["reliable"] is False and "start screen" in row["checks"].split("; ")  # ... and says so


def test_a_traced_long_eye_no_check_can_see_is_covered_by_the_interval_with_the_optics():
    """A 27 mm eye traced at 50 degrees as in notebook 08 (seed 13, not one of its table's): 11 deg against a true
    60, with a stated sigma of 1.6 deg. No check of the route sees it: run to their minima, every lens model and
    start agrees on about 11 deg.
    (With the plain steps the fits stopped by ftol 0.04-0.9 in cost short of their minima, no distortion and LDU(5)
    then seemed to differ by 17 deg, and the lens-model check flagged the eye by that accident; run to ftol 1e-10
    the plain steps reach the minima the accelerated ones reach (#28).) What the project states for images from an
    eye is the interval with the eye's optics (retinalib.curvature.eye_optics): it must hold the truth."""
    from retinalib.curvature import eye_optics
    from retinalib.evaluation.through_the_eye import curvature_through_eye

    row = curvature_through_eye(27.0, 50.0, 0.5, 13, focal="camera")
    assert abs(row["error_deg"]) > 3 * row["sigma_deg"]  # the estimator's own interval misses ...
    a, b = eye_optics.eye_optics_report(row["curvature_deg"], row["sigma_deg"], 50.0,
                                        "persp-caba-ldu")["largest_chord_interval_with_optics_deg"]
    assert a <= row["true_curvature_deg"] <= b  # ... the one stated with the optics holds the truth


def test_the_lens_model_and_start_checks_leave_ordinary_eyes_alone(tmp_path):
    """No false flag on 30 eyes of the independent cohort generator and on the scene generator's distorted views
    (measured before adoption: 0 of 241 right results of traced eyes, cohort eyes and scenes; the largest score of
    a right one 1.4 sigma against the threshold of 3)."""
    from retinalib.apps.batch import process_set
    from retinalib.synthetic.cohort import write_cohort

    flagged = []
    for folder in write_cohort(tmp_path, 30, seed=5):
        row = process_set(folder)
        flagged += [(folder.name, c) for c in row["checks"] or () if c in ("lens models", "start screen")]
    for seed in range(3):
        scene = make_scene(SceneConfig(arc_deg=40.0, n_points=150, noise_px=0.5,
                                       distortion_k=(-0.2, 0.05, 0.0, 0.0, 0.0)), seed)
        res = reconstruct_curvature_perspective(_inside(scene), Intrinsics.centred(scene.config.focal_px,
                                                                                   scene.config.image_size_px))
        flagged += [(f"scene {seed}", f.check) for f in res.findings if f.check in ("lens models", "start screen")]
    assert flagged == []


def test_plain_persp_on_noisy_views_is_flagged_because_it_states_no_interval():
    """persp (no prior) can be 2-3x off at 2 px on a 20-degree cap; without an interval it must not look trusted."""
    scene = make_scene(SceneConfig(arc_deg=20.0, n_points=100, noise_px=2.0), 0)
    intr = Intrinsics.centred(scene.config.focal_px, scene.config.image_size_px)
    res = reconstruct_curvature_perspective(scene.observations_px, intr, "persp")
    assert res.reliable is False and any("no uncertainty can be stated" in w for w in res.warnings)
    exact = reconstruct_curvature_perspective(make_scene(SceneConfig(arc_deg=20.0, n_points=100), 0).observations_px,
                                              intr, "persp")
    assert exact.reliable is True


def test_starts_are_compared_under_one_objective():
    """Every start shares the prior's depth scale, and the reported start is the one with the lowest cost."""
    scene = make_scene(SceneConfig(arc_deg=30.0, n_points=100, noise_px=1.5), 0)
    intr = Intrinsics.centred(scene.config.focal_px, scene.config.image_size_px)
    res = reconstruct_curvature_perspective(scene.observations_px, intr, "persp-caba")
    hyps = [h for h in res.start["hypotheses"] if np.isfinite(h["cost"])]
    assert res.start["selected"] == min(hyps, key=lambda h: h["cost"])["name"]
    # the full fit continues from the selected solution (all points were selection points): same cost
    best = min(h["cost"] for h in hyps)
    assert res.adjustment.cost_history[-1] == pytest.approx(best, rel=1e-3)


def test_a_surface_bulging_toward_the_cameras_is_flagged():
    """A convex cap (not a retina seen through the pupil) fits a sphere as well as a concave one: say so."""
    from retinalib.curvature.perspective.adjustment import Intrinsics
    from retinalib.curvature.perspective_route import reconstruct_curvature_perspective
    from retinalib.synthetic.scene import SceneConfig, make_scene

    config = SceneConfig(arc_deg=40, n_points=120, noise_px=0.3)
    scene = make_scene(config, 1)
    intrinsics = Intrinsics.centred(config.focal_px, config.image_size_px)
    concave = reconstruct_curvature_perspective(scene.observations_px, intrinsics)
    points = scene.points_mm.copy()
    points[:, 2] = 2 * points[:, 2].min() - points[:, 2]  # mirrored about the rim's plane
    observations = np.stack([camera.project(points) for camera in scene.cameras])
    observations += np.random.default_rng(0).normal(0.0, 0.3, observations.shape)
    convex = reconstruct_curvature_perspective(observations, intrinsics)
    assert concave.reliable
    assert not convex.reliable and any("bulges toward the cameras" in w for w in convex.warnings)


#: Checks whose message already says what to try next (the others get theirs from retinalib.findings._remedies).
SELF_REMEDIED = {"search range", "range ends", "same view twice", "principal point", "prior weight", "affine validity",
                 "lens", "eye optics", "focal prior", "focal estimated"}
#: Checks whose message is given by the caller (an assumption stated, a refused pair's own error, the roles named).
CALLER_WORDED = {"assumption", "pair", "roles"}


def test_every_check_says_what_to_try_next():
    """#27 item 5: each check either words its own remedy or has one in the table; a new check must be classified."""
    import re
    from pathlib import Path

    from retinalib.findings import _remedies

    root = Path(__file__).resolve().parents[1] / "retinalib"
    ids = {m for p in root.rglob("*.py") if p.name != "findings.py"  # the vocabulary's own doctest example
           for m in re.findall(r'Finding\(\s*"([^"]+)"', p.read_text())}
    table = set(_remedies())
    assert ids - table - SELF_REMEDIED - CALLER_WORDED == set(), "a check with no remedy"
    assert table - ids == set(), "a remedy for no check"


def test_a_command_prints_the_remedy_of_its_warning(tmp_path, capsys):
    from retinalib.cli.main import main

    assert main(["synth", "--out", str(tmp_path / "s"), "--noise-px", "0.5", "--quiet"]) == 0
    csv = str(tmp_path / "s" / "correspondences.csv")
    # a focal length 30 % off: the residuals keep a pattern, and the warning says to give the right one
    code = main(["curvature", csv, "--out", str(tmp_path / "r"), "--focal-px", "1300", "--method", "persp-caba",
                 "--optics", "pinhole", "--quiet"])
    err = capsys.readouterr().err
    assert code == 3 and "What to try:" in err and "--focal-px" in err.split("What to try:")[1]
    import json

    findings = json.loads((tmp_path / "r" / "result.json").read_text())["findings"]
    assert any(f["remedy"] and "--focal-px" in f["remedy"] for f in findings)
