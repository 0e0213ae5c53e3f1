"""A fundus camera looking through a ray-traced schematic eye (:mod:`retinalib.synthetic.schematic_eye`).

The camera is ideal and focused at infinity, as a fundus camera is on an emmetropic eye: it records
a retinal point along the ray that leaves the point and passes through the centre of the camera's
entrance pupil, which the camera's optics image into the eye's pupil (the aperture stop, at the
lens front). That ray is the point's **chief ray** (real ray aiming: it passes the pupil point
exactly, not the paraxial entrance pupil). It leaves the cornea at angle theta to the camera's
axis and lands on the pixel ``principal + focal_px * tan(theta)`` along its azimuth, so the camera
adds no distortion: every non-linearity of the mapping is the eye's optics.

A view (:class:`EyeView`) is the camera's axes in the eye optical frame, its pupil point (the
centre of its entrance pupil in the eye, in the aqueous in front of the stop; a stereo camera is
displaced laterally in the pupil), and its focal length and principal point in pixels.

- retina -> pixel (:func:`retina_to_pixel`): the chief ray from the pupil point to the retinal
  point is found by Newton's method on its two slopes in the aqueous (forward-difference
  Jacobian), then traced out through the cornea;
- pixel -> retina (:func:`pixel_to_retina`): the same unknowns are solved so that the ray, traced
  out through the cornea, leaves along the pixel's direction; then it is traced in to the retina.

The eye turns for the ETDRS fields about its **centre of rotation, 13.5 mm behind the corneal
vertex** (a conventional value; :func:`etdrs_views`), the camera staying in the room; by default the
photographer re-centres the camera on the turned pupil, as in practice (and as the pinhole scene of
:mod:`retinalib.synthetic.scene`, whose camera stays at the nodal point, assumes).

What this means for depth: a camera focused at infinity sees an emmetropic retina at infinity, so
two views differ only where the retina departs from the eye's (curved) focal surface or by the
eye's aberrations. Re-centred fields through the same pupil point differ by a pure rotation (no
parallax at all); a stereo pair's parallax is that departure times the pupil separation. On the
default eye and pair (1.2 mm each side, a 45-degree camera over 1000 px) the posterior pole moves by
0.78 px between F1A and F1B, a point 20 degrees out (at the globe centre) by 1.57 px; the nodal-point pinhole scene gives
0.5 and 6.7 px. The stereo pair still recovers the retina: :mod:`retinalib.synthetic.schematic_rig`.

:class:`SchematicFundusEye` is a :class:`~retinalib.synthetic.fundus.FundusEye` whose ``project`` and
``surface_points`` go through the eye, in FundusEye's frame (the **globe frame**: origin at the
retina's centre of curvature, posterior pole on +z, axes parallel to the eye optical frame's), so
``render`` and the texture mapping work unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from retinalib.errors import InputError
from retinalib.synthetic.fundus import EyeModel, FundusEye
from retinalib.synthetic.scene import SceneConfig
from retinalib.synthetic.schematic_eye import RayTraceError, SchematicEye, trace

#: The eye's centre of rotation behind the corneal vertex (mm): a conventional value for an adult eye.
ROTATION_CENTER_BEHIND_CORNEA_MM = 13.5
#: Where the camera images its pupil: this far in front of the stop's vertex (mm; the iris lies a little
#: in front of the lens), so that a pair's points, square to a turned camera's axis, stay in the aqueous.
PUPIL_PLANE_BEFORE_STOP_MM = 0.25
#: Newton stops when every residual is below this (pixels, or mm on the retina).
_NEWTON_TOL = 1e-7
_NEWTON_MAX_ITER = 30
_FD_STEP = 1e-7  # forward-difference step on the slopes


def _sag_mm(surface, r_mm: float) -> float:
    c, k = surface.curvature_per_mm, 1.0 + surface.conic
    return c * r_mm * r_mm / (1.0 + math.sqrt(max(0.0, 1.0 - k * c * c * r_mm * r_mm)))


@dataclass
class EyeView:
    """A fundus camera through ``eye``: axes, pupil point (eye optical frame, mm), focal length, principal point (px).

    ``camera_from_eye`` (3 x 3) turns eye-optical directions into the camera's (x right, y down, z
    along its axis, into the eye); ``pupil_point_mm`` is the centre of the camera's entrance pupil
    as imaged into the eye, which must lie in the chamber in front of the stop, inside the pupil.
    """

    eye: SchematicEye
    camera_from_eye: np.ndarray
    pupil_point_mm: np.ndarray
    focal_px: float
    principal_px: tuple[float, float]
    name: str = "view"
    _starts: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        self.camera_from_eye = np.asarray(self.camera_from_eye, float)
        self.pupil_point_mm = np.asarray(self.pupil_point_mm, float)
        r = self.camera_from_eye
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-9) or np.linalg.det(r) < 0:
            raise InputError(f"view {self.name!r}: camera_from_eye must be a 3 x 3 rotation")
        if not (math.isfinite(self.focal_px) and self.focal_px > 0):
            raise InputError(f"view {self.name!r}: focal_px must be > 0, got {self.focal_px}")
        p = self.pupil_point_mm
        eye, i = self.eye, self.eye.stop_surface
        radial = float(np.hypot(p[0], p[1]))
        z = eye.vertex_z_mm
        if p.shape != (3,) or radial > eye.pupil_radius_mm:
            raise InputError(f"view {self.name!r}: pupil_point_mm {p.tolist()} is {radial:.3g} mm off the axis, "
                             f"outside the {eye.pupil_radius_mm:g} mm pupil of {eye.name!r}")
        front = z[i - 1] + _sag_mm(eye.surfaces[i - 1], radial) if i > 0 else -math.inf
        if not front < p[2] < z[i] + _sag_mm(eye.surfaces[i], radial):
            raise InputError(f"view {self.name!r}: pupil_point_mm {p.tolist()} is not in the chamber in front of "
                             f"the stop ({eye.surfaces[i].name!r}) of {eye.name!r}")

    def pixels_of_directions(self, directions: np.ndarray) -> np.ndarray:
        """Return pixels (n, 2) of directions (n, 3) in the eye frame looking into the eye: f tan(theta)."""
        q = np.einsum("ij,nj->ni", self.camera_from_eye, np.asarray(directions, float).reshape(-1, 3))
        q = q.reshape(np.shape(directions))
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.focal_px * q[..., :2] / np.where(q[..., 2:3] > 0, q[..., 2:3], np.nan) \
                + np.asarray(self.principal_px)

    def directions_of_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Return unit directions (n, 3) in the eye frame that pixels (n, 2) look along (into the eye)."""
        xy = (np.asarray(pixels, float) - np.asarray(self.principal_px)) / self.focal_px
        q = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        return q @ self.camera_from_eye


