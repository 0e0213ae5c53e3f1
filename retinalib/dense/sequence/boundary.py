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
from retinalib.dense.sequence.mesh_checks import (
    _bucket,
    _overlap_2d,
    boundary_cycles,
    boundary_edges,
    triangles_intersect,
)
from retinalib.errors import InputError
from retinalib.geometry import camera

#: Relative depth agreement for "the mesh covers this pixel" and "the frame measures this boundary vertex"
#: (1 %: 13 mm at the house's 1.3 m, seven times one frame's depth sigma at 0.1 px of disparity error).
DEPTH_TOLERANCE = 0.01
#: Longest open-boundary loop (edges) :func:`grow_mesh` closes by ear clipping when a frame sees all of it.
MAX_HOLE_EDGES = 128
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
    ``overlapping`` the mesh), and how many were ``kept``; ``hidden``: vertices the frame does not see, which the
    fusion leaves; ``held``: vertices whose fusion would have made triangles intersect (:func:`fuse_and_grow`)."""

    mesh: GrowingMesh
    flags: np.ndarray | None
    covered_share: float
    new_vertices: int
    new_faces: int
    stitched_faces: int
    boundary_vertices: int
    triangles: dict
    hidden: int = 0
    held: int = 0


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


def _filter(tri, uv, xk, ids, zv, old_faces, old_xk, old_uv, n_ids, max_jump, tol, max_edge_px, stats,
            orient: bool):
    """The candidates ``tri`` (t, 3) (indices into ``uv`` / ``xk`` / ``ids``) that pass every rule of the module's
    step 3, as vertex ids; ``orient``: turn each towards the camera (else a candidate facing away is rejected)."""
    tri = np.asarray(tri, np.int64).reshape(-1, 3)
    p = uv[tri]
    edge = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2).max(axis=1)
    z = xk[tri, 2]
    area = 0.5 * np.abs((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                        - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
    jump = z.max(axis=1) - z.min(axis=1) > max_jump * z.min(axis=1)
    stats["long"] = stats.get("long", 0) + int(np.sum(edge > max_edge_px))
    stats["jump"] = stats.get("jump", 0) + int(np.sum(jump & (edge <= max_edge_px)))
    tri = tri[(edge <= max_edge_px) & ~jump & (area > 1e-3)]
    facing = _facing(xk, tri)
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
    if len(tri) and len(old_faces):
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


def _delaunay(uv) -> np.ndarray:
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


# ---------------------------------------------------------------- growing the mesh


def _measured(u, v, z, zv, tol) -> np.ndarray:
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


def _fill_holes(mesh: GrowingMesh, rot, t, zv, focal_px, principal_px, frame, max_hole_edges, max_jump, tol,
                max_edge_px, stats) -> GrowingMesh:
    """Close the small open-boundary loops frame ``frame`` sees: each loop, in the order a filling triangle runs,
    is cut into ears in the frame's image; the ears that pass the rules of :func:`grow_mesh` (facing the camera,
    agreeing with the measured depth, no overlap) are added."""
    loops = boundary_loops(mesh.faces, max_hole_edges)
    if not loops:
        return mesh
    pts = np.asarray(mesh.points, float)
    xk = pts @ rot.T + t
    with np.errstate(invalid="ignore", divide="ignore"):
        u, v = camera.project(xk, focal_px, principal_px)
    seen = _measured(u, v, xk[:, 2], zv, tol)
    uv = np.stack([u, v], axis=1)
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
        return mesh
    sub = {}
    kept = _filter(np.array(cand, np.int64), uv, xk, np.arange(len(pts)), zv, mesh.faces, xk, uv, len(pts), max_jump,
                   tol, max_edge_px, sub, orient=False)
    stats["hole_faces"] = len(kept)
    stats["hole_rejects"] = {k_: v_ for k_, v_ in sub.items() if v_ and k_ != "kept"}
    return replace(mesh, faces=np.concatenate([mesh.faces, kept]),
                   face_frame=np.concatenate([mesh.face_frame, np.full(len(kept), frame, np.int64)]))


def _zip(faces, xk, uv, seen, zv, max_jump, tol, max_edge_px, stats, passes: int = 8) -> np.ndarray:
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
        kept = _filter(cand, uv, xk, np.arange(n), zv, current, xk, uv, n, max_jump, tol, max_edge_px, sub,
                       orient=False)
        if not len(kept):
            break
        accepted = _accept(kept, current, uv)
        if not len(accepted):
            break
        added = np.concatenate([added, accepted])
    stats["zipped"] = len(added)
    return added


def _accept(cand: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """A subset of candidates (each valid against ``faces`` alone) that is valid together: in order, a candidate is
    taken unless it repeats a taken triangle, runs a taken directed edge again, makes an edge's third triangle, or
    overlaps a taken one in the image."""
    old = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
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
    faces = _filter(_delaunay(pix), pix, np.asarray(model.points, float), np.arange(n), zv, np.zeros((0, 3), np.int64),
                    np.zeros((0, 3)), np.zeros((0, 2)), n, max_jump, tol, edge, {}, orient=True)
    return GrowingMesh(model, faces, np.zeros(len(faces), np.int64), np.zeros(n, np.int64))


def grow_mesh(mesh: GrowingMesh, rotation, translation, depth, sigma, focal_px: float, principal_px, frame: int,
              step: int = 2, max_jump: float = MAX_JUMP, depth_tolerance: float = DEPTH_TOLERANCE,
              max_edge_px: float | None = None, max_hole_edges: int = MAX_HOLE_EDGES, zip_passes: int = 8,
              correlated_share: float = CORRELATED_SHARE) -> GrowthStep:
    """Extend the mesh with the surface frame ``frame`` sees beyond its open boundaries (the module's steps 1-4).

    ``rotation``, ``translation``: the pose ``X_k = R X + t`` from the reference frame to this
    frame's (rectified) left camera, in the model's unit; ``depth`` / ``sigma``: the frame's depth
    map and its standard deviation (NaN or inf where none: pixels to leave out, e.g. the
    background, are simply not measured). ``max_edge_px`` defaults to three grid steps. Then
    the open-boundary loops of at most ``max_hole_edges`` edges that the frame sees and measures
    (holes the triangulation left, a seam about to close) are filled by ear clipping in the image,
    the ears under the same rules (edges up to twice ``max_edge_px``; 0: no filling). The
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
    measured = _measured(bu, bv, bz, zv, tol)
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
    tri = _delaunay(uv)
    stats["delaunay"] = len(tri)
    cand = _filter(tri, uv, pk, ids, zv, faces, xk, old_uv, n + len(nuv), max_jump, tol, edge, stats, orient=True)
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
    if zip_passes:
        allx = np.asarray(out.points) @ rot.T + t
        with np.errstate(invalid="ignore", divide="ignore"):
            au, av = camera.project(allx, focal_px, principal_px)
        zb, _ = render_depth(out.points, out.faces, rot, t, focal_px, principal_px, (h, w))
        ri = np.clip(np.round(np.nan_to_num(av)).astype(int), 0, h - 1)
        ci = np.clip(np.round(np.nan_to_num(au)).astype(int), 0, w - 1)
        seen = _measured(au, av, allx[:, 2], zv, tol) & ~(zb[ri, ci] < allx[:, 2] * (1.0 - tol))
        zipped = _zip(out.faces, allx, np.stack([au, av], axis=1), seen, zv, max_jump, tol, edge, stats, zip_passes)
        out = replace(out, faces=np.concatenate([out.faces, zipped]),
                      face_frame=np.concatenate([out.face_frame, np.full(len(zipped), frame, np.int64)]))
        stitched += len(zipped)
    if max_hole_edges:
        out = _fill_holes(out, rot, t, zv, focal_px, principal_px, frame, int(max_hole_edges), max_jump, tol,
                          2.0 * edge, stats)
    return GrowthStep(out, None, covered_share, len(used), len(out.faces) - len(faces), stitched, len(bverts), stats)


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


def restrict_fusion(step: FusionStep, before: FusedModel, visible, flag: str = "hidden") -> FusionStep:
    """A :class:`~retinalib.dense.sequence.fusion.FusionStep` with the vertices not ``visible`` left as ``before``
    (flag ``flag``, no z-score): the mesh's visibility applied to :func:`~retinalib.dense.sequence.fusion.fuse_frame`."""
    keep = ~np.asarray(visible, bool)
    m = step.model

    def pick(new, old):
        return np.where(keep[:, None] if np.ndim(new) == 2 else keep, old, new)

    model = FusedModel(pick(m.points, before.points), pick(m.variance, before.variance),
                       pick(m.n_measurements, before.n_measurements), pick(m.n_rejected, before.n_rejected),
                       pick(m.bias_sigma, before.bias_sigma))
    return FusionStep(model, np.where(keep, flag, step.flags), np.where(keep, np.nan, step.z_scores))


def guard_fusion(step: FusionStep, before: FusedModel, faces, max_rounds: int = 6) -> tuple[FusionStep, int]:
    """Undo the fusion of the vertices whose move makes two triangles intersect: (the step, vertices held back).

    Fusion moves each vertex along the new frame's line of sight; where two sheets of the mesh
    meet (a zipped crease, a seam) two vertices moved towards each other can push a triangle
    through another. Those vertices keep their state before the frame (flag ``"held"``);
    repeated until no moved triangle intersects another (at most ``max_rounds`` times, then every
    moved vertex of the triangles still intersecting is held).
    """
    from retinalib.dense.sequence.mesh_checks import overlapping_triangles

    f = np.asarray(faces, np.int64).reshape(-1, 3)
    moved = np.any(step.model.points != before.points, axis=1)
    held = np.zeros(len(moved), bool)
    current = step
    for _ in range(max_rounds):
        if not len(f):
            break
        pairs = overlapping_triangles(current.model.points, f, layer=0.0, among=moved[f].any(axis=1))
        if not len(pairs):
            break
        bad = np.zeros(len(moved), bool)
        bad[f[pairs.ravel()].ravel()] = True
        bad &= moved
        if not bad.any():
            break
        held |= bad
        moved &= ~bad
        current = restrict_fusion(step, before, ~held, flag="held")
    return current, int(held.sum())


def fuse_and_grow(mesh: GrowingMesh, rotation, translation, depth, sigma, focal_px: float, principal_px, frame: int,
                  pose_covariance=None, step: int = 2, max_jump: float = MAX_JUMP,
                  depth_tolerance: float = DEPTH_TOLERANCE, max_edge_px: float | None = None,
                  max_hole_edges: int = MAX_HOLE_EDGES, min_cosine: float = MIN_VIEW_COSINE,
                  correlated_share: float = CORRELATED_SHARE) -> GrowthStep:
    """Fuse a frame into the vertices it can see (eq. 12-14, :func:`~retinalib.dense.sequence.fusion.fuse_frame`,
    restricted to :func:`visible_vertices`), then grow the mesh at its open boundaries (:func:`grow_mesh`).

    Returns the step with the fusion's flags (``"hidden"`` for the vertices left as they were).
    """
    visible = visible_vertices(mesh, rotation, translation, focal_px, principal_px, np.shape(depth), min_cosine,
                               depth_tolerance)
    full = fuse_frame(mesh.model, rotation, translation, depth, sigma, focal_px, principal_px,
                      pose_covariance=pose_covariance, correlated_share=correlated_share)
    fused, held = guard_fusion(restrict_fusion(full, mesh.model, visible), mesh.model, mesh.faces)
    grown = grow_mesh(replace(mesh, model=fused.model), rotation, translation, depth, sigma, focal_px, principal_px,
                      frame, step=step, max_jump=max_jump, depth_tolerance=depth_tolerance, max_edge_px=max_edge_px,
                      max_hole_edges=max_hole_edges, correlated_share=correlated_share)
    return replace(grown, flags=fused.flags, hidden=int(np.sum(~visible)), held=held)


def compact(mesh: GrowingMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mesh without the vertices no triangle uses: (points (p, 3), faces (m, 3), index into the model (p,))."""
    used = np.unique(mesh.faces)
    remap = np.full(len(mesh.points), -1, np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(mesh.points)[used], remap[mesh.faces], used
