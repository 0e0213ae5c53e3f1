"""Notebooks: text source and .ipynb agree, each runs headless in quick mode, key numbers hold."""

import json
from pathlib import Path

import jupytext
import pytest

from retinalib.apps.reports import notebook_sources

pytestmark = pytest.mark.slow  # every notebook run in QUICK mode in a fresh clone (about 4 min): left out by -m "not slow"

ROOT = Path(__file__).resolve().parent.parent


def _cells(nb):
    return [(c.cell_type, c.source.strip()) for c in nb.cells]


@pytest.mark.parametrize("source", notebook_sources(), ids=lambda p: p.stem)
def test_ipynb_pair_matches_text_source(source):
    pair = source.with_suffix(".ipynb")
    assert pair.exists(), f"{pair.name} missing: run `jupytext --sync {source.name}`"
    stored = jupytext.read(pair)
    assert _cells(stored) == _cells(jupytext.read(source)), \
        f"{pair.name} drifted from {source.name}: run `jupytext --sync {source.name}`"
    assert all(not c.get("outputs") for c in stored.cells if c.cell_type == "code"), "outputs must not be committed"


@pytest.mark.parametrize("source", notebook_sources(), ids=lambda p: p.stem)
def test_parameters_cell_holds_literals_only(source):
    import ast

    nb = jupytext.read(source)
    cells = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(cells) == 1, "exactly one cell tagged 'parameters'"
    for node in ast.parse(cells[0].source).body:
        assert isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant), ast.unparse(node)
    assert "QUICK" in cells[0].source


def _copy_of_the_repository(target: Path) -> Path:
    """Copy what a clone of the working tree holds (tracked + untracked, not ignored files) to ``target``.

    The copy has no ``../shared`` beside it and no ignored build products, as a user's fresh clone.
    """
    import shutil
    import subprocess

    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                            capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, listed):
        source = ROOT / name
        if source.is_file():  # deleted-but-tracked files are listed too
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target / name)
    return target


def _clone_cache_folders(clone: Path) -> list[tuple[Path, Path]]:
    """(working tree's, copy's) numba cache folder of each source folder of the package.

    numba keys its cache on each source folder's absolute path (``UserProvidedCacheLocator``), so a copy
    elsewhere compiled every kernel again, in each notebook's kernel: 100 s of CPU of the test's 250 s, which
    say nothing about the notebooks. None without numba's locator or a NUMBA_CACHE_DIR.
    """
    import os

    try:
        from numba.core.caching import UserProvidedCacheLocator
    except ImportError:  # another numba: the copy compiles
        return []
    cache = os.environ.get("NUMBA_CACHE_DIR")
    if not cache:
        return []
    subpath = UserProvidedCacheLocator.get_suitable_cache_subpath
    folders = {source.parent for source in (ROOT / "retinalib").rglob("*.py")}
    return [(Path(cache) / subpath(str(f / "x.py")), Path(cache) / subpath(str(clone / f.relative_to(ROOT) / "x.py")))
            for f in sorted(folders)]


def _share_compiled_kernels(pairs: list[tuple[Path, Path]]) -> None:
    """Copy the working tree's compiled kernels to the copy's cache folders. numba loads a kernel only where its
    source file's content matches (it stamps each file by a hash of it), so nothing stale is shared; a folder that
    cannot be copied whole (the other test worker may be writing it) is left out, and compiled as before."""
    import shutil

    for ours, theirs in pairs:
        if ours.is_dir() and not theirs.exists():
            try:
                shutil.copytree(ours, theirs)
            except (shutil.Error, OSError):
                shutil.rmtree(theirs, ignore_errors=True)


@pytest.fixture(scope="module")
def quick_reports(tmp_path_factory):
    """Run the main job in quick mode in a fresh copy of the repository (no ../shared), into a temporary folder."""
    import os
    import shutil
    import subprocess
    import sys

    clone = _copy_of_the_repository(tmp_path_factory.mktemp("clone") / "retinalib")
    assert not (clone.parent / "shared").exists()
    reports = tmp_path_factory.mktemp("reports")
    env = {**os.environ, "PYTHONPATH": str(clone)}  # the notebooks' kernels import the copy's retinalib
    env.pop("RETINALIB_REPORTS", None)
    caches = _clone_cache_folders(clone)
    try:
        _share_compiled_kernels(caches)
        proc = subprocess.run([sys.executable, "-m", "retinalib.apps.reports", "--quick", "--no-benchmarks", "--out",
                               str(reports)], cwd=clone, env=env, capture_output=True, text=True, timeout=1800)
    finally:
        for _, theirs in caches:  # the copy is temporary: so are its cache folders, shared or compiled
            shutil.rmtree(theirs, ignore_errors=True)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert (reports / "executed").is_dir()
    return reports


