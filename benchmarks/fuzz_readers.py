"""Fuzz macif's point-cloud readers with mutated copies of real and generated files.

Run ``PYTHONPATH=src python benchmarks/fuzz_readers.py --n 100000 --seed 0 --workers 2`` (see
benchmarks/README.md). The corpus: the TreeLS LAZ files and three TreeScope PCD slices of
``../shared/data``, cropped to a few thousand points (their headers and VLRs kept), and small
LAS/LAZ/PLY/PCD/NPY/XYZ/CSV/TXT files written here from those points. Each input is either a
hand-made case (one per failure class the readers were hardened against) or a base file through
one to three deterministic mutators (bit flips, boundary values in header fields, truncation,
extension, targeted header edits per format, duplicated or removed header lines).

Every input is read by :func:`macif.io.read_cloud` in a child process capped at 3 GB of address
space, warnings raised as errors, with a timeout, so an abort, a hang or a MemoryError is counted,
not fatal. Outcomes: ``read`` (a cloud with finite coordinates), ``clean_error`` (a MacifError
with a one-line message) and, outside the contract, ``other_exception:<type>``, ``abort:<signal>``,
``hang``, ``memory``, ``bad_read`` (non-finite coordinates) and ``multiline_error``. It prints
inputs and outcomes per format, writes up to ``--examples`` inputs of every bad outcome to
``--out`` for reproduction, and exits 1 when any input is outside the contract.

The mutators and hand-made cases are functions of this module, so tests/test_io_hostile.py
drives the same ones with hypothesis.
"""

from __future__ import annotations

import argparse
import collections
import math
import os
import random
import selectors
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
#: Address-space cap of a reading child process, bytes.
ADDRESS_SPACE_BYTES = 3 * 2**30
#: Size of the sparse files of the hand-made memory cases, bytes.
SPARSE_BYTES = 4 * 2**30
BAD_OUTCOMES = ("other_exception", "abort", "hang", "memory", "bad_read", "multiline_error")

Mutator = Callable[[bytes, random.Random], bytes]

# --------------------------------------------------------------------------------------------
# The corpus


def synthetic_points(n: int, seed: int = 0) -> np.ndarray:
    """``n`` points of a 0.2 m-radius stem 0-3 m high at UTM-like coordinates, metres."""
    rng = np.random.default_rng(seed)
    t, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 3, n)
    r = 0.2 + rng.normal(0, 0.005, n)
    return np.c_[500_000 + r * np.cos(t), 5_000_000 + r * np.sin(t), 300 + z]


def _lzf_literals(data: bytes) -> bytes:
    """``data`` as LZF: runs of one repeated byte as back references, the rest as literals."""
    out, i = bytearray(), 0
    while i < len(data):
        run = 1
        while i + run < len(data) and data[i + run] == data[i] and run < 265:
            run += 1
        if run >= 4:  # one literal byte, then a reference to it of run - 1 bytes
            out += bytes([0, data[i]])
            n = run - 1 - 2
            out += bytes([7 << 5, n - 7]) if n >= 7 else bytes([n << 5])
            out.append(0)
            i += run
            continue
        j = i
        while j < len(data) and j - i < 32 and not (
            j + 3 < len(data) and data[j] == data[j + 1] == data[j + 2] == data[j + 3]
        ):
            j += 1
        out += bytes([j - i - 1]) + data[i:j]
        i = j
    return bytes(out)


def _pcd(xyz: np.ndarray, intensity: np.ndarray, kind: str) -> bytes:
    # PCL's 32-bit float fields: coordinates local to the cloud, as PCL users shift them (at UTM
    # magnitudes 32-bit floats step by 3-50 cm, which the readers refuse)
    xyz = xyz - np.floor(xyz.min(axis=0))
    fields = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                       ("intensity", "<u2")])
    for i, c in enumerate("xyz"):
        fields[c] = xyz[:, i]
    fields["intensity"] = intensity
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
              f"SIZE 4 4 4 2\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH {len(xyz)}\nHEIGHT 1\n"
              f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(xyz)}\nDATA {kind}\n").encode()
    if kind == "ascii":
        rows = "".join(f"{a:.4f} {b:.4f} {c:.4f} {d}\n" for (a, b, c), d in
                       zip(xyz, intensity))
        return header + rows.encode()
    if kind == "binary":
        return header + fields.tobytes()
    plain = b"".join(np.ascontiguousarray(fields[n]).tobytes() for n in fields.dtype.names)
    packed = _lzf_literals(plain)
    return header + struct.pack("<II", len(packed), len(plain)) + packed


def _ply(xyz: np.ndarray, intensity: np.ndarray, fmt: str) -> bytes:
    head = ["ply", f"format {fmt} 1.0", "comment fuzz corpus", "element camera 1",
            "property float px", "property float py", f"element vertex {len(xyz)}",
            "property double x", "property double y", "property double z",
            "property ushort intensity", "end_header"]
    header = ("\n".join(head) + "\n").encode()
    if fmt == "ascii":
        rows = "1.5 2.5\n" + "".join(f"{a:.4f} {b:.4f} {c:.4f} {d}\n"
                                     for (a, b, c), d in zip(xyz, intensity))
        return header + rows.encode()
    order = "<" if fmt == "binary_little_endian" else ">"
    data = np.empty(len(xyz), dtype=[(c, order + "f8") for c in "xyz"] + [("i", order + "u2")])
    for i, c in enumerate("xyz"):
        data[c] = xyz[:, i]
    data["i"] = intensity
    return header + np.array([1.5, 2.5], dtype=order + "f4").tobytes() + data.tobytes()


