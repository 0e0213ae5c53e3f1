"""Tests of retinalib.evaluation.selection_studies (notebooks 03 and 03b)."""

import dataclasses
import math

import numpy as np
import pytest

from retinalib.curvature.affine_route import compare_distortion_models
from retinalib.evaluation.selection_studies import (
    bas_relief_profile,
    coverage_row,
    curvature_error_deg,
    error_sweep,
    mean_table,
)
from retinalib.synthetic.scene import SceneConfig, make_scene

# ---------------------------------------------------------------- mean_table

RECORDS = [{"set": "b", "model": "X", "e2": 1.0}, {"set": "b", "model": "X", "e2": 3.0},
           {"set": "a", "model": "Y", "e2": 5.0}, {"set": "a", "model": "X", "e2": float("nan")},
           {"set": "a", "model": "X", "e2": 7.0}]


def test_mean_table_means_and_first_appearance_order():
    table = mean_table(RECORDS, "set", "model", "e2")
    assert [r["set"] for r in table] == ["b", "a"]
    assert list(table[0]) == ["set", "X", "Y"]
    assert table[0]["X"] == 2.0 and math.isnan(table[0]["Y"])
    assert table[1]["X"] == 7.0 and table[1]["Y"] == 5.0  # NaN values are skipped


def test_mean_table_given_order_and_missing_cells():
    table = mean_table(RECORDS, "set", "model", "e2", rows=["a", "c"], columns=["Y", "Z", "X"])
    assert [r["set"] for r in table] == ["a", "c"]
    assert list(table[0]) == ["set", "Y", "Z", "X"]
    assert table[0]["Y"] == 5.0 and math.isnan(table[0]["Z"])
    assert all(math.isnan(table[1][c]) for c in ("X", "Y", "Z"))


def test_mean_table_only_nan_is_nan_and_empty_is_empty():
    only_nan = [{"r": 1, "c": 2, "v": float("nan")}]
    assert math.isnan(mean_table(only_nan, "r", "c", "v")[0][2])
    assert mean_table([], "r", "c", "v") == []


# ---------------------------------------------------------------- notebook 03

def test_mean_table_of_the_pipelines_model_comparison_selects_the_true_radial_model():
    config = SceneConfig(camera_model="affine", arc_deg=90.0, n_points=80, noise_px=0.5,
                         distortion_k=(-0.2, 0.0, 0.0, 0.0, 0.0))
    records = []
    for seed in (0, 1):
        scene = make_scene(config, seed)
        records += [{"seed": seed, **row} for row in compare_distortion_models(
            scene.observations_px, config.image_size_px, distortion_scale_px=config.distortion_scale_px)]
    e2, bic = (mean_table(records, "seed", "model", key)[0] for key in ("e2", "bic"))
    assert list(e2)[1:] == ["CABA", "LDU(1)", "LDU(2)", "LDU(3)", "LDU(4)", "LDU(5)"]
    assert e2["LDU(2)"] < 0.1 * e2["CABA"]  # the radial coefficient is what the data need
    assert min(bic, key=lambda m: bic[m] if m != "seed" else np.inf) == "LDU(2)"  # and BIC keeps only it


# ---------------------------------------------------------------- notebook 03b

def test_curvature_error_is_zero_on_exact_affine_data_and_the_sweep_rows():
    config = SceneConfig(camera_model="affine", arc_deg=60.0, n_points=60)
    assert curvature_error_deg(make_scene(config, 1), "aba") < 1e-3
    rows = error_sweep([0.0, 1.0], "noise_px", lambda noise: dataclasses.replace(config, noise_px=noise),
                       [("ABA", "aba", None)], seeds=[4, 5])
    assert [(r["noise_px"], r["seed"], r["method"]) for r in rows] == [(0.0, 4, "ABA"), (0.0, 5, "ABA"),
                                                                        (1.0, 4, "ABA"), (1.0, 5, "ABA")]
    assert max(r["curvature_error_deg"] for r in rows[:2]) < 1e-3 < max(r["curvature_error_deg"] for r in rows[2:])


def test_coverage_row_z_score_is_consistent():
    config = SceneConfig(arc_deg=40.0, n_points=80, globe_radius_mm=11.5, noise_px=1.0, pose_jitter_deg=0.5,
                         pose_jitter_mm=0.1)
    row = coverage_row(make_scene(config, 2), distortion_model=2)
    assert row["seed"] == 2 and row["sigma_deg"] > 0
    assert row["z"] == pytest.approx((row["estimate_deg"] - row["truth_deg"]) / row["sigma_deg"])
    assert abs(row["estimate_deg"] - row["truth_deg"]) < 5.0 and 20.0 < row["truth_deg"] <= 40.0
    assert abs(row["z"]) < 4.0


def test_bas_relief_profile_has_its_minimum_at_the_true_depth_for_affine_cameras():
    scene = make_scene(SceneConfig(camera_model="affine", arc_deg=40.0, n_points=80), 0)
    scales = np.geomspace(0.25, 4.0, 17)
    out = bas_relief_profile(scene, scales)
    assert out["singular_values"][3] < 1e-6 * out["singular_values"][2]  # rank 3
    best = min(out["rows"], key=lambda r: r["metric_residual"])
    assert best["relative_depth_scale"] == pytest.approx(1.0, rel=0.2)
    assert [r["relative_depth_scale"] for r in out["rows"]] == pytest.approx(list(scales))
