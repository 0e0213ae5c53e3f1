"""Observations as every curvature route takes them: (views, points, 2) pixels, NaN where a point is not seen."""

from __future__ import annotations

import numpy as np

from retinalib.errors import InputError

MIN_VIEW_POINTS = 6


def validate_tracks(observations_px, names=None, complete: bool = False, image_size=None) -> np.ndarray:
    """Return observations (v, n, 2) after checks; NaN marks a point not seen in a view.

    Each point must be seen in at least two views and each view must see at least six
    points; with ``complete`` (the affine methods) every point in every view. Two views
    with identical coordinates for every common point are refused (the same image twice).
    With ``image_size`` every observation must lie inside the image.
    """
    obs = np.asarray(observations_px, float)
    if obs.ndim != 3 or obs.shape[2] != 2:
        raise InputError(f"observations: expected an array (views, points, 2), got shape {obs.shape}")
    v, n, _ = obs.shape
    names = [str(i) for i in range(v)] if names is None else [str(x) for x in names]
    if v < 2 or n < 6:
        raise InputError(f"observations: need at least 2 views and 6 points, got {v} x {n}")
    finite = np.isfinite(obs)
    half = finite[..., 0] != finite[..., 1]
    if half.any() or np.isinf(obs).any():
        i, j = np.argwhere(half | np.isinf(obs).any(axis=2))[0]
        raise InputError(f"observations: image {names[i]}, point {j}: coordinates must both be finite numbers "
                         "(or both NaN for a point not seen)")
    visible = finite[..., 0]
    if complete and not visible.all():
        i, j = np.argwhere(~visible)[0]
        raise InputError(f"point {j} is missing from image {names[i]} ({int((~visible).sum())} missing "
                         "observations): the affine methods need every point in every image; the persp methods "
                         "accept incomplete tracks")
    seen = visible.sum(axis=0)
    if (seen < 2).any():
        j = int(np.flatnonzero(seen < 2)[0])
        raise InputError(f"point {j} is seen in {int(seen[j])} image(s); every point must be seen in at least 2")
    per_view = visible.sum(axis=1)
    if (per_view < MIN_VIEW_POINTS).any():
        i = int(np.flatnonzero(per_view < MIN_VIEW_POINTS)[0])
        raise InputError(f"image {names[i]} sees {int(per_view[i])} points; at least {MIN_VIEW_POINTS} are needed")
    if image_size is not None:
        w, h = image_size
        x, y = obs[..., 0], obs[..., 1]
        with np.errstate(invalid="ignore"):
            outside = visible & ((x < -0.5) | (x > w - 0.5) | (y < -0.5) | (y > h - 0.5))
        if outside.any():
            i, j = np.argwhere(outside)[0]
            raise InputError(f"image {names[i]}, point {j}: ({obs[i, j, 0]:.6g}, {obs[i, j, 1]:.6g}) lies outside the "
                             f"{w} x {h} image ({int(outside.sum())} such observations)")
    for a in range(v):
        for b in range(a + 1, v):
            common = visible[a] & visible[b]
            if common.sum() >= MIN_VIEW_POINTS and np.array_equal(obs[a, common], obs[b, common]):
                raise InputError(f"images {names[a]} and {names[b]} have identical coordinates for all "
                                 f"{int(common.sum())} common points: the same image given twice?")
    return obs
