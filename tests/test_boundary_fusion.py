"""Koch 1995 §4.3: the wire-frame grown at its open boundaries, closed by views all round (retinalib.dense.sequence.boundary).

The acceptance runs the house turntable through a full turn (25 frames, 15 degrees apart, 320 x 240 px) with the
true poses, so that it tests the growing and stitching, not the tracking. Each frame's depth is the true depth with
the first-order stereo error of eq. 6 (0.1 px of disparity), and the turntable (ground) is left out by the
renderer's face ids: the object to close is the house. Its bottom stands on the turntable and is never seen, so
the model keeps one legitimate open boundary, the bottom rim.
"""


import numpy as np
import pytest

from retinalib.dense.options import StereoOptions
from retinalib.dense.sequence import boundary, mesh_checks
from retinalib.dense.sequence.fusion import FusedModel, back_project, init_model
from retinalib.dense.sequence.pipeline import RectifiedRig, fuse_sequence, model_mesh
from retinalib.dense.sequence.stitching import covered_pixels, render_depth
from retinalib.errors import InputError
from retinalib.synthetic.house import HouseConfig, make_house_sequence

CONFIG = HouseConfig(image_size_px=(320, 240), focal_px=400.0, n_frames=25, step_deg=15.0, supersample=1)
QUARTERS = (6, 12, 18, 24)  # frames after 90, 180, 270 and 360 degrees
#: A boundary vertex this close to the house's bottom (object y = +150 mm) belongs to the bottom rim.
RIM_MM = 15.0


def _measured(seq, k, rng):
    """The true depth without the turntable, with eq. 6's error (sigma_Z = Z^2 sigma_d / (f b), 0.1 px)."""
    z = seq.depth_mm[k].copy()
    ground = [i for i, f in enumerate(seq.faces) if f.name == "ground"][0]
    z[seq.face_index[k] == ground] = np.inf
    sigma = np.where(np.isfinite(z), z**2 * 0.1 / (CONFIG.focal_px * CONFIG.baseline_mm), np.nan)
    return np.where(np.isfinite(z), z + rng.normal(size=z.shape) * np.nan_to_num(sigma), np.inf), sigma


def _house_triangles(seq):
    """The true surface (walls and roofs, no bottom, no turntable) in frame 0's camera, fan-triangulated."""
    tris = [[f.vertices[0], f.vertices[i], f.vertices[i + 1]] for f in seq.faces if f.name != "ground"
            for i in range(1, len(f.vertices) - 1)]
    return np.array(tris) @ seq.rotations[0].T + seq.translations_mm[0]


@pytest.fixture(scope="module")
def allround():
    seq = make_house_sequence(CONFIG, right=False)
    rng = np.random.default_rng(7)
    depths = [_measured(seq, k, rng) for k in range(CONFIG.n_frames)]
    rig = RectifiedRig(CONFIG.focal_px, CONFIG.principal_px, CONFIG.baseline_mm)
    poses = [seq.relative_motion(0, k) for k in range(CONFIG.n_frames)]
    images = [np.round(255 * left).astype(np.uint8) for left in seq.left]
    rows = {}

    def record(k, result):
        if k not in (1, *QUARTERS):
            return
        mesh = result.mesh
        obj_y = ((mesh.points - seq.translations_mm[0]) @ seq.rotations[0])[:, 1]
        edges = mesh_checks.boundary_edges(mesh.faces)
        rim = np.all(obj_y[edges] > CONFIG.house_size_mm[1] / 2 - RIM_MM, axis=1)
        summary = mesh_checks.boundary_summary(mesh.faces)
        rows[k] = {"triangles": len(mesh.faces), "boundary_edges": summary.boundary_edges,
                   "boundary_loops": summary.boundary_loops, "open_above_rim": int(np.sum(~rim))}

    result = fuse_sequence(images, images, rig, StereoOptions.improved(), poses=poses, depths=depths,
                           check_pairs=False, boundary_fusion=True, progress=record)
    return seq, result, rows


