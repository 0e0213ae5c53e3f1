"""`retinalib synth-house` and `retinalib fuse`: a sequence in, one model out; bad sequences refused."""

import json
import shutil

import cv2
import numpy as np
import pytest

from retinalib.cli.main import main
from retinalib.io.mesh import read_ply


@pytest.fixture(scope="module")
def house(tmp_path_factory):
    out = tmp_path_factory.mktemp("house") / "seq"
    assert main(["synth-house", "--out", str(out), "--frames", "3", "--width-px", "240", "--quiet"]) == 0
    return out


def _copy(house, tmp_path):
    seq = tmp_path / "seq"
    shutil.copytree(house, seq)
    return seq


def _pose_errors(poses_json, truth_json):
    a, b = json.loads(poses_json.read_text())["frames"], json.loads(truth_json.read_text())["frames"]
    return [np.linalg.norm(np.array(x["translation"]) - np.array(y["translation"])) for x, y in zip(a, b, strict=True)]


def test_fuse_tracks_the_synthetic_house(house, tmp_path, capsys):
    out = tmp_path / "fused"
    assert main(["fuse", str(house), "--calibration", str(house / "rig.json"), "--out", str(out), "--quiet"]) == 0
    assert "fused 3 frames" in capsys.readouterr().out
    # measured at 240 x 180 px, tracking on its own stereo depth: 0.6 and 1.1 mm (88 mm of motion per frame)
    assert max(_pose_errors(out / "poses.json", house / "poses_true.json")) < 2.0
    poses = json.loads((out / "poses.json").read_text())
    assert poses["frames"][1]["step_covariance"] is not None and poses["frames"][0]["step_covariance"] is None
    ply = read_ply(out / "model.ply")
    assert len(ply.points) > 1000 and ply.comment("length_unit") == "mm"
    assert ply.comment("frame").startswith("left camera of frame 0")
    sigma = ply.vertices["sigma"]
    assert np.all(sigma > 0) and np.median(sigma) < 5.0  # mm: the fused per-vertex standard deviation
    assert poses["reliable"] is True and poses["frames"][2]["source"] == "left camera of frame 0"
    rows = (out / "frames.csv").read_text().splitlines()
    assert rows[0].startswith("frame,pose,tracked_from,fused_into_model,vertices,fused,occluded,gated") and len(rows) == 4
    import pyvista as pv

    mesh = pv.read(out / "model_mesh.ply")
    assert mesh.n_cells > 100 and mesh.n_cells == pv.read(out / "model.obj").n_cells
    assert "map_Kd model_texture.png" in (out / "model.mtl").read_text()


def test_fuse_with_given_poses_and_depth_range(house, tmp_path):
    """Given poses, a depth range, and --boundary-fusion: model_mesh.ply is the mesh grown at its open boundaries
    (Koch §4.3) in frame 0's left camera; the OBJ stays frame 0's textured wire-frame."""
    out = tmp_path / "fused"
    assert main(["fuse", str(house), "--calibration", str(house / "rig.json"), "--poses", str(house / "poses_true.json"),
                 "--depth-range", "800", "1800", "--boundary-fusion", "--out", str(out), "--quiet"]) == 0
    payload = json.loads((out / "poses.json").read_text())
    assert payload["source"] == "given"
    assert max(_pose_errors(out / "poses.json", house / "poses_true.json")) < 1e-9
    grown = payload["grown_mesh"]
    assert grown["manifold"] is True and grown["triangles"] > 100 and grown["boundary_loops"] >= 1
    ply = read_ply(out / "model_mesh.ply")
    assert len(ply.faces) == grown["triangles"] and set(np.unique(ply.vertices["frame"])) <= {0, 1, 2}
    assert ply.comment("length_unit") == "mm" and ply.comment("frame").startswith("left camera of frame 0")
    assert np.all(ply.vertices["sigma"] > 0)
    rows = (out / "frames.csv").read_text().splitlines()
    assert rows[0].endswith("hidden,held,mesh_triangles,boundary_edges,boundary_loops") and len(rows) == 4
    import pyvista as pv

    assert pv.read(out / "model.obj").n_cells == payload["mesh"]["triangles"]


def _refused(args, capsys, message, out):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not out.exists()  # nothing half-written


def test_fuse_refuses_bad_sequences(house, tmp_path, capsys):
    out = tmp_path / "fused"
    seq = _copy(house, tmp_path)
    rig = str(seq / "rig.json")
    (seq / "01_right.png").unlink()
    _refused(["fuse", str(seq), "--calibration", rig, "--out", str(out)], capsys, "frame 01 has no right image", out)
    (seq / "01_left.png").unlink()
    _refused(["fuse", str(seq), "--calibration", rig, "--out", str(out)], capsys, "frame 01 is missing", out)
    shutil.rmtree(seq)
    seq = _copy(house, tmp_path)
    small = cv2.resize(cv2.imread(str(seq / "01_left.png")), (120, 90))
    cv2.imwrite(str(seq / "01_left.png"), small)
    _refused(["fuse", str(seq), "--calibration", rig, "--out", str(out)], capsys, "was calibrated for 240 x 180", out)
    shutil.rmtree(seq)
    seq = _copy(house, tmp_path)
    cv2.imwrite(str(seq / "02_left.png"), np.full((180, 240), 128, np.uint8))
    _refused(["fuse", str(seq), "--calibration", rig, "--out", str(out)], capsys, "has no texture", out)
    _refused(["fuse", str(tmp_path / "nowhere"), "--calibration", rig, "--out", str(out)], capsys, "no such folder", out)
    (tmp_path / "one").mkdir()
    _refused(["fuse", str(tmp_path / "one"), "--calibration", rig, "--out", str(out)], capsys, "at least 2 frames", out)


