"""A calibrated stereo rig: both cameras' intrinsics and distortion, the relative orientation and its covariance.

The rig is the data type shared by calibration, rectification, depth, the sequence and the simulators;
it reads and writes its JSON file (``rig.json``) with every value checked."""

from __future__ import annotations

import json
from dataclasses import dataclass

import cv2
import numpy as np

from retinalib.errors import InputError
from retinalib.validation import read_text_input
from retinalib.geometry.rotation import is_rotation, rotation_angle_deg

#: Distortion coefficients named in the order of OpenCV's ``stdDeviationsIntrinsics`` after fx, fy, cx, cy.
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


#: Order of ``RigCalibration.rig_covariance`` (and of :meth:`RigCalibration.parameters`): the right camera's
#: rotation vector (rad; ``R = Rodrigues(r)``) and translation (square_size units) from the left camera, then
#: fx, fy, cx, cy (px), k1, k2 of the left and of the right camera.
RIG_PARAMETERS = ("rx", "ry", "rz", "tx", "ty", "tz",
                  *(f"{name}_{side}" for side in ("left", "right") for name in INTRINSIC_NAMES[:6]))


def named_std(std) -> dict | None:
    """Name OpenCV's intrinsic standard deviations (fx, fy, cx, cy px; k1, k2, p1, p2, k3)."""
    if std is None:
        return None
    std = np.asarray(std, np.float64).ravel()
    return {name: float(std[i]) for i, name in enumerate(INTRINSIC_NAMES) if i < len(std)}


_RIG_KEYS = ("image_size", "camera_matrix_left", "dist_left", "camera_matrix_right", "dist_right", "rotation",
             "translation", "rms_left_px", "rms_right_px", "rms_stereo_px", "pose_covariance", "n_views")


def _json_numbers(value) -> bool:
    """True when a JSON value is a number or (nested) lists of numbers only (no strings, no booleans)."""
    if isinstance(value, list):
        return all(_json_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _json_array(d: dict, key: str, where, shape=None, lengths=None) -> np.ndarray:
    try:
        if not _json_numbers(d[key]):
            raise TypeError
        a = np.asarray(d[key], dtype=np.float64)
    except (TypeError, ValueError, RecursionError):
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
    ``views``, ``per_view_rms_px`` and ``per_view_camera_chi2`` are the per-view checks of a rig
    calibrated from images (None otherwise, or from an older file); ``rig_warnings`` reads them.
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
    views: tuple[tuple[str, str], ...] | None = None  # each pair's (left, right) file as given, or left_images[k] ..
    per_view_rms_px: np.ndarray | None = None  # (n_views, 2): each view's reprojection RMS, left and right camera
    per_view_camera_chi2: np.ndarray | None = None  # (n_views, 2): :func:`one_camera_chi2`, left and right camera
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
            "n_views": self.n_views, "std_intrinsics_left": named_std(self.std_left),
            "std_intrinsics_right": named_std(self.std_right), "rig_parameters": list(RIG_PARAMETERS),
            "rig_covariance": None if self.rig_covariance is None else np.asarray(self.rig_covariance).tolist(),
            "views": None if self.views is None else [list(v) for v in self.views],
            "per_view_rms_px": list_or_none(self.per_view_rms_px),
            "per_view_camera_chi2": list_or_none(self.per_view_camera_chi2), "length_unit": self.length_unit},
            indent=2) + "\n"

    @classmethod
    def from_json(cls, path) -> "RigCalibration":
        """Read a rig JSON written by :meth:`to_json` (older files without the intrinsic sigmas or ``rig_covariance`` too).

        Refused with ``InputError`` naming the file and the key: missing keys, wrong shapes,
        NaN or infinite numbers, a covariance that is not symmetric with a non-negative diagonal, a
        ``rig_covariance`` that is not 18 x 18 symmetric positive semi-definite in the order of
        :data:`RIG_PARAMETERS` or whose pose block differs from ``pose_covariance``, and a rig
        that no calibration of a real stereo rig gives (:func:`rig_geometry_problem`: camera
        matrices, rotation, baseline, distortion, field of view, rectification).
        """
        text = read_text_input(path, "rig calibration JSON", max_bytes=16 << 20)
        try:
            d = json.loads(text)
        except (ValueError, RecursionError) as exc:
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
        dist_left = _json_array(d, "dist_left", path, lengths=(4, 5, 8, 12, 14))
        dist_right = _json_array(d, "dist_right", path, lengths=(4, 5, 8, 12, 14))
        rot = _json_array(d, "rotation", path, (3, 3))
        trans = _json_array(d, "translation", path, (3,))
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
        rig = cls(tuple(size), k_left, dist_left, k_right, dist_right, rot, trans, *rms, cov, n_views,
                  _json_std(d, "std_intrinsics_left", path), _json_std(d, "std_intrinsics_right", path),
                  _json_rig_covariance(d, cov, path), *_json_per_view(d, n_views, path), unit)
        problem = rig_geometry_problem(rig, str(path))
        if problem:
            raise InputError(problem)
        return rig


