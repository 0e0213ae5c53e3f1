"""The evaluation steps notebook 05 calls (retinalib.evaluation.stereo), on small synthetic inputs and the rendered rig.

The rendered chessboard rig (data_synthetic/chessboard_rig) is generated and calibrated once for
the module; nothing here needs ../shared.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from retinalib.errors import InputError
from retinalib.evaluation import stereo as ev
from retinalib.evaluation.metrics import middlebury_metrics
from retinalib.synthetic.stereo import slanted_plane_pair

SQUARE_MM = 25.0


@pytest.fixture(scope="module")
def plane():
    return slanted_plane_pair(np.random.default_rng(3), d0=12.0, slope_x=0.0, slope_y=0.0)


@pytest.fixture(scope="module")
def rendered_rig(tmp_path_factory):
    from retinalib.dense.calibration import calibrate_rig, find_corners
    from retinalib.dense.rectification import rectify
    from retinalib.synthetic.chessboard_files import DEFAULT_MANIFEST, generate_from_manifest

    lefts, rights, truth = generate_from_manifest(DEFAULT_MANIFEST, tmp_path_factory.mktemp("rig"))
    rig = calibrate_rig(lefts, rights, (9, 6), SQUARE_MM)
    corners = [(find_corners(lp), find_corners(rp)) for lp, rp in zip(lefts, rights, strict=True)]
    return rig, rectify(rig), corners, truth, lefts, rights


def test_opencv_disparity_finds_a_shifted_plane_and_marks_misses_inf(plane):
    left, right, truth = plane
    u8 = [np.clip(im, 0, 255).astype(np.uint8) for im in (left, right)]
    d = ev.opencv_disparity(ev.opencv_matchers(32)["OpenCV SGBM"], *u8)
    inner = np.isfinite(d[20:-20, 40:-20])
    assert inner.mean() > 0.95
    assert np.median(np.abs(d[20:-20, 40:-20][inner] - 12.0)) < 0.3
    assert not np.isfinite(d[:, :10]).any()  # x - d leaves the right image there: no match, inf (not -1)
    assert (d[np.isfinite(d)] >= 0).all()


def test_metrics_row_flattens_middlebury_metrics(plane):
    _, _, truth = plane
    est = truth + 0.3
    est[:, :30] = np.inf
    m = middlebury_metrics(est, truth)
    row = ev.metrics_row("x", est, truth)
    assert row["method"] == "x" and row["density"] == pytest.approx(m["density"])
    assert row["bad_0.5_as_bad"] == pytest.approx(m["as_bad"]["bad_0.5"])
    assert row["avgerr_filled"] == pytest.approx(m["filled"]["avgerr"])
    only = ev.metrics_row("x", est, truth, key="mode", conventions=("as_bad",))
    assert "mode" in only and not any(k.endswith("_filled") for k in only)


def test_depth_edges_are_where_the_truth_jumps_not_where_it_slopes():
    truth = np.full((20, 40), 10.0)
    truth[:, 20:] = 20.0
    edges = ev.depth_edge_mask(truth, window=7, jump_px=2.0)
    assert edges[:, 17:23].all() and not edges[:, :16].any() and not edges[:, 24:].any()
    slope = 10.0 + 0.5 * np.arange(40)[None, :] * np.ones((20, 1))  # 0.5 px per px: no jump
    assert not ev.depth_edge_mask(slope, 7, 2.0).any()
    truth[:, 10] = np.nan  # undefined truth is no edge
    assert not ev.depth_edge_mask(truth, 3, 2.0)[:, 5:15].any()


def test_image_regions_split_the_truth_into_disjoint_parts():
    rng = np.random.default_rng(0)
    image = np.zeros((30, 60), np.uint8)
    image[:, 30:] = rng.integers(0, 255, (30, 30))  # right half strongly textured
    truth = np.full((30, 60), 5.0)
    truth[:, 45:] = 15.0
    truth[0, 0] = np.inf
    reg = ev.image_regions(image, truth, window=5, strong_texture_grey=20.0)
    stacked = np.stack(list(reg.values())).astype(int)
    assert (stacked.sum(axis=0) == np.isfinite(truth)).all()
    assert reg["weak texture"][:, :25].sum() == 30 * 25 - 1 and reg["strong texture"][:, 33:42].all()
    assert reg["depth edges"][:, 43:47].all()


def test_paired_errors_compare_on_the_common_pixels_only():
    truth = np.full((10, 20), 8.0)
    est = truth + 0.1
    ref = truth + 1.0
    ref[:, :5] = np.inf  # the reference misses a quarter: left out of both
    est[:, :5] = 100.0
    regions = {"left": np.zeros(truth.shape, bool), "right": np.ones(truth.shape, bool)}
    regions["left"][:, :10] = True
    rows = ev.paired_error_rows(est, ref, truth, regions, names=("a", "b"))
    assert [r["region"] for r in rows] == ["all", "left", "right"]
    assert rows[0]["n_pixels"] == 150 and rows[1]["share"] == pytest.approx(50 / 150)
    assert rows[0]["a_median_px"] == pytest.approx(0.1) and rows[0]["b_p99_px"] == pytest.approx(1.0)
    assert rows[0]["a_bad_0.5"] == 0.0 and rows[0]["b_bad_0.5"] == 100.0 and rows[0]["b_bad_2"] == 0.0
    with pytest.raises(InputError, match="share no pixel"):
        ev.paired_error_rows(est, np.full(truth.shape, np.inf), truth, {})


def test_missing_share_of_bad_counts_the_fills():
    truth = np.full((4, 10), 10.0)
    est = truth.copy()
    est[:, 1] = np.inf  # filled from the neighbour: right, not bad
    est[:, 5] = 12.0  # wrong: bad, had an estimate
    est[:, 8] = np.inf  # filled from the neighbours' smaller value ...
    est[:, 7] = 6.0  # ... 6, off by 4: bad, had none; column 7 is bad too
    assert ev.missing_share_of_bad(est, truth, 0.5) == pytest.approx(1 / 3)
    assert ev.missing_share_of_bad(truth, truth) == 0.0


def test_subpixel_rows_reach_the_papers_accuracy_and_order_the_steps():
    rows = ev.subpixel_plane_rows(np.random.default_rng(1), 2, window=7, refine_windows=(9,), noise_grey=(0.0, 2.0))
    assert [r["noise_grey"] for r in rows] == [0.0, 2.0]
    for r in rows:
        assert r["rms_affine_9_px"] < 0.1 < r["rms_integer_px"]
        assert r["rms_affine_9_px"] < r["rms_parabola_px"] < r["rms_integer_px"]
        assert 0 < r["rms_predicted_sigma_9_px"] < r["rms_affine_9_px"] * 2


def test_calibration_pairs_pairs_left_with_right(tmp_path):
    img = np.zeros((8, 8), np.uint8)
    for name in ("left01.png", "right01.png", "left02.jpg", "right02.jpg", "other.png"):
        cv2.imwrite(str(tmp_path / name), img)
    lefts, rights = ev.calibration_pairs(tmp_path)
    assert [p.name for p in lefts] == ["left01.png", "left02.jpg"] and [p.name for p in rights] == [
        "right01.png", "right02.jpg"]
    (tmp_path / "right02.jpg").unlink()
    with pytest.raises(InputError, match="right02.jpg"):
        ev.calibration_pairs(tmp_path)
    with pytest.raises(FileNotFoundError):
        ev.calibration_pairs(tmp_path / "nowhere")


def _true_corner_disparity(rig, rect, truth, i):
    """f B / Z of pair i's board corners, Z in the rectified left frame, from the rendering's board pose."""
    from retinalib.dense.calibration import board_points

    r_board = cv2.Rodrigues(truth.board_rvecs[i])[0]
    pts = board_points((9, 6), truth.square_size_mm) @ r_board.T + truth.board_tvecs[i]
    z = (pts @ rect.r_left.T)[:, 2]
    return rect.focal_px * rect.baseline / z


def test_rectified_corner_disparity_is_f_b_over_z(rendered_rig):
    rig, rect, _, truth, _, _ = rendered_rig
    for i in (0, 5):
        d = ev.rectified_corner_disparity(rig, rect, truth.corners_left[i], truth.corners_right[i])
        np.testing.assert_allclose(d, _true_corner_disparity(rig, rect, truth, i), atol=0.1)


def test_choose_figure_pair_on_the_rendered_rig(rendered_rig):
    rig, rect, corners, _, _, _ = rendered_rig
    largest = [ev.rectified_corner_disparity(rig, rect, cl, cr).max() for cl, cr in corners]
    i = ev.choose_figure_pair(largest, 96)
    assert largest[i] < 0.85 * 96 and all(d >= 0.85 * 96 for d in largest[:i])
    assert ev.choose_figure_pair(largest, 10) == int(np.argmin(largest))  # none fits: the farthest board
    with pytest.raises(InputError):
        ev.choose_figure_pair([], 96)


def test_rig_calibration_row_sees_a_bad_rectification(rendered_rig):
    from dataclasses import replace

    from retinalib.dense.rectification import rectify

    rig, rect, corners, truth, _, _ = rendered_rig
    row = ev.rig_calibration_row(rig, rect, corners, "rendered", "mm")
    assert row["unit"] == "mm" and row["n_views"] == 12
    assert row["baseline"] == pytest.approx(truth.baseline_mm, abs=0.1) and 0 < row["sigma_baseline"] < 0.1
    assert row["rectified_vertical_disparity_rms_px"] < 0.1 and row["sigma_rotation_mrad"] > 0
    tilted = replace(rig, rotation=cv2.Rodrigues(np.array([5e-3, 0.0, 0.0]))[0] @ rig.rotation)  # 5 mrad off
    assert ev.rig_calibration_row(tilted, rectify(tilted), corners)["rectified_vertical_disparity_rms_px"] > 1.0


def test_rig_depth_recovers_the_board_and_sigma_grows_with_z_squared(rendered_rig):
    rig, rect, corners, truth, lefts, rights = rendered_rig
    largest = [ev.rectified_corner_disparity(rig, rect, cl, cr).max() for cl, cr in corners]
    i = ev.choose_figure_pair(largest, 96)
    depth = ev.rig_depth(rig, rect, cv2.imread(str(lefts[i]), 0), cv2.imread(str(rights[i]), 0), 96)
    xy = ev._rectified_points(truth.corners_left[i], rig.k_left, rig.dist_left, rect.r_left, rect.p_left)
    z_true = rect.focal_px * rect.baseline / _true_corner_disparity(rig, rect, truth, i)
    z_est = depth.points[np.round(xy[:, 1]).astype(int), np.round(xy[:, 0]).astype(int), 2]
    ok = np.isfinite(z_est)
    assert ok.mean() > 0.8 and np.median(np.abs(z_est[ok] / z_true[ok] - 1)) < 0.01
    assert np.isfinite(depth.disparity).mean() > 0.5 and np.nanmin(depth.disparity) >= 2.0
    # the rig's systematic term adds to each pixel's matching term (its growth with Z: test_stereo_covariance)
    ok = np.isfinite(depth.sigma_z)
    assert ok.mean() > 0.5 and np.all(depth.sigma_z[ok] > depth.uncertainty.sigma_z("matching")[ok])
    from retinalib.dense.depth import depth_covariance

    matching_only = depth_covariance(depth.points, depth.disparity, rect.focal_px, rect.baseline,
                                     depth.sigma_disparity_px)
    assert ev.depth_sigma_exponent(depth.points[..., 2], np.sqrt(matching_only[..., 2, 2]),
                                   depth.sigma_disparity_px) == pytest.approx(2.0, abs=1e-6)
    assert 0 < ev.rectified_focal_sigma_px(rig, rect) < 1.0


def test_depth_sigma_exponent_reads_the_power():
    z = np.linspace(100, 1000, 50)
    sd = np.linspace(0.05, 0.2, 50)
    assert ev.depth_sigma_exponent(z, 3e-4 * z ** 2 * sd, sd) == pytest.approx(2.0)
    assert ev.depth_sigma_exponent(z, 1e-2 * z * sd, sd) == pytest.approx(1.0)
    with pytest.raises(InputError):
        ev.depth_sigma_exponent(np.ones(5), np.ones(5), np.ones(5))


def test_nominal_min_disparity():
    class Rect:
        focal_px, baseline = 900.0, 4.0

    assert ev.nominal_min_disparity(Rect(), 18.0) == 200
    with pytest.raises(InputError):
        ev.nominal_min_disparity(Rect(), 0.0)


def test_fundus_pair_evaluation_is_bounded_by_what_the_right_view_sees():
    from retinalib.synthetic.fundus import EyeModel, make_fundus_eye

    fundus = make_fundus_eye(EyeModel.sphere(12.0), image_size=(600, 600))
    result = ev.fundus_pair_evaluation(fundus, 0, 64, {"faithful": 7})
    (row,) = result.rows
    assert row["mode"] == "faithful" and 0.5 < row["visible_in_right_view"] < 0.9
    assert 0.1 < row["density"] <= row["visible_in_right_view"] + 0.02 and row["avgerr_as_bad"] < 2.0
    truth = result.truth[np.isfinite(result.truth)]
    assert result.min_disparity_px < truth.min() and truth.max() < result.min_disparity_px + 64
    assert np.isfinite(result.maps["faithful"][np.isfinite(result.truth) & ~result.visible]).mean() < 0.02


def test_improved_ablation_rows_apply_each_option(plane):
    left, right, truth = plane
    rows = ev.improved_ablation_rows(left, right, truth, 32, ablations={"base": {}, "window 7": {"window": 7}})
    from retinalib.dense.matching import compute_disparity
    from retinalib.dense.options import StereoOptions

    options = StereoOptions.improved(max_disparity=32, window=7, refine_window=9)
    direct = ev.metrics_row("window 7", compute_disparity(left, right, options).disparity, truth, key="variant")
    assert [r["variant"] for r in rows] == ["base", "window 7"] and rows[1] == pytest.approx(direct)
    assert rows[0]["avgerr_filled"] != rows[1]["avgerr_filled"]
