"""Errors against ground truth: closed-form similarity alignment (Horn 1987) and e1 (eq. 21)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
    p = np.asarray(source, float)
    q = np.asarray(target, float)
    if p.shape != q.shape or p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise InputError(f"alignment needs two (n >= 3, 3) point sets of equal shape, got {p.shape} and {q.shape}")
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
    rec = np.asarray(reconstruction, float)
    gt = np.asarray(truth, float)
    best, best_sq = None, np.inf
    for cand in ([rec, rec * [1.0, 1.0, -1.0]] if allow_reflection else [rec]):
        aligned = horn_similarity(cand, gt).apply(cand)
        sq = float(np.sum((aligned - gt) ** 2))
        if sq < best_sq:
            best, best_sq = aligned, sq
    return best


def per_point_error(reconstruction, truth) -> np.ndarray:
    """Return each point's 3-D error after alignment (units of ``truth``)."""
    return np.linalg.norm(align_to_truth(reconstruction, truth) - np.asarray(truth, float), axis=1)


def registration_error(reconstruction, truth, allow_reflection: bool = True) -> float:
    """Return e1 (eq. 21): RMS 3-D error after similarity alignment, relative to the truth's RMS size.

    >>> rng = np.random.default_rng(0)
    >>> gt = rng.normal(size=(30, 3))
    >>> registration_error(3.0 * gt * [1, 1, -1] + 7.0, gt) < 1e-12
    True
    """
    gt = np.asarray(truth, float)
    size = np.sqrt(np.mean(np.sum((gt - gt.mean(axis=0)) ** 2, axis=1)))
    aligned = align_to_truth(reconstruction, gt, allow_reflection)
    return float(np.sqrt(np.mean(np.sum((aligned - gt) ** 2, axis=1))) / size)
