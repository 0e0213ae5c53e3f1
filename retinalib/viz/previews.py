"""A picture of every command's result (``preview.png``), so that a user sees what a number came from.

Each function returns PNG bytes (the commands write them atomically beside their other outputs, unless
``--no-preview``). They draw with matplotlib's object-oriented API on an Agg canvas: no pyplot, no
global backend, nothing shown, so a command stays headless and a notebook's own backend is untouched.
The title of each picture carries the number the command prints and its verdict.

- :func:`curvature_preview`: the reconstructed points and the fitted sphere seen from the front (along
  the first camera's axis) and from the side, coloured by their distance to the sphere, and the
  reprojection RMS per image (or, where a route keeps no per-image residuals, the distances' histogram);
- :func:`disparity_preview`: the rectified pair, the colour-mapped disparity and its sigma with colour
  bars in pixels;
- :func:`fused_model_preview`: the fused model projected into frame 0's left camera, coloured by depth,
  and per frame the vertices fused, gated and added;
- :func:`batch_preview`: the curvature of every set (against the truth where a set has one) and the count
  of sets computed, flagged and failed.
"""

from __future__ import annotations

import io

import numpy as np

#: The previews' size (inches at :data:`DPI`): legible when projected, small on disk (~100 kB).
FIGSIZE = (12.0, 4.2)
DPI = 100


def _figure(figsize=FIGSIZE):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})  # no version stamp: same input, same bytes
    return buf.getvalue()


def _verdict(reliable: bool) -> str:
    return "reliable" if reliable else "UNRELIABLE (see the warnings)"


def curvature_preview(points, center, radius: float, title: str, reliable: bool, length_unit: str,
                      image_rms_px: dict | None = None) -> bytes:
    """The points (n, 3) and their sphere (``center``, ``radius``) in the result's frame, and the residuals.

    Front: x against y (the first camera's image axes, seen along its optical axis z); side: x against z,
    with the sphere's section through its centre, so the curvature is seen as the arc the points follow.
    ``image_rms_px`` (image name -> reprojection RMS in px) gives the third panel; without it the
    points' distances to the sphere are histogrammed instead.
    """
    pts = np.asarray(points, float)
    # a collapsed reconstruction has no finite sphere (result.json's null): its points are drawn without one
    sphere = center is not None and radius is not None and bool(np.isfinite(np.r_[np.asarray(center, float),
                                                                                 float(radius)]).all())
    c = np.asarray(center, float) if sphere else np.zeros(3)
    radius = float(radius) if sphere else np.nan
    dist = np.linalg.norm(pts - c, axis=1) - radius
    fig = _figure()
    lim = float(np.nanmax(np.abs(dist))) if np.isfinite(dist).any() else 1.0
    t = np.linspace(0.0, 2.0 * np.pi, 361)
    unit = length_unit if len(length_unit) <= 12 else "units"
    for k, (a, b, name) in enumerate(((0, 1, "front (along camera 0's axis)"), (0, 2, "side"))):
        ax = fig.add_subplot(1, 3, k + 1)
        sc = ax.scatter(pts[:, a], pts[:, b], c=dist if sphere else "tab:blue", s=9, cmap="coolwarm" if sphere else None,
                        vmin=-lim if sphere else None, vmax=lim if sphere else None)
        if sphere:
            ax.plot(c[a] + radius * np.cos(t), c[b] + radius * np.sin(t), "k-", lw=0.8, label="fitted sphere")
        pad = 0.15 * float(np.ptp(pts[:, [a, b]])) if len(pts) else 1.0
        ax.set(xlim=(pts[:, a].min() - pad, pts[:, a].max() + pad), ylim=(pts[:, b].min() - pad, pts[:, b].max() + pad),
               xlabel=f"{'xyz'[a]} ({unit})", ylabel=f"{'xyz'[b]} ({unit})", title=name, aspect="equal")
        if k == 1 and sphere:
            fig.colorbar(sc, ax=ax, label=f"distance to the sphere ({unit})", shrink=0.85)
            ax.legend(loc="best", fontsize=8)
    ax = fig.add_subplot(1, 3, 3)
    if image_rms_px:
        names = list(image_rms_px)
        ax.bar(range(len(names)), [image_rms_px[n] for n in names], color="tab:blue")
        ax.set_xticks(range(len(names)), names)
        ax.set(xlabel="image", ylabel="reprojection RMS (px)", title="residuals per image")
    elif sphere:
        ax.hist(dist[np.isfinite(dist)], bins=30, color="tab:blue")
        ax.set(xlabel=f"distance to the sphere ({unit})", ylabel="points", title="residuals (surface)")
    else:
        ax.axis("off")
        ax.text(0.5, 0.5, "no sphere could be fitted", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(f"{title}: {_verdict(reliable)}", fontsize=11)
    if length_unit != unit:
        fig.text(0.01, 0.01, f"units: {length_unit}", fontsize=7)
    return _png(fig)


def _image_axes(ax, image, title):
    img = np.asarray(image)
    ax.imshow(img, cmap="gray" if img.ndim == 2 else None)
    ax.set(title=title, xticks=[], yticks=[])


def disparity_preview(left, right, disparity, sigma_px, title: str, reliable: bool, frame: str) -> bytes:
    """The pair as matched (``frame``: rectified or as given), the disparity and its sigma (px), NaN grey."""
    import matplotlib as mpl

    fig = _figure((12.0, 7.5))
    _image_axes(fig.add_subplot(2, 2, 1), left, f"left ({frame})")
    _image_axes(fig.add_subplot(2, 2, 2), right, f"right ({frame})")
    for k, (values, name, cmap) in enumerate(((disparity, "disparity (px)", "viridis"),
                                              (sigma_px, "sigma of the disparity (px)", "magma"))):
        ax = fig.add_subplot(2, 2, 3 + k)
        v = np.asarray(values, float)
        finite = v[np.isfinite(v)]
        lo, hi = (np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0))
        colours = mpl.colormaps[cmap].with_extremes(bad="0.6")
        im = ax.imshow(np.ma.masked_invalid(v), cmap=colours, vmin=lo, vmax=max(hi, lo + 1e-9))
        ax.set(title=f"{name}; grey: none", xticks=[], yticks=[])
        fig.colorbar(im, ax=ax, label=name, shrink=0.85)
    fig.suptitle(f"{title}: {_verdict(reliable)}", fontsize=11)
    return _png(fig)


