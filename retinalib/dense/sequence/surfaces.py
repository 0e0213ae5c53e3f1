"""Surfaces from a depth map: normals, segmentation by the normal histogram, thin-plate filling (Koch 1995, §3).

Koch segments each fused depth map into surfaces before meshing: the 2-D histogram of the
surface normals has a peak per dominant surface orientation and valleys at the boundaries, so
every pixel is given the orientation of its nearest peak, and each orientation class is split
into connected regions and at depth discontinuities. Inside each segment the depth is then
interpolated by a thin plate (Terzopoulos 1983, 1988): holes are filled and noise smoothed, and
because the thin-plate energy is restricted to the segment the discontinuities between segments
are kept.

Conventions: camera coordinates (x right, y down, z forward, mm), pixels (x, y) with the origin
at the top-left pixel centre, depth ``depth_mm`` = camera Z; ``inf`` marks "no object" (the
house truth's background) and ``NaN`` a missing measurement (a hole of the stereo matcher).
Labels are ints, ``-1`` = no segment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit

from retinalib import validation as check
from retinalib.errors import InputError
from retinalib.geometry import camera

__all__ = ["MultigridInfo", "back_project", "histogram_peaks", "normal_histogram", "normals_from_depth",
           "segment_by_normals", "thin_plate_fill", "thin_plate_system"]


def _depth_image(depth_mm, name: str = "depth_mm") -> np.ndarray:
    depth = check.as_real_array(depth_mm, name)
    if depth.ndim != 2 or min(depth.shape) < 3:
        raise InputError(f"{name} must be a 2-D depth image of at least 3 x 3 pixels, got shape {depth.shape}")
    if np.any(depth[np.isfinite(depth)] <= 0):
        raise InputError(f"{name} must be positive where finite (camera Z in mm)")
    return depth


def _rays(shape, focal_px: float, principal_px) -> np.ndarray:
    """Ray directions with z = 1 per pixel (H, W, 3): a pixel's point is ``Z * ray``."""
    f = check.positive_float(focal_px, "focal_px")
    c = check.finite_array(principal_px, "principal_px", shape=(2,))
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    return camera.back_project(xx, yy, 1.0, f, c)


def back_project(depth_mm, focal_px: float, principal_px) -> np.ndarray:
    """Return the camera-frame points (H, W, 3) in mm of a depth map; NaN where the depth is not finite."""
    depth = _depth_image(depth_mm)
    f = check.positive_float(focal_px, "focal_px")
    c = check.finite_array(principal_px, "principal_px", shape=(2,))
    yy, xx = np.mgrid[0:depth.shape[0], 0:depth.shape[1]].astype(float)
    pts = camera.back_project(xx, yy, depth, f, c)
    pts[~np.isfinite(depth)] = np.nan
    return pts


def normals_from_depth(depth_mm, focal_px: float, principal_px, window_px: int = 5,
                       min_valid_fraction: float = 0.5) -> np.ndarray:
    """Unit surface normals (H, W, 3) in camera coordinates from local plane fits (Koch §3, segmentation input).

    Each pixel's points are back-projected and a plane is fitted (total least squares: the
    smallest principal axis of the points' scatter) to the valid points of the ``window_px``
    square around it; the normal is turned to face the camera (``n . X < 0``).

    Parameters
    ----------
    depth_mm : (H, W) array
        Camera Z in mm; inf or NaN where there is none.
    focal_px, principal_px : float, (cx, cy)
        Intrinsics of the (rectified left) camera.
    window_px : int
        Odd side of the fitting window; larger windows average more noise but blend normals
        over ``window_px // 2`` pixels on each side of a crease.
    min_valid_fraction : float
        Fraction of the window that must hold a depth.

    Returns
    -------
    (H, W, 3) float array, NaN where the pixel has no depth or its window too few.
    """
    window = check.odd_window(window_px, "window_px")
    frac = check.non_negative_float(min_valid_fraction, "min_valid_fraction", maximum=1.0)
    depth = _depth_image(depth_mm)
    pts = back_project(depth, focal_px, principal_px)
    valid = np.isfinite(depth)
    v = valid.astype(float)
    n = ndi.uniform_filter(v, window, mode="constant")
    # Moments about each pixel's own ray at its window's mean depth keep the scatter well conditioned.
    p0 = np.where(valid[..., None], pts, 0.0)
    mean = np.stack([ndi.uniform_filter(p0[..., a], window, mode="constant") for a in range(3)], -1)
    mean /= np.maximum(n, 1e-12)[..., None]
    cov = np.empty(depth.shape + (3, 3))
    for a in range(3):
        for b in range(a, 3):
            m = ndi.uniform_filter(p0[..., a] * p0[..., b], window, mode="constant") / np.maximum(n, 1e-12)
            cov[..., a, b] = cov[..., b, a] = m - mean[..., a] * mean[..., b]
    ok = valid & (n >= max(frac, 3.0 / window**2) - 1e-9)
    normals = np.full(depth.shape + (3,), np.nan)
    if ok.any():
        _, vec = np.linalg.eigh(cov[ok])
        nrm = vec[:, :, 0]
        flip = np.sum(nrm * pts[ok], axis=1) > 0
        nrm[flip] *= -1.0
        normals[ok] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    return normals


