"""Cohort batch: the curvature of every ETDRS set in a folder, on Dask distributed.

A **set** is one subfolder of ``SETS_DIR`` (its name is the set id) holding either

- ``correspondences.csv`` with its sidecar ``correspondences.json`` (README "Data formats"; the
  sidecar may also give the metric scale: ``baseline_mm`` with ``baseline_images``, or
  ``camera_distance_mm``), or
- the four ETDRS photographs ``F1A``, ``F1B``, ``F2A``, ``F2B`` (``.png``, ``.jpg``, ``.jpeg``,
  ``.tif`` or ``.tiff``) with ``calib.json`` (``retinalib calibrate``'s, or ``focal_px`` +
  ``principal_px``).

Other files (a ``truth.json``, notes) are ignored. Each set runs through the same code as
``retinalib curvature`` / ``curvature-images`` (:func:`retinalib.curvature.request.curvature_from_csv`,
:func:`retinalib.curvature.request.curvature_from_images`), so a set gives the same answer in a batch and on
its own. The results folder holds

- ``rows.jsonl``: the journal, one JSON row per finished set, appended and flushed to disk as
  each set completes (an interrupted batch loses no finished row; a torn last line, from a
  crash while appending, is dropped on the next run);
- ``results.parquet`` and ``results.csv``: the table (:data:`COLUMNS`), one row per (set,
  method), sorted by set id then method, written as one set at the end of every run.

A rerun skips a set whose row has the same inputs' hash (SHA-256 of the input files' names and
bytes), method and retinalib version; failed sets are retried only with ``retry_failed``.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from retinalib._version import __version__
from retinalib.apps.dask_tasks import dask_client, run_tasks
from retinalib.errors import InputError, argument, naming_flags, naming_flags_now

CSV_NAME = "correspondences.csv"
SIDECAR_NAME = "correspondences.json"
CALIBRATION_NAME = "calib.json"
IMAGE_IDS = ("F1A", "F1B", "F2A", "F2B")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
JOURNAL = "rows.jsonl"
TABLE_PARQUET = "results.parquet"
TABLE_CSV = "results.csv"
DEFAULT_METHOD = "persp-caba-ldu"

#: The results table: (column, pyarrow type name, meaning). Curvatures are the largest chord's (eq. 23).
COLUMNS = (
    ("set_id", "string", "the set's folder name"),
    ("inputs_sha256", "string", "SHA-256 of the input files' names and bytes"),
    ("method", "string", "reconstruction method"),
    ("status", "string", "ok, or error (then see error)"),
    ("error", "string", "one-line error of a failed set (null when ok)"),
    ("curvature_deg", "float64", "curvature over the largest chord, degrees"),
    ("curvature_sigma_deg", "float64", "its standard deviation (persp-caba* only)"),
    ("curvature_lo95_deg", "float64", "lower end of its 95 % interval"),
    ("curvature_hi95_deg", "float64", "upper end of its 95 % interval"),
    ("curvature_vertical_deg", "float64", "vertical chord curvature, degrees"),
    ("curvature_horizontal_deg", "float64", "horizontal chord curvature, degrees"),
    ("radius", "float64", "fitted sphere radius in length_unit"),
    ("radius_sigma", "float64", "its standard deviation in length_unit"),
    ("length_unit", "string", "unit of radius: mm with a metric scale, else a relative unit"),
    ("reprojection_rms_px", "float64", "reprojection RMS, px"),
    ("n_points", "int64", "points reconstructed"),
    ("n_views", "int64", "images"),
    ("distortion_model", "int64", "LDU model chosen (null: none)"),
    ("reliable", "bool", "the result's reliable flag (null for an error)"),
    ("warnings", "list<string>", "the result's warnings (CSV: a JSON array)"),
    ("checks", "list<string>", "the ids of the checks behind the warnings, in their order (CSV: a JSON array)"),
    ("runtime_s", "float64", "wall time of the set on its worker, s"),
    ("retinalib_version", "string", "version that computed the row"),
)
COLUMN_NAMES = tuple(c[0] for c in COLUMNS)


@dataclass(frozen=True)
class SetInputs:
    """One set folder: its id, kind (``csv``, ``images`` or ``missing``), input files and the problem if any."""

    set_id: str
    folder: Path
    kind: str
    files: tuple[Path, ...]
    problem: str | None = None

    def sha256(self) -> str:
        """SHA-256 over each input file's name and bytes (in name order): what a row was computed from."""
        digest = hashlib.sha256()
        for path in sorted(self.files, key=lambda p: p.name):
            data = path.read_bytes()
            digest.update(f"{path.name}\0{len(data)}\0".encode())
            digest.update(data)
        return digest.hexdigest()


