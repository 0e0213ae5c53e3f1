"""Compiled inner loops of the perspective bundle adjustment (numba): one pass over the observations.

The kernels compute the normal equations in one pass, without the (views x points x 2 x 6)
temporaries whose allocation dominates an iteration on small problems. ``tests/test_perspective.py``
holds the vectorised numpy statement of the same sums (``normal_equations_reference``), tests it
against finite differences, and these kernels against it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from retinalib.curvature import levenberg_marquardt as lm
from retinalib.geometry._kernels import distort_point, distort_value, log_rotation, rodrigues


@njit(cache=True, inline="always")
def _to_camera(r, c, x):
    """Return R (X - C), the point in the camera's frame."""
    d0, d1, d2 = x[0] - c[0], x[1] - c[1], x[2] - c[2]
    return (r[0, 0] * d0 + r[0, 1] * d1 + r[0, 2] * d2, r[1, 0] * d0 + r[1, 1] * d1 + r[1, 2] * d2,
            r[2, 0] * d0 + r[2, 1] * d1 + r[2, 2] * d2)


@njit(cache=True)
def residual_sum(rot, cen, pts, k, obs, vis, f, cx, cy, sphere, prior_w, use_prior):
    """Return 0.5 * (sum of squared reprojection residuals + sum of squared prior residuals)."""
    v, n = vis.shape
    total = 0.0
    for i in range(v):
        r = rot[i]
        for j in range(n):
            if not vis[i, j]:
                continue
            p0, p1, p2 = _to_camera(r, cen[i], pts[j])
            xd, yd = distort_value(p0 / p2, p1 / p2, k)
            ex = f * xd + cx - obs[i, j, 0]
            ey = f * yd + cy - obs[i, j, 1]
            total += ex * ex + ey * ey
    if use_prior:
        for j in range(n):
            d = np.sqrt((pts[j, 0] - sphere[0]) ** 2 + (pts[j, 1] - sphere[1]) ** 2 + (pts[j, 2] - sphere[2]) ** 2)
            e = prior_w * (d - sphere[3])
            total += e * e
    return 0.5 * total


@njit(cache=True, inline="always")
def _observation_buffers(nk):
    """Return the work arrays :func:`_observation` fills: jd (2 x 2), jkf (2 x 5), a, jx (2 x 3), jcam (2 x 6),
    jk (2 x nk)."""
    return (np.empty((2, 2)), np.empty((2, 5)), np.empty((2, 3)), np.empty((2, 3)), np.empty((2, 6)),
            np.empty((2, nk)))


