"""Fig. 9 geometry (retinalib.curvature.texture) and notebook 04's per-eye analysis (retinalib.evaluation.rendered_eyes)."""

import numpy as np
import pytest

from retinalib.curvature.perspective.adjustment import Intrinsics
from retinalib.curvature.perspective_route import reconstruct_curvature_perspective
from retinalib.curvature.texture import EstimatedView, angle_deg, ray_sphere_far
from retinalib.errors import InputError
from retinalib.evaluation.rendered_eyes import COLLAPSED, model_selection_rows, perspective_model_rows
from retinalib.geometry.distortion import (
    PAPER_DISTORTION_K,
    DistortionFrame,
    distort_normalised,
    smallest_model_containing,
)
from retinalib.geometry.rotation import rotation_matrices
from retinalib.synthetic.scene import SceneConfig, make_scene
from retinalib.viz.fundus_cap import render_cap, textured_cap


def _project(view: EstimatedView, points):
    """The forward model the pipeline fits: pinhole, then the distortion of eq. 13-14 in the focal frame."""
    pc = (np.asarray(points) - view.center) @ view.rotation.T
    uv = distort_normalised(pc[:, :2] / pc[:, 2:3], view.distortion_k)
    return DistortionFrame(view.principal_px, view.focal_px).to_pixels(uv)


def _view(k=PAPER_DISTORTION_K):
    rot = rotation_matrices(np.array([[0.05, -0.1, 0.2]]))[0]
    center = np.array([0.3, -0.2, -10.0])  # inside a 12 mm globe centred at the origin
    return EstimatedView(rot, center, 1800.0, (499.5, 511.5), np.asarray(k, float))


def test_ray_sphere_far_lands_on_the_sphere_in_front_of_an_inside_camera():
    rng = np.random.default_rng(0)
    center, radius = np.array([1.0, -2.0, 0.5]), 12.0
    origin = center + np.array([0.0, 0.0, -9.0])
    dirs = rng.normal(size=(200, 3))
    hit = ray_sphere_far(origin, dirs, center, radius)
    assert np.allclose(np.linalg.norm(hit - center, axis=1), radius, atol=1e-9)
    assert np.all(np.sum((hit - origin) * dirs, axis=1) > 0)  # along +t: the far side, in front
    outside = ray_sphere_far(center + [0.0, 0.0, -30.0], [[1.0, 0.0, 0.0]], center, radius)
    assert np.isnan(outside).all()  # a ray that misses


def test_angle_deg_is_the_angle_at_the_centre():
    assert angle_deg([2.0, 0.0, 0.0], [0.0, 0.0, 5.0], [0.0, 0.0, 0.0]) == pytest.approx(90.0)
    assert angle_deg([1.0, 1.0, 1.0], [2.0, 1.0, 1.0], [1.0, 0.0, 1.0]) == pytest.approx(45.0)


def test_estimated_view_inverts_the_fitted_camera_and_distortion():
    view, center, radius = _view(), np.zeros(3), 12.0
    rng = np.random.default_rng(1)
    pixels = rng.uniform(150, 850, size=(300, 2))
    on_sphere = view.on_sphere(pixels, center, radius)
    assert np.allclose(np.linalg.norm(on_sphere - center, axis=1), radius, atol=1e-9)
    assert np.max(np.abs(_project(view, on_sphere) - pixels)) < 1e-6  # back to the same pixels, distortion included
    plain = EstimatedView(view.rotation, view.center, view.focal_px, view.principal_px, np.zeros(5))
    moved = np.linalg.norm(plain.on_sphere(pixels, center, radius) - on_sphere, axis=1)
    assert moved.max() > 0.05  # the distortion matters (mm on the retina): it is not ignored


@pytest.fixture(scope="module")
def persp_result():
    cfg = SceneConfig(arc_deg=40.0, n_points=150, noise_px=0.0)
    scene = make_scene(cfg, 0)
    intr = Intrinsics.centred(cfg.focal_px, cfg.image_size_px)
    return scene, intr, reconstruct_curvature_perspective(scene.observations_px, intr, "persp-caba-ldu")


def test_estimated_view_of_a_result_sees_its_own_points(persp_result):
    scene, intr, res = persp_result
    for v in (0, 2):
        view = EstimatedView.of(res, v, intr)
        traced = view.on_sphere(scene.observations_px[v], res.center, res.radius)
        assert np.max(np.linalg.norm(traced - res.points, axis=1)) < 1e-6 * res.radius  # noise-free: exact
    with pytest.raises(InputError, match="view must be an index"):
        EstimatedView.of(res, 4, intr)


