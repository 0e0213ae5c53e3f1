"""Bad arguments to the library's public functions raise InputError naming the argument at fault."""

import numpy as np
import pytest

from retinalib.curvature.affine.bundle import BundleProblem, Quadric
from retinalib.curvature.affine.factorization import factorize, project_affine
from retinalib.curvature.affine.upgrade import euclidean_upgrade
from retinalib.curvature.affine_route import reconstruct_curvature
from retinalib.curvature.chords import chord_angle_deg, curvature, largest_chord_pair
from retinalib.dense.matching import compute_disparity, integer_disparity
from retinalib.dense.options import StereoOptions
from retinalib.dense.refine import parabola_subpixel, refine_affine
from retinalib.errors import InputError
from retinalib.evaluation.metrics import horn_similarity, middlebury_metrics, registration_error
from retinalib.geometry.distortion import (
    DistortionFrame,
    distort_pixels,
    expand_coefficients,
    model_indices,
    nominal_focal_px,
)
from retinalib.geometry.quadric import fit_ellipsoid, fit_sphere_reference, surface_error
from retinalib.io.disparity import read_disparity, read_pfm, write_pfm
from retinalib.validation import finite_array, image_size, non_negative_float, odd_window, positive_int

RNG = np.random.default_rng(0)
CAMS = RNG.normal(size=(4, 2, 4))
PTS = RNG.normal(size=(12, 3))
OBS = project_affine(CAMS, PTS)
D = RNG.normal(size=(50, 3))
CAP = 5.0 * D / np.linalg.norm(D, axis=1)[:, None]  # points on a sphere of radius 5
_BASE = RNG.uniform(0, 255, (40, 72))
LEFT, RIGHT = _BASE[:, 8:].copy(), _BASE[:, :64].copy()  # disparity 8 everywhere, 40 x 64 px
GT = np.full((4, 5), 10.0)


def _disparity(left, right, max_disparity, mode="faithful", **settings):
    """compute_disparity with the options built from keywords (the checks of both are exercised)."""
    return compute_disparity(left, right, StereoOptions(mode=mode, max_disparity=max_disparity, **settings)).disparity


def _integer(left, right, max_disparity, mode="faithful", **settings):
    return integer_disparity(left, right, StereoOptions(mode=mode, max_disparity=max_disparity, **settings))


def _with(array, index, value):
    out = np.array(array, dtype=np.result_type(array, value))
    out[index] = value
    return out


def _pfm(tmp_path, data: bytes, name="bad.pfm"):
    path = tmp_path / name
    path.write_bytes(data)
    return path


def _npy(tmp_path, array, name="bad.npy", allow_pickle=False):
    path = tmp_path / name
    np.save(path, array, allow_pickle=allow_pickle)
    return path