@njit(cache=True, inline="always")
def _observation(r, c, x, k, k_index, f, cx, cy, o0, o1, jd, jkf, a, jx, jcam, jk):
    """Return the reprojection residual (res0, res1) of one observation and fill its Jacobian: ``jcam`` (2 x 6:
    rotation increment, centre), ``jk`` (2 x |k|: the free distortion coefficients), ``jx`` (2 x 3: the point)."""
    nk = k_index.shape[0]
    q0, q1, q2 = _to_camera(r, c, x)
    iz = 1.0 / q2
    u, v = q0 * iz, q1 * iz
    xd, yd = distort_point(u, v, k, jd, jkf)
    res0 = f * xd + cx - o0
    res1 = f * yd + cy - o1
    # a = f jd d(uv)/d(pc), d(uv)/d(pc) = [[iz, 0, -u iz], [0, iz, -v iz]]
    for s in range(2):
        a[s, 0] = f * jd[s, 0] * iz
        a[s, 1] = f * jd[s, 1] * iz
        a[s, 2] = -f * (jd[s, 0] * u + jd[s, 1] * v) * iz
    for s in range(2):
        for col in range(3):
            jx[s, col] = a[s, 0] * r[0, col] + a[s, 1] * r[1, col] + a[s, 2] * r[2, col]
        # -a [pc]_x: columns d/d(omega)
        jcam[s, 0] = -(a[s, 1] * q2 - a[s, 2] * q1)
        jcam[s, 1] = -(a[s, 2] * q0 - a[s, 0] * q2)
        jcam[s, 2] = -(a[s, 0] * q1 - a[s, 1] * q0)
        jcam[s, 3] = -jx[s, 0]
        jcam[s, 4] = -jx[s, 1]
        jcam[s, 5] = -jx[s, 2]
        for t in range(nk):
            jk[s, t] = f * jkf[s, k_index[t]]
    return res0, res1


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
    jd, jkf, a, jx, jcam, jk = _observation_buffers(nk)
    for i in range(v):
        r = rot[i]
        o = 6 * i
        for j in range(n):
            if not vis[i, j]:
                continue
            res0, res1 = _observation(r, cen[i], pts[j], k, k_index, f, cx, cy, obs[i, j, 0], obs[i, j, 1], jd, jkf, a,
                                      jx, jcam, jk)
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
def geodesic_gradient(rot, cen, pts, k, k_index, obs, vis, f, cx, cy, sphere, prior_w, use_prior, dg, dpts, h):
    """Return J^T r'' as (gc, gp) for the step (``dg``, ``dpts``): the right-hand side of the geodesic acceleration.

    ``r'' = (2 / h) ((r(x + h v) - r(x)) / h - J v)`` (Transtrum and Sethna 2012), with ``x + h v`` the
    driver's retraction (R <- exp(h d omega) R, the rest additive) and J those of :func:`normal_equations`
    (the same per-observation Jacobian, :func:`_observation`).
    """
    v, n = vis.shape
    nk = k_index.shape[0]
    nc = 6 * v
    ng = nc + nk + (4 if use_prior else 0)
    gc = np.zeros(ng)
    gp = np.zeros((n, 3))
    jd, jkf, a, jx, jcam, jk = _observation_buffers(nk)
    kh = k.copy()
    for t in range(nk):
        kh[k_index[t]] += h * dg[nc + t]
    xh = np.empty(3)
    ch = np.empty(3)
    for i in range(v):
        r = rot[i]
        o = 6 * i
        rh = rodrigues(h * dg[o:o + 3]) @ r
        for c in range(3):
            ch[c] = cen[i, c] + h * dg[o + 3 + c]
        for j in range(n):
            if not vis[i, j]:
                continue
            res0, res1 = _observation(r, cen[i], pts[j], k, k_index, f, cx, cy, obs[i, j, 0], obs[i, j, 1], jd, jkf, a,
                                      jx, jcam, jk)
            jv0, jv1 = 0.0, 0.0
            for q in range(6):
                jv0 += jcam[0, q] * dg[o + q]
                jv1 += jcam[1, q] * dg[o + q]
            for t in range(nk):
                jv0 += jk[0, t] * dg[nc + t]
                jv1 += jk[1, t] * dg[nc + t]
            for c in range(3):
                jv0 += jx[0, c] * dpts[j, c]
                jv1 += jx[1, c] * dpts[j, c]
                xh[c] = pts[j, c] + h * dpts[j, c]
            q0, q1, q2 = _to_camera(rh, ch, xh)
            xd, yd = distort_value(q0 / q2, q1 / q2, kh)
            s0 = (2.0 / h) * ((f * xd + cx - obs[i, j, 0] - res0) / h - jv0)
            s1 = (2.0 / h) * ((f * yd + cy - obs[i, j, 1] - res1) / h - jv1)
            for q in range(6):
                gc[o + q] += jcam[0, q] * s0 + jcam[1, q] * s1
            for t in range(nk):
                gc[nc + t] += jk[0, t] * s0 + jk[1, t] * s1
            for c in range(3):
                gp[j, c] += jx[0, c] * s0 + jx[1, c] * s1
    if use_prior:
        base = nc + nk
        ds = dg[base:base + 4]
        for j in range(n):
            e0, e1, e2 = pts[j, 0] - sphere[0], pts[j, 1] - sphere[1], pts[j, 2] - sphere[2]
            d = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            un0, un1, un2 = e0 / d, e1 / d, e2 / d
            h0 = pts[j, 0] + h * dpts[j, 0] - sphere[0] - h * ds[0]
            h1 = pts[j, 1] + h * dpts[j, 1] - sphere[1] - h * ds[1]
            h2 = pts[j, 2] + h * dpts[j, 2] - sphere[2] - h * ds[2]
            step = np.sqrt(h0 * h0 + h1 * h1 + h2 * h2) - d - h * ds[3]  # (d - R) at x + h v minus at x
            # d (d - R) along v: un . (dX - dc) - dR
            jv = un0 * (dpts[j, 0] - ds[0]) + un1 * (dpts[j, 1] - ds[1]) + un2 * (dpts[j, 2] - ds[2]) - ds[3]
            e = prior_w * prior_w * (2.0 / h) * (step / h - jv)  # prior_w times the prior residual's r''
            gc[base + 0] -= e * un0
            gc[base + 1] -= e * un1
            gc[base + 2] -= e * un2
            gc[base + 3] -= e
            gp[j, 0] += e * un0
            gp[j, 1] += e * un1
            gp[j, 2] += e * un2
    return gc, gp


