"""The rendered binocular chessboard set (known intrinsics, distortion, baseline) and rig calibration on it.

The set is regenerated once per module from the committed manifest
(``data_synthetic/chessboard_rig/manifest.json``, 12 pairs of 640 x 480, seed 0) and calibrated
once; these tests replace the generic rig checks that need the real photos in ../shared.
"""

from __future__ import annotations

import json
import math
import re
import shutil

import cv2
import numpy as np
import pytest

from retinalib.cli.main import main
from retinalib.dense.calibration import calibrate_camera, calibrate_rig, find_corners
from retinalib.dense.rectification import rectified_corner_offsets, rectify
from retinalib.errors import InputError
from retinalib.evaluation.calibration import calibration_error_rows
from retinalib.geometry.rig import RigCalibration
from retinalib.synthetic.chessboard import ChessboardRigConfig, render_chessboard_rig
from retinalib.synthetic.chessboard_files import (
    DEFAULT_MANIFEST,
    generate_from_manifest,
    load_manifest,
    write_chessboard_set,
)

SQUARE_MM = 25.0


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    folder = tmp_path_factory.mktemp("chessboard_rig")
    lefts, rights, truth = generate_from_manifest(DEFAULT_MANIFEST, folder)
    return lefts, rights, truth


@pytest.fixture(scope="module")
def rig(rendered):
    lefts, rights, _ = rendered
    return calibrate_rig(lefts, rights, (9, 6), SQUARE_MM)


@pytest.fixture(scope="module")
def errors(rig, rendered):
    return {r["parameter"]: r for r in calibration_error_rows(rig, rendered[2])}


def test_regenerating_from_the_committed_manifest_is_byte_identical(rendered):
    import hashlib

    lefts, rights, truth = rendered
    _, manifest = load_manifest(DEFAULT_MANIFEST)
    assert [[p.name for p in pair] for pair in zip(lefts, rights)] == manifest["pairs"]
    for path in [*lefts, *rights]:
        assert hashlib.sha256(path.read_bytes()).hexdigest() == manifest["files"][path.name]["sha256"]
    assert truth.baseline_mm == pytest.approx(manifest["truth"]["baseline_mm"], rel=1e-12)
    np.testing.assert_allclose(truth.board_tvecs, manifest["truth"]["board_tvecs_mm"], rtol=0, atol=1e-9)


def test_rendered_corners_are_where_the_model_puts_them(rendered):
    """The renderer inverts OpenCV's distortion model: the corner finder lands on the projected truth."""
    lefts, rights, truth = rendered
    err = np.concatenate([find_corners(p) - c for p, c in zip([*lefts, *rights],
                                                              [*truth.corners_left, *truth.corners_right])])
    rms = float(np.sqrt(np.mean(err ** 2)))
    # measured 0.020 px RMS with the 2-grey-level noise (0.014 px noise-free, the corner finder's own bias)
    assert rms < 0.04 and np.abs(err).max() < 0.2 and np.abs(err.mean(axis=0)).max() < 0.01


def test_calibration_recovers_the_truth(rig, errors):
    # bands: ~30x the calibration's own sigma (fx 0.1 px, cx 0.08 px, baseline 0.009 mm, rotation
    # 0.17 mrad), so they catch a wrong model or unit, not noise; honesty is the next test's job
    for side in ("left", "right"):
        for name in ("fx", "fy"):
            r = errors[f"{name}_{side}"]
            assert abs(r["error"]) < 0.005 * r["true"], r
        for name in ("cx", "cy"):
            assert abs(errors[f"{name}_{side}"]["error"]) < 2.0, errors[f"{name}_{side}"]
        assert abs(errors[f"k1_{side}"]["error"]) < 0.01 and abs(errors[f"k2_{side}"]["error"]) < 0.03
    assert abs(errors["baseline"]["error"]) < 0.005 * errors["baseline"]["true"]
    assert errors["rotation_angle_error"]["estimate"] < 2.0  # mrad
    assert errors["translation_direction_error"]["estimate"] < 5.0  # mrad
    assert rig.rms_stereo_px < 0.05 and rig.n_views == 12  # measured 0.025 px


def test_calibration_sigma_is_honest(errors):
    """|error| < 4 sigma for every main parameter (measured: all within 1.4 sigma here, within 3 on seeds 1-3)."""
    for name in ("fx", "fy", "cx", "cy", "k1", "k2"):
        for side in ("left", "right"):
            r = errors[f"{name}_{side}"]
            assert r["sigma"] > 0 and abs(r["error_over_sigma"]) < 4, r
    for name in ("baseline", "rotation_angle_error", "translation_direction_error"):
        r = errors[name]
        assert r["sigma"] > 0 and abs(r["error_over_sigma"]) < 4, r
    # and not absurdly pessimistic either: the sigmas are within a factor 20 of the errors' size
    z = [abs(r["error_over_sigma"]) for r in errors.values()]
    assert np.sqrt(np.mean(np.square(z))) > 0.05


