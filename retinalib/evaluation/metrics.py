"""Errors against ground truth: closed-form similarity alignment (Horn 1987) and e1 (eq. 21)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinalib import validation as check
from retinalib.errors import InputError


@dataclass(frozen=True)
class Similarity:
    """``target ~ scale * rotation @ source + translation``; ``rotation`` may be a reflection if allowed."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points) -> np.ndarray:
        return self.scale * np.asarray(points, float) @ self.rotation.T + self.translation


def horn_similarity(source, target) -> Similarity:
    """Return the least-squares similarity taking ``source`` (n, 3) onto ``target`` by Horn's unit quaternions.

    The rotation is the eigenvector of the largest eigenvalue of Horn's symmetric 4 x 4
    matrix N; the scale is the least-squares scale given that rotation.

    >>> rng = np.random.default_rng(0)
    >>> p = rng.normal(size=(20, 3))
    >>> c, s = np.cos(0.3), np.sin(0.3)
    >>> r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    >>> sim = horn_similarity(p, 2.5 * p @ r.T + [1, 2, 3])
    >>> round(sim.scale, 9), bool(np.allclose(sim.rotation, r))
    (2.5, True)
    """
    p = check.finite_array(source, "source", shape=(None, 3), min_shape=(3, None))
    q = check.finite_array(target, "target", shape=(None, 3), min_shape=(3, None))
    if p.shape != q.shape:
        raise InputError(f"alignment needs two (n >= 3, 3) point sets of equal shape, got source {p.shape} and "
                         f"target {q.shape}")
    pc, qc = p.mean(axis=0), q.mean(axis=0)
    p0, q0 = p - pc, q - qc
    m = p0.T @ q0  # S_ab = sum p_a q_b
    sxx, sxy, sxz = m[0]
    syx, syy, syz = m[1]
    szx, szy, szz = m[2]
    n = np.array([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ])
    w, v = np.linalg.eigh(n)
    q0w, qx, qy, qz = v[:, -1]
    rot = np.array([
        [q0w**2 + qx**2 - qy**2 - qz**2, 2 * (qx * qy - q0w * qz), 2 * (qx * qz + q0w * qy)],
        [2 * (qy * qx + q0w * qz), q0w**2 - qx**2 + qy**2 - qz**2, 2 * (qy * qz - q0w * qx)],
        [2 * (qz * qx - q0w * qy), 2 * (qz * qy + q0w * qx), q0w**2 - qx**2 - qy**2 + qz**2],
    ])
    denom = np.sum(p0 * p0)
    scale = float(np.sum(q0 * (p0 @ rot.T)) / denom) if denom > 0 else 1.0
    return Similarity(scale, rot, qc - scale * rot @ pc)


def align_to_truth(reconstruction, truth, allow_reflection: bool = True) -> np.ndarray:
    """Return ``reconstruction`` after the best similarity alignment onto ``truth``.

    Affine cameras cannot tell a surface from its mirror image (depth reversal), so by
    default the mirrored reconstruction is aligned too and the better fit kept.
    """
    rec = check.finite_array(reconstruction, "reconstruction", shape=(None, 3), min_shape=(3, None))
    gt = check.finite_array(truth, "truth", shape=(None, 3), min_shape=(3, None))
    if rec.shape != gt.shape:
        raise InputError(f"reconstruction {rec.shape} and truth {gt.shape} must have the same shape (n, 3)")
    best, best_sq = None, np.inf
    for cand in ([rec, rec * [1.0, 1.0, -1.0]] if allow_reflection else [rec]):
        aligned = horn_similarity(cand, gt).apply(cand)
        sq = float(np.sum((aligned - gt) ** 2))
        if sq < best_sq:
            best, best_sq = aligned, sq
    return best


def per_point_error(reconstruction, truth) -> np.ndarray:
    """Return each point's 3-D error after alignment (units of ``truth``)."""
    aligned = align_to_truth(reconstruction, truth)
    return np.linalg.norm(aligned - np.asarray(truth, float), axis=1)


def registration_error(reconstruction, truth, allow_reflection: bool = True) -> float:
    """Return e1 (eq. 21): RMS 3-D error after similarity alignment, relative to the truth's RMS size.

    >>> rng = np.random.default_rng(0)
    >>> gt = rng.normal(size=(30, 3))
    >>> registration_error(3.0 * gt * [1, 1, -1] + 7.0, gt) < 1e-12
    True
    """
    gt = check.finite_array(truth, "truth", shape=(None, 3), min_shape=(3, None))
    size = np.sqrt(np.mean(np.sum((gt - gt.mean(axis=0)) ** 2, axis=1)))
    if not size > 0:
        raise InputError("truth: all points coincide; the relative error e1 is undefined")
    aligned = align_to_truth(reconstruction, gt, allow_reflection)
    return float(np.sqrt(np.mean(np.sum((aligned - gt) ** 2, axis=1))) / size)