def classify_set(folder: Path) -> SetInputs:
    """Return what a set folder holds (README "Cohort batch"); ``kind == 'missing'`` names what is lacking."""
    folder = Path(folder)
    csv, sidecar = folder / CSV_NAME, folder / SIDECAR_NAME
    try:
        found = [p for p in sorted(folder.iterdir()) if p.is_file() and p.stem in IMAGE_IDS
                 and p.suffix.lower() in IMAGE_SUFFIXES]
    except OSError as exc:  # an unreadable folder is that set's error row, not the end of the batch
        return SetInputs(folder.name, folder, "missing", (), f"{folder}: cannot be read ({exc.strerror})")
    images = {p.stem: p for p in found}
    twice = sorted({p.stem for p in found if sum(q.stem == p.stem for q in found) > 1})
    if twice and not csv.is_file():
        return SetInputs(folder.name, folder, "missing", tuple(found), f"{folder}: more than one image for "
                         f"{', '.join(twice)} ({', '.join(p.name for p in found if p.stem in twice)}); keep one each")
    if csv.is_file():
        if not sidecar.is_file():
            return SetInputs(folder.name, folder, "missing", (csv,), f"{folder}: {CSV_NAME} has no sidecar {SIDECAR_NAME}")
        return SetInputs(folder.name, folder, "csv", (csv, sidecar))
    if images:
        lacking = [i for i in IMAGE_IDS if i not in images] + ([] if (folder / CALIBRATION_NAME).is_file()
                                                             else [CALIBRATION_NAME])
        files = tuple(images.values()) + tuple(p for p in (folder / CALIBRATION_NAME,) if p.is_file())
        if lacking:
            return SetInputs(folder.name, folder, "missing", files, f"{folder}: missing {', '.join(lacking)}")
        return SetInputs(folder.name, folder, "images", tuple(images[i] for i in IMAGE_IDS) + (folder / CALIBRATION_NAME,))
    return SetInputs(folder.name, folder, "missing", (), f"{folder}: no {CSV_NAME} (+ {SIDECAR_NAME}) and no "
                     f"{'/'.join(IMAGE_IDS)} images (+ {CALIBRATION_NAME})")


def refuse_set_as_results(sets_dir, out) -> None:
    """Raise if the results folder ``out`` is one of ``sets_dir``'s sets (it holds a set's inputs).

    A results folder inside SETS_DIR is left out of the sets; were it a set, that set would be
    silently dropped from the batch and the results written among its images.
    """
    out, root = Path(out), Path(sets_dir)
    if not (out.is_dir() and root.is_dir() and out.resolve().parent == root.resolve()):
        return
    inputs = classify_set(out)
    if inputs.files:
        raise InputError(f"{argument('out')} {out}: is the set {inputs.set_id} of {root} (it holds "
                         f"{', '.join(f.name for f in inputs.files[:2])}); give a results folder that is not a set")


def discover_sets(sets_dir, exclude=()) -> list[SetInputs]:
    """Return the sets of ``sets_dir`` (every non-hidden subfolder but ``exclude``), sorted by id; refuse none."""
    root = Path(sets_dir)
    if not root.is_dir():
        raise InputError(f"{root}: no such folder (SETS_DIR is a folder with one subfolder per set)")
    skip = {Path(p).resolve() for p in exclude}  # resolve: an --out reached through a symlink is still excluded
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")
                     and p.resolve() not in skip)
    for p in folders:
        try:
            p.name.encode("utf-8")
        except UnicodeEncodeError:  # a name the OS holds as raw bytes: it cannot be a row's set id
            raise InputError(f"{root}: the set folder {ascii(p.name)} has a name that is not UTF-8; rename it") from None
    if not folders:
        raise InputError(f"{root}: no set folders in it (each set is a subfolder holding {CSV_NAME} + "
                         f"{SIDECAR_NAME}, or the four images + {CALIBRATION_NAME})")
    return [classify_set(p) for p in folders]