def _lambert(normals: np.ndarray) -> np.ndarray:
    """Lambert equal-area projection about the direction towards the camera (-z): (..., 2), radius <= 2."""
    m = -normals
    k = np.sqrt(2.0 / np.maximum(1.0 + m[..., 2], 1e-12))
    return np.stack([k * m[..., 0], k * m[..., 1]], axis=-1)


def _lambert_inverse(ab: np.ndarray) -> np.ndarray:
    r2 = np.sum(ab**2, axis=-1)
    s = np.sqrt(np.maximum(1.0 - r2 / 4.0, 0.0))
    m = np.stack([ab[..., 0] * s, ab[..., 1] * s, 1.0 - r2 / 2.0], axis=-1)
    return -m


def normal_histogram(normals, bins_per_axis: int = 90, smooth_bins: float = 1.5):
    """The smoothed 2-D histogram of surface normals (Koch §3): peaks = orientations, valleys = boundaries.

    Normals are mapped by the Lambert equal-area projection about the viewing direction (so
    equal solid angles get equal bins, and normals facing the camera land within radius
    sqrt(2)) and counted on a ``bins_per_axis`` square grid over [-sqrt 2, sqrt 2]; the counts are
    Gaussian-smoothed by ``smooth_bins`` bins.

    Returns
    -------
    hist : (B, B) float array (rows = second coordinate), the smoothed counts
    edges : (B + 1,) bin edges, the same on both axes
    """
    bins = check.positive_int(bins_per_axis, "bins_per_axis", minimum=8)
    smooth = check.non_negative_float(smooth_bins, "smooth_bins")
    nrm = check.as_real_array(normals, "normals")
    if nrm.shape[-1] != 3:
        raise InputError(f"normals must have 3 components on the last axis, got shape {nrm.shape}")
    nrm = nrm.reshape(-1, 3)
    nrm = nrm[np.all(np.isfinite(nrm), axis=1)]
    edges = np.linspace(-np.sqrt(2.0), np.sqrt(2.0), bins + 1)
    ab = _lambert(nrm)
    hist, _, _ = np.histogram2d(ab[:, 1], ab[:, 0], bins=(edges, edges))
    if smooth > 0:
        hist = ndi.gaussian_filter(hist, smooth, mode="constant")
    return hist, edges


def histogram_peaks(hist, edges, min_fraction: float = 0.005, min_distance_bins: int = 3) -> np.ndarray:
    """Peak orientations (k, 3) of a smoothed normal histogram, strongest first.

    A peak must be a local maximum at least ``min_distance_bins`` from a stronger one and hold at
    least ``min_fraction`` of all normals in its smoothing footprint (a disc of radius 2 bins).
    """
    from skimage.feature import peak_local_max

    hist = check.finite_array(hist, "hist")
    frac = check.non_negative_float(min_fraction, "min_fraction", maximum=1.0)
    dist = check.positive_int(min_distance_bins, "min_distance_bins")
    mass = ndi.uniform_filter(hist, 5, mode="constant") * 25.0  # counts within about 2 bins of each bin
    total = hist.sum()
    if total <= 0:
        return np.zeros((0, 3))
    rc = peak_local_max(hist, min_distance=dist, exclude_border=False)
    rc = rc[mass[rc[:, 0], rc[:, 1]] >= frac * total]
    centres = (edges[:-1] + edges[1:]) / 2.0
    return _lambert_inverse(np.stack([centres[rc[:, 1]], centres[rc[:, 0]]], axis=1))