def _slopes_to_directions(uv: np.ndarray) -> np.ndarray:
    g = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    return g / np.linalg.norm(g, axis=-1, keepdims=True)


def _look_directions(view: EyeView, uv: np.ndarray) -> np.ndarray:
    """Directions in air (into the eye) of the rays through the pupil point with aqueous slopes ``uv``."""
    stop = view.eye.stop_surface
    if stop == 0:
        return _slopes_to_directions(uv)
    out = trace(view.eye, view.pupil_point_mm, -_slopes_to_directions(uv), stop - 1, 0, strict=False)
    return -out.directions


def _retina_hits(view: EyeView, uv: np.ndarray) -> np.ndarray:
    """Retina points (eye optical frame) of the rays through the pupil point with aqueous slopes ``uv``."""
    return trace(view.eye, view.pupil_point_mm, _slopes_to_directions(uv), view.eye.stop_surface,
                 strict=False).points_mm


def _newton(residual, uv: np.ndarray) -> np.ndarray:
    """Solve ``residual(uv) = 0`` (n, 2) ray by ray; rays that do not converge come back NaN."""
    uv = np.array(uv, float)
    done = np.zeros(len(uv), bool)
    for _ in range(_NEWTON_MAX_ITER):
        todo = ~done & np.isfinite(uv).all(axis=1)
        if not todo.any():
            break
        x = uv[todo]
        r = residual(x, todo)
        small = np.abs(r).max(axis=1) < _NEWTON_TOL
        idx = np.flatnonzero(todo)
        done[idx[small]] = True
        if small.all():
            break
        x, r, idx = x[~small], r[~small], idx[~small]
        jac = np.empty((len(x), 2, 2))
        for j in range(2):
            step = np.zeros(2)
            step[j] = _FD_STEP
            mask = np.zeros(len(uv), bool)
            mask[idx] = True
            jac[:, :, j] = (residual(x + step, mask) - r) / _FD_STEP
        with np.errstate(invalid="ignore", divide="ignore"):
            det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
            du = -np.stack([jac[:, 1, 1] * r[:, 0] - jac[:, 0, 1] * r[:, 1],
                            -jac[:, 1, 0] * r[:, 0] + jac[:, 0, 0] * r[:, 1]], axis=1) / det[:, None]
        uv[idx] = x + du
    uv[~done] = np.nan
    return uv