# (id, call, message fragment); a call takes tmp_path
BAD_CALLS = [
    # ---------------------------------------------------------------- affine pipeline
    ("pipeline-size-one-int", lambda t: reconstruct_curvature(OBS, 1000, "none"), "image_size"),
    ("pipeline-size-three", lambda t: reconstruct_curvature(OBS, (10, 10, 10), "none"), "image_size"),
    ("pipeline-size-zero", lambda t: reconstruct_curvature(OBS, (0, 800), "none"), "image_size"),
    ("pipeline-size-negative", lambda t: reconstruct_curvature(OBS, (1000, -1), "none"), "image_size"),
    ("pipeline-size-bool", lambda t: reconstruct_curvature(OBS, (True, 800), "none"), "image_size"),
    ("pipeline-size-float", lambda t: reconstruct_curvature(OBS, (1000.5, 800), "none"), "image_size"),
    ("pipeline-size-nan", lambda t: reconstruct_curvature(OBS, (float("nan"), 800), "none"), "image_size"),
    ("pipeline-size-text", lambda t: reconstruct_curvature(OBS, "1000x800", "none"), "image_size"),
    ("pipeline-iterations-zero", lambda t: reconstruct_curvature(OBS, (100, 100), "aba", max_iterations=0),
     "max_iterations"),
    ("pipeline-iterations-float", lambda t: reconstruct_curvature(OBS, (100, 100), "aba", max_iterations=10.0),
     "max_iterations"),
    ("pipeline-iterations-bool", lambda t: reconstruct_curvature(OBS, (100, 100), "aba", max_iterations=True),
     "max_iterations"),
    ("pipeline-sphere-weight-negative", lambda t: reconstruct_curvature(OBS, (100, 100), "none", sphere_weight=-1.0),
     "sphere_weight"),
    ("pipeline-sphere-weight-nan",
     lambda t: reconstruct_curvature(OBS, (100, 100), "none", sphere_weight=float("nan")), "sphere_weight"),
    ("pipeline-sphere-weight-inf",
     lambda t: reconstruct_curvature(OBS, (100, 100), "none", sphere_weight=float("inf")), "sphere_weight"),
    ("pipeline-rho-negative", lambda t: reconstruct_curvature(OBS, (100, 100), "caba", rho=-0.5), "rho"),
    ("pipeline-rho-nan", lambda t: reconstruct_curvature(OBS, (100, 100), "caba", rho=float("nan")), "rho"),
    ("pipeline-rho-inf", lambda t: reconstruct_curvature(OBS, (100, 100), "caba", rho=float("inf")), "rho"),
    ("pipeline-scale-zero", lambda t: reconstruct_curvature(OBS, (100, 100), "none", distortion_scale_px=0.0),
     "distortion_scale_px"),
    ("pipeline-observations-2d", lambda t: reconstruct_curvature(OBS[0], (100, 100), "none"), "observations"),
    ("pipeline-observations-complex", lambda t: reconstruct_curvature(OBS + 0j, (100, 100), "none"),
     "observations_px"),
    ("pipeline-observations-text", lambda t: reconstruct_curvature(np.full((3, 6, 2), "a"), (100, 100), "none"),
     "observations_px"),
    ("pipeline-observations-inf", lambda t: reconstruct_curvature(_with(OBS, (1, 2, 0), np.inf), (100, 100), "none"),
     "observations: image 1, point 2"),
    ("pipeline-observations-nan", lambda t: reconstruct_curvature(_with(OBS, (1, 2), np.nan), (100, 100), "none"),
     "point 2 is missing from image 1"),
    # ---------------------------------------------------------------- surface
    ("curvature-nan-point", lambda t: curvature(_with(CAP, (3, 1), np.nan), np.zeros(3), 5.0), r"points: .*\(3, 1\)"),
    ("curvature-radius-zero", lambda t: curvature(CAP, np.zeros(3), 0.0), "radius"),
    ("curvature-radius-negative", lambda t: curvature(CAP, np.zeros(3), -5.0), "radius"),
    ("curvature-radius-nan", lambda t: curvature(CAP, np.zeros(3), float("nan")), "radius"),
    ("curvature-radius-inf", lambda t: curvature(CAP, np.zeros(3), float("inf")), "radius"),
    ("curvature-points-2d-shape", lambda t: curvature(CAP[:, :2], np.zeros(3), 5.0), "points"),
    ("curvature-too-few-points", lambda t: curvature(CAP[:2], np.zeros(3), 5.0), "points"),
    ("curvature-center-shape", lambda t: curvature(CAP, np.zeros(2), 5.0), "center"),
    ("curvature-hint-zero", lambda t: curvature(CAP, np.zeros(3), 5.0, horizontal_hint=(0, 0, 0)),
     "horizontal_hint"),
    ("curvature-center-at-centroid", lambda t: curvature(CAP, CAP.mean(axis=0), 5.0), "center"),
    ("chord-negative", lambda t: chord_angle_deg(-1.0, 5.0), "chord"),
    ("chord-radius-zero", lambda t: chord_angle_deg(1.0, 0.0), "radius"),
    ("largest-chord-one-point", lambda t: largest_chord_pair(CAP[:1]), "points"),
    ("sphere-fit-nan", lambda t: fit_sphere_reference(_with(CAP, (7, 2), np.nan)), r"points: .*\(7, 2\)"),
    ("sphere-fit-three-points", lambda t: fit_sphere_reference(CAP[:3]), "points"),
    ("sphere-fit-complex", lambda t: fit_sphere_reference(CAP + 0j), "points"),
    ("ellipsoid-origin-nan", lambda t: fit_ellipsoid(CAP, origin=[0.0, np.nan, 0.0]), "origin"),
    ("surface-error-radius-zero", lambda t: surface_error(CAP, np.zeros(3), 0.0), "radius"),
    # ---------------------------------------------------------------- sfm
    ("factorize-nan", lambda t: factorize(_with(OBS, (2, 5, 1), np.nan)), "view 2, point 5"),
    ("factorize-inf", lambda t: factorize(_with(OBS, (0, 0, 0), -np.inf)), "observations_px"),
    ("factorize-shape", lambda t: factorize(OBS[..., :1]), "observations_px"),
    ("factorize-one-view", lambda t: factorize(OBS[:1]), "observations_px: need at least 2 views"),
    ("factorize-three-points", lambda t: factorize(OBS[:, :3]), "observations_px: need at least 2 views and 4"),
    ("upgrade-nan-camera", lambda t: euclidean_upgrade(_with(CAMS, (1, 0, 2), np.nan), PTS), "cameras"),
    ("upgrade-camera-shape", lambda t: euclidean_upgrade(CAMS[:, :, :3], PTS), "cameras"),
    ("upgrade-two-views", lambda t: euclidean_upgrade(CAMS[:2], PTS), "cameras"),
    ("upgrade-zero-row", lambda t: euclidean_upgrade(_with(CAMS, (2, 1), 0.0), PTS), "row 1 of camera 2"),
    ("upgrade-inf-point", lambda t: euclidean_upgrade(CAMS, _with(PTS, (4, 0), np.inf)), "points"),
    ("upgrade-three-points", lambda t: euclidean_upgrade(CAMS, PTS[:3]), "points"),
    ("upgrade-sphere-weight-nan", lambda t: euclidean_upgrade(CAMS, PTS, np.eye(3), float("nan")), "sphere_weight"),
    ("upgrade-quadric-shape", lambda t: euclidean_upgrade(CAMS, PTS, np.eye(2), 1.0), "quadric_a"),
    ("upgrade-quadric-singular", lambda t: euclidean_upgrade(CAMS, PTS, np.zeros((3, 3)), 1.0), "quadric_a"),
    ("horn-nan", lambda t: horn_similarity(_with(PTS, (0, 0), np.nan), PTS), "source"),
    ("horn-shape-mismatch", lambda t: horn_similarity(PTS, PTS[:5]), "target"),
    ("horn-two-points", lambda t: horn_similarity(PTS[:2], PTS[:2]), "source"),
    ("horn-complex", lambda t: horn_similarity(PTS, PTS + 1j), "target"),
    ("e1-degenerate-truth", lambda t: registration_error(PTS, np.ones_like(PTS)), "truth"),
    ("bundle-nan-observation",
     lambda t: BundleProblem(_with(OBS, (3, 1, 0), np.nan), DistortionFrame.for_image((100, 100)), "aba"),
     "observations_px"),
    ("bundle-rho-text", lambda t: BundleProblem(OBS, DistortionFrame.for_image((100, 100)), "caba", rho="1"), "rho"),
    ("bundle-frame-type", lambda t: BundleProblem(OBS, (100, 100), "aba"), "frame"),
    ("bundle-prior-scale", lambda t: BundleProblem(OBS, DistortionFrame.for_image((100, 100)), "caba",
                                                   prior_scale=0.0), "prior_scale"),
    ("quadric-radius-zero", lambda t: Quadric.from_sphere(np.zeros(3), 0.0), "radius"),
    ("distortion-model-bool", lambda t: model_indices(True), "distortion model"),
    ("distortion-model-list", lambda t: model_indices([2]), "distortion model"),
    ("distortion-free-length", lambda t: expand_coefficients(np.array([0.1, 0.2]), 2), "free"),
    ("distortion-k-nan", lambda t: distort_pixels(np.zeros((3, 2)), [np.nan, 0, 0, 0, 0],
                                                  DistortionFrame.for_image((100, 100))), "k"),
    ("distortion-xy-shape", lambda t: distort_pixels(np.zeros((3, 3)), np.zeros(5),
                                                     DistortionFrame.for_image((100, 100))), "xy_px"),
    ("distortion-frame-size", lambda t: DistortionFrame.for_image((100.0, 100)), "image_size"),
    ("distortion-frame-scale", lambda t: DistortionFrame.for_image((100, 100), -5.0), "scale_px"),
    ("nominal-focal-fov", lambda t: nominal_focal_px((100, 100), 180.0), "field_of_view_deg"),
    # ---------------------------------------------------------------- metrics
    ("metrics-1d", lambda t: middlebury_metrics(np.ones(5), np.ones(5)), "disp"),
    ("metrics-shape-mismatch", lambda t: middlebury_metrics(np.ones((4, 6)), GT), r"disp \(4, 6\).*gt \(4, 5\)"),
    ("metrics-complex", lambda t: middlebury_metrics(GT + 1j, GT), "disp"),
    ("metrics-gt-text", lambda t: middlebury_metrics(GT, GT.astype(str)), "gt"),
    ("metrics-scale-nan", lambda t: middlebury_metrics(GT, GT, scale=float("nan")), "scale"),
    ("metrics-scale-inf", lambda t: middlebury_metrics(GT, GT, scale=float("inf")), "scale"),
    ("metrics-scale-zero", lambda t: middlebury_metrics(GT, GT, scale=0.0), "scale"),
    ("metrics-threshold-negative", lambda t: middlebury_metrics(GT, GT, thresholds=(1.0, -2.0)), "thresholds"),
    ("metrics-empty", lambda t: middlebury_metrics(np.ones((0, 3)), np.ones((0, 3))), "disp"),
    ("metrics-no-valid-gt", lambda t: middlebury_metrics(GT, np.full(GT.shape, np.inf)), "gt"),
    # ---------------------------------------------------------------- disparity files
    ("npy-structured", lambda t: read_disparity(_npy(t, np.zeros((2, 2), dtype=[("a", "<f4")]))), "bad.npy"),
    ("npy-object", lambda t: read_disparity(_npy(t, np.array([[None, 1]], object), allow_pickle=True)), "bad.npy"),
    ("npy-text", lambda t: read_disparity(_pfm(t, b"1 2 3\n4 5 6\n", "bad.npy")), r"bad\.npy: not a \.npy file"),
    ("npy-complex", lambda t: read_disparity(_npy(t, np.zeros((2, 2), complex))), r"bad\.npy.*complex"),
    ("npy-bool", lambda t: read_disparity(_npy(t, np.zeros((2, 2), bool))), r"bad\.npy.*bool"),
    ("npy-3d", lambda t: read_disparity(_npy(t, np.zeros((2, 2, 3)))), r"bad\.npy.*2-D"),
    ("npy-empty", lambda t: read_disparity(_npy(t, np.zeros((0, 4)))), r"bad\.npy.*empty"),
    ("npy-huge-header", lambda t: read_disparity(_huge_npy(t)), r"bad\.npy.*truncated"),
    ("pfm-colour", lambda t: read_disparity(_pfm(t, b"PF\n2 1\n-1.0\n" + np.zeros(6, "<f4").tobytes())),
     r"bad\.pfm: colour PFM"),
    ("pfm-truncated-header", lambda t: read_pfm(_pfm(t, b"Pf\n3")), r"bad\.pfm: not a PFM"),
    ("pfm-no-magic", lambda t: read_pfm(_pfm(t, b"P6\n1 1\n255\n\0\0\0")), r"bad\.pfm: not a PFM"),
    ("pfm-bad-width", lambda t: read_pfm(_pfm(t, b"Pf\n2x 1\n-1.0\n" + bytes(8))), r"bad\.pfm.*width"),
    ("pfm-long-width", lambda t: read_pfm(_pfm(t, b"Pf\n" + b"9" * 40 + b" 1\n-1.0\n")), r"bad\.pfm.*width"),
    ("pfm-zero-height", lambda t: read_pfm(_pfm(t, b"Pf\n1 0\n-1.0\n")), r"bad\.pfm.*height"),
    ("pfm-bad-scale", lambda t: read_pfm(_pfm(t, b"Pf\n1 1\n1.2.3\n" + bytes(4))), r"bad\.pfm.*scale"),
    ("pfm-zero-scale", lambda t: read_pfm(_pfm(t, b"Pf\n1 1\n0.0\n" + bytes(4))), r"bad\.pfm.*scale"),
    ("pfm-truncated-data", lambda t: read_pfm(_pfm(t, b"Pf\n2 2\n-1.0\n" + bytes(12))), r"bad\.pfm: PFM truncated"),
    ("pfm-huge-size", lambda t: read_pfm(_pfm(t, b"Pf\n1000000 1000000\n-1.0\n" + bytes(16))),
     r"bad\.pfm: PFM truncated .*4000000000000 needed"),
    # ---------------------------------------------------------------- dense matching
    ("stereo-window-even", lambda t: _disparity(LEFT, RIGHT, 16, window=6), "window"),
    ("stereo-window-small", lambda t: _disparity(LEFT, RIGHT, 16, window=1), "window"),
    ("stereo-window-float", lambda t: _disparity(LEFT, RIGHT, 16, window=5.0), "window"),
    ("stereo-window-too-large", lambda t: _disparity(LEFT, RIGHT, 16, window=41), r"window 41 .* 64 x 40"),
    ("stereo-refine-window-even", lambda t: _disparity(LEFT, RIGHT, 16, refine_window=8), "refine_window"),
    ("stereo-refine-window-small", lambda t: _disparity(LEFT, RIGHT, 16, refine_window=1), "refine_window"),
    ("stereo-refine-window-too-large", lambda t: _disparity(LEFT, RIGHT, 16, refine_window=41),
     r"refine_window 41 .* 64 x 40"),
    ("stereo-shapes-differ", lambda t: _disparity(LEFT, RIGHT[:, :60], 16), "differ in size"),
    ("stereo-too-narrow", lambda t: _disparity(LEFT, RIGHT, 60, window=7),
     r"64 px wide .* max_disparity 60 and window 7.* 67"),
    ("stereo-speckles-eat-all", lambda t: _disparity(LEFT[:8, :12], RIGHT[:8, :12], 4, "improved", window=3,
                                                            refine_window=3), r"speckle_size 100"),
    ("stereo-max-disparity-zero", lambda t: _disparity(LEFT, RIGHT, 0), "max_disparity"),
    ("stereo-max-disparity-float", lambda t: _disparity(LEFT, RIGHT, 16.0), "max_disparity"),
    ("stereo-max-disparity-width", lambda t: _disparity(LEFT, RIGHT, 64), "max_disparity 64 .* width 64"),
    ("stereo-nan-pixel", lambda t: _disparity(_with(LEFT, (5, 7), np.nan), RIGHT, 16),
     "left: non-finite pixel nan at row 5, column 7"),
    ("stereo-inf-pixel", lambda t: _disparity(LEFT, _with(RIGHT, (0, 0), np.inf), 16), "right: non-finite"),
    ("stereo-empty", lambda t: _disparity(np.zeros((0, 0)), np.zeros((0, 0)), 16), "left: the image is empty"),
    ("stereo-complex", lambda t: _disparity(LEFT + 0j, RIGHT + 0j, 16), "left"),
    ("stereo-min-disparity-float", lambda t: _disparity(LEFT, RIGHT, 16, min_disparity=2.5), "min_disparity"),
    ("stereo-min-disparity-no-range", lambda t: _disparity(LEFT, RIGHT, 16, min_disparity=48),
     "min_disparity"),
    ("stereo-speckle-size-negative", lambda t: _disparity(LEFT, RIGHT, 16, speckle_size=-1), "speckle_size"),
    ("stereo-refine-iterations", lambda t: _disparity(LEFT, RIGHT, 16, refine_iterations=0),
     "refine_iterations"),
    ("stereo-mode", lambda t: _disparity(LEFT, RIGHT, 16, "fast"), "mode"),
    ("stereo-options-not-an-object", lambda t: compute_disparity(LEFT, RIGHT, 16), "options must be a StereoOptions"),
    ("stereo-subpixel-not-bool", lambda t: _disparity(LEFT, RIGHT, 16, subpixel="yes"), "subpixel"),
    ("stereo-weighting", lambda t: _disparity(LEFT, RIGHT, 16, refine_weighting="box"), "refine weighting"),
    ("stereo-occlusion-nan", lambda t: _integer(LEFT, RIGHT, 16, occlusion_cost=float("nan")),
     "occlusion_cost"),
    ("stereo-p2-negative", lambda t: _integer(LEFT, RIGHT, 16, "improved", p2=-1.0), "p2"),
    ("stereo-directions", lambda t: _integer(LEFT, RIGHT, 16, "improved", directions=6), "directions"),
    ("integer-window-too-large", lambda t: _integer(LEFT, RIGHT, 8, window=45), "window 45"),
    ("integer-min-disparity", lambda t: _integer(LEFT, RIGHT, 8, min_disparity=4), "min_disparity 4 needs compute_disparity"),
    ("refine-window-even", lambda t: refine_affine(LEFT, RIGHT, np.full(LEFT.shape, 8.0), window=4), "window"),
    ("refine-window-too-large", lambda t: refine_affine(LEFT, RIGHT, np.full(LEFT.shape, 8.0), window=41),
     "window 41"),
    ("refine-disparity-shape", lambda t: refine_affine(LEFT, RIGHT, np.full((3, 3), 8.0)), "disparity"),
    ("refine-nan-image", lambda t: refine_affine(_with(LEFT, (1, 1), np.nan), RIGHT, np.full(LEFT.shape, 8.0)),
     "left"),
    ("refine-iterations", lambda t: refine_affine(LEFT, RIGHT, np.full(LEFT.shape, 8.0), iterations=0),
     "iterations"),
    ("parabola-float-disp", lambda t: parabola_subpixel(np.ones((2, 2, 4)), np.ones((2, 2))), "disp"),
    ("parabola-shape", lambda t: parabola_subpixel(np.ones((2, 2, 4)), np.ones((2, 3), int)), "disp"),
    # ---------------------------------------------------------------- the helpers themselves
    ("helper-positive-int-bool", lambda t: positive_int(True, "count"), "count"),
    ("helper-non-negative-text", lambda t: non_negative_float("1", "weight"), "weight"),
    ("helper-image-size-none", lambda t: image_size(None, "size"), "size"),
    ("helper-odd-window-numpy-float", lambda t: odd_window(np.float64(5), "win"), "win"),
    ("helper-finite-ragged", lambda t: finite_array([[1.0], [1.0, 2.0]], "table"), "table"),
]


