"""Compiled inner loops of the affine bundle adjustment (numba): the cost, the normal equations and the
factored Schur complement of ABA / CABA / CABA-LDU (eq. 11, 12, 15), each one pass over the observations.

The numpy statement of these sums made an iteration a few dozen array operations on (views x points x 2 x 2)
temporaries; at 4 x 300 their call overhead was the whole iteration and at 4 x 3 000 their memory traffic
most of it (#28). ``tests/test_bundle.py`` holds the vectorised numpy statement of the Jacobian, tests it
against finite differences, and checks these normal equations against it and the Schur complement against
its dense statement.

Layout (that of :class:`~retinalib.curvature.affine.bundle.BundleProblem`): camera ``i``'s parameters are
``[A | t]`` row-major, so the one of image row ``s`` and column ``c`` of ``[X, 1]`` is ``8 i + 4 s + c``; then
the free distortion coefficients ``k_index``; then the quadric ``q`` (9) if ``use_prior``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from retinalib.geometry._kernels import distort_point, distort_value


@njit(cache=True, inline="always")
def _project(cam, x):
    """Return A X + t of one camera (2, 4) at one point."""
    return (cam[0, 0] * x[0] + cam[0, 1] * x[1] + cam[0, 2] * x[2] + cam[0, 3],
            cam[1, 0] * x[0] + cam[1, 1] * x[1] + cam[1, 2] * x[2] + cam[1, 3])


@njit(cache=True, inline="always")
def _prior_value(q, y0, y1, y2):
    """Return f(X) = y^T A y + 2 b^T y - 1 of eq. 12 at y = X - o."""
    return (q[0] * y0 * y0 + q[1] * y1 * y1 + q[2] * y2 * y2
            + 2.0 * (q[3] * y0 * y1 + q[4] * y0 * y2 + q[5] * y1 * y2 + q[6] * y0 + q[7] * y1 + q[8] * y2) - 1.0)


@njit(cache=True, inline="always")
def _prior_half_slope(q, y0, y1, y2):
    """Return A y + b: half the gradient of f (eq. 12) at y = X - o."""
    return (q[0] * y0 + q[3] * y1 + q[4] * y2 + q[6], q[3] * y0 + q[1] * y1 + q[5] * y2 + q[7],
            q[4] * y0 + q[5] * y1 + q[2] * y2 + q[8])


@njit(cache=True)
def _upper_pairs(m):
    """Return the row and column indices (a, b), a <= b, of an m x m matrix's upper triangle."""
    count = m * (m + 1) // 2
    rows, cols = np.empty(count, np.int64), np.empty(count, np.int64)
    p = 0
    for a in range(m):
        for b in range(a, m):
            rows[p], cols[p] = a, b
            p += 1
    return rows, cols


@njit(cache=True)
def cost(cams, k, q, pts, obs, center, scale, distorted, origin, prior_w, use_prior):
    """Return 0.5 * (sum of squared reprojection residuals + sum of squared prior residuals), in pixels^2."""
    v, n = obs.shape[0], obs.shape[1]
    total = 0.0
    for i in range(v):
        for j in range(n):
            p0, p1 = _project(cams[i], pts[j])
            if distorted:
                xd, yd = distort_value((p0 - center[0]) / scale, (p1 - center[1]) / scale, k)
                p0, p1 = xd * scale + center[0], yd * scale + center[1]
            e0, e1 = p0 - obs[i, j, 0], p1 - obs[i, j, 1]
            total += e0 * e0 + e1 * e1
    if use_prior:
        for j in range(n):
            e = prior_w * _prior_value(q, pts[j, 0] - origin[0], pts[j, 1] - origin[1], pts[j, 2] - origin[2])
            total += e * e
    return 0.5 * total


