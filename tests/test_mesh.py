"""Textured wire-frames (retinalib.dense.sequence.mesh, rendered by retinalib.viz.meshes): adaptive per segment, no
bridges, a faithful novel view."""

import numpy as np
import pytest

from retinalib.dense.sequence.mesh import TriangleMesh, mesh_ply, obj_files, segment_mesh
from retinalib.dense.sequence.surfaces import back_project, segment_by_normals
from retinalib.errors import InputError
from retinalib.io.mesh import read_ply
from retinalib.synthetic.house import HouseConfig, make_house_sequence
from retinalib.viz.meshes import render_mesh, to_polydata

CONFIG = HouseConfig(image_size_px=(320, 240), focal_px=400.0, n_frames=3)


@pytest.fixture(scope="module")
def house():
    seq = make_house_sequence(CONFIG)
    z = seq.depth_mm[0]
    labels = segment_by_normals(np.where(np.isfinite(z), z, np.inf), CONFIG.focal_px, CONFIG.principal_px)
    pts = back_project(np.where(np.isfinite(z), z, np.nan), CONFIG.focal_px, CONFIG.principal_px)
    mesh = segment_mesh(pts, labels, CONFIG.focal_px, CONFIG.principal_px, CONFIG.image_size_px)
    return seq, pts, labels, mesh


def _ncc(a, b, mask):
    a, b = a[mask] - a[mask].mean(), b[mask] - b[mask].mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_planar_segments_get_few_triangles_and_keep_their_shape(house):
    seq, pts, labels, mesh = house
    full = segment_mesh(pts, labels, CONFIG.focal_px, CONFIG.principal_px, CONFIG.image_size_px,
                        planar_reduction=0.0, curved_reduction=0.0)
    assert mesh.n_cells < 0.1 * full.n_cells  # measured: 79,914 -> 3,992 triangles on the planar house
    deviation = np.abs(to_polydata(full).compute_implicit_distance(to_polydata(mesh))["implicit_distance"])
    assert deviation.max() < 0.01  # mm (measured 1e-4)


def test_no_triangle_bridges_a_depth_jump(house):
    _, pts, labels, mesh = house
    full = segment_mesh(pts, labels, CONFIG.focal_px, CONFIG.principal_px, CONFIG.image_size_px,
                        planar_reduction=0.0, curved_reduction=0.0)
    z = full.points[:, 2][full.faces]
    assert np.all(z.max(axis=1) <= 1.02 * z.min(axis=1))  # grid cells: no jump across a triangle
    for m in (full, mesh):  # decimated too: one segment per triangle
        seg = m.segment[m.faces]
        assert np.all(seg == seg[:, :1])


def test_textured_mesh_predicts_another_view(house):
    """Rendered from frame 3's true pose, frame 1's textured model looks like frame 3's own image."""
    seq, _, _, mesh = house
    texture = np.round(255 * seq.left[0]).astype(np.uint8)
    same = render_mesh(mesh, texture, np.eye(3), np.zeros(3), CONFIG.focal_px, CONFIG.image_size_px).mean(axis=2)
    assert _ncc(same, 255 * seq.left[0], (same > 0) & (seq.left[0] > 0)) > 0.9  # measured 0.97
    r, t = seq.relative_motion(0, 2)
    novel = render_mesh(mesh, texture, r, t, CONFIG.focal_px, CONFIG.image_size_px).mean(axis=2)
    mask = (novel > 0) & (seq.left[2] > 0)
    assert mask.mean() > 0.3 and _ncc(novel, 255 * seq.left[2], mask) > 0.8  # measured 0.89


def test_obj_and_ply_exports(house):
    seq, _, _, mesh = house
    files = obj_files(mesh, np.round(255 * seq.left[0]).astype(np.uint8), "house")
    obj = files["house.obj"].splitlines()
    assert sum(line.startswith("v ") for line in obj) == mesh.n_points
    assert sum(line.startswith("vt ") for line in obj) == mesh.n_points
    assert sum(line.startswith("f ") for line in obj) == mesh.n_cells
    assert "map_Kd house_texture.png" in files["house.mtl"] and files["house_texture.png"][:4] == b"\x89PNG"
    uv = mesh.texture_uv
    assert uv.min() >= -1e-6 and uv.max() <= 1 + 1e-6  # float32 vertices
    assert mesh_ply(mesh)[:3] == b"ply"


def test_nothing_to_triangulate_is_an_error():
    with pytest.raises(InputError, match="nothing to triangulate"):
        segment_mesh(np.full((5, 5, 3), np.nan), np.zeros((5, 5), int), 100.0, (2.0, 2.0), (5, 5))
    with pytest.raises(InputError, match="must match"):
        segment_mesh(np.ones((5, 5, 3)), np.zeros((4, 5), int), 100.0, (2.0, 2.0), (5, 5))


def test_ply_reads_back(house, tmp_path):
    import pyvista as pv

    _, _, _, mesh = house
    path = tmp_path / "m.ply"
    path.write_bytes(mesh_ply(mesh, ["frame: test frame"]))
    back = pv.read(path)  # VTK reads the project's PLY
    assert back.n_points == mesh.n_points and back.n_cells == mesh.n_cells
    assert np.allclose(back.points, mesh.points, atol=1e-3)
    ours = read_ply(path)
    assert ours.comment("frame") == "test frame" and np.array_equal(ours.faces, mesh.faces)


def test_wire_frame_is_plain_arrays_and_its_polydata_matches(house):
    """The dense core returns arrays (no pyvista object); the viz conversion keeps points, triangles, texture, segment."""
    _, _, _, mesh = house
    assert isinstance(mesh, TriangleMesh) and mesh.faces.shape == (mesh.n_cells, 3)
    assert mesh.texture_uv.shape == (mesh.n_points, 2) and mesh.segment.shape == (mesh.n_points,)
    poly = to_polydata(mesh)
    assert np.array_equal(poly.points, mesh.points) and poly.points.dtype == mesh.points.dtype
    assert np.array_equal(np.asarray(poly.faces).reshape(-1, 4)[:, 1:], mesh.faces)
    assert np.array_equal(poly.active_texture_coordinates, mesh.texture_uv)
    assert np.array_equal(poly.point_data["segment"], mesh.segment)
