"""The synthetic cohort generator: the data contract, published eye distributions, truth, reproducibility,
independence from the scenes the estimators were developed on, and the estimator against its truth."""

import ast
import json
from pathlib import Path

import numpy as np
import pytest

import retinalib.synthetic.cohort as cohort_module
from retinalib.apps.batch import process_set
from retinalib.errors import InputError
from retinalib.io.correspondences import read_correspondences, read_sidecar
from retinalib.synthetic.cohort import CohortConfig, fit_sphere, make_eye, read_truth, write_cohort


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("cohort")
    return root, write_cohort(root, 12, seed=3)


def _files(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_reproducible_from_the_seed_and_each_eye_from_its_index(written, tmp_path):
    root, _ = written
    write_cohort(tmp_path / "again", 12, seed=3)
    assert _files(tmp_path / "again") == _files(root)
    assert make_eye(5, seed=3).rows == make_eye(5, seed=3).rows
    assert make_eye(5, seed=3).rows != make_eye(5, seed=4).rows
    write_cohort(tmp_path / "fewer", 6, seed=3)  # eye 5 does not depend on the cohort's size
    assert (tmp_path / "fewer" / "eye_0005" / "correspondences.csv").read_bytes() == \
        (root / "eye_0005" / "correspondences.csv").read_bytes()


def test_sets_follow_the_data_contract(written):
    _, folders = written
    orders = set()
    for folder in folders:
        table = read_correspondences(folder / "correspondences.csv")
        sidecar = read_sidecar(folder / "correspondences.csv")
        w, h = sidecar["image_size"]
        table.require_inside((w, h))
        assert sorted(table.image_ids) == ["F1A", "F1B", "F2A", "F2B"]
        seen = np.isfinite(table.observations_px[:, :, 0]).sum(axis=0)
        assert seen.min() >= 2 and table.n_points == read_truth(folder)["n_points"]
        extra = json.loads((folder / "correspondences.json").read_text())
        assert set(extra["baseline_images"]) <= set(table.image_ids) and 1.5 < extra["baseline_mm"] < 3.6
        orders.add(tuple(table.image_ids))
    assert len(orders) >= 3  # the field order (order of first appearance) varies


def test_eyes_follow_the_published_distributions():
    eyes = [make_eye(i, seed=1).truth for i in range(300)]
    axial = np.array([e["axial_length_mm"] for e in eyes])
    assert abs(axial.mean() - 23.5) < 0.2 and 0.8 < axial.std() < 1.2  # N(23.5, 1.0), 3 standard errors
    shapes = np.array([e["shape"] for e in eyes])
    assert abs(np.mean(shapes == "sphere") - 0.4) < 0.1
    short, long_ = shapes[(axial < 23.0) & (shapes != "sphere")], shapes[(axial > 25.0) & (shapes != "sphere")]
    assert np.mean(short == "oblate") > 0.8 and np.mean(long_ == "prolate") > 0.6  # emmetropes oblate, myopes less so
    radii = np.array([e["true_radius_mm"] for e in eyes])
    assert 10.0 < radii.min() and radii.max() < 14.5


def test_truth_is_the_chord_angle_on_the_sphere_of_the_true_points():
    eye = next(make_eye(i, seed=2) for i in range(50) if make_eye(i, seed=2).truth["shape"] == "sphere")
    t = eye.truth
    assert t["true_radius_mm"] == pytest.approx(t["axial_length_mm"] / 2, rel=1e-9)
    assert t["true_curvature_deg"] == pytest.approx(np.degrees(2 * np.arcsin(t["largest_chord_mm"] / 2 /
                                                                             t["true_radius_mm"])), rel=1e-12)
    a, b = (np.array(t["camera_centres_mm"][n]) for n in eye.baseline_images)
    assert eye.baseline_mm == pytest.approx(np.linalg.norm(a - b), rel=1e-12)
    centre, radius = fit_sphere(np.random.default_rng(0).normal(size=(50, 3)) * 1e-3 + [[3.0, 0, 0]])
    assert radius < 0.01 and np.allclose(centre, [3, 0, 0], atol=1e-2)


def test_independent_of_the_development_scenes():
    tree = ast.parse(Path(cohort_module.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)} | \
        {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not any(m.startswith(("retinalib.synthetic.scene", "retinalib.synthetic.fundus", "retinalib.curvature",
                                 "retinalib.geometry.distortion", "retinalib.geometry.quadric")) for m in imported if m)


def test_refusals(tmp_path, written):
    root, _ = written
    with pytest.raises(InputError, match="already holds a cohort"):
        write_cohort(root, 2)
    (tmp_path / "f").write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        write_cohort(tmp_path / "f", 2)
    with pytest.raises(InputError, match="sphere_share"):
        CohortConfig(sphere_share=1.5)
    with pytest.raises(InputError, match="n_eyes"):
        write_cohort(tmp_path / "g", 0)


def test_the_estimator_against_the_cohort_truth(written):
    """persp-caba-ldu on 12 eyes: reliable results within 5 degrees of the truth, and their 95 % intervals
    holding it for at least 10 of 12 (150 eyes of seed 2026 measured: bias 0.04 deg, SD 1.2 deg, coverage 99 %)."""
    _, folders = written
    runs = [(process_set(f), read_truth(f)) for f in folders]
    good = [(r, t) for r, t in runs if r["status"] == "ok" and r["reliable"]]
    assert len(good) >= 10
    assert all(abs(r["curvature_deg"] - t["true_curvature_deg"]) < 5.0 for r, t in good)
    assert sum(r["curvature_lo95_deg"] <= t["true_curvature_deg"] <= r["curvature_hi95_deg"] for r, t in good) \
        >= 0.8 * len(good)
    assert all(r["radius"] == pytest.approx(t["true_radius_mm"], rel=0.1) for r, t in good)  # mm: the sidecar's scale


def test_a_second_field_linked_by_few_points_is_placed_by_its_pair(tmp_path, monkeypatch):
    """Eye 94 of seed 2026: each stereo pair shares 26-33 points, but too few points seen three times link the
    fields for PnP; the view is placed from its essential matrix with a placed view and the scale from the
    points it shares (measured: 68.0 deg against the true 66.9 deg)."""
    from retinalib.curvature.perspective import initialization
    from retinalib.io.files import format_rows

    eye = make_eye(94, seed=2026)
    (tmp_path / "correspondences.csv").write_text(format_rows(["point_id", "image_id", "x", "y"], eye.rows))
    (tmp_path / "correspondences.json").write_text(json.dumps(
        {"image_size": list(eye.image_size), "focal_px": eye.focal_px, "baseline_mm": eye.baseline_mm,
         "baseline_images": list(eye.baseline_images)}))
    row = process_set(tmp_path)
    assert row["status"] == "ok" and row["reliable"]
    assert abs(row["curvature_deg"] - eye.truth["true_curvature_deg"]) < 3.0
    monkeypatch.setattr(initialization, "register_by_pair", lambda *args: None)  # PnP alone
    assert "shares only" in process_set(tmp_path)["error"]
