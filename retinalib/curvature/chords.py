"""Retinal curvature from a fitted sphere (eq. 23)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinalib import validation as check
from retinalib.errors import InputError


def chord_angle_deg(chord, radius) -> float:
    """Return the curvature angle theta = 2 arcsin(r / 2R) of a chord ``r`` on a sphere of radius R (eq. 23).

    >>> round(chord_angle_deg(np.sqrt(2.0), 1.0), 9)
    90.0
    """
    chord = check.non_negative_float(chord, "chord")
    radius = check.positive_float(radius, "radius")
    return float(np.degrees(2.0 * np.arcsin(np.clip(chord / (2.0 * radius), 0.0, 1.0))))


@dataclass(frozen=True)
class Curvature:
    """Vertical, horizontal and largest-chord curvature (degrees) and the chords behind them."""

    vertical_deg: float
    horizontal_deg: float
    largest_deg: float
    vertical_chord: float
    horizontal_chord: float
    largest_chord: float
    extreme_indices: tuple[int, int, int, int]  # top, bottom, left, right
    largest_indices: tuple[int, int] = (-1, -1)  # the two points of the largest chord

    def as_dict(self) -> dict:
        return {"vertical": self.vertical_deg, "horizontal": self.horizontal_deg, "largest_chord": self.largest_deg}


def top_down_frame(points, center, horizontal_hint) -> np.ndarray:
    """Return rows (horizontal, vertical, axis): the top-down view looks from ``center`` to the cap centroid.

    ``horizontal_hint`` is the 3-D direction of image x in camera 0; it is made orthogonal
    to the viewing axis.
    """
    pts = _check_points(points, 1)
    center = check.finite_array(center, "center", shape=(3,))
    h = check.finite_array(horizontal_hint, "horizontal_hint", shape=(3,))
    axis = pts.mean(axis=0) - center
    length = np.linalg.norm(axis)
    if not length > 0:
        raise InputError("center coincides with the centroid of the points: the top-down view has no direction")
    axis /= length
    h_perp = h - (h @ axis) * axis
    h_norm = np.linalg.norm(h_perp)
    if not h_norm > 1e-9 * np.linalg.norm(h):
        raise InputError(f"horizontal_hint {h.tolist()} is zero or parallel to the viewing axis "
                         "(from center to the points' centroid)")
    h = h_perp
    h /= h_norm
    return np.stack([h, np.cross(axis, h), axis])


def _check_points(points, minimum: int) -> np.ndarray:
    return check.finite_array(points, "points", shape=(None, 3), min_shape=(minimum, None))


def largest_chord_pair(points) -> tuple[int, int, float]:
    """Return the indices of the two points farthest apart and their distance (exact).

    A lower bound D on the diameter comes from a few farthest-point sweeps; a point at
    distance r_i from the centroid can only end a chord of length >= D if
    r_i + max(r) >= D, which leaves the outer rim of a cap. Those candidates are then
    compared pairwise (in blocks, so memory stays bounded).

    >>> pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 3, 0], [0.5, 0.5, 0.1]])
    >>> largest_chord_pair(pts)
    (1, 2, 3.1622776601683795)
    """
    pts = _check_points(points, 2)
    r = np.linalg.norm(pts - pts.mean(axis=0), axis=1)
    best_d, best = -1.0, (0, 0)
    i = int(np.argmax(r))
    for _ in range(4):  # farthest-point sweeps: a near-exact lower bound
        d = np.linalg.norm(pts - pts[i], axis=1)
        j = int(np.argmax(d))
        if d[j] > best_d:
            best_d, best = float(d[j]), (min(i, j), max(i, j))
        i = j
    cand = np.flatnonzero(r + r.max() >= best_d * (1.0 - 1e-12))
    block = max(1, int(4e6 // max(len(cand), 1)))
    for start in range(0, len(cand), block):
        rows = cand[start:start + block]
        diff = pts[rows][:, None, :] - pts[cand][None, :, :]
        sq = np.einsum("ija,ija->ij", diff, diff)
        k, m = np.unravel_index(np.argmax(sq), sq.shape)
        if np.sqrt(sq[k, m]) > best_d:
            a, b = int(rows[k]), int(cand[m])
            best_d, best = float(np.sqrt(sq[k, m])), (min(a, b), max(a, b))
    return best[0], best[1], best_d


def largest_chord(points) -> float:
    """Return the largest distance between two points."""
    return largest_chord_pair(points)[2]


def curvature(points, center, radius, horizontal_hint=(1.0, 0.0, 0.0)) -> Curvature:
    """Return the curvature of eq. 23 from the four farthest points of the top-down view.

    The top-most and bottom-most points give the vertical chord r1, the left-most and
    right-most the horizontal chord r2 (3-D distances); each gives 2 arcsin(r / 2R).

    >>> from retinalib.synthetic.scene import sample_cap
    >>> pts = sample_cap(2000, 12.0, 60.0, np.random.default_rng(0))
    >>> c = curvature(pts, np.zeros(3), 12.0)
    >>> 58 < c.vertical_deg <= 60 and 58 < c.horizontal_deg <= 60 and 59.5 < c.largest_deg <= 60
    True
    """
    pts = _check_points(points, 3)
    center = check.finite_array(center, "center", shape=(3,))
    radius = check.positive_float(radius, "radius")
    frame = top_down_frame(pts, center, horizontal_hint)
    local = (pts - center) @ frame.T
    left, right = int(np.argmin(local[:, 0])), int(np.argmax(local[:, 0]))
    top, bottom = int(np.argmin(local[:, 1])), int(np.argmax(local[:, 1]))
    r1 = float(np.linalg.norm(pts[top] - pts[bottom]))
    r2 = float(np.linalg.norm(pts[left] - pts[right]))
    a, b, r_max = largest_chord_pair(pts)
    return Curvature(chord_angle_deg(r1, radius), chord_angle_deg(r2, radius), chord_angle_deg(r_max, radius),
                     r1, r2, r_max, (top, bottom, left, right), (a, b))