@njit(cache=True)
def normal_equations(cams, k, k_index, q, pts, obs, center, scale, distorted, origin, prior_w, use_prior):
    """Return (U, gc, gv, rk, jq, jx, V, gp): J^T J and J^T r in the factored form of
    :class:`~retinalib.curvature.affine.bundle.Coupling`.

    Per observation the distortion Jacobian ``J_d`` (2 x 2; the identity without distortion) gives
    ``M = J_d^T J_d``: the camera block is ``M (x) [X, 1][X, 1]^T``, the camera-point rows ``G = M A``
    (``gv``), the point block ``A^T M A``. The distortion columns are ``scale J_k`` (``J_k`` of eq. 13-14).
    """
    v, n = obs.shape[0], obs.shape[1]
    nk = k_index.shape[0]
    nc = 8 * v
    ng = nc + nk + (9 if use_prior else 0)
    u = np.zeros((ng, ng))
    gc = np.zeros(ng)
    gv = np.empty((n, 2 * v, 3))
    rk = np.zeros((n, nk, 3))
    vb = np.zeros((n, 3, 3))
    gp = np.zeros((n, 3))
    jd = np.empty((2, 2))
    jkf = np.empty((2, 5))
    jk = np.empty((2, nk))
    h = np.empty((2, nk))
    m = np.empty((2, 2))
    xh = np.empty(4)
    # the camera block M (x) [X, 1][X, 1]^T is symmetric twice over: sum the 3 entries of M times the 10 of the
    # outer product per camera, and write the 8 x 8 block once at the end
    cam_sums = np.zeros((v, 3, 10))
    quad_c, quad_d = _upper_pairs(4)  # the order of the 10, as in :func:`schur`
    outer = np.empty((n, 10))
    for j in range(n):
        for e in range(10):
            c, c2 = quad_c[e], quad_d[e]
            outer[j, e] = (pts[j, c] if c < 3 else 1.0) * (pts[j, c2] if c2 < 3 else 1.0)
    for i in range(v):
        a = cams[i]
        for j in range(n):
            xh[0], xh[1], xh[2], xh[3] = pts[j, 0], pts[j, 1], pts[j, 2], 1.0
            p0, p1 = _project(a, pts[j])
            if distorted:
                xd, yd = distort_point((p0 - center[0]) / scale, (p1 - center[1]) / scale, k, jd, jkf)
                r0, r1 = xd * scale + center[0] - obs[i, j, 0], yd * scale + center[1] - obs[i, j, 1]
                for t in range(nk):
                    jk[0, t], jk[1, t] = scale * jkf[0, k_index[t]], scale * jkf[1, k_index[t]]
            else:
                jd[0, 0], jd[0, 1], jd[1, 0], jd[1, 1] = 1.0, 0.0, 0.0, 1.0
                r0, r1 = p0 - obs[i, j, 0], p1 - obs[i, j, 1]
            m[0, 0] = jd[0, 0] * jd[0, 0] + jd[1, 0] * jd[1, 0]
            m[1, 1] = jd[0, 1] * jd[0, 1] + jd[1, 1] * jd[1, 1]
            m[0, 1] = m[1, 0] = jd[0, 0] * jd[0, 1] + jd[1, 0] * jd[1, 1]
            qv0, qv1 = jd[0, 0] * r0 + jd[1, 0] * r1, jd[0, 1] * r0 + jd[1, 1] * r1  # J_d^T r
            base = 8 * i
            m00, m01, m11 = m[0, 0], m[0, 1], m[1, 1]
            for e in range(10):
                o = outer[j, e]
                cam_sums[i, 0, e] += m00 * o
                cam_sums[i, 1, e] += m01 * o
                cam_sums[i, 2, e] += m11 * o
            for s in range(2):
                qs = qv0 if s == 0 else qv1
                for c in range(4):
                    gc[base + 4 * s + c] += qs * xh[c]
                for col in range(3):  # G = M A, and the point's block and gradient
                    gv[j, 2 * i + s, col] = m[s, 0] * a[0, col] + m[s, 1] * a[1, col]
                    gp[j, col] += a[s, col] * qs
            for c1 in range(3):
                for c2 in range(3):
                    vb[j, c1, c2] += a[0, c1] * gv[j, 2 * i, c2] + a[1, c1] * gv[j, 2 * i + 1, c2]
            if nk:
                for t in range(nk):
                    h[0, t] = jd[0, 0] * jk[0, t] + jd[1, 0] * jk[1, t]  # J_d^T J_k
                    h[1, t] = jd[0, 1] * jk[0, t] + jd[1, 1] * jk[1, t]
                    gc[nc + t] += jk[0, t] * r0 + jk[1, t] * r1
                    for t2 in range(nk):
                        u[nc + t, nc + t2] += jk[0, t] * jk[0, t2] + jk[1, t] * jk[1, t2]
                    for s in range(2):
                        for c in range(4):
                            u[base + 4 * s + c, nc + t] += h[s, t] * xh[c]
                    for col in range(3):
                        rk[j, t, col] += h[0, t] * a[0, col] + h[1, t] * a[1, col]
    for i in range(v):
        base = 8 * i
        for e in range(10):
            c, c2 = quad_c[e], quad_d[e]
            for s in range(2):
                for s2 in range(2):
                    val = cam_sums[i, s + s2, e]  # M's entry (s, s2): 0 -> m00, 1 -> m01 = m10, 2 -> m11
                    u[base + 4 * s + c, base + 4 * s2 + c2] = val
                    u[base + 4 * s2 + c2, base + 4 * s + c] = val
        for row in range(base, base + 8):  # the camera x distortion blocks were summed above the diagonal
            for t in range(nk):
                u[nc + t, row] = u[row, nc + t]
    jq = np.zeros((n, 9))
    jx = np.zeros((n, 3))
    if use_prior:
        qs0 = nc + nk
        for j in range(n):
            y0, y1, y2 = pts[j, 0] - origin[0], pts[j, 1] - origin[1], pts[j, 2] - origin[2]
            e = prior_w * _prior_value(q, y0, y1, y2)
            jq[j, 0], jq[j, 1], jq[j, 2] = prior_w * y0 * y0, prior_w * y1 * y1, prior_w * y2 * y2
            jq[j, 3], jq[j, 4], jq[j, 5] = 2 * prior_w * y0 * y1, 2 * prior_w * y0 * y2, 2 * prior_w * y1 * y2
            jq[j, 6], jq[j, 7], jq[j, 8] = 2 * prior_w * y0, 2 * prior_w * y1, 2 * prior_w * y2
            # d f / d X = 2 (A y + b)
            s0, s1, s2 = _prior_half_slope(q, y0, y1, y2)
            jx[j, 0], jx[j, 1], jx[j, 2] = 2 * prior_w * s0, 2 * prior_w * s1, 2 * prior_w * s2
            for a1 in range(9):
                gc[qs0 + a1] += jq[j, a1] * e
                for a2 in range(9):
                    u[qs0 + a1, qs0 + a2] += jq[j, a1] * jq[j, a2]
            for c1 in range(3):
                gp[j, c1] += jx[j, c1] * e
                for c2 in range(3):
                    vb[j, c1, c2] += jx[j, c1] * jx[j, c2]
    return u, gc, gv, rk, jq, jx, vb, gp


