"""Acceptance (#23, part 1): the full fit survives strong lens distortion.

Scenes come from the independent simulator (``tests/independent_eye.py``: its own frames, OpenCV's
distortion, shuffled views). Two kinds of distortion, both radial + tangential:

* coefficients drawn so that the mean corner displacement is 10 % of the corner's distance from the
  principal point (``make_distortion(..., 0.10)``);
* the paper's k = (0.03, -0.08, 0.02, 0.01, -0.02) under half-width normalisation, converted to
  OpenCV's focal-length normalisation (8-11 % at the corners).

Measured when written (4 views, focal length known, ``--distortion-model auto``): noise-free, 20 of
20 drawn geometries within 0.01 deg; the paper's k, 11 of 12 within 0.01 deg and one flagged
(-0.59 deg); 1 px noise, 24 seeds: mean |error| 1.16 deg, 95 % interval covering 23 of 24.
Before the fix (full fit from raw triangulations) 3 of 20 noise-free geometries ended 88-131 deg
off and 1 px noise gave 180 deg.
"""

from __future__ import annotations

import numpy as np
import pytest

from independent_eye import InsufficientOverlap, corner_displacement_fraction, make_scene, random_geometry, \
    random_scene
from retinalib.pipeline import reconstruct_curvature_perspective
from retinalib.sfm.perspective import Intrinsics

PAPER_K_HALF_WIDTH = (0.03, -0.08, 0.02, 0.01, -0.02)  # kc1, kc2, kc3 (radial), kc4, kc5 (tangential)


def _run(scene):
    intr = Intrinsics(scene.focal_px, scene.principal_px, scene.image_size)
    return reconstruct_curvature_perspective(scene.observations_px, intr, view_names=scene.view_labels)


def _paper_k_scene(seed, noise_px=0.0):
    """A scene with the paper's k under half-width normalisation, as OpenCV coefficients (k1, k2, p1, p2, k3)."""
    rng = np.random.default_rng(1000 + seed)
    while True:
        geometry = random_geometry(rng, "4 views", 200)
        a = geometry.focal_px / (geometry.image_size[0] / 2)  # half-width units per focal unit
        k1, k2, k3, p1, p2 = PAPER_K_HALF_WIDTH
        dist = [k1 * a**2, k2 * a**4, p1 * a, p2 * a, k3 * a**6]
        try:
            return make_scene(geometry, "4 views", 200, rng, noise_px=noise_px, distortion=dist)
        except InsufficientOverlap:
            continue


def test_noise_free_ten_percent_corner_distortion_is_recovered():
    errors, flagged = [], []
    for seed in range(20):
        scene = random_scene(np.random.default_rng(seed), "4 views", 200, distortion=0.10)
        assert corner_displacement_fraction(scene.geometry, scene.dist_coeffs).mean() == pytest.approx(0.10)
        result = _run(scene)
        errors.append(result.curvature.largest_deg - scene.true_largest_chord_deg)
        flagged.append(not result.reliable)
    errors = np.abs(errors)
    # each geometry: within 0.2 deg, or flagged (never a quiet wrong answer); nearly all within
    assert all(e <= 0.2 or f for e, f in zip(errors, flagged)), errors
    assert np.mean(errors <= 0.2) >= 0.95, errors


def test_noise_free_paper_k_under_half_width_normalisation_is_recovered_and_chosen_by_bic():
    errors, flagged, models = [], [], []
    for seed in range(12):
        scene = _paper_k_scene(seed)
        assert 0.05 <= corner_displacement_fraction(scene.geometry, scene.dist_coeffs).mean() <= 0.15
        result = _run(scene)
        errors.append(abs(result.curvature.largest_deg - scene.true_largest_chord_deg))
        flagged.append(not result.reliable)
        models.append(result.adjustment.distortion_model)
        if errors[-1] <= 0.01:
            k1, k2, p1, p2, k3 = scene.dist_coeffs
            np.testing.assert_allclose(result.distortion_k, [k1, k2, k3, p1, p2], rtol=1e-3, atol=1e-6)
    assert all(e <= 0.2 or f for e, f in zip(errors, flagged)), errors
    assert np.mean(np.array(errors) <= 0.2) >= 0.9, errors
    assert models.count(5) >= 11, models  # all five coefficients are non-zero: BIC must choose model 5


def test_one_px_noise_under_strong_distortion_mean_error_and_coverage():
    errors, sigmas, flagged = [], [], []
    for seed in range(24):
        scene = random_scene(np.random.default_rng(seed), "4 views", 200, noise_px=1.0, distortion=0.10)
        result = _run(scene)
        errors.append(result.curvature.largest_deg - scene.true_largest_chord_deg)
        sigma = result.curvature_info["sigma_deg"]
        sigmas.append(np.inf if sigma is None else sigma["largest_chord"])
        flagged.append(not result.reliable)
    errors, sigmas = np.abs(errors), np.array(sigmas)
    assert np.mean(errors) <= 1.2, errors
    covered = np.mean(errors <= 1.96 * sigmas)
    assert 0.90 <= covered <= 0.99, (covered, errors / sigmas)
    assert not any(e > 1.96 * s and not f for e, s, f in zip(errors, sigmas, flagged) if e > 3.0)
