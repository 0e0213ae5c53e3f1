"""Tests of the independent stereo-sequence simulator (``independent_sequence``).

These check the simulator itself (its truth against its images, its own
conventions and OpenCV's), not the library; the acceptance tests of the
library's ``fuse`` / ``stereo`` use the simulator's output.  Small images and
few frames keep them fast.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import cv2
import independent_sequence as isq
import numpy as np
import pytest
from scipy.spatial import cKDTree

HERE = Path(__file__).resolve().parent
SMALL = dict(image_size=(240, 180), n_frames=3, step_deg=7.0)


@pytest.fixture(scope="module")
def seq():
    return isq.make_sequence(isq.SequenceParams(**SMALL))


@pytest.fixture(scope="module")
def seq_m():
    return isq.make_sequence(isq.SequenceParams(**SMALL, unit="m"))


def _project(X, R, t, K, dist):
    """cv2.projectPoints of points X (n, 3) (the independent reference)."""
    rvec, _ = cv2.Rodrigues(np.asarray(R, float))
    uv, _ = cv2.projectPoints(
        np.ascontiguousarray(X, dtype=float).reshape(-1, 1, 3), rvec, np.asarray(t, float).reshape(3, 1),
        np.asarray(K, float), np.asarray(dist, float).reshape(5, 1),
    )
    return uv.reshape(-1, 2)


def _bilinear(img, uv):
    m = cv2.remap(
        np.asarray(img, np.float32), uv[:, 0].astype(np.float32).reshape(-1, 1),
        uv[:, 1].astype(np.float32).reshape(-1, 1), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE,
    )
    return m.reshape(-1).astype(float)


def _pixel_grid(w, h, step=1):
    u, v = np.meshgrid(np.arange(0, w, step, dtype=float), np.arange(0, h, step, dtype=float))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def _frame0_points(seq, step=2):
    """Frame 0's left pixel centres (every ``step``), their depth and 3-D points."""
    w, h = seq.params.image_size
    uv = _pixel_grid(w, h, step)
    z = seq.depth_left[0][uv[:, 1].astype(int), uv[:, 0].astype(int)]
    return uv, z, seq.back_project_left(0, uv, z)


def _edge_free(depth, rel=0.01):
    """Pixels whose 3x3 neighbourhood has no depth jump."""
    d = depth.astype(np.float64)
    mx = cv2.dilate(d, np.ones((3, 3)))
    mn = cv2.erode(d, np.ones((3, 3)))
    return (mx - mn) < rel * d


# ------------------------------------------------------------ independence


def test_module_imports_nothing_from_the_library():
    src = (HERE / "independent_sequence.py").read_text()
    assert not re.search(r"^\s*(from|import)\s+retinalib", src, re.MULTILINE)
    code = (
        "import sys; sys.path.insert(0, %r); import independent_sequence; "
        "bad = [m for m in sys.modules if m == 'retinalib' or m.startswith('retinalib.')]; "
        "print(bad); sys.exit(1 if bad else 0)" % str(HERE)
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


# ------------------------------------------------------------- distortion


@pytest.mark.parametrize(
    "dist",
    [
        [-0.025, 0.006, 1.5e-4, -1.0e-4, 0.0],
        [0.018, -0.004, -1.0e-4, 2.0e-4, 0.0],
        [-0.08, 0.02, 8e-4, -6e-4, -0.004],
        [0.0, 0.0, 0.0, 0.0, 0.0],
    ],
)
def test_distortion_inversion_matches_cv2_project_points(dist):
    rng = np.random.default_rng(7)
    K = np.array([[790.0, 0.0, 328.5], [0.0, 793.16, 233.5], [0.0, 0.0, 1.0]])
    uv = np.column_stack([rng.uniform(-20, 660, 3000), rng.uniform(-20, 500, 3000)])
    xyd = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]])
    xy = isq.undistort_normalized(xyd, dist)
    rays = np.column_stack([xy, np.ones(len(xy))]) * rng.uniform(0.5, 3.0, (len(xy), 1))
    back = _project(rays, np.eye(3), np.zeros(3), K, dist)
    assert np.abs(back - uv).max() < 1e-6
    # and the own forward model agrees with cv2 too
    own = isq.distort_normalized(xy, dist)
    assert np.abs(own - xyd).max() < 1e-12


