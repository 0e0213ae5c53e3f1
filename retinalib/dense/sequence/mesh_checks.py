"""Checks of a triangle mesh that can fail: manifold, consistently oriented, no overlaps, closed, covering a surface.

What Koch's section 4.3 promises of a model grown at its open boundaries: a single surface (every
edge in at most two triangles, the two triangles of an interior edge traversing it in opposite
directions), no triangle crossing or lying over another (:func:`overlapping_triangles`), and,
after views all round the object, no open boundary left except where the object was never seen
(:func:`boundary_summary`: boundary edges and loops). :func:`surface_coverage` compares the mesh
with a reference surface (the truth of a synthetic scene) in both directions.

Meshes are ``points`` (n, 3) and ``faces`` (m, 3) vertex indices (as
:class:`~retinalib.dense.sequence.mesh.TriangleMesh` holds them); lengths are in the points' unit.
Overlaps are found by an exact segment-triangle test per pair of triangles that share no vertex
and whose bounding boxes meet (bucketed on a 3-D grid, compiled), so a mesh of some 10^5
triangles is checked in a second or two.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from retinalib.errors import InputError


def _faces(faces, n_points: int | None = None) -> np.ndarray:
    f = np.asarray(faces)
    if f.size == 0:
        return np.zeros((0, 3), np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise InputError(f"faces must be an (m, 3) array of vertex indices, got shape {f.shape} dtype {f.dtype}")
    if f.min() < 0 or (n_points is not None and f.max() >= n_points):
        raise InputError(f"faces index vertices {f.min()}..{f.max()}, the mesh has {n_points}")
    return f.astype(np.int64)


def half_edges(faces) -> tuple[np.ndarray, np.ndarray]:
    """The directed edges (3m, 2) of the triangles (a->b, b->c, c->a) and each one's triangle (3m,)."""
    f = _faces(faces)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return edges, np.tile(np.arange(len(f)), 3)


@dataclass(frozen=True)
class EdgeSummary:
    """Edge use of a mesh: ``boundary_edges`` (in one triangle), ``nonmanifold_edges`` (in three or more),
    ``inconsistent_edges`` (interior edges both triangles traverse the same way: orientation flips),
    ``boundary_loops`` (:func:`boundary_cycles`), ``degenerate_faces`` (a vertex repeated)."""

    n_edges: int
    boundary_edges: int
    nonmanifold_edges: int
    inconsistent_edges: int
    boundary_loops: int
    degenerate_faces: int

    @property
    def manifold(self) -> bool:
        """Every edge in at most two triangles, consistently oriented, no degenerate triangle."""
        return self.nonmanifold_edges == 0 and self.inconsistent_edges == 0 and self.degenerate_faces == 0

    @property
    def closed(self) -> bool:
        return self.manifold and self.boundary_edges == 0


