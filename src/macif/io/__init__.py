"""Reading and writing point clouds: LAS/LAZ, PLY, PCD, XYZ/TXT/CSV and NPY; reading E57 (with
pye57 installed).

Every reader returns a :class:`~macif.cloud.PointCloud` in float64 whose x and y are shifted to a
local origin (``cloud.xyz + cloud.offset`` are the file's coordinates, ``offset[2] == 0``). The
offset is the floor of the file's minimum x and y (for LAS/LAZ from the header, so every window
of one file shares it), or 0 when all x and y lie within ±10 km of 0
(:data:`~macif.io._common.LOCAL_ORIGIN_LIMIT_M`).

Examples
--------
>>> import numpy as np, tempfile, pathlib
>>> from macif import PointCloud
>>> cloud = PointCloud.from_xyz([[500000.0, 5e6, 1.3], [500000.2, 5e6, 1.4], [500000.1, 5e6, 1.5]])
>>> path = pathlib.Path(tempfile.mkdtemp()) / "stem.laz"
>>> write_cloud(cloud, path, attributes={"treeID": np.array([7, 7, 7])})
>>> back = read_cloud(path)
>>> back.offset.tolist(), back.tree_id_field, np.allclose(back.xyz, cloud.xyz, atol=5e-4)
([500000.0, 5000000.0, 0.0], 'treeID', True)
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .._arrays import column_max, column_min
from ..cloud import PointCloud
from ..errors import InvalidInputError, UnsupportedFormatError
from . import _e57, _las, _pcd, _ply, _text
from ._common import Bounds, cloud_from_file_xyz, in_window, window
from ._crs import check_projected_crs, crs_is_geographic, epsg_code

__all__ = [
    "check_projected_crs",
    "crs_is_geographic",
    "epsg_code",
    "in_window",
    "read_bounds",
    "read_cloud",
    "read_xyz_chunk",
    "write_cloud",
]

logger = logging.getLogger(__name__)

_FORMATS = {"las": "las", "laz": "las", "ply": "ply", "pcd": "pcd", "xyz": "text",
            "txt": "text", "csv": "text", "pts": "text", "npy": "npy", "e57": "e57"}
_READERS: dict[str, Callable[[Path], tuple[np.ndarray, dict[str, np.ndarray]]]] = {
    "ply": _ply.read_ply, "pcd": _pcd.read_pcd, "text": _text.read_text, "npy": _text.read_npy,
    "e57": _e57.read_e57,
}
_WRITERS: dict[str, Callable[[PointCloud, Path, Mapping[str, Any] | None], None]] = {
    "las": _las.write_las, "ply": _ply.write_ply, "text": _text.write_text,
    "npy": _text.write_npy,
}
_WRITABLE = tuple(s for s, kind in _FORMATS.items() if kind in _WRITERS)


def _format_of(path: Path, format: str | None, *, supported: tuple[str, ...]) -> str:
    name = (format or path.suffix).lower().lstrip(".")
    if name not in supported:
        what = f"format {format!r}" if format else f"extension {path.suffix!r}"
        raise UnsupportedFormatError(
            f"{path}: unsupported {what}; use one of {', '.join('.' + s for s in supported)}"
        )
    return _FORMATS[name]


def _existing(path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    if path.is_dir():
        raise InvalidInputError(f"{path} is a folder, not a point-cloud file; give one of its files")
    if not path.is_file():
        raise InvalidInputError(f"file not found: {path}; check the path and the working directory")
    return path


def read_cloud(
    path: str | os.PathLike[str],
    *,
    format: str | None = None,
    bounds: Bounds | None = None,
    buffer_m: float = 0.0,
    chunk_size: int = _las.DEFAULT_CHUNK_SIZE,
) -> PointCloud:
    """Read a point cloud file into a :class:`~macif.cloud.PointCloud` (float64, local frame).

    Parameters
    ----------
    path : str or path-like
        A .las, .laz, .ply, .pcd, .xyz, .txt, .csv, .pts or .npy file.
    format : str, optional
        Overrides the suffix (``"laz"``, ``"csv"``, ...).
    bounds : (xmin, ymin, xmax, ymax), optional
        Keep only points inside this box, file coordinates, metres (edges included). A window
        without points gives an empty cloud; a file without points raises.
    buffer_m : float, default=0.0
        Margin added to every side of ``bounds``, metres.
    chunk_size : int, default=2_000_000
        Points per chunk when streaming LAS/LAZ, so memory follows the window, not the file.

    Returns
    -------
    PointCloud
        LAS/LAZ keep ``scale``, ``crs_wkt`` (OGC WKT VLR, or ``"EPSG:NNNN"`` from GeoTIFF keys)
        and ``las_header``; every point field other than x, y, z is an attribute.

    Raises
    ------
    InvalidInputError
        Missing, corrupt, truncated or empty file, NaN/infinite coordinates, < 3 columns.
    UnsupportedFormatError
        Unknown extension or format variant.
    """
    path = _existing(path)
    kind = _format_of(path, format, supported=tuple(_FORMATS))
    win = window(bounds, buffer_m, path)
    if kind == "las":
        cloud = _las.read_las(path, win=win, chunk_size=_checked_chunk_size(chunk_size, path))
    else:
        xyz_file, attributes = _READERS[kind](path)
        cloud = cloud_from_file_xyz(xyz_file, attributes, path, win)
    logger.debug("%s: %d points, offset %s", path, len(cloud), cloud.offset.tolist())
    return cloud


def reads_in_chunks(path: str | os.PathLike[str], *, format: str | None = None) -> bool:
    """Whether :func:`read_xyz_chunk` reads a chunk of ``path`` alone (LAS/LAZ) rather than the
    whole file."""
    return _format_of(Path(path), format, supported=tuple(_FORMATS)) == "las"


def read_xyz_chunk(
    path: str | os.PathLike[str],
    index: int,
    *,
    format: str | None = None,
    chunk_size: int = _las.DEFAULT_CHUNK_SIZE,
) -> np.ndarray:
    """Points ``index * chunk_size`` to ``(index + 1) * chunk_size`` of ``path`` (file order,
    local frame of :func:`read_cloud` ``(path)``: they agree to the bit), read on their own.

    LAS/LAZ seek to the first point (a LAZ file is decompressed from the compressed chunk holding
    it), so any process can read any chunk: the unit of parallel passes over a file. Other
    formats are read whole, then sliced. Past the last chunk: no point.

    Examples
    --------
    >>> import numpy as np, tempfile, pathlib
    >>> from macif import PointCloud
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "line.laz"
    >>> write_cloud(PointCloud(np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)]), path)
    >>> read_xyz_chunk(path, 2, chunk_size=4)[:, 0].tolist()
    [8.0, 9.0]
    """
    path = _existing(path)
    kind = _format_of(path, format, supported=tuple(_FORMATS))
    chunk_size = _checked_chunk_size(chunk_size, path)
    if int(index) < 0:
        raise InvalidInputError(f"{path}: chunk index must be >= 0, got {index!r}")
    start = int(index) * chunk_size
    if kind == "las":
        return _las.read_las_xyz_slice(path, start=start, count=chunk_size)
    return read_cloud(path, format=format).xyz[start : start + chunk_size]


def _checked_chunk_size(chunk_size: int, path: Path) -> int:
    if int(chunk_size) < 1:
        raise InvalidInputError(f"{path}: chunk_size must be >= 1, got {chunk_size!r}")
    return int(chunk_size)


def read_bounds(
    path: str | os.PathLike[str], *, format: str | None = None
) -> tuple[float, float, float, float, int]:
    """``(xmin, ymin, xmax, ymax, n_points)`` of a file, file coordinates, metres.

    From the header alone for LAS/LAZ; other formats are read.
    """
    path = _existing(path)
    if _format_of(path, format, supported=tuple(_FORMATS)) == "las":
        return _las.read_las_bounds(path)
    cloud = read_cloud(path, format=format)
    lo = column_min(cloud.xyz) + cloud.offset
    hi = column_max(cloud.xyz) + cloud.offset
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), len(cloud))


def write_cloud(
    cloud: PointCloud,
    path: str | os.PathLike[str],
    *,
    attributes: Mapping[str, Any] | None = None,
    parallel: bool = True,
) -> None:
    """Write ``cloud`` (file frame: ``xyz + offset``) atomically; the format follows the suffix.

    Parameters
    ----------
    cloud : PointCloud
        Not modified.
    path : str or path-like
        .las/.laz (LAS 1.4; the source's point format, scale, offsets and CRS VLRs when
        ``cloud.las_header`` is set, else point format 6, scale 0.001 m and offsets at the data
        minimum; ``cloud.crs_wkt`` as an OGC WKT VLR with the global-encoding WKT bit, or as
        GeoTIFF keys for a bare ``"EPSG:NNNN"``), .ply (binary little endian), .npy
        (structured), .xyz/.txt/.pts (space separated) or .csv, each with one header line.
    attributes : mapping of str to array of shape (n_points,), optional
        Written with ``cloud.attributes`` (and winning over them): LAS standard fields by name
        (case-insensitive), extra dimensions otherwise, with their dtypes (bool as uint8).
    parallel : bool, default=True
        .laz only: compress on every core (lazrs's parallel compressor). False compresses on
        this thread alone (about the same CPU, no extra threads): the better choice when other
        work keeps the cores busy (``macif run`` writes its clouds while stems are fitted and
        figures drawn).
    """
    path = Path(path)
    kind = _format_of(path, None, supported=_WRITABLE)
    if kind == "las":
        _las.write_las(cloud, path, attributes, parallel=parallel)
    else:
        _WRITERS[kind](cloud, path, attributes)
    logger.debug("%s: wrote %d points", path, len(cloud))
