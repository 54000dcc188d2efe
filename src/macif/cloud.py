"""The point cloud container every stage of macif works on."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import numpy.typing as npt

from ._arrays import column_min
from ._typing import FloatArray
from ._validation import check_xyz, immutable
from .errors import InvalidInputError

#: Field names recognised as a tree identifier (3DFin, FSCT, lidR/spanner/FF3D/SAT, TreeLS).
TREE_ID_ALIASES: tuple[str, ...] = ("treeID", "tree_ID", "tree_id", "TreeID", "treeid", "TreeId")
#: Field names recognised as height above ground (3DFin ``Z0``, PDAL ``HeightAboveGround``, FSCT).
HEIGHT_ALIASES: tuple[str, ...] = (
    "Z0",
    "HeightAboveGround",
    "height_above_DTM",
    "height_above_ground",
    "hag",
)


def _find_alias(attributes: Mapping[str, Any], aliases: tuple[str, ...]) -> str | None:
    lower = {k.lower(): k for k in attributes}
    for alias in aliases:
        if alias in attributes:
            return alias
        if alias.lower() in lower:
            return lower[alias.lower()]
    return None


@dataclass(frozen=True)
class PointCloud:
    """Points in float64 in a local frame, with the offset, scale and CRS of their file.

    Attributes
    ----------
    xyz : ndarray of shape (n_points, 3)
        Coordinates, metres, with x and y shifted to a local origin. ``xyz + offset`` gives the
        coordinates as stored in the file; ``offset[2] == 0`` so z keeps its meaning.
    offset : ndarray of shape (3,)
        The shift that was subtracted, metres.
    attributes : mapping of str to ndarray of shape (n_points,)
        Extra per-point fields (intensity, classification, tree ids, ...), read-only.
    scale : ndarray of shape (3,) or None
        The file's coordinate quantum (LAS scale), metres, if it has one.
    crs_wkt : str or None
        The coordinate reference system as WKT, if the file carries one.
    source : str or None
        Path of the file the cloud was read from.
    las_header : object or None
        The laspy header of a LAS/LAZ source, kept so outputs can be written in the input's frame.
    """

    xyz: FloatArray
    offset: FloatArray = field(default_factory=lambda: np.zeros(3))
    attributes: Mapping[str, np.ndarray] = field(default_factory=dict)
    scale: FloatArray | None = None
    crs_wkt: str | None = None
    source: str | None = None
    las_header: Any = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        xyz = check_xyz(self.xyz, name="point coordinates")
        xyz.setflags(write=False)
        object.__setattr__(self, "xyz", xyz)
        offset = np.array(self.offset, dtype=np.float64).reshape(3)
        offset.setflags(write=False)
        object.__setattr__(self, "offset", offset)
        attrs = {}
        for name, values in dict(self.attributes).items():
            arr = np.asarray(values)
            if arr.shape[:1] != (len(xyz),):
                raise InvalidInputError(
                    f"attribute {name!r} has {arr.shape[:1]} values for {len(xyz)} points"
                )
            if not immutable(arr, arr.dtype):
                arr = arr.copy()
                arr.setflags(write=False)
            attrs[name] = arr
        object.__setattr__(self, "attributes", MappingProxyType(attrs))

    def __reduce__(self) -> tuple[type[PointCloud], tuple[Any, ...]]:
        """Pickled with its attributes as a plain dict (a mappingproxy does not pickle), so a
        cloud travels to worker processes (multiprocessing, joblib, Dask)."""
        return (type(self), (self.xyz, self.offset, dict(self.attributes), self.scale,
                             self.crs_wkt, self.source, self.las_header))  # fmt: skip

    @classmethod
    def from_xyz(cls, xyz: npt.ArrayLike, **kwargs: Any) -> PointCloud:
        """A cloud from file-frame coordinates: x and y are shifted to a local origin."""
        pts = check_xyz(xyz, name="point coordinates")
        offset = np.zeros(3)
        if len(pts):
            offset[:2] = np.floor(column_min(pts[:, :2]))
        return cls(pts - offset, offset=offset, **kwargs)

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def name(self) -> str:
        """File stem of the source, or ``"cloud"``."""
        return Path(self.source).stem if self.source else "cloud"

    @property
    def tree_id_field(self) -> str | None:
        """Name of the attribute holding tree ids, if any (see :data:`TREE_ID_ALIASES`)."""
        return _find_alias(self.attributes, TREE_ID_ALIASES)

    @property
    def height_field(self) -> str | None:
        """Name of the attribute holding height above ground, if any (see :data:`HEIGHT_ALIASES`)."""
        return _find_alias(self.attributes, HEIGHT_ALIASES)

    def subset(self, mask_or_index: npt.ArrayLike) -> PointCloud:
        """A new cloud with the selected points (boolean mask or integer index)."""
        sel = np.asarray(mask_or_index)
        return PointCloud(
            self.xyz[sel],
            offset=self.offset,
            attributes={k: v[sel] for k, v in self.attributes.items()},
            scale=self.scale,
            crs_wkt=self.crs_wkt,
            source=self.source,
            las_header=self.las_header,
        )

    def with_attributes(self, **attributes: npt.ArrayLike) -> PointCloud:
        """A new cloud with attributes added or replaced."""
        attrs = dict(self.attributes)
        attrs.update({k: np.asarray(v) for k, v in attributes.items()})
        return PointCloud(
            self.xyz,
            offset=self.offset,
            attributes=attrs,
            scale=self.scale,
            crs_wkt=self.crs_wkt,
            source=self.source,
            las_header=self.las_header,
        )