def test_rays_of_the_sequence_cameras_reproject_onto_their_pixels(seq):
    rig = seq.rig
    w, h = seq.params.image_size
    uv = _pixel_grid(w, h, 7) + 0.25
    for k in (0, seq.n_frames - 1):
        for camera, K, dist in (("left", rig["camera_matrix_left"], rig["dist_left"]),
                                ("right", rig["camera_matrix_right"], rig["dist_right"])):
            cam = (seq._left_cams if camera == "left" else seq._right_cams)[k]
            z = seq.depth_at(k, uv, camera)
            X = cam.centre + (z / seq.params.unit_scale)[:, None] * cam.rays(uv)  # world mm
            R, t = (seq.poses[k] if camera == "left" else seq.right_pose(k))
            back = _project(X, R, t / seq.params.unit_scale, K, dist)
            assert np.abs(back - uv).max() < 1e-6
            # the z of the hit in that camera is the depth
            Xc = X @ np.asarray(R).T + t / seq.params.unit_scale
            assert np.allclose(Xc[:, 2], z / seq.params.unit_scale, rtol=1e-12)


# --------------------------------------------------------- depth and poses


def test_depth_maps_agree_with_the_poses(seq):
    uv, z, X0 = _frame0_points(seq)
    K, dist = seq.rig["camera_matrix_left"], seq.rig["dist_left"]
    w, h = seq.params.image_size
    for k in range(1, seq.n_frames):
        R, t = seq.relative_pose(0, k)
        # relative_pose agrees with the world poses
        Rj, tj = seq.poses[0]
        Rk, tk = seq.poses[k]
        assert np.allclose(R, Rk @ Rj.T, atol=1e-12)
        assert np.allclose(t, tk - R @ tj, atol=1e-9 * seq.params.distance_mm)
        Xk = X0 @ R.T + t
        uvk = _project(Xk, np.eye(3), np.zeros(3), K, dist)
        inside = (uvk[:, 0] > 1) & (uvk[:, 0] < w - 2) & (uvk[:, 1] > 1) & (uvk[:, 1] < h - 2)
        ok_edges = _edge_free(seq.depth_left[k])
        iu, iv = np.rint(uvk[inside]).astype(int).T
        sel = np.flatnonzero(inside)[ok_edges[iv, iu]]
        assert len(sel) > 0.5 * len(uv)
        # the depth map sampled there (bilinear) ...
        zk = _bilinear(seq.depth_left[k], uvk[sel])
        rel = np.abs(zk - Xk[sel, 2]) / Xk[sel, 2]
        assert np.median(rel) < 5e-5
        assert np.mean(rel < 1e-3) > 0.85  # the rest: occluded in frame k
        # ... and exactly, by casting the ray through the projected pixel
        ze = seq.depth_at(k, uvk[sel])
        exact = np.abs(ze - Xk[sel, 2]) < 1e-9 * Xk[sel, 2]
        assert exact.mean() > 0.85
        # brightness constancy: frame 0's grey where the point is visible in frame k
        g0 = seq.left[0][uv[sel, 1].astype(int), uv[sel, 0].astype(int)].astype(float)
        gk = _bilinear(seq.left[k], uvk[sel])
        assert np.median(np.abs(g0 - gk)[exact]) < 4.0