def _las(xyz: np.ndarray, intensity: np.ndarray, version: str, point_format: int,
         compress: bool, extra: bool, path: Path) -> None:
    import laspy

    header = laspy.LasHeader(version=version, point_format=point_format)
    header.scales, header.offsets = np.full(3, 0.001), np.floor(xyz.min(axis=0))
    if extra:
        header.add_extra_dim(laspy.ExtraBytesParams(name="height", type=np.float32))
        header.add_extra_dim(laspy.ExtraBytesParams(name="label", type=np.uint8))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    las.intensity = intensity
    if extra:
        las.height, las.label = xyz[:, 2].astype(np.float32), intensity.astype(np.uint8)
    las.write(path, do_compress=compress)


def _cropped_las(source: Path, n: int, path: Path) -> None:
    """The first ``n`` points of ``source`` with its header (version, format, VLRs)."""
    import laspy

    las = laspy.read(source)
    las.points = las.points[:n]
    las.update_header()
    las.write(path, do_compress=True)


def _cropped_pcd(source: Path, n: int) -> bytes:
    """The first ``n`` points of a binary PCD file, its header lines kept."""
    raw = source.read_bytes()
    start = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    lines = raw[:start].decode().splitlines(keepends=True)
    lines = [f"{ln.split()[0]} {n}\n" if ln.split()[0] in ("WIDTH", "POINTS") else ln
             for ln in lines]
    size = sum(int(s) for s in next(ln for ln in lines if ln.startswith("SIZE")).split()[1:])
    return "".join(lines).encode() + raw[start : start + n * size]


def write_corpus(folder: Path, xyz: np.ndarray, *, shared: Path | None = None,
                 n_shared: int = 3000) -> list[Path]:
    """Write the base files into ``folder``: generated ones from ``xyz`` (metres) and, when
    ``shared`` is given, crops of its TreeLS LAZ and TreeScope PCD files."""
    folder.mkdir(parents=True, exist_ok=True)
    intensity = (np.arange(len(xyz)) * 37 % 4000).astype(np.uint16)
    blobs = {
        "gen_ascii.ply": _ply(xyz, intensity, "ascii"),
        "gen_ble.ply": _ply(xyz, intensity, "binary_little_endian"),
        "gen_bbe.ply": _ply(xyz, intensity, "binary_big_endian"),
        "gen_ascii.pcd": _pcd(xyz, intensity, "ascii"),
        "gen_binary.pcd": _pcd(xyz, intensity, "binary"),
        "gen_compressed.pcd": _pcd(xyz, intensity, "binary_compressed"),
        "gen_space.xyz": "".join(f"{a:.3f} {b:.3f} {c:.3f} {d}\n" for (a, b, c), d
                                 in zip(xyz, intensity)).encode(),
        "gen_header.csv": ("x,y,z,intensity\n" + "".join(
            f"{a:.3f},{b:.3f},{c:.3f},{d}\n" for (a, b, c), d in zip(xyz, intensity))).encode(),
        "gen_cloudcompare.txt": ("//X;Y;Z;Intensity\n# comment\n" + "".join(
            f"{a:.3f};{b:.3f};{c:.3f};{d}\n" for (a, b, c), d in zip(xyz, intensity))).encode(),
    }
    for name, blob in blobs.items():
        (folder / name).write_bytes(blob)
    plain = folder / "gen_plain.npy"
    local = xyz - np.floor(xyz.min(axis=0))  # float32 columns: local coordinates (as for PCD)
    np.save(plain, np.c_[local, intensity].astype(np.float32))
    fields = np.empty(len(xyz), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                                       ("intensity", "<u2"), ("rgb", "u1", (3,))])
    for i, c in enumerate("xyz"):
        fields[c] = xyz[:, i]
    fields["intensity"], fields["rgb"] = intensity, 7
    np.save(folder / "gen_structured.npy", fields)
    np.save(folder / "gen_fortran.npy", np.asfortranarray(xyz))
    for name, version, pf, compress, extra in [
        ("gen_12_pf0.las", "1.2", 0, False, False), ("gen_14_pf6_extra.las", "1.4", 6, False, True),
        ("gen_12_pf3.laz", "1.2", 3, True, False), ("gen_14_pf7_extra.laz", "1.4", 7, True, True),
        ("gen_13_pf1.laz", "1.3", 1, True, False),
    ]:
        _las(xyz, intensity, version, pf, compress, extra, folder / name)
    if shared is not None:
        for source in sorted((shared / "treels").glob("*.laz")):
            _cropped_las(source, n_shared, folder / f"treels_{source.stem}.laz")
        for source in sorted((shared / "treescope" / "slices").glob("*.pcd"))[:3]:
            (folder / f"treescope_{source.stem}.pcd").write_bytes(_cropped_pcd(source, n_shared))
    return sorted(p for p in folder.iterdir() if p.is_file())