def _components(edges: np.ndarray) -> int:
    """Connected components of the graph of ``edges`` (k, 2) over the vertices they use."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    if not len(edges):
        return 0
    used, inv = np.unique(edges, return_inverse=True)
    inv = inv.reshape(-1, 2)
    graph = sp.coo_matrix((np.ones(len(inv)), (inv[:, 0], inv[:, 1])), shape=(len(used), len(used)))
    return int(connected_components(graph, directed=False)[0])


def boundary_edges(faces) -> np.ndarray:
    """The open boundary: directed edges (k, 2) that belong to one triangle only, as that triangle traverses them."""
    edges, _ = half_edges(faces)
    if not len(edges):
        return np.zeros((0, 2), np.int64)
    n = int(edges.max()) + 1
    key = np.minimum(edges[:, 0], edges[:, 1]) * n + np.maximum(edges[:, 0], edges[:, 1])
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    return edges[counts[inv] == 1]


def boundary_cycles(faces) -> list[np.ndarray]:
    """The open boundary as loops: each an array of its vertices in the order the triangles beside it traverse them.

    After a boundary edge ``p -> v`` the loop goes on along the boundary edge out of ``v`` that
    bounds the same fan of triangles around ``v`` (walked across interior edges), so two holes
    that touch at a vertex stay two loops. Needs every edge in at most two consistently
    oriented triangles (:func:`boundary_summary` says whether they are).
    """
    f = _faces(faces)
    if not len(f):
        return []
    edges, _ = half_edges(f)
    m = len(f)
    n = int(f.max()) + 1
    key = edges[:, 0] * n + edges[:, 1]
    order = np.argsort(key)
    twin_key = edges[:, 1] * n + edges[:, 0]
    pos = np.clip(np.searchsorted(key[order], twin_key), 0, len(key) - 1)
    twin = np.where(key[order][pos] == twin_key, order[pos], -1)
    # half-edge h = (triangle t, corner i) is stored at i * m + t: the next in its triangle is ((i + 1) % 3) * m + t
    nxt = ((np.arange(3 * m) // m + 1) % 3) * m + np.arange(3 * m) % m
    boundary = np.nonzero(twin < 0)[0]
    follow = {}
    for h in boundary:
        g, steps = nxt[h], 0
        while twin[g] >= 0 and steps < 10000:
            g, steps = nxt[twin[g]], steps + 1
        follow[int(h)] = int(g)
    loops, done = [], set()
    for h in follow:
        if h in done:
            continue
        loop, g = [], h
        while g not in done and g in follow:
            done.add(g)
            loop.append(edges[g, 0])
            g = follow[g]
        loops.append(np.array(loop, np.int64))
    return loops


def boundary_summary(faces) -> EdgeSummary:
    """Count boundary, non-manifold and inconsistently oriented edges and the boundary loops of ``faces``.

    Boundary loops are :func:`boundary_cycles` (two holes that touch at a vertex are two loops);
    where edges are not manifold, the connected chains of boundary edges.
    """
    f = _faces(faces)
    degenerate = int(np.sum((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])))
    edges, _ = half_edges(f)
    if not len(edges):
        return EdgeSummary(0, 0, 0, 0, 0, degenerate)
    key = np.sort(edges, axis=1)
    forward = edges[:, 0] < edges[:, 1]
    uniq, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    n_forward = np.bincount(inv, weights=forward, minlength=len(uniq))
    interior = counts == 2
    inconsistent = int(np.sum(interior & (n_forward != 1)))
    loops = len(boundary_cycles(f)) if not np.any(counts > 2) and not inconsistent else _components(uniq[counts == 1])
    return EdgeSummary(len(uniq), int(np.sum(counts == 1)), int(np.sum(counts > 2)), inconsistent, loops, degenerate)


def folded_edges(points, faces, max_angle_deg: float = 120.0) -> int:
    """Interior edges whose two triangles' normals differ by more than ``max_angle_deg``: folds, where a triangle
    lies turned over onto its neighbour (a consistently oriented mesh has both normals on the same side; a
    sharp crease of the object itself, 90 degrees on a box, stays below the default)."""
    p, f = np.asarray(points, float), _faces(faces, len(points))
    if not len(f):
        return 0
    n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    edges, tri = half_edges(f)
    m = int(f.max()) + 1
    key = np.minimum(edges[:, 0], edges[:, 1]) * m + np.maximum(edges[:, 0], edges[:, 1])
    order = np.argsort(key, kind="stable")
    k, t = key[order], tri[order]
    pair = np.nonzero(k[1:] == k[:-1])[0]
    cos = np.einsum("ij,ij->i", n[t[pair]], n[t[pair + 1]])
    return int(np.sum(cos < np.cos(np.radians(max_angle_deg))))


# ---------------------------------------------------------------- compiled geometry


@njit(cache=True)
def _dot(a, b):  # pragma: no cover - compiled
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _cross(a, b):  # pragma: no cover - compiled
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def _seg_tri(p, q, a, b, c, eps):  # pragma: no cover - compiled
    """Does the segment p-q cross triangle abc (Moller-Trumbore, ends and edges included up to eps)?"""
    e1 = b - a
    e2 = c - a
    d = q - p
    h = _cross(d, e2)
    det = _dot(e1, h)
    scale = np.sqrt(_dot(e1, e1) * _dot(e2, e2) * _dot(d, d))
    if abs(det) <= 1e-12 * scale:
        return False
    inv = 1.0 / det
    s = p - a
    u = inv * _dot(s, h)
    if u < -eps or u > 1.0 + eps:
        return False
    qq = _cross(s, e1)
    v = inv * _dot(d, qq)
    if v < -eps or u + v > 1.0 + eps:
        return False
    t = inv * _dot(e2, qq)
    return -eps <= t <= 1.0 + eps


@njit(cache=True)
def _coplanar_overlap(a, b, tol):  # pragma: no cover - compiled
    """For nearly coplanar triangles a, b (3 x 3): do their interiors overlap in a's plane (2-D separating axes)?"""
    n = _cross(a[1] - a[0], a[2] - a[0])
    nn = np.sqrt(_dot(n, n))
    if nn == 0.0:
        return False
    n = n / nn
    for i in range(3):
        if abs(_dot(b[i] - a[0], n)) > tol:
            return False
    ex = (a[1] - a[0]) / np.sqrt(_dot(a[1] - a[0], a[1] - a[0]))
    ey = _cross(n, ex)
    pa = np.zeros((3, 2))
    pb = np.zeros((3, 2))
    for i in range(3):
        pa[i, 0], pa[i, 1] = _dot(a[i] - a[0], ex), _dot(a[i] - a[0], ey)
        pb[i, 0], pb[i, 1] = _dot(b[i] - a[0], ex), _dot(b[i] - a[0], ey)
    return _overlap_2d(pa, pb, 1e-9 * nn)