def _request(inputs: SetInputs, method: str | None):
    """The request the ``curvature`` / ``curvature-images`` command makes of this set: (entry point, inputs, options)."""
    from retinalib.curvature.request import CurvatureOptions, curvature_from_csv, curvature_from_images

    if inputs.kind == "csv":
        return curvature_from_csv, str(inputs.files[0]), CurvatureOptions(method=method)
    return curvature_from_images, [str(f) for f in inputs.files[:4]], CurvatureOptions(method=method,
                                                                                        calibration=str(inputs.files[4]))


def empty_row(set_id: str, sha256: str, method: str) -> dict:
    """A row with every column null but the set's identity."""
    row = dict.fromkeys(COLUMN_NAMES)
    row.update(set_id=set_id, inputs_sha256=sha256, method=method, retinalib_version=__version__, warnings=[],
               checks=[])
    return row


def error_row(set_id: str, sha256: str, method: str, message: str, runtime_s: float | None = None) -> dict:
    """The row of a failed set: its one-line error, nothing else."""
    row = empty_row(set_id, sha256, method)
    row.update(status="error", error=message.splitlines()[0] if message else "error", runtime_s=runtime_s)
    return row


def _number(value):
    return None if value is None or not math.isfinite(float(value)) else float(value)


def result_row(set_id: str, sha256: str, method: str, result, runtime_s: float) -> dict:
    """The row of a result (its ``result.json`` contract reduced to the table's columns)."""
    d = result.as_dict()
    curv = d["curvature_deg"]
    sigma = (d.get("curvature_sigma_deg") or {}).get("largest_chord")
    interval = (d.get("curvature_interval95_deg") or {}).get("largest_chord") or (None, None)
    row = empty_row(set_id, sha256, method)
    row.update(status="ok", curvature_deg=_number(curv["largest_chord"]), curvature_sigma_deg=_number(sigma),
               curvature_lo95_deg=_number(interval[0]), curvature_hi95_deg=_number(interval[1]),
               curvature_vertical_deg=_number(curv["vertical"]), curvature_horizontal_deg=_number(curv["horizontal"]),
               radius=_number(d["radius"]), radius_sigma=_number(d.get("radius_sigma")), length_unit=d["length_unit"],
               reprojection_rms_px=_number(d["reprojection_rms_px"]), n_points=int(d["n_points"]),
               n_views=int(d["n_views"]), distortion_model=d["distortion_model"], reliable=bool(d["reliable"]),
               warnings=[str(w) for w in d["warnings"]], checks=[str(f["check"]) for f in d["findings"]],
               runtime_s=float(runtime_s))
    return row


def process_set(set_dir, method: str | None = None, sha256: str | None = None, flags: bool | None = None) -> dict:
    """Return the results-table row of one set folder; never raises for a bad or failing set (an error row).

    Runs what ``retinalib curvature`` (or ``curvature-images``) runs on the set's files, with the
    command's defaults; ``method`` None is the command's default (persp-caba-ldu). ``flags``: whether
    the row's texts name command-line flags (:func:`retinalib.errors.naming_flags`; None: as the caller's).
    The batch runs its sets with ``flags=False``: a set is controlled by its sidecar, whose keys
    (``focal_px``, ``image_size``, ``baseline_mm``) are the library's names.
    """
    with naming_flags(naming_flags_now() if flags is None else flags):
        return _process_set(set_dir, method, sha256)


