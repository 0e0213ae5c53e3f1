"""The dense matcher's settings as one frozen object, with the two modes' presets defined once.

``StereoOptions.improved()`` is what a user should run (semi-global aggregation, left-right
check, Gaussian-weighted affine refinement, speckle filter); ``StereoOptions.faithful()`` is
Koch's method as published (NCC + scan-line dynamic programming + uniform affine refinement),
kept for reproduction. Every field is checked when the object is made, so a bad setting is
refused with its name before any image is touched; checks that need the images (a window
larger than the image, a disparity range wider than it) stay in the matcher.

>>> StereoOptions.faithful().window, StereoOptions.improved().window
(7, 5)
>>> StereoOptions(max_disparity=32).mode
'improved'
>>> StereoOptions.faithful(max_disparity=16).replace(refine_window=7).refine_window
7
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from retinalib import validation as check
from retinalib.errors import InputError

MODES = ("faithful", "improved")
#: Improved mode: intensity step (grey levels) that halves SGM's P2 along a path.
P2_EDGE_GREY = 8.0
#: What differs between the modes, and nothing else. Correlation window: the paper's 7 for the
#: scan-line DP; its lower value 5 when SGM's paths supply the support (fattens less: better in
#: every filled metric on Motorcycle and the rendered fundus pair). Refinement weights: uniform
#: as in the paper, or a Gaussian of sd refine_window / 4 (the centre's neighbours decide, so the
#: foreground fattens less at depth edges). Speckle filter: none in the paper; OpenCV SGBM's
#: settings (100 px) in the improved mode it is compared with.
PRESETS = {
    "faithful": {"window": 7, "refine_weighting": "uniform", "speckle_size": 0},
    "improved": {"window": 5, "refine_weighting": "gaussian", "speckle_size": 100},
}


@dataclass(frozen=True)
class StereoOptions:
    """Settings of :func:`retinalib.dense.matching.compute_disparity` (px unless stated).

    Fields left ``None`` take the mode's value from :data:`PRESETS`.

    Disparities are searched in ``[min_disparity, min_disparity + max_disparity)`` (a positive
    ``min_disparity`` suits converging views). ``window`` is the NCC window. ``occlusion_cost``
    is the DP's cost of an occluded pixel (faithful mode). ``p1`` / ``p2`` are SGM's penalties
    for disparity steps of 1 and more along ``directions`` (4 or 8) paths, ``p2`` lowered across
    intensity steps of ``p2_edge_grey`` grey levels (0 keeps it constant); ``lr_tolerance`` is
    the left-right check's allowance and ``fill_textureless`` keeps the paths' winner in flat
    windows (improved mode). ``subpixel`` turns on the parabola and ``refine_iterations``
    Gauss-Newton steps of affine patch matching over a ``refine_window`` window, weighted
    ``"uniform"`` or ``"gaussian"``. ``speckle_size`` / ``speckle_range_px`` remove small blobs
    (0 turns the filter off).
    """

    mode: str = "improved"
    max_disparity: int = 64
    min_disparity: int = 0
    window: int | None = None
    occlusion_cost: float = 0.4
    p1: float = 0.1
    p2: float = 0.4
    directions: int = 8
    p2_edge_grey: float = P2_EDGE_GREY
    lr_tolerance: int = 1
    fill_textureless: bool = True
    subpixel: bool = True
    refine_window: int = 9
    refine_iterations: int = 2
    refine_weighting: str | None = None
    speckle_size: int | None = None
    speckle_range_px: float = 2.0

    def __post_init__(self):
        if self.mode not in MODES:
            raise InputError(f"mode must be 'faithful' or 'improved', got {self.mode!r}")
        for name, value in PRESETS[self.mode].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        checked = {
            "max_disparity": check.positive_int(self.max_disparity, "max_disparity"),
            "min_disparity": check.non_negative_int(self.min_disparity, "min_disparity"),
            "window": check.odd_window(self.window, "correlation window"),
            "occlusion_cost": check.non_negative_float(self.occlusion_cost, "occlusion_cost"),
            "p1": check.non_negative_float(self.p1, "p1"),
            "p2": check.non_negative_float(self.p2, "p2"),
            "p2_edge_grey": check.non_negative_float(self.p2_edge_grey, "p2_edge_grey"),
            "lr_tolerance": check.non_negative_int(self.lr_tolerance, "lr_tolerance"),
            "refine_window": check.odd_window(self.refine_window, "refine_window"),
            "refine_iterations": check.positive_int(self.refine_iterations, "refine_iterations"),
            "speckle_size": check.non_negative_int(self.speckle_size, "speckle_size"),
            "speckle_range_px": check.non_negative_float(self.speckle_range_px, "speckle_range_px"),
        }
        if not check.is_int(self.directions) or self.directions not in (4, 8):
            raise InputError(f"directions must be 4 or 8, got {self.directions!r}")
        if self.refine_weighting not in ("uniform", "gaussian"):
            raise InputError(f"refine weighting must be 'uniform' or 'gaussian', got {self.refine_weighting!r}")
        for name in ("fill_textureless", "subpixel"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{name} must be True or False, got {getattr(self, name)!r}")
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    @classmethod
    def faithful(cls, **changes) -> "StereoOptions":
        """Koch's method: NCC (7 x 7) + scan-line DP + uniform affine refinement, no speckle filter."""
        return cls(mode="faithful", **changes)

    @classmethod
    def improved(cls, **changes) -> "StereoOptions":
        """NCC (5 x 5) + 8-path SGM + left-right check + Gaussian-weighted refinement + speckle filter."""
        return cls(mode="improved", **changes)

    @classmethod
    def preset(cls, mode: str, **changes) -> "StereoOptions":
        """The preset of ``mode`` ('faithful' or 'improved') with ``changes``; ``None`` values are ignored."""
        return cls(mode=mode, **{k: v for k, v in changes.items() if v is not None})

    def replace(self, **changes) -> "StereoOptions":
        """A copy with ``changes`` (checked again).

        A change of ``mode`` takes the new mode's preset for every field still at the old
        mode's preset value and not changed here:

        >>> StereoOptions.improved().replace(mode="faithful").window
        7
        """
        mode = changes.get("mode", self.mode)
        if mode != self.mode and mode in PRESETS:
            for name, value in PRESETS[self.mode].items():
                if name not in changes and getattr(self, name) == value:
                    changes[name] = None
        return dataclasses.replace(self, **changes)

    @property
    def weight_sigma_px(self) -> float | None:
        """Standard deviation of the refinement's Gaussian window weights (None: uniform)."""
        return self.refine_window / 4.0 if self.refine_weighting == "gaussian" else None

    def as_dict(self) -> dict:
        """The settings as plain JSON values (for result files)."""
        return dataclasses.asdict(self)
