"""Helpers shared by the format modules: local origin, spatial window, checks, output columns."""

from __future__ import annotations

import io
import logging
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from .._arrays import column_max, column_min
from .._typing import FloatArray
from .._validation import MAX_COORDINATE_M
from ..cloud import PointCloud
from ..errors import InvalidInputError

logger = logging.getLogger(__name__)

#: Clouds whose x and y all lie within this distance of 0 keep ``offset = 0``, metres: float64
#: still resolves 1e-12 m there, and local coordinates then equal the file's.
LOCAL_ORIGIN_LIMIT_M = 1e4

Bounds = tuple[float, float, float, float]

#: Bytes of text parsed at a time, and the longest line accepted, by the text parsers.
TEXT_BLOCK_BYTES = 1 << 24
MAX_LINE_BYTES = 1 << 20


def local_offset(xmin: float, ymin: float, xmax: float, ymax: float) -> FloatArray:
    """The x/y shift of a file, metres: ``floor`` of the minimum, or 0 for small coordinates.

    >>> local_offset(500123.7, 5200456.2, 500200.0, 5200500.0).tolist()
    [500123.0, 5200456.0, 0.0]
    >>> local_offset(-1.2, -1.2, 1.2, 1.2).tolist()
    [0.0, 0.0, 0.0]
    """
    offset = np.zeros(3)
    if max(abs(xmin), abs(ymin), abs(xmax), abs(ymax)) >= LOCAL_ORIGIN_LIMIT_M:
        offset[:2] = np.floor([xmin, ymin])
    return offset


def window(bounds: Any, buffer_m: float, path: Path) -> Bounds | None:
    """``bounds`` expanded by ``buffer_m`` (file coordinates, metres), checked; None for no window."""
    buffer_m = float(buffer_m)
    if not np.isfinite(buffer_m) or buffer_m < 0:
        raise InvalidInputError(f"{path}: buffer_m must be a finite number >= 0, got {buffer_m!r}")
    if bounds is None:
        return None
    try:
        xmin, ymin, xmax, ymax = (float(v) for v in bounds)
    except (TypeError, ValueError):
        raise InvalidInputError(
            f"{path}: bounds must be (xmin, ymin, xmax, ymax) in metres, got {bounds!r}"
        ) from None
    if not (np.isfinite([xmin, ymin, xmax, ymax]).all() and xmin <= xmax and ymin <= ymax):
        raise InvalidInputError(
            f"{path}: bounds must be finite with xmin <= xmax and ymin <= ymax, got {bounds!r}"
        )
    return (xmin - buffer_m, ymin - buffer_m, xmax + buffer_m, ymax + buffer_m)


def in_window(xyz: FloatArray, offset: FloatArray, win: Bounds) -> np.ndarray:
    """Boolean mask of the local points ``xyz`` whose file x, y lie in ``win`` (edges included)."""
    xmin, ymin, xmax, ymax = np.subtract(win, np.tile(offset[:2], 2))
    x, y = xyz[:, 0], xyz[:, 1]
    return (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)


def check_not_empty(n_points: int, path: Path) -> None:
    """Refuse a file without points."""
    if n_points == 0:
        raise InvalidInputError(f"{path}: the file holds no points; check the export")


def check_finite(xyz: np.ndarray, path: Path) -> None:
    """Refuse NaN or infinite coordinates, saying how many points and what to do, and
    coordinates beyond :data:`~macif._validation.MAX_COORDINATE_M` (where shifting them to the
    local origin, or a fit, overflows)."""
    if not np.isfinite(xyz).all():
        bad = ~np.isfinite(xyz).all(axis=1)
        raise InvalidInputError(
            f"{path}: {int(bad.sum())} of {len(xyz)} points have NaN or infinite coordinates; "
            "drop them (e.g. pcl::removeNaNFromPointCloud, or filter the rows) and re-export"
        )
    peak = max(float(xyz.max()), -float(xyz.min())) if xyz.size else 0.0  # no |xyz| copy
    if peak > MAX_COORDINATE_M:
        raise InvalidInputError(
            f"{path}: coordinates up to {peak:.3g} m, beyond the {MAX_COORDINATE_M:.3g} m macif "
            "accepts; check the file's units, scale and offsets"
        )


#: The coarsest step between neighbouring coordinate values a stem is measured with, metres.
#: The TreeLS pine re-quantised: 25.2 cm at 1 cm steps, 26.1 cm (interpolated, interval 24.5-27.7)
#: at 2 cm, one-sided at 3 cm, no DBH at 5 cm (field: 25.3 cm). 32-bit floats pass it up to
#: 131 km from their origin (UTM eastings step by 3.1 cm, northings by 25-50 cm); a LAS scale is
#: its step.
COARSEST_STEP_M = 0.02