# --------------------------------------------------------------------------------------------
# Mutators: (data, rng) -> data. Generic ones first, then per format.

_INT_BOUNDS = (0, 1, 0xFF, 0x7FFF, 0xFFFF, 2**31 - 1, 2**31, 2**32 - 1, 2**63 - 1, 2**64 - 1)
_FLOAT_BOUNDS = (0.0, -0.0, math.nan, math.inf, -math.inf, 1e300, -1e300, 1e-300, 5e-324)
_TEXT_NUMBERS = ("-1", "-5", "0", "1", "2147483647", "4294967295", "4294967296",
                 "9223372036854775808", "99999999999999999999", "1e9", "nan", "x")


def bit_flips(data: bytes, rng: random.Random) -> bytes:
    """Flip 1 to 8 random bits, mostly in the first 512 bytes (the headers)."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        if out:
            pos = rng.randrange(min(len(out), 512) if rng.random() < 0.7 else len(out))
            out[pos] ^= 1 << rng.randrange(8)
    return bytes(out)


def byte_boundary(data: bytes, rng: random.Random) -> bytes:
    """Set a 1-, 2-, 4- or 8-byte little-endian integer at a random spot to a boundary value."""
    width = rng.choice((1, 2, 4, 8))
    limit = min(len(data), 512) if rng.random() < 0.7 else len(data)
    if limit <= width:
        return data
    return _put_int(data, rng.randrange(limit - width), width, rng.choice(_INT_BOUNDS))


def truncate(data: bytes, rng: random.Random) -> bytes:
    """Cut the file at a random length (often inside the header)."""
    return data[: rng.randrange(max(1, min(len(data), 600) if rng.random() < 0.5 else len(data)))]


def extend(data: bytes, rng: random.Random) -> bytes:
    """Append zeros, 0xFF, random bytes or a copy of the file's start."""
    n = rng.choice((1, 7, 64, 4096))
    tail = rng.choice((b"\0" * n, b"\xff" * n, rng.randbytes(n), data[:n]))
    return data + tail


def splice(data: bytes, rng: random.Random) -> bytes:
    """Duplicate or delete a random span."""
    if len(data) < 2:
        return data
    a = rng.randrange(len(data) - 1)
    b = min(len(data), a + rng.choice((1, 4, 16, 256)))
    return data[:b] + data[a:b] + data[b:] if rng.random() < 0.5 else data[:a] + data[b:]


GENERIC: tuple[Mutator, ...] = (bit_flips, byte_boundary, truncate, extend, splice)


def _put_int(data: bytes, pos: int, width: int, value: int) -> bytes:
    if pos < 0 or pos + width > len(data):
        return data
    return data[:pos] + (value % 2 ** (8 * width)).to_bytes(width, "little") + data[pos + width:]


def _put_double(data: bytes, pos: int, value: float) -> bytes:
    if pos + 8 > len(data):
        return data
    return data[:pos] + struct.pack("<d", value) + data[pos + 8:]


def vlr_bodies(data: bytes) -> list[tuple[bytes, int, int, int]]:
    """``(user id, record id, payload offset, payload length)`` of a LAS file's VLRs (16 at
    most; none past a garbled one)."""
    found = []
    try:
        header_size, _, n_vlrs = struct.unpack_from("<HII", data, 94)
        pos = header_size
        for _ in range(min(n_vlrs, 16)):
            user, record, length = struct.unpack_from("<16sHH", data, pos + 2)
            found.append((user.rstrip(b"\0"), record, pos + 54, length))
            pos += 54 + length
    except struct.error:
        pass
    return found


