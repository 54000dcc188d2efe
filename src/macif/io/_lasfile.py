"""Structure checks of a LAS/LAZ file, from its bytes, before laspy reads it or lazrs builds a
decompressor.

laspy trusts the header's counts and offsets (a VLR count of 2**32 - 1 loops past the end of
the file; a point-data offset of 2**32 - 1 reads 4 GB), and lazrs allocates what a corrupt LAZ
file declares (a chunk table of up to 68 GB, a chunk of 2**32 - 1 points, a 4 GB layer): an
allocation failure there aborts the process, which no ``except`` catches. So every count, offset
and size that decides a read or an allocation is checked here against the file's size first.
The chunk table's entries are arithmetic coded: lazrs's chunk-table reader decodes them, once
their count fits the file. What passes allocates at most a few times the file's size, plus one
chunk of :data:`MAX_CHUNK_BYTES`.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import lazrs

from .._validation import MAX_COORDINATE_M
from ..errors import InvalidInputError, UnsupportedFormatError
from ._common import one_line

#: Size of a point record without extra bytes, bytes, by point format 0-10 (ASPRS LAS 1.4 R15).
_RECORD_SIZES = (20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67)
#: Smallest public header of LAS 1.0-1.4, bytes, by minor version.
_HEADER_SIZES = (227, 227, 227, 235, 375)
_VLR_HEADER = struct.Struct("<H16sHH32s")  # reserved, user id, record id, length, description
_EVLR_HEADER = struct.Struct("<H16sHQ32s")
_LASZIP_VLR = struct.Struct("<HHBBHIIqqH")  # the fixed part of the "laszip encoder" VLR
_LASZIP_ITEM = struct.Struct("<HHH")  # item type, size, version
_EXTRA_BYTES_RECORD = 192
#: Offset of the first scale in an extra-bytes descriptor, and the option bit that applies it.
_EXTRA_SCALE = 112
_EXTRA_SCALE_BIT = 8
#: LAZ compressors lazrs decompresses: point-wise chunked (2) and layered chunked (3).
_CHUNKED_COMPRESSORS = (2, 3)
_VARIABLE_CHUNK_SIZE = 0xFFFFFFFF
_LAYERED = 3
#: Layers of the LAS 1.4 LASzip items: point (10), RGB (11), RGB + NIR (12), wave packet (13);
#: extra bytes (14) have one layer per byte.
_LAYERS = {10: 9, 11: 1, 12: 2, 13: 1}
_BYTE14 = 14
#: Largest decompressed LAZ chunk accepted, bytes: lazrs allocates a whole chunk's points at once.
#: LASzip writes 50 000 points a chunk (3.4 MB at 67 bytes a point); this allows 75x that.
MAX_CHUNK_BYTES = 1 << 28


@dataclass(frozen=True)
class _Header:
    """The fields of a LAS public header that decide what a reader reads."""

    minor: int
    header_size: int
    point_offset: int
    n_vlrs: int
    point_format: int
    record_length: int
    point_count: int
    scales: tuple[float, float, float]
    offsets: tuple[float, float, float]
    bounds: tuple[float, ...]
    evlr_start: int
    n_evlrs: int


def corrupt_las(path: Path, problem: object) -> InvalidInputError:
    """The error of a broken LAS/LAZ file: the file, the ``problem``, the fix."""
    return InvalidInputError(
        f"{path}: corrupt or truncated LAS/LAZ ({one_line(problem)}); re-export it"
    )


def _read_exact(f: BinaryIO, offset: int, size: int, path: Path, what: str) -> bytes:
    f.seek(offset)
    data = f.read(size)
    if len(data) != size:
        raise corrupt_las(path, f"{what} at byte {offset} lies beyond the file's end")
    return data


def _parse_header(f: BinaryIO, path: Path) -> _Header:
    raw = _read_exact(f, 0, 227, path, "the public header")
    if raw[:4] != b"LASF":
        raise UnsupportedFormatError(f"{path}: not a LAS/LAZ file (no LASF signature); "
                                     "check the file or its extension")
    major, minor = raw[24], raw[25]
    if major != 1 or minor > 4:
        raise UnsupportedFormatError(f"{path}: LAS version {major}.{minor} is not supported "
                                     "(1.0-1.4); convert it (e.g. las2las -set_version 1.4)")
    header_size, point_offset, n_vlrs, point_format, record_length, legacy_count = (
        struct.unpack_from("<HIIBHI", raw, 94))
    doubles = struct.unpack_from("<12d", raw, 131)
    evlr_start = n_evlrs = 0
    point_count = legacy_count
    if minor >= 4:
        evlr_start, n_evlrs, point_count = struct.unpack(
            "<QIQ", _read_exact(f, 235, 20, path, "the LAS 1.4 header fields"))
    return _Header(minor, header_size, point_offset, n_vlrs, point_format, record_length,
                   point_count, doubles[0:3], doubles[3:6], doubles[6:12], evlr_start, n_evlrs)


def _check_header(h: _Header, path: Path, file_size: int) -> None:
    """Sizes and offsets within the file, finite non-zero scales, bounds within reach, a point
    format laspy reads with a record long enough for it."""
    if not _HEADER_SIZES[h.minor] <= h.header_size <= h.point_offset <= file_size:
        raise corrupt_las(path, f"header size {h.header_size} and point-data offset "
                             f"{h.point_offset} do not fit a {file_size}-byte LAS 1.{h.minor} file")
    if not all(math.isfinite(v) for v in (*h.scales, *h.offsets, *h.bounds)) or max(
        abs(v) for v in h.bounds
    ) > MAX_COORDINATE_M:
        raise corrupt_las(path, "the header's scales, offsets or bounds are not finite, or the "
                                f"bounds exceed {MAX_COORDINATE_M:.3g} m")
    if any(s == 0 for s in h.scales):
        raise corrupt_las(path, f"coordinate scale {list(h.scales)} holds 0 (every point would "
                             "fall on one spot)")
    point_format = h.point_format & 0x3F
    if point_format >= len(_RECORD_SIZES):
        raise UnsupportedFormatError(f"{path}: LAS point format {point_format} is not "
                                     "supported (0-10); convert it with las2las")
    if h.record_length < _RECORD_SIZES[point_format]:
        raise corrupt_las(path, f"point record length {h.record_length} is below the "
                             f"{_RECORD_SIZES[point_format]} bytes of point format {point_format}")


def _vlrs(f: BinaryIO, h: _Header, path: Path, file_size: int) -> dict[tuple[str, int], bytes]:
    """The VLRs' payloads by (user id, record id), each checked to end before the points, then
    the EVLRs' extents."""
    found: dict[tuple[str, int], bytes] = {}
    pos = h.header_size
    for i in range(h.n_vlrs):  # each VLR takes >= 54 bytes: the loop ends at the point data
        if pos + _VLR_HEADER.size > h.point_offset:
            raise corrupt_las(path, f"the header declares {h.n_vlrs} VLRs, VLR {i + 1} starts "
                                 "past the point data")
        _, user, record, length, _ = _VLR_HEADER.unpack(
            _read_exact(f, pos, _VLR_HEADER.size, path, "a VLR"))
        pos += _VLR_HEADER.size
        if pos + length > h.point_offset:
            raise corrupt_las(path, f"VLR {i + 1} ({length} bytes) runs past the point data")
        found[(user.split(b"\0")[0].decode("ascii", "replace"), record)] = _read_exact(
            f, pos, length, path, "a VLR")
        pos += length
    pos = h.evlr_start
    for i in range(h.n_evlrs):  # each EVLR takes >= 60 bytes: the loop ends at the file's end
        length = _EVLR_HEADER.unpack(_read_exact(f, pos, _EVLR_HEADER.size, path, "an EVLR"))[3]
        pos += _EVLR_HEADER.size + length
        if pos > file_size:
            raise corrupt_las(path, f"EVLR {i + 1} of {h.n_evlrs} runs past the file's end")
    return found


