"""The camera aperture (bright circular field) of fundus images: synthetic truth and skimage's retina."""

import json

import numpy as np
import pytest
from scipy import ndimage
from scipy.special import erfc
from skimage import data

from retinalib.curvature.imaging.aperture import find_aperture
from retinalib.errors import InputError


def fundus(shape_hw, centre_xy, diameter_px, seed, kind="rgb", edge_sigma_px=1.2):
    """A synthetic fundus frame: a vignetted, textured disc crossed by dark 'vessels', on a noisy dark
    background; the edge is a Gaussian-blurred step whose half level lies on the true circle."""
    rng = np.random.default_rng(seed)
    h, w = shape_hw
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    r = diameter_px / 2
    rho = np.hypot(xx - centre_xy[0], yy - centre_xy[1])
    inside = 0.5 * erfc((rho - r) / (np.sqrt(2) * edge_sigma_px))
    vignette = np.clip(1.0 - 0.45 * (rho / r) ** 2, 0.3, 1.0)
    tex = ndimage.zoom(ndimage.gaussian_filter(rng.normal(size=(h // 8 + 1, w // 8 + 1)), 2.0), 8, order=1)[:h, :w]
    field = 0.85 * vignette * (1 + 0.6 * tex)
    for _ in range(8):  # straight dark 'vessels', some of them crossing the aperture's edge
        a = rng.uniform(0, np.pi)
        off = rng.uniform(-r, r)
        d = (xx - centre_xy[0]) * np.cos(a) + (yy - centre_xy[1]) * np.sin(a) - off
        field *= 1 - 0.3 * np.exp(-0.5 * (d / rng.uniform(2, 5)) ** 2)
    img = 0.03 + inside * field + rng.normal(0, 0.015, (h, w))
    if kind == "float":
        return img
    if kind == "u16":
        return np.clip(img * 65535, 0, 65535).astype(np.uint16)
    rgb = np.stack([img * 255, img * 100, img * 60], axis=-1)
    if kind == "rgba":
        rgb = np.concatenate([rgb, np.full((h, w, 1), 255.0)], axis=-1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


CASES = {
    # name: (frame (h, w), centre (x, y), diameter, dtype kind, cropped)
    "centred": ((1000, 1000), (500.3, 498.7), 900.0, "rgba", False),
    "padded": ((900, 1200), (430.2, 510.6), 500.0, "u16", False),
    "cropped_top_bottom": ((1000, 1400), (700.4, 499.6), 1100.0, "rgb", True),
    "cropped_one_side": ((900, 1000), (380.5, 452.3), 820.0, "float", True),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_synthetic_apertures(case):
    shape, (cx, cy), d, kind, cropped = CASES[case]
    ap = find_aperture(fundus(shape, (cx, cy), d, seed=len(case), kind=kind), name=case)
    # measured (this seed and three others): centre within 0.15 px, diameter within -0.06 .. -0.46 px
    # (<= 0.09 %; the small inward bias is the vignetting across the rim ring), RMS residual 0.2-0.35 px
    assert np.hypot(ap.center_px[0] - cx, ap.center_px[1] - cy) < 1.0
    assert abs(ap.diameter_px - d) < 0.005 * d and abs(ap.diameter_px - d) < 1.0
    assert ap.cropped is cropped
    assert ap.residual_px < 0.5
    if cropped:
        assert 0.5 < ap.boundary_fraction < 0.95
    else:
        assert ap.boundary_fraction > 0.95
    out = json.loads(json.dumps(ap.as_dict()))
    assert out["center_px"] == [ap.center_px[0], ap.center_px[1]] and out["cropped"] is cropped


def test_retina_from_skimage():
    img = data.retina()  # 1411 x 1411 RGB, a full circle with a small tab on its top-right rim
    ap = find_aperture(img, name="retina")
    h, w = img.shape[:2]
    # Independent check (red channel > 85, the half level, holes filled): rows 7..1399 and columns
    # 9..1398 are bright, i.e. a 1393 px tall and 1390 px wide field about (704, 703); the chord
    # midpoints of all rows / columns have medians x = 704.0, y = 703.0. Measured here:
    # centre (704.03, 703.00) px, diameter 1390.7 px, boundary fraction 0.98, residual 0.49 px.
    assert abs(ap.center_px[0] - w / 2) < 0.03 * w and abs(ap.center_px[1] - h / 2) < 0.03 * h
    assert 0.8 * w < ap.diameter_px < 1.05 * w
    assert abs(ap.center_px[0] - 704.0) < 1.0 and abs(ap.center_px[1] - 703.0) < 1.0
    assert 1388.0 < ap.diameter_px < 1395.0
    assert not ap.cropped
    assert ap.boundary_fraction > 0.9 and ap.residual_px < 1.0


def _disc(shape_hw, centre_xy, r):
    yy, xx = np.mgrid[0:shape_hw[0], 0:shape_hw[1]]
    return np.where(np.hypot(xx - centre_xy[0], yy - centre_xy[1]) <= r, 200, 5).astype(np.uint8)


def _bright_texture():
    # the field fills the frame (a circle much bigger than the image): Otsu splits the texture
    return fundus((400, 500), (250.0, 200.0), 2000.0, seed=7)


def _square():
    img = np.full((500, 500), 5, np.uint8)
    img[100:400, 100:400] = 200
    return img


def _ellipse():
    yy, xx = np.mgrid[0:600, 0:600]
    return np.where(((xx - 300) / 250) ** 2 + ((yy - 300) / 200) ** 2 <= 1, 200, 5).astype(np.uint8)


def _nan():
    img = fundus((300, 300), (150.0, 150.0), 250.0, seed=3, kind="float")
    img[10, 20] = np.nan
    return img


BAD = {
    "all_bright": (lambda: np.full((300, 400), 255, np.uint8), "no dark background"),
    "bright_texture": (_bright_texture, "no dark background"),
    "all_black": (lambda: np.zeros((300, 400, 3), np.uint8), "black"),
    "one_d": (lambda: np.ones(100), "shape"),
    "empty": (lambda: np.zeros((0, 0)), "too small"),
    "bool": (lambda: np.ones((100, 100), bool), "dtype"),
    "nan": (_nan, "non-finite"),
    "tiny_arc": (lambda: _disc((600, 800), (-60.0, -60.0), 250.0), "covers only"),
    "quarter_disc": (lambda: _disc((600, 800), (0.0, 0.0), 300.0), "covers only"),
    "square": (_square, "not a circle"),
    "ellipse": (_ellipse, "not a circle"),
    # a 138 degree arc of a circle centred 200 px left of a 600 px wide frame
    "centre_far_outside": (lambda: _disc((1400, 600), (-200.0, 700.0), 750.0), "far outside"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_named(case):
    make, what = BAD[case]
    with pytest.raises(InputError, match=what) as exc:
        find_aperture(make(), name=f"frame-{case}")
    assert f"frame-{case}" in str(exc.value)