def las_fields(data: bytes) -> list[tuple[int, int]]:
    """(offset, width) of the integer fields of a LAS file that decide its reading: the public
    header's, every VLR's record id and length, the LASzip VLR's, the extra-bytes descriptors'
    and the LAZ chunk table's offset and count."""
    fields = [(24, 1), (25, 1), (90, 2), (92, 2), (94, 2), (96, 4), (100, 4), (104, 1), (105, 2),
              (107, 4), (227, 8), (235, 8), (243, 4), (247, 8)]
    for user, record, body, length in vlr_bodies(data):
        fields += [(body - 36, 2), (body - 34, 2)]
        if user == b"laszip encoded" and body + 34 <= len(data):
            fields += [(body, 2), (body + 12, 4), (body + 32, 2)]
            fields += [(body + 34 + 6 * k + d, 2) for k in range(data[body + 32]) for d in (0, 2)]
        elif user == b"LASF_Spec" and record == 4:
            fields += [(body + 192 * k + d, 1) for k in range(length // 192) for d in (2, 3)]
    try:
        point_offset = struct.unpack_from("<I", data, 96)[0]
        fields.append((point_offset, 8))
        table = struct.unpack_from("<q", data, point_offset)[0]
        if 0 < table < len(data) - 8:
            fields += [(table, 4), (table + 4, 4)]
    except struct.error:
        pass
    return fields


def las_field(data: bytes, rng: random.Random) -> bytes:
    """A LAS/LAZ header, VLR or chunk-table integer set to a boundary value."""
    pos, width = rng.choice(las_fields(data))
    return _put_int(data, pos, width, rng.choice(_INT_BOUNDS) if rng.random() < 0.8
                    else rng.getrandbits(8 * width))


def laz_chunk_start(data: bytes, rng: random.Random) -> bytes:
    """A 4-byte integer near the first LAZ chunk's start (its point count, first point and
    layer sizes) set to a boundary value."""
    try:
        point_offset, _, _, record_length = struct.unpack_from("<IIBH", data, 96)
    except struct.error:
        return data
    pos = point_offset + 8 + rng.randrange(8 + record_length + 4 * 24)
    return _put_int(data, pos, 4, rng.choice(_INT_BOUNDS))


def las_double(data: bytes, rng: random.Random) -> bytes:
    """A LAS scale, offset or bound set to 0, NaN, infinity or an extreme."""
    return _put_double(data, 131 + 8 * rng.randrange(12), rng.choice(_FLOAT_BOUNDS))


def _split_header(data: bytes, marker: bytes) -> tuple[list[bytes], bytes]:
    end = data.find(marker)
    end = len(data) if end < 0 else data.find(b"\n", end) + 1 or len(data)
    return data[:end].splitlines(keepends=True), data[end:]


def _edit_lines(marker: bytes) -> Callable[[bytes, random.Random], bytes]:
    def edit(data: bytes, rng: random.Random) -> bytes:
        lines, body = _split_header(data, marker)
        if not lines:
            return data
        i = rng.randrange(len(lines))
        action = rng.randrange(4)
        if action == 0:  # duplicate a line
            lines.insert(i, lines[i])
        elif action == 1:  # remove a line
            del lines[i]
        elif action == 2:  # swap two lines
            j = rng.randrange(len(lines))
            lines[i], lines[j] = lines[j], lines[i]
        else:  # a number of the line set to a boundary value
            words = lines[i].split()
            if len(words) > 1:
                words[rng.randrange(1, len(words))] = rng.choice(_TEXT_NUMBERS).encode()
                lines[i] = b" ".join(words) + b"\n"
        return b"".join(lines) + body

    edit.__doc__ = f"Duplicate, remove, swap or renumber a header line (up to {marker!r})."
    return edit


def _set_keyword(marker: bytes, keywords: tuple[bytes, ...], values: tuple[str, ...]) -> Mutator:
    def setter(data: bytes, rng: random.Random) -> bytes:
        lines, body = _split_header(data, marker)
        key = rng.choice(keywords)
        hits = [i for i, ln in enumerate(lines)
                if ln.split()[:1] == [key] and len(ln.split()) > 1]
        if not hits:
            return data
        i = rng.choice(hits)
        words = lines[i].split()
        words[rng.randrange(1, len(words))] = rng.choice(values).encode()
        lines[i] = b" ".join(words) + b"\n"
        return b"".join(lines) + body

    setter.__doc__ = f"Set a word of a {'/'.join(k.decode() for k in keywords)} line."
    return setter


ply_lines = _edit_lines(b"end_header")
ply_counts = _set_keyword(b"end_header", (b"element",), _TEXT_NUMBERS)
ply_types = _set_keyword(b"end_header", (b"property", b"format"),
                         ("x", "y", "z", "uchar", "double", "list", "ascii", "binary_big_endian",
                          "float128", "int"))
pcd_lines = _edit_lines(b"DATA")
pcd_counts = _set_keyword(b"DATA", (b"POINTS", b"WIDTH", b"HEIGHT", b"COUNT", b"SIZE"),
                          _TEXT_NUMBERS)
pcd_types = _set_keyword(b"DATA", (b"FIELDS", b"TYPE", b"DATA"),
                         ("x", "y", "z", "_", "F", "U", "I", "D", "ascii", "binary",
                          "binary_compressed"))
text_lines = _edit_lines(b"\n")


def text_rows(data: bytes, rng: random.Random) -> bytes:
    """A data row duplicated, removed, commented out, given a NaN, an extra value or garbage."""
    lines = data.splitlines(keepends=True)
    if not lines:
        return data
    i = rng.randrange(len(lines))
    lines[i] = rng.choice((lines[i] * 2, b"", b"#" + lines[i], b"nan " + lines[i],
                           lines[i].rstrip(b"\n") + b" 1e400 7\n", b"\x00\xff garbage\n",
                           b"1,2\n", b"  \n"))
    return b"".join(lines)


def npy_header(data: bytes, rng: random.Random) -> bytes:
    """The .npy header dictionary rewritten: shape, dtype or order set to odd values, or its
    text garbled (unbalanced brackets and quotes)."""
    if not data.startswith(b"\x93NUMPY") or len(data) < 10:
        return data
    size_width = 2 if data[6] == 1 else 4
    start = 8 + size_width
    length = int.from_bytes(data[8:start], "little")
    text, body = data[start : start + length].decode("latin1"), data[start + length:]
    choice = rng.randrange(4)
    if choice == 0:
        shape = rng.choice(("(1099511627776, 3)", "(-1, 3)", "(0, 3)", "(3,)", "(2, 2, 3)",
                            "(4294967296,)", "(10, 3)", "()", "(9223372036854775807, 2)"))
        text = _replace_value(text, "shape", shape)
    elif choice == 1:
        descr = rng.choice(("'<f8'", "'|O'", "'<U4'", "'|V8'", "'|S0'", "'<c16'", "'|b1'",
                            "[('x', '<f8', (2,)), ('y', '<f8'), ('z', '<f8')]",
                            "[('x', '<f8'), ('y', '<f8'), ('z', 'S4')]",
                            "[('x', '<f8'), ('y', '<f8'), ('z', '<f8'), ('n', '|V4')]",
                            "[('x', '<f8'), ('y', '<f8'), ('z', [('a', '<f4')])]",
                            "('<f8', (3,))", "[]"))
        text = _replace_value(text, "descr", descr)
    elif choice == 2:
        text = _replace_value(text, "fortran_order", rng.choice(("True", "False", "1", "None")))
    else:
        pos = rng.randrange(len(text)) if text else 0
        text = text[:pos] + rng.choice(("(", "[", "'", '"""', "{", "\\", "#")) + text[pos:]
    header = text.encode("latin1")
    if rng.random() < 0.8:  # keep the length field consistent most of the time
        header = _npy_padded(header.rstrip(b"\n "), start)
        length = len(header)
    return data[:8] + (length % 2 ** (8 * size_width)).to_bytes(size_width, "little") + header + body


def _npy_padded(header: bytes, start: int) -> bytes:
    """A .npy header dictionary padded with spaces and a line break to a multiple of 64."""
    return header + b" " * (-(start + len(header) + 1) % 64) + b"\n"


def _replace_value(text: str, key: str, value: str) -> str:
    start = text.find(f"'{key}':")
    if start < 0:
        return text
    start += len(key) + 3
    depth, end = 0, start
    while end < len(text):
        ch = text[end]
        depth += ch in "([{"
        depth -= ch in ")]}"
        if depth < 0 or (depth == 0 and ch == ","):
            break
        end += 1
    return text[:start] + " " + value + text[end:]


TARGETED: dict[str, tuple[Mutator, ...]] = {
    "las": (las_field, las_field, las_double),
    "laz": (las_field, las_field, las_double, laz_chunk_start, laz_chunk_start),
    "ply": (ply_lines, ply_counts, ply_types),
    "pcd": (pcd_lines, pcd_counts, pcd_types, text_rows),
    "npy": (npy_header,),
    "xyz": (text_lines, text_rows),
    "csv": (text_lines, text_rows),
    "txt": (text_lines, text_rows),
}


def mutate(data: bytes, fmt: str, rng: random.Random) -> bytes:
    """One to three mutators, targeted ones (``fmt``'s) as often as generic ones."""
    for _ in range(rng.choice((1, 1, 2, 3))):
        pool = TARGETED[fmt] if rng.random() < 0.5 else GENERIC
        data = rng.choice(pool)(data, rng)
    return data


# --------------------------------------------------------------------------------------------
# Hand-made cases: one per failure class the readers were hardened against


def _las_set(data: bytes, changes: list[tuple[int, int, int]]) -> bytes:
    for pos, width, value in changes:
        data = _put_int(data, pos, width, value)
    return data


def _laz_chunk_count(data: bytes, n_chunks: int) -> bytes:
    point_offset = struct.unpack_from("<I", data, 96)[0]
    table = struct.unpack_from("<q", data, point_offset)[0]
    return _put_int(data, table + 4, 4, n_chunks)


def _vlr_body(data: bytes, user: bytes, record: int) -> int:
    return next(body for u, r, body, _ in vlr_bodies(data) if (u, r) == (user, record))


def _extra_bytes_type(data: bytes, data_type: int, size: int) -> bytes:
    """The first extra dimension given ``data_type`` and ``size`` (its "options" byte)."""
    body = _vlr_body(data, b"LASF_Spec", 4)
    return _las_set(data, [(body + 2, 1, data_type), (body + 3, 1, size)])


def _npy_with_header(text: str, body: bytes = b"") -> bytes:
    header = _npy_padded(text.encode("latin1"), 10)
    return b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + body


def _npy_structured(descr: str, shape: str, itemsize: int, n: int) -> bytes:
    body = bytes(itemsize * n)
    return _npy_with_header(f"{{'descr': {descr}, 'fortran_order': False, 'shape': {shape}, }}",
                            body)


_PLY_HEAD = "ply\nformat binary_little_endian 1.0\n"
_XYZ_PROPS = "property double x\nproperty double y\nproperty double z\n"
_PCD_HEAD = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"


def handmade_cases(bases: dict[str, bytes]) -> dict[str, tuple[str, bytes, int]]:
    """``name -> (suffix, bytes, sparse size)`` of the hand-made hostile inputs.

    ``bases`` holds the generated corpus files by name (:func:`write_corpus`); a non-zero sparse
    size means the file is extended with a hole to that many bytes.
    """
    laz, las = bases["gen_12_pf3.laz"], bases["gen_12_pf0.las"]
    laz14, las_extra = bases["gen_14_pf7_extra.laz"], bases["gen_14_pf6_extra.las"]
    points = np.arange(30, dtype="<f8").tobytes()
    return {
        "laz_chunk_table_68GB": (".laz", _laz_chunk_count(laz, 2**32 - 1), 0),
        "laz_chunk_table_3GB": (".laz", _laz_chunk_count(laz14, 2**28 - 1), 0),
        "laz_chunk_table_offset_past_end": (".laz", _put_int(
            laz, struct.unpack_from("<I", laz, 96)[0], 8, 2**40), 0),
        "laz_chunk_size_0": (".laz", _put_int(
            laz, _vlr_body(laz, b"laszip encoded", 22204) + 12, 4, 0), 0),
        "laz_layer_size_4GB": (".laz", _put_int(
            laz14, struct.unpack_from("<I", laz14, 96)[0] + 8
            + struct.unpack_from("<H", laz14, 105)[0] + 4, 4, 2**32 - 1), 0),
        "las_vlr_count_hang": (".las", _put_int(las_extra, 100, 4, 2**32 - 1), 0),
        "laz_vlr_count_hang": (".laz", _put_int(laz, 100, 4, 2**32 - 1), 0),
        "las_creation_date_overflow": (".las", _las_set(las, [(90, 2, 0xFFFF), (92, 2, 9999)]), 0),
        "las_point_offset_4GB": (".las", _put_int(las, 96, 4, 2**32 - 1), 0),
        "las_zero_sized_extra_dim": (".las", _extra_bytes_type(las_extra, 0, 0), 0),
        "las_scale_0": (".las", _put_double(las, 131, 0.0), 0),
        "las_extra_dim_scale_0": (".las", _put_double(_put_int(
            las_extra, _vlr_body(las_extra, b"LASF_Spec", 4) + 3, 1, 8),
            _vlr_body(las_extra, b"LASF_Spec", 4) + 112, 0.0), 0),
        "las_point_count_huge": (".las", _put_int(las, 107, 4, 2**32 - 1), 0),
        "las14_point_count_huge": (".las", _put_int(las_extra, 247, 8, 2**63), 0),
        "las_evlr_count_hang": (".las", _las_set(las_extra, [(235, 8, 375), (243, 4, 2**32 - 1)]),
                                0),
        "npy_token_error": (".npy", _npy_with_header(
            "{'descr': '<f8', 'fortran_order': False, 'shape': ((10, 3), }", points * 10), 0),
        "npy_shape_2e40": (".npy", _npy_with_header(
            "{'descr': '<f8', 'fortran_order': False, 'shape': (1099511627776, 3), }", points), 0),
        "npy_negative_shape": (".npy", _npy_with_header(
            "{'descr': '<f8', 'fortran_order': False, 'shape': (-1, 3), }", points), 0),
        "npy_subarray_x": (".npy", _npy_structured(
            "[('x', '<f8', (2,)), ('y', '<f8'), ('z', '<f8')]", "(10,)", 32, 10), 0),
        "npy_string_field": (".npy", _npy_structured(
            "[('x', '<f8'), ('y', '<f8'), ('z', '<f8'), ('name', 'S4')]", "(10,)", 28, 10), 0),
        "npy_void_field": (".npy", _npy_structured(
            "[('x', '<f8'), ('y', '<f8'), ('z', '<f8'), ('raw', '|V4')]", "(10,)", 28, 10), 0),
        "npy_2d_structured": (".npy", _npy_structured(
            "[('x', '<f8'), ('y', '<f8'), ('z', '<f8')]", "(5, 2)", 24, 10), 0),
        "npy_object": (".npy", _npy_with_header(
            "{'descr': '|O', 'fortran_order': False, 'shape': (10, 3), }", points), 0),
        "ply_duplicate_x": (".ply", (_PLY_HEAD + "element vertex 1\n" + _XYZ_PROPS
                                     + "property double x\nend_header\n").encode() + bytes(32), 0),
        "ply_negative_count": (".ply", (_PLY_HEAD + "element vertex -3\n" + _XYZ_PROPS
                                        + "end_header\n").encode() + points, 0),
        "ply_vertex_count_minus_1": (".ply", (_PLY_HEAD + "element vertex -1\n" + _XYZ_PROPS
                                              + "end_header\n").encode() + points, 0),
        "ply_element_before_vertex_minus_5": (".ply", (
            _PLY_HEAD + "element face -5\nproperty uchar a\nelement vertex 2\n" + _XYZ_PROPS
            + "end_header\n").encode() + points, 0),
        "pcd_ascii_hash_rows": (".pcd", (_PCD_HEAD + "COUNT 1 1 1\nPOINTS 3\nDATA ascii\n"
                                         "1 2 3\n# 4 5 6\n#\n7 8 9\n").encode(), 0),
        "pcd_count_3_on_x": (".pcd", (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
                                      b"COUNT 3 1 1\nPOINTS 2\nDATA binary\n")
                             + bytes(40), 0),
        "pcd_points_minus_1": (".pcd", (_PCD_HEAD + "COUNT 1 1 1\nPOINTS -1\nDATA ascii\n"
                                        "1 2 3\n4 5 6\n").encode(), 0),
        "pcd_duplicate_field": (".pcd", (b"VERSION 0.7\nFIELDS x y z x\nSIZE 4 4 4 4\n"
                                         b"TYPE F F F F\nCOUNT 1 1 1 1\nPOINTS 1\nDATA binary\n")
 + bytes(16), 0),
        "pcd_lzf_bomb": (".pcd", (_PCD_HEAD + "COUNT 1 1 1\nPOINTS 100000000\n"
                                  "DATA binary_compressed\n").encode()
                         + struct.pack("<II", 8, 1_200_000_000) + bytes([0, 1, 0xE0, 0xFF, 0]), 0),
        "xyz_sparse_4GiB": (".xyz", b"1 2 3\n4 5 6\n", SPARSE_BYTES),
        "xyz_long_line": (".xyz", b"1 2 3 " * 200_000, 0),
        "csv_sparse_4GiB": (".csv", b"x,y,z\n", SPARSE_BYTES),
        "ply_ascii_sparse_4GiB": (".ply", b"ply\nformat ascii 1.0\nelement vertex 100000000\n"
                                  + _XYZ_PROPS.encode() + b"end_header\n", SPARSE_BYTES),
        "pcd_ascii_sparse_4GiB": (".pcd", (_PCD_HEAD + "COUNT 1 1 1\nPOINTS 100000000\n"
                                           "DATA ascii\n").encode(), SPARSE_BYTES),
        "pcd_binary_sparse_4GiB": (".pcd", (_PCD_HEAD + "COUNT 1 1 1\nPOINTS 1000\n"
                                            "DATA binary\n").encode(), SPARSE_BYTES),
    }


# --------------------------------------------------------------------------------------------
# Reading one input (in a child process)


def write_input(path: Path, data: bytes, sparse: int = 0) -> None:
    """Write ``data`` to ``path``, extended with a hole to ``sparse`` bytes when non-zero."""
    with path.open("wb") as f:
        f.write(data)
        if sparse:
            f.truncate(sparse)


def classify(path: Path) -> tuple[str, str]:
    """``(outcome, detail)`` of reading ``path`` with :func:`macif.io.read_cloud`."""
    from macif.errors import MacifError
    from macif.io import read_cloud

    try:
        cloud = read_cloud(path)
    except MacifError as exc:
        message = str(exc)
        if not message or "\n" in message:
            return "multiline_error", repr(message)[:200]
        return "clean_error", message[:200]
    except MemoryError as exc:
        return "memory", repr(exc)[:200]
    except BaseException as exc:  # a panic, a warning as error, any other exception
        if isinstance(exc, KeyboardInterrupt):
            raise
        return f"other_exception:{type(exc).__name__}", repr(exc)[:200].replace("\n", " ")
    if len(cloud) and np.isfinite(cloud.xyz).all() and np.isfinite(cloud.offset).all():
        return "read", str(len(cloud))
    return "bad_read", f"{len(cloud)} points, finite: {bool(np.isfinite(cloud.xyz).all())}"


class Cases:
    """Case ``i`` of a run: hand-made cases first, then mutated base files (deterministic in
    ``seed`` and ``i``)."""

    def __init__(self, corpus: Path, seed: int) -> None:
        self.seed = seed
        self.bases = {p.name: p.read_bytes() for p in sorted(corpus.iterdir()) if p.is_file()}
        self.handmade = sorted(handmade_cases(self.bases).items())
        self.names = sorted(self.bases)

    def get(self, i: int) -> tuple[str, str, bytes, int]:
        """``(format label, suffix, bytes, sparse size)`` of case ``i``."""
        if i < len(self.handmade):
            name, (suffix, data, sparse) = self.handmade[i]
            return f"handmade:{suffix[1:]}", suffix, data, sparse
        rng = random.Random(f"{self.seed}:{i}")
        name = rng.choice(self.names)
        fmt = name.rsplit(".", 1)[1]
        return fmt, "." + fmt, mutate(self.bases[name], fmt, rng), 0


def child_main(corpus: Path, seed: int, scratch: Path) -> None:
    """Read the case numbers from stdin; for each, print ``S i`` before and ``R i outcome
    detail`` after reading it (flushed, so the parent knows which input killed a child)."""
    import resource
    import warnings

    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE_BYTES, ADDRESS_SPACE_BYTES))
    warnings.simplefilter("error")
    cases = Cases(corpus, seed)
    for line in sys.stdin:
        i = int(line)
        _, suffix, data, sparse = cases.get(i)
        path = scratch / f"input{suffix}"
        write_input(path, data, sparse)
        print(f"S {i}", flush=True)
        outcome, detail = classify(path)
        print(f"R {i} {outcome} {detail}", flush=True)
        path.unlink()


