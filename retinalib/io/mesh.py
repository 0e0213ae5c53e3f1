"""PLY files, the one writer and reader of the project: binary little-endian, vertex properties, triangles.

Every cloud and mesh the commands write goes through :func:`ply_bytes` (a table of vertex
properties) or :func:`points_ply` (points with optional triangles, colours, normals and further
properties, which builds that table), with comments that
name its frame and length unit (``comment frame: ...``, ``comment length_unit: ...``), so a
file says what its coordinates mean. Floats are written as 32-bit ``float`` (7 significant
digits at any scale: the same scene in mm or in m gives the same file up to scale), integers
as ``int``, uint8 arrays (colours) as ``uchar``.

>>> data = ply_bytes({"x": [0.0, 1.0], "y": [0.0, 0.0], "z": [2.0, 2.0]}, comments=["frame: test"])
>>> cloud = read_ply(data)
>>> cloud.vertices["z"].tolist(), cloud.comments
([2.0, 2.0], ['frame: test'])
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from retinalib.errors import InputError

_TYPES = {"float": "<f4", "double": "<f8", "int": "<i4", "uint": "<u4", "uchar": "u1", "char": "i1",
          "short": "<i2", "ushort": "<u2", "float32": "<f4", "float64": "<f8", "int32": "<i4", "uint8": "u1"}


def _ply_type(values: np.ndarray) -> str:
    if values.dtype == np.uint8:
        return "uchar"
    if np.issubdtype(values.dtype, np.integer) or values.dtype == bool:
        return "int"
    return "float"


def ply_bytes(vertices: dict, faces=None, comments=()) -> bytes:
    """Return a binary little-endian PLY of ``vertices`` ({property name: (n,) array}) and optional triangles.

    ``faces`` (m, 3) holds vertex indices; ``comments`` are written one per line in the header
    (no newlines inside a comment).
    """
    if not vertices:
        raise InputError("a PLY needs at least one vertex property")
    columns = {name: np.asarray(values).reshape(-1) for name, values in vertices.items()}
    n = {len(v) for v in columns.values()}
    if len(n) != 1:
        raise InputError(f"PLY vertex properties must have one length, got {sorted(n)}")
    n_vertices = n.pop()
    lines = ["ply", "format binary_little_endian 1.0"]
    for comment in comments:
        if "\n" in comment or "\r" in comment:
            raise InputError(f"a PLY comment must be one line, got {comment!r}")
        lines.append(f"comment {comment}")
    lines.append(f"element vertex {n_vertices}")
    types = {name: _ply_type(v) for name, v in columns.items()}
    lines += [f"property {types[name]} {name}" for name in columns]
    tri = None
    if faces is not None:
        tri = np.asarray(faces).reshape(-1, 3)
        if len(tri) and (tri.min() < 0 or tri.max() >= n_vertices):
            raise InputError(f"PLY faces must index the {n_vertices} vertices")
        lines += [f"element face {len(tri)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    record = np.zeros(n_vertices, dtype=[(name, _TYPES[types[name]]) for name in columns])
    for name, values in columns.items():
        record[name] = values
    body = record.tobytes()
    if tri is not None:
        face = np.zeros(len(tri), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
        face["n"], face["idx"] = 3, tri
        body += face.tobytes()
    return ("\n".join(lines) + "\n").encode("ascii") + body


def points_ply(points, faces=None, colours=None, normals=None, properties=None, comments=()) -> bytes:
    """Return a binary PLY (:func:`ply_bytes`) of ``points`` (n, 3) with optional per-vertex data and triangles.

    The vertex properties are, in this order: ``x, y, z``; ``red, green, blue`` from ``colours``
    (n, 3) uint8; ``nx, ny, nz`` from ``normals`` (n, 3); then ``properties`` ({name: (n,) array},
    in their order). Each column keeps its dtype (floats are written as 32-bit ``float``, see
    :func:`ply_bytes`). ``faces`` (m, 3) are vertex indices; ``comments`` header lines.

    >>> cloud = read_ply(points_ply([[0.0, 0.0, 1.0]], colours=np.array([[255, 0, 0]], np.uint8),
    ...                             properties={"sigma": [0.5]}))
    >>> list(cloud.vertices), int(cloud.vertices["red"][0])
    (['x', 'y', 'z', 'red', 'green', 'blue', 'sigma'], 255)
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"PLY points must have shape (n, 3), got {pts.shape}")
    vertices = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    for what, values, names in (("colours", colours, ("red", "green", "blue")), ("normals", normals, ("nx", "ny", "nz"))):
        if values is None:
            continue
        arr = np.asarray(values)
        if arr.shape != pts.shape:
            raise InputError(f"PLY {what} must have the points' shape {pts.shape}, got {arr.shape}")
        if what == "colours" and arr.dtype != np.uint8:
            raise InputError(f"PLY colours must be uint8 (0-255), got dtype {arr.dtype}")
        vertices.update({name: arr[:, i] for i, name in enumerate(names)})
    for name, values in (properties or {}).items():
        if name in vertices:
            raise InputError(f"PLY property {name!r} is given twice")
        vertices[name] = values
    return ply_bytes(vertices, faces, comments)


