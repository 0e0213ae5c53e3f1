"""The predictions of the notebooks' "Try it yourself" exercises, checked through the library.

Each test reproduces one exercise's change with the notebook's own parameter values (read from
its ``parameters`` cell; values set inside the notebook's code are copied with a comment naming
the cell) and asserts the direction and size the exercise states, within the band its words
imply ("about half" -> 0.35-0.65). Exercises whose outcome needs a whole notebook run (dense
stereo, sequence fusion, the rendered eyes, the cohort) are phrased as questions instead and
have no test here. Where a test runs fewer trials than the notebook, it says so; the effects it
checks are large against the spread of the trials.
"""

import ast
import dataclasses
import functools
from pathlib import Path

import numpy as np
import pytest

from retinalib.curvature.affine.factorization import affine_singular_value_ratio, measurement_matrix
from retinalib.curvature.affine_route import compare_distortion_models
from retinalib.evaluation.selection_studies import error_sweep, mean_table
from retinalib.evaluation.studies import PAPER_METHODS, evaluate
from retinalib.geometry.distortion import DISTORTION_MODELS, PAPER_DISTORTION_K
from retinalib.synthetic.scene import (
    SceneConfig,
    affine_validity_ratio,
    distant_camera_config,
    field_relative_depth,
    make_scene,
)

pytestmark = pytest.mark.slow  # the notebooks' exercises, each a study: left out by -m "not slow"

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


@functools.cache
def parameters(stem: str) -> dict:
    """The literal assignments of the ``parameters`` cell of ``notebooks/<stem>.py``."""
    text = (NOTEBOOKS / f"{stem}.py").read_text()
    cell = text.split('# %% tags=["parameters"]\n', 1)[1].split("\n# %%", 1)[0]
    return {t.id: ast.literal_eval(node.value) for node in ast.parse(cell).body if isinstance(node, ast.Assign)
            for t in node.targets}


def sigmas(scene):
    """σ3, σ4 of the centred measurement matrix, as notebook 01's conditioning cell computes them."""
    wm = measurement_matrix(scene.observations_px)
    s = np.linalg.svd(wm - wm.mean(axis=1, keepdims=True), compute_uv=False)
    return float(s[2]), float(s[3])


# ---------------------------------------------------------------------------------------------
# 01_synthetic_sphere

NB01 = "01_synthetic_sphere"


def _nb01_sets(arc_deg, realistic_arc_deg, noise_px):
    p = parameters(NB01)
    cfg = dict(n_points=p["N_POINTS"], noise_px=noise_px)
    return {"paper": make_scene(SceneConfig(arc_deg=arc_deg, **cfg), p["SEED"]),
            "realistic": make_scene(SceneConfig(arc_deg=realistic_arc_deg, **cfg), p["SEED"]),
            "exact_affine": make_scene(SceneConfig(arc_deg=realistic_arc_deg, camera_model="affine", **cfg), p["SEED"])}


def test_nb01_exercise1_noise_fills_sigma4_of_exact_affine():
    """01_synthetic_sphere, exercise 1: with NOISE_PX = 1 the exact-affine σ4 is about 20 px against a σ3
    of about 130 px, so σ4/σ3 rises to about 0.15; the perspective rows stay about 0.98 and barely move;
    δ/Dz does not change."""
    p = parameters(NB01)
    before = _nb01_sets(p["ARC_DEG"], p["REALISTIC_ARC_DEG"], p["NOISE_PX"])
    after = _nb01_sets(p["ARC_DEG"], p["REALISTIC_ARC_DEG"], 1.0)
    s3, s4 = sigmas(after["exact_affine"])
    assert sigmas(before["exact_affine"])[1] / sigmas(before["exact_affine"])[0] < 1e-10
    assert 14.0 < s4 < 28.0 and 100.0 < s3 < 160.0
    assert 0.08 < s4 / s3 < 0.25
    for name in ("paper", "realistic"):
        r_before, r_after = (np.divide(*sigmas(sets[name])[::-1]) for sets in (before, after))
        assert 0.9 < r_after < 1.0 and abs(r_after - r_before) < 0.03
        for i, cam in enumerate(after[name].cameras):
            assert affine_validity_ratio(after[name].points_mm, cam) == pytest.approx(
                affine_validity_ratio(before[name].points_mm, before[name].cameras[i]), rel=1e-12)


