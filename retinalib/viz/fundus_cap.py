"""Fig. 9 views: a fundus image as a textured cap on the estimated globe (pyvista, off-screen or trame).

The cap's vertices come from :class:`~retinalib.curvature.texture.EstimatedView`: every pixel traced
through the *estimated* camera and lens onto the fitted sphere.
"""

from __future__ import annotations

import numpy as np

from retinalib import validation as check
from retinalib.curvature.texture import EstimatedView


def textured_cap(view: EstimatedView, image, center, radius, n_rings: int = 60, n_sectors: int = 180,
                 margin_px: float = 3.0):
    """Return a pyvista mesh of the sphere seen through ``view``'s aperture, textured by ``image``.

    A polar grid of ``n_rings`` x ``n_sectors`` pixels over the aperture (found by
    :func:`retinalib.curvature.imaging.aperture.find_aperture`, shrunk by ``margin_px`` so the dark rim is not mapped) is
    traced onto the sphere (``center``, ``radius``, in the reconstruction's unit). Texture
    coordinates are the grid pixels themselves, so each vertex shows the image where the
    estimated camera sees it. Grid pixels whose ray misses the sphere are dropped with
    their cells.
    """
    import pyvista as pv

    n_rings, n_sectors = check.positive_int(n_rings, "n_rings"), check.positive_int(n_sectors, "n_sectors")
    img = np.asarray(image)
    h, w = img.shape[:2]
    from retinalib.curvature.imaging.aperture import find_aperture

    aperture = find_aperture(img, "image")
    centre_px, r_px = np.asarray(aperture.center_px), 0.5 * aperture.diameter_px
    radii = np.linspace(0.0, max(r_px - margin_px, 1.0), n_rings + 1)[1:]
    theta = np.linspace(0.0, 2.0 * np.pi, n_sectors, endpoint=False)
    grid = centre_px + radii[:, None, None] * np.stack([np.cos(theta), np.sin(theta)], axis=-1)[None]
    outside = (grid < -0.5).any(axis=-1) | (grid[..., 0] > w - 0.5) | (grid[..., 1] > h - 0.5)
    grid[outside] = np.nan  # a cropped aperture: the frame, not the circle, bounds the cap there
    pixels = np.concatenate([centre_px[None], grid.reshape(-1, 2)])
    points = view.on_sphere(pixels, center, radius)
    faces = [[3, 0, 1 + s, 1 + (s + 1) % n_sectors] for s in range(n_sectors)]  # the central fan
    for ring in range(n_rings - 1):
        a, b = 1 + ring * n_sectors, 1 + (ring + 1) * n_sectors
        for s in range(n_sectors):
            t = (s + 1) % n_sectors
            faces += [[3, a + s, b + s, b + t], [3, a + s, b + t, a + t]]
    faces = np.asarray(faces)
    ok = np.isfinite(points).all(axis=1)
    faces = faces[ok[faces[:, 1:]].all(axis=1)]
    mesh = pv.PolyData(np.where(ok[:, None], points, 0.0), faces.ravel())
    # texture coordinates run over the pixels' edges: pixel centre x maps to (x + 0.5) / W
    mesh.active_texture_coordinates = np.stack([(pixels[:, 0] + 0.5) / w, 1.0 - (pixels[:, 1] + 0.5) / h], axis=1)
    return mesh.clean(point_merging=False).compute_normals(auto_orient_normals=False)


def globe_lines(center, radius, axis, n_meridians: int = 12, latitude_step_deg: float = 15.0):
    """Return pyvista lines on the hemisphere about ``axis``: half-meridians and circles of latitude.

    Drawn instead of a surface so that the globe (the posterior half, where the retina is)
    gives the cap its context without hiding it.
    """
    import pyvista as pv

    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    t = np.linspace(0.0, 2.0 * np.pi, 121)
    half = np.linspace(0.0, np.pi / 2.0, 31)
    lines = []
    for phi in np.arange(2 * n_meridians) * np.pi / n_meridians:  # from the pole to the equator
        d = np.cos(phi) * e1 + np.sin(phi) * e2
        lines.append(np.outer(np.cos(half), axis) + np.outer(np.sin(half), d))
    for lat in np.radians(np.arange(0.0, 90.0, latitude_step_deg)):
        lines.append(np.sin(lat) * axis + np.cos(lat) * (np.outer(np.cos(t), e1) + np.outer(np.sin(t), e2)))
    # 1 % outside the sphere: behind the cap as the camera inside the globe sees it, so the opaque cap hides them
    return pv.merge([pv.lines_from_points(np.asarray(center, float) + 1.01 * float(radius) * ln) for ln in lines])


def cap_plotter(mesh, image, center, radius, axis, points=None, window_size=(700, 560), azimuth_deg: float = 45.0,
                elevation_deg: float = 25.0, off_screen: bool | None = None):
    """Return a pyvista plotter showing a textured cap on its globe, lit, at an oblique angle.

    The estimated sphere (``center``, ``radius``) is drawn as circles of latitude and
    half-meridians (:func:`globe_lines`) so that the cap's curvature reads against it; the
    camera looks from the front of the globe (where the fundus camera is) along ``axis``
    (centre -> cap), turned ``azimuth_deg`` / ``elevation_deg`` off it. ``points`` (n, 3), if
    given, are drawn as small yellow spheres. ``plotter.show()`` in JupyterLab gives the
    interactive view (pyvista's trame backend); :func:`render_cap` takes the static picture.
    """
    import pyvista as pv

    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    center = np.asarray(center, float)
    plotter = pv.Plotter(off_screen=off_screen, window_size=tuple(window_size))
    plotter.set_background("white")
    plotter.add_mesh(globe_lines(center, radius, axis), color="grey", opacity=0.5, line_width=1.0)
    plotter.add_mesh(mesh, texture=pv.numpy_to_texture(np.ascontiguousarray(image)), smooth_shading=True,
                     ambient=0.3, diffuse=0.8, specular=0.15)
    if points is not None:
        plotter.add_points(np.asarray(points, float), color="yellow", point_size=5, render_points_as_spheres=True)
    up = np.cross(axis, [1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.cross(axis, [0.0, 1.0, 0.0])
    focus = center + 0.7 * radius * axis  # between the globe's centre and the cap: both in view
    plotter.camera_position = [tuple(focus - 3.2 * radius * axis), tuple(focus), tuple(up / np.linalg.norm(up))]
    plotter.camera.Azimuth(azimuth_deg)
    plotter.camera.Elevation(elevation_deg)
    plotter.camera.view_angle = 30.0
    plotter.reset_camera_clipping_range()
    return plotter


def render_cap(mesh, image, center, radius, axis, points=None, **view) -> np.ndarray:
    """Return an off-screen screenshot (H, W, 3) of :func:`cap_plotter`'s view (same arguments)."""
    plotter = cap_plotter(mesh, image, center, radius, axis, points, off_screen=True, **view)
    try:
        return plotter.screenshot(return_img=True)
    finally:
        plotter.close()
