"""Argument checks shared by the library's public functions.

Every check raises :class:`retinalib.errors.InputError` (a ``ValueError``) whose message
starts with the argument's name and says what was expected and what was given, so a bad
call never ends in a numpy or scipy traceback or, worse, a silently wrong number. Each
returns the value converted to the type the caller computes with.

>>> positive_int(3, "max_iterations")
3
>>> positive_int(2.0, "max_iterations")
Traceback (most recent call last):
...
retinalib.errors.InputError: max_iterations must be a whole number >= 1, got 2.0
>>> image_size((640, 480), "image_size")
(640, 480)
>>> finite_array([[0.0, 1.0, 2.0]], "points", shape=(None, 3)).shape
(1, 3)
"""

from __future__ import annotations

import numbers

import numpy as np

from retinalib.errors import InputError

__all__ = ["as_real_array", "choice", "finite_array", "finite_float", "image_size", "is_int", "is_real",
           "non_negative_float", "non_negative_int", "odd_window", "positive_float", "positive_int"]


def is_int(value) -> bool:
    """Return whether ``value`` is a whole number type (Python or numpy int; not a bool)."""
    return isinstance(value, (numbers.Integral, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_real(value) -> bool:
    """Return whether ``value`` is a real number type (int or float, Python or numpy; not a bool)."""
    return isinstance(value, (numbers.Real, np.floating, np.integer)) and not isinstance(value, (bool, np.bool_))


def positive_int(value, name: str, minimum: int = 1) -> int:
    """Return ``value`` as an int if it is a whole number (not a bool or float) >= ``minimum``."""
    if not is_int(value) or value < minimum:
        raise InputError(f"{name} must be a whole number >= {minimum}, got {value!r}")
    return int(value)


def non_negative_int(value, name: str) -> int:
    """Return ``value`` as an int if it is a whole number >= 0.

    >>> non_negative_int(0, "speckle_size")
    0
    """
    return positive_int(value, name, minimum=0)


def finite_float(value, name: str) -> float:
    """Return ``value`` as a float if it is a finite real number (not a bool, string or complex)."""
    if not is_real(value) or not np.isfinite(float(value)):
        raise InputError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def non_negative_float(value, name: str, maximum: float | None = None) -> float:
    """Return ``value`` as a float if it is a finite number >= 0 (and <= ``maximum`` if given).

    >>> non_negative_float(float("nan"), "rho")
    Traceback (most recent call last):
    ...
    retinalib.errors.InputError: rho must be a finite number >= 0, got nan
    """
    ok = is_real(value) and np.isfinite(float(value)) and float(value) >= 0
    if ok and maximum is not None and float(value) > maximum:
        raise InputError(f"{name} must be a number between 0 and {maximum:g}, got {value!r}")
    if not ok:
        raise InputError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


def positive_float(value, name: str) -> float:
    """Return ``value`` as a float if it is a finite number > 0."""
    if not is_real(value) or not np.isfinite(float(value)) or float(value) <= 0:
        raise InputError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def choice(value, name: str, options) -> object:
    """Return ``value`` if it is one of ``options``."""
    if not any(value is opt or (type(value) is type(opt) and value == opt) for opt in options):
        raise InputError(f"{name} must be one of {', '.join(repr(o) for o in options)}, got {value!r}")
    return value


def image_size(value, name: str = "image_size") -> tuple[int, int]:
    """Return ``(W, H)`` as ints if ``value`` is two positive whole numbers (not bools or floats)."""
    try:
        items = tuple(value)
    except TypeError:
        items = None
    if items is None or len(items) != 2 or not all(is_int(v) and v > 0 for v in items):
        raise InputError(f"{name} must be two positive whole numbers (W, H) in pixels, got {value!r}")
    return int(items[0]), int(items[1])


def odd_window(value, name: str, minimum: int = 3) -> int:
    """Return ``value`` as an int if it is an odd whole number >= ``minimum`` (a window side in pixels).

    >>> odd_window(4, "window")
    Traceback (most recent call last):
    ...
    retinalib.errors.InputError: window must be an odd whole number >= 3, got 4
    """
    if not is_int(value) or value < minimum or value % 2 == 0:
        raise InputError(f"{name} must be an odd whole number >= {minimum}, got {value!r}")
    return int(value)


def _shape_text(shape) -> str:
    return "(" + ", ".join("any" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def as_real_array(value, name: str, shape=None, min_shape=None, dtype=float, allow_bool: bool = False) -> np.ndarray:
    """Return ``value`` as a real array of ``dtype`` after type and shape checks (NaN allowed).

    ``shape`` is a tuple whose entries are a required length or ``None`` (any length);
    ``min_shape`` gives minimum lengths (``None`` for none). Complex, string, object and
    structured inputs are refused, and bools unless ``allow_bool``.
    """
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nested sequences
        raise InputError(f"{name} must be an array of numbers ({exc})") from None
    kinds = "biuf" if allow_bool else "iuf"
    if arr.dtype.kind not in kinds:
        what = {"c": "complex", "b": "boolean", "O": "object", "U": "text", "S": "bytes", "V": "structured",
                "M": "date", "m": "time"}.get(arr.dtype.kind, str(arr.dtype))
        raise InputError(f"{name} must be an array of real numbers, got {what} values (dtype {arr.dtype})")
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, arr.shape)):
            raise InputError(f"{name} must have shape {_shape_text(shape)}, got {arr.shape}")
    if min_shape is not None:
        for axis, (m, n) in enumerate(zip(min_shape, arr.shape)):
            if m is not None and n < m:
                raise InputError(f"{name}: need at least {m} entries along axis {axis}, got shape {arr.shape}")
    return arr.astype(dtype, copy=False) if dtype is not None else arr


def finite_array(value, name: str, shape=None, min_shape=None, dtype=float, allow_bool: bool = False) -> np.ndarray:
    """Return ``value`` as a real array like :func:`as_real_array` and also refuse NaN and inf.

    The message names the first non-finite entry's index.

    >>> finite_array([[1.0, float("nan")]], "points")
    Traceback (most recent call last):
    ...
    retinalib.errors.InputError: points: non-finite value nan at index (0, 1)
    """
    arr = as_real_array(value, name, shape, min_shape, dtype, allow_bool)
    if arr.dtype.kind == "f":
        bad = ~np.isfinite(arr)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            where = idx[0] if len(idx) == 1 else idx
            more = f" ({int(bad.sum())} such values)" if bad.sum() > 1 else ""
            raise InputError(f"{name}: non-finite value {float(arr[idx])!r} at index {where}{more}")
    return arr


#: Text inputs (a correspondence table, a sidecar, a calibration or poses JSON) larger than this are refused
#: before they are read: no such file of a real study comes near it.
MAX_TEXT_INPUT_BYTES = 256 << 20


def open_regular(path, what: str = "input file"):
    """Open ``path`` for reading in binary mode if it is a regular file, else raise naming what it is.

    A FIFO, a device (``/dev/zero``), a socket or a folder is refused instead of blocking forever or
    reading without end; the file is opened without blocking and checked on the open descriptor, so
    it cannot be swapped between the check and the read.
    """
    import os
    import stat

    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise InputError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        kind = ("a folder" if stat.S_ISDIR(mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(mode)
                else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode)
                else "not a regular file")
        raise InputError(f"{path}: {what} must be a regular file, not {kind}")
    if hasattr(os, "set_blocking"):
        os.set_blocking(fd, True)
    return os.fdopen(fd, "rb")


def read_text_input(path, what: str = "input file", max_bytes: int = MAX_TEXT_INPUT_BYTES) -> str:
    """Return a regular text file's content (UTF-8), refusing other kinds of file and sizes over ``max_bytes``.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "a.csv"
    >>> _ = p.write_text("image_id,point_id,x,y\\n")
    >>> read_text_input(p, "correspondence file")[:8]
    'image_id'
    >>> read_text_input("/dev/zero", "correspondence file")
    Traceback (most recent call last):
    ...
    retinalib.errors.InputError: /dev/zero: correspondence file must be a regular file, not a device
    """
    with open_regular(path, what) as f:
        import os

        size = os.fstat(f.fileno()).st_size
        if size > max_bytes:
            raise InputError(f"{path}: {what} is {size / 2**20:.0f} MiB, larger than any such file can be "
                             f"({max_bytes >> 20} MiB at most)")
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:  # grew while being read
        raise InputError(f"{path}: {what} is larger than {max_bytes >> 20} MiB")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: {what} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