@pytest.mark.slow
def test_allround_model_covers_the_house(allround):
    """Walls and roofs (no bottom, no turntable) within 5.2 mm (0.4 % of the 1.3 m distance) of the mesh, and back."""
    seq, result, _ = allround
    mesh = model_mesh(result)
    assert result.reliable and all(row["fused_into_model"] for row in result.log[1:])
    cover = mesh_checks.surface_coverage(mesh.points, mesh.faces, _house_triangles(seq), 0.004 * CONFIG.distance_mm,
                                         np.random.default_rng(0))
    # measured: 0.9999 of the house within 5.2 mm of the mesh, 1.0 of the mesh within 5.2 mm of the house
    assert cover.reference_covered >= 0.95 and cover.mesh_on_reference >= 0.95


@pytest.mark.slow
def test_allround_mesh_is_a_manifold_without_overlaps(allround):
    _, result, _ = allround
    mesh = model_mesh(result)
    edges = mesh_checks.boundary_summary(mesh.faces)
    assert edges.manifold and edges.nonmanifold_edges == 0 and edges.inconsistent_edges == 0
    assert len(mesh_checks.overlapping_triangles(mesh.points, mesh.faces, layer=0.0)) == 0  # no two cross
    assert len(mesh_checks.overlapping_triangles(mesh.points, mesh.faces)) == 0  # nor lie over each other
    # folds (a triangle turned over onto its neighbour, > 120 degrees): measured 2 of some 27,600 edges
    assert mesh_checks.folded_edges(mesh.points, mesh.faces) <= 1e-3 * edges.n_edges


@pytest.mark.slow
def test_open_boundary_falls_as_the_views_go_round(allround):
    """Each quarter turn leaves less open boundary; what stays above the never-seen bottom is less than one view's.

    Measured (edges; above the rim / all): 213 / 267 after 90 degrees, 150 / 213 after 180, 120 / 188 after 270,
    113 / 178 after 360; the first view alone leaves 152 / 204. The number of loops does not fall (10, 11, 27, 26):
    zipping a slit part of the way splits it into several short loops (at the ridge and the house's corners).
    """
    seq, result, rows = allround
    above = [rows[k]["open_above_rim"] for k in QUARTERS]
    total = [rows[k]["boundary_edges"] for k in QUARTERS]
    assert above[0] > above[1] > above[2] >= above[3] and total[0] > total[1] > total[2] >= total[3]
    assert above[3] < rows[1]["open_above_rim"]
    # the bottom rim is the largest loop left: it runs all round the house
    mesh = result.mesh
    rim = max(mesh_checks.boundary_cycles(mesh.faces), key=len)
    obj = (mesh.points[rim] - seq.translations_mm[0]) @ seq.rotations[0]
    assert np.all(obj[:, 1] > CONFIG.house_size_mm[1] / 2 - RIM_MM)
    assert np.ptp(obj[:, 0]) > 0.9 * CONFIG.house_size_mm[0] and np.ptp(obj[:, 2]) > 0.9 * CONFIG.house_size_mm[2]


def _plane(depth_mm=1000.0, size=(64, 48), focal=200.0):
    w, h = size
    return np.full((h, w), depth_mm), np.full((h, w), 1.0), focal, ((w - 1) / 2.0, (h - 1) / 2.0)


