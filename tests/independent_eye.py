"""Independent synthetic fundus-camera scenes for acceptance tests.

This module is written independently of ``retinalib`` (it imports nothing
from it) and uses its own conventions, so that the library is tested against
a simulator that does not share its assumptions.  Only what the library
receives (pixel observations, image size, focal length, calibration file,
CSV) follows the library's data contract.

Conventions of this simulator
-----------------------------
* World frame: right-handed, millimetres.  The globe centre is a random point
  (not the origin) and the eye frame ``(e1, e2, e3)`` is a random orientation:
  ``e3`` points from the pupil towards the posterior pole, ``e2`` is
  "superior" and ``e1`` is "nasal".  For a left eye (``eye="OS"``) ``e1`` is
  flipped, so the eye frame is then left-handed (the world frame stays
  right-handed; cameras are always proper rotations).
* Fields: a field direction ``d(az, el)`` in the eye frame is
  ``cos(el) sin(az) e1 + sin(el) e2 + cos(el) cos(az) e3``, then the whole
  arrangement is tilted about ``e1`` by ``tilt_deg``.  A field's nominal
  projection centre is ``C - nodal_distance * d`` (inside the globe, opposite
  the pole); its fixation point is ``C + R * d``.  The stereo views of a field
  are displaced by ``-shift`` / ``+shift`` along the field's horizontal
  direction ``dd/daz`` and each looks at the fixation point.
* Cameras are built in an OpenGL-like frame: looking down ``-z``, ``y`` up,
  ``x`` right.  Pixels: ``u = cx + f X/(-Z)``, ``v = cy - f Y/(-Z)`` (``v``
  grows downwards), origin at the centre of the top-left pixel, principal
  point ``((W-1)/2, (H-1)/2)``.  The OpenCV pose is ``R_cv = diag(1,-1,-1)
  R_gl``, ``t = -R_cv c``; observations are computed with
  ``cv2.projectPoints`` (OpenCV's distortion model) and the sanity tests check
  them against the independent pinhole / distortion code here.
* Each camera is rolled about its own optical axis (``rolls_deg``).
* Output views are shuffled (never in the canonical order F1L, F1R, F2L, F2R).
* All randomness goes through an explicit ``numpy.random.Generator``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

LAYOUTS = ("2 views", "4 views", "7 views")

IMAGE_SIZES = (
    (1000, 1000),
    (1200, 900),
    (1024, 768),
    (1400, 1050),
    (1280, 1024),
    (900, 1200),
    (1600, 1200),
)

# (label, az, el in units of the field separation, stereo side)
_LAYOUT_VIEWS = {
    "2 views": (("F1L", 0.0, 0.0, -1.0), ("F1R", 0.0, 0.0, +1.0)),
    "4 views": (
        ("F1L", +0.5, 0.0, -1.0),
        ("F1R", +0.5, 0.0, +1.0),
        ("F2L", -0.5, 0.0, -1.0),
        ("F2R", -0.5, 0.0, +1.0),
    ),
    # Seven ETDRS fields on a hexagonal pattern, one view per field, each
    # neighbouring pair separated by one field separation: F2 on the centre
    # (macula), F1 nasal (disc), F3 temporal, F4/F5 supero-/infero-temporal,
    # F6/F7 supero-/infero-nasal.  The views alternate stereo sides.
    "7 views": (
        ("F1", +1.0, 0.0, -1.0),
        ("F2", 0.0, 0.0, +1.0),
        ("F3", -1.0, 0.0, -1.0),
        ("F4", -0.5, math.sqrt(3) / 2, +1.0),
        ("F5", -0.5, -math.sqrt(3) / 2, -1.0),
        ("F6", +0.5, math.sqrt(3) / 2, +1.0),
        ("F7", +0.5, -math.sqrt(3) / 2, -1.0),
    ),
}
MAX_VIEWS = 7


class InsufficientOverlap(RuntimeError):
    """The views do not share enough retina to hold the requested points."""


@dataclasses.dataclass(frozen=True)
class EyeGeometry:
    radius_mm: float
    nodal_distance_mm: float
    field_separation_deg: float
    pupil_shift_mm: float
    tilt_deg: float
    fov_deg: float  # horizontal field of view (across the image width)
    image_size: tuple[int, int]  # (W, H)
    centre_mm: tuple[float, float, float]
    eye_frame: tuple[tuple[float, ...], ...]  # rows e1, e2, e3 (world coords)
    rolls_deg: tuple[float, ...]  # per canonical view, MAX_VIEWS entries
    eye: str = "OD"

    @property
    def focal_px(self) -> float:
        w = self.image_size[0]
        return (w / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def principal_px(self) -> tuple[float, float]:
        w, h = self.image_size
        return ((w - 1) / 2.0, (h - 1) / 2.0)

    @property
    def camera_matrix(self) -> np.ndarray:
        f = self.focal_px
        cx, cy = self.principal_px
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


@dataclasses.dataclass
class Camera:
    label: str
    centre: np.ndarray  # (3,) mm, world
    R_gl: np.ndarray  # world -> OpenGL-like camera frame (rows x, y, z)
    fixation: np.ndarray  # (3,) point looked at

    @property
    def R_cv(self) -> np.ndarray:
        return np.diag([1.0, -1.0, -1.0]) @ self.R_gl

    @property
    def rvec(self) -> np.ndarray:
        rvec, _ = cv2.Rodrigues(self.R_cv)
        return rvec.reshape(3)

    @property
    def tvec(self) -> np.ndarray:
        return -self.R_cv @ self.centre


@dataclasses.dataclass
class Scene:
    layout: str
    geometry: EyeGeometry
    observations_px: np.ndarray  # (n_views, n_points, 2), NaN = not seen
    image_size: tuple[int, int]
    focal_px: float
    principal_px: tuple[float, float]
    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray  # (5,) k1 k2 p1 p2 k3
    points_mm: np.ndarray  # (n, 3)
    radius_mm: float
    centre_mm: np.ndarray  # (3,)
    centres_mm: np.ndarray  # (n_views, 3) projection centres, output order
    rvecs: np.ndarray  # (n_views, 3) OpenCV
    tvecs: np.ndarray  # (n_views, 3) OpenCV
    view_labels: list[str]  # output order
    cameras: list[Camera]  # output order
    noise_px: float
    true_largest_chord_deg: float

    @property
    def n_views(self) -> int:
        return self.observations_px.shape[0]

    @property
    def n_points(self) -> int:
        return self.observations_px.shape[1]

    def baseline_mm(self, i: int, j: int) -> float:
        return float(np.linalg.norm(self.centres_mm[i] - self.centres_mm[j]))

    def view_index(self, label: str) -> int:
        return self.view_labels.index(label)


# ----------------------------------------------------------------- geometry


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=(3, 3))
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _draw_geometry(
    rng: np.random.Generator,
    image_size: tuple[int, int] | None = None,
    roll_mode: str | None = None,
) -> EyeGeometry:
    radius = rng.uniform(10.0, 14.0)
    nodal = rng.uniform(4.0, 7.0)
    sep = rng.uniform(10.0, 24.0)
    shift = rng.uniform(0.6, 1.6)
    tilt = rng.uniform(-6.0, 6.0)
    fov = rng.uniform(25.0, 45.0)
    if image_size is None:
        image_size = IMAGE_SIZES[int(rng.integers(len(IMAGE_SIZES)))]
    if roll_mode is None:
        roll_mode = ("small", "quarter", "any")[int(rng.choice(3, p=[0.4, 0.3, 0.3]))]
    if roll_mode == "small":
        rolls = rng.uniform(-5.0, 5.0, MAX_VIEWS)
    elif roll_mode == "quarter":
        rolls = 90.0 * rng.integers(0, 4, MAX_VIEWS) + rng.uniform(-3.0, 3.0, MAX_VIEWS)
    elif roll_mode == "any":
        rolls = rng.uniform(0.0, 360.0, MAX_VIEWS)
    elif roll_mode == "none":
        rolls = np.zeros(MAX_VIEWS)
    else:
        raise ValueError(f"unknown roll_mode {roll_mode!r}")
    frame = _random_rotation(rng).T  # rows: e1, e2, e3
    eye = "OD" if rng.random() < 0.5 else "OS"
    if eye == "OS":
        frame = frame.copy()
        frame[0] = -frame[0]
    centre = rng.uniform(-8.0, 8.0, 3)
    return EyeGeometry(
        radius_mm=float(radius),
        nodal_distance_mm=float(nodal),
        field_separation_deg=float(sep),
        pupil_shift_mm=float(shift),
        tilt_deg=float(tilt),
        fov_deg=float(fov),
        image_size=(int(image_size[0]), int(image_size[1])),
        centre_mm=tuple(float(c) for c in centre),
        eye_frame=tuple(tuple(float(v) for v in row) for row in frame),
        rolls_deg=tuple(float(r) for r in rolls),
        eye=eye,
    )


def build_cameras(geometry: EyeGeometry, layout: str) -> list[Camera]:
    """Cameras of a layout in canonical order (F1L, F1R, F2L, ...)."""
    if layout not in _LAYOUT_VIEWS:
        raise ValueError(f"unknown layout {layout!r}; expected one of {LAYOUTS}")
    g = geometry
    frame = np.asarray(g.eye_frame)  # rows e1 e2 e3
    C = np.asarray(g.centre_mm)
    t = math.radians(g.tilt_deg)
    # rotation about the local x axis (e1) by the tilt
    T = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(t), math.sin(t)], [0.0, -math.sin(t), math.cos(t)]])
    sep = math.radians(g.field_separation_deg)
    cams = []
    for k, (label, a_u, e_u, side) in enumerate(_LAYOUT_VIEWS[layout]):
        az, el = a_u * sep, e_u * sep
        d_loc = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        h_loc = np.array([math.cos(az), 0.0, -math.sin(az)])
        up_loc = np.array([-math.sin(el) * math.sin(az), math.cos(el), -math.sin(el) * math.cos(az)])
        d = (T @ d_loc) @ frame
        h = (T @ h_loc) @ frame
        up = (T @ up_loc) @ frame
        centre = C - g.nodal_distance_mm * d + side * g.pupil_shift_mm * h
        fixation = C + g.radius_mm * d
        fwd = fixation - centre
        fwd /= np.linalg.norm(fwd)
        z = -fwd
        x = np.cross(up, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        rho = math.radians(g.rolls_deg[k])
        xr = math.cos(rho) * x + math.sin(rho) * y
        yr = -math.sin(rho) * x + math.cos(rho) * y
        R_gl = np.stack([xr, yr, z])
        cams.append(Camera(label=label, centre=centre, R_gl=R_gl, fixation=fixation))
    return cams


# --------------------------------------------------------------- projection


def pinhole_project_gl(cam: Camera, X: np.ndarray, geometry: EyeGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Own pinhole projection (no distortion) through the OpenGL-like frame.

    Returns pixels (n, 2) and a boolean 'in front of the camera' mask."""
    P = (np.asarray(X, float) - cam.centre) @ cam.R_gl.T
    depth = -P[:, 2]
    f = geometry.focal_px
    cx, cy = geometry.principal_px
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cx + f * P[:, 0] / depth
        v = cy - f * P[:, 1] / depth
    return np.stack([u, v], axis=1), depth > 0