def test_rig_agrees_with_the_images(seq):
    uv, z, XL = _frame0_points(seq)
    rig = seq.rig
    R, T = np.asarray(rig["rotation"]), np.asarray(rig["translation"])
    XR = XL @ R.T + T
    uvR = _project(XR, np.eye(3), np.zeros(3), rig["camera_matrix_right"], rig["dist_right"])
    w, h = seq.params.image_size
    inside = (uvR[:, 0] > 1) & (uvR[:, 0] < w - 2) & (uvR[:, 1] > 1) & (uvR[:, 1] < h - 2)
    ok = inside & _edge_free(seq.depth_left[0])[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    sel = np.flatnonzero(ok)
    zr = seq.depth_at(0, uvR[sel], "right")
    vis = np.abs(zr - XR[sel, 2]) < 1e-9 * XR[sel, 2]  # not occluded in the right view
    sel = sel[vis]
    assert len(sel) > 0.4 * len(uv)
    gl = seq.left[0][uv[sel, 1].astype(int), uv[sel, 0].astype(int)].astype(float)
    gr = _bilinear(seq.right[0], uvR[sel])
    diff = np.abs(gl - gr)
    assert np.median(diff) < 3.0
    assert np.mean(diff < 12) > 0.9
    # a wrong rig (baseline 5 % off) visibly disagrees
    uvW = _project(XL @ R.T + 1.05 * T, np.eye(3), np.zeros(3), rig["camera_matrix_right"], rig["dist_right"])
    assert np.median(np.abs(gl - _bilinear(seq.right[0], uvW[sel]))) > 2 * np.median(diff) + 2


# ------------------------------------------------------- distance to surface


def test_distance_is_zero_on_back_projected_depth(seq):
    for s in (seq,):
        _, z, X0 = _frame0_points(s, step=3)
        d = s.distance_to_surface(X0)
        assert np.all(d <= 1e-9 * z)


def test_distance_along_normals_equals_the_offset(seq):
    uv, z, X0 = _frame0_points(seq, step=3)
    sc = seq.scene_in_camera0()
    C, r = sc["sphere_centres"], sc["sphere_radii"]
    n_pl, d_pl = sc["plane_normal"], sc["plane_offset"]
    own = [np.abs(X0 @ n_pl - d_pl)] + [np.abs(np.linalg.norm(X0 - c, axis=1) - ri) for c, ri in zip(C, r)]
    own = np.stack(own, axis=1)
    which = np.argmin(own, axis=1)
    normals = np.tile(n_pl, (len(X0), 1))
    for i, c in enumerate(C):
        m = which == i + 1
        normals[m] = (X0[m] - c) / np.linalg.norm(X0[m] - c, axis=1, keepdims=True)
    assert np.allclose(seq.surface_normals(X0), normals, atol=1e-9)
    mask = seq.object_mask_left[0][uv[:, 1].astype(int), uv[:, 0].astype(int)]
    assert np.all((which > 0) == mask)
    delta = 0.01 * seq.params.distance_mm * seq.params.unit_scale
    others = np.sort(own, axis=1)[:, 1]  # the second-nearest surface
    keep = others > 3 * delta
    assert keep.sum() > 0.7 * len(X0) and np.any(keep & mask) and np.any(keep & ~mask)
    for sign in (+1.0, -1.0):
        moved = X0[keep] + sign * delta * normals[keep]
        d = seq.distance_to_surface(moved)
        assert np.abs(d - delta).max() < 1e-9 * seq.params.distance_mm * seq.params.unit_scale


def _fibonacci_sphere(n):
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5**0.5) * i
    return np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])


def test_distance_matches_brute_force_on_the_union(seq):
    sc = seq.scene_in_camera0()
    C, r = sc["sphere_centres"], sc["sphere_radii"]
    pts = []
    for i, (c, ri) in enumerate(zip(C, r)):
        P = c + ri * _fibonacci_sphere(100_000)
        inside_other = np.zeros(len(P), bool)
        for j, (cj, rj) in enumerate(zip(C, r)):
            if j != i:
                inside_other |= np.linalg.norm(P - cj, axis=1) < rj
        pts.append(P[~inside_other])
    tree = cKDTree(np.concatenate(pts))
    spacing = float(np.sqrt(4 * math.pi * r.max() ** 2 / 100_000))
    rng = np.random.default_rng(3)
    lo, hi = (C - r[:, None]).min(0), (C + r[:, None]).max(0)
    Q = rng.uniform(lo - 0.05 * r.max(), hi + 0.05 * r.max(), (2500, 3))
    # and points near the creases (inside and out), where only the circle/vertex terms are right
    for i in range(len(C)):
        for j in range(i + 1, len(C)):
            mid = C[i] + (C[j] - C[i]) * r[i] / (r[i] + r[j])
            Q = np.concatenate([Q, mid + rng.normal(0, 0.3 * r.min(), (600, 3))])
    brute = np.minimum(tree.query(Q)[0], np.abs(Q @ sc["plane_normal"] - sc["plane_offset"]))
    exact = seq.distance_to_surface(Q)
    scale = seq.params.distance_mm * seq.params.unit_scale
    assert np.all(exact <= brute + 1e-9 * scale)
    assert np.max(brute - exact) < spacing
    inside_any = np.zeros(len(Q), bool)
    for c, ri in zip(C, r):
        inside_any |= np.linalg.norm(Q - c, axis=1) < ri
    assert inside_any.sum() > 800 and (~inside_any).sum() > 800
    # the naive |min(|x - c| - r)| is wrong for many interior points near the creases
    naive = np.abs(np.min(np.linalg.norm(Q[:, None] - C[None], axis=2) - r, axis=1))
    assert np.mean(np.abs(naive - exact) > 2 * spacing) > 0.02


