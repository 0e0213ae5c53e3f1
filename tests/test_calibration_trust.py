"""Plausible rigs and calibrations: what no real calibration gives is refused, what does not fit one camera is flagged.

Rigs (``rig_geometry_problem`` / ``rig_geometry_warnings``): the project's own rigs pass with the rectifying
angles measured in ``retinalib/stereo/calibration.py``; hand-written rig.json files that ``calibrate-rig`` could
never write are refused naming the file and the key; unusual ones are flagged (exit 3). Calibrations
(``view_warnings``): the rendered and the real chessboard sets stay reliable, views of a second camera or
mirrored images are flagged (exit 3). The rendered sets are made once per module; the real set
(``../shared/data/stereo_calibration``) is used when present.
"""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import stats

from retinalib.cli.main import main
from retinalib.dense.calibration import (
    SET_CAMERA_P_MIN,
    VIEW_CAMERA_CHI2_MAX,
    calibrate_rig,
    one_camera_chi2,
    rig_warnings,
    view_warnings,
)
from retinalib.errors import InputError
from retinalib.geometry.rig import (
    RigCalibration,
    rig_geometry_problem,
    rig_geometry_warnings,
    row_matching_problem,
    stereo_rectify,
)
from retinalib.geometry.rotation import rotation_angle_deg
from retinalib.synthetic.chessboard import ChessboardRigConfig, chessboard_rig_truth, render_chessboard_rig
from retinalib.synthetic.chessboard_files import DEFAULT_MANIFEST, generate_from_manifest

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "stereo_calibration"
needs_shared = pytest.mark.skipif(not SHARED.exists(), reason="../shared/data/stereo_calibration not present")

#: The same board seen through 0.75 x the rendered set's focal length, from 0.75 x the distance (boards of the same
#: size in the image), 4 poses at 2 x 2 supersampling (enough for corners; rendered in ~1 s).
OTHER_CAMERA = dict(camera_left=(450.0, 451.125, 322.5, 238.0), camera_right=(454.5, 453.75, 316.5, 243.5),
                    distance_mm=(315.0, 540.0), n_poses=4, supersampling=2, seed=1)


def _rot(*deg) -> np.ndarray:
    return cv2.Rodrigues(np.radians(np.asarray(deg, np.float64)))[0]


def _rig(image_size=(640, 480), focal_px=800.0, **changes) -> RigCalibration:
    """A parallel rig of two identical cameras, baseline 100 along x; ``changes`` replace its fields."""
    w, h = image_size
    k = np.array([[focal_px, 0.0, w / 2], [0.0, focal_px, h / 2], [0.0, 0.0, 1.0]])
    rig = RigCalibration(tuple(image_size), k, np.zeros(5), k.copy(), np.zeros(5), np.eye(3),
                         np.array([-100.0, 0.0, 0.0]), 0.1, 0.1, 0.1, np.eye(6) * 1e-8, 3)
    return replace(rig, **changes)


def _verged(toe_deg: float, roll_deg: float, symmetric: bool, **kw) -> RigCalibration:
    """The right camera 100 to the right, the cameras toed in by ``toe_deg`` and rolled apart by ``roll_deg``.

    ``symmetric``: each camera turns half of it; else the right camera turns it all.
    """
    if symmetric:
        rot_l = _rot(0, 0, -roll_deg / 2) @ _rot(0, toe_deg / 2, 0)
        rot_r = _rot(0, 0, roll_deg / 2) @ _rot(0, -toe_deg / 2, 0)
        rot, trans = rot_r @ rot_l.T, rot_r @ np.array([-100.0, 0.0, 0.0])
    else:
        rot = _rot(0, 0, roll_deg) @ _rot(0, -toe_deg, 0)
        trans = -rot @ np.array([100.0, 0.0, 0.0])
    return _rig(rotation=rot, translation=trans, **kw)


def _rectifying_deg(rig) -> tuple[float, float]:
    r1, r2 = stereo_rectify(rig)[:2]
    return rotation_angle_deg(r1), rotation_angle_deg(r2)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """The committed rendered set (12 pairs), 4 views through another camera, and every other left view mirrored."""
    folder = tmp_path_factory.mktemp("calibration_trust")
    lefts, rights, truth = generate_from_manifest(DEFAULT_MANIFEST, folder)
    other = []
    for i, image in enumerate(render_chessboard_rig(ChessboardRigConfig(**OTHER_CAMERA))[0]):
        other.append(folder / f"other{i + 1:02d}.png")
        cv2.imwrite(str(other[-1]), image)
    mirrored = []
    for i, path in enumerate(lefts):
        if i % 2:
            mirrored.append(folder / f"mirrored_{path.name}")
            cv2.imwrite(str(mirrored[-1]), np.fliplr(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)))
        else:
            mirrored.append(path)
    return {"lefts": lefts, "rights": rights, "truth": truth, "other": other, "mirrored": mirrored, "folder": folder}


