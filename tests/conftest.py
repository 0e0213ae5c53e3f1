"""Shared fixtures: small synthetic scenes with known truth."""

import numpy as np
import pytest

from retinalib.synthetic.scene import SceneConfig, make_scene


@pytest.fixture
def affine_scene():
    return make_scene(SceneConfig(camera_model="affine", arc_deg=60.0, n_points=60), seed=3)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