def test_nb01_exercise2_smaller_cap_is_shallower_but_no_more_affine():
    """01_synthetic_sphere, exercise 2: REALISTIC_ARC_DEG = 20 brings the cap-wide δ/Dz down to about
    40 % of the 40° cap's (about 1-3 %), while σ4/σ3 stays about 0.99 and σ3 shrinks from about 125 px
    to about 30 px."""
    p = parameters(NB01)
    big = _nb01_sets(p["ARC_DEG"], p["REALISTIC_ARC_DEG"], p["NOISE_PX"])["realistic"]
    small = _nb01_sets(p["ARC_DEG"], 20.0, p["NOISE_PX"])["realistic"]
    dz_big = np.array([affine_validity_ratio(big.points_mm, c) for c in big.cameras])
    dz_small = np.array([affine_validity_ratio(small.points_mm, c) for c in small.cameras])
    assert np.all((0.25 < dz_small / dz_big) & (dz_small / dz_big < 0.55))
    assert 0.008 < dz_small.min() and dz_small.max() < 0.04
    s3_big, _ = sigmas(big)
    s3, s4 = sigmas(small)
    assert 0.95 < s4 / s3 < 1.0
    assert 20.0 < s3 < 45.0 and 100.0 < s3_big < 150.0


def test_nb01_exercise3_etdrs_sized_paper_set():
    """01_synthetic_sphere, exercise 3: ARC_DEG = 40 raises the fraction of observations inside the
    frames from about a third to about 90 %, and the paper set's δ/Dz rows equal the second set's."""
    p = parameters(NB01)
    before = _nb01_sets(p["ARC_DEG"], p["REALISTIC_ARC_DEG"], p["NOISE_PX"])
    after = _nb01_sets(40.0, p["REALISTIC_ARC_DEG"], p["NOISE_PX"])
    assert 0.25 < before["paper"].fraction_in_frame() < 0.45
    assert 0.8 < after["paper"].fraction_in_frame() < 0.97
    for i, (a, b) in enumerate(zip(after["paper"].cameras, after["realistic"].cameras)):
        assert affine_validity_ratio(after["paper"].points_mm, a) == affine_validity_ratio(
            after["realistic"].points_mm, b)
        assert field_relative_depth(after["paper"], i) == field_relative_depth(after["realistic"], i)


# ---------------------------------------------------------------------------------------------
# 02_aba_caba_cabaldu

NB02 = "02_aba_caba_cabaldu"


def _nb02_family(name, **override):
    """The notebook's FAMILIES (setup cell), from its parameters, with ``override`` on the parameters."""
    p = {**parameters(NB02), **override}
    if name == "affine_90":
        return SceneConfig(arc_deg=p["ARC_DEG"], n_points=p["N_POINTS"], camera_model="affine")
    if name == "distant_90":
        return distant_camera_config(arc_deg=p["ARC_DEG"], n_points=p["N_POINTS"],
                                     nodal_offset_mm=p["DISTANT_CAMERA_MM"],
                                     field_of_view_deg=p["DISTANT_FIELD_OF_VIEW_DEG"])
    return SceneConfig(arc_deg=p["REALISTIC_ARC_DEG"], n_points=p["N_POINTS"])  # perspective_40


def _fig8(family, variance_px2):
    """Notebook 02's fig. 8 cell for one family: the share of points better with CABA than ABA and with
    CABA-LDU(5) than CABA, and which upgrades collapsed."""
    config = dataclasses.replace(_nb02_family(family), noise_px=float(np.sqrt(variance_px2)),
                                 distortion_k=PAPER_DISTORTION_K)
    scene = make_scene(config, parameters(NB02)["SEED"])
    runs = {label: evaluate(scene, method, model, keep_points=True) for label, method, model in PAPER_METHODS[1:]}
    err = {label: run["per_point_error"] for label, run in runs.items()}
    return (float(np.mean(err["CABA"] < err["ABA"])), float(np.mean(err["CABA-LDU(5)"] < err["CABA"])),
            {label: bool(run["upgrade_failed"]) for label, run in runs.items()})