def test_quick_run_in_a_fresh_clone_regenerates_every_indexed_figure(quick_reports):
    """Every figure and table the committed reports/index.md lists is made again, from the repository alone."""
    import re

    committed = (ROOT / "reports" / "index.md").read_text()
    listed = re.findall(r"\]\(((?:figures|tables)/[^)]+)\)", committed)
    assert any("rig_fig3.png" in name for name in listed), "the rig figure must be part of the main job"
    missing = [name for name in listed if not (quick_reports / name).is_file()]
    assert not missing, f"not regenerated from a fresh clone: {missing}"


def _table(reports, notebook, name):
    return json.loads((reports / "tables" / notebook / f"{name}.json").read_text())


def test_notebook_01_outputs(quick_reports):
    figs = quick_reports / "figures" / "01_synthetic_sphere"
    for name in ("scene_3d.png", "synthetic_images.png", "synthetic_images.csv"):
        assert (figs / name).stat().st_size > 1000
    validity = _table(quick_reports, "01_synthetic_sphere", "affine_validity")
    paper = [r["delta_over_dz"] for r in validity if r["set"].startswith("90")]
    real = [r["delta_over_dz"] for r in validity if r["set"].startswith("40")]
    assert min(paper) > max(real)  # the 90-degree cap is far deeper than an ETDRS field
    assert 0.03 < min(real) < 0.12
    # measured as the paper does (one field, against the plane at the points' mean depth) the nodal-point
    # geometry is inside the paper's 3-6 % (measured: 3.3-5.7 % for the 40-degree cap, 5.5-6.5 % for 90)
    field = [r["delta_over_dz_one_field"] for r in validity]
    assert 0.03 < min(field) and max(field) < 0.07
    sv = _table(quick_reports, "01_synthetic_sphere", "w_singular_values")
    assert sv[2]["sigma4_over_sigma3"] < 1e-9 < sv[1]["sigma4_over_sigma3"]
    manifest = json.loads((quick_reports / "set" / "manifest.json").read_text())
    assert manifest["config"]["arc_deg"] == 90.0 and manifest["seed"] == 0


def test_notebook_02_quick_sweep_orderings(quick_reports):
    nb = "02_aba_caba_cabaldu"
    for name in ("fig6_surfaces", "fig7_affine_90", "fig7_distant_90", "fig7_perspective_90", "fig7_perspective_40",
                 "fig8_per_point"):
        assert (quick_reports / "figures" / nb / f"{name}.png").stat().st_size > 1000
    summary = _table(quick_reports, nb, "e1_summary")

    def e1(family, distorted, method):
        return next(r["mean_e1"] for r in summary if r["family"] == family and r["distortion"] == distorted
                    and r["method"] == method)

    for distorted in (False, True):  # where the affine model holds, the prior helps
        assert e1("affine_90", distorted, "CABA") < e1("affine_90", distorted, "ABA")
        assert e1("affine_90", distorted, "CABA") < 0.05
    # on the ETDRS-sized perspective cap only the distortion update gives a usable shape
    assert e1("perspective_40", True, "CABA-LDU(2)") < e1("perspective_40", True, "CABA")
    # in the paper's own regime (distant camera, delta/Dz ~4 %) no method collapses: e1 stays small
    # (measured in quick mode: 0.034-0.050 for every method, with and without distortion)
    for distorted in (False, True):
        for method in ("ABA", "CABA", "CABA-LDU(5)", "CABA-LDU(2)"):
            assert e1("distant_90", distorted, method) < 0.1
    # with the prior's weight swept, CABA gets below ABA in the paper's regime (measured in quick mode:
    # best CABA 0.031 / 0.037 against ABA 0.034 / 0.050 at 1 / 2 px; at rho = 1 it is above at 1 px)
    rho = _table(quick_reports, nb, "rho_sweep")
    for noise in (1.0, 2.0):
        sel = [r for r in rho if r["family"] == "distant_90" and r["noise_px"] == noise]
        assert len(sel) >= 5 and min(r["mean_e1_caba"] for r in sel) <= sel[0]["mean_e1_aba"]
    noise_only = {r["family"]: r for r in _table(quick_reports, nb, "noise_only_k")}
    assert set(noise_only) == {"affine_90", "distant_90", "perspective_90", "perspective_40"}
    runtimes = json.loads((quick_reports / "benchmarks" / nb / "runtimes.json").read_text())
    assert {r["method"] for r in runtimes} == {"ABA", "CABA", "CABA-LDU(2)"}
    assert all(r["bundle_adjustment_s"] < r["paper_matlab_s"] for r in runtimes)


