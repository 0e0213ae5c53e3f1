"""Rendered fundus views: exact geometry, texture mapping and rendering artefacts."""

import numpy as np
import pytest

from retinalib.errors import InputError
from retinalib.geometry.distortion import PAPER_DISTORTION_K
from retinalib.synthetic.fundus import EyeModel, make_fundus_eye, six_eyes


@pytest.mark.parametrize("eye", [EyeModel.sphere(11.5), EyeModel.atchison(12.5)])
def test_pixel_to_retina_to_pixel_round_trip(eye):
    fe = make_fundus_eye(eye, PAPER_DISTORTION_K, image_size=(200, 200), texture=np.zeros((64, 64, 3)))
    rng = np.random.default_rng(0)
    pixels = rng.uniform(20, 180, (50, 2))
    for view in range(4):
        pts = fe.surface_points(view, pixels)
        a, b, c = eye.semi_axes_mm
        assert np.allclose((pts[:, 0] / a) ** 2 + (pts[:, 1] / b) ** 2 + (pts[:, 2] / c) ** 2, 1.0)
        assert np.all(pts[:, 2] > 0)  # the posterior retina, behind the globe centre
        np.testing.assert_allclose(fe.project(view, pts), pixels, atol=1e-6)


def test_texture_is_centred_on_the_posterior_pole():
    fe = make_fundus_eye(EyeModel.sphere(12.0), image_size=(100, 100), texture=np.zeros((101, 101, 3)))
    np.testing.assert_allclose(fe.texture_coords(np.array([[0.0, 0.0, 12.0]])), [[50.0, 50.0]])


def test_rendered_views_show_the_photograph_with_artefacts():
    fe = make_fundus_eye(EyeModel.sphere(12.0), image_size=(256, 256))
    img = fe.render(0, np.random.default_rng(1))
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8
    assert img[0, 0].max() == 0  # outside the circular aperture
    centre = img[118:138, 118:138].astype(float)
    assert centre.mean() > 20 and centre.std() > 2  # textured fundus in the middle
    again = fe.render(0, np.random.default_rng(1))
    assert np.array_equal(img, again)  # seeded


def test_six_eyes_cover_the_requested_range():
    eyes = six_eyes()
    assert len(eyes) >= 6
    radii = [e.semi_axes_mm[0] for _, e, _ in eyes]
    assert min(radii) == 11.0 and max(radii) == 13.0
    assert any(e.semi_axes_mm[2] != e.semi_axes_mm[0] for _, e, _ in eyes)
    assert any(any(k) for _, _, k in eyes) and any(not any(k) for _, _, k in eyes)
    with pytest.raises(InputError):
        make_fundus_eye(EyeModel((12.0, 12.0, -1.0)), texture=np.zeros((8, 8, 3)))


def test_exact_rig_rectifies_rendered_views():
    """The renderer's exact rig: rectified rows are epipolar lines (vertical disparity of true points ~0)."""
    from retinalib.dense.rectification import rectify
    from retinalib.synthetic.fundus import stereo_rig

    fe = make_fundus_eye(EyeModel.sphere(12.0), PAPER_DISTORTION_K, image_size=(300, 300), texture=np.zeros((8, 8, 3)))
    rect = rectify(stereo_rig(fe, 0, 1))
    pts = fe.surface_points(0, np.random.default_rng(0).uniform(60, 240, (40, 2)))
    ys = []
    for view, (r, p) in ((0, (rect.r_left, rect.p_left)), (1, (rect.r_right, rect.p_right))):
        cam = fe.cameras[view]
        pc = ((pts - cam.center_mm) @ cam.rotation.T) @ r.T
        ys.append(p[1, 1] * pc[:, 1] / pc[:, 2] + p[1, 2])
    assert np.max(np.abs(ys[0] - ys[1])) < 1e-6
