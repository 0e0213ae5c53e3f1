"""What the eye's own optics do to a curvature (#26, item 4): the bias measured through a ray-traced eye, named.

Every reconstruction of this package models the fundus camera as a pinhole (plus, for CABA-LDU, a
radial lens distortion). A real fundus camera looks through the eye's cornea and lens, which bend
the rays by far more than any camera lens. Notebook 08 measured what that does: retinal points of
a known sphere were imaged into the four ETDRS views along their chief rays through the wide-angle
schematic eye of Escudero-Sanz & Navarro (1999) (``retinalib.synthetic.schematic_eye``), and
``persp-caba-ldu`` (distortion "auto") reconstructed them from the pixels alone, told the camera's
own calibrated focal length (``f`` of ``f tan θ`` in air). The curvature comes out biased by
several degrees, with a sign that follows the eye's axial length (too curved in short eyes, too
flat in long ones), while most results pass every check and state intervals of 2-4 degrees.

Nothing in the images tells the bias apart from the eye's shape, so no check can detect it. It is
therefore *named*: a result of images that came through an eye (the default; ``optics="pinhole"``
for images rendered without one, such as ``synth-fundus``'s default) carries the non-critical
finding ``eye optics`` and ``result.json``'s ``eye_optics``: the bias range measured at the
camera's field and the interval the truth lies in if the eye is one of the measured ones. This is
a property of the schematic eye and an ideal camera, not of any one patient: an eye's own cornea,
lens and a real camera's design move it. On traced eyes the ranges were not read off (22, 23.9, 24.5
and 26 mm; 30, 45 and 50 degrees; 5 seeds each at 0.5 px) the interval with the optics held the truth
in 45 of the 49 reliable results (92 %), the pinhole interval in 47 % (tests/test_eye_optics_bias.py).

:data:`MEASURED_BIAS_DEG` holds the measured ranges; tests/test_eye_optics_bias.py recomputes them
from the table notebook 08 writes (``reports/tables/08_eye_optics_distortion/curvature_through_eye``),
so they cannot drift from the evidence. Only the request layer names the optics
(:func:`~retinalib.curvature.request.curvature_from_csv`, :func:`~retinalib.curvature.request.curvature_from_images`
and the commands built on them); the estimators themselves
(:func:`~retinalib.curvature.perspective_route.reconstruct_curvature_perspective`,
:func:`~retinalib.curvature.affine_route.reconstruct_curvature`) model a pinhole and leave ``eye_optics`` null.
"""

from __future__ import annotations

import numpy as np

from retinalib.errors import argument
from retinalib.findings import Finding

#: The choices of ``optics``: images through a human eye (the bias is named), or rendered without one.
OPTICS_CHOICES = ("eye", "pinhole")
#: The axial lengths (mm) of the traced eyes the ranges span.
AXIAL_LENGTHS_MM = (21.0, 27.0)
#: Per camera field (degrees across the image width): the lowest and highest median curvature error
#: (estimate - truth, degrees of the largest chord) over the traced eyes of 21, 23, 25 and 27 mm,
#: persp-caba-ldu told the camera's focal length, 0.5 px noise, the results called reliable only
#: (notebook 08's ``curvature_through_eye``, focal "camera"; see :func:`bias_ranges`). One reliable 27 mm eye
#: sets the 50-degree floor (-54.2); the 30-degree one is narrow because its 27 mm eyes are all flagged.
MEASURED_BIAS_DEG = {30.0: (-4.5, 3.9), 45.0: (-8.4, 5.8), 50.0: (-54.2, 5.4)}
#: The reconstruction the ranges were measured for.
MEASURED_METHOD = "persp-caba-ldu"


def bias_ranges(rows, focal: str = "camera") -> dict:
    """The ranges of :data:`MEASURED_BIAS_DEG` from notebook 08's rows (dicts with ``focal``, ``field_deg``,
    ``axial_length_mm``, ``error_deg``, ``reliable``): per field, the least and greatest per-eye median error of the
    reliable results, rounded to 0.1 degree."""
    cells = {}
    for r in rows:
        if r.get("focal") != focal or r.get("error_deg") in (None, "") or str(r.get("reliable")) not in ("True", "true"):
            continue
        err = float(r["error_deg"])
        if np.isfinite(err):
            cells.setdefault((float(r["field_deg"]), float(r["axial_length_mm"])), []).append(err)
    out = {}
    for (field, _), errors in sorted(cells.items()):
        lo, hi = out.get(field, (np.inf, -np.inf))
        m = float(np.median(errors))
        out[field] = (min(lo, m), max(hi, m))
    return {f: (round(lo, 1), round(hi, 1)) for f, (lo, hi) in out.items()}