def test_rectification_and_json_round_trip(rig, rendered, tmp_path):
    lefts, rights, _ = rendered
    rect = rectify(rig)
    offsets = np.concatenate([rectified_corner_offsets(rig, rect, find_corners(lp), find_corners(rp))
                              for lp, rp in zip(lefts[:4], rights[:4], strict=True)])
    assert np.sqrt(np.mean(offsets ** 2)) < 0.1  # measured 0.02 px
    assert rect.baseline == pytest.approx(rig.baseline, rel=1e-9)
    (tmp_path / "rig.json").write_text(rig.to_json())
    again = RigCalibration.from_json(tmp_path / "rig.json")
    assert np.allclose(again.rotation, rig.rotation) and np.allclose(again.pose_covariance, rig.pose_covariance)
    np.testing.assert_allclose(again.std_left, rig.std_left)
    d = json.loads(rig.to_json())
    assert d["std_intrinsics_left"]["fx"] == pytest.approx(rig.std_left[0])
    # an older file without the intrinsic sigmas still reads
    for key in ("std_intrinsics_left", "std_intrinsics_right"):
        d.pop(key)
    (tmp_path / "old.json").write_text(json.dumps(d))
    old = RigCalibration.from_json(tmp_path / "old.json")
    assert old.std_left is None and old.baseline == pytest.approx(rig.baseline)


@pytest.mark.parametrize("edit,message", [
    (lambda d: d["rotation"][0].__setitem__(0, float("nan")), "'rotation' holds NaN"),
    (lambda d: d.__setitem__("rotation", (2 * np.eye(3)).tolist()), "'rotation' is not a rotation"),
    (lambda d: d.__setitem__("rotation", np.diag([1.0, 1.0, -1.0]).tolist()), "'rotation' is not a rotation"),
    (lambda d: d.__setitem__("translation", [1.0, 2.0]), "'translation' must have shape"),
    (lambda d: d["translation"].__setitem__(0, float("inf")), "'translation' holds NaN"),
    (lambda d: d.pop("pose_covariance"), "missing key(s) 'pose_covariance'"),
    (lambda d: d.__setitem__("camera_matrix_left", [[1.0, 0.0], [0.0, 1.0]]), "'camera_matrix_left' must have"),
    (lambda d: d.__setitem__("image_size", [640.5, 480]), "'image_size'"),
])
def test_bad_rig_json_is_refused(rig, tmp_path, edit, message):
    d = json.loads(rig.to_json())
    edit(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))  # json writes NaN / Infinity literals, which json.loads accepts
    with pytest.raises(InputError, match=re.escape(str(path)) + ".*" + re.escape(message)):
        RigCalibration.from_json(path)


def test_duplicate_views_are_refused(rendered):
    lefts, rights, _ = rendered
    # the same file three times (named before anything is read)
    with pytest.raises(InputError, match=r"left01\.png \(left_images\[1\]\): the same file as"):
        calibrate_rig([lefts[0]] * 3, [rights[0]] * 3)
    # the same view as arrays: caught by its corners (today's OpenCV would return fx 888 for this)
    img_l = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in lefts[:3]]
    img_r = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in rights[:3]]
    with pytest.raises(InputError, match=r"left_images\[2\]: shows the same chessboard corners as left_images\[0\]"):
        calibrate_rig([img_l[0], img_l[1], img_l[0].copy()], [img_r[0], img_r[1], img_r[0].copy()])
    with pytest.raises(InputError, match=r"images\[1\]: shows the same chessboard corners as images\[0\]"):
        calibrate_camera([img_l[0], np.clip(img_l[0].astype(int) + 1, 0, 255).astype(np.uint8), img_l[2]])


def test_degenerate_inputs_are_refused(rendered):
    lefts, rights, _ = rendered
    with pytest.raises(InputError, match="pattern must be"):
        calibrate_rig(lefts[:3], rights[:3], (50000, 50000))  # refused before anything is allocated
    for pattern in ((2, 6), (9,), ("9", 6), (9.0, 6), (True, 6)):
        with pytest.raises(InputError, match="pattern must be"):
            calibrate_camera(lefts[:3], pattern)
    with pytest.raises(InputError, match="pattern must be"):
        find_corners(lefts[0], (0, 0))
    for size in (0.0, -1.0, float("nan"), float("inf"), "25"):
        with pytest.raises(InputError, match="square_size must be"):
            calibrate_rig(lefts[:3], rights[:3], (9, 6), size)
    with pytest.raises(InputError, match="left_images: need at least 3 distinct"):
        calibrate_rig(lefts[:2], rights[:2])
    with pytest.raises(InputError, match="images: need at least 3 distinct"):
        calibrate_camera(lefts[:2])
    with pytest.raises(InputError, match="left_images has 4 images and right_images 3"):
        calibrate_rig(lefts[:4], rights[:3])
    small = [cv2.resize(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), (600, 450)) for p in rights[:3]]
    with pytest.raises(InputError, match=r"left01\.png \(left_images\[0\]\), right_images\[0\]: image sizes differ"):
        calibrate_rig(lefts[:3], small)


