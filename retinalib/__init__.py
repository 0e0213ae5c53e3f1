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

import os as _os  # noqa: E402

from retinalib._version import __version__  # noqa: E402,F401


def _numba_cache_dir() -> None:
    """Send numba's compiled-kernel cache to the user's cache folder, not into the installed package.

    Respects an explicit ``NUMBA_CACHE_DIR``; uses ``$XDG_CACHE_HOME/retinalib/numba`` (default
    ``~/.cache/retinalib/numba``) when it can be created, else leaves numba's own choice.
    """
    if _os.environ.get("NUMBA_CACHE_DIR"):
        return
    base = _os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache")
    if not _os.path.isabs(base):  # a relative XDG_CACHE_HOME, or no HOME to expand "~": leave numba's choice
        return
    folder = _os.path.join(base, "retinalib", "numba")
    try:
        _os.makedirs(folder, exist_ok=True)
    except OSError:
        return
    if _os.access(folder, _os.W_OK | _os.X_OK):
        _os.environ["NUMBA_CACHE_DIR"] = folder


_numba_cache_dir()  # before any module imports numba

from retinalib.curvature.affine_route import reconstruct_curvature  # noqa: E402
from retinalib.curvature.focal import FocalPrior, reconstruct_curvature_focal_unknown  # noqa: E402
from retinalib.curvature.perspective.adjustment import Intrinsics  # noqa: E402
from retinalib.curvature.perspective_route import reconstruct_curvature_perspective  # noqa: E402
from retinalib.curvature.request import CurvatureOptions, curvature_from_csv, curvature_from_images  # noqa: E402
from retinalib.curvature.result import CurvatureResult, MetricScale, PerspectiveCurvatureResult  # noqa: E402
from retinalib.errors import InputError, RetinalibError, UpgradeError  # noqa: E402
from retinalib.io.correspondences import CorrespondenceTable, read_correspondences  # noqa: E402

__all__ = ["CorrespondenceTable", "CurvatureOptions", "CurvatureResult", "FocalPrior", "InputError", "Intrinsics",
           "MetricScale", "PerspectiveCurvatureResult", "RetinalibError", "UpgradeError", "__version__",
           "curvature_from_csv", "curvature_from_images", "read_correspondences", "reconstruct_curvature",
           "reconstruct_curvature_focal_unknown", "reconstruct_curvature_perspective"]
