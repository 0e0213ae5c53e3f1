"""The rig's joint covariance and the depth covariance (Koch eq. 6-7) against Monte Carlo.

No images are rendered: the rendered chessboard set's exact corners
(``chessboard_rig_truth`` of the committed manifest) get Gaussian noise and are calibrated by the
corner-based part of ``calibrate_rig``; the depth's Monte Carlo re-triangulates with OpenCV's
own projection and undistortion, independently of ``retinalib.dense.depth``.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from retinalib.dense import calibration as cal
from retinalib.dense import depth as dp
from retinalib.dense.rectification import rectify
from retinalib.errors import InputError
from retinalib.geometry.rig import RIG_PARAMETERS, RigCalibration
from retinalib.synthetic.chessboard import chessboard_rig_truth
from retinalib.synthetic.chessboard_files import DEFAULT_MANIFEST, load_manifest

#: Corner noise per coordinate (px): the real photos' residual level (0.097 px on ../shared's 14 pairs).
CORNER_NOISE_PX = 0.1
N_RECALIBRATIONS = 40
N_DRAWS = 2000


@pytest.fixture(scope="module")
def setting():
    config, _ = load_manifest(DEFAULT_MANIFEST)
    truth = chessboard_rig_truth(config)
    obj = cal.board_points(config.pattern, config.square_size_mm)
    return config, truth, obj


def _noisy(truth, rng):
    return (truth.corners_left + rng.normal(0.0, CORNER_NOISE_PX, truth.corners_left.shape),
            truth.corners_right + rng.normal(0.0, CORNER_NOISE_PX, truth.corners_right.shape))


@pytest.fixture(scope="module")
def rig(setting):
    config, truth, obj = setting
    return cal._calibrate_from_corners(obj, *_noisy(truth, np.random.default_rng(0)), config.image_size)


@pytest.fixture(scope="module")
def resampled(setting):
    config, truth, obj = setting
    rng = np.random.default_rng(1)
    rigs = [cal._calibrate_from_corners(obj, *_noisy(truth, rng), config.image_size) for _ in range(N_RECALIBRATIONS)]
    return np.array([r.parameters for r in rigs]), np.array([r.rig_covariance for r in rigs])


def _true_parameters(truth) -> np.ndarray:
    cams = [[k[0, 0], k[1, 1], k[0, 2], k[1, 2], d[0], d[1]] for k, d in ((truth.k_left, truth.dist_left),
                                                                         (truth.k_right, truth.dist_right))]
    return np.concatenate([cv2.Rodrigues(truth.rotation)[0].ravel(), truth.translation_mm, *cams])


def test_rig_covariance_is_the_joint_one_linearised_at_the_joint_solution(setting, rig):
    config, truth, obj = setting
    sol = cal._joint_solution(obj, *_noisy(truth, np.random.default_rng(0)), config.image_size)
    jac, resid = cal._joint_problem(**{k: sol[k] for k in cal._PROBLEM_KEYS})
    # OpenCV's stereo RMS is per corner (both coordinates): the residuals are those of its solution
    assert np.sqrt(2 * np.mean(resid ** 2)) == pytest.approx(sol["rms"][2], rel=1e-6)
    cov = cal._joint_covariance(**{k: sol[k] for k in cal._PROBLEM_KEYS})
    step = np.linalg.solve(jac.T @ jac, -jac.T @ resid)  # one Gauss-Newton step: ~0 at the optimum
    assert np.abs(step / np.sqrt(np.diag(cov))).max() < 0.01  # measured 0.001
    assert rig.rig_covariance.shape == (18, 18) and len(RIG_PARAMETERS) == 18
    np.testing.assert_allclose(rig.rig_covariance, cov[:18, :18], rtol=1e-12)
    np.testing.assert_array_equal(rig.pose_covariance, rig.rig_covariance[:6, :6])
    np.testing.assert_allclose(rig.std_left[:6], np.sqrt(np.diag(rig.rig_covariance))[6:12])
    # the intrinsics are correlated with the pose: the 6 x 6 block alone is not the whole story
    corr = rig.rig_covariance / np.outer(*(2 * [np.sqrt(np.diag(rig.rig_covariance))]))
    assert np.abs(corr[:6, 6:]).max() > 0.3


def test_rig_covariance_matches_resampled_calibrations(setting, rig, resampled):
    _, truth, _ = setting
    thetas, covs = resampled
    predicted = np.sqrt(np.diag(rig.rig_covariance))
    ratio = thetas.std(axis=0, ddof=1) / predicted
    names = RIG_PARAMETERS
    checked = [names.index(n) for n in ("rx", "ry", "rz", "tx", "ty", "tz", "fx_left", "fy_left", "fx_right",
                                        "fy_right")]
    assert np.all((ratio[checked] > 0.7) & (ratio[checked] < 1.4)), dict(zip(names, np.round(ratio, 2)))
    # the whole matrix, correlations included: the errors' Mahalanobis norm has mean 18 (chi-square, 18 dof)
    err = thetas - _true_parameters(truth)
    chi2 = np.einsum("ni,nij,nj->n", err, np.linalg.inv(covs), err)
    assert 0.7 * 18 < chi2.mean() < 1.4 * 18, chi2.mean()
    # each calibration's own covariance estimates the same spread (the residual variance is estimated)
    assert np.all(np.abs(np.sqrt(np.einsum("nii->ni", covs)).mean(axis=0) / predicted - 1) < 0.15)


def test_parameters_round_trip_and_json(rig, tmp_path):
    again = rig.with_parameters(rig.parameters)
    np.testing.assert_allclose(again.rotation, rig.rotation, atol=1e-15)
    np.testing.assert_allclose(again.parameters, rig.parameters, rtol=1e-12)
    moved = rig.with_parameters(rig.parameters + np.eye(18)[6])
    assert moved.k_left[0, 0] == pytest.approx(rig.k_left[0, 0] + 1) and rig.k_left[0, 0] != moved.k_left[0, 0]
    moved = rig.with_parameters(rig.parameters + 1e-3 * np.eye(18)[17])  # k2 of the right camera
    assert moved.dist_right.ravel()[1] == pytest.approx(rig.dist_right.ravel()[1] + 1e-3)
    assert moved.dist_right.shape == rig.dist_right.shape and moved.dist_left is not rig.dist_left
    with pytest.raises(InputError, match="18 finite numbers"):
        rig.with_parameters(np.zeros(6))
    path = tmp_path / "rig.json"
    path.write_text(rig.to_json())
    back = RigCalibration.from_json(path)
    np.testing.assert_allclose(back.rig_covariance, rig.rig_covariance, rtol=1e-15)
    np.testing.assert_array_equal(back.parameter_covariance, rig.rig_covariance)
    d = json.loads(rig.to_json())
    assert d["rig_parameters"] == list(RIG_PARAMETERS)
    for key in ("rig_covariance", "rig_parameters"):  # a file from before: the pose block only
        d.pop(key)
    path.write_text(json.dumps(d))
    old = RigCalibration.from_json(path)
    assert old.rig_covariance is None
    full = old.parameter_covariance
    np.testing.assert_allclose(full[:6, :6], rig.pose_covariance, rtol=1e-15)
    np.testing.assert_allclose(np.diag(full)[6:12], rig.std_left[:6] ** 2, rtol=1e-12)
    assert not full[:6, 6:].any()  # the correlations are unknown there


@pytest.mark.parametrize("edit,message", [
    (lambda c: c.__setitem__(slice(None), [row[:17] for row in c[:17]]), "must have shape"),
    (lambda c: c[0].__setitem__(1, c[0][1] + 1.0), "symmetric"),
    (lambda c: c[0].__setitem__(0, c[0][0] * 2), "pose block"),
    (lambda c: c[17].__setitem__(17, -1.0), "positive semi-definite"),
])
def test_bad_rig_covariance_in_json_is_refused(rig, tmp_path, edit, message):
    d = json.loads(rig.to_json())
    edit(d["rig_covariance"])
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(InputError, match=message):
        RigCalibration.from_json(path)


def _sparse_disparity(rig, rect, pixels, depths):
    """A disparity map (rig's image) finite only at ``pixels`` (x, y): the depth ``Z`` of each, d = f B / Z."""
    w, h = rig.image_size
    d = np.full((h, w), np.nan)
    for (x, y), z in zip(pixels, depths, strict=True):
        d[y, x] = rect.focal_px * rect.baseline / z
    return d


#: Pixels of the 640 x 480 rectified image: centre, near the corners, and between; two depths (mm).
PIXELS = [(320, 240), (30, 25), (610, 455), (150, 380), (500, 100)]
DEPTHS_MM = (500.0, 1200.0)


def test_model_points_and_jacobian(rig):
    rect = rectify(rig)
    pixels = PIXELS * 2
    depths = [DEPTHS_MM[0]] * len(PIXELS) + [DEPTHS_MM[1]] * len(PIXELS)
    xy = np.array(pixels, float)
    disp = np.array([rect.focal_px * rect.baseline / z for z in depths])
    rays = dp._rectified_rays(rig, rect, xy, disp)
    theta = rig.parameters
    points = dp._rig_points(rays, theta)
    w, h = rig.image_size
    full = dp.triangulate_rectified(_sparse_disparity(rig, rect, PIXELS, [DEPTHS_MM[0]] * 5), rect.focal_px,
                                    rect.baseline, rect.p_left[:2, 2])
    np.testing.assert_allclose(points[:5], [full[y, x] for x, y in PIXELS], rtol=1e-10)
    np.testing.assert_allclose(points[:, 2], depths, rtol=1e-10)
    jac = dp._rig_jacobian(rays, theta)
    steps = np.array([1e-6] * 3 + [1e-5] * 3 + ([1e-3] * 4 + [1e-6] * 2) * 2)
    fd = np.stack([(dp._rig_points(rays, theta + s * e) - dp._rig_points(rays, theta - s * e)) / (2 * s)
                   for s, e in zip(steps, np.eye(18), strict=True)], axis=-1)
    scale = np.abs(fd).max(axis=(0, 1))
    assert np.all(np.abs(jac - fd).max(axis=(0, 1)) <= 1e-5 * scale)


def test_model_inverts_the_measurement_of_a_true_rig(rig):
    """A point seen by a (perturbed) true rig, measured through the estimated rectification, is given back."""
    rect = rectify(rig)
    rng = np.random.default_rng(5)
    cov = rig.rig_covariance
    true_theta = rig.parameters + 3 * np.linalg.cholesky(cov + 1e-30 * np.eye(18)) @ rng.normal(size=18)
    true = rig.with_parameters(true_theta)
    points_left = np.array([[-200.0, -150.0, 700.0], [0.0, 0.0, 1000.0], [250.0, 120.0, 1400.0]])
    measured = []
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for (k, dist, r, t), (k_est, dist_est, rr, p) in (
            ((true.k_left, true.dist_left, np.zeros(3), np.zeros(3)), (rig.k_left, rig.dist_left, rect.r_left,
                                                                       rect.p_left)),
            ((true.k_right, true.dist_right, true_theta[:3], true_theta[3:6]), (rig.k_right, rig.dist_right,
                                                                                rect.r_right, rect.p_right))):
        u = cv2.projectPoints(points_left, r, t, k, dist)[0]  # where the true rig images the point
        measured.append(cv2.undistortPoints(u, k_est, dist_est, R=rr, P=p, criteria=crit).reshape(-1, 2))  # rectified
    (xl, yl), (xr, _) = measured[0].T, measured[1].T  # the matcher measures the right column only
    rays = dp._rectified_rays(rig, rect, np.stack([xl, yl], axis=1), xl - xr)
    expected = points_left @ np.asarray(rect.r_left).T
    estimate_error = np.abs(dp._rig_points(rays, rig.parameters) - expected).max()
    model_error = np.abs(dp._rig_points(rays, true_theta) - expected).max()
    assert estimate_error > 0.1 and model_error < 1e-3 * estimate_error, (estimate_error, model_error)


def _monte_carlo_points(rig, rect, xy, disp, theta, rng_d, sigma_d):
    """Re-triangulate with OpenCV for rig parameters ``theta`` and disparities perturbed by ``sigma_d`` (independent code)."""
    d = disp + rng_d.normal(0.0, sigma_d, disp.shape)
    f, cy = rect.p_left[0, 0], rect.p_left[1, 2]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)

    def original(x, y, rr, p, k, dist):  # the rectification warp of the estimated rig: fixed
        q = np.stack([(x - p[0, 2]) / f, (y - cy) / f, np.ones_like(x)], axis=1) @ np.asarray(rr)
        return cv2.projectPoints(q, np.zeros(3), np.zeros(3), k, dist)[0]

    true = rig.with_parameters(theta)
    u_l = original(xy[:, 0], xy[:, 1], rect.r_left, rect.p_left, rig.k_left, rig.dist_left)
    n_l = cv2.undistortPoints(u_l, true.k_left, true.dist_left, criteria=crit).reshape(-1, 2)
    rays_r = []
    for dy in (-1.0, 1.0):
        u = original(xy[:, 0] - d, xy[:, 1] + dy, rect.r_right, rect.p_right, rig.k_right, rig.dist_right)
        rays_r.append(np.c_[cv2.undistortPoints(u, true.k_right, true.dist_right, criteria=crit).reshape(-1, 2),
                            np.ones(len(d))])
    rho = np.c_[n_l, np.ones(len(d))]
    m = np.cross(*rays_r)
    lam = -(m @ true.translation) / np.einsum("ni,ni->n", m, rho @ true.rotation.T)
    return (lam[:, None] * rho) @ np.asarray(rect.r_left).T


