"""Issue #22's acceptance: ``retinalib fuse`` on sequences from the independent simulator.

The simulator (``tests/independent_sequence.py``) was written without reading the library's
sequence, stereo or house code, with its own conventions: a verged rig (3 deg toe-in, a roll,
different intrinsics and lens distortion per camera, 160 mm baseline), a blob of three spheres
before a tilted background, a y-up world, the rig moving about a tilted axis with a drift,
exact depth. Everything goes through the command line as a user would run it, and the model is
judged in the frame its files name (frame 0's left camera) against the exact surfaces.

At 480 x 360 px, 10 frames (8 at 7 deg), 1 grey level of noise. The distances are those of the
model's vertices to the exact surface; the issue's bounds are for the surface at about 1 m (the
blob, 0.7-1.0 m away), the background (1.5-2.2 m) is held to them scaled by (Z / 1 m)^2, as a
stereo depth error grows (eq. 6). "Within 2 sigma" compares each vertex's depth error along frame
0's line of sight with its stated sigma. Run with ``-s`` to print the measured figures.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from retinalib.cli.main import main
from retinalib.findings import Finding
from retinalib.io.mesh import read_ply

pytestmark = pytest.mark.slow  # rendered sequences of an independent generator: left out by -m "not slow"

sys.path.insert(0, str(Path(__file__).parent))
from independent_sequence import (  # noqa: E402
    SequenceParams,
    make_sequence,
    write_sequence,
)

SIZE = (480, 360)


def _render(tmp_path_factory, name, **changes):
    params = SequenceParams(image_size=SIZE, n_frames=changes.pop("n_frames", 10), noise_grey=1.0, **changes)
    seq = make_sequence(params)
    folder = write_sequence(seq, tmp_path_factory.mktemp(name) / "seq")
    return seq, Path(folder)


def _fuse(seq, folder, out, *extra):
    scale = 1.0 if seq.unit == "mm" else 1e-3
    args = ["fuse", str(folder), "--calibration", str(folder / "rig.json"), "--out", str(out), "--quiet",
            "--depth-range", f"{600 * scale:g}", f"{3200 * scale:g}", *extra]
    return main(args)


def line_of_sight_error(seq, points) -> np.ndarray:
    """Each point's depth error along frame 0's left-camera ray through it: z minus the nearest surface crossing's z.

    The stated sigma is a depth's (Z along the line of sight); the distance to the surface
    would understate the error on oblique surfaces. Crossings of the union of spheres count only
    outside the other spheres; the background plane is the last surface.
    """
    sc = seq.scene_in_camera0()
    p = np.asarray(points, float)
    d = p / np.linalg.norm(p, axis=1, keepdims=True)
    centres, radii = sc["sphere_centres"], sc["sphere_radii"]
    crossings = []
    for i, (c, r) in enumerate(zip(centres, radii, strict=True)):
        b = d @ c
        disc = b**2 - (c @ c - r**2)
        root = np.sqrt(np.where(disc >= 0, disc, np.nan))
        for t in (b - root, b + root):
            x = t[:, None] * d
            hidden = np.zeros(len(p), bool)
            for j, (c2, r2) in enumerate(zip(centres, radii, strict=True)):
                if j != i:
                    hidden |= np.linalg.norm(x - c2, axis=1) < r2 * (1 - 1e-9)
            crossings.append(np.where((t > 0) & ~hidden, t * d[:, 2], np.nan))
    t = sc["plane_offset"] / (d @ sc["plane_normal"])
    crossings.append(np.where(t > 0, t * d[:, 2], np.nan))
    err = p[:, 2][:, None] - np.stack(crossings, axis=1)
    best = np.argmin(np.where(np.isfinite(err), np.abs(err), np.inf), axis=1)
    return err[np.arange(len(p)), best]


def _model(seq, out):
    ply = read_ply(out / "model.ply")
    pts, sigma = ply.points, ply.vertices["sigma"].astype(float)
    dist = seq.distance_to_surface(pts)
    los = line_of_sight_error(seq, pts)
    poses = json.loads((out / "poses.json").read_text())
    errors = []
    for k in range(1, seq.n_frames):
        r_true, _ = seq.relative_pose(0, k)
        r = np.array(poses["frames"][k]["rotation"])
        errors.append(float(np.degrees(np.arccos(np.clip((np.trace(r @ r_true.T) - 1) / 2, -1, 1)))))
    mesh = read_ply(out / "model_mesh.ply")
    sc = seq.scene_in_camera0()  # the figures printed below are the ones the closing note quotes
    to_plane = np.abs(pts @ sc["plane_normal"] - sc["plane_offset"])
    on_blob = (dist < to_plane) & ~np.isclose(dist, to_plane, rtol=1e-9, atol=0.0)  # nearer the blob than the plane
    figures = {"vertices": len(pts), "blob median": float(np.median(dist[on_blob])),
               "blob p95": float(np.percentile(dist[on_blob], 95)), "background median": float(np.median(dist[~on_blob])),
               "background p95": float(np.percentile(dist[~on_blob], 95)),
               "within 2 sigma": float(np.mean(np.abs(los) <= 2 * sigma)), "max rotation error deg": max(errors),
               "exit": "reliable" if poses["reliable"] else "flagged"}
    print(f"\n{out}: " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in figures.items()))
    return {"ply": ply, "mesh": mesh, "poses": poses, "rotation_errors_deg": errors,
            "within_2_sigma": float(np.mean(np.abs(los) <= 2 * sigma)), "n_vertices": len(pts),
            "median": float(np.median(dist[on_blob])), "p95": float(np.percentile(dist[on_blob], 95)),
            "blob_depth": float(np.median(pts[on_blob, 2])), "background_depth": float(np.median(pts[~on_blob, 2])),
            "background_median": float(np.median(dist[~on_blob])),
            "background_p95": float(np.percentile(dist[~on_blob], 95)),
            "mesh_median": float(np.median(seq.distance_to_surface(mesh.points)))}


@pytest.fixture(scope="module")
def slow_mm(tmp_path_factory):
    return _render(tmp_path_factory, "slow_mm", step_deg=3.0)


@pytest.fixture(scope="module")
def known_mm(slow_mm, tmp_path_factory):
    seq, folder = slow_mm
    out = tmp_path_factory.mktemp("known_mm") / "fused"
    code = _fuse(seq, folder, out, "--poses", str(folder / "poses.json"))
    return code, _model(seq, out)


@pytest.fixture(scope="module")
def tracked_mm(slow_mm, tmp_path_factory):
    seq, folder = slow_mm
    out = tmp_path_factory.mktemp("tracked_mm") / "fused"
    return _fuse(seq, folder, out), _model(seq, out)


def test_the_simulated_rig_is_verged(slow_mm):
    """A parallel rig would hide a frame mix-up: this one's rectification turns the left camera by degrees."""
    from retinalib.dense.rectification import rectify
    from retinalib.geometry.rig import RigCalibration

    _, folder = slow_mm
    r1 = rectify(RigCalibration.from_json(folder / "rig.json")).r_left
    assert np.degrees(np.arccos((np.trace(r1) - 1) / 2)) > 1.0


