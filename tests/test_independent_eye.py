"""Acceptance tests of the perspective curvature API on independent scenes.

The scenes come from ``independent_eye`` (written without reference to the
library's own simulator).  The first block checks the generator itself; the
blocks A-F are the acceptance tests of
``retinalib.reconstruct_curvature_perspective`` and the CLI.
"""

from __future__ import annotations

import csv
import functools
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from independent_eye import (
    LAYOUTS,
    build_cameras,
    corner_displacement_fraction,
    cv2_project,
    inside_frame,
    largest_chord_deg,
    make_distortion,
    observe_without_distortion,
    opencv_distort_normalized,
    own_project,
    pinhole_project_gl,
    random_geometry,
    random_scene,
    sample_cap,
    shared_counts,
    visible_cap,
    write_calibration_json,
    write_correspondence_csv,
)

pytestmark = pytest.mark.slow  # an independent generator's eyes through the whole pipeline: left out by -m "not slow"

REPO = Path(__file__).resolve().parents[1]

N_POINTS = 200
SEEDS_A = list(range(20))
SEEDS_B = list(range(10))
N_RUNS_C = 100
SEEDS_D = list(range(3))
SEEDS_E = list(range(2))


# ------------------------------------------------------------ scene caches


@functools.lru_cache(maxsize=None)
def scene_clean(seed: int, layout: str = "4 views", n: int = N_POINTS):
    return random_scene(np.random.default_rng([11, seed, LAYOUTS.index(layout)]), layout, n)


@functools.lru_cache(maxsize=None)
def scene_distorted(seed: int, n: int = N_POINTS):
    return random_scene(np.random.default_rng([22, seed]), "4 views", n, distortion=0.05)


@functools.lru_cache(maxsize=None)
def scene_calibration(seed: int, n: int = N_POINTS):
    return random_scene(
        np.random.default_rng([55, seed]), "4 views", n, distortion=0.05, require_visible_undistorted=True
    )


def _api():
    from retinalib import Intrinsics, reconstruct_curvature_perspective

    return reconstruct_curvature_perspective, Intrinsics


def _solve(obs, intr, **kwargs) -> dict:
    reconstruct, _ = _api()
    res = reconstruct(np.array(obs, dtype=float, copy=True), intr, **kwargs)
    return res.as_dict()


def _centred(scene):
    _, Intrinsics = _api()
    return Intrinsics.centred(scene.focal_px, scene.image_size)


def _chord(d: dict) -> float:
    return float(d["curvature_deg"]["largest_chord"])


def _describe(scene) -> str:
    g = scene.geometry
    return (
        f"R={g.radius_mm:.2f} nodal={g.nodal_distance_mm:.2f} sep={g.field_separation_deg:.1f} "
        f"shift={g.pupil_shift_mm:.2f} tilt={g.tilt_deg:.1f} fov={g.fov_deg:.1f} size={g.image_size} "
        f"views={scene.view_labels} true_chord={scene.true_largest_chord_deg:.3f}"
    )


# =============================================== sanity of the generator


def test_generator_cv2_matches_own_projection():
    for seed in range(6):
        rng = np.random.default_rng([1, seed])
        scene = random_scene(rng, "4 views", 50, distortion=0.05 if seed % 2 else None)
        g = scene.geometry
        for k, cam in enumerate(scene.cameras):
            uv_cv, front = cv2_project(cam, scene.points_mm, g, scene.dist_coeffs)
            assert front.all()
            uv_own = own_project(cam, scene.points_mm, g, scene.dist_coeffs)
            np.testing.assert_allclose(uv_cv, uv_own, atol=1e-6)
            if not scene.dist_coeffs.any():
                uv_gl, front_gl = pinhole_project_gl(cam, scene.points_mm, g)
                assert front_gl.all()
                np.testing.assert_allclose(uv_cv, uv_gl, atol=1e-6)
            # the returned observations are exactly these projections (noise-free)
            np.testing.assert_allclose(scene.observations_px[k], uv_cv, atol=1e-9)
            # OpenCV pose and the stored rvec/tvec agree
            R, _ = cv2.Rodrigues(scene.rvecs[k])
            np.testing.assert_allclose(R @ scene.centres_mm[k] + scene.tvecs[k], 0, atol=1e-9)


