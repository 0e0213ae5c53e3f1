"""A stereo sequence to one fused model: stereo depth per frame, tracking, Kalman fusion, a verdict.

Per frame k (Koch 1995, §3.3-§4): dense disparity of the rectified pair with its per-pixel
matching sigma (:func:`retinalib.dense.matching.compute_disparity`), depth and its standard
deviation (eq. 4-6), then the camera motion from frame k-1 unless the poses are given: a
start from sparse features (:func:`~retinalib.dense.sequence.motion.sparse_motion`, PnP against the
previous frame's depth), refined by the direct method (eq. 8-11,
:func:`~retinalib.dense.sequence.motion.estimate_motion`); the fusion of the depth into the model
(eq. 12-14, :mod:`retinalib.dense.sequence.fusion`) with the chained pose's covariance, and its
extension where new surface appears. Every frame runs the checks of
:mod:`retinalib.dense.reliability` (the pair, the tracking, the fusion).

**Frames.** The matcher and the tracker work in the rectified left cameras (rows are epipolar
lines); fusion works in frame 0's rectified left camera. Everything a caller receives
(:attr:`SequenceResult.poses`, :meth:`SequenceResult.points`) is in the left cameras' own
frames: rectification turns each camera about its centre by ``R1`` (``X_rect = R1 X_left``),
which is undone. Given poses are read in the same convention (world to each frame's left
camera) and converted once, here. Lengths are in the rig's unit throughout.

**Uncertainty.** Each vertex's stated sigma has three parts: the Kalman-fused random part of
the matching error, the part of it common to all frames (the matcher's bias at that surface
point, :data:`~retinalib.dense.sequence.fusion.CORRELATED_SHARE`), and the rig's calibration error
(eq. 7, shared by every frame: :func:`~retinalib.dense.depth.systematic_depth_sigma`). The
pose's uncertainty enters each prediction through the chained covariance of the tracked steps.
The matcher's per-pixel sigma is calibrated on the project's own renderings; on other images
(another texture, resampling by a strong rectification) it can be too small, and the frames
show it: each frame's measurements scatter about the model by ``median |z| / 0.6745`` stated
sigmas (1 where the sigmas hold). The running median of that scatter, when above 1, scales every
stated sigma (the model's and the following frames'): the sequence calibrates its own sigma.
On the independent verged sequence (480 x 360, tests/independent_sequence.py) the frames scatter
by 1.5-2.3 of the matcher's sigma; on the house, by 0.6-0.9 (no scaling: a sigma is never
lowered, the innovations do not see the part common to all frames).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from retinalib.dense import reliability as checks
from retinalib.dense.depth import RectifiedRig
from retinalib.dense.matching import compute_disparity
from retinalib.dense.correlation import to_grey
from retinalib.dense.options import StereoOptions
from retinalib.dense.sequence.fusion import FusedModel, back_project, extend_model, fuse_frame, init_model
from retinalib.dense.sequence.motion import estimate_motion, sparse_motion
from retinalib.errors import InputError
from retinalib.findings import Finding, Verdict
from retinalib.geometry.camera import project
from retinalib.geometry.pose import Pose, left_camera, length_unit_name, rebased_covariance, rectified_left_camera
from retinalib.geometry.rotation import is_rotation

__all__ = ["RectifiedRig", "SequenceResult", "disparity_search_from_depths", "disparity_search_from_pair",
           "fuse_sequence", "model_mesh", "reference_mesh", "stereo_depth"]


@dataclass
class SequenceResult(Verdict):
    """The fused model, each frame's pose, the per-frame log and the verdict.

    ``model`` is in frame 0's *rectified* left camera (the frame fusion works in); use
    :meth:`points` for the vertices in frame 0's left camera, the frame outputs are written in.
    ``poses[k]``: left camera of frame 0 -> left camera of frame k (given or tracked);
    ``pose_covariances[k]``: the 6 x 6 covariance of that chained pose (a left perturbation at
    frame k's camera centre, in frame k's left camera; None for given poses and frame 0);
    ``step_covariances[k]``: that of the tracked step to frame k alone (from the last frame fused
    into the model, ``log[k]["tracked_from"]``). ``log``: one row per frame (counts of fused,
    occluded, gated and added vertices, the tracking's figures, whether the frame was fused into
    the model, its warnings). A frame with a critical finding is left out of the model.
    """

    model: FusedModel
    rig: RectifiedRig
    poses: list
    pose_covariances: list
    step_covariances: list
    log: list = field(default_factory=list)
    findings: list = field(default_factory=list)
    reference_vertices: int = 0  # the first ones come from frame 0
    reference_pixels: np.ndarray | None = None  # (n, 2) their pixels in frame 0 (on the step_px grid)
    step_px: int = 2
    systematic_sigma: np.ndarray | None = None  # (n,) the rig's share of each vertex's sigma (eq. 7)
    sigma_scale: float = 1.0  # the factor the matcher's stated sigmas were scaled by (the frames' own scatter)
    mesh: object = None  # with boundary_fusion: the grown GrowingMesh (rectified frame 0; its model is ``model``)
    gap_closing: object = None  # with boundary_fusion and close_gaps: the GapClosing of its last step

    @property
    def frame(self) -> str:
        return left_camera(0)

    def points(self) -> np.ndarray:
        """The fused vertices (n, 3) in frame 0's left camera, in the rig's unit."""
        return self.rig.to_left_camera(self.model.points)

    @property
    def sigma(self) -> np.ndarray:
        """Each vertex's stated depth standard deviation: fused random part, common matching part, the rig's part."""
        sys = np.zeros(len(self.model.points)) if self.systematic_sigma is None else self.systematic_sigma
        return np.sqrt(self.model.sigma**2 + sys**2)



#: Largest disparity (px) a depth range may ask for (wider than any image the matcher takes).
MAX_SEARCH_PX = 1e5


def disparity_search_from_depths(rig: RectifiedRig, near: float, far: float, multiple: int = 16) -> tuple[int, int]:
    """Return (min_disparity, num_disparities) covering depths ``near``..``far`` (the rig's unit), eq. 4.

    >>> disparity_search_from_depths(RectifiedRig(800.0, (319.5, 239.5), 230.0), 900.0, 2000.0)
    (92, 128)
    """
    if not (np.isfinite(near) and np.isfinite(far) and 0 < near < far):
        raise InputError(f"depth range must be 0 < NEAR < FAR, got {near:g} {far:g}")
    with np.errstate(over="ignore", divide="ignore"):
        lo, hi = rig.focal_px * rig.baseline / far, rig.focal_px * rig.baseline / near
    if not (np.isfinite(hi) and hi <= MAX_SEARCH_PX):
        raise InputError(f"depth range {near:g} {far:g}: the nearest depth's disparity f b / NEAR = {hi:.3g} px is not "
                         f"a disparity any image has (the depths are in the rig's unit, "
                         f"{length_unit_name(rig.length_unit)}; baseline {rig.baseline:.4g})")
    d_min = int(np.floor(lo))
    num = int(np.ceil((hi - d_min) / multiple)) * multiple
    return d_min, max(num, multiple)


def disparity_search_from_pair(left, right, multiple: int = 16) -> tuple[int, int]:
    """Return (min_disparity, num_disparities) found from one rectified pair by a coarse OpenCV SGBM.

    The pair is matched at a quarter of its size over up to half the image width; the
    2nd-98th percentiles of the valid disparities, widened by 10 % and 4 px, are the search.
    """
    import cv2

    a, b = (cv2.resize(np.asarray(im, np.uint8), None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
            for im in (left, right))
    # half the width, rounded up to SGBM's multiple of 16 (rounding down cut the near parts of a small image off)
    num = min(max(16, -(-(a.shape[1] // 2) // 16) * 16), (a.shape[1] - 6) // 16 * 16)
    if num < 16:
        raise InputError(f"the {left.shape[1]} px wide pair is too narrow to find its disparity range (at least 88 px)")
    d = cv2.StereoSGBM_create(0, num, 5, 8 * 25, 32 * 25, 1, 63, 10, 100, 2).compute(a, b).astype(float) / 16.0
    valid = d[d > 0]
    if valid.size < 0.02 * d.size:
        raise InputError("the first pair gives too few matches to find the disparity range")
    lo, hi = 4.0 * np.percentile(valid, 2), 4.0 * np.percentile(valid, 98)
    d_min = max(0, int(np.floor(0.9 * lo)) - 4)
    span = int(np.ceil((1.1 * hi + 4 - d_min) / multiple)) * multiple
    return d_min, span


def stereo_depth(left, right, rig: RectifiedRig, settings: StereoOptions):
    """Return (depth, sigma, disparity px) of one rectified pair matched with ``settings`` (the rig's unit)."""
    matched = compute_disparity(left, right, settings)
    d = matched.disparity
    z, s = rig.depth_from_disparity(d, matched.sigma_px)
    return z, s, d


#: Largest translation a given pose may hold, in any unit (the rig's range: 1e9 mm is 1000 km).
MAX_TRANSLATION = 1e9
#: Fewest pixels of frame 0 with a depth (a sequence whose first pair barely matches has nothing to fuse).
MIN_DEPTH_DENSITY = 0.01


def checked_pose(pose, k: int):
    """A given pose as (R, t) arrays, refused unless R is a rotation and both are finite."""
    if isinstance(pose, Pose):
        return pose.rotation, pose.translation
    try:
        r, t = np.asarray(pose[0], float), np.asarray(pose[1], float)
    except (TypeError, ValueError, IndexError):
        r = t = None
    if r is None or r.shape != (3, 3) or t.shape != (3,) or not is_rotation(r) or not np.isfinite(t).all():
        raise InputError(f"frame {k}: rotation must be a 3 x 3 rotation matrix and translation 3 finite numbers")
    if np.abs(t).max() > MAX_TRANSLATION:
        raise InputError(f"frame {k}: translation {np.abs(t).max():.3g} is beyond any scene (at most "
                         f"{MAX_TRANSLATION:g} in any unit)")
    return r, t


def _step_adjoint(step: Pose) -> np.ndarray:
    """How a left perturbation of the previous pose appears after ``step``: (dw, dt) -> (R dw, [t]x R dw + R dt)."""
    r, t = step.rotation, step.translation
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    ad = np.zeros((6, 6))
    ad[:3, :3] = ad[3:, 3:] = r
    ad[3:, :3] = tx @ r
    return ad


#: The tracked step's image-noise covariance (eq. 11's) is taken times this factor: on the house at 320 x 240 px
#: with its own stereo depth, and on the independent verged sequence, the steps' errors exceed eq. 11's sigma
#: by 1.0-1.6 in rotation even with the exact depth (the rendered images' sampling; measured d^2 4-12, 6 expected).
STEP_VARIANCE_FACTOR = 2.0
#: Share of each step's covariance common to all steps: the same bias every step (the matcher's bias in the
#: depth maps), so it adds up linearly along the chain (on the house the chained rotation drifts 4 mdeg per step,
#: always the same way).
STEP_COMMON_SHARE = 0.7


def _step_covariance(motion) -> np.ndarray:
    """A tracked step's stated covariance: eq. 11's part times :data:`STEP_VARIANCE_FACTOR`, plus the depth map's part."""
    depth = np.zeros((6, 6)) if motion.depth_covariance is None else motion.depth_covariance
    return STEP_VARIANCE_FACTOR * (motion.covariance - depth) + depth


def _chain(random, common, step: Pose, motion):
    """The chained pose's covariance after one more tracked step: (random part, factor of the common part).

    The step's covariance (:func:`_step_covariance`) is split into a part
    independent between steps and a share :data:`STEP_COMMON_SHARE` common to all steps, carried
    as a factor ``F`` (covariance ``F F^T``) whose contributions add linearly (each step's is the
    symmetric square root of its share: another root would turn the steps' errors against each
    other); both are moved to the new frame by the step's adjoint.
    """
    ad = _step_adjoint(step)
    cov = _step_covariance(motion)
    shared = STEP_COMMON_SHARE * cov
    w, v = np.linalg.eigh(0.5 * (shared + shared.T))
    factor = (v * np.sqrt(np.maximum(w, 0.0))) @ v.T  # the symmetric square root: unique, so the steps' add up
    return ad @ random @ ad.T + (1.0 - STEP_COMMON_SHARE) * cov, ad @ common + factor


def _scatter(z_scores, flags) -> float:
    """The measurements' scatter about the model in units of their stated sigma: median |z| / 0.6745 (1 expected).

    Over the measurements that were fused or gated (not those hidden behind nearer surface) and
    within twice the gate (6 sigma: gross outliers say nothing about the sigma); NaN with fewer
    than 100. The innovations see only the errors that differ between the model and the frame
    (not the part common to both), so this can show a stated sigma too small, not one too large.
    """
    z = np.abs(np.asarray(z_scores, float))[(flags == "fused") | (flags == "gated")]
    z = z[np.isfinite(z) & (z <= 6.0)]
    return float(np.median(z) / 0.6745) if z.size >= 100 else float("nan")


def _systematic_offset(z_scores, flags, points, pose: Pose, rig: RectifiedRig, image_shape) -> float:
    """The smooth part of a frame's innovations: a plane ``a + b u + c v`` fitted to the z-scores over the image.

    A wrong pose displaces the model smoothly (an offset or a tilt of its depths), matching errors
    do not: the largest |plane| at the image's corners, in stated sigmas (about 0 for a right
    pose; NaN with fewer than 100 measurements). Uses the fused and gated measurements within 6 sigma.
    """
    z = np.asarray(z_scores, float)
    use = ((flags == "fused") | (flags == "gated")) & np.isfinite(z) & (np.abs(z) <= 6.0)
    if use.sum() < 100:
        return float("nan")
    xk = pose.apply(np.asarray(points, float)[use])
    h, w = image_shape[:2]
    u, v = project(xk, rig.focal_px, rig.principal_px)
    u, v = u / w - 0.5, v / h - 0.5
    coef = np.linalg.lstsq(np.stack([np.ones_like(u), u, v], axis=1), z[use], rcond=None)[0]
    corners = np.array([[1.0, su, sv] for su in (-0.5, 0.5) for sv in (-0.5, 0.5)]) @ coef
    return float(np.max(np.abs(corners)))


def _relative_poses(poses, rig: RectifiedRig) -> list[Pose]:
    """Given poses (world -> left camera of each frame) as poses from frame 0's rectified left camera.

    A :class:`~retinalib.geometry.pose.Pose` must say it: target ``left camera of frame k``, one
    source for all, and the rig's unit when both name one.
    """
    typed = [p for p in poses if isinstance(p, Pose)]
    for k, p in enumerate(poses):
        if isinstance(p, Pose) and (p.target != left_camera(k) or p.source != typed[0].source):
            raise InputError(f"frame {k}: a given pose must map one world frame into {left_camera(k)!r}, got "
                             f"{p.source!r} -> {p.target!r}")
        if isinstance(p, Pose) and None not in (p.length_unit, rig.length_unit) and p.length_unit != rig.length_unit:
            raise InputError(f"frame {k}: the pose is in {p.length_unit}, the rig in {rig.length_unit}")
    raw = [checked_pose(p, k) for k, p in enumerate(poses)]
    unit = rig.length_unit
    world = [Pose(r, t, "world (of the given poses)", left_camera(k), unit) for k, (r, t) in enumerate(raw)]
    from_0 = [world[0].inverse().then(w) for w in world]  # left camera 0 -> left camera k
    return [rig.pose_to_rectified(p, 0, k) for k, p in enumerate(from_0)]


def _track(prev_image, prev_depth, prev_sigma, image, rig: RectifiedRig, previous: Pose | None, j: int, k: int):
    """One tracked step (rectified left cameras j -> k): the direct method from a sparse start; findings."""
    sparse = sparse_motion(prev_image, prev_depth, image, rig.focal_px, rig.principal_px)
    start = (sparse.rotation, sparse.translation) if sparse is not None else (
        None if previous is None else (previous.rotation, previous.translation))
    try:
        est = estimate_motion(prev_image, prev_depth, image, rig.focal_px, rig.principal_px, initial=start,
                              depth_sigma=prev_sigma)
    except InputError as exc:
        raise InputError(f"frame {j} -> {k}: {exc}") from None
    found = checks.check_tracking(est, sparse, k)
    disagree = sparse is not None and any(f.check == "tracking agreement" for f in found)
    # when the two disagree the frame is left out; its pose is reported from the features, which a change of
    # exposure or a moving part of the scene misleads less than the image gradients
    r, t = (sparse.rotation, sparse.translation) if disagree else (est.rotation, est.translation)
    step = Pose(r, t, rectified_left_camera(j), rectified_left_camera(k), rig.length_unit)
    return step, est, sparse, found


def fuse_sequence(lefts, rights, rig: RectifiedRig, settings: StereoOptions, poses=None, step_px: int = 2,
                  extend: bool = True, depths=None, progress=None, check_pairs: bool = True,
                  rig_where: str = "the rig", remedy: str | None = None,
                  boundary_fusion: bool = False, close_gaps: bool = True) -> SequenceResult:
    """Fuse a rectified stereo sequence into one model of frame 0's left camera; check every frame.

    ``lefts`` / ``rights``: the rectified pairs (``rig`` says how they were rectified).
    ``poses``: optional list of :class:`~retinalib.geometry.pose.Pose` or ``(R, t)``, world to each
    frame's (unrectified) left camera, ``X_k = R_k X + t_k`` in the rig's unit, any world frame;
    without them the motion is tracked frame to frame and chained. ``depths``: optional
    precomputed ``(depth, sigma)`` per frame in the rectified left cameras (skips the stereo
    step, e.g. to compare trackers on the same depth). ``check_pairs``: run the sparse checks of
    each pair (:mod:`retinalib.dense.reliability`). ``progress(k, result)`` is called after
    each frame (frame 0 included) with the result so far. An unusual rig (its
    :func:`~retinalib.geometry.rig.rig_geometry_warnings`, named ``rig_where``) is a
    critical finding of the whole result. ``remedy``: how the caller widens the disparity search,
    named by the range findings (default the settings' ``min_disparity`` / ``max_disparity``).

    ``boundary_fusion`` (Koch's §4.3, :mod:`~retinalib.dense.sequence.boundary`): the model is a
    triangle mesh from frame 0 on (:attr:`SequenceResult.mesh`, :func:`model_mesh`), each frame
    fuses only the vertices it sees (facing it, not hidden by the mesh; a move that would make
    triangles overlap is held back) and grows the mesh at its open boundaries instead of adding
    loose vertices (``extend`` is then not used). Off by default: the default outputs are as before.
    With it and ``close_gaps``, the last step bridges the narrow open loops no view saw into
    (:func:`~retinalib.dense.sequence.closing.close_gaps`: slits along a ridge, at a corner) and
    leaves the wide openings, the surface never seen; a loop that closes only once its ragged border
    is trimmed loses those measured triangles. :attr:`SequenceResult.gap_closing` says what it did
    (bridged, trimmed and island triangles), and the bridged triangles have ``face_frame`` -1.
    """
    n = len(lefts)
    if n < 1 or len(rights) != n:
        raise InputError(f"a sequence needs as many right as left images (got {n} and {len(rights)})")
    if poses is not None and len(poses) != n:
        raise InputError(f"{len(poses)} poses for {n} frames")
    shape = np.shape(lefts[0])
    for k in range(n):
        if np.shape(lefts[k]) != shape or np.shape(rights[k]) != shape:
            raise InputError(f"frame {k}: image size {np.shape(lefts[k])[:2]} / {np.shape(rights[k])[:2]} differs "
                             f"from frame 0's {shape[:2]}")
    if depths is not None:
        _check_depths(depths, n, shape[:2])
    given = None if poses is None else _relative_poses(poses, rig)
    unit = rig.length_unit
    findings = []
    if rig.calibration is not None:
        from retinalib.geometry.rig import rig_geometry_warnings

        findings = [Finding("rig", w) for w in rig_geometry_warnings(rig.calibration, rig_where)]

    def pair(k):
        """Frame k's depth and sigma (rectified left camera) and the findings of its pair."""
        from retinalib.dense.pair import match_pair, pair_findings_before

        if depths is not None:
            found = (pair_findings_before(lefts[k], rights[k], settings, True, f"frame {k}", remedy) if check_pairs
                     else [])
            return *depths[k], found
        if not check_pairs:
            return *stereo_depth(lefts[k], rights[k], rig, settings)[:2], []
        matched = match_pair(lefts[k], rights[k], settings, where=f"frame {k}", calibrated=True, remedy=remedy)
        return *rig.depth_from_disparity(matched.disparity, matched.sigma_px), matched.findings

    t0 = time.perf_counter()
    z, s, found = pair(0)
    findings += found
    density0 = float(np.mean(np.isfinite(s)))
    if density0 < MIN_DEPTH_DENSITY:
        raise InputError(f"frame 0: depth for only {density0:.1%} of the image: the pair does not match (no texture, "
                         "a wrong disparity search, or images of different scenes)")
    model = init_model(z, s, rig.focal_px, rig.principal_px, step=step_px)
    if not len(model.points):
        # density0 counts finite sigmas only: a sigma map of zeros, or depth only between the step_px grid's pixels,
        # leaves no vertex, and an empty model failed deep inside the first frame's fusion (cv2.remap of no points)
        raise InputError(f"frame 0: no pixel of the {step_px} px grid has a depth and a finite positive sigma: "
                         "nothing to start the model from")
    pixels = back_project(np.where(np.isfinite(s) & (s > 0), z, np.nan), rig.focal_px, rig.principal_px, step_px)[1]
    mesh = None
    if boundary_fusion:
        from retinalib.dense.sequence import boundary

        mesh = boundary.start_mesh(model, pixels, z, s, rig.focal_px, rig.principal_px, step=step_px)
        if not len(mesh.faces):
            # without a triangle the mesh covers nothing, so every later frame failed the overlap check ("its pose
            # puts only 0 model vertices in its view") and the model never grew: say what is wrong instead
            raise InputError(f"frame 0: its {len(model.points)} depth pixels on the {step_px} px grid make no "
                             "triangle of the wire-frame to grow (no neighbouring pixels at nearby depths)")
    identity = Pose.identity(rectified_left_camera(0), unit)
    result = SequenceResult(model, rig, [rig.pose_to_cameras(identity, 0, 0)], [None], [None],
                            reference_vertices=len(model.points), reference_pixels=pixels, step_px=step_px)
    result.mesh = mesh
    result.log.append({"frame": 0, "vertices": len(model.points), "fused": 0, "occluded": 0, "gated": 0, "added": 0,
                       "depth_density": density0, "time_s": time.perf_counter() - t0, "pose": "reference",
                       "warnings": [f.message for f in found], **_mesh_row(mesh)})
    result.findings = list(findings)
    if progress is not None:
        progress(0, result)
    # the anchor: the last frame accepted into the model, which the next frame is tracked from
    anchor, z_anchor, s_anchor, step = 0, z, s, None
    pose_anchor, chained, common = identity, np.zeros((6, 6)), np.zeros((6, 6))
    scale, scales = 1.0, []  # the factor on every stated matching sigma, from the frames' own consistency
    for k in range(1, n):
        t0 = time.perf_counter()
        row, pose, cov, step_cov, fused, found = {"frame": k}, None, None, None, None, []
        try:
            z, s, found = pair(k)
        except InputError as exc:  # this pair cannot be matched as (left, right): the frame is left out
            z = s = None
            found = [Finding("pair", str(exc))]
        t_stereo = time.perf_counter() - t0
        density = float(np.mean(np.isfinite(s))) if s is not None else 0.0
        if s is not None and density < 0.25 * density0:
            found.append(Finding("depth density", f"frame {k}: depth for only {density:.1%} of the image against "
                                                  f"{density0:.1%} in frame 0: its pair does not match (a right image "
                                                  "of another scene, no texture)"))
            z = s = None
        if z is not None and given is None:
            try:
                track, est, sparse, tracked = _track(to_grey(lefts[anchor]), z_anchor, s_anchor, to_grey(lefts[k]), rig,
                                                     step, anchor, k)
            except InputError as exc:
                found.append(Finding("tracking failure", str(exc)))
            else:
                found += tracked
                chain_k = _chain(chained, common, track, est)
                pose, cov = pose_anchor.then(track), chain_k[0] + chain_k[1] @ chain_k[1].T
                step_cov = _step_covariance(est)
                row.update({"pose": "sparse + direct" if sparse is not None else "direct", "tracked_from": anchor,
                            "residual_grey": est.residual_sigma, "noise_grey": est.noise_sigma,
                            "texture_grey": est.texture_sigma, "flow_px": est.flow_px,
                            "correction_px": est.correction_px,
                            "sparse_inliers": 0 if sparse is None else sparse.n_inliers})
        elif given is not None:
            pose = given[k]
            row["pose"] = "given"
        relative, trial_scale, n_gated, n_fused, n_hidden, offset = float("nan"), scale, 0, 0, 0, float("nan")

        overlap = [0]  # with boundary fusion: the frame's pixels the mesh meets (the overlap check's count)

        def fuse(start, sigma_scale):
            """The frame fused into ``start``: with boundary fusion under the mesh's visibility (the vertices the frame
            cannot see are neither fused nor judged by the checks). Returned twice: the step judged, the one taken."""
            step_k = fuse_frame(start, pose.rotation, pose.translation, z, s * sigma_scale, rig.focal_px,
                                rig.principal_px, pose_covariance=cov)
            if mesh is None:
                return step_k, step_k
            used, hidden, held = boundary.mesh_fusion(step_k, replace(mesh, model=start), pose.rotation,
                                                      pose.translation, rig.focal_px, rig.principal_px, np.shape(z))
            row.update({"hidden": hidden, "held": held})
            overlap[0] = boundary.agreeing_pixels(mesh, pose.rotation, pose.translation, z, rig.focal_px,
                                                  rig.principal_px, step_px)
            return used, used

        if pose is not None and z is not None:
            fused, taken = fuse(model, scale)
            relative = _scatter(fused.z_scores, fused.flags)
            judged = relative
            # the first frame that scatters sets the scale and is judged with it, up to the most the matcher's sigma
            # may be off (beyond, the frame is wrong, not the sigma)
            if not scales and 1.0 < relative <= checks.MAX_SIGMA_SCALE:
                trial_scale = scale * relative
                fused, taken = fuse(model.scaled(relative), trial_scale)
                judged = _scatter(fused.z_scores, fused.flags)
            flags = fused.flags
            n_gated, n_fused, n_hidden = (int(np.sum(flags == f)) for f in ("gated", "fused", "occluded"))
            offset = _systematic_offset(fused.z_scores, flags, model.points, pose, rig, np.shape(lefts[k]))
            seen = n_gated + n_fused + n_hidden
            own_overlap = seen if mesh is None else overlap[0]
            own = int(np.sum(np.isfinite(s[::step_px, ::step_px])))
            found += [f for f in (checks.check_overlap(own_overlap, own, k), checks.check_gated_share(n_gated, seen, k),
                                  checks.check_fused_share(n_fused, seen, k), checks.check_innovations(judged, k),
                                  checks.check_offset(offset, k)) if f is not None]
        # a frame that cannot be trusted is left out of the model: its pose is reported (and flagged), and the
        # next frame is tracked from the last frame that was fused
        accepted = fused is not None and not any(f.critical for f in found)
        added = 0
        if accepted:
            model = taken.model
            if mesh is not None:
                grown = boundary.grow_mesh(replace(mesh, model=model), pose.rotation, pose.translation, z,
                                           s * trial_scale, rig.focal_px, rig.principal_px, k, step=step_px)
                mesh, model, added = grown.mesh, grown.mesh.model, grown.new_vertices
            elif extend:
                model, added = extend_model(model, pose.rotation, pose.translation, z, s * trial_scale, rig.focal_px,
                                            rig.principal_px, step=step_px)
            if np.isfinite(judged):
                scales.append(trial_scale * judged)
            new_scale = max(1.0, float(np.median(scales))) if scales else trial_scale
            model, scale = model.scaled(new_scale / trial_scale), new_scale
            if mesh is not None:
                mesh = replace(mesh, model=model)
            if given is None:
                step, (chained, common) = track, chain_k
            anchor, z_anchor, s_anchor, pose_anchor = k, z, s * scale, pose
        result.model = model
        result.mesh = mesh
        row.update(_mesh_row(mesh))
        result.poses.append(None if pose is None else rig.pose_to_cameras(pose, 0, k))
        result.pose_covariances.append(None if cov is None else rebased_covariance(cov, rig.rectifying_rotation.T))
        result.step_covariances.append(None if step_cov is None else
                                       rebased_covariance(step_cov, rig.rectifying_rotation.T))
        row.update({"fused_into_model": accepted, "vertices": len(model.points),
                    "fused": n_fused if accepted else 0, "occluded": n_hidden, "gated": n_gated,
                    "added": int(added), "innovation_scatter": relative, "innovation_offset": offset,
                    "sigma_scale": scale,
                    "depth_density": density,
                    "stereo_s": t_stereo, "time_s": time.perf_counter() - t0, "warnings": [f.message for f in found]})
        result.log.append(row)
        result.findings += found
        if progress is not None:
            progress(k, result)
    if mesh is not None and close_gaps:
        result.mesh, result.gap_closing = _closed(mesh)
    result.sigma_scale = scale
    check = checks.check_sigma_scale(scale)
    if check is not None:
        result.findings.append(check)
    if rig.calibration is not None and rig.rectification is not None:
        from retinalib.dense.depth import systematic_depth_sigma

        result.systematic_sigma = systematic_depth_sigma(rig.calibration, rig.rectification, model.points)
    return result


def _check_depths(depths, n: int, shape) -> None:
    """Refuse given ``depths`` that are not one (depth, sigma) pair of the images' size per frame.

    A depth map of another size was fused silently (its pixels read against the rig's principal
    point as if they were the image's), and a short list failed with an IndexError at its end.
    """
    if len(depths) != n:
        raise InputError(f"{len(depths)} depth maps for {n} frames")
    for k, pair in enumerate(depths):
        try:
            z, s = pair
        except (TypeError, ValueError):
            raise InputError(f"frame {k}: a given depth must be a (depth, sigma) pair of images") from None
        if np.shape(z) != tuple(shape) or np.shape(s) != tuple(shape):
            raise InputError(f"frame {k}: depth {np.shape(z)} and sigma {np.shape(s)} must both have the images' "
                             f"size {tuple(shape)} (rows, columns)")
        with np.errstate(invalid="ignore"):
            negative = int(np.sum(np.asarray(s, float) < 0))
        if negative:  # fusion counted a negative sigma by its square, the mesh's growth as no measurement
            raise InputError(f"frame {k}: {negative} pixels of its sigma are negative (a standard deviation is >= 0; "
                             "NaN where there is no measurement)")


def _closed(mesh):
    """The grown mesh with its narrow gaps bridged (Koch §4.3's closed model), and the
    :class:`~retinalib.dense.sequence.closing.GapClosing` that says how."""
    from retinalib.dense.sequence.closing import close_gaps

    closing = close_gaps(mesh.points, mesh.faces)
    frames = np.concatenate([np.asarray(mesh.face_frame)[closing.kept],
                             np.full(closing.bridged_triangles, -1, np.asarray(mesh.face_frame).dtype)])
    return replace(mesh, faces=closing.faces, face_frame=frames), closing


def _mesh_row(mesh) -> dict:
    """A frame's log entries for the grown mesh: its triangles, open-boundary edges and loops (none without one)."""
    if mesh is None:
        return {}
    from retinalib.dense.sequence.mesh_checks import boundary_summary

    edges = boundary_summary(mesh.faces)
    return {"mesh_triangles": int(len(mesh.faces)), "boundary_edges": edges.boundary_edges,
            "boundary_loops": edges.boundary_loops}


def model_mesh(result: SequenceResult):
    """The grown wire-frame of a sequence fused with ``boundary_fusion`` (Koch §4.3), in frame 0's left camera.

    A :class:`~retinalib.dense.sequence.mesh.TriangleMesh` of the vertices in triangles (the
    fused model's, turned from frame 0's rectified camera into its left camera; rig unit), no
    texture coordinates (its triangles come from many views), ``segment`` the frame that created
    each vertex. Raises :class:`~retinalib.errors.InputError` for a result fused without it.
    """
    from retinalib.dense.sequence.boundary import compact
    from retinalib.dense.sequence.mesh import TriangleMesh

    if result.mesh is None:
        raise InputError("the sequence was fused without boundary_fusion: it has no grown mesh (reference_mesh "
                         "gives frame 0's wire-frame)")
    points, faces, index = compact(result.mesh)
    return TriangleMesh(result.rig.to_left_camera(points), faces, None, np.asarray(result.mesh.vertex_frame)[index])


def reference_mesh(result: SequenceResult, image_shape):
    """Return the wire-frame (a :class:`~retinalib.dense.sequence.mesh.TriangleMesh`) of the fused vertices frame 0
    created (frame 0's pixel grid), in frame 0's left camera.

    The fused vertices keep their grid neighbours; the grid's depth is segmented by the
    histogram of normals (:func:`retinalib.dense.sequence.surfaces.segment_by_normals`) and
    triangulated per segment (:func:`retinalib.dense.sequence.mesh.segment_mesh`) in the rectified
    camera; the vertices are then turned into the left camera's own frame. Texture coordinates
    point into frame 0's own left image (projected through its lens) when the rig's
    calibration is known, else into the rectified left image (the same image for a rig that
    needs no rectification).
    """
    from retinalib.dense.sequence.mesh import segment_mesh, texture_coordinates
    from retinalib.dense.sequence.surfaces import segment_by_normals

    rig = result.rig
    h, w = image_shape[:2]
    step = result.step_px
    grid = np.full(((h + step - 1) // step, (w + step - 1) // step, 3), np.nan)
    px = result.reference_pixels.astype(int) // step
    grid[px[:, 1], px[:, 0]] = result.model.points[:result.reference_vertices]
    principal_grid = (rig.principal_px[0] / step, rig.principal_px[1] / step)
    labels = segment_by_normals(grid[..., 2], rig.focal_px / step, principal_grid)
    mesh = segment_mesh(grid, labels, rig.focal_px, rig.principal_px, (w, h))
    mesh = replace(mesh, points=rig.to_left_camera(np.asarray(mesh.points)))
    if rig.calibration is not None:
        cal = rig.calibration
        mesh = replace(mesh, texture_uv=texture_coordinates(mesh.points, 0.0, (0.0, 0.0), cal.image_size,
                                                            cal.k_left, cal.dist_left))
    return mesh
