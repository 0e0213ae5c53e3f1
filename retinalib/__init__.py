"""retinalib: retinal curvature by structure from motion, and dense stereo.

The library behind the study notebooks. Stages live in sub-packages:

- :mod:`retinalib.synthetic` -- ETDRS-like synthetic scenes with ground truth
- :mod:`retinalib.sfm` -- distortion models, factorization, bundle adjustment, Euclidean upgrade,
  the calibrated perspective adjustment and its data-driven start
- :mod:`retinalib.surface` -- sphere and ellipsoid fits, curvature
- :mod:`retinalib.reliability` -- the checks behind every result's ``reliable`` and ``warnings``
- :mod:`retinalib.metrics` -- errors against ground truth (Horn alignment, e1)
- :mod:`retinalib.pipeline` -- the end-to-end curvature pipelines used by the CLI

The public API is exported here::

    from retinalib import Intrinsics, MetricScale, reconstruct_curvature_perspective, read_correspondences
"""

__version__ = "0.1.0"

from retinalib.errors import InputError, RetinalibError, UpgradeError  # noqa: E402
from retinalib.io import CorrespondenceTable, read_correspondences  # noqa: E402
from retinalib.pipeline import (CurvatureResult, MetricScale, PerspectiveCurvatureResult,  # noqa: E402
                                reconstruct_curvature, reconstruct_curvature_perspective)
from retinalib.sfm.perspective import Intrinsics  # noqa: E402

__all__ = ["CorrespondenceTable", "CurvatureResult", "InputError", "Intrinsics", "MetricScale",
           "PerspectiveCurvatureResult", "RetinalibError", "UpgradeError", "__version__", "read_correspondences",
           "reconstruct_curvature", "reconstruct_curvature_perspective"]