def _components(adjacent: list, shape) -> np.ndarray:
    """Connected components of the pixel graph whose 4-neighbour links are ``adjacent`` = (right, down) masks."""
    from scipy.sparse.csgraph import connected_components

    h, w = shape
    idx = np.arange(h * w).reshape(h, w)
    right, down = adjacent
    rows = np.concatenate([idx[:, :-1][right], idx[:-1, :][down]])
    cols = np.concatenate([idx[:, 1:][right], idx[1:, :][down]])
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(h * w, h * w))
    _, comp = connected_components(graph, directed=False)
    return comp.reshape(h, w)


def _relabel_components(labels: np.ndarray, min_px: int) -> np.ndarray:
    """Split every label into 4-connected components, drop those under ``min_px``, number the rest 0..k-1."""
    right = (labels[:, :-1] == labels[:, 1:]) & (labels[:, :-1] >= 0)
    down = (labels[:-1, :] == labels[1:, :]) & (labels[:-1, :] >= 0)
    comp = _components([right, down], labels.shape)
    comp = np.where(labels >= 0, comp, -1)
    ids, inverse, counts = np.unique(comp, return_inverse=True, return_counts=True)
    keep = (ids >= 0) & (counts >= min_px)
    new_id = np.full(len(ids), -1)
    order = np.argsort(-counts[keep], kind="stable")  # largest segment first
    new_id[np.nonzero(keep)[0][order]] = np.arange(keep.sum())
    return new_id[inverse].reshape(labels.shape)


def _fill_nearest(labels: np.ndarray, where: np.ndarray) -> np.ndarray:
    """Give the pixels of ``where`` the label of their nearest labelled pixel."""
    have = labels >= 0
    if not have.any() or not where.any():
        return labels
    _, (iy, ix) = ndi.distance_transform_edt(~have, return_indices=True)
    out = labels.copy()
    out[where] = labels[iy[where], ix[where]]
    return out


def _fit_planes(pts: np.ndarray, labels: np.ndarray, n_labels: int, erode_px: int):
    """Total-least-squares plane (n, c) with ``n . X = c`` per label, fitted to its interior pixels."""
    planes = np.full((n_labels, 4), np.nan)
    finite = np.all(np.isfinite(pts), axis=-1)
    for s in range(n_labels):
        mask = labels == s
        inner = ndi.binary_erosion(mask, iterations=erode_px) & finite if erode_px > 0 else mask & finite
        if inner.sum() < 20:
            inner = mask & finite
        if inner.sum() < 3:
            continue
        p = pts[inner]
        mu = p.mean(axis=0)
        _, vec = np.linalg.eigh(np.cov((p - mu).T))
        n = vec[:, 0]
        planes[s] = (*n, n @ mu)
    return planes


def _refine_boundaries(depth, rays, pts, labels, band_px: int, iterations: int = 2):
    """Move pixels near segment boundaries to the adjacent segment whose plane fits their depth best.

    Blended normals make the orientation boundary uncertain by about half a fitting window; the
    segments' planes decide exactly where two faces meet (residuals along the ray, summed over
    3 x 3 so one noisy pixel does not flip). Segments that are not planar keep their interior.
    """
    finite = np.isfinite(depth)
    for _ in range(iterations):
        n_labels = int(labels.max()) + 1
        if n_labels < 2:
            return labels
        planes = _fit_planes(pts, labels, n_labels, band_px)
        cost = np.full((n_labels,) + depth.shape, np.inf)
        size = 2 * band_px + 1
        for s in range(n_labels):
            if not np.all(np.isfinite(planes[s])):
                continue
            denom = rays @ planes[s, :3]
            with np.errstate(divide="ignore", invalid="ignore"):
                z_plane = planes[s, 3] / denom
            # Capped: uniform_filter keeps running sums, so a huge sentinel would swamp the small residuals.
            res2 = np.where(finite & (z_plane > 0), np.minimum((depth - z_plane) ** 2, 1e8), 1e8)
            res2 = np.nan_to_num(res2, nan=1e8)
            near = ndi.maximum_filter(labels == s, size=size)
            cost[s] = np.where(near, ndi.uniform_filter(res2, 3, mode="nearest"), np.inf)
        boundary = ndi.maximum_filter(labels, size=size) != ndi.minimum_filter(np.where(labels >= 0, labels, 10**9),
                                                                                size=size)
        move = boundary & finite & (labels >= 0) & np.isfinite(cost.min(axis=0))
        new = labels.copy()
        new[move] = np.argmin(cost, axis=0)[move]
        if np.array_equal(new, labels):
            break
        labels = new
    return labels