def _process_set(set_dir, method, sha256) -> dict:
    import warnings

    t0 = time.perf_counter()
    method = method or DEFAULT_METHOD
    try:
        inputs = classify_set(Path(set_dir))
        sha256 = sha256 or inputs.sha256()
    except OSError as exc:  # the folder vanished or cannot be read
        return error_row(Path(set_dir).name, sha256 or "", method, f"{set_dir}: cannot read the inputs ({exc})")
    if inputs.kind == "missing":
        return error_row(inputs.set_id, sha256, method, inputs.problem, time.perf_counter() - t0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # numerical warnings are reported in the result
            run, files, options = _request(inputs, method)
            result = run(files, options)[0]
    except Exception as exc:  # noqa: BLE001 - a failed set is a row, never a crash of the batch
        known = isinstance(exc, (ValueError, OSError)) or type(exc).__module__.startswith("cv2")  # as the CLI
        text = str(exc).splitlines()[0] if str(exc) else ""
        message = text if known else f"internal error: {exc.__class__.__name__}: {text} " \
                                      f"({traceback.extract_tb(exc.__traceback__)[-1].name})"
        if inputs.set_id not in message and str(inputs.folder) not in message:
            message = f"{inputs.folder}: {message}"
        return error_row(inputs.set_id, sha256, method, message, time.perf_counter() - t0)
    return result_row(inputs.set_id, sha256, method, result, time.perf_counter() - t0)


def process_job(method: str | None, job: tuple[str, str]) -> dict:
    """A set as a job of :func:`retinalib.apps.dask_tasks.run_tasks`: ``job`` is (folder, inputs' hash); the row
    of :func:`process_set` with ``flags=False``."""
    folder, sha256 = job
    return process_set(folder, method, sha256, False)


def _input_bytes(inputs: SetInputs) -> int:
    """The size of a set's input files: the cost estimate that orders the tasks (longest first)."""
    total = 0
    for path in inputs.files:
        with contextlib.suppress(OSError):
            total += path.stat().st_size
    return total


def serial_rows(sets_dir, method: str | None = None) -> list[dict]:
    """The rows of every set of ``sets_dir`` computed one after another in this process (the reference loop)."""
    return sort_rows([process_set(s.folder, method) for s in discover_sets(sets_dir)])


def sort_rows(rows) -> list[dict]:
    """Rows in the table's deterministic order: by set id, then method."""
    return sorted(rows, key=lambda r: (r["set_id"], r["method"]))


#: Why a set failed or was flagged: (words of its error or warning, short reason); the first match wins.
#: The short reason of each check id of a result's findings (retinalib.findings.Finding.check);
#: None: a note that is never a reason (an assumption the result states).
CHECK_REASONS = {
    "convergence": "no convergence", "curvature range": "curvature near 0 or 180 deg",
    "competing minima": "competing minima", "residual structure": "structure left in the residuals",
    "interval width": "interval too wide", "surface side": "sphere centre on the wrong side",
    "eye size": "a radius no eye has", "same view twice": "the same view twice",
    "radius sigma": "radius undetermined", "prior weight": "prior outweighs the data",
    "principal point": "image size or principal point wrong", "roles": "images in other roles than named",
    "lens": "a lens no camera has", "lens models": "lens models disagree on the curvature",
    "start screen": "relief alternatives not tried", "focal prior": "the focal length contradicts its prior",
    "focal profile": "the focal length undetermined", "focal estimated": "focal length estimated",
    "affine validity": "views not affine", "upgrade conditioning": "depth scale undetermined",
    "assumption": None, "eye optics": None,  # informational: every set of images from an eye has it
}

#: The check ids of a journal written before rows had them (0.1.0 of 2026-12-18 and earlier), recovered
#: once from the words of their warnings when the journal is read; "unknown" where none matches.
_LEGACY_WORDS = (("did not converge", "convergence"), ("near 180", "curvature range"), ("near 0", "curvature range"),
                 ("two starts", "competing minima"), ("residuals", "residual structure"),
                 ("interval", "interval width"), ("centre lies beyond", "surface side"), ("no human eye", "eye size"),
                 ("one camera pose", "same view twice"), ("sigma exceeds", "radius sigma"),
                 ("prior, not the images", "prior weight"), ("surround the principal point", "principal point"),
                 ("not a stereo pair", "roles"), ("the image names pair", "roles"),
                 ("moves image points by up to", "lens"), ("prefer a focal length", "focal prior"),
                 ("focal length profile has no minimum", "focal profile"), ("no focal length given", "focal estimated"),
                 ("not affine", "affine validity"), ("Euclidean upgrade", "upgrade conditioning"),
                 ("metric constraints", "upgrade conditioning"), ("assum", "assumption"))


def _legacy_checks(warnings_) -> list[str] | None:
    if not isinstance(warnings_, list):
        return None  # refused by the row check
    return [next((check for words, check in _LEGACY_WORDS if isinstance(text, str) and words in text), "unknown")
            for text in warnings_]


#: The short reason of a failed set's error, by words of its message (errors carry no check id).
ERROR_REASONS = (("shares only", "too few points shared with the other images"),
                 ("did not converge", "no convergence"))


def reasons(row: dict) -> list[str]:
    """Short reasons of a failed or unreliable row, else []: its findings' checks (:data:`CHECK_REASONS`) or
    its error's words (:data:`ERROR_REASONS`); ``other`` for a check or an error neither table knows."""
    if row["status"] != "ok":
        text = row["error"] or ""
        found = [next((why for words, why in ERROR_REASONS if words in text), "other")]
    elif row["reliable"] is False:
        found = [CHECK_REASONS.get(check, "other") for check in row["checks"] or ()]
    else:
        found = []
    return list(dict.fromkeys(why for why in found if why is not None))


# ---------------------------------------------------------------- the journal and the table


def read_journal(out_dir) -> dict:
    """Return ``{(set_id, method): row}`` from ``out_dir/rows.jsonl`` (the latest row of each wins).

    A torn last line (no newline: the batch died while appending it) is dropped; any other bad
    line is an error naming the line.
    """
    path = Path(out_dir) / JOURNAL
    rows: dict = {}
    if not path.exists():
        return rows
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); move the file away to start "
                         "over") from None
    lines = text.split("\n")
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            if isinstance(row, dict) and set(COLUMN_NAMES) - set(row) == {"checks"}:
                row["checks"] = _legacy_checks(row.get("warnings"))  # a journal from before the column
            if not isinstance(row, dict) or set(row) != set(COLUMN_NAMES):
                raise ValueError("not a results row")
            _check_row_values(row)
        except ValueError as exc:
            if number == len(lines):  # the last line has no newline: an append cut short
                break
            raise InputError(f"{path} line {number}: not a results row ({exc}); move the file away to start over"
                             ) from None
        rows[(row["set_id"], row["method"])] = row
    return rows


