"""Independent synthetic stereo sequences (a verged rig moving round a blob).

This module is written independently of ``retinalib`` (it imports nothing
from it, and was written without reading the library's own sequence
renderer, stereo or sequence code), so that dense stereo, camera tracking and
Kalman fusion are tested on scenes that share none of the library's
assumptions.  Only what the library receives (PNG frames, ``rig.json``,
``poses.json``) follows the library's data contract.

Conventions of this simulator
-----------------------------
* Lengths.  Everything is built and rendered in millimetres.  With
  ``unit="m"`` only the *outputs* are converted, by multiplying the
  millimetre values by exactly ``1e-3`` (rig translation, poses, depth maps,
  :meth:`StereoSequence.relative_pose`, :meth:`StereoSequence.depth_at`,
  :meth:`StereoSequence.distance_to_surface`); the images are bit-identical
  between the two units.
* World frame: right-handed, ``y`` up, millimetres, its own origin (the
  object is *not* at the origin and the background plane is not axis aligned).
* Scene: a union of three overlapping spheres (a curved blob with no planar
  face; ray intersection and distance to the surface are exact and analytic)
  whose main sphere's centre is ``distance_mm`` from the left camera of
  frame 0 and lies on that camera's optical axis, in front of an infinite
  plane ``background_factor - 1`` times ``distance_mm`` behind the rotation
  pivot.  The plane's normal points from the pivot to the left-camera centre
  of the middle of the sequence (the motion below at ``k = (n_frames - 1) /
  2``), tilted by ``background_tilt_deg``, so that every ray of every frame
  hits it (every pixel has a finite depth, at most ``MAX_DEPTH_FACTOR`` (6) x
  ``distance_mm``; checked, a :class:`GeometryError` otherwise: e.g. a total
  rotation ``(n_frames - 1) * step_deg`` above about 100 deg).  All sphere
  sizes and offsets scale with ``distance_mm`` (the blob covers about 38-47 %
  of the left frame whatever the distance or image size).  In frame 0 the
  blob's depth is 0.79-0.95 x ``distance_mm`` and the background's 1.55-2.3 x
  (median 1.8 x); over 10 frames the blob spans 0.64-0.98 x (the rig
  approaches) and the background 1.4-2.2 x at 3 deg per frame, 1.4-2.6 x at
  5 deg and 1.4-3.1 x (the corners of the last frames) at 7 deg.
* Texture: a solid texture in world coordinates (brightness constancy holds
  exactly; constant lighting, no shading, no specularities), a sum of
  ``n_waves`` 3-D plane waves ``a_i cos(k_i . (X - X0) + phi_i)`` with random
  directions, wavelengths log-uniform between ``wavelength_px`` (in pixels at
  the surface's nominal distance: ``distance_mm`` for the object,
  ``background_factor * distance_mm`` for the plane) and amplitudes ``~
  sqrt(wavelength)``; the object and the background have different waves and
  grey levels (object mean 132, background mean 118, standard deviation about
  40 grey levels, clipping well under 1 %).  Evaluated in float32.
* Cameras are built in an OpenGL-like frame (looking down ``-z``, ``y`` up,
  ``x`` right; a camera's orientation ``C_gl`` has the camera axes as
  columns, in world coordinates) and converted to OpenCV:
  ``R_cv = diag(1, -1, -1) C_gl^T`` and ``t = -R_cv c`` for the centre
  ``c``, so that ``X_cam = R_cv X_world + t`` (OpenCV axes: ``x`` right,
  ``y`` down, ``z`` forward).  Pixels ``(u, v)``: origin at the centre of the
  top-left pixel, ``u = cx + fx * xd``, ``v = cy + fy * yd`` where ``(xd,
  yd)`` is OpenCV's 5-coefficient distortion (k1, k2, p1, p2, k3) of the
  normalised ``(X/Z, Y/Z)``.
* Rig (verged, not rectified): the left camera of frame 0 looks at the main
  sphere's centre from azimuth 25 deg, elevation 12 deg (above), rolled
  ``rig_roll_deg`` about its axis.  The right camera's centre is
  ``baseline_mm`` from the left one along ``(1, 0.012, -0.02)`` (normalised)
  of the left GL frame (to the right, mostly along ``x``), and its
  orientation is ``C_R = C_L R_y(toe_in_deg) R_x(tilt_deg) R_z(roll_deg)``
  (GL axes): it turns toward the left camera by the whole toe-in, so the two
  optical axes converge in front of the rig.  ``rig.json`` holds ``rotation``
  and ``translation`` with ``X_right = R X_left + T`` (OpenCV stereoCalibrate;
  ``T_x < 0``).  Intrinsics differ per camera (fx 790 vs 815 px at 640 px
  width, fy/fx = 1.004 and 0.997, principal points (+9, -6) and (-12, +5) px
  from the image centre ``((W-1)/2, (H-1)/2)``; all scaled by ``W / 640``),
  and so does the distortion (left k1 -0.025, k2 0.006, p1 1.5e-4, p2 -1e-4;
  right k1 0.018, k2 -0.004, p1 -1e-4, p2 2e-4; ``distortion=False`` makes
  them zero).
* Motion: the RIG moves through a static world.  Frame ``k``'s rig is frame
  0's rig first translated by the drift ``o_k`` and then rotated by ``k *
  step_deg`` about an axis through the pivot (a point near the object, offset
  from the main sphere's centre): ``X -> P + Rot_k (X + o_k - P)``.  The
  drift is ``o_k = drift_fraction * distance_mm * (0.45 k f + 1.5 sin(0.9 k)
  x + (1 - cos(0.7 k)) y)`` with ``f``, ``x``, ``y`` frame 0's left-camera
  forward, right and up directions: a steady approach (0.45 x 2 % of the
  distance per frame by default) plus a bounded lateral wobble, a few per
  cent of the distance per frame in all, so the object stays in view.  The
  axis is ``axis_tilt_deg`` off frame 0's left-camera ``y`` axis (leaning
  towards its ``x`` and ``z``) and is not a world axis, so the frame-to-frame
  motion is a general 6-dof motion (not the same from frame to frame) whose
  rotation angle is exactly ``step_deg``.
* Poses: ``poses[k] = (R_k, t_k)`` maps WORLD points into frame ``k``'s LEFT
  camera (the real, unrectified, distorted left camera; OpenCV axes):
  ``X_k = R_k X_world + t_k``; :meth:`StereoSequence.relative_pose` gives
  ``X_k = R X_j + t`` between left cameras.
* Depth: ``depth_left[k]`` is the OpenCV ``z`` of the first surface hit by
  the ray through each left pixel CENTRE (through the camera's own
  distortion), in the output unit.  ``object_mask_left[k]``: that surface is
  the blob.  :meth:`StereoSequence.distance_to_surface` takes points in frame
  0's left camera frame (OpenCV axes).
* Rendering: per pixel ``supersample x supersample`` rays at offsets
  ``(i + 0.5) / S - 0.5`` px (box filter), each ray through the camera's own
  distortion (OpenCV's model inverted by Newton's method,
  :func:`undistort_normalized`), exact ray casting, the texture value of the
  hit point, the mean over the samples, optional Gaussian noise
  (``noise_grey``), rounding and clipping to uint8.  Grey images.
* Randomness: ``SeedSequence(seed).spawn(2)`` gives two
  ``numpy.random.Generator`` streams, the first for the texture, the second
  for the noise; the geometry is fixed by the parameters.  The same seed
  gives bit-identical images (also whatever ``threads``: the texture uses
  elementwise float32 arithmetic only, no BLAS).
* Files (:func:`write_sequence`): ``00_left.png``, ``00_right.png``, ...
  (8-bit grey, two digits while there are at most 100 frames), ``rig.json``
  (the library's rig contract, exact: zero rms and covariance,
  ``n_views`` 0), ``poses.json`` (``{"length_unit", "frames": [{"frame",
  "rotation", "translation"}]}``, world -> left camera as above) and
  ``truth.json`` (the parameters, left and right poses, the scene in world and
  in frame 0's left camera, the drift, the axis and :meth:`StereoSequence.summary`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

__all__ = [
    "GeometryError",
    "SequenceParams",
    "StereoSequence",
    "distort_normalized",
    "undistort_normalized",
    "make_sequence",
    "write_sequence",
]

F_GL_CV = np.diag([1.0, -1.0, -1.0])  # GL <-> OpenCV camera axes (its own inverse)

# Sphere layout of the blob in its own frame, in units of distance_mm / 1000 mm:
# (centre, radius); the first is the main sphere.
_BLOB = (
    ((0.0, 0.0, 0.0), 210.0),
    ((165.0, 82.0, 38.0), 132.0),
    ((-126.0, -104.0, 72.0), 121.0),
)
_PIVOT_OFFSET = (27.0, -16.0, 22.0)  # pivot - main centre, object frame, same units
_OBJECT_CENTRE_WORLD = (310.0, -140.0, 260.0)  # mm, fixed
_VIEW_AZIMUTH_DEG = 25.0
_VIEW_ELEVATION_DEG = 12.0
_BASELINE_DIR_GL = (1.0, 0.012, -0.02)
MAX_DEPTH_FACTOR = 6.0  # deeper background (a too oblique plane): GeometryError
_AXIS_AZIMUTH_DEG = 35.0  # where the rotation axis leans, in frame 0's left camera x-z plane


class GeometryError(ValueError):
    """The parameters give a scene that breaks the simulator's promises."""