#: The start table's grid: normalised camera coordinates (tan of the field angle) -0.9..0.9 (+-42 deg).
_START_GRID = np.linspace(-0.9, 0.9, 37)


def _start_table(view: EyeView) -> dict:
    """Exact chief rays of coarse grids, solved once per view: Newton's starting points.

    ``"pixel"`` interpolates the aqueous slopes bilinearly over a grid of directions (normalised
    camera coordinates), ``"retina"`` over a grid of retinal points (x, y over the part of the retina
    the direction grid sees). Newton then needs one or two steps instead of four or five; NaN where a
    grid has no ray (the caller's guess is used there).
    """
    if not view._starts:
        from scipy.interpolate import RegularGridInterpolator

        g = _START_GRID
        xx, yy = np.meshgrid(g, g, indexing="ij")
        pixels = np.column_stack([xx.ravel(), yy.ravel()]) * view.focal_px + np.asarray(view.principal_px)
        uv = _solve_pixels(view, pixels, _pixel_guess(view, pixels))
        view._starts["pixel"] = RegularGridInterpolator((g, g), uv.reshape(len(g), len(g), 2), bounds_error=False)
        hits = _retina_hits(view, uv[np.isfinite(uv).all(axis=1)])
        hits = hits[np.isfinite(hits).all(axis=1)]
        gx, gy = (np.linspace(hits[:, i].min(), hits[:, i].max(), len(g)) for i in (0, 1))
        xx, yy = np.meshgrid(gx, gy, indexing="ij")
        retina, r = view.eye.retina, np.hypot(xx, yy).ravel()
        c, k = retina.curvature_per_mm, 1.0 + retina.conic
        with np.errstate(invalid="ignore"):
            z = view.eye.vertex_z_mm[-1] + c * r * r / (1.0 + np.sqrt(1.0 - k * c * c * r * r))
        points = np.column_stack([xx.ravel(), yy.ravel(), z])
        inside = np.isfinite(z) & (r <= retina.semi_diameter_mm)
        uv = np.full((len(points), 2), np.nan)
        uv[inside] = _solve_retina(view, points[inside], _retina_guess(view, points[inside]))
        view._starts["retina"] = RegularGridInterpolator((gx, gy), uv.reshape(len(gx), len(gy), 2),
                                                         bounds_error=False)
    return view._starts


def _pixel_guess(view: EyeView, pixels: np.ndarray) -> np.ndarray:
    looks = view.directions_of_pixels(pixels)
    return 0.8 * looks[:, :2] / looks[:, 2:3]  # the cornea bends rays towards the axis


def _retina_guess(view: EyeView, points: np.ndarray) -> np.ndarray:
    a = view.pupil_point_mm
    return (points[:, :2] - a[:2]) / (points[:, 2:3] - a[2])  # the straight line from the pupil point