# --------------------------------------------------------------------------------------------
# The parent: children in batches, outcomes, examples


def _run_batch(ids: list[int], args: argparse.Namespace, corpus: Path,
               results: dict[int, tuple[str, str]]) -> None:
    """Read ``ids`` in child processes; a child that dies or hangs is replaced."""
    pending = list(ids)
    stalls = 0
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1] / "src"),
                                           os.environ.get("PYTHONPATH", "")]))
    while pending:
        with tempfile.TemporaryDirectory(prefix="fuzz_child_") as scratch:
            log = Path(scratch) / "stderr.log"
            with log.open("w") as err:  # lazrs prints a backtrace on its aborts
                proc = subprocess.Popen(
                    [sys.executable, __file__, "--child", "--corpus", str(corpus), "--seed",
                     str(args.seed), "--scratch", scratch],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, text=True, env=env)
            assert proc.stdin is not None and proc.stdout is not None
            proc.stdin.write("".join(f"{i}\n" for i in pending))
            proc.stdin.close()
            current = None
            sel = selectors.DefaultSelector()
            sel.register(proc.stdout, selectors.EVENT_READ)
            deadline = time.monotonic() + args.timeout + 30  # the first case pays the imports
            while True:
                if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
                    proc.kill()
                    proc.wait()
                    if current is None:  # stuck between reads (a loaded machine): restart
                        stalls += 1
                        if stalls > 2:
                            raise RuntimeError("fuzz children stall outside a read: "
                                               + log.read_text()[-2000:])
                        break
                    results[current] = ("hang", f"no answer in {args.timeout} s")
                    pending.remove(current)
                    break
                line = proc.stdout.readline()
                if not line:  # the child is gone
                    rc = proc.wait()
                    if current is not None:
                        results[current] = (f"abort:{-rc if rc < 0 else rc}",
                                            f"exit status {rc}")
                        pending.remove(current)
                    elif pending:
                        raise RuntimeError(f"a fuzz child failed outside a read (status {rc}): "
                                           + log.read_text()[-2000:])
                    break
                tag, i_text, *rest = line.rstrip("\n").split(" ", 3)
                deadline = time.monotonic() + args.timeout
                if tag == "S":
                    current = int(i_text)
                else:
                    results[int(i_text)] = (rest[0], rest[1] if len(rest) > 1 else "")
                    pending.remove(int(i_text))
                    current = None
            sel.close()
            proc.stdout.close()