@njit(cache=True)
def _overlap_2d(pa, pb, eps):  # pragma: no cover - compiled
    """Do the interiors of two 2-D triangles (3 x 2) overlap? (separating axes along the six edge normals)"""
    for poly in range(2):
        src = pa if poly == 0 else pb
        for i in range(3):
            ex = src[(i + 1) % 3, 0] - src[i, 0]
            ey = src[(i + 1) % 3, 1] - src[i, 1]
            nx, ny = -ey, ex
            amin, amax, bmin, bmax = np.inf, -np.inf, np.inf, -np.inf
            for j in range(3):
                sa = pa[j, 0] * nx + pa[j, 1] * ny
                sb = pb[j, 0] * nx + pb[j, 1] * ny
                amin, amax = min(amin, sa), max(amax, sa)
                bmin, bmax = min(bmin, sb), max(bmax, sb)
            tol = eps * np.sqrt(nx * nx + ny * ny)
            if amax <= bmin + tol or bmax <= amin + tol:
                return False
    return True


@njit(cache=True)
def _one_side(a, b, tol):  # pragma: no cover - compiled
    """Do all corners of b lie more than ``tol`` to one side of a's plane?"""
    n = _cross(a[1] - a[0], a[2] - a[0])
    nn = np.sqrt(_dot(n, n))
    if nn == 0.0:
        return True
    s0, s1, s2 = _dot(b[0] - a[0], n) / nn, _dot(b[1] - a[0], n) / nn, _dot(b[2] - a[0], n) / nn
    return (s0 > tol and s1 > tol and s2 > tol) or (s0 < -tol and s1 < -tol and s2 < -tol)


