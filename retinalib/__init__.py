"""retinalib: retinal curvature by affine structure from motion, and dense stereo.

The library behind the study notebooks. Stages live in sub-packages:

- :mod:`retinalib.synthetic` -- ETDRS-like synthetic scenes with ground truth
- :mod:`retinalib.sfm` -- distortion models, factorization, bundle adjustment, Euclidean upgrade
- :mod:`retinalib.surface` -- sphere and ellipsoid fits, curvature
- :mod:`retinalib.metrics` -- errors against ground truth (Horn alignment, e1)
- :mod:`retinalib.pipeline` -- the end-to-end curvature pipeline used by the CLI
"""

__version__ = "0.1.0"

from retinalib.errors import InputError, RetinalibError, UpgradeError  # noqa: E402

__all__ = ["InputError", "RetinalibError", "UpgradeError", "__version__"]
