"""Benchmark: ABA, CABA and CABA-LDU(2) against pycolmap's bundle adjustment on the same observations.

Writes ``reports/benchmarks/bundle.json``: the median wall time of several runs of each
solver for 4 views x 300 / 3 000 / 30 000 points and 20 views x 3 000 points, and the
ratio of ours to pycolmap measured in the same run.

Scenes: perspective ETDRS-like views (40-degree cap, 1 px noise, the paper's lens
distortion), so every solver sees identical image points.

* ours: the affine bundle adjustment alone (``retinalib.curvature.affine.bundle.adjust``), started from
  the affine factorization, as in the pipeline; and the calibrated perspective
  persp-caba-ldu with LDU(2), the whole pipeline including its start from the data alone
  (``retinalib.curvature.perspective_route.reconstruct_curvature_perspective``).
* pycolmap: ``create_default_bundle_adjuster(...).solve()`` alone, SIMPLE_RADIAL camera
  shared by all views (focal length, principal point, one radial coefficient: the peer of
  LDU(2)), default options, started from the true poses rotated by 0.3 degrees and points
  moved by 0.05 mm; the reconstruction is rebuilt before each run, outside the timing.

Under load (#28): each row also times CABA-LDU(2), persp-caba-ldu and pycolmap again while a competing
process spins on one core (``while True: pass``, started before and killed after), and reports each one's
slowdown (loaded median over quiet median) and ours over pycolmap's. Our solvers set BLAS to one thread
themselves (:func:`retinalib.curvature.levenberg_marquardt.one_blas_thread`); at 4 x 3 000 CABA-LDU is also
timed under load without that limit (its undecorated function), which is what the environment alone gives.

Usage: ``python benchmarks/bundle.py [--repeats 5] [--quick]``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import sys
import time
from contextlib import contextmanager

import numpy as np

from retinalib._version import __version__
from retinalib.curvature.affine.bundle import BundleProblem, adjust
from retinalib.curvature.affine.factorization import factorize
from retinalib.curvature.affine_route import initial_quadric
from retinalib.geometry.distortion import PAPER_DISTORTION_K
from retinalib.io.files import write_json
from retinalib.synthetic.scene import SceneConfig, make_scene

SIZES = [(4, 300), (4, 3000), (4, 30000), (20, 3000)]


def scene_for(n_views: int, n_points: int, seed: int = 0):
    config = SceneConfig(arc_deg=40.0, n_points=n_points, n_fields=n_views // 2, noise_px=1.0,
                         distortion_k=PAPER_DISTORTION_K)
    return make_scene(config, seed)


@contextmanager
def competing_process():
    """A process that keeps one core busy for the duration of the block."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)  # let it start spinning
        yield
    finally:
        proc.kill()
        proc.wait()


def time_ours(scene, method: str, repeats: int, blas_limit: bool = True) -> dict:
    """Time the affine adjustment; ``blas_limit=False`` runs its solver loop without the BLAS limit it sets."""
    from retinalib.curvature.affine import bundle as affine_bundle

    solver = affine_bundle.levenberg_marquardt
    if not blas_limit:
        affine_bundle.levenberg_marquardt = solver.__wrapped__
    try:
        return _time_ours(scene, method, repeats)
    finally:
        affine_bundle.levenberg_marquardt = solver


def _time_ours(scene, method: str, repeats: int) -> dict:
    obs = scene.observations_px
    frame = scene.config.distortion_frame
    rec = factorize(obs)
    q0, g0 = initial_quadric(rec.points)
    times, last = [], None
    for _ in range(repeats):
        problem = BundleProblem(obs, frame, method, 2 if method == "caba-ldu" else None, 1.0,
                                quadric_origin=q0.origin, prior_scale=g0)
        t0 = time.perf_counter()
        last = adjust(problem, rec.cameras, rec.points, quadric=q0 if problem.use_prior else None)
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "times_s": times, "iterations": last.iterations,
            "converged": last.converged, "reprojection_rms_px": last.reprojection_rms_px}


def time_perspective(scene, repeats: int) -> dict:
    """persp-caba-ldu with LDU(2) (the peer of pycolmap's SIMPLE_RADIAL), start from the data included.

    The timed call is the whole perspective pipeline of the command line: essential matrices of
    every pair, PnP, the relief starts compared on a subset, the full adjustment, the curvature
    with its interval and the reliability checks. Its result is flagged unreliable
    (``"reliable": false`` in the row), rightly: LDU(2) cannot express the tangential part of
    the paper's k, and the residual-structure check sees the pattern it leaves (``auto``
    selects LDU(5) on these scenes and is reliable).
    """
    from retinalib.curvature.perspective.adjustment import Intrinsics
    from retinalib.curvature.perspective_route import reconstruct_curvature_perspective

    intr = Intrinsics.centred(scene.config.focal_px, scene.config.image_size_px)
    times, last = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        last = reconstruct_curvature_perspective(scene.observations_px, intr, "persp-caba-ldu", 2)
        times.append(time.perf_counter() - t0)
    adj = last.adjustment
    return {"median_s": statistics.median(times), "times_s": times, "iterations": adj.iterations,
            "converged": adj.converged, "reprojection_rms_px": adj.reprojection_rms_px, "reliable": last.reliable,
            "start": last.start["selected"], "start_included": True}


