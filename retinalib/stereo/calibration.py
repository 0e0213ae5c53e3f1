"""Stereo rig calibration (OpenCV) with the covariance of the relative orientation, and rectification.

Each camera: intrinsics with radial distortion (k1, k2) from chessboard views
(``cv2.calibrateCamera``); the rig: rotation and translation of the right camera relative to
the left (``cv2.stereoCalibrate`` with the intrinsics fixed), then everything refined together
(``cv2.stereoCalibrateExtended``: both cameras' intrinsics, the relative pose and the board
poses, one least-squares problem over the corners of both cameras). OpenCV does not report the
uncertainty of the relative orientation, so it is computed here from the Jacobian of the
same least-squares problem at its solution: unknowns are the relative pose (rotation vector,
translation), both cameras' intrinsics (fx, fy, cx, cy, k1, k2) and every board pose seen by
the left camera; residuals are the corner reprojections in both cameras;
``Cov = s^2 (J^T J)^-1`` with ``s^2`` the residual variance (Koch 1995, sensor calibration),
linearised at stereoCalibrateExtended's joint solution (its board poses included). Marginalised
over the board poses it is kept whole as ``RigCalibration.rig_covariance`` (18 x 18, the order of
:data:`RIG_PARAMETERS`: the relative pose and both cameras' intrinsics, whose errors are one
systematic error shared by every depth map of the rig); its pose block is ``pose_covariance`` and
its diagonal gives each camera's intrinsic standard deviations (``std_left`` / ``std_right``).
On a rendered set with known truth (``retinalib.synthetic.chessboard``) the errors stay within
3 of these sigmas, and 40 recalibrations from corners with 0.1 px noise scatter by 0.85-1.18
times the predicted sigmas (``tests/test_stereo_covariance.py``); holding the intrinsics fixed
at their single-camera values instead left the rotation 15 sigma (of the fixed-intrinsics
covariance) off.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from retinalib.errors import InputError


#: Inner corners per side accepted for a chessboard pattern (OpenCV needs 3; 50 is beyond any printed board).
PATTERN_SIDE_RANGE = (3, 50)
#: Two views whose corners all agree to within this many pixels are the same view given twice.
DUPLICATE_VIEW_PX = 0.5
#: Distortion coefficients named in the order of OpenCV's ``stdDeviationsIntrinsics`` after fx, fy, cx, cy.
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
#: Order of ``RigCalibration.rig_covariance`` (and of :meth:`RigCalibration.parameters`): the right camera's
#: rotation vector (rad; ``R = Rodrigues(r)``) and translation (square_size units) from the left camera, then
#: fx, fy, cx, cy (px), k1, k2 of the left and of the right camera.
RIG_PARAMETERS = ("rx", "ry", "rz", "tx", "ty", "tz",
                  *(f"{name}_{side}" for side in ("left", "right") for name in INTRINSIC_NAMES[:6]))


def check_pattern(pattern, name: str = "pattern") -> tuple[int, int]:
    """Return ``pattern`` as ``(cols, rows)`` inner corners, each side an integer in ``PATTERN_SIDE_RANGE``.

    Checked before anything is allocated, so an absurd pattern (50000 x 50000) costs nothing.

    >>> check_pattern((9, 6))
    (9, 6)
    >>> check_pattern((50000, 50000))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    retinalib.errors.InputError: pattern must be (cols, rows) inner corners, each an integer from 3 to 50, got ...
    """
    lo, hi = PATTERN_SIDE_RANGE
    try:
        sides = tuple(pattern)
    except TypeError:
        sides = ()
    if len(sides) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))
                                  and lo <= v <= hi for v in sides):
        raise InputError(f"{name} must be (cols, rows) inner corners, each an integer from {lo} to {hi}, "
                         f"got {pattern!r}")
    return int(sides[0]), int(sides[1])


def check_square_size(square_size, name: str = "square_size") -> float:
    """Return ``square_size`` (the side of a chessboard square, in the unit wanted for ``T``) if finite and > 0."""
    if isinstance(square_size, (bool, np.bool_)) or not isinstance(square_size, (int, float, np.integer, np.floating)):
        raise InputError(f"{name} must be a finite number > 0 (the side of a square), got {square_size!r}")
    value = float(square_size)
    if not np.isfinite(value) or value <= 0:
        raise InputError(f"{name} must be a finite number > 0 (the side of a square), got {square_size!r}")
    return value


def _grey(image, name: str) -> np.ndarray:
    if isinstance(image, (str, os.PathLike)):
        from retinalib.io import quiet_native_stderr

        if not os.path.isfile(image):
            raise InputError(f"{name}: cannot read image (no such file)")
        with quiet_native_stderr():
            img = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
    else:
        img = np.asarray(image)
    if img is None:
        raise InputError(f"{name}: cannot read image")
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY if img.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
    if img.ndim != 2 or min(img.shape) < 16:
        raise InputError(f"{name}: expected a grey or colour image, got an array of shape {img.shape}")
    if img.dtype != np.uint8:
        if not np.issubdtype(img.dtype, np.number) or not np.isfinite(img).all():
            raise InputError(f"{name}: image values must be finite numbers")
        img = np.clip(img, 0, 255)
    return np.ascontiguousarray(img, np.uint8)


def find_corners(image, pattern=(9, 6), name: str = "image") -> np.ndarray:
    """Return the sub-pixel inner corners (N, 2), pixels, of a ``pattern`` (columns, rows) chessboard, or raise."""
    pattern = check_pattern(pattern)
    grey = _grey(image, name)
    found, corners = cv2.findChessboardCorners(grey, tuple(pattern),
                                               flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        raise InputError(f"{name}: no {pattern[0]}x{pattern[1]} chessboard found (wrong --pattern, or no board)")
    corners = cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
    return corners.reshape(-1, 2)


def board_points(pattern=(9, 6), square_size: float = 1.0) -> np.ndarray:
    """Return the chessboard's inner corners in its own plane (N, 3), row by row, in units of ``square_size``."""
    cols, rows = check_pattern(pattern)
    square_size = check_square_size(square_size)
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_size
    return np.concatenate([grid, np.zeros((len(grid), 1))], axis=1).astype(np.float64)


