"""Stereo sequences (issue #14, first part): the synthetic house, direct motion estimation, Kalman fusion."""

import dataclasses

import numpy as np
import pytest

from retinalib.dense.sequence.fusion import extend_model, fuse_frame, init_model
from retinalib.dense.sequence.motion import _sample, estimate_motion
from retinalib.errors import InputError
from retinalib.geometry.pose import Pose
from retinalib.geometry.rotation import rotation_angle_deg, rotation_vector
from retinalib.synthetic.house import HouseConfig, make_house_sequence, read_manifest, write_manifest

CONFIG = HouseConfig(image_size_px=(320, 240), focal_px=400.0)


@pytest.fixture(scope="module")
def seq():
    return make_house_sequence(CONFIG)


_angle_deg = rotation_angle_deg


def _measured(seq, k, rng, disparity_sigma_px=0.1):
    """Depth with the first-order stereo error of eq. 6: sigma_Z = Z^2 sigma_d / (f b)."""
    z = seq.depth_mm[k]
    sigma = np.where(np.isfinite(z), z**2 * disparity_sigma_px / (CONFIG.focal_px * CONFIG.baseline_mm), np.nan)
    return np.where(np.isfinite(z), z + rng.normal(size=z.shape) * np.nan_to_num(sigma), np.inf), sigma


def test_house_pair_is_rectified_with_the_stated_disparity(seq):
    """The right view at x - f b / Z shows what the left view shows at x (rendered independently)."""
    for k in (0, 8):
        d = seq.disparity_px(k)
        yy, xx = np.nonzero(np.isfinite(seq.depth_mm[k]))
        xr = xx - d[yy, xx]
        inside = xr > 2
        sampled = _sample(seq.right[k], xr[inside], yy[inside].astype(float))
        diff = np.abs(sampled - seq.left[k][yy[inside], xx[inside]])
        assert np.nanmedian(diff) < 0.02  # grey levels in [0, 1]; occluded pixels differ, most do not
        assert np.isfinite(seq.depth_mm[k]).mean() > 0.3 and 0 < np.nanmin(d[np.isfinite(seq.depth_mm[k])])


def test_house_poses_move_the_depth_maps_onto_each_other(seq):
    """Points of frame 0 moved by the true relative motion lie on frame 1's surface along its rays."""
    yy, xx = np.nonzero(np.isfinite(seq.depth_mm[0]))
    z = seq.depth_mm[0][yy, xx]
    cx, cy = CONFIG.principal_px
    pts = np.stack([(xx - cx) / CONFIG.focal_px * z, (yy - cy) / CONFIG.focal_px * z, z], axis=1)
    r, t = seq.relative_motion(0, 1)
    moved = pts @ r.T + t
    err = moved[:, 2] - seq.ray_depth_mm(1, moved)
    assert np.median(np.abs(err[np.isfinite(err)])) < 1e-6  # visible points: exact (occluded ones are nearer)
    assert _angle_deg(r) == pytest.approx(CONFIG.step_deg, abs=1e-9)


def test_house_manifest_regenerates_the_sequence(tmp_path):
    cfg = HouseConfig(image_size_px=(64, 48), focal_px=80.0, n_frames=2, seed=3)
    path = write_manifest(cfg, tmp_path / "house.json")
    again = read_manifest(path)
    assert again == cfg
    a, b = make_house_sequence(cfg), make_house_sequence(again)
    assert all(np.array_equal(x, y) for x, y in zip(a.left + a.right, b.left + b.right, strict=True))
    with pytest.raises(InputError, match="not a house-sequence manifest"):
        (tmp_path / "other.json").write_text('{"generator": "x"}')
        read_manifest(tmp_path / "other.json")


def test_motion_on_exact_frames_is_within_the_issue_bounds(seq):
    """Exact images and depth: rotation error <= 0.05 deg and translation error <= 0.5 mm per frame."""
    for k in (0, 4, 7):
        est = estimate_motion(seq.left[k], seq.depth_mm[k], seq.left[k + 1], CONFIG.focal_px, CONFIG.principal_px)
        r, t = seq.relative_motion(k, k + 1)
        # measured: about 0.001-0.003 deg and 0.02-0.06 mm at 320 x 240
        assert _angle_deg(est.rotation @ r.T) <= 0.05
        assert np.linalg.norm(est.translation - t) <= 0.5


@pytest.fixture(scope="module")
def full_size():
    return make_house_sequence(HouseConfig(n_frames=2))  # 640 x 480, the issue's size