@dataclass(frozen=True)
class PlyData:
    """A PLY's vertex properties ({name: array}), triangles ((m, 3) or None) and header comments."""

    vertices: dict
    faces: np.ndarray | None
    comments: list

    def comment(self, key: str) -> str | None:
        """The value of a ``comment key: value`` line (e.g. ``frame``, ``length_unit``), or None."""
        for line in self.comments:
            if line.startswith(f"{key}:"):
                return line[len(key) + 1:].strip()
        return None

    @property
    def points(self) -> np.ndarray:
        """The vertices' ``x, y, z`` as (n, 3) float64."""
        return np.stack([self.vertices[a].astype(float) for a in "xyz"], axis=1)


def read_ply(source) -> PlyData:
    """Read a PLY written by :func:`ply_bytes` (binary little-endian, triangles as uchar-int lists) or ASCII.

    ``source`` is a path or the file's bytes.
    """
    data = Path(source).read_bytes() if isinstance(source, (str, os.PathLike)) else bytes(source)
    where = source if isinstance(source, (str, os.PathLike)) else "PLY data"
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError(f"{where}: not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    body = data[end + len(b"end_header\n"):]
    fmt, comments, elements = None, [], []
    for line in header[1:]:
        words = line.split()
        if not words:
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "comment":
            comments.append(line[len("comment "):])
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            elements[-1][2].append(words[1:])
    if fmt not in ("binary_little_endian", "ascii"):
        raise InputError(f"{where}: PLY format {fmt!r} is not read here (binary_little_endian or ascii)")
    vertices, faces = {}, None
    if fmt == "ascii":
        rows = body.decode("ascii").split("\n")
        pos = 0
        for name, count, props in elements:
            block = rows[pos:pos + count]
            pos += count
            if name == "vertex":
                table = np.array([[float(v) for v in row.split()] for row in block]).reshape(count, len(props))
                vertices = {p[-1]: table[:, i].astype(_TYPES[p[0]]) for i, p in enumerate(props)}
            elif name == "face":
                faces = np.array([[int(v) for v in row.split()[1:4]] for row in block], int).reshape(count, 3)
        return PlyData(vertices, faces, comments)
    offset = 0
    for name, count, props in elements:
        if name == "vertex":
            dtype = np.dtype([(p[-1], _TYPES[p[0]]) for p in props])
            record = np.frombuffer(body, dtype, count, offset)
            vertices = {key: np.array(record[key]) for key in dtype.names}
            offset += dtype.itemsize * count
        elif name == "face":
            record = np.frombuffer(body, np.dtype([("n", "u1"), ("idx", "<i4", (3,))]), count, offset)
            if count and np.any(record["n"] != 3):
                raise InputError(f"{where}: only triangles are read")
            faces = np.array(record["idx"])
            offset += 13 * count
    return PlyData(vertices, faces, comments)