@njit(cache=True)
def schur(w, v_inv, gp):
    """Return sum_j W_j V_j^-1 W_j^T (P x P) and sum_j W_j V_j^-1 gp_j as one matrix product (BLAS).

    With Y = [W_1 V_1^-1, ..., W_n V_n^-1] (P x 3n) and A = [W_1, ..., W_n]^T (3n x P) the sum
    is Y A; most rows of W_j are nonzero for fundus sets (every view sees most points), so
    the dense product beats a sparse accumulation.
    """
    n, ng, _ = w.shape
    y = np.empty((ng, 3 * n))
    a = np.empty((3 * n, ng))
    for j in range(n):
        vi = v_inv[j]
        for p in range(ng):
            w0, w1, w2 = w[j, p, 0], w[j, p, 1], w[j, p, 2]
            a[3 * j, p], a[3 * j + 1, p], a[3 * j + 2, p] = w0, w1, w2
            y[p, 3 * j] = w0 * vi[0, 0] + w1 * vi[1, 0] + w2 * vi[2, 0]
            y[p, 3 * j + 1] = w0 * vi[0, 1] + w1 * vi[1, 1] + w2 * vi[2, 1]
            y[p, 3 * j + 2] = w0 * vi[0, 2] + w1 * vi[1, 2] + w2 * vi[2, 2]
    s = y @ a
    rhs = y @ gp.reshape(3 * n)
    return 0.5 * (s + s.T), rhs


# ---------------------------------------------------------------- the whole Levenberg-Marquardt loop


@njit(cache=True)
def unpack(g, v, k_index, use_prior):
    """Return (rotations, centres, kc1..kc5, sphere) of the global parameter vector."""
    rot = np.empty((v, 3, 3))
    cen = np.empty((v, 3))
    for i in range(v):
        rot[i] = rodrigues(g[6 * i:6 * i + 3])
        cen[i] = g[6 * i + 3:6 * i + 6]
    k = np.zeros(5)
    nk = k_index.shape[0]
    for t in range(nk):
        k[k_index[t]] = g[6 * v + t]
    sphere = np.zeros(4)
    if use_prior:
        sphere[:] = g[6 * v + nk:6 * v + nk + 4]
    return rot, cen, k, sphere


@njit(cache=True)
def _solve_scaled(a, b):
    """Solve a x = b (a Jacobi-scaled, damped normal matrix) by Gaussian elimination with partial pivoting.

    Written out so that a singular or non-finite system never raises inside the compiled loop:
    a pivot below 1e-13 of the largest leaves its unknown at zero (a minimum-change step), and
    a non-finite system gives a zero step, which the damping loop then rejects.
    """
    n = b.shape[0]
    m = a.copy()
    x = b.copy()
    if not (np.isfinite(m).all() and np.isfinite(x).all()):
        return np.zeros(n)
    tol = 1e-13 * max(np.abs(m).max(), 1e-300)
    perm = np.arange(n)
    usable = np.ones(n, np.bool_)
    for col in range(n):
        piv = col + np.argmax(np.abs(m[col:, col]))
        if piv != col:
            for c in range(n):
                m[col, c], m[piv, c] = m[piv, c], m[col, c]
            x[col], x[piv] = x[piv], x[col]
            perm[col], perm[piv] = perm[piv], perm[col]
        if abs(m[col, col]) < tol:
            usable[col] = False
            continue
        for r in range(col + 1, n):
            factor = m[r, col] / m[col, col]
            if factor != 0.0:
                for c in range(col, n):
                    m[r, c] -= factor * m[col, c]
                x[r] -= factor * x[col]
    out = np.zeros(n)
    for col in range(n - 1, -1, -1):
        if not usable[col]:
            continue
        total = x[col]
        for c in range(col + 1, n):
            total -= m[col, c] * out[c]
        out[col] = total / m[col, col]
    return out


