"""The paper's own regime: a distant camera (relative depth 4.2 % by eq. 7) that sees the whole 90-degree cap.

Measured while writing these tests (300 points, noise-free, the paper's k normalised by half the
image width): with exact affine cameras CABA-LDU(5) returns the paper's k to 4 decimals and the
curvature exactly; with perspective cameras at 60 mm (20-degree field) the curvature is off by
-0.3 to +2.4 deg (seeds 0-3) and kc1 comes out near 0.12 instead of 0.03: the residual
perspective looks like barrel distortion and is absorbed there (kc1 0.094 even on undistorted
data). The bias shrinks as the camera moves away (kc1 0.053 at 100 mm, 0.017 at 400 mm).
"""

import dataclasses

import numpy as np
import pytest

from retinalib.curvature.affine_route import reconstruct_curvature
from retinalib.errors import InputError
from retinalib.evaluation.studies import evaluate, true_curvature
from retinalib.geometry.distortion import PAPER_DISTORTION_K
from retinalib.synthetic.scene import SceneConfig, affine_validity_ratio, distant_camera_config, make_scene


def _caba_ldu5(scene):
    return reconstruct_curvature(scene.observations_px, scene.config.image_size_px, method="caba-ldu",
                                 distortion_model=5, distortion_scale_px=scene.config.distortion_scale_px, strict=False)


def test_the_distant_family_is_in_the_papers_regime():
    scene = make_scene(distant_camera_config(), 0)
    depth = [affine_validity_ratio(scene.points_mm, camera) for camera in scene.cameras]
    assert 0.03 <= min(depth) and max(depth) <= 0.06  # the paper's 3-6 %
    assert scene.fraction_in_frame() == 1.0  # the whole cap in every view
    assert true_curvature(scene).largest_deg > 85.0


def test_normalisation_decides_how_strong_the_papers_k_is():
    """Same k, two normalisations: a few px under the focal length of a 20-degree view, tens of px under W/2."""
    shifts = {}
    for normalisation in ("focal", "half_width"):
        config = distant_camera_config(distortion_normalisation=normalisation)
        clean = make_scene(config, 0)
        distorted = make_scene(dataclasses.replace(config, distortion_k=PAPER_DISTORTION_K), 0)
        shifts[normalisation] = float(np.abs(distorted.observations_px - clean.observations_px).max())
    assert shifts["focal"] < 5.0 and shifts["half_width"] > 15.0  # measured: 3.7 px and 22.5 px


def test_affine_cameras_recover_the_papers_k_and_curvature_noise_free():
    scene = make_scene(distant_camera_config(camera_model="affine", distortion_k=PAPER_DISTORTION_K), 0)
    res = _caba_ldu5(scene)
    k_true = np.asarray(PAPER_DISTORTION_K)
    assert np.linalg.norm(res.distortion_k - k_true) < 0.1 * np.linalg.norm(k_true)
    assert abs(res.curvature.largest_deg - true_curvature(scene).largest_deg) < 0.5


def test_perspective_distant_camera_keeps_the_curvature_roughly_but_biases_kc1():
    scene = make_scene(distant_camera_config(distortion_k=PAPER_DISTORTION_K), 0)
    res = _caba_ldu5(scene)
    assert abs(res.curvature.largest_deg - true_curvature(scene).largest_deg) < 1.5  # measured 0.95 deg
    # the finding the notebook reports: kc1 absorbs the residual perspective, more when the camera is nearer
    near = _caba_ldu5(make_scene(distant_camera_config(), 0)).distortion_k[0]
    middle = _caba_ldu5(make_scene(distant_camera_config(nodal_offset_mm=100.0, field_of_view_deg=12.0), 0)
                        ).distortion_k[0]
    far = _caba_ldu5(make_scene(distant_camera_config(nodal_offset_mm=400.0, field_of_view_deg=3.5), 0)
                     ).distortion_k[0]
    assert res.distortion_k[0] > 1.5 * PAPER_DISTORTION_K[0] and near > middle > 2 * far > 0


def test_noise_only_ldu5_costs_less_than_dropping_the_prior_with_affine_cameras():
    """The paper's noise-only check, as far as it holds here (default rho = 10).

    Measured (seeds 3-7, 1 px noise, exact affine cameras): the five coefficients are NOT small
    (e.g. kc2 = -0.096 with kc3 = +0.095: radial terms of opposite sign trade off, moving
    observations by 3-12 px), and they cost registration accuracy: e1 of CABA-LDU(5) is
    0.0095-0.013, 1.0-2.5x CABA's (0.0038-0.013). It stays below ABA's (0.013-0.017), so the
    prior's gain outweighs the extra freedom.
    """
    for seed in (3, 4, 5):
        scene = make_scene(distant_camera_config(camera_model="affine", noise_px=1.0), seed)
        ldu5, caba, aba = (evaluate(scene, "caba-ldu", distortion_model=5), evaluate(scene, "caba"),
                           evaluate(scene, "aba"))
        assert ldu5["e1"] < 0.03 and ldu5["e1"] < 3.0 * caba["e1"] and ldu5["e1"] < aba["e1"]


def test_distortion_normalisation_is_validated():
    with pytest.raises(InputError, match="distortion_normalisation"):
        SceneConfig(distortion_normalisation="diagonal")