def test_two_patches_sharing_a_border_are_zipped_without_overlap():
    """A plane's left half meshed from one view, then the whole plane seen: the right half is added and zipped on."""
    z, s, f, c = _plane()
    left = np.where(np.arange(z.shape[1])[None, :] < 30, z, np.nan)
    model = init_model(left, np.where(np.isfinite(left), s, np.nan), f, c, step=2)
    pixels = back_project(left, f, c, 2)[1]
    mesh = boundary.start_mesh(model, pixels, left, s, f, c)
    first = mesh_checks.boundary_summary(mesh.faces)
    assert first.boundary_loops == 1 and first.manifold
    step = boundary.grow_mesh(mesh, np.eye(3), np.zeros(3), z, s, f, c, frame=1)
    grown = step.mesh
    summary = mesh_checks.boundary_summary(grown.faces)
    assert step.new_faces > 0 and step.stitched_faces > 0
    assert summary.manifold and summary.boundary_loops == 1  # one outer rim: the seam is closed
    assert len(mesh_checks.overlapping_triangles(grown.points, grown.faces)) == 0
    # every boundary vertex lies on the grid's outer border (x 0..62, y 0..46 px), none along the old seam (x 28-30)
    u = grown.points[:, 0] / grown.points[:, 2] * f + c[0]
    v = grown.points[:, 1] / grown.points[:, 2] * f + c[1]
    rim = np.unique(mesh_checks.boundary_edges(grown.faces))
    on_border = (u[rim] < 0.5) | (u[rim] > 61.5) | (v[rim] < 0.5) | (v[rim] > 45.5)
    assert on_border.all()
    # the triangles cover the whole grid: area of the plane from x = 0 to 62 px and y = 0 to 46 px
    p = grown.points[grown.faces]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    assert area == pytest.approx(62 * 46 * (1000.0 / f) ** 2, rel=0.01)


def test_a_patch_beyond_a_depth_jump_is_not_bridged():
    """A nearer plane beside the mesh's plane gets its own patch, joined to nothing across the jump."""
    z, s, f, c = _plane()
    z[:, 32:] = 800.0  # the right half 20 % nearer
    left = np.where(np.arange(z.shape[1])[None, :] < 32, z, np.nan)
    model = init_model(left, np.where(np.isfinite(left), s, np.nan), f, c, step=2)
    mesh = boundary.start_mesh(model, back_project(left, f, c, 2)[1], left, s, f, c)
    grown = boundary.grow_mesh(mesh, np.eye(3), np.zeros(3), z, s, f, c, frame=1).mesh
    depth = grown.points[grown.faces][..., 2]
    assert np.all(depth.max(axis=1) - depth.min(axis=1) < 1.0)  # every triangle on one plane or the other
    assert mesh_checks.boundary_summary(grown.faces).boundary_loops == 2


def test_zbuffer_draws_the_nearest_facing_triangle_with_perspective_depth():
    f, c, shape = 100.0, (31.5, 23.5), (48, 64)
    # a square slanted in depth (z = 1000 + x), facing the camera, and a smaller one nearer in front of it
    xs = np.array([-200.0, 200.0, 200.0, -200.0])
    square = np.stack([xs, np.array([-150.0, -150.0, 150.0, 150.0]), 1000.0 + xs], axis=1)
    near = np.array([[-50.0, -50.0, 500.0], [50.0, -50.0, 500.0], [50.0, 50.0, 500.0], [-50.0, 50.0, 500.0]])
    points = np.concatenate([square, near])
    faces = np.array([[0, 2, 1], [0, 3, 2], [4, 6, 5], [4, 7, 6]])  # counter-clockwise seen from the camera
    depth, which = render_depth(points, faces, np.eye(3), np.zeros(3), f, c, shape)
    yy, xx = np.mgrid[0:48, 0:64].astype(float)
    # the slanted plane z = 1000 + X along each ray: Z = 1000 / (1 - (x - cx) / f)
    truth = 1000.0 / (1.0 - (xx - c[0]) / f)
    on_square = (which == 0) | (which == 1)
    assert on_square.sum() > 500 and np.allclose(depth[on_square], truth[on_square], rtol=1e-9)
    inner = (np.abs(xx - c[0]) < 9.5) & (np.abs(yy - c[1]) < 9.5)  # the near square: +-50 mm at 500 mm
    assert np.all(np.isin(which[inner], (2, 3))) and np.allclose(depth[inner], 500.0)
    assert np.all(np.isinf(depth[which < 0]))
    # turned away (reversed order), nothing is drawn
    assert np.all(render_depth(points, faces[:, ::-1], np.eye(3), np.zeros(3), f, c, shape)[1] < 0)
    # coverage: the mesh covers where it lies at or in front of the measurement, not where the surface is nearer
    measured = np.where(inner, 400.0, depth)
    covered = covered_pixels(depth, measured)
    assert covered[on_square & ~inner].all() and not covered[inner].any()


