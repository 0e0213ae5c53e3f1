"""Closing the gaps no view saw into (Koch 1995, §4.3, the end of the sequence): narrow open loops bridged in 3-D.

Growing the wire-frame view by view (:mod:`~retinalib.dense.sequence.boundary`) leaves thin
slits where no single view sees both sides at once: along a roof ridge seen from above, at a
vertical corner turned past between two frames. Every view adds triangles only where it measures
the surface between their corners, so these slits stay open however many views follow. Koch's
model is closed once the views have gone all round; here the last step bridges each open loop
that is *narrow*, between measured vertices only (no vertex is invented), and leaves open the
wide openings, the regions no view saw at all (the bottom a turntable hides, a window never
looked into).

A loop is bridged by the triangulation of its own vertices of least total area (the dynamic
programme of Barequet & Sharir 1995, as Liepa 2003 uses it to fill holes), under three rules a
triangle must pass:

* every new edge is at most ``max_bridge`` long: a loop that cannot be triangulated with edges
  that short is an opening, not a slit, and stays open;
* no new edge is already an edge of the mesh (the mesh stays manifold) and every new triangle
  runs against the loop's direction (the mesh stays consistently oriented);
* the loop's triangles neither cross nor lie over the mesh's, and fold onto no neighbour by more
  than :data:`MAX_FOLD_DEG` (a slit across a ridge bends by the ridge's angle, not over itself).

A loop whose triangulation fails a rule is left open, whole: a partial bridge would only split
it. Its ragged border (grazing slivers, tongues folded over the slit) is then trimmed by a ring of
measured triangles and the wider, cleaner hole tried again (at most :data:`MAX_TRIM_RINGS` rings,
each at most :data:`MAX_TRIM_SHARE` of the mesh); the pass that leaves the fewest loops open is
kept, so a trim stays only where it paid, and the measured triangles it took are counted. The
outline of a sheet (a loop whose filling would face away from the triangles beside it) is an
opening, never trimmed. The bridged triangles are marked (``face_frame`` -1 in the grown mesh): they are the
model's one surface that no view measured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinalib.dense.sequence.mesh_checks import (
    boundary_cycles,
    boundary_edges,
    half_edges,
    median_edge_length,
    overlapping_triangles,
)

#: The widest gap bridged by default, in median edges of the mesh: a slit a few triangles wide. Chosen on the
#: all-round house of notebook 06 (at 4, three loops away from the bottom rim stayed open; at 6 none), not elsewhere.
MAX_BRIDGE_EDGES = 6.0
#: The most a bridging triangle may turn against its neighbours (degrees); a box's corner is 90.
MAX_FOLD_DEG = 120.0
#: Loops longer than this many edges are openings, not slits (and the O(n³) programme stays small).
MAX_LOOP_EDGES = 200
#: Pieces of at most this many triangles hanging on the mesh by a vertex (or loose) are flaps, taken out.
MAX_ISLAND_FACES = 20
#: How many rings of measured triangles may be trimmed off a narrow loop that will not close as it is ...
MAX_TRIM_RINGS = 2
#: ... and the most of the mesh's triangles one ring may take.
MAX_TRIM_SHARE = 0.1


@dataclass(frozen=True)
class GapClosing:
    """What :func:`close_gaps` did: the mesh's ``faces`` after it (the bridged ones appended), ``bridged`` (m,) which
    of them bridge a gap, the ``closed_loops`` and ``open_loops`` (edges per loop, longest first), the
    ``max_bridge`` length used (the mesh's unit) and the ``widest_bridge`` edge it needed; ``kept`` (m0,): which of
    the input's triangles are still in ``faces``, in their order, first (the rest: ``island_triangles`` of
    :func:`edge_islands`, and the measured triangles trimmed off the borders of loops that closed only so)."""

    faces: np.ndarray
    bridged: np.ndarray
    kept: np.ndarray
    island_triangles: int
    closed_loops: tuple
    open_loops: tuple
    max_bridge: float
    widest_bridge: float

    @property
    def removed_triangles(self) -> int:
        return int(np.sum(~self.kept))

    @property
    def trimmed_triangles(self) -> int:
        return self.removed_triangles - self.island_triangles

    @property
    def bridged_triangles(self) -> int:
        return int(np.sum(self.bridged))


def _angles_deg(n1: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Angles (degrees) between unit normals, row by row."""
    return np.degrees(np.arccos(np.clip(np.sum(n1 * n2, axis=-1), -1.0, 1.0)))