def _batches(n: int, size: int) -> Iterator[list[int]]:
    for start in range(0, n, size):
        yield list(range(start, min(n, start + size)))


def run(args: argparse.Namespace) -> int:
    """Fuzz, print the table, write examples; 1 when an input is outside the contract."""
    work = Path(tempfile.mkdtemp(prefix="fuzz_readers_"))
    corpus = work / "corpus"
    shared = SHARED if SHARED.is_dir() else None
    if shared is None:
        print(f"{SHARED} not found: generated files only")
    xyz = synthetic_points(args.points, args.seed)
    write_corpus(corpus, xyz, shared=shared, n_shared=args.points)
    cases = Cases(corpus, args.seed)
    n = len(cases.handmade) + args.n
    results: dict[int, tuple[str, str]] = {}
    queue = collections.deque(_batches(n, args.batch))
    lock = threading.Lock()
    started = time.monotonic()

    def worker() -> None:
        while True:
            with lock:
                if not queue:
                    return
                batch = queue.popleft()
                report = len(queue) % 20 == 0
            _run_batch(batch, args, corpus, results)
            if report:
                print(f"  {len(results)} / {n} inputs, {time.monotonic() - started:.0f} s",
                      flush=True)

    threads = [threading.Thread(target=worker) for _ in range(args.workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.monotonic() - started
    status = _report(cases, results, elapsed, args)
    if len(results) < n:
        print(f"{n - len(results)} inputs not read: a harness error (see above)")
        return 1
    return status


def _report(cases: Cases, results: dict[int, tuple[str, str]], elapsed: float,
            args: argparse.Namespace) -> int:
    table: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    examples: dict[str, list[int]] = collections.defaultdict(list)
    for i, (outcome, _) in sorted(results.items()):
        fmt = cases.get(i)[0]
        table[fmt][outcome] += 1
        if outcome.split(":")[0] in BAD_OUTCOMES:
            examples[outcome].append(i)
    outcomes = sorted({o for c in table.values() for o in c})
    width = max(len(o) for o in outcomes) + 2
    print(f"\n{len(results)} inputs in {elapsed:.0f} s ({len(results) / elapsed:.0f}/s), "
          f"seed {args.seed}, {args.workers} workers")
    print("format".ljust(14) + "inputs".rjust(9) + "".join(o.rjust(width) for o in outcomes))
    for fmt in sorted(table):
        row = table[fmt]
        print(fmt.ljust(14) + str(sum(row.values())).rjust(9)
              + "".join(str(row[o]).rjust(width) for o in outcomes))
    total = collections.Counter(o for _, (o, _) in results.items())
    print("total".ljust(14) + str(len(results)).rjust(9)
          + "".join(str(total[o]).rjust(width) for o in outcomes))
    if not examples:
        print("every input inside the contract (read or clean_error)")
        return 0
    out = Path(args.out)
    for outcome, ids in examples.items():
        folder = out / outcome.replace(":", "_")
        folder.mkdir(parents=True, exist_ok=True)
        for i in ids[: args.examples]:
            fmt, suffix, data, sparse = cases.get(i)
            write_input(folder / f"case_{i}{suffix}", data, sparse)
            print(f"{outcome}: case {i} ({fmt}): {results[i][1]}")
    print(f"examples in {out}")
    return 1


def main() -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=2000, help="mutated inputs (after hand-made)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--points", type=int, default=2000, help="points of each base file")
    parser.add_argument("--batch", type=int, default=500, help="inputs per child process")
    parser.add_argument("--timeout", type=float, default=20.0, help="seconds per input")
    parser.add_argument("--examples", type=int, default=5, help="inputs kept per bad outcome")
    parser.add_argument("--out", default="fuzz_examples", help="folder of the bad inputs")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--corpus", help=argparse.SUPPRESS)
    parser.add_argument("--scratch", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child_main(Path(args.corpus), args.seed, Path(args.scratch))
        return 0
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