#: Points per block of the Schur complement's camera product (:func:`schur`).
_CHUNK = 128


@njit(cache=True)
def schur(xh, gv, rk, jq, jx, v_inv, gp, use_prior):
    """Return sum_j W_j V_j^-1 W_j^T (P x P) and sum_j W_j V_j^-1 gp_j (P) from the factored W_j.

    The camera x camera block, ``sum_j T_j (x) [X, 1][X, 1]^T`` with ``T_j = G_j V_j^-1 G_j^T`` (2v x 2v), and the
    quadric x camera rows, ``sum_j jq_j (y_j (x) [X_j, 1])^T`` with ``y_j = G_j V_j^-1 jx_j``, are matrix products
    over blocks of points (BLAS); the distortion rows and the quadric's own block are accumulated point by point.
    """
    n, two_v = gv.shape[0], gv.shape[1]
    nk = rk.shape[1]
    nc = 4 * two_v
    ng = nc + nk + (9 if use_prior else 0)
    # T_j and [X, 1][X, 1]^T are symmetric: their upper triangles (pairs a <= b, c <= d) suffice; a chunk of
    # points at a time keeps the product's operand in cache (at 20 views T has 820 such entries per point)
    pair_a, pair_b = _upper_pairs(two_v)
    quad_c, quad_d = _upper_pairs(4)
    n_pairs = pair_a.shape[0]
    chunk = min(n, _CHUNK)
    t_chunk = np.empty((chunk, n_pairs))
    o_chunk = np.empty((10, chunk))
    acc = np.zeros((10, n_pairs))
    jq_chunk = np.empty((9, chunk))
    yx_chunk = np.empty((chunk, nc))
    cross_q = np.zeros((9, nc))
    z = np.empty((n, two_v))  # G V^-1 gp
    cross = np.zeros((nk, nc))  # distortion x camera
    s = np.zeros((ng, ng))
    rhs = np.zeros(ng)
    gb = np.empty((two_v, 3))
    rb = np.empty((nk, 3))
    vjx = np.empty(3)
    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        for j in range(start, stop):
            jj = j - start
            vi = v_inv[j]
            g = gv[j]
            for a in range(two_v):
                for c in range(3):
                    gb[a, c] = g[a, 0] * vi[0, c] + g[a, 1] * vi[1, c] + g[a, 2] * vi[2, c]
                z[j, a] = gb[a, 0] * gp[j, 0] + gb[a, 1] * gp[j, 1] + gb[a, 2] * gp[j, 2]
            p = 0
            for a in range(two_v):
                for b in range(a, two_v):
                    t_chunk[jj, p] = gb[a, 0] * g[b, 0] + gb[a, 1] * g[b, 1] + gb[a, 2] * g[b, 2]
                    p += 1
            for p in range(10):
                o_chunk[p, jj] = xh[j, quad_c[p]] * xh[j, quad_d[p]]
            for t in range(nk):
                for c in range(3):
                    rb[t, c] = rk[j, t, 0] * vi[0, c] + rk[j, t, 1] * vi[1, c] + rk[j, t, 2] * vi[2, c]
                rhs[nc + t] += rb[t, 0] * gp[j, 0] + rb[t, 1] * gp[j, 1] + rb[t, 2] * gp[j, 2]
                for t2 in range(nk):
                    s[nc + t, nc + t2] += rb[t, 0] * rk[j, t2, 0] + rb[t, 1] * rk[j, t2, 1] + rb[t, 2] * rk[j, t2, 2]
                for a in range(two_v):
                    val = rb[t, 0] * g[a, 0] + rb[t, 1] * g[a, 1] + rb[t, 2] * g[a, 2]
                    for c in range(4):
                        cross[t, 4 * a + c] += val * xh[j, c]
            if use_prior:  # the quadric's rows are the rank-one jq jx^T: contract V^-1 with jx once
                for c in range(3):
                    vjx[c] = vi[c, 0] * jx[j, 0] + vi[c, 1] * jx[j, 1] + vi[c, 2] * jx[j, 2]
                jvj = jx[j, 0] * vjx[0] + jx[j, 1] * vjx[1] + jx[j, 2] * vjx[2]
                vgp = vjx[0] * gp[j, 0] + vjx[1] * gp[j, 1] + vjx[2] * gp[j, 2]
                qs0 = nc + nk
                for a1 in range(9):
                    rhs[qs0 + a1] += jq[j, a1] * vgp
                    for a2 in range(9):
                        s[qs0 + a1, qs0 + a2] += jq[j, a1] * jvj * jq[j, a2]
                    for t in range(nk):
                        s[qs0 + a1, nc + t] += jq[j, a1] * (rk[j, t, 0] * vjx[0] + rk[j, t, 1] * vjx[1]
                                                            + rk[j, t, 2] * vjx[2])
                for a1 in range(9):
                    jq_chunk[a1, jj] = jq[j, a1]
                for a in range(two_v):  # the quadric x camera rows are jq (y (x) [X, 1])^T, y = G V^-1 jx
                    y = g[a, 0] * vjx[0] + g[a, 1] * vjx[1] + g[a, 2] * vjx[2]
                    for c in range(4):
                        yx_chunk[jj, 4 * a + c] = y * xh[j, c]
        m = stop - start
        if m == chunk:
            acc += o_chunk @ t_chunk
            if use_prior:
                cross_q += jq_chunk @ yx_chunk
        else:
            acc += np.ascontiguousarray(o_chunk[:, :m]) @ np.ascontiguousarray(t_chunk[:m])
            if use_prior:
                cross_q += np.ascontiguousarray(jq_chunk[:, :m]) @ np.ascontiguousarray(yx_chunk[:m])
    for p in range(n_pairs):
        a, b = pair_a[p], pair_b[p]
        for e in range(10):
            c, d = quad_c[e], quad_d[e]
            val = acc[e, p]
            s[4 * a + c, 4 * b + d] = s[4 * a + d, 4 * b + c] = val  # the [X, 1] factor is symmetric in (c, d)
            s[4 * b + d, 4 * a + c] = s[4 * b + c, 4 * a + d] = val  # and the whole block in (a, b)
    rz = z.T @ xh  # (2v, 4)
    for a in range(two_v):
        for c in range(4):
            rhs[4 * a + c] = rz[a, c]
    for col in range(nc):
        for t in range(nk):
            s[nc + t, col] = s[col, nc + t] = cross[t, col]
        if use_prior:
            for a1 in range(9):
                s[nc + nk + a1, col] = s[col, nc + nk + a1] = cross_q[a1, col]
    if use_prior and nk:
        for a1 in range(9):
            for t in range(nk):
                s[nc + t, nc + nk + a1] = s[nc + nk + a1, nc + t]
    return s, rhs


