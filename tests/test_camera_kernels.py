"""The one compiled implementation of lens distortion and rotations (retinalib.geometry._kernels) against OpenCV and scipy."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from retinalib.dense.depth import _distort, _undistort
from retinalib.errors import InputError
from retinalib.geometry.distortion import (distort_normalised, distortion_jacobians, kc_from_opencv, opencv_from_kc,
                                           undistort_normalised)
from retinalib.geometry.rotation import rotation_from_vector, rotation_matrices, rotation_vector, rotation_vectors

STRONG_OPENCV = np.array([-0.28, 0.09, 0.004, -0.003, -0.015])  # k1, k2, p1, p2, k3: a wide-angle lens


def test_distortion_is_opencvs_project_points():
    rng = np.random.default_rng(3)
    uv = rng.uniform(-0.6, 0.6, size=(200, 2))
    expected = cv2.projectPoints(np.concatenate([uv, np.ones((200, 1))], axis=1), np.zeros(3), np.zeros(3),
                                 np.eye(3), STRONG_OPENCV)[0].reshape(-1, 2)
    got = distort_normalised(uv, kc_from_opencv(STRONG_OPENCV))
    assert np.abs(got - expected).max() < 1e-12
    # the stereo rig's OpenCV-ordered adaptor is the same kernel
    assert np.array_equal(_distort(uv, tuple(STRONG_OPENCV))[0], got)


def test_distortion_jacobians_match_central_differences_and_keep_the_leading_shape():
    rng = np.random.default_rng(4)
    uv = rng.uniform(-0.5, 0.5, size=(3, 4, 2))
    k = np.array([0.03, -0.08, 0.02, 0.01, -0.02])
    value, j_uv, j_k = distortion_jacobians(uv, k, which=(4, 0, 2), with_value=True)
    assert value.shape == (3, 4, 2) and j_uv.shape == (3, 4, 2, 2) and j_k.shape == (3, 4, 2, 3)
    assert np.array_equal(value, distort_normalised(uv, k))
    h = 1e-6
    for axis in range(2):
        step = np.zeros(2)
        step[axis] = h
        numeric = (distort_normalised(uv + step, k) - distort_normalised(uv - step, k)) / (2 * h)
        assert np.abs(numeric - j_uv[..., :, axis]).max() < 1e-8
    for col, idx in enumerate((4, 0, 2)):
        dk = np.zeros(5)
        dk[idx] = h
        numeric = (distort_normalised(uv, k + dk) - distort_normalised(uv, k - dk)) / (2 * h)
        assert np.abs(numeric - j_k[..., :, col]).max() < 1e-8


def test_undistortion_inverts_the_distortion_from_any_start_and_agrees_with_opencv():
    rng = np.random.default_rng(5)
    uv = rng.uniform(-0.5, 0.5, size=(100, 2))
    k = kc_from_opencv(STRONG_OPENCV)
    distorted = distort_normalised(uv, k)
    assert np.abs(undistort_normalised(distorted, k) - uv).max() < 1e-10
    assert np.abs(undistort_normalised(distorted, k, start=uv + 1e-3) - uv).max() < 1e-10
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    opencv = cv2.undistortPoints(distorted.reshape(-1, 1, 2), np.eye(3), STRONG_OPENCV, None, np.eye(3),
                                 criteria=crit).reshape(-1, 2)
    assert np.abs(opencv - uv).max() < 1e-8
    # the rig's pixel-level undistortion (fx != fy) is the same solver
    camera = (1200.0, 1180.0, 640.0, 470.0)
    pixels = distorted * [camera[0], camera[1]] + [camera[2], camera[3]]
    rays, _ = _undistort(pixels, camera, tuple(STRONG_OPENCV), distorted)
    assert np.abs(rays - uv).max() < 1e-10


def test_opencv_order_round_trips_and_refuses_a_short_kc():
    kc = np.array([0.1, -0.2, 0.3, 0.01, 0.02])
    assert np.array_equal(kc_from_opencv(opencv_from_kc(kc)), kc)
    assert kc_from_opencv([0.1, -0.2]).tolist() == [0.1, -0.2, 0.0, 0.0, 0.0]
    with pytest.raises(InputError, match="5 entries"):
        opencv_from_kc([0.1, 0.2])


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-7, 0.3, 2.0, np.pi - 1e-3, np.pi - 1e-6, np.pi])
def test_rotations_are_scipys_at_every_angle(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    w = angle * axis
    expected = Rotation.from_rotvec(w).as_matrix()
    assert np.abs(rotation_from_vector(w) - expected).max() < 1e-14
    back = rotation_vector(expected)
    assert np.abs(rotation_from_vector(back) - expected).max() < 1e-12
    if angle < np.pi - 1e-3:  # at pi, w and -w are the same rotation
        assert np.abs(back - w).max() < 1e-12


def test_many_rotations_are_each_rotation():
    rng = np.random.default_rng(6)
    w = rng.normal(size=(20, 3))
    mats = rotation_matrices(w)
    assert mats.shape == (20, 3, 3)
    assert np.array_equal(mats[7], rotation_from_vector(w[7]))
    assert np.abs(rotation_matrices(rotation_vectors(mats)) - mats).max() < 1e-12
    assert np.abs(mats - Rotation.from_rotvec(w).as_matrix()).max() < 1e-13