def test_generator_points_on_sphere_and_inside_frames():
    for layout in LAYOUTS:
        for seed in range(3):
            scene = random_scene(np.random.default_rng([2, seed]), layout, 150, noise_px=1.0, distortion=0.05)
            r = np.linalg.norm(scene.points_mm - scene.centre_mm, axis=1)
            np.testing.assert_allclose(r, scene.radius_mm, rtol=0, atol=1e-9)
            obs = scene.observations_px
            seen = ~np.isnan(obs[..., 0])
            assert np.array_equal(seen, ~np.isnan(obs[..., 1]))
            w, h = scene.image_size
            x, y = obs[..., 0][seen], obs[..., 1][seen]
            assert x.min() >= 0 and x.max() <= w - 1 and y.min() >= 0 and y.max() <= h - 1
            assert seen.sum(0).min() >= 2
            if layout != "7 views":
                assert seen.all(), "2- and 4-view layouts keep complete tracks only"
            # every projection centre is inside the globe, in front of every kept point
            dc = np.linalg.norm(scene.centres_mm - scene.centre_mm, axis=1)
            assert np.all(dc < scene.radius_mm)
            for k, cam in enumerate(scene.cameras):
                _, front = cv2_project(cam, scene.points_mm[seen[k]], scene.geometry, scene.dist_coeffs)
                assert front.all()


def test_generator_seven_views_connected():
    for seed in range(4):
        scene = random_scene(np.random.default_rng([3, seed]), "7 views", 300)
        s = shared_counts(scene.observations_px)
        off = s - np.diag(np.diag(s))
        assert off.max(1).min() >= 30, s
        seen = ~np.isnan(scene.observations_px[..., 0])
        assert not seen.all(), "7-view tracks should be incomplete"
        assert sorted(scene.view_labels) == [f"F{i}" for i in range(1, 8)]


def test_generator_sampling_cap_covers_everything_seen():
    """Points are sampled uniformly on a cap; nothing visible may lie outside it."""
    for layout in LAYOUTS:
        for seed in range(3):
            rng = np.random.default_rng([8, seed])
            g = random_geometry(rng, layout, 100)
            dist = make_distortion(g, rng, 0.05) if seed else np.zeros(5)
            cams = build_cameras(g, layout)
            axis, half = visible_cap(g, cams, dist)
            X = sample_cap(g, axis, min(half + math.radians(25), math.pi), 40000, rng)
            ang = np.arccos(np.clip((X - np.asarray(g.centre_mm)) @ axis / g.radius_mm, -1, 1))
            for cam in cams:
                uv, front = cv2_project(cam, X, g, dist)
                seen = front & inside_frame(uv, g.image_size)
                assert seen.any()
                assert ang[seen].max() < half - math.radians(1), (layout, seed)


def test_generator_truth_recovered_by_triangulation():
    """Triangulating the observations with the true poses gives back the truth."""
    for layout in LAYOUTS:
        scene = random_scene(np.random.default_rng([9, LAYOUTS.index(layout)]), layout, 120, distortion=0.05)
        K, dist = scene.camera_matrix, scene.dist_coeffs
        seen = ~np.isnan(scene.observations_px[..., 0])
        # undistort by fixed-point iteration of the OpenCV model
        xd = (scene.observations_px - K[:2, 2]) / K[0, 0]
        xn = xd.copy()
        for _ in range(100):
            for k in range(scene.n_views):
                m = seen[k]
                moved = opencv_distort_normalized(xn[k][m], dist) - xn[k][m]
                xn[k][m] = xd[k][m] - moved
        X = np.empty((scene.n_points, 3))
        for p in range(scene.n_points):
            rows = []
            for k in np.flatnonzero(seen[:, p]):
                R, _ = cv2.Rodrigues(scene.rvecs[k])
                P = np.column_stack([R, scene.tvecs[k]])
                rows += [xn[k, p, 0] * P[2] - P[0], xn[k, p, 1] * P[2] - P[1]]
            _, _, vt = np.linalg.svd(np.asarray(rows))
            X[p] = vt[-1, :3] / vt[-1, 3]
        np.testing.assert_allclose(X, scene.points_mm, atol=1e-5)
        # algebraic sphere fit of the triangulated points
        A = np.column_stack([2 * X, np.ones(len(X))])
        sol = np.linalg.lstsq(A, (X ** 2).sum(1), rcond=None)[0]
        r_fit = math.sqrt(sol[3] + sol[:3] @ sol[:3])
        assert abs(r_fit - scene.radius_mm) < 1e-4
        assert abs(largest_chord_deg(X, r_fit) - scene.true_largest_chord_deg) < 1e-3