def _solve_retina(view: EyeView, points: np.ndarray, uv0: np.ndarray) -> np.ndarray:
    def residual(uv, mask):
        return _retina_hits(view, uv)[:, :2] - points[mask, :2]

    return _newton(residual, uv0)


def _solve_pixels(view: EyeView, pixels: np.ndarray, uv0: np.ndarray) -> np.ndarray:
    def residual(uv, mask):
        return view.pixels_of_directions(_look_directions(view, uv)) - pixels[mask]

    return _newton(residual, uv0)


def _with_fallback(start: np.ndarray, guess: np.ndarray) -> np.ndarray:
    bad = ~np.isfinite(start).all(axis=1)
    start[bad] = guess[bad]
    return start


def _check_on_retina(eye: SchematicEye, points: np.ndarray) -> None:
    s = eye.retina
    local = points - [0.0, 0.0, eye.vertex_z_mm[-1]]
    c, k = s.curvature_per_mm, 1.0 + s.conic
    value = c * (local[..., 0] ** 2 + local[..., 1] ** 2 + k * local[..., 2] ** 2) - 2.0 * local[..., 2]
    grad = np.linalg.norm(np.stack([2 * c * local[..., 0], 2 * c * local[..., 1],
                                    2 * c * k * local[..., 2] - 2.0], axis=-1), axis=-1)
    off = np.abs(value) / grad
    bad = ~(off <= 1e-6)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise InputError(f"point {j} {points[j].tolist()} is {off[j]:.3g} mm off the retina of {eye.name!r} "
                         f"(eye optical frame)")


def chief_ray_slopes(view: EyeView, retina_points_mm: np.ndarray, strict: bool = True) -> np.ndarray:
    """Return the aqueous slopes (dx/dz, dy/dz) at the pupil point of the chief rays to retinal points (n, 2)."""
    p = np.atleast_2d(np.asarray(retina_points_mm, float))
    _check_on_retina(view.eye, p)
    uv0 = _with_fallback(_start_table(view)["retina"](p[:, :2]), _retina_guess(view, p))
    uv = _solve_retina(view, p, uv0)
    if strict and not np.isfinite(uv).all():
        j = int(np.flatnonzero(~np.isfinite(uv).all(axis=1))[0])
        raise RayTraceError(f"no chief ray of view {view.name!r} reaches retinal point {j} {p[j].tolist()} "
                            "(it leaves the surfaces' clear apertures or does not converge)")
    return uv


def retina_to_pixel(view: EyeView, retina_points_mm: np.ndarray, strict: bool = True) -> np.ndarray:
    """Return the pixels (n, 2) where ``view`` images retinal points (n, 3, eye optical frame, mm).

    NaN (or :class:`RayTraceError` with ``strict``) where no chief ray reaches the point; a point
    off the retina is refused.
    """
    uv = chief_ray_slopes(view, retina_points_mm, strict)
    return view.pixels_of_directions(_look_directions(view, uv))


def pixel_to_retina(view: EyeView, pixels: np.ndarray, strict: bool = False) -> np.ndarray:
    """Return the retinal points (n, 3, eye optical frame, mm) imaged at ``pixels`` (n, 2); NaN where none."""
    px = np.atleast_2d(np.asarray(pixels, float))
    normalised = (px - np.asarray(view.principal_px)) / view.focal_px
    uv0 = _with_fallback(_start_table(view)["pixel"](normalised), _pixel_guess(view, px))
    uv = _solve_pixels(view, px, uv0)
    if strict and not np.isfinite(uv).all():
        j = int(np.flatnonzero(~np.isfinite(uv).all(axis=1))[0])
        raise RayTraceError(f"pixel {j} {px[j].tolist()} of view {view.name!r} sees no retina through "
                            f"{view.eye.name!r}")
    points = np.full((len(px), 3), np.nan)
    ok = np.isfinite(uv).all(axis=1)
    points[ok] = _retina_hits(view, uv[ok])
    return points


