"""Issue #22: ``stereo`` and ``fuse`` never give a confident answer on a pair or sequence that cannot hold one.

Each hostile case the issue lists is run through the command line: refused (exit 2, one line,
nothing written) or written and flagged (exit 3, the warning on stderr and in the JSON). The
good cases (Middlebury Motorcycle, the rendered fundus pair with its rig, the house) stay
reliable.
"""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import skimage.data

from retinalib.cli.main import main
from retinalib.dense import reliability as checks


@pytest.fixture(scope="module")
def motorcycle(tmp_path_factory):
    left, right, _ = skimage.data.stereo_motorcycle()
    d = tmp_path_factory.mktemp("moto")
    h, w = right.shape[:2]
    rotated = cv2.warpAffine(right, cv2.getRotationMatrix2D((w / 2, h / 2), 2.0, 1.0), (w, h))
    for name, img in (("l.png", left), ("r.png", right), ("lf.png", left[:, ::-1]), ("rf.png", right[:, ::-1]),
                      ("r_rot.png", rotated)):
        cv2.imwrite(str(d / name), cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR))
    return d


def _stereo(d, left, right, *extra):
    out = d / f"{left}_{right}_{len(extra)}.pfm"
    for old in (out, out.with_name(f"{out.stem}_preview.png")):  # an earlier test's outputs: not replaced silently
        old.unlink(missing_ok=True)
    code = main(["stereo", str(d / left), str(d / right), "--out", str(out), "--quiet", "--json", *extra])
    return code, out


def _refused(capsys, code, out, needle):
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and needle in err, err
    assert not out.exists()


def test_motorcycle_is_reliable(motorcycle, capsys):
    code, out = _stereo(motorcycle, "l.png", "r.png", "--max-disparity", "80")
    report = json.loads(capsys.readouterr().out)
    assert code == 0 and report["reliable"] and report["warnings"] == [] and out.exists()


@pytest.mark.parametrize("left,right", [("r.png", "l.png"), ("lf.png", "rf.png")], ids=["swapped", "mirrored"])
def test_swapped_or_mirrored_pair_is_refused(motorcycle, capsys, left, right):
    code, out = _stereo(motorcycle, left, right, "--max-disparity", "80")
    _refused(capsys, code, out, "swapped or mirrored")


def test_unrectified_pair_without_a_rig_is_refused(motorcycle, capsys):
    """The right image turned by 2 deg: its matches lie up to 11 px off their rows."""
    code, out = _stereo(motorcycle, "l.png", "r_rot.png", "--max-disparity", "80")
    _refused(capsys, code, out, "the pair is not rectified")


def test_a_search_that_ends_below_the_scene_is_flagged(motorcycle, capsys):
    """Motorcycle's disparities reach 60 px: a 32 px search writes a map that says it is wrong."""
    code, out = _stereo(motorcycle, "l.png", "r.png", "--max-disparity", "32")
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert code == 3 and out.exists() and report["reliable"] is False
    assert any("outside the search 0..31 px" in w for w in report["warnings"])
    assert "outside the search" in captured.err


@pytest.fixture(scope="module")
def fundus(tmp_path_factory):
    d = tmp_path_factory.mktemp("eye") / "eye"
    assert main(["synth-fundus", "--out", str(d), "--quiet"]) == 0
    return d


def test_unrectified_fundus_pair_without_its_rig_is_refused(fundus, capsys):
    """Was: a map of 44 % density with values under 3 px where the truth is 360-397 px, exit 0."""
    capsys.readouterr()
    code, out = _stereo(fundus, "F1A.png", "F1B.png")
    _refused(capsys, code, out, "the pair is not rectified")


def test_the_rectified_fundus_pair_stays_reliable(fundus, capsys):
    code, out = _stereo(fundus, "F1A.png", "F1B.png", "--calibration", str(fundus / "rig_F1.json"), "--mode",
                        "faithful", "--min-disparity", "360", "--max-disparity", "38")
    report = json.loads(capsys.readouterr().out)
    assert code == 0 and report["reliable"] and out.exists()
    assert report["warnings"] == []  # the sparse checks ran (SIFT finds 761 matches in the rectified pair)


@pytest.fixture(scope="module")
def house(tmp_path_factory):
    out = tmp_path_factory.mktemp("house") / "seq"
    assert main(["synth-house", "--out", str(out), "--frames", "3", "--width-px", "240", "--quiet"]) == 0
    return out


