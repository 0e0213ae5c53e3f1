"""The two forms of the Euclidean upgrade's metric constraints (eq. 16): the project's and Quan's.

Scenes here are built directly from orthographic views of a shape, with an intrinsic matrix K
written by hand and an arbitrary affine ambiguity applied, not by the project's scene generator.
"""

import numpy as np
import pytest

from retinalib.curvature.affine.upgrade import UPGRADE_CONSTRAINTS, euclidean_upgrade
from retinalib.errors import InputError
from retinalib.evaluation.metrics import registration_error
from scipy.spatial.transform import Rotation


def _affine_views(k_matrix, angles_deg, rng, n_points=60):
    """Cameras (v, 2, 4) and points (n, 3) of an affine reconstruction of a random shape, and the shape."""
    shape = rng.normal(size=(n_points, 3)) * [10.0, 8.0, 6.0]
    views = []
    for yaw, pitch, roll in angles_deg:
        rot = Rotation.from_euler("yxz", [yaw, pitch, roll], degrees=True).as_matrix()
        scale = rng.uniform(0.8, 1.2)
        views.append(np.hstack([scale * k_matrix @ rot[:2], rng.normal(size=(2, 1)) * 50]))
    ambiguity = rng.normal(size=(3, 3)) + 3 * np.eye(3)  # X_a = H X_e, cameras A H^-1
    cams = np.stack([np.hstack([v[:, :3] @ np.linalg.inv(ambiguity), v[:, 3:]]) for v in views])
    return cams, shape @ ambiguity.T, shape


ANGLES = [(0, 0, 0), (25, 5, 3), (-10, 30, -4), (15, -20, 8), (-30, -10, 2)]
NON_SQUARE = np.array([[1.08, 0.03], [0.0, 1.0]])


@pytest.mark.parametrize("seed", range(5))
def test_equal_ratio_recovers_shape_and_pixel_shape_of_an_unknown_camera(seed):
    cams, pts, shape = _affine_views(NON_SQUARE, ANGLES, np.random.default_rng(seed))
    quan = euclidean_upgrade(cams, pts, constraints="equal_ratio")
    assert quan.constraints == "equal_ratio"
    assert registration_error(quan.points, shape) < 1e-6
    assert quan.pixel_aspect == pytest.approx(1.08, abs=1e-6)
    assert quan.pixel_skew == pytest.approx(0.03, abs=1e-6)
    assert quan.metric_residual < 1e-9
    # The square-pixel form cannot explain this camera: residual left, shape distorted.
    square = euclidean_upgrade(cams, pts)
    assert square.metric_residual > 1e-3
    assert registration_error(square.points, shape) > 100 * registration_error(quan.points, shape)


@pytest.mark.parametrize("seed", range(3))
def test_both_forms_agree_on_square_pixels(seed):
    cams, pts, shape = _affine_views(np.eye(2), ANGLES[:4], np.random.default_rng(10 + seed))
    for form in UPGRADE_CONSTRAINTS:
        up = euclidean_upgrade(cams, pts, constraints=form)
        assert registration_error(up.points, shape) < 1e-6, form
        assert up.pixel_aspect == pytest.approx(1.0, abs=1e-6) and abs(up.pixel_skew) < 1e-6, form
        assert up.as_dict()["constraints"] == form


def test_equal_ratio_is_worse_conditioned_on_small_rotations():
    """Fewer constraints (2 per pair instead of 2 per view): with ETDRS-like rotations the depth scale is freer."""
    small = [(0, 0, 0), (6, 0, 0), (-16, 2, 0), (-10, 2, 0)]
    cams, pts, _ = _affine_views(np.eye(2), small, np.random.default_rng(3))
    square = euclidean_upgrade(cams, pts, strict=False)
    quan = euclidean_upgrade(cams, pts, strict=False, constraints="equal_ratio")
    assert quan.conditioning < square.conditioning


def test_equal_ratio_needs_four_views_and_a_known_form():
    cams, pts, _ = _affine_views(np.eye(2), ANGLES[:3], np.random.default_rng(0))
    with pytest.raises(InputError, match="cameras"):
        euclidean_upgrade(cams, pts, constraints="equal_ratio")
    with pytest.raises(InputError, match="constraints must be one of"):
        euclidean_upgrade(cams, pts, constraints="quan")
