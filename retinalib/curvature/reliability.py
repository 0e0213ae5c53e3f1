"""Checks that decide whether a curvature result can be trusted (``reliable``, ``warnings``).

A curvature that is wrong but looks right is the worst output this project can give, so
every result runs these checks. Each returns ``None`` (passed) or a :class:`Finding`: a
short message and whether it is *critical* (the result is flagged ``reliable: false`` and
the command line exits with code 3) or *informational* (an assumption the user should
know about). The thresholds are listed here, in one place:

=============================  =====================================================  ========
check                          fails when                                             critical
=============================  =====================================================  ========
convergence                    the solver stopped on its iteration limit              yes
residual structure             a smooth field per view explains the residuals far     yes
                               beyond what iid noise can (F test, p < 1e-6) and its
                               RMS exceeds 0.05 px: model misfit or a wrong minimum
curvature range                the largest-chord curvature is below 2 or above 170    yes
                               degrees (a collapsed or inverted reconstruction)
interval width                 the 95 % interval is wider than the estimate itself    yes
                               (1.96 sigma > 0.5 x curvature), or no interval can be
                               stated (plain persp) and the residuals exceed 0.05 px
competing minima               another start reaches a cost within the chi-square     yes
                               noise of the best with a curvature more than 2 sigma
                               (and 0.5 degrees) away, or a lower cost than the chosen
                               start that was passed over as degenerate (persp)
lens models (persp, auto)      another plausible distortion model's reprojection RMS  yes
                               is within 2 % of the chosen one's, its curvature more
                               than 3 sigma (and 0.5 degrees) away: radial distortion
                               trades against the relief, the images do not decide
start screen (persp)           fewer than 3 of the starts (the data's and its relief  yes
                               alternatives) could be tried: the bas-relief choice
                               was not made by the data
upgrade conditioning (affine)  the Euclidean upgrade is flat or its camera            yes
                               constraints leave the depth scale undetermined
surface side (persp)           the fitted centre lies beyond the surface as seen      yes
                               from the first camera: the surface bulges toward the
                               cameras, which a retina seen through the pupil cannot
affine validity (affine)       sigma4 / sigma3 of the centred measurement matrix      yes
                               above 0.5: the views are not affine (a note, not
                               critical, above 0.05)
eye size (persp, metric)       a radius in mm outside 5-25 mm (no human eye)          yes
radius sigma (persp)           the radius's standard deviation exceeds the radius     yes
same view twice (persp)        two images' cameras coincide (centres within 1e-3 of   yes
                               the views' spread, turned by under 0.05 degrees): a
                               copy of one image has no parallax
prior weight (persp)           rho above 100: one prior residual outweighs 100 px     yes
                               of reprojection error, the sphere overrides the data
principal point (persp)        the observations of all images together do not        yes
                               surround the principal point (a wrong image size or
                               calibration: the centre is assumed where none is)
focal length assumed           no focal length or calibration was given               no
=============================  =====================================================  ========
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from retinalib.errors import argument
from retinalib.findings import Finding

#: p-value below which residual structure is significant.
STRUCTURE_P_VALUE = 1e-6
#: ... and the structured part's RMS (px) above which it matters.
STRUCTURE_MIN_RMS_PX = 0.05
#: Curvature (deg) outside this range means a collapsed or inverted reconstruction.
CURVATURE_RANGE_DEG = (2.0, 170.0)
#: The 95 % half-width may be at most this fraction of the estimate.
MAX_RELATIVE_HALF_WIDTH = 0.5
#: Without a stated interval (plain persp) a result is trusted only below this residual noise (px).
NO_INTERVAL_NOISE_PX = 0.05
#: sigma4 / sigma3 of W above which the affine camera model does not hold (measured on our
#: synthetic scenes: 0.03 for exact affine cameras at 1 px noise; 0.11-0.27 for the paper's
#: regime, a camera 65-160 mm away with a 6-15 degree field, relative depth 3-6 %; 0.97-0.99
#: for a camera at the eye's nodal point, the real fundus geometry).
AFFINE_RATIO_LIMIT = 0.5
#: ... and above which the result carries an informational note.
AFFINE_RATIO_NOTE = 0.05
#: Upgrade conditioning (sigma5 / sigma1 of the eq. 16 system) below which the depth scale is free.
UPGRADE_CONDITIONING_LIMIT = 1e-4
#: Radii (mm) a human globe can have (axial lengths of about 14-36 mm span it with margin).
EYE_RADIUS_RANGE_MM = (5.0, 25.0)
#: Two views closer than this fraction of the views' spread, and turned by less than DUPLICATE_VIEW_DEG, are one.
DUPLICATE_VIEW_BASELINE = 1e-3
DUPLICATE_VIEW_DEG = 0.05
#: The sphere prior's weight above which it overrides the data (rho = 1 weighs a prior residual like one pixel).
MAX_PRIOR_RHO = 100.0
#: Two distortion models fit "about as well" when their reprojection RMS differ by at most this fraction ...
LENS_MODEL_RMS_WINDOW = 0.02
#: ... and disagree when their curvatures lie more than this many of the selected one's sigma apart (and 0.5 deg).
#: Set on 2026-12-25 from 419 traced-eye, cohort and scene reconstructions, after the 27 mm traced eye of notebook
#: 08 (seed 901) came out 102 deg against 42 deg and reliable: the largest score of a right result (|z| < 2) was
#: 1.4 sigma, of the two wrong ones it flags 4.5 and 10.6 (seed 901: LDU(3), 0.92 % above the chosen LDU(2)'s RMS,
#: gives 65.5 deg against 102.1; no distortion, 1.07 % above, the same).
LENS_MODEL_SIGMAS = 3.0
#: The start screen must have tried at least this many starts (of the data's and its four relief alternatives).
MIN_STARTS_TRIED = 3


def check_convergence(converged: bool, status: str, iterations: int):
    if converged:
        return None
    return Finding("convergence", f"the solver did not converge ({status} after {iterations} iterations)")


def _design(xy: np.ndarray) -> np.ndarray:
    """Quadratic polynomial basis (m, 6) of image positions scaled to [-1, 1]."""
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    u = (xy - 0.5 * (lo + hi)) / np.maximum(0.5 * (hi - lo), 1e-9)
    x, y = u[:, 0], u[:, 1]
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)


def residual_structure(observed_px, residuals_px, visible, n_parameters_per_point: int = 3) -> dict:
    """Return how much of the residuals a smooth field per view explains, and its significance.

    For each view, the x and y residuals are regressed on a quadratic polynomial of the
    image position (6 terms each). Under a correct model the residuals are noise and this
    fit explains about its share of degrees of freedom; a wrong minimum or a model misfit
    (unmodelled distortion, non-affine views for an affine model) leaves a smooth,
    image-wide pattern. The F statistic compares the explained and unexplained variance
    over all views together. The noise level is the unexplained part (the level the fit
    itself implies), so no noise level has to be given.

    Returns ``{"f_statistic", "p_value", "structured_rms_px", "noise_rms_px"}``.
    """
    obs = np.asarray(observed_px, float)
    res = np.asarray(residuals_px, float)
    vis = np.asarray(visible, bool)
    ss_fit = ss_rest = 0.0
    df_fit = df_rest = 0
    n_res = 0
    for i in range(obs.shape[0]):
        sel = vis[i]
        m = int(sel.sum())
        if m < 12:
            continue
        a = _design(obs[i, sel])
        for c in range(2):
            r = res[i, sel, c]
            coef, *_ = np.linalg.lstsq(a, r, rcond=None)
            fitted = a @ coef
            ss_fit += float(fitted @ fitted)
            ss_rest += float((r - fitted) @ (r - fitted))
            df_fit += a.shape[1]
            df_rest += m - a.shape[1]
        n_res += 2 * m
    # The adjustment used some residual degrees of freedom: those of the points are spread
    # over the views; count them against the unexplained part (conservative).
    df_rest = max(df_rest - n_parameters_per_point * obs.shape[1], 1)
    if df_fit == 0 or ss_rest <= 0:
        structured = float(np.sqrt(ss_fit / max(n_res, 1)))
        return {"f_statistic": float("inf") if ss_fit > 0 else 0.0, "p_value": 0.0 if ss_fit > 0 else 1.0,
                "structured_rms_px": structured, "noise_rms_px": 0.0}
    f_stat = (ss_fit / df_fit) / (ss_rest / df_rest)
    p = float(stats.f.sf(f_stat, df_fit, df_rest))
    return {"f_statistic": float(f_stat), "p_value": p, "structured_rms_px": float(np.sqrt(ss_fit / n_res)),
            "noise_rms_px": float(np.sqrt(ss_rest / df_rest))}


def check_residual_structure(structure: dict):
    if structure["p_value"] < STRUCTURE_P_VALUE and structure["structured_rms_px"] > STRUCTURE_MIN_RMS_PX:
        return Finding("residual structure",
                       f"reprojection residuals have an image-wide pattern of {structure['structured_rms_px']:.2f} px "
                       f"RMS against a noise level of {structure['noise_rms_px']:.2f} px (F = "
                       f"{structure['f_statistic']:.1f}): the model does not fit (wrong minimum, unmodelled "
                       "distortion or a camera model that does not hold)")
    return None


def check_curvature_range(largest_deg: float):
    lo, hi = CURVATURE_RANGE_DEG
    if not np.isfinite(largest_deg) or largest_deg < lo:
        return Finding("curvature range", f"curvature {largest_deg:.2f} deg is at or near 0: the reconstruction "
                                          "collapsed to a plane")
    if largest_deg > hi:
        return Finding("curvature range", f"curvature {largest_deg:.2f} deg is at or near 180: the reconstruction "
                                          "is inverted or degenerate")
    return None


def check_interval(largest_deg: float, sigma_deg, residual_sigma_px: float = 0.0):
    if sigma_deg is None:  # no prior, no stated uncertainty: only exact data determine the relief
        if residual_sigma_px > NO_INTERVAL_NOISE_PX:
            return Finding("interval width", f"no uncertainty can be stated for this method (no sphere prior) and "
                                             f"the images are noisy ({residual_sigma_px:.2f} px): the relief, and so "
                                             "the curvature, may be far off; use persp-caba or persp-caba-ldu")
        return None
    if not np.isfinite(sigma_deg) or 1.96 * sigma_deg > MAX_RELATIVE_HALF_WIDTH * abs(largest_deg):
        return Finding("interval width", f"the 95 % interval of the curvature (+- {1.96 * sigma_deg:.2f} deg) is "
                                         f"too wide for the estimate {largest_deg:.2f} deg: the data barely "
                                         "determine it")
    return None


def fits_about_as_well(cost: float, best_cost: float, residual_sigma_px: float) -> bool:
    """Whether a fit of cost ``cost`` (0.5 x the sum of squared residuals, px^2) is within the chi-square noise of
    the best one: ``(cost - best_cost) / sigma^2 < 2``, sigma the residual standard deviation (px)."""
    return (cost - best_cost) / max(residual_sigma_px, 1e-12) ** 2 < 2.0


def check_competing_minima(hypotheses: list[dict], best: dict, sigma_deg, residual_sigma_px: float):
    """Flag another start that fits about as well as the best one but gives another curvature.

    A start that fits better than the chosen one, passed over because its shape is degenerate
    (:func:`~retinalib.curvature.perspective_route._lowest_plausible`), always counts as such a start when its
    curvature is 0.5 degrees or more away, also where no interval can be stated.
    """
    no_sigma = sigma_deg is None or not np.isfinite(sigma_deg)
    for h in hypotheses:
        if h["name"] == best["name"] or not np.isfinite(h.get("cost", np.nan)):
            continue
        passed_over = h["cost"] < best["cost"]
        if no_sigma and not passed_over:
            continue
        close = passed_over or fits_about_as_well(h["cost"], best["cost"], residual_sigma_px)
        far = abs(h["curvature_deg"] - best["curvature_deg"]) > (0.5 if no_sigma else max(2.0 * sigma_deg, 0.5))
        if close and far:
            return Finding("competing minima",
                           f"two starts fit the data almost equally well but give {best['curvature_deg']:.2f} and "
                           f"{h['curvature_deg']:.2f} deg ({h['name']}): the curvature is ambiguous")
    return None


def check_lens_models(per_model: dict, selected: str, sigma_deg) -> Finding | None:
    """Flag another distortion model that fits about as well as the selected one but gives another curvature.

    ``per_model``: ``{model: {"reprojection_rms_px", "curvature_deg", "plausible"}}`` of the automatic
    choice (``model_selection["per_model"]``), ``selected`` its key, ``sigma_deg`` the selected result's
    largest-chord sigma. A small radial term can trade against the depth relief: in a 27 mm traced eye
    kc = -0.005 lowered the RMS by 1.1 % and moved the curvature by 37 deg (4.5 sigma). BIC then picks
    one side by a margin the images do not support.

    >>> fits = {"none": {"reprojection_rms_px": 0.650, "curvature_deg": 65.5, "plausible": True},
    ...         "2": {"reprojection_rms_px": 0.644, "curvature_deg": 102.1, "plausible": True}}
    >>> check_lens_models(fits, "2", 8.07).check
    'lens models'
    >>> check_lens_models({**fits, "none": {**fits["none"], "reprojection_rms_px": 0.70}}, "2", 8.07) is None
    True
    """
    if sigma_deg is None or not np.isfinite(sigma_deg) or selected not in per_model:
        return None
    plausible = {m: f for m, f in per_model.items() if f.get("plausible", True)
                 and np.isfinite(f.get("curvature_deg", np.nan)) and np.isfinite(f["reprojection_rms_px"])}
    if selected not in plausible:
        return None
    rms, mine = plausible[selected]["reprojection_rms_px"], plausible[selected]["curvature_deg"]
    far = max(LENS_MODEL_SIGMAS * sigma_deg, 0.5)
    rivals = [(abs(f["curvature_deg"] - mine), m, f) for m, f in plausible.items() if m != selected
              and abs(f["reprojection_rms_px"] - rms) <= LENS_MODEL_RMS_WINDOW * min(f["reprojection_rms_px"], rms)
              and abs(f["curvature_deg"] - mine) > far]
    if not rivals:
        return None
    _, model, fit = max(rivals, key=lambda r: r[0])

    def name(m):
        return "no distortion" if m == "none" else f"distortion LDU({m})"

    return Finding("lens models", f"{name(selected)} (chosen) and {name(model)} fit the images almost equally well "
                                  f"(reprojection RMS {rms:.3f} and "
                                  f"{fit['reprojection_rms_px']:.3f} px) but give {mine:.1f} and "
                                  f"{fit['curvature_deg']:.1f} deg: the lens distortion trades against the retina's "
                                  "relief, and the images do not decide between them")


def check_start_screen(hypotheses: list[dict], n_starts: int) -> Finding | None:
    """Flag a start screen that could try fewer than :data:`MIN_STARTS_TRIED` of its ``n_starts`` starts.

    The relief alternatives (a flatter, a deeper and the mirrored retina) guard against the
    bas-relief ambiguity; one that would put points behind the camera, or whose cameras cannot be
    placed, is dropped. When most are dropped (a point triangulated far too deep skews every
    alternative), the choice of relief was not made by the data.

    >>> check_start_screen([{"name": "data"}, {"name": "relief x0.5"}], 5).check
    'start screen'
    >>> check_start_screen([{"name": "data"}, {"name": "relief x0.5"}, {"name": "relief x2"}], 5) is None
    True
    """
    tried = [h for h in hypotheses if np.isfinite(h.get("screen_cost", 0.0))]
    if len(tried) >= min(MIN_STARTS_TRIED, n_starts):
        return None
    return Finding("start screen", f"only {len(tried)} of the {n_starts} starts could be tried "
                                   f"({', '.join(h['name'] for h in tried) or 'none'}): the relief alternatives "
                                   "that guard against a flatter or deeper retina put points behind a camera or could "
                                   "not place the cameras, so the choice of relief was not made by the data")


def check_surface_side(points, center, rotation, camera_center):
    """Flag a sphere whose centre lies beyond the surface, as seen from a camera (rotation ``R``, centre ``C``).

    A retina is concave toward the camera that photographs it through the pupil: the globe
    centre is nearer the camera (in depth) than the retina. A fitted centre beyond the points
    means a mirrored relief, a wrong minimum, or a surface that is not a retina.

    >>> import numpy as np
    >>> pts = np.array([[x, y, 10.0 + 0.05 * (x * x + y * y)] for x in (-2, 0, 2) for y in (-2, 0, 2)])
    >>> check_surface_side(pts, np.array([0, 0, 0.0]), np.eye(3), np.zeros(3)) is None  # concave toward C
    True
    >>> check_surface_side(pts, np.array([0, 0, 30.0]), np.eye(3), np.zeros(3)).critical
    True
    """
    depth_points = ((np.asarray(points, float) - camera_center) @ np.asarray(rotation).T)[:, 2]
    depth_center = float(((np.asarray(center, float) - camera_center) @ np.asarray(rotation).T)[2])
    median = float(np.median(depth_points))
    if np.isfinite(depth_center) and depth_center > median:
        return Finding("surface side", f"the fitted sphere's centre lies beyond the surface as seen from the first "
                                       f"camera (depth {depth_center:.3g} against {median:.3g} for the points): the "
                                       "surface bulges toward the cameras, which a retina cannot (a mirrored relief, "
                                       "a wrong minimum, or not a retina)")
    return None


def check_upgrade(flatness: float, conditioning: float, flatness_limit: float):
    if not np.isfinite(flatness) or flatness < flatness_limit:
        return Finding("upgrade conditioning", f"the Euclidean upgrade collapsed the depth axis (flatness "
                                               f"{flatness:.1e})")
    if not np.isfinite(conditioning) or conditioning < UPGRADE_CONDITIONING_LIMIT:
        return Finding("upgrade conditioning", f"the affine views' metric constraints leave the depth scale "
                                               f"undetermined (conditioning {conditioning:.1e})")
    return None


def check_eye_size(radius_mm: float):
    """Critical when a metric radius is no human eye's (a wrong metric scale, or wrong images for it)."""
    lo, hi = EYE_RADIUS_RANGE_MM
    if not np.isfinite(radius_mm) or not lo <= radius_mm <= hi:
        return Finding("eye size", f"the fitted radius {radius_mm:.4g} mm is no human eye's ({lo:g}-{hi:g} mm): the "
                                   f"metric scale ({argument('baseline_mm')} and its {argument('baseline_images')}, or "
                                   f"{argument('camera_distance_mm')}) does not fit these images")
    return None