@pytest.mark.parametrize("case", ["known", "tracked"])
def test_three_degrees_per_frame_meets_the_bounds(case, known_mm, tracked_mm):
    code, m = {"known": known_mm, "tracked": tracked_mm}[case]
    assert code == 0 and m["poses"]["reliable"] is True
    for ply in (m["ply"], m["mesh"]):
        assert ply.comment("frame").startswith("left camera of frame 0") and ply.comment("length_unit") == "mm"
    # the bounds at ~1 m: the blob (0.7-1.0 m); the background (1.5-2.2 m) against them scaled by
    # (Z / 1 m)^2, as a stereo depth error grows (eq. 6)
    assert 700 <= m["blob_depth"] <= 1000 and m["median"] <= 0.2 and m["p95"] <= 1.5, (m["median"], m["p95"])
    far = (m["background_depth"] / 1000.0) ** 2
    assert m["background_median"] <= 0.2 * far and m["background_p95"] <= 1.5 * far, (m["background_median"],
                                                                                       m["background_p95"], far)
    assert 0.85 <= m["within_2_sigma"] <= 0.99, m["within_2_sigma"]
    assert m["mesh_median"] <= 0.3  # the wire-frame lies on the surface too, in the same frame


def test_tracked_poses_are_within_a_tenth_of_a_degree_and_their_covariance_covers_them(tracked_mm, slow_mm):
    from scipy.spatial.transform import Rotation

    seq, _ = slow_mm
    _, m = tracked_mm
    assert m["poses"]["source"].startswith("tracked")
    assert max(m["rotation_errors_deg"]) <= 0.1, m["rotation_errors_deg"]
    frames = m["poses"]["frames"]
    d2 = []
    for k in range(1, seq.n_frames):
        r_true, t_true = seq.relative_pose(0, k)
        assert frames[k]["source"] == "left camera of frame 0" and frames[k]["target"] == f"left camera of frame {k}"
        r, t = np.array(frames[k]["rotation"]), np.array(frames[k]["translation"])
        assert np.linalg.norm(t - t_true) <= 0.01 * np.linalg.norm(t_true) + 0.5
        # the stated covariance: a left perturbation at frame k's camera, X_k -> exp([dw]x) X_k + dt
        e = np.concatenate([Rotation.from_matrix(r @ r_true.T).as_rotvec(), t - (r @ r_true.T) @ t_true])
        d2.append(float(e @ np.linalg.solve(np.array(frames[k]["covariance"]), e)))
    # measured: d^2 3.1-6.8 over the 9 chained poses (chi^2 with 6 dof: median 5.3, 99 % below 16.8); not so
    # wide that it says nothing either
    assert max(d2) <= 16.8 and np.median(d2) >= 1.0, d2