@njit(cache=True)
def times(xh, gv, rk, jq, jx, dg, use_prior):
    """Return W_j^T dg for every point (n, 3) from the factored W_j."""
    n, two_v = gv.shape[0], gv.shape[1]
    nk = rk.shape[1]
    nc = 4 * two_v
    out = np.zeros((n, 3))
    for j in range(n):
        for a in range(two_v):
            e = (xh[j, 0] * dg[4 * a] + xh[j, 1] * dg[4 * a + 1] + xh[j, 2] * dg[4 * a + 2]
                 + xh[j, 3] * dg[4 * a + 3])
            for c in range(3):
                out[j, c] += e * gv[j, a, c]
        for t in range(nk):
            for c in range(3):
                out[j, c] += rk[j, t, c] * dg[nc + t]
        if use_prior:
            e = 0.0
            for a1 in range(9):
                e += jq[j, a1] * dg[nc + nk + a1]
            for c in range(3):
                out[j, c] += jx[j, c] * e
    return out


@njit(cache=True)
def point_blocks_times(blocks, y):
    """Return blocks[j] @ y[j] for every point: (n, 3, 3) times (n, 3)."""
    n = y.shape[0]
    out = np.empty((n, 3))
    for j in range(n):
        for c in range(3):
            out[j, c] = blocks[j, c, 0] * y[j, 0] + blocks[j, c, 1] * y[j, 1] + blocks[j, c, 2] * y[j, 2]
    return out


