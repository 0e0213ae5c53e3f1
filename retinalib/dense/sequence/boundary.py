"""Surface fusion at open boundaries (Koch 1995, §4.3): the wire-frame grows until views all round close it.

Koch's model is a triangle mesh in the reference frame (here frame 0's rectified left camera, in
the rig's unit). Its vertices are Kalman-fused as every frame sees them (eq. 12-14,
:func:`~retinalib.dense.sequence.fusion.fuse_frame`, unchanged); where a new frame sees surface the
mesh does not cover, the mesh is *extended*: the open boundaries (edges in one triangle) are
projected into the new view, the view's depth beyond them is triangulated into a new patch, and
the patch is joined to the boundary, so that after views all round the object the model closes.

Per new frame k with pose ``X_k = R X + t`` (reference -> frame k), :func:`fuse_and_grow` (or
:func:`~retinalib.dense.sequence.pipeline.fuse_sequence` with ``boundary_fusion``):

0. fuses the vertices frame k can see (:func:`visible_vertices`: the surface around them faces
   the camera within ``min_cosine`` and the mesh does not hide them); a vertex whose move would
   make triangles overlap or turn one over is held back (:func:`guard_fusion`);

then :func:`grow_mesh`:

1. renders the mesh into frame k with a z-buffer (:func:`~retinalib.dense.sequence.stitching.render_depth`:
   triangles that face the camera; each triangle is oriented towards the camera that created
   it, so outwards): a pixel is *covered* when the mesh's surface there lies at or in front of
   the measured depth (within ``depth_tolerance``, relative);
2. takes the frame's valid depth pixels on a ``step`` grid that are not covered and that it sees
   within ``min_cosine`` of their depth map's normal (the new surface; a grazing view leaves it
   to a better one), less those within 1.5 grid steps of an open-boundary vertex (no slivers),
   and the open-boundary vertices frame k sees (in the image, measured at their depth within
   ``depth_tolerance``, not hidden by the mesh);
3. triangulates both together in frame k's image (Delaunay): the triangles among new pixels are
   the new patch, those joining new pixels to boundary vertices are the first zipper between the
   patch's border and the open boundary; pieces of fewer than ``min_island`` triangles touching
   nothing old are dropped. Then, pass after pass, each open-boundary edge the frame sees gets
   the triangle to the nearest boundary vertex across the gap (the zipper proper,
   :func:`~retinalib.dense.sequence.stitching.zip_boundary`), and boundary loops of at most
   ``max_hole_edges`` edges are cut into ears (:func:`~retinalib.dense.sequence.stitching.fill_holes`).
   Every triangle passes the rules of
   :func:`~retinalib.dense.sequence.stitching.filter_candidates`: edges at most ``max_edge_px``
   in the image; corners' depths within ``max_jump`` of the nearest (no triangle bridges an
   occlusion, as in :mod:`~retinalib.dense.sequence.mesh`; between mesh vertices a bound on the
   3-D edges instead); the measured depth inside it agreeing; facing the camera; no fold over
   120 degrees from a neighbour; a consistently oriented manifold (an edge in two triangles is
   not used again, a boundary edge only against its triangle's direction); no overlap with the
   mesh (2-D separating axes in the image against the facing triangles not far behind, an
   exact 3-D test against the turned ones; the zipper's in 3-D);
4. adds the new vertices used by kept triangles, moved to the reference frame, with the depth
   variance of their pixel (as :func:`~retinalib.dense.sequence.fusion.init_model`), and drops
   any new triangle that still overlaps another (3-D, :func:`~retinalib.dense.sequence.mesh_checks.overlapping_triangles`
   with a margin).

Triangles among new pixels cannot overlap one another (a Delaunay triangulation in frame k's
image, and distinct rays of one camera never meet); :mod:`~retinalib.dense.sequence.mesh_checks`
checks the result independently.

On the house turned through 360 degrees (25 views, known poses, the true depth with eq. 6's
error, tests/test_boundary_fusion.py) the grown mesh covers 99.96 % of the walls and roofs
within 5.2 mm and is a manifold without overlaps; the open boundary away from the never-seen
bottom falls from 213 edges after a quarter turn to 113 after the full turn, left in short loops
along the ridge and two vertical corners, which every view sees from one side only or too
obliquely (the rig looks down by 12 degrees, so the ridge is never seen from both roofs at once).
:mod:`~retinalib.dense.sequence.closing` bridges those slits after the last view; then every open
loop left runs along the bottom rim.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from retinalib import validation as check
from retinalib.dense.sequence.fusion import CORRELATED_SHARE, FusedModel, FusionStep, _split, fuse_frame
from retinalib.dense.sequence.mesh_checks import boundary_edges
from retinalib.dense.sequence.stitching import (
    covered_pixels,
    delaunay,
    fill_holes,
    filter_candidates,
    measured_points,
    overlapping,
    render_depth,
    zip_boundary,
)
from retinalib.errors import InputError
from retinalib.geometry import camera
from retinalib.geometry.rotation import is_rotation

#: Relative depth agreement for "the mesh covers this pixel" and "the frame measures this boundary vertex"
#: (1 %: 13 mm at the house's 1.3 m, seven times one frame's depth sigma at 0.1 px of disparity error).
DEPTH_TOLERANCE = 0.01
#: Longest open-boundary loop (edges) :func:`grow_mesh` closes by ear clipping when a frame sees all of it.
MAX_HOLE_EDGES = 128
#: Smallest cosine between a vertex's normal and its line of sight for frame k to fuse it, and of a new patch's
#: triangles for frame k to add them (72.5 degrees): a surface
#: seen more obliquely, or from behind, is not measured there (its pixel shows a neighbouring face or a depth smeared
#: along the slope), and moving its vertices along such rays folds the thin triangles of the zipper.
MIN_VIEW_COSINE = 0.3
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


def _without_islands(faces: np.ndarray, n_old: int, min_faces: int) -> np.ndarray:
    """New triangles less the small islands: connected pieces of fewer than ``min_faces`` triangles that touch no old
    vertex (ids below ``n_old``), specks in a gap that would only add open boundary."""
    if not len(faces) or min_faces <= 1:
        return faces
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    used, inv = np.unique(faces, return_inverse=True)
    inv = inv.reshape(-1, 3)
    rows = np.concatenate([inv[:, 0], inv[:, 1]])
    cols = np.concatenate([inv[:, 1], inv[:, 2]])
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(used), len(used)))
    label = connected_components(graph, directed=False)[1][inv[:, 0]]
    size = np.bincount(label)
    joined = np.zeros(len(size), bool)
    np.logical_or.at(joined, label, np.any(faces < n_old, axis=1))
    return faces[joined[label] | (size[label] >= min_faces)]


def _frame_arrays(depth, sigma):
    z, s = np.asarray(depth, float), np.asarray(sigma, float)
    if z.shape != s.shape or z.ndim != 2:
        raise InputError(f"depth {z.shape} and sigma {s.shape} must be images of one shape")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(z) & (z > 0) & np.isfinite(s) & (s > 0)
    return np.where(valid, z, np.nan), s


def _pose(rotation, translation, frame) -> tuple[np.ndarray, np.ndarray]:
    """The pose as arrays, refused unless a finite rotation and translation: a NaN or inf translation failed deep in
    the overlap test (ValueError of an empty reduction), and a matrix that is no rotation grew a distorted patch."""
    r, t = np.asarray(rotation, float), np.asarray(translation, float)
    if not is_rotation(r) or t.shape != (3,) or not np.isfinite(t).all():
        raise InputError(f"frame {frame}: the pose must be a 3 x 3 rotation matrix and a translation of 3 finite "
                         f"numbers, got shapes {r.shape} and {t.shape}"
                         + ("" if r.shape != (3, 3) or t.shape != (3,) else
                            " (not a rotation, or not finite)"))
    return r, t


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
    faces = filter_candidates(delaunay(pix), pix, np.asarray(model.points, float), np.arange(n), zv, np.zeros((0, 3), np.int64),
                    np.zeros((0, 3)), np.zeros((0, 2)), n, max_jump, tol, edge, {}, orient=True)
    return GrowingMesh(model, faces, np.zeros(len(faces), np.int64), np.zeros(n, np.int64))


def grow_mesh(mesh: GrowingMesh, rotation, translation, depth, sigma, focal_px: float, principal_px, frame: int,
              step: int = 2, max_jump: float = MAX_JUMP, depth_tolerance: float = DEPTH_TOLERANCE,
              max_edge_px: float | None = None, max_hole_edges: int = MAX_HOLE_EDGES, zip_passes: int = 8,
              min_cosine: float = MIN_VIEW_COSINE, min_island: int = 12,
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
    rot, t = _pose(rotation, translation, frame)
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
    if min_cosine > 0:  # new surface only where the frame sees it at no more than arccos(min_cosine)
        from retinalib.dense.sequence.surfaces import normals_from_depth

        normals = normals_from_depth(np.where(np.isfinite(zv), zv, np.inf), focal_px, principal_px)[yy, xx]
        rays = camera.back_project(xx.astype(float), yy.astype(float), 1.0, focal_px, principal_px)
        with np.errstate(invalid="ignore"):
            cos = -np.einsum("...i,...i->...", normals, rays) / np.linalg.norm(rays, axis=-1)
        stats_grazing = int(np.sum(fresh & ~(cos >= min_cosine)))
        fresh &= cos >= min_cosine
    else:
        stats_grazing = 0
    covered_share = float(1.0 - fresh.sum() / max(grid_valid.sum(), 1))
    # the open boundary frame k sees: in the image, in front, measured at its depth, not hidden by the mesh
    bverts = np.unique(boundary_edges(faces)) if len(faces) else np.zeros(0, np.int64)
    bu, bv, bz = u[bverts], v[bverts], xk[bverts, 2]
    measured = measured_points(bu, bv, bz, zv, tol)
    ri, ci = np.clip(np.round(bv).astype(int), 0, h - 1), np.clip(np.round(bu).astype(int), 0, w - 1)
    unhidden = ~(zbuf[ri, ci] < bz * (1.0 - tol))
    bverts = bverts[measured & unhidden]
    buv = np.stack([u[bverts], v[bverts]], axis=1)
    # the new pixels, less those on top of a boundary vertex (no slivers)
    nuv = np.stack([xx[fresh], yy[fresh]], axis=1).astype(float)
    if len(buv) and len(nuv):
        from scipy.spatial import cKDTree

        near = cKDTree(buv).query(nuv, distance_upper_bound=1.5 * step)[0]
        nuv = nuv[~np.isfinite(near)]
    nz = zv[nuv[:, 1].astype(int), nuv[:, 0].astype(int)]
    nxk = camera.back_project(nuv[:, 0], nuv[:, 1], nz, focal_px, principal_px).reshape(-1, 3)
    uv = np.concatenate([buv, nuv])
    pk = np.concatenate([xk[bverts], nxk])
    ids = np.concatenate([bverts, n + np.arange(len(nuv))]).astype(np.int64)
    old_uv = np.stack([u, v], axis=1)
    stats = {"grazing_pixels": stats_grazing}
    tri = delaunay(uv)
    stats["delaunay"] = len(tri)
    cand = filter_candidates(tri, uv, pk, ids, zv, faces, xk, old_uv, n + len(nuv), max_jump, tol, edge, stats, orient=True)
    cand = _without_islands(cand, n, min_island)
    stats["kept"] = len(cand)
    # keep the new vertices the kept triangles use, renumbered after the old ones
    used = np.unique(cand[cand >= n]) - n
    remap = np.full(len(nuv), -1, np.int64)
    remap[used] = n + np.arange(len(used))
    new_faces = cand.copy()
    fresh_corner = cand >= n  # (np.where would index remap even where no new vertex is used: none may exist)
    new_faces[fresh_corner] = remap[cand[fresh_corner] - n]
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
    if zip_passes or max_hole_edges:
        allx = np.asarray(out.points) @ rot.T + t
        with np.errstate(invalid="ignore", divide="ignore"):
            au, av = camera.project(allx, focal_px, principal_px)
        auv = np.stack([au, av], axis=1)
        zb, _ = render_depth(out.points, out.faces, rot, t, focal_px, principal_px, (h, w))
        ri = np.clip(np.round(np.nan_to_num(av)).astype(int), 0, h - 1)
        ci = np.clip(np.round(np.nan_to_num(au)).astype(int), 0, w - 1)
        seen = measured_points(au, av, allx[:, 2], zv, tol) & ~(zb[ri, ci] < allx[:, 2] * (1.0 - tol))
        # between mesh vertices (surface already) a triangle's 3-D edges are bounded, not its depth jump: a crease
        # seen obliquely is zipped where its two sides' vertices are near each other
        max_length = 2.0 * edge / focal_px
        extra = [zip_boundary(out.faces, allx, auv, seen, zv, max_jump, tol, edge, stats, zip_passes, max_length)
                 if zip_passes else np.zeros((0, 3), np.int64)]
        stitched += len(extra[0])
        if max_hole_edges:
            extra.append(fill_holes(np.concatenate([out.faces, extra[0]]), allx, auv, seen, zv, int(max_hole_edges),
                                    max_jump, tol, 2.0 * edge, max_length, stats))
        extra = np.concatenate(extra)
        out = replace(out, faces=np.concatenate([out.faces, extra]),
                      face_frame=np.concatenate([out.face_frame, np.full(len(extra), frame, np.int64)]))
    # last, any new triangle that still lies over or cuts through another (a near miss of the image tests) goes
    is_new = np.arange(len(out.faces)) >= len(faces)
    pairs = overlapping(out.points, out.faces, is_new)
    drop = np.zeros(len(out.faces), bool)
    drop[pairs.ravel()] = True
    drop &= is_new
    stats["dropped_overlapping"] = int(drop.sum())
    out = replace(out, faces=out.faces[~drop], face_frame=out.face_frame[~drop])
    return GrowthStep(out, None, covered_share, len(used), len(out.faces) - len(faces), stitched, len(bverts), stats)




def vertex_normals(points, faces) -> np.ndarray:
    """Unit area-weighted vertex normals (n, 3) by the triangles' vertex order; zero for a vertex in no triangle."""
    p, f = np.asarray(points, float), np.asarray(faces, np.int64).reshape(-1, 3)
    fn = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    n = np.zeros_like(p)
    for i in range(3):
        np.add.at(n, f[:, i], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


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
    """Which vertices (n,) a camera can measure: the surface around it faces the camera (the cosine between its
    area-weighted normal and the line of sight at least ``min_cosine``, and no triangle of it turned away), and
    the mesh does not hide it.

    A vertex in no triangle counts as visible (the fusion alone decides for it). A vertex on a
    crease is measured only from views that see both sides: near the crease a pixel's depth may
    be either side's.
    """
    rot, t = np.asarray(rotation, float), np.asarray(translation, float)
    pts = np.asarray(mesh.points, float)
    faces = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    xk = pts @ rot.T + t
    with np.errstate(invalid="ignore", divide="ignore"):
        u, v = camera.project(xk, focal_px, principal_px)
        cos = -np.einsum("ij,ij->i", vertex_normals(pts, faces) @ rot.T, xk) / np.linalg.norm(xk, axis=1)
    h, w = image_shape[:2]
    zbuf, _ = render_depth(pts, faces, rot, t, focal_px, principal_px, (h, w))
    inside = np.isfinite(u) & np.isfinite(v) & (u > -0.5) & (v > -0.5) & (u < w - 0.5) & (v < h - 0.5)
    ri = np.clip(np.round(np.where(inside, v, 0)).astype(int), 0, h - 1)
    ci = np.clip(np.round(np.where(inside, u, 0)).astype(int), 0, w - 1)
    unhidden = ~(zbuf[ri, ci] < xk[:, 2] * (1.0 - depth_tolerance))
    least = _least_cosine(xk, faces)
    return np.where(np.isfinite(least), (cos >= min_cosine) & (least > 0) & unhidden, True)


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
    """Undo the fusion of the vertices whose move makes two triangles overlap: (the step, vertices held back).

    Fusion moves each vertex along the new frame's line of sight; where two sheets of the mesh
    meet (a zipped crease, a seam) two vertices moved towards each other can push a triangle
    through another, or over it (:func:`~retinalib.dense.sequence.mesh_checks.overlapping_triangles`), and a
    vertex moved across a thin triangle turns it over (a fold). Those vertices keep their state before the frame (flag ``"held"``);
    repeated until no moved triangle overlaps another (at most ``max_rounds`` times, then every
    vertex the frame moved is held).
    """
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    moved = np.any(step.model.points != before.points, axis=1)
    held = np.zeros(len(moved), bool)
    current = step
    before_normals = _normals(before.points, f)
    check = moved[f].any(axis=1) if len(f) else np.zeros(0, bool)  # first every moved triangle, then around the held
    for _ in range(max_rounds + 1):
        if not len(f) or not moved.any() or not check.any():
            break
        active = check & moved[f].any(axis=1)
        # a triangle turned over (its normal reversed: a sliver flipped by the move) or one overlapping another
        flipped = active & (np.einsum("ij,ij->i", _normals(current.model.points, f), before_normals) <= 0)
        pairs = overlapping(current.model.points, f, check)
        if not len(pairs) and not flipped.any():
            break
        bad = np.zeros(len(moved), bool)
        bad[f[pairs.ravel()].ravel()] = True
        bad[f[flipped].ravel()] = True
        bad &= moved
        if _ == max_rounds or not bad.any():  # still overlapping: the frame moves no vertex
            bad = moved.copy()
        held |= bad
        moved &= ~bad
        check = bad[f].any(axis=1)
        check = np.isin(f, np.unique(f[check])).any(axis=1)  # the held vertices' triangles and their neighbours
        current = restrict_fusion(step, before, ~held, flag="held")
    return current, int(held.sum())


def _normals(points, faces) -> np.ndarray:
    p = np.asarray(points, float)
    return np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])


