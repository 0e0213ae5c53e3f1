"""Disparity by normalised cross-correlation and dynamic programming along scan lines (Koch 1995).

For rectified images (epipolar lines are rows) the left pixel ``x`` matches the right pixel
``x - d``. The matching cost is ``1 - NCC`` over a square window (5-7 px in the paper);
two modes build the integer disparity from it:

* ``faithful``: per scan line, dynamic programming over the left/right pixel orders with
  the ordering and uniqueness constraints and a constant occlusion cost (after Cox et al.):
  each left pixel is either matched or left-occluded, each right pixel matched or
  right-occluded; occluded left pixels get no disparity.
* ``improved`` (beyond the paper): the same cost aggregated along eight directions as in
  semi-global matching (Hirschmueller), winner-take-all, a left-right consistency check and,
  after the sub-pixel step, a speckle filter.

Both are followed by the sub-pixel least-squares affine patch matching of
:mod:`retinalib.stereo.refine`. Hot loops are compiled with numba.
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np
from numba import njit, prange

from retinalib.errors import InputError

#: Windows whose grey-level standard deviation is below this carry no match.
MIN_TEXTURE_STD = 2.0
BAD_COST = 2.0  # worst value of 1 - NCC


def to_grey(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Return a float32 grey image from grey or RGB input."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img[..., :3].astype(np.float32), cv2.COLOR_RGB2GRAY)
    if img.ndim != 2:
        raise InputError(f"{name}: expected a grey or RGB image, got shape {img.shape}")
    return img.astype(np.float32)


def check_pair(left, right, max_disparity: int):
    """Validate a rectified pair and the disparity range; return grey float32 images."""
    left_a, right_a = np.asarray(left), np.asarray(right)
    if left_a.shape != right_a.shape:
        raise InputError(f"left and right images differ in size or channels: {left_a.shape} vs {right_a.shape}")
    gl, gr = to_grey(left_a, "left"), to_grey(right_a, "right")
    if not isinstance(max_disparity, (int, np.integer)) or max_disparity <= 0:
        raise InputError(f"max disparity must be a positive integer, got {max_disparity!r}")
    if max_disparity >= gl.shape[1]:
        raise InputError(f"max disparity {max_disparity} is not smaller than the image width {gl.shape[1]}")
    return gl, gr


@njit(cache=True, parallel=True)
def _ncc_cost(cross, mu_l, sd_l, mu_r, sd_r, tex_l, tex_r, out):  # pragma: no cover - compiled
    nd, h, w = cross.shape
    for y in prange(h):
        for x in range(w):
            for d in range(nd):
                xr = x - d
                if xr < 0 or not tex_l[y, x] or not tex_r[y, xr]:
                    out[y, x, d] = 2.0
                    continue
                ncc = (cross[d, y, x] - mu_l[y, x] * mu_r[y, xr]) / max(sd_l[y, x] * sd_r[y, xr], 1e-6)
                ncc = min(max(ncc, -1.0), 1.0)
                out[y, x, d] = 1.0 - ncc


def ncc_cost_volume(left, right, max_disparity: int, window: int = 7):
    """Return the cost volume ``1 - NCC`` (H, W, D) as float32, and the mask of textured left pixels.

    Box filters of the products (one per disparity, OpenCV) make the cost O(H W D)
    whatever the window. Pixels with ``x - d < 0`` or a textureless window get
    :data:`BAD_COST`.
    """
    gl, gr = left.astype(np.float32), right.astype(np.float32)
    h, w = gl.shape
    box = (window, window)

    def mean(img):
        return cv2.boxFilter(img, cv2.CV_32F, box, borderType=cv2.BORDER_REFLECT)

    mu_l, mu_r = mean(gl), mean(gr)
    var_l = np.maximum(mean(gl * gl) - mu_l * mu_l, 0.0)
    var_r = np.maximum(mean(gr * gr) - mu_r * mu_r, 0.0)
    textured_l = var_l >= MIN_TEXTURE_STD ** 2
    textured_r = var_r >= MIN_TEXTURE_STD ** 2
    cross = np.empty((max_disparity, h, w), np.float32)
    shifted = np.empty_like(gr)
    for d in range(max_disparity):
        shifted[:, d:] = gr[:, :w - d]
        shifted[:, :d] = gr[:, :1]
        cross[d] = mean(gl * shifted)
    cost = np.empty((h, w, max_disparity), np.float32)
    _ncc_cost(cross, mu_l, np.sqrt(var_l), mu_r, np.sqrt(var_r), textured_l, textured_r, cost)
    return cost, textured_l


@njit(cache=True, parallel=True)
def _dp_scanlines(cost, occlusion):  # pragma: no cover - compiled
    h, w, nd = cost.shape
    disp = np.full((h, w), -1, np.int32)
    for y in prange(h):
        acc = np.full((w + 1, nd), np.inf, np.float32)
        move = np.zeros((w + 1, nd), np.int8)  # 0 match, 1 left occlusion, 2 right occlusion
        acc[0, 0] = 0.0
        for a in range(w + 1):
            for k in range(nd - 1, -1, -1):
                b = a - k
                if b < 0:
                    continue
                best = acc[a, k] if (a == 0 and k == 0) else np.inf
                mv = 0
                if a >= 1 and b >= 1:
                    c = acc[a - 1, k] + cost[y, a - 1, k]
                    if c < best:
                        best, mv = c, 0
                if a >= 1 and k >= 1:
                    c = acc[a - 1, k - 1] + occlusion
                    if c < best:
                        best, mv = c, 1
                if k + 1 < nd and b - 1 >= 0:
                    c = acc[a, k + 1] + occlusion
                    if c < best:
                        best, mv = c, 2
                acc[a, k] = best
                move[a, k] = mv
        a, k = w, 0
        while a > 0 or k > 0:
            mv = move[a, k]
            if mv == 0:
                disp[y, a - 1] = k
                a -= 1
            elif mv == 1:
                a -= 1
                k -= 1
            else:
                k += 1
    return disp


def dp_disparity(cost: np.ndarray, occlusion_cost: float = 0.4) -> np.ndarray:
    """Return integer disparities (H, W) by scan-line dynamic programming; -1 marks occlusions."""
    return _dp_scanlines(np.ascontiguousarray(cost, np.float32), np.float32(occlusion_cost))


@njit(cache=True, parallel=True)
def _aggregate_path(cost, out, start_y, start_x, dy, dx, p1, p2):  # pragma: no cover - compiled
    h, w, nd = cost.shape
    # paths of one direction never cross, so they run in parallel
    for s in prange(start_y.shape[0]):
        y = start_y[s]
        x = start_x[s]
        prev = np.empty(nd, np.float32)
        cur = np.empty(nd, np.float32)
        for d in range(nd):
            prev[d] = cost[y, x, d]
            out[y, x, d] += prev[d]
        y += dy
        x += dx
        while 0 <= y < h and 0 <= x < w:
            m = prev[0]
            for d in range(1, nd):
                if prev[d] < m:
                    m = prev[d]
            for d in range(nd):
                best = prev[d]
                if d > 0 and prev[d - 1] + p1 < best:
                    best = prev[d - 1] + p1
                if d + 1 < nd and prev[d + 1] + p1 < best:
                    best = prev[d + 1] + p1
                if m + p2 < best:
                    best = m + p2
                cur[d] = cost[y, x, d] + best - m
            for d in range(nd):
                prev[d] = cur[d]
                out[y, x, d] += cur[d]
            y += dy
            x += dx


def sgm_aggregate(cost: np.ndarray, p1: float = 0.1, p2: float = 0.4, directions: int = 8) -> np.ndarray:
    """Return the cost summed over ``directions`` (4 or 8) semi-global paths."""
    if directions not in (4, 8):
        raise InputError(f"directions must be 4 or 8, got {directions}")
    paths = [(0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)][:directions]
    out = np.zeros_like(cost, dtype=np.float32)
    c = np.ascontiguousarray(cost, np.float32)
    h, w, _ = c.shape
    for dy, dx in paths:
        y_edge, x_edge = (0 if dy > 0 else h - 1), (0 if dx > 0 else w - 1)
        starts = []  # every path starts on the border it enters from
        if dy != 0:
            starts += [(y_edge, x) for x in range(w)]
        if dx != 0:
            starts += [(y, x_edge) for y in range(h) if dy == 0 or y != y_edge]
        sy, sx = (np.array(v, np.int64) for v in zip(*starts))
        _aggregate_path(c, out, sy, sx, np.int64(dy), np.int64(dx), np.float32(p1), np.float32(p2))
    return out


@njit(cache=True, parallel=True)
def _left_right(agg, disp_left, tolerance):  # pragma: no cover - compiled
    h, w, nd = agg.shape
    out = disp_left.copy()
    for y in prange(h):
        disp_right = np.zeros(w, np.int32)
        for xr in range(w):  # right pixel xr sees left pixel xr + d: best d along that diagonal
            best, arg = np.inf, 0
            for d in range(nd):
                if xr + d >= w:
                    break
                if agg[y, xr + d, d] < best:
                    best, arg = agg[y, xr + d, d], d
            disp_right[xr] = arg
        for x in range(w):
            d = disp_left[y, x]
            if d < 0 or x - d < 0 or abs(disp_right[x - d] - d) > tolerance:
                out[y, x] = -1
    return out


def left_right_check(aggregated: np.ndarray, disp_left: np.ndarray, tolerance: int = 1) -> np.ndarray:
    """Return ``disp_left`` with -1 where the right image's winner-take-all disagrees by more than ``tolerance``."""
    return _left_right(np.ascontiguousarray(aggregated, np.float32), np.ascontiguousarray(disp_left, np.int32),
                       int(tolerance))


