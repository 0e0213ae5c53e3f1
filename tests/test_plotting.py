"""Report tables are rounded (byte-identical reruns); the figure helpers draw what their docstrings say."""

import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from retinalib.viz import plotting  # noqa: E402
from retinalib.viz.plotting import (  # noqa: E402
    TABLE_DIGITS,
    add_sigma_axis,
    plot_error_curves,
    save_figure,
    save_table,
)


@pytest.fixture
def reports(tmp_path, monkeypatch):
    monkeypatch.setenv(plotting.REPORTS_ENV, str(tmp_path))
    return tmp_path


def test_saved_table_is_rounded_to_table_digits(reports):
    assert TABLE_DIGITS == 4
    rows = [{"name": "a", "value": 1 / 3, "tiny": 1.23456789e-12, "flag": True, "k": [0.123456, -2 / 3]}]
    path = save_table(rows, "00_test", "t", "caption")
    assert path == reports / "tables" / "00_test" / "t.csv"
    assert path.read_text().splitlines() == ["name,value,tiny,flag,k", 'a,0.3333,1.235e-12,True,"[0.1235, -0.6667]"']
    stored = json.loads((reports / "tables" / "00_test" / "t.json").read_text())
    assert stored == [{"name": "a", "value": 0.3333, "tiny": 1.235e-12, "flag": True, "k": [0.1235, -0.6667]}]
    captions = json.loads((reports / "tables" / "00_test" / "captions.json").read_text())
    assert captions == {"t.csv": "caption"}


def test_saved_table_is_identical_when_the_last_bits_differ(reports):
    save_table([{"v": 0.1 + 0.2}], "00_test", "a", "c")
    save_table([{"v": 0.3}], "00_test", "b", "c")
    folder = reports / "tables" / "00_test"
    assert (folder / "a.csv").read_text() == (folder / "b.csv").read_text()
    assert (folder / "a.json").read_text() == (folder / "b.json").read_text()


def test_figure_data_is_rounded_too(reports):
    fig, ax = plt.subplots()
    save_figure(fig, "00_test", "f", "caption", data=[{"x": 2 / 3}])
    plt.close(fig)
    assert (reports / "figures" / "00_test" / "f.csv").read_text() == "x\n0.6667\n"


def test_benchmarks_section_and_bad_section(reports):
    assert save_table([{"t_s": 1.0}], "00_test", "r", "c", section="benchmarks").parent == \
        reports / "benchmarks" / "00_test"
    with pytest.raises(ValueError, match="section"):
        save_table([{"t_s": 1.0}], "00_test", "r", "c", section="elsewhere")


def _rows():
    return [{"method": m, "noise_px": n, "e1": v, "seed": s}
            for m, base in (("A", 1e-15), ("B", 1e-2)) for n in (0.0, 1.0) for s, v in enumerate((base, 3 * base))]


def test_error_curves_floor_lifts_exact_recoveries_and_labels_in_words():
    fig, ax = plt.subplots()
    ax.set_yscale("log")
    plot_error_curves(ax, _rows(), "e1", y_label="e1 (eq. 21)", floor=1e-6, band=(10, 90),
                      legend={"loc": "upper left", "bbox_to_anchor": (1.02, 1.0)})
    low = ax.lines[0].get_ydata()
    assert np.allclose(low, 1e-6)  # method A's means (2e-15) are drawn at the floor
    assert np.allclose(ax.lines[1].get_ydata(), 2e-2)
    assert ax.get_ylim()[0] == pytest.approx(5e-7)
    assert ax.get_ylabel() == "e1 (eq. 21)" and ax.get_xlabel() == "noise_px"
    assert ax.get_legend() is not None and [t.get_text() for t in ax.get_legend().get_texts()] == ["A", "B"]
    plt.close(fig)


def test_error_curves_without_legend_and_band():
    fig, ax = plt.subplots()
    plot_error_curves(ax, _rows(), "e1", legend=False, band=(0, 100))
    assert ax.get_legend() is None
    band = ax.collections[1].get_paths()[0].vertices[:, 1]  # method B: min 1e-2, max 3e-2 over seeds
    assert band.min() == pytest.approx(1e-2) and band.max() == pytest.approx(3e-2)
    plt.close(fig)


def test_sigma_axis_is_the_square_root_of_the_variance_axis():
    fig, ax = plt.subplots()
    ax.set_xlim(0.0, 9.0)
    sec = add_sigma_axis(ax)
    forward, inverse = sec._functions
    assert forward(9.0) == pytest.approx(3.0) and inverse(2.0) == pytest.approx(4.0)
    assert forward(-1e-9) == 0.0  # margins below zero variance do not give NaN
    assert sec.get_xlabel() == "noise σ (px)"
    assert list(sec.get_xticks()) == [0.0, 1.0, 1.5, 2.0, 2.5, 3.0]  # 0.5 (at 0.25 px²) would crowd 0
    plt.close(fig)


def test_a_notebook_run_by_hand_never_writes_into_the_committed_reports(monkeypatch):
    """Without $RETINALIB_REPORTS (JupyterLab, a class) outputs go to reports/interactive/, which git ignores (#27)."""
    import subprocess

    from retinalib.viz import plotting

    monkeypatch.delenv(plotting.REPORTS_ENV, raising=False)
    folder = plotting.reports_dir()
    assert folder == plotting.INTERACTIVE_REPORTS and folder.parent.name == "reports"
    root = folder.parents[1]
    if (root / ".git").exists():
        ignored = subprocess.run(["git", "-C", str(root), "check-ignore", "-q", "reports/interactive/tables/x.csv"])
        assert ignored.returncode == 0
