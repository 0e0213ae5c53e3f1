"""Monte-Carlo studies over synthetic scenes: the numbers behind figures 7-8 and the ordering tests."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np

from retinalib.curvature.affine.bundle import DEFAULT_RHO
from retinalib.curvature.affine.upgrade import FLATNESS_LIMIT
from retinalib.curvature.affine_route import reconstruct_curvature
from retinalib.curvature.chords import curvature
from retinalib.errors import RetinalibError
from retinalib.evaluation.evidence import PairedComparison
from retinalib.evaluation.metrics import align_to_truth, registration_error
from retinalib.synthetic.scene import SceneConfig, make_scene

#: (label, pipeline method, distortion model)
DEFAULT_METHODS = (("no-BA", "none", None), ("ABA", "aba", None), ("CABA", "caba", None),
                   ("CABA-LDU(2)", "caba-ldu", 2))
#: The figures' methods: the paper's synthetic runs used CABA-LDU(5); LDU(2) (kc1 only) is its real-set choice.
PAPER_METHODS = DEFAULT_METHODS[:3] + (("CABA-LDU(5)", "caba-ldu", 5), ("CABA-LDU(2)", "caba-ldu", 2))


def true_curvature(scene):
    """Return the ground-truth curvature of a scene, measured like the reconstruction (eq. 23)."""
    return curvature(scene.points_mm, scene.true_center_mm, scene.true_radius_mm,
                     horizontal_hint=scene.cameras[0].rotation[0])


def evaluate(scene, method: str, distortion_model=None, rho: float = DEFAULT_RHO, sphere_weight: float = 0.0,
             keep_points: bool = False, upgrade_constraints: str = "square_pixels") -> dict:
    """Run the pipeline on ``scene`` and return e1, e2, curvature errors and diagnostics.

    With ``keep_points`` the row also holds ``aligned_points`` (the reconstruction after the
    Horn alignment onto the truth) and ``per_point_error`` (same units as the truth, mm).

    A failed upgrade is not an exception here: it is recorded (``upgrade_failed``) with
    the metrics of the collapsed result, so sweeps show failures instead of hiding them.
    """
    truth = true_curvature(scene)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            res = reconstruct_curvature(scene.observations_px, scene.config.image_size_px, method=method,
                                        distortion_model=distortion_model, rho=rho,
                                        distortion_scale_px=scene.config.distortion_scale_px,
                                        sphere_weight=sphere_weight, upgrade_constraints=upgrade_constraints,
                                        strict=False)
        except RetinalibError as exc:
            return {"failed": str(exc), "e1": np.nan, "e2": np.nan, "curvature_error_deg": np.nan}
    flat = res.upgrade.flatness < FLATNESS_LIMIT
    extra = {}
    if keep_points:
        aligned = align_to_truth(res.points, scene.points_mm)
        extra = {"aligned_points": aligned, "per_point_error": np.linalg.norm(aligned - scene.points_mm, axis=1)}
    return {
        "e1": registration_error(res.points, scene.points_mm),
        "e2": res.surface_error,
        "vertical_deg": res.curvature.vertical_deg,
        "horizontal_deg": res.curvature.horizontal_deg,
        "largest_deg": res.curvature.largest_deg,
        "true_vertical_deg": truth.vertical_deg,
        "true_horizontal_deg": truth.horizontal_deg,
        "true_largest_deg": truth.largest_deg,
        "curvature_error_deg": abs(res.curvature.largest_deg - truth.largest_deg),
        "reprojection_rms_px": np.nan if res.bundle is None else res.bundle.reprojection_rms_px,
        "iterations": 0 if res.bundle is None else res.bundle.iterations,
        "runtime_s": res.runtime_s,
        "bundle_runtime_s": 0.0 if res.bundle is None else res.bundle.runtime_s,
        "upgrade_conditioning": res.upgrade.conditioning,
        "upgrade_flatness": res.upgrade.flatness,
        "upgrade_failed": bool(flat),
        "pixel_aspect": res.upgrade.pixel_aspect,
        "pixel_skew": res.upgrade.pixel_skew,
        "distortion_k": res.distortion_k.tolist(),
        **extra,
    }


def _sweep_job(base: SceneConfig, noise: float, seed: int, methods, sphere_weight: float) -> list[dict]:
    """One scene of :func:`sweep` (module level: it runs in worker processes too)."""
    scene = make_scene(dataclasses.replace(base, noise_px=float(noise)), int(seed))
    return [{"noise_px": float(noise), "seed": int(seed), "method": label,
             **evaluate(scene, method, model, sphere_weight=sphere_weight)} for label, method, model in methods]


def process_pool(workers: int):
    """Return a context manager giving a pool of ``workers`` processes for :func:`sweep`, or ``None`` for 1.

    The processes are spawned (a forked child of a process running numba's or BLAS's threads
    can deadlock) and start in about a second each, so one pool should serve several sweeps.
    """
    import contextlib
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from retinalib import validation as check

    if check.positive_int(workers, "workers") == 1:
        return contextlib.nullcontext(None)
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))


def sweep(base: SceneConfig, noise_levels_px, seeds, methods=DEFAULT_METHODS, sphere_weight: float = 0.0,
          progress=None, pool=None) -> list[dict]:
    """Return one row per (noise level, seed, method): the scene parameters plus :func:`evaluate`'s metrics.

    ``progress`` is an optional callable wrapping an iterable (e.g. ``tqdm.auto.tqdm``). With a
    ``pool`` (:func:`process_pool`) the scenes run in its processes: every scene is made from
    its own seed, so the rows are the same in the same order (their ``runtime`` fields are then
    timed with the workers running side by side).
    """
    jobs = [(noise, seed) for noise in noise_levels_px for seed in seeds]
    wrap = progress or (lambda items: items)
    if pool is None:
        results = [_sweep_job(base, noise, seed, methods, sphere_weight) for noise, seed in wrap(jobs)]
    else:
        args = [(base, noise, seed, methods, sphere_weight) for noise, seed in jobs]
        results = list(wrap(pool.map(_sweep_job, *zip(*args, strict=True))))
    return [row for rows in results for row in rows]


def summarise(rows, key: str = "e1") -> dict:
    """Return {(method, noise_px): mean of ``key``} over seeds (NaN-aware)."""
    out: dict = {}
    for row in rows:
        out.setdefault((row["method"], row["noise_px"]), []).append(row.get(key, np.nan))
    return {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan") for k, v in out.items()}


#: The paper's four conditions (fig. 7): name -> (distortion on?, noise swept?)
PAPER_CONDITIONS = {"clean": (False, False), "noise only": (False, True), "distortion only": (True, False),
                    "noise and distortion": (True, True)}


def noise_levels_px(max_variance: float = 10.0, n_levels: int = 11) -> list[float]:
    """Return noise standard deviations whose variances are evenly spaced in [0, max_variance] (fig. 7's axis).

    >>> [round(s, 3) for s in noise_levels_px(4.0, 3)]
    [0.0, 1.414, 2.0]
    """
    return [float(np.sqrt(v)) for v in np.linspace(0.0, max_variance, n_levels)]


def median_runtimes(rows) -> dict:
    """Return {method: median pipeline runtime in seconds} over rows."""
    out: dict = {}
    for row in rows:
        if np.isfinite(row.get("runtime_s", np.nan)):
            out.setdefault(row["method"], []).append(row["runtime_s"])
    return {k: float(np.median(v)) for k, v in out.items()}


#: What a table shows for a mean over no runs: every run's Euclidean upgrade collapsed (a flat reconstruction).
COLLAPSED = "collapsed"


def collapse_summary(rows, keys=("e1", "curvature_error_deg")) -> dict:
    """Return the upgrade collapse rate of ``rows`` and each key's mean over the runs that did not collapse.

    A collapsed upgrade (eq. 16; ``upgrade_failed``: a flat reconstruction) has no sphere: the
    pipeline then reports a curvature of 0°, so its curvature error is just the true curvature,
    a convention and not a measurement. A mean over all runs would mix the two. Returns
    ``n_runs``, ``upgrade_collapse_fraction`` and ``mean_<key>_not_collapsed`` per key: the
    string :data:`COLLAPSED` where every run collapsed, NaN where no kept run has a finite value.

    >>> rows = [{"upgrade_failed": False, "e1": 0.1}, {"upgrade_failed": True, "e1": 0.9}]
    >>> collapse_summary(rows, ("e1",))
    {'n_runs': 2, 'upgrade_collapse_fraction': 0.5, 'mean_e1_not_collapsed': 0.1}
    """
    rows = list(rows)
    kept = [r for r in rows if not _collapsed(r)]
    rate = 1.0 - len(kept) / len(rows) if rows else float("nan")
    out: dict = {"n_runs": len(rows), "upgrade_collapse_fraction": rate}
    for key in keys:
        vals = np.array([r.get(key, np.nan) for r in kept], float)
        mean = float(np.mean(vals[np.isfinite(vals)])) if np.isfinite(vals).any() else float("nan")
        out[f"mean_{key}_not_collapsed"] = COLLAPSED if rows and not kept else mean
    return out


def _collapsed(row: dict) -> bool:
    # a run that raised (``failed``) never produced an upgrade: it counts as collapsed
    return bool(row.get("upgrade_failed", "failed" in row))


def describe_curvature(row: dict) -> str:
    """Return a row's largest curvature as text: ``"upgrade collapsed"`` for a flat reconstruction, never 0°.

    >>> describe_curvature({"upgrade_failed": True, "largest_deg": 0.0})
    'upgrade collapsed'
    >>> describe_curvature({"upgrade_failed": False, "largest_deg": 88.83})
    '88.8°'
    """
    return "upgrade collapsed" if _collapsed(row) else f"{row['largest_deg']:.1f}°"


def prior_weight_sweep(scenes, rho_values) -> list[dict]:
    """Return, per prior weight rho, the mean e1 of CABA over ``scenes`` beside ABA's (which has no prior).

    The same scenes are used for every rho, so the rows differ by rho alone. Each row holds
    ``rho``, ``mean_e1_caba``, ``mean_e1_aba``, ``caba_below_aba``, the paired difference
    CABA - ABA over the scenes (``paired_*``: :class:`~retinalib.evaluation.evidence.PairedComparison`)
    and the collapse rates of both (collapsed runs stay in the means with the e1 of their flat
    reconstruction).
    """
    aba = [evaluate(sc, "aba") for sc in scenes]
    rows = []
    for rho in rho_values:
        caba = [evaluate(sc, "caba", rho=float(rho)) for sc in scenes]
        e1_caba, e1_aba = (float(np.mean([r["e1"] for r in runs])) for runs in (caba, aba))
        paired = PairedComparison.of([r["e1"] for r in caba], [r["e1"] for r in aba]).row()
        rows.append({"rho": float(rho), "mean_e1_caba": e1_caba, "mean_e1_aba": e1_aba,
                     "caba_below_aba": e1_caba <= e1_aba, **{f"paired_{k}": v for k, v in paired.items()},
                     "caba_collapse_fraction": float(np.mean([_collapsed(r) for r in caba])),
                     "aba_collapse_fraction": float(np.mean([_collapsed(r) for r in aba]))})
    return rows


def depth_scale_profile(result, scales) -> list[dict]:
    """Return, for each depth scale s, the eq.-16 residual and the curvature of the upgraded result stretched by s.

    ``result`` is a :class:`~retinalib.curvature.result.CurvatureResult`. Its Euclidean points are in
    camera 0's frame (z = depth); stretching z by s and the cameras by 1/s leaves every image
    unchanged, so only the metric constraints of eq. 16 say which s is right: a flat
    residual curve is the bas-relief ambiguity made visible.
    """
    from retinalib.curvature.affine.upgrade import metric_residual_rms
    from retinalib.curvature.chords import curvature as curvature_of
    from retinalib.geometry.quadric import fit_sphere_reference

    pts, cams = result.upgrade.points, result.upgrade.cameras
    rows = []
    for s in scales:
        stretch = np.array([1.0, 1.0, float(s)])
        p = pts * stretch
        c = cams.copy()
        c[:, :, :3] = cams[:, :, :3] / stretch
        try:
            fit = fit_sphere_reference(p)
            curv = curvature_of(p, fit.center, fit.radius).largest_deg
        except RetinalibError:
            curv = 0.0
        rows.append({"depth_scale": float(s), "metric_residual": metric_residual_rms(c), "largest_deg": curv})
    return rows


def asphericity_rows(set_dirs, method: str = "persp") -> list[dict]:
    """The retinal shape (``result.json``'s ``retinal_shape``) of written cohort sets against their truth.

    Per set: axial length, the true conicoid asphericity of its ellipsoid of revolution (equatorial a,
    axial c: ``Q = a^2 / c^2 - 1``, > 0 oblate), and the estimate of ``method`` (default persp: a method
    with a sphere prior reports no shape): Q, its linearised sigma and its stated (profile) 95 % interval
    ``q_low`` .. ``q_high`` (an end the points leave open is infinite). A set the pipeline refuses is a row with its one-line error.
    """
    from retinalib.curvature.request import CurvatureOptions, curvature_from_csv
    from retinalib.synthetic.cohort import read_truth

    rows = []
    for folder in set_dirs:
        truth = read_truth(folder)
        a, _, c = truth["semi_axes_mm"]
        row = {"set_id": Path(folder).name, "axial_length_mm": truth["axial_length_mm"], "shape": truth["shape"],
               "true_q": (a / c) ** 2 - 1.0, "q": None, "q_sigma": None, "q_low": None, "q_high": None, "model": None,
               "vertex_in_cap": None, "error": None}
        try:
            result, _ = curvature_from_csv(Path(folder) / "correspondences.csv", CurvatureOptions(method=method))
        except RetinalibError as exc:
            row["error"] = str(exc).splitlines()[0]
        else:
            shape = result.retinal_shape or {}
            low, high = shape.get("asphericity_q_interval95") or (None, None)
            row.update(q=shape.get("asphericity_q"), q_sigma=shape.get("asphericity_q_sigma"), q_low=low, q_high=high,
                       model=shape.get("model"), vertex_in_cap=shape.get("vertex_in_cap"))
        rows.append(row)
    return rows
