"""The correspondence contract: the CSV of (point_id, image_id, x, y), its JSON sidecar, image sizes.

Every reader validates its input and raises :class:`~retinalib.errors.InputError` naming the file,
line and column at fault.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from retinalib.errors import InputError, argument
from retinalib.validation import read_text_input

CORRESPONDENCE_COLUMNS = ("point_id", "image_id", "x", "y")


MIN_POINTS = 6


MIN_IMAGES = 2


@dataclass
class CorrespondenceTable:
    """Observations of ``n`` points in ``v`` images; NaN where a point is not seen in an image."""

    point_ids: list[str]
    image_ids: list[str]
    observations_px: np.ndarray  # (v, n, 2), images and points in order of first appearance
    source: str = "<memory>"
    line_numbers: np.ndarray | None = None  # (v, n) CSV line of each observation, 0 where missing

    @property
    def visible(self) -> np.ndarray:
        return np.isfinite(self.observations_px).all(axis=2)

    def require_complete(self) -> None:
        """Raise unless every point is seen in every image (the affine methods' factorization needs it)."""
        missing = ~self.visible
        if missing.any():
            i, j = np.argwhere(missing)[0]
            raise InputError(f"{self.source}: point_id={self.point_ids[j]} is missing from image_id="
                             f"{self.image_ids[i]} ({int(missing.sum())} missing observations; the affine methods "
                             "need every point in every image, the persp methods accept incomplete tracks)")

    def require_inside(self, image_size) -> None:
        """Raise, naming the CSV line, if an observation lies outside a ``(W, H)`` image."""
        w, h = image_size
        obs = self.observations_px
        with np.errstate(invalid="ignore"):
            outside = self.visible & ((obs[..., 0] < -0.5) | (obs[..., 0] > w - 0.5) | (obs[..., 1] < -0.5)
                                      | (obs[..., 1] > h - 0.5))
        if outside.any():
            i, j = np.argwhere(outside)[0]
            line = "" if self.line_numbers is None else f", line {int(self.line_numbers[i, j])}"
            raise InputError(f"{self.source}{line}: point_id={self.point_ids[j]} in image_id={self.image_ids[i]} at "
                             f"({obs[i, j, 0]:.6g}, {obs[i, j, 1]:.6g}) lies outside the {w} x {h} image "
                             f"({int(outside.sum())} such observations; is the image size right?)")

    @property
    def n_views(self) -> int:
        return len(self.image_ids)

    @property
    def n_points(self) -> int:
        return len(self.point_ids)


#: A plain decimal number: Python's float() also takes '1_000', ' 1e3 ', 'infinity'; a CSV must not.
NUMBER_PATTERN = re.compile(r"[+-]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]+)?")


def _number(cell: str, where: str) -> float:
    if not NUMBER_PATTERN.fullmatch(cell):
        low = cell.lower()
        if low in ("nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"):
            raise InputError(f"{where}: value {cell!r} is not finite (NaN or inf are not allowed)")
        raise InputError(f"{where}: {cell!r} is not a number (expected a plain decimal such as 512.25)")
    value = float(cell)
    if not math.isfinite(value):
        raise InputError(f"{where}: value {cell!r} is not finite (NaN or inf are not allowed)")
    return value


def parse_correspondences(text: str, source: str = "<memory>") -> CorrespondenceTable:
    """Parse and validate correspondence CSV text; see :func:`_parse_correspondences`."""
    try:
        return _parse_correspondences(text, source)
    except csv.Error as exc:  # e.g. a cell longer than the csv module's field limit
        raise InputError(f"{source}: not a readable CSV ({exc})") from None


def _parse_correspondences(text: str, source: str = "<memory>") -> CorrespondenceTable:
    """Parse and validate correspondence CSV text (header ``point_id,image_id,x,y``).

    >>> t = parse_correspondences("point_id,image_id,x,y\\n" + "".join(
    ...     f"{p},{i},{p + i}.0,{p * i}.5\\n" for p in range(6) for i in range(2)))
    >>> t.n_points, t.n_views, t.observations_px.shape
    (6, 2, (2, 6, 2))
    """
    if not text.strip():
        raise InputError(f"{source}: file is empty (expected a header point_id,image_id,x,y and rows)")
    reader = csv.reader(io.StringIO(text))
    header = [h.strip() for h in next(reader)]
    missing = [c for c in CORRESPONDENCE_COLUMNS if c not in header]
    extra = [c for c in header if c not in CORRESPONDENCE_COLUMNS]
    if missing or extra or len(header) != len(set(header)):
        parts = []
        if missing:
            parts.append("missing column(s) " + ", ".join(repr(c) for c in missing))
        if extra:
            parts.append("unexpected column(s) " + ", ".join(repr(c) for c in extra))
        if not parts:
            parts.append("repeated column name")
        raise InputError(f"{source}, line 1: header {','.join(header)!r}: {'; '.join(parts)}; "
                         f"expected exactly {','.join(CORRESPONDENCE_COLUMNS)}")
    col = {name: header.index(name) for name in CORRESPONDENCE_COLUMNS}
    seen: dict[tuple[str, str], int] = {}
    point_order: dict[str, None] = {}
    image_order: dict[str, None] = {}
    values: dict[tuple[str, str], tuple[float, float]] = {}
    for line_no, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise InputError(f"{source}, line {line_no}: expected {len(header)} cells, got {len(row)}")
        pid, iid = row[col["point_id"]].strip(), row[col["image_id"]].strip()
        for name, value in (("point_id", pid), ("image_id", iid)):
            if not value:
                raise InputError(f"{source}, line {line_no}, column {name!r}: empty identifier")
            if not value.isprintable():
                raise InputError(f"{source}, line {line_no}, column {name!r}: identifier {value!r} holds a control "
                                 "character")
        x = _number(row[col["x"]].strip(" \t"), f"{source}, line {line_no}, column 'x'")
        y = _number(row[col["y"]].strip(" \t"), f"{source}, line {line_no}, column 'y'")
        key = (pid, iid)
        if key in seen:
            raise InputError(f"{source}, line {line_no}: duplicate observation of point_id={pid} in "
                             f"image_id={iid} (first on line {seen[key]})")
        seen[key] = line_no
        point_order.setdefault(pid)
        image_order.setdefault(iid)
        values[key] = (x, y)
    if not values:
        raise InputError(f"{source}: no observations after the header")
    points, images = list(point_order), list(image_order)
    if len(images) < MIN_IMAGES:
        raise InputError(f"{source}: {len(images)} image(s); at least {MIN_IMAGES} are needed")
    if len(points) < MIN_POINTS:
        raise InputError(f"{source}: {len(points)} point(s); at least {MIN_POINTS} are needed")
    obs = np.full((len(images), len(points), 2), np.nan)
    lines = np.zeros((len(images), len(points)), int)
    image_index = {iid: i for i, iid in enumerate(images)}
    point_index = {pid: j for j, pid in enumerate(points)}
    for (pid, iid), xy in values.items():
        i, j = image_index[iid], point_index[pid]
        obs[i, j] = xy
        lines[i, j] = seen[(pid, iid)]
    seen_in = np.isfinite(obs[..., 0]).sum(axis=0)
    if (seen_in < 2).any():
        j = int(np.flatnonzero(seen_in < 2)[0])
        raise InputError(f"{source}, line {int(lines[:, j].max())}: point_id={points[j]} is seen in only one image; "
                         "every point must be seen in at least 2")
    return CorrespondenceTable(points, images, obs, source, lines)


def read_correspondences(path: str | os.PathLike) -> CorrespondenceTable:
    """Read and validate a correspondence CSV file; see :func:`parse_correspondences`."""
    path = Path(path)
    return parse_correspondences(read_text_input(path, "correspondence file"), str(path))


def read_sidecar(csv_path: str | os.PathLike) -> dict:
    """Return the JSON sidecar next to a correspondence CSV (same stem), validated; ``{}`` if there is none.

    Keys: ``image_size`` [W, H] (required in a sidecar) and, optionally, ``focal_px`` (what
    ``retinalib synth`` writes so that ``curvature`` needs no focal length) and ``aperture``
    ``{"center_px": [x, y], "diameter_px": d}`` (the camera's circular field in the images: without a
    focal length, the field angle is taken over its diameter) and ``optics`` ("eye" or "pinhole": whether the
    images came through an eye's optics; ``retinalib synth`` writes "pinhole"). The metric-scale
    keys ``baseline_mm``, ``baseline_images`` and ``camera_distance_mm`` are passed on as given:
    the command checks them when it uses them.
    """
    sidecar = Path(csv_path).with_suffix(".json")
    if not sidecar.exists():
        return {}
    text = read_text_input(sidecar, "sidecar JSON", max_bytes=16 << 20)
    try:
        data = json.loads(text)
        w, h = data["image_size"]
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, RecursionError) as exc:
        raise InputError(f"{sidecar}: expected JSON with 'image_size': [W, H] ({exc.__class__.__name__}: {exc})"
                         ) from None
    for value in (w, h):
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{sidecar}: image_size must be two positive integers [W, H], got {[w, h]!r}")
    out = {"image_size": validate_image_size((w, h), str(sidecar))}
    if "focal_px" in data:
        focal = data["focal_px"]
        if isinstance(focal, bool) or not isinstance(focal, (int, float)) or not math.isfinite(focal) or focal <= 0:
            raise InputError(f"{sidecar}: focal_px must be a positive number of pixels, got {focal!r}")
        out["focal_px"] = float(focal)
    if "aperture" in data:
        out["aperture"] = _sidecar_aperture(data["aperture"], out["image_size"], sidecar)
    if "optics" in data:
        if data["optics"] not in ("eye", "pinhole"):
            raise InputError(f"{sidecar}: optics must be \"eye\" or \"pinhole\", got {data['optics']!r}")
        out["optics"] = data["optics"]
    out.update({key: data[key] for key in METRIC_SIDECAR_KEYS if key in data})
    return out