# -------------------------------------------------------------------- rig


def test_rig_is_verged_and_the_file_follows_the_contract(seq):
    rig, p = seq.rig, seq.params
    for key in ("image_size", "camera_matrix_left", "dist_left", "camera_matrix_right", "dist_right", "rotation",
                "translation", "rms_left_px", "rms_right_px", "rms_stereo_px", "pose_covariance", "n_views",
                "length_unit"):
        assert key in rig
    assert rig["image_size"] == list(p.image_size) and all(type(v) is int for v in rig["image_size"])
    R, T = np.asarray(rig["rotation"]), np.asarray(rig["translation"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
    # optical axes: z of each camera in the left frame
    axis_right_in_left = R.T @ [0.0, 0.0, 1.0]
    angle = math.degrees(math.acos(np.clip(axis_right_in_left[2], -1, 1)))
    assert abs(angle - p.toe_in_deg) < 0.5
    centre_right = -R.T @ T  # in the left camera frame
    assert centre_right[0] > 0 and T[0] < 0
    assert abs(centre_right[0]) > 0.99 * np.linalg.norm(T)  # mostly along x
    assert math.isclose(np.linalg.norm(T), p.baseline_mm * p.unit_scale, rel_tol=1e-12)
    # verged: the axes converge in front of the rig (the right axis turns towards the left camera)
    assert axis_right_in_left[0] < 0
    # relative roll
    roll = math.degrees(math.atan2((R.T @ [1.0, 0, 0])[1], (R.T @ [1.0, 0, 0])[0]))
    assert 0.3 < abs(roll) < 1.2
    KL, KR = np.asarray(rig["camera_matrix_left"]), np.asarray(rig["camera_matrix_right"])
    assert abs(KL[0, 0] - KR[0, 0]) > 5 * p.image_size[0] / 640
    for K in (KL, KR):
        assert abs(K[1, 1] / K[0, 0] - 1) < 0.01 and K[0, 1] == 0
    c0 = np.array([(p.image_size[0] - 1) / 2, (p.image_size[1] - 1) / 2])
    oL, oR = KL[:2, 2] - c0, KR[:2, 2] - c0
    assert np.all(np.abs(oL) > 0) and np.all(np.abs(oR) > 0) and np.all(np.sign(oL) != np.sign(oR))
    assert np.linalg.norm(oL) < 16 and np.linalg.norm(oR) < 16
    assert rig["dist_left"] != rig["dist_right"] and abs(rig["dist_left"][0]) <= 0.03
    assert np.all(np.asarray(rig["pose_covariance"]) == 0)


def test_distortion_can_be_switched_off():
    s = isq.make_sequence(isq.SequenceParams(image_size=(96, 72), n_frames=1, distortion=False, supersample=1))
    assert s.rig["dist_left"] == [0.0] * 5 and s.rig["dist_right"] == [0.0] * 5


# ----------------------------------------------------------------- motion


@pytest.mark.parametrize("step", [3.0, 7.0])
def test_motion_is_general_with_the_configured_step(step):
    s = isq.make_sequence(isq.SequenceParams(image_size=(64, 48), n_frames=4, step_deg=step, supersample=1))
    for k in range(s.n_frames - 1):
        R, t = s.relative_pose(k, k + 1)
        rvec, _ = cv2.Rodrigues(R)
        angle = math.degrees(float(np.linalg.norm(rvec)))
        assert abs(angle - step) < 1e-6
        axis = rvec.ravel() / np.linalg.norm(rvec)
        off_y = math.degrees(math.acos(min(1.0, abs(float(axis[1])))))
        assert off_y > 15.0
        # not a world axis either
        aw = s.rotation_axis_world()
        assert min(math.degrees(math.acos(min(1.0, abs(float(aw[i]))))) for i in range(3)) > 10
        assert np.linalg.norm(t) > 0.02 * s.params.distance_mm
        # a general motion: the translation is not that of a pure rotation about the left camera
        # (t = 0) and has a component along the rotation axis (a screw, not a planar motion)
        assert abs(float(axis @ t)) > 1e-3 * s.params.distance_mm
    # the whole sequence: frame 0 -> k turns by k * step
    R, _ = s.relative_pose(0, s.n_frames - 1)
    assert abs(isq.rotation_angle_deg(R) - step * (s.n_frames - 1)) < 1e-6


# ------------------------------------------------------------- the scene


def test_scene_fills_the_frame_and_every_pixel_has_a_finite_depth():
    p = isq.SequenceParams(image_size=(160, 120), n_frames=10, step_deg=7.0, supersample=1)
    s = isq.make_sequence(p)
    D = p.distance_mm
    for k in range(p.n_frames):
        d, m = s.depth_left[k], s.object_mask_left[k]
        assert np.all(np.isfinite(d)) and np.all(d > 0)
        assert 0.3 <= m.mean() <= 0.6
        assert not m[0].any() or not m[-1].any()  # the object does not fill the frame
        assert np.all(d[~m].min() > d[m].max() * 1.1)  # the background lies behind the object
    bg0 = s.depth_left[0][~s.object_mask_left[0]]
    assert 1.5 <= np.median(bg0) / D <= 2.0
    obj0 = s.depth_left[0][s.object_mask_left[0]]
    assert 0.55 * D < obj0.min() < obj0.max() < 1.1 * D


def test_grey_levels_span_the_range_without_much_clipping(seq):
    for img in seq.left + seq.right:
        assert img.dtype == np.uint8 and img.shape == seq.params.image_size[::-1]
        assert np.mean((img == 0) | (img == 255)) < 0.01
        lo, hi = np.percentile(img, [2, 98])
        assert hi - lo > 120
    # object and background are textured differently (different mean grey)
    m = seq.object_mask_left[0]
    assert abs(seq.left[0][m].mean() - seq.left[0][~m].mean()) > 5


def test_texture_is_band_limited_but_has_fine_detail(seq):
    img = seq.left[0].astype(float)
    gx = np.diff(img, axis=1)
    # fine detail: neighbouring pixels differ; band-limited: most steps are modest
    assert np.median(np.abs(gx)) > 2.0
    assert np.percentile(np.abs(gx), 99) < 120


# --------------------------------------------------------------- units


def test_mm_and_m_give_identical_images_and_scaled_truth(seq, seq_m):
    for a, b in zip(seq.left + seq.right, seq_m.left + seq_m.right):
        assert np.array_equal(a, b)
    assert seq_m.rig["length_unit"] == "m" and seq.rig["length_unit"] == "mm"
    assert np.array_equal(np.asarray(seq_m.rig["translation"]), np.asarray(seq.rig["translation"]) * 1e-3)
    assert seq_m.rig["rotation"] == seq.rig["rotation"]
    assert seq_m.rig["camera_matrix_left"] == seq.rig["camera_matrix_left"]
    for (Ra, ta), (Rb, tb) in zip(seq.poses, seq_m.poses):
        assert np.array_equal(Ra, Rb) and np.array_equal(tb, ta * 1e-3)
    for a, b in zip(seq.depth_left, seq_m.depth_left):
        assert np.array_equal(b, a * 1e-3)
    for a, b in zip(seq.object_mask_left, seq_m.object_mask_left):
        assert np.array_equal(a, b)
    Ra, ta = seq.relative_pose(0, 2)
    Rb, tb = seq_m.relative_pose(0, 2)
    assert np.array_equal(Ra, Rb) and np.array_equal(tb, ta * 1e-3)
    _, _, X = _frame0_points(seq, step=5)
    X = X + 3.0
    assert np.allclose(seq_m.distance_to_surface(X * 1e-3), seq.distance_to_surface(X) * 1e-3, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------- seeds


def test_seed_controls_the_texture_only():
    base = dict(image_size=(120, 90), n_frames=2, step_deg=3.0)
    a = isq.make_sequence(isq.SequenceParams(**base, seed=5))
    b = isq.make_sequence(isq.SequenceParams(**base, seed=5))
    c = isq.make_sequence(isq.SequenceParams(**base, seed=6))
    for x, y in zip(a.left + a.right, b.left + b.right):
        assert np.array_equal(x, y)
    for x, y in zip(a.left + a.right, c.left + c.right):
        assert np.mean(x != y) > 0.5
    for x, y in zip(a.depth_left, c.depth_left):
        assert np.array_equal(x, y)
    # the thread count changes nothing
    d = isq.make_sequence(isq.SequenceParams(**base, seed=5), threads=1)
    e = isq.make_sequence(isq.SequenceParams(**base, seed=5), threads=3)
    for x, y, z in zip(a.left + a.right, d.left + d.right, e.left + e.right):
        assert np.array_equal(x, y) and np.array_equal(x, z)


def test_noise_is_reproducible_and_of_the_requested_size():
    base = dict(image_size=(120, 90), n_frames=2, step_deg=3.0)
    clean = isq.make_sequence(isq.SequenceParams(**base))
    n1 = isq.make_sequence(isq.SequenceParams(**base, noise_grey=2.0))
    n2 = isq.make_sequence(isq.SequenceParams(**base, noise_grey=2.0))
    for x, y in zip(n1.left + n1.right, n2.left + n2.right):
        assert np.array_equal(x, y)
    diff = np.concatenate([(x.astype(float) - y).ravel() for x, y in zip(n1.left, clean.left)])
    assert 1.7 < diff.std() < 2.4 and abs(diff.mean()) < 0.1
    assert n1.left[0].tobytes() != n1.left[1].tobytes()


def test_parameters_are_validated():
    with pytest.raises(ValueError):
        isq.SequenceParams(unit="cm")
    with pytest.raises(ValueError):
        isq.SequenceParams(background_factor=1.0)
    with pytest.raises(isq.GeometryError):
        isq.make_sequence(isq.SequenceParams(image_size=(32, 24), n_frames=12, step_deg=25.0, supersample=1))


# ---------------------------------------------------------------- files


def _strict_json(path):
    def bad(c):
        raise ValueError(f"non-standard JSON constant {c} in {path}")

    return json.loads(Path(path).read_text(), parse_constant=bad)


def test_write_sequence_writes_the_data_contract(seq, tmp_path):
    out = isq.write_sequence(seq, tmp_path / "seq")
    names = sorted(p.name for p in out.iterdir())
    want = sorted([f"{k:02d}_{s}.png" for k in range(seq.n_frames) for s in ("left", "right")]
                  + ["rig.json", "poses.json", "truth.json"])
    assert names == want
    for k in range(seq.n_frames):
        assert np.array_equal(cv2.imread(str(out / f"{k:02d}_left.png"), cv2.IMREAD_UNCHANGED), seq.left[k])
        assert np.array_equal(cv2.imread(str(out / f"{k:02d}_right.png"), cv2.IMREAD_UNCHANGED), seq.right[k])
    rig = _strict_json(out / "rig.json")
    assert rig == json.loads(json.dumps(seq.rig))
    poses = _strict_json(out / "poses.json")
    assert poses["length_unit"] == "mm" and [f["frame"] for f in poses["frames"]] == list(range(seq.n_frames))
    for f, (R, t) in zip(poses["frames"], seq.poses):
        assert np.array_equal(np.asarray(f["rotation"]), R) and np.array_equal(np.asarray(f["translation"]), t)
    truth = _strict_json(out / "truth.json")
    assert truth["params"]["seed"] == seq.params.seed and len(truth["frames"]) == seq.n_frames
    assert isq.SequenceParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in truth["params"].items()}) \
        == seq.params
