"""Figure style and the one helper that saves every figure and table under ``reports/``.

Figures go to ``reports/figures/<notebook>/NAME.png`` with the numbers behind them in
``NAME.csv``; tables to ``reports/tables/<notebook>/NAME.csv`` and ``NAME.json``; timings to
``reports/benchmarks/<notebook>/`` (they differ from run to run; everything else is identical
for the same seeds). Each
folder keeps ``captions.json`` (file name -> one-line caption) for ``reports/index.md``.
All files are written atomically.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from retinalib.io.files import atomic_write_bytes, atomic_write_text, format_rows, rounded, to_jsonable

REPORTS_ENV = "RETINALIB_REPORTS"
#: Significant digits of every number in report tables and figure data (e1 = 0.04676): meaningful for
#: every claim the notebooks make, and few enough that reruns are byte-identical.
TABLE_DIGITS = 4


#: Where a notebook run by hand (JupyterLab, without ``$RETINALIB_REPORTS``) writes: beside the committed
#: reports, ignored by git, so a class's experiments never change the reports the main job regenerates.
INTERACTIVE_REPORTS = Path(__file__).resolve().parents[2] / "reports" / "interactive"


def reports_dir() -> Path:
    """Return the reports folder: ``$RETINALIB_REPORTS`` (the main job sets it), else :data:`INTERACTIVE_REPORTS`."""
    return Path(os.environ.get(REPORTS_ENV, INTERACTIVE_REPORTS))


def _add_caption(folder: Path, name: str, caption: str) -> None:
    path = folder / "captions.json"
    captions = json.loads(path.read_text()) if path.exists() else {}
    captions[name] = caption
    atomic_write_text(path, json.dumps(dict(sorted(captions.items())), indent=2) + "\n")


def save_table(rows: list[dict], notebook: str, name: str, caption: str, section: str = "tables") -> Path:
    """Save ``rows`` (list of flat dicts) as ``NAME.csv`` and ``NAME.json`` for ``notebook``; return the CSV path.

    ``section="benchmarks"`` files timings under ``reports/benchmarks/<notebook>/`` instead, so
    that ``reports/tables/`` stays identical between runs with the same seeds.
    """
    if section not in ("tables", "benchmarks"):
        raise ValueError(f"section must be 'tables' or 'benchmarks', got {section!r}")
    folder = reports_dir() / section / notebook
    folder.mkdir(parents=True, exist_ok=True)
    header = list(rows[0]) if rows else []
    for row in rows:
        header += [k for k in row if k not in header]
    csv_rows = [tuple(_cell(row.get(k, "")) for k in header) for row in rows]
    atomic_write_text(folder / f"{name}.csv", format_rows(header, csv_rows, TABLE_DIGITS))
    atomic_write_text(folder / f"{name}.json", json.dumps(rounded(to_jsonable(rows), TABLE_DIGITS), indent=2) + "\n")
    _add_caption(folder, f"{name}.csv", caption)
    return folder / f"{name}.csv"


def _cell(value):
    if isinstance(value, (list, tuple, np.ndarray)):
        return json.dumps(rounded(to_jsonable(value), TABLE_DIGITS))
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


def save_figure(fig, notebook: str, name: str, caption: str, data: list[dict] | None = None) -> Path:
    """Save a matplotlib figure as ``NAME.png`` (and its numbers as ``NAME.csv``); return the PNG path."""
    folder = reports_dir() / "figures" / notebook
    folder.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight", metadata={"Software": None})
    atomic_write_bytes(folder / f"{name}.png", buf.getvalue())
    if data:
        header = list(data[0])
        atomic_write_text(folder / f"{name}.csv", format_rows(header, [tuple(_cell(r.get(k)) for k in header)
                                                                        for r in data], TABLE_DIGITS))
    _add_caption(folder, f"{name}.png", caption)
    return folder / f"{name}.png"


def save_image(image: np.ndarray, notebook: str, name: str, caption: str) -> Path:
    """Save an RGB(A) uint8 image array (e.g. a pyvista screenshot) as ``NAME.png``."""
    import matplotlib.image

    folder = reports_dir() / "figures" / notebook
    folder.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    matplotlib.image.imsave(buf, np.asarray(image), format="png")
    atomic_write_bytes(folder / f"{name}.png", buf.getvalue())
    _add_caption(folder, f"{name}.png", caption)
    return folder / f"{name}.png"


#: (marker, line style, marker size, hollow) per curve, in order: curves that coincide (no-BA and ABA on complete
#: data, two methods that agree) stay visible, a large hollow marker around a smaller one, and apart in black and
#: white on a projector.
CURVE_STYLES = (("o", "-", 8, True), ("s", "--", 5, False), ("^", "-.", 6, False), ("D", ":", 4, False),
                ("v", (0, (5, 1)), 5, True), ("P", (0, (3, 1, 1, 1)), 5, False))


def plot_error_curves(ax, rows, key: str = "e1", x: str = "noise_px", x_transform=None, x_label=None,
                      methods=None, y_label=None, band=(16, 84), floor=None, legend=True):
    """Plot the mean of ``key`` over seeds against ``x`` for each method, with a percentile band.

    Parameters
    ----------
    ax
        The matplotlib axes.
    rows
        Dicts with ``"method"``, ``x`` and ``key``.
    band
        Lower and upper percentile of the shaded band (default 16th-84th); say so in the caption.
    floor
        Values below ``floor`` are drawn at ``floor`` (for a log axis: exact recoveries, e1 ~ 1e-15,
        would squash the rest); the axis starts just below it.
    legend
        True: a legend in matplotlib's best place; a dict: keyword arguments of ``ax.legend``
        (e.g. ``{"loc": "upper left", "bbox_to_anchor": (1.02, 1)}`` to put it outside); False: none.
    """
    methods = methods or list(dict.fromkeys(r["method"] for r in rows))
    clip = (lambda v: np.maximum(v, floor)) if floor is not None else (lambda v: v)
    for i, method in enumerate(methods):
        sel = [r for r in rows if r["method"] == method]
        xs = sorted({r[x] for r in sel})
        vals = [np.array([r[key] for r in sel if r[x] == xv], float) for xv in xs]
        mean = np.array([np.nanmean(v) if np.isfinite(v).any() else np.nan for v in vals])
        lo = np.array([np.nanpercentile(v, band[0]) if np.isfinite(v).any() else np.nan for v in vals])
        hi = np.array([np.nanpercentile(v, band[1]) if np.isfinite(v).any() else np.nan for v in vals])
        xplot = np.array([x_transform(v) for v in xs]) if x_transform else np.array(xs)
        marker, linestyle, size, hollow = CURVE_STYLES[i % len(CURVE_STYLES)]
        line, = ax.plot(xplot, clip(mean), marker=marker, ls=linestyle, ms=size, label=method,
                        **({"mfc": "none", "mew": 1.2} if hollow else {}))
        ax.fill_between(xplot, clip(lo), clip(hi), color=line.get_color(), alpha=0.12)
    if floor is not None:
        ax.set_ylim(bottom=floor / 2.0 if ax.get_yscale() == "log" else floor)
    ax.set_xlabel(x_label or x)
    ax.set_ylabel(y_label or key)
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(**({"fontsize": 8} | (legend if isinstance(legend, dict) else {})))


def add_sigma_axis(ax, label: str = "noise σ (px)", step_px: float = 0.5):
    """Add a secondary x axis in σ (px) above an axis in noise variance σ² (px²); return it.

    The paper plots e1 against the variance (fig. 7); the library states noise as σ. Call it
    after plotting: ticks are multiples of ``step_px`` inside the current limits, dropping
    those that would crowd the ones before them (σ = 0.5 sits at σ² = 0.25, next to 0).
    """
    forward = lambda v: np.sqrt(np.clip(v, 0.0, None))  # noqa: E731
    inverse = lambda s: np.square(s)  # noqa: E731
    sec = ax.secondary_xaxis("top", functions=(forward, inverse))
    lo, hi = ax.get_xlim()
    ticks: list[float] = []
    for sigma in np.arange(0.0, forward(hi) + 1e-9, step_px):
        if sigma**2 >= lo and (not ticks or sigma**2 - ticks[-1] ** 2 >= 0.06 * (hi - lo)):
            ticks.append(float(sigma))
    sec.set_xticks(ticks)
    sec.set_xlabel(label)
    return sec


def show_map(ax, image, title: str, cmap: str = "viridis", vmin=None, vmax=None, robust_percent=None):
    """Show a float map (disparity, depth, sigma) with ``inf``/NaN blank, its colour bar and ``title``.

    ``robust_percent`` (e.g. 5) sets the colour range to the 5th-95th percentile, so a few wild
    values do not hide the rest; otherwise ``vmin``/``vmax`` (default: the full range).
    """
    shown = np.where(np.isfinite(image), image, np.nan)
    if robust_percent is not None and np.isfinite(shown).any():
        vmin, vmax = np.nanpercentile(shown, [robust_percent, 100 - robust_percent])
    im = ax.imshow(shown, cmap=cmap, vmin=vmin, vmax=vmax)
    ax.figure.colorbar(im, ax=ax, fraction=0.04)
    ax.set_title(title)
    return im