def _sidecar_aperture(value, image_size, sidecar) -> tuple[tuple[float, float], float]:
    """Return ((x, y), diameter px) of a sidecar's ``aperture``: {"center_px": [x, y], "diameter_px": d}."""
    def number(v):
        return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)

    try:
        (x, y), d = value["center_px"], value["diameter_px"]
    except (TypeError, KeyError, ValueError):
        raise InputError(f"{sidecar}: aperture must be {{'center_px': [x, y], 'diameter_px': d}} (pixels), got "
                         f"{value!r}") from None
    w, h = image_size
    if not all(number(v) for v in (x, y, d)) or d <= 0:
        raise InputError(f"{sidecar}: aperture: center_px must be two numbers and diameter_px a positive number, "
                         f"got {value!r}")
    if not (-0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5):
        raise InputError(f"{sidecar}: aperture centre ({x:g}, {y:g}) lies outside the {w} x {h} image")
    if d > 4 * max(w, h):
        raise InputError(f"{sidecar}: aperture diameter {d:g} px is over four times the {w} x {h} image")
    return (float(x), float(y)), float(d)


#: Sidecar keys of a metric scale (see :func:`read_sidecar`).
METRIC_SIDECAR_KEYS = ("baseline_mm", "baseline_images", "camera_distance_mm")


#: Larger images than this (pixels per side) are not fundus photographs.
MAX_IMAGE_SIDE_PX = 100_000


def validate_image_size(size: tuple[int, int], where: str | None = None) -> tuple[int, int]:
    """Return ``size`` if both sides are positive integers of a plausible size, else raise (naming ``where``,
    default the option ``image_size``).

    >>> validate_image_size((1000, 800))
    (1000, 800)
    """
    w, h = size
    where = where or argument("image_size")
    if w <= 0 or h <= 0 or w > MAX_IMAGE_SIDE_PX or h > MAX_IMAGE_SIDE_PX:
        raise InputError(f"{where}: image size must be between 1 and {MAX_IMAGE_SIDE_PX} pixels per side, "
                         f"got {w} x {h}")
    return int(w), int(h)
