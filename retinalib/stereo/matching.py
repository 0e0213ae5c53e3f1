"""Disparity by normalised cross-correlation and dynamic programming along scan lines (Koch 1995).

For rectified images (epipolar lines are rows) the left pixel ``x`` matches the right pixel
``x - d``. The matching cost is ``1 - NCC`` over a square window (5-7 px in the paper);
two modes build the integer disparity from it:

* ``faithful``: per scan line, dynamic programming over the left/right pixel orders with
  the ordering and uniqueness constraints and a constant occlusion cost (after Cox et al.):
  each left pixel is either matched or left-occluded, each right pixel matched or
  right-occluded; occluded left pixels get no disparity.
* ``improved`` (beyond the paper): the same cost aggregated along eight directions as in
  semi-global matching (Hirschmueller, with P2 lowered across intensity edges),
  winner-take-all, a left-right consistency check and, after the sub-pixel step, a speckle
  filter.

Both are followed by the sub-pixel least-squares affine patch matching of
:mod:`retinalib.stereo.refine` (Gaussian-weighted window in ``improved``). Hot loops are
compiled with numba; each parallel kernel forks once (one task per block of rows, or one
per SGM sweep). The improved mode's integer stage works on costs quantised to int16
(:data:`COST_SCALE`), as OpenCV's SGBM does, so that sixteen disparities share a vector.
"""

from __future__ import annotations

import threading
import warnings

import cv2
import numpy as np
from numba import njit, prange
from numba.extending import overload

from retinalib import validation as check
from retinalib.errors import InputError
from retinalib.stereo.options import PRESETS, StereoOptions
from retinalib.stereo.refine import parabola_subpixel, refine_affine

#: Windows whose grey-level standard deviation is below this carry no match.
MIN_TEXTURE_STD = 2.0
BAD_COST = 2.0  # worst value of 1 - NCC
#: Default correlation window of each mode (from the presets).
CORRELATION_WINDOW = {mode: preset["window"] for mode, preset in PRESETS.items()}


def _check_image(image, name: str) -> np.ndarray:
    """Return ``image`` as an array of real numbers: grey (H, W) or colour (H, W, 3 or 4), non-empty, finite."""
    img = check.as_real_array(image, name, dtype=None)
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (3, 4))):
        raise InputError(f"{name}: expected a grey or RGB image, got shape {img.shape}")
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise InputError(f"{name}: the image is empty, shape {img.shape}")
    if img.dtype.kind == "f" and not np.isfinite(img).all():
        y, x = np.argwhere(~np.isfinite(img))[0][:2]
        raise InputError(f"{name}: non-finite pixel {img[y, x]} at row {y}, column {x} "
                         f"({int((~np.isfinite(img)).sum())} non-finite values)")
    return img


