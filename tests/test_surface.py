"""Sphere/ellipsoid fits, curvature, alignment and distortion models against known truth."""

import numpy as np
import pytest

from retinalib.curvature.chords import chord_angle_deg, curvature
from retinalib.evaluation.metrics import horn_similarity, registration_error
from retinalib.geometry.distortion import DISTORTION_MODELS, DistortionFrame, distort_pixels, undistort_pixels
from retinalib.geometry.quadric import fit_ellipsoid, fit_sphere_algebraic, fit_sphere_reference, surface_error
from retinalib.synthetic.scene import sample_cap


@pytest.mark.parametrize("arc", [20.0, 40.0, 90.0])
def test_reference_sphere_fit_on_noisy_cap(arc, rng):
    pts = sample_cap(300, 12.0, arc, rng) + [1.0, -2.0, 3.0]
    noisy = pts + rng.normal(0, 0.01, pts.shape)
    fit = fit_sphere_reference(noisy)
    alg = fit_sphere_algebraic(noisy)
    # the reference method (eq. 17-20) is no worse than the plain algebraic fit, and near truth
    assert fit.total_error <= alg.total_error * 1.05
    assert abs(fit.radius - 12.0) < (0.05 if arc >= 40 else 0.6)
    assert surface_error(noisy, fit.center, fit.radius) < 2e-3


def test_ellipsoid_fit_recovers_axes(rng):
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    fit = fit_ellipsoid(d * [11.0, 12.0, 13.0])
    np.testing.assert_allclose(fit.semi_axes, [11.0, 12.0, 13.0], rtol=1e-9)
    assert np.max(fit.sampson_distance(d * [11.0, 12.0, 13.0])) < 1e-9


def test_curvature_of_known_chords():
    assert chord_angle_deg(12.0, 12.0) == pytest.approx(60.0)
    pts = np.array([[0, -6, 0], [0, 6, 0], [-6, 0, 0], [6, 0, 0], [0, 0, 0.1]], float)
    pts[:, 2] = np.sqrt(144 - pts[:, 0] ** 2 - pts[:, 1] ** 2)
    c = curvature(pts, np.zeros(3), 12.0)
    assert c.vertical_deg == pytest.approx(60.0) and c.horizontal_deg == pytest.approx(60.0)


def test_horn_alignment_and_e1(rng):
    p = rng.normal(size=(50, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    target = 0.7 * p @ q.T + [4, 5, 6]
    sim = horn_similarity(p, target)
    assert sim.scale == pytest.approx(0.7)
    np.testing.assert_allclose(sim.rotation, q, atol=1e-12)
    assert registration_error(p + rng.normal(0, 0.01, p.shape), p) < 0.02
    assert registration_error(p * [1, 1, 0], p) > 0.3  # a flattened cloud is far from truth


@pytest.mark.parametrize("model", sorted(DISTORTION_MODELS))
def test_distortion_inverts_for_every_model(model, rng):
    frame = DistortionFrame.for_image((1000, 800))
    k = np.zeros(5)
    k[list(DISTORTION_MODELS[model])] = np.array([0.03, -0.08, 0.02, 0.01, -0.02])[list(DISTORTION_MODELS[model])]
    xy = rng.uniform([0, 0], [999, 799], size=(200, 2))
    back = undistort_pixels(distort_pixels(xy, k, frame), k, frame)
    np.testing.assert_allclose(back, xy, atol=1e-8)
    assert np.allclose(distort_pixels(frame.center_px, k, frame), frame.center_px)  # centre is fixed
