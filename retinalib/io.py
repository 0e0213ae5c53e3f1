"""Reading and writing the data contracts: correspondence CSV, result JSON, point CSV.

Every reader validates its input and raises :class:`~retinalib.errors.InputError`
naming the file, line and column at fault. Every writer is atomic (temporary file in
the same folder, then ``os.replace``), so a failure never leaves half a file behind.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from retinalib.errors import InputError

CORRESPONDENCE_COLUMNS = ("point_id", "image_id", "x", "y")
MIN_POINTS = 6
MIN_IMAGES = 2


@dataclass
class CorrespondenceTable:
    """Observations of ``n`` points in ``v`` images, every point in every image."""

    point_ids: list[str]
    image_ids: list[str]
    observations_px: np.ndarray  # (v, n, 2), images in order of first appearance
    source: str = "<memory>"

    @property
    def n_views(self) -> int:
        return len(self.image_ids)

    @property
    def n_points(self) -> int:
        return len(self.point_ids)


def _number(cell: str, where: str) -> float:
    try:
        value = float(cell)
    except ValueError:
        raise InputError(f"{where}: {cell!r} is not a number") from None
    if not math.isfinite(value):
        raise InputError(f"{where}: value {cell!r} is not finite (NaN or inf are not allowed)")
    return value


def parse_correspondences(text: str, source: str = "<memory>") -> CorrespondenceTable:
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
        x = _number(row[col["x"]].strip(), f"{source}, line {line_no}, column 'x'")
        y = _number(row[col["y"]].strip(), f"{source}, line {line_no}, column 'y'")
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
    obs = np.empty((len(images), len(points), 2))
    for i, iid in enumerate(images):
        for j, pid in enumerate(points):
            try:
                obs[i, j] = values[(pid, iid)]
            except KeyError:
                raise InputError(f"{source}: point_id={pid} is missing from image_id={iid} "
                                 "(factorization needs every point in every image)") from None
    return CorrespondenceTable(points, images, obs, source)


def read_correspondences(path: str | os.PathLike) -> CorrespondenceTable:
    """Read and validate a correspondence CSV file; see :func:`parse_correspondences`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read correspondence file ({exc.__class__.__name__}: {exc})") from None
    return parse_correspondences(text, str(path))


def read_image_size_sidecar(csv_path: str | os.PathLike) -> tuple[int, int] | None:
    """Return ``image_size`` [W, H] from a JSON sidecar next to the CSV (same stem), if any."""
    sidecar = Path(csv_path).with_suffix(".json")
    if not sidecar.exists():
        return None
    try:
        w, h = json.loads(sidecar.read_text())["image_size"]
        return validate_image_size((int(w), int(h)), str(sidecar))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{sidecar}: expected JSON with 'image_size': [W, H] ({exc})") from None


def validate_image_size(size: tuple[int, int], where: str = "--image-size") -> tuple[int, int]:
    """Return ``size`` if both sides are positive, else raise."""
    w, h = size
    if w <= 0 or h <= 0:
        raise InputError(f"{where}: image size must be positive, got {w} x {h}")
    return int(w), int(h)


# ---------------------------------------------------------------- writing


def format_rows(header: list[str], rows: list[tuple]) -> str:
    """Return CSV text with floats written to full precision (round-trip exact)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow([repr(float(v)) if isinstance(v, (float, np.floating)) else v for v in row])
    return buf.getvalue()


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (temporary file in the same folder + rename)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_outputs(directory: str | os.PathLike, files: dict[str, str]) -> None:
    """Write several text files into ``directory``; each one atomically, all after the work is done."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        atomic_write_text(out / name, text)


def to_jsonable(value):
    """Return ``value`` with numpy scalars/arrays turned into plain Python for ``json``."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | os.PathLike, value) -> Path:
    """Write ``value`` as indented JSON (numpy values converted), atomically, creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(to_jsonable(value), indent=2) + "\n")
    return path
