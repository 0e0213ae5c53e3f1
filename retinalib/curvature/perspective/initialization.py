"""A start for calibrated perspective bundle adjustment from the data alone.

Nothing here knows how fundus images are taken: not the order of the views, the field
layout, the image orientation, the axis conventions or the distances. The start is the
textbook calibrated pipeline (Hartley and Zisserman, ch. 9-12 and 18):

1. every pair of views sharing enough points gets an essential matrix (five-point
   algorithm in RANSAC, OpenCV ``findEssentialMat``) and a relative pose (``recoverPose``,
   the cheirality test picks one of the four decompositions);
2. the pair with the widest parallax (median angle between the two rays of its
   triangulated points) from which every other view can be placed is the reference: its
   first view is the world frame, its baseline the unit of length;
3. the remaining views are added one at a time, the one seeing most triangulated points
   first, by ``solvePnP`` (SQPnP, then Levenberg-Marquardt on the reprojection error), or,
   when it sees too few of them, by its essential matrix with a placed view and the scale
   from the known points it sees; every point seen by two registered views is triangulated
   (linear, all views).

On ETDRS-like views the relative pose is close to the bas-relief ambiguity: depth
relief and rotation trade off against each other, and under noise the reprojection error
alone fixes the relief poorly. :func:`relief_hypotheses` therefore derives alternative
starts that keep the reference view's image exactly (points slid along its rays, depth
relief about the mean depth scaled by a factor; -1 is the mirror, Necker reversal) and
re-registers the other views on them; the bundle adjustment runs from each and the
lowest plausible cost wins (:mod:`retinalib.curvature.perspective_route`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from retinalib.errors import InputError

#: A pair needs this many common points for an essential matrix (the five-point solver needs 5).
MIN_PAIR_POINTS = 8
#: solvePnP needs this many triangulated points seen by the view to register it.
MIN_PNP_POINTS = 6
#: A view placed by its essential matrix takes its scale from the median over this many known points at least
#: (with 2 a wrong point can set it; the bundle adjustment and the reliability checks judge the result: on
#: notebook 07's cohort one eye is placed so, within 2 degrees of its true curvature).
MIN_SCALE_POINTS = 2
#: Pairs scored for parallax use at most this many common points (evenly spaced), for speed.
MAX_SCORING_POINTS = 150
#: RANSAC inlier threshold in pixels for the essential matrix (distortion is not yet known).
RANSAC_THRESHOLD_PX = 3.0


@dataclass
class StartGeometry:
    """Cameras (world-to-camera rotations, projection centres) and points of a start, in baseline units."""

    rotations: np.ndarray  # (v, 3, 3)
    centers: np.ndarray  # (v, 3)
    points: np.ndarray  # (n, 3)
    reference_pair: tuple[int, int]
    pair_parallax_deg: dict = field(default_factory=dict)  # (i, j) -> median parallax of the pair
    registration_order: list = field(default_factory=list)
    name: str = "data"
    depth: float | None = None  # the prior's depth scale Z0 shared by the fits of one reconstruction
    sphere: np.ndarray | None = None  # (c, R) of a fitted prior, to continue from

    def as_dict(self) -> dict:
        return {"reference_pair": list(self.reference_pair),
                "reference_parallax_deg": self.pair_parallax_deg.get(self.reference_pair),
                "registration_order": list(self.registration_order)}


def rays_from_pixels(uv: np.ndarray) -> np.ndarray:
    """Return homogeneous rays (..., 3) of normalised image coordinates (..., 2)."""
    return np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)


def triangulate(uv: np.ndarray, visible: np.ndarray, rotations: np.ndarray, centers: np.ndarray,
                views=None) -> np.ndarray:
    """Return the linear (DLT) triangulation of every point from the given registered views.

    ``uv`` (v, n, 2) normalised coordinates, ``visible`` (v, n). Each view contributes the
    two rows ``u P3 - P1``, ``v P3 - P2`` of its camera ``P = R [I | -C]``; the point is the
    smallest eigenvector of the 4 x 4 sum of their outer products (rows normalised), all
    points at once. Points seen by fewer than two of ``views`` come back as NaN.
    """
    v, n, _ = uv.shape
    views = range(v) if views is None else views
    a = np.zeros((n, 4, 4))
    count = np.zeros(n, int)
    for i in views:
        p = np.concatenate([rotations[i], -(rotations[i] @ centers[i])[:, None]], axis=1)  # (3, 4)
        vis = visible[i]
        u = np.where(vis, uv[i, :, 0], 0.0)
        w = np.where(vis, uv[i, :, 1], 0.0)
        r1 = u[:, None] * p[2] - p[0]
        r2 = w[:, None] * p[2] - p[1]
        for r in (r1, r2):
            r = r / np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-300)
            a += vis[:, None, None] * (r[:, :, None] * r[:, None, :])
        count += vis
    out = np.full((n, 3), np.nan)
    ok = count >= 2
    if ok.any():
        _, vec = np.linalg.eigh(a[ok])
        h = vec[:, :, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            out[ok] = h[:, :3] / h[:, 3:4]
    return out


def _ray_angle_deg(points, ca, cb) -> np.ndarray:
    da, db = points - ca, points - cb
    cos = np.einsum("na,na->n", da, db) / (np.linalg.norm(da, axis=1) * np.linalg.norm(db, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _spread(idx: np.ndarray, limit: int) -> np.ndarray:
    if len(idx) <= limit:
        return idx
    return idx[np.linspace(0, len(idx) - 1, limit).astype(int)]


def relative_pose(uv_a: np.ndarray, uv_b: np.ndarray, focal_px: float):
    """Return (R, t, inlier mask) of view b relative to view a from normalised coordinates (m, 2).

    ``x_b ~ R x_a + t`` with ``|t| = 1``; ``None`` when OpenCV finds no essential matrix.
    """
    eye = np.eye(3)
    try:
        e, mask = cv2.findEssentialMat(uv_a, uv_b, eye, method=cv2.RANSAC, prob=0.999,
                                       threshold=RANSAC_THRESHOLD_PX / focal_px)
    except cv2.error:  # degenerate configurations (collinear points) trip OpenCV's assertions
        return None
    if e is None or e.shape[0] < 3:
        return None
    best = None
    try:
        for k in range(e.shape[0] // 3):  # several solutions: keep the one with most inliers after cheirality
            n_good, r, t, m = cv2.recoverPose(e[3 * k:3 * k + 3], uv_a, uv_b, eye, mask=mask.copy())
            if best is None or n_good > best[0]:
                best = (n_good, r, t, m)
    except cv2.error:
        return None
    _, r, t, m = best
    return r, t[:, 0], m[:, 0].astype(bool)


def _pair_start(uv, visible, a, b, focal_px):
    """Return rotations/centres of views a (identity, origin) and b (unit baseline), and the parallax."""
    common = np.flatnonzero(visible[a] & visible[b])
    sub = _spread(common, MAX_SCORING_POINTS)
    pose = relative_pose(uv[a, sub], uv[b, sub], focal_px)
    if pose is None:
        return None
    r, t, inliers = pose
    v = uv.shape[0]
    rotations = np.tile(np.eye(3), (v, 1, 1))
    centers = np.zeros((v, 3))
    rotations[b] = r
    centers[b] = -r.T @ t
    pts = triangulate(uv[:, sub], visible[:, sub], rotations, centers, views=(a, b))
    ok = inliers & np.isfinite(pts).all(axis=1)
    if ok.sum() < MIN_PAIR_POINTS:
        return None
    # depth in front of both cameras is part of a valid pose
    za = pts[ok, 2]
    zb = (pts[ok] - centers[b]) @ r[2]
    front = (za > 0) & (zb > 0)
    if front.mean() < 0.5:
        return None
    parallax = float(np.median(_ray_angle_deg(pts[ok][front], centers[a], centers[b])))
    return rotations, centers, parallax


def register_view(uv_i: np.ndarray, points: np.ndarray):
    """Return (R, C) of a view from 3-D points (m, 3) and their normalised images (m, 2) by PnP."""
    obj = np.ascontiguousarray(points, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(uv_i, np.float64).reshape(-1, 1, 2)
    eye = np.eye(3)
    ok = False
    for flags in (cv2.SOLVEPNP_SQPNP, cv2.SOLVEPNP_EPNP):
        try:  # degenerate point sets trip OpenCV's assertions: try the next solver
            ok, rvec, tvec = cv2.solvePnP(obj, img, eye, None, flags=flags)
        except cv2.error:
            ok = False
        if ok:
            break
    if not ok:
        return None
    try:
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, eye, None, rvec, tvec)
    except cv2.error:
        return None
    r = cv2.Rodrigues(rvec)[0]
    return r, -r.T @ tvec[:, 0]


def register_by_pair(uv, visible, rotations, centers, known_points, placed, i, focal_px):
    """Place view ``i`` from its essential matrix with a placed view and the scale from a few known points.

    For views that see too few triangulated points for PnP (a second field linked to the
    first by only a handful of points seen three times): the placed view ``r`` sharing most
    points with ``i`` gives the rotation and the baseline's direction (``x_i ~ R x_r + s t``),
    and each known point ``X`` seen by ``i`` a scale, from ``u x (R R_r (X - C_r) + s t) = 0``
    (least squares per point; the median over at least :data:`MIN_SCALE_POINTS`). Returns
    ``(R_i, C_i)`` or ``None``.
    """
    shared = [(int((visible[r] & visible[i]).sum()), r) for r in placed]
    count, r = max(shared)
    sel = visible[i] & np.isfinite(known_points).all(axis=1)
    if count < MIN_PAIR_POINTS or sel.sum() < MIN_SCALE_POINTS:
        return None
    common = np.flatnonzero(visible[r] & visible[i])
    pose = relative_pose(uv[r, common], uv[i, common], focal_px)
    if pose is None:
        return None
    rot, t, _ = pose
    rot_i = rot @ rotations[r]
    p = (known_points[sel] - centers[r]) @ rot_i.T
    u = np.column_stack([uv[i, sel], np.ones(int(sel.sum()))])
    c_p, c_t = np.cross(u, p), np.cross(u, t)
    # one scale per point, the median of them: one wrong point does not set the view's scale
    scale = float(np.median(-np.sum(c_p * c_t, axis=1) / np.maximum(np.sum(c_t * c_t, axis=1), 1e-300)))
    if not np.isfinite(scale) or scale <= 0:
        return None
    return rot_i, centers[r] - scale * rot_i.T @ t


def _register_remaining(uv, visible, rotations, centers, registered, names, focal_px):
    """Register every other view by PnP, most-seen first, triangulating as views are added.

    A view seeing too few triangulated points for PnP is placed by :func:`register_by_pair`.
    """
    v = uv.shape[0]
    order = list(registered)
    pts = triangulate(uv, visible, rotations, centers, views=order)
    while len(order) < v:
        known = np.isfinite(pts).all(axis=1)
        counts = [(int((visible[i] & known).sum()), i) for i in range(v) if i not in order]
        count, i = max(counts)
        if count >= MIN_PNP_POINTS:
            sel = visible[i] & known
            pose = register_view(uv[i, sel], pts[sel])
            if pose is None:
                raise InputError(f"image {names[i]}: its pose cannot be found from its {count} points (PnP failed)")
        else:
            pose = register_by_pair(uv, visible, rotations, centers, pts, order, i, focal_px)
            if pose is None:
                raise InputError(f"image {names[i]} shares only {count} points with the images registered so far "
                                 f"(at least {MIN_PNP_POINTS} needed to place it, or {MIN_PAIR_POINTS} common points "
                                 f"with one of them and {MIN_SCALE_POINTS} known points for its scale)")
        rotations[i], centers[i] = pose
        order.append(i)
        pts = triangulate(uv, visible, rotations, centers, views=order)
    return pts, order


def data_driven_start(uv: np.ndarray, visible: np.ndarray, focal_px: float, names=None) -> StartGeometry:
    """Return the start of :mod:`retinalib.curvature.perspective.initialization` for normalised observations ``uv`` (v, n, 2).

    ``visible`` (v, n) marks the observed entries (others may hold anything); ``focal_px``
    converts the RANSAC threshold to normalised units; ``names`` name the views in errors.
    The reference pair's first view is at the origin with the identity rotation and its
    second view at distance 1: lengths are in units of the reference baseline.
    """
    v, n, _ = uv.shape
    names = list(names) if names is not None else [str(i) for i in range(v)]
    uv = np.where(visible[..., None], uv, 0.0)
    scores = {}
    starts = {}
    for a in range(v):
        for b in range(a + 1, v):
            if int((visible[a] & visible[b]).sum()) < MIN_PAIR_POINTS:
                continue
            res = _pair_start(uv, visible, a, b, focal_px)
            if res is not None:
                starts[(a, b)] = res
                scores[(a, b)] = res[2]
    if not scores:
        raise InputError("no pair of images shares enough points in a consistent two-view geometry "
                         f"(at least {MIN_PAIR_POINTS} common points and an essential matrix are needed)")
    # widest parallax first; a pair whose few common points cannot place the other views (two
    # views of different fields, say) gives way to the next one
    first_error = None
    for ref in sorted(scores, key=scores.get, reverse=True):
        rotations, centers, _ = starts[ref]
        try:
            pts, order = _register_remaining(uv, visible, rotations, centers, list(ref), names, focal_px)
            bad = ~np.isfinite(pts).all(axis=1)
            if bad.any():
                j = int(np.flatnonzero(bad)[0])
                raise InputError(f"point {j} cannot be triangulated (seen in fewer than two placed images)")
        except InputError as error:
            first_error = first_error or error
            continue
        return StartGeometry(rotations, centers, pts, ref, scores, order)
    raise first_error


def relief_hypotheses(start: StartGeometry, uv, visible, factors=(0.5, 2.0, -1.0), names=None) -> list[StartGeometry]:
    """Return starts whose depth relief, seen from the reference view, is scaled by each factor.

    Each point slides along its ray from the reference view ``a`` to the depth
    ``d_mean + f (d - d_mean)``, so view ``a`` sees exactly what it saw; the other views are
    placed again by PnP (factor -1 is the mirror image in depth). Starts whose PnP fails
    are dropped.
    """
    a = start.reference_pair[0]
    names = list(names) if names is not None else [str(i) for i in range(uv.shape[0])]
    offset = start.points - start.centers[a]
    depth = np.linalg.norm(offset, axis=1)
    unit = offset / depth[:, None]
    mean = float(np.mean(depth))
    uv0 = np.where(visible[..., None], uv, 0.0)
    out = []
    for f in factors:
        new_depth = mean + f * (depth - mean)
        if np.any(new_depth <= 0):
            continue
        pts = start.centers[a] + unit * new_depth[:, None]
        rotations, centers = start.rotations.copy(), start.centers.copy()
        try:
            for i in range(uv.shape[0]):
                if i == a:
                    continue
                pose = register_view(uv0[i, visible[i]], pts[visible[i]])
                if pose is None:
                    raise InputError("PnP failed")
                rotations[i], centers[i] = pose
        except (InputError, cv2.error):
            continue
        scale = np.linalg.norm(centers[start.reference_pair[1]] - centers[a])
        if not np.isfinite(scale) or scale <= 0:
            continue
        centers = centers[a] + (centers - centers[a]) / scale
        pts = start.centers[a] + (pts - start.centers[a]) / scale
        out.append(StartGeometry(rotations, centers, pts, start.reference_pair, start.pair_parallax_deg,
                                 start.registration_order, name=f"relief x{f:g}"))
    return out
