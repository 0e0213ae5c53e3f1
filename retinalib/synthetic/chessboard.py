"""A rendered binocular chessboard set with known intrinsics, distortion and baseline.

Test data for the stereo rig chain (calibration, rectification, disparity, depth): every
number a calibration estimates is known here, so its error, and its error in units of its own
stated sigma, can be measured.

Geometry (millimetres, the left camera's frame: x right, y down, z forward). The board's own
frame has its first inner corner at the origin, ``u`` along the ``COLS`` direction, ``v`` along
the ``ROWS`` direction and its normal pointing away from the camera, as in OpenCV's
``calibrateCamera``: a board point ``P`` is at ``X_left = R_b P + t_b``. The right camera sees
``X_right = R X_left + T`` (OpenCV's ``stereoCalibrate`` convention), so its centre lies at
``-R^T T`` and the baseline is ``|T|``.

Rendering (by hand). For each output pixel a ``supersampling x supersampling`` grid of sample
points is undistorted with that camera's ``cv2.undistortPoints`` (iterated to 1e-9 px: the exact
inverse of OpenCV's forward distortion model, so OpenCV's calibration model *is* the rendering
model), each ray is intersected with the board plane and, behind it, with a textured wall, the
pattern is evaluated at the hit point and the samples are averaged (a box filter over the
pixel; the sample rays are interpolated from the exactly undistorted rays of the pixel's corners,
checked to 1e-3 px). A Gaussian blur stands for the optics, then Gaussian grey noise from an
explicit ``np.random.Generator`` is added and the image is rounded to ``uint8``. The board has ``COLS + 1`` by ``ROWS + 1`` squares on white paper that
extends ``margin_squares`` squares beyond them. Board poses are drawn from the seed and
rejected (deterministically) unless every square corner lies inside both images with a margin.

The committed artefact is ``manifest.json`` (the config, the truth and per-image sha256);
:func:`generate_from_manifest` renders the PNGs again and refuses any that differ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import cv2
import numpy as np

from retinalib.errors import InputError

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-15)
_MAX_INVERSE_ERROR_PX = 1e-6
_MAX_INTERPOLATION_ERROR_PX = 1e-3
_MAX_TRIES_PER_POSE = 400


def _finite_tuple(value, n: int, name: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise InputError(f"ChessboardRigConfig.{name}: expected {n} numbers, got {value!r}") from None
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise InputError(f"ChessboardRigConfig.{name}: expected {n} finite numbers, got {value!r}")
    return out


def _integer(value, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= int(value) <= high:
        raise InputError(f"ChessboardRigConfig.{name}: expected an integer in [{low}, {high}], got {value!r}")
    return int(value)


def _number(value, name: str, low: float, high: float, low_open: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"ChessboardRigConfig.{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v) or v > high or v < low or (low_open and v == low):
        bound = f"({low}, {high}]" if low_open else f"[{low}, {high}]"
        raise InputError(f"ChessboardRigConfig.{name}: expected a finite number in {bound}, got {value!r}")
    return v


@dataclass(frozen=True)
class ChessboardRigConfig:
    """Parameters of a rendered binocular chessboard set (all literal, so a manifest can store them).

    Attributes
    ----------
    image_size : (int, int)
        Width and height of both images, pixels.
    camera_left, camera_right : (fx, fy, cx, cy)
        Focal lengths and principal point of each camera, pixels (OpenCV convention: the
        centre of the top-left pixel is (0, 0)).
    dist_left, dist_right : (k1, k2, p1, p2, k3)
        OpenCV distortion coefficients of each camera (dimensionless, on normalised
        coordinates). The rig calibration estimates k1, k2 only, so p1, p2, k3 default to 0.
    rotation_right : (3,)
        Rotation vector (radians) of the right camera from the left: ``X_right = R X_left + T``.
    translation_right_mm : (3,)
        ``T`` in millimetres; the baseline is ``|T|``.
    pattern : (COLS, ROWS)
        Inner corners of the chessboard (``COLS + 1`` by ``ROWS + 1`` squares).
    square_size_mm : float
        Side of a square, millimetres.
    margin_squares : float
        White paper around the squares, in squares (at least 1).
    n_poses : int
        Number of board poses (image pairs).
    max_tilt_deg : float
        Largest tilt of the board out of the fronto-parallel plane, degrees; tilts are spread
        over all directions between ``max_tilt_deg / 3`` and ``max_tilt_deg``.
    max_roll_deg : float
        Largest rotation of the board about its normal, degrees (kept small: a 9 x 6 board
        turned by 90 degrees or more would be ordered differently by the corner finder).
    distance_mm : (near, far)
        Range of distances of the board centre from the left camera, millimetres.
    wall_distance_mm : float
        Distance of the textured wall behind the board (plane ``z = wall_distance_mm`` of the
        left camera), millimetres.
    edge_margin_px : float
        Every square corner must lie this far inside both images, pixels.
    supersampling : int
        Samples per pixel along each axis (box filter over the pixel) where a pixel straddles an
        edge (pixels wholly inside one square take its grey level exactly).
    blur_sigma_px : float
        Standard deviation of the Gaussian blur of the optics, pixels (0: none), applied to the
        box-filtered image before the noise. Real lenses blur; without it the sub-pixel corner
        finder locks onto the pixel grid (rendered corners found with 0.035 px RMS error at 0
        blur, 0.014 px at 1 px).
    noise_sigma : float
        Standard deviation of the Gaussian grey noise, grey levels (0..255).
    black, white : float
        Grey levels of the black squares and of the paper.
    seed : int
        Seed of the ``np.random.Generator`` streams (poses, wall texture, noise).
    """

    image_size: tuple[int, int] = (640, 480)
    camera_left: tuple[float, float, float, float] = (600.0, 601.5, 322.5, 238.0)
    camera_right: tuple[float, float, float, float] = (606.0, 605.0, 316.5, 243.5)
    dist_left: tuple[float, float, float, float, float] = (-0.15, 0.05, 0.0, 0.0, 0.0)
    dist_right: tuple[float, float, float, float, float] = (-0.12, 0.03, 0.0, 0.0, 0.0)
    rotation_right: tuple[float, float, float] = (0.004, -0.025, 0.006)
    translation_right_mm: tuple[float, float, float] = (-60.0, 0.8, -1.5)
    pattern: tuple[int, int] = (9, 6)
    square_size_mm: float = 25.0
    margin_squares: float = 1.0
    n_poses: int = 12
    max_tilt_deg: float = 35.0
    max_roll_deg: float = 15.0
    distance_mm: tuple[float, float] = (420.0, 720.0)
    wall_distance_mm: float = 1500.0
    edge_margin_px: float = 12.0
    supersampling: int = 8
    blur_sigma_px: float = 1.0
    noise_sigma: float = 2.0
    black: float = 30.0
    white: float = 225.0
    seed: int = 0

    def __post_init__(self):
        size = tuple(self.image_size) if isinstance(self.image_size, (tuple, list)) else ()
        if len(size) != 2:
            raise InputError(f"ChessboardRigConfig.image_size: expected (width, height), got {self.image_size!r}")
        size = (_integer(size[0], "image_size", 64, 4096), _integer(size[1], "image_size", 64, 4096))
        object.__setattr__(self, "image_size", size)
        for name in ("camera_left", "camera_right"):
            fx, fy, cx, cy = _finite_tuple(getattr(self, name), 4, name)
            if fx <= 0 or fy <= 0:
                raise InputError(f"ChessboardRigConfig.{name}: focal lengths must be > 0 px, got {fx}, {fy}")
            if not (0 < cx < size[0] and 0 < cy < size[1]):
                raise InputError(f"ChessboardRigConfig.{name}: principal point ({cx}, {cy}) outside the "
                                 f"{size[0]} x {size[1]} image")
            object.__setattr__(self, name, (fx, fy, cx, cy))
        for name in ("dist_left", "dist_right"):
            d = _finite_tuple(getattr(self, name), 5, name)
            if max(abs(v) for v in d) > 1.0:
                raise InputError(f"ChessboardRigConfig.{name}: coefficients beyond +-1 are not a moderate lens, "
                                 f"got {d}")
            object.__setattr__(self, name, d)
        rot = _finite_tuple(self.rotation_right, 3, "rotation_right")
        if np.linalg.norm(rot) > 0.5:
            raise InputError(f"ChessboardRigConfig.rotation_right: a rotation of {np.linalg.norm(rot):.3f} rad is "
                             "not a stereo rig (limit 0.5 rad)")
        object.__setattr__(self, "rotation_right", rot)
        trans = _finite_tuple(self.translation_right_mm, 3, "translation_right_mm")
        if not 1.0 <= np.linalg.norm(trans) <= 1000.0:
            raise InputError(f"ChessboardRigConfig.translation_right_mm: baseline {np.linalg.norm(trans):.3g} mm "
                             "outside [1, 1000] mm")
        object.__setattr__(self, "translation_right_mm", trans)
        pat = tuple(self.pattern) if isinstance(self.pattern, (tuple, list)) else ()
        if len(pat) != 2:
            raise InputError(f"ChessboardRigConfig.pattern: expected (COLS, ROWS), got {self.pattern!r}")
        object.__setattr__(self, "pattern", (_integer(pat[0], "pattern", 3, 50), _integer(pat[1], "pattern", 3, 50)))
        object.__setattr__(self, "square_size_mm", _number(self.square_size_mm, "square_size_mm", 0.0, 1e4, True))
        object.__setattr__(self, "margin_squares", _number(self.margin_squares, "margin_squares", 1.0, 10.0))
        object.__setattr__(self, "n_poses", _integer(self.n_poses, "n_poses", 3, 99))
        object.__setattr__(self, "max_tilt_deg", _number(self.max_tilt_deg, "max_tilt_deg", 0.0, 70.0))
        object.__setattr__(self, "max_roll_deg", _number(self.max_roll_deg, "max_roll_deg", 0.0, 45.0))
        near, far = _finite_tuple(self.distance_mm, 2, "distance_mm")
        if not 0 < near <= far:
            raise InputError(f"ChessboardRigConfig.distance_mm: expected 0 < near <= far, got {self.distance_mm!r}")
        object.__setattr__(self, "distance_mm", (near, far))
        wall = _number(self.wall_distance_mm, "wall_distance_mm", 0.0, 1e6, True)
        board_extent = (max(self.pattern) + 1 + 2 * self.margin_squares) * self.square_size_mm
        if wall <= far + board_extent:
            raise InputError(f"ChessboardRigConfig.wall_distance_mm: {wall} mm must lie behind the farthest board "
                             f"({far} mm + its size {board_extent:g} mm)")
        object.__setattr__(self, "wall_distance_mm", wall)
        object.__setattr__(self, "edge_margin_px", _number(self.edge_margin_px, "edge_margin_px", 0.0, 1e3))
        object.__setattr__(self, "supersampling", _integer(self.supersampling, "supersampling", 1, 16))
        object.__setattr__(self, "blur_sigma_px", _number(self.blur_sigma_px, "blur_sigma_px", 0.0, 10.0))
        object.__setattr__(self, "noise_sigma", _number(self.noise_sigma, "noise_sigma", 0.0, 50.0))
        object.__setattr__(self, "black", _number(self.black, "black", 0.0, 255.0))
        object.__setattr__(self, "white", _number(self.white, "white", 0.0, 255.0))
        if self.white - self.black < 50:
            raise InputError(f"ChessboardRigConfig.white: paper {self.white} must be at least 50 grey levels "
                             f"brighter than the squares ({self.black})")
        object.__setattr__(self, "seed", _integer(self.seed, "seed", 0, 2 ** 63 - 1))

    @property
    def k_left(self) -> np.ndarray:
        """Camera matrix of the left camera (3 x 3, pixels)."""
        return _camera_matrix(self.camera_left)

    @property
    def k_right(self) -> np.ndarray:
        """Camera matrix of the right camera (3 x 3, pixels)."""
        return _camera_matrix(self.camera_right)

    @property
    def rotation_matrix(self) -> np.ndarray:
        """``R`` (3 x 3) of ``X_right = R X_left + T``."""
        return cv2.Rodrigues(np.array(self.rotation_right, np.float64))[0]

    @classmethod
    def from_dict(cls, d: dict, where: str = "config") -> "ChessboardRigConfig":
        """Build a config from a manifest's ``config`` mapping (lists become tuples); raise ``InputError``."""
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a mapping of config fields, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"{where}: unknown config field(s) {', '.join(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _camera_matrix(c) -> np.ndarray:
    fx, fy, cx, cy = c
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class ChessboardRigTruth:
    """What the rendering used: the numbers a rig calibration should recover.

    Attributes
    ----------
    image_size : (int, int)
        Width, height in pixels.
    k_left, k_right : ndarray (3, 3)
        Camera matrices, pixels.
    dist_left, dist_right : ndarray (5,)
        OpenCV distortion (k1, k2, p1, p2, k3).
    rotation : ndarray (3, 3)
        ``R`` of ``X_right = R X_left + T``.
    translation_mm : ndarray (3,)
        ``T``, millimetres.
    board_rvecs, board_tvecs : ndarray (n, 3)
        Pose of each board in the left camera (rotation vector, radians; translation, mm).
    corners_left, corners_right : ndarray (n, COLS * ROWS, 2)
        Exact image positions of the inner corners (OpenCV's forward model), pixels, in
        ``find_corners`` order (row by row).
    square_size_mm : float
        Side of a square, millimetres.
    """

    image_size: tuple[int, int]
    k_left: np.ndarray
    dist_left: np.ndarray
    k_right: np.ndarray
    dist_right: np.ndarray
    rotation: np.ndarray
    translation_mm: np.ndarray
    board_rvecs: np.ndarray
    board_tvecs: np.ndarray
    corners_left: np.ndarray
    corners_right: np.ndarray
    square_size_mm: float

    @property
    def baseline_mm(self) -> float:
        """Distance between the projection centres, millimetres."""
        return float(np.linalg.norm(self.translation_mm))

    def to_dict(self) -> dict:
        """Plain-JSON form (the corner positions are left out: they follow from the rest)."""
        return {"image_size": list(self.image_size), "camera_matrix_left": self.k_left.tolist(),
                "dist_left": self.dist_left.tolist(), "camera_matrix_right": self.k_right.tolist(),
                "dist_right": self.dist_right.tolist(), "rotation": self.rotation.tolist(),
                "rotation_vector": cv2.Rodrigues(self.rotation)[0].ravel().tolist(),
                "translation_mm": self.translation_mm.tolist(), "baseline_mm": self.baseline_mm,
                "square_size_mm": self.square_size_mm, "board_rvecs": self.board_rvecs.tolist(),
                "board_tvecs_mm": self.board_tvecs.tolist()}