@njit(cache=True)
def triangles_intersect(a, b, layer):  # pragma: no cover - compiled
    """Do triangles a, b (3 x 3 each, sharing no vertex) intersect, or lie over each other within ``layer``?

    Intersect: an edge of one crosses the other (non-coplanar), or, nearly coplanar, their
    interiors overlap. Lie over (``layer`` > 0): the segment along a triangle's normal through its
    centroid, ``layer`` to either side, meets the other and their normals are within 45 degrees
    of each other, or of opposite ones (two sheets of surface, one over the other).
    """
    if _one_side(a, b, layer) or _one_side(b, a, layer):
        return False
    for i in range(3):
        if _seg_tri(a[i], a[(i + 1) % 3], b[0], b[1], b[2], 1e-9):
            return True
        if _seg_tri(b[i], b[(i + 1) % 3], a[0], a[1], a[2], 1e-9):
            return True
    size = max(np.sqrt(_dot(a[1] - a[0], a[1] - a[0])), np.sqrt(_dot(b[1] - b[0], b[1] - b[0])))
    if _coplanar_overlap(a, b, 1e-6 * size) or _coplanar_overlap(b, a, 1e-6 * size):
        return True
    if layer > 0.0:
        na = _cross(a[1] - a[0], a[2] - a[0])
        nb = _cross(b[1] - b[0], b[2] - b[0])
        la, lb = np.sqrt(_dot(na, na)), np.sqrt(_dot(nb, nb))
        if la == 0.0 or lb == 0.0 or abs(_dot(na, nb)) < 0.7071 * la * lb:
            return False
        for k in range(2):
            tri, other = (a, b) if k == 0 else (b, a)
            n = _cross(tri[1] - tri[0], tri[2] - tri[0])
            n = n * (layer / np.sqrt(_dot(n, n)))
            g = (tri[0] + tri[1] + tri[2]) / 3.0
            if _seg_tri(g - n, g + n, other[0], other[1], other[2], 0.0):
                return True
    return False


