"""Benchmark: four 1000 x 1000 ETDRS images -> bifurcation correspondences (target, #28: under 2 s on 2 cores).

Writes ``reports/benchmarks/correspondences.json``: median wall time of several runs of
``retinalib.curvature.imaging.correspondences.find_correspondences`` on rendered views of one eye
(vessel segmentation of four images, SIFT + RANSAC + ICP registration of three, NCC
refinement), and the number and accuracy of the correspondences against the renderer. The per-image
work runs on :func:`~retinalib.curvature.imaging.correspondences.front_end_threads` threads; the same
is also timed on one thread (``OMP_NUM_THREADS=1``, as each batch worker runs it), with the same answer.

Usage: ``python benchmarks/correspondences.py [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from retinalib._version import __version__
from retinalib.curvature.imaging.correspondences import find_correspondences
from retinalib.io.files import write_json
from retinalib.synthetic.fundus import make_fundus_eye, six_eyes


def run(repeats: int) -> dict:
    name, eye, k = six_eyes()[1]
    fe = make_fundus_eye(eye, k, image_size=(1000, 1000))
    images = [fe.render(v, np.random.default_rng(v)) for v in range(4)]
    import os

    from retinalib.curvature.imaging.correspondences import front_end_threads

    times, one, corr = [], [], None
    threads = front_end_threads(len(images))
    before = os.environ.get("OMP_NUM_THREADS")
    for _ in range(repeats):  # alternately on the threads and on one, so that both see the same machine
        t0 = time.perf_counter()
        corr = find_correspondences(images)
        times.append(time.perf_counter() - t0)
        os.environ["OMP_NUM_THREADS"] = "1"
        try:
            t0 = time.perf_counter()
            single = find_correspondences(images)
            one.append(time.perf_counter() - t0)
        finally:
            if before is None:
                os.environ.pop("OMP_NUM_THREADS", None)
            else:
                os.environ["OMP_NUM_THREADS"] = before
        if not np.array_equal(single.points_px, corr.points_px):
            raise SystemExit("one thread and several gave different correspondences")
    truth = fe.surface_points(0, corr.points_px[0])
    err = np.concatenate([np.linalg.norm(corr.points_px[v] - fe.project(v, truth), axis=1) for v in range(1, 4)])
    row = {"eye": name, "median_s": statistics.median(times), "times_s": times, "threads": threads,
           "one_thread_median_s": statistics.median(one), "one_thread_times_s": one,
           "n_correspondences": int(corr.points_px.shape[1]), "median_error_px": float(np.median(err)),
           "p95_error_px": float(np.percentile(err, 95)), "target_s": 2.0}
    print(f"{name}: {row['median_s']:.2f} s on {threads} threads ({row['one_thread_median_s']:.2f} s on one), "
          f"{row['n_correspondences']} correspondences, median error "
          f"{row['median_error_px']:.2f} px", flush=True)
    return {"benchmark": "images -> correspondences", "retinalib_version": __version__, "repeats": repeats,
            "image_size": [1000, 1000], **row}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="reports/benchmarks/correspondences.json")
    args = parser.parse_args(argv)
    print(f"wrote {write_json(args.out, run(args.repeats))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