def segment_by_normals(depth_mm, focal_px: float, principal_px, *, window_px: int = 5, bins_per_axis: int = 90,
                       smooth_bins: float = 1.5, min_peak_fraction: float = 0.005, jump_fraction: float = 0.02,
                       min_segment_px: int | None = None, refine_px: int = 3, fill_holes: bool = True) -> np.ndarray:
    """Segment a depth map into surfaces by the histogram of its normals (Koch 1995, §3).

    Stages: (1) normals from local plane fits (:func:`normals_from_depth`); (2) their smoothed
    2-D histogram and its peaks, the dominant orientations (:func:`normal_histogram`,
    :func:`histogram_peaks`); (3) each pixel gets its nearest peak orientation (largest cosine),
    refined once to the mean normal of its class; (4) each orientation class is split into
    4-connected regions, with no link across a depth discontinuity (a neighbour's depth more than
    ``jump_fraction`` of Z off the plane of either pixel); (5) segments under ``min_segment_px``
    are dropped and their pixels given to the nearest segment; (6) pixels within ``refine_px`` of
    a boundary go to the adjacent segment whose plane fits best (the faces meet where their planes
    cross, not where the blended normals switch); (7) with ``fill_holes``, missing measurements
    (NaN) enclosed by the segmented object take the nearest segment's label.

    Returns
    -------
    (H, W) int array: segment ids 0..k-1, largest first; -1 where none (no depth, or dropped).
    """
    depth = _depth_image(depth_mm)
    jump = check.positive_float(jump_fraction, "jump_fraction")
    band = check.non_negative_int(refine_px, "refine_px")
    min_px = max(20, int(0.002 * depth.size)) if min_segment_px is None else check.positive_int(min_segment_px,
                                                                                                "min_segment_px")
    rays = _rays(depth.shape, focal_px, principal_px)
    pts = back_project(depth, focal_px, principal_px)
    normals = normals_from_depth(depth, focal_px, principal_px, window_px)
    has_n = np.all(np.isfinite(normals), axis=-1)
    finite = np.isfinite(depth)
    labels = np.full(depth.shape, -1)
    if has_n.sum() < 3:
        return labels
    hist, edges = normal_histogram(normals[has_n], bins_per_axis, smooth_bins)
    peaks = histogram_peaks(hist, edges, min_peak_fraction)
    if len(peaks) == 0:
        return labels
    nv = normals[has_n]
    cls = np.argmax(nv @ peaks.T, axis=1)
    means = np.array([nv[cls == k].mean(axis=0) if np.any(cls == k) else peaks[k] for k in range(len(peaks))])
    means /= np.linalg.norm(means, axis=1, keepdims=True)
    orient = np.full(depth.shape, -1)
    orient[has_n] = np.argmax(nv @ means.T, axis=1)

    def smooth_link(ra, rb, na, nb, za, zb):
        # Z of b predicted by a's tangent plane (and vice versa); a link is cut only if both miss.
        with np.errstate(invalid="ignore", divide="ignore"):
            pred_b = za * np.sum(na * ra, -1) / np.sum(na * rb, -1)
            pred_a = zb * np.sum(nb * rb, -1) / np.sum(nb * ra, -1)
            return (np.abs(zb - pred_b) <= jump * za) | (np.abs(za - pred_a) <= jump * zb)

    right = (orient[:, :-1] == orient[:, 1:]) & (orient[:, :-1] >= 0)
    right &= smooth_link(rays[:, :-1], rays[:, 1:], normals[:, :-1], normals[:, 1:],
                         depth[:, :-1], depth[:, 1:])
    down = (orient[:-1, :] == orient[1:, :]) & (orient[:-1, :] >= 0)
    down &= smooth_link(rays[:-1], rays[1:], normals[:-1], normals[1:], depth[:-1], depth[1:])
    comp = np.where(orient >= 0, _components([right, down], depth.shape), -1)
    labels = _relabel_components(comp, min_px)
    labels = _fill_nearest(labels, finite & (labels < 0))
    if band > 0:
        labels = _refine_boundaries(depth, rays, pts, labels, band)
    labels = _relabel_components(labels, min_px)
    labels = _fill_nearest(labels, finite & (labels < 0))
    if fill_holes:
        inside = ndi.binary_fill_holes(labels >= 0) & np.isnan(depth)
        labels = _label_holes(rays, pts, labels, inside, max(band, 1))
    return labels


