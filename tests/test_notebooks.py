"""Notebooks: the text source and the .ipynb agree, and each runs headless in quick mode."""

import json
from pathlib import Path

import jupytext
import pytest

from retinalib.reports import notebook_sources

ROOT = Path(__file__).resolve().parent.parent


def _code_and_markdown(nb):
    return [(c.cell_type, c.source.strip()) for c in nb.cells]


@pytest.mark.parametrize("source", notebook_sources(), ids=lambda p: p.stem)
def test_ipynb_pair_matches_text_source(source):
    pair = source.with_suffix(".ipynb")
    assert pair.exists(), f"{pair.name} missing: run `jupytext --sync {source.name}`"
    stored = jupytext.read(pair)
    assert _code_and_markdown(stored) == _code_and_markdown(jupytext.read(source)), \
        f"{pair.name} drifted from {source.name}: run `jupytext --sync {source.name}`"
    assert all(not c.get("outputs") for c in stored.cells if c.cell_type == "code"), "outputs must not be committed"


@pytest.fixture
def reports_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("RETINALIB_REPORTS", str(tmp_path / "reports"))
    return tmp_path / "reports"


def test_notebook_01_quick_run_outputs(reports_tmp, tmp_path):
    source = ROOT / "notebooks" / "01_synthetic_sphere.py"
    nb = jupytext.read(source)
    out_dir = tmp_path / "set"
    # run through the same driver as the main job, with the output folder redirected
    import papermill

    papermill.execute_notebook(nb, str(tmp_path / "01.ipynb"), parameters={"QUICK": True, "OUT_DIR": str(out_dir)},
                               kernel_name="retinalib", cwd=str(source.parent), progress_bar=False)
    figs = reports_tmp / "figures" / "01_synthetic_sphere"
    tables = reports_tmp / "tables" / "01_synthetic_sphere"
    for name in ("scene_3d.png", "synthetic_images.png", "synthetic_images.csv"):
        assert (figs / name).stat().st_size > 1000
    validity = json.loads((tables / "affine_validity.json").read_text())
    paper = [r["delta_over_dz"] for r in validity if r["set"].startswith("90")]
    real = [r["delta_over_dz"] for r in validity if r["set"].startswith("40")]
    assert min(paper) > max(real)  # the 90-degree cap is far deeper than an ETDRS field
    assert 0.03 < min(real) < 0.12
    sv = json.loads((tables / "w_singular_values.json").read_text())
    assert sv[2]["sigma4_over_sigma3"] < 1e-9 < sv[1]["sigma4_over_sigma3"]
    manifest = json.loads((out_dir / "manifest.json").read_text())
    assert manifest["config"]["arc_deg"] == 90.0 and manifest["seed"] == 0
