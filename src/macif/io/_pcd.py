"""PCD (Point Cloud Library) v0.5-0.7: ascii, binary and binary_compressed (LZF) data."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..errors import InvalidInputError, UnsupportedFormatError
from ._common import coordinates_as_doubles, load_text_table, one_line, split_columns, stack_xyz

_TYPE_CODES = {"F": "f", "I": "i", "U": "u"}
_MAX_HEADER_BYTES = 1 << 16
#: Most bytes LZF restores per compressed byte: a 264-byte back reference is coded in 3 bytes.
_LZF_MAX_RATIO = 88


def _bad(path: Path, problem: str) -> InvalidInputError:
    return InvalidInputError(f"{path}: {problem}; re-export it (e.g. pcl::io::savePCDFileBinary)")


def _parse_header(path: Path, f: BinaryIO) -> dict[str, list[str]]:
    """Header fields (upper-case keys), leaving ``f`` at the first data byte; reads at most
    :data:`_MAX_HEADER_BYTES`."""
    fields: dict[str, list[str]] = {}
    while f.tell() < _MAX_HEADER_BYTES:
        raw = f.readline(_MAX_HEADER_BYTES)
        if not raw:
            break
        words = raw.decode("ascii", errors="replace").split()
        if not words or words[0].startswith("#"):
            continue
        fields[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            return fields
    raise _bad(path, "garbage or truncated PCD header (no DATA line)")


def _dtype(path: Path, header: dict[str, list[str]]) -> np.dtype:
    """The record of one point; x, y and z must be single numbers, names unique."""
    names = header.get("FIELDS", [])
    sizes = header.get("SIZE", [])
    types = header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * len(names))
    if not names or not len(names) == len(sizes) == len(types) == len(counts):
        raise _bad(path, "PCD header FIELDS/SIZE/TYPE/COUNT disagree")
    names = [f"{name}__{i}" if name == "_" else name for i, name in enumerate(names)]
    try:
        counts_int = [int(c) for c in counts]
        fields = [(name, f"<{_TYPE_CODES[t.upper()]}{int(s)}", (c,) if c > 1 else ())
                  for name, s, t, c in zip(names, sizes, types, counts_int)]
        dtype = np.dtype(fields) if len(set(names)) == len(names) else None
    except (KeyError, ValueError, TypeError):
        raise _bad(path, f"unknown PCD field types {types} of sizes {sizes}") from None
    if dtype is None or min(counts_int) < 1:
        raise _bad(path, f"PCD FIELDS {names} with COUNT {counts} (names must be unique, "
                         "counts >= 1)")
    if not {"x", "y", "z"} <= set(names):
        raise _bad(path, f"PCD has no x, y, z fields (found {names})")
    if any(dtype[c].shape or dtype[c].kind not in "iuf" for c in "xyz"):
        raise _bad(path, "PCD x, y, z must be numbers with COUNT 1, "
                         f"got {[str(dtype[c]) for c in 'xyz']}")
    return dtype


def _n_points(path: Path, header: dict[str, list[str]]) -> int:
    """POINTS (or WIDTH x HEIGHT), >= 0."""
    try:
        n_points = int(header["POINTS"][0]) if "POINTS" in header else (
            int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0]))
    except (KeyError, IndexError, ValueError):
        raise _bad(path, "PCD header has no valid POINTS or WIDTH") from None
    if n_points < 0:
        raise _bad(path, f"PCD header declares {n_points} points")
    return n_points


def lzf_decompress(data: bytes, size: int) -> bytes:
    """Decompress an LZF stream (liblzf, as used by PCL) to ``size`` bytes.

    >>> lzf_decompress(bytes([2]) + b"abc" + bytes([0xE0, 2, 2]), 14)
    b'abcabcabcabcab'
    """
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # a literal run of ctrl + 1 bytes
            out += data[i : i + ctrl + 1]
            i += ctrl + 1
            continue
        length = ctrl >> 5
        if length == 7:
            length += data[i]
            i += 1
        ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
        i += 1
        if ref < 0:
            raise ValueError("back reference before the start")
        length += 2
        piece = out[ref : ref + length]  # an overlapping reference repeats its bytes
        out += (piece * -(-length // len(piece)))[:length]
        if len(out) > size:
            raise ValueError(f"more than the {size} bytes expected")
    if len(out) != size:
        raise ValueError(f"{len(out)} bytes decompressed, {size} expected")
    return bytes(out)


def read_pcd(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """File coordinates ``(n, 3)`` and the other fields of ``path``.

    Memory follows the point data: the header's counts are checked against the file's size
    before anything is allocated, and ascii rows are parsed as a stream.
    """
    file_size = path.stat().st_size
    with path.open("rb") as f:
        header = _parse_header(path, f)
        dtype = _dtype(path, header)
        n_points = _n_points(path, header)
        kind = header["DATA"][0].lower() if header["DATA"] else ""
        n_bytes = file_size - f.tell()
        if kind == "ascii":
            data = _read_ascii(path, f, dtype, n_points, n_bytes)
        elif kind == "binary":
            if n_points * dtype.itemsize > n_bytes:
                raise _bad(path, f"truncated PCD: {n_points} points declared, "
                                 f"{n_bytes // dtype.itemsize} present")
            data = np.fromfile(f, dtype=dtype, count=n_points)
        elif kind == "binary_compressed":
            data = _read_compressed(path, f, dtype, n_points, n_bytes)
        else:
            raise UnsupportedFormatError(
                f"{path}: PCD DATA {kind!r} is not supported (ascii, binary, binary_compressed)"
            )
    xyz = stack_xyz([data[c] for c in "xyz"], path)
    attributes: dict[str, np.ndarray] = {}
    for name in dtype.names:
        if name not in "xyz" and not name.startswith("_"):
            attributes.update(split_columns(name, np.array(data[name])))
    return xyz, attributes


def _read_ascii(path: Path, f: BinaryIO, dtype: np.dtype, n_points: int,
                n_bytes: int) -> np.ndarray:
    """The rows of ascii PCD data, parsed as a stream (``#`` lines are comments)."""
    width = sum(int(np.prod(dtype[n].shape)) for n in dtype.names)
    if 2 * n_points * width > n_bytes:  # a value and its separator take >= 2 bytes
        raise _bad(path, f"truncated PCD: {n_points} points of {width} values declared in "
                         f"{n_bytes} bytes")
    data = np.empty(n_points, dtype=coordinates_as_doubles(dtype))
    if n_points == 0:
        return data
    table = load_text_table(
        f, path, lambda problem: _bad(path, f"unreadable PCD ascii data ({problem})"),
        max_rows=n_points)
    if len(table) < n_points:
        raise _bad(path, f"truncated PCD: {len(table)} of {n_points} points")
    if table.shape[1] != width:
        raise _bad(path, f"PCD ascii rows have {table.shape[1]} values, the header {width}")
    col = 0
    with np.errstate(invalid="ignore", over="ignore"):  # the declared types, as a binary file
        for name in dtype.names:
            n_values = int(np.prod(dtype[name].shape))
            data[name] = table[:, col : col + n_values].reshape((n_points, *dtype[name].shape))
            col += n_values
    return data


def _read_compressed(path: Path, f: BinaryIO, dtype: np.dtype, n_points: int,
                     n_bytes: int) -> np.ndarray:
    """Decode PCL's binary_compressed data: LZF of the fields stored one after another."""
    try:
        compressed, size = struct.unpack("<II", f.read(8))
    except struct.error as exc:
        raise _bad(path, f"truncated PCD binary_compressed data ({one_line(exc)})") from None
    if size != n_points * dtype.itemsize or compressed > n_bytes - 8 or (
        size > _LZF_MAX_RATIO * compressed
    ):
        raise _bad(path, f"PCD binary_compressed claims {size} bytes from {compressed} "
                         f"compressed ({n_bytes - 8} present) for {n_points} points")
    try:
        plain = lzf_decompress(f.read(compressed), size)
    except (ValueError, IndexError) as exc:
        raise _bad(path, f"corrupt PCD binary_compressed data ({one_line(exc)})") from None
    data = np.empty(n_points, dtype=dtype)
    pos = 0
    for name in dtype.names:
        field = dtype[name]
        count = n_points * int(np.prod(field.shape))
        data[name] = np.frombuffer(plain, dtype=field.base, count=count, offset=pos).reshape(
            (n_points, *field.shape))
        pos += n_points * field.itemsize
    return data
