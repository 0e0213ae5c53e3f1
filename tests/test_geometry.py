"""Poses with frames (retinalib.geometry.pose), the covariance algebra of the chained tracking, and the rig's term per vertex."""

import numpy as np
import pytest

from retinalib.dense.sequence.pipeline import _step_adjoint
from retinalib.errors import InputError
from retinalib.geometry.pose import Pose, left_camera, rebased_covariance, rectified_left_camera
from retinalib.geometry.rotation import rotation_from_vector, rotation_vector


def _random_pose(rng, source, target):
    return Pose(rotation_from_vector(rng.normal(size=3) * 0.3), rng.normal(size=3) * 100.0, source, target, "mm")


def _perturbed(pose, dw, dt):
    """The left perturbation X -> exp([dw]x) X + dt applied after ``pose``."""
    r = rotation_from_vector(dw)
    return Pose(r @ pose.rotation, r @ pose.translation + dt, pose.source, pose.target, pose.length_unit)


def _error(estimate, truth):
    """(dw, dt) with estimate = exp([dw]x) truth + dt, the convention of the covariances."""
    dr = estimate.rotation @ truth.rotation.T
    return np.concatenate([rotation_vector(dr), estimate.translation - dr @ truth.translation])


def test_poses_chain_only_where_their_frames_meet():
    rng = np.random.default_rng(0)
    a, b = _random_pose(rng, "world", left_camera(0)), _random_pose(rng, left_camera(0), left_camera(1))
    x = rng.normal(size=(5, 3))
    assert np.allclose(a.then(b).apply(x), b.apply(a.apply(x)))
    assert np.allclose(a.then(a.inverse()).apply(x), x)
    with pytest.raises(InputError, match="cannot chain"):
        b.then(a)
    with pytest.raises(InputError, match="rotation matrix"):
        Pose(2 * np.eye(3), np.zeros(3), "a", "b", "mm")


def test_rebased_is_the_same_motion_seen_in_rotated_frames():
    """X_rect = R1 X_cam at both ends: applying the rebased pose to rotated points equals rotating the moved points."""
    rng = np.random.default_rng(1)
    pose = _random_pose(rng, left_camera(0), left_camera(3))
    r1 = rotation_from_vector([0.01, -0.02, 0.015])
    rect = pose.rebased(r1, r1, rectified_left_camera(0), rectified_left_camera(3))
    x = rng.normal(size=(4, 3)) * 500.0
    assert np.allclose(rect.apply(x @ r1.T), pose.apply(x) @ r1.T)
    back = rect.rebased(r1.T, r1.T, left_camera(0), left_camera(3))
    assert np.allclose(back.rotation, pose.rotation) and np.allclose(back.translation, pose.translation)


def test_rebased_covariance_and_the_step_adjoint_match_monte_carlo():
    """Left perturbations drawn from a covariance, moved to a rotated frame and through a step, have the covariance
    rebased_covariance and _step_adjoint predict (first order; small perturbations)."""
    rng = np.random.default_rng(2)
    a = rng.normal(size=(6, 6))
    cov = 1e-6 * (a @ a.T + 6 * np.eye(6))
    base = _random_pose(rng, "world", "camera")
    step = _random_pose(rng, "camera", "next")
    b = rotation_from_vector([0.2, -0.1, 0.3])
    draws = rng.multivariate_normal(np.zeros(6), cov, size=4000)
    rotated, chained = [], []
    for d in draws:
        noisy = _perturbed(base, d[:3], d[3:])
        rotated.append(_error(noisy.rebased(np.eye(3), b, "world", "rotated"),
                              base.rebased(np.eye(3), b, "world", "rotated")))
        chained.append(_error(noisy.then(step), base.then(step)))
    for samples, predicted in ((rotated, rebased_covariance(cov, b)),
                               (chained, _step_adjoint(step) @ cov @ _step_adjoint(step).T)):
        measured = np.cov(np.array(samples).T)
        scale = np.sqrt(np.outer(np.diag(predicted), np.diag(predicted)))
        assert np.max(np.abs(measured - predicted) / scale) < 0.1  # 4000 draws: ~3 % sampling error


def test_systematic_depth_sigma_is_the_rig_term_of_the_depth_covariance():
    """Per-vertex rig term (fused models) = the z part of rig_depth_covariance's systematic term at that pixel."""
    from retinalib.dense.depth import rig_depth_covariance, systematic_depth_sigma, triangulate_rectified
    from retinalib.dense.rectification import rectify
    from retinalib.geometry.rig import RIG_PARAMETERS, RigCalibration

    k = np.array([[800.0, 0.0, 330.0], [0.0, 805.0, 236.0], [0.0, 0.0, 1.0]])
    rig = RigCalibration((640, 480), k, np.array([-0.05, 0.01, 0, 0, 0]), k.copy(), np.array([0.03, 0.0, 0, 0, 0]),
                         rotation_from_vector([0.01, 0.04, 0.005]), np.array([-150.0, 2.0, 3.0]), 0.1, 0.1, 0.1,
                         np.zeros((6, 6)), 10)
    rng = np.random.default_rng(4)
    a = rng.normal(size=(len(RIG_PARAMETERS), len(RIG_PARAMETERS)))
    rig.rig_covariance = 1e-8 * (a @ a.T) + np.diag(np.full(len(RIG_PARAMETERS), 1e-7))
    rig.pose_covariance = rig.rig_covariance[:6, :6]
    rect = rectify(rig)
    disparity = np.full((480, 640), np.inf)
    disparity[200:203, 300:304] = 120.0 + rng.normal(size=(3, 4))
    cov = rig_depth_covariance(rig, rect, disparity, 0.05)
    points = triangulate_rectified(disparity, rect.focal_px, rect.baseline, (rect.p_left[0, 2], rect.p_left[1, 2]))
    ok = np.isfinite(disparity)
    assert np.allclose(systematic_depth_sigma(rig, rect, points[ok]), cov.sigma_z("systematic")[ok], rtol=1e-9)