def _board_points(config: ChessboardRigConfig) -> np.ndarray:
    cols, rows = config.pattern
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * config.square_size_mm
    return np.concatenate([grid, np.zeros((len(grid), 1))], axis=1)


def _square_corners(config: ChessboardRigConfig) -> np.ndarray:
    """Every corner of every square, the outer ones included (board frame, mm)."""
    cols, rows = config.pattern
    grid = np.mgrid[-1:cols + 1, -1:rows + 1].T.reshape(-1, 2) * config.square_size_mm
    return np.concatenate([grid, np.zeros((len(grid), 1))], axis=1)


def _camera_models(config: ChessboardRigConfig):
    """(K, dist, R, T) of the left and right camera (from the left camera's frame)."""
    return ((config.k_left, np.array(config.dist_left), np.eye(3), np.zeros(3)),
            (config.k_right, np.array(config.dist_right), config.rotation_matrix,
             np.array(config.translation_right_mm)))


def _max_radius(config: ChessboardRigConfig, k: np.ndarray, dist: np.ndarray) -> float:
    """Largest undistorted normalised radius of the image (its corners and edge midpoints), times 1.05.

    Points farther out than this may fold back into the image under the polynomial model,
    so poses with corners there are rejected.
    """
    w, h = config.image_size
    edge = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5],
                     [w / 2, -0.5], [w / 2, h - 0.5], [-0.5, h / 2], [w - 0.5, h / 2]])
    und = _undistort(edge, k, dist)
    return 1.05 * float(np.max(np.hypot(und[:, 0], und[:, 1])))