def _swap_images(seq, k):
    """Exchange frame k's NN_left.png and NN_right.png."""
    a, b = seq / f"{k:02d}_left.png", seq / f"{k:02d}_right.png"
    a.rename(seq / "tmp.png")
    b.rename(a)
    (seq / "tmp.png").rename(b)


def test_fuse_with_swapped_images_is_refused_or_flagged(house, tmp_path, capsys):
    """NN_left.png and NN_right.png exchanged (with --depth-range): was a model of 138-195 mm sigma, exit 0."""
    seq = tmp_path / "seq"
    shutil.copytree(house, seq)
    for k in range(3):
        _swap_images(seq, k)
    out = tmp_path / "fused"
    code = main(["fuse", str(seq), "--calibration", str(seq / "rig.json"), "--depth-range", "800", "1800", "--out",
                 str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "swapped or mirrored" in err and not out.exists(), err


def test_fuse_with_a_swapped_rig_is_refused(house, tmp_path, capsys):
    rig = json.loads((house / "rig.json").read_text())
    r, t = np.array(rig["rotation"]), np.array(rig["translation"])
    rig["rotation"], rig["translation"] = r.T.tolist(), (-r.T @ t).tolist()
    rig["camera_matrix_left"], rig["camera_matrix_right"] = rig["camera_matrix_right"], rig["camera_matrix_left"]
    (tmp_path / "rig.json").write_text(json.dumps(rig))
    out = tmp_path / "fused"
    code = main(["fuse", str(house), "--calibration", str(tmp_path / "rig.json"), "--depth-range", "800", "1800",
                 "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "swap the left and right images" in err and not out.exists(), err


def test_range_end_and_consistency_checks():
    d = np.full((50, 60), np.inf)
    d[:, :30] = 47.0  # piled at the upper end of 0..47
    d[:, 30:40] = 20.0
    found = checks.check_range_ends(d, 0, 48)
    assert found is not None and found.critical and "upper end" in found.message
    assert checks.check_range_ends(np.where(d == 47.0, 30.0, d), 0, 48) is None
    textured = np.ones(d.shape, bool)
    assert checks.check_consistency(d, textured) is None  # 67 % kept
    sparse = np.full(d.shape, np.inf)
    sparse[:5] = 20.0
    assert checks.check_consistency(sparse, textured).critical  # 10 % kept


def test_tracking_checks_flag_a_step_beyond_the_basin():
    from retinalib.dense.sequence.motion import MotionEstimate, SparseMotion

    good = MotionEstimate(np.eye(3), np.zeros(3), np.eye(6), 2.0, 5000, 20, noise_sigma=1.0, texture_sigma=40.0,
                          flow_px=30.0, correction_px=0.05)
    sparse = SparseMotion(np.eye(3), np.zeros(3), 800, 700, 0.3)
    assert checks.check_tracking(good, sparse, 3) == []
    lost = MotionEstimate(np.eye(3), np.zeros(3), np.eye(6), 20.0, 5000, 20, noise_sigma=1.0, texture_sigma=40.0,
                          flow_px=30.0, correction_px=12.0)
    names = {f.check for f in checks.check_tracking(lost, None, 3)}
    assert names == {"tracking residual", "tracking basin"}
    assert {f.check for f in checks.check_tracking(lost, sparse, 3)} == {"tracking residual", "tracking agreement"}


def test_a_frame_that_cannot_be_tracked_is_flagged_and_left_out(house, tmp_path, capsys):
    """Frame 2 shows another house (other textures): its step is flagged and it is not fused; frame 3 is
    tracked from frame 1 instead and the model stays where it was."""
    seq, other = tmp_path / "seq", tmp_path / "other"
    shutil.copytree(house, seq)
    assert main(["synth-house", "--out", str(other), "--frames", "3", "--width-px", "240", "--seed", "7",
                 "--quiet"]) == 0
    for side in ("left", "right"):
        shutil.copy(other / f"02_{side}.png", seq / f"02_{side}.png")
    shutil.copy(house / "00_left.png", seq / "03_left.png")  # a fourth frame: frame 0 again (tracked from 1)
    shutil.copy(house / "00_right.png", seq / "03_right.png")
    out = tmp_path / "fused"
    code = main(["fuse", str(seq), "--calibration", str(seq / "rig.json"), "--depth-range", "800", "1800", "--out",
                 str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 3 and "frame 2:" in err and "frame 3:" not in err, err
    rows = (out / "frames.csv").read_text().splitlines()
    header = rows[0].split(",")
    row2, row3 = (dict(zip(header, rows[i].split(","), strict=True)) for i in (3, 4))
    assert row2["fused_into_model"] == "False" and row3["fused_into_model"] == "True" and row3["tracked_from"] == "1"
    poses = json.loads((out / "poses.json").read_text())
    assert np.allclose(poses["frames"][3]["rotation"], np.eye(3), atol=1e-3)  # frame 3 is frame 0's view
    assert np.linalg.norm(poses["frames"][3]["translation"]) < 1.0  # mm
    assert poses["frames"][2]["warnings"] and not poses["frames"][3]["warnings"]


def test_disparities_at_zero_are_the_far_background_not_a_short_search(tmp_path, capsys):
    """Half the pair at infinity (disparity 0) and half at 20 px: a right map, searched from 0, is not flagged."""
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (120, 200)).astype(np.float32), (0, 0), 1.2)
    texture = np.clip((texture - texture.mean()) * 4 + 128, 0, 255).astype(np.uint8)
    left, right = texture.copy(), texture.copy()
    right[:, :100 - 20] = texture[:, 20:100]  # the left half moves 20 px; the right half stays (infinity)
    for name, img in (("l.png", left), ("r.png", right)):
        cv2.imwrite(str(tmp_path / name), img)
    code, out = _stereo(tmp_path, "l.png", "r.png", "--max-disparity", "32")
    report = json.loads(capsys.readouterr().out)
    assert code == 0 and report["reliable"], report["warnings"]
    d = checks.check_range_ends(np.where(np.arange(200) < 100, 20.0, 0.0)[None, :].repeat(50, 0), 0, 32)
    assert d is None
    assert checks.check_range_ends(np.full((10, 10), 4.0), 4, 32).message.count("lower end") == 1


def test_a_faint_texture_aligned_to_its_noise_is_not_flagged():
    from retinalib.dense.sequence.motion import MotionEstimate

    faint = MotionEstimate(np.eye(3), np.zeros(3), np.eye(6), 2.2, 5000, 20, noise_sigma=1.5, texture_sigma=3.9,
                           flow_px=8.0, correction_px=0.05)  # residual 2.2 = sqrt(2) x the noise: aligned
    assert checks.check_tracking(faint, None, 2) == []
    lost = MotionEstimate(np.eye(3), np.zeros(3), np.eye(6), 9.0, 5000, 20, noise_sigma=1.5, texture_sigma=3.9,
                          flow_px=8.0, correction_px=0.05)
    assert [f.check for f in checks.check_tracking(lost, None, 2)] == ["tracking residual"]


def test_fuse_refuses_a_depth_range_no_image_has(house, tmp_path, capsys):
    out = tmp_path / "fused"
    code = main(["fuse", str(house), "--calibration", str(house / "rig.json"), "--depth-range", "1e-320", "1e-310",
                 "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "depth range" in err, err
    assert not out.exists()


def test_a_swapped_frame_in_the_middle_is_left_out(house, tmp_path, capsys):
    """Frame 1's images exchanged: that frame is refused as a pair and left out; the others are fused."""
    seq = tmp_path / "seq"
    shutil.copytree(house, seq)
    _swap_images(seq, 1)
    out = tmp_path / "fused"
    code = main(["fuse", str(seq), "--calibration", str(seq / "rig.json"), "--depth-range", "800", "1800", "--out",
                 str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 3 and "frame 1" in err and "swapped or mirrored" in err, err
    rows = (out / "frames.csv").read_text().splitlines()
    header = rows[0].split(",")
    fused = [dict(zip(header, r.split(","), strict=True))["fused_into_model"] for r in rows[1:]]
    assert fused == ["", "False", "True"]
    poses = json.loads((out / "poses.json").read_text())
    assert poses["frames"][1]["rotation"] is None and poses["frames"][2]["rotation"] is not None


def test_given_poses_must_name_their_frames():
    from retinalib.dense.depth import RectifiedRig
    from retinalib.dense.sequence.pipeline import _relative_poses
    from retinalib.errors import InputError
    from retinalib.geometry.pose import Pose, left_camera, rectified_left_camera

    rig = RectifiedRig(800.0, (319.5, 239.5), 230.0, length_unit="mm")
    good = [Pose(np.eye(3), [0.0, 0.0, float(k)], "world", left_camera(k), "mm") for k in range(3)]
    assert len(_relative_poses(good, rig)) == 3
    wrong_frame = good[:2] + [Pose(np.eye(3), [0.0, 0.0, 2.0], "world", rectified_left_camera(2), "mm")]
    with pytest.raises(InputError, match="rectified left camera of frame 2"):
        _relative_poses(wrong_frame, rig)
    with pytest.raises(InputError, match="in m, the rig in mm"):
        _relative_poses([Pose(np.eye(3), np.zeros(3), "world", left_camera(k), "m") for k in range(3)], rig)


def _edit_poses(house, tmp_path, edit):
    poses = json.loads((house / "poses_true.json").read_text())
    edit(poses["frames"])
    (tmp_path / "poses.json").write_text(json.dumps(poses))
    return tmp_path / "poses.json"


def _shift(k, axis, amount):
    def edit(frames):
        frames[k]["translation"][axis] += amount
    return edit


def _scale_all(factor):
    def edit(frames):
        for f in frames:
            f["translation"] = [factor * v for v in f["translation"]]
    return edit


def _identity(k):
    def edit(frames):
        frames[k]["rotation"], frames[k]["translation"] = frames[k - 1]["rotation"], frames[k - 1]["translation"]
    return edit


def _reversed(frames):
    frames[:] = [dict(f, frame=k) for k, f in enumerate(frames[::-1])]


@pytest.mark.parametrize("edit,frame,needle", [
    (_reversed, 1, "frame 1:"),                                   # --poses in reverse order: was exit 0
    (_shift(2, 0, 2000.0), 2, "does not overlap the model"),     # a pose metres off: was a second house, exit 0
    (_scale_all(10.0), 1, "does not overlap the model"),          # poses in another unit, unlabelled: was exit 0
    (_shift(2, 0, 30.0), 2, "agree with the model"),              # 30 mm off at 1.3 m: was exit 0
    (_identity(1), 1, "offset or tilted from the model"),         # frame 1 given frame 0's pose: was exit 0
], ids=["reversed", "metres_off", "ten_times", "30_mm_off", "previous_pose"])
def test_given_poses_that_do_not_fit_leave_their_frame_out(house, tmp_path, capsys, edit, frame, needle):
    poses = _edit_poses(house, tmp_path, edit)
    out = tmp_path / "fused"
    code = main(["fuse", str(house), "--calibration", str(house / "rig.json"), "--poses", str(poses), "--depth-range",
                 "800", "1800", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 3 and f"frame {frame}:" in err and needle in err, err
    rows = (out / "frames.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert dict(zip(header, rows[1 + frame].split(","), strict=True))["fused_into_model"] == "False"
    from retinalib.io.mesh import read_ply

    assert np.isfinite(read_ply(out / "model.ply").points).all()


def test_a_translation_beyond_any_scene_is_refused(house, tmp_path, capsys):
    poses = _edit_poses(house, tmp_path, _shift(2, 0, 1e300))
    out = tmp_path / "fused"
    code = main(["fuse", str(house), "--calibration", str(house / "rig.json"), "--poses", str(poses), "--out",
                 str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "beyond any scene" in err and not out.exists(), err


def test_ten_degrees_per_frame_is_tracked(tmp_path, capsys):
    """The issue's reach: 10 deg per frame (the image moves by tens of pixels), tracked within a degree from the
    sparse start; the direct method alone lost such steps."""
    seq = tmp_path / "seq"
    assert main(["synth-house", "--out", str(seq), "--frames", "3", "--width-px", "240", "--step-deg", "10",
                 "--quiet"]) == 0
    out = tmp_path / "fused"
    code = main(["fuse", str(seq), "--calibration", str(seq / "rig.json"), "--depth-range", "800", "1800", "--out",
                 str(out), "--quiet"])
    capsys.readouterr()
    poses = json.loads((out / "poses.json").read_text())["frames"]
    truth = json.loads((seq / "poses_true.json").read_text())["frames"]
    errors = [float(np.degrees(np.arccos(np.clip((np.trace(np.array(p["rotation"]) @ np.array(t["rotation"]).T) - 1)
                                                 / 2, -1, 1)))) for p, t in zip(poses, truth, strict=True)]
    assert code == 0 and max(errors) < 1.0, errors