def test_perspective_model_rows_need_the_auto_selection(persp_result):
    _, _, res = persp_result
    rows = perspective_model_rows(res, "eye", "CABA")
    assert [r["model"] for r in rows] == ["CABA", "LDU(1)", "LDU(2)", "LDU(3)", "LDU(4)", "LDU(5)"]
    assert all(r["e2"] < 1e-6 for r in rows)  # noise-free sphere: every model fits it
    chosen = res.adjustment.distortion_model  # the row with the lowest BIC is the model the selection kept
    assert min(rows, key=lambda r: r["bic"])["model"] == ("CABA" if chosen is None else f"LDU({chosen})")
    res_fixed = reconstruct_curvature_perspective(persp_result[0].observations_px, persp_result[1],
                                                  "persp-caba-ldu", distortion_model=2)
    with pytest.raises(ValueError, match="no per-model fits"):
        perspective_model_rows(res_fixed, "eye", "CABA")


def _disc_image(cx=300.0, cy=260.0, r=200.0, size=(600, 560)):
    yy, xx = np.mgrid[0:size[1], 0:size[0]]
    img = np.zeros((size[1], size[0], 3), np.uint8)
    img[(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = (180, 60, 40)
    return img


def test_textured_cap_has_a_round_border_on_the_sphere():
    view, center, radius = _view(), np.zeros(3), 12.0
    image = _disc_image(499.5, 511.5, 300.0, (1000, 1000))
    mesh = textured_cap(view, image, center, radius, n_rings=20, n_sectors=90, margin_px=3.0)
    assert np.allclose(np.linalg.norm(mesh.points - center, axis=1), radius, atol=1e-9)
    uv = np.asarray(mesh.active_texture_coordinates)
    pixels = np.stack([uv[:, 0] * 1000 - 0.5, (1.0 - uv[:, 1]) * 1000 - 0.5], axis=1)
    assert np.max(np.abs(_project(view, mesh.points) - pixels)) < 1e-6  # each vertex shows its own pixel
    border = mesh.extract_feature_edges(boundary_edges=True, feature_edges=False, manifold_edges=False)
    assert border.n_cells == 90  # one closed circle of the outer ring, not a staircase
    r_border = np.linalg.norm(_project(view, border.points) - [499.5, 511.5], axis=1)
    assert np.allclose(r_border, 297.0, atol=0.6)  # the aperture (300 px) less the margin


def test_render_cap_shows_the_texture():
    view, center, radius = _view(np.zeros(5)), np.zeros(3), 12.0
    image = _disc_image(499.5, 511.5, 300.0, (1000, 1000))
    mesh = textured_cap(view, image, center, radius, n_rings=10, n_sectors=60)
    axis = mesh.points.mean(axis=0) - center
    shot = render_cap(mesh, image, center, radius, axis, window_size=(320, 240))
    assert shot.shape == (240, 320, 3)
    rgb = shot.astype(int)  # uint8 sums would wrap
    reddish = (rgb[..., 0] > rgb[..., 2] + 40) & (rgb[..., 0] > 60)
    assert 0.02 < reddish.mean() < 0.9  # the cap is in the picture, and it is not all of it


def test_smallest_model_and_selection_rows():
    assert smallest_model_containing((0.0, 0.0, 0.0, 0.0, 0.0)) is None
    assert smallest_model_containing((-0.2, 0.0, 0.0, 0.0, 0.0)) == 2
    assert smallest_model_containing((0.1, 0.0, 0.01, 0.0, 0.0)) == 1
    assert smallest_model_containing((0.0, 0.0, 0.0, 0.01, 0.0)) == 4
    assert smallest_model_containing(PAPER_DISTORTION_K) == 5
    rows = [{"eye": "e", "method": "affine", "true_model": "LDU(2)", "model": m, "e2": np.nan, "bic": b,
             "collapsed": True} for m, b in (("CABA", 1.0), ("LDU(2)", 0.5))]
    sel = model_selection_rows(rows)[0]
    assert sel["selected_by_e2"] == COLLAPSED and not sel["e2_right"] and sel["bic_right"] and sel["n_collapsed"] == 2