def opencv_distort_normalized(xy: np.ndarray, dist: Sequence[float]) -> np.ndarray:
    """OpenCV's 5-coefficient model written out (k1, k2, p1, p2, k3)."""
    k1, k2, p1, p2, k3 = (float(c) for c in dist)
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def own_project(cam: Camera, X: np.ndarray, geometry: EyeGeometry, dist: Sequence[float]) -> np.ndarray:
    """Own projection with distortion, independent of cv2 (for sanity tests)."""
    P = (np.asarray(X, float) - cam.centre) @ cam.R_gl.T
    depth = -P[:, 2]
    xn = np.stack([P[:, 0] / depth, -P[:, 1] / depth], axis=1)  # OpenCV normalised (y down)
    xd = opencv_distort_normalized(xn, dist)
    f = geometry.focal_px
    cx, cy = geometry.principal_px
    return np.stack([cx + f * xd[:, 0], cy + f * xd[:, 1]], axis=1)


def cv2_project(cam: Camera, X: np.ndarray, geometry: EyeGeometry, dist: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """cv2.projectPoints; returns pixels (n, 2) and a 'physically visible' mask.

    The mask is 'in front of the camera' and, so that the polynomial
    distortion model cannot fold far-off points back into the frame, 'within
    1.5 times the corner's pinhole radius of the optical axis'."""
    X = np.ascontiguousarray(np.asarray(X, float).reshape(-1, 3))
    Xc = X @ cam.R_cv.T + cam.tvec
    z = Xc[:, 2]
    w, h = geometry.image_size
    r_corner = math.hypot((w - 1) / 2, (h - 1) / 2) / geometry.focal_px
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.hypot(Xc[:, 0], Xc[:, 1]) / z
    front = (z > 0) & (r <= 1.5 * r_corner)
    if len(X) == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    uv, _ = cv2.projectPoints(
        X.reshape(-1, 1, 3), cam.rvec.reshape(3, 1), cam.tvec.reshape(3, 1),
        geometry.camera_matrix, np.asarray(dist, float).reshape(5, 1),
    )
    return uv.reshape(-1, 2), front


def inside_frame(uv: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    w, h = image_size
    with np.errstate(invalid="ignore"):
        return (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1)


def back_project_to_sphere(cam: Camera, uv: np.ndarray, geometry: EyeGeometry, dist: Sequence[float]) -> np.ndarray:
    """Points of the globe seen at pixels ``uv`` (forward ray-sphere hit)."""
    uv = np.asarray(uv, float).reshape(-1, 1, 2)
    K, D = geometry.camera_matrix, np.asarray(dist, float).reshape(5, 1)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    try:  # OpenCV 5: undistortPoints takes the criteria (4.x: undistortPointsIter)
        xn = cv2.undistortPoints(uv, K, D, criteria=criteria)
    except (TypeError, cv2.error):
        xn = cv2.undistortPointsIter(uv, K, D, None, None, criteria)
    xn = xn.reshape(-1, 2)
    rays_cv = np.column_stack([xn, np.ones(len(xn))])
    rays = rays_cv @ cam.R_cv  # world directions (R_cv^T r)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    C = np.asarray(geometry.centre_mm)
    oc = cam.centre - C
    b = rays @ oc
    c = oc @ oc - geometry.radius_mm ** 2  # < 0: the camera is inside
    s = -b + np.sqrt(b * b - c)
    return cam.centre + s[:, None] * rays


# -------------------------------------------------------------- distortion


def make_distortion(geometry: EyeGeometry, rng: np.random.Generator, corner_fraction: float = 0.05) -> np.ndarray:
    """Radial + tangential OpenCV coefficients (k1, k2, p1, p2, k3).

    Scaled so that the mean over the four image corners of
    |distorted - undistorted| / |corner - principal point| is ``corner_fraction``
    (the displacement is linear in the coefficients, so the scaling is exact).
    """
    w, h = geometry.image_size
    f = geometry.focal_px
    cx, cy = geometry.principal_px
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    xn = (corners - [cx, cy]) / f
    r_corner = np.linalg.norm(xn, axis=1)

    def mean_ratio(c):
        disp = opencv_distort_normalized(xn, c) - xn
        return float(np.mean(np.linalg.norm(disp, axis=1) / r_corner))

    k1 = rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 1.0)
    k2 = rng.uniform(-0.3, 0.3) * abs(k1)
    k3 = rng.uniform(-0.1, 0.1) * abs(k1)
    radial = np.array([k1, k2, 0.0, 0.0, k3])
    ang = rng.uniform(0, 2 * math.pi)
    tang = np.array([0.0, 0.0, math.cos(ang), math.sin(ang), 0.0])
    frac = rng.uniform(0.1, 0.2)  # tangential share of the corner displacement
    tang = tang * frac * mean_ratio(radial) / mean_ratio(tang)
    coeffs = radial + tang
    return coeffs * (corner_fraction / mean_ratio(coeffs))


def corner_displacement_fraction(geometry: EyeGeometry, dist: Sequence[float]) -> np.ndarray:
    """Per-corner |displacement| / |corner - principal point| (pixels)."""
    w, h = geometry.image_size
    f = geometry.focal_px
    cx, cy = geometry.principal_px
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    xn = (corners - [cx, cy]) / f
    disp = (opencv_distort_normalized(xn, dist) - xn) * f
    return np.linalg.norm(disp, axis=1) / np.linalg.norm(corners - [cx, cy], axis=1)


# ----------------------------------------------------------------- sampling


def _orthonormal_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.eye(3)[int(np.argmin(np.abs(a)))]
    u = np.cross(a, t)
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def visible_cap(geometry: EyeGeometry, cams: Sequence[Camera], dist: Sequence[float]) -> tuple[np.ndarray, float]:
    """A spherical cap (axis, half-angle) holding everything the views see."""
    w, h = geometry.image_size
    m = 25
    xs = np.linspace(0, w - 1, m)
    ys = np.linspace(0, h - 1, m)
    border = np.concatenate([
        np.column_stack([xs, np.zeros(m)]), np.column_stack([xs, np.full(m, h - 1.0)]),
        np.column_stack([np.zeros(m), ys]), np.column_stack([np.full(m, w - 1.0), ys]),
    ])
    C = np.asarray(geometry.centre_mm)
    axis = sum((c.fixation - C) for c in cams)
    axis = axis / np.linalg.norm(axis)
    max_ang = 0.0
    for cam in cams:
        P = back_project_to_sphere(cam, border, geometry, dist) - C
        P /= np.linalg.norm(P, axis=1, keepdims=True)
        max_ang = max(max_ang, float(np.max(np.arccos(np.clip(P @ axis, -1, 1)))))
    half = min(max_ang * 1.08 + math.radians(2.0), math.radians(100.0))
    return axis, half


def sample_cap(geometry: EyeGeometry, axis: np.ndarray, half_angle: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform points on the globe within ``half_angle`` of ``axis``."""
    u, v = _orthonormal_basis(axis)
    cos_t = rng.uniform(math.cos(half_angle), 1.0, n)
    phi = rng.uniform(0.0, 2 * math.pi, n)
    sin_t = np.sqrt(np.clip(1 - cos_t ** 2, 0, None))
    dirs = cos_t[:, None] * axis + (sin_t * np.cos(phi))[:, None] * u + (sin_t * np.sin(phi))[:, None] * v
    return np.asarray(geometry.centre_mm) + geometry.radius_mm * dirs


def _observe(geometry, cams, X, dist):
    obs = np.empty((len(cams), len(X), 2))
    front = np.empty((len(cams), len(X)), bool)
    for k, cam in enumerate(cams):
        obs[k], front[k] = cv2_project(cam, X, geometry, dist)
    return obs, front


def _min_views(layout: str, n_views: int) -> int:
    return 2 if layout == "7 views" else n_views


def count_seen_by_all(geometry: EyeGeometry, layout: str, n_candidates: int, rng: np.random.Generator) -> int:
    """Of ``n_candidates`` uniform cap points, how many the layout keeps (noise-free)."""
    cams = build_cameras(geometry, layout)
    zero = np.zeros(5)
    axis, half = visible_cap(geometry, cams, zero)
    X = sample_cap(geometry, axis, half, n_candidates, rng)
    obs, front = _observe(geometry, cams, X, zero)
    seen = front & inside_frame(obs, geometry.image_size)
    return int(np.sum(seen.sum(0) >= _min_views(layout, len(cams))))


def random_geometry(
    rng: np.random.Generator,
    layout: str = "4 views",
    n_points: int = 200,
    image_size: tuple[int, int] | None = None,
    roll_mode: str | None = None,
    max_tries: int = 200,
) -> EyeGeometry:
    """Random geometry from the stated ranges.

    Geometries whose views keep fewer than ``n_points`` of ``50 * n_points``
    uniform candidate points on the visible cap (for 4 views: points seen in
    all four views) are rejected and drawn again."""
    for _ in range(max_tries):
        g = _draw_geometry(rng, image_size=image_size, roll_mode=roll_mode)
        if count_seen_by_all(g, layout, 50 * n_points, rng) >= n_points:
            return g
    raise InsufficientOverlap("no geometry with enough overlap found")


def make_scene(
    geometry: EyeGeometry,
    layout: str = "4 views",
    n_points: int = 200,
    rng: np.random.Generator | None = None,
    noise_px: float = 0.0,
    distortion: float | Sequence[float] | None = None,
    shuffle_views: bool = True,
    require_visible_undistorted: bool = False,
    min_shared: int = 30,
    max_candidates: int | None = None,
) -> Scene:
    """Sample a scene.

    distortion: None (no distortion), a float (corner displacement fraction,
    e.g. 0.05, coefficients drawn with :func:`make_distortion`) or 5 OpenCV
    coefficients.  Visibility is decided on the *noisy* coordinates, so every
    kept observation lies inside the frame.  ``require_visible_undistorted``
    additionally keeps only points whose undistorted (pinhole) projections are
    in the frames, so the same point set can be observed without distortion.
    For "7 views" each view must share >= ``min_shared`` points with another
    view and the union must be connected, else :class:`InsufficientOverlap`.
    """
    if rng is None:
        raise ValueError("pass an explicit numpy.random.Generator")
    cams = build_cameras(geometry, layout)
    nv = len(cams)
    if distortion is None:
        dist = np.zeros(5)
    elif np.isscalar(distortion):
        dist = make_distortion(geometry, rng, float(distortion))
    else:
        dist = np.asarray(distortion, float).reshape(5)
    perm = rng.permutation(nv)
    if np.all(perm == np.arange(nv)):
        perm = perm[::-1].copy()
    if not shuffle_views:
        perm = np.arange(nv)
    min_views = _min_views(layout, nv)
    axis, half = visible_cap(geometry, cams, dist)
    if require_visible_undistorted:
        a0, h0 = visible_cap(geometry, cams, np.zeros(5))
        axis, half = a0, max(half, h0) + math.acos(np.clip(a0 @ axis, -1, 1))
    if max_candidates is None:
        max_candidates = 1000 * n_points
    batch = max(4000, 8 * n_points)
    X_kept, obs_kept, n_kept, tried = [], [], 0, 0
    while n_kept < n_points:
        if tried >= max_candidates:
            raise InsufficientOverlap(f"only {n_kept} of {n_points} points after {tried} candidates")
        X = sample_cap(geometry, axis, half, batch, rng)
        tried += batch
        obs, front = _observe(geometry, cams, X, dist)
        if noise_px > 0:
            obs = obs + rng.normal(0.0, noise_px, obs.shape)
        seen = front & inside_frame(obs, geometry.image_size)
        if require_visible_undistorted:
            obs0, front0 = _observe(geometry, cams, X, np.zeros(5))
            seen &= front0 & inside_frame(obs0, geometry.image_size)
        keep = seen.sum(0) >= min_views
        obs = np.where(seen[..., None], obs, np.nan)
        X_kept.append(X[keep])
        obs_kept.append(obs[:, keep])
        n_kept += int(keep.sum())
    X = np.concatenate(X_kept)[:n_points]
    obs = np.concatenate(obs_kept, axis=1)[:, :n_points]
    obs = obs[perm]
    cams = [cams[k] for k in perm]
    if layout == "7 views":
        _check_connected(obs, min_shared)
    d = np.linalg.norm(X[:, None, :] - X[None, :, :], axis=2)
    R = geometry.radius_mm
    chord = 2 * math.degrees(math.asin(min(1.0, float(d.max()) / (2 * R))))
    return Scene(
        layout=layout,
        geometry=geometry,
        observations_px=obs,
        image_size=geometry.image_size,
        focal_px=geometry.focal_px,
        principal_px=geometry.principal_px,
        camera_matrix=geometry.camera_matrix,
        dist_coeffs=dist,
        points_mm=X,
        radius_mm=R,
        centre_mm=np.asarray(geometry.centre_mm),
        centres_mm=np.stack([c.centre for c in cams]),
        rvecs=np.stack([c.rvec for c in cams]),
        tvecs=np.stack([c.tvec for c in cams]),
        view_labels=[c.label for c in cams],
        cameras=cams,
        noise_px=float(noise_px),
        true_largest_chord_deg=chord,
    )


def shared_counts(obs: np.ndarray) -> np.ndarray:
    seen = ~np.isnan(obs[..., 0])
    return seen.astype(int) @ seen.T.astype(int)


def _check_connected(obs: np.ndarray, min_shared: int) -> None:
    s = shared_counts(obs)
    nv = len(s)
    adj = (s >= min_shared) & ~np.eye(nv, dtype=bool)
    if not np.all(adj.any(1)):
        raise InsufficientOverlap(f"a view shares < {min_shared} points with every other view:\n{s}")
    reached, frontier = {0}, [0]
    while frontier:
        i = frontier.pop()
        for j in np.flatnonzero(adj[i]):
            if int(j) not in reached:
                reached.add(int(j))
                frontier.append(int(j))
    if len(reached) != nv:
        raise InsufficientOverlap("views are not connected")


def random_scene(
    rng: np.random.Generator,
    layout: str = "4 views",
    n_points: int = 200,
    noise_px: float = 0.0,
    distortion: float | Sequence[float] | None = None,
    max_tries: int = 50,
    **kwargs,
) -> Scene:
    """Random geometry + scene; geometries that cannot hold the points are redrawn."""
    geo_kwargs = {k: kwargs.pop(k) for k in ("image_size", "roll_mode") if k in kwargs}
    for _ in range(max_tries):
        g = random_geometry(rng, layout=layout, n_points=n_points, **geo_kwargs)
        try:
            return make_scene(g, layout, n_points, rng, noise_px=noise_px, distortion=distortion, **kwargs)
        except InsufficientOverlap:
            continue
    raise InsufficientOverlap("no usable scene")


def observe_without_distortion(scene: Scene) -> np.ndarray:
    """Pinhole observations of the scene's points with the scene's visibility."""
    out = np.full_like(scene.observations_px, np.nan)
    seen = ~np.isnan(scene.observations_px[..., 0])
    for k, cam in enumerate(scene.cameras):
        uv, _ = cv2_project(cam, scene.points_mm, scene.geometry, np.zeros(5))
        out[k][seen[k]] = uv[seen[k]]
    return out


def largest_chord_deg(points: np.ndarray, radius: float) -> float:
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    return 2 * math.degrees(math.asin(min(1.0, float(d.max()) / (2 * radius))))


# -------------------------------------------------------------------- files


def write_correspondence_csv(
    scene: Scene,
    path: str | Path,
    image_ids: Sequence[str] | None = None,
    rng: np.random.Generator | None = None,
) -> list[str]:
    """Write ``point_id,image_id,x,y`` rows (missing observations omitted).

    Image ids default to the view labels (strings such as ``F2R``), point ids
    are non-contiguous integers; with ``rng`` the rows are shuffled.
    Returns the image ids in the scene's view order."""
    ids = list(image_ids) if image_ids is not None else [f"{lab}" for lab in scene.view_labels]
    rows = []
    for k in range(scene.n_views):
        for p in range(scene.n_points):
            x, y = scene.observations_px[k, p]
            if np.isnan(x):
                continue
            rows.append((1000 + 7 * p, ids[k], repr(float(x)), repr(float(y))))
    if rng is not None:
        order = rng.permutation(len(rows))
        rows = [rows[i] for i in order]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["point_id", "image_id", "x", "y"])
        w.writerows(rows)
    return ids


def write_calibration_json(scene: Scene, path: str | Path) -> None:
    data = {
        "camera_matrix": scene.camera_matrix.tolist(),
        "dist_coeffs": [float(c) for c in scene.dist_coeffs],
        "image_size": [int(scene.image_size[0]), int(scene.image_size[1])],
    }
    Path(path).write_text(json.dumps(data, indent=2))