def _pycolmap_reconstruction(pycolmap, scene, rng):
    cfg = scene.config
    w, h = cfg.image_size_px
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_id(1, 2, cfg.focal_px, w, h)  # id 1, SIMPLE_RADIAL
    cam.params = [cfg.focal_px, (w - 1) / 2.0 + 0.5, (h - 1) / 2.0 + 0.5, 0.0]  # COLMAP: origin at pixel corner
    rec.add_camera_with_trivial_rig(cam)
    point_ids = []
    for p in scene.points_mm + rng.normal(0.0, 0.05, scene.points_mm.shape):
        point_ids.append(rec.add_point3D(p, pycolmap.Track()))
    for i, c in enumerate(scene.cameras):
        axis = rng.normal(size=3)
        angle = np.radians(0.3)
        k = axis / np.linalg.norm(axis)
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        perturb = np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx
        rot = perturb @ c.rotation
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(rot), -rot @ c.center_mm)
        keypoints = scene.observations_px[i] + 0.5
        image = pycolmap.Image(name=f"view{i}", keypoints=keypoints, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pose)
        for j, pid in enumerate(point_ids):
            rec.add_observation(pid, pycolmap.TrackElement(i + 1, j))
    return rec


def time_pycolmap(scene, repeats: int) -> dict:
    try:
        import pycolmap
    except ImportError:  # benchmark-only dependency
        return {"error": "pycolmap not installed"}
    rng = np.random.default_rng(1)
    times, errors = [], []
    for _ in range(repeats):
        rec = _pycolmap_reconstruction(pycolmap, scene, rng)
        options = pycolmap.BundleAdjustmentOptions()
        options.print_summary = False
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in rec.reg_image_ids():
            config.add_image(image_id)
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        adjuster = pycolmap.create_default_bundle_adjuster(options, config, rec)
        t0 = time.perf_counter()
        adjuster.solve()
        times.append(time.perf_counter() - t0)
        rec.update_point_3d_errors()
        errors.append(rec.compute_mean_reprojection_error())
    return {"median_s": statistics.median(times), "times_s": times, "mean_reprojection_error_px": errors[-1],
            "version": pycolmap.__version__}


def under_load(scene, row: dict, repeats: int, with_unlimited: bool) -> dict:
    """Time CABA-LDU(2), persp-caba-ldu and pycolmap with a competing process; their slowdowns against ``row``."""
    with competing_process():
        loaded = {"caba-ldu": time_ours(scene, "caba-ldu", repeats), "persp-caba-ldu": time_perspective(scene, repeats),
                  "pycolmap": time_pycolmap(scene, repeats)}
        if with_unlimited:
            loaded["caba-ldu without the BLAS limit"] = time_ours(scene, "caba-ldu", repeats, blas_limit=False)
    out = {"competitor": "one process spinning on one core", **loaded}
    for name in loaded:
        quiet = row.get("caba-ldu" if name.startswith("caba-ldu") else name, {})
        if "median_s" in quiet and "median_s" in loaded[name]:
            out[f"slowdown_{name}"] = loaded[name]["median_s"] / quiet["median_s"]
    if "slowdown_pycolmap" in out:
        for name in ("caba-ldu", "persp-caba-ldu", "caba-ldu without the BLAS limit"):
            if f"slowdown_{name}" in out:
                out[f"slowdown_{name}_over_pycolmap's"] = out[f"slowdown_{name}"] / out["slowdown_pycolmap"]
    return out


def run(repeats: int, sizes) -> dict:
    rows = []
    for n_views, n_points in sizes:
        scene = scene_for(n_views, n_points)
        row = {"n_views": n_views, "n_points": n_points}
        for method in ("aba", "caba", "caba-ldu"):
            row[method] = time_ours(scene, method, repeats)
        row["persp-caba-ldu"] = time_perspective(scene, repeats)
        row["pycolmap"] = time_pycolmap(scene, repeats)
        if "median_s" in row["pycolmap"]:
            row["ratio_caba_ldu_to_pycolmap"] = row["caba-ldu"]["median_s"] / row["pycolmap"]["median_s"]
            row["ratio_persp_caba_ldu_to_pycolmap"] = row["persp-caba-ldu"]["median_s"] / row["pycolmap"]["median_s"]
        row["under_load"] = under_load(scene, row, repeats, with_unlimited=(n_views, n_points) == (4, 3000))
        rows.append(row)
        load = row["under_load"]
        print(f"{n_views:3d} x {n_points:6d}: " + ", ".join(
            f"{m} {row[m]['median_s'] * 1e3:8.1f} ms" for m in ("aba", "caba", "caba-ldu", "persp-caba-ldu", "pycolmap")
            if "median_s" in row[m]) + (f"  ratio LDU/pycolmap {row.get('ratio_caba_ldu_to_pycolmap', float('nan')):.2f}"
                                          f", persp LDU/pycolmap {row.get('ratio_persp_caba_ldu_to_pycolmap', float('nan')):.2f}")
            + "; under load x" + ", x".join(f"{load[k]:.2f} {k[9:]}" for k in load if k.startswith("slowdown_")
                                            and not k.endswith("'s")),
            flush=True)
    return {"benchmark": "bundle adjustment", "retinalib_version": __version__, "repeats": repeats,
            "python": sys.version.split()[0], "machine": platform.machine(), "processor": platform.processor(),
            "numpy": np.__version__, "rows": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="only the two smallest sizes, 3 repeats")
    parser.add_argument("--out", default="reports/benchmarks/bundle.json")
    args = parser.parse_args(argv)
    sizes = SIZES[:2] if args.quick else SIZES
    result = run(3 if args.quick else args.repeats, sizes)
    print(f"wrote {write_json(args.out, result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