def test_nb02_exercise1_fig8_at_two_pixels_of_noise():
    """02_aba_caba_cabaldu, exercise 1: FIG8_VARIANCE_PX2 = 4 raises the exact-affine share of points
    better with CABA from about half to about two thirds, CABA-LDU(5) still beats CABA on every point,
    and in the 40° perspective family the upgrades of ABA, CABA and CABA-LDU(5) collapse (not LDU(2)'s)."""
    p = parameters(NB02)
    caba_before, ldu_before, _ = _fig8("affine_90", p["FIG8_VARIANCE_PX2"])
    caba_after, ldu_after, _ = _fig8("affine_90", 4.0)
    assert 0.4 < caba_before < 0.6 and 0.58 < caba_after < 0.8
    assert ldu_before == 1.0 and ldu_after == 1.0
    *_, collapsed_before = _fig8("perspective_40", p["FIG8_VARIANCE_PX2"])
    *_, collapsed_after = _fig8("perspective_40", 4.0)
    assert not any(collapsed_before.values())
    assert collapsed_after == {"ABA": True, "CABA": True, "CABA-LDU(5)": True, "CABA-LDU(2)": False}


def _mean_e1(config, noise_px, method, model, seeds):
    rows = [evaluate(make_scene(dataclasses.replace(config, noise_px=noise_px), s), method, model) for s in seeds]
    return np.array([r["e1"] for r in rows])


def test_nb02_exercise2_larger_noise_range():
    """02_aba_caba_cabaldu, exercise 2: with MAX_VARIANCE_PX2 = 40 the exact-affine noise-only curves of
    ABA and CABA grow like σ (last point about twice the 10 px² run's; CABA-LDU(5)'s about 2.5 times),
    CABA stays well below ABA, and with the distortion CABA-LDU(5) loses its lead over CABA at the
    largest noise. Three trials instead of the notebook's N_TRIALS = 10."""
    p = parameters(NB02)
    seeds = [p["SEED"] + t for t in range(3)]
    old, new = np.sqrt(p["MAX_VARIANCE_PX2"]), np.sqrt(40.0)
    clean = _nb02_family("affine_90")
    e1 = {(label, s): _mean_e1(clean, s, method, model, seeds)
          for label, method, model in (PAPER_METHODS[1], PAPER_METHODS[2], PAPER_METHODS[3]) for s in (old, new)}
    for label in ("ABA", "CABA"):
        assert 1.6 < e1[label, new].mean() / e1[label, old].mean() < 2.5
    assert 2.0 < e1["CABA-LDU(5)", new].mean() / e1["CABA-LDU(5)", old].mean() < 3.2
    for s in (old, new):
        assert np.all(e1["CABA", s] < 0.5 * e1["ABA", s])
    distorted = dataclasses.replace(clean, distortion_k=PAPER_DISTORTION_K)
    ldu = {s: _mean_e1(distorted, s, "caba-ldu", 5, seeds).mean() for s in (old, new)}
    caba = {s: _mean_e1(distorted, s, "caba", None, seeds).mean() for s in (old, new)}
    assert ldu[old] < caba[old] and ldu[new] > caba[new]


def test_nb02_exercise3_farther_narrower_distant_camera():
    """02_aba_caba_cabaldu, exercise 3: DISTANT_CAMERA_MM = 300 with DISTANT_FIELD_OF_VIEW_DEG = 4 takes
    δ/Dz (F1A, one field) from 4.2 % to about 1 % and σ4/σ3 to about a third; at σ = 1 px CABA's e1 about
    halves without distortion and rises a little with the paper's (about 0.040 to 0.045), and the upgrade's
    conditioning σ5/σ1 drops about five-fold."""
    p = parameters(NB02)
    seeds = [p["SEED"] + t for t in range(p["N_TRIALS"])]
    old = _nb02_family("distant_90")
    new = _nb02_family("distant_90", DISTANT_CAMERA_MM=300.0, DISTANT_FIELD_OF_VIEW_DEG=4.0)
    assert 0.035 < field_relative_depth(make_scene(old, p["SEED"]), 0) < 0.05
    assert 0.006 < field_relative_depth(make_scene(new, p["SEED"]), 0) < 0.015
    ratio = {c: np.mean([affine_singular_value_ratio(make_scene(dataclasses.replace(c, noise_px=1.0), s)
                                                     .observations_px) for s in seeds]) for c in (old, new)}
    assert 0.25 < ratio[new] / ratio[old] < 0.45
    runs = {(c, k): [evaluate(make_scene(dataclasses.replace(c, noise_px=1.0, distortion_k=k), s), "caba")
                     for s in seeds] for c in (old, new) for k in ((0.0,) * 5, PAPER_DISTORTION_K)}
    e1 = {key: np.mean([r["e1"] for r in rows]) for key, rows in runs.items()}
    assert 0.35 < e1[new, (0.0,) * 5] / e1[old, (0.0,) * 5] < 0.65
    assert 0.03 < e1[old, PAPER_DISTORTION_K] < 0.05 and 0.04 < e1[new, PAPER_DISTORTION_K] < 0.055
    assert e1[new, PAPER_DISTORTION_K] > e1[old, PAPER_DISTORTION_K]
    conditioning = {c: np.median([r["upgrade_conditioning"] for k in ((0.0,) * 5, PAPER_DISTORTION_K)
                                  for r in runs[c, k]]) for c in (old, new)}
    assert 3.0 < conditioning[old] / conditioning[new] < 8.0