def _undistort(points_px: np.ndarray, k: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Normalised ray coordinates (N, 2) of pixel points, the exact inverse of ``cv2.projectPoints``."""
    pts = np.ascontiguousarray(np.asarray(points_px, np.float64).reshape(-1, 1, 2))
    return cv2.undistortPoints(pts, k, dist, None, np.eye(3), np.eye(3), _UNDISTORT_CRITERIA).reshape(-1, 2)


def _pose_fits(config, rvec, tvec, cams, radii) -> bool:
    """Whether every square corner lies in front of, and inside (with the margin), both images."""
    w, h = config.image_size
    m = config.edge_margin_px
    rb = cv2.Rodrigues(rvec)[0]
    pts = _square_corners(config)
    normal = rb[:, 2]
    for (k, dist, r, t), rmax in zip(cams, radii, strict=True):
        xc = (r @ (rb @ pts.T + tvec[:, None])).T + t
        if np.any(xc[:, 2] <= 0):
            return False
        # the camera must see the printed side: its centre is on the -normal side of the board
        centre = -r.T @ t
        if (centre - tvec) @ normal >= 0:
            return False
        xn = xc[:, :2] / xc[:, 2:]
        if np.any(np.hypot(xn[:, 0], xn[:, 1]) > rmax):
            return False
        proj, _ = cv2.projectPoints(pts, cv2.Rodrigues(r @ rb)[0], r @ tvec + t, k, dist)
        proj = proj.reshape(-1, 2)
        if np.any(proj < m) or np.any(proj[:, 0] > w - 1 - m) or np.any(proj[:, 1] > h - 1 - m):
            return False
    return True


def _draw_poses(config: ChessboardRigConfig, rng: np.random.Generator):
    """Board poses (rvec, tvec in the left camera) that fit both images; deterministic for ``rng``.

    Tilt directions are spread evenly over the circle (with jitter), tilt angles between a third
    of ``max_tilt_deg`` and ``max_tilt_deg``, distances uniform in ``distance_mm``, positions
    uniform over the central part of the left image: a well-conditioned calibration set.
    """
    cams = _camera_models(config)
    radii = [_max_radius(config, k, d) for k, d, _, _ in cams]
    cols, rows = config.pattern
    s = config.square_size_mm
    centre_board = np.array([(cols - 1) * s / 2, (rows - 1) * s / 2, 0.0])
    kl = config.k_left
    w, h = config.image_size
    rvecs, tvecs = [], []
    for i in range(config.n_poses):
        for _ in range(_MAX_TRIES_PER_POSE):
            phi = 2 * np.pi * (i + rng.uniform(-0.3, 0.3)) / config.n_poses
            tilt = np.radians(rng.uniform(config.max_tilt_deg / 3, config.max_tilt_deg))
            roll = np.radians(rng.uniform(-config.max_roll_deg, config.max_roll_deg))
            dist = rng.uniform(*config.distance_mm)
            px = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
            ray = np.array([(px[0] - kl[0, 2]) / kl[0, 0], (px[1] - kl[1, 2]) / kl[1, 1], 1.0])
            target = dist * ray / np.linalg.norm(ray)
            r_tilt = cv2.Rodrigues(tilt * np.array([np.cos(phi), np.sin(phi), 0.0]))[0]
            r_roll = cv2.Rodrigues(np.array([0.0, 0.0, roll]))[0]
            rb = r_tilt @ r_roll
            tvec = target - rb @ centre_board
            rvec = cv2.Rodrigues(rb)[0].ravel()
            if _pose_fits(config, rvec, tvec, cams, radii):
                rvecs.append(rvec)
                tvecs.append(tvec)
                break
        else:
            raise InputError(f"ChessboardRigConfig: board pose {i + 1} does not fit inside both images after "
                             f"{_MAX_TRIES_PER_POSE} tries (check distance_mm, max_tilt_deg, edge_margin_px, "
                             "image_size and the cameras)")
    return np.array(rvecs), np.array(tvecs)


def _wall_texture(rng: np.random.Generator, n: int = 256) -> np.ndarray:
    """A periodic random texture (n x n texels, grey levels about 70..190), blurred in Fourier space."""
    noise = rng.normal(0.0, 1.0, (n, n))
    f = np.fft.fftfreq(n)
    g = np.exp(-2 * (np.pi * 1.5) ** 2 * (f[:, None] ** 2 + f[None, :] ** 2))  # Gaussian, sigma 1.5 texels
    tex = np.real(np.fft.ifft2(np.fft.fft2(noise) * g))
    tex = (tex - tex.mean()) / tex.std()
    return np.clip(130.0 + 30.0 * tex, 60.0, 200.0)


def _bilinear_wrap(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    n = tex.shape[0]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0 = x0.astype(np.int64) % n
    y0 = y0.astype(np.int64) % n
    x1, y1 = (x0 + 1) % n, (y0 + 1) % n
    return ((1 - fy) * ((1 - fx) * tex[y0, x0] + fx * tex[y0, x1]) + fy * ((1 - fx) * tex[y1, x0] + fx * tex[y1, x1]))


def _plane_coordinates(rays: np.ndarray, rot: np.ndarray, trans: np.ndarray):
    """Intersect camera rays ``(x, y, 1)`` with the plane ``X = rot (u, v, 0) + trans``; return u, v, depth."""
    n = rot[:, 2]
    denom = rays[:, 0] * n[0] + rays[:, 1] * n[1] + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (n @ trans) / denom
    a, b = rot[:, 0], rot[:, 1]
    u = lam * (rays[:, 0] * a[0] + rays[:, 1] * a[1] + a[2]) - a @ trans
    v = lam * (rays[:, 0] * b[0] + rays[:, 1] * b[1] + b[2]) - b @ trans
    return u, v, lam


def _pixel_grid(config: ChessboardRigConfig, offsets_x: np.ndarray, offsets_y: np.ndarray):
    """Pixel positions (N, 2): for each pixel (row-major) the points at the given sub-pixel offsets."""
    w, h = config.image_size
    ys, xs = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    x = xs[:, :, None] + offsets_x[None, None, :]
    y = ys[:, :, None] + offsets_y[None, None, :]
    return np.stack([x.ravel(), y.ravel()], axis=-1)


def _checked_rays(points_px: np.ndarray, k: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Normalised rays (N, 2) of pixel points; raise unless re-projecting them returns the points (1e-6 px)."""
    rays = _undistort(points_px, k, dist)
    check = np.concatenate([rays[::101], np.ones((len(rays[::101]), 1))], axis=1)
    back, _ = cv2.projectPoints(np.ascontiguousarray(check), np.zeros(3), np.zeros(3), k, dist)
    err = float(np.abs(back.reshape(-1, 2) - points_px[::101]).max())
    if err > _MAX_INVERSE_ERROR_PX:
        raise InputError(f"ChessboardRigConfig: the distortion cannot be inverted over the image (re-projection "
                         f"error {err:.2g} px); use a more moderate dist_left / dist_right")
    return rays


@dataclass(frozen=True)
class _CameraRays:
    """Rays of one camera at the pixel corners (H+1, W+1, 2) and pixel centres (H*W, 2), and the sub-pixel offsets."""

    corners: np.ndarray
    centres: np.ndarray
    offsets: np.ndarray  # (S*S, 2) sample offsets from the pixel centre, px, in [-0.5, 0.5)

    def samples(self, pixels: np.ndarray, width: int) -> np.ndarray:
        """Rays (len(pixels), S*S, 2) of the sample points of the given flat pixel indices.

        Bilinear interpolation of the exact (``cv2.undistortPoints``) rays at the pixel's four
        corners; :func:`_camera_rays` checks it agrees with undistorting the samples directly.
        """
        r, c = np.divmod(pixels, width)
        a = (self.offsets[:, 0] + 0.5)[None, :, None]
        b = (self.offsets[:, 1] + 0.5)[None, :, None]
        c00, c01 = self.corners[r, c][:, None], self.corners[r, c + 1][:, None]
        c10, c11 = self.corners[r + 1, c][:, None], self.corners[r + 1, c + 1][:, None]
        return (1 - b) * ((1 - a) * c00 + a * c01) + b * ((1 - a) * c10 + a * c11)


def _camera_rays(config: ChessboardRigConfig, k: np.ndarray, dist: np.ndarray) -> _CameraRays:
    w, h = config.image_size
    s = config.supersampling
    ys, xs = np.meshgrid(np.arange(h + 1, dtype=np.float64) - 0.5, np.arange(w + 1, dtype=np.float64) - 0.5,
                         indexing="ij")
    corners = _checked_rays(np.stack([xs.ravel(), ys.ravel()], axis=-1), k, dist).reshape(h + 1, w + 1, 2)
    centres = _checked_rays(_pixel_grid(config, np.zeros(1), np.zeros(1)), k, dist)
    off = (np.arange(s) + 0.5) / s - 0.5
    ox, oy = np.meshgrid(off, off, indexing="xy")
    rays = _CameraRays(corners, centres, np.stack([ox.ravel(), oy.ravel()], axis=-1))
    # the interpolated sample rays must equal the undistorted samples: check a spread of pixels
    pixels = np.linspace(0, w * h - 1, 997).astype(np.int64)
    r, c = np.divmod(pixels, w)
    exact = _undistort(np.stack([c[:, None] + rays.offsets[None, :, 0], r[:, None] + rays.offsets[None, :, 1]],
                                axis=-1).reshape(-1, 2), k, dist)
    err_px = float(np.abs(rays.samples(pixels, w).reshape(-1, 2) - exact).max() * max(k[0, 0], k[1, 1]))
    if err_px > _MAX_INTERPOLATION_ERROR_PX:
        raise InputError(f"ChessboardRigConfig: the distortion varies too fast to interpolate rays within a pixel "
                         f"({err_px:.2g} px); use a more moderate dist_left / dist_right")
    return rays


_WALL = -1  # board-pattern value marking a ray that misses the paper


def _board_values(config, rays: np.ndarray, rot: np.ndarray, trans: np.ndarray):
    """Grey level of the paper where each ray hits it (``_WALL`` where it misses) and the hit's cell key."""
    sq = config.square_size_mm
    cols, rows = config.pattern
    margin = config.margin_squares * sq
    u, v, lam = _plane_coordinates(rays, rot, trans)
    on_paper = ((lam > 0) & (u >= -sq - margin) & (u <= cols * sq + margin)
                & (v >= -sq - margin) & (v <= rows * sq + margin))
    i = np.floor(np.where(on_paper, u, 0.0) / sq).astype(np.int64)
    j = np.floor(np.where(on_paper, v, 0.0) / sq).astype(np.int64)
    in_squares = on_paper & (i >= -1) & (i <= cols - 1) & (j >= -1) & (j <= rows - 1)
    black = in_squares & ((i + j) % 2 == 0)
    value = np.where(on_paper, np.where(black, config.black, config.white), _WALL)
    # a key per convex cell of the paper (a square, or a square of the margin), one for "off the paper"
    key = np.where(on_paper, (i + 1000) * 4096 + (j + 1000), -1)
    return value, key


def _render_view(config, rays: _CameraRays, rot_cam, t_cam, rb, tb, tex) -> np.ndarray:
    """Noise-free image (H, W) float64 of one camera for one board pose, box-filtered over each pixel.

    A pixel whose four corners hit the same convex cell of the paper (one square, or one square
    of the white margin) lies wholly inside it and takes that cell's grey level exactly; the
    others (edges, the paper's border) average ``S x S`` samples. The wall's smooth texture is
    sampled at the pixel centre.
    """
    w, h = config.image_size
    board_rot, board_t = rot_cam @ rb, rot_cam @ tb + t_cam
    wall_rot, wall_t = rot_cam, rot_cam @ np.array([0.0, 0.0, config.wall_distance_mm]) + t_cam
    texel_mm = 4.0
    wu, wv, _ = _plane_coordinates(rays.centres, wall_rot, wall_t)
    wall = _bilinear_wrap(tex, wu / texel_mm, wv / texel_mm)
    _, key = _board_values(config, rays.corners.reshape(-1, 2), board_rot, board_t)
    key = key.reshape(h + 1, w + 1)
    uniform = ((key[:-1, :-1] == key[:-1, 1:]) & (key[:-1, :-1] == key[1:, :-1])
               & (key[:-1, :-1] == key[1:, 1:])).ravel()
    centre_value, _ = _board_values(config, rays.centres, board_rot, board_t)
    out = np.where(centre_value == _WALL, wall, centre_value)
    mixed = np.flatnonzero(~uniform)
    samples = rays.samples(mixed, w)
    value, _ = _board_values(config, samples.reshape(-1, 2), board_rot, board_t)
    value = value.reshape(len(mixed), -1)
    value = np.where(value == _WALL, wall[mixed, None], value)
    out[mixed] = value.mean(axis=1)
    return out.reshape(h, w)


def chessboard_rig_truth(config: ChessboardRigConfig = ChessboardRigConfig()) -> ChessboardRigTruth:
    """Return what :func:`render_chessboard_rig` renders for ``config``, without rendering: poses and exact corners.

    The board poses come from the same random stream, so the truth is the rendered set's (a test
    that perturbs the exact corners needs no images).
    """
    pose_rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(config.seed).spawn(3)[0]))
    rvecs, tvecs = _draw_poses(config, pose_rng)
    obj = _board_points(config)
    corners = []
    for k, dist, rot, t in _camera_models(config):
        corners.append([cv2.projectPoints(obj, cv2.Rodrigues(rot @ cv2.Rodrigues(rvec)[0])[0], rot @ tvec + t, k,
                                          dist)[0].reshape(-1, 2) for rvec, tvec in zip(rvecs, tvecs, strict=True)])
    return ChessboardRigTruth(config.image_size, config.k_left, np.array(config.dist_left), config.k_right,
                              np.array(config.dist_right), config.rotation_matrix,
                              np.array(config.translation_right_mm), rvecs, tvecs, np.array(corners[0]),
                              np.array(corners[1]), config.square_size_mm)


