"""Retinal curvature from a fitted sphere (eq. 23)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError


def chord_angle_deg(chord, radius) -> float:
    """Return the curvature angle theta = 2 arcsin(r / 2R) of a chord ``r`` on a sphere of radius R (eq. 23).

    >>> round(chord_angle_deg(np.sqrt(2.0), 1.0), 9)
    90.0
    """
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

    def as_dict(self) -> dict:
        return {"vertical": self.vertical_deg, "horizontal": self.horizontal_deg, "largest_chord": self.largest_deg}


def top_down_frame(points, center, horizontal_hint) -> np.ndarray:
    """Return rows (horizontal, vertical, axis): the top-down view looks from ``center`` to the cap centroid.

    ``horizontal_hint`` is the 3-D direction of image x in camera 0; it is made orthogonal
    to the viewing axis.
    """
    axis = np.asarray(points, float).mean(axis=0) - center
    axis /= np.linalg.norm(axis)
    h = np.asarray(horizontal_hint, float)
    h = h - (h @ axis) * axis
    h /= np.linalg.norm(h)
    return np.stack([h, np.cross(axis, h), axis])


def largest_chord_pair(points) -> tuple[int, int, float]:
    """Return the indices of the two points farthest apart and their distance (over the convex hull)."""
    pts = np.asarray(points, float)
    try:
        cand = ConvexHull(pts).vertices
    except (QhullError, ValueError):
        cand = np.arange(len(pts))
    if len(cand) > 3000:  # bound the pairwise table; hull vertices of a cap are few in practice
        cand = cand[np.linspace(0, len(cand) - 1, 3000).astype(int)]
    diff = pts[cand][:, None, :] - pts[cand][None, :, :]
    sq = np.einsum("ija,ija->ij", diff, diff)
    i, j = np.unravel_index(np.argmax(sq), sq.shape)
    return int(cand[i]), int(cand[j]), float(np.sqrt(sq[i, j]))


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
    pts = np.asarray(points, float)
    frame = top_down_frame(pts, center, horizontal_hint)
    local = (pts - center) @ frame.T
    left, right = int(np.argmin(local[:, 0])), int(np.argmax(local[:, 0]))
    top, bottom = int(np.argmin(local[:, 1])), int(np.argmax(local[:, 1]))
    r1 = float(np.linalg.norm(pts[top] - pts[bottom]))
    r2 = float(np.linalg.norm(pts[left] - pts[right]))
    r_max = largest_chord(pts)
    return Curvature(chord_angle_deg(r1, radius), chord_angle_deg(r2, radius), chord_angle_deg(r_max, radius),
                     r1, r2, r_max, (top, bottom, left, right))