def _json_per_view(d: dict, n_views: int, where) -> tuple:
    """Read the optional per-view checks (``views``, ``per_view_rms_px``, ``per_view_camera_chi2``; None if absent)."""
    views = d.get("views")
    if views is not None:
        if (not isinstance(views, list) or len(views) != n_views
                or not all(isinstance(v, list) and len(v) == 2 and all(isinstance(n, str) for n in v) for v in views)):
            raise InputError(f"{where}: key 'views' must list n_views ({n_views}) pairs of names [left, right]")
        views = tuple(tuple(v) for v in views)
    out = [views]
    for key in ("per_view_rms_px", "per_view_camera_chi2"):
        if d.get(key) is None:
            out.append(None)
            continue
        try:
            a = np.asarray(d[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{where}: key {key!r} must hold numbers, got {d[key]!r:.80}") from None
        # NaN marks a view the one-camera test could not judge; a negative value or a wrong shape is no check's
        if a.shape != (n_views, 2) or np.any(a < 0) or np.isinf(a).any():
            raise InputError(f"{where}: key {key!r} must be n_views ({n_views}) pairs of numbers >= 0 "
                             f"(left, right), got shape {a.shape}")
        out.append(a)
    return tuple(out)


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


def list_or_none(values):
    """``values`` as (nested) lists for JSON, NaN as null; None stays None."""
    if values is None:
        return None
    a = np.asarray(values, np.float64)
    return np.where(np.isfinite(a), a, None).tolist()


#: fx / fy outside this range is refused (pixels twice as wide as tall, or more); real sensors are square to ~1 %.
RIG_PIXEL_ASPECT_RANGE = (0.5, 2.0)


#: Horizontal and vertical fields of view (deg, from fx, fy, the principal point and the image size) outside this
#: range are refused: fx = 1e12 px is a field of 3e-8 deg, and below 1 deg no chessboard calibrates.
RIG_FIELD_OF_VIEW_DEG_RANGE = (1.0, 170.0)


#: ``|T|`` (the baseline, in the unit of square_size) outside this range is refused (1e300 gives clouds at 1e12).
RIG_BASELINE_RANGE = (1e-9, 1e9)


#: A distortion coefficient beyond this magnitude is refused (real lenses: |k| below ~1, the rational model tens).
RIG_MAX_ABS_DISTORTION = 1e3


#: The cameras rotated more than this (deg) from each other are refused. The project's rigs turn at most 11 deg
#: (above); beyond 45 deg a surface patch seen square-on by one camera is foreshortened by more than cos 45 = 0.7
#: in the other, and the matcher's fixed square windows no longer compare the same patch.
MAX_RELATIVE_ROTATION_DEG = 45.0


#: Either rectifying rotation (stereoRectify's R1, R2) turning its camera by more than this (deg) is refused: image
#: rows are far from epipolar lines (a baseline out of the image plane, or cameras rolled apart). The project's rigs
#: need at most 11.2 deg (above), the rigs that must be refused 45-90; at 30 deg a rectified view is turned by
#: f tan 30 = 0.58 f, the half-width of a 60 deg field, so the rectified images hardly overlap the originals.
RECTIFY_MAX_DEG = 30.0


#: Flagged, not refused: a rectifying rotation above this (deg), beyond the project's rigs' 11.2 deg ...
RECTIFY_WARN_DEG = 15.0


#: ... fx / fy further than this from 1 (real pixels are square to ~1 %; old frame grabbers 0.93 or 1.07) ...
PIXEL_ASPECT_WARN = 0.1


#: ... and focal lengths of the two cameras differing by more than this factor (the matcher's windows then cover
#: surface patches of different sizes; the project's rigs differ by 1 % at most).
FOCAL_RATIO_WARN = 1.25


def stereo_rectify(rig: RigCalibration, alpha: float = 0.0):
    """OpenCV's ``stereoRectify`` of ``rig`` (CALIB_ZERO_DISPARITY): r1, r2, p1, p2, q, roi1, roi2."""
    t = np.asarray(rig.translation, np.float64).reshape(3, 1)
    return cv2.stereoRectify(rig.k_left, rig.dist_left, rig.k_right, rig.dist_right, tuple(rig.image_size),
                             np.asarray(rig.rotation, np.float64), t, alpha=alpha, flags=cv2.CALIB_ZERO_DISPARITY)


def _field_of_view_deg(k, image_size) -> tuple[float, float]:
    """Horizontal and vertical field of view (deg) of camera matrix ``k`` over ``image_size`` (W, H)."""
    (fx, _, cx), (_, fy, cy) = np.asarray(k, np.float64)[:2]
    w, h = image_size
    return (float(np.degrees(np.arctan(cx / fx) + np.arctan((w - cx) / fx))),
            float(np.degrees(np.arctan(cy / fy) + np.arctan((h - cy) / fy))))


#: OpenCV's names of the distortion coefficients, in its order (4 to 14 of them).
_DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tx", "ty")


def _camera_problem(key: str, k: np.ndarray, dist: np.ndarray, image_size) -> str | None:
    """Why one camera (``key``: its JSON key) cannot be a real one, or None."""
    w, h = image_size
    if not (k[0, 0] > 0 and k[1, 1] > 0 and k[1, 0] == 0 and np.allclose(k[2], [0.0, 0.0, 1.0])):
        return f"key {key!r} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
    if not (0 <= k[0, 2] <= w and 0 <= k[1, 2] <= h):
        return f"key {key!r}: principal point ({k[0, 2]:g}, {k[1, 2]:g}) lies outside the {w} x {h} image"
    fx, fy = k[0, 0], k[1, 1]
    lo, hi = RIG_PIXEL_ASPECT_RANGE
    if not lo <= fx / fy <= hi:
        return (f"key {key!r}: fx / fy = {fx / fy:.3g} (fx {fx:.4g}, fy {fy:.4g} px) is outside [{lo:g}, {hi:g}]: "
                "pixels that far from square; a real camera has fx / fy within a few percent of 1")
    fov = _field_of_view_deg(k, image_size)
    lo, hi = RIG_FIELD_OF_VIEW_DEG_RANGE
    if not all(lo <= v <= hi for v in fov):
        return (f"key {key!r}: field of view {fov[0]:.3g} x {fov[1]:.3g} deg (fx {fx:.4g}, fy {fy:.4g} px over "
                f"{w} x {h} px) is outside {lo:g}-{hi:g} deg; a real lens sees a few to ~120 deg (fx about the "
                "image width for 53 deg)")
    d = np.asarray(dist, np.float64).ravel()
    worst = int(np.argmax(np.abs(d))) if d.size else 0
    if d.size and abs(d[worst]) > RIG_MAX_ABS_DISTORTION:
        dist_key = "dist_" + key.rsplit("_", 1)[-1]
        return (f"key {dist_key!r}: distortion coefficient {_DISTORTION_NAMES[worst]} = {d[worst]:.3g} (magnitude "
                f"above {RIG_MAX_ABS_DISTORTION:g}); a real lens has |k| below ~1 (OpenCV's rational model tens)")
    return None


def rig_geometry_findings(rig: RigCalibration) -> tuple[str | None, list[str]]:
    """The first reason no real calibration gives ``rig`` (None if none), and what is unusual about it.

    Each text starts with the key of the rig JSON it concerns (``key 'rotation': ...``).
    """
    size = tuple(rig.image_size)
    arrays = {"camera_matrix_left": rig.k_left, "dist_left": rig.dist_left, "camera_matrix_right": rig.k_right,
              "dist_right": rig.dist_right, "rotation": rig.rotation, "translation": rig.translation}
    for key, value in arrays.items():
        if not np.isfinite(np.asarray(value, np.float64)).all():
            return f"key {key!r} holds NaN or infinite values", []
    ks = {"camera_matrix_left": np.asarray(rig.k_left, np.float64),
          "camera_matrix_right": np.asarray(rig.k_right, np.float64)}
    for (key, k), dist in zip(ks.items(), (rig.dist_left, rig.dist_right), strict=True):
        problem = _camera_problem(key, k, dist, size)
        if problem:
            return problem, []
    rot = np.asarray(rig.rotation, np.float64)
    if not is_rotation(rot):
        return (f"key 'rotation' is not a rotation matrix (R^T R = I and det R = 1 to 1e-6; "
                f"det {np.linalg.det(rot):.6g})"), []
    t = np.asarray(rig.translation, np.float64).ravel()
    scale = float(np.abs(t).max())
    baseline = scale * float(np.linalg.norm(t / scale)) if scale > 0 else 0.0  # no overflow for |T| = 1e300
    lo, hi = RIG_BASELINE_RANGE
    if baseline == 0:
        return "key 'translation' is zero: the two cameras coincide", []
    if not lo <= baseline <= hi:
        return (f"key 'translation': baseline |T| = {baseline:.3g} is outside [{lo:g}, {hi:g}] (in the unit of the "
                "calibration's square size); a real rig's baseline is a few mm to a few m"), []
    relative_deg = rotation_angle_deg(rot)
    if relative_deg > MAX_RELATIVE_ROTATION_DEG:
        return (f"key 'rotation': the cameras are turned {relative_deg:.1f} deg from each other (above "
                f"{MAX_RELATIVE_ROTATION_DEG:g}); a stereo rig's cameras look the same way to within a few degrees "
                "(toe-in or roll of 10 deg at most)"), []
    r1, r2 = stereo_rectify(rig)[:2]
    turn = {"left": rotation_angle_deg(r1), "right": rotation_angle_deg(r2)}
    side = max(turn, key=turn.get)
    centre = -rot.T @ t  # the right camera's centre in the left camera's frame
    out_of_plane_deg = float(np.degrees(np.arcsin(min(1.0, abs(centre[2]) / baseline))))
    geometry = (f"the baseline points {out_of_plane_deg:.0f} deg out of the image plane, the cameras are turned "
                f"{relative_deg:.1f} deg from each other")
    if turn[side] > RECTIFY_MAX_DEG:
        return (f"keys 'rotation', 'translation': rectification would turn the {side} camera by {turn[side]:.1f} deg "
                f"(above {RECTIFY_MAX_DEG:g}; {geometry}): image rows are far from epipolar lines; a side-by-side rig "
                "is rectified by turning each camera a few degrees (at most 11 on the project's rigs)"), []
    warnings = []
    if turn[side] > RECTIFY_WARN_DEG:
        warnings.append(f"keys 'rotation', 'translation': rectification turns the {side} camera by {turn[side]:.1f} "
                        f"deg (above {RECTIFY_WARN_DEG:g}; {geometry}): a strongly verged rig, whose rectified images "
                        "are warped; check the calibration (side-by-side rigs need a few degrees)")
    aspects = {key: k[0, 0] / k[1, 1] for key, k in ks.items()}
    for key, aspect in aspects.items():
        if abs(aspect - 1.0) > PIXEL_ASPECT_WARN:
            warnings.append(f"key {key!r}: fx / fy = {aspect:.3g} (beyond 1 +- {PIXEL_ASPECT_WARN:g}): unusually "
                            "non-square pixels; real sensors are square to ~1 %")
    focal = [np.sqrt(k[0, 0] * k[1, 1]) for k in ks.values()]
    ratio = max(focal) / min(focal)
    if ratio > FOCAL_RATIO_WARN:
        warnings.append(f"keys 'camera_matrix_left', 'camera_matrix_right': focal lengths {focal[0]:.4g} and "
                        f"{focal[1]:.4g} px differ by a factor {ratio:.3g} (above {FOCAL_RATIO_WARN:g}): two unlike "
                        "cameras, whose images the matcher compares at different scales")
    return None, warnings


def rig_geometry_problem(rig: RigCalibration, where: str = "rig") -> str | None:
    """Why no calibration of a real stereo rig gives ``rig`` (one line starting with ``where``), or None.

    Refused: a camera matrix that is not ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` with fx, fy > 0
    or whose principal point lies outside the image; fx / fy outside :data:`RIG_PIXEL_ASPECT_RANGE`;
    a field of view outside :data:`RIG_FIELD_OF_VIEW_DEG_RANGE`; a distortion coefficient beyond
    :data:`RIG_MAX_ABS_DISTORTION`; a rotation that is not one (``R^T R = I``, ``det R = 1`` to
    1e-6); a zero baseline or one outside :data:`RIG_BASELINE_RANGE`; cameras turned more than
    :data:`MAX_RELATIVE_ROTATION_DEG` from each other; a rectifying rotation above
    :data:`RECTIFY_MAX_DEG` (a baseline that is not across the images). The measurements behind
    the limits are listed above them.

    >>> from retinalib.synthetic.house import HouseConfig, house_rig
    >>> rig = house_rig(HouseConfig())
    >>> rig_geometry_problem(rig) is None
    True
    >>> from dataclasses import replace
    >>> print(rig_geometry_problem(replace(rig, translation=np.array([0.0, 0.0, -230.0]))))  # doctest: +ELLIPSIS
    rig: keys 'rotation', 'translation': rectification would turn the left camera by 90.0 deg (above 30; ...)
    """
    problem, _ = rig_geometry_findings(rig)
    return None if problem is None else f"{where}: {problem}"


def rig_geometry_warnings(rig: RigCalibration, where: str = "rig") -> list[str]:
    """What is unusual, though possible, about a rig's geometry (each line starting with ``where``).

    A rectifying rotation above :data:`RECTIFY_WARN_DEG`, fx / fy further than
    :data:`PIXEL_ASPECT_WARN` from 1, or the cameras' focal lengths differing by more than
    :data:`FOCAL_RATIO_WARN`. Empty for a rig :func:`rig_geometry_problem` refuses (that comes first).
    """
    problem, warnings = rig_geometry_findings(rig)
    return [] if problem else [f"{where}: {w}" for w in warnings]


def row_matching_problem(rig: RigCalibration, where: str) -> str | None:
    """Why the rig's pairs cannot be matched along rows as (left, right), or None if they can.

    First :func:`rig_geometry_problem` (a rig no real calibration gives). Then: the matchers
    take the left pixel ``x`` to the right pixel ``x - d`` with ``d > 0``: the camera given as
    right must sit to the right of the left one. A mostly vertical baseline is refused (rows are
    not epipolar lines), and so is a right camera to the left of the left one (``T_x > 0`` in
    OpenCV's ``X_right = R X_left + T``): every disparity would be negative, and a matcher
    searching positive ones returns confident nonsense.
    """
    problem = rig_geometry_problem(rig, where)
    if problem:
        return problem
    t = np.asarray(rig.translation, float)
    if abs(t[0]) < abs(t[1]):
        return (f"{where}: the baseline {t.round(4).tolist()} is mostly vertical; the matcher searches along rows, "
                "so give a side-by-side rig")
    if t[0] > 0:
        return (f"{where}: the camera given as right lies to the left of the left one (translation x = "
                f"{t[0]:.4g} > 0): swap the left and right images, in the calibration and in the pair")
    return None