# ---------------------------------------------------------------------------------------------
# 03_distortion_model_selection

NB03 = "03_distortion_model_selection"
# the setup cell's TRUE_DISTORTION, TRUE_MODEL and labels
TRUE_DISTORTION = {"none": (0.0, 0.0, 0.0, 0.0, 0.0), "low-order radial": (-0.2, 0.0, 0.0, 0.0, 0.0),
                   "full radial": (-0.2, 0.15, -0.1, 0.0, 0.0), "tangential": (0.0, 0.0, 0.0, 0.01, -0.01),
                   "paper k": PAPER_DISTORTION_K}
TRUE_MODEL = {"none": "CABA", "low-order radial": "LDU(2)", "full radial": "LDU(1)", "tangential": "LDU(3)",
              "paper k": "LDU(5)"}
LABELS = ["CABA"] + [f"LDU({m})" for m in sorted(DISTORTION_MODELS)]


@functools.cache
def _nb03_records(noise_px, n_points, n_trials):
    p = parameters(NB03)
    base = SceneConfig(arc_deg=p["ARC_DEG"], n_points=n_points, noise_px=noise_px, camera_model="affine")
    records = []
    for set_name, k in TRUE_DISTORTION.items():
        for trial in range(n_trials):
            scene = make_scene(dataclasses.replace(base, distortion_k=k), p["SEED"] + trial)
            records += [{"set": set_name, "trial": trial, **row} for row in compare_distortion_models(
                scene.observations_px, base.image_size_px, distortion_scale_px=base.distortion_scale_px)]
    return records


def _picks(noise_px=None, n_points=None):
    """The notebook's selection cell: per set, the model of smallest mean e2 and of smallest mean BIC."""
    p = parameters(NB03)
    records = _nb03_records(p["NOISE_PX"] if noise_px is None else noise_px,
                            p["N_POINTS"] if n_points is None else n_points, p["N_TRIALS"])
    tables = [mean_table(records, "set", "model", key, rows=TRUE_DISTORTION, columns=LABELS) for key in ("e2", "bic")]
    best = lambda row: min(LABELS, key=lambda m: row[m])  # noqa: E731
    return {e2_row["set"]: (best(e2_row), best(bic_row)) for e2_row, bic_row in zip(*tables)}


def test_nb03_exercise1_two_pixels_of_noise():
    """03_distortion_model_selection, exercise 1: at NOISE_PX = 2 BIC keeps plain CABA on the tangential
    set and still finds LDU(5) on the paper's k; e2 picks the same model as at 0.5 px on all five sets."""
    before, after = _picks(), _picks(noise_px=2.0)
    assert after["tangential"][1] == "CABA" and after["paper k"][1] == "LDU(5)"
    assert {s: e2 for s, (e2, _) in after.items()} == {s: e2 for s, (e2, _) in before.items()}


