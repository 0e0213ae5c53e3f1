"""Sub-pixel disparity by robust least-squares affine patch matching (Koch 1995, after Gruen).

Around each left pixel ``(x, y)`` with integer disparity ``d0`` a window of ``(2r+1)^2``
pixels (9 x 9 to 19 x 19 in the paper) is matched to the right image under the model::

    L(x + u, y + v) = a * R(x + u - (d + s_x u + s_y v), y + v) + b

with five unknowns per pixel: the disparity ``d``, its slopes ``s_x, s_y`` (a slanted
surface shears the window), and a photometric gain ``a`` and offset ``b``. Gauss-Newton
with Huber weights (IRLS) from ``d0``. The right image is sampled along the (rectified) row
by cubic convolution (Keys, a = -1/2), and the Jacobian uses that interpolant's exact
derivative (with linear interpolation and a central-difference gradient the Gauss-Newton
fixed point would not be the least-squares optimum of the sampled model). The first step,
from the parabola start, uses the left image's gradient instead, whose normal equations are
filters computed once for the whole image (see :func:`refine_affine`). A pixel whose solution
moves more than ``max_shift_px`` from ``d0``, or whose normal equations are singular, keeps the
parabola fit of its matching cost instead (reported in the returned mask).
"""

from __future__ import annotations

import sys

import cv2
import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.extending import intrinsic

from retinalib import validation as check
from retinalib.errors import InputError


@njit(cache=True, inline="always")
def _solve5(a00, a01, a02, a03, a04, a11, a12, a13, a14, a22, a23, a24, a33, a34, a44,
            b0, b1, b2, b3, b4):  # pragma: no cover - compiled
    """Solve the symmetric positive definite 5 x 5 system a x = b (Cholesky, unrolled); return (x, [a^-1]_00).

    ``a`` comes as its 15 upper entries, row by row. Scalars only, every pivot computed whatever
    the previous ones were (a failed one is replaced by 1 and flagged): a loop of these over many
    pixels runs their dependency chains (square roots, reciprocals) side by side.
    [a^-1]_00 = |l^-1 e_0|^2 for a = l l' (the matching sigma's least-squares factor); it is 0
    where ``a`` is not numerically positive definite (a pivot below 1e-10 of its diagonal entry).
    """
    tiny = 1e-10
    ok = a00 > tiny * a00
    i0 = 1.0 / np.sqrt(a00 if ok else 1.0)
    l10, l20, l30, l40 = a01 * i0, a02 * i0, a03 * i0, a04 * i0
    s = a11 - l10 * l10
    ok = ok and s > tiny * a11
    i1 = 1.0 / np.sqrt(s if ok else 1.0)
    l21, l31, l41 = (a12 - l20 * l10) * i1, (a13 - l30 * l10) * i1, (a14 - l40 * l10) * i1
    s = a22 - l20 * l20 - l21 * l21
    ok = ok and s > tiny * a22
    i2 = 1.0 / np.sqrt(s if ok else 1.0)
    l32, l42 = (a23 - l30 * l20 - l31 * l21) * i2, (a24 - l40 * l20 - l41 * l21) * i2
    s = a33 - l30 * l30 - l31 * l31 - l32 * l32
    ok = ok and s > tiny * a33
    i3 = 1.0 / np.sqrt(s if ok else 1.0)
    l43 = (a34 - l40 * l30 - l41 * l31 - l42 * l32) * i3
    s = a44 - l40 * l40 - l41 * l41 - l42 * l42 - l43 * l43
    ok = ok and s > tiny * a44
    i4 = 1.0 / np.sqrt(s if ok else 1.0)
    z0 = b0 * i0  # forward: l z = b
    z1 = (b1 - l10 * z0) * i1
    z2 = (b2 - l20 * z0 - l21 * z1) * i2
    z3 = (b3 - l30 * z0 - l31 * z1 - l32 * z2) * i3
    z4 = (b4 - l40 * z0 - l41 * z1 - l42 * z2 - l43 * z3) * i4
    x4 = z4 * i4  # back: l' x = z
    x3 = (z3 - l43 * x4) * i3
    x2 = (z2 - l32 * x3 - l42 * x4) * i2
    x1 = (z1 - l21 * x2 - l31 * x3 - l41 * x4) * i1
    x0 = (z0 - l10 * x1 - l20 * x2 - l30 * x3 - l40 * x4) * i0
    e1 = -l10 * i0 * i1  # l e = e_0, then [a^-1]_00 = |e|^2
    e2 = -(l20 * i0 + l21 * e1) * i2
    e3 = -(l30 * i0 + l31 * e1 + l32 * e2) * i3
    e4 = -(l40 * i0 + l41 * e1 + l42 * e2 + l43 * e3) * i4
    inv00 = i0 * i0 + e1 * e1 + e2 * e2 + e3 * e3 + e4 * e4
    return x0, x1, x2, x3, x4, (inv00 if ok else 0.0)