@njit(cache=True)
def times_transpose(xh, gv, rk, jq, jx, y, use_prior):
    """Return sum_j W_j y_j (P) for point vectors ``y`` (n, 3): the transpose of :func:`times`."""
    n, two_v = gv.shape[0], gv.shape[1]
    nk = rk.shape[1]
    nc = 4 * two_v
    out = np.zeros(nc + nk + (9 if use_prior else 0))
    for j in range(n):
        for a in range(two_v):
            e = gv[j, a, 0] * y[j, 0] + gv[j, a, 1] * y[j, 1] + gv[j, a, 2] * y[j, 2]
            for c in range(4):
                out[4 * a + c] += e * xh[j, c]
        for t in range(nk):
            out[nc + t] += rk[j, t, 0] * y[j, 0] + rk[j, t, 1] * y[j, 1] + rk[j, t, 2] * y[j, 2]
        if use_prior:
            e = jx[j, 0] * y[j, 0] + jx[j, 1] * y[j, 1] + jx[j, 2] * y[j, 2]
            for a1 in range(9):
                out[nc + nk + a1] += jq[j, a1] * e
    return out


@njit(cache=True)
def geodesic_gradient(cams, k, k_index, q, pts, obs, center, scale, distorted, origin, prior_w, use_prior, d_cams,
                      d_k, d_q, d_pts, h):
    """Return J^T r'' as (gc, gp), the global and point parts, for the step ``v`` = (``d_cams``, the free
    distortion steps ``d_k``, ``d_q``, ``d_pts``): the right-hand side of the geodesic acceleration.

    ``r''`` is the second directional derivative of the residuals along ``v``, by the finite difference of
    Transtrum and Sethna (2012): ``r'' = (2 / h) ((r(x + h v) - r(x)) / h - J v)``. J and r are those of
    :func:`normal_equations` (one pass over the observations, the same layout). Without distortion the
    reprojection part is exact: ``2 dA dX``, the bilinear term of ``A X + t``.
    """
    v, n = obs.shape[0], obs.shape[1]
    nk = k_index.shape[0]
    nc = 8 * v
    ng = nc + nk + (9 if use_prior else 0)
    gc = np.zeros(ng)
    gp = np.zeros((n, 3))
    jd = np.empty((2, 2))
    jkf = np.empty((2, 5))
    kh = k.copy()
    for t in range(nk):
        kh[k_index[t]] += h * d_k[t]
    for i in range(v):
        a, da = cams[i], d_cams[i]
        for j in range(n):
            x, dx = pts[j], d_pts[j]
            p0, p1 = _project(a, x)
            # J v of the projection: dA X + dt + A dX; its second order along v is dA dX
            dp0 = (da[0, 0] * x[0] + da[0, 1] * x[1] + da[0, 2] * x[2] + da[0, 3]
                   + a[0, 0] * dx[0] + a[0, 1] * dx[1] + a[0, 2] * dx[2])
            dp1 = (da[1, 0] * x[0] + da[1, 1] * x[1] + da[1, 2] * x[2] + da[1, 3]
                   + a[1, 0] * dx[0] + a[1, 1] * dx[1] + a[1, 2] * dx[2])
            q0 = da[0, 0] * dx[0] + da[0, 1] * dx[1] + da[0, 2] * dx[2]
            q1 = da[1, 0] * dx[0] + da[1, 1] * dx[1] + da[1, 2] * dx[2]
            ph0, ph1 = p0 + h * dp0 + h * h * q0, p1 + h * dp1 + h * h * q1  # exactly (A + h dA)(X + h dX) + t + h dt
            if distorted:
                xd, yd = distort_point((p0 - center[0]) / scale, (p1 - center[1]) / scale, k, jd, jkf)
                xh_, yh_ = distort_value((ph0 - center[0]) / scale, (ph1 - center[1]) / scale, kh)
                jv0 = jd[0, 0] * dp0 + jd[0, 1] * dp1
                jv1 = jd[1, 0] * dp0 + jd[1, 1] * dp1
                for t in range(nk):
                    jv0 += scale * jkf[0, k_index[t]] * d_k[t]
                    jv1 += scale * jkf[1, k_index[t]] * d_k[t]
                d0, d1 = (xh_ - xd) * scale, (yh_ - yd) * scale  # r(x + h v) - r(x)
            else:
                jd[0, 0], jd[0, 1], jd[1, 0], jd[1, 1] = 1.0, 0.0, 0.0, 1.0
                jv0, jv1 = dp0, dp1
                d0, d1 = ph0 - p0, ph1 - p1
            s0 = (2.0 / h) * (d0 / h - jv0)
            s1 = (2.0 / h) * (d1 / h - jv1)
            qv0, qv1 = jd[0, 0] * s0 + jd[1, 0] * s1, jd[0, 1] * s0 + jd[1, 1] * s1  # J_d^T r''
            base = 8 * i
            for c in range(3):
                gc[base + c] += qv0 * x[c]
                gc[base + 4 + c] += qv1 * x[c]
                gp[j, c] += a[0, c] * qv0 + a[1, c] * qv1
            gc[base + 3] += qv0
            gc[base + 7] += qv1
            if distorted:
                for t in range(nk):
                    gc[nc + t] += scale * (jkf[0, k_index[t]] * s0 + jkf[1, k_index[t]] * s1)
    if use_prior:
        qs0 = nc + nk
        qh = q + h * d_q
        for j in range(n):
            y0, y1, y2 = pts[j, 0] - origin[0], pts[j, 1] - origin[1], pts[j, 2] - origin[2]
            dy0, dy1, dy2 = d_pts[j, 0], d_pts[j, 1], d_pts[j, 2]
            f0 = _prior_value(q, y0, y1, y2)
            fh = _prior_value(qh, y0 + h * dy0, y1 + h * dy1, y2 + h * dy2)
            jq0, jq1, jq2 = y0 * y0, y1 * y1, y2 * y2
            jq3, jq4, jq5 = 2 * y0 * y1, 2 * y0 * y2, 2 * y1 * y2
            s0, s1, s2 = _prior_half_slope(q, y0, y1, y2)
            jx0, jx1, jx2 = 2 * s0, 2 * s1, 2 * s2
            jv = (jq0 * d_q[0] + jq1 * d_q[1] + jq2 * d_q[2] + jq3 * d_q[3] + jq4 * d_q[4] + jq5 * d_q[5]
                  + 2 * (y0 * d_q[6] + y1 * d_q[7] + y2 * d_q[8]) + jx0 * dy0 + jx1 * dy1 + jx2 * dy2)
            s = prior_w * (2.0 / h) * ((fh - f0) / h - jv)
            w = prior_w * s
            gc[qs0 + 0] += w * jq0
            gc[qs0 + 1] += w * jq1
            gc[qs0 + 2] += w * jq2
            gc[qs0 + 3] += w * jq3
            gc[qs0 + 4] += w * jq4
            gc[qs0 + 5] += w * jq5
            gc[qs0 + 6] += w * 2 * y0
            gc[qs0 + 7] += w * 2 * y1
            gc[qs0 + 8] += w * 2 * y2
            gp[j, 0] += w * jx0
            gp[j, 1] += w * jx1
            gp[j, 2] += w * jx2
    return gc, gp