def test_mesh_checks_find_what_they_look_for():
    tet = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    closed = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    whole = mesh_checks.boundary_summary(closed)
    assert whole.closed and whole.boundary_loops == 0
    opened = mesh_checks.boundary_summary(closed[1:])
    assert opened.boundary_edges == 3 and opened.boundary_loops == 1 and opened.manifold
    flipped = closed.copy()
    flipped[0] = flipped[0][::-1]
    assert mesh_checks.boundary_summary(flipped).inconsistent_edges == 3
    # two crossing triangles (no shared vertex), and two parallel ones 0.1 apart, one over the other
    a = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0]])
    crossing = np.concatenate([a, [[0.5, 0.5, -1], [0.5, 0.5, 1], [3, 3, 0.2]]])
    assert len(mesh_checks.overlapping_triangles(crossing, [[0, 1, 2], [3, 4, 5]], layer=0.0)) == 1
    layered = np.concatenate([a, a + [0.1, 0.1, 0.1]])
    assert len(mesh_checks.overlapping_triangles(layered, [[0, 1, 2], [3, 4, 5]], layer=0.0)) == 0
    assert len(mesh_checks.overlapping_triangles(layered, [[0, 1, 2], [3, 4, 5]], layer=0.2)) == 1
    apart = np.concatenate([a, a + [5.0, 0, 0]])
    assert len(mesh_checks.overlapping_triangles(apart, [[0, 1, 2], [3, 4, 5]], layer=0.2)) == 0
    # a fold: the second triangle turned over onto the first across their shared edge
    fold = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.5, 0.9, 0.01], [0.5, -0.9, 0.01]])
    assert mesh_checks.folded_edges(fold, [[0, 1, 2], [1, 0, 4]]) == 0  # the neighbour on the other side
    assert mesh_checks.folded_edges(fold, [[0, 1, 2], [1, 0, 3]]) == 1  # the neighbour turned over onto it
    # coverage: the reference itself, and the reference moved by twice the tolerance
    rng = np.random.default_rng(1)
    cover = mesh_checks.surface_coverage(tet, closed, tet[closed], 0.01, rng, n_samples=2000)
    assert cover.reference_covered == 1.0 and cover.mesh_on_reference == 1.0
    moved = mesh_checks.surface_coverage(tet + 0.02 * np.array([1.0, 1.0, 1.0]) / np.sqrt(3), closed[:1],
                                         tet[closed][1:2], 0.01, rng, n_samples=2000)
    assert moved.reference_covered < 0.5


def test_default_fusion_has_no_grown_mesh():
    seq = make_house_sequence(HouseConfig(image_size_px=(160, 120), focal_px=200.0, n_frames=2), right=False)
    rig = RectifiedRig(200.0, seq.config.principal_px, seq.config.baseline_mm)
    depths = [(np.where(np.isfinite(d), d, np.inf), np.where(np.isfinite(d), 1.0, np.nan)) for d in seq.depth_mm]
    images = [np.round(255 * left).astype(np.uint8) for left in seq.left]
    poses = [seq.relative_motion(0, k) for k in range(2)]
    result = fuse_sequence(images, images, rig, StereoOptions.improved(), poses=poses, depths=depths,
                           check_pairs=False)
    assert result.mesh is None and "mesh_triangles" not in result.log[1]
    with pytest.raises(InputError, match="without boundary_fusion"):
        model_mesh(result)
    grown = fuse_sequence(images, images, rig, StereoOptions.improved(), poses=poses, depths=depths,
                          check_pairs=False, boundary_fusion=True)
    mesh = model_mesh(grown)
    # the log's counts are the frame's growth; the gap closing after the last frame adds and trims its own
    closing = grown.gap_closing
    assert mesh.n_cells == grown.log[1]["mesh_triangles"] + closing.bridged_triangles - closing.removed_triangles
    assert set(np.unique(mesh.segment)) <= {0, 1}


