"""PLY (ascii, binary little and big endian): the ``vertex`` element, with a small numpy parser."""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from .._atomic import atomic_path
from .._version import __version__
from ..cloud import PointCloud
from ..errors import InvalidInputError, UnsupportedFormatError
from ._common import coordinates_as_doubles, load_text_table, output_columns, stack_xyz

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
          "f4": "float", "f8": "double"}
_ORDER = {"ascii": "=", "binary_little_endian": "<", "binary_big_endian": ">"}
#: Longest PLY header read, bytes (comments included).
_MAX_HEADER_BYTES = 1 << 20
_Element = tuple[str, int, list[tuple[str, str | None]]]


def _bad(path: Path, problem: str) -> InvalidInputError:
    return InvalidInputError(f"{path}: {problem}; re-export it as PLY with a vertex element")


def _parse_header(path: Path, f: BinaryIO) -> tuple[str, list[_Element]]:
    """``(format, [(element, count, [(property, type or None for lists)])])``, leaving ``f`` at
    the first data byte; reads at most :data:`_MAX_HEADER_BYTES`."""
    if f.readline(8).rstrip(b"\r\n") != b"ply":
        raise _bad(path, "not a PLY file (no 'ply' magic line)")
    fmt, elements = None, []
    while True:
        raw = f.readline(_MAX_HEADER_BYTES)
        if not raw or f.tell() > _MAX_HEADER_BYTES:
            raise _bad(path, "garbage or truncated PLY header (no end_header)")
        line = raw.decode("ascii", errors="replace").strip()
        words = line.split()
        if line == "end_header":
            break
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and words[1] == "list":
                elements[-1][2].append((words[4], None))
            elif words[0] == "property":
                elements[-1][2].append((words[2], _TYPES[words[1]]))
            else:
                raise ValueError(line)
        except (IndexError, ValueError, KeyError):
            raise _bad(path, f"garbage PLY header line {line[:40]!r}") from None
    if fmt not in _ORDER:
        raise _bad(path, f"unknown PLY format {fmt!r}")
    for name, count, props in elements:
        names = [p for p, _ in props]
        if count < 0 or len(set(names)) < len(names):
            raise _bad(path, f"PLY element {name!r} has count {count} and properties {names} "
                             "(counts must be >= 0, property names unique)")
    return fmt, elements


def read_ply(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """File coordinates ``(n, 3)`` and the other vertex properties of ``path``.

    Memory follows the vertex data: the header's counts are checked against the file's size
    before anything is allocated, and ascii rows are parsed as a stream.
    """
    file_size = path.stat().st_size
    with path.open("rb") as f:
        fmt, elements = _parse_header(path, f)
        names = [e[0] for e in elements]
        if "vertex" not in names:
            raise _bad(path, "no vertex element")
        index = names.index("vertex")
        n_points, props = elements[index][1], elements[index][2]
        if any(t is None for _, t in props) or (
            fmt != "ascii" and any(t is None for e in elements[:index] for _, t in e[2])
        ):
            raise UnsupportedFormatError(
                f"{path}: list properties before or in the vertex element are not supported; "
                "re-export the PLY with plain vertex properties first"
            )
        lower = {name.lower(): name for name, _ in props}
        if not all(c in lower for c in "xyz"):
            raise _bad(path, f"vertex element has no x, y, z properties (found {list(lower)})")
        order = _ORDER[fmt]
        dtype = np.dtype([(name, order + t) for name, t in props])
        n_bytes = file_size - f.tell()
        if fmt == "ascii":
            data = _ascii_vertices(path, f, sum(e[1] for e in elements[:index]), dtype,
                                   n_points, n_bytes)
        else:
            skip = sum(e[1] * np.dtype([(p, order + t) for p, t in e[2]]).itemsize
                       for e in elements[:index])
            data = _binary_vertices(path, f, skip, dtype, n_points, n_bytes)
    xyz = stack_xyz([data[lower[c]] for c in "xyz"], path)
    coords = {lower[c] for c in "xyz"}
    attributes = {
        name: data[name].astype(data.dtype[name].newbyteorder("="))
        for name, _ in props if name not in coords
    }
    return xyz, attributes


def _ascii_vertices(path: Path, f: BinaryIO, skip: int, dtype: np.dtype, n_points: int,
                    n_bytes: int) -> np.ndarray:
    """The vertex rows of an ascii PLY, parsed as a stream after ``skip`` rows of other
    elements; ``n_bytes`` are left in ``f``."""
    # a row holds >= 1 value, a value and its separator take >= 2 bytes
    if 2 * (skip + n_points * len(dtype.names)) > n_bytes:
        raise _bad(path, f"truncated PLY: {n_points} vertices declared in {n_bytes} bytes")
    data = np.empty(n_points, dtype=coordinates_as_doubles(dtype))
    if n_points == 0:
        return data
    table = load_text_table(
        f, path, lambda problem: _bad(path, f"unreadable PLY vertex data ({problem})"),
        skip=skip, max_rows=n_points, comments=None, usecols=range(len(dtype.names)))
    if len(table) < n_points:
        raise _bad(path, f"truncated PLY: {len(table)} of {n_points} vertices")
    with np.errstate(invalid="ignore", over="ignore"):  # the declared types, as a binary file
        for i, name in enumerate(dtype.names):
            data[name] = table[:, i]
    return data


def _binary_vertices(path: Path, f: BinaryIO, skip: int, dtype: np.dtype, n_points: int,
                     n_bytes: int) -> np.ndarray:
    """The vertex records of a binary PLY, after ``skip`` bytes of other elements; ``n_bytes``
    are left in ``f``."""
    if skip + n_points * dtype.itemsize > n_bytes:
        raise _bad(path, f"truncated PLY: {n_points} vertices declared, data too short")
    f.seek(skip, io.SEEK_CUR)
    return np.fromfile(f, dtype=dtype, count=n_points)


def _ply_code(values: np.ndarray) -> str:
    """The PLY type of an attribute: its own, or for 64-bit integers 32 bits if they fit."""
    code = values.dtype.str[1:]
    if code in _NAMES:
        return code
    if values.dtype.kind in "iu":
        small = np.dtype(values.dtype.kind + "4")
        info = np.iinfo(small)
        if not len(values) or (values.min() >= info.min and values.max() <= info.max):
            return small.str[1:]
    return "f4" if values.dtype == np.float16 else "f8"


def write_ply(cloud: PointCloud, path: Path, attributes: Mapping[str, Any] | None) -> None:
    """Binary little-endian PLY: double x, y, z (file frame) and the attributes."""
    xyz_file, columns = output_columns(cloud, attributes, path)
    fields = [(c, "<f8") for c in "xyz"]
    for name, values in columns.items():
        fields.append((name, "<" + _ply_code(values)))
    data = np.empty(len(cloud), dtype=fields)
    for i, c in enumerate("xyz"):
        data[c] = xyz_file[:, i]
    for name, values in columns.items():
        data[name] = values
    lines = ["ply", "format binary_little_endian 1.0", f"comment written by macif {__version__}",
             f"element vertex {len(cloud)}"]
    lines += [f"property {_NAMES[data.dtype[n].str[1:]]} {n}" for n in data.dtype.names]
    header = ("\n".join([*lines, "end_header"]) + "\n").encode("ascii")
    with atomic_path(path) as tmp:
        tmp.write_bytes(header + data.tobytes())