def test_config_is_validated():
    for kwargs, field in ((dict(n_poses=1), "n_poses"), (dict(pattern=(2, 6)), "pattern"),
                          (dict(square_size_mm=float("nan")), "square_size_mm"),
                          (dict(dist_left=(-0.1, 0.0, 0.0)), "dist_left"),
                          (dict(camera_right=(600.0, 600.0, 900.0, 240.0)), "camera_right"),
                          (dict(translation_right_mm=(0.0, 0.0, 0.0)), "translation_right_mm"),
                          (dict(noise_sigma=-1.0), "noise_sigma"), (dict(margin_squares=0.5), "margin_squares"),
                          (dict(wall_distance_mm=500.0), "wall_distance_mm"), (dict(seed=-1), "seed"),
                          (dict(image_size=(640, 480.5)), "image_size")):
        with pytest.raises(InputError, match=f"ChessboardRigConfig.{field}"):
            ChessboardRigConfig(**kwargs)
    with pytest.raises(InputError, match="does not fit inside both images"):
        render_chessboard_rig(ChessboardRigConfig(distance_mm=(60.0, 80.0), wall_distance_mm=2000.0))


SMALL = dict(image_size=(320, 240), camera_left=(300.0, 300.5, 161.0, 119.0), camera_right=(303.0, 302.5, 158.5, 121.0),
             n_poses=3, supersampling=2)


def test_manifest_round_trip_and_refusal(tmp_path):
    config = ChessboardRigConfig(**SMALL)
    manifest = write_chessboard_set(tmp_path / "set", config)
    assert load_manifest(manifest)[0] == config
    lefts, rights, truth = generate_from_manifest(manifest, tmp_path / "again")
    assert [p.read_bytes() for p in lefts] == [(tmp_path / "set" / p.name).read_bytes() for p in lefts]
    assert truth.baseline_mm == pytest.approx(math.dist((0, 0, 0), config.translation_right_mm))
    # a manifest whose hashes the generator does not reproduce is refused, nothing written
    d = json.loads(manifest.read_text())
    d["config"]["noise_sigma"] = 2.5
    (tmp_path / "edited").mkdir()
    edited = tmp_path / "edited" / "manifest.json"
    edited.write_text(json.dumps(d))
    with pytest.raises(InputError, match=r"manifest\.json: left01\.png renders with different pixels"):
        generate_from_manifest(edited, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    d["config"]["bogus"] = 1
    edited.write_text(json.dumps(d))
    with pytest.raises(InputError, match="unknown config field"):
        load_manifest(edited)


def test_cli_calibrate_rig_on_the_rendered_set(rendered, tmp_path):
    lefts, rights, truth = rendered
    folder = tmp_path / "imgs"
    folder.mkdir()
    for p in [*lefts, *rights]:
        shutil.copy(p, folder / p.name)
    out = tmp_path / "rig.json"
    assert main(["calibrate-rig", "--left", *(str(folder / p.name) for p in lefts),
                 "--right", *(str(folder / p.name) for p in rights), "--pattern", "9x6", "--square-size", "25",
                 "--length-unit", "mm", "--out", str(out)]) == 0
    rig = RigCalibration.from_json(out)
    assert rig.baseline == pytest.approx(truth.baseline_mm, rel=0.005) and rig.length_unit == "mm"
    np.testing.assert_allclose(rig.k_left, truth.k_left, rtol=0.005, atol=2.0)


def test_single_camera_calibration_and_wrong_pattern(rendered):
    lefts, _, truth = rendered
    calib = calibrate_camera(lefts, (9, 6), SQUARE_MM)  # full OpenCV model (k1, k2, p1, p2, k3)
    assert calib.rms_px < 0.05
    np.testing.assert_allclose(calib.camera_matrix, truth.k_left, rtol=0, atol=1.0)
    assert set(json.loads(calib.to_json())["std_intrinsics"]) >= {"fx", "fy", "cx", "cy", "k1", "k2"}
    assert 0 < calib.sigma["fx"] < 1.0
    with pytest.raises(InputError, match="no 7x5 chessboard found"):
        find_corners(lefts[0], (7, 5), "left01.png")
