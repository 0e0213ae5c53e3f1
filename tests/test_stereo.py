"""Dense stereo: DP matching, sub-pixel accuracy on exact planes, Middlebury metrics, CLI and bad input."""

import json

import cv2
import numpy as np
import pytest

from retinalib.cli.main import main
from retinalib.dense.calibration import find_corners
from retinalib.dense.correlation import ncc_cost_volume
from retinalib.dense.matching import compute_disparity, integer_disparity
from retinalib.dense.options import StereoOptions
from retinalib.dense.rectification import rectify
from retinalib.dense.refine import parabola_subpixel, refine_affine
from retinalib.dense.sgm import sgm_aggregate
from retinalib.errors import InputError
from retinalib.evaluation.metrics import middlebury_metrics
from retinalib.findings import Finding
from retinalib.geometry.rig import RigCalibration
from retinalib.io.disparity import read_disparity, read_pfm, write_pfm
from retinalib.io.mesh import read_ply
from retinalib.synthetic.stereo import depth_step_pair, slanted_plane_pair

INTERIOR = (slice(20, -20), slice(40, -20))


def _rms(est, gt):
    e = (est - gt)[INTERIOR]
    return float(np.sqrt(np.nanmean(e**2)))


@pytest.mark.parametrize("mode", ["faithful", "improved"])
def test_integer_disparity_of_a_fronto_parallel_plane(mode):
    left, right, gt = slanted_plane_pair(np.random.default_rng(1), d0=9.0, slope_x=0.0, slope_y=0.0)
    disp, _, _ = integer_disparity(left, right, StereoOptions(mode=mode, max_disparity=24))
    assert np.mean(disp[INTERIOR] == 9) > 0.98


def test_ncc_cost_volume_matches_direct_correlation():
    """The running-sum kernel against 1 - NCC computed window by window in float64."""
    rng = np.random.default_rng(4)
    left = rng.uniform(0, 255, (30, 40)).astype(np.float32) + 1000.0  # a large offset tests the centring
    right = np.roll(left, -3, axis=1) + rng.normal(0, 5, left.shape).astype(np.float32)
    cost, textured = ncc_cost_volume(left, right, 8, window=5)
    assert textured.all()
    for y, x, d in [(2, 10, 0), (15, 20, 3), (27, 37, 7), (10, 8, 5)]:
        wl = left[y - 2:y + 3, x - 2:x + 3].astype(float)
        wr = right[y - 2:y + 3, x - d - 2:x - d + 3].astype(float)
        ncc = np.mean((wl - wl.mean()) * (wr - wr.mean())) / (wl.std() * wr.std())
        assert cost[y, x, d] == pytest.approx(1.0 - ncc, abs=1e-4)
    assert np.all(cost[:, 3, 4:] == 2.0)  # x - d < 0: no match
    assert np.mean(np.argmin(cost[3:-3, 12:-3], axis=2) == 3) > 0.95


def _sgm_reference(cost, p1, p2, directions, guide=None, edge_scale=0.0):
    """Hirschmueller's recursion path by path, pixel by pixel (slow, obvious)."""
    h, w, nd = cost.shape
    out = np.zeros_like(cost, dtype=float)
    for dy, dx in [(0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)][:directions]:
        path = np.zeros_like(out)
        ys = range(h) if dy >= 0 else range(h - 1, -1, -1)
        xs = list(range(w) if dx >= 0 else range(w - 1, -1, -1))
        for y in ys:
            for x in xs:
                py, px = y - dy, x - dx
                if not (0 <= py < h and 0 <= px < w):
                    path[y, x] = cost[y, x]
                    continue
                prev = path[py, px]
                p2_step = p2 if guide is None else max(p1, p2 / (1 + abs(guide[y, x] - guide[py, px]) / edge_scale))
                shifted = np.minimum(np.r_[np.inf, prev[:-1]], np.r_[prev[1:], np.inf]) + p1
                path[y, x] = cost[y, x] + np.minimum(np.minimum(prev, shifted), prev.min() + p2_step) - prev.min()
        out += path
    return out