# ---------------------------------------------------------------- rigs: the project's own pass


def _house():
    from retinalib.synthetic.house import HouseConfig, house_rig

    return house_rig(HouseConfig())


def _fundus():
    from retinalib.synthetic.fundus import EyeModel, make_fundus_eye, stereo_rig

    return stereo_rig(make_fundus_eye(EyeModel.sphere(12.0)), 0, 1)


def _chessboard_truth():
    c = ChessboardRigConfig()
    return _rig(image_size=c.image_size, k_left=c.k_left, k_right=c.k_right, dist_left=np.array(c.dist_left),
                dist_right=np.array(c.dist_right), rotation=c.rotation_matrix,
                translation=np.array(c.translation_right_mm))


# rectifying rotation of the left and right camera (deg), as measured in calibration.py's table
PROJECT_RIGS = {
    "house": (_house, (0.0, 0.0)),
    "fundus_pair": (_fundus, (4.04, 4.04)),
    "rendered_chessboard_truth": (_chessboard_truth, (1.11, 1.63)),
    "verged_right_camera_toe_10_roll_5": (lambda: _verged(10, 5, symmetric=False), (0.22, 11.17)),
    "verged_both_cameras_toe_10_roll_5": (lambda: _verged(10, 5, symmetric=True), (5.59, 5.59)),
}


@pytest.mark.parametrize("name", PROJECT_RIGS)
def test_the_projects_rigs_pass_with_the_measured_rectifying_angles(name):
    make, expected = PROJECT_RIGS[name]
    rig = make()
    assert rig_geometry_problem(rig) is None and rig_geometry_warnings(rig) == []
    assert row_matching_problem(rig, name) is None
    np.testing.assert_allclose(_rectifying_deg(rig), expected, atol=0.02)


def test_the_rendered_rig_calibration_passes_with_its_per_view_checks(rendered, tmp_path):
    rig = calibrate_rig(rendered["lefts"], rendered["rights"], (9, 6), 25.0)
    assert rig_geometry_problem(rig) is None and rig_warnings(rig) == []
    np.testing.assert_allclose(_rectifying_deg(rig), (1.11, 1.63), atol=0.1)  # its truth's, above
    assert rig.per_view_rms_px.shape == rig.per_view_camera_chi2.shape == (12, 2)
    assert rig.per_view_rms_px.max() < 0.05  # measured 0.020-0.035 px
    assert np.nanmax(rig.per_view_camera_chi2) < 5.0  # measured 2.6 (limit 23)
    assert rig.views[0] == (str(rendered["lefts"][0]), str(rendered["rights"][0]))
    (tmp_path / "rig.json").write_text(rig.to_json())
    again = RigCalibration.from_json(tmp_path / "rig.json")
    assert again.views == rig.views
    np.testing.assert_allclose(again.per_view_camera_chi2, rig.per_view_camera_chi2)
    np.testing.assert_allclose(again.per_view_rms_px, rig.per_view_rms_px)


@needs_shared
def test_the_real_rig_passes():
    lefts = sorted(SHARED.glob("right*.jpg"))  # OpenCV's sample: the camera of right*.jpg is the left one
    rig = calibrate_rig(lefts, [p.with_name(p.name.replace("right", "left")) for p in lefts])
    assert rig_geometry_problem(rig) is None and rig_warnings(rig) == []
    np.testing.assert_allclose(_rectifying_deg(rig), (7.49, 3.86), atol=0.3)
    assert np.nanmax(rig.per_view_camera_chi2) < 15.0  # measured 10.0


# ---------------------------------------------------------------- rigs no calibration gives: refused


def _edit(key, value):
    return lambda d: d.__setitem__(key, value.tolist() if isinstance(value, np.ndarray) else value)