def integer_disparity(left, right, max_disparity: int, mode: str = "faithful", window: int = 7,
                      occlusion_cost: float = 0.4, p1: float = 0.1, p2: float = 0.4):
    """Return (integer disparity with -1 invalid, cost volume, textured mask) for a rectified pair."""
    if mode not in ("faithful", "improved"):
        raise InputError(f"mode must be 'faithful' or 'improved', got {mode!r}")
    if window < 3 or window % 2 == 0:
        raise InputError(f"correlation window must be odd and >= 3, got {window}")
    gl, gr = check_pair(left, right, max_disparity)
    cost, textured = ncc_cost_volume(gl, gr, max_disparity, window)
    if mode == "faithful":
        disp = dp_disparity(cost, occlusion_cost)
    else:
        agg = sgm_aggregate(cost, p1, p2)
        disp = left_right_check(agg, np.argmin(agg, axis=2).astype(np.int32))
    disp[~textured] = -1
    if not np.any(disp >= 0):
        warnings.warn("no valid matches (textureless or unrelated images): the disparity is empty", RuntimeWarning,
                      stacklevel=2)
    return disp, cost, textured


def remove_speckles(disparity: np.ndarray, max_size: int = 100, max_diff_px: float = 2.0) -> np.ndarray:
    """Return ``disparity`` with connected blobs of fewer than ``max_size`` pixels set to ``inf``.

    Blobs join neighbours differing by at most ``max_diff_px`` (OpenCV ``filterSpeckles``).
    """
    d = np.asarray(disparity, np.float32)
    fixed = np.where(np.isfinite(d), np.round(d * 16.0), -16).astype(np.int16)
    cv2.filterSpeckles(fixed, -16, int(max_size), int(round(max_diff_px * 16)))
    return np.where(fixed >= 0, d, np.inf).astype(np.float32)


