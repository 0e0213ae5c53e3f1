"""Choosing a distortion model: the Bayesian information criterion of a fit (table II)."""

from __future__ import annotations

import numpy as np  # noqa: F401  (the doctests use it)

from retinalib.geometry.information import bic


def _model_size(model) -> int:
    from retinalib.geometry.distortion import DISTORTION_MODELS

    return 0 if model is None else len(DISTORTION_MODELS[model])


def model_bic(reprojection_rms_px: float, n_obs: int, model) -> float:
    """Return the BIC of a fit with LDU ``model`` (None: no distortion) from its reprojection RMS.

    ``reprojection_rms_px`` is the RMS over the ``n_obs // 2`` observed points of the 2-D
    residual length, so RSS = RMS^2 n_obs / 2 over the ``n_obs`` coordinates.

    >>> bool(np.isclose(model_bic(0.5, 1200, 5) - model_bic(0.5, 1200, None), 5 * np.log(1200)))
    True
    """
    return bic(reprojection_rms_px**2 * (n_obs // 2), n_obs, _model_size(model))


def select_by_bic(rms_by_model: dict, n_obs: int):
    """Return the model with the lowest BIC given each model's reprojection RMS over ``n_obs`` coordinates."""
    scores = {m: model_bic(rms, n_obs, m) for m, rms in rms_by_model.items()}
    best = min(scores, key=scores.get)
    named = {("none" if m is None else str(m)): val for m, val in scores.items()}
    return best, {"criterion": "BIC of the reprojection residuals", "scores": named, "selected": best}
