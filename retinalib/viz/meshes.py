"""pyvista views of the dense system's wire-frames: a :class:`~retinalib.dense.sequence.mesh.TriangleMesh` as a
``pyvista.PolyData`` (for plotting, VTK filters, files VTK writes) and its off-screen rendering from a pose.
"""

from __future__ import annotations

import numpy as np

from retinalib.dense.sequence.mesh import TriangleMesh


def to_polydata(mesh: TriangleMesh):
    """Return ``mesh`` as a ``pyvista.PolyData``: its points (dtype kept), triangles, texture coordinates
    (``active_texture_coordinates``) and point data ``segment``."""
    import pyvista as pv

    faces = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    poly = pv.PolyData(np.asarray(mesh.points), np.concatenate([np.full((len(faces), 1), 3), faces], axis=1).ravel())
    if mesh.texture_uv is not None:
        poly.active_texture_coordinates = np.asarray(mesh.texture_uv)
    if mesh.segment is not None:
        poly.point_data["segment"] = np.asarray(mesh.segment)
    return poly


def render_mesh(mesh, texture_image, rotation, translation, focal_px: float, image_size, background="black"):
    """Render the textured mesh (a :class:`TriangleMesh` or a pyvista mesh) off-screen as a pinhole camera with pose
    ``X_cam = R X + t`` would see it.

    The principal point is taken at the image centre (the rectified views of this project);
    returns the RGB screenshot (H, W, 3). Used for novel views and to check a model against
    an image it was not built from.
    """
    import pyvista as pv

    if isinstance(mesh, TriangleMesh):
        mesh = to_polydata(mesh)
    w, h = image_size
    rot, t = np.asarray(rotation, float), np.asarray(translation, float)
    centre = -rot.T @ t  # the camera centre in the mesh's frame
    forward, down = rot[2], rot[1]  # camera z and y axes in the mesh's frame
    tex = np.asarray(texture_image)
    tex = np.repeat(tex[..., None], 3, axis=2) if tex.ndim == 2 else tex
    plotter = pv.Plotter(off_screen=True, window_size=(int(w), int(h)))
    try:
        plotter.set_background(background)
        plotter.add_mesh(mesh, texture=pv.numpy_to_texture(np.ascontiguousarray(tex)), lighting=False)
        depth = np.asarray(mesh.points, float) @ rot[2] + t[2]  # the mesh's depths in this camera: its scale
        front = depth[depth > 0]
        near, far = (float(front.min()), float(front.max())) if front.size else (1.0, 2.0)
        plotter.camera.position = tuple(centre)
        plotter.camera.focal_point = tuple(centre + float(np.median(front) if front.size else 1.0) * forward)
        plotter.camera.up = tuple(-down)
        plotter.camera.view_angle = float(np.degrees(2.0 * np.arctan(h / 2.0 / focal_px)))
        plotter.camera.clipping_range = (0.5 * near, 2.0 * far)  # relative: a scene in metres renders as in mm
        return plotter.screenshot(return_img=True)
    finally:
        plotter.close()