@dataclasses.dataclass(frozen=True)
class SequenceParams:
    """Parameters of a sequence (lengths in mm whatever ``unit`` is)."""

    image_size: tuple[int, int] = (640, 480)  # (W, H)
    n_frames: int = 10
    step_deg: float = 5.0  # rig rotation per frame
    toe_in_deg: float = 3.0  # total convergence of the two optical axes (yaw)
    roll_deg: float = 0.7  # right camera's roll relative to the left
    tilt_deg: float = 0.4  # right camera's tilt (pitch) relative to the left
    baseline_mm: float = 160.0
    distance_mm: float = 1000.0  # frame 0 left camera -> main sphere centre
    background_factor: float = 1.8  # plane at (factor - 1) * distance behind the pivot
    background_tilt_deg: float = 8.0
    axis_tilt_deg: float = 30.0  # rotation axis off frame 0's left camera y axis
    drift_fraction: float = 0.02  # scale of the extra translation per frame / distance
    rig_roll_deg: float = 4.0  # the rig's roll about frame 0's left optical axis
    distortion: bool = True
    supersample: int = 3
    noise_grey: float = 0.0
    n_waves: int = 40
    wavelength_px: tuple[float, float] = (2.5, 40.0)
    unit: str = "mm"
    seed: int = 0

    def __post_init__(self):
        if self.unit not in ("mm", "m"):
            raise ValueError(f"unit must be 'mm' or 'm', not {self.unit!r}")
        w, h = self.image_size
        if int(w) != w or int(h) != h or w < 16 or h < 16:
            raise ValueError(f"bad image_size {self.image_size!r}")
        if self.n_frames < 1 or self.supersample < 1 or self.n_waves < 1:
            raise ValueError("n_frames, supersample and n_waves must be >= 1")
        if self.baseline_mm <= 0 or self.distance_mm <= 0 or self.background_factor <= 1.35:
            raise ValueError("baseline_mm, distance_mm > 0 and background_factor > 1.35 required")
        if self.noise_grey < 0:
            raise ValueError("noise_grey must be >= 0")
        lo, hi = self.wavelength_px
        if not 0 < lo <= hi:
            raise ValueError("wavelength_px must be (lo, hi) with 0 < lo <= hi")

    @property
    def unit_scale(self) -> float:
        """Output unit per millimetre (1 or 1e-3)."""
        return 1.0 if self.unit == "mm" else 1e-3

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["image_size"] = [int(v) for v in self.image_size]
        d["wavelength_px"] = [float(v) for v in self.wavelength_px]
        return d


