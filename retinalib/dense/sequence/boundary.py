"""Surface fusion at open boundaries (Koch 1995, §4.3): the wire-frame grows until views all round close it.

Koch's model is a triangle mesh in the reference frame (here frame 0's rectified left camera, in
the rig's unit). Its vertices are Kalman-fused as every frame sees them (eq. 12-14,
:func:`~retinalib.dense.sequence.fusion.fuse_frame`, unchanged); where a new frame sees surface the
mesh does not cover, the mesh is *extended*: the open boundaries (edges in one triangle) are
projected into the new view, the view's depth beyond them is triangulated into a new patch, and
the patch is joined to the boundary, so that after views all round the object the model closes.

Per new frame k with pose ``X_k = R X + t`` (reference -> frame k), :func:`grow_mesh`:

1. renders the mesh into frame k with a z-buffer (:func:`render_depth`: triangles that face the
   camera; each triangle is oriented towards the camera that created it, so outwards): a pixel
   is *covered* when the mesh's surface there lies at or in front of the measured depth
   (within ``depth_tolerance``, relative);
2. takes the frame's valid depth pixels on a ``step`` grid that are not covered (the new
   surface) and the open-boundary vertices frame k sees (in the image, measured at their depth
   within ``depth_tolerance``, not hidden by the mesh);
3. triangulates both together in frame k's image (Delaunay): the triangles among new pixels are
   the new patch, those joining new pixels to boundary vertices (or boundary vertices to each
   other across a gap) are the zipper between the patch's border and the open boundary. A
   triangle is kept when its edges are at most ``max_edge_px`` long in the image, its corners'
   depths differ by at most ``max_jump`` of the nearest (no triangle bridges an occlusion, as in
   :mod:`~retinalib.dense.sequence.mesh`), the frame's measured depth inside it agrees with it,
   it overlaps no triangle of the mesh that frame k sees (2-D separating axes in the image; a
   3-D intersection test against the triangles facing away), and it keeps the mesh a
   consistently oriented manifold (an old edge in two triangles is not used again; a boundary
   edge only in the direction opposite to its triangle's);
4. adds the new vertices used by kept triangles, moved to the reference frame, with the depth
   variance of their pixel (as :func:`~retinalib.dense.sequence.fusion.init_model`).

Triangles among new pixels cannot overlap one another (a Delaunay triangulation in frame k's
image, and distinct rays of one camera never meet), so overlaps could only come from the old
mesh; :mod:`~retinalib.dense.sequence.mesh_checks` checks the result independently.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from retinalib import validation as check
from retinalib.dense.sequence.fusion import CORRELATED_SHARE, FusedModel, FusionStep, _split, fuse_frame
from retinalib.dense.sequence.mesh_checks import _bucket, _overlap_2d, boundary_edges, triangles_intersect
from retinalib.errors import InputError
from retinalib.geometry import camera

#: Relative depth agreement for "the mesh covers this pixel" and "the frame measures this boundary vertex"
#: (1 %: 13 mm at the house's 1.3 m, seven times one frame's depth sigma at 0.1 px of disparity error).
DEPTH_TOLERANCE = 0.01
#: Largest relative depth difference of a triangle's corners (as :func:`~retinalib.dense.sequence.mesh.segment_mesh`).
MAX_JUMP = 0.02


@dataclass(frozen=True)
class GrowingMesh:
    """A fused model with its triangles: ``model`` (vertices in the reference frame, Kalman-fused), ``faces`` (m, 3)
    vertex indices, each triangle facing the camera that created it; ``face_frame`` (m,) and ``vertex_frame`` (n,):
    the frame that created each triangle / vertex."""

    model: FusedModel
    faces: np.ndarray
    face_frame: np.ndarray
    vertex_frame: np.ndarray

    @property
    def points(self) -> np.ndarray:
        return self.model.points


@dataclass(frozen=True)
class GrowthStep:
    """One frame's growth: the new ``mesh``; the fusion's per-vertex ``flags`` (None when only grown);
    ``covered_share`` of the frame's valid grid pixels the mesh covered; ``new_vertices``, ``new_faces`` (all kept
    triangles) and ``stitched_faces`` (those using an old vertex: the zipper); ``boundary_vertices`` the frame saw;
    ``triangles``: how many candidates the image's Delaunay triangulation gave and how many each rule rejected
    (``long`` edges, depth ``jump``, ``disagreeing`` with the measured depth inside, ``edge_rules`` of the manifold,
    ``overlapping`` the mesh), and how many were ``kept``; ``hidden``: vertices the fusion was not allowed to move
    (:func:`fuse_and_grow`)."""

    mesh: GrowingMesh
    flags: np.ndarray | None
    covered_share: float
    new_vertices: int
    new_faces: int
    stitched_faces: int
    boundary_vertices: int
    triangles: dict
    hidden: int = 0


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


def covered_pixels(mesh_depth, depth, depth_tolerance: float = DEPTH_TOLERANCE) -> np.ndarray:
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


def _edge_rules(cand: np.ndarray, faces: np.ndarray, n: int) -> np.ndarray:
    """Candidates (c, 3) that keep the mesh a consistently oriented manifold with ``faces`` (old; ids < n)."""
    ok = np.ones(len(cand), bool)
    if not len(faces):
        return ok
    old = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    directed = old[:, 0] * n + old[:, 1]
    und, counts = np.unique(np.sort(old, axis=1) @ np.array([n, 1], np.int64), return_counts=True)
    full = und[counts >= 2]
    tri_key = np.sort(faces, axis=1).astype(np.int64)
    tri_key = (tri_key[:, 0] * n + tri_key[:, 1]) * n + tri_key[:, 2]
    for a, b in ((0, 1), (1, 2), (2, 0)):
        e = cand[:, [a, b]].astype(np.int64)
        ok &= ~np.isin(e[:, 0] * n + e[:, 1], directed)  # a boundary edge only the other way round
        ok &= ~np.isin(np.sort(e, axis=1) @ np.array([n, 1], np.int64), full)  # an interior edge never again
    key = np.sort(cand, axis=1).astype(np.int64)
    ok &= ~np.isin((key[:, 0] * n + key[:, 1]) * n + key[:, 2], tri_key)
    return ok


def _triangulate(uv, xk, ids, zv, old_faces, old_xk, old_uv, n_ids, max_jump, tol, max_edge_px, stats=None):
    """Candidate triangles over the image points ``uv`` (p, 2) (frame-k points ``xk``, vertex ``ids``) that pass
    every rule of the module's step 3; returns them (t, 3) as vertex ids, each facing frame k's camera."""
    from scipy.spatial import Delaunay

    if len(uv) < 3:
        return np.zeros((0, 3), np.int64)
    try:
        tri = Delaunay(uv).simplices.astype(np.int64)
    except Exception:  # all points on a line (qhull refuses): nothing to triangulate
        return np.zeros((0, 3), np.int64)
    p = uv[tri]
    edge = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2).max(axis=1)
    z = xk[tri, 2]
    area = 0.5 * np.abs((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                        - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
    stats = {} if stats is None else stats
    stats["delaunay"] = len(tri)
    jump = z.max(axis=1) - z.min(axis=1) > max_jump * z.min(axis=1)
    stats["long"], stats["jump"] = int(np.sum(edge > max_edge_px)), int(np.sum(jump & (edge <= max_edge_px)))
    tri = tri[(edge <= max_edge_px) & ~jump & (area > 1e-3)]
    # orient each towards the camera (outwards: the camera sees the outside)
    flip = _facing(xk, tri) == False  # noqa: E712 - an array
    tri[flip] = tri[flip][:, [0, 2, 1]]
    inside = _inside_agreement(np.ascontiguousarray(uv[tri]), np.ascontiguousarray(xk[tri, 2]), zv, tol)
    agree = (inside[:, 2] == 0) & (2 * inside[:, 1] <= inside[:, 0])
    stats["disagreeing"] = int(np.sum(~agree))
    tri = tri[agree]
    rules = _edge_rules(ids[tri], old_faces, n_ids)
    stats["edge_rules"] = int(np.sum(~rules))
    tri = tri[rules]
    if len(tri) and len(old_faces):
        cand = ids[tri]
        ouv = old_uv[old_faces]
        finite = np.all(np.isfinite(ouv), axis=(1, 2)) & np.all(old_xk[old_faces, 2] > 0, axis=1)
        of = np.ascontiguousarray(old_faces[finite])
        ouv = np.ascontiguousarray(ouv[finite])
        oxyz = np.ascontiguousarray(old_xk[of])
        cell = 8.0
        lo = np.concatenate([ouv.min(axis=1), np.zeros((len(ouv), 1))], axis=1)
        hi = np.concatenate([ouv.max(axis=1), np.zeros((len(ouv), 1))], axis=1)
        lo[:, :2] = np.clip(lo[:, :2], -1e6, 1e6)
        hi[:, :2] = np.clip(hi[:, :2], -1e6, 1e6)
        origin = np.array([uv[:, 0].min() - cell, uv[:, 1].min() - cell, 0.0])
        dims = np.array([int((uv[:, 0].max() - origin[0]) / cell) + 2, int((uv[:, 1].max() - origin[1]) / cell) + 2, 1])
        start, items, _ = _bucket(lo, hi, origin, cell, dims)
        bad = _conflicts(np.ascontiguousarray(uv[tri]), np.ascontiguousarray(xk[tri]), np.ascontiguousarray(cand),
                         ouv, oxyz, of, _facing(old_xk, of), oxyz[:, :, 2].min(axis=1), start, items, origin, cell,
                         dims, tol)
        tri = tri[~bad]
        stats["overlapping"] = int(np.sum(bad))
    stats["kept"] = len(tri)
    return ids[tri]


# ---------------------------------------------------------------- growing the mesh


def _frame_arrays(depth, sigma):
    z, s = np.asarray(depth, float), np.asarray(sigma, float)
    if z.shape != s.shape or z.ndim != 2:
        raise InputError(f"depth {z.shape} and sigma {s.shape} must be images of one shape")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(z) & (z > 0) & np.isfinite(s) & (s > 0)
    return np.where(valid, z, np.nan), s


def _options(step, max_jump, depth_tolerance, max_edge_px):
    step = check.positive_int(step, "step")
    max_jump = check.positive_float(max_jump, "max_jump")
    tol = check.positive_float(depth_tolerance, "depth_tolerance")
    edge = 3.0 * step if max_edge_px is None else check.positive_float(max_edge_px, "max_edge_px")
    return step, max_jump, tol, edge


def start_mesh(model: FusedModel, pixels, depth, sigma, focal_px: float, principal_px, step: int = 2,
               max_jump: float = MAX_JUMP, depth_tolerance: float = DEPTH_TOLERANCE,
               max_edge_px: float | None = None) -> GrowingMesh:
    """Triangulate the reference frame's vertices (``model`` from :func:`~retinalib.dense.sequence.fusion.init_model`,
    ``pixels`` (n, 2) their pixels on the ``step`` grid) by the rules of :func:`grow_mesh`; no vertex is added.

    Vertices in no triangle stay in the model (fused as before) but not in the mesh.
    """
    step, max_jump, tol, edge = _options(step, max_jump, depth_tolerance, max_edge_px)
    zv, _ = _frame_arrays(depth, sigma)
    pix = np.asarray(pixels, float).reshape(-1, 2)
    if len(pix) != len(model.points):
        raise InputError(f"{len(pix)} pixels for {len(model.points)} vertices")
    n = len(model.points)
    faces = _triangulate(pix, np.asarray(model.points, float), np.arange(n), zv, np.zeros((0, 3), np.int64),
                         np.zeros((0, 3)), np.zeros((0, 2)), n, max_jump, tol, edge)
    return GrowingMesh(model, faces, np.zeros(len(faces), np.int64), np.zeros(n, np.int64))


def grow_mesh(mesh: GrowingMesh, rotation, translation, depth, sigma, focal_px: float, principal_px, frame: int,
              step: int = 2, max_jump: float = MAX_JUMP, depth_tolerance: float = DEPTH_TOLERANCE,
              max_edge_px: float | None = None, correlated_share: float = CORRELATED_SHARE) -> GrowthStep:
    """Extend the mesh with the surface frame ``frame`` sees beyond its open boundaries (the module's steps 1-4).

    ``rotation``, ``translation``: the pose ``X_k = R X + t`` from the reference frame to this
    frame's (rectified) left camera, in the model's unit; ``depth`` / ``sigma``: the frame's depth
    map and its standard deviation (NaN or inf where none: pixels to leave out, e.g. the
    background, are simply not measured). ``max_edge_px`` defaults to three grid steps. The
    vertices are not fused here (:func:`fuse_and_grow` does both).
    """
    step, max_jump, tol, edge = _options(step, max_jump, depth_tolerance, max_edge_px)
    share = check.non_negative_float(correlated_share, "correlated_share", maximum=1.0)
    rot, t = np.asarray(rotation, float), np.asarray(translation, float)
    zv, s = _frame_arrays(depth, sigma)
    h, w = zv.shape
    pts, faces = np.asarray(mesh.points, float), np.asarray(mesh.faces, np.int64)
    n = len(pts)
    xk = pts @ rot.T + t
    with np.errstate(invalid="ignore", divide="ignore"):
        u, v = camera.project(xk, focal_px, principal_px)
    zbuf, _ = render_depth(pts, faces, rot, t, focal_px, principal_px, (h, w))
    covered = covered_pixels(zbuf, zv, tol)
    yy, xx = np.mgrid[0:h:step, 0:w:step]
    grid_valid = np.isfinite(zv[yy, xx])
    fresh = grid_valid & ~covered[yy, xx]
    covered_share = float(1.0 - fresh.sum() / max(grid_valid.sum(), 1))
    # the open boundary frame k sees: in the image, in front, measured at its depth, not hidden by the mesh
    bverts = np.unique(boundary_edges(faces)) if len(faces) else np.zeros(0, np.int64)
    bu, bv, bz = u[bverts], v[bverts], xk[bverts, 2]
    with np.errstate(invalid="ignore"):
        seen = (bz > 0) & np.isfinite(bu) & np.isfinite(bv) & (bu >= 0) & (bv >= 0) & (bu <= w - 1) & (bv <= h - 1)
    bverts, bu, bv, bz = bverts[seen], bu[seen], bv[seen], bz[seen]
    x0, y0 = np.floor(bu).astype(int), np.floor(bv).astype(int)
    measured = np.zeros(len(bverts), bool)
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = np.minimum(x0 + dx, w - 1), np.minimum(y0 + dy, h - 1)
            with np.errstate(invalid="ignore"):
                measured |= np.abs(zv[yi, xi] - bz) <= tol * bz
    ri, ci = np.clip(np.round(bv).astype(int), 0, h - 1), np.clip(np.round(bu).astype(int), 0, w - 1)
    unhidden = ~(zbuf[ri, ci] < bz * (1.0 - tol))
    bverts = bverts[measured & unhidden]
    buv = np.stack([u[bverts], v[bverts]], axis=1)
    # the new pixels, less those on top of a boundary vertex (no slivers)
    nuv = np.stack([xx[fresh], yy[fresh]], axis=1).astype(float)
    if len(buv) and len(nuv):
        from scipy.spatial import cKDTree

        near = cKDTree(buv).query(nuv, distance_upper_bound=0.5 * step)[0]
        nuv = nuv[~np.isfinite(near)]
    nz = zv[nuv[:, 1].astype(int), nuv[:, 0].astype(int)]
    nxk = camera.back_project(nuv[:, 0], nuv[:, 1], nz, focal_px, principal_px).reshape(-1, 3)
    uv = np.concatenate([buv, nuv])
    pk = np.concatenate([xk[bverts], nxk])
    ids = np.concatenate([bverts, n + np.arange(len(nuv))]).astype(np.int64)
    old_uv = np.stack([u, v], axis=1)
    stats = {}
    cand = _triangulate(uv, pk, ids, zv, faces, xk, old_uv, n + len(nuv), max_jump, tol, edge, stats)
    # keep the new vertices the kept triangles use, renumbered after the old ones
    used = np.unique(cand[cand >= n]) - n
    remap = np.full(len(nuv), -1, np.int64)
    remap[used] = n + np.arange(len(used))
    new_faces = np.where(cand >= n, remap[np.clip(cand - n, 0, None)], cand)
    px = nuv[used]
    var, bias = _split(s[px[:, 1].astype(int), px[:, 0].astype(int)], share)
    model = mesh.model
    grown = FusedModel(np.concatenate([model.points, (nxk[used] - t) @ rot]),
                       np.concatenate([model.variance, var]),
                       np.concatenate([model.n_measurements, np.ones(len(used), int)]),
                       np.concatenate([model.n_rejected, np.zeros(len(used), int)]),
                       np.concatenate([model.bias_sigma, bias]))
    out = GrowingMesh(grown, np.concatenate([faces, new_faces]).astype(np.int64),
                      np.concatenate([mesh.face_frame, np.full(len(new_faces), frame, np.int64)]),
                      np.concatenate([mesh.vertex_frame, np.full(len(used), frame, np.int64)]))
    stitched = int(np.sum(np.any(new_faces < n, axis=1)))
    return GrowthStep(out, None, covered_share, len(used), len(new_faces), stitched, len(bverts), stats)


#: Smallest cosine between a vertex's normal and its line of sight for frame k to fuse it (72.5 degrees): a surface
#: seen more obliquely, or from behind, is not measured there (its pixel shows a neighbouring face or a depth smeared
#: along the slope), and moving its vertices along such rays folds the thin triangles of the zipper.
MIN_VIEW_COSINE = 0.3


def _least_cosine(xk: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per vertex, the smallest cosine between its triangles' normals and its line of sight (inf: in no triangle)."""
    out = np.full(len(xk), np.inf)
    if not len(faces):
        return out
    a, b, c = xk[faces[:, 0]], xk[faces[:, 1]], xk[faces[:, 2]]
    n = np.cross(b - a, c - a)
    with np.errstate(invalid="ignore", divide="ignore"):
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        for i in range(3):
            p = xk[faces[:, i]]
            np.minimum.at(out, faces[:, i], np.nan_to_num(-np.einsum("ij,ij->i", n, p) / np.linalg.norm(p, axis=1),
                                                          nan=-1.0))
    return out


def visible_vertices(mesh: GrowingMesh, rotation, translation, focal_px: float, principal_px, image_shape,
                     min_cosine: float = MIN_VIEW_COSINE, depth_tolerance: float = DEPTH_TOLERANCE) -> np.ndarray:
    """Which vertices (n,) a camera can measure: every triangle around it faces the camera (the cosine between its
    normal and the line of sight at least ``min_cosine``), and the mesh does not hide it.

    A vertex in no triangle counts as visible (the fusion alone decides for it). A vertex on a
    crease is measured only from views that see both sides well: near the crease a pixel's depth
    may be either side's.
    """
    rot, t = np.asarray(rotation, float), np.asarray(translation, float)
    pts = np.asarray(mesh.points, float)
    faces = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    xk = pts @ rot.T + t
    with np.errstate(invalid="ignore", divide="ignore"):
        u, v = camera.project(xk, focal_px, principal_px)
    h, w = image_shape[:2]
    zbuf, _ = render_depth(pts, faces, rot, t, focal_px, principal_px, (h, w))
    inside = np.isfinite(u) & np.isfinite(v) & (u > -0.5) & (v > -0.5) & (u < w - 0.5) & (v < h - 0.5)
    ri = np.clip(np.round(np.where(inside, v, 0)).astype(int), 0, h - 1)
    ci = np.clip(np.round(np.where(inside, u, 0)).astype(int), 0, w - 1)
    unhidden = ~(zbuf[ri, ci] < xk[:, 2] * (1.0 - depth_tolerance))
    cos = _least_cosine(xk, faces)
    return np.where(np.isfinite(cos), (cos >= min_cosine) & unhidden, True)


def restrict_fusion(step: FusionStep, before: FusedModel, visible) -> FusionStep:
    """A :class:`~retinalib.dense.sequence.fusion.FusionStep` with the vertices not ``visible`` left as ``before``
    (flag ``"hidden"``, no z-score): the mesh's visibility applied to :func:`~retinalib.dense.sequence.fusion.fuse_frame`."""
    keep = ~np.asarray(visible, bool)
    m = step.model

    def pick(new, old):
        return np.where(keep[:, None] if np.ndim(new) == 2 else keep, old, new)

    model = FusedModel(pick(m.points, before.points), pick(m.variance, before.variance),
                       pick(m.n_measurements, before.n_measurements), pick(m.n_rejected, before.n_rejected),
                       pick(m.bias_sigma, before.bias_sigma))
    return FusionStep(model, np.where(keep, "hidden", step.flags), np.where(keep, np.nan, step.z_scores))


def fuse_and_grow(mesh: GrowingMesh, rotation, translation, depth, sigma, focal_px: float, principal_px, frame: int,
                  pose_covariance=None, step: int = 2, max_jump: float = MAX_JUMP,
                  depth_tolerance: float = DEPTH_TOLERANCE, max_edge_px: float | None = None,
                  min_cosine: float = MIN_VIEW_COSINE, correlated_share: float = CORRELATED_SHARE) -> GrowthStep:
    """Fuse a frame into the vertices it can see (eq. 12-14, :func:`~retinalib.dense.sequence.fusion.fuse_frame`,
    restricted to :func:`visible_vertices`), then grow the mesh at its open boundaries (:func:`grow_mesh`).

    Returns the step with the fusion's flags (``"hidden"`` for the vertices left as they were).
    """
    visible = visible_vertices(mesh, rotation, translation, focal_px, principal_px, np.shape(depth), min_cosine,
                               depth_tolerance)
    fused = restrict_fusion(fuse_frame(mesh.model, rotation, translation, depth, sigma, focal_px, principal_px,
                                       pose_covariance=pose_covariance, correlated_share=correlated_share),
                            mesh.model, visible)
    grown = grow_mesh(replace(mesh, model=fused.model), rotation, translation, depth, sigma, focal_px, principal_px,
                      frame, step=step, max_jump=max_jump, depth_tolerance=depth_tolerance, max_edge_px=max_edge_px,
                      correlated_share=correlated_share)
    return replace(grown, flags=fused.flags, hidden=int(np.sum(~visible)))


def compact(mesh: GrowingMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mesh without the vertices no triangle uses: (points (p, 3), faces (m, 3), index into the model (p,))."""
    used = np.unique(mesh.faces)
    remap = np.full(len(mesh.points), -1, np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(mesh.points)[used], remap[mesh.faces], used