def test_fusion_is_held_where_it_would_fold_the_mesh():
    """A vertex moved through its neighbour's triangle is left where it was."""
    pts = np.array([[0.0, 0, 1000], [10, 0, 1000], [0, 10, 1000], [10, 10, 1000]])
    faces = np.array([[0, 2, 1], [1, 2, 3]])
    before = FusedModel(pts, np.ones(4), np.ones(4, int))
    moved = pts.copy()
    moved[3] = [-2.0, -2.0, 1000.0]  # vertex 3 dragged across the shared edge: triangle 1 turns over
    from retinalib.dense.sequence.fusion import FusionStep

    step = FusionStep(FusedModel(moved, np.ones(4), np.ones(4, int)), np.full(4, "fused"), np.zeros(4))
    guarded, held = boundary.guard_fusion(step, before, faces)
    assert held == 1 and np.allclose(guarded.model.points, pts) and guarded.flags[3] == "held"



def test_a_patch_of_old_vertices_only_is_grown_without_error():
    """Found by notebook 06: with seed 0's depth noise, frame 1's new pixels all lie on boundary vertices, so
    its patch is stitched from old vertices alone and the renumbering of new ones must not index an empty
    table (it raised IndexError)."""
    import numpy as np

    from retinalib.dense.options import StereoOptions
    from retinalib.dense.sequence.pipeline import RectifiedRig, fuse_sequence
    from retinalib.synthetic.house import HouseConfig, make_house_sequence

    cfg = HouseConfig(image_size_px=(320, 240), focal_px=400.0, n_frames=2, step_deg=15.0, supersample=1, seed=0)
    seq = make_house_sequence(cfg, right=False)
    ground = next(i for i, f in enumerate(seq.faces) if f.name == "ground")
    rng = np.random.default_rng(0)
    depths = []
    for k in range(cfg.n_frames):
        z = np.where(seq.face_index[k] == ground, np.inf, seq.depth_mm[k])
        sigma = np.where(np.isfinite(z), z**2 * 0.1 / (cfg.focal_px * cfg.baseline_mm), np.nan)
        depths.append((np.where(np.isfinite(z), z + rng.normal(size=z.shape) * np.nan_to_num(sigma), np.inf), sigma))
    images = [np.round(255 * im).astype(np.uint8) for im in seq.left]
    result = fuse_sequence(images, images, RectifiedRig(cfg.focal_px, cfg.principal_px, cfg.baseline_mm),
                           StereoOptions.improved(), poses=[seq.relative_motion(0, k) for k in range(2)], depths=depths,
                           check_pairs=False, boundary_fusion=True)
    faces = np.asarray(result.mesh.faces)
    assert len(faces) and faces.min() >= 0 and faces.max() < len(result.mesh.points)


def _small_house(n_frames=3, step_deg=15.0):
    """A 160 x 120 house sequence (known poses, exact depth, sigma 1 mm; the turntable left out): images, rig, poses,
    depths as fuse_sequence takes them."""
    cfg = HouseConfig(image_size_px=(160, 120), focal_px=200.0, n_frames=n_frames, step_deg=step_deg, supersample=1)
    seq = make_house_sequence(cfg, right=False)
    ground = next(i for i, f in enumerate(seq.faces) if f.name == "ground")
    depths = []
    for k in range(n_frames):
        z = np.where(seq.face_index[k] == ground, np.inf, seq.depth_mm[k])
        depths.append((z, np.where(np.isfinite(z), 1.0, np.nan)))
    images = [np.round(255 * im).astype(np.uint8) for im in seq.left]
    rig = RectifiedRig(cfg.focal_px, cfg.principal_px, cfg.baseline_mm)
    return images, rig, [seq.relative_motion(0, k) for k in range(n_frames)], depths


@pytest.mark.parametrize("sigma0", ["zeros", "odd columns"])
def test_a_first_frame_without_vertices_is_refused(sigma0):
    """Found by the hostile-input sweep: frame 0's sigma all zero (finite, so its depth density looked full), or
    its depth only on the odd columns the 2 px grid skips, left an empty model, and the next frame's fusion failed
    inside cv2.remap. It is an input error naming frame 0."""
    images, rig, poses, depths = _small_house(2)
    z, s = depths[0]
    s = np.zeros_like(s) if sigma0 == "zeros" else np.where(np.arange(s.shape[1])[None] % 2 == 1, s, np.nan)
    depths[0] = (z, s)
    with pytest.raises(InputError, match="frame 0: no pixel of the 2 px grid"):
        fuse_sequence(images, images, rig, StereoOptions.improved(), poses=poses, depths=depths, check_pairs=False,
                      boundary_fusion=True)


