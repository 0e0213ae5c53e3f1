"""Study helpers: a collapsed upgrade is reported as collapsed, never as a silent 0 degrees or in a mixed mean."""

import numpy as np
import pytest

from retinalib.evaluation.studies import (
    COLLAPSED,
    collapse_summary,
    describe_curvature,
    evaluate,
    noise_levels_px,
    prior_weight_sweep,
)
from retinalib.synthetic.scene import SceneConfig, make_scene

# measured: with 60 points at 1 px on the 40-degree perspective cap, ABA's upgrade collapses for seed 1, not seed 0
PERSPECTIVE_40 = SceneConfig(arc_deg=40.0, n_points=60, noise_px=1.0)


@pytest.fixture(scope="module")
def collapsed_and_kept():
    return [evaluate(make_scene(PERSPECTIVE_40, seed), "aba") for seed in (0, 1)]


def test_a_collapsed_upgrade_has_the_conventional_zero_curvature(collapsed_and_kept):
    kept, collapsed = collapsed_and_kept
    assert not kept["upgrade_failed"] and collapsed["upgrade_failed"]
    # what the pipeline returns for a flat reconstruction: curvature 0, so an "error" equal to the truth
    assert collapsed["largest_deg"] == 0.0
    assert collapsed["curvature_error_deg"] == pytest.approx(collapsed["true_largest_deg"])
    assert describe_curvature(collapsed) == "upgrade collapsed"
    assert describe_curvature(kept) == f"{kept['largest_deg']:.1f}°" != "0.0°"


def test_collapse_summary_keeps_collapsed_runs_out_of_the_curvature_mean(collapsed_and_kept):
    kept, collapsed = collapsed_and_kept
    out = collapse_summary(collapsed_and_kept)
    assert out["n_runs"] == 2 and out["upgrade_collapse_fraction"] == 0.5
    assert out["mean_curvature_error_deg_not_collapsed"] == pytest.approx(kept["curvature_error_deg"])
    assert out["mean_e1_not_collapsed"] == pytest.approx(kept["e1"])
    mixed = np.mean([r["curvature_error_deg"] for r in collapsed_and_kept])
    assert out["mean_curvature_error_deg_not_collapsed"] != pytest.approx(mixed)


def test_collapse_summary_says_collapsed_when_every_run_collapsed(collapsed_and_kept):
    out = collapse_summary([collapsed_and_kept[1]] * 3)
    assert out == {"n_runs": 3, "upgrade_collapse_fraction": 1.0, "mean_e1_not_collapsed": COLLAPSED,
                   "mean_curvature_error_deg_not_collapsed": COLLAPSED}


def test_collapse_summary_counts_a_failed_run_as_collapsed_and_ignores_missing_values():
    rows = [{"failed": "degenerate", "e1": np.nan}, {"upgrade_failed": False, "e1": 0.2},
            {"upgrade_failed": False, "e1": np.nan}]
    out = collapse_summary(rows, ("e1", "reprojection_rms_px"))
    assert out["upgrade_collapse_fraction"] == pytest.approx(1 / 3)
    assert out["mean_e1_not_collapsed"] == 0.2
    assert np.isnan(out["mean_reprojection_rms_px_not_collapsed"])  # no kept run has it: NaN, not "collapsed"
    assert np.isnan(collapse_summary([])["upgrade_collapse_fraction"])


def test_prior_weight_sweep_uses_the_same_scenes_for_every_rho():
    scenes = [make_scene(SceneConfig(arc_deg=90.0, n_points=60, noise_px=1.0, camera_model="affine"), s)
              for s in (0, 1)]
    rows = prior_weight_sweep(scenes, [0.0, 100.0])
    assert [r["rho"] for r in rows] == [0.0, 100.0]
    assert rows[0]["mean_e1_aba"] == rows[1]["mean_e1_aba"]  # ABA has no prior: one value for all rho
    assert rows[0]["mean_e1_caba"] == pytest.approx(rows[0]["mean_e1_aba"], rel=0.05)  # no weight: ABA again
    assert rows[1]["mean_e1_caba"] < 0.8 * rows[1]["mean_e1_aba"] and rows[1]["caba_below_aba"]
    assert rows[1]["caba_collapse_fraction"] == rows[1]["aba_collapse_fraction"] == 0.0


def test_noise_levels_have_evenly_spaced_variances():
    levels = noise_levels_px(10.0, 11)
    assert np.allclose(np.square(levels), np.arange(11.0))


def test_sweep_in_two_processes_gives_the_serial_rows():
    from retinalib.evaluation.studies import process_pool, sweep

    base = SceneConfig(n_points=60)
    serial = sweep(base, [0.5, 1.0], [0, 1])
    with process_pool(2) as pool:
        pooled = sweep(base, [0.5, 1.0], [0, 1], pool=pool)
    assert len(pooled) == len(serial)
    for a, b in zip(serial, pooled, strict=True):
        for key, value in a.items():
            if "runtime" not in key:  # timings differ; everything else is the same, NaN included
                assert value == b[key] or (value != value and b[key] != b[key]), key