@njit(cache=True)
def _bucket(lo, hi, origin, cell, dims):  # pragma: no cover - compiled
    """CSR of the grid cells each box (lo, hi: (m, 3)) touches: (start (n_cells + 1,), items, per box cell ranges)."""
    m = lo.shape[0]
    rng = np.zeros((m, 6), np.int64)
    counts = np.zeros(dims[0] * dims[1] * dims[2] + 1, np.int64)
    for i in range(m):
        for a in range(3):
            rng[i, a] = min(max(int((lo[i, a] - origin[a]) / cell), 0), dims[a] - 1)
            rng[i, 3 + a] = min(max(int((hi[i, a] - origin[a]) / cell), 0), dims[a] - 1)
        for x in range(rng[i, 0], rng[i, 3] + 1):
            for y in range(rng[i, 1], rng[i, 4] + 1):
                for z in range(rng[i, 2], rng[i, 5] + 1):
                    counts[(x * dims[1] + y) * dims[2] + z + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    items = np.zeros(start[-1], np.int64)
    for i in range(m):
        for x in range(rng[i, 0], rng[i, 3] + 1):
            for y in range(rng[i, 1], rng[i, 4] + 1):
                for z in range(rng[i, 2], rng[i, 5] + 1):
                    c = (x * dims[1] + y) * dims[2] + z
                    items[fill[c]] = i
                    fill[c] += 1
    return start, items, rng


@njit(cache=True)
def _overlap_kernel(tris, faces, lo, hi, among, start, items, rng, dims, layer):  # pragma: no cover - compiled
    """Pairs (i, j), i < j, of triangles sharing no vertex that intersect (each pair tested once, in its first cell)."""
    out = []
    n_cells = dims[0] * dims[1] * dims[2]
    for c in range(n_cells):
        x, rest = c // (dims[1] * dims[2]), c % (dims[1] * dims[2])
        y, z = rest // dims[2], rest % dims[2]
        wanted = False
        for s in range(start[c], start[c + 1]):
            if among[items[s]]:
                wanted = True
                break
        if not wanted:
            continue
        for s in range(start[c], start[c + 1]):
            i = items[s]
            for r in range(s + 1, start[c + 1]):
                j = items[r]
                # the pair's first common cell only
                if (max(rng[i, 0], rng[j, 0]) != x or max(rng[i, 1], rng[j, 1]) != y
                        or max(rng[i, 2], rng[j, 2]) != z):
                    continue
                if not (among[i] or among[j]):
                    continue
                if (lo[i, 0] > hi[j, 0] or lo[j, 0] > hi[i, 0] or lo[i, 1] > hi[j, 1] or lo[j, 1] > hi[i, 1]
                        or lo[i, 2] > hi[j, 2] or lo[j, 2] > hi[i, 2]):
                    continue
                shared = False
                for p in range(3):
                    for q in range(3):
                        if faces[i, p] == faces[j, q]:
                            shared = True
                if shared:
                    continue
                if triangles_intersect(tris[i], tris[j], layer):
                    out.append((min(i, j), max(i, j)))
    return out


def _grid(lo, hi, cell):
    origin = lo.min(axis=0) - cell
    dims = np.maximum(np.ceil((hi.max(axis=0) - origin) / cell).astype(np.int64) + 1, 1)
    while np.prod(dims.astype(float)) > 2e7:  # keep the grid's memory bounded
        cell *= 1.5
        dims = np.maximum(np.ceil((hi.max(axis=0) - origin) / cell).astype(np.int64) + 1, 1)
    return origin, cell, dims


def median_edge_length(points, faces) -> float:
    """The median length of the mesh's edges (the points' unit)."""
    p, f = np.asarray(points, float), _faces(faces)
    if not len(f):
        return 0.0
    return float(np.median(np.linalg.norm(p[f] - p[np.roll(f, 1, axis=1)], axis=2)))


def overlapping_triangles(points, faces, layer: float | None = None, among=None) -> np.ndarray:
    """Pairs (k, 2) of triangles that share no vertex and intersect or lie over each other (none: an empty array).

    Two triangles overlap when an edge of one crosses the other, when, coplanar, their interiors
    overlap, or when the short segment along one's normal through its centroid, ``layer`` to
    either side (default a quarter of the median edge length; 0: intersections only), meets the
    other while their normals are within 45 degrees of parallel: two sheets of the same surface a
    fraction of an edge apart, which need not touch. Triangles that share a vertex are adjacent
    and not tested; folds between them show as orientation flips in :func:`boundary_summary`.
    ``among`` (m,) bool: report only pairs with at least one of these triangles (faster).
    """
    p, f = np.asarray(points, float), _faces(faces, len(points))
    if len(f) < 2:
        return np.zeros((0, 2), np.int64)
    layer = 0.25 * median_edge_length(p, f) if layer is None else float(layer)
    tris = np.ascontiguousarray(p[f])
    lo, hi = tris.min(axis=1) - layer, tris.max(axis=1) + layer
    sel = np.arange(len(f))
    if among is not None:
        among = np.asarray(among, bool)
        if not among.any():
            return np.zeros((0, 2), np.int64)
        # only the triangles whose boxes meet the box of some chosen one (the kernel skips cells without one)
        box_lo, box_hi = lo[among].min(axis=0), hi[among].max(axis=0)
        sel = np.nonzero(np.all(hi >= box_lo, axis=1) & np.all(lo <= box_hi, axis=1))[0]
    cell = max(2.0 * median_edge_length(p, f), 1e-12)
    origin, cell, dims = _grid(lo[sel], hi[sel], cell)
    start, items, rng = _bucket(lo[sel], hi[sel], origin, cell, dims)
    flag = np.ones(len(sel), bool) if among is None else among[sel]
    pairs = _overlap_kernel(np.ascontiguousarray(tris[sel]), f[sel], np.ascontiguousarray(lo[sel]),
                            np.ascontiguousarray(hi[sel]), flag, start, items, rng, dims, layer)
    out = np.array(sorted(set(pairs)), np.int64).reshape(-1, 2)
    return sel[out] if len(out) else out


# ---------------------------------------------------------------- distances and coverage


@njit(cache=True)
def _closest_on_triangle(p, a, b, c):  # pragma: no cover - compiled
    """Squared distance from p to triangle abc (Ericson, Real-Time Collision Detection, 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return _dot(ap, ap)
    bp = p - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return _dot(bp, bp)
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        x = p - (a + ab * (d1 / (d1 - d3)))
        return _dot(x, x)
    cp = p - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return _dot(cp, cp)
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        x = p - (a + ac * (d2 / (d2 - d6)))
        return _dot(x, x)
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        x = p - (b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6))))
        return _dot(x, x)
    denom = 1.0 / (va + vb + vc)
    x = p - (a + ab * (vb * denom) + ac * (vc * denom))
    return _dot(x, x)


@njit(cache=True)
def _distance_kernel(query, tris, start, items, origin, cell, dims):  # pragma: no cover - compiled
    out = np.full(query.shape[0], np.inf)
    for i in range(query.shape[0]):
        idx = np.zeros(3, np.int64)
        inside = True
        for a in range(3):
            idx[a] = int((query[i, a] - origin[a]) / cell)
            if idx[a] < 0 or idx[a] >= dims[a]:
                inside = False
        if not inside:
            continue
        c = (idx[0] * dims[1] + idx[1]) * dims[2] + idx[2]
        best = np.inf
        for s in range(start[c], start[c + 1]):
            t = tris[items[s]]
            best = min(best, _closest_on_triangle(query[i], t[0], t[1], t[2]))
        out[i] = np.sqrt(best)
    return out


def distances_within(query, triangles, tolerance: float) -> np.ndarray:
    """Distance of each point (n, 3) to the nearest of ``triangles`` (m, 3, 3); inf where none is within ``tolerance``."""
    q = np.asarray(query, float).reshape(-1, 3)
    tris = np.ascontiguousarray(np.asarray(triangles, float).reshape(-1, 3, 3))
    tol = float(tolerance)
    if not (np.isfinite(tol) and tol > 0):
        raise InputError(f"tolerance must be a positive length, got {tolerance}")
    if not len(tris) or not len(q):
        return np.full(len(q), np.inf)
    lo, hi = tris.min(axis=1) - tol, tris.max(axis=1) + tol
    size = np.median(np.linalg.norm(hi - lo, axis=1))
    origin, cell, dims = _grid(lo, hi, max(2.0 * tol, min(size, 50.0 * tol)))
    start, items, _ = _bucket(lo, hi, origin, cell, dims)
    d = _distance_kernel(q, tris, start, items, origin, cell, dims)
    return np.where(d <= tol, d, np.inf)


def sample_triangles(triangles, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points (n, 3) uniform by area on ``triangles`` (m, 3, 3)."""
    tris = np.asarray(triangles, float).reshape(-1, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    if not len(tris) or area.sum() <= 0:
        raise InputError("the triangles have no area to sample")
    pick = rng.choice(len(tris), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    t = tris[pick]
    return ((1 - s)[:, None] * t[:, 0] + (s * (1 - r2))[:, None] * t[:, 1] + (s * r2)[:, None] * t[:, 2])


@dataclass(frozen=True)
class Coverage:
    """Mesh against a reference surface: ``reference_covered`` (share of points sampled on the reference within
    ``tolerance`` of the mesh), ``mesh_on_reference`` (share of points sampled on the mesh within ``tolerance`` of
    the reference), over ``n_samples`` each."""

    reference_covered: float
    mesh_on_reference: float
    tolerance: float
    n_samples: int


def surface_coverage(points, faces, reference_triangles, tolerance: float, rng: np.random.Generator,
                     n_samples: int = 20000) -> Coverage:
    """How much of a reference surface the mesh covers, and how much of the mesh lies on it (both within ``tolerance``).

    ``reference_triangles`` (m, 3, 3): the true surface in the mesh's frame and unit (e.g. a
    synthetic object's faces, triangulated); points are sampled uniformly by area on both.
    """
    p, f = np.asarray(points, float), _faces(faces, len(points))
    ref = np.asarray(reference_triangles, float).reshape(-1, 3, 3)
    if not len(f):
        return Coverage(0.0, 0.0, float(tolerance), n_samples)
    mesh_tris = p[f]
    on_ref = sample_triangles(ref, n_samples, rng)
    on_mesh = sample_triangles(mesh_tris, n_samples, rng)
    covered = np.isfinite(distances_within(on_ref, mesh_tris, tolerance)).mean()
    faithful = np.isfinite(distances_within(on_mesh, ref, tolerance)).mean()
    return Coverage(float(covered), float(faithful), float(tolerance), int(n_samples))