def test_given_depths_of_another_size_or_number_are_refused():
    """Found by the hostile-input sweep: a frame's depth map one row short was fused silently (every frame accepted),
    and a list of fewer depth maps than frames raised IndexError at its end."""
    images, rig, poses, depths = _small_house(3)
    short = list(depths)
    short[2] = (depths[2][0][:-1], depths[2][1][:-1])
    with pytest.raises(InputError, match=r"frame 2: depth \(119, 160\) and sigma \(119, 160\) must both have the "
                                         r"images' size \(120, 160\)"):
        fuse_sequence(images, images, rig, StereoOptions.improved(), poses=poses, depths=short, check_pairs=False,
                      boundary_fusion=True)
    with pytest.raises(InputError, match="2 depth maps for 3 frames"):
        fuse_sequence(images, images, rig, StereoOptions.improved(), poses=poses, depths=depths[:2],
                      check_pairs=False, boundary_fusion=True)


@pytest.mark.parametrize("rotation, translation", [(np.eye(3), [np.nan, 0.0, 0.0]), (np.eye(3), [np.inf, 0.0, 0.0]),
                                                   (2.0 * np.eye(3), [0.0, 0.0, 0.0]), (np.eye(2), [0.0, 0.0, 0.0])])
def test_growing_with_a_pose_that_is_no_finite_rotation_is_refused(rotation, translation):
    """Found by the hostile-input sweep: grow_mesh with a NaN or inf translation raised ValueError (an empty
    reduction in the overlap test), a 2 x 2 matrix a matmul ValueError, and 2 I grew a patch scaled by half."""
    z, s, f, c = _plane()
    left = np.where(np.arange(z.shape[1])[None, :] < 30, z, np.nan)
    model = init_model(left, np.where(np.isfinite(left), s, np.nan), f, c, step=2)
    mesh = boundary.start_mesh(model, back_project(left, f, c, 2)[1], left, s, f, c)
    for grow in (boundary.grow_mesh, boundary.fuse_and_grow):
        with pytest.raises(InputError, match="frame 3: the pose must be a 3 x 3 rotation"):
            grow(mesh, rotation, np.array(translation), z, s, f, c, frame=3)


def test_fuse_and_grow_starts_from_an_empty_mesh():
    """Found by the hostile-input sweep: grow_mesh grows a mesh from no vertices, but fuse_and_grow failed first in
    the fusion's cv2.remap of no points."""
    z, s, f, c = _plane()
    empty = np.full_like(z, np.nan)
    model = init_model(empty, s, f, c, step=2)
    mesh = boundary.start_mesh(model, np.zeros((0, 2)), empty, s, f, c)
    grown = boundary.fuse_and_grow(mesh, np.eye(3), np.zeros(3), z, s, f, c, frame=1).mesh
    assert len(grown.faces) > 0 and mesh_checks.boundary_summary(grown.faces).manifold


def test_a_first_frame_without_triangles_is_refused():
    """Found by the hostile-input sweep: frame 0's depth on isolated pixels 8 px apart gives vertices but no
    triangle; every later frame then failed the overlap check against the empty mesh ("its pose puts only 0 model
    vertices in its view"), a misleading verdict, and the model never grew. It is an input error naming frame 0."""
    images = [np.random.default_rng(0).integers(0, 255, (120, 160)).astype(np.uint8)] * 2
    z, s = np.full((120, 160), 1000.0), np.full((120, 160), 1.0)
    keep = np.zeros(z.shape, bool)
    keep[::8, ::8] = True
    depths = [(np.where(keep, z, np.inf), np.where(keep, s, np.nan)), (z, s)]
    poses = [(np.eye(3), np.zeros(3)), (np.eye(3), np.array([20.0, 0.0, 0.0]))]
    with pytest.raises(InputError, match="frame 0: its 300 depth pixels on the 2 px grid make no triangle"):
        fuse_sequence(images, images, RectifiedRig(200.0, (79.5, 59.5), 230.0), StereoOptions.improved(),
                      poses=poses, depths=depths, check_pairs=False, boundary_fusion=True)