def test_nb03_exercise2_noise_free_exact_models():
    """03_distortion_model_selection, exercise 2: at NOISE_PX = 0 every model that contains the true
    distortion recovers it exactly (e2 below the figure's 1e-6 floor, reprojection rounding-sized).
    One trial: without noise the trials differ only in the points drawn."""
    p = parameters(NB03)
    for set_name, k in TRUE_DISTORTION.items():
        true_terms = set(np.flatnonzero(np.asarray(k)))
        for row in _nb03_records(0.0, p["N_POINTS"], 1):
            if row["set"] != set_name:
                continue
            free = set() if row["model"] == "CABA" else set(DISTORTION_MODELS[int(row["model"][4])])
            if true_terms <= free:
                assert row["e2"] < 1e-6 and row["reprojection_rms_px"] < 1e-6, (set_name, row["model"])
            else:
                assert row["e2"] > 1e-6, (set_name, row["model"])


def test_nb03_exercise3_a_fifth_of_the_points():
    """03_distortion_model_selection, exercise 3: with N_POINTS = 60 BIC stays right on all five sets, and
    e2 misses the same two sets as at 300 points, "none" and "low-order radial"."""
    before, after = _picks(), _picks(n_points=60)
    assert all(after[s][1] == TRUE_MODEL[s] for s in TRUE_DISTORTION)
    missed = [{s for s, (e2, _) in picks.items() if e2 != TRUE_MODEL[s]} for picks in (before, after)]
    assert missed[0] == missed[1] == {"none", "low-order radial"}


# ---------------------------------------------------------------------------------------------
# 03b_affine_vs_perspective

NB03B = "03b_affine_vs_perspective"


def _nb03b_eye(**override):
    """The setup cell's ``eye``, from the parameters cell."""
    p = {**parameters(NB03B), **override}
    return SceneConfig(arc_deg=p["ARC_DEG"], globe_radius_mm=p["EYE_RADIUS_MM"], pose_jitter_deg=p["POSE_JITTER_DEG"],
                       pose_jitter_mm=p["POSE_JITTER_MM"], distortion_k=PAPER_DISTORTION_K)


def test_nb03b_exercise1_four_times_the_papers_distortion():
    """03b_affine_vs_perspective, exercise 1: at MAX_DISTORTION_SCALE = 4 persp and persp-caba lose
    accuracy steeply against no distortion, persp-caba-ldu(auto) stays about where it was, CABA-LDU(2)
    stays far above it at both. The sweep's first and last levels only, three trials instead of
    N_TRIALS = 10."""
    p = parameters(NB03B)
    eye = _nb03b_eye()
    methods = [("CABA-LDU(2)", "caba-ldu", 2), ("persp", "persp", None), ("persp-caba", "persp-caba", None),
               ("persp-caba-ldu(auto)", "persp-caba-ldu", "auto")]  # the setup cell's METHODS, less ABA and CABA
    rows = error_sweep([0.0, 4.0], "distortion_scale", lambda factor: dataclasses.replace(
        eye, noise_px=p["NOISE_FOR_DISTORTION_PX"], distortion_k=tuple(factor * np.array(PAPER_DISTORTION_K))),
        methods, [p["SEED"] + t for t in range(3)])
    err = {r["method"]: (r[0.0], r[4.0]) for r in mean_table(rows, "method", "distortion_scale",
                                                              "curvature_error_deg", rows=[m[0] for m in methods])}
    for label in ("persp", "persp-caba"):
        assert err[label][1] > 5 * err[label][0] and err[label][1] > 5.0
    assert 0.5 < err["persp-caba-ldu(auto)"][1] / err["persp-caba-ldu(auto)"][0] < 2.0
    assert err["persp-caba-ldu(auto)"][1] < 2.0
    # CABA-LDU(2): the affine model's perspective bias at every distortion (converged, #28: it no longer grows
    # with the distortion as the runs that stopped early did)
    assert all(err["CABA-LDU(2)"][i] > 2.0 * err["persp-caba-ldu(auto)"][i] for i in (0, 1))


def test_nb03b_exercise2_smaller_cap_relative_depth():
    """03b_affine_vs_perspective, exercise 2: ARC_DEG = 20 makes δ/Dz (the first printed lines: one field
    and cap-wide, view F1A) drop."""
    p = parameters(NB03B)
    before, after = (make_scene(_nb03b_eye(ARC_DEG=arc), p["SEED"]) for arc in (p["ARC_DEG"], 20.0))
    assert field_relative_depth(after, 0) < 0.6 * field_relative_depth(before, 0)
    assert affine_validity_ratio(after.points_mm, after.cameras[0]) < 0.6 * affine_validity_ratio(
        before.points_mm, before.cameras[0])