def test_depth_covariance_matches_monte_carlo(rig):
    rect = rectify(rig)
    sigma_d = 0.05
    rng = np.random.default_rng(7)
    theta0 = rig.parameters
    vals, vecs = np.linalg.eigh(rig.rig_covariance)
    root = vecs * np.sqrt(np.maximum(vals, 0.0))
    for z in DEPTHS_MM:
        disparity = _sparse_disparity(rig, rect, PIXELS, [z] * len(PIXELS))
        cov = dp.rig_depth_covariance(rig, rect, disparity, sigma_d)
        assert cov.valid.sum() == len(PIXELS) and cov.parameter_names == RIG_PARAMETERS
        xy = np.array(PIXELS, float)
        disp = disparity[xy[:, 1].astype(int), xy[:, 0].astype(int)]
        draws = np.array([_monte_carlo_points(rig, rect, xy, disp, theta0 + root @ rng.normal(size=18), rng, sigma_d)
                          for _ in range(N_DRAWS)])  # (draws, pixels, 3)
        pix = np.array(PIXELS)
        predicted = cov.between(pix, pix)
        total = cov.total()[pix[:, 1], pix[:, 0]]
        np.testing.assert_allclose(predicted, total, rtol=0, atol=1e-12 * np.abs(total).max())
        sd_ratio = draws.std(axis=0, ddof=1) / np.sqrt(np.einsum("nii->ni", predicted))
        assert np.all((sd_ratio > 0.85) & (sd_ratio < 1.15)), (z, np.round(sd_ratio, 3))
        # both terms matter here, and the rig's is shared: the depths of two pixels are correlated
        sys_z, match_z = cov.sigma_z("systematic")[pix[:, 1], pix[:, 0]], cov.sigma_z("matching")[pix[:, 1], pix[:, 0]]
        assert np.all(sys_z > 0.1 * match_z) and np.any(sys_z > match_z)
        joint = cov.joint(pix)
        zz = joint[2::3, 2::3]
        corr_pred = zz / np.sqrt(np.outer(np.diag(zz), np.diag(zz)))
        corr_mc = np.corrcoef(draws[:, :, 2].T)
        assert np.abs(corr_mc - corr_pred).max() < 0.1, np.round(corr_mc - corr_pred, 3)
        assert np.abs(corr_pred[np.triu_indices(len(PIXELS), 1)]).max() > 0.3


