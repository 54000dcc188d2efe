"""LAS/LAZ 1.0-1.4, every point format, through laspy (+ lazrs for LAZ)."""

from __future__ import annotations

import io
import logging
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import laspy
import numpy as np
from laspy.vlrs.known import (
    GeoAsciiParamsVlr,
    GeoDoubleParamsVlr,
    GeoKeyDirectoryVlr,
    WktCoordinateSystemVlr,
)

from .._arrays import column_max, column_min
from .._atomic import atomic_path
from ..cloud import PointCloud
from ..errors import InvalidInputError, MacifError
from ._common import (
    Bounds,
    check_finite,
    check_not_empty,
    check_step,
    in_window,
    local_offset,
    log_window,
    output_columns,
)
from ._crs import all_vlrs, crs_from_vlrs, epsg_code, geokey_vlr
from ._lasfile import check_las_structure, corrupt_las

logger = logging.getLogger(__name__)

#: Points per chunk when streaming a LAS/LAZ file (about 70 MB of point records for PF 6).
DEFAULT_CHUNK_SIZE = 2_000_000
#: Point format and coordinate quantum of written files without a source header (metres).
DEFAULT_POINT_FORMAT = 6
#: Points :func:`write_las` packs and compresses at a time (a multiple of LAZ's 50 000-point
#: chunks), so writing a cloud needs a few tens of MiB beyond the cloud, whatever its size.
WRITE_CHUNK_POINTS = 250_000
DEFAULT_SCALE_M = 0.001
#: LAZ layers the coordinate readers decompress (LAS 1.4 point formats 6-10 compress each field
#: on its own; other files are read whole).
_XYZ_LAYERS = laspy.DecompressionSelection.base().decompress_z()
_CRS_VLR_TYPES = (WktCoordinateSystemVlr, GeoKeyDirectoryVlr, GeoDoubleParamsVlr, GeoAsciiParamsVlr)
_INT32 = np.iinfo(np.int32)
#: What laspy raises on a broken file its header check let through (OverflowError: a creation
#: date past year 9999; ZeroDivisionError, KeyError: extra-bytes descriptors).
_LAS_ERRORS: tuple[type[BaseException], ...] = (
    laspy.errors.LaspyException,
    ValueError,
    OSError,
    EOFError,
    IndexError,
    KeyError,
    OverflowError,
    ZeroDivisionError,
)
try:
    import lazrs

    _LAS_ERRORS += (lazrs.LazrsError,)
except ImportError:  # pragma: no cover - lazrs is a core dependency
    pass


@contextmanager
def _reading(path: Path) -> Iterator[None]:
    """Check the file's structure, then turn the errors of a broken file into :func:`_corrupt`'s
    message."""
    try:
        check_las_structure(path)
        yield
    except MacifError:
        raise
    except _LAS_ERRORS as exc:
        raise corrupt_las(path, exc) from None


def _header_offset(header: laspy.LasHeader) -> np.ndarray:
    return local_offset(header.mins[0], header.mins[1], header.maxs[0], header.maxs[1])


def read_las_bounds(path: Path) -> tuple[float, float, float, float, int]:
    """``(xmin, ymin, xmax, ymax, n_points)`` from the header, file coordinates, metres."""
    with _reading(path), laspy.open(path) as reader:
        h = reader.header
        return (float(h.mins[0]), float(h.mins[1]), float(h.maxs[0]), float(h.maxs[1]),
                int(h.point_count))


def _local_xyz(chunk: laspy.ScaleAwarePointRecord, header: laspy.LasHeader) -> np.ndarray:
    """Local coordinates of a chunk straight from the integers: X * scale + (header offset -
    local offset), metres."""
    shift = np.asarray(header.offsets, dtype=np.float64) - _header_offset(header)
    scales = np.asarray(header.scales, dtype=np.float64)
    xyz = np.empty((len(chunk), 3))
    with np.errstate(over="ignore", invalid="ignore"):  # extreme scales: check_finite refuses
        for i, d in enumerate("XYZ"):
            np.multiply(chunk[d], scales[i], out=xyz[:, i])
    xyz += shift
    return xyz


def _chunks(
    reader: laspy.LasReader, path: Path, chunk_size: int
) -> Iterator[laspy.ScaleAwarePointRecord]:
    """Every point of the file, ``chunk_size`` at a time in file order; fewer than the header
    says is a corrupt file."""
    n_read = 0
    for chunk in reader.chunk_iterator(chunk_size):
        n_read += len(chunk)
        yield chunk
    if n_read != reader.header.point_count:
        raise corrupt_las(path, f"{n_read} of {reader.header.point_count} points readable")


