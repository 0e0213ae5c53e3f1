"""Stitching a new view onto the wire-frame (Koch 1995, §4.3): z-buffer, candidate triangles and their rules.

The pieces :mod:`~retinalib.dense.sequence.boundary` grows the mesh with, all in the image of the
new frame k (pixels (x, y), depth along its camera's z; lengths in the model's unit):

* :func:`render_depth`: the mesh's z-buffer in frame k (triangles facing the camera), and
  :func:`covered_pixels`: where it covers the measured surface;
* :func:`delaunay`: the Delaunay triangles of the new pixels and the open-boundary vertices the
  frame sees; :func:`zip_boundary`: per open-boundary edge, the triangle to the nearest boundary
  vertex across the gap (a zipper, pass after pass); :func:`fill_holes`: small boundary loops
  cut into ears;
* :func:`filter_candidates`: the rules every new triangle must pass: edges at most
  ``max_edge_px`` in the image, no depth jump over ``max_jump`` of the nearest corner (no
  triangle bridges an occlusion), the measured depth inside it within ``tol`` of it, facing the
  camera, a consistently oriented manifold with the mesh (an edge in two triangles is not used
  again, a boundary edge only against its triangle's direction), and no overlap with the mesh's
  triangles (2-D separating axes in the image against those facing the camera and not far
  behind; an exact 3-D test against those facing away).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from retinalib.dense.sequence.mesh_checks import (
    _bucket,
    _overlap_2d,
    boundary_cycles,
    boundary_edges,
    median_edge_length,
    overlapping_triangles,
    triangles_intersect,
)
from retinalib.geometry import camera


# ---------------------------------------------------------------- the z-buffer


@njit(cache=True)
def _zbuffer(u, v, z, faces, front, h, w):  # pragma: no cover - compiled
    """Nearest depth (h, w) and face index (-1: none) at every pixel centre of the triangles with ``front`` set."""
    depth = np.full((h, w), np.inf)
    which = np.full((h, w), -1, np.int64)
    for f in range(faces.shape[0]):
        if not front[f]:
            continue
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        if z[a] <= 0.0 or z[b] <= 0.0 or z[c] <= 0.0:
            continue
        x0, y0, x1, y1, x2, y2 = u[a], v[a], u[b], v[b], u[c], v[c]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-12:
            continue
        xmin = max(int(np.ceil(min(x0, x1, x2))), 0)
        xmax = min(int(np.floor(max(x0, x1, x2))), w - 1)
        ymin = max(int(np.ceil(min(y0, y1, y2))), 0)
        ymax = min(int(np.floor(max(y0, y1, y2))), h - 1)
        for py in range(ymin, ymax + 1):
            for px in range(xmin, xmax + 1):
                w0 = ((x1 - px) * (y2 - py) - (x2 - px) * (y1 - py)) / area
                w1 = ((x2 - px) * (y0 - py) - (x0 - px) * (y2 - py)) / area
                w2 = 1.0 - w0 - w1
                if w0 < -1e-9 or w1 < -1e-9 or w2 < -1e-9:
                    continue
                zz = 1.0 / (w0 / z[a] + w1 / z[b] + w2 / z[c])  # perspective-correct: 1/z is linear in the image
                if zz < depth[py, px]:
                    depth[py, px] = zz
                    which[py, px] = f
    return depth, which


def _facing(xk: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Which triangles face the camera (their normal, by their vertex order, points towards its centre)."""
    if not len(faces):
        return np.zeros(0, bool)
    a, b, c = xk[faces[:, 0]], xk[faces[:, 1]], xk[faces[:, 2]]
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), a) < 0