def centred_view(eye: SchematicEye, focal_px: float = 1.0, principal_px=(0.0, 0.0)) -> EyeView:
    """Return the camera on the eye's axis with its pupil point at the centre of the eye's pupil."""
    return EyeView(eye, np.eye(3), eye.stop_center_mm - [0.0, 0.0, 1e-9], focal_px, tuple(principal_px), "centred")


def retinal_eccentricity_deg(eye: SchematicEye, field_deg) -> np.ndarray:
    """Return the angle at the retina's centre from the posterior pole of the point seen at ``field_deg``.

    ``field_deg`` is the angle of the chief ray in air to the eye's axis (the centred camera); the
    result is traced (:func:`pixel_to_retina`), one point per angle.
    """
    theta = np.radians(np.atleast_1d(np.asarray(field_deg, float)))
    if not (np.abs(theta) < np.radians(80)).all():
        raise InputError(f"field_deg must be within +-80 degrees, got {field_deg}")
    view = centred_view(eye)
    pts = pixel_to_retina(view, np.stack([np.tan(theta), np.zeros_like(theta)], axis=1), strict=True)
    rel = pts - eye.retina_center_mm
    return np.degrees(np.arctan2(rel[:, 0], rel[:, 2]))


def _rot_y(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def etdrs_views(eye: SchematicEye, config: SceneConfig | None = None,
                rotation_center_mm: float = ROTATION_CENTER_BEHIND_CORNEA_MM,
                recentre_on_pupil: bool = True) -> list[EyeView]:
    """Return the views F1A, F1B, F2A, F2B (``config.n_fields`` fields, each a stereo pair) through ``eye``.

    The camera stays in the room, its axis along the eye's axis in primary gaze, its focal length
    and principal point those of ``config`` (its ``field_of_view_deg`` is the camera's field in
    air). For field angle ``a`` (``-/+config.field_rotation_deg``, as :func:`~retinalib.synthetic.scene.etdrs_cameras`)
    the eye turns by ``-a`` about the vertical axis through its centre of rotation,
    ``rotation_center_mm`` behind the corneal vertex; in the eye's frame the camera's axes turn by
    ``a`` about that centre. The camera images its pupil onto a plane square to its axis,
    :data:`PUPIL_PLANE_BEFORE_STOP_MM` in front of the stop's vertex on the eye's axis (so that both
    points of a turned pair stay in the aqueous, and the pair's baseline is square to the camera's
    axis, as in a stereo fundus camera); the pair's pupil points are ``-/+config.pupil_shift_mm``
    along the camera's x axis from there (``recentre_on_pupil``: the photographer re-centres the
    camera on the pupil), or from where the room-fixed camera's pupil centre lands in the turned eye
    (otherwise; it moves by about (13.5 - 3.35) sin a mm).
    """
    config = SceneConfig() if config is None else config
    if not 5.0 <= rotation_center_mm <= 20.0:
        raise InputError(f"rotation_center_mm must be between 5 and 20 mm behind the cornea, got {rotation_center_mm}")
    w, h = config.image_size_px
    principal = ((w - 1) / 2.0, (h - 1) / 2.0)
    centre = np.array([0.0, 0.0, rotation_center_mm])
    middle = eye.stop_center_mm - [0.0, 0.0, PUPIL_PLANE_BEFORE_STOP_MM]  # the camera's pupil image, centred
    angles = np.linspace(-1.0, 1.0, config.n_fields) if config.n_fields > 1 else np.zeros(1)
    views = []
    names = iter(("F1A", "F1B", "F2A", "F2B"))
    for sign in angles:
        turn = _rot_y(math.radians(sign * config.field_rotation_deg))  # the camera, seen in the eye's frame
        for stereo in (-1.0, 1.0):
            name = next(names, f"V{len(views)}")
            if recentre_on_pupil:
                pupil = middle + stereo * config.pupil_shift_mm * turn[:, 0]
            else:
                pupil = turn @ (middle + stereo * config.pupil_shift_mm * np.array([1.0, 0.0, 0.0]) - centre) + centre
            views.append(EyeView(eye, turn.T, pupil, config.focal_px, principal, name))
    return views


@dataclass
class SchematicFundusEye(FundusEye):
    """A :class:`FundusEye` whose views look through a ray-traced :class:`SchematicEye` (globe frame, mm).

    ``cameras`` is empty: no pinhole camera is exact for a view through the eye (so
    :func:`~retinalib.synthetic.fundus.stereo_rig` does not apply; the fitted
    :func:`~retinalib.synthetic.schematic_rig.equivalent_rig` does); ``views`` are the cameras.
    """

    schematic: SchematicEye = field(default=None)
    views: list = field(default_factory=list)

    @property
    def optical_from_globe_mm(self) -> np.ndarray:
        """Add to a globe-frame point to get it in the eye optical frame (the retina's centre there)."""
        return self.schematic.retina_center_mm

    def project(self, view: int, points_mm: np.ndarray) -> np.ndarray:
        """Return the true image positions (n, 2) of retina points (globe frame) in ``view``; NaN where none."""
        return retina_to_pixel(self.views[view], np.asarray(points_mm, float) + self.optical_from_globe_mm,
                               strict=False)

    def surface_points(self, view: int, pixels: np.ndarray) -> np.ndarray:
        """Return the retina point (globe frame) seen at ``pixels`` (n, 2) of ``view``; NaN where none."""
        return pixel_to_retina(self.views[view], np.asarray(pixels, float)) - self.optical_from_globe_mm

    def eye_model_summary(self) -> dict:
        """Return what a manifest records of the eye and the camera's field through it (JSON-ready)."""
        from retinalib.synthetic.schematic_eye import paraxial_properties

        half = self.config.field_of_view_deg / 2.0
        ecc = float(retinal_eccentricity_deg(self.schematic, half)[0])
        return {"name": self.schematic.name, "wavelength_nm": self.schematic.wavelength_nm,
                "equivalent_power_dpt": paraxial_properties(self.schematic).equivalent_power_dpt,
                "axial_length_mm": self.schematic.axial_length_mm,
                "retina_radius_mm": abs(self.schematic.retina.radius_mm), "retina_conic": self.schematic.retina.conic,
                "camera_field_deg": self.config.field_of_view_deg,
                "retinal_field_deg": 2.0 * ecc,  # at the retina's centre, across the camera's width
                "rotation_center_behind_cornea_mm": ROTATION_CENTER_BEHIND_CORNEA_MM}


def make_schematic_fundus_eye(eye: SchematicEye | None = None, config: SceneConfig | None = None,
                              texture=None, rotation_center_mm: float = ROTATION_CENTER_BEHIND_CORNEA_MM,
                              recentre_on_pupil: bool = True) -> SchematicFundusEye:
    """Return the ETDRS views (:func:`etdrs_views`) of ``eye`` (default Navarro 1999) as a FundusEye.

    ``config`` sets the image size, the camera's field of view in air, the field rotation and the
    stereo pupil shift; its distortion must be zero (the optics are the eye's) and its
    ``globe_radius_mm`` is replaced by the retina's axial semi-axis.
    """
    eye = SchematicEye.navarro_1999() if eye is None else eye
    config = SceneConfig() if config is None else config
    if any(config.distortion_k):
        raise InputError(f"distortion_k must be zero for a camera through the schematic eye (its optics are "
                         f"the eye's), got {list(config.distortion_k)}")
    semi = eye.retina_semi_axes_mm
    from dataclasses import replace

    config = replace(config, globe_radius_mm=semi[2])
    if texture is None:
        from skimage.data import retina

        texture = retina()
    views = etdrs_views(eye, config, rotation_center_mm, recentre_on_pupil)
    return SchematicFundusEye(EyeModel(semi), [], config, np.asarray(texture, np.float32), schematic=eye, views=views)
