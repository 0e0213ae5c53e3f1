"""Per-vertex Kalman fusion of depth over a stereo sequence (Koch 1995, eq. 12-14).

The model is a set of vertices in the reference frame (the first frame's rectified left
camera, in the rig's length unit), each with a depth variance along its current line of sight. For a new frame with pose
``X_k = R X + t`` (reference -> frame k) and a measured depth map with its standard
deviation, each vertex is predicted into frame k, its pixel's measured depth is the
observation, and the scalar Kalman update of eq. 12-14 moves it along the ray of camera k:

    R = sigma_z^2 + J Sigma_pose J^T           (the measurement's variance, with the pose's; J = dZ_k / d(w, t))
    K = P / (P + R)                            (gain, eq. 13)
    Z_k+ = Z_k + K (z - Z_k),   P+ = (1 - K) P     (update, eq. 12 and 14)

The pose's uncertainty belongs to the measurement, not the prediction: the vertex is moved into
frame k and back with the same pose, so a pose error displaces only what frame k measured.

Observations more than ``gate`` standard deviations from the prediction (occlusions, a
mismatch) are rejected. Where the new frame sees surface that no vertex covers (the object
turned, a new face appeared), :func:`extend_model` adds vertices at the open boundary
(:mod:`~retinalib.dense.sequence.boundary` instead grows a triangle mesh there, Koch's §4.3).

**Errors that do not average out.** Eq. 12-14 assume that the frames' depth errors are
independent. They are not: the sub-pixel matcher's error at a surface point is mostly a bias
of the texture there and of the interpolation (on the rendered house, exact images give 0.010
px median disparity error against 0.018 px with one grey level of noise, and the errors of
one point in adjacent frames correlate by 0.6, falling to 0.2 eight frames apart), so fusing
n frames does not divide the error by sqrt(n). Each measurement's variance is therefore split:
a share :data:`CORRELATED_SHARE` is taken as common to all frames (``bias_sigma``, carried as
the gain-weighted mean of the fused measurements': it is not averaged away, whatever the number
of frames), the rest is fused by the Kalman filter (``variance``). The stated ``sigma`` is both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinalib import validation as check
from retinalib.dense.sequence.motion import _sample
from retinalib.errors import InputError
from retinalib.geometry import camera

#: Share of a measurement's depth variance taken as common to every frame that sees the same surface point
#: (the matcher's bias). Measured on the rendered house (640 x 480, 1 grey level of noise, known poses): the
#: errors of one point correlate by 0.6 between adjacent frames and by 0.2-0.3 six to eight frames apart; the
#: mean over 9 frames has 0.74 of one frame's median error, where independent errors would give 0.33. A
#: share of 0.5 (fully correlated) predicts 0.73.
CORRELATED_SHARE = 0.5


@dataclass(frozen=True)
class FusedModel:
    """Fused vertices with their uncertainty along the line of sight (lengths in the rig's unit).

    ``points`` (n, 3) in the reference frame; ``variance`` (n,) the Kalman-fused random part of
    each depth's variance (matching and pose); ``bias_sigma`` (n,) the part common to all frames
    (a weighted mean, not averaged away by fusion); ``n_measurements`` fused per vertex;
    ``n_rejected`` consecutive gated measurements.
    """

    points: np.ndarray
    variance: np.ndarray
    n_measurements: np.ndarray
    n_rejected: np.ndarray | None = None
    bias_sigma: np.ndarray | None = None

    def __post_init__(self):
        if self.n_rejected is None:
            object.__setattr__(self, "n_rejected", np.zeros(len(self.points), int))
        if self.bias_sigma is None:
            object.__setattr__(self, "bias_sigma", np.zeros(len(self.points)))

    @property
    def sigma(self) -> np.ndarray:
        """Each vertex's depth standard deviation: the fused random part and the common part together."""
        return np.sqrt(self.variance + self.bias_sigma**2)

    def scaled(self, factor: float) -> "FusedModel":
        """The same model with every stated standard deviation multiplied by ``factor``."""
        return FusedModel(self.points, self.variance * factor**2, self.n_measurements, self.n_rejected,
                          self.bias_sigma * factor)


def _split(sigma, share: float):
    """A measurement's (random variance, common sigma) from its total sigma and the common share."""
    s2 = np.asarray(sigma, float) ** 2
    return (1.0 - share) * s2, np.sqrt(share * s2)


def back_project(depth, focal_px: float, principal_px, step: int = 1):
    """Return the 3-D points (n, 3) and their pixels (n, 2) of a depth map's finite pixels on a ``step`` grid."""
    z = np.asarray(depth, float)
    h, w = z.shape
    yy, xx = np.mgrid[0:h:step, 0:w:step]
    zz = z[yy, xx]
    ok = np.isfinite(zz) & (zz > 0)
    x, y, zz = xx[ok].astype(float), yy[ok].astype(float), zz[ok]
    return camera.back_project(x, y, zz, focal_px, principal_px), np.stack([x, y], axis=1)


def init_model(depth, sigma, focal_px: float, principal_px, step: int = 2,
               correlated_share: float = CORRELATED_SHARE) -> FusedModel:
    """Start the model from the reference frame's depth map and its standard deviation (same shape)."""
    z, s = np.asarray(depth, float), np.asarray(sigma, float)
    if z.shape != s.shape or z.ndim != 2:
        raise InputError(f"depth {z.shape} and sigma {s.shape} must be images of one shape")
    share = check.non_negative_float(correlated_share, "correlated_share", maximum=1.0)
    depth = np.where(np.isfinite(s) & (s > 0), z, np.nan)
    points, pixels = back_project(depth, focal_px, principal_px, check.positive_int(step, "step"))
    var, bias = _split(s[pixels[:, 1].astype(int), pixels[:, 0].astype(int)], share)
    return FusedModel(points, var, np.ones(len(points), int), bias_sigma=bias)


def _sample_depth(depth, sigma, u, v, max_spread: float):
    """Bilinear depth and sigma at (u, v), NaN where a neighbour is missing or the 2 x 2 cell spans an edge."""
    z = np.asarray(depth, np.float32)
    zs = _sample(np.where(np.isfinite(z), z, np.nan).astype(np.float32), u, v)
    x0, y0 = np.floor(u), np.floor(v)
    h, w = z.shape
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    xi, yi = np.where(inside, x0, 0).astype(int), np.where(inside, y0, 0).astype(int)
    corners = np.stack([z[yi, xi], z[yi, xi + 1], z[yi + 1, xi], z[yi + 1, xi + 1]], axis=1)
    with np.errstate(invalid="ignore"):
        # np.mean, not np.nanmean: only cells with four finite corners are used, and nanmean warned "Mean of empty
        # slice" (an error under pytest's filter) for a frame without any depth, e.g. its sigma all 0
        spread = np.ptp(corners, axis=1) / np.mean(corners, axis=1)
    ok = inside & np.all(np.isfinite(corners), axis=1) & (spread <= max_spread)
    ss = _sample(np.where(np.isfinite(sigma), sigma, np.nan).astype(np.float32), u, v)
    return np.where(ok, zs, np.nan), np.where(ok, ss, np.nan)


def measure_points(points, rotation, translation, depth, sigma, focal_px: float, principal_px,
                   max_spread: float = 0.02):
    """What a frame's depth map says about points: (points in the frame (n, 3), measured depth, its sigma).

    ``points`` (n, 3) are moved into the frame by ``X_k = R X + t``, projected, and the frame's
    depth and sigma sampled bilinearly there (NaN outside the image, at a depth edge, or without
    a measurement): the observation eq. 12-14 compare each vertex's predicted depth with.
    """
    xk = np.asarray(points, float) @ np.asarray(rotation, float).T + np.asarray(translation, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        u, v = camera.project(xk, focal_px, principal_px)
    z_meas, s_meas = _sample_depth(depth, sigma, np.nan_to_num(u, nan=-1.0), np.nan_to_num(v, nan=-1.0), max_spread)
    return xk, z_meas, s_meas


@dataclass(frozen=True)
class FusionStep:
    """One frame fused: the new model, each vertex's flag and, for the vertices seen, the normalised innovation.

    ``z_scores`` (n,) is ``(z - Z_k) / sqrt(P_k + R)`` (NaN where unseen): about one standard
    normal where the stated variances hold and the pose is right.
    """

    model: FusedModel
    flags: np.ndarray
    z_scores: np.ndarray


def fuse_frame(model: FusedModel, rotation, translation, depth, sigma, focal_px: float, principal_px,
               pose_covariance=None, gate: float = 3.0, max_spread: float = 0.02, reset_after: int = 0,
               correlated_share: float = CORRELATED_SHARE) -> FusionStep:
    """Fuse one frame's depth into the model (eq. 12-14).

    ``rotation``, ``translation``: the pose ``X_k = R X + t`` from the reference frame to this
    frame's (rectified) left camera, in the model's unit. ``pose_covariance`` (6 x 6, rotation
    vector then translation, a left perturbation at frame k's camera centre,
    ``X_k -> exp([dw]x) X_k + dt``, as :class:`~retinalib.dense.sequence.motion.MotionEstimate` states
    it) adds the pose's uncertainty to each prediction. ``depth`` / ``sigma``: the frame's depth
    map and its standard deviation; a share ``correlated_share`` of its variance is common to all
    frames (see the module's docstring). The flags are ``"fused"``, ``"occluded"`` (the measured
    surface lies more than ``gate`` standard deviations *in front of* the prediction: something
    nearer hides the vertex), ``"gated"`` (rejected as an outlier: the measurement lies that far
    *behind* it, where nothing should be seen if the vertex and the pose are right), ``"reset"``
    or ``"unseen"`` (outside the image, behind an edge, no measurement). With ``reset_after`` > 0 a
    vertex whose measurements are gated that many times in a row is taken for the outlier (a
    mismatch in the frame that created it, with a small stated sigma) and re-initialised from the
    current measurement. Off by default: on the house sequence it re-initialised as many good
    vertices from mismatched measurements as it repaired (mean error 0.69 -> 0.93 mm over 9 views).
    """
    rot, t = np.asarray(rotation, float), np.asarray(translation, float)
    with np.errstate(invalid="ignore"):
        zero = np.asarray(sigma, float) <= 0
    if zero.any():
        # a sigma <= 0 is no measurement, as init_model and the mesh's growth read it: fused, a 0 made each vertex it
        # met exact (variance 0, a stated sigma of 0 in the outputs), and a mix of 0 and >0 understated the sampled one
        depth = np.where(zero, np.nan, np.asarray(depth, float))
    xk, z_meas, s_meas = measure_points(model.points, rot, t, depth, sigma, focal_px, principal_px, max_spread)
    zk = xk[:, 2]
    r_meas, b_meas = _split(s_meas, correlated_share)
    p_prior = model.variance
    # the pose's error is the measurement's: the vertex is moved into frame k and back with the same pose, so
    # only the measurement, seen from the reference frame, carries it (q: its variance along frame k's ray)
    q_pose = np.zeros_like(p_prior)
    if pose_covariance is not None:
        e3 = np.array([0.0, 0.0, 1.0])
        jac = np.concatenate([np.cross(xk, e3), np.broadcast_to(e3, xk.shape)], axis=1)  # dZ_k / d(dw, dt)
        q_pose = np.einsum("ni,ij,nj->n", jac, np.asarray(pose_covariance, float), jac)
    r_total = r_meas + q_pose
    seen = np.isfinite(z_meas) & (zk > 0)
    nu = z_meas - zk
    # the gate also allows for the common parts of model and measurement differing (another view of the bias)
    spread = np.sqrt(p_prior + r_total + (b_meas - model.bias_sigma) ** 2)
    with np.errstate(invalid="ignore"):
        z_scores = np.where(seen, nu / spread, np.nan)
    ok = seen & (np.abs(nu) <= gate * spread)
    gated = seen & ~ok
    rejected = np.where(gated, model.n_rejected + 1, np.where(ok, 0, model.n_rejected))
    reset = gated & (rejected >= reset_after) if reset_after > 0 else np.zeros_like(gated)
    gain = np.where(ok, p_prior / (p_prior + r_total), np.where(reset, 1.0, 0.0))
    z_new = zk + gain * np.where(ok | reset, nu, 0.0)
    points = (xk * (z_new / zk)[:, None] - t) @ rot
    variance = np.where(ok, (1.0 - gain) * p_prior, np.where(reset, r_total, model.variance))
    bias = np.where(ok | reset, (1.0 - gain) * model.bias_sigma + gain * np.nan_to_num(b_meas), model.bias_sigma)
    flags = np.where(ok, "fused", np.where(reset, "reset", np.where(
        seen, np.where(nu < 0, "occluded", "gated"), "unseen")))
    n_meas = np.where(reset, 1, model.n_measurements + ok)
    return FusionStep(FusedModel(points, variance, n_meas, np.where(reset, 0, rejected), bias), flags, z_scores)


def extend_model(model: FusedModel, rotation, translation, depth, sigma, focal_px: float, principal_px,
                 step: int = 2, radius_px: float = 2.0,
                 correlated_share: float = CORRELATED_SHARE) -> tuple[FusedModel, int]:
    """Add vertices where this frame sees surface that no vertex of the model covers (open boundaries).

    A pixel of the ``step`` grid is covered when a model vertex projects within ``radius_px``
    of it; uncovered pixels with a depth become new vertices (moved to the reference frame).
    Returns the extended model and the number of vertices added.
    """
    rot, t = np.asarray(rotation, float), np.asarray(translation, float)
    z = np.asarray(depth, float)
    h, w = z.shape
    xk = model.points @ rot.T + t
    with np.errstate(invalid="ignore", divide="ignore"):
        u, v = camera.project(xk, focal_px, principal_px)
    covered = np.zeros((h, w), bool)
    r = int(np.ceil(radius_px))
    front = (xk[:, 2] > 0) & np.isfinite(u) & np.isfinite(v) & (u > -0.5) & (v > -0.5) & (u < w - 0.5) & (v < h - 0.5)
    ui, vi = np.round(u[front]).astype(int), np.round(v[front]).astype(int)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            yy, xx = np.clip(vi + dy, 0, h - 1), np.clip(ui + dx, 0, w - 1)
            covered[yy, xx] = True
    s = np.asarray(sigma, float)
    fresh = np.where(~covered & np.isfinite(s) & (s > 0), z, np.nan)
    pts_k, pix = back_project(fresh, focal_px, principal_px, step)
    if not len(pts_k):
        return model, 0
    var, bias = _split(s[pix[:, 1].astype(int), pix[:, 0].astype(int)], correlated_share)
    added = FusedModel(np.concatenate([model.points, (pts_k - t) @ rot]),
                       np.concatenate([model.variance, var]),
                       np.concatenate([model.n_measurements, np.ones(len(pts_k), int)]),
                       np.concatenate([model.n_rejected, np.zeros(len(pts_k), int)]),
                       np.concatenate([model.bias_sigma, bias]))
    return added, len(pts_k)
