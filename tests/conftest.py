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


@pytest.fixture(autouse=True)
def _no_progress_lines(monkeypatch):
    """Progress lines appear for a stage slower than 2 s; on a busy machine they would break the
    tests that count stderr lines, so in-process commands announce nothing (the tests of the
    progress lines themselves set their own delay)."""
    monkeypatch.setenv("RETINALIB_PROGRESS_DELAY_S", "1e6")