# ------------------------------------------------------------ small geometry


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def rotation_about_axis(axis, angle_rad: float) -> np.ndarray:
    """Right-handed rotation by ``angle_rad`` about ``axis`` (Rodrigues).

    >>> R = rotation_about_axis([0, 0, 1], math.pi / 2)
    >>> np.round(R @ [1.0, 0.0, 0.0], 12).tolist()
    [0.0, 1.0, 0.0]
    """
    a = _unit(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1.0 - math.cos(angle_rad)) * (K @ K)


def _rot_x(deg: float) -> np.ndarray:
    return rotation_about_axis([1.0, 0.0, 0.0], math.radians(deg))


def _rot_y(deg: float) -> np.ndarray:
    return rotation_about_axis([0.0, 1.0, 0.0], math.radians(deg))


def _rot_z(deg: float) -> np.ndarray:
    return rotation_about_axis([0.0, 0.0, 1.0], math.radians(deg))


def _look_at_gl(centre: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0), roll_deg: float = 0.0) -> np.ndarray:
    """GL camera orientation (columns x, y, z in world) looking from centre at target."""
    z = _unit(centre - target)  # the camera looks down -z
    x = _unit(np.cross(np.asarray(up, float), z))
    y = np.cross(z, x)
    C = np.stack([x, y, z], axis=1)
    return C @ _rot_z(roll_deg)


