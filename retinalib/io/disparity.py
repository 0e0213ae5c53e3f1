"""Disparity files: PFM (Middlebury; ``inf`` where there is no disparity) and ``.npy``."""

from __future__ import annotations

import io
import os
import re
from pathlib import Path

import numpy as np

from retinalib.errors import InputError
from retinalib.validation import open_regular


def pfm_bytes(image: np.ndarray) -> bytes:
    """Return a single-channel float image as little-endian PFM bytes (rows stored bottom-up)."""
    data = np.asarray(image, dtype="<f4")
    if data.ndim != 2:
        raise InputError(f"PFM writer expects a 2-D array, got shape {data.shape}")
    h, w = data.shape
    return f"Pf\n{w} {h}\n-1.0\n".encode("ascii") + np.ascontiguousarray(data[::-1]).tobytes()


def npy_bytes(image: np.ndarray) -> bytes:
    """Return an array as ``.npy`` bytes (no pickle)."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(image), allow_pickle=False)
    return buf.getvalue()


def disparity_bytes(path: str | os.PathLike, image: np.ndarray) -> bytes:
    """Return ``image`` encoded as PFM or ``.npy``, chosen by the suffix of ``path``."""
    return pfm_bytes(image) if Path(path).suffix.lower() == ".pfm" else npy_bytes(image)


def write_pfm(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a single-channel float image as little-endian PFM, atomically (rows stored bottom-up)."""
    from retinalib.io.files import atomic_write_bytes

    atomic_write_bytes(Path(path), pfm_bytes(image))


#: A PFM header is three short whitespace-separated lines; this many bytes always hold it.
PFM_HEADER_LIMIT = 256
#: Width and height above this are refused before anything is allocated.
MAX_PFM_SIDE = 1 << 20


def _pfm_header(path: Path, head: bytes):
    """Return (channels, width, height, dtype, header length) of a PFM header, or raise naming the fault."""
    if not head.startswith((b"Pf", b"PF")) or len(head) < 3 or head[2:3] not in b" \t\r\n":
        raise InputError(f"{path}: not a PFM file (bad header: expected 'Pf' or 'PF', got {head[:2]!r})")
    match = re.match(rb"(P[Ff])\s+(\S+)\s+(\S+)\s+(\S+)\s", head)
    if not match:
        raise InputError(f"{path}: not a PFM file (bad header: expected 'Pf' or 'PF', width, height and scale; "
                         "the header is truncated or malformed)")
    kind = match.group(1)
    fields = {}
    for label, raw in (("width", match.group(2)), ("height", match.group(3))):
        if not re.fullmatch(rb"\d{1,9}", raw):
            raise InputError(f"{path}: not a PFM file (bad header: {label} {raw[:20].decode('ascii', 'replace')!r} "
                             "is not a whole number)")
        fields[label] = int(raw)
        if not 1 <= fields[label] <= MAX_PFM_SIDE:
            raise InputError(f"{path}: PFM {label} {fields[label]} must be between 1 and {MAX_PFM_SIDE}")
    raw_scale = match.group(4)
    try:
        scale = float(raw_scale)
    except ValueError:
        scale = float("nan")
    if not np.isfinite(scale) or scale == 0 or not re.fullmatch(rb"[-+0-9.eE]+", raw_scale):
        text = raw_scale[:20].decode("ascii", "replace")
        raise InputError(f"{path}: not a PFM file (bad header: scale {text!r} must be a non-zero number, negative "
                         "for little-endian)")
    channels = 3 if kind == b"PF" else 1
    return channels, fields["width"], fields["height"], "<f4" if scale < 0 else ">f4", match.end()


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file (grey ``Pf`` or colour ``PF``) as float32, top row first.

    The header is checked, and the declared size against the file's length, before the
    data are read: a malformed, truncated or absurdly large declaration is refused with
    the file's name. A colour file gives an (H, W, 3) array.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "d.pfm"
    >>> write_pfm(p, np.array([[1.0, np.inf], [2.5, 3.0]]))
    >>> read_pfm(p).tolist()
    [[1.0, inf], [2.5, 3.0]]
    """
    path = Path(path)
    try:
        with open_regular(path, "disparity file") as f:
            head = f.read(PFM_HEADER_LIMIT)
            channels, w, h, dtype, offset = _pfm_header(path, head)
            need = w * h * channels * 4
            size = os.fstat(f.fileno()).st_size
            if size - offset < need:
                raise InputError(f"{path}: PFM truncated ({size - offset} bytes for {w} x {h} x {channels} floats, "
                                 f"{need} needed)")
            f.seek(offset)
            body = f.read(need)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    if len(body) < need:  # the file shrank while being read
        raise InputError(f"{path}: PFM truncated ({len(body)} bytes for {w} x {h} x {channels} floats)")
    data = np.frombuffer(body, dtype=dtype).reshape(h, w, channels)[::-1]
    return np.ascontiguousarray(data[..., 0] if channels == 1 else data).astype(np.float32)


def disparity_shape(path: str | os.PathLike) -> tuple[int, int]:
    """Return the (H, W) a ``.pfm`` or ``.npy`` disparity file declares, from its header alone.

    Lets a caller compare sizes before reading (or allocating) any data; the header is checked
    as :func:`read_disparity` checks it.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "d.pfm"
    >>> write_pfm(p, np.zeros((2, 3)))
    >>> disparity_shape(p)
    (2, 3)
    """
    path = Path(path)
    try:
        with open_regular(path, "disparity file") as f:
            if path.suffix.lower() == ".npy":
                from numpy.lib import format as npy_format

                if f.read(6) != b"\x93NUMPY":
                    raise InputError(f"{path}: not a .npy file (no NUMPY header; a text or other file renamed?)")
                f.seek(0)
                version = npy_format.read_magic(f)
                reader = {(1, 0): npy_format.read_array_header_1_0, (2, 0): npy_format.read_array_header_2_0}.get(version)
                if reader is None:
                    raise InputError(f"{path}: .npy format version {version} is not supported")
                shape, _, dtype = reader(f, max_header_size=10000)
                _check_disparity_array(path, dtype, shape)
                return int(shape[0]), int(shape[1])
            channels, w, h, _, _ = _pfm_header(path, f.read(PFM_HEADER_LIMIT))
    except InputError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: cannot read the disparity file's header ({exc})") from None
    if channels != 1:
        raise InputError(f"{path}: colour PFM ('PF', {channels} channels); a disparity map must be a single-channel "
                         "'Pf' file")
    return h, w


def read_disparity(path: str | os.PathLike) -> np.ndarray:
    """Read a single-channel disparity map from ``.pfm`` or ``.npy`` (no pickle) as float32.

    A ``.npy`` must hold a non-empty 2-D array of real numbers (integers or floats); its
    declared size is checked against the file before anything is read. A PFM must be grey
    (``Pf``): a colour ``PF`` file is refused, since a disparity has one channel.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "d.npy"
    >>> np.save(p, np.array([[1, 2]], np.uint8))
    >>> read_disparity(p).tolist()
    [[1.0, 2.0]]
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        return _read_npy_disparity(path)
    data = read_pfm(path)
    if data.ndim != 2:
        raise InputError(f"{path}: colour PFM ('PF', {data.shape[2]} channels); a disparity map must be a "
                         "single-channel 'Pf' file")
    return data