def test_seven_degrees_per_frame_is_tracked_within_a_degree_or_flagged(tmp_path_factory):
    seq, folder = _render(tmp_path_factory, "fast", step_deg=7.0, n_frames=8)
    out = folder.parent / "fused"
    code = _fuse(seq, folder, out)
    m = _model(seq, out)
    # measured: 0.005 deg (the sparse start reaches the direct method's basin at 17-38 px of motion per frame)
    assert (code == 0 and max(m["rotation_errors_deg"]) <= 1.0) or (code == 3 and not m["poses"]["reliable"])
    assert code == 0, "tracked and reliable at 7 deg per frame (measured), not merely flagged"


def test_the_same_sequence_in_metres_gives_the_same_model_up_to_scale(tracked_mm, tmp_path_factory):
    """Tracked, so that the tracker's tolerances are tested for the unit too."""
    seq_m, folder = _render(tmp_path_factory, "slow_m", step_deg=3.0, unit="m")
    out = folder.parent / "fused"
    code = _fuse(seq_m, folder, out)
    _, mm = tracked_mm
    m = _model(seq_m, out)
    assert code == 0 and m["ply"].comment("length_unit") == "m"
    assert abs(m["n_vertices"] / mm["n_vertices"] - 1) <= 0.02
    assert abs(len(m["mesh"].points) / len(mm["mesh"].points) - 1) <= 0.02
    for key in ("median", "p95", "background_median", "background_p95"):
        assert abs(1000.0 * m[key] / mm[key] - 1) <= 0.05, (key, m[key], mm[key])
    assert abs(m["within_2_sigma"] - mm["within_2_sigma"]) <= 0.02


def _write_poses(path, frames):
    path.write_text(json.dumps({"length_unit": "mm", "frames": [
        {"rotation": np.asarray(r).tolist(), "translation": np.asarray(t).tolist()} for r, t in frames]}))


@pytest.mark.parametrize("case", ["rectified frame"])
def test_poses_that_do_not_fit_are_flagged(case, slow_mm, tmp_path):
    """Poses in the rectified cameras' frame instead of the cameras' own (the verged rig's mix-up): never a quiet
    answer. (Poses in reverse order: tests/test_stereo_trust.py, on the house.)"""
    from retinalib.dense.rectification import rectify
    from retinalib.geometry.rig import RigCalibration

    seq, folder = slow_mm
    poses = seq.poses
    if case == "reversed":
        poses = poses[::-1]
    else:
        r1 = rectify(RigCalibration.from_json(folder / "rig.json")).r_left
        poses = [(r1 @ r, r1 @ t) for r, t in poses]
    _write_poses(tmp_path / "poses.json", poses)
    out = tmp_path / "fused"
    assert _fuse(seq, folder, out, "--poses", str(tmp_path / "poses.json")) == 3
    report = json.loads((out / "poses.json").read_text())
    assert report["reliable"] is False and report["warnings"]
    assert [Finding(**f).text for f in report["findings"]] == report["warnings"]  # each warning: the message and its remedy
