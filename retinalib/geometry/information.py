"""The Bayesian information criterion of a least-squares fit, shared by every model choice (distortion, shape)."""

from __future__ import annotations

import numpy as np


def bic(rss: float, n_obs: int, n_params: int) -> float:
    """Return ``N ln(RSS / N) + p ln N`` of a least-squares fit (lower is better).

    Parameters every compared model shares may be left out of ``n_params``: they cancel.

    >>> bic(100.0, 1000, 1) < bic(100.0, 1000, 3)
    True
    """
    # exact data leave no residual: floor the RSS so that the logarithm stays finite
    return float(n_obs * np.log(max(rss, 1e-30 * n_obs) / n_obs) + n_params * np.log(n_obs))