def test_fuse_refuses_bad_poses_and_outputs(house, tmp_path, capsys):
    out = tmp_path / "fused"
    rig = str(house / "rig.json")
    bad = tmp_path / "poses.json"
    bad.write_text(json.dumps({"frames": [{"rotation": np.eye(3).tolist(), "translation": [0, 0, 0]}] * 2}))
    _refused(["fuse", str(house), "--calibration", rig, "--poses", str(bad), "--out", str(out)], capsys,
             "2 poses for 3 frames", out)
    bad.write_text(json.dumps({"frames": [{"rotation": (2 * np.eye(3)).tolist(), "translation": [0, 0, 0]}] * 3}))
    _refused(["fuse", str(house), "--calibration", rig, "--poses", str(bad), "--out", str(out)], capsys,
             "rotation must be a 3 x 3 rotation matrix", out)
    _refused(["fuse", str(house), "--calibration", rig, "--depth-range", "900", "500", "--out", str(out)], capsys,
             "0 < NEAR < FAR", out)
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert main(["fuse", str(house), "--calibration", rig, "--out", str(afile)]) == 2
    assert "is not a folder" in capsys.readouterr().err and afile.read_text() == "x"


def test_fuse_review_findings(house, tmp_path, capsys):
    """Cases an independent review found: each is refused in one line or handled correctly now."""
    rig = str(house / "rig.json")
    out = tmp_path / "fused"
    seq = _copy(house, tmp_path)
    shutil.copy(seq / "01_left.png", seq / "1_left.png")  # two files for one frame
    _refused(["fuse", str(seq), "--calibration", rig, "--out", str(out)], capsys, "are both frame 01's left image", out)
    (seq / "1_left.png").unlink()
    for side in ("left", "right"):  # a huge frame number: a gap, found without building the range
        shutil.copy(seq / f"02_{side}.png", seq / f"999999999_{side}.png")
    _refused(["fuse", str(seq), "--calibration", rig, "--out", str(out)], capsys, "frame 03 is missing", out)
    for side in ("left", "right"):
        (seq / f"999999999_{side}.png").unlink()
    cv2.imwrite(str(seq / "01_right.png"), np.full((180, 240), 128, np.uint8))  # a right image without texture
    _refused(["fuse", str(seq), "--calibration", rig, "--out", str(out)], capsys, "01_right.png: the image has no "
             "texture", out)
    # poses in another world frame are re-referenced: the same model as with frame-0 poses
    truth = json.loads((house / "poses_true.json").read_text())
    r0 = cv2.Rodrigues(np.array([0.0, 0.3, 0.0]))[0]
    t0 = np.array([100.0, 0.0, 50.0])
    moved = {"frames": [{"rotation": (np.array(f["rotation"]) @ r0).tolist(),
                         "translation": (np.array(f["rotation"]) @ t0 + np.array(f["translation"])).tolist()}
                        for f in truth["frames"]]}
    (tmp_path / "world.json").write_text(json.dumps(moved))
    args = ["--depth-range", "800", "1800", "--quiet"]
    assert main(["fuse", str(house), "--calibration", rig, "--poses", str(house / "poses_true.json"), "--out",
                 str(tmp_path / "a"), *args]) == 0
    assert main(["fuse", str(house), "--calibration", rig, "--poses", str(tmp_path / "world.json"), "--out",
                 str(tmp_path / "b"), *args]) == 0
    va, vb = (read_ply(tmp_path / d / "model.ply").points for d in ("a", "b"))
    assert va.shape == vb.shape and np.allclose(va, vb, atol=2e-3)  # the same model, in frame 0's camera
    nan = json.loads((house / "poses_true.json").read_text())
    nan["frames"][1]["translation"][0] = float("nan")
    (tmp_path / "nan.json").write_text(json.dumps(nan))
    _refused(["fuse", str(house), "--calibration", rig, "--poses", str(tmp_path / "nan.json"), "--out", str(out)],
             capsys, "3 finite numbers", out)
    # an earlier run's poses.json fed back into the same --out: refused, not overwritten
    shutil.copy(house / "poses_true.json", tmp_path / "a" / "poses.json")
    assert main(["fuse", str(house), "--calibration", rig, "--poses", str(tmp_path / "a" / "poses.json"), "--out",
                 str(tmp_path / "a"), "--overwrite"]) == 2
    assert "would replace the input --poses" in capsys.readouterr().err


def test_synth_house_overwrite_leaves_no_stale_frames(tmp_path):
    out = tmp_path / "h"
    assert main(["synth-house", "--out", str(out), "--frames", "3", "--width-px", "160", "--quiet"]) == 0
    assert main(["synth-house", "--out", str(out), "--frames", "2", "--width-px", "160", "--quiet"]) == 2
    assert main(["synth-house", "--out", str(out), "--frames", "2", "--width-px", "160", "--quiet",
                 "--overwrite"]) == 0
    assert sorted(p.name for p in out.glob("*.png")) == ["00_left.png", "00_right.png", "01_left.png", "01_right.png"]