def test_generator_deterministic():
    a = random_scene(np.random.default_rng(123), "4 views", 80, noise_px=1.0, distortion=0.05)
    b = random_scene(np.random.default_rng(123), "4 views", 80, noise_px=1.0, distortion=0.05)
    c = random_scene(np.random.default_rng(124), "4 views", 80, noise_px=1.0, distortion=0.05)
    assert np.array_equal(a.observations_px, b.observations_px, equal_nan=True)
    assert np.array_equal(a.points_mm, b.points_mm)
    assert np.array_equal(a.dist_coeffs, b.dist_coeffs)
    assert a.view_labels == b.view_labels and a.geometry == b.geometry
    assert not np.array_equal(a.points_mm, c.points_mm)


def test_generator_geometry_ranges_and_conventions():
    seen_large_roll = False
    sizes = set()
    for seed in range(40):
        g = random_geometry(np.random.default_rng([4, seed]), "4 views", N_POINTS)
        assert 10 <= g.radius_mm <= 14 and 4 <= g.nodal_distance_mm <= 7
        assert 10 <= g.field_separation_deg <= 24 and 0.6 <= g.pupil_shift_mm <= 1.6
        assert -6 <= g.tilt_deg <= 6 and 25 <= g.fov_deg <= 45
        assert abs(g.focal_px - (g.image_size[0] / 2) / math.tan(math.radians(g.fov_deg) / 2)) < 1e-9
        sizes.add(g.image_size)
        rolls = np.mod(np.asarray(g.rolls_deg[:4]), 360.0)
        if np.any((rolls > 60) & (rolls < 300)):
            seen_large_roll = True
        cams = build_cameras(g, "4 views")
        C = np.asarray(g.centre_mm)
        for cam in cams:
            # projection centre at sqrt(nodal^2 + shift^2) from the globe centre
            assert abs(np.linalg.norm(cam.centre - C) - math.hypot(g.nodal_distance_mm, g.pupil_shift_mm)) < 1e-9
            # the fixation point projects onto the principal point
            uv, front = pinhole_project_gl(cam, cam.fixation[None], g)
            assert front.all()
            np.testing.assert_allclose(uv[0], g.principal_px, atol=1e-8)
        # the stereo baseline is 2 * shift, fields are separated by field_separation
        assert abs(np.linalg.norm(cams[0].centre - cams[1].centre) - 2 * g.pupil_shift_mm) < 1e-9
        d1 = (cams[0].fixation - C) / g.radius_mm
        d2 = (cams[2].fixation - C) / g.radius_mm
        assert abs(math.degrees(math.acos(np.clip(d1 @ d2, -1, 1))) - g.field_separation_deg) < 1e-6
    assert seen_large_roll and len(sizes) >= 3