def check_radius_sigma(radius: float, radius_sigma):
    """Critical when the radius's standard deviation exceeds the radius: it is undetermined."""
    if radius_sigma is None or (np.isfinite(radius_sigma) and radius_sigma <= abs(radius)):
        return None
    return Finding("radius sigma", f"the radius {radius:.4g} +- {radius_sigma:.3g} is undetermined (its sigma exceeds "
                                   "it): the images barely see the surface in depth (a copy of one image, or views "
                                   "with too little parallax)")


def check_duplicate_views(rotations, centers, names):
    """Critical when two images were taken by one camera pose (a copy): their points have no parallax between them."""
    from retinalib.geometry.rotation import rotation_angle_deg

    c = np.asarray(centers, float)
    spread = float(np.ptp(c, axis=0).max()) if len(c) > 1 else 0.0
    for a in range(len(c)):
        for b in range(a):
            close = np.linalg.norm(c[a] - c[b]) <= DUPLICATE_VIEW_BASELINE * spread
            if close and rotation_angle_deg(np.asarray(rotations[a]) @ np.asarray(rotations[b]).T) < DUPLICATE_VIEW_DEG:
                return Finding("same view twice", f"images {names[b]} and {names[a]} were taken from one camera pose "
                                                  "(a copy of one image?): they add no parallax; give distinct views")
    return None