#: The Python types a journal row's values may have, per column type (None is always allowed).
_JSON_TYPES = {"string": (str,), "float64": (int, float), "int64": (int,), "bool": (bool,), "list<string>": (list,)}


def _check_row_values(row: dict) -> None:
    """Refuse a journal row whose values do not fit their columns (a hand-edited or foreign file)."""
    for name, kind, _ in COLUMNS:
        value = row[name]
        if value is None and name not in ("set_id", "method", "status", "inputs_sha256"):
            continue
        ok = isinstance(value, _JSON_TYPES[kind]) and not (kind != "bool" and isinstance(value, bool))
        if ok and kind == "float64":
            ok = math.isfinite(value)
        if ok and kind == "list<string>":
            ok = all(isinstance(v, str) for v in value)
        if not ok:
            raise ValueError(f"column {name} holds {value!r:.60}, not a {kind}")


class Journal:
    """Append-only ``rows.jsonl``: each row is written, flushed and fsync'ed as it completes."""

    def __init__(self, out_dir):
        self.path = Path(out_dir) / JOURNAL
        if self.path.exists() and self.path.stat().st_size:
            with open(self.path, "rb") as f:  # a torn last line must not swallow the next row
                f.seek(-1, os.SEEK_END)
                torn = f.read(1) != b"\n"
            if torn:  # a whole row that lost only its newline is kept (read_journal counts it), a part is cut
                last = self.path.read_bytes().rsplit(b"\n", 1)[-1]
                try:
                    complete = isinstance(json.loads(last), dict)
                except ValueError:
                    complete = False
                if complete:
                    with open(self.path, "ab") as f:
                        f.write(b"\n")
                else:
                    _truncate_torn_line(self.path)
        self._file = open(self.path, "a", encoding="utf-8")

    def append(self, row: dict) -> None:
        self._file.write(json.dumps(row, allow_nan=False, sort_keys=True) + "\n")  # one write: torn at worst
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


def _truncate_torn_line(path: Path) -> None:
    data = path.read_bytes()
    with open(path, "r+b") as f:
        f.truncate(data.rfind(b"\n") + 1)


def _arrow_type(pa, name: str):
    return pa.list_(pa.string()) if name == "list<string>" else getattr(pa, {"float64": "float64", "int64": "int64",
                                                                             "bool": "bool_", "string": "string"}[name])()