def _gl_to_cv_pose(C_gl: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = F_GL_CV @ C_gl.T
    return R, -R @ centre


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of a rotation matrix, in degrees (robust near 0 and 180)."""
    rvec, _ = cv2.Rodrigues(np.asarray(R, float))
    return math.degrees(float(np.linalg.norm(rvec)))


# ------------------------------------------------------------- distortion


def distort_normalized(xy: np.ndarray, dist: Sequence[float]) -> np.ndarray:
    """OpenCV's 5-coefficient model (k1, k2, p1, p2, k3) on normalised points (n, 2)."""
    k1, k2, p1, p2, k3 = (float(c) for c in dist)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort_normalized(xyd: np.ndarray, dist: Sequence[float], iterations: int = 30) -> np.ndarray:
    """Invert :func:`distort_normalized` by Newton's method (own code, not cv2).

    Returns the undistorted normalised points ``(x, y)`` (the ray ``(x, y,
    1)`` in OpenCV camera axes) whose distortion is ``xyd``; converges to
    round-off for the small distortions used here.

    >>> d = [-0.03, 0.01, 2e-4, -1e-4, 0.001]
    >>> xy = np.array([[0.3, -0.2], [-0.45, 0.35]])
    >>> bool(np.abs(undistort_normalized(distort_normalized(xy, d), d) - xy).max() < 1e-14)
    True
    """
    k1, k2, p1, p2, k3 = (float(c) for c in dist)
    xyd = np.asarray(xyd, float)
    xd, yd = xyd[..., 0], xyd[..., 1]
    if k1 == k2 == p1 == p2 == k3 == 0.0:
        return np.stack([xd, yd], axis=-1).copy()
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        g = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        a = radial + 2.0 * g * x * x + 2.0 * p1 * y + 6.0 * p2 * x
        b = 2.0 * g * x * y + 2.0 * p1 * x + 2.0 * p2 * y  # = d fx/dy = d fy/dx
        d = radial + 2.0 * g * y * y + 6.0 * p1 * y + 2.0 * p2 * x
        det = a * d - b * b
        dx = (d * fx - b * fy) / det
        dy = (a * fy - b * fx) / det
        x -= dx
        y -= dy
        if float(np.max(np.abs(dx) + np.abs(dy), initial=0.0)) < 1e-15:
            break
    return np.stack([x, y], axis=-1)


# ------------------------------------------------------------------ scene


@dataclasses.dataclass(frozen=True)
class _Camera:
    K: np.ndarray  # 3x3
    dist: np.ndarray  # (5,)
    R: np.ndarray  # world -> camera, OpenCV axes
    t: np.ndarray  # mm
    centre: np.ndarray  # mm, world

    def normalized(self, uv: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates (n, 2) of pixels uv (n, 2)."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        xyd = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy], axis=1)
        return undistort_normalized(xyd, self.dist)

    def rays_from_normalized(self, xy: np.ndarray) -> np.ndarray:
        """World directions (n, 3) of the rays (x, y, 1) (camera axes), camera z = 1."""
        R = self.R  # world = R^T cam = x R[0] + y R[1] + R[2]
        return xy[:, 0:1] * R[0] + xy[:, 1:2] * R[1] + R[2]

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """World directions (n, 3) of the rays through pixels uv, with camera z = 1."""
        return self.rays_from_normalized(self.normalized(uv))


@dataclasses.dataclass(frozen=True)
class _Texture:
    k: np.ndarray  # (3, M) float32 wave vectors (rad / mm)
    phase: np.ndarray  # (M,) float32
    amp: np.ndarray  # (M,) float32 (grey levels)
    mean: float
    origin: np.ndarray  # (3,) mm, world

    def __call__(self, X: np.ndarray, chunk: int = 16384) -> np.ndarray:
        """Grey values (float32) at world points X (n, 3), mm.  Elementwise float32
        arithmetic only (no BLAS), so the result does not depend on threading."""
        out = np.empty(len(X), np.float32)
        kx, ky, kz = (self.k[i].tolist() for i in range(3))
        ph, amp = self.phase.tolist(), self.amp.tolist()
        for s in range(0, len(X), chunk):
            Xf = (X[s : s + chunk] - self.origin).astype(np.float32)
            x, y, z = (np.ascontiguousarray(Xf[:, i]) for i in range(3))
            acc = np.zeros(len(x), np.float32)
            a = np.empty_like(acc)
            b = np.empty_like(acc)
            for i in range(len(ph)):
                np.multiply(x, np.float32(kx[i]), out=a)
                np.multiply(y, np.float32(ky[i]), out=b)
                a += b
                np.multiply(z, np.float32(kz[i]), out=b)
                a += b
                a += np.float32(ph[i])
                np.cos(a, out=a)
                a *= np.float32(amp[i])
                acc += a
            out[s : s + chunk] = acc
        out += np.float32(self.mean)
        return out


def _make_texture(rng: np.random.Generator, n: int, lam_mm: tuple[float, float], mean: float, std: float, origin) -> _Texture:
    lam = np.exp(rng.uniform(math.log(lam_mm[0]), math.log(lam_mm[1]), n))
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k = (2.0 * math.pi / lam)[:, None] * dirs
    amp = np.sqrt(lam / lam.max()) * rng.uniform(0.7, 1.3, n)
    amp *= std / math.sqrt(0.5 * float(np.sum(amp * amp)))  # standard deviation of the sum
    phase = rng.uniform(0.0, 2.0 * math.pi, n)
    return _Texture(
        k=np.ascontiguousarray(k.T, dtype=np.float32),
        phase=phase.astype(np.float32),
        amp=amp.astype(np.float32),
        mean=float(mean),
        origin=np.asarray(origin, float),
    )


@dataclasses.dataclass(frozen=True)
class _Scene:
    centres: np.ndarray  # (S, 3) mm, world
    radii: np.ndarray  # (S,)
    plane_n: np.ndarray  # (3,) unit normal, towards the cameras
    plane_d: float  # plane: n . X = d

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hit along origin + t * dirs: (t, surface id); id 0 = plane, 1.. = spheres."""
        denom = dirs @ self.plane_n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(denom < 0.0, (self.plane_d - origin @ self.plane_n) / denom, np.inf)
        sid = np.zeros(len(dirs), np.int8)
        a = np.einsum("ij,ij->i", dirs, dirs)
        for i, (c, r) in enumerate(zip(self.centres, self.radii)):
            oc = origin - c
            b = dirs @ oc  # half the linear coefficient
            cc = float(oc @ oc - r * r)  # > 0: the camera is outside the sphere
            disc = b * b - a * cc
            hit = (disc >= 0.0) & (b < 0.0)
            with np.errstate(invalid="ignore", divide="ignore"):
                ti = np.where(hit, cc / (-b + np.sqrt(np.where(hit, disc, 0.0))), np.inf)
            closer = ti < t
            t = np.where(closer, ti, t)
            sid[closer] = i + 1
        return t, sid

    # distance to the union of the balls' boundary, exact (candidates enumeration)
    def _inside_other(self, p: np.ndarray, skip: Sequence[int]) -> np.ndarray:
        bad = np.zeros(len(p), bool)
        for j, (c, r) in enumerate(zip(self.centres, self.radii)):
            if j in skip:
                continue
            bad |= np.linalg.norm(p - c, axis=1) < r * (1.0 - 1e-12)
        return bad

    def distance_to_object(self, X: np.ndarray) -> np.ndarray:
        S = len(self.radii)
        best = np.full(len(X), np.inf)
        # 1. radial projection onto each sphere, if not inside another ball
        for i, (c, r) in enumerate(zip(self.centres, self.radii)):
            w = X - c
            n = np.linalg.norm(w, axis=1)
            u = np.where(n[:, None] > 0, w / np.where(n > 0, n, 1.0)[:, None], np.array([1.0, 0.0, 0.0]))
            p = c + r * u
            ok = ~self._inside_other(p, (i,))
            best = np.where(ok, np.minimum(best, np.abs(n - r)), best)
        # 2. nearest point of each intersection circle, if not inside a third ball
        for i in range(S):
            for j in range(i + 1, S):
                ci, cj, ri, rj = self.centres[i], self.centres[j], self.radii[i], self.radii[j]
                dvec = cj - ci
                dd = float(np.linalg.norm(dvec))
                if not abs(ri - rj) < dd < ri + rj:
                    continue
                e = dvec / dd
                a = (dd * dd + ri * ri - rj * rj) / (2.0 * dd)
                rc = math.sqrt(ri * ri - a * a)
                cc = ci + a * e
                w = X - cc
                wp = w - (w @ e)[:, None] * e
                nw = np.linalg.norm(wp, axis=1)
                any_perp = _unit(np.cross(e, [1.0, 0.0, 0.0] if abs(e[0]) < 0.9 else [0.0, 1.0, 0.0]))
                u = np.where(nw[:, None] > 0, wp / np.where(nw > 0, nw, 1.0)[:, None], any_perp)
                p = cc + rc * u
                ok = ~self._inside_other(p, (i, j))
                best = np.where(ok, np.minimum(best, np.linalg.norm(X - p, axis=1)), best)
        # 3. points common to three spheres, if not inside a fourth ball
        for i in range(S):
            for j in range(i + 1, S):
                for k in range(j + 1, S):
                    for p in _three_sphere_points(self.centres[[i, j, k]], self.radii[[i, j, k]]):
                        if self._inside_other(p[None], (i, j, k))[0]:
                            continue
                        best = np.minimum(best, np.linalg.norm(X - p, axis=1))
        return best

    def distance(self, X: np.ndarray) -> np.ndarray:
        plane = np.abs(X @ self.plane_n - self.plane_d)
        return np.minimum(self.distance_to_object(X), plane)


def _three_sphere_points(c: np.ndarray, r: np.ndarray) -> list[np.ndarray]:
    """The (0, 1 or 2) points on all three spheres."""
    ex = c[1] - c[0]
    d = float(np.linalg.norm(ex))
    ex = ex / d
    i = float(ex @ (c[2] - c[0]))
    ey = c[2] - c[0] - i * ex
    nj = float(np.linalg.norm(ey))
    if nj == 0.0:
        return []
    ey /= nj
    ez = np.cross(ex, ey)
    j = float(ey @ (c[2] - c[0]))
    x = (r[0] ** 2 - r[1] ** 2 + d * d) / (2 * d)
    y = (r[0] ** 2 - r[2] ** 2 + i * i + j * j) / (2 * j) - i * x / j
    z2 = r[0] ** 2 - x * x - y * y
    if z2 < 0:
        return []
    z = math.sqrt(z2)
    base = c[0] + x * ex + y * ey
    return [base + z * ez, base - z * ez]


# --------------------------------------------------------------- sequence


@dataclasses.dataclass
class StereoSequence:
    """A rendered sequence with its exact truth (lengths in ``unit``)."""

    params: SequenceParams
    left: list[np.ndarray]
    right: list[np.ndarray]
    rig: dict
    poses: list[tuple[np.ndarray, np.ndarray]]
    depth_left: list[np.ndarray]
    object_mask_left: list[np.ndarray]
    unit: str
    # internals, millimetres, world frame
    _scene: _Scene = dataclasses.field(repr=False)
    _left_cams: list[_Camera] = dataclasses.field(repr=False)
    _right_cams: list[_Camera] = dataclasses.field(repr=False)
    _pivot: np.ndarray = dataclasses.field(repr=False)
    _axis: np.ndarray = dataclasses.field(repr=False)
    _drift: list[np.ndarray] = dataclasses.field(repr=False)  # o_k, mm, world

    @property
    def n_frames(self) -> int:
        return len(self.left)

    @property
    def _s(self) -> float:
        return self.params.unit_scale

    def relative_pose(self, j: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(R, t)`` with ``X_k = R X_j + t`` between the left cameras of frames j and k."""
        a, b = self._left_cams[j], self._left_cams[k]
        R = b.R @ a.R.T
        t = b.t - R @ a.t
        return R, t * self._s

    def depth_at(self, frame: int, uv: np.ndarray, camera: str = "left") -> np.ndarray:
        """Exact OpenCV ``z`` of the first surface along the rays through pixels uv (n, 2)."""
        cam = (self._left_cams if camera == "left" else self._right_cams)[frame]
        t, _ = self._scene.cast(cam.centre, cam.rays(np.asarray(uv, float).reshape(-1, 2)))
        return t * self._s

    def surface_id_at(self, frame: int, uv: np.ndarray, camera: str = "left") -> np.ndarray:
        """Which surface each ray through uv hits first: 0 background plane, 1.. spheres."""
        cam = (self._left_cams if camera == "left" else self._right_cams)[frame]
        return self._scene.cast(cam.centre, cam.rays(np.asarray(uv, float).reshape(-1, 2)))[1]

    def back_project_left(self, frame: int, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Points (n, 3) in frame ``frame``'s left camera (OpenCV axes) at ``depth`` along
        the rays through pixels uv (through the distortion), in the unit."""
        cam = self._left_cams[frame]
        K = cam.K
        uv = np.asarray(uv, float).reshape(-1, 2)
        xyd = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]], axis=1)
        xy = undistort_normalized(xyd, cam.dist)
        z = np.asarray(depth, float).reshape(-1)
        return np.stack([xy[:, 0] * z, xy[:, 1] * z, z], axis=1)

    def _to_world_mm(self, points: np.ndarray) -> np.ndarray:
        c0 = self._left_cams[0]
        P = np.asarray(points, float).reshape(-1, 3) / self._s
        return (P - c0.t) @ c0.R  # R^T (P - t)

    def distance_to_surface(self, points: np.ndarray) -> np.ndarray:
        """Exact unsigned distance from points (N, 3) in FRAME 0's LEFT camera frame
        (OpenCV axes, unit) to the nearest true surface (blob or background plane)."""
        return self._scene.distance(self._to_world_mm(points)) * self._s

    def surface_normals(self, points: np.ndarray) -> np.ndarray:
        """Outward unit normals (frame 0's left camera axes) of the surface each point
        (on or very near a surface) lies on: the sphere or plane whose own distance is
        smallest.  Meant for points on the surface, e.g. back-projected depth."""
        X = self._to_world_mm(points)
        sc = self._scene
        dist = [np.abs(X @ sc.plane_n - sc.plane_d)]
        dist += [np.abs(np.linalg.norm(X - c, axis=1) - r) for c, r in zip(sc.centres, sc.radii)]
        which = np.argmin(np.stack(dist, axis=1), axis=1)
        n = np.tile(sc.plane_n, (len(X), 1))
        for i, c in enumerate(sc.centres):
            m = which == i + 1
            n[m] = (X[m] - c) / np.linalg.norm(X[m] - c, axis=1, keepdims=True)
        return n @ self._left_cams[0].R.T

    def scene_in_camera0(self) -> dict:
        """The surfaces in frame 0's left camera frame (OpenCV axes, unit):
        ``{"sphere_centres": (S, 3), "sphere_radii": (S,), "plane_normal": (3,),
        "plane_offset": d}`` with the plane ``normal . X = d`` (normal towards the camera)."""
        c0 = self._left_cams[0]
        sc = self._scene
        n = c0.R @ sc.plane_n
        return {
            "sphere_centres": (sc.centres @ c0.R.T + c0.t) * self._s,
            "sphere_radii": sc.radii * self._s,
            "plane_normal": n,
            "plane_offset": (sc.plane_d + float(n @ c0.t)) * self._s,
        }

    def right_pose(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """World -> frame ``frame``'s RIGHT camera (OpenCV axes, unit)."""
        c = self._right_cams[frame]
        return c.R, c.t * self._s

    def rotation_axis_world(self) -> np.ndarray:
        return self._axis.copy()

    def summary(self) -> dict:
        """Depth ranges, object fraction and the ideal-rectification disparity range."""
        obj = np.concatenate([d[m] for d, m in zip(self.depth_left, self.object_mask_left)])
        bg = np.concatenate([d[~m] for d, m in zip(self.depth_left, self.object_mask_left)])
        f = float(np.mean([self.rig["camera_matrix_left"][0][0], self.rig["camera_matrix_right"][0][0]]))
        b = float(np.linalg.norm(self.rig["translation"]))
        dmin = float(min(obj.min() if obj.size else np.inf, bg.min() if bg.size else np.inf))
        dmax = float(max(obj.max() if obj.size else 0.0, bg.max() if bg.size else 0.0))
        return {
            "unit": self.unit,
            "object_depth_range": [float(obj.min()), float(obj.max())] if obj.size else None,
            "background_depth_range": [float(bg.min()), float(bg.max())] if bg.size else None,
            "background_depth_median": float(np.median(bg)) if bg.size else None,
            "object_fraction_per_frame": [float(m.mean()) for m in self.object_mask_left],
            "disparity_range_px_ideal_rectification": [f * b / dmax, f * b / dmin],
        }


def _intrinsics(params: SequenceParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    w, h = params.image_size
    s = w / 640.0
    ccx, ccy = (w - 1) / 2.0, (h - 1) / 2.0
    KL = np.array([[790.0 * s, 0.0, ccx + 9.0 * s], [0.0, 790.0 * s * 1.004, ccy - 6.0 * s], [0.0, 0.0, 1.0]])
    KR = np.array([[815.0 * s, 0.0, ccx - 12.0 * s], [0.0, 815.0 * s * 0.997, ccy + 5.0 * s], [0.0, 0.0, 1.0]])
    if params.distortion:
        dL = np.array([-0.025, 0.006, 1.5e-4, -1.0e-4, 0.0])
        dR = np.array([0.018, -0.004, -1.0e-4, 2.0e-4, 0.0])
    else:
        dL = np.zeros(5)
        dR = np.zeros(5)
    return KL, dL, KR, dR


def _pixel_samples(w: int, rows: np.ndarray, ss: int) -> np.ndarray:
    off = (np.arange(ss) + 0.5) / ss - 0.5
    u = np.arange(w)[None, :, None, None] + off[None, None, None, :]
    v = rows[:, None, None, None] + off[None, None, :, None]
    u, v = np.broadcast_arrays(u, v)  # (rows, w, ss_v, ss_u)
    return np.stack([u.reshape(-1), v.reshape(-1)], axis=1)


def _sample_rays(cam: _Camera, size, ss: int) -> list[np.ndarray]:
    """Undistorted normalised coordinates of every sample, in row chunks (the same for
    every frame: only the intrinsics and the distortion matter)."""
    w, h = size
    rows_per_chunk = max(1, 65536 // (w * ss * ss))
    return [
        cam.normalized(_pixel_samples(w, np.arange(r0, min(h, r0 + rows_per_chunk)), ss))
        for r0 in range(0, h, rows_per_chunk)
    ]


def _render(
    scene: _Scene, cam: _Camera, textures: tuple[_Texture, _Texture], size, ss: int, chunks, pool, max_depth: float
) -> np.ndarray:
    w, h = size
    starts = np.cumsum([0] + [len(xy) // (w * ss * ss) for xy in chunks])

    def one(i: int) -> None:
        rows = np.arange(starts[i], starts[i + 1])
        dirs = cam.rays_from_normalized(chunks[i])
        t, sid = scene.cast(cam.centre, dirs)
        if not np.all(np.isfinite(t)) or np.any(t <= 0):
            raise GeometryError("a ray misses every surface (background plane too oblique)")
        if np.any(t > max_depth):
            raise GeometryError(f"the background is more than {max_depth:g} mm deep (plane too oblique)")
        X = cam.centre + t[:, None] * dirs
        val = np.empty(len(t), np.float32)
        bgm = sid == 0
        val[bgm] = textures[0](X[bgm])
        val[~bgm] = textures[1](X[~bgm])
        img[rows] = val.reshape(len(rows), w, ss * ss).mean(axis=2)

    img = np.empty((h, w), np.float32)
    for _ in pool.map(one, range(len(chunks))):  # re-raises a worker's exception
        pass
    return img


def make_sequence(params: SequenceParams = SequenceParams(), threads: int | None = None) -> StereoSequence:
    """Build and render the sequence described by ``params`` (see the module docstring).

    ``threads`` (default: the CPU count, at most 4) only changes the speed: the images
    are the same whatever it is."""
    if threads is None:
        threads = max(1, min(4, os.cpu_count() or 1))
    p = params
    D = float(p.distance_mm)
    sD = D / 1000.0
    w, h = (int(v) for v in p.image_size)
    KL, dL, KR, dR = _intrinsics(p)

    # frame 0's left camera, the object, the pivot, the axis, the drift
    obj_c = np.asarray(_OBJECT_CENTRE_WORLD, float)
    az, el = math.radians(_VIEW_AZIMUTH_DEG), math.radians(_VIEW_ELEVATION_DEG)
    view_dir = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
    cL0 = obj_c + D * view_dir
    CL0 = _look_at_gl(cL0, obj_c, roll_deg=p.rig_roll_deg)
    obj_frame = rotation_about_axis([0.3, 1.0, -0.4], math.radians(37.0))  # object's own orientation
    centres = np.array([obj_c + sD * (obj_frame @ np.asarray(c)) for c, _ in _BLOB])
    radii = np.array([sD * r for _, r in _BLOB])
    pivot = obj_c + sD * (obj_frame @ np.asarray(_PIVOT_OFFSET))
    a = math.radians(p.axis_tilt_deg)
    phi = math.radians(_AXIS_AZIMUTH_DEG)
    axis_gl = np.array([math.sin(a) * math.cos(phi), math.cos(a), math.sin(a) * math.sin(phi)])
    axis = CL0 @ axis_gl
    def drift_at(k: float) -> np.ndarray:
        o_gl = np.array([1.5 * math.sin(0.9 * k), 1.0 - math.cos(0.7 * k), -0.45 * k])  # GL: -z forward
        return p.drift_fraction * D * (CL0 @ o_gl)

    Q = _rot_y(p.toe_in_deg) @ _rot_x(p.tilt_deg) @ _rot_z(p.roll_deg)  # right in left, GL
    b_gl = p.baseline_mm * _unit(_BASELINE_DIR_GL)

    def left_at(k: float) -> tuple[np.ndarray, np.ndarray]:
        Rk = rotation_about_axis(axis, k * math.radians(p.step_deg))
        return pivot + Rk @ (cL0 + drift_at(k) - pivot), Rk @ CL0

    # background plane
    mid = left_at((p.n_frames - 1) / 2.0)[0]
    n0 = _unit(mid - pivot)
    tilt_axis = _unit(np.cross(n0, [0.0, 1.0, 0.0]))
    plane_n = rotation_about_axis(tilt_axis, math.radians(p.background_tilt_deg)) @ n0
    plane_pt = pivot - (p.background_factor - 1.0) * D * plane_n
    scene = _Scene(centres=centres, radii=radii, plane_n=plane_n, plane_d=float(plane_n @ plane_pt))
    if np.any(centres @ plane_n - radii <= scene.plane_d):
        raise GeometryError("the blob reaches the background plane")

    left_cams, right_cams = [], []
    for k in range(p.n_frames):
        cL, CL = left_at(k)
        cR = cL + CL @ b_gl
        CR = CL @ Q
        for cam_list, c, C, K, dd in ((left_cams, cL, CL, KL, dL), (right_cams, cR, CR, KR, dR)):
            if float(c @ plane_n) <= scene.plane_d or np.any(np.linalg.norm(centres - c, axis=1) <= radii):
                raise GeometryError(f"frame {k}: a camera is behind the plane or inside the blob")
            R, t = _gl_to_cv_pose(C, c)
            cam_list.append(_Camera(K=K, dist=dd, R=R, t=t, centre=c))

    # textures (pixel wavelengths at the nominal distances -> mm)
    f_mean = 0.5 * (KL[0, 0] + KR[0, 0])
    tex_seq, noise_seq = np.random.SeedSequence(p.seed).spawn(2)
    tex_rng = np.random.default_rng(tex_seq)
    lam_obj = (p.wavelength_px[0] * D / f_mean, p.wavelength_px[1] * D / f_mean)
    Dbg = p.background_factor * D
    lam_bg = (p.wavelength_px[0] * Dbg / f_mean, p.wavelength_px[1] * Dbg / f_mean)
    tex_obj = _make_texture(tex_rng, p.n_waves, lam_obj, 132.0, 40.0, obj_c)
    tex_bg = _make_texture(tex_rng, p.n_waves, lam_bg, 118.0, 38.0, plane_pt)
    textures = (tex_bg, tex_obj)
    noise_rng = np.random.default_rng(noise_seq)

    def finish(img: np.ndarray) -> np.ndarray:
        if p.noise_grey > 0:
            img = img + noise_rng.normal(0.0, p.noise_grey, img.shape)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    s = p.unit_scale
    left, right, depth, masks = [], [], [], []
    centres_uv = np.stack(np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float)), axis=-1).reshape(-1, 2)
    chunks_left = _sample_rays(left_cams[0], (w, h), p.supersample)
    chunks_right = _sample_rays(right_cams[0], (w, h), p.supersample)
    xy_centres = left_cams[0].normalized(centres_uv)
    max_depth = MAX_DEPTH_FACTOR * D
    with concurrent.futures.ThreadPoolExecutor(max_workers=threads) as pool:
        for k in range(p.n_frames):
            left.append(finish(_render(scene, left_cams[k], textures, (w, h), p.supersample, chunks_left, pool, max_depth)))
            right.append(finish(_render(scene, right_cams[k], textures, (w, h), p.supersample, chunks_right, pool, max_depth)))
    for k in range(p.n_frames):
        t, sid = scene.cast(left_cams[k].centre, left_cams[k].rays_from_normalized(xy_centres))
        depth.append((t * s).reshape(h, w))
        masks.append((sid > 0).reshape(h, w))

    R_rel = right_cams[0].R @ left_cams[0].R.T
    T_rel = right_cams[0].t - R_rel @ left_cams[0].t
    rig = {
        "image_size": [w, h],
        "camera_matrix_left": KL.tolist(),
        "dist_left": [float(v) for v in dL],
        "camera_matrix_right": KR.tolist(),
        "dist_right": [float(v) for v in dR],
        "rotation": R_rel.tolist(),
        "translation": (T_rel * s).tolist(),
        "rms_left_px": 0.0,
        "rms_right_px": 0.0,
        "rms_stereo_px": 0.0,
        "pose_covariance": np.zeros((6, 6)).tolist(),
        "n_views": 0,
        "length_unit": p.unit,
    }
    poses = [(c.R.copy(), c.t * s) for c in left_cams]
    return StereoSequence(
        params=p,
        left=left,
        right=right,
        rig=rig,
        poses=poses,
        depth_left=depth,
        object_mask_left=masks,
        unit=p.unit,
        _scene=scene,
        _left_cams=left_cams,
        _right_cams=right_cams,
        _pivot=pivot,
        _axis=axis,
        _drift=[drift_at(k) for k in range(p.n_frames)],
    )


def write_sequence(seq: StereoSequence, folder: str | Path) -> Path:
    """Write ``NN_left.png``, ``NN_right.png``, ``rig.json``, ``poses.json`` and
    ``truth.json`` into ``folder`` (created if needed); returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    width = max(2, len(str(seq.n_frames - 1)))
    for k, (L, R) in enumerate(zip(seq.left, seq.right)):
        for name, img in (("left", L), ("right", R)):
            path = folder / f"{k:0{width}d}_{name}.png"
            if not cv2.imwrite(str(path), img):
                raise OSError(f"could not write {path}")
    (folder / "rig.json").write_text(json.dumps(seq.rig, indent=1))
    frames = [
        {"frame": k, "rotation": R.tolist(), "translation": [float(v) for v in t]} for k, (R, t) in enumerate(seq.poses)
    ]
    (folder / "poses.json").write_text(json.dumps({"length_unit": seq.unit, "frames": frames}, indent=1))
    sc = seq._scene
    s = seq.params.unit_scale
    truth = {
        "generator": "tests/independent_sequence.py",
        "params": seq.params.to_json(),
        "length_unit": seq.unit,
        "pose_convention": "X_k = R_k X_world + t_k, world -> frame k's left camera (OpenCV axes, unrectified)",
        "frames": frames,
        "right_frames": [
            {"frame": k, "rotation": R.tolist(), "translation": [float(v) for v in t]}
            for k, (R, t) in enumerate(seq.right_pose(k) for k in range(seq.n_frames))
        ],
        "world_scene": {
            "frame": "y-up world of the simulator",
            "sphere_centres": (sc.centres * s).tolist(),
            "sphere_radii": (sc.radii * s).tolist(),
            "plane_normal": sc.plane_n.tolist(),
            "plane_offset": sc.plane_d * s,
            "rotation_axis": seq._axis.tolist(),
            "pivot": (seq._pivot * s).tolist(),
            "drift_before_rotation": [(o * s).tolist() for o in seq._drift],
        },
        "camera0_scene": {k: np.asarray(v).tolist() for k, v in seq.scene_in_camera0().items()},
        "summary": seq.summary(),
    }
    (folder / "truth.json").write_text(json.dumps(truth, indent=1))
    return folder