def check_principal_point(observations_px, principal_px, image_size):
    """Critical when the observations, all images together, do not surround the principal point.

    Fundus landmarks lie all round the optical axis of a field; when they all lie to one side of
    the assumed principal point, the stated image size (or the calibration) is not these images'.
    """
    xy = np.asarray(observations_px, float).reshape(-1, 2)
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) < 6:
        return None
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    c = np.asarray(principal_px, float)
    if np.all((lo <= c) & (c <= hi)):
        return None
    w, h = image_size
    return Finding("principal point", f"the observations span x {lo[0]:.0f}..{hi[0]:.0f}, y {lo[1]:.0f}..{hi[1]:.0f} px "
                                      f"and do not surround the principal point ({c[0]:.1f}, {c[1]:.1f}) of the "
                                      f"{w} x {h} px image: is that the images' size (for a correspondence table: "
                                      f"{argument('image_size')} or the sidecar's image_size) or "
                                      "their calibration?")


def check_prior_weight(rho: float):
    """Critical when the sphere prior's weight is so large that it, not the images, shapes the result."""
    if rho <= MAX_PRIOR_RHO:
        return None
    return Finding("prior weight", f"rho {rho:g} weighs the sphere prior above {MAX_PRIOR_RHO:g} px of reprojection "
                                   "error per prior residual: the prior, not the images, decides the curvature and its "
                                   "interval; use rho 1 (the default) to 10")


def check_affine_validity(singular_values):
    """Flag data whose centred measurement matrix is far from rank 3 (views not affine)."""
    sv = np.asarray(singular_values, float)
    if sv.size < 4 or sv[2] <= 0:
        return None
    ratio = float(sv[3] / sv[2])
    if ratio > AFFINE_RATIO_LIMIT:
        return Finding("affine validity", f"the views are not affine: sigma4/sigma3 of the measurement matrix is "
                                          f"{ratio:.3f} (above {AFFINE_RATIO_LIMIT}), perspective effects are as "
                                          "large as the parallax; use a persp method with the focal length")
    if ratio > AFFINE_RATIO_NOTE:
        return Finding("affine validity", f"the views are only approximately affine (sigma4/sigma3 = {ratio:.3f}); "
                                          "perspective effects bias an affine result, a persp method avoids that",
                       critical=False)
    return None