def test_motion_covariance_matches_the_spread_over_noisy_trials(full_size):
    """The stated 6 x 6 covariance matches the spread of 20 noisy trials (Mahalanobis, chi^2 with 6 dof).

    Measured (640 x 480, noise 0.02): stated / actual standard deviation 0.8-1.05 per parameter.
    The spread is taken about the trials' mean: a systematic error of about 0.02-0.05 mm in t_z
    (the rendered frames' sampling, present without noise too) is not part of a noise covariance,
    so coverage of the truth itself is lower; it is bounded separately below.
    """
    seq, cfg = full_size, full_size.config
    r, t = seq.relative_motion(0, 1)
    rng = np.random.default_rng(7)
    errors, covs = [], []
    for _ in range(20):
        a = seq.left[0] + rng.normal(0.0, 0.02, seq.left[0].shape).astype(np.float32)
        b = seq.left[1] + rng.normal(0.0, 0.02, seq.left[1].shape).astype(np.float32)
        est = estimate_motion(a, seq.depth_mm[0], b, cfg.focal_px, cfg.principal_px)
        dw = rotation_vector(est.rotation @ r.T)  # a left perturbation at the second camera's centre
        errors.append(np.concatenate([dw, est.translation - (est.rotation @ r.T) @ t]))
        covs.append(est.covariance)
    errors = np.array(errors)
    centred = errors - errors.mean(axis=0)
    d2 = np.array([e @ np.linalg.solve(c, e) for e, c in zip(centred, covs, strict=True)])
    coverage = np.mean(d2 <= 12.59)  # 95 % quantile of chi^2(6)
    # measured: 20 of 20 inside, median d2 3.1 against chi^2(6)'s 5.35: the stated covariance is a little wide
    assert 0.9 <= coverage <= 1.0, (coverage, np.median(d2))
    ratio = errors.std(axis=0) / np.sqrt(np.mean([np.diag(c) for c in covs], axis=0))
    assert np.all((0.6 < ratio) & (ratio < 1.4)), ratio
    assert np.degrees(np.linalg.norm(errors.mean(axis=0)[:3])) < 0.005 and np.linalg.norm(errors.mean(axis=0)[3:]) < 0.1


def test_motion_refuses_bad_input(seq):
    with pytest.raises(InputError, match="same shape"):
        estimate_motion(seq.left[0], seq.depth_mm[0][:-1], seq.left[1], CONFIG.focal_px, CONFIG.principal_px)
    flat = np.full_like(seq.left[0], 0.5)
    with pytest.raises(InputError, match="textureless"):
        estimate_motion(flat, seq.depth_mm[0], flat, CONFIG.focal_px, CONFIG.principal_px)


def _reference_error(seq, model, n):
    pts = model.points[:n]
    e = pts[:, 2] - seq.ray_depth_mm(0, pts)
    return float(np.mean(np.abs(e[np.isfinite(e)])))


def test_fusion_with_known_poses_shrinks_error_and_variance(seq):
    rng = np.random.default_rng(0)
    z0, s0 = _measured(seq, 0, rng)
    model = init_model(z0, s0, CONFIG.focal_px, CONFIG.principal_px, correlated_share=0.0)  # independent noise
    n0 = len(model.points)
    errors, sigmas = [_reference_error(seq, model, n0)], [float(np.sqrt(np.mean(model.variance)))]
    for k in range(1, CONFIG.n_frames):
        z, s = _measured(seq, k, rng)
        step = fuse_frame(model, *seq.relative_motion(0, k), z, s, CONFIG.focal_px, CONFIG.principal_px,
                          correlated_share=0.0)
        model, flags = step.model, step.flags
        assert np.mean(flags[:n0] == "fused") > 0.9
        errors.append(_reference_error(seq, model, n0))
        sigmas.append(float(np.sqrt(np.mean(model.variance[:n0]))))
    # measured: 1.15 mm -> 0.31 mm over 9 views, predicted RMS sigma 1.48 -> 0.57 mm
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False))  # monotone
    assert errors[-1] < errors[0] / 2.5 and sigmas[-1] < sigmas[0] / 2.4
    assert errors[-1] <= 0.6  # mm: the issue's bound (Koch: 0.6 mm after 9 views)
    assert 0.5 < errors[-1] / sigmas[-1] < 1.0  # mean |e| of a normal is 0.8 sigma; interpolation averages noise


def test_fusion_with_estimated_poses_stays_within_a_millimetre(seq):
    rng = np.random.default_rng(1)
    z_prev, s0 = _measured(seq, 0, rng)
    model = init_model(z_prev, s0, CONFIG.focal_px, CONFIG.principal_px)
    n0, step = len(model.points), None
    pose = Pose.identity("camera 0", "mm")
    images = [im + rng.normal(0.0, 0.01, im.shape).astype(np.float32) for im in seq.left]
    for k in range(1, CONFIG.n_frames):
        est = estimate_motion(images[k - 1], z_prev, images[k], CONFIG.focal_px, CONFIG.principal_px, initial=step)
        step = (est.rotation, est.translation)
        pose = pose.then(Pose(*step, f"camera {k - 1}", f"camera {k}", "mm"))
        z_prev, s = _measured(seq, k, rng)
        model = fuse_frame(model, pose.rotation, pose.translation, z_prev, s, CONFIG.focal_px, CONFIG.principal_px,
                           pose_covariance=est.covariance).model
    r, t = seq.relative_motion(0, CONFIG.n_frames - 1)
    # measured: the chained pose drifts by about 0.03 deg / 1.4 mm over 8 steps; depth error 0.5 mm
    assert pose.target == "camera 8" and _angle_deg(pose.rotation @ r.T) < 0.1
    assert np.linalg.norm(pose.translation - t) < 3.0
    assert _reference_error(seq, model, n0) <= 1.0  # the paper: about 1 mm with estimated motion