def test_notebook_03_model_selection(quick_reports):
    nb = "03_distortion_model_selection"
    selection = _table(quick_reports, nb, "selection")
    assert len(selection) == 5
    # BIC (our addition) identifies the true model at least as often as e2 (the paper's criterion)
    assert sum(s["bic_right"] for s in selection) >= max(4, sum(s["e2_right"] for s in selection))
    e2 = {r["set"]: r for r in _table(quick_reports, nb, "table2_e2")}
    assert e2["low-order radial"]["LDU(2)"] < 0.1 * e2["low-order radial"]["CABA"]


def test_reproduction_table_and_index(quick_reports):
    text = (quick_reports / "tables" / "reproduction.md").read_text()
    assert "| claim | paper | ours | ordering | accuracy | note |" in text
    assert text.count("\n| ") >= 10 and "disagree" in text and "agree" in text
    index = (quick_reports / "index.md").read_text()
    assert "fig7_perspective_40.png" in index and "reproduction.md" in index


def test_notebook_03b_perspective_beats_affine(quick_reports):
    nb = "03b_affine_vs_perspective"
    rows = _table(quick_reports, nb, "error_vs_noise")

    def mean(method):
        return sum(r["curvature_error_deg"] for r in rows if r["method"] == method) / sum(
            r["method"] == method for r in rows)

    best = mean("persp-caba-ldu(auto)")
    assert all(best < mean(m) for m in ("ABA", "CABA", "CABA-LDU(2)", "persp"))
    coverage = _table(quick_reports, nb, "coverage")
    assert len(coverage) >= 20
    assert sum(abs(r["z"]) < 1.96 for r in coverage) / len(coverage) >= 0.8
    assert (quick_reports / "figures" / nb / "conditioning.png").stat().st_size > 1000


def test_notebook_05_stereo(quick_reports):
    nb = "05_dense_stereo"
    metrics = {r["method"]: r for r in _table(quick_reports, nb, "motorcycle_metrics")}
    assert {"OpenCV SGBM", "OpenCV BM", "faithful (+ affine matching)"} <= set(metrics)
    assert metrics["faithful (+ affine matching)"]["bad_0.5_filled"] < metrics["NCC + DP (integer)"]["bad_0.5_filled"]
    planes = _table(quick_reports, nb, "subpixel_accuracy")
    assert all(r["rms_affine_9_px"] <= 0.1 for r in planes)
    rig = json.loads((quick_reports / "tables" / nb / "rig_calibration.json").read_text())  # the rendered rig
    assert rig[0]["rectified_vertical_disparity_rms_px"] < 0.3


def test_notebook_04_real_set_curvature(quick_reports):
    nb = "04_real_set_curvature"
    rows = _table(quick_reports, nb, "table3")
    assert len(rows) >= 2
    for r in rows:
        assert r["n_correspondences"] >= 30
        # measured: persp-caba-ldu 2.4-2.8 deg below the truth from image correspondences
        assert abs(r["persp_vertical_deg"] - r["true_vertical_deg"]) < 4.0
        assert abs(r["persp_fovea_disc_deg"] - r["true_fovea_disc_deg"]) < 3.0
        # a collapsed affine upgrade is named, never a curvature of 0.0
        assert r["affine_vertical_deg"] == "collapsed" or r["affine_vertical_deg"] > 1.0
    acc = _table(quick_reports, nb, "correspondence_accuracy")
    assert all(a["median_error_px"] <= 1.0 for a in acc)
    selection = _table(quick_reports, nb, "table2_eyes_selection")
    assert {s["method"] for s in selection} == {"affine", "perspective"} and len(selection) == 2 * len(rows)
    e2 = _table(quick_reports, nb, "table2_eyes_e2")
    models = ["CABA", "LDU(1)", "LDU(2)", "LDU(3)", "LDU(4)", "LDU(5)"]
    assert all(all(m in r for m in models) for r in e2)
    assert all(isinstance(r[m], float) and r[m] < 1e-3 for r in e2 if r["route"] == "perspective" for m in models)
    for name in ("fig9_sphere", "fig9_grid"):
        assert (quick_reports / "figures" / nb / f"{name}.png").stat().st_size > 1000