def agreeing_pixels(mesh: GrowingMesh, rotation, translation, depth, focal_px: float, principal_px, step: int = 2,
                    depth_tolerance: float = DEPTH_TOLERANCE) -> int:
    """How many of a frame's depth pixels on the ``step`` grid the mesh, rendered with the frame's pose, meets within
    ``depth_tolerance``: the overlap of the frame with the model (0 for a pose that puts the model elsewhere)."""
    z = np.asarray(depth, float)
    zbuf, _ = render_depth(mesh.points, mesh.faces, rotation, translation, focal_px, principal_px, z.shape)
    zs, ms = z[::step, ::step], zbuf[::step, ::step]
    with np.errstate(invalid="ignore"):
        return int(np.sum(np.isfinite(zs) & (np.abs(ms - zs) <= depth_tolerance * zs)))


def mesh_fusion(step: FusionStep, mesh: GrowingMesh, rotation, translation, focal_px: float, principal_px,
                image_shape, min_cosine: float = MIN_VIEW_COSINE,
                depth_tolerance: float = DEPTH_TOLERANCE) -> tuple[FusionStep, int, int]:
    """A frame's :func:`~retinalib.dense.sequence.fusion.fuse_frame` step (``step``, fused from ``mesh.model``) under
    the mesh's rules: vertices the frame cannot see left as they were (:func:`visible_vertices`), and those whose
    move would make triangles overlap held back (:func:`guard_fusion`). Returns (step, hidden, held)."""
    visible = visible_vertices(mesh, rotation, translation, focal_px, principal_px, image_shape, min_cosine,
                               depth_tolerance)
    fused, held = guard_fusion(restrict_fusion(step, mesh.model, visible), mesh.model, mesh.faces)
    return fused, int(np.sum(~visible)), held


