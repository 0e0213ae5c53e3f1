"""Benchmark: our dense stereo against OpenCV StereoBM / StereoSGBM on Middlebury Motorcycle.

Writes ``reports/benchmarks/stereo.json``: for each matcher the median wall time of several
runs on ``skimage.data.stereo_motorcycle()`` (741 x 500, 64 disparities), its ratio to SGBM
(SGBM is timed right before each run; the median of the runs' ratios), and the Middlebury metrics (missing disparities as bad, and after
the usual background fill).

OpenCV parameters (stated): StereoBM block 15; StereoSGBM 3-way, block 5, P1 = 8 * 5^2,
P2 = 32 * 5^2, disp12MaxDiff 1, preFilterCap 63, uniqueness 10, speckle window 100 / range 32.
Ours: NCC window 7, occlusion cost 0.4 (faithful) or NCC window 5, P1 0.1 / P2 0.4 with 8 (or 4)
paths (improved, P2 lowered across intensity edges; costs quantised to int16; left-right check
within 1 px, or exact in ``improved_strict_lr``), affine refinement window 9 with 2 Gauss-Newton
steps (uniform window in faithful, Gaussian sigma 9/4 in improved). ``stages_s`` gives the
median time of each stage, ``stage_ratio_to_sgbm`` its median ratio to SGBM timed right before.

Usage: ``python benchmarks/stereo.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import cv2
import numpy as np

from retinalib._version import __version__
from retinalib.dense.matching import compute_disparity
from retinalib.dense.options import StereoOptions
from retinalib.evaluation.metrics import middlebury_metrics
from retinalib.io.files import write_json


def _opencv(matcher, gl, gr):
    d = matcher.compute(gl, gr).astype(np.float32) / 16.0
    d[d < 0] = np.inf
    return d


def run(repeats: int) -> dict:
    from skimage.data import stereo_motorcycle

    left, right, gt = stereo_motorcycle()
    gl, gr = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (left, right))
    bm = cv2.StereoBM_create(64, 15)
    sgbm = cv2.StereoSGBM_create(0, 64, 5, 8 * 25, 32 * 25, 1, 63, 10, 100, 32, cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    faithful, improved = StereoOptions.faithful(max_disparity=64), StereoOptions.improved(max_disparity=64)
    matchers = {
        "opencv_bm": lambda: _opencv(bm, gl, gr),
        "opencv_sgbm_3way": lambda: _opencv(sgbm, gl, gr),
        "faithful_integer": lambda: compute_disparity(left, right, faithful.replace(subpixel=False)).disparity,
        "faithful": lambda: compute_disparity(left, right, faithful).disparity,
        "improved_integer": lambda: compute_disparity(left, right, improved.replace(subpixel=False)).disparity,
        "improved": lambda: compute_disparity(left, right, improved).disparity,
        "improved_4_paths": lambda: compute_disparity(left, right, improved.replace(directions=4)).disparity,
        "improved_strict_lr": lambda: compute_disparity(left, right, improved.replace(lr_tolerance=0)).disparity,
    }
    rows = {}
    for name, fn in matchers.items():
        fn()  # warm-up: numba compilation, caches
        times, sgbm_times, disp = [], [], None
        for _ in range(repeats):
            # SGBM is timed right before each run: the ratio of the pair is robust to the machine's drift
            t0 = time.perf_counter()
            matchers["opencv_sgbm_3way"]()
            t1 = time.perf_counter()
            disp = fn()
            times.append(time.perf_counter() - t1)
            sgbm_times.append(t1 - t0)
        rows[name] = {"median_s": statistics.median(times), "times_s": times, "sgbm_times_s": sgbm_times,
                      "ratio_to_sgbm": statistics.median(t / s for t, s in zip(times, sgbm_times, strict=True)),
                      "metrics": middlebury_metrics(disp, gt)}
        m = rows[name]["metrics"]
        print(f"{name:18s} {rows[name]['median_s'] * 1e3:8.1f} ms  {rows[name]['ratio_to_sgbm']:5.1f} x SGBM  density "
              f"{m['density']:.3f}  filled bad-2 {m['filled']['bad_2']:5.2f} %  bad-0.5 {m['filled']['bad_0.5']:5.2f} %  "
              f"avgerr {m['filled']['avgerr']:.2f}", flush=True)
    stages, stage_ratios = _stage_times(left, right, repeats, matchers["opencv_sgbm_3way"])
    return {"benchmark": "dense stereo, Middlebury Motorcycle (skimage)", "retinalib_version": __version__,
            "repeats": repeats, "image_size": list(gl.shape[::-1]), "max_disparity": 64,
            "opencv": cv2.__version__, "opencv_threads": cv2.getNumThreads(), "matchers": rows,
            "stages_s": stages, "stage_ratio_to_sgbm": stage_ratios}


def _stage_times(left, right, repeats: int, sgbm) -> tuple[dict, dict]:
    """Median time of each stage of our matcher (where the time goes), and its median ratio to SGBM.

    SGBM is timed right before each run of a stage, as for the matchers. The two integer
    stages are what the modes run before the sub-pixel step: ``integer_stage (improved)`` is
    NCC window 5 quantised to int16, 8-path SGM, winner-take-all and the left-right check
    (fused into the second half of the two SGM sweeps); ``integer_stage (faithful)`` is NCC window 7 and
    the scan-line DP. ``sgm_8_paths`` is the public float32 :func:`sgm_aggregate`.
    """
    from retinalib.dense import correlation, matching, refine, sgm

    gl, gr = correlation.check_pair(left, right, 64)
    cost, _ = correlation.ncc_cost_volume(gl, gr, 64, matching.CORRELATION_WINDOW["improved"])
    cost_q, _ = correlation._ncc_volume(gl, gr, 64, matching.CORRELATION_WINDOW["improved"], sgm.COST_SCALE)
    imp = StereoOptions.improved(max_disparity=64)
    edge = imp.p2_edge_grey
    guided = {"guide": gl, "edge_scale": edge}  # as the improved mode aggregates
    p1_q, p2_q = imp.p1 * sgm.COST_SCALE, imp.p2 * sgm.COST_SCALE
    agg = sgm.sgm_aggregate(cost, **guided)
    disp = sgm.left_right_check(agg, np.argmin(agg, axis=2).astype(np.int32))
    start = refine.parabola_subpixel(agg, disp)
    stages = {
        "ncc_cost_volume (window 5)": lambda: correlation.ncc_cost_volume(gl, gr, 64, 5),
        "ncc_cost_volume (window 7, faithful)": lambda: correlation.ncc_cost_volume(gl, gr, 64, 7),
        "ncc_int16 (window 5, improved)": lambda: correlation._ncc_volume(gl, gr, 64, 5, sgm.COST_SCALE),
        "dp_scanlines (faithful)": lambda: matching.dp_disparity(cost),
        "sgm_8_paths (improved)": lambda: sgm.sgm_aggregate(cost, **guided),
        "sgm_4_paths": lambda: sgm.sgm_aggregate(cost, directions=4, **guided),
        "sgm_8_paths_wta_lr (improved, int16)": lambda: sgm._sgm(cost_q, p1_q, p2_q, 8, gl, edge, 1),
        "sgm_4_paths_wta_lr (int16)": lambda: sgm._sgm(cost_q, p1_q, p2_q, 4, gl, edge, 1),
        "left_right_check": lambda: sgm.left_right_check(agg, disp),
        "integer_stage (improved)": lambda: sgm._sgm_disparity(gl, gr, 64, imp.window, imp.p1, imp.p2,
                                                                    imp.directions, edge, imp.lr_tolerance),
        "integer_stage (faithful)": lambda: matching.dp_disparity(correlation.ncc_cost_volume(gl, gr, 64, 7)[0]),
        "parabola": lambda: refine.parabola_subpixel(agg, disp),
        "affine_refinement_9px_2_steps (gaussian)": lambda: refine.refine_affine(gl, gr, start, 9, weight_sigma_px=2.25),
    }
    out, ratios = {}, {}
    for name, fn in stages.items():
        fn()
        times, sgbm_times = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            sgbm()
            t1 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t1)
            sgbm_times.append(t1 - t0)
        out[name] = statistics.median(times)
        ratios[name] = statistics.median(t / s for t, s in zip(times, sgbm_times, strict=True))
        print(f"  stage {name:40s} {out[name] * 1e3:7.1f} ms  {ratios[name]:5.2f} x SGBM", flush=True)
    return out, ratios


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default="reports/benchmarks/stereo.json")
    args = parser.parse_args(argv)
    result = run(args.repeats)
    print(f"wrote {write_json(args.out, result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
