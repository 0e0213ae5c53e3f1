"""retinalib: retinal curvature by structure from motion, and dense stereo.

The library behind the study notebooks, in layers whose imports run one way (docs/design.md):

- :mod:`retinalib.curvature` -- system 1: imaging, the affine and perspective routes, roles, chords,
  reliability, the result contract and the request the commands and the batch make
- :mod:`retinalib.dense` -- system 2: calibration, rectification, matching, sub-pixel refinement,
  depth with covariance, one checked pair, and :mod:`retinalib.dense.sequence`
- :mod:`retinalib.geometry` -- rotations, poses between named frames, the stereo rig, lens models,
  sphere and ellipsoid fits
- :mod:`retinalib.io` -- the correspondence contract, atomic output sets, PLY, PFM, images
- :mod:`retinalib.synthetic` -- simulators with ground truth; :mod:`retinalib.evaluation` -- metrics,
  studies, reproduction; :mod:`retinalib.viz` -- figures; :mod:`retinalib.apps` -- batch, reports;
  :mod:`retinalib.cli` -- the ``retinalib`` command

The public API is exported here::

    from retinalib import Intrinsics, MetricScale, reconstruct_curvature_perspective, read_correspondences
"""

import lazy_loader as _lazy

from retinalib._version import __version__  # noqa: F401

# The public API, imported on first use: ``import retinalib`` (and the command's start) stays cheap
# and sets nothing in the process; ``from retinalib import Intrinsics`` loads what it names.
_SUBPACKAGES = ["apps", "cli", "curvature", "dense", "errors", "evaluation", "findings", "geometry", "io", "synthetic",
                "validation", "viz"]
__getattr__, _lazy_dir, _names = _lazy.attach(__name__, submodules=_SUBPACKAGES, submod_attrs={
    "curvature.affine_route": ["reconstruct_curvature"],
    "curvature.focal": ["FocalPrior", "reconstruct_curvature_focal_unknown"],
    "curvature.perspective.adjustment": ["Intrinsics"],
    "curvature.perspective_route": ["reconstruct_curvature_perspective"],
    "curvature.request": ["CurvatureOptions", "curvature_from_csv", "curvature_from_images"],
    "curvature.result": ["CurvatureResult", "MetricScale", "PerspectiveCurvatureResult"],
    "errors": ["InputError", "RetinalibError", "UpgradeError"],
    "io.correspondences": ["CorrespondenceTable", "read_correspondences"],
})
__all__ = sorted({*_names, "__version__"} - set(_SUBPACKAGES))  # the API, not the layers (``import *`` stays light)


def __dir__():
    return sorted({*_lazy_dir(), "__version__"})