def table_files(rows) -> dict:
    """Return ``{name: bytes}`` of ``results.parquet`` and ``results.csv`` for rows in table order."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    from retinalib.io.files import format_rows

    schema = pa.schema([(name, _arrow_type(pa, kind)) for name, kind, _ in COLUMNS])
    table = pa.Table.from_pylist(list(rows), schema=schema)
    buf = io.BytesIO()
    pq.write_table(table, buf)
    lists = {name for name, kind, _ in COLUMNS if kind == "list<string>"}
    csv_rows = [tuple(json.dumps(r[c]) if c in lists else ("" if r[c] is None else r[c]) for c in COLUMN_NAMES)
                for r in rows]
    return {TABLE_PARQUET: buf.getvalue(), TABLE_CSV: format_rows(list(COLUMN_NAMES), csv_rows).encode()}


def write_table(out_dir) -> list[dict]:
    """Write ``results.parquet``, ``results.csv`` and the compacted journal (one row per set and method, sorted)
    from the journal, as one set of files; return the rows.

    The journal is the record: a row that reached it is in the table, whatever interrupted the batch.
    """
    from retinalib.io.files import write_outputs

    rows = sort_rows(read_journal(out_dir).values())
    journal = "".join(json.dumps(r, allow_nan=False, sort_keys=True) + "\n" for r in rows)
    write_outputs(out_dir, {**table_files(rows), JOURNAL: journal})
    return rows


def read_table(out_dir) -> list[dict]:
    """Return the rows of ``out_dir/results.parquet`` as dicts (for tests and notebooks)."""
    import pyarrow.parquet as pq

    return pq.read_table(Path(out_dir) / TABLE_PARQUET).to_pylist()


def check_results_folder(out_dir) -> Path:
    """Return ``--out`` after refusing a file, an empty name or a folder that cannot be created."""
    from retinalib.io.files import check_output_folder

    # not claimed: the batch appends to its own journal as rows finish (and resumes from it)
    out = check_output_folder(out_dir, (JOURNAL, TABLE_PARQUET, TABLE_CSV), claim=False)
    return out


# ---------------------------------------------------------------- the engine


@dataclass
class BatchSummary:
    """What a batch did: sets in the table, computed now, skipped (already done), failed, unreliable."""

    n_sets: int
    n_computed: int
    n_skipped: int
    n_failed: int
    n_unreliable: int
    wall_s: float
    rows: list  # every row of the table (other methods, and sets no longer in SETS_DIR, included)
    dashboard: str | None = None
    interrupted: bool = False
    current: frozenset = frozenset()  # (set id, method) of this batch's sets

    def current_rows(self) -> list:
        """The rows of this batch's sets and method (what the counts and the exit code are about)."""
        return [r for r in self.rows if (r["set_id"], r["method"]) in self.current]


class Progress:
    """The progress bar on stderr: sets done / failed / unreliable and the rate (nothing when quiet)."""

    def __init__(self, total: int, quiet: bool = False, stream=None):
        self.total, self.quiet = total, quiet
        self.stream = stream or sys.stderr
        self.done = self.failed = self.unreliable = 0
        self.t0 = time.perf_counter()
        self._shown = 0.0
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, row: dict) -> None:
        self.done += 1
        self.failed += row["status"] != "ok"
        self.unreliable += row["reliable"] is False
        now = time.perf_counter()
        if self.done == self.total or now - self._shown >= (0.2 if self._tty else 5.0):
            self._shown = now
            self.show()

    def line(self) -> str:
        rate = self.done / max(time.perf_counter() - self.t0, 1e-9)
        filled = int(20 * self.done / max(self.total, 1))
        return (f"[{'#' * filled}{'.' * (20 - filled)}] {self.done}/{self.total} sets, {self.failed} failed, "
                f"{self.unreliable} unreliable, {rate:.2f} sets/s")

    def show(self) -> None:
        if self.quiet:
            return
        end = "\n" if not self._tty or self.done == self.total else ""
        self.stream.write(("\r" if self._tty else "retinalib: ") + self.line() + end)
        self.stream.flush()