def to_grey(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Return a float32 grey image from grey or RGB input (checked by :func:`_check_image`)."""
    img = _check_image(image, name)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img[..., :3].astype(np.float32), cv2.COLOR_RGB2GRAY)
    if img.ndim != 2:
        raise InputError(f"{name}: expected a grey or RGB image, got shape {img.shape}")
    return img.astype(np.float32)


def check_pair(left, right, max_disparity: int):
    """Validate a rectified pair and the disparity range; return grey float32 images."""
    left_a, right_a = _check_pair_shapes(left, right)
    gl, gr = to_grey(left_a, "left"), to_grey(right_a, "right")
    if not check.is_int(max_disparity) or max_disparity <= 0:
        raise InputError(f"max_disparity must be a positive integer, got {max_disparity!r}")
    if max_disparity >= gl.shape[1]:
        raise InputError(f"max_disparity {max_disparity} is not smaller than the image width {gl.shape[1]}")
    return gl, gr


def _check_pair_shapes(left, right):
    left_a, right_a = _check_image(left, "left"), _check_image(right, "right")
    if left_a.shape != right_a.shape:
        raise InputError(f"left and right images differ in size or channels: {left_a.shape} vs {right_a.shape}")
    return left_a, right_a


def _check_fits(shape, max_disparity: int, window: int, what: str = "window") -> None:
    """Refuse an image too small for a ``window`` x ``window`` correlation over ``max_disparity`` disparities."""
    h, w = shape[:2]
    if window > h or window > w:
        raise InputError(f"{what} {window} is larger than the {w} x {h} image")
    if max_disparity + window > w:
        raise InputError(f"the {w} px wide image is too narrow for max_disparity {max_disparity} and {what} "
                         f"{window}: the width must be at least max_disparity + {what} = {max_disparity + window}")


def _check_cost(cost, name: str = "cost") -> np.ndarray:
    c = check.as_real_array(cost, name, dtype=None)
    if c.ndim != 3 or 0 in c.shape:
        raise InputError(f"{name} must be a non-empty cost volume (H, W, D), got shape {c.shape}")
    return c


@njit(cache=True, parallel=True, fastmath=True)
def _ncc_cost(lp, rp, mu_l, isd_l, a_r, b_r, e_r, radius, nd, scale, half, cols, accs, refresh,
              out):  # pragma: no cover - compiled
    """``(1 - NCC) * scale + half`` for every (y, x, d) from images padded by ``radius`` (``rp`` by ``nd`` more on the left).

    Rows are split into blocks, one per task (a single fork and join); a block keeps, per
    column and disparity, the sums of L * R(x - d) over the window's rows (float64, updated
    by one row in and one out), then runs a sum along the row, so each cost is O(1) whatever
    the window. The innermost loops run over the disparity, so they vectorise and write
    ``out`` in its own order. The images are centred on their mean so the correlation's small
    differences survive float32. ``isd_l`` is 1/std, or 0 for a textureless window; per right
    pixel ``a_r`` = 1 / (n std_r), ``b_r`` = mu_r / std_r and ``e_r`` = 0, or all 0 and ``e_r``
    = -1 where it is textureless or outside (NCC -1 gives :data:`BAD_COST`). ``out`` is
    float32 (scale 1, half 0) or int16 (quantised: the store truncates ``+ half``). The
    running sums are kept in ``cols`` and ``accs`` (one per block): float64 for the float32
    volume; float32 for the int16 one, recomputed every ``refresh`` rows and columns so that
    the drift stays below the quantum (measured on Motorcycle: 0.5 % of the costs differ by
    one unit from the float64 sums, none by more; 17 % less time). Rejected: the sums over the
    window formed directly (2 ``window`` multiply-adds per cost) were 1.7x slower.
    """
    h, w = mu_l.shape
    wp = w + 2 * radius
    bad = np.float32(BAD_COST * scale + half)
    n_blocks = cols.shape[0]
    for blk in prange(n_blocks):
        y0 = blk * h // n_blocks
        y1 = (blk + 1) * h // n_blocks
        col = cols[blk]
        acc = accs[blk]
        acc32 = np.empty(nd, np.float32)
        for y in range(y0, y1):
            # R(x - d) sits at x + nd - d of the padded rows; unsigned indices spare numba's test for
            # negative ones, so that these reversed loads vectorise
            if (y - y0) % refresh == 0:  # column sums of the window's rows, from scratch
                col[:] = 0.0
                for v in range(2 * radius + 1):
                    r_row = rp[y + v]
                    for xp in range(wp):
                        lv = lp[y + v, xp]
                        base = np.uint64(xp + nd)
                        for d in range(nd):
                            col[xp, d] += lv * r_row[base - np.uint64(d)]
            else:  # one row in, one row out
                y_in, y_out = y + 2 * radius, y - 1
                r_in, r_out = rp[y_in], rp[y_out]
                for xp in range(wp):
                    l_in, l_out = lp[y_in, xp], lp[y_out, xp]
                    base = np.uint64(xp + nd)
                    for d in range(nd):
                        col[xp, d] += l_in * r_in[base - np.uint64(d)] - l_out * r_out[base - np.uint64(d)]
            a_row, b_row, e_row = a_r[y], b_r[y], e_r[y]
            acc[:] = 0.0
            for xp in range(2 * radius):
                for d in range(nd):
                    acc[d] += col[xp, d]
            for x in range(w):
                if x % refresh == 0 and x > 0:
                    acc[:] = 0.0
                    for u in range(2 * radius):
                        for d in range(nd):
                            acc[d] += col[x + u, d]
                for d in range(nd):
                    acc[d] += col[x + 2 * radius, d]
                    acc32[d] = acc[d]
                m_l, i_l = mu_l[y, x], isd_l[y, x]
                o = out[y, x]
                if i_l > 0.0:
                    base = np.uint64(x + nd)
                    for d in range(nd):  # ncc = (mean(L R) - mu_l mu_r) / (std_l std_r); a, b, e: see below
                        j = base - np.uint64(d)
                        ncc = i_l * (acc32[d] * a_row[j] - m_l * b_row[j]) + e_row[j]
                        o[d] = (np.float32(1.0) - min(max(ncc, np.float32(-1.0)), np.float32(1.0))) * scale + half
                else:
                    o[:] = bad
                for d in range(nd):
                    acc[d] -= col[x, d]


@njit(cache=True, parallel=True)
def _ncc_stats(mu_l, sq_l, mu_r, sq_r, n, min_var, isd_l, a_r, b_r, e_r):  # pragma: no cover - compiled
    """Window statistics for :func:`_ncc_cost` from the window means of I and I^2 (one pass, no temporaries)."""
    h, w = mu_l.shape
    nd = a_r.shape[1] - w
    for y in prange(h):
        for x in range(w):
            var = sq_l[y, x] - mu_l[y, x] * mu_l[y, x]
            isd_l[y, x] = np.float32(1.0) / np.sqrt(var) if var >= min_var else np.float32(0.0)
        for x in range(nd):
            a_r[y, x], b_r[y, x], e_r[y, x] = 0.0, 0.0, -1.0
        for x in range(w):
            var = sq_r[y, x] - mu_r[y, x] * mu_r[y, x]
            i = np.float32(1.0) / np.sqrt(var) if var >= min_var else np.float32(0.0)
            a_r[y, x + nd] = i / n
            b_r[y, x + nd] = mu_r[y, x] * i
            e_r[y, x + nd] = 0.0 if var >= min_var else -1.0


def ncc_cost_volume(left, right, max_disparity: int, window: int = 7):
    """Return the cost volume ``1 - NCC`` (H, W, D) as float32, and the mask of textured left pixels.

    Running sums over the window (numba, :func:`_ncc_cost`) make the cost O(H W D) whatever
    the window. Pixels with ``x - d < 0`` or a textureless window (std below
    :data:`MIN_TEXTURE_STD`) get :data:`BAD_COST`. Image borders are reflected.
    """
    return _ncc_volume(left, right, max_disparity, window, None)


def _ncc_volume(left, right, max_disparity: int, window: int, scale):
    """:func:`ncc_cost_volume` as float32 (``scale`` None) or as int16 ``round((1 - NCC) * scale)``."""
    left, right = _check_pair_shapes(left, right)
    if left.ndim != 2:
        raise InputError(f"left and right must be grey images (H, W), got shape {left.shape}")
    window = check.odd_window(window, "window")
    if not check.is_int(max_disparity) or not 0 < max_disparity < left.shape[1]:
        raise InputError(f"max_disparity must be a positive integer below the image width {left.shape[1]}, "
                         f"got {max_disparity!r}")
    if window > min(left.shape):
        raise InputError(f"window {window} is larger than the {left.shape[1]} x {left.shape[0]} image")
    offset = 0.5 * (float(np.mean(left)) + float(np.mean(right)))  # NCC ignores a common offset
    gl = np.ascontiguousarray(left, np.float32) - np.float32(offset)
    gr = np.ascontiguousarray(right, np.float32) - np.float32(offset)
    r = window // 2

    def mean(img):
        return cv2.boxFilter(img, cv2.CV_32F, (window, window), borderType=cv2.BORDER_REFLECT)

    mu_l, mu_r = mean(gl), mean(gr)
    h, w = gl.shape
    isd_l = np.empty((h, w), np.float32)
    # per right pixel, padded by max_disparity columns on the left (there x - d < 0: no match)
    a_r, b_r, e_r = (np.empty((h, w + max_disparity), np.float32) for _ in range(3))
    _ncc_stats(mu_l, mean(gl * gl), mu_r, mean(gr * gr), np.float32(window * window),
               np.float32(MIN_TEXTURE_STD ** 2), isd_l, a_r, b_r, e_r)
    textured_l = isd_l > 0.0
    lp = cv2.copyMakeBorder(gl, r, r, r, r, cv2.BORDER_REFLECT)
    # the right image also gets max_disparity replicated columns on the left: R(x - d) never leaves it
    rp = cv2.copyMakeBorder(gr, r, r, r + max_disparity, r, cv2.BORDER_REFLECT)
    cost = np.empty((gl.shape[0], gl.shape[1], max_disparity), np.float32 if scale is None else np.int16)
    n_blocks = min(h, 16)
    acc_type = np.float64 if scale is None else np.float32  # see _ncc_cost
    cols = np.empty((n_blocks, w + 2 * r, max_disparity), acc_type)
    accs = np.empty((n_blocks, max_disparity), acc_type)
    _ncc_cost(lp, rp, mu_l, isd_l, a_r, b_r, e_r, r, max_disparity, np.float32(1.0 if scale is None else scale),
              np.float32(0.0 if scale is None else 0.5), cols, accs, h + w if scale is None else 16, cost)
    return cost, textured_l


@njit(cache=True, parallel=True)
def _dp_scanlines(cost, occlusion):  # pragma: no cover - compiled
    """Scan-line DP over (left pixel a, disparity k), right pixel b = a - k (Cox et al.; ties: match, left, right).

    ``acc[a, k]`` is the least cost of matching the first ``a`` left and ``b`` right pixels;
    a step matches (a - 1, b - 1), occludes left pixel a - 1 (from (a - 1, k - 1)) or right
    pixel b - 1 (from (a, k + 1)). Per column ``a`` the first two, which read only column
    a - 1, run as one vectorised loop over k; the right occlusion is a chain down k.
    Unreachable states (b < 0) hold inf, so no step needs a bounds test. One task per block
    of rows, each with its own buffers.
    """
    h, w, nd = cost.shape
    disp = np.full((h, w), -1, np.int32)
    n_blocks = min(h, 16)
    inf = np.float32(np.inf)
    for blk in prange(n_blocks):
        acc = np.empty((w + 1, nd), np.float32)
        move = np.empty((w + 1, nd), np.int8)  # 0 match, 1 left occlusion, 2 right occlusion
        for y in range(blk * h // n_blocks, (blk + 1) * h // n_blocks):
            acc[0, :] = inf
            acc[0, 0] = 0.0
            move[0, :] = 0
            for a in range(1, w + 1):
                prev, cur, mv = acc[a - 1], acc[a], move[a]
                c = cost[y, a - 1]
                kmax = min(a, nd - 1)
                cur[0] = prev[0] + c[0]  # k = 0: only a match
                mv[0] = 0
                for k in range(1, kmax + 1):
                    m = prev[k] + c[k]  # inf where k = a (b = 0: nothing to match)
                    left = prev[k - 1] + occlusion
                    better = left < m
                    cur[k] = left if better else m
                    mv[k] = 1 if better else 0
                for k in range(kmax + 1, nd):
                    cur[k] = inf
                    mv[k] = 0
                r = cur[kmax]
                for k in range(kmax - 1, -1, -1):  # right occlusion: (a, k + 1) -> (a, k)
                    r = r + occlusion
                    t = cur[k]
                    if r < t:
                        cur[k] = r
                        mv[k] = 2
                    else:
                        r = t
            a, k = w, 0
            while a > 0 or k > 0:
                m = move[a, k]
                if m == 0:
                    disp[y, a - 1] = k
                    a -= 1
                elif m == 1:
                    a -= 1
                    k -= 1
                else:
                    k += 1
    return disp


def dp_disparity(cost: np.ndarray, occlusion_cost: float = 0.4) -> np.ndarray:
    """Return integer disparities (H, W) by scan-line dynamic programming; -1 marks occlusions."""
    cost = _check_cost(cost)
    occlusion_cost = check.non_negative_float(occlusion_cost, "occlusion_cost")
    return _dp_scanlines(np.ascontiguousarray(cost, np.float32), np.float32(occlusion_cost))


#: Improved mode: int16 cost units per unit of ``1 - NCC`` (its range [0, 2] becomes 0..2047). The
#: sum of eight paths stays below 8 * (2047 + P2) < 2**15 for P2 up to 1.9.
COST_SCALE = 1023.5


@njit(cache=True, parallel=True)
def _p2_maps(guide, p1, p2, tau, half, out):  # pragma: no cover - compiled
    """P2 for each step between neighbours (Hirschmueller's lowering across intensity edges), padded by 1.

    ``out[k, y + 1, x + 1]`` belongs to the step between (y, x) and its neighbour above-left
    (k = 2), above (1), above-right (3) or left (0): ``max(P1, P2 / (1 + |dI| / tau))``, or P2
    where ``tau`` is 0 or the neighbour lies outside; ``+ half`` before an integer store rounds.
    """
    h, w = guide.shape
    dys = (0, -1, -1, -1)
    dxs = (-1, 0, -1, 1)
    for k in prange(4):
        out[k] = p2 + half
        if tau <= 0.0:
            continue
        for y in range(h):
            yq = y + dys[k]
            if yq < 0:
                continue
            for x in range(w):
                xq = x + dxs[k]
                if 0 <= xq < w:
                    g = np.float32(abs(guide[y, x] - guide[yq, xq]))
                    out[k, y + 1, x + 1] = max(p1, p2 / (np.float32(1.0) + g / tau)) + half


def _like(x, ref):
    """``x`` as the type of ``ref``; compiled, it truncates to int16 so that 16-bit lanes stay 16-bit."""
    return type(ref)(x)


@overload(_like, inline="always")
def _like_compiled(x, ref):
    cast = ref
    return lambda x, ref: cast(x)


@njit(cache=True, inline="always", fastmath=True)
def _path(prev, cost_here, cur, p1, t, m):  # pragma: no cover - compiled
    """One step of a semi-global path (Hirschmueller eq. 13); returns the minimum of ``cur``.

    ``prev`` and ``cur`` are padded by one large value on each side of the disparity axis,
    ``m`` is the minimum of ``prev`` and ``t`` = ``m`` + P2. Minima as comparisons and sums
    truncated by :func:`_like` keep int16 volumes in 16-bit vector lanes (numba would widen
    them to int64: measured 3.5x slower).
    """
    nd = cost_here.shape[0]
    b = prev[0]
    for d in range(1, nd + 1):
        lo = prev[d - 1]
        hi = prev[d + 1]
        a = lo if lo < hi else hi
        a = _like(a + p1, a)
        e = prev[d]
        a = e if e < a else a
        a = a if a < t else t
        v = _like(cost_here[d - 1] + a - m, a)
        cur[d] = v
        b = b if b < v else v
    return b


@njit(cache=True, parallel=True, fastmath=True)
def _sgm_sweeps(cost, p1, p2map, diagonals, bufs, mins, phase, half_sums, out, wta, tolerance, best_r, arg_r,
                disp):  # pragma: no cover - compiled
    """Semi-global paths (Hirschmueller eq. 13) in two sweeps that run at once, one per thread.

    Job 0 sweeps down the image, left to right, with the paths arriving from the left,
    above-left, above and above-right; job 1 up, right to left, with the other four (with
    ``diagonals`` False only the horizontal and vertical ones). Each visits every pixel once
    and computes all its paths from the same cost vector, keeping only the previous row per
    path (``bufs``, padded by one column on each side that stays 0: a path entering there
    starts from the pixel's own cost, and by one disparity on each side holding a large value
    that no minimum takes; ``mins`` keeps each buffered vector's minimum).

    The sweeps meet in the middle, so the call runs twice. ``phase`` 0: each job sweeps its
    first half of the image (job 0 the top, job 1 the bottom) and stores its sums in
    ``half_sums``. ``phase`` 1: each goes on through the other half, where the other job's
    sums are complete: it adds them and writes the total to ``out`` (may be ``cost``: each
    pixel's costs are read before its total is written); with ``wta`` also the winner-take-all
    and the left-right check of each row it finishes (``disp``: the left winner, the first
    minimum over d, or -1 where the right image's winner for x - d, the first minimum along
    that diagonal, differs by more than ``tolerance``, as :func:`left_right_check`). No pass
    over the volume follows and half of the partial sums are never stored. Works alike on
    float32 and int16 volumes.
    """
    h, w, nd = cost.shape
    split = h // 2
    for job in prange(2):
        s = 1 if job == 0 else -1
        k = 0 if job == 0 else 1  # the P2 map is indexed at the later pixel of each step in raster order
        buf = bufs[job]
        mn = mins[job]
        br = best_r[job]
        ar = arg_r[job]
        first = split if job == 0 else h - split  # rows of the first phase
        i0, i1 = (0, first) if phase == 0 else (first, h)
        for i in range(i0, i1):
            y = i if s == 1 else h - 1 - i
            pr = i % 2  # rows 0-1: vertical, 2-3: diagonal from x - s, 4-5: diagonal from x + s
            cu = 1 - pr
            hp, hc = 6, 7  # rows 6-7: horizontal; row 8 stays 0 (a path's start)
            top = br[0]
            for j in range(w):
                x = j if s == 1 else w - 1 - j
                xi = x + 1
                ph_row = buf[8, 1] if j == 0 else buf[hp, 1]
                mh = mn[hp, 1] if j > 0 else mn[8, 1]
                th = _like(mh + p2map[0, y + 1, xi + k], mh)
                pv, mv = buf[pr, xi], mn[pr, xi]
                tv = _like(mv + p2map[1, y + 1 + k, xi], mv)
                cv, ch = buf[cu, xi], buf[hc, 1]
                c = cost[y, x]
                hs = half_sums[y, x]
                bv = _path(pv, c, cv, p1, tv, mv)
                bh = _path(ph_row, c, ch, p1, th, mh)
                if diagonals:
                    ca, cb = buf[2 + cu, xi], buf[4 + cu, xi]
                    ma, mb = mn[2 + pr, xi - s], mn[4 + pr, xi + s]
                    mn[2 + cu, xi] = _path(buf[2 + pr, xi - s], c, ca, p1, _like(ma + p2map[2, y + 1 + k, xi + k], ma),
                                           ma)
                    mn[4 + cu, xi] = _path(buf[4 + pr, xi + s], c, cb, p1, _like(mb + p2map[3, y + 1 + k, xi - k], mb),
                                           mb)
                else:  # zero paths (row 8) in their place
                    ca, cb = buf[8, 0], buf[8, 0]
                mn[cu, xi] = bv
                mn[hc, 1] = bh
                hp, hc = hc, hp
                if phase == 0:
                    for d in range(nd):
                        hs[d] = ch[d + 1] + cv[d + 1] + ca[d + 1] + cb[d + 1]
                    continue
                o = out[y, x]
                m = top
                for d in range(nd):
                    v = _like(ch[d + 1] + cv[d + 1] + ca[d + 1] + cb[d + 1] + hs[d], top)
                    o[d] = v
                    m = m if m < v else v
                if not wta:
                    continue
                arg = 0
                for d in range(nd):
                    if o[d] == m:
                        arg = d
                        break
                disp[y, x] = arg
                # left pixel x is right pixel x - d's candidate d, kept at index x - d + nd (unsigned:
                # numba then drops its negative-index test, and the loop vectorises). Job 0 meets the
                # candidates of a right pixel in increasing d, job 1 in decreasing d: "<" and "<=" both
                # keep the first minimum.
                base = np.uint64(x + nd)
                for d in range(min(nd, x + 1)):
                    ii = base - np.uint64(d)
                    v = o[d]
                    old = br[ii]
                    better = v < old if s == 1 else v <= old
                    br[ii] = v if better else old
                    ar[ii] = _like(d, ar[0]) if better else ar[ii]
            if phase == 1 and wta:
                for x in range(w):
                    d = disp[y, x]
                    if x - d < 0 or abs(ar[x - d + nd] - d) > tolerance:
                        disp[y, x] = -1
                for x in range(w + nd):
                    br[x] = top
                    ar[x] = 0


#: The scratch volume of the SGM sweeps (:func:`_sgm_sweeps`' ``half_sums``), kept between calls:
#: fresh memory costs its page faults (95 MB for Motorcycle with the two partial volumes of an
#: earlier version: 16 of 64 ms of the sweeps' CPU time). Only up to this size.
_SCRATCH_MAX_BYTES = 256 * 2 ** 20
_scratch_lock = threading.Lock()
_scratch: list = []


def _take_scratch(shape, dtype) -> np.ndarray:
    """An uninitialised array from the one-slot cache, or a new one (concurrent callers each get their own)."""
    with _scratch_lock:
        if _scratch and _scratch[0].shape == shape and _scratch[0].dtype == dtype:
            return _scratch.pop()
    return np.empty(shape, dtype)


def _give_scratch(arr: np.ndarray) -> None:
    if arr.nbytes <= _SCRATCH_MAX_BYTES:
        with _scratch_lock:
            _scratch[:] = [arr]


def _sgm(cost: np.ndarray, p1, p2, directions: int, guide, edge_scale: float, lr_tolerance, out=None):
    """Aggregated volume (the cost's dtype: float32 or int16) and, with ``lr_tolerance``, the checked disparity.

    For int16 costs ``p1`` and ``p2`` must already be in cost units; the edge-lowered P2 is
    rounded. The sums go to ``out`` (may be ``cost`` itself), or to a new array.
    """
    h, w, nd = cost.shape
    dtype = cost.dtype
    half = 0.5 if dtype.kind == "i" else 0.0
    # finite sentinels (the kernels use fastmath): one path's padding, and above any sum of paths
    big = np.iinfo(dtype).max // 2 if dtype.kind == "i" else 1e30
    top = np.iinfo(dtype).max if dtype.kind == "i" else 3e38
    p2map = np.empty((4, h + 2, w + 2), dtype)
    g = np.zeros((1, 1), np.float32) if guide is None else np.ascontiguousarray(guide, np.float32)
    _p2_maps(g, np.float32(p1), np.float32(p2), np.float32(edge_scale if guide is not None else 0.0),
             np.float32(half), p2map)
    bufs = np.zeros((2, 9, w + 2, nd + 2), dtype)
    bufs[:, :8, :, 0] = bufs[:, :8, :, -1] = big  # row 8: the zero path (also with zero padding)
    bufs[:, 8, 1:, 0] = bufs[:, 8, 1:, -1] = big
    mins = np.zeros((2, 9, w + 2), dtype)
    half_sums = _take_scratch((h, w, nd), dtype)
    out = np.empty_like(cost) if out is None else out
    best_r = np.full((2, w + nd), top, dtype)
    arg_r = np.zeros((2, w + nd), np.int16 if nd < 2 ** 15 else np.int32)
    wta = lr_tolerance is not None
    disp = np.empty((h, w) if wta else (1, 1), np.int32)
    p1_ = dtype.type(round(p1) if dtype.kind == "i" else p1)
    for phase in (0, 1):
        _sgm_sweeps(cost, p1_, p2map, directions == 8, bufs, mins, phase, half_sums, out, wta,
                    int(lr_tolerance) if wta else 0, best_r, arg_r, disp)
    _give_scratch(half_sums)
    return out, (disp if wta else None)


def sgm_aggregate(cost: np.ndarray, p1: float = 0.1, p2: float = 0.4, directions: int = 8, guide=None,
                  edge_scale: float = 0.0) -> np.ndarray:
    """Return the cost summed over ``directions`` (4 or 8) semi-global paths (Hirschmueller 2008).

    Two sweeps run at once, one thread each (:func:`_sgm_sweeps`): down the image with the
    paths from the left, above-left, above and above-right, and up it with the other four,
    every pixel's paths from one read of its costs; every path starts on the border it
    enters from. (Before: one parallel loop per row or column, about 1,000 forks and joins
    per call, 0.13 s turning into 2-6 s on a loaded machine.) The improved mode runs the
    same kernels on int16 costs with the winner-take-all and left-right check fused into
    the sum of the sweeps (:func:`_sgm_disparity`); this float32 entry point keeps exact
    sums for any cost. With a ``guide``
    image (the left one) and ``edge_scale`` > 0 (grey levels), the penalty for a jump is
    lowered where the path crosses an intensity edge, as Hirschmueller proposes (depth
    edges mostly lie on intensity edges): ``P2 / (1 + |I(p) - I(p - r)| / edge_scale)``,
    never below P1. On Motorcycle (improved mode with a 7 px window, 8 or 16 grey levels
    alike) this lowered filled bad-2 from 9.0 to 8.6 % and bad-0.5 from 19.5 to 19.2 %.
    """
    if not check.is_int(directions) or directions not in (4, 8):
        raise InputError(f"directions must be 4 or 8, got {directions!r}")
    cost = _check_cost(cost)
    p1 = check.non_negative_float(p1, "p1")
    p2 = check.non_negative_float(p2, "p2")
    edge_scale = check.non_negative_float(edge_scale, "edge_scale")
    if guide is not None:
        guide = check.finite_array(guide, "guide", shape=cost.shape[:2])
    agg, _ = _sgm(np.ascontiguousarray(cost, np.float32), p1, p2, directions, guide, edge_scale, None)
    return agg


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
    aggregated = _check_cost(aggregated, "aggregated")
    disp_left = check.as_real_array(disp_left, "disp_left", shape=aggregated.shape[:2], dtype=None)
    tolerance = check.non_negative_int(tolerance, "tolerance")
    kept = aggregated.dtype if aggregated.dtype in (np.float32, np.int16) else np.float32  # no copy of int16 sums
    return _left_right(np.ascontiguousarray(aggregated, kept), np.ascontiguousarray(disp_left, np.int32),
                       int(tolerance))


@njit(cache=True, parallel=True)
def _winner_take_all(agg):  # pragma: no cover - compiled
    h, w, nd = agg.shape
    out = np.empty((h, w), np.int32)
    for y in prange(h):
        for x in range(w):
            best, arg = agg[y, x, 0], 0
            for d in range(1, nd):
                if agg[y, x, d] < best:
                    best, arg = agg[y, x, d], d
            out[y, x] = arg
    return out


def _sgm_disparity(gl, gr, max_disparity: int, window: int, p1: float, p2: float, directions: int,
                   edge_scale: float, lr_tolerance: int):
    """Improved mode's integer stage: (aggregated volume, textured mask, left-right checked disparity).

    The same as :func:`ncc_cost_volume`, :func:`sgm_aggregate` (guided by ``gl``),
    :func:`_winner_take_all` and :func:`left_right_check`, on costs quantised to int16
    (:data:`COST_SCALE`, P1 and P2 alike; the aggregated volume is in these units) where the
    sum of the paths fits, float32 otherwise.
    """
    p1_q, p2_q = p1 * COST_SCALE, p2 * COST_SCALE
    # a path's value exceeds its cost by at most the larger penalty (P2 lowered at edges never goes below P1)
    path_max = BAD_COST * COST_SCALE + max(p1_q, p2_q) + 1
    if directions * path_max < np.iinfo(np.int16).max and path_max + p1_q < np.iinfo(np.int16).max // 2:
        cost, textured = _ncc_volume(gl, gr, max_disparity, window, COST_SCALE)
        agg, disp = _sgm(cost, p1_q, p2_q, directions, gl, edge_scale, lr_tolerance, out=cost)
    else:
        cost, textured = ncc_cost_volume(gl, gr, max_disparity, window)
        agg, disp = _sgm(cost, p1, p2, directions, gl, edge_scale, lr_tolerance, out=cost)
    return agg, textured, disp


def integer_disparity(left, right, options: StereoOptions | None = None):
    """Return (integer disparity with -1 invalid, cost volume, textured mask) for a rectified pair.

    ``options`` (:class:`~retinalib.stereo.options.StereoOptions`, default the improved preset)
    gives the mode and its settings; ``min_disparity`` and the sub-pixel fields are not used
    here (see :func:`compute_disparity`). The cost volume returned is the one the disparity
    minimises: ``1 - NCC`` in the ``faithful`` mode (float32), the cost summed over the semi-global
    paths in ``improved`` (int16 in units of 1 / :data:`COST_SCALE` where the sums fit, float32
    otherwise). Textureless windows (std below :data:`MIN_TEXTURE_STD`) get no disparity in
    the ``faithful`` mode; in ``improved`` with ``fill_textureless`` they keep the winner of the
    aggregated cost, which the paths bring in from textured neighbours (as in SGM), if it passes
    the left-right check (disparities may differ by ``lr_tolerance``; 0 keeps fewer, surer
    matches). ``p2_edge_grey`` adapts P2 to the left image's intensity step along each path (see
    :func:`sgm_aggregate`); 0 keeps it constant.
    """
    opt = _check_options(options)
    if opt.min_disparity:  # its disparities would count from 0 and look plausible
        raise InputError(f"integer_disparity searches from 0; min_disparity {opt.min_disparity} needs compute_disparity "
                         "(which shifts the right image), or shift it yourself")
    gl, gr = check_pair(left, right, opt.max_disparity)
    _check_fits(gl.shape, opt.max_disparity, opt.window)
    if opt.mode == "faithful":
        cost, textured = ncc_cost_volume(gl, gr, opt.max_disparity, opt.window)
        disp = dp_disparity(cost, opt.occlusion_cost)
    else:
        cost, textured, disp = _sgm_disparity(gl, gr, opt.max_disparity, opt.window, opt.p1, opt.p2, opt.directions,
                                              opt.p2_edge_grey, opt.lr_tolerance)
    if opt.mode == "faithful" or not opt.fill_textureless or not textured.any():
        disp[~textured] = -1  # (improved: the paths carry the neighbours' evidence into flat windows)
    if not np.any(disp >= 0):
        warnings.warn("no valid matches (textureless or unrelated images): the disparity is empty", RuntimeWarning,
                      stacklevel=2)
    return disp, cost, textured


def _check_options(options) -> StereoOptions:
    """``options``, or the improved preset for ``None``; anything else is refused."""
    if options is None:
        return StereoOptions()
    if not isinstance(options, StereoOptions):
        raise InputError(f"options must be a StereoOptions (e.g. StereoOptions.improved()), got "
                         f"{type(options).__name__}")
    return options


def remove_speckles(disparity: np.ndarray, max_size: int = 100, max_diff_px: float = 2.0) -> np.ndarray:
    """Return ``disparity`` with connected blobs of fewer than ``max_size`` pixels set to ``inf``.

    Blobs join neighbours differing by at most ``max_diff_px`` (OpenCV ``filterSpeckles``).
    """
    d = check.as_real_array(disparity, "disparity", dtype=np.float32)
    if d.ndim != 2:
        raise InputError(f"disparity must be a 2-D map, got shape {d.shape}")
    max_size = check.non_negative_int(max_size, "max_size")
    max_diff_px = check.non_negative_float(max_diff_px, "max_diff_px")
    fixed = np.where(np.isfinite(d), np.round(d * 16.0), -16).astype(np.int16)
    cv2.filterSpeckles(fixed, -16, int(max_size), int(round(max_diff_px * 16)))
    return np.where(fixed >= 0, d, np.inf).astype(np.float32)


def compute_disparity(left, right, options: StereoOptions | None = None, *, return_sigma: bool = False):
    """Return the float disparity of the left image (``inf`` where invalid) for a rectified pair.

    ``options`` (:class:`~retinalib.stereo.options.StereoOptions`) holds every setting; the
    default is the improved preset, ``StereoOptions.faithful()`` is Koch's method. Integer
    disparity by :func:`integer_disparity`, then (with ``subpixel``) a parabola fit of the cost
    it minimised (the aggregated cost in ``improved``) and ``refine_iterations`` steps of the
    robust affine patch matching of :func:`retinalib.stereo.refine.refine_affine` over a
    ``refine_window`` window, whose pixels count equally (``"uniform"``, the paper's) or with a
    Gaussian of standard deviation ``refine_window / 4`` (``"gaussian"``). A positive
    ``speckle_size`` ends with :func:`remove_speckles`. Disparities are searched in
    ``[min_disparity, min_disparity + max_disparity)`` (the right image is shifted by
    ``min_disparity`` first), as for converging views.

    With ``return_sigma`` it returns ``(disparity, sigma_px)``: the least-squares standard
    deviation of each refined disparity (NaN where the affine matching did not refine it or
    the disparity is invalid), the matching term of the depth covariance (eq. 6-7).
    """
    opt = _check_options(options)
    left, right = _check_pair_shapes(left, right)
    h, w = left.shape[:2]
    if opt.subpixel and (opt.refine_window > h or opt.refine_window > w):
        raise InputError(f"refine_window {opt.refine_window} is larger than the {w} x {h} image")
    if 0 < h * w <= opt.speckle_size:
        raise InputError(f"the {w} x {h} image has {h * w} pixels, no more than speckle_size {opt.speckle_size}: the "
                         "speckle filter would remove every match (use speckle_size=0 or a larger image)")
    left, right = to_grey(left, "left"), to_grey(right, "right")  # once: every stage matches grey levels
    if opt.min_disparity:
        return _compute_shifted(left, right, opt, return_sigma)
    disp, cost, _ = integer_disparity(left, right, opt)
    sigma_px = np.full(disp.shape, np.nan)
    if not opt.subpixel:
        out = disp.astype(np.float32)
    else:
        start = parabola_subpixel(cost, disp)
        out, _, sigma_px = refine_affine(left, right, start, opt.refine_window,
                                         opt.refine_iterations, weight_sigma_px=opt.weight_sigma_px, return_sigma=True)
        out = out.astype(np.float32)
    # a refined match may move up to the refinement's shift limit: beyond half a pixel outside the
    # searched range it is a value the integer stage never tested
    outside = (out < -0.5) | (out > opt.max_disparity - 0.5)
    out[~np.isfinite(out) | (disp < 0) | outside] = np.inf
    if opt.speckle_size > 0:
        out = remove_speckles(out, opt.speckle_size, opt.speckle_range_px)
    if return_sigma:
        return out, np.where(np.isfinite(out), sigma_px, np.nan)
    return out


def _compute_shifted(left, right, opt: StereoOptions, return_sigma: bool):
    """:func:`compute_disparity` over ``[min_disparity, min_disparity + max_disparity)`` by shifting the right image."""
    d_min = opt.min_disparity
    if not d_min < right.shape[1] - opt.max_disparity:
        raise InputError(f"min disparity {d_min} leaves no search range in a {right.shape[1]} px image "
                         f"(min_disparity + max_disparity = {d_min + opt.max_disparity} must be below the width)")
    shifted = np.zeros_like(right)
    shifted[:, d_min:] = right[:, :right.shape[1] - d_min]
    disp, sigma_px = compute_disparity(left, shifted, opt.replace(min_disparity=0), return_sigma=True)
    disp = disp + np.float32(d_min)
    # the shifted image's first columns stand for the space left of the right image: a match
    # there (the improved mode fills such flat costs from its paths) sees nothing
    outside = np.arange(disp.shape[1])[None, :] - disp < 0
    disp[outside] = np.inf
    sigma_px[outside] = np.nan
    return (disp, sigma_px) if return_sigma else disp
