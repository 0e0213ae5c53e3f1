"""Writing outputs: CSV and JSON text, and atomic file sets.

Every writer is atomic (temporary file in the same folder, then ``os.replace``), so a failure never
leaves half a file behind; a set of files lands together or not at all.
"""

from __future__ import annotations

import contextlib
import contextvars
import csv
import io
import json
import math
import os
import signal
import tempfile
import threading
from pathlib import Path

import numpy as np

from retinalib.errors import InputError, argument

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


#: Inside :func:`single_writer`: each output path the run checked, with its state then (None: absent).
_CLAIMS: contextvars.ContextVar[dict | None] = contextvars.ContextVar("retinalib_output_claims", default=None)


@contextlib.contextmanager
def single_writer():
    """Within the block, outputs that changed on disk between their check and their writing are refused.

    A command checks its outputs before the work and writes them after it: two runs given the same
    ``--out`` at once would both pass the check, and the later one would silently replace the
    other's set. Here every checked path's state is recorded; when the set is written, under an
    exclusive lock of its folder, a path that another process wrote or removed meanwhile stops the
    write with nothing written. The command line runs every command inside this block.
    """
    token = _CLAIMS.set({})
    try:
        yield
    finally:
        _CLAIMS.reset(token)


def _state(path) -> tuple | None:
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns, st.st_size


def _claim(paths) -> None:
    claims = _CLAIMS.get()
    if claims is not None:
        for path in paths:
            claims.setdefault(os.path.abspath(path), _state(path))


@contextlib.contextmanager
def _folders_locked(paths):
    """Hold an exclusive advisory lock on each existing folder of ``paths`` (sorted: no two writers deadlock)."""
    import fcntl

    fds = []
    try:
        for folder in sorted({os.path.dirname(os.path.abspath(p)) for p in paths}):
            if os.path.isdir(folder):
                fd = os.open(folder, os.O_RDONLY)
                fds.append(fd)
                fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        for fd in fds:
            os.close(fd)  # closing releases the lock


def _changed_since_checked(paths) -> list[str]:
    claims = _CLAIMS.get() or {}
    return [str(p) for p in paths if os.path.abspath(p) in claims and _state(p) != claims[os.path.abspath(p)]]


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
    targets = [*files, *remove]
    with _interrupts_deferred(), _folders_locked(targets):
        try:
            changed = _changed_since_checked(targets)
            if changed:
                raise InputError(f"{changed[0]}: written or removed by another run while this one was working; "
                                 "nothing written (give each run its own output, or run again)")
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
        claims = _CLAIMS.get()
        if claims is not None:  # this run's own set is the state its next write starts from
            for path in targets:
                claims[os.path.abspath(path)] = _state(path)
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


def check_output_file(path: str | os.PathLike, flag: str | None = None, suffixes=None) -> Path:
    """Return ``path`` after checking, before any work, that a file can be written there (``flag``: how errors
    name it, default the option ``out``).

    Refused: an empty name, a folder, a name without one of ``suffixes`` (e.g. ``(".pfm", ".npy")``),
    or a folder chain that cannot be created.
    """
    flag = flag or argument("out")
    if not str(path).strip():
        raise InputError(f"{flag}: give a file name")
    out = Path(path)
    if out.is_dir():
        raise InputError(f"{flag} {out}: is a folder, give a file name")
    if suffixes and out.suffix.lower() not in suffixes:
        raise InputError(f"{flag} {out}: use a {' or '.join(suffixes)} file name")
    _creatable_folder(out.parent, flag)
    _claim([out])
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


def check_output_folder(directory: str | os.PathLike, names=(), overwrite: bool = True, earlier=(),
                        name: str = "out", claim: bool = True) -> Path:
    """Return the output folder after checking it can hold ``names`` (before any work is done).

    Errors name the folder as the option ``name`` (:func:`~retinalib.errors.argument`: ``--out`` in a command).
    Inside :func:`single_writer` the checked files are claimed: changed by another process before
    this one writes them, the write is refused (``claim=False``: files the caller itself appends to).

    ``earlier`` lists the file names an earlier run of any of our commands may have left there:
    without ``overwrite`` a folder holding one of them is refused (nothing is silently replaced).
    """
    if not str(directory).strip():
        raise InputError(f"{argument(name)}: give a folder name (an empty name would write into the current folder)")
    out, flag = Path(directory), argument(name)
    if out.exists() and not out.is_dir():
        raise InputError(f"{flag} {out}: exists and is not a folder")
    for file in names:
        if (out / file).is_dir():
            raise InputError(f"{flag} {out}: {file} there is a folder, cannot write the {file} output")
    if out.is_dir() and not overwrite:
        found = [file for file in dict.fromkeys([*names, *earlier]) if (out / file).exists()]
        if found:
            raise InputError(f"{flag} {out}: holds the results of an earlier run ({', '.join(found)}); "
                             f"pass {argument('overwrite', True)} to replace them or choose another folder")
    _creatable_folder(out, flag)
    if claim:
        _claim(out / file for file in dict.fromkeys([*names, *earlier]))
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