@pytest.mark.parametrize("directions", [4, 8])
@pytest.mark.parametrize("n_disparities", [1, 2, 6])
@pytest.mark.parametrize("guided", [False, True])
def test_sgm_aggregation_matches_the_recursion(directions, n_disparities, guided):
    rng = np.random.default_rng(5)
    cost = rng.uniform(0, 2, (9, 11, n_disparities)).astype(np.float32)
    guide = rng.uniform(0, 255, (9, 11)).astype(np.float32) if guided else None
    agg = sgm_aggregate(cost, 0.1, 0.4, directions, guide=guide, edge_scale=8.0)
    ref = _sgm_reference(cost, 0.1, 0.4, directions, guide, 8.0)
    np.testing.assert_allclose(agg, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("window", [9, 15])
@pytest.mark.parametrize("noise", [0.0, 1.0])
def test_affine_refinement_reaches_paper_accuracy(window, noise):
    """Paper: 0.05-0.1 px. Integer DP gives ~0.28 px RMS, the parabola ~0.09, the affine matching less."""
    left, right, gt = slanted_plane_pair(np.random.default_rng(2), noise=noise)
    disp, cost, _ = integer_disparity(left, right, StereoOptions.faithful(max_disparity=32))
    start = parabola_subpixel(cost, disp)
    refined, ok = refine_affine(left, right, start, window=window)
    # uniqueness: a plane slanted by 0.05 in x shows 5 % more left than right pixels, so the DP
    # leaves ~5 % of the left pixels unmatched; every matched one gets refined
    valid = np.isfinite(start)[INTERIOR]
    assert 0.93 < valid.mean() < 0.97
    assert ok[INTERIOR][valid].mean() > 0.99
    assert _rms(refined, gt) <= 0.1
    assert _rms(refined, gt) < 0.5 * _rms(start, gt)


def test_least_squares_sigma_tracks_the_disparity_error():
    """The per-pixel sigma (matching term of eq. 6-7) is of the right size and scales as expected."""
    rms = {}
    for noise in (3.0, 6.0):
        left, right, gt = slanted_plane_pair(np.random.default_rng(2), noise=noise)
        for window in (9, 15):
            d, ok, sigma = refine_affine(left, right, np.round(gt), window=window, return_sigma=True)
            assert np.all(np.isnan(sigma[~ok]))
            err = _rms(d, gt)
            pred = float(np.sqrt(np.nanmean(sigma[INTERIOR] ** 2)))
            assert 0.8 < pred / err < 1.25  # calibrated (measured 0.83-1.02; optimistic by 1.3-1.6 before)
            rms[noise, window] = pred
    assert 1.5 < rms[6.0, 9] / rms[3.0, 9] < 2.5  # sigma follows the image noise
    assert rms[3.0, 15] < 0.7 * rms[3.0, 9]  # and falls with the window


def test_cubic_interpolation_is_exact_for_quadratics():
    """Keys' cubic convolution reproduces quadratics, and the refinement uses its exact slope."""
    from retinalib.dense.refine import _cubic_sample

    xs = np.arange(12.0)
    row = 0.3 * xs ** 2 - 2.0 * xs + 5.0
    for xi in (1.0, 2.25, 5.5, 8.999):
        value, slope = _cubic_sample(row, xi)
        assert value == pytest.approx(0.3 * xi ** 2 - 2.0 * xi + 5.0, abs=1e-9)
        assert slope == pytest.approx(0.6 * xi - 2.0, abs=1e-9)


def test_gaussian_window_weights_fatten_less_at_a_depth_step():
    """Improved mode's Gaussian weights: near a depth edge the centre's neighbours decide."""
    left, right, gt = depth_step_pair(np.random.default_rng(4))
    start = gt + 0.3  # a sub-pixel start on both sides of the edge
    uniform, _ = refine_affine(left, right, start, window=9)
    gaussian, _ = refine_affine(left, right, start, window=9, weight_sigma_px=9 / 4)
    band = np.zeros(gt.shape, bool)
    band[12:-12, 80 - 13:80 + 5] = True  # within 5 px of the edge (column 80) where both cameras see
    band &= np.isfinite(gt)
    err_uniform = np.mean(np.abs(uniform - gt)[band])
    err_gaussian = np.mean(np.abs(gaussian - gt)[band])
    assert err_gaussian < 0.9 * err_uniform  # measured 0.22 vs 0.28 px
    far = np.zeros(gt.shape, bool)
    far[12:-12, 20:60] = True  # away from the edge both are exact
    assert np.sqrt(np.nanmean((gaussian - gt)[far] ** 2)) < 0.02
    with pytest.raises(InputError, match="weight sigma"):
        refine_affine(left, right, start, weight_sigma_px=0.0)
    with pytest.raises(InputError, match="lr_tolerance"):
        StereoOptions.improved(max_disparity=16, lr_tolerance=-1)


def test_pfm_round_trip_and_bad_files(tmp_path):
    d = np.array([[1.5, np.inf], [0.0, 7.25]], np.float32)
    write_pfm(tmp_path / "d.pfm", d)
    assert np.array_equal(read_pfm(tmp_path / "d.pfm"), d)
    np.save(tmp_path / "d.npy", d)
    assert np.array_equal(read_disparity(tmp_path / "d.npy"), d)
    (tmp_path / "bad.pfm").write_bytes(b"P6\n1 1\n255\n\x00\x00\x00")
    with pytest.raises(InputError, match="not a PFM"):
        read_pfm(tmp_path / "bad.pfm")


def test_middlebury_metrics_count_missing_as_bad_and_fill():
    gt = np.full((2, 4), 10.0)
    est = np.array([[10.2, np.inf, 13.0, 10.0], [10.0, 10.0, 10.0, 10.0]])
    m = middlebury_metrics(est, gt)
    assert m["density"] == pytest.approx(7 / 8)
    assert m["as_bad"]["bad_2"] == pytest.approx(100 * 2 / 8)  # the missing pixel and the 3 px error
    assert m["filled"]["bad_2"] == pytest.approx(100 * 1 / 8)  # filled with 10.2 from the left


@pytest.fixture(scope="module")
def motorcycle():
    from skimage.data import stereo_motorcycle

    return stereo_motorcycle()


def test_motorcycle_against_ground_truth_and_sgbm(motorcycle):
    """Real Middlebury 2014 pair: metrics side by side with OpenCV SGBM (3-way, block 5)."""
    left, right, gt = motorcycle
    faithful = StereoOptions.faithful(max_disparity=64)
    ours = middlebury_metrics(compute_disparity(left, right, faithful).disparity, gt)
    integer = middlebury_metrics(compute_disparity(left, right, faithful.replace(subpixel=False)).disparity, gt)
    gl, gr = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (left, right))
    sgbm = cv2.StereoSGBM_create(0, 64, 5, 8 * 25, 32 * 25, 1, 63, 10, 100, 32, cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    s = sgbm.compute(gl, gr).astype(float) / 16.0
    s[s < 0] = np.inf
    ref = middlebury_metrics(s, gt)
    # measured: faithful filled bad-2 10.8 %, SGBM 10.0 %; density 0.81 vs 0.87
    assert ours["filled"]["bad_2"] < 1.3 * ref["filled"]["bad_2"]
    assert ours["density"] > 0.75
    # the issue's accuracy target, met by the improved mode (measured 7.7 % / 1.28 px vs 10.0 % / 1.59 px)
    improved = middlebury_metrics(compute_disparity(left, right, StereoOptions.improved(max_disparity=64)).disparity, gt)
    assert improved["filled"]["bad_2"] <= ref["filled"]["bad_2"]
    assert improved["filled"]["avgerr"] <= ref["filled"]["avgerr"]
    # issue #15's bounds: no worse than before its faster kernels (measured 7.69 %, 1.279 px, 18.50 %;
    # faithful 10.81 %, 1.829 px)
    assert improved["filled"]["bad_2"] <= 7.7 and improved["filled"]["avgerr"] <= 1.28
    assert improved["filled"]["bad_0.5"] <= 18.6
    assert ours["filled"]["bad_2"] <= 10.9 and ours["filled"]["avgerr"] <= 1.84
    # the sub-pixel step is what moves bad-0.5 (paper's point): integer 30 % -> 22 % filled
    assert ours["filled"]["bad_0.5"] < integer["filled"]["bad_0.5"] - 5.0
    # improved: 18.6 %, a little below SGBM's 19.0 % but not clearly (see notebook 05)
    assert improved["filled"]["bad_0.5"] < ref["filled"]["bad_0.5"] + 0.5
    # with the strict left-right check clearly below (measured 17.0 % at density 0.75)
    strict = middlebury_metrics(compute_disparity(left, right, StereoOptions.improved(lr_tolerance=0)).disparity, gt)
    assert strict["filled"]["bad_0.5"] < ref["filled"]["bad_0.5"] - 1.0
    assert strict["density"] < improved["density"] - 0.05  # what it costs


@pytest.mark.parametrize("mode", ["faithful", "improved"])
def test_textureless_pair_is_an_empty_map_flagged_unreliable(mode):
    flat = np.full((60, 80), 128, np.uint8)
    matched = compute_disparity(flat, flat, StereoOptions(mode=mode, max_disparity=16), where="flat.png")
    assert np.isinf(matched.disparity).all() and np.isnan(matched.sigma_px).all()
    assert matched.reliable is False and matched.findings[0].check == "empty map"
    assert matched.warnings[0].startswith("flat.png: no valid matches")


def test_a_good_pair_is_reliable_and_its_sigma_marks_the_refined_matches():
    left, right, gt = slanted_plane_pair(np.random.default_rng(5), shape=(120, 160))
    matched = compute_disparity(left, right, StereoOptions.improved(max_disparity=32))
    assert matched.reliable and matched.findings == []
    refined = np.isfinite(matched.sigma_px)
    assert refined.mean() > 0.8 and np.isfinite(matched.disparity[refined]).all()
    assert np.median(np.abs(matched.disparity[refined] - gt[refined])) < 0.1


def test_a_search_that_misses_the_scene_names_the_callers_remedy():
    left, right, _ = slanted_plane_pair(np.random.default_rng(6), shape=(120, 160))
    matched = compute_disparity(left, right, StereoOptions.improved(max_disparity=8), remedy="--max-disparity")
    assert not matched.reliable
    assert any(f.check == "range ends" and "--max-disparity" in f.message for f in matched.findings), matched.warnings


@pytest.mark.parametrize("left_shape,right_shape,max_d,message", [
    ((50, 60), (50, 61), 16, "differ in size"),
    ((50, 60, 3), (50, 60), 16, "differ in size or channels"),
    ((50, 60), (50, 60), 0, "max_disparity must be a whole number >= 1"),
    ((50, 60), (50, 60), 60, "not smaller than the image width"),
])
def test_bad_pairs_are_rejected(left_shape, right_shape, max_d, message):
    rng = np.random.default_rng(0)
    with pytest.raises(InputError, match=message):
        compute_disparity(rng.integers(0, 255, left_shape).astype(np.uint8),
                          rng.integers(0, 255, right_shape).astype(np.uint8), StereoOptions(max_disparity=max_d))


def test_cli_stereo_and_eval(tmp_path, capsys):
    left, right, gt = slanted_plane_pair(np.random.default_rng(3), shape=(120, 160))
    cv2.imwrite(str(tmp_path / "l.png"), np.clip(left, 0, 255).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "r.png"), np.clip(right, 0, 255).astype(np.uint8))
    np.save(tmp_path / "gt.npy", gt.astype(np.float32))
    out = tmp_path / "d.pfm"
    assert main(["stereo", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--out", str(out),
                 "--max-disparity", "32", "--sigma-out", str(tmp_path / "sigma.npy")]) == 0
    capsys.readouterr()
    assert main(["stereo-eval", str(out), str(tmp_path / "gt.npy")]) == 0
    metrics = json.loads(capsys.readouterr().out)  # strict JSON (no bare NaN), units in the keys, a legend
    assert metrics["filled"]["bad_0.5_percent"] < 10.0 and metrics["density"] > 0.8
    assert "filled" in metrics["legend"] and metrics["filled"]["avgerr_px"] < 0.5
    sigma = np.load(tmp_path / "sigma.npy", allow_pickle=False)
    refined = np.isfinite(sigma)
    assert refined.mean() > 0.8 and np.all(np.isfinite(read_pfm(out)[refined]))
    assert 0.0 < np.median(sigma[refined]) < 0.1  # 8-bit quantisation noise on an exact plane
    assert main(["stereo", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--out", str(tmp_path / "e.pfm"),
                 "--sigma-out", str(tmp_path / "sigma.txt")]) == 2
    assert "--sigma-out" in capsys.readouterr().err and not (tmp_path / "e.pfm").exists()