def test_generator_image_y_axis_points_down():
    rng = np.random.default_rng(5)
    g = random_geometry(rng, "2 views", 50, roll_mode="none")
    cam = build_cameras(g, "2 views")[0]
    C = np.asarray(g.centre_mm)
    e2 = np.asarray(g.eye_frame[1])  # superior
    d = (cam.fixation - C) / g.radius_mm
    up = e2 - (e2 @ d) * d
    up /= np.linalg.norm(up)
    above = C + g.radius_mm * (d * math.cos(0.1) + up * math.sin(0.1))
    uv, _ = cv2_project(cam, above[None], g, np.zeros(5))
    cx, cy = g.principal_px
    assert uv[0, 1] < cy - 50, "a superior point must appear higher (smaller y) in the image"
    assert abs(uv[0, 0] - cx) < 0.1 * abs(uv[0, 1] - cy)


def test_generator_distortion_and_noise():
    for seed in range(5):
        rng = np.random.default_rng([6, seed])
        scene = random_scene(rng, "4 views", 200, noise_px=1.0, distortion=0.05)
        k1, k2, p1, p2, k3 = scene.dist_coeffs
        frac = corner_displacement_fraction(scene.geometry, scene.dist_coeffs)
        assert abs(frac.mean() - 0.05) < 1e-9 and frac.min() > 0.035 and frac.max() < 0.065, frac
        # tangential terms matter: the corners differ because of them
        radial_only = corner_displacement_fraction(scene.geometry, [k1, k2, 0, 0, k3])
        assert np.max(np.abs(frac - radial_only)) > 0.003
        assert math.hypot(p1, p2) > 0
        # noise: residuals against the clean projections have the stated sigma
        res = []
        for k, cam in enumerate(scene.cameras):
            uv, _ = cv2_project(cam, scene.points_mm, scene.geometry, scene.dist_coeffs)
            res.append(scene.observations_px[k] - uv)
        res = np.concatenate(res).ravel()
        assert abs(res.mean()) < 0.05 and 0.93 < res.std() < 1.07


def test_generator_views_shuffled_and_chord():
    for seed in range(5):
        scene = scene_clean(seed)
        assert scene.view_labels != ["F1L", "F1R", "F2L", "F2R"]
        assert sorted(scene.view_labels) == ["F1L", "F1R", "F2L", "F2R"]
        assert abs(largest_chord_deg(scene.points_mm, scene.radius_mm) - scene.true_largest_chord_deg) < 1e-12
        assert 20 < scene.true_largest_chord_deg < 120


