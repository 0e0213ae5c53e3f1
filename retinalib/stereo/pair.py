"""One stereo pair to a checked disparity map and a cloud in the left camera's own frame.

The pair pipeline of ``retinalib stereo`` (and of each frame of ``fuse``): rectify with the
rig (when one is given), check that the pair can be matched along rows as (left, right)
(:mod:`retinalib.stereo.reliability`: refused when it cannot), match it densely with its
sigma, and check the map. Points are triangulated in the rectified left camera (eq. 4-5) and
rotated back into the left camera's own frame, ``X_left = R1^T X_rectified`` (rectification
turns each camera about its centre): what is written is in the frame it names.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from retinalib.geometry import CAMERA_AXES
from retinalib.reliability import Finding, Verdict
from retinalib.stereo import reliability as checks
from retinalib.stereo.matching import compute_disparity
from retinalib.stereo.options import StereoOptions


def pair_findings_before(left, right, options: StereoOptions, calibrated: bool, where: str = "the pair") -> list:
    """The checks on the (rectified) images before dense matching: geometry (may refuse) and search range."""
    matches = checks.sparse_pair_matches(left, right)
    found = checks.check_pair_geometry(matches, calibrated, where)
    found.append(checks.check_search_range(matches, options.min_disparity, options.max_disparity, where))
    return [f for f in found if f is not None]


def pair_findings_after(left, disparity, options: StereoOptions, where: str = "the pair") -> list:
    """The checks on the dense disparity map: values piled at the search's ends, left-right consistency."""
    found = [checks.check_range_ends(disparity, options.min_disparity, options.max_disparity, where),
             checks.check_consistency(disparity, checks.textured_mask(left), where)]
    return [f for f in found if f is not None]


@dataclass
class PairDepth(Verdict):
    """A matched pair: rectified images, disparity and its sigma (px, rectified left image), the verdict.

    ``rectification`` and ``rig`` are None for a pair given rectified (no metric geometry).
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    sigma_px: np.ndarray
    options: StereoOptions
    rig: object = None
    rectification: object = None
    findings: list = field(default_factory=list)


    @property
    def length_unit(self) -> str:
        return getattr(self.rig, "length_unit", None) or "the rig's translation unit"

    @property
    def frame(self) -> str:
        return f"left camera ({CAMERA_AXES})"

    def points_left_camera(self) -> np.ndarray:
        """Points (H, W, 3) of each rectified left pixel in the left camera's own frame; NaN where none."""
        from retinalib.stereo.depth import triangulate_rectified

        rect = self.rectification
        pts = triangulate_rectified(self.disparity, rect.focal_px, rect.baseline, (rect.p_left[0, 2], rect.p_left[1, 2]))
        return pts @ np.asarray(rect.r_left, float)  # X_left = R1^T X_rect, row vectors


def match_pair(left, right, options: StereoOptions, rig=None, where: str = "the pair",
               rig_where: str = "the rig") -> PairDepth:
    """Rectify (with ``rig``), check and match one pair; raise :class:`~retinalib.errors.InputError` if it cannot be.

    Without ``rig`` the images must already be rectified (epipolar lines are rows), and a pair
    that is not is refused. The findings (:mod:`retinalib.stereo.reliability`, and an unusual
    rig's :func:`~retinalib.stereo.calibration.rig_geometry_warnings`, named ``rig_where``) say
    whether the map can be trusted.
    """
    rect, found = None, []
    if rig is not None:
        from retinalib.stereo.calibration import rectify, rectify_pair, rig_geometry_warnings

        found = [Finding("rig", w) for w in rig_geometry_warnings(rig, rig_where)]
        rect = rectify(rig)
        left, right = rectify_pair(rect, left, right)
    found += pair_findings_before(left, right, options, rig is not None, where)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        disp, sigma_px = compute_disparity(left, right, options, return_sigma=True)
    for w in caught:
        if issubclass(w.category, RuntimeWarning) and "no valid matches" in str(w.message):
            found.append(Finding("empty map", f"{where}: {w.message}"))
        else:  # pragma: no cover - any other warning is the caller's to see
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    found += pair_findings_after(left, disp, options, where)
    return PairDepth(left, right, disp, sigma_px, options, rig, rect, found)
