"""Fig. 9 geometry: a fundus view traced onto the estimated sphere, from the estimate alone.

Everything here uses the *estimated* camera of a perspective reconstruction (rotation,
projection centre, focal length and the estimated lens distortion), never a renderer's
truth: a pixel ``x`` of view ``i`` is undistorted with the estimated ``k`` (eq. 13-14,
inverted), turned into the ray ``C_i + t R_i^T [u, v, 1]^T`` and intersected with the
fitted sphere. The retina is seen from inside the globe, so the far intersection is the
one on the retina. The mesh is a polar grid over the view's circular aperture, so its
border is the aperture's circle rather than a staircase of projected vertices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinalib import validation as check
from retinalib.errors import InputError
from retinalib.sfm.distortion import undistort_pixels


def angle_deg(a, b, center) -> float:
    """Return the angle (degrees) at ``center`` between the points ``a`` and ``b``.

    The fovea-optic-disc angle of table III is this angle with the sphere's centre.

    >>> round(angle_deg([1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 0.0]), 6)
    90.0
    """
    u = np.asarray(a, float) - np.asarray(center, float)
    v = np.asarray(b, float) - np.asarray(center, float)
    cos = u @ v / (np.linalg.norm(u) * np.linalg.norm(v))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def ray_sphere_hits(origins, directions, center, radius) -> tuple[np.ndarray, np.ndarray]:
    """Return the near and far intersections (..., 3) of rays with a sphere, NaN where a ray misses it.

    ``origins`` broadcast against ``directions`` (..., 3) (any length); the roots of
    ``|o + t d - c|^2 = r^2``, smaller first (the near one may lie behind the origin).
    """
    d = np.asarray(directions, float)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.asarray(center, float)
    oc = np.broadcast_to(np.asarray(origins, float), d.shape) - c
    b = np.sum(oc * d, axis=-1)
    disc = b * b - (np.sum(oc * oc, axis=-1) - float(radius) ** 2)
    root = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
    return oc + c + (-b - root)[..., None] * d, oc + c + (-b + root)[..., None] * d


def ray_sphere_far(origins, directions, center, radius) -> np.ndarray:
    """Return the far intersection (n, 3) of rays with a sphere, NaN where a ray misses it.

    ``origins`` (3,) or (n, 3), ``directions`` (n, 3) (any length). "Far" is the larger root
    of ``|o + t d - c|^2 = r^2``: for a camera inside the globe, the retina in front of it.

    >>> ray_sphere_far([0.0, 0.0, 0.0], [[0.0, 0.0, 1.0]], [0.0, 0.0, 0.0], 2.0).tolist()
    [[0.0, 0.0, 2.0]]
    """
    return ray_sphere_hits(origins, np.atleast_2d(np.asarray(directions, float)), center, radius)[1]


@dataclass(frozen=True)
class EstimatedView:
    """One view of a perspective reconstruction, in the result's length unit.

    ``rotation`` maps world to camera coordinates, ``center`` is the projection centre,
    ``focal_px`` / ``principal_px`` the pinhole and ``distortion_k`` (kc1..kc5, normalised
    by the focal length) the distortion the adjustment estimated.
    """

    rotation: np.ndarray
    center: np.ndarray
    focal_px: float
    principal_px: tuple[float, float]
    distortion_k: np.ndarray

    @classmethod
    def of(cls, result, view: int, intrinsics) -> "EstimatedView":
        """Return view ``view`` of a :class:`~retinalib.pipeline.PerspectiveCurvatureResult`.

        ``intrinsics`` are the ones the reconstruction was given. Calibrated distortion, if any,
        was removed before the adjustment, so pixels must be undistorted with it first (use
        ``intrinsics.undistort_pixels``); this view then handles the estimated part only.
        """
        adj = result.adjustment
        n_views = adj.rotations.shape[0]
        if not check.is_int(view) or not 0 <= view < n_views:
            raise InputError(f"view must be an index 0..{n_views - 1} of the reconstruction, got {view!r}")
        return cls(np.asarray(adj.rotations[view], float), result.length_scale * np.asarray(adj.centers_mm[view]),
                   float(intrinsics.focal_px), tuple(float(v) for v in intrinsics.principal_px),
                   np.asarray(result.distortion_k, float))

    def rays(self, pixels_px) -> np.ndarray:
        """Return the world directions (n, 2 -> n, 3) of pixels, the estimated distortion removed."""
        from retinalib.sfm.distortion import DistortionFrame

        px = check.as_real_array(pixels_px, "pixels_px", shape=(None, 2))
        ideal = undistort_pixels(px, self.distortion_k, DistortionFrame(self.principal_px, self.focal_px))
        uv = (ideal - np.asarray(self.principal_px)) / self.focal_px
        return np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ self.rotation

    def on_sphere(self, pixels_px, center, radius) -> np.ndarray:
        """Return the points (n, 3) of the sphere that pixels of this view see."""
        return ray_sphere_far(self.center, self.rays(pixels_px), center, radius)


def textured_cap(view: EstimatedView, image, center, radius, n_rings: int = 60, n_sectors: int = 180,
                 margin_px: float = 3.0):
    """Return a pyvista mesh of the sphere seen through ``view``'s aperture, textured by ``image``.

    A polar grid of ``n_rings`` x ``n_sectors`` pixels over the aperture (found by
    :func:`retinalib.imaging.aperture.find_aperture`, shrunk by ``margin_px`` so the dark rim is not mapped) is
    traced onto the sphere (``center``, ``radius``, in the reconstruction's unit). Texture
    coordinates are the grid pixels themselves, so each vertex shows the image where the
    estimated camera sees it. Grid pixels whose ray misses the sphere are dropped with
    their cells.
    """
    import pyvista as pv

    n_rings, n_sectors = check.positive_int(n_rings, "n_rings"), check.positive_int(n_sectors, "n_sectors")
    img = np.asarray(image)
    h, w = img.shape[:2]
    from retinalib.imaging.aperture import find_aperture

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
