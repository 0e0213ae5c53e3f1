"""Compiled geometry (numba): the one implementation of the lens distortion, of the rotation exp/log and of
the Sampson distance to a conicoid of revolution with its Jacobian.

Everything that projects or linearises a projection calls these: the numpy-facing functions of
:mod:`retinalib.geometry.distortion` and :mod:`retinalib.geometry.rotation` loop over them,
and the compiled bundle-adjustment loops (:mod:`retinalib.curvature.perspective._kernels`)
call them point by point. The distortion is tested against ``cv2.projectPoints`` and the
rotations against ``scipy.spatial.transform.Rotation``; the conicoid's Jacobian against finite
differences (:mod:`retinalib.geometry.conicoid`'s fits and its profile of Q call them).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def distort_value(x, y, k):
    """Return the distorted normalised point (xd, yd) of eq. 13-14, ``k = kc1..kc5`` (k1, k2, k3, p1, p2)."""
    k1, k2, k3, p1, p2 = k[0], k[1], k[2], k[3], k[4]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)


@njit(cache=True)
def distort_point(x, y, k, jd, jkf):
    """Return (xd, yd) of :func:`distort_value`; fill ``jd`` (2x2) = d(xd, yd)/d(x, y) and ``jkf`` (2x5) = d/d(kc1..kc5)."""
    k1, k2, k3, p1, p2 = k[0], k[1], k[2], k[3], k[4]
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    g = 2.0 * k1 + 4.0 * k2 * r2 + 6.0 * k3 * r4  # d(radial)/d(r2), times 2
    cross = g * x * y + 2.0 * p1 * x + 2.0 * p2 * y
    jd[0, 0] = radial + g * x * x + 2.0 * p1 * y + 6.0 * p2 * x
    jd[0, 1] = cross
    jd[1, 0] = cross
    jd[1, 1] = radial + g * y * y + 6.0 * p1 * y + 2.0 * p2 * x
    jkf[0, 0], jkf[1, 0] = x * r2, y * r2
    jkf[0, 1], jkf[1, 1] = x * r4, y * r4
    jkf[0, 2], jkf[1, 2] = x * r6, y * r6
    jkf[0, 3], jkf[1, 3] = 2.0 * x * y, r2 + 2.0 * y * y
    jkf[0, 4], jkf[1, 4] = r2 + 2.0 * x * x, 2.0 * x * y
    return distort_value(x, y, k)


@njit(cache=True)
def distort_many(uv, k):
    """Return the distorted points (N, 2) of normalised points ``uv`` (N, 2)."""
    out = np.empty_like(uv)
    for i in range(uv.shape[0]):
        out[i, 0], out[i, 1] = distort_value(uv[i, 0], uv[i, 1], k)
    return out


@njit(cache=True)
def distort_many_jacobians(uv, k):
    """Return the distorted points (N, 2), d/d(uv) (N, 2, 2) and d/d(kc1..kc5) (N, 2, 5) of points ``uv`` (N, 2)."""
    n = uv.shape[0]
    out = np.empty((n, 2))
    j_uv = np.empty((n, 2, 2))
    j_k = np.empty((n, 2, 5))
    for i in range(n):
        out[i, 0], out[i, 1] = distort_point(uv[i, 0], uv[i, 1], k, j_uv[i], j_k[i])
    return out, j_uv, j_k


@njit(cache=True)
def rodrigues(rv):
    """Return the rotation matrix exp([rv]x) of a rotation vector ``rv`` (rad)."""
    theta = np.sqrt(rv[0] * rv[0] + rv[1] * rv[1] + rv[2] * rv[2])
    if theta < 1e-8:
        a, b = 1.0 - theta * theta / 6.0, 0.5 - theta * theta / 24.0
    else:
        a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / (theta * theta)
    k = np.array([[0.0, -rv[2], rv[1]], [rv[2], 0.0, -rv[0]], [-rv[1], rv[0], 0.0]])
    return np.eye(3) + a * k + b * (k @ k)


@njit(cache=True)
def log_rotation(r):
    """Return the rotation vector (rad) of a rotation matrix (the inverse of :func:`rodrigues`)."""
    cos = min(1.0, max(-1.0, (r[0, 0] + r[1, 1] + r[2, 2] - 1.0) / 2.0))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    sin = 0.5 * np.sqrt(axis @ axis)
    theta = np.arctan2(sin, cos)  # accurate at every angle, unlike arccos near 0 and pi
    if theta < 1e-6:
        return (0.5 + theta * theta / 12.0) * axis
    if theta < np.pi - 1e-2:
        return theta / (2.0 * sin) * axis
    # near pi: u u^T = ((R + R^T) / 2 - cos(theta) I) / (1 - cos(theta)); take its largest column
    m = (0.5 * (r + r.T) - cos * np.eye(3)) / (1.0 - cos)
    c = 0
    for i in range(1, 3):
        if m[i, i] > m[c, c]:
            c = i
    u = m[:, c] / np.sqrt(max(m[c, c], 1e-300))
    if u @ axis < 0.0:
        u = -u
    return theta * u / np.sqrt(u @ u)


@njit(cache=True)
def rodrigues_many(rvs):
    """Return the rotation matrices (m, 3, 3) of rotation vectors (m, 3)."""
    out = np.empty((rvs.shape[0], 3, 3))
    for i in range(rvs.shape[0]):
        out[i] = rodrigues(rvs[i])
    return out


@njit(cache=True)
def log_rotation_many(rs):
    """Return the rotation vectors (m, 3) of rotation matrices (m, 3, 3)."""
    out = np.empty((rs.shape[0], 3))
    for i in range(rs.shape[0]):
        out[i] = log_rotation(rs[i])
    return out


@njit(cache=True, error_model="numpy")  # |grad F| = 0 (a point at the centre) gives inf / NaN, as numpy did
def conicoid_sampson(x, v, a, r, q):
    """Return the Sampson distances ``F / |grad F|`` (n,) of points ``x`` (n, 3) to the conicoid of revolution
    ``F = |d|^2 + Q z^2 - 2 R z``, ``d = X - V``, ``z = d . a`` (vertex ``v``, unit axis ``a``, R ``r``, Q ``q``)."""
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        d0, d1, d2 = x[i, 0] - v[0], x[i, 1] - v[1], x[i, 2] - v[2]
        z = d0 * a[0] + d1 * a[1] + d2 * a[2]
        k = q * z - r
        f = d0 * d0 + d1 * d1 + d2 * d2 + q * z * z - 2.0 * r * z
        w0, w1, w2 = d0 + k * a[0], d1 + k * a[1], d2 + k * a[2]
        out[i] = f / (2.0 * np.sqrt(w0 * w0 + w1 * w1 + w2 * w2))
    return out


@njit(cache=True, error_model="numpy")
def conicoid_sampson_jacobian(x, p, a0, e1, e2):
    """Return d r / d p (n, 7) of :func:`conicoid_sampson` for ``p = (V, alpha, beta, R, Q)``, the axis
    ``a = (a0 + alpha e1 + beta e2) / |.|`` (the formulas are in :func:`retinalib.geometry.conicoid._sampson_jacobian`)."""
    raw = a0 + p[3] * e1 + p[4] * e2
    norm = np.sqrt(raw @ raw)
    a = raw / norm
    r, q = p[5], p[6]
    da = np.empty((3, 2))  # d a / d (alpha, beta) = (I - a a^T) e / |raw|
    for c, e in enumerate((e1, e2)):
        ae = a @ e
        for m in range(3):
            da[m, c] = (e[m] - a[m] * ae) / norm
    out = np.empty((x.shape[0], 7))
    d, w, u = np.empty(3), np.empty(3), np.empty(3)  # per point, reused: no allocation in the loop
    for i in range(x.shape[0]):
        for m in range(3):
            d[m] = x[i, m] - p[m]
        z = d[0] * a[0] + d[1] * a[1] + d[2] * a[2]
        k = q * z - r
        f = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + q * z * z - 2.0 * r * z
        for m in range(3):
            w[m] = d[m] + k * a[m]
        wn = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
        g = 2.0 * wn
        for m in range(3):
            u[m] = w[m] / wn
        ua = u[0] * a[0] + u[1] * a[1] + u[2] * a[2]
        h = f / (g * g)
        for m in range(3):  # the vertex: dF/dV = -2 w, dg/dV = 2 (-u - Q (u.a) a)
            out[i, m] = -2.0 * w[m] / g - h * 2.0 * (-u[m] - q * ua * a[m])
        for c in range(2):  # the axis: dF/da = 2 k d, dg/da = 2 (k u + Q (u.a) d)
            fa, ga = 0.0, 0.0
            for m in range(3):
                fa += 2.0 * k * d[m] * da[m, c]
                ga += 2.0 * (k * u[m] + q * ua * d[m]) * da[m, c]
            out[i, 3 + c] = fa / g - h * ga
        out[i, 5] = -2.0 * z / g - h * (-2.0 * ua)
        out[i, 6] = z * z / g - h * (2.0 * z * ua)
    return out