@njit(cache=True, inline="always")
def _cubic_sample(row, xi):  # pragma: no cover - compiled
    """Keys cubic (a = -1/2) interpolation of ``row`` at ``xi`` and its exact derivative d/dxi."""
    i0 = int(xi)
    t = xi - i0
    t2 = t * t
    t3 = t2 * t
    p0, p1, p2, p3 = row[i0 - 1], row[i0], row[i0 + 1], row[i0 + 2]
    value = 0.5 * ((-t3 + 2.0 * t2 - t) * p0 + (3.0 * t3 - 5.0 * t2 + 2.0) * p1
                   + (-3.0 * t3 + 4.0 * t2 + t) * p2 + (t3 - t2) * p3)
    slope = 0.5 * ((-3.0 * t2 + 4.0 * t - 1.0) * p0 + (9.0 * t2 - 10.0 * t) * p1
                   + (-9.0 * t2 + 8.0 * t + 1.0) * p2 + (3.0 * t2 - 2.0 * t) * p3)
    return value, slope


@njit(cache=True, inline="always")
def _cubic_weights(t):  # pragma: no cover - compiled
    """The four Keys cubic (a = -1/2) weights of samples i-1, i, i+1, i+2 at the fraction ``t`` past i."""
    t2 = t * t
    t3 = t2 * t
    return (0.5 * (-t3 + 2.0 * t2 - t), 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0), 0.5 * (-3.0 * t3 + 4.0 * t2 + t),
            0.5 * (t3 - t2))


@intrinsic
def _float32_pair(typingctx, bits):
    """The two float32 packed in a uint64 word of a :func:`_pair_words` array: (first, second).

    The inner loops read their samples at scattered places (a gather per vector of samples, their
    largest cost); one 64-bit word carries two neighbouring values, so half as many gathers.
    Little-endian: the first float32 of the pair is the word's low half.
    """
    if bits != types.uint64:
        return None

    def codegen(context, builder, signature, args):
        word = args[0]
        low = builder.trunc(word, ir.IntType(32))
        high = builder.trunc(builder.lshr(word, ir.Constant(ir.IntType(64), 32)), ir.IntType(32))
        return context.make_tuple(builder, signature.return_type,
                                  (builder.bitcast(low, ir.FloatType()), builder.bitcast(high, ir.FloatType())))

    return types.UniTuple(types.float32, 2)(bits), codegen


