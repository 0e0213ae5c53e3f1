"""The perspective route: calibrated pinhole cameras, a start from the data alone, the sphere prior, the lens models, BIC."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from retinalib.curvature import levenberg_marquardt as lm
from retinalib.curvature.methods import PERSPECTIVE_METHODS, Method, distortion_candidates, parse_method
from retinalib.curvature.model_selection import select_by_bic
from retinalib.curvature.result import MetricScale, PerspectiveCurvatureResult
from retinalib.curvature.tracks import validate_tracks
from retinalib.errors import InputError, argument
from retinalib.findings import Finding, present
from retinalib.geometry.distortion import model_indices
from retinalib.geometry.quadric import surface_error

# ---------------------------------------------------------------- model selection


# ---------------------------------------------------------------- perspective pipeline

# the perspective prior (distance to the sphere in pixels at the mean depth) keeps rho = 1:
# notebook 03b's coverage (97 %) and the independent generator's tests were measured with it
PERSPECTIVE_DEFAULT_RHO = 1.0
#: ``"auto"`` compares these models by BIC: no distortion (None) and the five of table I.
AUTO_DISTORTION_MODELS = (None, 1, 2, 3, 4, 5)
#: The relief factors of the alternative starts (see :func:`retinalib.curvature.perspective.initialization.relief_hypotheses`).
RELIEF_FACTORS = (0.5, 2.0, 4.0, -1.0)
#: With ``"auto"`` the starts are compared under the most general model (all five coefficients).
SELECTION_MODEL = 5
#: Starts are compared on at most this many points (evenly spaced); the winner is then fitted on all.
MAX_SELECTION_POINTS = 120
#: Every start gets this many iterations on the selection points ...
SCREEN_ITERATIONS = 200
#: ... and this many of the lowest then continue to convergence.
FINALISTS = 5


def _subset(visible: np.ndarray, limit: int) -> np.ndarray:
    """Return evenly spaced point indices (all if few) keeping every view at >= 12 points."""
    n = visible.shape[1]
    if n <= limit:
        return np.arange(n)
    idx = np.unique(np.linspace(0, n - 1, limit).astype(int))
    if (visible[:, idx].sum(axis=1) < 12).any():
        return np.arange(n)
    return idx


def _place_points(obs, visible, uv, fit) -> np.ndarray:
    """Return a start (n, 3) for every point on the selected cameras and lens ``fit``.

    Candidates per point: its triangulation and, with a sphere prior, where each of its rays
    meets the selected sphere; the one with the lowest cost of the adjustment's own objective
    (reprojection through the lens, plus the prior) is kept. A point seen only by a stereo pair
    triangulates with a depth its noise decides (2 px can put it metres away, and the full
    fit then ends at ~100 px RMS); on the sphere it starts where the prior says.
    """
    from retinalib.curvature.perspective.initialization import rays_from_pixels, triangulate
    from retinalib.curvature.texture import ray_sphere_hits

    problem = fit.problem
    g = problem.pack(fit.rotations, fit.centers_mm, fit.distortion_k[problem.k_index], fit.sphere)
    cands = [triangulate(uv, visible, fit.rotations, fit.centers_mm)]
    if fit.sphere is not None:
        rays = np.einsum("vji,vnj->vni", fit.rotations, rays_from_pixels(uv))  # world directions
        with np.errstate(invalid="ignore"):
            for hits in ray_sphere_hits(fit.centers_mm[:, None, :], rays, fit.sphere[:3], fit.sphere[3]):
                cands += list(np.where(visible[..., None], hits, np.nan))
    best, best_cost = np.full((obs.shape[1], 3), np.nan), np.full(obs.shape[1], np.inf)
    for x in cands:
        with np.errstate(invalid="ignore", divide="ignore"):
            pred, _ = problem.predict(g, x)  # the adjustment's own projection, through the selected lens
            depth = problem._camera_points(g, x)[1][..., 2]
            r2 = np.where(visible, np.sum((pred - obs) ** 2, axis=2), 0.0)
            r2 = np.where(visible & ~(depth > 0), np.inf, r2)
            cost = r2.sum(axis=0)
            if fit.sphere is not None:
                cost = cost + (problem.prior_weight * (np.linalg.norm(x - fit.sphere[:3], axis=1) - fit.sphere[3]))**2
        better = np.isfinite(cost) & (cost < best_cost)
        best[better], best_cost[better] = x[better], cost[better]
    none = ~np.isfinite(best).all(axis=1)  # no candidate in front of every camera: the triangulation, as it is
    best[none] = cands[0][none]
    return best


def _lowest_plausible(fits: dict, report: list[dict]) -> int:
    """Return the index of the start the full fit continues from: the lowest cost, unless its curvature is out of
    :data:`~retinalib.curvature.reliability.CURVATURE_RANGE_DEG` (a collapsed or inverted reconstruction) and
    another start fits about as well (:func:`~retinalib.curvature.reliability.fits_about_as_well`, with the lowest
    start's residual sigma on these selection points) with a curvature inside it: then the lowest such one.

    The data do not decide between the two, and
    :func:`~retinalib.curvature.reliability.check_competing_minima` flags a result whose start was not the lowest;
    the route does not answer with a shape its own range check calls degenerate when an equally good one is not
    (#28: in notebook 07's cohort a deep relief start, run to its minimum, fitted an eye of 55.7 deg as 176.8 deg at
    a cost 0.3 px^2 below the right answer's). A start with a non-finite cost is never chosen over a finite one.
    """
    from retinalib.curvature import reliability as rl

    def cost(i):
        c = report[i]["cost"]
        return (0, c) if np.isfinite(c) else (1, 0.0)

    lowest = min(fits, key=cost)
    if rl.check_curvature_range(report[lowest]["curvature_deg"]) is None:
        return lowest
    sigma_px = fits[lowest].residual_sigma_px
    equals = [i for i in fits if rl.check_curvature_range(report[i]["curvature_deg"]) is None
              and rl.fits_about_as_well(report[i]["cost"], report[lowest]["cost"], sigma_px)]
    return min(equals, key=cost) if equals else lowest


def _select_start(obs, intrinsics, method: Method, rho, max_iterations, names, select_model=None):
    """Return (start geometry for the full fit, start report, hypotheses, the selected one, its distortion).

    Every start (the data's and its relief alternatives) is adjusted on up to
    ``MAX_SELECTION_POINTS`` points for ``SCREEN_ITERATIONS`` iterations; the
    ``FINALISTS`` lowest continue to convergence and the lowest cost wins (among the plausible ones:
    :func:`_lowest_plausible`).
    """
    from retinalib.curvature.perspective.adjustment import curvature_with_uncertainty, mean_depth, prepare, result_of
    from retinalib.curvature.perspective.initialization import StartGeometry, data_driven_start, relief_hypotheses
    from retinalib.geometry.distortion import undistort_normalised

    visible = np.isfinite(obs).all(axis=2)
    uv = intrinsics.frame.normalise(np.where(visible[..., None], obs, 0.0))
    sub = _subset(visible, MAX_SELECTION_POINTS)
    try:  # the start and its alternatives need only the selection points
        start = data_driven_start(uv[:, sub], visible[:, sub], intrinsics.focal_px, names)
    except InputError:
        sub = np.arange(obs.shape[1])
        start = data_driven_start(uv, visible, intrinsics.focal_px, names)
    candidates = [start] + relief_hypotheses(start, uv[:, sub], visible[:, sub], RELIEF_FACTORS, names)
    depth = mean_depth(start, visible[:, sub])  # one prior weight f / Z0 for every start: comparable costs
    select_method = (method.without_distortion() if select_model is None else method.with_distortion()).name
    report, runs = [], []
    for cand in candidates:
        try:
            problem, g0, pts0 = prepare(obs[:, sub], intrinsics, cand, select_method, select_model, rho, depth=depth)
            sol = problem.solve(g0, pts0, min(SCREEN_ITERATIONS, max_iterations))
            if select_model is not None and select_model != FIRST_STAGE_MODEL:  # also kc1 first (STAGE_BEFORE)
                first, g0, pts0 = prepare(obs[:, sub], intrinsics, cand, select_method, FIRST_STAGE_MODEL, rho,
                                          depth=depth)
                stage = first.solve(g0, pts0, min(SCREEN_ITERATIONS, max_iterations))
                rot, cen, k0, sphere0 = first.unpack(stage.g)
                staged = dataclasses.replace(cand, rotations=rot, centers=cen, points=stage.points)
                _, g0, pts0 = prepare(obs[:, sub], intrinsics, staged, select_method, select_model, rho, k_start=k0,
                                      depth=depth, sphere_start=sphere0)
                stage = problem.solve(g0, pts0, min(SCREEN_ITERATIONS, max_iterations))
                sol = min((sol, stage), key=lambda r: r.cost_history[-1])
            runs.append((problem, sol))
            report.append({"name": cand.name, "screen_cost": float(sol.cost_history[-1])})
        except (InputError, np.linalg.LinAlgError) as exc:
            runs.append(None)
            report.append({"name": cand.name, "screen_cost": float("nan"), "error": str(exc)})
    screen = [r["screen_cost"] if np.isfinite(r["screen_cost"]) else np.inf for r in report]
    order = [i for i in np.argsort(screen, kind="stable") if np.isfinite(screen[i])][:FINALISTS]
    if not order:
        raise InputError("no start led to a solution: " + report[0].get("error", "bundle adjustment failed"))
    fits = {}
    for i in order:
        problem, sol = runs[i]
        if sol.iterations >= min(SCREEN_ITERATIONS, max_iterations):  # still descending: continue
            sol = problem.solve(sol.g, sol.points, max_iterations, keep_normal_equations=True)
        else:
            sol.normal_equations = problem.normal_equations(sol.g, sol.points)
        fit = result_of(problem, sol)
        curv = curvature_with_uncertainty(fit)
        fits[i] = fit
        report[i].update({"cost": float(sol.cost_history[-1]), "reprojection_rms_px": fit.reprojection_rms_px,
                          "curvature_deg": float(curv["curvature"].largest_deg),
                          "sigma_deg": None if curv["sigma_deg"] is None else curv["sigma_deg"]["largest_chord"],
                          "converged": bool(fit.converged)})
    for r in report:
        r.setdefault("cost", float("nan"))
    best = _lowest_plausible(fits, report)
    fit = fits[best]
    # the full fit continues from the selected solution: its points, and the others placed through its
    # lens (rays of the distorted positions miss by tens of px under strong distortion)
    if np.any(fit.distortion_k != 0.0):
        uv = np.where(visible[..., None], undistort_normalised(uv, fit.distortion_k), 0.0)
    pts = _place_points(obs, visible, uv, fit)
    pts[sub] = fit.points
    if not np.isfinite(pts).all():
        j = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise InputError(f"point {j} cannot be triangulated from the selected cameras (its rays are parallel)")
    geometry = StartGeometry(fit.rotations, fit.centers_mm, pts, start.reference_pair, start.pair_parallax_deg,
                             start.registration_order, candidates[best].name)
    geometry.depth, geometry.sphere = depth, fit.sphere
    info = {**start.as_dict(), "reference_pair": [names[i] for i in start.reference_pair],
            "registration_order": [names[i] for i in start.registration_order],
            "selection_points": int(len(sub)), "selection_method": select_method, "selection_model": select_model,
            "screen_iterations": SCREEN_ITERATIONS, "hypotheses": report, "selected": report[best]["name"]}
    return geometry, info, [report[i] for i in fits], report[best], fit.distortion_k


def _length_scale(adj, metric: MetricScale | None, names, unit_views):
    """Return (scale from solution units, unit name, d(scale)/d(global params) or None) of the result's lengths."""
    prob = adj.problem
    nv = adj.rotations.shape[0]
    grad = np.zeros(prob.n_global)

    def centre_slice(i):
        return slice(6 * i + 3, 6 * i + 6)

    if metric is None:
        a, b = unit_views
        if np.linalg.norm(adj.centers_mm[b] - adj.centers_mm[a]) < 1e-3 * np.ptp(adj.centers_mm, axis=0).max():
            a, b = adj.problem.gauge[:2]  # the first two views share a centre: use the reference pair
        d = adj.centers_mm[b] - adj.centers_mm[a]
        length = float(np.linalg.norm(d))
        unit = (f"reference baseline (the distance between the projection centres of images {names[a]} and "
                f"{names[b]}); no metric scale was given")
        scale = 1.0 / length
        grad[centre_slice(b)] = -d / length**3
        grad[centre_slice(a)] = d / length**3
        return scale, unit, grad
    for v in metric.views:
        if v >= nv:
            raise InputError(f"metric scale refers to view {v}, but there are {nv} views")
    if metric.kind == "baseline":
        a, b = metric.views
        d = adj.centers_mm[b] - adj.centers_mm[a]
        length = float(np.linalg.norm(d))
        if length <= 1e-9 * max(np.ptp(adj.centers_mm), 1e-300):
            raise InputError(f"metric scale: images {names[a]} and {names[b]} share a projection centre, their "
                             "baseline cannot set the scale")
        scale = metric.value_mm / length
        grad[centre_slice(b)] = -metric.value_mm * d / length**3
        grad[centre_slice(a)] = metric.value_mm * d / length**3
        return scale, "mm", grad
    if adj.sphere is None:
        raise InputError("metric scale camera_distance needs the sphere of persp-caba or persp-caba-ldu")
    (i,) = metric.views
    d = adj.centers_mm[i] - adj.sphere[:3]
    length = float(np.linalg.norm(d))
    scale = metric.value_mm / length
    grad[centre_slice(i)] = -metric.value_mm * d / length**3
    grad[prob.n_global - 4:prob.n_global - 1] = metric.value_mm * d / length**3
    return scale, "mm", grad


#: The nested model each distortion model's fit also continues from (distortion in stages, kc1 first):
#: a full model started from the selection's coefficients can stall in the valley where radial
#: terms trade against relief; started from its smaller model's solution it does not.
STAGE_BEFORE = {1: 2, 3: 4, 5: 1}
#: The model the start selection fits before its own (radial kc1 alone).
FIRST_STAGE_MODEL = 2


def _fit_models(obs, intrinsics, method: Method, models, geometry, k_start, rho, max_iterations) -> dict:
    """Return {model: full adjustment} for ``models``, each from the selected start and, where
    ``STAGE_BEFORE`` names one, from its smaller model's solution (the missing coefficients from
    the start); the lower cost wins (the costs share one prior weight, so they compare)."""
    from retinalib.curvature.perspective.adjustment import adjust_from

    done = {}

    def fit(m):
        if m in done:
            return done[m]
        fit_method = (method if m is not None else method.without_distortion()).name
        runs = [adjust_from(obs, intrinsics, geometry, fit_method, m, rho, max_iterations, k_start=k_start,
                            depth=geometry.depth, sphere_start=geometry.sphere)]
        if m in STAGE_BEFORE:
            prev = fit(STAGE_BEFORE[m])
            k, kept = np.zeros(5) if k_start is None else np.array(k_start, float), list(model_indices(STAGE_BEFORE[m]))
            k[kept] = prev.distortion_k[kept]
            staged = dataclasses.replace(geometry, rotations=prev.rotations, centers=prev.centers_mm,
                                         points=prev.points)
            runs.append(adjust_from(obs, intrinsics, staged, fit_method, m, rho, max_iterations, k_start=k,
                                    depth=geometry.depth, sphere_start=prev.sphere))
        done[m] = min(runs, key=lambda r: r.cost_history[-1])
        done[m].method = method.name
        return done[m]

    return {m: fit(m) for m in models}


def _baseline_views(metric, roles, names):
    """Return (the metric scale with its baseline's views resolved, a finding or None).

    A baseline without views is taken on the identified stereo pair (the first, if there are
    several: the pupil shift is one per set); none identified is an input error. Named views that
    are not an identified pair get a warning (a distance between other images is not wrong, but
    rarely known).
    """

    if metric is None or metric.kind != "baseline":
        return metric, None
    pairs = roles["pair_views"]
    if not metric.views:
        if not pairs:
            ang = np.array(roles["spot_angle_deg"], float) + np.diag(np.full(len(names), np.inf))
            a, b = np.unravel_index(np.nanargmin(ang), ang.shape) if np.isfinite(ang).any() else (0, 1)
            raise InputError(f"the metric baseline needs a stereo pair, and no two images form one (the closest, "
                             f"{names[a]} and {names[b]}, look at retinal spots {ang[a, b]:.1f} deg apart); name the "
                             f"baseline's images ({argument('baseline_images')})")
        return MetricScale.baseline(metric.value_mm, pairs[0]), None
    if tuple(sorted(metric.views)) in pairs:
        return metric, None
    a, b = metric.views
    angle = roles["spot_angle_deg"][a][b]
    found = "; ".join(" and ".join(p) for p in roles["stereo_pairs"]) or "none"
    return metric, Finding("roles", f"the metric baseline's images {names[a]} and {names[b]} are not a stereo pair "
                                       f"(they look at retinal spots {angle:.1f} deg apart; stereo pairs found: "
                                       f"{found}): the radius in mm is right only if the baseline is the distance "
                                       "between these two images' projection centres", critical=False)


def lens_shift(adj) -> float:
    """Return the largest share of its distance from the principal point by which the fit's distortion
    moves a point it reprojects (0 without distortion); compared with ``MAX_LENS_DISTORTION``."""
    from retinalib.geometry.distortion import distort_normalised

    if not np.any(adj.distortion_k != 0.0):
        return 0.0
    prob = adj.problem
    _, uv = prob.predict(prob.pack(adj.rotations, adj.centers_mm, adj.distortion_k[prob.k_index], adj.sphere),
                         adj.points)
    uv = uv[prob.visible]
    r = np.linalg.norm(uv, axis=1)
    far = r > 0.1 * np.max(r)  # near the centre the ratio is 0/0
    moved = np.linalg.norm(distort_normalised(uv[far], adj.distortion_k) - uv[far], axis=1)
    return float(np.max(moved / r[far])) if far.any() else 0.0


def _fit_summary(adj) -> dict:
    """e2 (eq. 22) against the fit's own sphere, reprojection RMS, k and largest-chord curvature (eq. 23) of one
    candidate model (table II; the curvature for the lens-model check)."""
    from retinalib.curvature.perspective.adjustment import sphere_and_curvature

    center, radius, curv = sphere_and_curvature(adj)
    return {"e2": float(surface_error(adj.points, center, radius)), "reprojection_rms_px": adj.reprojection_rms_px,
            "distortion_k": [float(v) for v in adj.distortion_k], "curvature_deg": float(curv.largest_deg)}


@lm.one_blas_thread()  # the start and the covariances too: small matrices (levenberg_marquardt)
def reconstruct_curvature_perspective(observations_px, intrinsics, method: str = "persp-caba-ldu",
                                      distortion_model="auto", rho: float = PERSPECTIVE_DEFAULT_RHO, max_iterations: int = 1000,
                                      metric: MetricScale | None = None, view_names=None,
                                      focal_source: str = "given", assumptions=()) -> PerspectiveCurvatureResult:
    """Run the calibrated perspective pipeline (beyond the paper) from the data alone.

    ``observations_px`` (v, n, 2), NaN where a point is not seen (each point in >= 2 views,
    any number of views >= 2). Steps: remove the calibrated distortion if ``intrinsics``
    has one (``distortion_source: "calibration"``); a start from the data
    (:mod:`retinalib.curvature.perspective.initialization`) and its relief alternatives, each adjusted on up
    to ``MAX_SELECTION_POINTS`` points, the lowest cost kept; the full adjustment
    (:mod:`retinalib.curvature.perspective.adjustment`) with the sphere prior and, for ``persp-caba-ldu``,
    the distortion model ``distortion_model`` (1..5, or ``"auto"``: no distortion and the
    five models of table I compared by BIC of the reprojection residuals; with a
    calibrated distortion ``"auto"`` estimates none). Lengths are in mm only with a
    ``metric`` scale; otherwise in units of the distance between the first two views'
    projection centres. ``reliable`` and ``warnings`` come from :mod:`retinalib.curvature.reliability`
    (``assumptions``: informational warnings to add, such as an assumed focal length). The camera is a
    pinhole: the bias of an eye's optics is named by the request layer
    (:mod:`retinalib.curvature.eye_optics`), not here.
    """
    from retinalib.curvature import reliability as rl
    from retinalib.curvature.perspective.adjustment import MAX_LENS_DISTORTION, curvature_with_uncertainty
    from retinalib.curvature.roles import check_named_roles, identify_roles

    t0 = time.perf_counter()
    method = parse_method(method, PERSPECTIVE_METHODS)
    distortion_candidates(method, distortion_model)  # refuses a model that is none of the choices
    from retinalib import validation as check

    max_iterations = check.positive_int(max_iterations, "max_iterations")
    rho = check.non_negative_float(rho, "rho", maximum=1e6)
    obs = validate_tracks(check.as_real_array(observations_px, "observations_px", shape=(None, None, 2)), view_names)
    v = obs.shape[0]
    if metric is not None:
        if metric.views and max(metric.views) >= v:
            raise InputError(f"metric scale refers to view {max(metric.views)}, but there are {v} views")
        if metric.kind == "camera_distance" and not method.prior:
            raise InputError("metric scale camera_distance needs the globe's sphere: use persp-caba or persp-caba-ldu")
    names = [str(i) for i in range(v)] if view_names is None else [str(x) for x in view_names]
    distortion_source = "none"
    if intrinsics.has_distortion:
        obs = intrinsics.undistort_pixels(obs)
        distortion_source = "calibration"
    # with a calibrated lens "auto" estimates none; without one it compares no distortion and table I's five
    models = list(distortion_candidates(method, distortion_model, auto=(None,) if distortion_source == "calibration"
                                        else AUTO_DISTORTION_MODELS))
    if any(m is not None for m in models):
        distortion_source = "calibration + estimated" if distortion_source == "calibration" else "estimated"
    # Starts are compared with distortion when it is estimated: radial distortion can mimic a flatter
    # or deeper retina, so a comparison without it may prefer the wrong relief.
    estimated = [m for m in models if m is not None]
    select_model = None if not estimated else (SELECTION_MODEL if len(estimated) > 1 else estimated[0])
    geometry, start_info, hypotheses, best_hyp, k_start = _select_start(obs, intrinsics, method, rho, max_iterations,
                                                                        names, select_model)
    fits = _fit_models(obs, intrinsics, method, models, geometry, k_start, rho, max_iterations)
    selection = None
    shift = {m: lens_shift(f) for m, f in fits.items()}
    if len(models) > 1:
        # a lens no camera has (two views let distortion absorb the noise: kc2 = -2e5) is no candidate
        plausible = {m: f for m, f in fits.items() if shift[m] <= MAX_LENS_DISTORTION}
        best, selection = select_by_bic({m: f.reprojection_rms_px for m, f in plausible.items()},
                                         2 * fits[models[0]].problem.n_observations)
        selection["per_model"] = {("none" if m is None else str(m)): {**_fit_summary(f), "lens_shift": shift[m],
                                                                      "plausible": m in plausible}
                                  for m, f in fits.items()}
        adj = fits[best]
    else:
        adj = fits[models[0]]
    lens_finding = None if shift[adj.distortion_model] <= MAX_LENS_DISTORTION else Finding(
        "lens", f"the estimated distortion moves image points by up to {100 * shift[adj.distortion_model]:.0f} % of "
                f"their distance from the principal point (a fundus camera's lens: a few per cent): the distortion "
                f"model fits the noise, not a lens (too few views?); try {argument('method', 'persp-caba')} (no "
                "distortion estimated)")
    if adj.distortion_model is None and distortion_source == "estimated":
        distortion_source = "none (no distortion model fitted better by BIC)"
    info = curvature_with_uncertainty(adj)
    e2 = surface_error(adj.points, info["center"], info["radius"])
    roles = identify_roles(adj.rotations, adj.centers_mm, info["center"], info["radius"], names)
    metric, role_finding = _baseline_views(metric, roles, names)
    named = check_named_roles(roles, names)
    unit_views = (0, 1)
    scale, unit, grad = _length_scale(adj, metric, names, unit_views)
    radius_sigma = None
    if adj.sphere is not None:
        cov = adj.global_covariance()
        g_r = grad * float(adj.sphere[3])
        g_r[adj.problem.n_global - 1] += scale
        radius_sigma = float(np.sqrt(max(g_r @ cov @ g_r, 0.0)))
    # reliability
    structure = rl.residual_structure(obs, adj.predicted_px() - adj.problem.obs, adj.problem.visible)
    sigma_l = None if info["sigma_deg"] is None else info["sigma_deg"]["largest_chord"]
    best_hyp = {**best_hyp}
    findings = [rl.check_convergence(adj.converged, adj.status, adj.iterations),
                rl.check_residual_structure(structure),
                rl.check_curvature_range(info["curvature"].largest_deg),
                rl.check_interval(info["curvature"].largest_deg, sigma_l, adj.residual_sigma_px),
                rl.check_competing_minima(hypotheses, best_hyp, best_hyp.get("sigma_deg"), adj.residual_sigma_px),
                rl.check_start_screen(start_info["hypotheses"], 1 + len(RELIEF_FACTORS)),
                None if selection is None else rl.check_lens_models(
                    selection["per_model"], "none" if adj.distortion_model is None else str(adj.distortion_model),
                    sigma_l),
                rl.check_surface_side(adj.points, info["center"], adj.rotations[0], adj.centers_mm[0]),
                rl.check_radius_sigma(scale * info["radius"], radius_sigma),
                rl.check_duplicate_views(adj.rotations, adj.centers_mm, names),
                rl.check_prior_weight(rho) if method.prior else None,
                rl.check_principal_point(obs, intrinsics.principal_px, intrinsics.image_size),
                rl.check_eye_size(scale * info["radius"]) if metric is not None else None, role_finding,
                lens_finding]
    findings += [Finding("assumption", a, critical=False) for a in assumptions]
    findings.append(None if named is None else Finding("roles", named, critical=False))
    start_info["residual_structure"] = structure
    return PerspectiveCurvatureResult(adj, info, e2, tuple(intrinsics.image_size), float(rho),
                                      time.perf_counter() - t0, unit, scale, metric is not None, start_info,
                                      distortion_source, focal_source, radius_sigma, selection,
                                      roles=roles, findings=present(findings))


