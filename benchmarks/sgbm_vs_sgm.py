"""Benchmark: our int16 SGM integer stage against OpenCV StereoSGBM as the integer stage of the same pipeline.

Question: does the improved mode's hand-written integer stage (NCC window 5 quantised to int16,
8-path SGM with P2 lowered across intensity edges, winner-take-all, left-right check within 1 px;
:func:`retinalib.dense.matching._sgm_disparity`) buy anything over ``cv2.StereoSGBM`` once both
feed the same sub-pixel step (:func:`retinalib.dense.refine.refine_affine`, Gaussian window 9,
2 Gauss-Newton steps) and the same speckle filter (100 px / 2 px)?

Variants (all run through the unchanged :func:`retinalib.dense.matching.compute_disparity` with
``StereoOptions.improved(max_disparity=D)``; nothing in the library is edited):

* ``ours_sgm``: the pipeline as it is (integer SGM, parabola on the aggregated cost, refinement).
* ``ours_sgm_no_parabola``: the same, refinement started from the integer disparity (ablation: the
  SGBM variants with an integer start have no aggregated cost to fit a parabola to).
* ``sgbm_<mode>_int``: ``matching.integer_disparity`` monkeypatched to return SGBM's disparity rounded
  to the nearest integer (``(raw + 8) >> 4`` of the x16 fixed point; SGBM's invalid -16 becomes our
  -1), ``matching.parabola_subpixel`` patched to pass that integer start on unchanged (NaN invalid).
* ``sgbm_<mode>_sub16``: the same SGBM run, but the refinement starts from SGBM's own 1/16 px
  parabola (``raw / 16``): the analogue of our parabola on the aggregated cost.
* ``sgbm_<mode>_pad_sub16`` (HH and 3WAY): as ``_sub16`` with both images padded by D replicated
  columns on the left before SGBM and the result cropped: SGBM otherwise leaves its first D
  columns unmatched, which ours matches.

SGBM parameters (stated in the JSON): ``minDisparity 0``, ``numDisparities D`` (the same range
[0, D) as ours), ``blockSize 5`` (our NCC window), ``P1 = 8 * cn * 5^2 = 200`` and
``P2 = 32 * cn * 5^2 = 800`` (cn = 1: grey input, as ours matches grey), ``disp12MaxDiff 1`` (our
``lr_tolerance``), ``uniquenessRatio 0`` (our winner-take-all has no uniqueness test),
``speckleWindowSize 0`` (our pipeline runs its own speckle filter after the refinement, on both),
``preFilterCap 63`` (OpenCV's sample value). Modes: ``MODE_HH`` (8 paths, as ours), ``MODE_SGBM``
(OpenCV's default, 5 paths in one pass), ``MODE_HH4`` (4 paths) and ``MODE_SGBM_3WAY`` (the mode the
project's ``benchmarks/stereo.py`` compares with). SGBM gets the grey image rounded to uint8.

Scenes: Middlebury Motorcycle (``skimage.data.stereo_motorcycle()``, 741 x 500, D = 64, as
``benchmarks/stereo.py``); the 8 exact slanted planes of notebook 05 (``subpixel_plane_rows``'s
draws from ``default_rng(0)``: d0 in 8-20 px, slopes +-0.08, grey noise 0/1/2, 240 x 200, D = 32;
their metrics pooled over the 8 maps, their time the sum over the 8); the textured depth step of
the tests (``depth_step_pair(default_rng(4))``, 160 x 120, D = 32).

Metrics: :func:`retinalib.evaluation.metrics.middlebury_metrics` (bad-t with missing counted as bad, avgerr and
rms over the pixels with an estimate, density; "filled" after the background fill) of the integer
stage alone (as it leaves the stage: no speckle filter) and of the final map; on the whole frame and
on the ``interior`` (columns x >= D, where SGBM computes at all: it leaves its first D columns
invalid). ``paired``: ours and each SGBM variant on the pixels both matched. Time: median of
``--repeats`` runs after one warm-up run (numba compilation), variants interleaved run by run, of
the integer stage (grey float32 in, integer disparity out; SGBM's includes the uint8 conversion)
and of the whole ``compute_disparity``. ``motorcycle_operating_points``: SGBM (padded) over its
``uniquenessRatio``, to compare with ours at the same density (metrics only).

Usage: ``python benchmarks/sgbm_vs_sgm.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from pathlib import Path

import cv2
import numba
import numpy as np

from retinalib._version import __version__
from retinalib.io.files import atomic_write_text, write_json
from retinalib.evaluation.metrics import middlebury_metrics
from retinalib.dense import matching
from retinalib.dense.options import StereoOptions
from retinalib.synthetic.stereo import depth_step_pair, slanted_plane_pair

SGBM_MODES = {"hh_8paths": cv2.STEREO_SGBM_MODE_HH, "sgbm_5paths": cv2.STEREO_SGBM_MODE_SGBM,
              "hh4_4paths": cv2.STEREO_SGBM_MODE_HH4, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY}
PRE_FILTER_CAP = 63
#: Modes also run with the images padded on the left (``_pad_sub16``): SGBM then matches the first D columns too.
PADDED_MODES = ("hh_8paths", "3way")


def sgbm_params(opt: StereoOptions, mode_name: str) -> dict:
    """OpenCV StereoSGBM settings matching ``opt`` (see the module docstring)."""
    bs, cn = opt.window, 1
    return {"minDisparity": 0, "numDisparities": opt.max_disparity, "blockSize": bs, "P1": 8 * cn * bs * bs,
            "P2": 32 * cn * bs * bs, "disp12MaxDiff": opt.lr_tolerance, "preFilterCap": PRE_FILTER_CAP,
            "uniquenessRatio": 0, "speckleWindowSize": 0, "speckleRange": 0, "mode": SGBM_MODES[mode_name]}


def _u8(grey: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8)


def sgbm_integer(sgbm, gl, gr, max_disparity: int, pad: bool = False):
    """SGBM's disparity in our convention: (int32 nearest integer, -1 invalid; float64 raw / 16, NaN invalid).

    SGBM leaves the first ``numDisparities`` columns invalid; with ``pad`` both images get that many
    replicated columns on the left first (cropped after), so that every column is matched, as ours is.
    """
    ul, ur = _u8(gl), _u8(gr)
    if pad:
        ul, ur = (cv2.copyMakeBorder(u, 0, 0, max_disparity, 0, cv2.BORDER_REPLICATE) for u in (ul, ur))
    raw = sgbm.compute(ul, ur)  # int16, x16 fixed point; invalid = (minDisparity - 1) * 16 = -16
    if pad:
        raw = raw[:, max_disparity:]
    valid = raw >= 0
    disp = np.where(valid, np.minimum((raw.astype(np.int32) + 8) >> 4, max_disparity - 1), -1).astype(np.int32)
    sub = np.where(valid, raw.astype(np.float64) / 16.0, np.nan)
    return disp, sub


@contextlib.contextmanager
def patched(integer=None, parabola=None):
    """Swap ``matching.integer_disparity`` / ``matching.parabola_subpixel`` (the names compute_disparity calls)."""
    saved = matching.integer_disparity, matching.parabola_subpixel
    try:
        if integer is not None:
            matching.integer_disparity = integer
        if parabola is not None:
            matching.parabola_subpixel = parabola
        yield
    finally:
        matching.integer_disparity, matching.parabola_subpixel = saved


def _integer_start(cost, disp):
    return np.where(disp >= 0, disp, np.nan).astype(np.float64)


def sgbm_pipeline(sgbm, start: str, pad: bool = False):
    """``compute_disparity`` with SGBM as the integer stage; refinement from its integer or its 1/16 px start."""
    state = {}

    def integer(left, right, opt):
        disp, sub = sgbm_integer(sgbm, left, right, opt.max_disparity, pad)
        state["sub"] = sub
        return disp, None, None  # compute_disparity hands the cost only to parabola_subpixel, patched too

    def parabola(cost, disp):
        return _integer_start(cost, disp) if start == "int" else state.pop("sub")

    def run(left, right, opt):
        with patched(integer, parabola):
            return matching.compute_disparity(left, right, opt).disparity
    return run


def ours_pipeline(parabola: bool):
    def run(left, right, opt):
        if parabola:
            return matching.compute_disparity(left, right, opt).disparity
        with patched(parabola=_integer_start):
            return matching.compute_disparity(left, right, opt).disparity
    return run


def variants(opt: StereoOptions) -> dict:
    """name -> (integer stage fn(gl, gr) -> int disparity, pipeline fn(left, right) -> float disparity, params)."""
    out = {"ours_sgm": (lambda gl, gr: matching.integer_disparity(gl, gr, opt)[0],
                        lambda l, r: ours_pipeline(True)(l, r, opt), None),
           "ours_sgm_no_parabola": (lambda gl, gr: matching.integer_disparity(gl, gr, opt)[0],
                                    lambda l, r: ours_pipeline(False)(l, r, opt), None)}
    for mode in SGBM_MODES:
        params = sgbm_params(opt, mode)
        sgbm = cv2.StereoSGBM_create(**params)
        starts = [("int", False), ("sub16", False)] + ([("pad_sub16", True)] if mode in PADDED_MODES else [])
        for label, pad in starts:
            start = "int" if label == "int" else "sub16"
            out[f"sgbm_{mode}_{label}"] = (
                lambda gl, gr, s=sgbm, p=pad: sgbm_integer(s, gl, gr, opt.max_disparity, p)[0],
                lambda l, r, s=sgbm, st=start, p=pad: sgbm_pipeline(s, st, p)(l, r, opt),
                {k: v for k, v in params.items() if k != "mode"} | {"mode": f"MODE_{_mode_label(mode)}",
                                                                   "left_padding_columns": opt.max_disparity if pad
                                                                   else 0})
    return out


def _mode_label(mode: str) -> str:
    return {"hh_8paths": "HH", "sgbm_5paths": "SGBM", "hh4_4paths": "HH4", "3way": "SGBM_3WAY"}[mode]


def scenes() -> dict:
    """name -> (list of (left, right, truth), max_disparity)."""
    from skimage.data import stereo_motorcycle

    left, right, gt = stereo_motorcycle()
    rng = np.random.default_rng(0)  # as notebook 05's subpixel_plane_rows (SEED 0, 8 planes, noise 0/1/2)
    planes = []
    for i in range(8):
        slope_x, slope_y = rng.uniform(-0.08, 0.08, 2)
        planes.append(slanted_plane_pair(rng, d0=rng.uniform(8, 20), slope_x=slope_x, slope_y=slope_y,
                                         noise=float((0.0, 1.0, 2.0)[i % 3])))
    return {"motorcycle": ([(left, right, gt)], 64), "slanted_planes_x8": (planes, 32),
            "depth_step": ([depth_step_pair(np.random.default_rng(4))], 32)}


def _interior(truth: np.ndarray, max_disparity: int) -> np.ndarray:
    t = np.array(truth, float)
    t[:, :max_disparity] = np.nan
    return t


def _pooled(maps, truths):
    return np.vstack(maps), np.vstack([np.asarray(t, float) for t in truths])


def _metrics(maps, truths, max_disparity):
    d, t = _pooled(maps, truths)
    ti = np.vstack([_interior(x, max_disparity) for x in truths])
    return {"full": middlebury_metrics(d, t), "interior": middlebury_metrics(d, ti)}


def _paired(ours, theirs, truths):
    d0, t = _pooled(ours, truths)
    d1, _ = _pooled(theirs, truths)
    common = np.isfinite(d0) & np.isfinite(d1) & np.isfinite(t) & (t > 0)
    row = {"n_common": int(common.sum()), "share_of_truth": float(common.sum() / (np.isfinite(t) & (t > 0)).sum())}
    for name, d in (("ours", d0), ("sgbm", d1)):
        e = np.abs(d[common] - t[common])
        row |= {f"{name}_bad_0.5": float(100 * np.mean(e > 0.5)), f"{name}_bad_1": float(100 * np.mean(e > 1)),
                f"{name}_bad_2": float(100 * np.mean(e > 2)), f"{name}_avgerr": float(e.mean()),
                f"{name}_rms": float(np.sqrt(np.mean(e ** 2)))}
    return row


def run_scene(pairs, max_disparity: int, repeats: int) -> dict:
    opt = StereoOptions.improved(max_disparity=max_disparity)
    greys = [(matching.to_grey(l, "left"), matching.to_grey(r, "right")) for l, r, _ in pairs]
    truths = [t for _, _, t in pairs]
    vs = variants(opt)
    results, t_int, t_all = {}, {n: [] for n in vs}, {n: [] for n in vs}
    for name, (integer, pipeline, _) in vs.items():  # warm-up (numba compilation) and the maps measured
        ints = [integer(gl, gr) for gl, gr in greys]
        finals = [pipeline(l, r) for l, r, _ in pairs]
        results[name] = {"int": [np.where(d >= 0, d, np.inf).astype(np.float32) for d in ints], "final": finals}
    for _ in range(repeats):  # interleaved: drift of the machine hits every variant alike
        for name, (integer, pipeline, _) in vs.items():
            t0 = time.perf_counter()
            for gl, gr in greys:
                integer(gl, gr)
            t1 = time.perf_counter()
            for l, r, _ in pairs:
                pipeline(l, r)
            t2 = time.perf_counter()
            t_int[name].append(t1 - t0)
            t_all[name].append(t2 - t1)
    rows = {}
    for name, (_, _, params) in vs.items():
        rows[name] = {"sgbm_params": params,
                      "integer_stage": {"metrics": _metrics(results[name]["int"], truths, max_disparity),
                                        "median_s": statistics.median(t_int[name]), "times_s": t_int[name]},
                      "pipeline": {"metrics": _metrics(results[name]["final"], truths, max_disparity),
                                   "median_s": statistics.median(t_all[name]), "times_s": t_all[name]}}
        if name != "ours_sgm":
            rows[name]["paired_final_vs_ours_sgm"] = _paired(results["ours_sgm"]["final"], results[name]["final"],
                                                             truths)
        m, mi = rows[name]["pipeline"]["metrics"]["full"], rows[name]["integer_stage"]["metrics"]["full"]
        print(f"  {name:24s} int {rows[name]['integer_stage']['median_s'] * 1e3:7.1f} ms dens {mi['density']:.3f} "
              f"bad-1 {mi['as_bad']['bad_1']:5.2f} | all {rows[name]['pipeline']['median_s'] * 1e3:7.1f} ms "
              f"dens {m['density']:.3f} bad-1 {m['as_bad']['bad_1']:5.2f} bad-2 {m['as_bad']['bad_2']:5.2f} "
              f"avgerr {m['as_bad']['avgerr']:.3f}", flush=True)
    return {"max_disparity": max_disparity, "n_pairs": len(pairs), "image_size": list(greys[0][0].shape[::-1]),
            "options": opt.as_dict(), "variants": rows}


def operating_points(uniqueness=(0, 10, 20, 30, 40, 50, 60)) -> dict:
    """Motorcycle: SGBM (padded, 1/16 start) over ``uniquenessRatio``, to compare with ours at the same density.

    Ours has no uniqueness test, so the main table runs SGBM with 0; its left-right check keeps
    more matches than ours does, and avgerr / rms / bad-t trade against density. The ratio that
    brings SGBM's density down to ours gives the comparison at equal density (metrics only).
    """
    from skimage.data import stereo_motorcycle

    left, right, gt = stereo_motorcycle()
    opt = StereoOptions.improved(max_disparity=64)
    rows = {"ours_sgm": middlebury_metrics(matching.compute_disparity(left, right, opt).disparity, gt)}
    for mode in PADDED_MODES:
        for u in uniqueness:
            sgbm = cv2.StereoSGBM_create(**(sgbm_params(opt, mode) | {"uniquenessRatio": u}))
            rows[f"sgbm_{mode}_pad_sub16_uniqueness_{u}"] = middlebury_metrics(
                sgbm_pipeline(sgbm, "sub16", pad=True)(left, right, opt), gt)
    return rows


def markdown(result: dict) -> str:
    lines = [f"# Integer stage: our int16 SGM vs OpenCV StereoSGBM, same refinement (retinalib {result['retinalib_version']})",
             "", f"OpenCV {result['opencv']} ({result['opencv_threads']} threads), numba {result['numba']} "
             f"({result['numba_threads']} threads), {result['cpu_count']} CPUs (1-min load average "
             f"{result['load_average_at_start'][0]:.2f} at the start, {result['load_average_at_end'][0]:.2f} at the end); median of {result['repeats']} runs "
             "after one warm-up. bad-t in %, missing counted as bad; avgerr / rms in px over the pixels with an "
             "estimate; density = share of the ground-truth pixels with an estimate. \"int\": the integer stage as it "
             "leaves it; \"final\": after parabola/start, affine refinement and speckle filter.", "",
             "SGBM: " + ", ".join(f"{k} {v}" for k, v in result["sgbm_common_params"].items())
             + "; modes HH (8 paths), SGBM (5 paths), HH4 (4 paths), SGBM_3WAY. `_int`: refinement starts from SGBM's "
             "rounded integer; `_sub16`: from SGBM's own 1/16 px parabola; `_pad_sub16`: images padded by D "
             "replicated columns on the left before SGBM (cropped after), so that SGBM matches its first D columns.", "",
             "## Whole frame", "",
             "| scene | variant | int dens | int bad-1 | int bad-2 | int avgerr | int ms | final dens | bad-0.5 | bad-1 "
             "| bad-2 | avgerr | rms | filled bad-2 | pipeline ms |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for scene, s in result["scenes"].items():
        for name, v in s["variants"].items():
            mi, m = v["integer_stage"]["metrics"]["full"], v["pipeline"]["metrics"]["full"]
            lines.append(f"| {scene} | {name} | {mi['density']:.3f} | {mi['as_bad']['bad_1']:.2f} | "
                         f"{mi['as_bad']['bad_2']:.2f} | {mi['as_bad']['avgerr']:.3f} | "
                         f"{v['integer_stage']['median_s'] * 1e3:.1f} | {m['density']:.3f} | "
                         f"{m['as_bad']['bad_0.5']:.2f} | {m['as_bad']['bad_1']:.2f} | {m['as_bad']['bad_2']:.2f} | "
                         f"{m['as_bad']['avgerr']:.3f} | {m['as_bad']['rms']:.3f} | {m['filled']['bad_2']:.2f} | "
                         f"{v['pipeline']['median_s'] * 1e3:.1f} |")
    lines += ["", "## Interior (x >= max disparity, where SGBM computes) and paired (pixels both matched), final maps",
              "", "| scene | variant | dens | bad-0.5 | bad-1 | bad-2 | avgerr | common share | ours bad-1 / avgerr "
              "| this bad-1 / avgerr |", "|---|---|---|---|---|---|---|---|---|---|"]
    for scene, s in result["scenes"].items():
        for name, v in s["variants"].items():
            m = v["pipeline"]["metrics"]["interior"]
            p = v.get("paired_final_vs_ours_sgm")
            pair = (f"{p['share_of_truth']:.3f} | {p['ours_bad_1']:.2f} / {p['ours_avgerr']:.3f} | "
                    f"{p['sgbm_bad_1']:.2f} / {p['sgbm_avgerr']:.3f}") if p else "- | - | -"
            lines.append(f"| {scene} | {name} | {m['density']:.3f} | {m['as_bad']['bad_0.5']:.2f} | "
                         f"{m['as_bad']['bad_1']:.2f} | {m['as_bad']['bad_2']:.2f} | {m['as_bad']['avgerr']:.3f} | "
                         f"{pair} |")
    lines += ["", "## Motorcycle at equal density: SGBM (padded, 1/16 px start) over uniquenessRatio, final maps", "",
              "| variant | dens | bad-0.5 | bad-1 | bad-2 | avgerr | rms | filled bad-0.5 | filled bad-2 |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, m in result["motorcycle_operating_points"].items():
        a, f = m["as_bad"], m["filled"]
        lines.append(f"| {name} | {m['density']:.3f} | {a['bad_0.5']:.2f} | {a['bad_1']:.2f} | {a['bad_2']:.2f} | "
                     f"{a['avgerr']:.3f} | {a['rms']:.3f} | {f['bad_0.5']:.2f} | {f['bad_2']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default="reports/benchmarks/sgbm_vs_sgm.json")
    args = parser.parse_args(argv)
    if args.repeats < 3:
        parser.error("--repeats must be at least 3")
    import os

    result = {"benchmark": "integer stage: int16 SGM vs cv2.StereoSGBM under the same refinement",
              "retinalib_version": __version__, "repeats": args.repeats, "opencv": cv2.__version__,
              "opencv_threads": cv2.getNumThreads(), "numba": numba.__version__,
              "numba_threads": numba.get_num_threads(), "cpu_count": os.cpu_count(),
              "load_average_at_start": list(os.getloadavg()),
              "sgbm_common_params": {k: v for k, v in sgbm_params(StereoOptions.improved(), "hh_8paths").items()
                                     if k not in ("mode", "numDisparities")} | {"numDisparities": "D (as ours)"},
              "scenes": {}}
    for name, (pairs, max_disparity) in scenes().items():
        print(f"{name} (D = {max_disparity}, {len(pairs)} pair(s))", flush=True)
        result["scenes"][name] = run_scene(pairs, max_disparity, args.repeats)
    result["motorcycle_operating_points"] = operating_points()
    result["load_average_at_end"] = list(os.getloadavg())  # the timings assume an otherwise idle machine
    path = write_json(args.out, result)
    md = Path(args.out).with_suffix(".md")
    atomic_write_text(md, markdown(result))
    print(f"wrote {path} and {md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