def _pair_words(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """uint64 words packing (first[i], second[i]) as float32 for :func:`_float32_pair` (``second`` may be shorter: 0 past it)."""
    if sys.byteorder != "little":  # pragma: no cover - numba's targets are little-endian
        raise RuntimeError("the refinement's packed samples assume a little-endian machine")
    pairs = np.zeros((first.size, 2), np.float32)
    pairs[:, 0] = first.reshape(-1)
    pairs[:second.size, 1] = second.reshape(-1)
    return pairs.view(np.uint64).reshape(-1)


#: Coefficient of the noise-in-the-Jacobian term of the matching sigma (fitted; see :func:`refine_affine`).
_EIV = 19.5
_FASTMATH = {"contract", "reassoc", "arcp", "nsz"}  # keeps NaN/inf checks


@njit(cache=True, parallel=True)
def _cubic_table(img):  # pragma: no cover - compiled
    """Per-row Keys cubic (a = -1/2) coefficients: on [i, i+1) the row is c0 + t (c1 + t (c2 + t c3))."""
    h, w = img.shape
    tab = np.zeros((h, w, 4), np.float32)
    for y in prange(h):
        for i in range(1, w - 2):
            p0, p1, p2, p3 = img[y, i - 1], img[y, i], img[y, i + 1], img[y, i + 2]
            tab[y, i, 0] = p1
            tab[y, i, 1] = 0.5 * (p2 - p0)
            tab[y, i, 2] = p0 - 2.5 * p1 + 2.0 * p2 - 0.5 * p3
            tab[y, i, 3] = 0.5 * (p3 - p0) + 1.5 * (p1 - p2)
    return tab


@njit(cache=True, inline="always")
def _forward_sums(left, tab, y, x, d, sx, sy, ga, gb, m, hk, weights, acc):  # pragma: no cover - compiled
    """Normal equations of one Gauss-Newton step at (d, s_x, s_y, a, b), exact Jacobian, Huber threshold ``hk``.

    J = [-G, -G u, -G v, R - m, 1] with G = a dR/dx (the cubic's slope) and the offset column
    centred on ``m`` (the same model, b re-expressed, but no cancellation in float32). The
    window weight is separable, weights[u] * weights[v]: sums over u first, then times v.
    ``acc`` gets the 15 upper entries of J'WJ, J'We (5), sum w e^2, sum w, sum w^2 (Huber-free).
    """
    radius = weights.shape[0] // 2
    w = left.shape[1]
    acc[:] = 0.0
    zero = np.float32(0.0)
    for v in range(-radius, radius + 1):
        s_gg = s_ggu = s_ggu2 = s_gr = s_gru = s_g = s_gu = zero
        s_rr = s_r = s_1 = s_ge = s_geu = s_re = s_e = s_ee = s_w = s_w2 = zero
        base = x - d - sy * v
        yv = y + v
        trow = tab[yv].reshape(-1)
        lo = base - radius * (1.0 - sx)
        hi = base + radius * (1.0 - sx)
        inside = min(lo, hi) >= 1.0 and max(lo, hi) <= w - 2.001
        for u in range(-radius, radius + 1):
            xi = base + u * (1.0 - sx)
            if not inside and (xi < 1.0 or xi > w - 2.001):  # the cubic needs one sample left, two right
                continue
            i0 = int(xi)
            t = np.float32(xi - i0)
            k4 = np.uint64(4 * i0)
            c0, c1, c2, c3 = trow[k4], trow[k4 + np.uint64(1)], trow[k4 + np.uint64(2)], trow[k4 + np.uint64(3)]
            r_val = c0 + t * (c1 + t * (c2 + t * c3))
            slope = c1 + t * (np.float32(2.0) * c2 + np.float32(3.0) * t * c3)
            uf = np.float32(u)
            g_val = ga * slope
            e = ga * r_val + gb - left[yv, x + u]
            rc = r_val - m
            wgt = weights[u + radius]
            s_ee += wgt * e * e
            s_w += wgt
            s_w2 += wgt * wgt
            ae = abs(e)
            if ae > hk:
                wgt *= hk / ae
            wg = wgt * g_val
            s_gg += wg * g_val
            s_ggu += wg * g_val * uf
            s_ggu2 += wg * g_val * uf * uf
            s_gr += wg * rc
            s_gru += wg * rc * uf
            s_g += wg
            s_gu += wg * uf
            s_rr += wgt * rc * rc
            s_r += wgt * rc
            s_1 += wgt
            s_ge += wg * e
            s_geu += wg * e * uf
            s_re += wgt * rc * e
            s_e += wgt * e
        wv = np.float64(weights[v + radius])
        vf = np.float64(v)
        acc[0] += wv * s_gg
        acc[1] += wv * s_ggu
        acc[2] += wv * vf * s_gg
        acc[3] -= wv * s_gr
        acc[4] -= wv * s_g
        acc[5] += wv * s_ggu2
        acc[6] += wv * vf * s_ggu
        acc[7] -= wv * s_gru
        acc[8] -= wv * s_gu
        acc[9] += wv * vf * vf * s_gg
        acc[10] -= wv * vf * s_gr
        acc[11] -= wv * vf * s_g
        acc[12] += wv * s_rr
        acc[13] += wv * s_r
        acc[14] += wv * s_1
        acc[15] -= wv * s_ge
        acc[16] -= wv * s_geu
        acc[17] -= wv * vf * s_ge
        acc[18] += wv * s_re
        acc[19] += wv * s_e
        acc[20] += wv * s_ee
        acc[21] += wv * s_w
        acc[22] += wv * wv * s_w2


@njit(cache=True, inline="always")
def _exact_sums_inside(lflat, twords, lbase, tbase, frac, sx, sy, ga, gb, m, hk, uo, vo, wo, roff, loff, acc):  # pragma: no cover - compiled
    """:func:`_forward_sums` for a window whose every sample lies inside the image, in one flat loop.

    The window's samples are listed by :func:`_window_samples`: one loop over them, no branch,
    no row structure, so the compiler vectorises it (gathers from the cubic table, ``twords``: its
    coefficients as uint64 words, two per word): faster than the row loops of :func:`_forward_sums`,
    which handle the windows that reach the border.
    The sample sits at x - d + u (1 - s_x) - s_y v = ``tbase`` (an integer, as a flat index)
    + ``frac`` + u (1 - s_x) - s_y v; the Huber weight is min(1, hk / |e|) (1 for hk = inf).
    Fills ``acc`` as :func:`_forward_sums` does, except the window sums acc[21], acc[22] (the
    caller's).
    """
    one = np.float32(1.0)
    osx = one - sx
    zero = np.float32(0.0)
    s_gg = s_ggu = s_ggv = s_ggu2 = s_gguv = s_ggv2 = s_gr = s_gru = s_grv = s_g = s_gu = s_gv = zero
    s_rr = s_r = s_1 = s_ge = s_geu = s_gev = s_re = s_e = s_ee = zero
    for k in range(uo.shape[0]):
        u = uo[k]
        v = vo[k]
        wk = wo[k]
        xr = frac - sy * v + u * osx
        j = np.floor(xr)
        t = xr - j
        q = np.uint64(2 * (tbase + roff[k] + np.int64(j)))
        c0, c1 = _float32_pair(twords[q])
        c2, c3 = _float32_pair(twords[q + np.uint64(1)])
        r_val = c0 + t * (c1 + t * (c2 + t * c3))
        slope = c1 + t * (np.float32(2.0) * c2 + np.float32(3.0) * t * c3)
        e = ga * r_val + gb - lflat[np.uint64(lbase + loff[k])]
        rc = r_val - m
        g_val = ga * slope
        s_ee += wk * e * e
        hw = wk * min(one, hk / abs(e))
        wg = hw * g_val
        wgg = wg * g_val
        s_gg += wgg
        s_ggu += wgg * u
        s_ggv += wgg * v
        s_ggu2 += wgg * u * u
        s_gguv += wgg * u * v
        s_ggv2 += wgg * v * v
        s_gr += wg * rc
        s_gru += wg * rc * u
        s_grv += wg * rc * v
        s_g += wg
        s_gu += wg * u
        s_gv += wg * v
        s_rr += hw * rc * rc
        s_r += hw * rc
        s_1 += hw
        s_ge += wg * e
        s_geu += wg * e * u
        s_gev += wg * e * v
        s_re += hw * rc * e
        s_e += hw * e
    # J = [-G, -G u, -G v, R - m, 1]
    acc[0] = s_gg
    acc[1] = s_ggu
    acc[2] = s_ggv
    acc[3] = -s_gr
    acc[4] = -s_g
    acc[5] = s_ggu2
    acc[6] = s_gguv
    acc[7] = -s_gru
    acc[8] = -s_gu
    acc[9] = s_ggv2
    acc[10] = -s_grv
    acc[11] = -s_gv
    acc[12] = s_rr
    acc[13] = s_r
    acc[14] = s_1
    acc[15] = -s_ge
    acc[16] = -s_geu
    acc[17] = -s_gev
    acc[18] = s_re
    acc[19] = s_e
    acc[20] = s_ee


@njit(cache=True, inline="always")
def _first_sums(rwords, lwords, rbase, lbase, t, m, uo, vo, wo, loff, acc):  # pragma: no cover - compiled
    """J'We of the first step from (d, 0, 0, 1, 0) with the left image's gradient in the Jacobian.

    At the start the right window at x - d resembles the left one, so dR/dx ~ dL/dx and R ~ L:
    J'WJ is then a set of separable filters of the left image (computed once for all pixels),
    and only J'We needs the right image, sampled at one fractional shift ``t`` for the whole
    window (s_x = s_y = 0): four cubic weights per pixel, not per sample. The right samples
    for offset (u, v) start at flat index ``rbase + loff``, the left one is at ``lbase + loff``
    (one flat loop over the window's samples, as in :func:`_exact_sums_inside`); ``rwords``
    packs each right pixel with its right neighbour, ``lwords`` each left pixel with its dL/dx.
    """
    c0, c1, c2, c3 = _cubic_weights(t)
    k0, k1, k2, k3 = np.float32(c0), np.float32(c1), np.float32(c2), np.float32(c3)
    m32 = np.float32(m)
    zero = np.float32(0.0)
    s_ge = s_geu = s_gev = s_le = s_e = s_ee = zero
    for k in range(uo.shape[0]):
        q = np.uint64(rbase + loff[k])
        r0, r1 = _float32_pair(rwords[q])
        r2, r3 = _float32_pair(rwords[q + np.uint64(2)])
        r_val = k0 * r0 + k1 * r1 + k2 * r2 + k3 * r3
        lv, gv = _float32_pair(lwords[np.uint64(lbase + loff[k])])
        e = r_val - lv
        we = wo[k] * e
        wge = we * gv
        s_ge += wge
        s_geu += wge * uo[k]
        s_gev += wge * vo[k]
        s_le += we * (lv - m32)
        s_e += we
        s_ee += we * e
    # J = [-Lx, -Lx u, -Lx v, L - m, 1]
    acc[15] = -s_ge
    acc[16] = -s_geu
    acc[17] = -s_gev
    acc[18] = s_le
    acc[19] = s_e
    acc[20] = s_ee


@njit(cache=True, inline="always")
def _matching_sigma(var_e, a, xi, lsq_factor, eiv_factor, eiv):  # pragma: no cover - compiled
    """Standard deviation of the refined disparity from the residual variance ``var_e`` (see refine_affine)."""
    c0, c1, c2, c3 = _cubic_weights(xi - np.floor(xi))
    s2 = c0 * c0 + c1 * c1 + c2 * c2 + c3 * c3
    a2 = a * a
    var_n = var_e / (1.0 + a2 * s2)
    return np.sqrt(var_n * (1.0 + a2) * lsq_factor + eiv * var_n * var_n * eiv_factor)


@njit(cache=True)
def _window_samples(weights, width):  # pragma: no cover - compiled
    """The window's samples as flat lists for :func:`_exact_sums_inside` and :func:`_first_sums`.

    Returns the offsets ``uo, vo`` (float32), the weights w(u) w(v) ``wo``, the row and pixel
    offsets ``roff = v * width``, ``loff = v * width + u`` in a flattened image of that width,
    and the sums of the weights and of their squares.
    """
    n = weights.shape[0]
    radius = n // 2
    uo = np.zeros(n * n, np.float32)
    vo = np.zeros(n * n, np.float32)
    wo = np.zeros(n * n, np.float32)
    roff = np.zeros(n * n, np.int64)
    loff = np.zeros(n * n, np.int64)
    w_sum = w2_sum = 0.0
    for k in range(n * n):
        v = k // n - radius
        u = k % n - radius
        uo[k], vo[k] = u, v
        wo[k] = weights[u + radius] * weights[v + radius]
        roff[k] = v * width
        loff[k] = v * width + u
        w_sum += np.float64(wo[k])
        w2_sum += np.float64(wo[k]) ** 2
    return uo, vo, wo, roff, loff, w_sum, w2_sum


@njit(cache=True, parallel=True, fastmath=_FASTMATH, error_model="numpy")
def _refine(left, right, rwords, lwords, disp0, weights, pre, iterations, huber_k, max_shift, eiv):  # pragma: no cover - compiled
    """Gauss-Newton steps for every pixel with a finite start, a row at a time, one step of the whole row at a time.

    ``rwords`` and ``lwords`` are the first step's packed samples (see :func:`_first_sums`).

    Per step, first the normal equations of the row's pixels still iterating (one column of
    ``acc`` each), then their solutions in one loop: the 5 x 5 solves are chains of square
    roots and reciprocals, which the CPU overlaps across pixels but not within one.
    """
    h, w = left.shape
    radius = weights.shape[0] // 2
    out = np.full((h, w), np.nan, np.float64)
    sigma_out = np.full((h, w), np.nan, np.float64)
    ok = np.zeros((h, w), np.bool_)
    tab = _cubic_table(right)
    twords = tab.reshape(-1).view(np.uint64)
    lflat = left.reshape(-1)
    n_strips = min(h - 2 * radius, 64)
    uo, vo, wo, roff, loff, w_sum, w2_sum = _window_samples(weights, w)
    for strip in prange(n_strips):
        y_lo = radius + strip * (h - 2 * radius) // n_strips
        y_hi = radius + (strip + 1) * (h - 2 * radius) // n_strips
        acc = np.empty((23, w), np.float64)  # the row's normal equations, one column per pixel (see _forward_sums)
        acc32 = np.empty(23, np.float32)
        acc64 = np.empty(23, np.float64)
        xs = np.empty(w, np.int64)  # the row's pixels with a start, and their state:
        d, sx, sy, ga, gb = np.empty(w), np.empty(w), np.empty(w), np.empty(w), np.empty(w)
        m = np.empty(w)  # the offset column's centre in this step
        scale = np.empty(w)  # Huber scale: weighted RMS residual of the previous step (first one unweighted)
        inv00 = np.empty(w)
        state = np.empty(w, np.int8)  # 0 iterating, 1 converged, 2 failed (keeps its start)
        for y in range(y_lo, y_hi):
            n = 0
            for x in range(radius, w - radius):
                if np.isfinite(disp0[y, x]):
                    xs[n] = x
                    d[n], sx[n], sy[n], ga[n], gb[n] = disp0[y, x], 0.0, 0.0, 1.0, 0.0
                    scale[n] = 0.0
                    state[n] = 0
                    n += 1
            for it in range(iterations):
                for j in range(n):
                    if state[j] != 0:
                        continue
                    x = xs[j]
                    xi0 = x - disp0[y, x]
                    if it == 0 and xi0 - radius >= 1.0 and xi0 + radius <= w - 2.001:
                        m[j] = pre[15, y, x]  # the left window's weighted mean
                        for k in range(15):
                            acc[k, j] = pre[k, y, x]
                        i0 = int(xi0)
                        _first_sums(rwords, lwords, y * w + i0 - 1, y * w + x, xi0 - i0, m[j], uo, vo, wo, loff,
                                    acc32)
                        for k in range(15, 21):
                            acc[k, j] = acc32[k]
                        acc[21, j] = w_sum
                        acc[22, j] = w2_sum
                    else:
                        m[j] = left[y, x]
                        hk = huber_k * scale[j] if scale[j] > 0.0 else np.inf
                        c = x - d[j]
                        reach = radius * (abs(1.0 - sx[j]) + abs(sy[j]))
                        if c - reach >= 1.0 and c + reach <= w - 2.001:
                            i_ref = np.floor(c)
                            _exact_sums_inside(lflat, twords, y * w + x, y * w + np.int64(i_ref), np.float32(c - i_ref),
                                               np.float32(sx[j]), np.float32(sy[j]), np.float32(ga[j]),
                                               np.float32(gb[j]), np.float32(m[j]), np.float32(hk), uo, vo, wo, roff,
                                               loff, acc32)
                            for k in range(21):
                                acc[k, j] = acc32[k]
                            acc[21, j] = w_sum
                            acc[22, j] = w2_sum
                        else:
                            _forward_sums(left, tab, y, x, d[j], sx[j], sy[j], np.float32(ga[j]), np.float32(gb[j]),
                                          np.float32(m[j]), np.float32(hk), weights, acc64)
                            for k in range(23):
                                acc[k, j] = acc64[k]
                for j in range(n):
                    if state[j] != 0:
                        continue
                    s0, s1, s2, s3, s4, i00 = _solve5(
                        acc[0, j], acc[1, j], acc[2, j], acc[3, j], acc[4, j], acc[5, j], acc[6, j], acc[7, j],
                        acc[8, j], acc[9, j], acc[10, j], acc[11, j], acc[12, j], acc[13, j], acc[14, j],
                        -acc[15, j], -acc[16, j], -acc[17, j], -acc[18, j], -acc[19, j])
                    w_total = acc[21, j]
                    scale[j] = np.sqrt(acc[20, j] / w_total) if w_total > 0.0 else 0.0
                    inv00[j] = i00
                    d[j] += s0
                    sx[j] += s1
                    sy[j] += s2
                    ga[j] += s3
                    gb[j] += s4 - m[j] * s3  # the offset column was centred on m
                    if not i00 > 0.0 or abs(d[j] - disp0[y, xs[j]]) > max_shift or ga[j] <= 0.1:
                        state[j] = 2
                    elif abs(s0) < 1e-4:
                        state[j] = 1
            for j in range(n):
                if state[j] == 2:
                    continue
                x = xs[j]
                out[y, x] = d[j]
                ok[y, x] = True
                w_total, w2_total = acc[21, j], acc[22, j]
                n_eff = w_total * w_total / w2_total
                if n_eff > 6.0:  # the last step's residual variance and normal matrix
                    sigma_out[y, x] = _matching_sigma(acc[20, j] / w_total * n_eff / (n_eff - 5.0), ga[j], x - d[j],
                                                      w2_total / w_total * inv00[j], w2_total / acc[0, j] ** 2, eiv)
    return out, ok, sigma_out


def _first_step_filters(left: np.ndarray, weights: np.ndarray):
    """Separable window sums of the left image for the first step's J'WJ (see :func:`_first_sums`).

    Returns dL/dx (the cubic's slope at the samples: a central difference) and 16 planes: the
    15 upper entries of J'WJ for J = [-Lx, -Lx u, -Lx v, L - m, 1], row by row, and the weighted
    window mean m. float32 on the image centred on its mean (the centred entries are
    differences of sums of squares; centring keeps them well above float32's rounding).
    """
    h, w = left.shape
    offset = np.float32(np.mean(left))
    lf = np.ascontiguousarray(left, np.float32) - offset
    lx = np.zeros_like(lf)
    lx[:, 1:-1] = 0.5 * (lf[:, 2:] - lf[:, :-2])
    offsets = np.arange(weights.shape[0]) - weights.shape[0] // 2
    k = [np.asarray(weights * offsets ** p, np.float32) for p in range(3)]

    def box(img, pu, pv):  # sum over the window of w(u) w(v) u^pu v^pv img(x + u, y + v)
        return cv2.sepFilter2D(img, cv2.CV_32F, k[pu], k[pv], borderType=cv2.BORDER_REFLECT)

    w_sum = float(weights.sum()) ** 2
    lx2, lxl = lx * lx, lx * lf
    s_l = box(lf, 0, 0)
    m = s_l / np.float32(w_sum)
    s_lx, s_lxu, s_lxv = box(lx, 0, 0), box(lx, 1, 0), box(lx, 0, 1)
    pre = np.empty((16, h, w), np.float32)
    pre[0] = box(lx2, 0, 0)
    pre[1] = box(lx2, 1, 0)
    pre[2] = box(lx2, 0, 1)
    pre[3] = m * s_lx - box(lxl, 0, 0)
    pre[4] = -s_lx
    pre[5] = box(lx2, 2, 0)
    pre[6] = box(lx2, 1, 1)
    pre[7] = m * s_lxu - box(lxl, 1, 0)
    pre[8] = -s_lxu
    pre[9] = box(lx2, 0, 2)
    pre[10] = m * s_lxv - box(lxl, 0, 1)
    pre[11] = -s_lxv
    pre[12] = np.maximum(box(lf * lf, 0, 0) - m * s_l, 0.0)
    pre[13] = 0.0  # sum w (L - m) = 0 by the choice of m
    pre[14] = w_sum
    pre[15] = m + offset
    return lx, pre


@njit(cache=True, inline="always")
def _parabola_at(cost_row, d):  # pragma: no cover - compiled
    """Return ``d`` moved to the vertex of the parabola through ``cost_row`` at d-1, d, d+1 (within +-1/2).

    Only a convex fit (a minimum) moves ``d``: through a concave triple (possible where the
    path's minimum is not the local cost minimum, e.g. after the DP's occlusion moves) the
    vertex is a maximum and would move away from the better neighbour.
    """
    nd = cost_row.shape[0]
    if 1 <= d <= nd - 2:
        cm, c0, cp = cost_row[d - 1], cost_row[d], cost_row[d + 1]
        denom = cm - 2.0 * c0 + cp
        if denom > 1e-9:
            return d + min(max(0.5 * (cm - cp) / denom, -0.5), 0.5)
    return float(d)


@njit(cache=True, parallel=True)
def _parabola(cost, disp):  # pragma: no cover - compiled
    h, w, nd = cost.shape
    out = np.full((h, w), np.nan)
    for y in prange(h):
        for x in range(w):
            if disp[y, x] >= 0:
                out[y, x] = _parabola_at(cost[y, x], disp[y, x])
    return out


def parabola_subpixel(cost: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """Return disparities refined by a parabola through the cost at d-1, d, d+1 (NaN where invalid).

    Only convex fits move a disparity (a concave triple keeps its integer ``d``):

    >>> cost = np.array([[[3.0, 1.0, 2.0, 5.0]]])
    >>> float(parabola_subpixel(cost, np.array([[1]]))[0, 0])
    1.1666666666666667
    >>> float(parabola_subpixel(np.array([[[1.0, 2.0, 1.5, 5.0]]]), np.array([[1]]))[0, 0])
    1.0
    """
    cost = check.as_real_array(cost, "cost", dtype=None)
    if cost.ndim != 3 or 0 in cost.shape:
        raise InputError(f"cost must be a non-empty cost volume (H, W, D), got shape {cost.shape}")
    disp = np.asarray(disp)
    if disp.dtype.kind not in "iu":
        raise InputError(f"disp must hold integer disparities (-1 where invalid), got dtype {disp.dtype}")
    if disp.shape != cost.shape[:2]:
        raise InputError(f"disp {disp.shape} and cost {cost.shape} differ in size (disp must be (H, W) of cost)")
    # the matchers' int16 and float32 volumes go in as they are (a float32 copy of a volume costs more than the fit)
    kept = cost.dtype if cost.dtype in (np.int16, np.float32) else np.float32
    return _parabola(np.ascontiguousarray(cost, kept), np.ascontiguousarray(disp, np.int64))


def refine_affine(left, right, disparity, window: int = 9, iterations: int = 2, huber_k: float = 1.5,
                  max_shift_px: float = 1.5, weight_sigma_px: float | None = None, return_sigma: bool = False):
    """Return (refined disparity, mask of pixels refined by the affine matching) from a start ``disparity``.

    ``disparity`` is float with NaN where invalid (e.g. the parabola fit). ``window`` must be odd.
    The window's pixels count equally (the paper), or with a Gaussian weight of standard deviation
    ``weight_sigma_px`` around the centre (the improved mode: the centre's neighbours decide, so
    the foreground fattens less at depth edges). Two Gauss-Newton steps by default, the second
    one Huber-weighted: from the parabola start they reach the accuracy of three (measured on
    Motorcycle, faithful mode, with linear interpolation: filled bad-0.5 24.1 % with 2 steps,
    24.0 % with 3) at two thirds of the time.

    The first step starts from ``(d, 0, 0, 1, 0)`` and takes the left image's gradient for the
    right one's (they agree at the solution): its normal matrix is then a set of separable
    filters of the left image, computed once. Later steps use the exact Jacobian of the
    cubic interpolant (per-row coefficient tables) with Huber weights, so the fixed point is
    the least-squares optimum of the sampled model; both steps loop over the window's samples in
    one flat, branch-free loop that the compiler vectorises. (Skipping the second step where
    the first moved little does not pay: on Motorcycle 7 % of the pixels moved under 0.02 px
    in the first step, and the second still moved those by 0.023 px, median.)

    With ``return_sigma`` a third array gives each refined pixel's disparity standard deviation
    in pixels (the matching uncertainty that :func:`retinalib.dense.depth.depth_covariance`
    propagates; NaN where the pixel kept its start), from the residual variance of the last
    step, ``var_e``, and its normal matrix N (eq. 6-7's matching term), with two terms:

    * white noise of variance ``var_n`` in both images: ``var_n (1 + a^2) [N^-1]_00 sum w^2 / sum w``.
      The right image enters interpolated, with its noise scaled by ``s2 = sum_j c_j(t)^2`` (the
      cubic weights at the fractional position t), so the residual has ``var_e = var_n (1 + a^2 s2)``;
      the disparity, which averages along the smooth gradient, sees that noise at the kernel's
      DC gain, 1: hence ``1 + a^2`` where the residual shows ``1 + a^2 s2``.
    * noise in the Jacobian (the interpolated right image's gradient is noisy and correlated
      with the residual): ``kappa var_n^2 sum w^2 / (sum w G^2)^2``, second order in the noise
      over the texture gradient G. Its coefficient ``kappa`` (:data:`_EIV` = 19.5) is fitted, not
      derived: on exactly rendered planes (texture blur 1.5 px, slant 0.05 / -0.03, uniform
      window, noise 2 and 8 grey levels). On other planes (blur 2.2 px, slants 0 to 0.15 / 0.1,
      both weightings, noise 4 and 8, window 9; and the cubic-remapped planes of
      :mod:`retinalib.synthetic.stereo` with windows 9 and 15, noise 3 and 6) RMS predicted /
      RMS actual lies in 0.82-1.15 (without it 0.54-0.81). At low noise (2 grey levels) the
      model error of the interpolation, not the noise, dominates, and the ratio ranges 0.78-1.27.
    """
    if not check.is_int(window) or window < 3 or window % 2 == 0:
        raise InputError(f"refinement window must be odd and >= 3, got window={window!r}")
    if weight_sigma_px is not None and (not check.is_real(weight_sigma_px) or not 0 < weight_sigma_px < np.inf):
        raise InputError(f"refinement weight sigma must be positive, got weight_sigma_px={weight_sigma_px!r}")
    iterations = check.positive_int(iterations, "iterations")
    huber_k = check.positive_float(huber_k, "huber_k")
    max_shift_px = check.positive_float(max_shift_px, "max_shift_px")
    left = check.finite_array(left, "left")
    right = check.finite_array(right, "right")
    if left.ndim != 2 or 0 in left.shape:
        raise InputError(f"left must be a non-empty grey image (H, W), got shape {left.shape}")
    if right.shape != left.shape:
        raise InputError(f"left {left.shape} and right {right.shape} images differ in size")
    disparity = check.as_real_array(disparity, "disparity")
    if disparity.shape != left.shape:
        raise InputError(f"disparity {disparity.shape} and the images {left.shape} differ in size")
    if window > min(left.shape):
        raise InputError(f"refinement window {window} is larger than the {left.shape[1]} x {left.shape[0]} image")
    offsets = np.arange(window) - window // 2
    weights = np.ones(window) if weight_sigma_px is None else np.exp(-0.5 * (offsets / weight_sigma_px) ** 2)
    start = np.ascontiguousarray(disparity, np.float64)
    left32 = np.ascontiguousarray(left, np.float32)
    right32 = np.ascontiguousarray(right, np.float32)
    lx, pre = _first_step_filters(left32, weights)
    rwords, lwords = _pair_words(right32, right32.reshape(-1)[1:]), _pair_words(left32, lx)
    refined, ok, sigma = _refine(left32, right32, rwords, lwords, start, weights.astype(np.float32), pre,
                                 int(iterations), float(huber_k), float(max_shift_px), _EIV)
    out = np.where(ok, refined, start)
    return (out, ok, sigma) if return_sigma else (out, ok)