def _check_extra_bytes(payload: bytes, path: Path) -> None:
    """Extra-bytes descriptors laspy divides by (an undocumented type of size 0) or cannot fit."""
    if len(payload) % _EXTRA_BYTES_RECORD:
        raise corrupt_las(path, f"extra-bytes VLR of {len(payload)} bytes, not a multiple of 192")
    for start in range(0, len(payload), _EXTRA_BYTES_RECORD):
        data_type, options = payload[start + 2], payload[start + 3]
        if data_type > 30 or (data_type == 0 and options == 0):
            raise corrupt_las(path, f"extra dimension {start // _EXTRA_BYTES_RECORD + 1} has "
                                 f"data type {data_type} with size {options}")
        scale = struct.unpack_from("<d", payload, start + _EXTRA_SCALE)[0]
        if data_type and options & _EXTRA_SCALE_BIT and not (math.isfinite(scale) and scale):
            raise corrupt_las(path, f"extra dimension {start // _EXTRA_BYTES_RECORD + 1} has "
                                 f"scale {scale} (every value would be the offset)")


def _check_laz(f: BinaryIO, payload: bytes | None, h: _Header, path: Path,
               file_size: int) -> None:
    """The LASzip VLR, the chunk table's offset, entry count and entries, the largest chunk and
    (layered files) each chunk's layer sizes: everything lazrs allocates by."""
    if payload is None or len(payload) < _LASZIP_VLR.size:
        raise corrupt_las(path, "compressed points without a valid LASzip VLR")
    compressor, _, _, _, _, _, chunk_size, _, _, n_items = _LASZIP_VLR.unpack_from(payload)
    if len(payload) != _LASZIP_VLR.size + n_items * _LASZIP_ITEM.size or n_items == 0:
        raise corrupt_las(path, f"LASzip VLR of {len(payload)} bytes for {n_items} items")
    if compressor not in _CHUNKED_COMPRESSORS or chunk_size == 0:
        raise corrupt_las(path, f"LASzip compressor {compressor} with chunk size {chunk_size}")
    items = [_LASZIP_ITEM.unpack_from(payload, _LASZIP_VLR.size + i * _LASZIP_ITEM.size)
             for i in range(n_items)]
    item_bytes = sum(size for _, size, _ in items)
    if item_bytes != h.record_length:
        raise corrupt_las(path, f"LASzip items of {item_bytes} bytes for {h.record_length}-byte "
                             "point records")
    if h.point_count == 0:
        return
    table = struct.unpack("<q", _read_exact(f, h.point_offset, 8, path, "the chunk table offset"))[0]
    if table == -1:  # written by a streaming LASzip: the offset is the file's last 8 bytes
        table = struct.unpack("<q", _read_exact(f, file_size - 8, 8, path, "the chunk table"))[0]
    if not h.point_offset + 8 <= table <= file_size - 8:
        raise corrupt_las(path, f"chunk table offset {table} lies outside the file's "
                             f"{file_size} bytes")
    _, n_chunks = struct.unpack("<II", _read_exact(f, table, 8, path, "the chunk table"))
    # lazrs allocates 16 bytes per chunk entry; every chunk takes >= 1 byte of point data.
    if not 1 <= n_chunks <= table - h.point_offset - 8:
        raise corrupt_las(path, f"chunk table claims {n_chunks} chunks in "
                             f"{table - h.point_offset - 8} bytes of point data")
    if chunk_size != _VARIABLE_CHUNK_SIZE and n_chunks * chunk_size < h.point_count:
        raise corrupt_las(path, f"{n_chunks} chunks of {chunk_size} points cannot hold the "
                             f"{h.point_count} points the header declares")
    # The entries are arithmetic coded: lazrs decodes them (its allocation is now bounded by
    # the count checked above); its decompressors then allocate each chunk's byte count.
    f.seek(h.point_offset)
    try:
        entries = lazrs.read_chunk_table(f, lazrs.LazVlr(payload))
    except (lazrs.LazrsError, OSError, ValueError) as exc:
        raise corrupt_las(path, f"unreadable chunk table ({one_line(exc)})") from None
    n_bytes = sum(size for _, size in entries)
    if n_bytes > table - h.point_offset - 8 or min(size for _, size in entries) < 1:
        raise corrupt_las(path, f"chunk table claims {n_bytes} bytes of chunks, "
                             f"{table - h.point_offset - 8} lie before it")
    largest = chunk_size if chunk_size != _VARIABLE_CHUNK_SIZE else max(n for n, _ in entries)
    if largest * h.record_length > MAX_CHUNK_BYTES:
        raise corrupt_las(path, f"a chunk of {largest} points of {h.record_length} bytes, "
                             f"beyond the {MAX_CHUNK_BYTES} bytes accepted")
    if compressor == _LAYERED:
        _check_layers(f, h, items, entries, path)