def _plane_depths(rays, planes):
    """Depth (n_planes, H, W) of each plane along every pixel's ray; NaN where the ray misses it."""
    out = np.full((len(planes),) + rays.shape[:2], np.nan)
    for s, pl in enumerate(planes):
        if np.all(np.isfinite(pl)):
            with np.errstate(divide="ignore", invalid="ignore"):
                z = pl[3] / (rays @ pl[:3])
            out[s] = np.where(z > 0, z, np.nan)
    return out


def _label_holes(rays, pts, labels, holes, band_px: int):
    """Label missing measurements inside the object: by the nearest segment, then across creases by the planes.

    Where a hole covers the crease of two segments A and B, the faces meet where their planes
    cross. Which plane lies in front on A's side is read off A's measured pixels next to B (behind:
    a convex crease, the object is the farthest of its planes; in front: concave, the nearest); a
    hole pixel goes to B where the order of the two planes is B's. Pairs whose order is not the
    same on both sides (an occlusion, not a crease) keep the nearest label.
    """
    labels_out = _fill_nearest(labels, holes)
    n_labels = int(labels.max()) + 1
    if n_labels < 2 or not holes.any():
        return labels_out
    zp = _plane_depths(rays, _fit_planes(pts, labels, n_labels, band_px))
    size = 2 * band_px + 1
    near = [ndi.maximum_filter(labels == s, size=size) for s in range(n_labels)]
    order = np.zeros((n_labels, n_labels))  # +1: on A's side A's plane is behind B's, -1: in front, 0: unknown
    for a in range(n_labels):
        for b in range(n_labels):
            side = (labels == a) & near[b]
            if a != b and side.sum() >= 10:
                diff = (zp[a] - zp[b])[side]
                diff = diff[np.isfinite(diff)]
                if len(diff) >= 10 and abs(np.mean(np.sign(diff))) >= 0.8:
                    order[a, b] = np.sign(np.median(diff))
    order = np.where(order == order.T, order, 0.0)  # the same order seen from both sides: a crease
    comp, n_comp = ndi.label(holes)
    border = ndi.binary_dilation(holes) & ~holes & (labels >= 0)
    touch = ndi.maximum_filter(comp, size=3)[border]
    cand = np.zeros((n_comp + 1, n_labels), bool)
    cand[touch, labels[border]] = True
    iy, ix = np.nonzero(holes)
    cur = labels_out[iy, ix]
    for _ in range(2):
        for b in range(n_labels):
            known = order[cur, b] != 0
            with np.errstate(invalid="ignore"):
                flip = np.sign(zp[cur, iy, ix] - zp[b, iy, ix]) == -order[cur, b]
            move = cand[comp[iy, ix], b] & (cur != b) & known & flip
            cur = np.where(move, b, cur)
    labels_out[iy, ix] = cur
    return labels_out


# --- thin-plate interpolation (Terzopoulos 1983, 1988) -------------------------------------------------------