def test_notebook_05_fundus_pair(quick_reports):
    rows = {r["mode"]: r for r in _table(quick_reports, "05_dense_stereo", "fundus_stereo")}
    # measured: faithful density 0.33, mean error 0.52 px where a disparity is given; improved 0.63, 0.31 px
    assert 0.1 < rows["faithful"]["density"] and rows["faithful"]["avgerr_as_bad"] < 2.0
    assert rows["improved"]["avgerr_as_bad"] < 1.0
    for r in rows.values():  # no disparity where the right view sees nothing (measured: it sees 0.69)
        assert r["density"] <= r["visible_in_right_view"] + 0.02


def test_notebook_06_sequence_fusion(quick_reports):
    nb = "06_sequence_fusion"
    rows = _table(quick_reports, nb, "fig5_depth_error")
    known = [r for r in rows if r["poses"] == "known"]
    tracked = [r for r in rows if r["poses"] == "estimated"]
    assert len(known) == len(tracked) >= 4
    # fusing more views lowers the error and the stated sigma (quick: 320 px, 4 frames)
    assert all(b["mean_error_mm"] < a["mean_error_mm"] for a, b in zip(known, known[1:], strict=False))
    assert known[-1]["rms_stated_sigma_mm"] < known[0]["rms_stated_sigma_mm"]
    # the stated sigma is honest (measured, quick: 0.94 of the vertices within 2 sigma after each view)
    assert all(0.85 <= r["within_2_sigma"] <= 0.99 for r in known + tracked)
    # why fusion gains little: one vertex's errors repeat between frames (measured: correlation 0.61 adjacent)
    correlation = _table(quick_reports, nb, "error_correlation")
    assert correlation[0]["frames_apart"] == 1 and correlation[0]["correlation"] > 0.3
    assert tracked[-1]["mean_error_mm"] < 1.2 * known[-1]["mean_error_mm"]  # tracking costs little over 4 frames
    track = _table(quick_reports, nb, "tracking")
    assert all(t["rotation_error_deg"] < 0.1 and t["translation_error_mm"] < 2.0 for t in track)
    surfaces = {r["face"]: r for r in _table(quick_reports, nb, "surfaces")}
    # measured (320 px, stereo depth): the front wall and the roof stay one segment each
    assert surfaces["front"]["share_in_one_segment"] > 0.9 and surfaces["roof_front"]["share_in_one_segment"] > 0.9
    assert all(r["filled_share"] >= r["measured_share"] for r in surfaces.values())  # the fill only adds depth
    for name in ("fig5_depth_error", "error_correlation", "tracking_error", "fused_model", "house_frames", "surfaces",
                 "novel_view"):
        assert (quick_reports / "figures" / nb / f"{name}.png").stat().st_size > 1000


def test_notebook_07_cohort(quick_reports):
    nb = "07_cohort"
    agreement = {r["eyes"]: r for r in _table(quick_reports, nb, "agreement")}
    reliable = agreement["reliable"]
    # measured (quick: 8 eyes): bias -0.2 deg, median |error| 1.1 deg, every 95 % interval holds the truth
    assert reliable["n"] >= 5
    assert abs(reliable["bias"]) < 2.0 and reliable["median_abs"] < 2.5 and reliable["interval_coverage"] >= 0.75
    assert agreement["all results"]["n"] >= reliable["n"]
    assert _table(quick_reports, nb, "reasons")  # the table exists even when nothing failed
    slopes = {r["quantity"]: r["slope_deg_per_mm"] for r in _table(quick_reports, nb, "size_trend")}
    assert set(slopes) == {"true curvature", "estimated curvature"}
    for name in ("agreement", "curvature_vs_axial_length"):
        assert (quick_reports / "figures" / nb / f"{name}.png").stat().st_size > 1000


def test_notebook_08_eye_optics(quick_reports):
    nb = "08_eye_optics_distortion"
    answer = _table(quick_reports, nb, "answer")
    assert {r["field_deg"] for r in answer} == {30, 45, 50}
    assert {r["centre"] for r in answer} == {"exit pupil", "fitted"}
    centred = [r for r in answer if r["view"] == "centred"]
    # measured (quick: the 23 mm eye): one radial coefficient leaves < 0.01 px on a centred view at every width
    assert all(r["ldu2_adequate"] for r in centred)
    assert all(r["pinhole_rms_exact_px_max"] > 0.5 for r in centred if r["centre"] == "exit pupil")
    fits = _table(quick_reports, nb, "model_fit")
    assert {r["model"] for r in fits} == {"pinhole", "LDU(1)", "LDU(2)", "LDU(3)", "LDU(4)", "LDU(5)", "Brown-Conrady",
                                          "division"}
    for name in ("residual_maps", "rms_vs_field"):
        assert (quick_reports / "figures" / nb / f"{name}.png").stat().st_size > 1000
