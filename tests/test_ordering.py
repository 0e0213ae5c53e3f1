"""The paper's orderings of e1 (fig. 7) over >= 10 seeds and noise 0.5-2 px, and where they stand.

Measured numbers and the explanation (bas-relief ambiguity, perspective) are in the
closing note of the core issue and in notebook 02.
"""

import json

import numpy as np
import pytest

from retinalib.evaluation.studies import summarise, sweep
from retinalib.geometry.distortion import PAPER_DISTORTION_K
from retinalib.synthetic.scene import SceneConfig

METHODS = (("ABA", "aba", None), ("CABA", "caba", None), ("CABA-LDU(2)", "caba-ldu", 2))
NOISE = (0.5, 1.0, 2.0)
SEEDS = range(10)


def _pooled(rows, method, key="e1"):
    return float(np.nanmean([r[key] for r in rows if r["method"] == method]))


@pytest.fixture(scope="module")
def perspective_distorted_rows():
    base = SceneConfig(arc_deg=40.0, distortion_k=PAPER_DISTORTION_K)
    return sweep(base, NOISE, SEEDS, METHODS)


def test_affine_cameras_caba_beats_aba():
    """Where the affine model holds, the ellipsoid prior removes noise that ABA cannot."""
    rows = sweep(SceneConfig(arc_deg=90.0, camera_model="affine"), NOISE, SEEDS, METHODS)
    means = summarise(rows)
    for noise in NOISE:
        assert means[("CABA", noise)] < 0.8 * means[("ABA", noise)]


def test_perspective_with_distortion_caba_and_aba_both_fail(perspective_distorted_rows):
    """Where the paper's fig. 7b ordering stands on perspective views: undetermined.

    Both methods fail (mean e1 ~0.45: the affine model misfits, sigma4/sigma3 ~ 0.97, and the
    Quan upgrade collapses in ~40 % of trials), and which of the two is lower flips with
    solver details (measured: ABA 0.449 / CABA 0.464 and, after a numerically equivalent
    change, ABA 0.449 / CABA 0.435). The test pins that state, not an ordering.
    """
    aba = _pooled(perspective_distorted_rows, "ABA")
    caba = _pooled(perspective_distorted_rows, "CABA")
    assert aba > 0.2 and caba > 0.2
    assert abs(caba - aba) < 0.25 * aba


def test_perspective_upgrade_collapse_is_what_sinks_aba_and_caba(perspective_distorted_rows):
    """The mechanism behind the disagreement: ABA/CABA upgrades often collapse, LDU's rarely."""
    aba = _pooled(perspective_distorted_rows, "ABA", "upgrade_failed")
    ldu = _pooled(perspective_distorted_rows, "CABA-LDU(2)", "upgrade_failed")
    assert aba >= 0.2
    assert ldu < 0.5 * aba


def test_perspective_with_distortion_ldu_beats_caba_and_aba(perspective_distorted_rows):
    ldu = _pooled(perspective_distorted_rows, "CABA-LDU(2)")
    assert ldu <= _pooled(perspective_distorted_rows, "CABA")
    assert ldu <= _pooled(perspective_distorted_rows, "ABA")
    # and its curvature is far closer to the truth, though not within a degree
    assert _pooled(perspective_distorted_rows, "CABA-LDU(2)", "curvature_error_deg") < 0.5 * _pooled(
        perspective_distorted_rows, "CABA", "curvature_error_deg")


def test_same_seed_gives_identical_rows():
    base = SceneConfig(arc_deg=40.0, distortion_k=PAPER_DISTORTION_K, n_points=60)
    timing = {"runtime_s", "bundle_runtime_s"}
    a, b = (json.dumps([{k: v for k, v in r.items() if k not in timing} for r in sweep(base, (1.0,), (3, 4), METHODS)])
            for _ in range(2))  # json: NaN compares equal to NaN
    assert a == b