def bias_range_deg(field_deg: float) -> tuple[tuple[float, float], str]:
    """The bias range (low, high) in degrees for a camera of ``field_deg``, and how it was read off.

    Between two measured fields the union of their ranges (the bias is not monotone in the field, so
    this is the cautious reading: just past a measured field the range already takes the next one's
    extremes); outside them the nearest measured field's, said so.
    """
    from retinalib.errors import InputError

    fields = sorted(MEASURED_BIAS_DEG)
    f = float(field_deg)
    if not np.isfinite(f) or f <= 0:
        raise InputError(f"the camera's field must be a positive angle in degrees, not {field_deg}")
    for x in fields:  # a camera within half a degree of a measured field is read off at it
        if abs(f - x) <= 0.5:
            return MEASURED_BIAS_DEG[x], f"measured at {x:g}°"
    if f <= fields[0] or f >= fields[-1]:
        near = fields[0] if f <= fields[0] else fields[-1]
        how = f"measured at {near:g}°, the nearest measured field to {f:.0f}°"
        return MEASURED_BIAS_DEG[near], how
    below = max(x for x in fields if x <= f)
    above = min(x for x in fields if x >= f)
    (a, b), (c, d) = MEASURED_BIAS_DEG[below], MEASURED_BIAS_DEG[above]
    return (min(a, c), max(b, d)), f"measured at {below:g}° and {above:g}°"


def camera_field_deg(focal_px: float, width_px: float) -> float:
    """The field across the image width (degrees) of a pinhole of ``focal_px``
    (:func:`~retinalib.geometry.distortion.field_of_view_deg_of_focal`)."""
    from retinalib.geometry.distortion import field_of_view_deg_of_focal

    return field_of_view_deg_of_focal(width_px, focal_px)


def eye_optics_report(largest_deg: float, sigma_deg: float | None, field_deg: float, method: str) -> dict:
    """``result.json``'s ``eye_optics``: the bias range at ``field_deg`` and the interval of the truth it implies
    (the estimate less the bias, widened by the stated 95 % interval when there is one)."""
    (lo, hi), how = bias_range_deg(field_deg)
    half = 0.0 if sigma_deg is None or not np.isfinite(sigma_deg) else 1.96 * float(sigma_deg)
    interval = None if largest_deg is None or not np.isfinite(largest_deg) else \
        [max(0.0, largest_deg - hi - half), min(180.0, largest_deg - lo + half)]
    return {"model": "ray-traced schematic eye (Escudero-Sanz & Navarro 1999), ideal fundus camera, axial lengths "
                     f"{AXIAL_LENGTHS_MM[0]:g}-{AXIAL_LENGTHS_MM[1]:g} mm (notebook 08)",
            "camera_field_deg": round(float(field_deg), 2), "bias_deg": [lo, hi], "read_off": how,
            "measured_for": MEASURED_METHOD, "method": method,
            "largest_chord_interval_with_optics_deg": interval}


def eye_optics_finding(report: dict) -> Finding:
    """The non-critical finding that names the optics bias of ``report`` (:func:`eye_optics_report`)."""
    lo, hi = report["bias_deg"]
    interval = report["largest_chord_interval_with_optics_deg"]
    where = "" if interval is None else f": with the optics the largest-chord curvature lies in " \
                                         f"{interval[0]:.1f}-{interval[1]:.1f}° (result.json's eye_optics)"
    other = "" if report["method"] == report["measured_for"] else \
        f" (measured for {report['measured_for']}; {report['method']} was not measured through the optics)"
    return Finding("eye optics", f"the eye's own optics bias this curvature: through a ray-traced schematic eye "
                   f"{report['measured_for']} was off by {lo:+.1f} to {hi:+.1f}° at a {report['camera_field_deg']:.0f}° "
                   f"field ({report['read_off']}; too curved in short eyes, too flat in long ones){other}, beyond its "
                   f"stated interval, and no check can see it{where}. Compare eyes by more than that, or pass "
                   f"{argument('optics', 'pinhole')} for images rendered without an eye", critical=False)