def read_las_xyz_slice(path: Path, *, start: int, count: int) -> np.ndarray:
    """Local coordinates of the points ``start`` to ``start + count`` of ``path`` (clipped to the
    file), read on their own: a LAZ file is decompressed from the compressed chunk holding
    ``start``."""
    with _reading(path), laspy.open(path, decompression_selection=_XYZ_LAYERS) as reader:
        n_points = reader.header.point_count
        check_not_empty(n_points, path)
        count = max(0, min(count, n_points - start))
        if count and start:
            reader.seek(start)
        points = reader.read_points(count) if count else laspy.ScaleAwarePointRecord.zeros(
            0, header=reader.header
        )
        if len(points) != count:
            raise corrupt_las(path, f"{start + len(points)} of {n_points} points readable")
        xyz = _local_xyz(points, reader.header)
        check_finite(xyz, path)
        return xyz


def read_las(path: Path, *, win: Bounds | None, chunk_size: int) -> PointCloud:
    """Stream ``path`` in chunks, keeping only the points in ``win`` (all when None)."""
    with _reading(path):
        return _read_las(path, win=win, chunk_size=chunk_size)


def _read_las(path: Path, *, win: Bounds | None, chunk_size: int) -> PointCloud:
    with laspy.open(path) as reader:
        header = reader.header
        check_not_empty(header.point_count, path)
        for axis, scale in zip("xyz", header.scales):
            check_step(float(scale), axis, f"integers of scale {float(scale):g} m", path,
                       "re-export it with a finer scale (0.001 m)")  # fmt: skip
        offset = _header_offset(header)
        names = [d for d in header.point_format.dimension_names if d not in ("X", "Y", "Z")]
        xyz_parts: list[np.ndarray] = []
        attr_parts: dict[str, list[np.ndarray]] = {name: [] for name in names}

        def take(chunk: laspy.ScaleAwarePointRecord) -> None:
            xyz = _local_xyz(chunk, header)
            check_finite(xyz, path)
            mask = None if win is None else in_window(xyz, offset, win)
            xyz_parts.append(xyz if mask is None else xyz[mask])
            for name in names:
                with np.errstate(invalid="ignore", over="ignore"):  # laspy's extra-dim scaling
                    values = np.asarray(chunk[name])
                attr_parts[name].append(values if mask is None else values[mask])

        overlaps = win is None or (
            win[0] <= header.maxs[0] and win[2] >= header.mins[0]
            and win[1] <= header.maxs[1] and win[3] >= header.mins[1]
        )
        for chunk in _chunks(reader, path, chunk_size) if overlaps else ():
            take(chunk)
        if not xyz_parts:  # a window off the file: an empty cloud with the file's fields
            take(laspy.ScaleAwarePointRecord.zeros(0, header=header))
    xyz = _join(xyz_parts)
    xyz.setflags(write=False)  # a new array: PointCloud keeps it without copying it
    attributes = {name: _join(parts) for name, parts in attr_parts.items()}
    if win is not None:
        log_window(path, len(xyz), header.point_count)
    return PointCloud(
        xyz,
        offset=offset,
        attributes=attributes,
        scale=np.array(header.scales, dtype=np.float64),
        crs_wkt=crs_from_vlrs(all_vlrs(header)),
        source=str(path),
        las_header=header,
    )