def test_a_sigma_of_zero_is_no_measurement_and_a_negative_one_is_refused():
    """Found by the hostile-input sweep: a frame whose sigma map is all 0 was fused as exact (gain 1), leaving
    thousands of vertices with variance 0 (a stated sigma of 0 in model.ply) while the mesh's growth read the same
    pixels as unmeasured; a negative sigma was fused by its square."""
    images, rig, poses, depths = _small_house(3)
    depths[1] = (depths[1][0], np.where(np.isfinite(depths[1][1]), 0.0, np.nan))
    result = fuse_sequence(images, images, rig, StereoOptions.improved(), poses=poses, depths=depths,
                           check_pairs=False, boundary_fusion=True)
    assert result.log[1]["fused"] == 0 and np.all(result.model.variance > 0) and np.all(result.sigma > 0)
    depths[1] = (depths[1][0], np.where(np.isfinite(depths[1][0]), -1.0, np.nan))
    with pytest.raises(InputError, match="frame 1: [0-9]+ pixels of its sigma are negative"):
        fuse_sequence(images, images, rig, StereoOptions.improved(), poses=poses, depths=depths, check_pairs=False,
                      boundary_fusion=True)


def test_a_frame_with_the_object_out_of_view_is_left_out_quietly():
    """Found by the hostile-input sweep: a frame without any depth (the object out of view: all inf, or all NaN)
    warned "Mean of empty slice" from the fusion's depth sampling (an error under pytest's filter); it is left out
    and the next frame is fused."""
    images, rig, poses, depths = _small_house(3)
    for empty in (np.inf, np.nan):
        depths[1] = (np.full_like(depths[1][0], empty), depths[1][1])
        result = fuse_sequence(images, images, rig, StereoOptions.improved(), poses=poses, depths=depths,
                               check_pairs=False, boundary_fusion=True)
        assert not result.log[1]["fused_into_model"] and result.log[2]["fused_into_model"]
        assert mesh_checks.boundary_summary(result.mesh.faces).manifold


@pytest.mark.slow
def test_allround_model_is_closed_but_for_the_bottom_it_never_saw(allround):
    """Koch §4.3's closed model: after the full turn and the gap closing, every open edge lies at the bottom rim.

    Without the closing 26 loops stay open, 113 of their edges more than 15 mm above the bottom (slits along the
    ridge and at two corners, tongues over them). With it (measured, seed 7 of the depth noise): 12 loops bridged
    (173 triangles), 333 triangles trimmed off their ragged borders and 19 of flaps; left open the bottom rim (54
    edges) and two short loops on it, all within 23 mm of the bottom (3 edges more than 15 mm above it).
    """
    seq, result, _ = allround
    closing = result.gap_closing
    mesh = model_mesh(result)
    obj_y = ((mesh.points - seq.translations_mm[0]) @ seq.rotations[0])[:, 1]
    edges = mesh_checks.boundary_edges(mesh.faces)
    bottom = CONFIG.house_size_mm[1] / 2
    assert np.all(obj_y[edges] > bottom - 2 * RIM_MM)
    assert np.sum(np.any(obj_y[edges] <= bottom - RIM_MM, axis=1)) <= 5
    summary = mesh_checks.boundary_summary(mesh.faces)
    assert summary.manifold and summary.inconsistent_edges == 0
    assert len(mesh_checks.overlapping_triangles(mesh.points, mesh.faces)) == 0
    # the bridged triangles are few and lie on the house like the measured ones
    bridged = np.asarray(result.mesh.face_frame) == -1
    assert closing.bridged_triangles == bridged.sum() and 0 < bridged.mean() < 0.02