def _check_layers(f: BinaryIO, h: _Header, items: list[tuple[int, int, int]],
                  entries: list[tuple[int, int]], path: Path) -> None:
    """Each layered chunk's layer sizes (lazrs allocates each) against the chunk's bytes.

    A layered chunk holds its first point raw, its point count (u32), one u32 size per layer of
    every item, then the layers.
    """
    n_layers = sum(_LAYERS.get(kind, size if kind == _BYTE14 else 0) for kind, size, _ in items)
    head = h.record_length + 4 + 4 * n_layers
    pos = h.point_offset + 8
    for i, (_, size) in enumerate(entries):
        raw = _read_exact(f, pos, head, path, f"chunk {i + 1}'s layer sizes")
        layers = struct.unpack_from(f"<{n_layers}I", raw, h.record_length + 4)
        if head + sum(layers) > size:
            raise corrupt_las(path, f"chunk {i + 1} claims layers of {sum(layers)} bytes in "
                                    f"{size} bytes")
        pos += size


def check_las_structure(path: Path) -> None:
    """Refuse a LAS/LAZ file whose header, VLRs, EVLRs or LAZ chunk table do not fit its size.

    Parameters
    ----------
    path : Path
        A .las or .laz file.

    Raises
    ------
    InvalidInputError
        A count, offset or size points past the file's end, a scale is 0 or a header number is
        not finite: ``"corrupt or truncated LAS/LAZ file ...; re-export it"``.
    UnsupportedFormatError
        Not a LAS file, or a LAS version or point format laspy does not read.
    """
    file_size = path.stat().st_size
    with path.open("rb") as f:
        h = _parse_header(f, path)
        _check_header(h, path, file_size)
        vlrs = _vlrs(f, h, path, file_size)
        if ("LASF_Spec", 4) in vlrs:
            _check_extra_bytes(vlrs[("LASF_Spec", 4)], path)
        if h.point_format & 0xC0 == 0x80:  # bit 7 without bit 6, as laspy: compressed points
            _check_laz(f, vlrs.get(("laszip encoded", 22204)), h, path, file_size)
        elif h.point_count * h.record_length > file_size - h.point_offset:
            raise corrupt_las(path, f"{h.point_count} points of {h.record_length} bytes declared, "
                                 f"{(file_size - h.point_offset) // h.record_length} present")