def fused_model_preview(points_camera0, depth_sigma, focal_px: float, principal_px, image_size, frame_rows,
                        title: str, reliable: bool, length_unit: str) -> bytes:
    """The fused vertices (n, 3, frame 0's left camera) projected into that camera (pinhole ``focal_px``,
    ``principal_px``), coloured by depth, and per frame (rows of ``frames.csv``) the counts fused, gated, added
    and the model's size after it."""
    pts = np.asarray(points_camera0, float)
    w, h = (int(v) for v in image_size)
    fig = _figure()
    ax = fig.add_subplot(1, 2, 1)
    front = pts[:, 2] > 0
    uv = focal_px * pts[front, :2] / pts[front, 2:3] + np.asarray(principal_px, float)
    sc = ax.scatter(uv[:, 0], uv[:, 1], c=pts[front, 2], s=1.5, cmap="viridis_r", marker="s", linewidths=0)
    ax.set(xlim=(0, w), ylim=(h, 0), aspect="equal", xlabel="x (px)", ylabel="y (px)",
           title=f"the model seen from frame 0's left camera ({len(pts)} vertices)")
    fig.colorbar(sc, ax=ax, label=f"depth ({length_unit})", shrink=0.85)
    ax = fig.add_subplot(1, 2, 2)
    frames = [int(r["frame"]) for r in frame_rows]
    bottom = np.zeros(len(frames))
    for key, colour in (("fused", "tab:blue"), ("added", "tab:green"), ("gated", "tab:red")):
        values = np.array([float(r.get(key) or 0) for r in frame_rows])
        ax.bar(frames, values, bottom=bottom, color=colour, label=key)
        bottom += values
    total = [float(r["vertices"]) if r.get("vertices") not in (None, "") else np.nan for r in frame_rows]
    ax.plot(frames, total, "k.-", label="model vertices after the frame")
    ax.set(xlabel="frame (0 = the model's frame)", ylabel="vertices", title="per frame: fused, added, gated")
    ax.set_xticks(frames)
    ax.legend(fontsize=8)
    median = float(np.median(depth_sigma)) if len(depth_sigma) else float("nan")
    fig.suptitle(f"{title}; median sigma {median:.3g} {length_unit}: {_verdict(reliable)}", fontsize=11)
    return _png(fig)


def batch_preview(rows, title: str) -> bytes:
    """Per set the largest-chord curvature (against the truth where the rows carry ``true_curvature_deg``),
    flagged sets in red, and the counts computed / flagged / failed."""
    fig = _figure()
    ok = [r for r in rows if r.get("curvature_deg") is not None and r.get("error") is None]
    flagged = [r for r in ok if not r.get("reliable")]
    ax = fig.add_subplot(1, 2, 1)
    truth = [r for r in ok if r.get("true_curvature_deg") is not None]
    if truth:
        t = np.array([r["true_curvature_deg"] for r in truth], float)
        e = np.array([r["curvature_deg"] for r in truth], float)
        bad = np.array([not r.get("reliable") for r in truth])
        ax.plot([t.min(), t.max()], [t.min(), t.max()], "k-", lw=0.8, label="estimate = truth")
        ax.scatter(t[~bad], e[~bad], s=12, color="tab:blue", label="reliable")
        ax.scatter(t[bad], e[bad], s=16, color="tab:red", marker="x", label="flagged unreliable")
        ax.set(xlabel="true curvature (deg)", ylabel="estimated curvature (deg)", title="agreement with the truth")
    else:
        values = [r["curvature_deg"] for r in ok]
        ax.scatter(range(len(values)), values, s=12,
                   color=["tab:blue" if r.get("reliable") else "tab:red" for r in ok])
        ax.set(xlabel="set (in order)", ylabel="curvature (deg)", title="curvature per set; red: flagged")
    if truth:
        ax.legend(fontsize=8)
    ax = fig.add_subplot(1, 2, 2)
    failed = sum(r.get("error") is not None for r in rows)
    counts = [len(ok) - len(flagged), len(flagged), failed]
    ax.bar(["reliable", "flagged", "failed"], counts, color=["tab:blue", "tab:red", "0.5"])
    for x, n in enumerate(counts):
        ax.text(x, n, str(n), ha="center", va="bottom")
    ax.set(ylabel="sets", title=f"{len(rows)} sets")
    fig.suptitle(title, fontsize=11)
    return _png(fig)
