"""Reading and writing the data contracts: correspondence CSV, result JSON, point CSV.

Every reader validates its input and raises :class:`~retinalib.errors.InputError`
naming the file, line and column at fault. Every writer is atomic (temporary file in
the same folder, then ``os.replace``), so a failure never leaves half a file behind.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import re
import signal
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from retinalib.errors import InputError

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
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read correspondence file ({exc.__class__.__name__}: {exc})") from None
    return parse_correspondences(text, str(path))


def read_sidecar(csv_path: str | os.PathLike) -> dict:
    """Return the JSON sidecar next to a correspondence CSV (same stem), validated; ``{}`` if there is none.

    Keys: ``image_size`` [W, H] (required in a sidecar) and, optionally, ``focal_px`` (what
    ``retinalib synth`` writes so that ``curvature`` needs no ``--focal-px``) and ``aperture``
    ``{"center_px": [x, y], "diameter_px": d}`` (the camera's circular field in the images: without a
    focal length, the field angle is taken over its diameter). The metric-scale
    keys ``baseline_mm``, ``baseline_images`` and ``camera_distance_mm`` are passed on as given:
    the command checks them when it uses them.
    """
    sidecar = Path(csv_path).with_suffix(".json")
    if not sidecar.exists():
        return {}
    try:
        data = json.loads(sidecar.read_text(encoding="utf-8"))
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


def validate_image_size(size: tuple[int, int], where: str = "--image-size") -> tuple[int, int]:
    """Return ``size`` if both sides are positive integers of a plausible size, else raise.

    >>> validate_image_size((1000, 800))
    (1000, 800)
    """
    w, h = size
    if w <= 0 or h <= 0 or w > MAX_IMAGE_SIDE_PX or h > MAX_IMAGE_SIDE_PX:
        raise InputError(f"{where}: image size must be between 1 and {MAX_IMAGE_SIDE_PX} pixels per side, "
                         f"got {w} x {h}")
    return int(w), int(h)


# ---------------------------------------------------------------- writing


def format_rows(header: list[str], rows: list[tuple], significant_digits: int | None = None) -> str:
    """Return CSV text with floats to full precision (round-trip exact), or to ``significant_digits``.

    >>> format_rows(["a"], [(1 / 3,)], significant_digits=4)
    'a\\n0.3333\\n'
    """
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow([_float_text(v, significant_digits) if isinstance(v, (float, np.floating)) else v
                         for v in row])
    return buf.getvalue()


def _float_text(value, significant_digits: int | None) -> str:
    value = float(value)
    if significant_digits is None or not math.isfinite(value):
        return repr(value)
    return repr(float(f"{value:.{significant_digits}g}"))


def rounded(value, significant_digits: int):
    """Return ``value`` (plain Python from :func:`to_jsonable`) with every float rounded to ``significant_digits``.

    Report tables are written this way so that reruns are byte-identical even where the last bits
    of a float differ between runs (threaded BLAS sums in another order).

    >>> rounded({"a": [1 / 3, 2, "x"]}, 3)
    {'a': [0.333, 2, 'x']}
    """
    if isinstance(value, dict):
        return {k: rounded(v, significant_digits) for k, v in value.items()}
    if isinstance(value, list):
        return [rounded(v, significant_digits) for v in value]
    if isinstance(value, float) and math.isfinite(value):
        return float(f"{value:.{significant_digits}g}")
    return value


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _temporary(path: Path, data: str | bytes) -> str:
    """Write ``data`` to a new unique temporary file beside ``path`` (the umask's mode); return its name.

    ``mkstemp`` creates the file with ``O_EXCL``, so a symlink planted at any temporary name is
    never followed (another name is drawn).
    """
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode("utf-8") if isinstance(data, str) else data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; outputs get the user's usual mode
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return tmp


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (unique temporary file in the same folder + rename)."""
    write_files({Path(path): text})


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (unique temporary file in the same folder + rename)."""
    write_files({Path(path): data})


@contextlib.contextmanager
def quiet_native_stderr():
    """Silence what C libraries (libpng, OpenCV's loader) print on stderr, so our one-line error is the only one."""
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


#: Set once a :func:`write_files` set has landed (the CLI's Ctrl-C message says whether outputs exist).
OUTPUTS_WRITTEN = False


@contextlib.contextmanager
def _interrupts_deferred():
    """Hold Ctrl-C until the block ends, so a set of renames is never cut in half.

    Python runs signal handlers in the main thread only, whichever thread the kernel hands the
    signal to, so swapping the SIGINT handler for a recorder there is enough; the previous
    handler is called after the block if Ctrl-C came. Elsewhere the block runs unprotected.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append((signum, frame)))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        if callable(previous):
            previous(*caught[0])
        elif previous != signal.SIG_IGN:
            raise KeyboardInterrupt


def write_files(files: dict, remove=()) -> None:
    """Write several files as one set: every temporary file first, then every rename.

    A failure or Ctrl-C before the renames leaves nothing behind (temporary files are removed);
    Ctrl-C is held back from the first temporary file to the last rename. Paths in ``remove``
    (stale outputs of an earlier run) are deleted just before the renames. Only an operating
    system error during the renames themselves (same folder, so rare) can leave part of a set.
    Targets that are folders are refused before anything is written.
    """
    global OUTPUTS_WRITTEN
    for path in files:
        if Path(path).is_dir():
            raise InputError(f"{path}: is a folder, cannot write a file there")
    written = []
    with _interrupts_deferred():
        try:
            for path, data in files.items():
                written.append((_temporary(Path(path), data), Path(path)))
            for path in remove:
                if Path(path).is_file() or Path(path).is_symlink():
                    os.unlink(path)
            for tmp, path in written:
                os.replace(tmp, path)
        except BaseException:
            for tmp, _ in written:
                if os.path.exists(tmp):
                    os.unlink(tmp)
            raise
        OUTPUTS_WRITTEN = True


def _creatable_folder(folder: Path, flag: str) -> None:
    """Raise unless ``folder`` exists as a writable folder or can be created (nearest ancestor writable)."""
    probe = folder
    while not probe.exists():
        if probe.is_symlink():
            raise InputError(f"{flag} {folder}: {probe} is a broken symbolic link")
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{flag} {folder}: {probe} is not a folder, cannot create the output there")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"{flag} {folder}: no permission to write in {probe}")


def check_output_file(path: str | os.PathLike, flag: str = "--out", suffixes=None) -> Path:
    """Return ``path`` after checking, before any work, that a file can be written there.

    Refused: an empty name, a folder, a name without one of ``suffixes`` (e.g. ``(".pfm", ".npy")``),
    or a folder chain that cannot be created.
    """
    if not str(path).strip():
        raise InputError(f"{flag}: give a file name")
    out = Path(path)
    if out.is_dir():
        raise InputError(f"{flag} {out}: is a folder, give a file name")
    if suffixes and out.suffix.lower() not in suffixes:
        raise InputError(f"{flag} {out}: use a {' or '.join(suffixes)} file name")
    _creatable_folder(out.parent, flag)
    return out


def check_distinct_outputs(paths: dict) -> None:
    """Raise if two output options (``{flag: path}``, ``None`` where unused) name the same file."""
    seen: dict[Path, str] = {}
    for flag, path in paths.items():
        if path is None:
            continue
        key = Path(os.path.abspath(path))
        if key in seen:
            raise InputError(f"{flag} {path}: the same file as {seen[key]}; give each output its own name")
        seen[key] = flag


def check_output_folder(directory: str | os.PathLike, names=(), overwrite: bool = True, earlier=()) -> Path:
    """Return the output folder after checking it can hold ``names`` (before any work is done).

    ``earlier`` lists the file names an earlier run of any of our commands may have left there:
    without ``overwrite`` a folder holding one of them is refused (nothing is silently replaced).
    """
    if not str(directory).strip():
        raise InputError("--out: give a folder name (an empty name would write into the current folder)")
    out = Path(directory)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    for name in names:
        if (out / name).is_dir():
            raise InputError(f"--out {out}: {name} there is a folder, cannot write the {name} output")
    if out.is_dir() and not overwrite:
        found = [name for name in dict.fromkeys([*names, *earlier]) if (out / name).exists()]
        if found:
            raise InputError(f"--out {out}: holds the results of an earlier run ({', '.join(found)}); "
                             "pass --overwrite to replace them or choose another folder")
    _creatable_folder(out, "--out")
    return out


def write_outputs(directory: str | os.PathLike, files: dict, earlier=()) -> None:
    """Write several text or bytes files into ``directory`` as one set, after all the work is done.

    Files named in ``earlier`` that are not part of the new set are removed with it, so no
    stale output of an earlier run is left beside the new ones.
    """
    out = check_output_folder(directory, files)
    out.mkdir(parents=True, exist_ok=True)
    stale = [out / name for name in earlier if name not in files and (out / name).exists()]
    write_files({out / name: data for name, data in files.items()}, remove=stale)


def to_jsonable(value):
    """Return ``value`` with numpy scalars/arrays turned into plain Python for ``json``."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | os.PathLike, value) -> Path:
    """Write ``value`` as indented JSON (numpy values converted), atomically, creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(to_jsonable(value), indent=2) + "\n")
    return path