HAND_WRITTEN = {
    "fx_1e12": (_edit("camera_matrix_left", np.array([[1e12, 0, 320], [0, 1e12, 240], [0, 0, 1.0]])),
                "key 'camera_matrix_left': field of view 3.67e-08 x 2.75e-08 deg"),
    "fy_a_quarter_of_fx": (_edit("camera_matrix_right", np.array([[800.0, 0, 320], [0, 200, 240], [0, 0, 1]])),
                           "key 'camera_matrix_right': fx / fy = 4 "),
    "field_of_view_175_deg": (_edit("camera_matrix_left", np.array([[14.0, 0, 320], [0, 14, 240], [0, 0, 1.0]])),
                              "key 'camera_matrix_left': field of view 175 x 173 deg"),
    "baseline_along_the_optical_axis": (_edit("translation", [0.0, 0.0, -100.0]),
                                        "keys 'rotation', 'translation': rectification would turn the left camera by "
                                        "90.0 deg (above 30; the baseline points 90 deg out of the image plane"),
    "baseline_45_deg_out_of_the_image_plane": (_edit("translation", [-70.7, 0.0, -70.7]),
                                               "would turn the left camera by 45.0 deg"),
    "roll_of_90_deg": (_edit("rotation", _rot(0, 0, 90)), "key 'rotation': the cameras are turned 90.0 deg"),
    "roll_of_40_deg": (_edit("rotation", _rot(0, 0, 40)), "would turn the left camera by 40.0 deg"),
    "toe_in_60_deg": (lambda d: d.update(rotation=_rot(0, -60, 0).tolist(),
                                         translation=(_rot(0, -30, 0) @ [-100.0, 0, 0]).tolist()),
                      "key 'rotation': the cameras are turned 60.0 deg"),
    "translation_1e300": (_edit("translation", [-1e300, 0.0, 0.0]), "key 'translation': baseline |T| = 1e+300 is "
                                                                     "outside [1e-09, 1e+09]"),
    "translation_1e-12": (_edit("translation", [-1e-12, 0.0, 0.0]), "key 'translation': baseline |T| = 1e-12"),
    "distortion_1e4": (_edit("dist_left", [1e4, 0.0, 0.0, 0.0, 0.0]),
                       "key 'dist_left': distortion coefficient k1 = 1e+04"),
    "principal_point_outside": (_edit("camera_matrix_left", np.array([[800.0, 0, 900], [0, 800, 240], [0, 0, 1]])),
                                "key 'camera_matrix_left': principal point (900, 240) lies outside"),
}


@pytest.mark.parametrize("name", HAND_WRITTEN)
def test_hand_written_rigs_are_refused_naming_the_file_and_the_key(name, tmp_path):
    edit, message = HAND_WRITTEN[name]
    d = json.loads(_rig().to_json())
    edit(d)
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(d))
    with pytest.raises(InputError, match=re.escape(f"{path}: ") + ".*" + re.escape(message)) as caught:
        RigCalibration.from_json(path)
    assert "\n" not in str(caught.value)
    # the same rig built in code: the one check, through the matcher's check too
    rig = replace(_rig(), k_left=np.array(d["camera_matrix_left"]), k_right=np.array(d["camera_matrix_right"]),
                  dist_left=np.array(d["dist_left"]), rotation=np.array(d["rotation"]),
                  translation=np.array(d["translation"]))
    assert message in rig_geometry_problem(rig, "in code")
    assert row_matching_problem(rig, "in code") == rig_geometry_problem(rig, "in code")


UNUSUAL = {
    "pixels_15_percent_wide": (_rig(k_left=np.array([[920.0, 0, 320], [0, 800, 240], [0, 0, 1]])),
                               "key 'camera_matrix_left': fx / fy = 1.15 (beyond 1 +- 0.1)"),
    "focal_lengths_30_percent_apart": (_rig(k_right=np.array([[1040.0, 0, 320], [0, 1040, 240], [0, 0, 1]])),
                                       "focal lengths 800 and 1040 px differ by a factor 1.3"),
    "right_camera_toed_in_20_deg": (_verged(20, 5, symmetric=False),
                                    "rectification turns the right camera by 20.6 deg (above 15"),
}


@pytest.mark.parametrize("name", UNUSUAL)
def test_unusual_rigs_are_flagged_not_refused(name):
    rig, message = UNUSUAL[name]
    assert rig_geometry_problem(rig) is None and row_matching_problem(rig, "x") is None
    found = rig_geometry_warnings(rig, "x")
    assert len(found) == 1 and found[0].startswith("x: ") and message in found[0], found
    assert found[0][3:] in " ".join(rig_warnings(rig))  # calibrate-rig's verdict includes it


# ---------------------------------------------------------------- rigs through the command line

PAIR_W, PAIR_H = 80, 48


def _small_pair(folder: Path) -> tuple[Path, Path]:
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.normal(0, 1, (PAIR_H, PAIR_W + 5)).astype(np.float32), (0, 0), 1.5)
    texture = ((texture - texture.min()) / np.ptp(texture) * 255).astype(np.uint8)
    left, right = folder / "l.png", folder / "r.png"
    cv2.imwrite(str(left), texture[:, :PAIR_W])
    cv2.imwrite(str(right), texture[:, 5:])
    return left, right