def test_generator_csv_round_trip(tmp_path):
    scene = random_scene(np.random.default_rng(7), "7 views", 200)
    ids = write_correspondence_csv(scene, tmp_path / "c.csv", rng=np.random.default_rng(0))
    with open(tmp_path / "c.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0].keys()) == ["point_id", "image_id", "x", "y"]
    seen = ~np.isnan(scene.observations_px[..., 0])
    assert len(rows) == seen.sum()
    back = np.full_like(scene.observations_px, np.nan)
    for r in rows:
        back[ids.index(r["image_id"]), (int(r["point_id"]) - 1000) // 7] = (float(r["x"]), float(r["y"]))
    assert np.array_equal(back, scene.observations_px, equal_nan=True)


# =================================================== acceptance tests


# A. noise-free, no distortion, 4 views, >= 20 geometries, both methods
@pytest.mark.parametrize("method", ["persp", "persp-caba-ldu"])
@pytest.mark.parametrize("seed", SEEDS_A)
def test_A_noise_free_four_views(seed, method):
    scene = scene_clean(seed)
    kwargs = {"distortion_model": "auto"} if method == "persp-caba-ldu" else {}
    d = _solve(scene.observations_px, _centred(scene), method=method, **kwargs)
    err = _chord(d) - scene.true_largest_chord_deg
    rms = float(d["reprojection_rms_px"])
    problems = []
    if not rms <= 0.01:
        problems.append(f"reprojection RMS {rms:.4g} px > 0.01")
    if not abs(err) <= 0.05:
        problems.append(f"curvature error {err:+.4f} deg (|.| > 0.05)")
    if d["reliable"] is not True:
        problems.append(f"not reliable: {d['warnings']}")
    assert not problems, f"{method} seed {seed} [{_describe(scene)}]: " + "; ".join(problems)


# B. radial + tangential distortion (~5 % at the corners), self-calibrated
@pytest.mark.parametrize("seed", SEEDS_B)
def test_B_distortion_auto(seed):
    scene = scene_distorted(seed)
    d = _solve(scene.observations_px, _centred(scene), method="persp-caba-ldu", distortion_model="auto")
    err = _chord(d) - scene.true_largest_chord_deg
    assert abs(err) <= 0.1, (
        f"seed {seed} [{_describe(scene)} dist={np.round(scene.dist_coeffs, 5).tolist()}]: "
        f"curvature error {err:+.4f} deg, rms {d['reprojection_rms_px']:.4g} px, "
        f"warnings {d['warnings']}"
    )


# C. 1 px noise, 100 seeds: accuracy and calibrated uncertainty
def test_C_noise_one_pixel_accuracy_and_coverage():
    errs, sigmas, covered, failures = [], [], [], []
    for seed in range(N_RUNS_C):
        scene = random_scene(np.random.default_rng([33, seed]), "4 views", N_POINTS, noise_px=1.0)
        try:
            d = _solve(scene.observations_px, _centred(scene), method="persp-caba-ldu", distortion_model="auto")
        except Exception as exc:  # noqa: BLE001 - every run must produce a result
            failures.append(f"seed {seed}: {type(exc).__name__}: {exc}")
            continue
        err = _chord(d) - scene.true_largest_chord_deg
        sigma = float(d["curvature_sigma_deg"]["largest_chord"])
        errs.append(err)
        sigmas.append(sigma)
        covered.append(bool(np.isfinite(sigma) and abs(err) <= 1.96 * sigma))
    assert not failures, "runs raised:\n" + "\n".join(failures)
    errs = np.asarray(errs)
    sigmas = np.asarray(sigmas)
    mean_abs = float(np.mean(np.abs(errs)))
    coverage = float(np.mean(covered))
    summary = (
        f"mean |err| {mean_abs:.3f} deg, median |err| {np.median(np.abs(errs)):.3f}, "
        f"max |err| {np.max(np.abs(errs)):.3f}, mean err {np.mean(errs):+.3f}, "
        f"median sigma {np.median(sigmas):.3f}, coverage {coverage:.2f}, "
        f"rms(err/sigma) {np.sqrt(np.mean((errs / sigmas) ** 2)):.2f}"
    )
    assert mean_abs <= 1.0, summary
    assert 0.90 <= coverage <= 0.99, summary


# D. two views (one stereo pair) and seven views with incomplete tracks
@pytest.mark.parametrize("layout", ["2 views", "7 views"])
@pytest.mark.parametrize("seed", SEEDS_D)
def test_D_two_and_seven_views(seed, layout):
    scene = scene_clean(seed, layout, N_POINTS)
    d = _solve(scene.observations_px, _centred(scene), method="persp-caba-ldu", distortion_model="auto")
    err = _chord(d) - scene.true_largest_chord_deg
    assert abs(err) <= 0.05, (
        f"{layout} seed {seed} [{_describe(scene)}]: curvature error {err:+.4f} deg, "
        f"rms {d['reprojection_rms_px']:.4g} px, reliable {d['reliable']}, warnings {d['warnings']}"
    )


# E. calibration file: known distortion removed via Intrinsics.from_json
@pytest.mark.parametrize("seed", SEEDS_E)
def test_E_calibration_json(seed, tmp_path):
    _, Intrinsics = _api()
    scene = scene_calibration(seed)
    calib = tmp_path / "calib.json"
    write_calibration_json(scene, calib)
    intr = Intrinsics.from_json(calib, scene.image_size)
    d_cal = _solve(scene.observations_px, intr, method="persp-caba-ldu")
    clean = observe_without_distortion(scene)
    d_free = _solve(clean, _centred(scene), method="persp-caba-ldu", distortion_model="auto")
    diff = _chord(d_cal) - _chord(d_free)
    msg = (
        f"seed {seed} [{_describe(scene)}]: calibrated {_chord(d_cal):.4f}, distortion-free "
        f"{_chord(d_free):.4f}, truth {scene.true_largest_chord_deg:.4f}, "
        f"distortion_source {d_cal.get('distortion_source')!r}"
    )
    assert abs(diff) <= 0.05, msg
    assert d_cal["distortion_source"] == "calibration", msg


def _cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "retinalib.cli", *map(str, args)],
        capture_output=True, text=True, cwd=REPO, timeout=300,
    )