def render_depth(points, faces, rotation, translation, focal_px: float, principal_px, image_shape):
    """Render a mesh into a camera with a z-buffer: (depth (h, w), face index (h, w), -1 where none).

    ``points`` (n, 3) in the reference frame, moved into the camera by ``X_k = R X + t``; only
    triangles facing the camera (by their vertex order) are drawn; a pixel centre on a shared
    edge belongs to both triangles (no cracks). Depth is the camera's z, in the points' unit.
    """
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    xk = np.asarray(points, float).reshape(-1, 3) @ np.asarray(rotation, float).T + np.asarray(translation, float)
    h, w = image_shape[:2]
    with np.errstate(invalid="ignore", divide="ignore"):
        u, v = camera.project(xk, focal_px, principal_px)
    u, v = np.nan_to_num(u, nan=-1e9, posinf=1e9, neginf=-1e9), np.nan_to_num(v, nan=-1e9, posinf=1e9, neginf=-1e9)
    return _zbuffer(u, v, xk[:, 2].copy(), f, _facing(xk, f), int(h), int(w))


def covered_pixels(mesh_depth, depth, depth_tolerance: float = 0.01) -> np.ndarray:
    """Pixels (h, w) where a rendered mesh (:func:`render_depth`) lies at or in front of the measured ``depth``.

    Where the mesh lies more than ``depth_tolerance`` (relative) behind the measurement, the
    measured surface is new (nearer than anything the model holds there); without a measurement a
    pixel is covered wherever the mesh is drawn.
    """
    zm, z = np.asarray(mesh_depth, float), np.asarray(depth, float)
    with np.errstate(invalid="ignore"):
        behind = np.isfinite(z) & (zm > z * (1.0 + depth_tolerance))
    return np.isfinite(zm) & ~behind


# ---------------------------------------------------------------- candidate triangles


@njit(cache=True)
def _inside_agreement(uv, zc, zv, tol):  # pragma: no cover - compiled
    """Per candidate: (pixel centres strictly inside, of them without a measurement, of them disagreeing)."""
    c = uv.shape[0]
    h, w = zv.shape
    out = np.zeros((c, 3), np.int64)
    for i in range(c):
        x0, y0, x1, y1, x2, y2 = uv[i, 0, 0], uv[i, 0, 1], uv[i, 1, 0], uv[i, 1, 1], uv[i, 2, 0], uv[i, 2, 1]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-12:
            continue
        for py in range(max(int(np.ceil(min(y0, y1, y2))), 0), min(int(np.floor(max(y0, y1, y2))), h - 1) + 1):
            for px in range(max(int(np.ceil(min(x0, x1, x2))), 0), min(int(np.floor(max(x0, x1, x2))), w - 1) + 1):
                w0 = ((x1 - px) * (y2 - py) - (x2 - px) * (y1 - py)) / area
                w1 = ((x2 - px) * (y0 - py) - (x0 - px) * (y2 - py)) / area
                w2 = 1.0 - w0 - w1
                if w0 <= 1e-9 or w1 <= 1e-9 or w2 <= 1e-9:
                    continue
                out[i, 0] += 1
                zm = zv[py, px]
                if not np.isfinite(zm):
                    out[i, 1] += 1
                    continue
                zz = 1.0 / (w0 / zc[i, 0] + w1 / zc[i, 1] + w2 / zc[i, 2])
                if abs(zz - zm) > tol * zm:
                    out[i, 2] += 1
    return out