def test_cli_stereo_refuses_an_impossible_rig_and_flags_an_unusual_one(tmp_path, capsys):
    left, right = _small_pair(tmp_path)
    out = tmp_path / "d.pfm"
    axial = _rig(image_size=(PAIR_W, PAIR_H), focal_px=100.0, translation=np.array([0.0, 0.0, -10.0]))
    (tmp_path / "axial.json").write_text(axial.to_json())
    assert main(["stereo", str(left), str(right), "--calibration", str(tmp_path / "axial.json"), "--max-disparity",
                 "16", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "axial.json: keys 'rotation', 'translation': rectification would turn" in err
    assert not out.exists()
    verged = _verged(20, 5, symmetric=False, image_size=(PAIR_W, PAIR_H), focal_px=100.0)
    (tmp_path / "verged.json").write_text(verged.to_json())
    assert main(["stereo", str(left), str(right), "--calibration", str(tmp_path / "verged.json"), "--max-disparity",
                 "16", "--out", str(out), "--json"]) == 3
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    expected = f"--calibration {tmp_path / 'verged.json'}: keys 'rotation', 'translation': rectification turns"
    assert report["reliable"] is False and any(w.startswith(expected) for w in report["warnings"])
    assert f"retinalib: warning: {expected}" in captured.err and out.exists()


def test_cli_calibrate_rig_refuses_pairs_out_of_order(rendered, tmp_path, capsys):
    out = tmp_path / "rig.json"
    rights = rendered["rights"][::-1]  # measured: the joint refinement ends at k2 = 4.5e3 (stereo RMS ~50 px)
    assert main(["calibrate-rig", "--left", *map(str, rendered["lefts"]), "--right", *map(str, rights),
                 "--square-size", "25", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("retinalib: error: --left, --right: the pairs calibrate to a rig "
                                                   "no real one has")
    assert "are the lists in the same order" in err and not out.exists()


# ---------------------------------------------------------------- calibrations: views that do not fit one camera


def _calibrate(images, tmp_path, capsys, name="calib.json") -> tuple[int, dict, str]:
    out = tmp_path / name
    code = main(["calibrate", *map(str, images), "--out", str(out)])
    err = capsys.readouterr().err
    return code, json.loads(out.read_text()), err


def test_cli_calibrate_on_the_rendered_set_is_reliable_with_per_view_checks(rendered, tmp_path, capsys):
    code, d, err = _calibrate(rendered["lefts"], tmp_path, capsys)
    assert code == 0 and d["reliable"] is True and d["warnings"] == [] and err == ""
    assert d["views"] == [str(p) for p in rendered["lefts"]]
    assert len(d["per_view_rms_px"]) == 12 and max(d["per_view_rms_px"]) < 0.05  # measured 0.020-0.034
    assert max(d["per_view_camera_chi2"]) < 5.0  # measured 2.2 (limit 23)
    np.testing.assert_allclose(np.array(d["camera_matrix"])[0, 0], 600.0, atol=1.0)


def test_cli_calibrate_flags_views_through_another_camera(rendered, tmp_path, capsys):
    code, d, err = _calibrate([*rendered["lefts"], *rendered["other"]], tmp_path, capsys)
    assert code == 3 and d["reliable"] is False
    chi2 = np.array(d["per_view_camera_chi2"], float)
    assert chi2[12:].max() > VIEW_CAMERA_CHI2_MAX  # the other camera's views are named
    assert any("do not agree on one camera" in w for w in d["warnings"])
    assert any(str(rendered["other"][int(np.argmax(chi2[12:]))]) in w for w in d["warnings"])
    for w in d["warnings"]:
        assert f"retinalib: warning: {w}\n" in err


def test_cli_calibrate_flags_half_mirrored_views(rendered, tmp_path, capsys):
    code, d, err = _calibrate(rendered["mirrored"], tmp_path, capsys)
    assert code == 3 and d["reliable"] is False
    assert any("views do not agree on one camera" in w for w in d["warnings"])
    assert "retinalib: warning: camera: the 12 views do not agree on one camera" in err
    # the mirrored half pulls cx toward the image centre: measured 2.4 px from the truth, 9 of its own sigmas
    assert abs(np.array(d["camera_matrix"])[0, 2] - 322.5) > 5 * d["std_intrinsics"]["cx"]


@needs_shared
def test_cli_calibrate_on_the_real_set_stays_reliable_and_flags_mixed_or_mirrored_views(tmp_path, capsys):
    lefts, rights = sorted(SHARED.glob("left*.jpg")), sorted(SHARED.glob("right*.jpg"))
    code, d, _ = _calibrate(lefts, tmp_path, capsys)
    assert code == 0 and d["reliable"] is True and max(d["per_view_camera_chi2"]) < 15.0  # measured 7.2
    # two cameras, whose principal points lie 11 px apart
    code, d, _ = _calibrate([*lefts, *rights], tmp_path, capsys, "mixed.json")
    assert code == 3 and any("do not agree on one camera" in w for w in d["warnings"])
    mirrored = []
    for i, path in enumerate(lefts):
        if i % 2:
            mirrored.append(tmp_path / f"mirrored_{path.name}")
            cv2.imwrite(str(mirrored[-1]), np.fliplr(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)))
        else:
            mirrored.append(path)
    code, d, _ = _calibrate(mirrored, tmp_path, capsys, "mirrored.json")
    assert code == 3 and any("the 14 views do not agree on one camera" in w for w in d["warnings"])


# ---------------------------------------------------------------- the one-camera statistic itself


def test_one_camera_chi2_is_chi_square_for_the_true_camera_and_large_for_another():
    config = ChessboardRigConfig()
    truth = chessboard_rig_truth(config)
    board = np.mgrid[0:9, 0:6].T.reshape(-1, 2) * config.square_size_mm
    k, dist = config.k_left, np.array(config.dist_left)
    rng = np.random.default_rng(0)
    sigma_px = 0.1
    values = [one_camera_chi2(c + rng.normal(0, sigma_px, c.shape), board, k, dist, sigma_px)
              for _ in range(30) for c in truth.corners_left]
    # 360 draws of chi-square(2): mean 2 (standard error 0.105), 10 % above 2 ln 10 = 4.6 (standard error 1.6 %)
    assert 1.68 < np.mean(values) < 2.32, np.mean(values)
    assert 0.05 < np.mean(np.array(values) > 2 * np.log(10)) < 0.15
    exact = [one_camera_chi2(c, board, k, dist, sigma_px) for c in truth.corners_left]
    shorter = k.copy()
    shorter[0, 0] *= 0.97
    shorter[1, 1] *= 0.97
    wrong_focal = [one_camera_chi2(c, board, shorter, dist, sigma_px) for c in truth.corners_left]
    mirrored_k = k.copy()
    mirrored_k[0, 2] = config.image_size[0] - 1 - k[0, 2]  # where a mirrored image puts the principal point
    mirrored = [one_camera_chi2(c, board, mirrored_k, dist, sigma_px) for c in truth.corners_left]
    # measured at 0.1 px: medians 42 (fx 3 % short) and 10 (principal point 6 px off, as a mirrored view's)
    assert max(exact) < 1e-3 and np.median(wrong_focal) > 20 and np.median(mirrored) > 5
    assert stats.chi2.sf(sum(mirrored), 2 * len(mirrored)) < SET_CAMERA_P_MIN  # as a set, flagged


def test_view_warnings_rules():
    names = [f"v{i}.png" for i in range(6)]
    ok_rms, ok_chi2 = [0.1, 0.11, 0.12, 0.1, 0.09, 0.1], [1.0, 2.0, 0.5, 3.0, 1.5, 2.5]
    assert view_warnings(names, ok_rms, ok_chi2) == []
    assert view_warnings(None, ok_rms, ok_chi2) == [] and view_warnings(names, None, None) == []
    # 4 x the median but under the 0.5 px floor: not flagged; above both: flagged, by name
    assert view_warnings(names, [*ok_rms[:5], 0.45], ok_chi2) == []
    found = view_warnings(names, [*ok_rms[:5], 0.6], ok_chi2, "left camera")
    assert len(found) == 1 and found[0].startswith("left camera: views that fit worse")
    assert "v5.png (0.6 px)" in found[0]
    # one discordant view: named; the set's sum (on 12 degrees of freedom) tells the rest
    found = view_warnings(names, ok_rms, [*ok_chi2[:5], 30.0])
    assert len(found) == 1 and "v5.png (30)" in found[0]
    found = view_warnings(names, ok_rms, [12.0, 14.0, 10.0, 13.0, 11.0, 9.0])  # each below 23, together p = 5e-10
    assert len(found) == 1 and "the 6 views do not agree on one camera" in found[0]
    assert "largest: v1.png (14), v3.png (13), v0.png (12)" in found[0]
    # a view the test could not judge (NaN) is left out of the sum
    assert view_warnings(names, ok_rms, [*ok_chi2[:5], float("nan")]) == []
