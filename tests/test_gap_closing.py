"""Closing the narrow gaps of a grown wire-frame (retinalib.dense.sequence.closing), on meshes built here by hand.

The scenes are an icosphere (an icosahedron subdivided twice, pushed onto a sphere of 100 mm), written in this file
and sharing nothing with the house renderer the pipeline was developed on: a slit cut along it, a cap cut off it, a
flap hung on it by a vertex.
"""

import numpy as np
import pytest

from retinalib.dense.sequence import mesh_checks
from retinalib.dense.sequence.closing import close_gaps, edge_islands, simple_loops

RADIUS_MM = 100.0


def _icosphere(subdivisions: int = 3):
    t = (1 + 5**0.5) / 2
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
         (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6),
         (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10),
         (8, 6, 7), (9, 8, 1)]
    points = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdivisions):
        middle, out = {}, []

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in middle:
                m = points[a] + points[b]
                points.append(m / np.linalg.norm(m))
                middle[key] = len(points) - 1
            return middle[key]

        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            out += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = out
    points = RADIUS_MM * np.array(points)
    faces = np.array(faces, np.int64)
    # outward normals by the vertex order
    n = np.cross(points[faces[:, 1]] - points[faces[:, 0]], points[faces[:, 2]] - points[faces[:, 0]])
    flip = np.einsum("ij,ij->i", n, points[faces].mean(axis=1)) < 0
    faces[flip] = faces[flip][:, ::-1]
    return points, faces


def _sphere_error(points, faces):
    """Largest distance (mm) of the triangles' centroids from the sphere."""
    return float(np.max(np.abs(np.linalg.norm(points[faces].mean(axis=1), axis=1) - RADIUS_MM)))


def test_a_slit_is_bridged_into_a_closed_sphere():
    p, f = _icosphere()
    c = p[f].mean(axis=1)
    slit = (np.abs(c[:, 2]) < 4.0) & (c[:, 0] > 0)  # a strip about one triangle wide along half the equator
    g = close_gaps(p, f[~slit])
    summary = mesh_checks.boundary_summary(g.faces)
    assert summary.boundary_edges == 0 and summary.manifold and summary.inconsistent_edges == 0
    assert g.bridged_triangles >= slit.sum() - 4 and g.open_loops == () and len(g.closed_loops) >= 1
    assert len(mesh_checks.overlapping_triangles(p, g.faces)) == 0
    # the bridge lies on the sphere as closely as the sphere's own triangles do (their chord sag)
    assert _sphere_error(p, g.faces[g.bridged]) <= 1.5 * _sphere_error(p, f)
    assert g.widest_bridge <= g.max_bridge and np.all(g.kept)


def test_a_wide_opening_stays_open():
    """A cap cut off (a hole some 60 mm across, many edges wide): no short triangulation, nothing invented."""
    p, f = _icosphere()
    cap = p[f].mean(axis=1)[:, 2] > 80.0
    g = close_gaps(p, f[~cap])
    assert g.bridged_triangles == 0 and len(g.open_loops) == 1 and g.closed_loops == ()
    assert mesh_checks.boundary_summary(g.faces).boundary_loops == 1
    # with a bridge as wide as the hole it is closed, and still consistently oriented
    wide = close_gaps(p, f[~cap], max_bridge=200.0)
    assert mesh_checks.boundary_summary(wide.faces).boundary_edges == 0
    assert mesh_checks.boundary_summary(wide.faces).inconsistent_edges == 0


def test_a_flap_on_one_vertex_is_taken_out_and_the_gaps_under_it_close():
    p, f = _icosphere()
    hole = np.array([0])  # one triangle missing: a 3-edge hole
    rest = np.delete(f, hole, axis=0)
    a = f[5, 0]
    far = p[a] * 1.2  # a flap: two triangles hanging on vertex a only, sticking out of the sphere
    pts = np.vstack([p, far, far + [5, 0, 0], far + [0, 5, 0], far + [5, 5, 0]])
    n = len(p)
    flap = np.array([[a, n + 1, n + 2], [n + 1, n + 3, n + 2]])
    faces = np.vstack([rest, flap])
    assert edge_islands(faces, 20).sum() == 2
    g = close_gaps(pts, faces)
    assert g.island_triangles == 2 and g.trimmed_triangles == 0 and g.bridged_triangles == 1
    assert mesh_checks.boundary_summary(g.faces).boundary_edges == 0
    assert not np.any(np.isin(g.faces, [n + 1, n + 2, n + 3]))


