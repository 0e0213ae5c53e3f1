"""Compiled inner loops of the perspective bundle adjustment (numba): one pass over the observations.

:meth:`retinalib.sfm.perspective.PerspectiveProblem.normal_equations_reference` is the
vectorised numpy statement of the same sums (and is tested against finite differences);
these kernels compute them in one pass without the (views x points x 2 x 6) temporaries,
which is what made an iteration cost milliseconds on small problems. Equality with the
reference is tested.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _distort(x, y, k, jd, jkf):
    """Return the distorted (xd, yd) of eq. 13-14; fill jd (2x2) and jkf (2x5, all five coefficients)."""
    k1, k2, k3, p1, p2 = k[0], k[1], k[2], k[3], k[4]
    r2 = x * x + y * y
    r4 = r2 * r2
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    g = 2.0 * k1 + 4.0 * k2 * r2 + 6.0 * k3 * r4
    cross = g * x * y + 2.0 * p1 * x + 2.0 * p2 * y
    jd[0, 0] = radial + g * x * x + 2.0 * p1 * y + 6.0 * p2 * x
    jd[0, 1] = cross
    jd[1, 0] = cross
    jd[1, 1] = radial + g * y * y + 6.0 * p1 * y + 2.0 * p2 * x
    jkf[0, 0], jkf[1, 0] = x * r2, y * r2
    jkf[0, 1], jkf[1, 1] = x * r4, y * r4
    jkf[0, 2], jkf[1, 2] = x * r4 * r2, y * r4 * r2
    jkf[0, 3], jkf[1, 3] = 2.0 * x * y, r2 + 2.0 * y * y
    jkf[0, 4], jkf[1, 4] = r2 + 2.0 * x * x, 2.0 * x * y
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


@njit(cache=True)
def residual_sum(rot, cen, pts, k, obs, vis, f, cx, cy, sphere, prior_w, use_prior):
    """Return 0.5 * (sum of squared reprojection residuals + sum of squared prior residuals)."""
    v, n = vis.shape
    jd = np.empty((2, 2))
    jkf = np.empty((2, 5))
    total = 0.0
    for i in range(v):
        r = rot[i]
        for j in range(n):
            if not vis[i, j]:
                continue
            d0, d1, d2 = pts[j, 0] - cen[i, 0], pts[j, 1] - cen[i, 1], pts[j, 2] - cen[i, 2]
            p0 = r[0, 0] * d0 + r[0, 1] * d1 + r[0, 2] * d2
            p1 = r[1, 0] * d0 + r[1, 1] * d1 + r[1, 2] * d2
            p2 = r[2, 0] * d0 + r[2, 1] * d1 + r[2, 2] * d2
            xd, yd = _distort(p0 / p2, p1 / p2, k, jd, jkf)
            ex = f * xd + cx - obs[i, j, 0]
            ey = f * yd + cy - obs[i, j, 1]
            total += ex * ex + ey * ey
    if use_prior:
        for j in range(n):
            d = np.sqrt((pts[j, 0] - sphere[0]) ** 2 + (pts[j, 1] - sphere[1]) ** 2 + (pts[j, 2] - sphere[2]) ** 2)
            e = prior_w * (d - sphere[3])
            total += e * e
    return 0.5 * total


@njit(cache=True)
def normal_equations(rot, cen, pts, k, k_index, obs, vis, f, cx, cy, sphere, prior_w, use_prior):
    """Return (U, gc, W, V, gp) of J^T J and J^T r: global (6 v + |k| + 4 sphere), coupling, point blocks.

    Global parameters per view: rotation increment (R <- exp(d omega) R) then projection centre;
    then the free distortion coefficients ``k_index``; then the sphere (c, R) if ``use_prior``.
    The prior's rows are folded into W (its global x point block is ``jq jx^T``).
    """
    v, n = vis.shape
    nk = k_index.shape[0]
    nc = 6 * v
    ng = nc + nk + (4 if use_prior else 0)
    u = np.zeros((ng, ng))
    gc = np.zeros(ng)
    w = np.zeros((n, ng, 3))
    vb = np.zeros((n, 3, 3))
    gp = np.zeros((n, 3))
    jd = np.empty((2, 2))
    jkf = np.empty((2, 5))
    a = np.empty((2, 3))
    jx = np.empty((2, 3))
    jcam = np.empty((2, 6))
    jk = np.empty((2, nk))
    for i in range(v):
        r = rot[i]
        o = 6 * i
        for j in range(n):
            if not vis[i, j]:
                continue
            d0, d1, d2 = pts[j, 0] - cen[i, 0], pts[j, 1] - cen[i, 1], pts[j, 2] - cen[i, 2]
            q0 = r[0, 0] * d0 + r[0, 1] * d1 + r[0, 2] * d2
            q1 = r[1, 0] * d0 + r[1, 1] * d1 + r[1, 2] * d2
            q2 = r[2, 0] * d0 + r[2, 1] * d1 + r[2, 2] * d2
            iz = 1.0 / q2
            x, y = q0 * iz, q1 * iz
            xd, yd = _distort(x, y, k, jd, jkf)
            res0 = f * xd + cx - obs[i, j, 0]
            res1 = f * yd + cy - obs[i, j, 1]
            # a = f jd d(uv)/d(pc), d(uv)/d(pc) = [[iz, 0, -x iz], [0, iz, -y iz]]
            for s in range(2):
                a[s, 0] = f * jd[s, 0] * iz
                a[s, 1] = f * jd[s, 1] * iz
                a[s, 2] = -f * (jd[s, 0] * x + jd[s, 1] * y) * iz
            for s in range(2):
                for c in range(3):
                    jx[s, c] = a[s, 0] * r[0, c] + a[s, 1] * r[1, c] + a[s, 2] * r[2, c]
                # -a [pc]_x: columns d/d(omega)
                jcam[s, 0] = -(a[s, 1] * q2 - a[s, 2] * q1)
                jcam[s, 1] = -(a[s, 2] * q0 - a[s, 0] * q2)
                jcam[s, 2] = -(a[s, 0] * q1 - a[s, 1] * q0)
                jcam[s, 3] = -jx[s, 0]
                jcam[s, 4] = -jx[s, 1]
                jcam[s, 5] = -jx[s, 2]
                for t in range(nk):
                    jk[s, t] = f * jkf[s, k_index[t]]
            for p in range(6):
                gc[o + p] += jcam[0, p] * res0 + jcam[1, p] * res1
                for q in range(p, 6):
                    u[o + p, o + q] += jcam[0, p] * jcam[0, q] + jcam[1, p] * jcam[1, q]
                for t in range(nk):
                    u[o + p, nc + t] += jcam[0, p] * jk[0, t] + jcam[1, p] * jk[1, t]
                for c in range(3):
                    w[j, o + p, c] += jcam[0, p] * jx[0, c] + jcam[1, p] * jx[1, c]
            for t in range(nk):
                gc[nc + t] += jk[0, t] * res0 + jk[1, t] * res1
                for t2 in range(t, nk):
                    u[nc + t, nc + t2] += jk[0, t] * jk[0, t2] + jk[1, t] * jk[1, t2]
                for c in range(3):
                    w[j, nc + t, c] += jk[0, t] * jx[0, c] + jk[1, t] * jx[1, c]
            for c in range(3):
                gp[j, c] += jx[0, c] * res0 + jx[1, c] * res1
                for c2 in range(3):
                    vb[j, c, c2] += jx[0, c] * jx[0, c2] + jx[1, c] * jx[1, c2]
    if use_prior:
        base = nc + nk
        for j in range(n):
            e0, e1, e2 = pts[j, 0] - sphere[0], pts[j, 1] - sphere[1], pts[j, 2] - sphere[2]
            d = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            un = (e0 / d, e1 / d, e2 / d)
            e = prior_w * (d - sphere[3])
            jq = (-prior_w * un[0], -prior_w * un[1], -prior_w * un[2], -prior_w)
            for p in range(4):
                gc[base + p] += jq[p] * e
                for q in range(p, 4):
                    u[base + p, base + q] += jq[p] * jq[q]
                for c in range(3):
                    w[j, base + p, c] += jq[p] * prior_w * un[c]
            for c in range(3):
                gp[j, c] += prior_w * un[c] * e
                for c2 in range(3):
                    vb[j, c, c2] += prior_w * prior_w * un[c] * un[c2]
    for p in range(ng):  # U was filled on and above the diagonal
        for q in range(p + 1, ng):
            u[q, p] = u[p, q]
    return u, gc, w, vb, gp


@njit(cache=True)
def schur(w, v_inv, gp):
    """Return sum_j W_j V_j^-1 W_j^T (P x P) and sum_j W_j V_j^-1 gp_j, skipping the zero rows of each W_j."""
    n, ng, _ = w.shape
    s = np.zeros((ng, ng))
    rhs = np.zeros(ng)
    y = np.empty((ng, 3))
    active = np.empty(ng, np.int64)
    for j in range(n):
        m = 0
        for p in range(ng):
            if w[j, p, 0] != 0.0 or w[j, p, 1] != 0.0 or w[j, p, 2] != 0.0:
                active[m] = p
                m += 1
        vi = v_inv[j]
        for a in range(m):
            p = active[a]
            for c in range(3):
                y[p, c] = w[j, p, 0] * vi[0, c] + w[j, p, 1] * vi[1, c] + w[j, p, 2] * vi[2, c]
            rhs[p] += y[p, 0] * gp[j, 0] + y[p, 1] * gp[j, 1] + y[p, 2] * gp[j, 2]
            for b in range(a, m):
                q = active[b]
                s[p, q] += y[p, 0] * w[j, q, 0] + y[p, 1] * w[j, q, 1] + y[p, 2] * w[j, q, 2]
    for p in range(ng):
        for q in range(p + 1, ng):
            if s[p, q] != 0.0 or s[q, p] != 0.0:
                total = s[p, q] + s[q, p]  # only one of the two was accumulated (active rows are sorted)
                s[p, q] = total
                s[q, p] = total
    return s, rhs