def _triangulable(allowed: np.ndarray) -> bool:
    """Whether the polygon of ``len(allowed)`` vertices has a triangulation using only chords ``allowed[i, j]``."""
    m = len(allowed)
    can = np.zeros((m, m), bool)
    can[np.arange(m - 1), np.arange(1, m)] = True
    for gap in range(2, m):
        for i in range(m - gap):
            j = i + gap
            if allowed[i, j] or gap == m - 1:
                can[i, j] = bool(np.any(can[i, i + 1:j] & can[i + 1:j, j]))
    return bool(can[0, m - 1])


def _bridge_triangulation(points: np.ndarray, rim_normals: np.ndarray, forbidden: np.ndarray) -> list | None:
    """The triangulation (index triples in ``points``' order) of the polygon ``points`` (m, 3) that turns least
    against its neighbours, of least area among those (Liepa 2003's weight, by Barequet & Sharir's 1995 dynamic
    programme), using no chord with ``forbidden[i, j]`` set, and its largest turn (degrees); (None, inf) when
    every triangulation uses one.

    ``rim_normals`` (m, 3): the unit normal of the mesh's triangle beside the polygon's edge (i, i + 1) (the last:
    the edge (m - 1, 0)); the weight of a triangle is its largest angle against the triangles beside it (the mesh's
    on the polygon's edges, the programme's own on its chords) and its area; weights add as (max, sum).
    """
    m = len(points)
    turn = np.full((m, m), np.inf)
    area = np.full((m, m), np.inf)
    split = np.full((m, m), -1, np.int64)
    normal = np.zeros((m, m, 3))  # the normal of the triangle chosen on chord (i, j), seen from its inside
    for i in range(m - 1):
        turn[i, i + 1], area[i, i + 1], normal[i, i + 1] = 0.0, 0.0, rim_normals[i]
    for gap in range(2, m):
        for i in range(m - gap):
            j = i + gap
            if forbidden[i, j] and gap != m - 1:  # (0, m - 1) is the loop's own closing edge
                continue
            ks = np.arange(i + 1, j)
            ks = ks[np.isfinite(area[i, ks]) & np.isfinite(area[ks, j])]
            if not len(ks):
                continue
            cross = np.cross(points[ks] - points[i], points[j] - points[i])
            double_area = np.linalg.norm(cross, axis=1)
            n = cross / np.maximum(double_area, 1e-300)[:, None]
            angle = np.maximum(_angles_deg(n, normal[i, ks]), _angles_deg(n, normal[ks, j]))
            # a triangle of (nearly) collinear corners has no normal: it counts as folded flat
            span = np.maximum(np.sum((points[ks] - points[i]) ** 2, axis=1), np.sum((points[j] - points[i]) ** 2))
            angle = np.where(double_area <= 1e-9 * span, 180.0, angle)
            if gap == m - 1:
                angle = np.maximum(angle, _angles_deg(n, rim_normals[m - 1]))
            worst = np.maximum(np.maximum(turn[i, ks], turn[ks, j]), angle)
            total = area[i, ks] + area[ks, j] + 0.5 * double_area
            b = np.lexsort((total, worst))[0]  # least turn first, then least area
            turn[i, j], area[i, j], split[i, j], normal[i, j] = worst[b], total[b], ks[b], n[b]
    if not np.isfinite(area[0, m - 1]):
        return None, np.inf
    tris, stack = [], [(0, m - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        k = int(split[i, j])
        tris.append((i, k, j))
        stack += [(i, k), (k, j)]
    return tris, float(turn[0, m - 1])


def _edge_keys(faces: np.ndarray, n: int) -> np.ndarray:
    e = half_edges(faces)[0]
    return np.unique(np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1]))


def simple_loops(loop: np.ndarray) -> list[np.ndarray]:
    """A boundary loop that passes a vertex twice (two holes pinched together there) cut into simple loops."""
    seen = {}
    for pos, v in enumerate(loop.tolist()):
        if v in seen:
            inner = loop[seen[v]:pos]
            outer = np.concatenate([loop[:seen[v]], loop[pos:]])
            return simple_loops(inner) + simple_loops(outer)
        seen[v] = pos
    return [loop]