def test_a_pinched_loop_splits_into_simple_ones():
    loop = np.array([1, 2, 3, 1, 4, 5, 6])
    parts = simple_loops(loop)
    assert sorted(map(tuple, parts)) == [(1, 2, 3), (1, 4, 5, 6)]
    assert [tuple(x) for x in simple_loops(np.array([7, 8, 9]))] == [(7, 8, 9)]


def test_a_bridge_turning_more_than_allowed_is_refused():
    """A slit whose two sides are pushed so far apart in depth that any bridge would turn back on itself stays open."""
    p, f = _icosphere()
    c = p[f].mean(axis=1)
    slit = (np.abs(c[:, 2]) < 4.0) & (c[:, 0] > 0)
    q = p.copy()
    lower = (q[:, 2] < -0.5) & (q[:, 0] > -5)
    q[lower] *= 0.5  # the lower side sinks to half the radius: the bridge would be a wall almost along the view
    g = close_gaps(q, f[~slit], max_fold_deg=60.0, max_rings=0)
    assert g.bridged_triangles == 0 and len(g.open_loops) >= 1


def test_bad_bridge_lengths_are_refused():
    p, f = _icosphere(1)
    for bad in (-1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="max_bridge"):
            close_gaps(p, f, max_bridge=bad)


def _grid(n: int = 4):
    xs, ys = np.meshgrid(range(n), range(n))
    points = np.c_[xs.ravel(), ys.ravel(), np.zeros(n * n)].astype(float) * 10.0
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            faces += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    return points, np.array(faces)


def test_a_sheet_keeps_its_outline_and_every_measured_triangle():
    """The rim of an open sheet is an opening, not a slit to trim and bridge (a review found a single triangle and a
    4 x 4 grid wiped out by the trimming): nothing is removed, the hole inside the sheet is bridged."""
    one = close_gaps(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0.0]]), [[0, 1, 2]])
    assert len(one.faces) == 1 and one.open_loops == (3,) and one.removed_triangles == 0
    p, f = _grid()
    sheet = close_gaps(p, f)
    assert np.array_equal(sheet.faces, f) and sheet.open_loops == (12,) and sheet.bridged_triangles == 0
    holed = close_gaps(p, np.delete(f, [8, 9], axis=0))  # the middle square out
    assert holed.closed_loops == (4,) and holed.bridged_triangles == 2 and holed.removed_triangles == 0
    assert holed.open_loops == (12,) and mesh_checks.boundary_summary(holed.faces).inconsistent_edges == 0


def test_collinear_bridges_and_non_finite_points_are_refused():
    p, f = _grid()
    # a T-junction: a vertex inserted on the edge 5-6 of one triangle, its neighbour across the edge left unsplit,
    # opens a crack whose only filling has three collinear corners (no area, no normal)
    q = np.vstack([p, [[15.0, 10.0, 0.0]]])
    k = next(i for i, tri in enumerate(f) if {5, 6} <= set(tri.tolist()))
    tri = f[k].tolist()
    i5, i6 = tri.index(5), tri.index(6)
    first, second = (i5, i6) if (i6 - i5) % 3 == 1 else (i6, i5)  # the edge in the triangle's own direction
    x, y, z = tri[first], tri[second], tri[({0, 1, 2} - {i5, i6}).pop()]
    t = np.vstack([np.delete(f, k, axis=0), [[x, 16, z], [16, y, z]]])
    assert 3 in [len(loop) for loop in mesh_checks.boundary_cycles(t)]
    g = close_gaps(q, t)
    assert g.bridged_triangles == 0 and 3 in g.open_loops
    bad = p.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        close_gaps(bad, f)