def render_chessboard_rig(config: ChessboardRigConfig = ChessboardRigConfig()):
    """Render the binocular chessboard set described by ``config``.

    Parameters
    ----------
    config : ChessboardRigConfig
        Cameras, rig, board, poses, noise and seed.

    Returns
    -------
    lefts, rights : list of ndarray (H, W) uint8
        The grey images of each pose, left and right camera.
    truth : ChessboardRigTruth
        Intrinsics, distortion, relative orientation (``T`` in mm), board poses and the exact
        corner positions (pixels).
    """
    seeds = np.random.SeedSequence(config.seed).spawn(3)
    texture_rng, noise_rng = (np.random.Generator(np.random.PCG64(s)) for s in seeds[1:])
    truth = chessboard_rig_truth(config)  # the poses use the first stream
    tex = _wall_texture(texture_rng)
    images = {0: [], 1: []}
    for c, (k, dist, rot, t) in enumerate(_camera_models(config)):
        rays = _camera_rays(config, k, dist)
        for rvec, tvec in zip(truth.board_rvecs, truth.board_tvecs, strict=True):
            images[c].append(_render_view(config, rays, rot, t, cv2.Rodrigues(rvec)[0], tvec, tex))
        del rays
    lefts, rights = [], []
    for left, right in zip(images[0], images[1], strict=True):  # noise in a fixed order: left01, right01, ...
        for img, dest in ((left, lefts), (right, rights)):
            if config.blur_sigma_px > 0:
                img = cv2.GaussianBlur(img, (0, 0), config.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
            noisy = img + noise_rng.normal(0.0, config.noise_sigma, img.shape) if config.noise_sigma > 0 else img
            dest.append(np.clip(np.rint(noisy), 0, 255).astype(np.uint8))
    return lefts, rights, truth