def _edge_components(faces: np.ndarray) -> np.ndarray:
    """The label (m,) of each triangle's piece: triangles sharing an edge are in one piece."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    m = len(faces)
    n = int(faces.max()) + 1
    e, tri = half_edges(faces)
    key = np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1])
    order = np.argsort(key, kind="stable")
    tri = tri[order]
    pair = np.nonzero(key[order][1:] == key[order][:-1])[0]
    graph = sp.coo_matrix((np.ones(len(pair)), (tri[pair], tri[pair + 1])), shape=(m, m))
    return connected_components(graph, directed=False)[1]


def edge_islands(faces: np.ndarray, max_faces: int) -> np.ndarray:
    """Which triangles (m,) belong to pieces of at most ``max_faces`` triangles joined to the rest by no edge
    (flaps touching it at a vertex, or loose specks)."""
    if not len(faces):
        return np.zeros(0, bool)
    label = _edge_components(faces)
    size = np.bincount(label)
    return (size[label] <= max_faces) & (size[label] < size.max())


def _directed_edge_normals(p: np.ndarray, f: np.ndarray) -> dict:
    """Each directed edge (a, b) of a triangle to that triangle's unit normal."""
    n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    edges, tri = half_edges(f)
    return dict(zip(map(tuple, edges.tolist()), n[tri]))


#: A loop whose filling would face away from the triangles beside it and cover this share of their piece's area
#: is the outline of a sheet, not a hole in it.
OUTLINE_AREA_SHARE = 0.25


def _is_outline(polygon: np.ndarray, rim_normals: np.ndarray, piece_area: float) -> bool:
    """Whether a loop (``polygon`` (m, 3) in a filling triangle's order) is the outer edge of the sheet beside it
    rather than a hole in it: the loop's vector area (the normal of a filling of it) points away from most of the
    triangles beside it, as the rim of a disc does, and spans a good part of the sheet (``piece_area``: the area of
    the triangles joined by edges to the loop's). A tongue folded over a slit also faces away, but spans little."""
    c = polygon.mean(axis=0)
    vector_area = 0.5 * np.sum(np.cross(polygon - c, np.roll(polygon, -1, axis=0) - c), axis=0)
    return bool(np.median(rim_normals @ vector_area) < 0.0
                and np.linalg.norm(vector_area) >= OUTLINE_AREA_SHARE * piece_area)


def _bridge_loops(p: np.ndarray, f: np.ndarray, max_bridge: float, max_fold_deg: float, outlines: bool = True):
    """One pass of :func:`close_gaps` over the loops of ``f``: (the bridging triangles, the closed loops' edge counts,
    the openings (loops too wide or long to bridge, and with ``outlines`` the outlines of sheets), the narrow loops
    that would not close, the widest new edge)."""
    n = len(p)
    known = set(_edge_keys(f, n).tolist()) if len(f) else set()
    beside = _directed_edge_normals(p, f)
    if len(f):  # each directed edge's piece and the pieces' areas (outlines of sheets are told from holes by them)
        label = _edge_components(f)
        areas = 0.5 * np.linalg.norm(np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]), axis=1)
        piece_area = np.bincount(label, weights=areas)
        edges, tri = half_edges(f)
        piece = dict(zip(map(tuple, edges.tolist()), label[tri].tolist()))
    current, added, closed, openings, narrow, widest = f, [], [], [], [], 0.0
    loops = [part for loop in (boundary_cycles(f) if len(f) else []) for part in simple_loops(loop)]
    for loop in sorted(loops, key=len):
        if len(loop) < 3 or len(loop) > MAX_LOOP_EDGES:
            openings.append(loop)
            continue
        rev = loop[::-1]  # a filling triangle runs against the loop's direction
        q = p[rev]
        length = np.linalg.norm(q[:, None] - q[None], axis=2)
        short = length <= max_bridge
        np.fill_diagonal(short, True)
        if not _triangulable(short):
            openings.append(loop)  # no triangulation with edges that short
            continue
        keys = np.minimum(rev[:, None], rev[None]) * n + np.maximum(rev[:, None], rev[None])
        # the mesh's triangle beside the polygon's edge rev[i] -> rev[i + 1] runs it the other way
        rim = np.array([beside[(int(b), int(a))] for a, b in zip(rev, np.roll(rev, -1))])
        if outlines and _is_outline(q, rim, piece_area[piece[(int(rev[1]), int(rev[0]))]]):
            openings.append(loop)  # the outline of a sheet (its filling would face away from it), not a hole in it
            continue
        tris, turn_deg = _bridge_triangulation(q, rim, ~short | np.isin(keys, list(known)).reshape(keys.shape))
        if tris is None or turn_deg > max_fold_deg:
            narrow.append(loop)
            continue
        new = rev[np.array(tris, np.int64)]
        trial = np.concatenate([current, new])
        among = np.zeros(len(trial), bool)
        among[len(current):] = True
        if len(overlapping_triangles(p, trial, among=among)):
            narrow.append(loop)
            continue
        current = trial
        added.append(new)
        closed.append(len(loop))
        known |= set(_edge_keys(new, n).tolist())
        chords = [length[t[0], t[2]] for t in tris if t[2] - t[0] not in (1, len(q) - 1)]
        widest = max([widest, *chords])
    return added, closed, openings, narrow, widest