def check_step(step_m: float, axis: str, stored_as: str, path: Path, fix: str) -> None:
    """Refuse coordinates whose values step by more than :data:`COARSEST_STEP_M` (metres)."""
    if step_m > COARSEST_STEP_M:
        raise InvalidInputError(
            f"{path}: {axis} is stored as {stored_as}, which step by {100 * step_m:.1f} cm: too "
            f"coarse to measure a stem; {fix}"
        )


def coordinates_as_doubles(dtype: np.dtype) -> np.dtype:
    """``dtype`` with its x, y, z fields (any case) as doubles, for an ascii file: its digits
    hold more than the 32-bit floats its header may declare (a UTM easting to the mm)."""
    fields: list[Any] = []
    for name in dtype.names or ():
        sub = dtype[name]
        base = np.dtype(np.float64) if name.lower() in ("x", "y", "z") and sub.base.kind == "f" else sub.base
        fields.append((name, base, sub.shape) if sub.shape else (name, base))
    return np.dtype(fields)


def stack_xyz(columns: Sequence[np.ndarray], path: Path) -> FloatArray:
    """The x, y, z columns as one float64 ``(n, 3)`` array, without numpy's cast warnings: a
    signalling float32 NaN becomes a NaN, a float128 beyond float64 an infinity, both of which
    :func:`check_finite` refuses. Columns stored with fewer bits than a double are refused where
    their values are too far from the origin to resolve :data:`COARSEST_STEP_M`."""
    with np.errstate(invalid="ignore", over="ignore"):
        xyz = np.column_stack([np.asarray(c, dtype=np.float64) for c in columns])
    for i, column in enumerate(columns):
        kind = np.asarray(column).dtype
        if kind.kind == "f" and kind.itemsize < 8:
            check_float_resolution(xyz[:, i], kind, "xyz"[i], path)
    return xyz


def check_float_resolution(values: np.ndarray, kind: np.dtype, axis: str, path: Path) -> None:
    """Refuse an ``axis`` stored as floats of ``kind`` (fewer bits than a double) whose
    ``values`` lie too far from the origin for them to resolve :data:`COARSEST_STEP_M`."""
    magnitudes = np.abs(values)
    largest = float(magnitudes[np.isfinite(magnitudes)].max(initial=0.0))
    check_step(
        float(np.spacing(kind.type(largest))), axis,
        f"{8 * kind.itemsize}-bit floats up to {largest:.0f} m", path,
        "export the coordinates as doubles, or shifted to a local origin",
    )  # fmt: skip


def one_line(exc: BaseException | str) -> str:
    """``exc``'s text on one line (whitespace runs collapsed), for an error message."""
    return " ".join(str(exc).split())


def line_too_long(path: Path) -> InvalidInputError:
    """The error of a line longer than :data:`MAX_LINE_BYTES`."""
    return InvalidInputError(
        f"{path}: a line longer than {MAX_LINE_BYTES} bytes; not text point data (one point per "
        "line)"
    )


def _text_blocks(f: BinaryIO, path: Path) -> Iterator[str]:
    """The text from ``f``'s position on, in pieces of about :data:`TEXT_BLOCK_BYTES` that end
    at a line break; NUL bytes and lines beyond :data:`MAX_LINE_BYTES` are refused."""
    rest = b""
    for block in iter(lambda: f.read(TEXT_BLOCK_BYTES), b""):
        if b"\0" in block:
            raise InvalidInputError(f"{path}: NUL bytes where text is expected; not text point "
                                    "data (check the file and its format)")
        data = rest + block
        cut = data.rfind(b"\n") + 1
        rest = data[cut:]
        if len(rest) > MAX_LINE_BYTES:
            raise line_too_long(path)
        if cut:
            yield data[:cut].decode("utf-8", errors="replace")
    if rest:
        yield rest.decode("utf-8", errors="replace")