def compute_disparity(left, right, max_disparity: int, mode: str = "faithful", window: int = 7,
                      refine_window: int = 9, occlusion_cost: float = 0.4, p1: float = 0.1, p2: float = 0.4,
                      subpixel: bool = True, speckle_size: int = 100, speckle_range_px: float = 2.0,
                      min_disparity: int = 0) -> np.ndarray:
    """Return the float disparity of the left image (``inf`` where invalid) for a rectified pair.

    Integer disparity by :func:`integer_disparity` (``mode`` ``faithful`` or ``improved``), a
    parabola fit of the cost, then the robust affine patch matching of
    :func:`retinalib.stereo.refine.refine_affine` with a ``refine_window`` window. The
    ``improved`` mode ends with the speckle filter of :func:`remove_speckles`, with the
    settings of the OpenCV SGBM it is compared with (100 px, 2 px); ``faithful`` has none,
    as in the paper. Disparities are searched in ``[min_disparity, min_disparity + max_disparity)``
    (the right image is shifted by ``min_disparity`` first), as for converging views.
    """
    from retinalib.stereo.refine import parabola_subpixel, refine_affine

    if min_disparity:
        right = np.asarray(right)
        if not 0 < min_disparity < right.shape[1] - max_disparity:
            raise InputError(f"min disparity {min_disparity} leaves no search range in a {right.shape[1]} px image")
        shifted = np.zeros_like(right)
        shifted[:, min_disparity:] = right[:, :right.shape[1] - min_disparity]
        out = compute_disparity(left, shifted, max_disparity, mode, window, refine_window, occlusion_cost, p1, p2,
                                subpixel, speckle_size, speckle_range_px)
        return out + np.float32(min_disparity)

    disp, cost, _ = integer_disparity(left, right, max_disparity, mode, window, occlusion_cost, p1, p2)
    if not subpixel:
        out = disp.astype(np.float32)
    else:
        start = parabola_subpixel(cost, disp)
        out, _ = refine_affine(to_grey(np.asarray(left)), to_grey(np.asarray(right)), start, refine_window)
        out = out.astype(np.float32)
    out[~np.isfinite(out) | (disp < 0)] = np.inf
    if mode == "improved" and speckle_size > 0:
        out = remove_speckles(out, speckle_size, speckle_range_px)
    return out
