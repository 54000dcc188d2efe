"""PCD (Point Cloud Library) v0.5-0.7: ascii, binary and binary_compressed (LZF) data."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError, UnsupportedFormatError
from ._common import split_columns

_TYPE_CODES = {"F": "f", "I": "i", "U": "u"}
_MAX_HEADER_BYTES = 1 << 16


def _bad(path: Path, problem: str) -> InvalidInputError:
    return InvalidInputError(f"{path}: {problem}; re-export it (e.g. pcl::io::savePCDFileBinary)")


def _parse_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """Header fields (upper-case keys) and the offset where the data start."""
    fields: dict[str, list[str]] = {}
    pos = 0
    while pos < min(len(raw), _MAX_HEADER_BYTES):
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        words = raw[pos:end].decode("ascii", errors="replace").split()
        pos = end + 1
        if not words or words[0].startswith("#"):
            continue
        fields[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            return fields, pos
    raise _bad(path, "garbage or truncated PCD header (no DATA line)")


def _dtype(path: Path, header: dict[str, list[str]]) -> np.dtype:
    names = header.get("FIELDS", [])
    sizes = header.get("SIZE", [])
    types = header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * len(names))
    if not names or not len(names) == len(sizes) == len(types) == len(counts):
        raise _bad(path, "PCD header FIELDS/SIZE/TYPE/COUNT disagree")
    try:
        return np.dtype([
            (f"{name}__{i}" if name == "_" else name, f"<{_TYPE_CODES[t.upper()]}{int(s)}",
             (int(c),) if int(c) > 1 else ())
            for i, (name, s, t, c) in enumerate(zip(names, sizes, types, counts))
        ])
    except (KeyError, ValueError, TypeError):
        raise _bad(path, f"unknown PCD field types {types} of sizes {sizes}") from None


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
        for k in range(length + 2):  # byte by byte: the reference may overlap the output
            out.append(out[ref + k])
    if len(out) != size:
        raise ValueError(f"{len(out)} bytes decompressed, {size} expected")
    return bytes(out)


def read_pcd(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """File coordinates ``(n, 3)`` and the other fields of ``path``."""
    raw = path.read_bytes()
    header, start = _parse_header(path, raw)
    dtype = _dtype(path, header)
    try:
        n_points = int(header["POINTS"][0]) if "POINTS" in header else (
            int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0]))
    except (KeyError, IndexError, ValueError):
        raise _bad(path, "PCD header has no valid POINTS or WIDTH") from None
    kind = header["DATA"][0].lower() if header["DATA"] else ""
    if kind == "ascii":
        rows = raw[start:].decode("ascii", errors="replace").splitlines()
        rows = [r for r in rows if r.strip()][:n_points]
        if len(rows) < n_points:
            raise _bad(path, f"truncated PCD: {len(rows)} of {n_points} points")
        try:
            table = np.loadtxt(rows, ndmin=2)
        except ValueError as exc:
            raise _bad(path, f"unreadable PCD ascii data ({exc})") from None
        if table.shape[1] != sum(int(np.prod(dtype[n].shape)) for n in dtype.names):
            raise _bad(path, f"PCD ascii rows have {table.shape[1]} values, header declares more")
        data = np.empty(n_points, dtype=dtype)
        col = 0
        for name in dtype.names:
            width = int(np.prod(dtype[name].shape))
            data[name] = table[:, col : col + width].reshape((n_points, *dtype[name].shape))
            col += width
    elif kind == "binary":
        if len(raw) - start < n_points * dtype.itemsize:
            raise _bad(path, f"truncated PCD: {n_points} points declared, "
                             f"{(len(raw) - start) // dtype.itemsize} present")
        data = np.frombuffer(raw, dtype=dtype, count=n_points, offset=start)
    elif kind == "binary_compressed":
        data = _read_compressed(path, raw[start:], dtype, n_points)
    else:
        raise UnsupportedFormatError(
            f"{path}: PCD DATA {kind!r} is not supported (ascii, binary, binary_compressed)"
        )
    if not {"x", "y", "z"} <= set(dtype.names):
        raise _bad(path, f"PCD has no x, y, z fields (found {list(dtype.names)})")
    xyz = np.column_stack([data[c].astype(np.float64) for c in "xyz"])
    attributes: dict[str, np.ndarray] = {}
    for name in dtype.names:
        if name not in "xyz" and not name.startswith("_"):
            attributes.update(split_columns(name, np.array(data[name])))
    return xyz, attributes


def _read_compressed(path: Path, payload: bytes, dtype: np.dtype, n_points: int) -> np.ndarray:
    """Decode PCL's binary_compressed data: LZF of the fields stored one after another."""
    try:
        compressed, size = struct.unpack("<II", payload[:8])
        plain = lzf_decompress(payload[8 : 8 + compressed], size)
    except (struct.error, ValueError, IndexError) as exc:
        raise _bad(path, f"corrupt or truncated PCD binary_compressed data ({exc})") from None
    if size != n_points * dtype.itemsize:
        raise _bad(path, f"PCD binary_compressed holds {size} bytes for {n_points} points")
    data = np.empty(n_points, dtype=dtype)
    pos = 0
    for name in dtype.names:
        field = dtype[name]
        count = n_points * int(np.prod(field.shape))
        data[name] = np.frombuffer(plain, dtype=field.base, count=count, offset=pos).reshape(
            (n_points, *field.shape))
        pos += n_points * field.itemsize
    return data