@njit(cache=True)
def _damped_step(u, gc, w, vb, gp, du, dv, lam, free_idx):
    """Return the damped Gauss-Newton step (dg, dpoints), the decrease its model predicts, and the damped system
    (:func:`_damped_solve` solves it for another right-hand side): the points eliminated by the Schur
    complement, the reduced system Jacobi-scaled."""
    ng, n, nf = u.shape[0], vb.shape[0], free_idx.shape[0]
    v_inv = lm.damped_point_inverses(vb, dv, lam)
    reduced, rhs_w = schur(w, v_inv, gp)
    sf = np.empty((nf, nf))
    scale = np.empty(nf)
    for a in range(nf):
        p = free_idx[a]
        scale[a] = 1.0 / np.sqrt(max(u[p, p] + lam * du[p] - reduced[p, p], 1e-300))
    for a in range(nf):
        p = free_idx[a]
        for b in range(nf):
            q = free_idx[b]
            val = u[p, q] - reduced[p, q]
            if p == q:
                val += lam * du[p]
            sf[a, b] = val * scale[a] * scale[b]
    dg, dpts = _damped_solve(sf, scale, v_inv, w, gc, gp, rhs_w, free_idx)
    grad_dot = 0.0
    damp = 0.0
    for p in range(ng):
        grad_dot += gc[p] * dg[p]
        damp += du[p] * dg[p] * dg[p]
    for j in range(n):
        for c in range(3):
            grad_dot += gp[j, c] * dpts[j, c]
            damp += dv[j, c] * dpts[j, c] * dpts[j, c]
    return dg, dpts, 0.5 * (-grad_dot + lam * damp), sf, scale, v_inv


@njit(cache=True)
def _coupled(w, v_inv, gp):
    """Return sum_j W_j V_j^-1 gp_j (P)."""
    n, ng, _ = w.shape
    out = np.zeros(ng)
    for j in range(n):
        vi = v_inv[j]
        y0 = vi[0, 0] * gp[j, 0] + vi[0, 1] * gp[j, 1] + vi[0, 2] * gp[j, 2]
        y1 = vi[1, 0] * gp[j, 0] + vi[1, 1] * gp[j, 1] + vi[1, 2] * gp[j, 2]
        y2 = vi[2, 0] * gp[j, 0] + vi[2, 1] * gp[j, 1] + vi[2, 2] * gp[j, 2]
        for p in range(ng):
            out[p] += w[j, p, 0] * y0 + w[j, p, 1] * y1 + w[j, p, 2] * y2
    return out


@njit(cache=True)
def _damped_solve(sf, scale, v_inv, w, gc, gp, rhs_w, free_idx):
    """Return (dg, dpoints) = -(J^T J + lam D)^-1 (gc, gp) with the damped system of :func:`_damped_step`;
    ``rhs_w`` is sum_j W_j V_j^-1 gp_j (:func:`_coupled`)."""
    ng, n, nf = gc.shape[0], gp.shape[0], free_idx.shape[0]
    rf = np.empty(nf)
    for a in range(nf):
        p = free_idx[a]
        rf[a] = scale[a] * (-gc[p] + rhs_w[p])
    x = _solve_scaled(sf, rf)
    dg = np.zeros(ng)
    for a in range(nf):
        dg[free_idx[a]] = scale[a] * x[a]
    dpts = np.empty((n, 3))
    for j in range(n):
        bj = gp[j].copy()
        for p in range(ng):
            if dg[p] != 0.0:
                for c in range(3):
                    bj[c] += w[j, p, c] * dg[p]
        for c in range(3):
            dpts[j, c] = -(v_inv[j, c, 0] * bj[0] + v_inv[j, c, 1] * bj[1] + v_inv[j, c, 2] * bj[2])
    return dg, dpts


