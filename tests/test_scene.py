"""Synthetic ETDRS scenes: geometry, reproducibility, save/load."""

import numpy as np
import pytest

from retinalib.errors import InputError
from retinalib.synthetic.scene import SceneConfig, affine_validity_ratio, load_scene, make_scene, save_scene


def test_same_seed_same_scene_and_different_seed_differs():
    cfg = SceneConfig(noise_px=1.0, distortion_k=(0.03, -0.08, 0.02, 0.01, -0.02))
    a, b, c = make_scene(cfg, 4), make_scene(cfg, 4), make_scene(cfg, 5)
    assert np.array_equal(a.observations_px, b.observations_px)
    assert not np.allclose(a.observations_px, c.observations_px)


def test_geometry_is_etdrs_like():
    scene = make_scene(SceneConfig(arc_deg=40.0), 0)
    # points on the globe, posterior pole side
    assert np.allclose(np.linalg.norm(scene.points_mm, axis=1), 12.0)
    centers = np.array([c.center_mm for c in scene.cameras])
    assert np.allclose(np.linalg.norm(centers[[0, 2]] - centers[[1, 3]], axis=1), 2.4)  # stereo baseline
    axes = np.array([c.rotation[2] for c in scene.cameras])
    angles = np.degrees(np.arccos(np.clip(axes @ axes.T, -1, 1)))
    assert 5.0 < angles[0, 1] < 10.0  # stereo pair
    assert 14.0 < angles[0, 2] < 22.0  # fields 1 and 2
    # 40-degree cap fits inside the 30-degree field for most observations
    assert scene.fraction_in_frame() > 0.8
    assert 0.03 < affine_validity_ratio(scene.points_mm, scene.cameras[0]) < 0.07


def test_affine_camera_option_is_exactly_rank_three():
    scene = make_scene(SceneConfig(camera_model="affine"), 0)
    w = scene.observations_px.transpose(0, 2, 1).reshape(8, -1)
    s = np.linalg.svd(w - w.mean(axis=1, keepdims=True), compute_uv=False)
    assert s[3] < 1e-9 * s[0]


def test_noise_has_requested_standard_deviation():
    clean = make_scene(SceneConfig(n_points=2000), 1)
    noisy = make_scene(SceneConfig(n_points=2000, noise_px=1.5), 1)
    # same points (drawn first), then noise
    assert np.allclose(clean.points_mm, noisy.points_mm)
    assert abs(np.std(noisy.observations_px - clean.observations_px) - 1.5) < 0.05


def test_save_load_round_trip_and_tamper_detection(tmp_path):
    scene = make_scene(SceneConfig(arc_deg=50.0, noise_px=0.5, n_points=30), 9)
    save_scene(scene, tmp_path)
    again = load_scene(tmp_path)
    assert np.array_equal(again.observations_px, scene.observations_px)
    text = (tmp_path / "correspondences.csv").read_text().splitlines()
    text[1] = text[1].rsplit(",", 1)[0] + ",0.0"
    (tmp_path / "correspondences.csv").write_text("\n".join(text) + "\n")
    with pytest.raises(InputError, match="does not match"):
        load_scene(tmp_path)


@pytest.mark.parametrize("kwargs", [{"arc_deg": 0.0}, {"n_points": 3}, {"camera_model": "fisheye"},
                                    {"noise_px": -1.0}, {"distortion_k": (0.1,)}])
def test_bad_config_is_rejected(kwargs):
    with pytest.raises(InputError):
        SceneConfig(**kwargs)


def test_in_frame_set_round_trips_through_its_manifest(tmp_path):
    """What `retinalib synth` writes by default (only in-frame observations) is regenerated and checked exactly."""
    scene = make_scene(SceneConfig(n_points=60), 0)
    save_scene(scene, tmp_path, in_frame_only=True)
    again = load_scene(tmp_path)
    np.testing.assert_array_equal(again.points_mm, scene.points_mm)
    text = (tmp_path / "correspondences.csv").read_text()
    (tmp_path / "correspondences.csv").write_text(text + "999,0,1.0,2.0\n999,1,3.0,4.0\n")  # a point never made
    with pytest.raises(InputError, match="does not match"):
        load_scene(tmp_path)