def thin_plate_system(depth_mm, sigma_mm, labels, smoothness: float):
    """The discrete thin-plate energy of :func:`thin_plate_fill` as a sparse system ``A z = b``.

    ``E(z) = sum_p w_p (z_p - d_p)^2 + smoothness * sum (z_xx^2 + 2 z_xy^2 + z_yy^2)`` with
    ``w_p = 1 / sigma_p^2`` where a depth is measured, 0 elsewhere; the second differences
    ``z[j-1] - 2 z[j] + z[j+1]`` (x and y) and ``z[i,j] - z[i,j+1] - z[i+1,j] + z[i+1,j+1]`` enter
    only where all their pixels carry the same label, so nothing is smoothed across segments.
    Pixels that no term constrains, and stencil-connected pieces with fewer than 3 measurements
    (a plate needs 3 to fix its tilt), are left out.

    Returns
    -------
    A : (n, n) csr matrix (symmetric positive definite), b : (n,), index : (H, W) int (-1 = not solved)
    """
    depth = check.as_real_array(depth_mm, "depth_mm")
    if depth.ndim != 2:
        raise InputError(f"depth_mm must be a 2-D image, got shape {depth.shape}")
    lab = np.asarray(labels)
    if lab.shape != depth.shape or not np.issubdtype(lab.dtype, np.integer):
        raise InputError(f"labels must be an int image of the depth's shape {depth.shape}, got {lab.dtype} "
                         f"{lab.shape}")
    sigma = np.broadcast_to(check.as_real_array(sigma_mm, "sigma_mm"), depth.shape)
    lam = check.positive_float(smoothness, "smoothness")
    data = np.isfinite(depth) & (lab >= 0)
    if np.any(~(sigma[data] > 0)):
        raise InputError("sigma_mm must be positive and finite where a depth is measured")
    w = np.where(data, 1.0 / np.where(data, sigma, 1.0) ** 2, 0.0)
    h, wd = depth.shape
    full = np.arange(h * wd).reshape(h, wd)
    # Stencils: (offsets, coefficients, weight).
    stencils = [(((0, 0), (0, 1), (0, 2)), (1.0, -2.0, 1.0), 1.0),
                (((0, 0), (1, 0), (2, 0)), (1.0, -2.0, 1.0), 1.0),
                (((0, 0), (0, 1), (1, 0), (1, 1)), (1.0, -1.0, -1.0, 1.0), 2.0)]
    rows, cols, vals, weights = [], [], [], []
    n_rows = 0
    for offsets, coef, weight in stencils:
        di = max(o[0] for o in offsets)
        dj = max(o[1] for o in offsets)
        base = lab[:h - di, :wd - dj]
        ok = base >= 0
        for oi, oj in offsets[1:]:
            ok &= lab[oi:h - di + oi, oj:wd - dj + oj] == base
        k = int(ok.sum())
        r = n_rows + np.arange(k)
        for (oi, oj), c in zip(offsets, coef):
            rows.append(r)
            cols.append(full[oi:h - di + oi, oj:wd - dj + oj][ok])
            vals.append(np.full(k, c))
        weights.append(np.full(k, weight))
        n_rows += k
    d_op = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(n_rows, h * wd))
    a_full = (d_op.T @ sp.diags(lam * np.concatenate(weights)) @ d_op + sp.diags(w.ravel())).tocsr()
    b_full = np.where(data, w * np.nan_to_num(depth), 0.0).ravel()
    # Keep the pieces a plate can be fitted to: constrained and holding >= 3 measurements.
    from scipy.sparse.csgraph import connected_components

    use = (a_full.diagonal() > 0) & (lab.ravel() >= 0)
    _, comp = connected_components(a_full, directed=False)
    n_data = np.bincount(comp, weights=data.ravel().astype(float))
    use &= n_data[comp] >= 3
    sel = np.nonzero(use)[0]
    index = np.full(h * wd, -1)
    index[sel] = np.arange(len(sel))
    a = a_full[sel][:, sel].tocsr()
    a.sort_indices()
    return a, b_full[sel], index.reshape(h, wd)


@njit(cache=True)
def _gauss_seidel(indptr, indices, data, diag, b, x, sweeps, forward):  # pragma: no cover - compiled
    n = b.shape[0]
    for _ in range(sweeps):
        for k in range(n):
            i = k if forward else n - 1 - k
            s = b[i]
            for p in range(indptr[i], indptr[i + 1]):
                j = indices[p]
                if j != i:
                    s -= data[p] * x[j]
            x[i] = s / diag[i]


@dataclass
class MultigridInfo:
    """How a multigrid solve went: V-cycles used, final relative residual, unknowns per level."""

    cycles: int
    relative_residual: float
    level_sizes: list