def _image_name(image, argument: str, k: int) -> str:
    return f"{image} ({argument}[{k}])" if isinstance(image, (str, os.PathLike)) else f"{argument}[{k}]"


def _check_views(images, argument: str) -> list:
    """Refuse fewer than 3 images or the same file given twice (before reading anything)."""
    if isinstance(images, (str, bytes, os.PathLike)) or not hasattr(images, "__len__"):
        raise InputError(f"{argument}: expected a list of images (paths or arrays), got {type(images).__name__}")
    images = list(images)
    if len(images) < 3:
        raise InputError(f"{argument}: need at least 3 distinct chessboard views, got {len(images)}")
    seen: dict[str, int] = {}
    for k, image in enumerate(images):
        if isinstance(image, (str, os.PathLike)):
            key = os.path.realpath(image)
            if key in seen:
                raise InputError(f"{_image_name(image, argument, k)}: the same file as "
                                 f"{_image_name(images[seen[key]], argument, seen[key])}; need distinct views")
            seen[key] = k
    return images


def _refuse_duplicate_views(corners, images, argument: str) -> None:
    """Refuse two views whose corners all agree to within ``DUPLICATE_VIEW_PX`` (the same view given twice)."""
    for a in range(len(corners)):
        for b in range(a):
            if np.max(np.abs(corners[a] - corners[b])) < DUPLICATE_VIEW_PX:
                raise InputError(f"{_image_name(images[a], argument, a)}: shows the same chessboard corners as "
                                 f"{_image_name(images[b], argument, b)} (to within {DUPLICATE_VIEW_PX} px): the "
                                 "same view given twice; calibration needs distinct views")


def _std_dict(std) -> dict | None:
    """Name OpenCV's intrinsic standard deviations (fx, fy, cx, cy px; k1, k2, p1, p2, k3)."""
    if std is None:
        return None
    std = np.asarray(std, np.float64).ravel()
    return {name: float(std[i]) for i, name in enumerate(INTRINSIC_NAMES) if i < len(std)}


_RIG_KEYS = ("image_size", "camera_matrix_left", "dist_left", "camera_matrix_right", "dist_right", "rotation",
             "translation", "rms_left_px", "rms_right_px", "rms_stereo_px", "pose_covariance", "n_views")