def test_E_cli_calibration(tmp_path):
    scene = scene_calibration(0)
    write_calibration_json(scene, tmp_path / "calib.json")
    write_correspondence_csv(scene, tmp_path / "corr.csv", rng=np.random.default_rng(1))
    w, h = scene.image_size
    p = _cli("curvature", tmp_path / "corr.csv", "--image-size", w, h, "--method", "persp-caba-ldu",
             "--calibration", tmp_path / "calib.json", "--out", tmp_path / "out")
    assert p.returncode == 0, f"exit {p.returncode}; stderr: {p.stderr[-2000:]}"
    d = json.loads((tmp_path / "out" / "result.json").read_text())
    err = _chord(d) - scene.true_largest_chord_deg
    assert d["distortion_source"] == "calibration"
    assert abs(err) <= 0.05, f"CLI calibrated error {err:+.4f} deg [{_describe(scene)}]"


# F. metric scale from a known baseline; no "mm" without one
@pytest.mark.parametrize("seed, pair", [(0, "stereo"), (1, "fields")])
def test_F_metric_baseline(seed, pair):
    from retinalib import MetricScale

    scene = scene_clean(seed)
    labels = scene.view_labels
    if pair == "stereo":
        i, j = labels.index("F2R"), labels.index("F2L")
    else:
        i, j = labels.index("F1L"), labels.index("F2R")
    baseline = scene.baseline_mm(i, j)
    d = _solve(scene.observations_px, _centred(scene), method="persp-caba-ldu",
               metric=MetricScale.baseline(baseline, (i, j)))
    assert "radius_mm" in d, sorted(d)
    rel = float(d["radius_mm"]) / scene.radius_mm - 1
    assert abs(rel) <= 0.01, (
        f"seed {seed} views {i},{j} baseline {baseline:.4f} mm: radius_mm {d['radius_mm']} vs "
        f"R {scene.radius_mm:.4f} ({rel:+.2%})"
    )


def test_F_no_mm_without_metric():
    scene = scene_clean(2)
    d = _solve(scene.observations_px, _centred(scene), method="persp-caba-ldu", distortion_model="auto")
    text = json.dumps(d)
    assert "radius_mm" not in d
    assert "mm" not in text, [k for k in d if "mm" in k or "mm" in json.dumps(d[k])]


def test_F_cli_metric_baseline(tmp_path):
    scene = scene_clean(3)
    ids = write_correspondence_csv(scene, tmp_path / "corr.csv", rng=np.random.default_rng(2))
    i, j = scene.view_index("F1L"), scene.view_index("F1R")
    w, h = scene.image_size
    p = _cli("curvature", tmp_path / "corr.csv", "--image-size", w, h, "--method", "persp-caba-ldu",
             "--focal-px", repr(scene.focal_px), "--baseline-mm", repr(scene.baseline_mm(i, j)),
             "--baseline-images", ids[i], ids[j], "--out", tmp_path / "out")
    assert p.returncode == 0, f"exit {p.returncode}; stderr: {p.stderr[-2000:]}"
    d = json.loads((tmp_path / "out" / "result.json").read_text())
    rel = float(d["radius_mm"]) / scene.radius_mm - 1
    assert abs(rel) <= 0.01, f"CLI radius_mm {d['radius_mm']} vs R {scene.radius_mm:.4f} ({rel:+.2%})"
    err = _chord(d) - scene.true_largest_chord_deg
    assert abs(err) <= 0.05, f"CLI curvature error {err:+.4f} deg"
