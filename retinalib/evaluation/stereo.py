"""Evaluation of the dense-stereo chain as notebook 05 runs it (Koch 1995).

OpenCV baselines and flat metric rows for Middlebury pairs, a paired comparison of two
disparity maps on the pixels both match, the sub-pixel study on exact slanted planes, the
calibrated rig's figure pair with its depth and covariance (eq. 4-7), and the rendered fundus
pair rectified with its exact geometry. The notebook is a sequence of calls to these.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from retinalib.dense.depth import DepthCovariance
from retinalib.errors import InputError
from retinalib.evaluation.metrics import middlebury_metrics
from retinalib.io.images import to_grey

#: Image suffixes of a folder of chessboard pairs.
PAIR_SUFFIXES = (".jpg", ".jpeg", ".png")
#: Share of the search range the figure pair's corner disparities may use (the board's margins and the
#: background wall lie beyond the corners).
FIGURE_PAIR_MARGIN = 0.85


def _grey_u8(image) -> np.ndarray:
    return np.ascontiguousarray(to_grey(image, dtype=None), np.uint8)


def opencv_disparity(matcher, left, right) -> np.ndarray:
    """Return an OpenCV matcher's disparity of a rectified pair in px (float32, ``inf`` where invalid).

    Parameters
    ----------
    matcher : cv2.StereoMatcher
        E.g. ``cv2.StereoBM_create`` or ``cv2.StereoSGBM_create``; its output is fixed point (x 16).
    left, right : ndarray
        Rectified uint8 images, grey (H, W) or RGB (H, W, 3).

    Returns
    -------
    ndarray (H, W)
        Disparity in px; OpenCV's negative "no match" values become ``inf``.
    """
    d = matcher.compute(_grey_u8(left), _grey_u8(right)).astype(np.float32) / 16.0
    d[d < 0] = np.inf
    return d


def opencv_matchers(max_disparity: int) -> dict:
    """Return the two OpenCV baselines of notebook 05: StereoBM (block 15) and 3-way StereoSGBM.

    SGBM: block 5, P1 = 8 * 25, P2 = 32 * 25, uniqueness 10 %, speckle filter 100 px / 32
    (2 px in OpenCV's fixed point), disparities ``0 .. max_disparity - 1``.
    """
    return {"OpenCV BM": cv2.StereoBM_create(max_disparity, 15),
            "OpenCV SGBM": cv2.StereoSGBM_create(0, max_disparity, 5, 8 * 25, 32 * 25, 1, 63, 10, 100, 32,
                                                 cv2.STEREO_SGBM_MODE_SGBM_3WAY)}


def metrics_row(label: str, disparity, truth, key: str = "method", conventions=("as_bad", "filled")) -> dict:
    """Return :func:`retinalib.evaluation.metrics.middlebury_metrics` as one flat table row.

    Parameters
    ----------
    label : str
        Value of the row's first column ``key`` (e.g. the method's name).
    disparity, truth : ndarray (H, W)
        Estimate (``inf``/NaN where missing) and ground truth (px).
    conventions : tuple of str
        Which of ``"as_bad"`` (missing counts as wrong) and ``"filled"`` (background fill first)
        to keep.

    Returns
    -------
    dict
        ``{key: label, "density": .., "bad_0.5_as_bad": .., "avgerr_as_bad": .., "rms_as_bad": .., ..}``:
        bad-t in percent, avgerr and rms in px.
    """
    m = middlebury_metrics(disparity, truth)
    row = {key: label, "density": m["density"]}
    for conv in conventions:
        row.update({f"{k}_{conv}": v for k, v in m[conv].items()})
    return row


def _errors_on(estimate, truth, mask) -> np.ndarray:
    return np.abs(np.asarray(estimate, float)[mask] - np.asarray(truth, float)[mask])


def depth_edge_mask(truth, window: int = 7, jump_px: float = 2.0) -> np.ndarray:
    """Return the pixels within ``window // 2`` px of a ground-truth disparity jump of more than ``jump_px``.

    A jump is a difference above ``jump_px`` between 4-neighbours (slanted surfaces change by a
    fraction of a pixel per pixel and stay out); undefined truth next to a pixel does not count.
    """
    t = np.asarray(truth, float)
    ok = np.isfinite(t) & (t > 0)
    jump = np.zeros(t.shape, bool)
    for axis in (0, 1):
        with np.errstate(invalid="ignore"):
            diff = np.abs(np.diff(t, axis=axis)) > jump_px
        both = np.take(ok, range(t.shape[axis] - 1), axis) & np.take(ok, range(1, t.shape[axis]), axis)
        step = diff & both
        pad_lo, pad_hi = [(0, 0), (0, 0)], [(0, 0), (0, 0)]
        pad_lo[axis], pad_hi[axis] = (1, 0), (0, 1)
        jump |= np.pad(step, pad_lo) | np.pad(step, pad_hi)
    kernel = np.ones((window, window), np.uint8)
    return cv2.dilate(jump.astype(np.uint8), kernel).astype(bool)


def texture_std(image, window: int = 7) -> np.ndarray:
    """Return the grey-level standard deviation of each ``window`` x ``window`` neighbourhood (float32)."""
    g = _grey_u8(image).astype(np.float32)
    mean = cv2.boxFilter(g, cv2.CV_32F, (window, window))
    mean_sq = cv2.boxFilter(g * g, cv2.CV_32F, (window, window))
    return np.sqrt(np.maximum(mean_sq - mean * mean, 0.0))


def image_regions(image, truth, window: int = 7, jump_px: float = 2.0, strong_texture_grey: float = 20.0) -> dict:
    """Split the pixels with ground truth into depth edges, weakly and strongly textured interiors.

    Returns
    -------
    dict of str -> bool ndarray (H, W)
        ``"depth edges"`` (:func:`depth_edge_mask`), ``"weak texture"`` and ``"strong texture"``
        (interior pixels whose ``window`` neighbourhood's grey-level standard deviation is
        below / at least ``strong_texture_grey``). The three are disjoint and cover the truth.
    """
    t = np.asarray(truth, float)
    valid = np.isfinite(t) & (t > 0)
    edges = depth_edge_mask(t, window, jump_px) & valid
    strong = texture_std(image, window) >= strong_texture_grey
    return {"depth edges": edges, "weak texture": valid & ~edges & ~strong,
            "strong texture": valid & ~edges & strong}


def paired_error_rows(estimate, reference, truth, regions: dict, names=("ours", "reference"),
                      thresholds=(0.5, 2.0)) -> list[dict]:
    """Compare two disparity maps on the pixels both match, overall and per region.

    Parameters
    ----------
    estimate, reference : ndarray (H, W)
        Two disparity maps (``inf``/NaN where missing), px.
    truth : ndarray (H, W)
        Ground truth, px (finite and > 0 where defined).
    regions : dict of str -> bool ndarray
        Named pixel sets (e.g. :func:`image_regions`); a row ``"all"`` comes first.
    names : (str, str)
        Column prefixes of the two maps.

    Returns
    -------
    list of dict
        Per region: ``region``, ``share`` (of the common pixels), ``n_pixels``, then per map
        the median, 90th and 99th percentile of the absolute error (px) and the percentage of
        pixels off by more than each threshold.
    """
    t = np.asarray(truth, float)
    common = np.isfinite(estimate) & np.isfinite(reference) & np.isfinite(t) & (t > 0)
    if not common.any():
        raise InputError("the two disparity maps share no pixel with ground truth")
    rows = []
    for region, mask in {"all": np.ones(t.shape, bool), **regions}.items():
        sel = common & mask
        row = {"region": region, "share": float(sel.sum() / common.sum()), "n_pixels": int(sel.sum())}
        for name, d in zip(names, (estimate, reference), strict=True):
            err = _errors_on(d, t, sel)
            q = np.percentile(err, [50, 90, 99]) if err.size else np.full(3, np.nan)
            row.update({f"{name}_median_px": float(q[0]), f"{name}_p90_px": float(q[1]),
                        f"{name}_p99_px": float(q[2])})
            row.update({f"{name}_bad_{th:g}": float(100 * np.mean(err > th)) if err.size else float("nan")
                        for th in thresholds})
        rows.append(row)
    return rows


def subpixel_plane_rows(rng: np.random.Generator, n_planes: int, window: int = 7, refine_windows=(9, 15, 19),
                        noise_grey=(0.0, 1.0, 2.0), max_disparity: int = 32) -> list[dict]:
    """Measure the sub-pixel steps on exact slanted planes (the paper's 0.05-0.1 px claim).

    Each plane ``d0 + s_x (x - cx) + s_y (y - cy)`` (``d0`` uniform in 8-20 px, slopes in
    +-0.08) is rendered by :func:`retinalib.synthetic.stereo.slanted_plane_pair` with the grey
    noise ``noise_grey[i % len(noise_grey)]``, matched by the faithful NCC + DP with ``window``,
    then refined by a parabola and by the affine matching with each of ``refine_windows``.

    Returns
    -------
    list of dict
        Per plane: ``plane``, ``slope_x``, ``slope_y``, ``noise_grey``, ``rms_integer_px``,
        ``rms_parabola_px``, and per refine window ``rms_affine_W_px`` and
        ``rms_predicted_sigma_W_px`` (the RMS of the matching's own sigma), over the inner
        pixels (20 px margin; 40 px on the left, where ``x - d`` leaves the right image).
    """
    from retinalib.dense.matching import integer_disparity
    from retinalib.dense.options import StereoOptions
    from retinalib.dense.refine import parabola_subpixel, refine_affine
    from retinalib.synthetic.stereo import slanted_plane_pair

    rows = []
    inner = (slice(20, -20), slice(40, -20))
    rms = lambda d, truth: float(np.sqrt(np.nanmean((d - truth)[inner] ** 2)))  # noqa: E731
    for i in range(n_planes):
        slope_x, slope_y = rng.uniform(-0.08, 0.08, 2)
        noise = float(noise_grey[i % len(noise_grey)])
        left, right, truth = slanted_plane_pair(rng, d0=rng.uniform(8, 20), slope_x=slope_x, slope_y=slope_y,
                                                noise=noise)
        d_int, cost, _ = integer_disparity(left, right, StereoOptions.faithful(max_disparity=max_disparity,
                                                                               window=window))
        start = parabola_subpixel(cost, d_int)
        row = {"plane": i, "slope_x": float(slope_x), "slope_y": float(slope_y), "noise_grey": noise,
               "rms_integer_px": rms(np.where(d_int >= 0, d_int, np.nan), truth),
               "rms_parabola_px": rms(start, truth)}
        for win in refine_windows:
            refined, _, sigma_px = refine_affine(left, right, start, window=win, return_sigma=True)
            row[f"rms_affine_{win}_px"] = rms(refined, truth)
            row[f"rms_predicted_sigma_{win}_px"] = float(np.sqrt(np.nanmean(sigma_px[inner] ** 2)))
        rows.append(row)
    return rows


def calibration_pairs(folder) -> tuple[list[Path], list[Path]]:
    """Return the ``leftNN`` images of ``folder`` (.jpg, .jpeg, .png; sorted) and their ``rightNN`` partners.

    Raises ``FileNotFoundError`` when ``folder`` is not a directory, ``InputError`` when it holds
    no left image or a left image has no right partner.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder of chessboard pairs")
    lefts = sorted(p for p in folder.iterdir() if p.name.startswith("left") and p.suffix.lower() in PAIR_SUFFIXES)
    if not lefts:
        raise InputError(f"{folder}: no leftNN image ({', '.join(PAIR_SUFFIXES)})")
    rights = [p.with_name(p.name.replace("left", "right", 1)) for p in lefts]
    missing = [r.name for r in rights if not r.is_file()]
    if missing:
        raise InputError(f"{folder}: no right partner {', '.join(missing)}")
    return lefts, rights


def _rectified_points(points, k, dist, r, p) -> np.ndarray:
    pts = np.asarray(points, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(pts, k, dist, R=r, P=p).reshape(-1, 2)


def rectified_corner_disparity(rig, rect, corners_left, corners_right) -> np.ndarray:
    """Return the horizontal disparity ``x_left - x_right`` (px) of matched corners after rectification.

    Parameters
    ----------
    rig : retinalib.geometry.rig.RigCalibration
    rect : retinalib.dense.rectification.Rectification
        ``rectify(rig)``.
    corners_left, corners_right : array (N, 2) or (N, 1, 2)
        The same corners found in the original (distorted) left and right images, px.

    Returns
    -------
    ndarray (N,)
        What the dense matcher must find at those corners: it must lie in its search range.
    """
    xl = _rectified_points(corners_left, rig.k_left, rig.dist_left, rect.r_left, rect.p_left)[:, 0]
    xr = _rectified_points(corners_right, rig.k_right, rig.dist_right, rect.r_right, rect.p_right)[:, 0]
    return xl - xr


def choose_figure_pair(max_corner_disparity_px, search_range_px: int, margin: float = FIGURE_PAIR_MARGIN) -> int:
    """Return the index of the first pair whose largest corner disparity is below ``margin * search_range_px``.

    Near boards exceed the search range; the board's white margin lies beyond its corners, hence
    the margin. When no pair fits, the pair with the smallest disparity.

    >>> choose_figure_pair([120.0, 90.0, 60.0], 96)
    2
    >>> choose_figure_pair([120.0, 110.0], 96)
    1
    """
    d = np.asarray(max_corner_disparity_px, float)
    if d.ndim != 1 or d.size == 0:
        raise InputError(f"max_corner_disparity_px must be a non-empty 1-D sequence, got shape {d.shape}")
    fits = np.flatnonzero(d < margin * search_range_px)
    return int(fits[0]) if fits.size else int(np.argmin(d))


def rig_calibration_row(rig, rect, corners, source: str = "", unit: str = "") -> dict:
    """Return the rig's calibration summary row: reprojection RMS, baseline and sigmas, rectification check.

    Parameters
    ----------
    rig : RigCalibration
    rect : Rectification
        ``rectify(rig)``.
    corners : list of (corners_left, corners_right)
        Each pair's corners in the original images (the rectification check's input).
    source, unit : str
        Where the images came from; the unit of the baseline (that of the square size).

    Returns
    -------
    dict
        ``source``, ``unit``, ``rms_left_px``, ``rms_right_px``, ``rms_stereo_px``, ``baseline``,
        ``sigma_baseline``, ``sigma_rotation_mrad`` (length of the rotation vector's sigmas),
        ``rectified_vertical_disparity_rms_px`` (``y_left - y_right`` of every corner after
        rectification: 0 for a perfect rectification), ``n_views``.
    """
    from retinalib.dense.rectification import rectified_corner_offsets

    offsets = np.concatenate([rectified_corner_offsets(rig, rect, cl, cr) for cl, cr in corners])
    return {"source": source, "unit": unit, "rms_left_px": rig.rms_left_px, "rms_right_px": rig.rms_right_px,
            "rms_stereo_px": rig.rms_stereo_px, "baseline": rig.baseline, "sigma_baseline": rig.sigma_baseline,
            "sigma_rotation_mrad": float(1e3 * np.linalg.norm(rig.pose_sigma[:3])),
            "rectified_vertical_disparity_rms_px": float(np.sqrt(np.mean(offsets ** 2))), "n_views": rig.n_views}


def rectified_focal_sigma_px(rig, rect) -> float:
    """Return the rectified focal length's standard deviation (px), scaled from the left camera's fx sigma.

    The rectified camera's focal length is OpenCV's choice from the calibrated intrinsics, so a
    relative error of fx carries over to it; 0 when the rig has no intrinsic sigmas.
    """
    if rig.std_left is None or not rig.std_left[0] > 0:
        return 0.0
    return float(rect.focal_px * rig.std_left[0] / rig.k_left[0, 0])


@dataclass
class RigDepth:
    """A rectified rig pair with its dense disparity, depth and depth covariance (fig. 3 of the paper)."""

    left: np.ndarray  #: rectified left image
    right: np.ndarray  #: rectified right image
    disparity: np.ndarray  #: px, ``inf`` where invalid or below ``min_disparity_px``
    sigma_disparity_px: np.ndarray  #: the affine matching's least-squares sigma, NaN where not refined
    points: np.ndarray  #: (H, W, 3) in the baseline's unit, NaN where invalid
    covariance: np.ndarray  #: (H, W, 3, 3), eq. 6-7: each pixel's total, matching plus the rig's systematic term
    uncertainty: DepthCovariance  #: the two terms apart (the rig's is shared by every pixel)
    findings: list = field(default_factory=list)  #: the pair pipeline's checks (:func:`retinalib.dense.pair.match_pair`)

    @property
    def sigma_z(self) -> np.ndarray:
        """Standard deviation of the depth Z per pixel (the baseline's unit), both terms."""
        return np.sqrt(self.covariance[..., 2, 2])


def rig_depth(rig, rect, left_image, right_image, max_disparity: int, window: int = 7, refine_window: int = 9,
              min_disparity_px: float = 2.0) -> RigDepth:
    """Rectify one pair, match it (faithful mode) and triangulate it with its covariance (eq. 4-7).

    The pair goes through the pipeline of ``retinalib stereo``
    (:func:`retinalib.dense.pair.match_pair`: rectification with ``rect``, the pair's checks,
    the dense match with its sigma); its findings are kept in :attr:`RigDepth.findings`.

    Parameters
    ----------
    rig : RigCalibration
        Supplies the rig's parameters and their joint covariance.
    rect : Rectification
        ``rectify(rig)``.
    left_image, right_image : ndarray
        The pair as taken (distorted, not rectified), grey or RGB.
    max_disparity : int
        Search range of :func:`retinalib.dense.matching.compute_disparity` (px).
    window, refine_window : int
        Correlation and affine-matching windows (px).
    min_disparity_px : float
        Disparities below it are dropped: the depth is unbounded there.

    Returns
    -------
    RigDepth
        The covariance propagates each pixel's matching sigma and the rig's joint covariance
        (relative pose and both cameras' intrinsics: one error shared by the whole map) to first
        order (:func:`retinalib.dense.depth.rig_depth_covariance`).
    """
    from retinalib.dense.depth import rig_depth_covariance, triangulate_rectified
    from retinalib.dense.options import StereoOptions
    from retinalib.dense.pair import match_pair

    options = StereoOptions.faithful(max_disparity=max_disparity, window=window, refine_window=refine_window)
    pair = match_pair(left_image, right_image, options, rig, rectification=rect)
    d = np.array(pair.disparity)
    d[d < min_disparity_px] = np.inf
    sigma_d = np.where(np.isfinite(d), pair.sigma_px, np.nan)
    pts = triangulate_rectified(d, rect.focal_px, rect.baseline, (rect.p_left[0, 2], rect.p_left[1, 2]))
    uncertainty = rig_depth_covariance(rig, rect, d, sigma_d)
    return RigDepth(pair.left, pair.right, d, sigma_d, pts, uncertainty.total(), uncertainty, pair.findings)


def depth_sigma_exponent(depth, sigma_z, sigma_disparity_px) -> float:
    """Return the slope of log(sigma_Z / sigma_d) against log(Z) over the valid pixels.

    Eq. 6's disparity term is ``sigma_Z = Z^2 sigma_d / (f B)``: dividing out each pixel's
    matching sigma leaves ``Z^2`` times a constant, so the slope is 2 when that term dominates.
    """
    z, sz, sd = (np.asarray(a, float).ravel() for a in (depth, sigma_z, sigma_disparity_px))
    ok = np.isfinite(z) & np.isfinite(sz) & np.isfinite(sd) & (z > 0) & (sz > 0) & (sd > 0)
    if ok.sum() < 2 or np.ptp(np.log(z[ok])) == 0:
        raise InputError("need valid pixels at two or more depths to fit the exponent")
    return float(np.polyfit(np.log(z[ok]), np.log(sz[ok] / sd[ok]), 1)[0])


def nominal_min_disparity(rect, distance_mm: float = 18.0) -> int:
    """Return the smallest disparity (px) of a point ``distance_mm`` from the cameras: ``floor(f B / Z)``.

    For converging fundus views the search starts there; the default is the nominal eye's
    retina seen from the nodal point (12 mm globe radius + 5 mm nodal offset) with 1 mm margin.
    """
    if not distance_mm > 0:
        raise InputError(f"distance_mm must be positive, got {distance_mm!r}")
    return int(rect.focal_px * rect.baseline / distance_mm)


@dataclass
class FundusPairEvaluation:
    """The rendered fundus pair rectified with its exact geometry, the modes' disparities and their metrics."""

    left: np.ndarray  #: rectified left view (RGB)
    right: np.ndarray  #: rectified right view (RGB)
    truth: np.ndarray  #: the renderer's exact disparity, ``inf`` outside the aperture
    visible: np.ndarray  #: aperture pixels whose match ``x - d`` lies inside the right image
    min_disparity_px: int
    maps: dict  #: mode -> disparity (px, ``inf`` where none)
    rows: list  #: one :func:`metrics_row` (as bad) per mode, with ``visible_in_right_view``


def fundus_pair_evaluation(fundus, seed: int, max_disparity: int, windows: dict, refine_window: int = 9,
                           views=(0, 1), distance_mm: float = 18.0, aperture_grey: float = 30.0
                           ) -> FundusPairEvaluation:
    """Rectify a rendered fundus pair with its exact rig, match it in each mode and score it against the truth.

    Parameters
    ----------
    fundus : retinalib.synthetic.fundus.FundusEye
    seed : int
        View ``views[i]`` is rendered with ``np.random.default_rng(seed + i)``.
    max_disparity : int
        Search range above :func:`nominal_min_disparity` (px).
    windows : dict of str -> int
        Correlation window per mode (``"faithful"``, ``"improved"``).
    aperture_grey : float
        A rectified left pixel is inside the aperture when its RGB sum exceeds this.

    Returns
    -------
    FundusPairEvaluation
        Rows hold ``mode``, ``visible_in_right_view`` (share of the aperture whose match lies in
        the right image: no matcher can do better), ``density`` and the metrics with missing
        disparities counted as bad.
    """
    from retinalib.dense.matching import compute_disparity
    from retinalib.dense.options import StereoOptions
    from retinalib.dense.rectification import rectify, rectify_pair
    from retinalib.synthetic.fundus import stereo_rig, true_rectified_disparity

    rect = rectify(stereo_rig(fundus, *views))
    images = [fundus.render(v, np.random.default_rng(seed + i)) for i, v in enumerate(views)]
    left, right = rectify_pair(rect, *images)
    truth = true_rectified_disparity(fundus, rect, *views)
    truth = np.where(np.isfinite(truth) & (left.sum(axis=2) > aperture_grey), truth, np.inf)
    visible = np.isfinite(truth) & (np.arange(truth.shape[1])[None, :] - truth >= 0)
    share = float(visible.sum() / np.isfinite(truth).sum())
    d_min = nominal_min_disparity(rect, distance_mm)
    maps, rows = {}, []
    for mode, window in windows.items():
        options = StereoOptions.preset(mode, max_disparity=max_disparity, window=window, refine_window=refine_window,
                                       min_disparity=d_min)
        maps[mode] = compute_disparity(left, right, options).disparity
        row = metrics_row(mode, maps[mode], truth, key="mode", conventions=("as_bad",))
        rows.append({"mode": mode, "visible_in_right_view": share, **{k: v for k, v in row.items() if k != "mode"}})
    return FundusPairEvaluation(left, right, truth, visible, d_min, maps, rows)


def missing_share_of_bad(disparity, truth, threshold_px: float = 0.5) -> float:
    """Return the share of the filled map's bad pixels (error above ``threshold_px``) that had no estimate.

    Middlebury's "filled" convention fills missing disparities from the background before
    counting; this says how much of the filled bad-t the fill, not the matcher, is responsible for.
    """
    from retinalib.evaluation.metrics import fill_invalid_disparities

    d, t = np.asarray(disparity, float), np.asarray(truth, float)
    valid = np.isfinite(t) & (t > 0)
    with np.errstate(invalid="ignore"):
        bad = valid & ~(np.abs(fill_invalid_disparities(d) - t) <= threshold_px)
    if not bad.any():
        return 0.0
    return float((bad & ~np.isfinite(d)).sum() / bad.sum())


#: The improved mode's design choices, each undone on its own: label -> StereoOptions changes.
IMPROVED_ABLATIONS = {"uniform affine window (not Gaussian)": {"refine_weighting": "uniform"},
                      "constant P2 (not lowered at edges)": {"p2_edge_grey": 0.0},
                      "correlation window 7 (not 5)": {"window": 7}}


def improved_ablation_rows(left, right, truth, max_disparity: int, window: int = 5, refine_window: int = 9,
                           ablations: dict | None = None) -> list[dict]:
    """Return one :func:`metrics_row` per variant of the improved mode (default :data:`IMPROVED_ABLATIONS`).

    Parameters
    ----------
    left, right, truth : ndarray
        A rectified pair and its ground-truth disparity (px).
    max_disparity, window, refine_window : int
        As for :func:`retinalib.dense.matching.compute_disparity` in the improved mode; a
        variant's options override them.
    ablations : dict of str -> dict, optional
        Label -> :class:`~retinalib.dense.options.StereoOptions` fields that differ from the improved preset.

    Returns
    -------
    list of dict
        Rows keyed ``variant``, with both the "as bad" and the "filled" metrics.
    """
    from retinalib.dense.matching import compute_disparity
    from retinalib.dense.options import StereoOptions

    rows = []
    base = StereoOptions.improved(max_disparity=max_disparity, window=window, refine_window=refine_window)
    for label, changes in (IMPROVED_ABLATIONS if ablations is None else ablations).items():
        d = compute_disparity(left, right, base.replace(**changes)).disparity
        rows.append(metrics_row(label, d, truth, key="variant"))
    return rows