def fuse_and_grow(mesh: GrowingMesh, rotation, translation, depth, sigma, focal_px: float, principal_px, frame: int,
                  pose_covariance=None, step: int = 2, max_jump: float = MAX_JUMP,
                  depth_tolerance: float = DEPTH_TOLERANCE, max_edge_px: float | None = None,
                  max_hole_edges: int = MAX_HOLE_EDGES, min_cosine: float = MIN_VIEW_COSINE,
                  correlated_share: float = CORRELATED_SHARE) -> GrowthStep:
    """Fuse a frame into the vertices it can see (eq. 12-14, :func:`~retinalib.dense.sequence.fusion.fuse_frame`
    under :func:`mesh_fusion`), then grow the mesh at its open boundaries (:func:`grow_mesh`).

    Returns the step with the fusion's flags (``"hidden"``, ``"held"`` for the vertices left as they were).
    """
    rotation, translation = _pose(rotation, translation, frame)
    full = fuse_frame(mesh.model, rotation, translation, depth, sigma, focal_px, principal_px,
                      pose_covariance=pose_covariance, correlated_share=correlated_share)
    fused, hidden, held = mesh_fusion(full, mesh, rotation, translation, focal_px, principal_px, np.shape(depth),
                                      min_cosine, depth_tolerance)
    grown = grow_mesh(replace(mesh, model=fused.model), rotation, translation, depth, sigma, focal_px, principal_px,
                      frame, step=step, max_jump=max_jump, depth_tolerance=depth_tolerance, max_edge_px=max_edge_px,
                      max_hole_edges=max_hole_edges, correlated_share=correlated_share)
    return replace(grown, flags=fused.flags, hidden=hidden, held=held)


def compact(mesh: GrowingMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mesh without the vertices no triangle uses: (points (p, 3), faces (m, 3), index into the model (p,))."""
    used = np.unique(mesh.faces)
    remap = np.full(len(mesh.points), -1, np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(mesh.points)[used], remap[mesh.faces], used
