"""Reading E57 (ASTM E2807), the exchange format of terrestrial laser scanners, through pye57
(libE57Format), an optional dependency: ``pip install 'macif[e57]'``.

Every scan of the file is read whole, its invalid points (``cartesianInvalidState``) dropped and
its pose applied (the file's common frame), and the scans are stacked in file order. Spherical
scans are converted to cartesian by pye57. ``intensity`` and the colours (``colorRed``,
``colorGreen``, ``colorBlue``) become attributes when every scan has them. The file is read whole
(each pass of a tiled run reads it again): convert a cloud larger than memory to LAZ first (e.g.
``pdal translate scan.e57 scan.laz``), whose tiles are read chunk by chunk. The E57's own
``coordinateMetadata`` (its CRS) is not read.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InvalidInputError, MissingDependencyError
from ._common import check_float_resolution, check_step, one_line, stack_xyz

#: E57 point fields kept as attributes (when every scan has them), by their macif names.
E57_ATTRIBUTES = {"intensity": "intensity", "colorRed": "red", "colorGreen": "green",
                  "colorBlue": "blue"}  # fmt: skip


def read_e57(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """File coordinates ``(n, 3)`` of every scan of ``path`` in the file's frame, and its
    intensity and colours."""
    try:
        import pye57
    except ImportError:
        raise MissingDependencyError(
            f"{path}: reading E57 needs pye57: pip install 'macif[e57]'"
        ) from None
    scans = []
    try:
        with pye57.E57(str(path)) as e57:
            for index in range(e57.scan_count):
                scans.append(_scan(pye57, e57, index, path))
    except InvalidInputError:
        raise
    except Exception as exc:  # libE57Format reports a corrupt file in its own exception types
        problem = one_line(exc).split(" **** ")[0][:200]  # its debug context follows
        raise InvalidInputError(f"{path}: corrupt or unreadable E57 ({problem})") from None
    if not scans:
        raise InvalidInputError(f"{path}: the E57 file holds no scan")
    xyz = stack_xyz(
        [np.concatenate([s[f"cartesian{axis}"] for s in scans]) for axis in "XYZ"], path
    )
    attributes = {
        name: np.concatenate([s[field] for s in scans])
        for field, name in E57_ATTRIBUTES.items()
        if all(field in s for s in scans)
    }
    return xyz, attributes


def _scan(pye57: Any, e57: Any, index: int, path: Path) -> dict[str, np.ndarray]:
    """Scan ``index``'s valid points in the file's frame, with their intensity and colours.

    Cartesian coordinates are checked as stored, before the scan's pose: 32-bit floats or
    scaled integers that step by more than 2 cm where the values lie are refused, as for the
    other formats.
    """
    libe57 = pye57.libe57
    header = e57.get_header(index)
    cartesian = "cartesianX" in header.point_fields
    scan = e57.read_scan(index, intensity=True, colors=True, ignore_missing_fields=True,
                         transform=not cartesian)  # fmt: skip
    if not cartesian:  # spherical: pye57 converts and applies the pose
        return scan  # type: ignore[no-any-return]
    prototype = libe57.StructureNode(header.points.prototype())
    for axis in "XYZ":
        node = prototype.get(f"cartesian{axis}")
        if node.type() == libe57.NodeType.E57_SCALED_INTEGER:
            step = libe57.ScaledIntegerNode(node).scale()
            check_step(step, axis.lower(), f"integers of scale {step:g} m", path,
                       "re-export it with a finer scale (0.001 m)")  # fmt: skip
        elif node.type() == libe57.NodeType.E57_FLOAT and (
            libe57.FloatNode(node).precision() == libe57.FloatPrecision.E57_SINGLE
        ):
            check_float_resolution(scan[f"cartesian{axis}"], np.dtype(np.float32), axis.lower(), path)
    if header.has_pose():
        xyz = e57.to_global(np.c_[scan["cartesianX"], scan["cartesianY"], scan["cartesianZ"]],
                            header.rotation, header.translation)  # fmt: skip
        scan["cartesianX"], scan["cartesianY"], scan["cartesianZ"] = xyz.T
    return scan  # type: ignore[no-any-return]
