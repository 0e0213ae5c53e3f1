"""Shared fixtures: small synthetic scenes with known truth."""

import numpy as np
import pytest

from retinalib.synthetic.scene import SceneConfig, make_scene


#: The longest test files (seconds in scripts/test.sh on 2 cores, 2026-12-24: 287, 112, 94, 89, 71, 71, 51, 47, 47),
#: run first: each file runs on one worker (--dist loadfile), and one of them started last ran on alone while the
#: other worker stood idle. scripts/test.sh turns off xdist's own order (most tests first) for this one.
LONGEST_FIRST = ("test_notebooks.py", "test_strong_distortion.py", "test_conicoid.py", "test_cli_hostile.py",
                 "test_imaging.py", "test_independent_eye.py", "test_eye_optics_bias.py",
                 "test_independent_sequence.py", "test_readme_outputs.py")


def pytest_collection_modifyitems(config, items):
    """Put the files of :data:`LONGEST_FIRST` first, in that order; the order within a file is kept."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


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