def close_gaps(points, faces, max_bridge: float | None = None, max_fold_deg: float = MAX_FOLD_DEG,
               max_island_faces: int = MAX_ISLAND_FACES, max_rings: int = MAX_TRIM_RINGS) -> GapClosing:
    """Bridge the mesh's narrow open loops with triangles between their own vertices (see the module's rules).

    ``points`` (n, 3), ``faces`` (m, 3) consistently oriented; ``max_bridge``: the longest new
    edge (the mesh's unit; default :data:`MAX_BRIDGE_EDGES` median edges). First the pieces of at
    most ``max_island_faces`` triangles that share no edge with the rest (:func:`edge_islands`:
    flaps on a single vertex, which no closed surface has) are taken out; a loop that passes a
    vertex twice is bridged as the simple loops it pinches into (:func:`simple_loops`). Returns a
    :class:`GapClosing`.
    """
    p = np.asarray(points, float)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(f) and not np.isfinite(p[np.unique(f)]).all():
        raise ValueError("points: the triangles' vertices must be finite (a NaN or infinite coordinate)")
    if max_bridge is None:
        max_bridge = MAX_BRIDGE_EDGES * median_edge_length(p, f) if len(f) else 0.0
    if not np.isfinite(max_bridge) or max_bridge < 0:
        raise ValueError(f"max_bridge must be a finite length >= 0, not {max_bridge}")
    keep = ~edge_islands(f, max_island_faces)
    islands = int(np.sum(~keep))
    passes, protected = [], np.zeros(0, np.int64)
    for ring in range(max_rings + 1):
        # outlines are told from holes on the mesh as grown: a trim leaves fragments that would look like sheets
        added, closed, openings, narrow, widest = _bridge_loops(p, f[keep], max_bridge, max_fold_deg, ring == 0)
        passes.append((keep.copy(), added, closed, openings, narrow, widest))
        protected = np.union1d(protected, np.concatenate(openings or [np.zeros(0, np.int64)]))
        if not narrow or ring == max_rings:
            break
        # trim the ragged border of the narrow loops that would not close: the measured triangles on their vertices
        # (grazing slivers, tongues folded over the slit) go, and the wider, cleaner holes are tried again; the
        # triangles on an opening's border stay, lest a trimmed slit run into it
        near = np.any(np.isin(f, np.unique(np.concatenate(narrow))), axis=1)
        trimmed = keep & ~(near & ~np.any(np.isin(f, protected), axis=1))
        if np.sum(keep & ~trimmed) > MAX_TRIM_SHARE * len(f):
            break  # no trim takes more than a sliver of what was measured
        keep = trimmed
    # a trim is kept only where it paid: the pass that leaves the fewest loops unclosed, then the fewest edges open,
    # then the fewest measured triangles taken out (the untrimmed pass when trimming did not help)
    def cost(entry):
        kept, add, _, opened, failed, _ = entry
        faces_ = np.concatenate([f[kept], *add])
        return len(failed) + len(opened), len(boundary_edges(faces_)) if len(faces_) else 0, int(np.sum(~kept))

    keep, added, closed, openings, narrow, widest = min(passes, key=cost)
    left = [len(loop) for loop in openings + narrow]
    out = np.concatenate([f[keep], *added])
    bridged = np.zeros(len(out), bool)
    bridged[int(keep.sum()):] = True
    return GapClosing(out, bridged, keep, islands, tuple(sorted(closed, reverse=True)), tuple(sorted(left, reverse=True)),
                      float(max_bridge), widest)