@njit(cache=True)
def _conflicts(cuv, cxyz, cids, ouv, oxyz, ofaces, ofront, ozmin, start, items, origin, cell, dims, tol):  # pragma: no cover
    """Per candidate: does it overlap a facing old triangle in the image (one not far behind it) or cut a turned one?"""
    n = cuv.shape[0]
    out = np.zeros(n, np.bool_)
    for i in range(n):
        zmax = max(cxyz[i, 0, 2], cxyz[i, 1, 2], cxyz[i, 2, 2])
        lo0, hi0 = min(cuv[i, 0, 0], cuv[i, 1, 0], cuv[i, 2, 0]), max(cuv[i, 0, 0], cuv[i, 1, 0], cuv[i, 2, 0])
        lo1, hi1 = min(cuv[i, 0, 1], cuv[i, 1, 1], cuv[i, 2, 1]), max(cuv[i, 0, 1], cuv[i, 1, 1], cuv[i, 2, 1])
        cx0 = min(max(int((lo0 - origin[0]) / cell), 0), dims[0] - 1)
        cx1 = min(max(int((hi0 - origin[0]) / cell), 0), dims[0] - 1)
        cy0 = min(max(int((lo1 - origin[1]) / cell), 0), dims[1] - 1)
        cy1 = min(max(int((hi1 - origin[1]) / cell), 0), dims[1] - 1)
        for x in range(cx0, cx1 + 1):
            for y in range(cy0, cy1 + 1):
                c = x * dims[1] + y
                for s in range(start[c], start[c + 1]):
                    j = items[s]
                    if ofront[j]:
                        if ozmin[j] <= zmax * (1.0 + tol) and _overlap_2d(cuv[i], ouv[j], 1e-9):
                            out[i] = True
                    else:
                        shared = False
                        for p in range(3):
                            for q in range(3):
                                if cids[i, p] == ofaces[j, q]:
                                    shared = True
                        if not shared and _overlap_2d(cuv[i], ouv[j], 1e-9) and triangles_intersect(cxyz[i], oxyz[j], 0.0):
                            out[i] = True
                    if out[i]:
                        break
                if out[i]:
                    break
            if out[i]:
                break
    return out


def _member(values: np.ndarray, sorted_set: np.ndarray) -> np.ndarray:
    """``values`` that are in the sorted array ``sorted_set`` (as np.isin, without sorting it again)."""
    if not len(sorted_set):
        return np.zeros(len(values), bool)
    pos = np.clip(np.searchsorted(sorted_set, values), 0, len(sorted_set) - 1)
    return sorted_set[pos] == values


def _edge_rules(cand: np.ndarray, faces: np.ndarray, n: int) -> np.ndarray:
    """Candidates (c, 3) that keep the mesh a consistently oriented manifold with ``faces`` (old; ids < n)."""
    ok = np.ones(len(cand), bool)
    if not len(faces) or not len(cand):
        return ok
    # only the old triangles around the candidates' vertices matter
    near = faces[_member(faces, np.unique(cand)).any(axis=1)].astype(np.int64)
    old = np.concatenate([near[:, [0, 1]], near[:, [1, 2]], near[:, [2, 0]]])
    directed = np.unique(old[:, 0] * n + old[:, 1])
    und, counts = np.unique(np.minimum(old[:, 0], old[:, 1]) * n + np.maximum(old[:, 0], old[:, 1]),
                            return_counts=True)
    full = und[counts >= 2]
    tri_key = np.sort(near, axis=1)
    tri_key = np.unique((tri_key[:, 0] * n + tri_key[:, 1]) * n + tri_key[:, 2])
    for a, b in ((0, 1), (1, 2), (2, 0)):
        e0, e1 = cand[:, a].astype(np.int64), cand[:, b].astype(np.int64)
        ok &= ~_member(e0 * n + e1, directed)  # a boundary edge only the other way round
        ok &= ~_member(np.minimum(e0, e1) * n + np.maximum(e0, e1), full)  # an interior edge never again
    key = np.sort(cand, axis=1).astype(np.int64)
    ok &= ~_member((key[:, 0] * n + key[:, 1]) * n + key[:, 2], tri_key)
    return ok


#: A new triangle may turn from its neighbour across their shared edge by at most this much (degrees): more is a
#: fold (the new one lies over the old), where a box's crease is 90.
MAX_FOLD_DEG = 120.0