@njit(cache=True)
def levenberg_marquardt(g0, pts0, k_index, obs, vis, f, cx, cy, prior_w, use_prior, free, max_iterations, ftol,
                        xtol, accelerate):
    """Minimise the perspective bundle adjustment cost; the same algorithm as the Python solver.

    Levenberg-Marquardt with Marquardt's diagonal damping and the rules of
    :mod:`retinalib.curvature.levenberg_marquardt` (Nielsen's update, saturation, stopping tests, the
    Gauss-Newton check of an ftol stop), the points eliminated by the Schur complement, Jacobi scaling
    of the reduced system; rotations are updated multiplicatively. With ``accelerate`` each trial step gets
    the geodesic acceleration (:func:`geodesic_gradient`, solved with the step's damped system; the step
    ``v + a / 2`` when :func:`~retinalib.curvature.levenberg_marquardt.geodesic_accepted`, else ``v``, and
    the damping then falls by up to
    :data:`~retinalib.curvature.levenberg_marquardt.PERSPECTIVE_ACCELERATED_DECREASE_FLOOR`). Returns (g,
    points, cost history, number of costs, iterations, status index into
    :data:`retinalib.curvature.levenberg_marquardt.STATUS`).
    """
    v, n = vis.shape
    g = g0.copy()
    pts = pts0.copy()
    rot, cen, k, sph = unpack(g, v, k_index, use_prior)
    cost = residual_sum(rot, cen, pts, k, obs, vis, f, cx, cy, sph, prior_w, use_prior)
    history = np.empty(max_iterations + 1)
    history[0] = cost
    nh = 1
    lam, nu = lm.START_DAMPING, lm.START_GROWTH
    status, it = lm.MAX_ITERATIONS, 0
    floor = lm.ZERO_COST_PER_VALUE * (v * n * 2)
    free_idx = np.flatnonzero(free)
    # the normal equations at the current point; fresh: computed there already (at the start, or by
    # an ftol stop that did not stand)
    u, gc, w, vb, gp = normal_equations(rot, cen, pts, k, k_index, obs, vis, f, cx, cy, sph, prior_w, use_prior)
    du, dv = lm.damping_scales(u, vb)
    fresh = True
    for it in range(1, max_iterations + 1):
        if cost <= floor:
            status, it = lm.AT_ZERO, it - 1
            break
        if not fresh:
            u, gc, w, vb, gp = normal_equations(rot, cen, pts, k, k_index, obs, vis, f, cx, cy, sph, prior_w,
                                                use_prior)
            du, dv = lm.damping_scales(u, vb)
        fresh = False
        saturated = False
        while True:
            dg, dpts, predicted, sf, scale, v_inv = _damped_step(u, gc, w, vb, gp, du, dv, lam, free_idx)
            floor_factor = lm.DECREASE_FLOOR
            if accelerate:  # the geodesic acceleration, as in the affine driver
                ga, gpa = geodesic_gradient(rot, cen, pts, k, k_index, obs, vis, f, cx, cy, sph, prior_w, use_prior,
                                            dg, dpts, lm.GEODESIC_H)
                ag, apts = _damped_solve(sf, scale, v_inv, w, ga, gpa, _coupled(w, v_inv, gpa), free_idx)
                if lm.geodesic_accepted(np.sqrt(np.sum(ag * ag) + np.sum(apts * apts)),
                                        np.sqrt(np.sum(dg * dg) + np.sum(dpts * dpts))):
                    dg = dg + 0.5 * ag
                    dpts = dpts + 0.5 * apts
                    floor_factor = lm.PERSPECTIVE_ACCELERATED_DECREASE_FLOOR
            g_new = g + dg
            for i in range(v):
                r_new = rodrigues(dg[6 * i:6 * i + 3]) @ rodrigues(g[6 * i:6 * i + 3])
                g_new[6 * i:6 * i + 3] = log_rotation(r_new)
            pts_new = pts + dpts
            rot_n, cen_n, k_n, sph_n = unpack(g_new, v, k_index, use_prior)
            new_cost = residual_sum(rot_n, cen_n, pts_new, k_n, obs, vis, f, cx, cy, sph_n, prior_w, use_prior)
            if np.isfinite(new_cost) and new_cost < cost:
                lam, nu = lm.accepted_damping(lam, cost - new_cost, predicted, floor_factor)
                break
            lam, nu, saturated = lm.rejected_damping(lam, nu)
            if saturated:
                break
        if saturated:
            status = lm.SATURATED
            break
        step = np.sqrt(np.sum(dg * dg) + np.sum(dpts * dpts))
        size = np.sqrt(np.sum(g * g) + np.sum(pts * pts))
        decrease = cost - new_cost
        g, pts, cost = g_new, pts_new, new_cost
        rot, cen, k, sph = rot_n, cen_n, k_n, sph_n
        history[nh] = cost
        nh += 1
        status = lm.stop_status(decrease, history[nh - 2], step, size, ftol, xtol)
        if status == lm.BELOW_FTOL:  # a minimum, or a short step of a curved valley? (lm.certified_stop)
            u, gc, w, vb, gp = normal_equations(rot, cen, pts, k, k_index, obs, vis, f, cx, cy, sph, prior_w,
                                                use_prior)
            du, dv = lm.damping_scales(u, vb)
            fresh = True
            gn_predicted = _damped_step(u, gc, w, vb, gp, du, dv, lm.CERTIFY_DAMPING, free_idx)[2]
            if not lm.certified_stop(gn_predicted, cost, ftol):
                status = lm.stop_status(np.inf, history[nh - 2], step, size, ftol, xtol)  # the step test still applies
        if status != lm.GOING_ON:
            break
    if status == lm.GOING_ON:  # every iteration ran
        status = lm.MAX_ITERATIONS
    return g, pts, history[:nh], nh, it, status
