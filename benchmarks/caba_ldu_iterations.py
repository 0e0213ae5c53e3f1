"""Benchmark: how many iterations the affine CABA-LDU adjustment takes, and how far from its minimum it stops (#28).

#28 asks for CABA-LDU's iterations halved. This measures the driver on 24 scenes: the bundle benchmark's
(4 views, 300 points, 40-degree cap, 1 px, the paper's k) and 90-degree caps of 100 points (4 views, 1 px,
the paper's k), seeds 0-5 each, LDU models 2 and 5, started as the pipeline starts (factorization,
:func:`~retinalib.curvature.affine_route.initial_quadric`, rho = 1). For each it gives the iterations of the
driver as it is (with the geodesic acceleration) and without the acceleration (``accelerate=False``, the
plain Levenberg-Marquardt steps, measured in the same run), whether each says it converged, and each final
cost against the lowest cost any run reaches, a tight one included (ftol 1e-12, 3000 iterations, the same
start, accelerated). The tight run's iterations say how slowly the last part converges.

Writes ``reports/benchmarks/caba_ldu_iterations.json``. Usage: ``python benchmarks/caba_ldu_iterations.py``.
"""

from __future__ import annotations

import argparse
import statistics
import sys

from retinalib._version import __version__
import numpy as np

from retinalib.curvature.affine.bundle import BundleProblem, levenberg_marquardt
from retinalib.curvature.affine.factorization import factorize
from retinalib.curvature.affine_route import initial_quadric
from retinalib.geometry.distortion import PAPER_DISTORTION_K
from retinalib.io.files import write_json
from retinalib.synthetic.scene import SceneConfig, make_scene

#: The scene families: (name, cap in degrees, points).
FAMILIES = (("bundle_benchmark_4x300", 40.0, 300), ("cap_90deg_4x100", 90.0, 100))
SEEDS = range(6)
MODELS = (2, 5)


def one(family, arc_deg, n_points, model, seed) -> dict:
    scene = make_scene(SceneConfig(arc_deg=arc_deg, n_points=n_points, n_fields=2, noise_px=1.0,
                                   distortion_k=PAPER_DISTORTION_K), seed)
    obs, frame = scene.observations_px, scene.config.distortion_frame
    rec = factorize(obs)
    q0, g0 = initial_quadric(rec.points)

    def run(max_iterations=100, ftol=1e-5, accelerate=None):
        problem = BundleProblem(obs, frame, "caba-ldu", model, 1.0, quadric_origin=q0.origin, prior_scale=g0)
        start = problem.pack(rec.cameras, np.zeros(problem.n_k), q0)
        return levenberg_marquardt(problem, start, rec.points, max_iterations, ftol, accelerate=accelerate)

    default, plain, tight = run(), run(accelerate=False), run(max_iterations=3000, ftol=1e-12)
    lowest = min(default.cost_history[-1], plain.cost_history[-1], tight.cost_history[-1])
    return {"family": family, "model": model, "seed": seed, "iterations": default.iterations,
            "converged": default.converged, "status": default.status,
            "cost_above_lowest": default.cost_history[-1] / lowest - 1.0,
            "plain_iterations": plain.iterations, "plain_converged": plain.converged, "plain_status": plain.status,
            "plain_cost_above_lowest": plain.cost_history[-1] / lowest - 1.0,
            "tight_iterations": tight.iterations, "tight_converged": tight.converged}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="reports/benchmarks/caba_ldu_iterations.json")
    args = parser.parse_args(argv)
    rows = []
    for family, arc_deg, n_points in FAMILIES:
        for model in MODELS:
            for seed in SEEDS:
                row = one(family, arc_deg, n_points, model, seed)
                rows.append(row)
                print(f"{family} LDU({model}) seed {seed}: {row['iterations']:3d} iterations "
                      f"({'converged' if row['converged'] else row['status']}), cost {row['cost_above_lowest']:+.1e} "
                      f"above the lowest; without the acceleration {row['plain_iterations']:3d} "
                      f"({'converged' if row['plain_converged'] else row['plain_status']}), "
                      f"{row['plain_cost_above_lowest']:+.1e}; tight run {row['tight_iterations']} iterations", flush=True)
    summary = {"runs": len(rows), "tight_runs_at_3000": sum(not r["tight_converged"] for r in rows)}
    for label, prefix in (("", ""), ("plain_", "plain_")):
        said = [r for r in rows if r[f"{prefix}converged"]]
        summary.update({f"{label}iterations_total": sum(r[f"{prefix}iterations"] for r in rows),
                        f"{label}iterations_median": statistics.median(r[f"{prefix}iterations"] for r in rows),
                        f"{label}converged": len(said),
                        f"{label}converged_within_1e-4_of_lowest": sum(r[f"{prefix}cost_above_lowest"] <= 1e-4
                                                                       for r in said),
                        f"{label}within_1e-4_of_lowest": sum(r[f"{prefix}cost_above_lowest"] <= 1e-4 for r in rows)})
    summary["iterations_ratio_to_plain"] = summary["iterations_total"] / summary["plain_iterations_total"]
    print(summary)
    result = {"benchmark": "CABA-LDU iterations", "retinalib_version": __version__, "summary": summary, "rows": rows}
    print(f"wrote {write_json(args.out, result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