def _folds(cand: np.ndarray, xk: np.ndarray, faces: np.ndarray, n: int) -> np.ndarray:
    """Candidates (c, 3) that turn by more than :data:`MAX_FOLD_DEG` from an old triangle across a shared edge."""
    out = np.zeros(len(cand), bool)
    if not len(faces) or not len(cand):
        return out
    near = faces[_member(faces, np.unique(cand)).any(axis=1)].astype(np.int64)
    if not len(near):
        return out
    keys = np.concatenate([near[:, 0] * n + near[:, 1], near[:, 1] * n + near[:, 2], near[:, 2] * n + near[:, 0]])
    owner = np.tile(np.arange(len(near)), 3)
    order = np.argsort(keys)
    keys, owner = keys[order], owner[order]

    def normal(f):
        a, b, c = xk[f[:, 0]], xk[f[:, 1]], xk[f[:, 2]]
        v = np.cross(b - a, c - a)
        return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)

    nc, no = normal(cand), normal(near)
    limit = np.cos(np.radians(MAX_FOLD_DEG))
    for a, b in ((0, 1), (1, 2), (2, 0)):
        twin = cand[:, b].astype(np.int64) * n + cand[:, a]  # the old triangle runs the shared edge the other way
        pos = np.clip(np.searchsorted(keys, twin), 0, len(keys) - 1)
        has = keys[pos] == twin
        out |= has & (np.einsum("ij,ij->i", nc, no[owner[pos]]) < limit)
    return out