def load_text_table(
    f: BinaryIO,
    path: Path,
    unreadable: Callable[[str], InvalidInputError],
    *,
    delimiter: str | None = None,
    skip: int = 0,
    max_rows: int | None = None,
    usecols: Sequence[int] | None = None,
    comments: str | None = "#",
) -> np.ndarray:
    """Numbers of the text from ``f``'s position on, as a float64 table, parsed block by block.

    Memory follows the rows parsed, not the file: reading stops after ``max_rows`` rows.

    Parameters
    ----------
    f : binary file
        Read from its current position.
    path : Path
        Named in the errors.
    unreadable : callable
        The error of rows that are not numbers, from the problem's text.
    delimiter, comments, usecols
        As :func:`numpy.loadtxt`.
    skip : int, default=0
        Lines skipped first (blank and comment lines included).
    max_rows : int, optional
        Rows of numbers kept (blank and comment lines not counted); all when None.

    Returns
    -------
    ndarray of shape (n_rows, n_columns)
        ``(0, 0)`` without a row.

    Raises
    ------
    InvalidInputError
        ``unreadable(problem)`` for a row that is not numbers or rows of different widths; NUL
        bytes, or a line longer than :data:`MAX_LINE_BYTES`.
    """
    tables: list[np.ndarray] = []
    left = max_rows
    for piece in _text_blocks(f, path):
        n_lines = piece.count("\n") + (not piece.endswith("\n"))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
                table = np.loadtxt(io.StringIO(piece), delimiter=delimiter, comments=comments,
                                   ndmin=2, skiprows=min(skip, n_lines), max_rows=left,
                                   usecols=usecols)
        except ValueError as exc:
            raise unreadable(one_line(exc)) from None
        skip -= min(skip, n_lines)
        if table.size:
            tables.append(table)
            left = None if left is None else left - len(table)
        if left == 0:
            break
    if len({t.shape[1] for t in tables}) > 1:
        raise unreadable(f"rows of {sorted({t.shape[1] for t in tables})} columns")
    return np.concatenate(tables) if tables else np.empty((0, 0))


def split_columns(name: str, values: np.ndarray) -> dict[str, np.ndarray]:
    """A (n,) field as is, a (n, k) field as ``name_0 .. name_{k-1}``, so attributes are 1-D."""
    if values.ndim == 1:
        return {name: values}
    flat = values.reshape(len(values), -1)
    return {f"{name}_{i}": flat[:, i] for i in range(flat.shape[1])}


def cloud_from_file_xyz(
    xyz_file: np.ndarray,
    attributes: Mapping[str, np.ndarray],
    path: Path,
    win: Bounds | None,
) -> PointCloud:
    """The cloud of a non-LAS file: checks, the data's local origin, then the window."""
    check_not_empty(len(xyz_file), path)
    check_finite(xyz_file, path)
    xyz_file = np.asarray(xyz_file, dtype=np.float64)
    mins, maxs = column_min(xyz_file[:, :2]), column_max(xyz_file[:, :2])
    offset = local_offset(mins[0], mins[1], maxs[0], maxs[1])
    xyz = xyz_file - offset
    attrs = dict(attributes)
    if win is not None:
        mask = in_window(xyz, offset, win)
        xyz = xyz[mask]
        attrs = {k: v[mask] for k, v in attrs.items()}
        log_window(path, len(xyz), len(mask))
    return PointCloud(xyz, offset=offset, attributes=attrs, source=str(path))


def log_window(path: Path, n_kept: int, n_total: int) -> None:
    """Log how many points a window kept."""
    logger.debug("%s: %d of %d points inside the window", path, n_kept, n_total)
    if n_kept == 0:
        logger.info("%s: no point inside the requested bounds", path)


def output_columns(
    cloud: PointCloud, attributes: Mapping[str, Any] | None, path: Path
) -> tuple[FloatArray, dict[str, np.ndarray]]:
    """File-frame coordinates and the 1-D attributes to write (cloud's, then ``attributes``).

    Booleans become uint8; names ``x``, ``y``, ``z`` are refused. Arrays are not modified.
    """
    merged = dict(cloud.attributes)
    merged.update(attributes or {})
    columns = {}
    for name, values in merged.items():
        arr = np.asarray(values)
        if str(name).lower() in ("x", "y", "z"):
            raise InvalidInputError(f"{path}: attribute name {name!r} clashes with a coordinate")
        if arr.shape != (len(cloud),):
            raise InvalidInputError(
                f"{path}: attribute {name!r} has shape {arr.shape}, expected ({len(cloud)},)"
            )
        if arr.dtype.kind not in "biuf":
            raise InvalidInputError(
                f"{path}: attribute {name!r} has dtype {arr.dtype}; only numbers and booleans "
                "can be written"
            )
        columns[str(name)] = arr.astype(np.uint8) if arr.dtype.kind == "b" else arr
    return cloud.xyz + cloud.offset, columns