def fill_invalid_disparities(disp) -> np.ndarray:
    """Fill invalid (non-finite) disparities along each row with the smaller valid neighbour (background fill).

    >>> fill_invalid_disparities(np.array([[np.inf, 5.0, np.inf, 3.0, np.inf]])).tolist()
    [[5.0, 5.0, 3.0, 3.0, 3.0]]
    """
    d = check.as_real_array(disp, "disp")
    if d.ndim != 2:
        raise InputError(f"disp must be a 2-D disparity map, got shape {d.shape}")
    out = d.copy()
    h, w = d.shape
    cols = np.arange(w)
    for y in range(h):
        ok = np.isfinite(d[y])
        if not ok.any():
            continue
        idx = cols[ok]
        left = np.searchsorted(idx, cols, side="right") - 1
        right = np.searchsorted(idx, cols, side="left")
        lv = np.where(left >= 0, d[y, idx[np.clip(left, 0, len(idx) - 1)]], np.inf)
        rv = np.where(right < len(idx), d[y, idx[np.clip(right, 0, len(idx) - 1)]], np.inf)
        out[y, ~ok] = np.minimum(lv, rv)[~ok]
    return out


def middlebury_metrics(disp, gt, thresholds=(0.5, 1.0, 2.0, 4.0), scale: float = 1.0) -> dict:
    """Return Middlebury-style metrics of a disparity map against ground truth.

    Pixels with finite, positive ground truth are evaluated. ``as_bad``: a missing
    estimate counts as wrong (error infinite for bad-t, excluded from avgerr/rms);
    ``filled``: missing estimates are first filled by :func:`fill_invalid_disparities`.
    ``scale`` multiplies the estimate (e.g. when the ground truth is at another resolution).
    """
    scale = check.positive_float(scale, "scale")
    est = check.as_real_array(disp, "disp")
    ref = check.as_real_array(gt, "gt")
    for name, arr in (("disp", est), ("gt", ref)):
        if arr.ndim != 2 or 0 in arr.shape:
            raise InputError(f"{name} must be a non-empty 2-D disparity map, got shape {arr.shape}")
    if est.shape != ref.shape:
        raise InputError(f"disparity disp {est.shape} and ground truth gt {ref.shape} differ in size")
    try:
        thresholds = tuple(check.non_negative_float(t, "thresholds") for t in thresholds)
    except TypeError:
        raise InputError(f"thresholds must be a sequence of numbers >= 0, got {thresholds!r}") from None
    if not thresholds:
        raise InputError("thresholds must name at least one error threshold in pixels")
    est = est * scale
    valid_gt = np.isfinite(ref) & (ref > 0)
    if not valid_gt.any():
        raise InputError("gt: ground truth has no valid pixel (finite and > 0)")
    out = {"n_evaluated": int(valid_gt.sum())}
    have = np.isfinite(est) & valid_gt
    out["density"] = float(have.sum() / valid_gt.sum())
    for label, values in (("as_bad", est), ("filled", fill_invalid_disparities(est))):
        err = np.abs(values[valid_gt] - ref[valid_gt])
        finite = np.isfinite(err)
        m = {f"bad_{t:g}": float(100.0 * np.mean(~finite | (err > t))) for t in thresholds}
        m["avgerr"] = float(err[finite].mean()) if finite.any() else float("nan")
        m["rms"] = float(np.sqrt(np.mean(err[finite] ** 2))) if finite.any() else float("nan")
        out[label] = m
    return out


def depth_error_summary(error, sigma, unit: str = "mm") -> dict:
    """Mean and median |depth error|, RMS stated sigma and the share within 2 stated sigma (finite errors only).

    ``error`` (n,) is each point's depth error against the truth, ``sigma`` (n,) its stated
    standard deviation, both in ``unit`` (named in the keys). The share is about 0.95 when the
    sigmas are honest and the errors normal.

    >>> depth_error_summary([0.1, -0.2, np.nan], [0.1, 0.2, 0.1])["within_2_sigma"]
    1.0
    """
    e, s = np.abs(np.asarray(error, float)), np.asarray(sigma, float)
    ok = np.isfinite(e) & np.isfinite(s)
    if not ok.any():
        raise InputError("no finite depth error to summarise")
    return {f"mean_error_{unit}": float(np.mean(e[ok])), f"median_error_{unit}": float(np.median(e[ok])),
            f"rms_stated_sigma_{unit}": float(np.sqrt(np.mean(s[ok] ** 2))),
            "within_2_sigma": float(np.mean(e[ok] <= 2.0 * s[ok]))}


def error_correlation_by_lag(errors) -> list[dict]:
    """Correlation of the same points' errors between two measurements, by how many measurements apart they are.

    ``errors`` (m, n): the error of each of n points in each of m measurements in order (e.g.
    the frames of a sequence). Row ``lag`` of the result is the mean over all pairs of
    measurements ``lag`` apart; independent errors give about 0, a bias every measurement
    shares gives 1.

    >>> rng = np.random.default_rng(0)
    >>> bias = rng.normal(size=1000)
    >>> rows = error_correlation_by_lag(bias + 0.5 * rng.normal(size=(3, 1000)))
    >>> [(r["frames_apart"], round(r["correlation"], 1)) for r in rows]
    [(1, 0.8), (2, 0.8)]
    """
    e = np.asarray(errors, float)
    if e.ndim != 2 or e.shape[0] < 2 or e.shape[1] < 3 or not np.isfinite(e).all():
        raise InputError(f"errors must be finite, (measurements >= 2, points >= 3), got shape {e.shape}")
    return [{"frames_apart": lag, "correlation": float(np.mean([np.corrcoef(e[i], e[i + lag])[0, 1]
                                                                for i in range(len(e) - lag)]))}
            for lag in range(1, len(e))]