def _json_array(d: dict, key: str, where, shape=None, lengths=None) -> np.ndarray:
    try:
        a = np.asarray(d[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: key {key!r} must hold numbers, got {d[key]!r:.80}") from None
    if shape is not None and a.shape != shape:
        raise InputError(f"{where}: key {key!r} must have shape {shape}, got {a.shape}")
    if lengths is not None and (a.ndim != 1 or len(a) not in lengths):
        raise InputError(f"{where}: key {key!r} must be a list of {' or '.join(map(str, lengths))} numbers, "
                         f"got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"{where}: key {key!r} holds NaN or infinite values")
    return a


def _json_std(d: dict, key: str, where) -> np.ndarray | None:
    """Read optional intrinsic standard deviations (a dict by name, or OpenCV's list); None if absent."""
    if key not in d or d[key] is None:
        return None
    value = d[key]
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(INTRINSIC_NAMES))
        if unknown:
            raise InputError(f"{where}: key {key!r} has unknown entries {unknown}")
        value = [value.get(name, 0.0) for name in INTRINSIC_NAMES]
    std = _json_array({key: value}, key, where)
    if std.ndim != 1 or len(std) < 4 or np.any(std < 0):
        raise InputError(f"{where}: key {key!r} must be non-negative standard deviations (fx, fy, cx, cy, ...)")
    return std


def _camera_matrix_ok(k: np.ndarray) -> bool:
    return bool(k[0, 0] > 0 and k[1, 1] > 0 and k[1, 0] == 0 and np.allclose(k[2], [0.0, 0.0, 1.0]))


@dataclass
class RigCalibration:
    """Intrinsics of both cameras, the relative orientation and its covariance.

    ``rotation`` and ``translation`` map left-camera coordinates to the right camera's
    (``X_right = R X_left + T``, OpenCV's ``stereoCalibrate``); ``translation`` is in the unit
    of the calibration's ``square_size``. ``std_left`` / ``std_right`` are the standard
    deviations of each camera's intrinsics in OpenCV's order (fx, fy, cx, cy in px, then k1, k2,
    p1, p2, k3; 0 for coefficients held fixed) from the covariance of the joint calibration
    problem, or None for a rig not calibrated from images (or read from an older file).
    ``rig_covariance`` is the joint covariance (18 x 18, order :data:`RIG_PARAMETERS`) of the
    relative pose and both cameras' intrinsics, marginalised over the board poses; None for a rig
    read from a file written before it was kept (only the pose block is known then).
    """

    image_size: tuple[int, int]
    k_left: np.ndarray
    dist_left: np.ndarray
    k_right: np.ndarray
    dist_right: np.ndarray
    rotation: np.ndarray  # right camera from left camera
    translation: np.ndarray  # in board units (square_size)
    rms_left_px: float
    rms_right_px: float
    rms_stereo_px: float
    pose_covariance: np.ndarray  # 6 x 6: rotation vector (rad), translation
    n_views: int
    std_left: np.ndarray | None = None  # fx, fy, cx, cy (px), k1, k2, p1, p2, k3 standard deviations (OpenCV)
    std_right: np.ndarray | None = None
    rig_covariance: np.ndarray | None = None  # 18 x 18 in the order of RIG_PARAMETERS
    length_unit: str | None = None  # the unit of ``translation`` ("mm", "m"), when the file names it

    @property
    def parameters(self) -> np.ndarray:
        """The rig's parameters (18,) in the order of :data:`RIG_PARAMETERS` (those ``rig_covariance`` describes)."""
        rvec = cv2.Rodrigues(np.asarray(self.rotation, np.float64))[0].ravel()
        cams = [np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2], *np.asarray(d, np.float64).ravel()[:2]])
                for k, d in ((self.k_left, self.dist_left), (self.k_right, self.dist_right))]
        return np.concatenate([rvec, np.asarray(self.translation, np.float64).ravel(), *cams])

    def with_parameters(self, parameters) -> "RigCalibration":
        """Return a copy with the rig's parameters (order :data:`RIG_PARAMETERS`) replaced (p1, p2, k3 kept)."""
        from dataclasses import replace

        theta = np.asarray(parameters, np.float64)
        if theta.shape != (len(RIG_PARAMETERS),) or not np.isfinite(theta).all():
            raise InputError(f"parameters must be {len(RIG_PARAMETERS)} finite numbers (RIG_PARAMETERS), "
                             f"got shape {theta.shape}")
        out = []
        for k, d, p in ((self.k_left, self.dist_left, theta[6:12]), (self.k_right, self.dist_right, theta[12:18])):
            k = np.array(k, np.float64)
            k[0, 0], k[1, 1], k[0, 2], k[1, 2] = p[:4]
            d = np.array(d, np.float64)
            d.ravel()[:2] = p[4:6]
            out += [k, d]
        return replace(self, k_left=out[0], dist_left=out[1], k_right=out[2], dist_right=out[3],
                       rotation=cv2.Rodrigues(theta[:3])[0], translation=theta[3:6].copy())

    @property
    def parameter_covariance(self) -> np.ndarray:
        """Covariance (18 x 18, order :data:`RIG_PARAMETERS`) of :meth:`parameters`.

        ``rig_covariance`` when the rig has it. For a rig read from an older file, the pose block
        with each intrinsic's variance (``std_left`` / ``std_right``; 0 where unknown) on the
        diagonal: the correlations between the intrinsics and the pose are lost there, so this
        is an approximation (recalibrate to get the joint covariance).
        """
        if self.rig_covariance is not None:
            return np.asarray(self.rig_covariance, np.float64)
        cov = np.zeros((len(RIG_PARAMETERS),) * 2)
        cov[:6, :6] = self.pose_covariance
        for start, std in ((6, self.std_left), (12, self.std_right)):
            if std is not None:
                cov[start:start + 6, start:start + 6] = np.diag(np.asarray(std, np.float64).ravel()[:6] ** 2)
        return cov

    @property
    def pose_sigma(self) -> np.ndarray:
        """Standard deviations of (rotation vector [rad], translation [square_size units]) of the right camera."""
        return np.sqrt(np.diag(self.pose_covariance))

    @property
    def baseline(self) -> float:
        """Distance between the projection centres, in square_size units."""
        return float(np.linalg.norm(self.translation))

    @property
    def sigma_baseline(self) -> float:
        """Standard deviation of the baseline (square_size units), propagated from the covariance of ``T``."""
        t = np.asarray(self.translation, np.float64).ravel()
        return float(np.sqrt(t @ np.asarray(self.pose_covariance)[3:, 3:] @ t) / np.linalg.norm(t))

    def to_json(self) -> str:
        return json.dumps({
            "image_size": list(self.image_size), "camera_matrix_left": self.k_left.tolist(),
            "dist_left": self.dist_left.ravel().tolist(), "camera_matrix_right": self.k_right.tolist(),
            "dist_right": self.dist_right.ravel().tolist(), "rotation": self.rotation.tolist(),
            "translation": self.translation.ravel().tolist(), "rms_left_px": self.rms_left_px,
            "rms_right_px": self.rms_right_px, "rms_stereo_px": self.rms_stereo_px,
            "pose_covariance": self.pose_covariance.tolist(), "pose_sigma": self.pose_sigma.tolist(),
            "n_views": self.n_views, "std_intrinsics_left": _std_dict(self.std_left),
            "std_intrinsics_right": _std_dict(self.std_right), "rig_parameters": list(RIG_PARAMETERS),
            "rig_covariance": None if self.rig_covariance is None else np.asarray(self.rig_covariance).tolist(),
            "length_unit": self.length_unit}, indent=2) + "\n"

    @classmethod
    def from_json(cls, path) -> "RigCalibration":
        """Read a rig JSON written by :meth:`to_json` (older files without the intrinsic sigmas or ``rig_covariance`` too).

        Refused with ``InputError`` naming the file and the key: missing keys, wrong shapes,
        NaN or infinite numbers, a camera matrix that is not ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
        with fx, fy > 0, a rotation that is not one (``R^T R = I`` and ``det R = 1`` to 1e-6),
        a zero translation, a covariance that is not symmetric with a non-negative diagonal, a
        ``rig_covariance`` that is not 18 x 18 symmetric positive semi-definite in the order of
        :data:`RIG_PARAMETERS` or whose pose block differs from ``pose_covariance``.
        """
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, ValueError, RecursionError) as exc:
            raise InputError(f"{path}: not a rig calibration JSON ({exc})") from None
        if not isinstance(d, dict):
            raise InputError(f"{path}: not a rig calibration JSON (expected an object)")
        missing = [k for k in _RIG_KEYS if k not in d]
        if missing:
            raise InputError(f"{path}: missing key(s) {', '.join(map(repr, missing))}")
        size = d["image_size"]
        if (not isinstance(size, list) or len(size) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
            raise InputError(f"{path}: key 'image_size' must be [width, height] positive integers, got {size!r:.80}")
        k_left = _json_array(d, "camera_matrix_left", path, (3, 3))
        k_right = _json_array(d, "camera_matrix_right", path, (3, 3))
        for key, k in (("camera_matrix_left", k_left), ("camera_matrix_right", k_right)):
            if not _camera_matrix_ok(k):
                raise InputError(f"{path}: key {key!r} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
            if not (0 <= k[0, 2] <= size[0] and 0 <= k[1, 2] <= size[1]):
                raise InputError(f"{path}: key {key!r}: principal point ({k[0, 2]:g}, {k[1, 2]:g}) lies outside the "
                                 f"{size[0]} x {size[1]} image")
        dist_left = _json_array(d, "dist_left", path, lengths=(4, 5, 8, 12, 14))
        dist_right = _json_array(d, "dist_right", path, lengths=(4, 5, 8, 12, 14))
        rot = _json_array(d, "rotation", path, (3, 3))
        if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(rot) - 1.0) > 1e-6:
            raise InputError(f"{path}: key 'rotation' is not a rotation matrix (R^T R = I and det R = 1 to 1e-6; "
                             f"det {np.linalg.det(rot):.6g})")
        trans = _json_array(d, "translation", path, (3,))
        if not np.linalg.norm(trans) > 0:
            raise InputError(f"{path}: key 'translation' is zero: the two cameras coincide")
        rms = []
        for key in ("rms_left_px", "rms_right_px", "rms_stereo_px"):
            v = d[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise InputError(f"{path}: key {key!r} must be a finite number >= 0, got {v!r:.80}")
            rms.append(float(v))
        cov = _json_array(d, "pose_covariance", path, (6, 6))
        if np.abs(cov - cov.T).max() > 1e-9 * max(np.abs(cov).max(), 1e-300) or np.any(np.diag(cov) < 0):
            raise InputError(f"{path}: key 'pose_covariance' must be symmetric with a non-negative diagonal")
        n_views = d["n_views"]
        if isinstance(n_views, bool) or not isinstance(n_views, int) or n_views < 0:
            raise InputError(f"{path}: key 'n_views' must be a whole number >= 0, got {n_views!r:.80}")
        unit = d.get("length_unit")
        if unit is not None and not (isinstance(unit, str) and 0 < len(unit) <= 20 and unit.isprintable()):
            raise InputError(f"{path}: key 'length_unit' must be a short name of the translation's unit (e.g. \"mm\"), "
                             f"got {unit!r:.80}")
        return cls(tuple(size), k_left, dist_left, k_right, dist_right, rot, trans, *rms, cov, n_views,
                   _json_std(d, "std_intrinsics_left", path), _json_std(d, "std_intrinsics_right", path),
                   _json_rig_covariance(d, cov, path), unit)


def _json_rig_covariance(d: dict, pose_cov: np.ndarray, where) -> np.ndarray | None:
    """Read the optional ``rig_covariance`` (None if absent: an older file), checked against ``pose_covariance``."""
    if d.get("rig_covariance") is None:
        return None
    names = d.get("rig_parameters", list(RIG_PARAMETERS))
    if names != list(RIG_PARAMETERS):
        raise InputError(f"{where}: key 'rig_parameters' must be {list(RIG_PARAMETERS)}, got {names!r:.200}")
    n = len(RIG_PARAMETERS)
    cov = _json_array(d, "rig_covariance", where, (n, n))
    scale = max(float(np.abs(cov).max()), 1e-300)
    if np.abs(cov - cov.T).max() > 1e-9 * scale:
        raise InputError(f"{where}: key 'rig_covariance' must be symmetric")
    # eigenvalues are scaled per parameter first: the diagonal spans many orders of magnitude
    sd = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    if np.any(np.diag(cov) < 0) or np.linalg.eigvalsh(cov / np.outer(sd, sd)).min() < -1e-9:
        raise InputError(f"{where}: key 'rig_covariance' must be positive semi-definite")
    if np.abs(cov[:6, :6] - pose_cov).max() > 1e-9 * max(float(np.abs(pose_cov).max()), 1e-300):
        raise InputError(f"{where}: key 'rig_covariance': its pose block (the first 6 rows and columns) differs "
                         "from 'pose_covariance'")
    return cov


_INTRINSIC_COLUMNS = [6, 7, 8, 9, 10, 11]  # fx, fy, cx, cy, k1, k2 in the Jacobian of cv2.projectPoints


def _joint_problem(obj, corners_l, corners_r, rig_r, rig_t, poses, k1, d1, k2, d2):
    """Return the Jacobian (2 N, 18 + 6 n_views) and residuals (2 N,) of the joint reprojection problem.

    Unknowns in the order of :data:`RIG_PARAMETERS`, then each board pose seen by the left camera
    (rotation vector, translation); residuals: the corner reprojections (px), left then right
    camera of each view. The rotation's columns are derivatives in the rotation vector ``r`` of
    ``R = Rodrigues(r)`` (``cv2.composeRT``), as :meth:`RigCalibration.with_parameters` perturbs it.
    """
    n_views = len(poses)
    n_obs = 2 * len(obj)
    n_par = 18 + 6 * n_views
    rows, resid = [], []
    rvec_rig = cv2.Rodrigues(rig_r)[0]
    for i, (rv, tv) in enumerate(poses):
        b = 18 + 6 * i
        # left camera: depends on the board pose and the left intrinsics
        proj, jac = cv2.projectPoints(obj, rv, tv, k1, d1)
        j = np.zeros((n_obs, n_par))
        j[:, b:b + 6] = jac[:, :6]
        j[:, 6:12] = jac[:, _INTRINSIC_COLUMNS]
        rows.append(j)
        resid.append((proj.reshape(-1, 2) - corners_l[i]).reshape(-1))
        # right camera: pose = rig o board pose, and the right intrinsics
        r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = cv2.composeRT(rv, tv, rvec_rig,
                                                                                              rig_t)
        proj, jac = cv2.projectPoints(obj, r3, t3, k2, d2)
        jr, jt = jac[:, 0:3], jac[:, 3:6]
        j = np.zeros((n_obs, n_par))
        j[:, 0:3] = jr @ dr3dr2 + jt @ dt3dr2
        j[:, 3:6] = jr @ dr3dt2 + jt @ dt3dt2
        j[:, 12:18] = jac[:, _INTRINSIC_COLUMNS]
        j[:, b:b + 3] = jr @ dr3dr1 + jt @ dt3dr1
        j[:, b + 3:b + 6] = jr @ dr3dt1 + jt @ dt3dt1
        rows.append(j)
        resid.append((proj.reshape(-1, 2) - corners_r[i]).reshape(-1))
    return np.concatenate(rows), np.concatenate(resid)


def _joint_covariance(obj, corners_l, corners_r, rig_r, rig_t, poses, k1, d1, k2, d2):
    """Covariance (18 + 6 n_views square) of the joint reprojection problem's unknowns (:func:`_joint_problem`).

    Unknowns: the relative pose (rotation vector, translation), each camera's intrinsics
    (fx, fy, cx, cy, k1, k2: estimated from the same views, so their uncertainty is part of the
    relative orientation's; holding them fixed would understate it several times) and every board
    pose seen by the left camera. Residuals: the corner reprojections in both cameras.
    ``Cov = s^2 (J^T J)^-1`` with ``s^2`` the residual variance; its leading 18 x 18 block is the
    covariance of the rig marginalised over the board poses.
    """
    jac_all, r = _joint_problem(obj, corners_l, corners_r, rig_r, rig_t, poses, k1, d1, k2, d2)
    dof = max(len(r) - jac_all.shape[1], 1)
    s2 = float(r @ r / dof)
    cov = s2 * np.linalg.inv(jac_all.T @ jac_all)
    return (cov + cov.T) / 2


def _joint_solution(obj, corners_l, corners_r, size) -> dict:
    """Solve the rig from matched corners (lists of (N, 2) px per view) of the board points ``obj`` (N, 3).

    Per-camera ``calibrateCamera``, ``stereoCalibrate`` with those intrinsics fixed, then
    ``stereoCalibrateExtended`` refining everything together. Returns that joint solution (its
    intrinsics, relative pose and board poses), the corners as solved (float32 rounded, as
    float64) and the RMS values: what :func:`_joint_problem` is linearised at.
    """
    objs = [np.asarray(obj, np.float32)] * len(corners_l)
    cl = [np.asarray(c, np.float32).reshape(-1, 2) for c in corners_l]
    cr = [np.asarray(c, np.float32).reshape(-1, 2) for c in corners_r]
    size = tuple(int(v) for v in size)
    flags = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST  # radial k1, k2 (Koch's model)
    rms_l, k1, d1, _, _ = cv2.calibrateCamera(objs, cl, size, None, None, flags=flags)
    rms_r, k2, d2, _, _ = cv2.calibrateCamera(objs, cr, size, None, None, flags=flags)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-10)
    _, k1, d1, k2, d2, rot, trans, _, _ = cv2.stereoCalibrate(objs, cl, cr, k1, d1, k2, d2, size,
                                                              flags=cv2.CALIB_FIX_INTRINSIC, criteria=criteria)
    # refine both cameras' intrinsics with the relative pose: the rigid rig ties the two calibrations
    # together, and this joint least-squares solution is the one whose covariance is computed below
    rms_s, k1, d1, k2, d2, rot, trans, _, _, rv_l, tv_l, _ = cv2.stereoCalibrateExtended(
        objs, cl, cr, k1, d1, k2, d2, size, rot, trans,
        flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_USE_EXTRINSIC_GUESS, criteria=criteria)
    return {"obj": np.asarray(obj, np.float64), "corners_l": [np.asarray(c, np.float64) for c in cl],
            "corners_r": [np.asarray(c, np.float64) for c in cr], "rig_r": rot, "rig_t": trans,
            "poses": list(zip(rv_l, tv_l, strict=True)), "k1": k1, "d1": d1, "k2": k2, "d2": d2,
            "size": size, "rms": (float(rms_l), float(rms_r), float(rms_s))}


#: The entries of :func:`_joint_solution` that :func:`_joint_problem` and :func:`_joint_covariance` take.
_PROBLEM_KEYS = ("obj", "corners_l", "corners_r", "rig_r", "rig_t", "poses", "k1", "d1", "k2", "d2")


def _calibrate_from_corners(obj, corners_l, corners_r, size) -> RigCalibration:
    """Calibrate the rig from matched corners (:func:`_joint_solution`) with the covariance at its solution."""
    sol = _joint_solution(obj, corners_l, corners_r, size)
    cov = _joint_covariance(**{k: sol[k] for k in _PROBLEM_KEYS})
    rig_cov = cov[:18, :18].copy()  # marginal of a Gaussian: the block of the rig's parameters
    sd = np.sqrt(np.diag(rig_cov))
    fixed = np.zeros(len(INTRINSIC_NAMES) - 6)  # p1, p2, k3 are held at 0
    return RigCalibration(sol["size"], sol["k1"], sol["d1"], sol["k2"], sol["d2"], sol["rig_r"], sol["rig_t"].ravel(),
                          *sol["rms"], rig_cov[:6, :6].copy(), len(corners_l), np.concatenate([sd[6:12], fixed]),
                          np.concatenate([sd[12:18], fixed]), rig_cov)


def calibrate_rig(left_images, right_images, pattern=(9, 6), square_size: float = 1.0) -> RigCalibration:
    """Calibrate a stereo rig from pairs of chessboard images (paths or arrays).

    Parameters
    ----------
    left_images, right_images : sequence of path or ndarray
        The pairs, in the same order (at least 3 distinct views).
    pattern : (int, int)
        Inner corners (columns, rows) of the chessboard, each 3 to 50.
    square_size : float
        Side of a square; the translation (and baseline) come out in this unit.

    Returns
    -------
    RigCalibration
        Intrinsics (k1, k2 radial distortion) of each camera and the relative orientation, refined
        jointly, with their standard deviations / covariance from the joint problem;
        ``rms_left_px`` / ``rms_right_px`` are the single-camera calibrations' reprojection RMS,
        ``rms_stereo_px`` the joint solution's.

    Raises
    ------
    InputError
        Naming the argument or image: a bad pattern or square size, lists of different lengths,
        fewer than 3 views, the same view given twice (the same file, or corners agreeing to
        within ``DUPLICATE_VIEW_PX``), images of different sizes, no chessboard found.
    """
    pattern = check_pattern(pattern)
    square_size = check_square_size(square_size)
    left_images = _check_views(left_images, "left_images")
    right_images = _check_views(right_images, "right_images")
    if len(left_images) != len(right_images):
        raise InputError(f"left_images has {len(left_images)} images and right_images {len(right_images)}: "
                         "need pairs, one right image per left image")
    obj = board_points(pattern, square_size)
    corners_l, corners_r, size = [], [], None
    for k, (li, ri) in enumerate(zip(left_images, right_images, strict=True)):
        name_l, name_r = _image_name(li, "left_images", k), _image_name(ri, "right_images", k)
        gl, gr = _grey(li, name_l), _grey(ri, name_r)
        if gl.shape != gr.shape:
            raise InputError(f"{name_l}, {name_r}: image sizes differ ({gl.shape[1]} x {gl.shape[0]} vs "
                             f"{gr.shape[1]} x {gr.shape[0]})")
        if size is not None and gl.shape[::-1] != size:
            raise InputError(f"{name_l}: image size {gl.shape[1]} x {gl.shape[0]} differs from the first pair's "
                             f"{size[0]} x {size[1]}")
        size = gl.shape[::-1]
        corners_l.append(find_corners(gl, pattern, name_l))
        corners_r.append(find_corners(gr, pattern, name_r))
    _refuse_duplicate_views(corners_l, left_images, "left_images")
    _refuse_duplicate_views(corners_r, right_images, "right_images")
    return _calibrate_from_corners(obj, corners_l, corners_r, size)


@dataclass
class Rectification:
    """Rectifying rotations and projections (OpenCV ``stereoRectify``) and the remap tables."""

    r_left: np.ndarray
    r_right: np.ndarray
    p_left: np.ndarray
    p_right: np.ndarray
    q: np.ndarray
    maps_left: tuple
    maps_right: tuple

    @property
    def focal_px(self) -> float:
        return float(self.p_left[0, 0])

    @property
    def baseline(self) -> float:
        """Baseline in calibration units (positive)."""
        return float(abs(self.p_right[0, 3] / self.p_right[0, 0]))


def rectify(rig: RigCalibration, alpha: float = 0.0) -> Rectification:
    """Return the rectification of ``rig`` onto coplanar virtual cameras (rows are epipolar lines)."""
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(rig.k_left, rig.dist_left, rig.k_right, rig.dist_right,
                                                rig.image_size, rig.rotation, rig.translation.reshape(3, 1), alpha=alpha,
                                                flags=cv2.CALIB_ZERO_DISPARITY)
    ml = cv2.initUndistortRectifyMap(rig.k_left, rig.dist_left, r1, p1, rig.image_size, cv2.CV_32FC1)
    mr = cv2.initUndistortRectifyMap(rig.k_right, rig.dist_right, r2, p2, rig.image_size, cv2.CV_32FC1)
    return Rectification(r1, r2, p1, p2, q, ml, mr)


def rectify_pair(rect: Rectification, left, right):
    """Return the rectified left and right images (bilinear resampling).

    The matcher sees the resampled images, so the interpolation's error becomes disparity
    error. Measured: on the independent verged sequence (tests/independent_sequence.py,
    480 x 360, 1 grey level of noise) Lanczos resampling lowers one pair's median depth error
    from 0.34 to 0.26 mm, but on the rendered fundus pair (noisier against its texture) it raises
    the improved mode's mean disparity error from 0.41 to 0.47 px and the faithful mode's from
    0.50 to 0.62 px (cubic: in between; Lanczos and a 0.7 px Gaussian: mixed). Bilinear is kept.
    """
    return (cv2.remap(np.asarray(left), *rect.maps_left, cv2.INTER_LINEAR),
            cv2.remap(np.asarray(right), *rect.maps_right, cv2.INTER_LINEAR))


def rectified_corner_offsets(rig: RigCalibration, rect: Rectification, corners_left, corners_right) -> np.ndarray:
    """Return the vertical disparity (y_left - y_right, px) of matched corners after rectification."""
    yl = cv2.undistortPoints(np.asarray(corners_left, np.float64).reshape(-1, 1, 2), rig.k_left, rig.dist_left,
                             R=rect.r_left, P=rect.p_left).reshape(-1, 2)[:, 1]
    yr = cv2.undistortPoints(np.asarray(corners_right, np.float64).reshape(-1, 1, 2), rig.k_right, rig.dist_right,
                             R=rect.r_right, P=rect.p_right).reshape(-1, 2)[:, 1]
    return yl - yr


@dataclass
class CameraCalibration:
    """One camera's intrinsics and distortion (OpenCV's model), from chessboard views."""

    image_size: tuple[int, int]
    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray  # k1, k2, p1, p2, k3 (OpenCV order)
    rms_px: float
    n_views: int
    std_intrinsics: np.ndarray  # fx, fy, cx, cy, k1, k2, p1, p2, k3 ... standard deviations (OpenCV)

    @property
    def sigma(self) -> dict:
        """OpenCV's standard deviations by name: fx, fy, cx, cy (px), k1, k2, p1, p2, k3."""
        return _std_dict(self.std_intrinsics)

    def to_json(self) -> str:
        """JSON with ``std_intrinsics`` as a mapping name -> standard deviation (fx, fy, cx, cy in px)."""
        return json.dumps({"image_size": list(self.image_size), "camera_matrix": self.camera_matrix.tolist(),
                           "dist_coeffs": self.dist_coeffs.ravel().tolist(), "rms_px": self.rms_px,
                           "n_views": self.n_views, "std_intrinsics": self.sigma}, indent=2) + "\n"

    def undistort_points(self, points_px) -> np.ndarray:
        """Return pixel points (N, 2) with the lens distortion removed (same camera matrix)."""
        pts = np.asarray(points_px, np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(pts, self.camera_matrix, self.dist_coeffs, P=self.camera_matrix).reshape(-1, 2)


def calibrate_camera(images, pattern=(9, 6), square_size: float = 1.0) -> CameraCalibration:
    """Calibrate one camera from chessboard images (Zhang's method via ``cv2.calibrateCameraExtended``).

    Full OpenCV model (k1, k2, p1, p2, k3); ``std_intrinsics`` holds OpenCV's standard deviations
    (fx, fy, cx, cy in px, then the distortion coefficients). Refused with ``InputError`` naming
    the argument or image: a bad pattern or square size, fewer than 3 views, the same view given
    twice (the same file, or corners agreeing to within ``DUPLICATE_VIEW_PX``), images of
    different sizes, no chessboard found.
    """
    pattern = check_pattern(pattern)
    square_size = check_square_size(square_size)
    images = _check_views(images, "images")
    obj = board_points(pattern, square_size).astype(np.float32)
    corners, size = [], None
    for k, image in enumerate(images):
        name = _image_name(image, "images", k)
        grey = _grey(image, name)
        if size is not None and grey.shape[::-1] != size:
            raise InputError(f"{name}: image size {grey.shape[1]} x {grey.shape[0]} differs from the first image's "
                             f"{size[0]} x {size[1]}")
        size = grey.shape[::-1]
        corners.append(find_corners(grey, pattern, name).astype(np.float32))
    _refuse_duplicate_views(corners, images, "images")
    rms, k, dist, _, _, std_in, _, _ = cv2.calibrateCameraExtended([obj] * len(corners), corners, size, None, None)
    return CameraCalibration(tuple(size), k, dist.ravel(), float(rms), len(corners), std_in.ravel())


# ---------------------------------------------------------------- verdict

#: A calibration is flagged unreliable when its corners fit worse than this (px RMS) ...
MAX_CALIBRATION_RMS_PX = 1.0
#: ... when a focal length's standard deviation exceeds this fraction of it ...
MAX_RELATIVE_FOCAL_SIGMA = 0.01
#: ... when the principal point's exceeds this fraction of the image side ...
MAX_PRINCIPAL_SIGMA_FRACTION = 0.02
#: ... when a radial coefficient's exceeds this (normalised coordinates: the coefficient is undetermined) ...
MAX_DISTORTION_SIGMA = 0.5
#: ... or, for a rig, when the baseline's exceeds this fraction of it.
MAX_RELATIVE_BASELINE_SIGMA = 0.02


def camera_warnings(camera_matrix, sigma: dict, rms_px: float, image_size, label: str = "camera") -> list[str]:
    """Return why a camera calibration cannot be trusted (empty when it can), from its own standard deviations.

    >>> k = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    >>> camera_warnings(k, {"fx": 0.2, "fy": 0.2, "cx": 0.3, "cy": 0.3, "k1": 0.001}, 0.2, (640, 480))
    []
    >>> found = camera_warnings(k, {"fx": 40.0, "fy": 0.2, "cx": 0.3, "cy": 0.3, "k2": 248.0}, 1.1, (640, 480))
    >>> [w.split(":")[1].split()[0] for w in found]  # RMS, fx and k2
    ['reprojection', 'fx', 'distortion']
    """
    k = np.asarray(camera_matrix, float)
    out = []
    if rms_px > MAX_CALIBRATION_RMS_PX:
        out.append(f"{label}: reprojection RMS {rms_px:.3g} px (above {MAX_CALIBRATION_RMS_PX:g} px): the corners do "
                   "not fit one camera model (a moved lens, a warped or mis-detected board, or mixed cameras)")
    for name, value in (("fx", k[0, 0]), ("fy", k[1, 1])):
        if sigma.get(name, 0.0) > MAX_RELATIVE_FOCAL_SIGMA * value:
            out.append(f"{label}: {name} = {value:.1f} ± {sigma[name]:.2g} px is poorly determined (sigma above "
                       f"{100 * MAX_RELATIVE_FOCAL_SIGMA:g} %): add views with the board tilted and at other distances")
    for name, side in (("cx", image_size[0]), ("cy", image_size[1])):
        if sigma.get(name, 0.0) > MAX_PRINCIPAL_SIGMA_FRACTION * side:
            out.append(f"{label}: {name} ± {sigma[name]:.2g} px is poorly determined (sigma above "
                       f"{100 * MAX_PRINCIPAL_SIGMA_FRACTION:g} % of the image side)")
    for name in ("k1", "k2", "k3"):
        if sigma.get(name, 0.0) > MAX_DISTORTION_SIGMA:
            out.append(f"{label}: distortion coefficient {name} ± {sigma[name]:.2g} is undetermined: the views do not "
                       "reach far enough into the image corners, or are too few")
    return out


def calibration_warnings(calib: CameraCalibration) -> list[str]:
    """Return why a single-camera calibration cannot be trusted (see :func:`camera_warnings`)."""
    return camera_warnings(calib.camera_matrix, calib.sigma, calib.rms_px, calib.image_size)


def rig_warnings(rig: RigCalibration) -> list[str]:
    """Return why a rig calibration cannot be trusted: each camera's verdict, the stereo RMS and the baseline's sigma."""
    out = []
    for label, k, std, rms in (("left camera", rig.k_left, rig.std_left, rig.rms_left_px),
                               ("right camera", rig.k_right, rig.std_right, rig.rms_right_px)):
        out += camera_warnings(k, _std_dict(std) or {}, rms, rig.image_size, label)
    if rig.rms_stereo_px > MAX_CALIBRATION_RMS_PX:
        out.append(f"rig: stereo reprojection RMS {rig.rms_stereo_px:.3g} px (above {MAX_CALIBRATION_RMS_PX:g} px): "
                   "are the left and right lists in the same order, one pair per board pose?")
    if rig.sigma_baseline > MAX_RELATIVE_BASELINE_SIGMA * rig.baseline:
        out.append(f"rig: baseline {rig.baseline:.4g} ± {rig.sigma_baseline:.2g} is poorly determined (sigma above "
                   f"{100 * MAX_RELATIVE_BASELINE_SIGMA:g} %)")
    return out


def row_matching_problem(rig: RigCalibration, where: str) -> str | None:
    """Why the rig's pairs cannot be matched along rows as (left, right), or None if they can.

    The matchers take the left pixel ``x`` to the right pixel ``x - d`` with ``d > 0``: the
    camera given as right must sit to the right of the left one. A mostly vertical baseline is
    refused (rows are not epipolar lines), and so is a right camera to the left of the left one
    (``T_x > 0`` in OpenCV's ``X_right = R X_left + T``): every disparity would be negative,
    and a matcher searching positive ones returns confident nonsense.
    """
    t = np.asarray(rig.translation, float)
    if abs(t[0]) < abs(t[1]):
        return (f"{where}: the baseline {t.round(4).tolist()} is mostly vertical; the matcher searches along rows, "
                "so give a side-by-side rig")
    if t[0] > 0:
        return (f"{where}: the camera given as right lies to the left of the left one (translation x = "
                f"{t[0]:.4g} > 0): swap the left and right images, in the calibration and in the pair")
    return None