def test_extend_model_adds_the_surface_that_comes_into_view(seq):
    rng = np.random.default_rng(2)
    z0, s0 = _measured(seq, 0, rng)
    model = init_model(z0, s0, CONFIG.focal_px, CONFIG.principal_px)
    z8, s8 = _measured(seq, 8, rng)
    pose = seq.relative_motion(0, 8)
    extended, added = extend_model(model, *pose, z8, s8, CONFIG.focal_px, CONFIG.principal_px)
    assert added > 100 and len(extended.points) == len(model.points) + added
    again, more = extend_model(extended, *pose, z8, s8, CONFIG.focal_px, CONFIG.principal_px)
    assert more == 0  # everything frame 8 sees is now covered
    new = extended.points[len(model.points):] @ pose[0].T + pose[1]
    err = new[:, 2] - seq.ray_depth_mm(8, new)
    assert np.median(np.abs(err[np.isfinite(err)])) < 3.0  # new vertices lie on frame 8's true surface


def test_fused_sigma_keeps_the_error_common_to_all_frames(seq):
    """Errors shared by every frame (a bias per surface point) do not average out, and the stated sigma says so.

    Each frame's depth error is a fixed bias per reference pixel (the same in every frame) plus
    independent noise of the same size, the regime measured for the matcher
    (fusion.CORRELATED_SHARE = 0.5). Fusing 9 frames leaves the bias; the fused sigma with the
    common share keeps about 95 % of the errors within 2 sigma, the plain Kalman sigma far fewer.
    """
    rng = np.random.default_rng(5)
    z0 = seq.depth_mm[0]
    sigma = np.where(np.isfinite(z0), z0**2 * 0.1 / (CONFIG.focal_px * CONFIG.baseline_mm), np.nan)
    half = sigma / np.sqrt(2.0)
    bias = rng.normal(size=z0.shape) * np.nan_to_num(half)  # per pixel of frame 0, the same in every frame
    models = {}
    for share in (0.5, 0.0):
        model = init_model(np.where(np.isfinite(z0), z0 + bias + rng.normal(size=z0.shape) * np.nan_to_num(half),
                                    np.inf), sigma, CONFIG.focal_px, CONFIG.principal_px, correlated_share=share)
        for _ in range(1, CONFIG.n_frames):  # the same view again: the bias repeats, the noise does not
            z = np.where(np.isfinite(z0), z0 + bias + rng.normal(size=z0.shape) * np.nan_to_num(half), np.inf)
            model = fuse_frame(model, np.eye(3), np.zeros(3), z, sigma, CONFIG.focal_px, CONFIG.principal_px,
                               correlated_share=share).model
        models[share] = model
    inside = {}
    for share, model in models.items():
        e = model.points[:, 2] - seq.ray_depth_mm(0, model.points)
        ok = np.isfinite(e)
        inside[share] = float(np.mean(np.abs(e[ok]) <= 2.0 * model.sigma[ok]))
    # measured: 0.95 with the common share, 0.66 without it
    assert 0.9 <= inside[0.5] <= 0.99 and inside[0.0] < 0.8, inside


def test_house_fall_measures_the_fall_against_the_exact_scene():
    """Koch's fig. 5 as one call: a rig and noise in, the error per number of views out (known poses)."""
    from retinalib.evaluation.sequences import house_fall

    config = HouseConfig(image_size_px=(320, 240), focal_px=400.0, n_frames=3, step_deg=4.0, seed=2)
    rows = house_fall(config, 2.0, 900.0, 2000.0)
    assert [r["views"] for r in rows] == [1, 2, 3]
    assert rows[0]["error_fall"] == 1.0 and rows[0]["baseline_mm"] == config.baseline_mm
    assert 0.05 < rows[0]["mean_error_mm"] < 5.0  # 320 px, f = 400 px, 230 mm at 1.3 m: eq. 6 gives about 1 mm / 0.1 px
    assert rows[-1]["mean_error_mm"] < rows[0]["mean_error_mm"]  # fusing views lowers the error
    narrow = house_fall(dataclasses.replace(config, baseline_mm=60.0), 2.0, 900.0, 2000.0)
    # eq. 6 says depth error ~ 1 / baseline at a fixed disparity error, but a wider baseline also matches worse
    # (more foreshortening between left and right): measured 1.75 mm at 60 mm against 1.42 mm at 230 mm
    assert narrow[0]["mean_error_mm"] > rows[0]["mean_error_mm"]