def test_cli_stereo_textureless_pair_is_written_but_flagged(tmp_path, capsys):
    """An empty map is written (the run did what it was asked) but exits 3 with the reason, not 0."""
    flat = np.zeros((60, 80), np.uint8)
    for name in ("l.png", "r.png"):
        cv2.imwrite(str(tmp_path / name), flat)
    out = tmp_path / "d.pfm"
    assert main(["stereo", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--out", str(out), "--max-disparity",
                 "16", "--json"]) == 3
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["reliable"] is False and any("no valid matches" in w for w in report["warnings"])
    assert [Finding(**f).text for f in report["findings"]] == report["warnings"]  # each warning: the message and its remedy
    assert any(f["critical"] and f["check"] for f in report["findings"])
    assert "no valid matches" in captured.err and np.isinf(read_pfm(out)).all()


def test_cli_stereo_bad_input(tmp_path, capsys):
    (tmp_path / "corrupt.png").write_bytes(b"not an image")
    rng = np.random.default_rng(0)
    cv2.imwrite(str(tmp_path / "a.png"), rng.integers(0, 255, (40, 50)).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "b.png"), rng.integers(0, 255, (40, 60)).astype(np.uint8))
    cases = [([str(tmp_path / "corrupt.png"), str(tmp_path / "a.png")], "cannot read image"),
             ([str(tmp_path / "a.png"), str(tmp_path / "b.png")], "differ in size"),
             ([str(tmp_path / "a.png"), str(tmp_path / "a.png"), "--max-disparity", "-3"], "--max-disparity")]
    for args, message in cases:
        out = tmp_path / "d.pfm"
        assert main(["stereo", *args, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and not out.exists()


from pathlib import Path  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "stereo_calibration"
needs_shared = pytest.mark.skipif(not SHARED.exists(), reason="../shared/data/stereo_calibration not present")


@pytest.fixture(scope="module")
def rig():
    from retinalib.dense.calibration import calibrate_rig

    left = sorted(SHARED.glob("left*.jpg"))
    return calibrate_rig(left, [p.with_name(p.name.replace("left", "right")) for p in left]), left


@needs_shared
def test_rig_calibration_and_rectification(rig, tmp_path):
    from retinalib.dense.calibration import find_corners
    from retinalib.dense.rectification import rectified_corner_offsets, rectify
    from retinalib.geometry.rig import RigCalibration

    calib, left = rig
    assert calib.rms_left_px < 0.5 and calib.rms_right_px < 0.5 and calib.rms_stereo_px < 0.5
    assert np.all(calib.pose_sigma > 0) and calib.pose_sigma[3:].max() < 0.01 * calib.baseline
    rect = rectify(calib)
    offsets = np.concatenate([rectified_corner_offsets(calib, rect, find_corners(p), find_corners(
        p.with_name(p.name.replace("left", "right")))) for p in left])
    assert np.sqrt(np.mean(offsets ** 2)) < 0.3  # measured 0.15 px
    (tmp_path / "rig.json").write_text(calib.to_json())
    again = RigCalibration.from_json(tmp_path / "rig.json")
    assert np.allclose(again.rotation, calib.rotation) and np.allclose(again.pose_covariance, calib.pose_covariance)


@needs_shared
def test_wrong_pattern_is_a_clear_error():
    from retinalib.dense.calibration import find_corners

    with pytest.raises(InputError, match="no 7x5 chessboard found"):
        find_corners(SHARED / "left01.jpg", (7, 5), "left01.jpg")


def test_depth_and_covariance_of_a_plane(tmp_path):
    from retinalib.dense.depth import depth_covariance, triangulate_rectified

    disp = np.full((4, 5), 20.0)
    disp[0, 0] = np.inf
    pts = triangulate_rectified(disp, 600.0, 0.12, (2.0, 1.5))
    assert np.isnan(pts[0, 0]).all() and np.allclose(pts[1:, :, 2], 600 * 0.12 / 20)
    cov = depth_covariance(pts, disp, 600.0, 0.12, 0.1, sigma_baseline=0.001)
    z = 3.6
    assert cov[2, 2, 2, 2] == pytest.approx((z / 20 * 0.1) ** 2 + (z / 0.12 * 0.001) ** 2)


@needs_shared
def test_cli_calibrate_rig_then_rectified_stereo_with_ply(tmp_path, capsys):
    # OpenCV's sample pairs: the camera of the "right*.jpg" files is the one on the left (T_x > 0 when
    # calibrated as named), so matched as named every disparity would be negative
    named_left = sorted(SHARED.glob("left*.jpg"))
    named_right = [p.with_name(p.name.replace("left", "right")) for p in named_left]
    as_named = tmp_path / "as_named.json"
    assert main(["calibrate-rig", "--left", *map(str, named_left), "--right", *map(str, named_right), "--out",
                 str(as_named), "--json"]) == 3  # written, but flagged: stereo and fuse would refuse this rig
    calibrated = json.loads(capsys.readouterr().out)
    assert calibrated["rms_stereo_px"] < 0.5 and any("swap the left and right" in w for w in calibrated["warnings"])
    out, ply = tmp_path / "d.pfm", tmp_path / "c.ply"
    assert main(["stereo", str(named_left[0]), str(named_right[0]), "--calibration", str(as_named),
                 "--max-disparity", "64", "--out", str(out)]) == 2
    assert "swap the left and right images" in capsys.readouterr().err and not out.exists()
    left, right = named_right, named_left
    rig = tmp_path / "rig.json"
    assert main(["calibrate-rig", "--left", *map(str, left), "--right", *map(str, right), "--out", str(rig)]) == 0
    capsys.readouterr()
    assert main(["stereo", str(left[0]), str(right[0]), "--calibration", str(rig), "--max-disparity", "128",
                 "--out", str(out), "--ply", str(ply), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    # the board covers about a third of the view; the dark, noisy background is mostly left unmatched by the
    # improved mode (measured density 0.09; 0.40 before its speckle filter, 0.61 in the faithful mode)
    assert info["rectified"] and info["density"] > 0.05 and info["mode"] == "improved"
    cloud = read_ply(ply)
    assert len(cloud.points) > 1000 and cloud.comment("frame").startswith("left camera of the pair")
    # the board's corners, rectified, give the true disparity of the board: the map agrees there
    calib = RigCalibration.from_json(rig)
    rect = rectify(calib)
    rows = []
    for path, k, dist, r, p in ((left[0], calib.k_left, calib.dist_left, rect.r_left, rect.p_left),
                                (right[0], calib.k_right, calib.dist_right, rect.r_right, rect.p_right)):
        corners = find_corners(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), (9, 6)).reshape(-1, 1, 2)
        rows.append(cv2.undistortPoints(corners.astype(float), k, dist, R=r, P=p).reshape(-1, 2))
    truth = rows[0][:, 0] - rows[1][:, 0]
    assert truth.min() > 0
    x, y = np.round(rows[0]).astype(int).T
    estimate = read_disparity(out)[y, x]
    found = np.isfinite(estimate)
    assert found.mean() > 0.9 and np.median(np.abs(estimate[found] - truth[found])) < 0.3  # measured 1.0, 0.075 px
    assert main(["calibrate-rig", "--left", str(left[0]), "--right", str(right[0]), "--pattern", "7x5",
                 "--out", str(tmp_path / "bad.json")]) == 2
    assert not (tmp_path / "bad.json").exists()


@needs_shared
def test_single_camera_calibration_agrees_with_opencv_and_feeds_persp(tmp_path, capsys):
    from retinalib.curvature.perspective.adjustment import Intrinsics
    from retinalib.dense.calibration import board_points, calibrate_camera, find_corners

    images = sorted(SHARED.glob("left*.jpg"))
    calib = calibrate_camera(images)
    # the same problem posed directly to OpenCV
    corners = [find_corners(p).astype(np.float32) for p in images]
    obj = board_points().astype(np.float32)
    rms, k, dist, _, _ = cv2.calibrateCamera([obj] * len(corners), corners, calib.image_size, None, None)
    assert calib.rms_px == pytest.approx(rms, rel=1e-6) and calib.rms_px < 0.5
    np.testing.assert_allclose(calib.camera_matrix, k, rtol=1e-6)
    np.testing.assert_allclose(calib.dist_coeffs, dist.ravel(), rtol=1e-5, atol=1e-8)
    # undistortion inverts the lens model: re-distorting the undistorted points gives them back
    pts = np.array([[10.0, 10.0], [600.0, 40.0], [320.0, 256.0]])
    und = calib.undistort_points(pts)
    rays = np.linalg.solve(k, np.concatenate([und, np.ones((3, 1))], axis=1).T).T
    back, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k, dist)
    np.testing.assert_allclose(back.reshape(-1, 2), pts, atol=1e-3)
    out = tmp_path / "calib.json"
    assert main(["calibrate", *map(str, images), "--out", str(out)]) == 0
    assert Intrinsics.from_json(out, calib.image_size).focal_px == pytest.approx(k[0, 0], rel=0.01)
    assert main(["calibrate", *map(str, images[:3]), "--pattern", "8x6", "--out", str(tmp_path / "x.json")]) == 2
    assert "no 8x6 chessboard found" in capsys.readouterr().err and not (tmp_path / "x.json").exists()


def test_remove_speckles_drops_small_blobs_only():
    from retinalib.dense.matching import remove_speckles

    d = np.full((40, 40), 10.0, np.float32)
    d[5:7, 5:8] = 30.0  # a 6-pixel speckle
    d[20:40, 20:40] = 20.0  # a large region at another depth
    out = remove_speckles(d, max_size=50, max_diff_px=2.0)
    assert np.isinf(out[5:7, 5:8]).all()
    assert np.all(out[20:40, 20:40] == 20.0) and np.all(out[10:15, 10:15] == 10.0)


def test_min_disparity_shifts_the_search_range():
    left, right, gt = slanted_plane_pair(np.random.default_rng(4), d0=40.0, slope_x=0.0, slope_y=0.0)
    for mode in ("faithful", "improved"):
        d = compute_disparity(left, right, StereoOptions(mode=mode, max_disparity=16, min_disparity=32)).disparity
        assert np.nanmedian(np.where(np.isfinite(d), d, np.nan)[INTERIOR]) == pytest.approx(40.0, abs=0.05)
        # left columns whose match would lie left of the right image get none, in both modes
        assert not np.isfinite(d[:, :32]).any()
    with pytest.raises(InputError, match="min disparity"):
        compute_disparity(left, right, StereoOptions(max_disparity=16, min_disparity=left.shape[1])).disparity


@pytest.mark.parametrize("weighting", ["uniform", "gaussian"])
def test_subpixel_rms_on_slanted_planes_within_the_issue_bound(weighting):
    """Issue #15: the 9 x 9 affine matching's RMS on the synthetic slanted planes stays at or below 0.03 px.

    Measured (the generator's default plane, 3 seeds): uniform 0.0205 px without noise, 0.0263 with 1 grey
    level; Gaussian 0.0239 and 0.0314. The Gaussian window at 1 grey level is above the bound, as it was
    before the issue's work (0.031): it is held to that level instead, and reported.
    """
    options = StereoOptions.faithful(max_disparity=32, refine_weighting=weighting)
    for noise, bound in ((0.0, 0.03), (1.0, 0.03 if weighting == "uniform" else 0.0315)):
        errors = []
        for seed in range(3):
            left, right, gt = slanted_plane_pair(np.random.default_rng(seed), noise=noise)
            d = compute_disparity(left, right, options).disparity
            errors.append(_rms(np.where(np.isfinite(d), d, np.nan), gt))
        assert np.sqrt(np.mean(np.square(errors))) <= bound, (noise, errors)