def _check_disparity_array(path: Path, dtype, shape) -> None:
    if dtype.kind not in "iuf":
        raise InputError(f"{path}: disparity must hold real numbers (integers or floats), got dtype {dtype}")
    if len(shape) != 2:
        raise InputError(f"{path}: disparity must be 2-D, got shape {tuple(shape)}")
    if 0 in shape:
        raise InputError(f"{path}: disparity is empty, shape {tuple(shape)}")


def _read_npy_disparity(path: Path) -> np.ndarray:
    """Read a ``.npy`` disparity: magic, dtype, shape and the declared size checked before the data are read."""
    from numpy.lib import format as npy_format

    try:
        with open_regular(path, "disparity file") as f:
            magic = f.read(6)
            if magic.startswith(b"PK\x03\x04"):
                raise InputError(f"{path}: a .npz archive, not a .npy array file")
            if magic != b"\x93NUMPY":
                raise InputError(f"{path}: not a .npy file (no NUMPY header; a text or other file renamed?)")
            f.seek(0)
            version = npy_format.read_magic(f)
            reader = {(1, 0): npy_format.read_array_header_1_0, (2, 0): npy_format.read_array_header_2_0}.get(version)
            if reader is not None:
                shape, _, dtype = reader(f, max_header_size=10000)
                _check_disparity_array(path, dtype, shape)
                need = int(np.prod(shape, dtype=object)) * dtype.itemsize
                have = os.fstat(f.fileno()).st_size - f.tell()
                if have < need:
                    raise InputError(f"{path}: .npy truncated ({have} bytes of data for shape {tuple(shape)} "
                                     f"{dtype}, {need} needed)")
        # memory-mapped: numpy checks the declared size against the file (any format version) before reading
        data = np.load(path, mmap_mode="r", allow_pickle=False)
    except InputError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: cannot read .npy disparity ({exc})") from None
    _check_disparity_array(path, data.dtype, data.shape)
    return np.array(data, dtype=np.float32)