def _prolongation(pos: np.ndarray, lab: np.ndarray):
    """Bilinear prolongation from the 2x coarser grid, per label (nodes (i, j, label); fine -> coarse ids).

    Each fine node interpolates only from coarse nodes of its own label, so segments stay
    decoupled on every level and affine functions (the thin plate's null space) are reproduced.
    """
    i, j = pos[:, 0], pos[:, 1]
    parts_i = [(i // 2, np.where(i % 2 == 0, 1.0, 0.5)), ((i + 1) // 2, np.where(i % 2 == 0, 0.0, 0.5))]
    parts_j = [(j // 2, np.where(j % 2 == 0, 1.0, 0.5)), ((j + 1) // 2, np.where(j % 2 == 0, 0.0, 0.5))]
    rows, ci, cj, cl, wts = [], [], [], [], []
    fine = np.arange(len(pos))
    for ii, wi in parts_i:
        for jj, wj in parts_j:
            wgt = wi * wj
            nz = wgt > 0
            rows.append(fine[nz])
            ci.append(ii[nz])
            cj.append(jj[nz])
            cl.append(lab[nz])
            wts.append(wgt[nz])
    ci, cj, cl = np.concatenate(ci), np.concatenate(cj), np.concatenate(cl)
    key = np.stack([cl, ci, cj], axis=1)
    uniq, inverse = np.unique(key, axis=0, return_inverse=True)
    p = sp.csr_matrix((np.concatenate(wts), (np.concatenate(rows), inverse.ravel())), shape=(len(pos), len(uniq)))
    return p, uniq[:, 1:], uniq[:, 0]


class _Multigrid:
    """Galerkin geometric multigrid on the labelled pixel grid: symmetric Gauss-Seidel V-cycles."""

    def __init__(self, a, pos, lab, coarsest: int = 400, max_levels: int = 12, sweeps: int = 2):
        self.sweeps = sweeps
        self.levels = [a.tocsr()]
        self.prolong = []
        while self.levels[-1].shape[0] > coarsest and len(self.levels) < max_levels:
            p, pos, lab = _prolongation(pos, lab)
            if p.shape[1] >= 0.9 * p.shape[0]:
                break
            self.prolong.append(p.tocsr())
            self.levels.append((p.T @ self.levels[-1] @ p).tocsr())
        for m in self.levels:
            m.sort_indices()
        self.diags = [m.diagonal().copy() for m in self.levels]
        # Coarse Galerkin matrices of thin segments can be singular (two coarse nodes fed by the same
        # fine ones); a tiny diagonal shift keeps the coarsest factorisation alive.
        last = self.levels[-1]
        self.coarse_lu = spla.splu((last + sp.diags(1e-10 * self.diags[-1] + 1e-300)).tocsc())

    def cycle(self, level: int, b: np.ndarray, x: np.ndarray) -> np.ndarray:
        a = self.levels[level]
        if level == len(self.levels) - 1:
            return self.coarse_lu.solve(b)
        _gauss_seidel(a.indptr, a.indices, a.data, self.diags[level], b, x, self.sweeps, True)
        r = b - a @ x
        p = self.prolong[level]
        x += p @ self.cycle(level + 1, p.T @ r, np.zeros(p.shape[1]))
        _gauss_seidel(a.indptr, a.indices, a.data, self.diags[level], b, x, self.sweeps, False)
        return x

    def solve(self, b, tol: float, max_cycles: int, krylov: bool):
        a = self.levels[0]
        norm_b = max(np.linalg.norm(b), 1e-300)
        if not krylov:
            x = np.zeros_like(b)
            for k in range(1, max_cycles + 1):
                x = self.cycle(0, b, x)
                rel = np.linalg.norm(b - a @ x) / norm_b
                if rel <= tol:
                    break
            return x, MultigridInfo(k, float(rel), [m.shape[0] for m in self.levels])
        # Conjugate gradients preconditioned by one V-cycle (symmetric: forward pre-, backward post-smoothing).
        x = np.zeros_like(b)
        r = b.copy()
        z = self.cycle(0, r, np.zeros_like(b))
        d = z.copy()
        rz = r @ z
        rel = 1.0
        for k in range(1, max_cycles + 1):
            ad = a @ d
            alpha = rz / (d @ ad)
            x += alpha * d
            r -= alpha * ad
            rel = np.linalg.norm(r) / norm_b
            if rel <= tol:
                break
            z = self.cycle(0, r, np.zeros_like(b))
            rz_new = r @ z
            d = z + (rz_new / rz) * d
            rz = rz_new
        return x, MultigridInfo(k, float(rel), [m.shape[0] for m in self.levels])


def thin_plate_fill(depth_mm, sigma_mm, labels, smoothness: float, method: str = "multigrid", *,
                    inverse_depth: bool = False, tol: float = 1e-10, max_cycles: int = 200, krylov: bool = True,
                    return_info: bool = False):
    """Interpolate depth within each segment by a thin plate (Terzopoulos 1983/1988; Koch §3 surfaces).

    Minimises the energy of :func:`thin_plate_system` (data term ``(z - d)^2 / sigma^2`` where
    a depth is measured, plus ``smoothness`` times the thin-plate energy on the pixel grid,
    restricted to each segment): holes inside a segment are filled, noise smoothed, and the
    discontinuities between segments kept. The smoothing length is about
    ``(smoothness * sigma^2) ** 0.25`` pixels.

    Parameters
    ----------
    depth_mm : (H, W) array, NaN or inf where not measured
    sigma_mm : float or (H, W) array, the measurement's standard deviation (mm)
    labels : (H, W) int array, segment ids, -1 = not interpolated
    smoothness : float, weight of the thin-plate energy (mm^-2 per unit second difference squared)
    inverse_depth : bool
        Interpolate ``1 / Z`` instead of Z (with ``sigma / Z^2`` and the smoothness scaled by the
        median depth to the fourth, so the smoothing length stays). A plane seen in perspective
        is affine in the pixels only in ``1 / Z`` (``Z = c / (n . ray)``), so only then is it free of
        thin-plate energy and kept exactly; on Z a strongly foreshortened plane (the ground) is bent.
    method : "multigrid" (Galerkin V-cycles with symmetric Gauss-Seidel, by default accelerating
        conjugate gradients; ``krylov=False`` runs plain V-cycles) or "direct" (sparse LU, the reference)
    tol, max_cycles : stop when the residual norm falls under ``tol`` times the right side's

    Returns
    -------
    (H, W) float array, NaN where not solved; with ``return_info`` also a :class:`MultigridInfo`
    (None for "direct").
    """
    method = check.choice(method, "method", ("multigrid", "direct"))
    tol = check.positive_float(tol, "tol")
    max_cycles = check.positive_int(max_cycles, "max_cycles")
    if inverse_depth:
        depth = _depth_image(np.where(np.isnan(depth_mm), np.inf, depth_mm))
        with np.errstate(divide="ignore"):
            inv = 1.0 / depth
        measured = np.isfinite(depth)
        if not measured.any():
            raise InputError("depth_mm has no finite depth to interpolate")
        z_ref = float(np.median(depth[measured]))
        sigma = np.broadcast_to(check.as_real_array(sigma_mm, "sigma_mm"), depth.shape)
        inv_sigma = np.where(measured, sigma / np.where(measured, depth, 1.0) ** 2, 1.0)
        lam = check.positive_float(smoothness, "smoothness") * z_ref**4
        out = thin_plate_fill(np.where(measured, inv, np.nan), inv_sigma, labels, lam, method, tol=tol,
                              max_cycles=max_cycles, krylov=krylov, return_info=True)
        with np.errstate(divide="ignore"):
            filled = 1.0 / out[0]
        return (filled, out[1]) if return_info else filled
    a, b, index = thin_plate_system(depth_mm, sigma_mm, labels, smoothness)
    out = np.full(index.shape, np.nan)
    info = None
    if len(b):
        if method == "direct":
            z = spla.spsolve(a.tocsc(), b)
        else:
            rows, cols = np.nonzero(index >= 0)
            order = np.argsort(index[rows, cols])
            pos = np.stack([rows[order], cols[order]], axis=1)
            lab = np.asarray(labels)[pos[:, 0], pos[:, 1]]
            z, info = _Multigrid(a, pos, lab).solve(b, tol, max_cycles, krylov)
        out[index >= 0] = z[index[index >= 0]]
    return (out, info) if return_info else out