def _huge_npy(tmp_path):
    from numpy.lib import format as npy_format

    path = tmp_path / "bad.npy"
    with open(path, "wb") as f:
        npy_format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (200000, 200000)})
        f.write(bytes(64))
    return path


@pytest.mark.parametrize("call,message", [pytest.param(c, m, id=i) for i, c, m in BAD_CALLS])
def test_bad_call_raises_input_error_naming_the_argument(call, message, tmp_path):
    with pytest.raises(InputError, match=message):
        call(tmp_path)


def test_there_are_enough_distinct_cases():
    ids = [i for i, _, _ in BAD_CALLS]
    assert len(ids) == len(set(ids)) and len(ids) >= 40


# ---------------------------------------------------------------- valid edge cases still work


def test_minimal_valid_sizes_still_work(tmp_path):
    assert image_size((1, 1)) == (1, 1)
    assert image_size(np.array([640, 480])) == (640, 480)
    assert positive_int(np.int64(1), "n") == 1
    assert non_negative_float(0, "w") == 0.0
    # four points define a sphere; two points a chord; the smallest valid chord angle is 0
    fit = fit_sphere_reference(CAP[:4])
    assert fit.radius == pytest.approx(5.0)
    assert largest_chord_pair(CAP[:2])[2] == pytest.approx(np.linalg.norm(CAP[0] - CAP[1]))
    assert chord_angle_deg(0.0, 1.0) == 0.0
    # factorization: two views of four points is the least it accepts
    rec = factorize(OBS[:2, :4])
    assert np.allclose(rec.project(), OBS[:2, :4])
    # a 1 x 1 PFM and a 1 x 1 integer .npy
    write_pfm(tmp_path / "one.pfm", np.array([[2.5]]))
    assert read_disparity(tmp_path / "one.pfm").tolist() == [[2.5]]
    np.save(tmp_path / "one.npy", np.array([[3]], np.int16))
    assert read_disparity(tmp_path / "one.npy").tolist() == [[3.0]]
    # colour PFM files are still readable as images, just not as disparities
    (tmp_path / "c.pfm").write_bytes(b"PF\n1 1\n-1.0\n" + np.array([1, 2, 3], "<f4").tobytes())
    assert read_pfm(tmp_path / "c.pfm").shape == (1, 1, 3)
    # metrics on a 1 x 1 map, thresholds given as integers
    m = middlebury_metrics(np.array([[10.0]]), np.array([[10.5]]), thresholds=(1,))
    assert m["as_bad"]["bad_1"] == 0.0


def test_smallest_stereo_pair_that_fits_its_windows():
    # width = max_disparity + window exactly, height = refine window: still a result
    left, right = LEFT[:9, :24], RIGHT[:9, :24]
    for mode in ("faithful", "improved"):
        disp = _disparity(left, right, 16, mode, window=7, refine_window=9, speckle_size=0)
        assert disp.shape == (9, 24) and np.isfinite(disp).any()
    # uint8 and colour images are accepted as before
    rgb = np.repeat(np.clip(LEFT, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    rgb_r = np.repeat(np.clip(RIGHT, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    assert _disparity(rgb, rgb_r, 16).shape == LEFT.shape


def test_affine_pipeline_accepts_numpy_integer_sizes_and_zero_weights():
    res = reconstruct_curvature(OBS, (np.int64(100), np.int32(100)), "none", rho=0, sphere_weight=0, strict=False)
    assert res.image_size == (100, 100)