def test_systematic_depth_error_grows_faster_than_z(rig):
    rect = rectify(rig)
    sig = []
    for z in DEPTHS_MM:
        cov = dp.rig_depth_covariance(rig, rect, _sparse_disparity(rig, rect, PIXELS, [z] * len(PIXELS)), 0.05)
        pix = np.array(PIXELS)
        sig.append(np.stack([cov.sigma_z(t)[pix[:, 1], pix[:, 0]] for t in ("matching", "systematic")]))
    exponent = np.log(sig[1] / sig[0]) / np.log(DEPTHS_MM[1] / DEPTHS_MM[0])
    np.testing.assert_allclose(exponent[0], 2.0, atol=1e-9)  # eq. 6: the matching term grows like Z^2
    # the rig's: the baseline and focal lengths scale every depth (Z), the rotation and principal points
    # act like a disparity offset (Z^2); the distortion's error depends on where the right pixel x - d
    # lands, which moves with Z, so near the corners it is no pure power (measured 1.29-2.12)
    assert np.all(exponent[1] > 1.0), exponent[1]
    assert exponent[1][0] < 2.0  # at the centre: between the scale and the offset terms (measured 1.29)


def test_depth_covariance_api_and_bad_input(rig):
    rect = rectify(rig)
    w, h = rig.image_size
    disparity = _sparse_disparity(rig, rect, PIXELS[:2], [800.0, 800.0])
    sigma = np.full((h, w), 0.05)
    sigma[PIXELS[1][1], PIXELS[1][0]] = np.nan  # not refined: no matching term there
    cov = dp.rig_depth_covariance(rig, rect, disparity, sigma)
    assert cov.jacobian.shape == (h, w, 3, 18) and np.isnan(cov.jacobian[0, 0]).all()
    assert np.isnan(cov.total()[0, 0]).all() and np.isfinite(cov.systematic()[PIXELS[1][1], PIXELS[1][0]]).all()
    assert np.isnan(cov.total()[PIXELS[1][1], PIXELS[1][0]]).all()
    a, b = np.array(PIXELS[0]), np.array(PIXELS[1])
    np.testing.assert_allclose(cov.between(a, b), cov.between(b, a).T, rtol=1e-12)
    assert np.isnan(cov.between(a, np.array([0, 0]))).all()  # an invalid pixel
    simple = dp.depth_covariance(dp.triangulate_rectified(disparity, rect.focal_px, rect.baseline, rect.p_left[:2, 2]),
                                 disparity, rect.focal_px, rect.baseline, sigma)
    np.testing.assert_allclose(cov.matching[a[1], a[0]], simple[a[1], a[0]], rtol=1e-12)
    with pytest.raises(InputError, match="image shape"):
        dp.rig_depth_covariance(rig, rect, disparity[:-1], 0.05)
    with pytest.raises(InputError, match=">= 0"):
        dp.rig_depth_covariance(rig, rect, disparity, -1.0)
    with pytest.raises(InputError, match="outside"):
        cov.between(np.array([w, 0]), a)
    with pytest.raises(InputError, match="integer pixel"):
        cov.between(np.array([1.5, 2.0]), a)
    with pytest.raises(InputError, match="term"):
        cov.sigma_z("rig")
    with pytest.raises(InputError, match="distinct"):
        cov.joint(np.array([a, a]))