def _join(parts: list[np.ndarray]) -> np.ndarray:
    """Concatenate chunks without copying a single one (a single chunk's attributes are views
    of its records, which PointCloud copies; its coordinates are a new array)."""
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def write_las(
    cloud: PointCloud, path: Path, attributes: Mapping[str, Any] | None, *, parallel: bool = True
) -> None:
    """Write LAS 1.4 (LAZ when ``path`` ends in .laz, compressed on every core if ``parallel``);
    see :func:`macif.io.write_cloud`."""
    xyz_file, columns = output_columns(cloud, attributes, path)
    source = cloud.las_header
    point_format = source.point_format.id if source is not None else DEFAULT_POINT_FORMAT
    header = laspy.LasHeader(version="1.4", point_format=point_format)
    standard = {
        d.lower(): d for d in header.point_format.standard_dimension_names
        if d not in ("X", "Y", "Z")
    }
    extra = {name: v for name, v in columns.items() if name.lower() not in standard}
    for name, values in extra.items():
        if len(name) > 32:
            raise InvalidInputError(
                f"{path}: attribute name {name!r} is longer than the 32 bytes LAS allows; rename it"
            )
        dtype = np.float32 if values.dtype == np.float16 else values.dtype
        header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=np.dtype(dtype)))

    bounds = np.array([column_min(xyz_file), column_max(xyz_file)]) if len(xyz_file) else np.zeros((2, 3))
    mins = bounds[0]
    header.scales = np.array(source.scales) if source is not None else np.full(3, DEFAULT_SCALE_M)
    header.offsets = np.array(source.offsets) if source is not None else np.floor(mins)
    # the integers are monotonic in the coordinates: the bounds' integers tell whether all fit
    if not _fits_int32(np.round((bounds - header.offsets) / header.scales)) and source is not None:
        logger.warning("%s: points do not fit the source's LAS offsets; using the data minimum",
                       path)
        header.offsets = np.floor(mins)
    if not _fits_int32(np.round((bounds - header.offsets) / header.scales)):
        raise InvalidInputError(
            f"{path}: coordinates span more than the LAS integer range at scale "
            f"{header.scales.tolist()} m; split the cloud"
        )
    header.vlrs.extend(_crs_vlrs(source, cloud.crs_wkt, path))
    header.global_encoding.wkt = any(isinstance(v, WktCoordinateSystemVlr) for v in header.vlrs)

    for name, values in columns.items():
        dim = standard.get(name.lower())
        if dim is not None:
            _check_fits(header.point_format.dimension_by_name(dim), name, values, path)
    compress = path.suffix.lower() == ".laz"
    one_thread = compress and not parallel and laspy.LazBackend.Lazrs.is_available()
    backend = laspy.LazBackend.Lazrs if one_thread else None  # None: laspy's default, parallel
    with atomic_path(path) as tmp, _WriteSink(tmp, "wb") as sink:
        try:
            with laspy.open(
                sink, mode="w", header=header, do_compress=compress, laz_backend=backend,
                closefd=False,
            ) as out:  # fmt: skip
                # packed a chunk at a time: the records and integers of the cloud never held
                for start in range(0, len(xyz_file), WRITE_CHUNK_POINTS):
                    part = slice(start, start + WRITE_CHUNK_POINTS)
                    points = laspy.ScaleAwarePointRecord.zeros(len(xyz_file[part]), header=header)
                    ints = np.round((xyz_file[part] - header.offsets) / header.scales)
                    points.X, points.Y, points.Z = (ints[:, i].astype(np.int32) for i in range(3))
                    for name, values in columns.items():
                        points[standard.get(name.lower()) or name] = values[part]
                    out.write_points(points)
        except Exception:
            if sink.error is not None:  # what lazrs reported as "Failed to call write"
                raise sink.error from None
            raise


class _WriteSink(io.FileIO):
    """An output file that remembers the exception of a failed write or flush. lazrs calls
    them while it compresses, and reports any exception they raise as its own
    ``LazrsError('Failed to call write')`` (or ``flush``), without it: a full disk
    (``ENOSPC``), or a Ctrl-C, would be lost."""

    error: BaseException | None = None

    def write(self, data: Any) -> int | None:
        try:
            return super().write(data)
        except BaseException as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        try:
            super().flush()
        except BaseException as exc:
            self.error = exc
            raise


def _fits_int32(ints: np.ndarray) -> bool:
    return not len(ints) or bool(ints.min() >= _INT32.min and ints.max() <= _INT32.max)


def _check_fits(info: Any, name: str, values: np.ndarray, path: Path) -> None:
    """Refuse values a standard integer field would wrap or truncate (laspy casts silently).
    Values whose dtype casts safely into the field's (e.g. the source's own fields) fit."""
    if info.kind == laspy.DimensionKind.FloatingPoint or not len(values):
        return
    if info.kind != laspy.DimensionKind.BitField and np.can_cast(values.dtype, info.dtype, "safe"):
        return
    if values.min() < info.min or values.max() > info.max or (
        values.dtype.kind == "f" and not np.array_equal(values, np.round(values))
    ):
        raise InvalidInputError(
            f"{path}: attribute {name!r} holds values that are not integers in "
            f"{info.min}..{info.max} (LAS field {info.name!r}); rescale it, or rename it to "
            "write an extra dimension"
        )


def _crs_vlrs(source: laspy.LasHeader | None, crs_wkt: str | None, path: Path) -> list[Any]:
    """The source's CRS VLRs, or new ones for ``crs_wkt`` when they do not carry it.

    WKT goes into an OGC WKT VLR. A bare ``"EPSG:NNNN"`` (from GeoTIFF keys; turning it into
    WKT needs pyproj) goes into GeoTIFF keys, which LAS 1.4 reserves for point formats 0-5 but
    which laspy, PDAL and lidR read for every format.
    """
    vlrs = [] if source is None else [v for v in all_vlrs(source) if isinstance(v, _CRS_VLR_TYPES)]
    if not crs_wkt or crs_from_vlrs(vlrs) == crs_wkt:
        return vlrs
    code = epsg_code(crs_wkt)
    if code is None:
        return [WktCoordinateSystemVlr(crs_wkt)]
    logger.debug("%s: CRS %s written as GeoTIFF keys", path, crs_wkt)
    return [geokey_vlr(code)]