def filter_candidates(tri, uv, xk, ids, zv, old_faces, old_xk, old_uv, n_ids, max_jump, tol, max_edge_px, stats,
            orient: bool, max_length: float | None = None, image_overlap: bool = True, min_cosine: float = 0.0,
            new_from: int | None = None):
    """The candidates ``tri`` (t, 3) (indices into ``uv`` / ``xk`` / ``ids``) that pass every rule of the module's
    step 3, as vertex ids; ``orient``: turn each towards the camera (else a candidate facing away is rejected).
    ``max_length``: instead of the depth-jump rule, a triangle's 3-D edges may be at most this times its nearest
    corner's depth (for triangles between mesh vertices, which are surface already). ``image_overlap=False``: no
    overlap test here (the caller tests the triangles in 3-D, :func:`overlapping`). ``min_cosine``: a triangle of
    new vertices only (ids from ``new_from`` on) must face the camera at least this much (cosine between its normal
    and the line of sight): a surface seen at a grazing angle is left to a later view that sees it better."""
    tri = np.asarray(tri, np.int64).reshape(-1, 3)
    p = uv[tri]
    edge = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2).max(axis=1)
    z = xk[tri, 2]
    area = 0.5 * np.abs((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                        - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
    if max_length is None:
        jump = z.max(axis=1) - z.min(axis=1) > max_jump * z.min(axis=1)
    else:
        q = xk[tri]
        jump = np.linalg.norm(q - np.roll(q, 1, axis=1), axis=2).max(axis=1) > max_length * z.min(axis=1)
    stats["long"] = stats.get("long", 0) + int(np.sum(edge > max_edge_px))
    stats["jump"] = stats.get("jump", 0) + int(np.sum(jump & (edge <= max_edge_px)))
    tri = tri[(edge <= max_edge_px) & ~jump & (area > 1e-3)]
    facing = _facing(xk, tri)
    if min_cosine > 0 and new_from is not None and len(tri):
        a, b, c = xk[tri[:, 0]], xk[tri[:, 1]], xk[tri[:, 2]]
        nrm = np.cross(b - a, c - a)
        g = (a + b + c) / 3.0
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = np.abs(np.einsum("ij,ij->i", nrm, g)) / (np.linalg.norm(nrm, axis=1) * np.linalg.norm(g, axis=1))
        grazing = np.all(ids[tri] >= new_from, axis=1) & ~(cos >= min_cosine)
        stats["grazing"] = stats.get("grazing", 0) + int(np.sum(grazing))
        tri, facing = tri[~grazing], facing[~grazing]
    if orient:  # towards the camera: outwards, as the camera sees the outside
        tri[~facing] = tri[~facing][:, [0, 2, 1]]
    else:
        stats["facing_away"] = stats.get("facing_away", 0) + int(np.sum(~facing))
        tri = tri[facing]
    inside = _inside_agreement(np.ascontiguousarray(uv[tri]), np.ascontiguousarray(xk[tri, 2]), zv, tol)
    agree = (inside[:, 2] == 0) & (2 * inside[:, 1] <= inside[:, 0])
    stats["disagreeing"] = stats.get("disagreeing", 0) + int(np.sum(~agree))
    tri = tri[agree]
    rules = _edge_rules(ids[tri], old_faces, n_ids)
    stats["edge_rules"] = stats.get("edge_rules", 0) + int(np.sum(~rules))
    tri = tri[rules]
    if len(old_faces) and len(tri):
        fold = _folds(ids[tri], _by_id(xk, ids, old_xk, n_ids), old_faces, n_ids)
        stats["folded"] = stats.get("folded", 0) + int(np.sum(fold))
        tri = tri[~fold]
    if len(tri) and len(old_faces) and image_overlap:
        ouv = old_uv[old_faces]
        finite = np.all(np.isfinite(ouv), axis=(1, 2)) & np.all(old_xk[old_faces, 2] > 0, axis=1)
        of = np.ascontiguousarray(old_faces[finite])
        ouv = np.ascontiguousarray(np.clip(ouv[finite], -1e6, 1e6))
        oxyz = np.ascontiguousarray(old_xk[of])
        cell = 8.0
        zeros = np.zeros((len(ouv), 1))
        lo, hi = np.concatenate([ouv.min(axis=1), zeros], axis=1), np.concatenate([ouv.max(axis=1), zeros], axis=1)
        cuv = uv[tri]
        origin = np.array([cuv[..., 0].min() - cell, cuv[..., 1].min() - cell, 0.0])
        dims = np.array([int((cuv[..., 0].max() - origin[0]) / cell) + 2,
                         int((cuv[..., 1].max() - origin[1]) / cell) + 2, 1])
        start, items, _ = _bucket(lo, hi, origin, cell, dims)
        bad = _conflicts(np.ascontiguousarray(cuv), np.ascontiguousarray(xk[tri]), np.ascontiguousarray(ids[tri]),
                         ouv, oxyz, of, _facing(old_xk, of), oxyz[:, :, 2].min(axis=1), start, items, origin, cell,
                         dims, tol)
        stats["overlapping"] = stats.get("overlapping", 0) + int(np.sum(bad))
        tri = tri[~bad]
    stats["kept"] = stats.get("kept", 0) + len(tri)
    return ids[tri]


def _by_id(xk, ids, old_xk, n_ids) -> np.ndarray:
    """Frame-k positions of every vertex id below ``n_ids``: the old vertices' and the candidates' own."""
    out = np.full((n_ids, 3), np.nan)
    out[:len(old_xk)] = old_xk
    out[ids] = xk
    return out


def delaunay(uv) -> np.ndarray:
    """Delaunay triangles (t, 3) of image points (p, 2); none when they lie on a line."""
    from scipy.spatial import Delaunay

    if len(uv) < 3:
        return np.zeros((0, 3), np.int64)
    try:
        return Delaunay(uv).simplices.astype(np.int64)
    except Exception:  # qhull refuses points on a line (QhullError): nothing to triangulate
        return np.zeros((0, 3), np.int64)


def _ear_clip(poly: np.ndarray):
    """Triangles (list of index triples, in the polygon's order) of a simple 2-D polygon (m, 2); None if not simple."""
    m = len(poly)
    signed = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    if abs(signed) < 1e-9:
        return None
    sense = np.sign(signed)
    idx, tris = list(range(m)), []
    while len(idx) > 3:
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = poly[i0], poly[i1], poly[i2]
            cross = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
            if cross * sense <= 1e-12:
                continue
            others = [j for j in idx if j not in (i0, i1, i2)]
            q = poly[others]
            d1 = ((b[0] - a[0]) * (q[:, 1] - a[1]) - (b[1] - a[1]) * (q[:, 0] - a[0])) * sense
            d2 = ((c[0] - b[0]) * (q[:, 1] - b[1]) - (c[1] - b[1]) * (q[:, 0] - b[0])) * sense
            d3 = ((a[0] - c[0]) * (q[:, 1] - c[1]) - (a[1] - c[1]) * (q[:, 0] - c[0])) * sense
            if np.any((d1 >= 0) & (d2 >= 0) & (d3 >= 0)):
                continue
            tris.append((i0, i1, i2))
            idx.pop(k)
            break
        else:
            return None
    tris.append(tuple(idx))
    return tris


def boundary_loops(faces, max_edges: int) -> list[np.ndarray]:
    """The open-boundary loops (:func:`~retinalib.dense.sequence.mesh_checks.boundary_cycles`) of at most
    ``max_edges`` edges that pass through no vertex twice, each in the order the triangles beside it traverse it
    (a filling triangle runs the other way)."""
    return [loop for loop in boundary_cycles(faces) if 3 <= len(loop) <= max_edges
            and len(np.unique(loop)) == len(loop)]


# ---------------------------------------------------------------- zipper and holes


#: The mesh is kept clear of overlaps by a margin over the check's own bound: two sheets closer than this times
#: a quarter of the median edge count as overlapping while growing (the median edge drifts as the mesh grows).
LAYER_MARGIN = 1.5


def overlapping(points, faces, among) -> np.ndarray:
    """:func:`~retinalib.dense.sequence.mesh_checks.overlapping_triangles` among ``among``, with the margin."""
    layer = LAYER_MARGIN * 0.25 * median_edge_length(points, faces)
    return overlapping_triangles(points, faces, layer=layer, among=among)


def measured_points(u, v, z, zv, tol) -> np.ndarray:
    """Points at image positions (u, v), depth z, that one of their four nearest pixels measures within ``tol``."""
    h, w = zv.shape
    with np.errstate(invalid="ignore"):
        inside = np.isfinite(u) & np.isfinite(v) & (z > 0) & (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
    x0 = np.floor(np.where(inside, u, 0)).astype(int)
    y0 = np.floor(np.where(inside, v, 0)).astype(int)
    out = np.zeros(len(z), bool)
    for dx in (0, 1):
        for dy in (0, 1):
            with np.errstate(invalid="ignore"):
                out |= np.abs(zv[np.minimum(y0 + dy, h - 1), np.minimum(x0 + dx, w - 1)] - z) <= tol * z
    return out & inside


def fill_holes(faces, xk, uv, seen, zv, max_hole_edges, max_jump, tol, max_edge_px, max_length, stats) -> np.ndarray:
    """New triangles (t, 3) closing the small open-boundary loops a frame sees: each loop of at most
    ``max_hole_edges`` edges whose vertices are all ``seen`` is cut into ears in the frame's image (``uv``), in the
    order a filling triangle runs; the ears that pass the rules (facing the camera, agreeing with the measured depth
    ``zv``, no overlap with ``faces``, 3-D edges at most ``max_length`` times their depth) are returned. ``xk``: the
    vertices in the frame's camera."""
    loops = boundary_loops(faces, max_hole_edges)
    cand = []
    for loop in loops:
        if not seen[loop].all():
            continue
        rev = loop[::-1]
        ears = _ear_clip(uv[rev])
        if ears is not None:
            cand += [(rev[a], rev[b], rev[c]) for a, b, c in ears]
    stats["hole_candidates"] = len(cand)
    if not cand:
        return np.zeros((0, 3), np.int64)
    sub = {}
    n = len(xk)
    kept = filter_candidates(np.array(cand, np.int64), uv, xk, np.arange(n), zv, faces, xk, uv, n, max_jump, tol, max_edge_px,
                   sub, orient=False, max_length=max_length)
    stats["hole_faces"] = len(kept)
    return kept


def zip_boundary(faces, xk, uv, seen, zv, max_jump, tol, max_edge_px, stats, passes: int = 8,
         max_length: float | None = None) -> np.ndarray:
    """Zip open boundaries the frame sees: per boundary edge ``a -> b`` the triangle ``(b, a, x)`` to the nearest
    boundary vertex ``x`` on its open side (the smallest perimeter in the image among the three nearest that face the
    camera), under the rules of :func:`grow_mesh`; non-conflicting ones are added, pass after pass. Returns the new
    triangles (t, 3). ``seen`` (n,): the vertices the frame measures and the mesh does not hide."""
    from scipy.spatial import cKDTree

    added = np.zeros((0, 3), np.int64)
    n = len(xk)
    for _ in range(passes):
        current = np.concatenate([faces, added])
        be = boundary_edges(current)
        be = be[seen[be].all(axis=1)]
        if not len(be):
            break
        bv = np.unique(be)
        mid = 0.5 * (uv[be[:, 0]] + uv[be[:, 1]])
        near = cKDTree(uv[bv]).query_ball_point(mid, r=max_edge_px)
        counts = np.array([len(x) for x in near])
        edge_of = np.repeat(np.arange(len(be)), counts)
        x = bv[np.concatenate([np.asarray(x, np.int64) for x in near])] if counts.sum() else np.zeros(0, np.int64)
        a, b = be[edge_of, 0], be[edge_of, 1]
        cand = np.stack([b, a, x], axis=1)
        ok = (x != a) & (x != b)
        cand, edge_of = cand[ok], edge_of[ok]
        facing = _facing(xk, cand)
        cand, edge_of = cand[facing], edge_of[facing]
        p = uv[cand]
        perimeter = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2).sum(axis=1)
        order = np.lexsort((perimeter, edge_of))
        cand, edge_of = cand[order], edge_of[order]
        rank = np.arange(len(edge_of)) - np.searchsorted(edge_of, edge_of)
        cand, edge_of = cand[rank < 3], edge_of[rank < 3]
        sub = {}
        kept = filter_candidates(cand, uv, xk, np.arange(n), zv, current, xk, uv, n, max_jump, tol, max_edge_px, sub,
                                 orient=False, max_length=max_length, image_overlap=False)
        if not len(kept):
            break
        accepted = _accept(kept, current, uv)
        # between vertices on both sides of a crease the image test is too strict (slivers overlap in the image by
        # the noise): the triangles are tested in 3-D instead, and those that overlap the mesh or each other go
        for _ in range(3):
            if not len(accepted):
                break
            both = np.concatenate([current, accepted])
            pairs = overlapping(xk, both, np.arange(len(both)) >= len(current))
            bad = np.zeros(len(both), bool)
            bad[pairs.ravel()] = True
            if not bad[len(current):].any():
                break
            accepted = accepted[~bad[len(current):]]
        if not len(accepted):
            break
        added = np.concatenate([added, accepted])
    stats["zipped"] = len(added)
    return added


def _accept(cand: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """A subset of candidates (each valid against ``faces`` alone) that is valid together: in order, a candidate is
    taken unless it repeats a taken triangle, runs a taken directed edge again, makes an edge's third triangle, or
    overlaps a taken one in the image."""
    near = faces[_member(faces, np.unique(cand)).any(axis=1)] if len(cand) else faces[:0]
    old = np.concatenate([near[:, [0, 1]], near[:, [1, 2]], near[:, [2, 0]]])
    directed = set(map(tuple, old.tolist()))
    uses = {}
    for e in np.sort(old, axis=1).tolist():
        uses[tuple(e)] = uses.get(tuple(e), 0) + 1
    taken, cells, seen_tri = [], {}, set()
    for tri in cand.tolist():
        key = tuple(sorted(tri))
        if key in seen_tri:
            continue
        hedges = [(tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])]
        if any(h in directed or uses.get(tuple(sorted(h)), 0) >= 2 for h in hedges):
            continue
        p = np.ascontiguousarray(uv[tri])
        lo, hi = np.floor(p.min(axis=0) / 8.0).astype(int), np.floor(p.max(axis=0) / 8.0).astype(int)
        cell_keys = [(i, j) for i in range(lo[0], hi[0] + 1) for j in range(lo[1], hi[1] + 1)]
        if any(_overlap_2d(p, q, 1e-9) for ck in cell_keys for q in cells.get(ck, ())):
            continue
        taken.append(tri)
        seen_tri.add(key)
        directed.update(hedges)
        for h in hedges:
            uses[tuple(sorted(h))] = uses.get(tuple(sorted(h)), 0) + 1
        for ck in cell_keys:
            cells.setdefault(ck, []).append(p)
    return np.array(taken, np.int64).reshape(-1, 3)