def plan(sets: list[SetInputs], done: dict, method: str, retry_failed: bool) -> list[tuple[SetInputs, str]]:
    """Return the (set, inputs' hash) pairs that need work: no row yet, changed inputs or version, or a
    failed row with ``retry_failed``."""
    todo = []
    for inputs in sets:
        try:
            sha256 = inputs.sha256()
        except OSError as exc:  # an unreadable set is an error row, not the end of the batch
            inputs, sha256 = SetInputs(inputs.set_id, inputs.folder, "missing", (),
                                       f"{inputs.folder}: cannot read the inputs ({exc})"), ""
        row = done.get((inputs.set_id, method))
        if row is None or row["inputs_sha256"] != sha256 or row["retinalib_version"] != __version__ \
                or (row["status"] != "ok" and retry_failed):
            todo.append((inputs, sha256))
    return todo


def run_batch(sets_dir, out_dir, method: str | None = None, scheduler: str | None = None,
              n_workers: int | None = None, retry_failed: bool = False, quiet: bool = True,
              dashboard: bool = True, on_dashboard=None, client=None) -> BatchSummary:
    """Compute every set of ``sets_dir`` that has no current row in ``out_dir``; write the table.

    Sets run in Dask tasks of several sets, the largest first (:func:`retinalib.apps.dask_tasks.run_tasks`; on
    ``client``, else :func:`dask_client` with ``scheduler`` / ``n_workers``; no cluster is started when nothing
    needs work). Each row is journalled as its set completes, and
    ``results.parquet`` / ``results.csv`` are written at the end, also after an interrupt
    (``KeyboardInterrupt`` is re-raised once the table is written). ``on_dashboard(link)`` is called
    with the dashboard address when there is one.
    """
    t0 = time.perf_counter()
    method = method or DEFAULT_METHOD
    out = check_results_folder(out_dir)
    refuse_set_as_results(sets_dir, out)
    sets = discover_sets(sets_dir, exclude=(out,))  # a results folder inside SETS_DIR is not a set
    done = read_journal(out)
    todo = plan(sets, done, method, retry_failed)
    local = [(s, h) for s, h in todo if s.kind == "missing"]
    remote = [(s, h) for s, h in todo if s.kind != "missing"]
    progress = Progress(len(todo), quiet)
    link, interrupted = None, False
    with contextlib.ExitStack() as stack:
        if remote and client is None:  # connect (or start the cluster) before anything is written
            client = stack.enter_context(dask_client(scheduler, n_workers, dashboard))
        out.mkdir(parents=True, exist_ok=True)
        journal = Journal(out)
        try:
            for inputs, sha256 in local:  # nothing to compute: the row says what is missing
                _commit(error_row(inputs.set_id, sha256, method, inputs.problem), done, journal, progress)
            if remote:
                link = getattr(client, "dashboard_link", None) if dashboard else None
                if link and on_dashboard:
                    on_dashboard(link)
                # the longest sets first (by their input files' size: points and views), so the last tasks are short
                remote.sort(key=lambda item: -_input_bytes(item[0]))  # stable: equal sizes keep the set order
                lost = {s.set_id: (s, h) for s, h in remote}
                run_tasks(client, [(s.set_id, (str(s.folder), h)) for s, h in remote],
                          functools.partial(process_job, method),
                          lambda _, row: _commit(row, done, journal, progress),
                          lambda key, why: _lost_row(lost[key], method, why))
        except KeyboardInterrupt:
            interrupted = True
        finally:
            journal.close()
            rows = write_table(out)
    if interrupted:
        raise KeyboardInterrupt
    current = {(s.set_id, method) for s in sets}
    mine = [r for r in rows if (r["set_id"], r["method"]) in current]
    return BatchSummary(n_sets=len(sets), n_computed=len(todo), n_skipped=len(sets) - len(todo),
                        n_failed=sum(r["status"] != "ok" for r in mine),
                        n_unreliable=sum(r["reliable"] is False for r in mine), wall_s=time.perf_counter() - t0,
                        rows=rows, dashboard=link, current=frozenset(current))


def _lost_row(item, method: str, why: str) -> dict:
    """The error row of a set whose task failed on the cluster (e.g. its worker died)."""
    inputs, sha256 = item
    return error_row(inputs.set_id, sha256, method, f"{inputs.folder}: the task failed on the cluster ({why})")


def _commit(row: dict, done: dict, journal: Journal, progress: Progress) -> None:
    journal.append(row)
    done[(row["set_id"], row["method"])] = row
    progress.update(row)
