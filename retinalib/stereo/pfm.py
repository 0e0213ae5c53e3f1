"""Disparity files: PFM (Middlebury; ``inf`` where there is no disparity) and ``.npy``."""

from __future__ import annotations

import io
import os
import re
from pathlib import Path

import numpy as np

from retinalib.errors import InputError


def write_pfm(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a single-channel float image as little-endian PFM, atomically (rows stored bottom-up)."""
    from retinalib.io import atomic_write_bytes

    data = np.asarray(image, dtype="<f4")
    if data.ndim != 2:
        raise InputError(f"PFM writer expects a 2-D array, got shape {data.shape}")
    h, w = data.shape
    buf = io.BytesIO()
    buf.write(f"Pf\n{w} {h}\n-1.0\n".encode("ascii"))
    buf.write(np.ascontiguousarray(data[::-1]).tobytes())
    atomic_write_bytes(Path(path), buf.getvalue())


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file (grey ``Pf`` or colour ``PF``) as float32, top row first.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "d.pfm"
    >>> write_pfm(p, np.array([[1.0, np.inf], [2.5, 3.0]]))
    >>> read_pfm(p).tolist()
    [[1.0, inf], [2.5, 3.0]]
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    match = re.match(rb"(P[Ff])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", raw)
    if not match:
        raise InputError(f"{path}: not a PFM file (bad header)")
    kind, w, h, scale = match.group(1), int(match.group(2)), int(match.group(3)), float(match.group(4))
    channels = 3 if kind == b"PF" else 1
    dtype = "<f4" if scale < 0 else ">f4"
    body = raw[match.end():]
    if len(body) < w * h * channels * 4:
        raise InputError(f"{path}: PFM truncated ({len(body)} bytes for {w} x {h} x {channels} floats)")
    data = np.frombuffer(body[:w * h * channels * 4], dtype=dtype).reshape(h, w, channels)[::-1]
    return np.ascontiguousarray(data[..., 0] if channels == 1 else data).astype(np.float32)


def read_disparity(path: str | os.PathLike) -> np.ndarray:
    """Read a disparity map from ``.pfm`` or ``.npy`` (no pickle)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        try:
            data = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: cannot read .npy disparity ({exc})") from None
        if data.ndim != 2:
            raise InputError(f"{path}: disparity must be 2-D, got shape {data.shape}")
        return data.astype(np.float32)
    return read_pfm(path)
